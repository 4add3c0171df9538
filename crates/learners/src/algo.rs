//! Algorithm 1 of the paper, one update at a time, and its two baselines on the same code path.
//!
//! [`Learner::update`] reads top to bottom like Algorithm 1:
//! line 6 (behavior cloning of β_ψ), lines 8–9 (the critics' TD target with the soft value
//! `V(s') = mean_k E_{a~π} Q_k(s', a) − τ KL(π(·|s') ‖ β(·|s'))`), line 11 (the actor), then
//! the target critics' Polyak step. The τ schedule of lines 12–15 is [`TauSchedule`].
//!
//! What differs between the algorithms, and nothing else:
//! - **Continuation**: τ = ∞ for J updates (the actor minimises KL alone), then τ0 λ^m.
//! - **Constant** (C.2.6): the same, with λ = 1 and τ = `constant_tau` (BRAC, fixed weight).
//! - **BC**: the actor is fitted to the dataset's actions by maximum likelihood, like β; no
//!   critic is trained (lines 8–9 and the critic part of 11 are skipped).
//!
//! The baselines of Table 1 that are not this method have their own modules and share the
//! learner's networks, data path and checkpoints: `crate::cql`, `crate::bcq`, `crate::bear`,
//! `crate::crr`, `crate::abm` and `crate::brac`, with what they add in `crate::baselines`.
//!
//! Choices the paper leaves open, made here: during behavior cloning the critics evaluate π
//! with `V(s') = mean_k E Q_k(s', a')` (the KL weight of the value is 0 while the actor's is
//! ∞; π ≈ β then, so the penalty would be ≈ 0 anyway), which lets the reference x of the
//! monitor be measured on a critic of the behavior-cloned policy. Autodiff is used only where
//! gradients are needed: the TD target is computed on plain tensors from snapshots of π, β and
//! the target critics; the actor's objective goes through a no-grad view of the critics so only
//! `∂Q/∂a` flows to θ; one backward pass over the sum of the three losses serves all three
//! optimisers (each loss depends on its own parameters only).

use crate::config::{Algo, TrainConfig};
use crate::fused::{Adam, FusedCritics};
use crate::gaussian;
use crate::models::{CriticEnsemble, GaussianPolicy};
use crate::monitor::{Phase, TauSchedule};
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// What one update measured (means over the batch).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateStats {
    /// −log β_ψ(a|s).
    pub bc_loss: f64,
    /// Σ_k mean (Q_k(s,a) − y)².
    pub critic_loss: f64,
    /// The actor's loss (its meaning depends on the phase).
    pub actor_loss: f64,
    /// mean_k Q_k(s, a~π).
    pub q_mean: f64,
    /// KL(π(·|s) ‖ β(·|s)).
    pub kl: f64,
    /// var(Q^π): batch mean of var_k Q_k(s, a~π) (population variance over the K critics).
    pub var_q: f64,
}

/// The standard-normal draws of one update: ε for a ~ π(·|s) and ε' for a' ~ π(·|s').
/// Drawn from a generator seeded by (seed, update), so a resumed run draws the same numbers.
pub struct Noise {
    pub eps: Vec<f32>,
    pub eps_next: Vec<f32>,
    /// Further draws an algorithm needs (CQL: uniform actions in [−1, 1] first, then
    /// standard normals); empty for the others. [`Learner::noise`] sizes it.
    pub extra: Vec<f32>,
    /// How many of `extra` are uniform.
    pub extra_uniform: usize,
}

