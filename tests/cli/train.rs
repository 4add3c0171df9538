//! `anneal train` end to end: a synthetic linear dataset (fast, no sidecar), resume after a
//! kill, bad input, and a collected Hopper dataset (behavior cloning, KL growth as τ decays).

use crate::util::{anneal, ok, repo};
use anneal_datasets::{Dataset, EpisodeInfo, Metadata};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn quick() -> PathBuf {
    repo().join("configs/quick.toml")
}

/// A linear system s' = 0.9 s + 0.1 a, r = −|s|², episodes of 50 steps (truncated), β = N(−0.5 s, 0.5²).
fn synthetic(path: &Path, n: usize, nan: bool) {
    let (od, ad) = (4usize, 2usize);
    let mut x: u64 = 12345;
    let mut rnd = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let (mut obs, mut act, mut rew, mut nobs) = (vec![], vec![], vec![], vec![]);
    let (mut term, mut trunc, mut ep, mut step, mut bm) = (vec![], vec![], vec![], vec![], vec![]);
    let mut eps = vec![];
    let mut s: Vec<f32> = (0..od).map(|_| rnd() as f32).collect();
    for i in 0..n {
        let k = (i % 50) as u32;
        if k == 0 {
            s = (0..od).map(|_| rnd() as f32).collect();
            eps.push(EpisodeInfo {
                id: (i / 50) as u32,
                start: i as u64,
                len: 50,
                ret: 0.0,
                seed: None,
                complete: true,
            });
        }
        let m: Vec<f32> = (0..ad).map(|j| -0.5 * s[j]).collect();
        let a: Vec<f32> = m.iter().map(|&v| v + 0.5 * (rnd() as f32)).collect();
        let mut s2 = s.clone();
        for j in 0..od {
            s2[j] = 0.9 * s[j] + 0.1 * a[j % ad];
        }
        obs.extend(&s);
        act.extend(&a);
        bm.extend(&m);
        rew.push(-(s.iter().map(|v| (v * v) as f64).sum::<f64>()));
        nobs.extend(&s2);
        term.push(false);
        trunc.push(k == 49);
        ep.push((i / 50) as u32);
        step.push(k);
        s = s2;
    }
    if nan {
        obs[7] = f32::NAN;
    }
    let ds = Dataset {
        meta: Metadata {
            env_id: "anneal/Linear-test".into(),
            obs_shape: vec![od],
            act_shape: vec![ad],
            act_low: vec![-1.0; ad],
            act_high: vec![1.0; ad],
            max_episode_steps: Some(50),
            source: "test".into(),
            command: "tests/train.rs".into(),
            alpha: None,
            seed: None,
            policy_hashes: vec![],
            behavior_std: Some(0.5),
            anneal_version: "test".into(),
            created_unix: 0,
            extra: vec![],
        },
        obs_dim: od,
        act_dim: ad,
        obs,
        actions: act,
        rewards: rew,
        next_obs: nobs,
        terminated: term,
        truncated: trunc,
        episode: ep,
        step,
        behavior_mean: Some(bm),
        behavior_log_std: None,
        episodes: eps,
    };
    ds.save(path).unwrap();
}

fn train(cfg: &Path, ds: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    anneal()
        .args(["train", "--quiet", "--config"])
        .arg(cfg)
        .arg("--dataset")
        .arg(ds)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn python(script: &str) -> String {
    let o = Command::new(sim_bridge::default_python())
        .args(["-c", script])
        .output()
        .unwrap();
    ok(&o);
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// TensorBoard's own reader (EventAccumulator) on `dir`: every scalar tag with its points
/// (step, value), and the stopping rule's tags.
fn tensorboard_scalars(dir: &Path) -> serde_json::Map<String, serde_json::Value> {
    let out = python(&format!(
        "import json\n\
         from tensorboard.backend.event_processing import event_accumulator as ea\n\
         a = ea.EventAccumulator({:?}, size_guidance={{ea.SCALARS: 0}})\n\
         a.Reload()\n\
         print(json.dumps({{t: [[s.step, s.value] for s in a.Scalars(t)] for t in a.Tags()['scalars']}}))\n",
        dir.display().to_string()
    ));
    match serde_json::from_str(out.trim()).unwrap() {
        serde_json::Value::Object(m) => m,
        v => panic!("{v}"),
    }
}

/// Every finite numeric cell of `csv` (except the step column) is a TensorBoard scalar
/// `prefix/column` at the row's step with the cell's value (as f32), and nothing else is.
fn assert_tensorboard_mirrors(
    tb: &serde_json::Map<String, serde_json::Value>,
    csv: &Path,
    step: &str,
    prefix: &str,
) {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let sc = head.iter().position(|h| *h == step).unwrap();
    let mut want: std::collections::BTreeMap<String, Vec<(i64, f32)>> = Default::default();
    for l in lines {
        let c: Vec<&str> = l.split(',').collect();
        let s: i64 = c[sc].parse().unwrap();
        for (i, cell) in c.iter().enumerate() {
            match cell.parse::<f64>() {
                Ok(v) if i != sc && v.is_finite() => want
                    .entry(format!("{prefix}/{}", head[i]))
                    .or_default()
                    .push((s, v as f32)),
                _ => {}
            }
        }
    }
    assert!(!want.is_empty(), "{}", csv.display());
    let got: std::collections::BTreeMap<String, Vec<(i64, f32)>> = tb
        .iter()
        .filter(|(t, _)| t.starts_with(&format!("{prefix}/")))
        .map(|(t, pts)| {
            let pts = pts
                .as_array()
                .unwrap()
                .iter()
                .map(|p| (p[0].as_i64().unwrap(), p[1].as_f64().unwrap() as f32))
                .collect();
            (t.clone(), pts)
        })
        .collect();
    assert_eq!(got, want, "TensorBoard's scalars vs {}", csv.display());
}

/// Each checkpoint of `run` by name with its `SHA256SUMS` (the hashes of all its files).
fn checkpoint_sums(run: &Path) -> Vec<(String, String)> {
    let mut v: Vec<(String, String)> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().into_owned();
            let sums = std::fs::read_to_string(e.path().join("SHA256SUMS"))
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            (name, sums)
        })
        .collect();
    v.sort();
    v
}

/// Hidden entries (a write in progress, or a dead writer's leftovers) in `dir`.
fn hidden_entries(dir: &Path) -> Vec<String> {
    match std::fs::read_dir(dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect(),
        Err(_) => vec![],
    }
}

/// Flips one bit in the middle of `path`; returns the original bytes.
fn flip_a_bit(path: &Path) -> Vec<u8> {
    let orig = std::fs::read(path).unwrap();
    let mut b = orig.clone();
    let i = b.len() / 2;
    b[i] ^= 0x10;
    std::fs::write(path, &b).unwrap();
    orig
}

fn actor_of(run: &Path) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("policy.json")).unwrap()).unwrap();
    v["actor"].clone()
}

