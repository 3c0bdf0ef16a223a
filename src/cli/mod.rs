//! Subcommands of the `gpcr` binary.

pub mod args;
pub mod eval;
pub mod register;
