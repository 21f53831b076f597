//! The device: the one thread that owns the scanner, runs jobs on it and paces the
//! clock, and what it tells the rest of the daemon.
//!
//! Handlers never touch the hardware: they send a [`Command`] with a oneshot for the
//! reply through a [`DeviceHandle`]; the thread answers, runs jobs (the sequences of
//! [`postfit_core::postfit::sequence`]) through the [`Scanner`] trait a block at a
//! time, and publishes the latest status on a `watch` and events on bounded
//! `broadcast` channels, which never block it.
//!
//! | module | owns |
//! |---|---|
//! | [`scanner`] | the backend trait, its errors and what a backend reports |
//! | [`simulator`] | the simulated scanner and its sample clock |
//! | [`recording`] | a backend that records what it is given and fails on cue |
//! | [`backend`] | `device.kind`: which backends exist, building one |
//! | [`phase`] | the typed phase of a job, and the phase a fault is armed for |
//! | `io` | the scanner seen from the device: slew limit, telemetry, blocks |
//! | `publish` | status, events, telemetry, lines, the shared records |
//! | `thread` | the device's state (private, in small types) and a job's start and end |
//! | `thread::handle` | the daemon's side: commands, status, subscriptions, the join |
//! | `thread::supervisor` | start, the command loop between jobs, the park at exit, a panic |
//! | `thread::commands` | what each command does, idle or while a job runs |
//! | `thread::motion` | streams of blocks, ramps, the park and its retries and check |
//! | `thread::saving` | a frame held until durable, the check after the save |
//! | `scheme` | what the jobs carry between them: settings, fit, what was learned, a prescan's draft |
//! | `prescan`, `frame`, `job` | the jobs as steps over the device |

pub mod backend;
pub mod daq_wire;
mod frame;
mod io;
mod job;
pub mod phase;
mod prescan;
pub mod preview;
mod publish;
pub mod recording;
pub mod remote;
pub mod scanner;
mod scheme;
pub mod settings;
pub mod simulator;
mod thread;
pub mod tracking;

use std::sync::Arc;
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

pub use crate::records::{FitRecord, FitSource, FrameMeta};
pub use phase::{Phase, PhaseKind, PhaseTrigger, UnknownPhase};
pub use publish::FrameInProgress;
pub use recording::{FailureWatch, Recorded, RecordingScanner, Script};
pub use scanner::{
    DeviceInfo, DriveSample, InvalidDeviceInfo, MOST_QUEUE_BLOCKS, Reading, Scanner, ScannerError,
    SimFault, SimulatorControl, StreamMode, TrackingLoop,
};
pub use settings::{DeviceSettings, FaultSettings, PrescanFailure};
pub use simulator::SimulatedScanner;
pub use thread::{
    Command, DeviceConfig, DeviceHandle, DeviceThread, SpawnError, Y_SLEW_UM_PER_S, loop_plant,
    spawn,
};
pub use tracking::TrackingScanner;

use postfit_core::postfit::{AveragedCycle, OrderResidual};
use postfit_core::scan::{ScanSettings, SettingError};

/// What the scanner is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScannerState {
    /// At rest, drive held.
    Idle,
    /// The PID prescan runs.
    Prescanning,
    /// Fitting or refining.
    Fitting,
    /// Imaging open-loop.
    Scanning,
    /// Ramping the drive to rest.
    Parking,
    /// Stopped by a fault.
    Fault,
}

pub use crate::clock::ClockKind;

/// What a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// Prescan + fit (+ refinement).
    Prescan,
    /// One image.
    Frame,
}

/// Where a job is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Accepted.
    Queued,
    /// Running.
    Running,
    /// Finished.
    Done,
    /// Stopped by an error.
    Failed,
    /// Cancelled; the scanner was parked.
    Cancelled,
}

impl JobState {
    /// Whether the job has ended.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobState::Done | JobState::Failed | JobState::Cancelled
        )
    }
}

