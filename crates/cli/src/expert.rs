//! `anneal expert train`: a linear expert θ_opt through the bridge, by Augmented Random Search
//! (the default) or by PPO (`--algo ppo`, section 4.1's way), into the same expert file format.

use anneal_datasets::ars::{self, ArsConfig};
use anneal_datasets::policy::{Evaluation, ExpertFile, LinearPolicy};
use anneal_datasets::rollout::{summarize, EpisodeStats};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use sim_bridge::{PoolConfig, VecEnv};
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum ExpertCmd {
    /// Train a policy with linear mean online (ARS, or PPO with --algo ppo) and write the
    /// expert file.
    Train(TrainArgs),
}

/// The online learner of `expert train`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Algo {
    /// Augmented Random Search (Mania et al. 2018, V2-t).
    Ars,
    /// PPO with the clipped surrogate, GAE and an MLP value function (section 4.1).
    Ppo,
}

#[derive(Args)]
pub struct TrainArgs {
    #[arg(long)]
    pub env: String,
    /// The learner: ars (default) or ppo.
    #[arg(long, value_enum, default_value_t = Algo::Ars)]
    pub algo: Algo,
    /// Expert file to write (JSON), e.g. assets/experts/Hopper-v5.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Learning curve CSV (default: next to --out, `.csv`).
    #[arg(long)]
    pub curve: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    #[arg(long, default_value_t = 8)]
    pub envs_per_worker: usize,
    /// Random directions per iteration (ARS N); default per env.
    #[arg(long)]
    pub directions: Option<usize>,
    /// Best directions used per update (ARS b); default per env.
    #[arg(long)]
    pub top: Option<usize>,
    /// Step size (ARS α); default per env.
    #[arg(long)]
    pub step_size: Option<f64>,
    /// Exploration noise (ARS ν); default per env.
    #[arg(long)]
    pub noise: Option<f64>,
    #[arg(long, default_value_t = 100_000)]
    pub iterations: usize,
    /// Stop after this many training env steps.
    #[arg(long, default_value_t = 50_000_000)]
    pub max_env_steps: u64,
    /// Stop after this many minutes of training.
    #[arg(long, default_value_t = 30.0)]
    pub max_minutes: f64,
    /// JSON kwargs of the TRAINING env only (default for Hopper-v5 and Walker2d-v5:
    /// `{"healthy_reward": 0}`, the survival bonus removed as in the ARS paper).
    #[arg(long)]
    pub train_env_kwargs: Option<String>,
    /// Episodes of the final evaluation (unchanged env; mean action and with the behavior noise).
    #[arg(long, default_value_t = 50)]
    pub eval_episodes: usize,
    /// Episodes of the periodic evaluation that picks θ_opt (with the behavior noise).
    #[arg(long, default_value_t = 10)]
    pub periodic_episodes: usize,
    /// σ² of the Gaussian noise added to every action of training rollouts and of the periodic
    /// evaluation: β's 0.5 (section 4.1), so θ_opt is the policy that scores best under β's
    /// own noise; 0 trains and selects the mean action alone (the earlier experts).
    #[arg(long, default_value_t = 0.5)]
    pub behavior_variance: f64,
    /// Gain of θ_0, the seeded random policy a fresh search starts from (PPO's mean-layer
    /// init: orthogonal rows × gain, zero bias); 0 starts from all zeros.
    #[arg(long, default_value_t = ars::RandomInit::PPO_GAIN)]
    pub theta0_gain: f64,
    /// Seed of θ_0's draw (default: --seed).
    #[arg(long)]
    pub theta0_seed: Option<u64>,
    /// With --init: record a fresh random θ_0 (--theta0-gain, --theta0-seed) in the new file
    /// instead of keeping the chain's (e.g. the all-zeros θ_0 of the earlier experts).
    #[arg(long, requires = "init")]
    pub fresh_theta0: bool,
    /// Continue from an earlier expert file of the same env: the search starts at its θ_opt
    /// (ARS over a residual on top of it), and the new file keeps its θ_0 and records it.
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[command(flatten)]
    pub ppo: PpoArgs,
}