impl Noise {
    pub fn new(batch: usize, act_dim: usize) -> Self {
        Noise {
            eps: vec![0.0; batch * act_dim],
            eps_next: vec![0.0; batch * act_dim],
            extra: Vec::new(),
            extra_uniform: 0,
        }
    }
    pub fn fill(&mut self, seed: u64, update: u64) {
        let mixed = seed ^ update.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut rng = rand::rngs::StdRng::seed_from_u64(mixed);
        for x in self.eps.iter_mut().chain(self.eps_next.iter_mut()) {
            *x = StandardNormal.sample(&mut rng);
        }
        // After ε and ε', so those do not depend on whether extra draws are made.
        let u = self.extra_uniform;
        for (i, x) in self.extra.iter_mut().enumerate() {
            *x = if i < u {
                rand::Rng::random_range(&mut rng, -1.0f32..1.0)
            } else {
                StandardNormal.sample(&mut rng)
            };
        }
    }
}

/// π_θ, β_ψ, the critic ensemble and its target, their optimisers, and the schedule.
pub struct Learner {
    pub cfg: TrainConfig,
    pub algo: Algo,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// The autodiff device the parameters live on.
    pub device: Device,
    /// The same device without autodiff, for the TD target and the target critics.
    pub plain: Device,
    pub actor: GaussianPolicy,
    pub behavior: GaussianPolicy,
    pub critic: CriticEnsemble,
    pub target: CriticEnsemble,
    pub actor_opt: ModuleOptimizer,
    pub behavior_opt: ModuleOptimizer,
    pub critic_opt: ModuleOptimizer,
    pub schedule: TauSchedule,
    /// The fused CPU engine of the critics (`crate::fused`), when enabled: it then owns the
    /// critic weights, their targets and their Adam state, and `critic` / `target` are
    /// refreshed from it only by [`Learner::sync_critics`] (checkpoints do it).
    pub fused: Option<FusedCritics>,
    /// CQL's entropy weight and Lagrange multiplier (`crate::cql`), for `Algo::Cql`.
    pub cql: Option<crate::cql::CqlState>,
    /// The modules and scalars of the other baselines (`crate::baselines::Extra`).
    pub extra: crate::baselines::Extra,
}

impl Learner {
    /// `device` is a plain device (the backend chosen at the edge); autodiff is added here.
    pub fn new(
        cfg: &TrainConfig,
        algo: Algo,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        let plain = device.clone();
        let ad = device.clone().autodiff();
        let actor = GaussianPolicy::init(cfg, obs_dim, act_dim, seed.wrapping_add(1), &ad);
        let behavior = GaussianPolicy::init(cfg, obs_dim, act_dim, seed.wrapping_add(2), &ad);
        let critic = CriticEnsemble::init(cfg, obs_dim, act_dim, seed.wrapping_add(3), &ad);
        let target = critic.valid();
        let adam = || AdamConfig::new().with_epsilon(cfg.adam_eps as f32).init();
        let schedule = match algo {
            // Constant: "fix the decay to be 1" with a fixed KL weight (C.2.6).
            Algo::Constant => TauSchedule {
                bc_updates: cfg.bc_updates,
                tau0: cfg.constant_tau,
                decay: 1.0,
                every: cfg.tau_every,
            },
            // The baselines have no τ; their schedule only marks a warm-up: CQL's actor by
            // maximum likelihood, BEAR's actor on the MMD alone, BRAC's behavior model alone.
            Algo::Cql | Algo::Bcq | Algo::Bear | Algo::Crr | Algo::Abm | Algo::Brac => {
                TauSchedule {
                    bc_updates: match algo {
                        Algo::Cql => cfg.cql_bc_warmup,
                        Algo::Bear => cfg.bear_warmup,
                        Algo::Brac => cfg.brac_behavior_updates,
                        _ => 0,
                    },
                    tau0: 0.0,
                    decay: 1.0,
                    every: cfg.tau_every,
                }
            }
            Algo::Continuation | Algo::Bc => TauSchedule {
                bc_updates: cfg.bc_updates,
                tau0: cfg.tau0,
                decay: cfg.tau_decay,
                every: cfg.tau_every,
            },
        };
        Learner {
            cfg: cfg.clone(),
            algo,
            obs_dim,
            act_dim,
            extra: crate::baselines::Extra::new(cfg, algo, obs_dim, act_dim, seed, &ad),
            device: ad,
            plain,
            actor,
            behavior,
            critic,
            target,
            actor_opt: adam(),
            behavior_opt: adam(),
            critic_opt: adam(),
            schedule,
            fused: None,
            cql: (algo == Algo::Cql).then(crate::cql::CqlState::default),
        }
    }

