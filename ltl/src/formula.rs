//! Hash-consed formulas in negation normal form.
//!
//! Every formula lives in an [`Arena`] and is named by a [`FormulaId`]. The
//! constructors keep one normal form, so formulas that differ only by
//! associativity, order, duplicates, constants or a subsumed operand are the
//! same id:
//! - `&` and `|` are flattened, sorted and deduplicated; `true`/`false` fold;
//!   `p & !p` is `false`;
//! - an operand implied by another (for `|`) or implying another (for `&`)
//!   is dropped, by the sound implication check [`Arena::implies`]; this is
//!   what turns the progression `F b | F(a & F b)` back into `F b`;
//! - `X true = true`, `X false = false`, `φ U true = true`,
//!   `φ U false = false`, `false U ψ = ψ`.

use std::collections::HashMap;

use crate::error::{Error, Result};

/// A formula interned in an [`Arena`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FormulaId(pub(crate) u32);

impl FormulaId {
    /// The constant `true`.
    pub const TRUE: FormulaId = FormulaId(0);
    /// The constant `false`.
    pub const FALSE: FormulaId = FormulaId(1);

    /// The id as an index (dense, in creation order).
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// An atomic proposition interned in an [`Arena`]; at most
/// [`MAX_PROPOSITIONS`] per arena, so a label fits in a `u64`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct PropId(pub(crate) u8);

impl PropId {
    /// The id as an index (dense, in creation order).
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// The most propositions one arena can hold.
pub const MAX_PROPOSITIONS: usize = 64;

/// The most clauses [`Arena::prog`] distributes a conjunction into.
pub const MAX_DNF_CLAUSES: usize = 256;

/// A label: the set of propositions true at one step, as a bit set over
/// [`PropId`]s.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Label(pub u64);

impl Label {
    /// No proposition holds.
    pub const EMPTY: Label = Label(0);

    /// The label where exactly `p` holds.
    pub fn single(p: PropId) -> Self {
        Label(1 << p.0)
    }

    /// Whether `p` holds.
    pub fn contains(self, p: PropId) -> bool {
        self.0 >> p.0 & 1 == 1
    }

    /// The propositions that hold, in id order.
    pub fn props(self) -> impl Iterator<Item = PropId> {
        (0..64u8).filter(move |i| self.0 >> i & 1 == 1).map(PropId)
    }
}

/// One node of a formula in negation normal form. `F φ` is `true U φ`.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Node {
    /// `true`.
    True,
    /// `false`.
    False,
    /// A proposition.
    Prop(PropId),
    /// A negated proposition (the only negation co-safe LTL needs).
    NotProp(PropId),
    /// `X φ`.
    Next(FormulaId),
    /// `φ U ψ`.
    Until(FormulaId, FormulaId),
    /// A conjunction of two or more operands, sorted, none an `And`.
    And(Box<[FormulaId]>),
    /// A disjunction of two or more operands, sorted, none an `Or`.
    Or(Box<[FormulaId]>),
}

/// The store of interned formulas and propositions.
#[derive(Clone, Debug)]
pub struct Arena {
    nodes: Vec<Node>,
    sizes: Vec<u32>,
    /// A hash of each formula's structure (proposition names, not ids),
    /// the same in every arena: it orders operands where a choice between
    /// equivalent ones must not depend on the order formulas were interned.
    shapes: Vec<u64>,
    index: HashMap<Node, FormulaId>,
    props: Vec<String>,
    prop_index: HashMap<String, PropId>,
    implies_memo: HashMap<(FormulaId, FormulaId), bool>,
    /// Implication checks made so far: the cost measure that bounds how
    /// long closing a pathological task set may run.
    work: u64,
    prog_memo: HashMap<(FormulaId, Label), FormulaId>,
}

impl Default for Arena {
    fn default() -> Self {
        Self::new()
    }
}

impl Arena {
    /// An arena holding only `true` and `false`.
    pub fn new() -> Self {
        let mut arena = Arena {
            nodes: Vec::new(),
            sizes: Vec::new(),
            shapes: Vec::new(),
            index: HashMap::new(),
            props: Vec::new(),
            prop_index: HashMap::new(),
            implies_memo: HashMap::new(),
            work: 0,
            prog_memo: HashMap::new(),
        };
        let t = arena.intern(Node::True);
        let f = arena.intern(Node::False);
        debug_assert_eq!((t, f), (FormulaId::TRUE, FormulaId::FALSE));
        arena
    }

    /// The node behind an id.
    pub fn node(&self, f: FormulaId) -> &Node {
        &self.nodes[f.index()]
    }

