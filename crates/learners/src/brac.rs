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
//!
//! The critics are `crate::parts::Critics`: burn's autodiff, or on the default backend the
//! fused CPU engine (`Critics::brac_side`; the actor's view on min_k Q_k as CQL's,
//! `crate::parts::fused_min_view`). `tests/learners/brac.rs` checks both engines agree.

use crate::algorithm::{baseline_phase, warmup_schedule, Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, BracVariant, TrainConfig};
use crate::gaussian;
use crate::models::{export, PolicyExport};
use crate::monitor::{Phase, TauSchedule};
use crate::parts::{
    behavior_loss, concat_rows, fused_min_view, fused_td_step, mean_groups, min_over_critics,
    next_side, policy_terms, read_figures, repeat_rows, to_vec, update_figures, CriticLoss,
    Critics, Ctx, Draws, NamedScalar, Policies, PolicyTerms, POLICY_FILES,
};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;
use std::path::Path;

/// How many extra standard normals one update draws: n samples of π at s' and at s.
pub fn noise_len(cfg: &TrainConfig, batch: usize, act_dim: usize) -> usize {
    2 * batch * cfg.brac.kl_samples * act_dim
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

/// The name of log α in `scalars.json` (the adaptive variant).
pub const LOG_ALPHA: &str = "brac_log_alpha";

/// BRAC: π, β (fitted first, then frozen), the critic ensemble and, in the adaptive variant,
/// log α.
pub struct Brac {
    pub ctx: Ctx,
    pub pol: Policies,
    pub critics: Critics,
    /// log α, for `BracVariant::Adaptive` (from ln `brac_alpha`).
    pub log_alpha: Option<NamedScalar>,
    /// Phase 1: `brac_behavior_updates` updates of β alone.
    pub schedule: TauSchedule,
}

impl Brac {
    /// With `fused` the critics run on the fused CPU engine.
    pub fn new(ctx: Ctx, seed: u64, fused: bool) -> Self {
        let cfg = &ctx.cfg;
        Brac {
            pol: Policies::init(&ctx, seed),
            critics: Critics::init(&ctx, seed, fused),
            log_alpha: (cfg.brac.variant == BracVariant::Adaptive)
                .then(|| NamedScalar::new(LOG_ALPHA, cfg.brac.alpha.max(1e-8).ln())),
            schedule: warmup_schedule(cfg.brac.behavior_updates, cfg.tau_every),
            ctx,
        }
    }

    /// BRAC's current α (fixed, or the adaptive multiplier).
    pub fn alpha(&self) -> f64 {
        match &self.log_alpha {
            None => self.ctx.cfg.brac.alpha,
            Some(s) => s.adam.value.exp(),
        }
    }

    /// One BRAC update (module doc).
    fn step(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        if self.schedule.phase(j) == Phase::BehaviorCloning {
            return self.fit_behavior(batch);
        }
        let alpha = self.alpha();
        let (ctx, pol, critics) = (&self.ctx, &mut self.pol, &mut self.critics);
        let cfg = &ctx.cfg;
        let (b, ad) = (batch.size, ctx.act_dim);
        let n = cfg.brac.kl_samples;
        // β is frozen now: a constant, with no autodiff nodes on its parameters.
        let terms = policy_terms(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            false,
        );
        let p = ctx.plain.clone();
        let mut draws = Draws::new(&noise.extra);
        let (eps_next, eps_now) = (draws.take(b * n * ad), draws.take(b * n * ad));

        // ── Critics: the value penalty at s', on plain tensors. ──
        let next = next_side(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            Phase::BehaviorCloning,
        );
        let (s2, a2) = (next.s2, next.a2);
        let (actor, behavior) = (pol.actor.module.valid(), pol.behavior.module.valid());
        let s2_rep = repeat_rows(s2.clone(), n);
        let (mu2, ls2) = (actor.mean(s2_rep.clone()), actor.log_std());
        let a2_n =
            mu2.clone() + ls2.clone().exp().unsqueeze::<2>() * ctx.tensor2(eps_next, b * n, ad, &p);
        let d2 = sampled_kl(
            gaussian::log_prob(mu2, ls2, a2_n.clone()),
            gaussian::log_prob(behavior.mean(s2_rep), behavior.log_std(), a2_n),
            n,
        );
        let side = critics.brac_side(ctx, batch, &terms, s2, a2, d2.mul_scalar(alpha));

        // ── Actor: policy regularisation with D̂(s) from reparameterised samples. ──
        let s_rep = repeat_rows(terms.s.clone(), n);
        let mu_rep = repeat_rows(terms.mu.clone(), n);
        let e = ctx.tensor2(eps_now, b * n, ad, &ctx.device);
        let a_n = mu_rep.clone() + terms.log_std.clone().exp().unsqueeze::<2>() * e;
        let beta_mean = Tensor::from_inner(behavior.mean(s_rep.inner()));
        let beta_ls = Tensor::from_inner(behavior.log_std());
        let d = sampled_kl(
            gaussian::log_prob(mu_rep, terms.log_std.clone(), a_n.clone()),
            gaussian::log_prob(beta_mean, beta_ls, a_n),
            n,
        );
        let actor_loss = (side.actor_q.neg() + d.clone().mul_scalar(alpha)).mean();

        let figures = update_figures(
            &terms.bc_loss,
            &side.critic_loss.figure(&ctx.device),
            &actor_loss,
            side.q_pi,
            terms.kl,
            vec![d.detach().mean()],
        );
        // β is frozen now: its loss (a figure here) is left out of the sum; it takes no step.
        let mut grads = side.critic_loss.add_to(actor_loss).backward();
        pol.step(&mut grads);
        critics.step(&mut grads, cfg.polyak);
        let (mut stats, [divergence]) = read_figures::<1>(figures);
        if let Some(min_q) = side.mean_min_q {
            // The fused engine's actor loss in the graph is a surrogate with the gradient of
            // `min_k Q_k(s, ã)`; the figure is the value of the real one.
            stats.actor_loss = -min_q + alpha * divergence;
        }
        if let Some(s) = self.log_alpha.as_mut() {
            let g = alpha_dual_grad(alpha, cfg.brac.epsilon, divergence);
            s.adam
                .step_within(g, cfg.actor_lr, cfg.adam_eps, -10.0, 10.0);
        }
        stats
    }

    /// Phase 1: β_ψ alone (π takes no gradient: no `policy_terms`, see `behavior_loss`; the
    /// KL figure on plain tensors).
    fn fit_behavior(&mut self, batch: &Batch) -> UpdateStats {
        let (ctx, pol) = (&self.ctx, &mut self.pol);
        let (b, od) = (batch.size, ctx.obs_dim);
        let (s, a) = ctx.states_actions(batch);
        let beta = &pol.behavior.module;
        let bc_loss = behavior_loss(beta.mean(s), beta.log_std(), a);
        let s = ctx.tensor2(&batch.obs, b, od, &ctx.plain);
        let (pi, beta) = (pol.actor.module.valid(), beta.valid());
        let kl = gaussian::kl(
            pi.mean(s.clone()),
            pi.log_std(),
            beta.mean(s),
            beta.log_std(),
        );
        let figures = Tensor::cat(vec![bc_loss.clone().detach().inner(), kl.mean()], 0);
        let mut grads = bc_loss.backward();
        pol.step(&mut grads);
        let f: Vec<f32> = figures.into_data().try_into_vec::<f32>().expect("f32");
        UpdateStats {
            bc_loss: f[0] as f64,
            kl: f[1] as f64,
            ..UpdateStats::default()
        }
    }
}

impl Algorithm for Brac {
    fn algo(&self) -> Algo {
        Algo::Brac
    }
    fn noise(&self) -> Noise {
        let cfg = &self.ctx.cfg;
        let ad = self.ctx.act_dim;
        Noise::with_extra(cfg.batch_size, ad, noise_len(cfg, cfg.batch_size, ad))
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
        baseline_phase(Algo::Brac, phase)
    }
    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.save(dir)?;
        self.critics.save(&self.ctx, dir)?;
        match &self.log_alpha {
            Some(s) => s.save(dir),
            None => Ok(()),
        }
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.load(dir)?;
        self.critics.load(&self.ctx, dir)?;
        match &mut self.log_alpha {
            Some(s) => s.load(dir),
            None => Ok(()),
        }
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
            scalars: self
                .log_alpha
                .iter()
                .map(|s| (LOG_ALPHA, s.adam.value))
                .collect(),
        }
    }
}

