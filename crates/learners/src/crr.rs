//! Critic-regularised regression (Wang et al. 2020), the paper's CRR baseline (C.2.4), in its
//! 'mean exp' variant, on the same critic ensemble, linear Gaussian policy, data and
//! checkpoints as the continuation method.
//!
//! One update:
//! - β_ψ by maximum likelihood, as in every algorithm here (it only feeds the KL figure).
//! - Critics: `Σ_k mean (Q_k(s, a) − y)²` with `y = r + γ (1 − terminal) mean_k Q̄_k(s', a')`,
//!   `a' ~ π(·|s')`, on plain tensors. The paper keeps this non-distributional critic for every
//!   method (the CRR paper's is distributional).
//! - Advantage, no gradient: `A(s, a) = Q(s, a) − (1/m) Σ_j Q(s, a_j)`, `a_j ~ π(·|s)`,
//!   m = `crr.samples` (4, as the CRR paper), with `Q = mean_k Q_k` the mean of the K = 4
//!   critics of the ensemble (the CRR paper has one critic).
//! - Weight 'exp': `f = min(exp(A / β), crr_max_weight)` ([`crr_weights`]; β = `crr_beta`,
//!   the clip 20 of the CRR paper).
//! - Actor: `−mean_b f_b log π(a_b | s_b)` on the data's actions, f a constant (weighted
//!   maximum likelihood; the policy is the paper's linear Gaussian of C.2, where the CRR paper
//!   has an MLP).
//! - Target critics: Polyak (update period 1), in the one backward pass and optimiser steps of
//!   the update.
//!
//! The advantage's baseline sees the critics before this update's step, like the TD target.
//! The critics are [`Critics`]: burn's autodiff, or on the default backend the fused CPU
//! engine (`crate::fused`: the target critics at (s', a'), one forward pass of the online
//! critics over the m·B samples and ã, then their step on the data's rows, whose forward pass
//! gives Q(s, a) before the step). `tests/learners/crr_abm.rs` checks both engines agree.

use crate::algorithm::{baseline_phase, warmup_schedule, Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, TrainConfig};
use crate::fused::FusedCritics;
use crate::gaussian;
use crate::models::{export, PolicyExport};
use crate::monitor::{Phase, TauSchedule};
use crate::parts::{
    concat_rows, ensemble_figures, fused_td_step, next_side, policy_terms, read_figures,
    repeat_rows, to_vec, update_figures, BurnCritics, CriticLoss, Critics, Ctx, Draws, Policies,
    PolicyTerms, POLICY_FILES,
};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;
use std::path::Path;

/// How many extra standard normals one update draws: m = `crr.samples` actions of π per state
/// for the advantage's baseline.
pub fn noise_len(cfg: &TrainConfig, batch: usize, act_dim: usize) -> usize {
    cfg.crr.samples * batch * act_dim
}

/// `A = q_data − mean_j q_samples[·, j]`: `q_data [B]` at the data's actions, `q_samples [B, m]`
/// at m samples of π per state.
pub fn advantages(q_data: Tensor<1>, q_samples: Tensor<2>) -> Tensor<1> {
    q_data - q_samples.mean_dim(1).squeeze_dim::<1>(1)
}

/// CRR's 'exp' weights `min(exp(A / β), max_weight)`, `[B]`, with A from [`advantages`].
/// Computed as `exp(min(A / β, ln max_weight))` (no overflow for small β).
pub fn crr_weights(
    q_data: Tensor<1>,
    q_samples: Tensor<2>,
    beta: f64,
    max_weight: f64,
) -> Tensor<1> {
    advantages(q_data, q_samples)
        .div_scalar(beta)
        .clamp_max(max_weight.ln())
        .exp()
}

/// The critic side CRR and ABM share (`crate::abm` uses it too).
pub(crate) struct CriticSide {
    /// `Σ_k mean (Q_k(s, a) − y)²`: in the graph (burn), or its value (fused, stepped).
    pub(crate) critic_loss: CriticLoss,
    /// `mean_k Q_k(s, a)` at the data's actions, plain `[B]`.
    pub(crate) q_data: Tensor<1>,
    /// `mean_k Q_k(s, a_j)`, `a_j ~ π(·|s)`, plain `[B, m]`.
    pub(crate) q_samples: Tensor<2>,
    /// `Q_k(s, ã)` at π's reparameterised sample, plain `[K, B]`, when asked for.
    pub(crate) q_pi: Option<Tensor<2>>,
    /// With [`Want::ActorGrad`]: the actor's term `mean_k Q_k(s, ã)` through a no-grad view
    /// (burn), or the surrogate `ã · ∂ mean_k Q_k / ∂a` with its gradient (fused).
    pub(crate) actor_q: Option<Tensor<1>>,
    /// The fused engine's `mean Q(s, ã)`, the value its surrogate stands for.
    pub(crate) mean_q_pi: Option<f64>,
}

