//! The device thread: the command loop, what it does between blocks, how a job starts
//! and ends (and how a stopped job parks and faults), supervision after a panic.
//!
//! The parts it runs: [`Io`] (the scanner, slew limit, telemetry, block counting),
//! [`Publisher`] (status, events, the shared records), and the jobs (`prescan.rs`,
//! `frame.rs`, `job.rs`) as functions over the [`Device`].

use std::num::NonZeroUsize;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::time::{Duration, Instant, SystemTime};

use tokio::sync::{broadcast, oneshot, watch};
use tokio_util::sync::CancellationToken;

use super::io::Io;
use super::phase::{Phase, PhaseKind, PhaseTrigger};
use super::publish::{FrameInProgress, Publisher, Shared};
use super::scanner::{Reading, ScannerError, StreamMode};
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
use postfit_core::control::PidSchedule;
use postfit_core::control::stability::{self, LoopPlant};
use postfit_core::postfit::FitBasis;
use postfit_core::scan::{DriveMode, Limits, ScanSettings, ScanSettingsPatch};

/// Speed of every y move that is not a line step, µm/s.
pub const Y_SLEW_UM_PER_S: f64 = 100.0;

/// How many failed blocks a park tolerates before it gives up (a lost device stops it
/// at once).
const PARK_FAILURES: usize = 3;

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

/// A request to the device thread; each carries a oneshot for the answer.
#[derive(Debug)]
pub enum Command {
    /// Start a prescan job.
    StartPrescan(oneshot::Sender<Result<JobInfo, DeviceError>>),
    /// Start a frame job in the settings' drive mode.
    StartFrame(oneshot::Sender<Result<JobInfo, DeviceError>>),
    /// Start a frame job in this drive mode (StartFrame's per-frame override).
    StartFrameIn(DriveMode, oneshot::Sender<Result<JobInfo, DeviceError>>),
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
    /// Simulator: inject (or clear) a fault now, or arm it for when a job enters a
    /// phase; answers the fault in force.
    InjectFault {
        /// The fault.
        fault: SimFault,
        /// When: `None` now.
        at: Option<PhaseTrigger>,
        /// The answer.
        reply: oneshot::Sender<Result<SimFault, DeviceError>>,
    },
    /// Simulator: switch drift; answers whether it acts.
    SetDrift(bool, oneshot::Sender<Result<bool, DeviceError>>),
    /// Simulator on the virtual clock: let time pass; answers device time, s.
    AdvanceClock(f64, oneshot::Sender<Result<f64, DeviceError>>),
    /// Clear a WARNING or ERROR fault.
    ClearFault(oneshot::Sender<Result<(), DeviceError>>),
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
    /// The heartbeat's age past which the thread is taken as stuck.
    call_deadline: Duration,
    /// What previews need, fixed at start: the scan bounds, the prescan schedule,
    /// the tracking check's setting, the sample rate.
    preview: PreviewBasis,
}

/// What [`DeviceHandle::preview_settings`] needs beside the status, fixed at start.
#[derive(Debug, Clone)]
struct PreviewBasis {
    limits: Limits,
    schedule: PidSchedule,
    max_tracking_error_pct: f64,
    sample_rate_hz: f64,
}

impl DeviceHandle {
    /// Why the device thread is taken as stuck, when its heartbeat is older than
    /// `device.call_deadline_s` and it has not ended.
    pub fn stalled(&self) -> Option<String> {
        let age = self.heartbeat_age();
        (age > self.call_deadline && !self.shared.stopped.is_cancelled()).then(|| {
            format!(
                "the device thread has not answered for {:.1} s (device.call_deadline_s = {}): it is stuck, most likely in a call to the scanner backend, and the scanner may not be parked; make the hardware safe, then restart postfitd",
                age.as_secs_f64(),
                self.call_deadline.as_secs_f64()
            )
        })
    }

