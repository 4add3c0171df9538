//! CRR (C.2.4) and ABM+SVG (C.2.3): their weights and the prior's loss against hand
//! computations on tiny fixed batches, the direction of ABM's dual step on η, and learning on
//! the small continuous task with a known optimum a policy clearly better than the data's.

use crate::util::learners as common;

use anneal_learners::abm::{abm_prior_loss, abm_weights, eta_dual_step, LOG_ETA};
use anneal_learners::algorithm::Algorithm;
use anneal_learners::cql::ScalarAdam;
use anneal_learners::crr::{advantages, crr_weights};
use anneal_learners::registry;
use anneal_learners::{Algo, TrainConfig};
use burn::prelude::*;
use std::time::Instant;

fn dev() -> Device {
    Device::flex()
}
fn t1(v: &[f32]) -> Tensor<1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev())
}
fn t2(v: &[f32], s: [usize; 2]) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &dev())
}
fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn the_fused_engine_equals_burn_autodiff_for_crr() {
    // CRR with its critics on burn's autodiff and on the fused engine: the TD step, the
    // advantage's baseline at m samples of π and the weighted likelihood agree update by
    // update, and a saved fused learner resumes bit for bit.
    let cfg = TrainConfig {
        algo: Algo::Crr,
        critic_hidden: vec![24, 12],
        batch_size: 16,
        var_window: 5,
        ..TrainConfig::default()
    };
    common::assert_engines_agree(&cfg, 5, 2, 16, 9, "CRR");
}

#[test]
fn the_fused_engine_equals_burn_autodiff_for_abm() {
    // ABM with its critics on burn's autodiff and on the fused engine: the TD step, the
    // advantage's samples, the prior, SVG(0) through the critics and η's dual step agree
    // update by update, and a saved fused learner resumes bit for bit.
    let cfg = TrainConfig {
        algo: Algo::Abm,
        critic_hidden: vec![24, 12],
        batch_size: 16,
        var_window: 5,
        ..TrainConfig::default()
    };
    let fused = common::assert_engines_agree(&cfg, 5, 2, 16, 9, "ABM");
    let s = fused.content().scalars;
    assert!(s.iter().any(|(n, _)| *n == LOG_ETA), "η is compared: {s:?}");
}

#[test]
fn crr_weights_match_a_hand_computation() {
    // B = 4 states, m = 2 samples of π each.
    let q_data = [0.5f32, -1.0, 3.0, -2.0];
    let q_samples = [0.0f32, 1.0, -1.0, -2.0, 0.0, 0.0, 1.0, -1.0];
    // A = q_data − mean_j q_samples: 0, 0.5, 3, −2.
    let hand_a = [0.0f64, 0.5, 3.0, -2.0];
    let a = vec1(advantages(t1(&q_data), t2(&q_samples, [4, 2])));
    for (g, h) in a.iter().zip(hand_a) {
        assert!((*g as f64 - h).abs() < 1e-6, "A {a:?} vs {hand_a:?}");
    }
    let (beta, max_w) = (0.5, 20.0);
    let w = vec1(crr_weights(
        t1(&q_data),
        t2(&q_samples, [4, 2]),
        beta,
        max_w,
    ));
    // exp(0) = 1, exp(1) = e, exp(6) ≈ 403 → clipped to 20, exp(−4).
    let hand = [1.0f64, 1f64.exp(), 20.0, (-4f64).exp()];
    for (g, h) in w.iter().zip(hand) {
        assert!(
            (*g as f64 - h).abs() < 1e-5 * h.max(1.0),
            "w {w:?} vs {hand:?}"
        );
    }
    // A tiny temperature does not overflow: the clip holds.
    let w = vec1(crr_weights(t1(&[1000.0]), t2(&[0.0], [1, 1]), 0.01, 20.0));
    assert!((w[0] - 20.0).abs() < 1e-4, "{w:?}");
}

