//! The daemon's configuration: one [`RawSettings`] tree (serde, strict), layered by the
//! `config` crate — built-in defaults < `--config FILE` < `POSTFIT_…` environment
//! variables (`__` between levels, e.g. `POSTFIT_SERVER__LISTEN=0.0.0.0:50051`; lists
//! and tokens as [`Settings::load_from`] says) — then validated once into [`Settings`]
//! with real types. Every key, with its default, is documented in
//! `deploy/postfitd.toml`.
//!
//! The file is read strictly on its own first (`toml` with `serde_path_to_error`), so
//! that an error names its line and dotted key; the layered tree is then read the same
//! way, so that an error names the variable that set it. No error shows a token: TOML
//! syntax errors give a position, never the line, and neither the values nor the
//! unknown keys under `[auth]` are ever quoted.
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
    /// `[remote]`: the DAQ server (with `device.kind = "remote"`).
    pub remote: crate::device::remote::RemoteSettings,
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
///
/// No message carries the value of a secret (a bearer token): a value that cannot be
/// read is named by its key and where it was set (file and line, or variable), and a
/// TOML syntax error by its line and column, without quoting the line.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A file or variable cannot be read: unreadable, TOML syntax, an unknown key, a
    /// value of the wrong type or an unknown choice.
    #[error("{origin}: {}{message}", key.as_ref().map(|k| format!("{k}: ")).unwrap_or_default())]
    Load {
        /// Where: `FILE, line L, column C`, or the environment variable.
        origin: String,
        /// The dotted key (`auth.tokens[0].role`), when the error is about one.
        key: Option<String>,
        /// What is wrong and what is allowed.
        message: String,
    },
    /// A value is out of range.
    #[error("{key}: {message}")]
    Invalid {
        /// The dotted key.
        key: String,
        /// What is wrong and what is allowed.
        message: String,
    },
}

impl From<crate::logging::FilterError> for ConfigError {
    fn from(e: crate::logging::FilterError) -> Self {
        ConfigError::Invalid {
            key: e.key,
            message: e.message,
        }
    }
}

/// The prefix of the environment variables postfitd reads: `POSTFIT_<SECTION>__<KEY>`.
pub const ENV_PREFIX: &str = "POSTFIT_";

/// postfitctl's variables (`--addr`, `--token`, `--lease`) and the Python example's
/// (`POSTFIT_STUBS`): not daemon keys, so a shell that exports them for a client can
/// still start postfitd.
pub const CLIENT_ENV: [&str; 4] = [
    "POSTFIT_ADDR",
    "POSTFIT_TOKEN",
    "POSTFIT_LEASE",
    "POSTFIT_STUBS",
];

/// The keys whose values are secrets, never shown in an error: everything under
/// `[auth]`, whatever the key (a token pasted into `role`, or in place of a key, is
/// still a token), and the unknown keys found there.
fn is_secret(key: &str) -> bool {
    key == "auth" || key.starts_with("auth.")
}

/// The key an error is shown under: under `[auth]`, an unknown key's own name is cut
/// from the path (`auth.tokens[0].<a token pasted as a key>` → `auth.tokens[0]`).
fn shown_key(key: String, message: &str) -> String {
    if !(is_secret(&key) && message.starts_with("unknown field")) {
        return key;
    }
    match key.rfind(['.', '[']) {
        Some(at) if key[at..].starts_with('[') => key,
        Some(at) => key[..at].to_owned(),
        None => key,
    }
}

/// The name an environment variable that set `key` is shown by: under `[auth]`, one
/// that names no key of it (`POSTFIT_AUTH__<a token pasted as a key>`) is not shown,
/// since its name may be the token.
fn shown_var(var: &str, key: &str) -> String {
    if is_secret(key) && key != "auth.tokens" && key != "auth.tokens_file" {
        format!(
            "a {ENV_PREFIX}AUTH__… variable (its name not shown: it may be a token; the variables here are {ENV_PREFIX}AUTH__TOKENS and {ENV_PREFIX}AUTH__TOKENS_FILE)"
        )
    } else {
        var.to_owned()
    }
}

