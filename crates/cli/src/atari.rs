//! `anneal atari`: the Atari domain (section 4.2, C.3): the online DQN behavior agent, C.3's
//! dataset collection, offline training of the discrete learners, evaluation of every
//! checkpoint of a run, and the Table 2 / Figure 4 style table and curves.

use anneal_atari::dqn::{self, DqnConfig, DqnProgress};
use anneal_atari::eval::{self as aeval, EvalConfig};
use anneal_atari::run::{self as arun, Progress, TrainOptions};
use anneal_datasets::frames::FrameDataset;
use anneal_datasets::rollout::mean_sample_std as mean_std;
use anneal_datasets::rollout::summarize;
use anneal_learners::discrete::config::{DiscreteAlgo, DiscreteConfig};
use anneal_learners::discrete::learner::DiscreteLearner;
use anneal_learners::Backend;
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use indicatif::ProgressBar;
use sim_bridge::VecEnv;
use std::io::Write;
use std::path::{Path, PathBuf};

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

/// One row of a run's `eval.csv`.
#[derive(serde::Serialize)]
struct EvalRow {
    update: u64,
    mean: f64,
    std: f64,
    min: f64,
    max: f64,
    mean_length: f64,
}

fn run_eval(a: EvalArgs) -> Result<()> {
    let info = arun::RunInfo::load(&a.run)?;
    let cfg = DiscreteConfig::load(&a.run.join("config.toml"))
        .with_context(|| format!("{}: config.toml", a.run.display()))?;
    let sel = anneal_learners::run::Selection::load(&a.run)?;
    let mut cks = arun::checkpoints(&a.run)?;
    anyhow::ensure!(!cks.is_empty(), "{}: no checkpoints", a.run.display());
    if a.selected_only {
        cks.retain(|(_, s)| s.update == sel.selected_update || s.update == sel.final_update);
    }
    let kwargs = parse_kwargs(&a.env_kwargs)?;
    let mut pool = VecEnv::start(anneal_atari::env::pool_config(
        &info.env_id,
        a.workers,
        a.envs_per_worker,
        a.seed,
        kwargs.as_ref(),
    ))
    .with_context(|| {
        format!(
            "starting {} × {} envs of {}",
            a.workers, a.envs_per_worker, info.env_id
        )
    })?;
    let ecfg = EvalConfig {
        episodes: a.episodes,
        seed: a.seed,
        epsilon: a.epsilon,
    };
    let device = burn::prelude::Device::flex();
    let b = bar(cks.len() as u64, "checkpoints", a.quiet);
    let mut rows = Vec::new();
    let mut selected = None;
    let mut last = None;
    for (dir, st) in &cks {
        let learner = DiscreteLearner::open(&cfg, dir, &device)
            .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let r = aeval::evaluate(&mut pool, &mut |obs| learner.act_greedy(obs), &ecfg)
            .with_context(|| format!("evaluating {}", dir.display()))?;
        b.inc(1);
        b.set_message(format!("u{}: {:.1} ± {:.1}", st.update, r.mean, r.std));
        let mean_length = r.lengths.iter().sum::<usize>() as f64 / r.lengths.len() as f64;
        rows.push(EvalRow {
            update: st.update,
            mean: r.mean,
            std: r.std,
            min: r.min,
            max: r.max,
            mean_length,
        });
        if st.update == sel.selected_update {
            selected = Some(r.clone());
        }
        last = Some(r);
    }
    b.finish_and_clear();
    let mut csv = String::from("update,mean,std,min,max,mean_length\n");
    for r in &rows {
        csv.push_str(&format!(
            "{},{},{},{},{},{}\n",
            r.update, r.mean, r.std, r.min, r.max, r.mean_length
        ));
    }
    anneal_datasets::atomic_write(&a.run.join("eval.csv"), csv.as_bytes())?;
    let out = serde_json::json!({
        "algo": info.algo,
        "env_id": info.env_id,
        "seed": info.seed,
        "selected_update": sel.selected_update,
        "selected": selected,
        "final_update": sel.final_update,
        "final": last,
        "episodes": a.episodes,
        "epsilon": a.epsilon,
    });
    anneal_datasets::atomic_write(
        &a.run.join("eval.json"),
        serde_json::to_string_pretty(&out)?.as_bytes(),
    )?;
    plot_curve(&a.run, &rows, sel.selected_update, &info)?;
    let s = selected.as_ref().or(last.as_ref()).expect("one checkpoint");
    println!(
        "{}: selected u{}: {:.2} ± {:.2} over {} episodes (ε = {})",
        a.run.display(),
        sel.selected_update,
        s.mean,
        s.std,
        a.episodes,
        a.epsilon
    );
    let _ = std::io::stdout().flush();
    Ok(())
}

