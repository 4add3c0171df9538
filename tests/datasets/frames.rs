//! Atari frame datasets: stacks rebuilt from single frames are exact (episode boundaries
//! included) and equal gymnasium's `FrameStackObservation(padding_type="reset")`; the file
//! format round-trips and refuses truncated, corrupted, wrong-version and foreign files; the
//! sampler's terminal flags, rows, determinism and allocation.

use crate::util::datasets as common;

use anneal_datasets::format::Metadata;
use anneal_datasets::frames::{
    frame_return_stats, split_by_episode, FrameBatch, FrameBuilder, FrameDataset, FrameSampler,
    FrameStacker, FRAMES_VERSION, FRAME_LEN, OBS_LEN, STACK,
};
use anneal_datasets::{DatasetError, FormatError};
use std::process::Command;

const N_ACTIONS: u32 = 6;

fn meta() -> Metadata {
    Metadata {
        env_id: "ALE/Test-v5".into(),
        obs_shape: vec![],
        act_shape: vec![],
        act_low: vec![],
        act_high: vec![],
        max_episode_steps: Some(27_000),
        source: "test".into(),
        command: "cargo test --test frames".into(),
        alpha: None,
        seed: Some(11),
        policy_hashes: vec![("dqn".into(), "f00d".into())],
        behavior_std: None,
        anneal_version: "test".into(),
        created_unix: 1,
        extra: vec![("frameskip".into(), "4".into())],
    }
}

/// Frame `k` of episode `e`: bytes 0 and 1 are `e` and `k`, the rest a pattern of both, so
/// any two frames of the test differ in their first two bytes.
fn frame(e: usize, k: usize) -> Vec<u8> {
    let mut f: Vec<u8> = (0..FRAME_LEN)
        .map(|p| ((p * 7 + e * 97 + k * 13) % 256) as u8)
        .collect();
    f[0] = e as u8;
    f[1] = k as u8;
    f
}

/// How episode `e` of [`LENGTHS`] ends.
fn ending(e: usize) -> (bool, bool) {
    match e {
        0 | 2 => (true, false), // terminated
        1 => (false, true),     // truncated (time limit)
        _ => (false, false),    // still running: cut off by `finish`
    }
}

const LENGTHS: [usize; 4] = [1, 2, 3, 7];

fn action(e: usize, k: usize) -> u32 {
    ((e * 5 + k) % N_ACTIONS as usize) as u32
}
fn reward(e: usize, k: usize) -> f32 {
    e as f32 + 0.5 * k as f32
}

/// Episodes of lengths 1, 2, 3, 7: terminated, truncated, terminated, and open at `finish`.
fn build() -> FrameDataset {
    let mut b = FrameBuilder::new(meta(), N_ACTIONS);
    for (e, &len) in LENGTHS.iter().enumerate() {
        b.begin_episode(&frame(e, 0), Some(100 + e as u64), Some(0.2));
        let (term, trunc) = ending(e);
        for k in 1..=len {
            let last = k == len;
            b.push(
                action(e, k - 1),
                reward(e, k - 1),
                &frame(e, k),
                last && term,
                last && trunc,
            );
        }
    }
    assert_eq!(b.len(), LENGTHS.iter().sum::<usize>());
    b.finish()
}

/// The stack ending at frame `newest` of episode `e`, computed from the definition.
fn expected_stack(e: usize, newest: usize) -> Vec<u8> {
    (0..STACK)
        .flat_map(|j| frame(e, (newest + j).saturating_sub(STACK - 1)))
        .collect()
}

/// (episode, frame index) of each frame of a stack, from the frames' first two bytes.
fn decode(stack: &[u8]) -> Vec<(u8, u8)> {
    stack.chunks(FRAME_LEN).map(|f| (f[0], f[1])).collect()
}

