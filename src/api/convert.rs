//! Domain ⇄ proto. Outgoing conversions are `From`; incoming ones validate once
//! (`TryFrom … Error = Status`), naming the field and what is allowed.

use std::time::SystemTime;

use tonic::Status;

use super::lease::Control;
use super::pb;
use crate::device::{
    ClockKind, DeviceEvent, EventKind, FitRecord, FitSource, FrameLine, FrameMeta, JobInfo,
    JobKind, JobState, PhaseTrigger, PrescanCheck, PrescanRecord, ScannerState, Severity, SimFault,
    StatusSnapshot, TelemetryBatch,
};
use crate::records::{DriftTracking, Refinement, RefinementStop};
use postfit_core::control::PidGains;
use postfit_core::postfit::{ImageFidelity, OrderResidual, TruthMetrics};
use postfit_core::scan::{DriveMode, FitOrderMode, RefitPolicy, ScanSettings, ScanSettingsPatch};

/// `InjectFault.at_phase`: empty for now, otherwise a phase such as `"refine"`,
/// `"line"` or `"line 3/256"`, parsed once here.
///
/// # Errors
/// `INVALID_ARGUMENT` naming the field for a text that is not a phase.
pub fn at_phase(text: &str) -> Result<Option<PhaseTrigger>, Status> {
    let text = text.trim();
    if text.is_empty() {
        return Ok(None);
    }
    if text.len() > 64 {
        return Err(Status::invalid_argument(
            "at_phase: give a phase name such as \"refine\" (at most 64 characters)",
        ));
    }
    text.parse()
        .map(Some)
        .map_err(|e: crate::device::UnknownPhase| {
            Status::invalid_argument(format!("at_phase: {e}"))
        })
}

/// A wall-clock time as a protobuf timestamp.
pub fn timestamp(t: SystemTime) -> prost_types::Timestamp {
    let d = t.duration_since(SystemTime::UNIX_EPOCH).unwrap_or_default();
    prost_types::Timestamp {
        seconds: d.as_secs() as i64,
        nanos: d.subsec_nanos() as i32,
    }
}

impl From<ScannerState> for pb::ScannerState {
    fn from(s: ScannerState) -> Self {
        match s {
            ScannerState::Idle => Self::Idle,
            ScannerState::Prescanning => Self::Prescanning,
            ScannerState::Fitting => Self::Fitting,
            ScannerState::Scanning => Self::Scanning,
            ScannerState::Parking => Self::Parking,
            ScannerState::Fault => Self::Fault,
        }
    }
}

impl From<ClockKind> for pb::ClockKind {
    fn from(c: ClockKind) -> Self {
        match c {
            ClockKind::Realtime => Self::Realtime,
            ClockKind::Virtual => Self::Virtual,
        }
    }
}

impl From<JobKind> for pb::JobKind {
    fn from(k: JobKind) -> Self {
        match k {
            JobKind::Prescan => Self::Prescan,
            JobKind::Frame => Self::Frame,
        }
    }
}

impl From<JobState> for pb::JobState {
    fn from(s: JobState) -> Self {
        match s {
            JobState::Queued => Self::Queued,
            JobState::Running => Self::Running,
            JobState::Done => Self::Done,
            JobState::Failed => Self::Failed,
            JobState::Cancelled => Self::Cancelled,
        }
    }
}

impl From<EventKind> for pb::EventKind {
    fn from(k: EventKind) -> Self {
        match k {
            EventKind::StateChanged => Self::StateChanged,
            EventKind::JobProgress => Self::JobProgress,
            EventKind::FitUpdated => Self::FitUpdated,
            EventKind::FrameCompleted => Self::FrameCompleted,
            EventKind::Fault => Self::Fault,
            EventKind::JobEnded => Self::JobEnded,
            EventKind::SettingsChanged => Self::SettingsChanged,
        }
    }
}

impl From<&JobInfo> for pb::Job {
    fn from(j: &JobInfo) -> Self {
        Self {
            id: j.id.clone(),
            kind: pb::JobKind::from(j.kind) as i32,
            state: pb::JobState::from(j.state) as i32,
            progress: j.progress,
            phase: j.phase.to_string(),
            error: j.error.clone().unwrap_or_default(),
            frame_id: j.frame_id.clone().unwrap_or_default(),
            prescan_id: j.prescan_id.clone().unwrap_or_default(),
            started_device_s: j.started_device_s,
            ended_device_s: j.ended_device_s.unwrap_or(0.0),
            created_at: Some(timestamp(j.created_at)),
        }
    }
}

