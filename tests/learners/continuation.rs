//! The learners' properties: Gaussian math, critic regression to a known soft Q, the τ schedule
//! and stopping rule, behavior cloning, bad input. Fast: small networks, the quick profile.

use anneal_datasets::sample::Batch;
use anneal_learners::algorithm::{Algorithm, Noise};
use anneal_learners::continuation::Continuation;
use anneal_learners::gaussian;
use anneal_learners::monitor::{Phase, TauSchedule, VarianceMonitor};
use anneal_learners::parts::Ctx;
use anneal_learners::{Algo, TrainConfig};
use burn::module::Param;
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

fn dev() -> Device {
    Device::flex()
}

fn t2(v: Vec<f32>, r: usize, c: usize) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, [r, c]), &dev())
}
fn t1(v: Vec<f32>) -> Tensor<1> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), &dev())
}
fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

#[test]
fn log_prob_matches_a_hand_computation() {
    // N(a; μ, σ²) in two dimensions, μ = (0.5, -1), σ = (e^0.2, e^-0.3), a = (1, 0).
    let (m, ls, a) = ([0.5f64, -1.0], [0.2f64, -0.3], [1.0f64, 0.0]);
    let mut hand = 0.0;
    for i in 0..2 {
        let s = ls[i].exp();
        hand += -((a[i] - m[i]).powi(2)) / (2.0 * s * s)
            - s.ln()
            - 0.5 * (2.0 * std::f64::consts::PI).ln();
    }
    let got = vec1(gaussian::log_prob(
        t2(vec![0.5, -1.0], 1, 2),
        t1(vec![0.2, -0.3]),
        t2(vec![1.0, 0.0], 1, 2),
    ))[0] as f64;
    assert!((got - hand).abs() < 1e-5, "{got} vs {hand}");
    assert!((gaussian::log_prob_f64(&m, &ls, &a) - hand).abs() < 1e-12);
}

#[test]
fn closed_form_kl_matches_monte_carlo() {
    let (m1, ls1) = ([0.3f64, -0.7, 1.2], [0.1f64, -0.5, 0.4]);
    let (m2, ls2) = ([-0.2f64, 0.4, 1.0], [0.3f64, 0.0, -0.2]);
    let closed = vec1(gaussian::kl(
        t2(m1.iter().map(|&x| x as f32).collect(), 1, 3),
        t1(ls1.iter().map(|&x| x as f32).collect()),
        t2(m2.iter().map(|&x| x as f32).collect(), 1, 3),
        t1(ls2.iter().map(|&x| x as f32).collect()),
    ))[0] as f64;
    assert!((closed - gaussian::kl_f64(&m1, &ls1, &m2, &ls2)).abs() < 1e-5);
    // E_{a~π}[log π(a) − log β(a)] by Monte Carlo.
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let n = 200_000;
    let mut sum = 0.0;
    let mut sq = 0.0;
    for _ in 0..n {
        let a: Vec<f64> = (0..3)
            .map(|i| {
                let e: f64 = StandardNormal.sample(&mut rng);
                m1[i] + ls1[i].exp() * e
            })
            .collect();
        let d = gaussian::log_prob_f64(&m1, &ls1, &a) - gaussian::log_prob_f64(&m2, &ls2, &a);
        sum += d;
        sq += d * d;
    }
    let mc = sum / n as f64;
    let se = ((sq / n as f64 - mc * mc) / n as f64).sqrt();
    assert!(
        (closed - mc).abs() < 4.0 * se,
        "closed {closed} vs MC {mc} ± {se}"
    );
    assert!(
        closed > 0.1,
        "a KL of distinct Gaussians is positive: {closed}"
    );
    // KL of a distribution with itself is zero.
    let z = vec1(gaussian::kl(
        t2(vec![0.3; 3], 1, 3),
        t1(vec![0.1; 3]),
        t2(vec![0.3; 3], 1, 3),
        t1(vec![0.1; 3]),
    ))[0];
    assert!(z.abs() < 1e-6);
}

