//! `anneal compare`: one table of methods × datasets from evaluated runs, with statistics and
//! curves (`anneal_evaluators::report`).

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct CompareArgs {
    /// Run directories (each evaluated with `anneal eval --run`).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Also write the table as markdown.
    #[arg(long)]
    pub markdown: Option<PathBuf>,
    /// Also draw learning curves like the paper's Figure 3 into this directory, one PNG per
    /// dataset: each method's return at every evaluated checkpoint, mean ± std over seeds,
    /// with gray vertical lines where the stopping rule took the continuation method's policy;
    /// the IQM intervals (`DATASET-iqm.png`); and, for runs with several τ stages, KL(π‖β),
    /// mean Q and y/x against τ (`DATASET-tau.png`, each stage's mean, mean ± std over seeds).
    #[arg(long)]
    pub curves: Option<PathBuf>,
    /// Keep each family's best hyper-parameter per dataset, as the paper's grid search did
    /// (C.2: "a grid search of their algorithm-specific hyper-parameters for each game and
    /// each dataset"): one column per family (Constant, CQL(H), CQL(ρ), BCQ, BEAR, CRR, ABM,
    /// BRAC), the chosen value beside each cell. The curves then show the chosen runs only.
    #[arg(long)]
    pub best: bool,
}

pub fn run(a: CompareArgs) -> Result<()> {
    anneal_evaluators::report::compare(
        &anneal_evaluators::report::CompareArgs {
            runs: &a.runs,
            markdown: a.markdown.as_deref(),
            curves: a.curves.as_deref(),
            best: a.best,
        },
        &mut |l| println!("{l}"),
    )
}
