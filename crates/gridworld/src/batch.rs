//! Batch soft policy iteration on the grid world (Sections 3.2–3.3, appendix C.1 and D.1;
//! Figures 2, 5, 6).
//!
//! 1. A mediocre behavior policy that prefers left and down collects 10,000 transitions through
//!    the sim bridge (`anneal/GridWorld-v0` in a real Python sidecar).
//! 2. The behavior policy is fitted from the data by maximum likelihood (Algorithm 1, line 6).
//! 3. Algorithm 1 with tabular parts: an ensemble of K tabular critics, each from its own random
//!    initialisation and all trained on the same mini-batches (D.1), and a tabular softmax actor
//!    started from the bad initialisation of Figure 1a, under a constant τ or with τ decayed.
//! 4. Everything the paper visualises is computed against the exact model: the value of the
//!    learned policy, the exact soft Q of the same policy, the error and ensemble variance per
//!    state-action pair, and the learned policy's visitation.

use crate::exact::bad_init;
use crate::model::{kl, softmax, GridWorld, Policy, A};
use crate::GridError;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use sim_bridge::{ActionSpace, Actions, PoolConfig, VecEnv};
use std::path::PathBuf;

/// The registered id of the grid world in python-sim.
pub const ENV_ID: &str = "anneal/GridWorld-v0";

/// One logged transition (s, a, r, s′) with the termination flag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub s: usize,
    pub a: usize,
    pub r: f64,
    pub s_next: usize,
    pub terminated: bool,
}

/// A fixed batch of transitions, D = {(s_i, a_i, r_i, s′_i)} (Section 3).
#[derive(Debug, Clone)]
pub struct Dataset {
    pub transitions: Vec<Transition>,
    pub n_states: usize,
}

impl Dataset {
    /// How often each state occurs as s_i.
    pub fn state_counts(&self) -> Vec<usize> {
        let mut c = vec![0; self.n_states];
        for t in &self.transitions {
            c[t.s] += 1;
        }
        c
    }
    /// How often each (s, a) occurs.
    pub fn pair_counts(&self) -> Vec<[usize; A]> {
        let mut c = vec![[0; A]; self.n_states];
        for t in &self.transitions {
            c[t.s][t.a] += 1;
        }
        c
    }
    /// Number of completed episodes (terminations).
    pub fn episodes(&self) -> usize {
        self.transitions.iter().filter(|t| t.terminated).count()
    }
}

/// How the data is collected.
#[derive(Debug, Clone)]
pub struct CollectConfig {
    /// Transitions to collect (appendix C.1: 10,000).
    pub transitions: usize,
    /// Envs stepped in parallel in one sidecar.
    pub envs: usize,
    /// Seed of the behavior policy's action draws (the env itself is deterministic).
    pub seed: u64,
    /// The sidecar's Python; `None` uses `sim_bridge::default_python()` (`$ANNEAL_PYTHON`, the
    /// nearest `.venv`, then `python3`).
    pub python: Option<PathBuf>,
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig {
            transitions: 10_000,
            envs: 8,
            seed: 0,
            python: None,
        }
    }
}

/// Reads the state index out of an `anneal/GridWorld-v0` observation (its index as a float).
pub fn decode_state(x: f32, n_states: usize) -> Result<usize, GridError> {
    let s = x.round();
    if (x - s).abs() > 1e-6 || s < 0.0 || s as usize >= n_states {
        return Err(GridError::Mismatch {
            env: ENV_ID.into(),
            msg: format!("observation {x} is not a state index in 0..{n_states}"),
        });
    }
    Ok(s as usize)
}

/// Draws an action from a distribution.
pub fn sample_action(p: &[f64; A], rng: &mut StdRng) -> usize {
    let u: f64 = rng.random();
    let mut acc = 0.0;
    for (a, &x) in p.iter().enumerate() {
        acc += x;
        if u < acc {
            return a;
        }
    }
    (0..A).rev().find(|&a| p[a] > 0.0).unwrap_or(A - 1)
}

/// Starts `anneal/GridWorld-v0` in a sidecar with `envs` envs and checks its spaces.
pub fn start_env(envs: usize, seed: u64, python: Option<PathBuf>) -> Result<VecEnv, GridError> {
    let mut cfg = PoolConfig::new(ENV_ID).envs_per_worker(envs).seed(seed);
    cfg.python = python;
    let env = VecEnv::start(cfg)?;
    let spec = env.spec();
    let mismatch = |msg: String| GridError::Mismatch {
        env: ENV_ID.into(),
        msg,
    };
    if spec.obs.shape != [1] {
        return Err(mismatch(format!(
            "observation shape {:?}, expected [1]",
            spec.obs.shape
        )));
    }
    match &spec.action {
        ActionSpace::Discrete { n, start: 0 } if *n as usize == A => {}
        other => {
            return Err(mismatch(format!(
                "action space {other:?}, expected Discrete(4)"
            )))
        }
    }
    if spec.max_episode_steps.is_some() {
        return Err(mismatch(format!(
            "a time limit of {:?} steps; episodes must end only at a terminal",
            spec.max_episode_steps
        )));
    }
    Ok(env)
}

