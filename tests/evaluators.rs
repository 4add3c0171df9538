//! Evaluation through real sidecars: exact returns of a known policy, independence from the
//! worker / env split, and a sidecar killed mid-evaluation.

use anneal_datasets::policy::{ExpertFile, LinearPolicy};
use anneal_evaluators::{evaluate, EvalConfig, LinearGaussian};
use sim_bridge::{PoolConfig, VecEnv};
use std::path::PathBuf;

fn expert() -> ExpertFile {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/experts/Hopper-v5.json");
    ExpertFile::load(&p).unwrap()
}

#[test]
fn a_known_policy_on_the_counting_env_evaluates_to_its_exact_return() {
    // Counting-v0 (PROTOCOL.md): reward 100·e + t + a; even episodes terminate at t = 3 here.
    // On one env, episode k of the evaluation is the env's episode e = 2k (the sidecar's
    // automatic reset, then the evaluation's seeded one), so its return is 600 k + 6 + 3 c
    // for the constant action c.
    let mut cfg = PoolConfig::new("anneal/Counting-v0");
    cfg.env_kwargs = Some(r#"{"term_len": 3, "trunc_len": 5}"#.into());
    let mut pool = VecEnv::start(cfg).unwrap();
    let c = 0.25;
    let mut policy = LinearGaussian {
        policy: LinearPolicy {
            obs_dim: 4,
            act_dim: 1,
            w: vec![0.0; 4],
            b: vec![c],
        },
        log_std: 0.0,
    };
    let ec = EvalConfig {
        episodes: 5,
        seed: 3,
        deterministic: true,
    };
    let r = evaluate(&mut pool, &mut policy, &ec).unwrap();
    let want: Vec<f64> = (0..5).map(|k| 600.0 * k as f64 + 6.0 + 3.0 * c).collect();
    assert_eq!(r.returns, want);
    assert_eq!(r.lengths, vec![3; 5]);
    assert_eq!(r.mean, want.iter().sum::<f64>() / 5.0);
    assert!(
        r.normalized.is_none(),
        "no D4RL reference for the counting env"
    );
}

fn hopper_eval(workers: usize, envs: usize, deterministic: bool) -> anneal_evaluators::EvalReport {
    let mut pool = VecEnv::start(
        PoolConfig::new("Hopper-v5")
            .workers(workers)
            .envs_per_worker(envs),
    )
    .unwrap();
    let e = expert();
    let mut policy = LinearGaussian {
        policy: e.theta_opt.mix(&e.theta_0, 0.6),
        log_std: 0.5f32.sqrt().ln(),
    };
    evaluate(
        &mut pool,
        &mut policy,
        &EvalConfig {
            episodes: 7,
            seed: 11,
            deterministic,
        },
    )
    .unwrap()
}

#[test]
fn results_do_not_depend_on_workers_or_envs() {
    let a = hopper_eval(1, 1, false);
    let b = hopper_eval(2, 3, false);
    assert_eq!(a.returns, b.returns, "stochastic evaluation, 1×1 vs 2×3");
    assert_eq!(a.lengths, b.lengths);
    assert!(a.normalized.is_some());
    // and the noise matters: the deterministic evaluation differs
    let d = hopper_eval(1, 2, true);
    assert_ne!(a.returns, d.returns);
}

#[test]
fn a_sidecar_killed_mid_evaluation_fails_the_evaluation() {
    let mut pool =
        VecEnv::start(PoolConfig::new("Hopper-v5").workers(2).envs_per_worker(1)).unwrap();
    let pid = pool.worker_pids()[1];
    let killer = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(300));
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    });
    let e = expert();
    let mut policy = LinearGaussian {
        policy: e.theta_opt.clone(),
        log_std: -1.0,
    };
    let r = evaluate(
        &mut pool,
        &mut policy,
        &EvalConfig {
            episodes: 200,
            seed: 0,
            deterministic: true,
        },
    );
    killer.join().unwrap();
    let err = r.expect_err("a dead sidecar must fail the evaluation, not shorten it");
    assert!(
        err.to_string().contains("sidecar 1") && err.to_string().contains("died"),
        "{err}"
    );
}
