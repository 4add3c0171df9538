//! Helpers shared by the integration tests: the repository, the `anneal` binary and its
//! Python, and the fixtures of each area (the bridge's test envs, a synthetic dataset, the
//! learners' toy task).

#![allow(dead_code)]

pub mod bridge;
pub mod datasets;
pub mod learners;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository's root (configs/, scripts/, assets/ and .venv live there).
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// Sets `ANNEAL_PYTHON` to the Python the tests use (`sim_bridge::default_python()`:
/// `$ANNEAL_PYTHON`, else the repository's `.venv`) for a command that starts sidecars.
pub fn with_python(c: &mut Command) -> &mut Command {
    c.env("ANNEAL_PYTHON", sim_bridge::default_python())
}

/// The `anneal` binary built with these tests, with the tests' Python.
pub fn anneal() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_anneal"));
    with_python(&mut c);
    c
}

/// Fails the test with the command's stdout and stderr unless it succeeded.
pub fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A fresh directory under the system's temporary directory, removed with its contents when
/// dropped. The tests' own, in place of the `tempfile` crate: as a dev-dependency it enabled
/// features of crates the binary shares (fastrand's `default`, bitflags' `std`), so
/// `cargo test --release` rebuilt burn, gemm and iceoryx2 after `cargo build --release`.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Creates a [`TempDir`]: `anneal-test-<pid>-<n>-<nanos>`, created exclusively, so two
/// tests (or two test processes) never share one.
pub fn tempdir() -> std::io::Result<TempDir> {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    loop {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir =
            std::env::temp_dir().join(format!("anneal-test-{}-{n}-{nanos}", std::process::id()));
        match std::fs::create_dir(&dir) {
            Ok(()) => return Ok(TempDir(dir)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
}
