//! The FiLM head's rows: the Q-values of every (transition, sub-task) row,
//! and the loss of the action taken with its derivatives, one pass a row.

/// max(x, 0) as a compare and select, which vectorises to one `max`
/// (`f32::max` also orders NaNs, at several instructions a lane).
#[inline(always)]
pub(super) fn pos(x: f32) -> f32 {
    if x > 0.0 { x } else { 0.0 }
}

/// The sum of eight lanes, in a fixed order.
#[inline(always)]
pub(super) fn lanes(acc: [f32; 8]) -> f32 {
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
}

/// Σ a_i · b_i in eight lanes, then the lanes.
#[inline(always)]
pub(super) fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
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
pub(super) fn film_row4(
    h: &[f32],
    scale: &[f32],
    shift: &[f32],
    w: &[f32],
    b: &[f32],
    q: &mut [f32],
) {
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
pub(super) fn modulate(h: &[f32], scale: &[f32], shift: &[f32], u: &mut [f32]) {
    for (((u, h), s), t) in u.iter_mut().zip(h).zip(scale).zip(shift) {
        *u = pos(h * s + t);
    }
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
        unsafe { super::avx::film_q_rows4(f, u.len(), q) };
        return;
    }
    film_q_rows_base(f, u, q);
}

simd! {
    /// [`film_q_rows`] without intrinsics.
    pub(super) fn film_q_rows_base(f: FilmRows<'_>, u: &mut [f32], q: &mut [f32]) {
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
        return unsafe { super::avx::film_loss_rows(f, action, y, (huber, weight), u, g) };
    }
    film_loss_rows_base(f, action, y, huber, weight, u, g)
}

/// One row's loss term and its weighed derivative by the Q-value `q`.
#[inline(always)]
pub(super) fn huber_term(q: f32, y: f32, huber: f32, weight: f32) -> (f64, f32) {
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
    pub(super) fn film_loss_rows_base(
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