/// Runs `behavior` in `anneal/GridWorld-v0` through the bridge until `cfg.transitions`
/// transitions are logged. Every transition is checked against the tabular model on the way:
/// data that disagrees with the model would make every exact comparison meaningless.
pub fn collect(
    world: &GridWorld,
    behavior: &Policy,
    cfg: &CollectConfig,
) -> Result<Dataset, GridError> {
    world.check_policy(behavior, "the behavior policy")?;
    if cfg.transitions == 0 || cfg.envs == 0 {
        return Err(GridError::input("need at least one transition and one env"));
    }
    let n = world.n_states();
    let mut env = start_env(cfg.envs, cfg.seed, cfg.python.clone())?;
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let first = env.reset(&vec![None; cfg.envs])?.f32().to_vec();
    let mut state: Vec<usize> = first
        .iter()
        .map(|&x| decode_state(x, n))
        .collect::<Result<_, _>>()?;
    if let Some(&s) = state.iter().find(|&&s| s != world.start()) {
        return Err(GridError::Mismatch {
            env: ENV_ID.into(),
            msg: format!("reset gave state {s}, the start is {}", world.start()),
        });
    }
    let mut out = Vec::with_capacity(cfg.transitions);
    while out.len() < cfg.transitions {
        let acts: Vec<usize> = state
            .iter()
            .map(|&s| sample_action(&behavior[s], &mut rng))
            .collect();
        let acts_i64: Vec<i64> = acts.iter().map(|&a| a as i64).collect();
        let step = env.step(Actions::Discrete(&acts_i64))?;
        for g in 0..cfg.envs {
            let t = Transition {
                s: state[g],
                a: acts[g],
                r: step.reward[g],
                s_next: decode_state(step.next_obs.f32()[g], n)?,
                terminated: step.terminated[g],
            };
            let (s2, r, done) = world.step(t.s, t.a);
            if (t.s_next, t.terminated) != (s2, done) || (t.r - r).abs() > 1e-9 || step.truncated[g]
            {
                return Err(GridError::Mismatch {
                    env: ENV_ID.into(),
                    msg: format!(
                        "from state {} action {}: env gave ({}, {}, terminated {}, truncated {}), model ({s2}, {r}, {done})",
                        t.s, t.a, t.s_next, t.r, t.terminated, step.truncated[g]
                    ),
                });
            }
            if out.len() < cfg.transitions {
                out.push(t);
            }
            state[g] = decode_state(step.obs.f32()[g], n)?;
        }
    }
    env.close()?;
    Ok(Dataset {
        transitions: out,
        n_states: n,
    })
}

/// The mediocre behavior policy of appendix C.1: the same distribution over
/// [up, down, left, right] in every state.
pub fn behavior_policy(n_states: usize, probs: [f64; A]) -> Policy {
    vec![probs; n_states]
}

/// Maximum-likelihood behavior cloning for a tabular policy (Algorithm 1, line 6) with
/// `pseudo_count` added to every count, so that log β̂ is finite everywhere and unseen states
/// get the uniform distribution.
pub fn fit_behavior(data: &Dataset, pseudo_count: f64) -> Policy {
    data.pair_counts()
        .iter()
        .map(|c| {
            let w = c.map(|k| k as f64 + pseudo_count);
            let z: f64 = w.iter().sum();
            if z == 0.0 {
                [1.0 / A as f64; A]
            } else {
                w.map(|x| x / z)
            }
        })
        .collect()
}

/// How τ moves during training.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Schedule {
    Constant(f64),
    /// τ = τ0 · decay^⌊j / every⌋ (appendix C.1: τ0 = 1, ×0.1 every 100 iterations).
    Continuation {
        tau0: f64,
        decay: f64,
        every: usize,
    },
}

impl Schedule {
    pub fn tau(&self, j: usize) -> f64 {
        match *self {
            Schedule::Constant(t) => t,
            Schedule::Continuation { tau0, decay, every } => tau0 * decay.powi((j / every) as i32),
        }
    }
    pub fn label(&self) -> String {
        match *self {
            Schedule::Constant(t) => format!("τ = {t}"),
            Schedule::Continuation { .. } => "continuation".into(),
        }
    }
    pub fn is_continuation(&self) -> bool {
        matches!(self, Schedule::Continuation { .. })
    }
}

