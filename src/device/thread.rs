//! The device thread's state and a job's life: how a job starts, ends, parks and
//! faults, and what it publishes meanwhile.
//!
//! The thread is in parts, each an `impl Device` of its own:
//! [`handle`] (the daemon's side: commands, status, subscriptions), [`supervisor`]
//! (start, the command loop between jobs, the park at exit, a panic), [`commands`]
//! (what each command does, idle or busy), [`motion`] (streams of blocks, ramps, the
//! park) and [`saving`] (a frame held until durable, the check after it). The jobs
//! (`prescan.rs`, `frame.rs`, `job.rs`) are steps over the [`Device`], through the
//! methods below: its state is private, grouped in small types.

mod commands;
mod handle;
mod motion;
mod saving;
mod supervisor;

use std::num::NonZeroUsize;
use std::sync::Arc;
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant, SystemTime};

use tokio::sync::oneshot;
use tokio_util::sync::CancellationToken;

use super::io::Io;
use super::phase::{Phase, PhaseTrigger};
use super::publish::Publisher;
use super::scanner::ScannerError;
use super::scheme::{Draft, DriftRate, Learned, Scheme};
use super::settings::{FaultSettings, PrescanFailure};
use super::{
    ClockKind, DeviceError, DeviceInfo, EventKind, Fault, FitRecord, JobInfo, JobKind, JobState,
    PrescanRecord, ScannerState, Severity, SimFault, SimulatorControl, StatusSnapshot,
};
use crate::acquisition::FrameWriter;
use postfit_core::control::{PidSchedule, ScanLine};
use postfit_core::postfit::FitBasis;
use postfit_core::postfit::drift::HalfCorrection;
use postfit_core::scan::{DriveMode, Limits, ScanSettings};

pub use handle::{Command, DeviceHandle, DeviceThread};
pub use motion::Y_SLEW_UM_PER_S;
pub(super) use motion::{Closures, Pass, dropout};
pub use supervisor::{SpawnError, loop_plant, spawn};

/// How the device thread runs.
#[derive(Debug, Clone)]
pub struct DeviceConfig {
    /// How device time advances (a simulator is set to it; other backends are
    /// real-time).
    pub clock: ClockKind,
    /// Samples per block: the unit of transfers, pacing, command handling and
    /// telemetry.
    pub block_samples: usize,
    /// Slew rate of every drive transition that is not a scan line, V/s.
    pub park_slew_v_per_s: f64,
    /// The drive at rest, V.
    pub rest_v: f64,
    /// Most telemetry samples per second.
    pub telemetry_rate_hz: f64,
    /// Capacity of the event and telemetry broadcasts (a slower reader lags).
    pub event_capacity: usize,
    /// The scan settings at start.
    pub settings: ScanSettings,
    /// The last good fit, restored from the data directory.
    pub fit: Option<FitRecord>,
    /// Jobs kept in memory for GetJob.
    pub history: usize,
    /// Prescans kept for GetPrescan, in memory and in `data_dir/prescans/`
    /// (`storage.prescans_kept`); the oldest beyond are dropped.
    pub prescans_kept: NonZeroUsize,
    /// The prescans saved by earlier sessions, oldest first (restored from
    /// `data_dir/prescans/`).
    pub prescans: Vec<PrescanRecord>,
    /// The amplifier's slew limit, enforced on every sample, V/s.
    pub max_slew_v_per_s: f64,
    /// Memory a frame may hold, bytes (bounds pixels × lines).
    pub max_frame_bytes: u64,
    /// Bytes of the API's largest message that a frame's pixels may take (the message
    /// limit less what the rest of the answer needs): a frame with its pixels fits.
    pub max_message_bytes: u64,
    /// Fault gates and the prescan-failure policy.
    pub faults: FaultSettings,
    /// The prescan's (and the approach's and closed-loop frames') PID over the line
    /// rate, every point checked for stability against the scanner at start.
    pub prescan_pid: PidSchedule,
    /// How long the device thread may go without showing it is alive (between
    /// blocks, while idle) before it is taken as stuck in a scanner call: its status
    /// then shows a CRITICAL fault and commands are refused (`device.call_deadline_s`).
    pub call_deadline: Duration,
}

