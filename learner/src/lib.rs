//! mqmt's model and updates: the task-conditioned Q-network
//! ([`QNet`], Q(s, a, z; θ) with one θ for every sub-task), the sub-task
//! [`Encoding`] that lets it act on formulas never seen in training, and
//! the simultaneous sub-task double-DQN update ([`Learner`]).

pub mod adam;
pub mod encoding;
pub mod model;
pub mod ops;
pub mod propensity;
pub mod update;

pub use encoding::{Chain, ChainValues, Encoding, chains, encoding_dim};
pub use model::{
    ChainWeights, ContextShape, Dims, GateInputs, Head, ModelConfig, MoveValues, QNet,
};
pub use propensity::{Propensity, PropensityConfig, ess};
pub use update::{
    Batch, Extra, Learner, LearnerConfig, Relabel, Tables, context_seq, flops_per_update,
    load_file, read_metadata, save_vars,
};
