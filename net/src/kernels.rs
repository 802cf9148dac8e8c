//! The inner loops of the [factored update](crate::factored) on plain `f32`
//! slices: a bounds-checked call of the `gemm` crate (the matrix product
//! candle itself uses), and the element-wise loops, each compiled twice and
//! picked at run time: for AVX2 where the CPU has it, and for the base
//! target; where the compiler does not vectorise a loop well by itself, the
//! AVX2 form is written with intrinsics. Every pair does the same
//! operations in the same lanes and order (no fused multiply-add), so these
//! loops' results do not depend on the CPU (`gemm`'s own kernels do, in
//! their last bits).
//!
//! The workspace's only `unsafe` is here: the `gemm` call, after its
//! operands' extents are checked against the slices, and the calls of
//! functions compiled for AVX2, after the CPU is checked for it.

#![allow(unsafe_code)]

/// Defines `fn $name` from `$body`, dispatching at run time to a copy
/// compiled with AVX2 and FMA enabled where the CPU has them.
macro_rules! simd {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn inner($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn wide($($arg: $ty),*) $(-> $ret)? {
                    inner($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU has the features `wide` is compiled for.
                    return unsafe { wide($($arg),*) };
                }
            }
            inner($($arg),*)
        }
    };
}

/// `c = [c +] a · b` for an `m × k` matrix `a` and a `k × n` matrix `b`,
/// each read at `data[i · rs + j · cs]`, into the `m × n` matrix `c` at
/// `c[i · c_rs + j]`; `accumulate` adds to what `c` holds, otherwise it is
/// overwritten. Panics where an extent falls outside its slice.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    (m, n, k): (usize, usize, usize),
    c: &mut [f32],
    c_rs: usize,
    accumulate: bool,
    (a, a_rs, a_cs): (&[f32], usize, usize),
    (b, b_rs, b_cs): (&[f32], usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(c_rs >= n, "gemm: rows of c overlap");
    assert!((m - 1) * c_rs + n <= c.len(), "gemm: c is too short");
    if k == 0 {
        if !accumulate {
            for row in c.chunks_mut(c_rs).take(m) {
                row[..n].fill(0.0);
            }
        }
        return;
    }
    assert!(
        (m - 1) * a_rs + (k - 1) * a_cs < a.len(),
        "gemm: a is too short"
    );
    assert!(
        (k - 1) * b_rs + (n - 1) * b_cs < b.len(),
        "gemm: b is too short"
    );
    // SAFETY: every element the product reads of `a` and `b`, and writes
    // of `c`, lies inside its slice (checked above), `c`'s rows do not
    // overlap, and `c`, borrowed mutably, cannot alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            c_rs as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// Rows of a sparse matrix: row i's nonzero entries are `idx`/`val` from
/// `ptr[i]` to `ptr[i + 1]`.
#[derive(Clone, Copy, Debug)]
pub struct SparseRows<'a> {
    /// Where each row starts (rows + 1).
    pub ptr: &'a [usize],
    /// The nonzero entries' columns.
    pub idx: &'a [u32],
    /// Their values.
    pub val: &'a [f32],
}

/// Rows `first`, `first + stride`, … (`count` of them) of a matrix.
#[derive(Clone, Copy, Debug)]
pub struct RowSel {
    /// The first row.
    pub first: usize,
    /// Rows between two selected ones.
    pub stride: usize,
    /// Rows selected.
    pub count: usize,
}

impl RowSel {
    /// Rows `0..count`.
    pub fn all(count: usize) -> RowSel {
        RowSel {
            first: 0,
            stride: 1,
            count,
        }
    }
}

simd! {
    /// Appends the nonzero entries of `row` to `idx`/`val`: eight at a
    /// time, skipping those all zero, the others compacted without
    /// branches.
    pub fn nonzeros(row: &[f32], idx: &mut Vec<u32>, val: &mut Vec<f32>) {
        let start = idx.len();
        idx.resize(start + row.len(), 0);
        val.resize(start + row.len(), 0.0);
        let (out_i, out_v) = (&mut idx[start..], &mut val[start..]);
        let mut k = 0;
        for (c, chunk) in row.chunks(8).enumerate() {
            let mut any = false;
            for &v in chunk {
                any |= v != 0.0;
            }
            if !any {
                continue;
            }
            for (j, &v) in chunk.iter().enumerate() {
                out_i[k] = (c * 8 + j) as u32;
                out_v[k] = v;
                k += usize::from(v != 0.0);
            }
        }
        idx.truncate(start + k);
        val.truncate(start + k);
    }
}

/// `y[k] += Σ_j s[rows_k]_j · wt[j]` for each selected row k, `wt` a
/// matrix of rows `out` wide (a product with a transposed weight).
pub fn spmm(s: SparseRows<'_>, rows: RowSel, wt: &[f32], out: usize, y: &mut [f32]) {
    assert!(y.len() >= rows.count * out);
    if rows.count > 0 {
        let last = rows.first + (rows.count - 1) * rows.stride;
        assert!(last + 1 < s.ptr.len());
        let (a, b) = (s.ptr[rows.first], s.ptr[last + 1]);
        let cols = wt.len() / out.max(1);
        assert!(
            s.idx[a..b].iter().all(|&j| (j as usize) < cols),
            "spmm: a column past the weight"
        );
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2; every row's columns index rows of `wt`
        // (checked above) and `y` holds every selected row.
        unsafe { avx::spmm(s, rows, wt, out, y) };
        return;
    }
    spmm_base(s, rows, wt, out, y);
}