#[test]
fn train_writes_a_run_and_resume_after_a_kill_equals_the_uninterrupted_run() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let a = dir.path().join("a");
    ok(&train(&quick(), &ds, &a, &["--seed", "3"]));
    for f in [
        "config.toml",
        "run.json",
        "metrics.csv",
        "selection.json",
        "policy.json",
        "curves.png",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    let sel: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("selection.json")).unwrap()).unwrap();
    assert!(sel["reason"].as_str().unwrap().contains("y/x"), "{sel}");
    // run.json records the machine it was trained on.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("run.json")).unwrap()).unwrap();
    assert!(
        info["machine"]["gemm"].is_string() && info["machine"]["cpu"].is_string(),
        "{info}"
    );
    let ck = a.join("checkpoints");
    // A checkpoint at the end of behavior cloning and at every τ change: J = 400, I = 200.
    for u in [400u64, 600, 800, 1000, 1200] {
        let m: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(ck.join(format!("u{u:010}/manifest.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(m["kind"], "tau-change");
        assert!(ck.join(format!("u{u:010}/actor.bpk")).exists());
    }
    let rows = std::fs::read_to_string(a.join("metrics.csv"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(rows, 1 + 1400 / 50);

    // The same run, killed after its first checkpoints, then resumed.
    let b = dir.path().join("b");
    let mut child = anneal()
        .args(["train", "--quiet", "--seed", "3", "--config"])
        .arg(quick())
        .arg("--dataset")
        .arg(&ds)
        .arg("--out")
        .arg(&b)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !b.join("checkpoints").join(format!("u{:010}", 600)).exists() {
        assert!(t0.elapsed().as_secs() < 120, "no checkpoint appeared");
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before it could be killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!b.join("selection.json").exists(), "killed before the end");
    let o = anneal().args(["eval", "--run"]).arg(&b).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("stopped before its end; continue it with `anneal train --resume`"),
        "{err}"
    );
    let again = train(&quick(), &ds, &b, &["--seed", "3"]);
    assert!(
        !again.status.success(),
        "an existing run is not overwritten without --resume"
    );
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    ok(&train(&quick(), &ds, &b, &["--seed", "3", "--resume"]));
    assert_eq!(
        actor_of(&a),
        actor_of(&b),
        "resumed run differs from the uninterrupted one"
    );
    let ma = std::fs::read_to_string(a.join("metrics.csv")).unwrap();
    let mb = std::fs::read_to_string(b.join("metrics.csv")).unwrap();
    let strip = |t: &str| {
        t.lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect::<Vec<_>>()
    };
    assert_eq!(strip(&ma), strip(&mb), "metrics (without updates/s) differ");
    // Byte for byte: every checkpoint (parameter ids and optimiser states included) and the
    // answer; the killed run's unfinished checkpoint left nothing behind.
    assert_eq!(checkpoint_sums(&a), checkpoint_sums(&b));
    for f in ["policy.json", "config.toml"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    assert_eq!(hidden_entries(&b.join("checkpoints")), Vec::<String>::new());
    // TensorBoard sees metrics.csv in both, the resumed run without stale or repeated points
    // (its event file was rewritten from the metrics cut back to the checkpoint), and the
    // stopping rule's event where selection.json says it fired (and none if it did not).
    for run in [&a, &b] {
        let tb = tensorboard_scalars(run);
        assert_tensorboard_mirrors(&tb, &run.join("metrics.csv"), "update", "train");
        match sel["stop"]["triggered_at"].as_i64() {
            Some(fired) => {
                let ratio = sel["stop"]["ratio"].as_f64().unwrap() as f32;
                let pts = tb["rule/var_ratio"].as_array().unwrap();
                assert_eq!(pts.len(), 1, "{}: {pts:?}", run.display());
                assert_eq!(pts[0][0].as_i64(), Some(fired));
                assert_eq!(pts[0][1].as_f64().unwrap() as f32, ratio);
            }
            None => assert!(!tb.contains_key("rule/var_ratio"), "{}", run.display()),
        }
    }
}

#[test]
fn bad_input_is_refused_with_a_clear_error() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 600, false);
    let err = |o: &std::process::Output| {
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!e.contains("panicked"), "{e}");
        e
    };
    let cfg = dir.path().join("typo.toml");
    std::fs::write(&cfg, "tau0 = 1.0\nbatch_sise = 10\n").unwrap();
    let e = err(&train(&cfg, &ds, &dir.path().join("r1"), &[]));
    assert!(e.contains("batch_sise"), "{e}");
    assert!(e.starts_with("error: --config "), "{e}");
    assert_eq!(
        e.matches(cfg.to_str().unwrap()).count(),
        1,
        "the path once: {e}"
    );

    let cfg = dir.path().join("hopper.toml");
    std::fs::write(&cfg, "obs_dim = 11\nact_dim = 3\n").unwrap();
    let e = err(&train(&cfg, &ds, &dir.path().join("r2"), &[]));
    assert!(e.contains("11 observation") && e.contains("has 4"), "{e}");

    let nan = dir.path().join("nan.anneal");
    synthetic(&nan, 600, true);
    let e = err(&train(&quick(), &nan, &dir.path().join("r3"), &[]));
    assert!(e.contains("non-finite observation"), "{e}");
    assert!(!e.contains("data: data:"), "{e}");

    // One line, in the file's terms: the duplicate key named with its line; a missing file's
    // OS error said once.
    let cfg = dir.path().join("twice.toml");
    std::fs::write(&cfg, "tau0 = 1.0\nbatch_size = 10\ntau0 = 2.0\n").unwrap();
    let e = err(&train(&cfg, &ds, &dir.path().join("r5"), &[]));
    assert!(e.contains("line 3, column 1: duplicate key `tau0`"), "{e}");
    assert_eq!(e.trim().lines().count(), 1, "{e}");
    let absent = dir.path().join("absent.anneal");
    let e = err(&train(&quick(), &absent, &dir.path().join("r6"), &[]));
    assert!(e.starts_with("error: --dataset: "), "{e}");
    assert_eq!(e.matches("absent.anneal").count(), 1, "{e}");
    assert_eq!(e.matches("os error 2").count(), 1, "{e}");

    // Divergence: absurd learning rates blow the critics up; the error names the update and
    // the last good checkpoint, which is kept.
    let cfg = dir.path().join("diverge.toml");
    std::fs::write(
        &cfg,
        "total_updates = 2000\nbc_updates = 100\nvar_window = 50\ntau_every = 100\ncritic_hidden = [32, 32]\n\
         critic_lr = 1000.0\nactor_lr = 1000.0\ngamma = 1.0\npolyak = 1.0\nmax_abs_loss = 1e6\ncheckpoint_every = 1\n",
    )
    .unwrap();
    let out = dir.path().join("r4");
    let e = err(&train(&cfg, &ds, &out, &[]));
    assert!(
        e.contains("diverged at update") && e.contains("last good checkpoint"),
        "{e}"
    );
    let named = e
        .split("the last good checkpoint is ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .expect("the error names a checkpoint");
    assert!(
        Path::new(named).join("actor.bpk").exists(),
        "the last good checkpoint {named} is kept: {e}"
    );
    // The outcome is recorded: selection.json names that checkpoint and where it diverged.
    let sel: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("selection.json")).unwrap())
            .unwrap();
    assert_eq!(sel["checkpoint"].as_str().unwrap(), named, "{sel}");
    let at = sel["diverged_at"].as_u64().expect("diverged_at");
    assert!(
        e.contains(&format!("diverged at update {at}")),
        "{e} / {sel}"
    );
    assert!(sel["selected_update"].as_u64().unwrap() <= at);
    assert!(out.join("policy.json").exists());

    // A continuation run whose stopping rule fired before it diverged keeps the rule's pick
    // as its answer, and the J its gate chose (forks from its end of cloning need it): τ = 0
    // after a gated cloning of J = 100 lets π drift from β until the KL passes the (here
    // tiny) divergence limit of 5, and a threshold of 1e-9 fires the rule at the first update
    // after J.
    let cfg = dir.path().join("fire-then-diverge.toml");
    std::fs::write(
        &cfg,
        "total_updates = 3000\nbc_updates = 50\nbc_gate_tol = 1e-12\nbc_gate_window = 50\n\
         bc_gate_max = 100\nvar_window = 50\ntau_every = 100\ncritic_hidden = [32, 32]\n\
         actor_lr = 0.5\ntau0 = 0.0\nmax_abs_loss = 5.0\ncheckpoint_every = 10\n\
         var_threshold = 1e-9\nstop_at_trigger = false\n",
    )
    .unwrap();
    let out = dir.path().join("r5");
    let e = err(&train(&cfg, &ds, &out, &[]));
    assert!(e.contains("diverged at update"), "{e}");
    let sel: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("selection.json")).unwrap())
            .unwrap();
    assert!(sel["diverged_at"].as_u64().unwrap() > 100, "{sel}");
    assert_eq!(sel["stop"]["triggered_at"], 100, "{sel}");
    assert_eq!(sel["selected_update"], 100, "{sel}");
    assert_eq!(sel["bc_end"], 100, "{sel}");
    assert!(
        sel["reason"]
            .as_str()
            .unwrap()
            .contains("its pick u100 is the answer"),
        "{sel}"
    );
}

