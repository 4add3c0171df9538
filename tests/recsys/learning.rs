//! Learning end to end: on a synthetic bandit with a known reward table the off-policy methods
//! beat the behavior policy; and the whole Table 3 pipeline on a tiny synthetic MovieLens.

use anneal_recsys::experiment::{Row, TableConfig};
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
    let rewards = RewardTable::new(nu, ni, data);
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
    let mut rng = StdRng::seed_from_u64(9);
    let data = train::log_dataset(&log_beta, &rewards, 10, &mut rng);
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
    let users: Vec<u32> = (0..nu as u32).collect();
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

#[test]
fn the_table_pipeline_runs_end_to_end_and_is_deterministic() {
    let d = tempfile::tempdir().unwrap();
    write_synthetic_100k(d.path(), 30, 25);
    let ml = MovieLens::load(d.path()).unwrap();
    let mut cfg = TableConfig::reduced();
    cfg.sim.epochs = 3;
    cfg.behavior.epochs = 3;
    cfg.behavior_ratings = vec![40, 120];
    cfg.per_user = vec![2, 3];
    cfg.train.epochs = 4;
    cfg.train.dim = 4;
    cfg.seeds = 2;
    let a = run_table(&ml, &cfg, &|_| {}).unwrap();
    let b = run_table(&ml, &cfg, &|_| {}).unwrap();
    assert_eq!(a.cells, b.cells, "runs do not depend on scheduling");
    assert_eq!(a.datasets.len(), 4);
    assert_eq!(a.cells.len(), 4 * Row::ALL.len());
    assert_eq!((a.val_users, a.test_users), (10, 20));
    assert_eq!(a.datasets[1].samples, 30 * 3);
    for c in &a.cells {
        assert_eq!(c.runs.len(), 2);
        for r in &c.runs {
            assert!((1..=4).contains(&r.best_epoch));
            assert!((0.0..=1.0).contains(&r.test));
        }
    }
    // Ours-scaled decays slower on fewer users than ML-1M's 6,040.
    let scaled = a.cell(0, Row::OursScaled).unwrap().decay;
    assert!(scaled > 0.99 && scaled < 1.0, "{scaled}");

    let out = d.path().join("report");
    let files = report::write_all(&a, &out, "anneal recsys table --test", "test machine").unwrap();
    assert_eq!(files.len(), 4);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Table 3: test precision@10"), "{md}");
    assert!(md.contains("| Ours, λ per ML-1M epoch |"), "{md}");
    assert!(md.contains("`anneal recsys table --test`"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(json["report"]["cells"].as_array().unwrap().len(), 16);
    // The report renders again from results.json alone.
    let back = report::read_results(&out.join("results.json")).unwrap();
    assert_eq!(back.command, "anneal recsys table --test");
    let again = d.path().join("again");
    report::write_all(&back.report, &again, &back.command, &back.machine).unwrap();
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
    assert_eq!(csv.lines().count(), 1 + 16 * 2 * 4);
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
}
