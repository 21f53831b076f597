//! The results of `postfit-sim load` as rows: one per frame scenario, one per
//! `GetStatus` scenario, then the checks against the targets of issue #4. With
//! `--json` each row is one JSON object a line whose `table` field says which of
//! `load_frame`, `load_status` or `load_check` it is.

use serde::Serialize;

use super::stats::Percentiles;
use super::{FRAME_TIME_TARGET_PCT, FrameSize, STATUS_P99_TARGET_MS};

/// One frame of a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameTiming {
    /// Wall time from sending `StartFrame` to the monitor's `JOB_ENDED`, s.
    pub wall_s: f64,
    /// Device time of the frame job, prescan included (`Frame.duration_s`), s.
    pub device_s: f64,
    /// Device time of its prescan + fit + refinement, s.
    pub prescan_device_s: f64,
}

/// What the `WatchStatus` readers of a loaded scenario saw.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReaderSummary {
    /// Readers.
    pub readers: usize,
    /// HTTP/2 connections they shared.
    pub connections: usize,
    /// Events (after the snapshot) the monitor, the control client's own stream, saw
    /// during the frames: what every reader should see.
    pub monitor_events: u64,
    /// Fewest events one reader received.
    pub events_min: u64,
    /// Median events per reader.
    pub events_median: u64,
    /// Most events one reader received.
    pub events_max: u64,
    /// Readers that were told `lagged > 0` at least once.
    pub readers_lagged: usize,
    /// Sum of the `lagged` counts over all readers.
    pub lagged_total: u64,
    /// Readers that did not see every frame's `JOB_ENDED`.
    pub readers_missed_end: usize,
    /// How much later than the monitor a reader saw a frame's `JOB_ENDED`: median
    /// over readers and frames, ms (negative: earlier).
    pub end_delay_p50_ms: f64,
    /// Likewise, the worst, ms.
    pub end_delay_max_ms: f64,
}

/// What became of the client that never read. After the frames it starts reading;
/// a prescan is then run so that fresh messages follow its gap and carry the count
/// of those the daemon dropped for it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StalledSummary {
    /// Its HTTP/2 window, bytes.
    pub window_bytes: u32,
    /// Status streams open while the frames ran (the daemon's metrics): the readers,
    /// the monitor and the stalled one.
    pub open_status_streams: u64,
    /// Telemetry streams open while the frames ran.
    pub open_telemetry_streams: u64,
    /// Status events it received on waking (buffered, then the prescan's).
    pub status_received: u64,
    /// The `lagged` counts it was told on its status stream: events dropped for it.
    pub status_lagged: u64,
    /// Telemetry batches it received on waking.
    pub telemetry_received: u64,
    /// The `lagged` counts it was told on its telemetry stream.
    pub telemetry_lagged: u64,
}

/// One frame scenario: a fresh daemon, its frames, its lateness.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameRun {
    /// `realtime` or `virtual`.
    pub clock: String,
    /// `none` or `streams`.
    pub load: String,
    /// The frame.
    pub frame: FrameSize,
    /// Each frame.
    pub frames: Vec<FrameTiming>,
    /// Median frame wall time, s.
    pub wall_median_s: f64,
    /// Shortest, s.
    pub wall_min_s: f64,
    /// Longest, s.
    pub wall_max_s: f64,
    /// The device's worst lateness since start before the first frame, s.
    pub max_lateness_before_s: f64,
    /// The device's worst lateness since start after the last frame, s.
    pub max_lateness_s: f64,
    /// The pacing block, ms (a block later than this would underrun a
    /// double-buffered DAQ).
    pub block_ms: f64,
    /// The readers, in a loaded run.
    pub readers: Option<ReaderSummary>,
    /// The stalled client, in a loaded run with one.
    pub stalled: Option<StalledSummary>,
}

/// One `GetStatus` latency scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StatusRun {
    /// `idle` or `realtime_frame` (a real-time frame runs throughout).
    pub during: String,
    /// Clients, one connection each.
    pub clients: usize,
    /// Requests per second asked for, over all clients.
    pub target_rate_hz: f64,
    /// Measured seconds (after the warm-up).
    pub duration_s: f64,
    /// Requests the pacing asked for in the measured window (rate × duration).
    pub scheduled: u64,
    /// Requests sent in the measured window.
    pub requests: u64,
    /// Of those, answered with an error or not within the request timeout (1 s).
    pub errors: u64,
    /// Requests not sent because their client already had 256 unanswered.
    pub skipped: u64,
    /// Answered requests per second of measured wall time.
    pub achieved_rate_hz: f64,
    /// Latency from sending a request to its answer.
    pub latency: Percentiles,
    /// Latency from the time the request was due by the pacing (adds the timer's and
    /// the client runtime's delay in sending it).
    pub latency_from_schedule: Percentiles,
    /// The device's worst lateness since start at the end (a frame runs in
    /// `realtime_frame`), s.
    pub max_lateness_s: f64,
}