    /// The number of nodes of the formula's syntax tree.
    pub fn size(&self, f: FormulaId) -> usize {
        self.sizes[f.index()] as usize
    }

    /// How many formulas the arena holds.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    /// Always false: an arena holds at least `true` and `false`.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Interns a proposition by name.
    pub fn intern_prop(&mut self, name: &str) -> Result<PropId> {
        if let Some(&p) = self.prop_index.get(name) {
            return Ok(p);
        }
        if self.props.len() >= MAX_PROPOSITIONS {
            return Err(Error::TooManyPropositions {
                count: self.props.len() + 1,
                max: MAX_PROPOSITIONS,
            });
        }
        let p = PropId(self.props.len() as u8);
        self.props.push(name.to_string());
        self.prop_index.insert(name.to_string(), p);
        Ok(p)
    }

    /// A proposition's id, if interned.
    pub fn find_prop(&self, name: &str) -> Option<PropId> {
        self.prop_index.get(name).copied()
    }

    /// A proposition's name.
    pub fn prop_name(&self, p: PropId) -> &str {
        &self.props[p.index()]
    }

    /// Every interned proposition, in id order.
    pub fn props(&self) -> impl Iterator<Item = PropId> + '_ {
        (0..self.props.len()).map(|i| PropId(i as u8))
    }

    /// The propositions a formula mentions, as a label-shaped bit set.
    pub fn props_of(&self, f: FormulaId) -> Label {
        let mut seen = vec![false; self.nodes.len()];
        let mut stack = vec![f];
        let mut bits = 0u64;
        while let Some(g) = stack.pop() {
            if std::mem::replace(&mut seen[g.index()], true) {
                continue;
            }
            match self.node(g) {
                Node::True | Node::False => {}
                Node::Prop(p) | Node::NotProp(p) => bits |= 1 << p.0,
                Node::Next(a) => stack.push(*a),
                Node::Until(a, b) => stack.extend([*a, *b]),
                Node::And(cs) | Node::Or(cs) => stack.extend(cs.iter().copied()),
            }
        }
        Label(bits)
    }

    fn intern(&mut self, node: Node) -> FormulaId {
        if let Some(&id) = self.index.get(&node) {
            return id;
        }
        let size = 1 + match &node {
            Node::True | Node::False | Node::Prop(_) | Node::NotProp(_) => 0,
            Node::Next(a) => self.sizes[a.index()],
            Node::Until(a, b) => self.sizes[a.index()] + self.sizes[b.index()],
            Node::And(cs) | Node::Or(cs) => cs.iter().map(|c| self.sizes[c.index()]).sum(),
        };
        let shape = match &node {
            Node::True => mix(1, 0),
            Node::False => mix(2, 0),
            Node::Prop(p) => mix(3, name_hash(&self.props[p.index()])),
            Node::NotProp(p) => mix(4, name_hash(&self.props[p.index()])),
            Node::Next(a) => mix(5, self.shapes[a.index()]),
            Node::Until(a, b) => mix(mix(6, self.shapes[a.index()]), self.shapes[b.index()]),
            Node::And(cs) | Node::Or(cs) => {
                let mut hs: Vec<u64> = cs.iter().map(|c| self.shapes[c.index()]).collect();
                hs.sort_unstable();
                let tag = if matches!(node, Node::And(_)) { 7 } else { 8 };
                hs.into_iter().fold(tag, mix)
            }
        };
        let id = FormulaId(u32::try_from(self.nodes.len()).expect("arena holds < 2^32 formulas"));
        self.nodes.push(node.clone());
        self.sizes.push(size);
        self.shapes.push(shape);
        self.index.insert(node, id);
        id
    }

    /// Implication checks made so far (a measure of normalisation work).
    pub fn work(&self) -> u64 {
        self.work
    }

    /// The proposition `p`.
    pub fn prop(&mut self, p: PropId) -> FormulaId {
        self.intern(Node::Prop(p))
    }

    /// The negated proposition `!p`.
    pub fn not_prop(&mut self, p: PropId) -> FormulaId {
        self.intern(Node::NotProp(p))
    }

    /// `X f`.
    pub fn next(&mut self, f: FormulaId) -> FormulaId {
        match f {
            FormulaId::TRUE | FormulaId::FALSE => f,
            _ => self.intern(Node::Next(f)),
        }
    }

    /// `F f`, that is `true U f`.
    pub fn eventually(&mut self, f: FormulaId) -> FormulaId {
        self.until(FormulaId::TRUE, f)
    }

