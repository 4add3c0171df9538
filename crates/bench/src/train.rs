//! `anneal bench train`: full updates/s of each learner (behavior, critics, actor, targets;
//! batch 100, K = 4, critics 400-300) on Hopper and Walker2d sizes, for the fused and burn-flex
//! engines, against the peers measured in the same run with the same thread count: the same
//! updates written in PyTorch eager (`scripts/peers/bench_train_torch.py`: continuation, CQL,
//! ABM, BRAC)
//! and in JAX under `jit` (`bench_train_jax.py`: continuation), and d3rlpy's own learners
//! configured to the same networks (`bench_train_d3rlpy.py`: BC, BCQ, BEAR, CQL, CRR). With
//! `atari_updates`, the Atari updates of `atari_algos` (continuation, BC, BCQ, REM, CQL;
//! batch 32, Nature-DQN CNNs) on burn-flex against the same updates in PyTorch eager
//! (`bench_train_atari_torch.py`) and d3rlpy's discrete learners (`bench_train_atari_d3rlpy.py`:
//! BC, BCQ, CQL). Prints a table; `json` gets the figures.

use crate::flops::{atari_flops, counts_flops, flops_per_update};
use crate::peers::{self, Peer};
use crate::{median, Output};
use anneal_datasets::sample::Batch;
use anneal_learners::discrete::DiscreteAlgo;
use anneal_learners::{Algo, Backend, PolicyKind, TrainConfig};
use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

/// What `bench train` measures (the CLI's `--…` of the same names).
#[derive(Debug, Clone)]
pub struct Options {
    /// Where the figures go as JSON.
    pub json: Option<PathBuf>,
    /// Timed updates per configuration.
    pub updates: u64,
    pub warmup: u64,
    /// Interleaved rounds (peer, then each backend); the median of each is reported.
    pub rounds: usize,
    /// The backends of every algorithm the fused engine serves (the others run on burn-flex).
    pub backends: Vec<Backend>,
    /// The peers' Python (None: $ANNEAL_PEER_PYTHON, then .venv-peers/bin/python, then
    /// .venv/bin/python).
    pub python: Option<PathBuf>,
    /// Threads for the peer (None: RAYON_NUM_THREADS, then the cores).
    pub threads: Option<usize>,
    /// The algorithms (all but `constant`, the continuation update with λ = 1).
    pub algos: Vec<Algo>,
    /// The peers run beside each algorithm that has them.
    pub peers: Vec<Peer>,
    /// Timed Atari updates of each of `atari_algos`; 0: not measured.
    pub atari_updates: u64,
    pub atari_algos: Vec<DiscreteAlgo>,
    /// Timed updates of each baseline per configuration.
    pub cql_updates: u64,
    /// π's and β's mean: the paper's linear one, or the MLP option (issue 42: what it adds to
    /// an update next to the critics). The peers implement the linear one only.
    pub policy: PolicyKind,
}

