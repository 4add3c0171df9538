//! # anneal-gridworld
//!
//! The paper's 9 × 9 grid world (appendix C.1) and the experiments it is used for:
//!
//! - [`model`]: the exact tabular MDP (transitions, rewards, start state), exact soft policy
//!   evaluation, value iteration, policy iteration, visitation.
//! - [`exact`]: exact-gradient vanilla policy gradient against the continuation method on the
//!   KL-regularised objective (Section 3.1, Figure 1).
//! - [`batch`]: soft policy iteration on a fixed dataset collected through the sim bridge, under
//!   constant τ and under continuation, with an ensemble of K tabular critics (Sections 3.2–3.3,
//!   appendix C.1 and D.1, Figures 2, 5, 6).
//! - [`experiments`]: drivers that run them, draw the figures and write the summary tables.
//!
//! What it is for: checking the paper's claims where everything can be computed exactly, and
//! giving the learners a ground truth to test against. What it is not for: the function-
//! approximation learners of MuJoCo and Atari (`anneal-learners`), or general tabular RL.

// Checks are written `!(x > 0.0)` on purpose, so that NaN is rejected too; and index loops
// over s and a read like the paper's sums.
#![allow(
    clippy::neg_cmp_op_on_partial_ord,
    clippy::nonminimal_bool,
    clippy::needless_range_loop
)]

pub mod batch;
pub mod exact;
pub mod experiments;
mod figures;
mod linalg;
pub mod model;

pub use model::{Action, GridWorld, Layout, Policy};

/// Errors of the grid-world experiments.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    #[error("{0}")]
    Input(String),
    #[error("the grid-world env through the sim bridge: {0}")]
    Bridge(#[from] sim_bridge::BridgeError),
    #[error("the env `{env}` does not behave like the tabular model: {msg}")]
    Mismatch { env: String, msg: String },
    #[error(transparent)]
    Plot(#[from] anneal_plot::PlotError),
    #[error("cannot write {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl GridError {
    pub(crate) fn input(msg: impl Into<String>) -> Self {
        GridError::Input(msg.into())
    }
}

/// Maps `f` over `items` on up to `available_parallelism` threads, keeping the order.
pub(crate) fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(items.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut out: Vec<Option<R>> = (0..items.len()).map(|_| None).collect();
    let slots = std::sync::Mutex::new(&mut out);
    std::thread::scope(|sc| {
        for _ in 0..threads {
            sc.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= items.len() {
                    break;
                }
                let r = f(&items[i]);
                slots.lock().unwrap()[i] = Some(r);
            });
        }
    });
    out.into_iter()
        .map(|r| r.expect("every item was mapped"))
        .collect()
}