/// A serde message in plain words, without the value when `secret`.
fn plain_message(message: &str, secret: bool) -> String {
    // serde's wording: "unknown variant `x`, expected `a` or `b`" / "expected one of
    // `a`, `b`, `c`"; the same for an unknown field.
    let choices = |rest: &str| {
        rest.trim_start_matches("one of ")
            .replace("` or `", ", ")
            .replace('`', "")
    };
    for (what, noun) in [("unknown variant `", "value"), ("unknown field `", "key")] {
        if let Some(rest) = message.strip_prefix(what)
            && let Some((value, expected)) = rest.split_once("`, expected ")
        {
            let allowed = choices(expected);
            return if secret && noun == "value" {
                format!("not one of the allowed values: {allowed}")
            } else if secret {
                format!(
                    "an unknown key (not shown: it may be a token); the keys here are: {allowed}"
                )
            } else if noun == "value" {
                format!("`{value}` is not one of the allowed values: {allowed}")
            } else {
                format!("unknown key `{value}`; the keys here are: {allowed}")
            };
        }
    }
    let message = plain_expected(message);
    if !secret {
        return message;
    }
    // "invalid type: string \"…\", expected a sequence": keep what was expected only.
    for what in ["invalid type: ", "invalid value: "] {
        if message.starts_with(what)
            && let Some((_, expected)) = message.split_once(", expected ")
        {
            return format!("{}, expected {expected}", what.trim_end_matches(": "));
        }
    }
    if message.starts_with("missing field") || message.starts_with("invalid length") {
        return message;
    }
    "cannot be read (the value is not shown: it may be a secret)".into()
}

/// serde's "expected u32" and the like in plain words.
fn plain_expected(message: &str) -> String {
    let Some((head, expected)) = message.rsplit_once(", expected ") else {
        return message.to_string();
    };
    let plain = match expected {
        "u8" | "u16" | "u32" | "u64" | "usize" => "a whole number ≥ 0",
        "i8" | "i16" | "i32" | "i64" | "isize" => "a whole number",
        "f32" | "f64" => "a number",
        "a sequence" => "a list",
        e if e.starts_with("struct ") => "a table",
        e => e,
    };
    format!("{head}, expected {plain}")
}

/// The 1-based line and column of byte `offset` in `text`.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().unwrap_or("").chars().count() + 1;
    (line, column)
}

/// Deserializes a TOML document strictly, into `T`. `name` names the document in the
/// error; `shift` is subtracted from the column (a prefix the caller added: the
/// document is then one variable's value, a line); `under` is prepended to the keys.
fn from_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    name: &str,
    shift: usize,
    under: &str,
) -> Result<T, ConfigError> {
    let origin = |span: Option<std::ops::Range<usize>>| match span {
        Some(span) => {
            let (line, column) = line_column(text, span.start);
            let end = match (span.start >= text.len(), shift > 0) {
                (false, _) => "",
                (true, false) => " (the end of the file)",
                (true, true) => " (the end of the value)",
            };
            if shift > 0 {
                format!(
                    "{name}, column {}{end}",
                    column.saturating_sub(shift).max(1)
                )
            } else {
                format!("{name}, line {line}, column {column}{end}")
            }
        }
        None => name.to_string(),
    };
    // A syntax error: its message names what was expected, never the text.
    let de = toml::Deserializer::parse(text).map_err(|e| ConfigError::Load {
        origin: origin(e.span()),
        key: None,
        message: e.message().to_string(),
    })?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let key = e.path().to_string();
        let inner = e.into_inner();
        let key = (key != ".").then(|| shown_key(format!("{under}{key}"), inner.message()));
        let secret = key.as_deref().is_some_and(is_secret);
        ConfigError::Load {
            origin: origin(inner.span()),
            message: plain_message(inner.message(), secret),
            key,
        }
    })
}

/// One item of a comma-separated list: a number or boolean as such, anything else
/// (an origin) as text.
fn list_item(item: &str) -> toml::Value {
    match toml::from_str::<toml::Table>(&format!("v = {item}")) {
        Ok(mut t) => match t.remove("v") {
            Some(
                v @ (toml::Value::Integer(_) | toml::Value::Float(_) | toml::Value::Boolean(_)),
            ) => v,
            _ => toml::Value::String(item.into()),
        },
        Err(_) => toml::Value::String(item.into()),
    }
}

/// The value at dotted `key` in a JSON tree.
fn lookup<'a>(tree: &'a serde_json::Value, key: &str) -> Option<&'a serde_json::Value> {
    key.split('.').try_fold(tree, |node, part| node.get(part))
}

/// Sets dotted `key` in a JSON tree, making the tables on the way.
fn insert(tree: &mut serde_json::Value, key: &str, value: serde_json::Value) {
    let mut node = tree;
    for part in key.split('.') {
        if !node.is_object() {
            *node = serde_json::Value::Object(Default::default());
        }
        node = node
            .as_object_mut()
            .expect("made an object")
            .entry(part)
            .or_insert(serde_json::Value::Null);
    }
    *node = value;
}

/// `[[auth.tokens]]` alone: the form of `POSTFIT_AUTH__TOKENS_FILE`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TokensFile {
    #[serde(default)]
    auth: crate::api::AuthSettings,
}

/// `POSTFIT_AUTH__TOKENS`: a TOML array of inline tables.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TokensValue {
    tokens: Vec<crate::api::TokenSettings>,
}

