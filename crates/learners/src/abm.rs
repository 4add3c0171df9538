//! Advantage-weighted behavior model + SVG (Siegel et al. 2020, "Keep doing what worked"), the
//! paper's ABM+SVG baseline (C.2.3), on the same critic ensemble, linear Gaussian policy,
//! data and checkpoints as the continuation method.
//!
//! One update:
//! - β_ψ by maximum likelihood, as in every algorithm here (it only feeds the KL figure).
//! - Critics: `Σ_k mean (Q_k(s, a) − y)²` with `y = r + γ (1 − terminal) mean_k Q̄_k(s', a')`,
//!   `a' ~ π(·|s')`, on plain tensors (as CRR, `crate::crr`).
//! - The prior π_prior (`Extra::prior`, π's linear Gaussian family): advantage-weighted
//!   maximum likelihood with ABM's binary weight `f = 1[A(s, a) ≥ 0]`,
//!   loss `−Σ_b f_b log π_prior(a_b | s_b) / max(1, Σ_b f_b)` ([`abm_prior_loss`]): the mean
//!   over the kept transitions, so the prior's step does not shrink with the fraction the
//!   filter keeps (`max(1, ·)` guards a batch that keeps none). Its Adam runs at
//!   `abm_prior_lr` (C.2.3: 0.001).
//! - Advantage, no gradient: `A(s, a) = Q(s, a) − (1/m) Σ_j Q(s, a_j)`, `a_j ~ π(·|s)`,
//!   m = `crr_samples`, `Q = mean_k Q_k` over the K = 4 critics. The ABM paper uses n-step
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
//!   `bc_loss + critic_loss + prior_loss + actor_loss` serves all optimisers
//!   (`Learner::step_burn`).
//!
//! Where this differs from the ABM paper besides the advantage: the K = 4 critics of the
//! ensemble, their mean everywhere (the paper has one critic), and the linear Gaussian policy
//! and prior of C.2 (the paper's are MLPs). `UpdateStats::kl` is KL(π ‖ β), the figure every
//! algorithm reports, not the trust region's KL(π ‖ prior).

use crate::algo::{read_figures, update_figures, Learner, Noise, UpdateStats};
use crate::config::TrainConfig;
use crate::cql::ScalarAdam;
use crate::crr::advantages;
use crate::gaussian;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;

/// The name of log η in `Extra::scalars`.
pub const LOG_ETA: &str = "abm_log_eta";
/// The range log η is kept in.
pub const LOG_ETA_RANGE: (f64, f64) = (-10.0, 10.0);

/// How many extra standard normals one update draws: the advantage's m = `crr_samples`
/// actions of π per state, as CRR.
pub fn noise_len(cfg: &TrainConfig, batch: usize, act_dim: usize) -> usize {
    crate::crr::noise_len(cfg, batch, act_dim)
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

impl Learner {
    /// One ABM+SVG update (module doc).
    pub(crate) fn update_abm(&mut self, _j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        let terms = self.policy_terms(batch, noise);
        let side = self.crr_critic_side(batch, noise, &terms, false);
        let w = abm_weights(side.q_data, side.q_samples);

        // ── The prior: maximum likelihood on the transitions with A ≥ 0. ──
        let prior = self.extra.prior.as_ref().expect("ABM has a prior");
        let prior_mu = prior.mean(terms.s.clone());
        let prior_ls = prior.log_std();
        let lp_prior = gaussian::log_prob(prior_mu.clone(), prior_ls.clone(), terms.a.clone());
        let prior_loss = abm_prior_loss(lp_prior, Tensor::from_inner(w.clone()));

        // ── The policy: SVG(0) with η KL(π ‖ prior), prior detached. ──
        let log_eta = self
            .extra
            .scalar_value(LOG_ETA, 0.0)
            .clamp(LOG_ETA_RANGE.0, LOG_ETA_RANGE.1);
        let eta = log_eta.exp();
        let q_pi = self
            .critic
            .clone()
            .no_grad()
            .forward(terms.s.clone(), terms.a_pi.clone()); // [K, B]
        let kl_prior = gaussian::kl(
            terms.mu.clone(),
            terms.log_std.clone(),
            prior_mu.detach(),
            prior_ls.detach(),
        );
        let actor_loss = (q_pi.clone().mean_dim(0).squeeze_dim::<1>(0).neg()
            + kl_prior.clone().mul_scalar(eta))
        .mean();

        let figures = update_figures(
            &terms.bc_loss,
            &side.critic_loss,
            &actor_loss,
            q_pi,
            terms.kl.clone(),
            vec![kl_prior.detach().mean()],
        );
        self.step_burn(
            terms.bc_loss + side.critic_loss + prior_loss + actor_loss,
            true,
        );
        let (stats, f) = read_figures(figures);

        // ── η's dual step on this update's KL(π ‖ prior). ──
        let (eps, lr, adam_eps) = (self.cfg.abm_epsilon, self.cfg.actor_lr, self.cfg.adam_eps);
        eta_dual_step(
            self.extra.scalar(LOG_ETA, 0.0),
            f[6] as f64,
            eps,
            lr,
            adam_eps,
        );
        stats
    }
}
