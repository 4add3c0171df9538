//! # anneal-evaluators
//!
//! Batch evaluation of checkpoints through a pool of sidecars, and the comparison tables.
//!
//! Not for: training.
//!
//! Status: empty. The evaluators issue fills it; nothing here is usable yet.
