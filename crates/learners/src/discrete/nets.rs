//! What the discrete learners are built from: the networks (`QEnsemble`, `BcqNet`; the
//! Nature CNN is `super::cnn`), an online network with its target and Adam ([`WithTarget`]),
//! what every algorithm knows ([`Shared`]), the [`DiscreteAlgorithm`] trait each algorithm's
//! struct implements (`super::policy`, `super::bcq`, `super::rem`, `super::cql`), what one
//! update measured ([`DiscreteStats`]), and the batch's tensors.

use super::cnn::{NatureCnn, Torso, CONV_OUT};
use super::config::DiscreteConfig;
use crate::models::Dense;
use crate::monitor::Phase;
use crate::LearnerError;
use anneal_datasets::frames::FrameBatch;
use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::prelude::*;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What every discrete algorithm knows: its config, the number of actions, the run's seed
/// and the devices.
pub struct Shared {
    pub cfg: DiscreteConfig,
    pub n_actions: usize,
    pub seed: u64,
    /// The autodiff device the trained parameters live on.
    pub device: Device,
    /// The same device without autodiff (targets, acting).
    pub plain: Device,
}

impl Shared {
    /// A fresh Adam with the config's ε.
    pub fn adam(&self) -> ModuleOptimizer {
        AdamConfig::new()
            .with_epsilon(self.cfg.adam_eps as f32)
            .init()
    }

    /// The batch's rewards as the targets use them: clipped to [−1, 1] when
    /// `clip_rewards` (the default).
    pub fn rewards(&self, batch: &FrameBatch) -> Tensor<1> {
        let r = vec1(&batch.rewards, &self.plain);
        if self.cfg.clip_rewards {
            r.clamp(-1.0, 1.0)
        } else {
            r
        }
    }

    /// `1 − d`'s d: the batch's termination flags, plain.
    pub fn terminal(&self, batch: &FrameBatch) -> Tensor<1> {
        vec1(&batch.terminal, &self.plain)
    }
}

/// One discrete algorithm: its networks, one update, acting, its files.
pub trait DiscreteAlgorithm {
    /// One update `j` in `phase` of the run's schedule.
    fn update(&mut self, sh: &Shared, j: u64, phase: Phase, batch: &FrameBatch) -> DiscreteStats;
    /// Hard copy of every online network into its target.
    fn copy_targets(&mut self);
    /// The numbers greedy acting takes the argmax of, `[n, A]`, for stacked frames `x`.
    fn scores(&self, sh: &Shared, x: Tensor<2>) -> Tensor<2>;
    /// Its records (modules and Adam states) into `dir`.
    fn write_files(&self, dir: &Path) -> Result<(), LearnerError>;
    /// What [`DiscreteAlgorithm::write_files`] wrote (targets and Adam states optional).
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError>;
}

pub fn vec1(v: &[f32], device: &Device) -> Tensor<1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), device)
}

pub fn actions(v: &[u32], device: &Device) -> Tensor<1, Int> {
    let a: Vec<i64> = v.iter().map(|&x| x as i64).collect();
    Tensor::from_data(TensorData::new(a, [v.len()]), device)
}

/// A target computed on the plain device, as a constant of the autodiff graph.
pub fn constant(y: Tensor<1>) -> Tensor<1> {
    Tensor::from_inner(y).detach()
}

/// A figures tensor read back in one transfer.
pub fn read(figures: Tensor<1>) -> Vec<f64> {
    figures
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32 figures")
        .into_iter()
        .map(|x| x as f64)
        .collect()
}

/// K separate Q-networks (C.3.4: "the same architecture ... as discrete BCQ").
#[derive(Module, Debug)]
pub struct QEnsemble {
    pub nets: Vec<NatureCnn>,
}

impl QEnsemble {
    pub fn init(k: usize, n_actions: usize, seed: u64, device: &Device) -> Self {
        QEnsemble {
            nets: (0..k)
                .map(|i| NatureCnn::init(n_actions, seed.wrapping_add(i as u64), device))
                .collect(),
        }
    }
    /// `[K, B, A]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<3> {
        let outs: Vec<Tensor<2>> = self.nets.iter().map(|n| n.forward(x.clone())).collect();
        Tensor::stack(outs, 0)
    }
}

/// Discrete BCQ's network (C.3.1): the shared convolutional torso, then a Q head and an
/// imitation (generative) head, each dense 3136 → 512 (ReLU) → A.
#[derive(Module, Debug)]
pub struct BcqNet {
    pub torso: Torso,
    pub q_fc: Dense,
    pub q_out: Dense,
    pub i_fc: Dense,
    pub i_out: Dense,
}

impl BcqNet {
    pub fn init(n_actions: usize, seed: u64, device: &Device) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let net = BcqNet {
            torso: Torso::init(&mut rng, device),
            q_fc: Dense::init(&mut rng, CONV_OUT, 512, device),
            q_out: Dense::init(&mut rng, 512, n_actions, device),
            i_fc: Dense::init(&mut rng, CONV_OUT, 512, device),
            i_out: Dense::init(&mut rng, 512, n_actions, device),
        };
        crate::models::stable_ids(net, seed)
    }
    /// `(Q [B, A], imitation logits [B, A])`.
    pub fn forward(&self, x: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        use burn::tensor::activation::relu;
        let h = self.torso.forward(x);
        let q = self.q_out.forward(relu(self.q_fc.forward(h.clone())));
        let i = self.i_out.forward(relu(self.i_fc.forward(h)));
        (q, i)
    }
    /// Q alone (the target network's use: its imitation head is never read).
    pub fn forward_q(&self, x: Tensor<2>) -> Tensor<2> {
        let h = self.torso.forward(x);
        self.q_out
            .forward(burn::tensor::activation::relu(self.q_fc.forward(h)))
    }
}

