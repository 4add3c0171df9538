//! The continuation method on Atari (Algorithm 1; C.3.4) and its two relatives, Constant and
//! BC, in one struct: π (logits), and, except for BC, β_ψ and K Q-networks with their
//! targets.
//!
//! - Line 6: β_ψ by cross-entropy on the data's actions every update.
//! - Lines 8–9: the K critics regress `Q_k(s, a)` onto the soft target
//!   `r + γ (1 − d) Σ_a π(a|s′)(Q̄(s′, a) − τ log π/β)` with the Huber loss (Q̄ the mean over
//!   the K targets, τ = 0 during behavior cloning).
//! - Line 11: π minimises KL(π ‖ β) alone for J updates, then
//!   `Σ_a π(a|s)(τ log π/β − mean_k Q_k(s, a))` (exact expectation).
//! - Constant: τ fixed at `constant_tau` after J. BC: π by cross-entropy; no β, no critics.
//!
//! One backward pass over the three losses (each reaches only its own parameters).

use super::cnn::{frames_tensor, NatureCnn};
use super::losses as l;
use super::nets::{
    actions, constant, load_opt, read, DiscreteAlgorithm, DiscreteStats, QEnsemble, Shared,
    WithTarget,
};
use crate::monitor::Phase;
use crate::LearnerError;
use anneal_datasets::frames::FrameBatch;
use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use std::path::Path;

/// π, and (not for BC) β and the critic ensemble.
pub struct PolicyFamily {
    pub actor: NatureCnn,
    pub actor_opt: ModuleOptimizer,
    /// β_ψ and its Adam; `None` for BC.
    pub behavior: Option<(NatureCnn, ModuleOptimizer)>,
    /// The K Q-networks; `None` for BC.
    pub critics: Option<WithTarget<QEnsemble>>,
}

impl PolicyFamily {
    /// Seeds: π `seed + 1`, β `seed + 2`, critic k `seed + 10 + k`.
    pub fn new(sh: &Shared, with_critics: bool) -> Self {
        let (n, seed) = (sh.n_actions, sh.seed);
        PolicyFamily {
            actor: NatureCnn::init(n, seed.wrapping_add(1), &sh.device),
            actor_opt: sh.adam(),
            behavior: with_critics.then(|| {
                (
                    NatureCnn::init(n, seed.wrapping_add(2), &sh.device),
                    sh.adam(),
                )
            }),
            critics: with_critics.then(|| {
                WithTarget::new(
                    sh,
                    QEnsemble::init(sh.cfg.num_critics, n, seed.wrapping_add(10), &sh.device),
                )
            }),
        }
    }
}

