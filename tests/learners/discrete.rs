//! The discrete (Atari) learners: every loss of `discrete::losses` against a hand computation
//! on a tiny batch (B = 2, A = 3), the config's refusals, a learning test per algorithm on
//! synthetic frames whose pixels say which action pays, and save / load round trips.
//!
//! `cargo test --test discrete -- --ignored --nocapture timing` prints the time of one update
//! of each algorithm at batch 32 (a figure, not an assertion).

use anneal_datasets::frames::FrameBatch;
use anneal_learners::discrete::cnn::{OBS_LEN, SIDE};
use anneal_learners::discrete::config::{BCQ_THRESHOLD_GRID, CQL_ALPHA_GRID};
use anneal_learners::discrete::losses as l;
use anneal_learners::discrete::{DiscreteAlgo, DiscreteConfig, DiscreteLearner, DiscreteStats};
use burn::prelude::*;
use rand::{Rng, SeedableRng};

fn dev() -> Device {
    Device::flex()
}
fn t1(v: &[f32]) -> Tensor<1> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev())
}
fn t2(v: &[f32], s: [usize; 2]) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &dev())
}
fn t3(v: &[f32], s: [usize; 3]) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v.to_vec(), s), &dev())
}
fn acts(v: &[i64]) -> Tensor<1, Int> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), &dev())
}
fn v1(t: Tensor<1>) -> Vec<f64> {
    t.into_data()
        .try_into_vec::<f32>()
        .unwrap()
        .into_iter()
        .map(|x| x as f64)
        .collect()
}
fn v2(t: Tensor<2>) -> Vec<f64> {
    t.into_data()
        .try_into_vec::<f32>()
        .unwrap()
        .into_iter()
        .map(|x| x as f64)
        .collect()
}
fn ints(t: Tensor<1, Int>) -> Vec<i64> {
    t.into_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .unwrap()
}
fn scalar(t: Tensor<1>) -> f64 {
    v1(t)[0]
}
fn close(got: f64, want: f64, what: &str) {
    assert!(
        (got - want).abs() < 1e-5 * (1.0 + want.abs()),
        "{what}: got {got}, want {want}"
    );
}
fn ln(p: &[f32]) -> Vec<f32> {
    p.iter().map(|x| x.ln()).collect()
}
fn lse(x: &[f64]) -> f64 {
    x.iter().map(|v| v.exp()).sum::<f64>().ln()
}
fn huber1(d: f64) -> f64 {
    if d.abs() < 1.0 {
        0.5 * d * d
    } else {
        d.abs() - 0.5
    }
}

// ── The tiny batch shared by the loss tests: B = 2 rows, A = 3 actions. ──
const LOGITS: [f32; 6] = [1.0, 2.0, 0.5, /* row 1 */ 0.0, -1.0, 3.0];
const PI: [f32; 6] = [0.2, 0.5, 0.3, /* row 1 */ 0.6, 0.2, 0.2];
const BETA: [f32; 6] = [0.4, 0.4, 0.2, /* row 1 */ 0.3, 0.3, 0.4];

#[test]
fn log_softmax_logsumexp_and_cross_entropy_by_hand() {
    let got = v2(l::log_softmax(t2(&LOGITS, [2, 3])));
    for r in 0..2 {
        let row: Vec<f64> = LOGITS[r * 3..r * 3 + 3].iter().map(|&x| x as f64).collect();
        let z = lse(&row);
        for a in 0..3 {
            close(got[r * 3 + a], row[a] - z, "log_softmax");
        }
    }
    // Row 0: ln(e + e² + e^0.5) = 2.4640..., row 1: ln(1 + e^−1 + e³).
    let z = v1(l::logsumexp(t2(&LOGITS, [2, 3])));
    close(
        z[0],
        (1f64.exp() + 2f64.exp() + 0.5f64.exp()).ln(),
        "lse row 0",
    );
    close(z[1], (1.0 + (-1f64).exp() + 3f64.exp()).ln(), "lse row 1");
    // Stable far beyond f32's exp range.
    let big = v1(l::logsumexp(t2(&[1000.0, 1000.0, -5.0], [1, 3])));
    assert!((big[0] - (1000.0 + 2f64.ln())).abs() < 1e-3, "{big:?}");
    // CE at actions [1, 2]: −(log p0[1] + log p1[2]) / 2.
    let ce = scalar(l::cross_entropy(
        l::log_softmax(t2(&LOGITS, [2, 3])),
        acts(&[1, 2]),
    ));
    close(ce, -(got[1] + got[5]) / 2.0, "cross entropy");
}

#[test]
fn categorical_kl_by_hand_with_a_zero_where_pi_is_beta() {
    // Row 0: π = [0.2, 0.5, 0.3], β = [0.4, 0.4, 0.2]; row 1: π = β.
    let beta = [0.4, 0.4, 0.2, 0.6, 0.2, 0.2];
    let kl = v1(l::categorical_kl(
        t2(&ln(&PI), [2, 3]),
        t2(&ln(&beta), [2, 3]),
    ));
    let want0 = 0.2 * (0.5f64).ln() + 0.5 * (1.25f64).ln() + 0.3 * (1.5f64).ln();
    close(want0, 0.094_582_2, "the hand value itself");
    close(kl[0], want0, "KL row 0");
    assert!(kl[1].abs() < 1e-7, "KL(π ‖ π) = {}", kl[1]);
    // The BC-phase loss is its batch mean.
    let bc = scalar(l::bc_phase_loss(
        t2(&ln(&PI), [2, 3]),
        t2(&ln(&beta), [2, 3]),
    ));
    close(bc, want0 / 2.0, "bc-phase loss");
}

