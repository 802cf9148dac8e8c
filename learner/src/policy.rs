//! The network as the [`actor::Policy`] that environments act on: its
//! input rows (observation ⊕ sub-task encoding ⊕ chain values, and the
//! episode so far as the context) built from the environments' states.

use actor::Policy;
use replay::Ring;
use world::Envs;

use crate::{Learner, context_seq};
use job::{Relabel, Setup};

/// The network's input rows for a batch of environments: observation ⊕
/// encoding per row, and each row's context sequence (its episode so far,
/// from the ring) when the network reads one.
#[derive(Default)]
pub struct Inputs {
    x: Vec<f32>,
    ctx: Vec<f32>,
}

impl Inputs {
    /// Fills the rows of the environments' states.
    pub fn fill(
        &mut self,
        setup: &Setup,
        envs: &Envs,
        last: &[Option<u64>],
        ring: &Ring,
        learner: &Learner,
    ) {
        self.x.clear();
        self.ctx.clear();
        let context_len = learner.config().model.context_len;
        // Without decomposition the network sees the task's whole formula.
        let whole = learner.config().relabel == Relabel::Whole;
        let shape = setup.dims().context_shape(context_len);
        let rows = envs.cells().iter().zip(envs.subtasks()).zip(envs.tasks());
        for (((&c, &s), &task), last) in rows.zip(last) {
            let shown = if whole {
                setup.world.roots()[task as usize]
            } else {
                s
            };
            setup.push_input(c, shown, &mut self.x);
            if context_len > 0 {
                match last.and_then(|seq| ring.slot_of(seq)) {
                    Some(slot) => {
                        context_seq(ring, setup.features(), slot, shape, true, &mut self.ctx)
                    }
                    None => self
                        .ctx
                        .resize(self.ctx.len() + context_len * shape.step(), 0.0),
                }
            }
        }
    }
}

/// `learner` on `setup`'s world, with the row buffers it fills.
pub struct Net<'a> {
    /// The world, tasks and encodings.
    pub setup: &'a Setup,
    /// The network.
    pub learner: &'a Learner,
    /// Reused input rows.
    pub inputs: &'a mut Inputs,
}

impl Policy for Net<'_> {
    type Error = candle_core::Error;

    fn q_values(
        &mut self,
        envs: &Envs,
        last: &[Option<u64>],
        ring: &Ring,
    ) -> Result<Vec<f32>, Self::Error> {
        self.inputs.fill(self.setup, envs, last, ring, self.learner);
        self.learner
            .q_values(&self.inputs.x, envs.len(), &self.inputs.ctx)
    }
}

/// A network of its own on `setup`'s world: what an actor process acts
/// with, loading each version of the weights the learner streams.
pub struct OwnedNet<'a> {
    /// The world, tasks and encodings.
    pub setup: &'a Setup,
    /// The network.
    pub learner: Learner,
    /// Reused input rows.
    pub inputs: Inputs,
}

impl Policy for OwnedNet<'_> {
    type Error = candle_core::Error;

    fn q_values(
        &mut self,
        envs: &Envs,
        last: &[Option<u64>],
        ring: &Ring,
    ) -> Result<Vec<f32>, Self::Error> {
        Net {
            setup: self.setup,
            learner: &self.learner,
            inputs: &mut self.inputs,
        }
        .q_values(envs, last, ring)
    }
}

impl actor::process::Network for OwnedNet<'_> {
    fn load(&mut self, weights: &[u8]) -> Result<(), Self::Error> {
        let (tensors, _) = net::load_bytes(weights)?;
        self.learner.load_weights(&tensors)
    }
}
