//! The Table 3 grid: simulator → behavior policies → logged datasets → target policies by
//! each method and seed, then the test precision@10 of each run's best validation epoch.
//!
//! Fixed by the base seed: the 90/10 rating split, the simulator, the random ratings each
//! behavior policy learns from, the behavior policies, the logged datasets and the
//! validation/test split of the users. A seed index varies a target run's initialisation and
//! batch order; the three methods share them (paired runs). Every user is in every logged
//! dataset (as in the paper: ~30,000 samples = 6,040 users × 5); the user split only decides
//! who picks the epoch (validation) and who is scored (test).

use crate::data::MovieLens;
use crate::features::{Catalog, RewardTable};
use crate::objective::{Method, Sample};
use crate::policy::{expected_reward, precision_at_k, SoftmaxPolicy};
use crate::simulator::{Labelled, SimConfig, Simulator};
use crate::train::{self, Eval, RunResult, TrainConfig};
use crate::{mix_seed, Layout};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// One row of the table: a training method and its τ schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Row {
    #[serde(rename = "cross-entropy")]
    CrossEntropy,
    #[serde(rename = "ips")]
    Ips,
    /// IPS − τ KL with `τ = τ0 λ^epoch`, λ = 0.9 per epoch as in appendix C.4.
    #[serde(rename = "ours")]
    Ours,
    /// The same objective with λ scaled to the data size: `λ^(users / 6040)` per epoch, i.e.
    /// τ shrinks by λ per 6,040 users' worth of logged data, one epoch of the paper's ML-1M
    /// datasets, so that it decays per update as in the paper (on ML-1M it is `Ours`).
    #[serde(rename = "ours-scaled")]
    OursScaled,
}

impl Row {
    pub const ALL: [Row; 4] = [Row::CrossEntropy, Row::Ips, Row::Ours, Row::OursScaled];
    pub fn method(self) -> Method {
        match self {
            Row::CrossEntropy => Method::CrossEntropy,
            Row::Ips => Method::Ips,
            Row::Ours | Row::OursScaled => Method::Ours,
        }
    }
    pub fn label(self) -> &'static str {
        match self {
            Row::CrossEntropy => "Cross-Entropy",
            Row::Ips => "IPS",
            Row::Ours => "Ours",
            Row::OursScaled => "Ours, λ per ML-1M epoch",
        }
    }
    pub fn key(self) -> &'static str {
        match self {
            Row::CrossEntropy => "cross-entropy",
            Row::Ips => "ips",
            Row::Ours => "ours",
            Row::OursScaled => "ours-scaled",
        }
    }
    pub fn parse(s: &str) -> Option<Row> {
        match s.trim().to_ascii_lowercase().as_str() {
            "ours-scaled" | "ours_scaled" => Some(Row::OursScaled),
            x => Method::parse(x).map(|m| match m {
                Method::CrossEntropy => Row::CrossEntropy,
                Method::Ips => Row::Ips,
                Method::Ours => Row::Ours,
            }),
        }
    }
    /// λ per epoch of this row on a data set of `users` users.
    pub fn decay(self, base: f32, users: usize) -> f32 {
        match self {
            Row::OursScaled => base.powf(users as f32 / ML1M_USERS as f32),
            _ => base,
        }
    }
}

