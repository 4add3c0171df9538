//! Conservative Q-learning (Kumar et al. 2020), the paper's CQL baseline (C.2.5), on the same
//! critic ensemble, linear Gaussian policy, data and checkpoints as the continuation method.
//!
//! One update (after the official implementation, `CQLTrainer` on SAC, with the architecture
//! of C.2):
//! - β_ψ by maximum likelihood, as in every algorithm here (it only feeds the KL figure).
//! - Critics: `Σ_k mean (Q_k(s, a) − y)² + (regulariser)`, with the target
//!   `y = r + γ (1 − terminal) min_k Q̄_k(s', a')`, `a' ~ π(·|s')` (no entropy in the backup:
//!   the official `backup_entropy = False`; the minimum runs over all K critics of the
//!   ensemble, where the official code has two).
//!   - CQL(H), fixed weight α: `α Σ_k [mean_s log Σ_j exp(Q_k(s, a_j) − log p(a_j))
//!     − mean Q_k(s, a)]`, the log-sum-exp estimated by importance sampling over N uniform
//!     actions (`p = (2b)^−d`), N samples of π(·|s) and N samples of π(·|s') (each evaluated at
//!     s, with `p = π(a|·)`), as `_get_policy_actions` / `random_density` do.
//!   - CQL(ρ), ρ = the current policy, Lagrange: `α' Σ_k [mean_s log (1/N) Σ_n exp Q_k(s, a_n)
//!     − mean Q_k(s, a) − threshold]` with `a_n ~ π(·|s)`; α' = exp(log α') ∈ [0, 10⁶] rises
//!     while the gap exceeds the threshold (its loss is the negative of that term).
//! - Actor (SAC): `mean (α_H log π(ã|s) − min_k Q_k(s, ã))`, ã reparameterised, through a
//!   no-grad view of the critics; for the first `cql_bc_warmup` updates
//!   `mean (α_H log π(ã|s) − log π(a|s))` instead (the official `policy_eval_start`).
//!   α_H = exp(log α_H) is tuned toward the target entropy −dim(A).
//! - Target critics: Polyak.
//!
//! The scalars log α_H and log α' have their own Adam ([`ScalarAdam`]) and travel in
//! checkpoints as `cql.json`. The critics run through burn's autodiff (the fused engine does
//! the plain TD update only).

use crate::algo::{read_figures, update_figures, Learner, Noise, UpdateStats};
use crate::baselines::repeat_rows;
use crate::config::CqlVariant;
use crate::gaussian;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;
use serde::{Deserialize, Serialize};

/// Adam on one scalar (PyTorch's defaults β = (0.9, 0.999)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScalarAdam {
    pub value: f64,
    m: f64,
    v: f64,
    t: u64,
}

impl ScalarAdam {
    pub fn new(value: f64) -> Self {
        ScalarAdam {
            value,
            m: 0.0,
            v: 0.0,
            t: 0,
        }
    }
    /// One descent step on `grad` (the derivative of the loss by the value).
    pub fn step(&mut self, grad: f64, lr: f64, eps: f64) {
        self.t += 1;
        self.m = 0.9 * self.m + 0.1 * grad;
        self.v = 0.999 * self.v + 0.001 * grad * grad;
        let mh = self.m / (1.0 - 0.9f64.powi(self.t as i32));
        let vh = self.v / (1.0 - 0.999f64.powi(self.t as i32));
        self.value -= lr * mh / (vh.sqrt() + eps);
    }
    /// [`ScalarAdam::step`], then the value kept in `[lo, hi]` (the Lagrange multipliers'
    /// log ranges of BEAR, ABM and BRAC).
    pub fn step_within(&mut self, grad: f64, lr: f64, eps: f64, lo: f64, hi: f64) {
        self.step(grad, lr, eps);
        self.value = self.value.clamp(lo, hi);
    }
}

/// CQL's own state besides the networks: log α_H (SAC's entropy weight) and log α'
/// (CQL(ρ)'s Lagrange multiplier).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CqlState {
    pub log_alpha: ScalarAdam,
    pub log_alpha_prime: ScalarAdam,
}

