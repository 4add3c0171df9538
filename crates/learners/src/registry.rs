//! The one place that maps an [`Algo`] to its implementation: the learner a run trains
//! ([`build`]), the policy a checkpoint acts with ([`acting_policy`]), how many actions per
//! state one update evaluates ([`samples_per_state`], for the memory check before anything is
//! built), a run's column name in tables ([`column_name`]) and why a run's final policy is its
//! answer ([`final_answer`]).

use crate::abm::Abm;
use crate::algorithm::Algorithm;
use crate::bcq::{Bcq, BcqPolicy};
use crate::bear::Bear;
use crate::brac::Brac;
use crate::config::{Algo, TrainConfig};
use crate::continuation::Continuation;
use crate::cql::Cql;
use crate::crr::Crr;
use crate::models::PolicyExport;
use crate::parts::Ctx;
use crate::LearnerError;
use burn::prelude::Device;
use std::path::Path;

/// The learner of `algo` for data of `obs_dim × act_dim`, its networks drawn from `seed`, on
/// the plain `device` (autodiff is added inside). On a fused `backend`, the critics of the
/// algorithms in [`has_fused_critics`] run on the fused CPU engine (`crate::fused`, its
/// sgemm pinned on `fused-pinned`); the other algorithms run on burn's autodiff either way.
pub fn build(
    cfg: &TrainConfig,
    algo: Algo,
    obs_dim: usize,
    act_dim: usize,
    seed: u64,
    device: &Device,
    backend: crate::Backend,
) -> Box<dyn Algorithm> {
    let mut ctx = Ctx::new(cfg, obs_dim, act_dim, device);
    ctx.kernels = backend.kernels();
    let fused = backend.fused();
    match algo {
        Algo::Continuation | Algo::Constant | Algo::Bc => {
            Box::new(Continuation::new(ctx, algo, seed, fused))
        }
        Algo::Cql => Box::new(Cql::new(ctx, seed, fused)),
        Algo::Bcq => Box::new(Bcq::new(ctx, seed, fused)),
        Algo::Bear => Box::new(Bear::new(ctx, seed, fused)),
        Algo::Crr => Box::new(Crr::new(ctx, seed, fused)),
        Algo::Abm => Box::new(Abm::new(ctx, seed, fused)),
        Algo::Brac => Box::new(Brac::new(ctx, seed, fused)),
    }
}

/// Whether `algo`'s critics run on the fused CPU engine with the `fused` backend: the
/// continuation family's (not BC, which has none) and every baseline's.
pub fn has_fused_critics(algo: Algo) -> bool {
    !matches!(algo, Algo::Bc)
}

/// What a checkpoint acts with in evaluation: π's Gaussian (every algorithm but BCQ), or
/// BCQ's argmax over perturbed samples of its VAE.
pub enum ActingPolicy {
    Gaussian(PolicyExport),
    Bcq(Box<BcqPolicy>),
}

/// The policy of the checkpoint `dir` of a run of `algo` (checked against its SHA256SUMS).
pub fn acting_policy(
    algo: Algo,
    dir: &Path,
    cfg: &TrainConfig,
    obs_dim: usize,
    act_dim: usize,
) -> Result<ActingPolicy, LearnerError> {
    Ok(match algo {
        Algo::Bcq => ActingPolicy::Bcq(Box::new(BcqPolicy::load(dir, cfg, obs_dim, act_dim)?)),
        Algo::Continuation
        | Algo::Constant
        | Algo::Bc
        | Algo::Cql
        | Algo::Bear
        | Algo::Crr
        | Algo::Abm
        | Algo::Brac => {
            ActingPolicy::Gaussian(crate::checkpoint::load_policy(dir, cfg, obs_dim, act_dim)?)
        }
    })
}

/// Whether `algo` acts through a Gaussian policy network (π): BCQ does not.
pub fn has_policy_network(algo: Algo) -> bool {
    algo != Algo::Bcq
}

/// How many actions per state one update of `algo` evaluates the critics at (1 + the
/// samples it draws): the memory estimate's factor.
pub fn samples_per_state(cfg: &TrainConfig, algo: Algo) -> u128 {
    match algo {
        Algo::Cql => 1 + 3 * cfg.cql.samples as u128,
        Algo::Bcq => 1 + cfg.bcq.samples as u128,
        Algo::Bear => 1 + cfg.bear.mmd_samples.max(cfg.bear.samples) as u128,
        Algo::Crr => 1 + cfg.crr.samples as u128,
        Algo::Abm => 1 + cfg.abm.samples as u128,
        Algo::Brac => 1 + cfg.brac.kl_samples as u128,
        Algo::Continuation | Algo::Constant | Algo::Bc => 1,
    }
}

/// A run's column name in the comparison tables: the config's `label` when it has one, else
/// the algorithm, with τ for the constant baseline and the searched hyper-parameter for the
/// others.
pub fn column_name(cfg: &TrainConfig, algo: Algo) -> String {
    use crate::config::{BracVariant, CqlVariant};
    if let Some(l) = &cfg.label {
        return l.clone();
    }
    match algo {
        Algo::Continuation => "Ours (continuation)".into(),
        Algo::Constant => format!("Constant τ={}", cfg.constant_tau),
        Algo::Bc => "BC".into(),
        Algo::Cql => match cfg.cql.variant {
            CqlVariant::H => format!("CQL(H) α={}", cfg.cql.alpha),
            CqlVariant::Rho => format!("CQL(ρ) threshold={}", cfg.cql.lagrange_threshold),
        },
        Algo::Bcq => format!("BCQ Φ={}", cfg.bcq.phi),
        Algo::Bear => format!("BEAR ε={}", cfg.bear.epsilon),
        Algo::Crr => format!("CRR β={}", cfg.crr.beta),
        Algo::Abm => format!("ABM ε={}", cfg.abm.epsilon),
        Algo::Brac => match cfg.brac.variant {
            BracVariant::Fixed => format!("BRAC α={}", cfg.brac.alpha),
            BracVariant::Adaptive => format!("BRAC ε={}", cfg.brac.epsilon),
        },
    }
}

/// Why the final policy is the answer of a run of `algo` that has no stopping rule (every
/// algorithm but the continuation method, whose answer is the rule's).
pub fn final_answer(algo: Algo) -> String {
    match algo {
        Algo::Continuation => "the stopping rule did not fire: the final policy".into(),
        Algo::Constant => "constant τ: the final policy is the answer (the stopping rule is the continuation method's)".into(),
        Algo::Bc => "behavior cloning: the final policy".into(),
        Algo::Cql | Algo::Bcq | Algo::Bear | Algo::Crr | Algo::Abm | Algo::Brac => format!(
            "{}: the final policy (the paper reports the baselines' final policies)",
            algo.name().to_uppercase()
        ),
    }
}
