//! A sampled batch laid out for the network: every (transition, sub-task)
//! row of the simultaneous update (eq. 4), each transition relabelled with
//! φ̃' = table\[φ̃\]\[L(s')\] and R̃ from eq. 2, and the context sequences
//! (Sec. IV-A) rebuilt from the episode links.

use ltl::{Shaping, SubtaskId, Subtasks};
use replay::{Features, Store};

use job::Setup;
use net::{Batch, ContextShape, SparseRows};
use world::{ChainValues, Encoding};

pub use job::Relabel;

/// What the update needs to know about the tasks: the progression table,
/// the shaping, and the encoding of every class.
#[derive(Clone, Copy, Debug)]
pub struct Tables<'a> {
    /// The sub-task table over the map's labels.
    pub subtasks: &'a Subtasks,
    /// Potentials for eq. 2.
    pub shaping: &'a Shaping,
    /// The network's view of each class.
    pub encoding: &'a Encoding,
    /// The gated head's three-goal chain values, when the network reads
    /// them (they follow the encoding in each row).
    pub chains: Option<&'a ChainValues>,
    /// The observation features of the transitions' cells.
    pub features: Features<'a>,
    /// Lay a batch out with one observation row per transition and no
    /// encodings in `x` ([`Batch::compact`]): the `film` head's factored
    /// update reads nothing else. [`Learner::batch_on`](crate::Learner::batch_on)
    /// sets it from the network's head.
    pub compact: bool,
    /// Lay out the context windows densely ([`Batch::context`],
    /// [`Batch::next_context`]): what candle's path reads. The factored
    /// update reads a compact batch's sparse rows ([`Batch::sparse`])
    /// instead, so [`Learner::batch_for_step`](crate::Learner::batch_for_step)
    /// turns this off for it.
    pub dense_context: bool,
}

/// Writes the context sequence that ends just before `slot` (or with it,
/// when `inclusive`): `shape.len` steps, oldest first, zeros before the
/// episode.
pub fn context_seq(
    ring: &impl Store,
    features: Features<'_>,
    slot: usize,
    shape: ContextShape,
    inclusive: bool,
    out: &mut Vec<f32>,
) {
    let (len, d, actions) = (shape.len, shape.obs, shape.actions);
    let step = shape.step();
    let mut slots: Vec<usize> = Vec::with_capacity(len);
    if inclusive && len > 0 {
        slots.push(slot);
        slots.extend(ring.history(slot, len - 1));
    } else {
        slots.extend(ring.history(slot, len));
    }
    let start = out.len();
    out.resize(start + len * step, 0.0);
    let pad = len - slots.len();
    for (k, &s) in slots.iter().rev().enumerate() {
        let row = &mut out[start + (pad + k) * step..start + (pad + k + 1) * step];
        let t = ring.get(s);
        row[..d].copy_from_slice(&features.row(t.cell)[..d]);
        row[d + t.action as usize] = 1.0;
        row[d + actions] = t.reward;
    }
}

