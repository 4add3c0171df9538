//! The parts every continuous algorithm is built from, and nothing that belongs to one of
//! them: the run's sizes and devices ([`Ctx`]), a network with its Adam ([`Trained`]), the
//! burn critic ensemble with its Polyak target ([`BurnCritics`]) and the ensemble on either
//! engine ([`Critics`]: burn's autodiff or the fused CPU engine), the policy side of an update
//! ([`policy_terms`], [`next_side`], [`behavior_loss`]), the TD target's bootstrap, the
//! figures of an update read back in one transfer, one learned scalar with its own Adam
//! ([`ScalarAdam`]) and a cursor over an update's extra random numbers ([`Draws`]).
//!
//! Each algorithm (`crate::continuation`, `crate::cql`, `crate::bcq`, `crate::bear`,
//! `crate::crr`, `crate::abm`, `crate::brac`) owns the parts it uses as fields of its own
//! struct, writes and reads their checkpoint files, and steps them after its backward pass.
//! This module imports none of them.

use crate::algorithm::{Noise, UpdateStats};
use crate::config::TrainConfig;
use crate::fused::{Adam, FusedCritics};
use crate::gaussian;
use crate::models::{CriticEnsemble, GaussianPolicy};
use crate::monitor::Phase;
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What every algorithm of a run knows: its config, the sizes of the data, and the devices.
pub struct Ctx {
    pub cfg: TrainConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// The autodiff device the parameters live on.
    pub device: Device,
    /// The same device without autodiff, for TD targets and target networks.
    pub plain: Device,
    /// The fused engine's sgemm (`--backend fused-pinned` pins it).
    pub kernels: crate::fused::Kernels,
}

impl Ctx {
    /// `device` is a plain device (the backend chosen at the edge); autodiff is added here.
    pub fn new(cfg: &TrainConfig, obs_dim: usize, act_dim: usize, device: &Device) -> Ctx {
        Ctx {
            cfg: cfg.clone(),
            obs_dim,
            act_dim,
            device: device.clone().autodiff(),
            plain: device.clone(),
            kernels: crate::fused::Kernels::Gemm,
        }
    }

    /// A fresh Adam with the config's ε.
    pub fn adam(&self) -> ModuleOptimizer {
        AdamConfig::new()
            .with_epsilon(self.cfg.adam_eps as f32)
            .init()
    }

    /// `rows × cols` numbers as a tensor on `device`.
    pub fn tensor2(&self, v: &[f32], rows: usize, cols: usize, device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v.to_vec(), [rows, cols]), device)
    }

    pub fn tensor1(&self, v: &[f32], device: &Device) -> Tensor<1> {
        Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), device)
    }

    /// The batch's states and actions on the autodiff device.
    pub fn states_actions(&self, batch: &Batch) -> (Tensor<2>, Tensor<2>) {
        let (b, od, ad) = (batch.size, self.obs_dim, self.act_dim);
        (
            self.tensor2(&batch.obs, b, od, &self.device),
            self.tensor2(&batch.actions, b, ad, &self.device),
        )
    }

    /// `y = r + γ (1 − terminal) v` on plain tensors, as a constant of the autodiff graph.
    /// Termination stops the bootstrap; truncation does not (`Batch::terminal` is 1 only on
    /// termination).
    pub fn bootstrap(&self, batch: &Batch, v: Tensor<1>) -> Tensor<1> {
        let p = self.plain.clone();
        let r = self.tensor1(&batch.rewards, &p);
        let not_done = self.tensor1(&batch.terminal, &p).neg().add_scalar(1.0);
        let y = r + not_done * v.mul_scalar(self.cfg.gamma);
        Tensor::from_inner(y).detach()
    }

    /// [`Self::bootstrap`] on numbers (the fused engine's): `r + γ (1 − terminal) v`, `[B]`.
    pub fn bootstrap_numbers(&self, batch: &Batch, v: &[f32]) -> Vec<f32> {
        let gamma = self.cfg.gamma as f32;
        (0..batch.size)
            .map(|i| batch.rewards[i] + gamma * (1.0 - batch.terminal[i]) * v[i])
            .collect()
    }

    /// The actor's surrogate term `ã · g` per row, `[B]`, for the fused engine's input
    /// gradient `g = ∂Q/∂a` at ã (`[B × A]` numbers): its gradient by θ is that of the
    /// critics' value the gradient was taken of.
    pub fn actor_surrogate(&self, a_pi: &Tensor<2>, g: &[f32]) -> Tensor<1> {
        let b = a_pi.dims()[0];
        let g = self.tensor2(g, b, self.act_dim, &self.device);
        a_pi.clone().mul(g).sum_dim(1).squeeze_dim::<1>(1)
    }
}

