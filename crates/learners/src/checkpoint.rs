//! Checkpoints: burn records (burnpack files) of π, β, the critics, the target critics and the
//! three optimisers, the loop's own state (`state.json`) and a small manifest
//! (`manifest.json`: update, τ, var ratio, config hash).
//!
//! Written atomically: everything goes to a hidden temporary directory that is renamed into
//! place once complete, so `checkpoints/` never holds a partial checkpoint. Older checkpoints
//! keep their policy (π and β) and manifest; their training state is pruned once a newer full
//! checkpoint exists, so a million-update run holds one resumable checkpoint plus the policies
//! of every τ change and every periodic checkpoint (the learning curves of `anneal eval --run`,
//! for the baselines as well, whose τ never changes).

use crate::algo::Learner;
use crate::monitor::VarianceMonitor;
use crate::LearnerError;
use burn::module::Module;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Why a checkpoint was written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Kind {
    /// Before the first update of a new τ (the end of behavior cloning included).
    TauChange,
    /// Periodic: for `--resume`, and a point of the learning curve.
    Periodic,
    /// After the last update.
    Final,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Updates done when it was written (the next update to run).
    pub update: u64,
    pub kind: Kind,
    pub algo: String,
    /// The τ the policy was trained with up to here; `None` during behavior cloning (τ = ∞)
    /// and for BC.
    pub tau_trained: Option<f64>,
    /// The τ of the next update (`None` = ∞ / BC).
    pub tau_next: Option<f64>,
    /// y / x at this update, once x is known.
    pub var_ratio: Option<f64>,
    pub config_hash: String,
    pub seed: u64,
    /// Whether the training state (critics, optimisers, loop state) is still here.
    pub resumable: bool,
}

/// The loop's state besides the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopState {
    pub update: u64,
    pub monitor: VarianceMonitor,
}

const POLICY_FILES: [&str; 2] = ["actor.bpk", "behavior.bpk"];
const STATE_FILES: [&str; 7] = [
    "critic.bpk",
    "target.bpk",
    "actor-opt.bpk",
    "behavior-opt.bpk",
    "critic-opt.bpk",
    "state.json",
    "manifest.json",
];

/// The fused engine's Adam state (`crate::fused`), present when the run used it.
const FUSED_STATE: &str = "critic-fused.bin";

/// CQL's scalars (`crate::cql::CqlState`), present for CQL runs.
const CQL_STATE: &str = "cql.json";

pub fn dir_name(update: u64) -> String {
    format!("u{update:010}")
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), LearnerError> {
    let text = serde_json::to_string_pretty(v).expect("serialises");
    anneal_datasets::atomic_write(path, text.as_bytes()).map_err(|e| LearnerError::ckpt(path, e))
}

/// Writes the directory `dst` atomically: `write` fills a hidden temporary directory beside
/// it (`.<name>.tmp-<pid>`, under the same parent, whose listings skip names starting with
/// '.'), which then replaces any `dst` already there by a rename, and the parent is fsynced so
/// the rename survives a crash. Every checkpoint (continuous, discrete, the Atari runner's)
/// is written through it.
pub fn write_dir_atomically<E: From<LearnerError>>(
    dst: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    let name = dst
        .file_name()
        .ok_or_else(|| LearnerError::ckpt(dst, "not a directory name"))?
        .to_string_lossy()
        .into_owned();
    let parent = match dst.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| LearnerError::io(&parent, e))?;
    anneal_datasets::lock::remove_stale_temps(&parent);
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| LearnerError::io(&tmp, e))?;
    write(&tmp)?;
    if dst.exists() {
        std::fs::remove_dir_all(dst).map_err(|e| LearnerError::io(dst, e))?;
    }
    std::fs::rename(&tmp, dst).map_err(|e| LearnerError::io(dst, e))?;
    if let Ok(d) = std::fs::File::open(&parent) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Writes a full checkpoint into `root/u<update>/`, atomically; replaces one already there.
pub fn save(
    root: &Path,
    learner: &Learner,
    manifest: &Manifest,
    state: &LoopState,
) -> Result<PathBuf, LearnerError> {
    let dst = root.join(dir_name(manifest.update));
    write_dir_atomically(&dst, |tmp| {
        let err = |e: burn::store::RecordError| LearnerError::ckpt(tmp, e);
        learner
            .actor
            .clone()
            .save_file(tmp.join("actor.bpk"))
            .map_err(err)?;
        learner
            .behavior
            .clone()
            .save_file(tmp.join("behavior.bpk"))
            .map_err(err)?;
        let (critic, target) = match &learner.fused {
            // The fused engine owns the critics: the records are written from its weights, and
            // its Adam state goes beside them (the burn critic optimiser is then unused).
            Some(f) => {
                let p = tmp.join(FUSED_STATE);
                std::fs::write(&p, f.save_state()).map_err(|e| LearnerError::io(&p, e))?;
                f.to_modules(&learner.device)
            }
            None => (learner.critic.clone(), learner.target.clone()),
        };
        critic.save_file(tmp.join("critic.bpk")).map_err(err)?;
        target.save_file(tmp.join("target.bpk")).map_err(err)?;
        learner
            .actor_opt
            .save(tmp.join("actor-opt.bpk"))
            .map_err(err)?;
        learner
            .behavior_opt
            .save(tmp.join("behavior-opt.bpk"))
            .map_err(err)?;
        learner
            .critic_opt
            .save(tmp.join("critic-opt.bpk"))
            .map_err(err)?;
        if let Some(c) = &learner.cql {
            write_json(&tmp.join(CQL_STATE), c)?;
        }
        learner.extra.save(tmp)?;
        write_json(&tmp.join("state.json"), state)?;
        write_json(&tmp.join("manifest.json"), manifest)
    })?;
    Ok(dst)
}