/// Users of MovieLens-1M (the paper's data set).
pub const ML1M_USERS: usize = 6040;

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
    /// Fraction of users for validation (the paper: 2000 of 6040); the rest are test users.
    pub val_fraction: f64,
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
    /// Top-10 of β on the test users (for reference; β is not trained on D).
    pub test_precision: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetReport {
    /// Index into `behaviors`.
    pub behavior: usize,
    pub per_user: usize,
    pub samples: usize,
    pub average_reward: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellReport {
    /// Index into `datasets`.
    pub dataset: usize,
    pub row: Row,
    /// λ per epoch it was trained with (Ours).
    pub decay: f32,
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
/// 10 %, then refit on all; returns the refit model's reward table.
pub fn simulate(
    ml: &MovieLens,
    cat: &Catalog,
    cfg: &SimConfig,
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
    let table = sim.reward_table(cat);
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

/// The validation and test users (a fixed shuffle of all users).
pub fn split_users(n_users: usize, val_fraction: f64, seed: u64) -> (Vec<u32>, Vec<u32>) {
    let mut users: Vec<u32> = (0..n_users as u32).collect();
    users.shuffle(&mut StdRng::seed_from_u64(mix_seed(seed, &[4])));
    let n_val = ((n_users as f64 * val_fraction).round() as usize).clamp(1, n_users.max(2) - 1);
    let test = users.split_off(n_val.min(users.len()));
    (users, test)
}

/// A behavior policy trained on the positive pairs among `n` ratings drawn without
/// replacement (all of them when there are fewer), and `log β` over all users.
pub fn behavior(
    ml: &MovieLens,
    cat: &Catalog,
    cfg: &TrainConfig,
    n: usize,
    seed: u64,
) -> (SoftmaxPolicy, Vec<f32>, usize) {
    let mut idx: Vec<usize> = (0..ml.ratings.len()).collect();
    let mut rng = StdRng::seed_from_u64(mix_seed(seed, &[5, n as u64]));
    idx.shuffle(&mut rng);
    let positives: Vec<(u32, u32)> = idx
        .iter()
        .take(n)
        .map(|&i| &ml.ratings[i])
        .filter(|r| r.positive())
        .map(|r| (r.user, r.movie))
        .collect();
    let pol = train::train_behavior(cat, &positives, cfg, mix_seed(seed, &[6, n as u64]));
    let users: Vec<u32> = (0..cat.n_users() as u32).collect();
    let log_beta = pol.log_probs(cat, &users);
    (pol, log_beta, positives.len())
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
    progress(Progress::Stage("fitting the simulator".into()));
    let (_sim, rewards, sim_report) = simulate(ml, &cat, &cfg.sim, cfg.seed);
    let (val_users, test_users) = split_users(cat.n_users(), cfg.val_fraction, cfg.seed);
    let all_users: Vec<u32> = (0..cat.n_users() as u32).collect();

    progress(Progress::Stage("training the behavior policies".into()));
    let behaviors: Vec<(SoftmaxPolicy, Vec<f32>, usize)> = cfg
        .behavior_ratings
        .par_iter()
        .map(|&n| behavior(ml, &cat, &cfg.behavior, n, cfg.seed))
        .collect();
    let mut behavior_reports = Vec::new();
    let mut datasets: Vec<(usize, Vec<Sample>)> = Vec::new();
    let mut dataset_reports = Vec::new();
    for (bi, (pol, lb, positives)) in behaviors.iter().enumerate() {
        behavior_reports.push(BehaviorReport {
            ratings: cfg.behavior_ratings[bi],
            positives: *positives,
            expected_reward: expected_reward(pol, &cat, &rewards, &all_users),
            test_precision: precision_at_k(pol, &cat, &rewards, &test_users, cfg.train.top_k),
        });
        for &k in &cfg.per_user {
            let mut rng = StdRng::seed_from_u64(mix_seed(cfg.seed, &[7, bi as u64, k as u64]));
            let d = train::log_dataset(lb, &rewards, k, &mut rng);
            dataset_reports.push(DatasetReport {
                behavior: bi,
                per_user: k,
                samples: d.len(),
                average_reward: train::average_reward(&d),
            });
            datasets.push((bi, d));
        }
    }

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
        val_users: &val_users,
        test_users: &test_users,
    };
    let on_epoch = || progress(Progress::Epoch);
    let n_users = cat.n_users();
    let results: Vec<RunResult> = jobs
        .par_iter()
        .map(|&(di, row, s)| {
            let (bi, data) = &datasets[di];
            let m = row.method();
            let lb = m.needs_log_beta().then(|| behaviors[*bi].1.as_slice());
            let tc = TrainConfig {
                decay: row.decay(cfg.train.decay, n_users),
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
                decay: row.decay(cfg.train.decay, n_users),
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
        val_users: val_users.len(),
        test_users: test_users.len(),
        config: cfg.clone(),
        simulator: sim_report,
        behaviors: behavior_reports,
        datasets: dataset_reports,
        cells,
        threads: rayon::current_num_threads(),
        wall_s: t0.elapsed().as_secs_f64(),
    })
}
