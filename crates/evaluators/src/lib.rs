//! # anneal-evaluators
//!
//! Batch evaluation of policies through a pool of sidecars: many episodes of one policy,
//! spread over all envs of all workers, each episode seeded from (evaluation seed, episode
//! index) so that the result does not depend on how many workers or envs run it.
//!
//! [`runs`] evaluates a run directory's checkpoints (and π during training) with it;
//! [`report`] compares evaluated runs (the tables, the statistics of [`stats`], the curves).
//!
//! Not for: training, or choosing which checkpoint is a run's answer (that is the run's
//! `selection.json`).
//!
//! A sidecar that dies mid-evaluation fails the evaluation with the bridge's error (naming the
//! worker and its last stderr lines); a partial average is never reported.

pub mod atari;
pub mod behavior;
pub mod report;
pub mod runs;
pub mod stats;
pub mod table;

use anneal_datasets::collect::episode_seed;
use anneal_datasets::policy::LinearPolicy;
use anneal_datasets::rollout::{run_episodes_batched, summarize};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use sim_bridge::VecEnv;

pub use anneal_datasets::DatasetError as EvalError;

/// A Gaussian policy evaluated in batches: mean and log-std for `rows` observations.
pub trait GaussianPolicy {
    fn mean_log_std(&mut self, obs: &[f32], rows: usize, mean: &mut [f32], log_std: &mut [f32]);
}

/// `N(W s + b, σ² I)`: the experts and the behavior mixtures of section 4.1.
pub struct LinearGaussian {
    pub policy: LinearPolicy,
    pub log_std: f32,
}

impl GaussianPolicy for LinearGaussian {
    fn mean_log_std(&mut self, obs: &[f32], rows: usize, mean: &mut [f32], log_std: &mut [f32]) {
        let (od, ad) = (self.policy.obs_dim, self.policy.act_dim);
        for r in 0..rows {
            self.policy
                .mean_into(&obs[r * od..(r + 1) * od], &mut mean[r * ad..(r + 1) * ad]);
        }
        log_std[..rows * ad].fill(self.log_std);
    }
}

/// How to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct EvalConfig {
    pub episodes: usize,
    pub seed: u64,
    /// Act with the mean action (true) or sample from the policy (false).
    pub deterministic: bool,
}

/// Published D4RL reference returns (random, expert) used for normalised scores
/// (Fu et al. 2020; the same values d3rlpy and CORL use).
pub fn d4rl_reference(env_id: &str) -> Option<(f64, f64)> {
    let base = env_id.split("-v").next().unwrap_or(env_id);
    match base {
        "Hopper" => Some((-20.272305, 3234.3)),
        "HalfCheetah" => Some((-280.178953, 12135.0)),
        "Walker2d" => Some((1.629008, 4592.3)),
        _ => None,
    }
}

/// Results of one evaluation.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EvalReport {
    pub env_id: String,
    pub episodes: usize,
    pub seed: u64,
    pub deterministic: bool,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub mean_length: f64,
    /// D4RL-normalised mean and std (100 × (R − random) / (expert − random)).
    pub normalized: Option<(f64, f64)>,
}

/// Seeds of episode `i`'s reset and of its action noise.
fn seeds(seed: u64, i: u64) -> (u64, u64) {
    (
        episode_seed(seed, i),
        episode_seed(seed ^ 0x0005_EED0_FAC7, i),
    )
}

/// Evaluates `policy` for `cfg.episodes` episodes through `pool`.
pub fn evaluate(
    pool: &mut VecEnv,
    policy: &mut dyn GaussianPolicy,
    cfg: &EvalConfig,
) -> Result<EvalReport, EvalError> {
    if cfg.episodes == 0 {
        return Err(EvalError::Config("episodes must be at least 1".into()));
    }
    let n_envs = pool.num_envs();
    let ad = pool.spec().action.len();
    let reset_seeds: Vec<u64> = (0..cfg.episodes as u64)
        .map(|i| seeds(cfg.seed, i).0)
        .collect();
    let mut noise: Vec<Option<(usize, rand::rngs::StdRng)>> = (0..n_envs).map(|_| None).collect();
    let (mut mean, mut log_std) = (vec![0.0f32; n_envs * ad], vec![0.0f32; n_envs * ad]);
    let stats = run_episodes_batched(
        pool,
        cfg.episodes,
        Some(&reset_seeds),
        |episodes, obs, out| {
            policy.mean_log_std(obs, episodes.len(), &mut mean, &mut log_std);
            for (g, ep) in episodes.iter().enumerate() {
                let Some(ep) = *ep else { continue };
                let a = &mut out[g * ad..(g + 1) * ad];
                a.copy_from_slice(&mean[g * ad..(g + 1) * ad]);
                if cfg.deterministic {
                    continue;
                }
                // Each episode draws its noise from its own stream, whichever env runs it.
                if noise[g].as_ref().map(|n| n.0) != Some(ep) {
                    noise[g] = Some((
                        ep,
                        rand::rngs::StdRng::seed_from_u64(seeds(cfg.seed, ep as u64).1),
                    ));
                }
                let rng = &mut noise[g].as_mut().expect("just set").1;
                for (j, x) in a.iter_mut().enumerate() {
                    let e: f64 = StandardNormal.sample(rng);
                    *x += (log_std[g * ad + j] as f64).exp() as f32 * e as f32;
                }
            }
        },
    )?;
    let returns: Vec<f64> = stats.iter().map(|s| s.ret).collect();
    let lengths: Vec<usize> = stats.iter().map(|s| s.len).collect();
    let (m, sd, min, max) = summarize(&returns);
    let env_id = pool.spec().env_id.clone();
    let normalized = d4rl_reference(&env_id).map(|(lo, hi)| {
        let scale = 100.0 / (hi - lo);
        ((m - lo) * scale, sd * scale)
    });
    Ok(EvalReport {
        env_id,
        episodes: cfg.episodes,
        seed: cfg.seed,
        deterministic: cfg.deterministic,
        mean_length: lengths.iter().sum::<usize>() as f64 / lengths.len() as f64,
        returns,
        lengths,
        mean: m,
        std: sd,
        min,
        max,
        normalized,
    })
}