    /// The random numbers one update of this learner draws, sized for its algorithm.
    pub fn noise(&self) -> Noise {
        let mut n = Noise::new(self.cfg.batch_size, self.act_dim);
        let (b, ad, cfg) = (self.cfg.batch_size, self.act_dim, &self.cfg);
        let normals = match self.algo {
            Algo::Bcq => Some(crate::bcq::noise_len(cfg, b, ad)),
            Algo::Bear => Some(crate::bear::noise_len(cfg, b, ad)),
            Algo::Crr => Some(crate::crr::noise_len(cfg, b, ad)),
            Algo::Abm => Some(crate::abm::noise_len(cfg, b, ad)),
            Algo::Brac => Some(crate::brac::noise_len(cfg, b, ad)),
            _ => None,
        };
        if let Some(len) = normals {
            n.extra = vec![0.0; len];
        }
        if self.algo == Algo::Cql {
            let m = self.cfg.batch_size * self.cfg.cql_samples * self.act_dim;
            n.extra = vec![
                0.0;
                crate::cql::extra_noise_len(
                    self.cfg.batch_size,
                    self.act_dim,
                    self.cfg.cql_samples,
                )
            ];
            n.extra_uniform = m;
        }
        n
    }

    /// Moves the critics to the fused CPU engine (same math, fewer and larger kernels; see
    /// `crate::fused`). Not used by BC, which has no critic, nor by CQL, whose regulariser
    /// needs the critics at many actions per state (it runs on burn's autodiff).
    pub fn use_fused(&mut self) {
        if self.algo.uses_tau() {
            self.fused = Some(FusedCritics::from_modules(
                &self.critic,
                &self.target,
                self.cfg.batch_size,
            ));
        }
    }

    /// Copies the fused engine's critic weights into the burn modules `critic` and `target`.
    pub fn sync_critics(&mut self) {
        if let Some(f) = &self.fused {
            let (online, target) = f.to_modules(&self.device);
            self.critic = online;
            self.target = target.valid();
        }
    }

