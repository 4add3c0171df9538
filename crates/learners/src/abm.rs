//! Advantage-weighted behavior model + SVG (Siegel et al. 2020, "Keep doing what worked"), the
//! paper's ABM+SVG baseline (C.2.3), on the same critic ensemble, linear Gaussian policy,
//! data and checkpoints as the continuation method.
//!
//! One update:
//! - β_ψ by maximum likelihood, as in every algorithm here (it only feeds the KL figure).
//! - Critics: `Σ_k mean (Q_k(s, a) − y)²` with `y = r + γ (1 − terminal) mean_k Q̄_k(s', a')`,
//!   `a' ~ π(·|s')`, on plain tensors (as CRR, `crate::crr`).
//! - The prior π_prior ([`Abm::prior`], π's linear Gaussian family): advantage-weighted
//!   maximum likelihood with ABM's binary weight `f = 1[A(s, a) ≥ 0]`,
//!   loss `−Σ_b f_b log π_prior(a_b | s_b) / max(1, Σ_b f_b)` ([`abm_prior_loss`]): the mean
//!   over the kept transitions, so the prior's step does not shrink with the fraction the
//!   filter keeps (`max(1, ·)` guards a batch that keeps none). Its Adam runs at
//!   `abm_prior_lr` (C.2.3: 0.001).
//! - Advantage, no gradient: `A(s, a) = Q(s, a) − (1/m) Σ_j Q(s, a_j)`, `a_j ~ π(·|s)`,
//!   m = `abm.samples`, `Q = mean_k Q_k` over the K = 4 critics. The ABM paper uses n-step
//!   returns of the data minus a learned V; here the advantage comes from the critics, as in
//!   CRR, since the batch holds single transitions.
//! - Policy, SVG(0) within a KL trust region to the prior (the ABM paper's MPO-style
//!   Lagrangian): `mean (−mean_k Q_k(s, ã) + η KL(π(·|s) ‖ π_prior(·|s)))`, ã = μ + σ ε
//!   reparameterised, through a no-grad view of the critics, the prior detached, the KL in
//!   closed form.
//! - η = exp(log η), log η a learned scalar (`abm_log_eta`, from 0, kept in [−10, 10]),
//!   stepped after the update by Adam at `actor_lr` on `η (ε − mean KL)` ([`eta_dual_step`]):
//!   η grows while the KL exceeds ε = `abm_epsilon`.
//! - Target critics: Polyak (update period 1). One backward pass over
//!   `bc_loss + critic_loss + prior_loss + actor_loss` serves all optimisers.
//!
//! The critics are `crate::parts::Critics`: burn's autodiff, or on the default backend the
//! fused CPU engine, which takes the critics' step on the data's rows and the actor's view at
//! ã in one pass of 2B rows (`crate::crr`'s critic side). `tests/learners/crr_abm.rs` checks
//! both engines agree.
//!
//! Where this differs from the ABM paper besides the advantage: the K = 4 critics of the
//! ensemble, their mean everywhere (the paper has one critic), and the linear Gaussian policy
//! and prior of C.2 (the paper's are MLPs). `UpdateStats::kl` is KL(π ‖ β), the figure every
//! algorithm reports, not the trust region's KL(π ‖ prior).

use crate::algorithm::{baseline_phase, warmup_schedule, Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, TrainConfig};
use crate::crr::{advantages, Want};
use crate::gaussian;
use crate::models::{export, GaussianPolicy, PolicyExport};
use crate::monitor::{Phase, TauSchedule};
use crate::parts::{
    floats_of, init_policy, policy_terms, read_figures, update_figures, Critics, Ctx, NamedScalar,
    Policies, ScalarAdam, Trained, POLICY_FILES,
};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::prelude::*;
use std::path::Path;

/// The name of log η in `scalars.json`.
pub const LOG_ETA: &str = "abm_log_eta";
/// The range log η is kept in.
pub const LOG_ETA_RANGE: (f64, f64) = (-10.0, 10.0);

/// How many extra standard normals one update draws: the advantage's m = `abm.samples`
/// actions of π per state, as CRR.
pub fn noise_len(cfg: &TrainConfig, batch: usize, act_dim: usize) -> usize {
    cfg.abm.samples * batch * act_dim
}

/// ABM's binary weights `1[A ≥ 0]`, `[B]`, with A from [`advantages`] (`q_data [B]`,
/// `q_samples [B, m]`).
pub fn abm_weights(q_data: Tensor<1>, q_samples: Tensor<2>) -> Tensor<1> {
    advantages(q_data, q_samples)
        .greater_equal_elem(0.0)
        .float()
}

/// The prior's loss `−Σ_b f_b lp_b / max(1, Σ_b f_b)`, `[1]`: `log_prob [B]` = log π_prior(a|s)
/// at the data's actions, `weights [B]` (constants).
pub fn abm_prior_loss(log_prob: Tensor<1>, weights: Tensor<1>) -> Tensor<1> {
    let kept = weights.clone().sum().clamp_min(1.0);
    (log_prob * weights).sum().neg() / kept
}

