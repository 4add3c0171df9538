//! The τ schedule (Algorithm 1, lines 12–15; C.2.8) and the uncertainty monitor with its
//! stopping rule (section 3.3; C.2.8).
//!
//! Updates are numbered from 0. Updates `0..J` are behavior cloning (τ = ∞ for the actor).
//! Update `j ≥ J` uses `τ = τ0 λ^⌊(j − J) / I⌋`; stage `m = ⌊(j − J) / I⌋` starts at
//! `J + m I`. A checkpoint is written before the first update of every stage, so the
//! checkpoint at the start of stage `m` holds the policy trained with the previous τ (stage 0's
//! holds the behavior-cloned policy).

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Where an update is in the schedule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    /// Behavior cloning: the actor minimises KL(π ‖ β) alone (τ → ∞).
    BehaviorCloning,
    /// KL-regularised soft policy iteration with weight `tau`, in stage `stage`.
    Regularised { tau: f64, stage: u64 },
}

/// The schedule of τ. `decay = 1` gives the "Constant" baseline (C.2.6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TauSchedule {
    pub bc_updates: u64,
    pub tau0: f64,
    pub decay: f64,
    pub every: u64,
}

impl TauSchedule {
    pub fn phase(&self, update: u64) -> Phase {
        if update < self.bc_updates {
            return Phase::BehaviorCloning;
        }
        let stage = (update - self.bc_updates) / self.every;
        Phase::Regularised {
            tau: self.tau0 * self.decay.powi(stage as i32),
            stage,
        }
    }

    /// True when `update` is the first update of a stage (τ changes before it runs).
    pub fn is_stage_start(&self, update: u64) -> bool {
        update >= self.bc_updates && (update - self.bc_updates).is_multiple_of(self.every)
    }

    /// The first update of stage `stage`.
    pub fn stage_start(&self, stage: u64) -> u64 {
        self.bc_updates + stage * self.every
    }
}

/// What the stopping rule decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StopDecision {
    /// The update after which y / x first exceeded the threshold.
    pub triggered_at: u64,
    /// The τ in force then, and its stage.
    pub tau: f64,
    pub stage: u64,
    /// y / x at that update.
    pub ratio: f64,
    /// The checkpoint chosen: the one written at the start of the current stage, i.e. the
    /// policy trained with the previous τ (or the behavior-cloned one in stage 0).
    pub selected_update: u64,
}

/// var(Q^π) monitor: a moving average over the last `window` updates; the reference x is the
/// average over the last `window` updates of behavior cloning (C.2.8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VarianceMonitor {
    pub window: usize,
    pub threshold: f64,
    #[serde(with = "exact::deque")]
    recent: VecDeque<f64>,
    /// x, set at the end of behavior cloning.
    #[serde(with = "exact::option")]
    pub reference: Option<f64>,
    pub decision: Option<StopDecision>,
}

impl VarianceMonitor {
    pub fn new(window: usize, threshold: f64) -> Self {
        VarianceMonitor {
            window,
            threshold,
            recent: VecDeque::with_capacity(window + 1),
            reference: None,
            decision: None,
        }
    }

    /// The moving average over the last `window` values (fewer at the start).
    pub fn average(&self) -> f64 {
        if self.recent.is_empty() {
            return f64::NAN;
        }
        // Re-summed rather than kept as a running sum, so no drift over a million updates.
        self.recent.iter().sum::<f64>() / self.recent.len() as f64
    }

    /// y / x, once x is known.
    pub fn ratio(&self) -> Option<f64> {
        self.reference.map(|x| self.average() / x)
    }

    /// Records var(Q^π) of update `update` run in `phase`. Called after every update. Returns
    /// the decision when this update makes the rule fire (only once per run).
    pub fn record(
        &mut self,
        update: u64,
        phase: Phase,
        schedule: &TauSchedule,
        var_q: f64,
    ) -> Option<StopDecision> {
        self.recent.push_back(var_q);
        if self.recent.len() > self.window {
            self.recent.pop_front();
        }
        match phase {
            Phase::BehaviorCloning => {
                if update + 1 == schedule.bc_updates {
                    // x = (1/1000) Σ_{i=J-1000}^{J-1} var(Q^{π_i})
                    self.reference = Some(self.average());
                }
                None
            }
            Phase::Regularised { tau, stage } => {
                if self.decision.is_some() {
                    return None;
                }
                let ratio = self.ratio()?;
                if ratio > self.threshold {
                    let d = StopDecision {
                        triggered_at: update,
                        tau,
                        stage,
                        ratio,
                        selected_update: schedule.stage_start(stage),
                    };
                    self.decision = Some(d.clone());
                    return Some(d);
                }
                None
            }
        }
    }
}

/// f64 values stored as their bit patterns, so that a resumed run's monitor is bit-identical
/// (a decimal round trip through JSON is not guaranteed to be exact).
mod exact {
    pub mod deque {
        use serde::{Deserialize, Deserializer, Serialize, Serializer};
        use std::collections::VecDeque;
        pub fn serialize<S: Serializer>(v: &VecDeque<f64>, s: S) -> Result<S::Ok, S::Error> {
            v.iter()
                .map(|x| x.to_bits())
                .collect::<Vec<u64>>()
                .serialize(s)
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<VecDeque<f64>, D::Error> {
            Ok(Vec::<u64>::deserialize(d)?
                .into_iter()
                .map(f64::from_bits)
                .collect())
        }
    }
    pub mod option {
        use serde::{Deserialize, Deserializer, Serialize, Serializer};
        pub fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
            v.map(f64::to_bits).serialize(s)
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
            Ok(Option::<u64>::deserialize(d)?.map(f64::from_bits))
        }
    }
}