/// The settings as the API shows them (a free function: both types are foreign here).
pub fn settings(s: &ScanSettings) -> pb::ScanSettings {
    {
        pb::ScanSettings {
            range_um: Some(s.range_um),
            offset_um: Some(s.offset_um),
            y_offset_um: Some(s.y_offset_um),
            pixels: Some(s.pixels),
            lines: Some(s.lines),
            line_rate_hz: Some(s.line_rate_hz),
            prescan_cycles: Some(s.prescan_cycles),
            fit_order: Some(s.fit_order),
            fit_order_mode: match s.fit_order_mode {
                FitOrderMode::Fixed => pb::FitOrderMode::Fixed,
                FitOrderMode::Auto => pb::FitOrderMode::Auto,
            } as i32,
            fit_continuous: Some(s.fit_continuous),
            refine_iterations: Some(s.refine_iterations),
            refit_policy: match s.refit_policy {
                RefitPolicy::BeforeEveryFrame => pb::RefitPolicy::BeforeEveryFrame,
                RefitPolicy::Never => pb::RefitPolicy::Never,
                RefitPolicy::IfOlderThan => pb::RefitPolicy::IfOlderThan,
            } as i32,
            refit_max_age_s: Some(s.refit_max_age_s),
            lead_in_cycles: Some(s.lead_in_cycles),
            drive_mode: drive_mode(s.drive_mode) as i32,
            monitor_sensor: Some(s.monitor_sensor),
            monitor_max_error_pct: Some(s.monitor_max_error_pct),
            track_drift: Some(s.track_drift),
        }
    }
}

/// A drive mode as the API names it.
pub fn drive_mode(m: DriveMode) -> pb::DriveMode {
    match m {
        DriveMode::Postfit => pb::DriveMode::Postfit,
        DriveMode::OpenLoop => pb::DriveMode::OpenLoop,
        DriveMode::ClosedLoop => pb::DriveMode::ClosedLoop,
    }
}

/// A drive mode from the API: `None` when unset (UNSPECIFIED).
///
/// # Errors
///
/// `INVALID_ARGUMENT` naming `field` for a value outside the proto's enum.
pub fn drive_mode_from(value: i32, field: &str) -> Result<Option<DriveMode>, Status> {
    match pb::DriveMode::try_from(value) {
        Ok(pb::DriveMode::Unspecified) => Ok(None),
        Ok(pb::DriveMode::Postfit) => Ok(Some(DriveMode::Postfit)),
        Ok(pb::DriveMode::OpenLoop) => Ok(Some(DriveMode::OpenLoop)),
        Ok(pb::DriveMode::ClosedLoop) => Ok(Some(DriveMode::ClosedLoop)),
        Err(_) => Err(Status::invalid_argument(format!(
            "{field} = {value} is not a DriveMode (1 = POSTFIT, 2 = OPEN_LOOP, 3 = CLOSED_LOOP)"
        ))),
    }
}

/// A settings update from the API: unset fields keep their value.
///
/// # Errors
///
/// `INVALID_ARGUMENT` naming the field for an enum value outside the proto's.
pub fn settings_patch(s: pb::ScanSettings) -> Result<ScanSettingsPatch, Status> {
    {
        let fit_order_mode = match pb::FitOrderMode::try_from(s.fit_order_mode) {
            Ok(pb::FitOrderMode::Unspecified) => None,
            Ok(pb::FitOrderMode::Fixed) => Some(FitOrderMode::Fixed),
            Ok(pb::FitOrderMode::Auto) => Some(FitOrderMode::Auto),
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "settings.fit_order_mode = {} is not a FitOrderMode (1 = FIXED, 2 = AUTO)",
                    s.fit_order_mode
                )));
            }
        };
        let refit_policy = match pb::RefitPolicy::try_from(s.refit_policy) {
            Ok(pb::RefitPolicy::Unspecified) => None,
            Ok(pb::RefitPolicy::BeforeEveryFrame) => Some(RefitPolicy::BeforeEveryFrame),
            Ok(pb::RefitPolicy::Never) => Some(RefitPolicy::Never),
            Ok(pb::RefitPolicy::IfOlderThan) => Some(RefitPolicy::IfOlderThan),
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "settings.refit_policy = {} is not a RefitPolicy (1 = BEFORE_EVERY_FRAME, 2 = NEVER, 3 = IF_OLDER_THAN)",
                    s.refit_policy
                )));
            }
        };
        Ok(ScanSettingsPatch {
            range_um: s.range_um,
            offset_um: s.offset_um,
            y_offset_um: s.y_offset_um,
            pixels: s.pixels,
            lines: s.lines,
            line_rate_hz: s.line_rate_hz,
            prescan_cycles: s.prescan_cycles,
            fit_order: s.fit_order,
            fit_order_mode,
            fit_continuous: s.fit_continuous,
            refine_iterations: s.refine_iterations,
            refit_policy,
            refit_max_age_s: s.refit_max_age_s,
            lead_in_cycles: s.lead_in_cycles,
            drive_mode: drive_mode_from(s.drive_mode, "settings.drive_mode")?,
            monitor_sensor: s.monitor_sensor,
            monitor_max_error_pct: s.monitor_max_error_pct,
            track_drift: s.track_drift,
        })
    }
}

/// One order's fit residual.
pub fn order_residual(r: &OrderResidual) -> pb::OrderResidual {
    {
        pb::OrderResidual {
            order: r.order as u32,
            forward_rms_v: r.forward_rms_v,
            backward_rms_v: r.backward_rms_v,
        }
    }
}