impl DiscreteAlgorithm for PolicyFamily {
    /// One update of Algorithm 1 (Continuation, Constant) or of BC.
    fn update(&mut self, sh: &Shared, _j: u64, phase: Phase, batch: &FrameBatch) -> DiscreteStats {
        let (gamma, lr) = (sh.cfg.gamma, sh.cfg.lr);
        let (ad, plain) = (sh.device.clone(), sh.plain.clone());
        let PolicyFamily {
            actor,
            actor_opt,
            behavior,
            critics,
        } = self;
        let s = frames_tensor(&batch.obs, &ad);
        let a = actions(&batch.actions, &ad);
        let logp_pi = l::log_softmax(actor.forward(s.clone()));

        let (Some((beta, beta_opt)), Some(critics)) = (behavior.as_mut(), critics.as_mut()) else {
            // ── BC: π by maximum likelihood on the data's actions; nothing else. ──
            let loss = l::cross_entropy(logp_pi, a);
            let figure = loss.clone().detach();
            let mut grads = loss.backward();
            let g = GradientsParams::from_module(&mut grads, &*actor);
            *actor = actor_opt.step(lr, actor.clone(), g);
            let f = read(figure);
            return DiscreteStats {
                actor_loss: f[0],
                bc_loss: f[0],
                ..Default::default()
            };
        };

        // ── Line 6: β_ψ by cross-entropy on the data's actions. ──
        let logp_beta = l::log_softmax(beta.forward(s.clone()));
        let bc_loss = l::cross_entropy(logp_beta.clone(), a.clone());
        let logp_beta = logp_beta.detach();

        // ── Lines 8–9: y = r + γ (1 − d) Σ_a π(a|s′)(Q̄(s′, a) − τ log π/β), plain tensors. ──
        let tau = match phase {
            Phase::BehaviorCloning => 0.0,
            Phase::Regularised { tau, .. } => tau,
        };
        let y = {
            let s2 = frames_tensor(&batch.next_obs, &plain);
            let logp_pi2 = l::log_softmax(actor.valid().forward(s2.clone()));
            let logp_beta2 = (tau != 0.0).then(|| l::log_softmax(beta.valid().forward(s2.clone())));
            let q2 = l::ensemble_mean(critics.target.forward(s2));
            let r = sh.rewards(batch);
            let d = sh.terminal(batch);
            constant(l::soft_target(q2, logp_pi2, logp_beta2, r, d, gamma, tau))
        };
        let q = critics.online.forward(s); // [K, B, A]
        let critic_loss = l::ensemble_td_loss(q.clone(), a, y);

        // ── Line 11: π, through the critics' values before their step, held fixed. ──
        let q = q.detach();
        let q_mean = l::ensemble_mean(q.clone());
        let actor_loss = match phase {
            Phase::BehaviorCloning => l::bc_phase_loss(logp_pi.clone(), logp_beta.clone()),
            Phase::Regularised { tau, .. } => {
                l::actor_loss(logp_pi.clone(), logp_beta.clone(), q_mean.clone(), tau)
            }
        };
        let lp = logp_pi.clone().detach();
        let figures = Tensor::cat(
            vec![
                critic_loss.clone().detach(),
                actor_loss.clone().detach(),
                bc_loss.clone().detach(),
                l::categorical_kl(lp.clone(), logp_beta).mean(),
                (lp.clone().exp() * q_mean).sum_dim(1).mean(),
                l::var_q(lp, q),
            ],
            0,
        );

        // One backward pass: each loss reaches only its own parameters.
        let mut grads = (bc_loss + critic_loss + actor_loss).backward();
        let g_beta = GradientsParams::from_module(&mut grads, &*beta);
        let g_actor = GradientsParams::from_module(&mut grads, &*actor);
        let g_critic = GradientsParams::from_module(&mut grads, &critics.online);
        *beta = beta_opt.step(lr, beta.clone(), g_beta);
        *actor = actor_opt.step(lr, actor.clone(), g_actor);
        critics.online = critics.opt.step(lr, critics.online.clone(), g_critic);

        let f = read(figures);
        DiscreteStats {
            critic_loss: f[0],
            actor_loss: f[1],
            bc_loss: f[2],
            kl: f[3],
            q_mean: f[4],
            var_q: f[5],
            tau: match phase {
                Phase::BehaviorCloning => None,
                Phase::Regularised { tau, .. } => Some(tau),
            },
        }
    }

    fn copy_targets(&mut self) {
        if let Some(c) = &mut self.critics {
            c.copy();
        }
    }

    /// log π.
    fn scores(&self, _: &Shared, x: Tensor<2>) -> Tensor<2> {
        l::log_softmax(self.actor.valid().forward(x))
    }

    fn write_files(&self, dir: &Path) -> Result<(), LearnerError> {
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        self.actor
            .clone()
            .save_file(dir.join("actor.bpk"))
            .map_err(err)?;
        crate::checkpoint::save_optimizer(&self.actor_opt, &dir.join("actor-opt.bpk"))
            .map_err(err)?;
        if let Some((b, o)) = &self.behavior {
            b.clone().save_file(dir.join("behavior.bpk")).map_err(err)?;
            crate::checkpoint::save_optimizer(o, &dir.join("behavior-opt.bpk")).map_err(err)?;
        }
        if let Some(c) = &self.critics {
            c.save_files(dir, "critics")?;
        }
        Ok(())
    }

    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        self.actor = self
            .actor
            .clone()
            .try_load_file(dir.join("actor.bpk"))
            .map_err(err)?;
        load_opt(&mut self.actor_opt, dir.join("actor-opt.bpk"), dir)?;
        if let Some((b, o)) = &mut self.behavior {
            *b = b
                .clone()
                .try_load_file(dir.join("behavior.bpk"))
                .map_err(err)?;
            load_opt(o, dir.join("behavior-opt.bpk"), dir)?;
        }
        if let Some(c) = &mut self.critics {
            c.load_files(dir, "critics")?;
        }
        Ok(())
    }
}
