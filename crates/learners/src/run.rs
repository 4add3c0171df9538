//! A MuJoCo run directory: checks, resume and forks, the learner built by
//! `crate::registry`, the one training loop (`crate::training::train_loop`: checkpoints at
//! every τ change and periodically, `metrics.csv`, the stopping rule) driven through
//! `MujocoRun`, then the answer (`selection.json`, `policy.json`).
//!
//! A run directory holds `config.toml` (the config used), `run.json` (algorithm, seed,
//! dataset), `metrics.csv`, `checkpoints/u<update>/`, `selection.json` (which checkpoint is
//! the answer and why), `policy.json` (that checkpoint's π as plain numbers; none for BCQ,
//! which has no policy network) and `SHA256SUMS` ([`RUN_FILES`]).
//!
//! Resume is exact: the sampler is re-created with the run's seed and fast-forwarded by the
//! number of updates done, the per-update noise is a function of (seed, update), and the
//! weights, Adam moments and monitor window come from the checkpoint; so a resumed run ends
//! with the same weights as an uninterrupted one.
//!
//! This file holds the options, [`train`] as a sequence of named steps and the learner as
//! the loop drives it; the steps live in `checks` (what is refused before anything is
//! written: config, dataset, memory, disk, resumes, forks, a finished run's files),
//! `resume` (where a run starts: a resumed run's checks, the checkpoint it continues from),
//! `dir` (the run directory's files and the loop's view of it) and `answer` (the answer of
//! a run that ended or diverged).

mod answer;
mod checks;
mod dir;
mod resume;

pub use crate::training::MetricsRow;
pub use anneal_tblog::CsvMirror;
pub use answer::continuation_answer;
pub use checks::{
    available_memory, check_dataset, check_fork, check_resume, parameter_bytes, update_bytes,
    verify_finished, verify_run_file, verify_trained, FORK_KEYS,
};
pub use dir::{
    metrics_mirror, record_eval_sums, record_sums, rule_event, truncate_csv, write_metrics_row,
    PolicyFile, RunInfo, Selection, EVAL_FILES, METRICS_HEADER, RUN_FILES,
};

use crate::algorithm::{Algorithm, UpdateStats};
use crate::config::{Algo, TrainConfig};
use crate::models::PolicyExport;
use crate::monitor::{Phase, TauSchedule};
use crate::training;
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use anneal_datasets::Dataset;
use burn::prelude::Device;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub struct RunOptions {
    pub algo: Algo,
    pub seed: u64,
    pub out: PathBuf,
    pub resume: bool,
    /// The plain device of the backend chosen at the edge.
    pub device: Device,
    /// The backend (`fused`: the critics on the fused CPU engine, `crate::fused`); recorded
    /// in `run.json`, and a resume must use the same one.
    pub backend: crate::Backend,
    /// Hand π to the progress callback every this many updates.
    pub snapshot_every: Option<u64>,
    /// Where the dataset came from (recorded in `run.json`).
    pub dataset_path: Option<PathBuf>,
    /// Fork: start a new run from this checkpoint of another run, the end of its behavior
    /// cloning (`checkpoint::is_end_of_cloning`), with its π, β, critics, Adam states, monitor
    /// and sampler position; only the τ schedule and the run's length may differ
    /// ([`FORK_KEYS`]). The fork equals the run that continued there with the same settings.
    pub from: Option<PathBuf>,
}

/// Reported to the caller's progress callback.
#[derive(Debug, Clone)]
pub struct Progress {
    pub update: u64,
    pub total: u64,
    pub tau: Option<f64>,
    pub kl: f64,
    pub var_ratio: Option<f64>,
    pub updates_per_s: f64,
    /// π after `update` updates, every `RunOptions::snapshot_every` updates (for evaluation
    /// in the background while training goes on).
    pub policy: Option<PolicyExport>,
}