    /// `a U b`.
    pub fn until(&mut self, a: FormulaId, b: FormulaId) -> FormulaId {
        match (a, b) {
            (_, FormulaId::TRUE | FormulaId::FALSE) => b,
            (FormulaId::FALSE, _) => b,
            // F F b = F b, and a U F b... only the first is an identity.
            (FormulaId::TRUE, _) if self.is_eventually(b) => b,
            _ => self.intern(Node::Until(a, b)),
        }
    }

    fn is_eventually(&self, f: FormulaId) -> bool {
        matches!(self.node(f), Node::Until(FormulaId::TRUE, _))
    }

    /// The conjunction of `fs`, in normal form.
    pub fn and(&mut self, fs: impl IntoIterator<Item = FormulaId>) -> FormulaId {
        self.junction(fs.into_iter().collect(), true)
    }

    /// The disjunction of `fs`, in normal form.
    pub fn or(&mut self, fs: impl IntoIterator<Item = FormulaId>) -> FormulaId {
        self.junction(fs.into_iter().collect(), false)
    }

    fn junction(&mut self, fs: Vec<FormulaId>, is_and: bool) -> FormulaId {
        let (unit, zero) = if is_and {
            (FormulaId::TRUE, FormulaId::FALSE)
        } else {
            (FormulaId::FALSE, FormulaId::TRUE)
        };
        let mut flat = Vec::with_capacity(fs.len());
        for f in fs {
            match self.node(f) {
                Node::And(cs) if is_and => flat.extend(cs.iter().copied()),
                Node::Or(cs) if !is_and => flat.extend(cs.iter().copied()),
                _ if f == unit => {}
                _ if f == zero => return zero,
                _ => flat.push(f),
            }
        }
        flat.sort_unstable();
        flat.dedup();
        if is_and {
            let props: Vec<PropId> = flat
                .iter()
                .filter_map(|&f| match self.node(f) {
                    Node::Prop(p) => Some(*p),
                    _ => None,
                })
                .collect();
            let clash = flat
                .iter()
                .any(|&f| matches!(self.node(f), Node::NotProp(p) if props.contains(p)));
            if clash {
                return FormulaId::FALSE;
            }
        }
        // Drop subsumed operands, smallest first so that of two equivalent
        // operands the smaller one stays; every dropped operand is implied
        // by (for `&`: implies... the reverse) one that remains.
        flat.sort_by_key(|&f| (self.size(f), self.shapes[f.index()], f));
        let mut kept: Vec<FormulaId> = Vec::with_capacity(flat.len());
        for f in flat {
            let redundant = kept.iter().any(|&k| {
                if is_and {
                    self.implies(k, f)
                } else {
                    self.implies(f, k)
                }
            });
            if redundant {
                continue;
            }
            let mut i = 0;
            while i < kept.len() {
                let k = kept[i];
                let covered = if is_and {
                    self.implies(f, k)
                } else {
                    self.implies(k, f)
                };
                if covered {
                    kept.remove(i);
                } else {
                    i += 1;
                }
            }
            kept.push(f);
        }
        match kept.len() {
            0 => unit,
            1 => kept[0],
            _ => {
                kept.sort_unstable();
                let cs = kept.into_boxed_slice();
                self.intern(if is_and { Node::And(cs) } else { Node::Or(cs) })
            }
        }
    }

    /// A sound (not complete) check that `a` implies `b` on every trace.
    ///
    /// Used to drop subsumed operands; sound for infinite traces and for the
    /// finite-trace semantics the property tests use.
    pub fn implies(&mut self, a: FormulaId, b: FormulaId) -> bool {
        self.work += 1;
        if a == b || a == FormulaId::FALSE || b == FormulaId::TRUE {
            return true;
        }
        if a == FormulaId::TRUE || b == FormulaId::FALSE {
            return false;
        }
        if let Some(&known) = self.implies_memo.get(&(a, b)) {
            return known;
        }
        let result = self.implies_uncached(a, b);
        self.implies_memo.insert((a, b), result);
        result
    }

