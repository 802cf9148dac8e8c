//! mqmt experience storage: the one record of a transition ([`Transition`])
//! from the environment to the learner, a fixed-capacity replay ring of
//! them ([`Ring`]) with uniform sampling and the links that rebuild a
//! transition's recent history (the context of Sec. IV-A).
//!
//! A transition records what the simultaneous sub-task update needs to
//! relabel it for every sub-task: the cells of s and s' (whose observation
//! features every process looks up in its world, [`Features`]), the action,
//! the next cell's label (eq. 4 computes φ̃' and R̃ from the label for each
//! φ̃), the acting task's reward and the episode links for the context. The
//! same `#[repr(C)]` record goes through iceoryx2 ([`shm`]), sits in the
//! ring and is served by the shard.
//!
//! A host's replay shard ([`server::run`]) holds such a ring, fed by its
//! actors over shared memory at the pace of the update schedule
//! ([`shard::Limiter`]), and serves sampled batches over gRPC ([`codec`]).
//!
//! ```
//! use replay::{Ring, Store, Transition};
//!
//! let mut ring = Ring::new(4);
//! let t = Transition { cell: 0, next_cell: 1, action: 2, next_label: 3, reward: 0.5,
//!     episode: 7, ..Transition::default() };
//! let seq = ring.push(&t);
//! assert_eq!(ring.len(), 1);
//! assert_eq!(ring.get(ring.slot_of(seq).unwrap()).action, 2);
//! ```

pub mod codec;
mod ring;
pub mod server;
pub mod shard;
pub mod shm;

use iceoryx2::prelude::ZeroCopySend;

pub use ring::{BadLinks, Ring, Snapshot};

/// One transition (28 bytes): what an actor records, iceoryx2 carries, the
/// ring stores and a shard serves. Cells, not features: every process
/// looks the observation up in its own world. Small, because moving it is
/// what bounds a shard's intake (on the development machine a shard that
/// only reads its actors' batches takes in 1.8 GB/s).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Transition {
    /// The episode, numbered by its writer (a shard keys it by actor too).
    pub episode: u32,
    /// Cell of s.
    pub cell: u32,
    /// Cell of s'.
    pub next_cell: u32,
    /// The sub-task class the actor was solving at s (for updates that
    /// learn only from what was acted on).
    pub subtask: u32,
    /// The class of the acting task's whole formula.
    pub root: u32,
    /// The acting task's shaped reward (an input of the context).
    pub reward: f32,
    /// The label (alphabet index) of s': what progresses every sub-task.
    pub next_label: u16,
    /// The action taken.
    pub action: u8,
    /// [`Transition::TERMINAL`] and [`Transition::LAST`].
    pub flags: u8,
}

impl Transition {
    /// Flag: s' ends the episode whatever the sub-task (a dead end of the
    /// environment; not a step cap, and not the sub-task reaching true or
    /// false).
    pub const TERMINAL: u8 = 1;
    /// Flag: the episode ends after this transition.
    pub const LAST: u8 = 2;

    /// The flags for a dead end `terminal` and an episode's `last` step.
    #[inline]
    pub const fn flags(terminal: bool, last: bool) -> u8 {
        terminal as u8 | ((last as u8) << 1)
    }

    /// Whether s' is a dead end.
    #[inline]
    pub fn terminal(&self) -> bool {
        self.flags & Self::TERMINAL != 0
    }

    /// Whether the episode ends here.
    #[inline]
    pub fn last(&self) -> bool {
        self.flags & Self::LAST != 0
    }

    /// A made-up transition numbered `i` (episodes of 50 steps, cells and
    /// actions derived from `i`), for measuring and testing the transport.
    pub fn numbered(i: u64) -> Transition {
        Transition {
            episode: (i / 50) as u32,
            cell: (i % 400) as u32,
            next_cell: ((i + 1) % 400) as u32,
            action: (i % 4) as u8,
            flags: Transition::flags(false, i % 50 == 49),
            ..Transition::default()
        }
    }
}

/// Observation features by cell: row `c` is what the agent senses in cell
/// `c`. A world's table, or a checkpoint's for the transitions it kept.
#[derive(Clone, Copy, Debug)]
pub struct Features<'a> {
    dim: usize,
    table: &'a [f32],
}

impl<'a> Features<'a> {
    /// A table of rows of `dim` features.
    pub fn new(dim: usize, table: &'a [f32]) -> Features<'a> {
        assert!(
            dim == 0 || table.len() % dim == 0,
            "a feature table of whole rows"
        );
        Features { dim, table }
    }

    /// Features per observation.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Cells the table covers (unbounded for rows of no features).
    pub fn cells(&self) -> usize {
        self.table.len().checked_div(self.dim).unwrap_or(usize::MAX)
    }

    /// The features of cell `c`.
    #[inline]
    pub fn row(&self, c: u32) -> &'a [f32] {
        let c = c as usize;
        &self.table[c * self.dim..(c + 1) * self.dim]
    }
}

/// A feature table that owns its rows (a checkpoint's).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FeatureTable {
    /// Features per row.
    pub dim: usize,
    /// The rows, `dim` each.
    pub table: Vec<f32>,
}

impl FeatureTable {
    /// The table to read.
    pub fn view(&self) -> Features<'_> {
        Features::new(self.dim, &self.table)
    }
}

/// Transitions with their episode links: a [`Ring`], or a [`Snapshot`]
/// taken out of one (a sampled batch, a checkpoint's replay).
pub trait Store {
    /// The transition in a slot.
    fn get(&self, slot: usize) -> &Transition;

    /// The slot of the same episode's previous transition, if it is held.
    fn prev(&self, slot: usize) -> Option<usize>;

    /// Up to `h` earlier slots of the same episode, most recent first,
    /// stopping at the episode's start or at one no longer held.
    fn history(&self, slot: usize, h: usize) -> History<'_, Self>
    where
        Self: Sized,
    {
        History {
            store: self,
            at: self.prev(slot),
            left: h,
        }
    }
}

/// The iterator of [`Store::history`].
pub struct History<'a, S> {
    store: &'a S,
    at: Option<usize>,
    left: usize,
}

impl<S: Store> Iterator for History<'_, S> {
    type Item = usize;

    #[inline]
    fn next(&mut self) -> Option<usize> {
        if self.left == 0 {
            return None;
        }
        let s = self.at?;
        self.left -= 1;
        self.at = self.store.prev(s);
        Some(s)
    }
}
