//! Subcommands of the `gpcr` binary.

pub mod args;
pub mod eval;
pub mod generate;
pub mod models;
pub mod register;
