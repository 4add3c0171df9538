//! The small continuous task with a known optimum that every learner's "learns a policy
//! clearly better than the data" test uses.
//!
//! s ∈ R², s' = 0.9 s + 0.3 a, r = −|s'|², episodes of 20 steps (truncated, never terminal).
//! The optimum is a = −3 s (s' = 0, return 0); the data come from a = −0.3 s + 0.5 ε.
#![allow(dead_code)]

use anneal_datasets::sample::Batch;
use anneal_learners::algorithm::Algorithm;
use anneal_learners::Backend;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

pub const OBS: usize = 2;
pub const ACT: usize = 2;

pub struct Toy {
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rew: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// The data's average episode return.
    pub data_return: f64,
    rng: rand::rngs::StdRng,
}

/// The average return of `policy` from `starts` (20 steps each).
pub fn rollout(policy: impl Fn(&[f32]) -> [f32; 2], starts: &[[f32; 2]]) -> f64 {
    let mut total = 0.0;
    for s0 in starts {
        let mut s = *s0;
        for _ in 0..20 {
            let a = policy(&s);
            let s2 = [0.9 * s[0] + 0.3 * a[0], 0.9 * s[1] + 0.3 * a[1]];
            total -= (s2[0] * s2[0] + s2[1] * s2[1]) as f64;
            s = s2;
        }
    }
    total / starts.len() as f64
}

impl Toy {
    /// `n` transitions (n / 20 episodes) of the behavior policy.
    pub fn new(n: usize, seed: u64) -> Toy {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let (mut obs, mut act, mut rew, mut next_obs) = (vec![], vec![], vec![], vec![]);
        let mut s = [0f32; 2];
        let mut data_return = 0.0;
        for i in 0..n {
            if i % 20 == 0 {
                s = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            }
            let a: Vec<f32> = (0..2)
                .map(|d| {
                    let e: f64 = StandardNormal.sample(&mut rng);
                    -0.3 * s[d] + 0.5 * e as f32
                })
                .collect();
            let s2 = [0.9 * s[0] + 0.3 * a[0], 0.9 * s[1] + 0.3 * a[1]];
            let r = -(s2[0] * s2[0] + s2[1] * s2[1]);
            data_return += r as f64;
            obs.extend(s);
            act.extend(&a);
            rew.push(r);
            next_obs.extend(s2);
            s = s2;
        }
        Toy {
            obs,
            act,
            rew,
            next_obs,
            data_return: data_return / (n / 20) as f64,
            rng,
        }
    }

    /// `updates` updates of `l` on uniformly drawn mini-batches; every loss must stay finite.
    pub fn train(&mut self, l: &mut dyn Algorithm, updates: u64, seed: u64) {
        let mut noise = l.noise();
        let (od, ad) = (OBS, ACT);
        let bs = noise.eps.len() / ad;
        let n = self.rew.len();
        let mut batch = Batch::new(bs, od, ad);
        for j in 0..updates {
            for k in 0..bs {
                let i = self.rng.random_range(0..n);
                batch.obs[k * od..(k + 1) * od].copy_from_slice(&self.obs[i * od..(i + 1) * od]);
                batch.next_obs[k * od..(k + 1) * od]
                    .copy_from_slice(&self.next_obs[i * od..(i + 1) * od]);
                batch.actions[k * ad..(k + 1) * ad]
                    .copy_from_slice(&self.act[i * ad..(i + 1) * ad]);
                batch.rewards[k] = self.rew[i];
                batch.terminal[k] = 0.0;
            }
            noise.fill(seed, j);
            let st = l.update(j, &batch, &noise);
            assert!(
                st.critic_loss.is_finite() && st.actor_loss.is_finite(),
                "update {j}: {st:?}"
            );
        }
    }

    /// 200 start states for evaluation.
    pub fn starts(&mut self) -> Vec<[f32; 2]> {
        (0..200)
            .map(|_| {
                [
                    self.rng.random_range(-1.0..1.0),
                    self.rng.random_range(-1.0..1.0),
                ]
            })
            .collect()
    }
}

/// The return of β's mean action (a = −0.3 s) from `starts`.
pub fn behavior_mean_return(starts: &[[f32; 2]]) -> f64 {
    rollout(|s| [-0.3 * s[0], -0.3 * s[1]], starts)
}

