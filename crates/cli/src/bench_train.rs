//! `anneal bench train`: full updates/s of the learner (behavior, critics, actor, targets;
//! batch 100, K = 4, critics 400-300) on Hopper and Walker2d sizes, for the Flex and NdArray
//! backends, against the PyTorch CPU peer (`scripts/peers/bench_train_torch.py`) measured in
//! the same run with the same thread count. Prints a table; `--json FILE` writes the figures.

use anneal_datasets::sample::Batch;
use anneal_learners::{Algo, Backend, TrainConfig};
use anyhow::{Context, Result};
use clap::Args;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct BenchTrainArgs {
    /// Write the figures as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Timed updates per configuration.
    #[arg(long, default_value_t = 300)]
    pub updates: u64,
    #[arg(long, default_value_t = 20)]
    pub warmup: u64,
    /// Interleaved rounds (peer, then each backend); the median of each is reported.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Backends to measure (comma-separated; `ndarray` needs a build with
    /// `--features anneal-learners/ndarray`).
    #[arg(long, default_value = "fused,flex")]
    pub backends: String,
    /// Python with torch for the peer (default: $ANNEAL_PEER_PYTHON, then .venv-peers/bin/python
    /// from scripts/peers/install-torch, then .venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Threads for the peer (and RAYON_NUM_THREADS for the Rust side when set).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Algorithms to measure (comma-separated): `continuation` and `cql` (CQL(H), N = 10) on
    /// every --backends, and the baselines `bcq`, `bear`, `crr`, `abm`, `brac` (on burn-flex:
    /// the fused engine serves the continuation family's and CQL's critics only). The PyTorch
    /// peer exists for continuation and cql.
    #[arg(long, default_value = "continuation")]
    pub algos: String,
    /// Timed updates of each baseline per configuration (a CQL update costs ~30× a
    /// continuation update).
    #[arg(long, default_value_t = 30)]
    pub cql_updates: u64,
}

/// Matmul FLOPs of one full update: the critics' forward on (s, a) with its backward (≈ 3×
/// forward), the target critics' forward on (s', a') (1×), the actor's pass through the
/// critics with the input gradient only (≈ 2×).
/// For CQL the trained pass covers the batch and its 3N proposals per state.
fn flops_per_update(obs: usize, act: usize, cfg: &TrainConfig, algo: Algo) -> f64 {
    let mut sizes = vec![obs + act];
    sizes.extend(&cfg.critic_hidden);
    sizes.push(1);
    let fwd: usize = sizes
        .windows(2)
        .map(|w| 2 * cfg.batch_size * w[0] * w[1])
        .sum::<usize>()
        * cfg.num_critics;
    let trained_rows = match algo {
        Algo::Cql => 1 + 3 * cfg.cql.samples,
        _ => 1,
    };
    (3 * trained_rows + 3) as f64 * fwd as f64
}

/// Whether `bench_train_torch.py` has this algorithm.
fn has_peer(algo: Algo) -> bool {
    matches!(algo, Algo::Continuation | Algo::Cql)
}

#[allow(clippy::too_many_arguments)]
fn measure(
    algo: Algo,
    backend: Backend,
    obs: usize,
    act: usize,
    cfg: &TrainConfig,
    warmup: u64,
    n: u64,
) -> Result<f64> {
    let device = backend.device()?;
    let mut l = anneal_learners::registry::build(cfg, algo, obs, act, 0, &device, backend.fused());
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let mut batch = Batch::new(cfg.batch_size, obs, act);
    for v in batch
        .obs
        .iter_mut()
        .chain(batch.next_obs.iter_mut())
        .chain(batch.actions.iter_mut())
    {
        *v = rng.random_range(-1.0..1.0);
    }
    for r in batch.rewards.iter_mut() {
        *r = rng.random_range(-1.0..1.0);
    }
    let mut noise = l.noise();
    // Updates past J (past a baseline's warm-up), so every part of the update runs (τ
    // finite, KL in the value; CQL's and BEAR's actors on the critics, BRAC past its
    // behavior phase).
    let j0 = l.schedule().bc_updates;
    for j in 0..warmup {
        noise.fill(0, j0 + j);
        l.update(j0 + j, &batch, &noise);
    }
    let t = Instant::now();
    for j in 0..n {
        noise.fill(0, j0 + warmup + j);
        l.update(j0 + warmup + j, &batch, &noise);
    }
    Ok(n as f64 / t.elapsed().as_secs_f64())
}