/// A network trained by its own Adam at its own learning rate.
pub struct Trained<M> {
    pub module: M,
    pub opt: ModuleOptimizer,
    pub lr: f64,
}

impl<M: Module + Clone> Trained<M> {
    pub fn new(ctx: &Ctx, module: M, lr: f64) -> Self {
        Trained {
            module,
            opt: ctx.adam(),
            lr,
        }
    }

    /// One Adam step on this network's part of `grads`.
    pub fn step(&mut self, grads: &mut burn::tensor::Gradients) {
        let g = GradientsParams::from_module(grads, &self.module);
        self.module = self.opt.step(self.lr, self.module.clone(), g);
    }

    /// Writes `NAME.bpk` (the weights) and `NAME-opt.bpk` (the Adam state) into `dir`.
    pub fn save(&self, dir: &Path, name: &str) -> Result<(), LearnerError> {
        save_module(&self.module, dir, name)?;
        save_optimizer(&self.opt, &dir.join(format!("{name}-opt.bpk")))
            .map_err(|e| LearnerError::ckpt(dir, e))
    }

    /// Reads what [`Trained::save`] wrote.
    pub fn load(&mut self, dir: &Path, name: &str) -> Result<(), LearnerError> {
        self.module = load_module(self.module.clone(), dir, name)?;
        let p = need(dir, &format!("{name}-opt.bpk"))?;
        let opt = std::mem::replace(&mut self.opt, AdamConfig::new().init());
        self.opt = opt.load(p).map_err(|e| LearnerError::ckpt(dir, e))?;
        Ok(())
    }
}

/// Writes `module` as `dir/NAME.bpk`.
pub fn save_module<M: Module + Clone>(
    module: &M,
    dir: &Path,
    name: &str,
) -> Result<(), LearnerError> {
    module
        .clone()
        .save_file(dir.join(format!("{name}.bpk")))
        .map_err(|e| LearnerError::ckpt(dir, e))
}

/// Reads `dir/NAME.bpk` into `module` (a missing file is an error naming it).
pub fn load_module<M: Module>(module: M, dir: &Path, name: &str) -> Result<M, LearnerError> {
    let p = need(dir, &format!("{name}.bpk"))?;
    module
        .try_load_file(p)
        .map_err(|e| LearnerError::ckpt(dir, e))
}

/// `dir/name`, or an error saying that the checkpoint lacks it.
pub fn need(dir: &Path, name: &str) -> Result<PathBuf, LearnerError> {
    let p = dir.join(name);
    if p.exists() {
        Ok(p)
    } else {
        Err(LearnerError::ckpt(
            dir,
            format!("{name} is missing: not a resumable checkpoint of this algorithm"),
        ))
    }
}

/// Writes `v` as pretty JSON at `path`, atomically.
pub fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), LearnerError> {
    let text = serde_json::to_string_pretty(v).expect("serialises");
    anneal_datasets::atomic_write(path, text.as_bytes()).map_err(|e| LearnerError::ckpt(path, e))
}

/// Reads the JSON file `dir/name` (a missing file is an error naming it).
pub fn read_json<T: serde::de::DeserializeOwned>(
    dir: &Path,
    name: &str,
) -> Result<T, LearnerError> {
    let p = need(dir, name)?;
    let text = std::fs::read_to_string(&p).map_err(|e| LearnerError::io(&p, e))?;
    serde_json::from_str(&text).map_err(|e| LearnerError::ckpt(&p, e))
}

/// π_θ and β_ψ, each with its Adam: the two Gaussian policies of every algorithm but BCQ
/// (which has β alone). Files `actor.bpk`, `behavior.bpk` (every checkpoint keeps them) and
/// `actor-opt.bpk`, `behavior-opt.bpk`.
pub struct Policies {
    pub actor: Trained<GaussianPolicy>,
    pub behavior: Trained<GaussianPolicy>,
}

/// The files of [`Policies`] that every checkpoint keeps (what evaluation reads).
pub const POLICY_FILES: [&str; 2] = ["actor.bpk", "behavior.bpk"];