impl Default for CqlState {
    fn default() -> Self {
        CqlState {
            log_alpha: ScalarAdam::new(0.0),
            log_alpha_prime: ScalarAdam::new(0.0),
        }
    }
}

/// How many extra random numbers one CQL update draws (uniform actions, ε at s, ε at s').
pub fn extra_noise_len(batch: usize, act_dim: usize, samples: usize) -> usize {
    3 * batch * samples * act_dim
}

/// `log Σ_j exp x_{.., j}` over the last dimension, stable: `[K, B, M] → [K, B]`.
pub fn logsumexp3(x: Tensor<3>) -> Tensor<2> {
    let m = x.clone().max_dim(2).detach(); // [K, B, 1]
    let s = (x - m.clone()).exp().sum_dim(2).log() + m;
    s.squeeze_dim::<2>(2)
}

/// CQL(H)'s regulariser per critic, `[K]`: `mean_b logsumexp_j (q_j − log p_j) − mean_b
/// q_data`, with `q_all [K, B, M]` the critics at M proposal actions per state, `log_p [B, M]`
/// the proposals' log densities (no gradient), `q_data [K, B]` at the data's actions.
pub fn cql_h_regulariser(q_all: Tensor<3>, log_p: Tensor<2>, q_data: Tensor<2>) -> Tensor<1> {
    let lse = logsumexp3(q_all - log_p.unsqueeze::<3>()); // [K, B]
    (lse - q_data).mean_dim(1).squeeze_dim::<1>(1)
}

/// CQL(ρ)'s regulariser per critic, `[K]`: `mean_b log (1/N) Σ_n exp q_n − mean_b q_data`,
/// `q_pi [K, B, N]` at N samples of ρ = π.
pub fn cql_rho_regulariser(q_pi: Tensor<3>, q_data: Tensor<2>) -> Tensor<1> {
    let n = q_pi.dims()[2] as f64;
    let lme = logsumexp3(q_pi).sub_scalar(n.ln());
    (lme - q_data).mean_dim(1).squeeze_dim::<1>(1)
}