#[test]
fn huber_by_hand() {
    // d = 0.5 (quadratic: 0.125) and 2.5 (linear: 2.0): mean 1.0625.
    close(
        scalar(l::huber(t1(&[0.5, 3.0]), t1(&[0.0, 0.5]))),
        1.0625,
        "huber",
    );
    // d = −2 (1.5) and 0.2 (0.02): mean 0.76.
    close(
        scalar(l::huber(t1(&[-2.0, 0.2]), t1(&[0.0, 0.0]))),
        0.76,
        "huber, negative",
    );
}

#[test]
fn soft_target_by_hand_with_a_terminal_row() {
    let q2 = [1.0, 2.0, 0.0, /* row 1 */ 3.0, 0.0, 1.0];
    let (r, d, gamma, tau) = ([1.0f32, 0.5], [0.0f32, 1.0], 0.9, 0.5);
    let y = v1(l::soft_target(
        t2(&q2, [2, 3]),
        t2(&ln(&PI), [2, 3]),
        Some(t2(&ln(&BETA), [2, 3])),
        t1(&r),
        t1(&d),
        gamma,
        tau,
    ));
    // Row 0: Σ π (Q − τ ln π/β) = 0.2 (1 − 0.5 ln 0.5) + 0.5 (2 − 0.5 ln 1.25) + 0.3 (0 − 0.5 ln 1.5).
    let v0 = 0.2 * (1.0 - 0.5 * 0.5f64.ln())
        + 0.5 * (2.0 - 0.5 * 1.25f64.ln())
        + 0.3 * (0.0 - 0.5 * 1.5f64.ln());
    close(v0, 1.152_709, "the hand value itself");
    close(y[0], 1.0 + 0.9 * v0, "y row 0");
    // Row 1 terminated: y = r, whatever s′ holds.
    close(y[1], 0.5, "y row 1 (terminal)");
    // τ = 0 (behavior cloning): V = Σ π Q̄ = 0.2 + 1.0 + 0; β not needed.
    let y0 = v1(l::soft_target(
        t2(&q2, [2, 3]),
        t2(&ln(&PI), [2, 3]),
        None,
        t1(&r),
        t1(&d),
        gamma,
        0.0,
    ));
    close(y0[0], 1.0 + 0.9 * 1.2, "y row 0, τ = 0");
    close(y0[1], 0.5, "y row 1, τ = 0");
}

#[test]
fn actor_loss_var_q_and_ensemble_td_loss_by_hand() {
    // K = 2 critics [K, B, A].
    let q = [
        1.0f32, 2.0, 0.0, 3.0, 0.0, 1.0, /* critic 1 */ 3.0, 1.0, 0.0, 1.0, 0.0, 2.0,
    ];
    let qm: Vec<f32> = (0..6).map(|i| (q[i] + q[6 + i]) / 2.0).collect();
    let tau = 0.5;
    let got = scalar(l::actor_loss(
        t2(&ln(&PI), [2, 3]),
        t2(&ln(&BETA), [2, 3]),
        t2(&qm, [2, 3]),
        tau,
    ));
    let mut want = 0.0;
    for i in 0..6 {
        let (p, b) = (PI[i] as f64, BETA[i] as f64);
        want += p * (tau * (p / b).ln() - qm[i] as f64) / 2.0;
    }
    close(got, want, "actor loss");
    // Written out, row 0: 0.2(−0.5 ln2 − 2) + 0.5(0.5 ln1.25 − 1.5) + 0.3(0.5 ln1.5 − 0);
    // row 1: 0.6(0.5 ln2 − 2) + 0.2(0.5 ln(2/3) − 0) + 0.2(0.5 ln0.5 − 1.5).
    let w0 = 0.2 * (-0.5 * 2f64.ln() - 2.0)
        + 0.5 * (0.5 * 1.25f64.ln() - 1.5)
        + 0.3 * (0.5 * 1.5f64.ln());
    let w1 = 0.6 * (0.5 * 2f64.ln() - 2.0)
        + 0.2 * (0.5 * (2.0f64 / 3.0).ln())
        + 0.2 * (0.5 * 0.5f64.ln() - 1.5);
    close(got, (w0 + w1) / 2.0, "actor loss, written out");

    // var(Q^π) = mean_b Σ_a π var_k Q_k: population variances per (b, a) are
    // [1, 0.25, 0, 1, 0, 0.25] → row 0: 0.2·1 + 0.5·0.25 = 0.325, row 1: 0.6·1 + 0.2·0.25 = 0.65.
    let vq = scalar(l::var_q(t2(&ln(&PI), [2, 3]), t3(&q, [2, 2, 3])));
    close(vq, (0.325 + 0.65) / 2.0, "var_q");
    close(
        v2(l::ensemble_mean(t3(&q, [2, 2, 3])))[0],
        2.0,
        "ensemble mean",
    );

    // Σ_k Huber(Q_k(s, a), y) at actions [1, 2], y = [1.5, −1]:
    // critic 0: d = 0.5, 2 → (0.125 + 1.5) / 2; critic 1: d = −0.5, 3 → (0.125 + 2.5) / 2.
    let td = scalar(l::ensemble_td_loss(
        t3(&q, [2, 2, 3]),
        acts(&[1, 2]),
        t1(&[1.5, -1.0]),
    ));
    close(
        td,
        (0.125 + 1.5) / 2.0 + (0.125 + 2.5) / 2.0,
        "ensemble TD loss",
    );
}

