//! Property tests against plain reference semantics that share no code with
//! progression or canonicalisation:
//! - a direct evaluator of finite traces (Thm 1 must hold on it),
//! - a direct evaluator of infinite lasso words u·v^ω (merged sub-tasks
//!   must agree on it), both over the syntax tree as generated.

use ltl::{Alphabet, Arena, FormulaId, Label, Node, Subtasks, parse, print};
use proptest::prelude::*;

/// A co-safe formula as generated, before any normalisation.
#[derive(Clone, Debug)]
enum F {
    True,
    False,
    P(u8),
    NotP(u8),
    And(Box<F>, Box<F>),
    Or(Box<F>, Box<F>),
    X(Box<F>),
    U(Box<F>, Box<F>),
    Ev(Box<F>),
}

const PROPS: [&str; 3] = ["a", "b", "c"];

fn formula() -> impl Strategy<Value = F> {
    let leaf = prop_oneof![
        1 => Just(F::True),
        1 => Just(F::False),
        4 => (0u8..3).prop_map(F::P),
        2 => (0u8..3).prop_map(F::NotP),
    ];
    leaf.prop_recursive(5, 24, 2, |inner| {
        prop_oneof![
            (inner.clone(), inner.clone()).prop_map(|(a, b)| F::And(a.into(), b.into())),
            (inner.clone(), inner.clone()).prop_map(|(a, b)| F::Or(a.into(), b.into())),
            inner.clone().prop_map(|a| F::X(a.into())),
            (inner.clone(), inner.clone()).prop_map(|(a, b)| F::U(a.into(), b.into())),
            inner.clone().prop_map(|a| F::Ev(a.into())),
        ]
    })
}

/// Fully parenthesised text, so the parser's precedence plays no part.
fn text(f: &F) -> String {
    match f {
        F::True => "true".into(),
        F::False => "false".into(),
        F::P(p) => PROPS[*p as usize].into(),
        F::NotP(p) => format!("!{}", PROPS[*p as usize]),
        F::And(a, b) => format!("({} & {})", text(a), text(b)),
        F::Or(a, b) => format!("({} | {})", text(a), text(b)),
        F::X(a) => format!("X({})", text(a)),
        F::U(a, b) => format!("(({}) U ({}))", text(a), text(b)),
        F::Ev(a) => format!("F({})", text(a)),
    }
}

/// The arena with a, b, c interned as PropId 0, 1, 2 in that order.
fn arena() -> Arena {
    let mut ar = Arena::new();
    for p in PROPS {
        ar.intern_prop(p).unwrap();
    }
    ar
}

// ---- finite traces: positions 0..=n, where n is the empty suffix ----

/// w, i ⊨ f on a finite trace. At the empty suffix (i = n) no proposition
/// or negated proposition holds, X stays at the end, and U needs ψ there.
fn eval_fin(w: &[Label], i: usize, f: &F) -> bool {
    let n = w.len();
    match f {
        F::True => true,
        F::False => false,
        F::P(p) => i < n && w[i].0 >> p & 1 == 1,
        F::NotP(p) => i < n && w[i].0 >> p & 1 == 0,
        F::And(a, b) => eval_fin(w, i, a) && eval_fin(w, i, b),
        F::Or(a, b) => eval_fin(w, i, a) || eval_fin(w, i, b),
        F::X(a) => eval_fin(w, (i + 1).min(n), a),
        F::U(a, b) => (i..=n).any(|j| eval_fin(w, j, b) && (i..j).all(|k| eval_fin(w, k, a))),
        F::Ev(a) => (i..=n).any(|j| eval_fin(w, j, a)),
    }
}

/// The same semantics over an arena formula (it reads nodes, never calls
/// progression).
fn eval_fin_id(ar: &Arena, w: &[Label], i: usize, f: FormulaId) -> bool {
    let n = w.len();
    match ar.node(f) {
        Node::True => true,
        Node::False => false,
        Node::Prop(p) => i < n && w[i].contains(*p),
        Node::NotProp(p) => i < n && !w[i].contains(*p),
        Node::And(cs) => cs.iter().all(|&c| eval_fin_id(ar, w, i, c)),
        Node::Or(cs) => cs.iter().any(|&c| eval_fin_id(ar, w, i, c)),
        Node::Next(a) => eval_fin_id(ar, w, (i + 1).min(n), *a),
        Node::Until(a, b) => {
            (i..=n).any(|j| eval_fin_id(ar, w, j, *b) && (i..j).all(|k| eval_fin_id(ar, w, k, *a)))
        }
    }
}

// ---- infinite lasso words u·v^ω: positions 0..m, the successor of m-1 is |u| ----