/// BRAC's critic side of one update (after the behavior phase).
struct BracSide {
    /// `Σ_k mean (Q_k(s, a) − y)²`: in the graph (burn), or its value (fused, stepped).
    critic_loss: CriticLoss,
    /// `Q_k(s, ã)` before the critics' step, `[K, B]`, outside the graph (the figures).
    q_pi: Tensor<2>,
    /// The actor's term: `min_k Q_k(s, ã)` through a no-grad view (burn), or the surrogate
    /// `ã · ∂ min_k Q_k / ∂a` with its gradient (fused).
    actor_q: Tensor<1>,
    /// The fused engine's `mean_b min_k Q_k(s, ã)`, the value its surrogate stands for.
    mean_min_q: Option<f64>,
}

impl Critics {
    /// The value penalty's TD step, `y = r + γ (1 − terminal) (min_k Q̄_k(s', a') − penalty)`
    /// with `penalty = α D̂(s')` (plain `[B]`), and the critics at ã before their step.
    fn brac_side(
        &mut self,
        ctx: &Ctx,
        batch: &Batch,
        terms: &PolicyTerms,
        s2: Tensor<2>,
        a2: Tensor<2>,
        penalty: Tensor<1>,
    ) -> BracSide {
        match self {
            Critics::Burn(c) => {
                let q2 = c.target.forward(s2, a2).min_dim(0).squeeze_dim::<1>(0);
                let y = ctx.bootstrap(batch, q2 - penalty);
                let (critic_loss, _) = c.td_loss(terms.s.clone(), terms.a.clone(), y);
                let q_pi = c.no_grad().forward(terms.s.clone(), terms.a_pi.clone()); // [K, B]
                BracSide {
                    critic_loss: CriticLoss::InGraph(critic_loss),
                    actor_q: q_pi.clone().min_dim(0).squeeze_dim::<1>(0),
                    q_pi,
                    mean_min_q: None,
                }
            }
            Critics::Fused(f) => {
                let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
                let k = f.num_critics();
                let x2 = concat_rows(&batch.next_obs, od, &to_vec(a2), ad, b);
                let q2 = min_over_critics(&f.forward_all(&x2, b, true), k);
                let pen = to_vec(penalty);
                let v: Vec<f32> = q2.iter().zip(&pen).map(|(q, p)| q - p).collect();
                let y = ctx.bootstrap_numbers(batch, &v);
                // The actor's view before the step, then the step.
                let (q_pi, actor_q) = fused_min_view(f, ctx, batch, &terms.a_pi, true);
                let critic_loss = fused_td_step(f, ctx, batch, &y);
                let min_q = min_over_critics(&q_pi, k);
                let mean_min_q = min_q.iter().map(|&x| x as f64).sum::<f64>() / b as f64;
                let q_pi = Tensor::from_inner(Tensor::<2>::from_data(
                    TensorData::new(q_pi, [k, b]),
                    &ctx.plain,
                ));
                BracSide {
                    critic_loss: CriticLoss::Stepped(critic_loss),
                    q_pi,
                    actor_q,
                    mean_min_q: Some(mean_min_q),
                }
            }
        }
    }
}
