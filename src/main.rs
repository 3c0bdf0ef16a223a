//! The `gpcr` command line: a thin layer over the library; each subcommand lives in `cli/`.

mod cli;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "gpcr", version, about = "Generative point cloud registration: register, evaluate, serve")]
struct Cli {
    /// Worker threads for the geometry (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Register SOURCE onto TARGET and print the transform with its verdict.
    Register(Box<cli::register::RegisterArgs>),
    /// Register every pair of a benchmark folder and write results.jsonl.
    Eval(Box<cli::eval::EvalArgs>),
    /// Register a folder of pairs on a running server (resumable; results as `eval` writes them).
    Submit(Box<cli::submit::SubmitArgs>),
    /// Run the HTTP inference server (embedded default configuration; see config/default.toml).
    Serve(cli::serve::ServeArgs),
    /// Exit 0 when a local server answers /healthz (for container health checks).
    Healthcheck {
        /// URL of the health endpoint.
        #[arg(long, default_value = "http://127.0.0.1:8080/healthz")]
        url: String,
    },
    /// Generate a cross-view consistent image pair (SD 1.5 + depth ControlNet on one canvas).
    Generate(Box<cli::generate::GenerateArgs>),
    /// Fine-tune the ControlNet on your own RGB-D pairs (the paper's few-shot consistency
    /// training); checkpoints are ControlNet folders `serve` and `generate` load.
    Finetune(Box<cli::finetune::FinetuneArgs>),
    /// Tiny random models, model checks and downloads.
    Models(cli::models::ModelsArgs),
    /// Write a synthetic pair (two depth frames of a procedural room, optionally coloured, with
    /// intrinsics and ground truth) to try gpcr with.
    Sample(cli::sample::SampleArgs),
    /// Benchmarks (`bench generation`: one CFG step of SD 1.5 + ControlNet vs PyTorch).
    Bench(cli::bench_generation::BenchArgs),
}

fn main() {
    let args = Cli::parse();
    if let Some(n) = args.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new().num_threads(n.max(1)).build_global()
    {
        eprintln!("gpcr: cannot start {n} threads: {e}");
        std::process::exit(1);
    }
    let outcome = match args.command {
        Command::Register(a) => cli::register::run(*a),
        Command::Eval(a) => cli::eval::run(*a),
        Command::Submit(a) => cli::submit::run(*a),
        Command::Serve(a) => cli::serve::run(a),
        Command::Healthcheck { url } => cli::healthcheck::run(&url),
        Command::Generate(a) => cli::generate::run(*a),
        Command::Finetune(a) => cli::finetune::run(*a),
        Command::Models(a) => cli::models::run(a),
        Command::Sample(a) => cli::sample::run(a),
        Command::Bench(a) => cli::bench_generation::run(a),
    };
    match outcome {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("gpcr: error: {}", e.message);
            if !e.details.is_empty() {
                eprintln!("  details: {}", serde_json::Value::Object(e.details.clone()));
            }
            eprintln!("  code: {}", e.code.as_str());
            std::process::exit(e.code.exit_code());
        }
    }
}