impl Default for DeviceConfig {
    fn default() -> Self {
        Self {
            clock: ClockKind::Realtime,
            block_samples: 1000,
            park_slew_v_per_s: 300.0,
            rest_v: 0.0,
            telemetry_rate_hz: 1000.0,
            event_capacity: 1024,
            settings: ScanSettings::default(),
            fit: None,
            history: 64,
            prescans_kept: crate::acquisition::store::DEFAULT_PRESCANS_KEPT,
            prescans: Vec::new(),
            max_slew_v_per_s: 1.0e6,
            max_frame_bytes: 1 << 30,
            max_message_bytes: 96 << 20,
            faults: FaultSettings::default(),
            prescan_pid: PidSchedule::default(),
            call_deadline: Duration::from_secs(2),
        }
    }
}

/// Why a job stopped before its end.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Stop {
    /// A client cancelled it.
    Cancelled,
    /// The daemon is shutting down.
    Shutdown,
    /// It failed; the scanner is fine.
    Failed(String),
    /// It failed and the scanner is in fault.
    Fault(String),
    /// The scanner backend failed: a fault of the error's severity.
    Hardware(ScannerError),
}

/// The device thread's state. Only this thread touches the scanner.
pub(super) struct Device {
    /// The scanner, slew limit, telemetry, blocks.
    io: Io,
    /// What the hardware is.
    info: DeviceInfo,
    /// How the thread runs.
    config: DeviceConfig,
    /// What scans the hardware and the daemon allow.
    limits: Limits,
    /// Commands in, the daemon's shutdown, the idle clock.
    inbox: Inbox,
    /// Outlets.
    publisher: Publisher,
    /// The writer and the frame it is saving.
    saving: Saving,
    /// What the scanner does, the fault in force, frames done.
    health: Health,
    /// The running job.
    run: Run,
    /// Ids of jobs and prescans.
    ids: Ids,
    /// What the scheme works with: the settings, the fit, what was learned.
    scheme: Scheme,
}

/// What reaches the thread from outside.
struct Inbox {
    /// Incoming commands.
    commands: Receiver<Command>,
    /// Daemon shutdown.
    shutdown: CancellationToken,
    /// Wall time of the last idle accounting (real-time clock).
    idle_mark: Instant,
}

/// The frame writer, and the save a job waits for.
struct Saving {
    /// Writes fits, prescans and frames (the device thread itself never touches a
    /// file).
    writer: FrameWriter,
    /// The frame being written, while its job waits for it.
    frame_id: Option<String>,
    /// Worst lateness while the last frame was saved, s.
    last_max_lateness_s: f64,
}

/// The scanner as the status tells it.
struct Health {
    /// What the scanner does.
    state: ScannerState,
    /// The fault in force.
    fault: Option<Fault>,
    /// Frames completed since start.
    frames_completed: u64,
}

/// The running job and what it is asked.
struct Run {
    /// The job.
    job: Option<JobInfo>,
    /// Cancellation requested.
    cancel: bool,
    /// Samples planned ([`Io::samples_done`] counts).
    progress_total: usize,
    /// Progress last published.
    progress_published: f64,
    /// A simulator fault armed for a job phase.
    armed: Option<(SimFault, PhaseTrigger)>,
}

/// Ids: `job-<boot>-<n>`, `prescan-<boot>-<n>`.
struct Ids {
    /// Boot stamp (hex Unix seconds).
    boot: String,
    /// Jobs made.
    jobs: u64,
    /// Prescans made (continuing a restored session's of the same stamp).
    prescans: u64,
}

impl Ids {
    fn next_job(&mut self) -> String {
        self.jobs += 1;
        format!("job-{}-{:04}", self.boot, self.jobs)
    }

    fn next_prescan(&mut self) -> String {
        self.prescans += 1;
        format!("prescan-{}-{:04}", self.boot, self.prescans)
    }
}

