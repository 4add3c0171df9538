//! `anneal eval --policy FILE`: evaluate a shipped expert or a behavior mixture through a pool;
//! `anneal eval --run runs/NAME`: evaluate a run's checkpoints (`anneal_evaluators::runs`).

use anneal_datasets::policy::ExpertFile;
use anneal_evaluators::{evaluate, EvalConfig, LinearGaussian};
use anyhow::{bail, Context, Result};
use clap::Args;
use sim_bridge::{Engine, PoolConfig, VecEnv};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["policy", "run"])))]
pub struct EvalArgs {
    /// An expert file (assets/experts/ENV.json); evaluates θ_opt, or the behavior mixture
    /// (1−α)θ_opt + αθ_0 with --alpha.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// A run directory of `anneal train`: evaluates its checkpoints and writes eval.csv,
    /// eval.json and eval.png into it.
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// With --run: `all`, `selected` (the stopping rule's answer) or a list of updates.
    #[arg(long, default_value = "all", requires = "run")]
    pub checkpoints: String,
    /// Mixture weight of θ_0 (section 4.1); 0 evaluates θ_opt itself.
    #[arg(long, default_value_t = 0.0)]
    pub alpha: f64,
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    #[arg(long, default_value_t = 4)]
    pub envs_per_worker: usize,
    /// Act with the mean action (the default).
    #[arg(long, conflicts_with = "stochastic")]
    pub deterministic: bool,
    /// Sample actions from N(mean, σ²I) with σ² = --action-variance (the behavior policy).
    #[arg(long)]
    pub stochastic: bool,
    #[arg(long, default_value_t = 0.5)]
    pub action_variance: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the report (every episode's return and length) as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// With --policy: the sidecar's simulator, `gymnasium` (the reference) or `envpool`, whose
    /// resets take no seed: its episodes are not the seeded ones and do not replay
    /// (docs/sim-bridge.md, "Engines").
    #[arg(long, default_value = "gymnasium")]
    pub engine: Engine,
}

/// Refuses arguments no evaluation can use, before any sidecar starts.
fn check_args(a: &EvalArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if a.workers == 0 || a.envs_per_worker == 0 {
        bail!("--workers and --envs-per-worker must be at least 1");
    }
    if !(a.action_variance.is_finite() && a.action_variance > 0.0) {
        bail!(
            "--action-variance must be positive and finite (the behavior policy's is 0.5), got {}",
            a.action_variance
        );
    }
    if !(0.0..=1.0).contains(&a.alpha) {
        bail!("--alpha must be in [0, 1], got {}", a.alpha);
    }
    if a.run.is_some() && a.engine != Engine::Gymnasium {
        bail!("--engine is for --policy; a run's checkpoints are evaluated on gymnasium");
    }
    if let Some(run) = &a.run {
        if !run.join("run.json").is_file() {
            bail!(
                "--run {}: not a run directory of `anneal train` (no run.json)",
                run.display()
            );
        }
    }
    Ok(())
}

pub fn run(a: EvalArgs) -> Result<()> {
    check_args(&a)?;
    if let Some(run) = &a.run {
        let args = anneal_evaluators::runs::RunArgs {
            run,
            checkpoints: &a.checkpoints,
            episodes: a.episodes,
            workers: a.workers,
            envs_per_worker: a.envs_per_worker,
            // A learned policy is judged by its mean action unless --stochastic.
            deterministic: !a.stochastic,
            seed: a.seed,
            json: a.json.as_deref(),
        };
        anneal_evaluators::runs::evaluate_run(&args, &mut |l| println!("{l}"))?;
        return Ok(());
    }
    let policy_path = a.policy.clone().expect("clap requires --policy or --run");
    let expert = ExpertFile::load(&policy_path)?;
    if a.engine == Engine::Envpool {
        eprintln!(
            "note: --engine envpool resets episodes unseeded (EnvPool's resets take no seed): \
             the result does not replay and depends on --workers / --envs-per-worker"
        );
    }
    let mut pool = VecEnv::start(
        PoolConfig::new(&expert.env_id)
            .workers(a.workers)
            .envs_per_worker(a.envs_per_worker)
            .engine(a.engine)
            .ignore_reset_seeds(a.engine == Engine::Envpool),
    )
    .with_context(|| format!("starting sidecars for {}", expert.env_id))?;
    let spec = pool.spec();
    expert.theta_opt.check(spec.obs.len(), spec.action.len())?;
    let mut policy = LinearGaussian {
        policy: expert.theta_opt.mix(&expert.theta_0, a.alpha),
        log_std: (0.5 * a.action_variance.ln()) as f32,
    };
    let cfg = EvalConfig {
        episodes: a.episodes,
        seed: a.seed,
        deterministic: !a.stochastic,
    };
    let t0 = Instant::now();
    let r = evaluate(&mut pool, &mut policy, &cfg)?;
    let secs = t0.elapsed().as_secs_f64();
    let steps: usize = r.lengths.iter().sum();
    pool.close()?;
    let what = if a.alpha == 0.0 {
        "θ_opt".to_string()
    } else {
        format!("β mixture α={}", a.alpha)
    };
    let mode = if cfg.deterministic {
        "mean action"
    } else {
        "sampled actions"
    };
    // EnvPool's resets take no seed: its episodes have none to name.
    let seeds = if a.engine == Engine::Envpool {
        "unseeded (envpool)".to_string()
    } else {
        format!("seed {}", r.seed)
    };
    println!(
        "{} {what} ({mode}), {} episodes, {seeds}:\n  return {:.1} ± {:.1} (min {:.1}, max {:.1}), mean length {:.1}",
        r.env_id, r.episodes, r.mean, r.std, r.min, r.max, r.mean_length
    );
    if let Some((m, s)) = r.normalized {
        println!("  D4RL-normalised score {m:.1} ± {s:.1}");
    }
    println!(
        "  {secs:.1} s: {:.1} episodes/s, {:.0} env steps/s",
        r.episodes as f64 / secs,
        steps as f64 / secs
    );
    if let Some(p) = a.json {
        anneal_datasets::atomic_write(&p, (serde_json::to_string_pretty(&r)? + "\n").as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        println!("wrote {}", p.display());
    }
    Ok(())
}
