//! The online DQN (`anneal_atari::dqn`) and C.3's collection (`anneal_atari::collect`):
//! the replay memory's stacks against stacks computed here independently (episode boundaries,
//! the ring's wrap-around), a short DQN run on ALE/Pong-v5 through real sidecars (run
//! directory, reloaded agent), and collection (episode ends, per-episode ε, exact sample
//! count, independence of the W × N split).
//!
//! `measure_throughput` (ignored) prints env steps/s of training with 2 × 4 envs and of
//! collection: `cargo test --workspace --test dqn -- --ignored --nocapture`.

use anneal_atari::collect::{collect_atari, EPS_GREEDY, EPS_NOISY, P_NOISY, SOURCE};
use anneal_atari::dqn::{
    train_dqn, train_dqn_agent, DqnAgent, DqnConfig, DqnFile, ReplayMemory, TransitionId,
    CURVE_CSV, DQN_JSON, Q_FILE,
};
use anneal_datasets::frames::{FrameBatch, FrameDataset, FRAME_LEN, OBS_LEN, STACK};
use burn::prelude::Device;
use rand::{Rng, SeedableRng};
use sha2::{Digest, Sha256};
use std::collections::{HashMap, HashSet};
use std::path::Path;

const PONG: &str = "ALE/Pong-v5";

// ───────────────────────── replay memory against an independent model ─────────────────────────

/// A frame that identifies itself: id in the first 4 bytes, a pattern of the id elsewhere.
fn frame(id: u32) -> Vec<u8> {
    let mut f: Vec<u8> = (0..FRAME_LEN)
        .map(|i| ((id as usize).wrapping_mul(7).wrapping_add(i) % 251) as u8)
        .collect();
    f[..4].copy_from_slice(&id.to_le_bytes());
    f
}

fn frame_id(f: &[u8]) -> u32 {
    u32::from_le_bytes(f[..4].try_into().unwrap())
}

/// One env's history as the test sees it.
#[derive(Default)]
struct Model {
    /// Frame ids of each episode (reset frame, then the frame after each step).
    episodes: Vec<Vec<u32>>,
    /// Per episode, per step: (action, reward, terminated, truncated).
    steps: Vec<Vec<(u32, f32, bool, bool)>>,
    /// Every frame in write order: (episode, index in episode).
    stream: Vec<(usize, usize)>,
}

impl Model {
    /// Expected stack ids of frame `t` of episode `e`, oldest first (first frame repeated).
    fn stack(&self, e: usize, t: usize) -> [u32; STACK] {
        let ep = &self.episodes[e];
        let mut s = [0; STACK];
        for (k, x) in s.iter_mut().enumerate() {
            let back = STACK - 1 - k;
            *x = ep[t.saturating_sub(back)];
        }
        s
    }
    /// The transitions (e, t) a ring of `cap` frames must still offer.
    fn expected(&self, cap: usize) -> HashSet<(usize, usize)> {
        let first_kept = self.stream.len().saturating_sub(cap);
        let kept: HashSet<(usize, usize)> = self.stream[first_kept..].iter().copied().collect();
        let mut out = HashSet::new();
        for &(e, t) in &self.stream[first_kept..] {
            if t >= self.steps[e].len() {
                continue; // no action taken at this frame (an episode's last, or the newest)
            }
            let needed = (t.saturating_sub(STACK - 1)..=t + 1).all(|j| kept.contains(&(e, j)));
            if needed {
                out.insert((e, t));
            }
        }
        out
    }
}

fn stack_ids(stack: &[u8]) -> [u32; STACK] {
    let mut s = [0; STACK];
    for (k, x) in s.iter_mut().enumerate() {
        let f = &stack[k * FRAME_LEN..(k + 1) * FRAME_LEN];
        *x = frame_id(f);
        assert_eq!(f, &frame(*x)[..], "frame {x} is not stored byte for byte");
    }
    s
}

