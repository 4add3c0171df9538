//! `anneal sweep` end to end at toy size, through real sidecars: the plan of a sweep file, the
//! local executor, and a real Ray cluster on 127.0.0.1 (a head and a second node, each started
//! with `ray start`) whose second node is killed while it runs a stage: the sweep still
//! completes, and its table equals the local executor's to the last digit. A stage that fails
//! for a real reason fails the sweep with that stage's error, on either executor.

use crate::util::{anneal, ok, repo};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// 2 datasets × 2 methods (Ours, Constant τ = 1 forked from its end of cloning) × 2 seeds at
/// toy size, into `out`; `base` is the base config.
fn tiny_sweep(dir: &Path, name: &str, out: &Path, base: &Path) -> PathBuf {
    let text = format!(
        "name = \"{name}\"\nout = {out:?}\n\
         [data]\nenvs = [\"Hopper-v5\"]\nalphas = [0.6, 0.2]\nsamples = 1500\nworkers = 1\nenvs_per_worker = 2\n\
         [train]\nconfig = {base:?}\nseeds = 2\n\
         [[method]]\nname = \"ours\"\nalgo = \"continuation\"\n\
         set = {{ total_updates = 500, bc_updates = 200, tau_every = 100 }}\n\
         [[method]]\nname = \"constant1\"\nalgo = \"constant\"\nfork = \"ours\"\n\
         set = {{ total_updates = 500, bc_updates = 200, tau_every = 100, constant_tau = 1.0 }}\n\
         [eval]\nepisodes = 1\nworkers = 1\nenvs_per_worker = 1\n"
    );
    let f = dir.join(format!("{name}.toml"));
    std::fs::write(&f, text).unwrap();
    f
}

fn quick() -> PathBuf {
    repo().join("configs/quick.toml")
}

/// A Ray cluster of two nodes on this machine, stopped (`ray stop --force`) when dropped.
struct Cluster {
    address: String,
    ray: PathBuf,
    env: Vec<(String, String)>,
    second_port: u16,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Cluster {
    fn start() -> Cluster {
        let python = sim_bridge::default_python();
        let ray = python.with_file_name("ray");
        assert!(
            ray.is_file(),
            "{} is missing: ./scripts/setup installs python-sim's ray extra",
            ray.display()
        );
        // Token authentication, with a token of this test's own.
        let token: String = (0..32)
            .map(|i| format!("{:x}", (std::process::id() as usize * 31 + i * 7) % 16))
            .collect();
        let env = vec![
            ("RAY_AUTH_MODE".to_string(), "token".to_string()),
            ("RAY_AUTH_TOKEN".to_string(), token),
            ("RAY_USAGE_STATS_ENABLED".to_string(), "0".to_string()),
        ];
        let port = free_port();
        let c = Cluster {
            address: format!("127.0.0.1:{port}"),
            ray,
            env,
            second_port: free_port(),
        };
        let start = |args: &[&str]| {
            let o = Command::new(&c.ray)
                .arg("start")
                .args(args)
                .args(["--num-cpus", "2", "--disable-usage-stats"])
                .envs(c.env.iter().cloned())
                .output()
                .unwrap();
            ok(&o);
        };
        start(&[
            "--head",
            "--port",
            &port.to_string(),
            "--include-dashboard=false",
        ]);
        start(&[
            "--address",
            &c.address,
            "--node-manager-port",
            &c.second_port.to_string(),
        ]);
        c
    }

    /// The second node's raylet.
    fn second_raylet(&self) -> Option<u32> {
        let flag = format!("--node_manager_port={}", self.second_port);
        processes()
            .into_iter()
            .find(|(_, _, cmd)| cmd.contains("raylet/raylet") && cmd.contains(&flag))
            .map(|(pid, _, _)| pid)
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(&self.ray)
            .args(["stop", "--force"])
            .envs(self.env.iter().cloned())
            .output();
    }
}

/// (pid, ppid, command line) of every process.
fn processes() -> Vec<(u32, u32, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let cmd = std::fs::read(e.path().join("cmdline"))
            .map(|b| String::from_utf8_lossy(&b).replace('\0', " "))
            .unwrap_or_default();
        let ppid = std::fs::read_to_string(e.path().join("stat"))
            .ok()
            .and_then(|s| {
                s.rsplit_once(')')
                    .and_then(|(_, r)| r.split_whitespace().nth(1).map(str::to_string))
            })
            .and_then(|p| p.parse().ok())
            .unwrap_or(0);
        out.push((pid, ppid, cmd));
    }
    out
}

fn kill(pid: u32) {
    let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
}

