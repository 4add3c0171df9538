//! The losses and targets of the discrete learners as pure tensor functions (no networks), so
//! each can be checked by hand on a tiny batch (`tests/discrete.rs`).
//!
//! Shapes: `B` rows, `A` actions, `K` critics or heads. Per-action tensors are `[B, A]`;
//! REM's heads are `[B, A, K]` (Dopamine's `MultiHeadQNetwork` layout); an ensemble of K
//! critics is `[K, B, A]`. Actions are `Tensor<1, Int>` `[B]`, rewards and terminal flags
//! `Tensor<1>` `[B]` (terminal = 1 where the episode terminated: no bootstrap). Scalars are
//! `[1]` tensors. The functions build no graph of their own beyond the tensor operations, and
//! detach nothing: a caller passes detached (or plain-device) tensors for what it wants held
//! fixed.

use burn::prelude::*;

/// `log softmax` over the actions (dimension 1) of logits `[B, A]`.
pub fn log_softmax(logits: Tensor<2>) -> Tensor<2> {
    burn::tensor::activation::log_softmax(logits, 1)
}

/// `log Σ_a exp x_a` over dimension 1, `[B, A] → [B]`, stable (the maximum is subtracted
/// first, as a constant).
pub fn logsumexp(x: Tensor<2>) -> Tensor<1> {
    let m = x.clone().max_dim(1).detach(); // [B, 1]
    let s = (x - m.clone()).exp().sum_dim(1).log() + m;
    s.squeeze_dim::<1>(1)
}

/// The exact categorical `KL(π ‖ β) = Σ_a π(a) (log π(a) − log β(a))` per row, `[B]`, from the
/// log-probabilities `[B, A]` of both.
pub fn categorical_kl(logp_pi: Tensor<2>, logp_beta: Tensor<2>) -> Tensor<1> {
    (logp_pi.clone().exp() * (logp_pi - logp_beta))
        .sum_dim(1)
        .squeeze_dim::<1>(1)
}

/// The Huber (smooth L1) loss with δ = 1, averaged: `mean(½ d² if |d| < 1 else |d| − ½)`,
/// `d = pred − target` (PyTorch's `F.smooth_l1_loss`, Dopamine's `huber_loss`), `[1]`.
pub fn huber(pred: Tensor<1>, target: Tensor<1>) -> Tensor<1> {
    let a = (pred - target).abs();
    let q = a.clone().clamp_max(1.0);
    (q.clone().square().mul_scalar(0.5) + (a - q)).mean()
}

/// The critics' TD loss of the continuation method: `Σ_k Huber(Q_k(s, a), y)` (each critic's
/// mean over the batch, summed over the K critics, as the continuous learner sums its squared
/// errors), from the ensemble `q` `[K, B, A]`, the actions `[B]` and the target `y` `[B]`, `[1]`.
pub fn ensemble_td_loss(q: Tensor<3>, actions: Tensor<1, Int>, y: Tensor<1>) -> Tensor<1> {
    let [k, b, _] = q.dims();
    let idx = actions.reshape([1, b, 1]).repeat_dim(0, k);
    let q_sa = q.gather(2, idx).reshape([k * b]);
    let y = y.reshape([1, b]).repeat_dim(0, k).reshape([k * b]);
    huber(q_sa, y).mul_scalar(k as f64)
}

/// `x[b, a_b]`: the entries of `[B, A]` at the actions `[B]`, `[B]`.
pub fn gather_actions(x: Tensor<2>, actions: Tensor<1, Int>) -> Tensor<1> {
    let b = actions.dims()[0];
    x.gather(1, actions.reshape([b, 1])).squeeze_dim::<1>(1)
}

/// The cross-entropy `−(1/B) Σ_b log p(a_b | s_b)` from log-probabilities `[B, A]` (line 6 of
/// Algorithm 1 for β, and the BC baseline for π), `[1]`.
pub fn cross_entropy(logp: Tensor<2>, actions: Tensor<1, Int>) -> Tensor<1> {
    gather_actions(logp, actions).mean().neg()
}

/// `y = r + γ (1 − terminal) v`, `[B]`.
pub fn bootstrap(rewards: Tensor<1>, terminal: Tensor<1>, v: Tensor<1>, gamma: f64) -> Tensor<1> {
    rewards + terminal.neg().add_scalar(1.0) * v.mul_scalar(gamma)
}

