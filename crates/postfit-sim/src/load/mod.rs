//! `postfit-sim load`: the daemon's streams and unary calls under load (issue #4),
//! measured against the real daemon ([`postfit::daemon::run`]) started in-process on
//! loopback.
//!
//! Two measurements:
//!
//! 1. **Frames under stream load** ([`frames`]). A frame (or several) with no extra
//!    load, then on a fresh daemon the same frames while `streams` clients read
//!    `WatchStatus` and one more client ([`stalled`]) opens `WatchStatus` and
//!    `WatchTelemetry` and never reads. Both on the real-time clock (frame wall time
//!    and the device's worst lateness against its schedule) and on the virtual clock
//!    (frame wall time under CPU contention).
//! 2. **`GetStatus` latency** ([`status`]) from `status_clients` clients, each on its
//!    own connection and paced with [`tokio::time::interval`], on an idle daemon and
//!    (optionally) while a real-time frame runs.
//!
//! Every daemon ([`daemon`]) gets a fresh temporary data directory and its own tokio
//! runtime on its own thread (as `postfitd` has one), so that the clients, which run
//! on the caller's runtime, are scheduled apart from the server as separate processes
//! would be; on a small machine they still share the cores. Every wait is bounded: a
//! hung daemon or client ends the run with an error, never a hang.
//!
//! This module holds what to run ([`LoadConfig`]) and the run itself ([`run`]); the
//! results are [`rows`], shown by [`render`], their percentiles from [`stats`].

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, ensure};
use serde::Serialize;

use postfit::config::{RawSettings, Settings};
use postfit::device::ClockKind;

pub(crate) mod client;
pub(crate) mod daemon;
mod frames;
mod render;
mod rows;
mod stalled;
mod stats;
mod status;

pub use render::render_text;
pub use rows::LoadRow;
use rows::checks;

/// The bound on the frame time under stream load, % of the unloaded one (issue #4).
pub const FRAME_TIME_TARGET_PCT: f64 = 5.0;
/// The bound on the p99 `GetStatus` latency, ms (issue #4).
pub const STATUS_P99_TARGET_MS: f64 = 5.0;
/// Longest a connection or a stream's first message may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);

/// The scan of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameSize {
    /// Pixels per line.
    pub pixels: u32,
    /// Lines per frame.
    pub lines: u32,
    /// Lines per second.
    pub line_rate_hz: f64,
}

impl std::fmt::Display for FrameSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} × {} @ {} lines/s",
            self.pixels, self.lines, self.line_rate_hz
        )
    }
}

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadConfig {
    /// The frame on the real-time clock.
    pub realtime_frame: FrameSize,
    /// Frames per real-time scenario (the same daemon, one after another).
    pub realtime_frames: usize,
    /// The frame on the virtual clock.
    pub virtual_frame: FrameSize,
    /// Frames per virtual-clock scenario.
    pub virtual_frames: usize,
    /// Run the real-time frame scenarios.
    pub realtime: bool,
    /// Run the virtual-clock frame scenarios.
    pub virtual_clock: bool,
    /// `WatchStatus` readers in the loaded scenarios.
    pub streams: usize,
    /// HTTP/2 connections the readers share, round robin (`streams` = one each).
    pub connections: usize,
    /// Add the client that opens `WatchStatus` and `WatchTelemetry` and never reads.
    pub stalled: bool,
    /// The stalled client's HTTP/2 stream and connection window, bytes: how much
    /// its transport takes in before the daemon's side backs up.
    pub stalled_window_bytes: u32,
    /// Run the `GetStatus` latency scenarios.
    pub status: bool,
    /// Also measure `GetStatus` while a real-time frame runs.
    pub status_during_frame: bool,
    /// `GetStatus` clients, one connection each.
    pub status_clients: usize,
    /// `GetStatus` requests per second over all clients.
    pub status_rate_hz: f64,
    /// Measured seconds of the `GetStatus` run.
    pub status_duration_s: f64,
    /// Unmeasured seconds before it, at the same pace.
    pub status_warmup_s: f64,
    /// The simulator's seed.
    pub seed: u64,
    /// Longest any one frame (or the latency run) may take, s.
    pub timeout_s: f64,
}

impl Default for LoadConfig {
    fn default() -> Self {
        Self {
            realtime_frame: FrameSize {
                pixels: 64,
                lines: 32,
                line_rate_hz: 10.0,
            },
            realtime_frames: 1,
            virtual_frame: FrameSize {
                pixels: 256,
                lines: 256,
                line_rate_hz: 4.0,
            },
            virtual_frames: 5,
            realtime: true,
            virtual_clock: true,
            streams: 200,
            connections: 200,
            stalled: true,
            stalled_window_bytes: 65_535,
            status: true,
            status_during_frame: true,
            status_clients: 8,
            status_rate_hz: 1000.0,
            status_duration_s: 10.0,
            status_warmup_s: 1.0,
            seed: 1,
            timeout_s: 120.0,
        }
    }
}

impl LoadConfig {
    /// Checks every value, naming the flag of `postfit-sim load` that sets it.
    ///
    /// # Errors
    /// The first value out of range.
    pub fn validate(&self) -> Result<()> {
        self.validate_counts()?;
        self.validate_rates()?;
        // The frames are checked by the daemon's own settings validation.
        for (flag, frame) in [
            ("--realtime-*", self.realtime_frame),
            ("--virtual-*", self.virtual_frame),
        ] {
            let raw = self.raw(ClockKind::Virtual, frame, PathBuf::from("."));
            Settings::validate(raw).with_context(|| format!("the frame of {flag} ({frame})"))?;
        }
        Ok(())
    }

