//! Sidecar processes: spawning, readiness, stderr capture, liveness, reaping and Ctrl-C.
//!
//! Process supervision runs on one small tokio runtime shared by every pool in the process
//! (stdout / stderr readers, the Ctrl-C watcher). The hot path (requests and replies) never
//! touches it: it only asks [`Sidecar::exit_status`], a non-blocking `waitpid`.

use crate::error::{BridgeError, Result};
use std::collections::{HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader};

/// Lines of a sidecar's stderr kept for error messages.
const STDERR_TAIL: usize = 30;
/// The line a sidecar prints on stdout once its services exist (PROTOCOL.md, "Transport").
pub const READY_LINE: &str = "ANNEAL-SIM READY";

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("sim-bridge-supervisor")
            .enable_all()
            .build()
            .expect("sim-bridge could not start its supervision runtime")
    })
}

/// Pids of every sidecar this process has started and not yet reaped.
fn live_pids() -> &'static Mutex<HashSet<u32>> {
    static LIVE: OnceLock<Mutex<HashSet<u32>>> = OnceLock::new();
    LIVE.get_or_init(|| Mutex::new(HashSet::new()))
}

/// Installs a Ctrl-C (SIGINT) handler that kills and reaps every sidecar of this process, then
/// exits with status 130. Call it once from a binary; libraries and tests should not.
///
/// Sidecars run in their own process group, so a terminal's Ctrl-C reaches only this
/// process, which then stops them in order instead of leaving Python tracebacks behind.
pub fn install_ctrlc_handler() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        runtime().spawn(async {
            if tokio::signal::ctrl_c().await.is_ok() {
                let pids: Vec<u32> = live_pids().lock().unwrap().drain().collect();
                for &pid in &pids {
                    // SAFETY: plain syscalls on pids we spawned and have not reaped.
                    unsafe {
                        libc::kill(pid as i32, libc::SIGKILL);
                    }
                }
                for &pid in &pids {
                    let mut status = 0;
                    unsafe {
                        libc::waitpid(pid as i32, &mut status, 0);
                    }
                }
                eprintln!("interrupted: stopped {} sidecar(s)", pids.len());
                std::process::exit(130);
            }
        });
    });
}

/// The source tree this crate was built from (the repository root), where `./scripts/setup`
/// made `.venv`; an installed binary (`cargo install --path crates/cli`) still finds its
/// sidecar there while the clone exists.
pub fn build_root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("sim-bridge lives inside the repository")
}

/// The Python interpreter used when `PoolConfig::python` is not set: `$ANNEAL_PYTHON`, else the
/// first `.venv/bin/python` found walking up from the current directory or from this
/// executable, else the `.venv` of the repository it was built from ([`build_root`]), else
/// `python3` from `PATH`.
pub fn default_python() -> PathBuf {
    if let Some(p) = std::env::var_os("ANNEAL_PYTHON") {
        return PathBuf::from(p);
    }
    let find_up = |start: &Path| -> Option<PathBuf> {
        start
            .ancestors()
            .map(|d| d.join(".venv/bin/python"))
            .find(|p| p.exists())
    };
    if let Some(p) = std::env::current_dir().ok().and_then(|d| find_up(&d)) {
        return p;
    }
    if let Some(p) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().and_then(find_up))
    {
        return p;
    }
    let built = build_root().join(".venv/bin/python");
    if built.exists() {
        return built;
    }
    PathBuf::from("python3")
}

/// What a sidecar is started with.
pub(crate) struct Launch<'a> {
    pub worker: usize,
    pub python: &'a Path,
    pub service: &'a str,
    pub env_id: &'a str,
    pub num_envs: usize,
    pub seed: u64,
    pub env_kwargs: Option<&'a str>,
    pub imports: &'a [String],
    pub spin_us: u32,
    pub allow_nonfinite: bool,
    pub engine: crate::pool::Engine,
    pub ignore_reset_seeds: bool,
    /// EnvPool's threads (`--engine-threads`), only with the envpool engine.
    pub engine_threads: Option<usize>,
}

/// One running sidecar process.
pub(crate) struct Sidecar {
    pub worker: usize,
    pub pid: u32,
    child: tokio::process::Child,
    stderr: Arc<Mutex<VecDeque<String>>>,
    stderr_closed: Arc<AtomicBool>,
    ready: mpsc::Receiver<()>,
    status: Option<ExitStatus>,
}