simd! {
    /// [`spmm`] without intrinsics.
    fn spmm_base(s: SparseRows<'_>, rows: RowSel, wt: &[f32], out: usize, y: &mut [f32]) {
        for (k, y) in y.chunks_exact_mut(out).take(rows.count).enumerate() {
            let i = rows.first + k * rows.stride;
            let (a, b) = (s.ptr[i], s.ptr[i + 1]);
            for (&j, &v) in s.idx[a..b].iter().zip(&s.val[a..b]) {
                let w = &wt[j as usize * out..][..out];
                for (y, w) in y.iter_mut().zip(w) {
                    *y += v * w;
                }
            }
        }
    }
}

simd! {
    /// `gt[j] += Σ_k s[rows_k]_j · d[k]`: the weight gradient of
    /// [`spmm`], transposed, for `d` of rows `out` wide.
    pub fn spmm_t(s: SparseRows<'_>, rows: RowSel, d: &[f32], out: usize, gt: &mut [f32]) {
        for (k, d) in d.chunks_exact(out).take(rows.count).enumerate() {
            let i = rows.first + k * rows.stride;
            let (a, b) = (s.ptr[i], s.ptr[i + 1]);
            for (&j, &v) in s.idx[a..b].iter().zip(&s.val[a..b]) {
                let g = &mut gt[j as usize * out..][..out];
                for (g, d) in g.iter_mut().zip(d) {
                    *g += v * d;
                }
            }
        }
    }
}

simd! {
    /// `db += Σ_rows d` for `d` of rows `db.len()` wide (a bias gradient).
    pub fn sum_rows(d: &[f32], db: &mut [f32]) {
        for row in d.chunks_exact(db.len()) {
            for (b, v) in db.iter_mut().zip(row) {
                *b += v;
            }
        }
    }
}

simd! {
    /// `d *= (out > 0)`: a ReLU's backward, from its output.
    pub fn relu_backward(d: &mut [f32], out: &[f32]) {
        for (d, o) in d.iter_mut().zip(out) {
            if *o <= 0.0 {
                *d = 0.0;
            }
        }
    }
}

simd! {
    /// `x = max(x, 0)`.
    pub fn relu(x: &mut [f32]) {
        for x in x.iter_mut() {
            *x = pos(*x);
        }
    }
}

/// max(x, 0) as a compare and select, which vectorises to one `max`
/// (`f32::max` also orders NaNs, at several instructions a lane).
#[inline(always)]
fn pos(x: f32) -> f32 {
    if x > 0.0 { x } else { 0.0 }
}

/// The sum of eight lanes, in a fixed order.
#[inline(always)]
fn lanes(acc: [f32; 8]) -> f32 {
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
}

/// Σ a_i · b_i in eight lanes, then the lanes.
#[inline(always)]
fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = 0.0;
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    lanes(acc) + s
}

/// One FiLM row's Q-values for four actions: relu(h · scale + shift)
/// against each of `w`'s rows (4 × width), plus `b`, in one pass, in
/// eight lanes per action.
#[inline(always)]
fn film_row4(h: &[f32], scale: &[f32], shift: &[f32], w: &[f32], b: &[f32], q: &mut [f32]) {
    let width = h.len();
    let (scale, shift) = (&scale[..width], &shift[..width]);
    let (w0, w1, w2, w3) = (
        &w[..width],
        &w[width..2 * width],
        &w[2 * width..3 * width],
        &w[3 * width..4 * width],
    );
    let (mut a0, mut a1, mut a2, mut a3) = ([0f32; 8], [0f32; 8], [0f32; 8], [0f32; 8]);
    let full = width / 8 * 8;
    for o in (0..full).step_by(8) {
        let (h8, s8, t8) = (&h[o..o + 8], &scale[o..o + 8], &shift[o..o + 8]);
        let (x0, x1, x2, x3) = (&w0[o..o + 8], &w1[o..o + 8], &w2[o..o + 8], &w3[o..o + 8]);
        for l in 0..8 {
            let u = pos(h8[l] * s8[l] + t8[l]);
            a0[l] += u * x0[l];
            a1[l] += u * x1[l];
            a2[l] += u * x2[l];
            a3[l] += u * x3[l];
        }
    }
    let mut rest = [0f32; 4];
    for j in full..width {
        let u = pos(h[j] * scale[j] + shift[j]);
        rest[0] += u * w0[j];
        rest[1] += u * w1[j];
        rest[2] += u * w2[j];
        rest[3] += u * w3[j];
    }
    for (a, acc) in [a0, a1, a2, a3].into_iter().enumerate() {
        q[a] = b[a] + (lanes(acc) + rest[a]);
    }
}

/// `u = relu(h · scale + shift)`.
#[inline(always)]
fn modulate(h: &[f32], scale: &[f32], shift: &[f32], u: &mut [f32]) {
    for (((u, h), s), t) in u.iter_mut().zip(h).zip(scale).zip(shift) {
        *u = pos(h * s + t);
    }
}

/// e^x to within 2e-7 relative (Cephes' `expf`: x = n·ln 2 + r, a
/// polynomial in r, 2ⁿ from the exponent bits), in operations that
/// vectorise, where libm's `expf` is a call per element.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// The logistic function, from [`exp`].
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = 1 − 2 / (e^{2x} + 1), from [`exp`].
#[inline(always)]
fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

