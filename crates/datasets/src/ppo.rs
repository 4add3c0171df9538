//! PPO (Schulman et al. 2017, the clipped surrogate) for the linear experts θ_opt of the MuJoCo
//! datasets, as section 4.1 trains them: a Gaussian policy whose mean is linear in the state
//! and whose variance is the identity (a fixed log-std of 0 by default; learned with
//! `learn_log_std`), with an entropy bonus, GAE and an MLP value function. One place, as
//! CORL's single-file algorithms: [`PpoConfig`] (the hyper-parameters, CleanRL's
//! `ppo_continuous_action` defaults where the paper is silent), [`PpoState`] (everything a
//! run carries from one iteration to the next, saved whole so a resumed run ends with the
//! same θ), and [`train`], one iteration of which is `collect` → `gae` → `update`.
//!
//! - Observations are normalised by running statistics (`x = (s − μ) / σ`, unclipped so the
//!   policy stays affine in `s`); the mean `W x + b` is folded into `W' s + b'` whenever a
//!   policy leaves the learner ([`PpoState::policy`]), so the expert is linear in the raw state.
//! - Rewards are scaled by the running std of the discounted return (CleanRL's
//!   `NormalizeReward`) and clipped to ±10; a time-limit truncation is bootstrapped by adding
//!   `γ V(s_final)` to its reward.
//! - Every iteration starts from fresh resets seeded by (seed, iteration, env), and its noise and
//!   minibatch order come from generators seeded the same way, so an iteration depends only on
//!   the state it starts from: a run killed between iterations and resumed ends bit-identical to
//!   an uninterrupted one. The episode running at an iteration's end is cut there, bootstrapped.
//! - The math is plain f64 loops (a linear policy and a 64-64 value MLP need no BLAS), so a run
//!   is also bit-identical across CPUs, up to the simulator.
//! - Every `eval_every` iterations the folded policy is evaluated under β's own noise
//!   (`behavior_variance`, the paper's 0.5) on fixed episode seeds; those checkpoints, with
//!   their returns, give θ_opt (the best) and θ_0 (the first, before any update).

#![allow(clippy::needless_range_loop)] // index-parallel numeric loops read best with indices

use crate::ars::{evaluate_noisy, mix_seed, periodic_eval_seed, random_init, RandomInit};
use crate::policy::LinearPolicy;
use crate::DatasetError;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use sim_bridge::{Actions, VecEnv};
use std::time::Instant;

/// PPO's hyper-parameters. Defaults: CleanRL's `ppo_continuous_action` (γ 0.99, λ 0.95, 10
/// epochs of 32 minibatches, clip 0.2, lr 3e-4 annealed to 0, gradient norm 0.5, value
/// coefficient 0.5, observation and reward normalisation) with the paper's fixed identity
/// variance and an entropy coefficient that only acts when the log-std is learned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoConfig {
    /// Steps per env per iteration (a batch is this × the pool's envs).
    pub rollout_steps: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub epochs: usize,
    pub minibatches: usize,
    /// ε of the clipped surrogate.
    pub clip: f64,
    pub entropy_coef: f64,
    pub value_coef: f64,
    pub lr: f64,
    /// Anneal the learning rate linearly to 0 over `max_env_steps`.
    pub anneal_lr: bool,
    pub max_grad_norm: f64,
    /// The policy's log-std (per action dimension) at the start: 0 is the identity variance.
    pub log_std_init: f64,
    /// Learn the log-std (else it stays at `log_std_init`).
    pub learn_log_std: bool,
    /// Width of the value MLP's two tanh hidden layers.
    pub hidden: usize,
    pub normalize_obs: bool,
    pub normalize_reward: bool,
    /// Stop after this many env steps of training rollouts.
    pub max_env_steps: u64,
    /// Stop after this much training wall time, summed over resumes.
    pub max_seconds: f64,
    /// Evaluate (and checkpoint) the folded policy every this many iterations.
    pub eval_every: usize,
    /// Episodes per periodic evaluation (fixed seeds, with `behavior_variance` noise).
    pub eval_episodes: usize,
    /// σ² of the noise the periodic evaluation acts with: β's 0.5, so θ_opt is chosen for
    /// what β at α = 0 scores.
    pub behavior_variance: f64,
    pub seed: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            rollout_steps: 1024,
            gamma: 0.99,
            gae_lambda: 0.95,
            epochs: 10,
            minibatches: 32,
            clip: 0.2,
            entropy_coef: 0.0,
            value_coef: 0.5,
            lr: 3e-4,
            anneal_lr: true,
            max_grad_norm: 0.5,
            log_std_init: 0.0,
            learn_log_std: false,
            hidden: 64,
            normalize_obs: true,
            normalize_reward: true,
            max_env_steps: 1_000_000,
            // f64::MAX, not infinity: JSON has no infinity, and the state must read back.
            max_seconds: f64::MAX,
            eval_every: 5,
            eval_episodes: 20,
            behavior_variance: 0.5,
            seed: 0,
        }
    }
}

