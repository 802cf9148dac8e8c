//! mqmt environments: text grid maps ([`GridMap`]) and, on them, the
//! labelled grid worlds the actors step.
//!
//! ```
//! use actor::GridMap;
//!
//! let map = GridMap::parse("tiny.map", "K = Kitchen\nXXXX\nXAKX\nXXXX\n")?;
//! assert_eq!(map.props(), ["Kitchen"]);
//! # Ok::<(), actor::MapError>(())
//! ```

pub mod map;

pub use map::{Cell, GridMap, MapError};
