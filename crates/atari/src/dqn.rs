//! The online DQN behavior agent of section 4.2 / appendix C.3 (Mnih et al. 2015, "Human-level
//! control through deep reinforcement learning", with the Atari settings of the discrete-BCQ
//! repository, `sfujim/BCQ/discrete_BCQ/{main,DQN,utils}.py`, where the two differ: the paper
//! says it follows that repository for "training the behavioral policies" (C.3.1)).
//!
//! The agent is the Nature CNN ([`NatureCnn`]) on stacks of 4 preprocessed 84 × 84 frames
//! served one per env and step by the sidecar ([`crate::env`]). It acts ε-greedily with one
//! batched forward for all W × N envs per step, stores every frame once in a replay memory
//! ([`ReplayMemory`]: a ring of frames per env, stacks rebuilt at sampling exactly like
//! [`FrameStacker`]), and learns with a Huber TD loss against a periodically copied target
//! network; rewards are clipped to [−1, 1] for the loss only (returns are reported raw).
//!
//! A run directory holds `dqn.json` ([`DqnFile`]: env id, n_actions, config, seed, steps, the
//! summary, the SHA-256 of the network file), `curve.csv` (one row per finished episode) and
//! `q.bpk` (the burn record of the Q-network). Each file is written to a temporary file,
//! fsynced and renamed, periodically (`save_every`) and at the end: a crash leaves each file
//! complete or absent (`dqn.json`'s `q_sha256` says which network it was written with).
//! [`DqnAgent::load`] reads a run directory back for acting (C.3's collection,
//! [`crate::collect`]).
//!
//! Differences from the references, on purpose: W × N envs are stepped in lockstep (the
//! references step one env), so one update per `train_every` env steps means
//! `W × N / train_every` updates after each batched step; frames before an episode's first are
//! the first frame repeated (gymnasium's `FrameStackObservation(padding_type="reset")`, the
//! dataset's convention) where BCQ's buffer uses zeros; time-limit truncations are stored and
//! bootstrap from the true final frame (BCQ drops them).

use anneal_datasets::frames::{FrameBatch, FrameStacker, FRAME_LEN, STACK};
use anneal_learners::discrete::cnn::{frames_tensor, NatureCnn, OBS_LEN};
use anyhow::{bail, ensure, Context, Result};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sim_bridge::{ActionSpace, Actions, ObsDtype, VecEnv};
use std::path::Path;
use std::time::Instant;

/// File names inside a DQN run directory.
pub const DQN_JSON: &str = "dqn.json";
pub const CURVE_CSV: &str = "curve.csv";
pub const Q_FILE: &str = "q.bpk";
/// `format` of [`DqnFile`].
pub const DQN_FORMAT: &str = "anneal-dqn/1";

/// Hyper-parameters of the online DQN. Every default names its source: "BCQ" is
/// `sfujim/BCQ/discrete_BCQ/main.py`'s `atari_parameters` / `atari_preprocessing`, "Nature" is
/// Mnih et al. 2015 (Extended Data Table 1), "paper" is the continuation paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DqnConfig {
    /// Env steps (agent steps, 4 emulator frames each) in all envs together. Paper §4.2: "a
    /// mediocre DQN agent, trained online for 10 million timesteps (40 million frames)".
    pub total_steps: u64,
    /// Env steps of uniformly random actions before learning starts (and the replay memory's
    /// fill before the first update). BCQ `start_timesteps` 2e4 (Nature: 50 000).
    pub learning_starts: u64,
    /// One gradient update per this many env steps. BCQ `train_freq` 4 = Nature's "update
    /// frequency" 4.
    pub train_every: u64,
    /// Mini-batch size. BCQ 32 = Nature 32.
    pub batch_size: usize,
    /// Frames the replay memory holds (each frame once; ≈ transitions, each episode's final
    /// frame takes one slot more), split evenly over the envs. BCQ `buffer_size` 1e6 = Nature's
    /// replay memory 1 000 000. About 7 GB of frames at the default.
    pub replay_capacity: usize,
    /// The target network is a copy of the online one, refreshed every this many updates.
    /// BCQ `target_update_freq` 8e3 (training iterations; Nature: 10 000 updates).
    pub target_update_every: u64,
    /// ε of the ε-greedy behavior when learning starts. BCQ `initial_eps` 1 = Nature 1.
    pub eps_start: f64,
    /// Final ε. BCQ `end_eps` 1e-2 (Nature: 0.1).
    pub eps_end: f64,
    /// Env steps after `learning_starts` over which ε decays linearly from `eps_start` to
    /// `eps_end`. BCQ decays over `eps_decay_period` 25e4 training iterations, one per
    /// `train_freq` 4 env steps: 1 000 000 env steps (Nature: 1 000 000 frames from the start).
    pub eps_decay_steps: u64,
    /// Adam's learning rate. BCQ `optimizer_parameters.lr` 6.25e-5 with Adam (Nature: RMSProp
    /// 2.5e-4).
    pub lr: f64,
    /// Adam's ε. BCQ `optimizer_parameters.eps` 1.5e-4 (β1 0.9, β2 0.999: PyTorch's defaults,
    /// burn's too).
    pub adam_eps: f64,
    /// Discount. BCQ `discount` 0.99 = Nature 0.99.
    pub gamma: f64,
    /// δ of the Huber loss. BCQ `F.smooth_l1_loss` (δ = 1, mean over the batch); Nature clips
    /// the TD error to [−1, 1], the same gradient.
    pub huber_delta: f64,
    /// Clip rewards to [−1, 1] in the TD target (never in reported returns). BCQ
    /// `reward_clipping` True (`np.clip(total_reward, -1, 1)`) = Nature.
    pub clip_rewards: bool,
    /// Sidecar processes (W). Not from the references (they step one env); 2 × 4 keeps both
    /// cores of the development machine busy.
    pub workers: usize,
    /// Envs per sidecar (N).
    pub envs_per_worker: usize,
    /// Write the network, `curve.csv` and `dqn.json` every this many env steps (and at the
    /// end). BCQ saves at every evaluation, `eval_freq` 5e4.
    pub save_every: u64,
}