#[test]
fn bcq_mask_action_target_and_losses_by_hand() {
    // Row 0: G = [0.6, 0.1, 0.3] → G / max G = [1, 0.167, 0.5] > 0.3: actions 0 and 2. The
    // online Q's best action (1, Q = 5) is masked out: a′ = 2.
    // Row 1: G = [0.2, 0.7, 0.1] → [0.286, 1, 0.143]: only action 1, although Q prefers 0.
    let g = [0.6f32, 0.1, 0.3, 0.2, 0.7, 0.1];
    let q_on = [1.0f32, 5.0, 2.0, 3.0, -1.0, 0.0];
    let mask: Vec<bool> = l::bcq_mask(t2(&ln(&g), [2, 3]), 0.3)
        .into_data()
        .try_into_vec::<bool>()
        .unwrap();
    assert_eq!(mask, vec![true, false, true, false, true, false]);
    let a2 = l::bcq_action(t2(&q_on, [2, 3]), t2(&ln(&g), [2, 3]), 0.3);
    assert_eq!(ints(a2.clone()), vec![2, 1]);
    // A lower threshold (0.1) lets every action back in: plain argmax Q, [1, 0].
    assert_eq!(
        ints(l::bcq_action(t2(&q_on, [2, 3]), t2(&ln(&g), [2, 3]), 0.1)),
        vec![1, 0]
    );
    // y = r + γ (1 − d) Q_target(s′, a′): row 0: 1 + 0.99 · 1.5; row 1 terminal: 0.
    let qt = [0.5f32, 0.7, 1.5, 2.0, 4.0, 1.0];
    let y = v1(l::bcq_target(
        t2(&qt, [2, 3]),
        a2,
        t1(&[1.0, 0.0]),
        t1(&[0.0, 1.0]),
        0.99,
    ));
    close(y[0], 2.485, "BCQ y row 0");
    close(y[1], 0.0, "BCQ y row 1");
    // Imitation loss at actions [1, 2]: CE + 0.01 mean(logits²) (Σ logits² = 15.25).
    let lsm = v2(l::log_softmax(t2(&LOGITS, [2, 3])));
    let want_i = -(lsm[1] + lsm[5]) / 2.0 + 0.01 * 15.25 / 6.0;
    let got_i = scalar(l::bcq_imitation_loss(t2(&LOGITS, [2, 3]), acts(&[1, 2])));
    close(got_i, want_i, "BCQ imitation loss");
    // Whole loss: Huber(Q(s, a), y) with Q(s, a) = [5, 0] vs y = [2.485, 0] → (2.515 − 0.5) / 2.
    let got = scalar(l::bcq_loss(
        t2(&q_on, [2, 3]),
        t2(&LOGITS, [2, 3]),
        acts(&[1, 2]),
        t1(&[2.485, 0.0]),
    ));
    close(got, (2.515 - 0.5) / 2.0 + want_i, "BCQ loss");
}

#[test]
fn rem_with_fixed_alpha_by_hand() {
    assert_eq!(l::rem_alpha(&[1.0, 3.0]), vec![0.25, 0.75]);
    let alpha = [0.25f32, 0.75];
    // Heads [B = 2, A = 3, K = 2].
    let heads = [
        1.0f32, 3.0, /* a1 */ 2.0, 2.0, /* a2 */ 0.0, 4.0, /* row 1 */ -1.0, 1.0,
        0.0, 0.0, 5.0, 1.0,
    ];
    // Mixture: row 0 [2.5, 2, 3], row 1 [0.5, 0, 2].
    let mix = v2(l::rem_combine(t3(&heads, [2, 3, 2]), t1(&alpha)));
    for (g, w) in mix.iter().zip([2.5, 2.0, 3.0, 0.5, 0.0, 2.0]) {
        close(*g, w, "REM mixture");
    }
    // Target: r + γ (1 − d) max_a mix: row 0: 1 + 0.9 · 3, row 1 terminal: 0.5.
    let y = v1(l::rem_target(
        t3(&heads, [2, 3, 2]),
        t1(&alpha),
        t1(&[1.0, 0.5]),
        t1(&[0.0, 1.0]),
        0.9,
    ));
    close(y[0], 3.7, "REM y row 0");
    close(y[1], 0.5, "REM y row 1");
    // Loss at actions [0, 2]: mix = [2.5, 2] vs y = [3.7, 0.5] → d = −1.2, 1.5 → (0.7 + 1.0) / 2.
    let loss = scalar(l::rem_loss(
        t3(&heads, [2, 3, 2]),
        acts(&[0, 2]),
        t1(&alpha),
        t1(&[3.7, 0.5]),
    ));
    close(loss, (0.7 + 1.0) / 2.0, "REM loss");
}