/// An online network, its hard-copied target (plain device) and its Adam.
pub struct WithTarget<M> {
    pub online: M,
    pub target: M,
    pub opt: ModuleOptimizer,
}

/// Loads an Adam state where the file exists (else the optimiser keeps its fresh state).
pub fn load_opt(opt: &mut ModuleOptimizer, path: PathBuf, dir: &Path) -> Result<(), LearnerError> {
    if path.exists() {
        let fresh = std::mem::replace(opt, AdamConfig::new().init());
        *opt = fresh.load(&path).map_err(|e| LearnerError::ckpt(dir, e))?;
    }
    Ok(())
}

impl<M: Module> WithTarget<M> {
    /// `STEM.bpk`, `STEM-target.bpk` and `STEM-opt.bpk` in `dir`.
    pub fn save_files(&self, dir: &Path, stem: &str) -> Result<(), LearnerError> {
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        self.online
            .clone()
            .save_file(dir.join(format!("{stem}.bpk")))
            .map_err(err)?;
        self.target
            .clone()
            .save_file(dir.join(format!("{stem}-target.bpk")))
            .map_err(err)?;
        crate::checkpoint::save_optimizer(&self.opt, &dir.join(format!("{stem}-opt.bpk")))
            .map_err(err)
    }

    /// What [`WithTarget::save_files`] wrote; the target and the Adam state are optional (an
    /// older, pruned checkpoint is for evaluation only: its target becomes the online network).
    pub fn load_files(&mut self, dir: &Path, stem: &str) -> Result<(), LearnerError> {
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        self.online = self
            .online
            .clone()
            .try_load_file(dir.join(format!("{stem}.bpk")))
            .map_err(err)?;
        let tp = dir.join(format!("{stem}-target.bpk"));
        self.target = if tp.exists() {
            self.target.clone().try_load_file(tp).map_err(err)?
        } else {
            self.online.valid()
        };
        load_opt(&mut self.opt, dir.join(format!("{stem}-opt.bpk")), dir)
    }
}

impl<M: Module> WithTarget<M> {
    /// `online` with a target equal to it and a fresh Adam.
    pub fn new(sh: &Shared, online: M) -> Self {
        WithTarget {
            target: online.valid(),
            online,
            opt: sh.adam(),
        }
    }
    /// The target becomes a copy of the online network.
    pub fn copy(&mut self) {
        self.target = self.online.valid();
    }
}

/// What one update measured (batch means). Meanings per algorithm:
/// - `critic_loss`: Σ_k Huber(Q_k(s, a), y) (ours); the Huber TD loss (BCQ, REM, CQL).
/// - `actor_loss`: π's loss (KL(π ‖ β) during behavior cloning, then line 11's; BC: −log π(a|s));
///   0 for BCQ, REM, CQL.
/// - `bc_loss`: −log β(a|s) (ours); −log π(a|s) (BC); BCQ's imitation loss
///   (CE + 0.01 mean logits²); CQL's gap `mean(logsumexp_a Q − Q(s, a))`; 0 for REM.
/// - `kl`: KL(π ‖ β) (ours); 0 otherwise.
/// - `q_mean`: the value of the learned policy at s: `Σ_a π(a|s) Q̄(s, a)` (ours), Q at BCQ's
///   action (BCQ), `max_a` of the head mean (REM), `max_a Q` (CQL); 0 for BC.
/// - `var_q`: var(Q^π) of section 3.3, `mean_b Σ_a π(a|s) var_k Q_k(s, a)` (ours); REM: the
///   variance over its heads at the greedy action; 0 otherwise.
/// - `tau`: the τ of this update (ours after behavior cloning); `None` = ∞ or no τ.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DiscreteStats {
    pub critic_loss: f64,
    pub actor_loss: f64,
    pub bc_loss: f64,
    pub kl: f64,
    pub q_mean: f64,
    pub var_q: f64,
    pub tau: Option<f64>,
}

impl DiscreteStats {
    /// The CSV header of [`DiscreteStats::csv_row`] (no update column; the caller adds it).
    pub const CSV_HEADER: &'static str = "critic_loss,actor_loss,bc_loss,kl,q_mean,var_q,tau";

    pub fn csv_header() -> &'static str {
        Self::CSV_HEADER
    }

    /// One CSV row; `tau` is empty when `None`.
    pub fn csv_row(&self) -> String {
        format!(
            "{},{},{},{},{},{},{}",
            self.critic_loss,
            self.actor_loss,
            self.bc_loss,
            self.kl,
            self.q_mean,
            self.var_q,
            self.tau.map(|t| t.to_string()).unwrap_or_default()
        )
    }

    /// Whether every figure is finite (a divergence check for the caller).
    pub fn is_finite(&self) -> bool {
        [
            self.critic_loss,
            self.actor_loss,
            self.bc_loss,
            self.kl,
            self.q_mean,
            self.var_q,
        ]
        .iter()
        .all(|x| x.is_finite())
    }
}
