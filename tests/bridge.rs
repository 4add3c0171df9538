//! The bridge end to end, with real sidecar processes: exact episode boundaries, equality with
//! gymnasium stepped in-process, failures within a bound, isolation of pools, bad input.

use crate::util::bridge as common;

use common::*;
use rand::{Rng, SeedableRng};
use sim_bridge::protocol::{self, Header, RequestWriter};
use sim_bridge::{Actions, BridgeError, ObsDtype, PoolConfig, VecEnv};
use std::time::{Duration, Instant};

/// Expected state of one Counting-v0 env (PROTOCOL.md, "Built-in envs").
#[derive(Clone, Copy, Debug)]
struct Count {
    seed: f32,
    e: f32,
    t: f32,
}

#[test]
fn counting_env_every_field_across_terminations_and_truncations() {
    let (w, n, term_len, trunc_len) = (2, 3, 3, 5);
    let mut pool = start(
        config("anneal/Counting-v0")
            .workers(w)
            .envs_per_worker(n)
            .env_kwargs(format!(
                r#"{{"term_len": {term_len}, "trunc_len": {trunc_len}}}"#
            )),
    );
    let total = w * n;
    assert_eq!(pool.num_envs(), total);
    assert_eq!(pool.spec().max_episode_steps, Some(trunc_len));
    assert_eq!(pool.spec().obs.shape, vec![4]);
    let seeds: Vec<Option<u64>> = (0..total).map(|g| Some(100 + g as u64)).collect();
    let obs = pool.reset(&seeds).unwrap().f32().to_vec();
    let mut st: Vec<Count> = (0..total)
        .map(|g| Count {
            seed: 100.0 + g as f32,
            e: 0.0,
            t: 0.0,
        })
        .collect();
    for g in 0..total {
        assert_eq!(&obs[g * 4..g * 4 + 4], &[st[g].seed, 0.0, 0.0, 0.0]);
    }
    let (mut terminations, mut truncations) = (0, 0);
    for step in 1..=40 {
        let actions: Vec<f32> = (0..total).map(|g| g as f32 * 0.5 + step as f32).collect();
        let out = pool.step(Actions::Box(&actions)).unwrap();
        let mut expect_ended = vec![];
        for g in 0..total {
            let a = actions[g];
            let s = &mut st[g];
            s.t += 1.0;
            let reward = 100.0 * s.e as f64 + s.t as f64 + a as f64;
            let even = (s.e as u32).is_multiple_of(2);
            let term = even && s.t as u32 == term_len;
            let trunc = !even && s.t as u32 == trunc_len;
            let ctx = format!("step {step} env {g} state {s:?}");
            assert_eq!(
                &out.next_obs.f32()[g * 4..g * 4 + 4],
                &[s.seed, s.e, s.t, a],
                "{ctx}: next_obs must be the true observation after the step"
            );
            assert_eq!(out.reward[g], reward, "{ctx}: reward");
            assert_eq!(out.terminated[g], term, "{ctx}: terminated");
            assert_eq!(out.truncated[g], trunc, "{ctx}: truncated");
            if term || trunc {
                expect_ended.push(g);
                terminations += term as usize;
                truncations += trunc as usize;
                s.e += 1.0;
                s.t = 0.0;
                assert_eq!(
                    &out.obs.f32()[g * 4..g * 4 + 4],
                    &[s.seed, s.e, 0.0, 0.0],
                    "{ctx}: obs must be the first observation of the next episode"
                );
            } else {
                assert_eq!(
                    &out.obs.f32()[g * 4..g * 4 + 4],
                    &out.next_obs.f32()[g * 4..g * 4 + 4],
                    "{ctx}: obs equals next_obs while the episode goes on"
                );
            }
        }
        assert_eq!(out.ended, expect_ended, "step {step}: ended envs");
    }
    assert!(
        terminations >= 12 && truncations >= 12,
        "{terminations} {truncations}"
    );
    let pids = pool.worker_pids();
    pool.close().unwrap();
    for pid in pids {
        assert!(!pid_exists(pid), "sidecar {pid} was not reaped after close");
    }
}

