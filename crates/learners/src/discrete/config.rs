//! The configuration of the Atari learners (section 4.2, appendix C.3). Every default is the
//! paper's or, where the paper is silent, the official code's that C.3 says it follows, with
//! the source named on the field. TOML files refuse unknown keys.

use crate::LearnerError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which algorithm a discrete run trains (`crate::discrete::learner::DiscreteLearner`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DiscreteAlgo {
    /// Algorithm 1 on Atari (C.3.4): β by maximum likelihood, π minimising KL(π ‖ β) alone for
    /// J updates, then τ0 λ^m; K critics on the soft TD target. Also spelled "ours".
    #[serde(alias = "ours")]
    Continuation,
    /// The same with a fixed τ = `constant_tau` (C.2.6's baseline, here on Atari).
    Constant,
    /// Behavior cloning: π by maximum likelihood on the data's actions; no critics.
    Bc,
    /// Discrete BCQ (Fujimoto et al. 2019; C.3.1): Q and imitation heads on a shared torso.
    Bcq,
    /// Random ensemble mixture (Agarwal et al. 2020; C.3.2): a multi-head Q-network.
    Rem,
    /// CQL(H) with a fixed α on the DQN loss (Kumar et al. 2020; C.3.3).
    Cql,
}

impl DiscreteAlgo {
    /// Every algorithm, in the order of the CLI's help.
    pub const ALL: [DiscreteAlgo; 6] = [
        DiscreteAlgo::Continuation,
        DiscreteAlgo::Constant,
        DiscreteAlgo::Bc,
        DiscreteAlgo::Bcq,
        DiscreteAlgo::Rem,
        DiscreteAlgo::Cql,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DiscreteAlgo::Continuation => "continuation",
            DiscreteAlgo::Constant => "constant",
            DiscreteAlgo::Bc => "bc",
            DiscreteAlgo::Bcq => "bcq",
            DiscreteAlgo::Rem => "rem",
            DiscreteAlgo::Cql => "cql",
        }
    }

    /// Whether the algorithm has a τ schedule (and so τ-change checkpoints and the stopping
    /// rule's monitor).
    pub fn uses_tau(self) -> bool {
        matches!(self, DiscreteAlgo::Continuation | DiscreteAlgo::Constant)
    }

    /// The baselines that are not this method (no π / β pair, no τ).
    pub fn is_baseline(self) -> bool {
        matches!(
            self,
            DiscreteAlgo::Bcq | DiscreteAlgo::Rem | DiscreteAlgo::Cql
        )
    }
}

impl std::str::FromStr for DiscreteAlgo {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "ours" {
            return Ok(DiscreteAlgo::Continuation);
        }
        DiscreteAlgo::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = DiscreteAlgo::ALL.iter().map(|a| a.name()).collect();
                format!(
                    "unknown discrete algorithm {s:?}: expected one of {} (or \"ours\")",
                    names.join(", ")
                )
            })
    }
}

impl std::fmt::Display for DiscreteAlgo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The grid C.3.1 searches BCQ's threshold over.
pub const BCQ_THRESHOLD_GRID: [f64; 3] = [0.1, 0.3, 0.5];
/// The grid C.3.3 searches CQL's α over.
pub const CQL_ALPHA_GRID: [f64; 3] = [0.5, 1.0, 4.0];

