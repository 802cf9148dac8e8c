//! The sub-task encoding: what the Q-network is told about the formula it
//! is solving, for formulas never seen in training too.
//!
//! A structured encoding derived from progression and Alg. 1's values, with
//! no per-formula embedding: for a sub-task φ and the propositions p, q of
//! the feature layout,
//!
//! `enc(φ) = [g(φ)] ++ [gain(φ, p) for p] ++ [gain(prog(p, φ), q) for p, q]
//! ++ [gain(prog(q, prog(p, φ)), r) for p, q, r] ++ …`, `depth` blocks
//!
//! where g(true) = 1, g(false) = 0 and g(φ) = γ·v*(φ) = γ^d for a live φ
//! that needs d more progression steps (Alg. 1), and gain(φ, p) is how many
//! of those steps seeing p saves, d(φ) − d(prog(p, φ)), clamped to
//! [−1, 4], with −1 for a step to false. It says which propositions move
//! the task forward, by how much, and what each leads to one step later:
//! the next goals, `depth` of them (two sub-tasks alike in their next
//! `depth` goals get the same encoding: with two, home-21's `water` and
//! `feed`, which differ only in the third room, would). Gains are small integers: the
//! sub-tasks differ by whole units in the entries that matter, which a
//! network separates quickly (values γ^d differ by about 1 − γ, and
//! learn ten times slower). A proposition the map does not carry leaves φ
//! where it is.

use ltl::{Arena, Label, LabelId, Shaping, SubtaskId, Subtasks};

use crate::tree::TreeShape;

/// Encodings for every class of a sub-task set, as rows of a flat table.
#[derive(Clone, Debug, PartialEq)]
pub struct Encoding {
    dim: usize,
    rows: Vec<f32>,
}

/// The largest gain an entry reports (steps a proposition saves).
const MAX_GAIN: f64 = 4.0;

/// The length of an encoding over `props` propositions.
pub fn encoding_dim(props: usize, depth: usize) -> usize {
    1 + (1..=depth).map(|k| props.pow(k as u32)).sum::<usize>()
}

/// Progression gains over the feature layout's propositions: what the
/// encoding and the [three-goal chains](chains) are computed from.
struct Gains<'a> {
    subtasks: &'a Subtasks,
    shaping: &'a Shaping,
    prop_labels: &'a [Option<LabelId>],
}

impl Gains<'_> {
    /// g(φ): 1 for true, 0 for false, γ·v*(φ) for a live φ.
    fn g(&self, s: SubtaskId) -> f32 {
        match s {
            SubtaskId::TRUE => 1.0,
            SubtaskId::FALSE => 0.0,
            s => (self.shaping.gamma() * self.shaping.value(s)) as f32,
        }
    }

    /// Progression steps left: 0 for true, d where v* = γ^(d−1).
    fn left(&self, s: SubtaskId) -> Option<f64> {
        match s {
            SubtaskId::TRUE => Some(0.0),
            SubtaskId::FALSE => None,
            s => Some((self.shaping.value(s).ln() / self.shaping.gamma().ln()).round() + 1.0),
        }
    }

    /// The steps going from `from` to `to` saves, clamped; −1 for a step
    /// to false.
    fn gain(&self, from: SubtaskId, to: SubtaskId) -> f32 {
        match (self.left(from), self.left(to)) {
            (Some(a), Some(b)) => (a - b).clamp(-1.0, MAX_GAIN) as f32,
            (Some(_), None) => -1.0,
            (None, _) => 0.0,
        }
    }

    /// φ progressed by the label where only the k-th proposition holds (φ
    /// itself where the map has no such label).
    fn step(&self, s: SubtaskId, k: usize) -> SubtaskId {
        self.prop_labels[k].map_or(s, |l| self.subtasks.step(s, l))
    }
}

/// Three goals in a row that each move a sub-task: propositions (p, q, r)
/// of the feature layout where p moves φ, q moves what p leaves and r what
/// q leaves then, and the sign of their gains' product (negative when one
/// of them fails the task).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Chain {
    /// The goals, as indices of the feature layout's propositions.
    pub props: [usize; 3],
    /// +1 or −1.
    pub sign: i8,
}

