//! Co-safe LTL for mqmt: the formal-methods core, with no ML and no network.
//!
//! - [`Arena`] interns formulas ([`FormulaId`]) in negation normal form, so
//!   equal formulas are one id; [`Arena::prog`] is progression (Def. 1 of
//!   the MQMT paper) with the correct until rule.
//! - [`parse`] and [`print`](fn@print) read and write the formula syntax;
//!   [`TaskSet`] reads task files (`name: formula` per line) with errors
//!   that name file, line and column.
//! - [`Subtasks`] is the extended set Φ̃: the tasks closed under
//!   progression over an [`Alphabet`], equivalent formulas merged, and a
//!   flat (sub-task, label) → sub-task table, so a step costs one lookup.
//! - [`Shaping`] is Alg. 1's value iteration and eq. 2's shaped reward.
//!
//! ```
//! use ltl::{Alphabet, Arena, Shaping, Subtasks, TaskSet};
//!
//! let mut arena = Arena::new();
//! let set = TaskSet::parse(&mut arena, "tasks.ltl", "water: F(Kitchen & F(Water_Fountain & F Bedroom))\n")?;
//! let alphabet = Alphabet::singletons(arena.props().collect::<Vec<_>>());
//! let subtasks = Subtasks::build(&mut arena, &set.formulas(), &alphabet, 10_000)?;
//! assert_eq!(subtasks.count(), 3);
//! let shaping = Shaping::new(&subtasks, 0.9);
//! assert!((shaping.value(subtasks.roots()[0]) - 0.81).abs() < 1e-12);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod alphabet;
pub mod error;
pub mod formula;
pub mod shaping;
pub mod subtasks;
pub mod syntax;
pub mod tasks;

pub use alphabet::{Alphabet, LabelId};
pub use error::{Error, Pos, Result};
pub use formula::{Arena, FormulaId, Label, Node, PropId};
pub use shaping::Shaping;
pub use subtasks::{DEFAULT_MAX_FORMULAS, PROGRESSIONS_PER_FORMULA, SubtaskId, Subtasks};
pub use syntax::{is_prop_name, parse, parse_at, print, propositions};
pub use tasks::{FileErrors, Task, TaskSet};