#[test]
fn builder_fills_episode_table_and_columns() {
    let ds = build();
    ds.check_consistent().unwrap();
    assert_eq!(ds.meta.obs_shape, vec![4, 84, 84]);
    assert_eq!(ds.len(), 13);
    assert_eq!(ds.n_frames(), 13 + 4);
    let (mut start, mut first) = (0u64, 0u64);
    for (e, &len) in LENGTHS.iter().enumerate() {
        let ep = &ds.episodes[e];
        let ret: f64 = (0..len).map(|k| reward(e, k) as f64).sum();
        assert_eq!(ep.id, e as u32);
        assert_eq!(
            (ep.start, ep.first_frame, ep.len),
            (start, first, len as u32)
        );
        assert_eq!(ep.ret, ret);
        assert_eq!((ep.seed, ep.epsilon), (Some(100 + e as u64), Some(0.2)));
        assert_eq!(ep.complete, e != 3, "episode {e}");
        for t in 0..len {
            let i = start as usize + t;
            assert_eq!((ds.episode[i], ds.step[i]), (e as u32, t as u32));
            assert_eq!(ds.frame_of[i], first + t as u64);
            assert_eq!(ds.actions[i], action(e, t));
            assert_eq!(ds.rewards[i], reward(e, t));
            let last = t + 1 == len;
            let (term, trunc) = ending(e);
            // The episode cut off by `finish` ends truncated, as a time limit would end it.
            assert_eq!(
                (ds.terminated[i], ds.truncated[i]),
                (last && term, last && (trunc || e == 3))
            );
        }
        assert_eq!(ds.frame(first as usize), &frame(e, 0)[..]);
        assert_eq!(ds.frame((first as usize) + len), &frame(e, len)[..]);
        start += len as u64;
        first += len as u64 + 1;
    }
    let stats = frame_return_stats(&ds);
    assert_eq!((stats.episodes, stats.incomplete), (3, 1));
    assert_eq!((stats.terminations, stats.truncations), (2, 1));
    let rets: Vec<f64> = (0..3)
        .map(|e| (0..LENGTHS[e]).map(|k| reward(e, k) as f64).sum())
        .collect();
    assert_eq!(rets, vec![0.0, 2.5, 7.5]);
    let mean = rets.iter().sum::<f64>() / 3.0;
    assert!((stats.mean - mean).abs() < 1e-12, "{stats:?}");
}

#[test]
fn builder_edge_cases() {
    // An episode begun without any step is dropped (its frame too); beginning an episode
    // while one is open closes that one as incomplete.
    let mut b = FrameBuilder::new(meta(), N_ACTIONS);
    b.begin_episode(&frame(9, 0), None, None);
    b.begin_episode(&frame(0, 0), None, None);
    b.push(1, 1.0, &frame(0, 1), false, false);
    b.begin_episode(&frame(1, 0), None, None);
    b.push(2, 1.0, &frame(1, 1), true, false);
    b.begin_episode(&frame(9, 1), None, None);
    let ds = b.finish();
    ds.check_consistent().unwrap();
    assert_eq!(ds.n_frames(), 4);
    assert_eq!(ds.episodes.len(), 2);
    assert!(!ds.episodes[0].complete && ds.episodes[1].complete);
    assert!(
        ds.truncated[0] && !ds.terminated[0],
        "the cut episode ends truncated"
    );
    assert_eq!(ds.episodes[1].first_frame, 2);
    assert_eq!(decode(ds.frame(0)), vec![(0, 0)]);
}

#[test]
#[should_panic(expected = "a preprocessed frame is 84×84 = 7056")]
fn builder_refuses_wrong_frame_length() {
    let mut b = FrameBuilder::new(meta(), N_ACTIONS);
    b.begin_episode(&frame(0, 0), None, None);
    b.push(0, 0.0, &[0u8; 84 * 83], false, false);
}

#[test]
#[should_panic(expected = "call begin_episode first")]
fn builder_refuses_steps_after_the_end() {
    let mut b = FrameBuilder::new(meta(), N_ACTIONS);
    b.begin_episode(&frame(0, 0), None, None);
    b.push(0, 0.0, &frame(0, 1), true, false);
    b.push(0, 0.0, &frame(0, 2), false, false);
}

