//! The AVX2 forms of the loops the compiler does not vectorise well by
//! itself; each adds in the lanes and order of its portable form, so the
//! results are the same.

use std::arch::x86_64::*;

use super::film::{FilmGrads, FilmRows, huber_term, lanes, modulate, pos};
use super::sparse::{RowSel, SparseRows};

/// [`super::spmm`], a block of 64 outputs at a time held in registers
/// over the row's entries, added in the same order.
///
/// # Safety
/// The CPU has AVX2; the rows' columns index rows of `wt`, and `y`
/// holds `rows.count` rows of `out`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn spmm(s: SparseRows<'_>, rows: RowSel, wt: &[f32], out: usize, y: &mut [f32]) {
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
                        *acc =
                            _mm256_add_ps(*acc, _mm256_mul_ps(vv, _mm256_loadu_ps(wj.add(8 * l))));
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
                let du = _mm256_and_ps(_mm256_mul_ps(gv, _mm256_loadu_ps(w.as_ptr().add(o))), on);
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
                let rows8 = std::array::from_fn(|k| _mm256_loadu_ps(s.add((r0 + k) * stride + c0)));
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
                let block = std::array::from_fn(|k| _mm256_loadu_ps(s.add((c0 + k) * rows + r0)));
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
