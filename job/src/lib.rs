//! A job of mqmt, as every process sees it: its typed settings
//! ([`TrainConfig`] with [`LearnerConfig`] and [`ServiceConfig`], and
//! [`AdaptConfig`]: each field with a documented default, the whole
//! checked by `validate`), what they build on a map and its tasks
//! ([`Setup`]: the world, the sub-task encoding, the exact optima), the
//! submitted spec's checks ([`spec`]), the job's directory ([`JobDir`]),
//! a checkpoint's header ([`checkpoint`]), and the command line of each
//! process role ([`roles`]).
//!
//! The coordinator reads jobs through this crate alone; the learner and
//! the actors build on it.
//!
//! ```
//! use job::TrainConfig;
//!
//! let cfg: TrainConfig = toml::from_str("steps = 5000\n[learner]\nlr = 1e-3\n")?;
//! assert_eq!((cfg.steps, cfg.learner.lr, cfg.seed), (5000, 1e-3, 0));
//! cfg.validate()?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod adapt;
pub mod checkpoint;
pub mod dir;
pub mod error;
pub mod learner;
pub mod roles;
pub mod service;
pub mod setup;
pub mod spec;
pub mod train;

pub use adapt::{AdaptConfig, PropensityConfig, Proximal};
pub use dir::JobDir;
pub use error::SetupError;
pub use learner::{LearnerConfig, Relabel};
pub use service::ServiceConfig;
pub use setup::{Setup, layout, move_values};
pub use spec::{JobError, settings, validate, with_defaults};
pub use train::{EncodingKind, MAX_CHECKPOINT_REPLAY, MAX_REPLAY, MAX_TEST_STEPS, TrainConfig};

#[cfg(test)]
mod tests {
    /// The graph network reads the rows the world writes: the two sides
    /// of the tree layout must agree.
    #[test]
    fn the_world_writes_the_tree_rows_the_graph_network_reads() {
        assert_eq!(world::tree::OPERATORS, net::gnn::OPERATORS);
        assert_eq!(world::tree::RELATIONS, net::gnn::RELATIONS);
        let gnn = net::GnnConfig::default();
        let shape = world::TreeShape {
            nodes: gnn.nodes,
            props: gnn.props,
        };
        assert_eq!(shape.dim(), gnn.dim());
    }
}
