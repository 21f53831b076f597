//! Supervision: the backend checked and opened, the thread started with its outlets,
//! the command loop between jobs (idle time, idle faults), the park at exit, and what
//! is done after a panic.

use std::sync::Arc;
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;

use super::super::io::Io;
use super::super::publish::{Publisher, Shared};
use super::super::scanner::ScannerError;
use super::super::{
    ClockKind, DeviceInfo, EventKind, JobState, ScannerState, Severity, StatusSnapshot,
};
use super::handle::{DeviceHandle, DeviceThread, PreviewBasis, panic_message};
use super::{Device, DeviceConfig, scan_limits};
use crate::acquisition::{FrameIndex, FrameStore, WriterThread};
use crate::device::Scanner;
use postfit_core::control::stability::{self, LoopPlant};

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
    DeviceInfo(#[from] crate::device::scanner::InvalidDeviceInfo),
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
    scanner: Box<dyn Scanner>,
    config: DeviceConfig,
    store: Arc<FrameStore>,
    shutdown: CancellationToken,
) -> Result<(DeviceHandle, DeviceThread), SpawnError> {
    let (device, handle, writer) = assemble(scanner, config, store, shutdown)?;
    let join = std::thread::Builder::new()
        .name("postfit-device".into())
        .spawn(move || device.run())?;
    Ok((handle, DeviceThread { join, writer }))
}

/// The device and its handle on `scanner`, checked and opened, and the frame writer
/// on `store` (started: it ends when the device is dropped), before any thread runs
/// the device.
///
/// # Errors
/// As [`spawn`].
pub(super) fn assemble(
    mut scanner: Box<dyn Scanner>,
    mut config: DeviceConfig,
    store: Arc<FrameStore>,
    shutdown: CancellationToken,
) -> Result<(Device, DeviceHandle, WriterThread), SpawnError> {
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
        carried_drift_rate: None,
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
    Ok((device, handle, writer_thread))
}

impl Device {
    /// The command loop: idle until a command, run jobs, park at the end; returns the
    /// final drive.
    pub(super) fn run(mut self) -> f64 {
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
        drop(std::mem::replace(&mut self.inbox.commands, closed));
        let reason = format!(
            "the device thread panicked ({message}); the scanner is not driven any more: restart postfitd"
        );
        self.health.fault = Some(crate::device::Fault {
            severity: Severity::Critical,
            reason: reason.clone(),
            at_device_s: self.io.time_s(),
            job_id: self.run.job.as_ref().map(|j| j.id.clone()),
        });
        if let Some(job) = &mut self.run.job {
            job.state = JobState::Failed;
            job.frame_id = None;
            job.error = Some(reason);
            job.ended_device_s = Some(self.io.time_s());
        }
        self.remember_job();
        self.health.state = ScannerState::Fault;
        self.publish(EventKind::Fault, None);
        if self.run.job.is_some() {
            self.publish(EventKind::JobEnded, None);
            self.run.job = None;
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
            if self.inbox.shutdown.is_cancelled() {
                break;
            }
            self.publisher.shared.heartbeat.beat();
            match self.inbox.commands.recv_timeout(Duration::from_millis(50)) {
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
            let elapsed = now.duration_since(self.inbox.idle_mark).as_secs_f64();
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
        self.inbox.idle_mark = now;
    }

    /// A backend error while no job runs: a fault of its severity, once.
    pub(super) fn hardware_fault_idle(&mut self, e: &ScannerError) {
        let reason = format!("the scanner failed while idle: {e}");
        if self
            .health
            .fault
            .as_ref()
            .is_some_and(|f| f.reason == reason)
        {
            return;
        }
        self.raise_fault(e.severity(), reason);
        self.health.state = ScannerState::Fault;
        self.publish(EventKind::Fault, None);
    }

    fn park_at_exit(&mut self) {
        // Ramp to rest; commands are no longer served, and shutdown does not stop it.
        self.health.state = ScannerState::Parking;
        self.publish(EventKind::StateChanged, None);
        if let Err(reason) = self.verified_park() {
            tracing::error!(%reason, drive_v = self.io.drive_v, "could not park at exit");
        }
        self.health.state = if self.health.fault.is_some() {
            ScannerState::Fault
        } else {
            ScannerState::Idle
        };
        self.publish(EventKind::StateChanged, None);
    }
}