impl From<&FitRecord> for pb::Fit {
    fn from(f: &FitRecord) -> Self {
        Self {
            forward: Some(pb::Polynomial {
                coefficients: f.fit.forward.coefficients.clone(),
            }),
            backward: Some(pb::Polynomial {
                coefficients: f.fit.backward.coefficients.clone(),
            }),
            order: f.fit.order() as u32,
            source: match f.source {
                FitSource::Prescan => pb::FitSource::Prescan,
                FitSource::Override => pb::FitSource::Override,
            } as i32,
            created_at: Some(timestamp(f.created_at)),
            prescan_id: f.prescan_id.clone().unwrap_or_default(),
            settings: Some(settings(&f.settings)),
            residual: Some(order_residual(&f.residual)),
            locked: f.locked,
            continuous: f.fit.continuous,
            refinements: f.refinements as u32,
            created_device_s: f.created_device_s,
            refinement: f.refinement.as_ref().map(Into::into),
            correction_knots: f.correction.as_ref().map_or(0, |c| c.forward.len() as u32),
            correction_rms_v: f.correction.as_ref().map_or(0.0, |c| c.rms_v()),
            restored: f.restored,
        }
    }
}

/// µm as the API's nm: ×1000 exactly.
fn nm(um: f64) -> f64 {
    um * 1000.0
}

impl From<RefinementStop> for pb::RefinementStop {
    fn from(s: RefinementStop) -> Self {
        match s {
            RefinementStop::AtNoiseFloor => Self::AtNoiseFloor,
            RefinementStop::Converged => Self::Converged,
            RefinementStop::MaxIterations => Self::MaxIterations,
            RefinementStop::Carried => Self::Carried,
            RefinementStop::Failed => Self::Failed,
        }
    }
}

impl From<&Refinement> for pb::Refinement {
    fn from(r: &Refinement) -> Self {
        Self {
            errors_nm: r.errors_um.iter().copied().map(nm).collect(),
            kept: r.kept.map(|k| k as u32),
            stop: pb::RefinementStop::from(r.stop) as i32,
            noise_floor_nm: nm(r.noise_floor_um),
            carried: r.carried,
            carried_rejected: r.carried_rejected.clone().unwrap_or_default(),
            duration_s: r.duration_s,
            iterations: r.errors_um.len() as u32,
        }
    }
}

/// PID gains as the API shows them (a free function: both types are foreign here).
pub fn pid_gains(g: &PidGains) -> pb::PidGains {
    pb::PidGains {
        kp_v_per_um: g.kp_v_per_um,
        ki_v_per_um_s: g.ki_v_per_um_s,
        kd_v_s_per_um: g.kd_v_s_per_um,
        derivative_filter_s: g.derivative_filter_s,
    }
}

impl From<&DriftTracking> for pb::DriftTracking {
    fn from(d: &DriftTracking) -> Self {
        Self {
            lines: d.lines,
            forward_offset_v: d.forward_offset_v,
            forward_slope_v: d.forward_slope_v,
            backward_offset_v: d.backward_offset_v,
            backward_slope_v: d.backward_slope_v,
            started_rate_v_per_line: d.started_rate_v_per_line.map_or_else(Vec::new, Vec::from),
            measured_rate_v_per_line: d.measured_rate_v_per_line.map_or_else(Vec::new, Vec::from),
        }
    }
}

/// The status message, with who holds the lease (the API's, not the device's, state).
pub fn status(s: &StatusSnapshot, control: Option<Control>) -> pb::Status {
    let (control_holder, control_expires_at) = match control {
        Some(c) => (Some(c.holder), Some(timestamp(c.expires_at))),
        None => (None, None),
    };
    pb::Status {
        state: pb::ScannerState::from(s.state) as i32,
        job: s.job.as_ref().map(Into::into),
        fit: s.fit.as_ref().map(Into::into),
        device: Some(pb::DeviceInfo {
            kind: s.device.kind.clone(),
            sample_rate_hz: s.device.sample_rate_hz,
            drive_min_v: s.device.drive_min_v,
            drive_max_v: s.device.drive_max_v,
            clock: pb::ClockKind::from(s.clock) as i32,
            stroke_min_um: s.device.stroke_um.0,
            stroke_max_um: s.device.stroke_um.1,
            resonance_hz: s.device.resonance_hz,
            y_stroke_min_um: s.device.y_stroke_um.0,
            y_stroke_max_um: s.device.y_stroke_um.1,
            host_loop: s.device.closed_loop,
            tracking: s.device.tracking,
            queue_blocks: u32::try_from(s.device.queue_blocks).unwrap_or(u32::MAX),
            min_block_samples: u32::try_from(s.device.min_block_samples).unwrap_or(u32::MAX),
            max_block_samples: u32::try_from(s.device.max_block_samples).unwrap_or(u32::MAX),
        }),
        fault: s.fault.as_ref().map(|f| pb::Fault {
            severity: match f.severity {
                Severity::Warning => pb::FaultSeverity::Warning,
                Severity::Error => pb::FaultSeverity::Error,
                Severity::Critical => pb::FaultSeverity::Critical,
            } as i32,
            reason: f.reason.clone(),
            at_device_s: f.at_device_s,
            job_id: f.job_id.clone().unwrap_or_default(),
        }),
        device_time_s: s.device_time_s,
        max_lateness_s: s.max_lateness_s,
        frames_completed: s.frames_completed,
        slew_limited_samples: s.slew_limited_samples,
        control_holder,
        control_expires_at,
    }
}

