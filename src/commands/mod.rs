//! The subcommands, and what they share: reading inputs with errors that
//! name file and position.

pub mod actor;
pub mod adapt;
pub mod bench;
pub mod check;
pub mod client;
pub mod diagnose;
pub mod eval;
pub mod experiment;
pub mod grpc;
pub mod homes;
pub mod learner;
pub mod local;
pub mod lpopl;
pub mod map;
pub mod optimal;
pub mod render;
pub mod replay;
pub mod serve;
pub mod subtasks;
pub mod train;
pub mod worker;

use std::fmt;

use ::world::GridMap;
use ltl::{Alphabet, Arena, Label, TaskSet};

/// A command's failure: bad input (exit 2) or anything else (exit 1).
#[derive(Debug)]
pub enum CliError {
    /// The user's input is wrong; the message names file and position.
    Input(String),
    /// Something else went wrong.
    Other(anyhow::Error),
    /// A role whose spawner was gone before it started (exit 3).
    Orphaned,
}

impl CliError {
    pub fn exit_code(&self) -> u8 {
        match self {
            CliError::Input(_) => 2,
            CliError::Other(_) => 1,
            CliError::Orphaned => 3,
        }
    }
}

impl fmt::Display for CliError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CliError::Input(msg) => write!(f, "error: {msg}"),
            CliError::Other(e) => write!(f, "error: {e:#}"),
            CliError::Orphaned => write!(f, "error: the process that started this one is gone"),
        }
    }
}

impl From<anyhow::Error> for CliError {
    fn from(e: anyhow::Error) -> Self {
        CliError::Other(e)
    }
}

/// The transport's errors are the user's: an address, a file or a token
/// they gave.
impl From<mqmt_proto::transport::Error> for CliError {
    fn from(e: mqmt_proto::transport::Error) -> Self {
        CliError::Input(e.to_string())
    }
}

/// A job's log could not be written where the user asked: exit 2.
impl From<lab::remote::LogError> for CliError {
    fn from(e: lab::remote::LogError) -> Self {
        CliError::Input(e.to_string())
    }
}

/// Failures inside the libraries that are not the user's input: exit 1.
macro_rules! other_errors {
    ($($t:ty),*) => {$(
        impl From<$t> for CliError {
            fn from(e: $t) -> Self {
                CliError::Other(e.into())
            }
        }
    )*};
}
other_errors!(
    candle_core::Error,
    ::learner::Error,
    ::learner::WriteError,
    ::job::SetupError
);

pub type CliResult = Result<(), CliError>;

/// The progress bar of a run of `steps` environment steps (drawn only on
/// a terminal).
pub fn step_bar(steps: u64) -> Result<indicatif::ProgressBar, CliError> {
    let bar = indicatif::ProgressBar::new(steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} steps  {msg}",
        )
        .map_err(anyhow::Error::from)?
        .progress_chars("=> "),
    );
    Ok(bar)
}

/// The last `width` of `values` (each in [0, 1]) as a line of block
/// characters, low `▁` to high `█`: the greedy tests so far at a glance.
pub fn sparkline(values: &[f64], width: usize) -> String {
    const BLOCKS: [char; 8] = ['▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'];
    let start = values.len().saturating_sub(width);
    values[start..]
        .iter()
        .map(|v| {
            let v = if v.is_finite() {
                v.clamp(0.0, 1.0)
            } else {
                0.0
            };
            BLOCKS[((v * 7.0).round() as usize).min(7)]
        })
        .collect()
}

/// Each task's latest normalised reward, `name score` pairs on one line.
pub fn task_scores<'a>(tasks: impl IntoIterator<Item = (&'a str, f64)>) -> String {
    tasks
        .into_iter()
        .map(|(name, v)| format!("{name} {v:.2}"))
        .collect::<Vec<_>>()
        .join("  ")
}

/// A line of text under a progress bar (a bar with no bar, only its
/// message).
pub fn text_line(bars: &indicatif::MultiProgress) -> Result<indicatif::ProgressBar, CliError> {
    let line = bars.add(indicatif::ProgressBar::new(0));
    line.set_style(
        indicatif::ProgressStyle::with_template("{wide_msg}").map_err(anyhow::Error::from)?,
    );
    Ok(line)
}

/// Writes a command's output. A reader that went away (`| head`) is not an
/// error and must not be a panic, as `println!` would make it.
pub fn emit(text: &str) -> CliResult {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(CliError::Other(
            anyhow::Error::new(e).context("writing to standard output"),
        )),
        _ => Ok(()),
    }
}

fn read(path: &str) -> Result<Vec<u8>, CliError> {
    std::fs::read(path).map_err(|e| CliError::Input(format!("{path}: cannot read: {e}")))
}

/// Writes a report as pretty JSON.
pub fn emit_json(report: &impl serde::Serialize) -> CliResult {
    let text = serde_json::to_string_pretty(report).map_err(anyhow::Error::from)?;
    emit(&format!("{text}\n"))
}

/// The width of a name column: the longest name, at least `min`.
pub fn name_width<'a>(names: impl Iterator<Item = &'a str>, min: usize) -> usize {
    names.map(str::len).max().unwrap_or(0).max(min)
}