impl Policies {
    /// π from seed + 1, β from seed + 2.
    pub fn init(ctx: &Ctx, seed: u64) -> Self {
        Policies {
            actor: Trained::new(
                ctx,
                init_policy(ctx, seed.wrapping_add(1)),
                ctx.cfg.actor_lr,
            ),
            behavior: init_behavior(ctx, seed),
        }
    }
    pub fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.actor.save(dir, "actor")?;
        self.behavior.save(dir, "behavior")
    }
    pub fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.actor.load(dir, "actor")?;
        self.behavior.load(dir, "behavior")
    }
    /// π's floats, then β's (the same-numbers order, `Algorithm::content`).
    pub fn push_floats(&self, out: &mut Vec<f32>) {
        floats_of(&self.actor.module, out);
        floats_of(&self.behavior.module, out);
    }
    /// β's step, then π's.
    pub fn step(&mut self, grads: &mut burn::tensor::Gradients) {
        self.behavior.step(grads);
        self.actor.step(grads);
    }
}

/// A Gaussian policy of the config's family from `seed`.
pub fn init_policy(ctx: &Ctx, seed: u64) -> GaussianPolicy {
    GaussianPolicy::init(&ctx.cfg, ctx.obs_dim, ctx.act_dim, seed, &ctx.device)
}

/// β_ψ (from seed + 2) with its Adam at `behavior_lr`.
pub fn init_behavior(ctx: &Ctx, seed: u64) -> Trained<GaussianPolicy> {
    Trained::new(
        ctx,
        init_policy(ctx, seed.wrapping_add(2)),
        ctx.cfg.behavior_lr,
    )
}

/// The critic ensemble on burn's autodiff, its Polyak target and its Adam. Files
/// `critic.bpk`, `target.bpk`, `critic-opt.bpk`.
pub struct BurnCritics {
    pub online: Trained<CriticEnsemble>,
    /// The target critics, plain (no autodiff).
    pub target: CriticEnsemble,
}

impl BurnCritics {
    /// From seed + 3.
    pub fn init(ctx: &Ctx, seed: u64) -> Self {
        let c = CriticEnsemble::init(
            &ctx.cfg,
            ctx.obs_dim,
            ctx.act_dim,
            seed.wrapping_add(3),
            &ctx.device,
        );
        BurnCritics {
            target: c.valid(),
            online: Trained::new(ctx, c, ctx.cfg.critic_lr),
        }
    }
    /// The online critics.
    pub fn q(&self) -> &CriticEnsemble {
        &self.online.module
    }
    /// The online critics without their graph: the actor's objective goes through this view,
    /// so only `∂Q/∂a` reaches θ.
    pub fn no_grad(&self) -> CriticEnsemble {
        self.online.module.clone().no_grad()
    }
    /// `Σ_k mean (Q_k(s, a) − y)²` and the critics at `(s, a)`, `[K, B]`.
    pub fn td_loss(&self, s: Tensor<2>, a: Tensor<2>, y: Tensor<1>) -> (Tensor<1>, Tensor<2>) {
        let q = self.online.module.forward(s, a);
        let loss = (q.clone() - y.unsqueeze::<2>()).square().mean_dim(1).sum();
        (loss, q)
    }
    /// The online critics' floats, then the target's (`Algorithm::content`).
    pub fn push_floats(&self, out: &mut Vec<f32>) {
        floats_of(self.q(), out);
        floats_of(&self.target, out);
    }
    /// Adam on the critics, then the target's Polyak step.
    pub fn step(&mut self, grads: &mut burn::tensor::Gradients, polyak: f64) {
        self.online.step(grads);
        let target = std::mem::replace(&mut self.target, self.online.module.valid());
        self.target = target.polyak_toward(&self.online.module, polyak);
    }
    pub fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.online.save(dir, "critic")?;
        save_module(&self.target, dir, "target")
    }
    pub fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.online.load(dir, "critic")?;
        self.target = load_module(self.target.clone(), dir, "target")?;
        Ok(())
    }
}

/// A critic ensemble on one of two engines, for the algorithms whose critics the fused engine
/// serves (the continuation family, CQL, CRR, ABM, BRAC, BCQ and BEAR). Both give the same math (`tests/learners/
/// continuation.rs` and `tests/learners/cql.rs` check them against each other update by
/// update); each keeps its own arithmetic, so each engine's numbers are its own. Each algorithm
/// writes its own calls on it (`impl Critics` in its module); the checkpoint files, the modules
/// and the Polyak step are here.
pub enum Critics {
    /// burn's autodiff: the critics' loss joins the update's one backward pass.
    Burn(BurnCritics),
    /// The fused CPU engine (`crate::fused`): it owns the weights, their targets and their
    /// Adam state, and steps the critics when their loss is computed.
    Fused(FusedCritics),
}