/// One dual step of log η on `loss_η = η (ε − mean KL)`: its derivative by log η is
/// `η (ε − mean KL)`, so η grows while the KL exceeds ε. Keeps log η in [`LOG_ETA_RANGE`].
pub fn eta_dual_step(log_eta: &mut ScalarAdam, mean_kl: f64, epsilon: f64, lr: f64, adam_eps: f64) {
    let eta = log_eta.value.exp();
    let (lo, hi) = LOG_ETA_RANGE;
    log_eta.step_within(eta * (epsilon - mean_kl), lr, adam_eps, lo, hi);
}

/// ABM+SVG: π, β, the critic ensemble, the prior and log η.
pub struct Abm {
    pub ctx: Ctx,
    pub pol: Policies,
    pub critics: Critics,
    /// π_prior, trained at `abm_prior_lr`.
    pub prior: Trained<GaussianPolicy>,
    pub log_eta: NamedScalar,
    pub schedule: TauSchedule,
}

impl Abm {
    /// The prior from seed + 17.
    /// With `fused` the critics run on the fused CPU engine.
    pub fn new(ctx: Ctx, seed: u64, fused: bool) -> Self {
        let prior = init_policy(&ctx, seed.wrapping_add(17));
        Abm {
            pol: Policies::init(&ctx, seed),
            critics: Critics::init(&ctx, seed, fused),
            prior: Trained::new(&ctx, prior, ctx.cfg.abm.prior_lr),
            log_eta: NamedScalar::new(LOG_ETA, 0.0),
            schedule: warmup_schedule(0, ctx.cfg.tau_every),
            ctx,
        }
    }

    /// One ABM+SVG update (module doc).
    fn step(&mut self, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (ctx, pol, critics) = (&self.ctx, &mut self.pol, &mut self.critics);
        let cfg = &ctx.cfg;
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
            ctx.cfg.abm.samples,
            Want::ActorGrad,
        );
        let w = abm_weights(side.q_data, side.q_samples);

        // ── The prior: maximum likelihood on the transitions with A ≥ 0. ──
        let prior = &self.prior.module;
        let prior_mu = prior.mean(terms.s.clone());
        let prior_ls = prior.log_std();
        let lp_prior = gaussian::log_prob(prior_mu.clone(), prior_ls.clone(), terms.a.clone());
        let prior_loss = abm_prior_loss(lp_prior, Tensor::from_inner(w.clone()));

        // ── The policy: SVG(0) with η KL(π ‖ prior), prior detached. ──
        let log_eta = self
            .log_eta
            .adam
            .value
            .clamp(LOG_ETA_RANGE.0, LOG_ETA_RANGE.1);
        let eta = log_eta.exp();
        let q_pi = Tensor::from_inner(side.q_pi.expect("asked for Q at ã")); // [K, B]
        let kl_prior = gaussian::kl(
            terms.mu.clone(),
            terms.log_std.clone(),
            prior_mu.detach(),
            prior_ls.detach(),
        );
        let actor_loss = (side.actor_q.expect("asked for the actor's term").neg()
            + kl_prior.clone().mul_scalar(eta))
        .mean();

        let figures = update_figures(
            &terms.bc_loss,
            &side.critic_loss.figure(&ctx.device),
            &actor_loss,
            q_pi,
            terms.kl.clone(),
            vec![kl_prior.detach().mean()],
        );
        let mut grads = side
            .critic_loss
            .add_to(terms.bc_loss + prior_loss + actor_loss)
            .backward();
        pol.step(&mut grads);
        critics.step(&mut grads, cfg.polyak);
        self.prior.step(&mut grads);
        let (mut stats, [kl_to_prior]) = read_figures::<1>(figures);
        if let Some(q) = side.mean_q_pi {
            // The fused engine's actor loss in the graph is a surrogate with the gradient of
            // `mean_k Q_k(s, ã)`; the figure is the value of the real one.
            stats.actor_loss = -q + eta * kl_to_prior;
        }

        // ── η's dual step on this update's KL(π ‖ prior). ──
        let (eps, lr, adam_eps) = (cfg.abm.epsilon, cfg.actor_lr, cfg.adam_eps);
        eta_dual_step(&mut self.log_eta.adam, kl_to_prior, eps, lr, adam_eps);
        stats
    }
}

impl Algorithm for Abm {
    fn algo(&self) -> Algo {
        Algo::Abm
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
        baseline_phase(Algo::Abm, phase)
    }
    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.save(dir)?;
        self.critics.save(&self.ctx, dir)?;
        self.prior.save(dir, "prior")?;
        self.log_eta.save(dir)
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.load(dir)?;
        self.critics.load(&self.ctx, dir)?;
        self.prior.load(dir, "prior")?;
        self.log_eta.load(dir)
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
        floats_of(&self.prior.module, &mut floats);
        Content {
            floats,
            scalars: vec![(LOG_ETA, self.log_eta.adam.value)],
        }
    }
}
