//! The pinned sgemm of the fused engine (`--backend fused-pinned`, issue 43): the same bits
//! on every x86-64 CPU, whatever its vector width and cache sizes.
//!
//! Why: the `gemm` crate picks its kernel at run time (AVX-512 where the CPU has it, else
//! AVX2) and sizes its blocks from the caches, and some of its paths (the dot-product
//! "horizontal" kernel, gemv) sum a row in SIMD-lane partial sums whose number is the vector
//! width. The same update then rounds differently on a Zen 1 (AVX2) and a Zen 5 (AVX-512).
//!
//! Here every output element is one chain of fused multiply-adds in the order of the inner
//! index: `c = (accumulate ? dst : 0); for p in 0..k { c = fma(a[i,p], b[p,j], c) }`. Vectors
//! only run several such chains side by side, one per lane, and a lane's chain is the scalar
//! one, so the AVX-512 path, the AVX2 path and the scalar path (`f32::mul_add`) give the same
//! bits; blocking never splits a chain. The test `paths_are_bit_identical` checks it on
//! every path this CPU has. It costs some speed against `gemm`'s packed kernels:
//! `anneal bench train` measures both (docs/benchmarks.md).

use std::cell::RefCell;

/// The instruction set a pinned product runs on. The results are the same on all three.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    /// 16 lanes (AVX-512F).
    Avx512,
    /// 8 lanes (AVX2 and FMA).
    Avx2,
    /// One lane, `f32::mul_add` (a software fma where the CPU has none: slow, but exact).
    Scalar,
}