/// The fused engine's critic files beside the burn records: its Adam state.
pub const FUSED_STATE: &str = "critic-fused.bin";

/// Rows of `[a | b]`: `a` is `[rows × ac]`, `b` is `[rows × bc]`.
pub fn concat_rows(a: &[f32], ac: usize, b: &[f32], bc: usize, rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * (ac + bc));
    for r in 0..rows {
        out.extend_from_slice(&a[r * ac..(r + 1) * ac]);
        out.extend_from_slice(&b[r * bc..(r + 1) * bc]);
    }
    out
}

/// A tensor's numbers.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().expect("f32")
}

impl Critics {
    /// From seed + 3 (as [`BurnCritics::init`]); with `fused` on the fused engine.
    pub fn init(ctx: &Ctx, seed: u64, fused: bool) -> Self {
        let burn = BurnCritics::init(ctx, seed);
        if fused {
            Critics::Fused(
                FusedCritics::from_modules(burn.q(), &burn.target, ctx.cfg.batch_size)
                    .with_kernels(ctx.kernels),
            )
        } else {
            Critics::Burn(burn)
        }
    }

    /// The online critics' floats, then the target's (`Algorithm::content`).
    pub fn push_floats(&self, ctx: &Ctx, out: &mut Vec<f32>) {
        let (online, target) = self.modules(ctx);
        floats_of(&online, out);
        floats_of(&target, out);
    }

    /// The fused engine's Adam settings of the critics.
    pub fn fused_adam(ctx: &Ctx) -> Adam {
        Adam {
            lr: ctx.cfg.critic_lr as f32,
            beta1: 0.9,
            beta2: 0.999,
            eps: ctx.cfg.adam_eps as f32,
        }
    }

    /// After the backward pass: burn's critics take their Adam step; then both engines' target
    /// critics take their Polyak step.
    pub fn step(&mut self, grads: &mut burn::tensor::Gradients, polyak: f64) {
        match self {
            Critics::Burn(c) => c.step(grads, polyak),
            Critics::Fused(f) => f.polyak(polyak as f32),
        }
    }

    /// The critics as burn modules: (online on the autodiff device, target).
    pub fn modules(&self, ctx: &Ctx) -> (CriticEnsemble, CriticEnsemble) {
        match self {
            Critics::Burn(c) => (c.q().clone(), c.target.clone()),
            Critics::Fused(f) => {
                let (online, target) = f.to_modules(&ctx.device);
                (online, target.valid())
            }
        }
    }

    /// `critic.bpk`, `target.bpk` and the optimiser state: burn's `critic-opt.bpk`, or the
    /// fused engine's Adam state (`critic-fused.bin`).
    pub fn save(&self, ctx: &Ctx, dir: &Path) -> Result<(), LearnerError> {
        match self {
            Critics::Burn(c) => c.save(dir),
            Critics::Fused(f) => {
                let p = dir.join(FUSED_STATE);
                std::fs::write(&p, f.save_state()).map_err(|e| LearnerError::io(&p, e))?;
                let (online, target) = f.to_modules(&ctx.device);
                save_module(&online, dir, "critic")?;
                save_module(&target, dir, "target")
            }
        }
    }

    pub fn load(&mut self, ctx: &Ctx, dir: &Path) -> Result<(), LearnerError> {
        match self {
            Critics::Burn(c) => c.load(dir),
            Critics::Fused(f) => {
                let bytes = std::fs::read(need(dir, FUSED_STATE).map_err(|_| {
                    LearnerError::ckpt(
                        dir,
                        format!(
                            "{FUSED_STATE} is missing (was the run trained with another \
                             --backend? A CQL, CRR, ABM, BRAC, BCQ or BEAR run from before its \
                             critics ran on the fused engine resumes with --backend flex)"
                        ),
                    )
                })?)
                .map_err(|e| LearnerError::io(&dir.join(FUSED_STATE), e))?;
                let (online, target) = f.to_modules(&ctx.device);
                let online = crate::parts::load_module(online, dir, "critic")?;
                let target = crate::parts::load_module(target, dir, "target")?;
                let mut g = FusedCritics::from_modules(&online, &target, ctx.cfg.batch_size)
                    .with_kernels(f.kernels());
                g.load_state(&bytes)
                    .map_err(|e| LearnerError::ckpt(&dir.join(FUSED_STATE), e))?;
                *f = g;
                Ok(())
            }
        }
    }
}

