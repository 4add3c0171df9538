//! The fused CPU engine of the critic ensemble: the same computation as
//! [`CriticEnsemble`](crate::models::CriticEnsemble) trained through burn's autodiff and Adam,
//! written out by hand so that one update makes the fewest and largest kernel calls.
//!
//! Why: at the paper's sizes (batch 100, K = 4, 400-300) a burn-flex update spends most of its
//! time outside arithmetic (broadcast matmuls, a tape, one allocation per elementwise op);
//! `anneal bench train` measures both. Here every buffer is allocated once, each layer is one
//! sgemm call (the `gemm` crate, which burn-flex also uses) with bias and ReLU fused into the
//! passes around it, the backward pass computes only the gradients that are needed (weights
//! for the critic loss, the action input for the actor), Adam and Polyak averaging are single
//! loops, and the K critics run in parallel on rayon's pool.
//!
//! The math, per critic k with layers `z_l = h_{l−1} W_l + b_l`, `h_l = relu(z_l)` (last layer
//! linear): the critic loss is `Σ_k mean_b (q_kb − y_b)²`, so `∂L/∂q_kb = 2 (q_kb − y_b) / B`;
//! `∂W_l = h_{l−1}ᵀ ∂z_l`, `∂b_l = Σ_b ∂z_l`, `∂z_{l−1} = (∂z_l W_lᵀ) ⊙ [h_{l−1} > 0]`. Adam is
//! burn's (= PyTorch's): `p −= lr · m̂ / (√v̂ + ε)`. The test
//! `fused_engine_equals_burn_autodiff` checks all of it against the burn path.

use crate::models::CriticEnsemble;
use burn::module::Param;
use burn::prelude::*;
use rayon::prelude::*;

/// Adam's constants (burn's defaults for β; ε from the config).
#[derive(Debug, Clone, Copy)]
pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

/// One critic: weights `[in, out]` row-major per layer, its target copy, Adam moments,
/// gradients and the activations of the last forward pass.
#[derive(Clone)]
struct Critic {
    w: Vec<Vec<f32>>,
    b: Vec<Vec<f32>>,
    tw: Vec<Vec<f32>>,
    tb: Vec<Vec<f32>>,
    mw: Vec<Vec<f32>>,
    vw: Vec<Vec<f32>>,
    mb: Vec<Vec<f32>>,
    vb: Vec<Vec<f32>>,
    gw: Vec<Vec<f32>>,
    gb: Vec<Vec<f32>>,
    /// Activations `[B, out_l]` of each layer (after ReLU, except the last).
    h: Vec<Vec<f32>>,
    /// Gradient scratch `[B, out_l]`.
    dz: Vec<Vec<f32>>,
    /// ∂q/∂x of the actor pass `[B, in_0]`.
    dx: Vec<f32>,
    kernels: Kernels,
}

/// The sgemm the engine calls: the `gemm` crate's (the default: its fastest kernel for this
/// CPU, whose bits follow the CPU), or the pinned one (`crate::pinned`: one FMA chain per
/// element, the same bits on every x86-64 CPU with AVX2 and FMA; `--backend fused-pinned`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kernels {
    #[default]
    Gemm,
    /// On the given path; `Kernels::pinned()` takes this CPU's widest.
    Pinned(crate::pinned::Path),
}

impl Kernels {
    /// The pinned kernels on this CPU's widest path.
    pub fn pinned() -> Kernels {
        Kernels::Pinned(crate::pinned::Path::detect())
    }
}

