//! A value-iteration network over the floor plan (after Tamar et al.,
//! "Value Iteration Networks", 2016): the network plans on a map it has
//! never seen by running value iteration through a transition model it
//! learns from the map's walls.
//!
//! What the network reads is raw: the floor plan (which cells are walls,
//! which carry which place) and its own cell. What it is given is the
//! task's automaton, as every LTL-guided learner is (LPOPL's progression,
//! reward machines' counterfactual updates): entering a cell whose label
//! moves sub-task ψ on makes the sub-task ψ' = table\[ψ\]\[L(cell)\]. What it
//! is not given is the dynamics: which cell a move leads to, and that walls
//! block. Those it learns, as a local model P_a(t | walls around x) over
//! the nine cells of x's 3×3 neighbourhood, from nothing but the loss.
//!
//! With its parameters θ (4 × 9 logits), φ (4 × 9 × 9: how each of the
//! nine wall flags around x moves each logit) and γ̂ (a learned discount):
//! - `P_a(t | x) = softmax_t(θ_at + Σ_t' φ_att' · wall(x + t'))`;
//! - `Q_ψ(x, a) = Σ_t P_a(t | x) · U_ψ(x + t)`, where entering a cell y is
//!   worth `U_ψ(y)` = 1 if it finishes the task, 0 if it fails it or is a
//!   wall, `γ̂ · V_ψ'(y)` if its label moves ψ on to ψ', and `γ̂ · V_ψ(y)`
//!   otherwise;
//! - `V_ψ(x) = max_a Q_ψ(x, a)`, iterated from 0 until it settles.
//!
//! Sub-tasks are solved successors first (the progression graph of a
//! co-safe task has no cycle but self-loops), so each one's iterations
//! read its successors' settled values. The exact dynamics are one point
//! of this family (P = 1 on the move's cell, or on x itself when that cell
//! is a wall; γ̂ = γ): then Q is Q* exactly, on every map.
//!
//! Forward and backward are written out here (backpropagation through the
//! iterations, along each maximum's action), on the free cells only.

/// The nine cells of a 3×3 neighbourhood, row-major; tap 4 is the cell
/// itself.
pub const TAPS: usize = 9;
/// Moves.
const ACTIONS: usize = 4;
/// No free cell there (a wall, or outside the map).
const NONE: u32 = u32::MAX;

/// Floating-point operations of one value-iteration step on one cell:
/// four actions, nine taps, a multiply and an add each.
pub const FLOPS_PER_CELL_STEP: usize = ACTIONS * TAPS * 2;

/// The number of parameters: θ, φ, the discount's logit, the readout's
/// log-scale.
pub const PARAMS: usize = ACTIONS * TAPS + ACTIONS * TAPS * TAPS + 2;
const PHI: usize = ACTIONS * TAPS;
const GAMMA: usize = PHI + ACTIONS * TAPS * TAPS;
const SCALE: usize = GAMMA + 1;

/// One map's planning problem: its free cells' neighbourhoods and how
/// entering each cell moves each sub-task on.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Free cells.
    pub cells: usize,
    /// `neighbours[x · 9 + t]`: the free cell at tap t of x, or none.
    pub neighbours: Vec<u32>,
    /// The same with none as `cells`, a cell worth 0 that the loops read
    /// without a branch.
    padded: Vec<u32>,
    /// Sub-task classes (0 is true, 1 is false).
    pub classes: usize,
    /// `next[ψ · cells + y]`: the sub-task after entering y under ψ.
    pub next: Vec<u32>,
    /// The non-terminal classes, successors first.
    pub order: Vec<usize>,
}

