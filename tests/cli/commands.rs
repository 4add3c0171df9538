//! The `anneal` binary end to end, with real sidecars.

use crate::util::{anneal, ok, repo};
use std::process::Command;

#[test]
fn an_installed_anneal_outside_the_repository_finds_its_sidecar_and_experts() {
    // What `cargo install --path .` makes: the binary copied elsewhere, run from a
    // directory outside the clone, without ANNEAL_PYTHON.
    let dir = crate::util::tempdir().unwrap();
    let bin = dir.path().join("bin");
    let work = dir.path().join("work");
    std::fs::create_dir_all(&bin).unwrap();
    std::fs::create_dir_all(&work).unwrap();
    let exe = bin.join("anneal");
    std::fs::copy(env!("CARGO_BIN_EXE_anneal"), &exe).unwrap();
    let st = Command::new(&exe)
        .env_remove("ANNEAL_PYTHON")
        .current_dir(&work)
        .args([
            "collect",
            "--env",
            "Hopper-v5",
            "--alpha",
            "0.6",
            "--samples",
            "300",
        ])
        .args([
            "--workers",
            "1",
            "--envs-per-worker",
            "2",
            "--out",
            "h.anneal",
        ])
        .output()
        .unwrap();
    ok(&st);
    let ds = anneal_datasets::Dataset::load(&work.join("h.anneal")).unwrap();
    assert_eq!(ds.len(), 300);
    let expert =
        anneal_datasets::policy::ExpertFile::load(&repo().join("assets/experts/Hopper-v5.json"))
            .unwrap();
    assert!(
        ds.meta
            .policy_hashes
            .iter()
            .any(|(_, h)| *h == expert.theta_opt.hash()),
        "collected with the shipped expert: {:?}",
        ds.meta.policy_hashes
    );
}

