//! Augmented Random Search (Mania, Guy & Recht 2018, "V2-t": observation normalisation and the
//! top-b directions) for the linear experts θ_opt of the MuJoCo datasets (section 4.1).
//!
//! The policy is `a = M (s − μ) / σ` with running observation statistics `μ, σ`; it is folded
//! into an affine policy `a = W s + b` (`W = M / σ`, `b = −W μ`) whenever it is evaluated or
//! saved. Rollouts run through the sim bridge, W × N envs at a time. Training may use a
//! modified reward (e.g. `healthy_reward = 0` for Hopper and Walker2d, as the ARS paper
//! removes the survival bonus); evaluation always uses the unchanged env.
//!
//! A run may start from an earlier policy `a = W₀ s + b₀` (`train` with `base`): the search
//! then runs over a residual, `a = W₀ s + b₀ + M (s − μ) / σ`, from `M = 0`, so the first
//! iteration explores around the earlier policy exactly, and the result is again affine.

#![allow(clippy::needless_range_loop)] // index-parallel numeric loops read best with indices

use crate::policy::LinearPolicy;
use crate::rollout::{run_episodes, summarize};
use crate::DatasetError;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use sim_bridge::VecEnv;
use std::time::Instant;

/// ARS hyper-parameters (names as in Mania et al. 2018, Algorithm 2).
#[derive(Debug, Clone, Serialize)]
pub struct ArsConfig {
    /// N: random directions per iteration (each run with +ν and −ν).
    pub directions: usize,
    /// b: the best directions used in the update.
    pub top: usize,
    /// α: step size.
    pub step_size: f64,
    /// ν: exploration noise.
    pub noise: f64,
    /// Iterations to run at most.
    pub iterations: usize,
    /// Stop after this many env steps (training rollouts only).
    pub max_env_steps: u64,
    /// Stop after this much wall time.
    pub max_seconds: f64,
    /// Evaluate the current policy every this many iterations.
    pub eval_every: usize,
    /// Episodes per periodic evaluation (mean action, fixed seeds).
    pub eval_episodes: usize,
    pub seed: u64,
}

impl ArsConfig {
    /// Settings that reach the aims on this machine's kind of env; see
    /// `assets/experts/README.md` for the runs that made the shipped experts.
    pub fn for_env(env_id: &str) -> ArsConfig {
        let base = ArsConfig {
            directions: 8,
            top: 4,
            step_size: 0.02,
            noise: 0.03,
            iterations: 100_000,
            max_env_steps: 20_000_000,
            max_seconds: 1800.0,
            eval_every: 10,
            eval_episodes: 5,
            seed: 0,
        };
        match env_id {
            // Mania et al. 2018, table of V2-t settings.
            "Hopper-v5" => ArsConfig {
                step_size: 0.01,
                noise: 0.025,
                ..base
            },
            "Walker2d-v5" => ArsConfig {
                directions: 40,
                top: 30,
                step_size: 0.03,
                noise: 0.025,
                ..base
            },
            _ => base,
        }
    }

    pub fn check(&self) -> Result<(), DatasetError> {
        if self.directions == 0 || self.top == 0 || self.top > self.directions {
            return Err(DatasetError::Config(format!(
                "need 1 ≤ top ({}) ≤ directions ({})",
                self.top, self.directions
            )));
        }
        if !(self.step_size > 0.0 && self.noise > 0.0) {
            return Err(DatasetError::Config(
                "step size and noise must be positive".into(),
            ));
        }
        Ok(())
    }
}