#[test]
fn runs_cannot_be_mixed_resumed_on_other_inputs_or_sized_beyond_the_machine() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let refused = |o: &std::process::Output, what: &str| {
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(
            !o.status.success(),
            "accepted, expected a refusal naming {what:?}"
        );
        assert!(e.contains(what), "expected {what:?} in: {e}");
        assert!(!e.contains("panicked") && !e.contains("backtrace"), "{e}");
        assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
    };

    // Two commands on one run directory: the second is refused, naming the first.
    let a = dir.path().join("a");
    let mut first = anneal()
        .args(["train", "--quiet", "--config"])
        .arg(quick())
        .arg("--dataset")
        .arg(&ds)
        .arg("--out")
        .arg(&a)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !a.join("run.json").exists() {
        assert!(t0.elapsed().as_secs() < 60, "the first run did not start");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    let second = train(&quick(), &ds, &a, &["--resume"]);
    assert!(
        first.try_wait().unwrap().is_none(),
        "the first run ended too soon to test"
    );
    refused(&second, "in use by another anneal command");
    assert!(
        String::from_utf8_lossy(&second.stderr).contains(&format!("pid {}", first.id())),
        "{}",
        String::from_utf8_lossy(&second.stderr)
    );
    assert!(
        first.wait().unwrap().success(),
        "the first run is not disturbed"
    );

    // Resume with inputs that change the result: another dataset (same shape), backend, seed.
    let other = dir.path().join("other.anneal");
    synthetic(&other, 2500, false);
    refused(
        &train(&quick(), &other, &a, &["--resume"]),
        "the dataset's content differs",
    );
    refused(
        &train(&quick(), &ds, &a, &["--resume", "--backend", "flex"]),
        "--backend was fused, now flex",
    );
    refused(
        &train(&quick(), &ds, &a, &["--resume", "--seed", "9"]),
        "--seed was 0, now 9",
    );
    // The same dataset copied elsewhere is the same data.
    let copy = dir.path().join("copy.anneal");
    std::fs::copy(&ds, &copy).unwrap();
    ok(&train(&quick(), &copy, &a, &["--resume"]));

    // Values no run can use are refused before anything is written.
    for (i, (line, what)) in [
        ("actor_lr = nan", "actor_lr must be positive and finite"),
        ("critic_lr = inf", "critic_lr must be positive and finite"),
        (
            "behavior_lr = -0.001",
            "behavior_lr must be positive and finite",
        ),
        ("batch_size = 100000000", "lower batch_size = 100000000"),
        // Memory from all the sizes, not the batch alone.
        (
            "critic_hidden = [100000, 100000]",
            "lower critic_hidden = [100000, 100000] with num_critics = 4",
        ),
        (
            "policy = \"mlp\"\npolicy_hidden = [200000, 200000]",
            "lower policy_hidden = [200000, 200000]",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let cfg = dir.path().join(format!("bad{i}.toml"));
        std::fs::write(&cfg, format!("{line}\n")).unwrap();
        let out = dir.path().join(format!("bad{i}"));
        refused(&train(&cfg, &ds, &out, &[]), what);
        assert!(!out.exists(), "{line}: no run directory is left");
    }
}

#[test]
fn on_a_collected_hopper_dataset_bc_recovers_beta_and_kl_grows_as_tau_decays() {
    let dir = crate::util::tempdir().unwrap();
    let ds_path = dir.path().join("h.anneal");
    let o = anneal()
        .args([
            "collect",
            "--env",
            "Hopper-v5",
            "--alpha",
            "0.6",
            "--samples",
            "4000",
            "--expert",
        ])
        .arg(repo().join("assets/experts/Hopper-v5.json"))
        .arg("--out")
        .arg(&ds_path)
        .output()
        .unwrap();
    ok(&o);
    let ds = Dataset::load(&ds_path).unwrap();
    let bm = ds
        .behavior_mean
        .clone()
        .expect("collected data records β's mean");

    // Every episode ends with a flag, those cut by the end of collection truncated.
    let cut: Vec<_> = ds.episodes.iter().filter(|e| !e.complete).collect();
    assert!(
        !cut.is_empty(),
        "4000 transitions of 5 envs end inside episodes"
    );
    for e in &ds.episodes {
        let last = (e.start + e.len as u64 - 1) as usize;
        assert!(
            ds.terminated[last] != ds.truncated[last],
            "episode {}",
            e.id
        );
        assert!(e.complete || ds.truncated[last], "cut episode {}", e.id);
    }
    // Exported to Minari and split into episodes at the flags, as d3rlpy splits them: no
    // transition is lost, and each Minari episode is one of ours.
    let minari = dir.path().join("minari");
    ok(&anneal()
        .args(["dataset", "export-minari"])
        .arg(&ds_path)
        .args(["--dataset-id", "anneal/hopper-test-v0", "--root"])
        .arg(&minari)
        .output()
        .unwrap());
    let seen = python(&format!(
        "import os, json, numpy as np\n\
         os.environ['MINARI_DATASETS_PATH'] = {:?}\n\
         import minari\n\
         d = minari.load_dataset('anneal/hopper-test-v0')\n\
         eps = list(d.iterate_episodes())\n\
         ends = [bool(e.terminations[-1] or e.truncations[-1]) for e in eps]\n\
         inner = sum(int(e.terminations[:-1].sum() + e.truncations[:-1].sum()) for e in eps)\n\
         term = np.concatenate([e.terminations for e in eps])\n\
         tout = np.concatenate([e.truncations for e in eps])\n\
         kept = int(np.flatnonzero(term | tout)[-1] + 1)\n\
         print(json.dumps([d.total_episodes, d.total_steps, all(ends), inner, kept]))\n",
        minari.display().to_string()
    ));
    let n_eps = ds.episodes.len();
    assert_eq!(
        serde_json::from_str::<serde_json::Value>(seen.trim()).unwrap(),
        serde_json::json!([n_eps, 4000, true, 0, 4000]),
        "Minari's episodes (count, steps, all flagged, flags inside, rows up to the last flag)"
    );
    // The Python reader (anneal_sim.io) reads the same columns as the Rust one.
    let py = python(&format!(
        "import json\n\
         from anneal_sim.io import load_dataset\n\
         d = load_dataset({:?})\n\
         print(json.dumps([len(d), d.meta['env_id'], d.meta['alpha'], float(d.rewards.sum()), \
         float(d.observations.astype('float64').sum()), int(d.truncated.sum()), int(d.terminated.sum()), \
         float(d.behavior_mean.astype('float64').sum()), len(d.episodes)]))\n",
        ds_path.display().to_string()
    ));
    let v: serde_json::Value = serde_json::from_str(py.trim()).unwrap();
    let f64sum = |x: &[f32]| x.iter().map(|&v| v as f64).sum::<f64>();
    let close =
        |a: &serde_json::Value, b: f64| (a.as_f64().unwrap() - b).abs() <= 1e-9 * b.abs().max(1.0);
    assert_eq!(v[0], 4000);
    assert_eq!(v[1], "Hopper-v5");
    assert_eq!(v[2], 0.6);
    assert!(close(&v[3], ds.rewards.iter().sum()), "{v}");
    assert!(close(&v[4], f64sum(&ds.obs)), "{v}");
    assert_eq!(v[5], ds.truncated.iter().filter(|&&t| t).count());
    assert_eq!(v[6], ds.terminated.iter().filter(|&&t| t).count());
    assert!(close(&v[7], f64sum(&bm)), "{v}");
    assert_eq!(v[8], n_eps);

    let bc = dir.path().join("bc");
    ok(&train(&quick(), &ds_path, &bc, &["--algo", "bc"]));
    // `anneal reproduce --collect`: the dataset collected again from its header is the same,
    // transition for transition, and so is BC's training.
    let o = anneal()
        .arg("reproduce")
        .arg(&bc)
        .args(["--updates", "400", "--collect"])
        .output()
        .unwrap();
    ok(&o);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("collected again: 4000 identical transitions")
            && text.contains("reproduces here"),
        "{text}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bc.join("policy.json")).unwrap()).unwrap();
    let lin: anneal_datasets::policy::LinearPolicy =
        serde_json::from_value(v["linear"].clone()).unwrap();
    let (mut err, mut scale) = (0.0f64, 0.0f64);
    let mut out = vec![0.0f32; ds.act_dim];
    for i in 0..ds.len() {
        lin.mean_into(&ds.obs[i * ds.obs_dim..(i + 1) * ds.obs_dim], &mut out);
        for j in 0..ds.act_dim {
            let t = bm[i * ds.act_dim + j] as f64;
            err += (out[j] as f64 - t).powi(2);
            scale += t * t;
        }
    }
    let rel = (err / scale).sqrt();
    assert!(
        rel < 0.35,
        "BC mean is {rel:.3} (relative RMS) away from β's"
    );

    let cont = dir.path().join("cont");
    // With evaluation in the background every 700 updates (it must not change training).
    ok(&train(
        &quick(),
        &ds_path,
        &cont,
        &["--eval-every", "700", "--eval-episodes", "2"],
    ));
    let during = std::fs::read_to_string(cont.join("eval-during.csv")).unwrap();
    let updates: Vec<&str> = during
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(updates, vec!["700", "1400"], "{during}");

    // Background evaluation survives a kill: the same run with an evaluation every 100
    // updates, killed -9 after its checkpoint u800 (evaluations queued and not yet written
    // then), resumed, writes eval-during.csv row for row as the uninterrupted run (but the
    // wall-time column), and leaves nothing queued.
    let during_args = ["--eval-every", "100", "--eval-episodes", "2"];
    let whole = dir.path().join("during-whole");
    ok(&train(&quick(), &ds_path, &whole, &during_args));
    let killed = dir.path().join("during-killed");
    let mut child = anneal()
        .args(["train", "--quiet", "--config"])
        .arg(quick())
        .arg("--dataset")
        .arg(&ds_path)
        .arg("--out")
        .arg(&killed)
        .args(during_args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !killed.join("checkpoints/u0000000800").exists() {
        assert!(t0.elapsed().as_secs() < 300, "no checkpoint u800 appeared");
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before it could be killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let rows_at_kill = std::fs::read_to_string(killed.join("eval-during.csv"))
        .unwrap_or_default()
        .lines()
        .count()
        .saturating_sub(1);
    let queued_at_kill = std::fs::read_dir(killed.join("eval-pending"))
        .map(|d| d.count())
        .unwrap_or(0);
    ok(&train(
        &quick(),
        &ds_path,
        &killed,
        &[during_args.as_slice(), &["--resume"]].concat(),
    ));
    let no_wall_time = |run: &Path| -> Vec<String> {
        std::fs::read_to_string(run.join("eval-during.csv"))
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    let (w, k) = (no_wall_time(&whole), no_wall_time(&killed));
    assert_eq!(w.len(), 1 + 14, "{w:?}");
    assert_eq!(
        w, k,
        "killed with {rows_at_kill} rows written and {queued_at_kill} queued, then resumed"
    );
    assert!(
        !killed.join("eval-pending").exists(),
        "nothing stays queued"
    );
    eprintln!("eval-during: killed with {rows_at_kill} rows written, {queued_at_kill} queued");
    let tb = tensorboard_scalars(&cont);
    assert_tensorboard_mirrors(&tb, &cont.join("metrics.csv"), "update", "train");
    assert_tensorboard_mirrors(&tb, &cont.join("eval-during.csv"), "update", "eval");
    let stop: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cont.join("selection.json")).unwrap())
            .unwrap();
    let stop = &stop["stop"];
    assert!(
        stop.is_object(),
        "the rule fires on this data with the quick profile: {stop}"
    );
    for (tag, want) in [
        ("rule/var_ratio", stop["ratio"].as_f64().unwrap()),
        ("rule/tau", stop["tau"].as_f64().unwrap()),
        (
            "rule/selected_update",
            stop["selected_update"].as_f64().unwrap(),
        ),
    ] {
        let pts = tb[tag].as_array().unwrap();
        assert_eq!(pts.len(), 1, "{tag}: {pts:?}");
        assert_eq!(pts[0][0].as_u64(), stop["triggered_at"].as_u64(), "{tag}");
        assert_eq!(pts[0][1].as_f64().unwrap() as f32, want as f32, "{tag}");
    }
    let text = std::fs::read_to_string(cont.join("metrics.csv")).unwrap();
    let mut by_tau: Vec<(f64, Vec<f64>)> = Vec::new();
    for l in text.lines().skip(1) {
        let c: Vec<&str> = l.split(',').collect();
        let Ok(tau) = c[2].parse::<f64>() else {
            continue;
        };
        if !tau.is_finite() {
            continue;
        }
        let kl: f64 = c[7].parse().unwrap();
        match by_tau.last_mut() {
            Some((t, v)) if *t == tau => v.push(kl),
            _ => by_tau.push((tau, vec![kl])),
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(by_tau.len() >= 4, "{by_tau:?}");
    let first = mean(&by_tau[0].1);
    let last = mean(&by_tau.last().unwrap().1);
    assert!(
        last > 2.0 * first && last > first + 0.05,
        "KL should grow as τ decays: {by_tau:?}"
    );

    // anneal eval --run: every checkpoint, and the result does not depend on the pool's shape.
    let eval = |workers: &str, envs: &str| {
        let o = anneal()
            .args(["eval", "--run"])
            .arg(&cont)
            .args(["--episodes", "3", "--seed", "5", "--workers", workers])
            .args(["--envs-per-worker", envs])
            .output()
            .unwrap();
        ok(&o);
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(cont.join("eval.json")).unwrap())
                .unwrap();
        v
    };
    let a = eval("1", "3");
    let b = eval("2", "1");
    let cks = a["checkpoints"].as_array().unwrap();
    // J = 400, I = 200, 1400 updates: a periodic checkpoint during BC (its policy is kept as a
    // point of the curve), the end of BC, four τ changes and the final policy.
    let updates: Vec<u64> = cks.iter().map(|c| c["update"].as_u64().unwrap()).collect();
    assert_eq!(updates, vec![200, 400, 600, 800, 1000, 1200, 1400]);
    assert_eq!(cks.iter().filter(|c| c["selected"] == true).count(), 1);
    for c in cks {
        assert_eq!(c["returns"].as_array().unwrap().len(), 3);
        assert!(c["mean"].as_f64().unwrap().is_finite());
    }
    assert_eq!(
        a["checkpoints"], b["checkpoints"],
        "1×3 and 2×1 envs must agree"
    );
    assert!(cont.join("eval.png").exists() && cont.join("eval.csv").exists());
    // The run directory in Python (anneal_sim.io.load_run), as plain tables.
    let py = python(&format!(
        "import json, math\n\
         from anneal_sim.io import load_run\n\
         r = load_run({:?})\n\
         m = r.metrics\n\
         print(json.dumps([[int(u) for u in m['update']], sum(math.isinf(t) for t in m['tau']), \
         r.selection['selected_update'], r.checkpoints, [int(u) for u in r.evaluation['update']], \
         int(r.evaluation['selected'].sum()), [int(u) for u in r.eval_during['update']], r.run['algo'], \
         r.config['total_updates']]))\n",
        cont.display().to_string()
    ));
    let v: serde_json::Value = serde_json::from_str(py.trim()).unwrap();
    let sel: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cont.join("selection.json")).unwrap())
            .unwrap();
    let logged: Vec<u64> = (1..=28).map(|k| 50 * k).collect();
    assert_eq!(v[0], serde_json::json!(logged));
    assert_eq!(
        v[1], 8,
        "τ = inf in the 8 rows of behavior cloning (J = 400)"
    );
    assert_eq!(v[2], sel["selected_update"]);
    assert_eq!(v[3], serde_json::json!(updates));
    assert_eq!(v[4], serde_json::json!(updates));
    assert_eq!(v[5], 1);
    assert_eq!(v[6], serde_json::json!([700, 1400]));
    assert_eq!(v[7], "continuation");
    assert_eq!(v[8], 1400);

    // anneal compare: BC has not been evaluated yet, which is a clear error; then a table.
    let o = anneal()
        .arg("compare")
        .arg(&cont)
        .arg(&bc)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("anneal eval --run"));
    let o = anneal()
        .args(["eval", "--run"])
        .arg(&bc)
        .args(["--episodes", "3", "--checkpoints", "selected"])
        .output()
        .unwrap();
    ok(&o);
    let md = dir.path().join("table.md");
    let o = anneal()
        .arg("compare")
        .arg(&cont)
        .arg(&bc)
        .arg("--markdown")
        .arg(&md)
        .output()
        .unwrap();
    ok(&o);
    let table = std::fs::read_to_string(&md).unwrap();
    assert!(
        table.contains("Ours (continuation)") && table.contains("BC") && table.contains("**"),
        "{table}"
    );
    assert!(table.contains("| h |"), "the dataset's row: {table}");
    // Runs are grouped by their data's content, not their file's name: BC on other data in
    // another file called h.anneal gets a row of its own, each named with its hash; BC on a
    // copy of the same data elsewhere shares the first run's row.
    let other_dir = dir.path().join("other");
    std::fs::create_dir_all(&other_dir).unwrap();
    let other_ds = other_dir.join("h.anneal");
    ok(&anneal()
        .args([
            "collect",
            "--env",
            "Hopper-v5",
            "--alpha",
            "0.6",
            "--samples",
            "2000",
        ])
        .args(["--seed", "1", "--expert"])
        .arg(repo().join("assets/experts/Hopper-v5.json"))
        .arg("--out")
        .arg(&other_ds)
        .output()
        .unwrap());
    let copy_dir = dir.path().join("copy");
    std::fs::create_dir_all(&copy_dir).unwrap();
    let copy_ds = copy_dir.join("h.anneal");
    std::fs::copy(&ds_path, &copy_ds).unwrap();
    let mut same_name = vec![bc.clone()];
    for (name, data) in [("bc-other", &other_ds), ("bc-copy", &copy_ds)] {
        let run = dir.path().join(name);
        ok(&train(
            &quick(),
            data,
            &run,
            &["--algo", "bc", "--seed", "1"],
        ));
        ok(&anneal()
            .args(["eval", "--run"])
            .arg(&run)
            .args(["--episodes", "2", "--checkpoints", "selected"])
            .output()
            .unwrap());
        same_name.push(run);
    }
    let same = anneal().arg("compare").args(&same_name).output().unwrap();
    ok(&same);
    let text = String::from_utf8_lossy(&same.stdout).into_owned();
    let sha = |p: &Path| Dataset::load(p).unwrap().content_sha256()[..12].to_string();
    let (first, second) = (sha(&ds_path), sha(&other_ds));
    assert_ne!(first, second);
    assert!(
        text.contains(&format!("h (sha256 {first})"))
            && text.contains(&format!("h (sha256 {second})")),
        "two datasets called h, two rows: {text}"
    );
    assert!(
        text.contains("(n=2)") && text.contains("(n=1)"),
        "the copy shares a row: {text}"
    );
    // Beyond mean ± std: the IQM with its bootstrap interval (one seed: no spread) and the
    // probability of improvement, in the terminal and the markdown.
    let stdout = String::from_utf8_lossy(&o.stdout);
    for text in [&table, &stdout.to_string()] {
        assert!(text.contains("IQM over seeds"), "{text}");
        assert!(text.contains("h: P(Ours > BC) = "), "{text}");
        assert!(
            text.contains("h: Ours' stopping rule picked within"),
            "{text}"
        );
    }
    let sel = |run: &Path| -> f64 {
        let ev: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
        ev["checkpoints"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["selected"] == true)
            .unwrap()["mean"]
            .as_f64()
            .unwrap()
    };
    let (x, y) = (sel(&cont), sel(&bc));
    let want = if x > y {
        "1.00 [1.00, 1.00]"
    } else if x < y {
        "0.00 [0.00, 0.00]"
    } else {
        "0.50 [0.50, 0.50]"
    };
    assert!(
        table.contains(&format!("h: P(Ours > BC) = {want}")),
        "{x} vs {y}: {table}"
    );

    // The evaluation is in the run's SHA256SUMS too: an edited eval.json is refused by
    // `compare`, and `eval --run` (which checks the training's files, not the evaluation it
    // replaces) mends it.
    let sums = std::fs::read_to_string(bc.join("SHA256SUMS")).unwrap();
    assert!(
        sums.contains("  eval.json\n") && sums.contains("  eval.csv\n"),
        "{sums}"
    );
    let p = bc.join("eval.json");
    let edited = std::fs::read_to_string(&p)
        .unwrap()
        .replacen("\"mean\": ", "\"mean\": 1", 1);
    std::fs::write(&p, edited).unwrap();
    let o = anneal()
        .arg("compare")
        .arg(&cont)
        .arg(&bc)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("eval.json does not match its checksum"),
        "{err}"
    );
    ok(&anneal()
        .args(["eval", "--run"])
        .arg(&bc)
        .args(["--episodes", "3", "--checkpoints", "selected"])
        .output()
        .unwrap());
    ok(&anneal()
        .arg("compare")
        .arg(&cont)
        .arg(&bc)
        .output()
        .unwrap());
}

