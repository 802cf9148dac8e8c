//! A batch of (transition, sub-task) rows as the update reads it: every
//! row's input, action, target parts and class, and for the factored
//! update its inputs as sparse rows; and how a batch's rows share their
//! work ([`Groups`]). The learner lays batches out from the replay; the
//! network only reads them.

use candle_core::Tensor;

/// One batch of (transition, sub-task) rows, laid out for the network.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    /// Rows: the number of (transition, sub-task) pairs.
    pub rows: usize,
    /// Transitions in the batch.
    pub transitions: usize,
    /// [obs(s) ⊕ enc(φ̃)] per row; obs(s) per transition when `compact`.
    pub x: Vec<f32>,
    /// [obs(s') ⊕ enc(φ̃')] per row; obs(s') per transition when
    /// `compact`.
    pub next_x: Vec<f32>,
    /// Whether `x` and `next_x` hold one observation row per transition,
    /// the rows' encodings being `encodings` at `class` and `next_class`.
    pub compact: bool,
    /// The action per row.
    pub action: Vec<u32>,
    /// R̃ per row.
    pub reward: Vec<f32>,
    /// 0 where the target is R̃ alone, else 1.
    pub bootstrap: Vec<f32>,
    /// The least and the greatest value any policy has for the row's
    /// sub-task (the learner's `bound_targets`); empty: unbounded.
    pub low: Vec<f32>,
    /// See [`Batch::low`].
    pub high: Vec<f32>,
    /// The transition each row belongs to.
    pub transition: Vec<u32>,
    /// The class whose encoding each row of `x` shows.
    pub class: Vec<u32>,
    /// The class whose encoding each row of `next_x` shows.
    pub next_class: Vec<u32>,
    /// The encoding of every class, row by row (what `class` indexes).
    pub encodings: Vec<f32>,
    /// Context sequences for s, per transition (context_len steps).
    pub context: Vec<f32>,
    /// Context sequences for s', per transition.
    pub next_context: Vec<f32>,
    /// A compact batch's inputs as sparse rows (what the factored update
    /// reads): the observations of s, then of s', then each transition's
    /// context steps (`context_len` + 1 of them: the window of s, then the
    /// step of s itself, which ends the window of s'), each its nonzero
    /// entries; `None` for a full batch.
    pub sparse: Option<SparseRows>,
}

/// Rows of nonzero entries: row i's columns `idx` and values `val` from
/// `ptr[i]` to `ptr[i + 1]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SparseRows {
    /// Where each row starts (rows + 1).
    pub ptr: Vec<usize>,
    /// The entries' columns.
    pub idx: Vec<u32>,
    /// Their values.
    pub val: Vec<f32>,
}

impl SparseRows {
    /// No rows.
    pub fn new() -> SparseRows {
        SparseRows {
            ptr: vec![0],
            ..SparseRows::default()
        }
    }

    /// Appends a row of `row`'s nonzero entries.
    pub fn push(&mut self, row: &[f32]) {
        crate::kernels::nonzeros(row, &mut self.idx, &mut self.val);
        self.ptr.push(self.idx.len());
    }

    /// Appends a context step as the learner's `context_seq` lays it out: cell
    /// features `row`, then a one-hot of `actions` for `action`, then the
    /// `reward`.
    pub fn push_step(&mut self, row: &[f32], actions: usize, action: usize, reward: f32) {
        crate::kernels::nonzeros(row, &mut self.idx, &mut self.val);
        self.idx.push((row.len() + action) as u32);
        self.val.push(1.0);
        if reward != 0.0 {
            self.idx.push((row.len() + actions) as u32);
            self.val.push(reward);
        }
        self.ptr.push(self.idx.len());
    }

    /// Appends an empty row (a step before the episode's start).
    pub fn push_empty(&mut self) {
        self.ptr.push(self.idx.len());
    }

    /// Rows held.
    pub fn rows(&self) -> usize {
        self.ptr.len().saturating_sub(1)
    }
}

/// How a batch's rows share their work: the rows of one transition share
/// its observation and context, those of one class its encoding. With
/// these the `film` head runs its trunk once per transition and its task
/// network once per class; other heads ignore them.
#[derive(Clone, Debug)]
pub struct Groups {
    /// The first row of each transition (transitions); `None` where the
    /// input has one row per transition already (a compact batch).
    pub first: Option<Tensor>,
    /// Each row's transition (rows).
    pub transition: Tensor,
    /// The encoding of every class (classes × encoding) and each row's
    /// class (rows); the `film` head needs them, the others do not.
    pub classes: Option<(Tensor, Tensor)>,
}
