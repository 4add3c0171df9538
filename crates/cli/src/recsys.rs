//! `anneal recsys info|simulate|behavior|table`: the recommender experiment (section 4.3,
//! Table 3) over a MovieLens directory the user names (ml-100k or ml-1m layout). Thin: the
//! work is in `anneal-recsys`; this is where errors get their context and the progress bar
//! lives.

use anneal_recsys::experiment::{self, Protocol, Row, TauDecay, Users};
use anneal_recsys::features::Feedback;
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
    #[command(flatten)]
    protocol: ProtocolArgs,
}

/// The protocol (the defaults are section 4.3 as we read it; see docs/results/recsys).
#[derive(Args)]
pub struct ProtocolArgs {
    /// held-out: validation and test users are not in the logged data nor in the behavior
    /// policies' ratings (the default, section 4.3); all-logged: every user is logged.
    #[arg(long, value_name = "held-out|all-logged")]
    users: Option<String>,
    /// bernoulli: logged feedback is drawn from the simulator's probability (the default);
    /// threshold: it is 1[p ≥ 0.5].
    #[arg(long, value_name = "bernoulli|threshold")]
    feedback: Option<String>,
    /// per-ml1m-epoch: τ decays by λ per ML-1M epoch's worth of data (the default); per-epoch:
    /// by λ per epoch of the data at hand.
    #[arg(long, value_name = "per-ml1m-epoch|per-epoch")]
    tau_decay: Option<String>,
    /// With held-out users: the fraction of users that is logged (0.5).
    #[arg(long)]
    logged_fraction: Option<f64>,
}

impl ProtocolArgs {
    fn apply(&self, cfg: &mut TableConfig) -> Result<()> {
        let p = &mut cfg.protocol;
        if let Some(u) = &self.users {
            p.users = Users::parse(u)
                .with_context(|| format!("--users {u}: expected held-out or all-logged"))?;
        }
        if let Some(f) = &self.feedback {
            p.feedback = Feedback::parse(f)
                .with_context(|| format!("--feedback {f}: expected bernoulli or threshold"))?;
        }
        if let Some(t) = &self.tau_decay {
            p.tau_decay = TauDecay::parse(t).with_context(|| {
                format!("--tau-decay {t}: expected per-ml1m-epoch or per-epoch")
            })?;
        }
        if let Some(f) = self.logged_fraction {
            cfg.logged_fraction = f;
        }
        cfg.validate()
            .map_err(|e| anyhow::anyhow!("bad table settings: {e}"))
    }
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
    /// Comma-separated rows of cross-entropy, ips, ours (all).
    #[arg(long)]
    rows: Option<String>,
    /// Run the grid under anneal's first protocol, each protocol change on its own and all
    /// of them (the protocol options are then ignored), and add the ablation table to the
    /// report; the main table is the all-changes one.
    #[arg(long)]
    ablation: bool,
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
            let mut cfg = TableConfig::paper();
            a.protocol.apply(&mut cfg)?;
            let ml = load(&a.data)?;
            let cat = Catalog::from_movielens(&ml);
            let (_, _, r) =
                experiment::simulate(&ml, &cat, &cfg.sim, cfg.protocol.feedback, a.seed);
            print_sim(&r);
            Ok(())
        }
        RecsysCmd::Behavior(a) => {
            let mut cfg = TableConfig::paper();
            a.protocol.apply(&mut cfg)?;
            let ml = load(&a.data)?;
            let cat = Catalog::from_movielens(&ml);
            let p = cfg.protocol;
            let (_, rewards, r) = experiment::simulate(&ml, &cat, &cfg.sim, p.feedback, a.seed);
            print_sim(&r);
            let split = experiment::split_users(
                cat.n_users(),
                p.users,
                cfg.logged_fraction,
                cfg.val_fraction,
                a.seed,
            )
            .map_err(|e| anyhow::anyhow!(e))?;
            let mut is_logged = vec![false; cat.n_users()];
            split
                .logged
                .iter()
                .for_each(|&u| is_logged[u as usize] = true);
            println!(
                "protocol: {}; users: {} logged, {} validation, {} test",
                p.label(),
                split.logged.len(),
                split.val.len(),
                split.test.len()
            );
            let all: Vec<u32> = (0..cat.n_users() as u32).collect();
            for (bi, &n) in cfg.behavior_ratings.iter().enumerate() {
                let (pol, lb, pos) =
                    experiment::behavior(&ml, &cat, &cfg.behavior, n, &is_logged, a.seed);
                let er = anneal_recsys::policy::expected_reward(&pol, &cat, &rewards, &all);
                let prec =
                    anneal_recsys::policy::precision_at_k(&pol, &cat, &rewards, &split.test, 10);
                print!(
                    "behavior from {n} ratings ({pos} positive): expected reward {er:.3}, \
                     test precision@10 {:.1} %;",
                    100.0 * prec
                );
                for &k in &cfg.per_user {
                    let d = experiment::logged_dataset(&lb, &rewards, k, &split.logged, a.seed, bi);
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
            let files = report::write_all(&r.report, &r.ablation, &out, &r.command, &r.machine)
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
                None => bail!("unknown row `{item}` in --rows (expected cross-entropy, ips, ours)"),
            }
        }
        cfg.rows = rows;
    }
    a.data.protocol.apply(&mut cfg)?;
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
    let (report, ablation) = if a.ablation {
        let entries = experiment::run_ablation(&ml, &cfg, &progress);
        bar.finish_and_clear();
        let entries = entries.map_err(|e| anyhow::anyhow!("bad table settings: {e}"))?;
        let main = entries
            .iter()
            .find(|e| e.protocol == Protocol::FAITHFUL)
            .map(|e| e.report.clone())
            .context("the ablation has no faithful protocol (a bug)")?;
        (main, entries)
    } else {
        let r = anneal_recsys::run_table(&ml, &cfg, &progress);
        bar.finish_and_clear();
        (
            r.map_err(|e| anyhow::anyhow!("bad table settings: {e}"))?,
            Vec::new(),
        )
    };
    let machine = report::machine();
    let files = report::write_all(&report, &ablation, &a.out, &command_line(), &machine)
        .with_context(|| format!("cannot write the report into {}", a.out.display()))?;
    println!(
        "{}",
        report::markdown(&report, &ablation, &command_line(), &machine)
    );
    for f in files {
        eprintln!("wrote {}", f.display());
    }
    Ok(())
}