impl Device {
    fn new(
        io: Io,
        config: DeviceConfig,
        writer: FrameWriter,
        commands: Receiver<Command>,
        shutdown: CancellationToken,
        publisher: Publisher,
    ) -> Self {
        let info = io.info.clone();
        let limits = scan_limits(&info, &config);
        let boot = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let boot = format!("{boot:x}");
        // A daemon restarted within the second has the same boot stamp as the one
        // whose prescans it restored: its own continue their numbering.
        let prescans = publisher
            .shared
            .prescans
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .filter_map(|p| prescan_number(&p.id, &boot))
            .max()
            .unwrap_or(0);
        Self {
            io,
            limits,
            inbox: Inbox {
                commands,
                shutdown,
                idle_mark: Instant::now(),
            },
            publisher,
            saving: Saving {
                writer,
                frame_id: None,
                last_max_lateness_s: 0.0,
            },
            health: Health {
                state: ScannerState::Idle,
                fault: None,
                frames_completed: 0,
            },
            run: Run {
                job: None,
                cancel: false,
                progress_total: 0,
                progress_published: -1.0,
                armed: None,
            },
            ids: Ids {
                boot,
                jobs: 0,
                prescans,
            },
            scheme: Scheme {
                settings: config.settings.clone(),
                fit: config.fit.clone(),
                basis: None,
                learned: None,
                line_since: None,
                drift_rate: None,
                draft: Default::default(),
            },
            info,
            config,
        }
    }

    /// What the hardware is.
    pub(super) fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// How the thread runs.
    pub(super) fn config(&self) -> &DeviceConfig {
        &self.config
    }

    /// What scans the hardware and the daemon allow.
    pub(super) fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The scanner's I/O, to read (the drive held, device time, counts); the jobs
    /// drive it through [`motion`]'s streams.
    pub(super) fn io(&self) -> &Io {
        &self.io
    }

    /// The simulator's own controls, when the scanner is one.
    pub(super) fn simulator(&mut self) -> Option<&mut dyn SimulatorControl> {
        self.io.scanner().simulator()
    }

    /// Counts the blocks cut at line ends from sample `first` of the next stream on.
    pub(super) fn count_cuts_from(&mut self, first: u64) {
        self.io.count_cuts_from(first);
    }

    /// Outlets.
    pub(super) fn publisher(&self) -> &Publisher {
        &self.publisher
    }

    /// The frame writer.
    pub(super) fn writer(&self) -> &FrameWriter {
        &self.saving.writer
    }

    /// Scan settings in force.
    pub(super) fn settings(&self) -> &ScanSettings {
        &self.scheme.settings
    }

    /// The fit in force.
    pub(super) fn fit(&self) -> Option<&FitRecord> {
        self.scheme.fit.as_ref()
    }

    /// Puts `record` in force (saved by the caller).
    pub(super) fn set_fit_record(&mut self, record: FitRecord) {
        self.scheme.fit = Some(record);
    }

    /// What the last refinement learned, taken (to be kept again if it still holds).
    pub(super) fn take_learned(&mut self) -> Option<Learned> {
        self.scheme.learned.take()
    }

    /// A job drives the scanner to `line`, starting at device time `at_s`: a move
    /// from another line (or from rest) restarts the time creep runs from, and
    /// forgets another line's drift rate.
    pub(super) fn enter_line(&mut self, line: &ScanLine, at_s: f64) {
        if self.scheme.line_since.is_none_or(|(l, _)| l != *line) {
            self.scheme.line_since = Some((*line, at_s));
        }
        if self.scheme.drift_rate.is_some_and(|d| d.line != *line) {
            self.scheme.drift_rate = None;
        }
    }

    /// How long ago the scanner moved to the line it is on, s (`None` after a park,
    /// before the first move).
    pub(super) fn time_on_line(&self) -> Option<f64> {
        self.scheme
            .line_since
            .map(|(_, since_s)| self.io.time_s() - since_s)
    }

    /// The scanner was parked: the next move to a line starts creep anew, and no
    /// drift rate measured before holds.
    pub(super) fn left_line(&mut self) {
        self.scheme.line_since = None;
        self.scheme.drift_rate = None;
    }