#[test]
fn kill_9_at_checkpoint_time_loses_nothing_and_damaged_checkpoints_are_refused() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    // A checkpoint every 25 updates, so that kills land while one is being written.
    let cfg = dir.path().join("often.toml");
    std::fs::write(
        &cfg,
        "algo = \"continuation\"\ntotal_updates = 600\nbc_updates = 200\ntau_every = 100\n\
         tau0 = 10.0\ntau_decay = 0.5\ncritic_hidden = [64, 64]\nvar_window = 100\n\
         log_every = 25\ncheckpoint_every = 25\nstop_at_trigger = false\n",
    )
    .unwrap();
    let a = dir.path().join("a");
    ok(&train(&cfg, &ds, &a, &["--seed", "5"]));
    assert!(!checkpoint_sums(&a).is_empty());

    // SIGKILL the moment a checkpoint (or a pruned rewrite of one) is being written, that is
    // while checkpoints/ holds a hidden temporary directory, and resume; again and again.
    let b = dir.path().join("b");
    let mut kills = 0;
    for round in 0..8 {
        let mut c = anneal();
        c.args(["train", "--quiet", "--seed", "5", "--config"])
            .arg(&cfg)
            .arg("--dataset")
            .arg(&ds)
            .arg("--out")
            .arg(&b);
        if round > 0 {
            c.arg("--resume");
        }
        let mut child = c
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let t0 = std::time::Instant::now();
        let ck = b.join("checkpoints");
        loop {
            if child.try_wait().unwrap().is_some() {
                break;
            }
            if !hidden_entries(&ck).is_empty() {
                child.kill().unwrap();
                kills += 1;
                break;
            }
            assert!(
                t0.elapsed().as_secs() < 120,
                "round {round} neither ended nor wrote"
            );
        }
        child.wait().unwrap();
    }
    eprintln!("{kills} kills while a checkpoint was being written");
    assert!(kills >= 1, "no kill landed at checkpoint time");
    ok(&train(&cfg, &ds, &b, &["--seed", "5", "--resume"]));
    assert_eq!(
        checkpoint_sums(&a),
        checkpoint_sums(&b),
        "killed run's checkpoints differ"
    );
    assert_eq!(
        std::fs::read(a.join("policy.json")).unwrap(),
        std::fs::read(b.join("policy.json")).unwrap()
    );
    assert_eq!(hidden_entries(&b.join("checkpoints")), Vec::<String>::new());

    // A damaged or altered checkpoint or run file is refused by name, before it is used.
    let last = b.join("checkpoints").join("u0000000600");
    let resume = || train(&cfg, &ds, &b, &["--seed", "5", "--resume"]);
    for (file, says) in [
        (
            last.join("critic-fused.bin"),
            "critic-fused.bin does not match its checksum",
        ),
        (
            last.join("actor.bpk"),
            "actor.bpk does not match its checksum",
        ),
        (
            last.join("state.json"),
            "state.json does not match its checksum",
        ),
        (b.join("run.json"), "run.json does not match its checksum"),
        (
            b.join("config.toml"),
            "config.toml does not match its checksum",
        ),
    ] {
        let orig = flip_a_bit(&file);
        let o = resume();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(says),
            "{}: {err}",
            file.display()
        );
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        std::fs::write(&file, orig).unwrap();
    }
    std::fs::write(last.join("notes.txt"), "mine").unwrap();
    let o = resume();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("notes.txt is not in SHA256SUMS"), "{err}");
    std::fs::remove_file(last.join("notes.txt")).unwrap();
    ok(&resume());

    // The baselines' own files (the VAE, the perturbation model, CQL's scalars, every
    // optimiser) are as reproducible.
    let small = dir.path().join("small.toml");
    std::fs::write(
        &small,
        "total_updates = 60\ncritic_hidden = [32, 32]\nvae_hidden = [32, 32]\n\
         bcq_perturb_hidden = [32, 32]\ncql_bc_warmup = 20\nbc_updates = 20\nvar_window = 10\nlog_every = 30\ncheckpoint_every = 30\n",
    )
    .unwrap();
    for algo in ["bcq", "cql"] {
        let runs: Vec<PathBuf> = (0..2)
            .map(|i| dir.path().join(format!("{algo}{i}")))
            .collect();
        for r in &runs {
            ok(&train(&small, &ds, r, &["--seed", "2", "--algo", algo]));
        }
        assert_eq!(
            checkpoint_sums(&runs[0]),
            checkpoint_sums(&runs[1]),
            "{algo}"
        );
    }
}

