//! `gpcr serve`: the HTTP inference server on the embedded default configuration.

use clap::Args;
use gpcr::config::{FlagOverrides, LogFormat, Role, Settings};
use gpcr::error::{Error, ErrorCode, Result};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// TOML configuration file (see config/default.toml for every setting).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Address and port to listen on (overrides the configuration).
    #[arg(long)]
    pub bind: Option<String>,
    /// What this replica does: all (accept and run), api (accept and answer, no models) or
    /// worker (run jobs from the shared queue); api and worker need store.backend = "redis".
    #[arg(long)]
    pub role: Option<Role>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

pub fn run(a: ServeArgs) -> Result<i32> {
    let settings = Settings::load(
        a.config.as_deref(),
        std::env::vars(),
        &FlagOverrides { bind: a.bind.clone(), role: a.role },
    )?;
    if a.print_config {
        // The bearer token is a secret: shown masked.
        println!("{}", toml::to_string_pretty(&settings.printable()).unwrap_or_default());
        return Ok(0);
    }
    init_logging(settings.server.log_format);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("gpcr-http")
        .build()
        .map_err(|e| Error::new(ErrorCode::Internal, format!("cannot start the async runtime: {e}")))?;
    rt.block_on(gpcr::server::serve(settings))?;
    Ok(0)
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("GPCR_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,tower_http=info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    // A second initialisation (tests) keeps the first subscriber.
    let _ = if format == LogFormat::Json { builder.json().try_init() } else { builder.try_init() };
}