impl Path {
    /// The widest path this CPU has.
    pub fn detect() -> Path {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Path::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Path::Avx2;
            }
        }
        Path::Scalar
    }

    /// Whether this CPU can run `self`.
    pub fn available(self) -> bool {
        match self {
            Path::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Path::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

thread_local! {
    /// Packing room for a `b` that is not row-major (one per rayon thread).
    static PACK: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// `dst[m×n] (+)= a[m×k] · b[k×n]` with `dst` row-major and `a`, `b` strided, on `path`.
/// With `accumulate`, each chain starts from `dst`'s element; else from zero.
#[allow(clippy::too_many_arguments)]
pub fn mm(
    path: Path,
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
    assert!(
        path.available(),
        "the pinned sgemm's {path:?} path needs a CPU that has it"
    );
    assert!(dst.len() >= m * n, "dst holds {} of {m}×{n}", dst.len());
    if m == 0 || n == 0 {
        return;
    }
    let span = |rows: usize, cols: usize, rs: isize, cs: isize| {
        if rows == 0 || cols == 0 {
            0
        } else {
            ((rows - 1) as isize * rs + (cols - 1) as isize * cs) as usize + 1
        }
    };
    assert!(
        a_rs >= 0 && a_cs >= 0 && b_rs >= 0 && b_cs >= 0,
        "negative strides"
    );
    assert!(a.len() >= span(m, k, a_rs, a_cs) && b.len() >= span(k, n, b_rs, b_cs));
    // Lanes run along a row of the output (n). A product of few columns and many rows whose
    // `a` is column-major (the gradient of the critics' last layer, n = 1) runs transposed,
    // `dstᵀ = bᵀ aᵀ`, its lanes along m with no packing: each element's chain is the same
    // either way (`fma(a, b, c) = fma(b, a, c)`).
    let (m, n, a_rs, a_cs, b, b_rs, b_cs, a, d_rs, d_cs) = if n < 8 && m > n && a_rs == 1 {
        (n, m, b_cs, b_rs, a, a_cs, a_rs, b, 1, n)
    } else {
        (m, n, a_rs, a_cs, b, b_rs, b_cs, a, n, 1)
    };
    PACK.with(|pack| {
        let mut pack = pack.borrow_mut();
        // Lanes load `b`'s rows: pack it row-major unless it is.
        let (b, b_rs) = if b_cs == 1 {
            (b, b_rs as usize)
        } else {
            pack.clear();
            pack.reserve(k * n);
            for p in 0..k {
                pack.extend((0..n).map(|j| b[p * b_rs as usize + j * b_cs as usize]));
            }
            (&pack[..], n)
        };
        let g = Geometry {
            m,
            n,
            k,
            a_rs: a_rs as usize,
            a_cs: a_cs as usize,
            b_rs,
            d_rs,
            d_cs,
            accumulate,
        };
        match path {
            // SAFETY: `path.available()` was checked; the shapes cover the slices (asserted).
            #[cfg(target_arch = "x86_64")]
            Path::Avx512 => unsafe { x86::avx512(&g, dst, a, b) },
            #[cfg(target_arch = "x86_64")]
            Path::Avx2 => unsafe { x86::avx2(&g, dst, a, b) },
            _ => scalar(&g, dst, a, b),
        }
    });
}

/// The shapes and strides of one product, after the transposition choice.
struct Geometry {
    m: usize,
    n: usize,
    k: usize,
    a_rs: usize,
    a_cs: usize,
    /// `b` is row-major with this row stride.
    b_rs: usize,
    d_rs: usize,
    d_cs: usize,
    accumulate: bool,
}

/// The reference: each element's chain, one at a time.
fn scalar(g: &Geometry, dst: &mut [f32], a: &[f32], b: &[f32]) {
    for i in 0..g.m {
        for j in 0..g.n {
            let d = i * g.d_rs + j * g.d_cs;
            let mut c = if g.accumulate { dst[d] } else { 0.0 };
            for p in 0..g.k {
                c = a[i * g.a_rs + p * g.a_cs].mul_add(b[p * g.b_rs + j], c);
            }
            dst[d] = c;
        }
    }
}

#[cfg(target_arch = "x86_64")]
// Every function here is an `unsafe fn` of raw pointers and intrinsics, inlined into the two
// `target_feature` entry points; one `unsafe` block per line would only repeat that.
#[allow(unsafe_op_in_unsafe_fn)]
mod x86 {
    //! The vector paths: a register tile of MR rows × NV vectors, each lane one element's
    //! chain, `p` running over the whole inner dimension (no split, so no second rounding).
    use super::Geometry;
    use std::arch::x86_64::*;

    /// One ISA's lanes.
    trait Lanes {
        type V: Copy;
        const W: usize;
        unsafe fn zero() -> Self::V;
        unsafe fn splat(x: f32) -> Self::V;
        /// The first `len` (≤ W) lanes from `p`, zeros after.
        unsafe fn load(p: *const f32, len: usize) -> Self::V;
        unsafe fn store(p: *mut f32, v: Self::V, len: usize);
        /// `a · b + c`, one rounding.
        unsafe fn fma(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    }

    struct V16;
    impl Lanes for V16 {
        type V = __m512;
        const W: usize = 16;
        #[inline(always)]
        unsafe fn zero() -> __m512 {
            _mm512_setzero_ps()
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m512 {
            _mm512_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32, len: usize) -> __m512 {
            if len == 16 {
                _mm512_loadu_ps(p)
            } else {
                _mm512_maskz_loadu_ps(((1u32 << len) - 1) as u16, p)
            }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512, len: usize) {
            if len == 16 {
                _mm512_storeu_ps(p, v)
            } else {
                _mm512_mask_storeu_ps(p, ((1u32 << len) - 1) as u16, v)
            }
        }
        #[inline(always)]
        unsafe fn fma(a: __m512, b: __m512, c: __m512) -> __m512 {
            _mm512_fmadd_ps(a, b, c)
        }
    }

    struct V8;
    impl V8 {
        #[inline(always)]
        unsafe fn mask(len: usize) -> __m256i {
            let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            _mm256_cmpgt_epi32(_mm256_set1_epi32(len as i32), idx)
        }
    }
    impl Lanes for V8 {
        type V = __m256;
        const W: usize = 8;
        #[inline(always)]
        unsafe fn zero() -> __m256 {
            _mm256_setzero_ps()
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> __m256 {
            _mm256_set1_ps(x)
        }
        #[inline(always)]
        unsafe fn load(p: *const f32, len: usize) -> __m256 {
            if len == 8 {
                _mm256_loadu_ps(p)
            } else {
                _mm256_maskload_ps(p, Self::mask(len))
            }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256, len: usize) {
            if len == 8 {
                _mm256_storeu_ps(p, v)
            } else {
                _mm256_maskstore_ps(p, Self::mask(len), v)
            }
        }
        #[inline(always)]
        unsafe fn fma(a: __m256, b: __m256, c: __m256) -> __m256 {
            _mm256_fmadd_ps(a, b, c)
        }
    }

    /// The tile at rows `i0..i0+MR`, columns `j0..j0+cols` (`cols` ≤ NV·W; the last vector
    /// masked). Pointers move by `wrapping_add`: a masked-off vector's address, or `a`'s after
    /// its last column, may lie past the slice, and is never read.
    #[inline(always)]
    unsafe fn tile<L: Lanes, const MR: usize, const NV: usize>(
        g: &Geometry,
        dst: *mut f32,
        a: *const f32,
        b: *const f32,
        i0: usize,
        j0: usize,
        cols: usize,
    ) {
        let lens: [usize; NV] = std::array::from_fn(|v| cols.saturating_sub(v * L::W).min(L::W));
        let mut acc = [[L::zero(); NV]; MR];
        if g.accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    *x = if g.d_cs == 1 {
                        L::load(dst.wrapping_add((i0 + r) * g.d_rs + j0 + v * L::W), lens[v])
                    } else {
                        let mut t = [0f32; 16];
                        for (l, t) in t.iter_mut().enumerate().take(lens[v]) {
                            *t =
                                *dst.wrapping_add((i0 + r) * g.d_rs + (j0 + v * L::W + l) * g.d_cs);
                        }
                        L::load(t.as_ptr(), L::W)
                    };
                }
            }
        }
        let mut ap = a.wrapping_add(i0 * g.a_rs);
        let mut bp = b.wrapping_add(j0);
        for _ in 0..g.k {
            let bv: [L::V; NV] =
                std::array::from_fn(|v| L::load(bp.wrapping_add(v * L::W), lens[v]));
            for (r, row) in acc.iter_mut().enumerate() {
                let av = L::splat(*ap.wrapping_add(r * g.a_rs));
                for (x, &bv) in row.iter_mut().zip(&bv) {
                    *x = L::fma(av, bv, *x);
                }
            }
            ap = ap.wrapping_add(g.a_cs);
            bp = bp.wrapping_add(g.b_rs);
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, &x) in row.iter().enumerate() {
                if g.d_cs == 1 {
                    L::store(
                        dst.wrapping_add((i0 + r) * g.d_rs + j0 + v * L::W),
                        x,
                        lens[v],
                    );
                } else {
                    let mut t = [0f32; 16];
                    L::store(t.as_mut_ptr(), x, L::W);
                    for (l, t) in t.iter().enumerate().take(lens[v]) {
                        *dst.wrapping_add((i0 + r) * g.d_rs + (j0 + v * L::W + l) * g.d_cs) = *t;
                    }
                }
            }
        }
    }

    /// All tiles of columns `j0..j0+cols`: MR rows at a time, then the rows left one tile
    /// size down.
    #[inline(always)]
    unsafe fn panel<L: Lanes, const MR: usize, const NV: usize>(
        g: &Geometry,
        dst: *mut f32,
        a: *const f32,
        b: *const f32,
        j0: usize,
        cols: usize,
    ) {
        let mut i = 0;
        while i + MR <= g.m {
            tile::<L, MR, NV>(g, dst, a, b, i, j0, cols);
            i += MR;
        }
        macro_rules! rest {
            ($($r:literal)*) => {
                match g.m - i {
                    0 => {}
                    $($r => tile::<L, $r, NV>(g, dst, a, b, i, j0, cols),)*
                    left => {
                        // More rows left than the tiles below MR: the tile of the largest
                        // fitting size, row by row.
                        for r in 0..left {
                            tile::<L, 1, NV>(g, dst, a, b, i + r, j0, cols);
                        }
                    }
                }
            };
        }
        rest!(1 2 3 4 5 6 7);
    }

    #[inline(always)]
    unsafe fn drive<L: Lanes, const MR: usize, const NV: usize>(
        g: &Geometry,
        dst: &mut [f32],
        a: &[f32],
        b: &[f32],
    ) {
        let (dst, a, b) = (dst.as_mut_ptr(), a.as_ptr(), b.as_ptr());
        let nr = NV * L::W;
        let mut j = 0;
        while j + nr <= g.n {
            panel::<L, MR, NV>(g, dst, a, b, j, nr);
            j += nr;
        }
        let left = g.n - j;
        if left > 0 {
            // The last columns: as few vectors as cover them, the last one masked.
            match left.div_ceil(L::W) {
                1 => panel::<L, MR, 1>(g, dst, a, b, j, left),
                2 => panel::<L, MR, 2>(g, dst, a, b, j, left),
                _ => panel::<L, MR, NV>(g, dst, a, b, j, left),
            }
        }
    }

    /// 8 rows × 3 vectors of 16: 24 accumulators of the 32 registers.
    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn avx512(g: &Geometry, dst: &mut [f32], a: &[f32], b: &[f32]) {
        drive::<V16, 8, 3>(g, dst, a, b)
    }

    /// 6 rows × 2 vectors of 8: 12 accumulators of the 16 registers.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn avx2(g: &Geometry, dst: &mut [f32], a: &[f32], b: &[f32]) {
        drive::<V8, 6, 2>(g, dst, a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numbers(n: usize, seed: u32) -> Vec<f32> {
        // A fixed, irregular sequence with mixed signs and magnitudes (rounding matters).
        let mut x = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                ((x % 20001) as f32 - 10000.0) * 1.37e-4
            })
            .collect()
    }

    /// Every layout the fused engine uses (row-major, aᵀ, bᵀ, n = 1 and m = 1), odd sizes
    /// around the tile edges, with and without accumulation.
    fn cases() -> Vec<(usize, usize, usize, bool, bool, bool)> {
        let mut v = Vec::new();
        for &(m, n, k) in &[
            (100, 400, 14),
            (100, 300, 400),
            (100, 1, 300),
            (300, 1, 100),
            (14, 400, 100),
            (100, 14, 400),
            (1, 37, 9),
            (13, 19, 23),
            (7, 5, 3),
        ] {
            for (ta, tb, acc) in [
                (false, false, true),
                (true, false, false),
                (false, true, false),
                (true, true, true),
            ] {
                v.push((m, n, k, ta, tb, acc));
            }
        }
        v
    }

    fn run(
        path: Path,
        (m, n, k, ta, tb, acc): (usize, usize, usize, bool, bool, bool),
    ) -> Vec<f32> {
        let a = numbers(m * k, (m * 7 + k) as u32);
        let b = numbers(k * n, (n * 11 + k) as u32);
        let mut d = numbers(m * n, 3);
        let (a_rs, a_cs) = if ta { (1, m as isize) } else { (k as isize, 1) };
        let (b_rs, b_cs) = if tb { (1, k as isize) } else { (n as isize, 1) };
        mm(path, m, n, k, &mut d, acc, &a, a_rs, a_cs, &b, b_rs, b_cs);
        d
    }

    #[test]
    fn paths_are_bit_identical() {
        let paths: Vec<Path> = [Path::Avx512, Path::Avx2]
            .into_iter()
            .filter(|p| p.available())
            .collect();
        for case in cases() {
            let reference = run(Path::Scalar, case);
            for &p in &paths {
                let got = run(p, case);
                let same = reference
                    .iter()
                    .zip(&got)
                    .all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(same, "{p:?} differs from the scalar chain on {case:?}");
            }
        }
    }

    #[test]
    fn it_is_a_matrix_product() {
        // Against f64 sums: the chain rounds once per step, so within k·ε of the exact sum.
        for case in cases() {
            let (m, n, k, ta, tb, acc) = case;
            let a = numbers(m * k, (m * 7 + k) as u32);
            let b = numbers(k * n, (n * 11 + k) as u32);
            let d0 = numbers(m * n, 3);
            let got = run(Path::detect(), case);
            for i in 0..m {
                for j in 0..n {
                    let mut s = if acc { d0[i * n + j] as f64 } else { 0.0 };
                    let mut mag = s.abs();
                    for p in 0..k {
                        let x = if ta { a[p * m + i] } else { a[i * k + p] } as f64;
                        let y = if tb { b[j * k + p] } else { b[p * n + j] } as f64;
                        s += x * y;
                        mag += (x * y).abs();
                    }
                    let e = (got[i * n + j] as f64 - s).abs();
                    assert!(
                        e <= (k as f64 + 1.0) * 6e-8 * mag + 1e-30,
                        "{case:?} at ({i}, {j}): {} against {s}",
                        got[i * n + j]
                    );
                }
            }
        }
    }
}