/// The continuation method's TD target (Algorithm 1, lines 8–9, with the exact expectation
/// over the discrete actions):
/// `y = r + γ (1 − d) Σ_a π(a|s′) (Q̄(s′, a) − τ (log π(a|s′) − log β(a|s′)))`, `[B]`.
///
/// `q_next_mean` `[B, A]` is the mean over the K target critics (the same reduction as the
/// continuous learner's `td_target`: one target for every critic). τ = 0 in the
/// behavior-cloning phase, where `logp_beta_next` may be `None` (β(s′) is then not needed);
/// with τ > 0 it must be given.
pub fn soft_target(
    q_next_mean: Tensor<2>,
    logp_pi_next: Tensor<2>,
    logp_beta_next: Option<Tensor<2>>,
    rewards: Tensor<1>,
    terminal: Tensor<1>,
    gamma: f64,
    tau: f64,
) -> Tensor<1> {
    let pi = logp_pi_next.clone().exp();
    let inner = if tau != 0.0 {
        let lb = logp_beta_next.expect("soft_target: τ ≠ 0 needs log β(·|s′)");
        q_next_mean - (logp_pi_next - lb).mul_scalar(tau)
    } else {
        q_next_mean
    };
    let v = (pi * inner).sum_dim(1).squeeze_dim::<1>(1);
    bootstrap(rewards, terminal, v, gamma)
}

/// The actor's loss after behavior cloning (Algorithm 1, line 11, exact expectation, no
/// sampling): `(1/B) Σ_b Σ_a π(a|s) (τ (log π(a|s) − log β(a|s)) − Q̄(s, a))`, with
/// `q_mean = mean_k Q_k(s, ·)` `[B, A]`. Pass `logp_beta` and `q_mean` detached: only π moves.
pub fn actor_loss(
    logp_pi: Tensor<2>,
    logp_beta: Tensor<2>,
    q_mean: Tensor<2>,
    tau: f64,
) -> Tensor<1> {
    let pi = logp_pi.clone().exp();
    (pi * ((logp_pi - logp_beta).mul_scalar(tau) - q_mean))
        .sum_dim(1)
        .mean()
}

/// The actor's loss during behavior cloning (τ → ∞, C.3.4): `mean_b KL(π ‖ β)`, `[1]`.
pub fn bc_phase_loss(logp_pi: Tensor<2>, logp_beta: Tensor<2>) -> Tensor<1> {
    categorical_kl(logp_pi, logp_beta).mean()
}

/// var(Q^π) of section 3.3 with the exact expectation over the actions:
/// `(1/B) Σ_b Σ_a π(a|s_b) var_k Q_k(s_b, a)` (population variance over the K critics), from
/// `logp_pi` `[B, A]` and the ensemble `q` `[K, B, A]`, `[1]`. The continuous learner
/// estimates the same quantity with one sample `a ~ π` per state (`var_k Q_k(s, a)`).
pub fn var_q(logp_pi: Tensor<2>, q: Tensor<3>) -> Tensor<1> {
    let var = q.var_bias(0).squeeze_dim::<2>(0); // [B, A]
    (logp_pi.exp() * var).sum_dim(1).mean()
}

/// Mean over the ensemble `[K, B, A] → [B, A]`.
pub fn ensemble_mean(q: Tensor<3>) -> Tensor<2> {
    q.mean_dim(0).squeeze_dim::<2>(0)
}

/// Discrete BCQ's allowed actions (Fujimoto et al. 2019, official `discrete_BCQ.py`):
/// `G(a|s) / max_a G(a|s) > threshold`, from the imitation head's log-probabilities `[B, A]`.
pub fn bcq_mask(logp_imitation: Tensor<2>, threshold: f64) -> Tensor<2, Bool> {
    let m = logp_imitation.clone().max_dim(1); // [B, 1]
    (logp_imitation - m).exp().greater_elem(threshold)
}

/// Discrete BCQ's action: the argmax of Q over the allowed actions ([`bcq_mask`]; the others
/// get −1e8, as the official code does), `[B]`. Used for a′ at s′ (with the online Q) and
/// for acting.
pub fn bcq_action(q: Tensor<2>, logp_imitation: Tensor<2>, threshold: f64) -> Tensor<1, Int> {
    let mask = bcq_mask(logp_imitation, threshold);
    let masked = q.mask_fill(mask.bool_not(), -1e8);
    masked.argmax(1).squeeze_dim::<1>(1)
}

