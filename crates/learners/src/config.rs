//! The one configuration struct. Every default is the paper's MuJoCo setting (appendix C.2),
//! with the section it comes from; where the paper is silent the comment says so and names the
//! source of the value. Configs are TOML files (`configs/*.toml`); unknown keys are refused.

use crate::LearnerError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which algorithm a run trains. `crate::registry` maps each to its struct; the continuation
/// family's three share one update (`crate::continuation`), whose module doc names their
/// differences.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// Algorithm 1: behavior cloning for J updates, then τ0, decayed by λ every I updates,
    /// with the variance stopping rule (section 3.3, C.2.8).
    Continuation,
    /// "Constant" (C.2.6): the same method with a fixed τ (= BRAC with a fixed weight, C.2.7).
    Constant,
    /// Behavior cloning: π by maximum likelihood on the dataset's actions; no critics.
    Bc,
    /// Conservative Q-learning (C.2.5; `crate::cql`): SAC on the critic ensemble with the
    /// CQL(H) or CQL(ρ) regulariser on the critics.
    Cql,
    /// Batch-constrained Q-learning (C.2.1; `crate::bcq`): a VAE of the data's actions, a
    /// perturbation model in `[−Φ, Φ]`, the best of N perturbed samples; no policy network.
    Bcq,
    /// Bootstrapping error reduction (C.2.2; `crate::bear`): the linear Gaussian actor under an
    /// MMD constraint to a VAE of the data's actions, with a Lagrange multiplier.
    Bear,
    /// Critic-regularised regression (C.2.4; `crate::crr`), 'mean exp': the actor by
    /// advantage-weighted maximum likelihood on the data's actions.
    Crr,
    /// Advantage-weighted behavior model + SVG (C.2.3; `crate::abm`): a prior fitted to the
    /// data's actions with non-negative advantage, the actor by SVG(0) within a KL trust
    /// region ε of the prior.
    Abm,
    /// Behavior-regularised actor critic (C.2.7; `crate::brac`): value penalty and policy
    /// regularisation with the sampled (primal) KL to a behavior model fitted first and then
    /// frozen; fixed or adaptive weight.
    Brac,
}

impl Algo {
    /// Whether the algorithm has a τ schedule (and so τ-change checkpoints and the stopping
    /// rule's monitor).
    pub fn uses_tau(self) -> bool {
        matches!(self, Algo::Continuation | Algo::Constant)
    }

    /// Every algorithm, in the order of the CLI's help.
    pub const ALL: [Algo; 9] = [
        Algo::Continuation,
        Algo::Constant,
        Algo::Bc,
        Algo::Cql,
        Algo::Bcq,
        Algo::Bear,
        Algo::Crr,
        Algo::Abm,
        Algo::Brac,
    ];

    /// The baselines of Table 1 that are not this method (`crate::cql`, `crate::bcq`, ...).
    pub fn is_baseline(self) -> bool {
        !matches!(self, Algo::Continuation | Algo::Constant | Algo::Bc)
    }

    pub fn name(self) -> &'static str {
        match self {
            Algo::Continuation => "continuation",
            Algo::Constant => "constant",
            Algo::Bc => "bc",
            Algo::Cql => "cql",
            Algo::Bcq => "bcq",
            Algo::Bear => "bear",
            Algo::Crr => "crr",
            Algo::Abm => "abm",
            Algo::Brac => "brac",
        }
    }
}

/// BRAC's two ways of setting the weight α of the KL terms (C.2.7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BracVariant {
    /// A fixed α (`brac_alpha`, grid {0.1, 1, 10}); the paper found it the better one.
    Fixed,
    /// α as a Lagrange multiplier that holds the KL at `brac_epsilon` (grid {0.05, 0.5, 2}).
    Adaptive,
}

/// BEAR's MMD kernel (the official code's `kernel_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MmdKernel {
    /// `exp(−‖x − y‖₁ / (2σ))` (the official default).
    Laplacian,
    /// `exp(−‖x − y‖² / (2σ))`.
    Gaussian,
}

/// The two CQL variants of C.2.5.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CqlVariant {
    /// CQL(H): `log Σ_a exp Q(s, a)` by importance sampling (uniform actions and π's samples
    /// at s and s'), with the fixed weight `cql_alpha`.
    H,
    /// CQL(ρ): `log E_{a~ρ} exp Q(s, a)` with ρ the current policy, weighted by a Lagrange
    /// multiplier that keeps the gap at `cql_lagrange_threshold`.
    Rho,
}

