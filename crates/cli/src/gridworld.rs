//! `anneal gridworld exact|batch`: the paper's grid-world experiments (Figures 1, 2, 5, 6).
//! Each command writes its PNGs into `--out`, prints its summary and keeps it in
//! `--out/summary.md`, in its own section, so that the two commands share one file.

use anneal_gridworld::batch::ActorStates;
use anneal_gridworld::exact::ExactConfig;
use anneal_gridworld::experiments::{self, BatchPlan, Report};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum GridworldCmd {
    /// Exact-gradient continuation vs. vanilla policy gradient (Figure 1).
    Exact {
        #[command(flatten)]
        common: Common,
        /// Seed of the random behavior policy β (normalised U[0, 1] draws per state).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Batch soft policy iteration under different τ (Figures 2, 5, 6); collects its data
    /// through the sim bridge (needs the project's Python: $ANNEAL_PYTHON or .venv).
    Batch {
        #[command(flatten)]
        common: Common,
        /// Seed of the data collection (the behavior policy's draws).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Where the actor is updated: the mini-batch states (Algorithm 1) or every state.
        #[arg(long, value_enum, default_value_t = ActorArg::Batch)]
        actor: ActorArg,
    },
}

#[derive(Args)]
pub struct Common {
    /// Folder for the figures and summary.md (created if missing).
    #[arg(long, default_value = "docs/gridworld")]
    out: PathBuf,
    /// A small, fast setting for smoke tests; its numbers mean little.
    #[arg(long)]
    quick: bool,
    /// Iterations per run (default: the paper's setting, 20000 exact / 1000 batch).
    #[arg(long)]
    iterations: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
pub enum ActorArg {
    Batch,
    All,
}

pub fn run(cmd: GridworldCmd) -> Result<()> {
    match cmd {
        GridworldCmd::Exact { common, seed } => {
            let mut cfg = ExactConfig {
                behavior_seed: seed,
                ..ExactConfig::default()
            };
            if common.quick {
                cfg.iterations = 400;
                cfg.learning_rates = vec![5.0, 0.5];
                cfg.robustness_seeds = vec![1];
                cfg.other_schedules = vec![(1.0, 0.1, 100)];
                cfg.robustness_iterations = 200;
            }
            if let Some(n) = common.iterations {
                check_iterations(n)?;
                cfg.iterations = n;
            }
            let (report, _) = experiments::exact(&cfg, &common.out)
                .context("the exact-gradient grid-world experiment failed")?;
            finish("exact", &common.out, &report)
        }
        GridworldCmd::Batch {
            common,
            seed,
            actor,
        } => {
            let mut plan = BatchPlan::default();
            let cfg = &mut plan.config;
            cfg.collect.seed = seed;
            cfg.actor_states = match actor {
                ActorArg::Batch => ActorStates::Batch,
                ActorArg::All => ActorStates::All,
            };
            if common.quick {
                cfg.collect.transitions = 2000;
                cfg.collect.envs = 4;
                cfg.iterations = 200;
                cfg.actor_lrs = vec![5.0, 0.5];
                cfg.seeds = vec![0, 1];
                cfg.snapshots = vec![50, 200];
                plan.extra_dataset_seeds = vec![seed + 1];
            }
            if let Some(n) = common.iterations {
                check_iterations(n)?;
                cfg.iterations = n;
                let keep: Vec<usize> = cfg.snapshots.iter().copied().filter(|&s| s < n).collect();
                cfg.snapshots = keep.into_iter().chain([n]).collect();
            }
            let (report, _) = experiments::batch_experiment(&plan, &common.out)
                .context("the batch grid-world experiment failed")?;
            finish("batch", &common.out, &report)
        }
    }
}

fn check_iterations(n: usize) -> Result<()> {
    if n == 0 {
        bail!("--iterations must be at least 1");
    }
    Ok(())
}

/// Prints the summary and the files, and stores the summary in its section of summary.md.
fn finish(which: &str, out: &Path, report: &Report) -> Result<()> {
    println!("{}", report.markdown);
    let path = out.join("summary.md");
    let old = match std::fs::read_to_string(&path) {
        Ok(s) => s,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let text = merge_section(&old, which, &report.markdown);
    std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    for f in &report.files {
        println!("wrote {}", f.display());
    }
    println!(
        "wrote {} ({which} section) in {:.1} s",
        path.display(),
        report.seconds
    );
    Ok(())
}

const HEADER: &str = "# Grid-world experiments: summary\n\n\
Written by `anneal gridworld exact --out DIR` and `anneal gridworld batch --out DIR`; each \
command replaces its own section.\n";

/// `old` with the section named `which` replaced by `body` (or appended when missing).
fn merge_section(old: &str, which: &str, body: &str) -> String {
    let begin = format!("<!-- begin {which} -->");
    let end = format!("<!-- end {which} -->");
    let section = format!("{begin}\n{}\n{end}", body.trim_end());
    let base = if old.trim().is_empty() {
        HEADER.to_string()
    } else {
        old.to_string()
    };
    match (base.find(&begin), base.find(&end)) {
        (Some(b), Some(e)) if e > b => {
            format!("{}{}{}", &base[..b], section, &base[e + end.len()..])
        }
        _ => {
            // The exact section goes before the batch one.
            let other = if which == "exact" {
                "<!-- begin batch -->"
            } else {
                ""
            };
            match (other.is_empty(), base.find(other)) {
                (false, Some(at)) => format!("{}{}\n\n{}", &base[..at], section, &base[at..]),
                _ => format!("{}\n{}\n", base.trim_end(), section),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::merge_section;

    #[test]
    fn sections_are_replaced_in_place_and_ordered() {
        let a = merge_section("", "batch", "B1");
        assert!(a.starts_with("# Grid-world") && a.contains("B1"));
        let b = merge_section(&a, "exact", "E1");
        assert!(b.find("E1").unwrap() < b.find("B1").unwrap(), "{b}");
        let c = merge_section(&b, "batch", "B2");
        assert!(
            c.contains("B2") && !c.contains("B1") && c.contains("E1"),
            "{c}"
        );
        assert_eq!(c.matches("<!-- begin batch -->").count(), 1);
    }
}
