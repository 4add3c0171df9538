//! Mini-batch sampling without per-batch allocation, episode-wise train / validation splits,
//! and the summary statistics of `anneal dataset info`.

use crate::format::Dataset;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

/// A mini-batch, allocated once and refilled by [`Sampler::sample_into`].
#[derive(Debug, Clone)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub rewards: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1.0 where the episode terminated (no bootstrap), else 0.0. Truncation is not
    /// terminal: offline RL bootstraps through time limits.
    pub terminal: Vec<f32>,
    /// Row indices of the sampled transitions.
    pub index: Vec<u32>,
}

impl Batch {
    pub fn new(size: usize, obs_dim: usize, act_dim: usize) -> Self {
        Batch {
            size,
            obs: vec![0.0; size * obs_dim],
            actions: vec![0.0; size * act_dim],
            rewards: vec![0.0; size],
            next_obs: vec![0.0; size * obs_dim],
            terminal: vec![0.0; size],
            index: vec![0; size],
        }
    }
}

/// Draws uniform mini-batches (with replacement) from a set of rows.
pub struct Sampler {
    rng: rand::rngs::StdRng,
    rows: Vec<u32>,
}

impl Sampler {
    /// Samples from all rows of `ds`.
    pub fn new(ds: &Dataset, seed: u64) -> Self {
        Self::over(0..ds.len() as u32, seed)
    }
    /// Samples from the given rows (e.g. a training split).
    pub fn over(rows: impl IntoIterator<Item = u32>, seed: u64) -> Self {
        Sampler {
            rng: rand::rngs::StdRng::seed_from_u64(seed),
            rows: rows.into_iter().collect(),
        }
    }
    /// Fills `batch` with `batch.size` transitions; allocates nothing.
    pub fn sample_into(&mut self, ds: &Dataset, batch: &mut Batch) {
        assert!(!self.rows.is_empty(), "sampling from an empty set of rows");
        let (od, ad) = (ds.obs_dim, ds.act_dim);
        for k in 0..batch.size {
            let i = self.rows[self.rng.random_range(0..self.rows.len())] as usize;
            batch.index[k] = i as u32;
            batch.obs[k * od..(k + 1) * od].copy_from_slice(&ds.obs[i * od..(i + 1) * od]);
            batch.next_obs[k * od..(k + 1) * od]
                .copy_from_slice(&ds.next_obs[i * od..(i + 1) * od]);
            batch.actions[k * ad..(k + 1) * ad].copy_from_slice(&ds.actions[i * ad..(i + 1) * ad]);
            batch.rewards[k] = ds.rewards[i] as f32;
            batch.terminal[k] = if ds.terminated[i] { 1.0 } else { 0.0 };
        }
    }
}

/// Splits the rows by episode: a `val_fraction` of the episodes (chosen with `seed`) go to
/// validation, so no episode is split across the two. Returns (train rows, validation rows).
pub fn split_by_episode(ds: &Dataset, val_fraction: f64, seed: u64) -> (Vec<u32>, Vec<u32>) {
    let mut eps: Vec<usize> = (0..ds.episodes.len()).collect();
    eps.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed));
    let n_val = ((ds.episodes.len() as f64) * val_fraction).round() as usize;
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (k, &e) in eps.iter().enumerate() {
        let ep = &ds.episodes[e];
        let rows = ep.start as u32..(ep.start + ep.len as u64) as u32;
        if k < n_val {
            val.extend(rows);
        } else {
            train.extend(rows);
        }
    }
    train.sort_unstable();
    val.sort_unstable();
    (train, val)
}

/// Return statistics over the complete episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct ReturnStats {
    pub episodes: usize,
    pub incomplete: usize,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub mean_length: f64,
    /// Fraction of complete episodes whose return exceeds mean + 1σ (appendix F).
    pub frac_above_1sigma: f64,
    pub terminations: usize,
    /// Truncations by the env (time limits), not counting the flags that end the episodes
    /// cut off by the end of collection.
    pub truncations: usize,
}

pub fn return_stats(ds: &Dataset) -> ReturnStats {
    episode_return_stats(
        ds.episodes
            .iter()
            .map(|e| (e.ret, e.start, e.len, e.complete)),
        &ds.terminated,
        &ds.truncated,
    )
}

/// [`ReturnStats`] of episodes given as (return, first row, length, complete), over the
/// complete ones, with the dataset's end flags; shared by both dataset kinds.
pub(crate) fn episode_return_stats(
    episodes: impl Iterator<Item = (f64, u64, u32, bool)>,
    terminated: &[bool],
    truncated: &[bool],
) -> ReturnStats {
    let all: Vec<(f64, u64, u32, bool)> = episodes.collect();
    let complete: Vec<(f64, u32)> = all.iter().filter(|e| e.3).map(|e| (e.0, e.2)).collect();
    let cut_flags = all
        .iter()
        .filter(|e| !e.3 && e.2 > 0 && truncated[(e.1 + e.2 as u64 - 1) as usize])
        .count();
    let rets: Vec<f64> = complete.iter().map(|e| e.0).collect();
    let (mean, std, min, max) = crate::rollout::summarize(&rets);
    ReturnStats {
        episodes: complete.len(),
        incomplete: all.len() - complete.len(),
        mean,
        std,
        min,
        max,
        mean_length: complete.iter().map(|e| e.1 as f64).sum::<f64>()
            / complete.len().max(1) as f64,
        frac_above_1sigma: crate::rollout::share_above_1sigma(&rets, mean, std),
        terminations: terminated.iter().filter(|&&t| t).count(),
        truncations: truncated.iter().filter(|&&t| t).count() - cut_flags,
    }
}