#[test]
fn cql_logsumexp_term_and_dqn_target_by_hand() {
    // Q rows [1, 2, 0.5], [0, −1, 3]; data actions [0, 2].
    let q = t2(&LOGITS, [2, 3]);
    let lse0 = (1f64.exp() + 2f64.exp() + 0.5f64.exp()).ln();
    let lse1 = (1.0 + (-1f64).exp() + 3f64.exp()).ln();
    let gap = ((lse0 - 1.0) + (lse1 - 3.0)) / 2.0;
    close(
        scalar(l::cql_regulariser(q.clone(), acts(&[0, 2]))),
        gap,
        "CQL gap",
    );
    // y = r + γ (1 − d) max_a Q̄(s′, a): row 0: 0 + 0.9 · 2, row 1 terminal: 1.
    let y = v1(l::dqn_target(
        q.clone(),
        t1(&[0.0, 1.0]),
        t1(&[0.0, 1.0]),
        0.9,
    ));
    close(y[0], 1.8, "DQN y row 0");
    close(y[1], 1.0, "DQN y row 1");
    // Loss: Huber([1, 3] vs [1.8, 1]) = (0.32 + 1.5) / 2, plus α · gap.
    let loss = scalar(l::cql_loss(q, acts(&[0, 2]), t1(&[1.8, 1.0]), 4.0));
    close(loss, (0.32 + 1.5) / 2.0 + 4.0 * gap, "CQL loss");
    close(
        huber1(-0.8) + huber1(2.0),
        0.32 + 1.5,
        "the hand value itself",
    );
}

#[test]
fn actor_loss_minimiser_is_beta_times_exp_q_over_tau() {
    // Theorem 3: for fixed Q, argmin_π Σ_a π (τ log π/β − Q) is π ∝ β exp(Q / τ). Plain
    // gradient descent on free logits through the loss's autodiff graph must get there.
    let ad = dev().autodiff();
    let q = [1.0f32, 0.0, 0.5, /* row 1 */ -1.0, 2.0, 0.0];
    let tau = 0.5;
    let lb = Tensor::<2>::from_data(TensorData::new(ln(&BETA), [2, 3]), &ad);
    let qt = Tensor::<2>::from_data(TensorData::new(q.to_vec(), [2, 3]), &ad);
    let mut theta = Tensor::<2>::zeros([2, 3], &ad).require_grad();
    for _ in 0..3000 {
        let loss = l::actor_loss(l::log_softmax(theta.clone()), lb.clone(), qt.clone(), tau);
        let grads = loss.backward();
        let g = theta.grad(&grads).unwrap();
        theta = (theta.inner() - g.mul_scalar(2.0))
            .autodiff()
            .require_grad();
    }
    let pi = v2(l::log_softmax(theta.inner()).exp());
    for r in 0..2 {
        let w: Vec<f64> = (0..3)
            .map(|a| BETA[r * 3 + a] as f64 * (q[r * 3 + a] as f64 / tau).exp())
            .collect();
        let z: f64 = w.iter().sum();
        for a in 0..3 {
            assert!(
                (pi[r * 3 + a] - w[a] / z).abs() < 1e-3,
                "row {r}: π = {:?}, want {:?}",
                &pi[r * 3..r * 3 + 3],
                w.iter().map(|x| x / z).collect::<Vec<_>>()
            );
        }
    }
}

// ── Config. ──