    /// The rate a frame of `line` that started at `started_s` starts its drift
    /// tracker from, wanted `ahead_s` from now (over the lead-in's first line): what
    /// the last tracked frame of `line` measured, scaled to the time since the move
    /// to it, if it was still fresh when the frame started ([`DriftRate::at`]).
    pub(super) fn drift_rate_of(
        &self,
        line: &ScanLine,
        started_s: f64,
        ahead_s: f64,
    ) -> Option<[HalfCorrection; 2]> {
        let (on, since_s) = self.scheme.line_since?;
        let rate = self.scheme.drift_rate?;
        if on != *line || rate.line != *line {
            return None;
        }
        rate.at(since_s, started_s, self.io.time_s() + ahead_s)
    }

    /// Keeps the drift's rate a tracked frame measured, or forgets the last one
    /// (`None`: the frame measured none).
    pub(super) fn set_drift_rate(&mut self, rate: Option<DriftRate>) {
        self.scheme.drift_rate = rate;
    }

    /// Keeps (or forgets) what the last refinement learned.
    pub(super) fn set_learned(&mut self, learned: Option<Learned>) {
        self.scheme.learned = learned;
    }

    /// What the running prescan has made so far.
    pub(super) fn draft(&mut self) -> &mut Draft {
        &mut self.scheme.draft
    }

    /// The running job.
    pub(super) fn job(&self) -> Option<&JobInfo> {
        self.run.job.as_ref()
    }

    /// The running job, to record what it made (its frame, its prescan).
    pub(super) fn job_mut(&mut self) -> Option<&mut JobInfo> {
        self.run.job.as_mut()
    }

    /// The running job's id (empty when none runs).
    pub(super) fn job_id(&self) -> String {
        self.run
            .job
            .as_ref()
            .map(|j| j.id.clone())
            .unwrap_or_default()
    }

    /// Plans the running job's progress: `total` samples from now.
    pub(super) fn plan_progress(&mut self, total: usize) {
        self.run.progress_total = total;
    }

    /// Counts a frame completed.
    pub(super) fn count_frame(&mut self) {
        self.health.frames_completed += 1;
    }

    /// A fault raised now and shown: the scanner in FAULT, the event published.
    pub(super) fn fault_now(&mut self, severity: Severity, reason: String) {
        self.raise_fault(severity, reason);
        self.health.state = ScannerState::Fault;
        self.publish(EventKind::Fault, None);
    }

    /// After a prescan that tracked and fitted: whatever fault there was is gone.
    pub(super) fn clear_fault_by_prescan(&mut self) {
        if let Some(fault) = self.health.fault.take() {
            tracing::info!(reason = %fault.reason, "fault cleared by a successful prescan");
        }
    }

    /// Records a fault, keeping the worse of it and one in force (the caller publishes
    /// the new status).
    pub(super) fn raise_fault(&mut self, severity: Severity, reason: String) {
        let job_id = self.run.job.as_ref().map(|j| j.id.clone());
        if self
            .health
            .fault
            .as_ref()
            .is_some_and(|f| f.severity > severity)
        {
            return;
        }
        match severity {
            Severity::Warning => tracing::warn!(%reason, "scanner degraded"),
            _ => tracing::error!(%reason, ?severity, "scanner fault"),
        }
        self.health.fault = Some(super::Fault {
            severity,
            reason,
            at_device_s: self.io.time_s(),
            job_id,
        });
    }