/// For every class of `subtasks`, its three-goal [`Chain`]s in (p, q, r)
/// order: the routes the gated head's chain term weighs (what two-goal
/// routes miss when the third goal decides which first one is best).
/// `prop_labels` as for [`Encoding::new`].
pub fn chains(
    subtasks: &Subtasks,
    shaping: &Shaping,
    prop_labels: &[Option<LabelId>],
) -> Vec<Vec<Chain>> {
    let gains = Gains {
        subtasks,
        shaping,
        prop_labels,
    };
    let n = prop_labels.len();
    (0..subtasks.num_classes() as u32)
        .map(SubtaskId)
        .map(|s| {
            let mut out = Vec::new();
            for p in 0..n {
                let s1 = gains.step(s, p);
                let g1 = gains.gain(s, s1);
                if g1 == 0.0 || s1.is_terminal() {
                    continue;
                }
                for q in 0..n {
                    let s2 = gains.step(s1, q);
                    let g2 = gains.gain(s1, s2);
                    if g2 == 0.0 || s2.is_terminal() {
                        continue;
                    }
                    for r in 0..n {
                        let g3 = gains.gain(s2, gains.step(s2, r));
                        if g3 != 0.0 {
                            let sign = (g1.signum() * g2.signum() * g3.signum()) as i8;
                            out.push(Chain {
                                props: [p, q, r],
                                sign,
                            });
                        }
                    }
                }
            }
            out
        })
        .collect()
}

/// Prop labels for the feature layout's proposition `names`: the label of
/// `subtasks`' alphabet where exactly that proposition holds, if any.
pub fn prop_labels(subtasks: &Subtasks, arena: &Arena, names: &[String]) -> Vec<Option<LabelId>> {
    names
        .iter()
        .map(|p| {
            arena
                .find_prop(p)
                .and_then(|q| subtasks.alphabet().id_of(Label::single(q)))
        })
        .collect()
}

impl Encoding {
    /// Encodes every class of `subtasks`. `prop_labels[k]` is the alphabet
    /// label where exactly the k-th feature proposition holds, if the map
    /// has one.
    pub fn new(
        subtasks: &Subtasks,
        shaping: &Shaping,
        prop_labels: &[Option<LabelId>],
        depth: usize,
    ) -> Encoding {
        let gains = Gains {
            subtasks,
            shaping,
            prop_labels,
        };
        let p = prop_labels.len();
        let dim = encoding_dim(p, depth);
        let mut rows = Vec::with_capacity(subtasks.num_classes() * dim);
        for s in (0..subtasks.num_classes() as u32).map(SubtaskId) {
            rows.push(gains.g(s));
            // Block k: for every k propositions in a row, the gain of the
            // last one after the first k − 1.
            let mut frontier = vec![s];
            for _ in 0..depth {
                let mut next = Vec::with_capacity(frontier.len() * p);
                for &from in &frontier {
                    for a in 0..p {
                        let to = gains.step(from, a);
                        rows.push(gains.gain(from, to));
                        next.push(to);
                    }
                }
                frontier = next;
            }
        }
        Encoding { dim, rows }
    }

    /// Encodes every class for the feature layout's proposition `names`
    /// (each found in `arena` and as a single-proposition label of the
    /// table's alphabet, or absent from the map), `depth` goals ahead.
    pub fn for_props(
        subtasks: &Subtasks,
        shaping: &Shaping,
        arena: &Arena,
        names: &[String],
        depth: usize,
    ) -> Encoding {
        Encoding::new(
            subtasks,
            shaping,
            &prop_labels(subtasks, arena, names),
            depth,
        )
    }

    /// One-hot rows, one entry per class: the automaton state as a plain
    /// DQN over the product sees it (for baselines; it cannot describe a
    /// formula outside the set).
    pub fn one_hot(subtasks: &Subtasks) -> Encoding {
        let dim = subtasks.num_classes();
        let mut rows = vec![0.0; dim * dim];
        for c in 0..dim {
            rows[c * dim + c] = 1.0;
        }
        Encoding { dim, rows }
    }

    /// Each class's syntax tree as a row for the graph network
    /// ([`tree_row`](crate::tree::tree_row)), its propositions placed by
    /// their position in the feature layout's `props`.
    pub fn graph(
        subtasks: &Subtasks,
        arena: &Arena,
        props: &[String],
        shape: TreeShape,
    ) -> Result<Encoding, String> {
        let dim = shape.dim();
        let slot = |p: ltl::PropId| props.iter().position(|n| n == arena.prop_name(p));
        let mut rows = Vec::with_capacity(subtasks.num_classes() * dim);
        for s in (0..subtasks.num_classes() as u32).map(SubtaskId) {
            let f = subtasks.formula(s);
            let row = crate::tree::tree_row(arena, f, shape, &slot)
                .map_err(|e| format!("sub-task {}: {e}", ltl::print(arena, f)))?;
            rows.extend(row);
        }
        Ok(Encoding { dim, rows })
    }

