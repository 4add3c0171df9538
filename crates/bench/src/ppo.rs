//! `anneal bench ppo`: `anneal expert train --algo ppo`'s learner (`anneal_datasets::ppo`)
//! through the bridge against the same PPO configuration in PyTorch
//! (`scripts/peers/bench_ppo_torch.py`, CleanRL's `ppo_continuous_action` with
//! gymnasium's AsyncVectorEnv), in interleaved rounds, same env count, same env steps.
//!
//! Two figures per side: env steps/s over the whole run (rollouts and updates), and the wall
//! time until the mean return of an iteration's training episodes first reaches
//! `target_return` (None where it never does). anneal's periodic evaluation is cut to its
//! minimum (θ_0's and the last, one episode each) so that both sides spend their time on the
//! same work; both clocks start after the envs are up.

use crate::peers::peer_python;
use crate::{machine, median, Output};
use anneal_datasets::ppo::{self, PpoConfig, PpoState};
use anneal_evaluators::table::Table;
use anyhow::{bail, Context, Result};
use serde_json::{json, Value};
use sim_bridge::{PoolConfig, VecEnv};
use std::path::PathBuf;
use std::time::Instant;

/// What `bench ppo` measures (the CLI's `--…` of the same names).
#[derive(Debug, Clone)]
pub struct Options {
    pub env: String,
    pub workers: usize,
    pub envs_per_worker: usize,
    pub rollout_steps: usize,
    pub env_steps: u64,
    pub rounds: usize,
    /// The return whose first crossing is timed.
    pub target_return: f64,
    /// The peer's Python (default: `.venv-peers`).
    pub python: Option<PathBuf>,
    pub json: Option<PathBuf>,
}

/// One side's run: env steps/s, and the curve as (seconds, mean training return).
struct Side {
    steps_per_s: f64,
    curve: Vec<(f64, f64)>,
}

impl Side {
    fn time_to(&self, target: f64) -> Option<f64> {
        self.curve.iter().find(|(_, r)| *r >= target).map(|c| c.0)
    }
}

fn ours(a: &Options, seed: u64) -> Result<Side> {
    let cfg = PpoConfig {
        rollout_steps: a.rollout_steps,
        max_env_steps: a.env_steps,
        eval_every: usize::MAX,
        eval_episodes: 1,
        seed,
        ..PpoConfig::default()
    };
    let mut pool = VecEnv::start(
        PoolConfig::new(&a.env)
            .workers(a.workers)
            .envs_per_worker(a.envs_per_worker)
            .seed(seed),
    )
    .with_context(|| format!("starting {}×{} sidecars", a.workers, a.envs_per_worker))?;
    let mut eval_pool = VecEnv::start(PoolConfig::new(&a.env))?;
    let spec = pool.spec();
    let mut state = PpoState::new(&cfg, spec.obs.len(), spec.action.len());
    let mut curve = Vec::new();
    let t0 = Instant::now();
    ppo::train(&mut state, &mut pool, &mut eval_pool, |_, l| {
        curve.push((t0.elapsed().as_secs_f64(), l.train_return));
        Ok(())
    })?;
    let secs = t0.elapsed().as_secs_f64();
    pool.close()?;
    eval_pool.close()?;
    Ok(Side {
        steps_per_s: state.env_steps as f64 / secs,
        curve,
    })
}