impl std::str::FromStr for Algo {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Algo::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Algo::ALL.iter().map(|a| a.name()).collect();
                format!(
                    "unknown algorithm {s:?}: expected one of {}",
                    names.join(", ")
                )
            })
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The mean of the Gaussian policy (and of the behavior model β_ψ, same family).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// `θᵀ s + b`: the paper's policy network "is a simple linear network" (C.2).
    Linear,
    /// ReLU MLP with `policy_hidden` layers (an option, not the paper's).
    Mlp,
}

/// What BC fits (`bc_objective`; BC only: the continuation family's KL(π ‖ β) and every
/// baseline need π Gaussian).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BcObjective {
    /// Maximum likelihood of the data's actions under π's Gaussian, `−mean log π(a|s)` (the
    /// paper's BC, C.2.7): π keeps a learned variance, the same class as every other method.
    #[default]
    Mle,
    /// Mean squared error of a deterministic, tanh-bounded mean, `mean (tanh μ(s) − a)²`
    /// (d3rlpy's default BC): π acts with `tanh μ(s)`, its log-std unused. Not in the paper;
    /// for the question of what the data allow beyond its policy class (issue 42).
    Mse,
}

impl BcObjective {
    fn is_mle(&self) -> bool {
        *self == BcObjective::Mle
    }
}

/// The convergence gate's default window (updates).
pub const DEFAULT_GATE_WINDOW: u64 = 10_000;

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}
fn is_zero_u64(x: &u64) -> bool {
    *x == 0
}
fn is_default_gate_window(x: &u64) -> bool {
    *x == DEFAULT_GATE_WINDOW
}
fn is_true(x: &bool) -> bool {
    *x
}

