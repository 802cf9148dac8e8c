//! The nominal arithmetic of one update, from the layer shapes: what a
//! benchmark divides its time by to give a rate.

use crate::config::{Head, ModelConfig};
use crate::dims::Dims;
use crate::qnet::QNet;

/// Floating-point operations of one update over `rows` (transition,
/// sub-task) pairs of `transitions` transitions, from the layer shapes:
/// forward = 2·rows·in·out per layer, backward twice forward; the online
/// network's forward and backward on s, the online and target forwards on
/// s'; the context GRU likewise over its window.
pub fn flops_per_update(dims: Dims, model: &ModelConfig, rows: usize, transitions: usize) -> f64 {
    let dense = |from: usize, widths: &[usize]| -> f64 {
        let mut width = from;
        let mut f = 0.0;
        for &h in widths {
            f += 2.0 * (width * h) as f64;
            width = h;
        }
        f
    };
    // Online forward+backward on s (3×), online and target forwards on s'.
    let mut total = if model.head == Head::Film {
        let trunk = dense(QNet::input_width(&dims, model), &model.hidden);
        let top = *model.hidden.last().unwrap_or(&0);
        let joint: Vec<usize> = model
            .joint
            .iter()
            .copied()
            .chain(std::iter::once(dims.actions))
            .collect();
        // The scale and shift (3 per unit), then the joint layers, per row.
        let per_row = 3.0 * top as f64 + dense(top, &joint);
        (trunk * transitions as f64 + per_row * rows as f64) * 5.0
    } else {
        let gated = dims.moves.filter(|_| model.head == Head::Gated);
        let outputs = gated.map_or(dims.actions, |m| 1 + m.weights());
        let widths: Vec<usize> = model
            .hidden
            .iter()
            .copied()
            .chain(std::iter::once(outputs))
            .collect();
        dense(QNet::input_width(&dims, model), &widths) * rows as f64 * 5.0
    };
    if model.has_context() {
        let gru =
            2.0 * 3.0 * ((dims.context_step() + model.context_dim) * model.context_dim) as f64;
        // Context for s (forward+backward) and s' (online and target).
        total += gru * (model.context_len * transitions) as f64 * 5.0;
    }
    total
}