#[test]
fn a_fork_at_the_end_of_cloning_equals_the_run_that_continued_and_the_gate_records_its_j() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let base = "total_updates = 900\nbc_updates = 300\ntau_every = 100\ntau0 = 10.0\n\
                tau_decay = 0.5\ncritic_hidden = [64, 64]\nvar_window = 100\nlog_every = 50\n\
                checkpoint_every = 100\nstop_at_trigger = false\n";
    let cfg = dir.path().join("fork.toml");
    std::fs::write(&cfg, base).unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        ok(&train(&cfg, &ds, &out, extra));
        out
    };
    let a = run("ours", &["--seed", "4"]);
    let c = run("constant", &["--seed", "4", "--algo", "constant"]);
    let j = a.join("checkpoints/u0000000300");
    // The end of cloning keeps its training state after the run has moved on.
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(j.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(
        (m["resumable"].as_bool(), m["tau_trained"].is_null()),
        (Some(true), true)
    );

    // Forked there (the seed is the source run's), each equals the run that went on from
    // there: Ours itself, and Constant τ trained from scratch.
    let from = j.to_str().unwrap();
    let f1 = run("fork-ours", &["--from", from]);
    let f2 = run("fork-constant", &["--from", from, "--algo", "constant"]);
    let from_j = |run: &Path| -> Vec<(String, String)> {
        checkpoint_sums(run)
            .into_iter()
            .filter(|(n, _)| n.as_str() >= "u0000000300")
            .collect()
    };
    for (fork, whole) in [(&f1, &a), (&f2, &c)] {
        assert_eq!(checkpoint_sums(fork), from_j(whole), "{}", fork.display());
        assert_eq!(
            std::fs::read(fork.join("policy.json")).unwrap(),
            std::fs::read(whole.join("policy.json")).unwrap()
        );
    }
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(f2.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["forked_from"].as_str(), Some(from));

    // Only from the end of cloning, on the same terms.
    let refused = |name: &str, cfg: &Path, extra: &[&str], says: &str| {
        let o = train(cfg, &ds, &dir.path().join(name), extra);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(says), "{name}: {e}");
        assert!(
            !dir.path().join(name).exists(),
            "{name}: a refused fork leaves no directory"
        );
    };
    let later = a.join("checkpoints/u0000000400");
    refused(
        "r0",
        &cfg,
        &["--from", a.to_str().unwrap()],
        "not a checkpoint (RUN/checkpoints/uNNNNNNNNNN with a manifest.json); it is a run directory",
    );
    refused(
        "r1",
        &cfg,
        &["--from", later.to_str().unwrap()],
        "is not the end of its run's behavior cloning",
    );
    refused(
        "r2",
        &cfg,
        &["--from", from, "--seed", "5"],
        "--seed was 4, now 5",
    );
    let other = dir.path().join("other.toml");
    std::fs::write(&other, format!("{base}critic_lr = 0.0007\n")).unwrap();
    refused(
        "r3",
        &other,
        &["--from", from],
        "differs in what shaped the cloning (critic_lr",
    );
    refused(
        "r4",
        &cfg,
        &["--from", from, "--algo", "bcq"],
        "continuation family",
    );
    let short = dir.path().join("short.toml");
    std::fs::write(
        &short,
        base.replace("total_updates = 900", "total_updates = 300"),
    )
    .unwrap();
    refused(
        "r5",
        &short,
        &["--from", from],
        "leaves nothing to train after u300",
    );

    // The convergence gate: cloning goes on past bc_updates until mean Q settles (or the
    // cap); the run records its J, the stages follow it, and a run killed mid-cloning and
    // resumed decides the same J.
    let gated = dir.path().join("gated.toml");
    std::fs::write(
        &gated,
        format!("{base}bc_gate_tol = 0.02\nbc_gate_window = 100\nbc_gate_max = 700\n"),
    )
    .unwrap();
    let g = dir.path().join("gated");
    ok(&train(&gated, &ds, &g, &["--seed", "4"]));
    let sel: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(g.join("selection.json")).unwrap()).unwrap();
    let bc_end = sel["bc_end"].as_u64().expect("bc_end");
    assert!(
        (300..=700).contains(&bc_end) && bc_end.is_multiple_of(100),
        "{sel}"
    );
    assert_eq!(sel["final_update"].as_u64(), Some(bc_end + 600), "{sel}");
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(g.join(format!("checkpoints/u{bc_end:010}/manifest.json")))
            .unwrap(),
    )
    .unwrap();
    assert!(
        m["tau_trained"].is_null() && m["tau_next"].as_f64() == Some(10.0),
        "{m}"
    );
    let rows = std::fs::read_to_string(g.join("metrics.csv")).unwrap();
    let last_bc = rows
        .lines()
        .rfind(|l| l.contains(",behavior-cloning,"))
        .and_then(|l| l.split(',').next())
        .and_then(|u| u.parse::<u64>().ok());
    assert_eq!(last_bc, Some(bc_end), "cloning ends at the gate's J");
    let g2 = dir.path().join("gated-killed");
    let mut child = anneal()
        .args(["train", "--quiet", "--seed", "4", "--config"])
        .arg(&gated)
        .arg("--dataset")
        .arg(&ds)
        .arg("--out")
        .arg(&g2)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !g2.join("checkpoints/u0000000200").exists() && child.try_wait().unwrap().is_none() {
        assert!(t0.elapsed().as_secs() < 120, "no checkpoint appeared");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    ok(&train(&gated, &ds, &g2, &["--seed", "4", "--resume"]));
    assert_eq!(checkpoint_sums(&g), checkpoint_sums(&g2));
}