fn eval_lasso(ar: &Arena, u: &[Label], v: &[Label], f: FormulaId) -> Vec<bool> {
    let word: Vec<Label> = u.iter().chain(v).copied().collect();
    let m = word.len();
    let succ = |i: usize| if i + 1 < m { i + 1 } else { u.len() };
    match ar.node(f) {
        Node::True => vec![true; m],
        Node::False => vec![false; m],
        Node::Prop(p) => word.iter().map(|l| l.contains(*p)).collect(),
        Node::NotProp(p) => word.iter().map(|l| !l.contains(*p)).collect(),
        Node::And(cs) | Node::Or(cs) => {
            let is_and = matches!(ar.node(f), Node::And(_));
            let parts: Vec<Vec<bool>> = cs.iter().map(|&c| eval_lasso(ar, u, v, c)).collect();
            (0..m)
                .map(|i| {
                    if is_and {
                        parts.iter().all(|p| p[i])
                    } else {
                        parts.iter().any(|p| p[i])
                    }
                })
                .collect()
        }
        Node::Next(a) => {
            let va = eval_lasso(ar, u, v, *a);
            (0..m).map(|i| va[succ(i)]).collect()
        }
        Node::Until(a, b) => {
            let (va, vb) = (eval_lasso(ar, u, v, *a), eval_lasso(ar, u, v, *b));
            // Least fixpoint of val = b ∨ (a ∧ val∘succ); m rounds reach it.
            let mut val = vec![false; m];
            for _ in 0..=m {
                val = (0..m).map(|i| vb[i] || (va[i] && val[succ(i)])).collect();
            }
            val
        }
    }
}

fn label() -> impl Strategy<Value = Label> {
    (0u64..8).prop_map(Label)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1024))]

    /// Thm 1: w ⊨ φ iff w[1..] ⊨ prog(w[0], φ), on every finite trace.
    #[test]
    fn progression_preserves_finite_trace_semantics(f in formula(), w in prop::collection::vec(label(), 1..8)) {
        let mut ar = arena();
        let id = parse(&mut ar, &text(&f)).unwrap();
        let before = eval_fin(&w, 0, &f);
        let after = ar.prog(w[0], id);
        prop_assert_eq!(before, eval_fin_id(&ar, &w[1..], 0, after), "{} on {:?}", print(&ar, id), w);
        // Progressing through the whole word leaves what the empty suffix must satisfy.
        let end = w.iter().fold(id, |g, &l| ar.prog(l, g));
        prop_assert_eq!(before, eval_fin_id(&ar, &[], 0, end));
    }

    /// The normal form means what was written, on finite and on infinite words.
    #[test]
    fn the_normal_form_is_equivalent_to_the_input(
        f in formula(),
        w in prop::collection::vec(label(), 0..7),
        u in prop::collection::vec(label(), 0..4),
        v in prop::collection::vec(label(), 1..4),
    ) {
        let mut ar = arena();
        let id = parse(&mut ar, &text(&f)).unwrap();
        prop_assert_eq!(eval_fin(&w, 0, &f), eval_fin_id(&ar, &w, 0, id));
        let lasso: Vec<Label> = u.iter().chain(&v).copied().collect();
        let reference = lasso_reference(&u, &v, &f);
        prop_assert_eq!(reference, eval_lasso(&ar, &u, &v, id)[0], "{} on {:?}", text(&f), lasso);
    }

    /// Printing then parsing gives back the same id, in the same arena and
    /// (as the same printed text) in a fresh one.
    #[test]
    fn print_then_parse_is_the_identity(f in formula()) {
        let mut ar = arena();
        let id = parse(&mut ar, &text(&f)).unwrap();
        let shown = print(&ar, id);
        prop_assert_eq!(parse(&mut ar, &shown).unwrap(), id, "{}", shown);
        let mut fresh = Arena::new();
        let again = parse(&mut fresh, &shown).unwrap();
        prop_assert_eq!(print(&fresh, again), shown);
    }

    /// The normal form does not depend on the order formulas were written or
    /// interned in: `f | g` and `g | f` (and `&`) print the same in fresh
    /// arenas, whichever was parsed first.
    #[test]
    fn the_normal_form_is_independent_of_operand_order(f in formula(), g in formula()) {
        for op in ["|", "&"] {
            let mut one = arena();
            let mut two = arena();
            let _ = parse(&mut two, &text(&g));
            let a = parse(&mut one, &format!("({}) {op} ({})", text(&f), text(&g))).unwrap();
            let b = parse(&mut two, &format!("({}) {op} ({})", text(&g), text(&f))).unwrap();
            prop_assert_eq!(print(&one, a), print(&two, b));
        }
    }

    /// Canonicalising a canonical formula changes nothing.
    #[test]
    fn canonicalisation_is_idempotent(f in formula()) {
        let mut ar = arena();
        let id = parse(&mut ar, &text(&f)).unwrap();
        let mut copy = ar.clone();
        prop_assert_eq!(ar.rebuild_into(id, &mut copy).unwrap(), id);
        let mut fresh = Arena::new();
        let moved = ar.rebuild_into(id, &mut fresh).unwrap();
        let back = fresh.rebuild_into(moved, &mut ar).unwrap();
        prop_assert_eq!(back, id);
    }

    /// Formulas merged into one sub-task accept the same infinite words, the
    /// `true` class accepts every word, the `false` class none, and the table
    /// agrees with progression.
    #[test]
    fn merged_subtasks_are_equivalent(
        fs in prop::collection::vec(formula(), 1..4),
        singletons in any::<bool>(),
        words in prop::collection::vec(
            (prop::collection::vec(0usize..8, 0..4), prop::collection::vec(0usize..8, 1..4)), 24),
    ) {
        let mut ar = arena();
        let ids: Vec<_> = fs.iter().map(|f| parse(&mut ar, &text(f)).unwrap()).collect();
        let props: Vec<_> = ar.props().collect();
        let alphabet = if singletons { Alphabet::singletons(props) } else { Alphabet::powerset(props).unwrap() };
        let st = Subtasks::build(&mut ar, &ids, &alphabet, 10_000).unwrap();
        let pick = |i: usize| alphabet.label(ltl::LabelId((i % alphabet.len()) as u16));
        for class in (0..st.num_classes() as u32).map(ltl::SubtaskId) {
            let members = st.members(class);
            for (u, v) in &words {
                let (u, v): (Vec<Label>, Vec<Label>) = (u.iter().map(|&i| pick(i)).collect(), v.iter().map(|&i| pick(i)).collect());
                let verdicts: Vec<bool> = members.iter().map(|&m| eval_lasso(&ar, &u, &v, m)[0]).collect();
                if class == ltl::SubtaskId::TRUE {
                    prop_assert!(verdicts.iter().all(|&b| b));
                } else if class == ltl::SubtaskId::FALSE {
                    prop_assert!(verdicts.iter().all(|&b| !b));
                } else {
                    prop_assert!(verdicts.windows(2).all(|p| p[0] == p[1]),
                        "class {:?} members {:?} disagree", class,
                        members.iter().map(|&m| print(&ar, m)).collect::<Vec<_>>());
                }
            }
            for &m in &members {
                for (l, label) in alphabet.iter() {
                    let next = ar.prog(label, m);
                    prop_assert_eq!(st.class_of(next), Some(st.step(class, l)));
                }
            }
        }
    }
}

