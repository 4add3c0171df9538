//! Algorithm 1 of the paper, once, and the two baselines that share it: soft policy iteration
//! with a KL penalty toward a learned behavior policy whose weight τ is relaxed step by step.
//!
//! [`Continuation::update`] reads top to bottom like Algorithm 1: line 6 (behavior cloning of
//! β_ψ), lines 8–9 (the critics' TD target with the soft value
//! `V(s') = mean_k E_{a~π} Q_k(s', a) − τ KL(π(·|s') ‖ β(·|s'))`, and their loss), line 11
//! (the actor), then the target critics' Polyak step. The τ schedule of lines 12–15 is
//! [`TauSchedule`]; the stopping rule (section 3.3) is `crate::monitor::VarianceMonitor`, fed by
//! the training loop with this update's var(Q^π).
//!
//! What differs between the three, and nothing else:
//! - **Continuation**: τ = ∞ for J updates (the actor minimises KL alone), then τ0 λ^m.
//! - **Constant** (C.2.6): the same, with λ = 1 and τ = `constant_tau` (BRAC, fixed weight).
//! - **BC**: the actor is fitted to the dataset's actions by maximum likelihood, like β; it
//!   has no critics (lines 8–9 and the critic part of 11 are skipped).
//!
//! The critics are [`Critics`]: burn's autodiff, or the fused CPU engine (`crate::fused`, the
//! default backend) behind the same four calls (the TD target, the actor's view, the loss,
//! the step), each engine keeping its own arithmetic.
//!
//! Choices the paper leaves open, made here: during behavior cloning the critics evaluate π
//! with `V(s') = mean_k E Q_k(s', a')` (the KL weight of the value is 0 while the actor's is
//! ∞; π ≈ β then, so the penalty would be ≈ 0 anyway), which lets the reference x of the
//! monitor be measured on a critic of the behavior-cloned policy. Autodiff is used only where
//! gradients are needed: the TD target is computed on plain tensors from snapshots of π, β and
//! the target critics; the actor's objective goes through a no-grad view of the critics so only
//! `∂Q/∂a` flows to θ; one backward pass over the sum of the losses serves every optimiser
//! (each loss depends on its own parameters only).
//!
//! Two ablations act after cloning (issue 20): `target_kl = false` drops the KL term from the
//! soft value (`crate::parts::next_side`), and `actor_log_std` holds π's σ
//! ([`Continuation::hold_actor_log_std`]).

use crate::algorithm::{Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, BcObjective};
use crate::gaussian;
use crate::models::{export, CriticEnsemble, PolicyExport};
use crate::monitor::{Phase, TauSchedule};
use crate::parts::{
    concat_rows, ensemble_figures, floats_of, host_mean, next_side, policy_terms, to_vec, Ctx,
    NextSide, Policies, PolicyTerms, POLICY_FILES,
};
pub use crate::parts::{CriticLoss, Critics, QAtPi};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::prelude::*;
use std::path::Path;

/// Ours, Constant or BC.
pub struct Continuation {
    pub algo: Algo,
    pub ctx: Ctx,
    /// π_θ and β_ψ.
    pub pol: Policies,
    /// The critic ensemble and its target; `None` for BC, which trains none.
    pub critics: Option<Critics>,
    pub schedule: TauSchedule,
}

impl Continuation {
    /// `algo` is `Continuation`, `Constant` or `Bc`; with `fused` the critics run on the
    /// fused CPU engine.
    pub fn new(ctx: Ctx, algo: Algo, seed: u64, fused: bool) -> Self {
        assert!(
            matches!(algo, Algo::Continuation | Algo::Constant | Algo::Bc),
            "{algo} is not of the continuation family"
        );
        let cfg = &ctx.cfg;
        let schedule = match algo {
            // Constant: "fix the decay to be 1" with a fixed KL weight (C.2.6).
            Algo::Constant => TauSchedule {
                bc_updates: cfg.bc_updates,
                tau0: cfg.constant_tau,
                decay: 1.0,
                every: cfg.tau_every,
            },
            _ => TauSchedule {
                bc_updates: cfg.bc_updates,
                tau0: cfg.tau0,
                decay: cfg.tau_decay,
                every: cfg.tau_every,
            },
        };
        let critics = (algo != Algo::Bc).then(|| Critics::init(&ctx, seed, fused));
        Continuation {
            pol: Policies::init(&ctx, seed),
            algo,
            ctx,
            critics,
            schedule,
        }
    }

