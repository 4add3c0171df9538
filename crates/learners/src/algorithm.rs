//! The [`Algorithm`] trait: what the training loop (`crate::run`), the benchmarks and the
//! tests need from a learner, and nothing of how it learns. One struct per algorithm
//! implements it: `crate::continuation::Continuation` (Algorithm 1 and its baselines Constant
//! and BC), `crate::cql::Cql`, `crate::bcq::Bcq`, `crate::bear::Bear`, `crate::crr::Crr`,
//! `crate::abm::Abm` and `crate::brac::Brac`. `crate::registry` is the one place that maps an
//! [`Algo`] to its struct.
//!
//! Also here: the random numbers of one update ([`Noise`]), what one update measured
//! ([`UpdateStats`]) and the numbers of a learner's state for same-numbers checks
//! ([`Content`]).

use crate::config::Algo;
use crate::models::PolicyExport;
use crate::monitor::{Phase, TauSchedule};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::path::Path;

/// One learner of the continuous domain (MuJoCo): its networks, optimisers and learned
/// scalars, one update at a time, and its checkpoint files.
pub trait Algorithm {
    /// Which algorithm this is.
    fn algo(&self) -> Algo;

    /// The random numbers one update draws, sized for this algorithm (`Noise::fill` fills
    /// them from (seed, update), so a resumed run draws the same).
    fn noise(&self) -> Noise;

    /// One update `j` on `batch` with `noise`.
    fn update(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats;

    /// The schedule of the run: for the continuation family the τ stages of Algorithm 1
    /// (cloning, then τ0 λ^m every I updates); for a baseline only its warm-up (its
    /// `bc_updates`; τ is not used).
    fn schedule(&self) -> &TauSchedule;

    /// [`Algorithm::schedule`], for the cloning gate that moves J.
    fn schedule_mut(&mut self) -> &mut TauSchedule;

    /// Whether the run has τ stages: τ-change checkpoints, the variance monitor and its
    /// stopping rule, forks from the end of cloning.
    fn has_tau(&self) -> bool {
        self.algo().uses_tau()
    }

    /// The `phase` column of `metrics.csv` for an update in `phase` of the schedule.
    fn phase_name(&self, phase: Phase) -> String;

    /// Writes every network, optimiser state and learned scalar into the checkpoint
    /// directory `dir` (the loop adds its own `state.json` and `manifest.json`).
    fn save(&self, dir: &Path) -> Result<(), LearnerError>;

    /// Reads what [`Algorithm::save`] wrote (a missing file is an error that names it).
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError>;

    /// The files of [`Algorithm::save`] that every checkpoint keeps: what acting needs
    /// (`crate::registry::acting_policy`). The others are training state, pruned from every
    /// checkpoint but the newest and the end of cloning.
    fn acting_files(&self) -> &'static [&'static str];

    /// π as plain numbers, for algorithms that act through a Gaussian policy network (BCQ has
    /// none: `None`).
    fn actor(&self) -> Option<PolicyExport>;

    /// β_ψ as plain numbers.
    fn behavior(&self) -> PolicyExport;

    /// Every float of every network (in the algorithm's fixed order) and its learned scalars:
    /// what the same-numbers tests hash.
    fn content(&self) -> Content;
}

/// A learner's state as numbers: the floats of its networks in a fixed order, then its
/// learned scalars by name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Content {
    pub floats: Vec<f32>,
    pub scalars: Vec<(&'static str, f64)>,
}

/// What one update measured (means over the batch).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct UpdateStats {
    /// −log β_ψ(a|s).
    pub bc_loss: f64,
    /// Σ_k mean (Q_k(s,a) − y)².
    pub critic_loss: f64,
    /// The actor's loss (its meaning depends on the algorithm and the phase).
    pub actor_loss: f64,
    /// mean_k Q_k(s, a~π).
    pub q_mean: f64,
    /// KL(π(·|s) ‖ β(·|s)).
    pub kl: f64,
    /// var(Q^π): batch mean of var_k Q_k(s, a~π) (population variance over the K critics).
    pub var_q: f64,
}

/// The standard-normal draws of one update: ε for a ~ π(·|s) and ε' for a' ~ π(·|s').
/// Drawn from a generator seeded by (seed, update), so a resumed run draws the same numbers.
pub struct Noise {
    pub eps: Vec<f32>,
    pub eps_next: Vec<f32>,
    /// Further draws an algorithm needs (CQL: uniform actions in [−1, 1] first, then
    /// standard normals); empty for the others. [`Algorithm::noise`] sizes it.
    pub extra: Vec<f32>,
    /// How many of `extra` are uniform.
    pub extra_uniform: usize,
}

impl Noise {
    pub fn new(batch: usize, act_dim: usize) -> Self {
        Noise {
            eps: vec![0.0; batch * act_dim],
            eps_next: vec![0.0; batch * act_dim],
            extra: Vec::new(),
            extra_uniform: 0,
        }
    }

    /// [`Noise::new`] with `normals` extra standard normals.
    pub fn with_extra(batch: usize, act_dim: usize, normals: usize) -> Self {
        Noise {
            extra: vec![0.0; normals],
            ..Noise::new(batch, act_dim)
        }
    }

    pub fn fill(&mut self, seed: u64, update: u64) {
        let mixed = seed ^ update.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut rng = rand::rngs::StdRng::seed_from_u64(mixed);
        for x in self.eps.iter_mut().chain(self.eps_next.iter_mut()) {
            *x = StandardNormal.sample(&mut rng);
        }
        // After ε and ε', so those do not depend on whether extra draws are made.
        let u = self.extra_uniform;
        for (i, x) in self.extra.iter_mut().enumerate() {
            *x = if i < u {
                rand::Rng::random_range(&mut rng, -1.0f32..1.0)
            } else {
                StandardNormal.sample(&mut rng)
            };
        }
    }
}

/// The `phase` column of a baseline: `ALGO-warmup` during its warm-up (CQL's actor by
/// maximum likelihood, BEAR's actor on the MMD alone, BRAC's behavior model alone), then its
/// name.
pub fn baseline_phase(algo: Algo, phase: Phase) -> String {
    match phase {
        Phase::BehaviorCloning => format!("{algo}-warmup"),
        Phase::Regularised { .. } => algo.to_string(),
    }
}

/// A baseline's schedule: no τ, only a warm-up of `warmup` updates.
pub fn warmup_schedule(warmup: u64, every: u64) -> TauSchedule {
    TauSchedule {
        bc_updates: warmup,
        tau0: 0.0,
        decay: 1.0,
        every,
    }
}
