//! `anneal gridworld exact|batch`: the paper's grid-world experiments.

use anyhow::{bail, Result};
use clap::Subcommand;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum GridworldCmd {
    /// Exact-gradient continuation vs. vanilla policy gradient (Figure 1).
    Exact {
        #[arg(long, default_value = "docs/gridworld")]
        out: PathBuf,
    },
    /// Batch soft policy iteration under different τ (Figures 2, 5, 6).
    Batch {
        #[arg(long, default_value = "docs/gridworld")]
        out: PathBuf,
    },
}

pub fn run(cmd: GridworldCmd) -> Result<()> {
    match cmd {
        GridworldCmd::Exact { .. } | GridworldCmd::Batch { .. } => {
            bail!("anneal gridworld is not implemented yet (issue 6)")
        }
    }
}
