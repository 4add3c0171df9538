//! What the baselines of Table 1 share beyond the continuation learner's networks: an MLP, the
//! VAE of the data's actions (BCQ, BEAR), the modules and scalars an algorithm adds
//! ([`Extra`]: BCQ's perturbation model and its target, ABM's prior, the Lagrange multipliers),
//! their checkpoint files, and a cursor over an update's extra random numbers.
//!
//! Every baseline keeps the learner's π (linear Gaussian), β_ψ (fitted by maximum likelihood:
//! it feeds the KL figure of `metrics.csv`, and BRAC's penalty), the critic ensemble and its
//! target, so runs of all algorithms share the data path, metrics, checkpoints, resume and
//! evaluation.

use crate::config::{Algo, TrainConfig};
use crate::cql::ScalarAdam;
use crate::models::{Dense, GaussianPolicy};
use crate::LearnerError;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::SeedableRng;
use std::collections::BTreeMap;
use std::path::Path;

/// A ReLU MLP `in → hidden… → out` (no activation on the output), PyTorch's default init.
#[derive(Module, Debug)]
pub struct Mlp {
    pub layers: Vec<Dense>,
}

impl Mlp {
    pub fn init(sizes: &[usize], seed: u64, device: &Device) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let m = Mlp {
            layers: sizes
                .windows(2)
                .map(|w| Dense::init(&mut rng, w[0], w[1], device))
                .collect(),
        };
        crate::models::stable_ids(m, seed)
    }
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let n = self.layers.len();
        let mut h = x;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(h);
            if i + 1 < n {
                h = burn::tensor::activation::relu(h);
            }
        }
        h
    }
}

/// The conditional VAE of the data's actions of BCQ and BEAR (both official codes): encoder
/// `(s, a) → (μ_z, log σ_z)`, decoder `(s, z) → b · tanh(·)`, latent size 2·dim(A); trained on
/// `‖D(s, z) − a‖² + ½ KL(N(μ_z, σ_z²) ‖ N(0, I))`, `z = μ_z + σ_z ε`. Sampling draws
/// `z ~ N(0, I)` clipped to `[−0.5, 0.5]`.
#[derive(Module, Debug)]
pub struct Vae {
    pub encoder: Mlp,
    pub decoder: Mlp,
    #[module(skip)]
    pub latent: usize,
    #[module(skip)]
    pub bound: f64,
}

impl Vae {
    pub fn init(
        cfg: &TrainConfig,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        let latent = 2 * act_dim;
        let sizes = |i: usize, o: usize| {
            let mut v = vec![i];
            v.extend(&cfg.vae_hidden);
            v.push(o);
            v
        };
        Vae {
            encoder: Mlp::init(&sizes(obs_dim + act_dim, 2 * latent), seed, device),
            decoder: Mlp::init(
                &sizes(obs_dim + latent, act_dim),
                seed.wrapping_add(1),
                device,
            ),
            latent,
            bound: cfg.action_bound,
        }
    }

    /// `(μ_z, log σ_z)`, log σ_z clamped to `[−4, 15]` as in both official codes.
    pub fn encode(&self, s: Tensor<2>, a: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let h = self.encoder.forward(Tensor::cat(vec![s, a], 1));
        let l = self.latent;
        let [b, _] = h.dims();
        let mu = h.clone().slice([0..b, 0..l]);
        let ls = h.slice([0..b, l..2 * l]).clamp(-4.0, 15.0);
        (mu, ls)
    }

    pub fn decode(&self, s: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        self.decoder
            .forward(Tensor::cat(vec![s, z], 1))
            .tanh()
            .mul_scalar(self.bound)
    }

    /// The training loss (mean over the batch) for standard normals `eps [B, latent]`.
    pub fn loss(&self, s: Tensor<2>, a: Tensor<2>, eps: Tensor<2>) -> Tensor<1> {
        let (mu, ls) = self.encode(s.clone(), a.clone());
        let z = mu.clone() + ls.clone().exp() * eps;
        let recon = (self.decode(s, z) - a).square().mean();
        let kl = vae_kl(mu, ls);
        recon + kl.mul_scalar(0.5)
    }
}

/// `−½ mean(1 + log σ² − μ² − σ²)` over all entries (the official codes' `KL_loss`).
pub fn vae_kl(mu: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    let var = log_std.clone().mul_scalar(2.0).exp();
    (log_std.mul_scalar(2.0).add_scalar(1.0) - mu.square() - var)
        .mean()
        .mul_scalar(-0.5)
}

