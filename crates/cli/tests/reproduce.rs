//! `scripts/reproduce-mujoco` end to end at toy size, through real sidecars: collect, train
//! three methods, evaluate every checkpoint, the table, the curves and the report; a rerun
//! reuses everything, and a run whose end was lost is resumed and evaluated again.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn reproduce(out: &Path) -> String {
    let mut c = Command::new(root().join("scripts/reproduce-mujoco"));
    c.env("ANNEAL", env!("CARGO_BIN_EXE_anneal"));
    if std::env::var_os("ANNEAL_PYTHON").is_none() {
        c.env("ANNEAL_PYTHON", root().join(".venv/bin/python"));
    }
    let o = c
        .args(["--out", out.to_str().unwrap()])
        .args(["--samples", "3000", "--updates", "600", "--episodes", "3"])
        .args(["--methods", "ours,constant1,bc"])
        .arg("--config")
        .arg(root().join("configs/quick.toml"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "reproduce-mujoco failed:\n{text}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    text
}

fn stages(out: &Path) -> Vec<String> {
    std::fs::read_to_string(out.join("timings.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.to_string())
        .collect()
}

#[test]
fn reproduce_mujoco_runs_every_method_writes_the_report_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("repro");
    reproduce(&out);

    let st = stages(&out);
    let names: Vec<&str> = st.iter().map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(
        names,
        [
            "collect Hopper-v5 a0.6",
            "train Hopper-v5 a0.6 ours s0",
            "eval Hopper-v5 a0.6 ours s0",
            "train Hopper-v5 a0.6 constant1 s0",
            "eval Hopper-v5 a0.6 constant1 s0",
            "train Hopper-v5 a0.6 bc s0",
            "eval Hopper-v5 a0.6 bc s0",
        ]
    );
    let runs = out.join("runs/Hopper-v5-a0.6");
    for m in ["ours", "constant1", "bc"] {
        let ev: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(runs.join(format!("{m}-s0/eval.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(ev["episodes"], 3);
        // Every checkpoint is a point of the curve: 200 (periodic), 400 (end of BC), 600.
        let ups: Vec<u64> = ev["checkpoints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["update"].as_u64().unwrap())
            .collect();
        assert_eq!(ups, [200, 400, 600], "{m}");
    }
    let cfg = std::fs::read_to_string(out.join("configs/quick-constant1-u600.toml")).unwrap();
    assert!(cfg.contains("algo = \"constant\"") && cfg.contains("constant_tau = 1"));
    assert!(cfg.contains("total_updates = 600") && !cfg.contains("total_updates = 1400"));

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    let row = report
        .lines()
        .find(|l| l.starts_with("| Hopper-v5-a0.6 |"))
        .unwrap_or_else(|| panic!("no table row in the report:\n{report}"));
    assert_eq!(row.matches(" ± ").count(), 3, "three methods: {row}");
    assert!(
        report.contains("| Ours (continuation) | Constant τ=1 | BC |"),
        "{report}"
    );
    assert!(report.contains("![Hopper-v5 α = 0.6](curves/Hopper-v5-a0.6.png)"));
    let png = std::fs::read(out.join("curves/Hopper-v5-a0.6.png")).unwrap();
    assert!(png.len() > 10_000 && png.starts_with(b"\x89PNG"));

    // A rerun redoes nothing.
    let text = reproduce(&out);
    assert_eq!(stages(&out), st, "{text}");
    assert!(text.contains("finished: reused") && text.contains("evaluation of"));

    // A run that lost its end (no selection.json) is resumed from its newest checkpoint and
    // evaluated again; the others are reused.
    std::fs::remove_file(runs.join("ours-s0/selection.json")).unwrap();
    reproduce(&out);
    let st2 = stages(&out);
    assert_eq!(st2.len(), st.len() + 2, "{st2:?}");
    assert!(
        st2[st.len()].starts_with("train Hopper-v5 a0.6 ours s0,")
            && st2[st.len()].ends_with(",yes")
    );
    assert!(st2[st.len() + 1].starts_with("eval Hopper-v5 a0.6 ours s0,"));
    assert!(runs.join("ours-s0/selection.json").exists());
}
