//! Checkpoints: the algorithm's own files (`crate::algorithm::Algorithm::save`: burn records
//! (burnpack files) of its networks and optimisers, its learned scalars), the loop's own state
//! (`state.json`) and a small manifest (`manifest.json`: update, τ, var ratio, config hash).
//!
//! Written atomically: everything goes to a hidden temporary directory that is renamed into
//! place once complete, so `checkpoints/` never holds a partial checkpoint. Every checkpoint
//! directory ends with `SHA256SUMS` (`anneal_datasets::sums`), checked before anything is
//! loaded from it; parameter ids are stable (`crate::models::stable_ids`) and optimiser
//! states are written in name order, so the same run writes the same bytes twice. Older checkpoints
//! keep what their algorithm acts with (`Algorithm::acting_files`: π and β; BCQ's VAE,
//! perturbation model, first critic and β) and their manifest; their training state is pruned
//! once a newer full checkpoint exists, so a million-update run holds one resumable checkpoint plus the policies
//! of every τ change and every periodic checkpoint (the learning curves of `anneal eval --run`,
//! for the baselines as well, whose τ never changes).

use crate::algorithm::Algorithm;
use crate::monitor::VarianceMonitor;
pub use crate::parts::save_optimizer;
use crate::parts::{read_json, write_json};
use crate::LearnerError;
use anneal_datasets::sums;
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
    /// The convergence gate of behavior cloning, when the run uses one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<crate::monitor::BcGate>,
}

pub fn dir_name(update: u64) -> String {
    format!("u{update:010}")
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
    // A failed write (a full disk) removes its temporary directory: nothing holds the space.
    let fail = |e: E| -> E {
        let _ = std::fs::remove_dir_all(&tmp);
        e
    };
    std::fs::create_dir_all(&tmp).map_err(|e| fail(LearnerError::io(&tmp, e).into()))?;
    write(&tmp).map_err(fail)?;
    sums::write_all(&tmp).map_err(|e| fail(LearnerError::ckpt(dst, e).into()))?;
    replace_dir(&tmp, dst).map_err(|e| fail(LearnerError::io(dst, e).into()))?;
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

/// Writes a full checkpoint of `alg` into `root/u<update>/`, atomically; replaces one
/// already there.
pub fn save(
    root: &Path,
    alg: &dyn Algorithm,
    manifest: &Manifest,
    state: &LoopState,
) -> Result<PathBuf, LearnerError> {
    let dst = root.join(dir_name(manifest.update));
    write_dir_atomically(&dst, |tmp| {
        alg.save(tmp)?;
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
/// behavior cloning (kept whole, so other runs can fork from it): each keeps only `acting`
/// (the files its algorithm acts with, `Algorithm::acting_files`) and its manifest.
pub fn prune(root: &Path, acting: &[&str]) -> Result<(), LearnerError> {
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
        let drop = |f: &str| f != "manifest.json" && !acting.contains(&f);
        rewrite_without(p, &drop, &[("manifest.json", manifest.into_bytes())])?;
    }
    Ok(())
}

/// Loads a full checkpoint into `alg` (its networks, optimiser states and scalars) and
/// returns the loop's state.
pub fn load(dir: &Path, alg: &mut dyn Algorithm) -> Result<LoopState, LearnerError> {
    verify(dir)?;
    if !dir.join("state.json").exists() {
        return Err(LearnerError::ckpt(
            dir,
            "state.json is missing: not a resumable checkpoint",
        ));
    }
    alg.load(dir)?;
    read_json(dir, "state.json")
}

/// π of a checkpoint as plain numbers, for evaluation: builds the policy module of `cfg`'s
/// shape on the CPU and loads `actor.bpk` (every checkpoint of an algorithm with π keeps it).
pub fn load_policy(
    dir: &Path,
    cfg: &crate::TrainConfig,
    obs_dim: usize,
    act_dim: usize,
) -> Result<crate::models::PolicyExport, LearnerError> {
    verify(dir)?;
    let device = burn::prelude::Device::flex();
    let p = crate::models::GaussianPolicy::init(cfg, obs_dim, act_dim, 0, &device)
        .try_load_file(dir.join("actor.bpk"))
        .map_err(|e| LearnerError::ckpt(dir, e))?;
    Ok(crate::models::PolicyExport {
        tanh: cfg.bc_objective == crate::BcObjective::Mse,
        ..crate::models::export(&p)
    })
}