/// A job and its progress.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobInfo {
    /// `job-…`.
    pub id: String,
    /// What it does.
    pub kind: JobKind,
    /// Where it is.
    pub state: JobState,
    /// Fraction done, 0..1.
    pub progress: f64,
    /// What it is doing now.
    pub phase: Phase,
    /// Why it failed.
    pub error: Option<String>,
    /// The frame it made.
    pub frame_id: Option<String>,
    /// The prescan it made.
    pub prescan_id: Option<String>,
    /// Device time it started, s.
    pub started_device_s: f64,
    /// Device time it ended, s.
    pub ended_device_s: Option<f64>,
    /// Wall-clock time it was accepted.
    pub created_at: SystemTime,
}

/// How bad a fault is, and what clears it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Degraded: a prescan failed, frames go on with the last good fit (policy
    /// `use_last_good_fit`), each with a warning.
    Warning,
    /// A job stopped because the hardware misbehaved; the scanner is parked; frames are
    /// refused until `ClearFault` or a successful prescan (under `use_last_good_fit`,
    /// a frame that prescans first is admitted).
    Error,
    /// The device thread is gone; only a restart clears it.
    Critical,
}

/// A fault that stopped the scanner.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// How bad it is.
    pub severity: Severity,
    /// What went wrong, for the user.
    pub reason: String,
    /// Device time, s.
    pub at_device_s: f64,
    /// The job it stopped.
    pub job_id: Option<String>,
}

/// A prescan and how it was fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrescanRecord {
    /// `prescan-…`.
    pub id: String,
    /// The averaged controller output.
    pub average: AveragedCycle,
    /// RMS residual of orders 2..=5.
    pub sweep: Vec<OrderResidual>,
    /// Cycles dropped before averaging.
    pub cycles_dropped: usize,
    /// Device time it took (recording only), s.
    pub duration_s: f64,
    /// Device time it started, s.
    pub started_device_s: f64,
    /// The settings it was made with.
    pub settings: ScanSettings,
    /// RMS of `reference − measured` over the averaged cycles, µm (`None` for a
    /// failed prescan that stopped before its recording ended).
    #[serde(default)]
    pub tracking_rms_um: Option<f64>,
    /// Device time from the end of the recording to the fit in force, s: the
    /// refinement's sensor-on cycles (the least-squares fit itself runs between two
    /// samples and takes no device time).
    #[serde(default)]
    pub fit_duration_s: f64,
    /// Wall-clock time the least-squares fit (orders 2..=5, both halves) took on the
    /// device thread, s: on the real-time clock the device waits that long.
    #[serde(default)]
    pub fit_compute_s: f64,
    /// RMS of the cycle-averaged, smoothed `reference − measured`: the scanner's own
    /// tracking error, the sensor's noise left out, µm (`None` in older records).
    #[serde(default)]
    pub tracking_averaged_um: Option<f64>,
    /// The sensor's noise σ estimated from the prescan's readings, µm.
    #[serde(default)]
    pub sensor_noise_um: Option<f64>,
    /// The PID gains the prescan ran with (the schedule's, or the override).
    #[serde(default)]
    pub gains: Option<postfit_core::control::PidGains>,
    /// The refinement that followed it (for a failed one, its passes up to the
    /// failure).
    #[serde(default)]
    pub refinement: Option<crate::records::Refinement>,
    /// Why it failed; `None` for a prescan whose fit went into force (and for every
    /// record written before failed prescans were kept: only good ones were).
    #[serde(default)]
    pub failure: Option<PrescanFailed>,
}

impl PrescanRecord {
    /// Whether its fit went into force (a failed prescan never makes a fit).
    pub fn succeeded(&self) -> bool {
        self.failure.is_none()
    }
}