/// Trains `cfg` on `ds` into `opts.out`. Returns the selection.
pub fn train(
    cfg: &TrainConfig,
    ds: &Dataset,
    opts: &RunOptions,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<Selection, LearnerError> {
    checks::check_inputs(cfg, ds, opts)?;
    let info = run_info(cfg, ds, opts);
    // Checked before the run directory is made: a refused fork leaves nothing behind.
    checks::check_start(cfg, opts, &info)?;
    let out = &opts.out;
    // One command per run directory at a time, from before anything in it is read or
    // written until this function returns (or the process dies).
    let _lock = dir::lock(out)?;
    let origin = resume::open(cfg, opts, &info)?;

    let mut learner = crate::registry::build(
        cfg,
        opts.algo,
        ds.obs_dim,
        ds.act_dim,
        opts.seed,
        &opts.device,
        opts.backend,
    );
    let mut at = resume::Start::new(cfg, opts, ds);
    let ckpt_root = out.join("checkpoints");
    let metrics_path = out.join("metrics.csv");
    let from = resume::continue_from(&ckpt_root, opts.resume, origin.fork_source.as_deref())?;
    if let Some(dir) = &from.dir {
        at.restore(dir, learner.as_mut(), ds)?;
    }
    if opts.resume {
        resume::rewrite_resumed(out, origin.resumed_info.as_ref(), &metrics_path, at.update)?;
    }
    let (metrics, tb) = dir::open_metrics(out, &metrics_path, at.update, &at.monitor)?;

    let spec = spec(cfg, opts, &at, from.fork_start);
    let run = dir::MujocoRun {
        cfg,
        opts,
        ds,
        out,
        ckpt_root: &ckpt_root,
        sampler: at.sampler,
        metrics,
        metrics_path: &metrics_path,
        tb,
        on_progress,
    };
    let state = training::RunState {
        monitor: at.monitor,
        gate: at.gate,
        // The newest checkpoint known good: the one a resumed run or a fork started from.
        last_good: from
            .dir
            .as_ref()
            .map_or_else(|| String::from("(none yet)"), |d| d.display().to_string()),
    };
    let (end, state) = run_loop(learner.as_mut(), opts.seed, run, at.batch, &spec, state)?;
    answer::write_answer(cfg, opts, ds, learner.as_ref(), &ckpt_root, end, &state)
}

/// What `run.json` says of this run as it starts (on this machine).
fn run_info(cfg: &TrainConfig, ds: &Dataset, opts: &RunOptions) -> RunInfo {
    RunInfo {
        algo: opts.algo,
        seed: opts.seed,
        dataset: opts.dataset_path.as_ref().map(|p| p.display().to_string()),
        env_id: ds.meta.env_id.clone(),
        obs_dim: ds.obs_dim,
        act_dim: ds.act_dim,
        config_hash: cfg.hash(),
        dataset_sha256: Some(ds.content_sha256()),
        backend: Some(opts.backend.name().to_string()),
        forked_from: opts.from.as_ref().map(|p| p.display().to_string()),
        machine: Some(anneal_datasets::machine::Machine::this()),
        resumed_on: Vec::new(),
    }
}

/// The run's length and rhythm for the training loop, from update `at.update`. `fork_start`:
/// the run starts from a fork's source, whose checkpoint it writes as its own first.
fn spec(
    cfg: &TrainConfig,
    opts: &RunOptions,
    at: &resume::Start,
    fork_start: bool,
) -> training::Spec {
    training::Spec {
        start: at.update,
        after_cloning: at
            .gate
            .is_some()
            .then(|| cfg.total_updates - cfg.bc_updates),
        total_updates: cfg.total_updates,
        checkpoint_every: cfg.checkpoint_every,
        log_every: cfg.log_every,
        stop_at_trigger: opts.algo == Algo::Continuation && cfg.stop_at_trigger,
        max_abs_loss: cfg.max_abs_loss,
        // A fork holds its starting point: the end of cloning, written as this run's.
        save_start: fork_start,
        rate_window_s: 0.5,
    }
}

/// Runs the training loop over `run` to its end; returns the update it ended at and the
/// loop's final state.
fn run_loop(
    alg: &mut dyn Algorithm,
    seed: u64,
    mut run: dir::MujocoRun,
    mut batch: Batch,
    spec: &training::Spec,
    mut state: training::RunState,
) -> Result<(u64, training::RunState), LearnerError> {
    let t0 = Instant::now();
    let mut driven = Driven {
        noise: alg.noise(),
        alg,
        seed,
    };
    let end = training::train_loop(&mut driven, &mut batch, &mut run, spec, &mut state)?;
    tracing::info!(seconds = t0.elapsed().as_secs_f64(), "training done");
    Ok((end, state))
}

/// The error of the run directory `out` that says `msg`.
fn run_dir_err(out: &Path) -> impl Fn(String) -> LearnerError + '_ {
    move |msg| LearnerError::RunDir {
        path: out.to_path_buf(),
        msg,
    }
}

/// An [`Algorithm`] with the random numbers of its updates, driven by the training loop.
struct Driven<'a> {
    alg: &'a mut dyn Algorithm,
    noise: crate::algorithm::Noise,
    seed: u64,
}

impl training::Learn for Driven<'_> {
    type Batch = Batch;
    fn update(&mut self, j: u64, batch: &Batch) -> UpdateStats {
        self.noise.fill(self.seed, j);
        self.alg.update(j, batch, &self.noise)
    }
    fn schedule(&self) -> &TauSchedule {
        self.alg.schedule()
    }
    fn set_bc_updates(&mut self, j: u64) {
        self.alg.schedule_mut().bc_updates = j;
    }
    fn has_tau(&self) -> bool {
        self.alg.has_tau()
    }
    fn phase_name(&self, phase: Phase) -> String {
        self.alg.phase_name(phase)
    }
    fn tau_column(&self, phase: Phase) -> String {
        match phase {
            _ if self.alg.algo().is_baseline() => "-".to_string(),
            Phase::BehaviorCloning => "inf".to_string(),
            Phase::Regularised { tau, .. } => format!("{tau}"),
        }
    }
}
