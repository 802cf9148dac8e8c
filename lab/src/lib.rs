//! mqmt's studies and reports: the paper's comparisons of every algorithm
//! on one footing ([`experiment`]), LPOPL's benchmark protocol
//! ([`lpopl`]), the report, curves and table of a run ([`report`]),
//! pictures of maps and paths ([`render`]), the benchmark of every hot
//! path ([`bench`](mod@bench)), a service job's tests, results and report on its
//! user's machine ([`remote`]), and the paper's home world, embedded
//! ([`home`]).
//!
//! The binary's `experiment`, `lpopl`, `bench` and `render` commands, and
//! the reports of `train` and `adapt`, are these functions behind flags.

pub mod bench;
pub mod ceiling;
pub mod experiment;
pub mod home;
pub mod homes;
pub mod lpopl;
pub mod remote;
pub mod render;
pub mod report;
