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

use crate::kernels::vin::{ACTIONS, NONE};
pub use crate::kernels::vin::{LANES, TAPS};

/// Floating-point operations of one value-iteration step on one cell:
/// four actions, nine taps, a multiply and an add each.
pub const FLOPS_PER_CELL_STEP: usize = ACTIONS * TAPS * 2;

use crate::kernels;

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
    /// The same in groups of [`LANES`] classes whose successors are all in
    /// earlier groups (classes of one depth), so that one sweep of the
    /// cells iterates a group's classes together; `NONE` pads a group.
    groups: Vec<[u32; LANES]>,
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
        // Depth: 0 for a class whose successors are all terminal or
        // itself, else one more than its deepest successor's.
        let mut depth = vec![0usize; classes];
        for &c in &order {
            depth[c] = succ[c].iter().map(|&n| depth[n] + 1).max().unwrap_or(0);
        }
        let mut by_depth: Vec<Vec<u32>> = Vec::new();
        for &c in &order {
            if by_depth.len() <= depth[c] {
                by_depth.resize(depth[c] + 1, Vec::new());
            }
            by_depth[depth[c]].push(c as u32);
        }
        let groups = by_depth
            .iter()
            .flat_map(|level| level.chunks(LANES))
            .map(|chunk| std::array::from_fn(|j| chunk.get(j).copied().unwrap_or(NONE)))
            .collect();
        let padded = neighbours
            .iter()
            .map(|&nb| if nb == NONE { cells as u32 } else { nb })
            .collect();
        Ok(Layout {
            cells,
            neighbours,
            padded,
            groups,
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
    /// Per group: the values of every iteration, `(k · cells + x) · LANES + j`.
    values: Vec<Vec<f32>>,
    /// Per group: each iteration's maximising actions, laid out as `values`
    /// from k = 1.
    argmax: Vec<Vec<u8>>,
    /// Per class: its settled values (empty for terminal classes).
    settled: Vec<Vec<f32>>,
    /// `q[(ψ · cells + x) · 4 + a]` of the last iteration.
    pub q: Vec<f32>,
    gamma: f32,
}

impl Plan {
    /// Value-iteration steps taken, over every sub-task: a group's steps
    /// count once for each class in it, not for its padding lanes.
    pub fn iterations(&self, layout: &Layout) -> usize {
        let cells = layout.cells.max(1);
        self.values
            .iter()
            .zip(&layout.groups)
            .map(|(v, g)| {
                let used = g.iter().filter(|&&c| c != NONE).count();
                (v.len() / (cells * LANES)).saturating_sub(1) * used
            })
            .sum()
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
/// `max_iterations` per group of sub-tasks, until no value moves by more
/// than `tolerance`.
pub fn forward(params: &[f32], layout: &Layout, max_iterations: usize, tolerance: f32) -> Plan {
    let n = layout.cells;
    let gamma = sigmoid(params[GAMMA]);
    let (p, pt) = model(params, layout);
    let mut plan = Plan {
        p,
        pt,
        values: Vec::with_capacity(layout.groups.len()),
        argmax: Vec::with_capacity(layout.groups.len()),
        settled: vec![Vec::new(); layout.classes],
        q: vec![0.0; layout.classes * n * ACTIONS],
        gamma,
    };
    // One more cell than the map's: the wall every missing tap reads.
    let mut u = vec![0.0f32; (n + 1) * LANES];
    let mut q = vec![0.0f32; n * ACTIONS * LANES];
    for group in &layout.groups {
        let (own, fixed) = entering(layout, &plan.settled, group, gamma);
        let mut values = vec![0.0f32; n * LANES];
        let mut argmax = Vec::new();
        for _ in 0..max_iterations {
            let last = values.len() - n * LANES;
            for i in 0..n * LANES {
                u[i] = if own[i] {
                    gamma * values[last + i]
                } else {
                    fixed[i]
                };
            }
            let change = kernels::vin::sweep(
                &plan.pt,
                &layout.padded,
                &u,
                &mut q,
                &mut values,
                &mut argmax,
            );
            if change <= tolerance {
                break;
            }
        }
        let last = values.len() - n * LANES;
        for (j, &c) in group.iter().enumerate() {
            if c == NONE {
                continue;
            }
            let c = c as usize;
            plan.settled[c] = (0..n).map(|x| values[last + x * LANES + j]).collect();
            for x in 0..n {
                for a in 0..ACTIONS {
                    plan.q[(c * n + x) * ACTIONS + a] = q[(x * ACTIONS + a) * LANES + j];
                }
            }
        }
        plan.values.push(values);
        plan.argmax.push(argmax);
    }
    plan
}

/// The learned model: `P_a(t | x)` laid out `[(x · 4 + a) · 9 + t]`, and
/// transposed, `[(x · 9 + t) · 4 + a]`.
fn model(params: &[f32], layout: &Layout) -> (Vec<f32>, Vec<f32>) {
    let n = layout.cells;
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
    (p, pt)
}

/// For a group's lanes, `[y · LANES + j]`: whether entering y keeps the
/// lane's class (own), and else what entering y is worth (fixed: 1 if it
/// finishes the task, 0 if it fails it, γ̂ times the successor's settled
/// value otherwise; 0 in a padding lane).
fn entering(
    layout: &Layout,
    settled: &[Vec<f32>],
    group: &[u32; LANES],
    gamma: f32,
) -> (Vec<bool>, Vec<f32>) {
    let n = layout.cells;
    let mut own = vec![false; n * LANES];
    let mut fixed = vec![0.0f32; n * LANES];
    for (j, &c) in group.iter().enumerate() {
        if c == NONE {
            continue;
        }
        let c = c as usize;
        let next = &layout.next[c * n..(c + 1) * n];
        for y in 0..n {
            let to = next[y] as usize;
            let i = y * LANES + j;
            own[i] = to == c;
            fixed[i] = match to {
                0 => 1.0,
                1 => 0.0,
                _ if to == c => 0.0,
                _ => gamma * settled[to][y],
            };
        }
    }
    (own, fixed)
}

/// Adds to `grads` the gradient of a loss whose gradient with respect to
/// the last iteration's Q is `gq` (laid out as [`Plan::q`]).
pub fn backward(params: &[f32], layout: &Layout, plan: &Plan, gq: &[f32], grads: &mut [f32]) {
    let n = layout.cells;
    let gamma = plan.gamma;
    // The model's gradient, one partial sum per lane.
    let mut dp = vec![0.0f32; plan.p.len() * LANES];
    let mut dgamma = 0.0f32;
    // The gradient on each class's settled values, from its predecessors.
    let mut g_settled: Vec<Vec<f32>> = vec![Vec::new(); layout.classes];
    let mut gv = vec![0.0f32; n * LANES];
    // As in the forward pass, one more cell: the wall.
    let mut gu = vec![0.0f32; (n + 1) * LANES];
    let mut u = vec![0.0f32; (n + 1) * LANES];
    for (g, group) in layout.groups.iter().enumerate().rev() {
        let values = &plan.values[g];
        let iterations = values.len() / (n * LANES) - 1;
        if iterations == 0 {
            continue;
        }
        let (own, fixed) = entering(layout, &plan.settled, group, gamma);
        gv.iter_mut().for_each(|g| *g = 0.0);
        for (j, &c) in group.iter().enumerate() {
            if c != NONE && !g_settled[c as usize].is_empty() {
                for (x, &v) in g_settled[c as usize].iter().enumerate() {
                    gv[x * LANES + j] = v;
                }
            }
        }
        for k in (1..=iterations).rev() {
            let before = &values[(k - 1) * n * LANES..k * n * LANES];
            for i in 0..n * LANES {
                u[i] = if own[i] { gamma * before[i] } else { fixed[i] };
            }
            gu.iter_mut().for_each(|g| *g = 0.0);
            let arg = &plan.argmax[g][(k - 1) * n * LANES..k * n * LANES];
            let last = (k == iterations).then_some((group, gq));
            kernels::vin::back_sweep(
                &plan.pt,
                &layout.padded,
                &u,
                &gv,
                arg,
                last,
                &mut dp,
                &mut gu,
            );
            gv.iter_mut().for_each(|g| *g = 0.0);
            for (j, &c) in group.iter().enumerate() {
                if c == NONE {
                    continue;
                }
                let next = &layout.next[c as usize * n..(c as usize + 1) * n];
                for y in 0..n {
                    let i = y * LANES + j;
                    if gu[i] == 0.0 {
                        continue;
                    }
                    let to = next[y] as usize;
                    if own[i] {
                        gv[i] += gamma * gu[i];
                        dgamma += gu[i] * before[i];
                    } else if to >= 2 {
                        let into = &mut g_settled[to];
                        if into.is_empty() {
                            into.resize(n, 0.0);
                        }
                        into[y] += gamma * gu[i];
                        dgamma += gu[i] * plan.settled[to][y];
                    }
                }
            }
        }
    }
    grads[GAMMA] += dgamma * gamma * (1.0 - gamma);
    let dp: Vec<f32> = dp.chunks_exact(LANES).map(|l| l.iter().sum()).collect();
    model_backward(plan, layout, &dp, grads);
    let _ = params;
}

/// Through the softmax of the model to θ and φ.
fn model_backward(plan: &Plan, layout: &Layout, dp: &[f32], grads: &mut [f32]) {
    for x in 0..layout.cells {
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
}

/// The name of the parameters' tensor in a saved network.
pub const TENSOR: &str = "vin";

/// The parameters as the bytes of a safetensors file (one tensor,
/// [`TENSOR`]), with `metadata`.
pub fn to_bytes(
    params: &[f32],
    metadata: std::collections::HashMap<String, String>,
) -> candle_core::Result<Vec<u8>> {
    let extra = [(TENSOR.to_string(), vec![params.len()], params.to_vec())];
    crate::tensors::vars_bytes(&candle_nn::VarMap::new(), &extra, metadata)
}

/// The parameters in a safetensors file's bytes, checked before use: one
/// tensor [`TENSOR`] of [`PARAMS`] finite f32 values; `Err` says why not.
pub fn from_bytes(bytes: &[u8]) -> Result<Vec<f32>, String> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| format!("not a safetensors file ({e})"))?;
    let t = st
        .tensor(TENSOR)
        .map_err(|_| format!("no '{TENSOR}' tensor: not a value-iteration network"))?;
    if t.dtype() != safetensors::Dtype::F32 || t.shape() != [PARAMS] {
        return Err(format!(
            "'{TENSOR}' is {:?} {:?}, not {PARAMS} f32 parameters",
            t.dtype(),
            t.shape()
        ));
    }
    let params: Vec<f32> = t
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if params.iter().any(|p| !p.is_finite()) {
        return Err(format!("'{TENSOR}' holds a value that is not finite"));
    }
    Ok(params)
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
    fn a_saved_network_reads_back_and_bad_files_are_refused() {
        let mut p = init();
        set_exact(&mut p, 0.9);
        let bytes = to_bytes(&p, Default::default()).unwrap();
        assert_eq!(from_bytes(&bytes).unwrap(), p);
        assert!(from_bytes(&to_bytes(&p[..10], Default::default()).unwrap()).is_err());
        let mut nan = p.clone();
        nan[3] = f32::NAN;
        assert!(from_bytes(&to_bytes(&nan, Default::default()).unwrap()).is_err());
        assert!(from_bytes(b"not a safetensors file").is_err());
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

    /// A corridor of six cells with `a` at cell 1 and `b` at cell 5, and
    /// three sub-tasks: F(a & F b) (class 2) moves on to F b (class 3) at
    /// a; F a (class 4) sits beside F b in the first group.
    fn two_goals() -> Layout {
        let len = 6;
        let mut layout = corridor(len);
        let mut next = vec![0u32; 5 * len];
        next[len..2 * len].fill(1);
        for y in 0..len {
            next[2 * len + y] = if y == 1 { 3 } else { 2 };
            next[3 * len + y] = if y == 5 { 0 } else { 3 };
            next[4 * len + y] = if y == 1 { 0 } else { 4 };
        }
        layout = Layout::new(len, layout.neighbours.clone(), 5, next).unwrap();
        assert_eq!(layout.groups.len(), 2, "two depths");
        layout
    }

    #[test]
    fn sub_tasks_in_groups_get_the_exact_values() {
        let layout = two_goals();
        let plan = forward(&exact(0.9), &layout, 100, 1e-7);
        let q = |c: usize, x: usize, a: usize| plan.q[(c * 6 + x) * ACTIONS + a];
        // From cell 3 under F(a & F b): left twice to a, then right four
        // times to b: 6 moves, γ^5.
        assert!((q(2, 3, 3) - 0.9f32.powi(5)).abs() < 1e-4, "{}", q(2, 3, 3));
        // Under F b from cell 3, right twice: γ^1.
        assert!((q(3, 3, 1) - 0.9).abs() < 1e-4);
        // Under F a from cell 3, left twice: γ^1.
        assert!((q(4, 3, 3) - 0.9).abs() < 1e-4);
    }

    /// Checks `backward` against central differences of a fixed
    /// weighting of the last Q, at perturbed parameters and 12 iterations.
    fn check_gradient(layout: &Layout, classes: usize, indices: &[usize]) {
        let mut params = init();
        for (i, p) in params.iter_mut().enumerate() {
            *p += ((i * 7919 % 13) as f32 - 6.0) * 0.05;
        }
        let w: Vec<f32> = (0..classes * layout.cells * ACTIONS)
            .map(|i| ((i * 31 % 7) as f32 - 3.0) * 0.1)
            .collect();
        let loss = |p: &[f32]| -> f64 {
            let plan = forward(p, layout, 12, 0.0);
            plan.q.iter().zip(&w).map(|(&q, &w)| (q * w) as f64).sum()
        };
        let plan = forward(&params, layout, 12, 0.0);
        let mut grads = vec![0.0; PARAMS];
        backward(&params, layout, &plan, &w, &mut grads);
        for &i in indices {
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

    #[test]
    fn the_gradient_matches_finite_differences_across_groups() {
        check_gradient(
            &two_goals(),
            5,
            &[0, 5, 13, 30, PHI + 3, PHI + 40, PHI + 200, PHI + 300, GAMMA],
        );
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        check_gradient(
            &corridor(5),
            3,
            &[0, 5, 13, PHI + 3, PHI + 40, PHI + 200, GAMMA],
        );
    }
}