impl Default for DqnConfig {
    fn default() -> Self {
        DqnConfig {
            total_steps: 10_000_000,
            learning_starts: 20_000,
            train_every: 4,
            batch_size: 32,
            replay_capacity: 1_000_000,
            target_update_every: 8_000,
            eps_start: 1.0,
            eps_end: 0.01,
            eps_decay_steps: 1_000_000,
            lr: 6.25e-5,
            adam_eps: 1.5e-4,
            gamma: 0.99,
            huber_delta: 1.0,
            clip_rewards: true,
            workers: 2,
            envs_per_worker: 4,
            save_every: 50_000,
        }
    }
}

impl DqnConfig {
    /// Refuses values the loop cannot run with, each with its own message.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.workers >= 1 && self.envs_per_worker >= 1,
            "workers and envs_per_worker must be at least 1"
        );
        ensure!(self.total_steps >= 1, "total_steps must be at least 1");
        ensure!(self.train_every >= 1, "train_every must be at least 1");
        ensure!(self.batch_size >= 1, "batch_size must be at least 1");
        ensure!(
            self.target_update_every >= 1,
            "target_update_every must be at least 1"
        );
        ensure!(self.save_every >= 1, "save_every must be at least 1");
        ensure!(
            self.learning_starts >= self.batch_size as u64,
            "learning_starts ({}) must be at least batch_size ({}): the first update samples from what the random phase stored",
            self.learning_starts,
            self.batch_size
        );
        let envs = self.workers * self.envs_per_worker;
        ensure!(
            self.replay_capacity / envs >= MIN_RING,
            "replay_capacity ({}) must give each of the {envs} envs at least {MIN_RING} frames",
            self.replay_capacity
        );
        for (name, v) in [("eps_start", self.eps_start), ("eps_end", self.eps_end)] {
            ensure!(
                (0.0..=1.0).contains(&v),
                "{name} must be in [0, 1], got {v}"
            );
        }
        ensure!(
            self.lr > 0.0 && self.lr.is_finite(),
            "lr must be positive, got {}",
            self.lr
        );
        ensure!(self.adam_eps > 0.0, "adam_eps must be positive");
        ensure!(
            (0.0..=1.0).contains(&self.gamma),
            "gamma must be in [0, 1], got {}",
            self.gamma
        );
        ensure!(self.huber_delta > 0.0, "huber_delta must be positive");
        Ok(())
    }

    /// ε after `steps` env steps: 1 (uniformly random actions) before `learning_starts`, then
    /// linear from `eps_start` to `eps_end` over `eps_decay_steps`, then `eps_end` (BCQ's
    /// schedule: `max(slope · iterations + initial_eps, end_eps)` with iterations counted from
    /// the first update).
    pub fn epsilon(&self, steps: u64) -> f64 {
        if steps < self.learning_starts {
            return 1.0;
        }
        let t = steps - self.learning_starts;
        if t >= self.eps_decay_steps {
            return self.eps_end;
        }
        let frac = t as f64 / self.eps_decay_steps as f64;
        self.eps_start + (self.eps_end - self.eps_start) * frac
    }
}

// ───────────────────────────────── Replay memory ─────────────────────────────────

/// The smallest ring per env (a stack plus its successor plus slack).
pub const MIN_RING: usize = 8;

const START: u8 = 1; // the first frame of an episode
const HAS_NEXT: u8 = 2; // an action was taken at this frame; the next slot holds s'
const TERMINATED: u8 = 4;
const TRUNCATED: u8 = 8;

/// One env's stream of frames: `cap` slots, each a frame with the step taken from it.
struct Ring {
    cap: usize,
    frames: Vec<u8>,
    action: Vec<u32>,
    reward: Vec<f32>,
    flags: Vec<u8>,
    /// Next slot to write.
    head: usize,
    /// Slots holding data (≤ cap).
    filled: usize,
    /// An episode is running (begun, not ended).
    open: bool,
}