/// All complete checkpoints under `root`, oldest first.
pub fn list(root: &Path) -> Result<Vec<(PathBuf, Manifest)>, LearnerError> {
    let mut out = Vec::new();
    let rd = match std::fs::read_dir(root) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(LearnerError::io(root, e)),
    };
    for e in rd {
        let p = e.map_err(|e| LearnerError::io(root, e))?.path();
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if !name.starts_with('u') || !p.is_dir() {
            continue; // temporary or foreign
        }
        let mp = p.join("manifest.json");
        let text = std::fs::read_to_string(&mp).map_err(|e| LearnerError::io(&mp, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| LearnerError::ckpt(&mp, e))?;
        out.push((p, m));
    }
    out.sort_by_key(|(_, m)| m.update);
    Ok(out)
}

/// Drops the training state of every checkpoint but the newest resumable one; removes
/// periodic ones entirely once superseded (their policy is not a τ boundary).
pub fn prune(root: &Path) -> Result<(), LearnerError> {
    let all = list(root)?;
    let Some(newest) = all.iter().rposition(|(_, m)| m.resumable) else {
        return Ok(());
    };
    for (i, (p, m)) in all.iter().enumerate() {
        if i == newest || !m.resumable {
            continue;
        }
        let mut m2 = m.clone();
        m2.resumable = false;
        write_json(&p.join("manifest.json"), &m2)?;
        // BCQ acts through its first critic: its checkpoints keep the critics.
        let keep_critic = m.algo == crate::Algo::Bcq.name();
        for f in STATE_FILES
            .iter()
            .filter(|f| **f != "manifest.json" && !(keep_critic && **f == "critic.bpk"))
            .chain(&crate::baselines::EXTRA_STATE_FILES)
        {
            let _ = std::fs::remove_file(p.join(f));
        }
        let _ = std::fs::remove_file(p.join(FUSED_STATE));
        let _ = std::fs::remove_file(p.join(CQL_STATE));
    }
    Ok(())
}

/// Loads the weights, optimiser states and loop state of a full checkpoint into `learner`.
pub fn load(dir: &Path, learner: &mut Learner) -> Result<LoopState, LearnerError> {
    let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
    for f in POLICY_FILES.iter().chain(&STATE_FILES) {
        if !dir.join(f).exists() {
            return Err(LearnerError::ckpt(
                dir,
                format!("{f} is missing: not a resumable checkpoint"),
            ));
        }
    }
    learner.actor = learner
        .actor
        .clone()
        .try_load_file(dir.join("actor.bpk"))
        .map_err(err)?;
    learner.behavior = learner
        .behavior
        .clone()
        .try_load_file(dir.join("behavior.bpk"))
        .map_err(err)?;
    learner.critic = learner
        .critic
        .clone()
        .try_load_file(dir.join("critic.bpk"))
        .map_err(err)?;
    learner.target = learner
        .target
        .clone()
        .try_load_file(dir.join("target.bpk"))
        .map_err(err)?;
    learner.actor_opt = std::mem::replace(
        &mut learner.actor_opt,
        burn::optim::AdamConfig::new().init(),
    )
    .load(dir.join("actor-opt.bpk"))
    .map_err(err)?;
    learner.behavior_opt = std::mem::replace(
        &mut learner.behavior_opt,
        burn::optim::AdamConfig::new().init(),
    )
    .load(dir.join("behavior-opt.bpk"))
    .map_err(err)?;
    learner.critic_opt = std::mem::replace(
        &mut learner.critic_opt,
        burn::optim::AdamConfig::new().init(),
    )
    .load(dir.join("critic-opt.bpk"))
    .map_err(err)?;
    if learner.fused.is_some() {
        let p = dir.join(FUSED_STATE);
        let bytes = std::fs::read(&p).map_err(|e| {
            LearnerError::ckpt(
                dir,
                format!("{FUSED_STATE}: {e} (was the run trained with another --backend?)"),
            )
        })?;
        let mut f = crate::fused::FusedCritics::from_modules(
            &learner.critic,
            &learner.target,
            learner.cfg.batch_size,
        );
        f.load_state(&bytes)
            .map_err(|e| LearnerError::ckpt(&p, e))?;
        learner.fused = Some(f);
    }
    if learner.cql.is_some() {
        let p = dir.join(CQL_STATE);
        let text = std::fs::read_to_string(&p)
            .map_err(|e| LearnerError::ckpt(dir, format!("{CQL_STATE}: {e}")))?;
        learner.cql = Some(serde_json::from_str(&text).map_err(|e| LearnerError::ckpt(&p, e))?);
    }
    learner.extra.load(dir)?;
    let sp = dir.join("state.json");
    let text = std::fs::read_to_string(&sp).map_err(|e| LearnerError::io(&sp, e))?;
    serde_json::from_str(&text).map_err(|e| LearnerError::ckpt(&sp, e))
}

/// π of a checkpoint as plain numbers, for evaluation: builds the policy module of `cfg`'s
/// shape on the CPU and loads `actor.bpk` (every checkpoint keeps it).
pub fn load_policy(
    dir: &Path,
    cfg: &crate::TrainConfig,
    obs_dim: usize,
    act_dim: usize,
) -> Result<crate::algo::PolicyExport, LearnerError> {
    let device = burn::prelude::Device::flex();
    let p = crate::models::GaussianPolicy::init(cfg, obs_dim, act_dim, 0, &device)
        .try_load_file(dir.join("actor.bpk"))
        .map_err(|e| LearnerError::ckpt(dir, e))?;
    Ok(crate::algo::export(&p))
}