#[test]
fn the_shipped_sweeps_plan_the_papers_grid_the_claim_and_the_reduced_preset() {
    for (file, want) in [
        (
            "sweeps/paper.toml",
            "4213 stages: 12 collect, 1920 train, 2100 eval, 180 fork, 1 table",
        ),
        (
            "sweeps/claim.toml",
            "57 stages: 1 collect, 6 train, 27 eval, 21 fork, 2 table; 3,240,000 training updates",
        ),
        (
            "sweeps/paper-hopper-0.6.toml",
            "52 stages: 1 collect, 6 train, 24 eval, 18 fork, 3 table; 18,810,000 training updates",
        ),
        (
            "sweeps/reduced.toml",
            "12 stages: 1 collect, 5 train, 5 eval, 1 table; 250,000 training updates",
        ),
        (
            "sweeps/atari-reduced.toml",
            "21 stages: 2 dqn, 2 collect, 8 train, 8 eval, 1 table; 24,000 training updates",
        ),
    ] {
        let o = anneal()
            .current_dir(repo())
            .args(["sweep", "plan", file])
            .output()
            .unwrap();
        ok(&o);
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(text.contains(want), "{file}: {text}");
    }
    // A bad file is refused by name, with the reason.
    let dir = crate::util::tempdir().unwrap();
    let f = dir.path().join("bad.toml");
    std::fs::write(
        &f,
        "name = \"x\"\nout = \"o\"\n[train]\nconfig = \"configs/quick.toml\"\nseeds = 1\n",
    )
    .unwrap();
    let o = anneal().args(["sweep", "plan"]).arg(&f).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("bad.toml") && err.contains("missing [data]"),
        "{err}"
    );
    // A fork that changes what shaped the cloning is refused by the plan, before anything
    // runs; and the plan writes nothing.
    let out = dir.path().join("out");
    let f = tiny_sweep(dir.path(), "forkj", &out, &quick());
    let text = std::fs::read_to_string(&f).unwrap().replace(
        "bc_updates = 200, tau_every = 100, constant_tau = 1.0",
        "bc_updates = 300, tau_every = 100, constant_tau = 1.0",
    );
    std::fs::write(&f, text).unwrap();
    let o = anneal().args(["sweep", "plan"]).arg(&f).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("method constant1 forks from ours")
            && err.contains("bc_updates"),
        "{err}"
    );
    let f = tiny_sweep(dir.path(), "fine", &out, &quick());
    let o = anneal().args(["sweep", "plan"]).arg(&f).output().unwrap();
    ok(&o);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("when it runs") && !out.exists(),
        "sweep plan writes nothing"
    );
}