impl Ring {
    fn new(cap: usize) -> Self {
        Ring {
            cap,
            frames: vec![0; cap * FRAME_LEN],
            action: vec![0; cap],
            reward: vec![0.0; cap],
            flags: vec![0; cap],
            head: 0,
            filled: 0,
            open: false,
        }
    }
    fn prev(&self, i: usize) -> usize {
        (i + self.cap - 1) % self.cap
    }
    /// 0 for the newest slot.
    fn age(&self, i: usize) -> usize {
        (self.head + 2 * self.cap - 1 - i) % self.cap
    }
    fn newest(&self) -> usize {
        self.prev(self.head)
    }
    /// Writes a frame into the next slot; returns whether a stored transition was overwritten.
    fn write(&mut self, frame: &[u8], flags: u8) -> bool {
        let i = self.head;
        let lost = self.filled == self.cap && self.flags[i] & HAS_NEXT != 0;
        self.frames[i * FRAME_LEN..(i + 1) * FRAME_LEN].copy_from_slice(frame);
        self.flags[i] = flags;
        self.action[i] = 0;
        self.reward[i] = 0.0;
        self.head = (i + 1) % self.cap;
        self.filled = (self.filled + 1).min(self.cap);
        lost
    }
    fn frame(&self, i: usize) -> &[u8] {
        &self.frames[i * FRAME_LEN..(i + 1) * FRAME_LEN]
    }
    /// Whether slot `i` starts a transition whose stacks are both still in the ring.
    fn sampleable(&self, i: usize) -> bool {
        let a = self.age(i);
        if a >= self.filled || self.flags[i] & HAS_NEXT == 0 {
            return false;
        }
        let mut j = i;
        for k in 1..STACK {
            if self.flags[j] & START != 0 {
                return true;
            }
            if a + k >= self.filled {
                return false; // the episode's older frames are overwritten
            }
            j = self.prev(j);
        }
        true
    }
    /// The stack ending at slot `i`, oldest first; frames before the episode's first are the
    /// first frame repeated.
    fn stack_into(&self, i: usize, out: &mut [u8]) {
        let mut j = i;
        for pos in (0..STACK).rev() {
            out[pos * FRAME_LEN..(pos + 1) * FRAME_LEN].copy_from_slice(self.frame(j));
            if self.flags[j] & START == 0 {
                j = self.prev(j);
            }
        }
    }
}

/// Identifies one stored transition: env `env`, ring slot `slot` (the slot of `s_t`'s newest
/// frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TransitionId {
    pub env: usize,
    pub slot: usize,
}

/// What a stored transition holds besides its stacks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransitionInfo {
    pub action: u32,
    /// The raw (unclipped) reward.
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
}

/// The DQN's replay memory: every frame stored once, in one ring per env (so each env's
/// episodes stay contiguous and stacks never mix episodes), with per-slot action, reward,
/// terminated / truncated and episode-start flags. Stacks are rebuilt at sampling like
/// [`FrameStacker`]: oldest first, frames before the episode's first are the first frame
/// repeated. A transition whose older frames the ring has overwritten is never sampled.
pub struct ReplayMemory {
    rings: Vec<Ring>,
    /// Retained slots with an outgoing transition (an upper bound of the sampleable ones).
    transitions: usize,
}

impl ReplayMemory {
    /// `capacity` frames in all, split evenly over `n_envs` rings (at least [`MIN_RING`] each).
    pub fn new(capacity: usize, n_envs: usize) -> Result<Self> {
        ensure!(n_envs >= 1, "a replay memory needs at least one env");
        let cap = capacity / n_envs;
        ensure!(
            cap >= MIN_RING,
            "replay capacity {capacity} over {n_envs} envs leaves {cap} frames per env, fewer than {MIN_RING}"
        );
        Ok(ReplayMemory {
            rings: (0..n_envs).map(|_| Ring::new(cap)).collect(),
            transitions: 0,
        })
    }

    /// Frames per env.
    pub fn ring_capacity(&self) -> usize {
        self.rings[0].cap
    }

    pub fn num_envs(&self) -> usize {
        self.rings.len()
    }

    /// Env `g` starts an episode with `frame` (an episode still open there is dropped from
    /// sampling at its last frame, which has no transition).
    pub fn begin(&mut self, g: usize, frame: &[u8]) {
        assert_eq!(frame.len(), FRAME_LEN, "a frame is 84 × 84 bytes");
        let r = &mut self.rings[g];
        if r.write(frame, START) {
            self.transitions -= 1;
        }
        r.open = true;
    }

    /// Env `g` took `action` at its newest frame, got `reward` and shows `next_frame` (the true
    /// final frame when the episode ended).
    pub fn push(
        &mut self,
        g: usize,
        action: u32,
        reward: f32,
        terminated: bool,
        truncated: bool,
        next_frame: &[u8],
    ) {
        assert_eq!(next_frame.len(), FRAME_LEN, "a frame is 84 × 84 bytes");
        let r = &mut self.rings[g];
        assert!(
            r.open,
            "env {g}: push before begin (or after the episode ended)"
        );
        let cur = r.newest();
        r.flags[cur] |= HAS_NEXT
            | if terminated { TERMINATED } else { 0 }
            | if truncated { TRUNCATED } else { 0 };
        r.action[cur] = action;
        r.reward[cur] = reward;
        self.transitions += 1;
        if r.write(next_frame, 0) {
            self.transitions -= 1;
        }
        if terminated || truncated {
            r.open = false;
        }
    }

    /// Retained transitions (a few of them, whose oldest frames were overwritten, are not
    /// sampleable; see [`Self::sampleable`]).
    pub fn len(&self) -> usize {
        self.transitions
    }

    pub fn is_empty(&self) -> bool {
        self.transitions == 0
    }