fn peer(a: &Options, seed: u64) -> Result<(Side, Value)> {
    let python = peer_python(a.python.clone());
    let script = crate::peers::repo_root().join("scripts/peers/bench_ppo_torch.py");
    let out = std::process::Command::new(&python)
        .arg(&script)
        .args(["--env", &a.env])
        .args(["--num-envs", &(a.workers * a.envs_per_worker).to_string()])
        .args(["--rollout-steps", &a.rollout_steps.to_string()])
        .args(["--max-env-steps", &a.env_steps.to_string()])
        .args(["--seed", &seed.to_string()])
        .output()
        .with_context(|| format!("running {} {}", python.display(), script.display()))?;
    if !out.status.success() {
        bail!(
            "the PPO peer failed ({}); it needs torch and gymnasium[mujoco] (scripts/peers/install-torch):\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let v = crate::last_json_line(&out.stdout, "the PPO peer")?;
    let curve = v["curve"]
        .as_array()
        .context("the peer's JSON has no curve")?
        .iter()
        .map(|c| {
            (
                c["seconds"].as_f64().unwrap_or(f64::NAN),
                c["train_return"].as_f64().unwrap_or(f64::NAN),
            )
        })
        .collect();
    let side = Side {
        steps_per_s: v["env_steps_per_s"].as_f64().context("env_steps_per_s")?,
        curve,
    };
    Ok((side, v))
}

/// Runs the benchmark: the table to `out`, then the JSON to `a.json`. Returns the JSON.
pub fn run(a: &Options, out: &mut dyn Output) -> Result<Value> {
    let rounds = a.rounds.max(1);
    let (mut us, mut them, mut peer_info) = (vec![], vec![], Value::Null);
    for r in 1..=rounds {
        let seed = r as u64 - 1;
        progress!(
            out,
            "bench ppo: round {r}/{rounds}: anneal, {}×{} envs, {} env steps ...",
            a.workers,
            a.envs_per_worker,
            a.env_steps
        );
        us.push(ours(a, seed)?);
        progress!(
            out,
            "bench ppo: round {r}/{rounds}: the PyTorch peer, {} envs ...",
            a.workers * a.envs_per_worker
        );
        let (s, v) = peer(a, seed)?;
        them.push(s);
        peer_info = v;
    }
    let sps = |v: &[Side]| median(&v.iter().map(|s| s.steps_per_s).collect::<Vec<_>>());
    let times =
        |v: &[Side]| -> Vec<Option<f64>> { v.iter().map(|s| s.time_to(a.target_return)).collect() };
    let (ours_sps, peer_sps) = (sps(&us), sps(&them));
    let (ours_t, peer_t) = (times(&us), times(&them));
    let med_t = |v: &[Option<f64>]| -> Option<f64> {
        v.iter()
            .all(Option::is_some)
            .then(|| median(&v.iter().flatten().copied().collect::<Vec<_>>()))
    };
    let (ot, pt) = (med_t(&ours_t), med_t(&peer_t));
    let mut t = Table::new(&["measurement", "anneal", "PyTorch peer", "ratio"]);
    t.row(vec![
        "env steps/s (rollouts and updates)".into(),
        format!("{ours_sps:.0}"),
        format!("{peer_sps:.0}"),
        format!("{:.2}×", ours_sps / peer_sps),
    ]);
    let secs = |x: Option<f64>| x.map_or("not reached".to_string(), |s| format!("{s:.1} s"));
    t.row(vec![
        format!("wall time to a training return of {}", a.target_return),
        secs(ot),
        secs(pt),
        match (ot, pt) {
            (Some(o), Some(p)) => format!("{:.2}× faster", p / o),
            _ => "-".into(),
        },
    ]);
    let m = machine::machine();
    outln!(
        out,
        "machine: {} ({} cores)\n{} with {}×{} envs, {} steps per env per iteration, {} env steps per run, median of {rounds} interleaved round(s) (seeds 0..{})\n\n{}",
        m["cpu"].as_str().unwrap_or("?"),
        m["cores"],
        a.env,
        a.workers,
        a.envs_per_worker,
        a.rollout_steps,
        a.env_steps,
        rounds - 1,
        t.render()
    );
    let curves = |v: &[Side]| -> Vec<Value> { v.iter().map(|s| json!(s.curve)).collect() };
    let doc = json!({
        "benchmark": "ppo",
        "machine": m,
        "env": a.env,
        "workers": a.workers,
        "envs_per_worker": a.envs_per_worker,
        "rollout_steps": a.rollout_steps,
        "env_steps": a.env_steps,
        "rounds": rounds,
        "target_return": a.target_return,
        "per_round": {
            "anneal_env_steps_per_s": us.iter().map(|s| s.steps_per_s).collect::<Vec<_>>(),
            "peer_env_steps_per_s": them.iter().map(|s| s.steps_per_s).collect::<Vec<_>>(),
            "anneal_seconds_to_target": ours_t,
            "peer_seconds_to_target": peer_t,
            "anneal_curves": curves(&us),
            "peer_curves": curves(&them),
        },
        "figures": {
            "anneal_env_steps_per_s": ours_sps,
            "peer_env_steps_per_s": peer_sps,
            "anneal_seconds_to_target": ot,
            "peer_seconds_to_target": pt,
        },
        "ratios": {"env_steps_per_s": ours_sps / peer_sps},
        "peer": {"torch": peer_info["torch"], "threads": peer_info["threads"]},
    });
    let doc = crate::with_fingerprint(doc);
    if let Some(p) = &a.json {
        crate::write_json(p, &doc)?;
        outln!(out, "\nwrote {}", p.display());
    }
    Ok(doc)
}
