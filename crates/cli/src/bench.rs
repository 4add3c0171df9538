//! `anneal bench …`: each benchmark's arguments and the terminal its text goes to. The
//! benchmarks themselves (the measurements, the peers, the FLOP counts, the JSON and the
//! reports) are `anneal_bench`'s; here each command's arguments become its `Options`.

use anneal_bench::{all, env, eval, ppo, scaling, train, Output, Peer};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BenchCmd {
    /// Every benchmark below (and collection) in one run, into one markdown report with the
    /// machine, each figure and each ratio against its peer.
    All(BenchAllArgs),
    /// Env steps/s through the bridge against in-process gymnasium and AsyncVectorEnv,
    /// and round-trip latency against a multiprocessing Pipe.
    Env(BenchEnvArgs),
    /// Batch evaluation through the bridge against a plain gymnasium loop with a numpy policy.
    Eval(BenchEvalArgs),
    /// Collection (`anneal collect`'s path, into a dataset file) against a plain gymnasium
    /// loop filling numpy arrays: the collection figure of `bench all`, alone.
    Collect(BenchCollectArgs),
    /// `expert train --algo ppo`'s learner through the bridge against the same PPO in PyTorch
    /// (CleanRL's, with AsyncVectorEnv): env steps/s and the wall time to a training return.
    Ppo(BenchPpoArgs),
    /// Full learner updates/s (fused and burn-flex engines) against PyTorch, JAX and d3rlpy
    /// peers.
    Train(BenchTrainArgs),
    /// The continuation update's updates/s against the batch and the critics' width, for
    /// anneal and its PyTorch and JAX peers: a markdown table, a figure and the JSON.
    Scaling(BenchScalingArgs),
}

#[derive(Args)]
pub struct BenchAllArgs {
    /// The markdown report; the raw JSON of each benchmark goes beside it.
    #[arg(long, default_value = "bench-out/report.md")]
    pub out: PathBuf,
    /// A short run (one round, small sizes) to check that everything runs; its figures are
    /// not representative.
    #[arg(long)]
    pub quick: bool,
    /// Interleaved rounds of each throughput figure (medians are reported).
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Transitions collected by each side in the collection benchmark.
    #[arg(long, default_value_t = 100_000)]
    pub collect_samples: usize,
    /// Timed learner updates per configuration in the training benchmark.
    #[arg(long, default_value_t = 300)]
    pub train_updates: u64,
    /// Env steps per PPO run in the PPO benchmark (each side, each round).
    #[arg(long, default_value_t = 200_000)]
    pub ppo_env_steps: u64,
    /// The training return whose first crossing the PPO benchmark times.
    #[arg(long, default_value_t = 500.0)]
    pub ppo_target_return: f64,
    /// The expert whose behavior mixture (α = 0.6) is collected and whose θ_opt is evaluated.
    #[arg(long, default_value = "assets/experts/Hopper-v5.json")]
    pub expert: PathBuf,
}

#[derive(Args)]
pub struct BenchEnvArgs {
    /// The env for the throughput figures.
    #[arg(long, default_value = "Hopper-v5")]
    pub env: String,
    /// Sidecars (W) for the vectorised figures.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Envs per sidecar (N).
    #[arg(long, default_value_t = 4)]
    pub envs_per_worker: usize,
    /// Env steps per throughput measurement.
    #[arg(long, default_value_t = 40_000)]
    pub steps: usize,
    /// Round trips per latency measurement.
    #[arg(long, default_value_t = 20_000)]
    pub iters: usize,
    /// Throughput figures are measured this many times, interleaved with their peers, and
    /// the median of each is reported (the machines here are shared and noisy).
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// A short run (a few seconds per figure, one round) for smoke tests and the demo.
    #[arg(long)]
    pub quick: bool,
    /// The Rust side's spin budget in µs, 0 to block at once (default: the pool's).
    #[arg(long)]
    pub spin_us: Option<u64>,
    /// The sidecars' spin budget in µs (default: the pool's).
    #[arg(long)]
    pub sidecar_spin_us: Option<u32>,
    /// Write raw figures and ratios as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Env kwargs (a JSON object) for the throughput figures, given to the sidecars and the
    /// gymnasium peers alike, e.g. `{"max_episode_steps": 4000}`.
    #[arg(long)]
    pub env_kwargs: Option<String>,
    /// Atari preprocessing on both sides (`dqn`: `"preprocess": "dqn"` in the env kwargs, see
    /// PROTOCOL.md), with 4-frame stacks: built on the Rust side from the bridge's single frames,
    /// by `FrameStackObservation(4)` in the peers.
    #[arg(long, value_parser = ["dqn"])]
    pub preprocess: Option<String>,
}