/// `dst[m×n] (+)= a[m×k] · b[k×n]`, row-major `dst`, strides given for `a` and `b`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn mm(
    kernels: Kernels,
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: &[f32],
    a_rs: isize,
    a_cs: isize,
    b: &[f32],
    b_rs: isize,
    b_cs: isize,
) {
    debug_assert!(dst.len() >= m * n);
    if let Kernels::Pinned(path) = kernels {
        return crate::pinned::mm(path, m, n, k, dst, accumulate, a, a_rs, a_cs, b, b_rs, b_cs);
    }
    // SAFETY: the slices cover the strided ranges (checked by the callers' shapes).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            if accumulate { 1.0f32 } else { 0.0 },
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The sgemm rate this engine can reach on one core: GFLOP/s of `[m×k]·[k×n]` products
/// through the same kernel, best of `reps` timings of `iters` products (warm cache). The
/// machine's peak for the critics' shapes is this × the cores (`anneal bench train` prints it
/// beside the achieved rate).
pub fn sgemm_gflops(
    kernels: Kernels,
    m: usize,
    n: usize,
    k: usize,
    iters: usize,
    reps: usize,
) -> f64 {
    let a: Vec<f32> = (0..m * k).map(|i| ((i % 7) as f32 - 3.0) * 0.01).collect();
    let b: Vec<f32> = (0..k * n).map(|i| ((i % 5) as f32 - 2.0) * 0.01).collect();
    let mut c = vec![0f32; m * n];
    let run = |c: &mut [f32]| {
        mm(
            kernels, m, n, k, c, false, &a, k as isize, 1, &b, n as isize, 1,
        );
    };
    for _ in 0..iters.min(20) {
        run(&mut c);
    }
    let mut best = f64::INFINITY;
    for _ in 0..reps.max(1) {
        let t = std::time::Instant::now();
        for _ in 0..iters.max(1) {
            run(&mut c);
        }
        best = best.min(t.elapsed().as_secs_f64() / iters.max(1) as f64);
    }
    std::hint::black_box(&c);
    2.0 * (m * n * k) as f64 / best / 1e9
}

impl Critic {
    /// Room for `rows` rows in the activation and gradient buffers (they only grow: a
    /// baseline's proposal batches are larger than the data's, and each size recurs).
    fn reserve(&mut self, rows: usize, sizes: &[usize]) {
        for (l, &o) in sizes[1..].iter().enumerate() {
            if self.h[l].len() < rows * o {
                self.h[l].resize(rows * o, 0.0);
                self.dz[l].resize(rows * o, 0.0);
            }
        }
        if self.dx.len() < rows * sizes[0] {
            self.dx.resize(rows * sizes[0], 0.0);
        }
    }

    /// Forward pass of `x [B, in_0]` through (online or target) weights; fills `h`.
    fn forward(&mut self, x: &[f32], bsz: usize, sizes: &[usize], target: bool) {
        self.reserve(bsz, sizes);
        let layers = sizes.len() - 1;
        for l in 0..layers {
            let (inp, out) = (sizes[l], sizes[l + 1]);
            let (w, b) = if target {
                (&self.tw[l], &self.tb[l])
            } else {
                (&self.w[l], &self.b[l])
            };
            let (prev, rest) = self.h.split_at_mut(l);
            let dst = &mut rest[0];
            for r in 0..bsz {
                dst[r * out..(r + 1) * out].copy_from_slice(b);
            }
            let a: &[f32] = if l == 0 { x } else { &prev[l - 1] };
            mm(
                self.kernels,
                bsz,
                out,
                inp,
                dst,
                true,
                a,
                inp as isize,
                1,
                w,
                out as isize,
                1,
            );
            if l + 1 < layers {
                for v in dst[..bsz * out].iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
    }

    /// Backward from `∂/∂q = dq` at the `bsz` rows of the last forward pass (in `dz[last]`):
    /// the weight gradients from its first `wrows` rows (none when 0), and `∂/∂x` of rows
    /// `from..bsz` into `dx` when `input = Some(from)`. One pass can so serve the critic loss
    /// (the data's rows) and the actor's input gradient (π's rows) together.
    fn backward(
        &mut self,
        x: &[f32],
        bsz: usize,
        sizes: &[usize],
        wrows: usize,
        input: Option<usize>,
    ) {
        let layers = sizes.len() - 1;
        for l in (0..layers).rev() {
            let (inp, out) = (sizes[l], sizes[l + 1]);
            if wrows > 0 {
                let a: &[f32] = if l == 0 { x } else { &self.h[l - 1] };
                // ∂W = aᵀ ∂z: [inp × out] = [inp × B] · [B × out].
                mm(
                    self.kernels,
                    inp,
                    out,
                    wrows,
                    &mut self.gw[l],
                    false,
                    a,
                    1,
                    inp as isize,
                    &self.dz[l],
                    out as isize,
                    1,
                );
                let gb = &mut self.gb[l];
                gb.fill(0.0);
                for r in 0..wrows {
                    for (g, d) in gb.iter_mut().zip(&self.dz[l][r * out..(r + 1) * out]) {
                        *g += d;
                    }
                }
            }
            if l > 0 {
                // ∂h_{l−1} = ∂z_l W_lᵀ, then the ReLU mask of h_{l−1}.
                let (lo, hi) = self.dz.split_at_mut(l);
                let dprev = &mut lo[l - 1];
                mm(
                    self.kernels,
                    bsz,
                    inp,
                    out,
                    dprev,
                    false,
                    &hi[0],
                    out as isize,
                    1,
                    &self.w[l],
                    1,
                    out as isize,
                );
                // A select, not a branch, so that the loop vectorises.
                for (d, h) in dprev[..bsz * inp].iter_mut().zip(&self.h[l - 1]) {
                    *d = if *h > 0.0 { *d } else { 0.0 };
                }
            } else if let Some(from) = input {
                mm(
                    self.kernels,
                    bsz - from,
                    inp,
                    out,
                    &mut self.dx,
                    false,
                    &self.dz[0][from * out..],
                    out as isize,
                    1,
                    &self.w[0],
                    1,
                    out as isize,
                );
            }
        }
    }

    fn adam(&mut self, opt: &Adam, step: u64) {
        let t = step as i32;
        let bc2 = (1.0 - opt.beta2.powi(t)).sqrt();
        let factor = bc2 / (1.0 - opt.beta1.powi(t));
        let eps = opt.eps * bc2;
        let c = AdamStep {
            b1: opt.beta1,
            b2: opt.beta2,
            lr: opt.lr,
            factor,
            eps,
        };
        let upd = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| c.run(p, g, m, v);
        for l in 0..self.w.len() {
            upd(
                &mut self.w[l],
                &self.gw[l],
                &mut self.mw[l],
                &mut self.vw[l],
            );
            upd(
                &mut self.b[l],
                &self.gb[l],
                &mut self.mb[l],
                &mut self.vb[l],
            );
        }
    }

    fn polyak(&mut self, rho: f32) {
        for l in 0..self.w.len() {
            polyak_into(&mut self.tw[l], &self.w[l], rho);
            polyak_into(&mut self.tb[l], &self.b[l], rho);
        }
    }
}

/// One Adam step's constants (bias corrections folded into `factor` and `eps`).
#[derive(Clone, Copy)]
struct AdamStep {
    b1: f32,
    b2: f32,
    lr: f32,
    factor: f32,
    eps: f32,
}

impl AdamStep {
    #[inline(always)]
    fn body(self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        let n = p.len();
        let (g, m, v) = (&g[..n], &mut m[..n], &mut v[..n]);
        for i in 0..n {
            let gi = g[i];
            let mi = self.b1 * m[i] + (1.0 - self.b1) * gi;
            let vi = self.b2 * v[i] + (1.0 - self.b2) * gi * gi;
            m[i] = mi;
            v[i] = vi;
            p[i] -= self.lr * (mi * self.factor) / (vi.sqrt() + self.eps);
        }
    }

    /// The same loop compiled for AVX2 where the CPU has it (8 lanes instead of SSE's 4).
    /// No FMA is formed (Rust contracts no float ops), so the bits are the SSE loop's.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn body_avx2(self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        self.body(p, g, m, v)
    }

    fn run(self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked above).
            return unsafe { self.body_avx2(p, g, m, v) };
        }
        self.body(p, g, m, v)
    }
}