/// Which states the actor's update covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorStates {
    /// Every non-terminal state, equally weighted: the policy-improvement step of Eq. 3 is
    /// taken in every state ("π_new(·|s) = argmax …" for all s, Section 3.2), as one
    /// gradient step of the per-state objective E_π Q̄ − τ KL(π ‖ β̂).
    All,
    /// Only the states of the mini-batch, weighted by their count (Algorithm 1, line 11
    /// literally): states absent from the data keep their initial policy.
    Batch,
}

/// Hyper-parameters of the batch experiment, with the paper's values where it gives them.
#[derive(Debug, Clone)]
pub struct BatchConfig {
    /// Discount γ, as in the exact experiment (not given in the paper).
    pub gamma: f64,
    /// The data (appendix C.1: 10,000 transitions).
    pub collect: CollectConfig,
    /// Behavior policy over [up, down, left, right], the same in every state: "mediocre and
    /// tends to move left and down with higher probability at each state" (appendix C.1).
    pub behavior: [f64; A],
    /// Pseudo-count of the fitted behavior policy β̂ (Algorithm 1, line 6, smoothed).
    pub behavior_pseudo_count: f64,
    /// Updates of Algorithm 1 per run (Figure 2 shows π_θ1000).
    pub iterations: usize,
    /// Mini-batch size B (Algorithm 1, line 4); not given for the grid world.
    pub batch_size: usize,
    /// Step size of each tabular critic update Q ← Q + α (y − Q) (Algorithm 1, line 8).
    pub critic_lr: f64,
    /// Actor learning rates swept for each τ; the best final value is reported (appendix C.1:
    /// {5, 1, 0.5, 0.1, 0.05, 0.01, 0.005, 0.001}).
    pub actor_lrs: Vec<f64>,
    /// Where the actor is updated.
    pub actor_states: ActorStates,
    /// Ensemble size K (Section 3.3; K = 4 as in the paper's experiments).
    pub ensemble: usize,
    /// Each critic starts from Q(s, a) ~ U[lo, hi], its own draw (appendix D.1: the ensemble's
    /// spread comes from the initialisation). [0, 1] is the range of the rewards.
    pub critic_init: (f64, f64),
    /// Constant temperatures compared (appendix C.1: {1, 0.1, 0.01, 0.001, 0}).
    pub constant_taus: Vec<f64>,
    /// Continuation: τ0 = 1, ×0.1 every 100 iterations (appendix C.1).
    pub tau0: f64,
    pub tau_decay: f64,
    pub tau_every: usize,
    /// The actor starts from the bad initialisation of Figure 1a (Section 3.3: "the bad initial
    /// policy tends to move towards the right part"), θ(s, right) = this.
    pub init_right_logit: f64,
    /// Learning curves: V^π(ρ) every this many iterations.
    pub eval_every: usize,
    /// Iterations at which Q, its error and the ensemble variance are kept (Figures 2 and 6).
    pub snapshots: Vec<usize>,
    /// States seen at most this many times in the data count as rarely visited (Section 3.3).
    pub rare_visits: usize,
    /// Horizon of the visitation heatmaps of the learned policies (Figure 2, last column).
    pub visit_horizon: usize,
    /// Seeds of the critic initialisations and mini-batches; each run is repeated per seed and
    /// the reported numbers are means over seeds (the figures show the first seed).
    pub seeds: Vec<u64>,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig {
            gamma: 0.9,
            collect: CollectConfig::default(),
            behavior: [0.15, 0.3, 0.4, 0.15],
            behavior_pseudo_count: 1.0,
            iterations: 1000,
            batch_size: 100,
            critic_lr: 0.5,
            actor_lrs: vec![5.0, 1.0, 0.5, 0.1, 0.05, 0.01, 0.005, 0.001],
            actor_states: ActorStates::Batch,
            ensemble: 4,
            critic_init: (0.0, 1.0),
            constant_taus: vec![1.0, 0.1, 0.01, 0.001, 0.0],
            tau0: 1.0,
            tau_decay: 0.1,
            tau_every: 100,
            init_right_logit: 3.0,
            eval_every: 10,
            snapshots: vec![100, 300, 1000],
            rare_visits: 10,
            visit_horizon: 100,
            seeds: vec![0, 1, 2, 3, 4],
        }
    }
}