impl PpoConfig {
    /// Refuses settings that cannot train, each by name.
    pub fn check(&self, num_envs: usize) -> Result<(), DatasetError> {
        let bad = |m: String| Err(DatasetError::Config(m));
        let batch = self.rollout_steps * num_envs;
        if self.rollout_steps == 0 || self.epochs == 0 || self.minibatches == 0 {
            return bad("rollout_steps, epochs and minibatches must be at least 1".into());
        }
        if self.minibatches > batch {
            return bad(format!(
                "{} minibatches of a batch of {batch} transitions ({} steps × {num_envs} envs): at most one per transition",
                self.minibatches, self.rollout_steps
            ));
        }
        for (name, v) in [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{name} must be in [0, 1], got {v}"));
            }
        }
        for (name, v) in [
            ("clip", self.clip),
            ("lr", self.lr),
            ("max_grad_norm", self.max_grad_norm),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(format!("{name} must be positive and finite, got {v}"));
            }
        }
        if !(self.entropy_coef >= 0.0 && self.value_coef >= 0.0) {
            return bad("entropy_coef and value_coef must be ≥ 0".into());
        }
        if !self.log_std_init.is_finite() || self.hidden == 0 {
            return bad("log_std_init must be finite and hidden at least 1".into());
        }
        if self.eval_every == 0 || self.eval_episodes == 0 {
            return bad("eval_every and eval_episodes must be at least 1".into());
        }
        if !(self.behavior_variance >= 0.0 && self.behavior_variance.is_finite()) {
            return bad(format!(
                "behavior_variance must be finite and ≥ 0, got {}",
                self.behavior_variance
            ));
        }
        Ok(())
    }
}

/// Running mean and variance over batches (Chan et al.'s parallel update, as CleanRL's
/// `RunningMeanStd`), starting from a count of 1e-4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunningStat {
    pub count: f64,
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
}

impl RunningStat {
    pub fn new(dim: usize) -> Self {
        RunningStat {
            count: 1e-4,
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
        }
    }

    /// Adds `rows` rows of `x` (`rows × dim`, row-major).
    pub fn update(&mut self, x: &[f64], rows: usize) {
        let dim = self.mean.len();
        let n = rows as f64;
        for d in 0..dim {
            let bm = (0..rows).map(|r| x[r * dim + d]).sum::<f64>() / n;
            let bv = (0..rows)
                .map(|r| (x[r * dim + d] - bm).powi(2))
                .sum::<f64>()
                / n;
            let delta = bm - self.mean[d];
            let tot = self.count + n;
            let m2 = self.var[d] * self.count + bv * n + delta * delta * self.count * n / tot;
            self.mean[d] += delta * n / tot;
            self.var[d] = m2 / tot;
        }
        self.count += n;
    }

    pub fn std(&self, d: usize) -> f64 {
        (self.var[d] + 1e-8).sqrt()
    }
}

/// One periodic evaluation: the folded policy and what it scored under β's noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub iteration: usize,
    pub env_steps: u64,
    pub policy: LinearPolicy,
    pub eval_return: f64,
    pub eval_std: f64,
}

