//! The Table 3 grid: simulator → behavior policies → logged datasets → target policies by
//! each method and seed, then the test precision@10 of each run's best validation epoch.
//!
//! Fixed by the base seed: the 90/10 rating split, the simulator, the random ratings each
//! behavior policy learns from, the behavior policies, the logged datasets and the split of
//! the users. A seed index varies a target run's initialisation and batch order; the three
//! methods share them (paired runs).
//!
//! The [`Protocol`] says how close to section 4.3 the grid is: whether test and validation
//! users are held out of the logged data and of every training ([`Users`]), whether feedback
//! is `1[p ≥ 0.5]` or drawn from `p` ([`Feedback`]), and whether τ decays per epoch or per
//! ML-1M epoch's worth of data ([`TauDecay`]). [`run_ablation`] runs anneal's first protocol,
//! each change on its own and all of them, so that a report can say which change moves the
//! ordering of the methods.

use crate::data::MovieLens;
use crate::features::{Catalog, Feedback, RewardTable};
use crate::objective::{Method, Sample};
use crate::policy::{expected_reward, list_precision, precision_at_k, top_k, SoftmaxPolicy};
use crate::simulator::{Labelled, SimConfig, Simulator};
use crate::train::{self, Eval, RunResult, TrainConfig};
use crate::{mix_seed, Layout};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// One row of the table: a training method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Row {
    #[serde(rename = "cross-entropy")]
    CrossEntropy,
    #[serde(rename = "ips")]
    Ips,
    /// IPS − τ KL with τ decaying by the protocol's [`TauDecay`].
    #[serde(rename = "ours")]
    Ours,
}

impl Row {
    pub const ALL: [Row; 3] = [Row::CrossEntropy, Row::Ips, Row::Ours];
    pub fn method(self) -> Method {
        match self {
            Row::CrossEntropy => Method::CrossEntropy,
            Row::Ips => Method::Ips,
            Row::Ours => Method::Ours,
        }
    }
    pub fn label(self) -> &'static str {
        self.method().name()
    }
    pub fn key(self) -> &'static str {
        self.method().key()
    }
    pub fn parse(s: &str) -> Option<Row> {
        Method::parse(s).map(|m| match m {
            Method::CrossEntropy => Row::CrossEntropy,
            Method::Ips => Row::Ips,
            Method::Ours => Row::Ours,
        })
    }
}

/// Users of MovieLens-1M (the paper's data set).
pub const ML1M_USERS: usize = 6040;

/// Who is in the logged data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Users {
    /// Every user is logged; the validation / test split only decides who picks the epoch and
    /// who is scored (anneal's first protocol; appendix C.4's "6040 users" read literally).
    #[serde(rename = "all-logged")]
    AllLogged,
    /// Validation and test users are held out of the logged data and of the behavior
    /// policies' ratings (section 4.3: "a held-out test set of users").
    #[serde(rename = "held-out")]
    HeldOut,
}

impl Users {
    pub fn key(self) -> &'static str {
        match self {
            Users::AllLogged => "all-logged",
            Users::HeldOut => "held-out",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "all-logged" | "all" => Some(Users::AllLogged),
            "held-out" | "heldout" => Some(Users::HeldOut),
            _ => None,
        }
    }
}

/// How Ours' τ decays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum TauDecay {
    /// `τ = τ0 λ^epoch`, whatever an epoch holds.
    #[serde(rename = "per-epoch")]
    PerEpoch,
    /// λ per ML-1M epoch's worth of data (6,040 users × the logged movies per user): in epoch
    /// `e` of a dataset of `n` samples, `τ = τ0 λ^(e·n / (6040·per_user))`. On ML-1M with every
    /// user logged this is `PerEpoch`, the paper's schedule; on smaller data τ falls at the
    /// paper's rate per update.
    #[serde(rename = "per-ml1m-epoch")]
    PerMl1mEpoch,
}

impl TauDecay {
    pub fn key(self) -> &'static str {
        match self {
            TauDecay::PerEpoch => "per-epoch",
            TauDecay::PerMl1mEpoch => "per-ml1m-epoch",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "per-epoch" | "epoch" => Some(TauDecay::PerEpoch),
            "per-ml1m-epoch" | "per-samples" | "samples" => Some(TauDecay::PerMl1mEpoch),
            _ => None,
        }
    }
    /// λ per epoch of a dataset of `samples` samples logged at `per_user` per user.
    pub fn per_epoch(self, lambda: f32, samples: usize, per_user: usize) -> f32 {
        match self {
            TauDecay::PerEpoch => lambda,
            TauDecay::PerMl1mEpoch => {
                let worth = (ML1M_USERS * per_user.max(1)) as f64;
                (lambda as f64).powf(samples as f64 / worth) as f32
            }
        }
    }
}

