//! Batch-constrained Q-learning (Fujimoto et al. 2019), continuous, the paper's BCQ baseline
//! (C.2.1), on the learner's critic ensemble, data and checkpoints. BCQ has no policy
//! network: it acts by perturbing samples of a generative model of the data's actions and
//! keeping the best one.
//!
//! One update (after the official `BCQ.train`, github.com/sfujim/BCQ):
//! 1. The VAE of the data's actions ([`Vae`]): `‖D(s, z) − a‖² + ½ KL`, `z = μ_z + σ_z ε`.
//! 2. Critics: for each s', N = `bcq_samples` actions `a'_j = ξ̄(s', D(s', z_j))`, z_j standard
//!    normals clipped to `[−0.5, 0.5]`, with the TARGET perturbation model
//!    `ξ(s, a) = clamp(a + Φ b tanh(f([s, a])), −b, b)` ([`perturb`]; Φ = `bcq_phi`, b =
//!    `action_bound`); `y = r + γ (1 − terminal) max_j [λ min_k Q̄_k(s', a'_j) + (1 − λ)
//!    max_k Q̄_k(s', a'_j)]` ([`soft_clipped_max`], λ = `target_lambda`: the official "soft
//!    clipped double Q-learning"), on plain tensors; loss `Σ_k mean (Q_k(s, a) − y)²`.
//! 3. The perturbation model ξ_φ: `−mean Q_1(s, ξ_φ(s, D(s, z)))` with the decoded action
//!    detached, through a no-grad view of the first critic (the official `critic.q1`).
//! 4. β_ψ by maximum likelihood, as in every algorithm here (it only feeds the KL figure,
//!    which is reported as 0: BCQ has no π, and [`Bcq`] holds none).
//! 5. One backward pass over the sum of the four losses; Adam steps of β, the critics (then
//!    their Polyak target), the VAE (`vae_lr`) and ξ_φ (`actor_lr`, then its Polyak target).
//!
//! The figures `q_mean` / `var_q` are the critics at BCQ's chosen actions on the batch (the
//! argmax over N perturbed samples at s, as when acting): mean and population variance over
//! the K critics, batch mean.
//!
//! Acting ([`BcqPolicy`]): N candidates `ξ_φ(s, D(s, z_j))` (online perturbation model), the
//! argmax of Q_1. The official code draws 100 candidates from a fresh random generator at
//! every call; here N = `bcq_samples` (as in training) and the latents of a state are drawn
//! from a generator seeded by a hash of its observation, so evaluation is deterministic: the
//! action is a function of the state alone.
//!
//! Where this differs from the official code: K = `num_critics` (4) critics instead of 2 (the
//! min/max of the target run over all K; the actor follows Q_1, the ensemble's first); the
//! four losses take one backward pass on this update's networks (the official code steps the
//! VAE, then the critics, then the actor in turn, each on the networks the previous step left),
//! so the actor sees the critics before, not after, this update's critic step.

use crate::algorithm::{baseline_phase, warmup_schedule, Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, TrainConfig};
use crate::models::{
    clipped_latent, export, CriticEnsemble, GaussianPolicy, Mlp, PolicyExport, Vae,
};
use crate::monitor::{Phase, TauSchedule};
pub use crate::parts::soft_clipped_max;
use crate::parts::{
    behavior_loss, concat_rows, floats_of, fused_td_step, init_behavior, load_module, read_figures,
    repeat_rows, save_module, soft_clipped_max_numbers, to_vec, update_figures, CriticLoss,
    Critics, Ctx, Draws, Trained,
};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::path::Path;

/// How many extra standard normals one update draws: the VAE's ε `[B, L]`, the latents of
/// the N target samples at s' `[B·N, L]` and of the N candidates at s `[B·N, L]` (L = 2·dim A).
pub fn noise_len(cfg: &TrainConfig, batch: usize, act_dim: usize) -> usize {
    let latent = 2 * act_dim;
    batch * latent * (1 + 2 * cfg.bcq.samples)
}

