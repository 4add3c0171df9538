//! `scripts/reproduce-atari --smoke` end to end through real sidecars and the real ALE: the
//! online DQN, C.3's collection, Ours and the three baselines, every checkpoint evaluated, the
//! table, the curves and the report; a rerun reuses everything. Then `anneal atari train`
//! killed midway resumes from its newest checkpoint.

use crate::util::{anneal, repo, with_python};
use std::path::Path;
use std::process::Command;

/// Runs the smoke preset into `out`; its (stdout, stderr).
fn reproduce(out: &Path) -> (String, String) {
    let mut c = Command::new(repo().join("scripts/reproduce-atari"));
    c.env("ANNEAL", env!("CARGO_BIN_EXE_anneal"));
    // stderr is a pipe here, so the stages' progress comes as plain lines, one per 0.2 s.
    c.env("ANNEAL_PROGRESS_EVERY", "0.2");
    with_python(&mut c);
    let o = c
        .args(["--smoke", "--out", out.to_str().unwrap()])
        .args([
            "--games",
            "ALE/Pong-v5",
            "--methods",
            "ours,bcq-t0.3,rem,cql-a1",
        ])
        .args(["--samples", "600", "--episodes", "2"])
        .args([
            "--max-frames",
            "1600",
            "--workers",
            "1",
            "--envs-per-worker",
            "2",
        ])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "reproduce-atari failed:\n{text}\n{err}");
    (text, err)
}

