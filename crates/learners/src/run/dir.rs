//! The run directory's files: `run.json` ([`RunInfo`]), `selection.json` ([`Selection`]),
//! `policy.json` ([`PolicyFile`]), `metrics.csv` and its TensorBoard mirror, `SHA256SUMS`
//! ([`RUN_FILES`], [`record_sums`]); a new run's first files, the directory's lock, and the
//! directory as the training loop sees it (`MujocoRun`: batches, checkpoints, metrics rows,
//! progress, what a diverged run leaves).

use super::answer::{record_divergence, Answered};
use super::checks::verify_run_file;
use super::{run_dir_err, Driven, Progress, RunOptions};
use crate::checkpoint::{self, Kind, LoopState, Manifest};
use crate::config::{Algo, TrainConfig};
use crate::models::PolicyExport;
use crate::monitor::{Phase, StopDecision, VarianceMonitor};
use crate::training::{self, MetricsRow};
use crate::LearnerError;
use anneal_datasets::sample::{Batch, Sampler};
use anneal_datasets::Dataset;
use anneal_tblog::CsvMirror;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;

/// The small files of a run directory its `SHA256SUMS` covers (`anneal_datasets::sums`):
/// `config.toml` and `run.json` from the start, the rest once the run ends (a resumed run
/// drops them from the list until it ends again).
pub const RUN_FILES: [&str; 5] = [
    "config.toml",
    "run.json",
    "metrics.csv",
    "selection.json",
    "policy.json",
];

/// What `run.json` says: who trained this run, on what.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    pub algo: Algo,
    pub seed: u64,
    pub dataset: Option<String>,
    pub env_id: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub config_hash: String,
    /// SHA-256 of the dataset's columns (`Dataset::content_sha256`): a resume must train on
    /// the same data, wherever the file now is. Absent in runs made before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset_sha256: Option<String>,
    /// The compute backend (`--backend`); absent in older runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backend: Option<String>,
    /// The checkpoint this run was forked from (`RunOptions::from`), if it was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub forked_from: Option<String>,
    /// The machine the run started on (`anneal_datasets::machine`: CPU, ISA features, gemm
    /// kernel, commit); runs from before fingerprints have none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub machine: Option<anneal_datasets::machine::Machine>,
    /// Each machine of other numerics (CPU, features, kernel) a resume continued it on.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub resumed_on: Vec<anneal_datasets::machine::Machine>,
}

impl RunInfo {
    /// Every machine whose numerics trained part of the run, in order.
    pub fn machines(&self) -> Vec<&anneal_datasets::machine::Machine> {
        self.machine.iter().chain(&self.resumed_on).collect()
    }
}

impl RunInfo {
    pub fn load(run: &Path) -> Result<Self, LearnerError> {
        verify_run_file(run, "run.json")?;
        let p = run.join("run.json");
        let text = std::fs::read_to_string(&p).map_err(|e| LearnerError::RunDir {
            path: run.to_path_buf(),
            msg: format!("not a run directory (no readable run.json: {e})"),
        })?;
        serde_json::from_str(&text).map_err(|e| LearnerError::RunDir {
            path: p.clone(),
            msg: e.to_string(),
        })
    }
}

/// What `selection.json` says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub selected_update: u64,
    pub checkpoint: String,
    pub reason: String,
    pub stop: Option<StopDecision>,
    pub final_update: u64,
    /// The update at which training diverged, when it did: the run ended there and the last
    /// good checkpoint is its answer (`anneal train` still exits with the error).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub diverged_at: Option<u64>,
    /// The J the convergence gate chose (`TrainConfig::bc_gate_tol`), when the run has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bc_end: Option<u64>,
}

impl Selection {
    pub fn load(run: &Path) -> Result<Self, LearnerError> {
        if run.join("selection.json").exists() {
            verify_run_file(run, "selection.json")?;
        }
        let p = run.join("selection.json");
        let text = std::fs::read_to_string(&p).map_err(|e| LearnerError::RunDir {
            path: run.to_path_buf(),
            msg: format!(
                "no selection.json ({e}): the run has not finished; resume it with --resume"
            ),
        })?;
        serde_json::from_str(&text).map_err(|e| LearnerError::RunDir {
            path: p.clone(),
            msg: e.to_string(),
        })
    }
}