#[test]
fn tau_schedule_is_exact() {
    let s = TauSchedule {
        bc_updates: 500,
        tau0: 1000.0,
        decay: 0.9,
        every: 100,
    };
    assert_eq!(s.phase(0), Phase::BehaviorCloning);
    assert_eq!(s.phase(499), Phase::BehaviorCloning);
    assert_eq!(
        s.phase(500),
        Phase::Regularised {
            tau: 1000.0,
            stage: 0
        }
    );
    assert_eq!(
        s.phase(599),
        Phase::Regularised {
            tau: 1000.0,
            stage: 0
        }
    );
    assert_eq!(
        s.phase(600),
        Phase::Regularised {
            tau: 900.0,
            stage: 1
        }
    );
    match s.phase(500 + 100 * 7 + 42) {
        Phase::Regularised { tau, stage } => {
            assert_eq!(stage, 7);
            assert!((tau - 1000.0 * 0.9f64.powi(7)).abs() < 1e-9);
        }
        p => panic!("{p:?}"),
    }
    assert!(
        s.is_stage_start(500)
            && s.is_stage_start(600)
            && !s.is_stage_start(601)
            && !s.is_stage_start(400)
    );
    assert_eq!(s.stage_start(3), 800);
}

#[test]
fn stopping_rule_selects_the_checkpoint_before_the_current_tau() {
    // J = 100, I = 50, window 10. var = 1 during BC (x = 1), 1.2 in stages 0 and 1, then 3.0
    // from update 230 (stage 2, which starts at 200). The window average passes 1.5 once
    // more than (1.5-1.2)/(3-1.2) of the window is 3.0: at update 230 + 1 = 231.
    let s = TauSchedule {
        bc_updates: 100,
        tau0: 10.0,
        decay: 0.5,
        every: 50,
    };
    let mut m = VarianceMonitor::new(10, 1.5);
    let mut fired = None;
    for j in 0..400u64 {
        let v = if j < 100 {
            1.0
        } else if j < 230 {
            1.2
        } else {
            3.0
        };
        if let Some(d) = m.record(j, s.phase(j), &s, v) {
            assert!(fired.is_none(), "fires once");
            fired = Some(d);
        }
        if j == 99 {
            assert_eq!(m.reference, Some(1.0));
        }
    }
    let d = fired.expect("the rule fires");
    // Window at 231: 8 × 1.2 + 2 × 3.0 = 15.6 → 1.56 > 1.5; at 230: 9 × 1.2 + 3 = 13.8 → 1.38.
    assert_eq!(d.triggered_at, 231);
    assert_eq!(d.stage, 2);
    assert!((d.tau - 2.5).abs() < 1e-12);
    assert_eq!(
        d.selected_update, 200,
        "the checkpoint written when τ changed to 2.5"
    );
    assert!((d.ratio - 1.56).abs() < 1e-9);

    // Firing in stage 0 selects the behavior-cloned policy (the checkpoint at J).
    let mut m = VarianceMonitor::new(10, 1.5);
    let mut got = None;
    for j in 0..200u64 {
        let v = if j < 100 { 2.0 } else { 10.0 };
        got = got.or(m.record(j, s.phase(j), &s, v));
    }
    assert_eq!(got.unwrap().selected_update, 100);

    // A sequence that never passes the threshold never fires.
    let mut m = VarianceMonitor::new(10, 1.5);
    for j in 0..400u64 {
        assert!(m
            .record(j, s.phase(j), &s, 1.0 + 0.4 * ((j % 7) as f64 / 7.0))
            .is_none());
    }
}

/// π or β of the family's learner.
#[derive(Debug, Clone, Copy)]
enum Which {
    Actor,
    Behavior,
}

fn learner(
    cfg: &TrainConfig,
    algo: Algo,
    od: usize,
    ad: usize,
    seed: u64,
    fused: bool,
) -> Continuation {
    Continuation::new(Ctx::new(cfg, od, ad, &dev()), algo, seed, fused)
}

fn set_policy(l: &mut Continuation, which: Which, mean: f32, log_std: f32) {
    let d = l.ctx.device.clone();
    let p = match which {
        Which::Actor => &mut l.pol.actor.module,
        Which::Behavior => &mut l.pol.behavior.module,
    };
    p.layers[0].w =
        Param::from_tensor(Tensor::from_data(TensorData::new(vec![0.0f32], [1, 1]), &d));
    p.layers[0].b = Param::from_tensor(Tensor::from_data(TensorData::new(vec![mean], [1]), &d));
    p.log_std = Param::from_tensor(Tensor::from_data(TensorData::new(vec![log_std], [1]), &d));
}

#[test]
fn critics_regress_to_the_soft_q_of_a_fixed_policy() {
    critics_regress_to_the_value_of_a_fixed_policy(true);
}

#[test]
fn without_the_kl_term_in_the_target_critics_regress_to_the_plain_q() {
    // The ablation `target_kl = false`: V = E_π r / (1 − γ), the KL term gone (here it moves
    // Q by γ τ KL / (1 − γ) ≈ 0.44, three times the tolerance).
    critics_regress_to_the_value_of_a_fixed_policy(false);
}

