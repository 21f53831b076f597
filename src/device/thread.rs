//! The device thread: command loop, pacing, publication.

use std::collections::VecDeque;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use tokio::sync::{broadcast, oneshot, watch};
use tokio_util::sync::CancellationToken;

use super::settings::{FaultSettings, PrescanFailure};
use super::{
    ClockKind, DeviceError, DeviceEvent, DeviceInfo, EventKind, FitRecord, FrameLine, JobInfo,
    JobKind, JobState, PrescanRecord, ScannerState, Severity, SimFault, StatusSnapshot,
    TelemetryBatch,
};
use crate::acquisition::{
    FrameIndex, FrameStore, FrameWriter, PendingFrame, SaveOutcome, WriterThread,
};
use crate::device::Scanner;
use postfit_core::postfit::FitBasis;
use postfit_core::scan::{Limits, ScanSettings, ScanSettingsPatch};

/// Speed of every y move that is not a line step, µm/s.
pub const Y_SLEW_UM_PER_S: f64 = 100.0;

/// How the device thread runs.
#[derive(Debug, Clone)]
pub struct DeviceConfig {
    /// How device time advances.
    pub clock: ClockKind,
    /// Samples per block: the unit of pacing, command handling and telemetry.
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
    /// Jobs and prescans kept in memory for GetJob / GetPrescan.
    pub history: usize,
    /// The amplifier's slew limit, enforced on every sample, V/s.
    pub max_slew_v_per_s: f64,
    /// Memory a frame may hold, bytes (bounds pixels × lines).
    pub max_frame_bytes: u64,
    /// Largest message the API sends, bytes (a frame with its pixels must fit).
    pub max_message_bytes: u64,
    /// Fault gates and the prescan-failure policy.
    pub faults: FaultSettings,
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
            max_slew_v_per_s: 1.0e6,
            max_frame_bytes: 1 << 30,
            max_message_bytes: 96 << 20,
            faults: FaultSettings::default(),
        }
    }
}

/// What only a simulator does.
#[derive(Debug, Clone, PartialEq)]
pub enum SimCommand {
    /// Inject (or clear) a fault: now, or armed for when a job enters a phase that
    /// starts with the text.
    InjectFault(SimFault, Option<String>),
    /// Switch drift.
    SetDrift(bool),
    /// Let simulated time pass (virtual clock only).
    AdvanceClock(f64),
}

/// A simulator command's answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimReply {
    /// The fault in force.
    Fault(SimFault),
    /// Whether drift acts.
    Drift(bool),
    /// Device time now, s.
    Time(f64),
}

/// A request to the device thread; each carries a oneshot for the answer.
#[derive(Debug)]
pub enum Command {
    /// Start a prescan job.
    StartPrescan(oneshot::Sender<Result<JobInfo, DeviceError>>),
    /// Start a frame job.
    StartFrame(oneshot::Sender<Result<JobInfo, DeviceError>>),
    /// Cancel a job.
    CancelJob(String, oneshot::Sender<Result<JobInfo, DeviceError>>),
    /// Override the fit.
    SetFit {
        /// Forward coefficients, V.
        forward: Vec<f64>,
        /// Backward coefficients, V.
        backward: Vec<f64>,
        /// Keep it through later frames.
        lock: bool,
        /// The answer.
        reply: oneshot::Sender<Result<FitRecord, DeviceError>>,
    },
    /// Change scan settings.
    UpdateSettings(
        ScanSettingsPatch,
        oneshot::Sender<Result<ScanSettings, DeviceError>>,
    ),
    /// A simulator command.
    Sim(SimCommand, oneshot::Sender<Result<SimReply, DeviceError>>),
    /// Clear a WARNING or ERROR fault.
    ClearFault(oneshot::Sender<Result<(), DeviceError>>),
}

/// The frame being (or last) acquired, with its lines so far (for late joiners).
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInProgress {
    /// The frame.
    pub frame_id: String,
    /// The job acquiring it.
    pub job_id: String,
    /// Its lines so far, in order.
    pub lines: Vec<Arc<FrameLine>>,
}

/// What handlers read without asking the device thread.
#[derive(Debug, Default)]
pub(crate) struct Shared {
    /// Recent jobs, oldest first.
    pub jobs: Mutex<VecDeque<JobInfo>>,
    /// Recent prescans, oldest first.
    pub prescans: Mutex<VecDeque<Arc<PrescanRecord>>>,
    /// The frame being (or last) acquired.
    pub frame: Mutex<Option<FrameInProgress>>,
}

