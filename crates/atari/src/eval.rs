//! Evaluation of a discrete policy on the preprocessed Atari env (section 4.2: 10 episodes,
//! ε-greedy with a small ε on top of the policy's greedy action, C.3.1).
//!
//! Episode `i` is reset with a seed from (evaluation seed, i) and draws its ε-greedy coin
//! flips from its own stream, and episodes are handed to envs as they free up, so the result
//! does not depend on how many envs run it.

use anneal_datasets::collect::episode_seed;
use anneal_datasets::frames::{FrameStacker, FRAME_LEN};
use rand::{Rng, SeedableRng};
use serde::Serialize;
use sim_bridge::{ActionSpace, Actions, VecEnv};

/// How to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct EvalConfig {
    pub episodes: usize,
    pub seed: u64,
    /// Probability of a uniformly random action at each step (0.001 in C.3).
    pub epsilon: f64,
}

/// Results of one evaluation.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EvalReport {
    pub env_id: String,
    pub episodes: usize,
    pub seed: u64,
    pub epsilon: f64,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
}

/// Seeds of episode `i`'s reset and of its ε-greedy stream.
fn seeds(seed: u64, i: u64) -> (u64, u64) {
    (
        episode_seed(seed, i),
        episode_seed(seed ^ 0x0A7A_121E_5EED, i),
    )
}

/// Runs `cfg.episodes` episodes through `pool`. `greedy(stacks)` gets the `[n_envs × 4 × 84 ×
/// 84]` stacks of all envs and returns one greedy action per env.
// Env `g` indexes the step's columns and the per-env state alike.
#[allow(clippy::needless_range_loop)]
pub fn evaluate(
    pool: &mut VecEnv,
    greedy: &mut dyn FnMut(&[u8]) -> Vec<u32>,
    cfg: &EvalConfig,
) -> anyhow::Result<EvalReport> {
    anyhow::ensure!(cfg.episodes > 0, "episodes must be at least 1");
    anyhow::ensure!(
        (0.0..=1.0).contains(&cfg.epsilon),
        "epsilon must be in [0, 1], got {}",
        cfg.epsilon
    );
    let spec = pool.spec().clone();
    let (n_actions, a0) = match spec.action {
        ActionSpace::Discrete { n, start } => (n as u32, start),
        _ => anyhow::bail!("{}: not a discrete action space", spec.env_id),
    };
    anyhow::ensure!(
        spec.obs.len() == FRAME_LEN,
        "{}: observations of {} values, not one 84×84 frame: start the pool with the DQN \
         preprocessing (anneal_atari::env::pool_config)",
        spec.env_id,
        spec.obs.len()
    );
    let n_envs = pool.num_envs();
    let mut stacker = FrameStacker::new(n_envs);
    // (episode, return, length, ε stream) running on each env
    let mut running: Vec<Option<(usize, f64, usize, rand::rngs::StdRng)>> =
        (0..n_envs).map(|_| None).collect();
    let mut results: Vec<Option<(f64, usize)>> = vec![None; cfg.episodes];
    let mut next = 0usize;
    let start: Vec<Option<u64>> = (0..n_envs)
        .map(|g| (g < cfg.episodes).then(|| seeds(cfg.seed, g as u64).0))
        .collect();
    let obs = pool.reset(&start)?.u8().to_vec();
    for g in 0..n_envs {
        stacker.reset(g, &obs[g * FRAME_LEN..(g + 1) * FRAME_LEN]);
        if next < cfg.episodes {
            let rng = rand::rngs::StdRng::seed_from_u64(seeds(cfg.seed, next as u64).1);
            running[g] = Some((next, 0.0, 0, rng));
            next += 1;
        }
    }
    let mut done = 0usize;
    let mut actions = vec![0i64; n_envs];
    while done < cfg.episodes {
        let g_act = greedy(stacker.all());
        anyhow::ensure!(
            g_act.len() == n_envs,
            "the policy gave {} actions for {} envs",
            g_act.len(),
            n_envs
        );
        for (g, (a, run)) in actions.iter_mut().zip(running.iter_mut()).enumerate() {
            *a = match run.as_mut() {
                Some((_, _, _, rng)) => {
                    if rng.random::<f64>() < cfg.epsilon {
                        a0 + rng.random_range(0..n_actions) as i64
                    } else {
                        a0 + g_act[g] as i64
                    }
                }
                None => 0,
            };
        }
        let out = pool.step(Actions::Discrete(&actions))?;
        let mut reseed: Vec<(usize, u64)> = Vec::new();
        for g in 0..n_envs {
            let frame = &out.obs.u8()[g * FRAME_LEN..(g + 1) * FRAME_LEN];
            let ended = out.terminated[g] || out.truncated[g];
            if !ended {
                stacker.push(g, frame);
            } else {
                stacker.reset(g, frame);
            }
            let Some((ep, ret, len, _)) = running[g].as_mut() else {
                continue;
            };
            *ret += out.reward[g];
            *len += 1;
            if ended {
                results[*ep] = Some((*ret, *len));
                done += 1;
                running[g] = None;
                if next < cfg.episodes {
                    let rng = rand::rngs::StdRng::seed_from_u64(seeds(cfg.seed, next as u64).1);
                    running[g] = Some((next, 0.0, 0, rng));
                    reseed.push((g, seeds(cfg.seed, next as u64).0));
                    next += 1;
                }
            }
        }
        if !reseed.is_empty() {
            let envs: Vec<usize> = reseed.iter().map(|r| r.0).collect();
            let s: Vec<Option<u64>> = reseed.iter().map(|r| Some(r.1)).collect();
            let obs = pool.reset_envs(&envs, &s)?;
            for &g in &envs {
                stacker.reset(g, &obs.u8()[g * FRAME_LEN..(g + 1) * FRAME_LEN]);
            }
        }
    }
    let (returns, lengths): (Vec<f64>, Vec<usize>) = results
        .into_iter()
        .map(|r| r.expect("every episode ran"))
        .unzip();
    let (mean, std, min, max) = anneal_datasets::rollout::summarize(&returns);
    Ok(EvalReport {
        env_id: spec.env_id.clone(),
        episodes: cfg.episodes,
        seed: cfg.seed,
        epsilon: cfg.epsilon,
        min,
        max,
        returns,
        lengths,
        mean,
        std,
    })
}