/// One WatchStatus message.
pub fn status_event(e: &DeviceEvent, lagged: u64, control: Option<Control>) -> pb::StatusEvent {
    pb::StatusEvent {
        status: Some(status(&e.status, control)),
        kind: pb::EventKind::from(e.kind) as i32,
        lagged,
        frame_id: e.frame_id.clone().unwrap_or_default(),
    }
}

impl From<&PrescanRecord> for pb::Prescan {
    fn from(p: &PrescanRecord) -> Self {
        let m = p.average.forward.len();
        let state = if p.succeeded() {
            pb::PrescanState::Succeeded
        } else {
            pb::PrescanState::Failed
        };
        Self {
            id: p.id.clone(),
            forward_v: p.average.forward.clone(),
            backward_v: p.average.backward.clone(),
            phase_u: (0..m).map(|j| 2.0 * j as f64 / m as f64 - 1.0).collect(),
            residuals: p.sweep.iter().map(order_residual).collect(),
            cycles_used: p.average.cycles_used as u32,
            cycles_dropped: p.cycles_dropped as u32,
            duration_s: p.duration_s,
            started_device_s: p.started_device_s,
            settings: Some(settings(&p.settings)),
            tracking_rms_um: p.tracking_rms_um.unwrap_or(0.0),
            tracking_averaged_nm: p.tracking_averaged_um.map_or(0.0, nm),
            sensor_noise_nm: p.sensor_noise_um.map_or(0.0, nm),
            gains: p.gains.as_ref().map(pid_gains),
            refinement: p.refinement.as_ref().map(Into::into),
            state: state as i32,
            failure: p.failure.as_ref().map(|f| pb::PrescanFailure {
                message: f.reason.clone(),
                check: pb::PrescanCheck::from(f.check) as i32,
                phase: f.phase.to_string(),
                at_device_s: f.at_device_s,
                samples_recorded: f.samples_recorded as u64,
                samples_planned: f.samples_planned as u64,
                lines_recorded: f.lines_recorded as u32,
            }),
        }
    }
}

impl From<PrescanCheck> for pb::PrescanCheck {
    fn from(c: PrescanCheck) -> Self {
        match c {
            PrescanCheck::SensorDropout => Self::SensorDropout,
            PrescanCheck::Tracking => Self::Tracking,
            PrescanCheck::SlewCut => Self::SlewCut,
            PrescanCheck::FitResidual => Self::FitResidual,
            PrescanCheck::DriveRange => Self::DriveRange,
            PrescanCheck::SteepDrive => Self::SteepDrive,
            PrescanCheck::RefinementNotFollowed => Self::RefinementNotFollowed,
            PrescanCheck::RefinementDiverged => Self::RefinementDiverged,
            PrescanCheck::Hardware => Self::Hardware,
            PrescanCheck::Other => Self::Other,
        }
    }
}

/// The truth metrics of a simulated drive, with the image's fidelity when known, in
/// the API's units.
pub fn truth(m: &TruthMetrics, fidelity: Option<&ImageFidelity>) -> pb::TruthMetrics {
    pb::TruthMetrics {
        rms_error_pct: m.rms_error_pct(),
        max_error_pct: m.max_error_pct(),
        rms_error_nm: m.rms_error_um * 1e3,
        noise_rms_nm: m.noise_rms_um * 1e3,
        ringing_rms_nm: m.ringing_rms_um * 1e3,
        height_rms_error_nm: fidelity.map(|f| f.height_rms_error_nm),
        fine_contrast_ratio: fidelity.and_then(|f| f.fine_contrast_ratio),
    }
}

impl From<&FrameMeta> for pb::Frame {
    /// A stored frame as GetFrame answers it (its per-line arrays included; the pixels
    /// are added by the caller).
    fn from(f: &FrameMeta) -> Self {
        frame(f, true)
    }
}

/// A stored frame as ListFrames lists it: every field as GetFrame has it except the
/// ones that grow with the frame's lines (pixels, `monitor_error_pct`), left empty.
pub fn listed_frame(f: &FrameMeta) -> pb::Frame {
    frame(f, false)
}

/// A stored frame, with its per-line arrays only if `per_line`.
fn frame(f: &FrameMeta, per_line: bool) -> pb::Frame {
    let monitor_error_pct = if per_line {
        f.monitor_error_pct
            .iter()
            .map(|e| e.unwrap_or(f64::NAN))
            .collect()
    } else {
        Vec::new()
    };
    pb::Frame {
        id: f.id.clone(),
        created_at: Some(timestamp(f.created_at)),
        settings: Some(settings(&f.settings)),
        fit: f.fit.as_ref().map(Into::into),
        prescan_id: f.prescan_id.clone().unwrap_or_default(),
        started_device_s: f.started_device_s,
        duration_s: f.duration_s,
        prescan_duration_s: f.prescan_duration_s,
        truth: f.truth.as_ref().map(|t| truth(t, f.fidelity.as_ref())),
        drift_since_previous_fit_v: f.drift_since_previous_fit_v,
        files: f.files.clone(),
        pixels: f.pixels,
        lines: f.lines,
        trace_um: Vec::new(),
        retrace_um: Vec::new(),
        warnings: f.warnings.clone(),
        served_line_rate_hz: f.served_line_rate_hz,
        drive_mode: drive_mode(f.settings.drive_mode) as i32,
        monitor_error_pct,
        drift_tracking: f.drift_tracking.as_ref().map(Into::into),
    }
}