#[test]
fn stacks_are_exact_at_episode_boundaries() {
    let ds = build();
    let mut obs = vec![0u8; OBS_LEN];
    let mut next = vec![0u8; OBS_LEN];
    for (e, &len) in LENGTHS.iter().enumerate() {
        for t in 0..len {
            let i = ds.episodes[e].start as usize + t;
            ds.obs_into(i, &mut obs);
            ds.next_obs_into(i, &mut next);
            assert!(
                obs == expected_stack(e, t),
                "obs of episode {e} step {t}: {:?}",
                decode(&obs)
            );
            assert!(
                next == expected_stack(e, t + 1),
                "next_obs of episode {e} step {t}: {:?}",
                decode(&next)
            );
            // spelled out, for the first steps
            let e8 = e as u8;
            if t == 0 {
                assert_eq!(decode(&obs), vec![(e8, 0); 4]);
                assert_eq!(decode(&next), vec![(e8, 0), (e8, 0), (e8, 0), (e8, 1)]);
            }
            if t == 2 {
                assert_eq!(decode(&obs), vec![(e8, 0), (e8, 0), (e8, 1), (e8, 2)]);
                assert_eq!(decode(&next), vec![(e8, 0), (e8, 1), (e8, 2), (e8, 3)]);
            }
            if t == 5 {
                assert_eq!(decode(&obs), vec![(e8, 2), (e8, 3), (e8, 4), (e8, 5)]);
            }
            // never a frame of another episode
            assert!(decode(&obs)
                .iter()
                .chain(&decode(&next))
                .all(|&(f, _)| f == e8));
        }
    }
}

#[test]
fn stacker_matches_the_dataset() {
    // Env 0 plays episode 3 (7 steps) while env 1 plays episodes 0, 1, 2 (1 + 2 + 3 steps,
    // reset in between), in lockstep: the envs' stacks must not mix.
    let ds = build();
    let mut st = FrameStacker::new(2);
    assert_eq!(st.all().len(), 2 * OBS_LEN);
    let mut buf = vec![0u8; OBS_LEN];
    let mut env1: Vec<(usize, usize)> = Vec::new(); // (episode, frame) env 1 shows per tick
    for (e, &len) in LENGTHS[..3].iter().enumerate() {
        env1.extend((0..=len).map(|k| (e, k)));
    }
    for (tick, &(e1, k1)) in env1.iter().enumerate() {
        // env 0: episode 3, frame `tick` (its 7 steps are 8 frames; stop after them)
        if tick == 0 {
            st.reset(0, &frame(3, 0));
        } else if tick <= LENGTHS[3] {
            st.push(0, &frame(3, tick));
        }
        if k1 == 0 {
            st.reset(1, &frame(e1, 0));
        } else {
            st.push(1, &frame(e1, k1));
        }
        for (g, (e, k)) in [(0, (3, tick.min(LENGTHS[3]))), (1, (e1, k1))] {
            let s = st.stack(g);
            assert_eq!(
                s,
                &expected_stack(e, k)[..],
                "env {g} tick {tick}: {:?}",
                decode(s)
            );
            assert_eq!(&st.all()[g * OBS_LEN..(g + 1) * OBS_LEN], s);
            let start = ds.episodes[e].start as usize;
            if k < LENGTHS[e] {
                ds.obs_into(start + k, &mut buf);
                assert!(buf == s, "env {g}: obs of episode {e} step {k}");
            }
            if k > 0 {
                ds.next_obs_into(start + k - 1, &mut buf);
                assert!(buf == s, "env {g}: next_obs of episode {e} step {}", k - 1);
            }
        }
    }
}

