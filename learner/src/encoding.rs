//! The sub-task encoding: what the Q-network is told about the formula it
//! is solving, for formulas never seen in training too.
//!
//! A structured encoding derived from progression and Alg. 1's values, with
//! no per-formula embedding: for a sub-task φ and the propositions p, q of
//! the feature layout,
//!
//! `enc(φ) = [g(φ)] ++ [gain(φ, p) for p] ++ [gain(prog(p, φ), q) for p, q]`
//!
//! where g(true) = 1, g(false) = 0 and g(φ) = γ·v*(φ) = γ^d for a live φ
//! that needs d more progression steps (Alg. 1), and gain(φ, p) is how many
//! of those steps seeing p saves, d(φ) − d(prog(p, φ)), clamped to
//! [−1, 4], with −1 for a step to false. It says which propositions move
//! the task forward, by how much, and what each leads to one step later:
//! the next goal and the one after it. Gains are small integers: the
//! sub-tasks differ by whole units in the entries that matter, which a
//! network separates quickly (values γ^d differ by about 1 − γ, and
//! learn ten times slower). A proposition the map does not carry leaves φ
//! where it is.

use ltl::{Arena, Label, LabelId, Shaping, SubtaskId, Subtasks};

/// Encodings for every class of a sub-task set, as rows of a flat table.
#[derive(Clone, Debug, PartialEq)]
pub struct Encoding {
    dim: usize,
    rows: Vec<f32>,
}

/// The largest gain an entry reports (steps a proposition saves).
const MAX_GAIN: f64 = 4.0;

/// The length of an encoding over `props` propositions.
pub fn encoding_dim(props: usize) -> usize {
    1 + props + props * props
}

impl Encoding {
    /// Encodes every class of `subtasks`. `prop_labels[k]` is the alphabet
    /// label where exactly the k-th feature proposition holds, if the map
    /// has one.
    pub fn new(
        subtasks: &Subtasks,
        shaping: &Shaping,
        prop_labels: &[Option<LabelId>],
    ) -> Encoding {
        let gamma = shaping.gamma();
        let g = |s: SubtaskId| -> f32 {
            match s {
                SubtaskId::TRUE => 1.0,
                SubtaskId::FALSE => 0.0,
                s => (gamma * shaping.value(s)) as f32,
            }
        };
        // Progression steps left: 0 for true, d where v* = γ^(d−1).
        let left = |s: SubtaskId| -> Option<f64> {
            match s {
                SubtaskId::TRUE => Some(0.0),
                SubtaskId::FALSE => None,
                s => Some((shaping.value(s).ln() / gamma.ln()).round() + 1.0),
            }
        };
        let gain = |from: SubtaskId, to: SubtaskId| -> f32 {
            match (left(from), left(to)) {
                (Some(a), Some(b)) => (a - b).clamp(-1.0, MAX_GAIN) as f32,
                (Some(_), None) => -1.0,
                (None, _) => 0.0,
            }
        };
        let step = |s: SubtaskId, k: usize| prop_labels[k].map_or(s, |l| subtasks.step(s, l));
        let p = prop_labels.len();
        let dim = encoding_dim(p);
        let mut rows = Vec::with_capacity(subtasks.num_classes() * dim);
        for s in (0..subtasks.num_classes() as u32).map(SubtaskId) {
            rows.push(g(s));
            for a in 0..p {
                rows.push(gain(s, step(s, a)));
            }
            for a in 0..p {
                let after = step(s, a);
                for b in 0..p {
                    rows.push(gain(after, step(after, b)));
                }
            }
        }
        Encoding { dim, rows }
    }

    /// Encodes every class for the feature layout's proposition `names`
    /// (each found in `arena` and as a single-proposition label of the
    /// table's alphabet, or absent from the map).
    pub fn for_props(
        subtasks: &Subtasks,
        shaping: &Shaping,
        arena: &Arena,
        names: &[String],
    ) -> Encoding {
        let labels: Vec<Option<LabelId>> = names
            .iter()
            .map(|p| {
                arena
                    .find_prop(p)
                    .and_then(|q| subtasks.alphabet().id_of(Label::single(q)))
            })
            .collect();
        Encoding::new(subtasks, shaping, &labels)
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

    /// The encoding length.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The encoding of one class.
    pub fn row(&self, s: SubtaskId) -> &[f32] {
        &self.rows[s.index() * self.dim..(s.index() + 1) * self.dim]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ltl::{Alphabet, PropId};

    /// The encoding of one task over one proposition per step, with the
    /// task's root class and the propositions in layout order.
    fn encode(task: &str) -> (Arena, Encoding, SubtaskId, Vec<PropId>) {
        let mut ar = Arena::new();
        let f = ltl::parse(&mut ar, task).unwrap();
        let props: Vec<_> = ar.props().collect();
        let alphabet = Alphabet::singletons(props.clone());
        let st = Subtasks::build(&mut ar, &[f], &alphabet, 100).unwrap();
        let sh = Shaping::new(&st, 0.9);
        let labels: Vec<_> = props
            .iter()
            .map(|&p| alphabet.id_of(Label::single(p)))
            .collect();
        let root = st.roots()[0];
        (ar, Encoding::new(&st, &sh, &labels), root, props)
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
