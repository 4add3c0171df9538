//! What an env looks like from the Rust side: observation and action spaces, time limit.

use std::fmt;

/// Element type of observations on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObsDtype {
    /// 32-bit floats (MuJoCo and other vector observations; f64 envs are sent as f32).
    F32,
    /// Bytes (Atari frames).
    U8,
}

/// A Box observation space, flattened in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct ObsSpace {
    pub dtype: ObsDtype,
    pub shape: Vec<usize>,
    pub low: Vec<f64>,
    pub high: Vec<f64>,
}

impl ObsSpace {
    /// Number of scalars in one observation.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The action space of an env.
#[derive(Debug, Clone, PartialEq)]
pub enum ActionSpace {
    /// Continuous actions, sent as f32, flattened in C order.
    Box {
        shape: Vec<usize>,
        low: Vec<f64>,
        high: Vec<f64>,
    },
    /// `n` discrete actions numbered `start .. start + n`.
    Discrete { n: i64, start: i64 },
}

impl ActionSpace {
    /// Scalars per env in a STEP request: the Box size, or 1 for Discrete.
    pub fn len(&self) -> usize {
        match self {
            ActionSpace::Box { shape, .. } => shape.iter().product(),
            ActionSpace::Discrete { .. } => 1,
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn is_discrete(&self) -> bool {
        matches!(self, ActionSpace::Discrete { .. })
    }
}

/// Everything the sidecar reports about its envs (PROTOCOL.md, "SPEC reply").
#[derive(Debug, Clone, PartialEq)]
pub struct EnvSpec {
    pub env_id: String,
    /// Envs in the one sidecar that answered; a pool reports its total instead.
    pub num_envs: usize,
    /// The registered time limit, after which episodes are truncated.
    pub max_episode_steps: Option<u32>,
    pub obs: ObsSpace,
    pub action: ActionSpace,
    /// Informational JSON from the sidecar (package versions, reward range).
    pub info: String,
}

impl fmt::Display for EnvSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let bounds = |low: &[f64], high: &[f64]| -> String {
            let lo = low.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = high.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            format!("[{lo}, {hi}]")
        };
        writeln!(f, "env:          {}", self.env_id)?;
        writeln!(f, "envs:         {}", self.num_envs)?;
        writeln!(
            f,
            "observation:  {:?} {:?}, bounds {}",
            self.obs.dtype,
            self.obs.shape,
            bounds(&self.obs.low, &self.obs.high)
        )?;
        match &self.action {
            ActionSpace::Box { shape, low, high } => writeln!(
                f,
                "action:       Box f32 {:?}, bounds {}",
                shape,
                bounds(low, high)
            )?,
            ActionSpace::Discrete { n, start } => {
                writeln!(f, "action:       Discrete({n}), first action {start}")?
            }
        }
        match self.max_episode_steps {
            Some(t) => writeln!(f, "time limit:   {t} steps")?,
            None => writeln!(f, "time limit:   none")?,
        }
        write!(f, "sidecar info: {}", self.info)
    }
}