    /// One update `j` of Algorithm 1 on `batch`.
    fn step(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        self.hold_actor_log_std(j);
        let phase = self.schedule.phase(j);
        let (ctx, pol) = (&self.ctx, &mut self.pol);
        // ── Line 6: β_ψ by maximum likelihood; π(·|s), its sample ã and KL(π ‖ β). ──
        let t = policy_terms(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            true,
        );
        let Some(critics) = self.critics.as_mut() else {
            return bc_update(pol, t, ctx.cfg.bc_objective);
        };
        let tau = match phase {
            Phase::BehaviorCloning => None,
            Phase::Regularised { tau, .. } => Some(tau),
        };

        // ── Lines 8–9: y = r + γ (1 − terminal) (mean_k Q̄_k(s', a') − τ KL(π ‖ β)(s')). ──
        let next = next_side(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            phase,
        );
        let y = critics.td_target(ctx, batch, next);
        // The actor's view of the critics before their step, and their step.
        let (view, critic_loss) = critics.view_and_fit(ctx, batch, &t, y);

        // ── Line 11: the actor, maximise mean_k E_{a~π} Q_k(s, a) − τ KL(π ‖ β). ──
        let actor_loss = match tau {
            // τ → ∞: the KL term alone (behavior cloning of π toward β_ψ, C.2.8).
            None => t.kl.clone().mean(),
            Some(tau) => (view.objective.clone().neg() + t.kl.clone().mul_scalar(tau)).mean(),
        };
        let figures = Figures::new(&t, &critic_loss, &actor_loss, &view);

        // One backward pass over the sum: each loss reaches only its own parameters.
        let total = match &critic_loss {
            CriticLoss::InGraph(c) => t.bc_loss + c.clone() + actor_loss,
            CriticLoss::Stepped(_) => t.bc_loss + actor_loss,
        };
        let mut grads = total.backward();
        pol.step(&mut grads);
        critics.step(&mut grads, ctx.cfg.polyak);
        figures.read(&critic_loss, &view, tau)
    }

    /// The ablation `TrainConfig::actor_log_std`: from the first update after behavior
    /// cloning on, π's log-std is set to that value and held there (cloning learns it).
    /// Idempotent, so a resumed or forked run holds it from its first update too.
    pub fn hold_actor_log_std(&mut self, j: u64) {
        if let (Some(v), Phase::Regularised { .. }) =
            (self.ctx.cfg.actor_log_std, self.schedule.phase(j))
        {
            let actor = &mut self.pol.actor.module;
            if !actor.log_std_fixed() {
                *actor = actor.clone().with_fixed_log_std(v);
            }
        }
    }

    /// The critics as burn modules (online, target), whichever engine holds them.
    pub fn critic_modules(&self) -> Option<(CriticEnsemble, CriticEnsemble)> {
        self.critics.as_ref().map(|c| c.modules(&self.ctx))
    }
}

/// BC: no critic; π fitted to the dataset's actions, by maximum likelihood like β (the
/// paper's), or by the squared error of its tanh-bounded mean (`bc_objective = "mse"`).
fn bc_update(pol: &mut Policies, t: PolicyTerms, objective: BcObjective) -> UpdateStats {
    let b = t.a.dims()[0];
    let actor_rows = match objective {
        BcObjective::Mle => gaussian::log_prob(t.mu, t.log_std.clone(), t.a).neg(),
        BcObjective::Mse => (t.mu.tanh() - t.a)
            .powi_scalar(2)
            .mean_dim(1)
            .squeeze_dim::<1>(1),
    };
    let actor_loss = match objective {
        BcObjective::Mle => actor_rows.clone().mean(),
        // π's log-std takes no part; the zero term lets the backward pass reach it, since
        // autodiff nodes on a parameter no backward pass reaches pile up (`behavior_loss`).
        BcObjective::Mse => actor_rows.clone().mean() + t.log_std.sum().mul_scalar(0.0),
    };
    let figures = Tensor::cat(
        vec![t.bc_rows.detach(), actor_rows.detach(), t.kl.detach()],
        0,
    );
    let mut grads = (t.bc_loss + actor_loss).backward();
    pol.step(&mut grads);
    let f: Vec<f32> = figures.into_data().try_into_vec::<f32>().expect("f32");
    UpdateStats {
        bc_loss: host_mean(&f[..b]),
        actor_loss: host_mean(&f[b..2 * b]),
        kl: host_mean(&f[2 * b..]),
        ..UpdateStats::default()
    }
}

