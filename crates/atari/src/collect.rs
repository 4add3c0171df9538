//! C.3's dataset generation: the trained DQN ([`DqnAgent`]) acts ε-greedily with one ε per
//! episode: with probability `p_noisy` (0.8) ε = `eps_noisy` (0.2) for the whole episode, else
//! ε = `eps_greedy` (0.001) ("with probability of 0.8, we use ε-greedy with noise ε = 0.2 for
//! the whole episode ... With probability of 0.2, we use the noise ε = 0.001", C.3; BCQ's
//! `low_noise_p` 0.2, `rand_action_p` 0.2, `eval_eps` 1e-3).
//!
//! Mirrors `anneal_datasets::collect`: episode `k` is reset with `episode_seed(seed, k)` and
//! draws its ε and its exploration from its own generator (seeded from `(seed, k)`), episodes
//! are handed to envs as they free up (in env order), and stored contiguously in the order
//! they finish, so the data do not depend on how the envs are split over workers. Every
//! transition is stored with the true final frame at an episode end and `terminated` /
//! `truncated` separately; rewards are raw (unclipped). Collection stops at exactly `samples`
//! transitions: the episodes still running then fill what room is left and are marked
//! incomplete.

use crate::dqn::{epsilon_greedy, DqnAgent};
use anneal_datasets::collect::episode_seed;
use anneal_datasets::frames::{FrameBuilder, FrameDataset, FrameStacker, FRAME_LEN};
use anneal_datasets::Metadata;
use anyhow::{ensure, Context, Result};
use rand::{Rng, SeedableRng};
use sim_bridge::{ActionSpace, Actions, ObsDtype, VecEnv};

/// C.3: probability of a noisy episode.
pub const P_NOISY: f64 = 0.8;
/// C.3: ε of a noisy episode.
pub const EPS_NOISY: f64 = 0.2;
/// C.3: ε of the other episodes (BCQ's `eval_eps`).
pub const EPS_GREEDY: f64 = 0.001;

/// `source` of the collected datasets' metadata.
pub const SOURCE: &str = "anneal atari collect";

/// One episode running on one env, kept until it ends (the builder takes whole episodes).
struct Open {
    seed: u64,
    eps: f64,
    rng: rand::rngs::StdRng,
    first: Vec<u8>,
    actions: Vec<u32>,
    rewards: Vec<f32>,
    /// `len × FRAME_LEN`: the frame after each step.
    frames: Vec<u8>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
}

impl Open {
    fn new(seed: u64, id: u64, p_noisy: f64, eps_noisy: f64, eps_greedy: f64) -> Open {
        let mut rng = rand::rngs::StdRng::seed_from_u64(episode_seed(seed ^ 0xC3A7_A21E, id));
        let eps = if rng.random::<f64>() < p_noisy {
            eps_noisy
        } else {
            eps_greedy
        };
        Open {
            seed: episode_seed(seed, id),
            eps,
            rng,
            first: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            frames: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
        }
    }
    fn len(&self) -> usize {
        self.actions.len()
    }
}

/// Hands (at most `room` transitions of) an episode to the builder.
fn append(builder: &mut FrameBuilder, o: &Open, room: usize) {
    let n = o.len().min(room);
    if n == 0 {
        return;
    }
    builder.begin_episode(&o.first, Some(o.seed), Some(o.eps));
    for t in 0..n {
        builder.push(
            o.actions[t],
            o.rewards[t],
            &o.frames[t * FRAME_LEN..(t + 1) * FRAME_LEN],
            o.terminated[t],
            o.truncated[t],
        );
    }
}