/// The FiLM head's rows: row r is `relu(h[t_r] · scale[c_r] + shift[c_r])`
/// through the output layer `w` (actions × width), `b`.
#[derive(Clone, Copy, Debug)]
pub struct FilmRows<'a> {
    /// The trunk's units per transition (transitions × width).
    pub h: &'a [f32],
    /// Each class's scale, then shift (classes × 2·width).
    pub mods: &'a [f32],
    /// The output layer's weight (actions × width) and bias.
    pub w: &'a [f32],
    /// See `w`.
    pub b: &'a [f32],
    /// Each row's transition.
    pub transition: &'a [u32],
    /// Each row's class.
    pub class: &'a [u32],
}

/// Every row's Q-values (rows × actions) into `q`, `u` scratch (width).
pub fn film_q_rows(f: FilmRows<'_>, u: &mut [f32], q: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if f.b.len() == 4
        && std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma")
    {
        // SAFETY: the CPU has the features `avx::film_q_rows4` is
        // compiled for.
        unsafe { avx::film_q_rows4(f, u.len(), q) };
        return;
    }
    film_q_rows_base(f, u, q);
}

simd! {
    /// [`film_q_rows`] without intrinsics.
    fn film_q_rows_base(f: FilmRows<'_>, u: &mut [f32], q: &mut [f32]) {
        let width = u.len();
        let actions = f.b.len();
        for ((q, &t), &c) in q.chunks_exact_mut(actions).zip(f.transition).zip(f.class) {
            let m = &f.mods[c as usize * 2 * width..][..2 * width];
            let h = &f.h[t as usize * width..][..width];
            let (scale, shift) = m.split_at(width);
            match actions {
                4 => film_row4(h, scale, shift, f.w, f.b, q),
                _ => {
                    modulate(h, scale, shift, u);
                    for (a, q) in q.iter_mut().enumerate() {
                        *q = f.b[a] + dot_lanes(u, &f.w[a * width..][..width]);
                    }
                }
            }
        }
    }
}

