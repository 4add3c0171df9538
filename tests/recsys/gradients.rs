//! The hand-written backward passes against finite differences, and the small metrics
//! (KL, precision@k, AUC) against direct computations.
#![allow(clippy::needless_range_loop)]

use anneal_recsys::objective::{add_kl_grad, kl, logit_grad, Method, Sample};
use anneal_recsys::policy::{precision_at_k, top_k, SoftmaxPolicy, Workspace};
use anneal_recsys::simulator::auc;
use anneal_recsys::{Catalog, RewardTable, SparseRows};
use rand::{rngs::StdRng, SeedableRng};

/// 4 users with demographic-like shared features, 6 movies with genres.
fn tiny_catalog() -> Catalog {
    // user features: 2 groups + 4 ids = 6 columns
    let users = SparseRows::new(vec![vec![0, 2], vec![0, 3], vec![1, 4], vec![1, 5]], 6);
    // item features: 3 genres + 6 ids = 9 columns
    let items = SparseRows::new(
        vec![
            vec![0, 3],
            vec![0, 1, 4],
            vec![5],
            vec![1, 6],
            vec![2, 7],
            vec![0, 2, 8],
        ],
        9,
    );
    Catalog { users, items }
}

fn tiny_batch() -> Vec<Sample> {
    vec![
        Sample {
            user: 0,
            action: 1,
            reward: 1.0,
            beta: 0.2,
        },
        Sample {
            user: 1,
            action: 4,
            reward: 1.0,
            beta: 0.05,
        },
        Sample {
            user: 2,
            action: 0,
            reward: 0.0,
            beta: 0.3,
        },
        Sample {
            user: 3,
            action: 5,
            reward: 1.0,
            beta: 0.1,
        },
        Sample {
            user: 0,
            action: 2,
            reward: 1.0,
            beta: 0.25,
        },
    ]
}

/// A fixed "behavior" distribution over the 6 movies for each of the 4 users.
fn tiny_log_beta(cat: &Catalog) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(11);
    let beta = SoftmaxPolicy::new(cat, 3, 0.8, &mut rng);
    beta.log_probs(cat, &[0, 1, 2, 3])
}

/// f64 probabilities of `users` under `p`, straight from the parameters.
fn probs_f64(p: &SoftmaxPolicy, cat: &Catalog, user: usize) -> Vec<f64> {
    let d = p.dim;
    let mut u = vec![0.0f64; d];
    for &f in cat.users.row(user) {
        for k in 0..d {
            u[k] += p.a[f as usize * d + k] as f64;
        }
    }
    let z: Vec<f64> = (0..cat.n_items())
        .map(|j| {
            let mut e = vec![0.0f64; d];
            for &f in cat.items.row(j) {
                for k in 0..d {
                    e[k] += p.b[f as usize * d + k] as f64;
                }
            }
            (0..d).map(|k| u[k] * e[k]).sum::<f64>() + p.bias[j] as f64
        })
        .collect();
    let m = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let s: f64 = z.iter().map(|x| (x - m).exp()).sum();
    z.iter().map(|x| (x - m).exp() / s).collect()
}

/// `mean_i r_i π(a_i|s_i) / β_i`, the importance-weighted return, in f64.
fn ips_return(p: &SoftmaxPolicy, cat: &Catalog, batch: &[Sample]) -> f64 {
    batch
        .iter()
        .map(|s| {
            let pi = probs_f64(p, cat, s.user as usize);
            s.reward as f64 * pi[s.action as usize] / s.beta as f64
        })
        .sum::<f64>()
        / batch.len() as f64
}

/// `mean_i KL(π(·|s_i) ‖ β(·|s_i))` by a direct sum over probabilities, in f64.
fn mean_kl(p: &SoftmaxPolicy, cat: &Catalog, batch: &[Sample], lb: &[f32]) -> f64 {
    let n = cat.n_items();
    batch
        .iter()
        .map(|s| {
            let pi = probs_f64(p, cat, s.user as usize);
            (0..n)
                .map(|j| {
                    let q = (lb[s.user as usize * n + j] as f64).exp();
                    pi[j] * (pi[j] / q).ln()
                })
                .sum::<f64>()
        })
        .sum::<f64>()
        / batch.len() as f64
}

