//! The Atari side (section 4.2, appendix C.3): discrete actions, image observations.
//!
//! [`cnn`] (the Nature-DQN network every Atari learner uses), [`config`] (`DiscreteConfig`,
//! the paper's and the official codes' defaults), [`losses`] (every loss and target as a pure
//! tensor function), [`learner`] (`DiscreteLearner`: the continuation method, Constant, BC,
//! discrete BCQ, REM and CQL, one update at a time, save / load).
pub mod cnn;
pub mod config;
pub mod learner;
pub mod losses;

pub use config::{DiscreteAlgo, DiscreteConfig};
pub use learner::{DiscreteLearner, DiscreteStats};
