//! Learning end to end: on a synthetic bandit with a known reward table the off-policy methods
//! beat the behavior policy; and the whole Table 3 pipeline on a tiny synthetic MovieLens.

use anneal_recsys::experiment::{self, Protocol, Row, TableConfig, TauDecay, Users};
use anneal_recsys::features::Feedback;
use anneal_recsys::objective::Method;
use anneal_recsys::policy::expected_reward;
use anneal_recsys::train::{self, Eval, TrainConfig};
use anneal_recsys::{report, run_table, Catalog, MovieLens, RewardTable};
use rand::{rngs::StdRng, Rng, SeedableRng};

/// 50 users × 40 movies: user u likes movie a iff u ≡ a (mod 5), 20 % of the pairs. The
/// behavior policy prefers liked movies a little: softmax(0.8 r + N(0, 0.5²)).
fn synthetic() -> (Catalog, RewardTable, Vec<f32>) {
    let (nu, ni) = (50, 40);
    let cat = Catalog::ids_only(nu, ni);
    let mut data = vec![0u8; nu * ni];
    for u in 0..nu {
        for a in 0..ni {
            data[u * ni + a] = (u % 5 == a % 5) as u8;
        }
    }
    let rewards = RewardTable::binary(nu, ni, &data);
    let mut rng = StdRng::seed_from_u64(5);
    let mut log_beta = vec![0.0f32; nu * ni];
    for u in 0..nu {
        let z: Vec<f64> = (0..ni)
            .map(|a| {
                let n: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
                0.8 * rewards.get(u, a) as f64 + 0.5 * n
            })
            .collect();
        let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let lse = m + z.iter().map(|x| (x - m).exp()).sum::<f64>().ln();
        for a in 0..ni {
            log_beta[u * ni + a] = (z[a] - lse) as f32;
        }
    }
    (cat, rewards, log_beta)
}

#[test]
fn ips_and_ours_beat_the_behavior_policy_on_a_synthetic_bandit() {
    let (cat, rewards, log_beta) = synthetic();
    let (nu, ni) = (cat.n_users(), cat.n_items());
    let beta_reward: f64 = (0..nu)
        .map(|u| {
            (0..ni)
                .map(|a| rewards.get(u, a) as f64 * (log_beta[u * ni + a] as f64).exp())
                .sum::<f64>()
        })
        .sum::<f64>()
        / nu as f64;
    let users: Vec<u32> = (0..nu as u32).collect();
    let (mut actions, mut feedback) = (StdRng::seed_from_u64(9), StdRng::seed_from_u64(10));
    let data = train::log_dataset(&log_beta, &rewards, 10, &users, &mut actions, &mut feedback);
    assert_eq!(data.len(), 500);
    let logged = train::average_reward(&data);
    assert!(
        (logged - beta_reward).abs() < 0.08,
        "{logged} vs {beta_reward}"
    );
    // β(a|s) in the log is exact.
    for s in &data {
        let want = log_beta[s.user as usize * ni + s.action as usize].exp();
        assert!((s.beta - want).abs() < 1e-6 * want.max(1.0));
    }
    let eval = Eval {
        rewards: &rewards,
        val_users: &users,
        test_users: &users,
    };
    let cfg = TrainConfig {
        epochs: 60,
        batch: 32,
        dim: 8,
        init_std: 0.3,
        lr: 0.3,
        top_k: 5,
        ..TrainConfig::default()
    };
    for method in [Method::Ips, Method::Ours, Method::CrossEntropy] {
        let (r, pol) = train::train_target_policy(
            &cat,
            &data,
            Some(&log_beta),
            method,
            &cfg,
            1,
            &eval,
            &|| {},
        );
        let got = expected_reward(&pol, &cat, &rewards, &users);
        eprintln!(
            "{}: expected reward {got:.3} (β {beta_reward:.3}), precision@5 {:.3} at epoch {}",
            method.name(),
            r.test,
            r.best_epoch
        );
        if method != Method::CrossEntropy {
            assert!(
                got > beta_reward + 0.1,
                "{}: {got} does not beat β's {beta_reward}",
                method.name()
            );
        }
        if method != Method::Ips {
            // (IPS puts its mass on one liked movie per user, so its top-5 is mostly luck.)
            assert!(
                r.best_val > 0.6,
                "{}: precision@5 {}",
                method.name(),
                r.best_val
            );
        }
        assert_eq!(r.val_curve.len(), 60);
    }
}

