//! [`VecEnv`]: W sidecars × N envs each, driven as one batched vector env.

use crate::channel::{create_node, Channel, Reply, SpinPolicy, Svc, Wait};
use crate::error::{BridgeError, Result};
use crate::protocol::{self, ActionsRef, Header, ObsSliceMut, Reader, OP_ERROR, REPLY_BIT};
use crate::sidecar::{default_python, Launch, Sidecar};
use crate::spec::{ActionSpace, EnvSpec, ObsDtype};
use iceoryx2::node::Node;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// How to start a pool. `PoolConfig::new(env_id)` gives the defaults.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    /// Any registered gymnasium id (`Hopper-v5`, `ALE/Pong-v5`, `anneal/Counting-v0`, ...).
    pub env_id: String,
    /// Number of sidecar processes (W).
    pub workers: usize,
    /// Envs per sidecar (N); the pool has W × N envs.
    pub envs_per_worker: usize,
    /// Env `g` (global index) uses `seed + g` for its first reset when no seed is given.
    pub seed: u64,
    /// JSON object of keyword arguments for `gymnasium.make`.
    pub env_kwargs: Option<String>,
    /// Python modules the sidecar imports first (they may register env ids).
    pub imports: Vec<String>,
    /// The Python interpreter; `None` means [`default_python`].
    pub python: Option<PathBuf>,
    /// Extra environment variables for the sidecars (e.g. `PYTHONPATH`).
    pub extra_env: Vec<(String, String)>,
    /// How long a sidecar may take to start (imports, env creation).
    pub start_timeout: Duration,
    /// How long one request may take before the sidecar counts as stuck (default 60 s, or
    /// `$ANNEAL_REPLY_TIMEOUT` seconds).
    pub reply_timeout: Duration,
    /// While blocked on a reply, how often the sidecar's liveness is checked. A dead
    /// sidecar is reported within about this time.
    pub liveness_poll: Duration,
    /// The Rust side's wait policy. Spinning (with the core yielded between polls) is
    /// faster than blocking even when sidecars outnumber cores: measured on 2 cores with
    /// 2 × 4 Hopper envs, spinning on both sides gave about 1.3× the steps/s of blocking.
    pub spin: SpinPolicy,
    /// The sidecar's spin budget before it blocks, in microseconds.
    pub sidecar_spin_us: u32,
    /// Check actions on the Rust side before sending (length, NaN / inf, discrete range).
    /// The sidecar checks them again either way.
    pub validate_actions: bool,
    /// Let NaN and ±inf actions through (both sides).
    pub allow_nonfinite: bool,
    /// What simulates the envs in each sidecar (`--engine`); gymnasium by default.
    pub engine: Engine,
    /// With [`Engine::Envpool`]: serve seeded resets unseeded instead of refusing them
    /// (`--ignore-reset-seeds`). Episodes then do not replay from their seeds.
    pub ignore_reset_seeds: bool,
    /// With [`Engine::Envpool`]: each sidecar's EnvPool threads (`--engine-threads`). None:
    /// the cores this process may use divided among the workers (at least 1, at most N), so
    /// that W sidecars do not start W × cores threads on one machine.
    pub engine_threads: Option<usize>,
}

/// The sidecar's simulator (docs/sim-bridge.md, "Engines").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Engine {
    /// One gymnasium env per pool env, stepped in turn: the default and the reference.
    #[default]
    Gymnasium,
    /// One EnvPool instance per sidecar steps its N envs in C++ threads (python-sim's `envpool`
    /// extra). Serves Hopper-v5, Walker2d-v5 and HalfCheetah-v5 only; its resets take no seed,
    /// so a seeded reset is refused unless [`PoolConfig::ignore_reset_seeds`].
    Envpool,
}

impl Engine {
    /// The name on the sidecar's command line (`--engine NAME`).
    pub fn name(self) -> &'static str {
        match self {
            Engine::Gymnasium => "gymnasium",
            Engine::Envpool => "envpool",
        }
    }
}

impl std::str::FromStr for Engine {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "gymnasium" => Ok(Engine::Gymnasium),
            "envpool" => Ok(Engine::Envpool),
            _ => Err(format!("unknown engine `{s}` (known: gymnasium, envpool)")),
        }
    }
}