impl From<&FrameLine> for pb::FrameLine {
    fn from(l: &FrameLine) -> Self {
        Self {
            frame_id: l.frame_id.clone(),
            line: l.line,
            lines: l.lines,
            trace_um: l.trace_um.clone(),
            retrace_um: l.retrace_um.clone(),
            monitor_error_pct: l.monitor_error_pct,
        }
    }
}

/// Decimates a telemetry stream to a rate in device time, its phase carried from
/// batch to batch: it keeps the first sample of each `1 / rate_hz` interval of device
/// time, so N Hz gives N samples per device second whatever the batches' size, and a
/// rate at or above the device's telemetry rate (or 0, the default) every sample.
#[derive(Debug, Clone)]
pub struct TelemetryDecimator {
    /// Samples per device second kept; `None` keeps every sample.
    rate_hz: Option<f64>,
    /// The interval of the last sample kept: `floor(t · rate_hz)`.
    last_interval: Option<f64>,
}

impl TelemetryDecimator {
    /// `rate_hz` samples a device second (0: every sample) from a device sending
    /// `device_rate_hz`.
    pub fn new(rate_hz: f64, device_rate_hz: f64) -> Self {
        let every_sample = rate_hz <= 0.0 || rate_hz >= device_rate_hz;
        Self {
            rate_hz: (!every_sample).then_some(rate_hz),
            last_interval: None,
        }
    }

    /// The samples of `b` to send, with `lagged` batches missed before it.
    pub fn batch(&mut self, b: &TelemetryBatch, lagged: u64) -> pb::TelemetryBatch {
        let keep: Vec<usize> = match self.rate_hz {
            None => (0..b.device_time_s.len()).collect(),
            Some(rate) => b
                .device_time_s
                .iter()
                .enumerate()
                .filter_map(|(i, t)| {
                    let interval = (t * rate).floor();
                    let new = self.last_interval.is_none_or(|last| interval > last);
                    new.then(|| {
                        self.last_interval = Some(interval);
                        i
                    })
                })
                .collect(),
        };
        let pick = |v: &[f64]| keep.iter().filter_map(|&i| v.get(i).copied()).collect();
        pb::TelemetryBatch {
            device_time_s: pick(&b.device_time_s),
            reference_um: pick(&b.reference_um),
            measured_um: pick(&b.measured_um),
            drive_v: pick(&b.drive_v),
            lagged,
        }
    }
}

impl TryFrom<i32> for SimFaultArg {
    type Error = Status;

    fn try_from(v: i32) -> Result<Self, Status> {
        match pb::SimFault::try_from(v) {
            Ok(pb::SimFault::None) => Ok(Self(SimFault::None)),
            Ok(pb::SimFault::SensorDropout) => Ok(Self(SimFault::SensorDropout)),
            Ok(pb::SimFault::SensorSaturation) => Ok(Self(SimFault::SensorSaturation)),
            Ok(pb::SimFault::StuckDrive) => Ok(Self(SimFault::StuckDrive)),
            Ok(pb::SimFault::DevicePanic) => Ok(Self(SimFault::DevicePanic)),
            Ok(pb::SimFault::Unspecified) | Err(_) => Err(Status::invalid_argument(format!(
                "fault = {v} is not a SimFault (1 = NONE, 2 = SENSOR_DROPOUT, 3 = SENSOR_SATURATION, 4 = STUCK_DRIVE, 5 = DEVICE_PANIC)"
            ))),
        }
    }
}

/// A validated simulator fault from the wire.
#[derive(Debug, Clone, Copy)]
pub struct SimFaultArg(pub SimFault);

impl From<SimFault> for pb::SimFault {
    fn from(f: SimFault) -> Self {
        match f {
            SimFault::None => Self::None,
            SimFault::SensorDropout => Self::SensorDropout,
            SimFault::SensorSaturation => Self::SensorSaturation,
            SimFault::StuckDrive => Self::StuckDrive,
            SimFault::DevicePanic => Self::DevicePanic,
        }
    }
}

#[cfg(test)]
mod telemetry_tests {
    use super::*;

    /// `seconds` of telemetry at `device_hz` in batches of `batch` samples (the
    /// device thread's 10 ms blocks are 10 samples at 1 kHz), sample k at k / device_hz.
    fn batches(device_hz: f64, seconds: usize, batch: usize) -> Vec<TelemetryBatch> {
        let n = (device_hz as usize) * seconds;
        (0..n)
            .collect::<Vec<_>>()
            .chunks(batch)
            .map(|ks| {
                let t: Vec<f64> = ks.iter().map(|&k| k as f64 / device_hz).collect();
                TelemetryBatch {
                    reference_um: t.iter().map(|t| t * 2.0).collect(),
                    measured_um: t.iter().map(|t| t * 3.0).collect(),
                    drive_v: t.iter().map(|t| t * 4.0).collect(),
                    device_time_s: t,
                }
            })
            .collect()
    }