/// The fused engine's TD step: one Adam step of the online critics on
/// `Σ_k mean_b (Q_k(s_b, a_b) − y_b)²` at the batch's (s, a); the loss before the step.
pub fn fused_td_step(f: &mut FusedCritics, ctx: &Ctx, batch: &Batch, y: &[f32]) -> f64 {
    let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
    let x = concat_rows(&batch.obs, od, &batch.actions, ad, b);
    f.train_step_with(&x, b, &Critics::fused_adam(ctx), |_, q, dq| {
        crate::fused::td_loss_grad(q, y, dq)
    })
    .iter()
    .sum()
}

/// The fused engine's view of the critics at π's sample ã, before their step, for an actor
/// that maximises `min_k Q_k(s, ã)` (CQL, BRAC): every critic's value, k-major `[K × B]`, and
/// the surrogate `ã · ∂ min_k Q_k / ∂a` per row `[B]` (autodiff), whose gradient by θ is that
/// of `min_k Q_k(s, ã)` (zeros, and no backward pass, without `with_grad`).
pub fn fused_min_view(
    f: &mut FusedCritics,
    ctx: &Ctx,
    batch: &Batch,
    a_pi: &Tensor<2>,
    with_grad: bool,
) -> (Vec<f32>, Tensor<1>) {
    let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
    let k = f.num_critics();
    let x_pi = concat_rows(&batch.obs, od, &to_vec(a_pi.clone().inner()), ad, b);
    let q_pi = f.forward_all(&x_pi, b, false);
    let actor_q = if with_grad {
        let mut w = vec![0.0f32; k * b];
        for r in 0..b {
            let best = (0..k)
                .min_by(|&c, &d| q_pi[c * b + r].total_cmp(&q_pi[d * b + r]))
                .expect("K ≥ 1");
            w[best * b + r] = 1.0;
        }
        ctx.actor_surrogate(a_pi, &f.input_grad(&x_pi, b, od, &w))
    } else {
        Tensor::zeros([b], &ctx.device)
    };
    (q_pi, actor_q)
}

/// `min_k q_{k, r}` of a k-major `[K × B]` for each row r.
pub fn min_over_critics(q: &[f32], k: usize) -> Vec<f32> {
    let b = q.len() / k;
    (0..b)
        .map(|r| (0..k).map(|c| q[c * b + r]).fold(f32::INFINITY, f32::min))
        .collect()
}

/// `Q_k(s, ã)`, `[K, B]`.
// Values of one update, moved once: boxing the tensor would only add an allocation.
#[allow(clippy::large_enum_variant)]
pub enum QAtPi {
    Tensor(Tensor<2>),
    /// k-major `[K × B]`.
    Numbers(Vec<f32>, usize),
}

/// The critics' loss: in the update's backward pass (burn), or already stepped (fused).
// Values of one update, moved once: boxing the tensor would only add an allocation.
#[allow(clippy::large_enum_variant)]
pub enum CriticLoss {
    InGraph(Tensor<1>),
    Stepped(f64),
}

impl CriticLoss {
    /// The loss as a one-element tensor for the update's figures (the fused engine's number
    /// on `device`, outside any graph).
    pub fn figure(&self, device: &Device) -> Tensor<1> {
        match self {
            CriticLoss::InGraph(t) => t.clone(),
            CriticLoss::Stepped(x) => Tensor::from_floats([*x as f32], device),
        }
    }

    /// `total` plus the loss when it is in the graph (burn's critics step on the backward
    /// pass of the sum; the fused engine's have stepped already).
    pub fn add_to(self, total: Tensor<1>) -> Tensor<1> {
        match self {
            CriticLoss::InGraph(t) => total + t,
            CriticLoss::Stepped(_) => total,
        }
    }
}