/// Collects `samples` transitions of `agent` on `env_id` (with the DQN preprocessing and the
/// `extra_kwargs` of `gymnasium.make`) over `workers × envs_per_worker` envs. `on_progress(n)`
/// gets the transitions stored so far. The metadata's `command` is left for the caller.
#[allow(clippy::too_many_arguments)]
pub fn collect_atari(
    agent: &DqnAgent,
    env_id: &str,
    extra_kwargs: Option<&serde_json::Value>,
    samples: usize,
    seed: u64,
    workers: usize,
    envs_per_worker: usize,
    p_noisy: f64,
    eps_noisy: f64,
    eps_greedy: f64,
    on_progress: &mut dyn FnMut(usize),
) -> Result<FrameDataset> {
    ensure!(samples >= 1, "samples must be at least 1");
    for (name, v) in [
        ("p_noisy", p_noisy),
        ("eps_noisy", eps_noisy),
        ("eps_greedy", eps_greedy),
    ] {
        ensure!(
            (0.0..=1.0).contains(&v),
            "{name} must be in [0, 1], got {v}"
        );
    }
    ensure!(
        agent.env_id == env_id,
        "the DQN was trained on {}, collection asks for {env_id}",
        agent.env_id
    );
    let mut pool = VecEnv::start(crate::env::pool_config(
        env_id,
        workers,
        envs_per_worker,
        seed,
        extra_kwargs,
    ))
    .with_context(|| format!("starting {workers} × {envs_per_worker} envs of {env_id}"))?;
    let spec = pool.spec().clone();
    match spec.action {
        ActionSpace::Discrete { n, start: 0 } if n as u32 == agent.n_actions => {}
        ref a => anyhow::bail!(
            "{env_id}: the DQN has {} actions, the env's action space is {a:?}",
            agent.n_actions
        ),
    }
    ensure!(
        spec.obs.dtype == ObsDtype::U8 && spec.obs.len() == FRAME_LEN,
        "{env_id}: expected 84 × 84 u8 frames from the DQN preprocessing, got {:?} {:?}",
        spec.obs.dtype,
        spec.obs.shape
    );
    let n_envs = pool.num_envs();
    let n = agent.n_actions;

    let meta = Metadata {
        env_id: spec.env_id.clone(),
        obs_shape: vec![4, 84, 84],
        act_shape: vec![],
        act_low: vec![],
        act_high: vec![],
        max_episode_steps: spec.max_episode_steps,
        source: SOURCE.into(),
        command: String::new(),
        alpha: None,
        seed: Some(seed),
        policy_hashes: vec![("dqn_q".into(), agent.hash.clone())],
        behavior_std: None,
        anneal_version: env!("CARGO_PKG_VERSION").into(),
        created_unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
        extra: vec![
            ("n_actions".into(), n.to_string()),
            ("p_noisy".into(), p_noisy.to_string()),
            ("eps_noisy".into(), eps_noisy.to_string()),
            ("eps_greedy".into(), eps_greedy.to_string()),
            ("dqn_steps".into(), agent.steps.to_string()),
            ("preprocess".into(), "dqn".into()),
            (
                "extra_kwargs".into(),
                extra_kwargs
                    .map(|v| v.to_string())
                    .unwrap_or_else(|| "null".into()),
            ),
            ("sidecar".into(), spec.info.clone()),
        ],
    };
    let mut builder = FrameBuilder::new(meta, n);
    builder.reserve(samples);

    let mut next_id = 0u64;
    let mut open: Vec<Open> = (0..n_envs)
        .map(|_| {
            let o = Open::new(seed, next_id, p_noisy, eps_noisy, eps_greedy);
            next_id += 1;
            o
        })
        .collect();
    let mut stacker = FrameStacker::new(n_envs);
    {
        let seeds: Vec<Option<u64>> = open.iter().map(|o| Some(o.seed)).collect();
        let obs = pool.reset(&seeds)?.u8();
        for (g, o) in open.iter_mut().enumerate() {
            let f = &obs[g * FRAME_LEN..(g + 1) * FRAME_LEN];
            o.first = f.to_vec();
            stacker.reset(g, f);
        }
    }

    let mut stored = 0usize; // in the builder and in open episodes
    let mut actions = vec![0i64; n_envs];
    while stored < samples {
        let greedy = agent.greedy(stacker.all());
        for (g, o) in open.iter_mut().enumerate() {
            actions[g] = epsilon_greedy(greedy[g], n, o.eps, &mut o.rng) as i64;
        }
        let out = pool.step(Actions::Discrete(&actions))?;
        let next = out.next_obs.u8();
        let mut ended = Vec::new();
        for (g, o) in open.iter_mut().enumerate() {
            let nf = &next[g * FRAME_LEN..(g + 1) * FRAME_LEN];
            o.actions.push(actions[g] as u32);
            o.rewards.push(out.reward[g] as f32);
            o.frames.extend_from_slice(nf);
            o.terminated.push(out.terminated[g]);
            o.truncated.push(out.truncated[g]);
            if out.terminated[g] || out.truncated[g] {
                ended.push(g);
            } else {
                stacker.push(g, nf);
            }
        }
        // Episodes that ended go to the dataset (as far as there is room), in env order.
        for &g in &ended {
            let room = samples - builder.len();
            let fresh = Open::new(seed, next_id, p_noisy, eps_noisy, eps_greedy);
            next_id += 1;
            let o = std::mem::replace(&mut open[g], fresh);
            append(&mut builder, &o, room);
        }
        if !ended.is_empty() && builder.len() < samples {
            let seeds: Vec<Option<u64>> = ended.iter().map(|&g| Some(open[g].seed)).collect();
            let obs = pool.reset_envs(&ended, &seeds)?.u8();
            for &g in &ended {
                let f = &obs[g * FRAME_LEN..(g + 1) * FRAME_LEN];
                open[g].first = f.to_vec();
                stacker.reset(g, f);
            }
        }
        stored = builder.len() + open.iter().map(Open::len).sum::<usize>();
        on_progress(stored.min(samples));
    }
    // The episodes still running fill what room is left, in env order (marked incomplete).
    for o in &open {
        let room = samples - builder.len();
        if room == 0 {
            break;
        }
        append(&mut builder, o, room);
    }
    pool.close()?;
    let ds = builder.finish();
    ensure!(
        ds.len() == samples,
        "collected {} transitions, {samples} were asked for",
        ds.len()
    );
    Ok(ds)
}
