//! Checkpoints: burn records (burnpack files) of π, β, the critics, the target critics and the
//! three optimisers, the loop's own state (`state.json`) and a small manifest
//! (`manifest.json`: update, τ, var ratio, config hash).
//!
//! Written atomically: everything goes to a hidden temporary directory that is renamed into
//! place once complete, so `checkpoints/` never holds a partial checkpoint. Every checkpoint
//! directory ends with `SHA256SUMS` (`anneal_datasets::sums`), checked before anything is
//! loaded from it; parameter ids are stable (`crate::models::stable_ids`) and optimiser
//! states are written in name order, so the same run writes the same bytes twice. Older checkpoints
//! keep their policy (π and β) and manifest; their training state is pruned once a newer full
//! checkpoint exists, so a million-update run holds one resumable checkpoint plus the policies
//! of every τ change and every periodic checkpoint (the learning curves of `anneal eval --run`,
//! for the baselines as well, whose τ never changes).

use crate::algo::Learner;
use crate::monitor::VarianceMonitor;
use crate::LearnerError;
use anneal_datasets::sums;
use burn::module::Module;
use burn::optim::ModuleOptimizer;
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
    /// The convergence gate of behavior cloning, when the run uses one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<crate::monitor::BcGate>,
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
    sums::write_all(&tmp).map_err(|e| LearnerError::ckpt(dst, e))?;
    replace_dir(&tmp, dst).map_err(|e| LearnerError::io(dst, e))?;
    if let Ok(d) = std::fs::File::open(&parent) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Moves the complete directory `tmp` to `dst`. A `dst` already there is swapped with `tmp` in
/// one step (Linux `renameat2(RENAME_EXCHANGE)`), so no moment exists without a `dst`, and
/// the old one, now at `tmp`, is removed (a kill before that leaves a dead writer's temporary
/// directory, removed by the next write). Elsewhere, and on filesystems without the exchange,
/// the old one is removed first.
fn replace_dir(tmp: &Path, dst: &Path) -> std::io::Result<()> {
    if !dst.exists() {
        return std::fs::rename(tmp, dst);
    }
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::ffi::OsStrExt;
        let c = |p: &Path| {
            std::ffi::CString::new(p.as_os_str().as_bytes())
                .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
        };
        let (a, b) = (c(tmp)?, c(dst)?);
        // SAFETY: two valid NUL-terminated paths; the call only renames.
        let r = unsafe {
            libc::renameat2(
                libc::AT_FDCWD,
                a.as_ptr(),
                libc::AT_FDCWD,
                b.as_ptr(),
                libc::RENAME_EXCHANGE,
            )
        };
        if r == 0 {
            return std::fs::remove_dir_all(tmp);
        }
        let e = std::io::Error::last_os_error();
        if !matches!(e.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOSYS)) {
            return Err(e);
        }
    }
    std::fs::remove_dir_all(dst)?;
    std::fs::rename(tmp, dst)
}

/// Checks the checkpoint directory `dir` against its `SHA256SUMS` before anything is read
/// from it: every file listed, none changed, none added. A checkpoint written before anneal
/// kept checksums has none; it is read with a warning.
pub fn verify(dir: &Path) -> Result<(), LearnerError> {
    match sums::verify(dir, None, true) {
        Ok(sums::Verified::Ok) => Ok(()),
        Ok(sums::Verified::NoSums) => {
            tracing::warn!(
                "{}: no {} (written by an older anneal): its files cannot be checked",
                dir.display(),
                sums::FILE
            );
            Ok(())
        }
        Err(e) => Err(LearnerError::ckpt(dir, e)),
    }
}

/// Writes an optimiser's state to `path` with its tensors in name order: burn keeps the
/// states in a hash map whose order changes from process to process, which would make the
/// same state a different file each time.
pub fn save_optimizer(opt: &ModuleOptimizer, path: &Path) -> Result<(), burn::store::RecordError> {
    let reader = burn_pack::Reader::from_bytes(opt.into_bytes()?)?;
    let (metadata, scalars) = (reader.metadata().clone(), reader.scalars().clone());
    let mut w = burn_pack::Writer::new(reader.into_tensors()?);
    for (k, v) in &metadata {
        w = w.with_metadata(k, v);
    }
    for (k, v) in &scalars {
        w = w.with_scalar(k, *v);
    }
    w.write_to_file(path)?;
    Ok(())
}