fn critics_regress_to_the_value_of_a_fixed_policy(target_kl: bool) {
    // One state (s = 1), actions in R, r = −a², no termination, γ = 0.5, τ = 1. With π = N(μ, σ²)
    // and β = N(0, 1) fixed: V = (E_π r − τ KL(π‖β)) / (1 − γ), Q(a) = −a² + γ V.
    let (mu, sigma, gamma, tau) = (0.5f64, 0.5f64, 0.5f64, 1.0f64);
    let cfg = TrainConfig {
        target_kl,
        bc_updates: 10,
        var_window: 10,
        total_updates: 10_000,
        tau0: tau,
        tau_decay: 1.0,
        critic_hidden: vec![64, 64],
        actor_lr: 0.0,
        behavior_lr: 0.0,
        critic_lr: 3e-3,
        gamma,
        polyak: 0.05,
        ..TrainConfig::default()
    };
    let mut l = learner(&cfg, Algo::Continuation, 1, 1, 3, false);
    set_policy(&mut l, Which::Actor, mu as f32, sigma.ln() as f32);
    set_policy(&mut l, Which::Behavior, 0.0, 0.0);
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let b = 100;
    let mut batch = Batch::new(b, 1, 1);
    let mut noise = Noise::new(b, 1);
    for j in 10..2010u64 {
        for k in 0..b {
            let a: f32 = rng.random_range(-2.0..2.0);
            batch.obs[k] = 1.0;
            batch.next_obs[k] = 1.0;
            batch.actions[k] = a;
            batch.rewards[k] = -a * a;
            batch.terminal[k] = 0.0;
        }
        noise.fill(11, j);
        l.update(j, &batch, &noise);
    }
    let kl = gaussian::kl_f64(&[mu], &[sigma.ln()], &[0.0], &[0.0]);
    let kl_weight = if target_kl { tau } else { 0.0 };
    let v = (-(mu * mu + sigma * sigma) - kl_weight * kl) / (1.0 - gamma);
    let acts = [-1.5f32, -0.5, 0.0, 0.5, 1.0, 1.5];
    let d = l.ctx.device.clone();
    let q = l.critic_modules().unwrap().0.forward(
        Tensor::from_data(
            TensorData::new(vec![1.0f32; acts.len()], [acts.len(), 1]),
            &d,
        ),
        Tensor::from_data(TensorData::new(acts.to_vec(), [acts.len(), 1]), &d),
    );
    let q: Vec<f32> = q.inner().into_data().try_into_vec().unwrap();
    let k = cfg.num_critics;
    for (i, &a) in acts.iter().enumerate() {
        let truth = -(a as f64).powi(2) + gamma * v;
        for c in 0..k {
            let got = q[c * acts.len() + i] as f64;
            assert!(
                (got - truth).abs() < 0.15,
                "critic {c} at a = {a}: {got} vs soft Q {truth}"
            );
        }
    }
}

#[test]
fn behavior_cloning_recovers_a_linear_gaussian_behavior() {
    // a = W s + b + 0.5 ε: maximum likelihood recovers W, b and log σ = ln 0.5.
    let (od, ad) = (3usize, 2usize);
    let w = [0.8f32, -0.4, 0.2, -0.3, 0.5, 0.9]; // [act, obs]
    let bias = [0.1f32, -0.2];
    let cfg = TrainConfig {
        bc_updates: 1000,
        var_window: 10,
        total_updates: 1000,
        actor_lr: 1e-2,
        behavior_lr: 1e-2,
        ..TrainConfig::default()
    };
    let mut l = learner(&cfg, Algo::Bc, od, ad, 1, false);
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let mut batch = Batch::new(100, od, ad);
    let noise = Noise::new(100, ad);
    for j in 0..1500u64 {
        for k in 0..100 {
            for i in 0..od {
                batch.obs[k * od + i] = StandardNormal.sample(&mut rng);
            }
            for o in 0..ad {
                let mut m = bias[o];
                for i in 0..od {
                    m += w[o * od + i] * batch.obs[k * od + i];
                }
                let e: f32 = StandardNormal.sample(&mut rng);
                batch.actions[k * ad + o] = m + 0.5 * e;
            }
        }
        l.update(j, &batch, &noise);
    }
    for which in [Which::Actor, Which::Behavior] {
        let export = match which {
            Which::Actor => l.actor().unwrap(),
            Which::Behavior => l.behavior(),
        };
        let p = export.linear().unwrap();
        for (g, t) in p.w.iter().zip(&w) {
            assert!(
                (*g - *t as f64).abs() < 0.05,
                "{which:?}: W {:?} vs {w:?}",
                p.w
            );
        }
        for (g, t) in p.b.iter().zip(&bias) {
            assert!((*g - *t as f64).abs() < 0.05, "{which:?}: b {:?}", p.b);
        }
        for ls in export.log_std {
            assert!(
                (ls as f64 - 0.5f64.ln()).abs() < 0.05,
                "{which:?}: log σ {ls}"
            );
        }
    }
}