/// Central differences of `f` over every parameter of `p`, in the order a, b, bias.
fn finite_diff(p: &SoftmaxPolicy, f: &dyn Fn(&SoftmaxPolicy) -> f64) -> Vec<f64> {
    let eps = 1e-3f32;
    let mut out = Vec::new();
    for which in 0..3 {
        let len = [p.a.len(), p.b.len(), p.bias.len()][which];
        for i in 0..len {
            let mut q = p.clone();
            let slot = |q: &mut SoftmaxPolicy| -> *mut f32 {
                match which {
                    0 => &mut q.a[i],
                    1 => &mut q.b[i],
                    _ => &mut q.bias[i],
                }
            };
            let x = unsafe { *slot(&mut q) };
            unsafe { *slot(&mut q) = x + eps };
            let up = f(&q);
            unsafe { *slot(&mut q) = x - eps };
            let down = f(&q);
            out.push((up - down) / (2.0 * eps as f64));
        }
    }
    out
}

fn analytic(
    p: &SoftmaxPolicy,
    cat: &Catalog,
    batch: &[Sample],
    method: Method,
    tau: f32,
    lb: Option<&[f32]>,
) -> Vec<f64> {
    let mut g = p.zero_grads();
    let mut ws = Workspace::default();
    p.batch_grad(cat, batch, method, tau, lb, &mut ws, &mut g);
    g.a.iter()
        .chain(&g.b)
        .chain(&g.bias)
        .map(|&x| x as f64)
        .collect()
}

fn assert_close(an: &[f64], fd: &[f64], what: &str) {
    assert_eq!(an.len(), fd.len());
    let scale = fd.iter().map(|x| x.abs()).fold(0.0, f64::max);
    assert!(scale > 1e-3, "{what}: the gradient is trivially small");
    for (i, (a, f)) in an.iter().zip(fd).enumerate() {
        assert!(
            (a - f).abs() <= 2e-3 * scale + 1e-2 * f.abs(),
            "{what}: parameter {i}: analytic {a}, finite difference {f}"
        );
    }
}

fn policy(cat: &Catalog) -> SoftmaxPolicy {
    let mut rng = StdRng::seed_from_u64(3);
    let mut p = SoftmaxPolicy::new(cat, 3, 0.6, &mut rng);
    for (j, b) in p.bias.iter_mut().enumerate() {
        *b = 0.1 * j as f32 - 0.2;
    }
    p
}

#[test]
fn ips_surrogate_gradient_is_the_importance_weighted_return_gradient() {
    let cat = tiny_catalog();
    let p = policy(&cat);
    let batch = tiny_batch();
    // The surrogate's loss is −mean sg(π/β) r log π; its gradient must be −∇ mean π r/β.
    let an: Vec<f64> = analytic(&p, &cat, &batch, Method::Ips, 0.0, None)
        .iter()
        .map(|g| -g)
        .collect();
    let fd = finite_diff(&p, &|q| ips_return(q, &cat, &batch));
    assert_close(&an, &fd, "IPS");
}

#[test]
fn ours_gradient_is_ips_minus_tau_kl_gradient() {
    let cat = tiny_catalog();
    let p = policy(&cat);
    let batch = tiny_batch();
    let lb = tiny_log_beta(&cat);
    let tau = 0.7;
    let an = analytic(&p, &cat, &batch, Method::Ours, tau, Some(&lb));
    let fd = finite_diff(&p, &|q| {
        -ips_return(q, &cat, &batch) + tau as f64 * mean_kl(q, &cat, &batch, &lb)
    });
    assert_close(&an, &fd, "Ours");
    // And its reported loss is the same objective.
    let loss = p.batch_loss(&cat, &batch, Method::Ours, tau, Some(&lb));
    let direct = -ips_return(&p, &cat, &batch) + tau as f64 * mean_kl(&p, &cat, &batch, &lb);
    assert!((loss - direct).abs() < 1e-4, "{loss} vs {direct}");
}

#[test]
fn cross_entropy_gradient_matches_finite_differences() {
    let cat = tiny_catalog();
    let p = policy(&cat);
    let batch = tiny_batch();
    let an = analytic(&p, &cat, &batch, Method::CrossEntropy, 0.0, None);
    let fd = finite_diff(&p, &|q| {
        -batch
            .iter()
            .map(|s| s.reward as f64 * probs_f64(q, &cat, s.user as usize)[s.action as usize].ln())
            .sum::<f64>()
            / batch.len() as f64
    });
    assert_close(&an, &fd, "Cross-Entropy");
}

