//! The preprocessed Atari env end to end: sidecars with `"preprocess": "dqn"` (one 84 × 84 u8
//! frame per env and step), stacks of 4 rebuilt on the Rust side by `FrameStacker`, against
//! gymnasium's own `FrameStackObservation(AtariPreprocessing(...), 4, padding_type="reset")`
//! stepped in-process (`python -m anneal_sim.replay --stack 4`) with the same seeds and
//! actions. Every stack, reward and episode-end flag must be equal, across episode ends.

use anneal_datasets::frames::{FrameStacker, FRAME_LEN, OBS_LEN, SIDE, STACK};
use sim_bridge::{ActionSpace, Actions, ObsBuf, ObsDtype, VecEnv};
use std::process::{Child, Command};

/// One in-process step: (stack after the step, reward, terminated, truncated, stack of the
/// next episode's first observation if this one ended).
type Step = (Vec<u8>, f64, bool, bool, Option<Vec<u8>>);

struct Reference {
    first: Vec<u8>,
    steps: Vec<Step>,
}

fn spawn_replay(
    env_id: &str,
    kwargs: &str,
    seed: u64,
    actions: &[i64],
    dir: &std::path::Path,
) -> Child {
    let act_path = dir.join(format!("actions-{seed}.bin"));
    let raw: Vec<u8> = actions.iter().flat_map(|a| a.to_le_bytes()).collect();
    std::fs::write(&act_path, raw).unwrap();
    Command::new(sim_bridge::default_python())
        .args([
            "-m",
            "anneal_sim.replay",
            "--env",
            env_id,
            "--seed",
            &seed.to_string(),
        ])
        .args(["--env-kwargs", kwargs, "--stack", &STACK.to_string()])
        .arg("--actions")
        .arg(&act_path)
        .arg("--out")
        .arg(dir.join(format!("out-{seed}.bin")))
        .spawn()
        .expect("could not run python")
}

fn parse_replay(raw: &[u8], steps: usize) -> Reference {
    let mut at = 0;
    let mut take = |n: usize| {
        let s = raw[at..at + n].to_vec();
        at += n;
        s
    };
    let first = take(OBS_LEN);
    let mut out = Vec::with_capacity(steps);
    for _ in 0..steps {
        let obs = take(OBS_LEN);
        let r = f64::from_le_bytes(take(8).try_into().unwrap());
        let flags = take(2);
        let (term, trunc) = (flags[0] == 1, flags[1] == 1);
        let reset = (term || trunc).then(|| take(OBS_LEN));
        out.push((obs, r, term, trunc, reset));
    }
    assert_eq!(at, raw.len(), "replay wrote more than expected");
    Reference { first, steps: out }
}

fn frame(obs: &ObsBuf, g: usize) -> &[u8] {
    &obs.u8()[g * FRAME_LEN..(g + 1) * FRAME_LEN]
}

/// The first byte where two stacks differ, as (frame of the stack, row, column).
fn first_diff(a: &[u8], b: &[u8]) -> Option<(usize, usize, usize)> {
    let i = a.iter().zip(b).position(|(x, y)| x != y)?;
    Some((i / FRAME_LEN, (i % FRAME_LEN) / SIDE, i % SIDE))
}

