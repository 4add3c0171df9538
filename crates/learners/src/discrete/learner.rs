//! The Atari learners (section 4.2, appendix C.3): the continuation method with its two
//! relatives (Constant, BC) and the baselines discrete BCQ, REM and CQL, one update at a time.
//!
//! Every network is the Nature-DQN CNN of `super::cnn` (C.3.1). Per algorithm:
//! - **Continuation** (Algorithm 1; C.3.4): β_ψ (logits) fitted by cross-entropy on the data's
//!   actions every update (line 6); K separate Q-networks with hard-copied targets regress
//!   `Q_k(s, a)` onto the soft target `r + γ (1 − d) Σ_a π(a|s′)(Q̄(s′, a) − τ log π/β)` with
//!   the Huber loss (lines 8–9; Q̄ = mean over the K targets, τ = 0 during behavior cloning);
//!   π_θ (logits) minimises KL(π ‖ β) alone for J updates, then
//!   `Σ_a π(a|s)(τ log π/β − mean_k Q_k(s, a))` (line 11, exact expectation). τ comes from
//!   [`crate::monitor::TauSchedule`]; var(Q^π) is reported for the caller's
//!   [`crate::monitor::VarianceMonitor`].
//! - **Constant**: the same with τ fixed at `constant_tau` after J (λ = 1).
//! - **BC**: π by cross-entropy on the data's actions; no β, no critics.
//! - **BCQ** (discrete, Fujimoto et al. 2019, official `discrete_BCQ.py`): one network, shared
//!   torso, a Q head and an imitation head (each dense 512 → A, C.3.1), and its target.
//! - **REM** (Agarwal et al. 2020): one CNN with `rem_heads × A` outputs (heads `[B, A, K]`)
//!   and its target; a fresh random convex combination of the heads per update, drawn from
//!   (seed, update) so a resumed run draws the same.
//! - **CQL(H)** (Kumar et al. 2020) on the DQN loss: one Q CNN and its target.
//!
//! One backward pass per update (the continuation method sums β's, the critics' and π's losses;
//! each reaches only its own parameters). Targets and every "held fixed" quantity are computed
//! on the plain device from `.valid()` copies, so no autodiff node is built on a module that
//! the update leaves alone. Targets are hard copies of the online networks every
//! `target_update_every` updates (after update `j` with `(j + 1) % every == 0`, as the official
//! discrete BCQ counts).