/// The perturbation `ξ = Φ b tanh(model([s, a]))`, each entry in `[−Φ b, Φ b]`.
pub fn perturbation(model: &Mlp, s: Tensor<2>, a: Tensor<2>, phi: f64, bound: f64) -> Tensor<2> {
    model
        .forward(Tensor::cat(vec![s, a], 1))
        .tanh()
        .mul_scalar(phi * bound)
}

/// The perturbed action `clamp(a + ξ(s, a), −b, b)` (the official `Actor.forward`).
pub fn perturb(model: &Mlp, s: Tensor<2>, a: Tensor<2>, phi: f64, bound: f64) -> Tensor<2> {
    let xi = perturbation(model, s, a.clone(), phi, bound);
    (a + xi).clamp(-bound, bound)
}

/// The ensemble's first critic alone (K = 1), sharing its weights' values: Q_1, the critic
/// BCQ's actor follows and acts with.
pub fn first_critic(c: &CriticEnsemble) -> CriticEnsemble {
    let first = |ps: &[burn::module::Param<Tensor<3>>]| {
        ps.iter()
            .map(|p| p.clone().map(|t| t.narrow(0, 0, 1)))
            .collect()
    };
    CriticEnsemble {
        w: first(&c.w),
        b: first(&c.b),
    }
}

/// BCQ's choice among N candidates per state: `cand [B·N, A]` (decoded samples, rows as
/// [`repeat_rows`] lays them out) are perturbed by `model` at `s_rep [B·N, S]`, and each
/// state keeps the one of highest `Q_1` (`q1`, a one-critic ensemble): `[B, A]`.
fn choose(
    q1: &CriticEnsemble,
    model: &Mlp,
    s_rep: Tensor<2>,
    cand: Tensor<2>,
    n: usize,
    phi: f64,
    bound: f64,
) -> Tensor<2> {
    let a = perturb(model, s_rep.clone(), cand, phi, bound);
    let q = q1.forward(s_rep, a.clone()).reshape([a.dims()[0]]);
    best_of(q, a, n)
}

/// Each state's candidate of highest `q`: `q [B·N]` (Q_1 of the perturbed candidates
/// `a [B·N, A]`, rows as [`repeat_rows`] lays them out) → `[B, A]`.
fn best_of(q: Tensor<1>, a: Tensor<2>, n: usize) -> Tensor<2> {
    let [bn, ad] = a.dims();
    let b = bn / n;
    let idx = q
        .reshape([b, n])
        .argmax(1)
        .unsqueeze_dim::<3>(2)
        .repeat_dim(2, ad); // [B, 1, A]
    a.reshape([b, n, ad]).gather(1, idx).reshape([b, ad])
}

fn perturb_sizes(cfg: &TrainConfig, obs_dim: usize, act_dim: usize) -> Vec<usize> {
    let mut sizes = vec![obs_dim + act_dim];
    sizes.extend(&cfg.bcq.perturb_hidden);
    sizes.push(act_dim);
    sizes
}

/// BCQ: β_ψ (for the KL figure), the critic ensemble, the VAE of the data's actions, and the
/// perturbation model ξ_φ with its Polyak target. No policy network.
pub struct Bcq {
    pub ctx: Ctx,
    pub behavior: Trained<GaussianPolicy>,
    pub critics: Critics,
    pub vae: Trained<Vae>,
    pub perturb: Trained<Mlp>,
    /// ξ̄, plain.
    pub perturb_target: Mlp,
    pub schedule: TauSchedule,
}

/// What every checkpoint of a BCQ run keeps: what [`BcqPolicy`] acts through (and β).
pub const ACTING_FILES: [&str; 4] = ["behavior.bpk", "vae.bpk", "perturb.bpk", "critic.bpk"];