/// Every hyper-parameter of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Algorithm when `--algo` is not given.
    pub algo: Algo,
    /// The run's column name in `anneal compare` (an ablation's, say); unset: the
    /// algorithm's own ("Ours (continuation)", "Constant τ=10", ...). Changes nothing else.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    /// The env the config is for (checked against the dataset's metadata when set).
    pub env: Option<String>,
    /// Observation and action sizes the config expects (checked against the dataset when set).
    pub obs_dim: Option<usize>,
    pub act_dim: Option<usize>,
    /// Total number of updates (J of behavior cloning included). The paper does not state it;
    /// its Figure 3 runs to about 1M updates, i.e. J + 50 I.
    pub total_updates: u64,
    /// J: updates of the behavior-cloning phase (C.2.8: J = 500K). With the convergence gate
    /// (`bc_gate_tol > 0`) the least J.
    pub bc_updates: u64,
    /// The convergence gate of behavior cloning (`monitor::BcGate`), off at 0: cloning goes on
    /// past `bc_updates` until the critics' mean Q averaged over the last `bc_gate_window`
    /// updates differs from the window before by at most this fraction, or until
    /// `bc_gate_max` updates, so that x is measured on converged critics as the paper's
    /// J = 500K ensures. `total_updates − bc_updates` updates follow the J it picks; the run
    /// records that J (`selection.json`'s `bc_end`).
    #[serde(skip_serializing_if = "is_zero")]
    pub bc_gate_tol: f64,
    /// The gate's window (updates).
    #[serde(skip_serializing_if = "is_default_gate_window")]
    pub bc_gate_window: u64,
    /// The gate's cap on J (updates); must be set when the gate is on.
    #[serde(skip_serializing_if = "is_zero_u64")]
    pub bc_gate_max: u64,
    /// τ0, the first KL weight after behavior cloning (C.2.8: searched over {10000, 1000, 100}).
    pub tau0: f64,
    /// λ, the decay of τ (C.2.8: 0.9).
    pub tau_decay: f64,
    /// I, updates per value of τ (C.2.8 and Algorithm 1: I = 10000).
    pub tau_every: u64,
    /// The fixed τ of the "Constant" baseline (C.2.6: 10, 1 or 0.1).
    pub constant_tau: f64,
    /// K, critics in the ensemble (C.2: "4 independent Q-networks").
    pub num_critics: usize,
    /// Critic hidden layers on concat(s, a), ReLU (C.2: 400 and 300).
    pub critic_hidden: Vec<usize>,
    /// Policy mean: linear (C.2) or MLP.
    pub policy: PolicyKind,
    /// Hidden layers of the MLP policy option (not in the paper).
    pub policy_hidden: Vec<usize>,
    /// BC's objective: `"mle"` (the paper's, default) or `"mse"` (a deterministic
    /// tanh-bounded mean, d3rlpy's default; `BcObjective`). BC only.
    #[serde(skip_serializing_if = "BcObjective::is_mle")]
    pub bc_objective: BcObjective,
    /// Initial state-independent log standard deviation of π and β (not in the paper; 0 = σ 1).
    pub init_log_std: f64,
    /// Clamp of the learned log-std, low and high (not in the paper; SAC's -5 / 2 style bound).
    pub log_std_min: f64,
    pub log_std_max: f64,
    /// Mini-batch size (C.2.5: "batch size ... 100 to keep it consistent with the other methods").
    pub batch_size: usize,
    /// Actor learning rate, Adam (C.2: "2 separate Adam optimizers ... 0.001").
    pub actor_lr: f64,
    /// Critic learning rate, Adam (C.2: 0.001).
    pub critic_lr: f64,
    /// Behavior model learning rate, Adam (C.2.3 uses 0.001 for the prior network; the paper
    /// does not list β_ψ's separately).
    pub behavior_lr: f64,
    /// Adam ε (not in the paper; PyTorch's default 1e-8, which the paper's code base used).
    pub adam_eps: f64,
    /// Discount γ (not stated in the paper; 0.99 as in BCQ, whose code C.2.1 follows).
    pub gamma: f64,
    /// Polyak rate of the target critics (not stated; 0.005 as in BCQ's official code).
    pub polyak: f64,
    /// Window of the var(Q^π) moving average (C.2.8: 1000 iterations).
    pub var_window: usize,
    /// Stopping threshold on y / x (C.2.8: 1.5).
    pub var_threshold: f64,
    /// Whether the critics' soft value keeps Algorithm 1's KL term after behavior cloning,
    /// `V(s') = mean_k Q̄_k(s', a') − τ KL(π ‖ β)(s')` (`true`, the paper), or drops it
    /// (`false`: `V(s') = mean_k Q̄_k(s', a')`, an ablation; the actor keeps its KL term).
    #[serde(skip_serializing_if = "is_true")]
    pub target_kl: bool,
    /// π's log standard deviation held fixed after behavior cloning (an ablation; unset: π
    /// learns it, as in the paper). At the end of cloning π's log-std is set to this value and
    /// is not trained from then on; cloning itself learns it as usual, so that a fork from the
    /// end of cloning differs from its source only after it. `−0.3466` = ln √0.5 is the
    /// noise of the data's β, `N(μ(s), 0.5·I)`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actor_log_std: Option<f64>,
    /// Stop training when the stopping rule fires (the answer is fixed then). `false` keeps
    /// training to `total_updates` to draw the curves past that point, as Figure 3 does.
    pub stop_at_trigger: bool,
    /// Write a `metrics.csv` row every this many updates.
    pub log_every: u64,
    /// Write a resumable checkpoint every this many updates (besides those at τ changes).
    pub checkpoint_every: u64,
    /// A loss whose magnitude passes this is divergence (the run stops with an error).
    pub max_abs_loss: f64,
    /// The env's action bound b: actions lie in `[−b, b]^d` (CQL(H)'s uniform proposal, the
    /// tanh outputs of BCQ's and BEAR's VAE decoders and BCQ's perturbation); 1 for the MuJoCo
    /// tasks. (`cql_action_bound` is its old name, still read.)
    #[serde(alias = "cql_action_bound")]
    pub action_bound: f64,

    /// The baselines' own settings, one TOML section each (`[cql]`, `[bcq]`, ...). The flat
    /// names of earlier configs (`cql_alpha`, `bcq_phi`, ...) are still read ([`LEGACY_KEYS`]).
    pub cql: CqlConfig,
    pub bcq: BcqConfig,
    pub bear: BearConfig,
    pub crr: CrrConfig,
    pub abm: AbmConfig,
    pub brac: BracConfig,
}

