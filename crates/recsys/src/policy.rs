//! The softmax recommender `π(a|u) = softmax_a(<A x_u, B y_a> + b_a)` over all movies, with a
//! hand-written forward and backward pass and Adagrad.
//!
//! A batch costs three matrix products (`Z = U Eᵀ`, `∂U = G E`, `∂E = Gᵀ U`, with `U` the
//! batch's user embeddings, `E` every movie's embedding and `G = ∂L/∂Z`) and one softmax per
//! row, in [`crate::kernels`], on one thread; the experiment parallelises over whole runs. `x_u`, `y_a` are 0/1 features
//! ([`crate::features`]), so `A x_u` sums rows of `A`, and the backward pass scatters back.

use crate::features::{Catalog, RewardTable};
use crate::kernels;
use crate::objective::{logit_grad, Method, Sample};
use rand::Rng;

/// A standard normal draw (Box–Muller), to keep the dependency list short.
pub fn normal(rng: &mut impl Rng) -> f32 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// Parameters of a softmax recommender.
#[derive(Debug, Clone, PartialEq)]
pub struct SoftmaxPolicy {
    pub dim: usize,
    /// `[user features × dim]`.
    pub a: Vec<f32>,
    /// `[movie features × dim]`.
    pub b: Vec<f32>,
    /// `[movies]`.
    pub bias: Vec<f32>,
}

/// Scratch buffers of one batch (reused, no allocation per batch).
#[derive(Debug, Default)]
pub struct Workspace {
    e: Vec<f32>,
    u: Vec<f32>,
    z: Vec<f32>,
    lp: Vec<f32>,
    p: Vec<f32>,
    du: Vec<f32>,
    de: Vec<f32>,
}

/// Gradients, shaped like the parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Grads {
    pub a: Vec<f32>,
    pub b: Vec<f32>,
    pub bias: Vec<f32>,
}

impl SoftmaxPolicy {
    /// Embeddings drawn from `N(0, init_std²)`, biases 0.
    pub fn new(cat: &Catalog, dim: usize, init_std: f32, rng: &mut impl Rng) -> Self {
        let a = (0..cat.users.n_cols() * dim)
            .map(|_| init_std * normal(rng))
            .collect();
        let b = (0..cat.items.n_cols() * dim)
            .map(|_| init_std * normal(rng))
            .collect();
        SoftmaxPolicy {
            dim,
            a,
            b,
            bias: vec![0.0; cat.n_items()],
        }
    }

    pub fn zero_grads(&self) -> Grads {
        Grads {
            a: vec![0.0; self.a.len()],
            b: vec![0.0; self.b.len()],
            bias: vec![0.0; self.bias.len()],
        }
    }

    /// Every movie's embedding `B y_a`, transposed: `Eᵀ [dim × movies]`.
    pub fn item_embeddings_t(&self, cat: &Catalog, out: &mut Vec<f32>) {
        let (d, n) = (self.dim, cat.n_items());
        out.clear();
        out.resize(d * n, 0.0);
        for j in 0..n {
            for &f in cat.items.row(j) {
                let src = &self.b[f as usize * d..(f as usize + 1) * d];
                for (k, &x) in src.iter().enumerate() {
                    out[k * n + j] += x;
                }
            }
        }
    }

    /// The embeddings `A x_u` of `users`, `[users × dim]`.
    pub fn user_embeddings(&self, cat: &Catalog, users: &[u32], out: &mut Vec<f32>) {
        let d = self.dim;
        out.clear();
        out.resize(users.len() * d, 0.0);
        for (row, &u) in out.chunks_exact_mut(d).zip(users) {
            for &f in cat.users.row(u as usize) {
                let src = &self.a[f as usize * d..(f as usize + 1) * d];
                row.iter_mut().zip(src).for_each(|(o, s)| *o += s);
            }
        }
    }

    /// Logits of `users` over all movies, `[users × movies]`, given `Eᵀ`.
    fn logits_with(
        &self,
        cat: &Catalog,
        et: &[f32],
        users: &[u32],
        u: &mut Vec<f32>,
        z: &mut Vec<f32>,
    ) {
        self.user_embeddings(cat, users, u);
        z.clear();
        z.resize(users.len() * cat.n_items(), 0.0);
        kernels::logits(u, et, &self.bias, self.dim, z);
    }

    /// Logits of `users` over all movies, `[users × movies]`.
    pub fn logits(&self, cat: &Catalog, users: &[u32]) -> Vec<f32> {
        let mut et = Vec::new();
        self.item_embeddings_t(cat, &mut et);
        let (mut u, mut z) = (Vec::new(), Vec::new());
        self.logits_with(cat, &et, users, &mut u, &mut z);
        z
    }

