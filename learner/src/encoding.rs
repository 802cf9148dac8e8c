//! The sub-task encoding: what the Q-network is told about the formula it
//! is solving, for formulas never seen in training too.
//!
//! A structured encoding derived from progression and Alg. 1's values, with
//! no per-formula embedding: for a sub-task φ and the propositions p, q of
//! the feature layout,
//!
//! `enc(φ) = [g(φ)] ++ [g(prog(p, φ)) for p] ++ [g(prog(q, prog(p, φ))) for p, q]`
//!
//! where g(true) = 1, g(false) = 0 and g(φ) = γ·v*(φ) = γ^d for a live φ
//! that needs d more progression steps. It says which propositions move
//! the task forward, by how much, and what each leads to one step later:
//! the next goal and the one after it. A proposition the map does not carry
//! leaves φ where it is.

use ltl::{Arena, Label, LabelId, Shaping, SubtaskId, Subtasks};

/// Encodings for every class of a sub-task set, as rows of a flat table.
#[derive(Clone, Debug, PartialEq)]
pub struct Encoding {
    dim: usize,
    rows: Vec<f32>,
}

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
        let step = |s: SubtaskId, k: usize| prop_labels[k].map_or(s, |l| subtasks.step(s, l));
        let p = prop_labels.len();
        let dim = encoding_dim(p);
        let mut rows = Vec::with_capacity(subtasks.num_classes() * dim);
        for s in (0..subtasks.num_classes() as u32).map(SubtaskId) {
            rows.push(g(s));
            for a in 0..p {
                rows.push(g(step(s, a)));
            }
            for a in 0..p {
                let after = step(s, a);
                for b in 0..p {
                    rows.push(g(step(after, b)));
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
    use ltl::Alphabet;

    #[test]
    fn a_sequence_points_at_its_next_two_goals() {
        let mut ar = Arena::new();
        let f = ltl::parse(&mut ar, "F(a & F(b & F c))").unwrap();
        let props: Vec<_> = ar.props().collect();
        let alphabet = Alphabet::singletons(props.clone());
        let st = Subtasks::build(&mut ar, &[f], &alphabet, 100).unwrap();
        let sh = Shaping::new(&st, 0.9);
        let labels: Vec<_> = props
            .iter()
            .map(|&p| alphabet.id_of(Label::single(p)))
            .collect();
        let enc = Encoding::new(&st, &sh, &labels);
        assert_eq!(enc.dim(), 1 + 3 + 9);
        let row = enc.row(st.roots()[0]);
        // g(φ) = γ^3; after a: γ^2; after b or c: unchanged.
        let close = |x: f32, y: f64| (x as f64 - y).abs() < 1e-6;
        assert!(close(row[0], 0.729));
        assert!(close(row[1], 0.81) && close(row[2], 0.729) && close(row[3], 0.729));
        // After a then b: γ; after a then a: still γ^2.
        assert!(close(row[4 + 1], 0.9) && close(row[4], 0.81));
        assert_eq!(enc.row(SubtaskId::TRUE)[0], 1.0);
        assert_eq!(enc.row(SubtaskId::FALSE)[0], 0.0);
    }
}
