//! The device thread's outlets: the latest status on a `watch`, events, telemetry and
//! frame lines on bounded `broadcast`s (a slow reader lags, the device never waits),
//! and the recent jobs, prescans and the frame in progress that handlers read without
//! asking the thread.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use tokio::sync::{broadcast, watch};

use super::{
    DeviceEvent, EventKind, FrameLine, JobInfo, PrescanRecord, StatusSnapshot, TelemetryBatch,
};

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

/// When the device thread last showed it was alive: it beats between blocks, while it
/// waits for commands and while it waits for a save, so a thread stuck in a driver
/// call (or gone) stops beating. The systemd watchdog pings only while it is fresh.
#[derive(Debug)]
pub(crate) struct Heartbeat {
    /// The origin of `beat_ms`.
    epoch: std::time::Instant,
    /// Milliseconds from `epoch` to the last beat.
    beat_ms: std::sync::atomic::AtomicU64,
}

impl Default for Heartbeat {
    fn default() -> Self {
        Self {
            epoch: std::time::Instant::now(),
            beat_ms: std::sync::atomic::AtomicU64::new(0),
        }
    }
}

impl Heartbeat {
    /// The thread is alive now.
    pub fn beat(&self) {
        let ms = self.epoch.elapsed().as_millis() as u64;
        self.beat_ms.store(ms, std::sync::atomic::Ordering::Release);
    }

    /// Time since the last beat.
    pub fn age(&self) -> std::time::Duration {
        let beat = self.beat_ms.load(std::sync::atomic::Ordering::Acquire);
        self.epoch
            .elapsed()
            .saturating_sub(std::time::Duration::from_millis(beat))
    }
}

/// What handlers read without asking the device thread.
#[derive(Debug, Default)]
pub(crate) struct Shared {
    /// The device thread's liveness.
    pub heartbeat: Heartbeat,
    /// Cancelled when the device thread has ended (its last job ended, the scanner
    /// parked, its last status published).
    pub stopped: tokio_util::sync::CancellationToken,
    /// Recent jobs, oldest first.
    pub jobs: Mutex<VecDeque<JobInfo>>,
    /// Recent prescans, oldest first.
    pub prescans: Mutex<VecDeque<Arc<PrescanRecord>>>,
    /// The frame being (or last) acquired.
    pub frame: Mutex<Option<FrameInProgress>>,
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
    /// Jobs kept.
    pub history: usize,
    /// Prescans kept (`storage.prescans_kept`).
    pub prescans_kept: std::num::NonZeroUsize,
}

impl Publisher {
    /// Publishes `status` and an event of `kind`.
    pub fn publish(&self, status: Arc<StatusSnapshot>, kind: EventKind, frame_id: Option<String>) {
        self.status.send_replace(status.clone());
        // No subscriber is not an error.
        let _ = self.events.send(DeviceEvent {
            kind,
            status,
            frame_id,
        });
    }

    /// A job ended: the latest status becomes `after` (no job) first, then the
    /// JobEnded event with `ended` (the job's final record) and a StateChanged event
    /// with `after` follow.
    pub fn publish_job_end(&self, ended: Arc<StatusSnapshot>, after: Arc<StatusSnapshot>) {
        self.status.send_replace(after.clone());
        let _ = self.events.send(DeviceEvent {
            kind: EventKind::JobEnded,
            status: ended,
            frame_id: None,
        });
        let _ = self.events.send(DeviceEvent {
            kind: EventKind::StateChanged,
            status: after,
            frame_id: None,
        });
    }

    /// Publishes `status` without an event (time passed).
    pub fn publish_quiet(&self, status: Arc<StatusSnapshot>) {
        self.status.send_replace(status);
    }

    /// Sends a telemetry batch.
    pub fn telemetry(&self, batch: super::TelemetryBatch) {
        let _ = self.telemetry.send(Arc::new(batch));
    }

    /// Stores `job`'s record where handlers find it.
    pub fn remember_job(&self, job: &JobInfo) {
        let mut jobs = self.shared.jobs.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(slot) = jobs.iter_mut().rev().find(|j| j.id == job.id) {
            *slot = job.clone();
        } else {
            jobs.push_back(job.clone());
            while jobs.len() > self.history {
                jobs.pop_front();
            }
        }
    }

    /// A recent job.
    pub fn job(&self, id: &str) -> Option<JobInfo> {
        let jobs = self.shared.jobs.lock().unwrap_or_else(|e| e.into_inner());
        jobs.iter().rev().find(|j| j.id == id).cloned()
    }

    /// Stores a prescan where GetPrescan finds it.
    pub fn remember_prescan(&self, record: PrescanRecord) {
        let mut prescans = self
            .shared
            .prescans
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        prescans.push_back(Arc::new(record));
        while prescans.len() > self.prescans_kept.get() {
            prescans.pop_front();
        }
    }

    /// A frame gets its id: from now on WatchFrame follows it.
    pub fn begin_frame(&self, frame_id: &str, job_id: &str) {
        let mut frame = self.shared.frame.lock().unwrap_or_else(|e| e.into_inner());
        *frame = Some(FrameInProgress {
            frame_id: frame_id.to_string(),
            job_id: job_id.to_string(),
            lines: Vec::new(),
        });
    }

    /// A line of the frame in progress, to its record and its watchers (under the
    /// lock, so that a late joiner neither misses nor repeats it).
    pub fn line(&self, line: Arc<FrameLine>) {
        let mut frame = self.shared.frame.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(current) = frame.as_mut() {
            current.lines.push(line.clone());
        }
        let _ = self.lines.send(line);
    }
}