/// Refuses a test-episode cap of 0 or past [`MAX_TEST_STEPS`](::job::MAX_TEST_STEPS).
pub fn check_max_steps(max_steps: u32) -> CliResult {
    if max_steps == 0 || max_steps > ::job::MAX_TEST_STEPS {
        return Err(CliError::Input(format!(
            "--max-steps {max_steps}: must lie in 1..={}",
            ::job::MAX_TEST_STEPS
        )));
    }
    Ok(())
}

/// Refuses a discount outside (0, 1).
pub fn check_gamma(gamma: f64) -> CliResult {
    if gamma > 0.0 && gamma < 1.0 {
        Ok(())
    } else {
        Err(CliError::Input(format!(
            "--gamma {gamma}: the discount must lie strictly between 0 and 1"
        )))
    }
}

/// Reads a task file into `arena`; every error is listed.
pub fn load_tasks(arena: &mut Arena, path: &str) -> Result<TaskSet, CliError> {
    let bytes = read(path)?;
    TaskSet::parse_bytes(arena, path, &bytes).map_err(|e| {
        let lines: Vec<String> = e.errors.iter().map(|e| e.to_string()).collect();
        CliError::Input(lines.join("\nerror: "))
    })
}

/// Reads a map file.
pub fn load_map(path: &str) -> Result<GridMap, CliError> {
    let bytes = read(path)?;
    GridMap::parse_bytes(path, &bytes).map_err(|e| CliError::Input(e.to_string()))
}

/// A task file, optionally on a map: what `check` and `subtasks` read.
#[derive(clap::Args)]
pub struct TaskArgs {
    /// The task file: one `name: formula` per line.
    #[arg(long)]
    pub tasks: String,
    /// A map: its cells' labels make the alphabet (and `check` also checks
    /// that every proposition appears on it and every task can be finished).
    #[arg(long)]
    pub map: Option<String>,
    /// The labels a step can carry, when no map is given.
    #[arg(long, value_enum, default_value_t)]
    pub alphabet: AlphabetKind,
}

/// A task file read with its map, alphabet and extended sub-task set.
pub struct Loaded {
    pub arena: Arena,
    pub set: TaskSet,
    pub map: Option<GridMap>,
    pub alphabet: Alphabet,
    pub subtasks: ltl::Subtasks,
}

impl TaskArgs {
    /// Reads the files and builds the sub-task set, with errors for the user.
    pub fn load(&self) -> Result<Loaded, CliError> {
        let mut arena = Arena::new();
        let set = load_tasks(&mut arena, &self.tasks)?;
        let map = self.map.as_deref().map(load_map).transpose()?;
        let alphabet = alphabet(
            &mut arena,
            self.map.as_deref().zip(map.as_ref()),
            self.alphabet,
        )?;
        let subtasks = ltl::Subtasks::build(
            &mut arena,
            &set.formulas(),
            &alphabet,
            ltl::DEFAULT_MAX_FORMULAS,
        )
        .map_err(|e| CliError::Input(format!("{}: {e}", self.tasks)))?;
        Ok(Loaded {
            arena,
            set,
            map,
            alphabet,
            subtasks,
        })
    }
}

/// Which labels a step can carry when no map says.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum AlphabetKind {
    /// At most one proposition per step, as on a grid map (the default).
    #[default]
    Singletons,
    /// Any set of propositions at once (2^Π labels).
    Powerset,
}

/// The alphabet: the labels the map's cells carry, or one of the generic
/// alphabets over every proposition the arena holds.
pub fn alphabet(
    arena: &mut Arena,
    map: Option<(&str, &GridMap)>,
    kind: AlphabetKind,
) -> Result<Alphabet, CliError> {
    let alphabet = match map {
        Some((path, map)) => {
            let mut labels = Vec::new();
            for label in map.labels() {
                labels.push(match label {
                    None => Label::EMPTY,
                    Some(p) => Label::single(
                        arena
                            .intern_prop(p)
                            .map_err(|e| CliError::Input(format!("{path}: {e}")))?,
                    ),
                });
            }
            Alphabet::from_labels(labels)
        }
        None => {
            let props: Vec<_> = arena.props().collect();
            match kind {
                AlphabetKind::Singletons => Ok(Alphabet::singletons(props)),
                AlphabetKind::Powerset => Alphabet::powerset(props),
            }
        }
    };
    alphabet.map_err(|e| CliError::Input(e.to_string()))
}

#[cfg(test)]
mod sparkline_tests {
    use super::*;

    #[test]
    fn a_sparkline_shows_the_last_tests_low_to_high() {
        assert_eq!(sparkline(&[0.0, 0.5, 1.0], 10), "▁▅█");
        assert_eq!(sparkline(&[0.0, 0.0, 1.0, 1.0], 2), "██");
        assert_eq!(sparkline(&[f64::NAN, 2.0, -1.0], 3), "▁█▁");
        assert_eq!(sparkline(&[], 5), "");
        assert_eq!(
            task_scores([("water", 1.0), ("care", 0.456)]),
            "water 1.00  care 0.46"
        );
    }
}
