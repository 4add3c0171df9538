//! The Atari side (section 4.2, appendix C.3): discrete actions, image observations.
//!
//! [`cnn`] (the Nature-DQN network every Atari learner uses), [`config`] (`DiscreteConfig`,
//! the paper's and the official codes' defaults), [`losses`] (every loss and target as a pure
//! tensor function), [`nets`] (the networks, `Shared`, the `DiscreteAlgorithm` trait), one
//! module per algorithm ([`policy`]: the continuation method, Constant and BC; [`bcq`],
//! [`rem`], [`cql`]), [`learner`] (`DiscreteLearner`: what callers hold, one update at a
//! time, greedy acting, save / load).
pub mod bcq;
pub mod cnn;
pub mod config;
pub mod cql;
pub mod learner;
pub mod losses;
pub mod nets;
pub mod policy;
pub mod rem;

pub use config::{DiscreteAlgo, DiscreteConfig};
pub use learner::{DiscreteLearner, DiscreteStats};