/// Every hyper-parameter of a discrete (Atari) run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiscreteConfig {
    /// Algorithm when the caller names none.
    pub algo: DiscreteAlgo,
    /// Discount γ (official discrete BCQ Atari settings, which C.3.1 keeps: 0.99).
    pub gamma: f64,
    /// Clip each reward to [−1, 1] in the learners' targets, as every implementation the paper
    /// runs does: discrete BCQ's Atari wrapper (`reward_clipping`), Dopamine's runner for
    /// REM and CQL, and the Nature DQN that made the data. Datasets keep raw rewards.
    pub clip_rewards: bool,
    /// Adam learning rate of every network (official discrete BCQ Atari: 6.25e-5; C.3.4 uses
    /// BCQ's architecture and the paper gives no other value).
    pub lr: f64,
    /// Adam ε (official discrete BCQ Atari: 1.5e-4).
    pub adam_eps: f64,
    /// Mini-batch size (official discrete BCQ Atari: 32).
    pub batch_size: usize,
    /// K, Q-networks of the ensemble (section 4.2: "ensemble of 4 Q networks"; C.3.4).
    pub num_critics: usize,
    /// Updates between hard copies of the online networks into their targets (official
    /// discrete BCQ Atari: `target_update_freq` 8000, `polyak_target_update` false).
    pub target_update_every: u64,
    /// Total updates, J included (Table 2 reports the baselines after 6M updates).
    pub total_updates: u64,
    /// J: updates of behavior cloning (C.3.4: 500K).
    pub bc_updates: u64,
    /// τ0, the first KL weight after behavior cloning (C.3.4: 1).
    pub tau0: f64,
    /// λ, the decay of τ (C.3.4: 0.9).
    pub tau_decay: f64,
    /// I, updates per value of τ (C.3.4: 100K).
    pub tau_every: u64,
    /// The fixed τ of "Constant" (not run on Atari in the paper; τ0's value).
    pub constant_tau: f64,
    /// Window of the var(Q^π) moving average (C.2.8, "the same way as in Mujoco": 1000).
    pub var_window: usize,
    /// Stopping threshold on y / x (C.2.8: 1.5).
    pub var_threshold: f64,
    /// BCQ's threshold on `G(a|s) / max_a G(a|s)` (official default 0.3; C.3.1 grid
    /// [`BCQ_THRESHOLD_GRID`]).
    pub bcq_threshold: f64,
    /// REM's heads (C.3.2: 200).
    pub rem_heads: usize,
    /// CQL(H)'s fixed α (official `minq_weight` default 1.0; C.3.3 grid [`CQL_ALPHA_GRID`]).
    pub cql_alpha: f64,
    /// Stop training when the stopping rule fires (the answer is fixed then); `false` keeps
    /// training to `total_updates` to draw the curves past that point (as `TrainConfig`).
    pub stop_at_trigger: bool,
    /// Write a `metrics.csv` row every this many updates.
    pub log_every: u64,
    /// Write a resumable checkpoint every this many updates (besides those at τ changes; the
    /// paper is silent: one per τ stage).
    pub checkpoint_every: u64,
    /// A loss whose magnitude passes this is divergence (the caller stops with an error).
    pub max_abs_loss: f64,
    /// ε of the ε-greedy evaluation policy (C.3.1: "only change the evaluation ε"; official
    /// discrete BCQ `eval_eps` 0.001).
    pub eval_epsilon: f64,
}

impl Default for DiscreteConfig {
    fn default() -> Self {
        DiscreteConfig {
            algo: DiscreteAlgo::Continuation,
            gamma: 0.99,
            clip_rewards: true,
            lr: 6.25e-5,
            adam_eps: 1.5e-4,
            batch_size: 32,
            num_critics: 4,
            target_update_every: 8000,
            total_updates: 6_000_000,
            bc_updates: 500_000,
            tau0: 1.0,
            tau_decay: 0.9,
            tau_every: 100_000,
            constant_tau: 1.0,
            var_window: 1000,
            var_threshold: 1.5,
            bcq_threshold: 0.3,
            rem_heads: 200,
            cql_alpha: 1.0,
            stop_at_trigger: true,
            log_every: 1000,
            checkpoint_every: 100_000,
            max_abs_loss: 1e10,
            eval_epsilon: 0.001,
        }
    }
}