impl Algorithm for Continuation {
    fn algo(&self) -> Algo {
        self.algo
    }
    fn noise(&self) -> Noise {
        Noise::new(self.ctx.cfg.batch_size, self.ctx.act_dim)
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
        match (self.algo, phase) {
            (Algo::Bc, _) => "bc",
            (_, Phase::BehaviorCloning) => "behavior-cloning",
            _ => "regularised",
        }
        .into()
    }
    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.save(dir)?;
        match &self.critics {
            Some(c) => c.save(&self.ctx, dir),
            None => Ok(()),
        }
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.load(dir)?;
        match &mut self.critics {
            Some(c) => c.load(&self.ctx, dir),
            None => Ok(()),
        }
    }
    fn acting_files(&self) -> &'static [&'static str] {
        &POLICY_FILES
    }
    fn actor(&self) -> Option<PolicyExport> {
        Some(PolicyExport {
            tanh: self.ctx.cfg.bc_objective == BcObjective::Mse,
            ..export(&self.pol.actor.module)
        })
    }
    fn behavior(&self) -> PolicyExport {
        export(&self.pol.behavior.module)
    }
    fn content(&self) -> Content {
        let mut floats = Vec::new();
        floats_of(&self.pol.actor.module, &mut floats);
        floats_of(&self.pol.behavior.module, &mut floats);
        if let Some(c) = &self.critics {
            c.push_floats(&self.ctx, &mut floats);
        }
        Content {
            floats,
            scalars: Vec::new(),
        }
    }
}

/// The TD target y of one update.
// Values of one update, moved once: boxing the tensor would only add an allocation.
#[allow(clippy::large_enum_variant)]
pub enum Target {
    Tensor(Tensor<1>),
    Numbers(Vec<f32>),
}

/// The critics at π's sample ã, before their step: the actor's objective `[B]` (its gradient
/// by ã is `∂ mean_k Q_k / ∂a`) and the figures' Q values.
pub struct ActorView {
    pub objective: Tensor<1>,
    pub q: QAtPi,
}

impl Critics {
    /// `y = r + γ (1 − terminal) V(s')` with `V(s') = mean_k Q̄_k(s', a') − τ KL(π ‖ β)(s')`,
    /// no graph. Termination stops the bootstrap; truncation does not.
    fn td_target(&mut self, ctx: &Ctx, batch: &Batch, next: NextSide) -> Target {
        match self {
            Critics::Burn(c) => {
                let q2 = c
                    .target
                    .forward(next.s2, next.a2)
                    .mean_dim(0)
                    .squeeze_dim::<1>(0); // [B]
                let v = match next.kl {
                    Some((tau, kl2)) => q2 - kl2.mul_scalar(tau),
                    None => q2,
                };
                Target::Tensor(ctx.bootstrap(batch, v))
            }
            Critics::Fused(f) => {
                let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
                let tau_v = next.kl.as_ref().map_or(0.0, |(tau, _)| *tau as f32);
                let kl2 = next.kl.map(|(_, k)| to_vec(k));
                let x2 = concat_rows(&batch.next_obs, od, &to_vec(next.a2), ad, b);
                let q2 = f.target_mean(&x2);
                let v: Vec<f32> = (0..b)
                    .map(|i| q2[i] - kl2.as_ref().map_or(0.0, |k| tau_v * k[i]))
                    .collect();
                Target::Numbers(ctx.bootstrap_numbers(batch, &v))
            }
        }
    }

