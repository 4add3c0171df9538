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

use crate::algorithm::{baseline_phase, warmup_schedule, Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, CqlVariant};
use crate::gaussian;
use crate::models::{export, PolicyExport};
use crate::monitor::{Phase, TauSchedule};
pub use crate::parts::ScalarAdam;
use crate::parts::{
    next_side, policy_terms, read_figures, read_json, repeat_rows, update_figures, write_json,
    BurnCritics, Ctx, Policies, POLICY_FILES,
};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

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

/// CQL's file of [`CqlState`] in a checkpoint.
const CQL_STATE: &str = "cql.json";

/// CQL: π, β, the critic ensemble on burn's autodiff, and its two scalars.
pub struct Cql {
    pub ctx: Ctx,
    pub pol: Policies,
    pub critics: BurnCritics,
    pub state: CqlState,
    /// The warm-up of `cql_bc_warmup` updates (the actor by maximum likelihood).
    pub schedule: TauSchedule,
}

impl Cql {
    pub fn new(ctx: Ctx, seed: u64) -> Self {
        Cql {
            pol: Policies::init(&ctx, seed),
            critics: BurnCritics::init(&ctx, seed),
            state: CqlState::default(),
            schedule: warmup_schedule(ctx.cfg.cql.bc_warmup, ctx.cfg.tau_every),
            ctx,
        }
    }

