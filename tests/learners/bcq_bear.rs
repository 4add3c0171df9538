//! BCQ (C.2.1) and BEAR (C.2.2): their pieces against hand computations (the perturbation's
//! bounds, the soft clipped target, the MMD, the VAE's loss), BEAR's Lagrange multiplier's
//! direction, BCQ's policy read back from a checkpoint, the fused engine's critics against
//! burn's autodiff, and learning on the small continuous task with a known optimum a policy
//! clearly better than the data's.

use crate::util::learners as common;

use anneal_learners::algorithm::Algorithm;
use anneal_learners::bcq::Bcq;
use anneal_learners::bcq::{perturb, perturbation, soft_clipped_max, BcqPolicy};
use anneal_learners::bear::mmd;
use anneal_learners::bear::Bear;
use anneal_learners::checkpoint::{self, Kind, LoopState, Manifest};
use anneal_learners::models::{Mlp, Vae};
use anneal_learners::monitor::VarianceMonitor;
use anneal_learners::parts::Ctx;
use anneal_learners::{Algo, MmdKernel, TrainConfig};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use std::time::Instant;

fn dev() -> Device {
    Device::flex()
}
fn t2(v: &[f32], s: [usize; 2]) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &dev())
}
fn t3(v: &[f32], s: [usize; 3]) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &dev())
}
fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

/// The small networks of the learning tests.
fn small(algo: Algo) -> TrainConfig {
    let mut cfg = TrainConfig {
        algo,
        action_bound: 2.0,
        critic_hidden: vec![32, 32],
        gamma: 0.9,
        bc_updates: 10,
        var_window: 10,
        ..TrainConfig::default()
    };
    cfg.bcq.vae_hidden = vec![32, 32];
    cfg.bear.vae_hidden = vec![32, 32];
    cfg.bcq.perturb_hidden = vec![32, 32];
    cfg
}

#[test]
fn bcq_perturbation_stays_within_its_bounds() {
    let (od, ad, rows) = (3, 2, 500);
    let (phi, bound) = (0.3, 2.0);
    let model = Mlp::init(&[od + ad, 16, 16, ad], 7, &dev());
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    // Large states saturate the tanh, so the bound Φ·b itself is reached.
    let s: Vec<f32> = (0..rows * od)
        .map(|_| {
            let e: f32 = StandardNormal.sample(&mut rng);
            30.0 * e
        })
        .collect();
    let a: Vec<f32> = (0..rows * ad)
        .map(|_| rng.random_range(-bound as f32..bound as f32))
        .collect();
    let xi = vec_of(perturbation(
        &model,
        t2(&s, [rows, od]),
        t2(&a, [rows, ad]),
        phi,
        bound,
    ));
    let out = vec_of(perturb(
        &model,
        t2(&s, [rows, od]),
        t2(&a, [rows, ad]),
        phi,
        bound,
    ));
    let lim = (phi * bound) as f32 + 1e-6;
    let max_xi = xi.iter().fold(0f32, |m, x| m.max(x.abs()));
    assert!(max_xi <= lim, "|ξ| = {max_xi} > Φ·b");
    assert!(
        max_xi > 0.99 * (phi * bound) as f32,
        "|ξ| reaches only {max_xi}"
    );
    for i in 0..rows * ad {
        assert!(
            out[i].abs() <= bound as f32 + 1e-6,
            "action {} out of bounds",
            out[i]
        );
        assert!(
            (out[i] - a[i]).abs() <= lim,
            "moved {} by more than Φ·b",
            a[i]
        );
        let clamped = (a[i] + xi[i]).clamp(-bound as f32, bound as f32);
        assert!((out[i] - clamped).abs() < 1e-6);
    }
}

#[test]
fn soft_clipped_target_matches_a_hand_computation() {
    // K = 3 critics, B = 2 states, N = 3 samples: column i·N + j.
    let q = [
        1.0f32, 4.0, -2.0, 0.5, 0.0, 3.0, // k0
        2.0, 1.0, 0.0, -1.0, 2.0, 2.5, // k1
        0.0, 5.0, 1.0, 0.5, -3.0, 1.0, // k2
    ];
    let lambda = 0.75;
    let got = vec_of(soft_clipped_max(t2(&q, [3, 6]), lambda, 3));
    for i in 0..2 {
        let hand = (0..3)
            .map(|j| {
                let col: Vec<f64> = (0..3).map(|k| q[k * 6 + i * 3 + j] as f64).collect();
                let (mn, mx) = col
                    .iter()
                    .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
                lambda * mn + (1.0 - lambda) * mx
            })
            .fold(f64::MIN, f64::max);
        assert!(
            (got[i] as f64 - hand).abs() < 1e-6,
            "state {i}: {} vs {hand}",
            got[i]
        );
    }
    // State 0: samples (min, max) = (0, 2), (1, 5), (−2, 1) → 0.5, 2.0, −1.25 → 2.0.
    assert!((got[0] - 2.0).abs() < 1e-6);
}