impl BatchConfig {
    pub fn validate(&self) -> Result<(), GridError> {
        let bad = |m: &str| Err(GridError::input(m));
        let sum: f64 = self.behavior.iter().sum();
        if self.behavior.iter().any(|&p| !(p > 0.0)) || (sum - 1.0).abs() > 1e-9 {
            return bad("the behavior policy must be four positive probabilities summing to 1");
        }
        if self.iterations == 0 || self.batch_size == 0 || self.ensemble == 0 {
            return bad("iterations, batch size and ensemble size must be at least 1");
        }
        if !(self.critic_lr > 0.0 && self.critic_lr <= 1.0) {
            return bad("the critic step size must lie in (0, 1]");
        }
        if self.actor_lrs.is_empty() || self.actor_lrs.iter().any(|&l| !(l > 0.0 && l.is_finite()))
        {
            return bad("actor learning rates must be a non-empty list of positive numbers");
        }
        if self
            .constant_taus
            .iter()
            .any(|&t| !(t >= 0.0 && t.is_finite()))
        {
            return bad("constant τ values must be ≥ 0");
        }
        if !(self.tau0 > 0.0)
            || !(self.tau_decay > 0.0 && self.tau_decay <= 1.0)
            || self.tau_every == 0
        {
            return bad("continuation needs τ0 > 0, a decay in (0, 1] and tau_every ≥ 1");
        }
        if !(self.critic_init.0 <= self.critic_init.1) {
            return bad("critic initialisation range is empty");
        }
        if self.eval_every == 0 || self.seeds.is_empty() {
            return bad("eval_every must be ≥ 1 and at least one seed is needed");
        }
        if self
            .snapshots
            .iter()
            .any(|&s| s == 0 || s > self.iterations)
        {
            return bad("snapshots must lie in 1..=iterations");
        }
        if !(self.behavior_pseudo_count > 0.0) {
            return bad("the behavior pseudo-count must be positive (log β̂ must be finite)");
        }
        Ok(())
    }

    /// All settings compared: each constant τ, then the continuation.
    pub fn schedules(&self) -> Vec<Schedule> {
        let mut v: Vec<Schedule> = self
            .constant_taus
            .iter()
            .map(|&t| Schedule::Constant(t))
            .collect();
        v.push(Schedule::Continuation {
            tau0: self.tau0,
            decay: self.tau_decay,
            every: self.tau_every,
        });
        v
    }
}

/// The learned quantities at one iteration, with the exact reference.
#[derive(Debug, Clone)]
pub struct Snapshot {
    pub iteration: usize,
    pub tau: f64,
    pub policy: Policy,
    /// Mean of the ensemble, (1/K) Σ_k Q_k(s, a).
    pub q_mean: Vec<[f64; A]>,
    /// Ensemble variance var(Q_1(s,a), …, Q_K(s,a)) (population variance, appendix D.1).
    pub q_var: Vec<[f64; A]>,
    /// Exact soft Q̃^{π,τ} of the same policy under the same τ and β̂, from the tabular model.
    pub q_true: Vec<[f64; A]>,
    /// |Q̄(s,a) − Q̃^{π,τ}(s,a)|; NaN at terminal states.
    pub error: Vec<[f64; A]>,
    /// V^π(ρ) of the policy.
    pub value: f64,
}

/// One run of Algorithm 1: a schedule, an actor learning rate, a seed.
#[derive(Debug, Clone)]
pub struct BatchRun {
    pub schedule: Schedule,
    pub lr: f64,
    pub seed: u64,
    /// (iteration, V^π(ρ)) every `eval_every` iterations, from iteration 0.
    pub curve: Vec<(usize, f64)>,
    pub snapshots: Vec<Snapshot>,
}

impl BatchRun {
    pub fn final_value(&self) -> f64 {
        self.curve.last().map(|c| c.1).unwrap_or(f64::NAN)
    }
    /// The snapshot at the last iteration.
    pub fn last(&self) -> &Snapshot {
        self.snapshots
            .last()
            .expect("the last iteration is always kept")
    }
}

/// The soft state value under the ensemble mean (Algorithm 1, line 9):
/// V(s) = Σ_a π(a|s) Q̄(s,a) − τ KL(π(·|s) ‖ β̂(·|s)), 0 at terminals.
fn soft_state_values(
    world: &GridWorld,
    pi: &Policy,
    q_mean: &[[f64; A]],
    beta: &Policy,
    tau: f64,
) -> Vec<f64> {
    (0..world.n_states())
        .map(|s| {
            if world.is_terminal(s) {
                0.0
            } else {
                let eq: f64 = (0..A).map(|a| pi[s][a] * q_mean[s][a]).sum();
                eq - if tau == 0.0 {
                    0.0
                } else {
                    tau * kl(&pi[s], &beta[s])
                }
            }
        })
        .collect()
}

