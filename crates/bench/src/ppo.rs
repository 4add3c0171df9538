//! `anneal bench ppo`: `anneal expert train --algo ppo`'s learner (`anneal_datasets::ppo`)
//! through the bridge against the same PPO configuration in PyTorch
//! (`scripts/peers/bench_ppo_torch.py`, CleanRL's `ppo_continuous_action` with
//! gymnasium's AsyncVectorEnv), in interleaved rounds, same env count, same env steps.
//!
//! Four figures per side: env steps/s over the whole run (rollouts and updates); the wall
//! time and the env steps until the mean return of an iteration's training episodes first
//! reaches `target_return` (None where it never does); and the training return at the end
//! (the mean over the last tenth of the iterations), so that return per env step is compared
//! as well as speed. anneal's periodic evaluation is cut to its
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
    /// Where the peer cannot run, report anneal's side alone and name why (`bench all`),
    /// instead of failing (`bench ppo`).
    pub peer_optional: bool,
    pub json: Option<PathBuf>,
}

/// One side's run: env steps/s, and the curve as (seconds, env steps, mean training return)
/// per iteration.
struct Side {
    steps_per_s: f64,
    curve: Vec<(f64, u64, f64)>,
}

impl Side {
    fn first(&self, target: f64) -> Option<&(f64, u64, f64)> {
        self.curve.iter().find(|c| c.2 >= target)
    }
    fn time_to(&self, target: f64) -> Option<f64> {
        self.first(target).map(|c| c.0)
    }
    fn steps_to(&self, target: f64) -> Option<f64> {
        self.first(target).map(|c| c.1 as f64)
    }
    /// The mean training return over the last tenth of the iterations (at least one) that
    /// ended an episode.
    fn final_return(&self) -> Option<f64> {
        let rets: Vec<f64> = self
            .curve
            .iter()
            .map(|c| c.2)
            .filter(|r| r.is_finite())
            .collect();
        let k = rets.len().div_ceil(10);
        (k > 0).then(|| rets[rets.len() - k..].iter().sum::<f64>() / k as f64)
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
        curve.push((t0.elapsed().as_secs_f64(), l.env_steps, l.train_return));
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
                c["env_steps"].as_u64().unwrap_or(0),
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

/// The median of `f` over the rounds where every round has it (None otherwise).
fn median_all(v: &[Side], f: impl Fn(&Side) -> Option<f64>) -> Option<f64> {
    let x: Vec<Option<f64>> = v.iter().map(f).collect();
    (!x.is_empty() && x.iter().all(Option::is_some))
        .then(|| median(&x.into_iter().flatten().collect::<Vec<_>>()))
}

/// The benchmark's table from its JSON (`run`'s document), one row per figure as
/// (measurement, anneal, PyTorch peer, ratio), in this order: env steps/s, the wall time to
/// the target return, the env steps to it, the training return at the end. `bench all`
/// writes the same rows beside their targets.
pub(crate) fn rows(doc: &Value) -> Vec<[String; 4]> {
    let fig = |k: &str| doc["figures"][k].as_f64();
    let target = doc["target_return"].as_f64().unwrap_or(f64::NAN);
    let peer_missing = !doc["peer_error"].is_null();
    let num = |x: Option<f64>, d: usize| x.map_or("-".to_string(), |x| format!("{x:.d$}"));
    let reached = |x: Option<f64>, unit: &str, d: usize| {
        x.map_or("not reached".to_string(), |x| format!("{x:.d$}{unit}"))
    };
    let peer = |cell: String| {
        if peer_missing {
            "missing".to_string()
        } else {
            cell
        }
    };
    let ratio = |x: Option<f64>, y: Option<f64>, what: &str| match (x, y) {
        (Some(x), Some(y)) if y > 0.0 => format!("{:.2}×{what}", x / y),
        _ => "-".into(),
    };
    let (os, ps) = (fig("anneal_env_steps_per_s"), fig("peer_env_steps_per_s"));
    let (ot, pt) = (
        fig("anneal_seconds_to_target"),
        fig("peer_seconds_to_target"),
    );
    let (on, pn) = (
        fig("anneal_env_steps_to_target"),
        fig("peer_env_steps_to_target"),
    );
    let (of, pf) = (fig("anneal_final_return"), fig("peer_final_return"));
    vec![
        [
            "env steps/s (rollouts and updates)".into(),
            num(os, 0),
            peer(num(ps, 0)),
            ratio(os, ps, ""),
        ],
        [
            format!("wall time to a training return of {target}"),
            reached(ot, " s", 1),
            peer(reached(pt, " s", 1)),
            ratio(pt, ot, " faster"),
        ],
        [
            format!("env steps to a training return of {target}"),
            reached(on, "", 0),
            peer(reached(pn, "", 0)),
            ratio(pn, on, " fewer"),
        ],
        [
            "training return at the end (last tenth of the iterations)".into(),
            num(of, 1),
            peer(num(pf, 1)),
            ratio(of, pf, ""),
        ],
    ]
}

/// Runs the benchmark: the table to `out`, then the JSON to `a.json`. Returns the JSON.
pub fn run(a: &Options, out: &mut dyn Output) -> Result<Value> {
    let rounds = a.rounds.max(1);
    let (mut us, mut them, mut peer_info) = (vec![], vec![], Value::Null);
    let mut peer_error: Option<String> = None;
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
        if peer_error.is_some() {
            continue;
        }
        progress!(
            out,
            "bench ppo: round {r}/{rounds}: the PyTorch peer, {} envs ...",
            a.workers * a.envs_per_worker
        );
        match peer(a, seed) {
            Ok((s, v)) => {
                them.push(s);
                peer_info = v;
            }
            Err(e) if a.peer_optional => peer_error = Some(format!("{e:#}")),
            Err(e) => return Err(e),
        }
    }
    let target = a.target_return;
    let sps = |v: &[Side]| median_all(v, |s| Some(s.steps_per_s));
    let (ours_sps, peer_sps) = (sps(&us), sps(&them));
    let (ot, pt) = (
        median_all(&us, |s| s.time_to(target)),
        median_all(&them, |s| s.time_to(target)),
    );
    let (on, pn) = (
        median_all(&us, |s| s.steps_to(target)),
        median_all(&them, |s| s.steps_to(target)),
    );
    let (of, pf) = (
        median_all(&us, Side::final_return),
        median_all(&them, Side::final_return),
    );
    let m = machine::machine();
    let curves = |v: &[Side]| -> Vec<Value> { v.iter().map(|s| json!(s.curve)).collect() };
    let per = |v: &[Side], f: &dyn Fn(&Side) -> Option<f64>| -> Vec<Option<f64>> {
        v.iter().map(f).collect()
    };
    let doc = json!({
        "benchmark": "ppo",
        "machine": m,
        "env": a.env,
        "workers": a.workers,
        "envs_per_worker": a.envs_per_worker,
        "rollout_steps": a.rollout_steps,
        "env_steps": a.env_steps,
        "rounds": rounds,
        "target_return": target,
        "curve_columns": ["seconds", "env_steps", "train_return"],
        "per_round": {
            "anneal_env_steps_per_s": per(&us, &|s| Some(s.steps_per_s)),
            "peer_env_steps_per_s": per(&them, &|s| Some(s.steps_per_s)),
            "anneal_seconds_to_target": per(&us, &|s| s.time_to(target)),
            "peer_seconds_to_target": per(&them, &|s| s.time_to(target)),
            "anneal_env_steps_to_target": per(&us, &|s| s.steps_to(target)),
            "peer_env_steps_to_target": per(&them, &|s| s.steps_to(target)),
            "anneal_final_return": per(&us, &Side::final_return),
            "peer_final_return": per(&them, &Side::final_return),
            "anneal_curves": curves(&us),
            "peer_curves": curves(&them),
        },
        "figures": {
            "anneal_env_steps_per_s": ours_sps,
            "peer_env_steps_per_s": peer_sps,
            "anneal_seconds_to_target": ot,
            "peer_seconds_to_target": pt,
            "anneal_env_steps_to_target": on,
            "peer_env_steps_to_target": pn,
            "anneal_final_return": of,
            "peer_final_return": pf,
        },
        "ratios": {
            "env_steps_per_s": ours_sps.zip(peer_sps).map(|(o, p)| o / p),
            "final_return": of.zip(pf).map(|(o, p)| o / p),
        },
        "peer": {"torch": peer_info["torch"], "threads": peer_info["threads"]},
        "peer_error": peer_error,
    });
    let doc = crate::with_fingerprint(doc);
    let mut table = Table::new(&["measurement", "anneal", "PyTorch peer", "ratio"]);
    for row in rows(&doc) {
        table.row(row.to_vec());
    }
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
        table.render()
    );
    if let Some(e) = &peer_error {
        outln!(out, "\nthe PyTorch peer did not run: {e}");
    }
    if let Some(p) = &a.json {
        crate::write_json(p, &doc)?;
        outln!(out, "\nwrote {}", p.display());
    }
    Ok(doc)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn side(returns: &[f64]) -> Side {
        Side {
            steps_per_s: 1.0,
            curve: returns
                .iter()
                .enumerate()
                .map(|(i, &r)| (i as f64 + 0.5, 100 * (i as u64 + 1), r))
                .collect(),
        }
    }

