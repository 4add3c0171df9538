//! Collection through the real bridge: exact replay of a Hopper dataset, and termination /
//! truncation stored right at episode ends.

use crate::util::repo;
use anneal_datasets::collect::{collect, CollectConfig};
use anneal_datasets::policy::{Evaluation, ExpertFile, LinearPolicy};
use anneal_datasets::Dataset;
use sim_bridge::{PoolConfig, VecEnv};
use std::process::Command;

fn cfg(alpha: f64, samples: usize, seed: u64) -> CollectConfig {
    CollectConfig {
        alpha,
        samples,
        seed,
        action_variance: 0.5,
        command: "cargo test".into(),
    }
}

fn zero_expert(env_id: &str, obs: usize, act: usize) -> ExpertFile {
    ExpertFile {
        env_id: env_id.into(),
        theta_opt: LinearPolicy::zeros(obs, act),
        theta_0: LinearPolicy::zeros(obs, act),
        command: "test".into(),
        seed: 0,
        training: serde_json::Value::Null,
        evaluation: Evaluation {
            episodes: 0,
            mean: 0.0,
            std: 0.0,
            min: 0.0,
            max: 0.0,
            mean_length: 0.0,
            actions: "mean action".into(),
            seed: 0,
        },
        anneal_version: "test".into(),
    }
}

#[test]
fn a_collected_hopper_dataset_replays_exactly() {
    let expert = ExpertFile::load(&repo().join("assets/experts/Hopper-v5.json")).unwrap();
    let mut pool = VecEnv::start(PoolConfig::new("Hopper-v5").envs_per_worker(3).seed(5)).unwrap();
    let ds = collect(&cfg(0.6, 3000, 5), &expert, &mut pool, |_| {}).unwrap();
    drop(pool);
    assert_eq!(ds.len(), 3000);
    let dir = crate::util::tempdir().unwrap();
    let path = dir.path().join("hopper.anneal");
    ds.save(&path).unwrap();
    let ds = Dataset::load(&path).unwrap();

    // β's recorded mean is the mixture's mean at the stored state.
    let beta = expert.theta_opt.mix(&expert.theta_0, 0.6);
    let mut m = [0.0f32; 3];
    for i in [0, 17, 2999] {
        beta.mean_into(&ds.obs[i * 11..(i + 1) * 11], &mut m);
        assert_eq!(
            &m[..],
            &ds.behavior_mean.as_ref().unwrap()[i * 3..i * 3 + 3]
        );
    }
    let complete: Vec<_> = ds.episodes.iter().filter(|e| e.complete).take(4).collect();
    assert!(complete.len() >= 2, "the test needs complete episodes");
    for ep in complete {
        let (s, n) = (ep.start as usize, ep.len as usize);
        let acts: Vec<u8> = ds.actions[s * 3..(s + n) * 3]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let (a_path, o_path) = (dir.path().join("a.bin"), dir.path().join("o.bin"));
        std::fs::write(&a_path, &acts).unwrap();
        let st = Command::new(sim_bridge::default_python())
            .args([
                "-m",
                "anneal_sim.replay",
                "--env",
                "Hopper-v5",
                "--seed",
                &ep.seed.unwrap().to_string(),
            ])
            .arg("--actions")
            .arg(&a_path)
            .arg("--out")
            .arg(&o_path)
            .status()
            .unwrap();
        assert!(st.success());
        let raw = std::fs::read(&o_path).unwrap();
        let f32s = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        };
        assert_eq!(
            f32s(&raw[..44]),
            &ds.obs[s * 11..(s + 1) * 11],
            "episode {} first obs",
            ep.id
        );
        let mut at = 44;
        for t in 0..n {
            let obs = f32s(&raw[at..at + 44]);
            let r = f64::from_le_bytes(raw[at + 44..at + 52].try_into().unwrap());
            let (term, trunc) = (raw[at + 52] == 1, raw[at + 53] == 1);
            at += 54;
            let i = s + t;
            assert_eq!(
                obs,
                &ds.next_obs[i * 11..(i + 1) * 11],
                "episode {} step {t}: next obs",
                ep.id
            );
            assert_eq!(r, ds.rewards[i], "episode {} step {t}: reward", ep.id);
            assert_eq!(
                (term, trunc),
                (ds.terminated[i], ds.truncated[i]),
                "episode {} step {t}",
                ep.id
            );
            if t + 1 < n {
                assert!(!term && !trunc);
                assert_eq!(
                    &ds.obs[(i + 1) * 11..(i + 2) * 11],
                    &ds.next_obs[i * 11..(i + 1) * 11]
                );
            } else {
                assert!(term || trunc, "a complete episode ends with a flag");
                at += 44; // the replay's reset observation
            }
        }
    }
}