/// How close to section 4.3 the grid is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Protocol {
    pub users: Users,
    pub feedback: Feedback,
    pub tau_decay: TauDecay,
}

impl Protocol {
    /// anneal's first protocol (docs/results/recsys before issue 24): every user logged,
    /// feedback `1[p ≥ 0.5]`, λ per epoch.
    pub const FIRST: Protocol = Protocol {
        users: Users::AllLogged,
        feedback: Feedback::Threshold,
        tau_decay: TauDecay::PerEpoch,
    };
    /// Section 4.3 as we read it: held-out users, feedback drawn from the simulator's
    /// probability, τ decaying at the paper's rate per update.
    pub const FAITHFUL: Protocol = Protocol {
        users: Users::HeldOut,
        feedback: Feedback::Bernoulli,
        tau_decay: TauDecay::PerMl1mEpoch,
    };
    fn first() -> Self {
        Self::FIRST
    }
    /// What differs from [`Protocol::FIRST`], in words.
    pub fn label(&self) -> String {
        let mut parts = Vec::new();
        if self.users != Users::AllLogged {
            parts.push("held-out users");
        }
        if self.feedback != Feedback::Threshold {
            parts.push("Bernoulli feedback");
        }
        if self.tau_decay != TauDecay::PerEpoch {
            parts.push("τ per ML-1M epoch of data");
        }
        match parts.len() {
            0 => "first protocol".into(),
            3 => "faithful (all three)".into(),
            _ => format!("+ {}", parts.join(", ")),
        }
    }
    /// The ablation: the first protocol, each change on its own, and all three.
    pub fn ablation() -> Vec<Protocol> {
        let f = Self::FIRST;
        vec![
            f,
            Protocol {
                users: Users::HeldOut,
                ..f
            },
            Protocol {
                feedback: Feedback::Bernoulli,
                ..f
            },
            Protocol {
                tau_decay: TauDecay::PerMl1mEpoch,
                ..f
            },
            Self::FAITHFUL,
        ]
    }
}

fn default_logged_fraction() -> f64 {
    0.5
}

/// Everything the grid needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableConfig {
    /// Base seed of everything fixed across seed indices (see the module docs).
    pub seed: u64,
    pub sim: SimConfig,
    /// How behavior policies are trained (cross-entropy on positive ratings).
    pub behavior: TrainConfig,
    /// Random ratings each behavior policy learns from (its positive ones).
    pub behavior_ratings: Vec<usize>,
    /// Recommendations logged per user.
    pub per_user: Vec<usize>,
    /// The table's rows.
    pub rows: Vec<Row>,
    /// How target policies are trained.
    pub train: TrainConfig,
    /// Seed indices 0..seeds of the target runs.
    pub seeds: usize,
    /// Fraction of the scored users for validation (the paper: 2000 of 6040); the rest are
    /// test users.
    pub val_fraction: f64,
    /// How close to section 4.3 (results from before it existed read as the first protocol).
    #[serde(default = "Protocol::first")]
    pub protocol: Protocol,
    /// With held-out users: the fraction of users whose data is logged; the others are split
    /// into validation and test users by `val_fraction`.
    #[serde(default = "default_logged_fraction")]
    pub logged_fraction: f64,
}