    /// The encoding length.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Every class's encoding, row by row (class c at `c · dim`).
    pub fn table(&self) -> &[f32] {
        &self.rows
    }

    /// The encoding of one class.
    pub fn row(&self, s: SubtaskId) -> &[f32] {
        &self.rows[s.index() * self.dim..(s.index() + 1) * self.dim]
    }
}

/// The gated head's chain block of every (class, cell): `slots` slots of
/// [sign, then per action `γ^t'`], where `t'` is the shortest route from
/// the cell the action leads to through the slot's chain of three goals
/// (0 where none exists); an empty slot is all zeros. A row of the
/// network's input carries it after the encoding.
#[derive(Clone, Debug, PartialEq)]
pub struct ChainValues {
    slots: usize,
    cells: usize,
    width: usize,
    rows: Vec<f32>,
    left_out: usize,
}

impl ChainValues {
    /// Lays out each class's `chains` over `cells` cells; `route(chain)`
    /// gives a chain's per-move values, cell-major (`cells × actions`),
    /// and is asked once per chain. A class with more chains than `slots`
    /// gets none (the network weighs its nearer goals instead), so a
    /// chain is never weighed without its alternatives.
    pub fn new(
        chains: &[Vec<Chain>],
        slots: usize,
        cells: usize,
        actions: usize,
        mut route: impl FnMut([usize; 3]) -> Vec<f32>,
    ) -> ChainValues {
        let width = slots * (1 + actions);
        let mut rows = vec![0.0; chains.len() * cells * width];
        let mut known: std::collections::HashMap<[usize; 3], Vec<f32>> = Default::default();
        let mut left_out = 0;
        for (class, list) in chains.iter().enumerate() {
            if list.len() > slots {
                left_out += 1;
                continue;
            }
            for (k, chain) in list.iter().enumerate() {
                let values = known
                    .entry(chain.props)
                    .or_insert_with(|| route(chain.props));
                for c in 0..cells {
                    let at = (class * cells + c) * width + k * (1 + actions);
                    rows[at] = chain.sign as f32;
                    rows[at + 1..at + 1 + actions]
                        .copy_from_slice(&values[c * actions..(c + 1) * actions]);
                }
            }
        }
        ChainValues {
            slots,
            cells,
            width,
            rows,
            left_out,
        }
    }

    /// A block of empty slots for every cell: for transitions from a map
    /// whose routes are not known (D_meta, read on a new map).
    pub fn blank(slots: usize, actions: usize) -> ChainValues {
        let width = slots * (1 + actions);
        ChainValues {
            slots,
            cells: 0,
            width,
            rows: vec![0.0; width],
            left_out: 0,
        }
    }

    /// Classes left without chains because they have more than fit.
    pub fn left_out(&self) -> usize {
        self.left_out
    }