fn peer(
    python: &std::path::Path,
    algo: Algo,
    obs: usize,
    act: usize,
    args: &BenchTrainArgs,
    threads: usize,
) -> Result<f64, String> {
    let updates = if algo.is_baseline() {
        args.cql_updates
    } else {
        args.updates
    };
    let script =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scripts/peers/bench_train_torch.py");
    let out = std::process::Command::new(python)
        .arg(&script)
        .args(["--obs", &obs.to_string(), "--act", &act.to_string()])
        .args([
            "--updates",
            &updates.to_string(),
            "--warmup",
            &args.warmup.min(updates).to_string(),
        ])
        .args(["--threads", &threads.to_string()])
        .args(["--algo", &algo.to_string()])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("No module named 'torch'") {
            return Err(format!(
                "the PyTorch peer is missing: {} has no torch (install it with scripts/peers/install-torch)",
                python.display()
            ));
        }
        return Err(format!(
            "the peer failed: {}",
            err.lines().last().unwrap_or("")
        ));
    }
    let v: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| format!("peer output: {e}"))?;
    v["updates_per_s"]
        .as_f64()
        .ok_or_else(|| "peer output has no updates_per_s".into())
}

pub fn run(args: BenchTrainArgs) -> Result<()> {
    let cfg = TrainConfig {
        bc_updates: 1000,
        ..TrainConfig::default()
    };
    let threads = args
        .threads
        .or_else(|| {
            std::env::var("RAYON_NUM_THREADS")
                .ok()
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        });
    // The repository root: the `anneal` package is the workspace root (Cargo.toml).
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = args
        .python
        .clone()
        .or_else(|| std::env::var_os("ANNEAL_PEER_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| {
            let peers = root.join(".venv-peers/bin/python");
            if peers.exists() {
                peers
            } else {
                root.join(".venv/bin/python")
            }
        });
    let backends: Vec<Backend> = args
        .backends
        .split(',')
        .map(|b| b.trim().parse::<Backend>().map_err(anyhow::Error::msg))
        .collect::<Result<_>>()?;
    let algos: Vec<Algo> = args
        .algos
        .split(',')
        .map(|a| a.trim().parse::<Algo>().map_err(anyhow::Error::msg))
        .collect::<Result<_>>()?;
    if let Some(a) = algos
        .iter()
        .find(|a| matches!(a, Algo::Constant | Algo::Bc))
    {
        anyhow::bail!(
            "bench train measures continuation and the baselines cql, bcq, bear, crr, abm, \
             brac, not {a} (constant is the continuation update with λ = 1)"
        );
    }
    println!(
        "full update (behavior + {} critics {:?} + actor + targets), batch {}, {} threads, {} timed updates ({} for the baselines)",
        cfg.num_critics, cfg.critic_hidden, cfg.batch_size, threads, args.updates, args.cql_updates
    );
    println!(
        "{:<10} {:<18} {:>10} {:>10} {:>14}",
        "env", "learner", "updates/s", "GFLOP/s", "vs PyTorch"
    );
    let mut rows = Vec::new();
    let median = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v[v.len() / 2]
    };
    for &algo in &algos {
        // The baselines without a fused path run on burn's autodiff only (on the fused
        // backend they would run the same code).
        let bks = if anneal_learners::registry::has_fused_critics(algo) {
            backends.clone()
        } else {
            vec![Backend::Flex]
        };
        let n = if algo.is_baseline() {
            args.cql_updates
        } else {
            args.updates
        };
        for (env, obs, act) in [("Hopper", 11usize, 3usize), ("Walker2d", 17, 6)] {
            // Counted for the continuation update and CQL only.
            let flops = if has_peer(algo) {
                flops_per_update(obs, act, &cfg, algo)
            } else {
                f64::NAN
            };
            // Interleaved rounds, median of each: a change in machine load hits all alike.
            let mut torch_rates = Vec::new();
            let mut torch_err = None;
            let mut rates: Vec<Vec<f64>> = vec![Vec::new(); bks.len()];
            for _ in 0..args.rounds.max(1) {
                if has_peer(algo) {
                    match peer(&python, algo, obs, act, &args, threads) {
                        Ok(r) => torch_rates.push(r),
                        Err(e) => torch_err = Some(e),
                    }
                }
                for (i, b) in bks.iter().enumerate() {
                    rates[i].push(
                        measure(algo, *b, obs, act, &cfg, args.warmup.min(n), n)
                            .with_context(|| format!("measuring {algo} {b:?} on {env} sizes"))?,
                    );
                }
            }
            let torch_rate = (!torch_rates.is_empty()).then(|| median(torch_rates.clone()));
            let label = |b: &str| {
                if algo.is_baseline() {
                    format!("{algo}/{b}")
                } else {
                    b.to_string()
                }
            };
            match (torch_rate, &torch_err) {
                (Some(r), _) => println!(
                    "{env:<10} {:<18} {r:>10.1} {:>10.1} {:>14}",
                    label("pytorch"),
                    r * flops / 1e9,
                    "1.00×"
                ),
                (None, Some(e)) => println!("{env:<10} {:<18} {e}", label("pytorch")),
                (None, None) => {}
            }
            for (i, b) in bks.iter().enumerate() {
                let rate = median(rates[i].clone());
                let ratio = torch_rate.map(|t| rate / t);
                let name = format!("{b:?}").to_lowercase();
                let gf = if flops.is_nan() {
                    "-".to_string()
                } else {
                    format!("{:.1}", rate * flops / 1e9)
                };
                println!(
                    "{env:<10} {:<18} {rate:>10.1} {gf:>10} {:>14}",
                    label(&name),
                    ratio.map(|r| format!("{r:.2}×")).unwrap_or_else(|| {
                        if has_peer(algo) {
                            "peer missing"
                        } else {
                            "no peer"
                        }
                        .into()
                    })
                );
                rows.push(serde_json::json!({
                    "algo": algo.to_string(),
                    "env": env, "obs_dim": obs, "act_dim": act, "backend": name,
                    "updates_per_s": rate, "rounds": rates[i],
                    "gflops": has_peer(algo).then(|| rate * flops / 1e9),
                    "flops_per_update": has_peer(algo).then_some(flops), "pytorch_updates_per_s": torch_rate,
                    "pytorch_rounds": torch_rates, "ratio_vs_pytorch": ratio, "peer_error": torch_err,
                }));
            }
        }
    }
    println!("medians of {} interleaved rounds; targets: the continuation update ≥ 2× PyTorch, a baseline ≥ 1.5×; GFLOP/s counts the critics' matmuls only", args.rounds.max(1));
    // The machine's sgemm rate for the critics' largest product, for the GFLOP/s above.
    let peak_1 = anneal_learners::fused::sgemm_gflops(cfg.batch_size, 300, 400, 200, 5);
    println!(
        "sgemm [{}×400]·[400×300] through the same kernel: {peak_1:.1} GFLOP/s on one core, \
         so about {:.0} GFLOP/s on {threads} threads",
        cfg.batch_size,
        peak_1 * threads as f64
    );
    if let Some(p) = &args.json {
        let doc = serde_json::json!({
            "threads": threads, "updates": args.updates, "cql_updates": args.cql_updates, "rows": rows,
            "sgemm_gflops_one_core": peak_1, "sgemm_gflops_peak": peak_1 * threads as f64,
        });
        std::fs::write(p, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