/// Everything a PPO run carries between iterations (saved whole by the CLI for `--resume`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PpoState {
    pub config: PpoConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Iterations done.
    pub iteration: usize,
    pub env_steps: u64,
    pub seconds: f64,
    /// All parameters, flat: see [`Layout`].
    pub params: Vec<f64>,
    pub adam_m: Vec<f64>,
    pub adam_v: Vec<f64>,
    pub adam_t: u64,
    pub obs_rms: RunningStat,
    pub ret_rms: RunningStat,
    /// The periodic evaluations, oldest first; the first is θ_0's.
    pub checkpoints: Vec<Checkpoint>,
}

/// Where each parameter block sits in [`PpoState::params`].
#[derive(Debug, Clone, Copy)]
pub struct Layout {
    o: usize,
    a: usize,
    h: usize,
}

impl Layout {
    fn new(o: usize, a: usize, h: usize) -> Self {
        Layout { o, a, h }
    }
    /// The policy's `W` (`a × o`), then `b` (a), then the log-std (a).
    fn w(&self) -> usize {
        0
    }
    fn b(&self) -> usize {
        self.a * self.o
    }
    fn log_std(&self) -> usize {
        self.b() + self.a
    }
    /// The value MLP: `W1` (`h × o`), `b1`, `W2` (`h × h`), `b2`, `w3` (h), `b3` (1).
    fn w1(&self) -> usize {
        self.log_std() + self.a
    }
    fn b1(&self) -> usize {
        self.w1() + self.h * self.o
    }
    fn w2(&self) -> usize {
        self.b1() + self.h
    }
    fn b2(&self) -> usize {
        self.w2() + self.h * self.h
    }
    fn w3(&self) -> usize {
        self.b2() + self.h
    }
    fn b3(&self) -> usize {
        self.w3() + self.h
    }
    fn len(&self) -> usize {
        self.b3() + 1
    }
}

/// Orthogonal rows (or columns) × `gain`, as `torch.nn.init.orthogonal_`, from [`random_init`].
fn orthogonal(rows: usize, cols: usize, gain: f64, seed: u64) -> Vec<f64> {
    random_init(cols, rows, RandomInit { gain, seed }).w
}

impl PpoState {
    /// A fresh run: the policy's mean layer orthogonal × 0.01 (CleanRL), the value MLP's
    /// layers orthogonal × √2 and × 1, zero biases, the log-std at `log_std_init`.
    pub fn new(config: &PpoConfig, obs_dim: usize, act_dim: usize) -> Self {
        let l = Layout::new(obs_dim, act_dim, config.hidden);
        let mut p = vec![0.0; l.len()];
        let s = config.seed;
        let h = config.hidden;
        p[l.w()..l.b()].copy_from_slice(&orthogonal(act_dim, obs_dim, RandomInit::PPO_GAIN, s));
        p[l.log_std()..l.w1()].fill(config.log_std_init);
        p[l.w1()..l.b1()].copy_from_slice(&orthogonal(h, obs_dim, 2f64.sqrt(), mix_seed(s, 1, 7)));
        p[l.w2()..l.b2()].copy_from_slice(&orthogonal(h, h, 2f64.sqrt(), mix_seed(s, 2, 7)));
        p[l.w3()..l.b3()].copy_from_slice(&orthogonal(1, h, 1.0, mix_seed(s, 3, 7)));
        let n = p.len();
        PpoState {
            config: config.clone(),
            obs_dim,
            act_dim,
            iteration: 0,
            env_steps: 0,
            seconds: 0.0,
            params: p,
            adam_m: vec![0.0; n],
            adam_v: vec![0.0; n],
            adam_t: 0,
            obs_rms: RunningStat::new(obs_dim),
            ret_rms: RunningStat::new(1),
            checkpoints: Vec::new(),
        }
    }

    fn layout(&self) -> Layout {
        Layout::new(self.obs_dim, self.act_dim, self.config.hidden)
    }

