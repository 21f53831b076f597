//! `[device]` and `[faults]`: the scanner's backend and thread, its pacing and limits,
//! the prescan's PID, and what makes a prescan or a fit fail.

use serde::{Deserialize, Serialize};

use super::ClockKind;
use postfit_core::control::{PidGains, PidSchedule, SchedulePoint};

/// What a frame does when its prescan fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrescanFailure {
    /// The frame is not started; the scanner is parked in FAULT.
    Abort,
    /// The frame is taken with the last good fit (for the same scan line), with a
    /// warning in its metadata; the scanner reports a WARNING fault.
    UseLastGoodFit,
}

/// `[faults]`: what makes a prescan or fit fail, and what a frame does then.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FaultSettings {
    /// `abort` or `use_last_good_fit`.
    pub prescan_failure: PrescanFailure,
    /// Largest RMS tracking error of a prescan or a refinement cycle, % of the scan
    /// range (a working loop tracks to ≈ 0.3 %).
    pub max_tracking_error_pct: f64,
    /// Largest RMS residual of the fit, V, in either direction.
    pub max_fit_residual_v: f64,
    /// After a CRITICAL fault (the device thread panicked or the device was lost) and
    /// the park that follows it, the daemon stops and `postfitd` exits with status 70,
    /// so that its service manager (`Restart=on-failure`) starts it again with its
    /// saved fit. `false` keeps it up, answering UNAVAILABLE with its status readable,
    /// until it is restarted by hand.
    pub exit_on_critical: bool,
}

impl Default for FaultSettings {
    fn default() -> Self {
        Self {
            prescan_failure: PrescanFailure::Abort,
            max_tracking_error_pct: 5.0,
            max_fit_residual_v: 2.0,
            exit_on_critical: true,
        }
    }
}

/// `[device]`: the scanner and its thread.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeviceSettings {
    /// `realtime` (paced to the wall clock) or `virtual` (as fast as the CPU allows).
    pub clock: ClockKind,
    /// The backend: one of [`super::backend::KINDS`] (`simulator`, its parameters in
    /// `[simulator]`).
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
    /// The amplifier's slew limit, applied to every sample on every path, V/s.
    pub max_slew_v_per_s: f64,
    /// Memory a frame job may hold, MiB: bounds pixels × lines.
    pub max_frame_mib: u64,
    /// `[device.prescan_pid]`: explicit gains for the PID of the prescan, the
    /// approach and closed-loop frames at every line rate (kp_v_per_um, ki_v_per_um_s,
    /// kd_v_s_per_um, derivative_filter_s; a key left out keeps the high-gain
    /// tuning's). Left out (the default), the gains follow `prescan_pid_schedule`.
    pub prescan_pid: Option<PidGains>,
    /// `[[device.prescan_pid_schedule]]`: the gains by line rate, each point from its
    /// `from_line_rate_hz` up to the next point's, the first from 0 (default:
    /// [`postfit_core::control::pid::DEFAULT_SCHEDULE`], the gentle tuning below 3
    /// lines/s, the moderate one from 3 lines/s, the high-gain one from 7 lines/s). Every point is checked for a stable
    /// loop against the scanner's resonance before use.
    pub prescan_pid_schedule: Vec<SchedulePoint>,
    /// An `envelope.json` written by `postfit-sim envelope`: the measured map that
    /// PreviewScanSettings (and the dashboard's settings form) quotes for the line
    /// rate and range being typed. Read once at start; a file that cannot be read
    /// stops the start. Left out (the default), previews quote only this daemon's
    /// own frames.
    pub envelope_map: Option<std::path::PathBuf>,
    /// How long the device thread may go without a sign of life (it shows one between
    /// blocks and every 50 ms while idle) before it is taken as stuck in a call to the
    /// scanner backend, s: its status then shows a CRITICAL fault, health goes
    /// NOT_SERVING and commands are refused, while GetStatus and the streams go on.
    pub call_deadline_s: f64,
}

impl DeviceSettings {
    /// The prescan PID's gains over the line rate these settings give.
    pub fn prescan_schedule(&self) -> PidSchedule {
        PidSchedule {
            points: self.prescan_pid_schedule.clone(),
            fixed: self.prescan_pid,
        }
    }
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
            max_slew_v_per_s: 1.0e6,
            max_frame_mib: 1024,
            prescan_pid: None,
            prescan_pid_schedule: postfit_core::control::pid::DEFAULT_SCHEDULE.to_vec(),
            envelope_map: None,
            call_deadline_s: 5.0,
        }
    }
}