/// `--algo ppo`'s own options (defaults: anneal_datasets::ppo::PpoConfig, CleanRL's).
#[derive(Args)]
pub struct PpoArgs {
    /// PPO: steps per env per iteration.
    #[arg(long, default_value_t = 1024)]
    pub rollout_steps: usize,
    /// PPO: passes over each batch.
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// PPO: minibatches per pass.
    #[arg(long, default_value_t = 32)]
    pub minibatches: usize,
    /// PPO: Adam's learning rate (annealed linearly to 0 over --max-env-steps).
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    /// PPO: the policy's log-std at the start (0: the paper's identity variance).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub log_std_init: f64,
    /// PPO: learn the log-std (by default it stays fixed, as the paper's).
    #[arg(long)]
    pub learn_log_std: bool,
    /// PPO: the entropy bonus's coefficient (acts only with --learn-log-std).
    #[arg(long, default_value_t = 0.0)]
    pub entropy_coef: f64,
    /// PPO: evaluate and checkpoint θ every this many iterations.
    #[arg(long, default_value_t = 5)]
    pub eval_every: usize,
    /// PPO: go on from the run's saved state (`OUT.ppo-state.json`, written after every
    /// iteration) with the same options; the run ends as an uninterrupted one would.
    #[arg(long)]
    pub resume: bool,
}

/// An expert file's evaluation record of episodes run from `seed`'s episode seeds.
fn evaluation(ev: &[EpisodeStats], seed: u64, actions: String) -> Evaluation {
    let rets: Vec<f64> = ev.iter().map(|r| r.ret).collect();
    let (mean, std, min, max) = summarize(&rets);
    Evaluation {
        episodes: ev.len(),
        mean,
        std,
        min,
        max,
        mean_length: ev.iter().map(|r| r.len as f64).sum::<f64>() / ev.len().max(1) as f64,
        actions,
        seed,
    }
}

/// The TensorBoard view of an expert's learning curve (FORMAT.md): `CURVE.tb/`, one event per
/// CSV row at its env step, tagged `tag/<column>`; the rows the CSV already holds are replayed.
fn curve_mirror(curve: &Path, header: &str, tag: &str) -> Result<anneal_tblog::CsvMirror> {
    let tb_dir = curve.with_extension("tb");
    std::fs::create_dir_all(&tb_dir).with_context(|| format!("creating {}", tb_dir.display()))?;
    anneal_tblog::CsvMirror::open(&tb_dir, "curve", curve, header, "env_steps", tag)
        .with_context(|| format!("creating the TensorBoard events in {}", tb_dir.display()))
}

pub fn run(cmd: ExpertCmd) -> Result<()> {
    match cmd {
        ExpertCmd::Train(a) if a.algo == Algo::Ppo => train_ppo(a),
        ExpertCmd::Train(a) => train(a),
    }
}

