//! The crate's one error type.

use std::fmt;

/// A position in a text input: 1-based line and column (in characters).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Pos {
    /// 1-based line number.
    pub line: usize,
    /// 1-based column, counted in Unicode scalar values.
    pub col: usize,
}

impl Pos {
    /// A position on the first line.
    pub fn col(col: usize) -> Self {
        Pos { line: 1, col }
    }
}

impl fmt::Display for Pos {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.line, self.col)
    }
}

/// Everything that can go wrong in this crate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// Malformed or unsupported input text. `file` is empty for a formula
    /// that did not come from a file.
    #[error("{}{pos}: {msg}", if file.is_empty() { String::new() } else { format!("{file}:") })]
    Syntax {
        /// The file the text came from, or empty.
        file: String,
        /// Where the problem starts.
        pos: Pos,
        /// What is wrong, for a person.
        msg: String,
    },
    /// A task set with more distinct propositions than a label can hold.
    #[error("too many propositions: {count} (a task set may use at most {max})")]
    TooManyPropositions {
        /// How many were asked for.
        count: usize,
        /// The limit.
        max: usize,
    },
    /// Closing a task set under progression reached more formulas than allowed.
    #[error(
        "closing the tasks under progression reached more than {max} formulas; simplify the tasks or raise the limit"
    )]
    TooManyFormulas {
        /// The limit that was hit.
        max: usize,
    },
    /// Closing a task set needed more progressions than allowed.
    #[error(
        "closing the tasks under progression needs more than {max} progressions (formulas × labels); use fewer propositions or a smaller alphabet"
    )]
    TooManyProgressions {
        /// The limit that was hit.
        max: usize,
    },
    /// Normalising the progressed formulas took more work than allowed.
    #[error(
        "the tasks are too complex to close under progression (more than {max} implication checks); split large conjunctions into separate tasks"
    )]
    TooComplex {
        /// The limit that was hit.
        max: u64,
    },
    /// An alphabet that cannot be built.
    #[error("bad alphabet: {0}")]
    Alphabet(String),
}

impl Error {
    /// Attaches a file name (and a line offset) to a syntax error.
    pub fn in_file(self, file: &str, line: usize) -> Self {
        match self {
            Error::Syntax { pos, msg, .. } => Error::Syntax {
                file: file.to_string(),
                pos: Pos {
                    line: pos.line + line - 1,
                    col: pos.col,
                },
                msg,
            },
            other => other,
        }
    }

    pub(crate) fn syntax(pos: Pos, msg: impl Into<String>) -> Self {
        Error::Syntax {
            file: String::new(),
            pos,
            msg: msg.into(),
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