/// Running mean and variance (Welford), per observation dimension.
#[derive(Debug, Clone)]
pub struct ObsStats {
    n: f64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl ObsStats {
    pub fn new(dim: usize) -> Self {
        ObsStats {
            n: 0.0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }
    pub fn push(&mut self, x: &[f32]) {
        self.n += 1.0;
        for ((m, s), &v) in self.mean.iter_mut().zip(&mut self.m2).zip(x) {
            let v = v as f64;
            let d = v - *m;
            *m += d / self.n;
            *s += d * (v - *m);
        }
    }
    pub fn mean(&self) -> Vec<f64> {
        self.mean.clone()
    }
    /// Standard deviation with a floor, 1 before any data (so the first policy sees `s`).
    pub fn std(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|s| {
                if self.n < 2.0 {
                    1.0
                } else {
                    (s / (self.n - 1.0)).sqrt().max(1e-3)
                }
            })
            .collect()
    }
}

/// `M (s − μ) / σ` folded into `W s + b`.
pub fn fold(m: &[f64], mean: &[f64], std: &[f64], act_dim: usize) -> LinearPolicy {
    fold_onto(None, m, mean, std, act_dim)
}

/// `base(s) + M (s − μ) / σ` folded into `W s + b` (`base` = 0 when `None`).
pub fn fold_onto(
    base: Option<&LinearPolicy>,
    m: &[f64],
    mean: &[f64],
    std: &[f64],
    act_dim: usize,
) -> LinearPolicy {
    let obs_dim = mean.len();
    let (mut w, mut b) = match base {
        Some(p) => (p.w.clone(), p.b.clone()),
        None => (vec![0.0; act_dim * obs_dim], vec![0.0; act_dim]),
    };
    for j in 0..act_dim {
        for i in 0..obs_dim {
            let wij = m[j * obs_dim + i] / std[i];
            w[j * obs_dim + i] += wij;
            b[j] -= wij * mean[i];
        }
    }
    LinearPolicy {
        obs_dim,
        act_dim,
        w,
        b,
    }
}

/// Mean-action evaluation of an affine policy over episodes with the given seeds.
pub fn evaluate(
    pool: &mut VecEnv,
    policy: &LinearPolicy,
    seeds: &[u64],
) -> Result<Vec<crate::rollout::EpisodeStats>, DatasetError> {
    run_episodes(
        pool,
        seeds.len(),
        Some(seeds),
        |_, o, out| policy.mean_into(o, out),
        |_| {},
    )
}

/// One line of the learning curve.
#[derive(Debug, Clone, Serialize)]
pub struct IterLog {
    pub iteration: usize,
    pub env_steps: u64,
    pub seconds: f64,
    /// Mean training-reward return of this iteration's 2N rollouts.
    pub train_return: f64,
    /// Mean return of the periodic evaluation (unchanged env), when there was one.
    pub eval_return: Option<f64>,
    pub eval_std: Option<f64>,
    pub best_eval: f64,
}

/// What training produced.
pub struct ArsResult {
    /// The policy at the start of this run (all zeros when ARS starts from M = 0 with no base;
    /// the base policy otherwise).
    pub theta_0: LinearPolicy,
    /// The best policy by periodic evaluation, θ_opt.
    pub theta_opt: LinearPolicy,
    pub best_eval: f64,
    pub log: Vec<IterLog>,
}

/// The policy a search starts from, its θ_0: `base`, or zeros without one. (`fold_onto` of
/// the zero step with no observations seen yet is this policy.)
pub fn start_policy(base: Option<&LinearPolicy>, obs_dim: usize, act_dim: usize) -> LinearPolicy {
    base.cloned()
        .unwrap_or_else(|| LinearPolicy::zeros(obs_dim, act_dim))
}

/// The seed of the periodic evaluation's first episode (episode `i` is this + `i`), apart
/// from the final evaluation's 0, 1, ….
pub fn periodic_eval_seed(seed: u64) -> u64 {
    1_000_000 + 1000 * seed
}

/// A periodic evaluation that beat every earlier one: the policy (the θ_opt so far) and its
/// episodes (unchanged env, mean action, seeds from [`periodic_eval_seed`]).
pub struct NewBest<'a> {
    pub policy: &'a LinearPolicy,
    pub episodes: &'a [crate::rollout::EpisodeStats],
}