/// The critics' figures from their values at π's sample, k-major `[K × B]`: the mean over
/// critics and rows, and the ensemble's variance (population, over K) averaged over rows.
pub fn ensemble_figures(q_pi: &[f32], k: usize) -> (f64, f64) {
    let b = q_pi.len() / k;
    let (mut q_sum, mut var_sum) = (0.0f64, 0.0f64);
    for r in 0..b {
        let m = (0..k).map(|c| q_pi[c * b + r] as f64).sum::<f64>() / k as f64;
        q_sum += m;
        var_sum += (0..k)
            .map(|c| (q_pi[c * b + r] as f64 - m).powi(2))
            .sum::<f64>()
            / k as f64;
    }
    (q_sum / b as f64, var_sum / b as f64)
}

/// The policy side of an update (autodiff tensors): line 6's behavior loss
/// `−(1/B) Σ log β_ψ(a_i | s_i)`, π_θ(·|s) with its reparameterised sample `a = μ + σ ε`, and
/// `KL(π(·|s) ‖ β(·|s))` in closed form with β detached (a fixed reference for the actor).
/// With `fit_beta = false` β is a constant (its loss is then a figure only, with no graph): an
/// update that leaves β alone must not build autodiff nodes on its parameters (see
/// [`behavior_loss`]).
pub fn policy_terms(
    ctx: &Ctx,
    actor: &GaussianPolicy,
    behavior: &GaussianPolicy,
    batch: &Batch,
    noise: &Noise,
    fit_beta: bool,
) -> PolicyTerms {
    let (b, ad) = (batch.size, ctx.act_dim);
    let (s, a) = ctx.states_actions(batch);
    let (beta_mean, beta_log_std) = if fit_beta {
        (behavior.mean(s.clone()), behavior.log_std())
    } else {
        let beta = behavior.valid();
        (
            Tensor::from_inner(beta.mean(s.clone().inner())),
            Tensor::from_inner(beta.log_std()),
        )
    };
    // `behavior_loss` per row, so that the figure can be averaged in a fixed order.
    let bc_rows = gaussian::log_prob(beta_mean.clone(), beta_log_std.clone(), a.clone()).neg();
    let bc_loss = bc_rows.clone().mean();
    let mu = actor.mean(s.clone());
    let log_std = actor.log_std();
    let eps = ctx.tensor2(&noise.eps, b, ad, &ctx.device);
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
        bc_rows,
        bc_loss,
        mu,
        log_std,
        a_pi,
        kl,
    }
}

/// What [`policy_terms`] computes: the batch's s and a, β's loss, π's mean, log-std and
/// sample, and KL(π ‖ β) per row.
pub struct PolicyTerms {
    pub s: Tensor<2>,
    pub a: Tensor<2>,
    /// β's loss per row `[B]`, and its mean.
    pub bc_rows: Tensor<1>,
    pub bc_loss: Tensor<1>,
    pub mu: Tensor<2>,
    pub log_std: Tensor<1>,
    pub a_pi: Tensor<2>,
    pub kl: Tensor<1>,
}

/// Line 6's behavior loss `−(1/B) Σ log β_ψ(a_i | s_i)` from β's mean and log-std at the
/// batch's states. An update in which π takes no gradient computes this alone, not
/// [`policy_terms`]: autodiff nodes built on parameters that no backward pass reaches pile up
/// in burn's graph (BCQ's backward grew from 4 ms to ~100 ms in 1500 updates).
pub fn behavior_loss(mean: Tensor<2>, log_std: Tensor<1>, a: Tensor<2>) -> Tensor<1> {
    gaussian::log_prob(mean, log_std, a).mean().neg()
}

/// The s' side of a TD target, on plain tensors: `s'`, `a' = μ(s') + σ ε'` and, when
/// `kl_weight` is finite and positive and `target_kl` is on, τ with
/// `KL(π(·|s') ‖ β(·|s'))`.
pub fn next_side(
    ctx: &Ctx,
    actor: &GaussianPolicy,
    behavior: &GaussianPolicy,
    batch: &Batch,
    noise: &Noise,
    phase: Phase,
) -> NextSide {
    let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
    let p = ctx.plain.clone();
    let (actor, behavior) = (actor.valid(), behavior.valid());
    let s2 = ctx.tensor2(&batch.next_obs, b, od, &p);
    let mu2 = actor.mean(s2.clone());
    let ls2 = actor.log_std();
    let eps2 = ctx.tensor2(&noise.eps_next, b, ad, &p);
    let a2 = mu2.clone() + ls2.clone().exp().unsqueeze::<2>() * eps2;
    let kl = match phase {
        Phase::Regularised { tau, .. } if tau > 0.0 && ctx.cfg.target_kl => Some((
            tau,
            gaussian::kl(mu2, ls2, behavior.mean(s2.clone()), behavior.log_std()),
        )),
        _ => None,
    };
    NextSide { s2, a2, kl }
}