fn stages(out: &Path) -> Vec<String> {
    std::fs::read_to_string(out.join("timings.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().to_string())
        .collect()
}

#[test]
fn reproduce_atari_smoke_runs_every_stage_and_reuses_them() {
    let dir = crate::util::tempdir().unwrap();
    let out = dir.path().join("atari");
    let (_, err) = reproduce(&out);
    // Not a terminal: the DQN's, the collection's and the learners' progress as plain lines.
    for unit in ["env steps", "transitions", "updates"] {
        assert!(
            err.lines()
                .any(|l| l.starts_with("progress: ") && l.contains(unit)),
            "no plain progress line in {unit}:\n{err}"
        );
    }
    assert_eq!(
        stages(&out),
        [
            "dqn/Pong",
            "collect/Pong",
            "train/Pong/ours-s0",
            "eval/Pong/ours-s0",
            "train/Pong/bcq-t0.3-s0",
            "eval/Pong/bcq-t0.3-s0",
            "train/Pong/rem-s0",
            "eval/Pong/rem-s0",
            "train/Pong/cql-a1-s0",
            "eval/Pong/cql-a1-s0",
        ]
    );
    let g = out.join("Pong");
    for f in ["dqn/dqn.json", "dqn/curve.csv", "data.frames"] {
        assert!(g.join(f).is_file(), "{f} missing");
    }
    for m in ["ours", "bcq-t0.3", "rem", "cql-a1"] {
        let run = g.join(format!("runs/{m}-s0"));
        for f in [
            "selection.json",
            "metrics.csv",
            "eval.csv",
            "eval.json",
            "eval.png",
            "config.toml",
        ] {
            assert!(run.join(f).is_file(), "{m}: {f} missing");
        }
        // Every checkpoint evaluated: one eval.csv row per checkpoint directory.
        let n_ckpt = std::fs::read_dir(run.join("checkpoints"))
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with('u')
            })
            .count();
        let rows = std::fs::read_to_string(run.join("eval.csv"))
            .unwrap()
            .lines()
            .count()
            - 1;
        assert_eq!(rows, n_ckpt, "{m}: eval.csv rows vs checkpoints");
        assert!(n_ckpt >= 2, "{m}: {n_ckpt} checkpoints");
        let ev: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
        assert_eq!(ev["episodes"], 2);
        assert!(ev["selected"]["mean"].is_number(), "{m}: {ev}");
    }
    // Ours went through behavior cloning and τ = 1, 0.5, 0.25 (smoke: J = 10, I = 10, 40 updates).
    let metrics = std::fs::read_to_string(g.join("runs/ours-s0/metrics.csv")).unwrap();
    assert!(metrics.contains(",behavior-cloning,inf,"), "{metrics}");
    assert!(metrics.contains(",regularised,1,"), "{metrics}");
    assert!(metrics.contains(",regularised,0.25,"), "{metrics}");
    // TensorBoard's reader sees one point per row: the DQN's curve (an episode each; the smoke
    // DQN may finish none) and Ours' metrics.
    let python = sim_bridge::default_python();
    for (dir, tag, csv) in [
        (g.join("dqn"), "dqn/return", g.join("dqn/curve.csv")),
        (
            g.join("runs/ours-s0"),
            "train/kl",
            g.join("runs/ours-s0/metrics.csv"),
        ),
    ] {
        let o = Command::new(&python)
            .arg("-c")
            .arg(format!(
                "from tensorboard.backend.event_processing import event_accumulator as ea\n\
                 a = ea.EventAccumulator({:?}, size_guidance={{ea.SCALARS: 0}}); a.Reload()\n\
                 print(len(a.Scalars({tag:?})) if {tag:?} in a.Tags()['scalars'] else 0)",
                dir.display().to_string()
            ))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let rows = std::fs::read_to_string(&csv).unwrap().lines().count() - 1;
        assert_eq!(
            String::from_utf8_lossy(&o.stdout).trim(),
            rows.to_string(),
            "{tag}"
        );
    }
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    for row in [
        "| Online DQN",
        "| Behavior",
        "| bcq |",
        "| rem |",
        "| cql |",
        "| ours |",
    ] {
        assert!(table.contains(row), "table lacks {row}:\n{table}");
    }
    assert!(out.join("curves.png").is_file());
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        report.contains("scripts/reproduce-atari --smoke"),
        "{report}"
    );

    // A rerun does nothing again.
    let before = stages(&out).len();
    let (text, _) = reproduce(&out);
    assert_eq!(
        stages(&out).len(),
        before,
        "a rerun trained or evaluated again:\n{text}"
    );
    assert_eq!(text.matches(": reused").count(), 10, "{text}");

    // A training run killed midway (its newest checkpoint kept, the rest of the run gone)
    // resumes from that checkpoint and finishes.
    let run = g.join("runs/ours-s0");
    let resumed = dir.path().join("resumed");
    std::fs::create_dir_all(resumed.join("checkpoints")).unwrap();
    for f in ["config.toml", "run.json", "metrics.csv"] {
        std::fs::copy(run.join(f), resumed.join(f)).unwrap();
    }
    let ck = run.join("checkpoints/u0000000010");
    assert!(ck.is_dir(), "no checkpoint at the first τ change");
    let dst = resumed.join("checkpoints/u0000000010");
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(&ck).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    let o = anneal()
        .args(["atari", "train", "--quiet", "--resume"])
        .arg("--config")
        .arg(run.join("config.toml"))
        .arg("--dataset")
        .arg(g.join("data.frames"))
        .arg("--out")
        .arg(&resumed)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sel: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(resumed.join("selection.json")).unwrap())
            .unwrap();
    assert_eq!(sel["final_update"], 40);
    let m = std::fs::read_to_string(resumed.join("metrics.csv")).unwrap();
    let last = m.lines().last().unwrap();
    assert!(last.starts_with("40,"), "{last}");
    // A fresh run into a directory that holds one is refused.
    let o = anneal()
        .args(["atari", "train", "--quiet"])
        .arg("--config")
        .arg(run.join("config.toml"))
        .arg("--dataset")
        .arg(g.join("data.frames"))
        .arg("--out")
        .arg(&resumed)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already holds a run"));
    // A batch no machine here holds is refused before anything is written, naming what to
    // lower.
    let big = g.join("big.toml");
    let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
    let text: String = text
        .lines()
        .map(|l| {
            if l.starts_with("batch_size") {
                "batch_size = 100000000"
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(&big, text + "\n").unwrap();
    let out = g.join("big-run");
    let o = anneal()
        .args(["atari", "train", "--quiet"])
        .arg("--config")
        .arg(&big)
        .arg("--dataset")
        .arg(g.join("data.frames"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("lower batch_size = 100000000"),
        "{err}"
    );
    assert!(!out.exists(), "no run directory is left");
    // A disk that cannot hold its checkpoints: refused before anything is written (a 1 MiB
    // tmpfs, where the machine lets us mount one).
    let small = g.join("small");
    std::fs::create_dir_all(&small).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=1024k", "tmpfs"])
        .arg(&small)
        .stderr(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if mounted {
        let out = small.join("run");
        let o = anneal()
            .args(["atari", "train", "--quiet"])
            .arg("--config")
            .arg(run.join("config.toml"))
            .arg("--dataset")
            .arg(g.join("data.frames"))
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let _ = std::process::Command::new("umount").arg(&small).status();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("MiB free"), "{err}");
        assert!(!out.exists(), "no run directory is left");
    }
}
