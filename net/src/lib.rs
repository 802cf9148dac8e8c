//! mqmt's neural networks, on candle: the task-conditioned Q-network
//! [`QNet`] (Q(s, a, z; θ), one θ for every sub-task) with its three heads
//! ([`Plain`], [`Gated`], [`Film`]) and its [`Context`], the relational
//! graph network over a formula's tree ([`Gnn`]), the hand-written update
//! of the FiLM network ([`Factored`]) and its [kernels], [`Adam`] with its
//! state in the open, and weights as safetensors ([`tensors`]).
//!
//! A network is built from its [`ModelConfig`] and input sizes ([`Dims`])
//! under a `VarBuilder`, as candle's models are; its variables are seeded
//! with [`vars::seed`] so that one seed gives one network.
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use net::{Dims, ModelConfig, QNet};
//!
//! let dims = Dims { obs: 5, enc: 3, actions: 4, moves: None };
//! let cfg = ModelConfig { context_len: 0, ..ModelConfig::default() };
//! let vars = VarMap::new();
//! let q = QNet::new(dims, &cfg, VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu))?;
//! net::vars::seed(&vars, cfg.context_dim, 7)?;
//! let x = Tensor::zeros((2, dims.width()), DType::F32, &Device::Cpu)?;
//! assert_eq!(q.q(&x, None, None)?.dims(), [2, 4]);
//! # Ok::<(), candle_core::Error>(())
//! ```
//!
//! Layers depend one way: [`ops`] and [`kernels`] at the bottom; the heads,
//! the context and the graph network on them; [`QNet`] on the heads;
//! [`factored`] and [`adam`] on the kernels.

pub mod adam;
pub mod batch;
pub mod config;
pub mod context;
pub mod dims;
pub mod factored;
pub mod film;
pub mod flops;
pub mod gated;
pub mod gnn;
pub mod kernels;
pub mod ops;
pub mod plain;
pub mod qnet;
pub mod tensors;
pub mod vars;
pub mod vin;

pub use adam::Adam;
pub use batch::{Batch, Groups, SparseRows};
pub use config::{ChainWeights, GateInputs, Head, ModelConfig};
pub use context::Context;
pub use dims::{ContextShape, Dims, MoveValues, Sensed};
pub use factored::Factored;
pub use film::Film;
pub use flops::flops_per_update;
pub use gated::{Gated, RESIDUAL};
pub use gnn::{Gnn, GnnConfig};
pub use plain::{Mlp, Plain};
pub use qnet::QNet;
pub use tensors::{Extra, load_bytes, load_file, read_metadata, save_vars, vars_bytes};
