//! Task files: one task per line, `name: formula`.
//!
//! A bare formula gets the name `t<index>` (0-based among the tasks); a
//! line whose first non-blank character is `#` is a comment, and so is
//! anything after a `#` on a task line.
//!
//! `TaskSet::parse` is one pass over the lines (about 90 lines) that
//! gathers every error of the file, each with its position, before it
//! gives up.

use std::collections::HashMap;

use crate::error::{Error, Pos, Result};
use crate::formula::{Arena, FormulaId};
use crate::syntax;

/// How many errors one file reports before it stops listing them.
pub const MAX_REPORTED_ERRORS: usize = 20;
/// The most tasks one file may hold.
pub const MAX_TASKS: usize = 10_000;

/// One named task.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    /// Its name, unique in its set.
    pub name: String,
    /// The formula, in the set's arena.
    pub formula: FormulaId,
    /// The 1-based line it was read from (0 when built in code).
    pub line: usize,
    /// The formula's text as written.
    pub source: String,
    /// How many characters of its line come before `source`.
    pub offset: usize,
}

impl Task {
    /// Where, in its file, the formula names each proposition first.
    pub fn proposition_positions(&self) -> Vec<(String, Pos)> {
        let origin = Pos {
            line: self.line,
            col: self.offset + 1,
        };
        syntax::propositions(&self.source, origin).unwrap_or_default()
    }
}

/// An ordered set of named tasks over one arena.
#[derive(Clone, Debug, Default)]
pub struct TaskSet {
    /// The tasks in file order.
    pub tasks: Vec<Task>,
}

/// Every error found in one file, in order (at most
/// [`MAX_REPORTED_ERRORS`] of them).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}", .errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("\n"))]
pub struct FileErrors {
    /// The errors, each naming file, line and column.
    pub errors: Vec<Error>,
}

impl From<Error> for FileErrors {
    fn from(e: Error) -> Self {
        FileErrors { errors: vec![e] }
    }
}

fn is_task_name(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

impl TaskSet {
    /// Reads a task file's bytes. `file` names it in errors.
    pub fn parse_bytes(
        arena: &mut Arena,
        file: &str,
        bytes: &[u8],
    ) -> std::result::Result<TaskSet, FileErrors> {
        // A byte-order mark is not part of the first task's name.
        let bytes = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(bytes);
        let text = std::str::from_utf8(bytes).map_err(|e| {
            let good = &bytes[..e.valid_up_to()];
            let line = 1 + good.iter().filter(|&&b| b == b'\n').count();
            let line_start = good.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
            let col = 1 + String::from_utf8_lossy(&good[line_start..]).chars().count();
            Error::syntax(Pos { line, col }, "not UTF-8 text").in_file(file, 1)
        })?;
        if let Some(at) = text.find('\0') {
            let before = &text[..at];
            let line = 1 + before.matches('\n').count();
            let col = 1 + before.rsplit('\n').next().unwrap_or("").chars().count();
            return Err(Error::syntax(
                Pos { line, col },
                "binary data (a NUL byte) in a task file",
            )
            .in_file(file, 1)
            .into());
        }
        Self::parse(arena, file, text)
    }

    /// Reads a task file's text. `file` names it in errors.
    pub fn parse(
        arena: &mut Arena,
        file: &str,
        text: &str,
    ) -> std::result::Result<TaskSet, FileErrors> {
        let mut set = TaskSet::default();
        let mut errors = Vec::new();
        let mut names: HashMap<String, usize> = HashMap::new();
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            if errors.len() >= MAX_REPORTED_ERRORS {
                break;
            }
            let body = raw.split('#').next().unwrap_or("");
            if body.trim().is_empty() {
                continue;
            }
            if set.tasks.len() >= MAX_TASKS {
                errors.push(
                    Error::syntax(Pos { line, col: 1 }, format!("more than {MAX_TASKS} tasks"))
                        .in_file(file, 1),
                );
                break;
            }
            let (name, formula_text, offset) = match body.find(':') {
                Some(at) => {
                    let name_part = &body[..at];
                    let name = name_part.trim();
                    let col = 1 + name_part.chars().take_while(|c| c.is_whitespace()).count();
                    if !is_task_name(name) {
                        errors.push(
                            Error::syntax(
                                Pos { line, col },
                                format!("bad task name '{name}': use letters, digits, '_', '-' or '.', starting with a letter"),
                            )
                            .in_file(file, 1),
                        );
                        continue;
                    }
                    (
                        name.to_string(),
                        &body[at + 1..],
                        body[..at + 1].chars().count(),
                    )
                }
                None => (format!("t{}", set.tasks.len()), body, 0),
            };
            if let Some(first) = names.get(&name) {
                errors.push(
                    Error::syntax(
                        Pos { line, col: 1 },
                        format!("task '{name}' is already defined on line {first}"),
                    )
                    .in_file(file, 1),
                );
                continue;
            }
            let origin = Pos {
                line,
                col: offset + 1,
            };
            match syntax::parse_at(arena, formula_text, origin) {
                Ok(formula) => {
                    names.insert(name.clone(), line);
                    set.tasks.push(Task {
                        name,
                        formula,
                        line,
                        source: formula_text.to_string(),
                        offset,
                    });
                }
                Err(e) => errors.push(e.in_file(file, 1)),
            }
        }
        if errors.is_empty() && set.tasks.is_empty() {
            errors.push(
                Error::syntax(Pos { line: 1, col: 1 }, "no tasks: the file has no formula")
                    .in_file(file, 1),
            );
        }
        if errors.is_empty() {
            Ok(set)
        } else {
            Err(FileErrors { errors })
        }
    }

    /// The task formulas, in order.
    pub fn formulas(&self) -> Vec<FormulaId> {
        self.tasks.iter().map(|t| t.formula).collect()
    }

    /// A task by name.
    pub fn get(&self, name: &str) -> Option<&Task> {
        self.tasks.iter().find(|t| t.name == name)
    }

    /// How many tasks there are.
    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    /// Whether there are none (never true for a parsed set).
    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }
}

