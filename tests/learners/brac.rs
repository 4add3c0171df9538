//! BRAC (C.2.7): the sampled KL against a hand computation, the adaptive weight's direction,
//! the two phases (β alone, then β frozen), and learning on the small task with a known
//! optimum a policy clearly better than the data's.

use crate::util::learners as common;

use anneal_learners::algorithm::Algorithm;
use anneal_learners::brac::Brac;
use anneal_learners::brac::{alpha_dual_grad, sampled_kl};
use anneal_learners::config::BracConfig;
use anneal_learners::gaussian::log_prob_f64;
use anneal_learners::parts::Ctx;
use anneal_learners::{Algo, BracVariant, TrainConfig};
use burn::prelude::*;

fn dev() -> Device {
    Device::flex()
}
fn t1(v: &[f32]) -> Tensor<1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev())
}

#[test]
fn sampled_kl_matches_a_hand_computation() {
    // Two states, n = 3 samples each, 1-d actions: π = N(0.5, 0.8²), β = N(−0.2, 1.2²).
    let a = [0.1f64, 0.9, -0.4, 1.3, 0.0, 0.6];
    let (lp, lb): (Vec<f32>, Vec<f32>) = a
        .iter()
        .map(|&x| {
            (
                log_prob_f64(&[0.5], &[0.8f64.ln()], &[x]) as f32,
                log_prob_f64(&[-0.2], &[1.2f64.ln()], &[x]) as f32,
            )
        })
        .unzip();
    let got: Vec<f32> = sampled_kl(t1(&lp), t1(&lb), 3)
        .into_data()
        .try_into_vec()
        .unwrap();
    for s in 0..2 {
        let hand: f64 = (0..3)
            .map(|j| (lp[s * 3 + j] - lb[s * 3 + j]) as f64)
            .sum::<f64>()
            / 3.0;
        assert!(
            (got[s] as f64 - hand).abs() < 1e-5,
            "state {s}: {} vs {hand}",
            got[s]
        );
    }
}

#[test]
fn the_adaptive_weight_rises_while_the_divergence_exceeds_epsilon() {
    // A descent step on d/d log α: a negative derivative raises α.
    assert!(alpha_dual_grad(1.0, 0.05, 0.5) < 0.0);
    assert!(alpha_dual_grad(1.0, 0.5, 0.05) > 0.0);
    assert_eq!(alpha_dual_grad(2.0, 0.3, 0.3), 0.0);
}

fn small(updates: u64) -> TrainConfig {
    TrainConfig {
        algo: Algo::Brac,
        critic_hidden: vec![32, 32],
        gamma: 0.9,
        bc_updates: 10,
        var_window: 10,
        total_updates: updates,
        ..TrainConfig::default()
    }
}

#[test]
fn phase_one_fits_beta_alone_then_beta_is_frozen() {
    let mut toy = common::Toy::new(2_000, 1);
    let mut cfg = small(100);
    cfg.brac.behavior_updates = 50;
    let mut l = Brac::new(Ctx::new(&cfg, common::OBS, common::ACT, &dev()), 2, true);
    let (pi0, beta0) = (l.actor(), l.behavior());
    toy.train(&mut l, 50, 2);
    let (pi1, beta1) = (l.actor(), l.behavior());
    assert_eq!(pi0, pi1, "π must wait during phase 1");
    assert_ne!(beta0, beta1, "β is fitted in phase 1");
    // Phase 2 (updates 50..100): β stays, π moves.
    let mut noise = l.noise();
    let mut batch = anneal_datasets::sample::Batch::new(cfg.batch_size, 2, 2);
    for j in 50..60u64 {
        for k in 0..cfg.batch_size {
            batch.obs[k * 2..k * 2 + 2].copy_from_slice(&toy.obs[k * 2..k * 2 + 2]);
            batch.next_obs[k * 2..k * 2 + 2].copy_from_slice(&toy.next_obs[k * 2..k * 2 + 2]);
            batch.actions[k * 2..k * 2 + 2].copy_from_slice(&toy.act[k * 2..k * 2 + 2]);
            batch.rewards[k] = toy.rew[k];
        }
        noise.fill(2, j);
        let st = l.update(j, &batch, &noise);
        assert!(st.critic_loss > 0.0 && st.critic_loss.is_finite(), "{st:?}");
    }
    assert_eq!(l.behavior(), beta1, "β is frozen in phase 2");
    assert_ne!(l.actor(), pi1, "π trains in phase 2");
}

fn learns(variant: BracVariant) {
    let mut toy = common::Toy::new(20_000, 5);
    let mut cfg = small(1_500);
    cfg.brac = BracConfig {
        variant,
        // A small α: the data are far from the optimum (a = −0.3 s vs −3 s).
        alpha: 0.1,
        epsilon: 0.5,
        behavior_updates: 300,
        ..BracConfig::default()
    };
    let mut l = Brac::new(Ctx::new(&cfg, common::OBS, common::ACT, &dev()), 3, true);
    toy.train(&mut l, cfg.total_updates, 3);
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
        "BRAC {variant:?}: α = {}, W = {:?}",
        l.alpha(),
        p.linear().map(|l| l.w)
    );
    common::assert_clearly_better(&format!("BRAC {variant:?}"), learned, &toy, &starts);
}

#[test]
fn brac_fixed_learns_a_policy_clearly_better_than_the_data_on_a_known_task() {
    learns(BracVariant::Fixed);
}

#[test]
fn brac_adaptive_learns_a_policy_clearly_better_than_the_data_on_a_known_task() {
    learns(BracVariant::Adaptive);
}

#[test]
fn the_fused_engine_equals_burn_autodiff_for_brac_fixed_and_adaptive() {
    // BRAC with its critics on burn's autodiff and on the fused engine, across the end of the
    // behavior phase: the value penalty's TD step, the actor on min_k Q_k and (adaptive) α's
    // dual step agree update by update, and a saved fused learner resumes bit for bit.
    for variant in [BracVariant::Fixed, BracVariant::Adaptive] {
        let cfg = TrainConfig {
            algo: Algo::Brac,
            brac: BracConfig {
                variant,
                behavior_updates: 4,
                epsilon: 0.05,
                ..BracConfig::default()
            },
            critic_hidden: vec![24, 12],
            batch_size: 16,
            var_window: 5,
            ..TrainConfig::default()
        };
        let fused = common::assert_engines_agree(&cfg, 5, 2, 16, 9, &format!("BRAC {variant:?}"));
        if variant == BracVariant::Adaptive {
            let s = fused.content().scalars;
            assert!(s.iter().any(|(_, v)| v.abs() > 1e-6), "α moved: {s:?}");
        }
    }
}
