//! # anneal-datasets
//!
//! Logged transitions for batch RL: the in-memory dataset (structure of arrays), the
//! versioned on-disk format, mini-batch sampling, and D4RL / Minari interchange.
//!
//! Not for: collecting data (that is Rust code driving `sim-bridge`) or learning.
//!
//! Status: empty. The datasets issue fills it; nothing here is usable yet.
