//! `anneal bench train`: full updates/s of each learner (behavior, critics, actor, targets;
//! batch 100, K = 4, critics 400-300) on Hopper and Walker2d sizes, for the fused and burn-flex
//! engines, against the peers measured in the same run with the same thread count: the same
//! updates written in PyTorch eager (`scripts/peers/bench_train_torch.py`: continuation, CQL,
//! ABM, BRAC)
//! and in JAX under `jit` (`bench_train_jax.py`: continuation), and d3rlpy's own learners
//! configured to the same networks (`bench_train_d3rlpy.py`: BC, BCQ, BEAR, CQL, CRR). With
//! `--atari-updates`, the Atari updates of `--atari-algos` (continuation, BC, BCQ, REM, CQL;
//! batch 32, Nature-DQN CNNs) on burn-flex against the same updates in PyTorch eager
//! (`bench_train_atari_torch.py`) and d3rlpy's discrete learners (`bench_train_atari_d3rlpy.py`:
//! BC, BCQ, CQL). Prints a table; `--json FILE` writes the figures.

use anneal_datasets::sample::Batch;
use anneal_learners::discrete::DiscreteAlgo;
use anneal_learners::{Algo, Backend, TrainConfig};
use anyhow::{Context, Result};
use clap::Args;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

/// A peer of the training benchmark: a Python script in `scripts/peers/`, run with the peers'
/// venv, printing one JSON line with `updates_per_s`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Peer {
    PyTorch,
    Jax,
    D3rlpy,
}

impl Peer {
    pub const ALL: [Peer; 3] = [Peer::PyTorch, Peer::Jax, Peer::D3rlpy];

    pub fn name(self) -> &'static str {
        match self {
            Peer::PyTorch => "pytorch",
            Peer::Jax => "jax",
            Peer::D3rlpy => "d3rlpy",
        }
    }

    /// The column label of the tables.
    pub fn label(self) -> &'static str {
        match self {
            Peer::PyTorch => "PyTorch eager",
            Peer::Jax => "JAX jit",
            Peer::D3rlpy => "d3rlpy",
        }
    }

    fn script(self) -> &'static str {
        match self {
            Peer::PyTorch => "scripts/peers/bench_train_torch.py",
            Peer::Jax => "scripts/peers/bench_train_jax.py",
            Peer::D3rlpy => "scripts/peers/bench_train_d3rlpy.py",
        }
    }

    /// The script that installs this peer into `.venv-peers`.
    pub fn install(self) -> &'static str {
        match self {
            Peer::PyTorch => "scripts/peers/install-torch",
            Peer::Jax => "scripts/peers/install-jax",
            Peer::D3rlpy => "scripts/peers/install-d3rlpy",
        }
    }

    /// The Python module whose absence means the peer is not installed.
    fn module(self) -> &'static str {
        match self {
            Peer::PyTorch => "torch",
            Peer::Jax => "jax",
            Peer::D3rlpy => "d3rlpy",
        }
    }

    /// The script of this peer's Atari updates, if it has any.
    fn atari_script(self) -> Option<&'static str> {
        match self {
            Peer::PyTorch => Some("scripts/peers/bench_train_atari_torch.py"),
            Peer::Jax => None,
            Peer::D3rlpy => Some("scripts/peers/bench_train_atari_d3rlpy.py"),
        }
    }

    /// Whether this peer has the Atari update of `algo`.
    pub fn has_atari(self, algo: DiscreteAlgo) -> bool {
        use DiscreteAlgo as D;
        match self {
            Peer::PyTorch => matches!(algo, D::Continuation | D::Bc | D::Bcq | D::Rem | D::Cql),
            Peer::Jax => false,
            Peer::D3rlpy => matches!(algo, D::Bc | D::Bcq | D::Cql),
        }
    }

    /// Whether this peer has `algo`'s update.
    pub fn has(self, algo: Algo) -> bool {
        match self {
            Peer::PyTorch => matches!(
                algo,
                Algo::Continuation | Algo::Cql | Algo::Abm | Algo::Brac
            ),
            Peer::Jax => matches!(algo, Algo::Continuation),
            Peer::D3rlpy => matches!(
                algo,
                Algo::Bc | Algo::Bcq | Algo::Bear | Algo::Cql | Algo::Crr
            ),
        }
    }
}