#[test]
#[allow(clippy::needless_range_loop)]
fn mmd_matches_a_hand_computation() {
    // B = 2 states, 3 samples of each set, A = 2.
    let x = [
        0.1f32, -0.4, 0.7, 0.2, -0.3, 0.0, // state 0
        1.0, 1.5, 0.8, 1.1, 1.2, 0.9, // state 1
    ];
    let y = [
        0.5f32, 0.5, -0.2, 0.1, 0.0, -0.6, //
        -1.0, 0.3, 0.4, 0.0, 0.2, 2.0,
    ];
    let sigma = 0.7;
    for kernel in [MmdKernel::Laplacian, MmdKernel::Gaussian] {
        let k = |p: &[f32], q: &[f32]| -> f64 {
            let d: f64 = (0..2)
                .map(|i| {
                    let t = (p[i] - q[i]) as f64;
                    match kernel {
                        MmdKernel::Laplacian => t.abs(),
                        MmdKernel::Gaussian => t * t,
                    }
                })
                .sum();
            (-d / (2.0 * sigma)).exp()
        };
        let mean_k = |a: &[f32], b: &[f32], s: usize| -> f64 {
            let mut t = 0.0;
            for j in 0..3 {
                for jj in 0..3 {
                    let o1 = s * 6 + j * 2;
                    let o2 = s * 6 + jj * 2;
                    t += k(&a[o1..o1 + 2], &b[o2..o2 + 2]);
                }
            }
            t / 9.0
        };
        let got = vec_of(mmd(t3(&x, [2, 3, 2]), t3(&y, [2, 3, 2]), kernel, sigma));
        for s in 0..2 {
            let hand =
                (mean_k(&x, &x, s) + mean_k(&y, &y, s) - 2.0 * mean_k(&x, &y, s) + 1e-6).sqrt();
            assert!(
                (got[s] as f64 - hand).abs() < 1e-5,
                "{kernel:?} state {s}: {} vs {hand}",
                got[s]
            );
        }
        // Identical sample sets: k_xx + k_yy − 2 k_xy = 0, the distance is sqrt(1e−6).
        let same = vec_of(mmd(t3(&x, [2, 3, 2]), t3(&x, [2, 3, 2]), kernel, sigma));
        for v in same {
            assert!(
                (v as f64 - 1e-3).abs() < 1e-4,
                "{kernel:?}: mmd(x, x) = {v}"
            );
        }
    }
}

#[test]
fn vae_loss_matches_a_hand_computation() {
    // One layer each way (no hidden layer): S = 1, A = 1, latent 2, B = 2.
    let cfg = TrainConfig {
        action_bound: 1.5,
        ..TrainConfig::default()
    };
    let vae = Vae::init(&[], cfg.action_bound, 1, 1, 5, &dev());
    let (s, a, eps) = ([0.3f32, -0.8], [0.5f32, -1.0], [0.2f32, -1.1, 0.7, 0.4]);
    let got = vec_of(vae.loss(t2(&s, [2, 1]), t2(&a, [2, 1]), t2(&eps, [2, 2])))[0] as f64;
    let ew = vec_of(vae.encoder.layers[0].w.val()); // [2, 4]
    let eb = vec_of(vae.encoder.layers[0].b.val());
    let dw = vec_of(vae.decoder.layers[0].w.val()); // [3, 1]
    let db = vec_of(vae.decoder.layers[0].b.val());
    let (mut recon, mut kl) = (0.0f64, 0.0f64);
    for i in 0..2 {
        let inp = [s[i] as f64, a[i] as f64];
        let h: Vec<f64> = (0..4)
            .map(|o| eb[o] as f64 + (0..2).map(|r| inp[r] * ew[r * 4 + o] as f64).sum::<f64>())
            .collect();
        let (mu, ls) = (
            [h[0], h[1]],
            [h[2].clamp(-4.0, 15.0), h[3].clamp(-4.0, 15.0)],
        );
        let z = [
            mu[0] + ls[0].exp() * eps[i * 2] as f64,
            mu[1] + ls[1].exp() * eps[i * 2 + 1] as f64,
        ];
        let dec_in = [s[i] as f64, z[0], z[1]];
        let pre = db[0] as f64 + (0..3).map(|r| dec_in[r] * dw[r] as f64).sum::<f64>();
        let out = 1.5 * pre.tanh();
        recon += (out - a[i] as f64).powi(2) / 2.0;
        for l in 0..2 {
            kl += (1.0 + 2.0 * ls[l] - mu[l] * mu[l] - (2.0 * ls[l]).exp()) / 4.0;
        }
    }
    let hand = recon + 0.5 * (-0.5 * kl);
    assert!((got - hand).abs() < 1e-5, "{got} vs {hand}");
}