    /// Every sampleable transition, env by env, oldest first (O(capacity); for tests).
    pub fn sampleable(&self) -> Vec<TransitionId> {
        let mut v = Vec::new();
        for (g, r) in self.rings.iter().enumerate() {
            let oldest = if r.filled == r.cap { r.head } else { 0 };
            for k in 0..r.filled {
                let slot = (oldest + k) % r.cap;
                if r.sampleable(slot) {
                    v.push(TransitionId { env: g, slot });
                }
            }
        }
        v
    }

    /// Writes the stacks of `s` and `s'` of transition `id` (`OBS_LEN` bytes each); `None`
    /// if it is not sampleable.
    pub fn transition_into(
        &self,
        id: TransitionId,
        obs: &mut [u8],
        next_obs: &mut [u8],
    ) -> Option<TransitionInfo> {
        let r = self.rings.get(id.env)?;
        if id.slot >= r.cap || !r.sampleable(id.slot) {
            return None;
        }
        r.stack_into(id.slot, obs);
        r.stack_into((id.slot + 1) % r.cap, next_obs);
        let f = r.flags[id.slot];
        Some(TransitionInfo {
            action: r.action[id.slot],
            reward: r.reward[id.slot],
            terminated: f & TERMINATED != 0,
            truncated: f & TRUNCATED != 0,
        })
    }

    /// Fills `batch` with transitions drawn uniformly (with replacement) from the sampleable
    /// ones. Rewards are raw; `terminal` is 1 only for terminated transitions (truncation
    /// bootstraps); `index` is `env × ring_capacity + slot`.
    pub fn sample_into(&self, rng: &mut impl Rng, batch: &mut FrameBatch) -> Result<()> {
        let total: usize = self.rings.iter().map(|r| r.filled).sum();
        ensure!(
            self.transitions > 0 && total > 0,
            "the replay memory holds no transition yet"
        );
        let cap = self.ring_capacity();
        for row in 0..batch.size {
            let mut tries = 0usize;
            let id = loop {
                tries += 1;
                if tries > 10_000 {
                    bail!(
                        "found no sampleable transition in 10 000 draws ({} retained)",
                        self.transitions
                    );
                }
                let mut u = rng.random_range(0..total);
                let mut g = 0;
                while u >= self.rings[g].filled {
                    u -= self.rings[g].filled;
                    g += 1;
                }
                if self.rings[g].sampleable(u) {
                    break TransitionId { env: g, slot: u };
                }
            };
            let info = self
                .transition_into(
                    id,
                    &mut batch.obs[row * OBS_LEN..(row + 1) * OBS_LEN],
                    &mut batch.next_obs[row * OBS_LEN..(row + 1) * OBS_LEN],
                )
                .expect("checked sampleable");
            batch.actions[row] = info.action;
            batch.rewards[row] = info.reward;
            batch.terminal[row] = if info.terminated { 1.0 } else { 0.0 };
            batch.index[row] = (id.env * cap + id.slot) as u32;
        }
        Ok(())
    }
}

// ───────────────────────────────── Acting ─────────────────────────────────

/// The index of the first largest value of each row of `q` (`[rows × n]`).
pub fn argmax_rows(q: &[f32], n: usize) -> Vec<u32> {
    q.chunks_exact(n)
        .map(|row| {
            let mut best = 0;
            for (j, &v) in row.iter().enumerate() {
                if v > row[best] {
                    best = j;
                }
            }
            best as u32
        })
        .collect()
}

/// ε-greedy on top of a greedy action: one uniform draw decides; an exploring step draws the
/// action uniformly from `0..n` (a second draw).
pub fn epsilon_greedy(greedy: u32, n: u32, eps: f64, rng: &mut impl Rng) -> u32 {
    if rng.random::<f64>() < eps {
        rng.random_range(0..n)
    } else {
        greedy
    }
}

/// Q-values `[B × n]` of stacks `[B × 4 × 84 × 84]` with a plain (non-autodiff) network.
fn q_values(net: &NatureCnn, stacks: &[u8], device: &Device) -> Vec<f32> {
    net.forward(frames_tensor(stacks, device))
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32 Q-values")
}

/// A trained (or loaded) Q-network for acting.
pub struct DqnAgent {
    net: NatureCnn,
    device: Device,
    pub n_actions: u32,
    pub env_id: String,
    /// Env steps of training behind these weights.
    pub steps: u64,
    /// SHA-256 (hex) of the `q.bpk` bytes these weights were saved as.
    pub hash: String,
}

impl DqnAgent {
    /// Reads `dir/dqn.json` and `dir/q.bpk` onto `device` (a plain device). Refuses a network
    /// file that is not the one `dqn.json` was written with.
    pub fn load(dir: &Path, device: &Device) -> Result<DqnAgent> {
        let file = DqnFile::read(dir)?;
        let qpath = dir.join(Q_FILE);
        let bytes =
            std::fs::read(&qpath).with_context(|| format!("reading {}", qpath.display()))?;
        let hash = sha256_hex(&bytes);
        ensure!(
            hash == file.q_sha256,
            "{}: SHA-256 {hash} is not the {} that {} was written with (a run interrupted between the two writes?)",
            qpath.display(),
            file.q_sha256,
            DQN_JSON
        );
        let record =
            burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
                .map_err(|e| anyhow::anyhow!("{}: {e}", qpath.display()))?;
        let net = NatureCnn::init(file.n_actions as usize, 0, device)
            .try_load_record(record)
            .map_err(|e| anyhow::anyhow!("{}: {e}", qpath.display()))?;
        Ok(DqnAgent {
            net,
            device: device.clone(),
            n_actions: file.n_actions,
            env_id: file.env_id,
            steps: file.steps,
            hash,
        })
    }

