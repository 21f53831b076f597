//! `postfitd`: the postfit daemon. Owns the scanner's device thread and serves the
//! gRPC API (README.md, "Architecture") until SIGINT or SIGTERM.
//!
//! Under systemd (`Type=notify`, `deploy/postfitd.service`) it sends `READY=1` once the
//! listeners are bound and the device thread is up, and `STOPPING=1` when a signal
//! starts the shutdown; without `NOTIFY_SOCKET` both are no-ops.
//!
//! ```text
//! postfitd [--config FILE]                 serve
//! postfitd [--config FILE] check-config    validate the configuration and exit
//!                                          (--config may follow check-config too)
//! ```
//!
//! Both check the same things before anything is created: the file and the
//! environment (`Settings::load`), the TLS files (`Settings::check_files`) and the
//! log filter (`logging.filter`, or `RUST_LOG` over it). A configuration error exits
//! with status 2 and one line naming the key (never a token's value).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use tokio_util::sync::CancellationToken;
use tracing_subscriber::EnvFilter;

use postfit::config::{ConfigError, Settings};
use postfit::logging::LogFormat;

#[derive(Parser)]
#[command(
    version,
    about = "The postfit daemon: postfitting control of an SPM piezo scanner, served over gRPC"
)]
struct Cli {
    /// Configuration file (TOML; every key is documented in deploy/postfitd.toml).
    /// Environment variables POSTFIT_<SECTION>__<KEY> override it.
    /// Given before or after the subcommand (`postfitd check-config --config FILE`).
    #[arg(long, short, value_name = "FILE", global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Validate the configuration (file + environment) and exit.
    CheckConfig,
}

/// The configuration and the log filter, checked.
fn configure(file: Option<&std::path::Path>) -> Result<(Settings, EnvFilter), ConfigError> {
    let settings = Settings::load(file)?;
    settings.check_files()?;
    let rust_log = match std::env::var("RUST_LOG") {
        Ok(v) => Some(v),
        Err(std::env::VarError::NotPresent) => None,
        Err(std::env::VarError::NotUnicode(_)) => {
            return Err(ConfigError::Invalid {
                key: "RUST_LOG".into(),
                message: "is not valid UTF-8".into(),
            });
        }
    };
    let filter = postfit::logging::env_filter(&settings.raw.logging, rust_log.as_deref())?;
    Ok((settings, filter))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let (settings, filter) = match configure(cli.config.as_deref()) {
        Ok(s) => s,
        Err(e) => {
            // One line, whatever a value held: control characters (a newline, an
            // escape sequence) are shown escaped, never written to the terminal.
            let line: String = e
                .to_string()
                .chars()
                .map(|c| {
                    if c.is_control() {
                        c.escape_debug().to_string()
                    } else {
                        c.to_string()
                    }
                })
                .collect();
            eprintln!("postfitd: configuration: {line}");
            return ExitCode::from(2);
        }
    };
    if let Some(Command::CheckConfig) = cli.command {
        println!(
            "configuration OK: listen {}, clock {:?}, data_dir {}, backend {}",
            settings.listen,
            settings.raw.device.clock,
            settings.raw.storage.data_dir.display(),
            settings.raw.device.kind
        );
        let later = settings.checked_at_start();
        if !later.is_empty() {
            println!(
                "checked when postfitd starts, against what the backend reports: {}",
                later.join("; ")
            );
        }
        return ExitCode::SUCCESS;
    }
    init_tracing(&settings, filter);
    match serve(settings) {
        Ok(None) => ExitCode::SUCCESS,
        // Logged when it struck; the status tells the service manager to restart.
        Ok(Some(_critical)) => ExitCode::from(postfit::daemon::EXIT_CRITICAL),
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

fn init_tracing(settings: &Settings, filter: EnvFilter) {
    // A closed or full stderr must never take the daemon down: tracing would report its
    // own write errors with eprintln!, which panics on a closed pipe.
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .log_internal_errors(false);
    match settings.raw.logging.format {
        LogFormat::Human => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// Serves until a signal (`Ok(None)`) or a CRITICAL fault (`Ok(Some(reason))`).
fn serve(settings: Settings) -> Result<Option<String>> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the runtime")?;
    let served = runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(settings.listen).await.with_context(|| {
            format!("cannot listen on {} (is another postfitd running? set server.listen or POSTFIT_SERVER__LISTEN)", settings.listen)
        })?;
        let shutdown = CancellationToken::new();
        signals(shutdown.clone())?;
        let report = postfit::daemon::run(settings, listener, shutdown, |serving| {
            let status = match serving.metrics_addr {
                Some(m) => format!("serving on {}, metrics on {m}", serving.addr),
                None => format!("serving on {}", serving.addr),
            };
            notify(&[
                sd_notify::NotifyState::Ready,
                sd_notify::NotifyState::Status(&status),
            ]);
            tracing::info!("ready");
        })
        .await?;
        Ok(report.critical)
    });
    // Blocking tasks still running (a stuck call) are not waited for without limit.
    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
    served
}

/// Cancels `shutdown` on SIGINT or SIGTERM. The handlers are installed before this
/// returns, so a signal that arrives once the daemon says it is serving is never lost.
fn signals(shutdown: CancellationToken) -> Result<()> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut interrupt = signal(SignalKind::interrupt()).context("listening for SIGINT")?;
    let mut terminate = signal(SignalKind::terminate()).context("listening for SIGTERM")?;
    tokio::spawn(async move {
        let which = tokio::select! {
            _ = interrupt.recv() => "SIGINT",
            _ = terminate.recv() => "SIGTERM",
        };
        // Cancel first: nothing (not even logging) may stand between a signal and
        // shutdown.
        shutdown.cancel();
        notify(&[sd_notify::NotifyState::Stopping]);
        tracing::info!("{which} received: shutting down");
    });
    Ok(())
}

/// Tells the service manager (systemd's `NOTIFY_SOCKET`) about a state change; a no-op
/// without one. A manager that cannot be told is logged, never fatal.
fn notify(state: &[sd_notify::NotifyState]) {
    if let Err(e) = sd_notify::notify(state) {
        tracing::warn!(error = %e, "could not notify the service manager");
    }
}