/// A random ml-100k directory: `nu` users, `ni` movies, about 12 ratings per user whose
/// scores follow user and movie effects.
fn write_synthetic_100k(dir: &std::path::Path, nu: usize, ni: usize) {
    let mut rng = StdRng::seed_from_u64(17);
    let occ = ["other", "technician", "writer"];
    std::fs::write(dir.join("u.occupation"), occ.join("\n") + "\n").unwrap();
    let mut users = String::new();
    for u in 1..=nu {
        let g = if rng.random::<bool>() { "M" } else { "F" };
        let age = rng.random_range(12..70);
        users += &format!("{u}|{age}|{g}|{}|00000\n", occ[u % 3]);
    }
    std::fs::write(dir.join("u.user"), users).unwrap();
    let mut items = String::new();
    for m in 1..=ni {
        let flags: Vec<&str> = (0..19)
            .map(|g| if (m + g) % 7 == 0 { "1" } else { "0" })
            .collect();
        items += &format!("{m}|Movie {m}|01-Jan-1995||http://x|{}\n", flags.join("|"));
    }
    std::fs::write(dir.join("u.item"), items).unwrap();
    let mut data = String::new();
    for u in 1..=nu {
        for _ in 0..12 {
            let m = rng.random_range(1..=ni);
            let score = 3.0 + (u % 3) as f64 - 1.0
                + if m % 4 == 0 { 1.5 } else { -0.5 }
                + rng.random::<f64>()
                - 0.5;
            let r = score.round().clamp(1.0, 5.0) as u8;
            data += &format!("{u}\t{m}\t{r}\t88000000\n");
        }
    }
    std::fs::write(dir.join("u.data"), data).unwrap();
}

/// The grid at toy size on a synthetic ml-100k of 30 users and 25 movies.
fn tiny_config() -> TableConfig {
    let mut cfg = TableConfig::reduced();
    cfg.sim.epochs = 3;
    cfg.behavior.epochs = 3;
    cfg.behavior_ratings = vec![40, 120];
    cfg.per_user = vec![2, 3];
    cfg.train.epochs = 4;
    cfg.train.dim = 4;
    cfg.seeds = 2;
    cfg
}

