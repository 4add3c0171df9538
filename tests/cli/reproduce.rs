//! `scripts/reproduce-mujoco` end to end at toy size, through real sidecars: collect, train
//! three methods, evaluate every checkpoint, the table, the curves and the report; a rerun
//! reuses everything, and a run whose end was lost is resumed and evaluated again. Then every
//! baseline of Table 1 through the same script, and `anneal compare --best` over a grid.

use crate::util::{anneal, repo, with_python};
use std::path::{Path, PathBuf};
use std::process::Command;

fn reproduce(out: &Path) -> String {
    let quick = repo().join("configs/quick.toml");
    reproduce_with(out, "ours,constant1,bc", "600", &quick)
}

fn reproduce_with(out: &Path, methods: &str, updates: &str, config: &Path) -> String {
    let mut c = Command::new(repo().join("scripts/reproduce-mujoco"));
    c.env("ANNEAL", env!("CARGO_BIN_EXE_anneal"));
    with_python(&mut c);
    let o = c
        .args(["--out", out.to_str().unwrap()])
        .args(["--samples", "3000", "--updates", updates, "--episodes", "3"])
        .args(["--methods", methods])
        .arg("--config")
        .arg(config)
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
    let dir = crate::util::tempdir().unwrap();
    let out = dir.path().join("repro");
    reproduce(&out);

    let st = stages(&out);
    let names: Vec<&str> = st.iter().map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(
        names,
        [
            "collect/Hopper-v5-a0.6",
            "train/Hopper-v5-a0.6/ours-s0",
            "eval/Hopper-v5-a0.6/ours-s0",
            "train/Hopper-v5-a0.6/constant1-s0",
            "eval/Hopper-v5-a0.6/constant1-s0",
            "train/Hopper-v5-a0.6/bc-s0",
            "eval/Hopper-v5-a0.6/bc-s0",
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
    let cfg = std::fs::read_to_string(out.join("configs/constant1.toml")).unwrap();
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
    let png = std::fs::read(out.join("curves/Hopper-v5-a0.6-iqm.png")).unwrap();
    assert!(png.len() > 5_000 && png.starts_with(b"\x89PNG"));

    // A rerun redoes nothing.
    let text = reproduce(&out);
    assert_eq!(stages(&out), st, "{text}");
    assert_eq!(text.matches(": reused").count(), 7, "{text}");

    // A run that lost its end (no selection.json) is resumed from its newest checkpoint and
    // evaluated again; the others are reused.
    std::fs::remove_file(runs.join("ours-s0/selection.json")).unwrap();
    reproduce(&out);
    let st2 = stages(&out);
    assert_eq!(st2.len(), st.len() + 2, "{st2:?}");
    assert!(
        st2[st.len()].starts_with("train/Hopper-v5-a0.6/ours-s0,")
            && st2[st.len()].ends_with(",yes")
    );
    assert!(st2[st.len() + 1].starts_with("eval/Hopper-v5-a0.6/ours-s0,"));
    assert!(runs.join("ours-s0/selection.json").exists());
}

#[test]
fn every_baseline_trains_evaluates_and_appears_in_the_table_and_best_keeps_a_familys_best() {
    let dir = crate::util::tempdir().unwrap();
    let out = dir.path().join("repro");
    // The quick profile with small VAE / perturbation networks and short warm-ups.
    let cfg = dir.path().join("baselines.toml");
    let mut text = std::fs::read_to_string(repo().join("configs/quick.toml")).unwrap();
    text.push_str(
        "vae_hidden = [64, 64]\nbcq_perturb_hidden = [64, 64]\ncql_bc_warmup = 50\n\
         bear_warmup = 50\nbrac_behavior_updates = 100\ncql_samples = 4\n",
    );
    std::fs::write(&cfg, text).unwrap();
    let methods =
        "bcq-phi0.1,bear-eps0.05,abm-eps0.2,crr-beta1,crr-beta10,cql-h1,brac-a1,brac-eps0.5";
    reproduce_with(&out, methods, "200", &cfg);

    let runs = out.join("runs/Hopper-v5-a0.6");
    for m in methods.split(',') {
        let ev: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(runs.join(format!("{m}-s0/eval.json"))).unwrap(),
        )
        .unwrap();
        let sel: Vec<&serde_json::Value> = ev["checkpoints"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["selected"] == true)
            .collect();
        assert_eq!(sel.len(), 1, "{m}: {ev}");
        assert_eq!(
            sel[0]["update"], 200,
            "{m}: the final policy is a baseline's answer"
        );
        assert!(sel[0]["mean"].as_f64().unwrap().is_finite(), "{m}");
    }
    // BCQ has no policy network: no policy.json, and its checkpoints keep what it acts with.
    assert!(!runs.join("bcq-phi0.1-s0/policy.json").exists());
    assert!(runs.join("crr-beta1-s0/policy.json").exists());
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    let header = report
        .lines()
        .find(|l| l.starts_with("| dataset |"))
        .unwrap_or_else(|| panic!("no table in the report:\n{report}"));
    assert_eq!(
        header,
        "| dataset | Behavior | BCQ Φ=0.1 | BEAR ε=0.05 | ABM ε=0.2 | CRR β=1 | CRR β=10 | \
         CQL(H) α=1 | BRAC α=1 | BRAC ε=0.5 |"
    );

    // --best: one column per family, the chosen value beside the cell.
    let md = dir.path().join("best.md");
    let run_dirs: Vec<PathBuf> = methods
        .split(',')
        .map(|m| runs.join(format!("{m}-s0")))
        .collect();
    let o = anneal()
        .arg("compare")
        .args(&run_dirs)
        .arg("--best")
        .arg("--markdown")
        .arg(&md)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let best = std::fs::read_to_string(&md).unwrap();
    let mut lines = best.lines();
    assert_eq!(
        lines.next().unwrap(),
        "| dataset | Behavior | BCQ | BEAR | ABM | CRR | CQL(H) | BRAC |"
    );
    let row = best.lines().nth(2).unwrap();
    let crr: Vec<f64> = ["crr-beta1", "crr-beta10"]
        .iter()
        .map(|m| {
            let ev: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(runs.join(format!("{m}-s0/eval.json"))).unwrap(),
            )
            .unwrap();
            ev["checkpoints"]
                .as_array()
                .unwrap()
                .iter()
                .find(|c| c["selected"] == true)
                .unwrap()["mean"]
                .as_f64()
                .unwrap()
        })
        .collect();
    let want = if crr[0] >= crr[1] { "β=1" } else { "β=10" };
    assert!(
        row.contains(&format!("[{want}, best of 2]")),
        "CRR {crr:?}: {row}"
    );
    assert!(
        row.contains("best of 2]") && row.matches(" ± ").count() == 6,
        "{row}"
    );
}

