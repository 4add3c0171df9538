//! Diagonal Gaussians with a state-independent log-std: log-probabilities and the closed-form
//! KL divergence the paper uses ("Constant uses the closed-form solution to calculate KL
//! divergence between two normal distributions", C.2.7).
//!
//! `mean` is `[B, A]`, `log_std` is `[A]` (broadcast over the batch). Results are `[B]`.

use burn::prelude::*;

const LOG_2PI: f64 = 1.837_877_066_409_345_3; // ln(2π)

/// `log N(a; μ, diag σ²)` summed over action dimensions: `[B]`.
pub fn log_prob(mean: Tensor<2>, log_std: Tensor<1>, a: Tensor<2>) -> Tensor<1> {
    let [_, act] = mean.dims();
    let ls = log_std.unsqueeze::<2>();
    let z = (a - mean) * ls.clone().neg().exp();
    let per_dim = z.square().mul_scalar(-0.5) - ls;
    per_dim
        .sum_dim(1)
        .squeeze_dim::<1>(1)
        .sub_scalar(0.5 * LOG_2PI * act as f64)
}

/// `KL(N(μ1, σ1²) ‖ N(μ2, σ2²))`, diagonal, summed over action dimensions: `[B]`.
///
/// Per dimension: `ln σ2 − ln σ1 + (σ1² + (μ1 − μ2)²) / (2 σ2²) − ½`.
pub fn kl(
    mean1: Tensor<2>,
    log_std1: Tensor<1>,
    mean2: Tensor<2>,
    log_std2: Tensor<1>,
) -> Tensor<1> {
    let ls1 = log_std1.unsqueeze::<2>();
    let ls2 = log_std2.unsqueeze::<2>();
    let var_ratio = (ls1.clone() - ls2.clone()).mul_scalar(2.0).exp(); // σ1² / σ2²
    let diff = (mean1 - mean2) * ls2.clone().neg().exp(); // (μ1 − μ2) / σ2
    let per_dim = (ls2 - ls1) + (var_ratio + diff.square()).mul_scalar(0.5);
    let per_dim = per_dim.sub_scalar(0.5);
    per_dim.sum_dim(1).squeeze_dim::<1>(1)
}

/// Scalar reference of [`log_prob`] for one sample (tests, evaluation).
pub fn log_prob_f64(mean: &[f64], log_std: &[f64], a: &[f64]) -> f64 {
    mean.iter()
        .zip(log_std)
        .zip(a)
        .map(|((m, ls), x)| {
            let z = (x - m) / ls.exp();
            -0.5 * z * z - ls - 0.5 * LOG_2PI
        })
        .sum()
}

/// Scalar reference of [`kl`].
pub fn kl_f64(mean1: &[f64], log_std1: &[f64], mean2: &[f64], log_std2: &[f64]) -> f64 {
    (0..mean1.len())
        .map(|i| {
            let (s1, s2) = (log_std1[i].exp(), log_std2[i].exp());
            log_std2[i] - log_std1[i] + (s1 * s1 + (mean1[i] - mean2[i]).powi(2)) / (2.0 * s2 * s2)
                - 0.5
        })
        .sum()
}