impl Sidecar {
    pub fn spawn(l: &Launch<'_>, extra_env: &[(String, String)]) -> Result<Sidecar> {
        let mut cmd = tokio::process::Command::new(l.python);
        cmd.args(["-u", "-m", "anneal_sim", "serve", "--service", l.service])
            .args(["--env", l.env_id])
            .args(["--num-envs", &l.num_envs.to_string()])
            .args(["--seed", &l.seed.to_string()])
            .args(["--spin-us", &l.spin_us.to_string()]);
        if let Some(kw) = l.env_kwargs {
            cmd.args(["--env-kwargs", kw]);
        }
        for m in l.imports {
            cmd.args(["--import", m]);
        }
        if l.allow_nonfinite {
            cmd.arg("--allow-nonfinite");
        }
        // Only a non-default engine is named, so a sidecar of an older python-sim still starts.
        if l.engine != crate::pool::Engine::Gymnasium {
            cmd.args(["--engine", l.engine.name()]);
        }
        if l.ignore_reset_seeds {
            cmd.arg("--ignore-reset-seeds");
        }
        if let Some(t) = l.engine_threads {
            cmd.args(["--engine-threads", &t.to_string()]);
        }
        cmd.envs(extra_env.iter().map(|(k, v)| (k, v)));
        // stdin stays open for the sidecar's whole life: EOF tells it that we are gone.
        cmd.stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .kill_on_drop(true)
            .process_group(0);

        let _enter = runtime().enter();
        let mut child = cmd.spawn().map_err(|source| BridgeError::PythonNotFound {
            python: l.python.to_path_buf(),
            source,
        })?;
        let pid = child.id().unwrap_or(0);
        live_pids().lock().unwrap().insert(pid);

        let (ready_tx, ready) = mpsc::channel();
        let stdout = child.stdout.take().expect("stdout is piped");
        let worker = l.worker;
        runtime().spawn(async move {
            let mut lines = BufReader::new(stdout).lines();
            while let Ok(Some(line)) = lines.next_line().await {
                if line.trim() == READY_LINE {
                    let _ = ready_tx.send(());
                } else {
                    tracing::debug!(worker, "sidecar stdout: {line}");
                }
            }
        });
        let stderr = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_TAIL)));
        let stderr_closed = Arc::new(AtomicBool::new(false));
        let (tail, closed) = (stderr.clone(), stderr_closed.clone());
        let pipe = child.stderr.take().expect("stderr is piped");
        runtime().spawn(async move {
            let mut lines = BufReader::new(pipe).lines();
            while let Ok(Some(line)) = lines.next_line().await {
                tracing::debug!(worker, "sidecar stderr: {line}");
                let mut t = tail.lock().unwrap();
                if t.len() == STDERR_TAIL {
                    t.pop_front();
                }
                t.push_back(line);
            }
            closed.store(true, Ordering::Release);
        });
        Ok(Sidecar {
            worker,
            pid,
            child,
            stderr,
            stderr_closed,
            ready,
            status: None,
        })
    }

    /// Waits for the READY line, failing early if the process exits.
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            match self.ready.recv_timeout(Duration::from_millis(20)) {
                Ok(()) => return Ok(()),
                Err(mpsc::RecvTimeoutError::Disconnected)
                | Err(mpsc::RecvTimeoutError::Timeout) => {}
            }
            if let Some(status) = self.exit_status() {
                let stderr = self.stderr_tail();
                return Err(BridgeError::StartFailed {
                    worker: self.worker,
                    status,
                    hint: start_hint(&stderr),
                    stderr,
                });
            }
            if Instant::now() >= deadline {
                return Err(BridgeError::StartTimeout {
                    worker: self.worker,
                    timeout,
                    stderr: self.stderr_tail(),
                });
            }
        }
    }

    /// `Some(description)` once the process has exited (it is then reaped), else `None`.
    pub fn exit_status(&mut self) -> Option<String> {
        if self.status.is_none() {
            if let Ok(Some(s)) = self.child.try_wait() {
                self.status = Some(s);
                live_pids().lock().unwrap().remove(&self.pid);
            }
        }
        self.status.map(describe_status)
    }

    /// The last lines the sidecar wrote to stderr. If the process has exited, waits briefly
    /// for the reader to drain the pipe so the final error line is not missed.
    pub fn stderr_tail(&self) -> String {
        if self.status.is_some() {
            let until = Instant::now() + Duration::from_millis(500);
            while !self.stderr_closed.load(Ordering::Acquire) && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        let t = self.stderr.lock().unwrap();
        if t.is_empty() {
            "(nothing)".to_string()
        } else {
            t.iter().cloned().collect::<Vec<_>>().join("\n")
        }
    }

    /// Waits up to `grace` for the process to exit by itself, then kills it; always reaps.
    pub fn stop(&mut self, grace: Duration) {
        let deadline = Instant::now() + grace;
        while self.exit_status().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(2));
        }
        if self.exit_status().is_none() {
            let _ = self.child.start_kill();
            let deadline = Instant::now() + Duration::from_secs(5);
            while self.exit_status().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }
}

impl Drop for Sidecar {
    fn drop(&mut self) {
        self.stop(Duration::ZERO);
    }
}

fn describe_status(s: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit status {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}"),
        _ => "unknown status".to_string(),
    }
}

fn start_hint(stderr: &str) -> String {
    if stderr.contains("No module named anneal_sim")
        || stderr.contains("No module named 'anneal_sim'")
    {
        "; this Python does not have python-sim installed: run `pip install -e python-sim` with it, \
         or set ANNEAL_PYTHON to the project's .venv/bin/python (./scripts/setup makes it)"
            .to_string()
    } else if let Some(line) = stderr.lines().rev().find(|l| l.starts_with("error:")) {
        format!(": {}", line.trim_start_matches("error:").trim())
    } else {
        String::new()
    }
}