/// Rewrites the checkpoint directory `dir` without the files `drop` names, atomically (a
/// pruned copy replaces it, with its own `SHA256SUMS`), and with `replace`'s files written
/// over the kept ones. The kept files are checked first, so a damaged file is never given a
/// fresh checksum. Does nothing when there is nothing to drop or replace.
pub fn rewrite_without(
    dir: &Path,
    drop: &dyn Fn(&str) -> bool,
    replace: &[(&str, Vec<u8>)],
) -> Result<(), LearnerError> {
    let names = sums::covered_files(dir).map_err(|e| LearnerError::io(dir, e))?;
    let kept: Vec<&str> = names
        .iter()
        .map(String::as_str)
        .filter(|n| !drop(n))
        .collect();
    if kept.len() == names.len() && replace.is_empty() {
        return Ok(());
    }
    if sums::verify(dir, Some(&kept), false).map_err(|e| LearnerError::ckpt(dir, e))?
        == sums::Verified::NoSums
    {
        tracing::warn!("{}: no {}: pruned unchecked", dir.display(), sums::FILE);
    }
    write_dir_atomically(dir, |tmp| -> Result<(), LearnerError> {
        for n in &kept {
            std::fs::copy(dir.join(n), tmp.join(n))
                .map_err(|e| LearnerError::io(&dir.join(n), e))?;
        }
        for (n, bytes) in replace {
            let p = tmp.join(n);
            std::fs::write(&p, bytes).map_err(|e| LearnerError::io(&p, e))?;
        }
        Ok(())
    })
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
        save_optimizer(&learner.actor_opt, &tmp.join("actor-opt.bpk")).map_err(err)?;
        save_optimizer(&learner.behavior_opt, &tmp.join("behavior-opt.bpk")).map_err(err)?;
        save_optimizer(&learner.critic_opt, &tmp.join("critic-opt.bpk")).map_err(err)?;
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

/// Whether `m` is the checkpoint at the end of behavior cloning (the policy trained with
/// τ = ∞, the next update regularised): a run forks there (`RunOptions::from`).
pub fn is_end_of_cloning(m: &Manifest) -> bool {
    m.kind == Kind::TauChange && m.tau_trained.is_none() && m.tau_next.is_some()
}

/// Drops the training state of every checkpoint but the newest resumable one and the end of
/// behavior cloning (kept whole, so other runs can fork from it).
pub fn prune(root: &Path) -> Result<(), LearnerError> {
    let all = list(root)?;
    let Some(newest) = all.iter().rposition(|(_, m)| m.resumable) else {
        return Ok(());
    };
    for (i, (p, m)) in all.iter().enumerate() {
        if i == newest || !m.resumable || is_end_of_cloning(m) {
            continue;
        }
        let mut m2 = m.clone();
        m2.resumable = false;
        let manifest = serde_json::to_string_pretty(&m2).expect("serialises");
        // BCQ acts through its first critic: its checkpoints keep the critics.
        let keep_critic = m.algo == crate::Algo::Bcq.name();
        let drop = |f: &str| {
            (STATE_FILES.contains(&f)
                && f != "manifest.json"
                && !(keep_critic && f == "critic.bpk"))
                || crate::baselines::EXTRA_STATE_FILES.contains(&f)
                || f == FUSED_STATE
                || f == CQL_STATE
        };
        rewrite_without(p, &drop, &[("manifest.json", manifest.into_bytes())])?;
    }
    Ok(())
}

/// Loads the weights, optimiser states and loop state of a full checkpoint into `learner`.
pub fn load(dir: &Path, learner: &mut Learner) -> Result<LoopState, LearnerError> {
    verify(dir)?;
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
    verify(dir)?;
    let device = burn::prelude::Device::flex();
    let p = crate::models::GaussianPolicy::init(cfg, obs_dim, act_dim, 0, &device)
        .try_load_file(dir.join("actor.bpk"))
        .map_err(|e| LearnerError::ckpt(dir, e))?;
    Ok(crate::algo::export(&p))
}
