//! The `anneal` binary end to end, with real sidecars.

use std::process::Command;

fn anneal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_anneal"))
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
    for key in [
        "bridge_1env_vs_inprocess",
        "bridge_vec_vs_async_vector_env",
        "bridge_vec_vs_inprocess",
        "pipe_p50_over_bridge_p50_small",
        "pipe_p50_over_bridge_p50_100kb",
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