/// `t ← (1 − ρ) t + ρ o`, on AVX2 where the CPU has it (the same bits as without).
fn polyak_into(t: &mut [f32], o: &[f32], rho: f32) {
    #[inline(always)]
    fn body(t: &mut [f32], o: &[f32], rho: f32) {
        for (t, o) in t.iter_mut().zip(o) {
            *t = (1.0 - rho) * *t + rho * o;
        }
    }
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn body_avx2(t: &mut [f32], o: &[f32], rho: f32) {
        body(t, o, rho)
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above).
        return unsafe { body_avx2(t, o, rho) };
    }
    body(t, o, rho)
}

/// One critic's TD loss `mean_b (q_b − y_b)²` over the rows of `y`, and its gradient by the
/// critic's outputs into `dq` (`2 (q_b − y_b) / B`).
pub fn td_loss_grad(q: &[f32], y: &[f32], dq: &mut [f32]) -> f64 {
    let b = y.len();
    let mut loss = 0.0f64;
    for ((d_out, &qr), &yr) in dq[..b].iter_mut().zip(&q[..b]).zip(y) {
        let d = qr - yr;
        loss += (d as f64) * (d as f64);
        *d_out = 2.0 * d / b as f32;
    }
    loss / b as f64
}

/// `g += ∂/∂x` of critic `c`'s last backward pass at columns `from..` of its `inp`-wide input,
/// `g` being `[rows × (inp − from)]`.
fn add_input_grad(g: &mut [f32], c: &Critic, inp: usize, rows: usize, from: usize) {
    let ad = inp - from;
    for r in 0..rows {
        for j in 0..ad {
            g[r * ad + j] += c.dx[r * inp + from + j];
        }
    }
}