    pub(crate) fn tensor2(
        &self,
        v: &[f32],
        rows: usize,
        cols: usize,
        device: &Device,
    ) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v.to_vec(), [rows, cols]), device)
    }

    pub(crate) fn tensor1(&self, v: &[f32], device: &Device) -> Tensor<1> {
        Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), device)
    }

    /// The policy side of an update, shared by both engines (autodiff tensors): line 6's
    /// behavior loss `−(1/B) Σ log β_ψ(a_i | s_i)`, π_θ(·|s) with its reparameterised sample
    /// `a = μ + σ ε`, and `KL(π(·|s) ‖ β(·|s))` in closed form with β detached (a fixed
    /// reference for the actor).
    pub(crate) fn policy_terms(&self, batch: &Batch, noise: &Noise) -> PolicyTerms {
        self.policy_terms_with(batch, noise, true)
    }

    /// [`Learner::policy_terms`]; with `fit_beta = false` β is a constant (its loss is then
    /// a figure only, with no graph): an update that leaves β alone must not build autodiff
    /// nodes on its parameters (see [`behavior_loss`]).
    pub(crate) fn policy_terms_with(
        &self,
        batch: &Batch,
        noise: &Noise,
        fit_beta: bool,
    ) -> PolicyTerms {
        let (b, od, ad) = (batch.size, self.obs_dim, self.act_dim);
        let dev = self.device.clone();
        let s = self.tensor2(&batch.obs, b, od, &dev);
        let a = self.tensor2(&batch.actions, b, ad, &dev);
        let (beta_mean, beta_log_std) = if fit_beta {
            (self.behavior.mean(s.clone()), self.behavior.log_std())
        } else {
            let beta = self.behavior.valid();
            (
                Tensor::from_inner(beta.mean(s.clone().inner())),
                Tensor::from_inner(beta.log_std()),
            )
        };
        let bc_loss = behavior_loss(beta_mean.clone(), beta_log_std.clone(), a.clone());
        let mu = self.actor.mean(s.clone());
        let log_std = self.actor.log_std();
        let eps = self.tensor2(&noise.eps, b, ad, &dev);
        let a_pi = mu.clone() + log_std.clone().exp().unsqueeze::<2>() * eps;
        let kl = gaussian::kl(
            mu.clone(),
            log_std.clone(),
            beta_mean.detach(),
            beta_log_std.detach(),
        );
        PolicyTerms {
            s,
            a,
            bc_loss,
            mu,
            log_std,
            a_pi,
            kl,
        }
    }

    /// One update `j` of Algorithm 1 (or of a baseline) on `batch`.
    pub fn update(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        match self.algo {
            Algo::Cql => return self.update_cql(j, batch, noise),
            Algo::Bcq => return self.update_bcq(j, batch, noise),
            Algo::Bear => return self.update_bear(j, batch, noise),
            Algo::Crr => return self.update_crr(j, batch, noise),
            Algo::Abm => return self.update_abm(j, batch, noise),
            Algo::Brac => return self.update_brac(j, batch, noise),
            Algo::Continuation | Algo::Constant | Algo::Bc => {}
        }
        self.hold_actor_log_std(j);
        if self.fused.is_some() {
            return self.update_fused(j, batch, noise);
        }
        let phase = self.schedule.phase(j);
        let dev = self.device.clone();
        let PolicyTerms {
            s,
            a,
            bc_loss,
            mu,
            log_std,
            a_pi,
            kl,
        } = self.policy_terms(batch, noise);

        let (critic_loss, actor_loss, q_pi) = if self.algo == Algo::Bc {
            // ── BC baseline: no critic; π by maximum likelihood on the dataset. ──
            let actor_loss = gaussian::log_prob(mu, log_std, a).mean().neg();
            (None, actor_loss, None)
        } else {
            // ── Lines 8–9: critics on r + γ (1 − terminal) V(s'), no graph. ──
            let y = self.td_target(batch, noise, phase);
            let q = self.critic.forward(s.clone(), a); // [K, B]
            let critic_loss = (q - y.unsqueeze::<2>()).square().mean_dim(1).sum();

            // ── Line 11: actor, maximise mean_k E_{a~π} Q_k(s,a) − τ KL(π ‖ β). ──
            // Through a no-grad view of the critics: only ∂Q/∂a reaches θ.
            let q_pi = self.critic.clone().no_grad().forward(s, a_pi); // [K, B]
            let actor_loss = match phase {
                // τ → ∞: the KL term alone (behavior cloning of π toward β_ψ, C.2.8).
                Phase::BehaviorCloning => kl.clone().mean(),
                Phase::Regularised { tau, .. } => {
                    (q_pi.clone().mean_dim(0).squeeze_dim::<1>(0).neg()
                        + kl.clone().mul_scalar(tau))
                    .mean()
                }
            };
            (Some(critic_loss), actor_loss, Some(q_pi.detach()))
        };

        // The figures of this update, read back in one transfer.
        let zero = || Tensor::<1>::zeros([1], &dev);
        let (q_mean, var_q) = match &q_pi {
            Some(q) => (q.clone().mean(), q.clone().var_bias(0).mean()),
            None => (zero(), zero()),
        };
        let figures = Tensor::cat(
            vec![
                bc_loss.clone().detach(),
                critic_loss.clone().map(|c| c.detach()).unwrap_or_else(zero),
                actor_loss.clone().detach(),
                q_mean,
                kl.detach().mean(),
                var_q,
            ],
            0,
        );

        // One backward pass over the sum: each loss reaches only its own parameters.
        let total = match critic_loss {
            Some(c) => bc_loss + c + actor_loss,
            None => bc_loss + actor_loss,
        };
        self.step_burn(total, self.algo != Algo::Bc);

        let f: Vec<f32> = figures
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32 figures");
        UpdateStats {
            bc_loss: f[0] as f64,
            critic_loss: f[1] as f64,
            actor_loss: f[2] as f64,
            q_mean: f[3] as f64,
            kl: f[4] as f64,
            var_q: f[5] as f64,
        }
    }

    /// One backward pass over `total` and a step of each optimiser: β, π and, with `critics`,
    /// the burn critics followed by the target critics' Polyak step, then a baseline's extra
    /// modules (`crate::baselines::Extra::step`). Each loss in the sum reaches only its own
    /// parameters.
    pub(crate) fn step_burn(&mut self, total: Tensor<1>, critics: bool) {
        let mut grads = total.backward();
        let g_beta = GradientsParams::from_module(&mut grads, &self.behavior);
        let g_actor = GradientsParams::from_module(&mut grads, &self.actor);
        self.behavior = self
            .behavior_opt
            .step(self.cfg.behavior_lr, self.behavior.clone(), g_beta);
        self.actor = self
            .actor_opt
            .step(self.cfg.actor_lr, self.actor.clone(), g_actor);
        if critics {
            let g_critic = GradientsParams::from_module(&mut grads, &self.critic);
            self.critic = self
                .critic_opt
                .step(self.cfg.critic_lr, self.critic.clone(), g_critic);
            // Target critics: Polyak averaging.
            let target = std::mem::replace(&mut self.target, self.critic.valid());
            self.target = target.polyak_toward(&self.critic, self.cfg.polyak);
        }
        self.extra.step(&self.cfg, &mut grads);
    }

    /// [`Learner::update`] with the critics on the fused engine: the same lines of Algorithm 1
    /// in the same order (the actor and the TD target see the critics before this update's
    /// step). The actor's objective goes through `∂ mean_k Q_k / ∂a` computed by the engine at
    /// `a = μ + σ ε`: `−(a · ∂Q/∂a)` has the gradient of `−mean_k Q_k(s, a)` with respect to θ.
    fn update_fused(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (b, od, ad) = (batch.size, self.obs_dim, self.act_dim);
        let phase = self.schedule.phase(j);
        let dev = self.device.clone();
        let PolicyTerms {
            bc_loss, a_pi, kl, ..
        } = self.policy_terms(batch, noise);

        // ── Lines 8–9: y = r + γ (1 − terminal) (mean_k Q̄_k(s', a') − τ KL(π ‖ β)(s')). ──
        let (a2, kl2) = self.next_action(batch, noise, phase);
        let x2 = concat_rows(&batch.next_obs, od, &a2, ad, b);
        let a_pi_v: Vec<f32> = a_pi
            .clone()
            .inner()
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32");
        let x_pi = concat_rows(&batch.obs, od, &a_pi_v, ad, b);
        let x = concat_rows(&batch.obs, od, &batch.actions, ad, b);
        let adam = Adam {
            lr: self.cfg.critic_lr as f32,
            beta1: 0.9,
            beta2: 0.999,
            eps: self.cfg.adam_eps as f32,
        };
        let (gamma, tau_v) = (
            self.cfg.gamma as f32,
            match phase {
                Phase::BehaviorCloning => 0.0f32,
                Phase::Regularised { tau, .. } => tau as f32,
            },
        );
        let fused = self.fused.as_mut().expect("fused engine");
        let q2 = fused.target_mean(&x2);
        let y: Vec<f32> = (0..b)
            .map(|i| {
                let v = q2[i] - kl2.as_ref().map_or(0.0, |k| tau_v * k[i]);
                batch.rewards[i] + gamma * (1.0 - batch.terminal[i]) * v
            })
            .collect();
        // The actor's view of the critics, before their step.
        let (q_pi, g) = fused.q_and_input_grad(&x_pi, od);
        let critic_loss = fused.train_step(&x, &y, &adam);
        // Target critics: Polyak averaging.
        fused.polyak(self.cfg.polyak as f32);
        let k = fused.num_critics();

        // ── Line 11: the actor. ──
        let g_t = self.tensor2(&g, b, ad, &dev);
        let actor_loss = match phase {
            Phase::BehaviorCloning => kl.clone().mean(),
            Phase::Regularised { tau, .. } => (a_pi.mul(g_t).sum_dim(1).squeeze_dim::<1>(1).neg()
                + kl.clone().mul_scalar(tau))
            .mean(),
        };
        let figures = Tensor::cat(
            vec![bc_loss.clone().detach(), kl.clone().detach().mean()],
            0,
        );
        let mut grads = (bc_loss + actor_loss).backward();
        let g_beta = GradientsParams::from_module(&mut grads, &self.behavior);
        let g_actor = GradientsParams::from_module(&mut grads, &self.actor);
        self.behavior = self
            .behavior_opt
            .step(self.cfg.behavior_lr, self.behavior.clone(), g_beta);
        self.actor = self
            .actor_opt
            .step(self.cfg.actor_lr, self.actor.clone(), g_actor);

        let f: Vec<f32> = figures
            .into_data()
            .try_to_vec::<f32>()
            .expect("f32 figures");
        // q_pi is [K × B], k-major.
        let (mut q_sum, mut var_sum) = (0.0f64, 0.0f64);
        for r in 0..b {
            let m = (0..k).map(|c| q_pi[c * b + r] as f64).sum::<f64>() / k as f64;
            q_sum += m;
            var_sum += (0..k)
                .map(|c| (q_pi[c * b + r] as f64 - m).powi(2))
                .sum::<f64>()
                / k as f64;
        }
        let q_mean = q_sum / b as f64;
        let kl_mean = f[1] as f64;
        let actor_loss = match phase {
            Phase::BehaviorCloning => kl_mean,
            Phase::Regularised { tau, .. } => -q_mean + tau * kl_mean,
        };
        UpdateStats {
            bc_loss: f[0] as f64,
            critic_loss,
            actor_loss,
            q_mean,
            kl: kl_mean,
            var_q: var_sum / b as f64,
        }
    }

    /// The s' side of the TD target, shared by both engines, on plain tensors: `s'`,
    /// `a' = μ(s') + σ ε'` and, when τ is finite and positive, τ with `KL(π(·|s') ‖ β(·|s'))`.
    pub(crate) fn next_side(
        &self,
        batch: &Batch,
        noise: &Noise,
        phase: Phase,
    ) -> (Tensor<2>, Tensor<2>, Option<(f64, Tensor<1>)>) {
        let (b, od, ad) = (batch.size, self.obs_dim, self.act_dim);
        let p = self.plain.clone();
        let (actor, behavior) = (self.actor.valid(), self.behavior.valid());
        let s2 = self.tensor2(&batch.next_obs, b, od, &p);
        let mu2 = actor.mean(s2.clone());
        let ls2 = actor.log_std();
        let eps2 = self.tensor2(&noise.eps_next, b, ad, &p);
        let a2 = mu2.clone() + ls2.clone().exp().unsqueeze::<2>() * eps2;
        let kl2 = match phase {
            Phase::Regularised { tau, .. } if tau > 0.0 && self.cfg.target_kl => Some((
                tau,
                gaussian::kl(mu2, ls2, behavior.mean(s2.clone()), behavior.log_std()),
            )),
            _ => None,
        };
        (s2, a2, kl2)
    }

    /// The ablation `TrainConfig::actor_log_std`: from the first update after behavior
    /// cloning on, π's log-std is set to that value and held there (cloning learns it).
    /// Idempotent, so a resumed or forked run holds it from its first update too.
    fn hold_actor_log_std(&mut self, j: u64) {
        if let (Some(v), Phase::Regularised { .. }) =
            (self.cfg.actor_log_std, self.schedule.phase(j))
        {
            if !self.actor.log_std_fixed() {
                self.actor = self.actor.clone().with_fixed_log_std(v);
            }
        }
    }

    /// [`Learner::next_side`] as plain numbers for the fused engine: a' and KL(π ‖ β)(s').
    fn next_action(
        &self,
        batch: &Batch,
        noise: &Noise,
        phase: Phase,
    ) -> (Vec<f32>, Option<Vec<f32>>) {
        let (_, a2, kl2) = self.next_side(batch, noise, phase);
        let kl2 = kl2.map(|(_, k)| k.into_data().try_to_vec::<f32>().expect("f32"));
        (a2.into_data().try_to_vec::<f32>().expect("f32"), kl2)
    }

    /// `y = r + γ (1 − terminal) V(s')` with
    /// `V(s') = mean_k Q̄_k(s', a') − τ KL(π(·|s') ‖ β(·|s'))`, `a' = μ(s') + σ ε'`, on plain
    /// tensors (no autodiff graph). Termination stops the bootstrap; truncation does not
    /// (`Batch::terminal` is 1 only on termination).
    fn td_target(&self, batch: &Batch, noise: &Noise, phase: Phase) -> Tensor<1> {
        let (s2, a2, kl2) = self.next_side(batch, noise, phase);
        let q2 = self.target.forward(s2, a2).mean_dim(0).squeeze_dim::<1>(0); // [B]
        let v = match kl2 {
            Some((tau, kl2)) => q2 - kl2.mul_scalar(tau),
            None => q2,
        };
        self.bootstrap(batch, v)
    }

    /// `y = r + γ (1 − terminal) v` on plain tensors, as a constant of the autodiff graph.
    /// Termination stops the bootstrap; truncation does not.
    pub(crate) fn bootstrap(&self, batch: &Batch, v: Tensor<1>) -> Tensor<1> {
        let p = self.plain.clone();
        let r = self.tensor1(&batch.rewards, &p);
        let not_done = self.tensor1(&batch.terminal, &p).neg().add_scalar(1.0);
        let y = r + not_done * v.mul_scalar(self.cfg.gamma);
        Tensor::from_inner(y).detach()
    }

    /// The current policy's mean map and log-std as plain numbers (for a linear policy: the
    /// `W s + b` of `anneal_datasets::policy::LinearPolicy`).
    pub fn policy_export(&self, which: Which) -> PolicyExport {
        let p = match which {
            Which::Actor => &self.actor,
            Which::Behavior => &self.behavior,
        };
        export(p)
    }
}