#[test]
fn unseeded_first_reset_uses_pool_seed_plus_global_index() {
    let mut pool = start(
        config("anneal/Counting-v0")
            .workers(2)
            .envs_per_worker(2)
            .seed(40),
    );
    let obs = pool.reset(&[None; 4]).unwrap().f32().to_vec();
    let seeds: Vec<f32> = (0..4).map(|g| obs[g * 4]).collect();
    assert_eq!(seeds, vec![40.0, 41.0, 42.0, 43.0]);
    // Resetting a subset touches only those envs.
    pool.step(Actions::Box(&[0.0; 4])).unwrap();
    let obs = pool.reset_envs(&[2], &[Some(7)]).unwrap().f32().to_vec();
    // A reset starts a new episode: the counter goes to 1, the step back to 0.
    assert_eq!(&obs[8..12], &[7.0, 1.0, 0.0, 0.0]);
    assert_eq!(&obs[0..4], &[40.0, 0.0, 1.0, 0.0]);
}

fn compare_with_in_process(env_id: &str, kwargs: &str, seeds: &[u64], steps: usize) {
    let n = seeds.len();
    let mut pool = start(config(env_id).envs_per_worker(n).env_kwargs(kwargs));
    let spec = pool.spec().clone();
    let obs_len = spec.obs.len();
    let obs_bytes = obs_len * if spec.obs.dtype == ObsDtype::U8 { 1 } else { 4 };
    let mut bridge: Vec<Trajectory> = (0..n).map(|_| Trajectory::default()).collect();
    let obs = pool
        .reset(&seeds.iter().map(|&s| Some(s)).collect::<Vec<_>>())
        .unwrap()
        .clone();
    for (g, t) in bridge.iter_mut().enumerate() {
        t.first_obs = row_bytes(&obs, g, obs_len);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut raw_actions: Vec<Vec<u8>> = vec![vec![]; n];
    for _ in 0..steps {
        let out = match &spec.action {
            sim_bridge::ActionSpace::Box { low, high, .. } => {
                let a: Vec<f32> = (0..n)
                    .flat_map(|_| {
                        low.iter()
                            .zip(high)
                            .map(|(&l, &h)| rng.random_range(l as f32..h as f32))
                            .collect::<Vec<_>>()
                    })
                    .collect();
                let act_len = low.len();
                for g in 0..n {
                    for x in &a[g * act_len..(g + 1) * act_len] {
                        raw_actions[g].extend_from_slice(&x.to_le_bytes());
                    }
                }
                pool.step(Actions::Box(&a)).unwrap()
            }
            sim_bridge::ActionSpace::Discrete { n: k, start } => {
                let a: Vec<i64> = (0..n).map(|_| start + rng.random_range(0..*k)).collect();
                for g in 0..n {
                    raw_actions[g].extend_from_slice(&a[g].to_le_bytes());
                }
                pool.step(Actions::Discrete(&a)).unwrap()
            }
        };
        for (g, t) in bridge.iter_mut().enumerate() {
            let ended = out.terminated[g] || out.truncated[g];
            t.steps.push((
                row_bytes(&out.next_obs, g, obs_len),
                out.reward[g],
                out.terminated[g],
                out.truncated[g],
                ended.then(|| row_bytes(&out.obs, g, obs_len)),
            ));
        }
    }
    pool.close().unwrap();
    for g in 0..n {
        let reference =
            replay_in_process(env_id, kwargs, seeds[g], &raw_actions[g], obs_bytes, steps);
        assert_eq!(
            bridge[g].first_obs, reference.first_obs,
            "env {g}: first obs"
        );
        let ends = reference.steps.iter().filter(|s| s.4.is_some()).count();
        for (t, (b, r)) in bridge[g].steps.iter().zip(&reference.steps).enumerate() {
            assert!(
                b == r,
                "{env_id} env {g} differs from in-process at step {t}"
            );
        }
        assert!(
            ends >= 1,
            "{env_id} env {g}: the test should cross an episode end"
        );
    }
}

#[test]
fn hopper_through_the_bridge_equals_in_process_gymnasium() {
    compare_with_in_process("Hopper-v5", "{}", &[7, 8], 300);
}

#[test]
fn pong_frames_through_the_bridge_equal_in_process_gymnasium() {
    // Pong episodes are long; a short time limit (a `gymnasium.make` argument, given to the
    // sidecar and the in-process replay alike) makes the test cross episode ends.
    compare_with_in_process("ALE/Pong-v5", r#"{"max_episode_steps": 60}"#, &[3], 150);
}

#[test]
fn sidecar_killed_mid_step_is_an_error_within_the_bound_and_a_new_pool_starts() {
    let mut cfg = config("test/Slow-v0").env_kwargs(r#"{"sleep_s": 30}"#);
    cfg.imports.push("anneal_test_envs".into());
    cfg.liveness_poll = Duration::from_millis(20);
    let mut pool = start(cfg);
    pool.reset(&[Some(0)]).unwrap();
    let pid = pool.worker_pids()[0];
    let killer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        Instant::now()
    });
    let err = pool.step(Actions::Box(&[0.0])).unwrap_err();
    let noticed = Instant::now();
    let killed = killer.join().unwrap();
    assert!(matches!(err, BridgeError::Died { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("sidecar 0") && msg.contains("signal 9"),
        "{msg}"
    );
    let delay = noticed.duration_since(killed);
    assert!(
        delay < Duration::from_secs(1),
        "death noticed after {delay:?}"
    );
    // The pool refuses further use, says why, and reaps on drop.
    let again = pool.step(Actions::Box(&[0.0])).unwrap_err();
    assert!(again.to_string().contains("earlier error"), "{again}");
    drop(pool);
    assert!(!pid_exists(pid));
    // A new pool starts cleanly on the same machine (stale iceoryx2 resources are cleaned).
    let mut fresh = start(config("anneal/Counting-v0"));
    fresh.reset(&[Some(1)]).unwrap();
    let out = fresh.step(Actions::Box(&[2.0])).unwrap();
    assert_eq!(out.reward[0], 3.0);
}

#[test]
fn stuck_sidecar_times_out_with_a_clear_error() {
    let mut cfg = config("test/Slow-v0").env_kwargs(r#"{"sleep_s": 30}"#);
    cfg.imports.push("anneal_test_envs".into());
    cfg.reply_timeout = Duration::from_millis(800);
    let mut pool = start(cfg);
    pool.reset(&[Some(0)]).unwrap();
    let t0 = Instant::now();
    let err = pool.step(Actions::Box(&[0.0])).unwrap_err();
    let took = t0.elapsed();
    assert!(matches!(err, BridgeError::Timeout { .. }), "{err}");
    assert!(err.to_string().contains("did not answer STEP"), "{err}");
    assert!(
        took >= Duration::from_millis(800) && took < Duration::from_secs(3),
        "{took:?}"
    );
    let pid = pool.worker_pids()[0];
    let t0 = Instant::now();
    drop(pool);
    assert!(
        t0.elapsed() < Duration::from_secs(4),
        "drop took {:?}",
        t0.elapsed()
    );
    assert!(
        !pid_exists(pid),
        "a stuck sidecar must be killed and reaped on drop"
    );
}

#[test]
fn two_pools_at_once_never_see_each_others_messages() {
    let run = |seed: u64| {
        std::thread::spawn(move || {
            let mut pool = start(config("anneal/Counting-v0").workers(2).envs_per_worker(2));
            pool.reset(&[Some(seed); 4]).unwrap();
            for step in 0..300 {
                let a = vec![seed as f32; 4];
                let out = pool.step(Actions::Box(&a)).unwrap();
                for g in 0..4 {
                    assert_eq!(out.next_obs.f32()[g * 4], seed as f32, "step {step}");
                    assert_eq!(out.next_obs.f32()[g * 4 + 3], seed as f32, "step {step}");
                }
            }
            pool.run_id().to_string()
        })
    };
    let (a, b) = (run(1000), run(2000));
    let (a, b) = (a.join().unwrap(), b.join().unwrap());
    assert_ne!(a, b, "two pools must use different service names");
}

#[test]
fn bad_actions_get_their_errors() {
    let mut pool = start(config("anneal/Counting-v0").envs_per_worker(2));
    let err = pool.step(Actions::Box(&[0.0, 0.0])).unwrap_err();
    assert!(err.to_string().contains("not been reset"), "{err}");
    pool.reset(&[Some(0), Some(1)]).unwrap();
    let err = pool.step(Actions::Box(&[0.0])).unwrap_err();
    assert!(matches!(err, BridgeError::BadAction(_)), "{err}");
    assert!(
        err.to_string().contains("1 action values for 2 envs"),
        "{err}"
    );
    let err = pool.step(Actions::Discrete(&[0, 0])).unwrap_err();
    assert!(err.to_string().contains("Box action space"), "{err}");
    let err = pool.step(Actions::Box(&[0.0, f32::NAN])).unwrap_err();
    assert!(
        matches!(err, BridgeError::NonFiniteAction { env: 1, .. }),
        "{err}"
    );
    let err = pool.step(Actions::Box(&[f32::INFINITY, 0.0])).unwrap_err();
    assert!(
        matches!(err, BridgeError::NonFiniteAction { env: 0, .. }),
        "{err}"
    );
    // The pool still works after refused input.
    pool.step(Actions::Box(&[1.0, 1.0])).unwrap();
}

#[test]
fn sidecar_checks_actions_itself() {
    // With the Rust-side checks off, the sidecar's own checks answer with ERROR replies.
    let mut cfg = config("anneal/Counting-v0");
    cfg.validate_actions = false;
    let mut pool = start(cfg);
    pool.reset(&[Some(0)]).unwrap();
    let err = pool.step(Actions::Box(&[f32::NAN])).unwrap_err();
    match &err {
        BridgeError::Remote { code, .. } => assert_eq!(*code, 5, "{err}"),
        _ => panic!("expected a remote error, got {err}"),
    }
    pool.step(Actions::Box(&[1.0])).unwrap();

    let mut cfg = config("anneal/Noop-v0").env_kwargs(r#"{"act_dim": 0, "act_n": 3}"#);
    cfg.validate_actions = false;
    let mut pool = start(cfg);
    pool.reset(&[Some(0)]).unwrap();
    let err = pool.step(Actions::Discrete(&[3])).unwrap_err();
    assert!(matches!(err, BridgeError::Remote { code: 6, .. }), "{err}");
    pool.step(Actions::Discrete(&[2])).unwrap();
}

#[test]
fn discrete_out_of_range_is_refused_on_the_rust_side() {
    let mut pool = start(config("anneal/Noop-v0").env_kwargs(r#"{"act_dim": 0, "act_n": 3}"#));
    pool.reset(&[None]).unwrap();
    let err = pool.step(Actions::Discrete(&[-1])).unwrap_err();
    assert!(
        matches!(err, BridgeError::ActionOutOfRange { value: -1, .. }),
        "{err}"
    );
    let err = pool.step(Actions::Box(&[0.5])).unwrap_err();
    assert!(err.to_string().contains("Discrete action space"), "{err}");
}

#[test]
fn protocol_version_mismatch_and_garbage_are_refused_by_the_sidecar() {
    let mut pool = start(config("anneal/Counting-v0"));
    let mut msg = Vec::new();
    protocol::encode_empty(&mut msg, protocol::OP_SPEC, 99);
    msg[4..6].copy_from_slice(&7u16.to_le_bytes());
    let reply = pool.request_raw(0, &msg).unwrap();
    let h = Header::parse(&reply).unwrap();
    assert_eq!(h.op, protocol::OP_ERROR);
    let (code, text) = protocol::decode_error(&reply).unwrap();
    assert_eq!(code, 2, "{text}");
    assert!(
        text.contains('7') && text.contains('2'),
        "names both versions: {text}"
    );

    let reply = pool
        .request_raw(0, b"not a message at all, clearly")
        .unwrap();
    assert_eq!(protocol::decode_error(&reply).unwrap().0, 1);

    let mut msg = Vec::new();
    RequestWriter::new(&mut msg, 42, 5, 0).finish();
    let reply = pool.request_raw(0, &msg).unwrap();
    assert_eq!(protocol::decode_error(&reply).unwrap().0, 3);

    // STEP before any reset, straight to the sidecar.
    let mut msg = Vec::new();
    protocol::encode_step(&mut msg, 6, 1, protocol::ActionsRef::Box(&[0.0]));
    let reply = pool.request_raw(0, &msg).unwrap();
    assert_eq!(protocol::decode_error(&reply).unwrap().0, 9);

    // Reset of an env index the sidecar does not have.
    let mut msg = Vec::new();
    protocol::encode_reset(&mut msg, 7, &[(5, None)]);
    let reply = pool.request_raw(0, &msg).unwrap();
    assert_eq!(protocol::decode_error(&reply).unwrap().0, 8);
    // ... and the pool keeps working.
    pool.reset(&[Some(3)]).unwrap();
}

#[test]
fn unknown_env_id_is_a_clear_start_error() {
    let err = VecEnv::start(config("NoSuchEnv-v42"))
        .err()
        .expect("must fail");
    let msg = err.to_string();
    assert!(matches!(err, BridgeError::StartFailed { .. }), "{msg}");
    assert!(msg.contains("NoSuchEnv-v42"), "{msg}");
}

#[test]
fn missing_python_and_missing_package_are_clear_start_errors() {
    let mut cfg = config("anneal/Counting-v0");
    cfg.python = Some("/nonexistent/bin/python3".into());
    let err = VecEnv::start(cfg).err().expect("must fail");
    assert!(matches!(err, BridgeError::PythonNotFound { .. }), "{err}");
    assert!(err.to_string().contains("ANNEAL_PYTHON"), "{err}");

    // A Python without python-sim: the project's interpreter with site-packages disabled.
    let dir = std::env::temp_dir().join(format!("anneal-nosite-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let wrapper = dir.join("python");
    std::fs::write(
        &wrapper,
        format!(
            "#!/bin/sh\nexec {} -S \"$@\"\n",
            sim_bridge::default_python().display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&wrapper, std::fs::Permissions::from_mode(0o755)).unwrap();
    let mut cfg = PoolConfig::new("anneal/Counting-v0");
    cfg.python = Some(wrapper);
    let err = VecEnv::start(cfg).err().expect("must fail");
    std::fs::remove_dir_all(&dir).ok();
    let msg = err.to_string();
    assert!(matches!(err, BridgeError::StartFailed { .. }), "{msg}");
    assert!(msg.contains("does not have python-sim installed"), "{msg}");
}

#[test]
fn bad_pool_config_and_reset_requests_are_refused() {
    let err = VecEnv::start(config("anneal/Counting-v0").workers(0))
        .err()
        .unwrap();
    assert!(matches!(err, BridgeError::Config(_)), "{err}");
    let err = VecEnv::start(config("anneal/Counting-v0").env_kwargs("[1, 2]"))
        .err()
        .unwrap();
    assert!(err.to_string().contains("JSON object"), "{err}");
    let mut pool = start(config("anneal/Counting-v0").envs_per_worker(2));
    assert!(pool.reset(&[None]).is_err());
    assert!(pool.reset_envs(&[0, 0], &[None, None]).is_err());
    assert!(pool.reset_envs(&[2], &[None]).is_err());
}

#[test]
fn an_env_that_raises_is_reported_and_stops_the_pool() {
    let mut cfg = config("test/Raising-v0").envs_per_worker(2);
    cfg.imports.push("anneal_test_envs".into());
    let mut pool = start(cfg);
    pool.reset(&[None, None]).unwrap();
    pool.step(Actions::Box(&[-0.5, -0.5])).unwrap();
    let err = pool.step(Actions::Box(&[-0.5, 0.5])).unwrap_err();
    assert!(matches!(err, BridgeError::Remote { code: 7, .. }), "{err}");
    assert!(err.to_string().contains("the simulator exploded"), "{err}");
    // Env 0 was stepped and env 1 was not: the batch is lost, so the pool refuses to go on.
    let again = pool.step(Actions::Box(&[-0.5, -0.5])).unwrap_err();
    assert!(matches!(again, BridgeError::Closed(_)), "{again}");
}

#[test]
fn envpool_engine_serves_hopper_and_refuses_seeded_resets_unless_told() {
    use sim_bridge::Engine;
    let cfg = config("Hopper-v5")
        .envs_per_worker(3)
        .seed(4)
        .engine(Engine::Envpool);
    let mut pool = start(cfg.clone());
    let info = &pool.spec().info;
    assert!(
        info.contains(r#""engine": "envpool""#) && info.contains(r#""envpool": "1.2.5""#),
        "{info}"
    );
    assert_eq!(pool.spec().max_episode_steps, Some(1000));
    pool.reset(&[None; 3]).unwrap();
    let actions = vec![0.5f32; 3 * 3];
    let mut ends = 0;
    for _ in 0..200 {
        let out = pool.step(Actions::Box(&actions)).unwrap();
        for &g in &out.ended {
            ends += 1;
            assert!(out.terminated[g] || out.truncated[g]);
            // The next episode's first observation, not the final one.
            let row = |o: &[f32]| o[g * 11..(g + 1) * 11].to_vec();
            assert_ne!(row(out.obs.f32()), row(out.next_obs.f32()));
        }
    }
    assert!(
        ends > 0,
        "a constant action ends Hopper's episodes within 200 steps"
    );
    let err = pool.reset_envs(&[1], &[Some(9)]).unwrap_err().to_string();
    assert!(
        err.contains("take no seed") && err.contains("--engine gymnasium"),
        "{err}"
    );
    pool.close().unwrap();

    let mut pool = start(cfg.ignore_reset_seeds(true));
    pool.reset(&[Some(1), Some(2), None]).unwrap();
    pool.close().unwrap();
    let err = VecEnv::start(config("Ant-v5").engine(Engine::Envpool))
        .err()
        .expect("Ant-v5 is not served by --engine envpool")
        .to_string();
    assert!(err.contains("serves only Hopper-v5"), "{err}");
    let err = VecEnv::start(config("Hopper-v5").ignore_reset_seeds(true))
        .err()
        .expect("ignore_reset_seeds needs Engine::Envpool")
        .to_string();
    assert!(err.contains("is for Engine::Envpool"), "{err}");

    // Each sidecar's EnvPool threads: the cores divided among the workers unless set, and
    // what the sidecar reports it started.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let two = config("Hopper-v5")
        .workers(2)
        .envs_per_worker(4)
        .engine(Engine::Envpool);
    assert_eq!(two.sidecar_engine_threads(), Some((cores / 2).clamp(1, 4)));
    assert_eq!(config("Hopper-v5").sidecar_engine_threads(), None);
    // The client blocks rather than spins while EnvPool's threads step a batch.
    assert_eq!(two.wait_policy(), sim_bridge::SpinPolicy::Block);
    let fixed = sim_bridge::SpinPolicy::Fixed(std::time::Duration::from_micros(30));
    let mut pinned = two.clone();
    pinned.spin = fixed;
    assert_eq!(pinned.wait_policy(), fixed);
    assert_eq!(
        config("Hopper-v5").wait_policy(),
        sim_bridge::SpinPolicy::default()
    );
    let pool = start(
        config("Hopper-v5")
            .envs_per_worker(3)
            .engine(Engine::Envpool)
            .engine_threads(1),
    );
    assert!(
        pool.spec().info.contains(r#""envpool_num_threads": 1"#),
        "{}",
        pool.spec().info
    );
    pool.close().unwrap();
    let err = VecEnv::start(config("Hopper-v5").engine_threads(2))
        .err()
        .expect("engine_threads needs Engine::Envpool")
        .to_string();
    assert!(
        err.contains("engine_threads is for Engine::Envpool"),
        "{err}"
    );
}

#[test]
fn step_some_holds_envs_and_the_held_ones_go_on_where_they_were() {
    // Counting-v0: obs [seed, e, t, a]; episodes of 2 steps terminate (even e) or are
    // truncated at 3 (odd e).
    let mut pool = start(
        config("anneal/Counting-v0")
            .workers(2)
            .envs_per_worker(2)
            .env_kwargs(r#"{"term_len": 2, "trunc_len": 3}"#),
    );
    let seeds: Vec<Option<u64>> = (0..4).map(|g| Some(10 + g)).collect();
    pool.reset(&seeds).unwrap();
    let row = |o: &[f32], g: usize| o[g * 4..g * 4 + 4].to_vec();
    // Env 0 steps; env 1 is held beside it; worker 1's envs are all held (no request).
    let out = pool
        .step_some(
            Actions::Box(&[1.0, 0.0, 0.0, 0.0]),
            &[true, false, false, false],
        )
        .unwrap();
    assert_eq!(row(out.next_obs.f32(), 0), [10.0, 0.0, 1.0, 1.0]);
    for g in 1..4 {
        let start = [10.0 + g as f32, 0.0, 0.0, 0.0];
        assert_eq!(row(out.next_obs.f32(), g), start, "held env {g}: next_obs");
        assert_eq!(row(out.obs.f32(), g), start, "held env {g}: obs");
        assert_eq!(
            (out.reward[g], out.terminated[g], out.truncated[g]),
            (0.0, false, false),
            "held env {g}"
        );
    }
    assert_eq!(out.reward[0], 1.0 + 1.0);
    // Env 0 terminates at t = 2 inside a STEP_SOME: reset at once, as in a STEP.
    let out = pool
        .step_some(
            Actions::Box(&[2.0, 0.0, 0.0, 0.0]),
            &[true, false, true, false],
        )
        .unwrap();
    assert!(out.terminated[0] && out.ended == vec![0], "{:?}", out.ended);
    assert_eq!(row(out.next_obs.f32(), 0), [10.0, 0.0, 2.0, 2.0]);
    assert_eq!(row(out.obs.f32(), 0), [10.0, 1.0, 0.0, 0.0]);
    assert_eq!(row(out.next_obs.f32(), 2), [12.0, 0.0, 1.0, 0.0]);
    assert_eq!(row(out.obs.f32(), 1), [11.0, 0.0, 0.0, 0.0]);
    // A STEP of all: the held envs take their first step now.
    let out = pool.step(Actions::Box(&[0.0; 4])).unwrap();
    assert_eq!(row(out.next_obs.f32(), 1), [11.0, 0.0, 1.0, 0.0]);
    assert_eq!(row(out.next_obs.f32(), 3), [13.0, 0.0, 1.0, 0.0]);
    assert_eq!(row(out.next_obs.f32(), 0), [10.0, 1.0, 1.0, 0.0]);
    assert!(out.terminated[2], "env 2's second step ends its episode");

    // Bad masks: the wrong length on the Rust side; straight to the sidecar, a byte that is
    // not 0 or 1 and a mask with no env active.
    let err = pool
        .step_some(Actions::Box(&[0.0; 4]), &[true; 3])
        .unwrap_err()
        .to_string();
    assert!(err.contains("mask of 3 for 4 envs"), "{err}");
    for (mask, what) in [([1u8, 2], "neither 0 nor 1"), ([0, 0], "no env active")] {
        let mut msg = Vec::new();
        protocol::encode_step_some(
            &mut msg,
            50,
            2,
            protocol::ActionsRef::Box(&[0.0, 0.0]),
            &[true, true],
        );
        let len = msg.len();
        msg[len - 2..].copy_from_slice(&mask);
        let reply = pool.request_raw(0, &msg).unwrap();
        let (code, text) = protocol::decode_error(&reply).unwrap();
        assert_eq!(code, 4, "{text}");
        assert!(text.contains(what), "{text}");
    }
    pool.close().unwrap();
}
