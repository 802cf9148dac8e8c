//! mqmt environments: text grid maps ([`GridMap`]), the labelled grid
//! world of a task set on a map ([`World`]: dynamics, labels, sub-task
//! table, shaping and observation features), batched environments
//! ([`Envs`]), the exact optimum ([`optimum`]), and what the agent is told
//! of the sub-task it is solving ([`Encoding`]: progression gains, a
//! one-hot class, or the formula's syntax tree, [`tree`]).
//!
//! ```
//! use world::{GridMap, World, WorldConfig, optimum};
//!
//! let map = GridMap::parse("tiny.map", "K = Kitchen\nB = Bedroom\nXXXXXX\nXKA.BX\nXXXXXX\n")?;
//! let mut arena = ltl::Arena::new();
//! let task = ltl::parse(&mut arena, "F(Kitchen & F Bedroom)")?;
//! let world = World::new(&map, &mut arena, &[task], map.props(), &WorldConfig::default())?;
//! assert_eq!(optimum(&world, 0, world.start()).unwrap().steps, 4);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod encoding;
pub mod env;
pub mod generate;
pub mod map;
pub mod optimal;
pub mod tree;
pub mod world;

pub use encoding::{Chain, ChainValues, Encoding, chains, encoding_dim, prop_labels};
pub use env::{EnvConfig, Envs, Steps};
pub use generate::{GenerateError, HOME_PLACES, Home, Plan, SplitMix64, generate};
pub use map::{Cell, GridMap, MapError};
pub use optimal::{Optimum, optimum, q_star};
pub use tree::{TreeShape, tree_row};
pub use world::{Features, NUM_ACTIONS, World, WorldConfig, WorldError, feature_props};
