//! `anneal collect` and `anneal dataset info`.

use anneal_datasets::collect::{collect, CollectConfig};
use anneal_datasets::interchange;
use anneal_datasets::policy::ExpertFile;
use anneal_datasets::sample::return_stats;
use anneal_datasets::Dataset;
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use sim_bridge::{PoolConfig, VecEnv};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args)]
pub struct CollectArgs {
    #[arg(long)]
    pub env: String,
    /// Weight α of the untrained θ_0 in β = N(((1−α)θ_opt + αθ_0)ᵀs, σ²I).
    #[arg(long)]
    pub alpha: f64,
    /// Transitions to store.
    #[arg(long)]
    pub samples: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Expert file (default assets/experts/ENV.json).
    #[arg(long)]
    pub expert: Option<PathBuf>,
    /// σ² of β's noise (the paper's 0.5).
    #[arg(long, default_value_t = 0.5)]
    pub action_variance: f64,
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    #[arg(long, default_value_t = 4)]
    pub envs_per_worker: usize,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Subcommand)]
pub enum DatasetCmd {
    /// Sizes, return distribution and the fraction of trajectories above mean + 1σ.
    Info { file: PathBuf },
    /// Import a D4RL-layout HDF5 file or a local Minari dataset directory.
    Import {
        /// A D4RL-layout HDF5 file (observations, actions, rewards, terminals, timeouts,
        /// optional next_observations).
        #[arg(long, conflicts_with = "minari", required_unless_present = "minari")]
        d4rl: Option<PathBuf>,
        /// A local Minari dataset directory (with data/main_data.hdf5 and metadata.json).
        #[arg(long)]
        minari: Option<PathBuf>,
        /// The env id, when the file does not say it.
        #[arg(long)]
        env: Option<String>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Export a dataset as a Minari dataset that `minari.load_dataset(ID)` opens.
    ExportMinari {
        file: PathBuf,
        #[arg(long)]
        dataset_id: String,
        /// Minari's datasets root (MINARI_DATASETS_PATH); default: Minari's own.
        #[arg(long)]
        root: Option<PathBuf>,
    },
}

pub fn run_collect(a: CollectArgs) -> Result<()> {
    let expert_path = a
        .expert
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("assets/experts/{}.json", a.env)));
    let expert = ExpertFile::load(&expert_path).with_context(|| {
        format!(
            "loading the expert for {} (train one with `anneal expert train`)",
            a.env
        )
    })?;
    if expert.env_id != a.env {
        bail!(
            "{} is an expert for {}, not {}",
            expert_path.display(),
            expert.env_id,
            a.env
        );
    }
    let cfg = CollectConfig {
        alpha: a.alpha,
        samples: a.samples,
        seed: a.seed,
        action_variance: a.action_variance,
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    let mut pool = VecEnv::start(
        PoolConfig::new(&a.env)
            .workers(a.workers)
            .envs_per_worker(a.envs_per_worker)
            .seed(a.seed),
    )
    .with_context(|| format!("starting sidecars for {}", a.env))?;
    let bar = crate::progress::bar(
        a.samples as u64,
        "transitions",
        "collect {msg} [{elapsed_precise}] {bar:30} {pos}/{len} transitions ({per_sec}, eta {eta})",
        false,
    );
    bar.set_message(format!("{} α={}", a.env, a.alpha));
    let t0 = Instant::now();
    let ds = collect(&cfg, &expert, &mut pool, |n| bar.set_position(n as u64))?;
    bar.finish();
    let secs = t0.elapsed().as_secs_f64();
    pool.close().context("closing the sidecars")?;
    ds.save(&a.out)?;
    let st = return_stats(&ds);
    println!(
        "collected {} transitions of {} in {secs:.1} s ({:.0} transitions/s): {} complete episodes, \
         return {:.1} ± {:.1}\nwrote {}",
        ds.len(),
        a.env,
        ds.len() as f64 / secs,
        st.episodes,
        st.mean,
        st.std,
        a.out.display()
    );
    Ok(())
}