fn ensemble_mean(q: &[Vec<[f64; A]>]) -> Vec<[f64; A]> {
    let k = q.len() as f64;
    (0..q[0].len())
        .map(|s| std::array::from_fn(|a| q.iter().map(|qk| qk[s][a]).sum::<f64>() / k))
        .collect()
}

fn ensemble_var(q: &[Vec<[f64; A]>], mean: &[[f64; A]]) -> Vec<[f64; A]> {
    let k = q.len() as f64;
    (0..mean.len())
        .map(|s| {
            std::array::from_fn(|a| {
                q.iter()
                    .map(|qk| (qk[s][a] - mean[s][a]).powi(2))
                    .sum::<f64>()
                    / k
            })
        })
        .collect()
}

/// Soft policy iteration through continuation (Algorithm 1) with tabular critics and actor.
pub fn soft_policy_iteration(
    world: &GridWorld,
    data: &Dataset,
    beta: &Policy,
    cfg: &BatchConfig,
    schedule: Schedule,
    lr: f64,
    seed: u64,
) -> BatchRun {
    let n = world.n_states();
    let mut rng = StdRng::seed_from_u64(seed);
    // 1: initialise the actor (the bad policy of Figure 1a) and K critics (random, D.1).
    let mut theta = bad_init(n, cfg.init_right_logit);
    let (lo, hi) = cfg.critic_init;
    let mut q: Vec<Vec<[f64; A]>> = (0..cfg.ensemble)
        .map(|_| {
            (0..n)
                .map(|s| {
                    if world.is_terminal(s) {
                        [0.0; A]
                    } else {
                        std::array::from_fn(|_| lo + (hi - lo) * rng.random::<f64>())
                    }
                })
                .collect()
        })
        .collect();
    let mut curve = Vec::new();
    let mut snapshots = Vec::new();
    let evaluate = |j: usize, theta: &[[f64; A]], q: &[Vec<[f64; A]>], tau: f64| {
        let pi = softmax(theta);
        let q_mean = ensemble_mean(q);
        let q_var = ensemble_var(q, &q_mean);
        let q_true = world.soft_evaluate(&pi, beta, tau).q;
        let error = (0..n)
            .map(|s| {
                std::array::from_fn(|a| {
                    if world.is_terminal(s) {
                        f64::NAN
                    } else {
                        (q_mean[s][a] - q_true[s][a]).abs()
                    }
                })
            })
            .collect();
        Snapshot {
            iteration: j,
            tau,
            value: world.value(&pi),
            policy: pi,
            q_mean,
            q_var,
            q_true,
            error,
        }
    };
    let b = cfg.batch_size;
    for j in 0..cfg.iterations {
        let tau = schedule.tau(j);
        let pi = softmax(&theta);
        if j % cfg.eval_every == 0 {
            curve.push((j, world.value(&pi)));
        }
        // 4: sample a mini-batch.
        let batch: Vec<&Transition> = (0..b)
            .map(|_| &data.transitions[rng.random_range(0..data.transitions.len())])
            .collect();
        // 8–9: every critic regresses on r + γ (1 − terminal) V(s′), V from the ensemble mean.
        let v = soft_state_values(world, &pi, &ensemble_mean(&q), beta, tau);
        for qk in q.iter_mut() {
            for t in &batch {
                let y = t.r
                    + if t.terminated {
                        0.0
                    } else {
                        world.gamma() * v[t.s_next]
                    };
                let cur = &mut qk[t.s][t.a];
                *cur += cfg.critic_lr * (y - *cur);
            }
        }
        // 11: the actor ascends E_{a~π} Q̄(s, a) − τ KL(π(·|s) ‖ β̂(·|s)) (Eq. 3), whose
        // softmax gradient is π(a|s) [x(s,a) − Σ_b π(b|s) x(s,b)], x = Q̄ − τ log(π/β̂).
        let q_mean = ensemble_mean(&q);
        let state_grad = |s: usize| -> [f64; A] {
            let x: [f64; A] = std::array::from_fn(|a| {
                q_mean[s][a]
                    - if tau == 0.0 {
                        0.0
                    } else {
                        tau * (pi[s][a] / beta[s][a]).ln()
                    }
            });
            let mean: f64 = (0..A).map(|a| pi[s][a] * x[a]).sum();
            std::array::from_fn(|a| pi[s][a] * (x[a] - mean))
        };
        match cfg.actor_states {
            ActorStates::All => {
                for s in (0..n).filter(|&s| !world.is_terminal(s)) {
                    let g = state_grad(s);
                    for a in 0..A {
                        theta[s][a] += lr * g[a];
                    }
                }
            }
            ActorStates::Batch => {
                let mut grad = vec![[0.0; A]; n];
                for t in &batch {
                    let g = state_grad(t.s);
                    for a in 0..A {
                        grad[t.s][a] += g[a] / b as f64;
                    }
                }
                for (th, g) in theta.iter_mut().zip(&grad) {
                    for a in 0..A {
                        th[a] += lr * g[a];
                    }
                }
            }
        }
        // Snapshots after update j + 1 (so iteration 1000 is the policy after 1000 updates).
        if cfg.snapshots.contains(&(j + 1)) && j + 1 < cfg.iterations {
            snapshots.push(evaluate(j + 1, &theta, &q, schedule.tau(j)));
        }
    }
    let tau_end = schedule.tau(cfg.iterations - 1);
    curve.push((cfg.iterations, world.value(&softmax(&theta))));
    snapshots.push(evaluate(cfg.iterations, &theta, &q, tau_end));
    BatchRun {
        schedule,
        lr,
        seed,
        curve,
        snapshots,
    }
}