/// The daemon's side of the device: send commands, read state, subscribe.
#[derive(Debug, Clone)]
pub struct DeviceHandle {
    /// Commands to the thread (bounded; never blocks a handler).
    commands: SyncSender<Command>,
    /// The latest status.
    status: watch::Receiver<Arc<StatusSnapshot>>,
    /// Status events.
    events: broadcast::Sender<DeviceEvent>,
    /// Telemetry batches.
    telemetry: broadcast::Sender<Arc<TelemetryBatch>>,
    /// Lines of the frame being acquired.
    lines: broadcast::Sender<Arc<FrameLine>>,
    /// Jobs, prescans, the current frame.
    shared: Arc<Shared>,
    /// The frame store, for reading (on `spawn_blocking`).
    store: Arc<FrameStore>,
    /// The metadata of every stored frame.
    index: Arc<FrameIndex>,
    /// Whether the device is a simulator.
    simulator: bool,
}

impl DeviceHandle {
    /// Sends a command built around a fresh oneshot and awaits the answer.
    ///
    /// # Errors
    /// [`DeviceError::Unavailable`] when the thread is gone or its queue is full;
    /// otherwise the device's answer.
    pub async fn request<T>(
        &self,
        make: impl FnOnce(oneshot::Sender<Result<T, DeviceError>>) -> Command,
    ) -> Result<T, DeviceError> {
        let (tx, rx) = oneshot::channel();
        match self.commands.try_send(make(tx)) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                return Err(DeviceError::Unavailable);
            }
        }
        rx.await.map_err(|_| DeviceError::Unavailable)?
    }

    /// The latest status.
    pub fn status(&self) -> Arc<StatusSnapshot> {
        self.status.borrow().clone()
    }

    /// A receiver of the latest status.
    pub fn watch_status(&self) -> watch::Receiver<Arc<StatusSnapshot>> {
        self.status.clone()
    }

    /// Subscribes to status events.
    pub fn events(&self) -> broadcast::Receiver<DeviceEvent> {
        self.events.subscribe()
    }

    /// Subscribes to telemetry.
    pub fn telemetry(&self) -> broadcast::Receiver<Arc<TelemetryBatch>> {
        self.telemetry.subscribe()
    }

    /// Subscribes to frame lines, and returns the frame in progress (or last acquired)
    /// with its lines so far, taken atomically with the subscription so that no line is
    /// missed or repeated.
    pub fn frame_lines(&self) -> (broadcast::Receiver<Arc<FrameLine>>, Option<FrameInProgress>) {
        let guard = self.shared.frame.lock().unwrap_or_else(|e| e.into_inner());
        (self.lines.subscribe(), guard.clone())
    }

    /// A recent job.
    pub fn job(&self, id: &str) -> Option<JobInfo> {
        let jobs = self.shared.jobs.lock().unwrap_or_else(|e| e.into_inner());
        jobs.iter().rev().find(|j| j.id == id).cloned()
    }

    /// A recent prescan, or the last one.
    pub fn prescan(&self, id: Option<&str>) -> Option<Arc<PrescanRecord>> {
        let prescans = self
            .shared
            .prescans
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        match id {
            Some(id) => prescans.iter().rev().find(|p| p.id == id).cloned(),
            None => prescans.back().cloned(),
        }
    }

    /// The frame store, for reading; its methods block on file I/O, so call them on
    /// `spawn_blocking`.
    pub fn store(&self) -> &Arc<FrameStore> {
        &self.store
    }

    /// The metadata of every stored frame, in memory (updated as frames become
    /// durable).
    pub fn frame_index(&self) -> &Arc<FrameIndex> {
        &self.index
    }

    /// Whether the device is a simulator.
    pub fn is_simulator(&self) -> bool {
        self.simulator
    }
}

/// The running device thread; join it after the daemon has dropped its handles.
#[derive(Debug)]
pub struct DeviceThread {
    /// The OS thread; it returns the drive it left the scanner at.
    join: std::thread::JoinHandle<f64>,
    /// The frame writer, which ends after the device thread (it saves what the device
    /// handed it last).
    writer: WriterThread,
}

impl DeviceThread {
    /// Waits for the thread to end (it parks the scanner first), then for the frame
    /// writer to save what it was handed last, and returns the drive the scanner was
    /// left at, V.
    ///
    /// # Errors
    /// When the device thread or the writer panicked.
    pub fn join(self) -> Result<f64, String> {
        let drive = self
            .join
            .join()
            .map_err(|p| format!("device thread panicked: {}", panic_message(p.as_ref())));
        // The device's FrameWriter is gone with its thread: the writer ends.
        let written = self.writer.join();
        let drive = drive?;
        written.map(|()| drive)
    }
}