pub fn run_dataset(cmd: DatasetCmd) -> Result<()> {
    match cmd {
        DatasetCmd::Info { file } => info(&file),
        DatasetCmd::Import {
            d4rl,
            minari,
            env,
            out,
        } => {
            let command = std::env::args().collect::<Vec<_>>().join(" ");
            let mut ds = match (d4rl, minari) {
                (Some(f), _) => interchange::import_d4rl(&f, env.as_deref(), &command)?,
                (None, Some(d)) => interchange::import_minari(&d, &command)?,
                (None, None) => bail!("give --d4rl FILE or --minari DIR"),
            };
            if let Some(e) = env {
                ds.meta.env_id = e;
            }
            ds.check_finite()?;
            ds.save(&out)?;
            let st = return_stats(&ds);
            println!(
                "imported {} transitions, {} complete episodes ({} terminations, {} truncations) of {}\nwrote {}",
                ds.len(),
                st.episodes,
                st.terminations,
                st.truncations,
                ds.meta.env_id,
                out.display()
            );
            Ok(())
        }
        DatasetCmd::ExportMinari {
            file,
            dataset_id,
            root,
        } => {
            let ds = Dataset::load(&file)?;
            interchange::export_minari(&ds, &dataset_id, root.as_deref())?;
            println!(
                "exported {} transitions as Minari dataset {dataset_id}",
                ds.len()
            );
            Ok(())
        }
    }
}

fn info(file: &std::path::Path) -> Result<()> {
    let t0 = Instant::now();
    let ds = Dataset::load(file)?;
    let load_s = t0.elapsed().as_secs_f64();
    let m = &ds.meta;
    let st = return_stats(&ds);
    println!(
        "file:          {} (loaded and checked in {:.3} s)",
        file.display(),
        load_s
    );
    println!("env:           {}", m.env_id);
    println!("source:        {}", m.source);
    if let Some(a) = m.alpha {
        println!("alpha:         {a}");
    }
    if let Some(s) = m.seed {
        println!("seed:          {s}");
    }
    println!("transitions:   {}", ds.len());
    println!("observation:   {:?} f32", m.obs_shape);
    let lo = m.act_low.iter().cloned().fold(f64::INFINITY, f64::min);
    let hi = m.act_high.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    println!("action:        {:?} f32, bounds [{lo}, {hi}]", m.act_shape);
    println!(
        "episodes:      {} complete, {} cut off at the end; {} terminations, {} truncations",
        st.episodes, st.incomplete, st.terminations, st.truncations
    );
    println!(
        "return:        {:.1} ± {:.1} (min {:.1}, max {:.1}), mean length {:.1}",
        st.mean, st.std, st.min, st.max, st.mean_length
    );
    println!(
        "above mean+1σ: {:.1} % of complete episodes (appendix F: > 10 % lets the method improve)",
        100.0 * st.frac_above_1sigma
    );
    for (k, v) in &m.policy_hashes {
        println!("policy hash:   {k} {v}");
    }
    println!("made by:       {} (anneal {})", m.command, m.anneal_version);
    // A text histogram of episode returns.
    let rets: Vec<f64> = ds
        .episodes
        .iter()
        .filter(|e| e.complete)
        .map(|e| e.ret)
        .collect();
    if rets.len() >= 2 && st.max > st.min {
        let bins = 10;
        let mut counts = vec![0usize; bins];
        for r in &rets {
            let k = (((r - st.min) / (st.max - st.min)) * bins as f64) as usize;
            counts[k.min(bins - 1)] += 1;
        }
        let top = *counts.iter().max().unwrap();
        println!("return histogram:");
        for (k, c) in counts.iter().enumerate() {
            let lo = st.min + (st.max - st.min) * k as f64 / bins as f64;
            println!(
                "  {lo:>9.1} | {:<40} {c}",
                "#".repeat((c * 40).div_ceil(top.max(1)))
            );
        }
    }
    ds.check_finite()?;
    Ok(())
}
