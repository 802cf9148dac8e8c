//! mqmt's acting: a batch of environments stepped ε-greedily on a
//! Q-function ([`Acting`]), under LPOPL's curriculum, with the exploration
//! schedule of a run and of each of its actors ([`Exploration`],
//! [`apex_epsilon`]). The in-process runner, the adaptation phase and each
//! actor process ([`process::run`]) act through it alike.
//!
//! Acting knows nothing of the network: it asks a [`Policy`] for the
//! Q-values of the environments' states, so the learner's network, a
//! never-updated one and a hand-written table all act the same way.
//!
//! ```
//! use actor::{Acting, ActingConfig, Policy};
//! use world::{Envs, GridMap, NUM_ACTIONS, World, WorldConfig};
//!
//! /// Always prefers the first action.
//! struct First;
//! impl Policy for First {
//!     type Error = std::convert::Infallible;
//!     fn q_values(&mut self, envs: &Envs, _: &[Option<u64>], _: &replay::Ring)
//!         -> Result<Vec<f32>, Self::Error> {
//!         let mut q = vec![0.0; envs.len() * NUM_ACTIONS];
//!         q.chunks_exact_mut(NUM_ACTIONS).for_each(|q| q[0] = 1.0);
//!         Ok(q)
//!     }
//! }
//!
//! let map = GridMap::parse("tiny.map", "K = Kitchen\nXXXXX\nXKA.X\nXXXXX\n")?;
//! let mut arena = ltl::Arena::new();
//! let task = ltl::parse(&mut arena, "F Kitchen")?;
//! let world = World::new(&map, &mut arena, &[task], map.props(), &WorldConfig::default())?;
//! let cfg = ActingConfig { envs: 2, ..ActingConfig::default() };
//! let mut acting = Acting::new(&world, 1, &cfg, 7, 0);
//! let mut ring = replay::Ring::new(64);
//! let mut sent = 0;
//! acting.act(&world, &mut First, &mut ring, 0.1, &mut |_| sent += 1)?;
//! assert_eq!(sent, 2);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod acting;
pub mod explore;
pub mod process;

pub use acting::{Acting, ActingConfig, Curriculum, Policy, argmax, transition};
pub use explore::{Exploration, apex_epsilon};
