//! `anneal gridworld exact|batch --quick` end to end: the binary runs (the batch command with a
//! real sidecar), writes every figure and a summary.md with both sections.

use crate::util::anneal;
use std::path::Path;

fn run(args: &[&str]) -> String {
    let out = anneal().args(args).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "anneal {args:?} failed\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn assert_png(dir: &Path, name: &str) {
    let p = dir.join(name);
    let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    assert_eq!(&bytes[1..4], b"PNG", "{} is not a PNG", p.display());
    assert!(bytes.len() > 5_000, "{} is suspiciously small", p.display());
}

#[test]
fn gridworld_exact_and_batch_write_figures_and_one_summary() {
    let dir = std::env::temp_dir().join(format!("anneal-gridworld-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();

    let exact = run(&["gridworld", "exact", "--quick", "--out", d]);
    assert!(exact.contains("Exact gradients (Figure 1)"), "{exact}");
    assert!(
        exact.contains("iterations to 95 %") && exact.contains("vanilla PG"),
        "{exact}"
    );
    for f in [
        "fig1a_layout.png",
        "fig1b_exact_curves.png",
        "fig1c_exact_sweep.png",
    ] {
        assert_png(&dir, f);
    }

    let batch = run(&["gridworld", "batch", "--quick", "--out", d]);
    assert!(
        batch.contains("collected through the sim bridge"),
        "{batch}"
    );
    assert!(
        batch.contains("continuation") && batch.contains("τ = 0.001"),
        "{batch}"
    );
    assert!(batch.contains("Pearson"), "{batch}");
    for f in [
        "fig5_behavior.png",
        "fig5_curves.png",
        "fig2_batch.png",
        "fig2_all_policies.png",
        "fig6_ensemble.png",
    ] {
        assert_png(&dir, f);
    }

    let summary = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    for needle in [
        "<!-- begin exact -->",
        "<!-- begin batch -->",
        "| vanilla PG |",
        "| continuation |",
        "| τ = 1 |",
        "Targets",
    ] {
        assert!(
            summary.contains(needle),
            "summary.md lacks {needle:?}:\n{summary}"
        );
    }
    // Rerunning one command replaces its section instead of appending a second one.
    run(&["gridworld", "exact", "--quick", "--out", d]);
    let again = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    assert_eq!(again.matches("<!-- begin exact -->").count(), 1);
    assert!(again.contains("<!-- begin batch -->"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn gridworld_rejects_bad_input_clearly() {
    let out = anneal()
        .args(["gridworld", "exact", "--iterations", "0", "--out"])
        .arg(std::env::temp_dir().join("anneal-gridworld-never"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("error:") && err.contains("--iterations"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}
