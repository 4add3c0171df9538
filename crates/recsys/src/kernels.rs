//! The hot loops of a softmax batch, in plain Rust written so that LLVM vectorises them
//! (independent lanes, no float reductions in one accumulator), compiled a second time with
//! AVX2 + FMA and picked at run time where the CPU has them.
//!
//! Layout: movie embeddings are kept transposed, `Eᵀ [dim × movies]`, so that every inner
//! loop runs over movies, contiguously.
//!
//! - [`logits`]: `Z[i] = bias + Σ_k U[i,k] Eᵀ[k]`,
//! - [`grad_users`]: `∂U[i,k] = <G[i], Eᵀ[k]>`,
//! - [`grad_items`]: `∂Eᵀ[k] = Σ_i U[i,k] G[i]`,
//! - [`softmax_row`]: `log π` and `π` of one row of logits with a vectorised `exp`.

macro_rules! dispatch {
    ($name:ident, $generic:ident, $avx:ident, ($($arg:ident : $ty:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $avx($($arg: $ty),*) {
            $generic($($arg),*)
        }
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has the features the function was compiled for.
                    return unsafe { $avx($($arg),*) };
                }
            }
            $generic($($arg),*)
        }
    };
}

/// Independent accumulator lanes of a dot product.
const LANES: usize = 16;

/// Movies per register block (8 AVX2 registers per accumulator row).
const RB: usize = 64;

#[inline(always)]
fn logits_generic(u: &[f32], et: &[f32], bias: &[f32], d: usize, z: &mut [f32]) {
    let n = bias.len();
    let full = n / RB * RB;
    let rows = u.len() / d;
    let mut i = 0;
    // Two users at a time share the loads of Eᵀ; accumulators stay in registers.
    while i + 2 <= rows {
        let (u0, u1) = (&u[i * d..(i + 1) * d], &u[(i + 1) * d..(i + 2) * d]);
        let (z0, z1) = z[i * n..(i + 2) * n].split_at_mut(n);
        let mut j0 = 0;
        while j0 < full {
            let mut a0 = [0.0f32; RB];
            let mut a1 = [0.0f32; RB];
            a0.copy_from_slice(&bias[j0..j0 + RB]);
            a1.copy_from_slice(&bias[j0..j0 + RB]);
            for k in 0..d {
                let e: &[f32; RB] = et[k * n + j0..k * n + j0 + RB].try_into().unwrap();
                let (x0, x1) = (u0[k], u1[k]);
                for l in 0..RB {
                    a0[l] += x0 * e[l];
                    a1[l] += x1 * e[l];
                }
            }
            z0[j0..j0 + RB].copy_from_slice(&a0);
            z1[j0..j0 + RB].copy_from_slice(&a1);
            j0 += RB;
        }
        for (uu, zz) in [(u0, z0), (u1, z1)] {
            zz[full..].copy_from_slice(&bias[full..]);
            for (k, &x) in uu.iter().enumerate() {
                for (o, &e) in zz[full..].iter_mut().zip(&et[k * n + full..(k + 1) * n]) {
                    *o += x * e;
                }
            }
        }
        i += 2;
    }
    if i < rows {
        let ui = &u[i * d..(i + 1) * d];
        let zi = &mut z[i * n..(i + 1) * n];
        zi.copy_from_slice(bias);
        for (k, &x) in ui.iter().enumerate() {
            for (o, &e) in zi.iter_mut().zip(&et[k * n..(k + 1) * n]) {
                *o += x * e;
            }
        }
    }
}
dispatch!(logits, logits_generic, logits_avx2, (u: &[f32], et: &[f32], bias: &[f32], d: usize, z: &mut [f32]));

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    for v in acc {
        s += v;
    }
    s
}

