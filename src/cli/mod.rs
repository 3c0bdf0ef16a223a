//! Subcommands of the `gpcr` binary.

pub mod args;
pub mod bench_features;
pub mod bench_finetune;
pub mod bench_generation;
pub mod bench_machine;
pub mod bench_parity;
pub mod bench_pipeline;
pub mod eval;
pub mod finetune;
pub mod fusion_args;
pub mod generate;
pub mod generation_args;
pub mod healthcheck;
pub mod heap;
pub mod models;
pub mod register;
pub mod result_line;
pub mod sample;
pub mod serve;
pub mod submit;
pub mod weight_flags;
