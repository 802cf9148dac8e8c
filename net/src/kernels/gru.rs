//! The context GRU's step and its backward pass, and the float functions
//! they need, each the same on every path.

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
pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = 1 − 2 / (e^{2x} + 1), from [`exp`].
#[inline(always)]
pub(super) fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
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
