//! `anneal bench scaling`: how the continuation update's cost grows with the batch (100, 256,
//! 1024) and the critics' width (256-256, 400-300, 1024-1024), Hopper sizes, K = 4, for
//! anneal's fused engine and its PyTorch-eager and JAX-jit peers (`bench train`'s), measured in
//! interleaved rounds in the same run. Writes a markdown table, a PNG figure (updates/s against
//! the batch, one panel per width) and the JSON of every round.

use crate::flops::flops_per_update;
use crate::peers::{self, Peer};
use crate::train::measure;
use crate::{machine, median, Output};
use anneal_learners::{Algo, Backend, TrainConfig};
use anneal_plot::{Figure, Legend, LineChart, Series};
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::PathBuf;

/// What `bench scaling` measures (the CLI's `--…` of the same names).
#[derive(Debug, Clone)]
pub struct Options {
    /// The markdown report; the figure and the JSON go beside it (`.png`, `.json`).
    pub out: PathBuf,
    /// Batch sizes.
    pub batches: Vec<usize>,
    /// Critic widths, each a list of hidden sizes.
    pub widths: Vec<Vec<usize>>,
    /// Interleaved rounds (anneal, then each peer); the median of each is reported.
    pub rounds: usize,
    /// Seconds each timing aims at (the update count follows from a first estimate).
    pub seconds: f64,
    /// The peers (each must have the continuation update).
    pub peers: Vec<Peer>,
    /// The peers' Python (see [`crate::train::Options::python`]).
    pub python: Option<PathBuf>,
    /// Threads on both sides (None: RAYON_NUM_THREADS, then the cores).
    pub threads: Option<usize>,
}

/// Runs the benchmark: the report, the figure and the JSON beside `o.out`, the report to
/// `out`. Returns the JSON.
pub fn run(o: &Options, out: &mut dyn Output) -> Result<serde_json::Value> {
    let (batches, widths, peers) = (&o.batches, &o.widths, &o.peers);
    if let Some(p) = peers.iter().find(|p| !p.has(Algo::Continuation)) {
        anyhow::bail!("the {} peer has no continuation update", p.name());
    }
    let threads = peers::thread_count(o.threads);
    let python = peers::peer_python(o.python.clone());
    let (obs, act) = (11usize, 3usize);
    let t_all = std::time::Instant::now();
    let total = batches.len() * widths.len();
    let mut cells = Vec::new();
    for (wi, w) in widths.iter().enumerate() {
        for (bi, &b) in batches.iter().enumerate() {
            let cfg = TrainConfig {
                bc_updates: 1000,
                batch_size: b,
                critic_hidden: w.clone(),
                ..TrainConfig::default()
            };
            let fl = flops_per_update(obs, act, &cfg, Algo::Continuation);
            // A first estimate of the rate sets the update count of every timing.
            let est = measure(Algo::Continuation, Backend::Fused, obs, act, &cfg, 1, 2)
                .context("estimating the update's rate")?;
            let n = ((o.seconds * est).round() as u64).clamp(5, 1000);
            let warmup = (n / 5).clamp(2, 20);
            progress!(
                out,
                "bench scaling: {}/{total}: width {w:?}, batch {b}: {n} updates per timing",
                wi * batches.len() + bi + 1
            );
            let mut ours = Vec::new();
            let mut theirs: Vec<(Vec<f64>, Option<String>)> =
                peers.iter().map(|_| (Vec::new(), None)).collect();
            for _ in 0..o.rounds.max(1) {
                ours.push(measure(
                    Algo::Continuation,
                    Backend::Fused,
                    obs,
                    act,
                    &cfg,
                    warmup,
                    n,
                )?);
                for (p, t) in peers.iter().zip(theirs.iter_mut()) {
                    match peers::update_rate(
                        *p,
                        &python,
                        Algo::Continuation,
                        obs,
                        act,
                        &cfg,
                        n,
                        warmup,
                        threads,
                    ) {
                        Ok(r) => t.0.push(r),
                        Err(e) => t.1 = Some(e),
                    }
                }
            }
            let rate = median(&ours);
            let peer_docs: Vec<serde_json::Value> = peers
                .iter()
                .zip(&theirs)
                .map(|(p, (r, e))| peers::peer_doc(*p, r, e, rate))
                .collect();
            cells.push(serde_json::json!({
                "hidden": w, "batch": b, "updates": n, "flops_per_update": fl,
                "updates_per_s": rate, "rounds": ours, "gflops": rate * fl / 1e9,
                "peers": peer_docs,
            }));
        }
    }
    let peak_1 = anneal_learners::fused::sgemm_gflops(
        anneal_learners::fused::Kernels::Gemm,
        100,
        300,
        400,
        200,
        5,
    );
    let doc = serde_json::json!({
        "threads": threads, "rounds": o.rounds.max(1), "obs_dim": obs, "act_dim": act,
        "num_critics": TrainConfig::default().num_critics,
        "sgemm_gflops_one_core": peak_1, "sgemm_gflops_peak": peak_1 * threads as f64,
        "seconds": t_all.elapsed().as_secs_f64(), "cells": cells,
    });
    if let Some(dir) = o.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let json_path = o.out.with_extension("json");
    let png_path = o.out.with_extension("png");
    let doc = crate::with_fingerprint(doc);
    crate::write_json(&json_path, &doc)?;
    figure(&doc, widths, peers)?
        .save_png(&png_path, (1500, 520))
        .with_context(|| format!("drawing {}", png_path.display()))?;
    let md = report(&doc, o, &png_path);
    std::fs::write(&o.out, &md).with_context(|| format!("writing {}", o.out.display()))?;
    out.report(&md);
    progress!(
        out,
        "bench scaling: wrote {}, {} and {}",
        o.out.display(),
        png_path.display(),
        json_path.display()
    );
    Ok(doc)
}