#[test]
fn a_sweep_runs_locally_and_on_a_ray_cluster_that_loses_a_node_to_the_same_table() {
    let dir = crate::util::tempdir().unwrap();
    let local_out = dir.path().join("local");
    let ray_out = dir.path().join("ray");
    let local = tiny_sweep(dir.path(), "local", &local_out, &quick());
    let on_ray = tiny_sweep(dir.path(), "ray", &ray_out, &quick());

    // The plan: 19 stages, the forks after Ours of their seed.
    let o = anneal()
        .args(["sweep", "plan"])
        .arg(&local)
        .output()
        .unwrap();
    ok(&o);
    let plan = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        plan.contains("19 stages: 2 collect, 4 train, 8 eval, 4 fork, 1 table; 3,200 training updates at most"),
        "{plan}"
    );
    assert!(
        plan.contains(
            "fork/Hopper-v5-a0.2/constant1-s1  cpus 2  300 updates  after collect/Hopper-v5-a0.2, train/Hopper-v5-a0.2/ours-s1"
        ),
        "{plan}"
    );

    let t0 = Instant::now();
    let o = anneal()
        .current_dir(repo())
        .args(["sweep", "run", "--jobs", "2"])
        .arg(&local)
        .output()
        .unwrap();
    ok(&o);
    let local_s = t0.elapsed().as_secs_f64();
    let local_table = std::fs::read_to_string(local_out.join("table.md")).unwrap();
    assert!(
        local_table.contains("| Hopper-v5-a0.6 |") && local_table.contains("Constant τ=1"),
        "{local_table}"
    );
    // A rerun reuses every stage but the table.
    let o = anneal()
        .current_dir(repo())
        .args(["sweep", "run"])
        .arg(&local)
        .output()
        .unwrap();
    ok(&o);
    let text = String::from_utf8_lossy(&o.stdout);
    assert_eq!(text.matches(": reused").count(), 18, "{text}");

    // The cluster: kill the second node (its raylet and its workers: the stage processes die
    // with them) once it runs a stage.
    let cluster = Cluster::start();
    let raylet = cluster.second_raylet().expect("the second node's raylet");
    let t0 = Instant::now();
    let mut driver = anneal()
        .current_dir(repo())
        .args(["sweep", "run"])
        .arg(&on_ray)
        .args(["--ray", &cluster.address])
        .envs(cluster.env.iter().cloned())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut killed: Option<String> = None;
    while killed.is_none() && driver.try_wait().unwrap().is_none() {
        // Every process under the second node's raylet (its workers and what they run).
        let ps = processes();
        let mut node = vec![raylet];
        loop {
            let more: Vec<u32> = ps
                .iter()
                .filter(|(p, pp, _)| node.contains(pp) && !node.contains(p))
                .map(|(p, _, _)| *p)
                .collect();
            if more.is_empty() {
                break;
            }
            node.extend(more);
        }
        if let Some((_, _, cmd)) = ps.iter().find(|(p, _, cmd)| {
            node.contains(p) && cmd.contains("sweep stage") && !cmd.contains("collect/")
        }) {
            killed = cmd.split_whitespace().last().map(str::to_string);
            for p in &node {
                kill(*p);
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let o = driver.wait_with_output().unwrap();
    let ray_s = t0.elapsed().as_secs_f64();
    ok(&o);
    let killed = killed.expect("the second node ran a stage before the sweep ended");
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains(&format!("{killed}: done")),
        "{killed}: {text}"
    );
    assert!(text.contains("[19/19]"), "{text}");
    let ray_table = std::fs::read_to_string(ray_out.join("table.md")).unwrap();
    assert_eq!(ray_table, local_table, "the same sweep, the same table");
    eprintln!(
        "tiny sweep: local --jobs 2 {local_s:.1} s, Ray (head + a node lost during {killed}) {ray_s:.1} s"
    );

    // A stage that fails for a real reason (a config for another env) fails the sweep with
    // its own error, on Ray as here, without being retried.
    let bad_base = dir.path().join("walker.toml");
    std::fs::write(
        &bad_base,
        format!(
            "{}\nenv = \"Walker2d-v5\"\n",
            std::fs::read_to_string(quick()).unwrap()
        ),
    )
    .unwrap();
    for ray in [false, true] {
        let out = dir.path().join(format!("bad-{ray}"));
        let bad = tiny_sweep(dir.path(), &format!("bad-{ray}"), &out, &bad_base);
        let mut c = anneal();
        c.current_dir(repo()).args(["sweep", "run"]).arg(&bad);
        if ray {
            c.args(["--ray", &cluster.address])
                .envs(cluster.env.iter().cloned());
        }
        let o = c.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "ray {ray}: {err}");
        assert!(
            err.contains("stage train/Hopper-v5-a0.6/ours-s0 failed")
                && err.contains("Walker2d-v5"),
            "ray {ray}: {err}"
        );
        // One attempt: the stage's log has one header per attempt.
        let log =
            std::fs::read_to_string(out.join("logs/train_Hopper-v5-a0.6_ours-s0.log")).unwrap();
        assert_eq!(
            log.matches("== anneal sweep stage").count(),
            1,
            "ray {ray}: {log}"
        );
    }
}

