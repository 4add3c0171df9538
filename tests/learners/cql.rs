//! CQL (C.2.5): its regularisers against a hand computation on a tiny fixed batch, the
//! Lagrange multiplier's direction, and learning on a small continuous task with a known
//! optimum a policy clearly better than the data's.

use crate::util::learners as common;

use anneal_learners::config::CqlConfig;
use anneal_learners::cql::{cql_h_regulariser, cql_rho_regulariser, logsumexp3, ScalarAdam};
use anneal_learners::registry;
use anneal_learners::{Algo, CqlVariant, TrainConfig};
use burn::prelude::*;

fn dev() -> Device {
    Device::flex()
}
fn t3(v: &[f32], s: [usize; 3]) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &dev())
}
fn t2(v: &[f32], s: [usize; 2]) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &dev())
}
fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

fn lse(x: &[f64]) -> f64 {
    x.iter().map(|v| v.exp()).sum::<f64>().ln()
}

#[test]
fn regularisers_match_a_hand_computation() {
    // K = 2 critics, B = 2 states, M = 3 proposals.
    let q_all = [
        1.0f32, 2.0, 0.5, /* k0 b0 */ -1.0, 0.0, 3.0, /* k0 b1 */
        0.2, 0.1, 0.4, /* k1 b0 */ 2.0, 2.5, -0.5, /* k1 b1 */
    ];
    let log_p = [-1.0f32, -0.5, -2.0, -1.5, -1.0, -0.2];
    let q_data = [0.7f32, 1.1, 0.3, 2.2]; // [K, B]
    let got = vec1(cql_h_regulariser(
        t3(&q_all, [2, 2, 3]),
        t2(&log_p, [2, 3]),
        t2(&q_data, [2, 2]),
    ));
    for k in 0..2 {
        let mut hand = 0.0;
        for b in 0..2 {
            let xs: Vec<f64> = (0..3)
                .map(|j| q_all[k * 6 + b * 3 + j] as f64 - log_p[b * 3 + j] as f64)
                .collect();
            hand += (lse(&xs) - q_data[k * 2 + b] as f64) / 2.0;
        }
        assert!(
            (got[k] as f64 - hand).abs() < 1e-5,
            "CQL(H) critic {k}: {} vs {hand}",
            got[k]
        );
    }
    let got = vec1(cql_rho_regulariser(
        t3(&q_all, [2, 2, 3]),
        t2(&q_data, [2, 2]),
    ));
    for k in 0..2 {
        let mut hand = 0.0;
        for b in 0..2 {
            let xs: Vec<f64> = (0..3).map(|j| q_all[k * 6 + b * 3 + j] as f64).collect();
            hand += (lse(&xs) - 3f64.ln() - q_data[k * 2 + b] as f64) / 2.0;
        }
        assert!(
            (got[k] as f64 - hand).abs() < 1e-5,
            "CQL(ρ) critic {k}: {} vs {hand}",
            got[k]
        );
    }
    // Stable at large values (a naive exp overflows f32 at 89).
    let big = logsumexp3(t3(&[1000.0, 1000.0], [1, 1, 2]));
    let v: Vec<f32> = big.into_data().try_into_vec().unwrap();
    assert!((v[0] as f64 - (1000.0 + 2f64.ln())).abs() < 1e-3, "{v:?}");
}

#[test]
fn scalar_adam_descends() {
    // minimise (x − 3)²
    let mut x = ScalarAdam::new(0.0);
    for _ in 0..2000 {
        let g = 2.0 * (x.value - 3.0);
        x.step(g, 0.05, 1e-8);
    }
    assert!((x.value - 3.0).abs() < 1e-2, "{}", x.value);
}

#[test]
fn cql_learns_a_policy_clearly_better_than_the_data_on_a_known_task() {
    let mut toy = common::Toy::new(20_000, 5);
    let cfg = TrainConfig {
        algo: Algo::Cql,
        cql: CqlConfig {
            variant: CqlVariant::H,
            alpha: 1.0,
            bc_warmup: 200,
            samples: 5,
            ..CqlConfig::default()
        },
        action_bound: 2.0,
        critic_hidden: vec![32, 32],
        gamma: 0.9,
        bc_updates: 10,
        var_window: 10,
        total_updates: 1500,
        ..TrainConfig::default()
    };
    let mut l = registry::build(
        &cfg,
        Algo::Cql,
        common::OBS,
        common::ACT,
        3,
        &dev(),
        anneal_learners::Backend::Flex,
    );
    toy.train(l.as_mut(), cfg.total_updates, 3);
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
    common::assert_clearly_better("CQL", learned, &toy, &starts);
}

#[test]
fn the_fused_engine_equals_burn_autodiff_for_cql_h_and_rho() {
    // The same CQL learner twice, its critics on burn's autodiff and on the fused engine, on
    // the same batches across the end of the warm-up (the actor by likelihood, then on
    // min_k Q_k): every figure, parameter and learned scalar agrees, update by update.
    for variant in [CqlVariant::H, CqlVariant::Rho] {
        same_numbers_on_both_engines(variant);
    }
}

fn same_numbers_on_both_engines(variant: CqlVariant) {
    let (od, ad, b) = (5usize, 2usize, 16usize);
    let cfg = TrainConfig {
        algo: Algo::Cql,
        cql: CqlConfig {
            variant,
            alpha: 2.0,
            bc_warmup: 8,
            samples: 3,
            // Low enough that CQL(ρ)'s multiplier moves both ways.
            lagrange_threshold: 0.5,
        },
        critic_hidden: vec![24, 12],
        batch_size: b,
        bc_updates: 10,
        var_window: 5,
        ..TrainConfig::default()
    };
    let fused_l = common::assert_engines_agree(&cfg, od, ad, 20, 12, &format!("{variant:?}"));
    // The multipliers moved: the comparison covered their steps.
    let s = fused_l.content().scalars;
    assert!(s.iter().any(|(_, v)| *v != 0.0), "{s:?}");
}