/// A list of sizes as the CLI takes it, `a,b,c`.
fn sizes(v: &[usize]) -> String {
    v.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

fn width_name(w: &serde_json::Value) -> String {
    w.as_array()
        .map(|v| {
            v.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join("-")
        })
        .unwrap_or_default()
}

fn figure(doc: &serde_json::Value, widths: &[Vec<usize>], peers: &[Peer]) -> Result<Figure> {
    let cells = doc["cells"].as_array().cloned().unwrap_or_default();
    let mut fig = Figure::new(1, widths.len()).title(format!(
        "Continuation update, Hopper sizes, K = 4, {} threads: updates/s against the batch (log-log; medians of {} rounds)",
        doc["threads"], doc["rounds"]
    ));
    for w in widths {
        let here: Vec<&serde_json::Value> = cells
            .iter()
            .filter(|c| c["hidden"].as_array().map(|h| h.len()) == Some(w.len()))
            .filter(|c| {
                c["hidden"]
                    .as_array()
                    .is_some_and(|h| h.iter().zip(w).all(|(a, b)| a.as_u64() == Some(*b as u64)))
            })
            .collect();
        let pts = |get: &dyn Fn(&serde_json::Value) -> Option<f64>| -> Vec<(f64, f64)> {
            here.iter()
                .filter_map(|c| Some((c["batch"].as_f64()?, get(c)?)))
                .collect()
        };
        let mut chart = LineChart::new(format!(
            "critics {}",
            w.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join("-")
        ))
        .x_label("batch")
        .y_label("updates/s")
        .x_log(true)
        .y_log(true)
        .legend(Legend::UpperRight)
        .series(Series::line(
            "anneal (fused)",
            pts(&|c| c["updates_per_s"].as_f64()),
        ));
        for (i, p) in peers.iter().enumerate() {
            chart = chart.series(Series::dashed(
                p.label(),
                pts(&|c| c["peers"][i]["updates_per_s"].as_f64()),
            ));
        }
        fig.push(chart);
    }
    Ok(fig)
}

fn report(doc: &serde_json::Value, o: &Options, png: &std::path::Path) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Scaling of the continuation update\n");
    let _ = writeln!(
        s,
        "Command: `anneal bench scaling --out {}` (batches {}, widths {}, {} rounds, {} s per timing)  ",
        o.out.display(),
        sizes(&o.batches),
        o.widths.iter().map(|w| sizes(w)).collect::<Vec<_>>().join(";"),
        o.rounds.max(1),
        o.seconds
    );
    let _ = writeln!(
        s,
        "anneal {} (commit {}), {}; the whole run took {:.0} s.\n",
        env!("CARGO_PKG_VERSION"),
        machine::commit(),
        machine::utc_now(),
        doc["seconds"].as_f64().unwrap_or(0.0)
    );
    let _ = writeln!(
        s,
        "One full continuation update (β by MLE, K = 4 critics with their targets, the linear actor through the ensemble; Hopper sizes 11+3) on anneal's fused engine against the same update in PyTorch eager and in JAX under one `jit` (`scripts/peers/`), {} threads on each side, interleaved rounds, medians. GFLOP/s counts the critics' matmuls (6× one forward pass of the ensemble); the machine's sgemm on [100×400]·[400×300] is {:.0} GFLOP/s on all threads.\n",
        doc["threads"],
        doc["sgemm_gflops_peak"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        s,
        "![updates/s against the batch]({})\n",
        png.file_name()
            .map(|f| f.to_string_lossy())
            .unwrap_or_default()
    );
    let peers = &o.peers;
    let mut head = "| critics | batch | anneal updates/s | anneal GFLOP/s |".to_string();
    let mut rule = "|---|---|---|---|".to_string();
    for p in peers {
        let _ = write!(head, " {} updates/s | anneal vs {} |", p.label(), p.label());
        rule.push_str("---|---|");
    }
    let _ = writeln!(s, "{head}\n{rule}");
    for c in doc["cells"].as_array().into_iter().flatten() {
        let _ = write!(
            s,
            "| {} | {} | {:.1} | {:.1} |",
            width_name(&c["hidden"]),
            c["batch"],
            c["updates_per_s"].as_f64().unwrap_or(f64::NAN),
            c["gflops"].as_f64().unwrap_or(f64::NAN)
        );
        for (i, _) in peers.iter().enumerate() {
            let p = &c["peers"][i];
            match (p["updates_per_s"].as_f64(), p["ratio"].as_f64()) {
                (Some(u), Some(r)) => {
                    let _ = write!(s, " {u:.1} | {r:.2}× |");
                }
                _ => {
                    let _ = write!(s, " missing | - |");
                }
            }
        }
        s.push('\n');
    }
    let errors: std::collections::BTreeSet<String> = doc["cells"]
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|c| c["peers"].as_array().cloned().unwrap_or_default())
        .filter_map(|p| p["error"].as_str().map(str::to_string))
        .collect();
    for e in errors {
        let _ = writeln!(s, "\n{e}");
    }
    s
}