/// The AVX2 forms of the loops the compiler does not vectorise well by
/// itself; each adds in the lanes and order of its portable form, so the
/// results are the same.
#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    use super::{FilmGrads, FilmRows, RowSel, SparseRows, huber_term, lanes, modulate, pos};

    /// [`super::spmm`], a block of 64 outputs at a time held in registers
    /// over the row's entries, added in the same order.
    ///
    /// # Safety
    /// The CPU has AVX2; the rows' columns index rows of `wt`, and `y`
    /// holds `rows.count` rows of `out`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn spmm(
        s: SparseRows<'_>,
        rows: RowSel,
        wt: &[f32],
        out: usize,
        y: &mut [f32],
    ) {
        let full = out / 64 * 64;
        let (w, yp) = (wt.as_ptr(), y.as_mut_ptr());
        for k in 0..rows.count {
            let i = rows.first + k * rows.stride;
            let (a, b) = (s.ptr[i], s.ptr[i + 1]);
            let (idx, val) = (&s.idx[a..b], &s.val[a..b]);
            // SAFETY: row k of y and row j of wt hold `out` values, and
            // o + 64 ≤ full ≤ out.
            unsafe {
                let yk = yp.add(k * out);
                for o in (0..full).step_by(64) {
                    let mut acc: [__m256; 8] =
                        std::array::from_fn(|l| _mm256_loadu_ps(yk.add(o + 8 * l)));
                    for (&j, &v) in idx.iter().zip(val) {
                        let (wj, vv) = (w.add(j as usize * out + o), _mm256_set1_ps(v));
                        for (l, acc) in acc.iter_mut().enumerate() {
                            *acc = _mm256_add_ps(
                                *acc,
                                _mm256_mul_ps(vv, _mm256_loadu_ps(wj.add(8 * l))),
                            );
                        }
                    }
                    for (l, acc) in acc.iter().enumerate() {
                        _mm256_storeu_ps(yk.add(o + 8 * l), *acc);
                    }
                }
                let eights = out / 8 * 8;
                for o in (full..eights).step_by(8) {
                    let mut acc = _mm256_loadu_ps(yk.add(o));
                    for (&j, &v) in idx.iter().zip(val) {
                        let wj = _mm256_loadu_ps(w.add(j as usize * out + o));
                        acc = _mm256_add_ps(acc, _mm256_mul_ps(_mm256_set1_ps(v), wj));
                    }
                    _mm256_storeu_ps(yk.add(o), acc);
                }
                for o in eights..out {
                    let mut acc = *yk.add(o);
                    for (&j, &v) in idx.iter().zip(val) {
                        acc += v * *w.add(j as usize * out + o);
                    }
                    *yk.add(o) = acc;
                }
            }
        }
    }

    /// [`super::film_loss_rows`].
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn film_loss_rows(
        f: FilmRows<'_>,
        action: &[u32],
        y: &[f32],
        (huber, weight): (f32, f32),
        u: &mut [f32],
        g: FilmGrads<'_>,
    ) -> f64 {
        let n = u.len();
        let full = n / 8 * 8;
        let mut loss = 0f64;
        let zero = _mm256_setzero_ps();
        for r in 0..y.len() {
            let (t, c, a) = (
                f.transition[r] as usize,
                f.class[r] as usize,
                action[r] as usize,
            );
            let m = &f.mods[c * 2 * n..][..2 * n];
            let (h, scale, shift) = (&f.h[t * n..][..n], &m[..n], &m[n..]);
            let w = &f.w[a * n..][..n];
            modulate(h, scale, shift, u);
            let mut acc = zero;
            for o in (0..full).step_by(8) {
                // SAFETY: o + 8 ≤ n, the length of u and w.
                unsafe {
                    let p = _mm256_mul_ps(
                        _mm256_loadu_ps(u.as_ptr().add(o)),
                        _mm256_loadu_ps(w.as_ptr().add(o)),
                    );
                    acc = _mm256_add_ps(acc, p);
                }
            }
            let mut lane = [0f32; 8];
            // SAFETY: `lane` holds eight floats.
            unsafe { _mm256_storeu_ps(lane.as_mut_ptr(), acc) };
            let mut rest = 0.0;
            for j in full..n {
                rest += u[j] * w[j];
            }
            let (term, gq) = huber_term(f.b[a] + (lanes(lane) + rest), y[r], huber, weight);
            loss += term;
            g.db[a] += gq;
            let dh = &mut g.dh[t * n..][..n];
            let (ds, dt) = g.dmods[c * 2 * n..][..2 * n].split_at_mut(n);
            let dw = &mut g.dw[a * n..][..n];
            let gv = _mm256_set1_ps(gq);
            for o in (0..full).step_by(8) {
                // SAFETY: o + 8 ≤ n, the length of every slice here.
                unsafe {
                    let uo = _mm256_loadu_ps(u.as_ptr().add(o));
                    let on = _mm256_cmp_ps::<_CMP_GT_OQ>(uo, zero);
                    let du =
                        _mm256_and_ps(_mm256_mul_ps(gv, _mm256_loadu_ps(w.as_ptr().add(o))), on);
                    let add = |p: *mut f32, v: __m256| {
                        _mm256_storeu_ps(p, _mm256_add_ps(_mm256_loadu_ps(p), v))
                    };
                    add(
                        dh.as_mut_ptr().add(o),
                        _mm256_mul_ps(du, _mm256_loadu_ps(scale.as_ptr().add(o))),
                    );
                    add(
                        ds.as_mut_ptr().add(o),
                        _mm256_mul_ps(du, _mm256_loadu_ps(h.as_ptr().add(o))),
                    );
                    add(dt.as_mut_ptr().add(o), du);
                    add(dw.as_mut_ptr().add(o), _mm256_mul_ps(gv, uo));
                }
            }
            for j in full..n {
                let du = if u[j] > 0.0 { gq * w[j] } else { 0.0 };
                dh[j] += du * scale[j];
                ds[j] += du * h[j];
                dt[j] += du;
                dw[j] += gq * u[j];
            }
        }
        loss
    }

    /// The transpose of eight rows of eight.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn t8(r: [__m256; 8]) -> [__m256; 8] {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ]
    }

    /// `dst (cols × rows) [+]= srcᵀ` (`src` rows × cols, row stride
    /// `stride`), by blocks of eight by eight.
    ///
    /// # Safety
    /// The CPU has AVX2; `(rows − 1) · stride + cols ≤ src.len()` and
    /// `rows · cols ≤ dst.len()`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn transpose(
        src: &[f32],
        rows: usize,
        cols: usize,
        stride: usize,
        dst: &mut [f32],
        add: bool,
    ) {
        let (rf, cf) = (rows / 8 * 8, cols / 8 * 8);
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        for r0 in (0..rf).step_by(8) {
            for c0 in (0..cf).step_by(8) {
                // SAFETY: rows r0..r0 + 8 < rows and columns c0..c0 + 8 ≤
                // cols of src, and the same block of dst, transposed.
                unsafe {
                    let rows8 =
                        std::array::from_fn(|k| _mm256_loadu_ps(s.add((r0 + k) * stride + c0)));
                    for (k, v) in t8(rows8).into_iter().enumerate() {
                        let at = d.add((c0 + k) * rows + r0);
                        let v = if add {
                            _mm256_add_ps(_mm256_loadu_ps(at), v)
                        } else {
                            v
                        };
                        _mm256_storeu_ps(at, v);
                    }
                }
            }
        }
        // The edges.
        for r in 0..rows {
            let from = if r < rf { cf } else { 0 };
            for c in from..cols {
                let v = src[r * stride + c];
                let o = &mut dst[c * rows + r];
                *o = if add { *o + v } else { v };
            }
        }
    }

    /// `dst[r · stride + c] += src[c · rows + r]` by blocks of eight.
    ///
    /// # Safety
    /// The CPU has AVX2; `(rows − 1) · stride + cols ≤ dst.len()` and
    /// `rows · cols ≤ src.len()`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn add_transposed(
        src: &[f32],
        rows: usize,
        cols: usize,
        dst: &mut [f32],
        stride: usize,
    ) {
        let (rf, cf) = (rows / 8 * 8, cols / 8 * 8);
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        for r0 in (0..rf).step_by(8) {
            for c0 in (0..cf).step_by(8) {
                // SAFETY: src's rows c0..c0 + 8 < cols at r0..r0 + 8 ≤
                // rows, and dst's rows r0..r0 + 8 at c0..c0 + 8 ≤ cols.
                unsafe {
                    let block =
                        std::array::from_fn(|k| _mm256_loadu_ps(s.add((c0 + k) * rows + r0)));
                    for (k, v) in t8(block).into_iter().enumerate() {
                        let at = d.add((r0 + k) * stride + c0);
                        _mm256_storeu_ps(at, _mm256_add_ps(_mm256_loadu_ps(at), v));
                    }
                }
            }
        }
        for r in 0..rows {
            let from = if r < rf { cf } else { 0 };
            for c in from..cols {
                dst[r * stride + c] += src[c * rows + r];
            }
        }
    }

    /// [`super::film_q_rows`] for four actions.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn film_q_rows4(f: FilmRows<'_>, width: usize, q: &mut [f32]) {
        let full = width / 8 * 8;
        assert!(f.w.len() >= 4 * width && f.b.len() == 4);
        for ((q, &t), &c) in q.chunks_exact_mut(4).zip(f.transition).zip(f.class) {
            let m = &f.mods[c as usize * 2 * width..][..2 * width];
            let h = &f.h[t as usize * width..][..width];
            let (scale, shift) = (&m[..width], &m[width..]);
            let zero = _mm256_setzero_ps();
            let mut acc = [zero; 4];
            for o in (0..full).step_by(8) {
                // SAFETY: o + 8 ≤ width, the length of h, scale and shift,
                // and a · width + o + 8 ≤ 4 · width ≤ w's length.
                unsafe {
                    let x = _mm256_add_ps(
                        _mm256_mul_ps(
                            _mm256_loadu_ps(h.as_ptr().add(o)),
                            _mm256_loadu_ps(scale.as_ptr().add(o)),
                        ),
                        _mm256_loadu_ps(shift.as_ptr().add(o)),
                    );
                    // max(x, 0) as `pos`: x where x > 0, else 0.
                    let u = _mm256_and_ps(x, _mm256_cmp_ps::<_CMP_GT_OQ>(x, zero));
                    for (a, acc) in acc.iter_mut().enumerate() {
                        let w = _mm256_loadu_ps(f.w.as_ptr().add(a * width + o));
                        *acc = _mm256_add_ps(*acc, _mm256_mul_ps(u, w));
                    }
                }
            }
            for (a, acc) in acc.iter().enumerate() {
                let mut lane = [0f32; 8];
                // SAFETY: `lane` holds eight floats.
                unsafe { _mm256_storeu_ps(lane.as_mut_ptr(), *acc) };
                let mut rest = 0.0;
                for j in full..width {
                    rest += pos(h[j] * scale[j] + shift[j]) * f.w[a * width + j];
                }
                q[a] = f.b[a] + (lanes(lane) + rest);
            }
        }
    }
}