/// Updates/s of `algo` on `backend` at `obs` × `act` and `cfg`'s sizes, past its warm-up, on
/// one batch of random numbers.
#[allow(clippy::too_many_arguments)]
pub fn measure(
    algo: Algo,
    backend: Backend,
    obs: usize,
    act: usize,
    cfg: &TrainConfig,
    warmup: u64,
    n: u64,
) -> Result<f64> {
    let device = backend.device()?;
    let mut l = anneal_learners::registry::build(cfg, algo, obs, act, 0, &device, backend);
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

/// Actions of the Atari rows (Pong's and Breakout's full sets are 6 and 4; 6 costs more).
const ATARI_ACTIONS: usize = 6;

/// Updates/s of the Atari update of `algo` on `backend` (the continuation family past behavior
/// cloning), on one batch of 32 random frame stacks.
fn measure_atari(algo: DiscreteAlgo, backend: Backend, warmup: u64, n: u64) -> Result<f64> {
    use anneal_learners::discrete::{DiscreteConfig, DiscreteLearner};
    let device = backend.device()?;
    let cfg = DiscreteConfig::default();
    let mut l = DiscreteLearner::new(&cfg, algo, ATARI_ACTIONS, 0, &device);
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let mut batch = anneal_datasets::frames::FrameBatch::new(cfg.batch_size);
    for v in batch.obs.iter_mut().chain(batch.next_obs.iter_mut()) {
        *v = rng.random_range(0..=255u8);
    }
    for i in 0..cfg.batch_size {
        batch.actions[i] = rng.random_range(0..ATARI_ACTIONS as u32);
        batch.rewards[i] = rng.random_range(-1.0..1.0);
    }
    let j0 = l.schedule().bc_updates;
    for j in 0..warmup {
        l.update(j0 + j, &batch);
    }
    let t = Instant::now();
    for j in 0..n {
        l.update(j0 + warmup + j, &batch);
    }
    Ok(n as f64 / t.elapsed().as_secs_f64())
}

/// One peer's figures for one row.
#[derive(Default)]
struct PeerRates {
    rounds: Vec<f64>,
    error: Option<String>,
}

/// The JSON of each peer of a row whose anneal rate is `rate`: its median, rounds, anneal's
/// ratio to it, or why there is none.
fn peer_docs(peers: &[Peer], rates: &[PeerRates], rate: f64) -> Vec<serde_json::Value> {
    peers
        .iter()
        .zip(rates)
        .map(|(p, pr)| peers::peer_doc(*p, &pr.rounds, &pr.error, rate))
        .collect()
}

/// Runs the benchmark: its rows to `out` as they are measured, then the JSON to `o.json`.
/// Returns the JSON.
pub fn run(o: &Options, out: &mut dyn Output) -> Result<serde_json::Value> {
    let cfg = TrainConfig {
        bc_updates: 1000,
        policy: o.policy,
        ..TrainConfig::default()
    };
    if o.policy != PolicyKind::Linear && !o.peers.is_empty() {
        anyhow::bail!(
            "the peers implement the paper's linear policy only: measure --policy mlp with \
             --peers none (against --policy linear in a second run)"
        );
    }
    let threads = peers::thread_count(o.threads);
    let python = peers::peer_python(o.python.clone());
    if o.atari_algos.contains(&DiscreteAlgo::Constant) {
        anyhow::bail!(
            "bench train's Atari rows measure continuation, bc, bcq, rem and cql, not constant \
             (the continuation update with λ = 1)"
        );
    }
    if let Some(a) = o.algos.iter().find(|a| matches!(a, Algo::Constant)) {
        anyhow::bail!(
            "bench train measures continuation, bc and the baselines cql, bcq, bear, crr, abm, \
             brac, not {a} (constant is the continuation update with λ = 1)"
        );
    }
    outln!(
        out,
        "full update (behavior + {} critics {:?} + actor + targets), batch {}, {} threads, {} timed updates ({} for the baselines)",
        cfg.num_critics, cfg.critic_hidden, cfg.batch_size, threads, o.updates, o.cql_updates
    );
    if o.policy != PolicyKind::Linear {
        outln!(
            out,
            "policy: MLP {:?}, ReLU (π and β; not the paper's linear one)",
            cfg.policy_hidden
        );
    }
    outln!(
        out,
        "{:<10} {:<18} {:>10} {:>10}   peers (updates/s, anneal's ratio)",
        "env",
        "learner",
        "updates/s",
        "GFLOP/s"
    );
    let mut rows = Vec::new();
    for &algo in &o.algos {
        // The baselines without a fused path run on burn's autodiff only (on the fused
        // backend they would run the same code).
        let bks = if anneal_learners::registry::has_fused_critics(algo) {
            o.backends.clone()
        } else {
            vec![Backend::Flex]
        };
        let n = if algo.is_baseline() {
            o.cql_updates
        } else {
            o.updates
        };
        let its_peers: Vec<Peer> = o.peers.iter().copied().filter(|p| p.has(algo)).collect();
        for (env, obs, act) in [("Hopper", 11usize, 3usize), ("Walker2d", 17, 6)] {
            let flops = if counts_flops(algo) {
                flops_per_update(obs, act, &cfg, algo)
            } else {
                f64::NAN
            };
            // Interleaved rounds, median of each: a change in machine load hits all alike.
            let mut peer_rates: Vec<PeerRates> =
                its_peers.iter().map(|_| PeerRates::default()).collect();
            let mut rates: Vec<Vec<f64>> = vec![Vec::new(); bks.len()];
            for _ in 0..o.rounds.max(1) {
                for (p, pr) in its_peers.iter().zip(peer_rates.iter_mut()) {
                    match peers::update_rate(
                        *p, &python, algo, obs, act, &cfg, n, o.warmup, threads,
                    ) {
                        Ok(r) => pr.rounds.push(r),
                        Err(e) => pr.error = Some(e),
                    }
                }
                for (i, b) in bks.iter().enumerate() {
                    rates[i].push(
                        measure(algo, *b, obs, act, &cfg, o.warmup.min(n), n)
                            .with_context(|| format!("measuring {algo} {b:?} on {env} sizes"))?,
                    );
                }
            }
            let label = |b: &str| {
                if algo == Algo::Continuation {
                    b.to_string()
                } else {
                    format!("{algo}/{b}")
                }
            };
            for (p, pr) in its_peers.iter().zip(&peer_rates) {
                match (pr.rounds.is_empty(), &pr.error) {
                    (false, _) => outln!(
                        out,
                        "{env:<10} {:<18} {:>10.1} {:>10}",
                        label(p.name()),
                        median(&pr.rounds),
                        if flops.is_nan() {
                            "-".to_string()
                        } else {
                            format!("{:.1}", median(&pr.rounds) * flops / 1e9)
                        }
                    ),
                    (true, Some(e)) => outln!(out, "{env:<10} {:<18} {e}", label(p.name())),
                    (true, None) => {}
                }
            }
            for (i, b) in bks.iter().enumerate() {
                let rate = median(&rates[i]);
                let name = b.name().to_string();
                let gf = if flops.is_nan() {
                    "-".to_string()
                } else {
                    format!("{:.1}", rate * flops / 1e9)
                };
                let versus: Vec<String> = its_peers
                    .iter()
                    .zip(&peer_rates)
                    .map(|(p, pr)| {
                        if pr.rounds.is_empty() {
                            format!("{} missing", p.name())
                        } else {
                            format!("{:.2}× {}", rate / median(&pr.rounds), p.name())
                        }
                    })
                    .collect();
                outln!(
                    out,
                    "{env:<10} {:<18} {rate:>10.1} {gf:>10}   {}",
                    label(&name),
                    if versus.is_empty() {
                        "no peer".to_string()
                    } else {
                        versus.join(", ")
                    }
                );
                let peer_docs = peer_docs(&its_peers, &peer_rates, rate);
                rows.push(serde_json::json!({
                    "algo": algo.to_string(),
                    "env": env, "obs_dim": obs, "act_dim": act, "backend": name,
                    "updates_per_s": rate, "rounds": rates[i],
                    "gflops": counts_flops(algo).then(|| rate * flops / 1e9),
                    "flops_per_update": counts_flops(algo).then_some(flops),
                    "peers": peer_docs,
                }));
            }
        }
    }
    let mut atari = Vec::new();
    if o.atari_updates > 0 {
        let n = o.atari_updates;
        let warmup = o.warmup.min(n).max(1);
        for &algo in &o.atari_algos {
            let its_peers: Vec<Peer> = o
                .peers
                .iter()
                .copied()
                .filter(|p| p.has_atari(algo))
                .collect();
            let mut ours = Vec::new();
            let mut theirs: Vec<PeerRates> =
                its_peers.iter().map(|_| PeerRates::default()).collect();
            for _ in 0..o.rounds.max(1) {
                for (p, pr) in its_peers.iter().zip(theirs.iter_mut()) {
                    match peers::atari_update_rate(
                        *p,
                        &python,
                        algo,
                        ATARI_ACTIONS,
                        n,
                        warmup,
                        threads,
                    ) {
                        Ok(r) => pr.rounds.push(r),
                        Err(e) => pr.error = Some(e),
                    }
                }
                ours.push(
                    measure_atari(algo, Backend::Flex, warmup, n)
                        .with_context(|| format!("measuring the Atari {} update", algo.name()))?,
                );
            }
            let rate = median(&ours);
            let critics = anneal_learners::discrete::DiscreteConfig::default().num_critics;
            let flops = atari_flops(algo, ATARI_ACTIONS, 32, critics);
            let peer_docs = peer_docs(&its_peers, &theirs, rate);
            let versus: Vec<String> = its_peers
                .iter()
                .zip(&theirs)
                .map(|(p, pr)| match (pr.rounds.is_empty(), &pr.error) {
                    (false, _) => {
                        let m = median(&pr.rounds);
                        format!("{:.2}× {} ({m:.2} /s)", rate / m, p.name())
                    }
                    (true, Some(e)) => e.clone(),
                    (true, None) => format!("{} missing", p.name()),
                })
                .collect();
            outln!(
                out,
                "{:<10} {:<18} {rate:>10.2} {:>10.1}   {}",
                "Atari",
                format!("{}/flex", algo.name()),
                rate * flops / 1e9,
                if versus.is_empty() {
                    "no peer".to_string()
                } else {
                    versus.join(", ")
                }
            );
            atari.push(serde_json::json!({
                "algo": algo.name(), "backend": "flex", "batch": 32, "actions": ATARI_ACTIONS,
                "num_critics": critics,
                "updates": n, "updates_per_s": rate, "rounds": ours,
                "flops_per_update": flops, "gflops": rate * flops / 1e9,
                "peers": peer_docs,
            }));
        }
    }
    outln!(out, "medians of {} interleaved rounds; targets: the continuation update ≥ 2× PyTorch and ≥ 1.5× JAX, a baseline ≥ 1.5× its peers; GFLOP/s counts the least matmul work of each update (flops_per_update, atari_flops)", o.rounds.max(1));
    // The machine's sgemm rate for the critics' largest product, for the GFLOP/s above.
    use anneal_learners::fused::{sgemm_gflops, Kernels};
    let peak_1 = sgemm_gflops(Kernels::Gemm, cfg.batch_size, 300, 400, 200, 5);
    outln!(
        out,
        "sgemm [{}×400]·[400×300] through the same kernel: {peak_1:.1} GFLOP/s on one core, \
         so about {:.0} GFLOP/s on {threads} threads",
        cfg.batch_size,
        peak_1 * threads as f64
    );
    let pinned_1 = o
        .backends
        .contains(&Backend::FusedPinned)
        .then(|| sgemm_gflops(Kernels::pinned(), cfg.batch_size, 300, 400, 200, 5));
    if let Some(p) = pinned_1 {
        outln!(
            out,
            "the same product through the pinned sgemm (fused-pinned): {p:.1} GFLOP/s on one \
             core, {:.2}× gemm's",
            p / peak_1
        );
    }
    let doc = serde_json::json!({
        "threads": threads, "updates": o.updates, "cql_updates": o.cql_updates, "rows": rows,
        "atari": atari,
        "sgemm_gflops_one_core": peak_1, "sgemm_gflops_peak": peak_1 * threads as f64,
        "pinned_sgemm_gflops_one_core": pinned_1,
        "policy": if o.policy == PolicyKind::Linear { "linear" } else { "mlp" },
    });
    let doc = crate::with_fingerprint(doc);
    if let Some(p) = &o.json {
        crate::write_json(p, &doc)?;
    }
    Ok(doc)
}