impl std::fmt::Display for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `$ANNEAL_REPLY_TIMEOUT` (seconds) if set to a positive number, else 60 s: how long one
/// request may take before a sidecar counts as stuck, settable without code for envs that are
/// legitimately slow.
fn reply_timeout_from_env() -> Duration {
    let default = Duration::from_secs(60);
    match std::env::var("ANNEAL_REPLY_TIMEOUT") {
        Ok(v) => match v.trim().parse::<f64>() {
            Ok(s) if s.is_finite() && s > 0.0 => Duration::from_secs_f64(s),
            _ => {
                tracing::warn!(
                    "ANNEAL_REPLY_TIMEOUT={v:?} is not a positive number of seconds; using 60"
                );
                default
            }
        },
        Err(_) => default,
    }
}

impl PoolConfig {
    pub fn new(env_id: impl Into<String>) -> Self {
        PoolConfig {
            env_id: env_id.into(),
            workers: 1,
            envs_per_worker: 1,
            seed: 0,
            env_kwargs: None,
            imports: Vec::new(),
            python: None,
            extra_env: Vec::new(),
            start_timeout: Duration::from_secs(120),
            reply_timeout: reply_timeout_from_env(),
            liveness_poll: Duration::from_millis(20),
            spin: SpinPolicy::default(),
            sidecar_spin_us: 200,
            validate_actions: true,
            allow_nonfinite: false,
            engine: Engine::Gymnasium,
            ignore_reset_seeds: false,
            engine_threads: None,
        }
    }
    pub fn workers(mut self, w: usize) -> Self {
        self.workers = w;
        self
    }
    pub fn envs_per_worker(mut self, n: usize) -> Self {
        self.envs_per_worker = n;
        self
    }
    pub fn seed(mut self, s: u64) -> Self {
        self.seed = s;
        self
    }
    pub fn env_kwargs(mut self, json: impl Into<String>) -> Self {
        self.env_kwargs = Some(json.into());
        self
    }
    pub fn engine(mut self, e: Engine) -> Self {
        self.engine = e;
        self
    }
    pub fn ignore_reset_seeds(mut self, yes: bool) -> Self {
        self.ignore_reset_seeds = yes;
        self
    }
    pub fn engine_threads(mut self, threads: usize) -> Self {
        self.engine_threads = Some(threads);
        self
    }
    /// The wait the pool uses: `spin`, except that [`SpinPolicy::Adaptive`] blocks at once
    /// under [`Engine::Envpool`]. Its batches run in EnvPool's C++ threads, which need the
    /// cores a spinning client takes: on 2 cores (Zen 5), quiet, 2 × 4 Hopper envs ran at
    /// 15.6K steps/s spinning and 21.4K blocking, 1 × 8 at 17.7K and 24.7K, in one-round runs of
    /// `anneal bench env` (docs/sim-bridge.md).
    /// A `Fixed` spin is kept as set.
    pub fn wait_policy(&self) -> SpinPolicy {
        match (self.spin, self.engine) {
            (SpinPolicy::Adaptive { .. }, Engine::Envpool) => SpinPolicy::Block,
            (s, _) => s,
        }
    }
    /// The EnvPool threads each sidecar starts (see [`PoolConfig::engine_threads`]); None for
    /// gymnasium.
    pub fn sidecar_engine_threads(&self) -> Option<usize> {
        if self.engine != Engine::Envpool {
            return None;
        }
        Some(self.engine_threads.unwrap_or_else(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            (cores / self.workers.max(1)).clamp(1, self.envs_per_worker.max(1))
        }))
    }
}

/// Observations of all envs, flattened env-major, in the env's dtype.
#[derive(Debug, Clone, PartialEq)]
pub enum ObsBuf {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl ObsBuf {
    fn zeros(dtype: ObsDtype, n: usize) -> Self {
        match dtype {
            ObsDtype::F32 => ObsBuf::F32(vec![0.0; n]),
            ObsDtype::U8 => ObsBuf::U8(vec![0; n]),
        }
    }
    /// The f32 observations; panics for a u8 env (check `spec().obs.dtype`).
    pub fn f32(&self) -> &[f32] {
        match self {
            ObsBuf::F32(v) => v,
            ObsBuf::U8(_) => panic!("observations are u8, not f32"),
        }
    }
    /// The u8 observations; panics for an f32 env.
    pub fn u8(&self) -> &[u8] {
        match self {
            ObsBuf::U8(v) => v,
            ObsBuf::F32(_) => panic!("observations are f32, not u8"),
        }
    }
    fn rows_mut(&mut self, from: usize, to: usize) -> ObsSliceMut<'_> {
        match self {
            ObsBuf::F32(v) => ObsSliceMut::F32(&mut v[from..to]),
            ObsBuf::U8(v) => ObsSliceMut::U8(&mut v[from..to]),
        }
    }
    fn copy_rows(&mut self, src: &ObsBuf, from: usize, to: usize) {
        match (self, src) {
            (ObsBuf::F32(d), ObsBuf::F32(s)) => d[from..to].copy_from_slice(&s[from..to]),
            (ObsBuf::U8(d), ObsBuf::U8(s)) => d[from..to].copy_from_slice(&s[from..to]),
            _ => unreachable!("buffers of one pool share a dtype"),
        }
    }
}