#[inline(always)]
fn grad_users_generic(g: &[f32], et: &[f32], n: usize, d: usize, du: &mut [f32]) {
    let rows = g.len() / n;
    let full = n / LANES * LANES;
    let mut i = 0;
    // Two rows × two embedding columns at a time: 4 dot products sharing their loads.
    while i + 2 <= rows {
        let (g0, g1) = (&g[i * n..(i + 1) * n], &g[(i + 1) * n..(i + 2) * n]);
        let mut k = 0;
        while k + 2 <= d {
            let (e0, e1) = (&et[k * n..(k + 1) * n], &et[(k + 1) * n..(k + 2) * n]);
            let mut acc = [[0.0f32; LANES]; 4];
            let mut j = 0;
            while j < full {
                let x0: &[f32; LANES] = g0[j..j + LANES].try_into().unwrap();
                let x1: &[f32; LANES] = g1[j..j + LANES].try_into().unwrap();
                let y0: &[f32; LANES] = e0[j..j + LANES].try_into().unwrap();
                let y1: &[f32; LANES] = e1[j..j + LANES].try_into().unwrap();
                for l in 0..LANES {
                    acc[0][l] += x0[l] * y0[l];
                    acc[1][l] += x0[l] * y1[l];
                    acc[2][l] += x1[l] * y0[l];
                    acc[3][l] += x1[l] * y1[l];
                }
                j += LANES;
            }
            let mut s = [0.0f32; 4];
            for (q, a) in acc.iter().enumerate() {
                s[q] = a.iter().sum();
            }
            for j in full..n {
                s[0] += g0[j] * e0[j];
                s[1] += g0[j] * e1[j];
                s[2] += g1[j] * e0[j];
                s[3] += g1[j] * e1[j];
            }
            du[i * d + k] = s[0];
            du[i * d + k + 1] = s[1];
            du[(i + 1) * d + k] = s[2];
            du[(i + 1) * d + k + 1] = s[3];
            k += 2;
        }
        if k < d {
            du[i * d + k] = dot(g0, &et[k * n..(k + 1) * n]);
            du[(i + 1) * d + k] = dot(g1, &et[k * n..(k + 1) * n]);
        }
        i += 2;
    }
    if i < rows {
        for k in 0..d {
            du[i * d + k] = dot(&g[i * n..(i + 1) * n], &et[k * n..(k + 1) * n]);
        }
    }
}
dispatch!(grad_users, grad_users_generic, grad_users_avx2, (g: &[f32], et: &[f32], n: usize, d: usize, du: &mut [f32]));

#[inline(always)]
fn grad_items_generic(g: &[f32], u: &[f32], n: usize, d: usize, det: &mut [f32]) {
    let full = n / RB * RB;
    let rows = u.len() / d;
    let mut j0 = 0;
    // A block of movies × two embedding columns in registers, over all rows of the batch.
    while j0 < full {
        let mut k = 0;
        while k + 2 <= d {
            let mut a0 = [0.0f32; RB];
            let mut a1 = [0.0f32; RB];
            for i in 0..rows {
                let gb: &[f32; RB] = g[i * n + j0..i * n + j0 + RB].try_into().unwrap();
                let (x0, x1) = (u[i * d + k], u[i * d + k + 1]);
                for l in 0..RB {
                    a0[l] += x0 * gb[l];
                    a1[l] += x1 * gb[l];
                }
            }
            det[k * n + j0..k * n + j0 + RB].copy_from_slice(&a0);
            det[(k + 1) * n + j0..(k + 1) * n + j0 + RB].copy_from_slice(&a1);
            k += 2;
        }
        if k < d {
            let mut a0 = [0.0f32; RB];
            for i in 0..rows {
                let x0 = u[i * d + k];
                for l in 0..RB {
                    a0[l] += x0 * g[i * n + j0 + l];
                }
            }
            det[k * n + j0..k * n + j0 + RB].copy_from_slice(&a0);
        }
        j0 += RB;
    }
    for k in 0..d {
        for j in full..n {
            let mut s = 0.0;
            for i in 0..rows {
                s += u[i * d + k] * g[i * n + j];
            }
            det[k * n + j] = s;
        }
    }
}
dispatch!(grad_items, grad_items_generic, grad_items_avx2, (g: &[f32], u: &[f32], n: usize, d: usize, det: &mut [f32]));

/// `e^x` for `x ≤ 0` (and moderate positive `x`) to about 2 ulp: `2^n · P(f)`, `x = n ln 2 + f`,
/// Cephes' degree-6 polynomial; inputs below −87 give about 1e-38 instead of a denormal.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + 0.5).floor();
    let f = x - n * LN2_HI - n * LN2_LO;
    let p = (((((1.987_569_1e-4 * f + 1.398_199_9e-3) * f + 8.333_452e-3) * f + 4.166_579_6e-2)
        * f
        + 1.666_666_5e-1)
        * f
        + 0.5)
        * f
        * f
        + f
        + 1.0;
    f32::from_bits(((n as i32 + 127) << 23) as u32) * p
}