impl std::str::FromStr for Peer {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Peer::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown peer {s:?} (pytorch, jax, d3rlpy)"))
    }
}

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
    /// Algorithms to measure (comma-separated): `continuation`, `cql` (CQL(H), N = 10), `crr`,
    /// `abm`, `brac`, `bcq` and `bear` on every --backends (the fused engine serves the
    /// critics of all of them), and `bc` (no critics: on burn-flex).
    #[arg(long, default_value = "continuation")]
    pub algos: String,
    /// Peers to run beside each algorithm that has them (comma-separated: `pytorch`, `jax`,
    /// `d3rlpy`; `none` for none). A peer that is not installed is reported, not fatal.
    #[arg(long, default_value = "pytorch,jax,d3rlpy")]
    pub peers: String,
    /// Also time the Atari updates of `--atari-algos` (batch 32, 6 actions, Nature-DQN CNNs)
    /// on burn-flex against the same updates in PyTorch eager
    /// (`scripts/peers/bench_train_atari_torch.py`) and d3rlpy's discrete learners
    /// (`bench_train_atari_d3rlpy.py`: bc, bcq, cql), this many updates. 0: not measured.
    #[arg(long, default_value_t = 0)]
    pub atari_updates: u64,
    /// The Atari algorithms to time (comma-separated): `continuation` (β, π and K = 4 CNNs
    /// trained, the K targets, π and β forward at s′), `bc`, `bcq`, `rem`, `cql`.
    #[arg(long, default_value = "continuation")]
    pub atari_algos: String,
    /// Timed updates of each baseline per configuration (a CQL update costs ~30× a
    /// continuation update).
    #[arg(long, default_value_t = 30)]
    pub cql_updates: u64,
}

/// Multiply-adds of one row through a dense network of `sizes`.
fn mlp_macs(sizes: &[usize]) -> f64 {
    sizes.windows(2).map(|w| (w[0] * w[1]) as f64).sum()
}

/// `[first, hidden…, last]`.
fn layers(first: usize, hidden: &[usize], last: usize) -> Vec<usize> {
    let mut v = vec![first];
    v.extend(hidden);
    v.push(last);
    v
}

/// Matmul FLOPs of one full update of `algo` past its warm-up, counted as the least work the
/// algorithm needs (a backward pass ≈ 2× its forward; an input gradient alone ≈ 1×, through
/// the one critic a minimum picks): the critics (the K trained on the batch, their targets at
/// s′, every view an actor or an advantage takes), and BCQ's and BEAR's VAEs and BCQ's
/// perturbation model. The linear Gaussian policies are left out (under 1 % here); BC, which
/// has nothing else, counts none (NaN).
pub(crate) fn flops_per_update(obs: usize, act: usize, cfg: &TrainConfig, algo: Algo) -> f64 {
    let (b, k) = (cfg.batch_size as f64, cfg.num_critics as f64);
    let c = mlp_macs(&layers(obs + act, &cfg.critic_hidden, 1)); // one critic, one row
    let lat = 2 * act;
    let macs = match algo {
        Algo::Bc => return f64::NAN,
        // Trained on the batch (3×), the targets at s′ (1×), the actor's view at ã through
        // every critic (their mean: 2×).
        Algo::Continuation | Algo::Constant => 6.0 * k * b * c,
        // As the continuation update, the trained pass over the batch and 3N proposals.
        Algo::Cql => (3.0 * (1 + 3 * cfg.cql.samples) as f64 + 3.0) * k * b * c,
        // Targets at s′, the advantage's m samples (forward), the step.
        Algo::Crr => (4.0 + cfg.crr.samples as f64) * k * b * c,
        // As CRR, plus SVG(0) through every critic at ã.
        Algo::Abm => (6.0 + cfg.abm.samples as f64) * k * b * c,
        // Targets at s′, the actor's view at ã (forward; the input gradient of the minimum),
        // the step.
        Algo::Brac => (5.0 * k + 1.0) * b * c,
        Algo::Bcq => {
            let n = cfg.bcq.samples as f64;
            let enc = mlp_macs(&layers(obs + act, &cfg.bcq.vae_hidden, 2 * lat));
            let dec = mlp_macs(&layers(obs + lat, &cfg.bcq.vae_hidden, act));
            let pert = mlp_macs(&layers(obs + act, &cfg.bcq.perturb_hidden, act));
            3.0 * b * (enc + dec) // the VAE's step
                + b * n * (dec + pert + k * c) // the target's N perturbed samples at s′
                + 3.0 * k * b * c // the critics' step
                + b * n * (dec + pert + c) // the figures: N candidates at s, Q_1 of each
                + k * b * c // every critic at the chosen candidate
                + 3.0 * b * pert + 2.0 * b * c // ξ_φ's step through Q_1
        }
        Algo::Bear => {
            let (n, m) = (cfg.bear.samples as f64, cfg.bear.mmd_samples as f64);
            let enc = mlp_macs(&layers(obs + act, &cfg.bear.vae_hidden, 2 * lat));
            let dec = mlp_macs(&layers(obs + lat, &cfg.bear.vae_hidden, act));
            3.0 * b * (enc + dec) // the VAE's step
                + b * m * dec // its M samples at s for the MMD
                + k * b * n * c // the target's N samples of π at s′
                + 3.0 * k * b * c // the critics' step
                + (k + 1.0) * b * m * c // the actor's view at its M samples
        }
    };
    2.0 * macs
}