    /// Samples sent in each whole device second.
    fn per_second(rate_hz: f64, device_hz: f64, seconds: usize, batch: usize) -> Vec<usize> {
        let mut d = TelemetryDecimator::new(rate_hz, device_hz);
        let mut counts = vec![0; seconds];
        for b in batches(device_hz, seconds, batch) {
            let out = d.batch(&b, 0);
            assert_eq!(out.drive_v.len(), out.device_time_s.len());
            for (i, t) in out.device_time_s.iter().enumerate() {
                // The channels stay together.
                assert_eq!(out.drive_v[i], t * 4.0);
                assert_eq!(out.measured_um[i], t * 3.0);
                counts[t.floor() as usize] += 1;
            }
        }
        counts
    }

    #[test]
    fn n_hz_gives_n_samples_per_device_second_across_batches() {
        for (rate, batch) in [
            (4.0, 10),
            (50.0, 10),
            (300.0, 10),
            (1.0, 10),
            (300.0, 7),
            (999.0, 10),
        ] {
            let counts = per_second(rate, 1000.0, 5, batch);
            assert_eq!(
                counts,
                vec![rate as usize; 5],
                "{rate} Hz, batches of {batch}"
            );
        }
        // One sample a batch (a fast backend's small blocks): still decimated.
        assert_eq!(per_second(50.0, 1000.0, 3, 1), vec![50; 3]);
        // Kept samples are evenly spaced: one per 1 / rate of device time.
        let mut d = TelemetryDecimator::new(4.0, 1000.0);
        let kept: Vec<f64> = batches(1000.0, 2, 10)
            .iter()
            .flat_map(|b| d.batch(b, 0).device_time_s)
            .collect();
        assert_eq!(kept, vec![0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75]);
    }

    #[test]
    fn the_default_and_rates_at_or_above_the_devices_send_every_sample() {
        for rate in [0.0, 1000.0, 5000.0] {
            assert_eq!(per_second(rate, 1000.0, 2, 10), vec![1000; 2], "{rate} Hz");
        }
        let mut d = TelemetryDecimator::new(0.0, 1000.0);
        assert_eq!(d.batch(&batches(1000.0, 1, 10)[0], 3).lagged, 3);
    }
}

#[cfg(test)]
mod record_tests {
    use super::*;
    use postfit_core::postfit::{AveragedCycle, Correction, Fit, Polynomial};
    use std::time::{Duration, UNIX_EPOCH};

    /// Errors and a floor that are exact in binary, so that ×1000 is checked exactly.
    fn refinement() -> Refinement {
        Refinement {
            errors_um: vec![0.1015625, 0.03515625, 0.017578125, 0.0078125],
            kept: Some(3),
            stop: RefinementStop::Converged,
            noise_floor_um: 0.00244140625,
            carried: false,
            carried_rejected: Some("the carried correction measured 40.0 nm".into()),
            duration_s: 0.75,
        }
    }

    fn fit_record(refinement: Option<Refinement>, correction: Option<Correction>) -> FitRecord {
        let poly = |c: &[f64]| Polynomial {
            coefficients: c.to_vec(),
        };
        FitRecord {
            fit: Fit {
                forward: poly(&[1.0, 2.0, 0.5]),
                backward: poly(&[1.0, -2.0, 0.5]),
                continuous: true,
            },
            source: FitSource::Prescan,
            created_at: UNIX_EPOCH + Duration::from_secs(1_765_800_000),
            created_device_s: 3.0,
            prescan_id: Some("prescan-1-0001".into()),
            settings: ScanSettings::default(),
            residual: OrderResidual {
                order: 2,
                forward_rms_v: 0.01,
                backward_rms_v: 0.02,
            },
            locked: false,
            refinements: refinement.as_ref().map_or(0, |r| r.errors_um.len()),
            restored: false,
            correction,
            refinement,
        }
    }

    #[test]
    fn a_refinement_is_in_nm_with_its_stop_kept_drive_and_iterations() {
        let pb = pb::Refinement::from(&refinement());
        assert_eq!(pb.errors_nm, vec![101.5625, 35.15625, 17.578125, 7.8125]);
        assert_eq!(pb.iterations, 4);
        assert_eq!(pb.kept, Some(3));
        assert_eq!(pb.stop, pb::RefinementStop::Converged as i32);
        assert_eq!(pb.noise_floor_nm, 2.44140625);
        assert!(!pb.carried);
        assert_eq!(
            pb.carried_rejected,
            "the carried correction measured 40.0 nm"
        );
        assert_eq!(pb.duration_s, 0.75);
        // Not exact in binary: still exactly the µm value times 1000.
        let odd = Refinement {
            errors_um: vec![0.1021, 0.0357],
            noise_floor_um: 0.0025,
            ..refinement()
        };
        let pb = pb::Refinement::from(&odd);
        assert_eq!(pb.errors_nm, vec![0.1021 * 1000.0, 0.0357 * 1000.0]);
        assert_eq!(pb.noise_floor_nm, 0.0025 * 1000.0);
        // The last correction kept (unmeasured), carried, nothing rejected.
        let carried = Refinement {
            kept: None,
            stop: RefinementStop::Carried,
            carried: true,
            carried_rejected: None,
            ..refinement()
        };
        let pb = pb::Refinement::from(&carried);
        assert_eq!(pb.kept, None);
        assert_eq!(pb.stop, pb::RefinementStop::Carried as i32);
        assert!(pb.carried);
        assert_eq!(pb.carried_rejected, "");
        for (stop, want) in [
            (
                RefinementStop::AtNoiseFloor,
                pb::RefinementStop::AtNoiseFloor,
            ),
            (
                RefinementStop::MaxIterations,
                pb::RefinementStop::MaxIterations,
            ),
        ] {
            assert_eq!(pb::RefinementStop::from(stop), want);
        }
    }