    /// The actor's view: the critics at ã before their step, burn through a no-grad view
    /// (only ∂Q/∂a reaches θ), fused as `ã · ∂Q/∂a` with the engine's input gradient, whose
    /// gradient by θ is that of `mean_k Q_k(s, ã)`. Then the critics' fit,
    /// `Σ_k mean (Q_k(s, a) − y)²` at the data's actions: on burn a loss in the graph, on the
    /// fused engine one step taken in the same pass over the ensemble as the view.
    fn view_and_fit(
        &mut self,
        ctx: &Ctx,
        batch: &Batch,
        t: &PolicyTerms,
        y: Target,
    ) -> (ActorView, CriticLoss) {
        match (self, y) {
            (Critics::Burn(c), Target::Tensor(y)) => {
                let q_pi = c.no_grad().forward(t.s.clone(), t.a_pi.clone()); // [K, B]
                let view = ActorView {
                    objective: q_pi.clone().mean_dim(0).squeeze_dim::<1>(0),
                    q: QAtPi::Tensor(q_pi.detach()),
                };
                let loss = CriticLoss::InGraph(c.td_loss(t.s.clone(), t.a.clone(), y).0);
                (view, loss)
            }
            (Critics::Fused(f), Target::Numbers(y)) => {
                let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
                let a_pi = to_vec(t.a_pi.clone().inner());
                let x_pi = concat_rows(&batch.obs, od, &a_pi, ad, b);
                let x = concat_rows(&batch.obs, od, &batch.actions, ad, b);
                let (loss, q_pi, g) =
                    f.train_step_and_input_grad(&x, &y, &x_pi, od, &Critics::fused_adam(ctx));
                let view = ActorView {
                    objective: ctx.actor_surrogate(&t.a_pi, &g),
                    q: QAtPi::Numbers(q_pi, f.num_critics()),
                };
                (view, CriticLoss::Stepped(loss))
            }
            _ => unreachable!("a TD target of the other engine"),
        }
    }
}

/// The figures of one update, before the optimiser steps; read back after them.
struct Figures(Tensor<1>);

impl Figures {
    fn new(
        t: &PolicyTerms,
        critic_loss: &CriticLoss,
        actor_loss: &Tensor<1>,
        view: &ActorView,
    ) -> Self {
        Figures(match (critic_loss, &view.q) {
            (CriticLoss::InGraph(c), QAtPi::Tensor(q)) => Tensor::cat(
                vec![
                    t.bc_loss.clone().detach(),
                    c.clone().detach(),
                    actor_loss.clone().detach(),
                    q.clone().mean(),
                    t.kl.clone().detach().mean(),
                    q.clone().var_bias(0).mean(),
                ],
                0,
            ),
            // The fused engine's: β's loss and the KL per row, averaged on the host.
            _ => Tensor::cat(vec![t.bc_rows.clone().detach(), t.kl.clone().detach()], 0),
        })
    }

    /// One transfer; the fused engine's Q figures from its numbers (the actor's loss is then
    /// `−mean Q + τ KL`, the value of the objective the surrogate's gradient follows).
    fn read(self, critic_loss: &CriticLoss, view: &ActorView, tau: Option<f64>) -> UpdateStats {
        let f = to_vec(self.0);
        match (critic_loss, &view.q) {
            (CriticLoss::Stepped(critic_loss), QAtPi::Numbers(q_pi, k)) => {
                let (q_mean, var_q) = ensemble_figures(q_pi, *k);
                let b = f.len() / 2;
                let kl = host_mean(&f[b..]);
                UpdateStats {
                    bc_loss: host_mean(&f[..b]),
                    critic_loss: *critic_loss,
                    actor_loss: match tau {
                        None => kl,
                        Some(tau) => -q_mean + tau * kl,
                    },
                    q_mean,
                    kl,
                    var_q,
                }
            }
            _ => UpdateStats {
                bc_loss: f[0] as f64,
                critic_loss: f[1] as f64,
                actor_loss: f[2] as f64,
                q_mean: f[3] as f64,
                kl: f[4] as f64,
                var_q: f[5] as f64,
            },
        }
    }
}