    /// Why a job of `kind` may not start now, if it may not.
    fn refuse_job(&self, kind: JobKind, mode: DriveMode) -> Option<DeviceError> {
        if let Some(fault) = &self.health.fault {
            // Nothing drives a scanner in a CRITICAL fault.
            if fault.severity == Severity::Critical {
                return Some(DeviceError::Critical(fault.reason.clone()));
            }
            // A frame needs a healthy scanner, unless the policy is to image on the last
            // good fit; a prescan is how a fault is cleared (or ClearFault).
            // (Under use_last_good_fit an ERROR fault lets a frame start only if it
            // prescans first: it then images on a fresh fit, or falls back with a
            // warning in its metadata; never silently on the old fit.)
            let degraded_ok = fault.severity == Severity::Warning
                || (self.config.faults.prescan_failure == PrescanFailure::UseLastGoodFit
                    && self.needs_refit());
            if kind == JobKind::Frame && !degraded_ok {
                return Some(DeviceError::Faulted(fault.reason.clone()));
            }
        }
        // A postfit frame that will not prescan needs a fit for these scan settings now.
        if kind == JobKind::Frame
            && mode == DriveMode::Postfit
            && !self.needs_refit()
            && !self
                .scheme
                .fit
                .as_ref()
                .is_some_and(|f| f.settings.same_line_as(&self.scheme.settings))
        {
            return Some(if self.scheme.fit.as_ref().is_some_and(|f| f.locked) {
                DeviceError::FitLocked
            } else {
                DeviceError::NoFit
            });
        }
        None
    }

    /// Creates the job record, answers the client, runs the job to its end.
    fn start_job(
        &mut self,
        kind: JobKind,
        mode: Option<DriveMode>,
        reply: oneshot::Sender<Result<JobInfo, DeviceError>>,
    ) {
        let mode = mode.unwrap_or(self.scheme.settings.drive_mode);
        if let Some(refused) = self.refuse_job(kind, mode) {
            let _ = reply.send(Err(refused));
            return;
        }
        let info = JobInfo {
            id: self.ids.next_job(),
            kind,
            state: JobState::Running,
            progress: 0.0,
            phase: Phase::Starting,
            error: None,
            frame_id: None,
            prescan_id: None,
            started_device_s: self.io.time_s(),
            ended_device_s: None,
            created_at: SystemTime::now(),
        };
        self.run.job = Some(info.clone());
        self.remember_job();
        let _ = reply.send(Ok(info.clone()));
        let span = tracing::info_span!("job", id = %info.id, kind = ?kind);
        let _entered = span.enter();
        tracing::info!("job started");
        // A fault armed now is for this job: if the job never enters its phase, its
        // end says so.
        let armed_for = self.run.armed.map(|(fault, at)| {
            let lines = (kind == JobKind::Frame).then_some(self.scheme.settings.lines);
            (
                fault,
                at,
                at.unreachable_in(
                    lines,
                    self.scheme.settings.refine().iterations as u32,
                    self.scheme.settings.prescan_cycles,
                ),
            )
        });
        self.strike_armed(Phase::Starting);
        self.run.cancel = false;
        self.io.samples_done = 0;
        self.run.progress_total = 0;
        self.run.progress_published = -1.0;
        let result = match kind {
            JobKind::Prescan => self.prescan_job(),
            JobKind::Frame => self.frame_job(mode),
        };
        self.end_job(result, armed_for);
    }

    /// What a job's stop makes of it: its final state and error.
    pub(super) fn outcome(result: &Result<(), Stop>) -> (JobState, Option<String>) {
        match result {
            Ok(()) => (JobState::Done, None),
            Err(Stop::Cancelled) => (
                JobState::Cancelled,
                Some("cancelled by a client".to_string()),
            ),
            Err(Stop::Shutdown) => (
                JobState::Cancelled,
                Some("cancelled: the daemon is shutting down".to_string()),
            ),
            Err(Stop::Failed(m) | Stop::Fault(m)) => (JobState::Failed, Some(m.clone())),
            Err(Stop::Hardware(e)) => (JobState::Failed, Some(format!("the scanner failed: {e}"))),
        }
    }