/// Newest checkpoint updates under `run/checkpoints` (from the directory names, `uNNNNNNNNNN`).
fn checkpoint_updates(run: &Path) -> Vec<u64> {
    let mut v: Vec<u64> = std::fs::read_dir(run.join("checkpoints"))
        .map(|d| {
            d.filter_map(|e| {
                let n = e.ok()?.file_name().into_string().ok()?;
                n.strip_prefix('u')?.parse().ok()
            })
            .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn a_sweep_in_stages_parks_its_unfinished_run_and_a_fresh_machine_goes_on_from_there() {
    // One cloning-only run (J = 300 updates: it ends on its end of cloning) and a long fork
    // of it, method-major, with a results folder, as sweeps/paper-hopper-0.6.toml is.
    let dir = crate::util::tempdir().unwrap();
    let (out, results) = (dir.path().join("out"), dir.path().join("results"));
    let text = format!(
        "name = \"staged\"\nout = {out:?}\nresults = {results:?}\n\
         [data]\nenvs = [\"Hopper-v5\"]\nalphas = [0.6]\nsamples = 1500\nworkers = 1\nenvs_per_worker = 2\n\
         [train]\nconfig = {:?}\nseeds = 2\norder = \"method\"\n\
         [[method]]\nname = \"clone\"\nalgo = \"continuation\"\n\
         set = {{ total_updates = 300, bc_updates = 300, checkpoint_every = 100 }}\ntables = [\"cloning\"]\n\
         [[method]]\nname = \"ours\"\nalgo = \"continuation\"\nfork = \"clone\"\n\
         set = {{ total_updates = 20300, bc_updates = 300, tau_every = 2000, tau_decay = 0.9 }}\n\
         [eval]\nepisodes = 1\nworkers = 1\nenvs_per_worker = 1\n",
        quick()
    );
    let sweep = dir.path().join("staged.toml");
    std::fs::write(&sweep, text).unwrap();
    let o = anneal()
        .args(["sweep", "plan"])
        .arg(&sweep)
        .output()
        .unwrap();
    ok(&o);
    let plan = String::from_utf8_lossy(&o.stdout).into_owned();
    // Method-major: both seeds' cloning before either fork.
    let at = |s: &str| plan.find(s).unwrap_or_else(|| panic!("{s}: {plan}"));
    assert!(
        at("train/Hopper-v5-a0.6/clone-s1") < at("fork/Hopper-v5-a0.6/ours-s0"),
        "{plan}"
    );

    // Stage 1: killed (as a session's end kills it) once seed 0's fork has a checkpoint past
    // its start; then `sweep park`.
    let ours0 = out.join("runs/Hopper-v5-a0.6/ours-s0");
    let mut sweep_run = anneal()
        .current_dir(repo())
        .args(["sweep", "run"])
        .arg(&sweep)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while checkpoint_updates(&ours0).len() < 2 {
        assert!(
            sweep_run.try_wait().unwrap().is_none(),
            "the sweep ended before the fork checkpointed"
        );
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "no fork checkpoint in 600 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    sweep_run.kill().unwrap();
    sweep_run.wait().unwrap();
    // The cloning run ended on its end of cloning, a τ-change checkpoint that forks start from.
    let clone0 = out.join("runs/Hopper-v5-a0.6/clone-s0");
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(clone0.join("checkpoints/u0000000300/manifest.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(m["kind"], "tau-change", "{m}");
    std::thread::sleep(Duration::from_millis(500));
    let o = anneal()
        .current_dir(repo())
        .args(["sweep", "park"])
        .arg(&sweep)
        .output()
        .unwrap();
    ok(&o);
    let said = String::from_utf8_lossy(&o.stdout).into_owned();
    let parked_at = *checkpoint_updates(&results.join("runs/Hopper-v5-a0.6/ours-s0/in-progress"))
        .last()
        .expect("a parked checkpoint");
    assert!(parked_at > 300, "{said}");
    assert!(
        said.contains(&format!(
            "parked Hopper-v5-a0.6/ours-s0 at update {parked_at}"
        )),
        "{said}"
    );
    // The cloning runs finished and were evaluated: their small files, not a parked copy.
    assert!(results
        .join("runs/Hopper-v5-a0.6/clone-s0/selection.json")
        .is_file());
    assert!(!results
        .join("runs/Hopper-v5-a0.6/clone-s0/in-progress")
        .exists());

    // A fresh machine: only the results folder and the dataset (collection is tested apart).
    let data = dir.path().join("data");
    std::fs::rename(out.join("data"), &data).unwrap();
    std::fs::remove_dir_all(&out).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    std::fs::rename(&data, out.join("data")).unwrap();
    // Stage 2, with a deadline a few seconds away: it stops or it finishes; either way nothing
    // is lost, and what is unfinished is parked again further on.
    let o = anneal()
        .current_dir(repo())
        .args(["sweep", "run", "--hours", "0.001"])
        .arg(&sweep)
        .output()
        .unwrap();
    ok(&o);
    let said = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        said.contains("train/Hopper-v5-a0.6/clone-s0: restored from the results folder"),
        "{said}"
    );
    let log = std::fs::read_to_string(out.join("logs/fork_Hopper-v5-a0.6_ours-s0.log")).unwrap();
    assert!(log.contains("--resume"), "{log}");
    assert!(
        log.contains(&format!("update={parked_at}")) && log.contains("resuming"),
        "the fork resumed from its parked checkpoint u{parked_at}: {log}"
    );
    if said.contains("stopped at the deadline") {
        assert!(said.contains("rerun to go on"), "{said}");
    }
    // Stage 3, without one: the sweep completes, and no parked copy is left.
    let o = anneal()
        .current_dir(repo())
        .args(["sweep", "run"])
        .arg(&sweep)
        .output()
        .unwrap();
    ok(&o);
    let said = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(said.contains("sweep staged: done"), "{said}");
    for seed in 0..2 {
        let kept = results.join(format!("runs/Hopper-v5-a0.6/ours-s{seed}"));
        assert!(kept.join("eval.json").is_file(), "{said}");
        assert!(!kept.join("in-progress").exists(), "{said}");
    }
    let metrics = std::fs::read_to_string(ours0.join("metrics.csv")).unwrap();
    let updates: Vec<u64> = metrics
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert!(
        updates.windows(2).all(|w| w[1] > w[0]) && *updates.last().unwrap() == 20300,
        "one row per logged update, in order, to the end: {updates:?}"
    );
}
