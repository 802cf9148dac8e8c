//! mqmt's learning: the simultaneous sub-task double-DQN update
//! ([`Learner`], over a [`net::QNet`]) on batches laid out from the
//! replay ([`batch`]), greedy tests ([`evaluate`]), checkpoints
//! ([`save_checkpoint`], [`load_checkpoint`]), the in-process runner
//! ([`train`]), the adaptation phase ([`mod@adapt`]), the baselines that
//! need more than settings (HRL-L's options, [`hrl`]; GNN_prog's
//! pre-training, [`pretrain`]) and the learner process ([`process::run`]).
//!
//! A job's settings and what they build on a map ([`job::TrainConfig`],
//! [`job::Setup`]) are the `job` crate's; the networks are the `net`
//! crate's.

pub mod adapt;
pub mod batch;
pub mod checkpoint;
pub mod error;
pub mod eval;
pub mod events;
pub mod hrl;
pub mod planning;
pub mod policy;
pub mod pretrain;
pub mod process;
pub mod propensity;
pub mod runner;
pub mod startup;
pub mod update;

pub use adapt::{Adapted, adapt};
pub use batch::{Relabel, Tables, context_seq};
pub use checkpoint::{
    Checkpoint, ReplaySample, Resume, ResumePoint, ShardRecord, load_checkpoint, load_resume,
    out_paths, save_checkpoint, save_learner,
};
pub use error::Error;
pub use eval::{
    Metrics, MetricsLog, SubtaskFit, TaskResult, WriteError, against_optimum, evaluate,
    greedy_path, write_metrics,
};
pub use events::{EventLog, RunLog};
pub use policy::{Inputs, Net, OwnedNet};
pub use propensity::{Propensity, ess};
pub use runner::{Trained, UpdateFn, train, train_from};
pub use update::{Learner, LearnerConfig};
