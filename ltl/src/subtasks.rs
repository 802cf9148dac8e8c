//! The extended task set Φ̃ and its transition table.
//!
//! [`Subtasks::build`] closes a set of tasks under progression over an
//! [`Alphabet`], then merges formulas that accept exactly the same label
//! sequences: a formula from which every run reaches `true` is `true`, one
//! from which no run can is `false`, and the rest are split by Moore's
//! partition refinement of the progression automaton. Every semantic
//! sub-task is then one [`SubtaskId`], and a step of the LMMDP is one
//! lookup in a flat table.

use std::collections::HashMap;
use std::collections::VecDeque;

use crate::alphabet::{Alphabet, LabelId};
use crate::error::{Error, Result};
use crate::formula::{Arena, FormulaId};

/// The default limit on formulas reached while closing a task set.
pub const DEFAULT_MAX_FORMULAS: usize = 20_000;
/// Progressions allowed per formula of the limit: closing stops once
/// formulas × labels passes `max_formulas` times this (a power-set
/// alphabet makes each formula cost 2^n progressions).
pub const PROGRESSIONS_PER_FORMULA: usize = 64;
/// Implication checks allowed per formula of the limit, which bounds the
/// time a pathological task set (hundreds of conjuncts) may take.
pub const WORK_PER_FORMULA: u64 = 1_000;

/// One class of equivalent formulas in a [`Subtasks`] set.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct SubtaskId(pub u32);

impl SubtaskId {
    /// The task is done.
    pub const TRUE: SubtaskId = SubtaskId(0);
    /// The task has failed.
    pub const FALSE: SubtaskId = SubtaskId(1);

    /// `true` or `false`: the episode ends here.
    #[inline]
    pub fn is_terminal(self) -> bool {
        self.0 < 2
    }

    /// The id as an index.
    #[inline]
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// The extended task set: every sub-task reachable from the tasks, one per
/// semantic class, with the progression table over an alphabet.
#[derive(Clone, Debug)]
pub struct Subtasks {
    alphabet: Alphabet,
    /// The representative (smallest) formula of each class, by id.
    reps: Vec<FormulaId>,
    /// Every formula reached, and its class.
    class_of: HashMap<FormulaId, SubtaskId>,
    /// `table[(s << shift) | l]`: the class after label `l` from class `s`.
    /// Rows are padded to a power of two so that a lookup's dependency
    /// chain is a shift, an or and a load, without a multiply.
    table: Vec<SubtaskId>,
    shift: u32,
    /// The class of each task given to `build`, in order.
    roots: Vec<SubtaskId>,
}

impl Subtasks {
    /// Closes `tasks` under progression over `alphabet` and merges
    /// equivalent formulas. Fails past `max_formulas` distinct formulas.
    pub fn build(
        arena: &mut Arena,
        tasks: &[FormulaId],
        alphabet: &Alphabet,
        max_formulas: usize,
    ) -> Result<Subtasks> {
        let n_labels = alphabet.len();
        let (states, state_of, delta) = closure(arena, tasks, alphabet, max_formulas)?;
        let n = states.len();
        let block = minimise(n, n_labels, &delta);
        let (reps, first_state, class_of_state) = classes(arena, &states, &block);
        let stride = n_labels.next_power_of_two();
        let mut table = Vec::with_capacity(reps.len() * stride);
        for (c, &s) in first_state.iter().enumerate() {
            for l in 0..stride {
                table.push(if c < 2 || l >= n_labels {
                    SubtaskId(c as u32)
                } else {
                    class_of_state[delta[s * n_labels + l]]
                });
            }
        }
        let class_of = states
            .iter()
            .zip(&class_of_state)
            .map(|(&f, &c)| (f, c))
            .collect();
        let roots = tasks.iter().map(|t| class_of_state[state_of[t]]).collect();
        Ok(Subtasks {
            alphabet: alphabet.clone(),
            reps,
            class_of,
            table,
            shift: stride.trailing_zeros(),
            roots,
        })
    }

    /// The class reached from `s` on label `l`: one table lookup.
    #[inline]
    pub fn step(&self, s: SubtaskId, l: LabelId) -> SubtaskId {
        self.table[(s.index() << self.shift) | l.index()]
    }