/// A figure against its target.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// What is compared.
    pub what: String,
    /// The measured value.
    pub value: f64,
    /// Its unit.
    pub unit: String,
    /// The target, in words.
    pub target: String,
    /// Whether it was met.
    pub met: bool,
}

/// Everything measured, as rows (one JSON object a line, with a `table` field).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "table", rename_all = "snake_case")]
pub enum LoadRow {
    /// A frame scenario.
    #[serde(rename = "load_frame")]
    Frame(FrameRun),
    /// A `GetStatus` latency scenario.
    #[serde(rename = "load_status")]
    Status(StatusRun),
    /// A figure against its target.
    #[serde(rename = "load_check")]
    Check(Check),
}

/// The checks of the measured runs against the targets: for each clock with both an
/// unloaded and a loaded frame run, the frame time's change, the real-time lateness
/// and the readers' lag; for each `GetStatus` run, its p99.
pub fn checks(rows: &[LoadRow]) -> Vec<Check> {
    let runs: Vec<&FrameRun> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Frame(f) => Some(f),
            _ => None,
        })
        .collect();
    let mut out = Vec::new();
    for clock in ["realtime", "virtual"] {
        let base = runs.iter().find(|r| r.clock == clock && r.load == "none");
        let loaded = runs
            .iter()
            .find(|r| r.clock == clock && r.load == "streams");
        if let (Some(base), Some(loaded)) = (base, loaded) {
            out.extend(frame_checks(base, loaded));
        }
    }
    out.extend(rows.iter().filter_map(|row| match row {
        LoadRow::Status(s) => Some(status_check(s)),
        _ => None,
    }));
    out
}

/// A loaded frame run against the unloaded one of its clock.
fn frame_checks(base: &FrameRun, loaded: &FrameRun) -> Vec<Check> {
    let clock = &loaded.clock;
    let mut out = Vec::new();
    let change = (loaded.wall_median_s / base.wall_median_s - 1.0) * 100.0;
    out.push(Check {
        what: format!("{clock}: median frame wall time under stream load, change"),
        value: change,
        unit: "%".into(),
        target: format!("≤ {FRAME_TIME_TARGET_PCT} %"),
        met: change <= FRAME_TIME_TARGET_PCT,
    });
    if clock == "realtime" {
        let ms = loaded.max_lateness_s * 1e3;
        out.push(Check {
            what: format!(
                "realtime: device's worst lateness under stream load (without: {:.3} ms)",
                base.max_lateness_s * 1e3
            ),
            value: ms,
            unit: "ms".into(),
            target: format!(
                "no deadline missed: < one {} ms pacing block",
                loaded.block_ms
            ),
            met: ms < loaded.block_ms,
        });
    }
    if let Some(r) = &loaded.readers {
        out.push(Check {
            what: format!("{clock}: readers told lagged > 0"),
            value: r.readers_lagged as f64,
            unit: "readers".into(),
            target: "0 (the device publishes a few hundred events a frame)".into(),
            met: r.readers_lagged == 0 && r.readers_missed_end == 0,
        });
    }
    out
}