impl TableConfig {
    /// Appendix C.4: 400 epochs, 20 runs.
    pub fn paper() -> Self {
        TableConfig {
            seed: 0,
            sim: SimConfig::default(),
            // 50 epochs: enough for three distinct qualities from 500 / 5,000 / 10,000 ratings
            // (fewer leave β near uniform, many more make all three alike).
            behavior: TrainConfig {
                epochs: 50,
                ..TrainConfig::default()
            },
            behavior_ratings: vec![500, 5000, 10000],
            per_user: vec![5, 10],
            rows: Row::ALL.to_vec(),
            train: TrainConfig::default(),
            seeds: 20,
            val_fraction: 2000.0 / 6040.0,
            protocol: Protocol::FAITHFUL,
            logged_fraction: default_logged_fraction(),
        }
    }
    /// The paper's grid at a budget of ~10-15 minutes on 2 cores: 100 epochs instead of 400
    /// and 3 seeds instead of 20.
    pub fn reduced() -> Self {
        let mut c = Self::paper();
        c.train.epochs = 100;
        c.seeds = 3;
        c
    }
    pub fn validate(&self) -> Result<(), String> {
        let t = &self.train;
        if t.epochs == 0 || t.batch == 0 || t.dim == 0 || t.top_k == 0 {
            return Err("epochs, batch, dim and top_k must be at least 1".into());
        }
        if !(t.lr > 0.0) || !(self.behavior.lr > 0.0) || !(self.sim.lr > 0.0) {
            return Err("learning rates must be positive".into());
        }
        if self.seeds == 0 {
            return Err("seeds must be at least 1".into());
        }
        if self.behavior_ratings.is_empty() || self.per_user.is_empty() || self.rows.is_empty() {
            return Err("behavior_ratings, per_user and rows must not be empty".into());
        }
        if self.per_user.contains(&0) || self.behavior_ratings.contains(&0) {
            return Err("per_user and behavior_ratings must be at least 1".into());
        }
        if !(self.val_fraction > 0.0 && self.val_fraction < 1.0) {
            return Err("val_fraction must be in (0, 1)".into());
        }
        if !(self.logged_fraction > 0.0 && self.logged_fraction < 1.0) {
            return Err("logged_fraction must be in (0, 1)".into());
        }
        Ok(())
    }
}

