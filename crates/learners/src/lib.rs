//! # anneal-learners
//!
//! The learners, in burn: the continuation method (Algorithm 1 of the paper, soft policy
//! iteration with a KL penalty toward the behavior policy whose weight τ is relaxed step by
//! step, with an ensemble of critics for the stopping rule) and its baselines.
//!
//! Not for: environments or evaluation rollouts.
//!
//! Status: empty. The learners issue fills it; nothing here is usable yet.