/// `[cql]`: CQL (C.2.5, `crate::cql`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    /// `h` (fixed weight, grid {0.1, 1, 10, 100, 1000, 10000}) or `rho` (Lagrange, threshold
    /// grid {0.1, 0.5, 2, 5, 10}).
    pub variant: CqlVariant,
    /// CQL(H)'s fixed weight α of the regulariser (the official code's `min_q_weight`,
    /// default 1.0). Grid (C.2.5): {0.1, 1, 10, 100, 1000, 10000}.
    pub alpha: f64,
    /// CQL(ρ)'s Lagrange threshold (the official `lagrange_thresh`, default 10.0). Grid
    /// (C.2.5): {0.1, 0.5, 2, 5, 10}.
    pub lagrange_threshold: f64,
    /// Actions sampled per state for each term of the regulariser (official: 10).
    pub samples: usize,
    /// Updates at the start in which the actor is fitted to the data's actions by maximum
    /// likelihood (with SAC's entropy term) before it follows the critics (the official
    /// `policy_eval_start`, 40K).
    pub bc_warmup: u64,
}

impl Default for CqlConfig {
    fn default() -> Self {
        CqlConfig {
            variant: CqlVariant::H,
            alpha: 1.0,
            lagrange_threshold: 10.0,
            samples: 10,
            bc_warmup: 40_000,
        }
    }
}

/// `[bcq]`: BCQ (C.2.1, `crate::bcq`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcqConfig {
    /// The maximum perturbation Φ, as a fraction of the action bound (C.2.1 grid
    /// {0.1, 0.2, 0.3}; the official default 0.05).
    pub phi: f64,
    /// Hidden layers of the perturbation model ξ_φ(s, a) (official: 400-300).
    pub perturb_hidden: Vec<usize>,
    /// Actions sampled per next state for the target and per state when BCQ acts (official:
    /// 10 in training; here also in evaluation).
    pub samples: usize,
    /// λ of the soft clipped double-Q target `λ min_k Q̄_k + (1 − λ) max_k Q̄_k` (official:
    /// 0.75).
    pub target_lambda: f64,
    /// Hidden layers of the VAE of the data's actions, encoder and decoder alike (official:
    /// 750-750). Its latent size is 2·dim(A).
    pub vae_hidden: Vec<usize>,
    /// The VAE's Adam learning rate (0.001).
    pub vae_lr: f64,
}

impl Default for BcqConfig {
    fn default() -> Self {
        BcqConfig {
            phi: 0.1,
            perturb_hidden: vec![400, 300],
            samples: 10,
            target_lambda: 0.75,
            vae_hidden: vec![750, 750],
            vae_lr: 1e-3,
        }
    }
}

/// `[bear]`: BEAR (C.2.2, `crate::bear`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BearConfig {
    /// The MMD threshold ε (C.2.2 grid {0.05, 0.1, 0.2}; the BEAR paper's 0.05).
    pub epsilon: f64,
    /// Samples of π and of the VAE per state in the MMD (official `num_samples_match`: 5).
    pub mmd_samples: usize,
    /// The kernel and its width σ (official: Laplacian, `mmd_sigma` 20).
    pub kernel: MmdKernel,
    pub mmd_sigma: f64,
    /// Updates at the start in which the actor follows the MMD term alone (official: the
    /// first 20 "epochs" of 5K iterations, i.e. 100K updates).
    pub warmup: u64,
    /// Actions of π sampled per next state for the target (official: 10).
    pub samples: usize,
    /// λ of the soft clipped double-Q target (official: 0.75).
    pub target_lambda: f64,
    /// The VAE of the data's actions, as BCQ's (official: 750-750, Adam 0.001).
    pub vae_hidden: Vec<usize>,
    pub vae_lr: f64,
}

impl Default for BearConfig {
    fn default() -> Self {
        BearConfig {
            epsilon: 0.05,
            mmd_samples: 5,
            kernel: MmdKernel::Laplacian,
            mmd_sigma: 20.0,
            warmup: 100_000,
            samples: 10,
            target_lambda: 0.75,
            vae_hidden: vec![750, 750],
            vae_lr: 1e-3,
        }
    }
}

/// `[crr]`: CRR 'mean exp' (C.2.4, `crate::crr`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CrrConfig {
    /// The temperature β of `f(A) = min(exp(A / β), max_weight)` (C.2.4 grid
    /// {0.01, 0.1, 1, 10}; the CRR paper's 1).
    pub beta: f64,
    /// The clip of the weight (the CRR paper's 20).
    pub max_weight: f64,
    /// Actions of π per state for the advantage baseline `mean_j Q(s, a_j)` (C.2.4: 4).
    pub samples: usize,
}

impl Default for CrrConfig {
    fn default() -> Self {
        CrrConfig {
            beta: 1.0,
            max_weight: 20.0,
            samples: 4,
        }
    }
}