    fn implies_uncached(&mut self, a: FormulaId, b: FormulaId) -> bool {
        let na = self.node(a).clone();
        let nb = self.node(b).clone();
        if let Node::Or(cs) = &na {
            return cs.iter().all(|&c| self.implies(c, b));
        }
        if let Node::And(cs) = &nb {
            return cs.iter().all(|&c| self.implies(a, c));
        }
        if let Node::And(cs) = &na
            && cs.iter().any(|&c| self.implies(c, b))
        {
            return true;
        }
        if let Node::Or(cs) = &nb
            && cs.iter().any(|&c| self.implies(a, c))
        {
            return true;
        }
        match (&na, &nb) {
            (Node::Next(x), Node::Next(y)) => self.implies(*x, *y),
            (_, Node::Until(b1, b2)) => {
                let (b1, b2) = (*b1, *b2);
                // ψ ⇒ φ U ψ.
                if self.implies(a, b2) {
                    return true;
                }
                match na {
                    // Monotonicity of U in both operands.
                    Node::Until(a1, a2) if self.implies(a1, b1) && self.implies(a2, b2) => true,
                    // φ U α ⇒ F β when α ⇒ F β.
                    Node::Until(_, a2) if b1 == FormulaId::TRUE => self.implies(a2, b),
                    // X α ⇒ F β when α ⇒ F β.
                    Node::Next(a1) if b1 == FormulaId::TRUE => self.implies(a1, b),
                    _ => false,
                }
            }
            _ => false,
        }
    }

    /// Progression (Def. 1): the formula that a trace must satisfy after one
    /// step labelled `label`, so that `label·w ⊨ f` iff `w ⊨ prog(label, f)`.
    /// Uses the until rule `prog(φ U ψ) = prog(ψ) | (prog(φ) & φ U ψ)`.
    ///
    /// The result is in disjunctive normal form at the top (temporal
    /// operands stay as written): a DNF over the finitely many temporal
    /// subformulas of `f`, so that repeated progression reaches finitely
    /// many formulas. Without it `F b U (a | F c)` grows forever as
    /// `F c | F b & (F c | F b & (…))`.
    pub fn prog(&mut self, label: Label, f: FormulaId) -> FormulaId {
        if let Some(&g) = self.prog_memo.get(&(f, label)) {
            return g;
        }
        let g = match self.node(f).clone() {
            Node::True | Node::False => f,
            Node::Prop(p) => bool_formula(label.contains(p)),
            Node::NotProp(p) => bool_formula(!label.contains(p)),
            Node::Next(a) => self.dnf(a),
            Node::Until(a, b) => {
                let pb = self.prog(label, b);
                let pa = self.prog(label, a);
                let stay = self.and_dnf(&[pa, f]);
                self.or([pb, stay])
            }
            Node::And(cs) => {
                let ps: Vec<_> = cs.iter().map(|&c| self.prog(label, c)).collect();
                self.and_dnf(&ps)
            }
            Node::Or(cs) => {
                let ps: Vec<_> = cs.iter().map(|&c| self.prog(label, c)).collect();
                self.or(ps)
            }
        };
        self.prog_memo.insert((f, label), g);
        g
    }

    /// `f` with its top-level boolean structure in disjunctive normal form.
    pub fn dnf(&mut self, f: FormulaId) -> FormulaId {
        match self.node(f).clone() {
            Node::Or(cs) => {
                let ds: Vec<_> = cs.iter().map(|&c| self.dnf(c)).collect();
                self.or(ds)
            }
            Node::And(cs) => {
                let ds: Vec<_> = cs.iter().map(|&c| self.dnf(c)).collect();
                self.and_dnf(&ds)
            }
            _ => f,
        }
    }

    /// The conjunction of formulas already in DNF, distributed back into
    /// DNF. Past [`MAX_DNF_CLAUSES`] clauses it gives up distributing (the
    /// closure's formula limit then reports a task that is too large).
    fn and_dnf(&mut self, fs: &[FormulaId]) -> FormulaId {
        let disjuncts: Vec<Vec<FormulaId>> = fs
            .iter()
            .map(|&f| match self.node(f) {
                Node::Or(cs) => cs.to_vec(),
                _ => vec![f],
            })
            .collect();
        let clauses = disjuncts.iter().try_fold(1usize, |n, ds| {
            n.checked_mul(ds.len()).filter(|&n| n <= MAX_DNF_CLAUSES)
        });
        if clauses.is_none() {
            return self.and(fs.iter().copied());
        }
        let mut products = vec![FormulaId::TRUE];
        for ds in disjuncts {
            let mut next = Vec::with_capacity(products.len() * ds.len());
            for &p in &products {
                for &d in &ds {
                    let c = self.and([p, d]);
                    if c != FormulaId::FALSE {
                        next.push(c);
                    }
                }
            }
            products = next;
        }
        self.or(products)
    }

