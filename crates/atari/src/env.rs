//! The preprocessed Atari env served by the sidecar.
//!
//! The sidecar applies gymnasium's own `AtariPreprocessing` when the env kwargs carry
//! `"preprocess": "dqn"` (see `python-sim/anneal_sim/atari.py`): the ALE v5 env with
//! `frameskip=1` underneath, sticky actions (`repeat_action_probability` 0.25, v5's default),
//! up to 30 no-op actions at reset, 4 frames per step with the max over the last two,
//! grayscale, 84 × 84 (INTER_AREA), no life-loss termination. One u8 frame crosses the bridge
//! per env and step; the stack of 4 is rebuilt on the Rust side
//! (`anneal_datasets::frames::FrameStacker`), so datasets store each frame once.

use sim_bridge::PoolConfig;

/// A pool config for `env_id` (`ALE/Pong-v5`, ...) with the DQN preprocessing. `extra` is a
/// JSON object of further `gymnasium.make` kwargs (e.g. `{"max_episode_steps": 4000}`, counted
/// in emulator frames since it wraps the frameskip-1 env), or `None`.
pub fn pool_config(
    env_id: &str,
    workers: usize,
    envs_per_worker: usize,
    seed: u64,
    extra: Option<&serde_json::Value>,
) -> PoolConfig {
    let mut kw = serde_json::json!({ "preprocess": "dqn" });
    if let Some(serde_json::Value::Object(m)) = extra {
        for (k, v) in m {
            kw[k] = v.clone();
        }
    }
    let mut cfg = PoolConfig::new(env_id);
    cfg.workers = workers;
    cfg.envs_per_worker = envs_per_worker;
    cfg.seed = seed;
    cfg.env_kwargs = Some(kw.to_string());
    cfg
}