fn train(a: TrainArgs) -> Result<()> {
    anyhow::ensure!(
        !a.ppo.resume,
        "--resume is for --algo ppo (an ARS run is not resumable; --init continues from an expert file)"
    );
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let mut cfg = ArsConfig::for_env(&a.env);
    cfg.seed = a.seed;
    cfg.iterations = a.iterations;
    cfg.max_env_steps = a.max_env_steps;
    cfg.max_seconds = a.max_minutes * 60.0;
    if let Some(v) = a.directions {
        cfg.directions = v;
    }
    if let Some(v) = a.top {
        cfg.top = v;
    }
    if let Some(v) = a.step_size {
        cfg.step_size = v;
    }
    if let Some(v) = a.noise {
        cfg.noise = v;
    }
    cfg.behavior_variance = a.behavior_variance;
    cfg.eval_episodes = a.periodic_episodes;
    cfg.check()?;
    anyhow::ensure!(
        a.theta0_gain >= 0.0 && a.theta0_gain.is_finite(),
        "--theta0-gain must be finite and ≥ 0, got {}",
        a.theta0_gain
    );
    anyhow::ensure!(a.eval_episodes >= 1, "--eval-episodes must be at least 1");
    let theta0_init = ars::RandomInit {
        gain: a.theta0_gain,
        seed: a.theta0_seed.unwrap_or(a.seed),
    };
    let train_kwargs = a.train_env_kwargs.clone().or_else(|| {
        matches!(a.env.as_str(), "Hopper-v5" | "Walker2d-v5")
            .then(|| r#"{"healthy_reward": 0}"#.to_string())
    });
    let init = match &a.init {
        Some(p) => {
            let f =
                ExpertFile::load(p).with_context(|| format!("reading --init {}", p.display()))?;
            anyhow::ensure!(
                f.env_id == a.env,
                "--init {} is an expert for {}, not {}",
                p.display(),
                f.env_id,
                a.env
            );
            Some((p.clone(), f))
        }
        None => None,
    };
    let mut tcfg = PoolConfig::new(&a.env)
        .workers(a.workers)
        .envs_per_worker(a.envs_per_worker)
        .seed(a.seed);
    tcfg.env_kwargs = train_kwargs.clone();
    let mut train_pool = VecEnv::start(tcfg).context("starting the training sidecars")?;
    let mut eval_pool = VecEnv::start(
        PoolConfig::new(&a.env)
            .workers(1)
            .envs_per_worker(cfg.eval_episodes.clamp(1, 5)),
    )
    .context("starting the evaluation sidecar")?;

    let curve = a
        .curve
        .clone()
        .unwrap_or_else(|| a.out.with_extension("csv"));
    if let Some(d) = curve.parent() {
        std::fs::create_dir_all(d).ok();
    }
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&curve).with_context(|| format!("creating {}", curve.display()))?,
    );
    const CURVE_HEADER: &str =
        "iteration,env_steps,seconds,train_return,eval_return,eval_std,best_eval";
    writeln!(csv, "{CURVE_HEADER}")?;
    let mut tb = curve_mirror(&curve, CURVE_HEADER, "ars")?;
    let bar = crate::progress::bar(
        cfg.max_env_steps,
        "env steps",
        "{spinner} ARS {msg} [{elapsed_precise}] {bar:30} {pos}/{len} env steps",
        false,
    );
    // θ_0 is the untrained policy of the whole chain of runs: a continued run keeps its
    // starting file's θ_0, and records that file (its command, training and evaluation).
    let (obs_dim, act_dim) = (train_pool.spec().obs.len(), train_pool.spec().action.len());
    let init_json = match &init {
        Some((p, f)) => serde_json::json!({
            "file": p.display().to_string(),
            "theta_opt_sha256": f.theta_opt.hash(),
            "command": f.command,
            "seed": f.seed,
            "training": f.training,
            "evaluation": f.evaluation,
        }),
        None => serde_json::Value::Null,
    };
    // θ_0: a fresh search starts from a seeded random policy (and records how it was drawn);
    // a continued one keeps its chain's θ_0 unless --fresh-theta0.
    let (theta_0, theta0_record) = match &init {
        Some((_, f)) if !a.fresh_theta0 => (
            f.theta_0.clone(),
            serde_json::json!({"kind": "kept from the --init file", "sha256": f.theta_0.hash()}),
        ),
        _ => (
            ars::random_init(obs_dim, act_dim, theta0_init),
            theta0_init.describe(),
        ),
    };
    let expert_file = |theta_opt: LinearPolicy,
                       last: Option<&ars::IterLog>,
                       best_eval: f64,
                       evaluation: Evaluation,
                       noisy: Option<Evaluation>| ExpertFile {
        env_id: a.env.clone(),
        theta_opt,
        theta_0: theta_0.clone(),
        command: command.clone(),
        seed: a.seed,
        training: serde_json::json!({
            "method": "ARS V2-t (Mania et al. 2018), observation normalisation folded into W s + b",
            "config": cfg,
            "train_env_kwargs": train_kwargs,
            "workers": a.workers,
            "envs_per_worker": a.envs_per_worker,
            "iterations": last.map(|l| l.iteration),
            "env_steps": last.map(|l| l.env_steps),
            "seconds": last.map(|l| l.seconds),
            "best_periodic_eval": best_eval,
            "learning_curve": curve.display().to_string(),
            "init": init_json,
            "theta_0": theta0_record,
            "starts_from": if init.is_some() { "the --init file's θ_opt" } else { "θ_0" },
            "final_noisy_evaluation": noisy,
        }),
        evaluation,
        anneal_version: env!("CARGO_PKG_VERSION").into(),
    };
    let noise_label = |variance: f64| {
        if variance > 0.0 {
            format!("N(mean, {variance} I)")
        } else {
            "mean action".to_string()
        }
    };

    // The best policy so far is kept on disk (atomically) as each periodic evaluation beats
    // the earlier ones, so a killed or crashed run loses nothing but the final evaluation.
    let best_path = a.out.with_extension("best.json");
    let mut csv_err = None;
    let mut best_err = None;
    let base = Some(init.as_ref().map_or(&theta_0, |(_, f)| &f.theta_opt));
    let result = ars::train(
        &cfg,
        base,
        &mut train_pool,
        &mut eval_pool,
        |l, new_best| {
            bar.set_position(l.env_steps);
            // The bar counts env steps; say when the time limit ends the run first.
            let left = (cfg.max_seconds - l.seconds).max(0.0) / 60.0;
            bar.set_message(format!(
                "it {} train {:.0} best eval {:.0} (time limit in {left:.0} min)",
                l.iteration, l.train_return, l.best_eval
            ));
            let opt = |x: Option<f64>| x.map(|v| format!("{v:.3}")).unwrap_or_default();
            let line = format!(
                "{},{},{:.2},{:.3},{},{},{:.3}",
                l.iteration,
                l.env_steps,
                l.seconds,
                l.train_return,
                opt(l.eval_return),
                opt(l.eval_std),
                l.best_eval
            );
            let r = writeln!(csv, "{line}")
                .and_then(|_| csv.flush())
                .and_then(|_| tb.line(&line));
            if let Err(e) = r {
                csv_err.get_or_insert(e);
            }
            if let Some(nb) = new_best {
                let ev = evaluation(
                    nb.episodes,
                    ars::periodic_eval_seed(a.seed),
                    noise_label(cfg.behavior_variance),
                );
                let file = expert_file(nb.policy.clone(), Some(l), l.best_eval, ev, None);
                if let Err(e) = file.save(&best_path) {
                    best_err.get_or_insert(e);
                }
            }
        },
    )?;
    bar.finish();
    if let Some(e) = csv_err {
        return Err(e).context("writing the learning curve");
    }
    if let Some(e) = best_err {
        return Err(e).with_context(|| format!("writing {}", best_path.display()));
    }
    drop(train_pool);

    println!(
        "evaluating θ_opt over {} episodes (unchanged env; mean action, then N(mean, {} I)) ...",
        a.eval_episodes, a.behavior_variance
    );
    let seeds: Vec<u64> = (0..a.eval_episodes as u64).collect();
    let ev = ars::evaluate(&mut eval_pool, &result.theta_opt, &seeds)?;
    let ev = evaluation(&ev, 0, noise_label(0.0));
    let noisy = if a.behavior_variance > 0.0 {
        let nv = ars::evaluate_noisy(
            &mut eval_pool,
            &result.theta_opt,
            &seeds,
            a.behavior_variance,
        )?;
        Some(evaluation(&nv, 0, noise_label(a.behavior_variance)))
    } else {
        None
    };
    let expert = expert_file(
        result.theta_opt,
        result.log.last(),
        result.best_eval,
        ev,
        noisy.clone(),
    );
    expert.save(&a.out)?;
    // The final file supersedes the best-so-far one.
    std::fs::remove_file(&best_path).ok();
    for e in std::iter::once(&expert.evaluation).chain(noisy.as_ref()) {
        println!(
            "{}: θ_opt ({}) returns {:.1} ± {:.1} (min {:.1}, max {:.1}, mean length {:.0}) \
             over {} episodes",
            a.env, e.actions, e.mean, e.std, e.min, e.max, e.mean_length, e.episodes,
        );
    }
    println!("wrote {} and {}", a.out.display(), curve.display());
    Ok(())
}