    #[test]
    fn a_fit_carries_its_refinement_and_its_correction_summary() {
        let correction = Correction {
            forward: vec![0.5, -0.5, 0.5, -0.5],
            backward: vec![0.5; 4],
            uncertainty: None,
            shape_uncertainty: None,
        };
        let fit = pb::Fit::from(&fit_record(Some(refinement()), Some(correction)));
        assert_eq!(fit.refinements, 4);
        assert_eq!(fit.refinement, Some(pb::Refinement::from(&refinement())));
        assert_eq!(fit.correction_knots, 4);
        assert_eq!(fit.correction_rms_v, 0.5);
        // A fit recorded before either was kept (or with none): unset and zero.
        let bare = pb::Fit::from(&fit_record(None, None));
        assert_eq!(bare.refinement, None);
        assert_eq!((bare.correction_knots, bare.correction_rms_v), (0, 0.0));
    }

    fn prescan(new_fields: bool) -> PrescanRecord {
        PrescanRecord {
            id: "prescan-1-0001".into(),
            average: AveragedCycle {
                forward: vec![1.0; 4],
                backward: vec![2.0; 4],
                cycles_used: 2,
            },
            sweep: Vec::new(),
            cycles_dropped: 1,
            duration_s: 0.3,
            started_device_s: 1.0,
            settings: ScanSettings::default(),
            tracking_rms_um: Some(0.03),
            fit_duration_s: 0.75,
            fit_compute_s: 0.001,
            tracking_averaged_um: new_fields.then_some(0.0078125),
            sensor_noise_um: new_fields.then_some(0.015625),
            gains: new_fields.then_some(PidGains::HIGH),
            refinement: new_fields.then(refinement),
            failure: None,
        }
    }

    #[test]
    fn a_prescan_carries_its_noise_tracking_gains_and_refinement() {
        let p = pb::Prescan::from(&prescan(true));
        assert_eq!(p.tracking_averaged_nm, 7.8125);
        assert_eq!(p.sensor_noise_nm, 15.625);
        assert_eq!(
            p.gains,
            Some(pb::PidGains {
                kp_v_per_um: PidGains::HIGH.kp_v_per_um,
                ki_v_per_um_s: PidGains::HIGH.ki_v_per_um_s,
                kd_v_s_per_um: PidGains::HIGH.kd_v_s_per_um,
                derivative_filter_s: PidGains::HIGH.derivative_filter_s,
            })
        );
        assert_eq!(p.refinement, Some(pb::Refinement::from(&refinement())));
        assert_eq!(p.tracking_rms_um, 0.03);
        // An older record, without them: zero and unset.
        let old = pb::Prescan::from(&prescan(false));
        assert_eq!((old.tracking_averaged_nm, old.sensor_noise_nm), (0.0, 0.0));
        assert_eq!((old.gains, old.refinement), (None, None));
    }

    /// A stored frame's metadata with `drift_tracking` as given (JSON: `null` leaves
    /// it out, as in frames stored before it existed).
    fn frame(drift_tracking: serde_json::Value) -> FrameMeta {
        let mut v = serde_json::json!({
            "id": "frame-000001",
            "created_at": "2025-12-15T12:00:00Z",
            "settings": ScanSettings::default(),
            "fit": fit_record(Some(refinement()), None),
            "started_device_s": 4.0,
            "duration_s": 2.0,
            "prescan_duration_s": 0.5,
            "drift_since_previous_fit_v": null,
            "files": [],
            "pixels": 16,
            "lines": 8,
            "warnings": [],
        });
        if !drift_tracking.is_null() {
            v["drift_tracking"] = drift_tracking;
        }
        serde_json::from_value(v).expect("a frame's metadata")
    }

    #[test]
    fn a_frame_carries_its_drift_tracking_and_its_fits_refinement() {
        let f = pb::Frame::from(&frame(serde_json::json!({
            "lines": 12,
            "forward_offset_v": 0.25,
            "forward_slope_v": -0.125,
            "backward_offset_v": 0.5,
            "backward_slope_v": 0.0625,
            "measured_rate_v_per_line": [0.001, -0.002],
        })));
        assert_eq!(
            f.drift_tracking,
            Some(pb::DriftTracking {
                lines: 12,
                forward_offset_v: 0.25,
                forward_slope_v: -0.125,
                backward_offset_v: 0.5,
                backward_slope_v: 0.0625,
                // Absent in the record: none.
                started_rate_v_per_line: vec![],
                measured_rate_v_per_line: vec![0.001, -0.002],
            })
        );
        assert_eq!(
            f.fit.and_then(|f| f.refinement),
            Some(pb::Refinement::from(&refinement()))
        );
        // A frame stored before it was kept, or taken without tracking: unset.
        let old = pb::Frame::from(&frame(serde_json::Value::Null));
        assert_eq!(old.drift_tracking, None);
    }
}

