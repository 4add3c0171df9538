//! Policies with a linear (affine) mean, as in the paper's MuJoCo experiments (section 4.1):
//! `a ~ N(W s + b, σ² I)`. Experts are stored as JSON files (`assets/experts/ID.json`).

use crate::DatasetError;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

/// An affine map `a = W s + b` with `W` of shape `[act_dim, obs_dim]`, row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearPolicy {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Row-major `[act_dim × obs_dim]`.
    pub w: Vec<f64>,
    pub b: Vec<f64>,
}

impl LinearPolicy {
    pub fn zeros(obs_dim: usize, act_dim: usize) -> Self {
        LinearPolicy {
            obs_dim,
            act_dim,
            w: vec![0.0; obs_dim * act_dim],
            b: vec![0.0; act_dim],
        }
    }

    /// Checks that the shapes agree with each other and with an env's spaces.
    pub fn check(&self, obs_dim: usize, act_dim: usize) -> Result<(), DatasetError> {
        if self.w.len() != self.obs_dim * self.act_dim || self.b.len() != self.act_dim {
            return Err(DatasetError::Policy(format!(
                "policy arrays do not match its shape: w has {}, b has {} values for {}×{}",
                self.w.len(),
                self.b.len(),
                self.act_dim,
                self.obs_dim
            )));
        }
        if self.obs_dim != obs_dim || self.act_dim != act_dim {
            return Err(DatasetError::Policy(format!(
                "policy maps {} observations to {} actions, the env has {obs_dim} and {act_dim}",
                self.obs_dim, self.act_dim
            )));
        }
        if self.w.iter().chain(&self.b).any(|x| !x.is_finite()) {
            return Err(DatasetError::Policy(
                "policy has non-finite parameters".into(),
            ));
        }
        Ok(())
    }

    /// The mean action for one observation, written into `out` (length `act_dim`).
    #[inline]
    pub fn mean_into(&self, obs: &[f32], out: &mut [f32]) {
        for (j, o) in out.iter_mut().enumerate() {
            let row = &self.w[j * self.obs_dim..(j + 1) * self.obs_dim];
            let mut acc = self.b[j];
            for (w, &s) in row.iter().zip(obs) {
                acc += w * s as f64;
            }
            *o = acc as f32;
        }
    }

    /// `(1 - α) self + α other`: the paper's mixture of θ_opt and θ_0 (section 4.1).
    pub fn mix(&self, other: &LinearPolicy, alpha: f64) -> LinearPolicy {
        let lerp = |a: &[f64], b: &[f64]| -> Vec<f64> {
            a.iter()
                .zip(b)
                .map(|(x, y)| (1.0 - alpha) * x + alpha * y)
                .collect()
        };
        LinearPolicy {
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            w: lerp(&self.w, &other.w),
            b: lerp(&self.b, &other.b),
        }
    }

    /// SHA-256 of the parameters (little-endian f64 bytes of shape, w, b), hex.
    pub fn hash(&self) -> String {
        let mut h = Sha256::new();
        h.update((self.obs_dim as u64).to_le_bytes());
        h.update((self.act_dim as u64).to_le_bytes());
        for x in self.w.iter().chain(&self.b) {
            h.update(x.to_le_bytes());
        }
        crate::hex(&h.finalize())
    }
}

/// Evaluated return of a policy: mean ± std over episodes of the mean action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub episodes: usize,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub mean_length: f64,
    /// How actions were chosen ("mean action").
    pub actions: String,
    pub seed: u64,
}

/// A shipped expert: θ_opt, the untrained θ_0 the behavior mixture uses, and how it was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertFile {
    pub env_id: String,
    /// The well-trained policy θ_opt (the best checkpoint of training).
    pub theta_opt: LinearPolicy,
    /// The policy at the beginning of training, θ_0 (section 4.1).
    pub theta_0: LinearPolicy,
    /// The exact command that made this file.
    pub command: String,
    pub seed: u64,
    /// Method and its settings, free-form.
    pub training: serde_json::Value,
    pub evaluation: Evaluation,
    pub anneal_version: String,
}

impl ExpertFile {
    pub fn load(path: &Path) -> Result<ExpertFile, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        let f: ExpertFile = serde_json::from_str(&text).map_err(|e| {
            DatasetError::Policy(format!("{} is not an expert file: {e}", path.display()))
        })?;
        let (o, a) = (f.theta_opt.obs_dim, f.theta_opt.act_dim);
        f.theta_opt.check(o, a)?;
        f.theta_0.check(o, a)?;
        Ok(f)
    }

    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        let text = serde_json::to_string_pretty(self).expect("expert files serialise");
        crate::atomic_write(path, text.as_bytes())
    }
}