/// Where [`film_loss_rows`] adds its derivatives.
#[derive(Debug)]
pub struct FilmGrads<'a> {
    /// By the trunk's units (transitions × width).
    pub dh: &'a mut [f32],
    /// By each class's scale and shift (classes × 2·width).
    pub dmods: &'a mut [f32],
    /// By the output layer's weight and bias.
    pub dw: &'a mut [f32],
    /// See `dw`.
    pub db: &'a mut [f32],
}

/// The rows' Huber loss, forward and back: each row's Q-value for its
/// `action`, its loss against `y` (threshold `huber`), and, with each
/// row's loss weighed by `weight`, the derivatives added into `g`.
/// Returns the summed loss; `u` is scratch (width).
#[allow(clippy::too_many_arguments)]
pub fn film_loss_rows(
    f: FilmRows<'_>,
    action: &[u32],
    y: &[f32],
    huber: f32,
    weight: f32,
    u: &mut [f32],
    g: FilmGrads<'_>,
) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features `avx::film_loss_rows` is
        // compiled for.
        return unsafe { avx::film_loss_rows(f, action, y, (huber, weight), u, g) };
    }
    film_loss_rows_base(f, action, y, huber, weight, u, g)
}

/// One row's loss term and its weighed derivative by the Q-value `q`.
#[inline(always)]
fn huber_term(q: f32, y: f32, huber: f32, weight: f32) -> (f64, f32) {
    let d = q - y;
    let quad = d.abs().min(huber);
    (
        (0.5 * quad * quad + huber * (d.abs() - quad)) as f64,
        d.clamp(-huber, huber) * weight,
    )
}

simd! {
    /// [`film_loss_rows`] without intrinsics.
    #[allow(clippy::too_many_arguments)]
    fn film_loss_rows_base(
        f: FilmRows<'_>,
        action: &[u32],
        y: &[f32],
        huber: f32,
        weight: f32,
        u: &mut [f32],
        g: FilmGrads<'_>,
    ) -> f64 {
        let n = u.len();
        let mut loss = 0f64;
        for r in 0..y.len() {
            let (t, c, a) = (f.transition[r] as usize, f.class[r] as usize, action[r] as usize);
            let m = &f.mods[c * 2 * n..][..2 * n];
            let (h, scale, shift) = (&f.h[t * n..][..n], &m[..n], &m[n..]);
            modulate(h, scale, shift, u);
            let w = &f.w[a * n..][..n];
            let (term, gq) = huber_term(f.b[a] + dot_lanes(u, w), y[r], huber, weight);
            loss += term;
            g.db[a] += gq;
            let u = &u[..n];
            let dh = &mut g.dh[t * n..][..n];
            let (ds, dt) = g.dmods[c * 2 * n..][..2 * n].split_at_mut(n);
            let (ds, dt) = (&mut ds[..n], &mut dt[..n]);
            let dw = &mut g.dw[a * n..][..n];
            for j in 0..n {
                let du = if u[j] > 0.0 { gq * w[j] } else { 0.0 };
                dh[j] += du * scale[j];
                ds[j] += du * h[j];
                dt[j] += du;
                dw[j] += gq * u[j];
            }
        }
        loss
    }
}