/// What [`next_side`] computes.
pub struct NextSide {
    pub s2: Tensor<2>,
    pub a2: Tensor<2>,
    /// τ and `KL(π(·|s') ‖ β(·|s'))` `[B]`, when the soft value has the KL term.
    pub kl: Option<(f64, Tensor<1>)>,
}

/// The mean of `rows` in f64, summed in order: a figure whose bits do not follow the CPU's
/// vector width, as burn-flex's reductions do (docs/results/reproducibility).
pub fn host_mean(rows: &[f32]) -> f64 {
    rows.iter().map(|&x| x as f64).sum::<f64>() / rows.len().max(1) as f64
}

/// A baseline's figures of one update as one tensor, read back in one transfer by
/// [`read_figures`] after the optimiser step: β's loss, the critics' loss, the actor's loss,
/// mean and ensemble variance (population, over K, batch mean) of the critics `q [K, B]` at
/// the policy's action, mean KL(π ‖ β) of `kl [B]`, then the algorithm's own `extra` scalars.
pub fn update_figures(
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

/// [`update_figures`] read back: the update's stats and the `N` extra figures the algorithm
/// appended, in its order (name them where they are bound).
pub fn read_figures<const N: usize>(figures: Tensor<1>) -> (UpdateStats, [f64; N]) {
    let f: Vec<f32> = figures
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32 figures");
    assert_eq!(f.len(), 6 + N, "the update's figures are 6 + {N}");
    let stats = UpdateStats {
        bc_loss: f[0] as f64,
        critic_loss: f[1] as f64,
        actor_loss: f[2] as f64,
        q_mean: f[3] as f64,
        kl: f[4] as f64,
        var_q: f[5] as f64,
    };
    (stats, std::array::from_fn(|i| f[6 + i] as f64))
}

/// Adam on one scalar (PyTorch's defaults β = (0.9, 0.999)): the entropy weights and Lagrange
/// multipliers of the baselines.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScalarAdam {
    pub value: f64,
    m: f64,
    v: f64,
    t: u64,
}

impl ScalarAdam {
    pub fn new(value: f64) -> Self {
        ScalarAdam {
            value,
            m: 0.0,
            v: 0.0,
            t: 0,
        }
    }
    /// One descent step on `grad` (the derivative of the loss by the value).
    pub fn step(&mut self, grad: f64, lr: f64, eps: f64) {
        self.t += 1;
        self.m = 0.9 * self.m + 0.1 * grad;
        self.v = 0.999 * self.v + 0.001 * grad * grad;
        let mh = self.m / (1.0 - 0.9f64.powi(self.t as i32));
        let vh = self.v / (1.0 - 0.999f64.powi(self.t as i32));
        self.value -= lr * mh / (vh.sqrt() + eps);
    }
    /// [`ScalarAdam::step`], then the value kept in `[lo, hi]` (the Lagrange multipliers'
    /// log ranges of BEAR, ABM and BRAC).
    pub fn step_within(&mut self, grad: f64, lr: f64, eps: f64, lo: f64, hi: f64) {
        self.step(grad, lr, eps);
        self.value = self.value.clamp(lo, hi);
    }
}

/// One learned scalar of a baseline in `scalars.json` (a map from its name to its Adam, the
/// file's layout since the first baselines): written always, read when present (a
/// checkpoint written before the scalar's first step has none; it then starts from `init`).
pub struct NamedScalar {
    pub name: &'static str,
    pub adam: ScalarAdam,
}

/// The file of [`NamedScalar`]s.
pub const SCALARS_FILE: &str = "scalars.json";

impl NamedScalar {
    pub fn new(name: &'static str, init: f64) -> Self {
        NamedScalar {
            name,
            adam: ScalarAdam::new(init),
        }
    }
    pub fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        let map: std::collections::BTreeMap<&str, &ScalarAdam> =
            [(self.name, &self.adam)].into_iter().collect();
        write_json(&dir.join(SCALARS_FILE), &map)
    }
    pub fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        if !dir.join(SCALARS_FILE).exists() {
            return Ok(());
        }
        let mut map: std::collections::BTreeMap<String, ScalarAdam> = read_json(dir, SCALARS_FILE)?;
        if let Some(s) = map.remove(self.name) {
            self.adam = s;
        }
        Ok(())
    }
}