/// What the critic side computes at ã besides the TD step and the advantage's baseline.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Want {
    /// `Q_k(s, ã)` for the figures (CRR).
    QAtPi,
    /// `Q_k(s, ã)` and the actor's term through the critics (ABM's SVG(0)).
    ActorGrad,
}

/// The critics' TD loss on the mean of the target critics at `a' ~ π(·|s')`, and the critics
/// (before this update's step) at the data's actions and at m samples of π per
/// state (drawn from `noise.extra`), and with `with_pi` at `terms.a_pi` (one plain pass of the
/// critics over the samples and ã). CRR's and ABM's critic side.
#[allow(clippy::too_many_arguments)] // the parts of one update, each used
pub(crate) fn critic_side(
    ctx: &Ctx,
    pol: &Policies,
    critics: &BurnCritics,
    batch: &Batch,
    noise: &Noise,
    terms: &PolicyTerms,
    m: usize,
    with_pi: bool,
) -> CriticSide {
    let b = batch.size;
    let k = ctx.cfg.num_critics;

    // ── y = r + γ (1 − terminal) mean_k Q̄_k(s', a'). ──
    let next = next_side(
        ctx,
        &pol.actor.module,
        &pol.behavior.module,
        batch,
        noise,
        Phase::BehaviorCloning,
    );
    let q2 = critics
        .target
        .forward(next.s2, next.a2)
        .mean_dim(0)
        .squeeze_dim::<1>(0);
    let y = ctx.bootstrap(batch, q2);
    let (critic_loss, q) = critics.td_loss(terms.s.clone(), terms.a.clone(), y); // q: [K, B]

    // ── The baseline's samples a_j = μ(s) + σ ε_j, rows (state, sample). ──
    let s = terms.s.clone().inner();
    let (s_rep, a_j) = baseline_samples(ctx, pol, &s, noise, m);
    let (s_all, a_all) = baseline_rows(s_rep, a_j, s, terms, with_pi);
    let q_all = critics.q().valid().forward(s_all, a_all); // [K, B·m (+ B)]
    let q_samples = q_all
        .clone()
        .slice([0..k, 0..b * m])
        .mean_dim(0)
        .reshape([b, m]);
    let q_pi = with_pi.then(|| q_all.slice([0..k, b * m..b * m + b]));
    CriticSide {
        critic_loss: CriticLoss::InGraph(critic_loss),
        q_data: q.detach().inner().mean_dim(0).squeeze_dim::<1>(0),
        q_samples,
        q_pi,
        actor_q: None,
        mean_q_pi: None,
    }
}

/// The baseline's samples a_j = μ(s) + σ ε_j at rows (state, sample), `[B·m, A]` from
/// `eps`, on plain tensors.
fn baseline_samples(
    ctx: &Ctx,
    pol: &Policies,
    s: &Tensor<2>,
    noise: &Noise,
    m: usize,
) -> (Tensor<2>, Tensor<2>) {
    let (b, ad) = (s.dims()[0], ctx.act_dim);
    let mut d = Draws::new(&noise.extra);
    let eps = ctx.tensor2(d.take(b * m * ad), b * m, ad, &ctx.plain);
    let actor = pol.actor.module.valid();
    let s_rep = repeat_rows(s.clone(), m);
    let a_j = actor.mean(s_rep.clone()) + actor.log_std().exp().unsqueeze::<2>() * eps;
    (s_rep, a_j)
}

/// The rows the critics see for the baseline: the m·B samples, then (with `with_pi`) ã.
fn baseline_rows(
    s_rep: Tensor<2>,
    a_j: Tensor<2>,
    s: Tensor<2>,
    terms: &PolicyTerms,
    with_pi: bool,
) -> (Tensor<2>, Tensor<2>) {
    if with_pi {
        (
            Tensor::cat(vec![s_rep, s], 0),
            Tensor::cat(vec![a_j, terms.a_pi.clone().inner()], 0),
        )
    } else {
        (s_rep, a_j)
    }
}

