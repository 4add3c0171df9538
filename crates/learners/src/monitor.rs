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

/// The convergence gate of behavior cloning (`TrainConfig::bc_gate_*`): the mean of the
/// critics' mean Q over consecutive windows of `window` updates (updates `0..W`, `W..2W`, …);
/// cloning ends after the first window ending at or past `min` whose mean differs from the
/// previous window's by at most `tol` (relative), or after `max` updates. Its state travels in
/// checkpoints (`LoopState::gate`), so a resumed run decides the same J.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BcGate {
    pub min: u64,
    pub max: u64,
    pub window: u64,
    pub tol: f64,
    /// Σ mean Q over the current window so far.
    #[serde(with = "exact::plain")]
    sum: f64,
    /// The previous window's mean.
    #[serde(with = "exact::option")]
    prev: Option<f64>,
    /// The relative change at the last window's end.
    #[serde(with = "exact::option")]
    pub last_change: Option<f64>,
    /// J, once decided.
    pub decided: Option<u64>,
}

impl BcGate {
    pub fn new(min: u64, max: u64, window: u64, tol: f64) -> Self {
        BcGate {
            min,
            max,
            window: window.max(1),
            tol,
            sum: 0.0,
            prev: None,
            last_change: None,
            decided: None,
        }
    }

    /// Records the critics' mean Q of cloning update `update` (called after every update of
    /// cloning, in order); returns J when cloning ends after this update.
    pub fn record(&mut self, update: u64, q_mean: f64) -> Option<u64> {
        if self.decided.is_some() {
            return None;
        }
        let n = update + 1;
        self.sum += q_mean;
        if n.is_multiple_of(self.window) {
            let cur = self.sum / self.window as f64;
            self.sum = 0.0;
            if let Some(p) = self.prev {
                self.last_change = Some(((cur - p) / p.abs().max(f64::MIN_POSITIVE)).abs());
            }
            self.prev = Some(cur);
            if n >= self.min && self.last_change.is_some_and(|c| c <= self.tol) {
                self.decided = Some(n);
                return self.decided;
            }
        }
        if n >= self.max {
            self.decided = Some(n);
            return self.decided;
        }
        None
    }
}

/// f64 values stored as their bit patterns, so that a resumed run's monitor is bit-identical
/// (a decimal round trip through JSON is not guaranteed to be exact).
mod exact {
    pub mod plain {
        use serde::{Deserialize, Deserializer, Serialize, Serializer};
        pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
            v.to_bits().serialize(s)
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
            Ok(f64::from_bits(u64::deserialize(d)?))
        }
    }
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

#[cfg(test)]
mod tests {
    use super::BcGate;

    #[test]
    fn the_gate_ends_cloning_at_the_first_settled_window_past_its_minimum_or_at_its_cap() {
        // Mean Q rises by 10 % per window of 10 updates, then settles at 100.
        let q = |j: u64| {
            if j < 50 {
                50.0 * 1.1f64.powi((j / 10) as i32)
            } else {
                100.0
            }
        };
        let mut g = BcGate::new(30, 200, 10, 0.01);
        let j = (0..200).find_map(|j| g.record(j, q(j)));
        // Windows 5 (updates 50..60) and 6 differ by 0: J = 70 (window 5 vs 4 changed a lot).
        assert_eq!(j, Some(70));
        assert_eq!(g.decided, Some(70));
        assert_eq!(g.record(70, 1.0), None, "decided once");
        // Never settling: the cap.
        let mut g = BcGate::new(30, 95, 10, 0.01);
        assert_eq!((0..200).find_map(|j| g.record(j, j as f64)), Some(95));
        // Settled from the start, but not before the minimum.
        let mut g = BcGate::new(35, 95, 10, 0.01);
        assert_eq!((0..200).find_map(|j| g.record(j, 5.0)), Some(40));
        // Exact through a checkpoint's JSON.
        let mut g = BcGate::new(0, 1000, 7, 1e-9);
        for j in 0..10 {
            g.record(j, 0.1 * j as f64 + 1.0 / 3.0);
        }
        let back: BcGate = serde_json::from_str(&serde_json::to_string(&g).unwrap()).unwrap();
        assert_eq!(back, g);
    }
}
