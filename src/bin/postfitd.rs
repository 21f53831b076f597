//! `postfitd`: the postfit daemon. Owns the scanner's device thread and serves the
//! gRPC API (DESIGN §3) until SIGINT or SIGTERM.
//!
//! ```text
//! postfitd [--config FILE]                 serve
//! postfitd [--config FILE] check-config    validate the configuration and exit
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use tokio_util::sync::CancellationToken;
use tracing_subscriber::EnvFilter;

use postfit::config::{LogFormat, Settings};

#[derive(Parser)]
#[command(
    version,
    about = "The postfit daemon: postfitting control of an SPM piezo scanner, served over gRPC"
)]
struct Cli {
    /// Configuration file (TOML; every key is documented in deploy/postfitd.toml).
    /// Environment variables POSTFIT_<SECTION>__<KEY> override it.
    #[arg(long, short, value_name = "FILE")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Validate the configuration (file + environment) and exit.
    CheckConfig,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let settings = match Settings::load(cli.config.as_deref()) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("postfitd: configuration: {e}");
            return ExitCode::from(2);
        }
    };
    if let Some(Command::CheckConfig) = cli.command {
        println!(
            "configuration OK: listen {}, clock {:?}, data_dir {}",
            settings.listen,
            settings.raw.device.clock,
            settings.raw.storage.data_dir.display()
        );
        return ExitCode::SUCCESS;
    }
    init_tracing(&settings);
    match serve(settings) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("postfitd: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn init_tracing(settings: &Settings) {
    let filter = EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| EnvFilter::new(&settings.raw.logging.filter));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match settings.raw.logging.format {
        LogFormat::Human => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

fn serve(settings: Settings) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(settings.listen).await.with_context(|| {
            format!("cannot listen on {} (is another postfitd running? set server.listen or POSTFIT_SERVER__LISTEN)", settings.listen)
        })?;
        let shutdown = CancellationToken::new();
        tokio::spawn(signals(shutdown.clone()));
        postfit::daemon::run(settings, listener, shutdown, || tracing::info!("ready")).await?;
        Ok(())
    })
}

/// Cancels `shutdown` on SIGINT or SIGTERM.
async fn signals(shutdown: CancellationToken) {
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT received"),
        () = terminate => tracing::info!("SIGTERM received"),
    }
    shutdown.cancel();
}