    /// One CQL update (module doc).
    fn step(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (ctx, pol, critics) = (&self.ctx, &mut self.pol, &mut self.critics);
        let (b, ad) = (batch.size, ctx.act_dim);
        let cfg = &ctx.cfg;
        let n = cfg.cql.samples;
        let k = cfg.num_critics;
        let p = ctx.plain.clone();
        let terms = policy_terms(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            true,
        );
        let mut state = self.state.clone();
        let alpha_h = state.log_alpha.value.exp();

        // ── Critics' TD target: y = r + γ (1 − terminal) min_k Q̄_k(s', a'). ──
        let next = next_side(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            Phase::BehaviorCloning,
        );
        let s2 = next.s2;
        let q2 = critics
            .target
            .forward(s2.clone(), next.a2)
            .min_dim(0)
            .squeeze_dim::<1>(0);
        let y = ctx.bootstrap(batch, q2);
        let (td, q) = critics.td_loss(terms.s.clone(), terms.a.clone(), y); // q: [K, B]

        // ── The regulariser's proposal actions (plain tensors: constants for the critics). ──
        let extra = &noise.extra;
        let m = b * n * ad;
        assert!(extra.len() >= 3 * m, "CQL needs its noise() (extra draws)");
        let actor = pol.actor.module.valid();
        let s_rep = repeat_rows(Tensor::from_inner(terms.s.clone().inner()), n); // [B·N, od]
        let ls = actor.log_std();
        let sample = |obs: Tensor<2>, eps: &[f32]| {
            let mu = actor.mean(obs);
            let e = ctx.tensor2(eps, b * n, ad, &p);
            let a = mu.clone() + ls.clone().exp().unsqueeze::<2>() * e;
            let lp = gaussian::log_prob(mu, ls.clone(), a.clone());
            (a, lp)
        };
        let (a_s, lp_s) = sample(s_rep.clone(), &extra[m..2 * m]);
        let s_ad = |t: Tensor<2>| Tensor::<2>::from_inner(t);
        let reg = match cfg.cql.variant {
            CqlVariant::H => {
                let s2_rep = repeat_rows(s2, n);
                let (a_s2, lp_s2) = sample(s2_rep, &extra[2 * m..3 * m]);
                let bound = cfg.action_bound as f32;
                let u: Vec<f32> = extra[..m].iter().map(|x| x * bound).collect();
                let a_u = ctx.tensor2(&u, b * n, ad, &p);
                let lp_u =
                    Tensor::<1>::full([b * n], -(ad as f64) * (2.0 * cfg.action_bound).ln(), &p);
                // One pass of the critics over all 3N proposals: rows (kind, state, sample).
                let s_all = Tensor::cat(vec![s_rep.clone(), s_rep.clone(), s_rep], 0);
                let a_all = Tensor::cat(vec![a_u, a_s, a_s2], 0);
                let q_all = critics
                    .q()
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
                let q_pi = critics
                    .q()
                    .forward(s_ad(s_rep), s_ad(a_s))
                    .reshape([k, b, n]);
                cql_rho_regulariser(q_pi, q.clone())
            }
        };
        let reg_sum = reg.clone().sum();
        let (critic_loss, alpha_prime) = match cfg.cql.variant {
            CqlVariant::H => (td + reg_sum.clone().mul_scalar(cfg.cql.alpha), None),
            CqlVariant::Rho => {
                let ap = state.log_alpha_prime.value.exp().clamp(0.0, 1e6);
                let gap = reg_sum
                    .clone()
                    .sub_scalar(cfg.cql.lagrange_threshold * k as f64);
                (td + gap.mul_scalar(ap), Some(ap))
            }
        };

        // ── Actor (SAC), through a no-grad view of the critics. ──
        let lp_pi = gaussian::log_prob(terms.mu.clone(), terms.log_std.clone(), terms.a_pi.clone());
        let q_pi = critics
            .no_grad()
            .forward(terms.s.clone(), terms.a_pi.clone()); // [K, B]
        let actor_loss = if j < cfg.cql.bc_warmup {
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
        let mut grads = (terms.bc_loss + critic_loss + actor_loss).backward();
        pol.step(&mut grads);
        critics.step(&mut grads, cfg.polyak);

        let (stats, [log_pi, gap]) = read_figures::<2>(figures);
        // The scalars: α_H toward the target entropy −dim(A), α' up while the gap is above
        // the threshold (the official losses; their derivatives by the log values).
        let target_entropy = -(ad as f64);
        // alpha_loss = −log α_H (log π + H̄): d/d log α_H = −(log π + H̄).
        state
            .log_alpha
            .step(-(log_pi + target_entropy), cfg.actor_lr, cfg.adam_eps);
        if let Some(ap) = alpha_prime {
            // alpha_prime_loss = −α' (gap − thr): d/d log α' = −α' (gap − thr).
            let gap = gap - cfg.cql.lagrange_threshold;
            state
                .log_alpha_prime
                .step(-ap * gap, cfg.critic_lr, cfg.adam_eps);
        }
        self.state = state;
        stats
    }
}

impl Algorithm for Cql {
    fn algo(&self) -> Algo {
        Algo::Cql
    }
    fn noise(&self) -> Noise {
        let cfg = &self.ctx.cfg;
        let (b, ad, n) = (cfg.batch_size, self.ctx.act_dim, cfg.cql.samples);
        let mut noise = Noise::with_extra(b, ad, extra_noise_len(b, ad, n));
        noise.extra_uniform = b * n * ad;
        noise
    }
    fn update(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        self.step(j, batch, noise)
    }
    fn schedule(&self) -> &TauSchedule {
        &self.schedule
    }
    fn schedule_mut(&mut self) -> &mut TauSchedule {
        &mut self.schedule
    }
    fn phase_name(&self, phase: Phase) -> String {
        baseline_phase(Algo::Cql, phase)
    }
    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.save(dir)?;
        self.critics.save(dir)?;
        write_json(&dir.join(CQL_STATE), &self.state)
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.load(dir)?;
        self.critics.load(dir)?;
        self.state = read_json(dir, CQL_STATE)?;
        Ok(())
    }
    fn acting_files(&self) -> &'static [&'static str] {
        &POLICY_FILES
    }
    fn actor(&self) -> Option<PolicyExport> {
        Some(export(&self.pol.actor.module))
    }
    fn behavior(&self) -> PolicyExport {
        export(&self.pol.behavior.module)
    }
    fn content(&self) -> Content {
        let mut floats = Vec::new();
        self.pol.push_floats(&mut floats);
        self.critics.push_floats(&mut floats);
        Content {
            floats,
            scalars: vec![
                ("cql_log_alpha", self.state.log_alpha.value),
                ("cql_log_alpha_prime", self.state.log_alpha_prime.value),
            ],
        }
    }
}