impl Layout {
    /// A layout of `cells` free cells with their neighbourhoods and
    /// progression table; `Err` when the progression has a cycle other
    /// than a self-loop.
    pub fn new(
        cells: usize,
        neighbours: Vec<u32>,
        classes: usize,
        next: Vec<u32>,
    ) -> Result<Layout, String> {
        assert_eq!(neighbours.len(), cells * TAPS);
        assert_eq!(next.len(), classes * cells);
        // Depth-first post-order over successors: successors first.
        let succ: Vec<Vec<usize>> = (0..classes)
            .map(|s| {
                let mut v: Vec<usize> = next[s * cells..(s + 1) * cells]
                    .iter()
                    .map(|&n| n as usize)
                    .filter(|&n| n != s && n >= 2)
                    .collect();
                v.sort_unstable();
                v.dedup();
                v
            })
            .collect();
        let mut state = vec![0u8; classes];
        let mut order = Vec::new();
        for root in 2..classes {
            if state[root] != 0 {
                continue;
            }
            let mut stack = vec![(root, 0usize)];
            state[root] = 1;
            while let Some(&mut (s, ref mut i)) = stack.last_mut() {
                if let Some(&n) = succ[s].get(*i) {
                    *i += 1;
                    match state[n] {
                        0 => {
                            state[n] = 1;
                            stack.push((n, 0));
                        }
                        1 => return Err("the sub-tasks' progression has a cycle".into()),
                        _ => {}
                    }
                } else {
                    state[s] = 2;
                    order.push(s);
                    stack.pop();
                }
            }
        }
        let padded = neighbours
            .iter()
            .map(|&nb| if nb == NONE { cells as u32 } else { nb })
            .collect();
        Ok(Layout {
            cells,
            neighbours,
            padded,
            classes,
            next,
            order,
        })
    }
}

/// A forward pass on one layout, with what the backward pass reads.
#[derive(Clone, Debug)]
pub struct Plan {
    /// `p[(x · 4 + a) · 9 + t]`.
    p: Vec<f32>,
    /// The same as `[(x · 9 + t) · 4 + a]`, as the iterations read it.
    pt: Vec<f32>,
    /// Per class: the values of every iteration, `(k · cells + x)`.
    values: Vec<Vec<f32>>,
    /// Per class: each iteration's maximising action, `(k − 1) · cells + x`.
    argmax: Vec<Vec<u8>>,
    /// `q[(ψ · cells + x) · 4 + a]` of the last iteration.
    pub q: Vec<f32>,
    gamma: f32,
}

impl Plan {
    /// Value-iteration steps taken, over every sub-task.
    pub fn iterations(&self, cells: usize) -> usize {
        self.values
            .iter()
            .map(|v| (v.len() / cells.max(1)).saturating_sub(1))
            .sum()
    }

