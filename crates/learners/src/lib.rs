//! # anneal-learners
//!
//! The learners, in burn: the continuation method (Algorithm 1 of the paper: soft policy
//! iteration with a KL penalty toward a learned behavior policy whose weight τ is relaxed step
//! by step, an ensemble of critics and the variance stopping rule of section 3.3), its
//! baselines "Constant" (fixed τ) and behavior cloning, and the other baselines of Table 1.
//!
//! Map: [`algorithm`] (the [`algorithm::Algorithm`] trait every learner implements),
//! [`continuation`] (Algorithm 1, once, for Ours, Constant and BC), one module per baseline
//! ([`cql`], [`bcq`], [`bear`], [`crr`], [`abm`], [`brac`]), [`registry`] (the one place that
//! maps an [`Algo`] to its struct), [`parts`] (what they are built from: a network with its
//! Adam, the burn critics, the policy side of an update), [`config`] (the one config struct,
//! the paper's defaults), [`gaussian`] (log-prob, closed-form KL), [`models`] (policy,
//! critic ensemble, MLP, VAE), [`fused`] (the critics' fused CPU engine), [`monitor`] (τ
//! schedule, var(Q^π) moving average, stopping rule), [`checkpoint`] (atomic checkpoints with
//! a JSON manifest), [`run`] (the training loop, `metrics.csv`, resume, forks), [`discrete`]
//! (the Atari learners).
//!
//! The backend is not chosen here: callers pass a [`burn::prelude::Device`] (see [`Backend`],
//! which the CLI resolves once).
//!
//! Not for: environments, data collection or evaluation rollouts (`anneal-datasets`,
//! `anneal-evaluators`), or drawing figures.

pub mod abm;
pub mod algorithm;
pub mod bcq;
pub mod bear;
pub mod brac;
pub mod checkpoint;
pub mod config;
pub mod continuation;
pub mod cql;
pub mod crr;
pub mod discrete;
pub mod fused;
pub mod gaussian;
pub mod models;
pub mod monitor;
pub mod parts;
pub mod pinned;
pub mod registry;
pub mod run;
pub mod training;

pub use config::{Algo, BcObjective, BracVariant, CqlVariant, MmdKernel, PolicyKind, TrainConfig};

use std::path::{Path, PathBuf};

/// The compute backends a caller can pick. Resolved to a device once, at the edge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// The CPU default: burn-flex for the policies, the critics on the fused engine
    /// (`fused`: the same math as burn's autodiff, hand-written sgemm passes) for the
    /// algorithms it serves (the continuation family and CQL, `registry::has_fused_critics`;
    /// the other baselines run on burn-flex); see `anneal bench train`.
    Fused,
    /// `fused` with the engine's sgemm pinned (`crate::pinned`): each element one FMA chain
    /// in a fixed order, so training on one dataset gives the same bits on every x86-64 CPU
    /// with AVX2 and FMA, at some cost in speed (`anneal bench train`; FORMAT.md says what
    /// else must match).
    FusedPinned,
    /// burn-flex, pure-Rust CPU, everything through burn's autodiff (faster than NdArray here).
    Flex,
    /// burn-ndarray, pure-Rust CPU (deprecated upstream; kept to measure against Flex).
    NdArray,
    /// burn-wgpu (feature `wgpu`).
    Wgpu,
    /// burn-cuda (feature `cuda`).
    Cuda,
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fused" => Ok(Backend::Fused),
            "fused-pinned" => Ok(Backend::FusedPinned),
            "flex" => Ok(Backend::Flex),
            "ndarray" => Ok(Backend::NdArray),
            "wgpu" => Ok(Backend::Wgpu),
            "cuda" => Ok(Backend::Cuda),
            o => Err(format!(
                "unknown backend {o:?}: expected fused, fused-pinned, flex, ndarray, wgpu or cuda"
            )),
        }
    }
}

impl Backend {
    /// The name `--backend` takes.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Fused => "fused",
            Backend::FusedPinned => "fused-pinned",
            Backend::Flex => "flex",
            Backend::NdArray => "ndarray",
            Backend::Wgpu => "wgpu",
            Backend::Cuda => "cuda",
        }
    }

    /// Whether the critics run on the fused CPU engine.
    pub fn fused(self) -> bool {
        matches!(self, Backend::Fused | Backend::FusedPinned)
    }

    /// The fused engine's sgemm on this backend.
    pub fn kernels(self) -> crate::fused::Kernels {
        match self {
            Backend::FusedPinned => crate::fused::Kernels::pinned(),
            _ => crate::fused::Kernels::Gemm,
        }
    }

    /// The plain (non-autodiff) device of this backend.
    pub fn device(self) -> Result<burn::prelude::Device, LearnerError> {
        use burn::prelude::Device;
        match self {
            Backend::FusedPinned if crate::pinned::Path::detect() == crate::pinned::Path::Scalar => {
                Err(LearnerError::Config(
                    "--backend fused-pinned needs a CPU with AVX2 and FMA (this one has neither \
                     AVX-512 nor both): its scalar path gives the same bits but is far too slow \
                     to train; use --backend fused"
                        .into(),
                ))
            }
            Backend::Fused | Backend::FusedPinned | Backend::Flex => Ok(Device::flex()),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            Backend::NdArray => Ok(Device::ndarray()),
            #[cfg(not(feature = "ndarray"))]
            Backend::NdArray => Err(LearnerError::Config(
                "this build has no ndarray backend: rebuild with `--features anneal-learners/ndarray`"
                    .into(),
            )),
            #[cfg(feature = "wgpu")]
            Backend::Wgpu => Ok(Device::wgpu(burn::prelude::DeviceKind::DefaultDevice)),
            #[cfg(not(feature = "wgpu"))]
            Backend::Wgpu => Err(LearnerError::Config(
                "this build has no wgpu backend: rebuild with `--features anneal-learners/wgpu`"
                    .into(),
            )),
            #[cfg(feature = "cuda")]
            Backend::Cuda => Ok(Device::cuda(0)),
            #[cfg(not(feature = "cuda"))]
            Backend::Cuda => Err(LearnerError::Config(
                "this build has no CUDA backend: rebuild with `--features anneal-learners/cuda`"
                    .into(),
            )),
        }
    }
}

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("configuration: {0}")]
    Config(String),
    #[error("dataset and config disagree: {0}")]
    Mismatch(String),
    #[error("data: {0}")]
    Data(String),
    #[error(
        "training diverged at update {update}: {what}; the last good checkpoint is {last_good}"
    )]
    Diverged {
        update: u64,
        what: String,
        last_good: String,
    },
    #[error("checkpoint {path}: {msg}")]
    Checkpoint { path: PathBuf, msg: String },
    #[error("run directory {path}: {msg}")]
    RunDir { path: PathBuf, msg: String },
}

impl LearnerError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        LearnerError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub(crate) fn ckpt(path: &Path, msg: impl std::fmt::Display) -> Self {
        LearnerError::Checkpoint {
            path: path.to_path_buf(),
            msg: msg.to_string(),
        }
    }
}