    #[test]
    fn the_first_crossing_and_the_last_tenth() {
        // 21 iterations, one without an ended episode (NaN): 20 finite, the last 2 averaged.
        let mut r: Vec<f64> = (0..21).map(|i| 10.0 * i as f64).collect();
        r[3] = f64::NAN;
        let s = side(&r);
        assert_eq!(s.time_to(45.0), Some(5.5));
        assert_eq!(s.steps_to(45.0), Some(600.0));
        assert_eq!(s.time_to(1e9), None);
        assert_eq!(s.final_return(), Some(195.0));
        // One finite return is its own last tenth; none gives none.
        assert_eq!(side(&[f64::NAN, 7.0]).final_return(), Some(7.0));
        assert_eq!(side(&[f64::NAN]).final_return(), None);
        // A round without the figure leaves the median undefined.
        let both = [side(&[1.0, 60.0]), side(&[1.0, 2.0])];
        assert_eq!(median_all(&both, |s| s.steps_to(50.0)), None);
        assert_eq!(median_all(&both, |s| s.steps_to(1.0)), Some(100.0));
    }

    #[test]
    fn rows_name_a_missing_peer_and_an_unreached_target() {
        let doc = json!({
            "target_return": 500.0,
            "figures": {
                "anneal_env_steps_per_s": 7860.0, "anneal_seconds_to_target": 16.5,
                "anneal_env_steps_to_target": 131072.0, "anneal_final_return": 672.6,
            },
            "peer_error": "no torch",
        });
        let r = rows(&doc);
        assert_eq!(r[0][1..], ["7860", "missing", "-"]);
        assert_eq!(r[1][1..], ["16.5 s", "missing", "-"]);
        assert_eq!(r[2][1..], ["131072", "missing", "-"]);
        let mut both = doc.clone();
        both["peer_error"] = Value::Null;
        both["figures"]["peer_env_steps_per_s"] = json!(2815.0);
        both["figures"]["anneal_seconds_to_target"] = Value::Null;
        let r = rows(&both);
        assert_eq!(r[0][1..], ["7860", "2815", "2.79×"]);
        assert_eq!(r[1][1..], ["not reached", "not reached", "-"]);
    }
}
