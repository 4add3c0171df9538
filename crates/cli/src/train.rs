//! `anneal train`: trains the continuation method (or a baseline) on a dataset into a run
//! directory. The backend is chosen here, once.

use anneal_learners::run::{self, Progress, RunOptions};
use anneal_learners::{Algo, Backend, TrainConfig};
use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The config (TOML, see configs/): hyper-parameters with the paper's defaults.
    #[arg(long)]
    pub config: PathBuf,
    /// The dataset (`.anneal`, from `anneal collect` or `anneal dataset import`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// The run directory, e.g. runs/NAME.
    #[arg(long)]
    pub out: PathBuf,
    /// Algorithm: continuation, constant, bc, cql, bcq, bear, crr, abm or brac; the config's
    /// `algo` when not given.
    #[arg(long)]
    pub algo: Option<Algo>,
    /// The run's seed (0 when not given; a fork takes its source run's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Continue a killed run from its newest resumable checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Start a new run from another run's end of behavior cloning, RUN/checkpoints/uJ (π, β,
    /// critics, Adam states, monitor): Constant τ and Ours then share one cloning phase per
    /// seed. Only the τ schedule and the run's length may differ from that run's config.
    #[arg(long, value_name = "CHECKPOINT")]
    pub from: Option<PathBuf>,
    /// Compute backend: fused (default, CPU: the critics on the fused engine, the rest on
    /// burn-flex), fused-pinned (the same with the engine's sgemm pinned to one FMA chain per
    /// element: the critics' bits no longer follow the CPU's vector width; FORMAT.md),
    /// flex or ndarray (CPU, all through burn's autodiff), wgpu or cuda (builds with the
    /// `wgpu` / `cuda` feature of anneal-learners).
    #[arg(long, default_value = "fused")]
    pub backend: Backend,
    /// Evaluate π through the sidecars every N updates in a background thread while training
    /// goes on; rows go to `eval-during.csv` in the run.
    #[arg(long)]
    pub eval_every: Option<u64>,
    /// Episodes per background evaluation (mean action, seed 0: the same episodes each time).
    #[arg(long, default_value_t = 10)]
    pub eval_episodes: usize,
    /// Sidecar envs of the background evaluator (one worker).
    #[arg(long, default_value_t = 2)]
    pub eval_envs: usize,
    /// No progress bar (logs and files only).
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(args: TrainArgs) -> Result<()> {
    let cfg = TrainConfig::load(&args.config).map_err(|e| crate::config_err(&args.config, e))?;
    let ds = anneal_datasets::Dataset::load(&args.dataset)
        .map_err(|e| anyhow::anyhow!("--dataset: {e}"))?;
    let device = args.backend.device().context("choosing the backend")?;
    let seed = match (&args.from, args.seed) {
        (_, Some(s)) => s,
        (Some(from), None) => {
            if !from.join("manifest.json").is_file() {
                let hint = if from.join("run.json").is_file() {
                    format!(
                        "; it is a run directory: pass its end of cloning, {}/checkpoints/uJ \
                         (J its bc_updates, or the bc_end of its selection.json)",
                        from.display()
                    )
                } else {
                    String::new()
                };
                anyhow::bail!(
                    "--from {}: not a checkpoint (RUN/checkpoints/uNNNNNNNNNN with a \
                     manifest.json){hint}",
                    from.display()
                );
            }
            let run = from
                .parent()
                .and_then(Path::parent)
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            run::RunInfo::load(run)
                .map_err(|e| anyhow::anyhow!("--from {}: {e}", from.display()))?
                .seed
        }
        (None, None) => 0,
    };
    let opts = RunOptions {
        algo: args.algo.unwrap_or(cfg.algo),
        seed,
        out: args.out.clone(),
        resume: args.resume,
        device,
        backend: args.backend,
        snapshot_every: args.eval_every,
        dataset_path: Some(args.dataset.clone()),
        from: args.from.clone(),
    };
    let bar = crate::progress::bar(
        cfg.total_updates,
        "updates",
        "{bar:30} {pos}/{len} updates  {msg}  eta {eta}",
        args.quiet,
    );
    if !anneal_learners::registry::has_policy_network(opts.algo) && args.eval_every.is_some() {
        anyhow::bail!(
            "--eval-every evaluates π, and BCQ has no policy network: evaluate its checkpoints \
             afterwards with `anneal eval --run`"
        );
    }
    // Where a resumed run goes on from: its newest resumable checkpoint (said, for a person
    // and a sweep's stage log), else its start.
    let resume_from = if args.resume {
        let newest = anneal_learners::checkpoint::list(&args.out.join("checkpoints"))
            .ok()
            .and_then(|l| l.into_iter().rev().find(|(_, m)| m.resumable));
        match &newest {
            Some((_, m)) => println!(
                "resuming {} from its newest checkpoint, update={}",
                args.out.display(),
                m.update
            ),
            None => println!(
                "resuming {}: no checkpoint of its own yet, starting from its start",
                args.out.display()
            ),
        }
        Some(newest.map_or(0, |(_, m)| m.update))
    } else {
        None
    };
    let background = match args.eval_every {
        Some(0) => anyhow::bail!("--eval-every must be positive"),
        Some(_) => Some(
            anneal_evaluators::runs::Background::start(
                &ds.meta.env_id,
                (ds.obs_dim, ds.act_dim),
                args.eval_episodes,
                args.eval_envs,
                &args.out.join("eval-during.csv"),
                resume_from,
            )
            .context("starting the background evaluator")?,
        ),
        None => None,
    };
    let mut submit_err: Option<anyhow::Error> = None;
    let mut on_progress = |p: &Progress| {
        if let (Some(b), Some(pol)) = (&background, &p.policy) {
            if let Err(e) = b.submit(p.update, pol.clone()) {
                submit_err.get_or_insert(e);
            }
        }
        bar.set_length(p.total);
        bar.set_position(p.update);
        let tau = p.tau.map(|t| format!("{t:.4}")).unwrap_or_else(|| {
            // No τ: behavior cloning of ours (τ = ∞), or a baseline without one.
            if opts.algo.uses_tau() { "∞" } else { "-" }.into()
        });
        let ratio = p
            .var_ratio
            .map(|r| format!("{r:.3}"))
            .unwrap_or_else(|| "-".into());
        bar.set_message(format!(
            "{:.0} upd/s  τ {tau}  KL {:.4}  y/x {ratio}",
            p.updates_per_s, p.kl
        ));
    };
    let sel = run::train(&cfg, &ds, &opts, &mut on_progress).map_err(|e| {
        // The run directory is said once: most errors already name it.
        let what = format!("training {} on {}", opts.algo, args.dataset.display());
        if e.to_string().contains(&args.out.display().to_string()) {
            anyhow::Error::new(e).context(what)
        } else {
            anyhow::Error::new(e).context(format!("{what} into {}", args.out.display()))
        }
    })?;
    bar.finish_and_clear();
    if let Some(e) = submit_err {
        return Err(e.context("queueing a background evaluation"));
    }
    if let Some(b) = background {
        let n = b.finish().context("background evaluation")?;
        println!(
            "background evaluation: {n} points in {}",
            args.out.join("eval-during.csv").display()
        );
    }
    let png = args.out.join("curves.png");
    plot_curves(
        &args.out.join("metrics.csv"),
        &png,
        sel.selected_update,
        cfg.var_threshold,
    )
    .context("drawing the figure")?;
    println!(
        "{}: {} updates; selected checkpoint u{:010} ({})\n  {}",
        args.out.display(),
        sel.final_update,
        sel.selected_update,
        sel.reason,
        png.display()
    );
    Ok(())
}