#[test]
fn bear_lagrange_multiplier_rises_above_the_threshold_and_falls_below() {
    for (eps, rises) in [(1e-4, true), (10.0, false)] {
        let mut toy = common::Toy::new(2_000, 9);
        let mut cfg = small(Algo::Bear);
        cfg.bear.epsilon = eps;
        cfg.bear.warmup = 5;
        let mut l = Bear::new(Ctx::new(&cfg, common::OBS, common::ACT, &dev()), 1, true);
        toy.train(&mut l, 20, 1);
        let la = l.log_alpha.adam.value;
        assert!(
            if rises { la > 0.0 } else { la < 0.0 },
            "ε = {eps}: log α = {la}"
        );
    }
}

fn manifest(cfg: &TrainConfig, update: u64) -> (Manifest, LoopState) {
    (
        Manifest {
            update,
            kind: Kind::Periodic,
            algo: Algo::Bcq.to_string(),
            tau_trained: None,
            tau_next: None,
            var_ratio: None,
            config_hash: cfg.hash(),
            seed: 1,
            resumable: true,
        },
        LoopState {
            update,
            monitor: VarianceMonitor::new(10, 1.5),
            gate: None,
        },
    )
}

#[test]
fn bcq_policy_from_a_checkpoint_acts_as_the_learner_and_per_state() {
    let mut toy = common::Toy::new(2_000, 4);
    let mut cfg = small(Algo::Bcq);
    cfg.bcq.phi = 0.5;
    let mut l = Bcq::new(Ctx::new(&cfg, common::OBS, common::ACT, &dev()), 2, true);
    let root = crate::util::tempdir().unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let rows = 50;
    let obs: Vec<f32> = (0..rows * common::OBS)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let act = |p: &BcqPolicy, obs: &[f32]| {
        let mut out = vec![0f32; obs.len() / common::OBS * common::ACT];
        p.act(obs, obs.len() / common::OBS, &mut out);
        out
    };

    toy.train(&mut l, 5, 1);
    let live5 = act(&BcqPolicy::from_learner(&l), &obs);
    let (m, st) = manifest(&cfg, 5);
    let dir5 = checkpoint::save(root.path(), &l, &m, &st).unwrap();
    toy.train(&mut l, 5, 2);
    let live10 = act(&BcqPolicy::from_learner(&l), &obs);
    let (m, st) = manifest(&cfg, 10);
    let dir10 = checkpoint::save(root.path(), &l, &m, &st).unwrap();
    // The older checkpoint loses its training state but keeps what BCQ acts with.
    checkpoint::prune(root.path(), l.acting_files()).unwrap();

    for (dir, live) in [(&dir5, &live5), (&dir10, &live10)] {
        let loaded = BcqPolicy::load(dir, &cfg, common::OBS, common::ACT).unwrap();
        let got = act(&loaded, &obs);
        for (g, w) in got.iter().zip(live.iter()) {
            assert!((g - w).abs() < 1e-6, "{}: {g} vs {w}", dir.display());
        }
    }
    assert!(live5 != live10, "the policy did not change in 5 updates");
    assert!(live10.iter().all(|a| a.abs() <= 2.0));

    // A function of the state alone: the same action for a row asked alone, or again.
    let p = BcqPolicy::from_learner(&l);
    for r in [0, 17, 49] {
        let one = act(&p, &obs[r * common::OBS..(r + 1) * common::OBS]);
        for d in 0..common::ACT {
            assert!((one[d] - live10[r * common::ACT + d]).abs() < 1e-5);
        }
    }
    assert_eq!(act(&p, &obs), live10);
    // A directory without BCQ's files is refused.
    let empty = crate::util::tempdir().unwrap();
    assert!(BcqPolicy::load(empty.path(), &cfg, common::OBS, common::ACT).is_err());
}