    /// Rebuilds `f` bottom-up through the constructors (into `dst`, which
    /// may be another arena). On a formula already in normal form in the
    /// same arena this is the identity.
    pub fn rebuild_into(&self, f: FormulaId, dst: &mut Arena) -> Result<FormulaId> {
        Ok(match self.node(f) {
            Node::True => FormulaId::TRUE,
            Node::False => FormulaId::FALSE,
            Node::Prop(p) => {
                let q = dst.intern_prop(self.prop_name(*p))?;
                dst.prop(q)
            }
            Node::NotProp(p) => {
                let q = dst.intern_prop(self.prop_name(*p))?;
                dst.not_prop(q)
            }
            Node::Next(a) => {
                let a = self.rebuild_into(*a, dst)?;
                dst.next(a)
            }
            Node::Until(a, b) => {
                let a = self.rebuild_into(*a, dst)?;
                let b = self.rebuild_into(*b, dst)?;
                dst.until(a, b)
            }
            Node::And(cs) | Node::Or(cs) => {
                let is_and = matches!(self.node(f), Node::And(_));
                let cs = cs
                    .iter()
                    .map(|&c| self.rebuild_into(c, dst))
                    .collect::<Result<Vec<_>>>()?;
                if is_and { dst.and(cs) } else { dst.or(cs) }
            }
        })
    }
}

/// SplitMix64's finaliser over a running hash and one more word.
fn mix(h: u64, x: u64) -> u64 {
    let mut z = h.rotate_left(5) ^ x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn name_hash(name: &str) -> u64 {
    name.bytes()
        .fold(0xCBF2_9CE4_8422_2325, |h, b| mix(h, b as u64))
}

fn bool_formula(b: bool) -> FormulaId {
    if b { FormulaId::TRUE } else { FormulaId::FALSE }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup() -> (Arena, FormulaId, FormulaId) {
        let mut ar = Arena::new();
        let a = ar.intern_prop("a").unwrap();
        let b = ar.intern_prop("b").unwrap();
        let (a, b) = (ar.prop(a), ar.prop(b));
        (ar, a, b)
    }

    #[test]
    fn junctions_are_flat_sorted_and_deduplicated() {
        let (mut ar, a, b) = setup();
        let ab = ar.and([a, b]);
        let ba = ar.and([b, a, b, FormulaId::TRUE]);
        assert_eq!(ab, ba);
        let nested = ar.and([a, ab]);
        assert_eq!(nested, ab);
        assert_eq!(ar.and([a, FormulaId::FALSE]), FormulaId::FALSE);
        assert_eq!(ar.or([a, FormulaId::TRUE]), FormulaId::TRUE);
        assert_eq!(ar.or(Vec::new()), FormulaId::FALSE);
        assert_eq!(ar.and(Vec::new()), FormulaId::TRUE);
    }

    #[test]
    fn a_proposition_and_its_negation_clash() {
        let (mut ar, a, _) = setup();
        let na = ar.not_prop(PropId(0));
        assert_eq!(ar.and([a, na]), FormulaId::FALSE);
    }

    #[test]
    fn progression_of_a_sequence_drops_the_subsumed_disjunct() {
        let (mut ar, a, b) = setup();
        let fb = ar.eventually(b);
        let a_fb = ar.and([a, fb]);
        let task = ar.eventually(a_fb);
        let on_a = Label::single(PropId(0));
        assert_eq!(ar.prog(on_a, task), fb);
        assert_eq!(ar.prog(Label::EMPTY, task), task);
        assert_eq!(ar.prog(Label::single(PropId(1)), fb), FormulaId::TRUE);
        // With a and b at once, the whole sequence is done in one step.
        assert_eq!(ar.prog(Label(0b11), task), FormulaId::TRUE);
    }

    #[test]
    fn the_survivor_of_equivalent_operands_does_not_depend_on_order() {
        // Both operands mean F c and have the same size.
        let show = |text: &str| {
            let mut ar = Arena::new();
            let f = crate::parse(&mut ar, text).unwrap();
            crate::print(&ar, f)
        };
        assert_eq!(show("a U F c | F(a U c)"), show("F(a U c) | a U F c"));
        assert_eq!(show("a U F c & F(a U c)"), show("F(a U c) & a U F c"));
    }

    #[test]
    fn implication_handles_the_usual_subsumptions() {
        let (mut ar, a, b) = setup();
        let fb = ar.eventually(b);
        let a_fb = ar.and([a, fb]);
        let task = ar.eventually(a_fb);
        assert!(ar.implies(task, fb));
        assert!(!ar.implies(fb, task));
        let xa = ar.next(a);
        let fa = ar.eventually(a);
        assert!(ar.implies(xa, fa));
        assert!(!ar.implies(fa, xa));
    }
}
