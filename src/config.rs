//! The daemon's configuration: one [`RawSettings`] tree (serde, strict), layered by the
//! `config` crate — built-in defaults < `--config FILE` < `POSTFIT_…` environment
//! variables (`__` between levels, e.g. `POSTFIT_SERVER__LISTEN=0.0.0.0:50051`) — then
//! validated once into [`Settings`] with real types. Every key, with its default, is
//! documented in `deploy/postfitd.toml`.
//!
//! Each part owns its section's type (`[server]`, `[auth]` and `[dashboard]` in
//! [`crate::api`], `[device]` and `[faults]` in [`crate::device`], `[storage]` in
//! [`crate::acquisition`], `[metrics]` in [`crate::metrics`], `[logging]` in
//! [`crate::logging`], `[scan]` and `[simulator]` in `postfit_core`); this module only
//! assembles them into one tree and checks every value once, before anything starts.

use std::net::SocketAddr;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::acquisition::StorageSettings;
use crate::api::{AuthSettings, DashboardSettings, ServerSettings};
use crate::device::{DeviceSettings, FaultSettings};
use crate::logging::LoggingSettings;
use crate::metrics::MetricsSettings;
use postfit_core::physics::ScannerParams;
use postfit_core::scan::ScanSettings;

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
    /// `[auth]`.
    pub auth: AuthSettings,
    /// `[faults]`.
    pub faults: FaultSettings,
    /// `[metrics]`.
    pub metrics: MetricsSettings,
    /// `[dashboard]`.
    pub dashboard: DashboardSettings,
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
        if !crate::device::backend::KINDS.contains(&raw.device.kind.as_str()) {
            return Err(invalid(
                "device.kind",
                format!(
                    "`{}` is not a scanner backend; available: {}",
                    raw.device.kind,
                    crate::device::backend::KINDS.join(", ")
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
        if !(raw.device.max_slew_v_per_s.is_finite()
            && raw.device.max_slew_v_per_s >= raw.device.park_slew_v_per_s)
        {
            return Err(invalid(
                "device.max_slew_v_per_s",
                format!(
                    "must be a number ≥ device.park_slew_v_per_s ({} V/s)",
                    raw.device.park_slew_v_per_s
                ),
            ));
        }
        if !(1..=1 << 20).contains(&raw.device.max_frame_mib) {
            return Err(invalid(
                "device.max_frame_mib",
                "must be 1 to 1048576 MiB".into(),
            ));
        }
        let server = &raw.server;
        if server.tls_cert.as_os_str().is_empty() != server.tls_key.as_os_str().is_empty() {
            return Err(invalid(
                "server.tls_cert",
                "give both server.tls_cert and server.tls_key, or neither".into(),
            ));
        }
        if !(1..=100_000).contains(&server.max_streams) {
            return Err(invalid("server.max_streams", "must be 1 to 100000".into()));
        }
        if !(1..=100_000).contains(&server.stream_buffer) {
            return Err(invalid(
                "server.stream_buffer",
                "must be 1 to 100000".into(),
            ));
        }
        if !(1024..=64 << 20).contains(&server.max_request_bytes) {
            return Err(invalid(
                "server.max_request_bytes",
                "must be 1024 to 67108864 bytes".into(),
            ));
        }
        if !(1..=10_000).contains(&server.max_streams_per_connection) {
            return Err(invalid(
                "server.max_streams_per_connection",
                "must be 1 to 10000".into(),
            ));
        }
        if !(server.idle_timeout_s.is_finite() && (1.0..=86_400.0).contains(&server.idle_timeout_s))
        {
            return Err(invalid(
                "server.idle_timeout_s",
                "must be a number of seconds from 1 to 86400".into(),
            ));
        }
        // One answer of the largest frame allowed (its pixels in the message and
        // encoded): 192 MiB at the defaults.
        let largest_frame_pixels = ((raw.device.max_frame_mib << 20)
            / postfit_core::scan::FRAME_BYTES_PER_PIXEL)
            .min(crate::api::MESSAGE_PIXEL_BYTES / postfit_core::scan::MESSAGE_BYTES_PER_PIXEL);
        let largest_mib = (2 * largest_frame_pixels * postfit_core::scan::MESSAGE_BYTES_PER_PIXEL)
            .div_ceil(1 << 20);
        if !(largest_mib..=1 << 20).contains(&server.max_response_mib_per_connection) {
            return Err(invalid(
                "server.max_response_mib_per_connection",
                format!(
                    "must be {largest_mib} to 1048576 MiB (one answer of the largest frame takes {largest_mib})"
                ),
            ));
        }
        if !(server.max_response_mib_per_connection..=1 << 20).contains(&server.max_response_mib) {
            return Err(invalid(
                "server.max_response_mib",
                "must be at least server.max_response_mib_per_connection, at most 1048576 MiB"
                    .into(),
            ));
        }
        for (i, origin) in server.cors_origins.iter().enumerate() {
            let key = format!("server.cors_origins[{i}]");
            if origin == "*" {
                if raw.auth.tokens.is_empty() {
                    return Err(invalid(
                        &key,
                        "\"*\" lets every web page drive the scanner: configure [[auth.tokens]] first, or list the dashboards' origins".into(),
                    ));
                }
            } else if !(origin.starts_with("http://") || origin.starts_with("https://"))
                || origin.ends_with('/')
                || http::HeaderValue::from_str(origin).is_err()
            {
                return Err(invalid(
                    &key,
                    format!(
                        "`{origin}` is not an origin such as https://dash.lab.example:8080 (scheme, host, optional port; no path)"
                    ),
                ));
            }
        }
        for (i, t) in raw.auth.tokens.iter().enumerate() {
            let key = format!("auth.tokens[{i}]");
            if t.name.trim().is_empty() {
                return Err(invalid(&format!("{key}.name"), "must not be empty".into()));
            }
            if t.token.chars().count() < 16 || t.token.chars().any(char::is_whitespace) {
                return Err(invalid(
                    &format!("{key}.token"),
                    format!(
                        "the token of {:?} must be at least 16 characters without spaces",
                        t.name
                    ),
                ));
            }
            if raw.auth.tokens[..i].iter().any(|o| o.token == t.token) {
                return Err(invalid(
                    &format!("{key}.token"),
                    format!("the token of {:?} is also another entry's", t.name),
                ));
            }
        }
        let f = &raw.faults;
        if !(f.max_tracking_error_pct.is_finite()
            && f.max_tracking_error_pct > 0.0
            && f.max_tracking_error_pct <= 100.0)
        {
            return Err(invalid(
                "faults.max_tracking_error_pct",
                "must be a percentage in (0, 100]".into(),
            ));
        }
        if !(f.max_fit_residual_v.is_finite() && f.max_fit_residual_v > 0.0) {
            return Err(invalid(
                "faults.max_fit_residual_v",
                "must be a number of volts > 0".into(),
            ));
        }
        raw.simulator.validate().map_err(|e| {
            invalid(
                &format!("simulator.{}", e.field),
                format!("{} ({})", e.value, e.expected),
            )
        })?;
        Self::check_prescan_pid(&raw)?;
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
            .validate(&Self::simulator_limits(&raw)?)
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

    /// The prescan PID must close a stable loop on the scanner configured (the device
    /// thread checks again against what the scanner reports when it starts).
    fn check_prescan_pid(raw: &RawSettings) -> Result<(), ConfigError> {
        use postfit_core::control::stability::{self, StabilityError};
        let info = crate::device::backend::expected_info(&raw.device.kind, &raw.simulator)
            .map_err(|e| ConfigError::Invalid {
                key: "device.kind".into(),
                message: e.to_string(),
            })?;
        let Some(plant) = crate::device::loop_plant(&info) else {
            return Ok(());
        };
        stability::check_pid(&raw.device.prescan_pid, &plant, stability::DEFAULT_MARGIN)
            .map(|_| ())
            .map_err(|e| {
                let key = match &e {
                    StabilityError::NotANumber { name, .. }
                        if !name.ends_with("_hz")
                            && *name != "damping"
                            && *name != "gain_um_per_v" =>
                    {
                        format!("device.prescan_pid.{name}")
                    }
                    _ => "device.prescan_pid".to_string(),
                };
                ConfigError::Invalid {
                    key,
                    message: e.to_string(),
                }
            })
    }

    /// The limits of the simulated scanner these settings describe (the device thread
    /// derives the same from the scanner it runs).
    fn simulator_limits(raw: &RawSettings) -> Result<postfit_core::scan::Limits, ConfigError> {
        let p = &raw.simulator.plant;
        let stroke =
            crate::device::simulator::major_loop_stroke_um(&raw.simulator).map_err(|e| {
                ConfigError::Invalid {
                    key: format!("simulator.{}", e.field),
                    message: format!("{} ({})", e.value, e.expected),
                }
            })?;
        Ok(postfit_core::scan::Limits::new(
            raw.simulator.sample_rate_hz,
            stroke,
            p.resonance_hz,
            raw.device.max_frame_mib << 20,
            crate::api::MESSAGE_PIXEL_BYTES,
        ))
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
    use crate::device::ClockKind;
    use std::path::PathBuf;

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
    fn an_unknown_backend_is_refused_listing_the_backends() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, "[device]\nkind = \"nidaq\"\n").unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("device.kind"), "{err}");
        assert!(err.contains("nidaq") && err.contains("simulator"), "{err}");
    }

    #[test]
    fn the_simulator_can_be_a_prandtl_ishlinskii_scanner_and_its_plays_are_checked_by_key() {
        use postfit_core::physics::HysteresisModel;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pi.toml");
        std::fs::write(
            &path,
            "[simulator.plant]\nhysteresis = \"prandtl_ishlinskii\"\ncreep_gamma = 0.01\n",
        )
        .unwrap();
        let loaded = Settings::load_with_env(Some(&path), no_env()).unwrap();
        let plant = &loaded.raw.simulator.plant;
        assert_eq!(plant.hysteresis, HysteresisModel::PrandtlIshlinskii);
        assert_eq!(plant.creep_gamma, 0.01);
        std::fs::write(
            &path,
            "[simulator.plant]\nhysteresis = \"prandtl_ishlinskii\"\n[simulator.plant.prandtl_ishlinskii]\nthresholds_v = [10.0, 20.0]\nweights = [0.7, 0.6]\n",
        )
        .unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("simulator.plant.prandtl_ishlinskii.weights"),
            "{err}"
        );
        std::fs::write(&path, "[simulator.plant]\ncreep_tau_s = -1.0\n").unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("simulator.plant.creep_tau_s"), "{err}");
    }

    #[test]
    fn the_prescan_pid_is_a_setting_checked_for_stability() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pid.toml");
        // The shipped tuning, written out, is the default.
        std::fs::write(
            &path,
            "[device.prescan_pid]\nkp_v_per_um = 0.05\nki_v_per_um_s = 5.0e4\nkd_v_s_per_um = 3.5e-4\nderivative_filter_s = 20e-6\n",
        )
        .unwrap();
        let s = Settings::load_with_env(Some(&path), no_env()).unwrap();
        assert_eq!(
            s.raw.device.prescan_pid,
            postfit_core::control::PidGains::HIGH
        );
        // Ten times the derivative gain: the loop rings up at the resonance.
        std::fs::write(&path, "[device.prescan_pid]\nkd_v_s_per_um = 3.5e-3\n").unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("device.prescan_pid: "), "{err}");
        assert!(err.contains("unstable"), "{err}");
        std::fs::write(&path, "[device.prescan_pid]\nkp_v_per_um = -1.0\n").unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("device.prescan_pid.kp_v_per_um"), "{err}");
        std::fs::write(&path, "[device.prescan_pid]\nkp = 1.0\n").unwrap();
        let err = Settings::load_with_env(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("kp"), "{err}");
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