/// One GRU step's operands for every sequence: the input's products of
/// sequence i at `gi[i · gi_stride..]` (3 × hidden: gates r, z, n), the
/// state's at `gh[i · 3·hidden..]`, the state `h` (sequences × hidden).
#[derive(Clone, Copy, Debug)]
pub struct GruStep<'a> {
    /// The input's products.
    pub gi: &'a [f32],
    /// Values between two sequences' rows of `gi`.
    pub gi_stride: usize,
    /// The state's products (with its bias).
    pub gh: &'a [f32],
    /// The state before the step.
    pub h: &'a [f32],
    /// Units.
    pub hidden: usize,
}

simd! {
    /// One GRU step of every sequence, candle's: r = σ(i_r + g_r), u =
    /// σ(i_z + g_z), c = tanh(i_n + r · g_n), h' = u · h − (u − 1) · c,
    /// into `out`; with `tape`, (r, u, c) of each sequence (3 × hidden).
    pub fn gru_step(s: GruStep<'_>, out: &mut [f32], tape: Option<&mut [f32]>) {
        let n = s.hidden;
        let mut tape = tape;
        for (i, out) in out.chunks_exact_mut(n).enumerate() {
            let gi = &s.gi[i * s.gi_stride..][..3 * n];
            let gh = &s.gh[i * 3 * n..][..3 * n];
            let h = &s.h[i * n..][..n];
            let (ir, iz, i_n) = (&gi[..n], &gi[n..2 * n], &gi[2 * n..]);
            let (hr, hz, hn) = (&gh[..n], &gh[n..2 * n], &gh[2 * n..]);
            match tape.as_deref_mut() {
                Some(tape) => {
                    let (tr, rest) = tape[i * 3 * n..][..3 * n].split_at_mut(n);
                    let (tu, tc) = rest.split_at_mut(n);
                    for j in 0..n {
                        let r = sigmoid(ir[j] + hr[j]);
                        let u = sigmoid(iz[j] + hz[j]);
                        let c = tanh(i_n[j] + r * hn[j]);
                        out[j] = u * h[j] - (u - 1.0) * c;
                        (tr[j], tu[j], tc[j]) = (r, u, c);
                    }
                }
                None => {
                    for j in 0..n {
                        let r = sigmoid(ir[j] + hr[j]);
                        let u = sigmoid(iz[j] + hz[j]);
                        let c = tanh(i_n[j] + r * hn[j]);
                        out[j] = u * h[j] - (u - 1.0) * c;
                    }
                }
            }
        }
    }
}

simd! {
    /// A GRU step backward for every sequence: from the derivative `dh` by
    /// h' (replaced by the part of the derivative by h that does not go
    /// through the state's product), the tape (r, u, c), h and the state's
    /// products `gh`, the derivatives by the input's products `dgi` and the
    /// state's `dgh` (sequences × 3·hidden each).
    pub fn gru_step_backward(
        hidden: usize,
        dh: &mut [f32],
        tape: &[f32],
        h: &[f32],
        gh: &[f32],
        dgi: &mut [f32],
        dgh: &mut [f32],
    ) {
        let n = hidden;
        for (i, dh) in dh.chunks_exact_mut(n).enumerate() {
            let t = &tape[i * 3 * n..][..3 * n];
            let (tr, tu, tc) = (&t[..n], &t[n..2 * n], &t[2 * n..]);
            let (h, ghn) = (&h[i * n..][..n], &gh[i * 3 * n + 2 * n..][..n]);
            let (gr, rest) = dgi[i * 3 * n..][..3 * n].split_at_mut(n);
            let (gz, gn) = rest.split_at_mut(n);
            let (sr, rest) = dgh[i * 3 * n..][..3 * n].split_at_mut(n);
            let (sz, sn) = rest.split_at_mut(n);
            for j in 0..n {
                let (r, u, c) = (tr[j], tu[j], tc[j]);
                let d = dh[j];
                let du = d * (h[j] - c);
                let dc = d * (1.0 - u);
                let dpn = dc * (1.0 - c * c);
                let dpr = dpn * ghn[j] * r * (1.0 - r);
                let dpu = du * u * (1.0 - u);
                gr[j] = dpr;
                gz[j] = dpu;
                gn[j] = dpn;
                sr[j] = dpr;
                sz[j] = dpu;
                sn[j] = dpn * r;
                dh[j] = d * u;
            }
        }
    }
}

/// Adam's coefficients for one step, in `f32`.
#[derive(Clone, Copy, Debug)]
pub struct AdamStep {
    /// β₁, β₂.
    pub beta: (f32, f32),
    /// 1 − β₁, 1 − β₂, each rounded from its f64 value as candle rounds
    /// its scalars (1 − 0.999 in f32 arithmetic is 1.3e-5 off).
    pub one_minus: (f32, f32),
    /// 1 / (1 − β₁ᵗ), 1 / (1 − β₂ᵗ).
    pub scale: (f32, f32),
    /// The learning rate.
    pub lr: f32,
    /// ε.
    pub eps: f32,
    /// 1 − lr · weight decay.
    pub decay: f32,
}