/// `[abm]`: ABM+SVG (C.2.3, `crate::abm`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AbmConfig {
    /// The trust region ε on KL(π ‖ prior) (C.2.3 grid {0.05, 0.1, 0.2}; the ABM paper's 0.2
    /// for SVG).
    pub epsilon: f64,
    /// The prior's Adam learning rate (C.2.3: 0.001).
    pub prior_lr: f64,
    /// Actions of π per state for the advantage's baseline, as CRR's (4).
    pub samples: usize,
}

impl Default for AbmConfig {
    fn default() -> Self {
        AbmConfig {
            epsilon: 0.2,
            prior_lr: 1e-3,
            samples: 4,
        }
    }
}

/// `[brac]`: BRAC (C.2.7, `crate::brac`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BracConfig {
    /// Fixed or adaptive weight α.
    pub variant: BracVariant,
    /// The fixed α (C.2.7 grid {0.1, 1, 10}); the adaptive variant's starting value.
    pub alpha: f64,
    /// The adaptive threshold ε on the KL (C.2.7 grid {0.05, 0.5, 2}).
    pub epsilon: f64,
    /// Updates that fit the behavior model first, after which it is frozen (C.2.7: 30K).
    pub behavior_updates: u64,
    /// Actions sampled per state for the primal KL estimate (C.2.7: 4).
    pub kl_samples: usize,
}

impl Default for BracConfig {
    fn default() -> Self {
        BracConfig {
            variant: BracVariant::Fixed,
            alpha: 1.0,
            epsilon: 0.05,
            behavior_updates: 30_000,
            kl_samples: 4,
        }
    }
}

/// The flat names of the baselines' settings in configs written before they had sections,
/// each with the sections and keys it sets (a shared one, such as `bcq_samples`, set both BCQ's
/// and BEAR's). They are still read; a flat key given beside its section's key wins (a sweep's
/// `set` is merged over a base config that way).
pub const LEGACY_KEYS: [(&str, &[(&str, &str)]); 27] = [
    ("cql_variant", &[("cql", "variant")]),
    ("cql_alpha", &[("cql", "alpha")]),
    ("cql_lagrange_threshold", &[("cql", "lagrange_threshold")]),
    ("cql_samples", &[("cql", "samples")]),
    ("cql_bc_warmup", &[("cql", "bc_warmup")]),
    (
        "vae_hidden",
        &[("bcq", "vae_hidden"), ("bear", "vae_hidden")],
    ),
    ("vae_lr", &[("bcq", "vae_lr"), ("bear", "vae_lr")]),
    ("bcq_phi", &[("bcq", "phi")]),
    ("bcq_perturb_hidden", &[("bcq", "perturb_hidden")]),
    (
        "target_lambda",
        &[("bcq", "target_lambda"), ("bear", "target_lambda")],
    ),
    ("bcq_samples", &[("bcq", "samples"), ("bear", "samples")]),
    ("bear_epsilon", &[("bear", "epsilon")]),
    ("bear_mmd_samples", &[("bear", "mmd_samples")]),
    ("bear_kernel", &[("bear", "kernel")]),
    ("bear_mmd_sigma", &[("bear", "mmd_sigma")]),
    ("bear_warmup", &[("bear", "warmup")]),
    ("crr_beta", &[("crr", "beta")]),
    ("crr_max_weight", &[("crr", "max_weight")]),
    ("crr_samples", &[("crr", "samples"), ("abm", "samples")]),
    ("abm_epsilon", &[("abm", "epsilon")]),
    ("abm_prior_lr", &[("abm", "prior_lr")]),
    ("brac_variant", &[("brac", "variant")]),
    ("brac_alpha", &[("brac", "alpha")]),
    ("brac_epsilon", &[("brac", "epsilon")]),
    ("brac_behavior_updates", &[("brac", "behavior_updates")]),
    ("brac_kl_samples", &[("brac", "kl_samples")]),
    ("cql_action_bound", &[]),
];