/// Summary numbers of one schedule at its best learning rate, averaged over seeds.
#[derive(Debug, Clone)]
pub struct SettingSummary {
    pub schedule: Schedule,
    pub best_lr: f64,
    /// Mean final V^π(ρ) over seeds, and its min and max.
    pub value: f64,
    pub value_min: f64,
    pub value_max: f64,
    /// Mean |Q̄ − Q̃^{π,τ}| at the end over all non-terminal (s, a), over the rarely visited
    /// states, and over the others (means over seeds).
    pub error_all: f64,
    pub error_rare: f64,
    pub error_frequent: f64,
    /// Final V^π(ρ) at each learning rate (mean over seeds), in `actor_lrs` order.
    pub value_by_lr: Vec<f64>,
    /// The runs at the best learning rate, one per seed.
    pub runs: Vec<BatchRun>,
}

/// Error–variance agreement of the ensemble at one snapshot (appendix D.1, Figure 6).
#[derive(Debug, Clone)]
pub struct EnsembleStat {
    pub iteration: usize,
    /// Pearson correlation of error and ensemble standard deviation over non-terminal (s, a).
    pub pearson: f64,
    /// Spearman rank correlation of error and variance.
    pub spearman: f64,
    pub mean_var_rare: f64,
    pub mean_var_frequent: f64,
}

/// The whole batch experiment.
#[derive(Debug, Clone)]
pub struct BatchResult {
    pub data: Dataset,
    pub behavior: Policy,
    pub beta_hat: Policy,
    /// V^β(ρ) of the true behavior policy and of the fitted β̂.
    pub behavior_value: f64,
    pub beta_hat_value: f64,
    pub optimal_value: f64,
    /// V^{π*_τ}(ρ) of the exact optimum of each constant τ (soft policy iteration on the true
    /// model with β̂): what each τ could reach with perfect value estimates.
    pub exact_optimum_by_tau: Vec<(f64, f64)>,
    pub settings: Vec<SettingSummary>,
    /// Ensemble statistics of the continuation run (first seed) at each snapshot.
    pub ensemble: Vec<EnsembleStat>,
    pub rare_states: Vec<usize>,
    pub rare_visits: usize,
    pub config: BatchConfig,
}

impl BatchResult {
    pub fn setting(&self, pred: impl Fn(&Schedule) -> bool) -> Option<&SettingSummary> {
        self.settings.iter().find(|s| pred(&s.schedule))
    }
    pub fn constant(&self, tau: f64) -> Option<&SettingSummary> {
        self.setting(|s| *s == Schedule::Constant(tau))
    }
    pub fn continuation(&self) -> Option<&SettingSummary> {
        self.setting(|s| s.is_continuation())
    }
}

/// Mean of the error over the actions of `states` (NaN-free: states are non-terminal).
pub fn mean_error(err: &[[f64; A]], states: &[usize]) -> f64 {
    if states.is_empty() {
        return f64::NAN;
    }
    states.iter().flat_map(|&s| err[s].iter()).sum::<f64>() / (states.len() * A) as f64
}

fn pearson(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let mx = x.iter().sum::<f64>() / n;
    let my = y.iter().sum::<f64>() / n;
    let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
    if vx == 0.0 || vy == 0.0 {
        return f64::NAN;
    }
    cov / (vx * vy).sqrt()
}

fn ranks(x: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].partial_cmp(&x[b]).unwrap());
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0;
        for &k in &idx[i..=j] {
            r[k] = avg;
        }
        i = j + 1;
    }
    r
}