impl Critics {
    /// CRR's and ABM's critic side ([`critic_side`]) on either engine, with what `want` asks
    /// for at ã.
    #[allow(clippy::too_many_arguments)] // the parts of one update, each used
    pub(crate) fn crr_side(
        &mut self,
        ctx: &Ctx,
        pol: &Policies,
        batch: &Batch,
        noise: &Noise,
        terms: &PolicyTerms,
        m: usize,
        want: Want,
    ) -> CriticSide {
        let f = match self {
            Critics::Burn(c) if want == Want::QAtPi => {
                return critic_side(ctx, pol, c, batch, noise, terms, m, true)
            }
            Critics::Burn(c) => {
                let mut side = critic_side(ctx, pol, c, batch, noise, terms, m, false);
                let q_pi = c.no_grad().forward(terms.s.clone(), terms.a_pi.clone()); // [K, B]
                side.actor_q = Some(q_pi.clone().mean_dim(0).squeeze_dim::<1>(0));
                side.q_pi = Some(q_pi.detach().inner());
                return side;
            }
            Critics::Fused(f) => f,
        };
        if want == Want::ActorGrad {
            return fused_actor_side(f, ctx, pol, batch, noise, terms, m);
        }
        let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
        let k = f.num_critics();
        let p = ctx.plain.clone();
        // ── y = r + γ (1 − terminal) mean_k Q̄_k(s', a'). ──
        let y = fused_td_target(f, ctx, pol, batch, noise);
        // ── The critics before their step at the m·B samples and at ã, one pass. ──
        let s = terms.s.clone().inner();
        let (s_rep, a_j) = baseline_samples(ctx, pol, &s, noise, m);
        let (s_all, a_all) = baseline_rows(s_rep, a_j, s, terms, true);
        let rows = b * m + b;
        let x_all = concat_rows(&to_vec(s_all), od, &to_vec(a_all), ad, rows);
        let q_all = f.forward_all(&x_all, rows, false); // k-major [K × rows]
        let q_samples = mean_over_critics(&q_all, k, rows, b * m);
        let mut q_pi = vec![0.0f32; k * b];
        for c in 0..k {
            q_pi[c * b..(c + 1) * b].copy_from_slice(&q_all[c * rows + b * m..(c + 1) * rows]);
        }
        // ── The step on Σ_k mean (Q_k(s, a) − y)², with Q_k(s, a) before it. ──
        let critic_loss = fused_td_step(f, ctx, batch, &y);
        let q_data = f.last_mean(b);
        CriticSide {
            critic_loss: CriticLoss::Stepped(critic_loss),
            q_data: Tensor::from_data(TensorData::new(q_data, [b]), &p),
            q_samples: Tensor::from_data(TensorData::new(q_samples, [b, m]), &p),
            q_pi: Some(Tensor::from_data(TensorData::new(q_pi, [k, b]), &p)),
            actor_q: None,
            mean_q_pi: None,
        }
    }
}

/// `mean_k q_{k, r}` of the first `first` rows of a k-major `[K × rows]`.
fn mean_over_critics(q: &[f32], k: usize, rows: usize, first: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; first];
    for c in 0..k {
        for (acc, v) in out.iter_mut().zip(&q[c * rows..c * rows + first]) {
            *acc += v / k as f32;
        }
    }
    out
}

/// `y = r + γ (1 − terminal) mean_k Q̄_k(s', a')` on the fused engine's target critics.
fn fused_td_target(
    f: &mut FusedCritics,
    ctx: &Ctx,
    pol: &Policies,
    batch: &Batch,
    noise: &Noise,
) -> Vec<f32> {
    let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
    let next = next_side(
        ctx,
        &pol.actor.module,
        &pol.behavior.module,
        batch,
        noise,
        Phase::BehaviorCloning,
    );
    let x2 = concat_rows(&batch.next_obs, od, &to_vec(next.a2), ad, b);
    ctx.bootstrap_numbers(batch, &f.target_mean(&x2))
}