/// The K critics, their targets and Adam state, for batches of `batch` rows.
#[derive(Clone)]
pub struct FusedCritics {
    sizes: Vec<usize>,
    batch: usize,
    critics: Vec<Critic>,
    /// Adam steps taken.
    pub step: u64,
    /// Scratch for the stacked rows of [`Self::train_step_and_input_grad`].
    stacked: Vec<f32>,
}

fn tensor_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 tensor")
}

impl FusedCritics {
    /// Copies the weights of `online` and `target` (burn modules, `[K, in, out]`).
    pub fn from_modules(online: &CriticEnsemble, target: &CriticEnsemble, batch: usize) -> Self {
        let k = online.num_critics();
        let mut sizes = Vec::new();
        for (i, w) in online.w.iter().enumerate() {
            let [_, inp, out] = w.val().dims();
            if i == 0 {
                sizes.push(inp);
            }
            sizes.push(out);
        }
        let split = |ps: &[Param<Tensor<3>>]| -> Vec<Vec<Vec<f32>>> {
            // [layer][k] → per critic
            let per_layer: Vec<(Vec<f32>, usize)> = ps
                .iter()
                .map(|p| {
                    let [kk, a, b] = p.val().dims();
                    debug_assert_eq!(kk, k);
                    (tensor_vec(p.val()), a * b)
                })
                .collect();
            (0..k)
                .map(|c| {
                    per_layer
                        .iter()
                        .map(|(v, n)| v[c * n..(c + 1) * n].to_vec())
                        .collect()
                })
                .collect()
        };
        let (w, b, tw, tb) = (
            split(&online.w),
            split(&online.b),
            split(&target.w),
            split(&target.b),
        );
        let zeros = |v: &Vec<Vec<f32>>| v.iter().map(|x| vec![0.0; x.len()]).collect::<Vec<_>>();
        let critics = (0..k)
            .map(|c| Critic {
                mw: zeros(&w[c]),
                vw: zeros(&w[c]),
                mb: zeros(&b[c]),
                vb: zeros(&b[c]),
                gw: zeros(&w[c]),
                gb: zeros(&b[c]),
                h: sizes[1..].iter().map(|&o| vec![0.0; batch * o]).collect(),
                dz: sizes[1..].iter().map(|&o| vec![0.0; batch * o]).collect(),
                dx: vec![0.0; batch * sizes[0]],
                w: w[c].clone(),
                b: b[c].clone(),
                tw: tw[c].clone(),
                tb: tb[c].clone(),
                kernels: Kernels::Gemm,
            })
            .collect();
        FusedCritics {
            sizes,
            batch,
            critics,
            step: 0,
            stacked: Vec::new(),
        }
    }