/// The `policy.json` of a run: π (and β) as plain numbers.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyFile {
    pub update: u64,
    pub actor: PolicyExport,
    pub behavior: PolicyExport,
    /// For a linear policy, π's mean as `anneal_datasets::policy::LinearPolicy`.
    pub linear: Option<anneal_datasets::policy::LinearPolicy>,
}

pub const METRICS_HEADER: &str =
    "update,phase,tau,bc_loss,critic_loss,actor_loss,q_mean,kl,var_q,var_avg,var_ratio,updates_per_s";

/// The files `anneal eval --run` writes into a finished run that its `SHA256SUMS` lists once
/// they are written ([`record_eval_sums`]), so that `compare`, `reproduce` and a sweep's
/// restore check the scores they read (`eval.png` is drawn from them, and not listed).
pub const EVAL_FILES: [&str; 2] = ["eval.json", "eval.csv"];

/// Lists the evaluation's files ([`EVAL_FILES`]) in the run's `SHA256SUMS` once `written`,
/// or drops them from it before they are rewritten (so that a crash between the two leaves
/// them unlisted, never listed with another evaluation's hashes). Every other entry is kept as
/// it was.
pub fn record_eval_sums(run: &Path, written: bool) -> Result<(), LearnerError> {
    let r = if written {
        anneal_datasets::sums::relist(run, &EVAL_FILES)
    } else {
        anneal_datasets::sums::unlist(run, &EVAL_FILES)
    };
    r.map_err(|e| LearnerError::RunDir {
        path: run.to_path_buf(),
        msg: e,
    })
}

/// Rewrites the run directory's `SHA256SUMS` for those of `names` that exist.
pub fn record_sums(run: &Path, names: &[&str]) -> Result<(), LearnerError> {
    let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    anneal_datasets::sums::write(run, &names).map_err(|e| LearnerError::RunDir {
        path: run.to_path_buf(),
        msg: e,
    })
}

/// Takes the lock of the run directory `out`, made if it is missing: one command per run
/// directory at a time, for as long as the lock is held.
pub(super) fn lock(out: &Path) -> Result<anneal_datasets::lock::Lock, LearnerError> {
    std::fs::create_dir_all(out).map_err(|e| LearnerError::io(out, e))?;
    anneal_datasets::lock::lock_run_dir(out).map_err(|e| {
        // The error names the directory itself; said once.
        let m = e.to_string();
        let what = format!("run directory {} ", out.display());
        run_dir_err(out)(m.strip_prefix(&what).map(str::to_string).unwrap_or(m))
    })
}