/// A baseline's figures of one update as one tensor, read back in one transfer by
/// [`read_figures`] after the optimiser step: β's loss, the critics' loss, the actor's loss,
/// mean and ensemble variance (population, over K, batch mean) of the critics `q [K, B]` at
/// the policy's action, mean KL(π ‖ β) of `kl [B]`, then the algorithm's own `extra` scalars.
pub(crate) fn update_figures(
    bc_loss: &Tensor<1>,
    critic_loss: &Tensor<1>,
    actor_loss: &Tensor<1>,
    q: Tensor<2>,
    kl: Tensor<1>,
    extra: Vec<Tensor<1>>,
) -> Tensor<1> {
    let q = q.detach();
    let mut v = vec![
        bc_loss.clone().detach(),
        critic_loss.clone().detach(),
        actor_loss.clone().detach(),
        q.clone().mean(),
        kl.detach().mean(),
        q.var_bias(0).mean(),
    ];
    v.extend(extra);
    Tensor::cat(v, 0)
}

/// [`update_figures`] read back: the update's stats and every figure (`f[6..]` are the
/// algorithm's extras).
pub(crate) fn read_figures(figures: Tensor<1>) -> (UpdateStats, Vec<f32>) {
    let f: Vec<f32> = figures
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32 figures");
    let stats = UpdateStats {
        bc_loss: f[0] as f64,
        critic_loss: f[1] as f64,
        actor_loss: f[2] as f64,
        q_mean: f[3] as f64,
        kl: f[4] as f64,
        var_q: f[5] as f64,
    };
    (stats, f)
}