    /// The settled value of class `s` at every cell.
    fn settled(&self, s: usize, cells: usize) -> &[f32] {
        let v = &self.values[s];
        &v[v.len() - cells..]
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Fresh parameters: a uniform model (every tap alike), γ̂ = σ(2) ≈ 0.88,
/// readout scale 10.
pub fn init() -> Vec<f32> {
    let mut p = vec![0.0; PARAMS];
    p[GAMMA] = 2.0;
    p[SCALE] = 10f32.ln();
    p
}

/// Sets `params` to the exact dynamics of a grid (each move's cell gets
/// all the probability, or the cell itself when a wall is there) and γ̂ =
/// `gamma`: then Q is Q* on every map. A reference point for tests, never
/// a starting point for learning.
pub fn set_exact(params: &mut [f32], gamma: f32) {
    // Up, right, down, left: the taps of (−1, 0), (0, 1), (1, 0), (0, −1).
    let tap = [1usize, 5, 7, 3];
    for (a, &t) in tap.iter().enumerate() {
        params[a * TAPS + t] = 30.0;
        params[PHI + (a * TAPS + t) * TAPS + t] = -60.0;
        params[PHI + (a * TAPS + 4) * TAPS + t] = 30.0;
    }
    params[GAMMA] = (gamma / (1.0 - gamma)).ln();
}

/// The readout's scale: logits are `scale · Q`.
pub fn scale(params: &[f32]) -> f32 {
    params[SCALE].exp()
}

/// Runs value iteration on `layout` with `params`, for at most
/// `max_iterations` per sub-task, until no value moves by more than
/// `tolerance`.
pub fn forward(params: &[f32], layout: &Layout, max_iterations: usize, tolerance: f32) -> Plan {
    let n = layout.cells;
    let gamma = sigmoid(params[GAMMA]);
    let mut p = vec![0.0f32; n * ACTIONS * TAPS];
    for x in 0..n {
        let walls = &layout.neighbours[x * TAPS..][..TAPS];
        for a in 0..ACTIONS {
            let out = &mut p[(x * ACTIONS + a) * TAPS..][..TAPS];
            for (t, o) in out.iter_mut().enumerate() {
                let mut l = params[a * TAPS + t];
                let phi = &params[PHI + (a * TAPS + t) * TAPS..][..TAPS];
                for (tp, &nb) in walls.iter().enumerate() {
                    if nb == NONE {
                        l += phi[tp];
                    }
                }
                *o = l;
            }
            let m = out.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0;
            for o in out.iter_mut() {
                *o = (*o - m).exp();
                sum += *o;
            }
            for o in out.iter_mut() {
                *o /= sum;
            }
        }
    }
    let mut pt = vec![0.0f32; p.len()];
    for x in 0..n {
        for a in 0..ACTIONS {
            for t in 0..TAPS {
                pt[(x * TAPS + t) * ACTIONS + a] = p[(x * ACTIONS + a) * TAPS + t];
            }
        }
    }
    let mut plan = Plan {
        p,
        pt,
        values: vec![Vec::new(); layout.classes],
        argmax: vec![Vec::new(); layout.classes],
        q: vec![0.0; layout.classes * n * ACTIONS],
        gamma,
    };
    // One more cell than the map's: the wall every missing tap reads.
    let mut u = vec![0.0f32; n + 1];
    let mut fixed = vec![0.0f32; n];
    let mut own = vec![false; n];
    for &s in &layout.order {
        // What entering each cell is worth when it moves s on (fixed), and
        // which cells keep s (own).
        let next = &layout.next[s * n..(s + 1) * n];
        for y in 0..n {
            let to = next[y] as usize;
            own[y] = to == s;
            fixed[y] = match to {
                0 => 1.0,
                1 => 0.0,
                _ if to == s => 0.0,
                _ => gamma * plan.settled(to, n)[y],
            };
        }
        let mut values = vec![0.0f32; n];
        let mut argmax = Vec::new();
        let q = &mut plan.q[s * n * ACTIONS..(s + 1) * n * ACTIONS];
        for _ in 0..max_iterations {
            let last = values.len() - n;
            for y in 0..n {
                u[y] = if own[y] {
                    gamma * values[last + y]
                } else {
                    fixed[y]
                };
            }
            let change = sweep(&plan.pt, &layout.padded, &u, q, &mut values, &mut argmax);
            if change <= tolerance {
                break;
            }
        }
        plan.values[s] = values;
        plan.argmax[s] = argmax;
    }
    plan
}

/// One value-iteration step over every cell: Q into `q`, the new values
/// and maximising actions appended; returns the largest change.
fn sweep(
    pt: &[f32],
    padded: &[u32],
    u: &[f32],
    q: &mut [f32],
    values: &mut Vec<f32>,
    argmax: &mut Vec<u8>,
) -> f32 {
    let n = q.len() / ACTIONS;
    let last = values.len() - n;
    let mut change = 0.0f32;
    for x in 0..n {
        let nb = &padded[x * TAPS..][..TAPS];
        let px = &pt[x * TAPS * ACTIONS..][..TAPS * ACTIONS];
        let mut acc = [0.0f32; ACTIONS];
        for t in 0..TAPS {
            let ut = u[nb[t] as usize];
            for a in 0..ACTIONS {
                acc[a] += px[t * ACTIONS + a] * ut;
            }
        }
        q[x * ACTIONS..][..ACTIONS].copy_from_slice(&acc);
        let mut arg = 0;
        for a in 1..ACTIONS {
            if acc[a] > acc[arg] {
                arg = a;
            }
        }
        let before = values[last + x];
        values.push(acc[arg]);
        argmax.push(arg as u8);
        change = change.max((acc[arg] - before).abs());
    }
    change
}

/// Adds to `grads` the gradient of a loss whose gradient with respect to
/// the last iteration's Q is `gq` (laid out as [`Plan::q`]).
pub fn backward(params: &[f32], layout: &Layout, plan: &Plan, gq: &[f32], grads: &mut [f32]) {
    let n = layout.cells;
    let gamma = plan.gamma;
    let mut dp = vec![0.0f32; plan.p.len()];
    let mut dgamma = 0.0f32;
    // The gradient on each class's settled values, from its predecessors.
    let mut g_settled: Vec<Vec<f32>> = vec![Vec::new(); layout.classes];
    let mut gv = vec![0.0f32; n];
    // As in the forward pass, one more cell: the wall.
    let mut gu = vec![0.0f32; n + 1];
    let mut u = vec![0.0f32; n + 1];
    for &s in layout.order.iter().rev() {
        let next = &layout.next[s * n..(s + 1) * n];
        let values = &plan.values[s];
        let iterations = values.len() / n - 1;
        if iterations == 0 {
            continue;
        }
        let settled_in = std::mem::take(&mut g_settled[s]);
        gv.iter_mut().for_each(|g| *g = 0.0);
        if !settled_in.is_empty() {
            gv.copy_from_slice(&settled_in);
        }
        for k in (1..=iterations).rev() {
            let before = &values[(k - 1) * n..k * n];
            for y in 0..n {
                let to = next[y] as usize;
                u[y] = match to {
                    0 => 1.0,
                    1 => 0.0,
                    _ if to == s => gamma * before[y],
                    _ => gamma * plan.settled(to, n)[y],
                };
            }
            gu.iter_mut().for_each(|g| *g = 0.0);
            let arg = &plan.argmax[s][(k - 1) * n..k * n];
            for x in 0..n {
                let nb = &layout.padded[x * TAPS..][..TAPS];
                let mut g = [0.0f32; ACTIONS];
                g[arg[x] as usize] = gv[x];
                if k == iterations {
                    for (a, g) in g.iter_mut().enumerate() {
                        *g += gq[(s * n + x) * ACTIONS + a];
                    }
                }
                if g.iter().all(|&g| g == 0.0) {
                    continue;
                }
                let base = x * TAPS * ACTIONS;
                for t in 0..TAPS {
                    let y = nb[t] as usize;
                    let (px, dx) = (
                        &plan.pt[base + t * ACTIONS..][..ACTIONS],
                        &mut dp[base + t * ACTIONS..][..ACTIONS],
                    );
                    let mut back = 0.0;
                    for a in 0..ACTIONS {
                        dx[a] += g[a] * u[y];
                        back += g[a] * px[a];
                    }
                    gu[y] += back;
                }
            }
            gv.iter_mut().for_each(|g| *g = 0.0);
            for y in 0..n {
                if gu[y] == 0.0 {
                    continue;
                }
                let to = next[y] as usize;
                if to == s {
                    gv[y] += gamma * gu[y];
                    dgamma += gu[y] * before[y];
                } else if to >= 2 {
                    let into = &mut g_settled[to];
                    if into.is_empty() {
                        into.resize(n, 0.0);
                    }
                    into[y] += gamma * gu[y];
                    dgamma += gu[y] * plan.settled(to, n)[y];
                }
            }
        }
    }
    grads[GAMMA] += dgamma * gamma * (1.0 - gamma);
    // Through the softmax to θ and φ.
    for x in 0..n {
        let nb = &layout.neighbours[x * TAPS..][..TAPS];
        for a in 0..ACTIONS {
            let base = (x * ACTIONS + a) * TAPS;
            let pa = &plan.p[base..base + TAPS];
            let da: [f32; TAPS] = std::array::from_fn(|t| dp[(x * TAPS + t) * ACTIONS + a]);
            let dot: f32 = pa.iter().zip(&da).map(|(p, d)| p * d).sum();
            for t in 0..TAPS {
                let dl = pa[t] * (da[t] - dot);
                if dl == 0.0 {
                    continue;
                }
                grads[a * TAPS + t] += dl;
                let phi = PHI + (a * TAPS + t) * TAPS;
                for (tp, &w) in nb.iter().enumerate() {
                    if w == NONE {
                        grads[phi + tp] += dl;
                    }
                }
            }
        }
    }
    let _ = params;
}

/// Adam over a flat parameter vector.
#[derive(Clone, Debug)]
pub struct FlatAdam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    /// The step size.
    pub lr: f32,
}

impl FlatAdam {
    /// Adam for `n` parameters.
    pub fn new(n: usize, lr: f32) -> FlatAdam {
        FlatAdam {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            lr,
        }
    }