/// Actions for every env of a pool.
#[derive(Debug, Clone, Copy)]
pub enum Actions<'a> {
    /// `num_envs × act_len` values, env-major.
    Box(&'a [f32]),
    /// One action per env.
    Discrete(&'a [i64]),
}

/// The result of one batched step, reused from step to step.
#[derive(Debug, Clone)]
pub struct StepOutput {
    /// The observation each env's transition ended in: for an env whose episode just ended,
    /// the true final observation (the `s'` of the last transition).
    pub next_obs: ObsBuf,
    /// The observation to act on next: equal to `next_obs`, except that envs whose episode
    /// ended already hold the first observation of their next episode.
    pub obs: ObsBuf,
    pub reward: Vec<f64>,
    /// The episode ended in a terminal state: do not bootstrap.
    pub terminated: Vec<bool>,
    /// The episode was cut by a time limit: bootstrap from `next_obs`.
    pub truncated: Vec<bool>,
    /// Global indices of the envs whose episode ended at this step, increasing.
    pub ended: Vec<usize>,
}

impl StepOutput {
    /// Envs `envs` held through a step: observation kept, reward 0, no episode end.
    fn hold(&mut self, envs: std::ops::Range<usize>, obs_len: usize) {
        self.next_obs
            .copy_rows(&self.obs, envs.start * obs_len, envs.end * obs_len);
        for g in envs {
            self.reward[g] = 0.0;
            self.terminated[g] = false;
            self.truncated[g] = false;
        }
    }
}

struct Worker {
    sidecar: Sidecar,
    chan: Channel,
    seq: u32,
}

/// A pool of sidecars driven as one vector env of W × N envs.
///
/// Env `g` lives in worker `g / N` as its local env `g % N`. Every call is batched: one
/// request per worker, all workers in flight at once. The pool is `Send`, not `Sync`.
pub struct VecEnv {
    cfg: PoolConfig,
    spec: EnvSpec,
    // Field order matters on drop: workers (ports, processes) before the node.
    workers: Vec<Worker>,
    _node: Node<Svc>,
    out: StepOutput,
    was_reset: Vec<bool>,
    buf: Vec<u8>,
    broken: Option<String>,
    run_id: String,
}

static POOL_COUNTER: AtomicU64 = AtomicU64::new(0);

fn unique_run_id() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    format!(
        "{}-{}-{:x}",
        std::process::id(),
        POOL_COUNTER.fetch_add(1, Ordering::Relaxed),
        nanos & 0xffff_ffff
    )
}