    /// The alphabet the table is over.
    pub fn alphabet(&self) -> &Alphabet {
        &self.alphabet
    }

    /// Classes including `true` and `false`.
    pub fn num_classes(&self) -> usize {
        self.reps.len()
    }

    /// The number of sub-tasks, not counting `true` and `false`.
    pub fn count(&self) -> usize {
        self.reps.len() - 2
    }

    /// The sub-tasks (not `true`/`false`), in discovery order.
    pub fn ids(&self) -> impl Iterator<Item = SubtaskId> + '_ {
        (2..self.reps.len() as u32).map(SubtaskId)
    }

    /// The smallest formula of a class.
    pub fn formula(&self, s: SubtaskId) -> FormulaId {
        self.reps[s.index()]
    }

    /// The class of a formula reached while building, if any.
    pub fn class_of(&self, f: FormulaId) -> Option<SubtaskId> {
        self.class_of.get(&f).copied()
    }

    /// Every formula reached while building that lies in class `s`.
    pub fn members(&self, s: SubtaskId) -> Vec<FormulaId> {
        let mut m: Vec<_> = self
            .class_of
            .iter()
            .filter(|&(_, &c)| c == s)
            .map(|(&f, _)| f)
            .collect();
        m.sort_unstable();
        m
    }

    /// The class of each task given to `build`, in order.
    pub fn roots(&self) -> &[SubtaskId] {
        &self.roots
    }
}

/// Partitions the automaton's states into language-equivalence blocks.
/// State 0 is `true` (accepting, absorbing), state 1 is `false`.
fn minimise(n: usize, n_labels: usize, delta: &[usize]) -> Vec<usize> {
    let succ = |s: usize| &delta[s * n_labels..(s + 1) * n_labels];
    // Attractor of `true`: states from which every run reaches it.
    let mut universal = vec![false; n];
    universal[0] = true;
    let mut preds: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut pending: Vec<usize> = (0..n)
        .map(|s| succ(s).iter().filter(|&&t| t != 0).count())
        .collect();
    for s in 2..n {
        for &t in succ(s) {
            preds[t].push(s);
        }
    }
    let mut stack = vec![0];
    while let Some(t) = stack.pop() {
        for &s in &preds[t] {
            if universal[s] {
                continue;
            }
            if t != 0 {
                pending[s] -= 1;
            }
            if pending[s] == 0 {
                universal[s] = true;
                stack.push(s);
            }
        }
    }
    // States that can still reach `true`.
    let mut live = vec![false; n];
    live[0] = true;
    let mut stack = vec![0];
    while let Some(t) = stack.pop() {
        for &s in &preds[t] {
            if !live[s] {
                live[s] = true;
                stack.push(s);
            }
        }
    }
    let mut block: Vec<usize> = (0..n)
        .map(|s| {
            if universal[s] {
                0
            } else if !live[s] {
                1
            } else {
                2
            }
        })
        .collect();
    let mut count = block.iter().copied().max().unwrap_or(0) + 1;
    loop {
        let mut ids: HashMap<Vec<usize>, usize> = HashMap::new();
        let next: Vec<usize> = (0..n)
            .map(|s| {
                let mut sig = Vec::with_capacity(n_labels + 1);
                sig.push(block[s]);
                if block[s] >= 2 {
                    sig.extend(succ(s).iter().map(|&t| block[t]));
                }
                let fresh = ids.len();
                *ids.entry(sig).or_insert(fresh)
            })
            .collect();
        let new_count = ids.len();
        block = next;
        if new_count == count {
            return block;
        }
        count = new_count;
    }
}