/// Line 6's behavior loss `−(1/B) Σ log β_ψ(a_i | s_i)` from β's mean and log-std at the
/// batch's states. An update in which π takes no gradient computes this alone, not
/// [`Learner::policy_terms`]: autodiff nodes built on parameters that no backward pass reaches
/// pile up in burn's graph (BCQ's backward grew from 4 ms to ~100 ms in 1500 updates).
pub(crate) fn behavior_loss(mean: Tensor<2>, log_std: Tensor<1>, a: Tensor<2>) -> Tensor<1> {
    gaussian::log_prob(mean, log_std, a).mean().neg()
}

/// What [`Learner::policy_terms`] computes: the batch's s and a, β's loss, π's mean,
/// log-std and sample, and KL(π ‖ β) per row.
pub(crate) struct PolicyTerms {
    pub(crate) s: Tensor<2>,
    pub(crate) a: Tensor<2>,
    pub(crate) bc_loss: Tensor<1>,
    pub(crate) mu: Tensor<2>,
    pub(crate) log_std: Tensor<1>,
    pub(crate) a_pi: Tensor<2>,
    pub(crate) kl: Tensor<1>,
}

/// Rows of `[a | b]`: `a` is `[rows × ac]`, `b` is `[rows × bc]`.
fn concat_rows(a: &[f32], ac: usize, b: &[f32], bc: usize, rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * (ac + bc));
    for r in 0..rows {
        out.extend_from_slice(&a[r * ac..(r + 1) * ac]);
        out.extend_from_slice(&b[r * bc..(r + 1) * bc]);
    }
    out
}