    /// `log π(·|u)` for `users`, `[users × movies]`.
    pub fn log_probs(&self, cat: &Catalog, users: &[u32]) -> Vec<f32> {
        let n = cat.n_items();
        let z = self.logits(cat, users);
        let mut out = vec![0.0; z.len()];
        let mut p = vec![0.0; n];
        for (zr, or) in z.chunks_exact(n).zip(out.chunks_exact_mut(n)) {
            kernels::softmax_row(zr, or, &mut p);
        }
        out
    }

    /// The mean loss of `batch` under `method` (at KL weight `tau`) and its gradient, written
    /// into `grads` (overwritten). `log_beta` is `[users × movies]` of the logging policy,
    /// indexed by `Sample::user`, needed by [`Method::Ours`].
    #[allow(clippy::too_many_arguments)]
    pub fn batch_grad(
        &self,
        cat: &Catalog,
        batch: &[Sample],
        method: Method,
        tau: f32,
        log_beta: Option<&[f32]>,
        ws: &mut Workspace,
        grads: &mut Grads,
    ) -> f64 {
        let (n, d, bs) = (cat.n_items(), self.dim, batch.len());
        assert!(bs > 0, "empty batch");
        let users: Vec<u32> = batch.iter().map(|s| s.user).collect();
        self.item_embeddings_t(cat, &mut ws.e);
        let Workspace {
            e: et,
            u,
            z,
            lp,
            p,
            du,
            de: det,
        } = ws;
        self.logits_with(cat, et, &users, u, z);
        lp.resize(n, 0.0);
        p.resize(n, 0.0);
        let scale = 1.0 / bs as f32;
        let mut loss = 0.0;
        // z becomes G = ∂L/∂Z row by row.
        for (s, zr) in batch.iter().zip(z.chunks_exact_mut(n)) {
            kernels::softmax_row(zr, lp, p);
            let lb = if method.needs_log_beta() {
                log_beta.map(|t| &t[s.user as usize * n..(s.user as usize + 1) * n])
            } else {
                None
            };
            loss += logit_grad(method, lp, p, s, tau, lb, zr);
            zr.iter_mut().for_each(|g| *g *= scale);
        }
        let g = &*z;
        // ∂bias = column sums of G.
        grads.bias.fill(0.0);
        for gr in g.chunks_exact(n) {
            grads.bias.iter_mut().zip(gr).for_each(|(o, x)| *o += x);
        }
        // ∂U = G E  [bs × d];  ∂Eᵀ = (Gᵀ U)ᵀ  [d × n].
        du.clear();
        du.resize(bs * d, 0.0);
        kernels::grad_users(g, et, n, d, du);
        det.clear();
        det.resize(d * n, 0.0);
        kernels::grad_items(g, u, n, d, det);
        // Scatter to the feature rows.
        grads.a.fill(0.0);
        for (row, &uid) in du.chunks_exact(d).zip(&users) {
            for &f in cat.users.row(uid as usize) {
                let dst = &mut grads.a[f as usize * d..(f as usize + 1) * d];
                dst.iter_mut().zip(row).for_each(|(o, x)| *o += x);
            }
        }
        grads.b.fill(0.0);
        for j in 0..n {
            for &f in cat.items.row(j) {
                let dst = &mut grads.b[f as usize * d..(f as usize + 1) * d];
                for (k, o) in dst.iter_mut().enumerate() {
                    *o += det[k * n + j];
                }
            }
        }
        loss / bs as f64
    }

    /// Mean loss of `batch` only (no gradient); for finite differences.
    pub fn batch_loss(
        &self,
        cat: &Catalog,
        batch: &[Sample],
        method: Method,
        tau: f32,
        log_beta: Option<&[f32]>,
    ) -> f64 {
        let n = cat.n_items();
        let users: Vec<u32> = batch.iter().map(|s| s.user).collect();
        let lp = self.log_probs(cat, &users);
        let mut g = vec![0.0; n];
        let mut loss = 0.0;
        for (s, lr) in batch.iter().zip(lp.chunks_exact(n)) {
            let p: Vec<f32> = lr.iter().map(|l| l.exp()).collect();
            let lb = log_beta.map(|t| &t[s.user as usize * n..(s.user as usize + 1) * n]);
            loss += logit_grad(method, lr, &p, s, tau, lb, &mut g);
        }
        loss / batch.len() as f64
    }
}