impl VecEnv {
    /// Starts W sidecars, connects to each and checks that they agree on the spec.
    pub fn start(cfg: PoolConfig) -> Result<VecEnv> {
        if cfg.workers == 0 || cfg.envs_per_worker == 0 {
            return Err(BridgeError::Config(format!(
                "--workers ({}) and --envs-per-worker ({}) must be at least 1",
                cfg.workers, cfg.envs_per_worker
            )));
        }
        // Each worker is a process and each env a simulator in it: far past these a typo is
        // more likely than a plan, and the machine would thrash before saying so.
        const MAX_WORKERS: usize = 256;
        const MAX_ENVS: usize = 1024;
        if cfg.workers > MAX_WORKERS || cfg.envs_per_worker > MAX_ENVS {
            return Err(BridgeError::Config(format!(
                "--workers {} × --envs-per-worker {} is more than this bridge starts (at most \
                 {MAX_WORKERS} sidecar processes of at most {MAX_ENVS} envs each); use fewer",
                cfg.workers, cfg.envs_per_worker
            )));
        }
        if cfg.engine_threads.is_some() && cfg.engine != Engine::Envpool {
            return Err(BridgeError::Config(
                "engine_threads is for Engine::Envpool; gymnasium steps a sidecar's envs in turn"
                    .into(),
            ));
        }
        if cfg.engine_threads == Some(0) {
            return Err(BridgeError::Config(
                "engine_threads must be at least 1 (None: the default)".into(),
            ));
        }
        if cfg.ignore_reset_seeds && cfg.engine != Engine::Envpool {
            return Err(BridgeError::Config(
                "ignore_reset_seeds is for Engine::Envpool; gymnasium's resets take their seeds"
                    .into(),
            ));
        }
        if let Some(kw) = &cfg.env_kwargs {
            if !kw.trim_start().starts_with('{') {
                return Err(BridgeError::Config(format!(
                    "env_kwargs must be a JSON object, got `{kw}`"
                )));
            }
        }
        let python = cfg.python.clone().unwrap_or_else(default_python);
        let node = create_node()?;
        let run_id = unique_run_id();
        let n = cfg.envs_per_worker;

        // Start every process first so their (slow) Python imports overlap.
        let mut sidecars = Vec::with_capacity(cfg.workers);
        for w in 0..cfg.workers {
            let service = format!("anneal/{run_id}/w{w}");
            sidecars.push((
                service.clone(),
                Sidecar::spawn(
                    &Launch {
                        worker: w,
                        python: &python,
                        service: &service,
                        env_id: &cfg.env_id,
                        num_envs: n,
                        seed: cfg.seed.wrapping_add((w * n) as u64),
                        env_kwargs: cfg.env_kwargs.as_deref(),
                        imports: &cfg.imports,
                        spin_us: cfg.sidecar_spin_us,
                        allow_nonfinite: cfg.allow_nonfinite,
                        engine: cfg.engine,
                        ignore_reset_seeds: cfg.ignore_reset_seeds,
                        engine_threads: cfg.sidecar_engine_threads(),
                    },
                    &cfg.extra_env,
                )?,
            ));
        }
        let mut workers = Vec::with_capacity(cfg.workers);
        for (service, mut sidecar) in sidecars {
            sidecar.wait_ready(cfg.start_timeout)?;
            let chan = Channel::open(&node, &service)?;
            workers.push(Worker {
                sidecar,
                chan,
                seq: 0,
            });
        }
        let placeholder = EnvSpec {
            env_id: cfg.env_id.clone(),
            num_envs: 0,
            max_episode_steps: None,
            obs: crate::spec::ObsSpace {
                dtype: ObsDtype::F32,
                shape: vec![],
                low: vec![],
                high: vec![],
            },
            action: ActionSpace::Discrete { n: 0, start: 0 },
            info: String::new(),
        };
        let mut pool = VecEnv {
            out: StepOutput {
                next_obs: ObsBuf::F32(vec![]),
                obs: ObsBuf::F32(vec![]),
                reward: vec![],
                terminated: vec![],
                truncated: vec![],
                ended: vec![],
            },
            was_reset: vec![false; cfg.workers * n],
            spec: placeholder,
            workers,
            _node: node,
            buf: Vec::with_capacity(4096),
            broken: None,
            run_id,
            cfg,
        };
        pool.fetch_spec()?;
        Ok(pool)
    }

    fn fetch_spec(&mut self) -> Result<()> {
        let mut specs = Vec::with_capacity(self.workers.len());
        for w in 0..self.workers.len() {
            let seq = self.next_seq(w);
            protocol::encode_empty(&mut self.buf, protocol::OP_SPEC, seq);
            self.send(w)?;
        }
        for w in 0..self.workers.len() {
            let spec = self.receive(w, protocol::OP_SPEC, |msg, _, _| {
                protocol::decode_spec(msg).map_err(|e| e.0)
            })?;
            specs.push(spec);
        }
        let first = specs[0].clone();
        for (w, s) in specs.iter().enumerate() {
            if s.num_envs != self.cfg.envs_per_worker {
                return Err(self.protocol_error(
                    w,
                    format!(
                        "sidecar reports {} envs, {} were asked for",
                        s.num_envs, self.cfg.envs_per_worker
                    ),
                ));
            }
            if s.obs != first.obs || s.action != first.action {
                return Err(self.protocol_error(w, "sidecars disagree on the spec".into()));
            }
        }
        let total = self.num_envs_cfg();
        let obs_len = first.obs.len();
        self.out = StepOutput {
            next_obs: ObsBuf::zeros(first.obs.dtype, total * obs_len),
            obs: ObsBuf::zeros(first.obs.dtype, total * obs_len),
            reward: vec![0.0; total],
            terminated: vec![false; total],
            truncated: vec![false; total],
            ended: Vec::with_capacity(total),
        };
        self.spec = EnvSpec {
            num_envs: total,
            ..first
        };
        Ok(())
    }