impl DiscreteConfig {
    /// Parses TOML and validates it; unknown keys are refused, naming the key.
    pub fn from_toml_str(text: &str) -> Result<Self, LearnerError> {
        let cfg: DiscreteConfig = crate::config::parse_toml(text)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, LearnerError> {
        crate::config::load_toml(path, Self::from_toml_str)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the config serialises")
    }

    /// SHA-256 of the canonical TOML, hex (first 16 digits), as `TrainConfig::hash`.
    pub fn hash(&self) -> String {
        crate::config::toml_hash(&self.to_toml())
    }

    /// The τ schedule of `algo` (`crate::monitor::TauSchedule`): Continuation's J, τ0, λ, I;
    /// Constant's `constant_tau` with λ = 1; BC's J (its actor ignores τ); the baselines have
    /// no τ (no behavior-cloning phase, τ = 0, λ = 1).
    pub fn schedule(&self, algo: DiscreteAlgo) -> crate::monitor::TauSchedule {
        use crate::monitor::TauSchedule;
        match algo {
            DiscreteAlgo::Continuation | DiscreteAlgo::Bc => TauSchedule {
                bc_updates: self.bc_updates,
                tau0: self.tau0,
                decay: self.tau_decay,
                every: self.tau_every,
            },
            DiscreteAlgo::Constant => TauSchedule {
                bc_updates: self.bc_updates,
                tau0: self.constant_tau,
                decay: 1.0,
                every: self.tau_every,
            },
            DiscreteAlgo::Bcq | DiscreteAlgo::Rem | DiscreteAlgo::Cql => TauSchedule {
                bc_updates: 0,
                tau0: 0.0,
                decay: 1.0,
                every: self.tau_every,
            },
        }
    }

    /// Checks every field; the error names the field and what it must be.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let bad = |m: String| Err(LearnerError::Config(m));
        if self.batch_size == 0 {
            return bad("batch_size must be positive".into());
        }
        if self.num_critics == 0 {
            return bad("num_critics must be at least 1".into());
        }
        if self.rem_heads == 0 {
            return bad("rem_heads must be at least 1".into());
        }
        if self.target_update_every == 0
            || self.tau_every == 0
            || self.checkpoint_every == 0
            || self.log_every == 0
        {
            return bad(
                "target_update_every, tau_every, checkpoint_every and log_every must be positive"
                    .into(),
            );
        }
        if self.max_abs_loss <= 0.0 || self.max_abs_loss.is_nan() {
            return bad(format!(
                "max_abs_loss must be positive, got {}",
                self.max_abs_loss
            ));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("lr must be positive, got {}", self.lr));
        }
        if !(self.adam_eps > 0.0 && self.adam_eps.is_finite()) {
            return bad(format!("adam_eps must be positive, got {}", self.adam_eps));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad(format!("gamma must be in [0, 1], got {}", self.gamma));
        }
        if !(self.tau_decay > 0.0 && self.tau_decay <= 1.0) {
            return bad(format!(
                "tau_decay must be in (0, 1], got {}",
                self.tau_decay
            ));
        }
        let non_negative = |x: f64| x >= 0.0 && x.is_finite();
        if !(non_negative(self.tau0) && non_negative(self.constant_tau)) {
            return bad("tau0 and constant_tau must be finite and non-negative".into());
        }
        if self.var_window == 0 || !(self.var_threshold > 0.0 && self.var_threshold.is_finite()) {
            return bad("var_window and var_threshold must be positive".into());
        }
        if !(0.0..1.0).contains(&self.bcq_threshold) {
            return bad(format!(
                "bcq_threshold must be in [0, 1) (a ratio to the most likely action), got {}",
                self.bcq_threshold
            ));
        }
        if !(self.cql_alpha >= 0.0 && self.cql_alpha.is_finite()) {
            return bad(format!(
                "cql_alpha must be non-negative, got {}",
                self.cql_alpha
            ));
        }
        if !(0.0..=1.0).contains(&self.eval_epsilon) {
            return bad(format!(
                "eval_epsilon must be in [0, 1], got {}",
                self.eval_epsilon
            ));
        }
        // J and the variance window belong to the continuation method's schedule.
        if self.algo.uses_tau() && self.bc_updates < self.var_window as u64 {
            return bad(format!(
                "bc_updates ({}) must be at least var_window ({}): the reference x is the mean \
                 of the last var_window updates of behavior cloning (C.2.8)",
                self.bc_updates, self.var_window
            ));
        }
        if !self.algo.is_baseline() && self.total_updates < self.bc_updates {
            return bad(format!(
                "total_updates ({}) must be at least bc_updates ({})",
                self.total_updates, self.bc_updates
            ));
        }
        Ok(())
    }
}