/// Starts the device thread on `scanner`, and the frame writer on `store` (after
/// indexing the frames in it). It runs until `shutdown` is cancelled (or every
/// handle is dropped), then cancels any job, parks the scanner and returns.
///
/// # Errors
/// When the OS cannot start a thread, or `frames/` cannot be listed.
pub fn spawn(
    mut scanner: Box<dyn Scanner>,
    config: DeviceConfig,
    store: Arc<FrameStore>,
    shutdown: CancellationToken,
) -> std::io::Result<(DeviceHandle, DeviceThread)> {
    let index = Arc::new(FrameIndex::scan(&store).map_err(std::io::Error::other)?);
    let (writer, writer_thread) = crate::acquisition::writer::spawn(store.clone(), index.clone())?;
    let (tx, rx) = std::sync::mpsc::sync_channel(256);
    let info = scanner.info();
    let simulator = scanner.simulator().is_some();
    let initial = Arc::new(StatusSnapshot {
        state: ScannerState::Idle,
        job: None,
        fit: config.fit.clone(),
        device: info.clone(),
        clock: config.clock,
        fault: None,
        device_time_s: scanner.time_s(),
        max_lateness_s: 0.0,
        last_save_max_lateness_s: 0.0,
        frames_completed: 0,
        slew_limited_samples: 0,
        settings: config.settings.clone(),
    });
    let (status_tx, status_rx) = watch::channel(initial);
    let (events, _) = broadcast::channel(config.event_capacity.max(1));
    let (telemetry, _) = broadcast::channel(config.event_capacity.max(1));
    let (lines, _) = broadcast::channel(config.event_capacity.max(1));
    let shared = Arc::new(Shared::default());
    let handle = DeviceHandle {
        commands: tx,
        status: status_rx,
        events: events.clone(),
        telemetry: telemetry.clone(),
        lines: lines.clone(),
        shared: shared.clone(),
        store,
        index,
        simulator,
    };
    let publisher = Publisher {
        status: status_tx,
        events,
        telemetry,
        lines,
        shared,
    };
    let device = Device::new(scanner, info, config, writer, rx, shutdown, publisher);
    let join = std::thread::Builder::new()
        .name("postfit-device".into())
        .spawn(move || device.run())?;
    Ok((
        handle,
        DeviceThread {
            join,
            writer: writer_thread,
        },
    ))
}

/// The device thread's outlets.
pub(super) struct Publisher {
    /// Latest status.
    pub status: watch::Sender<Arc<StatusSnapshot>>,
    /// Status events.
    pub events: broadcast::Sender<DeviceEvent>,
    /// Telemetry.
    pub telemetry: broadcast::Sender<Arc<TelemetryBatch>>,
    /// Frame lines.
    pub lines: broadcast::Sender<Arc<FrameLine>>,
    /// Shared state.
    pub shared: Arc<Shared>,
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
}

/// The device thread's state. Only this thread touches the scanner.
pub(super) struct Device {
    /// The hardware.
    pub scanner: Box<dyn Scanner>,
    /// What the hardware is.
    pub info: DeviceInfo,
    /// How the thread runs.
    pub config: DeviceConfig,
    /// Writes fits and frames (the device thread itself never touches a file).
    pub writer: FrameWriter,
    /// The frame being written by the writer, while its job waits for it.
    saving: Option<String>,
    /// Worst lateness while the last frame was saved, s.
    last_save_max_lateness_s: f64,
    /// Incoming commands.
    commands: Receiver<Command>,
    /// Daemon shutdown.
    shutdown: CancellationToken,
    /// Outlets.
    pub publisher: Publisher,
    /// What the scanner does.
    pub state: ScannerState,
    /// The running job.
    pub job: Option<JobInfo>,
    /// The fit in force.
    pub fit: Option<FitRecord>,
    /// The fault in force.
    pub fault: Option<super::Fault>,
    /// Scan settings in force.
    pub settings: ScanSettings,
    /// The drive of the last sample, V.
    pub drive_v: f64,
    /// The y position of the last sample, µm (ideal y axis; 0 at rest).
    pub y_um: f64,
    /// The sensor's last reading (NaN when off or absent), µm.
    pub reading_um: f64,
    /// The fit basis, cached per half-line length.
    pub basis: Option<FitBasis>,
    /// Samples left in the current block.
    block_left: usize,
    /// Wall and device time at the start of the paced run.
    pace_origin: (Instant, f64),
    /// Worst lateness, s.
    pub max_lateness_s: f64,
    /// Telemetry being collected.
    telemetry: TelemetryBatch,
    /// Samples between telemetry samples.
    telemetry_every: usize,
    /// Samples since the last telemetry sample.
    telemetry_count: usize,
    /// Cancellation requested for the running job.
    cancel: bool,
    /// Frames completed since start.
    pub frames_completed: u64,
    /// Progress: samples done and planned for the running job.
    pub progress: (usize, usize),
    /// Progress last published.
    progress_published: f64,
    /// Id counters: jobs, prescans.
    counters: (u64, u64),
    /// Boot stamp in ids (hex Unix seconds).
    boot: String,
    /// Wall time of the last idle accounting (real-time clock).
    idle_mark: Instant,
    /// What scans the hardware and the daemon allow.
    pub limits: Limits,
    /// Largest drive change of one sample, V (the slew limit).
    max_step_v: f64,
    /// Samples whose commanded drive the slew limit cut.
    pub slew_limited_samples: u64,
    /// A simulator fault armed for a job phase (phase prefix).
    armed: Option<(SimFault, String)>,
}

