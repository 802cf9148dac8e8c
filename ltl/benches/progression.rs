//! Criterion benchmarks for the hot path (one table lookup per environment
//! step) and for building the extended set Φ̃ of the LPOPL suites.

#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use ltl::{Alphabet, Arena, DEFAULT_MAX_FORMULAS, LabelId, SubtaskId, Subtasks, TaskSet};

const SEQUENCE: &str = include_str!("../../data/lpopl-craft/sequence.ltl");
const INTERLEAVING: &str = include_str!("../../data/lpopl-craft/interleaving.ltl");

fn build(text: &str) -> Subtasks {
    let mut arena = Arena::new();
    let set = TaskSet::parse(&mut arena, "suite.ltl", text).unwrap();
    let alphabet = Alphabet::singletons(arena.props().collect::<Vec<_>>());
    Subtasks::build(&mut arena, &set.formulas(), &alphabet, DEFAULT_MAX_FORMULAS).unwrap()
}

/// A fixed pseudo-random label stream (xorshift), mostly the empty label as
/// on a real map.
fn labels(n: usize, alphabet: usize) -> Vec<LabelId> {
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let r = (x % 4) as usize;
            LabelId(if r == 0 {
                (x >> 8) as usize % alphabet
            } else {
                0
            } as u16)
        })
        .collect()
}

fn lookups(c: &mut Criterion) {
    let st = build(INTERLEAVING);
    let roots = st.roots().to_vec();
    let stream = labels(1 << 16, st.alphabet().len());
    let mut group = c.benchmark_group("table_lookup");
    group.throughput(Throughput::Elements(stream.len() as u64));
    group.bench_function("sequential", |b| {
        b.iter(|| {
            let mut s = roots[0];
            let mut done = 0u32;
            for &l in &stream {
                s = st.step(s, l);
                if s.is_terminal() {
                    done += 1;
                    s = roots[done as usize % roots.len()];
                }
            }
            black_box((s, done))
        })
    });
    const E: usize = 256;
    group.bench_function("batched_256", |b| {
        let mut states: Vec<SubtaskId> = (0..E).map(|i| roots[i % roots.len()]).collect();
        b.iter(|| {
            for chunk in stream.chunks_exact(E) {
                for (s, &l) in states.iter_mut().zip(chunk) {
                    *s = st.step(*s, l);
                }
            }
            black_box(&states);
        })
    });
    group.finish();
}

fn closure(c: &mut Criterion) {
    let mut group = c.benchmark_group("build_subtasks");
    group.bench_function("lpopl_sequence", |b| b.iter(|| build(black_box(SEQUENCE))));
    group.bench_function("lpopl_interleaving", |b| {
        b.iter(|| build(black_box(INTERLEAVING)))
    });
    group.finish();
}

criterion_group!(benches, lookups, closure);
criterion_main!(benches);