/// Moves the flat legacy keys of `table` into their sections ([`LEGACY_KEYS`]); returns
/// whether there were any. `cql_action_bound` is left to its serde alias.
fn lift_legacy_keys(table: &mut toml::Table) -> Result<bool, LearnerError> {
    let mut any = false;
    for (old, targets) in LEGACY_KEYS {
        if targets.is_empty() {
            continue;
        }
        let Some(v) = table.remove(old) else {
            continue;
        };
        any = true;
        for (section, key) in targets {
            let sec = table
                .entry(section.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            let toml::Value::Table(t) = sec else {
                return Err(LearnerError::Config(format!(
                    "`{section}` must be a table ([{section}]), not a value"
                )));
            };
            t.insert(key.to_string(), v.clone());
        }
    }
    Ok(any)
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            algo: Algo::Continuation,
            label: None,
            env: None,
            obs_dim: None,
            act_dim: None,
            total_updates: 1_000_000,
            bc_updates: 500_000,
            bc_gate_tol: 0.0,
            bc_gate_window: DEFAULT_GATE_WINDOW,
            bc_gate_max: 0,
            tau0: 1000.0,
            tau_decay: 0.9,
            tau_every: 10_000,
            constant_tau: 1.0,
            num_critics: 4,
            critic_hidden: vec![400, 300],
            policy: PolicyKind::Linear,
            policy_hidden: vec![256, 256],
            bc_objective: BcObjective::Mle,
            init_log_std: 0.0,
            log_std_min: -5.0,
            log_std_max: 2.0,
            batch_size: 100,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            behavior_lr: 1e-3,
            adam_eps: 1e-8,
            gamma: 0.99,
            polyak: 0.005,
            var_window: 1000,
            var_threshold: 1.5,
            target_kl: true,
            actor_log_std: None,
            stop_at_trigger: true,
            log_every: 1000,
            checkpoint_every: 10_000,
            max_abs_loss: 1e10,
            action_bound: 1.0,
            cql: CqlConfig::default(),
            bcq: BcqConfig::default(),
            bear: BearConfig::default(),
            crr: CrrConfig::default(),
            abm: AbmConfig::default(),
            brac: BracConfig::default(),
        }
    }
}

/// A config from TOML (unknown keys are refused by the type's serde attributes, naming the
/// key). Shared by [`TrainConfig`] and the Atari `DiscreteConfig`.
/// Parses TOML into `T`; an error is one line with its line and column, naming the key where
/// toml's own message does not (a duplicate key).
pub(crate) fn parse_toml<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, LearnerError> {
    toml::from_str(text).map_err(|e| {
        let mut m = e.message().trim().to_string();
        if let Some(sp) = e.span() {
            let before = text.get(..sp.start).unwrap_or("");
            let line = before.matches('\n').count() + 1;
            let col = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            let what = text.get(sp).unwrap_or("").trim();
            if m == "duplicate key" && !what.is_empty() {
                m = format!("duplicate key `{what}`");
            }
            m = format!("line {line}, column {col}: {m}");
        }
        LearnerError::Config(m)
    })
}

/// `parse(file's text)`, its configuration errors prefixed with the file's path.
pub(crate) fn load_toml<T>(
    path: &Path,
    parse: impl FnOnce(&str) -> Result<T, LearnerError>,
) -> Result<T, LearnerError> {
    let text = std::fs::read_to_string(path).map_err(|e| LearnerError::io(path, e))?;
    parse(&text).map_err(|e| match e {
        LearnerError::Config(m) => LearnerError::Config(format!("{}: {m}", path.display())),
        o => o,
    })
}

/// SHA-256 of a config's canonical TOML, hex (first 16 digits).
pub(crate) fn toml_hash(canonical: &str) -> String {
    use sha2::{Digest, Sha256};
    anneal_datasets::hex(&Sha256::digest(canonical.as_bytes())[..8])
}