#[test]
fn unknown_config_keys_are_refused_by_name() {
    let e = TrainConfig::from_toml("tau0 = 10.0\ntau_decy = 0.9\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("tau_decy"), "{e}");
    let e = TrainConfig::from_toml("bc_updates = 10\nvar_window = 1000\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("var_window"), "{e}");
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    for f in [
        "quick.toml",
        "paper-hopper.toml",
        "paper-walker2d.toml",
        "paper-halfcheetah.toml",
    ] {
        TrainConfig::load(&shipped.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
    let paper = TrainConfig::load(&shipped.join("paper-hopper.toml")).unwrap();
    assert_eq!(
        (
            paper.bc_updates,
            paper.tau_every,
            paper.num_critics,
            paper.batch_size
        ),
        (500_000, 10_000, 4, 100)
    );
}

#[test]
fn the_baselines_settings_have_sections_and_their_flat_names_still_read() {
    // Sections, and the round trip through the canonical TOML.
    let c = TrainConfig::from_toml("[cql]\nalpha = 2.0\n[bear]\nsamples = 3\n").unwrap();
    assert_eq!((c.cql.alpha, c.bear.samples, c.bcq.samples), (2.0, 3, 10));
    assert_eq!(TrainConfig::from_toml(&c.to_toml()).unwrap(), c);
    // The flat names of earlier configs: a shared one sets every section that used it, and a
    // flat key beside its section's key wins (a sweep's `set` merged over a base config).
    let c = TrainConfig::from_toml(
        "cql_alpha = 5.0\nbcq_samples = 7\ncrr_samples = 6\n[cql]\nalpha = 2.0\n",
    )
    .unwrap();
    assert_eq!(c.cql.alpha, 5.0);
    assert_eq!((c.bcq.samples, c.bear.samples), (7, 7));
    assert_eq!((c.crr.samples, c.abm.samples), (6, 6));
    // Unknown keys are refused by name in a section too, and in a legacy file.
    let e = TrainConfig::from_toml("[cql]\nalpah = 1.0\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("alpah"), "{e}");
    let e = TrainConfig::from_toml("cql_alpha = 1.0\ntau_decy = 0.9\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("tau_decy"), "{e}");
    // Every config.toml the committed claim runs hold (flat names) still reads, the same
    // as its canonical form.
    let runs = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("docs/results/mujoco-claim/runs/Hopper-v5-a0.6");
    let mut n = 0;
    for e in std::fs::read_dir(&runs).unwrap() {
        let p = e.unwrap().path().join("config.toml");
        if p.exists() {
            let text = std::fs::read_to_string(&p).unwrap();
            assert!(
                text.contains("cql_alpha"),
                "{}: not a flat config",
                p.display()
            );
            let c = TrainConfig::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert_eq!(TrainConfig::from_toml(&c.to_toml()).unwrap(), c);
            n += 1;
        }
    }
    assert!(n >= 15, "{n} committed configs");
}

fn params(l: &Continuation) -> Vec<f32> {
    l.content().floats
}

#[test]
fn fused_engine_equals_burn_autodiff() {
    fused_engine_equals_burn_autodiff_with(TrainConfig::default());
}

/// BC on `a = tanh(W s + c)` (no noise) with `objective`: the RMS error of its exported
/// policy's action on fresh states, and the export.
fn bc_on_a_tanh_mapping(
    objective: anneal_learners::BcObjective,
    policy: anneal_learners::PolicyKind,
) -> (f64, anneal_learners::models::PolicyExport) {
    let (od, ad, b) = (4usize, 2usize, 64usize);
    let cfg = TrainConfig {
        algo: Algo::Bc,
        bc_objective: objective,
        policy,
        policy_hidden: vec![32],
        batch_size: b,
        actor_lr: 1e-2,
        ..TrainConfig::default()
    };
    cfg.validate().expect("a valid config");
    // Saturating on purpose: |W s + c| reaches about 3, where tanh is flat.
    let w = [[1.5f32, -1.0, 0.5, 0.8], [-0.7, 1.2, 1.1, -0.9]];
    let c = [0.3f32, -0.2];
    let target = |s: &[f32]| -> Vec<f32> {
        (0..ad)
            .map(|j| (c[j] + (0..od).map(|i| w[j][i] * s[i]).sum::<f32>()).tanh())
            .collect()
    };
    let mut l = learner(&cfg, Algo::Bc, od, ad, 1, false);
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let mut batch = Batch::new(b, od, ad);
    let noise = Noise::new(b, ad);
    for j in 0..1500u64 {
        crate::util::learners::random_batch(&mut batch, &mut rng);
        for r in 0..b {
            let a = target(&batch.obs[r * od..(r + 1) * od]);
            batch.actions[r * ad..(r + 1) * ad].copy_from_slice(&a);
        }
        l.update(j, &batch, &noise);
    }
    let export = l.actor().expect("BC has π");
    let (mut se, mut n) = (0.0f64, 0usize);
    for _ in 0..500 {
        let s: Vec<f32> = (0..od).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        for (x, y) in export.mean(&s).iter().zip(target(&s)) {
            se += ((x - y) as f64).powi(2);
            n += 1;
        }
    }
    ((se / n as f64).sqrt(), export)
}

#[test]
fn bc_with_the_mse_objective_fits_a_deterministic_tanh_mapping_and_exports_its_tanh() {
    use anneal_learners::{BcObjective, PolicyKind};
    for policy in [PolicyKind::Linear, PolicyKind::Mlp] {
        let (rms, export) = bc_on_a_tanh_mapping(BcObjective::Mse, policy);
        assert!(
            rms < 0.05,
            "{policy:?}: RMS error {rms:.4} of tanh μ(s) against a"
        );
        assert!(export.tanh, "the export acts with tanh μ(s)");
        assert!(
            export.linear().is_none(),
            "a tanh policy is not LinearPolicy's θᵀs + b"
        );
        let back: anneal_learners::models::PolicyExport =
            serde_json::from_str(&serde_json::to_string(&export).unwrap()).unwrap();
        assert_eq!(back, export, "policy.json keeps the tanh");
    }
    // The paper's MLE BC on the same data: a linear Gaussian mean cannot bend into the tanh,
    // and its export has none.
    let (rms, export) = bc_on_a_tanh_mapping(BcObjective::Mle, PolicyKind::Linear);
    assert!(!export.tanh && export.linear().is_some());
    assert!(
        rms > 0.1,
        "a linear mean fits the saturating tanh to RMS {rms:.4}"
    );
}

#[test]
fn the_mse_objective_is_refused_where_pi_must_be_gaussian() {
    use anneal_learners::BcObjective;
    for algo in [Algo::Continuation, Algo::Constant, Algo::Cql, Algo::Crr] {
        let cfg = TrainConfig {
            algo,
            bc_objective: BcObjective::Mse,
            ..TrainConfig::default()
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("an objective of BC alone"), "{algo:?}: {e}");
    }
    // An unknown objective is refused by name when the config is read.
    let e = toml::from_str::<TrainConfig>("algo = \"bc\"\nbc_objective = \"l1\"\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("l1") && e.contains("mse"), "{e}");
    // MLE, the default, writes no key: configs and hashes of earlier runs are unchanged.
    assert!(!TrainConfig::default().to_toml().contains("bc_objective"));
    let mse = TrainConfig {
        algo: Algo::Bc,
        bc_objective: BcObjective::Mse,
        ..TrainConfig::default()
    };
    assert!(mse.to_toml().contains("bc_objective = \"mse\""));
}

#[test]
fn the_pinned_engine_gives_the_same_bits_on_every_path_and_the_same_math() {
    // `--backend fused-pinned`: the critics' sgemm is one FMA chain per element, so the
    // AVX-512, AVX2 and scalar paths (those this CPU has) must train to the same bits, and
    // to burn's autodiff within rounding.
    use anneal_learners::fused::Kernels;
    use anneal_learners::pinned::Path;
    let (od, ad, b) = (5usize, 2usize, 16usize);
    // 24 and 12 units: the lanes' edges and masks of both vector widths are crossed.
    let cfg = across_cloning(TrainConfig::default(), b);
    let on = |kernels: Option<Kernels>| {
        let mut ctx = Ctx::new(&cfg, od, ad, &dev());
        if let Some(k) = kernels {
            ctx.kernels = k;
        }
        let mut l = Continuation::new(ctx, Algo::Continuation, 7, kernels.is_some());
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut batch = Batch::new(b, od, ad);
        let mut noise = Noise::new(b, ad);
        for j in 0..25u64 {
            crate::util::learners::random_batch(&mut batch, &mut rng);
            noise.fill(1, j);
            l.update(j, &batch, &noise);
        }
        params(&l)
    };
    let scalar = on(Some(Kernels::Pinned(Path::Scalar)));
    let mut paths = 0;
    for path in [Path::Avx512, Path::Avx2] {
        if !path.available() {
            continue;
        }
        paths += 1;
        let v = on(Some(Kernels::Pinned(path)));
        let same = v
            .iter()
            .zip(&scalar)
            .all(|(x, y)| x.to_bits() == y.to_bits());
        assert!(same, "{path:?} trains to other bits than the scalar chain");
    }
    assert!(
        paths > 0 || !cfg!(target_arch = "x86_64"),
        "no vector path here"
    );
    let burn = on(None);
    let worst = burn
        .iter()
        .zip(&scalar)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "pinned and burn differ by up to {worst}");
}

#[test]
fn the_ablations_run_the_same_on_both_engines_and_hold_sigma_after_cloning() {
    // The claim's ablations: no KL term in the critics' target, π's log-std held after J.
    let v = -0.3466f64;
    let burn_l = fused_engine_equals_burn_autodiff_with(TrainConfig {
        target_kl: false,
        actor_log_std: Some(v),
        ..TrainConfig::default()
    });
    let ls: Vec<f32> = burn_l
        .pol
        .actor
        .module
        .log_std()
        .inner()
        .into_data()
        .try_into_vec()
        .unwrap();
    assert!(burn_l.pol.actor.module.log_std_fixed());
    assert_eq!(
        ls,
        vec![v as f32; ls.len()],
        "π's log-std is held at {v} after cloning"
    );
    // Without the ablation the same updates move it away from its start during cloning.
    let free = fused_engine_equals_burn_autodiff_with(TrainConfig {
        target_kl: false,
        ..TrainConfig::default()
    });
    let ls: Vec<f32> = free
        .pol
        .actor
        .module
        .log_std()
        .inner()
        .into_data()
        .try_into_vec()
        .unwrap();
    assert!(!free.pol.actor.module.log_std_fixed());
    assert!(
        ls.iter().all(|&x| x != 0.0 && x != v as f32),
        "learned log-std {ls:?}"
    );
}

/// `base` at small shapes (critics 24-12, batch `b`) on a schedule whose 25 updates cross the
/// end of behavior cloning (J = 10) and two τ stages.
fn across_cloning(base: TrainConfig, b: usize) -> TrainConfig {
    TrainConfig {
        bc_updates: 10,
        var_window: 5,
        tau_every: 5,
        tau0: 2.0,
        tau_decay: 0.5,
        critic_hidden: vec![24, 12],
        batch_size: b,
        ..base
    }
}

/// Runs `base` (with small shapes) on both engines across the end of behavior cloning and
/// checks that every figure and parameter agrees; returns the burn learner.
fn fused_engine_equals_burn_autodiff_with(base: TrainConfig) -> Continuation {
    // The same learner twice, one with its critics on the fused engine, on the same batches
    // across the end of behavior cloning (τ = ∞ for the actor, then τ finite in the value).
    let (od, ad, b) = (5usize, 2usize, 16usize);
    let cfg = across_cloning(base, b);
    cfg.validate().expect("a valid config");
    let mut burn_l = learner(&cfg, Algo::Continuation, od, ad, 7, false);
    let mut fused_l = learner(&cfg, Algo::Continuation, od, ad, 7, true);
    assert_eq!(params(&burn_l), params(&fused_l), "same start");
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let mut batch = Batch::new(b, od, ad);
    let mut noise = Noise::new(b, ad);
    for j in 0..25u64 {
        crate::util::learners::random_batch(&mut batch, &mut rng);
        noise.fill(1, j);
        let x = burn_l.update(j, &batch, &noise);
        let y = fused_l.update(j, &batch, &noise);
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
                "update {j}: {name} {u} (burn) vs {v} (fused)"
            );
        }
        let (p, q) = (params(&burn_l), params(&fused_l));
        let worst = p
            .iter()
            .zip(&q)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-4,
            "update {j}: parameters differ by up to {worst}"
        );
    }
    burn_l
}