/// Whether `algo`'s update has matmul FLOPs counted (all but BC's linear policies).
fn counts_flops(algo: Algo) -> bool {
    algo != Algo::Bc
}

/// Multiply-adds of one frame stack through a Nature-DQN CNN's torso (the three
/// convolutions) and one head (dense 3136 → 512, then 512 → `outputs`), forward.
fn cnn_macs(outputs: usize) -> (f64, f64) {
    let torso = (400 * 256 * 32 + 81 * 512 * 64 + 49 * 576 * 64) as f64;
    let head = (3136 * 512 + 512 * outputs) as f64;
    (torso, head)
}

/// Matmul FLOPs of one Atari update of `algo` at `batch`: a trained network costs 3× its
/// forward less the first convolution's input gradient (the frames need none).
pub(crate) fn atari_flops(algo: DiscreteAlgo, actions: usize, batch: usize, critics: usize) -> f64 {
    const CONV1: f64 = (400 * 256 * 32) as f64;
    let one = |outputs: usize| {
        let (t, h) = cnn_macs(outputs);
        t + h
    };
    let trained = |fwd: f64| 3.0 * fwd - CONV1;
    let per_row = match algo {
        // β, π and the K critics trained at s; π, β and the K targets forward at s′.
        DiscreteAlgo::Continuation | DiscreteAlgo::Constant => {
            (critics + 2) as f64 * (trained(one(actions)) + one(actions))
        }
        DiscreteAlgo::Bc => trained(one(actions)),
        DiscreteAlgo::Bcq => {
            // One torso, two heads: trained at s; the online net (both heads) and the
            // target's Q head at s′.
            let (t, h) = cnn_macs(actions);
            trained(t + 2.0 * h) + (t + 2.0 * h) + (t + h)
        }
        DiscreteAlgo::Rem => {
            let heads = anneal_learners::discrete::DiscreteConfig::default().rem_heads;
            let o = one(actions * heads);
            trained(o) + o
        }
        DiscreteAlgo::Cql => trained(one(actions)) + one(actions),
    };
    2.0 * per_row * batch as f64
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn measure(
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

/// One run of a peer's script with `args`: its updates/s, or why there is none (the peer
/// missing from `python`, or the script's last line of error).
fn run_peer_script(
    which: Peer,
    python: &std::path::Path,
    script: &str,
    args: &[String],
) -> Result<f64, String> {
    let out = std::process::Command::new(python)
        .arg(repo_root().join(script))
        .args(args)
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains(&format!("No module named '{}'", which.module())) {
            return Err(format!(
                "the {} peer is missing: {} has no {} (install it with {})",
                which.label(),
                python.display(),
                which.module(),
                which.install()
            ));
        }
        return Err(format!(
            "the {} peer failed: {}",
            which.label(),
            err.lines().last().unwrap_or("")
        ));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .map_err(|e| format!("{} peer output: {e}", which.label()))?;
    v["updates_per_s"]
        .as_f64()
        .ok_or_else(|| format!("{} peer output has no updates_per_s", which.label()))
}

/// The peer `which` of [`measure_atari`] for `algo`: its updates/s, or why there is none.
fn atari_peer(
    which: Peer,
    python: &std::path::Path,
    algo: DiscreteAlgo,
    n: u64,
    warmup: u64,
    threads: usize,
) -> Result<f64, String> {
    let script = which
        .atari_script()
        .ok_or_else(|| format!("the {} peer has no Atari updates", which.label()))?;
    let args = [
        "--algo",
        algo.name(),
        "--actions",
        &ATARI_ACTIONS.to_string(),
        "--updates",
        &n.to_string(),
        "--warmup",
        &warmup.to_string(),
        "--threads",
        &threads.to_string(),
    ]
    .map(String::from);
    run_peer_script(which, python, script, &args)
}

/// `--peers`: comma-separated peer names, or `none`.
pub(crate) fn parse_peers(s: &str) -> Result<Vec<Peer>> {
    if s.trim() == "none" {
        return Ok(Vec::new());
    }
    s.split(',')
        .map(|p| p.trim().parse::<Peer>().map_err(anyhow::Error::msg))
        .collect()
}

/// The repository root: the `anneal` package is the workspace root (Cargo.toml).
pub(crate) fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The peers' Python: `--python`, then $ANNEAL_PEER_PYTHON, then `.venv-peers/bin/python`
/// (the `scripts/peers/install-*` venv), then `.venv/bin/python`.
pub(crate) fn peer_python(arg: Option<PathBuf>) -> PathBuf {
    arg.or_else(|| std::env::var_os("ANNEAL_PEER_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| {
            let root = repo_root();
            let peers = root.join(".venv-peers/bin/python");
            if peers.exists() {
                peers
            } else {
                root.join(".venv/bin/python")
            }
        })
}

/// One run of `peer`'s script on `algo` at `cfg`'s batch, critic count and widths:
/// its updates/s, or why there is none.
#[allow(clippy::too_many_arguments)]
pub(crate) fn peer(
    which: Peer,
    python: &std::path::Path,
    algo: Algo,
    obs: usize,
    act: usize,
    cfg: &TrainConfig,
    updates: u64,
    warmup: u64,
    threads: usize,
) -> Result<f64, String> {
    let hidden = cfg
        .critic_hidden
        .iter()
        .map(|h| h.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let args = [
        "--obs",
        &obs.to_string(),
        "--act",
        &act.to_string(),
        "--batch",
        &cfg.batch_size.to_string(),
        "--critics",
        &cfg.num_critics.to_string(),
        "--hidden",
        &hidden,
        "--updates",
        &updates.to_string(),
        "--warmup",
        &warmup.min(updates).to_string(),
        "--threads",
        &threads.to_string(),
        "--algo",
        &algo.to_string(),
    ]
    .map(String::from);
    run_peer_script(which, python, which.script(), &args)
}

/// The median of `v` (upper median for an even count); NaN when empty.
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The thread count both sides use: `--threads`, then RAYON_NUM_THREADS, then the cores.
pub(crate) fn thread_count(arg: Option<usize>) -> usize {
    arg.or_else(|| {
        std::env::var("RAYON_NUM_THREADS")
            .ok()
            .and_then(|v| v.parse().ok())
    })
    .unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    })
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
        .map(|(p, pr)| {
            let m = (!pr.rounds.is_empty()).then(|| median(pr.rounds.clone()));
            serde_json::json!({
                "peer": p.name(), "label": p.label(),
                "updates_per_s": m, "rounds": pr.rounds,
                "ratio": m.map(|m| rate / m), "error": pr.error,
            })
        })
        .collect()
}

pub fn run(args: BenchTrainArgs) -> Result<()> {
    let cfg = TrainConfig {
        bc_updates: 1000,
        ..TrainConfig::default()
    };
    let threads = thread_count(args.threads);
    let python = peer_python(args.python.clone());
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
    let peers = parse_peers(&args.peers)?;
    let atari_algos: Vec<DiscreteAlgo> = args
        .atari_algos
        .split(',')
        .map(|a| a.trim().parse::<DiscreteAlgo>().map_err(anyhow::Error::msg))
        .collect::<Result<_>>()?;
    if atari_algos.contains(&DiscreteAlgo::Constant) {
        anyhow::bail!(
            "bench train's Atari rows measure continuation, bc, bcq, rem and cql, not constant \
             (the continuation update with λ = 1)"
        );
    }
    if let Some(a) = algos.iter().find(|a| matches!(a, Algo::Constant)) {
        anyhow::bail!(
            "bench train measures continuation, bc and the baselines cql, bcq, bear, crr, abm, \
             brac, not {a} (constant is the continuation update with λ = 1)"
        );
    }
    println!(
        "full update (behavior + {} critics {:?} + actor + targets), batch {}, {} threads, {} timed updates ({} for the baselines)",
        cfg.num_critics, cfg.critic_hidden, cfg.batch_size, threads, args.updates, args.cql_updates
    );
    println!(
        "{:<10} {:<18} {:>10} {:>10}   peers (updates/s, anneal's ratio)",
        "env", "learner", "updates/s", "GFLOP/s"
    );
    let mut rows = Vec::new();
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
        let its_peers: Vec<Peer> = peers.iter().copied().filter(|p| p.has(algo)).collect();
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
            for _ in 0..args.rounds.max(1) {
                for (p, pr) in its_peers.iter().zip(peer_rates.iter_mut()) {
                    match peer(*p, &python, algo, obs, act, &cfg, n, args.warmup, threads) {
                        Ok(r) => pr.rounds.push(r),
                        Err(e) => pr.error = Some(e),
                    }
                }
                for (i, b) in bks.iter().enumerate() {
                    rates[i].push(
                        measure(algo, *b, obs, act, &cfg, args.warmup.min(n), n)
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
                    (false, _) => println!(
                        "{env:<10} {:<18} {:>10.1} {:>10}",
                        label(p.name()),
                        median(pr.rounds.clone()),
                        if flops.is_nan() {
                            "-".to_string()
                        } else {
                            format!("{:.1}", median(pr.rounds.clone()) * flops / 1e9)
                        }
                    ),
                    (true, Some(e)) => println!("{env:<10} {:<18} {e}", label(p.name())),
                    (true, None) => {}
                }
            }
            for (i, b) in bks.iter().enumerate() {
                let rate = median(rates[i].clone());
                let name = format!("{b:?}").to_lowercase();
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
                            format!("{:.2}× {}", rate / median(pr.rounds.clone()), p.name())
                        }
                    })
                    .collect();
                println!(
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
    if args.atari_updates > 0 {
        let n = args.atari_updates;
        let warmup = args.warmup.min(n).max(1);
        for &algo in &atari_algos {
            let its_peers: Vec<Peer> = peers
                .iter()
                .copied()
                .filter(|p| p.has_atari(algo))
                .collect();
            let mut ours = Vec::new();
            let mut theirs: Vec<PeerRates> =
                its_peers.iter().map(|_| PeerRates::default()).collect();
            for _ in 0..args.rounds.max(1) {
                for (p, pr) in its_peers.iter().zip(theirs.iter_mut()) {
                    match atari_peer(*p, &python, algo, n, warmup, threads) {
                        Ok(r) => pr.rounds.push(r),
                        Err(e) => pr.error = Some(e),
                    }
                }
                ours.push(
                    measure_atari(algo, Backend::Flex, warmup, n)
                        .with_context(|| format!("measuring the Atari {} update", algo.name()))?,
                );
            }
            let rate = median(ours.clone());
            let critics = anneal_learners::discrete::DiscreteConfig::default().num_critics;
            let flops = atari_flops(algo, ATARI_ACTIONS, 32, critics);
            let peer_docs = peer_docs(&its_peers, &theirs, rate);
            let versus: Vec<String> = its_peers
                .iter()
                .zip(&theirs)
                .map(|(p, pr)| match (pr.rounds.is_empty(), &pr.error) {
                    (false, _) => {
                        let m = median(pr.rounds.clone());
                        format!("{:.2}× {} ({m:.2} /s)", rate / m, p.name())
                    }
                    (true, Some(e)) => e.clone(),
                    (true, None) => format!("{} missing", p.name()),
                })
                .collect();
            println!(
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
    println!("medians of {} interleaved rounds; targets: the continuation update ≥ 2× PyTorch and ≥ 1.5× JAX, a baseline ≥ 1.5× its peers; GFLOP/s counts the least matmul work of each update (flops_per_update, atari_flops)", args.rounds.max(1));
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
            "atari": atari,
            "sgemm_gflops_one_core": peak_1, "sgemm_gflops_peak": peak_1 * threads as f64,
        });
        std::fs::write(p, serde_json::to_string_pretty(&doc)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