/// The syntactic closure of `tasks` under progression by every label of
/// `alphabet` (`true` and `false` are states 0 and 1, the rest in order of
/// discovery), each state's index, and the transition table (state s on
/// label l at `s · labels + l`); refused past `max_formulas` formulas or
/// the work they allow.
#[allow(clippy::type_complexity)]
fn closure(
    arena: &mut Arena,
    tasks: &[FormulaId],
    alphabet: &Alphabet,
    max_formulas: usize,
) -> Result<(Vec<FormulaId>, HashMap<FormulaId, usize>, Vec<usize>)> {
    let n_labels = alphabet.len();
    let mut states = vec![FormulaId::TRUE, FormulaId::FALSE];
    let mut state_of: HashMap<FormulaId, usize> =
        HashMap::from([(FormulaId::TRUE, 0), (FormulaId::FALSE, 1)]);
    let mut queue = VecDeque::new();
    for &t in tasks {
        if let std::collections::hash_map::Entry::Vacant(slot) = state_of.entry(t) {
            slot.insert(states.len());
            states.push(t);
            queue.push_back(t);
        }
    }
    let mut delta: Vec<usize> = vec![0; 2 * n_labels];
    delta[n_labels..].fill(1);
    let mut done = 2;
    let budget = max_formulas.saturating_mul(PROGRESSIONS_PER_FORMULA);
    let work_budget = (max_formulas as u64).saturating_mul(WORK_PER_FORMULA);
    let work_start = arena.work();
    while let Some(f) = queue.pop_front() {
        debug_assert_eq!(state_of[&f], done);
        if (done - 1).saturating_mul(n_labels) > budget {
            return Err(Error::TooManyProgressions { max: budget });
        }
        if arena.work() - work_start > work_budget {
            return Err(Error::TooComplex { max: work_budget });
        }
        for (_, label) in alphabet.iter() {
            let g = arena.prog(label, f);
            let next = match state_of.get(&g) {
                Some(&s) => s,
                None => {
                    if states.len() >= max_formulas {
                        return Err(Error::TooManyFormulas { max: max_formulas });
                    }
                    state_of.insert(g, states.len());
                    states.push(g);
                    queue.push_back(g);
                    states.len() - 1
                }
            };
            delta.push(next);
        }
        done += 1;
    }
    Ok((states, state_of, delta))
}