    /// One step along `grads`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        self.t += 1;
        let (c1, c2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        for i in 0..params.len() {
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * grads[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * grads[i] * grads[i];
            params[i] -= self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A corridor of `len` free cells, a goal at its right end: one
    /// sub-task (class 2) that the last cell finishes.
    fn corridor(len: usize) -> Layout {
        let mut nb = vec![NONE; len * TAPS];
        for x in 0..len {
            nb[x * TAPS + 4] = x as u32;
            if x > 0 {
                nb[x * TAPS + 3] = x as u32 - 1;
            }
            if x + 1 < len {
                nb[x * TAPS + 5] = x as u32 + 1;
            }
        }
        let mut next = vec![0u32; 3 * len];
        next[len..2 * len].fill(1);
        for y in 0..len {
            next[2 * len + y] = if y == len - 1 { 0 } else { 2 };
        }
        Layout::new(len, nb, 3, next).unwrap()
    }

    /// The exact model: each move's tap gets all the probability, or the
    /// cell itself when a wall is there.
    fn exact(gamma: f32) -> Vec<f32> {
        let mut p = init();
        set_exact(&mut p, gamma);
        p
    }

    #[test]
    fn the_exact_model_gives_the_exact_values() {
        let layout = corridor(6);
        let plan = forward(&exact(0.9), &layout, 100, 1e-7);
        // From cell x, moving right reaches the goal in 5 − x moves:
        // γ^(4−x); on the goal, bumping the wall enters it again.
        for x in 0..6 {
            let q = plan.q[(2 * 6 + x) * ACTIONS + 1];
            let want = 0.9f32.powi((4 - x as i32).max(0));
            assert!((q - want).abs() < 1e-4, "cell {x}: {q} vs {want}");
        }
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let layout = corridor(5);
        let mut params = init();
        for (i, p) in params.iter_mut().enumerate() {
            *p += ((i * 7919 % 13) as f32 - 6.0) * 0.05;
        }
        // Loss: a fixed weighting of the last Q.
        let w: Vec<f32> = (0..3 * 5 * ACTIONS)
            .map(|i| ((i * 31 % 7) as f32 - 3.0) * 0.1)
            .collect();
        let loss = |p: &[f32]| -> f64 {
            let plan = forward(p, &layout, 12, 0.0);
            plan.q.iter().zip(&w).map(|(&q, &w)| (q * w) as f64).sum()
        };
        let plan = forward(&params, &layout, 12, 0.0);
        let mut grads = vec![0.0; PARAMS];
        backward(&params, &layout, &plan, &w, &mut grads);
        for i in [0, 5, 13, PHI + 3, PHI + 40, PHI + 200, GAMMA] {
            let h = 1e-2;
            let (mut up, mut down) = (params.clone(), params.clone());
            up[i] += h;
            down[i] -= h;
            let fd = (loss(&up) - loss(&down)) / (2.0 * h as f64);
            assert!(
                (fd - grads[i] as f64).abs() < 2e-3 + 0.02 * fd.abs(),
                "parameter {i}: {fd} vs {}",
                grads[i]
            );
        }
    }
}