/// Copies the small files of a run directory (not its checkpoints) to `to`.
fn copy_run_files(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn every_read_of_a_finished_run_checks_its_files_against_its_sums() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let a = dir.path().join("a");
    ok(&train(&quick(), &ds, &a, &["--seed", "1"]));
    // Each damage, then every command that reads the run: each refuses it by name.
    type Damage = fn(&Path);
    let cases: [(&str, Damage, &str); 6] = [
        (
            "config.toml edited (tau0 10 -> 11)",
            |r| {
                let p = r.join("config.toml");
                let t = std::fs::read_to_string(&p).unwrap();
                assert!(t.contains("tau0 = 10.0"), "{t}");
                std::fs::write(&p, t.replace("tau0 = 10.0", "tau0 = 11.0")).unwrap();
            },
            "config.toml does not match its checksum",
        ),
        (
            "a bit of metrics.csv",
            |r| {
                flip_a_bit(&r.join("metrics.csv"));
            },
            "metrics.csv does not match its checksum",
        ),
        (
            "a bit of policy.json",
            |r| {
                flip_a_bit(&r.join("policy.json"));
            },
            "policy.json does not match its checksum",
        ),
        (
            "a bit of selection.json",
            |r| {
                flip_a_bit(&r.join("selection.json"));
            },
            "selection.json",
        ),
        (
            "the name config.toml in SHA256SUMS",
            |r| {
                let p = r.join("SHA256SUMS");
                let t = std::fs::read_to_string(&p).unwrap();
                std::fs::write(&p, t.replace("  config.toml", "  confyg.toml")).unwrap();
            },
            "config.toml is not listed in SHA256SUMS",
        ),
        (
            "SHA256SUMS deleted",
            |r| std::fs::remove_file(r.join("SHA256SUMS")).unwrap(),
            "no SHA256SUMS",
        ),
    ];
    for (i, (what, damage, want)) in cases.into_iter().enumerate() {
        let r = dir.path().join(format!("damaged{i}"));
        copy_run_files(&a, &r);
        let ck = r.join("checkpoints");
        std::fs::create_dir_all(&ck).unwrap();
        damage(&r);
        let before: Vec<(String, Vec<u8>)> = ["SHA256SUMS", "metrics.csv"]
            .iter()
            .filter_map(|f| Some((f.to_string(), std::fs::read(r.join(f)).ok()?)))
            .collect();
        let eval = anneal()
            .args(["eval", "--run"])
            .arg(&r)
            .args(["--episodes", "1"])
            .output()
            .unwrap();
        let compare = anneal().arg("compare").arg(&r).output().unwrap();
        let resume = train(&quick(), &ds, &r, &["--seed", "1", "--resume"]);
        for (cmd, o) in [
            ("eval --run", eval),
            ("compare", compare),
            ("train --resume", resume),
        ] {
            let err = String::from_utf8_lossy(&o.stderr);
            assert!(
                !o.status.success() && err.contains(want),
                "{what}: {cmd} must refuse it ({want}): {err}"
            );
        }
        // A refused resume rewrote nothing: the damage is still seen as damage.
        for (f, bytes) in before {
            assert_eq!(
                std::fs::read(r.join(&f)).unwrap(),
                bytes,
                "{what}: {f} rewritten"
            );
        }
    }
}

