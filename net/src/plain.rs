//! The plain head: an MLP over the observation, the sub-task's encoding
//! and the context, one output per action. The gated head runs the same
//! MLP under its weights ([`Mlp`]).

use candle_core::{D, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::dims::Dims;
use crate::ops::{Linear, linear};

/// Linear layers `{prefix}0`, `{prefix}1`, … of `widths` after an input of
/// `width`, and the last one's width.
pub(crate) fn stack(
    mut width: usize,
    widths: &[usize],
    prefix: &str,
    vb: &VarBuilder,
) -> Result<(Vec<Linear>, usize)> {
    let mut layers = Vec::with_capacity(widths.len() + 1);
    for (i, &h) in widths.iter().enumerate() {
        layers.push(linear(width, h, vb.pp(format!("{prefix}{i}")))?);
        width = h;
    }
    Ok((layers, width))
}

/// The MLP `q0`, `q1`, …, `q_out` (ReLU between layers) over a row's
/// observation (without route values, or none at all when `task_only`),
/// its encoding and the context.
#[derive(Clone, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    /// Reads the encoding and the context only (a task-gated head).
    task_only: bool,
}

impl Mlp {
    /// The layers of `hidden` after an input of `width`, then `outputs`.
    pub fn new(
        width: usize,
        hidden: &[usize],
        outputs: usize,
        task_only: bool,
        vb: &VarBuilder,
    ) -> Result<Mlp> {
        let (mut layers, width) = stack(width, hidden, "q", vb)?;
        layers.push(linear(width, outputs, vb.pp("q_out"))?);
        Ok(Mlp { layers, task_only })
    }

    /// The outputs (rows × outputs) for rows `x` of [observation ⊕
    /// encoding] and each row's z, and the last layer's input (what the
    /// gated head's residual reads).
    pub fn forward(&self, x: &Tensor, z: Option<&Tensor>, dims: &Dims) -> Result<(Tensor, Tensor)> {
        let core = dims.core_obs();
        let mut parts = if self.task_only {
            vec![x.narrow(1, dims.obs, dims.enc)?]
        } else if core < dims.obs {
            vec![x.narrow(1, 0, core)?, x.narrow(1, dims.obs, dims.enc)?]
        } else {
            vec![x.narrow(1, 0, dims.obs + dims.enc)?]
        };
        parts.extend(z.cloned());
        let mut h = match parts.len() {
            1 => parts.swap_remove(0),
            _ => Tensor::cat(&parts, D::Minus1)?,
        };
        let last = self.layers.len() - 1;
        let mut features = h.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            if i == last {
                features = h.clone();
            }
            h = layer.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok((h, features))
    }
}

/// One output per action: the [`Mlp`] alone.
#[derive(Clone, Debug)]
pub struct Plain {
    mlp: Mlp,
}

impl Plain {
    /// The MLP over an input of `width` with `dims.actions` outputs.
    pub fn new(width: usize, hidden: &[usize], dims: &Dims, vb: &VarBuilder) -> Result<Plain> {
        Mlp::new(width, hidden, dims.actions, false, vb).map(|mlp| Plain { mlp })
    }

    /// Q-values (rows × actions) for rows `x` and each row's z.
    pub fn forward(&self, x: &Tensor, z: Option<&Tensor>, dims: &Dims) -> Result<Tensor> {
        self.mlp.forward(x, z, dims).map(|(q, _)| q)
    }
}