#[test]
fn round_trip_is_lossless() {
    let dir = crate::util::tempdir().unwrap();
    let path = dir.path().join("d.annealfr");
    let ds = build();
    ds.save(&path).unwrap();
    let back = FrameDataset::load(&path).unwrap();
    assert!(back == ds, "loaded dataset differs");
    assert_eq!(back.episodes, ds.episodes);
    assert_eq!(back.meta, ds.meta);
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[..8], b"ANNEALFR");
    // the frames column is stored once, 64-byte aligned
    let at = find(&bytes, &ds.frames).expect("the frames column is in the file");
    assert_eq!(at % 64, 0);
    assert!(
        bytes.len() < ds.frames.len() + 4096,
        "{} bytes",
        bytes.len()
    );
    // no temporary file is left behind by the atomic write
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    // an inconsistent dataset is not written
    let mut broken = ds.clone();
    broken.frame_of[3] += 1;
    let err = broken
        .save(&dir.path().join("broken.annealfr"))
        .unwrap_err();
    assert!(matches!(err, DatasetError::Data(_)), "{err}");
    assert!(err.to_string().contains("row 3"), "{err}");
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[test]
fn truncated_corrupted_wrong_version_and_foreign_files_are_refused() {
    let dir = crate::util::tempdir().unwrap();
    let path = dir.path().join("d.annealfr");
    let ds = build();
    ds.save(&path).unwrap();
    let good = std::fs::read(&path).unwrap();
    let bad = dir.path().join("bad.annealfr");
    let load = |b: &[u8]| {
        std::fs::write(&bad, b).unwrap();
        FrameDataset::load(&bad).unwrap_err()
    };

    // truncated: inside the frames column (the last one), inside the header, the preamble
    let err = load(&good[..good.len() - 10]);
    match &err {
        DatasetError::Format(FormatError::Truncated {
            what, needed, len, ..
        }) => {
            assert_eq!(what, "column frames");
            assert_eq!((*needed, *len), (good.len() as u64, good.len() as u64 - 10));
        }
        other => panic!("expected Truncated, got {other:?}"),
    }
    assert!(err.to_string().contains("truncated"), "{err}");
    let err = load(&good[..40]);
    assert!(
        matches!(&err, DatasetError::Format(FormatError::Truncated { what, .. }) if what == "the header"),
        "{err}"
    );
    let err = load(&good[..20]);
    assert!(
        matches!(&err, DatasetError::Format(FormatError::Truncated { what, .. }) if what == "the preamble"),
        "{err}"
    );

    // a flipped byte in the frames column
    let at = find(&good, &ds.frames).unwrap();
    let mut b = good.clone();
    b[at + ds.frames.len() / 2] ^= 0x40;
    let err = load(&b);
    assert!(
        matches!(&err, DatasetError::Format(FormatError::Corrupted { what, stored, computed, .. })
            if what == "column frames" && stored != computed),
        "{err}"
    );
    assert!(err.to_string().contains("corrupted"), "{err}");

    // a flipped byte in the header
    let mut b = good.clone();
    b[40] ^= 0x01;
    let err = load(&b);
    assert!(
        matches!(&err, DatasetError::Format(FormatError::Corrupted { what, .. }) if what == "the header"),
        "{err}"
    );
    assert!(err.to_string().contains("checksum of the header"), "{err}");

    // another version
    let mut b = good.clone();
    b[8..12].copy_from_slice(&(FRAMES_VERSION + 1).to_le_bytes());
    let err = load(&b);
    assert!(
        matches!(&err, DatasetError::Format(FormatError::Version { found, .. }) if *found == FRAMES_VERSION + 1),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains(&format!("reads version {FRAMES_VERSION}")),
        "{err}"
    );

    // foreign files: wrong magic, and an anneal vector dataset
    let err = load(b"PK\x03\x04 this is a zip file, not a dataset");
    assert!(
        matches!(&err, DatasetError::Format(FormatError::NotADataset { found, .. }) if found == b"PK\x03\x04 thi"),
        "{err}"
    );
    let vec_path = dir.path().join("v.anneal");
    common::synthetic(2).save(&vec_path).unwrap();
    let err = FrameDataset::load(&vec_path).unwrap_err();
    assert!(matches!(err, DatasetError::Unsupported(_)), "{err}");
    assert!(err.to_string().contains("vector dataset"), "{err}");
    let err = FrameDataset::load(&dir.path().join("missing.annealfr")).unwrap_err();
    assert!(matches!(err, DatasetError::Io { .. }), "{err}");

    // the intact file still loads
    assert!(FrameDataset::load(&path).unwrap() == ds);
}