/// What the grid reports while it runs.
#[derive(Debug, Clone)]
pub enum Progress {
    /// A new stage (a short description).
    Stage(String),
    /// Target training starts: this many epochs in all.
    Training { epochs: u64 },
    /// One target epoch done.
    Epoch,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimReport {
    pub train_ratings: usize,
    pub test_ratings: usize,
    /// On the held-out 10 % of ratings, fitted on the other 90 %.
    pub test_accuracy: f64,
    pub test_auc: f64,
    /// The refit on all ratings, on all ratings.
    pub refit_accuracy: f64,
    pub refit_auc: f64,
    /// Fraction of positive ratings.
    pub rating_positive_rate: f64,
    /// Fraction of all (user, movie) pairs with positive simulator feedback: the reward of a
    /// uniformly random recommender.
    pub pair_positive_rate: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BehaviorReport {
    pub ratings: usize,
    pub positives: usize,
    /// `mean_u Σ_a β(a|u) r(u, a)` over all users.
    pub expected_reward: f64,
    /// Top-10 of β on the test users (a reference row: β is not trained on D).
    pub test_precision: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetReport {
    /// Index into `behaviors`.
    pub behavior: usize,
    pub per_user: usize,
    pub samples: usize,
    pub average_reward: f64,
    /// Precision@k on the test users of the `k` movies with the most positive feedback in
    /// this dataset, recommended to everyone (a non-personalised reference row).
    #[serde(default)]
    pub popular_test_precision: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellReport {
    /// Index into `datasets`.
    pub dataset: usize,
    pub row: Row,
    /// λ per epoch it was trained with (Ours).
    pub decay: f32,
    /// Copied from an earlier protocol of an ablation with the same data (the τ schedule
    /// changes only Ours): the runs are those, to the last digit.
    #[serde(default)]
    pub reused: bool,
    /// One per seed index.
    pub runs: Vec<RunResult>,
    pub test_mean: f64,
    pub test_std: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableReport {
    pub layout: Layout,
    pub data_dir: String,
    pub users: usize,
    pub movies: usize,
    pub ratings: usize,
    /// Users whose data is logged (all of them unless the protocol holds users out).
    #[serde(default)]
    pub logged_users: usize,
    pub val_users: usize,
    pub test_users: usize,
    pub config: TableConfig,
    pub simulator: SimReport,
    pub behaviors: Vec<BehaviorReport>,
    pub datasets: Vec<DatasetReport>,
    pub cells: Vec<CellReport>,
    pub threads: usize,
    pub wall_s: f64,
}

impl TableReport {
    pub fn cell(&self, dataset: usize, row: Row) -> Option<&CellReport> {
        self.cells
            .iter()
            .find(|c| c.dataset == dataset && c.row == row)
    }
}

/// The simulator of step 1 and its report: fit on 90 % of the ratings, scored on the other
/// 10 %, then refit on all; returns the refit model's reward table under `feedback`.
pub fn simulate(
    ml: &MovieLens,
    cat: &Catalog,
    cfg: &SimConfig,
    feedback: Feedback,
    seed: u64,
) -> (Simulator, RewardTable, SimReport) {
    let mut all: Vec<Labelled> = ml.ratings.iter().map(Labelled::from).collect();
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, &[1]));
    all.shuffle(&mut rng);
    let n_test = all.len() / 10;
    let (test, train_part) = all.split_at(n_test);
    let held = Simulator::fit(cat, train_part, cfg, mix_seed(seed, &[2]));
    let (test_accuracy, test_auc) = held.evaluate(cat, test);
    let sim = Simulator::fit(cat, &all, cfg, mix_seed(seed, &[3]));
    let (refit_accuracy, refit_auc) = sim.evaluate(cat, &all);
    let table = sim.reward_table(cat, feedback);
    let report = SimReport {
        train_ratings: train_part.len(),
        test_ratings: test.len(),
        test_accuracy,
        test_auc,
        refit_accuracy,
        refit_auc,
        rating_positive_rate: ml.positive_rate(),
        pair_positive_rate: table.positive_rate(),
    };
    (sim, table, report)
}

/// Who is logged, who picks the epoch, who is scored; each list in increasing user order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UserSplit {
    pub logged: Vec<u32>,
    pub val: Vec<u32>,
    pub test: Vec<u32>,
}

/// The users split by a fixed shuffle. With [`Users::AllLogged`] everyone is logged and the
/// shuffle splits validation from test users by `val_fraction`; with [`Users::HeldOut`] its
/// first `logged_fraction` are logged and the rest are split by `val_fraction`, so no scored
/// user is in the data.
pub fn split_users(
    n_users: usize,
    users: Users,
    logged_fraction: f64,
    val_fraction: f64,
    seed: u64,
) -> Result<UserSplit, String> {
    let mut order: Vec<u32> = (0..n_users as u32).collect();
    order.shuffle(&mut StdRng::seed_from_u64(mix_seed(seed, &[4])));
    let (logged, scored) = match users {
        Users::AllLogged => ((0..n_users as u32).collect(), order),
        Users::HeldOut => {
            let n_logged = (n_users as f64 * logged_fraction).round() as usize;
            if n_logged == 0 || n_users - n_logged.min(n_users) < 2 {
                return Err(format!(
                    "{n_users} users cannot be split into logged ({:.0} %), validation and test \
                     users",
                    100.0 * logged_fraction
                ));
            }
            let scored = order.split_off(n_logged);
            (order, scored)
        }
    };
    let n = scored.len();
    if n < 2 {
        return Err(format!(
            "{n} scored users: need at least one validation and one test user"
        ));
    }
    let n_val = ((n as f64 * val_fraction).round() as usize).clamp(1, n - 1);
    let (val, test) = scored.split_at(n_val);
    let sorted = |v: &[u32]| {
        let mut v = v.to_vec();
        v.sort_unstable();
        v
    };
    Ok(UserSplit {
        logged: sorted(&logged),
        val: sorted(val),
        test: sorted(test),
    })
}

/// A behavior policy trained on the positive pairs among `n` ratings drawn without
/// replacement from the ratings of `logged` users (all of them when there are fewer), and
/// `log β` over all users. `logged[u]` says whether user `u`'s ratings may be used.
pub fn behavior(
    ml: &MovieLens,
    cat: &Catalog,
    cfg: &TrainConfig,
    n: usize,
    logged: &[bool],
    seed: u64,
) -> (SoftmaxPolicy, Vec<f32>, usize) {
    let positives = behavior_positives(ml, n, logged, seed);
    let pol = train::train_behavior(cat, &positives, cfg, mix_seed(seed, &[6, n as u64]));
    let users: Vec<u32> = (0..cat.n_users() as u32).collect();
    let log_beta = pol.log_probs(cat, &users);
    (pol, log_beta, positives.len())
}

/// The positive (user, movie) pairs among `n` ratings drawn without replacement from the
/// ratings of the users with `logged[u]`: what a behavior policy learns from.
pub fn behavior_positives(ml: &MovieLens, n: usize, logged: &[bool], seed: u64) -> Vec<(u32, u32)> {
    let mut idx: Vec<usize> = (0..ml.ratings.len()).collect();
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, &[5, n as u64]));
    idx.shuffle(&mut rng);
    idx.iter()
        .map(|&i| &ml.ratings[i])
        .filter(|r| logged[r.user as usize])
        .take(n)
        .filter(|r| r.positive())
        .map(|r| (r.user, r.movie))
        .collect()
}

