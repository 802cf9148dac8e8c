//! mqmt's model and updates: the task-conditioned Q-network
//! ([`QNet`], Q(s, a, z; θ) with one θ for every sub-task), the sub-task
//! [`Encoding`] that lets it act on formulas never seen in training, and
//! the simultaneous sub-task double-DQN update ([`Learner`]); a run's
//! settings and world ([`TrainConfig`], [`Setup`]), greedy tests
//! ([`evaluate`]), checkpoints ([`save_checkpoint`], [`load_checkpoint`]),
//! the in-process runner ([`train`]), the adaptation phase
//! ([`mod@adapt`]) and the learner process ([`process::run`]).

pub mod adam;
pub mod adapt;
pub mod batch;
pub mod checkpoint;
pub mod encoding;
pub mod error;
pub mod eval;
pub mod events;
pub mod factored;
pub mod graph;
pub mod hrl;
pub mod kernels;
pub mod model;
pub mod ops;
pub mod policy;
pub mod process;
pub mod propensity;
pub mod runner;
pub mod setup;
pub mod startup;
pub mod tensors;
pub mod update;

pub use adapt::{AdaptConfig, Adapted, adapt};
pub use batch::{Batch, Relabel, Tables, context_seq};
pub use checkpoint::{
    CHECKPOINT_FORMAT, Checkpoint, ReplaySample, Resume, ResumePoint, ShardRecord, load_checkpoint,
    load_resume, out_paths, resume_counts, save_checkpoint, save_learner,
};
pub use encoding::{Chain, ChainValues, Encoding, chains, encoding_dim};
pub use error::Error;
pub use eval::{
    Metrics, MetricsLog, SubtaskFit, TaskResult, WriteError, against_optimum, evaluate,
    greedy_path, write_metrics,
};
pub use events::{EventLog, RunLog};
pub use model::{
    ChainWeights, ContextShape, Dims, GateInputs, Groups, Head, ModelConfig, MoveValues, QNet,
    Sensed,
};
pub use policy::{Inputs, Net, OwnedNet};
pub use propensity::{Propensity, PropensityConfig, ess};
pub use runner::{Trained, UpdateFn, train, train_from};
pub use setup::{EncodingKind, ServiceConfig, Setup, SetupError, TrainConfig, layout, move_values};
pub use tensors::{Extra, load_bytes, load_file, read_metadata, save_vars};
pub use update::{Learner, LearnerConfig, flops_per_update};
