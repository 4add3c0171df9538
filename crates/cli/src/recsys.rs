//! `anneal recsys info|simulate|behavior|table`: the recommender experiment (section 4.3,
//! Table 3) over a MovieLens directory the user names (ml-100k or ml-1m layout). Thin: the
//! work is in `anneal-recsys`; this is where errors get their context and the progress bar
//! lives.

use anneal_recsys::experiment::{self, Row};
use anneal_recsys::{report, Catalog, MovieLens, Progress, TableConfig};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum RecsysCmd {
    /// Counts of a MovieLens directory (and whether it parses).
    Info(DataArg),
    /// Fit the simulator: held-out accuracy and AUC on a 90/10 split, then refit on all.
    Simulate(DataArg),
    /// Simulator, behavior policies (500 / 5,000 / 10,000 ratings) and the average reward of
    /// each logged dataset (5 and 10 recommendations per user).
    Behavior(DataArg),
    /// The whole Table 3 grid: behavior qualities × dataset sizes × methods, with learning
    /// curves; writes report.md, results.json, curves.csv and curves.png into --out.
    Table(TableArgs),
    /// Write report.md, results.json, curves.csv and curves.png again from a results.json of
    /// `table` (no training; the original command and machine are kept).
    Render {
        /// The results.json of an earlier `anneal recsys table`.
        #[arg(long)]
        results: PathBuf,
        /// Folder for the report (created if missing).
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Args)]
pub struct DataArg {
    /// A MovieLens directory: ml-100k (u.data, u.user, u.item) or ml-1m (ratings.dat,
    /// users.dat, movies.dat).
    #[arg(long)]
    data: PathBuf,
    /// Base seed (rating split, simulator, behavior policies, logged datasets, user split).
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
pub struct TableArgs {
    #[command(flatten)]
    data: DataArg,
    /// Folder for the report (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// The reduced preset (100 epochs, 3 seeds; ~10-15 min on 2 cores for ML-100K) instead
    /// of the paper's (400 epochs, 20 seeds).
    #[arg(long)]
    reduced: bool,
    /// Epochs per target run (overrides the preset).
    #[arg(long)]
    epochs: Option<usize>,
    /// Seeds per cell (overrides the preset).
    #[arg(long)]
    seeds: Option<usize>,
    /// Comma-separated rows of cross-entropy, ips, ours, ours-scaled (all).
    #[arg(long)]
    rows: Option<String>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

pub fn run(cmd: RecsysCmd) -> Result<()> {
    match cmd {
        RecsysCmd::Info(a) => {
            let ml = load(&a.data)?;
            println!(
                "{} at {}: {} users, {} movies, {} ratings ({:.1} % positive), {} occupations, {} genres",
                ml.layout,
                a.data.display(),
                ml.users.len(),
                ml.movies.len(),
                ml.ratings.len(),
                100.0 * ml.positive_rate(),
                ml.occupations.len(),
                ml.genres.len()
            );
            Ok(())
        }
        RecsysCmd::Simulate(a) => {
            let ml = load(&a.data)?;
            let cat = Catalog::from_movielens(&ml);
            let cfg = TableConfig::paper();
            let (_, _, r) = experiment::simulate(&ml, &cat, &cfg.sim, a.seed);
            print_sim(&r);
            Ok(())
        }
        RecsysCmd::Behavior(a) => {
            let ml = load(&a.data)?;
            let cat = Catalog::from_movielens(&ml);
            let cfg = TableConfig::paper();
            let (_, rewards, r) = experiment::simulate(&ml, &cat, &cfg.sim, a.seed);
            print_sim(&r);
            let (_, test) = experiment::split_users(cat.n_users(), cfg.val_fraction, a.seed);
            let all: Vec<u32> = (0..cat.n_users() as u32).collect();
            for (bi, &n) in cfg.behavior_ratings.iter().enumerate() {
                let (pol, lb, pos) = experiment::behavior(&ml, &cat, &cfg.behavior, n, a.seed);
                let er = anneal_recsys::policy::expected_reward(&pol, &cat, &rewards, &all);
                let p = anneal_recsys::policy::precision_at_k(&pol, &cat, &rewards, &test, 10);
                print!(
                    "behavior from {n} ratings ({pos} positive): expected reward {er:.3}, \
                     test precision@10 {:.1} %;",
                    100.0 * p
                );
                for &k in &cfg.per_user {
                    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(
                        anneal_recsys::mix_seed(a.seed, &[7, bi as u64, k as u64]),
                    );
                    let d = anneal_recsys::train::log_dataset(&lb, &rewards, k, &mut rng);
                    print!(
                        " {k}/user: {} samples, average reward {:.3};",
                        d.len(),
                        anneal_recsys::train::average_reward(&d)
                    );
                }
                println!();
            }
            Ok(())
        }
        RecsysCmd::Table(a) => table(a),
        RecsysCmd::Render { results, out } => {
            let r = match report::read_results(&results) {
                Ok(r) => r,
                Err(e) => bail!(e),
            };
            let files = report::write_all(&r.report, &out, &r.command, &r.machine)
                .with_context(|| format!("cannot write the report into {}", out.display()))?;
            for f in files {
                eprintln!("wrote {}", f.display());
            }
            Ok(())
        }
    }
}

fn load(dir: &Path) -> Result<MovieLens> {
    MovieLens::load(dir).with_context(|| format!("cannot load MovieLens from {}", dir.display()))
}

fn print_sim(r: &experiment::SimReport) {
    println!(
        "simulator: held-out accuracy {:.3}, AUC {:.3} ({} train / {} test ratings); refit on \
         all: accuracy {:.3}, AUC {:.3}; positive feedback for {:.1} % of all (user, movie) pairs",
        r.test_accuracy,
        r.test_auc,
        r.train_ratings,
        r.test_ratings,
        r.refit_accuracy,
        r.refit_auc,
        100.0 * r.pair_positive_rate
    );
}

fn command_line() -> String {
    let mut args: Vec<String> = std::env::args().collect();
    if let Some(first) = args.first_mut() {
        if let Some(name) = Path::new(first.as_str()).file_name() {
            *first = name.to_string_lossy().into_owned();
        }
    }
    args.iter()
        .map(|a| {
            if a.is_empty() || a.contains(char::is_whitespace) {
                format!("'{a}'")
            } else {
                a.clone()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn table(a: TableArgs) -> Result<()> {
    let mut cfg = if a.reduced {
        TableConfig::reduced()
    } else {
        TableConfig::paper()
    };
    cfg.seed = a.data.seed;
    if let Some(e) = a.epochs {
        cfg.train.epochs = e;
    }
    if let Some(s) = a.seeds {
        cfg.seeds = s;
    }
    if let Some(list) = &a.rows {
        let mut rows = Vec::new();
        for item in list.split(',').filter(|s| !s.trim().is_empty()) {
            match Row::parse(item) {
                Some(r) if !rows.contains(&r) => rows.push(r),
                Some(_) => {}
                None => bail!(
                    "unknown row `{item}` in --rows (expected cross-entropy, ips, ours, ours-scaled)"
                ),
            }
        }
        cfg.rows = rows;
    }
    if let Err(e) = cfg.validate() {
        bail!("bad table settings: {e}");
    }
    if let Some(t) = a.threads {
        if t == 0 {
            bail!("--threads must be at least 1");
        }
        anneal_recsys::set_threads(t).context("cannot set the number of worker threads")?;
    }
    let ml = load(&a.data.data)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;

    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg} [{bar:30}] {pos}/{len} epochs, {elapsed} elapsed, ETA {eta}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(500));
    let progress = |p: Progress| match p {
        Progress::Stage(s) => {
            bar.set_message(s.clone());
            if bar.is_hidden() {
                eprintln!("{s}");
            } else {
                bar.println(s);
            }
        }
        Progress::Training { epochs } => {
            bar.set_length(epochs);
            bar.set_message("training");
        }
        Progress::Epoch => bar.inc(1),
    };
    let report = anneal_recsys::run_table(&ml, &cfg, &progress);
    bar.finish_and_clear();
    let report = match report {
        Ok(r) => r,
        Err(e) => bail!("bad table settings: {e}"),
    };
    let machine = report::machine();
    let files = report::write_all(&report, &a.out, &command_line(), &machine)
        .with_context(|| format!("cannot write the report into {}", a.out.display()))?;
    println!("{}", report::markdown(&report, &command_line(), &machine));
    for f in files {
        eprintln!("wrote {}", f.display());
    }
    Ok(())
}
