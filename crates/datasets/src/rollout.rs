//! Running whole episodes through a pool: the engine under expert training, evaluation of
//! linear policies, and (with per-transition hooks) collection.
//!
//! Episodes are handed to envs as they free up, so W × N envs stay busy. When episode `i` is
//! given a seed, it starts from `reset(seed_i)` on whichever env runs it, so its result does
//! not depend on how many workers or envs there are; and once no seeded episode is left to
//! hand out, the idle envs are held (`VecEnv::step_some`), not stepped.

#![allow(clippy::needless_range_loop)] // index-parallel numeric loops read best with indices

use crate::DatasetError;
use sim_bridge::{Actions, ObsBuf, VecEnv};

/// Return and length of one finished episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStats {
    pub ret: f64,
    pub len: usize,
    pub terminated: bool,
}

/// Mean, standard deviation, min and max.
pub fn summarize(xs: &[f64]) -> (f64, f64, f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    let min = xs.iter().cloned().fold(f64::INFINITY, f64::min);
    let max = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    (mean, var.sqrt(), min, max)
}

/// Mean and sample standard deviation (divided by n − 1; 0 for a single value) of results
/// over seeds or runs: the one convention of anneal's tables and their bands (Table 1 by
/// `anneal compare`, Table 2 by `anneal atari table`, Table 3's report). The spread of episode
/// returns within one evaluation is [`summarize`]'s population std. Empty: NaN.
pub fn mean_sample_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// Share of `xs` above `mean + std` (appendix F's "above mean + 1σ"); 0 for no values.
pub fn share_above_1sigma(xs: &[f64], mean: f64, std: f64) -> f64 {
    xs.iter().filter(|&&r| r > mean + std).count() as f64 / xs.len().max(1) as f64
}

pub(crate) fn f32_obs(obs: &ObsBuf) -> Result<&[f32], DatasetError> {
    match obs {
        ObsBuf::F32(v) => Ok(v),
        ObsBuf::U8(_) => Err(DatasetError::Unsupported(
            "this needs vector (f32) observations; the env has u8 frames".into(),
        )),
    }
}

/// Runs `n_episodes` episodes. `act(i, obs, out)` writes the action of episode `i` for the
/// observation `obs`; `visit(obs)` sees every observation acted on. With `seeds`, episode
/// `i` starts from `reset(seeds[i])`; without, from the env's own stream.
pub fn run_episodes(
    pool: &mut VecEnv,
    n_episodes: usize,
    seeds: Option<&[u64]>,
    mut act: impl FnMut(usize, &[f32], &mut [f32]),
    mut visit: impl FnMut(&[f32]),
) -> Result<Vec<EpisodeStats>, DatasetError> {
    let obs_dim = pool.spec().obs.len();
    let act_dim = pool.spec().action.len();
    run_episodes_batched(pool, n_episodes, seeds, |episodes, obs, out| {
        for (g, ep) in episodes.iter().enumerate() {
            if let Some(ep) = *ep {
                let o = &obs[g * obs_dim..(g + 1) * obs_dim];
                visit(o);
                act(ep, o, &mut out[g * act_dim..(g + 1) * act_dim]);
            }
        }
    })
}

/// [`run_episodes`] for a batched policy: `act(episodes, obs, out)` sees the observations of
/// all envs (`num_envs × obs_dim`), with `episodes[g]` the episode env `g` is running (`None`:
/// idle, its action is ignored), and writes all actions (`num_envs × act_dim`) at once.
pub fn run_episodes_batched(
    pool: &mut VecEnv,
    n_episodes: usize,
    seeds: Option<&[u64]>,
    mut act: impl FnMut(&[Option<usize>], &[f32], &mut [f32]),
) -> Result<Vec<EpisodeStats>, DatasetError> {
    if let Some(s) = seeds {
        assert_eq!(s.len(), n_episodes, "one seed per episode");
    }
    let n_envs = pool.num_envs();
    let act_dim = pool.spec().action.len();
    if pool.spec().action.is_discrete() {
        return Err(DatasetError::Unsupported(
            "these rollouts need a Box action space".into(),
        ));
    }
    let mut results: Vec<Option<EpisodeStats>> = vec![None; n_episodes];
    // episode running on each env, with its return and length so far
    let mut running: Vec<Option<(usize, f64, usize)>> = vec![None; n_envs];
    let mut next = 0usize;
    let first: Vec<usize> = (0..n_envs.min(n_episodes)).collect();
    let start_seeds: Vec<Option<u64>> = (0..n_envs)
        .map(|g| seeds.and_then(|s| s.get(g).copied()))
        .collect();
    pool.reset(&start_seeds)?;
    for &g in &first {
        running[g] = Some((next, 0.0, 0));
        next += 1;
    }
    let mut actions = vec![0.0f32; n_envs * act_dim];
    let mut episodes: Vec<Option<usize>> = vec![None; n_envs];
    let mut active: Vec<bool> = Vec::with_capacity(n_envs);
    let mut done = 0usize;
    while done < n_episodes {
        {
            let obs = f32_obs(pool.obs())?;
            for (e, r) in episodes.iter_mut().zip(&running) {
                *e = r.map(|(ep, _, _)| ep);
            }
            act(&episodes, obs, &mut actions);
            for (g, e) in episodes.iter().enumerate() {
                if e.is_none() {
                    actions[g * act_dim..(g + 1) * act_dim].fill(0.0);
                }
            }
        }
        // Envs with no episode left are held, not stepped (the tail of the last wave). Only
        // with seeds: unseeded episodes continue each env's own stream, which stepping the
        // idle envs moves on (through their resets), so holding them would change the next
        // call's episodes (ARS's training rollouts).
        let out = if seeds.is_none() || episodes.iter().all(Option::is_some) {
            pool.step(Actions::Box(&actions))?
        } else {
            active.clear();
            active.extend(episodes.iter().map(Option::is_some));
            pool.step_some(Actions::Box(&actions), &active)?
        };
        let mut reseed: Vec<(usize, u64)> = Vec::new();
        for g in 0..n_envs {
            if let Some((ep, ret, len)) = running[g].as_mut() {
                *ret += out.reward[g];
                *len += 1;
                if out.terminated[g] || out.truncated[g] {
                    results[*ep] = Some(EpisodeStats {
                        ret: *ret,
                        len: *len,
                        terminated: out.terminated[g],
                    });
                    done += 1;
                    running[g] = None;
                    if next < n_episodes {
                        running[g] = Some((next, 0.0, 0));
                        if let Some(s) = seeds {
                            reseed.push((g, s[next]));
                        }
                        next += 1;
                    }
                }
            }
        }
        if !reseed.is_empty() {
            let envs: Vec<usize> = reseed.iter().map(|r| r.0).collect();
            let s: Vec<Option<u64>> = reseed.iter().map(|r| Some(r.1)).collect();
            pool.reset_envs(&envs, &s)?;
        }
    }
    Ok(results
        .into_iter()
        .map(|r| r.expect("every episode ran"))
        .collect())
}