    /// The policy's mean, folded into `W' s + b'` on raw observations.
    pub fn policy(&self) -> LinearPolicy {
        let (l, o, a) = (self.layout(), self.obs_dim, self.act_dim);
        let mut w = vec![0.0; a * o];
        let mut b = self.params[l.b()..l.log_std()].to_vec();
        for j in 0..a {
            for i in 0..o {
                let (mu, sd) = self.norm(i);
                let wij = self.params[l.w() + j * o + i] / sd;
                w[j * o + i] = wij;
                b[j] -= wij * mu;
            }
        }
        LinearPolicy {
            obs_dim: o,
            act_dim: a,
            w,
            b,
        }
    }

    /// The best checkpoint so far (θ_opt), by its evaluation under β's noise.
    pub fn best(&self) -> Option<&Checkpoint> {
        self.checkpoints
            .iter()
            .fold(None, |best: Option<&Checkpoint>, c| match best {
                Some(b) if b.eval_return >= c.eval_return => Some(b),
                _ => Some(c),
            })
    }

    /// The current log-std per action dimension.
    pub fn log_std(&self) -> &[f64] {
        let l = self.layout();
        &self.params[l.log_std()..l.w1()]
    }

    fn norm(&self, i: usize) -> (f64, f64) {
        if self.config.normalize_obs {
            (self.obs_rms.mean[i], self.obs_rms.std(i))
        } else {
            (0.0, 1.0)
        }
    }

    fn normalize(&self, s: &[f32], out: &mut [f64]) {
        for i in 0..self.obs_dim {
            let (mu, sd) = self.norm(i);
            out[i] = (s[i] as f64 - mu) / sd;
        }
    }

    /// `W x + b` for one normalised observation.
    fn mean(&self, x: &[f64], out: &mut [f64]) {
        let (l, o) = (self.layout(), self.obs_dim);
        for j in 0..self.act_dim {
            let row = &self.params[l.w() + j * o..l.w() + (j + 1) * o];
            out[j] = self.params[l.b() + j] + row.iter().zip(x).map(|(w, x)| w * x).sum::<f64>();
        }
    }

    /// The value MLP's forward pass for one normalised observation; `h1`, `h2` get the hidden
    /// activations (for the backward pass).
    fn value_fwd(&self, x: &[f64], h1: &mut [f64], h2: &mut [f64]) -> f64 {
        let (l, o, h) = (self.layout(), self.obs_dim, self.config.hidden);
        let p = &self.params;
        for k in 0..h {
            let row = &p[l.w1() + k * o..l.w1() + (k + 1) * o];
            h1[k] = (p[l.b1() + k] + row.iter().zip(x).map(|(w, x)| w * x).sum::<f64>()).tanh();
        }
        for k in 0..h {
            let row = &p[l.w2() + k * h..l.w2() + (k + 1) * h];
            h2[k] = (p[l.b2() + k] + row.iter().zip(&*h1).map(|(w, x)| w * x).sum::<f64>()).tanh();
        }
        p[l.b3()]
            + p[l.w3()..l.b3()]
                .iter()
                .zip(&*h2)
                .map(|(w, x)| w * x)
                .sum::<f64>()
    }

    fn value(&self, x: &[f64]) -> f64 {
        let h = self.config.hidden;
        let (mut h1, mut h2) = (vec![0.0; h], vec![0.0; h]);
        self.value_fwd(x, &mut h1, &mut h2)
    }
}

/// One iteration's rollout, `T × E` transitions in time-major order.
struct Rollout {
    obs: Vec<f64>,
    act: Vec<f64>,
    logp: Vec<f64>,
    val: Vec<f64>,
    rew: Vec<f64>,
    done: Vec<bool>,
    /// V of each env's observation after the last step (the bootstrap at the cut).
    last_val: Vec<f64>,
    /// Raw returns of the episodes that ended in this rollout.
    returns: Vec<f64>,
}

/// One line of the learning curve.
#[derive(Debug, Clone, Serialize)]
pub struct IterLog {
    pub iteration: usize,
    pub env_steps: u64,
    pub seconds: f64,
    /// Mean raw return of the training episodes that ended in this iteration (NaN if none).
    pub train_return: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub eval_return: Option<f64>,
    pub eval_std: Option<f64>,
    pub best_eval: f64,
}

const LOG_2PI: f64 = 1.837_877_066_409_345_5;

