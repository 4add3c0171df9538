//! Sweeps beyond one run: a grid of experiments (datasets × methods × seeds, with their
//! evaluation and tables) defined once in a TOML file ([`spec::Sweep`]), expanded into a plan
//! of stages with their inputs, outputs and dependencies ([`plan::Plan`]), and run by an
//! executor: the local one here ([`exec::run_local`], N stages at a time) or Ray
//! (`python-sim`'s `anneal_sim.sweep_ray`, each stage a Ray task). Both run every stage through
//! the same [`exec::run_stage`] (as `anneal sweep stage FILE ID` on a Ray node), which reuses
//! finished outputs and resumes killed runs, so the same sweep file gives the same table
//! whichever executor ran it.

pub mod exec;
pub mod plan;
pub mod spec;

pub use plan::{Action, Plan, Stage};
pub use spec::Sweep;