    /// Q-values `[B × n_actions]` of stacks `[B × 4 × 84 × 84]`.
    pub fn q_values(&self, stacks: &[u8]) -> Vec<f32> {
        q_values(&self.net, stacks, &self.device)
    }

    /// The greedy action of each stack (one batched forward).
    pub fn greedy(&self, stacks: &[u8]) -> Vec<u32> {
        argmax_rows(&self.q_values(stacks), self.n_actions as usize)
    }

    /// ε-greedy actions for stacks `[B × 4 × 84 × 84]`, rows in order, all from `rng`
    /// ([`epsilon_greedy`]).
    pub fn act(&self, stacks: &[u8], eps: f64, rng: &mut impl Rng) -> Vec<u32> {
        self.greedy(stacks)
            .into_iter()
            .map(|a| epsilon_greedy(a, self.n_actions, eps, rng))
            .collect()
    }
}

pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    anneal_datasets::hex(&Sha256::digest(bytes))
}

// ───────────────────────────────── Run directory ─────────────────────────────────

/// What a run reports when it ends (and, so far, at each save).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DqnSummary {
    /// Env steps done (≥ `total_steps` at the end: the last batched step may overshoot by
    /// fewer than W × N).
    pub steps: u64,
    pub updates: u64,
    /// Finished episodes.
    pub episodes: u64,
    /// Mean raw return of the last (up to) 100 finished episodes.
    pub mean_return_last_100: Option<f64>,
    /// Best such mean over the run (over windows of 100 episodes once 100 exist).
    pub best_mean_return_100: Option<f64>,
    /// ε at the last step.
    pub final_epsilon: f64,
    /// Mean Huber loss of the last (up to) 1000 updates.
    pub mean_loss_last_1000: Option<f64>,
    pub wall_s: f64,
    /// Env steps per second over the whole run.
    pub steps_per_sec: f64,
    /// Env steps per second before learning starts (random actions, no network).
    pub random_phase_steps_per_sec: Option<f64>,
    /// Env steps per second once learning runs (acting with the network + updates).
    pub learning_steps_per_sec: Option<f64>,
    /// Seconds spent in the acting forward passes (after learning starts).
    pub seconds_acting: f64,
    /// Seconds spent waiting for the envs' batched steps.
    pub seconds_env: f64,
    /// Seconds spent in updates (sampling, target, forward, backward, Adam).
    pub seconds_updates: f64,
    /// Whether `total_steps` were reached.
    pub complete: bool,
}

/// `dqn.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DqnFile {
    /// [`DQN_FORMAT`].
    pub format: String,
    pub env_id: String,
    /// The extra `gymnasium.make` kwargs beside `"preprocess": "dqn"`.
    pub extra_kwargs: Option<serde_json::Value>,
    pub n_actions: u32,
    pub seed: u64,
    pub config: DqnConfig,
    /// Env steps behind the saved network.
    pub steps: u64,
    /// SHA-256 of `q.bpk` as written with this file.
    pub q_sha256: String,
    pub summary: DqnSummary,
    pub anneal_version: String,
}

impl DqnFile {
    pub fn read(dir: &Path) -> Result<DqnFile> {
        let p = dir.join(DQN_JSON);
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let f: DqnFile =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
        ensure!(
            f.format == DQN_FORMAT,
            "{}: format {:?}, this build reads {DQN_FORMAT:?}",
            p.display(),
            f.format
        );
        Ok(f)
    }
}

/// Progress of [`train_dqn`], reported after every batched step in which an episode ended
/// and at least every 1000 env steps.
#[derive(Debug, Clone, PartialEq)]
pub struct DqnProgress {
    pub steps: u64,
    pub total_steps: u64,
    pub updates: u64,
    pub episodes: u64,
    pub epsilon: f64,
    /// Raw return of the episode that ended last.
    pub last_return: Option<f64>,
    pub mean_return_last_100: Option<f64>,
    /// Mean loss of the updates since the previous report.
    pub loss: Option<f64>,
    /// Env steps per second over the last ≥ 2 s.
    pub steps_per_sec: f64,
}

/// One row of `curve.csv`.
#[derive(Debug, Clone, PartialEq)]
struct CurveRow {
    step: u64,
    episode: u64,
    ret: f64,
    length: u64,
    epsilon: f64,
    loss: Option<f64>,
    steps_per_sec: f64,
}

const CURVE_HEADER: &str = "step,episode,return,length,epsilon,loss,steps_per_sec\n";

fn write_curve(path: &Path, rows: &[CurveRow]) -> Result<()> {
    let mut s = String::with_capacity(64 * (rows.len() + 1));
    s.push_str(CURVE_HEADER);
    for r in rows {
        use std::fmt::Write;
        let loss = r.loss.map(|l| format!("{l:.6}")).unwrap_or_default();
        let _ = writeln!(
            s,
            "{},{},{},{},{:.5},{},{:.1}",
            r.step, r.episode, r.ret, r.length, r.epsilon, loss, r.steps_per_sec
        );
    }
    anneal_datasets::atomic_write(path, s.as_bytes()).map_err(|e| anyhow::anyhow!("{e}"))
}