/// Hands out consecutive slices of an update's extra random numbers (`Noise::extra`), in the
/// order an algorithm's noise length counted them.
pub struct Draws<'a> {
    rest: &'a [f32],
}

impl<'a> Draws<'a> {
    pub fn new(extra: &'a [f32]) -> Self {
        Draws { rest: extra }
    }
    pub fn take(&mut self, n: usize) -> &'a [f32] {
        assert!(
            self.rest.len() >= n,
            "this update needs more extra random numbers than the algorithm's noise() drew"
        );
        let (a, b) = self.rest.split_at(n);
        self.rest = b;
        a
    }
}

/// Each row of `x [B, d]` `n` times: `[B·n, d]`, row `i·n + j` = row `i`.
pub fn repeat_rows(x: Tensor<2>, n: usize) -> Tensor<2> {
    let [b, d] = x.dims();
    x.unsqueeze_dim::<3>(1).repeat_dim(1, n).reshape([b * n, d])
}

/// `[B·n] → [B, n]` means over each row's n entries: `[B]`.
pub fn mean_groups(x: Tensor<1>, n: usize) -> Tensor<1> {
    let b = x.dims()[0] / n;
    x.reshape([b, n]).mean_dim(1).squeeze_dim::<1>(1)
}

/// The value of each state from the critics at N sampled actions (BCQ's and BEAR's target):
/// `max_j [λ min_k q_{k,(i,j)} + (1 − λ) max_k q_{k,(i,j)}]` for `q [K, B·N]` whose column
/// `i·N + j` is sample j of state i (the layout of [`repeat_rows`]); `[B]`.
pub fn soft_clipped_max(q: Tensor<2>, lambda: f64, n: usize) -> Tensor<1> {
    let [_, bn] = q.dims();
    assert!(n > 0 && bn % n == 0, "{bn} columns are not B groups of {n}");
    let mixed = q.clone().min_dim(0).mul_scalar(lambda) + q.max_dim(0).mul_scalar(1.0 - lambda);
    mixed.reshape([bn / n, n]).max_dim(1).squeeze_dim::<1>(1)
}

/// [`soft_clipped_max`] on the fused engine's numbers: `q` k-major `[K × B·N]`; `[B]`.
pub fn soft_clipped_max_numbers(q: &[f32], k: usize, lambda: f64, n: usize) -> Vec<f32> {
    let bn = q.len() / k;
    assert!(
        n > 0 && bn.is_multiple_of(n),
        "{bn} columns are not B groups of {n}"
    );
    let (l, r) = (lambda as f32, (1.0 - lambda) as f32);
    let mixed: Vec<f32> = (0..bn)
        .map(|c| {
            let col = (0..k).map(|i| q[i * bn + c]);
            let lo = col.clone().fold(f32::INFINITY, f32::min);
            let hi = col.fold(f32::NEG_INFINITY, f32::max);
            lo * l + hi * r
        })
        .collect();
    mixed
        .chunks_exact(n)
        .map(|g| g.iter().copied().fold(f32::NEG_INFINITY, f32::max))
        .collect()
}

/// Visits every float of a module in its order (the same-numbers hashes of the tests).
pub fn floats_of<M: Module>(m: &M, out: &mut Vec<f32>) {
    struct Floats<'a>(&'a mut Vec<f32>);
    impl burn::module::ModuleVisitor for Floats<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let v: Vec<f32> = param.val().inner().into_data().try_into_vec().expect("f32");
            self.0.extend(v);
        }
    }
    m.visit(&mut Floats(out));
}

/// Writes an optimiser's state to `path` with its tensors in name order: burn keeps the
/// states in a hash map whose order changes from process to process, which would make the
/// same state a different file each time.
pub fn save_optimizer(opt: &ModuleOptimizer, path: &Path) -> Result<(), burn::store::RecordError> {
    let reader = burn_pack::Reader::from_bytes(opt.into_bytes()?)?;
    let (metadata, scalars) = (reader.metadata().clone(), reader.scalars().clone());
    let mut w = burn_pack::Writer::new(reader.into_tensors()?);
    for (k, v) in &metadata {
        w = w.with_metadata(k, v);
    }
    for (k, v) in &scalars {
        w = w.with_scalar(k, *v);
    }
    w.write_to_file(path)?;
    Ok(())
}
