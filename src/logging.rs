//! `[logging]`: the daemon's log lines (tracing, to stderr), human or JSON.

use serde::{Deserialize, Serialize};
use tracing_subscriber::EnvFilter;

/// An error with its causes, `a: b: c`, as a user reads it (tonic's transport error
/// says only "transport error"; what failed, a TLS handshake or a PEM file, is in its
/// sources).
pub fn causes(e: &(dyn std::error::Error + 'static)) -> String {
    std::iter::successors(Some(e), |e| e.source())
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(": ")
}

/// A log filter that does not parse: the key (or variable) that gave it, and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {message}")]
pub struct FilterError {
    /// `logging.filter`, or the `RUST_LOG` variable.
    pub key: String,
    /// What is wrong, with an example of a good filter.
    pub message: String,
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    /// Human-readable lines.
    Human,
    /// One JSON object a line.
    Json,
}

/// `[logging]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoggingSettings {
    /// `human` or `json`.
    pub format: LogFormat,
    /// A tracing filter, e.g. `info` or `postfit=debug,tower=warn` (RUST_LOG overrides).
    pub filter: String,
}

impl Default for LoggingSettings {
    fn default() -> Self {
        Self {
            format: LogFormat::Human,
            filter: "info".into(),
        }
    }
}

/// Parses a tracing filter (`info`, `postfit=debug,h2=warn`); `key` names where it
/// was given. A filter with a directive that does not parse is refused whole, never
/// applied in part.
///
/// # Errors
/// The directive that does not parse, by `key`.
pub fn parse_filter(key: &str, filter: &str) -> Result<EnvFilter, FilterError> {
    EnvFilter::builder().parse(filter).map_err(|e| FilterError {
        key: key.into(),
        message: format!(
            "`{filter}` is not a tracing filter ({e}); e.g. info, or postfit=debug,h2=warn"
        ),
    })
}

/// The log filter in force: `rust_log` (the `RUST_LOG` variable) when it is set and
/// not empty, else `logging.filter`.
///
/// # Errors
/// Either filter that does not parse.
pub fn env_filter(
    settings: &LoggingSettings,
    rust_log: Option<&str>,
) -> Result<EnvFilter, FilterError> {
    let configured = parse_filter("logging.filter", &settings.filter)?;
    match rust_log.filter(|s| !s.is_empty()) {
        Some(filter) => parse_filter("RUST_LOG (it overrides logging.filter)", filter),
        None => Ok(configured),
    }
}