/// The network's burn record as bytes (what `q.bpk` holds).
fn record_bytes(net: &NatureCnn) -> Result<Vec<u8>> {
    let bytes = net
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| anyhow::anyhow!("serialising the Q-network: {e}"))?;
    Ok(bytes.to_vec())
}

/// Trains the online DQN on `env_id` (an ALE id) with the DQN preprocessing on burn-flex (the
/// CPU backend) and writes the run directory `out_dir`; see [`train_dqn_agent`].
pub fn train_dqn(
    cfg: &DqnConfig,
    env_id: &str,
    extra_kwargs: Option<&serde_json::Value>,
    seed: u64,
    out_dir: &Path,
    on_progress: &mut dyn FnMut(&DqnProgress),
) -> Result<DqnSummary> {
    train_dqn_agent(
        cfg,
        env_id,
        extra_kwargs,
        seed,
        out_dir,
        &Device::flex(),
        on_progress,
    )
    .map(|(s, _)| s)
}

/// [`train_dqn`] on `device` (a plain device; autodiff is added here), also returning the
/// trained agent in memory (the weights `q.bpk` holds).
pub fn train_dqn_agent(
    cfg: &DqnConfig,
    env_id: &str,
    extra_kwargs: Option<&serde_json::Value>,
    seed: u64,
    out_dir: &Path,
    device: &Device,
    on_progress: &mut dyn FnMut(&DqnProgress),
) -> Result<(DqnSummary, DqnAgent)> {
    cfg.validate()?;
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let t0 = Instant::now();
    let mut pool = VecEnv::start(crate::env::pool_config(
        env_id,
        cfg.workers,
        cfg.envs_per_worker,
        seed,
        extra_kwargs,
    ))
    .with_context(|| {
        format!(
            "starting {} × {} envs of {env_id}",
            cfg.workers, cfg.envs_per_worker
        )
    })?;
    let spec = pool.spec().clone();
    let n_actions = match spec.action {
        ActionSpace::Discrete { n, start: 0 } if n >= 1 => n as u32,
        ref a => {
            bail!("{env_id}: the DQN needs a Discrete(n) action space starting at 0, got {a:?}")
        }
    };
    ensure!(
        spec.obs.dtype == ObsDtype::U8 && spec.obs.len() == FRAME_LEN,
        "{env_id}: expected 84 × 84 u8 frames from the DQN preprocessing, got {:?} {:?}",
        spec.obs.dtype,
        spec.obs.shape
    );
    let n_envs = pool.num_envs();

    let plain = device.clone();
    let ad = device.clone().autodiff();
    let mut online = NatureCnn::init(n_actions as usize, seed, &ad);
    let mut target = online.valid();
    let mut opt = AdamConfig::new().with_epsilon(cfg.adam_eps as f32).init();
    let mut memory = ReplayMemory::new(cfg.replay_capacity, n_envs)?;
    let mut stacker = FrameStacker::new(n_envs);
    let mut batch = FrameBatch::new(cfg.batch_size);
    let mut act_rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0xD0_0AC7);
    let mut sample_rng = rand::rngs::StdRng::seed_from_u64(seed ^ 0x5A_3B1E);

    {
        let obs = pool.reset(&vec![None; n_envs])?.u8();
        for g in 0..n_envs {
            let f = &obs[g * FRAME_LEN..(g + 1) * FRAME_LEN];
            stacker.reset(g, f);
            memory.begin(g, f);
        }
    }

    let mut steps = 0u64;
    let mut updates = 0u64;
    let mut episodes = 0u64;
    let mut ep_return = vec![0.0f64; n_envs];
    let mut ep_len = vec![0u64; n_envs];
    let mut returns: Vec<f64> = Vec::new();
    let mut best_mean_100: Option<f64> = None;
    let mut rows: Vec<CurveRow> = Vec::new();
    let mut losses_since_row = (0.0f64, 0u64);
    let mut losses_since_report = (0.0f64, 0u64);
    let mut recent_losses: std::collections::VecDeque<f64> = std::collections::VecDeque::new();
    let mut actions = vec![0i64; n_envs];
    let mut next_save = cfg.save_every;
    let mut last_report = 0u64;
    let (mut win_t, mut win_steps, mut rate) = (Instant::now(), 0u64, 0.0f64);
    let mut learn_start: Option<(Instant, u64)> = None;
    let mut random_rate: Option<f64> = None;
    let mut last_hash = String::new();
    // Seconds spent acting with the network, stepping the envs, updating.
    let mut secs = (0.0f64, 0.0f64, 0.0f64);
    let loop_t0 = Instant::now();

    let mean_last_100 = |r: &[f64]| -> Option<f64> {
        if r.is_empty() {
            return None;
        }
        let w = &r[r.len().saturating_sub(100)..];
        Some(w.iter().sum::<f64>() / w.len() as f64)
    };

    while steps < cfg.total_steps {
        let eps = cfg.epsilon(steps);
        if steps < cfg.learning_starts {
            for a in actions.iter_mut() {
                *a = act_rng.random_range(0..n_actions) as i64;
            }
        } else {
            if learn_start.is_none() {
                let dt = loop_t0.elapsed().as_secs_f64();
                random_rate = (dt > 0.0).then(|| steps as f64 / dt);
                learn_start = Some((Instant::now(), steps));
            }
            let ta = Instant::now();
            let greedy = argmax_rows(
                &q_values(&online.valid(), stacker.all(), &plain),
                n_actions as usize,
            );
            secs.0 += ta.elapsed().as_secs_f64();
            for (a, g) in actions.iter_mut().zip(greedy) {
                *a = epsilon_greedy(g, n_actions, eps, &mut act_rng) as i64;
            }
        }
        let te = Instant::now();
        let out = pool.step(Actions::Discrete(&actions))?;
        secs.1 += te.elapsed().as_secs_f64();
        let next = out.next_obs.u8();
        let obs = out.obs.u8();
        let mut any_ended = false;
        for g in 0..n_envs {
            let nf = &next[g * FRAME_LEN..(g + 1) * FRAME_LEN];
            let (term, trunc) = (out.terminated[g], out.truncated[g]);
            memory.push(g, actions[g] as u32, out.reward[g] as f32, term, trunc, nf);
            ep_return[g] += out.reward[g];
            ep_len[g] += 1;
            if term || trunc {
                any_ended = true;
                let f = &obs[g * FRAME_LEN..(g + 1) * FRAME_LEN];
                memory.begin(g, f);
                stacker.reset(g, f);
                episodes += 1;
                returns.push(ep_return[g]);
                if returns.len() >= 100 {
                    let m = mean_last_100(&returns).expect("non-empty");
                    best_mean_100 = Some(best_mean_100.map_or(m, |b: f64| b.max(m)));
                }
                let loss = (losses_since_row.1 > 0)
                    .then(|| losses_since_row.0 / losses_since_row.1 as f64);
                losses_since_row = (0.0, 0);
                rows.push(CurveRow {
                    step: steps + n_envs as u64,
                    episode: episodes,
                    ret: ep_return[g],
                    length: ep_len[g],
                    epsilon: eps,
                    loss,
                    steps_per_sec: if rate > 0.0 {
                        rate
                    } else {
                        (steps + n_envs as u64) as f64 / loop_t0.elapsed().as_secs_f64().max(1e-9)
                    },
                });
                ep_return[g] = 0.0;
                ep_len[g] = 0;
            } else {
                stacker.push(g, nf);
            }
        }
        steps += n_envs as u64;

        // Updates: one per `train_every` env steps once `learning_starts` steps are stored.
        if steps >= cfg.learning_starts {
            let due = (steps - cfg.learning_starts) / cfg.train_every;
            let tu = Instant::now();
            while updates < due {
                let loss = dqn_update(
                    cfg,
                    &mut online,
                    &target,
                    &mut opt,
                    &memory,
                    &mut batch,
                    &mut sample_rng,
                    n_actions as usize,
                    &plain,
                    &ad,
                )?;
                if !loss.is_finite() {
                    bail!("the DQN loss is {loss} at update {updates} (env step {steps}): training diverged; the last saved network is the one in {}", out_dir.display());
                }
                updates += 1;
                losses_since_row.0 += loss;
                losses_since_row.1 += 1;
                losses_since_report.0 += loss;
                losses_since_report.1 += 1;
                recent_losses.push_back(loss);
                if recent_losses.len() > 1000 {
                    recent_losses.pop_front();
                }
                if updates.is_multiple_of(cfg.target_update_every) {
                    target = online.valid();
                }
            }
            secs.2 += tu.elapsed().as_secs_f64();
        }

        let now = Instant::now();
        if now.duration_since(win_t).as_secs_f64() >= 2.0 {
            rate = (steps - win_steps) as f64 / now.duration_since(win_t).as_secs_f64();
            win_t = now;
            win_steps = steps;
        }
        if any_ended || steps - last_report >= 1000 {
            last_report = steps;
            let loss = (losses_since_report.1 > 0)
                .then(|| losses_since_report.0 / losses_since_report.1 as f64);
            losses_since_report = (0.0, 0);
            on_progress(&DqnProgress {
                steps,
                total_steps: cfg.total_steps,
                updates,
                episodes,
                epsilon: eps,
                last_return: returns.last().copied(),
                mean_return_last_100: mean_last_100(&returns),
                loss,
                steps_per_sec: if rate > 0.0 {
                    rate
                } else {
                    steps as f64 / loop_t0.elapsed().as_secs_f64().max(1e-9)
                },
            });
        }

        let done = steps >= cfg.total_steps;
        if steps >= next_save || done {
            while next_save <= steps {
                next_save += cfg.save_every;
            }
            let wall = t0.elapsed().as_secs_f64();
            let summary = DqnSummary {
                steps,
                updates,
                episodes,
                mean_return_last_100: mean_last_100(&returns),
                best_mean_return_100: best_mean_100,
                final_epsilon: cfg.epsilon(steps),
                mean_loss_last_1000: (!recent_losses.is_empty())
                    .then(|| recent_losses.iter().sum::<f64>() / recent_losses.len() as f64),
                wall_s: wall,
                steps_per_sec: steps as f64 / loop_t0.elapsed().as_secs_f64().max(1e-9),
                random_phase_steps_per_sec: random_rate.or_else(|| {
                    (steps > 0).then(|| steps as f64 / loop_t0.elapsed().as_secs_f64().max(1e-9))
                }),
                learning_steps_per_sec: learn_start.and_then(|(t, s)| {
                    let dt = t.elapsed().as_secs_f64();
                    (dt > 0.0 && steps > s).then(|| (steps - s) as f64 / dt)
                }),
                seconds_acting: secs.0,
                seconds_env: secs.1,
                seconds_updates: secs.2,
                complete: done,
            };
            last_hash = save_run(
                out_dir,
                &online.valid(),
                env_id,
                extra_kwargs,
                n_actions,
                seed,
                cfg,
                &summary,
                &rows,
            )?;
            if done {
                pool.close()?;
                let agent = DqnAgent {
                    net: online.valid(),
                    device: plain.clone(),
                    n_actions,
                    env_id: env_id.to_string(),
                    steps,
                    hash: last_hash,
                };
                return Ok((summary, agent));
            }
        }
    }
    unreachable!("the loop returns once total_steps are done (last hash {last_hash})")
}

