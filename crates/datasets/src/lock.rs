//! Exclusive locks on what one command writes (a run directory, a dataset being written) and
//! the clean-up of temporary files that dead writers left behind.
//!
//! A lock is an OS advisory lock (`flock`) on a small file, held for the lock's life and
//! released by the OS when the process dies, however it dies; the file records who holds it
//! (pid, command, start time) so a refused command can say so.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// An exclusive lock held until dropped (or the process ends).
#[derive(Debug)]
pub struct Lock {
    _file: File,
    path: PathBuf,
    /// Remove the lock file on drop (a dataset's, beside the file it guards).
    remove: bool,
}

/// Why a lock could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{what} is in use by another anneal command ({holder}); wait for it to end or choose another path")]
    Held { what: String, holder: String },
    #[error("{}: cannot create the lock file: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl Lock {
    /// Takes the lock on `file` (created if missing) for `what` (named in the error when
    /// another process holds it); `remove` deletes the file when the lock is dropped.
    pub fn acquire(file: &Path, what: &str, remove: bool) -> Result<Lock, LockError> {
        let io = |source| LockError::Io {
            path: file.to_path_buf(),
            source,
        };
        let mut f = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(file)
            .map_err(io)?;
        match f.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = f.read_to_string(&mut holder);
                let holder = holder.trim().replace('\n', ", ");
                return Err(LockError::Held {
                    what: what.to_string(),
                    holder: if holder.is_empty() {
                        "a process that has not written its name yet".into()
                    } else {
                        holder
                    },
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let cmd: Vec<String> = std::env::args().collect();
        let me = format!(
            "pid {}\n`{}`\nsince unix time {since}\n",
            std::process::id(),
            cmd.join(" ")
        );
        (|| -> std::io::Result<()> {
            f.set_len(0)?;
            f.seek(SeekFrom::Start(0))?;
            f.write_all(me.as_bytes())?;
            f.flush()
        })()
        .map_err(io)?;
        Ok(Lock {
            _file: f,
            path: file.to_path_buf(),
            remove,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        if self.remove {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// The lock of a run directory: `DIR/.lock`, kept in place (the directory lives on).
pub fn lock_run_dir(dir: &Path) -> Result<Lock, LockError> {
    Lock::acquire(
        &dir.join(".lock"),
        &format!("run directory {}", dir.display()),
        false,
    )
}

/// The lock of a file being written: `.NAME.lock` beside it, removed when done.
pub fn lock_output_file(path: &Path) -> Result<Lock, LockError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Lock::acquire(
        &dir.join(format!(".{name}.lock")),
        &path.display().to_string(),
        true,
    )
}

/// Whether process `pid` exists (Linux: `/proc/PID`).
fn alive(pid: u32) -> bool {
    pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists()
}

/// Removes the temporary files and directories (`.NAME.tmp-PID`, as `atomic_write_with` and
/// `write_dir_atomically` name them) in `dir` whose writer is dead; returns how many. Errors
/// are ignored: a leftover that cannot be removed stays.
pub fn remove_stale_temps(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut n = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix('.')
            .and_then(|s| s.rsplit_once(".tmp-"))
            .and_then(|(_, pid)| pid.parse::<u32>().ok())
        else {
            continue;
        };
        if alive(pid) {
            continue;
        }
        let p = e.path();
        let gone = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        if gone.is_ok() {
            tracing::info!(path = %p.display(), "removed a dead writer's temporary file");
            n += 1;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh directory for one test, removed when dropped (the crate avoids the `tempfile`
    /// dev-dependency: its features would make `cargo test --release` rebuild shared crates).
    struct Scratch(std::path::PathBuf);
    impl Scratch {
        fn new(name: &str) -> Self {
            let d = std::env::temp_dir().join(format!("anneal-unit-{name}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&d);
            std::fs::create_dir_all(&d).unwrap();
            Scratch(d)
        }
        fn path(&self) -> &std::path::Path {
            &self.0
        }
    }
    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn a_second_lock_is_refused_with_the_holder_and_freed_on_drop() {
        let dir = Scratch::new("datasets-1");
        let a = lock_run_dir(dir.path()).unwrap();
        let err = lock_run_dir(dir.path()).unwrap_err().to_string();
        assert!(err.contains("in use by another anneal command"), "{err}");
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "{err}"
        );
        drop(a);
        lock_run_dir(dir.path()).unwrap();
        let f = dir.path().join("d.anneal");
        let l = lock_output_file(&f).unwrap();
        assert!(dir.path().join(".d.anneal.lock").exists());
        drop(l);
        assert!(!dir.path().join(".d.anneal.lock").exists());
    }

    #[test]
    fn stale_temps_of_dead_writers_are_removed_live_ones_kept() {
        let dir = Scratch::new("datasets-2");
        // pid 4194305 is above Linux's pid_max (2^22): never alive.
        std::fs::write(dir.path().join(".d.anneal.tmp-4194305"), b"x").unwrap();
        std::fs::create_dir(dir.path().join(".u0000000400.tmp-4194305")).unwrap();
        let mine = format!(".d.anneal.tmp-{}", std::process::id());
        std::fs::write(dir.path().join(&mine), b"x").unwrap();
        std::fs::write(dir.path().join("keep.tmp-1"), b"x").unwrap();
        assert_eq!(remove_stale_temps(dir.path()), 2);
        assert!(dir.path().join(&mine).exists() && dir.path().join("keep.tmp-1").exists());
    }
}
