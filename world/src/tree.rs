//! A formula's syntax tree as a flat row of numbers, the input GNN_prog's
//! graph network reads in place of the gains encoding: node i at `3 · i`
//! is `[type, parent, relation]`, the root first (parent −1), unused nodes
//! of type −1. Types are the [`OPERATORS`] `true`, `false`, `X`, `U`, `∧`,
//! `∨`, then a proposition and a negated proposition per slot of the
//! feature layout (by position, so that what a network learns of its k-th
//! proposition holds for a map's k-th). Relations: `U`'s left operand, its
//! right one, any other operand. The network's side of this layout is
//! `net::gnn`, whose constants a test holds equal to these.

use std::collections::VecDeque;

use ltl::{Arena, FormulaId, Node, PropId};

/// Operator types before the propositions' (`true`, `false`, `X`, `U`,
/// `∧`, `∨`).
pub const OPERATORS: usize = 6;

/// Edge relations: `U`'s left operand, its right one, any other operand.
pub const RELATIONS: usize = 3;

/// The trees a row holds: at most `nodes` nodes over `props` proposition
/// slots.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TreeShape {
    /// The most nodes a tree may have.
    pub nodes: usize,
    /// Proposition slots (the feature layout's first `props`).
    pub props: usize,
}

impl TreeShape {
    /// A tree's row length.
    pub fn dim(&self) -> usize {
        3 * self.nodes
    }
}

/// Writes `f`'s syntax tree as a row of `shape`; `slot` gives a
/// proposition's place in the feature layout. Shared sub-formulas are
/// written once per occurrence (a tree, as LTL2Action's parser builds
/// it). Fails when the tree has more than `shape.nodes` nodes or names a
/// proposition without a slot.
pub fn tree_row(
    arena: &Arena,
    f: FormulaId,
    shape: TreeShape,
    slot: &dyn Fn(PropId) -> Option<usize>,
) -> std::result::Result<Vec<f32>, String> {
    let mut row = vec![-1.0f32; shape.dim()];
    let mut queue = VecDeque::from([(f, -1.0f32, 0.0f32)]);
    let mut n = 0;
    let prop = |p: PropId, negated: bool| -> std::result::Result<usize, String> {
        match slot(p) {
            Some(k) if k < shape.props => Ok(OPERATORS + k + if negated { shape.props } else { 0 }),
            _ => Err(format!(
                "proposition {} has no slot among the graph network's {}",
                arena.prop_name(p),
                shape.props
            )),
        }
    };
    while let Some((g, parent, relation)) = queue.pop_front() {
        if n == shape.nodes {
            return Err(format!(
                "the formula has more than the graph network's {} nodes",
                shape.nodes
            ));
        }
        let me = n as f32;
        let (kind, children): (usize, Vec<(FormulaId, usize)>) = match arena.node(g) {
            Node::True => (0, vec![]),
            Node::False => (1, vec![]),
            Node::Next(a) => (2, vec![(*a, 2)]),
            Node::Until(a, b) => (3, vec![(*a, 0), (*b, 1)]),
            Node::And(fs) => (4, fs.iter().map(|&a| (a, 2)).collect()),
            Node::Or(fs) => (5, fs.iter().map(|&a| (a, 2)).collect()),
            Node::Prop(p) => (prop(*p, false)?, vec![]),
            Node::NotProp(p) => (prop(*p, true)?, vec![]),
        };
        row[3 * n..3 * n + 3].copy_from_slice(&[kind as f32, parent, relation]);
        for (child, r) in children {
            queue.push_back((child, me, r as f32));
        }
        n += 1;
    }
    Ok(row)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> TreeShape {
        TreeShape {
            nodes: 32,
            props: 4,
        }
    }

    #[test]
    fn a_tree_row_lists_nodes_breadth_first_with_their_parents() {
        let mut arena = Arena::new();
        let f = ltl::parse(&mut arena, "F(a & F b)").unwrap();
        let (a, b) = (arena.find_prop("a").unwrap(), arena.find_prop("b").unwrap());
        let slot = |p: PropId| [a, b].iter().position(|&q| q == p);
        let row = tree_row(&arena, f, cfg(), &slot).unwrap();
        // U(true, ∧(a, U(true, b))): U; true, ∧; a, U; true, b.
        let nodes: Vec<[f32; 3]> = row
            .chunks(3)
            .take_while(|n| n[0] >= 0.0)
            .map(|n| [n[0], n[1], n[2]])
            .collect();
        assert_eq!(nodes.len(), 7, "{nodes:?}");
        assert_eq!(nodes[0], [3.0, -1.0, 0.0]);
        assert_eq!(nodes[1], [0.0, 0.0, 0.0]);
        assert_eq!(nodes[2], [4.0, 0.0, 1.0]);
        // The ∧'s operands are sorted by id; a (slot 0) is type 6.
        assert!(nodes[3..5].contains(&[6.0, 2.0, 2.0]), "{nodes:?}");
        assert!(nodes.contains(&[7.0, 4.0, 1.0]), "{nodes:?}");
    }

    #[test]
    fn a_tree_too_big_or_with_an_unknown_proposition_is_refused() {
        let mut arena = Arena::new();
        let f = ltl::parse(&mut arena, "F(a & F(b & F(a & F b)))").unwrap();
        let a = arena.find_prop("a").unwrap();
        let small = TreeShape { nodes: 5, ..cfg() };
        let slot = |p: PropId| (p == a).then_some(0);
        assert!(
            tree_row(&arena, f, small, &slot)
                .unwrap_err()
                .contains("5 nodes")
        );
        assert!(
            tree_row(&arena, f, cfg(), &slot)
                .unwrap_err()
                .contains("proposition b")
        );
    }
}