/// Error–variance statistics of one snapshot over the non-terminal (s, a).
pub fn ensemble_stat(
    world: &GridWorld,
    snap: &Snapshot,
    rare: &[usize],
    frequent: &[usize],
) -> EnsembleStat {
    let (mut err, mut var) = (Vec::new(), Vec::new());
    for s in (0..world.n_states()).filter(|&s| !world.is_terminal(s)) {
        for a in 0..A {
            err.push(snap.error[s][a]);
            var.push(snap.q_var[s][a]);
        }
    }
    let sd: Vec<f64> = var.iter().map(|v| v.sqrt()).collect();
    EnsembleStat {
        iteration: snap.iteration,
        pearson: pearson(&err, &sd),
        spearman: pearson(&ranks(&err), &ranks(&var)),
        mean_var_rare: mean_error(&snap.q_var, rare),
        mean_var_frequent: mean_error(&snap.q_var, frequent),
    }
}

/// Learns from a dataset: every schedule × learning rate × seed, then the summaries.
pub fn run_batch(
    world: &GridWorld,
    data: Dataset,
    cfg: &BatchConfig,
) -> Result<BatchResult, GridError> {
    cfg.validate()?;
    let n = world.n_states();
    let behavior = behavior_policy(n, cfg.behavior);
    let beta_hat = fit_behavior(&data, cfg.behavior_pseudo_count);
    let counts = data.state_counts();
    let inner: Vec<usize> = (0..n).filter(|&s| !world.is_terminal(s)).collect();
    let rare: Vec<usize> = inner
        .iter()
        .copied()
        .filter(|&s| counts[s] <= cfg.rare_visits)
        .collect();
    let frequent: Vec<usize> = inner
        .iter()
        .copied()
        .filter(|&s| counts[s] > cfg.rare_visits)
        .collect();
    let schedules = cfg.schedules();
    let jobs: Vec<(Schedule, f64, u64)> = schedules
        .iter()
        .flat_map(|&sc| {
            cfg.actor_lrs
                .iter()
                .flat_map(move |&lr| cfg.seeds.iter().map(move |&seed| (sc, lr, seed)))
        })
        .collect();
    let runs = crate::par_map(&jobs, |&(sc, lr, seed)| {
        soft_policy_iteration(world, &data, &beta_hat, cfg, sc, lr, seed)
    });
    let per_lr = cfg.seeds.len();
    let per_schedule = per_lr * cfg.actor_lrs.len();
    let mean = |xs: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = xs.collect();
        v.iter().sum::<f64>() / v.len() as f64
    };
    let mut settings = Vec::new();
    for (k, &sc) in schedules.iter().enumerate() {
        let block = &runs[k * per_schedule..(k + 1) * per_schedule];
        let value_by_lr: Vec<f64> = (0..cfg.actor_lrs.len())
            .map(|i| {
                mean(
                    &mut block[i * per_lr..(i + 1) * per_lr]
                        .iter()
                        .map(|r| r.final_value()),
                )
            })
            .collect();
        let best = (0..value_by_lr.len())
            .max_by(|&a, &b| value_by_lr[a].partial_cmp(&value_by_lr[b]).unwrap())
            .unwrap_or(0);
        let best_runs: Vec<BatchRun> = block[best * per_lr..(best + 1) * per_lr].to_vec();
        let finals: Vec<f64> = best_runs.iter().map(|r| r.final_value()).collect();
        settings.push(SettingSummary {
            schedule: sc,
            best_lr: cfg.actor_lrs[best],
            value: value_by_lr[best],
            value_min: finals.iter().cloned().fold(f64::INFINITY, f64::min),
            value_max: finals.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            error_all: mean(
                &mut best_runs
                    .iter()
                    .map(|r| mean_error(&r.last().error, &inner)),
            ),
            error_rare: mean(&mut best_runs.iter().map(|r| mean_error(&r.last().error, &rare))),
            error_frequent: mean(
                &mut best_runs
                    .iter()
                    .map(|r| mean_error(&r.last().error, &frequent)),
            ),
            value_by_lr,
            runs: best_runs,
        });
    }
    let ensemble = settings
        .iter()
        .find(|s| s.schedule.is_continuation())
        .map(|s| {
            s.runs[0]
                .snapshots
                .iter()
                .map(|snap| ensemble_stat(world, snap, &rare, &frequent))
                .collect()
        })
        .unwrap_or_default();
    let exact_optimum_by_tau = cfg
        .constant_taus
        .iter()
        .map(|&tau| {
            let (pi, _, _) =
                crate::exact::soft_policy_iteration(world, &beta_hat, tau, 1e-10, 10_000);
            (tau, world.value(&pi))
        })
        .collect();
    Ok(BatchResult {
        behavior_value: world.value(&behavior),
        beta_hat_value: world.value(&beta_hat),
        optimal_value: world.optimal_value(),
        exact_optimum_by_tau,
        data,
        behavior,
        beta_hat,
        settings,
        ensemble,
        rare_states: rare,
        rare_visits: cfg.rare_visits,
        config: cfg.clone(),
    })
}

