//! The daemon's configuration: one [`RawSettings`] tree (serde, strict), layered by the
//! `config` crate — built-in defaults < `--config FILE` < `POSTFIT_…` environment
//! variables (`__` between levels, e.g. `POSTFIT_SERVER__LISTEN=0.0.0.0:50051`) — then
//! validated once into [`Settings`] with real types. Every key, with its default, is
//! documented in `deploy/postfitd.toml`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::device::ClockKind;
use crate::physics::ScannerParams;
use crate::scan::ScanSettings;

/// `[server]`: where the gRPC API listens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerSettings {
    /// Address and port of the gRPC API (also gRPC-Web, health, reflection).
    pub listen: String,
    /// Longest a graceful shutdown waits for calls and streams to end, s.
    pub shutdown_grace_s: f64,
}

impl Default for ServerSettings {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".into(),
            shutdown_grace_s: 5.0,
        }
    }
}

/// `[device]`: the scanner and its thread.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeviceSettings {
    /// `realtime` (paced to the wall clock) or `virtual` (as fast as the CPU allows).
    pub clock: ClockKind,
    /// The hardware: only `simulator` exists so far.
    pub kind: String,
    /// Seed of the simulator's noise and drift.
    pub seed: u64,
    /// Length of a pacing block, ms: commands, telemetry and pacing happen per block.
    pub block_ms: f64,
    /// Slew rate of parking and every move that is not a scan line, V/s.
    pub park_slew_v_per_s: f64,
    /// Drive at rest, V.
    pub rest_v: f64,
    /// Most telemetry samples per second.
    pub telemetry_rate_hz: f64,
    /// Events buffered per subscriber before a slow reader lags.
    pub event_capacity: usize,
}

impl Default for DeviceSettings {
    fn default() -> Self {
        Self {
            clock: ClockKind::Realtime,
            kind: "simulator".into(),
            seed: 1,
            block_ms: 10.0,
            park_slew_v_per_s: 300.0,
            rest_v: 0.0,
            telemetry_rate_hz: 1000.0,
            event_capacity: 1024,
        }
    }
}

/// `[storage]`: where frames and the last good fit live.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StorageSettings {
    /// The data directory (created if missing).
    pub data_dir: PathBuf,
}

impl Default for StorageSettings {
    fn default() -> Self {
        Self {
            data_dir: PathBuf::from("data"),
        }
    }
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

/// `[metrics]`: Prometheus metrics on their own HTTP port.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsSettings {
    /// Whether `GET /metrics` is served at all.
    pub enabled: bool,
    /// Address and port of the metrics endpoint (plain HTTP).
    pub listen: String,
}

impl Default for MetricsSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            listen: "127.0.0.1:9464".into(),
        }
    }
}

/// The whole configuration as read.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawSettings {
    /// `[server]`.
    pub server: ServerSettings,
    /// `[device]`.
    pub device: DeviceSettings,
    /// `[storage]`.
    pub storage: StorageSettings,
    /// `[logging]`.
    pub logging: LoggingSettings,
    /// `[metrics]`.
    pub metrics: MetricsSettings,
    /// `[scan]`: the scan settings at start.
    pub scan: ScanSettings,
    /// `[simulator]`: the simulated scanner (with `device.kind = "simulator"`).
    pub simulator: ScannerParams,
}

/// The configuration, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// The parsed listen address.
    pub listen: SocketAddr,
    /// The parsed metrics address; `None` when metrics are not served.
    pub metrics_listen: Option<SocketAddr>,
    /// Everything else, every value in range.
    pub raw: RawSettings,
}

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// Reading or layering failed (unknown key, wrong type, unreadable file).
    #[error("{0}")]
    Load(#[from] config::ConfigError),
    /// A value is out of range.
    #[error("{key}: {message}")]
    Invalid {
        /// The dotted key.
        key: String,
        /// What is wrong and what is allowed.
        message: String,
    },
}

