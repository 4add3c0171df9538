//! `anneal atari`: the Atari domain (section 4.2, C.3): the online DQN behavior agent, C.3's
//! dataset collection, offline training of the discrete learners, evaluation of every
//! checkpoint of a run, and the Table 2 / Figure 4 style table and curves.

use anneal_atari::dqn::{self, DqnConfig, DqnProgress};
use anneal_atari::run::{self as arun, Progress, TrainOptions};
use anneal_datasets::frames::FrameDataset;
use anneal_evaluators::atari as aeval;
use anneal_learners::discrete::config::{DiscreteAlgo, DiscreteConfig};
use anneal_learners::Backend;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use indicatif::ProgressBar;
use std::io::Write;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum AtariCmd {
    /// Train the online DQN that makes the behavior data (C.3) through the bridge.
    Dqn(DqnArgs),
    /// Collect a dataset with the DQN as in C.3 (per episode ε = 0.2 w.p. 0.8, else 0.001).
    Collect(CollectArgs),
    /// Train a discrete learner (ours, constant, bc, bcq, rem, cql) on an Atari dataset.
    Train(TrainArgs),
    /// Evaluate every checkpoint of a run (10 episodes, ε = 0.001 as in section 4.2).
    Eval(EvalArgs),
    /// Sizes and return distribution of an Atari dataset.
    Info(InfoArgs),
    /// Table 2 / Figure 4 from a `scripts/reproduce-atari` output directory.
    Table(TableArgs),
}

fn bar(len: u64, unit: &str, quiet: bool) -> ProgressBar {
    crate::progress::bar(
        len,
        unit,
        &format!("{{bar:30}} {{pos}}/{{len}} {unit}  {{msg}}  eta {{eta}}"),
        quiet,
    )
}

fn parse_kwargs(s: &Option<String>) -> Result<Option<serde_json::Value>> {
    match s {
        None => Ok(None),
        Some(s) => {
            let v: serde_json::Value = serde_json::from_str(s)
                .with_context(|| format!("--env-kwargs is not JSON: {s}"))?;
            anyhow::ensure!(v.is_object(), "--env-kwargs must be a JSON object, got {s}");
            Ok(Some(v))
        }
    }
}

#[derive(Args)]
pub struct DqnArgs {
    /// An ALE id, e.g. ALE/Pong-v5 (served with the DQN preprocessing).
    #[arg(long)]
    pub env: String,
    /// The DQN run directory (dqn.json, curve.csv, q.bpk).
    #[arg(long)]
    pub out: PathBuf,
    /// DQN hyper-parameters (TOML; keys of `DqnConfig`, unknown keys refused); the
    /// references' defaults when not given.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Overrides the config's total_steps.
    #[arg(long)]
    pub steps: Option<u64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Extra `gymnasium.make` kwargs (JSON object), e.g. '{"max_episode_steps": 20000}'.
    #[arg(long)]
    pub env_kwargs: Option<String>,
    /// Compute backend of the Q-network: flex (default) or ndarray on the CPU; wgpu or cuda
    /// with those features.
    #[arg(long, default_value = "flex")]
    pub backend: Backend,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Args)]
pub struct CollectArgs {
    /// The DQN run directory of `anneal atari dqn`.
    #[arg(long)]
    pub dqn: PathBuf,
    #[arg(long)]
    pub samples: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 4)]
    pub envs_per_worker: usize,
    /// Probability that an episode is played with ε = --eps-noisy (C.3: 0.8).
    #[arg(long, default_value_t = 0.8)]
    pub p_noisy: f64,
    #[arg(long, default_value_t = 0.2)]
    pub eps_noisy: f64,
    #[arg(long, default_value_t = 0.001)]
    pub eps_greedy: f64,
    /// Extra `gymnasium.make` kwargs (JSON object); the DQN's own when not given.
    #[arg(long)]
    pub env_kwargs: Option<String>,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Args)]
pub struct TrainArgs {
    /// The config (TOML, keys of `DiscreteConfig`; see configs/atari-*.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// The Atari dataset of `anneal atari collect`.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// ours (= continuation), constant, bc, bcq, rem or cql; the config's `algo` when not given.
    #[arg(long)]
    pub algo: Option<DiscreteAlgo>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub resume: bool,
    /// Compute backend of the networks: flex (default) or ndarray on the CPU; wgpu or cuda
    /// with those features.
    #[arg(long, default_value = "flex")]
    pub backend: Backend,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Args)]
