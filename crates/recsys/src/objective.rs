//! The three training objectives of Table 3, per logged sample, as the gradient of the loss
//! (the negated objective) with respect to the logits of `π(·|s_i)`.
//!
//! With `π = softmax(z)`, a sample `(s, a, r, β(a|s))`, `w = r π(a|s) / β(a|s)`:
//!
//! - Cross-Entropy: `L = −r log π(a|s)`, `∂L/∂z_j = r (π_j − 1[j = a])`.
//! - IPS (stop-gradient form of Chen et al. 2019): `L = −sg(π(a|s)/β(a|s)) r log π(a|s)`,
//!   `∂L/∂z_j = −w (1[j = a] − π_j)`, which is the gradient of `−r π(a|s)/β(a|s)`, the
//!   importance-weighted return (the value reported as its loss).
//! - Ours: `L = −r π(a|s)/β(a|s) + τ KL(π(·|s) ‖ β(·|s))`; the KL is exact, over all
//!   movies, to the logging policy's full distribution (known: we made it), and
//!   `∂KL/∂z_j = π_j (log π_j − log β_j − KL)`.
//!
//! No importance weight is clipped (the paper does not clip).

use serde::{Deserialize, Serialize};

/// One logged interaction `(s_i, a_i, r_i, β(a_i|s_i))`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub user: u32,
    pub action: u32,
    pub reward: f32,
    /// `β(a_i|s_i)`, exact (the action was drawn from β's softmax).
    pub beta: f32,
}

/// How a target policy is trained on logged data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Method {
    #[serde(rename = "cross-entropy")]
    CrossEntropy,
    #[serde(rename = "ips")]
    Ips,
    /// IPS − τ KL(π ‖ β), τ decaying per epoch (the continuation method in a bandit).
    #[serde(rename = "ours")]
    Ours,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::CrossEntropy, Method::Ips, Method::Ours];
    pub fn name(self) -> &'static str {
        match self {
            Method::CrossEntropy => "Cross-Entropy",
            Method::Ips => "IPS",
            Method::Ours => "Ours",
        }
    }
    pub fn key(self) -> &'static str {
        match self {
            Method::CrossEntropy => "cross-entropy",
            Method::Ips => "ips",
            Method::Ours => "ours",
        }
    }
    pub fn parse(s: &str) -> Option<Method> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cross-entropy" | "ce" | "crossentropy" => Some(Method::CrossEntropy),
            "ips" => Some(Method::Ips),
            "ours" | "continuation" => Some(Method::Ours),
            _ => None,
        }
    }
    /// Whether the loss needs `log β(·|s)` over all movies.
    pub fn needs_log_beta(self) -> bool {
        matches!(self, Method::Ours)
    }
}

/// `out = log softmax(z)`; returns nothing, stable for any finite `z`.
pub fn log_softmax(z: &[f32], out: &mut [f32]) {
    let m = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0f32;
    for (o, &x) in out.iter_mut().zip(z) {
        let d = x - m;
        *o = d;
        s += d.exp();
    }
    let ls = s.ln();
    for o in out.iter_mut() {
        *o -= ls;
    }
}

/// `KL(p ‖ q) = Σ_j p_j (log p_j − log q_j)` from log-probabilities.
pub fn kl(log_p: &[f32], log_q: &[f32]) -> f64 {
    let p: Vec<f32> = log_p.iter().map(|l| l.exp()).collect();
    kl_with(&p, log_p, log_q)
}

/// [`kl`] given `p = exp(log_p)` too.
pub fn kl_with(p: &[f32], log_p: &[f32], log_q: &[f32]) -> f64 {
    let mut s = 0.0f64;
    for ((&pj, &lp), &lq) in p.iter().zip(log_p).zip(log_q) {
        if pj > 0.0 {
            s += (pj * (lp - lq)) as f64;
        }
    }
    s
}

/// `∂KL(softmax(z) ‖ q)/∂z_j = p_j (log p_j − log q_j − KL)`, added `scale ×` into `g`;
/// returns the KL.
pub fn add_kl_grad(p: &[f32], log_p: &[f32], log_q: &[f32], scale: f32, g: &mut [f32]) -> f64 {
    let k = kl_with(p, log_p, log_q);
    let kf = k as f32;
    for (((gj, &pj), &lp), &lq) in g.iter_mut().zip(p).zip(log_p).zip(log_q) {
        *gj += scale * pj * (lp - lq - kf);
    }
    k
}

/// Writes `∂L/∂z` of one sample into `g` (overwritten), from `log_p = log softmax(z)` and
/// `p = softmax(z)`; returns the sample's loss `L` (for IPS and Ours the importance-weighted
/// return is used, not the surrogate). `log_beta` is `log β(·|s)` over all movies, needed by
/// [`Method::Ours`].
pub fn logit_grad(
    method: Method,
    log_p: &[f32],
    p: &[f32],
    s: &Sample,
    tau: f32,
    log_beta: Option<&[f32]>,
    g: &mut [f32],
) -> f64 {
    let a = s.action as usize;
    let r = s.reward;
    match method {
        Method::CrossEntropy => {
            for (gj, &pj) in g.iter_mut().zip(p) {
                *gj = r * pj;
            }
            g[a] -= r;
            -(r as f64) * log_p[a] as f64
        }
        Method::Ips | Method::Ours => {
            let w = r * p[a] / s.beta;
            if w == 0.0 {
                g.fill(0.0);
            } else {
                for (gj, &pj) in g.iter_mut().zip(p) {
                    *gj = w * pj;
                }
                g[a] -= w;
            }
            let mut loss = -(w as f64);
            if method == Method::Ours && tau > 0.0 {
                let lb = log_beta.expect("Ours needs log β over all movies");
                loss += tau as f64 * add_kl_grad(p, log_p, lb, tau, g);
            }
            loss
        }
    }
}