#[test]
fn sampler_flags_rows_determinism_and_no_allocation() {
    let ds = build();
    let mut batch = FrameBatch::new(16);
    let ptrs = |b: &FrameBatch| {
        (
            (b.obs.as_ptr() as usize, b.obs.capacity()),
            (b.next_obs.as_ptr() as usize, b.next_obs.capacity()),
            (b.actions.as_ptr() as usize, b.actions.capacity()),
            (b.rewards.as_ptr() as usize, b.rewards.capacity()),
            (b.terminal.as_ptr() as usize, b.terminal.capacity()),
            (b.index.as_ptr() as usize, b.index.capacity()),
        )
    };
    let before = ptrs(&batch);
    let mut s = FrameSampler::new(&ds, 5);
    let (mut saw_term, mut saw_trunc) = (0, 0);
    let mut seen = vec![false; ds.len()];
    let mut buf = vec![0u8; OBS_LEN];
    for _ in 0..50 {
        s.sample_into(&ds, &mut batch);
        assert_eq!(ptrs(&batch), before, "the batch was reallocated");
        for k in 0..batch.size {
            let i = batch.index[k] as usize;
            seen[i] = true;
            let want = if ds.terminated[i] { 1.0 } else { 0.0 };
            assert_eq!(batch.terminal[k], want, "row {i}");
            saw_term += ds.terminated[i] as usize;
            saw_trunc += ds.truncated[i] as usize;
            assert_eq!(batch.actions[k], ds.actions[i]);
            assert_eq!(batch.rewards[k], ds.rewards[i]);
            ds.obs_into(i, &mut buf);
            assert!(
                batch.obs[k * OBS_LEN..(k + 1) * OBS_LEN] == buf[..],
                "obs of row {i}"
            );
            ds.next_obs_into(i, &mut buf);
            assert!(
                batch.next_obs[k * OBS_LEN..(k + 1) * OBS_LEN] == buf[..],
                "next_obs of row {i}"
            );
        }
    }
    assert!(saw_term > 0 && saw_trunc > 0, "{saw_term} {saw_trunc}");
    assert!(
        seen.iter().all(|&x| x),
        "800 draws over 13 rows missed one: {seen:?}"
    );
    // truncation is not terminal: the truncated row is sampled with terminal 0
    let trunc_row = ds.truncated.iter().position(|&t| t).unwrap();
    let mut one = FrameSampler::over([trunc_row as u32], 1);
    let mut b1 = FrameBatch::new(2);
    one.sample_into(&ds, &mut b1);
    assert_eq!(b1.index, vec![trunc_row as u32; 2]);
    assert_eq!(b1.terminal, vec![0.0; 2]);

    // deterministic for a seed, different for another
    let draw = |seed: u64| {
        let mut s = FrameSampler::new(&ds, seed);
        let mut b = FrameBatch::new(32);
        let mut out = Vec::new();
        for _ in 0..3 {
            s.sample_into(&ds, &mut b);
            out.extend_from_slice(&b.index);
        }
        out
    };
    assert_eq!(draw(7), draw(7));
    assert_ne!(draw(7), draw(8));

    // a split by episode, and sampling over its training rows only
    let (train, val) = split_by_episode(&ds, 0.25, 3);
    assert_eq!(train.len() + val.len(), ds.len());
    let val_eps: std::collections::BTreeSet<u32> =
        val.iter().map(|&i| ds.episode[i as usize]).collect();
    assert_eq!(val_eps.len(), 1, "{val:?}");
    let e = *val_eps.iter().next().unwrap() as usize;
    assert_eq!(val.len(), LENGTHS[e]);
    assert!(train.iter().all(|&i| ds.episode[i as usize] as usize != e));
    assert_eq!(split_by_episode(&ds, 0.25, 3), (train.clone(), val.clone()));
    let mut s = FrameSampler::over(train.iter().copied(), 9);
    assert_eq!(s.rows(), &train[..]);
    for _ in 0..20 {
        s.sample_into(&ds, &mut batch);
        for &i in &batch.index {
            assert!(train.contains(&i) && !val.contains(&i), "row {i}");
        }
    }
}

/// A tiny env whose reset shows frame 0 of its episode and whose step `k` shows frame `k`,
/// terminating after the episode's length, through one `FrameStackObservation` wrapper over
/// all episodes; writes the frames served and the wrapper's stacks, in order.
const GYM_SCRIPT: &str = r#"
import sys, json
import numpy as np
import gymnasium as gym
from gymnasium.wrappers import FrameStackObservation

lengths = json.loads(sys.argv[1])
frames_out, stacks_out = sys.argv[2], sys.argv[3]
rng = np.random.default_rng(1234)
episodes = [rng.integers(0, 256, size=(L + 1, 84, 84), dtype=np.uint8) for L in lengths]
for e, fr in enumerate(episodes):
    fr[:, 0, 0] = e
    fr[:, 0, 1] = np.arange(len(fr))

