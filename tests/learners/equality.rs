//! The numbers every learner computes, pinned (issue 22's "same numbers" target): a short run of
//! each algorithm from a fixed seed on the toy task, on the engine `anneal train` uses (the fused
//! critics for the continuation family and CQL; CQL on burn's too), its state summarised by
//! content: every float of every network, in a fixed order, and the learned scalars. A
//! restructuring of the learners must leave every summary as recorded in `equality.json`; a
//! change that means to change the numbers records new ones (`ANNEAL_RECORD_EQUALITY=1 cargo
//! test --test integration -- learners::equality`) and says why.
//!
//! Why a summary within a tolerance and not a hash of the bits: the bits depend on the CPU. The
//! gemm crate picks its blocking from the cache sizes, so a sum is rounded in another order on
//! another machine: the hashes recorded on this project's Intel Xeon (commit 7c3ac19) differed
//! in 9 of 10 learners on an AMD EPYC with the same code. The summary is, per learner, the
//! number of floats, `Σx`, `Σx²` and a position-weighted `Σ w_i x` (so that moved numbers show),
//! and each scalar; the tolerance is checked in both directions by the test itself: the two
//! engines of CQL (the same math, other arithmetic) fall within it, and one update fewer falls
//! outside it for every learner. The bit hash is still printed, for a change on one machine.

use crate::util::learners::{Toy, ACT, OBS};
use anneal_learners::algorithm::Content;
use anneal_learners::{registry, Algo, TrainConfig};
use burn::prelude::*;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

/// Relative tolerance of each summary figure, against `Σ|x|` (for the float sums) or
/// `1 + |s|` (for a scalar).
const TOL: f64 = 1e-4;

/// SHA-256 over numbers' bits and named scalars', for information.
fn bit_hash(floats: &[f32], scalars: &[(String, f64)]) -> String {
    let mut h = Sha256::new();
    for x in floats {
        h.update(x.to_bits().to_le_bytes());
    }
    for (name, v) in scalars {
        h.update(name.as_bytes());
        h.update(v.to_bits().to_le_bytes());
    }
    format!("{:x}", h.finalize())[..16].to_string()
}

/// The summary of a learner's numbers: `[Σx, Σx², Σ w_i x]` with `w_i` a fixed pseudo-random
/// weight in [0, 1) per position, `Σ|x|` as the scale, the scalars, and the bit hash.
pub(crate) struct Summary {
    n: usize,
    sums: [f64; 3],
    scale: f64,
    scalars: Vec<(String, f64)>,
    hash: String,
}

pub(crate) fn summary(floats: &[f32], scalars: &[(&str, f64)]) -> Summary {
    let mut sums = [0.0f64; 3];
    let mut scale = 0.0f64;
    for (i, &x) in floats.iter().enumerate() {
        let x = x as f64;
        let w = ((i as u64).wrapping_mul(2_654_435_761) % 1000) as f64 / 1000.0;
        sums[0] += x;
        sums[1] += x * x;
        sums[2] += w * x;
        scale += x.abs();
    }
    let scalars: Vec<(String, f64)> = scalars.iter().map(|(k, v)| (k.to_string(), *v)).collect();
    Summary {
        n: floats.len(),
        sums,
        scale,
        hash: bit_hash(floats, &scalars),
        scalars,
    }
}

fn content_summary(c: &Content) -> Summary {
    summary(&c.floats, &c.scalars)
}

/// Where `got` is outside the tolerance of `want` (empty: within it).
pub(crate) fn differences(got: &Summary, want: &Summary) -> Vec<String> {
    let mut out = Vec::new();
    if got.n != want.n {
        out.push(format!("{} floats, recorded {}", got.n, want.n));
        return out;
    }
    for (i, name) in ["Σx", "Σx²", "Σwx"].iter().enumerate() {
        let scale = if i == 1 { want.sums[1] } else { want.scale };
        let d = (got.sums[i] - want.sums[i]).abs() / scale.max(1e-12);
        if d > TOL {
            out.push(format!(
                "{name} {} against {} (relative {d:.2e})",
                got.sums[i], want.sums[i]
            ));
        }
    }
    if got.scalars.len() != want.scalars.len() {
        out.push(format!(
            "scalars {:?}, recorded {:?}",
            got.scalars, want.scalars
        ));
        return out;
    }
    for ((k, u), (_, v)) in got.scalars.iter().zip(&want.scalars) {
        if (u - v).abs() > TOL * (1.0 + v.abs()) {
            out.push(format!("{k} {u} against {v}"));
        }
    }
    out
}

fn to_json(label: &str, s: &Summary) -> Value {
    json!({
        "learner": label, "hash": s.hash, "floats": s.n, "sums": s.sums, "scale": s.scale,
        "scalars": s.scalars.iter().map(|(k, v)| json!([k, v])).collect::<Vec<_>>(),
    })
}

