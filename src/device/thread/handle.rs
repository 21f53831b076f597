//! The daemon's side of the device thread: the commands it takes, the handle that
//! sends them and reads the status, events and records, and the running thread to
//! join.

use std::sync::Arc;
use std::sync::mpsc::{SyncSender, TrySendError};
use std::time::Duration;

use tokio::sync::{broadcast, oneshot, watch};

use super::super::phase::PhaseTrigger;
use super::super::publish::{FrameInProgress, Shared};
use super::super::{
    DeviceError, DeviceEvent, EventKind, FitRecord, FrameLine, JobInfo, PrescanRecord,
    ScannerState, Severity, SimFault, StatusSnapshot, TelemetryBatch,
};
use crate::acquisition::{FrameIndex, FrameStore, WriterThread};
use postfit_core::control::PidSchedule;
use postfit_core::scan::{DriveMode, Limits, ScanSettings, ScanSettingsPatch};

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
    pub(super) commands: SyncSender<Command>,
    /// The latest status.
    pub(super) status: watch::Receiver<Arc<StatusSnapshot>>,
    /// Status events.
    pub(super) events: broadcast::Sender<DeviceEvent>,
    /// Telemetry batches.
    pub(super) telemetry: broadcast::Sender<Arc<TelemetryBatch>>,
    /// Lines of the frame being acquired.
    pub(super) lines: broadcast::Sender<Arc<FrameLine>>,
    /// Jobs, prescans, the current frame.
    pub(super) shared: Arc<Shared>,
    /// The frame store, for reading (on `spawn_blocking`).
    pub(super) store: Arc<FrameStore>,
    /// The metadata of every stored frame.
    pub(super) index: Arc<FrameIndex>,
    /// Whether the device is a simulator.
    pub(super) simulator: bool,
    /// The heartbeat's age past which the thread is taken as stuck.
    pub(super) call_deadline: Duration,
    /// What previews need, fixed at start: the scan bounds, the prescan schedule,
    /// the tracking check's setting, the sample rate.
    pub(super) preview: PreviewBasis,
}

/// What [`DeviceHandle::preview_settings`] needs beside the status, fixed at start.
#[derive(Debug, Clone)]
pub(super) struct PreviewBasis {
    pub(super) limits: Limits,
    pub(super) schedule: PidSchedule,
    pub(super) max_tracking_error_pct: f64,
    pub(super) sample_rate_hz: f64,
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
    ) -> Result<crate::device::preview::SettingsPreview, DeviceError> {
        let status = self.status();
        let next = patch.apply(&status.settings);
        // The line as the device builds it, to tell whether a carried rate is its.
        let line = next.validate(&self.preview.limits)?;
        let refits =
            crate::device::scheme::refit_needed(status.fit.as_ref(), &next, status.device_time_s);
        let drift_rate_carried_for_s = status
            .carried_drift_rate
            .filter(|(on, _)| *on == line)
            .map(|(_, until_s)| until_s - status.device_time_s);
        Ok(crate::device::preview::preview(
            &next,
            &self.preview.schedule,
            self.preview.sample_rate_hz,
            self.preview.max_tracking_error_pct,
            crate::device::preview::Standing {
                noise: self.last_noise_estimate(),
                refits,
                drift_rate_carried_for_s,
            },
        ))
    }

    /// The sensor's noise as the newest prescan that estimated it said.
    fn last_noise_estimate(&self) -> Option<crate::device::preview::NoiseEstimate> {
        let prescans = self
            .shared
            .prescans
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        prescans.iter().rev().find_map(|p| {
            let sigma_um = p.sensor_noise_um.filter(|s| s.is_finite() && *s > 0.0)?;
            Some(crate::device::preview::NoiseEstimate {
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
    pub(super) join: std::thread::JoinHandle<f64>,
    /// The frame writer, which ends after the device thread (it saves what the device
    /// handed it last).
    pub(super) writer: WriterThread,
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

/// `status` with the stall said: FAULT, a CRITICAL fault naming why.
fn stalled_status(status: &StatusSnapshot, why: String) -> StatusSnapshot {
    StatusSnapshot {
        state: ScannerState::Fault,
        fault: Some(crate::device::Fault {
            severity: Severity::Critical,
            reason: why,
            at_device_s: status.device_time_s,
            job_id: status.job.as_ref().map(|j| j.id.clone()),
        }),
        ..status.clone()
    }
}

/// The text of a panic payload.
pub(super) fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "no message".into())
}