    fn end_job(
        &mut self,
        result: Result<(), Stop>,
        armed_for: Option<(SimFault, PhaseTrigger, Option<String>)>,
    ) {
        let (state, error) = Self::outcome(&result);
        // Whatever stopped the job, the scanner is parked safely, and the park is
        // checked: a drive that did not move or a sensor that gave no reading is an
        // ERROR fault (the scanner may not be at rest).
        let unparked = if result.is_err() {
            self.left_line();
            self.health.state = ScannerState::Parking;
            self.set_phase_quiet(Phase::Parking);
            self.publish(EventKind::StateChanged, None);
            self.verified_park().err()
        } else {
            None
        };
        match &result {
            Err(Stop::Fault(reason)) => {
                self.raise_fault(Severity::Error, reason.clone());
                self.health.state = ScannerState::Fault;
            }
            Err(Stop::Hardware(e)) => {
                let reason = error.clone().unwrap_or_else(|| e.to_string());
                self.raise_fault(e.severity(), reason);
                self.health.state = ScannerState::Fault;
            }
            _ => {
                // A fault stays until a successful prescan clears it.
                self.health.state = if self.health.fault.is_some() {
                    ScannerState::Fault
                } else {
                    ScannerState::Idle
                };
            }
        }
        if let Some(reason) = unparked {
            // After the job's own fault, which says what went wrong first.
            match &mut self.health.fault {
                Some(fault) if fault.severity >= Severity::Error => {
                    fault.reason = format!("{}; then: {reason}", fault.reason);
                    tracing::error!(%reason, "the park could not be verified");
                }
                _ => self.raise_fault(Severity::Error, reason),
            }
            self.health.state = ScannerState::Fault;
        }
        // A fault armed for this job that it never fired: disarmed, and said.
        if let Some((fault, at, why)) = armed_for
            && self.run.armed.is_some_and(|(f, a)| f == fault && a == at)
        {
            self.run.armed = None;
            let why = why.unwrap_or_else(|| "the job never entered that phase".into());
            self.raise_fault(
                Severity::Warning,
                format!("the simulator fault {fault:?} armed for `{at}` did not fire ({why}); it is disarmed"),
            );
            if self.health.state == ScannerState::Idle {
                self.health.state = ScannerState::Fault;
            }
        }
        if let Some(job) = &mut self.run.job {
            job.state = state;
            if state != JobState::Done {
                // Its frame was never saved: do not point at it.
                job.frame_id = None;
            }
            job.error = error.clone();
            job.ended_device_s = Some(self.io.time_s());
            if state == JobState::Done {
                job.progress = 1.0;
                job.phase = Phase::Done;
            }
        }
        match &error {
            Some(e) => tracing::warn!(error = %e, ?state, "job ended"),
            None => tracing::info!("job done"),
        }
        self.remember_job();
        // The job's last samples (the park, when it stopped early) end mid-block:
        // watchers see them now, not when the next job samples.
        self.flush_telemetry();
        if self.health.fault.is_some() && self.health.state == ScannerState::Fault {
            self.publish(EventKind::Fault, None);
        }
        // The event carries the ended job; the latest status is already without it,
        // so a client that saw JobEnded and asks GetStatus finds the scanner free.
        let ended = self.snapshot();
        self.run.job = None;
        self.publisher.publish_job_end(ended, self.snapshot());
        if let Err(e) = self.io.set_sensor(false) {
            tracing::error!(error = %e, "could not switch the sensor off");
        }
    }

    /// Stores the running job's record where handlers find it.
    pub(super) fn remember_job(&self) {
        if let Some(job) = &self.run.job {
            self.publisher.remember_job(job);
        }
    }

    /// A new prescan id.
    pub(super) fn next_prescan_id(&mut self) -> String {
        self.ids.next_prescan()
    }

    /// The status as it is.
    pub(super) fn snapshot(&self) -> Arc<StatusSnapshot> {
        Arc::new(StatusSnapshot {
            state: self.health.state,
            job: self.run.job.clone(),
            fit: self.scheme.fit.clone(),
            device: self.info.clone(),
            clock: self.config.clock,
            fault: self.health.fault.clone(),
            device_time_s: self.io.time_s(),
            max_lateness_s: self.io.max_lateness_s(),
            last_save_max_lateness_s: self.saving.last_max_lateness_s,
            frames_completed: self.health.frames_completed,
            slew_limited_samples: self.io.slew_limited_samples,
            settings: self.scheme.settings.clone(),
            carried_drift_rate: self.scheme.drift_rate.map(|d| (d.line, d.fresh_until_s())),
        })
    }

