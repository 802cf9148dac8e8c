//! The `mqmt` application library: what the binary's subcommands share
//! beyond the domain crates ([`ltl`], [`actor`]), such as pictures.

pub mod adapt;
pub mod experiment;
pub mod lpopl;
pub mod render;
pub mod report;
pub mod train;