/// Runs PPO from `state` until its env-step or time budget is spent: each iteration collects
/// a rollout from `pool`, computes GAE and updates; every `eval_every` iterations (and before
/// the first) it evaluates the folded policy on `eval_pool`. `on_iter` sees the state after
/// each iteration (to save it, log, show progress); an error from it stops the run.
pub fn train(
    state: &mut PpoState,
    pool: &mut VecEnv,
    eval_pool: &mut VecEnv,
    mut on_iter: impl FnMut(&PpoState, &IterLog) -> Result<(), DatasetError>,
) -> Result<(), DatasetError> {
    let cfg = state.config.clone();
    let n_envs = pool.num_envs();
    cfg.check(n_envs)?;
    let spec = pool.spec();
    if spec.obs.len() != state.obs_dim || spec.action.len() != state.act_dim {
        return Err(DatasetError::Config(format!(
            "the state is for {} observations and {} actions, the env has {} and {}",
            state.obs_dim,
            state.act_dim,
            spec.obs.len(),
            spec.action.len()
        )));
    }
    if spec.action.is_discrete() {
        return Err(DatasetError::Unsupported(
            "PPO here trains Gaussian policies: the env needs a Box action space".into(),
        ));
    }
    let eval_seeds: Vec<u64> = (0..cfg.eval_episodes as u64)
        .map(|i| periodic_eval_seed(cfg.seed).wrapping_add(i))
        .collect();
    let per_iter = (cfg.rollout_steps * n_envs) as u64;
    let total_iters = cfg.max_env_steps.div_ceil(per_iter).max(1);
    if state.checkpoints.is_empty() {
        let c = evaluate(state, eval_pool, &eval_seeds)?;
        state.checkpoints.push(c);
    }
    while state.env_steps < cfg.max_env_steps && state.seconds < cfg.max_seconds {
        let t0 = Instant::now();
        let it = state.iteration;
        let mut ro = collect(state, pool, it)?;
        let (adv, ret) = gae(&cfg, &ro, n_envs);
        let frac = if cfg.anneal_lr {
            1.0 - it as f64 / total_iters as f64
        } else {
            1.0
        };
        let stats = update(state, &mut ro, &adv, &ret, cfg.lr * frac.max(0.0), it);
        state.iteration += 1;
        state.env_steps += per_iter;
        let mut log = IterLog {
            iteration: state.iteration,
            env_steps: state.env_steps,
            seconds: 0.0,
            train_return: if ro.returns.is_empty() {
                f64::NAN
            } else {
                ro.returns.iter().sum::<f64>() / ro.returns.len() as f64
            },
            policy_loss: stats.0,
            value_loss: stats.1,
            approx_kl: stats.2,
            clip_fraction: stats.3,
            eval_return: None,
            eval_std: None,
            best_eval: f64::NAN,
        };
        let last = state.env_steps >= cfg.max_env_steps;
        if state.iteration.is_multiple_of(cfg.eval_every) || last {
            let c = evaluate(state, eval_pool, &eval_seeds)?;
            log.eval_return = Some(c.eval_return);
            log.eval_std = Some(c.eval_std);
            state.checkpoints.push(c);
        }
        log.best_eval = state.best().map_or(f64::NAN, |b| b.eval_return);
        state.seconds += t0.elapsed().as_secs_f64();
        log.seconds = state.seconds;
        on_iter(state, &log)?;
    }
    Ok(())
}

/// Evaluates the folded policy under β's noise on the fixed episode seeds.
fn evaluate(
    state: &PpoState,
    pool: &mut VecEnv,
    seeds: &[u64],
) -> Result<Checkpoint, DatasetError> {
    let policy = state.policy();
    let ev = evaluate_noisy(pool, &policy, seeds, state.config.behavior_variance)?;
    let rets: Vec<f64> = ev.iter().map(|e| e.ret).collect();
    let (mean, std, _, _) = crate::rollout::summarize(&rets);
    Ok(Checkpoint {
        iteration: state.iteration,
        env_steps: state.env_steps,
        policy,
        eval_return: mean,
        eval_std: std,
    })
}