/// "Clearly better than the data": less than half the data's cost (returns are ≤ 0), and
/// better than β's mean action.
pub fn assert_clearly_better(name: &str, learned: f64, toy: &Toy, starts: &[[f32; 2]]) {
    let bm = behavior_mean_return(starts);
    eprintln!(
        "{name}: {learned:.3}, data {:.3}, β's mean {bm:.3}",
        toy.data_return
    );
    assert!(
        learned > 0.5 * toy.data_return && learned > bm,
        "{name}'s policy returns {learned:.3}; the data {:.3}, β's mean action {bm:.3}",
        toy.data_return
    );
}

/// Fills `batch` with uniform numbers in [−1, 1) (states, next states, actions, rewards) and
/// terminal flags with probability 0.2: the batches of the engine-equality tests.
pub fn random_batch(batch: &mut Batch, rng: &mut impl Rng) {
    for v in batch
        .obs
        .iter_mut()
        .chain(batch.next_obs.iter_mut())
        .chain(batch.actions.iter_mut())
    {
        *v = rng.random_range(-1.0..1.0);
    }
    for (r, t) in batch.rewards.iter_mut().zip(batch.terminal.iter_mut()) {
        *r = rng.random_range(-1.0..1.0);
        *t = if rng.random_range(0.0..1.0) < 0.2 {
            1.0
        } else {
            0.0
        };
    }
}

/// The learner of `cfg.algo` twice, its critics on burn's autodiff and on the fused engine, on
/// the same `updates` random batches: every figure, parameter and scalar agrees to 1e-4,
/// update by update. The fused learner saved at update `save_at` and loaded into one built from
/// another seed goes on bit for bit as the one that was not saved (its Adam state and scalars
/// travel). Returns the fused learner.
pub fn assert_engines_agree(
    cfg: &anneal_learners::TrainConfig,
    od: usize,
    ad: usize,
    updates: u64,
    save_at: u64,
    what: &str,
) -> Box<dyn Algorithm> {
    use anneal_learners::registry;
    let dev = burn::prelude::Device::flex();
    let algo = cfg.algo;
    cfg.validate().expect("a valid config");
    let mut burn_l = registry::build(cfg, algo, od, ad, 7, &dev, Backend::Flex);
    let mut fused_l = registry::build(cfg, algo, od, ad, 7, &dev, Backend::Fused);
    assert_eq!(
        burn_l.content().floats,
        fused_l.content().floats,
        "{what}: same start"
    );
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut batch = Batch::new(cfg.batch_size, od, ad);
    let mut noise = burn_l.noise();
    let ckpt = crate::util::tempdir().unwrap();
    let mut resumed: Option<Box<dyn Algorithm>> = None;
    for j in 0..updates {
        if j == save_at {
            fused_l.save(ckpt.path()).unwrap();
            let mut r = registry::build(cfg, algo, od, ad, 99, &dev, Backend::Fused);
            r.load(ckpt.path()).unwrap();
            resumed = Some(r);
        }
        random_batch(&mut batch, &mut rng);
        noise.fill(1, j);
        let x = burn_l.update(j, &batch, &noise);
        let y = fused_l.update(j, &batch, &noise);
        if let Some(r) = resumed.as_mut() {
            r.update(j, &batch, &noise);
        }
        for (name, u, v) in [
            ("bc_loss", x.bc_loss, y.bc_loss),
            ("critic_loss", x.critic_loss, y.critic_loss),
            ("actor_loss", x.actor_loss, y.actor_loss),
            ("q_mean", x.q_mean, y.q_mean),
            ("kl", x.kl, y.kl),
            ("var_q", x.var_q, y.var_q),
        ] {
            assert!(
                (u - v).abs() <= 1e-4 * (1.0 + u.abs()),
                "{what} update {j}: {name} {u} (burn) vs {v} (fused)"
            );
        }
        let (p, q) = (burn_l.content(), fused_l.content());
        let worst = p
            .floats
            .iter()
            .zip(&q.floats)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-4,
            "{what} update {j}: parameters differ by up to {worst}"
        );
        for ((name, u), (_, v)) in p.scalars.iter().zip(&q.scalars) {
            assert!(
                (u - v).abs() < 1e-4,
                "{what} update {j}: {name} {u} (burn) vs {v} (fused)"
            );
        }
    }
    let (r, f) = (resumed.expect("saved").content(), fused_l.content());
    assert!(
        r.floats == f.floats,
        "{what}: the resumed learner's networks differ"
    );
    assert_eq!(
        r.scalars, f.scalars,
        "{what}: the resumed learner's scalars"
    );
    fused_l
}
