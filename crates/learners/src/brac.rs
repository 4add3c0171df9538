//! Behavior-regularised actor critic (Wu, Tucker and Nachum 2019), the paper's BRAC baseline
//! (C.2.7): value penalty and policy regularisation, the KL divergence in its primal form
//! estimated from samples, with a fixed or an adaptive weight α.
//!
//! After the official implementation (`behavior_regularized_offline_rl`, agent `brac_primal`),
//! on the paper's architecture (C.2: K = 4 critics 400-300, linear Gaussian π, Adam 1e-3):
//! - **Phase 1** (`brac_behavior_updates`, C.2.7: 30K): the behavior model β_ψ alone, by
//!   maximum likelihood on the data's actions; π and the critics wait.
//! - **Phase 2**: β_ψ frozen. With `D̂(s) = (1/n) Σ_j [log π(a_j|s) − log β(a_j|s)]`,
//!   `a_j ~ π(·|s)`, n = `brac_kl_samples` (C.2.7: 4):
//!   - critics (value penalty): `y = r + γ (1 − terminal) (min_k Q̄_k(s', a') − α D̂(s'))`,
//!     `a' ~ π(·|s')` (the official `ensemble_q_lambda = 1`: the minimum over the ensemble);
//!   - actor (policy regularisation): `mean (−min_k Q_k(s, ã) + α D̂(s))`, ã and the a_j
//!     reparameterised, through a no-grad view of the critics;
//!   - α: fixed (`brac_alpha`, grid {0.1, 1, 10}), or adaptive: α = exp(log α), starting at
//!     `brac_alpha`, with the official dual loss `α (ε − D̂)` (ε = `brac_epsilon`, grid
//!     {0.05, 0.5, 2}), so α grows while the divergence exceeds ε.
//!
//! Where this differs from the official code (C.2.7 lists the first two as the differences
//! from "Constant"): no weight decay on the networks and no entropy term in the actor (the
//! paper's Constant has neither; the Gaussian policy's log-std is learned through D̂), and K = 4
//! critics where the official code has 2. The closed-form KL(π ‖ β) is still reported in
//! `metrics.csv`, as for every algorithm.

use crate::algo::{behavior_loss, read_figures, update_figures, Learner, Noise, UpdateStats};
use crate::baselines::{mean_groups, repeat_rows, Draws};
use crate::config::{BracVariant, TrainConfig};
use crate::gaussian;
use crate::monitor::Phase;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;

/// How many extra standard normals one update draws: n samples of π at s' and at s.
pub fn noise_len(cfg: &TrainConfig, batch: usize, act_dim: usize) -> usize {
    2 * batch * cfg.brac_kl_samples * act_dim
}

/// The primal KL estimate per state: `[B·n]` log-densities of π's samples under π and β →
/// `(1/n) Σ_j (log π − log β)`, `[B]`.
pub fn sampled_kl(log_pi: Tensor<1>, log_beta: Tensor<1>, n: usize) -> Tensor<1> {
    mean_groups(log_pi - log_beta, n)
}

/// The derivative by log α of the adaptive weight's dual loss `α (ε − D̂)`.
pub fn alpha_dual_grad(alpha: f64, epsilon: f64, divergence: f64) -> f64 {
    alpha * (epsilon - divergence)
}

const LOG_ALPHA: &str = "brac_log_alpha";

impl Learner {
    /// BRAC's current α (fixed, or the adaptive multiplier).
    pub fn brac_alpha(&self) -> f64 {
        match self.cfg.brac_variant {
            BracVariant::Fixed => self.cfg.brac_alpha,
            BracVariant::Adaptive => self
                .extra
                .scalar_value(LOG_ALPHA, self.cfg.brac_alpha.max(1e-8).ln())
                .exp(),
        }
    }