/// `rollout_steps` steps of every env from fresh resets seeded by (seed, iteration, env).
fn collect(state: &mut PpoState, pool: &mut VecEnv, it: usize) -> Result<Rollout, DatasetError> {
    let cfg = state.config.clone();
    let (e, o, a, t_max) = (
        pool.num_envs(),
        state.obs_dim,
        state.act_dim,
        cfg.rollout_steps,
    );
    let n = t_max * e;
    let mut ro = Rollout {
        obs: vec![0.0; n * o],
        act: vec![0.0; n * a],
        logp: vec![0.0; n],
        val: vec![0.0; n],
        rew: vec![0.0; n],
        done: vec![false; n],
        last_val: vec![0.0; e],
        returns: Vec::new(),
    };
    let seeds: Vec<Option<u64>> = (0..e)
        .map(|g| Some(mix_seed(cfg.seed, it as u64 + 1, g as u64) & 0x7FFF_FFFF_FFFF_FFFF))
        .collect();
    pool.reset(&seeds)?;
    let mut rngs: Vec<rand::rngs::StdRng> = (0..e)
        .map(|g| {
            rand::rngs::StdRng::seed_from_u64(mix_seed(cfg.seed ^ 0x50_504f, it as u64, g as u64))
        })
        .collect();
    let log_std = state.log_std().to_vec();
    let sigma: Vec<f64> = log_std.iter().map(|l| l.exp()).collect();
    let logp_const = -log_std.iter().sum::<f64>() - 0.5 * a as f64 * LOG_2PI;
    let mut disc = vec![0.0f64; e];
    let mut ep_ret = vec![0.0f64; e];
    let mut raw = vec![0.0f64; e * o];
    let mut actions = vec![0.0f32; e * a];
    let mut mean = vec![0.0; a];
    let mut xf = vec![0.0; o];
    for t in 0..t_max {
        let obs = pool.obs().f32().to_vec();
        if cfg.normalize_obs {
            for (r, s) in raw.iter_mut().zip(&obs) {
                *r = *s as f64;
            }
            state.obs_rms.update(&raw, e);
        }
        for g in 0..e {
            let k = t * e + g;
            let x = &mut ro.obs[k * o..(k + 1) * o];
            state.normalize(&obs[g * o..(g + 1) * o], x);
            state.mean(x, &mut mean);
            let mut lp = logp_const;
            for j in 0..a {
                let z: f64 = StandardNormal.sample(&mut rngs[g]);
                let v = mean[j] + sigma[j] * z;
                ro.act[k * a + j] = v;
                actions[g * a + j] = v as f32;
                lp -= 0.5 * z * z;
            }
            ro.logp[k] = lp;
            ro.val[k] = state.value(x);
        }
        let out = pool.step(Actions::Box(&actions))?;
        for g in 0..e {
            let r = out.reward[g];
            ep_ret[g] += r;
            disc[g] = disc[g] * cfg.gamma + r;
            ro.done[t * e + g] = out.terminated[g] || out.truncated[g];
        }
        let scale = if cfg.normalize_reward {
            state.ret_rms.update(&disc, e);
            state.ret_rms.std(0)
        } else {
            1.0
        };
        for g in 0..e {
            let k = t * e + g;
            let r = out.reward[g];
            let mut rn = (r / scale).clamp(-10.0, 10.0);
            if out.truncated[g] && !out.terminated[g] {
                // The time limit is not the MDP's end: bootstrap from the true final state.
                state.normalize(&out.next_obs.f32()[g * o..(g + 1) * o], &mut xf);
                rn += cfg.gamma * state.value(&xf);
            }
            ro.rew[k] = rn;
            if ro.done[k] {
                ro.returns.push(ep_ret[g]);
                ep_ret[g] = 0.0;
                disc[g] = 0.0;
            }
        }
    }
    let obs = pool.obs().f32().to_vec();
    for g in 0..e {
        state.normalize(&obs[g * o..(g + 1) * o], &mut xf);
        ro.last_val[g] = state.value(&xf);
    }
    Ok(ro)
}