fn from_json(v: &Value) -> Summary {
    let f = |x: &Value| x.as_f64().expect("a number");
    let sums: Vec<f64> = v["sums"].as_array().expect("sums").iter().map(f).collect();
    Summary {
        n: v["floats"].as_u64().expect("floats") as usize,
        sums: [sums[0], sums[1], sums[2]],
        scale: f(&v["scale"]),
        scalars: v["scalars"]
            .as_array()
            .expect("scalars")
            .iter()
            .map(|p| (p[0].as_str().expect("name").to_string(), f(&p[1])))
            .collect(),
        hash: v["hash"].as_str().unwrap_or("").to_string(),
    }
}

/// Each learner's summary against the one recorded under its label in `tests/learners/FILE`,
/// or, with `ANNEAL_RECORD_EQUALITY` set, records them there.
pub(crate) fn check_recorded(file: &str, runs: &[(String, Summary)]) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/learners")
        .join(file);
    let now: Vec<Value> = runs.iter().map(|(l, s)| to_json(l, s)).collect();
    let table = serde_json::to_string_pretty(&json!({ "learners": now })).unwrap() + "\n";
    if std::env::var_os("ANNEAL_RECORD_EQUALITY").is_some() {
        std::fs::write(&path, &table).unwrap();
        eprintln!("recorded {}", path.display());
        return;
    }
    let recorded: Value = serde_json::from_str(
        &std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .unwrap();
    let recorded = recorded["learners"].as_array().expect("learners");
    assert_eq!(recorded.len(), runs.len(), "{}", path.display());
    for ((label, got), want) in runs.iter().zip(recorded) {
        assert_eq!(
            want["learner"].as_str(),
            Some(label.as_str()),
            "{}",
            path.display()
        );
        let d = differences(got, &from_json(want));
        assert!(
            d.is_empty(),
            "{label}: its short run changed: {}\nevery summary now:\n{table}",
            d.join("; ")
        );
    }
}

/// `updates` updates of `algo` (cloning or warm-up for the first 30) with small networks, its
/// critics on the fused engine where it has that path and `fused`.
fn short_run(algo: Algo, fused: bool, updates: u64) -> Content {
    let mut cfg = TrainConfig {
        bc_updates: 30,
        var_window: 10,
        total_updates: 60,
        tau_every: 10,
        tau0: 4.0,
        tau_decay: 0.5,
        critic_hidden: vec![16, 16],
        batch_size: 32,
        ..TrainConfig::default()
    };
    cfg.bcq.vae_hidden = vec![16, 16];
    cfg.bear.vae_hidden = vec![16, 16];
    cfg.bcq.perturb_hidden = vec![16, 16];
    cfg.cql.bc_warmup = 30;
    cfg.bear.warmup = 30;
    cfg.brac.behavior_updates = 30;
    cfg.cql.samples = 4;
    let mut l = registry::build(
        &cfg,
        algo,
        OBS,
        ACT,
        11,
        &Device::flex(),
        if fused {
            anneal_learners::Backend::Fused
        } else {
            anneal_learners::Backend::Flex
        },
    );
    let mut toy = Toy::new(2000, 5);
    toy.train(l.as_mut(), updates, 7);
    l.content()
}

#[test]
fn a_short_run_of_every_learner_gives_the_recorded_weights() {
    // Recorded on 2026-12-21 on an AMD EPYC (2 cores) with the code of this commit, whose
    // weights are those of commit 2a4d182 (before issue 22's restructuring) wherever
    // 2a4d182's hashes were checked, on the Intel Xeon; CQL's fused path is new (issue 21) and
    // agrees with its burn path to 1e-4 (`learners::cql`).
    let learners: [(Algo, bool); 10] = [
        (Algo::Continuation, true),
        (Algo::Constant, true),
        (Algo::Bc, true),
        (Algo::Cql, false),
        (Algo::Cql, true),
        (Algo::Bcq, true),
        (Algo::Bear, true),
        (Algo::Crr, true),
        (Algo::Abm, true),
        (Algo::Brac, true),
    ];
    let runs: Vec<(String, Summary)> = learners
        .iter()
        .map(|&(a, fused)| {
            let label = format!("{a}{}", if fused { "" } else { " (burn)" });
            (label, content_summary(&short_run(a, fused, 60)))
        })
        .collect();
    check_recorded("equality.json", &runs);
    // The tolerance, both ways: the same math on two engines is within it; one update fewer is
    // outside it, for every learner.
    let cql = |fused: bool| {
        learners
            .iter()
            .position(|&l| l == (Algo::Cql, fused))
            .unwrap()
    };
    let d = differences(&runs[cql(true)].1, &runs[cql(false)].1);
    assert!(
        d.is_empty(),
        "CQL's two engines differ beyond the tolerance: {d:?}"
    );
    for (&(a, fused), (_, s)) in learners.iter().zip(&runs) {
        let fewer = content_summary(&short_run(a, fused, 59));
        assert!(
            !differences(&fewer, s).is_empty(),
            "{a} (fused {fused}): 59 updates are within the tolerance of 60"
        );
    }
}
