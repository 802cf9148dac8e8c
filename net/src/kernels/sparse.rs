//! Sparse rows and the products over them, the element-wise loops of the
//! trunk's backward pass, and transposes.

use super::film::pos;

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
        unsafe { super::avx::spmm(s, rows, wt, out, y) };
        return;
    }
    spmm_base(s, rows, wt, out, y);
}

simd! {
    /// [`spmm`] without intrinsics.
    pub(super) fn spmm_base(s: SparseRows<'_>, rows: RowSel, wt: &[f32], out: usize, y: &mut [f32]) {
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
        unsafe { super::avx::add_transposed(src, rows, cols, dst, stride) };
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
        unsafe { super::avx::transpose(src, rows, cols, stride, dst, add) };
        return;
    }
    for r in 0..rows {
        for (c, &v) in src[r * stride..][..cols].iter().enumerate() {
            let d = &mut dst[c * rows + r];
            *d = if add { *d + v } else { v };
        }
    }
}