    fn num_envs_cfg(&self) -> usize {
        self.cfg.workers * self.cfg.envs_per_worker
    }

    /// The spec of the envs; `num_envs` is the pool's total.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    pub fn num_envs(&self) -> usize {
        self.spec.num_envs
    }
    pub fn workers(&self) -> usize {
        self.workers.len()
    }
    /// The configuration the pool was started with.
    pub fn config(&self) -> &PoolConfig {
        &self.cfg
    }
    /// The unique id in this pool's iceoryx2 service names (`anneal/<id>/w<k>/...`).
    pub fn run_id(&self) -> &str {
        &self.run_id
    }
    /// Process ids of the sidecars, by worker.
    pub fn worker_pids(&self) -> Vec<u32> {
        self.workers.iter().map(|w| w.sidecar.pid).collect()
    }
    /// The observations to act on (after the last reset or step).
    pub fn obs(&self) -> &ObsBuf {
        &self.out.obs
    }

    /// Resets every env; `seeds[g]` is env `g`'s seed (`None`: the env's own stream).
    pub fn reset(&mut self, seeds: &[Option<u64>]) -> Result<&ObsBuf> {
        if seeds.len() != self.num_envs() {
            return Err(BridgeError::BadReset(format!(
                "{} seeds for {} envs",
                seeds.len(),
                self.num_envs()
            )));
        }
        let envs: Vec<usize> = (0..self.num_envs()).collect();
        self.reset_envs(&envs, seeds)
    }

    /// Resets some envs (global indices, distinct) with their seeds; the other envs keep
    /// their state. Returns the observations of all envs.
    pub fn reset_envs(&mut self, envs: &[usize], seeds: &[Option<u64>]) -> Result<&ObsBuf> {
        self.check_usable()?;
        if envs.len() != seeds.len() {
            return Err(BridgeError::BadReset(format!(
                "{} env indices but {} seeds",
                envs.len(),
                seeds.len()
            )));
        }
        let total = self.num_envs();
        let mut seen = vec![false; total];
        for &g in envs {
            if g >= total {
                return Err(BridgeError::BadReset(format!(
                    "env index {g} out of range (pool has {total} envs)"
                )));
            }
            if std::mem::replace(&mut seen[g], true) {
                return Err(BridgeError::BadReset(format!("env index {g} given twice")));
            }
        }
        let n = self.cfg.envs_per_worker;
        let mut per_worker: Vec<Vec<(u32, Option<u64>)>> = vec![Vec::new(); self.workers.len()];
        for (&g, &s) in envs.iter().zip(seeds) {
            per_worker[g / n].push(((g % n) as u32, s));
        }
        for (w, items) in per_worker.iter().enumerate() {
            if !items.is_empty() {
                let seq = self.next_seq(w);
                protocol::encode_reset(&mut self.buf, seq, items);
                self.send(w)?;
            }
        }
        let obs_len = self.spec.obs.len();
        let dtype = self.spec.obs.dtype;
        for (w, items) in per_worker.iter().enumerate() {
            if items.is_empty() {
                continue;
            }
            let want: Vec<u32> = items.iter().map(|(i, _)| *i).collect();
            self.receive(w, protocol::OP_RESET, |msg, h, out| {
                if h.count as usize != want.len() {
                    return Err(format!(
                        "RESET reply for {} envs, {} asked",
                        h.count,
                        want.len()
                    ));
                }
                let mut r = Reader::body(msg);
                let idx = r.u32s(want.len()).map_err(|e| e.0)?;
                if idx != want {
                    return Err(format!("RESET reply for envs {idx:?}, asked {want:?}"));
                }
                r.align8();
                for &i in &idx {
                    let g = w * n + i as usize;
                    r.obs_into(dtype, out.obs.rows_mut(g * obs_len, (g + 1) * obs_len))
                        .map_err(|e| e.0)?;
                }
                r.finished().map_err(|e| e.0)
            })?;
            for &(i, _) in items {
                let g = w * n + i as usize;
                self.was_reset[g] = true;
                self.out
                    .next_obs
                    .copy_rows(&self.out.obs, g * obs_len, (g + 1) * obs_len);
            }
        }
        Ok(&self.out.obs)
    }

    /// Steps every env with its action. Envs whose episode ends are reset by their sidecar
    /// at once; see [`StepOutput`] for what each field holds.
    pub fn step(&mut self, actions: Actions<'_>) -> Result<&StepOutput> {
        self.step_inner(actions, None)
    }

    /// Steps only the envs with `active[g]` true; the others are held: not stepped, their
    /// observation kept, their reward 0 and both flags false (PROTOCOL.md, STEP_SOME).
    /// `actions` still covers every env, and a held env's action must still be valid (zeros
    /// are). A worker whose envs are all held gets no request at all. A rollout with a fixed
    /// number of episodes uses this for envs with no episode left, so that they cost nothing.
    pub fn step_some(&mut self, actions: Actions<'_>, active: &[bool]) -> Result<&StepOutput> {
        if active.len() != self.num_envs() {
            return Err(BridgeError::BadAction(format!(
                "an active mask of {} for {} envs",
                active.len(),
                self.num_envs()
            )));
        }
        self.step_inner(actions, Some(active))
    }

    fn step_inner(&mut self, actions: Actions<'_>, active: Option<&[bool]>) -> Result<&StepOutput> {
        self.check_usable()?;
        if let Some(g) = self.was_reset.iter().position(|r| !r) {
            return Err(BridgeError::BadAction(format!(
                "env {g} has not been reset yet; call reset() before step()"
            )));
        }
        let total = self.num_envs();
        let n = self.cfg.envs_per_worker;
        let act_len = self.spec.action.len();
        match (&self.spec.action, actions) {
            (ActionSpace::Box { .. }, Actions::Box(a)) => {
                if a.len() != total * act_len {
                    return Err(BridgeError::BadAction(format!(
                        "{} action values for {total} envs × {act_len} (expected {})",
                        a.len(),
                        total * act_len
                    )));
                }
                if self.cfg.validate_actions && !self.cfg.allow_nonfinite {
                    if let Some(i) = a.iter().position(|x| !x.is_finite()) {
                        return Err(BridgeError::NonFiniteAction {
                            env: i / act_len,
                            element: i % act_len,
                            value: a[i],
                        });
                    }
                }
            }
            (ActionSpace::Discrete { n: k, start }, Actions::Discrete(a)) => {
                if a.len() != total {
                    return Err(BridgeError::BadAction(format!(
                        "{} discrete actions for {total} envs",
                        a.len()
                    )));
                }
                if self.cfg.validate_actions {
                    if let Some(g) = a.iter().position(|&x| x < *start || x >= start + k) {
                        return Err(BridgeError::ActionOutOfRange {
                            env: g,
                            value: a[g],
                            start: *start,
                            end: start + k,
                        });
                    }
                }
            }
            (ActionSpace::Box { .. }, Actions::Discrete(_)) => {
                return Err(BridgeError::BadAction(
                    "discrete (i64) actions for a Box action space; pass Actions::Box".into(),
                ))
            }
            (ActionSpace::Discrete { .. }, Actions::Box(_)) => {
                return Err(BridgeError::BadAction(
                    "continuous (f32) actions for a Discrete action space; pass Actions::Discrete"
                        .into(),
                ))
            }
        }
        // Worker w's mask: None for a plain STEP, Some for STEP_SOME; a worker whose envs are
        // all held gets no request.
        let mask_of = |w: usize| active.map(|a| &a[w * n..(w + 1) * n]);
        let all_held = |m: Option<&[bool]>| m.is_some_and(|m| !m.contains(&true));
        for w in 0..self.workers.len() {
            let mask = mask_of(w);
            if all_held(mask) {
                continue;
            }
            let seq = self.next_seq(w);
            let chunk = match actions {
                Actions::Box(a) => ActionsRef::Box(&a[w * n * act_len..(w + 1) * n * act_len]),
                Actions::Discrete(a) => ActionsRef::Discrete(&a[w * n..(w + 1) * n]),
            };
            match mask {
                None => protocol::encode_step(&mut self.buf, seq, n as u32, chunk),
                Some(m) => protocol::encode_step_some(&mut self.buf, seq, n as u32, chunk, m),
            }
            self.send(w)?;
        }
        self.out.ended.clear();
        let obs_len = self.spec.obs.len();
        let dtype = self.spec.obs.dtype;
        for w in 0..self.workers.len() {
            let (lo, hi) = (w * n, (w + 1) * n);
            let mask = mask_of(w);
            if all_held(mask) {
                self.out.hold(lo..hi, obs_len);
                continue;
            }
            let op = if mask.is_some() {
                protocol::OP_STEP_SOME
            } else {
                protocol::OP_STEP
            };
            self.receive(w, op, |msg, h, out| {
                if h.count as usize != n {
                    return Err(format!(
                        "{} reply for {} envs, expected {n}",
                        protocol::op_name(op),
                        h.count
                    ));
                }
                decode_step_into(msg, dtype, obs_len, lo, hi, mask, out).map_err(|e| e.0)
            })?;
        }
        Ok(&self.out)
    }

    /// Sends CLOSE to every sidecar, waits for them to exit and reaps them.
    pub fn close(mut self) -> Result<()> {
        let r = self.close_inner();
        self.broken = Some(" (closed)".into());
        r
    }

    fn close_inner(&mut self) -> Result<()> {
        if self.broken.is_some() {
            return Ok(());
        }
        let mut first_err = None;
        for w in 0..self.workers.len() {
            let seq = self.next_seq(w);
            protocol::encode_empty(&mut self.buf, protocol::OP_CLOSE, seq);
            if let Err(e) = self.send(w) {
                first_err.get_or_insert(e);
            }
        }
        for w in 0..self.workers.len() {
            if let Err(e) = self.reply(w, protocol::OP_CLOSE) {
                first_err.get_or_insert(e);
            }
        }
        for w in &mut self.workers {
            w.sidecar.stop(Duration::from_secs(2));
        }
        first_err.map_or(Ok(()), Err)
    }

    /// Sends raw bytes to one worker and returns the raw reply (for protocol tests).
    #[doc(hidden)]
    pub fn request_raw(&mut self, worker: usize, msg: &[u8]) -> Result<Vec<u8>> {
        self.check_usable()?;
        self.buf.clear();
        self.buf.extend_from_slice(msg);
        self.send(worker)?;
        let sample = self.wait(worker, Instant::now(), "raw request")?;
        Ok(sample.payload().to_vec())
    }

    fn check_usable(&self) -> Result<()> {
        match &self.broken {
            Some(why) => Err(BridgeError::Closed(why.clone())),
            None => Ok(()),
        }
    }

    fn next_seq(&mut self, w: usize) -> u32 {
        let wk = &mut self.workers[w];
        wk.seq = wk.seq.wrapping_add(1);
        wk.seq
    }

    fn send(&mut self, w: usize) -> Result<()> {
        let r = self.workers[w].chan.send(&self.buf);
        if let Err(e) = &r {
            self.broken = Some(format!(" after an earlier error: {e}"));
        }
        r
    }

    fn protocol_error(&mut self, worker: usize, message: String) -> BridgeError {
        self.broken = Some(format!(" after a protocol error: {message}"));
        BridgeError::Protocol { worker, message }
    }

    fn wait(&mut self, w: usize, sent: Instant, op: &'static str) -> Result<Reply> {
        let (spin, poll, timeout) = (
            self.cfg.wait_policy(),
            self.cfg.liveness_poll,
            self.cfg.reply_timeout,
        );
        let wk = &mut self.workers[w];
        let sidecar = &mut wk.sidecar;
        let res = wk.chan.wait(sent, spin, poll, timeout, || {
            sidecar.exit_status().is_none()
        });
        let err = match res {
            Ok(Wait::Reply(s)) => return Ok(s),
            Ok(Wait::Dead) => BridgeError::Died {
                worker: w,
                pid: wk.sidecar.pid,
                op,
                status: wk.sidecar.exit_status().unwrap_or_default(),
                stderr: wk.sidecar.stderr_tail(),
            },
            Ok(Wait::TimedOut) => BridgeError::Timeout {
                worker: w,
                pid: wk.sidecar.pid,
                op,
                timeout,
                stderr: wk.sidecar.stderr_tail(),
            },
            Err(e) => e,
        };
        self.broken = Some(format!(" after an earlier error: {err}"));
        Err(err)
    }

    /// Waits for worker `w`'s reply to the request just sent with op `op` and checks its
    /// header. An ERROR reply becomes [`BridgeError::Remote`].
    fn reply(&mut self, w: usize, op: u16) -> Result<(Reply, Header)> {
        let name = protocol::op_name(op);
        let want_seq = self.workers[w].seq;
        let sent = Instant::now();
        loop {
            let sample = self.wait(w, sent, name)?;
            let msg = sample.payload();
            let h = match Header::parse(msg) {
                Ok(h) => h,
                Err(e) => return Err(self.protocol_error(w, e.0)),
            };
            if h.seq != want_seq {
                // A late reply to an earlier request; ours is still to come.
                tracing::warn!(worker = w, seq = h.seq, want_seq, "dropping a stale reply");
                continue;
            }
            if h.op == OP_ERROR {
                let (code, message) = match protocol::decode_error(msg) {
                    Ok(x) => x,
                    Err(e) => return Err(self.protocol_error(w, e.0)),
                };
                let err = BridgeError::Remote {
                    worker: w,
                    op: name,
                    code,
                    code_name: protocol::error_code_name(code),
                    message,
                };
                if code == protocol::ERR_ENV_EXCEPTION {
                    // Part of the batch ran and its transitions are gone (PROTOCOL.md).
                    self.broken = Some(format!(" after an earlier error: {err}"));
                }
                return Err(err);
            }
            if h.op != op | REPLY_BIT {
                let m = format!("expected a {name} reply, got op {:#x}", h.op);
                return Err(self.protocol_error(w, m));
            }
            return Ok((sample, h));
        }
    }

    /// [`Self::reply`], then `decode` on the message; a decoding failure is a protocol error.
    fn receive<T>(
        &mut self,
        w: usize,
        op: u16,
        decode: impl FnOnce(&[u8], Header, &mut StepOutput) -> Result<T, String>,
    ) -> Result<T> {
        let (sample, h) = self.reply(w, op)?;
        match decode(sample.payload(), h, &mut self.out) {
            Ok(v) => Ok(v),
            Err(m) => {
                let m = format!("bad {} reply: {m}", protocol::op_name(op));
                Err(self.protocol_error(w, m))
            }
        }
    }
}