/// A new run's first files: `config.toml`, `run.json` (`info`) and their `SHA256SUMS`;
/// refused where `out` already holds a run.
pub(super) fn create(out: &Path, cfg: &TrainConfig, info: &RunInfo) -> Result<(), LearnerError> {
    let run_dir_err = run_dir_err(out);
    if out.join("run.json").exists() || out.join("checkpoints").exists() {
        return Err(run_dir_err(
            "already holds a run: pass --resume to continue it, or choose another --out".into(),
        ));
    }
    anneal_datasets::atomic_write(&out.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(|e| run_dir_err(e.to_string()))?;
    let text = serde_json::to_string_pretty(info).expect("serialises");
    anneal_datasets::atomic_write(&out.join("run.json"), text.as_bytes())
        .map_err(|e| run_dir_err(e.to_string()))?;
    record_sums(out, &RUN_FILES[..2])
}

/// `metrics.csv` opened for appending, its header written first where the run starts at
/// update 0 or has none, and its TensorBoard mirror (`metrics_mirror`).
pub(super) fn open_metrics(
    out: &Path,
    metrics_path: &Path,
    start: u64,
    monitor: &VarianceMonitor,
) -> Result<(std::fs::File, CsvMirror), LearnerError> {
    if !metrics_path.exists() || start == 0 {
        anneal_datasets::atomic_write(metrics_path, format!("{METRICS_HEADER}\n").as_bytes())
            .map_err(|e| run_dir_err(out)(e.to_string()))?;
    }
    let metrics = std::fs::OpenOptions::new()
        .append(true)
        .open(metrics_path)
        .map_err(|e| LearnerError::io(metrics_path, e))?;
    let tb = metrics_mirror(out, metrics_path, monitor)?;
    Ok((metrics, tb))
}

/// Appends `row` to the metrics file `w` (at `path`, for errors), flushes it, and writes the
/// same row to the run's TensorBoard events (`tb`).
pub fn write_metrics_row(
    w: &mut impl Write,
    path: &Path,
    tb: &mut CsvMirror,
    row: &MetricsRow,
) -> Result<(), LearnerError> {
    let ratio = row
        .monitor
        .ratio()
        .map(|r| format!("{r}"))
        .unwrap_or_default();
    let [bc, critic, actor, q, kl, var_q] = row.losses;
    let line = format!(
        "{},{},{},{bc},{critic},{actor},{q},{kl},{var_q},{},{ratio},{:.2}",
        row.update,
        row.phase,
        row.tau,
        row.monitor.average(),
        row.updates_per_s
    );
    writeln!(w, "{line}")
        .and_then(|_| w.flush())
        .map_err(|e| LearnerError::io(path, e))?;
    tb.line(&line).map_err(|e| LearnerError::io(tb.path(), e))
}

/// The TensorBoard mirror of a run's `metrics.csv` (FORMAT.md): scalars tagged
/// `train/<column>`, replaying the rows the file holds (a resumed run's, cut back to its
/// checkpoint) and, when the stopping rule has fired, its event. Shared by every training
/// loop.
pub fn metrics_mirror(
    out: &Path,
    metrics_path: &Path,
    monitor: &VarianceMonitor,
) -> Result<CsvMirror, LearnerError> {
    let mut tb = CsvMirror::open(
        out,
        "metrics",
        metrics_path,
        METRICS_HEADER,
        "update",
        "train",
    )
    .map_err(|e| LearnerError::io(out, e))?;
    if let Some(d) = &monitor.decision {
        rule_event(&mut tb, d).map_err(|e| LearnerError::io(tb.path(), e))?;
    }
    Ok(tb)
}

/// The stopping rule's event in TensorBoard: at the update where y / x first exceeded the
/// threshold, `rule/var_ratio` (that y / x), `rule/tau` and `rule/selected_update`.
pub fn rule_event(tb: &mut CsvMirror, d: &StopDecision) -> std::io::Result<()> {
    tb.scalars(
        d.triggered_at as i64,
        &[
            ("rule/var_ratio", d.ratio),
            ("rule/tau", d.tau),
            ("rule/selected_update", d.selected_update as f64),
        ],
    )
}

/// Keeps the header and the rows of updates ≤ `upto` (a killed run may have logged past its
/// last checkpoint, or died mid-line).
pub(super) fn truncate_metrics(path: &Path, upto: u64) -> Result<(), LearnerError> {
    truncate_csv(path, upto, METRICS_HEADER)
}

/// Keeps the header line and the rows of a metrics CSV whose first column (the update) is
/// ≤ `upto` and that have as many columns as `header` (a row cut mid-line is dropped). Shared
/// by every training loop's `--resume` (this one and the Atari one).
pub fn truncate_csv(path: &Path, upto: u64, header: &str) -> Result<(), LearnerError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let mut out = String::new();
    for (i, line) in text.lines().enumerate() {
        if i == 0 {
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let Some(u) = line.split(',').next().and_then(|u| u.parse::<u64>().ok()) else {
            continue;
        };
        if u <= upto && line.split(',').count() == header.split(',').count() {
            out.push_str(line);
            out.push('\n');
        }
    }
    anneal_datasets::atomic_write(path, out.as_bytes()).map_err(|e| LearnerError::RunDir {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })
}

/// A MuJoCo run directory as the training loop sees it.
pub(super) struct MujocoRun<'a> {
    pub(super) cfg: &'a TrainConfig,
    pub(super) opts: &'a RunOptions,
    pub(super) ds: &'a Dataset,
    pub(super) out: &'a Path,
    pub(super) ckpt_root: &'a Path,
    pub(super) sampler: Sampler,
    pub(super) metrics: std::fs::File,
    pub(super) metrics_path: &'a Path,
    pub(super) tb: CsvMirror,
    pub(super) on_progress: &'a mut dyn FnMut(&Progress),
}

