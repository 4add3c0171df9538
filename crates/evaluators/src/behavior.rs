//! The behavior table: what β(α) = N(((1−α)θ_opt + αθ_0)ᵀ s, σ² I) of section 4.1 scores
//! for each α, before any dataset is collected. Each row evaluates β with its noise (the
//! policy the data come from) and its mean action alone, through the same seeded episodes
//! as `anneal eval --policy FILE --alpha A [--stochastic]`, so a row can be checked with
//! that command.
//!
//! The spread columns answer whether a dataset from β holds "trajectories of both high and
//! low cumulative rewards" (section 4.1): the share of episodes above mean + 1σ (appendix F
//! asks for more than about 10 %) and the mean of the best 10 % of episodes against the mean.

use crate::{evaluate, EvalConfig, EvalError, LinearGaussian};
use anneal_datasets::policy::ExpertFile;
use anneal_datasets::rollout::{share_above_1sigma, summarize};
use serde::Serialize;
use sim_bridge::VecEnv;

/// One α of the table.
#[derive(Debug, Clone, Serialize)]
pub struct BehaviorRow {
    pub alpha: f64,
    /// Episodes of each of the two evaluations.
    pub episodes: usize,
    /// Noisy β: mean, std (population), min, max of the return, and mean episode length.
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub mean_length: f64,
    /// β's mean action alone: mean return and mean length.
    pub mean_action_return: f64,
    pub mean_action_length: f64,
    /// Share of noisy episodes whose return is above mean + 1σ.
    pub frac_above_1sigma: f64,
    /// Mean return of the best ⌈10 %⌉ of noisy episodes.
    pub best_10pct_mean: f64,
    /// Every noisy episode's return, in episode order (for histograms).
    pub returns: Vec<f64>,
}

impl BehaviorRow {
    /// The best 10 % over the mean; `None` when the mean is not positive (a ratio to a
    /// negative mean, as on HalfCheetah, says nothing about the spread).
    pub fn best_10pct_ratio(&self) -> Option<f64> {
        (self.mean > 0.0).then(|| self.best_10pct_mean / self.mean)
    }
}

/// What [`behavior_table`] evaluates.
#[derive(Debug, Clone)]
pub struct BehaviorConfig {
    pub alphas: Vec<f64>,
    pub episodes: usize,
    /// σ² of β's noise (the paper's 0.5).
    pub action_variance: f64,
    pub seed: u64,
}

impl BehaviorConfig {
    pub fn check(&self) -> Result<(), EvalError> {
        if self.alphas.is_empty() {
            return Err(EvalError::Config("give at least one α (--alphas)".into()));
        }
        if let Some(a) = self.alphas.iter().find(|a| !(0.0..=1.0).contains(*a)) {
            return Err(EvalError::Config(format!(
                "every α must be in [0, 1], got {a} (--alphas)"
            )));
        }
        if self.episodes < 2 {
            return Err(EvalError::Config(
                "--episodes must be at least 2 (a spread needs two episodes)".into(),
            ));
        }
        if !(self.action_variance > 0.0 && self.action_variance.is_finite()) {
            return Err(EvalError::Config(format!(
                "--action-variance must be positive and finite, got {}",
                self.action_variance
            )));
        }
        Ok(())
    }
}

/// Statistics of one set of noisy returns (mean, std, share above mean + 1σ, best-10 % mean).
pub fn spread(returns: &[f64]) -> (f64, f64, f64, f64) {
    let (mean, std, _, _) = summarize(returns);
    let above = share_above_1sigma(returns, mean, std);
    let mut sorted = returns.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let k = returns.len().div_ceil(10).max(1);
    let best = sorted[..k].iter().sum::<f64>() / k as f64;
    (mean, std, above, best)
}