/// The latent of a sample: `clamp(ε, −0.5, 0.5)` for standard normals ε (both official codes).
pub fn clipped_latent(eps: &[f32]) -> Vec<f32> {
    eps.iter().map(|e| e.clamp(-0.5, 0.5)).collect()
}

/// The modules, optimisers and scalars a baseline adds to the learner; all `None` / empty
/// for the continuation method, Constant, BC and CQL (CQL's scalars are `Learner::cql`).
pub struct Extra {
    /// BCQ, BEAR.
    pub vae: Option<Vae>,
    pub vae_opt: Option<ModuleOptimizer>,
    /// BCQ's perturbation model ξ_φ and its Polyak target.
    pub perturb: Option<Mlp>,
    pub perturb_target: Option<Mlp>,
    pub perturb_opt: Option<ModuleOptimizer>,
    /// ABM's prior (a Gaussian policy of π's family).
    pub prior: Option<GaussianPolicy>,
    pub prior_opt: Option<ModuleOptimizer>,
    /// Lagrange multipliers and other learned scalars, by name (`scalars.json`).
    pub scalars: BTreeMap<String, ScalarAdam>,
}

/// The files of [`Extra`] in a checkpoint. Those every checkpoint keeps (what evaluation
/// needs: BCQ acts through its VAE, its perturbation model and its first critic):
pub const EXTRA_POLICY_FILES: [&str; 2] = ["vae.bpk", "perturb.bpk"];
/// Those only the newest resumable checkpoint keeps.
pub const EXTRA_STATE_FILES: [&str; 6] = [
    "vae-opt.bpk",
    "perturb-target.bpk",
    "perturb-opt.bpk",
    "prior.bpk",
    "prior-opt.bpk",
    "scalars.json",
];

impl Extra {
    pub fn new(
        cfg: &TrainConfig,
        algo: Algo,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        let adam = || Some(AdamConfig::new().with_epsilon(cfg.adam_eps as f32).init());
        let mut e = Extra {
            vae: None,
            vae_opt: None,
            perturb: None,
            perturb_target: None,
            perturb_opt: None,
            prior: None,
            prior_opt: None,
            scalars: BTreeMap::new(),
        };
        if matches!(algo, Algo::Bcq | Algo::Bear) {
            e.vae = Some(Vae::init(
                cfg,
                obs_dim,
                act_dim,
                seed.wrapping_add(11),
                device,
            ));
            e.vae_opt = adam();
        }
        if algo == Algo::Bcq {
            let mut sizes = vec![obs_dim + act_dim];
            sizes.extend(&cfg.bcq_perturb_hidden);
            sizes.push(act_dim);
            let p = Mlp::init(&sizes, seed.wrapping_add(13), device);
            e.perturb_target = Some(p.valid());
            e.perturb = Some(p);
            e.perturb_opt = adam();
        }
        if algo == Algo::Abm {
            e.prior = Some(GaussianPolicy::init(
                cfg,
                obs_dim,
                act_dim,
                seed.wrapping_add(17),
                device,
            ));
            e.prior_opt = adam();
        }
        e
    }

    /// A learned scalar by name (created at `init` on first use).
    pub fn scalar(&mut self, name: &str, init: f64) -> &mut ScalarAdam {
        self.scalars
            .entry(name.to_string())
            .or_insert_with(|| ScalarAdam::new(init))
    }

    /// The value of a learned scalar, or `init` if it has not been stepped yet.
    pub fn scalar_value(&self, name: &str, init: f64) -> f64 {
        self.scalars.get(name).map_or(init, |s| s.value)
    }

    /// Steps the extra modules that take gradients from this update's backward pass (the
    /// VAE at `vae_lr`, the perturbation model at the actor's rate, the prior at
    /// `abm_prior_lr`), then the perturbation target's Polyak step.
    pub fn step(&mut self, cfg: &TrainConfig, grads: &mut burn::tensor::Gradients) {
        if let (Some(m), Some(o)) = (self.vae.take(), self.vae_opt.as_mut()) {
            let g = GradientsParams::from_module(grads, &m);
            self.vae = Some(o.step(cfg.vae_lr, m, g));
        }
        if let (Some(m), Some(o)) = (self.perturb.take(), self.perturb_opt.as_mut()) {
            let g = GradientsParams::from_module(grads, &m);
            let m = o.step(cfg.actor_lr, m, g);
            if let Some(t) = self.perturb_target.take() {
                self.perturb_target = Some(polyak(t, &m, cfg.polyak));
            }
            self.perturb = Some(m);
        }
        if let (Some(m), Some(o)) = (self.prior.take(), self.prior_opt.as_mut()) {
            let g = GradientsParams::from_module(grads, &m);
            self.prior = Some(o.step(cfg.abm_prior_lr, m, g));
        }
    }