#[derive(Args)]
pub struct BenchEvalArgs {
    /// The policy to evaluate (an expert file).
    #[arg(long, default_value = "assets/experts/Hopper-v5.json")]
    pub policy: PathBuf,
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 4)]
    pub envs_per_worker: usize,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Args)]
pub struct BenchCollectArgs {
    /// The expert whose β (α = 0.6) is collected.
    #[arg(long, default_value = "assets/experts/Hopper-v5.json")]
    pub expert: PathBuf,
    #[arg(long, default_value_t = 100_000)]
    pub samples: usize,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

#[derive(Args)]
pub struct BenchPpoArgs {
    #[arg(long, default_value = "Hopper-v5")]
    pub env: String,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 2)]
    pub envs_per_worker: usize,
    /// Steps per env per iteration (both sides).
    #[arg(long, default_value_t = 1024)]
    pub rollout_steps: usize,
    /// Env steps per run (both sides).
    #[arg(long, default_value_t = 200_000)]
    pub env_steps: u64,
    /// Interleaved rounds (seeds 0, 1, …); the medians are reported.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// The training return whose first crossing is timed.
    #[arg(long, default_value_t = 1000.0)]
    pub target_return: f64,
    /// The peer's Python (default: $ANNEAL_PEER_PYTHON, then .venv-peers).
    #[arg(long)]
    pub python: Option<PathBuf>,
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl BenchPpoArgs {
    fn options(self) -> ppo::Options {
        ppo::Options {
            env: self.env,
            workers: self.workers,
            envs_per_worker: self.envs_per_worker,
            rollout_steps: self.rollout_steps,
            env_steps: self.env_steps,
            rounds: self.rounds,
            target_return: self.target_return,
            python: self.python,
            peer_optional: false,
            json: self.json,
        }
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
    /// π's and β's mean: `linear` (the paper's) or `mlp` (the config's `policy_hidden`,
    /// 256-256; with `--peers none`, since the peers implement the linear one).
    #[arg(long, default_value = "linear", value_parser = policy_kind)]
    pub policy: anneal_learners::PolicyKind,
    /// Backends to measure (comma-separated: `fused`, `fused-pinned`, `flex`; `ndarray` needs
    /// a build with `--features anneal-learners/ndarray`).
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

#[derive(Args, Debug)]
pub struct BenchScalingArgs {
    /// The markdown report; the figure and the JSON go beside it (`.png`, `.json`).
    #[arg(long, default_value = "docs/results/bench-scaling.md")]
    pub out: PathBuf,
    /// Batch sizes (comma-separated).
    #[arg(long, default_value = "100,256,1024")]
    pub batches: String,
    /// Critic widths (`;`-separated, each a comma-separated list of hidden sizes).
    #[arg(long, default_value = "256,256;400,300;1024,1024")]
    pub widths: String,
    /// Interleaved rounds (anneal, then each peer); the median of each is reported.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Seconds each timing aims at (the update count follows from a first estimate).
    #[arg(long, default_value_t = 1.5)]
    pub seconds: f64,
    /// Peers (comma-separated: `pytorch`, `jax`; `none` for none).
    #[arg(long, default_value = "pytorch,jax")]
    pub peers: String,
    /// Python with the peers (see `bench train --python`).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Threads on both sides (default: RAYON_NUM_THREADS, then the cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// A benchmark's report on stdout, its progress on stderr.
struct Terminal;

impl Output for Terminal {
    fn report(&mut self, text: &str) {
        print!("{text}");
    }

    fn progress(&mut self, line: &str) {
        eprintln!("{line}");
    }
}

pub fn run(cmd: BenchCmd) -> Result<()> {
    let out = &mut Terminal;
    match cmd {
        BenchCmd::All(a) => all::run(&a.options(), out).map(drop),
        BenchCmd::Env(a) => env::run(&a.options(), out).map(drop),
        BenchCmd::Eval(a) => eval::run(&a.options(), out).map(drop),
        BenchCmd::Collect(a) => {
            anyhow::ensure!(a.samples > 0, "--samples must be at least 1");
            all::run_collect(&a.expert, a.samples, a.json.as_deref(), out).map(drop)
        }
        BenchCmd::Ppo(a) => ppo::run(&a.options(), out).map(drop),
        BenchCmd::Train(a) => train::run(&a.options()?, out).map(drop),
        BenchCmd::Scaling(a) => scaling::run(&a.options()?, out).map(drop),
    }
}

/// A comma-separated list of names, each parsed as a `T`.
fn names<T>(s: &str) -> Result<Vec<T>>
where
    T: std::str::FromStr<Err = String>,
{
    s.split(',')
        .map(|v| v.trim().parse::<T>().map_err(anyhow::Error::msg))
        .collect()
}

/// `--peers`: comma-separated peer names, or `none`.
fn peers(s: &str) -> Result<Vec<Peer>> {
    if s.trim() == "none" {
        return Ok(Vec::new());
    }
    names(s)
}

/// A comma-separated list of positive integers (`what` names the option in the error).
fn sizes(s: &str, what: &str) -> Result<Vec<usize>> {
    s.split(',')
        .map(|v| {
            v.trim()
                .parse::<usize>()
                .ok()
                .filter(|&v| v > 0)
                .with_context(|| format!("{what}: {v:?} is not a positive integer"))
        })
        .collect()
}

impl BenchAllArgs {
    fn options(self) -> all::Options {
        all::Options {
            out: self.out,
            quick: self.quick,
            rounds: self.rounds,
            collect_samples: self.collect_samples,
            train_updates: self.train_updates,
            ppo_env_steps: self.ppo_env_steps,
            ppo_target_return: self.ppo_target_return,
            expert: self.expert,
            command: std::env::args().collect::<Vec<_>>().join(" "),
        }
    }
}

impl BenchEnvArgs {
    fn options(self) -> env::Options {
        env::Options {
            env: self.env,
            workers: self.workers,
            envs_per_worker: self.envs_per_worker,
            steps: self.steps,
            iters: self.iters,
            rounds: self.rounds,
            quick: self.quick,
            spin_us: self.spin_us,
            sidecar_spin_us: self.sidecar_spin_us,
            json: self.json,
            env_kwargs: self.env_kwargs,
            preprocess: self.preprocess,
        }
    }
}

impl BenchEvalArgs {
    fn options(self) -> eval::Options {
        eval::Options {
            policy: self.policy,
            episodes: self.episodes,
            workers: self.workers,
            envs_per_worker: self.envs_per_worker,
            json: self.json,
        }
    }
}

impl BenchTrainArgs {
    fn options(self) -> Result<train::Options> {
        Ok(train::Options {
            backends: names(&self.backends)?,
            algos: names(&self.algos)?,
            peers: peers(&self.peers)?,
            atari_algos: names(&self.atari_algos)?,
            json: self.json,
            updates: self.updates,
            warmup: self.warmup,
            rounds: self.rounds,
            python: self.python,
            threads: self.threads,
            atari_updates: self.atari_updates,
            cql_updates: self.cql_updates,
            policy: self.policy,
        })
    }
}

impl BenchScalingArgs {
    fn options(self) -> Result<scaling::Options> {
        Ok(scaling::Options {
            batches: sizes(&self.batches, "--batches")?,
            widths: self
                .widths
                .split(';')
                .map(|w| sizes(w, "--widths"))
                .collect::<Result<_>>()?,
            peers: peers(&self.peers)?,
            out: self.out,
            rounds: self.rounds,
            seconds: self.seconds,
            python: self.python,
            threads: self.threads,
        })
    }
}

fn policy_kind(s: &str) -> Result<anneal_learners::PolicyKind, String> {
    match s {
        "linear" => Ok(anneal_learners::PolicyKind::Linear),
        "mlp" => Ok(anneal_learners::PolicyKind::Mlp),
        o => Err(format!("unknown policy {o:?}: expected linear or mlp")),
    }
}