#[test]
fn the_table_pipeline_runs_end_to_end_and_is_deterministic() {
    let d = crate::util::tempdir().unwrap();
    write_synthetic_100k(d.path(), 30, 25);
    let ml = MovieLens::load(d.path()).unwrap();
    let cfg = tiny_config();
    assert_eq!(cfg.protocol, Protocol::FAITHFUL, "the default protocol");
    let a = run_table(&ml, &cfg, &|_| {}).unwrap();
    let b = run_table(&ml, &cfg, &|_| {}).unwrap();
    assert_eq!(a.cells, b.cells, "runs do not depend on scheduling");
    assert_eq!(a.datasets.len(), 4);
    assert_eq!(a.cells.len(), 4 * Row::ALL.len());
    // Held out: 15 users logged, the other 15 split 5 : 10 (the paper's 2000 : 4040).
    assert_eq!((a.logged_users, a.val_users, a.test_users), (15, 5, 10));
    assert_eq!(a.datasets[1].samples, 15 * 3);
    for c in &a.cells {
        assert_eq!(c.runs.len(), 2);
        for r in &c.runs {
            assert!((1..=4).contains(&r.best_epoch));
            assert!((0.0..=1.0).contains(&r.test));
        }
    }
    for d in &a.datasets {
        assert!((0.0..=1.0).contains(&d.popular_test_precision));
    }
    // τ per ML-1M epoch of data: 30 samples of 2 per user are 30 / 12,080 of one.
    let decay = a.cell(0, Row::Ours).unwrap().decay;
    let want = 0.9f64.powf(30.0 / 12080.0) as f32;
    assert!((decay - want).abs() < 1e-6, "{decay} vs {want}");

    let out = d.path().join("report");
    let cmd = "anneal recsys table --test";
    let files = report::write_all(&a, &[], &out, cmd, "test machine").unwrap();
    assert_eq!(files.len(), 4);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Table 3: test precision@10"), "{md}");
    assert!(md.contains("| *β's top-10* |"), "{md}");
    assert!(md.contains("| *most positive in D"), "{md}");
    assert!(md.contains("Protocol: faithful (all three)"), "{md}");
    assert!(
        md.contains("Target (Ours above IPS in every column"),
        "{md}"
    );
    assert!(!md.contains("## Ablation"), "{md}");
    assert!(md.contains("`anneal recsys table --test`"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(json["report"]["cells"].as_array().unwrap().len(), 12);
    assert_eq!(json["report"]["config"]["protocol"]["users"], "held-out");
    // The report renders again from results.json alone.
    let back = report::read_results(&out.join("results.json")).unwrap();
    assert_eq!(back.command, cmd);
    assert!(back.ablation.is_empty());
    let again = d.path().join("again");
    report::write_all(&back.report, &[], &again, &back.command, &back.machine).unwrap();
    // (serde_json parses floats to within an ulp, so a mean exactly on a rounding tie may
    // print one digit apart: compare the structure and the values, not every digit.)
    let md2 = std::fs::read_to_string(again.join("report.md")).unwrap();
    assert_eq!(md.lines().count(), md2.lines().count());
    assert_eq!(back.report.cells.len(), a.cells.len());
    for (x, y) in back.report.cells.iter().zip(&a.cells) {
        assert!((x.test_mean - y.test_mean).abs() < 1e-12);
        assert_eq!(x.runs.len(), y.runs.len());
    }
    let csv = std::fs::read_to_string(out.join("curves.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 12 * 2 * 4);
    let png = std::fs::read(out.join("curves.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // No temporary files left behind.
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
    // Bad settings are refused with a message.
    let mut bad = cfg.clone();
    bad.seeds = 0;
    assert!(run_table(&ml, &bad, &|_| {}).unwrap_err().contains("seeds"));
    let mut bad = cfg.clone();
    bad.logged_fraction = 1.0;
    assert!(run_table(&ml, &bad, &|_| {})
        .unwrap_err()
        .contains("logged_fraction"));
}

#[test]
fn held_out_users_are_in_no_logged_dataset_and_in_no_behavior_ratings() {
    let d = crate::util::tempdir().unwrap();
    write_synthetic_100k(d.path(), 40, 25);
    let ml = MovieLens::load(d.path()).unwrap();
    let cat = Catalog::from_movielens(&ml);
    let held = experiment::split_users(40, Users::HeldOut, 0.5, 1.0 / 3.0, 3).unwrap();
    let all = experiment::split_users(40, Users::AllLogged, 0.5, 1.0 / 3.0, 3).unwrap();
    assert_eq!(
        (held.logged.len(), held.val.len(), held.test.len()),
        (20, 7, 13)
    );
    assert_eq!(
        (all.logged.len(), all.val.len(), all.test.len()),
        (40, 13, 27)
    );
    for s in [&held, &all] {
        let mut scored: Vec<u32> = s.val.iter().chain(&s.test).copied().collect();
        scored.sort_unstable();
        scored.dedup();
        assert_eq!(
            scored.len(),
            s.val.len() + s.test.len(),
            "validation ∩ test = ∅"
        );
    }
    let mut everyone: Vec<u32> = held
        .logged
        .iter()
        .chain(&held.val)
        .chain(&held.test)
        .copied()
        .collect();
    everyone.sort_unstable();
    assert_eq!(
        everyone,
        (0..40).collect::<Vec<u32>>(),
        "a partition of the users"
    );
    assert!(held.logged.windows(2).all(|w| w[0] < w[1]));
    assert!(experiment::split_users(2, Users::HeldOut, 0.5, 0.3, 0).is_err());

    let mut is_logged = vec![false; 40];
    held.logged
        .iter()
        .for_each(|&u| is_logged[u as usize] = true);
    let pos = experiment::behavior_positives(&ml, 10_000, &is_logged, 0);
    assert!(!pos.is_empty());
    assert!(
        pos.iter().all(|&(u, _)| is_logged[u as usize]),
        "β learns from logged users only"
    );
    let every = experiment::behavior_positives(&ml, 10_000, &[true; 40], 0);
    assert!(every.len() > pos.len());
    assert!(every.iter().any(|&(u, _)| !is_logged[u as usize]));

    let cfg = tiny_config();
    let (_, rewards, _) = experiment::simulate(&ml, &cat, &cfg.sim, Feedback::Bernoulli, 0);
    let (_, lb, _) = experiment::behavior(&ml, &cat, &cfg.behavior, 120, &is_logged, 0);
    let (mut a, mut f) = (StdRng::seed_from_u64(1), StdRng::seed_from_u64(2));
    let data = train::log_dataset(&lb, &rewards, 4, &held.logged, &mut a, &mut f);
    assert_eq!(data.len(), 20 * 4);
    assert!(data.iter().all(|s| is_logged[s.user as usize]));
}

#[test]
fn bernoulli_feedback_is_drawn_from_p_on_the_same_actions_as_threshold_feedback() {
    let d = crate::util::tempdir().unwrap();
    write_synthetic_100k(d.path(), 30, 25);
    let ml = MovieLens::load(d.path()).unwrap();
    let cat = Catalog::from_movielens(&ml);
    let cfg = tiny_config();
    let (_, p, _) = experiment::simulate(&ml, &cat, &cfg.sim, Feedback::Bernoulli, 0);
    let (_, t, _) = experiment::simulate(&ml, &cat, &cfg.sim, Feedback::Threshold, 0);
    let mut strictly_between = 0;
    for u in 0..30 {
        for m in 0..25 {
            let (pu, tu) = (p.get(u, m), t.get(u, m));
            assert_eq!(tu, (pu >= 0.5) as u8 as f32, "threshold = 1[p ≥ 0.5]");
            strictly_between += (pu > 0.0 && pu < 1.0) as usize;
        }
    }
    assert_eq!(strictly_between, 30 * 25);

    // A table of p = 0.3 everywhere, and its threshold (all 0): the same actions are logged,
    // the rewards are draws of mean 0.3 and zeros.
    let (nu, ni) = (200, 25);
    let third = RewardTable::new(nu, ni, vec![0.3; nu * ni]);
    let zero = RewardTable::new(nu, ni, vec![0.0; nu * ni]);
    let lb = vec![-(ni as f32).ln(); nu * ni];
    let users: Vec<u32> = (0..nu as u32).collect();
    let log = |table: &RewardTable| {
        let (mut a, mut f) = (StdRng::seed_from_u64(4), StdRng::seed_from_u64(5));
        train::log_dataset(&lb, table, 10, &users, &mut a, &mut f)
    };
    let (drawn, none) = (log(&third), log(&zero));
    assert!(drawn
        .iter()
        .zip(&none)
        .all(|(x, y)| (x.user, x.action) == (y.user, y.action)));
    assert!(none.iter().all(|s| s.reward == 0.0));
    assert!(drawn.iter().all(|s| s.reward == 0.0 || s.reward == 1.0));
    let mean = train::average_reward(&drawn);
    // 2,000 draws: the std of the mean is 0.0102.
    assert!((mean - 0.3).abs() < 0.045, "{mean}");
    assert_eq!(log(&third), drawn, "seeded");
    // Scores use the expected feedback.
    let prec = anneal_recsys::policy::list_precision(&third, &[0, 1, 2], &users);
    assert!((prec - 0.3).abs() < 1e-6);
}

#[test]
fn tau_per_ml1m_epoch_is_the_papers_schedule_on_ml1m_sized_data() {
    let per = TauDecay::PerMl1mEpoch;
    assert!((per.per_epoch(0.9, 6040 * 5, 5) - 0.9).abs() < 1e-7);
    assert!((per.per_epoch(0.9, 6040 * 10, 10) - 0.9).abs() < 1e-7);
    // ML-100K, every user logged at 5 per user: 6.4 epochs per ML-1M epoch.
    let x = per.per_epoch(0.9, 4715, 5) as f64;
    assert!((x.powf(30200.0 / 4715.0) - 0.9).abs() < 1e-5, "{x}");
    assert_eq!(TauDecay::PerEpoch.per_epoch(0.9, 4715, 5), 0.9);
}

#[test]
fn the_ablation_runs_every_protocol_and_reuses_only_runs_that_would_be_identical() {
    let d = crate::util::tempdir().unwrap();
    write_synthetic_100k(d.path(), 30, 25);
    let ml = MovieLens::load(d.path()).unwrap();
    let mut cfg = tiny_config();
    cfg.behavior_ratings = vec![120];
    cfg.per_user = vec![3];
    let entries = experiment::run_ablation(&ml, &cfg, &|_| {}).unwrap();
    let protocols: Vec<Protocol> = entries.iter().map(|e| e.protocol).collect();
    assert_eq!(protocols, Protocol::ablation());
    assert_eq!(protocols[0], Protocol::FIRST);
    assert_eq!(protocols[4], Protocol::FAITHFUL);
    // Entry 3 changes only τ's schedule: its Cross-Entropy and IPS are entry 0's, and they
    // are what training them again gives.
    let tau_only = &entries[3].report;
    assert_eq!(entries[3].protocol.tau_decay, TauDecay::PerMl1mEpoch);
    let direct = run_table(
        &ml,
        &TableConfig {
            protocol: entries[3].protocol,
            ..cfg.clone()
        },
        &|_| {},
    )
    .unwrap();
    for row in [Row::CrossEntropy, Row::Ips] {
        let c = tau_only.cell(0, row).unwrap();
        assert!(c.reused);
        assert_eq!(c.runs, entries[0].report.cell(0, row).unwrap().runs);
        assert_eq!(c.runs, direct.cell(0, row).unwrap().runs);
    }
    let ours = tau_only.cell(0, Row::Ours).unwrap();
    assert!(!ours.reused);
    assert_eq!(ours.runs, direct.cell(0, Row::Ours).unwrap().runs);
    assert_ne!(
        ours.decay,
        entries[0].report.cell(0, Row::Ours).unwrap().decay
    );
    // Nothing else is reused; held-out users change who is logged.
    for e in [&entries[0], &entries[1], &entries[2], &entries[4]] {
        assert!(e.report.cells.iter().all(|c| !c.reused));
        assert_eq!(e.report.cells.len(), 3);
    }
    assert_eq!(entries[0].report.logged_users, 30);
    assert_eq!(entries[1].report.logged_users, 15);

    let out = d.path().join("report");
    let main = &entries[4].report;
    report::write_all(main, &entries, &out, "anneal recsys table --ablation", "m").unwrap();
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("## Ablation: which change moves the ordering"),
        "{md}"
    );
    for p in &protocols {
        assert!(md.contains(&format!("| **{}** |", p.label())), "{md}");
    }
    assert!(md.contains("| | Cross-Entropy † |"), "{md}");
    let back = report::read_results(&out.join("results.json")).unwrap();
    assert_eq!(back.ablation.len(), 5);
    assert_eq!(back.ablation[3].report.cells.len(), 3);
}
