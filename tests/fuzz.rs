//! The parsers' fuzz corpus replayed, and a short fuzz run (the long one is
//! `cargo bench --bench fuzz`, a million cases a target): no input panics,
//! hangs, or reports an error outside itself.

mod fuzzing;

use proptest::test_runner::{Config, TestCaseError, TestRunner};

use fuzzing::{MAPS, TASKS, Target};

fn corpus(t: &Target) {
    let (n, kinds) = fuzzing::replay_corpus(t).unwrap_or_else(|e| panic!("{e}"));
    // The corpus holds what earlier runs found, many kinds of error each.
    assert!(n >= 10, "{}: only {n} corpus files", t.name);
    let distinct: std::collections::BTreeSet<_> = kinds.iter().collect();
    assert!(distinct.len() >= 10, "{}: {distinct:?}", t.name);
}

fn short_run(t: &Target) {
    let mut runner = TestRunner::new(Config {
        cases: 3_000,
        failure_persistence: None,
        ..Config::default()
    });
    runner
        .run(&fuzzing::inputs(t), |bytes| {
            (t.check)(&bytes).map(|_| ()).map_err(TestCaseError::fail)
        })
        .unwrap_or_else(|e| panic!("{}: {e}", t.name));
}

#[test]
fn the_task_corpus_passes() {
    corpus(&TASKS);
}

#[test]
fn the_map_corpus_passes() {
    corpus(&MAPS);
}

#[test]
fn generated_task_files_pass() {
    short_run(&TASKS);
}

#[test]
fn generated_maps_pass() {
    short_run(&MAPS);
}

/// Every corpus file through the binary, as a user would give it:
/// `mqmt check` accepts it (exit 0) or refuses it (exit 2) with a message
/// naming the file and, for a syntax error, the line and column; it
/// never panics.
#[test]
fn mqmt_check_refuses_every_bad_corpus_file_with_its_position() {
    let exe = env!("CARGO_BIN_EXE_mqmt");
    let home = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tasks/home-sequential-train.ltl"
    );
    let (mut refused, mut positioned) = (0, 0);
    for t in [&TASKS, &MAPS] {
        let mut files: Vec<_> = std::fs::read_dir(fuzzing::corpus_dir(t))
            .expect("the corpus")
            .flatten()
            .map(|e| e.path())
            .collect();
        files.sort();
        for path in files {
            let p = path.display().to_string();
            let args: Vec<&str> = if t.name == "tasks" {
                vec!["check", "--tasks", &p]
            } else {
                vec!["check", "--tasks", home, "--map", &p]
            };
            let out = std::process::Command::new(exe)
                .args(&args)
                .output()
                .expect("mqmt runs");
            let err = String::from_utf8_lossy(&out.stderr);
            match out.status.code() {
                Some(0) => {}
                Some(2) => {
                    refused += 1;
                    let line = err.lines().next().unwrap_or("");
                    assert!(line.starts_with("error: "), "{p}: {err}");
                    // `error: FILE:LINE:COL: ...`, FILE the corpus file or,
                    // for a map that lacks a task's proposition, the tasks.
                    let rest = line
                        .strip_prefix("error: ")
                        .and_then(|r| r.strip_prefix(&p).or_else(|| r.strip_prefix(home)));
                    let rest = rest.unwrap_or_else(|| panic!("{p}: names no file: {line}"));
                    let mut parts = rest.splitn(4, ':');
                    let (_, l, c) = (parts.next(), parts.next(), parts.next());
                    if l.and_then(|l| l.parse::<usize>().ok()).is_some()
                        && c.and_then(|c| c.parse::<usize>().ok()).is_some()
                    {
                        positioned += 1;
                    }
                }
                other => panic!("{p}: exit {other:?}: {err}"),
            }
        }
    }
    assert!(refused >= 20, "only {refused} refused");
    // All but errors about a whole file (too many propositions, and the
    // like) carry a line and column.
    assert!(positioned * 10 >= refused * 9, "{positioned} of {refused}");
}
