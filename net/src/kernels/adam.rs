//! Adam's step over one variable's storage, in place.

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