/// Trains a linear policy with ARS. `train` may be an env with a shaped reward; `eval` must
/// be the unchanged env. `base`, when given, is the policy the search starts from (see the
/// module docs). `on_iter` sees every log line (progress bars, CSV), with the new best
/// policy when this iteration's evaluation found one (so a caller can keep it on disk).
pub fn train(
    cfg: &ArsConfig,
    base: Option<&LinearPolicy>,
    train: &mut VecEnv,
    eval: &mut VecEnv,
    mut on_iter: impl FnMut(&IterLog, Option<NewBest<'_>>),
) -> Result<ArsResult, DatasetError> {
    cfg.check()?;
    let obs_dim = train.spec().obs.len();
    let act_dim = train.spec().action.len();
    if let Some(b) = base {
        b.check(obs_dim, act_dim)?;
    }
    let p = obs_dim * act_dim;
    let mut rng = rand::rngs::StdRng::seed_from_u64(cfg.seed);
    let mut m = vec![0.0f64; p];
    let mut stats = ObsStats::new(obs_dim);
    let theta_0 = start_policy(base, obs_dim, act_dim);
    let mut theta_opt = theta_0.clone();
    let mut best = f64::NEG_INFINITY;
    let eval_seeds: Vec<u64> = (0..cfg.eval_episodes as u64)
        .map(|i| periodic_eval_seed(cfg.seed) + i)
        .collect();
    let mut log = Vec::new();
    let mut env_steps = 0u64;
    let t0 = Instant::now();
    let mut visited: Vec<f32> = Vec::new();
    for it in 0..cfg.iterations {
        let (mean, std) = (stats.mean(), stats.std());
        let deltas: Vec<Vec<f64>> = (0..cfg.directions)
            .map(|_| (0..p).map(|_| StandardNormal.sample(&mut rng)).collect())
            .collect();
        let mut scratch = vec![0.0f64; obs_dim];
        visited.clear();
        let results = run_episodes(
            train,
            2 * cfg.directions,
            None,
            |ep, o, out| {
                let (k, sign) = (ep / 2, if ep % 2 == 0 { 1.0 } else { -1.0 });
                for i in 0..obs_dim {
                    scratch[i] = (o[i] as f64 - mean[i]) / std[i];
                }
                if let Some(b) = base {
                    b.mean_into(o, out);
                } else {
                    out.fill(0.0);
                }
                for (j, a) in out.iter_mut().enumerate() {
                    let mut acc = *a as f64;
                    for i in 0..obs_dim {
                        let idx = j * obs_dim + i;
                        acc += (m[idx] + sign * cfg.noise * deltas[k][idx]) * scratch[i];
                    }
                    *a = acc as f32;
                }
            },
            |o| visited.extend_from_slice(o),
        )?;
        for o in visited.chunks_exact(obs_dim) {
            stats.push(o);
        }
        env_steps += results.iter().map(|r| r.len as u64).sum::<u64>();
        // Top-b directions by max(r+, r−); step scaled by the std of the rewards used.
        let mut order: Vec<usize> = (0..cfg.directions).collect();
        let score = |k: usize| results[2 * k].ret.max(results[2 * k + 1].ret);
        order.sort_by(|&a, &b| score(b).total_cmp(&score(a)));
        let used: Vec<f64> = order[..cfg.top]
            .iter()
            .flat_map(|&k| [results[2 * k].ret, results[2 * k + 1].ret])
            .collect();
        let sigma_r = summarize(&used).1.max(1e-8);
        let scale = cfg.step_size / (cfg.top as f64 * sigma_r);
        for &k in &order[..cfg.top] {
            let diff = results[2 * k].ret - results[2 * k + 1].ret;
            for (mi, d) in m.iter_mut().zip(&deltas[k]) {
                *mi += scale * diff * d;
            }
        }
        let train_return = summarize(&results.iter().map(|r| r.ret).collect::<Vec<_>>()).0;
        let last = it + 1 == cfg.iterations
            || env_steps >= cfg.max_env_steps
            || t0.elapsed().as_secs_f64() >= cfg.max_seconds;
        let (mut eval_return, mut eval_std) = (None, None);
        let mut new_best = None;
        if (it + 1) % cfg.eval_every == 0 || last {
            let policy = fold_onto(base, &m, &stats.mean(), &stats.std(), act_dim);
            let ev = evaluate(eval, &policy, &eval_seeds)?;
            let (mu, sd, _, _) = summarize(&ev.iter().map(|r| r.ret).collect::<Vec<_>>());
            if mu > best {
                best = mu;
                theta_opt = policy;
                new_best = Some(ev);
            }
            eval_return = Some(mu);
            eval_std = Some(sd);
        }
        let line = IterLog {
            iteration: it + 1,
            env_steps,
            seconds: t0.elapsed().as_secs_f64(),
            train_return,
            eval_return,
            eval_std,
            best_eval: best,
        };
        on_iter(
            &line,
            new_best.as_deref().map(|episodes| NewBest {
                policy: &theta_opt,
                episodes,
            }),
        );
        log.push(line);
        if last {
            break;
        }
    }
    Ok(ArsResult {
        theta_0,
        theta_opt,
        best_eval: best,
        log,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folding_equals_normalised_policy() {
        let (mean, std) = (vec![1.0, -2.0, 0.5], vec![2.0, 0.5, 1.0]);
        let m = vec![0.3, -0.1, 0.7, 1.0, 0.0, -0.4];
        let pol = fold(&m, &mean, &std, 2);
        let s = [0.2f32, 1.5, -3.0];
        let mut out = [0.0f32; 2];
        pol.mean_into(&s, &mut out);
        for j in 0..2 {
            let direct: f64 = (0..3)
                .map(|i| m[j * 3 + i] * (s[i] as f64 - mean[i]) / std[i])
                .sum();
            assert!((out[j] as f64 - direct).abs() < 1e-5, "{out:?} {direct}");
        }
    }

    #[test]
    fn folding_onto_a_base_adds_the_base() {
        let (mean, std) = (vec![1.0, -2.0, 0.5], vec![2.0, 0.5, 1.0]);
        let m = vec![0.3, -0.1, 0.7, 1.0, 0.0, -0.4];
        let base = LinearPolicy {
            obs_dim: 3,
            act_dim: 2,
            w: vec![0.5, -1.0, 2.0, 0.25, 0.0, -3.0],
            b: vec![0.1, -0.7],
        };
        let pol = fold_onto(Some(&base), &m, &mean, &std, 2);
        let s = [0.2f32, 1.5, -3.0];
        let (mut out, mut from_base) = ([0.0f32; 2], [0.0f32; 2]);
        pol.mean_into(&s, &mut out);
        base.mean_into(&s, &mut from_base);
        for j in 0..2 {
            let residual: f64 = (0..3)
                .map(|i| m[j * 3 + i] * (s[i] as f64 - mean[i]) / std[i])
                .sum();
            let want = from_base[j] as f64 + residual;
            assert!((out[j] as f64 - want).abs() < 1e-5, "{out:?} {want}");
        }
        // M = 0 leaves the base unchanged.
        assert_eq!(fold_onto(Some(&base), &[0.0; 6], &mean, &std, 2), base);
    }

    #[test]
    fn welford_matches_two_pass() {
        let xs = [[1.0f32, 10.0], [2.0, 20.0], [4.0, 40.0], [7.0, 70.0]];
        let mut s = ObsStats::new(2);
        for x in &xs {
            s.push(x);
        }
        let mean0 = xs.iter().map(|x| x[0] as f64).sum::<f64>() / 4.0;
        let var0 = xs
            .iter()
            .map(|x| (x[0] as f64 - mean0).powi(2))
            .sum::<f64>()
            / 3.0;
        assert!((s.mean()[0] - mean0).abs() < 1e-12);
        assert!((s.std()[0] - var0.sqrt()).abs() < 1e-12);
        assert!((s.std()[1] - 10.0 * var0.sqrt()).abs() < 1e-9);
    }
}