impl training::RunDir<Driven<'_>> for MujocoRun<'_> {
    fn sample(&mut self, _: &Driven, batch: &mut Batch) {
        self.sampler.sample_into(self.ds, batch);
    }

    fn save(
        &mut self,
        learner: &Driven,
        update: u64,
        kind: Kind,
        st: &training::RunState,
    ) -> Result<String, LearnerError> {
        let (alg, algo) = (&*learner.alg, self.opts.algo);
        let schedule = alg.schedule();
        let m = Manifest {
            update,
            kind,
            algo: algo.to_string(),
            tau_trained: if update == 0 || !alg.has_tau() {
                None
            } else {
                tau_opt(schedule.phase(update - 1))
            },
            tau_next: if !alg.has_tau() {
                None
            } else {
                tau_opt(schedule.phase(update))
            },
            var_ratio: st.monitor.ratio(),
            config_hash: self.cfg.hash(),
            seed: self.opts.seed,
            resumable: true,
        };
        let state = LoopState {
            update,
            monitor: st.monitor.clone(),
            gate: st.gate.clone(),
        };
        let dir = checkpoint::save(self.ckpt_root, alg, &m, &state)?;
        checkpoint::prune(self.ckpt_root, alg.acting_files())?;
        Ok(dir.display().to_string())
    }

    fn metrics(&mut self, row: &MetricsRow) -> Result<(), LearnerError> {
        write_metrics_row(&mut self.metrics, self.metrics_path, &mut self.tb, row)
    }

    fn rule_fired(&mut self, d: &StopDecision) -> Result<(), LearnerError> {
        rule_event(&mut self.tb, d).map_err(|e| LearnerError::io(self.tb.path(), e))
    }

    fn progress(&mut self, learner: &Driven, step: &training::Step) {
        let snapshot = self
            .opts
            .snapshot_every
            .filter(|n| *n > 0 && step.update.is_multiple_of(*n))
            .and_then(|_| learner.alg.actor());
        if step.update.is_multiple_of(50) || step.update == step.end || snapshot.is_some() {
            (self.on_progress)(&Progress {
                policy: snapshot,
                update: step.update,
                total: step.end,
                tau: if !learner.alg.has_tau() {
                    None
                } else {
                    tau_opt(step.phase)
                },
                kl: step.stats.kl,
                var_ratio: step.monitor.ratio(),
                updates_per_s: step.updates_per_s,
            });
        }
    }

    fn diverged(
        &mut self,
        learner: &Driven,
        j: u64,
        err: &LearnerError,
        st: &training::RunState,
    ) -> Result<(), LearnerError> {
        // The answer of a diverged run is its last good checkpoint (a table can show it,
        // marked), or the stopping rule's pick if it had fired.
        let answer = Answered {
            rule: (self.opts.algo == Algo::Continuation)
                .then_some(st.monitor.decision.as_ref())
                .flatten(),
            bc_end: st.gate.as_ref().and_then(|g| g.decided),
        };
        record_divergence(
            self.out,
            self.ckpt_root,
            self.cfg,
            self.ds,
            &*learner.alg,
            j,
            err,
            &answer,
        )
    }
}

fn tau_opt(phase: Phase) -> Option<f64> {
    match phase {
        Phase::BehaviorCloning => None,
        Phase::Regularised { tau, .. } => Some(tau),
    }
}