/// A dataset drawn from the tabular model itself, for unit tests that must not start a
/// sidecar. The experiment always collects through the bridge ([`collect`]).
pub fn sample_from_model(
    world: &GridWorld,
    behavior: &Policy,
    transitions: usize,
    seed: u64,
) -> Dataset {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut s = world.start();
    let mut out = Vec::with_capacity(transitions);
    while out.len() < transitions {
        let a = sample_action(&behavior[s], &mut rng);
        let (s2, r, done) = world.step(s, a);
        out.push(Transition {
            s,
            a,
            r,
            s_next: s2,
            terminated: done,
        });
        s = if done { world.start() } else { s2 };
    }
    Dataset {
        transitions: out,
        n_states: world.n_states(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn behavior_fit_counts_and_smooths() {
        let w = GridWorld::paper(0.9).unwrap();
        let beta = behavior_policy(w.n_states(), [0.1, 0.3, 0.4, 0.2]);
        let d = sample_from_model(&w, &beta, 20_000, 1);
        let fit = fit_behavior(&d, 1.0);
        let s = w.start();
        for a in 0..A {
            assert!((fit[s][a] - beta[s][a]).abs() < 0.03, "{:?}", fit[s]);
        }
        // A state never in the data is uniform.
        let counts = d.state_counts();
        if let Some(u) = (0..w.n_states()).find(|&s| counts[s] == 0 && !w.is_terminal(s)) {
            assert_eq!(fit[u], [0.25; A]);
        }
        assert!(d.episodes() > 0);
    }

    /// With the actor held still (learning rate ≈ 0, so π stays uniform) and τ fixed, the
    /// ensemble's fixed point on well-covered pairs is the exact soft Q̃^{π,τ}: checks the TD
    /// target of Algorithm 1, line 9, against the model. A wrong sign of the KL term, a
    /// missing γ or bootstrapping through terminals would all break it.
    #[test]
    fn critics_converge_to_the_exact_soft_q_on_covered_pairs() {
        let w = GridWorld::paper(0.9).unwrap();
        let uniform = behavior_policy(w.n_states(), [0.25; A]);
        let d = sample_from_model(&w, &uniform, 20_000, 2);
        // The KL reference need not be the data's policy; a skewed one makes the KL term big.
        let beta_ref = behavior_policy(w.n_states(), [0.1, 0.2, 0.3, 0.4]);
        let cfg = BatchConfig {
            iterations: 3000,
            init_right_logit: 0.0,
            critic_lr: 0.2,
            snapshots: vec![],
            ..Default::default()
        };
        let run = soft_policy_iteration(&w, &d, &beta_ref, &cfg, Schedule::Constant(1.0), 1e-12, 0);
        let last = run.last();
        let pairs = d.pair_counts();
        let (mut worst, mut covered) = (0.0f64, 0);
        for s in 0..w.n_states() {
            for a in 0..A {
                if pairs[s][a] >= 50 {
                    worst = worst.max(last.error[s][a]);
                    covered += 1;
                }
            }
        }
        assert!(covered > 100, "only {covered} well-covered pairs");
        assert!(worst < 0.05, "error on well-covered pairs {worst}");
        // The soft values are far from the init range, so this is not luck.
        let q = &last.q_true;
        assert!(q[w.start()].iter().all(|&x| x < -0.5), "{:?}", q[w.start()]);
    }

    #[test]
    fn config_is_checked() {
        let mut c = BatchConfig::default();
        assert!(c.validate().is_ok());
        c.behavior = [0.5, 0.5, 0.5, 0.5];
        assert!(c.validate().is_err());
        let c = BatchConfig {
            snapshots: vec![5000],
            ..Default::default()
        };
        assert!(c.validate().is_err());
        assert!(decode_state(3.5, 81).is_err());
        assert!(decode_state(81.0, 81).is_err());
        assert_eq!(decode_state(40.0, 81).unwrap(), 40);
    }

    #[test]
    fn ranks_handle_ties() {
        assert_eq!(ranks(&[3.0, 1.0, 3.0, 2.0]), vec![2.5, 0.0, 2.5, 1.0]);
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]) - 1.0).abs() < 1e-12);
    }
}