pub struct EvalArgs {
    /// The run directory of `anneal atari train`.
    #[arg(long)]
    pub run: PathBuf,
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// ε of the ε-greedy evaluation (section 4.2 / C.3.1: 0.001).
    #[arg(long, default_value_t = 0.001)]
    pub epsilon: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 4)]
    pub envs_per_worker: usize,
    /// Extra `gymnasium.make` kwargs (JSON object) of the evaluation env.
    #[arg(long)]
    pub env_kwargs: Option<String>,
    /// Only the selected and the final checkpoint (not the whole learning curve).
    #[arg(long)]
    pub selected_only: bool,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Args)]
pub struct TableArgs {
    /// The output directory of `scripts/reproduce-atari`: `GAME/{dqn,data.frames,runs/METHOD-sSEED}`.
    #[arg(long)]
    pub root: PathBuf,
    /// Where table.md and curves.png go (default: --root).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Keep each baseline family's best grid value per game (bcq-t*, cql-a*), as C.3 searched.
    #[arg(long)]
    pub best: bool,
}

#[derive(Args)]
pub struct InfoArgs {
    pub file: PathBuf,
}

pub fn run(cmd: AtariCmd) -> Result<()> {
    match cmd {
        AtariCmd::Dqn(a) => run_dqn(a),
        AtariCmd::Collect(a) => run_collect(a),
        AtariCmd::Train(a) => run_train(a),
        AtariCmd::Eval(a) => run_eval(a),
        AtariCmd::Info(a) => run_info(a),
        AtariCmd::Table(a) => run_table(a),
    }
}

fn run_dqn(a: DqnArgs) -> Result<()> {
    let mut cfg = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str::<DqnConfig>(&text)
                .with_context(|| format!("{}: not a DQN config", p.display()))?
        }
        None => DqnConfig::default(),
    };
    if let Some(s) = a.steps {
        cfg.total_steps = s;
    }
    let kwargs = parse_kwargs(&a.env_kwargs)?;
    let b = bar(cfg.total_steps, "env steps", a.quiet);
    let mut on = |p: &DqnProgress| {
        b.set_position(p.steps);
        b.set_message(format!(
            "{:.0} steps/s  ε {:.3}  episodes {}  return(100) {}  loss {}",
            p.steps_per_sec,
            p.epsilon,
            p.episodes,
            p.mean_return_last_100
                .map(|r| format!("{r:.1}"))
                .unwrap_or_else(|| "-".into()),
            p.loss
                .map(|l| format!("{l:.4}"))
                .unwrap_or_else(|| "-".into()),
        ));
    };
    anyhow::ensure!(
        !a.backend.fused(),
        "the fused engine runs the MuJoCo critics only: use --backend flex (or ndarray, wgpu, cuda)"
    );
    let device = a.backend.device().context("choosing the backend")?;
    let (s, _) = dqn::train_dqn_agent(
        &cfg,
        &a.env,
        kwargs.as_ref(),
        a.seed,
        &a.out,
        &device,
        &mut on,
    )
    .with_context(|| format!("training the DQN on {} into {}", a.env, a.out.display()))?;
    b.finish_and_clear();
    println!(
        "{}: {} env steps, {} updates, {} episodes in {:.0} s ({:.0} steps/s); mean return of the last 100 episodes {}",
        a.out.display(),
        s.steps,
        s.updates,
        s.episodes,
        s.wall_s,
        s.steps_per_sec,
        s.mean_return_last_100.map(|r| format!("{r:.2}")).unwrap_or_else(|| "-".into())
    );
    Ok(())
}