/// The lasso semantics over the generated tree itself, before parsing.
fn lasso_reference(u: &[Label], v: &[Label], f: &F) -> bool {
    let word: Vec<Label> = u.iter().chain(v).copied().collect();
    let m = word.len();
    let succ = |i: usize| if i + 1 < m { i + 1 } else { u.len() };
    fn go(f: &F, word: &[Label], succ: &dyn Fn(usize) -> usize) -> Vec<bool> {
        let m = word.len();
        match f {
            F::True => vec![true; m],
            F::False => vec![false; m],
            F::P(p) => word.iter().map(|l| l.0 >> p & 1 == 1).collect(),
            F::NotP(p) => word.iter().map(|l| l.0 >> p & 1 == 0).collect(),
            F::And(a, b) | F::Or(a, b) => {
                let (va, vb) = (go(a, word, succ), go(b, word, succ));
                let is_and = matches!(f, F::And(..));
                (0..m)
                    .map(|i| {
                        if is_and {
                            va[i] && vb[i]
                        } else {
                            va[i] || vb[i]
                        }
                    })
                    .collect()
            }
            F::X(a) => {
                let va = go(a, word, succ);
                (0..m).map(|i| va[succ(i)]).collect()
            }
            F::U(a, b) => {
                let (va, vb) = (go(a, word, succ), go(b, word, succ));
                let mut val = vec![false; m];
                for _ in 0..=m {
                    val = (0..m).map(|i| vb[i] || (va[i] && val[succ(i)])).collect();
                }
                val
            }
            F::Ev(a) => go(
                &F::U(Box::new(F::True), Box::new(a.as_ref().clone())),
                word,
                succ,
            ),
        }
    }
    go(f, &word, &succ)[0]
}

#[test]
fn the_generators_label_bits_are_the_arenas_prop_ids() {
    let ar = arena();
    for (i, name) in PROPS.iter().enumerate() {
        assert_eq!(ar.find_prop(name).map(|p| p.index()), Some(i));
    }
}