/// ABM's critic side on the fused engine: the TD target, the critics (before their step) at
/// the m·B samples, then one pass of 2B rows that takes the critics' step on the data's rows
/// and the actor's view at ã (`FusedCritics::train_step_and_input_grad`).
fn fused_actor_side(
    f: &mut FusedCritics,
    ctx: &Ctx,
    pol: &Policies,
    batch: &Batch,
    noise: &Noise,
    terms: &PolicyTerms,
    m: usize,
) -> CriticSide {
    let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
    let k = f.num_critics();
    let p = ctx.plain.clone();
    let y = fused_td_target(f, ctx, pol, batch, noise);
    let s = terms.s.clone().inner();
    let (s_rep, a_j) = baseline_samples(ctx, pol, &s, noise, m);
    let x_j = concat_rows(&to_vec(s_rep), od, &to_vec(a_j), ad, b * m);
    let q_samples = mean_over_critics(&f.forward_all(&x_j, b * m, false), k, b * m, b * m);
    let x = concat_rows(&batch.obs, od, &batch.actions, ad, b);
    let x_pi = concat_rows(&batch.obs, od, &to_vec(terms.a_pi.clone().inner()), ad, b);
    let (loss, q_pi, g) = f.train_step_and_input_grad(&x, &y, &x_pi, od, &Critics::fused_adam(ctx));
    let q_data = f.last_mean(b);
    let (mean_q_pi, _) = ensemble_figures(&q_pi, k);
    CriticSide {
        critic_loss: CriticLoss::Stepped(loss),
        q_data: Tensor::from_data(TensorData::new(q_data, [b]), &p),
        q_samples: Tensor::from_data(TensorData::new(q_samples, [b, m]), &p),
        q_pi: Some(Tensor::from_data(TensorData::new(q_pi, [k, b]), &p)),
        actor_q: Some(ctx.actor_surrogate(&terms.a_pi, &g)),
        mean_q_pi: Some(mean_q_pi),
    }
}

/// CRR: π, β and the critic ensemble.
pub struct Crr {
    pub ctx: Ctx,
    pub pol: Policies,
    pub critics: Critics,
    pub schedule: TauSchedule,
}

impl Crr {
    /// With `fused` the critics run on the fused CPU engine.
    pub fn new(ctx: Ctx, seed: u64, fused: bool) -> Self {
        Crr {
            pol: Policies::init(&ctx, seed),
            critics: Critics::init(&ctx, seed, fused),
            schedule: warmup_schedule(0, ctx.cfg.tau_every),
            ctx,
        }
    }

    /// One CRR update (module doc).
    fn step(&mut self, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (ctx, pol, critics) = (&self.ctx, &mut self.pol, &mut self.critics);
        let terms = policy_terms(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            true,
        );
        let side = critics.crr_side(
            ctx,
            pol,
            batch,
            noise,
            &terms,
            ctx.cfg.crr.samples,
            Want::QAtPi,
        );
        let f = crr_weights(
            side.q_data,
            side.q_samples,
            ctx.cfg.crr.beta,
            ctx.cfg.crr.max_weight,
        );
        // ── Actor: weighted maximum likelihood of the data's actions, f a constant. ──
        let lp = gaussian::log_prob(terms.mu.clone(), terms.log_std.clone(), terms.a.clone());
        let actor_loss = (lp * Tensor::from_inner(f)).mean().neg();

        let q_pi = Tensor::from_inner(side.q_pi.expect("asked for Q at ã"));
        let figures = update_figures(
            &terms.bc_loss,
            &side.critic_loss.figure(&ctx.device),
            &actor_loss,
            q_pi,
            terms.kl.clone(),
            vec![],
        );
        let mut grads = side
            .critic_loss
            .add_to(terms.bc_loss + actor_loss)
            .backward();
        pol.step(&mut grads);
        critics.step(&mut grads, ctx.cfg.polyak);
        read_figures::<0>(figures).0
    }
}

impl Algorithm for Crr {
    fn algo(&self) -> Algo {
        Algo::Crr
    }
    fn noise(&self) -> Noise {
        let cfg = &self.ctx.cfg;
        let ad = self.ctx.act_dim;
        Noise::with_extra(cfg.batch_size, ad, noise_len(cfg, cfg.batch_size, ad))
    }
    fn update(&mut self, _j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        self.step(batch, noise)
    }
    fn schedule(&self) -> &TauSchedule {
        &self.schedule
    }
    fn schedule_mut(&mut self) -> &mut TauSchedule {
        &mut self.schedule
    }
    fn phase_name(&self, phase: Phase) -> String {
        baseline_phase(Algo::Crr, phase)
    }
    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.save(dir)?;
        self.critics.save(&self.ctx, dir)
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.load(dir)?;
        self.critics.load(&self.ctx, dir)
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
            scalars: Vec::new(),
        }
    }
}
