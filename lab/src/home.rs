//! The paper's home world, embedded, so that `mqmt train` and the studies
//! need no files: the 21×21 training home, the 25×25 home the default job
//! adapts on, and the sequential and interleaving suites' training and
//! unseen tasks.

/// The training home (21×21).
pub const HOME_21: &str = include_str!("../../maps/home-21.map");
/// The larger home (25×25), where the default job adapts.
pub const HOME_25: &str = include_str!("../../maps/home-25.map");
/// The sequential suite's training tasks.
pub const SEQUENTIAL_TRAIN: &str = include_str!("../../tasks/home-sequential-train.ltl");
/// The sequential suite's unseen tasks.
pub const SEQUENTIAL_UNSEEN: &str = include_str!("../../tasks/home-sequential-unseen.ltl");
/// The interleaving suite's training tasks.
pub const INTERLEAVING_TRAIN: &str = include_str!("../../tasks/home-interleaving-train.ltl");
/// The interleaving suite's unseen tasks.
pub const INTERLEAVING_UNSEEN: &str = include_str!("../../tasks/home-interleaving-unseen.ltl");