#[test]
#[allow(clippy::needless_range_loop)]
fn pong_frames_stacked_on_the_rust_side_equal_gymnasium_frame_stack() {
    let (env_id, w, n, seed, steps) = ("ALE/Pong-v5", 2, 2, 21u64, 240usize);
    // 400 emulator frames: about 95 agent steps of 4 frames (the reset no-ops count too), so
    // every env is truncated at least twice inside the test.
    let extra = serde_json::json!({"max_episode_steps": 400});
    let cfg = anneal_atari::env::pool_config(env_id, w, n, seed, Some(&extra));
    let kwargs = cfg.env_kwargs.clone().unwrap();
    assert!(kwargs.contains(r#""preprocess":"dqn""#), "{kwargs}");
    let mut pool = VecEnv::start(cfg).unwrap_or_else(|e| panic!("pool failed to start: {e}"));
    let total = w * n;
    let spec = pool.spec().clone();
    assert_eq!(spec.obs.dtype, ObsDtype::U8);
    assert_eq!(spec.obs.shape, vec![SIDE, SIDE]);
    let n_actions = match spec.action {
        ActionSpace::Discrete { n, start: 0 } => n,
        ref other => panic!("Pong must have a Discrete action space from 0, got {other:?}"),
    };
    assert_eq!(n_actions, 6);

    // Unseeded first resets: env g uses seed + g, whatever the split over workers.
    let mut stacker = FrameStacker::new(total);
    let first = pool.reset(&vec![None; total]).unwrap().clone();
    for g in 0..total {
        stacker.reset(g, frame(&first, g));
    }
    let mut firsts: Vec<Vec<u8>> = (0..total).map(|g| stacker.stack(g).to_vec()).collect();
    // Fixed actions, different per env and step, every action of the game.
    let actions: Vec<Vec<i64>> = (0..steps)
        .map(|t| {
            (0..total)
                .map(|g| ((t * 7 + g * 3 + t / 5) as i64) % n_actions)
                .collect()
        })
        .collect();
    let mut bridge: Vec<Vec<Step>> = vec![Vec::with_capacity(steps); total];
    for (t, a) in actions.iter().enumerate() {
        let out = pool.step(Actions::Discrete(a)).unwrap();
        for g in 0..total {
            let ended = out.terminated[g] || out.truncated[g];
            assert_eq!(out.ended.contains(&g), ended, "step {t} env {g}");
            // The transition's s' is the true final frame; then the next episode starts.
            stacker.push(g, frame(&out.next_obs, g));
            let next = stacker.stack(g).to_vec();
            let reset = ended.then(|| {
                stacker.reset(g, frame(&out.obs, g));
                stacker.stack(g).to_vec()
            });
            bridge[g].push((
                next,
                out.reward[g],
                out.terminated[g],
                out.truncated[g],
                reset,
            ));
        }
        let all = stacker.all();
        assert_eq!(all.len(), total * OBS_LEN);
        for g in 0..total {
            assert!(
                all[g * OBS_LEN..(g + 1) * OBS_LEN] == *stacker.stack(g),
                "all() row {g}"
            );
        }
    }
    pool.close().unwrap();

    let dir = crate::util::tempdir().unwrap();
    let children: Vec<Child> = (0..total)
        .map(|g| {
            let acts: Vec<i64> = actions.iter().map(|a| a[g]).collect();
            spawn_replay(env_id, &kwargs, seed + g as u64, &acts, dir.path())
        })
        .collect();
    for (g, mut child) in children.into_iter().enumerate() {
        let status = child.wait().unwrap();
        assert!(status.success(), "replay of env {g} failed: {status}");
        let raw = std::fs::read(dir.path().join(format!("out-{}.bin", seed + g as u64))).unwrap();
        let reference = parse_replay(&raw, steps);
        let first = std::mem::take(&mut firsts[g]);
        assert!(
            first == reference.first,
            "env {g}: first stack differs at {:?}",
            first_diff(&first, &reference.first)
        );
        // The reset stack is the reset frame four times (padding_type="reset").
        assert!(first.chunks(FRAME_LEN).all(|f| f == &first[..FRAME_LEN]));
        let (mut truncations, mut distinct) = (0, 0);
        for (t, (b, r)) in bridge[g].iter().zip(&reference.steps).enumerate() {
            let ctx = format!("{env_id} env {g} step {t}");
            assert!(
                b.0 == r.0,
                "{ctx}: stack after the step differs at {:?}",
                first_diff(&b.0, &r.0)
            );
            assert_eq!(
                (b.1, b.2, b.3),
                (r.1, r.2, r.3),
                "{ctx}: reward, terminated, truncated"
            );
            match (&b.4, &r.4) {
                (Some(x), Some(y)) => {
                    assert!(
                        x == y,
                        "{ctx}: next episode's first stack differs at {:?}",
                        first_diff(x, y)
                    )
                }
                (None, None) => {}
                _ => panic!("{ctx}: episode end on one side only"),
            }
            truncations += b.3 as usize;
            // The stack really moves: its four frames are not all the same picture.
            distinct += b.0.chunks(FRAME_LEN).any(|f| f != &b.0[..FRAME_LEN]) as usize;
        }
        assert!(
            truncations >= 2,
            "env {g}: the test should cross episode ends, saw {truncations}"
        );
        assert!(
            distinct > steps / 2,
            "env {g}: the stacks hardly change ({distinct} of {steps})"
        );
    }
}