    /// Sends a command built around a fresh oneshot and awaits the answer.
    ///
    /// # Errors
    /// [`DeviceError::Unavailable`] when the thread is gone or its queue is full;
    /// otherwise the device's answer.
    pub async fn request<T>(
        &self,
        make: impl FnOnce(oneshot::Sender<Result<T, DeviceError>>) -> Command,
    ) -> Result<T, DeviceError> {
        if let Some(why) = self.stalled() {
            return Err(DeviceError::Stalled(why));
        }
        let (tx, rx) = oneshot::channel();
        match self.commands.try_send(make(tx)) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                return Err(DeviceError::Unavailable);
            }
        }
        // Answered between two blocks when the thread is alive; a thread that sticks
        // meanwhile is said so once past its deadline, not waited for without end.
        let mut rx = rx;
        loop {
            match tokio::time::timeout(self.call_deadline, &mut rx).await {
                Ok(answer) => return answer.map_err(|_| DeviceError::Unavailable)?,
                Err(_) => {
                    if let Some(why) = self.stalled() {
                        return Err(DeviceError::Stalled(why));
                    }
                }
            }
        }
    }

    /// Time since the device thread last showed it was alive (between blocks, while it
    /// waits for a command or a save): a few ms when healthy, growing without bound
    /// when it is stuck or gone.
    pub fn heartbeat_age(&self) -> Duration {
        self.shared.heartbeat.age()
    }

    /// Resolves once the device thread has ended: its last job ended, the scanner
    /// parked and its last status and events published.
    pub fn stopped(&self) -> tokio_util::sync::WaitForCancellationFutureOwned {
        self.shared.stopped.clone().cancelled_owned()
    }

    /// The latest status; while the thread is stuck ([`DeviceHandle::stalled`]), in
    /// FAULT with a CRITICAL fault that says so (the thread cannot publish it).
    pub fn status(&self) -> Arc<StatusSnapshot> {
        let status = self.status.borrow().clone();
        match self.stalled() {
            Some(why) => Arc::new(stalled_status(&status, why)),
            None => status,
        }
    }

    /// Tells every status reader that the thread is stuck: a FAULT event with
    /// [`DeviceHandle::status`]'s snapshot. For the daemon's watcher, once a stall
    /// begins.
    pub fn publish_stall(&self) {
        if self.stalled().is_some() {
            let _ = self.events.send(DeviceEvent {
                kind: EventKind::Fault,
                status: self.status(),
                frame_id: None,
            });
        }
    }

    /// The deadline past which the thread is taken as stuck.
    pub fn call_deadline(&self) -> Duration {
        self.call_deadline
    }

    /// PreviewScanSettings: the settings a patch of those in force would give,
    /// validated as UpdateScanSettings validates them, and what the daemon expects of
    /// them. Made here, from the status and what was fixed at start, without a
    /// command to the device thread: any number of readers may ask, and none delays
    /// the scanner's commands.
    ///
    /// # Errors
    /// [`DeviceError::Setting`] for a field UpdateScanSettings would refuse.
    pub fn preview_settings(
        &self,
        patch: &ScanSettingsPatch,
    ) -> Result<super::preview::SettingsPreview, DeviceError> {
        let status = self.status();
        let next = patch.apply(&status.settings);
        next.validate(&self.preview.limits)?;
        let refits = super::job::refit_needed(status.fit.as_ref(), &next, status.device_time_s);
        Ok(super::preview::preview(
            &next,
            &self.preview.schedule,
            self.preview.sample_rate_hz,
            self.preview.max_tracking_error_pct,
            self.last_noise_estimate(),
            refits,
        ))
    }

    /// The sensor's noise as the newest prescan that estimated it said.
    fn last_noise_estimate(&self) -> Option<super::preview::NoiseEstimate> {
        let prescans = self
            .shared
            .prescans
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        prescans.iter().rev().find_map(|p| {
            let sigma_um = p.sensor_noise_um.filter(|s| s.is_finite() && *s > 0.0)?;
            Some(super::preview::NoiseEstimate {
                sigma_um,
                prescan_id: p.id.clone(),
            })
        })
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

/// What a scan may be on this backend under this configuration: the bounds
/// `ScanSettings::validate` checks (at start, in previews and in every update).
fn scan_limits(info: &DeviceInfo, config: &DeviceConfig) -> Limits {
    Limits::new(
        info.sample_rate_hz,
        info.stroke_um,
        info.y_stroke_um,
        info.resonance_hz,
        config.max_frame_bytes,
        config.max_message_bytes,
    )
}

/// `status` with the stall said: FAULT, a CRITICAL fault naming why.
fn stalled_status(status: &StatusSnapshot, why: String) -> StatusSnapshot {
    StatusSnapshot {
        state: ScannerState::Fault,
        fault: Some(super::Fault {
            severity: Severity::Critical,
            reason: why,
            at_device_s: status.device_time_s,
            job_id: status.job.as_ref().map(|j| j.id.clone()),
        }),
        ..status.clone()
    }
}

/// Why the device thread could not start.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    /// The OS could not start the thread.
    #[error("cannot start the device thread: {0}")]
    Io(#[from] std::io::Error),
    /// The prescan PID would not close a stable loop on this scanner.
    #[error("device.prescan_pid: {0}")]
    UnstablePid(stability::StabilityError),
    /// The backend's DeviceInfo cannot be used.
    #[error(transparent)]
    DeviceInfo(#[from] super::scanner::InvalidDeviceInfo),
    /// The backend could not be opened.
    #[error("the scanner backend could not be opened: {0}")]
    Open(ScannerError),
    /// The configuration asks what this backend cannot do.
    #[error("{key}: {message}")]
    Unsupported {
        /// The key.
        key: &'static str,
        /// What the backend cannot do.
        message: String,
    },
}

/// What the stability check needs, from what the scanner reports; `None` when it does
/// not report its dynamics.
pub fn loop_plant(info: &DeviceInfo) -> Option<LoopPlant> {
    let known = [
        info.sample_rate_hz,
        info.resonance_hz,
        info.damping,
        info.gain_um_per_v,
        info.sensor_bandwidth_hz,
    ]
    .iter()
    .all(|v| v.is_finite() && *v > 0.0);
    known.then_some(LoopPlant {
        sample_rate_hz: info.sample_rate_hz,
        resonance_hz: info.resonance_hz,
        damping: info.damping,
        gain_um_per_v: info.gain_um_per_v,
        sensor_bandwidth_hz: info.sensor_bandwidth_hz,
    })
}

/// Checks what the configuration asks of the scanner it runs: the prescan PID's
/// stability on the scanner's reported dynamics, the virtual clock only on a
/// simulator.
fn check_config(
    config: &DeviceConfig,
    info: &DeviceInfo,
    simulator: bool,
) -> Result<(), SpawnError> {
    // What the configuration can check only against the simulator's figures, done
    // again against what this backend reports: the rest drive within its drive
    // range, and the scan within its strokes, rate and bounds.
    if !(config.rest_v.is_finite()
        && (info.drive_min_v..=info.drive_max_v).contains(&config.rest_v))
    {
        return Err(SpawnError::Unsupported {
            key: "device.rest_v",
            message: format!(
                "= {} V is outside the {} backend's drive range {}..{} V",
                config.rest_v, info.kind, info.drive_min_v, info.drive_max_v
            ),
        });
    }
    let limits = scan_limits(info, config);
    if let Err(e) = config.settings.validate(&limits) {
        return Err(SpawnError::Unsupported {
            key: "scan",
            message: format!("on the {} backend: {e}", info.kind),
        });
    }
    if config.clock == ClockKind::Virtual && !simulator {
        return Err(SpawnError::Unsupported {
            key: "device.clock",
            message: format!(
                "\"virtual\" needs the simulator; the {} backend runs on its own clock",
                info.kind
            ),
        });
    }
    match loop_plant(info) {
        Some(plant) => {
            for gains in config.prescan_pid.all() {
                let radius = stability::check_pid(&gains, &plant, stability::DEFAULT_MARGIN)
                    .map_err(SpawnError::UnstablePid)?;
                tracing::info!(
                    spectral_radius = radius,
                    ki_v_per_um_s = gains.ki_v_per_um_s,
                    "the prescan PID closes a stable loop on this scanner"
                );
            }
        }
        None => tracing::warn!(
            kind = %info.kind,
            "the scanner does not report its resonance, damping, gain and sensor bandwidth: the prescan PID's stability is not checked"
        ),
    }
    if !info.closed_loop && !info.tracking {
        tracing::warn!(kind = %info.kind, "the scanner can neither turn a sample around nor run a loop itself: prescans and closed-loop frames will be refused");
    }
    Ok(())
}

/// Starts the device thread on `scanner`, and the frame writer on `store` (after
/// indexing the frames in it). It runs until `shutdown` is cancelled (or every
/// handle is dropped), then cancels any job, parks the scanner and returns.
///
/// # Errors
/// The prescan PID is not stable on the scanner, the configuration asks what the
/// backend cannot do, `frames/` cannot be listed, or the OS cannot start a thread.
pub fn spawn(
    mut scanner: Box<dyn Scanner>,
    mut config: DeviceConfig,
    store: Arc<FrameStore>,
    shutdown: CancellationToken,
) -> Result<(DeviceHandle, DeviceThread), SpawnError> {
    // The backend's own account, checked before anything relies on it (a sample rate
    // of 0 would make every duration infinite; block bounds out of order would panic).
    let info = scanner.info();
    info.validate()?;
    scanner.open().map_err(SpawnError::Open)?;
    let index = Arc::new(FrameIndex::scan(&store).map_err(std::io::Error::other)?);
    let (writer, writer_thread) = crate::acquisition::writer::spawn(store.clone(), index.clone())?;
    let (tx, rx) = std::sync::mpsc::sync_channel(256);
    let simulator = match scanner.simulator() {
        Some(sim) => {
            sim.set_clock(config.clock, config.block_samples);
            true
        }
        None => false,
    };
    check_config(&config, &info, simulator || scanner.virtual_clock())?;
    let initial = Arc::new(StatusSnapshot {
        state: ScannerState::Idle,
        job: None,
        fit: config.fit.clone(),
        device: info.clone(),
        clock: config.clock,
        fault: None,
        device_time_s: scanner.sample_clock() as f64 / info.sample_rate_hz,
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
    {
        let restored = std::mem::take(&mut config.prescans);
        let skip = restored.len().saturating_sub(config.prescans_kept.get());
        let mut prescans = shared.prescans.lock().unwrap_or_else(|e| e.into_inner());
        prescans.extend(restored.into_iter().skip(skip).map(Arc::new));
    }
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
        call_deadline: config.call_deadline,
        preview: PreviewBasis {
            limits: scan_limits(&info, &config),
            schedule: config.prescan_pid.clone(),
            max_tracking_error_pct: config.faults.max_tracking_error_pct,
            sample_rate_hz: info.sample_rate_hz,
        },
    };
    let publisher = Publisher {
        status: status_tx,
        events,
        telemetry,
        lines,
        shared,
        history: config.history,
        prescans_kept: config.prescans_kept,
    };
    let io = Io::new(
        scanner,
        info,
        config.rest_v,
        config.max_slew_v_per_s,
        config.telemetry_rate_hz,
        config.block_samples,
    );
    let device = Device::new(io, config, writer, rx, shutdown, publisher);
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

/// The number of prescan id `id` if it was made in the session of boot stamp `boot`
/// (`prescan-<boot>-<number>`).
fn prescan_number(id: &str, boot: &str) -> Option<u64> {
    id.strip_prefix("prescan-")?
        .strip_prefix(boot)?
        .strip_prefix('-')?
        .parse()
        .ok()
}

/// What a streamed pass writes and what it does with the readings.
pub(super) trait Pass {
    /// Sample `k` of the pass: `(drive_v, reference_um, y_um)` (the drive is not read
    /// in a tracking stream). Called in order, up to the backend's queue ahead of the
    /// readings.
    fn sample(&mut self, k: usize) -> (f64, f64, f64);
    /// Where the block that holds sample `k` should end, if the pass has a say (a
    /// line's end): the first sample of the next block. A block is cut there only
    /// when what comes before is at least the backend's least block.
    fn block_end(&self, k: usize) -> usize {
        let _ = k;
        usize::MAX
    }
    /// The reading of sample `k`, in order; an error stops the pass.
    ///
    /// # Errors
    /// Whatever the pass finds wrong in it.
    fn reading(&mut self, device: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop>;
}

/// A pass of two closures: the samples, and what sees each reading.
pub(super) struct Closures<S, E>(pub S, pub E);

impl<S, E> Pass for Closures<S, E>
where
    S: FnMut(usize) -> (f64, f64, f64),
    E: FnMut(usize, &Reading),
{
    #[inline]
    fn sample(&mut self, k: usize) -> (f64, f64, f64) {
        (self.0)(k)
    }

    #[inline]
    fn reading(&mut self, _: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop> {
        (self.1)(k, reading);
        Ok(())
    }
}

/// A pass whose every reading must be a number (a closed loop's).
struct Sighted<'a, P> {
    /// The pass.
    pass: &'a mut P,
    /// What the fault names.
    during: &'a str,
}

impl<P: Pass> Pass for Sighted<'_, P> {
    #[inline]
    fn sample(&mut self, k: usize) -> (f64, f64, f64) {
        self.pass.sample(k)
    }

    fn block_end(&self, k: usize) -> usize {
        self.pass.block_end(k)
    }

    #[inline]
    fn reading(&mut self, device: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop> {
        if !reading.sensor_um.is_some_and(f64::is_finite) {
            return Err(Stop::Fault(dropout(self.during)));
        }
        self.pass.reading(device, k, reading)
    }
}

/// What a fault for a missing reading says.
pub(super) fn dropout(during: &str) -> String {
    format!("the displacement sensor gave no reading {during} (dropout); check the sensor")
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
    pub io: Io,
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
    /// The fit basis, cached per half-line length.
    pub basis: Option<FitBasis>,
    /// Cancellation requested for the running job.
    cancel: bool,
    /// Frames completed since start.
    pub frames_completed: u64,
    /// Progress: samples planned for the running job ([`Io::samples_done`] counts).
    pub progress_total: usize,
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
    /// A simulator fault armed for a job phase.
    armed: Option<(SimFault, PhaseTrigger)>,
    /// What the last refinement learned, for the next frame of the same line.
    pub learned: Option<super::prescan::Learned>,
    /// What the running prescan has made so far, kept as its record if it fails.
    pub prescan_draft: super::prescan::Draft,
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
        let prescan_counter = publisher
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
            basis: None,
            cancel: false,
            frames_completed: 0,
            progress_total: 0,
            progress_published: -1.0,
            counters: (0, prescan_counter),
            learned: None,
            prescan_draft: Default::default(),
            boot,
            idle_mark: Instant::now(),
            limits,
            armed: None,
            info,
            config,
        }
    }

    /// The command loop: idle until a command, run jobs, park at the end; returns the
    /// final drive.
    fn run(mut self) -> f64 {
        tracing::info!(kind = %self.info.kind, sample_rate_hz = self.info.sample_rate_hz, clock = ?self.config.clock, "device thread started");
        // However the thread ends, its readers learn that nothing more will come.
        let _stopped = self.publisher.shared.stopped.clone().drop_guard();
        let served = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.serve()));
        if let Err(panic) = served {
            self.after_panic(&panic_message(panic.as_ref()));
            return self.io.drive_v;
        }
        self.park_at_exit();
        if let Err(e) = self.io.scanner().close() {
            tracing::error!(error = %e, "the scanner backend did not close cleanly");
        }
        tracing::info!(
            drive_v = self.io.drive_v,
            "device thread stopped, scanner parked"
        );
        self.io.drive_v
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
            at_device_s: self.io.time_s(),
            job_id: self.job.as_ref().map(|j| j.id.clone()),
        });
        if let Some(job) = &mut self.job {
            job.state = JobState::Failed;
            job.frame_id = None;
            job.error = Some(reason);
            job.ended_device_s = Some(self.io.time_s());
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
            let _ = self.io.set_sensor(false);
            self.park()
        }));
        match parked {
            Ok(Ok(())) => tracing::warn!(drive_v = self.io.drive_v, "parked after the panic"),
            Ok(Err(e)) => tracing::error!(
                error = %e,
                drive_v = self.io.drive_v,
                "could not park after the panic: the drive is left where it was"
            ),
            Err(_) => {
                tracing::error!(
                    drive_v = self.io.drive_v,
                    "could not park after the panic: the drive is left where it was"
                )
            }
        }
        self.publish(EventKind::StateChanged, None);
    }

    /// Serves commands until shutdown or until every handle is gone.
    fn serve(&mut self) {
        if let Err(e) = self.io.set_sensor(false) {
            self.hardware_fault_idle(&e);
        }
        loop {
            if self.shutdown.is_cancelled() {
                break;
            }
            self.publisher.shared.heartbeat.beat();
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
    /// drive while it passes; drift goes on), and the scope gets a live reading of
    /// the drive (and of the sensor, were it on) at a low rate.
    fn account_idle(&mut self) {
        let now = Instant::now();
        if self.config.clock == ClockKind::Realtime {
            let elapsed = now.duration_since(self.idle_mark).as_secs_f64();
            match self.io.idle(elapsed) {
                Ok(()) => {
                    if self.io.idle_telemetry() {
                        self.flush_telemetry();
                    }
                }
                Err(e) => self.hardware_fault_idle(&e),
            }
            self.publish_quiet();
        }
        self.idle_mark = now;
    }

    /// A backend error while no job runs: a fault of its severity, once.
    fn hardware_fault_idle(&mut self, e: &ScannerError) {
        let reason = format!("the scanner failed while idle: {e}");
        if self.fault.as_ref().is_some_and(|f| f.reason == reason) {
            return;
        }
        self.raise_fault(e.severity(), reason);
        self.state = ScannerState::Fault;
        self.publish(EventKind::Fault, None);
    }

    fn park_at_exit(&mut self) {
        // Ramp to rest; commands are no longer served, and shutdown does not stop it.
        self.state = ScannerState::Parking;
        self.publish(EventKind::StateChanged, None);
        if let Err(reason) = self.verified_park() {
            tracing::error!(%reason, drive_v = self.io.drive_v, "could not park at exit");
        }
        self.state = if self.fault.is_some() {
            ScannerState::Fault
        } else {
            ScannerState::Idle
        };
        self.publish(EventKind::StateChanged, None);
    }

    /// Answers a command while no job runs; starts jobs.
    fn handle_idle(&mut self, command: Command) {
        match command {
            Command::StartPrescan(reply) => self.start_job(JobKind::Prescan, None, reply),
            Command::StartFrame(reply) => self.start_job(JobKind::Frame, None, reply),
            Command::StartFrameIn(mode, reply) => self.start_job(JobKind::Frame, Some(mode), reply),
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
            Command::InjectFault { fault, at, reply } => {
                let _ = reply.send(self.inject_fault(fault, at));
            }
            Command::SetDrift(on, reply) => {
                let _ = reply.send(self.set_drift(on));
            }
            Command::AdvanceClock(seconds, reply) => {
                let _ = reply.send(self.advance_clock(seconds));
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
            Command::StartPrescan(reply)
            | Command::StartFrame(reply)
            | Command::StartFrameIn(_, reply) => {
                let refusal = match &self.saving {
                    Some(frame_id) => DeviceError::Saving {
                        job_id: self.job.as_ref().map(|j| j.id.clone()).unwrap_or_default(),
                        frame_id: frame_id.clone(),
                    },
                    None => busy(),
                };
                let _ = reply.send(Err(refusal));
            }
            Command::CancelJob(id, reply) => match &self.job {
                Some(job) if job.id == id && self.saving.is_some() => {
                    // The frame is acquired in full: it is kept, not thrown away.
                    tracing::info!("cancel of a job that is saving its frame: the save goes on");
                    let _ = reply.send(Ok(job.clone()));
                }
                Some(job) if job.id == id => {
                    self.cancel = true;
                    let mut info = job.clone();
                    info.phase = Phase::Cancelling;
                    let _ = reply.send(Ok(info));
                }
                _ => {
                    let _ = reply.send(self.finished_job(&id));
                }
            },
            Command::SetFit { reply, .. } => {
                let _ = reply.send(Err(busy()));
            }
            Command::UpdateSettings(_, reply) => {
                let _ = reply.send(Err(busy()));
            }
            Command::InjectFault { fault, at, reply } => {
                let _ = reply.send(self.inject_fault(fault, at));
            }
            Command::SetDrift(on, reply) => {
                let _ = reply.send(self.set_drift(on));
            }
            Command::AdvanceClock(_, reply) => {
                let _ = reply.send(Err(if self.config.clock != ClockKind::Virtual {
                    DeviceError::NotVirtualClock
                } else {
                    busy()
                }));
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
            at_device_s: self.io.time_s(),
            job_id,
        });
    }

    /// Fires a simulator fault armed for `phase`, as a job enters it.
    fn strike_armed(&mut self, phase: Phase) {
        if self.armed.as_ref().is_some_and(|(_, at)| at.matches(phase)) {
            let Some((fault, _)) = self.armed.take() else {
                return;
            };
            if let Some(sim) = self.io.scanner().simulator() {
                tracing::warn!(?fault, %phase, "armed simulator fault strikes");
                sim.inject_fault(fault);
            }
        }
    }

    /// Fires a fault armed for the `index`-th (1-based) of `of` counted steps of
    /// `kind` that the phase does not show (`prescan i`: a prescan's line).
    pub(super) fn strike_armed_counted(&mut self, kind: PhaseKind, index: u32, of: u32) {
        if self
            .armed
            .as_ref()
            .is_some_and(|(_, at)| at.matches_counted(kind, index, of))
        {
            let Some((fault, at)) = self.armed.take() else {
                return;
            };
            if let Some(sim) = self.io.scanner().simulator() {
                tracing::warn!(?fault, %at, "armed simulator fault strikes");
                sim.inject_fault(fault);
            }
        }
    }

    fn finished_job(&self, id: &str) -> Result<JobInfo, DeviceError> {
        self.publisher
            .job(id)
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

    /// `NotSimulator` unless the scanner is one.
    fn simulator_only(&mut self) -> Result<(), DeviceError> {
        self.io
            .scanner()
            .simulator()
            .map(|_| ())
            .ok_or(DeviceError::NotSimulator)
    }

    /// InjectFault: now (`at` is `None`), or armed for a phase.
    fn inject_fault(
        &mut self,
        fault: SimFault,
        at: Option<PhaseTrigger>,
    ) -> Result<SimFault, DeviceError> {
        let sim = self
            .io
            .scanner()
            .simulator()
            .ok_or(DeviceError::NotSimulator)?;
        match at {
            None => {
                sim.inject_fault(fault);
                tracing::warn!(?fault, "simulator fault injected");
                let now = sim.fault();
                self.armed = None;
                Ok(now)
            }
            Some(at) => {
                tracing::warn!(?fault, %at, "simulator fault armed");
                let now = sim.fault();
                self.armed = Some((fault, at));
                Ok(now)
            }
        }
    }

    /// SetDrift.
    fn set_drift(&mut self, on: bool) -> Result<bool, DeviceError> {
        let sim = self
            .io
            .scanner()
            .simulator()
            .ok_or(DeviceError::NotSimulator)?;
        sim.set_drift(on);
        Ok(sim.drift_enabled())
    }

    /// AdvanceClock, while idle on the virtual clock.
    fn advance_clock(&mut self, seconds: f64) -> Result<f64, DeviceError> {
        if self.config.clock != ClockKind::Virtual {
            return Err(DeviceError::NotVirtualClock);
        }
        if !(seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0) {
            return Err(DeviceError::Argument {
                field: "seconds",
                message: format!("{seconds} is not in (0, 86400]"),
            });
        }
        self.simulator_only()?;
        if let Err(e) = self.io.idle(seconds) {
            self.hardware_fault_idle(&e);
        }
        self.publish_quiet();
        Ok(self.io.time_s())
    }

    /// Why a job of `kind` may not start now, if it may not.
    fn refuse_job(&self, kind: JobKind, mode: DriveMode) -> Option<DeviceError> {
        if let Some(fault) = &self.fault {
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
                .fit
                .as_ref()
                .is_some_and(|f| f.settings.same_line_as(&self.settings))
        {
            return Some(if self.fit.as_ref().is_some_and(|f| f.locked) {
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
        let mode = mode.unwrap_or(self.settings.drive_mode);
        if let Some(refused) = self.refuse_job(kind, mode) {
            let _ = reply.send(Err(refused));
            return;
        }
        self.counters.0 += 1;
        let info = JobInfo {
            id: format!("job-{}-{:04}", self.boot, self.counters.0),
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
        self.job = Some(info.clone());
        self.remember_job();
        let _ = reply.send(Ok(info.clone()));
        let span = tracing::info_span!("job", id = %info.id, kind = ?kind);
        let _entered = span.enter();
        tracing::info!("job started");
        // A fault armed now is for this job: if the job never enters its phase, its
        // end says so.
        let armed_for = self.armed.map(|(fault, at)| {
            let lines = (kind == JobKind::Frame).then_some(self.settings.lines);
            (
                fault,
                at,
                at.unreachable_in(
                    lines,
                    self.settings.refine().iterations as u32,
                    self.settings.prescan_cycles,
                ),
            )
        });
        self.strike_armed(Phase::Starting);
        self.cancel = false;
        self.io.samples_done = 0;
        self.progress_total = 0;
        self.progress_published = -1.0;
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
            self.state = ScannerState::Parking;
            self.set_phase_quiet(Phase::Parking);
            self.publish(EventKind::StateChanged, None);
            self.verified_park().err()
        } else {
            None
        };
        match &result {
            Err(Stop::Fault(reason)) => {
                self.raise_fault(Severity::Error, reason.clone());
                self.state = ScannerState::Fault;
            }
            Err(Stop::Hardware(e)) => {
                let reason = error.clone().unwrap_or_else(|| e.to_string());
                self.raise_fault(e.severity(), reason);
                self.state = ScannerState::Fault;
            }
            _ => {
                // A fault stays until a successful prescan clears it.
                self.state = if self.fault.is_some() {
                    ScannerState::Fault
                } else {
                    ScannerState::Idle
                };
            }
        }
        if let Some(reason) = unparked {
            // After the job's own fault, which says what went wrong first.
            match &mut self.fault {
                Some(fault) if fault.severity >= Severity::Error => {
                    fault.reason = format!("{}; then: {reason}", fault.reason);
                    tracing::error!(%reason, "the park could not be verified");
                }
                _ => self.raise_fault(Severity::Error, reason),
            }
            self.state = ScannerState::Fault;
        }
        // A fault armed for this job that it never fired: disarmed, and said.
        if let Some((fault, at, why)) = armed_for
            && self.armed.is_some_and(|(f, a)| f == fault && a == at)
        {
            self.armed = None;
            let why = why.unwrap_or_else(|| "the job never entered that phase".into());
            self.raise_fault(
                Severity::Warning,
                format!("the simulator fault {fault:?} armed for `{at}` did not fire ({why}); it is disarmed"),
            );
            if self.state == ScannerState::Idle {
                self.state = ScannerState::Fault;
            }
        }
        if let Some(job) = &mut self.job {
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
        if self.fault.is_some() && self.state == ScannerState::Fault {
            self.publish(EventKind::Fault, None);
        }
        // The event carries the ended job; the latest status is already without it,
        // so a client that saw JobEnded and asks GetStatus finds the scanner free.
        let ended = self.snapshot();
        self.job = None;
        self.publisher.publish_job_end(ended, self.snapshot());
        if let Err(e) = self.io.set_sensor(false) {
            tracing::error!(error = %e, "could not switch the sensor off");
        }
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
    ) -> (SaveOutcome, Option<Stop>) {
        self.saving = Some(frame_id.to_owned());
        // What stopped the held drive on the real-time clock (a scanner error, a
        // shutdown): kept for the job's end, and from then on the save is waited for
        // as on the virtual clock, the scanner no longer driven (a failed backend is
        // not called again; a shutdown parks after the save).
        let mut stopped: Option<Stop> = None;
        // The lateness the save adds: wall time running ahead of device time, counted
        // from the end of the first held block. The scanner paces each block to its own
        // sample clock, so at a block's end the two agree; mid-block (where the save
        // begins) the simulator may be up to a block ahead, which is not lateness. The
        // scanner's own worst figure since start stays in `Io::max_lateness_s`.
        let mut origin: Option<(Instant, f64)> = None;
        let mut worst_s = 0.0_f64;
        let outcome = loop {
            if let Some(outcome) = pending.try_outcome() {
                break outcome;
            }
            match self.config.clock {
                ClockKind::Realtime if stopped.is_none() => {
                    // One block of the held drive. A cancel is not taken while
                    // saving; a shutdown or a backend error stops the drive here (the
                    // save is waited for regardless), and the job ends with it.
                    let (drive_v, y_um) = (self.io.drive_v, self.io.y_um);
                    let n = self.io.block_samples();
                    if let Err(stop) = self.open_loop(n, |_| (drive_v, f64::NAN, y_um), |_, _| {}) {
                        if let Stop::Hardware(e) = &stop {
                            tracing::error!(frame = %frame_id, error = %e, "the scanner failed while the frame was being saved; the save goes on, the job fails");
                        }
                        stopped = Some(stop);
                        continue;
                    }
                    let (wall0, device0) =
                        *origin.get_or_insert_with(|| (Instant::now(), self.io.time_s()));
                    let late_s = wall0.elapsed().as_secs_f64() - (self.io.time_s() - device0);
                    worst_s = worst_s.max(late_s);
                }
                _ => {
                    self.publisher.shared.heartbeat.beat();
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
        self.last_save_max_lateness_s = worst_s;
        (outcome, stopped)
    }

    /// Stores the running job's record where handlers find it.
    pub(super) fn remember_job(&self) {
        if let Some(job) = &self.job {
            self.publisher.remember_job(job);
        }
    }

    /// A new prescan id.
    pub(super) fn next_prescan_id(&mut self) -> String {
        self.counters.1 += 1;
        format!("prescan-{}-{:04}", self.boot, self.counters.1)
    }

    /// Saves `record` where GetPrescan finds it: in memory and, through the writer,
    /// in `data_dir/prescans/` (the oldest beyond `storage.prescans_kept` dropped).
    pub(super) fn remember_prescan(&mut self, record: PrescanRecord) {
        match serde_json::to_value(&record) {
            Ok(value) => self
                .writer
                .save_prescan(&record.id, value, self.config.prescans_kept),
            Err(e) => {
                tracing::error!(error = %e, prescan_id = %record.id, "could not serialise the prescan")
            }
        }
        self.publisher.remember_prescan(record);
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
            device_time_s: self.io.time_s(),
            max_lateness_s: self.io.max_lateness_s(),
            last_save_max_lateness_s: self.last_save_max_lateness_s,
            frames_completed: self.frames_completed,
            slew_limited_samples: self.io.slew_limited_samples,
            settings: self.settings.clone(),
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
        if let Some(job) = &mut self.job {
            job.phase = phase;
        }
    }

    /// Changes the scanner's state and publishes it.
    pub(super) fn set_state(&mut self, state: ScannerState) {
        if self.state != state {
            self.state = state;
            self.publish(EventKind::StateChanged, None);
        }
    }

    /// Switches the sensor for a job.
    pub(super) fn sensor(&mut self, on: bool) -> Result<(), Stop> {
        self.io.set_sensor(on).map_err(Stop::Hardware)
    }

    /// One closed-loop sample: `drive_v` on x, `y_um` on y; `reference_um` is for
    /// telemetry. At the end of a block: commands, progress, cancellation.
    #[inline]
    pub(super) fn sample(
        &mut self,
        drive_v: f64,
        reference_um: f64,
        y_um: f64,
    ) -> Result<Reading, Stop> {
        let reading = self
            .io
            .step(drive_v, reference_um, y_um)
            .map_err(Stop::Hardware)?;
        if self.io.block_due() {
            self.end_block()?;
        }
        Ok(reading)
    }

    /// `n` open-loop samples from `sample(k)` = `(drive_v, reference_um, y_um)`,
    /// streamed a block at a time; `each(k, reading)` sees every reading in order.
    pub(super) fn open_loop(
        &mut self,
        n: usize,
        sample: impl FnMut(usize) -> (f64, f64, f64),
        each: impl FnMut(usize, &Reading),
    ) -> Result<(), Stop> {
        self.stream(n, StreamMode::OpenLoop, &mut Closures(sample, each))
    }

    /// An open-loop stream of `n` samples of `pass`.
    pub(super) fn open_loop_pass(&mut self, n: usize, pass: &mut impl Pass) -> Result<(), Stop> {
        self.stream(n, StreamMode::OpenLoop, pass)
    }

    /// One stream of `n` samples in `mode` (open loop, or the backend's loop
    /// tracking each sample's reference): blocks of the device's length submitted up
    /// to the backend's queue ahead, each collected block's readings handed to
    /// `pass` in order, and between blocks commands, progress and cancellation. The
    /// stream is stopped at the end (the drive holds), and at once on any error (what
    /// was queued is dropped).
    pub(super) fn stream(
        &mut self,
        n: usize,
        mode: StreamMode,
        pass: &mut impl Pass,
    ) -> Result<(), Stop> {
        let result = self.stream_inner(n, mode, pass);
        let stopped = self.io.stop_stream().map_err(Stop::Hardware);
        result.and(stopped)
    }

    fn stream_inner(
        &mut self,
        n: usize,
        mode: StreamMode,
        pass: &mut impl Pass,
    ) -> Result<(), Stop> {
        if n == 0 {
            return Ok(());
        }
        self.io.start_stream(mode).map_err(Stop::Hardware)?;
        let (depth, block) = (self.io.queue_blocks(), self.io.block_samples());
        let (mut submitted, mut delivered) = (0usize, 0usize);
        let mut readings = Vec::with_capacity(block);
        loop {
            while submitted < n && self.io.in_flight() < depth {
                let mut m = block.min(n - submitted);
                let to_end = pass.block_end(submitted).saturating_sub(submitted);
                if to_end > 0 && to_end < m && to_end >= self.info.min_block_samples {
                    m = to_end;
                }
                let from = submitted;
                self.io
                    .submit(m, |i| pass.sample(from + i))
                    .map_err(Stop::Hardware)?;
                submitted += m;
            }
            if self.io.in_flight() == 0 {
                return Ok(());
            }
            let (_, got) = self.io.collect().map_err(Stop::Hardware)?;
            readings.clear();
            readings.extend_from_slice(got);
            for r in &readings {
                pass.reading(self, delivered, r)?;
                delivered += 1;
            }
            self.end_block()?;
        }
    }

    /// A closed-loop pass of `n` samples: `pass.sample(k)` gives each sample's
    /// reference and y (its drive is not read), and the loop runs where the backend
    /// lets it: on the host one sample at a time with `pid` (which goes on from where
    /// it is), or on the backend's side with `pid`'s `gains`, started bumplessly from
    /// the drive held and the last reading. A reading that is not a number faults
    /// naming `during`: a closed loop must not run blind.
    pub(super) fn closed_pass(
        &mut self,
        n: usize,
        pid: &mut postfit_core::control::Pid,
        gains: postfit_core::control::PidGains,
        during: &str,
        pass: &mut impl Pass,
    ) -> Result<(), Stop> {
        if self.info.closed_loop {
            for k in 0..n {
                let (_, reference_um, y_um) = pass.sample(k);
                let measured = self.reading(during)?;
                let v = pid.update(reference_um, measured);
                let reading = self.sample(v, reference_um, y_um)?;
                pass.reading(self, k, &reading)?;
            }
            return Ok(());
        }
        let start_um = self.reading(during)?;
        let mode = self.tracking_mode(gains, start_um, 0)?;
        self.stream(n, mode, &mut Sighted { pass, during })
    }

    /// The backend's loop for a tracking stream from the drive held and `start_um`.
    ///
    /// # Errors
    /// The backend offers no loop (nor does the host).
    pub(super) fn tracking_mode(
        &self,
        gains: postfit_core::control::PidGains,
        start_um: f64,
        delay_samples: usize,
    ) -> Result<StreamMode, Stop> {
        if !self.info.tracking {
            return Err(Stop::Failed(format!(
                "the {} backend can neither turn a sample around nor run a loop itself: it cannot close a loop; set a fit (SetFit) and the refit policy to never",
                self.info.kind
            )));
        }
        Ok(StreamMode::Track(super::scanner::TrackingLoop {
            gains,
            drive_min_v: self.info.drive_min_v,
            drive_max_v: self.info.drive_max_v,
            max_step_v: self.io.max_step_v(),
            start_v: self.io.drive_v,
            start_um,
            delay_samples,
        }))
    }

    /// One sample at the drive held, for the sensor's first reading after it was
    /// switched on (a host loop sample, or the least block the backend takes).
    pub(super) fn first_reading(&mut self) -> Result<(), Stop> {
        let (drive_v, y_um) = (self.io.drive_v, self.io.y_um);
        if self.info.closed_loop {
            self.sample(drive_v, f64::NAN, y_um).map(|_| ())
        } else {
            self.open_loop(1, |_| (drive_v, f64::NAN, y_um), |_, _| {})
        }
    }

    /// Between blocks: telemetry, commands, progress, shutdown and cancellation.
    pub(super) fn end_block(&mut self) -> Result<(), Stop> {
        self.publisher.shared.heartbeat.beat();
        self.io.next_block();
        self.idle_mark = Instant::now();
        self.flush_telemetry();
        while let Ok(command) = self.commands.try_recv() {
            self.handle_busy(command);
        }
        let (done, total) = (self.io.samples_done, self.progress_total);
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
        if let Some(batch) = self.io.take_telemetry() {
            self.publisher.telemetry(batch);
        }
    }

    /// Ramps the x drive to `target_v` at the park slew rate and y to `target_y_um` at
    /// [`Y_SLEW_UM_PER_S`], together, sensor as it is, open-loop. Cancellation and
    /// shutdown stop it; a backend error stops it.
    pub(super) fn ramp_to(&mut self, target_v: f64, target_y_um: f64) -> Result<(), Stop> {
        let (x0, y0, steps) = self.ramp_plan(target_v, target_y_um);
        self.open_loop(
            steps,
            |k| {
                let f = (k + 1) as f64 / steps as f64;
                (
                    x0 + (target_v - x0) * f,
                    f64::NAN,
                    y0 + (target_y_um - y0) * f,
                )
            },
            |_, _| {},
        )
    }

    /// Where a ramp starts and how many samples it takes.
    fn ramp_plan(&self, target_v: f64, target_y_um: f64) -> (f64, f64, usize) {
        let dt = 1.0 / self.info.sample_rate_hz;
        let (x0, y0) = (self.io.drive_v, self.io.y_um);
        let x_steps = (target_v - x0).abs() / (self.config.park_slew_v_per_s * dt);
        let y_steps = (target_y_um - y0).abs() / (Y_SLEW_UM_PER_S * dt);
        (x0, y0, x_steps.max(y_steps).ceil() as usize)
    }

    /// Parks: ramps to the rest drive and y = 0 at the park slew rate. Neither
    /// cancellation nor shutdown stops it; a failed block is retried from where the
    /// drive is, up to [`PARK_FAILURES`] times; a lost device ends it at once.
    ///
    /// # Errors
    /// The backend error that ended the park early.
    pub(super) fn park(&mut self) -> Result<(), ScannerError> {
        let (target_v, target_y_um) = (self.config.rest_v, 0.0);
        let mut failures = 0;
        loop {
            let (x0, y0, steps) = self.ramp_plan(target_v, target_y_um);
            let result = self.open_loop(
                steps,
                |k| {
                    let f = (k + 1) as f64 / steps as f64;
                    (
                        x0 + (target_v - x0) * f,
                        f64::NAN,
                        y0 + (target_y_um - y0) * f,
                    )
                },
                |_, _| {},
            );
            match result {
                Ok(()) => return Ok(()),
                // Commands were served between blocks; the park goes on.
                Err(Stop::Cancelled | Stop::Shutdown | Stop::Failed(_) | Stop::Fault(_)) => {}
                Err(Stop::Hardware(e)) => {
                    failures += 1;
                    tracing::error!(error = %e, failures, "a block of the park failed");
                    if matches!(e, ScannerError::DeviceLost(_)) || failures >= PARK_FAILURES {
                        return Err(e);
                    }
                }
            }
        }
    }

    /// Parks ([`Device::park`]) with the sensor on, and checks the scanner followed
    /// ([`followed`]). The reason the scanner may not be at rest, if it failed.
    pub(super) fn verified_park(&mut self) -> Result<(), String> {
        let from_v = self.io.drive_v;
        let before = self.held_reading();
        let parked = self.park();
        let after = self.held_reading();
        if let Err(e) = parked {
            return Err(format!(
                "could not park: {e}; the drive is left at {:.2} V",
                self.io.drive_v
            ));
        }
        let expected_um = (self.config.rest_v - from_v).abs() * self.info.gain_um_per_v;
        followed(
            "the park",
            from_v,
            self.config.rest_v,
            expected_um,
            before,
            after,
        )
        .map_err(|e| format!("{e}; the scanner may not be at rest"))
    }

    /// After a frame is saved (the drive held meanwhile), checks that the scanner
    /// still follows its drive: a ramp of [`CHECK_MOVE_UM`] towards the middle of the
    /// drive range, with the sensor on ([`followed`]). The frame is saved and stays
    /// good; a scanner that failed meanwhile (a stuck drive, a dead sensor) is an
    /// ERROR fault before the next job relies on it. A scanner already known degraded
    /// (a fault in force, e.g. a dead sensor under `use_last_good_fit`) is not
    /// judged again: its fault says so.
    pub(super) fn check_after_save(&mut self) {
        if self.fault.is_some() {
            return;
        }
        let from_v = self.io.drive_v;
        let step_v = CHECK_MOVE_UM / self.info.gain_um_per_v;
        let (min_v, max_v) = (self.info.drive_min_v, self.info.drive_max_v);
        let direction = if from_v < 0.5 * (min_v + max_v) {
            1.0
        } else {
            -1.0
        };
        let to_v = (from_v + direction * step_v).clamp(min_v, max_v);
        let before = self.held_reading();
        let moved = self.ramp_to(to_v, self.io.y_um);
        let after = self.held_reading();
        let result = match moved {
            Err(Stop::Hardware(e)) => Err(format!("the scanner failed: {e}")),
            _ => followed(
                "the check after the save",
                from_v,
                to_v,
                (to_v - from_v).abs() * self.info.gain_um_per_v,
                before,
                after,
            ),
        };
        if let Err(reason) = result {
            self.raise_fault(
                Severity::Error,
                format!("after the frame was saved: {reason}; the frame itself is complete"),
            );
        }
    }

    /// The sensor's reading at the drive held where it is, averaged over
    /// [`HELD_READINGS`] samples after a settling one (switched on first), or `None`
    /// (a dropout, or the scanner failed).
    fn held_reading(&mut self) -> Option<f64> {
        self.io.set_sensor(true).ok()?;
        let (drive_v, y_um) = (self.io.drive_v, self.io.y_um);
        let (mut sum, mut n, mut blind) = (0.0, 0usize, false);
        // Commands served between blocks may stop it (a cancel, the shutdown): the
        // readings taken count; only the hardware failing leaves none.
        let read = self.open_loop(
            HELD_READINGS + 1,
            |_| (drive_v, f64::NAN, y_um),
            |k, r| match r.sensor_um {
                Some(x) if x.is_finite() => {
                    if k > 0 {
                        sum += x;
                        n += 1;
                    }
                }
                _ => blind = true,
            },
        );
        if matches!(read, Err(Stop::Hardware(_))) || blind || n == 0 {
            return None;
        }
        Some(sum / n as f64)
    }

    /// Largest drive change of one sample, V.
    pub(super) fn max_step_v(&self) -> f64 {
        self.io.max_step_v()
    }

    /// The fit basis for `half` samples, computed once per length.
    pub(super) fn basis(&mut self, half: usize) -> &FitBasis {
        if self.basis.as_ref().is_none_or(|b| b.samples() != half) {
            self.basis = Some(FitBasis::new(half));
        }
        self.basis.as_ref().expect("just set")
    }
}

/// The smallest move a ramp must make for [`followed`] to judge it, µm: from near
/// rest a park moves the scanner too little to tell a stuck drive from the sensor's
/// noise (σ ≈ 0.1 µm a reading, 0.025 µm averaged over [`HELD_READINGS`]).
const CHECK_MIN_UM: f64 = 2.0;

/// The least part of its nominal move a ramp must show: right after the drive
/// reverses, the hysteresis loop is at its flattest (36 % of the nominal gain over
/// the 4 µm check, the least seen over the integration tests' 108 frames; a stuck
/// drive or a saturated sensor shows 0–1 %).
const CHECK_MIN_FRACTION: f64 = 0.15;

/// The ramp of the check after a frame's save, µm.
const CHECK_MOVE_UM: f64 = 4.0;

/// Readings averaged for a held position.
const HELD_READINGS: usize = 16;

/// Whether the scanner followed a ramp of its drive `from_v` → `to_v`, which should
/// move it about `expected_um`, by its held readings `before` and after: both there
/// (a dead sensor cannot tell), and, for a move above [`CHECK_MIN_UM`], at least
/// [`CHECK_MIN_FRACTION`] of it. `what` names the ramp in the reason.
fn followed(
    what: &str,
    from_v: f64,
    to_v: f64,
    expected_um: f64,
    before: Option<f64>,
    after: Option<f64>,
) -> Result<(), String> {
    let (Some(before), Some(after)) = (before, after) else {
        return Err(format!(
            "the displacement sensor gave no reading during {what}: it cannot be verified; check the sensor"
        ));
    };
    let moved_um = (after - before).abs();
    if expected_um > CHECK_MIN_UM && moved_um < CHECK_MIN_FRACTION * expected_um {
        return Err(format!(
            "the scanner did not follow {what}: the drive ramped {from_v:.2} → {to_v:.2} V, which should move it about {expected_um:.2} µm, and the sensor saw {moved_um:.3} µm (a stuck drive or amplifier?)"
        ));
    }
    Ok(())
}

/// The text of a panic payload.
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into())
}