impl Settings {
    /// Loads defaults < `file` < the `POSTFIT_` environment, and validates.
    ///
    /// # Errors
    /// An unreadable file, an unknown key, a wrong type, or a value out of range, with
    /// the key named.
    pub fn load(file: Option<&Path>) -> Result<Self, ConfigError> {
        let mut env = Vec::new();
        for (name, value) in std::env::vars_os() {
            let Some(name) = name.to_str() else { continue };
            if !name
                .get(..ENV_PREFIX.len())
                .is_some_and(|p| p.eq_ignore_ascii_case(ENV_PREFIX))
            {
                continue;
            }
            let value = value.into_string().map_err(|_| ConfigError::Load {
                origin: name.to_string(),
                key: None,
                message: "is not valid UTF-8".into(),
            })?;
            env.push((name.to_string(), value));
        }
        Self::load_from(file, env)
    }

    /// As [`Settings::load`] with the environment given (`POSTFIT_…` names and their
    /// values; others are ignored).
    ///
    /// Every key has a variable, `POSTFIT_` + its path with `__` between levels, in any
    /// case. A variable replaces the key's value: a string key takes the text as it is;
    /// numbers and booleans are parsed; a list (`server.cors_origins`) is a TOML array
    /// (`["https://a.example", "https://b.example"]`) or a comma-separated list (empty =
    /// none). The tokens are `POSTFIT_AUTH__TOKENS`, a TOML array of inline tables
    /// (`[{ name = "daq", role = "operator", token = "…" }]`), or
    /// `POSTFIT_AUTH__TOKENS_FILE`, a file of `[[auth.tokens]]` tables; either replaces
    /// the file's tokens.
    ///
    /// # Errors
    /// As [`Settings::load`].
    pub fn load_from(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<Self, ConfigError> {
        let defaults =
            serde_json::to_value(RawSettings::default()).expect("the defaults serialize to JSON");
        let mut builder = config::Config::builder()
            .add_source(config::Config::try_from(&defaults).map_err(|e| Self::layering(&e))?);
        if let Some(path) = file {
            let name = path.display().to_string();
            let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Load {
                origin: name.clone(),
                key: None,
                message: format!("cannot be read: {e}"),
            })?;
            // Checked alone first, strictly, so that an error names its line.
            from_toml::<RawSettings>(&text, &name, 0, "")?;
            builder = builder.add_source(config::File::from_str(&text, config::FileFormat::Toml));
        }
        // Numbers and booleans go through the `config` crate's parsing; strings, lists
        // and tokens are placed here, as the schema (the defaults) says they are.
        let mut scalars = std::collections::HashMap::new();
        let mut placed = serde_json::Value::Object(Default::default());
        let mut from_env: Vec<(String, String)> = Vec::new();
        let mut tokens_from: Option<String> = None;
        for (var, value) in env {
            let Some(rest) = var
                .get(..ENV_PREFIX.len())
                .filter(|p| p.eq_ignore_ascii_case(ENV_PREFIX))
                .map(|_| &var[ENV_PREFIX.len()..])
            else {
                continue;
            };
            if CLIENT_ENV.iter().any(|c| c.eq_ignore_ascii_case(&var)) {
                continue;
            }
            let key = rest.to_lowercase().replace("__", ".");
            if key == "auth.tokens" || key == "auth.tokens_file" {
                if let Some(other) = &tokens_from {
                    return Err(ConfigError::Load {
                        origin: var,
                        key: Some("auth.tokens".into()),
                        message: format!("{other} gives the tokens too: set one of them"),
                    });
                }
                let tokens = if key == "auth.tokens" {
                    from_toml::<TokensValue>(&format!("tokens = {value}"), &var, 9, "auth.")
                        .map_err(|e| match e {
                            ConfigError::Load {
                                origin,
                                key: None,
                                message,
                            } => ConfigError::Load {
                                origin,
                                key: None,
                                message: format!(
                                    "{message} (this variable takes a TOML array of inline tables: [{{ name = \"daq\", role = \"operator\", token = \"…\" }}])"
                                ),
                            },
                            other => other,
                        })?
                        .tokens
                } else {
                    Self::tokens_file(Path::new(&value), &var)?
                };
                insert(
                    &mut placed,
                    "auth.tokens",
                    serde_json::to_value(tokens).expect("tokens serialize"),
                );
                from_env.push((var.clone(), "auth.tokens".into()));
                tokens_from = Some(var);
                continue;
            }
            match lookup(&defaults, &key) {
                Some(serde_json::Value::String(_)) => {
                    insert(&mut placed, &key, serde_json::Value::String(value));
                }
                Some(serde_json::Value::Array(_)) => {
                    let list = if value.trim_start().starts_with('[') {
                        from_toml::<toml::Table>(&format!("list = {value}"), &var, 7, "")?
                            .remove("list")
                            .expect("parsed as `list = …`")
                    } else {
                        toml::Value::Array(
                            value
                                .split(',')
                                .map(str::trim)
                                .filter(|s| !s.is_empty())
                                .map(list_item)
                                .collect(),
                        )
                    };
                    insert(
                        &mut placed,
                        &key,
                        serde_json::to_value(list).expect("a TOML value is JSON"),
                    );
                }
                _ => {
                    scalars.insert(var.clone(), value);
                }
            }
            from_env.push((var, key));
        }
        let builder = builder
            .add_source(
                config::Environment::with_prefix(ENV_PREFIX.trim_end_matches('_'))
                    .prefix_separator("_")
                    .separator("__")
                    .try_parsing(true)
                    .source(Some(scalars)),
            )
            .add_source(config::Config::try_from(&placed).map_err(|e| Self::layering(&e))?);
        let tree: serde_json::Value = builder
            .build()
            .and_then(config::Config::try_deserialize)
            .map_err(|e| Self::layering(&e))?;
        // Strict: the types and choices of the defaults' and the file's are checked
        // above; what fails here was set by a variable.
        let raw: RawSettings = serde_path_to_error::deserialize(tree).map_err(|e| {
            let key = e.path().to_string();
            let var = from_env
                .iter()
                .find(|(_, k)| {
                    // The variable set this key, one inside it, or one above it.
                    key == *k
                        || key.starts_with(&format!("{k}."))
                        || key.starts_with(&format!("{k}["))
                        || k.starts_with(&format!("{key}."))
                })
                .map_or_else(|| "the environment".to_string(), |(v, k)| shown_var(v, k));
            let message = e.into_inner().to_string();
            let secret = is_secret(&key);
            let key = shown_key(key, &message);
            ConfigError::Load {
                origin: var,
                key: Some(key),
                message: plain_message(&message, secret),
            }
        })?;
        Self::validate(raw)
    }