impl Device {
    fn new(
        scanner: Box<dyn Scanner>,
        info: DeviceInfo,
        config: DeviceConfig,
        writer: FrameWriter,
        commands: Receiver<Command>,
        shutdown: CancellationToken,
        publisher: Publisher,
    ) -> Self {
        let telemetry_every = (info.sample_rate_hz / config.telemetry_rate_hz.max(1.0))
            .round()
            .max(1.0) as usize;
        let limits = Limits::new(
            info.sample_rate_hz,
            info.stroke_um,
            info.resonance_hz,
            config.max_frame_bytes,
            config.max_message_bytes,
        );
        let max_step_v = config.max_slew_v_per_s / info.sample_rate_hz;
        let boot = SystemTime::now()
            .duration_since(SystemTime::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        Self {
            scanner,
            writer,
            saving: None,
            last_save_max_lateness_s: 0.0,
            commands,
            shutdown,
            publisher,
            state: ScannerState::Idle,
            job: None,
            fit: config.fit.clone(),
            fault: None,
            settings: config.settings.clone(),
            drive_v: config.rest_v,
            y_um: 0.0,
            reading_um: f64::NAN,
            basis: None,
            block_left: config.block_samples.max(1),
            pace_origin: (Instant::now(), 0.0),
            max_lateness_s: 0.0,
            telemetry: TelemetryBatch::default(),
            telemetry_every,
            telemetry_count: 0,
            cancel: false,
            frames_completed: 0,
            progress: (0, 0),
            progress_published: -1.0,
            counters: (0, 0),
            boot: format!("{boot:x}"),
            idle_mark: Instant::now(),
            limits,
            max_step_v,
            slew_limited_samples: 0,
            armed: None,
            info,
            config,
        }
    }

    /// The command loop: idle until a command, run jobs, park at the end; returns the
    /// final drive.
    fn run(mut self) -> f64 {
        tracing::info!(kind = %self.info.kind, sample_rate_hz = self.info.sample_rate_hz, clock = ?self.config.clock, "device thread started");
        let served = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.serve()));
        if let Err(panic) = served {
            self.after_panic(&panic_message(panic.as_ref()));
            return self.drive_v;
        }
        self.park_at_exit();
        tracing::info!(
            drive_v = self.drive_v,
            "device thread stopped, scanner parked"
        );
        self.drive_v
    }

    /// Supervision after a panic in the thread: report a CRITICAL fault, fail the job,
    /// try once to park, and end the thread, so that every command then answers
    /// UNAVAILABLE (the command queue closes) while the last status stays readable.
    fn after_panic(&mut self, message: &str) {
        tracing::error!(panic = %message, "the device thread panicked; the scanner needs a restart of the daemon");
        // Close the command queue first: from now on every command answers UNAVAILABLE,
        // also while the park below runs.
        let (_, closed) = std::sync::mpsc::sync_channel(0);
        drop(std::mem::replace(&mut self.commands, closed));
        let reason = format!(
            "the device thread panicked ({message}); the scanner is not driven any more: restart postfitd"
        );
        self.fault = Some(super::Fault {
            severity: Severity::Critical,
            reason: reason.clone(),
            at_device_s: self.scanner.time_s(),
            job_id: self.job.as_ref().map(|j| j.id.clone()),
        });
        if let Some(job) = &mut self.job {
            job.state = JobState::Failed;
            job.frame_id = None;
            job.error = Some(reason);
            job.ended_device_s = Some(self.scanner.time_s());
        }
        self.remember_job();
        self.state = ScannerState::Fault;
        self.publish(EventKind::Fault, None);
        if self.job.is_some() {
            self.publish(EventKind::JobEnded, None);
            self.job = None;
        }
        // The driver may be unusable; park if it still answers, never panic twice.
        let parked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.scanner.set_sensor(false);
            let _ = self.ramp_to(self.config.rest_v, 0.0, false);
        }));
        match parked {
            Ok(()) => tracing::warn!(drive_v = self.drive_v, "parked after the panic"),
            Err(_) => {
                tracing::error!(
                    drive_v = self.drive_v,
                    "could not park after the panic: the drive is left where it was"
                )
            }
        }
        self.publish(EventKind::StateChanged, None);
    }

    /// Serves commands until shutdown or until every handle is gone.
    fn serve(&mut self) {
        self.scanner.set_sensor(false);
        loop {
            if self.shutdown.is_cancelled() {
                break;
            }
            match self.commands.recv_timeout(Duration::from_millis(50)) {
                Ok(command) => {
                    self.account_idle();
                    self.handle_idle(command);
                }
                Err(RecvTimeoutError::Timeout) => self.account_idle(),
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
    }

    /// Real-time clock: idle wall time is device time too (the scanner sits at its
    /// drive while it passes; drift goes on).
    fn account_idle(&mut self) {
        let now = Instant::now();
        if self.config.clock == ClockKind::Realtime {
            let elapsed = now.duration_since(self.idle_mark).as_secs_f64();
            self.scanner.idle(elapsed);
            self.publish_quiet();
        }
        self.idle_mark = now;
    }

    fn park_at_exit(&mut self) {
        // Ramp to rest; commands are no longer served, and shutdown does not stop it.
        self.state = ScannerState::Parking;
        self.publish(EventKind::StateChanged, None);
        let _ = self.ramp_to(self.config.rest_v, 0.0, false);
        self.state = ScannerState::Idle;
        self.publish(EventKind::StateChanged, None);
    }

    /// Answers a command while no job runs; starts jobs.
    fn handle_idle(&mut self, command: Command) {
        match command {
            Command::StartPrescan(reply) => self.start_job(JobKind::Prescan, reply),
            Command::StartFrame(reply) => self.start_job(JobKind::Frame, reply),
            Command::CancelJob(id, reply) => {
                let _ = reply.send(self.finished_job(&id));
            }
            Command::SetFit {
                forward,
                backward,
                lock,
                reply,
            } => {
                let _ = reply.send(self.set_fit(forward, backward, lock));
            }
            Command::UpdateSettings(patch, reply) => {
                let _ = reply.send(self.update_settings(&patch));
            }
            Command::Sim(command, reply) => {
                let _ = reply.send(self.sim(command, true));
            }
            Command::ClearFault(reply) => {
                let _ = reply.send(self.clear_fault());
            }
        }
    }

    /// Answers a command while a job runs (from between blocks).
    fn handle_busy(&mut self, command: Command) {
        let busy = || DeviceError::Busy {
            job_id: self.job.as_ref().map(|j| j.id.clone()).unwrap_or_default(),
        };
        match command {
            Command::StartPrescan(reply) | Command::StartFrame(reply) => {
                let refusal = match &self.saving {
                    Some(frame_id) => DeviceError::Saving {
                        job_id: self.job.as_ref().map(|j| j.id.clone()).unwrap_or_default(),
                        frame_id: frame_id.clone(),
                    },
                    None => busy(),
                };
                let _ = reply.send(Err(refusal));
            }
            Command::CancelJob(id, reply) => {
                let running = self.job.as_ref().is_some_and(|j| j.id == id);
                if running && self.saving.is_some() {
                    // The frame is acquired in full: it is kept, not thrown away.
                    tracing::info!("cancel of a job that is saving its frame: the save goes on");
                    let _ = reply.send(Ok(self.job.clone().expect("running")));
                } else if running {
                    self.cancel = true;
                    let mut info = self.job.clone().expect("running");
                    info.phase = "cancelling".into();
                    let _ = reply.send(Ok(info));
                } else {
                    let _ = reply.send(self.finished_job(&id));
                }
            }
            Command::SetFit { reply, .. } => {
                let _ = reply.send(Err(busy()));
            }
            Command::UpdateSettings(_, reply) => {
                let _ = reply.send(Err(busy()));
            }
            Command::Sim(command, reply) => {
                let _ = reply.send(self.sim(command, false));
            }
            Command::ClearFault(reply) => {
                let _ = reply.send(Err(busy()));
            }
        }
    }

    /// ClearFault: a WARNING or ERROR fault goes; a CRITICAL one cannot.
    fn clear_fault(&mut self) -> Result<(), DeviceError> {
        match &self.fault {
            None => Ok(()),
            Some(f) if f.severity == Severity::Critical => {
                Err(DeviceError::Critical(f.reason.clone()))
            }
            Some(f) => {
                tracing::info!(reason = %f.reason, "fault cleared by a client");
                self.fault = None;
                self.state = ScannerState::Idle;
                self.publish(EventKind::StateChanged, None);
                Ok(())
            }
        }
    }

    /// Records a fault, keeping the worse of it and one in force (the caller publishes
    /// the new status).
    pub(super) fn raise_fault(&mut self, severity: Severity, reason: String) {
        let job_id = self.job.as_ref().map(|j| j.id.clone());
        if self.fault.as_ref().is_some_and(|f| f.severity > severity) {
            return;
        }
        match severity {
            Severity::Warning => tracing::warn!(%reason, "scanner degraded"),
            _ => tracing::error!(%reason, ?severity, "scanner fault"),
        }
        self.fault = Some(super::Fault {
            severity,
            reason,
            at_device_s: self.scanner.time_s(),
            job_id,
        });
    }

    /// Arms or fires a simulator fault when a job enters `phase`.
    pub(super) fn strike_armed(&mut self, phase: &str) {
        if self
            .armed
            .as_ref()
            .is_some_and(|(_, prefix)| phase.starts_with(prefix.as_str()))
        {
            let (fault, _) = self.armed.take().expect("armed");
            if let Some(sim) = self.scanner.simulator() {
                tracing::warn!(?fault, phase, "armed simulator fault strikes");
                sim.inject_fault(fault);
            }
        }
    }

    fn finished_job(&self, id: &str) -> Result<JobInfo, DeviceError> {
        let jobs = self
            .publisher
            .shared
            .jobs
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        jobs.iter()
            .rev()
            .find(|j| j.id == id)
            .cloned()
            .ok_or_else(|| DeviceError::UnknownJob(id.into()))
    }

    fn update_settings(&mut self, patch: &ScanSettingsPatch) -> Result<ScanSettings, DeviceError> {
        let next = patch.apply(&self.settings);
        next.validate(&self.limits)?;
        if next != self.settings {
            self.settings = next;
            self.publish(EventKind::SettingsChanged, None);
        }
        Ok(self.settings.clone())
    }

    fn sim(&mut self, command: SimCommand, idle: bool) -> Result<SimReply, DeviceError> {
        let clock = self.config.clock;
        if let SimCommand::AdvanceClock(seconds) = command {
            if clock != ClockKind::Virtual {
                return Err(DeviceError::NotVirtualClock);
            }
            if !idle {
                return Err(DeviceError::Busy {
                    job_id: self.job.as_ref().map(|j| j.id.clone()).unwrap_or_default(),
                });
            }
            if !(seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0) {
                return Err(DeviceError::Argument {
                    field: "seconds",
                    message: format!("{seconds} is not in (0, 86400]"),
                });
            }
        }
        let sim = self.scanner.simulator().ok_or(DeviceError::NotSimulator)?;
        let reply = match command {
            SimCommand::InjectFault(fault, None) => {
                sim.inject_fault(fault);
                self.armed = None;
                tracing::warn!(?fault, "simulator fault injected");
                SimReply::Fault(sim.fault())
            }
            SimCommand::InjectFault(fault, Some(phase)) => {
                tracing::warn!(?fault, phase, "simulator fault armed");
                self.armed = Some((fault, phase));
                SimReply::Fault(sim.fault())
            }
            SimCommand::SetDrift(on) => {
                sim.set_drift(on);
                SimReply::Drift(sim.drift_enabled())
            }
            SimCommand::AdvanceClock(seconds) => {
                self.scanner.idle(seconds);
                self.publish_quiet();
                SimReply::Time(self.scanner.time_s())
            }
        };
        Ok(reply)
    }

    /// Creates the job record, answers the client, runs the job to its end.
    fn start_job(&mut self, kind: JobKind, reply: oneshot::Sender<Result<JobInfo, DeviceError>>) {
        if let Some(fault) = &self.fault {
            // A frame needs a healthy scanner, unless the policy is to image on the last
            // good fit; a prescan is how a fault is cleared (or ClearFault).
            // (Under use_last_good_fit an ERROR fault lets a frame start only if it
            // prescans first: it then images on a fresh fit, or falls back with a
            // warning in its metadata; never silently on the old fit.)
            let degraded_ok = fault.severity == Severity::Warning
                || (self.config.faults.prescan_failure == PrescanFailure::UseLastGoodFit
                    && self.needs_refit());
            if kind == JobKind::Frame && !degraded_ok {
                let _ = reply.send(Err(DeviceError::Faulted(fault.reason.clone())));
                return;
            }
        }
        // A frame that will not prescan needs a fit for these scan settings now.
        if kind == JobKind::Frame
            && !self.needs_refit()
            && !self
                .fit
                .as_ref()
                .is_some_and(|f| f.settings.same_line_as(&self.settings))
        {
            let _ = reply.send(Err(DeviceError::NoFit));
            return;
        }
        self.counters.0 += 1;
        let info = JobInfo {
            id: format!("job-{}-{:04}", self.boot, self.counters.0),
            kind,
            state: JobState::Running,
            progress: 0.0,
            phase: "starting".into(),
            error: None,
            frame_id: None,
            prescan_id: None,
            started_device_s: self.scanner.time_s(),
            ended_device_s: None,
            created_at: SystemTime::now(),
        };
        self.job = Some(info.clone());
        self.remember_job();
        let _ = reply.send(Ok(info.clone()));
        let span = tracing::info_span!("job", id = %info.id, kind = ?kind);
        let _entered = span.enter();
        tracing::info!("job started");
        self.cancel = false;
        self.progress = (0, 0);
        self.progress_published = -1.0;
        self.pace_origin = (Instant::now(), self.scanner.time_s());
        let result = match kind {
            JobKind::Prescan => self.prescan_job(),
            JobKind::Frame => self.frame_job(),
        };
        self.end_job(result);
    }

    fn end_job(&mut self, result: Result<(), Stop>) {
        let (state, error) = match &result {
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
        };
        if result.is_err() {
            // Whatever stopped the job, the scanner is parked safely.
            self.state = ScannerState::Parking;
            if let Some(job) = &mut self.job {
                job.phase = "parking".into();
            }
            self.publish(EventKind::StateChanged, None);
            let _ = self.ramp_to(self.config.rest_v, 0.0, false);
        }
        if let Err(Stop::Fault(reason)) = &result {
            self.raise_fault(Severity::Error, reason.clone());
            self.state = ScannerState::Fault;
        } else {
            // A fault stays until a successful prescan clears it.
            self.state = if self.fault.is_some() {
                ScannerState::Fault
            } else {
                ScannerState::Idle
            };
        }
        if let Some(job) = &mut self.job {
            job.state = state;
            if state != JobState::Done {
                // Its frame was never saved: do not point at it.
                job.frame_id = None;
            }
            job.error = error.clone();
            job.ended_device_s = Some(self.scanner.time_s());
            if state == JobState::Done {
                job.progress = 1.0;
                job.phase = "done".into();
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
        if self.fault.is_some() && self.state == ScannerState::Fault {
            self.publish(EventKind::Fault, None);
        }
        self.publish(EventKind::JobEnded, None);
        self.job = None;
        self.publish(EventKind::StateChanged, None);
        self.scanner.set_sensor(false);
        self.reading_um = f64::NAN;
    }

    /// Holds the scanner where it is until the writer reports frame `frame_id`
    /// durable (or failed), serving commands meanwhile: on the real-time clock it
    /// keeps sampling the held drive, paced in blocks (so the schedule, and its
    /// lateness, go on through the save); on the virtual clock no device time passes,
    /// as when idle, and commands are served every few milliseconds of wall time.
    /// While it waits, StartFrame and StartPrescan are refused naming the frame
    /// ([`DeviceError::Saving`]), and CancelJob of this job answers with the job and
    /// does not stop the save; a shutdown waits for the save too.
    pub(super) fn hold_until_durable(
        &mut self,
        frame_id: &str,
        pending: &PendingFrame,
    ) -> SaveOutcome {
        self.saving = Some(frame_id.to_owned());
        // The worst lateness of the save alone, then folded into the worst since start.
        let worst_before = std::mem::take(&mut self.max_lateness_s);
        let outcome = loop {
            if let Some(outcome) = pending.try_outcome() {
                break outcome;
            }
            match self.config.clock {
                ClockKind::Realtime => {
                    // Only Shutdown can stop a sample here (a cancel is not taken while
                    // saving), and the save is waited for regardless.
                    let _ = self.sample(self.drive_v, f64::NAN, self.y_um);
                }
                ClockKind::Virtual => {
                    if let Some(outcome) = pending.wait(Duration::from_millis(2)) {
                        break outcome;
                    }
                    while let Ok(command) = self.commands.try_recv() {
                        self.handle_busy(command);
                    }
                }
            }
        };
        self.saving = None;
        self.last_save_max_lateness_s = self.max_lateness_s;
        self.max_lateness_s = self.max_lateness_s.max(worst_before);
        outcome
    }

    /// Stores the running job's record where handlers find it.
    pub(super) fn remember_job(&self) {
        if let Some(job) = &self.job {
            let mut jobs = self
                .publisher
                .shared
                .jobs
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            if let Some(slot) = jobs.iter_mut().rev().find(|j| j.id == job.id) {
                *slot = job.clone();
            } else {
                jobs.push_back(job.clone());
                while jobs.len() > self.config.history {
                    jobs.pop_front();
                }
            }
        }
    }

    /// A new prescan id.
    pub(super) fn next_prescan_id(&mut self) -> String {
        self.counters.1 += 1;
        format!("prescan-{}-{:04}", self.boot, self.counters.1)
    }

    /// The status as it is.
    pub(super) fn snapshot(&self) -> Arc<StatusSnapshot> {
        Arc::new(StatusSnapshot {
            state: self.state,
            job: self.job.clone(),
            fit: self.fit.clone(),
            device: self.info.clone(),
            clock: self.config.clock,
            fault: self.fault.clone(),
            device_time_s: self.scanner.time_s(),
            max_lateness_s: self.max_lateness_s,
            last_save_max_lateness_s: self.last_save_max_lateness_s,
            frames_completed: self.frames_completed,
            slew_limited_samples: self.slew_limited_samples,
            settings: self.settings.clone(),
        })
    }

    /// Publishes the status and an event.
    pub(super) fn publish(&self, kind: EventKind, frame_id: Option<String>) {
        let status = self.snapshot();
        self.publisher.status.send_replace(status.clone());
        // No subscriber is not an error.
        let _ = self.publisher.events.send(DeviceEvent {
            kind,
            status,
            frame_id,
        });
    }

    /// Publishes the status without an event (time passed).
    fn publish_quiet(&self) {
        self.publisher.status.send_replace(self.snapshot());
    }

    /// Sets the phase of the running job and publishes it.
    pub(super) fn set_phase(&mut self, phase: impl Into<String>) {
        let phase = phase.into();
        self.strike_armed(&phase);
        if let Some(job) = &mut self.job {
            job.phase = phase;
        }
        self.remember_job();
        self.publish(EventKind::JobProgress, None);
    }

    /// Changes the scanner's state and publishes it.
    pub(super) fn set_state(&mut self, state: ScannerState) {
        if self.state != state {
            self.state = state;
            self.publish(EventKind::StateChanged, None);
        }
    }

    /// One sample: `drive_v` on x, `y_um` on y; `reference_um` is for telemetry.
    /// Every `block_samples` samples: pacing, telemetry, commands, cancellation.
    #[inline]
    pub(super) fn sample(
        &mut self,
        drive_v: f64,
        reference_um: f64,
        y_um: f64,
    ) -> Result<super::Reading, Stop> {
        // The amplifier's slew limit, on every path (scan lines, overrides, the PID,
        // ramps): a commanded step larger than one sample's worth is cut.
        let step = drive_v - self.drive_v;
        let drive_v = if !drive_v.is_finite() {
            // Never pass a non-number to the amplifier: hold.
            self.slew_limited_samples += 1;
            self.drive_v
        } else if step.abs() > self.max_step_v {
            self.slew_limited_samples += 1;
            self.drive_v + self.max_step_v.copysign(step)
        } else {
            drive_v
        };
        let reading = self.scanner.step(drive_v, y_um);
        self.drive_v = drive_v;
        self.y_um = y_um;
        self.reading_um = reading.sensor_um.unwrap_or(f64::NAN);
        self.telemetry_count += 1;
        if self.telemetry_count >= self.telemetry_every {
            self.telemetry_count = 0;
            let t = &mut self.telemetry;
            t.device_time_s.push(self.scanner.time_s());
            t.reference_um.push(reference_um);
            t.measured_um.push(self.reading_um);
            t.drive_v.push(drive_v);
        }
        self.progress.0 += 1;
        self.block_left -= 1;
        if self.block_left == 0 {
            self.end_block()?;
        }
        Ok(reading)
    }

    fn end_block(&mut self) -> Result<(), Stop> {
        self.block_left = self.config.block_samples.max(1);
        if self.config.clock == ClockKind::Realtime {
            let (wall0, dev0) = self.pace_origin;
            let due = wall0 + Duration::from_secs_f64((self.scanner.time_s() - dev0).max(0.0));
            let now = Instant::now();
            if now < due {
                std::thread::sleep(due - now);
            } else {
                self.max_lateness_s = self.max_lateness_s.max((now - due).as_secs_f64());
            }
            self.idle_mark = Instant::now();
        }
        self.flush_telemetry();
        while let Ok(command) = self.commands.try_recv() {
            self.handle_busy(command);
        }
        let (done, total) = self.progress;
        if total > 0 {
            let fraction = (done as f64 / total as f64).min(1.0);
            if fraction - self.progress_published >= 0.01 {
                self.progress_published = fraction;
                if let Some(job) = &mut self.job {
                    job.progress = fraction;
                }
                self.remember_job();
                self.publish(EventKind::JobProgress, None);
            }
        }
        if self.shutdown.is_cancelled() {
            return Err(Stop::Shutdown);
        }
        if self.cancel {
            return Err(Stop::Cancelled);
        }
        Ok(())
    }

    /// Sends the telemetry collected since the last batch, if any.
    fn flush_telemetry(&mut self) {
        if !self.telemetry.drive_v.is_empty() {
            let batch = std::mem::take(&mut self.telemetry);
            let _ = self.publisher.telemetry.send(Arc::new(batch));
        }
    }

    /// Ramps the x drive to `target_v` at the park slew rate and y to `target_y_um` at
    /// [`Y_SLEW_UM_PER_S`], together, sensor as it is. `interruptible`: whether
    /// cancellation may stop it (parking is not).
    pub(super) fn ramp_to(
        &mut self,
        target_v: f64,
        target_y_um: f64,
        interruptible: bool,
    ) -> Result<(), Stop> {
        let dt = 1.0 / self.info.sample_rate_hz;
        let (x0, y0) = (self.drive_v, self.y_um);
        let x_steps = (target_v - x0).abs() / (self.config.park_slew_v_per_s * dt);
        let y_steps = (target_y_um - y0).abs() / (Y_SLEW_UM_PER_S * dt);
        let steps = x_steps.max(y_steps).ceil() as usize;
        for k in 1..=steps {
            let f = k as f64 / steps as f64;
            match self.sample(
                x0 + (target_v - x0) * f,
                f64::NAN,
                y0 + (target_y_um - y0) * f,
            ) {
                Ok(_) => {}
                Err(stop) if interruptible => return Err(stop),
                Err(_) => {}
            }
        }
        Ok(())
    }

    /// Largest drive change of one sample, V.
    pub(super) fn max_step_v(&self) -> f64 {
        self.max_step_v
    }

    /// The fit basis for `half` samples, computed once per length.
    pub(super) fn basis(&mut self, half: usize) -> &FitBasis {
        if self.basis.as_ref().is_none_or(|b| b.samples() != half) {
            self.basis = Some(FitBasis::new(half));
        }
        self.basis.as_ref().expect("just set")
    }
}

/// The text of a panic payload.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into())
}