impl Bcq {
    /// β from seed + 2, the critics from seed + 3, the VAE from seed + 11, ξ_φ from seed + 13.
    /// With `fused` the critics run on the fused CPU engine.
    pub fn new(ctx: Ctx, seed: u64, fused: bool) -> Self {
        let cfg = &ctx.cfg;
        let vae = Vae::init(
            &cfg.bcq.vae_hidden,
            cfg.action_bound,
            ctx.obs_dim,
            ctx.act_dim,
            seed.wrapping_add(11),
            &ctx.device,
        );
        let perturb = Mlp::init(
            &perturb_sizes(cfg, ctx.obs_dim, ctx.act_dim),
            seed.wrapping_add(13),
            &ctx.device,
        );
        Bcq {
            behavior: init_behavior(&ctx, seed),
            critics: Critics::init(&ctx, seed, fused),
            vae: Trained::new(&ctx, vae, cfg.bcq.vae_lr),
            perturb_target: perturb.valid(),
            perturb: Trained::new(&ctx, perturb, cfg.actor_lr),
            schedule: warmup_schedule(0, cfg.tau_every),
            ctx,
        }
    }

    /// One BCQ update (module doc).
    fn step(&mut self, batch: &Batch, noise: &Noise) -> UpdateStats {
        let ctx = &self.ctx;
        let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
        let n = ctx.cfg.bcq.samples;
        let (phi, bound) = (ctx.cfg.bcq.phi, ctx.cfg.action_bound);
        let p = ctx.plain.clone();
        let dev = ctx.device.clone();
        // β's loss alone (BCQ has no π).
        let (s, a) = ctx.states_actions(batch);
        let beta = &self.behavior.module;
        let bc_loss = behavior_loss(beta.mean(s.clone()), beta.log_std(), a.clone());
        let vae = &self.vae.module;
        let perturb_model = &self.perturb.module;
        let perturb_target = &self.perturb_target;
        let lat = vae.latent;
        let mut d = Draws::new(&noise.extra);

        // ── 1. The VAE of the data's actions. ──
        let eps = ctx.tensor2(d.take(b * lat), b, lat, &dev);
        let vae_loss = vae.loss(s.clone(), a.clone(), eps);

        // ── 2. Critics: y = r + γ (1 − terminal) max_j soft-clipped Q̄(s', ξ̄(s', D(s', z_j))). ──
        let vae_p = vae.valid();
        let s2_rep = repeat_rows(ctx.tensor2(&batch.next_obs, b, od, &p), n);
        let z2 = ctx.tensor2(&clipped_latent(d.take(b * n * lat)), b * n, lat, &p);
        let a2 = perturb(
            perturb_target,
            s2_rep.clone(),
            vae_p.decode(s2_rep.clone(), z2),
            phi,
            bound,
        );

        // ── N decoded candidates per state at s (plain: constants for ξ_φ and the critics),
        // perturbed by ξ_φ: the figures' candidates. ──
        let s_rep = repeat_rows(ctx.tensor2(&batch.obs, b, od, &p), n);
        let z = ctx.tensor2(&clipped_latent(d.take(b * n * lat)), b * n, lat, &p);
        let cand = vae_p.decode(s_rep.clone(), z); // [B·N, A]

        // ── 3. ξ_φ's action at one decoded sample per state (detached). ──
        let sampled = cand
            .clone()
            .reshape([b, n, ad])
            .narrow(1, 0, 1)
            .reshape([b, ad]);
        let a_actor = perturb(
            perturb_model,
            s.clone(),
            Tensor::from_inner(sampled),
            phi,
            bound,
        );
        let perturbed = perturb(&perturb_model.valid(), s_rep.clone(), cand, phi, bound);
        let lambda = ctx.cfg.bcq.target_lambda;
        let side = self.critics.bcq_side(
            ctx,
            batch,
            (s2_rep, a2),
            &a_actor,
            (s_rep, perturbed),
            lambda,
        );
        // ξ_φ: −mean Q_1(s, ξ_φ(s, D(s, z))).
        let actor_loss = side.actor_q1.mean().neg();
        // KL(π ‖ β) means nothing for BCQ, which has no π: reported as 0.
        let figures = update_figures(
            &bc_loss,
            &side.critic_loss.figure(&dev),
            &actor_loss,
            side.q_chosen,
            Tensor::zeros([1], &dev),
            vec![],
        );

        // ── 4–5. One backward pass over the sum; each loss reaches only its own parameters
        // (the fused engine's critics have stepped already). ──
        let mut grads = side
            .critic_loss
            .add_to(bc_loss + vae_loss + actor_loss)
            .backward();
        let polyak = ctx.cfg.polyak;
        self.behavior.step(&mut grads);
        self.critics.step(&mut grads, polyak);
        self.vae.step(&mut grads);
        self.perturb.step(&mut grads);
        let target = std::mem::replace(&mut self.perturb_target, self.perturb.module.valid());
        self.perturb_target = crate::models::polyak(target, &self.perturb.module, polyak);

        let mut stats = read_figures::<0>(figures).0;
        if let Some(q1) = side.mean_q1 {
            // The fused engine's actor loss in the graph is a surrogate with the gradient of
            // `Q_1(s, ξ_φ)`; the figure is the value of the real one.
            stats.actor_loss = -q1;
        }
        stats
    }
}