/// A `GetStatus` run's p99 against its target; met only with no errors, nothing
/// skipped and at least 95 % of the rate asked for.
fn status_check(s: &StatusRun) -> Check {
    Check {
        what: format!(
            "GetStatus p99 latency, {} ({} clients, {} req/s asked, {:.0} achieved, {} errors)",
            s.during, s.clients, s.target_rate_hz, s.achieved_rate_hz, s.errors
        ),
        value: s.latency.p99_ms,
        unit: "ms".into(),
        target: format!("≤ {STATUS_P99_TARGET_MS} ms on loopback"),
        met: s.latency.p99_ms <= STATUS_P99_TARGET_MS
            && s.errors == 0
            && s.skipped == 0
            && s.achieved_rate_hz >= 0.95 * s.target_rate_hz,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::load::LoadConfig;
    use serde_json::{Value, json};

    fn frame_run(load: &str, wall_s: f64, lateness_s: f64) -> FrameRun {
        FrameRun {
            clock: "realtime".into(),
            load: load.into(),
            frame: LoadConfig::default().realtime_frame,
            frames: vec![FrameTiming {
                wall_s,
                device_s: 4.5,
                prescan_device_s: 1.25,
            }],
            wall_median_s: wall_s,
            wall_min_s: wall_s,
            wall_max_s: wall_s,
            max_lateness_before_s: 0.0,
            max_lateness_s: lateness_s,
            block_ms: 10.0,
            readers: None,
            stalled: None,
        }
    }

    fn status_run(p99_ms: f64) -> StatusRun {
        StatusRun {
            during: "idle".into(),
            clients: 8,
            target_rate_hz: 1000.0,
            duration_s: 10.0,
            scheduled: 10_000,
            requests: 10_000,
            errors: 0,
            skipped: 0,
            achieved_rate_hz: 999.5,
            latency: Percentiles {
                p50_ms: 0.25,
                p90_ms: 0.5,
                p99_ms,
                p999_ms: 2.0,
                max_ms: 4.0,
            },
            latency_from_schedule: Percentiles::default(),
            max_lateness_s: 0.0,
        }
    }

    /// The sorted keys of a JSON object.
    fn keys(v: &Value) -> Vec<&str> {
        let mut k: Vec<&str> = v
            .as_object()
            .expect("an object")
            .keys()
            .map(String::as_str)
            .collect();
        k.sort_unstable();
        k
    }

    #[test]
    fn a_frame_row_is_tagged_load_frame_with_its_fields() {
        let row = serde_json::to_value(LoadRow::Frame(frame_run("none", 4.5, 0.0))).unwrap();
        assert_eq!(row["table"], "load_frame");
        assert_eq!(
            keys(&row),
            [
                "block_ms",
                "clock",
                "frame",
                "frames",
                "load",
                "max_lateness_before_s",
                "max_lateness_s",
                "readers",
                "stalled",
                "table",
                "wall_max_s",
                "wall_median_s",
                "wall_min_s",
            ]
        );
        assert_eq!(
            row["frame"],
            json!({"pixels": 64, "lines": 32, "line_rate_hz": 10.0})
        );
        assert_eq!(
            row["frames"],
            json!([{"wall_s": 4.5, "device_s": 4.5, "prescan_device_s": 1.25}])
        );
        assert_eq!(row["readers"], Value::Null);
    }

    #[test]
    fn a_status_row_is_tagged_load_status_with_its_percentiles() {
        let row = serde_json::to_value(LoadRow::Status(status_run(0.75))).unwrap();
        assert_eq!(row["table"], "load_status");
        assert_eq!(
            keys(&row),
            [
                "achieved_rate_hz",
                "clients",
                "duration_s",
                "during",
                "errors",
                "latency",
                "latency_from_schedule",
                "max_lateness_s",
                "requests",
                "scheduled",
                "skipped",
                "table",
                "target_rate_hz",
            ]
        );
        assert_eq!(
            row["latency"],
            json!({"p50_ms": 0.25, "p90_ms": 0.5, "p99_ms": 0.75, "p999_ms": 2.0, "max_ms": 4.0})
        );
    }

    #[test]
    fn a_check_row_is_tagged_load_check() {
        let row = serde_json::to_value(LoadRow::Check(Check {
            what: "x".into(),
            value: 1.5,
            unit: "ms".into(),
            target: "≤ 5 ms".into(),
            met: true,
        }))
        .unwrap();
        assert_eq!(
            row,
            json!({"table": "load_check", "what": "x", "value": 1.5, "unit": "ms", "target": "≤ 5 ms", "met": true})
        );
    }

    #[test]
    fn checks_compare_loaded_with_unloaded() {
        let rows = [
            LoadRow::Frame(frame_run("none", 4.0, 0.001)),
            LoadRow::Frame(frame_run("streams", 4.3, 0.02)),
        ];
        let c = checks(&rows);
        assert_eq!(c.len(), 2);
        assert!((c[0].value - 7.5).abs() < 1e-9 && !c[0].met);
        assert!((c[1].value - 20.0).abs() < 1e-9 && !c[1].met);
        let rows = [
            LoadRow::Frame(frame_run("none", 4.0, 0.001)),
            LoadRow::Frame(frame_run("streams", 4.1, 0.002)),
        ];
        assert!(checks(&rows).iter().all(|c| c.met));
    }

    #[test]
    fn a_status_check_needs_the_p99_the_rate_and_no_errors() {
        let c = checks(&[LoadRow::Status(status_run(4.9))]);
        assert_eq!(c.len(), 1);
        assert!(c[0].met && c[0].value == 4.9 && c[0].unit == "ms");
        assert!(!checks(&[LoadRow::Status(status_run(5.1))])[0].met);
        let slow = StatusRun {
            achieved_rate_hz: 900.0,
            ..status_run(1.0)
        };
        assert!(!checks(&[LoadRow::Status(slow)])[0].met);
        let failing = StatusRun {
            errors: 1,
            ..status_run(1.0)
        };
        assert!(!checks(&[LoadRow::Status(failing)])[0].met);
    }
}