/// PreviewScanSettings' answer: the device's preview, this daemon's frames at the
/// line (`here`, newest first) and the envelope map's nearest cell.
pub fn settings_preview(
    p: &crate::device::preview::SettingsPreview,
    here: &[std::sync::Arc<FrameMeta>],
    cell: Option<(
        &crate::envelope_map::EnvelopeMap,
        &crate::envelope_map::Cell,
    )>,
) -> pb::ScanSettingsPreview {
    let pct = |overhead_s: f64| 100.0 * overhead_s / p.imaging_s;
    let nm = |um: f64| um * 1e3;
    let measured_here = here
        .iter()
        .map(|meta| pb::ExpectedFrame {
            label: meta.id.clone(),
            refinements: meta.fit.as_ref().map_or(0, |f| f.refinements as u32),
            overhead_pct: pct(meta.prescan_duration_s),
            overhead_s: meta.prescan_duration_s,
            rms_error_nm: meta.truth.map(|t| nm(t.rms_error_um)),
            noise_rms_nm: meta.truth.map(|t| nm(t.noise_rms_um)),
            error: String::new(),
        })
        .collect();
    // A cell's learning took its seconds at the cell's line rate: as lines, it takes
    // cell rate / previewed rate times as long here.
    let rate = p.settings.line_rate_hz;
    let (envelope, envelope_source) = match cell {
        Some((map, cell)) => (
            cell.frames
                .iter()
                .map(|f| pb::ExpectedFrame {
                    label: f.label.clone(),
                    refinements: f.refinements.unwrap_or(0),
                    overhead_pct: f
                        .overhead_s
                        .map_or(0.0, |s| pct(s * cell.line_rate_hz / rate)),
                    overhead_s: f.overhead_s.unwrap_or(0.0),
                    rms_error_nm: f.rms_error_nm,
                    noise_rms_nm: f.noise_rms_nm,
                    error: f.error.clone().unwrap_or_default(),
                })
                .collect(),
            format!(
                "{}; the cell at {} lines/s over {} µm",
                map.describe(),
                cell.line_rate_hz,
                cell.range_um
            ),
        ),
        None => (Vec::new(), String::new()),
    };
    pb::ScanSettingsPreview {
        settings: Some(settings(&p.settings)),
        prescan_gains: Some(pid_gains(&p.gains)),
        prescan_gains_source: p.gains_source.clone(),
        line_period_s: p.line_period_s,
        imaging_s: p.imaging_s,
        prescan_lines: p.prescan_lines,
        refinement_pass_lines: p.pass_lines,
        max_refinements: p.max_refinements,
        rate_lead_in_lines: p.rate_lead_in_lines,
        drift_rate_carried_for_s: p.drift_rate_carried_for_s,
        overhead_min_pct: p.overhead_min_pct,
        overhead_max_pct: p.overhead_max_pct,
        refits: p.refits,
        sensor_noise_nm: p.noise.as_ref().map(|n| nm(n.sigma_um)),
        sensor_noise_prescan_id: p
            .noise
            .as_ref()
            .map(|n| n.prescan_id.clone())
            .unwrap_or_default(),
        tracking_allowed_nm: p.tracking_allowed_um.map(nm),
        refinement_noise_floor_nm: p.refinement_floor_um.map(nm),
        noise_limited_below_um: p.noise_limited_below_um,
        measured_here,
        envelope,
        envelope_source,
        warnings: p.warnings.clone(),
    }
}

#[cfg(test)]
mod status_tests {
    use super::*;
    use crate::device::{Scanner as _, SimulatedScanner};

    /// GetStatus.device tells where the loop runs and the block bounds, each field
    /// from its own (a backend with its own loop, 4 blocks queued, blocks of 2 to
    /// 3000 samples).
    #[test]
    fn the_device_says_where_its_loop_runs_and_its_blocks() {
        let info = crate::device::DeviceInfo {
            closed_loop: false,
            tracking: true,
            queue_blocks: 4,
            min_block_samples: 2,
            max_block_samples: 3000,
            ..SimulatedScanner::new(&Default::default(), 1)
                .unwrap()
                .info()
        };
        let snapshot = StatusSnapshot {
            state: ScannerState::Idle,
            job: None,
            fit: None,
            device: info,
            clock: crate::device::ClockKind::Realtime,
            fault: None,
            device_time_s: 0.0,
            max_lateness_s: 0.0,
            last_save_max_lateness_s: 0.0,
            frames_completed: 0,
            slew_limited_samples: 0,
            settings: Default::default(),
            carried_drift_rate: None,
        };
        let d = status(&snapshot, None).device.expect("the device");
        assert_eq!((d.host_loop, d.tracking), (false, true));
        assert_eq!(
            (d.queue_blocks, d.min_block_samples, d.max_block_samples),
            (4, 2, 3000)
        );
    }
}