class Served(gym.Env):
    def __init__(self):
        self.observation_space = gym.spaces.Box(0, 255, (84, 84), np.uint8)
        self.action_space = gym.spaces.Discrete(2)
        self.e = -1
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.e += 1
        self.k = 0
        return episodes[self.e][0].copy(), {}
    def step(self, action):
        self.k += 1
        done = self.k == lengths[self.e]
        return episodes[self.e][self.k].copy(), 1.0, done, False, {}

env = FrameStackObservation(Served(), 4, padding_type="reset")
assert env.observation_space.shape == (4, 84, 84), env.observation_space
frames, stacks = [], []
for e, L in enumerate(lengths):
    obs, _ = env.reset()
    frames.append(episodes[e][0]); stacks.append(np.asarray(obs))
    for k in range(1, L + 1):
        obs, _, term, trunc, _ = env.step(0)
        assert term == (k == L) and not trunc
        frames.append(episodes[e][k]); stacks.append(np.asarray(obs))
np.stack(frames).astype(np.uint8).tofile(frames_out)
np.stack(stacks).astype(np.uint8).tofile(stacks_out)
print(len(stacks))
"#;

#[test]
fn stacks_equal_gymnasium_frame_stack_observation() {
    let dir = crate::util::tempdir().unwrap();
    let lengths = [1usize, 2, 3, 7, 5];
    let (frames_path, stacks_path) = (dir.path().join("frames.raw"), dir.path().join("stacks.raw"));
    let out = Command::new(sim_bridge::default_python())
        .arg("-c")
        .arg(GYM_SCRIPT)
        .arg(serde_json::to_string(&lengths).unwrap())
        .arg(&frames_path)
        .arg(&stacks_path)
        .output()
        .expect("run the venv's python");
    assert!(
        out.status.success(),
        "gymnasium script failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let total: usize = lengths.iter().map(|l| l + 1).sum();
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        total.to_string()
    );
    let frames = std::fs::read(&frames_path).unwrap();
    let stacks = std::fs::read(&stacks_path).unwrap();
    assert_eq!(frames.len(), total * FRAME_LEN);
    assert_eq!(stacks.len(), total * OBS_LEN);
    let fr = |j: usize| &frames[j * FRAME_LEN..(j + 1) * FRAME_LEN];
    let gym = |j: usize| &stacks[j * OBS_LEN..(j + 1) * OBS_LEN];

    // the same frames into a FrameStacker (one env, reset between episodes) and a builder
    let mut st = FrameStacker::new(1);
    let mut b = FrameBuilder::new(meta(), 2);
    let mut at = 0;
    for &len in &lengths {
        st.reset(0, fr(at));
        assert_eq!(st.stack(0), gym(at), "stacker after reset at frame {at}");
        b.begin_episode(fr(at), None, None);
        for k in 1..=len {
            st.push(0, fr(at + k));
            assert_eq!(st.stack(0), gym(at + k), "stacker at frame {}", at + k);
            b.push(0, 1.0, fr(at + k), k == len, false);
        }
        at += len + 1;
    }
    // ... and the dataset's stacks, after a round trip through a file
    let path = dir.path().join("gym.annealfr");
    b.finish().save(&path).unwrap();
    let ds = FrameDataset::load(&path).unwrap();
    assert_eq!(ds.len(), lengths.iter().sum::<usize>());
    let mut buf = vec![0u8; OBS_LEN];
    let mut at = 0;
    for (e, &len) in lengths.iter().enumerate() {
        assert!(ds.episodes[e].complete);
        for t in 0..len {
            let i = ds.episodes[e].start as usize + t;
            ds.obs_into(i, &mut buf);
            assert!(
                buf == gym(at + t),
                "obs of episode {e} step {t} differs from gymnasium"
            );
            ds.next_obs_into(i, &mut buf);
            assert!(
                buf == gym(at + t + 1),
                "next_obs of episode {e} step {t} differs from gymnasium"
            );
        }
        at += len + 1;
    }
    // gymnasium's padding repeats the reset frame (not zeros, not the previous episode)
    let reset_of_last = total - lengths[4] - 1;
    assert!(gym(reset_of_last)
        .chunks(FRAME_LEN)
        .all(|f| f == fr(reset_of_last)));
}
