//! The task-conditioned Q-network Q(s, a, z; θ) (eq. 3): one θ for every
//! sub-task, fed the observation, the sub-task's [encoding](crate::encoding)
//! and the context z.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::rnn::{GRU, GRUConfig, RNN};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// The network's shape. Every field has a documented default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Hidden layer widths of the Q-network's MLP (ReLU between layers).
    /// Default `[128, 128]`.
    pub hidden: Vec<usize>,
    /// Transitions of history the context GRU reads (Sec. IV-A, as in
    /// Meta-Q-Learning; zero-padded at an episode's start). 0 turns the
    /// context off. Default 8.
    pub context_len: usize,
    /// The context z's size (the GRU's hidden size). Default 32.
    pub context_dim: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            hidden: vec![128, 128],
            context_len: 8,
            context_dim: 32,
        }
    }
}

impl ModelConfig {
    /// Whether the network reads a context.
    pub fn has_context(&self) -> bool {
        self.context_len > 0 && self.context_dim > 0
    }
}

/// Input sizes, fixed by the world and the encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Dims {
    /// Observation features.
    pub obs: usize,
    /// Sub-task encoding length.
    pub enc: usize,
    /// Actions.
    pub actions: usize,
}

impl Dims {
    /// One context step: observation, one-hot action, reward.
    pub fn context_step(&self) -> usize {
        self.obs + self.actions + 1
    }
}

/// Q(s, a, z; θ).
#[derive(Clone, Debug)]
pub struct QNet {
    layers: Vec<Linear>,
    gru: Option<GRU>,
    cfg: ModelConfig,
    dims: Dims,
}

impl QNet {
    /// Builds the network's layers under `vb`.
    pub fn new(dims: Dims, cfg: &ModelConfig, vb: VarBuilder) -> Result<QNet> {
        let z = if cfg.has_context() {
            cfg.context_dim
        } else {
            0
        };
        let mut width = dims.obs + dims.enc + z;
        let mut layers = Vec::new();
        for (i, &h) in cfg.hidden.iter().enumerate() {
            layers.push(candle_nn::linear(width, h, vb.pp(format!("q{i}")))?);
            width = h;
        }
        layers.push(candle_nn::linear(width, dims.actions, vb.pp("q_out"))?);
        let gru = if cfg.has_context() {
            Some(candle_nn::rnn::gru(
                dims.context_step(),
                cfg.context_dim,
                GRUConfig::default(),
                vb.pp("context"),
            )?)
        } else {
            None
        };
        Ok(QNet {
            layers,
            gru,
            cfg: cfg.clone(),
            dims,
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Its input sizes.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The context z of each sequence in `seq` (batch × context_len ×
    /// context step, oldest first, zeros before an episode's start):
    /// batch × context_dim. `None` without a context.
    pub fn context(&self, seq: &Tensor) -> Result<Option<Tensor>> {
        let Some(gru) = &self.gru else {
            return Ok(None);
        };
        let (batch, steps, _) = seq.dims3()?;
        let mut state = gru.zero_state(batch)?;
        for t in 0..steps {
            state = gru.step(&seq.narrow(1, t, 1)?.squeeze(1)?, &state)?;
        }
        Ok(Some(state.h().clone()))
    }

    /// Q-values (rows × actions) for rows of [observation ⊕ encoding] and,
    /// with a context, the z of each row.
    pub fn q(&self, x: &Tensor, z: Option<&Tensor>) -> Result<Tensor> {
        let mut h = match z {
            Some(z) => Tensor::cat(&[x, z], D::Minus1)?,
            None => x.clone(),
        };
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}