impl<'a> Tables<'a> {
    /// The tables of `setup`'s world, laid out in full (one row per
    /// (transition, sub-task), dense contexts).
    pub fn of(setup: &'a Setup) -> Tables<'a> {
        Tables {
            subtasks: setup.world.subtasks(),
            shaping: setup.world.shaping(),
            encoding: &setup.encoding,
            chains: setup.chains.as_ref(),
            compact: false,
            dense_context: true,
            features: setup.features(),
        }
    }
}

/// Lays out `slots` of `ring` against the sub-tasks `subtasks`.
pub fn build(
    ring: &impl Store,
    slots: &[usize],
    subtasks: &[SubtaskId],
    tables: &Tables<'_>,
    context: ContextShape,
) -> Batch {
    lay_out(ring, slots, Relabel::All, subtasks, tables, context)
}

/// Lays out `slots` of `ring` as `relabel` says: against `subtasks`
/// ([`Relabel::All`]) or each against its own acting sub-task.
pub fn lay_out(
    ring: &impl Store,
    slots: &[usize],
    relabel: Relabel,
    subtasks: &[SubtaskId],
    tables: &Tables<'_>,
    context: ContextShape,
) -> Batch {
    let per_slot = match relabel {
        Relabel::All => subtasks.len(),
        Relabel::Acting | Relabel::Whole => 1,
    };
    let mut b = empty(slots.len(), slots.len() * per_slot, tables);
    let classes = tables.subtasks.num_classes() as u32;
    let stored = |c: u32| SubtaskId(if c < classes { c } else { 0 });
    let features = tables.features;
    for (i, &slot) in slots.iter().enumerate() {
        let t = ring.get(slot);
        let acting = [stored(t.subtask)];
        let chosen = match relabel {
            Relabel::All => subtasks,
            Relabel::Acting | Relabel::Whole => &acting[..],
        };
        if b.compact {
            b.x.extend_from_slice(features.row(t.cell));
            b.next_x.extend_from_slice(features.row(t.next_cell));
        }
        // The whole formula stands in for the progressed one.
        let whole = (relabel == Relabel::Whole).then(|| stored(t.root));
        for &s in chosen {
            push_row(&mut b, i as u32, t, s, whole, tables);
        }
        if context.len > 0 && tables.dense_context {
            context_seq(ring, features, slot, context, false, &mut b.context);
            context_seq(ring, features, slot, context, true, &mut b.next_context);
        }
    }
    if b.compact {
        b.sparse = Some(sparse_rows(ring, slots, features, context));
    }
    b
}

/// A batch of `transitions` transitions and `rows` rows with nothing in
/// it yet, its vectors sized for them.
fn empty(transitions: usize, rows: usize, tables: &Tables<'_>) -> Batch {
    let features = tables.features;
    let (width, x_rows) = if tables.compact {
        (features.dim(), transitions)
    } else {
        let chains = tables.chains.map_or(0, |c| c.width());
        (features.dim() + tables.encoding.dim() + chains, rows)
    };
    Batch {
        rows,
        transitions,
        x: Vec::with_capacity(x_rows * width),
        next_x: Vec::with_capacity(x_rows * width),
        compact: tables.compact,
        action: Vec::with_capacity(rows),
        reward: Vec::with_capacity(rows),
        bootstrap: Vec::with_capacity(rows),
        low: Vec::with_capacity(rows),
        high: Vec::with_capacity(rows),
        transition: Vec::with_capacity(rows),
        class: Vec::with_capacity(rows),
        next_class: Vec::with_capacity(rows),
        encodings: tables.encoding.table().to_vec(),
        ..Batch::default()
    }
}

/// Appends transition `i` (`t`) relabelled for sub-task `s`: φ̃' =
/// table\[s\]\[L(s')\], R̃ from eq. 2, the bounds of its value, and (in
/// full) its inputs, shown as `whole` where the network sees the task's
/// whole formula.
fn push_row(
    b: &mut Batch,
    i: u32,
    t: &replay::Transition,
    s: SubtaskId,
    whole: Option<SubtaskId>,
    tables: &Tables<'_>,
) {
    let gamma = tables.shaping.gamma() as f32;
    let s2 = tables.subtasks.step(s, ltl::LabelId(t.next_label));
    let (shown, shown2) = whole.map_or((s, s2), |w| (w, w));
    if !b.compact {
        let features = tables.features;
        b.x.extend_from_slice(features.row(t.cell));
        b.x.extend_from_slice(tables.encoding.row(shown));
        b.next_x.extend_from_slice(features.row(t.next_cell));
        b.next_x.extend_from_slice(tables.encoding.row(shown2));
        if let Some(chains) = tables.chains {
            b.x.extend_from_slice(chains.row(shown, t.cell));
            b.next_x.extend_from_slice(chains.row(shown2, t.next_cell));
        }
    }
    b.action.push(t.action as u32);
    let base = Shaping::base_reward(s, s2) as f32;
    let shaped =
        base + gamma * tables.shaping.potential(s2) as f32 - tables.shaping.potential(s) as f32;
    b.reward.push(shaped);
    let v = -tables.shaping.potential(s) as f32;
    let shaped_by = if tables.shaping.is_shaped() { 1.0 } else { 0.0 };
    b.low.push(v - shaped_by);
    b.high.push(1.0 + v);
    b.bootstrap.push(if s2.is_terminal() || t.terminal() {
        0.0
    } else {
        1.0
    });
    b.transition.push(i);
    b.class.push(shown.0);
    b.next_class.push(shown2.0);
}

/// The sparse rows of a compact batch ([`Batch::sparse`]): the first
/// `context.obs` features of each transition's s and s', then its context
/// steps, oldest first, empty before the episode's start.
fn sparse_rows(
    ring: &impl Store,
    slots: &[usize],
    features: Features<'_>,
    context: ContextShape,
) -> SparseRows {
    let d = context.obs;
    let mut rows = SparseRows::new();
    for &slot in slots {
        let t = ring.get(slot);
        rows.push(&features.row(t.cell)[..d.min(features.dim())]);
    }
    for &slot in slots {
        let t = ring.get(slot);
        rows.push(&features.row(t.next_cell)[..d.min(features.dim())]);
    }
    if context.len > 0 {
        let mut history: Vec<usize> = Vec::with_capacity(context.len);
        for &slot in slots {
            history.clear();
            history.extend(ring.history(slot, context.len));
            for _ in history.len()..context.len {
                rows.push_empty();
            }
            for &s in history.iter().rev().chain(std::iter::once(&slot)) {
                let t = ring.get(s);
                rows.push_step(
                    &features.row(t.cell)[..d],
                    context.actions,
                    t.action as usize,
                    t.reward,
                );
            }
        }
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;
    use ltl::{Alphabet, Arena, Label, PropId};
    use replay::{Ring, Transition};

    /// F(a & F b) over one proposition per step: the alphabet, its
    /// sub-tasks, shaping (potentials on or off), encoding, and a, b.
    fn a_then_b(potentials: bool) -> (Alphabet, Subtasks, Shaping, Encoding, PropId, PropId) {
        let mut ar = Arena::new();
        let f = ltl::parse(&mut ar, "F(a & F b)").unwrap();
        let (a, b) = (ar.find_prop("a").unwrap(), ar.find_prop("b").unwrap());
        let alphabet = Alphabet::singletons([a, b]);
        let st = Subtasks::build(&mut ar, &[f], &alphabet, 100).unwrap();
        let sh = Shaping::new(&st, 0.9).with_potentials(potentials);
        let labels = [
            alphabet.id_of(Label::single(a)),
            alphabet.id_of(Label::single(b)),
        ];
        let enc = Encoding::new(&st, &sh, &labels, 2);
        (alphabet, st, sh, enc, a, b)
    }

    #[test]
    fn a_batch_relabels_one_transition_for_every_subtask() {
        let (alphabet, st, sh, enc, a, b) = a_then_b(true);
        // Cell 0 senses 0.5, cell 1 senses 0.25.
        let table = [0.5, 0.25];
        let tables = Tables {
            subtasks: &st,
            shaping: &sh,
            encoding: &enc,
            chains: None,
            compact: false,
            dense_context: true,
            features: Features::new(1, &table),
        };
        let mut ring = Ring::new(4);
        let lb = alphabet.id_of(Label::single(b)).unwrap().0;
        ring.push(&Transition {
            action: 3,
            next_label: lb,
            cell: 0,
            next_cell: 1,
            ..Transition::default()
        });
        let root = st.roots()[0];
        let fb = st.step(root, alphabet.id_of(Label::single(a)).unwrap());
        let ctx0 = ContextShape {
            len: 0,
            obs: 1,
            actions: 4,
        };
        let batch = build(&ring, &[0], &[root, fb], &tables, ctx0);
        assert_eq!(batch.rows, 2);
        assert_eq!(batch.action, [3, 3]);
        // Seeing b leaves F(a & F b) where it was: (γ − 1)Ω = 0.1 · 0.9.
        assert!((batch.reward[0] - 0.09).abs() < 1e-6);
        assert_eq!(batch.bootstrap[0], 1.0);
        // … and finishes F b: 1 + γ·0 − (−1) = 2, no bootstrap.
        assert!((batch.reward[1] - 2.0).abs() < 1e-6);
        assert_eq!(batch.bootstrap[1], 0.0);
        // Values lie in [v* − 1, 1 + v*]: v* = 0.9 for the root, 1 for F b.
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-6);
        assert!(close(&batch.low, &[-0.1, 0.0]), "{:?}", batch.low);
        assert!(close(&batch.high, &[1.9, 2.0]), "{:?}", batch.high);
        let width = 1 + enc.dim();
        assert_eq!(&batch.x[..1], &[0.5]);
        assert_eq!(&batch.x[1..width], enc.row(root));
        assert_eq!(&batch.next_x[width + 1..], enc.row(SubtaskId::TRUE));
    }

    #[test]
    fn acting_and_whole_relabelling_teach_only_the_acted_sub_task() {
        let (alphabet, st, sh, enc, a, b) = a_then_b(false);
        let table = [0.5, 0.25];
        let tables = Tables {
            subtasks: &st,
            shaping: &sh,
            encoding: &enc,
            chains: None,
            compact: false,
            dense_context: true,
            features: Features::new(1, &table),
        };
        let root = st.roots()[0];
        let fb = st.step(root, alphabet.id_of(Label::single(a)).unwrap());
        // The actor was on F b (task F(a & F b)) and saw b.
        let mut ring = Ring::new(4);
        ring.push(&Transition {
            action: 1,
            next_label: alphabet.id_of(Label::single(b)).unwrap().0,
            reward: 1.0,
            subtask: fb.0,
            root: root.0,
            flags: Transition::LAST,
            cell: 0,
            next_cell: 1,
            ..Transition::default()
        });
        let width = 1 + enc.dim();
        let ctx0 = ContextShape {
            len: 0,
            obs: 1,
            actions: 4,
        };
        for (relabel, shown) in [(Relabel::Acting, fb), (Relabel::Whole, root)] {
            let batch = lay_out(&ring, &[0], relabel, &[root, fb], &tables, ctx0);
            assert_eq!(batch.rows, 1, "{relabel:?}");
            // Base reward only: F b is done.
            assert_eq!((batch.reward[0], batch.bootstrap[0]), (1.0, 0.0));
            assert_eq!(&batch.x[1..width], enc.row(shown), "{relabel:?}");
        }
        // The whole formula is shown after the step too.
        let batch = lay_out(&ring, &[0], Relabel::Whole, &[], &tables, ctx0);
        assert_eq!(&batch.next_x[1..width], enc.row(root));
        let batch = lay_out(&ring, &[0], Relabel::Acting, &[], &tables, ctx0);
        assert_eq!(&batch.next_x[1..width], enc.row(SubtaskId::TRUE));
    }

    #[test]
    fn context_sequences_are_zero_padded_history() {
        let mut ring = Ring::new(8);
        // Cell i senses i.
        let table = [0.0, 1.0, 2.0];
        let features = Features::new(1, &table);
        for (i, last) in [(0, false), (1, false), (2, true)] {
            ring.push(&Transition {
                action: i as u8,
                reward: 10.0 + i as f32,
                episode: 5,
                flags: Transition::flags(false, last),
                cell: i,
                next_cell: 0,
                ..Transition::default()
            });
        }
        let mut before = Vec::new();
        let shape = |len| ContextShape {
            len,
            obs: 1,
            actions: 4,
        };
        context_seq(&ring, features, 1, shape(3), false, &mut before);
        // Three steps of [obs, one-hot(4), reward]: two zero pads, then transition 0.
        assert_eq!(before[..12], [0.0; 12]);
        assert_eq!(before[12..], [0.0, 1.0, 0.0, 0.0, 0.0, 10.0]);
        let mut upto = Vec::new();
        context_seq(&ring, features, 2, shape(2), true, &mut upto);
        assert_eq!(
            upto,
            [1.0, 0.0, 1.0, 0.0, 0.0, 11.0, 2.0, 0.0, 0.0, 1.0, 0.0, 12.0]
        );
    }
}