    /// The counts: frames, clients, streams, connections, the stalled window.
    fn validate_counts(&self) -> Result<()> {
        for (flag, n) in [
            ("--realtime-frames", self.realtime_frames),
            ("--virtual-frames", self.virtual_frames),
            ("--status-clients", self.status_clients),
        ] {
            ensure!((1..=1000).contains(&n), "{flag} must be 1 to 1000, got {n}");
        }
        ensure!(
            self.streams <= 10_000,
            "--streams must be 0 to 10000, got {}",
            self.streams
        );
        ensure!(
            self.streams == 0 || (1..=self.streams).contains(&self.connections),
            "--connections must be 1 to --streams ({}), got {}",
            self.streams,
            self.connections
        );
        ensure!(
            self.stalled_window_bytes >= 65_535,
            "--stalled-window must be at least 65535 bytes (the HTTP/2 minimum default), got {}",
            self.stalled_window_bytes
        );
        Ok(())
    }

    /// The rates and durations of the `GetStatus` run, and the timeout.
    fn validate_rates(&self) -> Result<()> {
        for (flag, v) in [
            ("--status-rate", self.status_rate_hz),
            ("--status-duration-s", self.status_duration_s),
            ("--timeout-s", self.timeout_s),
        ] {
            ensure!(
                v.is_finite() && v > 0.0 && v <= 1e6,
                "{flag} must be a number > 0 (at most 1e6), got {v}"
            );
        }
        ensure!(
            self.status_warmup_s.is_finite() && (0.0..=600.0).contains(&self.status_warmup_s),
            "--status-warmup-s must be 0 to 600, got {}",
            self.status_warmup_s
        );
        let per_client = self.status_rate_hz / self.status_clients as f64;
        ensure!(
            per_client * self.status_duration_s <= 10_000_000.0,
            "--status-rate × --status-duration-s is over 10 million requests a client"
        );
        Ok(())
    }

    /// The daemon's settings: loopback, metrics on a free port, `frame`.
    fn raw(&self, clock: ClockKind, frame: FrameSize, data_dir: PathBuf) -> RawSettings {
        let mut raw = RawSettings::default();
        raw.server.listen = "127.0.0.1:0".into();
        raw.server.max_streams = raw.server.max_streams.max(self.streams + 16);
        raw.metrics.listen = "127.0.0.1:0".into();
        raw.device.clock = clock;
        raw.device.seed = self.seed;
        raw.storage.data_dir = data_dir;
        raw.scan.pixels = frame.pixels;
        raw.scan.lines = frame.lines;
        raw.scan.line_rate_hz = frame.line_rate_hz;
        raw
    }

    /// Longest any one frame (or the latency run) may take.
    fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.timeout_s)
    }
}

/// The clock's name in the rows (`realtime`, `virtual`).
fn clock_name(clock: ClockKind) -> &'static str {
    match clock {
        ClockKind::Realtime => "realtime",
        ClockKind::Virtual => "virtual",
    }
}

/// Runs every scenario `config` asks for; `progress` hears one line as each starts.
/// The rows end with the checks against the targets ([`checks`]).
///
/// # Errors
/// A configuration out of range, a daemon that fails, a client that fails or a wait
/// that runs out.
pub async fn run(config: &LoadConfig, progress: &(dyn Fn(&str) + Sync)) -> Result<Vec<LoadRow>> {
    config.validate()?;
    let mut rows = Vec::new();
    let mut clocks = Vec::new();
    if config.realtime {
        clocks.push((
            ClockKind::Realtime,
            config.realtime_frame,
            config.realtime_frames,
        ));
    }
    if config.virtual_clock {
        clocks.push((
            ClockKind::Virtual,
            config.virtual_frame,
            config.virtual_frames,
        ));
    }
    for (clock, frame, count) in clocks {
        let unloaded = frames::Scenario {
            clock,
            frame,
            frames: count,
            streams: 0,
            stalled: false,
        };
        let base = frames::run(config, &unloaded, progress)
            .await
            .with_context(|| format!("{} clock, no load", clock_name(clock)))?;
        rows.push(LoadRow::Frame(base));
        let loaded = frames::Scenario {
            streams: config.streams,
            stalled: config.stalled,
            ..unloaded
        };
        let loaded = frames::run(config, &loaded, progress)
            .await
            .with_context(|| format!("{} clock, under stream load", clock_name(clock)))?;
        rows.push(LoadRow::Frame(loaded));
    }
    if config.status {
        let mut cases = vec![false];
        if config.status_during_frame {
            cases.push(true);
        }
        for during_frame in cases {
            let run = status::run(config, during_frame, progress)
                .await
                .context("GetStatus latency")?;
            rows.push(LoadRow::Status(run));
        }
    }
    let checks = checks(&rows);
    rows.extend(checks.into_iter().map(LoadRow::Check));
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_bad_values_name_their_flag() {
        LoadConfig::default().validate().unwrap();
        let bad = LoadConfig {
            connections: 0,
            ..LoadConfig::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("--connections")
        );
        let bad = LoadConfig {
            status_rate_hz: -1.0,
            ..LoadConfig::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("--status-rate")
        );
        let bad = LoadConfig {
            virtual_frame: FrameSize {
                pixels: 1,
                lines: 8,
                line_rate_hz: 4.0,
            },
            ..LoadConfig::default()
        };
        assert!(format!("{:#}", bad.validate().unwrap_err()).contains("pixels"));
    }
}