/// Return against update for one run (`eval.png`), the selected checkpoint marked, τ on the
/// second axis.
fn plot_curve(run: &Path, rows: &[EvalRow], selected: u64, info: &arun::RunInfo) -> Result<()> {
    use anneal_plot::{Axis, Figure, LineChart, Series};
    let pts: Vec<(f64, f64)> = rows.iter().map(|r| (r.update as f64, r.mean)).collect();
    let lo: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.update as f64, r.mean - r.std))
        .collect();
    let hi: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.update as f64, r.mean + r.std))
        .collect();
    let mut ch = LineChart::new(format!(
        "{} {} (seed {})",
        info.env_id, info.algo, info.seed
    ))
    .x_label("update")
    .y_label("return")
    .y2_label("τ");
    ch.push(Series::line("mean return", pts.clone()));
    ch.push(Series::points("checkpoints", pts));
    ch.push(Series::dashed("mean − std", lo));
    ch.push(Series::dashed("mean + std", hi));
    let taus: Vec<(f64, f64)> = arun::checkpoints(run)?
        .iter()
        .filter_map(|(_, s)| Some((s.update as f64, s.tau_trained?)))
        .collect();
    if !taus.is_empty() {
        ch.push(Series::line("τ trained with", taus).axis(Axis::Right));
    }
    if let Some(r) = rows.iter().find(|r| r.update == selected) {
        ch.push(
            Series::points(
                format!("selected (u{selected})"),
                vec![(r.update as f64, r.mean)],
            )
            .width(8),
        );
    }
    let png = run.join("eval.png");
    Figure::new(1, 1)
        .panel(ch)
        .save_png(&png, (1000, 600))
        .with_context(|| format!("drawing {}", png.display()))?;
    Ok(())
}

/// One method on one game: the seeds' selected-checkpoint scores and their curves.
struct Cell {
    scores: Vec<f64>,
    curves: Vec<Vec<(f64, f64)>>,
}

fn read_eval_csv(p: &Path) -> Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(p).with_context(|| p.display().to_string())?;
    let mut out = Vec::new();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        anyhow::ensure!(f.len() >= 2, "{}: bad row {line:?}", p.display());
        out.push((f[0].parse()?, f[1].parse()?));
    }
    Ok(out)
}

fn family(method: &str) -> &str {
    match method.split_once('-') {
        Some((f, _)) if f == "bcq" || f == "cql" => f,
        _ => method,
    }
}