/// Evaluates β(α) for every α of `cfg` through `pool`; `progress(i)` after row `i`.
pub fn behavior_table(
    pool: &mut VecEnv,
    expert: &ExpertFile,
    cfg: &BehaviorConfig,
    mut progress: impl FnMut(usize, &BehaviorRow),
) -> Result<Vec<BehaviorRow>, EvalError> {
    cfg.check()?;
    let spec = pool.spec();
    expert.theta_opt.check(spec.obs.len(), spec.action.len())?;
    let mut rows = Vec::with_capacity(cfg.alphas.len());
    for (i, &alpha) in cfg.alphas.iter().enumerate() {
        let mut policy = LinearGaussian {
            policy: expert.theta_opt.mix(&expert.theta_0, alpha),
            log_std: (0.5 * cfg.action_variance.ln()) as f32,
        };
        let run = |pool: &mut VecEnv, policy: &mut LinearGaussian, deterministic: bool| {
            evaluate(
                pool,
                policy,
                &EvalConfig {
                    episodes: cfg.episodes,
                    seed: cfg.seed,
                    deterministic,
                },
            )
        };
        let noisy = run(pool, &mut policy, false)?;
        let mean_action = run(pool, &mut policy, true)?;
        let (mean, std, above, best) = spread(&noisy.returns);
        let row = BehaviorRow {
            alpha,
            episodes: cfg.episodes,
            mean,
            std,
            min: noisy.min,
            max: noisy.max,
            mean_length: noisy.mean_length,
            mean_action_return: mean_action.mean,
            mean_action_length: mean_action.mean_length,
            frac_above_1sigma: above,
            best_10pct_mean: best,
            returns: noisy.returns,
        };
        progress(i, &row);
        rows.push(row);
    }
    Ok(rows)
}

/// The table as markdown (one row per α).
pub fn markdown(env_id: &str, rows: &[BehaviorRow]) -> String {
    let mut s = format!(
        "| {env_id} α | β return (noisy), mean ± std | min / max | mean length | mean action's return | > mean + 1σ | best 10 % mean (× mean) |\n|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        let ratio = r
            .best_10pct_ratio()
            .map_or("mean ≤ 0".to_string(), |x| format!("{x:.2}×"));
        s += &format!(
            "| {} | {:.1} ± {:.1} | {:.1} / {:.1} | {:.1} | {:.1} | {:.1} % | {:.1} ({ratio}) |\n",
            r.alpha,
            r.mean,
            r.std,
            r.min,
            r.max,
            r.mean_length,
            r.mean_action_return,
            100.0 * r.frac_above_1sigma,
            r.best_10pct_mean,
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spread_counts_the_top_tenth_and_the_tail() {
        // 1..=20: mean 10.5, population std √33.25 ≈ 5.77, so 17..=20 lie above mean + 1σ;
        // the best ⌈10 %⌉ = 2 episodes average 19.5.
        let xs: Vec<f64> = (1..=20).map(f64::from).collect();
        let (m, s, above, best) = spread(&xs);
        assert!((m - 10.5).abs() < 1e-12);
        assert!((s - 33.25f64.sqrt()).abs() < 1e-12);
        assert!((above - 4.0 / 20.0).abs() < 1e-12, "{above}");
        assert!((best - 19.5).abs() < 1e-12);
        // Eleven episodes: the best ⌈1.1⌉ = 2.
        let ys: Vec<f64> = (0..11).map(f64::from).collect();
        assert!((spread(&ys).3 - 9.5).abs() < 1e-12);
    }

    #[test]
    fn the_ratio_is_left_out_for_a_mean_that_is_not_positive() {
        let row = |returns: Vec<f64>| {
            let (mean, std, above, best) = spread(&returns);
            BehaviorRow {
                alpha: 0.5,
                episodes: returns.len(),
                mean,
                std,
                min: 0.0,
                max: 0.0,
                mean_length: 1.0,
                mean_action_return: 0.0,
                mean_action_length: 1.0,
                frac_above_1sigma: above,
                best_10pct_mean: best,
                returns,
            }
        };
        let pos = row(vec![1.0, 2.0, 3.0, 10.0]);
        assert_eq!(pos.best_10pct_ratio(), Some(10.0 / 4.0));
        let neg = row(vec![-5.0, -1.0, 2.0]);
        assert_eq!(neg.best_10pct_ratio(), None);
        let md = markdown("E", &[pos, neg]);
        assert!(md.contains("(2.50×)") && md.contains("(mean ≤ 0)"), "{md}");
    }

    #[test]
    fn bad_settings_are_refused_in_the_flags_terms() {
        let ok = BehaviorConfig {
            alphas: vec![0.2, 0.6],
            episodes: 10,
            action_variance: 0.5,
            seed: 0,
        };
        assert!(ok.check().is_ok());
        let e = BehaviorConfig {
            alphas: vec![0.2, 1.5],
            ..ok.clone()
        }
        .check()
        .unwrap_err();
        assert!(e.to_string().contains("--alphas"), "{e}");
        let e = BehaviorConfig {
            episodes: 1,
            ..ok.clone()
        }
        .check()
        .unwrap_err();
        assert!(e.to_string().contains("--episodes"), "{e}");
        let e = BehaviorConfig {
            action_variance: f64::NAN,
            ..ok
        }
        .check()
        .unwrap_err();
        assert!(e.to_string().contains("--action-variance"), "{e}");
    }
}