/// `--algo ppo`: PPO through the bridge, its state saved after every iteration so that
/// `--resume` goes on from the last one; θ_opt is the best periodic checkpoint under β's
/// noise and θ_0 the first (the untrained policy), as the paper takes them from its PPO run.
fn train_ppo(a: TrainArgs) -> Result<()> {
    use anneal_datasets::ppo::{self, PpoConfig, PpoState};
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let ars_only = [
        ("--directions", a.directions.is_some()),
        ("--top", a.top.is_some()),
        ("--step-size", a.step_size.is_some()),
        ("--noise", a.noise.is_some()),
        ("--init", a.init.is_some()),
        ("--theta0-seed", a.theta0_seed.is_some()),
        ("--theta0-gain", a.theta0_gain != ars::RandomInit::PPO_GAIN),
    ];
    if let Some((name, _)) = ars_only.iter().find(|(_, given)| *given) {
        anyhow::bail!(
            "{name} is an ARS option; --algo ppo starts from its own initialisation (the mean layer orthogonal × 0.01) and takes --rollout-steps, --epochs, --minibatches, --lr, --log-std-init, --learn-log-std, --entropy-coef, --eval-every, --resume"
        );
    }
    anyhow::ensure!(a.eval_episodes >= 1, "--eval-episodes must be at least 1");
    let p = &a.ppo;
    let cfg = PpoConfig {
        rollout_steps: p.rollout_steps,
        epochs: p.epochs,
        minibatches: p.minibatches,
        lr: p.lr,
        log_std_init: p.log_std_init,
        learn_log_std: p.learn_log_std,
        entropy_coef: p.entropy_coef,
        eval_every: p.eval_every,
        eval_episodes: a.periodic_episodes,
        behavior_variance: a.behavior_variance,
        max_env_steps: a.max_env_steps,
        max_seconds: a.max_minutes * 60.0,
        seed: a.seed,
        ..PpoConfig::default()
    };
    cfg.check(a.workers * a.envs_per_worker)?;
    let state_path = a.out.with_extension("ppo-state.json");
    let curve = a
        .curve
        .clone()
        .unwrap_or_else(|| a.out.with_extension("csv"));
    const CURVE_HEADER: &str = "iteration,env_steps,seconds,train_return,policy_loss,value_loss,approx_kl,clip_fraction,eval_return,eval_std,best_eval";

    let mut tcfg = PoolConfig::new(&a.env)
        .workers(a.workers)
        .envs_per_worker(a.envs_per_worker)
        .seed(a.seed);
    tcfg.env_kwargs = a.train_env_kwargs.clone();
    let mut pool = VecEnv::start(tcfg).context("starting the training sidecars")?;
    let mut eval_pool = VecEnv::start(
        PoolConfig::new(&a.env)
            .workers(1)
            .envs_per_worker(cfg.eval_episodes.clamp(1, 5)),
    )
    .context("starting the evaluation sidecar")?;
    let (obs_dim, act_dim) = (pool.spec().obs.len(), pool.spec().action.len());

    let mut state = if p.resume {
        let text = std::fs::read_to_string(&state_path).with_context(|| {
            format!(
                "--resume: reading {} (written after every iteration of a PPO run with this --out)",
                state_path.display()
            )
        })?;
        let st: PpoState = serde_json::from_str(&text)
            .with_context(|| format!("--resume: {} is not a PPO state", state_path.display()))?;
        let mut want = cfg.clone();
        want.max_seconds = st.config.max_seconds;
        anyhow::ensure!(
            st.config == want && st.obs_dim == obs_dim && st.act_dim == act_dim,
            "--resume: {} was saved with other options ({}); give the same ones (only --max-minutes may change)",
            state_path.display(),
            serde_json::to_string(&st.config).unwrap_or_default()
        );
        // Rows the curve got after the state was saved belong to an iteration that reruns.
        let kept: Vec<String> = std::fs::read_to_string(&curve)
            .unwrap_or_default()
            .lines()
            .skip(1)
            .filter(|l| {
                l.split(',')
                    .next()
                    .and_then(|i| i.parse::<usize>().ok())
                    .is_some_and(|i| i <= st.iteration)
            })
            .map(String::from)
            .collect();
        let mut text = format!("{CURVE_HEADER}\n");
        for l in &kept {
            text.push_str(l);
            text.push('\n');
        }
        anneal_datasets::atomic_write(&curve, text.as_bytes())?;
        println!(
            "resuming {} at iteration {} ({} env steps)",
            state_path.display(),
            st.iteration,
            st.env_steps
        );
        let mut st = st;
        st.config.max_seconds = cfg.max_seconds;
        st
    } else {
        if let Some(d) = curve.parent() {
            std::fs::create_dir_all(d).ok();
        }
        anneal_datasets::atomic_write(&curve, format!("{CURVE_HEADER}\n").as_bytes())?;
        PpoState::new(&cfg, obs_dim, act_dim)
    };
    let mut csv = std::io::BufWriter::new(
        std::fs::OpenOptions::new()
            .append(true)
            .open(&curve)
            .with_context(|| format!("opening {}", curve.display()))?,
    );
    let mut tb = curve_mirror(&curve, CURVE_HEADER, "ppo")?;
    let bar = crate::progress::bar(
        cfg.max_env_steps,
        "env steps",
        "{spinner} PPO {msg} [{elapsed_precise}] {bar:30} {pos}/{len} env steps",
        false,
    );
    bar.set_position(state.env_steps);
    ppo::train(&mut state, &mut pool, &mut eval_pool, |st, l| {
        bar.set_position(l.env_steps);
        bar.set_message(format!(
            "it {} train {:.0} best eval {:.0}",
            l.iteration, l.train_return, l.best_eval
        ));
        let opt = |x: Option<f64>| x.map(|v| format!("{v:.3}")).unwrap_or_default();
        let line = format!(
            "{},{},{:.2},{:.3},{:.5},{:.5},{:.5},{:.4},{},{},{:.3}",
            l.iteration,
            l.env_steps,
            l.seconds,
            l.train_return,
            l.policy_loss,
            l.value_loss,
            l.approx_kl,
            l.clip_fraction,
            opt(l.eval_return),
            opt(l.eval_std),
            l.best_eval
        );
        let io = |e: std::io::Error| {
            anneal_datasets::DatasetError::Config(format!("writing {}: {e}", curve.display()))
        };
        writeln!(csv, "{line}")
            .and_then(|_| csv.flush())
            .map_err(io)?;
        tb.line(&line).map_err(io)?;
        let text = serde_json::to_string(st).expect("a PPO state serialises");
        anneal_datasets::atomic_write(&state_path, text.as_bytes())
    })?;
    bar.finish();
    drop(pool);

    let best = state.best().expect("train evaluates θ_0 first").clone();
    let theta_0 = state.checkpoints[0].policy.clone();
    println!(
        "evaluating θ_opt (iteration {}, {:.1} under N(mean, {} I) on {} periodic episodes) over {} episodes (mean action, then N(mean, {} I)) ...",
        best.iteration, best.eval_return, a.behavior_variance, cfg.eval_episodes, a.eval_episodes, a.behavior_variance
    );
    let seeds: Vec<u64> = (0..a.eval_episodes as u64).collect();
    let ev = evaluation(
        &ars::evaluate(&mut eval_pool, &best.policy, &seeds)?,
        0,
        "mean action".into(),
    );
    let noisy = (a.behavior_variance > 0.0)
        .then(|| {
            ars::evaluate_noisy(&mut eval_pool, &best.policy, &seeds, a.behavior_variance)
                .map(|v| evaluation(&v, 0, format!("N(mean, {} I)", a.behavior_variance)))
        })
        .transpose()?;
    let checkpoints: Vec<serde_json::Value> = state
        .checkpoints
        .iter()
        .map(|c| {
            serde_json::json!({"iteration": c.iteration, "env_steps": c.env_steps,
                "eval_return": c.eval_return, "eval_std": c.eval_std, "theta_sha256": c.policy.hash()})
        })
        .collect();
    let expert = ExpertFile {
        env_id: a.env.clone(),
        theta_opt: best.policy.clone(),
        theta_0,
        command,
        seed: a.seed,
        training: serde_json::json!({
            "method": "PPO (clipped surrogate, GAE, an MLP value function), a Gaussian policy with linear mean; observation normalisation folded into W s + b",
            "config": cfg,
            "learned_log_std": state.log_std(),
            "train_env_kwargs": a.train_env_kwargs,
            "workers": a.workers,
            "envs_per_worker": a.envs_per_worker,
            "iterations": state.iteration,
            "env_steps": state.env_steps,
            "seconds": state.seconds,
            "theta_opt": {"iteration": best.iteration, "env_steps": best.env_steps,
                "periodic_eval": best.eval_return, "periodic_eval_std": best.eval_std},
            "theta_0": "the first checkpoint: the untrained policy (mean layer orthogonal × 0.01 on normalised observations, zero bias)",
            "checkpoints": checkpoints,
            "learning_curve": curve.display().to_string(),
            "state": state_path.display().to_string(),
            "final_noisy_evaluation": noisy,
        }),
        evaluation: ev,
        anneal_version: env!("CARGO_PKG_VERSION").into(),
    };
    expert.save(&a.out)?;
    for e in std::iter::once(&expert.evaluation).chain(noisy.as_ref()) {
        println!(
            "{}: θ_opt ({}) returns {:.1} ± {:.1} (min {:.1}, max {:.1}, mean length {:.0}) over {} episodes",
            a.env, e.actions, e.mean, e.std, e.min, e.max, e.mean_length, e.episodes,
        );
    }
    println!(
        "wrote {}, {} and {}",
        a.out.display(),
        curve.display(),
        state_path.display()
    );
    Ok(())
}
