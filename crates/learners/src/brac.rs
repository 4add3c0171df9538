//! (being written)

use crate::algo::{Learner, Noise, UpdateStats};
use crate::config::TrainConfig;
use anneal_datasets::sample::Batch;

/// How many extra standard normals one update draws.
pub fn noise_len(_cfg: &TrainConfig, _batch: usize, _act_dim: usize) -> usize {
    0
}

impl Learner {
    pub(crate) fn update_brac(&mut self, _j: u64, _batch: &Batch, _noise: &Noise) -> UpdateStats {
        unimplemented!("brac is not built yet")
    }
}