fn run_table(a: TableArgs) -> Result<()> {
    use std::collections::BTreeMap;
    let out = a.out.clone().unwrap_or_else(|| a.root.clone());
    std::fs::create_dir_all(&out)?;
    let mut games: Vec<String> = Vec::new();
    // game → method → cell
    let mut cells: BTreeMap<String, BTreeMap<String, Cell>> = BTreeMap::new();
    let mut behavior: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    let mut online: BTreeMap<String, f64> = BTreeMap::new();
    let mut rd: Vec<_> = std::fs::read_dir(&a.root)
        .with_context(|| format!("reading {}", a.root.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("runs").is_dir())
        .collect();
    rd.sort();
    for gdir in rd {
        let game = gdir.file_name().unwrap().to_string_lossy().into_owned();
        games.push(game.clone());
        let data = gdir.join("data.frames");
        if data.exists() {
            // The episode table is in the header: no frames are read.
            let (_, eps) = anneal_datasets::frames::read_episodes(&data)?;
            let rets: Vec<f64> = eps.iter().filter(|e| e.complete).map(|e| e.ret).collect();
            let (m, sd, _, _) = summarize(&rets);
            behavior.insert(game.clone(), (m, sd));
        }
        if let Ok(f) = dqn::DqnFile::read(&gdir.join("dqn")) {
            if let Some(r) = f.summary.mean_return_last_100 {
                online.insert(game.clone(), r);
            }
        }
        let mut runs: Vec<_> = std::fs::read_dir(gdir.join("runs"))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("eval.json").exists())
            .collect();
        runs.sort();
        for r in runs {
            let name = r.file_name().unwrap().to_string_lossy().into_owned();
            let method = match name.rsplit_once("-s") {
                Some((m, s)) if s.parse::<u64>().is_ok() => m.to_string(),
                _ => name.clone(),
            };
            let ev: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(r.join("eval.json"))?)?;
            let score = ev["selected"]["mean"]
                .as_f64()
                .or_else(|| ev["final"]["mean"].as_f64())
                .with_context(|| format!("{}: eval.json has no score", r.display()))?;
            let cell = cells
                .entry(game.clone())
                .or_default()
                .entry(method)
                .or_insert(Cell {
                    scores: vec![],
                    curves: vec![],
                });
            cell.scores.push(score);
            cell.curves.push(read_eval_csv(&r.join("eval.csv"))?);
        }
    }
    anyhow::ensure!(
        !games.is_empty(),
        "{}: no GAME/runs directories",
        a.root.display()
    );
    // Methods in Table 2's order, then any others.
    let order = ["bcq", "rem", "cql", "ours", "constant", "bc"];
    let mut methods: Vec<String> = cells.values().flat_map(|m| m.keys().cloned()).collect();
    methods.sort_by_key(|m| {
        (
            order
                .iter()
                .position(|o| family(m) == *o || m == o)
                .unwrap_or(99),
            m.clone(),
        )
    });
    methods.dedup();
    // --best: per game, the family member with the best mean.
    let mut best_of: BTreeMap<(String, String), String> = BTreeMap::new();
    if a.best {
        for (g, ms) in &cells {
            for (m, c) in ms {
                let f = family(m).to_string();
                let sc = mean_std(&c.scores).0;
                let e = best_of.entry((g.clone(), f)).or_insert_with(|| m.clone());
                if mean_std(&ms[e.as_str()].scores).0 < sc {
                    *e = m.clone();
                }
            }
        }
    }
    let rows: Vec<String> = if a.best {
        let mut r: Vec<String> = methods.iter().map(|m| family(m).to_string()).collect();
        r.dedup();
        r
    } else {
        methods.clone()
    };
    let mut md = String::new();
    md.push_str(&format!(
        "| Method | {} |\n|---|{}\n",
        games.join(" | "),
        "---|".repeat(games.len())
    ));
    md.push_str("| Online DQN (last 100 episodes) |");
    for g in &games {
        md.push_str(
            &online
                .get(g)
                .map(|r| format!(" {r:.1} |"))
                .unwrap_or_else(|| " – |".into()),
        );
    }
    md.push_str("\n| Behavior (dataset episodes) |");
    for g in &games {
        md.push_str(
            &behavior
                .get(g)
                .map(|(m, s)| format!(" {m:.1} ± {s:.1} |"))
                .unwrap_or_else(|| " – |".into()),
        );
    }
    md.push('\n');
    for r in &rows {
        md.push_str(&format!("| {r} |"));
        for g in &games {
            let m = if a.best {
                best_of.get(&(g.clone(), r.clone())).cloned()
            } else {
                Some(r.clone())
            };
            let c = m
                .as_ref()
                .and_then(|m| cells.get(g).and_then(|ms| ms.get(m)));
            match (m, c) {
                (Some(m), Some(c)) => {
                    let (mu, sd) = mean_std(&c.scores);
                    let tag = if a.best && m != *r {
                        format!(" ({m})")
                    } else {
                        String::new()
                    };
                    md.push_str(&format!(" {mu:.1} ± {sd:.1}{tag} |"));
                }
                _ => md.push_str(" – |"),
            }
        }
        md.push('\n');
    }
    md.push_str("\nScores: the mean return (ε = 0.001 evaluation episodes) of each run's selected checkpoint (ours: the stopping rule's; baselines: the final one), mean ± sample std (n − 1) over seeds.\n");
    anneal_datasets::atomic_write(&out.join("table.md"), md.as_bytes())?;
    print!("{md}");

    // Figure 4: one panel per game, each method's mean curve over seeds.
    use anneal_plot::{Figure, LineChart, Series};
    let mut fig = Figure::new(1, games.len());
    for g in &games {
        let mut ch = LineChart::new(g.clone())
            .x_label("update")
            .y_label("return");
        let empty = BTreeMap::new();
        let ms = cells.get(g).unwrap_or(&empty);
        for (m, c) in ms {
            if a.best && best_of.get(&(g.clone(), family(m).to_string())) != Some(m) {
                continue;
            }
            let n = c.curves.iter().map(|v| v.len()).min().unwrap_or(0);
            let pts: Vec<(f64, f64)> = (0..n)
                .map(|i| {
                    let ys: Vec<f64> = c.curves.iter().map(|v| v[i].1).collect();
                    (c.curves[0][i].0, mean_std(&ys).0)
                })
                .collect();
            let s = Series::line(m.clone(), pts);
            ch.push(if m == "ours" { s.width(3) } else { s });
        }
        // The reference lines are drawn even for a game with no evaluated run yet.
        let xmax = ms
            .values()
            .flat_map(|c| c.curves.iter().flatten().map(|p| p.0))
            .fold(1.0, f64::max);
        if let Some((b, _)) = behavior.get(g) {
            ch.push(Series::dashed("behavior", vec![(0.0, *b), (xmax, *b)]));
        }
        if let Some(o) = online.get(g) {
            ch.push(Series::dashed("online DQN", vec![(0.0, *o), (xmax, *o)]));
        }
        fig = fig.panel(ch);
    }
    let png = out.join("curves.png");
    fig.save_png(&png, (700 * games.len() as u32, 500))
        .with_context(|| format!("drawing {}", png.display()))?;
    println!(
        "wrote {} and {}",
        out.join("table.md").display(),
        png.display()
    );
    Ok(())
}
