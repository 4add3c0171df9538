//! # anneal-datasets
//!
//! Logged transitions for batch RL and the policies that make them: linear (affine) expert and
//! behavior policies, Augmented Random Search to train the experts, collection of datasets
//! through the sim bridge, the in-memory dataset (structure of arrays), the versioned
//! on-disk format, mini-batch sampling, and D4RL / Minari interchange.
//!
//! Not for: learning from the data (that is `anneal-learners`) or evaluating learned policies
//! (`anneal-evaluators`).

pub mod ars;
pub mod collect;
pub mod format;
pub mod frames;
pub mod interchange;
pub mod lock;
pub mod machine;
pub mod policy;
pub mod ppo;
pub mod rollout;
pub mod sample;
pub mod sums;

pub use format::{Dataset, EpisodeInfo, FormatError, Metadata};
pub use sample::{Batch, Sampler};

use std::path::{Path, PathBuf};

/// Errors of this crate. Each says what went wrong and where.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Bridge(#[from] sim_bridge::BridgeError),
    #[error("policy: {0}")]
    Policy(String),
    #[error("configuration: {0}")]
    Config(String),
    #[error("unsupported: {0}")]
    Unsupported(String),
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("data: {0}")]
    Data(String),
}

impl DatasetError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        DatasetError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Bytes as lowercase hex (how every hash anneal records is written).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, fsync, rename.
/// A crash midway leaves either the old file or none, never a partial one under `path`.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    atomic_write_with(path, |f| {
        use std::io::Write;
        f.write_all(bytes)
    })
}

/// [`atomic_write`] with a writer callback, for large files written in pieces.
pub fn atomic_write_with(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<(), DatasetError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
    lock::remove_stale_temps(&dir);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| -> std::io::Result<()> {
        let f = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
        write(&mut w)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(DatasetError::io(path, e));
    }
    Ok(())
}

/// The bytes free for an unprivileged writer on the filesystem of `dir` (its nearest existing
/// ancestor); None where it cannot be read: checks are then skipped, and a full disk fails the
/// write with its own error.
pub fn available_disk(dir: &Path) -> Option<u64> {
    let dir = dir
        .ancestors()
        .find(|d| d.exists() && !d.as_os_str().is_empty())?;
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
        // SAFETY: an all-zero statvfs is a valid value of that plain C struct.
        let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
        // SAFETY: `c` is a NUL-terminated path and `st` a valid statvfs to fill.
        if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
            return None;
        }
        Some(st.f_bavail as u64 * st.f_frsize as u64)
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        None
    }
}
