//! # anneal-atari
//!
//! The Atari domain (section 4.2, appendix C.3) on top of the bridge, the datasets and the
//! learners: the preprocessed env of the sidecar ([`env`]), the online DQN that makes the
//! behavior data ([`dqn`]), C.3's collection ([`collect`]), the offline training loop of the
//! discrete learners ([`run`]) and the evaluation of discrete policies ([`eval`]).

pub mod collect;
pub mod dqn;
pub mod env;
pub mod run;