#[test]
fn the_claim_preset_forks_constant_tau_from_ours_gated_end_of_cloning_and_a_fresh_machine_reuses_its_results(
) {
    let dir = crate::util::tempdir().unwrap();
    let out = dir.path().join("claim");
    let results = dir.path().join("results");
    // The quick profile with the claim preset's shape: a gate that cannot pass (tolerance
    // 1e-12), so cloning runs to its cap, J = 400, then 400 updates after it.
    let cfg = dir.path().join("claim.toml");
    let mut text = std::fs::read_to_string(repo().join("configs/quick.toml")).unwrap();
    text = text.replace("total_updates = 1400", "total_updates = 600");
    text = text.replace("bc_updates = 400 ", "bc_updates = 200 ");
    text.push_str("bc_gate_tol = 1e-12\nbc_gate_window = 200\nbc_gate_max = 400\n");
    std::fs::write(&cfg, text).unwrap();
    let claim = |methods: &str| {
        let mut c = Command::new(repo().join("scripts/reproduce-mujoco"));
        c.env("ANNEAL", env!("CARGO_BIN_EXE_anneal"));
        with_python(&mut c);
        c.args([
            "--claim",
            "--seeds",
            "1",
            "--samples",
            "2000",
            "--episodes",
            "2",
        ])
        .args(["--out", out.to_str().unwrap(), "--methods", methods])
        .arg("--results")
        .arg(&results)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap()
    };
    let ok = |o: std::process::Output| {
        let text = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(
            o.status.success(),
            "{text}\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        text
    };
    let names = || -> Vec<String> {
        stages(&out)
            .iter()
            .map(|l| l.split(',').next().unwrap().to_string())
            .collect()
    };
    let json = |p: PathBuf| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };

    // Ours alone: its small files and its end of cloning go to --results (a Constant τ run of
    // the seed has yet to fork from it).
    ok(claim("ours"));
    assert_eq!(
        names(),
        [
            "collect/Hopper-v5-a0.6",
            "train/Hopper-v5-a0.6/ours-s0",
            "eval/Hopper-v5-a0.6/ours-s0"
        ]
    );
    let kept = results.join("runs/Hopper-v5-a0.6/ours-s0");
    assert_eq!(json(kept.join("selection.json"))["bc_end"], 400);
    for f in [
        "eval.json",
        "eval.csv",
        "metrics.csv",
        "policy.json",
        "run.json",
        "SHA256SUMS",
    ] {
        assert!(kept.join(f).is_file(), "{f}");
    }
    assert!(kept
        .join("end-of-cloning/u0000000400/manifest.json")
        .is_file());
    assert!(!kept.join("checkpoints").exists());

    // A fresh machine: only --results is left. Constant τ is listed first; Ours is reused from
    // --results (not trained again), its end of cloning is restored, and the fork comes from it
    // on the dataset collected again.
    std::fs::remove_dir_all(&out).unwrap();
    let text = ok(claim("constant1,ours"));
    assert!(text.contains("restored from"), "{text}");
    assert_eq!(
        names(),
        [
            "collect/Hopper-v5-a0.6",
            "fork/Hopper-v5-a0.6/constant1-s0",
            "eval/Hopper-v5-a0.6/constant1-s0"
        ]
    );
    let runs = out.join("runs/Hopper-v5-a0.6");
    let info = json(runs.join("constant1-s0/run.json"));
    let from = info["forked_from"].as_str().unwrap();
    assert!(from.ends_with("ours-s0/checkpoints/u0000000400"), "{from}");
    let ups = |run: &Path| -> Vec<u64> {
        json(run.join("eval.json"))["checkpoints"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["update"].as_u64().unwrap())
            .collect()
    };
    // Ours: cloning to the gate's J, then 400 updates; the fork trains those same 400.
    assert_eq!(ups(&runs.join("ours-s0")), [200, 400, 600, 800]);
    let c = ups(&runs.join("constant1-s0"));
    assert_eq!(c.last(), Some(&800));
    assert!(c.iter().all(|&u| u >= 400), "{c:?}");
    assert!(results
        .join("runs/Hopper-v5-a0.6/constant1-s0/eval.json")
        .is_file());
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        report.contains("# MuJoCo reproduction (claim preset)"),
        "{report}"
    );
    assert!(
        report.contains("| Ours (continuation) | Constant τ=1 |"),
        "{report}"
    );

    // A rerun redoes nothing; Constant τ without Ours is refused before any work.
    let st = stages(&out);
    ok(claim("constant1,ours"));
    assert_eq!(stages(&out), st);
    let o = claim("constant1");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("add ours to --methods"),
        "{e}"
    );

    // The ablations fork from Ours' end of cloning as well (I = 40 per τ: ten stages, 400
    // updates after J; no KL term in the target) and have a table of their own. Two seeds: a
    // fork of seed 1 killed after its first checkpoint resumes under its own seed.
    let ablate = || {
        let mut c = Command::new(repo().join("scripts/reproduce-mujoco"));
        c.env("ANNEAL", env!("CARGO_BIN_EXE_anneal"));
        with_python(&mut c);
        c.args([
            "--claim",
            "--seeds",
            "2",
            "--samples",
            "2000",
            "--episodes",
            "2",
        ])
        .args(["--out", out.to_str().unwrap()])
        .args(["--methods", "ours,ours-nokl,ours-i40"])
        .arg("--results")
        .arg(&results)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap()
    };
    ok(ablate());
    for s in ["s0", "s1"] {
        let nokl = runs.join(format!("ours-nokl-{s}"));
        let from = json(nokl.join("run.json"))["forked_from"]
            .as_str()
            .unwrap()
            .to_string();
        assert!(
            from.ends_with(&format!("ours-{s}/checkpoints/u0000000400")),
            "{from}"
        );
        let cfg_text = std::fs::read_to_string(nokl.join("config.toml")).unwrap();
        assert!(cfg_text.contains("target_kl = false"), "{cfg_text}");
        let i40 = ups(&runs.join(format!("ours-i40-{s}")));
        assert_eq!(i40.last(), Some(&800), "{i40:?}");
    }
    let abl = std::fs::read_to_string(out.join("ablations.md")).unwrap();
    for col in ["Ours (continuation)", "no KL in the target", "I = 40 per τ"] {
        assert!(abl.contains(col), "{col}: {abl}");
    }
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(!table.contains("no KL"), "{table}");
    // Kill seed 1's fork after its first checkpoint: the rerun resumes it to the same answer.
    let nokl1 = runs.join("ours-nokl-s1");
    let answer = std::fs::read_to_string(nokl1.join("selection.json")).unwrap();
    for f in ["selection.json", "eval.json", "eval.csv", "policy.json"] {
        let _ = std::fs::remove_file(nokl1.join(f));
        let _ = std::fs::remove_file(results.join("runs/Hopper-v5-a0.6/ours-nokl-s1").join(f));
    }
    let mut ckpts: Vec<PathBuf> = std::fs::read_dir(nokl1.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    ckpts.sort();
    for c in &ckpts[1..] {
        std::fs::remove_dir_all(c).unwrap();
    }
    let text = ok(ablate());
    assert!(
        text.contains("fork/Hopper-v5-a0.6/ours-nokl-s1: done in") && text.contains("s (resumed)"),
        "{text}"
    );
    assert_eq!(
        std::fs::read_to_string(nokl1.join("selection.json")).unwrap(),
        answer
    );
}