/// Checks every sampleable transition and a sampled batch against the models.
fn check_memory(
    mem: &ReplayMemory,
    models: &[Model],
    where_id: &HashMap<u32, (usize, usize, usize)>,
) {
    let cap = mem.ring_capacity();
    let mut obs = vec![0u8; OBS_LEN];
    let mut next = vec![0u8; OBS_LEN];
    let got = mem.sampleable();
    for (g, m) in models.iter().enumerate() {
        let mut seen = HashSet::new();
        for id in got.iter().filter(|id| id.env == g) {
            let info = mem
                .transition_into(*id, &mut obs, &mut next)
                .expect("sampleable");
            let s = stack_ids(&obs);
            let (g2, e, t) = where_id[&s[STACK - 1]];
            assert_eq!(g2, g, "a transition of env {g} shows a frame of env {g2}");
            assert_eq!(
                s,
                m.stack(e, t),
                "stack of s at env {g} episode {e} step {t}"
            );
            assert_eq!(
                stack_ids(&next),
                m.stack(e, t + 1),
                "stack of s' at env {g} episode {e} step {t}"
            );
            let (a, r, term, trunc) = m.steps[e][t];
            assert_eq!(
                (info.action, info.reward, info.terminated, info.truncated),
                (a, r, term, trunc)
            );
            seen.insert((e, t));
        }
        assert_eq!(seen, m.expected(cap), "env {g}: the sampleable transitions");
    }
    // Sampling draws only sampleable transitions and fills every field.
    let mut batch = FrameBatch::new(64);
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    mem.sample_into(&mut rng, &mut batch).unwrap();
    let ids: HashSet<TransitionId> = got.iter().copied().collect();
    for row in 0..batch.size {
        let tid = TransitionId {
            env: batch.index[row] as usize / cap,
            slot: batch.index[row] as usize % cap,
        };
        assert!(
            ids.contains(&tid),
            "sampled a transition that is not sampleable"
        );
        let s = stack_ids(&batch.obs[row * OBS_LEN..(row + 1) * OBS_LEN]);
        let (g, e, t) = where_id[&s[STACK - 1]];
        assert_eq!(g, tid.env);
        assert_eq!(s, models[g].stack(e, t));
        assert_eq!(
            stack_ids(&batch.next_obs[row * OBS_LEN..(row + 1) * OBS_LEN]),
            models[g].stack(e, t + 1)
        );
        let (a, r, term, _) = models[g].steps[e][t];
        assert_eq!(batch.actions[row], a);
        assert_eq!(batch.rewards[row], r);
        assert_eq!(batch.terminal[row], if term { 1.0 } else { 0.0 });
    }
}