/// GAE(λ) advantages and the value targets (advantage + value), time-major.
fn gae(cfg: &PpoConfig, ro: &Rollout, e: usize) -> (Vec<f64>, Vec<f64>) {
    let n = ro.val.len();
    let t_max = n / e;
    let mut adv = vec![0.0; n];
    for g in 0..e {
        let mut last = 0.0;
        for t in (0..t_max).rev() {
            let k = t * e + g;
            let next_val = if t + 1 == t_max {
                ro.last_val[g]
            } else {
                ro.val[k + e]
            };
            let cont = if ro.done[k] { 0.0 } else { 1.0 };
            let delta = ro.rew[k] + cfg.gamma * next_val * cont - ro.val[k];
            last = delta + cfg.gamma * cfg.gae_lambda * cont * last;
            adv[k] = last;
        }
    }
    let ret = adv.iter().zip(&ro.val).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// `epochs` passes of minibatch Adam steps on the clipped surrogate, the value loss and the
/// entropy bonus. Returns the last epoch's mean policy loss, value loss, approximate KL
/// (`(r − 1) − log r`) and clip fraction.
fn update(
    state: &mut PpoState,
    ro: &mut Rollout,
    adv: &[f64],
    ret: &[f64],
    lr: f64,
    it: usize,
) -> (f64, f64, f64, f64) {
    let cfg = state.config.clone();
    let (l, o, a, h) = (state.layout(), state.obs_dim, state.act_dim, cfg.hidden);
    let n = ro.val.len();
    let mb = n / cfg.minibatches;
    let mut idx: Vec<usize> = (0..n).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(mix_seed(cfg.seed ^ 0x5348_5546, it as u64, 0));
    let mut grad = vec![0.0; l.len()];
    let (mut h1, mut h2) = (vec![0.0; h], vec![0.0; h]);
    let (mut dz2, mut dh1) = (vec![0.0; h], vec![0.0; h]);
    let mut mean = vec![0.0; a];
    let mut last = (0.0, 0.0, 0.0, 0.0);
    for _ in 0..cfg.epochs {
        idx.shuffle(&mut rng);
        let (mut pl, mut vl, mut kl, mut cf) = (0.0, 0.0, 0.0, 0.0);
        for chunk in idx.chunks_exact(mb) {
            grad.fill(0.0);
            let m = chunk.len() as f64;
            let am = chunk.iter().map(|&k| adv[k]).sum::<f64>() / m;
            let asd = (chunk.iter().map(|&k| (adv[k] - am).powi(2)).sum::<f64>()
                / (m - 1.0).max(1.0))
            .sqrt();
            let log_std = state.log_std().to_vec();
            let inv_var: Vec<f64> = log_std.iter().map(|s| (-2.0 * s).exp()).collect();
            for &k in chunk {
                let x = &ro.obs[k * o..(k + 1) * o];
                // The policy: log π(a|s) of the current parameters against the rollout's.
                state.mean(x, &mut mean);
                let mut logp = -log_std.iter().sum::<f64>() - 0.5 * a as f64 * LOG_2PI;
                for j in 0..a {
                    let d = ro.act[k * a + j] - mean[j];
                    logp -= 0.5 * d * d * inv_var[j];
                }
                let log_ratio = logp - ro.logp[k];
                let ratio = log_ratio.exp();
                let an = (adv[k] - am) / (asd + 1e-8);
                let pg1 = -an * ratio;
                let pg2 = -an * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
                pl += pg1.max(pg2);
                kl += (ratio - 1.0) - log_ratio;
                if (ratio - 1.0).abs() > cfg.clip {
                    cf += 1.0;
                }
                // d loss / d log π: the unclipped term's when it is the max, else 0.
                let g_logp = if pg1 >= pg2 { -an * ratio / m } else { 0.0 };
                if g_logp != 0.0 {
                    for j in 0..a {
                        let d = ro.act[k * a + j] - mean[j];
                        let g_mean = g_logp * d * inv_var[j];
                        for i in 0..o {
                            grad[l.w() + j * o + i] += g_mean * x[i];
                        }
                        grad[l.b() + j] += g_mean;
                        if cfg.learn_log_std {
                            grad[l.log_std() + j] += g_logp * (d * d * inv_var[j] - 1.0);
                        }
                    }
                }
                // The value MLP: 0.5 (V − R)², backpropagated by hand.
                let v = state.value_fwd(x, &mut h1, &mut h2);
                let err = v - ret[k];
                vl += 0.5 * err * err;
                let dv = cfg.value_coef * err / m;
                let p = &state.params;
                grad[l.b3()] += dv;
                for q in 0..h {
                    grad[l.w3() + q] += dv * h2[q];
                    dz2[q] = dv * p[l.w3() + q] * (1.0 - h2[q] * h2[q]);
                }
                dh1.fill(0.0);
                for q in 0..h {
                    let row = l.w2() + q * h;
                    for r in 0..h {
                        grad[row + r] += dz2[q] * h1[r];
                        dh1[r] += dz2[q] * p[row + r];
                    }
                    grad[l.b2() + q] += dz2[q];
                }
                for r in 0..h {
                    let dz1 = dh1[r] * (1.0 - h1[r] * h1[r]);
                    let row = l.w1() + r * o;
                    for i in 0..o {
                        grad[row + i] += dz1 * x[i];
                    }
                    grad[l.b1() + r] += dz1;
                }
            }
            // The entropy bonus: H = Σ log σ + const, so −c_H per learned log-std.
            if cfg.learn_log_std {
                for j in 0..a {
                    grad[l.log_std() + j] -= cfg.entropy_coef;
                }
            }
            adam_step(state, &mut grad, lr, cfg.max_grad_norm);
        }
        let batches = (n / mb) as f64;
        let samples = batches * mb as f64;
        last = (pl / samples, vl / samples, kl / samples, cf / samples);
    }
    last
}

/// Clips `grad` to a global norm of `max_norm`, then one Adam step (β 0.9 / 0.999, ε 1e-5 as
/// CleanRL) on every parameter.
fn adam_step(state: &mut PpoState, grad: &mut [f64], lr: f64, max_norm: f64) {
    let norm = grad.iter().map(|g| g * g).sum::<f64>().sqrt();
    if norm > max_norm {
        let s = max_norm / (norm + 1e-6);
        for g in grad.iter_mut() {
            *g *= s;
        }
    }
    state.adam_t += 1;
    let t = state.adam_t as f64;
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-5);
    let (c1, c2) = (1.0 - b1.powf(t), 1.0 - b2.powf(t));
    for (((p, m), v), g) in state
        .params
        .iter_mut()
        .zip(&mut state.adam_m)
        .zip(&mut state.adam_v)
        .zip(grad.iter())
    {
        *m = b1 * *m + (1.0 - b1) * g;
        *v = b2 * *v + (1.0 - b2) * g * g;
        *p -= lr * (*m / c1) / ((*v / c2).sqrt() + eps);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fresh_state_reads_back_equal_from_its_json() {
        let st = PpoState::new(&PpoConfig::default(), 11, 3);
        let text = serde_json::to_string(&st).unwrap();
        let back: PpoState = serde_json::from_str(&text).unwrap();
        assert_eq!(back, st);
        // The folded policy of the untrained state is its mean layer (the statistics start at
        // mean 0 and variance 1; the fold divides by √(1 + 1e-8)).
        let p = st.policy();
        for (w, m) in p.w.iter().zip(&st.params[..33]) {
            assert!((w - m).abs() <= 1e-8 * m.abs(), "{w} vs {m}");
        }
        assert!(p.b.iter().all(|b| *b == 0.0));
    }

    #[test]
    fn bad_settings_are_refused_by_name() {
        let mut c = PpoConfig {
            minibatches: 5000,
            ..PpoConfig::default()
        };
        let e = c.check(4).unwrap_err().to_string();
        assert!(e.contains("5000 minibatches of a batch of 4096"), "{e}");
        c.minibatches = 32;
        c.gamma = 1.5;
        assert!(c.check(4).unwrap_err().to_string().contains("gamma"));
        c.gamma = 0.99;
        c.behavior_variance = -1.0;
        assert!(c
            .check(4)
            .unwrap_err()
            .to_string()
            .contains("behavior_variance"));
    }
}