simd! {
    /// One Adam step on parameters `p` with gradient `g` and moments `m`,
    /// `v`, as candle-nn's `AdamW` computes it.
    pub fn adam(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], k: AdamStep) {
        let (b1, b2) = k.beta;
        let (c1, c2) = k.one_minus;
        let n = p.len();
        let (m, v, g) = (&mut m[..n], &mut v[..n], &g[..n]);
        for i in 0..n {
            let g = g[i];
            let mi = m[i] * b1 + g * c1;
            let vi = v[i] * b2 + (g * g) * c2;
            m[i] = mi;
            v[i] = vi;
            let step = (mi * k.scale.0) / ((vi * k.scale.1).sqrt() + k.eps);
            p[i] = p[i] * k.decay - step * k.lr;
        }
    }
}

/// `dst (cols × rows) = srcᵀ` for `src` a `rows × cols` block read with
/// row stride `stride`.
pub fn transpose(src: &[f32], rows: usize, cols: usize, stride: usize, dst: &mut [f32]) {
    transpose_into(src, rows, cols, stride, dst, false);
}

/// `dst[r · stride + c] += src[c · rows + r]`: adds the transpose of the
/// `cols × rows` matrix `src` to a `rows × cols` block of stride `stride`.
pub fn add_transposed(src: &[f32], rows: usize, cols: usize, dst: &mut [f32], stride: usize) {
    if rows == 0 || cols == 0 {
        return;
    }
    assert!((rows - 1) * stride + cols <= dst.len() && rows * cols <= src.len());
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2; the extents are checked above.
        unsafe { avx::add_transposed(src, rows, cols, dst, stride) };
        return;
    }
    for r in 0..rows {
        let row = &mut dst[r * stride..][..cols];
        for (c, v) in row.iter_mut().enumerate() {
            *v += src[c * rows + r];
        }
    }
}

