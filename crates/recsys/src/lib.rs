//! # anneal-recsys
//!
//! The paper's recommender experiment (section 4.3, appendix C.4, Table 3): MovieLens as a
//! contextual bandit. A user is a state, a movie an action, the reward is binary feedback.
//!
//! 1. [`simulator`]: a logistic factorisation model of "rating ≥ 4" from user features
//!    (gender, age bucket, occupation, id) and movie features (genres, id), checked on a 90/10
//!    split of the ratings and then refit on all of them. Its feedback `1[p ≥ 0.5]` for every
//!    (user, movie) pair is the environment ([`features::RewardTable`]).
//! 2. Behavior policies ([`train::train_behavior`]): softmax recommenders trained by
//!    cross-entropy on the positive pairs among 500, 5,000 and 10,000 random ratings, and the
//!    logged datasets `{s, a, r, β(a|s)}` they make: 5 or 10 movies per user drawn from β
//!    ([`train::log_dataset`]).
//! 3. Target policies of the same family ([`policy::SoftmaxPolicy`]) trained on a logged
//!    dataset by Cross-Entropy, IPS, or Ours = IPS − τ KL(π ‖ β) with τ decaying per epoch
//!    ([`objective`], [`train::train_target`]); the epoch with the best validation
//!    precision@10 is tested on held-out users.
//! 4. [`experiment`]: the whole Table 3 grid and its report ([`report`]).
//!
//! Forward and backward passes are written by hand (f32, sgemm for the three products of a
//! batch) and checked against finite differences in the tests. MovieLens is read from a
//! directory the user names ([`data`]); its licence forbids redistribution.

// Checks are written `!(x > 0.0)` on purpose, so that NaN is rejected too.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod data;
pub mod experiment;
pub mod features;
pub mod kernels;
pub mod objective;
pub mod policy;
pub mod report;
pub mod simulator;
pub mod train;

pub use data::{DataError, Layout, MovieLens};
pub use experiment::{run_table, Progress, Row, TableConfig, TableReport};
pub use features::{Catalog, RewardTable, SparseRows};
pub use objective::{Method, Sample};
pub use policy::SoftmaxPolicy;
pub use simulator::{SimConfig, Simulator};
pub use train::TrainConfig;

/// Writes `bytes` to `path` atomically: a temporary file in the same folder, synced, then
/// renamed over `path`.
pub fn atomic_write(path: &std::path::Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let tmp = temp_sibling(path, "");
    let r = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    r
}

/// `.NAME.tmp-PID` (+ `ext`) next to `path`.
pub(crate) fn temp_sibling(path: &std::path::Path, ext: &str) -> std::path::PathBuf {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    dir.join(format!(".{name}.tmp-{}{ext}", std::process::id()))
}

/// SplitMix64: independent seeds from (base seed, tags).
pub fn mix_seed(base: u64, tags: &[u64]) -> u64 {
    let mut x = base;
    for &t in tags {
        x = x.wrapping_add(0x9E37_79B9_7F4A_7C15).wrapping_add(t);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x = z ^ (z >> 31);
    }
    x
}

/// Sets the number of threads of rayon's global pool (the target runs of [`run_table`]); call
/// before any parallel work.
pub fn set_threads(n: usize) -> Result<(), rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
}