use super::cnn::{frames_tensor, NatureCnn, Torso, CONV_OUT, OBS_LEN};
use super::config::{DiscreteAlgo, DiscreteConfig};
use super::losses as l;
use crate::models::Dense;
use crate::monitor::{Phase, TauSchedule};
use crate::LearnerError;
use anneal_datasets::frames::FrameBatch;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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
    pub fn forward(&self, x: Tensor<4>) -> Tensor<3> {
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
    pub fn forward(&self, x: Tensor<4>) -> (Tensor<2>, Tensor<2>) {
        use burn::tensor::activation::relu;
        let h = self.torso.forward(x);
        let q = self.q_out.forward(relu(self.q_fc.forward(h.clone())));
        let i = self.i_out.forward(relu(self.i_fc.forward(h)));
        (q, i)
    }
    /// Q alone (the target network's use: its imitation head is never read).
    pub fn forward_q(&self, x: Tensor<4>) -> Tensor<2> {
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
fn load_opt(opt: &mut ModuleOptimizer, path: PathBuf, dir: &Path) -> Result<(), LearnerError> {
    if path.exists() {
        let fresh = std::mem::replace(opt, AdamConfig::new().init());
        *opt = fresh.load(&path).map_err(|e| LearnerError::ckpt(dir, e))?;
    }
    Ok(())
}

impl<M: Module> WithTarget<M> {
    /// `STEM.bpk`, `STEM-target.bpk` and `STEM-opt.bpk` in `dir`.
    fn save_files(&self, dir: &Path, stem: &str) -> Result<(), LearnerError> {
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
    fn load_files(&mut self, dir: &Path, stem: &str) -> Result<(), LearnerError> {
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

/// The networks of each algorithm.
#[allow(clippy::large_enum_variant)] // one per learner: boxing would buy nothing
pub enum Nets {
    /// Continuation, Constant and BC: π, and (not for BC) β and the critic ensemble.
    Policy {
        actor: NatureCnn,
        actor_opt: ModuleOptimizer,
        behavior: Option<(NatureCnn, ModuleOptimizer)>,
        critics: Option<WithTarget<QEnsemble>>,
    },
    Bcq(WithTarget<BcqNet>),
    /// REM (`rem_heads × A` outputs) and CQL (`A` outputs).
    Q(WithTarget<NatureCnn>),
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

/// `discrete.json`, beside the records of a saved learner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedMeta {
    pub format: u32,
    pub algo: DiscreteAlgo,
    pub n_actions: usize,
    pub num_critics: usize,
    pub rem_heads: usize,
    pub seed: u64,
    pub config_hash: String,
}

const META: &str = "discrete.json";
const FORMAT: u32 = 1;

/// Chunk of observations per forward when acting.
const ACT_CHUNK: usize = 256;

/// A discrete learner: its config, algorithm, networks and optimisers.
pub struct DiscreteLearner {
    pub cfg: DiscreteConfig,
    pub algo: DiscreteAlgo,
    pub n_actions: usize,
    pub seed: u64,
    /// The autodiff device the trained parameters live on.
    pub device: Device,
    /// The same device without autodiff (targets, acting).
    pub plain: Device,
    pub nets: Nets,
    schedule: TauSchedule,
}

impl DiscreteLearner {
    /// `device` is a plain device (the backend chosen at the edge); autodiff is added here.
    /// Seeds: π `seed + 1`, β `seed + 2`, critic k `seed + 10 + k`, BCQ / REM / CQL `seed + 3`.
    pub fn new(
        cfg: &DiscreteConfig,
        algo: DiscreteAlgo,
        n_actions: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        assert!(
            n_actions >= 1,
            "a discrete learner needs at least one action"
        );
        let plain = device.clone();
        let ad = device.clone().autodiff();
        let adam = || AdamConfig::new().with_epsilon(cfg.adam_eps as f32).init();
        let nets = match algo {
            DiscreteAlgo::Continuation | DiscreteAlgo::Constant | DiscreteAlgo::Bc => {
                let with_critics = algo != DiscreteAlgo::Bc;
                Nets::Policy {
                    actor: NatureCnn::init(n_actions, seed.wrapping_add(1), &ad),
                    actor_opt: adam(),
                    behavior: with_critics.then(|| {
                        (
                            NatureCnn::init(n_actions, seed.wrapping_add(2), &ad),
                            adam(),
                        )
                    }),
                    critics: with_critics.then(|| {
                        let online =
                            QEnsemble::init(cfg.num_critics, n_actions, seed.wrapping_add(10), &ad);
                        WithTarget {
                            target: online.valid(),
                            online,
                            opt: adam(),
                        }
                    }),
                }
            }
            DiscreteAlgo::Bcq => {
                let online = BcqNet::init(n_actions, seed.wrapping_add(3), &ad);
                Nets::Bcq(WithTarget {
                    target: online.valid(),
                    online,
                    opt: adam(),
                })
            }
            DiscreteAlgo::Rem | DiscreteAlgo::Cql => {
                let outputs = if algo == DiscreteAlgo::Rem {
                    cfg.rem_heads * n_actions
                } else {
                    n_actions
                };
                let online = NatureCnn::init(outputs, seed.wrapping_add(3), &ad);
                Nets::Q(WithTarget {
                    target: online.valid(),
                    online,
                    opt: adam(),
                })
            }
        };
        DiscreteLearner {
            cfg: cfg.clone(),
            algo,
            n_actions,
            seed,
            device: ad,
            plain,
            nets,
            schedule: cfg.schedule(algo),
        }
    }

    /// The τ schedule (`DiscreteConfig::schedule`): BCQ, REM and CQL have no τ.
    pub fn schedule(&self) -> TauSchedule {
        self.schedule
    }

    fn check_batch(&self, batch: &FrameBatch) {
        let b = batch.size;
        assert!(b > 0, "empty batch");
        assert_eq!(batch.obs.len(), b * OBS_LEN, "obs is not {b} stacks");
        assert_eq!(
            batch.next_obs.len(),
            b * OBS_LEN,
            "next_obs is not {b} stacks"
        );
        assert!(
            batch.actions.len() == b && batch.rewards.len() == b && batch.terminal.len() == b,
            "actions, rewards and terminal must have {b} entries"
        );
        if let Some(a) = batch
            .actions
            .iter()
            .find(|&&a| a as usize >= self.n_actions)
        {
            panic!(
                "action {a} is out of range: the learner has {} actions",
                self.n_actions
            );
        }
    }

    fn vec1(v: &[f32], device: &Device) -> Tensor<1> {
        Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), device)
    }

    /// The batch's rewards as the targets use them: clipped to [−1, 1] when
    /// `clip_rewards` (the default).
    fn rewards(batch: &FrameBatch, clip: bool, device: &Device) -> Tensor<1> {
        let r = Self::vec1(&batch.rewards, device);
        if clip {
            r.clamp(-1.0, 1.0)
        } else {
            r
        }
    }

    fn actions(v: &[u32], device: &Device) -> Tensor<1, Int> {
        let a: Vec<i64> = v.iter().map(|&x| x as i64).collect();
        Tensor::from_data(TensorData::new(a, [v.len()]), device)
    }

    /// A target computed on the plain device, as a constant of the autodiff graph.
    fn constant(y: Tensor<1>) -> Tensor<1> {
        Tensor::from_inner(y).detach()
    }

    /// One update `j` on `batch` (the module doc says what each algorithm does).
    pub fn update(&mut self, j: u64, batch: &FrameBatch) -> DiscreteStats {
        self.check_batch(batch);
        let stats = match self.algo {
            DiscreteAlgo::Continuation | DiscreteAlgo::Constant | DiscreteAlgo::Bc => {
                self.update_policy(j, batch)
            }
            DiscreteAlgo::Bcq => self.update_bcq(batch),
            DiscreteAlgo::Rem => self.update_rem(j, batch),
            DiscreteAlgo::Cql => self.update_cql(batch),
        };
        if (j + 1).is_multiple_of(self.cfg.target_update_every) {
            self.copy_targets();
        }
        stats
    }

    /// Hard copy of every online network into its target.
    pub fn copy_targets(&mut self) {
        match &mut self.nets {
            Nets::Policy { critics, .. } => {
                if let Some(c) = critics {
                    c.target = c.online.valid();
                }
            }
            Nets::Bcq(n) => n.target = n.online.valid(),
            Nets::Q(n) => n.target = n.online.valid(),
        }
    }

    /// Algorithm 1 (Continuation, Constant) and BC.
    fn update_policy(&mut self, j: u64, batch: &FrameBatch) -> DiscreteStats {
        let phase = self.schedule.phase(j);
        let (gamma, lr) = (self.cfg.gamma, self.cfg.lr);
        let (ad, plain) = (self.device.clone(), self.plain.clone());
        let Nets::Policy {
            actor,
            actor_opt,
            behavior,
            critics,
        } = &mut self.nets
        else {
            unreachable!("policy nets")
        };
        let s = frames_tensor(&batch.obs, &ad);
        let a = Self::actions(&batch.actions, &ad);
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
            let r = Self::rewards(batch, self.cfg.clip_rewards, &plain);
            let d = Self::vec1(&batch.terminal, &plain);
            Self::constant(l::soft_target(q2, logp_pi2, logp_beta2, r, d, gamma, tau))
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

    /// Discrete BCQ (official `discrete_BCQ.train`).
    fn update_bcq(&mut self, batch: &FrameBatch) -> DiscreteStats {
        let (gamma, lr, thr) = (self.cfg.gamma, self.cfg.lr, self.cfg.bcq_threshold);
        let (ad, plain) = (self.device.clone(), self.plain.clone());
        let Nets::Bcq(n) = &mut self.nets else {
            unreachable!("bcq nets")
        };
        // a′ = argmax of the masked online Q at s′; y = r + γ (1 − d) Q_target(s′, a′).
        let y = {
            let s2 = frames_tensor(&batch.next_obs, &plain);
            let (q2, logits2) = n.online.valid().forward(s2.clone());
            let a2 = l::bcq_action(q2, l::log_softmax(logits2), thr);
            let qt = n.target.forward_q(s2);
            let r = Self::rewards(batch, self.cfg.clip_rewards, &plain);
            let d = Self::vec1(&batch.terminal, &plain);
            Self::constant(l::bcq_target(qt, a2, r, d, gamma))
        };
        let s = frames_tensor(&batch.obs, &ad);
        let a = Self::actions(&batch.actions, &ad);
        let (q, logits) = n.online.forward(s);
        let td = l::huber(l::gather_actions(q.clone(), a.clone()), y);
        let imitation = l::bcq_imitation_loss(logits.clone(), a);
        let (qd, ld) = (q.detach(), l::log_softmax(logits.detach()));
        let chosen = l::bcq_action(qd.clone(), ld, thr);
        let figures = Tensor::cat(
            vec![
                td.clone().detach(),
                imitation.clone().detach(),
                l::gather_actions(qd, chosen).mean(),
            ],
            0,
        );
        let mut grads = (td + imitation).backward();
        let g = GradientsParams::from_module(&mut grads, &n.online);
        n.online = n.opt.step(lr, n.online.clone(), g);
        let f = read(figures);
        DiscreteStats {
            critic_loss: f[0],
            bc_loss: f[1],
            q_mean: f[2],
            ..Default::default()
        }
    }

    /// REM's mixture weights of update `j`: `α_k = u_k / Σ u`, `u ~ U(0, 1)` drawn from
    /// (seed, j), so a resumed run draws the same.
    pub fn rem_alpha(&self, j: u64) -> Vec<f32> {
        let mixed = self.seed ^ j.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut rng = rand::rngs::StdRng::seed_from_u64(mixed);
        let u: Vec<f32> = (0..self.cfg.rem_heads)
            .map(|_| rng.random_range(f32::EPSILON..1.0))
            .collect();
        l::rem_alpha(&u)
    }

    /// `[B, A, K]` heads of REM's network output `[B, K·A]` (Dopamine's layout: a-major).
    fn heads(&self, out: Tensor<2>) -> Tensor<3> {
        let b = out.dims()[0];
        out.reshape([b, self.n_actions, self.cfg.rem_heads])
    }

    fn update_rem(&mut self, j: u64, batch: &FrameBatch) -> DiscreteStats {
        let (gamma, lr) = (self.cfg.gamma, self.cfg.lr);
        let (ad, plain) = (self.device.clone(), self.plain.clone());
        let alpha = self.rem_alpha(j);
        let (s2, s) = (
            frames_tensor(&batch.next_obs, &plain),
            frames_tensor(&batch.obs, &ad),
        );
        let Nets::Q(n) = &self.nets else {
            unreachable!("q nets")
        };
        let qt2 = self.heads(n.target.forward(s2));
        let y = {
            let r = Self::rewards(batch, self.cfg.clip_rewards, &plain);
            let d = Self::vec1(&batch.terminal, &plain);
            Self::constant(l::rem_target(qt2, Self::vec1(&alpha, &plain), r, d, gamma))
        };
        let q = self.heads(n.online.forward(s));
        let a = Self::actions(&batch.actions, &ad);
        let loss = l::rem_loss(q.clone(), a, Self::vec1(&alpha, &ad), y);
        let qd = q.detach();
        let mean = qd.clone().mean_dim(2).squeeze_dim::<2>(2); // [B, A]
        let greedy = mean.clone().argmax(1); // [B, 1]
        let k = self.cfg.rem_heads;
        let b = batch.size;
        let at_greedy = qd.gather(1, greedy.unsqueeze_dim::<3>(2).repeat_dim(2, k)); // [B, 1, K]
        let figures = Tensor::cat(
            vec![
                loss.clone().detach(),
                mean.max_dim(1).mean(),
                at_greedy.reshape([b, k]).var_bias(1).mean(),
            ],
            0,
        );
        let Nets::Q(n) = &mut self.nets else {
            unreachable!("q nets")
        };
        let mut grads = loss.backward();
        let g = GradientsParams::from_module(&mut grads, &n.online);
        n.online = n.opt.step(lr, n.online.clone(), g);
        let f = read(figures);
        DiscreteStats {
            critic_loss: f[0],
            q_mean: f[1],
            var_q: f[2],
            ..Default::default()
        }
    }

    fn update_cql(&mut self, batch: &FrameBatch) -> DiscreteStats {
        let (gamma, lr, alpha) = (self.cfg.gamma, self.cfg.lr, self.cfg.cql_alpha);
        let (ad, plain) = (self.device.clone(), self.plain.clone());
        let Nets::Q(n) = &mut self.nets else {
            unreachable!("q nets")
        };
        let y = {
            let s2 = frames_tensor(&batch.next_obs, &plain);
            let r = Self::rewards(batch, self.cfg.clip_rewards, &plain);
            let d = Self::vec1(&batch.terminal, &plain);
            Self::constant(l::dqn_target(n.target.forward(s2), r, d, gamma))
        };
        let s = frames_tensor(&batch.obs, &ad);
        let a = Self::actions(&batch.actions, &ad);
        let q = n.online.forward(s);
        let td = l::huber(l::gather_actions(q.clone(), a.clone()), y);
        let gap = l::cql_regulariser(q.clone(), a);
        let figures = Tensor::cat(
            vec![
                td.clone().detach(),
                gap.clone().detach(),
                q.detach().max_dim(1).mean(),
            ],
            0,
        );
        let mut grads = (td + gap.mul_scalar(alpha)).backward();
        let g = GradientsParams::from_module(&mut grads, &n.online);
        n.online = n.opt.step(lr, n.online.clone(), g);
        let f = read(figures);
        DiscreteStats {
            critic_loss: f[0],
            bc_loss: f[1],
            q_mean: f[2],
            ..Default::default()
        }
    }

    /// The numbers [`DiscreteLearner::act_greedy`] takes the argmax of, `[n × A]` row-major
    /// for `n` stacked observations: log π (Continuation, Constant, BC), BCQ's Q with the
    /// disallowed actions at −1e8, the mean over REM's heads, CQL's Q. No autodiff graph.
    pub fn scores(&self, obs: &[u8]) -> Vec<f32> {
        assert_eq!(obs.len() % OBS_LEN, 0, "obs is not whole stacks");
        let mut out = Vec::with_capacity(obs.len() / OBS_LEN * self.n_actions);
        for chunk in obs.chunks(ACT_CHUNK * OBS_LEN) {
            let x = frames_tensor(chunk, &self.plain);
            let s = match &self.nets {
                Nets::Policy { actor, .. } => l::log_softmax(actor.valid().forward(x)),
                Nets::Bcq(n) => {
                    let (q, logits) = n.online.valid().forward(x);
                    let mask = l::bcq_mask(l::log_softmax(logits), self.cfg.bcq_threshold);
                    q.mask_fill(mask.bool_not(), -1e8)
                }
                Nets::Q(n) => {
                    let o = n.online.valid().forward(x);
                    if self.algo == DiscreteAlgo::Rem {
                        self.heads(o).mean_dim(2).squeeze_dim::<2>(2)
                    } else {
                        o
                    }
                }
            };
            out.extend(s.into_data().try_into_vec::<f32>().expect("f32 scores"));
        }
        out
    }

    /// The greedy action for each of `n` stacked observations (`obs` is `n × 4 × 84 × 84`
    /// u8): argmax π (Continuation, Constant, BC), argmax of BCQ's masked Q, argmax of the mean
    /// over REM's heads, argmax of CQL's Q. Ties go to the lowest action. No autodiff graph.
    pub fn act_greedy(&self, obs: &[u8]) -> Vec<u32> {
        let a = self.n_actions;
        self.scores(obs)
            .chunks(a)
            .map(|row| {
                let mut best = 0;
                for (i, &v) in row.iter().enumerate() {
                    if v > row[best] {
                        best = i;
                    }
                }
                best as u32
            })
            .collect()
    }

    fn meta(&self) -> SavedMeta {
        SavedMeta {
            format: FORMAT,
            algo: self.algo,
            n_actions: self.n_actions,
            num_critics: self.cfg.num_critics,
            rem_heads: self.cfg.rem_heads,
            seed: self.seed,
            config_hash: self.cfg.hash(),
        }
    }

    /// Writes the learner into the directory `dir`, atomically: everything goes to a hidden
    /// temporary directory beside it that is renamed into place (a directory already there is
    /// replaced). Files: `discrete.json` ([`SavedMeta`]), a burn record per module
    /// (`actor.bpk`, `behavior.bpk`, `critics.bpk`, `critics-target.bpk` for the policy
    /// algorithms; `q.bpk`, `q-target.bpk` for BCQ, REM, CQL) and each module's Adam state
    /// (`*-opt.bpk`). [`DiscreteLearner::load`] needs the online modules; the targets and the
    /// Adam states are optional there (a learner loaded without them continues with targets
    /// equal to its online networks and fresh Adam moments: what a pruned, evaluation-only
    /// checkpoint holds).
    pub fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        crate::checkpoint::write_dir_atomically(dir, |tmp| self.write_files(tmp))
    }

    /// Writes the files of [`DiscreteLearner::save`] into the existing directory `dir`,
    /// not atomically: for a caller that adds files of its own to a temporary directory and
    /// renames it into place itself (the Atari runner's checkpoints).
    pub fn write_files(&self, dir: &Path) -> Result<(), LearnerError> {
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        match &self.nets {
            Nets::Policy {
                actor,
                actor_opt,
                behavior,
                critics,
            } => {
                actor
                    .clone()
                    .save_file(dir.join("actor.bpk"))
                    .map_err(err)?;
                crate::checkpoint::save_optimizer(actor_opt, &dir.join("actor-opt.bpk"))
                    .map_err(err)?;
                if let Some((b, o)) = behavior {
                    b.clone().save_file(dir.join("behavior.bpk")).map_err(err)?;
                    crate::checkpoint::save_optimizer(o, &dir.join("behavior-opt.bpk"))
                        .map_err(err)?;
                }
                if let Some(c) = critics {
                    c.save_files(dir, "critics")?;
                }
            }
            Nets::Bcq(n) => n.save_files(dir, "q")?,
            Nets::Q(n) => n.save_files(dir, "q")?,
        }
        let text = serde_json::to_string_pretty(&self.meta()).expect("serialises");
        let mp = dir.join(META);
        std::fs::write(&mp, text).map_err(|e| LearnerError::io(&mp, e))
    }

    /// Reads `discrete.json` of a saved learner.
    pub fn read_meta(dir: &Path) -> Result<SavedMeta, LearnerError> {
        let p = dir.join(META);
        let text = std::fs::read_to_string(&p).map_err(|e| LearnerError::io(&p, e))?;
        let m: SavedMeta = serde_json::from_str(&text).map_err(|e| LearnerError::ckpt(&p, e))?;
        if m.format != FORMAT {
            return Err(LearnerError::ckpt(
                &p,
                format!("format {} is not the supported {FORMAT}", m.format),
            ));
        }
        Ok(m)
    }

    /// A learner built from a saved one: algorithm, actions and seed from its `discrete.json`,
    /// the rest of the config from `cfg` (whose network sizes must match).
    pub fn open(cfg: &DiscreteConfig, dir: &Path, device: &Device) -> Result<Self, LearnerError> {
        let m = Self::read_meta(dir)?;
        let mut learner = DiscreteLearner::new(cfg, m.algo, m.n_actions, m.seed, device);
        learner.load(dir)?;
        Ok(learner)
    }

    /// Loads what [`DiscreteLearner::save`] wrote into this learner (same algorithm, actions
    /// and network sizes, checked against `discrete.json`). Adam states are loaded where
    /// present; otherwise the optimisers keep their current (fresh) state.
    pub fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        crate::checkpoint::verify(dir)?;
        let m = Self::read_meta(dir)?;
        let mine = self.meta();
        let same_sizes = match self.algo {
            DiscreteAlgo::Continuation | DiscreteAlgo::Constant => {
                m.num_critics == mine.num_critics
            }
            DiscreteAlgo::Rem => m.rem_heads == mine.rem_heads,
            _ => true,
        };
        if m.algo != mine.algo || m.n_actions != mine.n_actions || !same_sizes {
            return Err(LearnerError::ckpt(
                dir,
                format!(
                    "saved {} with {} actions ({} critics, {} heads); this learner is {} with {} \
                     actions ({} critics, {} heads)",
                    m.algo,
                    m.n_actions,
                    m.num_critics,
                    m.rem_heads,
                    mine.algo,
                    mine.n_actions,
                    mine.num_critics,
                    mine.rem_heads
                ),
            ));
        }
        let err = |e: burn::store::RecordError| LearnerError::ckpt(dir, e);
        match &mut self.nets {
            Nets::Policy {
                actor,
                actor_opt,
                behavior,
                critics,
            } => {
                *actor = actor
                    .clone()
                    .try_load_file(dir.join("actor.bpk"))
                    .map_err(err)?;
                load_opt(actor_opt, dir.join("actor-opt.bpk"), dir)?;
                if let Some((b, o)) = behavior {
                    *b = b
                        .clone()
                        .try_load_file(dir.join("behavior.bpk"))
                        .map_err(err)?;
                    load_opt(o, dir.join("behavior-opt.bpk"), dir)?;
                }
                if let Some(c) = critics {
                    c.load_files(dir, "critics")?;
                }
            }
            Nets::Bcq(n) => n.load_files(dir, "q")?,
            Nets::Q(n) => n.load_files(dir, "q")?,
        }
        Ok(())
    }
}

/// A figures tensor read back in one transfer.
fn read(figures: Tensor<1>) -> Vec<f64> {
    figures
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32 figures")
        .into_iter()
        .map(|x| x as f64)
        .collect()
}

/// The training loop (`crate::training`) drives a discrete learner as it drives the
/// continuous ones.
impl crate::training::Learn for DiscreteLearner {
    type Batch = FrameBatch;
    fn update(&mut self, j: u64, batch: &FrameBatch) -> crate::algorithm::UpdateStats {
        let s = DiscreteLearner::update(self, j, batch);
        crate::algorithm::UpdateStats {
            bc_loss: s.bc_loss,
            critic_loss: s.critic_loss,
            actor_loss: s.actor_loss,
            q_mean: s.q_mean,
            kl: s.kl,
            var_q: s.var_q,
        }
    }
    fn schedule(&self) -> &TauSchedule {
        &self.schedule
    }
    fn set_bc_updates(&mut self, j: u64) {
        self.schedule.bc_updates = j;
    }
    fn has_tau(&self) -> bool {
        self.algo.uses_tau()
    }
    fn phase_name(&self, phase: Phase) -> String {
        match (self.algo, phase) {
            (DiscreteAlgo::Bc, _) => "bc".to_string(),
            (a, _) if !a.uses_tau() => a.to_string(),
            (_, Phase::BehaviorCloning) => "behavior-cloning".to_string(),
            _ => "regularised".to_string(),
        }
    }
    fn tau_column(&self, phase: Phase) -> String {
        match phase {
            _ if !self.algo.uses_tau() => "-".to_string(),
            Phase::BehaviorCloning => "inf".to_string(),
            Phase::Regularised { tau, .. } => format!("{tau}"),
        }
    }
}