/// Which of the two Gaussian policies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Which {
    Actor,
    Behavior,
}

/// A policy as plain numbers: its layers (`w` row-major `[in, out]`, `b`) and its log-std.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PolicyExport {
    pub layers: Vec<(usize, usize, Vec<f32>, Vec<f32>)>,
    pub log_std: Vec<f32>,
}

impl PolicyExport {
    /// The linear policy `W s + b` (`W` `[act, obs]`), if the policy has one layer.
    pub fn linear(&self) -> Option<anneal_datasets::policy::LinearPolicy> {
        if self.layers.len() != 1 {
            return None;
        }
        let (inp, out, w, b) = &self.layers[0];
        let mut wt = vec![0.0f64; inp * out];
        for i in 0..*inp {
            for o in 0..*out {
                wt[o * inp + i] = w[i * out + o] as f64;
            }
        }
        Some(anneal_datasets::policy::LinearPolicy {
            obs_dim: *inp,
            act_dim: *out,
            w: wt,
            b: b.iter().map(|&x| x as f64).collect(),
        })
    }

    /// The mean action for one observation.
    pub fn mean(&self, obs: &[f32]) -> Vec<f32> {
        let mut x = obs.to_vec();
        let n = self.layers.len();
        for (k, (inp, out, w, b)) in self.layers.iter().enumerate() {
            let mut y = b.clone();
            for i in 0..*inp {
                for o in 0..*out {
                    y[o] += x[i] * w[i * out + o];
                }
            }
            if k + 1 < n {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            x = y;
        }
        x
    }
}

/// A Gaussian policy module as plain numbers.
pub fn export(p: &GaussianPolicy) -> PolicyExport {
    let vec = |t: Tensor<2>| t.into_data().try_into_vec::<f32>().expect("f32");
    PolicyExport {
        layers: p
            .layers
            .iter()
            .map(|l| {
                let [i, o] = l.w.val().dims();
                (
                    i,
                    o,
                    vec(l.w.val().inner()),
                    l.b.val()
                        .inner()
                        .into_data()
                        .try_into_vec::<f32>()
                        .expect("f32"),
                )
            })
            .collect(),
        log_std: p
            .log_std()
            .inner()
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32"),
    }
}