/// BCQ's critic side of one update.
struct BcqSide {
    /// `Σ_k mean (Q_k(s, a) − y)²`: in the graph (burn), or its value (fused, stepped).
    critic_loss: CriticLoss,
    /// `Q_1(s, ξ_φ)` per state through a no-grad view (burn), or the surrogate
    /// `ξ_φ · ∂Q_1/∂a` with its gradient (fused), `[B]`.
    actor_q1: Tensor<1>,
    /// The fused engine's `mean_b Q_1(s, ξ_φ)`, the value its surrogate stands for.
    mean_q1: Option<f64>,
    /// Every critic at BCQ's chosen action of each state, before the step, `[K, B]`.
    q_chosen: Tensor<2>,
}

impl Critics {
    /// BCQ's uses of the critics, all on the weights before this update's step: the target
    /// `y = r + γ (1 − terminal) max_j soft-clipped Q̄(s′, a′_j)` from `next = (s′ rows, a′_j)`
    /// (plain, `[B·N, ·]`) and the TD step toward it; Q_1 at ξ_φ's action `a_actor`; and the
    /// figures' critics at the candidate of highest Q_1 among `cands = (s rows, perturbed
    /// candidates)` (plain, `[B·N, ·]`).
    fn bcq_side(
        &mut self,
        ctx: &Ctx,
        batch: &Batch,
        next: (Tensor<2>, Tensor<2>),
        a_actor: &Tensor<2>,
        cands: (Tensor<2>, Tensor<2>),
        lambda: f64,
    ) -> BcqSide {
        let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
        let n = cands.0.dims()[0] / b;
        match self {
            Critics::Burn(c) => {
                let q2 = c.target.forward(next.0, next.1); // [K, B·N]
                let y = ctx.bootstrap(batch, soft_clipped_max(q2, lambda, n));
                let (s, a) = ctx.states_actions(batch);
                let (critic_loss, _) = c.td_loss(s.clone(), a, y);
                let actor_q1 = first_critic(&c.no_grad())
                    .forward(s, a_actor.clone())
                    .reshape([b]);
                let critic_p = c.q().valid();
                let q1 = first_critic(&critic_p).forward(cands.0, cands.1.clone());
                let chosen = best_of(q1.reshape([b * n]), cands.1, n);
                BcqSide {
                    critic_loss: CriticLoss::InGraph(critic_loss),
                    actor_q1,
                    mean_q1: None,
                    q_chosen: Tensor::from_inner(
                        critic_p.forward(ctx.tensor2(&batch.obs, b, od, &ctx.plain), chosen),
                    ),
                }
            }
            Critics::Fused(f) => {
                let k = f.num_critics();
                let x2 = concat_rows(&to_vec(next.0), od, &to_vec(next.1), ad, b * n);
                let q2 = f.forward_all(&x2, b * n, true);
                let y = ctx.bootstrap_numbers(batch, &soft_clipped_max_numbers(&q2, k, lambda, n));
                // The figures: Q_1 at the candidates, every critic at the chosen one.
                let xc = concat_rows(&to_vec(cands.0), od, &to_vec(cands.1.clone()), ad, b * n);
                let q1 = f.forward_one(0, &xc, b * n);
                let q1 = Tensor::<1>::from_data(TensorData::new(q1, [b * n]), &ctx.plain);
                let chosen = best_of(q1, cands.1, n);
                let xs = concat_rows(&batch.obs, od, &to_vec(chosen), ad, b);
                let q_chosen = Tensor::<2>::from_data(
                    TensorData::new(f.forward_all(&xs, b, false), [k, b]),
                    &ctx.plain,
                );
                // ξ_φ's view of Q_1, then the step.
                let xa = concat_rows(&batch.obs, od, &to_vec(a_actor.clone().inner()), ad, b);
                let qa = f.forward_one(0, &xa, b);
                let actor_q1 = ctx.actor_surrogate(a_actor, &f.input_grad_one(0, &xa, b, od));
                let mean_q1 = qa.iter().map(|&q| q as f64).sum::<f64>() / b as f64;
                let critic_loss = fused_td_step(f, ctx, batch, &y);
                BcqSide {
                    critic_loss: CriticLoss::Stepped(critic_loss),
                    actor_q1,
                    mean_q1: Some(mean_q1),
                    q_chosen: Tensor::from_inner(q_chosen),
                }
            }
        }
    }
}