/// Writes `q.bpk`, `curve.csv` and `dqn.json` (in that order, each atomically); returns the
/// network's SHA-256.
#[allow(clippy::too_many_arguments)]
fn save_run(
    dir: &Path,
    net: &NatureCnn,
    env_id: &str,
    extra_kwargs: Option<&serde_json::Value>,
    n_actions: u32,
    seed: u64,
    cfg: &DqnConfig,
    summary: &DqnSummary,
    rows: &[CurveRow],
) -> Result<String> {
    let bytes = record_bytes(net)?;
    let hash = sha256_hex(&bytes);
    anneal_datasets::atomic_write(&dir.join(Q_FILE), &bytes).map_err(|e| anyhow::anyhow!("{e}"))?;
    write_curve(&dir.join(CURVE_CSV), rows)?;
    // TensorBoard's view of curve.csv (FORMAT.md), rewritten with it: one event per episode
    // at its env step, tagged dqn/<column>.
    anneal_tblog::CsvMirror::open(
        dir,
        "curve",
        &dir.join(CURVE_CSV),
        CURVE_HEADER,
        "step",
        "dqn",
    )
    .with_context(|| format!("{}: writing the TensorBoard events", dir.display()))?;
    let file = DqnFile {
        format: DQN_FORMAT.into(),
        env_id: env_id.into(),
        extra_kwargs: extra_kwargs.cloned(),
        n_actions,
        seed,
        config: cfg.clone(),
        steps: summary.steps,
        q_sha256: hash.clone(),
        summary: summary.clone(),
        anneal_version: env!("CARGO_PKG_VERSION").into(),
    };
    let text = serde_json::to_string_pretty(&file).expect("serialises");
    anneal_datasets::atomic_write(&dir.join(DQN_JSON), text.as_bytes())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(hash)
}

