//! The context z (Sec. IV-A, as in Meta-Q-Learning): a GRU over the last
//! `context_len` transitions of [observation, one-hot action, reward],
//! zero-padded before an episode's start.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::ModelConfig;
use crate::dims::Dims;
use crate::ops::Gru;

/// The context GRU (`context.*`).
#[derive(Clone, Debug)]
pub struct Context {
    gru: Gru,
}

impl Context {
    /// The GRU over `dims`' context steps, when `cfg` reads a context.
    pub fn new(dims: &Dims, cfg: &ModelConfig, vb: &VarBuilder) -> Result<Option<Context>> {
        cfg.has_context()
            .then(|| Gru::new(dims.context_step(), cfg.context_dim, vb.pp("context")))
            .transpose()
            .map(|gru| gru.map(|gru| Context { gru }))
    }

    /// The context z of each sequence in `seq` (batch × context_len ×
    /// context step, oldest first): batch × context_dim.
    pub fn forward(&self, seq: &Tensor) -> Result<Tensor> {
        let (batch, steps, _) = seq.dims3()?;
        let mut h = self.gru.zero_state(batch)?;
        for t in 0..steps {
            h = self.gru.step(&seq.narrow(1, t, 1)?.squeeze(1)?, &h)?;
        }
        Ok(h)
    }
}