impl Settings {
    /// Loads defaults < `file` < the `POSTFIT_` environment, and validates.
    ///
    /// # Errors
    /// An unreadable file, an unknown key, a wrong type, or a value out of range, with
    /// the key named.
    pub fn load(file: Option<&Path>) -> Result<Self, ConfigError> {
        Self::load_with_env(file, config::Environment::with_prefix("POSTFIT"))
    }

    /// As [`Settings::load`] with an explicit environment source (for tests).
    ///
    /// # Errors
    /// As [`Settings::load`].
    pub fn load_with_env(
        file: Option<&Path>,
        env: config::Environment,
    ) -> Result<Self, ConfigError> {
        let mut builder = config::Config::builder()
            .add_source(config::Config::try_from(&RawSettings::default())?);
        if let Some(path) = file {
            builder = builder.add_source(
                config::File::from(path)
                    .format(config::FileFormat::Toml)
                    .required(true),
            );
        }
        let builder =
            builder.add_source(env.prefix_separator("_").separator("__").try_parsing(true));
        let raw: RawSettings = builder.build()?.try_deserialize()?;
        Self::validate(raw)
    }

    /// Validates a configuration tree.
    ///
    /// # Errors
    /// The first value out of range, by key.
    pub fn validate(raw: RawSettings) -> Result<Self, ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            key: key.into(),
            message,
        };
        let listen: SocketAddr = raw.server.listen.parse().map_err(|_| {
            invalid(
                "server.listen",
                format!(
                    "`{}` is not an address:port such as 127.0.0.1:50051",
                    raw.server.listen
                ),
            )
        })?;
        let metrics_listen: SocketAddr = raw.metrics.listen.parse().map_err(|_| {
            invalid(
                "metrics.listen",
                format!(
                    "`{}` is not an address:port such as 127.0.0.1:9464",
                    raw.metrics.listen
                ),
            )
        })?;
        if raw.metrics.enabled && metrics_listen.port() != 0 && metrics_listen == listen {
            return Err(invalid(
                "metrics.listen",
                format!("`{metrics_listen}` is server.listen too; give metrics their own port"),
            ));
        }
        let metrics_listen = raw.metrics.enabled.then_some(metrics_listen);
        if !(raw.server.shutdown_grace_s.is_finite() && raw.server.shutdown_grace_s > 0.0) {
            return Err(invalid(
                "server.shutdown_grace_s",
                "must be a number of seconds > 0".into(),
            ));
        }
        if raw.device.kind != "simulator" {
            return Err(invalid(
                "device.kind",
                format!(
                    "`{}` is not available; only \"simulator\" is",
                    raw.device.kind
                ),
            ));
        }
        if !(raw.device.block_ms.is_finite() && (0.1..=1000.0).contains(&raw.device.block_ms)) {
            return Err(invalid("device.block_ms", "must be 0.1 to 1000 ms".into()));
        }
        if !(raw.device.park_slew_v_per_s.is_finite() && raw.device.park_slew_v_per_s > 0.0) {
            return Err(invalid(
                "device.park_slew_v_per_s",
                "must be a number > 0".into(),
            ));
        }
        if !(raw.device.telemetry_rate_hz.is_finite() && raw.device.telemetry_rate_hz > 0.0) {
            return Err(invalid(
                "device.telemetry_rate_hz",
                "must be a number > 0".into(),
            ));
        }
        if !(1..=1_000_000).contains(&raw.device.event_capacity) {
            return Err(invalid(
                "device.event_capacity",
                "must be 1 to 1000000".into(),
            ));
        }
        raw.simulator.validate().map_err(|e| {
            invalid(
                &format!("simulator.{}", e.field),
                format!("{} ({})", e.value, e.expected),
            )
        })?;
        let p = &raw.simulator.plant;
        if !(raw.device.rest_v.is_finite()
            && (p.drive_min_v..=p.drive_max_v).contains(&raw.device.rest_v))
        {
            return Err(invalid(
                "device.rest_v",
                format!(
                    "must be within the drive limits {}..{} V",
                    p.drive_min_v, p.drive_max_v
                ),
            ));
        }
        raw.scan
            .validate(raw.simulator.sample_rate_hz)
            .map_err(|e| {
                invalid(
                    &format!("scan.{}", e.field),
                    format!("{} ({})", e.value, e.expected),
                )
            })?;
        Ok(Self {
            listen,
            metrics_listen,
            raw,
        })
    }

    /// Samples per pacing block.
    pub fn block_samples(&self) -> usize {
        ((self.raw.device.block_ms * 1e-3 * self.raw.simulator.sample_rate_hz).round() as usize)
            .max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_env() -> config::Environment {
        config::Environment::with_prefix("POSTFIT_TEST_NONE")
    }

    #[test]
    fn the_shipped_config_file_parses_and_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/postfitd.toml");
        let loaded = Settings::load_with_env(Some(&path), no_env()).unwrap();
        assert_eq!(loaded.raw, RawSettings::default());
        assert_eq!(loaded.listen, "127.0.0.1:50051".parse().unwrap());
        assert_eq!(
            loaded.metrics_listen,
            Some("127.0.0.1:9464".parse().unwrap())
        );
    }

    #[test]
    fn an_unknown_key_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        std::fs::write(
            &path,
            "[server]\nlisten = \"127.0.0.1:1\"\nlisten_port = 3\n",
        )
        .unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("listen_port"), "{err}");
    }

    #[test]
    fn a_bad_value_is_refused_by_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, "[scan]\npixels = 0\n").unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("scan.pixels"), "{err}");
        std::fs::write(&path, "[device]\nclock = \"sundial\"\n").unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("sundial"), "{err}");
    }

    #[test]
    fn environment_overrides_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.toml");
        std::fs::write(
            &path,
            "[server]\nlisten = \"127.0.0.1:1000\"\n[device]\nclock = \"realtime\"\n",
        )
        .unwrap();
        let env = config::Environment::with_prefix("POSTFIT").source(Some(
            [
                (
                    "POSTFIT_SERVER__LISTEN".to_string(),
                    "127.0.0.1:2000".to_string(),
                ),
                ("POSTFIT_DEVICE__CLOCK".to_string(), "virtual".to_string()),
                (
                    "POSTFIT_STORAGE__DATA_DIR".to_string(),
                    "/tmp/x".to_string(),
                ),
                ("POSTFIT_SCAN__PIXELS".to_string(), "64".to_string()),
            ]
            .into_iter()
            .collect(),
        ));
        let s = Settings::load_with_env(Some(&path), env).unwrap();
        assert_eq!(s.listen, "127.0.0.1:2000".parse().unwrap());
        assert_eq!(s.raw.device.clock, ClockKind::Virtual);
        assert_eq!(s.raw.storage.data_dir, PathBuf::from("/tmp/x"));
        assert_eq!(s.raw.scan.pixels, 64);
    }

    #[test]
    fn metrics_can_be_switched_off_and_need_their_own_port() {
        let env = |pairs: &[(&str, &str)]| {
            config::Environment::with_prefix("POSTFIT").source(Some(
                pairs
                    .iter()
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect(),
            ))
        };
        let off =
            Settings::load_with_env(None, env(&[("POSTFIT_METRICS__ENABLED", "false")])).unwrap();
        assert_eq!(off.metrics_listen, None);
        let moved =
            Settings::load_with_env(None, env(&[("POSTFIT_METRICS__LISTEN", "127.0.0.1:19464")]))
                .unwrap();
        assert_eq!(
            moved.metrics_listen,
            Some("127.0.0.1:19464".parse().unwrap())
        );
        let err =
            Settings::load_with_env(None, env(&[("POSTFIT_METRICS__LISTEN", "127.0.0.1:50051")]))
                .unwrap_err()
                .to_string();
        assert!(err.starts_with("metrics.listen"), "{err}");
        let err = Settings::load_with_env(None, env(&[("POSTFIT_METRICS__LISTEN", "nowhere")]))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("metrics.listen"), "{err}");
    }
}
