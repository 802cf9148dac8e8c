//! The extended sets of the LPOPL craft suites: LPOPL's own implementation
//! finds 27 sub-tasks for the sequence suite and 34 for the interleaving
//! suite (not counting true/false); so must we, on every alphabet a craft
//! map can produce.

use ltl::{Alphabet, Arena, DEFAULT_MAX_FORMULAS, Shaping, Subtasks, TaskSet, print};

const SEQUENCE: &str = include_str!("../../data/lpopl-craft/sequence.ltl");
const INTERLEAVING: &str = include_str!("../../data/lpopl-craft/interleaving.ltl");

fn subtasks(text: &str, powerset: bool) -> (Arena, Subtasks) {
    let mut arena = Arena::new();
    let set = TaskSet::parse(&mut arena, "suite.ltl", text).unwrap();
    let props: Vec<_> = arena.props().collect();
    let alphabet = if powerset {
        Alphabet::powerset(props).unwrap()
    } else {
        Alphabet::singletons(props)
    };
    let st = Subtasks::build(&mut arena, &set.formulas(), &alphabet, DEFAULT_MAX_FORMULAS).unwrap();
    (arena, st)
}

#[test]
fn the_sequence_suite_has_27_subtasks() {
    assert_eq!(subtasks(SEQUENCE, false).1.count(), 27);
}

#[test]
fn the_interleaving_suite_has_34_subtasks() {
    assert_eq!(subtasks(INTERLEAVING, false).1.count(), 34);
}

#[test]
fn the_counts_hold_over_the_power_set_too() {
    assert_eq!(subtasks(SEQUENCE, true).1.count(), 27);
    assert_eq!(subtasks(INTERLEAVING, true).1.count(), 34);
}

#[test]
fn every_task_is_its_own_subtask_and_values_match_the_closed_form() {
    // On a sequence of k visits, v* = γ^(k-1): one progression edge per visit.
    let (arena, st) = subtasks(SEQUENCE, false);
    let sh = Shaping::new(&st, 0.9);
    for (&root, want) in st.roots().iter().zip([2, 2, 2, 2, 3, 4, 4, 4, 4, 5]) {
        assert!(!root.is_terminal());
        let got = sh.value(root);
        assert!(
            (got - 0.9f64.powi(want - 1)).abs() < 1e-12,
            "{}: {got}",
            print(&arena, st.formula(root))
        );
    }
}