/// [`transpose`]; `add` adds into `dst` instead.
fn transpose_into(
    src: &[f32],
    rows: usize,
    cols: usize,
    stride: usize,
    dst: &mut [f32],
    add: bool,
) {
    if rows == 0 || cols == 0 {
        return;
    }
    assert!((rows - 1) * stride + cols <= src.len() && rows * cols <= dst.len());
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2; the extents are checked above.
        unsafe { avx::transpose(src, rows, cols, stride, dst, add) };
        return;
    }
    for r in 0..rows {
        for (c, &v) in src[r * stride..][..cols].iter().enumerate() {
            let d = &mut dst[c * rows + r];
            *d = if add { *d + v } else { v };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                for l in 0..k {
                    c[i * n + j] += a[i * k + l] * b[l * n + j];
                }
            }
        }
        c
    }

    #[test]
    fn gemm_multiplies_strided_views_and_accumulates() {
        let (m, n, k) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 2.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| 1.0 - i as f32 * 0.25).collect();
        let want = naive(m, n, k, &a, &b);
        let mut c = vec![9f32; m * n];
        gemm((m, n, k), &mut c, n, false, (&a, k, 1), (&b, n, 1));
        assert_eq!(c, want);
        // bᵀ stored as n × k, read through strides.
        let mut bt = vec![0f32; n * k];
        transpose(&b, k, n, n, &mut bt);
        let mut c2 = vec![1f32; m * n];
        gemm((m, n, k), &mut c2, n, true, (&a, k, 1), (&bt, 1, k));
        let plus_one: Vec<f32> = want.iter().map(|v| v + 1.0).collect();
        assert_eq!(c2, plus_one);
        let mut back = vec![0f32; k * n];
        add_transposed(&bt, k, n, &mut back, n);
        assert_eq!(back, b);
    }

    /// The AVX product and the portable one give the same bits.
    #[test]
    fn sparse_products_are_the_same_on_every_path() {
        for out in [96, 256, 70, 5] {
            let cols = 13;
            let wt: Vec<f32> = (0..cols * out).map(|i| ((i as f32) * 0.37).sin()).collect();
            let mut rows = Vec::new();
            let (mut ptr, mut idx, mut val) = (vec![0], Vec::new(), Vec::new());
            for r in 0..6 {
                let row: Vec<f32> = (0..cols)
                    .map(|j| {
                        if (j + r) % 3 == 0 {
                            j as f32 - 2.5
                        } else {
                            0.0
                        }
                    })
                    .collect();
                nonzeros(&row, &mut idx, &mut val);
                ptr.push(idx.len());
                rows.push(row);
            }
            let s = SparseRows {
                ptr: &ptr,
                idx: &idx,
                val: &val,
            };
            let sel = RowSel {
                first: 1,
                stride: 2,
                count: 3,
            };
            let y0: Vec<f32> = (0..3 * out).map(|i| i as f32 * 0.01).collect();
            let (mut fast, mut base) = (y0.clone(), y0.clone());
            spmm(s, sel, &wt, out, &mut fast);
            spmm_base(s, sel, &wt, out, &mut base);
            assert_eq!(fast, base, "{out} outputs");
            for k in 0..3 {
                let row = &rows[1 + 2 * k];
                for o in 0..out {
                    let want: f32 =
                        y0[k * out + o] + (0..cols).map(|j| row[j] * wt[j * out + o]).sum::<f32>();
                    assert!((fast[k * out + o] - want).abs() < 1e-4);
                }
            }
        }
    }

    /// The AVX rows and the portable rows give the same bits.
    #[test]
    fn film_rows_are_the_same_on_every_path() {
        let (width, transitions, classes) = (37, 3, 2);
        let v = |n: usize, k: f32| -> Vec<f32> {
            (0..n).map(|i| ((i as f32 + k) * 0.71).sin()).collect()
        };
        let (h, mods, w, b) = (
            v(transitions * width, 1.0),
            v(classes * 2 * width, 2.0),
            v(4 * width, 3.0),
            v(4, 4.0),
        );
        let (transition, class) = (vec![0, 1, 2, 1, 0], vec![1, 0, 1, 1, 0]);
        let f = FilmRows {
            h: &h,
            mods: &mods,
            w: &w,
            b: &b,
            transition: &transition,
            class: &class,
        };
        let mut u = vec![0f32; width];
        let (mut fast, mut base) = (vec![0f32; 20], vec![0f32; 20]);
        film_q_rows(f, &mut u, &mut fast);
        film_q_rows_base(f, &mut u, &mut base);
        assert_eq!(fast, base);
        // The loss rows too, losses and derivatives.
        let (action, y) = (vec![0, 3, 1, 2, 3], vec![0.5, -1.0, 2.0, 0.0, 9.0]);
        let grads = |base: bool| {
            let (mut dh, mut dm, mut dw, mut db) = (
                vec![0f32; transitions * width],
                vec![0f32; classes * 2 * width],
                vec![0f32; 4 * width],
                vec![0f32; 4],
            );
            let g = FilmGrads {
                dh: &mut dh,
                dmods: &mut dm,
                dw: &mut dw,
                db: &mut db,
            };
            let mut u = vec![0f32; width];
            let loss = if base {
                film_loss_rows_base(f, &action, &y, 1.0, 0.2, &mut u, g)
            } else {
                film_loss_rows(f, &action, &y, 1.0, 0.2, &mut u, g)
            };
            (loss, dh, dm, dw, db)
        };
        let (ours, theirs) = (grads(false), grads(true));
        assert_eq!(ours, theirs);
        assert!(ours.0 > 0.0 && ours.2.iter().any(|&v| v != 0.0));
        // And one by hand.
        let row = |t: usize, c: usize, a: usize| -> f32 {
            let m = &mods[c * 2 * width..];
            b[a] + (0..width)
                .map(|j| (h[t * width + j] * m[j] + m[width + j]).max(0.0) * w[a * width + j])
                .sum::<f32>()
        };
        for r in 0..5 {
            for a in 0..4 {
                let want = row(transition[r] as usize, class[r] as usize, a);
                assert!((fast[r * 4 + a] - want).abs() < 1e-5, "row {r} action {a}");
            }
        }
    }

    #[test]
    fn transposes_of_blocks_and_edges_are_the_scalar_ones() {
        for (rows, cols, stride) in [
            (8, 8, 8),
            (37, 29, 31),
            (96, 254, 254),
            (3, 17, 20),
            (16, 5, 5),
        ] {
            let src: Vec<f32> = (0..(rows - 1) * stride + cols).map(|i| i as f32).collect();
            let mut want = vec![0f32; rows * cols];
            for r in 0..rows {
                for c in 0..cols {
                    want[c * rows + r] = src[r * stride + c];
                }
            }
            let mut got = vec![f32::NAN; rows * cols];
            transpose(&src, rows, cols, stride, &mut got);
            assert_eq!(got, want, "{rows} × {cols}");
            // Back, added to a block of stride `stride`.
            let mut back = vec![1f32; (rows - 1) * stride + cols];
            add_transposed(&want, rows, cols, &mut back, stride);
            for r in 0..rows {
                for c in 0..cols {
                    assert_eq!(back[r * stride + c], src[r * stride + c] + 1.0);
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "b is too short")]
    fn gemm_refuses_an_operand_shorter_than_its_extent() {
        let mut c = vec![0f32; 4];
        gemm(
            (2, 2, 2),
            &mut c,
            2,
            false,
            (&[1.0; 4], 2, 1),
            (&[1.0; 3], 2, 1),
        );
    }

    #[test]
    fn exp_and_its_functions_are_libms_to_float_precision() {
        for i in -2000..=2000 {
            let x = i as f32 * 0.01;
            let (ours, libm) = (exp(x), x.exp());
            assert!(
                (ours - libm).abs() <= 3e-7 * libm,
                "exp({x}): {ours} against {libm}"
            );
            assert!((tanh(x) - x.tanh()).abs() <= 3e-7, "tanh({x})");
            let s = 1.0 / (1.0 + (-x).exp());
            assert!((sigmoid(x) - s).abs() <= 3e-7 * s.max(1e-3), "sigmoid({x})");
        }
        // Far out, the limits.
        assert_eq!(tanh(50.0), 1.0);
        assert_eq!(tanh(-50.0), -1.0);
        assert!((0.0..1e-30).contains(&sigmoid(-200.0)));
        assert!(sigmoid(200.0) == 1.0 && exp(-200.0) > 0.0);
    }

    #[test]
    fn the_dot_product_sums_every_element() {
        for len in [0, 1, 7, 8, 9, 31, 256] {
            let a: Vec<f32> = (0..len).map(|i| (i % 5) as f32).collect();
            let b: Vec<f32> = (0..len).map(|i| (i % 3) as f32 - 1.0).collect();
            let want: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert_eq!(dot_lanes(&a, &b), want, "length {len}");
        }
    }
}
