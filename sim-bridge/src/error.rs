//! The one error type of the bridge. Every variant says what went wrong and, where it can,
//! what to do about it.

use std::path::PathBuf;
use std::time::Duration;

/// Errors of the sim bridge.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("invalid pool configuration: {0}")]
    Config(String),

    #[error(
        "could not start the Python interpreter `{}`: {source}.\n\
         Set ANNEAL_PYTHON to a Python that has python-sim installed \
         (./scripts/setup creates .venv with it)",
        python.display()
    )]
    PythonNotFound {
        python: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error(
        "sidecar {worker} exited ({status}) before it was ready{hint}\n--- last stderr lines of sidecar {worker} ---\n{stderr}"
    )]
    StartFailed {
        worker: usize,
        status: String,
        hint: String,
        stderr: String,
    },

    #[error(
        "sidecar {worker} was not ready within {timeout:?}\n--- last stderr lines of sidecar {worker} ---\n{stderr}"
    )]
    StartTimeout {
        worker: usize,
        timeout: Duration,
        stderr: String,
    },

    #[error(
        "sidecar {worker} (pid {pid}) died ({status}) during {op}\n--- last stderr lines of sidecar {worker} ---\n{stderr}"
    )]
    Died {
        worker: usize,
        pid: u32,
        op: &'static str,
        status: String,
        stderr: String,
    },

    #[error(
        "sidecar {worker} (pid {pid}) did not answer {op} within {timeout:?}; it is stuck or too slow \
         (if the env is legitimately this slow, raise the limit: ANNEAL_REPLY_TIMEOUT=SECONDS)\n--- last stderr lines of sidecar {worker} ---\n{stderr}"
    )]
    Timeout {
        worker: usize,
        pid: u32,
        op: &'static str,
        timeout: Duration,
        stderr: String,
    },

    #[error("sidecar {worker} refused {op}: {code_name} (code {code}): {message}")]
    Remote {
        worker: usize,
        op: &'static str,
        code: u32,
        code_name: &'static str,
        message: String,
    },

    #[error("protocol error with sidecar {worker}: {message}")]
    Protocol { worker: usize, message: String },

    #[error("iceoryx2 error ({context}): {message}")]
    Ipc { context: String, message: String },

    #[error("bad action: {0}")]
    BadAction(String),

    #[error(
        "non-finite action {value} for env {env} (element {element}): the policy's output is \
         NaN or infinite (diverged weights, or a non-finite observation), so it is not sent"
    )]
    NonFiniteAction {
        env: usize,
        element: usize,
        value: f32,
    },

    #[error("discrete action {value} for env {env} is out of range {start}..{end}")]
    ActionOutOfRange {
        env: usize,
        value: i64,
        start: i64,
        end: i64,
    },

    #[error("bad reset: {0}")]
    BadReset(String),

    #[error("the pool is closed{0}")]
    Closed(String),
}

impl BridgeError {
    pub(crate) fn ipc(context: impl Into<String>, e: impl std::fmt::Debug) -> Self {
        BridgeError::Ipc {
            context: context.into(),
            message: format!("{e:?}"),
        }
    }
}

pub type Result<T, E = BridgeError> = std::result::Result<T, E>;