/// Each state's class given `block`, the minimised automaton's block of
/// every state: classes are numbered true, false, then in order of first
/// discovery; each class's representative is its smallest formula.
/// Returns the representatives, each class's first state, and each
/// state's class.
fn classes(
    arena: &Arena,
    states: &[FormulaId],
    block: &[usize],
) -> (Vec<FormulaId>, Vec<usize>, Vec<SubtaskId>) {
    let n = states.len();
    let mut class_of_block: HashMap<usize, SubtaskId> =
        HashMap::from([(block[0], SubtaskId::TRUE), (block[1], SubtaskId::FALSE)]);
    let mut reps = vec![FormulaId::TRUE, FormulaId::FALSE];
    let mut first_state = vec![0, 1];
    let mut class_of_state = Vec::with_capacity(n);
    for (s, &f) in states.iter().enumerate() {
        let next_id = SubtaskId(reps.len() as u32);
        let c = *class_of_block.entry(block[s]).or_insert(next_id);
        if c == next_id {
            reps.push(f);
            first_state.push(s);
        } else if !c.is_terminal() {
            let rep = &mut reps[c.index()];
            if (arena.size(f), f) < (arena.size(*rep), *rep) {
                *rep = f;
            }
        }
        class_of_state.push(c);
    }
    (reps, first_state, class_of_state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::syntax::{parse, print};

    fn build(tasks: &[&str]) -> (Arena, Subtasks) {
        let mut ar = Arena::new();
        let fs: Vec<_> = tasks.iter().map(|t| parse(&mut ar, t).unwrap()).collect();
        let alphabet = Alphabet::singletons(ar.props().collect::<Vec<_>>());
        let st = Subtasks::build(&mut ar, &fs, &alphabet, 1000).unwrap();
        (ar, st)
    }

    fn formulas(ar: &Arena, st: &Subtasks) -> Vec<String> {
        st.ids().map(|s| print(ar, st.formula(s))).collect()
    }

    #[test]
    fn shared_suffixes_are_one_subtask() {
        let (ar, st) = build(&["F(Baby_Room & F Charge)", "F(Bedroom & F Charge)"]);
        assert_eq!(
            formulas(&ar, &st),
            [
                "F(Baby_Room & F Charge)",
                "F(Bedroom & F Charge)",
                "F Charge"
            ]
        );
    }

    #[test]
    fn equivalent_tasks_merge() {
        let (ar, st) = build(&["F a & F b", "F(a & F b) | F(b & F a)"]);
        assert_eq!(st.roots()[0], st.roots()[1]);
        assert_eq!(formulas(&ar, &st), ["F a & F b", "F b", "F a"]);
    }

    #[test]
    fn tautologies_and_contradictions_are_terminal() {
        let (_, st) = build(&["X a | X !a", "F(a & b)"]);
        // On a one-proposition-per-step alphabet, `a & b` never holds.
        assert_eq!(st.roots(), [SubtaskId::TRUE, SubtaskId::FALSE]);
        assert_eq!(st.count(), 0);
    }

    #[test]
    fn the_table_follows_progression() {
        let (ar, st) = build(&["F(a & F b)"]);
        let t = st.roots()[0];
        let a = ar.find_prop("a").unwrap();
        let la = st.alphabet().id_of(crate::Label::single(a)).unwrap();
        let fb = st.step(t, la);
        assert_eq!(print(&ar, st.formula(fb)), "F b");
        assert_eq!(st.step(t, LabelId(0)), t);
        assert_eq!(st.step(SubtaskId::TRUE, la), SubtaskId::TRUE);
    }

    #[test]
    fn a_huge_alphabet_hits_the_progression_budget() {
        let mut ar = Arena::new();
        let names: Vec<String> = (0..15).map(|i| format!("p{i}")).collect();
        let f = parse(&mut ar, &format!("F({})", names.join(" | "))).unwrap();
        let alphabet = Alphabet::powerset(ar.props().collect::<Vec<_>>()).unwrap();
        // 32,768 labels per formula is past a budget of 100 × 64.
        let err = Subtasks::build(&mut ar, &[f], &alphabet, 100).unwrap_err();
        assert_eq!(err, Error::TooManyProgressions { max: 6_400 });
    }

    #[test]
    fn wide_distributions_neither_overflow_nor_run_away() {
        // 66 conjuncts of two disjuncts: 2^66 clauses if distributed.
        let props: Vec<String> = (0..12).map(|i| format!("p{i}")).collect();
        let pairs: Vec<String> = (0..12)
            .flat_map(|i| (i + 1..12).map(move |j| (i, j)))
            .map(|(i, j)| format!("X({} | {})", props[i], props[j]))
            .collect();
        let mut ar = Arena::new();
        let f = parse(&mut ar, &pairs.join(" & ")).unwrap();
        let alphabet = Alphabet::singletons(ar.props().collect::<Vec<_>>());
        let st = Subtasks::build(&mut ar, &[f], &alphabet, DEFAULT_MAX_FORMULAS).unwrap();
        // No single proposition satisfies every pair.
        assert_eq!(st.roots(), [SubtaskId::FALSE]);
    }

    #[test]
    fn hundreds_of_conjuncts_are_refused_as_too_complex() {
        let conjuncts: Vec<String> = (0..12)
            .flat_map(|i| {
                (0..12)
                    .filter(move |&j| j != i)
                    .map(move |j| format!("F(p{i} & F p{j})"))
            })
            .take(500)
            .collect();
        let mut ar = Arena::new();
        let f = parse(&mut ar, &conjuncts.join(" & ")).unwrap();
        let alphabet = Alphabet::singletons(ar.props().collect::<Vec<_>>());
        let err = Subtasks::build(&mut ar, &[f], &alphabet, DEFAULT_MAX_FORMULAS).unwrap_err();
        assert!(matches!(err, Error::TooComplex { .. }), "{err}");
    }

    #[test]
    fn the_formula_limit_is_an_error() {
        let mut ar = Arena::new();
        let f = parse(&mut ar, "F(a & F(b & F(c & F d)))").unwrap();
        let alphabet = Alphabet::singletons(ar.props().collect::<Vec<_>>());
        assert_eq!(
            Subtasks::build(&mut ar, &[f], &alphabet, 4).unwrap_err(),
            Error::TooManyFormulas { max: 4 }
        );
    }
}