#[test]
fn categorical_kl_matches_a_direct_sum_and_its_gradient_finite_differences() {
    let z = [0.3f32, -1.2, 2.0, 0.0, 0.7];
    let q = [0.1f64, 0.3, 0.2, 0.25, 0.15];
    let log_q: Vec<f32> = q.iter().map(|x| x.ln() as f32).collect();
    let softmax = |z: &[f32]| -> Vec<f64> {
        let m = z.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
        let s: f64 = z.iter().map(|&x| (x as f64 - m).exp()).sum();
        z.iter().map(|&x| (x as f64 - m).exp() / s).collect()
    };
    let direct = |z: &[f32]| -> f64 {
        let p = softmax(z);
        p.iter().zip(&q).map(|(p, q)| p * (p / q).ln()).sum()
    };
    let p = softmax(&z);
    let log_p: Vec<f32> = p.iter().map(|x| x.ln() as f32).collect();
    let pf: Vec<f32> = p.iter().map(|&x| x as f32).collect();
    assert!((kl(&log_p, &log_q) - direct(&z)).abs() < 1e-6);
    // KL(p ‖ p) = 0 and KL ≥ 0.
    assert!(kl(&log_p, &log_p).abs() < 1e-7);
    assert!(kl(&log_q, &log_p) > 0.0);
    let mut g = vec![0.0f32; 5];
    add_kl_grad(&pf, &log_p, &log_q, 1.0, &mut g);
    for j in 0..5 {
        let (mut up, mut dn) = (z, z);
        up[j] += 1e-3;
        dn[j] -= 1e-3;
        let fd = (direct(&up) - direct(&dn)) / 2e-3;
        assert!(
            (g[j] as f64 - fd).abs() < 1e-4,
            "∂KL/∂z_{j}: {} vs {fd}",
            g[j]
        );
    }
    // Through logit_grad: Ours with r = 0 is τ KL alone.
    let s = Sample {
        user: 0,
        action: 2,
        reward: 0.0,
        beta: 0.2,
    };
    let mut g2 = vec![0.0f32; 5];
    let loss = logit_grad(Method::Ours, &log_p, &pf, &s, 0.5, Some(&log_q), &mut g2);
    assert!((loss - 0.5 * direct(&z)).abs() < 1e-6);
    for j in 0..5 {
        assert!((g2[j] - 0.5 * g[j]).abs() < 1e-7);
    }
}

#[test]
fn precision_at_10_on_a_hand_made_case() {
    // 2 users × 12 movies, ids only; logits set through the biases and user embeddings.
    let cat = Catalog::ids_only(2, 12);
    let mut rng = StdRng::seed_from_u64(0);
    let mut p = SoftmaxPolicy::new(&cat, 1, 0.0, &mut rng);
    // Movie scores: bias j for movie j (so the top-10 are movies 2..=11) for user 0; user 1
    // flips them with its embedding: a[1] = -3 and b[j] = j so logits = j - 3j = -2j.
    for j in 0..12 {
        p.bias[j] = j as f32;
        p.b[j] = j as f32;
    }
    p.a[0] = 0.0;
    p.a[1] = -3.0;
    // User 0 likes movies 0..6 (top-10 = 2..=11 hits 2,3,4,5 → 4/10); user 1 likes 0..6
    // (top-10 = 0..=9 hits 0..=5 → 6/10).
    let mut data = vec![0u8; 24];
    for j in 0..6 {
        data[j] = 1;
        data[12 + j] = 1;
    }
    let r = RewardTable::binary(2, 12, &data);
    assert!((precision_at_k(&p, &cat, &r, &[0], 10) - 0.4).abs() < 1e-12);
    assert!((precision_at_k(&p, &cat, &r, &[1], 10) - 0.6).abs() < 1e-12);
    assert!((precision_at_k(&p, &cat, &r, &[0, 1], 10) - 0.5).abs() < 1e-12);
    // top_k orders best first, ties to the lower index.
    let mut out = Vec::new();
    top_k(&[1.0, 3.0, 3.0, 0.5, 2.0], 3, &mut out);
    assert_eq!(out, vec![1, 2, 4]);
    top_k(&[1.0, 2.0], 10, &mut out);
    assert_eq!(out, vec![1, 0]);
}

#[test]
fn auc_counts_ties_half() {
    assert_eq!(auc(&[(0.1, false), (0.9, true)]), 1.0);
    assert_eq!(auc(&[(0.9, false), (0.1, true)]), 0.0);
    assert_eq!(auc(&[(0.5, false), (0.5, true)]), 0.5);
    let v = auc(&[(0.1, false), (0.4, true), (0.5, false), (0.8, true)]);
    assert!((v - 0.75).abs() < 1e-12, "{v}");
}
