//! `anneal expert train --algo ppo` through the real sidecars: it learns on Hopper-v5 and
//! writes a valid expert, and a run killed with SIGKILL and resumed ends with the same θ as
//! an uninterrupted one.

use crate::util::{anneal, ok, tempdir};
use anneal_datasets::policy::ExpertFile;
use std::path::Path;
use std::process::Stdio;

/// A small PPO run: 2 × 2 envs, 512 steps each per iteration (2048 per iteration).
const SMALL: [&str; 14] = [
    "--algo",
    "ppo",
    "--env",
    "Hopper-v5",
    "--workers",
    "2",
    "--envs-per-worker",
    "2",
    "--rollout-steps",
    "512",
    "--eval-every",
    "2",
    "--periodic-episodes",
    "5",
];

fn ppo(out: &Path, steps: u64, extra: &[&str]) -> std::process::Command {
    let mut c = anneal();
    c.args(["expert", "train"])
        .args(SMALL)
        .args(["--eval-episodes", "3", "--seed", "3"])
        .args(["--max-env-steps", &steps.to_string()])
        .args(extra)
        .arg("--out")
        .arg(out);
    c
}

fn curve(out: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(out.with_extension("csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

#[test]
fn ppo_improves_hopper_and_writes_an_expert() {
    let dir = tempdir().unwrap();
    let out = dir.path().join("ppo.json");
    ok(&ppo(&out, 20_480, &[]).output().unwrap());
    let e = ExpertFile::load(&out).unwrap();
    assert_eq!(e.env_id, "Hopper-v5");
    e.theta_opt.check(11, 3).unwrap();
    e.theta_0.check(11, 3).unwrap();
    assert_ne!(e.theta_opt, e.theta_0);
    assert_eq!(e.training["iterations"], 10);
    assert_eq!(e.training["env_steps"], 20_480);
    let cks = e.training["checkpoints"].as_array().unwrap();
    assert_eq!(cks.len(), 6, "θ_0 and every second iteration: {cks:?}");
    let first = cks[0]["eval_return"].as_f64().unwrap();
    let best = e.training["theta_opt"]["periodic_eval"].as_f64().unwrap();
    // Measured: 22 before training, 229 after 20K steps (seed 0); the untrained policy falls.
    assert!(
        best > first + 50.0,
        "PPO did not improve on θ_0: {first} → {best}"
    );
    // The training episodes' return rises too: the last iteration against the first.
    let rows = curve(&out);
    assert_eq!(rows.len(), 10);
    let ret = |r: &Vec<String>| r[3].parse::<f64>().unwrap();
    assert!(ret(&rows[9]) > 2.0 * ret(&rows[0]), "{rows:?}");
    assert_eq!(e.evaluation.episodes, 3);
    assert_eq!(
        e.training["final_noisy_evaluation"]["actions"],
        "N(mean, 0.5 I)"
    );

    // ARS's own options are refused by name.
    let st = ppo(&dir.path().join("x.json"), 2048, &["--directions", "4"])
        .output()
        .unwrap();
    assert!(!st.status.success());
    assert!(
        String::from_utf8_lossy(&st.stderr).contains("--directions is an ARS option"),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
}

#[test]
fn a_killed_ppo_run_resumes_to_the_same_theta() {
    let dir = tempdir().unwrap();
    let steps = 16_384; // 8 iterations
    let whole = dir.path().join("whole.json");
    ok(&ppo(&whole, steps, &[]).output().unwrap());

    let cut = dir.path().join("cut.json");
    let state = cut.with_extension("ppo-state.json");
    let mut child = ppo(&cut, steps, &[])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // SIGKILL once the state says 3 iterations are done.
    let t0 = std::time::Instant::now();
    loop {
        let it = std::fs::read_to_string(&state)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["iteration"].as_u64())
            .unwrap_or(0);
        if it >= 3 {
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run ended early");
        assert!(t0.elapsed().as_secs() < 300, "no progress");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!cut.exists(), "killed before the end");
    // Other options are refused on resume, with the saved ones named.
    let st = ppo(&cut, steps, &["--resume", "--lr", "1e-3"])
        .output()
        .unwrap();
    assert!(!st.status.success());
    assert!(
        String::from_utf8_lossy(&st.stderr).contains("was saved with other options"),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    ok(&ppo(&cut, steps, &["--resume"]).output().unwrap());
    let (a, b) = (
        ExpertFile::load(&whole).unwrap(),
        ExpertFile::load(&cut).unwrap(),
    );
    assert_eq!(a.theta_opt, b.theta_opt);
    assert_eq!(a.theta_0, b.theta_0);
    let state_of = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p.with_extension("ppo-state.json")).unwrap())
            .unwrap()
    };
    let (sa, sb) = (state_of(&whole), state_of(&cut));
    assert_eq!(sa["params"], sb["params"]);
    assert_eq!(sa["iteration"], 8);
    // The curve has each iteration once, in order, as the uninterrupted run's.
    let its = |p: &Path| -> Vec<String> { curve(p).into_iter().map(|r| r[0].clone()).collect() };
    assert_eq!(its(&whole), its(&cut));
    let evals = |p: &Path| -> Vec<String> { curve(p).into_iter().map(|r| r[8].clone()).collect() };
    assert_eq!(evals(&whole), evals(&cut));
}