/// Discrete BCQ's target `r + γ (1 − d) Q_target(s′, a′)`, a′ from [`bcq_action`] on the
/// online network at s′, `[B]`.
pub fn bcq_target(
    q_target_next: Tensor<2>,
    next_action: Tensor<1, Int>,
    rewards: Tensor<1>,
    terminal: Tensor<1>,
    gamma: f64,
) -> Tensor<1> {
    bootstrap(
        rewards,
        terminal,
        gather_actions(q_target_next, next_action),
        gamma,
    )
}

/// Discrete BCQ's imitation loss: `CE(G logits, a) + 0.01 mean(logits²)` (the official
/// `i_loss + 1e-2 * i.pow(2).mean()`), `[1]`.
pub fn bcq_imitation_loss(logits: Tensor<2>, actions: Tensor<1, Int>) -> Tensor<1> {
    let reg = logits.clone().square().mean().mul_scalar(0.01);
    cross_entropy(log_softmax(logits), actions) + reg
}

/// Discrete BCQ's whole loss: `Huber(Q(s, a), y) + CE(G, a) + 0.01 mean(logits²)`, `[1]`.
pub fn bcq_loss(
    q: Tensor<2>,
    imitation_logits: Tensor<2>,
    actions: Tensor<1, Int>,
    target: Tensor<1>,
) -> Tensor<1> {
    huber(gather_actions(q, actions.clone()), target)
        + bcq_imitation_loss(imitation_logits, actions)
}

/// REM's random convex combination (Agarwal et al. 2020): `α_k = u_k / Σ_j u_j` from draws
/// `u_k ~ U(0, 1)`.
pub fn rem_alpha(u: &[f32]) -> Vec<f32> {
    let s: f32 = u.iter().sum();
    u.iter().map(|x| x / s).collect()
}

/// `Σ_k α_k Q_k(s, a)`: heads `[B, A, K]`, α `[K]` → `[B, A]`.
pub fn rem_combine(q_heads: Tensor<3>, alpha: Tensor<1>) -> Tensor<2> {
    let k = alpha.dims()[0];
    (q_heads * alpha.reshape([1, 1, k]))
        .sum_dim(2)
        .squeeze_dim::<2>(2)
}

/// REM's target `r + γ (1 − d) max_a′ Σ_k α_k Q̄_k(s′, a′)` from the target heads
/// `[B, A, K]`, `[B]`.
pub fn rem_target(
    q_target_heads_next: Tensor<3>,
    alpha: Tensor<1>,
    rewards: Tensor<1>,
    terminal: Tensor<1>,
    gamma: f64,
) -> Tensor<1> {
    let v = rem_combine(q_target_heads_next, alpha)
        .max_dim(1)
        .squeeze_dim::<1>(1);
    bootstrap(rewards, terminal, v, gamma)
}

/// REM's loss `Huber(Σ_k α_k Q_k(s, a), y)`, heads `[B, A, K]`, `[1]`.
pub fn rem_loss(
    q_heads: Tensor<3>,
    actions: Tensor<1, Int>,
    alpha: Tensor<1>,
    target: Tensor<1>,
) -> Tensor<1> {
    huber(gather_actions(rem_combine(q_heads, alpha), actions), target)
}

/// The DQN target `r + γ (1 − d) max_a′ Q̄(s′, a′)`, `[B]`.
pub fn dqn_target(
    q_target_next: Tensor<2>,
    rewards: Tensor<1>,
    terminal: Tensor<1>,
    gamma: f64,
) -> Tensor<1> {
    let v = q_target_next.max_dim(1).squeeze_dim::<1>(1);
    bootstrap(rewards, terminal, v, gamma)
}

/// CQL(H)'s regulariser for discrete actions (Kumar et al. 2020, eq. 4 with the exact
/// log-sum-exp): `mean_b (log Σ_a exp Q(s_b, a) − Q(s_b, a_b))`, `[1]`.
pub fn cql_regulariser(q: Tensor<2>, actions: Tensor<1, Int>) -> Tensor<1> {
    (logsumexp(q.clone()) - gather_actions(q, actions)).mean()
}

/// CQL(H) on the DQN loss: `Huber(Q(s, a), y) + α · cql_regulariser`, `[1]`.
pub fn cql_loss(q: Tensor<2>, actions: Tensor<1, Int>, target: Tensor<1>, alpha: f64) -> Tensor<1> {
    huber(gather_actions(q.clone(), actions.clone()), target)
        + cql_regulariser(q, actions).mul_scalar(alpha)
}