/// How a prescan failed: what stopped it, where, and how much it had recorded. Its
/// record holds what was made up to there: the average of the whole kept lines (none
/// when it stopped before one), the fit's residuals if it got as far as the fit, the
/// refinement's passes if it got as far as them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrescanFailed {
    /// The job's error, as `Job.error` has it.
    pub reason: String,
    /// The check (or the fault) that failed.
    pub check: PrescanCheck,
    /// The job's phase when it failed (`approach`, `prescan`, `fit`, `refine 2/8`).
    pub phase: Phase,
    /// Device time it failed, s.
    pub at_device_s: f64,
    /// Samples of the PID recording made before it failed (0 when it failed before
    /// the recording began, e.g. on the approach).
    pub samples_recorded: usize,
    /// Samples the recording was to take (`prescan_cycles` lines).
    pub samples_planned: usize,
    /// Whole lines recorded, the dropped ones included.
    pub lines_recorded: usize,
}

/// The check that failed a prescan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrescanCheck {
    /// The sensor gave no reading (a dropout), on the approach, during the recording
    /// or during a refinement pass.
    SensorDropout,
    /// The scanner did not track well enough: the prescan's tracking error, or where
    /// the refinement ended, above `faults.max_tracking_error_pct` (a saturated sensor,
    /// a stuck drive, a range beyond the stroke).
    Tracking,
    /// The slew limit cut the recorded (or a refinement pass's) drive.
    SlewCut,
    /// The fit's residual above `faults.max_fit_residual_v`.
    FitResidual,
    /// The fitted (or refined) drive leaves the amplifier's range.
    DriveRange,
    /// The fitted drive changes faster than the slew limit allows.
    SteepDrive,
    /// The scanner did not follow a refinement pass's drive.
    RefinementNotFollowed,
    /// The refinement's error grew over two iterations.
    RefinementDiverged,
    /// The scanner backend failed (the fault has its severity).
    Hardware,
    /// Anything else (the backend cannot prescan, settings that make no line).
    Other,
}

impl PrescanCheck {
    /// The name the API and the record use.
    pub fn name(self) -> &'static str {
        match self {
            Self::SensorDropout => "sensor_dropout",
            Self::Tracking => "tracking",
            Self::SlewCut => "slew_cut",
            Self::FitResidual => "fit_residual",
            Self::DriveRange => "drive_range",
            Self::SteepDrive => "steep_drive",
            Self::RefinementNotFollowed => "refinement_not_followed",
            Self::RefinementDiverged => "refinement_diverged",
            Self::Hardware => "hardware",
            Self::Other => "other",
        }
    }
}

/// The daemon's and scanner's state, as published after every change.
#[derive(Debug, Clone, PartialEq)]
pub struct StatusSnapshot {
    /// What the scanner is doing.
    pub state: ScannerState,
    /// The running job.
    pub job: Option<JobInfo>,
    /// The fit in force.
    pub fit: Option<FitRecord>,
    /// The hardware.
    pub device: DeviceInfo,
    /// How device time advances.
    pub clock: ClockKind,
    /// Set in `Fault`.
    pub fault: Option<Fault>,
    /// Device time, s.
    pub device_time_s: f64,
    /// Worst lateness of the real-time schedule, s.
    pub max_lateness_s: f64,
    /// Worst lateness of the real-time schedule while the last frame was being saved
    /// (the device holds the scanner, sampling, until the writer reports it durable),
    /// s; 0 before the first save and on the virtual clock.
    pub last_save_max_lateness_s: f64,
    /// Frames completed since start.
    pub frames_completed: u64,
    /// Samples whose commanded drive the slew limit cut (or that were not numbers).
    pub slew_limited_samples: u64,
    /// The scan settings in force.
    pub settings: ScanSettings,
    /// The line whose drift rate the last tracked frame measured, and the device
    /// time up to which a frame of that line starts from it, s (`None`: none is
    /// carried; the next tracked frame learns one in its lead-in).
    pub carried_drift_rate: Option<(postfit_core::control::ScanLine, f64)>,
}

/// What an event reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    /// The scanner changed state.
    StateChanged,
    /// A job progressed.
    JobProgress,
    /// A new fit is in force.
    FitUpdated,
    /// A frame was stored.
    FrameCompleted,
    /// A fault occurred.
    Fault,
    /// A job ended.
    JobEnded,
    /// The scan settings changed.
    SettingsChanged,
}