    /// One BRAC update (module doc).
    pub(crate) fn update_brac(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (b, ad) = (batch.size, self.act_dim);
        let n = self.cfg.brac_kl_samples;
        if self.schedule.phase(j) == Phase::BehaviorCloning {
            // ── Phase 1: β_ψ alone (π takes no gradient: no `policy_terms`, see
            // `behavior_loss`; the KL figure on plain tensors). ──
            let (od, dev, p) = (self.obs_dim, self.device.clone(), self.plain.clone());
            let s = self.tensor2(&batch.obs, b, od, &dev);
            let a = self.tensor2(&batch.actions, b, ad, &dev);
            let bc_loss = behavior_loss(self.behavior.mean(s), self.behavior.log_std(), a);
            let s = self.tensor2(&batch.obs, b, od, &p);
            let (pi, beta) = (self.actor.valid(), self.behavior.valid());
            let kl = gaussian::kl(
                pi.mean(s.clone()),
                pi.log_std(),
                beta.mean(s),
                beta.log_std(),
            );
            let figures = Tensor::cat(vec![bc_loss.clone().detach().inner(), kl.mean()], 0);
            self.step_burn(bc_loss, false);
            let f: Vec<f32> = figures.into_data().try_into_vec::<f32>().expect("f32");
            return UpdateStats {
                bc_loss: f[0] as f64,
                kl: f[1] as f64,
                ..UpdateStats::default()
            };
        }
        // β is frozen now: a constant, with no autodiff nodes on its parameters.
        let terms = self.policy_terms_with(batch, noise, false);
        let alpha = self.brac_alpha();
        let p = self.plain.clone();
        let mut draws = Draws::new(&noise.extra);
        let (eps_next, eps_now) = (draws.take(b * n * ad), draws.take(b * n * ad));

        // ── Critics: the value penalty at s', on plain tensors. ──
        let (s2, a2, _) = self.next_side(batch, noise, Phase::BehaviorCloning);
        let (actor, behavior) = (self.actor.valid(), self.behavior.valid());
        let s2_rep = repeat_rows(s2.clone(), n);
        let (mu2, ls2) = (actor.mean(s2_rep.clone()), actor.log_std());
        let a2_n = mu2.clone()
            + ls2.clone().exp().unsqueeze::<2>() * self.tensor2(eps_next, b * n, ad, &p);
        let d2 = sampled_kl(
            gaussian::log_prob(mu2, ls2, a2_n.clone()),
            gaussian::log_prob(behavior.mean(s2_rep), behavior.log_std(), a2_n),
            n,
        );
        let q2 = self.target.forward(s2, a2).min_dim(0).squeeze_dim::<1>(0);
        let y = self.bootstrap(batch, q2 - d2.mul_scalar(alpha));
        let q = self.critic.forward(terms.s.clone(), terms.a.clone());
        let critic_loss = (q - y.unsqueeze::<2>()).square().mean_dim(1).sum();

        // ── Actor: policy regularisation with D̂(s) from reparameterised samples. ──
        let s_rep = repeat_rows(terms.s.clone(), n);
        let mu_rep = repeat_rows(terms.mu.clone(), n);
        let e = self.tensor2(eps_now, b * n, ad, &self.device);
        let a_n = mu_rep.clone() + terms.log_std.clone().exp().unsqueeze::<2>() * e;
        let beta_mean = Tensor::from_inner(behavior.mean(s_rep.inner()));
        let beta_ls = Tensor::from_inner(behavior.log_std());
        let d = sampled_kl(
            gaussian::log_prob(mu_rep, terms.log_std.clone(), a_n.clone()),
            gaussian::log_prob(beta_mean, beta_ls, a_n),
            n,
        );
        let q_pi = self
            .critic
            .clone()
            .no_grad()
            .forward(terms.s.clone(), terms.a_pi.clone()); // [K, B]
        let actor_loss = (q_pi.clone().min_dim(0).squeeze_dim::<1>(0).neg()
            + d.clone().mul_scalar(alpha))
        .mean();

        let figures = update_figures(
            &terms.bc_loss,
            &critic_loss,
            &actor_loss,
            q_pi,
            terms.kl,
            vec![d.detach().mean()],
        );
        // β is frozen now: its loss (a figure here) is left out of the sum; it takes no step.
        self.step_burn(critic_loss + actor_loss, true);
        let (stats, f) = read_figures(figures);
        if self.cfg.brac_variant == BracVariant::Adaptive {
            let init = self.cfg.brac_alpha.max(1e-8).ln();
            let (lr, eps) = (self.cfg.actor_lr, self.cfg.adam_eps);
            let g = alpha_dual_grad(alpha, self.cfg.brac_epsilon, f[6] as f64);
            let s = self.extra.scalar(LOG_ALPHA, init);
            s.step_within(g, lr, eps, -10.0, 10.0);
        }
        stats
    }
}
