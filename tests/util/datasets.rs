//! Shared test data.
#![allow(dead_code)]

use anneal_datasets::format::{Dataset, EpisodeInfo, Metadata};

/// A small synthetic dataset: `eps` episodes of lengths 3, 4, 5, ...
pub fn synthetic(eps: usize) -> Dataset {
    let (od, ad) = (3, 2);
    let mut ds = Dataset {
        meta: Metadata {
            env_id: "Synthetic-v0".into(),
            obs_shape: vec![od],
            act_shape: vec![ad],
            act_low: vec![-1.0; ad],
            act_high: vec![1.0; ad],
            max_episode_steps: Some(5),
            source: "test".into(),
            command: "cargo test".into(),
            alpha: Some(0.6),
            seed: Some(3),
            policy_hashes: vec![("theta_opt".into(), "abc".into())],
            behavior_std: Some(0.5f64.sqrt()),
            anneal_version: "test".into(),
            created_unix: 1,
            extra: vec![],
        },
        obs_dim: od,
        act_dim: ad,
        obs: vec![],
        actions: vec![],
        rewards: vec![],
        next_obs: vec![],
        terminated: vec![],
        truncated: vec![],
        episode: vec![],
        step: vec![],
        behavior_mean: Some(vec![]),
        behavior_log_std: Some(vec![]),
        episodes: vec![],
    };
    for e in 0..eps {
        let len = 3 + e;
        let start = ds.len() as u64;
        for t in 0..len {
            let x = (e * 100 + t) as f32;
            ds.obs.extend([x, x + 0.5, -x]);
            ds.next_obs.extend([x + 1.0, x + 1.5, -x - 1.0]);
            ds.actions.extend([0.1 * x, -0.2]);
            ds.rewards.push(t as f64 + 0.25);
            ds.terminated.push(t + 1 == len && e % 2 == 0);
            ds.truncated.push(t + 1 == len && e % 2 == 1);
            ds.episode.push(e as u32);
            ds.step.push(t as u32);
            ds.behavior_mean.as_mut().unwrap().extend([0.0, 1.0]);
            ds.behavior_log_std.as_mut().unwrap().extend([-0.35, -0.35]);
        }
        ds.episodes.push(EpisodeInfo {
            id: e as u32,
            start,
            len: len as u32,
            ret: (0..len).map(|t| t as f64 + 0.25).sum(),
            seed: Some(e as u64),
            complete: true,
        });
    }
    ds
}