#[test]
fn bcq_learns_a_policy_clearly_better_than_the_data_on_a_known_task() {
    let mut toy = common::Toy::new(20_000, 5);
    // Φ = 0.3 (the top of C.2.1's grid): BCQ moves each decoded action (the data's
    // a ≈ −0.3 s ± 0.5) by at most Φ·b = 0.6, where the optimum is a = −3 s. Perturbing the
    // data's mean action toward −3 s within ±Φ·b returns about −0.25 here (Φ = 0.1: −0.62,
    // 0.5: −0.11; the data −3.6, β's mean −1.28), so Φ = 0.3 leaves room to fail and to pass.
    let mut cfg = TrainConfig {
        total_updates: 1500,
        ..small(Algo::Bcq)
    };
    cfg.bcq.phi = 0.3;
    let mut l = Bcq::new(Ctx::new(&cfg, common::OBS, common::ACT, &dev()), 3, true);
    let t = Instant::now();
    toy.train(&mut l, cfg.total_updates, 3);
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "BCQ: {} updates in {secs:.1} s ({:.0} updates/s)",
        cfg.total_updates,
        cfg.total_updates as f64 / secs
    );
    let p = BcqPolicy::from_learner(&l);
    let starts = toy.starts();
    let learned = common::rollout(
        |s| {
            let mut a = [0f32; 2];
            p.act(s, 1, &mut a);
            a
        },
        &starts,
    );
    common::assert_clearly_better("BCQ", learned, &toy, &starts);
}

#[test]
fn bear_learns_a_policy_clearly_better_than_the_data_on_a_known_task() {
    let mut toy = common::Toy::new(20_000, 5);
    let mut cfg = TrainConfig {
        total_updates: 1500,
        ..small(Algo::Bear)
    };
    cfg.bear.warmup = 200;
    let mut l = Bear::new(Ctx::new(&cfg, common::OBS, common::ACT, &dev()), 3, true);
    let t = Instant::now();
    toy.train(&mut l, cfg.total_updates, 3);
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "BEAR: {} updates in {secs:.1} s ({:.0} updates/s), log α = {:.3}",
        cfg.total_updates,
        cfg.total_updates as f64 / secs,
        l.log_alpha.adam.value
    );
    let p = l.actor().unwrap();
    let starts = toy.starts();
    let learned = common::rollout(
        |s| {
            let m = p.mean(s);
            [m[0], m[1]]
        },
        &starts,
    );
    eprintln!("W = {:?}", p.linear().map(|l| l.w));
    common::assert_clearly_better("BEAR", learned, &toy, &starts);
}

#[test]
fn the_fused_engine_equals_burn_autodiff_for_bcq() {
    // BCQ with its critics on burn's autodiff and on the fused engine: the soft clipped
    // target over N perturbed samples, the TD step, ξ_φ's step through Q_1 and the figures at
    // the chosen candidates agree update by update, and a saved fused learner resumes bit for
    // bit.
    let mut cfg = small(Algo::Bcq);
    cfg.critic_hidden = vec![24, 12];
    cfg.batch_size = 16;
    cfg.var_window = 5;
    cfg.bcq.samples = 4;
    common::assert_engines_agree(&cfg, 5, 2, 16, 9, "BCQ");
}

#[test]
fn the_fused_engine_equals_burn_autodiff_for_bear() {
    // BEAR with its critics on burn's autodiff and on the fused engine, across the end of the
    // warm-up (the actor on the MMD alone, then on min_k mean_j Q_k too): the target, the TD
    // step, the value term's gradient and log α agree update by update, and a saved fused
    // learner resumes bit for bit.
    let mut cfg = small(Algo::Bear);
    cfg.critic_hidden = vec![24, 12];
    cfg.batch_size = 16;
    cfg.var_window = 5;
    cfg.bear.samples = 4;
    cfg.bear.mmd_samples = 3;
    cfg.bear.warmup = 6;
    let fused = common::assert_engines_agree(&cfg, 5, 2, 16, 9, "BEAR");
    let s = fused.content().scalars;
    assert!(
        s.iter().any(|(n, _)| *n == "bear_log_alpha"),
        "log α is compared: {s:?}"
    );
}
