//! The parsers' fuzz run: a million generated inputs for the task-file
//! parser and a million for the map parser (proptest, see
//! `tests/fuzzing/mod.rs` for the targets and the inputs).
//!
//!     cargo bench --bench fuzz [-- CASES]
//!
//! A failing input (a panic, an error outside the input, one over the time
//! limit) is shrunk, written to `tests/corpus/<target>/` and fails the run.
//! One input per new kind of outcome (each distinct error message) is kept
//! there too, so the corpus grows with what the run finds and
//! `tests/fuzz.rs` replays it on every test run. At the end the run prints
//! cases per second, the slowest input, and the process's peak memory.

#[path = "../tests/common/mod.rs"]
mod common;
#[path = "../tests/fuzzing/mod.rs"]
mod fuzzing;

use std::collections::BTreeSet;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use proptest::test_runner::{Config, TestCaseError, TestError, TestRunner};

use fuzzing::{MAPS, TASKS, Target};

/// A short stable name for an input's file.
fn file_name(bytes: &[u8], ext: &str) -> String {
    // FNV-1a: stable across runs and platforms.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}.{ext}")
}

fn run(t: &Target, cases: u32) -> bool {
    let dir = fuzzing::corpus_dir(t);
    std::fs::create_dir_all(&dir).expect("the corpus folder");
    let (replayed, seen) = fuzzing::replay_corpus(t).unwrap_or_else(|e| panic!("{e}"));
    let seen = Mutex::new(seen.into_iter().collect::<BTreeSet<String>>());
    let slowest = Mutex::new((Duration::ZERO, 0usize));
    let added = Mutex::new(0usize);
    let mut runner = TestRunner::new(Config {
        cases,
        failure_persistence: None,
        max_shrink_iters: 10_000,
        ..Config::default()
    });
    let start = Instant::now();
    let result = runner.run(&fuzzing::inputs(t), |bytes| {
        let at = Instant::now();
        let kind = (t.check)(&bytes).map_err(TestCaseError::fail)?;
        let took = at.elapsed();
        {
            let mut s = slowest.lock().unwrap();
            if took > s.0 {
                *s = (took, bytes.len());
            }
        }
        let mut seen = seen.lock().unwrap();
        if !seen.contains(&kind) && bytes.len() <= 4096 {
            std::fs::write(dir.join(file_name(&bytes, t.ext)), &bytes).expect("a corpus file");
            seen.insert(kind);
            *added.lock().unwrap() += 1;
        }
        Ok(())
    });
    let secs = start.elapsed().as_secs_f64();
    let (slow, slow_len) = *slowest.lock().unwrap();
    println!(
        "fuzz {}: {cases} cases in {secs:.1} s ({:.0}/s) after {replayed} corpus files; {} kinds of outcome, {} new in the corpus; slowest input {:.1} ms ({slow_len} bytes); peak memory {:.0} MiB",
        t.name,
        cases as f64 / secs,
        seen.lock().unwrap().len(),
        added.lock().unwrap(),
        slow.as_secs_f64() * 1e3,
        common::proc_mib("self", "VmHWM"),
    );
    match result {
        Ok(()) => true,
        Err(TestError::Fail(why, bytes)) => {
            let path = dir.join(file_name(&bytes, t.ext));
            std::fs::write(&path, &bytes).expect("a corpus file");
            println!(
                "fuzz {}: FAILED: {why}; the input is {}",
                t.name,
                path.display()
            );
            false
        }
        Err(e) => {
            println!("fuzz {}: FAILED: {e}", t.name);
            false
        }
    }
}

fn main() {
    // `cargo bench` passes `--bench`; a number is the cases per target.
    let cases = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    // A panic is a failure that proptest reports; keep its message short.
    std::panic::set_hook(Box::new(|_| {}));
    let ok = [&TASKS, &MAPS].into_iter().all(|t| run(t, cases));
    let _ = std::panic::take_hook();
    if !ok {
        std::process::exit(1);
    }
}