impl TrainConfig {
    /// Parses TOML; unknown keys are refused, naming the key.
    pub fn from_toml(text: &str) -> Result<Self, LearnerError> {
        let mut table: toml::Table = parse_toml(text)?;
        let cfg: TrainConfig = if lift_legacy_keys(&mut table)? {
            // Positions in the text no longer match: the error names the key alone.
            TrainConfig::deserialize(table)
                .map_err(|e| LearnerError::Config(e.message().trim().to_string()))?
        } else {
            parse_toml(text)?
        };
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, LearnerError> {
        load_toml(path, Self::from_toml)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the config serialises")
    }

    /// SHA-256 of the canonical TOML, hex (first 16 digits). Recorded in every manifest.
    pub fn hash(&self) -> String {
        toml_hash(&self.to_toml())
    }

    /// The config keys whose values differ between `self` and `other` (for a refused resume);
    /// a section's keys as `section.key`.
    pub fn differing_keys(&self, other: &TrainConfig) -> Vec<String> {
        let table = |c: &TrainConfig| -> toml::Table {
            let t: toml::Table = toml::from_str(&c.to_toml()).unwrap_or_default();
            let mut flat = toml::Table::new();
            for (k, v) in t {
                match v {
                    toml::Value::Table(sec) => {
                        for (k2, v2) in sec {
                            flat.insert(format!("{k}.{k2}"), v2);
                        }
                    }
                    v => {
                        flat.insert(k, v);
                    }
                }
            }
            flat
        };
        let (a, b) = (table(self), table(other));
        let mut keys: Vec<String> = a
            .iter()
            .filter(|(k, v)| b.get(*k) != Some(*v))
            .map(|(k, v)| match b.get(k) {
                Some(w) => format!("{k} = {v} in the run, {w} now"),
                None => k.clone(),
            })
            .collect();
        keys.extend(b.keys().filter(|k| !a.contains_key(*k)).cloned());
        keys
    }

    pub fn validate(&self) -> Result<(), LearnerError> {
        let bad = |m: String| Err(LearnerError::Config(m));
        if self.batch_size == 0 {
            return bad("batch_size must be positive".into());
        }
        if self.label.as_deref().is_some_and(|l| l.trim().is_empty()) {
            return bad("label must not be empty (leave it out for the algorithm's name)".into());
        }
        // Learning rates and Adam's ε: positive and finite (written so that NaN fails).
        let rates = [
            ("actor_lr", self.actor_lr),
            ("critic_lr", self.critic_lr),
            ("behavior_lr", self.behavior_lr),
            ("adam_eps", self.adam_eps),
            ("max_abs_loss", self.max_abs_loss),
        ];
        if let Some((k, v)) = rates.iter().find(|(_, v)| !(*v > 0.0 && v.is_finite())) {
            return bad(format!("{k} must be positive and finite, got {v}"));
        }
        let finite = [
            ("tau0", self.tau0),
            ("constant_tau", self.constant_tau),
            ("init_log_std", self.init_log_std),
            ("log_std_min", self.log_std_min),
            ("log_std_max", self.log_std_max),
            ("var_threshold", self.var_threshold),
            ("cql.alpha", self.cql.alpha),
            ("cql.lagrange_threshold", self.cql.lagrange_threshold),
            ("brac.alpha", self.brac.alpha),
        ];
        if let Some((k, v)) = finite.iter().find(|(_, v)| !v.is_finite()) {
            return bad(format!("{k} must be finite, got {v}"));
        }
        if self.num_critics == 0 {
            return bad("num_critics must be at least 1".into());
        }
        if self.critic_hidden.is_empty() || self.critic_hidden.contains(&0) {
            return bad("critic_hidden must list positive layer sizes".into());
        }
        if self.policy == PolicyKind::Mlp
            && (self.policy_hidden.is_empty() || self.policy_hidden.contains(&0))
        {
            return bad("policy_hidden must list positive layer sizes for policy = \"mlp\"".into());
        }
        if self.tau_every == 0 || self.log_every == 0 || self.checkpoint_every == 0 {
            return bad("tau_every, log_every and checkpoint_every must be positive".into());
        }
        if !(self.tau_decay > 0.0 && self.tau_decay <= 1.0) {
            return bad(format!(
                "tau_decay must be in (0, 1], got {}",
                self.tau_decay
            ));
        }
        if !(self.tau0 >= 0.0 && self.constant_tau >= 0.0) {
            return bad("tau0 and constant_tau must be non-negative".into());
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.polyak) {
            return bad("gamma and polyak must be in [0, 1]".into());
        }
        if self.var_window == 0 || self.var_threshold <= 0.0 {
            return bad("var_window and var_threshold must be positive".into());
        }
        // J and the variance window belong to the continuation method's schedule (Constant
        // and BC share it); the baselines have their own warm-ups.
        if !self.algo.is_baseline() && self.bc_updates < self.var_window as u64 {
            return bad(format!(
                "bc_updates ({}) must be at least var_window ({}): the reference x is the mean \
                 of the last var_window updates of behavior cloning (C.2.8)",
                self.bc_updates, self.var_window
            ));
        }
        if !self.algo.is_baseline() && self.total_updates < self.bc_updates {
            return bad("total_updates must be at least bc_updates".into());
        }
        if !(self.bc_gate_tol.is_finite() && self.bc_gate_tol >= 0.0) {
            return bad(format!(
                "bc_gate_tol = {} must be a fraction ≥ 0 (0: no gate)",
                self.bc_gate_tol
            ));
        }
        if self.bc_gate_tol > 0.0 {
            if self.bc_gate_max < self.bc_updates {
                return bad(format!(
                    "bc_gate_max = {} must be at least bc_updates = {}: the gate extends \
                     behavior cloning up to it",
                    self.bc_gate_max, self.bc_updates
                ));
            }
            if self.bc_gate_window == 0 || self.bc_gate_window > self.bc_gate_max {
                return bad(format!(
                    "bc_gate_window = {} must be positive and at most bc_gate_max = {}",
                    self.bc_gate_window, self.bc_gate_max
                ));
            }
        }
        // Written so that NaN fails every check.
        if self.cql.samples == 0
            || self.cql.alpha.is_nan()
            || self.cql.alpha < 0.0
            || self.action_bound.is_nan()
            || self.action_bound <= 0.0
        {
            return bad(
                "cql.samples must be positive, cql.alpha non-negative, action_bound positive"
                    .into(),
            );
        }
        for (k, v) in [
            ("bcq.vae_hidden", &self.bcq.vae_hidden),
            ("bear.vae_hidden", &self.bear.vae_hidden),
            ("bcq.perturb_hidden", &self.bcq.perturb_hidden),
        ] {
            if v.is_empty() || v.contains(&0) {
                return bad(format!("{k} must list positive layer sizes"));
            }
        }
        let positive = [
            ("bcq.vae_lr", self.bcq.vae_lr),
            ("bear.vae_lr", self.bear.vae_lr),
            ("bcq.phi", self.bcq.phi),
            ("bear.epsilon", self.bear.epsilon),
            ("bear.mmd_sigma", self.bear.mmd_sigma),
            ("crr.beta", self.crr.beta),
            ("crr.max_weight", self.crr.max_weight),
            ("abm.epsilon", self.abm.epsilon),
            ("abm.prior_lr", self.abm.prior_lr),
            ("brac.epsilon", self.brac.epsilon),
        ];
        if let Some((k, v)) = positive.iter().find(|(_, v)| !(*v > 0.0 && v.is_finite())) {
            return bad(format!("{k} must be positive, got {v}"));
        }
        for (k, v) in [
            ("bcq.target_lambda", self.bcq.target_lambda),
            ("bear.target_lambda", self.bear.target_lambda),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{k} must be in [0, 1], got {v}"));
            }
        }
        if self.brac.alpha.is_nan() || self.brac.alpha < 0.0 {
            return bad(format!(
                "brac.alpha must be non-negative, got {}",
                self.brac.alpha
            ));
        }
        if self.bcq.samples == 0
            || self.bear.samples == 0
            || self.bear.mmd_samples < 2
            || self.crr.samples == 0
            || self.abm.samples == 0
            || self.brac.kl_samples == 0
        {
            return bad(
                "bcq.samples, bear.samples, crr.samples, abm.samples and brac.kl_samples must \
                 be positive, bear.mmd_samples at least 2"
                    .into(),
            );
        }
        if self.log_std_min >= self.log_std_max {
            return bad("log_std_min must be below log_std_max".into());
        }
        if let Some(v) = self.actor_log_std {
            if !(v >= self.log_std_min && v <= self.log_std_max) {
                return bad(format!(
                    "actor_log_std = {v} must lie in [log_std_min, log_std_max] = [{}, {}]",
                    self.log_std_min, self.log_std_max
                ));
            }
            if !self.algo.uses_tau() {
                return bad(format!(
                    "actor_log_std is an ablation of the continuation family after behavior \
                     cloning (continuation, constant), not of {}",
                    self.algo.name()
                ));
            }
        }
        if self.bc_objective == BcObjective::Mse {
            if self.algo != Algo::Bc {
                return bad(format!(
                    "bc_objective = \"mse\" is an objective of BC alone (--algo bc), not of \
                     {}: its π is deterministic, and the continuation family's KL(π ‖ β) and \
                     every baseline need a Gaussian π",
                    self.algo.name()
                ));
            }
            if self.actor_log_std.is_some() {
                return bad(
                    "actor_log_std fixes a Gaussian π's variance; bc_objective = \"mse\" \
                     has none"
                        .into(),
                );
            }
        }
        if !self.target_kl && !self.algo.uses_tau() {
            return bad(format!(
                "target_kl = false is an ablation of the continuation family's critics \
                 (continuation, constant), not of {}",
                self.algo.name()
            ));
        }
        Ok(())
    }
}