/// Reads one formula given as a string (say, over gRPC), with errors at
/// line 1 and a column.
pub fn parse_formula(arena: &mut Arena, text: &str) -> Result<FormulaId> {
    syntax::parse(arena, text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn errs(text: &[u8]) -> Vec<String> {
        let mut ar = Arena::new();
        TaskSet::parse_bytes(&mut ar, "t.ltl", text)
            .unwrap_err()
            .errors
            .iter()
            .map(|e| e.to_string())
            .collect()
    }

    #[test]
    fn names_comments_and_bare_formulas() {
        let mut ar = Arena::new();
        let text = "# a comment\n\nwater: F(a & F b)  # trailing\nF c\n  F d\n";
        let set = TaskSet::parse(&mut ar, "t.ltl", text).unwrap();
        let names: Vec<_> = set.tasks.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["water", "t1", "t2"]);
        assert_eq!(set.tasks[0].line, 3);
        assert_eq!(syntax::print(&ar, set.tasks[0].formula), "F(a & F b)");
    }

    #[test]
    fn errors_name_file_line_and_column() {
        assert_eq!(
            errs(b"ok: F a\nbad: F(a & G b)\n"),
            ["t.ltl:2:12: 'G' is not co-safe: a task must be finishable"]
        );
        assert_eq!(
            errs(b"F a\n\n  F (b\n"),
            ["t.ltl:3:7: expected ')' to close the '(' at column 5, found end of formula"]
        );
        assert_eq!(
            errs(b"x: F a\nx: F b\n"),
            ["t.ltl:2:1: task 'x' is already defined on line 1"]
        );
        assert_eq!(
            errs(b"water: F (a & F b"),
            ["t.ltl:1:18: expected ')' to close the '(' at column 10, found end of formula"]
        );
        assert_eq!(
            errs(b"  9x: F a\n")[0],
            "t.ltl:1:3: bad task name '9x': use letters, digits, '_', '-' or '.', starting with a letter"
        );
    }

    #[test]
    fn a_byte_order_mark_is_skipped() {
        let mut ar = Arena::new();
        let set =
            TaskSet::parse_bytes(&mut ar, "t.ltl", "\u{feff}water: F a\n".as_bytes()).unwrap();
        assert_eq!(set.tasks[0].name, "water");
    }

    #[test]
    fn every_bad_line_is_reported() {
        assert_eq!(errs(b"F (\nF a\n!F b\n").len(), 2);
    }

    #[test]
    fn empty_and_binary_files_are_errors() {
        assert_eq!(errs(b""), ["t.ltl:1:1: no tasks: the file has no formula"]);
        assert_eq!(
            errs(b"# only a comment\n"),
            ["t.ltl:1:1: no tasks: the file has no formula"]
        );
        assert_eq!(errs(b"F a\nF \xff\xfe"), ["t.ltl:2:3: not UTF-8 text"]);
        assert_eq!(
            errs(b"F a\0\x01"),
            ["t.ltl:1:4: binary data (a NUL byte) in a task file"]
        );
        assert_eq!(
            errs(b"F a\nb: F\0"),
            ["t.ltl:2:5: binary data (a NUL byte) in a task file"]
        );
    }
}
