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
//! iteration explores around the earlier policy exactly, and the result is again affine. A
//! fresh run starts the same way from a seeded small-gain random policy ([`random_init`]),
//! which is then the expert file's θ_0, as the paper's θ_0 is its PPO run's first checkpoint.
//!
//! Rollouts are scored under the behavior policy's own noise: with `behavior_variance` σ²
//! (the paper's 0.5), every training rollout and every periodic evaluation acts with
//! `a + ε`, `ε ~ N(0, σ² I)`, so θ_opt is chosen for what `N(θ_optᵀ s, σ² I)`, i.e. β at
//! α = 0, scores, not only its mean action (section 4.1's β adds that noise to every action).
//! Each rollout draws its noise from its own generator, seeded by (seed, iteration, rollout)
//! or by the evaluation episode's seed, so a run does not depend on how envs are scheduled.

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
    /// Episodes per periodic evaluation (fixed seeds, with the behavior noise below).
    pub eval_episodes: usize,
    /// σ² of the Gaussian noise added to every action of the training rollouts and of the
    /// periodic evaluation (β's 0.5 of section 4.1); 0 acts with the mean action.
    pub behavior_variance: f64,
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
            eval_episodes: 10,
            behavior_variance: 0.5,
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
        if !(self.step_size > 0.0
            && self.noise > 0.0
            && self.step_size.is_finite()
            && self.noise.is_finite())
        {
            return Err(DatasetError::Config(
                "--step-size and --noise must be positive and finite".into(),
            ));
        }
        if !(self.behavior_variance >= 0.0 && self.behavior_variance.is_finite()) {
            return Err(DatasetError::Config(format!(
                "--behavior-variance must be finite and ≥ 0, got {}",
                self.behavior_variance
            )));
        }
        if self.eval_every == 0 || self.eval_episodes == 0 {
            return Err(DatasetError::Config(
                "the periodic evaluation needs at least one episode every ≥ 1 iterations".into(),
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
    evaluate_noisy(pool, policy, seeds, 0.0)
}

/// Evaluation of `N(W s + b, variance · I)` over episodes with the given seeds (variance 0:
/// the mean action). Episode `i`'s noise comes from a generator seeded by `seeds[i]`.
pub fn evaluate_noisy(
    pool: &mut VecEnv,
    policy: &LinearPolicy,
    seeds: &[u64],
    variance: f64,
) -> Result<Vec<crate::rollout::EpisodeStats>, DatasetError> {
    let std = variance.sqrt();
    let mut rngs: Vec<rand::rngs::StdRng> = seeds
        .iter()
        .map(|&s| rand::rngs::StdRng::seed_from_u64(mix_seed(s, 0x4e_4f49_5345, 0)))
        .collect();
    run_episodes(
        pool,
        seeds.len(),
        Some(seeds),
        |ep, o, out| {
            policy.mean_into(o, out);
            add_noise(out, std, &mut rngs[ep]);
        },
        |_| {},
    )
}

/// `out += std · ε`, `ε ~ N(0, I)` (nothing when `std` is 0).
fn add_noise(out: &mut [f32], std: f64, rng: &mut rand::rngs::StdRng) {
    if std > 0.0 {
        for a in out.iter_mut() {
            let e: f64 = StandardNormal.sample(rng);
            *a = (*a as f64 + std * e) as f32;
        }
    }
}

/// SplitMix64 of three words: the seed of one rollout's noise generator.
pub(crate) fn mix_seed(a: u64, b: u64, c: u64) -> u64 {
    crate::collect::splitmix64_finish(
        a.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(b.wrapping_mul(0xBF58_476D_1CE4_E5B9))
            .wrapping_add(c.wrapping_add(1).wrapping_mul(0x94D0_49BB_1331_11EB)),
    )
}

/// How θ_0 is drawn when a search starts from scratch: PPO's initialisation of its policy's
/// mean layer (orthogonal rows scaled by a small gain, zero bias; CleanRL's
/// `layer_init(std=0.01)`), on raw observations.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct RandomInit {
    pub gain: f64,
    pub seed: u64,
}

impl RandomInit {
    /// PPO's gain for the mean layer.
    pub const PPO_GAIN: f64 = 0.01;

    /// The record an expert file keeps of how its θ_0 was drawn.
    pub fn describe(&self) -> serde_json::Value {
        serde_json::json!({
            "kind": "orthogonal rows × gain, zero bias (PPO's mean-layer init, CleanRL layer_init(std = gain)), on raw observations",
            "gain": self.gain,
            "seed": self.seed,
            "function": "anneal_datasets::ars::random_init",
        })
    }
}

/// A seeded random affine policy: `W` with orthonormal rows (Gram–Schmidt on a standard
/// normal matrix; orthonormal columns when there are more actions than observations) times
/// `gain`, `b = 0`. Gain 0 is the all-zeros policy.
pub fn random_init(obs_dim: usize, act_dim: usize, init: RandomInit) -> LinearPolicy {
    let mut rng = rand::rngs::StdRng::seed_from_u64(mix_seed(init.seed, 0x74_6865_7461_5f30, 1));
    let (rows, cols) = if act_dim <= obs_dim {
        (act_dim, obs_dim)
    } else {
        (obs_dim, act_dim)
    };
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(rows);
    while q.len() < rows {
        let mut v: Vec<f64> = (0..cols).map(|_| StandardNormal.sample(&mut rng)).collect();
        for u in &q {
            let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            for (x, y) in v.iter_mut().zip(u) {
                *x -= d * y;
            }
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if n > 1e-8 {
            q.push(v.into_iter().map(|x| x / n).collect());
        }
    }
    let mut w = vec![0.0; act_dim * obs_dim];
    for j in 0..act_dim {
        for i in 0..obs_dim {
            let x = if act_dim <= obs_dim { q[j][i] } else { q[i][j] };
            w[j * obs_dim + i] = init.gain * x;
        }
    }
    LinearPolicy {
        obs_dim,
        act_dim,
        w,
        b: vec![0.0; act_dim],
    }
}

/// One line of the learning curve.
#[derive(Debug, Clone, Serialize)]
pub struct IterLog {
    pub iteration: usize,
    pub env_steps: u64,
    pub seconds: f64,
    /// Mean training-reward return of this iteration's 2N rollouts.
    pub train_return: f64,
    /// Mean return of the periodic evaluation (unchanged env, behavior noise), when there was one.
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
    let noise_std = cfg.behavior_variance.sqrt();
    for it in 0..cfg.iterations {
        let (mean, std) = (stats.mean(), stats.std());
        let deltas: Vec<Vec<f64>> = (0..cfg.directions)
            .map(|_| (0..p).map(|_| StandardNormal.sample(&mut rng)).collect())
            .collect();
        let mut rngs: Vec<rand::rngs::StdRng> = (0..2 * cfg.directions as u64)
            .map(|r| rand::rngs::StdRng::seed_from_u64(mix_seed(cfg.seed, it as u64, r)))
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
                add_noise(out, noise_std, &mut rngs[ep]);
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
            let ev = evaluate_noisy(eval, &policy, &eval_seeds, cfg.behavior_variance)?;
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
    fn random_init_is_orthogonal_seeded_and_scaled() {
        let init = RandomInit {
            gain: 0.01,
            seed: 3,
        };
        let p = random_init(11, 3, init);
        assert_eq!(p, random_init(11, 3, init), "seeded");
        assert_ne!(p, random_init(11, 3, RandomInit { seed: 4, ..init }));
        assert!(p.b.iter().all(|&x| x == 0.0));
        for j in 0..3 {
            for k in 0..3 {
                let d: f64 = (0..11).map(|i| p.w[j * 11 + i] * p.w[k * 11 + i]).sum();
                let want = if j == k { 1e-4 } else { 0.0 };
                assert!((d - want).abs() < 1e-12, "rows {j},{k}: {d}");
            }
        }
        // More actions than observations: orthonormal columns instead.
        let q = random_init(2, 5, RandomInit { gain: 1.0, seed: 0 });
        for i in 0..2 {
            let n: f64 = (0..5).map(|j| q.w[j * 2 + i].powi(2)).sum();
            assert!((n - 1.0).abs() < 1e-12);
        }
        assert_eq!(
            random_init(4, 2, RandomInit { gain: 0.0, seed: 9 }),
            LinearPolicy::zeros(4, 2)
        );
    }

    /// The shipped experts' θ_0 is `random_init` with the seed and gain their files record.
    #[test]
    fn shipped_experts_theta_0_is_their_recorded_draw() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/experts");
        // Walker2d-v5's shipped expert is PPO's, whose θ_0 is its first checkpoint, not an
        // ARS draw: its ARS stage 3 (shipped before) is checked instead.
        let ppo = crate::policy::ExpertFile::load(&dir.join("Walker2d-v5.json")).unwrap();
        assert!(
            ppo.training["method"]
                .as_str()
                .is_some_and(|m| m.starts_with("PPO"))
                && ppo.training["theta_0"]
                    .as_str()
                    .is_some_and(|t| t.starts_with("the first checkpoint")),
            "{}",
            ppo.training
        );
        for (env, file) in [
            ("Hopper-v5", "Hopper-v5.json"),
            ("HalfCheetah-v5", "HalfCheetah-v5.json"),
            ("Walker2d-v5", "Walker2d-v5-stages/3.json"),
        ] {
            let f = crate::policy::ExpertFile::load(&dir.join(file)).unwrap();
            // Walker2d-v5's stages 2 and 3 keep stage 1's draw; the record is in stage 1's file.
            let stage1 = dir.join(format!("{env}-stages/1.json"));
            let rec = match f.training["theta_0"].get("seed") {
                Some(_) => f.training["theta_0"].clone(),
                None => {
                    crate::policy::ExpertFile::load(&stage1).unwrap().training["theta_0"].clone()
                }
            };
            let init = RandomInit {
                gain: rec["gain"].as_f64().unwrap(),
                seed: rec["seed"].as_u64().unwrap(),
            };
            let want = random_init(f.theta_0.obs_dim, f.theta_0.act_dim, init);
            // (JSON may round the last bit of an f64)
            for (x, y) in f
                .theta_0
                .w
                .iter()
                .chain(&f.theta_0.b)
                .zip(want.w.iter().chain(&want.b))
            {
                assert!(
                    (x - y).abs() <= 1e-15 * y.abs().max(1e-300),
                    "{env}: {x} vs {y}"
                );
            }
        }
    }

    #[test]
    fn noise_is_added_only_with_a_positive_std() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let mut out = [1.0f32, -1.0];
        add_noise(&mut out, 0.0, &mut rng);
        assert_eq!(out, [1.0, -1.0]);
        // σ = √0.5: the sample variance of many draws is 0.5.
        let n = 20_000;
        let mut acc = 0.0;
        for _ in 0..n {
            let mut z = [0.0f32];
            add_noise(&mut z, 0.5f64.sqrt(), &mut rng);
            acc += (z[0] as f64).powi(2);
        }
        assert!((acc / n as f64 - 0.5).abs() < 0.02, "{}", acc / n as f64);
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
