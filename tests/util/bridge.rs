//! Shared helpers of the bridge's integration tests. Every test runs real sidecar processes
//! with the Python that `sim_bridge::default_python()` finds (`$ANNEAL_PYTHON` or `.venv`).

#![allow(dead_code)]

use sim_bridge::{ObsBuf, PoolConfig, VecEnv};
use std::path::PathBuf;
use std::process::Command;

pub fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// A pool config for `env_id` whose sidecars can import the test fixtures.
pub fn config(env_id: &str) -> PoolConfig {
    let mut cfg = PoolConfig::new(env_id);
    cfg.extra_env
        .push(("PYTHONPATH".into(), fixtures_dir().display().to_string()));
    cfg
}

pub fn start(cfg: PoolConfig) -> VecEnv {
    match VecEnv::start(cfg) {
        Ok(p) => p,
        Err(e) => panic!("pool failed to start: {e}"),
    }
}

/// One step of a recorded trajectory: (obs after the step, reward, terminated, truncated,
/// first obs of the next episode if this one ended). Observations as raw bytes.
pub type Step = (Vec<u8>, f64, bool, bool, Option<Vec<u8>>);

/// One env's trajectory as recorded through the bridge or in-process.
#[derive(Debug, Default, PartialEq)]
pub struct Trajectory {
    pub first_obs: Vec<u8>,
    pub steps: Vec<Step>,
}

/// Bytes of env `g`'s row of `obs` (f32 little-endian or u8), for exact comparisons.
pub fn row_bytes(obs: &ObsBuf, g: usize, obs_len: usize) -> Vec<u8> {
    match obs {
        ObsBuf::F32(v) => v[g * obs_len..(g + 1) * obs_len]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect(),
        ObsBuf::U8(v) => v[g * obs_len..(g + 1) * obs_len].to_vec(),
    }
}

/// Runs `python -m anneal_sim.replay` (the env stepped in-process by gymnasium) and parses it.
pub fn replay_in_process(
    env_id: &str,
    kwargs: &str,
    seed: u64,
    actions_raw: &[u8],
    obs_bytes: usize,
    steps: usize,
) -> Trajectory {
    let dir = std::env::temp_dir().join(format!("anneal-replay-{}-{seed}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (act_path, out_path) = (dir.join("actions.bin"), dir.join("out.bin"));
    std::fs::write(&act_path, actions_raw).unwrap();
    let status = Command::new(sim_bridge::default_python())
        .args([
            "-m",
            "anneal_sim.replay",
            "--env",
            env_id,
            "--seed",
            &seed.to_string(),
        ])
        .args(["--env-kwargs", kwargs])
        .arg("--actions")
        .arg(&act_path)
        .arg("--out")
        .arg(&out_path)
        .status()
        .expect("could not run python");
    assert!(status.success(), "replay failed: {status}");
    let raw = std::fs::read(&out_path).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    let mut at = 0;
    let mut take = |n: usize| {
        let s = raw[at..at + n].to_vec();
        at += n;
        s
    };
    let mut t = Trajectory {
        first_obs: take(obs_bytes),
        steps: vec![],
    };
    for _ in 0..steps {
        let obs = take(obs_bytes);
        let r = f64::from_le_bytes(take(8).try_into().unwrap());
        let flags = take(2);
        let (term, trunc) = (flags[0] == 1, flags[1] == 1);
        let reset = (term || trunc).then(|| take(obs_bytes));
        t.steps.push((obs, r, term, trunc, reset));
    }
    assert_eq!(at, raw.len(), "replay wrote more than expected");
    t
}

/// True while a process with this pid exists (and is not a reaped zombie).
pub fn pid_exists(pid: u32) -> bool {
    unsafe { libc::kill(pid as i32, 0) == 0 }
}
