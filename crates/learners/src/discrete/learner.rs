//! The Atari learners (section 4.2, appendix C.3): the continuation method with its two
//! relatives (Constant, BC) and the baselines discrete BCQ, REM and CQL, one update at a time.
//! [`DiscreteLearner`] is what callers hold: the algorithm's struct behind
//! `super::nets::DiscreteAlgorithm` (`super::policy::PolicyFamily`, `super::bcq::Bcq`,
//! `super::rem::Rem`, `super::cql::Cql`; [`DiscreteLearner::new`] is the one place that maps a
//! [`DiscreteAlgo`] to its struct), the schedule, the target copies, greedy acting and the
//! files of a saved learner.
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

use super::bcq::Bcq;
use super::cnn::{frames_tensor, OBS_LEN};
use super::config::{DiscreteAlgo, DiscreteConfig};
use super::cql::Cql;
pub use super::nets::DiscreteStats;
use super::nets::{DiscreteAlgorithm, Shared};
use super::policy::PolicyFamily;
use super::rem::Rem;
use crate::monitor::{Phase, TauSchedule};
use crate::LearnerError;
use anneal_datasets::frames::FrameBatch;
use burn::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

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

/// A discrete learner: what every algorithm knows, its schedule, and the algorithm.
pub struct DiscreteLearner {
    pub algo: DiscreteAlgo,
    pub sh: Shared,
    schedule: TauSchedule,
    alg: Box<dyn DiscreteAlgorithm>,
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
        let sh = Shared {
            cfg: cfg.clone(),
            n_actions,
            seed,
            device: device.clone().autodiff(),
            plain: device.clone(),
        };
        let alg: Box<dyn DiscreteAlgorithm> = match algo {
            DiscreteAlgo::Continuation | DiscreteAlgo::Constant => {
                Box::new(PolicyFamily::new(&sh, true))
            }
            DiscreteAlgo::Bc => Box::new(PolicyFamily::new(&sh, false)),
            DiscreteAlgo::Bcq => Box::new(Bcq::new(&sh)),
            DiscreteAlgo::Rem => Box::new(Rem::new(&sh)),
            DiscreteAlgo::Cql => Box::new(Cql::new(&sh)),
        };
        DiscreteLearner {
            schedule: cfg.schedule(algo),
            algo,
            sh,
            alg,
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
            .find(|&&a| a as usize >= self.sh.n_actions)
        {
            panic!(
                "action {a} is out of range: the learner has {} actions",
                self.sh.n_actions
            );
        }
    }

    /// One update `j` on `batch` (the module doc says what each algorithm does), then the
    /// targets' hard copy when it is due.
    pub fn update(&mut self, j: u64, batch: &FrameBatch) -> DiscreteStats {
        self.check_batch(batch);
        let phase = self.schedule.phase(j);
        let stats = self.alg.update(&self.sh, j, phase, batch);
        if (j + 1).is_multiple_of(self.sh.cfg.target_update_every) {
            self.alg.copy_targets();
        }
        stats
    }

    /// Hard copy of every online network into its target.
    pub fn copy_targets(&mut self) {
        self.alg.copy_targets();
    }

    /// The numbers [`DiscreteLearner::act_greedy`] takes the argmax of, `[n × A]` row-major
    /// for `n` stacked observations: log π (Continuation, Constant, BC), BCQ's Q with the
    /// disallowed actions at −1e8, the mean over REM's heads, CQL's Q. No autodiff graph.
    pub fn scores(&self, obs: &[u8]) -> Vec<f32> {
        assert_eq!(obs.len() % OBS_LEN, 0, "obs is not whole stacks");
        let mut out = Vec::with_capacity(obs.len() / OBS_LEN * self.sh.n_actions);
        for chunk in obs.chunks(ACT_CHUNK * OBS_LEN) {
            let x = frames_tensor(chunk, &self.sh.plain);
            let s = self.alg.scores(&self.sh, x);
            out.extend(s.into_data().try_into_vec::<f32>().expect("f32 scores"));
        }
        out
    }

    /// The greedy action for each of `n` stacked observations (`obs` is `n × 4 × 84 × 84`
    /// u8): argmax π (Continuation, Constant, BC), argmax of BCQ's masked Q, argmax of the mean
    /// over REM's heads, argmax of CQL's Q. Ties go to the lowest action. No autodiff graph.
    pub fn act_greedy(&self, obs: &[u8]) -> Vec<u32> {
        let a = self.sh.n_actions;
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
            n_actions: self.sh.n_actions,
            num_critics: self.sh.cfg.num_critics,
            rem_heads: self.sh.cfg.rem_heads,
            seed: self.sh.seed,
            config_hash: self.sh.cfg.hash(),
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
        self.alg.write_files(dir)?;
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
        self.alg.load(dir)
    }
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