    /// The same engine on `kernels` (`Kernels::Gemm` from [`Self::from_modules`]).
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        for c in &mut self.critics {
            c.kernels = kernels;
        }
        self
    }

    /// The sgemm it calls.
    pub fn kernels(&self) -> Kernels {
        self.critics.first().map_or(Kernels::Gemm, |c| c.kernels)
    }

    pub fn num_critics(&self) -> usize {
        self.critics.len()
    }

    /// Writes the weights back into burn modules `(online, target)` on `device` (checkpoints,
    /// evaluation of Q through burn).
    pub fn to_modules(&self, device: &Device) -> (CriticEnsemble, CriticEnsemble) {
        /// The seed of the parameter ids of the modules built here.
        const FUSED_IDS_SEED: u64 = 0x6675_7365_6420_6964;
        let k = self.critics.len();
        let layers = self.sizes.len() - 1;
        let stack = |get: &dyn Fn(&Critic, usize) -> Vec<f32>, l: usize, shape: [usize; 3]| {
            let mut v = Vec::with_capacity(shape.iter().product());
            for c in &self.critics {
                v.extend(get(c, l));
            }
            Param::from_tensor(Tensor::<3>::from_data(TensorData::new(v, shape), device))
        };
        let build = |target: bool| {
            let mut w = Vec::new();
            let mut b = Vec::new();
            for l in 0..layers {
                let (i, o) = (self.sizes[l], self.sizes[l + 1]);
                let gw = |c: &Critic, l: usize| {
                    if target {
                        c.tw[l].clone()
                    } else {
                        c.w[l].clone()
                    }
                };
                let gb = |c: &Critic, l: usize| {
                    if target {
                        c.tb[l].clone()
                    } else {
                        c.b[l].clone()
                    }
                };
                w.push(stack(&gw, l, [k, i, o]));
                b.push(stack(&gb, l, [k, 1, o]));
            }
            // Stable ids (the same for online and target, as a clone has): the records
            // written from here are the same bytes in every run with the same weights.
            crate::models::stable_ids(CriticEnsemble { w, b }, FUSED_IDS_SEED)
        };
        (build(false), build(true))
    }

    /// `mean_k Q̄_k(x)` through the target critics: `[B]`.
    pub fn target_mean(&mut self, x: &[f32]) -> Vec<f32> {
        let (bsz, sizes) = (self.batch, self.sizes.clone());
        self.critics
            .par_iter_mut()
            .for_each(|c| c.forward(x, bsz, &sizes, true));
        let k = self.critics.len() as f32;
        let last = sizes.len() - 2;
        (0..bsz)
            .map(|r| self.critics.iter().map(|c| c.h[last][r]).sum::<f32>() / k)
            .collect()
    }

    /// The continuation update's two uses of the online critics in one pass of `2B` rows
    /// through each: the actor's view at `x_pi` (`Q_k(x_pi)` and `∂ mean_k Q_k / ∂x_pi`) and
    /// one Adam step on `Σ_k mean_b (Q_k(x_b) − y_b)²`. The forward pass and `∂z W_lᵀ` run
    /// once over the data's rows and π's rows stacked; the weight gradients take the data's
    /// rows only, the input gradient π's rows only, and every row sees the weights before the
    /// step. Returns (the critic loss before the step, `Q_k(x_pi)` k-major `[K × B]`,
    /// `∂ mean_k Q_k / ∂x_pi` at columns `from..`, `[B × (in − from)]`).
    pub fn train_step_and_input_grad(
        &mut self,
        x: &[f32],
        y: &[f32],
        x_pi: &[f32],
        from: usize,
        opt: &Adam,
    ) -> (f64, Vec<f32>, Vec<f32>) {
        let (bsz, sizes) = (self.batch, self.sizes.clone());
        debug_assert_eq!(x.len(), bsz * sizes[0]);
        debug_assert_eq!(x_pi.len(), bsz * sizes[0]);
        let mut both = std::mem::take(&mut self.stacked);
        both.clear();
        both.extend_from_slice(x);
        both.extend_from_slice(x_pi);
        self.step += 1;
        let step = self.step;
        let k = self.critics.len() as f32;
        let last = sizes.len() - 2;
        let losses: Vec<f64> = self
            .critics
            .par_iter_mut()
            .map(|c| {
                c.forward(&both, 2 * bsz, &sizes, false);
                let (q, dq) = (&c.h[last], &mut c.dz[last]);
                let loss = td_loss_grad(q, &y[..bsz], dq);
                dq[bsz..2 * bsz].fill(1.0 / k);
                c.backward(&both, 2 * bsz, &sizes, bsz, Some(bsz));
                c.adam(opt, step);
                loss
            })
            .collect();
        self.stacked = both;
        let q_pi = self
            .critics
            .iter()
            .flat_map(|c| c.h[last][bsz..2 * bsz].iter().copied())
            .collect();
        (losses.iter().sum(), q_pi, self.summed_input_grad(bsz, from))
    }

    /// `mean_k Q_k` at the first `rows` rows of the last forward pass (after
    /// [`Self::train_step_and_input_grad`]: the data's rows, before the step).
    pub fn last_mean(&self, rows: usize) -> Vec<f32> {
        let last = self.sizes.len() - 2;
        let k = self.critics.len() as f32;
        (0..rows)
            .map(|r| self.critics.iter().map(|c| c.h[last][r]).sum::<f32>() / k)
            .collect()
    }

    /// Every critic's output at the first `rows` rows of its last forward pass, k-major.
    fn outputs(&self, rows: usize) -> Vec<f32> {
        let last = self.sizes.len() - 2;
        self.critics
            .iter()
            .flat_map(|c| c.h[last][..rows].iter().copied())
            .collect()
    }

    /// `Σ_k ∂/∂x` of the last backward pass at columns `from..` of x, `[rows × (in − from)]`.
    fn summed_input_grad(&self, rows: usize, from: usize) -> Vec<f32> {
        let mut g = vec![0.0f32; rows * (self.sizes[0] - from)];
        for c in &self.critics {
            add_input_grad(&mut g, c, self.sizes[0], rows, from);
        }
        g
    }

    /// One Adam step on a loss the caller states by its gradient: the online critics at
    /// `x [rows, in]`, then `grad(k, q_k, dq_k)` with `q_k [rows]` fills `dq_k = ∂L/∂q_k` and
    /// returns what the caller wants back of critic k (its loss terms); then the backward pass
    /// and Adam. The rows may be any mix (CQL: the data's actions and its proposal actions in
    /// one pass). Returns each critic's value of `grad`, in critic order.
    pub fn train_step_with<R, F>(&mut self, x: &[f32], rows: usize, opt: &Adam, grad: F) -> Vec<R>
    where
        R: Send,
        F: Fn(usize, &[f32], &mut [f32]) -> R + Sync,
    {
        let sizes = self.sizes.clone();
        debug_assert_eq!(x.len(), rows * sizes[0]);
        self.step += 1;
        let step = self.step;
        self.critics
            .par_iter_mut()
            .enumerate()
            .map(|(k, c)| {
                c.forward(x, rows, &sizes, false);
                let last = sizes.len() - 2;
                let r = grad(k, &c.h[last][..rows], &mut c.dz[last][..rows]);
                c.backward(x, rows, &sizes, rows, None);
                c.adam(opt, step);
                r
            })
            .collect()
    }

    /// `Q_k(x)` of every critic, online or target, at `x [rows, in]`: k-major `[K × rows]`.
    /// The online critics keep this pass's activations for [`Self::input_grad`].
    pub fn forward_all(&mut self, x: &[f32], rows: usize, target: bool) -> Vec<f32> {
        let sizes = self.sizes.clone();
        self.critics
            .par_iter_mut()
            .for_each(|c| c.forward(x, rows, &sizes, target));
        self.outputs(rows)
    }

    /// `Q_k(x)` of the online critic `k` alone at `x [rows, in]`, `[rows]` (BCQ's Q_1).
    pub fn forward_one(&mut self, k: usize, x: &[f32], rows: usize) -> Vec<f32> {
        let sizes = self.sizes.clone();
        let c = &mut self.critics[k];
        c.forward(x, rows, &sizes, false);
        c.h[sizes.len() - 2][..rows].to_vec()
    }

    /// `∂Q_k/∂x` of the online critic `k` alone at columns `from..` of x,
    /// `[rows × (in − from)]`, for the `x` of its last [`Self::forward_one`] (BCQ's ξ_φ,
    /// which follows Q_1).
    pub fn input_grad_one(&mut self, k: usize, x: &[f32], rows: usize, from: usize) -> Vec<f32> {
        let sizes = self.sizes.clone();
        let c = &mut self.critics[k];
        c.dz[sizes.len() - 2][..rows].fill(1.0);
        c.backward(x, rows, &sizes, 0, Some(0));
        let mut g = vec![0.0f32; rows * (sizes[0] - from)];
        add_input_grad(&mut g, c, sizes[0], rows, from);
        g
    }

    /// `∂ (Σ_k Σ_r w_kr Q_k(x_r)) / ∂x` at columns `from..` of x, `[rows × (in − from)]`, for
    /// the `x` of the last online [`Self::forward_all`] and weights `w` k-major `[K × rows]`
    /// (e.g. one-hot at each row's smallest critic: the gradient of `min_k Q_k`).
    pub fn input_grad(&mut self, x: &[f32], rows: usize, from: usize, w: &[f32]) -> Vec<f32> {
        let sizes = self.sizes.clone();
        let last = sizes.len() - 2;
        self.critics.par_iter_mut().enumerate().for_each(|(k, c)| {
            c.dz[last][..rows].copy_from_slice(&w[k * rows..(k + 1) * rows]);
            c.backward(x, rows, &sizes, 0, Some(0));
        });
        self.summed_input_grad(rows, from)
    }

    /// `target ← (1 − ρ) target + ρ online`.
    pub fn polyak(&mut self, rho: f32) {
        self.critics.par_iter_mut().for_each(|c| c.polyak(rho));
    }

    /// Adam moments and step as raw little-endian f32 (checkpoints; exact resume).
    pub fn save_state(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(b"ANNFUSE1");
        out.extend_from_slice(&self.step.to_le_bytes());
        for c in &self.critics {
            for v in c.mw.iter().chain(&c.vw).chain(&c.mb).chain(&c.vb) {
                for x in v {
                    out.extend_from_slice(&x.to_le_bytes());
                }
            }
        }
        out
    }

    pub fn load_state(&mut self, bytes: &[u8]) -> Result<(), String> {
        let need: usize = 16
            + self
                .critics
                .iter()
                .map(|c| {
                    4 * (c.mw.iter().chain(&c.vw).chain(&c.mb).chain(&c.vb))
                        .map(|v| v.len())
                        .sum::<usize>()
                })
                .sum::<usize>();
        if bytes.len() != need || &bytes[..8] != b"ANNFUSE1" {
            return Err(format!(
                "fused critic optimiser state has {} bytes, expected {need} with the ANNFUSE1 tag",
                bytes.len()
            ));
        }
        self.step = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes"));
        let mut pos = 16;
        for c in &mut self.critics {
            for v in
                c.mw.iter_mut()
                    .chain(c.vw.iter_mut())
                    .chain(c.mb.iter_mut())
                    .chain(c.vb.iter_mut())
            {
                for x in v.iter_mut() {
                    *x = f32::from_le_bytes(bytes[pos..pos + 4].try_into().expect("4 bytes"));
                    pos += 4;
                }
            }
        }
        Ok(())
    }
}