#[test]
fn replay_memory_stacks_are_exact_at_episode_boundaries_and_across_the_wrap() {
    let n_envs = 3;
    let cap = 23; // frames per env: the rings wrap many times
    let mut mem = ReplayMemory::new(cap * n_envs, n_envs).unwrap();
    assert_eq!(mem.ring_capacity(), cap);
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let mut models: Vec<Model> = (0..n_envs).map(|_| Model::default()).collect();
    let mut where_id: HashMap<u32, (usize, usize, usize)> = HashMap::new();
    let mut next_id = 1u32;
    // Remaining steps of each env's running episode (lengths 1..=9: shorter than a stack too).
    let mut remaining = vec![0usize; n_envs];
    let mut new_frame =
        |g: usize, e: usize, t: usize, where_id: &mut HashMap<u32, (usize, usize, usize)>| {
            let id = next_id;
            next_id += 1;
            where_id.insert(id, (g, e, t));
            id
        };
    for g in 0..n_envs {
        let id = new_frame(g, 0, 0, &mut where_id);
        models[g].episodes.push(vec![id]);
        models[g].steps.push(vec![]);
        models[g].stream.push((0, 0));
        mem.begin(g, &frame(id));
        remaining[g] = rng.random_range(1..=9);
    }
    let mut checks = 0;
    for step in 0..400 {
        // Envs step in lockstep, as in the DQN loop.
        for g in 0..n_envs {
            let m = &mut models[g];
            let e = m.episodes.len() - 1;
            let t = m.steps[e].len();
            let id = new_frame(g, e, t + 1, &mut where_id);
            let action = rng.random_range(0..6u32);
            let reward = rng.random_range(-3..=3) as f32;
            remaining[g] -= 1;
            let ends = remaining[g] == 0;
            let terminated = ends && rng.random::<bool>();
            let truncated = ends && !terminated;
            mem.push(g, action, reward, terminated, truncated, &frame(id));
            m.episodes[e].push(id);
            m.steps[e].push((action, reward, terminated, truncated));
            m.stream.push((e, t + 1));
            if ends {
                let id = new_frame(g, e + 1, 0, &mut where_id);
                mem.begin(g, &frame(id));
                m.episodes.push(vec![id]);
                m.steps.push(vec![]);
                m.stream.push((e + 1, 0));
                remaining[g] = rng.random_range(1..=9);
            }
        }
        if step % 7 == 3 || step < 12 {
            check_memory(&mem, &models, &where_id);
            checks += 1;
        }
    }
    assert!(checks > 60);
    // Every retained transition is counted by len() (an upper bound of the sampleable ones).
    let retained: usize = models
        .iter()
        .map(|m| {
            let first = m.stream.len().saturating_sub(cap);
            m.stream[first..]
                .iter()
                .filter(|&&(e, t)| t < m.steps[e].len())
                .count()
        })
        .sum();
    assert_eq!(mem.len(), retained);
    assert!(mem.sampleable().len() <= mem.len());
}

#[test]
fn replay_memory_refuses_what_it_cannot_hold() {
    assert!(
        ReplayMemory::new(7, 1).is_err(),
        "a ring shorter than 8 frames"
    );
    assert!(ReplayMemory::new(100, 20).is_err(), "5 frames per env");
    let mem = ReplayMemory::new(64, 2).unwrap();
    let mut batch = FrameBatch::new(4);
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let err = mem
        .sample_into(&mut rng, &mut batch)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no transition"), "{err}");
}