/// One DQN update (Mnih et al. 2015, BCQ's `DQN.train`): `y = clip(r) + γ (1 − terminal)
/// max_a' Q̄(s', a')` on the plain target network, Huber loss of `Q(s, a) − y` (mean over the
/// batch), one Adam step. Returns the loss.
#[allow(clippy::too_many_arguments)]
fn dqn_update(
    cfg: &DqnConfig,
    online: &mut NatureCnn,
    target: &NatureCnn,
    opt: &mut burn::optim::ModuleOptimizer,
    memory: &ReplayMemory,
    batch: &mut FrameBatch,
    rng: &mut impl Rng,
    n_actions: usize,
    plain: &Device,
    ad: &Device,
) -> Result<f64> {
    memory.sample_into(rng, batch)?;
    let b = batch.size;
    // TD target on the plain device: no autodiff node is built on the target's parameters.
    let q_next = target
        .forward(frames_tensor(&batch.next_obs, plain))
        .max_dim(1)
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32");
    let y: Vec<f32> = (0..b)
        .map(|i| {
            let r = if cfg.clip_rewards {
                batch.rewards[i].clamp(-1.0, 1.0)
            } else {
                batch.rewards[i]
            };
            r + (cfg.gamma as f32) * (1.0 - batch.terminal[i]) * q_next[i]
        })
        .collect();
    let mut onehot = vec![0.0f32; b * n_actions];
    for i in 0..b {
        onehot[i * n_actions + batch.actions[i] as usize] = 1.0;
    }
    let q = online.forward(frames_tensor(&batch.obs, ad));
    let mask: Tensor<2> = Tensor::from_data(TensorData::new(onehot, [b, n_actions]), ad);
    let y: Tensor<2> = Tensor::from_data(TensorData::new(y, [b, 1]), ad);
    let q_sa = (q * mask).sum_dim(1);
    let abs = (q_sa - y).abs();
    let c = abs.clone().clamp_max(cfg.huber_delta);
    let loss = (c.clone() * c.clone()).mul_scalar(0.5) + (abs - c).mul_scalar(cfg.huber_delta);
    let loss = loss.mean();
    let value = loss.clone().into_data().try_into_vec::<f32>().expect("f32")[0] as f64;
    let mut grads = loss.backward();
    let gp = GradientsParams::from_module(&mut grads, &*online);
    *online = opt.step(cfg.lr, online.clone(), gp);
    Ok(value)
}