    /// The tokens of a `POSTFIT_AUTH__TOKENS_FILE`.
    fn tokens_file(path: &Path, var: &str) -> Result<Vec<crate::api::TokenSettings>, ConfigError> {
        let name = format!("{} ({var})", path.display());
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Load {
            origin: name.clone(),
            key: None,
            message: format!("cannot be read: {e}"),
        })?;
        let tokens = from_toml::<TokensFile>(&text, &name, 0, "")?.auth.tokens;
        if tokens.is_empty() {
            return Err(ConfigError::Load {
                origin: name,
                key: Some("auth.tokens".into()),
                message: "holds no [[auth.tokens]] table".into(),
            });
        }
        Ok(tokens)
    }

    /// The `config` crate failed to layer the sources (no value of a token reaches
    /// it: tokens are read above).
    fn layering(e: &config::ConfigError) -> ConfigError {
        ConfigError::Load {
            origin: "the configuration".into(),
            key: None,
            message: e.to_string(),
        }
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
        let deadline = raw.device.call_deadline_s;
        let least = (2.0 * raw.device.block_ms * 1e-3).max(0.1);
        if !(deadline.is_finite() && deadline >= least && deadline <= 600.0) {
            return Err(invalid(
                "device.call_deadline_s",
                format!("= {deadline}: give {least} s (two blocks, at least 0.1 s) to 600 s"),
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
        if !(1..=100_000).contains(&server.max_connections) {
            return Err(invalid(
                "server.max_connections",
                "must be 1 to 100000".into(),
            ));
        }
        if !(1..=server.max_connections).contains(&server.max_connections_per_peer) {
            return Err(invalid(
                "server.max_connections_per_peer",
                "must be 1 to server.max_connections".into(),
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
        crate::logging::parse_filter("logging.filter", &raw.logging.filter)?;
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
        // Each backend's section on its own type: `[simulator]` always (the simulator
        // control RPCs and check-config use it), `[remote]` when it is the backend.
        raw.simulator.validate().map_err(|e| {
            invalid(
                &format!("simulator.{}", e.field),
                format!("{} ({})", e.value, e.expected),
            )
        })?;
        if raw.device.kind == "remote" {
            raw.remote
                .validate()
                .map_err(|(key, message)| invalid(key, message))?;
            // A reconnection (connect, the session, Hello) must fit in the device's
            // deadline, or a slow server is taken for a stuck thread.
            let r = &raw.remote;
            let reconnect_s = f64::from(2 * r.connect_timeout_ms + r.call_timeout_ms) / 1000.0;
            if reconnect_s >= raw.device.call_deadline_s {
                return Err(invalid(
                    "remote.connect_timeout_ms",
                    format!(
                        "two connect timeouts and a call timeout ({reconnect_s} s) must be less than device.call_deadline_s ({} s): a reconnection would look like a stuck device thread",
                        raw.device.call_deadline_s
                    ),
                ));
            }
        }
        Self::check_prescan_pid(&raw)?;
        // Against the simulator's figures, known here; for any other backend the
        // device checks the same against what the backend reports, at start.
        let simulated = raw.device.kind == "simulator";
        let p = &raw.simulator.plant;
        if simulated
            && !(raw.device.rest_v.is_finite()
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
        if simulated {
            raw.scan
                .validate(&Self::simulator_limits(&raw)?)
                .map_err(|e| {
                    invalid(
                        &format!("scan.{}", e.field),
                        format!("{} ({})", e.value, e.expected),
                    )
                })?;
        }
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
        let schedule = raw.device.prescan_schedule();
        let (section, points): (&str, Vec<(Option<usize>, _)>) = match raw.device.prescan_pid {
            Some(g) => ("device.prescan_pid", vec![(None, g)]),
            None => {
                schedule
                    .check_points()
                    .map_err(|message| ConfigError::Invalid {
                        key: "device.prescan_pid_schedule".into(),
                        message,
                    })?;
                (
                    "device.prescan_pid_schedule",
                    schedule
                        .all()
                        .into_iter()
                        .enumerate()
                        .map(|(i, g)| (Some(i), g))
                        .collect(),
                )
            }
        };
        let info = crate::device::backend::expected_info(&raw.device.kind, &raw.simulator)
            .map_err(|e| ConfigError::Invalid {
                key: "device.kind".into(),
                message: e.to_string(),
            })?;
        // A backend known only once it answers: the device checks at start.
        let Some(plant) = info.as_ref().and_then(crate::device::loop_plant) else {
            return Ok(());
        };
        for (index, gains) in points {
            let at = index.map_or(String::new(), |i| format!("[{i}]"));
            stability::check_pid(&gains, &plant, stability::DEFAULT_MARGIN).map_err(|e| {
                let key = match &e {
                    StabilityError::NotANumber { name, .. }
                        if !name.ends_with("_hz")
                            && *name != "damping"
                            && *name != "gain_um_per_v" =>
                    {
                        format!("{section}{at}.{name}")
                    }
                    _ => format!("{section}{at}"),
                };
                ConfigError::Invalid {
                    key,
                    message: e.to_string(),
                }
            })?;
        }
        Ok(())
    }

    /// What check-config cannot check without the backend, and the device checks
    /// against what the backend reports when it starts (empty for the simulator,
    /// whose figures are known from `[simulator]`).
    pub fn checked_at_start(&self) -> Vec<&'static str> {
        if self.raw.device.kind == "simulator" {
            return Vec::new();
        }
        vec![
            "the backend's DeviceInfo (validated)",
            "the prescan PID's stability on its resonance, damping, gain and sensor bandwidth",
            "device.rest_v within its drive range",
            "the scan within its x and y strokes",
            "the block length from its sample rate, within its block bounds",
        ]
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
            crate::device::simulator::y_stroke_um(stroke),
            p.resonance_hz,
            raw.device.max_frame_mib << 20,
            crate::api::MESSAGE_PIXEL_BYTES,
        ))
    }

    /// Checks what the daemon reads beside the configuration before it starts: the
    /// TLS certificate and key (readable, and a PEM chain and key that make a TLS
    /// server), the DAQ link's TLS files (readable), and that the data directory is
    /// not a file. `check-config` and the daemon both call it, before anything is created.
    ///
    /// # Errors
    /// The file that cannot be read or used, by key (the path is named; the key
    /// material never is).
    pub fn check_files(&self) -> Result<(), ConfigError> {
        // The data directory is made at start (not here), so only what is there
        // already is checked: it, or the nearest folder above it, must be a folder.
        let data_dir = &self.raw.storage.data_dir;
        if let Some(there) = data_dir.ancestors().find(|p| p.exists())
            && !there.is_dir()
        {
            return Err(ConfigError::Invalid {
                key: "storage.data_dir".into(),
                message: format!(
                    "{}: {} is not a directory",
                    data_dir.display(),
                    there.display()
                ),
            });
        }
        if self.raw.device.kind == "remote" {
            // The link's TLS files: readable, and PEM that makes a TLS client.
            let remote = &self.raw.remote;
            let tls = remote
                .client_tls()
                .map_err(|(key, message)| ConfigError::Invalid {
                    key: key.into(),
                    message,
                })?;
            if let Some(tls) = tls {
                let ca = if remote.tls_ca.as_os_str().is_empty() {
                    "the system's roots".to_string()
                } else {
                    remote.tls_ca.display().to_string()
                };
                let (key, files) = if remote.tls_cert.as_os_str().is_empty() {
                    ("remote.tls_ca", ca)
                } else {
                    (
                        "remote.tls_cert",
                        format!(
                            "{ca}, {} and {}",
                            remote.tls_cert.display(),
                            remote.tls_key.display()
                        ),
                    )
                };
                tonic::transport::Endpoint::from_static("https://localhost")
                    .tls_config(tls)
                    .map_err(|e| ConfigError::Invalid {
                        key: key.into(),
                        message: format!(
                            "{files} do not make a TLS client (PEM certificates, a PEM key): {}",
                            crate::logging::causes(&e)
                        ),
                    })?;
            }
        }
        let server = &self.raw.server;
        if server.tls_cert.as_os_str().is_empty() {
            return Ok(());
        }
        let read = |key: &str, path: &Path| {
            std::fs::read(path).map_err(|e| ConfigError::Invalid {
                key: key.into(),
                message: format!("{}: {e}", path.display()),
            })
        };
        let cert = read("server.tls_cert", &server.tls_cert)?;
        let key = read("server.tls_key", &server.tls_key)?;
        tonic::transport::Server::builder()
            .tls_config(
                tonic::transport::ServerTlsConfig::new()
                    .identity(tonic::transport::Identity::from_pem(cert, key)),
            )
            .map(drop)
            .map_err(|e| ConfigError::Invalid {
                key: "server.tls_cert".into(),
                message: format!(
                    "{} and {} do not make a TLS identity (a PEM certificate chain and its PEM private key): {}",
                    server.tls_cert.display(),
                    server.tls_key.display(),
                    crate::logging::causes(&e)
                ),
            })
    }

    /// Samples per pacing block (`device.block_ms`) on a backend sampling at
    /// `sample_rate_hz`.
    pub fn block_samples(&self, sample_rate_hz: f64) -> usize {
        ((self.raw.device.block_ms * 1e-3 * sample_rate_hz).round() as usize).max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::ClockKind;
    use std::path::PathBuf;

    fn no_env() -> Vec<(String, String)> {
        Vec::new()
    }

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    }

    #[test]
    fn the_shipped_config_file_parses_and_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/postfitd.toml");
        let loaded = Settings::load_from(Some(&path), no_env()).unwrap();
        assert_eq!(loaded.raw, RawSettings::default());
        assert_eq!(loaded.listen, "127.0.0.1:50051".parse().unwrap());
        assert_eq!(
            loaded.metrics_listen,
            Some("127.0.0.1:9464".parse().unwrap())
        );
    }

    /// The DAQ link's TLS files are checked before start: unreadable, or not PEM
    /// that makes a TLS client, each refused by its key; a CA's certificate passes.
    #[test]
    fn the_daq_links_tls_files_are_checked_by_key() {
        let dir = tempfile::tempdir().unwrap();
        let ca = rcgen::generate_simple_self_signed(vec!["daq.lab".to_string()]).unwrap();
        let good = dir.path().join("ca.pem");
        std::fs::write(&good, ca.cert.pem()).unwrap();
        let garbage = dir.path().join("garbage.pem");
        std::fs::write(
            &garbage,
            "-----BEGIN CERTIFICATE-----\nnot base64\n-----END CERTIFICATE-----\n",
        )
        .unwrap();
        let checked = |tls_ca: &Path| {
            let mut raw = RawSettings::default();
            raw.device.kind = "remote".into();
            raw.remote.address = "https://daq.lab:50061".into();
            raw.remote.tls_ca = tls_ca.to_owned();
            Settings::validate(raw).unwrap().check_files()
        };
        assert!(checked(&good).is_ok());
        for bad in [garbage, dir.path().join("missing.pem")] {
            match checked(&bad) {
                Err(ConfigError::Invalid { key, message }) => {
                    assert_eq!(key, "remote.tls_ca", "{message}");
                    assert!(message.contains(&*bad.to_string_lossy()), "{message}");
                }
                other => panic!("{}: {other:?}", bad.display()),
            }
        }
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
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("listen_port"), "{err}");
    }

    #[test]
    fn a_bad_value_is_refused_by_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, "[scan]\npixels = 0\n").unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("scan.pixels"), "{err}");
        std::fs::write(&path, "[device]\nclock = \"sundial\"\n").unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("sundial"), "{err}");
    }

    #[test]
    fn connection_bounds_are_checked_by_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        for (toml, key) in [
            ("idle_timeout_s = 0.0", "server.idle_timeout_s"),
            ("max_connections = 0", "server.max_connections"),
            (
                "max_connections = 10\nmax_connections_per_peer = 11",
                "server.max_connections_per_peer",
            ),
            ("idle_timeout_s = 1e9", "server.idle_timeout_s"),
            (
                "max_streams_per_connection = 0",
                "server.max_streams_per_connection",
            ),
            // One answer of the largest frame at the defaults takes 192 MiB.
            (
                "max_response_mib_per_connection = 191",
                "server.max_response_mib_per_connection",
            ),
            (
                "max_response_mib_per_connection = 300\nmax_response_mib = 299",
                "server.max_response_mib",
            ),
        ] {
            std::fs::write(&path, format!("[server]\n{toml}\n")).unwrap();
            let err = Settings::load_from(Some(&path), no_env())
                .unwrap_err()
                .to_string();
            assert!(err.starts_with(key), "{toml}: {err}");
        }
        // With smaller frames (device.max_frame_mib), a smaller budget will do.
        std::fs::write(
            &path,
            "[server]\nmax_response_mib_per_connection = 1\nmax_response_mib = 1\n[device]\nmax_frame_mib = 1\n[scan]\npixels = 64\nlines = 64\n",
        )
        .unwrap();
        Settings::load_from(Some(&path), no_env()).unwrap();
    }

    #[test]
    fn an_unknown_backend_is_refused_listing_the_backends() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.toml");
        std::fs::write(&path, "[device]\nkind = \"nidaq\"\n").unwrap();
        let err = Settings::load_from(Some(&path), no_env())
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
        let loaded = Settings::load_from(Some(&path), no_env()).unwrap();
        let plant = &loaded.raw.simulator.plant;
        assert_eq!(plant.hysteresis, HysteresisModel::PrandtlIshlinskii);
        assert_eq!(plant.creep_gamma, 0.01);
        std::fs::write(
            &path,
            "[simulator.plant]\nhysteresis = \"prandtl_ishlinskii\"\n[simulator.plant.prandtl_ishlinskii]\nthresholds_v = [10.0, 20.0]\nweights = [0.7, 0.6]\n",
        )
        .unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("simulator.plant.prandtl_ishlinskii.weights"),
            "{err}"
        );
        std::fs::write(&path, "[simulator.plant]\ncreep_tau_s = -1.0\n").unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("simulator.plant.creep_tau_s"), "{err}");
    }

    #[test]
    fn the_prescan_pid_is_a_setting_checked_for_stability() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pid.toml");
        // No gains given: the schedule, gentle below 3 lines/s, moderate from 3,
        // high-gain from 7.
        let s = Settings::load_from(None, no_env()).unwrap();
        assert_eq!(s.raw.device.prescan_pid, None);
        let schedule = s.raw.device.prescan_schedule();
        assert_eq!(schedule.gains(1.0), postfit_core::control::PidGains::GENTLE);
        assert_eq!(
            schedule.gains(4.0),
            postfit_core::control::PidGains::MODERATE
        );
        assert_eq!(schedule.gains(10.0), postfit_core::control::PidGains::HIGH);
        // Explicit gains, written out, override it at every rate.
        std::fs::write(
            &path,
            "[device.prescan_pid]\nkp_v_per_um = 0.05\nki_v_per_um_s = 5.0e4\nkd_v_s_per_um = 3.5e-4\nderivative_filter_s = 20e-6\n",
        )
        .unwrap();
        let s = Settings::load_from(Some(&path), no_env()).unwrap();
        assert_eq!(
            s.raw.device.prescan_pid,
            Some(postfit_core::control::PidGains::HIGH)
        );
        assert_eq!(
            s.raw.device.prescan_schedule().gains(0.5),
            postfit_core::control::PidGains::HIGH
        );
        // Ten times the derivative gain: the loop rings up at the resonance.
        std::fs::write(&path, "[device.prescan_pid]\nkd_v_s_per_um = 3.5e-3\n").unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("device.prescan_pid: "), "{err}");
        assert!(err.contains("unstable"), "{err}");
        std::fs::write(&path, "[device.prescan_pid]\nkp_v_per_um = -1.0\n").unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("device.prescan_pid.kp_v_per_um"), "{err}");
        std::fs::write(&path, "[device.prescan_pid]\nkp = 1.0\n").unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.contains("kp"), "{err}");
    }

    #[test]
    fn a_schedule_in_a_file_replaces_the_built_in_one_and_each_point_is_checked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("schedule.toml");
        let point = |from: f64, ki: f64, kd: f64| {
            format!(
                "[[device.prescan_pid_schedule]]\nfrom_line_rate_hz = {from:?}\nkp_v_per_um = 0.05\nki_v_per_um_s = {ki:?}\nkd_v_s_per_um = {kd:?}\nderivative_filter_s = 2e-5\n"
            )
        };
        // One point: the whole schedule, at every rate.
        std::fs::write(&path, point(0.0, 2.0e4, 1e-4)).unwrap();
        let s = Settings::load_from(Some(&path), no_env()).unwrap();
        let schedule = s.raw.device.prescan_schedule();
        assert_eq!(schedule.points.len(), 1);
        assert_eq!(schedule.gains(0.5).ki_v_per_um_s, 2.0e4);
        assert_eq!(schedule.gains(20.0).ki_v_per_um_s, 2.0e4);
        // An unstable second point is named by its index.
        std::fs::write(&path, point(0.0, 5.0e3, 0.0) + &point(3.0, 5.0e4, 3.5e-3)).unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("device.prescan_pid_schedule[1]: "), "{err}");
        assert!(err.contains("unstable"), "{err}");
        // Points must start at 0 and rise.
        std::fs::write(&path, point(1.0, 5.0e3, 0.0)).unwrap();
        let err = Settings::load_from(Some(&path), no_env())
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("device.prescan_pid_schedule: "), "{err}");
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
        let env = env(&[
            ("POSTFIT_SERVER__LISTEN", "127.0.0.1:2000"),
            ("POSTFIT_DEVICE__CLOCK", "virtual"),
            ("POSTFIT_STORAGE__DATA_DIR", "/tmp/x"),
            ("POSTFIT_SCAN__PIXELS", "64"),
        ]);
        let s = Settings::load_from(Some(&path), env).unwrap();
        assert_eq!(s.listen, "127.0.0.1:2000".parse().unwrap());
        assert_eq!(s.raw.device.clock, ClockKind::Virtual);
        assert_eq!(s.raw.storage.data_dir, PathBuf::from("/tmp/x"));
        assert_eq!(s.raw.scan.pixels, 64);
    }

    #[test]
    fn metrics_can_be_switched_off_and_need_their_own_port() {
        let off = Settings::load_from(None, env(&[("POSTFIT_METRICS__ENABLED", "false")])).unwrap();
        assert_eq!(off.metrics_listen, None);
        let moved =
            Settings::load_from(None, env(&[("POSTFIT_METRICS__LISTEN", "127.0.0.1:19464")]))
                .unwrap();
        assert_eq!(
            moved.metrics_listen,
            Some("127.0.0.1:19464".parse().unwrap())
        );
        let err = Settings::load_from(None, env(&[("POSTFIT_METRICS__LISTEN", "127.0.0.1:50051")]))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("metrics.listen"), "{err}");
        let err = Settings::load_from(None, env(&[("POSTFIT_METRICS__LISTEN", "nowhere")]))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("metrics.listen"), "{err}");
    }

    #[test]
    fn a_variable_is_read_as_its_key_is_typed_and_named_when_wrong() {
        // A string key keeps digits as text; a list of numbers takes a comma list.
        let s = Settings::load_from(
            None,
            env(&[
                ("POSTFIT_STORAGE__DATA_DIR", "2024"),
                ("POSTFIT_SIMULATOR__PLANT__HYSTERESIS", "prandtl_ishlinskii"),
                (
                    "POSTFIT_SIMULATOR__PLANT__PRANDTL_ISHLINSKII__THRESHOLDS_V",
                    "10, 20",
                ),
                (
                    "POSTFIT_SIMULATOR__PLANT__PRANDTL_ISHLINSKII__WEIGHTS",
                    "[0.3, 0.2]",
                ),
                ("POSTFIT_SERVER__CORS_ORIGINS", ""),
            ]),
        )
        .unwrap();
        assert_eq!(s.raw.storage.data_dir, PathBuf::from("2024"));
        let pi = &s.raw.simulator.plant.prandtl_ishlinskii;
        assert_eq!(pi.thresholds_v, [10.0, 20.0]);
        assert_eq!(pi.weights, [0.3, 0.2]);
        assert!(s.raw.server.cors_origins.is_empty());
        // The variable that set a wrong value is named, with the key.
        let err = Settings::load_from(None, env(&[("POSTFIT_SCAN__PIXELS", "many")]))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("POSTFIT_SCAN__PIXELS: scan.pixels: "),
            "{err}"
        );
        // An unknown key, listing the section's keys.
        let err = Settings::load_from(None, env(&[("POSTFIT_SERVER__PORT", "1")]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("`port`") && err.contains("listen"), "{err}");
    }

    #[test]
    fn postfitctls_variables_are_not_daemon_keys() {
        let s = Settings::load_from(
            None,
            env(&[
                ("POSTFIT_TOKEN", "tok-1234567890abcdef"),
                ("POSTFIT_ADDR", "http://127.0.0.1:1"),
                ("POSTFIT_LEASE", "l-1"),
            ]),
        )
        .unwrap();
        assert_eq!(s.raw, RawSettings::default());
    }
}