/// BCQ's policy as plain numbers for evaluation (no autodiff, CPU).
#[derive(Debug)]
pub struct BcqPolicy {
    vae: Vae,
    perturb: Mlp,
    /// Q_1 alone (a one-critic ensemble).
    q1: CriticEnsemble,
    phi: f64,
    bound: f64,
    samples: usize,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
}

impl BcqPolicy {
    /// From a checkpoint directory (files vae.bpk, perturb.bpk, critic.bpk: [`ACTING_FILES`],
    /// kept in every checkpoint of a BCQ run).
    pub fn load(
        dir: &std::path::Path,
        cfg: &TrainConfig,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<BcqPolicy, LearnerError> {
        crate::checkpoint::verify(dir)?;
        let device = Device::flex();
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        let file = |name: &str| -> Result<std::path::PathBuf, LearnerError> {
            let p = dir.join(name);
            if p.exists() {
                Ok(p)
            } else {
                Err(LearnerError::ckpt(
                    dir,
                    format!("{name} is missing: not a checkpoint of a BCQ run"),
                ))
            }
        };
        let vae = Vae::init(
            &cfg.bcq.vae_hidden,
            cfg.action_bound,
            obs_dim,
            act_dim,
            0,
            &device,
        )
        .try_load_file(file("vae.bpk")?)
        .map_err(err)?;
        let perturb = Mlp::init(&perturb_sizes(cfg, obs_dim, act_dim), 0, &device)
            .try_load_file(file("perturb.bpk")?)
            .map_err(err)?;
        let critic = CriticEnsemble::init(cfg, obs_dim, act_dim, 0, &device)
            .try_load_file(file("critic.bpk")?)
            .map_err(err)?;
        Ok(BcqPolicy {
            vae,
            perturb,
            q1: first_critic(&critic),
            phi: cfg.bcq.phi,
            bound: cfg.action_bound,
            samples: cfg.bcq.samples,
            obs_dim,
            act_dim,
            device,
        })
    }

    /// From a live learner (for tests).
    pub fn from_learner(l: &Bcq) -> BcqPolicy {
        let device = Device::flex();
        let cfg = &l.ctx.cfg;
        BcqPolicy {
            vae: l.vae.module.valid().to_device(&device),
            perturb: l.perturb.module.valid().to_device(&device),
            q1: first_critic(&l.critics.modules(&l.ctx).0.valid()).to_device(&device),
            phi: cfg.bcq.phi,
            bound: cfg.action_bound,
            samples: cfg.bcq.samples,
            obs_dim: l.ctx.obs_dim,
            act_dim: l.ctx.act_dim,
            device,
        }
    }

    /// Actions for `rows` observations (row-major), into out [rows × act_dim]. Deterministic:
    /// the latent draws of a row come from a generator seeded by a hash of that row's
    /// observation bits, so the action is a function of the state alone (independent of
    /// batching or of which env asks).
    pub fn act(&self, obs: &[f32], rows: usize, out: &mut [f32]) {
        let (od, ad, n, lat) = (self.obs_dim, self.act_dim, self.samples, self.vae.latent);
        assert_eq!(obs.len(), rows * od, "obs is not rows × obs_dim");
        assert_eq!(out.len(), rows * ad, "out is not rows × act_dim");
        if rows == 0 {
            return;
        }
        let mut z = Vec::with_capacity(rows * n * lat);
        for r in 0..rows {
            let mut rng = rand::rngs::StdRng::seed_from_u64(obs_seed(&obs[r * od..(r + 1) * od]));
            z.extend((0..n * lat).map(|_| {
                let e: f32 = StandardNormal.sample(&mut rng);
                e.clamp(-0.5, 0.5)
            }));
        }
        let s = Tensor::<2>::from_data(TensorData::new(obs.to_vec(), [rows, od]), &self.device);
        let z = Tensor::<2>::from_data(TensorData::new(z, [rows * n, lat]), &self.device);
        let s_rep = repeat_rows(s, n);
        let cand = self.vae.decode(s_rep.clone(), z);
        let a = choose(
            &self.q1,
            &self.perturb,
            s_rep,
            cand,
            n,
            self.phi,
            self.bound,
        );
        let v: Vec<f32> = a.into_data().try_into_vec::<f32>().expect("f32 actions");
        out.copy_from_slice(&v);
    }
}

/// A seed from an observation's bits (FNV-1a, then SplitMix64's finaliser).
fn obs_seed(obs: &[f32]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for x in obs {
        for byte in x.to_bits().to_le_bytes() {
            h ^= byte as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h ^= h >> 30;
    h = h.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h ^= h >> 27;
    h = h.wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
}

impl Algorithm for Bcq {
    fn algo(&self) -> Algo {
        Algo::Bcq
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
        baseline_phase(Algo::Bcq, phase)
    }
    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.behavior.save(dir, "behavior")?;
        self.critics.save(&self.ctx, dir)?;
        self.vae.save(dir, "vae")?;
        self.perturb.save(dir, "perturb")?;
        save_module(&self.perturb_target, dir, "perturb-target")
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.behavior.load(dir, "behavior")?;
        self.critics.load(&self.ctx, dir)?;
        self.vae.load(dir, "vae")?;
        self.perturb.load(dir, "perturb")?;
        self.perturb_target = load_module(self.perturb_target.clone(), dir, "perturb-target")?;
        Ok(())
    }
    fn acting_files(&self) -> &'static [&'static str] {
        &ACTING_FILES
    }
    fn actor(&self) -> Option<PolicyExport> {
        None
    }
    fn behavior(&self) -> PolicyExport {
        export(&self.behavior.module)
    }
    fn content(&self) -> Content {
        let mut floats = Vec::new();
        floats_of(&self.behavior.module, &mut floats);
        self.critics.push_floats(&self.ctx, &mut floats);
        floats_of(&self.vae.module, &mut floats);
        floats_of(&self.perturb.module, &mut floats);
        floats_of(&self.perturb_target, &mut floats);
        Content {
            floats,
            scalars: Vec::new(),
        }
    }
}