fn run_collect(a: CollectArgs) -> Result<()> {
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let agent = dqn::DqnAgent::load(&a.dqn, &burn::prelude::Device::flex())
        .with_context(|| format!("loading the DQN of {}", a.dqn.display()))?;
    let file = dqn::DqnFile::read(&a.dqn)?;
    let kwargs = match parse_kwargs(&a.env_kwargs)? {
        Some(k) => Some(k),
        None => file.extra_kwargs.clone(),
    };
    // The output is proven writable, and held against a second writer, before any sidecar
    // starts: a collection is never lost to a directory it cannot write.
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("--out: creating {}", dir.display()))?;
    }
    let _lock = anneal_datasets::lock::lock_output_file(&a.out)
        .with_context(|| format!("--out {} cannot be written", a.out.display()))?;
    let b = bar(a.samples as u64, "transitions", a.quiet);
    let t0 = std::time::Instant::now();
    let mut ds = anneal_atari::collect::collect_atari(
        &agent,
        &file.env_id,
        kwargs.as_ref(),
        a.samples,
        a.seed,
        a.workers,
        a.envs_per_worker,
        a.p_noisy,
        a.eps_noisy,
        a.eps_greedy,
        &mut |n| b.set_position(n as u64),
    )
    .with_context(|| format!("collecting {} transitions of {}", a.samples, file.env_id))?;
    b.finish_and_clear();
    ds.meta.command = command;
    ds.save(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    let st = anneal_datasets::frames::frame_return_stats(&ds);
    println!(
        "{}: {} transitions, {} episodes ({} complete), return {:.2} ± {:.2}, in {:.0} s",
        a.out.display(),
        ds.len(),
        ds.episodes.len(),
        ds.episodes.iter().filter(|e| e.complete).count(),
        st.mean,
        st.std,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn run_info(a: InfoArgs) -> Result<()> {
    let ds =
        FrameDataset::load(&a.file).with_context(|| format!("reading {}", a.file.display()))?;
    let st = anneal_datasets::frames::frame_return_stats(&ds);
    let noisy = ds
        .episodes
        .iter()
        .filter(|e| e.epsilon.is_some_and(|x| x > 0.01))
        .count();
    println!("file         {}", a.file.display());
    println!("env          {}", ds.meta.env_id);
    println!("transitions  {}", ds.len());
    println!(
        "frames       {} ({:.1} MB)",
        ds.n_frames(),
        ds.frames.len() as f64 / 1e6
    );
    println!("actions      {}", ds.n_actions);
    println!(
        "episodes     {} ({} complete; {} with ε > 0.01)",
        ds.episodes.len(),
        ds.episodes.iter().filter(|e| e.complete).count(),
        noisy
    );
    println!(
        "return       {:.2} ± {:.2} (complete episodes)",
        st.mean, st.std
    );
    println!("command      {}", ds.meta.command);
    Ok(())
}

fn run_train(a: TrainArgs) -> Result<()> {
    let cfg = DiscreteConfig::load(&a.config).map_err(|e| crate::config_err(&a.config, e))?;
    let ds = FrameDataset::load(&a.dataset).map_err(|e| anyhow::anyhow!("--dataset: {e}"))?;
    let device = a.backend.device().context("choosing the backend")?;
    anyhow::ensure!(
        !a.backend.fused(),
        "the fused engine runs the MuJoCo critics only: use --backend flex (or ndarray, wgpu, cuda)"
    );
    let opts = TrainOptions {
        algo: a.algo.unwrap_or(cfg.algo),
        seed: a.seed,
        out: a.out.clone(),
        resume: a.resume,
        device,
        dataset_path: Some(a.dataset.clone()),
    };
    let b = bar(cfg.total_updates, "updates", a.quiet);
    let mut on = |p: &Progress| {
        b.set_length(p.total);
        b.set_position(p.update);
        b.set_message(format!(
            "{:.2} upd/s  τ {}  KL {:.4}  y/x {}",
            p.updates_per_s,
            p.tau.map(|t| format!("{t:.4}")).unwrap_or_else(|| {
                // No τ: behavior cloning of ours (τ = ∞), or a baseline without one.
                if opts.algo.uses_tau() { "∞" } else { "-" }.into()
            }),
            p.stats.kl,
            p.var_ratio
                .map(|r| format!("{r:.3}"))
                .unwrap_or_else(|| "-".into())
        ));
    };
    let sel = arun::train(&cfg, &ds, &opts, &mut on).with_context(|| {
        format!(
            "training {} on {} into {}",
            opts.algo,
            a.dataset.display(),
            a.out.display()
        )
    })?;
    b.finish_and_clear();
    println!(
        "{}: selected u{} ({})",
        a.out.display(),
        sel.selected_update,
        sel.reason
    );
    Ok(())
}

fn run_eval(a: EvalArgs) -> Result<()> {
    let args = anneal_evaluators::atari::RunEvalArgs {
        env_kwargs: parse_kwargs(&a.env_kwargs)?,
        run: a.run.clone(),
        episodes: a.episodes,
        epsilon: a.epsilon,
        seed: a.seed,
        workers: a.workers,
        envs_per_worker: a.envs_per_worker,
        selected_only: a.selected_only,
    };
    let mut b: Option<ProgressBar> = None;
    let r = aeval::evaluate_run(&args, &mut |done, total, update, r| {
        let b = b.get_or_insert_with(|| bar(total as u64, "checkpoints", a.quiet));
        b.set_position(done as u64);
        b.set_message(format!("u{update}: {:.1} ± {:.1}", r.mean, r.std));
    })?;
    if let Some(b) = b {
        b.finish_and_clear();
    }
    println!(
        "{}: selected u{}: {:.2} ± {:.2} over {} episodes (ε = {})",
        a.run.display(),
        r.selected_update,
        r.report.mean,
        r.report.std,
        a.episodes,
        a.epsilon
    );
    let _ = std::io::stdout().flush();
    Ok(())
}

fn run_table(a: TableArgs) -> Result<()> {
    let out = a.out.clone().unwrap_or_else(|| a.root.clone());
    let (md, table, png) = aeval::table(&a.root, &out, a.best)?;
    print!("{md}");
    println!("wrote {} and {}", table.display(), png.display());
    Ok(())
}