/// The logged dataset of behavior policy `bi` (`log_beta`) at `per_user` movies per logged
/// user: [`train::log_dataset`] with the grid's seeds for its actions and its feedback.
pub fn logged_dataset(
    log_beta: &[f32],
    rewards: &RewardTable,
    per_user: usize,
    logged: &[u32],
    seed: u64,
    bi: usize,
) -> Vec<Sample> {
    let rng = |tag: u64| StdRng::seed_from_u64(mix_seed(seed, &[tag, bi as u64, per_user as u64]));
    train::log_dataset(
        log_beta,
        rewards,
        per_user,
        logged,
        &mut rng(7),
        &mut rng(9),
    )
}

/// The `k` movies with the most positive feedback in `data` (ties to the lower index).
pub fn most_positive(data: &[Sample], n_items: usize, k: usize) -> Vec<usize> {
    let mut score = vec![0f32; n_items];
    for s in data {
        score[s.action as usize] += s.reward;
    }
    let mut top = Vec::new();
    top_k(&score, k, &mut top);
    top
}

/// Mean and sample std over seeds (n − 1): the convention of all of anneal's tables
/// (`anneal_datasets::rollout::mean_sample_std`, which this burn- and bridge-free crate does
/// not link).
fn mean_std(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = if x.len() > 1 {
        x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, v.sqrt())
}