#[inline(always)]
fn softmax_row_generic(z: &[f32], log_p: &mut [f32], p: &mut [f32]) {
    let mut mx = [f32::NEG_INFINITY; LANES];
    let cz = z.chunks_exact(LANES);
    let mut m = cz
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    for c in cz {
        for l in 0..LANES {
            mx[l] = if c[l] > mx[l] { c[l] } else { mx[l] };
        }
    }
    for v in mx {
        m = m.max(v);
    }
    let mut acc = [0.0f32; LANES];
    let mut tail = 0.0f32;
    {
        let mut cp = p.chunks_exact_mut(LANES);
        let mut czz = z.chunks_exact(LANES);
        for (pc, zc) in (&mut cp).zip(&mut czz) {
            for l in 0..LANES {
                let e = exp_fast(zc[l] - m);
                pc[l] = e;
                acc[l] += e;
            }
        }
        for (pj, &zj) in cp.into_remainder().iter_mut().zip(czz.remainder()) {
            let e = exp_fast(zj - m);
            *pj = e;
            tail += e;
        }
    }
    let mut s = tail;
    for v in acc {
        s += v;
    }
    let lse = m + s.ln();
    let inv = 1.0 / s;
    for ((lp, pj), &zj) in log_p.iter_mut().zip(p.iter_mut()).zip(z) {
        *lp = zj - lse;
        *pj *= inv;
    }
}
dispatch!(softmax_row, softmax_row_generic, softmax_row_avx2, (z: &[f32], log_p: &mut [f32], p: &mut [f32]));

#[cfg(test)]
mod tests {
    use super::*;

    fn naive_logits(u: &[f32], et: &[f32], bias: &[f32], d: usize) -> Vec<f32> {
        let n = bias.len();
        let bs = u.len() / d;
        let mut z = vec![0.0; bs * n];
        for i in 0..bs {
            for j in 0..n {
                let mut s = bias[j] as f64;
                for k in 0..d {
                    s += u[i * d + k] as f64 * et[k * n + j] as f64;
                }
                z[i * n + j] = s as f32;
            }
        }
        z
    }

    fn vals(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                (((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) % 1000) as f32
                    / 500.0
                    - 1.0
            })
            .collect()
    }

    #[test]
    fn kernels_match_naive_sums() {
        let (bs, n, d) = (5, 300, 7);
        let (u, et, bias, g) = (vals(bs * d, 1), vals(d * n, 2), vals(n, 3), vals(bs * n, 4));
        let mut z = vec![0.0; bs * n];
        logits(&u, &et, &bias, d, &mut z);
        for (a, b) in z.iter().zip(naive_logits(&u, &et, &bias, d)) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
        let mut du = vec![0.0; bs * d];
        grad_users(&g, &et, n, d, &mut du);
        for i in 0..bs {
            for k in 0..d {
                let want: f64 = (0..n)
                    .map(|j| g[i * n + j] as f64 * et[k * n + j] as f64)
                    .sum();
                assert!((du[i * d + k] as f64 - want).abs() < 1e-3);
            }
        }
        let mut det = vec![1.0; d * n];
        grad_items(&g, &u, n, d, &mut det);
        for k in 0..d {
            for j in 0..n {
                let want: f64 = (0..bs)
                    .map(|i| u[i * d + k] as f64 * g[i * n + j] as f64)
                    .sum();
                assert!((det[k * n + j] as f64 - want).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn fast_exp_and_softmax_are_accurate() {
        for i in 0..2000 {
            let x = -80.0 + i as f32 * 0.045;
            let (a, b) = (exp_fast(x), x.exp());
            assert!(((a - b) / b).abs() < 1e-6, "exp({x}) = {a} vs {b}");
        }
        let z = vals(77, 9);
        let (mut lp, mut p) = (vec![0.0; 77], vec![0.0; 77]);
        softmax_row(&z, &mut lp, &mut p);
        let m = z.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let lse = m + z.iter().map(|&x| (x as f64 - m).exp()).sum::<f64>().ln();
        for j in 0..77 {
            assert!((lp[j] as f64 - (z[j] as f64 - lse)).abs() < 1e-5);
            assert!((p[j] as f64 - (z[j] as f64 - lse).exp()).abs() < 1e-6);
        }
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
}