#[test]
fn abm_weights_and_prior_loss_match_a_hand_computation() {
    // B = 4, m = 2: A = 0.5, 0 (kept: ≥ 0), −0.5, −3.
    let q_data = [1.0f32, 0.0, -1.0, -2.0];
    let q_samples = [0.0f32, 1.0, 0.5, -0.5, -0.5, -0.5, 1.0, 1.0];
    let w = vec1(abm_weights(t1(&q_data), t2(&q_samples, [4, 2])));
    assert_eq!(w, vec![1.0, 1.0, 0.0, 0.0]);
    let lp = [-1.0f32, -2.0, -5.0, -7.0];
    let loss = vec1(abm_prior_loss(t1(&lp), t1(&w)));
    // −(−1 − 2) / 2
    assert!((loss[0] - 1.5).abs() < 1e-6, "{loss:?}");
    // None kept: the count is floored at 1, the loss is 0.
    let loss = vec1(abm_prior_loss(t1(&lp), t1(&[0.0; 4])));
    assert!(loss[0].abs() < 1e-6, "{loss:?}");
    // One kept: its own negative log-likelihood.
    let loss = vec1(abm_prior_loss(t1(&lp), t1(&[0.0, 0.0, 1.0, 0.0])));
    assert!((loss[0] - 5.0).abs() < 1e-6, "{loss:?}");
}

#[test]
fn eta_dual_step_raises_eta_above_the_trust_region_and_lowers_it_below() {
    let (eps, lr) = (0.2, 1e-2);
    let mut up = ScalarAdam::new(0.0);
    eta_dual_step(&mut up, 0.5, eps, lr, 1e-8);
    assert!(up.value > 0.0, "KL > ε must raise η: log η = {}", up.value);
    let mut down = ScalarAdam::new(0.0);
    eta_dual_step(&mut down, 0.05, eps, lr, 1e-8);
    assert!(
        down.value < 0.0,
        "KL < ε must lower η: log η = {}",
        down.value
    );
    // Kept in [−10, 10].
    let mut far = ScalarAdam::new(9.99);
    for _ in 0..10 {
        eta_dual_step(&mut far, 100.0, eps, 1.0, 1e-8);
    }
    assert!(far.value <= 10.0, "{}", far.value);
}

fn toy_cfg(algo: Algo) -> TrainConfig {
    TrainConfig {
        algo,
        critic_hidden: vec![32, 32],
        gamma: 0.9,
        batch_size: 100,
        bc_updates: 10,
        var_window: 10,
        ..TrainConfig::default()
    }
}

/// Trains `cfg` on the toy task and checks the learned mean action against the data.
fn learns(name: &str, cfg: &TrainConfig, updates: u64) -> Box<dyn Algorithm> {
    let mut toy = common::Toy::new(20_000, 5);
    let mut l = registry::build(
        cfg,
        cfg.algo,
        common::OBS,
        common::ACT,
        3,
        &dev(),
        anneal_learners::Backend::Flex,
    );
    let t = Instant::now();
    toy.train(l.as_mut(), updates, 3);
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "{name}: {updates} updates in {secs:.1} s ({:.0} updates/s)",
        updates as f64 / secs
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
    eprintln!(
        "{name}: W = {:?}, log σ = {:?}",
        p.linear().map(|l| l.w),
        p.log_std
    );
    common::assert_clearly_better(name, learned, &toy, &starts);
    l
}

#[test]
fn crr_learns_a_policy_clearly_better_than_the_data_on_a_known_task() {
    // β from the paper's grid {0.01, 0.1, 1, 10}. The toy's rewards are of order 0.1–1 and
    // its advantages between the data's actions and π's samples a fraction of that, so with
    // β = 1 or 10 the weights exp(A / β) are nearly flat and CRR stays close to behavior
    // cloning (measured at 2000 updates: W ≈ −0.54 I and −0.35 I, returns −0.85 and −1.24,
    // against β's mean −0.3 I, −1.33). β = 0.1 spreads the weights over exp(±1…3) and moves
    // π well toward the better actions of the data (W ≈ −1.1 I, −0.33); β = 0.01 works as
    // well (−0.20) but saturates the clip at 20, close to a binary filter.
    let mut cfg = toy_cfg(Algo::Crr);
    cfg.crr.beta = 0.1;
    learns("CRR", &cfg, 2000);
}

#[test]
fn abm_learns_a_policy_clearly_better_than_the_data_on_a_known_task() {
    let cfg = toy_cfg(Algo::Abm);
    let l = learns("ABM+SVG", &cfg, 2000);
    let log_eta = l.content().scalars[0];
    assert_eq!(log_eta.0, LOG_ETA);
    eprintln!("ABM+SVG: η = {:.3}", log_eta.1.exp());
}