/// Runs the whole grid. Target runs go in parallel over rayon's pool (one run per thread);
/// results do not depend on the number of threads.
pub fn run_table(
    ml: &MovieLens,
    cfg: &TableConfig,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<TableReport, String> {
    cfg.validate()?;
    let t0 = std::time::Instant::now();
    let cat = Catalog::from_movielens(ml);
    let p = cfg.protocol;
    progress(Progress::Stage("fitting the simulator".into()));
    let (_sim, rewards, sim_report) = simulate(ml, &cat, &cfg.sim, p.feedback, cfg.seed);
    let split = split_users(
        cat.n_users(),
        p.users,
        cfg.logged_fraction,
        cfg.val_fraction,
        cfg.seed,
    )?;
    let mut is_logged = vec![false; cat.n_users()];
    for &u in &split.logged {
        is_logged[u as usize] = true;
    }
    let all_users: Vec<u32> = (0..cat.n_users() as u32).collect();

    progress(Progress::Stage("training the behavior policies".into()));
    let behaviors: Vec<(SoftmaxPolicy, Vec<f32>, usize)> = cfg
        .behavior_ratings
        .par_iter()
        .map(|&n| behavior(ml, &cat, &cfg.behavior, n, &is_logged, cfg.seed))
        .collect();
    let k_top = cfg.train.top_k;
    let mut behavior_reports = Vec::new();
    let mut datasets: Vec<(usize, Vec<Sample>)> = Vec::new();
    let mut dataset_reports = Vec::new();
    for (bi, (pol, lb, positives)) in behaviors.iter().enumerate() {
        behavior_reports.push(BehaviorReport {
            ratings: cfg.behavior_ratings[bi],
            positives: *positives,
            expected_reward: expected_reward(pol, &cat, &rewards, &all_users),
            test_precision: precision_at_k(pol, &cat, &rewards, &split.test, k_top),
        });
        for &k in &cfg.per_user {
            let d = logged_dataset(lb, &rewards, k, &split.logged, cfg.seed, bi);
            let popular = most_positive(&d, cat.n_items(), k_top);
            dataset_reports.push(DatasetReport {
                behavior: bi,
                per_user: k,
                samples: d.len(),
                average_reward: train::average_reward(&d),
                popular_test_precision: list_precision(&rewards, &popular, &split.test),
            });
            datasets.push((bi, d));
        }
    }
    let decay = |di: usize| {
        let d = &dataset_reports[di];
        p.tau_decay
            .per_epoch(cfg.train.decay, d.samples, d.per_user)
    };

    // Jobs: dataset × row × seed.
    let mut jobs = Vec::new();
    for di in 0..datasets.len() {
        for &row in &cfg.rows {
            for s in 0..cfg.seeds {
                jobs.push((di, row, s));
            }
        }
    }
    progress(Progress::Stage(format!(
        "training {} target policies ({} datasets × {} rows × {} seeds, {} epochs each)",
        jobs.len(),
        datasets.len(),
        cfg.rows.len(),
        cfg.seeds,
        cfg.train.epochs
    )));
    progress(Progress::Training {
        epochs: (jobs.len() * cfg.train.epochs) as u64,
    });
    let eval = Eval {
        rewards: &rewards,
        val_users: &split.val,
        test_users: &split.test,
    };
    let on_epoch = || progress(Progress::Epoch);
    let results: Vec<RunResult> = jobs
        .par_iter()
        .map(|&(di, row, s)| {
            let (bi, data) = &datasets[di];
            let m = row.method();
            let lb = m.needs_log_beta().then(|| behaviors[*bi].1.as_slice());
            let tc = TrainConfig {
                decay: decay(di),
                ..cfg.train.clone()
            };
            // The same seed for every row of a (dataset, seed index): paired runs.
            let seed = mix_seed(cfg.seed, &[8, di as u64, s as u64]);
            train::train_target(&cat, data, lb, m, &tc, seed, &eval, &on_epoch)
        })
        .collect();
    let mut cells = Vec::new();
    for di in 0..datasets.len() {
        for &row in &cfg.rows {
            let runs: Vec<RunResult> = jobs
                .iter()
                .zip(&results)
                .filter(|((d, r, _), _)| *d == di && *r == row)
                .map(|(_, r)| r.clone())
                .collect();
            let tests: Vec<f64> = runs.iter().map(|r| r.test).collect();
            let (test_mean, test_std) = mean_std(&tests);
            cells.push(CellReport {
                dataset: di,
                row,
                decay: decay(di),
                reused: false,
                runs,
                test_mean,
                test_std,
            });
        }
    }
    Ok(TableReport {
        layout: ml.layout,
        data_dir: ml.dir.display().to_string(),
        users: cat.n_users(),
        movies: cat.n_items(),
        ratings: ml.ratings.len(),
        logged_users: split.logged.len(),
        val_users: split.val.len(),
        test_users: split.test.len(),
        config: cfg.clone(),
        simulator: sim_report,
        behaviors: behavior_reports,
        datasets: dataset_reports,
        cells,
        threads: rayon::current_num_threads(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// One protocol of an ablation and its table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AblationEntry {
    pub protocol: Protocol,
    pub report: TableReport,
}

/// [`run_table`] under every protocol of [`Protocol::ablation`] (`cfg.protocol` ignored).
/// A protocol that differs from an earlier one only in its τ schedule trains Ours alone and
/// takes the other rows from the earlier one (their runs would be the same to the last digit:
/// same data, same seeds); those cells are marked `reused`.
pub fn run_ablation(
    ml: &MovieLens,
    cfg: &TableConfig,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<Vec<AblationEntry>, String> {
    cfg.validate()?;
    let protocols = Protocol::ablation();
    let mut out: Vec<AblationEntry> = Vec::new();
    for (i, &p) in protocols.iter().enumerate() {
        progress(Progress::Stage(format!(
            "protocol {}/{}: {}",
            i + 1,
            protocols.len(),
            p.label()
        )));
        let same_data = out
            .iter()
            .position(|e| e.protocol.users == p.users && e.protocol.feedback == p.feedback);
        let mut c = TableConfig {
            protocol: p,
            ..cfg.clone()
        };
        let Some(j) = same_data.filter(|_| cfg.rows.contains(&Row::Ours)) else {
            out.push(AblationEntry {
                protocol: p,
                report: run_table(ml, &c, progress)?,
            });
            continue;
        };
        c.rows = vec![Row::Ours];
        let mut r = run_table(ml, &c, progress)?;
        let earlier = &out[j].report;
        if r.datasets != earlier.datasets || r.behaviors != earlier.behaviors {
            return Err(
                "an ablation protocol with the same users and feedback logged different \
                        data (a bug)"
                    .into(),
            );
        }
        let ours = std::mem::take(&mut r.cells);
        for di in 0..r.datasets.len() {
            for &row in &cfg.rows {
                let cell = if row == Row::Ours {
                    ours.iter().find(|x| x.dataset == di).cloned()
                } else {
                    earlier.cell(di, row).cloned().map(|mut x| {
                        x.reused = true;
                        x.decay = p.tau_decay.per_epoch(
                            cfg.train.decay,
                            r.datasets[di].samples,
                            r.datasets[di].per_user,
                        );
                        x
                    })
                };
                r.cells.extend(cell);
            }
        }
        r.config.rows = cfg.rows.clone();
        out.push(AblationEntry {
            protocol: p,
            report: r,
        });
    }
    Ok(out)
}