#[test]
fn config_defaults_names_and_refusals() {
    let c = DiscreteConfig::default();
    assert_eq!(
        (c.gamma, c.lr, c.adam_eps, c.batch_size),
        (0.99, 6.25e-5, 1.5e-4, 32)
    );
    assert_eq!((c.num_critics, c.target_update_every), (4, 8000));
    assert_eq!(
        (c.bc_updates, c.tau0, c.tau_decay, c.tau_every),
        (500_000, 1.0, 0.9, 100_000)
    );
    assert_eq!((c.var_window, c.var_threshold), (1000, 1.5));
    assert_eq!((c.bcq_threshold, c.rem_heads, c.cql_alpha), (0.3, 200, 1.0));
    assert_eq!(c.eval_epsilon, 0.001);
    assert!(c.clip_rewards);
    assert!(BCQ_THRESHOLD_GRID.contains(&c.bcq_threshold));
    assert!(CQL_ALPHA_GRID.contains(&c.cql_alpha));
    c.validate().unwrap();

    // TOML round trip, hash stable and sensitive.
    let back = DiscreteConfig::from_toml_str(&c.to_toml()).unwrap();
    assert_eq!(back, c);
    assert_eq!(back.hash(), c.hash());
    let other = DiscreteConfig {
        cql_alpha: 4.0,
        ..c.clone()
    };
    assert_ne!(other.hash(), c.hash());

    // An unknown key is refused, naming it.
    let err = DiscreteConfig::from_toml_str("lr = 1e-4\nlearning_rate = 1e-4\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("learning_rate"), "{err}");
    // Bad values, each with its own message.
    let err = DiscreteConfig::from_toml_str("bcq_threshold = 1.5")
        .unwrap_err()
        .to_string();
    assert!(err.contains("bcq_threshold"), "{err}");
    let err = DiscreteConfig::from_toml_str("bc_updates = 10\nvar_window = 100\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("var_window"), "{err}");
    let err = DiscreteConfig::from_toml_str("gamma = 1.5")
        .unwrap_err()
        .to_string();
    assert!(err.contains("gamma"), "{err}");
    // Loading from a file names the file.
    let dir = crate::util::tempdir().unwrap();
    let p = dir.path().join("atari.toml");
    std::fs::write(&p, "rem_head = 3\n").unwrap();
    let err = DiscreteConfig::load(&p).unwrap_err().to_string();
    assert!(
        err.contains("atari.toml") && err.contains("rem_head"),
        "{err}"
    );
    // "ours" in TOML and on the command line.
    let c = DiscreteConfig::from_toml_str("algo = \"ours\"").unwrap();
    assert_eq!(c.algo, DiscreteAlgo::Continuation);

    // Names.
    for a in DiscreteAlgo::ALL {
        assert_eq!(a.to_string().parse::<DiscreteAlgo>().unwrap(), a);
    }
    assert_eq!(
        "ours".parse::<DiscreteAlgo>().unwrap(),
        DiscreteAlgo::Continuation
    );
    assert!("dqn".parse::<DiscreteAlgo>().unwrap_err().contains("bcq"));

    // The schedules: τ for ours and Constant only.
    let s = c.schedule(DiscreteAlgo::Constant);
    assert_eq!((s.tau0, s.decay), (c.constant_tau, 1.0));
    let s = c.schedule(DiscreteAlgo::Rem);
    assert_eq!(s.bc_updates, 0);

    // CSV helper.
    let st = DiscreteStats {
        critic_loss: 1.0,
        tau: Some(0.5),
        ..Default::default()
    };
    assert_eq!(DiscreteStats::csv_header().split(',').count(), 7);
    assert_eq!(st.csv_row(), "1,0,0,0,0,0,0.5");
    assert!(DiscreteStats::default().csv_row().ends_with(','));
}

// ── Learning on synthetic frames. ──

const N_ACTIONS: usize = 3;

/// A frame stack whose cue `c` is a bright horizontal band in rows `[28 c, 28 c + 28)` of all
/// four frames, over dim noise.
fn frame(cue: usize, rng: &mut rand::rngs::StdRng, out: &mut [u8]) {
    for f in 0..4 {
        for y in 0..SIDE {
            for x in 0..SIDE {
                let bright = y / 28 == cue;
                out[(f * SIDE + y) * SIDE + x] = if bright {
                    rng.random_range(180..=255)
                } else {
                    rng.random_range(0..40)
                };
            }
        }
    }
}

/// One-step episodes: s shows cue c, action c pays 1 and every other 0, then termination.
/// The behavior takes the cue's action with probability `p[0]`, action `c + 1` with `p[1]`,
/// action `c + 2` with `p[2]`.
struct Data {
    obs: Vec<u8>,
    next: Vec<u8>,
    cue: Vec<usize>,
    act: Vec<u32>,
    /// How often the data's action was the paying one.
    behavior_hits: f64,
}

fn data(n: usize, p: [f64; 3], seed: u64) -> Data {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut d = Data {
        obs: vec![0; n * OBS_LEN],
        next: vec![0; n * OBS_LEN],
        cue: Vec::new(),
        act: Vec::new(),
        behavior_hits: 0.0,
    };
    for i in 0..n {
        let c = i % N_ACTIONS;
        frame(c, &mut rng, &mut d.obs[i * OBS_LEN..(i + 1) * OBS_LEN]);
        let c2 = rng.random_range(0..N_ACTIONS);
        frame(c2, &mut rng, &mut d.next[i * OBS_LEN..(i + 1) * OBS_LEN]);
        let u: f64 = rng.random();
        let shift = if u < p[0] {
            0
        } else if u < p[0] + p[1] {
            1
        } else {
            2
        };
        let a = (c + shift) % N_ACTIONS;
        d.cue.push(c);
        d.act.push(a as u32);
        d.behavior_hits += (a == c) as u32 as f64;
    }
    d.behavior_hits /= n as f64;
    d
}

fn fill(batch: &mut FrameBatch, d: &Data, rng: &mut rand::rngs::StdRng) {
    let n = d.cue.len();
    for r in 0..batch.size {
        let i = rng.random_range(0..n);
        batch.obs[r * OBS_LEN..(r + 1) * OBS_LEN]
            .copy_from_slice(&d.obs[i * OBS_LEN..(i + 1) * OBS_LEN]);
        batch.next_obs[r * OBS_LEN..(r + 1) * OBS_LEN]
            .copy_from_slice(&d.next[i * OBS_LEN..(i + 1) * OBS_LEN]);
        batch.actions[r] = d.act[i];
        batch.rewards[r] = (d.act[i] as usize == d.cue[i]) as u32 as f32;
        batch.terminal[r] = 1.0;
        batch.index[r] = i as u32;
    }
}

/// A config for the small tests: a higher learning rate, short schedules.
fn small_cfg() -> DiscreteConfig {
    DiscreteConfig {
        lr: 5e-4,
        batch_size: 8,
        num_critics: 2,
        target_update_every: 50,
        total_updates: 100,
        bc_updates: 20,
        var_window: 10,
        tau0: 0.1,
        tau_decay: 0.5,
        tau_every: 40,
        constant_tau: 0.1,
        rem_heads: 20,
        // In C.3.3's grid. At α = 1, CQL(H)'s fixed point on this data ranks the paying
        // action first by less (module doc of `misleading`) and 150 updates do not reach it.
        cql_alpha: 0.5,
        ..DiscreteConfig::default()
    }
}

fn train(
    cfg: &DiscreteConfig,
    algo: DiscreteAlgo,
    d: &Data,
    updates: u64,
    seed: u64,
) -> (DiscreteLearner, Vec<DiscreteStats>) {
    let mut learner = DiscreteLearner::new(cfg, algo, N_ACTIONS, seed, &dev());
    let mut batch = FrameBatch::new(cfg.batch_size);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed + 100);
    let mut stats = Vec::new();
    for j in 0..updates {
        fill(&mut batch, d, &mut rng);
        let s = learner.update(j, &batch);
        assert!(s.is_finite(), "{algo} update {j}: {s:?}");
        stats.push(s);
    }
    (learner, stats)
}

/// Every learner's target sees rewards clipped to [−1, 1] (the data keeps raw ones): the
/// same transitions paying 30 and −4 give the critic exactly the loss of 1 and −1, and
/// without clipping a larger one.
#[test]
fn rewards_are_clipped_in_every_target() {
    let cfg = small_cfg();
    let mut batch = FrameBatch::new(cfg.batch_size);
    fill(
        &mut batch,
        &misleading(),
        &mut rand::rngs::StdRng::seed_from_u64(5),
    );
    let with = |paying: f32, other: f32| {
        let mut b = batch.clone();
        for r in b.rewards.iter_mut() {
            *r = if *r > 0.0 { paying } else { other };
        }
        b
    };
    let (big, unit) = (with(30.0, -4.0), with(1.0, -1.0));
    for algo in [
        DiscreteAlgo::Continuation,
        DiscreteAlgo::Bcq,
        DiscreteAlgo::Rem,
        DiscreteAlgo::Cql,
    ] {
        let loss = |cfg: &DiscreteConfig, b: &FrameBatch| {
            DiscreteLearner::new(cfg, algo, N_ACTIONS, 3, &dev())
                .update(0, b)
                .critic_loss
        };
        assert_eq!(loss(&cfg, &big), loss(&cfg, &unit), "{algo}");
        let raw = DiscreteConfig {
            clip_rewards: false,
            ..cfg.clone()
        };
        let (l_big, l_unit) = (loss(&raw, &big), loss(&raw, &unit));
        assert!(l_big > 2.0 * l_unit, "{algo}: {l_big} vs {l_unit}");
    }
}

/// The fraction of fresh states where the greedy action is the paying one.
fn greedy_hits(learner: &DiscreteLearner) -> f64 {
    let test = data(60, [1.0, 0.0, 0.0], 999);
    let a = learner.act_greedy(&test.obs);
    assert_eq!(a.len(), 60);
    a.iter()
        .zip(&test.cue)
        .filter(|(a, c)| **a as usize == **c)
        .count() as f64
        / 60.0
}

/// The data of the RL algorithms mislead: the most common action is the wrong one (0.5),
/// the paying one is taken 30% of the time. (Not rarer: BCQ's default threshold 0.3 must let
/// it through, `G(a|s) / max G ≈ 0.6`, and on one-step data CQL(H)'s fixed point
/// `Q(a) ≈ r(a) + α (1 − softmax(Q)(a) / β(a))` ranks it first: at α = 0.5, 0.70 vs 0.21;
/// at α = 1 only 0.55 vs 0.32.)
fn misleading() -> Data {
    data(240, [0.3, 0.5, 0.2], 7)
}

fn learns(algo: DiscreteAlgo, cfg: DiscreteConfig, updates: u64) -> Vec<DiscreteStats> {
    let d = misleading();
    let (learner, stats) = train(&cfg, algo, &d, updates, 1);
    let hits = greedy_hits(&learner);
    eprintln!(
        "{algo}: greedy picks the paying action in {:.0}% of fresh states; the data did in {:.0}%; last {:?}",
        100.0 * hits,
        100.0 * d.behavior_hits,
        stats.last().unwrap()
    );
    assert!(d.behavior_hits < 0.4, "{}", d.behavior_hits);
    if hits < 0.8 {
        // What the learner thinks of one state per cue, for the failure message.
        let probe = data(3, [1.0, 0.0, 0.0], 999);
        let sc = learner.scores(&probe.obs);
        panic!(
            "{algo}: greedy picks the paying action in {hits} of states (data: {}); scores at \
             cues 0, 1, 2: {:?}",
            d.behavior_hits,
            sc.chunks(N_ACTIONS).collect::<Vec<_>>()
        );
    }
    stats
}

#[test]
fn continuation_learns_the_paying_action() {
    let cfg = small_cfg();
    let stats = learns(DiscreteAlgo::Continuation, cfg.clone(), cfg.total_updates);
    // The schedule shows in the stats: τ = ∞ (None) for J updates, then τ0, then τ0 λ.
    assert!(stats[..20].iter().all(|s| s.tau.is_none()));
    assert_eq!(stats[20].tau, Some(0.1));
    assert_eq!(stats[59].tau, Some(0.1));
    assert_eq!(stats[60].tau, Some(0.05));
    // β was fitted (its loss fell below ln 3) and the ensemble reports a variance.
    let last = stats.last().unwrap();
    assert!(last.bc_loss < 3f64.ln(), "{last:?}");
    assert!(stats.iter().all(|s| s.var_q >= 0.0 && s.kl >= -1e-6));
}

#[test]
fn constant_learns_the_paying_action() {
    let cfg = small_cfg();
    let stats = learns(DiscreteAlgo::Constant, cfg.clone(), cfg.total_updates);
    assert!(stats[20..].iter().all(|s| s.tau == Some(0.1)));
}

#[test]
fn bcq_learns_the_paying_action() {
    learns(DiscreteAlgo::Bcq, small_cfg(), 150);
}

#[test]
fn rem_learns_the_paying_action() {
    learns(DiscreteAlgo::Rem, small_cfg(), 150);
}

#[test]
fn cql_learns_the_paying_action() {
    learns(DiscreteAlgo::Cql, small_cfg(), 150);
}

#[test]
fn bc_clones_the_behavior() {
    // BC cannot beat misleading data; on data whose most common action pays (0.6) its greedy
    // action should pay nearly always.
    let d = data(240, [0.6, 0.25, 0.15], 8);
    let (learner, stats) = train(&small_cfg(), DiscreteAlgo::Bc, &d, 100, 2);
    let hits = greedy_hits(&learner);
    eprintln!(
        "bc: greedy {:.0}% vs data {:.0}%",
        100.0 * hits,
        100.0 * d.behavior_hits
    );
    assert!(
        hits >= 0.9 && hits > d.behavior_hits + 0.2,
        "{hits} vs {}",
        d.behavior_hits
    );
    assert!(stats
        .iter()
        .all(|s| s.tau.is_none() && s.critic_loss == 0.0));
}

// ── Save / load. ──

#[test]
fn save_load_round_trip_gives_identical_greedy_actions() {
    let d = misleading();
    let probe = data(12, [1.0, 0.0, 0.0], 5);
    let cfg = DiscreteConfig {
        batch_size: 4,
        ..small_cfg()
    };
    let root = crate::util::tempdir().unwrap();
    for algo in DiscreteAlgo::ALL {
        // Updates 19..21 cross the end of behavior cloning (J = 20) for the policy ones.
        let mut learner = DiscreteLearner::new(&cfg, algo, N_ACTIONS, 3, &dev());
        let mut batch = FrameBatch::new(cfg.batch_size);
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for j in 19..21 {
            fill(&mut batch, &d, &mut rng);
            learner.update(j, &batch);
        }
        let dir = root.path().join(algo.name());
        learner.save(&dir).unwrap();
        let loaded = DiscreteLearner::open(&cfg, &dir, &dev()).unwrap();
        assert_eq!(loaded.algo, algo);
        assert_eq!(
            loaded.scores(&probe.obs),
            learner.scores(&probe.obs),
            "{algo}: scores differ after the round trip"
        );
        assert_eq!(
            loaded.act_greedy(&probe.obs),
            learner.act_greedy(&probe.obs)
        );
        // A learner of another seed does differ (the comparison above means something).
        let other = DiscreteLearner::new(&cfg, algo, N_ACTIONS, 4, &dev());
        assert_ne!(
            other.scores(&probe.obs),
            learner.scores(&probe.obs),
            "{algo}"
        );

        // Saving again over the directory replaces it; no temporary is left behind.
        learner.save(&dir).unwrap();
        // The Adam states travel too: the next update is identical on both (a fresh Adam's
        // first step would not be).
        let mut loaded = DiscreteLearner::open(&cfg, &dir, &dev()).unwrap();
        fill(&mut batch, &d, &mut rng);
        let a = learner.update(21, &batch);
        let b = loaded.update(21, &batch);
        assert_eq!(a, b, "{algo}: the update after loading differs");
        assert_eq!(
            loaded.scores(&probe.obs),
            learner.scores(&probe.obs),
            "{algo}"
        );
    }
    let names: Vec<String> = std::fs::read_dir(root.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), DiscreteAlgo::ALL.len(), "{names:?}");
    assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");

    // Loading into a learner of another algorithm or action count is refused.
    let mut wrong = DiscreteLearner::new(&cfg, DiscreteAlgo::Rem, N_ACTIONS, 3, &dev());
    let err = wrong
        .load(&root.path().join("cql"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("cql") && err.contains("rem"), "{err}");
    let mut wrong = DiscreteLearner::new(&cfg, DiscreteAlgo::Cql, 4, 3, &dev());
    assert!(wrong.load(&root.path().join("cql")).is_err());
}

// ── Timing (a figure, not an assertion). ──

#[test]
#[ignore = "timing: run with --ignored --nocapture"]
fn timing_per_update_at_batch_32() {
    let cfg = DiscreteConfig {
        bc_updates: 2,
        var_window: 1,
        ..DiscreteConfig::default()
    };
    let d = misleading();
    let mut batch = FrameBatch::new(32);
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    // TIMING_UPDATES=n for a longer look (a time that grows with the update count would mean
    // autodiff nodes piling up); TIMING_ALGOS=rem,cql for some algorithms only.
    let n: u64 = std::env::var("TIMING_UPDATES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(8);
    let only = std::env::var("TIMING_ALGOS").unwrap_or_default();
    for algo in DiscreteAlgo::ALL {
        if !only.is_empty() && !only.split(',').any(|a| a == algo.name()) {
            continue;
        }
        let mut learner = DiscreteLearner::new(&cfg, algo, 6, 0, &dev());
        let mut times = Vec::new();
        for j in 0..n.max(3) {
            fill(&mut batch, &d, &mut rng);
            let t = std::time::Instant::now();
            learner.update(j, &batch);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let tail = &times[2..];
        let mean = tail.iter().sum::<f64>() / tail.len() as f64;
        eprintln!(
            "{algo:>12}: {mean:7.1} ms per update at batch 32 (A = 6, K = {}, {} REM heads; \
             updates 2..: {:?})",
            cfg.num_critics,
            cfg.rem_heads,
            tail.iter().map(|t| t.round()).collect::<Vec<_>>()
        );
        let t = std::time::Instant::now();
        learner.act_greedy(&batch.obs);
        eprintln!(
            "{:>12}  act_greedy on 32 stacks: {:.1} ms",
            "",
            t.elapsed().as_secs_f64() * 1e3
        );
    }
}

/// The numbers of every discrete learner, pinned (issue 22's "same numbers" target, as
/// `learners::equality` pins the continuous ones, and summarised as it does: the bits depend on
/// the CPU): 22 updates of batches of 2 from a fixed seed across the end of behavior cloning
/// (J = 20), then the scores (π's logits or the Q-values it acts on) of fixed probe frames,
/// against `tests/learners/equality-discrete.json`. A restructuring of the learners must leave
/// every summary within its tolerance; a change meant to change the numbers records new ones
/// (`ANNEAL_RECORD_EQUALITY=1`) and says why.
#[test]
fn a_short_run_of_every_discrete_learner_gives_the_recorded_scores() {
    use crate::learners::equality::{check_recorded, differences, summary};
    // Recorded on 2026-12-21 on an AMD EPYC with the code of this commit; the bit hashes of
    // commit 2a4d182 (before issue 22's restructuring) held on the Intel Xeon until then.
    let d = misleading();
    let probe = data(12, [1.0, 0.0, 0.0], 5);
    // τ0 = 1 (not the Constant's 0.1), so the two policy learners part after cloning.
    let cfg = DiscreteConfig {
        batch_size: 2,
        tau0: 1.0,
        ..small_cfg()
    };
    let run = |algo: DiscreteAlgo, updates: u64| {
        let (learner, _) = train(&cfg, algo, &d, updates, 3);
        summary(&learner.scores(&probe.obs), &[])
    };
    let runs: Vec<(String, _)> = DiscreteAlgo::ALL
        .iter()
        .map(|&a| (a.to_string(), run(a, 22)))
        .collect();
    check_recorded("equality-discrete.json", &runs);
    // One update fewer is outside the tolerance, for every learner.
    for (&a, (_, s)) in DiscreteAlgo::ALL.iter().zip(&runs) {
        assert!(
            !differences(&run(a, 21), s).is_empty(),
            "{a}: 21 updates are within the tolerance of 22"
        );
    }
}

#[test]
fn the_torso_equals_burns_conv2d_in_value_and_gradient() {
    // The torso's first layer is a matmul on the shared im2col input (`frames_tensor`); it
    // must compute what three `Conv2d::forward` layers compute, and give the same gradients.
    use anneal_learners::discrete::cnn::{frames_nchw, frames_tensor, NatureCnn};
    let ad = dev().autodiff();
    let net = NatureCnn::init(4, 3, &ad);
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let frames: Vec<u8> = (0..2 * OBS_LEN).map(|_| rng.random()).collect();
    let ours = net.torso.forward(frames_tensor(&frames, &ad));
    let reference = net.torso.forward_conv2d(frames_nchw(&frames, &ad));
    assert_eq!(ours.dims(), [2, 3136]);
    let (a, b) = (v2(ours.clone()), v2(reference.clone()));
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    assert!(
        scale > 0.01,
        "the reference output is not all zero: {scale}"
    );
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(
        worst <= 1e-5 * scale,
        "outputs differ by {worst} (scale {scale})"
    );
    // The same weighted sum of both outputs: every layer's weight and bias gradient agrees.
    let w: Vec<f32> = (0..2 * 3136).map(|_| rng.random_range(-1.0..1.0)).collect();
    let w = Tensor::<2>::from_data(TensorData::new(w, [2, 3136]), &ad);
    let g1 = (ours * w.clone()).sum().backward();
    let g2 = (reference * w).sum().backward();
    let close = |name: &str, x: Vec<f32>, y: Vec<f32>| {
        let scale = y.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let worst = x
            .iter()
            .zip(&y)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(scale > 0.0, "{name}: a zero gradient");
        assert!(
            worst <= 1e-4 * scale,
            "{name}: gradients differ by {worst} (scale {scale})"
        );
    };
    for (name, conv) in [
        ("c1", &net.torso.c1),
        ("c2", &net.torso.c2),
        ("c3", &net.torso.c3),
    ] {
        let vw = |g| {
            conv.weight
                .grad(g)
                .expect("a gradient")
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        close(&format!("{name}.weight"), vw(&g1), vw(&g2));
        let bias = conv.bias.as_ref().expect("a bias");
        let vb = |g| {
            bias.grad(g)
                .expect("a gradient")
                .into_data()
                .try_to_vec::<f32>()
                .unwrap()
        };
        close(&format!("{name}.bias"), vb(&g1), vb(&g2));
    }
}