/// Training curves from metrics.csv: losses and Q on the left, KL and y/x on the right panel.
pub fn plot_curves(metrics: &Path, png: &Path, selected: u64, var_threshold: f64) -> Result<()> {
    use anneal_plot::{Axis, Figure, Legend, LineChart, Series};
    let text = std::fs::read_to_string(metrics)?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    let series = |name: &str| -> Vec<(f64, f64)> {
        let Some(c) = col(name) else { return vec![] };
        rows.iter()
            .filter_map(|r| Some((r[0].parse().ok()?, r.get(c)?.parse::<f64>().ok()?)))
            .filter(|(_, y): &(f64, f64)| y.is_finite())
            .collect()
    };
    let mut left = LineChart::new("Critics and actor")
        .x_label("update")
        .y_label("value")
        .y2_label("critic loss")
        .legend(Legend::Outside);
    left.push(Series::line("Q mean", series("q_mean")));
    left.push(Series::line("critic loss", series("critic_loss")).axis(Axis::Right));
    let mut right = LineChart::new("Regularisation and uncertainty")
        .x_label("update")
        .y_label("KL(π‖β)")
        .y2_label("y / x")
        .legend(Legend::Outside);
    right.push(Series::line("KL", series("kl")));
    let ratio = series("var_ratio");
    let threshold = var_threshold;
    if !ratio.is_empty() {
        right.push(Series::line("y/x", ratio.clone()).axis(Axis::Right));
        let x = selected as f64;
        let (x0, x1) = (ratio[0].0, ratio[ratio.len() - 1].0);
        right.push(Series::dashed("selected", vec![(x, 0.0), (x, threshold)]).axis(Axis::Right));
        right.push(
            Series::dashed(
                format!("threshold {threshold}"),
                vec![(x0, threshold), (x1, threshold)],
            )
            .axis(Axis::Right),
        );
    }
    Figure::new(1, 2)
        .title("anneal train")
        .panel(left)
        .panel(right)
        .save_png(png, (1700, 560))?;
    Ok(())
}