    /// Slots per row.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Floats per row.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The block of class `s` at `cell`.
    #[inline]
    pub fn row(&self, s: SubtaskId, cell: u32) -> &[f32] {
        let at = (s.index() * self.cells + cell as usize) * self.width;
        // A cell or class it does not know (a blank block) has empty slots.
        self.rows
            .get(at..at + self.width)
            .filter(|_| (cell as usize) < self.cells)
            .unwrap_or(&self.rows[..self.width])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ltl::{Alphabet, PropId};

    /// One task's sub-tasks over one proposition per step.
    struct Task {
        ar: Arena,
        st: Subtasks,
        sh: Shaping,
        /// The propositions in layout order, and their labels.
        props: Vec<PropId>,
        labels: Vec<Option<LabelId>>,
    }

    fn task(text: &str) -> Task {
        let mut ar = Arena::new();
        let f = ltl::parse(&mut ar, text).unwrap();
        let props: Vec<_> = ar.props().collect();
        let alphabet = Alphabet::singletons(props.clone());
        let st = Subtasks::build(&mut ar, &[f], &alphabet, 100).unwrap();
        let sh = Shaping::new(&st, 0.9);
        let labels = props
            .iter()
            .map(|&p| alphabet.id_of(Label::single(p)))
            .collect();
        Task {
            ar,
            st,
            sh,
            props,
            labels,
        }
    }

    /// The encoding of one task, with the task's root class and the
    /// propositions in layout order.
    fn encode(text: &str) -> (Arena, Encoding, SubtaskId, Vec<PropId>) {
        let t = task(text);
        let enc = Encoding::new(&t.st, &t.sh, &t.labels, 2);
        (t.ar, enc, t.st.roots()[0], t.props)
    }

    #[test]
    fn a_third_block_tells_apart_sequences_that_share_their_first_two_goals() {
        // F(a & F(b & F c)) and F(a & F(b & F d)): alike two goals ahead.
        let mut ar = Arena::new();
        let fs = [
            ltl::parse(&mut ar, "F(a & F(b & F c))").unwrap(),
            ltl::parse(&mut ar, "F(a & F(b & F d))").unwrap(),
        ];
        let props: Vec<_> = ar.props().collect();
        let alphabet = Alphabet::singletons(props.clone());
        let st = Subtasks::build(&mut ar, &fs, &alphabet, 100).unwrap();
        let sh = Shaping::new(&st, 0.9);
        let labels: Vec<_> = props
            .iter()
            .map(|&p| alphabet.id_of(Label::single(p)))
            .collect();
        let roots = st.roots();
        let two = Encoding::new(&st, &sh, &labels, 2);
        assert_eq!(two.row(roots[0]), two.row(roots[1]));
        let three = Encoding::new(&st, &sh, &labels, 3);
        assert_eq!(three.dim(), encoding_dim(4, 3));
        assert_eq!(three.dim(), 1 + 4 + 16 + 64);
        assert_ne!(three.row(roots[0]), three.row(roots[1]));
        // The first two blocks are depth 2's; after a, b: c saves a step.
        assert_eq!(&three.row(roots[0])[..two.dim()], two.row(roots[0]));
        let (a, b, c) = (0, 1, 2);
        let at = 1 + 4 + 16 + (a * 4 + b) * 4 + c;
        assert_eq!(three.row(roots[0])[at], 1.0);
        assert_eq!(three.row(roots[1])[at], 0.0);
    }

    #[test]
    fn a_sequence_points_at_its_next_two_goals() {
        let (_, enc, root, _) = encode("F(a & F(b & F c))");
        assert_eq!(enc.dim(), 1 + 3 + 9);
        let row = enc.row(root);
        // g(φ) = γ^3; a saves one step, b and c none.
        assert!((row[0] as f64 - 0.729).abs() < 1e-6);
        assert_eq!(&row[1..4], &[1.0, 0.0, 0.0]);
        // After a, b saves a step and a or c none.
        assert_eq!(&row[4..7], &[0.0, 1.0, 0.0]);
        assert_eq!(enc.row(SubtaskId::TRUE)[0], 1.0);
        assert_eq!(enc.row(SubtaskId::FALSE)[0], 0.0);
    }

    /// The chains of a task's root, as proposition names.
    fn root_chains(text: &str) -> Vec<(String, i8)> {
        let t = task(text);
        chains(&t.st, &t.sh, &t.labels)[t.st.roots()[0].index()]
            .iter()
            .map(|c| {
                let name: String = c
                    .props
                    .iter()
                    .map(|&k| t.ar.prop_name(t.props[k]))
                    .collect();
                (name, c.sign)
            })
            .collect()
    }

    #[test]
    fn a_chain_is_three_goals_that_each_move_the_sub_task() {
        assert_eq!(root_chains("F(a & F(b & F(c & F d)))"), [("abc".into(), 1)]);
        assert_eq!(root_chains("F(a & F(b & F c))"), [("abc".into(), 1)]);
        // Two goals: no chain.
        assert!(root_chains("F(a & F b)").is_empty());
        // Either order of two sequences' first goals.
        let both = root_chains("F(a & F b) & F(c & F d)");
        for want in ["abc", "acb", "acd", "cab", "cad", "cda"] {
            assert!(both.contains(&(want.into(), 1)), "{want} in {both:?}");
        }
        // A goal after which the task fails ends a chain with sign −1.
        let guarded = root_chains("!d U (a & (!d U (b & (!d U c))))");
        assert!(guarded.contains(&("abc".into(), 1)), "{guarded:?}");
        assert!(guarded.contains(&("abd".into(), -1)), "{guarded:?}");
    }

    #[test]
    fn a_step_to_false_is_minus_one() {
        let (ar, enc, root, props) = encode("!a U b");
        let row = enc.row(root);
        let at = |name| {
            1 + props
                .iter()
                .position(|&q| Some(q) == ar.find_prop(name))
                .unwrap()
        };
        assert_eq!(row[at("a")], -1.0, "a fails the task");
        assert_eq!(row[at("b")], 1.0, "b finishes it");
    }
}
