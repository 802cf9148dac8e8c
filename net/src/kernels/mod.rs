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

pub mod adam;
#[cfg(target_arch = "x86_64")]
mod avx;
pub mod film;
pub mod gru;
pub mod sparse;
pub mod vin;

pub use adam::{AdamStep, adam};
pub use film::{FilmGrads, FilmRows, film_loss_rows, film_q_rows};
pub use gru::{GruStep, exp, gru_step, gru_step_backward};
pub use sparse::{
    RowSel, SparseRows, add_transposed, nonzeros, relu, relu_backward, spmm, spmm_t, sum_rows,
    transpose,
};

#[cfg(test)]
mod tests {
    use super::film::{dot_lanes, film_loss_rows_base, film_q_rows_base};
    use super::gru::{sigmoid, tanh};
    use super::sparse::spmm_base;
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