/// One event with the status after it.
#[derive(Debug, Clone)]
pub struct DeviceEvent {
    /// What happened.
    pub kind: EventKind,
    /// The status after it.
    pub status: Arc<StatusSnapshot>,
    /// For `FrameCompleted`: the frame.
    pub frame_id: Option<String>,
}

/// Decimated live samples.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TelemetryBatch {
    /// Device time of each sample, s.
    pub device_time_s: Vec<f64>,
    /// Reference, µm (NaN outside a scan line).
    pub reference_um: Vec<f64>,
    /// Sensor reading, µm (NaN when off).
    pub measured_um: Vec<f64>,
    /// Drive, V.
    pub drive_v: Vec<f64>,
}

/// One acquired line of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameLine {
    /// The frame.
    pub frame_id: String,
    /// The job acquiring it.
    pub job_id: String,
    /// Line index.
    pub line: u32,
    /// Lines in the frame.
    pub lines: u32,
    /// Trace heights, µm, pixel 0 at the left.
    pub trace_um: Vec<f64>,
    /// Retrace heights, µm, pixel 0 at the left.
    pub retrace_um: Vec<f64>,
    /// The monitored tracking error of the line, % of the range (the sensor read,
    /// not fed back); `None` when it was not monitored.
    pub monitor_error_pct: Option<f64>,
}

/// Why the device refused or could not do something.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// Another job runs.
    #[error("job {job_id} is running; wait for it to end or cancel it")]
    Busy {
        /// The running job.
        job_id: String,
    },
    /// A setting is out of range.
    #[error("invalid setting {0}")]
    Setting(#[from] SettingError),
    /// A fit override is not acceptable.
    #[error("invalid fit: {0}")]
    InvalidFit(String),
    /// A fit override would drive the scanner outside its limits.
    #[error("fit out of range: {0}")]
    FitOutOfRange(String),
    /// No fit is in force and the policy does not allow making one.
    #[error(
        "no fit in force for these scan settings; run StartPrescan or set the refit policy to before_every_frame"
    )]
    NoFit,
    /// The fit in force is locked but made for another scan line, so frames neither
    /// use it nor refit.
    #[error(
        "the fit in force is locked (SetFit with lock, e.g. `postfitctl fit set --lock`) and was made for other scan settings (range, offset or line rate), so frames neither use it nor refit whatever the refit policy; unlock it: run StartPrescan (`postfitctl prescan`; its new fit is not locked), or SetFit without lock (`postfitctl fit set --file FIT.json`), or set the range, offset and line rate back to the fit's"
    )]
    FitLocked,
    /// The scanner is in a fault.
    #[error("scanner in fault: {0}; fix the cause, then ClearFault or run a prescan")]
    Faulted(String),
    /// A CRITICAL fault cannot be cleared.
    #[error("the fault is critical ({0}); restart the daemon")]
    Critical(String),
    /// No such job.
    #[error("no job {0}")]
    UnknownJob(String),
    /// No such prescan.
    #[error("no prescan {0}")]
    UnknownPrescan(String),
    /// Only the simulator can do this.
    #[error("the device is not a simulator")]
    NotSimulator,
    /// Only on the virtual clock.
    #[error("only on the virtual clock (device.clock = \"virtual\")")]
    NotVirtualClock,
    /// The running job is writing its frame to disk: a new job starts once it has
    /// ended (its `JOB_ENDED` is published when the frame is durable).
    #[error(
        "job {job_id} is saving frame {frame_id} to disk; start the next job once it has ended (JOB_ENDED)"
    )]
    Saving {
        /// The job saving.
        job_id: String,
        /// The frame being saved.
        frame_id: String,
    },
    /// A request argument is out of range.
    #[error("{field}: {message}")]
    Argument {
        /// The field.
        field: &'static str,
        /// What is wrong and what is allowed.
        message: String,
    },
    /// The device thread is gone.
    #[error("the device thread is not running")]
    Unavailable,
    /// The device thread has not shown it is alive past `device.call_deadline_s`:
    /// stuck, most likely in a call to the scanner backend.
    #[error("{0}")]
    Stalled(String),
}
