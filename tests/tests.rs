//! anneal's integration tests: one binary (ripgrep's layout), one module per area, with real
//! sidecar processes, real MuJoCo and Atari environments, real files and the real `anneal`
//! binary. Crates' unit tests stay beside their code.
//!
//! Run one area with a filter: `cargo test --release --test integration learners::` (or
//! `cli::train`).

mod util;

/// sim-bridge: the shared-memory protocol against real sidecars (kill -9, stuck sidecars,
/// bad input); `tests/fixtures/` holds the test-only envs.
mod bridge;
/// anneal-datasets: collection, the file formats, frame datasets, Minari / D4RL interchange.
mod datasets {
    mod collect;
    mod format;
    mod frames;
    mod interchange;
}
/// anneal-evaluators: evaluating policies through the bridge.
mod evaluators;
/// anneal-gridworld: the grid world through the bridge.
mod gridworld;
/// anneal-learners: the continuation method and the baselines, continuous and discrete.
mod learners {
    mod bcq_bear;
    mod brac;
    mod continuation;
    mod cql;
    mod crr_abm;
    mod discrete;
    mod equality;
    mod structure;
}
/// anneal-recsys: the MovieLens loader, gradients and learning.
mod recsys {
    mod gradients;
    mod learning;
    mod loader;
}
/// anneal-atari: preprocessing and the DQN / collection pipeline.
mod atari {
    mod dqn;
    mod preprocess;
}
/// The `anneal` binary end to end.
mod cli {
    mod atari;
    mod commands;
    mod docs;
    mod expert_ppo;
    mod gridworld;
    mod reproduce;
    mod sweep;
    mod train;
}