    /// Writes the extra modules, optimisers and scalars into a checkpoint directory.
    pub fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        let opt = |o: &Option<ModuleOptimizer>, name: &str| -> Result<(), LearnerError> {
            match o {
                Some(o) => crate::checkpoint::save_optimizer(o, &dir.join(name)).map_err(err),
                None => Ok(()),
            }
        };
        if let Some(m) = &self.vae {
            m.clone().save_file(dir.join("vae.bpk")).map_err(err)?;
        }
        opt(&self.vae_opt, "vae-opt.bpk")?;
        if let Some(m) = &self.perturb {
            m.clone().save_file(dir.join("perturb.bpk")).map_err(err)?;
        }
        if let Some(m) = &self.perturb_target {
            m.clone()
                .save_file(dir.join("perturb-target.bpk"))
                .map_err(err)?;
        }
        opt(&self.perturb_opt, "perturb-opt.bpk")?;
        if let Some(m) = &self.prior {
            m.clone().save_file(dir.join("prior.bpk")).map_err(err)?;
        }
        opt(&self.prior_opt, "prior-opt.bpk")?;
        if !self.scalars.is_empty() {
            let p = dir.join("scalars.json");
            let text = serde_json::to_string_pretty(&self.scalars).expect("serialises");
            std::fs::write(&p, text).map_err(|e| LearnerError::io(&p, e))?;
        }
        Ok(())
    }

    /// Loads what [`Extra::save`] wrote (a missing file of a module this run has is an error).
    pub fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        let need = |name: &str| -> Result<std::path::PathBuf, LearnerError> {
            let p = dir.join(name);
            if p.exists() {
                Ok(p)
            } else {
                Err(LearnerError::ckpt(
                    dir,
                    format!("{name} is missing: not a resumable checkpoint of this algorithm"),
                ))
            }
        };
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        fn load_opt(
            o: &mut Option<ModuleOptimizer>,
            p: std::path::PathBuf,
            dir: &Path,
        ) -> Result<(), LearnerError> {
            if let Some(old) = o.take() {
                *o = Some(old.load(p).map_err(|e| LearnerError::ckpt(dir, e))?);
            }
            Ok(())
        }
        if let Some(m) = self.vae.take() {
            self.vae = Some(m.try_load_file(need("vae.bpk")?).map_err(err)?);
            load_opt(&mut self.vae_opt, need("vae-opt.bpk")?, dir)?;
        }
        if let Some(m) = self.perturb.take() {
            self.perturb = Some(m.try_load_file(need("perturb.bpk")?).map_err(err)?);
            let t = self
                .perturb_target
                .take()
                .expect("BCQ has a perturbation target");
            self.perturb_target = Some(t.try_load_file(need("perturb-target.bpk")?).map_err(err)?);
            load_opt(&mut self.perturb_opt, need("perturb-opt.bpk")?, dir)?;
        }
        if let Some(m) = self.prior.take() {
            self.prior = Some(m.try_load_file(need("prior.bpk")?).map_err(err)?);
            load_opt(&mut self.prior_opt, need("prior-opt.bpk")?, dir)?;
        }
        let p = dir.join("scalars.json");
        if p.exists() {
            let text = std::fs::read_to_string(&p).map_err(|e| LearnerError::io(&p, e))?;
            self.scalars = serde_json::from_str(&text).map_err(|e| LearnerError::ckpt(&p, e))?;
        }
        Ok(())
    }
}

/// `target ← (1 − ρ) target + ρ online` for an [`Mlp`], on plain tensors.
pub fn polyak(target: Mlp, online: &Mlp, rho: f64) -> Mlp {
    let online = online.valid();
    let layers = target
        .layers
        .into_iter()
        .zip(online.layers)
        .map(|(t, o)| Dense {
            w: t.w
                .map(|x| x.mul_scalar(1.0 - rho) + o.w.val().mul_scalar(rho)),
            b: t.b
                .map(|x| x.mul_scalar(1.0 - rho) + o.b.val().mul_scalar(rho)),
        })
        .collect();
    Mlp { layers }
}

/// Hands out consecutive slices of an update's extra random numbers (`Noise::extra`), in the
/// order an algorithm's `noise_len` counted them.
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
            "this update needs more extra random numbers than Learner::noise() drew"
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