/// Decodes worker-local envs `lo..hi` of a STEP reply into the pool's buffers.
/// Decodes worker `lo..hi`'s STEP (or, with `active`, STEP_SOME) reply into `out`. A held
/// env's row keeps its current observation (in both `next_obs` and `obs`), and its reward and
/// flags must be 0.
fn decode_step_into(
    msg: &[u8],
    dtype: ObsDtype,
    obs_len: usize,
    lo: usize,
    hi: usize,
    active: Option<&[bool]>,
    out: &mut StepOutput,
) -> Result<(), protocol::DecodeError> {
    let n = hi - lo;
    let mut r = Reader::body(msg);
    r.obs_into(dtype, out.next_obs.rows_mut(lo * obs_len, hi * obs_len))?;
    if let Some(active) = active {
        // `obs` still holds each env's current observation: put it back for the held ones.
        for (i, _) in active.iter().enumerate().filter(|(_, &a)| !a) {
            let g = lo + i;
            out.next_obs
                .copy_rows(&out.obs, g * obs_len, (g + 1) * obs_len);
        }
    }
    r.align8();
    r.f64s_into(&mut out.reward[lo..hi])?;
    r.align8();
    r.bools_into(&mut out.terminated[lo..hi])?;
    r.align8();
    r.bools_into(&mut out.truncated[lo..hi])?;
    r.align8();
    let n_ended = r.u32()? as usize;
    let _reserved = r.u32()?;
    if n_ended > n {
        return Err(protocol::DecodeError(format!(
            "{n_ended} ended envs of {n}"
        )));
    }
    let ended = r.u32s(n_ended)?;
    r.align8();
    out.obs.copy_rows(&out.next_obs, lo * obs_len, hi * obs_len);
    let mut prev = None;
    for &i in &ended {
        let i = i as usize;
        if i >= n || prev.is_some_and(|p| p >= i) {
            return Err(protocol::DecodeError(format!(
                "ended env indices {ended:?} are not increasing and below {n}"
            )));
        }
        prev = Some(i);
        let g = lo + i;
        if !(out.terminated[g] || out.truncated[g]) {
            return Err(protocol::DecodeError(format!(
                "env {i} listed as ended but neither terminated nor truncated"
            )));
        }
        r.obs_into(dtype, out.obs.rows_mut(g * obs_len, (g + 1) * obs_len))?;
        out.ended.push(g);
    }
    if let Some(active) = active {
        if let Some(i) = (0..n).find(|&i| {
            !active[i]
                && (out.reward[lo + i] != 0.0 || out.terminated[lo + i] || out.truncated[lo + i])
        }) {
            return Err(protocol::DecodeError(format!(
                "held env {i} came back with a reward or an episode end"
            )));
        }
    }
    let flagged = (lo..hi)
        .filter(|&g| out.terminated[g] || out.truncated[g])
        .count();
    if flagged != n_ended {
        return Err(protocol::DecodeError(format!(
            "{flagged} envs flagged as ended but {n_ended} reset observations"
        )));
    }
    r.finished()
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        if let Err(e) = self.close_inner() {
            tracing::debug!("closing the pool on drop: {e}");
        }
        self.broken = Some(" (dropped)".into());
    }
}