impl Learner {
    /// One CQL update (module doc).
    pub(crate) fn update_cql(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (b, ad) = (batch.size, self.act_dim);
        let n = self.cfg.cql_samples;
        let k = self.cfg.num_critics;
        let p = self.plain.clone();
        let terms = self.policy_terms(batch, noise);
        let state = self.cql.clone().unwrap_or_default();
        let alpha_h = state.log_alpha.value.exp();

        // ── Critics' TD target: y = r + γ (1 − terminal) min_k Q̄_k(s', a'). ──
        let (s2, a2, _) = self.next_side(batch, noise, crate::monitor::Phase::BehaviorCloning);
        let q2 = self
            .target
            .forward(s2.clone(), a2)
            .min_dim(0)
            .squeeze_dim::<1>(0);
        let y = self.bootstrap(batch, q2);
        let q = self.critic.forward(terms.s.clone(), terms.a.clone()); // [K, B]
        let td = (q.clone() - y.unsqueeze::<2>()).square().mean_dim(1).sum();

        // ── The regulariser's proposal actions (plain tensors: constants for the critics). ──
        let extra = &noise.extra;
        let m = b * n * ad;
        assert!(
            extra.len() >= 3 * m,
            "CQL needs Learner::noise() (extra draws)"
        );
        let actor = self.actor.valid();
        let s_rep = repeat_rows(Tensor::from_inner(terms.s.clone().inner()), n); // [B·N, od]
        let ls = actor.log_std();
        let sample = |obs: Tensor<2>, eps: &[f32]| {
            let mu = actor.mean(obs);
            let e = self.tensor2(eps, b * n, ad, &p);
            let a = mu.clone() + ls.clone().exp().unsqueeze::<2>() * e;
            let lp = gaussian::log_prob(mu, ls.clone(), a.clone());
            (a, lp)
        };
        let (a_s, lp_s) = sample(s_rep.clone(), &extra[m..2 * m]);
        let s_ad = |t: Tensor<2>| Tensor::<2>::from_inner(t);
        let reg = match self.cfg.cql_variant {
            CqlVariant::H => {
                let s2_rep = repeat_rows(s2, n);
                let (a_s2, lp_s2) = sample(s2_rep, &extra[2 * m..3 * m]);
                let bound = self.cfg.action_bound as f32;
                let u: Vec<f32> = extra[..m].iter().map(|x| x * bound).collect();
                let a_u = self.tensor2(&u, b * n, ad, &p);
                let lp_u = Tensor::<1>::full(
                    [b * n],
                    -(ad as f64) * (2.0 * self.cfg.action_bound).ln(),
                    &p,
                );
                // One pass of the critics over all 3N proposals: rows (kind, state, sample).
                let s_all = Tensor::cat(vec![s_rep.clone(), s_rep.clone(), s_rep], 0);
                let a_all = Tensor::cat(vec![a_u, a_s, a_s2], 0);
                let q_all = self
                    .critic
                    .forward(s_ad(s_all), s_ad(a_all))
                    .reshape([k, 3, b, n])
                    .swap_dims(1, 2)
                    .reshape([k, b, 3 * n]);
                let lp = Tensor::cat(vec![lp_u, lp_s, lp_s2], 0)
                    .reshape([3, b, n])
                    .swap_dims(0, 1)
                    .reshape([b, 3 * n]);
                cql_h_regulariser(q_all, s_ad(lp), q.clone())
            }
            CqlVariant::Rho => {
                let q_pi = self
                    .critic
                    .forward(s_ad(s_rep), s_ad(a_s))
                    .reshape([k, b, n]);
                cql_rho_regulariser(q_pi, q.clone())
            }
        };
        let reg_sum = reg.clone().sum();
        let (critic_loss, alpha_prime) = match self.cfg.cql_variant {
            CqlVariant::H => (td + reg_sum.clone().mul_scalar(self.cfg.cql_alpha), None),
            CqlVariant::Rho => {
                let ap = state.log_alpha_prime.value.exp().clamp(0.0, 1e6);
                let gap = reg_sum
                    .clone()
                    .sub_scalar(self.cfg.cql_lagrange_threshold * k as f64);
                (td + gap.mul_scalar(ap), Some(ap))
            }
        };

        // ── Actor (SAC), through a no-grad view of the critics. ──
        let lp_pi = gaussian::log_prob(terms.mu.clone(), terms.log_std.clone(), terms.a_pi.clone());
        let q_pi = self
            .critic
            .clone()
            .no_grad()
            .forward(terms.s.clone(), terms.a_pi.clone()); // [K, B]
        let actor_loss = if j < self.cfg.cql_bc_warmup {
            let lp_data = gaussian::log_prob(terms.mu, terms.log_std, terms.a);
            (lp_pi.clone().mul_scalar(alpha_h) - lp_data).mean()
        } else {
            (lp_pi.clone().mul_scalar(alpha_h) - q_pi.clone().min_dim(0).squeeze_dim::<1>(0)).mean()
        };

        let figures = update_figures(
            &terms.bc_loss,
            &critic_loss,
            &actor_loss,
            q_pi,
            terms.kl,
            vec![lp_pi.detach().mean(), reg_sum.detach().div_scalar(k as f64)],
        );
        self.step_burn(terms.bc_loss + critic_loss + actor_loss, true);

        let (stats, f) = read_figures(figures);
        // The scalars: α_H toward the target entropy −dim(A), α' up while the gap is above
        // the threshold (the official losses; their derivatives by the log values).
        let mut state = state;
        let log_pi = f[6] as f64;
        let target_entropy = -(ad as f64);
        // alpha_loss = −log α_H (log π + H̄): d/d log α_H = −(log π + H̄).
        state.log_alpha.step(
            -(log_pi + target_entropy),
            self.cfg.actor_lr,
            self.cfg.adam_eps,
        );
        if let Some(ap) = alpha_prime {
            // alpha_prime_loss = −α' (gap − thr): d/d log α' = −α' (gap − thr).
            let gap = f[7] as f64 - self.cfg.cql_lagrange_threshold;
            state
                .log_alpha_prime
                .step(-ap * gap, self.cfg.critic_lr, self.cfg.adam_eps);
        }
        self.cql = Some(state);
        stats
    }
}
