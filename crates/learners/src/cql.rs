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
//! checkpoints as `cql.json`. The critics run through burn's autodiff or, on the default
//! backend, the fused CPU engine (`crate::fused`): the TD rows and the 3N·B proposal rows in
//! one pass, with the regulariser's gradient by the critics' outputs written out
//! ([`cql_gradient`]); `tests/learners/cql.rs` checks both engines against each other.

use crate::algorithm::{baseline_phase, warmup_schedule, Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, CqlVariant};
use crate::gaussian;
use crate::models::{export, PolicyExport};
use crate::monitor::{Phase, TauSchedule};
pub use crate::parts::ScalarAdam;
use crate::parts::{
    concat_rows, ensemble_figures, fused_min_view, min_over_critics, next_side, policy_terms,
    read_figures, read_json, repeat_rows, to_vec, update_figures, write_json, CriticLoss, Critics,
    Ctx, NextSide, Policies, PolicyTerms, QAtPi, POLICY_FILES,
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

/// CQL: π, β, the critic ensemble (burn's autodiff or the fused engine), and its two scalars.
pub struct Cql {
    pub ctx: Ctx,
    pub pol: Policies,
    pub critics: Critics,
    pub state: CqlState,
    /// The warm-up of `cql_bc_warmup` updates (the actor by maximum likelihood).
    pub schedule: TauSchedule,
}

/// The regulariser's proposal actions of one update, on plain tensors (constants for the
/// critics): CQL(H)'s N uniform actions, N samples of π(·|s) and N of π(·|s') (each evaluated
/// at s), or CQL(ρ)'s N samples of π(·|s). Row `i·N + j` of each kind is sample j of state i.
pub struct Proposals {
    /// The batch's states, each N times: `[B·N, od]`.
    pub s_rep: Tensor<2>,
    /// Per kind, in that order: the actions `[B·N, ad]` and their log densities `[B·N]`.
    pub kinds: Vec<(Tensor<2>, Tensor<1>)>,
}

impl Proposals {
    fn draw(ctx: &Ctx, pol: &Policies, s: &Tensor<2>, s2: &Tensor<2>, noise: &Noise) -> Self {
        let cfg = &ctx.cfg;
        let (n, ad) = (cfg.cql.samples, ctx.act_dim);
        let b = s.dims()[0];
        let p = ctx.plain.clone();
        let extra = &noise.extra;
        let m = b * n * ad;
        assert!(extra.len() >= 3 * m, "CQL needs its noise() (extra draws)");
        let actor = pol.actor.module.valid();
        let s_rep = repeat_rows(Tensor::from_inner(s.clone().inner()), n); // [B·N, od]
        let ls = actor.log_std();
        let sample = |obs: Tensor<2>, eps: &[f32]| {
            let mu = actor.mean(obs);
            let e = ctx.tensor2(eps, b * n, ad, &p);
            let a = mu.clone() + ls.clone().exp().unsqueeze::<2>() * e;
            let lp = gaussian::log_prob(mu, ls.clone(), a.clone());
            (a, lp)
        };
        let at_s = sample(s_rep.clone(), &extra[m..2 * m]);
        let kinds = match cfg.cql.variant {
            CqlVariant::H => {
                let at_s2 = sample(repeat_rows(s2.clone(), n), &extra[2 * m..3 * m]);
                let bound = cfg.action_bound as f32;
                let u: Vec<f32> = extra[..m].iter().map(|x| x * bound).collect();
                let a_u = ctx.tensor2(&u, b * n, ad, &p);
                let lp_u =
                    Tensor::<1>::full([b * n], -(ad as f64) * (2.0 * cfg.action_bound).ln(), &p);
                vec![(a_u, lp_u), at_s, at_s2]
            }
            CqlVariant::Rho => vec![at_s],
        };
        Proposals { s_rep, kinds }
    }
}

/// What the critics' part of an update hands the rest: the critics' loss (a tensor in the
/// backward pass, or the fused engine's number, already stepped), the regulariser summed over
/// the critics, the critics at ã `[K, B]` and the actor's `min_k Q_k(s, ã)` term.
struct CriticSide {
    loss: CriticLoss,
    reg_sum: Figure,
    q_pi: QAtPi,
    actor_q: Tensor<1>,
}

/// A figure of the update: still a tensor (read with the others), or a number. One lives for
/// one update, so its size does not matter.
#[allow(clippy::large_enum_variant)]
enum Figure {
    Tensor(Tensor<1>),
    Number(f64),
}

impl Cql {
    pub fn new(ctx: Ctx, seed: u64, fused: bool) -> Self {
        Cql {
            pol: Policies::init(&ctx, seed),
            critics: Critics::init(&ctx, seed, fused),
            state: CqlState::default(),
            schedule: warmup_schedule(ctx.cfg.cql.bc_warmup, ctx.cfg.tau_every),
            ctx,
        }
    }

    /// One CQL update (module doc).
    fn step(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (ctx, pol) = (&self.ctx, &mut self.pol);
        let cfg = &ctx.cfg;
        let k = cfg.num_critics;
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
        // The regulariser's weight: α for CQL(H), α' = exp(log α') ∈ [0, 10⁶] for CQL(ρ).
        let alpha_prime = match cfg.cql.variant {
            CqlVariant::H => None,
            CqlVariant::Rho => Some(state.log_alpha_prime.value.exp().clamp(0.0, 1e6)),
        };
        let next = next_side(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            Phase::BehaviorCloning,
        );
        let props = Proposals::draw(ctx, pol, &terms.s, &next.s2, noise);
        let warmup = j < cfg.cql.bc_warmup;
        let side = self
            .critics
            .cql(ctx, batch, &terms, next, &props, alpha_prime, !warmup);

        // ── Actor (SAC), through a no-grad view of the critics. ──
        let lp_pi = gaussian::log_prob(terms.mu.clone(), terms.log_std.clone(), terms.a_pi.clone());
        let actor_loss = if warmup {
            let lp_data = gaussian::log_prob(terms.mu, terms.log_std, terms.a);
            (lp_pi.clone().mul_scalar(alpha_h) - lp_data).mean()
        } else {
            (lp_pi.clone().mul_scalar(alpha_h) - side.actor_q).mean()
        };

        let (stats, [log_pi, gap]) = match (side.loss, side.q_pi, side.reg_sum) {
            (CriticLoss::InGraph(critic_loss), QAtPi::Tensor(q_pi), Figure::Tensor(reg_sum)) => {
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
                self.critics.step(&mut grads, cfg.polyak);
                read_figures::<2>(figures)
            }
            (
                CriticLoss::Stepped(critic_loss),
                QAtPi::Numbers(q_pi, k),
                Figure::Number(reg_sum),
            ) => {
                // The actor's loss in the backward pass is a surrogate with the gradient of
                // `min_k Q_k(s, ã)`; its figure is the value of the real one.
                let figures = Tensor::cat(
                    vec![
                        terms.bc_loss.clone().detach(),
                        lp_pi.clone().detach().mean(),
                        terms.kl.clone().detach().mean(),
                        actor_loss.clone().detach(),
                    ],
                    0,
                );
                let mut grads = (terms.bc_loss + actor_loss).backward();
                pol.step(&mut grads);
                self.critics.step(&mut grads, cfg.polyak);
                let f = to_vec(figures);
                let (q_mean, var_q) = ensemble_figures(&q_pi, k);
                let min_q = min_over_critics(&q_pi, k);
                let mean_min_q = min_q.iter().map(|&x| x as f64).sum::<f64>() / min_q.len() as f64;
                let log_pi = f[1] as f64;
                let stats = UpdateStats {
                    bc_loss: f[0] as f64,
                    critic_loss,
                    actor_loss: if warmup {
                        f[3] as f64
                    } else {
                        alpha_h * log_pi - mean_min_q
                    },
                    q_mean,
                    kl: f[2] as f64,
                    var_q,
                };
                (stats, [log_pi, reg_sum / k as f64])
            }
            _ => unreachable!("the figures of one engine"),
        };

        // The scalars: α_H toward the target entropy −dim(A), α' up while the gap is above
        // the threshold (the official losses; their derivatives by the log values).
        let target_entropy = -(ctx.act_dim as f64);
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

/// CQL's calls on the critic ensemble, one per engine.
impl Critics {
    /// The critics' part of one CQL update: the TD target `y = r + γ (1 − terminal) min_k
    /// Q̄_k(s', a')`, the critics at π's sample ã (before their step) for the actor, and the
    /// critics' loss `Σ_k mean (Q_k(s, a) − y)²` plus the regulariser at the proposals, weighted
    /// by α (CQL(H)) or α' (CQL(ρ), `alpha_prime`, with its threshold). burn builds the loss
    /// into the update's graph; the fused engine steps the critics on it here, with the data's
    /// and the proposals' rows in one pass, and returns the actor's term as `ã · ∂ min_k Q_k /
    /// ∂a` (the gradient of `min_k Q_k(s, ã)` by θ), when `actor_grad`.
    #[allow(clippy::too_many_arguments)]
    fn cql(
        &mut self,
        ctx: &Ctx,
        batch: &Batch,
        terms: &PolicyTerms,
        next: NextSide,
        props: &Proposals,
        alpha_prime: Option<f64>,
        actor_grad: bool,
    ) -> CriticSide {
        let cfg = &ctx.cfg;
        let (b, n, k) = (batch.size, cfg.cql.samples, cfg.num_critics);
        let (od, ad) = (ctx.obs_dim, ctx.act_dim);
        match self {
            Critics::Burn(critics) => {
                let q2 = critics
                    .target
                    .forward(next.s2, next.a2)
                    .min_dim(0)
                    .squeeze_dim::<1>(0);
                let y = ctx.bootstrap(batch, q2);
                let (td, q) = critics.td_loss(terms.s.clone(), terms.a.clone(), y); // [K, B]
                let s_ad = |t: Tensor<2>| Tensor::<2>::from_inner(t);
                let reg = match cfg.cql.variant {
                    CqlVariant::H => {
                        // One pass of the critics over all 3N proposals: rows (kind, state,
                        // sample).
                        let s_all = Tensor::cat(vec![props.s_rep.clone(); 3], 0);
                        let a_all =
                            Tensor::cat(props.kinds.iter().map(|(a, _)| a.clone()).collect(), 0);
                        let q_all = critics
                            .q()
                            .forward(s_ad(s_all), s_ad(a_all))
                            .reshape([k, 3, b, n])
                            .swap_dims(1, 2)
                            .reshape([k, b, 3 * n]);
                        let lp =
                            Tensor::cat(props.kinds.iter().map(|(_, lp)| lp.clone()).collect(), 0)
                                .reshape([3, b, n])
                                .swap_dims(0, 1)
                                .reshape([b, 3 * n]);
                        cql_h_regulariser(q_all, s_ad(lp), q.clone())
                    }
                    CqlVariant::Rho => {
                        let q_pi = critics
                            .q()
                            .forward(s_ad(props.s_rep.clone()), s_ad(props.kinds[0].0.clone()))
                            .reshape([k, b, n]);
                        cql_rho_regulariser(q_pi, q.clone())
                    }
                };
                let reg_sum = reg.sum();
                let loss = match alpha_prime {
                    None => td + reg_sum.clone().mul_scalar(cfg.cql.alpha),
                    Some(ap) => {
                        let gap = reg_sum
                            .clone()
                            .sub_scalar(cfg.cql.lagrange_threshold * k as f64);
                        td + gap.mul_scalar(ap)
                    }
                };
                let q_pi = critics
                    .no_grad()
                    .forward(terms.s.clone(), terms.a_pi.clone()); // [K, B]
                CriticSide {
                    loss: CriticLoss::InGraph(loss),
                    reg_sum: Figure::Tensor(reg_sum),
                    actor_q: q_pi.clone().min_dim(0).squeeze_dim::<1>(0),
                    q_pi: QAtPi::Tensor(q_pi),
                }
            }
            Critics::Fused(f) => {
                // The TD target through the target critics.
                let x2 = concat_rows(&batch.next_obs, od, &to_vec(next.a2), ad, b);
                let q2 = min_over_critics(&f.forward_all(&x2, b, true), k);
                let y = ctx.bootstrap_numbers(batch, &q2);
                // The actor's view, before the critics' step: ∂ min_k Q_k / ∂a at ã.
                let (q_pi, actor_q) = fused_min_view(f, ctx, batch, &terms.a_pi, actor_grad);
                // The data's rows, then every proposal row (kind, state, sample) at its state.
                let kinds = props.kinds.len();
                let obs_rep = to_vec(props.s_rep.clone());
                let mut x = concat_rows(&batch.obs, od, &batch.actions, ad, b);
                let mut lp = Vec::with_capacity(kinds * b * n);
                for (a, l) in &props.kinds {
                    x.extend(concat_rows(&obs_rep, od, &to_vec(a.clone()), ad, b * n));
                    lp.extend(to_vec(l.clone()));
                }
                // CQL(ρ)'s log-mean-exp is a log-sum-exp less ln N (no densities).
                let (weight, shift) = match alpha_prime {
                    None => (cfg.cql.alpha as f32, 0.0f64),
                    Some(ap) => (ap as f32, (n as f64).ln()),
                };
                let with_density = alpha_prime.is_none();
                let per = f.train_step_with(
                    &x,
                    b + kinds * b * n,
                    &Critics::fused_adam(ctx),
                    |_, q, dq| {
                        cql_gradient(q, dq, &y, &lp, b, n, kinds, weight, shift, with_density)
                    },
                );
                let td: f64 = per.iter().map(|t| t.0).sum();
                let reg_sum: f64 = per.iter().map(|t| t.1).sum();
                let loss = match alpha_prime {
                    None => td + cfg.cql.alpha * reg_sum,
                    Some(ap) => td + ap * (reg_sum - cfg.cql.lagrange_threshold * k as f64),
                };
                CriticSide {
                    loss: CriticLoss::Stepped(loss),
                    reg_sum: Figure::Number(reg_sum),
                    q_pi: QAtPi::Numbers(q_pi, k),
                    actor_q,
                }
            }
        }
    }
}

/// One critic's CQL loss terms and their gradient by its outputs, for the fused engine. `q`
/// holds the critic at the data's B rows, then at the proposals' rows (kind, state, sample);
/// `lp` the proposals' log densities in the same order. With `with_density`, CQL(H):
/// `reg = mean_i logsumexp_{kind, j} (q − lp) − mean_i q_data`; without, CQL(ρ):
/// `reg = mean_i (logsumexp_j q − shift) − mean_i q_data` with `shift = ln N`. The loss is
/// `td + weight · reg` with `td = mean_i (q_data − y)²`: `∂/∂q_data = (2 (q − y) − weight) /
/// B` and `∂/∂q_proposal = weight · softmax / B`. Returns `(td, reg)`.
#[allow(clippy::too_many_arguments)]
fn cql_gradient(
    q: &[f32],
    dq: &mut [f32],
    y: &[f32],
    lp: &[f32],
    b: usize,
    n: usize,
    kinds: usize,
    weight: f32,
    shift: f64,
    with_density: bool,
) -> (f64, f64) {
    let bf = b as f32;
    let (qd, qp) = q.split_at(b);
    let (dd, dp) = dq.split_at_mut(b);
    let mut td = 0.0f64;
    let mut data = 0.0f64;
    for i in 0..b {
        let d = qd[i] - y[i];
        td += (d as f64) * (d as f64);
        data += qd[i] as f64;
        dd[i] = (2.0 * d - weight) / bf;
    }
    let mut lse_sum = 0.0f64;
    let idx = |kind: usize, i: usize, j: usize| kind * b * n + i * n + j;
    for i in 0..b {
        let v = |kind: usize, j: usize| {
            let t = idx(kind, i, j);
            if with_density {
                qp[t] - lp[t]
            } else {
                qp[t]
            }
        };
        let mut m = f32::NEG_INFINITY;
        for kind in 0..kinds {
            for j in 0..n {
                m = m.max(v(kind, j));
            }
        }
        let mut sum = 0.0f32;
        for kind in 0..kinds {
            for j in 0..n {
                let e = (v(kind, j) - m).exp();
                dp[idx(kind, i, j)] = e;
                sum += e;
            }
        }
        lse_sum += (m + sum.ln()) as f64 - shift;
        let scale = weight / (bf * sum);
        for kind in 0..kinds {
            for j in 0..n {
                dp[idx(kind, i, j)] *= scale;
            }
        }
    }
    (td / b as f64, (lse_sum - data) / b as f64)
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
        self.critics.save(&self.ctx, dir)?;
        write_json(&dir.join(CQL_STATE), &self.state)
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.load(dir)?;
        self.critics.load(&self.ctx, dir)?;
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
        self.critics.push_floats(&self.ctx, &mut floats);
        Content {
            floats,
            scalars: vec![
                ("cql_log_alpha", self.state.log_alpha.value),
                ("cql_log_alpha_prime", self.state.log_alpha_prime.value),
            ],
        }
    }
}
