//! The value-iteration network's sweeps (the `vin` module): one step of
//! value iteration over every cell and lane, and its backward pass, with
//! AVX2 forms that make the same additions in the same order.

/// The nine cells of a 3×3 neighbourhood, row-major; tap 4 is the cell
/// itself.
pub const TAPS: usize = 9;
/// Moves.
pub(crate) const ACTIONS: usize = 4;
/// No free cell there (a wall, or outside the map).
pub(crate) const NONE: u32 = u32::MAX;
/// Sub-tasks a sweep iterates together, one per SIMD lane.
pub const LANES: usize = 8;

/// One value-iteration step over every cell and lane: Q into `q`
/// (`[(x · 4 + a) · LANES + j]`), the new values and maximising actions
/// appended; returns the largest change.
pub(crate) fn sweep(
    pt: &[f32],
    padded: &[u32],
    u: &[f32],
    q: &mut [f32],
    values: &mut Vec<f32>,
    argmax: &mut Vec<u8>,
) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        return unsafe { sweep_avx2(pt, padded, u, q, values, argmax) };
    }
    sweep_lanes(pt, padded, u, q, values, argmax)
}

/// [`sweep`] compiled for AVX2: the same additions in the same order,
/// eight lanes to a register (no fused multiply-add, so the results are
/// the same to the bit).
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sweep_avx2(
    pt: &[f32],
    padded: &[u32],
    u: &[f32],
    q: &mut [f32],
    values: &mut Vec<f32>,
    argmax: &mut Vec<u8>,
) -> f32 {
    sweep_lanes(pt, padded, u, q, values, argmax)
}

#[inline(always)]
fn sweep_lanes(
    pt: &[f32],
    padded: &[u32],
    u: &[f32],
    q: &mut [f32],
    values: &mut Vec<f32>,
    argmax: &mut Vec<u8>,
) -> f32 {
    let n = q.len() / (ACTIONS * LANES);
    let last = values.len() - n * LANES;
    let mut change = 0.0f32;
    for x in 0..n {
        let nb = &padded[x * TAPS..][..TAPS];
        let px = &pt[x * TAPS * ACTIONS..][..TAPS * ACTIONS];
        let mut acc = [[0.0f32; LANES]; ACTIONS];
        for t in 0..TAPS {
            let ut: &[f32; LANES] = u[nb[t] as usize * LANES..][..LANES]
                .try_into()
                .expect("a lane row");
            for a in 0..ACTIONS {
                let w = px[t * ACTIONS + a];
                for j in 0..LANES {
                    acc[a][j] += w * ut[j];
                }
            }
        }
        let mut best = acc[0];
        let mut arg = [0u8; LANES];
        for (a, row) in acc.iter().enumerate().skip(1) {
            for j in 0..LANES {
                if row[j] > best[j] {
                    best[j] = row[j];
                    arg[j] = a as u8;
                }
            }
        }
        for (a, row) in acc.iter().enumerate() {
            q[(x * ACTIONS + a) * LANES..][..LANES].copy_from_slice(row);
        }
        for j in 0..LANES {
            change = change.max((best[j] - values[last + x * LANES + j]).abs());
        }
        values.extend_from_slice(&best);
        argmax.extend_from_slice(&arg);
    }
    change
}

/// One iteration's backward sweep: the gradient on each cell's Q (along
/// its maximum from `gv`, plus the loss's at the last iteration) into the
/// model's (`dp`, transposed layout, one sum per lane, which the caller
/// adds up at the end) and the entered cells' (`gu`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn back_sweep(
    pt: &[f32],
    padded: &[u32],
    u: &[f32],
    gv: &[f32],
    arg: &[u8],
    last: Option<(&[u32; LANES], &[f32])>,
    dp: &mut [f32],
    gu: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        return unsafe { back_sweep_avx2(pt, padded, u, gv, arg, last, dp, gu) };
    }
    back_sweep_lanes(pt, padded, u, gv, arg, last, dp, gu)
}

/// [`back_sweep`] compiled for AVX2, as [`sweep_avx2`] is.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn back_sweep_avx2(
    pt: &[f32],
    padded: &[u32],
    u: &[f32],
    gv: &[f32],
    arg: &[u8],
    last: Option<(&[u32; LANES], &[f32])>,
    dp: &mut [f32],
    gu: &mut [f32],
) {
    back_sweep_lanes(pt, padded, u, gv, arg, last, dp, gu)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn back_sweep_lanes(
    pt: &[f32],
    padded: &[u32],
    u: &[f32],
    gv: &[f32],
    arg: &[u8],
    last: Option<(&[u32; LANES], &[f32])>,
    dp: &mut [f32],
    gu: &mut [f32],
) {
    let n = padded.len() / TAPS;
    for x in 0..n {
        let mut g = [[0.0f32; LANES]; ACTIONS];
        let mut any = false;
        for j in 0..LANES {
            let v = gv[x * LANES + j];
            g[arg[x * LANES + j] as usize][j] = v;
            any |= v != 0.0;
        }
        if let Some((group, gq)) = last {
            for (j, &c) in group.iter().enumerate() {
                if c == NONE {
                    continue;
                }
                for (a, row) in g.iter_mut().enumerate() {
                    let v = gq[(c as usize * n + x) * ACTIONS + a];
                    row[j] += v;
                    any |= v != 0.0;
                }
            }
        }
        if !any {
            continue;
        }
        let nb = &padded[x * TAPS..][..TAPS];
        let base = x * TAPS * ACTIONS;
        for t in 0..TAPS {
            let y = nb[t] as usize;
            let ut: &[f32; LANES] = u[y * LANES..][..LANES].try_into().expect("a lane row");
            let px = &pt[base + t * ACTIONS..][..ACTIONS];
            let mut back = [0.0f32; LANES];
            for a in 0..ACTIONS {
                let d = &mut dp[(base + t * ACTIONS + a) * LANES..][..LANES];
                for j in 0..LANES {
                    d[j] += g[a][j] * ut[j];
                    back[j] += g[a][j] * px[a];
                }
            }
            for (o, b) in gu[y * LANES..][..LANES].iter_mut().zip(back) {
                *o += b;
            }
        }
    }
}