#[test]
fn dqn_config_defaults_and_refusals() {
    let c = DqnConfig::default();
    assert_eq!(
        (c.train_every, c.batch_size, c.target_update_every),
        (4, 32, 8_000)
    );
    assert_eq!((c.lr, c.adam_eps, c.gamma), (6.25e-5, 1.5e-4, 0.99));
    assert_eq!((c.eps_start, c.eps_end), (1.0, 0.01));
    assert_eq!(c.epsilon(0), 1.0);
    assert_eq!(c.epsilon(c.learning_starts), 1.0);
    assert!((c.epsilon(c.learning_starts + c.eps_decay_steps / 2) - 0.505).abs() < 1e-12);
    assert_eq!(c.epsilon(c.learning_starts + c.eps_decay_steps * 3), 0.01);
    c.validate().unwrap();
    let text = serde_json::to_string(&c).unwrap();
    let back: DqnConfig = serde_json::from_str(&text).unwrap();
    assert_eq!(serde_json::to_string(&back).unwrap(), text);
    assert!(serde_json::from_str::<DqnConfig>(r#"{"learning_rate": 1}"#).is_err());
    let partial: DqnConfig = serde_json::from_str(r#"{"total_steps": 5}"#).unwrap();
    assert_eq!(partial.total_steps, 5);
    let bad = DqnConfig {
        learning_starts: 4,
        ..DqnConfig::default()
    };
    assert!(bad.validate().is_err());
}

// ───────────────────────── Pong through real sidecars ─────────────────────────

fn tiny_config() -> DqnConfig {
    DqnConfig {
        total_steps: 320,
        learning_starts: 64,
        train_every: 4,
        batch_size: 32,
        replay_capacity: 2_000,
        target_update_every: 16,
        eps_decay_steps: 200,
        workers: 1,
        envs_per_worker: 2,
        save_every: 128,
        ..DqnConfig::default()
    }
}

fn sha256_file(p: &Path) -> String {
    Sha256::digest(std::fs::read(p).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn check_episode_flags(ds: &FrameDataset) {
    let mut frames = 0u64;
    for ep in &ds.episodes {
        assert_eq!(
            ep.first_frame, frames,
            "episode {} is not contiguous",
            ep.id
        );
        frames += ep.len as u64 + 1;
        let eps = ep.epsilon.expect("every episode has its ε");
        assert!(eps == EPS_NOISY || eps == EPS_GREEDY, "episode ε {eps}");
        assert!(ep.seed.is_some());
        let (s, n) = (ep.start as usize, ep.len as usize);
        for i in s..s + n {
            let end = ds.terminated[i] || ds.truncated[i];
            assert!(!(ds.terminated[i] && ds.truncated[i]));
            assert_eq!(ds.episode[i], ep.id);
            assert_eq!(ds.step[i] as usize, i - s);
            if i + 1 < s + n {
                assert!(
                    !end,
                    "an end flag inside episode {} at step {}",
                    ep.id,
                    i - s
                );
            } else {
                // Every episode ends with a flag; one cut by the end of collection
                // (incomplete) ends truncated.
                assert!(end, "episode {}'s last transition has no end flag", ep.id);
                assert!(
                    ep.complete || ds.truncated[i],
                    "cut episode {} ends terminated",
                    ep.id
                );
            }
        }
    }
    assert_eq!(ds.frames.len() as u64, frames * FRAME_LEN as u64);
}

#[test]
fn dqn_on_pong_writes_its_run_reloads_and_collects_independently_of_the_split() {
    let t0 = std::time::Instant::now();
    let dir = crate::util::tempdir().unwrap();
    let run = dir.path().join("dqn");
    let extra = serde_json::json!({ "max_episode_steps": 400 });
    let cfg = tiny_config();
    let mut reports = 0;
    let (summary, agent) = train_dqn_agent(
        &cfg,
        PONG,
        Some(&extra),
        7,
        &run,
        &Device::flex(),
        &mut |p| {
            reports += 1;
            assert!(p.steps <= p.total_steps + 2);
        },
    )
    .unwrap();
    let train_s = t0.elapsed().as_secs_f64();
    assert!(reports > 0);
    assert!(summary.complete);
    assert_eq!(summary.steps, 320);
    assert_eq!(summary.updates, (320 - 64) / 4);
    assert!(
        summary.episodes >= 2,
        "max_episode_steps 400 frames = about 100 steps per episode"
    );

    // The run directory: complete files, nothing temporary left.
    for f in [DQN_JSON, CURVE_CSV, Q_FILE] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let leftovers: Vec<_> = std::fs::read_dir(&run)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    let file = DqnFile::read(&run).unwrap();
    assert_eq!(file.env_id, PONG);
    assert_eq!(file.n_actions, 6);
    assert_eq!(file.seed, 7);
    // (JSON floats: compare with what a round trip of the in-memory values gives.)
    let rt = |v: &serde_json::Value| serde_json::to_string(v).unwrap();
    assert_eq!(
        rt(&serde_json::to_value(&file.config).unwrap()),
        rt(&serde_json::to_value(&cfg).unwrap())
    );
    assert_eq!(file.steps, 320);
    let summary_rt: anneal_atari::dqn::DqnSummary =
        serde_json::from_str(&serde_json::to_string(&summary).unwrap()).unwrap();
    assert_eq!(file.summary, summary_rt);
    assert_eq!(file.extra_kwargs, Some(extra.clone()));
    assert_eq!(file.q_sha256, sha256_file(&run.join(Q_FILE)));
    assert_eq!(agent.hash, file.q_sha256);
    let curve = std::fs::read_to_string(run.join(CURVE_CSV)).unwrap();
    let mut lines = curve.lines();
    assert_eq!(
        lines.next(),
        Some("step,episode,return,length,epsilon,loss,steps_per_sec")
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len() as u64, summary.episodes);
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r.len(), 7);
        assert_eq!(r[1].parse::<u64>().unwrap(), k as u64 + 1);
        let ret: f64 = r[2].parse().unwrap();
        assert!((-21.0..=21.0).contains(&ret));
        let step: u64 = r[0].parse().unwrap();
        let eps: f64 = r[4].parse().unwrap();
        assert!((eps - cfg.epsilon(step - 2)).abs() < 1e-4, "ε of row {k}");
        if step > 64 + 8 {
            assert!(!r[5].is_empty(), "a loss once learning runs");
        }
    }

    // The reloaded agent acts exactly like the one in memory.
    let loaded = DqnAgent::load(&run, &Device::flex()).unwrap();
    assert_eq!((loaded.n_actions, loaded.steps), (6, 320));
    assert_eq!(loaded.hash, agent.hash);
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let stacks: Vec<u8> = (0..5 * OBS_LEN).map(|_| rng.random()).collect();
    assert_eq!(loaded.q_values(&stacks), agent.q_values(&stacks));
    assert_eq!(loaded.greedy(&stacks), agent.greedy(&stacks));
    for eps in [0.0, 0.3, 1.0] {
        let mut r1 = rand::rngs::StdRng::seed_from_u64(11);
        let mut r2 = rand::rngs::StdRng::seed_from_u64(11);
        let a1 = agent.act(&stacks, eps, &mut r1);
        assert_eq!(a1, loaded.act(&stacks, eps, &mut r2));
        assert!(a1.iter().all(|&a| a < 6));
    }
    // A network file that is not the one dqn.json names is refused.
    let copy = dir.path().join("tampered");
    std::fs::create_dir_all(&copy).unwrap();
    std::fs::copy(run.join(DQN_JSON), copy.join(DQN_JSON)).unwrap();
    let mut q = std::fs::read(run.join(Q_FILE)).unwrap();
    let last = q.len() - 1;
    q[last] ^= 1;
    std::fs::write(copy.join(Q_FILE), q).unwrap();
    assert!(DqnAgent::load(&copy, &Device::flex()).is_err());

    // C.3's collection, twice with the same seed and 2 envs split differently.
    let t1 = std::time::Instant::now();
    let samples = 300;
    let collect = |w: usize, n: usize| {
        let mut last = 0;
        let ds = collect_atari(
            &loaded,
            PONG,
            Some(&extra),
            samples,
            5,
            w,
            n,
            P_NOISY,
            EPS_NOISY,
            EPS_GREEDY,
            &mut |k| {
                assert!(k >= last && k <= samples);
                last = k;
            },
        )
        .unwrap();
        assert_eq!(last, samples);
        ds
    };
    let a = collect(1, 2);
    let collect_s = t1.elapsed().as_secs_f64();
    let b = collect(2, 1);
    assert_eq!(a.len(), samples);
    assert_eq!(a.meta.obs_shape, vec![4, 84, 84]);
    assert!(a.meta.act_shape.is_empty());
    assert_eq!(a.meta.source, SOURCE);
    assert_eq!(a.meta.seed, Some(5));
    assert_eq!(
        a.meta.policy_hashes,
        vec![("dqn_q".to_string(), loaded.hash.clone())]
    );
    assert_eq!(a.n_actions, 6);
    let extra_meta: HashMap<_, _> = a.meta.extra.iter().cloned().collect();
    assert_eq!(extra_meta["n_actions"], "6");
    assert_eq!(extra_meta["p_noisy"], "0.8");
    assert_eq!(extra_meta["dqn_steps"], "320");
    check_episode_flags(&a);
    assert!(
        a.episodes
            .iter()
            .any(|e| e.complete && a.truncated[(e.start + e.len as u64 - 1) as usize]),
        "the 400-frame limit truncates episodes"
    );
    assert!(a.episodes.iter().filter(|e| e.complete).count() >= 2);
    // The split changes nothing.
    assert_eq!(a.frames, b.frames);
    assert_eq!(a.actions, b.actions);
    assert_eq!(a.rewards, b.rewards);
    assert_eq!(a.terminated, b.terminated);
    assert_eq!(a.truncated, b.truncated);
    assert_eq!(a.frame_of, b.frame_of);
    assert_eq!(a.episodes, b.episodes);
    // The stored stacks are what the agent saw: s′ of one step is s of the next.
    let (mut s1, mut s0) = (vec![0u8; OBS_LEN], vec![0u8; OBS_LEN]);
    for i in 0..a.len() - 1 {
        if a.episode[i] == a.episode[i + 1] {
            a.next_obs_into(i, &mut s1);
            a.obs_into(i + 1, &mut s0);
            assert!(s1 == s0, "transition {i}: s′ is not the next s");
        }
    }
    // And it saves (atomically) and loads back.
    let p = dir.path().join("pong.frames");
    a.save(&p).unwrap();
    let back = FrameDataset::load(&p).unwrap();
    assert_eq!(back.episodes, a.episodes);
    assert_eq!(back.frames, a.frames);
    println!(
        "DQN 1×2 envs, {} steps ({} updates): {train_s:.1} s ({:.1} ms per update); collection of {samples}: {collect_s:.1} s; test {:.1} s",
        summary.steps,
        summary.updates,
        1e3 * summary.seconds_updates / summary.updates.max(1) as f64,
        t0.elapsed().as_secs_f64()
    );
}

/// Throughput figures (printed, not asserted): training with 2 × 4 envs (the random phase,
/// then acting + learning), and collection with 2 × 4 envs.
#[test]
#[ignore = "a measurement: run with --ignored --nocapture"]
fn measure_throughput() {
    let dir = crate::util::tempdir().unwrap();
    let run = dir.path().join("dqn");
    let steps: u64 = std::env::var("ANNEAL_DQN_MEASURE_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3_200);
    let cfg = DqnConfig {
        total_steps: steps,
        learning_starts: steps / 4,
        replay_capacity: 50_000,
        save_every: steps,
        workers: 2,
        envs_per_worker: 4,
        ..DqnConfig::default()
    };
    let t = std::time::Instant::now();
    let s = train_dqn(&cfg, PONG, None, 1, &run, &mut |_| {}).unwrap();
    println!(
        "train_dqn 2×4 envs on Pong, {} steps ({} updates) in {:.1} s: overall {:.1} steps/s, random phase {:.1} steps/s, acting + learning {:.1} steps/s",
        s.steps,
        s.updates,
        t.elapsed().as_secs_f64(),
        s.steps_per_sec,
        s.random_phase_steps_per_sec.unwrap_or(f64::NAN),
        s.learning_steps_per_sec.unwrap_or(f64::NAN)
    );
    println!(
        "  time in acting forwards {:.1} s, env steps {:.1} s, updates {:.1} s ({:.1} ms per update)",
        s.seconds_acting,
        s.seconds_env,
        s.seconds_updates,
        1e3 * s.seconds_updates / s.updates.max(1) as f64
    );
    let agent = DqnAgent::load(&run, &Device::flex()).unwrap();
    let samples = steps as usize;
    let t = std::time::Instant::now();
    let ds = collect_atari(
        &agent,
        PONG,
        None,
        samples,
        1,
        2,
        4,
        P_NOISY,
        EPS_NOISY,
        EPS_GREEDY,
        &mut |_| {},
    )
    .unwrap();
    let dt = t.elapsed().as_secs_f64();
    println!(
        "collect_atari 2×4 envs on Pong: {} transitions in {dt:.1} s (pool start included): {:.1} steps/s",
        ds.len(),
        ds.len() as f64 / dt
    );
}