/// A tmpfs of `kib` KiB mounted at `dir` (root on Linux), unmounted when dropped; None where
/// the machine does not allow it.
struct SmallDisk(PathBuf);

impl SmallDisk {
    fn mount(dir: &Path, kib: u64) -> Option<SmallDisk> {
        std::fs::create_dir_all(dir).ok()?;
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={kib}k"), "tmpfs"])
            .arg(dir)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| SmallDisk(dir.to_path_buf()))
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_is_refused_up_front_or_fails_leaving_no_partial_file() {
    let dir = crate::util::tempdir().unwrap();
    let Some(disk) = SmallDisk::mount(&dir.path().join("small"), 200) else {
        eprintln!("no tmpfs can be mounted here: the full-disk probes are skipped");
        return;
    };
    // collect: the dataset cannot fit, refused before any sidecar starts.
    let o = anneal()
        .args([
            "collect",
            "--env",
            "Hopper-v5",
            "--alpha",
            "0.6",
            "--samples",
            "100000",
        ])
        .arg("--out")
        .arg(disk.0.join("h.anneal"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("MiB free") && err.contains("lower --samples"),
        "{err}"
    );
    assert!(!disk.0.join("h.anneal").exists());
    // train: a run whose checkpoints cannot fit is refused before its directory is made.
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let run = disk.0.join("run");
    let o = train(&quick(), &ds, &run, &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("MiB free") && err.contains("checkpoint_every"),
        "{err}"
    );
    assert!(!run.exists(), "refused before the run directory is made");
    drop(disk);
    // A disk that fills during the run (a resume, whose room was checked when it started):
    // it fails with the reason and leaves no temporary checkpoint directory holding the space.
    let Some(disk) = SmallDisk::mount(&dir.path().join("medium"), 4096) else {
        return;
    };
    let run = disk.0.join("run");
    let mut child = anneal()
        .args(["train", "--quiet", "--config"])
        .arg(quick())
        .arg("--dataset")
        .arg(&ds)
        .arg("--out")
        .arg(&run)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !run.join("checkpoints/u0000000400").exists() {
        assert!(t0.elapsed().as_secs() < 120, "no checkpoint appeared");
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before it could be killed"
        );
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let free = anneal_datasets::available_disk(&disk.0).unwrap();
    std::fs::write(
        disk.0.join("filler"),
        vec![0u8; free.saturating_sub(48 * 1024) as usize],
    )
    .unwrap();
    let o = train(&quick(), &ds, &run, &["--resume"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success(),
        "48 KiB left holds no checkpoint: {err}"
    );
    assert!(err.contains("No space left"), "{err}");
    let temps = |d: &Path| -> Vec<String> {
        hidden_entries(d)
            .into_iter()
            .filter(|n| n.contains(".tmp"))
            .collect()
    };
    assert_eq!(
        temps(&run.join("checkpoints")),
        Vec::<String>::new(),
        "{err}"
    );
    assert_eq!(temps(&run), Vec::<String>::new(), "{err}");
}

#[test]
fn reproduce_says_a_run_reproduces_here_and_names_the_first_difference_when_not() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let a = dir.path().join("a");
    ok(&train(&quick(), &ds, &a, &["--seed", "2"]));
    let reproduce = |extra: &[&str]| {
        anneal()
            .arg("reproduce")
            .arg(&a)
            .args(["--updates", "600"])
            .args(extra)
            .output()
            .unwrap()
    };
    let o = reproduce(&[]);
    ok(&o);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    for want in [
        "machine here:    ",
        "numerics:        the same CPU, features and kernel",
        "dataset:         ",
        "the data the run trained on",
        "training:        metrics identical through update 600",
        "reproduces here",
    ] {
        assert!(text.contains(want), "{want}: {text}");
    }
    assert!(
        text.contains("checkpoints:     the policies of 3 shared checkpoints identical"),
        "{text}"
    );
    // Other data under the run's dataset path: the hash says so, and training differs from
    // its first logged row.
    synthetic(&ds, 2000, false);
    let o = reproduce(&[]);
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(!o.status.success(), "{out}");
    assert!(
        err.contains("does not reproduce here") && err.contains("is not what the run trained on"),
        "{err}"
    );
    assert!(
        out.contains("training: first difference at update 50 in "),
        "{out}"
    );
}

#[test]
fn pinned_runs_reproduce_against_each_other_and_another_seed_is_refused() {
    // `--backend fused-pinned` twice, compared with `reproduce --against` (as a run copied
    // back from another machine would be): the same bits, said so with both fingerprints.
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let run = |name: &str, extra: &[&str]| {
        let r = dir.path().join(name);
        ok(&train(&quick(), &ds, &r, extra));
        r
    };
    let pinned = ["--backend", "fused-pinned", "--seed", "2"];
    let (a, b) = (run("a", &pinned), run("b", &pinned));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["backend"], "fused-pinned", "{info}");
    let against = |other: &Path| {
        anneal()
            .arg("reproduce")
            .arg(&a)
            .arg("--against")
            .arg(other)
            .output()
            .unwrap()
    };
    let o = against(&b);
    ok(&o);
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    for want in [
        "machine against: ",
        "numerics against: the run's CPU, features and kernel",
        "training:        metrics identical through update 1400",
        "reproduces in ",
    ] {
        assert!(text.contains(want), "{want}: {text}");
    }
    // The gemm kernels on the same seed: compared, with the backends named.
    let g = run("g", &["--seed", "2"]);
    let text = String::from_utf8_lossy(&against(&g).stdout).into_owned();
    assert!(
        text.contains("backend:         fused in --against, fused-pinned in the run"),
        "{text}"
    );
    // Another seed is another run, not the same run made elsewhere.
    let c = run("c", &["--backend", "fused-pinned", "--seed", "3"]);
    let o = against(&c);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("not the same run made elsewhere"), "{err}");
    // A pinned run resumes only pinned.
    let o = train(&quick(), &ds, &a, &["--resume", "--seed", "2"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--backend was fused-pinned, now fused"),
        "{err}"
    );
}

#[test]
fn a_run_in_progress_is_named_once_and_told_apart_from_a_stopped_one() {
    let dir = crate::util::tempdir().unwrap();
    let ds = dir.path().join("lin.anneal");
    synthetic(&ds, 3000, false);
    let long = dir.path().join("long.toml");
    std::fs::write(
        &long,
        std::fs::read_to_string(quick())
            .unwrap()
            .replace("total_updates = 1400", "total_updates = 400000"),
    )
    .unwrap();
    let r = dir.path().join("r");
    let mut child = anneal()
        .args(["train", "--quiet", "--config"])
        .arg(&long)
        .arg("--dataset")
        .arg(&ds)
        .arg("--out")
        .arg(&r)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !r.join("checkpoints/u0000000200").exists() {
        assert!(t0.elapsed().as_secs() < 120, "no checkpoint appeared");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    // A second command on it: the path is said once.
    let o = train(&long, &ds, &r, &["--resume"]);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    // evaluating it: it is training, not stopped.
    let e = anneal().args(["eval", "--run"]).arg(&r).output().unwrap();
    let eval_err = String::from_utf8_lossy(&e.stderr).into_owned();
    let still = child.try_wait().unwrap().is_none();
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(still, "the run ended before the probes");
    assert!(
        !o.status.success() && err.contains("in use by another anneal command"),
        "{err}"
    );
    // Once, besides the holder's own command line.
    let said = err.split("(pid").next().unwrap();
    assert_eq!(said.matches(&r.display().to_string()).count(), 1, "{err}");
    assert!(
        !e.status.success() && eval_err.contains("the run is still training"),
        "{eval_err}"
    );
}