fn counting(term_len: u32, trunc_len: u32) -> Dataset {
    let mut pc = PoolConfig::new("anneal/Counting-v0").envs_per_worker(2);
    pc.env_kwargs = Some(format!(
        r#"{{"term_len": {term_len}, "trunc_len": {trunc_len}}}"#
    ));
    let mut pool = VecEnv::start(pc).unwrap();
    collect(
        &cfg(0.0, 60, 1),
        &zero_expert("anneal/Counting-v0", 4, 1),
        &mut pool,
        |_| {},
    )
    .unwrap()
}

#[test]
fn terminations_and_truncations_are_stored_at_episode_ends() {
    for (term_len, trunc_len, terminates) in [(3, 5, true), (9, 4, false)] {
        let ds = counting(term_len, trunc_len);
        let len = if terminates { term_len } else { trunc_len };
        let complete: Vec<_> = ds.episodes.iter().filter(|e| e.complete).collect();
        assert!(complete.len() >= 10);
        for ep in complete {
            assert_eq!(ep.len, len, "episode {}", ep.id);
            let last = (ep.start + ep.len as u64 - 1) as usize;
            assert_eq!(ds.terminated[last], terminates, "episode {}", ep.id);
            assert_eq!(ds.truncated[last], !terminates, "episode {}", ep.id);
            // The true final observation: step counter at the end, not a reset observation.
            assert_eq!(ds.next_obs[last * 4 + 2], len as f32, "episode {}", ep.id);
            assert_eq!(
                ds.obs[ep.start as usize * 4 + 2],
                0.0,
                "episode {} starts at t = 0",
                ep.id
            );
            // The env reports its seed as f32: compare to f32 precision.
            let (got, want) = (
                ds.obs[ep.start as usize * 4] as f64,
                ep.seed.unwrap() as f64,
            );
            assert!(
                (got - want).abs() <= want * 1e-6,
                "episode {} reset with its own seed",
                ep.id
            );
            for i in ep.start as usize..last {
                assert!(!ds.terminated[i] && !ds.truncated[i]);
            }
        }
        assert_eq!(ds.len(), 60);
        let cut: Vec<_> = ds.episodes.iter().filter(|e| !e.complete).collect();
        for ep in cut {
            let last = (ep.start + ep.len as u64 - 1) as usize;
            assert!(
                !ds.terminated[last] && ds.truncated[last],
                "a cut episode ends truncated, episode {}",
                ep.id
            );
        }
    }
}

#[test]
fn the_eval_peers_episode_seeds_are_anneals_to_the_bit() {
    // `anneal bench eval`'s plain-loop peer runs anneal's episodes only if its Python copy of
    // `episode_seed` agrees with the Rust one.
    let pairs: [(u64, u64); 5] = [
        (0, 0),
        (0, 99),
        (7, 3),
        (0x0005_EED0_FAC7, 12),
        (u64::MAX >> 1, 5),
    ];
    let args: Vec<String> = pairs.iter().map(|(s, k)| format!("({s},{k})")).collect();
    let code = format!(
        "from anneal_sim.bench_peers import episode_seed\nfor s, k in [{}]: print(episode_seed(s, k))",
        args.join(",")
    );
    let out = Command::new(sim_bridge::default_python())
        .args(["-c", &code])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Vec<u64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| l.trim().parse().unwrap())
        .collect();
    let want: Vec<u64> = pairs
        .iter()
        .map(|&(s, k)| anneal_datasets::collect::episode_seed(s, k))
        .collect();
    assert_eq!(got, want);
}
