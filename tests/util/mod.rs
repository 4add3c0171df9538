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