#[test]
fn sim_check_prints_the_spec_and_steps() {
    let out = anneal()
        .args([
            "sim",
            "check",
            "--env",
            "anneal/Counting-v0",
            "--steps",
            "20",
        ])
        .args(["--workers", "2", "--envs-per-worker", "2"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("observation:  F32 [4]"), "{text}");
    assert!(text.contains("time limit:   7 steps"), "{text}");
    // 20 steps of 4 envs with episodes of 5 (terminated) and 7 (truncated) steps.
    assert!(
        text.contains("terminations") && text.contains("sidecars closed"),
        "{text}"
    );
}

#[test]
fn sim_check_reports_an_unknown_env_clearly() {
    let out = anneal()
        .args(["sim", "check", "--env", "NoSuchEnv-v0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("error:") && err.contains("NoSuchEnv-v0"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bench_train_reports_each_engine_and_a_missing_peer_without_failing() {
    let dir = crate::util::tempdir().unwrap();
    let json = dir.path().join("train.json");
    let out = anneal()
        .args([
            "bench",
            "train",
            "--algos",
            "continuation,crr",
            "--updates",
            "3",
        ])
        .args(["--cql-updates", "2", "--warmup", "1", "--rounds", "1"])
        .args(["--atari-updates", "1", "--atari-algos", "bc,rem"])
        .args([
            "--peers",
            "pytorch,d3rlpy",
            "--python",
            "/nonexistent/python",
            "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = doc["rows"].as_array().unwrap();
    // continuation on fused and flex, CRR on fused and flex, each on two sizes.
    assert_eq!(rows.len(), 8, "{rows:?}");
    for r in rows {
        assert!(r["updates_per_s"].as_f64().unwrap() > 0.0, "{r}");
        let peers = r["peers"].as_array().unwrap();
        if r["algo"] == "continuation" {
            // PyTorch has this update; its Python does not exist: an error, not a number.
            assert_eq!(peers.len(), 1, "{r}");
            assert!(peers[0]["updates_per_s"].is_null(), "{r}");
            assert!(
                peers[0]["error"]
                    .as_str()
                    .unwrap()
                    .contains("/nonexistent/python"),
                "{r}"
            );
            assert!(r["gflops"].as_f64().unwrap() > 0.0, "{r}");
        } else {
            // The PyTorch peer has no CRR; d3rlpy has, and its Python does not exist either.
            assert_eq!(peers.len(), 1, "{r}");
            assert_eq!(peers[0]["peer"], "d3rlpy", "{r}");
            assert!(peers[0]["updates_per_s"].is_null(), "{r}");
            // Every update but BC's has its matmul work counted.
            assert!(r["gflops"].as_f64().unwrap() > 0.0, "{r}");
        }
    }
    assert!(text.contains("pytorch missing"), "{text}");
    // The Atari rows: BC has both peers, REM PyTorch's only; neither peer's Python exists.
    let atari = doc["atari"].as_array().unwrap();
    let algos: Vec<&str> = atari.iter().map(|r| r["algo"].as_str().unwrap()).collect();
    assert_eq!(algos, ["bc", "rem"], "{atari:?}");
    for (r, want) in atari
        .iter()
        .zip([&["pytorch", "d3rlpy"][..], &["pytorch"][..]])
    {
        assert!(r["updates_per_s"].as_f64().unwrap() > 0.0, "{r}");
        let peers = r["peers"].as_array().unwrap();
        let names: Vec<&str> = peers.iter().map(|p| p["peer"].as_str().unwrap()).collect();
        assert_eq!(names, want, "{r}");
        for p in peers {
            assert!(p["updates_per_s"].is_null(), "{r}");
            assert!(
                p["error"].as_str().unwrap().contains("/nonexistent/python"),
                "{r}"
            );
        }
    }
    // Constant is the continuation update; the Atari rows refuse it by name.
    let out = anneal()
        .args([
            "bench",
            "train",
            "--atari-updates",
            "1",
            "--atari-algos",
            "constant",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not constant"));
    // A peer that does not exist is refused by name.
    let out = anneal()
        .args(["bench", "train", "--peers", "tensorflow"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown peer \"tensorflow\""));
}

#[test]
fn bench_scaling_writes_a_table_a_figure_and_the_json() {
    let dir = crate::util::tempdir().unwrap();
    let md = dir.path().join("scaling.md");
    let out = anneal()
        .args([
            "bench",
            "scaling",
            "--batches",
            "8,16",
            "--widths",
            "16,16;8",
        ])
        .args([
            "--rounds",
            "1",
            "--seconds",
            "0.01",
            "--peers",
            "none",
            "--out",
        ])
        .arg(&md)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(md.with_extension("json")).unwrap()).unwrap();
    let cells = doc["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 4, "{cells:?}");
    for c in cells {
        assert!(c["updates_per_s"].as_f64().unwrap() > 0.0, "{c}");
    }
    // The larger batch costs more FLOPs per update.
    assert!(cells[1]["flops_per_update"].as_f64() > cells[0]["flops_per_update"].as_f64());
    let png = std::fs::read(md.with_extension("png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(
        text.contains("| 16-16 | 8 |") && text.contains("| 8 | 16 |"),
        "{text}"
    );
    // A width that is not a number is refused.
    let out = anneal()
        .args(["bench", "scaling", "--widths", "16,x", "--out"])
        .arg(&md)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--widths"));
}

#[test]
fn bench_ppo_runs_ours_and_names_a_missing_peer() {
    let out = anneal()
        .args(["bench", "ppo", "--rounds", "1", "--env-steps", "2048"])
        .args(["--rollout-steps", "256", "--envs-per-worker", "2"])
        .args(["--python", "/nonexistent/python"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("round 1/1: anneal") && err.contains("/nonexistent/python"),
        "{err}"
    );
}

#[test]
fn bench_env_writes_figures_and_ratios() {
    let dir = std::env::temp_dir().join(format!("anneal-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("bench.json");
    let out = anneal()
        .args([
            "bench", "env", "--quick", "--steps", "1600", "--iters", "300",
        ])
        .args(["--workers", "1", "--envs-per-worker", "2", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    // The machine it ran on, as datasets and runs record it.
    let fp = &doc["fingerprint"];
    assert!(
        fp["cpu"].as_str().is_some_and(|c| !c.is_empty())
            && ["avx512f", "avx2+fma", "generic"].contains(&fp["gemm"].as_str().unwrap_or("")),
        "{fp}"
    );
    for key in [
        "bridge_1env_vs_inprocess",
        "bridge_vec_vs_async_vector_env",
        "bridge_vec_vs_inprocess",
        "pipe_p50_over_bridge_p50_small",
        "pipe_p50_over_bridge_p50_100kb",
        // The test venv has envpool (python-sim's test extra): its rows are measured.
        "bridge_envpool_vec_vs_inprocess",
        "bridge_envpool_vec_vs_envpool_own_loop",
    ] {
        let r = doc["ratios"][key].as_f64().unwrap_or(f64::NAN);
        assert!(r.is_finite() && r > 0.0, "ratio {key} = {r}");
    }
    for key in [
        "bridge_1env_steps_per_s",
        "inprocess_1env_steps_per_s",
        "async_vector_env_steps_per_s",
    ] {
        assert!(doc["figures"][key].as_f64().unwrap() > 0.0, "{key}");
    }
    assert!(
        doc["figures"]["bridge_noop_small"]["p50_us"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(text.contains("AsyncVectorEnv(2)"), "{text}");
}

/// A zero-policy expert file for the counting env (obs 4, act 1).
fn counting_expert(dir: &std::path::Path) -> std::path::PathBuf {
    let zeros =
        serde_json::json!({"obs_dim": 4, "act_dim": 1, "w": [0.0, 0.0, 0.0, 0.0], "b": [0.0]});
    let doc = serde_json::json!({
        "env_id": "anneal/Counting-v0", "theta_opt": zeros, "theta_0": zeros,
        "command": "test", "seed": 0, "training": null,
        "evaluation": {"episodes": 0, "mean": 0.0, "std": 0.0, "min": 0.0, "max": 0.0,
                       "mean_length": 0.0, "actions": "mean action", "seed": 0},
        "anneal_version": "test"
    });
    let p = dir.join("counting-expert.json");
    std::fs::write(&p, serde_json::to_string(&doc).unwrap()).unwrap();
    p
}

#[test]
fn collect_then_dataset_info() {
    let dir = crate::util::tempdir().unwrap();
    let expert = counting_expert(dir.path());
    let out = dir.path().join("c.anneal");
    let st = anneal()
        .args([
            "collect",
            "--env",
            "anneal/Counting-v0",
            "--alpha",
            "0.5",
            "--samples",
            "500",
        ])
        .arg("--expert")
        .arg(&expert)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    ok(&st);
    let info = anneal()
        .args(["dataset", "info"])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(
        info.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&info.stderr)
    );
    assert!(text.contains("transitions:   500"), "{text}");
    assert!(text.contains("alpha:         0.5"), "{text}");
    assert!(text.contains("above mean+1σ"), "{text}");
    // Where it was made: the machine's fingerprint and the simulator's versions.
    assert!(
        text.contains("machine:       ") && text.contains("; gemm "),
        "{text}"
    );
    assert!(text.contains("simulator:     MuJoCo"), "{text}");
    assert!(text.contains("numpy's SIMD:  baseline"), "{text}");

    // A closed stdout (`anneal dataset info F | head -0`) ends the command quietly.
    let mut child = anneal()
        .args(["dataset", "info"])
        .arg(&out)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let done = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&done.stderr);
    assert!(
        done.status.success() && e.is_empty(),
        "{:?}: {e}",
        done.status
    );
}

#[test]
fn collect_checks_its_output_and_sizes_before_any_work_and_removes_dead_writers_leftovers() {
    let dir = crate::util::tempdir().unwrap();
    let expert = counting_expert(dir.path());
    let collect = |out: &std::path::Path, extra: &[&str]| {
        anneal()
            .args(["collect", "--env", "anneal/Counting-v0", "--alpha", "0.5"])
            .args(["--samples", "200"])
            .arg("--expert")
            .arg(&expert)
            .arg("--out")
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    let refused = |o: &std::process::Output, what: &str| {
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!o.status.success(), "accepted, expected {what:?}");
        assert!(
            e.contains(what) && !e.contains("panicked"),
            "expected {what:?} in: {e}"
        );
    };
    // An output under a regular file cannot be written: refused before sidecars start.
    let file = dir.path().join("plain.txt");
    std::fs::write(&file, "x").unwrap();
    let t0 = std::time::Instant::now();
    refused(&collect(&file.join("d.anneal"), &[]), "--out");
    assert!(t0.elapsed().as_secs_f64() < 5.0, "refused before any work");
    // A pool no machine here can start.
    refused(
        &collect(
            &dir.path().join("d.anneal"),
            &["--envs-per-worker", "100000"],
        ),
        "more than this bridge starts",
    );
    // A dataset being written by another command: refused, naming it.
    let out = dir.path().join("d.anneal");
    let _held = anneal_datasets::lock::lock_output_file(&out).unwrap();
    refused(&collect(&out, &[]), "in use by another anneal command");
    drop(_held);
    // A dead writer's temporary file (pid above Linux's pid_max) goes with the next write.
    let stale = dir.path().join(".d.anneal.tmp-4194305");
    std::fs::write(&stale, b"half a dataset").unwrap();
    ok(&collect(&out, &[]));
    assert!(!stale.exists(), "the dead writer's leftover is removed");
    assert!(
        !dir.path().join(".d.anneal.lock").exists(),
        "the lock file goes when done"
    );
}

#[test]
fn a_collection_killed_midway_leaves_no_file() {
    let dir = crate::util::tempdir().unwrap();
    let expert = counting_expert(dir.path());
    let out = dir.path().join("big.anneal");
    let mut child = anneal()
        .args([
            "collect",
            "--env",
            "anneal/Counting-v0",
            "--alpha",
            "0.5",
            "--samples",
            "50000000",
        ])
        .arg("--expert")
        .arg(&expert)
        .arg("--out")
        .arg(&out)
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2500));
    assert!(
        child.try_wait().unwrap().is_none(),
        "the collection should still be running"
    );
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !out.exists(),
        "a killed collection must not leave a file that looks complete"
    );
}

#[test]
fn collect_refuses_a_missing_expert_and_a_bad_alpha() {
    let out = anneal()
        .args([
            "collect",
            "--env",
            "anneal/Counting-v0",
            "--alpha",
            "0.5",
            "--samples",
            "10",
        ])
        .args([
            "--expert",
            "/nonexistent.json",
            "--out",
            "/tmp/never.anneal",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("nonexistent.json"),
        "{err}"
    );
    let dir = crate::util::tempdir().unwrap();
    let expert = counting_expert(dir.path());
    let out = anneal()
        .args([
            "collect",
            "--env",
            "anneal/Counting-v0",
            "--alpha",
            "1.5",
            "--samples",
            "10",
        ])
        .arg("--expert")
        .arg(&expert)
        .args(["--out", "/tmp/never.anneal"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("alpha must be in [0, 1]"),
        "{err}"
    );
    // eval refuses what no evaluation can use before a sidecar starts (a bad env id would
    // fail only after one had).
    for (args, want) in [
        (
            vec!["--action-variance=-1"],
            "--action-variance must be positive and finite",
        ),
        (
            vec!["--action-variance", "nan"],
            "--action-variance must be positive and finite",
        ),
        (vec!["--episodes", "0"], "--episodes must be at least 1"),
    ] {
        let out = anneal()
            .args(["eval", "--stochastic", "--policy"])
            .arg(&expert)
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(want), "{err}");
    }
}

/// `anneal expert train` on Hopper for a few tiny iterations, then continued from its own file
/// with `--init`: the continued file keeps the first run's θ_0, records where it started, and
/// starts from (and so can only improve on, by its periodic evaluation) the first θ_opt.
/// An expert of another env is refused.
#[test]
fn expert_train_then_continue_with_init() {
    use anneal_datasets::policy::ExpertFile;
    let dir = crate::util::tempdir().unwrap();
    let first = dir.path().join("first.json");
    let small = [
        "--directions",
        "2",
        "--top",
        "1",
        "--eval-episodes",
        "2",
        "--periodic-episodes",
        "3",
        "--workers",
        "1",
        "--envs-per-worker",
        "4",
    ];
    let run = |extra: &[&str], out: &std::path::Path| {
        let st = anneal()
            .args(["expert", "train", "--env", "Hopper-v5", "--seed", "1"])
            .args(small)
            .args(["--iterations", "10"])
            .args(extra)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        ok(&st);
    };
    run(&[], &first);
    let a = ExpertFile::load(&first).unwrap();
    // θ_0 is the seeded small-gain random policy the search started from, recorded with how
    // it was drawn.
    let want = anneal_datasets::ars::random_init(
        11,
        3,
        anneal_datasets::ars::RandomInit {
            gain: 0.01,
            seed: 1,
        },
    );
    // (serde_json's default float parsing may differ from the value written in the last bit)
    let close = |p: &anneal_datasets::policy::LinearPolicy,
                 q: &anneal_datasets::policy::LinearPolicy| {
        p.w.len() == q.w.len()
            && p.w
                .iter()
                .chain(&p.b)
                .zip(q.w.iter().chain(&q.b))
                .all(|(x, y)| (x - y).abs() <= 1e-15 * x.abs().max(1e-300))
    };
    assert!(close(&a.theta_0, &want), "{:?} vs {want:?}", a.theta_0);
    assert_eq!(a.training["theta_0"]["gain"], 0.01);
    assert_eq!(a.training["theta_0"]["seed"], 1);
    assert_eq!(a.training["config"]["behavior_variance"], 0.5);
    // The final evaluation has the mean action and β's noise.
    assert_eq!(a.evaluation.actions, "mean action");
    let noisy = &a.training["final_noisy_evaluation"];
    assert_eq!(noisy["actions"], "N(mean, 0.5 I)");
    assert_eq!(noisy["episodes"], 2);
    assert_ne!(a.theta_opt, a.theta_0, "ten iterations moved the policy");
    let curve = std::fs::read_to_string(first.with_extension("csv")).unwrap();
    assert_eq!(curve.lines().count(), 11, "{curve}");
    // TensorBoard's view of the curve, in its own directory: ten events at the env steps.
    let tb: Vec<_> = std::fs::read_dir(first.with_extension("tb"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(tb.len(), 1, "{tb:?}");
    assert!(tb[0].starts_with("events.out.tfevents."), "{tb:?}");
    assert!(
        !first.with_extension("best.json").exists(),
        "the final file supersedes the best-so-far one"
    );

    // A run killed midway keeps its best policy so far, as a loadable expert file whose
    // evaluation is the periodic one (3 episodes with β's noise, seeds from
    // 1_000_000 + 1000 seed).
    let killed = dir.path().join("killed.json");
    let mut child = anneal()
        .args(["expert", "train", "--env", "Hopper-v5", "--seed", "1"])
        .args(small)
        .args(["--iterations", "1000000"])
        .arg("--out")
        .arg(&killed)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let best = killed.with_extension("best.json");
    let t0 = std::time::Instant::now();
    while !best.exists() && t0.elapsed().as_secs() < 120 {
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let k = ExpertFile::load(&best).expect("a killed run keeps its best policy");
    assert!(!killed.exists());
    assert_eq!(k.env_id, "Hopper-v5");
    assert_eq!((k.evaluation.episodes, k.evaluation.seed), (3, 1_001_000));
    assert_eq!(k.evaluation.actions, "N(mean, 0.5 I)");
    let it = k.training["iterations"].as_u64().unwrap();
    assert_eq!(
        it % 10,
        0,
        "written at a periodic evaluation, iteration {it}"
    );
    let curve = std::fs::read_to_string(killed.with_extension("csv")).unwrap();
    let row = curve
        .lines()
        .find(|l| l.starts_with(&format!("{it},")))
        .unwrap_or_else(|| panic!("no row {it} in {curve}"));
    let best_eval: f64 = row.rsplit(',').next().unwrap().parse().unwrap();
    assert!(
        (best_eval - k.evaluation.mean).abs() < 1e-3,
        "{row} vs {:?}",
        k.evaluation
    );

    let second = dir.path().join("second.json");
    run(&["--init", first.to_str().unwrap()], &second);
    let b = ExpertFile::load(&second).unwrap();
    assert_eq!(b.theta_0, a.theta_0, "θ_0 is the chain's untrained policy");
    assert_eq!(b.training["theta_0"]["sha256"], a.theta_0.hash().as_str());
    let init = &b.training["init"];
    assert_eq!(init["theta_opt_sha256"], a.theta_opt.hash().as_str());
    assert_eq!(init["command"], a.command.as_str());
    assert_ne!(b.theta_opt, a.theta_opt);
    assert!(b.command.contains("--init"), "{}", b.command);

    // --fresh-theta0 replaces the chain's θ_0 with a new seeded draw.
    let third = dir.path().join("third.json");
    let st = anneal()
        .args(["expert", "train", "--env", "Hopper-v5", "--seed", "1"])
        .args(small)
        .args(["--iterations", "1", "--fresh-theta0", "--theta0-seed", "7"])
        .arg("--init")
        .arg(&second)
        .arg("--out")
        .arg(&third)
        .output()
        .unwrap();
    ok(&st);
    let c = ExpertFile::load(&third).unwrap();
    let fresh = anneal_datasets::ars::RandomInit {
        gain: 0.01,
        seed: 7,
    };
    assert!(close(
        &c.theta_0,
        &anneal_datasets::ars::random_init(11, 3, fresh)
    ));
    assert_ne!(c.theta_0, a.theta_0);

    let wrong = counting_expert(dir.path());
    let st = anneal()
        .args(["expert", "train", "--env", "Hopper-v5", "--iterations", "1"])
        .arg("--init")
        .arg(&wrong)
        .arg("--out")
        .arg(dir.path().join("x.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success());
    assert!(
        err.contains("is an expert for anneal/Counting-v0, not Hopper-v5"),
        "{err}"
    );
    assert!(!dir.path().join("x.json").exists());
}

/// `anneal dataset behavior-table` on Hopper: one row per α with its spread, the same noisy
/// episodes as `anneal eval --policy --alpha --stochastic`, and its files; bad α refused.
#[test]
fn behavior_table_matches_eval_and_writes_its_files() {
    let dir = crate::util::tempdir().unwrap();
    let expert = repo().join("assets/experts/Hopper-v5.json");
    let out = dir.path().join("behavior");
    let st = anneal()
        .args(["dataset", "behavior-table", "--env", "Hopper-v5"])
        .args(["--alphas", "0.2,0.6", "--episodes", "6", "--workers", "1"])
        .arg("--expert")
        .arg(&expert)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&st.stdout);
    ok(&st);
    assert!(stdout.contains("| 0.6 |"), "{stdout}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("Hopper-v5.json")).unwrap())
            .unwrap();
    let rows = j["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    let row = &rows[1];
    assert_eq!(row["alpha"], 0.6);
    let rets: Vec<f64> = row["returns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(rets.len(), 6);
    let mean = rets.iter().sum::<f64>() / 6.0;
    assert!((row["mean"].as_f64().unwrap() - mean).abs() < 1e-9);
    let mut sorted = rets.clone();
    sorted.sort_by(|a, b| b.total_cmp(a));
    assert_eq!(row["best_10pct_mean"].as_f64().unwrap(), sorted[0]);
    assert!(out.join("Hopper-v5.md").exists());
    let png = std::fs::read(out.join("Hopper-v5-histograms.png")).unwrap();
    assert_eq!(&png[..4], b"\x89PNG");

    // The same episodes as `anneal eval --policy --alpha 0.6 --stochastic`.
    let ev = dir.path().join("ev.json");
    let st = anneal()
        .args(["eval", "--alpha", "0.6", "--stochastic", "--episodes", "6"])
        .arg("--policy")
        .arg(&expert)
        .arg("--json")
        .arg(&ev)
        .output()
        .unwrap();
    ok(&st);
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ev).unwrap()).unwrap();
    assert_eq!(e["returns"], row["returns"]);

    let st = anneal()
        .args([
            "dataset",
            "behavior-table",
            "--env",
            "Hopper-v5",
            "--alphas",
            "0.2,1.4",
        ])
        .arg("--expert")
        .arg(&expert)
        .arg("--out")
        .arg(dir.path().join("bad"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&st.stderr);
    assert!(!st.status.success() && err.contains("--alphas"), "{err}");
}

#[test]
fn bench_collect_times_collection_without_the_start_up_and_refuses_zero_samples() {
    let dir = crate::util::tempdir().unwrap();
    let json = dir.path().join("collect.json");
    let out = anneal()
        .args(["bench", "collect", "--samples", "3000", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let ours = &doc["anneal"];
    assert_eq!(ours["loaded"].as_u64(), Some(3000), "{ours}");
    let (start, secs) = (
        ours["sidecar_start_seconds"].as_f64().unwrap(),
        ours["seconds"].as_f64().unwrap(),
    );
    assert!(start > 0.0 && secs > 0.0, "{ours}");
    // The rate is the samples over the timed span alone (collection and save).
    let rate = ours["transitions_per_s"].as_f64().unwrap();
    assert!((rate - 3000.0 / secs).abs() < 1e-6 * rate, "{ours}");
    assert!(doc["ratios"]["transitions_per_s"].as_f64().unwrap() > 0.0);
    assert!(doc["fingerprint"]["cpu"].as_str().is_some(), "{doc}");
    assert!(text.contains("transitions/s: anneal"), "{text}");
    let out = anneal()
        .args(["bench", "collect", "--samples", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--samples must be at least 1"));
}