/// Adagrad (Duchi et al. 2011): `acc += g²; θ −= lr g / (√acc + ε)`, ε = 1e-10, the
/// accumulators starting at `init_acc` (TensorFlow: 0.1, which makes the first steps of small
/// gradients plain SGD with lr/√0.1; Duchi et al. and PyTorch: 0, a step of lr per coordinate
/// at once).
#[derive(Debug, Clone)]
pub struct Adagrad {
    pub lr: f32,
    acc: Grads,
}

const ADAGRAD_EPS: f32 = 1e-10;

impl Adagrad {
    pub fn new(policy: &SoftmaxPolicy, lr: f32, init_acc: f32) -> Self {
        let mut acc = policy.zero_grads();
        acc.a.fill(init_acc);
        acc.b.fill(init_acc);
        acc.bias.fill(init_acc);
        Adagrad { lr, acc }
    }
    pub fn step(&mut self, policy: &mut SoftmaxPolicy, g: &Grads) {
        let lr = self.lr;
        let upd = |p: &mut [f32], acc: &mut [f32], g: &[f32]| {
            for ((p, a), &g) in p.iter_mut().zip(acc.iter_mut()).zip(g) {
                if g != 0.0 {
                    *a += g * g;
                    *p -= lr * g / (a.sqrt() + ADAGRAD_EPS);
                }
            }
        };
        upd(&mut policy.a, &mut self.acc.a, &g.a);
        upd(&mut policy.b, &mut self.acc.b, &g.b);
        upd(&mut policy.bias, &mut self.acc.bias, &g.bias);
    }
}

/// Indices of the `k` largest of `scores`, best first; ties go to the lower index.
pub fn top_k(scores: &[f32], k: usize, out: &mut Vec<usize>) {
    out.clear();
    let k = k.min(scores.len());
    if k == 0 {
        return;
    }
    // A small sorted buffer: n·k worst case, about n comparisons in practice.
    for (j, &s) in scores.iter().enumerate() {
        if out.len() == k && !(s > scores[out[k - 1]]) {
            continue;
        }
        let pos = out.iter().position(|&i| s > scores[i]).unwrap_or(out.len());
        if out.len() == k {
            out.pop();
        }
        out.insert(pos, j);
    }
}

/// Users per chunk when scoring many users at once.
const EVAL_CHUNK: usize = 256;

/// Precision at `k` of the top-`k` movies by `π(·|u)` (the logits' order): the mean over
/// `users` of the fraction of those movies with positive feedback (its expectation under
/// Bernoulli feedback: the mean of their probabilities).
pub fn precision_at_k(
    policy: &SoftmaxPolicy,
    cat: &Catalog,
    rewards: &RewardTable,
    users: &[u32],
    k: usize,
) -> f64 {
    if users.is_empty() {
        return 0.0;
    }
    let n = cat.n_items();
    let mut e = Vec::new();
    policy.item_embeddings_t(cat, &mut e);
    let (mut u, mut z, mut top) = (Vec::new(), Vec::new(), Vec::new());
    let mut hits = 0f64;
    for chunk in users.chunks(EVAL_CHUNK) {
        policy.logits_with(cat, &e, chunk, &mut u, &mut z);
        for (&uid, zr) in chunk.iter().zip(z.chunks_exact(n)) {
            top_k(zr, k, &mut top);
            let row = rewards.row(uid as usize);
            hits += top.iter().map(|&j| row[j] as f64).sum::<f64>();
        }
    }
    hits / (users.len() * k.min(n)) as f64
}

/// Precision at `k` of one list of movies recommended to every user (a non-personalised
/// recommender).
pub fn list_precision(rewards: &RewardTable, movies: &[usize], users: &[u32]) -> f64 {
    if users.is_empty() || movies.is_empty() {
        return 0.0;
    }
    let hits: f64 = users
        .iter()
        .map(|&u| {
            let row = rewards.row(u as usize);
            movies.iter().map(|&j| row[j] as f64).sum::<f64>()
        })
        .sum();
    hits / (users.len() * movies.len()) as f64
}

/// Expected reward `mean_u Σ_a π(a|u) r(u, a)` of sampling from the policy.
pub fn expected_reward(
    policy: &SoftmaxPolicy,
    cat: &Catalog,
    rewards: &RewardTable,
    users: &[u32],
) -> f64 {
    let n = cat.n_items();
    let mut total = 0.0;
    for chunk in users.chunks(EVAL_CHUNK) {
        let lp = policy.log_probs(cat, chunk);
        for (&uid, lr) in chunk.iter().zip(lp.chunks_exact(n)) {
            let row = rewards.row(uid as usize);
            total += lr
                .iter()
                .zip(row)
                .map(|(&l, &r)| r as f64 * (l as f64).exp())
                .sum::<f64>();
        }
    }
    total / users.len().max(1) as f64
}