    /// Publishes the status and an event.
    pub(super) fn publish(&self, kind: EventKind, frame_id: Option<String>) {
        self.publisher.publish(self.snapshot(), kind, frame_id);
    }

    /// Publishes the status without an event (time passed).
    fn publish_quiet(&self) {
        self.publisher.publish_quiet(self.snapshot());
    }

    /// Sets the phase of the running job and publishes it.
    pub(super) fn set_phase(&mut self, phase: Phase) {
        self.set_phase_quiet(phase);
        self.remember_job();
        self.publish(EventKind::JobProgress, None);
    }

    /// Sets the phase without publishing an event (progress events carry it).
    pub(super) fn set_phase_quiet(&mut self, phase: Phase) {
        self.strike_armed(phase);
        if let Some(job) = &mut self.run.job {
            job.phase = phase;
        }
    }

    /// Changes the scanner's state and publishes it.
    pub(super) fn set_state(&mut self, state: ScannerState) {
        if self.health.state != state {
            self.health.state = state;
            self.publish(EventKind::StateChanged, None);
        }
    }

    /// The fit basis for `half` samples, computed once per length.
    pub(super) fn basis(&mut self, half: usize) -> &FitBasis {
        if self
            .scheme
            .basis
            .as_ref()
            .is_none_or(|b| b.samples() != half)
        {
            self.scheme.basis = Some(FitBasis::new(half));
        }
        self.scheme.basis.as_ref().expect("just set")
    }
}

/// What a scan may be on this backend under this configuration: the bounds
/// `ScanSettings::validate` checks (at start, in previews and in every update).
pub(super) fn scan_limits(info: &DeviceInfo, config: &DeviceConfig) -> Limits {
    Limits::new(
        info.sample_rate_hz,
        info.stroke_um,
        info.y_stroke_um,
        info.resonance_hz,
        config.max_frame_bytes,
        config.max_message_bytes,
    )
}

/// The number of prescan id `id` if it was made in the session of boot stamp `boot`
/// (`prescan-<boot>-<number>`).
fn prescan_number(id: &str, boot: &str) -> Option<u64> {
    id.strip_prefix("prescan-")?
        .strip_prefix(boot)?
        .strip_prefix('-')?
        .parse()
        .ok()
}

#[cfg(test)]
pub(super) mod testing {
    //! A device to test the thread's parts on, with no thread running it.

    use std::sync::{Arc, Mutex};

    use tokio_util::sync::CancellationToken;

    use super::{Device, DeviceConfig, DeviceHandle, supervisor};
    use crate::acquisition::FrameStore;
    use crate::device::{ClockKind, Recorded, RecordingScanner, Scanner, SimulatedScanner};

    /// A device on the simulator behind a recording backend.
    pub(in crate::device) struct Rig {
        pub device: Device,
        /// What the backend was given.
        pub record: Arc<Mutex<Recorded>>,
        /// Its handle (the outlets stay open while the rig lives).
        pub _handle: DeviceHandle,
        _dir: tempfile::TempDir,
    }

    /// The device (virtual clock, default settings, rest at 0 V) on the default
    /// simulator (seed 7), behind the recording backend `backend` makes of it.
    pub(in crate::device) fn rig(
        backend: impl FnOnce(Box<dyn Scanner>) -> RecordingScanner,
    ) -> Rig {
        let dir = tempfile::tempdir().expect("a temporary directory");
        let store = Arc::new(FrameStore::open(dir.path()).expect("a frame store"));
        let sim = SimulatedScanner::new(&Default::default(), 7).expect("the default simulator");
        let scanner = backend(Box::new(sim));
        let record = scanner.record();
        let config = DeviceConfig {
            clock: ClockKind::Virtual,
            ..DeviceConfig::default()
        };
        let (device, handle, _writer) =
            supervisor::assemble(Box::new(scanner), config, store, CancellationToken::new())
                .expect("the device assembled");
        Rig {
            device,
            record,
            _handle: handle,
            _dir: dir,
        }
    }
}
