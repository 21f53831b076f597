//! The daemon as a whole: open the data directory, restore the last good fit, start
//! the device thread (and with it the frame writer), serve the API until shutdown,
//! then stop in order — streams end, the running job is cancelled (a frame being
//! saved is saved first), the scanner parked, the device thread joined, the writer
//! joined once it has saved the last fit.
//! Prometheus metrics ([`crate::metrics`]) are served on their own port alongside.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::acquisition::FrameStore;
use crate::config::Settings;
use crate::device::{self, DeviceConfig, FitRecord};

/// Something that stops the daemon from starting or running.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The data directory cannot be used.
    #[error(transparent)]
    Store(#[from] crate::acquisition::StoreError),
    /// The scanner backend cannot be built (unknown kind, invalid parameters).
    #[error(transparent)]
    Backend(#[from] crate::device::backend::BackendError),
    /// The device thread refused the configuration or could not start.
    #[error(transparent)]
    Spawn(#[from] crate::device::SpawnError),
    /// An OS resource (thread, socket) failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// The server failed.
    #[error("server: {0}")]
    Server(String),
    /// Another daemon holds the data directory.
    #[error(
        "the data directory is in use by another postfitd (lock {0:?} is held); give each daemon its own storage.data_dir"
    )]
    Busy(std::path::PathBuf),
    /// `device.envelope_map` cannot be used.
    #[error("{0}")]
    EnvelopeMap(String),
    /// The device thread did not stop cleanly.
    #[error("device thread: {0}")]
    Device(String),
    /// The TLS certificate or key cannot be read.
    #[error("server.{key} = {path:?}: {error}")]
    Tls {
        /// `tls_cert` or `tls_key`.
        key: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// Why it cannot be read.
        error: std::io::Error,
    },
    /// The metrics port cannot be bound.
    #[error(
        "cannot listen for metrics on {addr}: {error} (is another postfitd running? set metrics.listen or POSTFIT_METRICS__LISTEN, or metrics.enabled = false)"
    )]
    MetricsListen {
        /// The address of `metrics.listen`.
        addr: SocketAddr,
        /// Why binding failed (in the message, not as a source: said once).
        error: std::io::Error,
    },
}

/// Where a daemon that is ready serves, as told to the `ready` callback of [`run`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Serving {
    /// The gRPC API.
    pub addr: SocketAddr,
    /// The metrics endpoint (`GET /metrics`), when metrics are enabled.
    pub metrics_addr: Option<SocketAddr>,
}

/// What to warn an operator of about where the daemon listens: beyond loopback without
/// auth anyone on the network drives the scanner; with auth but no TLS the tokens
/// cross the network in clear.
pub fn exposure_warning(addr: std::net::SocketAddr, auth: bool, tls: bool) -> Option<&'static str> {
    if addr.ip().is_loopback() {
        None
    } else if !auth {
        Some(
            "!!! LISTENING BEYOND LOOPBACK WITHOUT AUTH: anyone who can reach this port can drive the scanner; configure [[auth.tokens]] (and TLS) !!!",
        )
    } else if !tls {
        Some(
            "listening beyond loopback without TLS: bearer tokens cross the network in clear; set server.tls_cert and server.tls_key",
        )
    } else {
        None
    }
}

/// The API's configuration from the settings: reads the TLS files.
fn api_config(settings: &Settings) -> Result<crate::api::ApiConfig, DaemonError> {
    let server = &settings.raw.server;
    let read = |key: &'static str, path: &std::path::Path| {
        std::fs::read(path).map_err(|error| DaemonError::Tls {
            key,
            path: path.to_path_buf(),
            error,
        })
    };
    let tls = if server.tls_cert.as_os_str().is_empty() {
        None
    } else {
        Some((
            read("tls_cert", &server.tls_cert)?,
            read("tls_key", &server.tls_key)?,
        ))
    };
    Ok(crate::api::ApiConfig {
        telemetry_rate_hz: settings.raw.device.telemetry_rate_hz,
        max_streams: server.max_streams,
        stream_buffer: server.stream_buffer,
        max_request_bytes: server.max_request_bytes,
        max_streams_per_connection: server.max_streams_per_connection,
        connections: crate::api::connections::ConnectionLimits {
            idle_timeout: Duration::from_secs_f64(server.idle_timeout_s),
            max_connections_per_peer: server.max_connections_per_peer,
            max_connections: server.max_connections,
            max_response_bytes_per_connection: server.max_response_mib_per_connection << 20,
            max_response_bytes: server.max_response_mib << 20,
        },
        auth: Arc::new(crate::api::auth::Auth::new(&settings.raw.auth.tokens)),
        tls,
        cors_origins: server.cors_origins.clone(),
        dashboard: settings.raw.dashboard.enabled,
        envelope: None,
    })
}

/// What a program embedding the daemon (a test, a benchmark) may change beyond its
/// settings; `postfitd` uses the default.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// How the frame store syncs its writes; `None` is the operating system's
    /// `fsync` ([`crate::acquisition::OsDurability`]). A testing knob: a slowed or
    /// gated sync shows that the device thread keeps its schedule while frames are
    /// written. There is no configuration key for it.
    pub durability: Option<Arc<dyn crate::acquisition::Durability>>,
    /// The scanner backend instead of the one `device.kind` names (taken once). A
    /// testing knob: a recording backend that fails or hangs on cue.
    pub scanner: Option<ScannerOverride>,
}

/// A scanner backend handed to [`run_with`] ([`RunOptions::scanner`]).
#[derive(Clone)]
pub struct ScannerOverride(Arc<std::sync::Mutex<Option<Box<dyn crate::device::Scanner>>>>);

impl ScannerOverride {
    /// `scanner`, for one daemon start.
    pub fn new(scanner: Box<dyn crate::device::Scanner>) -> Self {
        Self(Arc::new(std::sync::Mutex::new(Some(scanner))))
    }

    /// The scanner, once.
    fn take(&self) -> Option<Box<dyn crate::device::Scanner>> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

impl std::fmt::Debug for ScannerOverride {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ScannerOverride")
    }
}

/// How the daemon stopped.
#[derive(Debug, Clone, PartialEq)]
pub struct StopReport {
    /// The drive the scanner was left at (parked: the rest drive), V.
    pub final_drive_v: f64,
    /// The CRITICAL fault that stopped it by itself (`faults.exit_on_critical`), if
    /// that is why it stopped; `postfitd` then exits with [`EXIT_CRITICAL`].
    pub critical: Option<String>,
}

/// `postfitd`'s exit status after a CRITICAL fault stopped it (EX_SOFTWARE of
/// sysexits.h): not 2 (a configuration error, which a restart cannot fix), so that
/// systemd's `Restart=on-failure` brings the daemon back with its saved fit.
pub const EXIT_CRITICAL: u8 = 70;

/// How often the systemd watchdog is pinged, as a fraction of `WatchdogSec`.
const WATCHDOG_PING_FRACTION: u32 = 4;

/// Whether the watchdog may be told the daemon is alive: only while the device
/// thread's heartbeat is younger than half the watchdog interval. A thread stuck in a
/// driver call (or gone) stops the pings, and systemd restarts the daemon.
pub fn watchdog_may_ping(heartbeat_age: Duration, watchdog: Duration) -> bool {
    heartbeat_age < watchdog / 2
}

/// Pings the systemd watchdog (`WATCHDOG=1`) every `watchdog / 4` while the device
/// thread's heartbeat is fresh; once it goes stale, says so, tells systemd to act
/// now (`WATCHDOG=trigger`) and stops.
async fn watchdog(device: device::DeviceHandle, watchdog: Duration, shutdown: CancellationToken) {
    let mut tick = tokio::time::interval(watchdog / WATCHDOG_PING_FRACTION);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tracing::info!(
        watchdog_s = watchdog.as_secs_f64(),
        "systemd watchdog on: pinged while the device thread's heartbeat is fresh"
    );
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            () = shutdown.cancelled() => return,
        }
        let age = device.heartbeat_age();
        if watchdog_may_ping(age, watchdog) {
            if let Err(e) = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]) {
                tracing::warn!(error = %e, "could not ping the systemd watchdog");
            }
        } else {
            tracing::error!(
                heartbeat_age_s = age.as_secs_f64(),
                "the device thread has not shown it is alive for {:.1} s: no more watchdog pings; systemd restarts the daemon",
                age.as_secs_f64()
            );
            let _ = sd_notify::notify(&[sd_notify::NotifyState::WatchdogTrigger]);
            return;
        }
    }
}

/// Stops the daemon (cancels `stop`) once a CRITICAL fault is in force and the
/// scanner is no longer moving (the supervisor has parked it, or tried); returns the
/// fault's reason.
async fn stop_on_critical(device: device::DeviceHandle, stop: CancellationToken) -> Option<String> {
    let mut status = device.watch_status();
    loop {
        {
            let now = status.borrow_and_update();
            if let Some(f) = now
                .fault
                .as_ref()
                .filter(|f| f.severity == device::Severity::Critical)
                && now.state != device::ScannerState::Parking
                && now.job.is_none()
            {
                let reason = f.reason.clone();
                tracing::error!(%reason, "CRITICAL fault: postfitd stops (exit status {EXIT_CRITICAL}) so that its service manager restarts it; faults.exit_on_critical = false keeps it up");
                stop.cancel();
                return Some(reason);
            }
        }
        tokio::select! {
            changed = status.changed() => if changed.is_err() { return None },
            () = stop.cancelled() => return None,
        }
    }
}

/// Runs the daemon on `listener` until `shutdown` is cancelled. `ready` is called once
/// the device is up and the listeners bound (for systemd's notify and for tests), with
/// the addresses served.
///
/// # Errors
/// A data directory, simulator, metrics port or server that fails.
pub fn run<'a>(
    settings: Settings,
    listener: TcpListener,
    shutdown: CancellationToken,
    ready: impl FnOnce(&Serving) + Send + 'a,
) -> Daemon<'a> {
    run_with(settings, listener, shutdown, ready, RunOptions::default())
}

/// [`run`] with `options` (a test's or benchmark's hooks).
///
/// # Errors
/// As [`run`].
pub fn run_with<'a>(
    settings: Settings,
    listener: TcpListener,
    shutdown: CancellationToken,
    ready: impl FnOnce(&Serving) + Send + 'a,
    options: RunOptions,
) -> Daemon<'a> {
    start(settings, listener, shutdown, Box::new(ready), options)
}

/// A running daemon, as [`run`] returns it: it ends when the daemon stops.
pub type Daemon<'a> = Pin<Box<dyn Future<Output = Result<StopReport, DaemonError>> + Send + 'a>>;

/// Boxes the daemon's future here, in a function that is not generic: the daemon's body
/// (an async tree over the server's whole generic stack) is then compiled once, in this
/// crate, and not again in every crate (and for every closure) that starts a daemon, as
/// an async body polled from another crate would be.
fn start<'a>(
    settings: Settings,
    listener: TcpListener,
    shutdown: CancellationToken,
    ready: Box<dyn FnOnce(&Serving) + Send + 'a>,
    options: RunOptions,
) -> Daemon<'a> {
    Box::pin(run_boxed(settings, listener, shutdown, ready, options))
}

/// The daemon's body.
async fn run_boxed(
    settings: Settings,
    listener: TcpListener,
    shutdown: CancellationToken,
    ready: Box<dyn FnOnce(&Serving) + Send + '_>,
    options: RunOptions,
) -> Result<StopReport, DaemonError> {
    // The daemon's own stop: the caller's shutdown, or a CRITICAL fault.
    let shutdown = shutdown.child_token();
    // Reads the TLS files: off the async workers too.
    let mut api = {
        let settings = settings.clone();
        tokio::task::spawn_blocking(move || api_config(&settings))
            .await
            .map_err(|e| DaemonError::Server(format!("the start failed: {e}")))??
    };
    api.envelope = load_envelope_map(&settings).await?;
    // Bound before anything starts, so a port in use is a startup error; and before
    // the data directory is made, so a failed start leaves nothing behind.
    let metrics_listener = match settings.metrics_listen {
        Some(addr) => Some(
            TcpListener::bind(addr)
                .await
                .map_err(|error| DaemonError::MetricsListen { addr, error })?,
        ),
        None => None,
    };
    let raw = &settings.raw;
    // Shutdown reaches the device at once: the running job is cancelled and the
    // scanner parked while the server drains.
    let device_shutdown = shutdown.child_token();
    // The start's file I/O (the data directory, its lock, the saved fit and prescans,
    // the frame index's scan) and the backend's opening run off the async workers.
    let Started {
        handle,
        thread,
        lock,
    } = {
        let (settings, scanner, durability, device_shutdown) = (
            settings.clone(),
            options.scanner.clone(),
            options.durability.clone(),
            device_shutdown.clone(),
        );
        tokio::task::spawn_blocking(move || {
            start_device(&settings, scanner, durability, device_shutdown)
        })
        .await
        .map_err(|e| DaemonError::Device(format!("the start failed: {e}")))??
    };
    let addr = listener.local_addr()?;
    // One registry whether or not it is served: the API's stream hooks need no branch.
    let metrics = Arc::new(crate::metrics::Metrics::new());
    let mut metrics_tasks = tokio::task::JoinSet::new();
    let metrics_addr = match metrics_listener {
        Some(metrics_listener) => {
            let metrics_addr = metrics_listener.local_addr()?;
            // Subscribed here, before any client can start a job: no job is missed.
            let events = handle.events();
            metrics_tasks.spawn(crate::metrics::observe(
                metrics.clone(),
                handle.clone(),
                events,
                shutdown.clone(),
            ));
            let app = crate::metrics::router(metrics.clone(), handle.clone());
            // The gRPC port's guards: idle timeout, connection caps, the Host check.
            let limits = api.connections;
            let origins = crate::api::origin::OriginPolicy {
                loopback: metrics_addr.ip().is_loopback(),
                cors_origins: api.cors_origins.clone(),
            };
            let s = shutdown.clone();
            metrics_tasks.spawn(async move {
                let served =
                    crate::api::connections::serve_http(metrics_listener, app, limits, origins, s);
                if let Err(e) = served.await {
                    tracing::error!(error = %e, "the metrics endpoint failed");
                }
            });
            tracing::info!(addr = %metrics_addr, "metrics served at http://{metrics_addr}/metrics");
            if !metrics_addr.ip().is_loopback() {
                tracing::warn!(addr = %metrics_addr, "metrics listening beyond loopback: anyone who can reach this port can read them");
            }
            Some(metrics_addr)
        }
        None => None,
    };
    let (auth_on, tls_on) = (api.auth.enabled(), api.tls.is_some());
    tracing::info!(%addr, clock = ?raw.device.clock, data_dir = %raw.storage.data_dir.display(), auth = auth_on, tls = tls_on, "postfitd serving");
    if api.dashboard {
        let url = crate::api::dashboard::url(addr, tls_on);
        tracing::info!(%url, "lab dashboard at {url}");
    }
    if let Some(warning) = exposure_warning(addr, auth_on, tls_on) {
        tracing::warn!(%addr, "{warning}");
    }
    let critical = raw
        .faults
        .exit_on_critical
        .then(|| tokio::spawn(stop_on_critical(handle.clone(), shutdown.clone())));
    if let Some(interval) = sd_notify::watchdog_enabled() {
        tokio::spawn(watchdog(handle.clone(), interval, shutdown.clone()));
    }
    let server = crate::api::serve(listener, handle.clone(), api, shutdown.clone(), metrics);
    ready(&Serving { addr, metrics_addr });
    let grace = Duration::from_secs_f64(raw.server.shutdown_grace_s);
    let result = tokio::select! {
        result = server => result.map_err(|e| DaemonError::Server(e.to_string())),
        () = async { shutdown.cancelled().await; tokio::time::sleep(grace).await } => {
            tracing::warn!(grace_s = grace.as_secs_f64(), "clients did not disconnect within the grace period; stopping anyway");
            Ok(())
        }
    };
    // However the server ended (a signal, or a failure of its own), everything stops
    // now: the watchdog, the metrics, the device.
    shutdown.cancel();
    // The device saw the shutdown at once (child token): its job is cancelled and the
    // scanner parked or parking; the server has drained. Wait for the thread.
    match &handle.status().job {
        Some(job) => {
            tracing::info!(job = %job.id, "shutting down: cancelling the running job and parking the scanner")
        }
        None => tracing::info!("shutting down: parking the scanner"),
    }
    device_shutdown.cancel();
    // Kept to see whether the thread still shows signs of life while it stops.
    let device = handle;
    // They saw the shutdown when the server did and have drained alongside it (a
    // scrape takes milliseconds); a scraper that holds its connection open gets one
    // more second, then is cut off.
    let metrics_drained = async { while metrics_tasks.join_next().await.is_some() {} };
    if tokio::time::timeout(Duration::from_secs(1), metrics_drained)
        .await
        .is_err()
    {
        tracing::warn!("the metrics endpoint did not stop in time; closing it");
        metrics_tasks.abort_all();
    }
    // Joined on a thread of its own, not the runtime's blocking pool: a device
    // thread stuck in a hardware call would hold the pool, and the runtime's drop,
    // without limit. The data directory's lock goes with the join, so it is released
    // only when the device thread has really ended (an embedding program may not
    // start another daemon on it before). The thread shows a sign of life between
    // blocks, while it parks and while it waits for a frame's save: one that shows
    // none for STOP_STALL is given up on, said so, and the daemon fails; one still busy
    // after the grace and a minute more is given up on too.
    let (joined_tx, mut joined_rx) = tokio::sync::oneshot::channel();
    std::thread::Builder::new()
        .name("postfit-join".into())
        .spawn(move || {
            let joined = thread.join();
            drop(lock);
            let _ = joined_tx.send(joined);
        })?;
    let cap = grace + Duration::from_secs(60);
    let stopping = tokio::time::Instant::now();
    let final_drive_v = loop {
        match tokio::time::timeout(Duration::from_millis(50), &mut joined_rx).await {
            Ok(Ok(Ok(drive))) => break drive,
            Ok(Ok(Err(panic))) => return Err(DaemonError::Device(panic)),
            Ok(Err(_)) => {
                return Err(DaemonError::Device(
                    "the join thread ended without an answer".into(),
                ));
            }
            Err(_) => {
                let age = device.heartbeat_age();
                let doing = what_it_was_doing(&device);
                let why = if age > STOP_STALL {
                    format!(
                        "it shows no sign of life for {:.1} s while stopping ({doing}): it is stuck, likely in a call to the scanner backend, and the scanner may not be parked",
                        age.as_secs_f64()
                    )
                } else if stopping.elapsed() > cap {
                    format!(
                        "it is still busy {:.0} s into the shutdown ({doing}); the scanner may not be parked",
                        stopping.elapsed().as_secs_f64()
                    )
                } else {
                    continue;
                };
                tracing::error!(reason = %why, "the device thread did not stop");
                return Err(DaemonError::Device(format!("did not stop: {why}")));
            }
        }
    };
    let critical = match critical {
        Some(task) => {
            task.abort();
            task.await.ok().flatten()
        }
        None => None,
    };
    tracing::info!("postfitd stopped");
    result.map(|()| StopReport {
        final_drive_v,
        critical,
    })
}

/// How long a stopping device thread may show no sign of life before the shutdown
/// gives up on it: a healthy one shows one every block (10 ms) while it parks or
/// waits for a save.
const STOP_STALL: Duration = Duration::from_secs(1);

/// What the device thread was doing, from its last status: its job's phase, or its
/// state.
fn what_it_was_doing(device: &device::DeviceHandle) -> String {
    let status = device.status();
    match &status.job {
        Some(job) => format!("job {} in phase {}", job.id, job.phase),
        None => format!("{:?}", status.state).to_lowercase(),
    }
}

/// What [`start_device`] made: the device, its thread, the data directory's lock.
struct Started {
    handle: device::DeviceHandle,
    thread: device::DeviceThread,
    lock: std::fs::File,
}

/// The blocking part of the start: the data directory and its lock, the backend, the
/// store with the saved fit and prescans, and the device thread (whose frame index
/// scans the store). Run on `spawn_blocking`.
fn start_device(
    settings: &Settings,
    scanner: Option<ScannerOverride>,
    durability: Option<Arc<dyn crate::acquisition::Durability>>,
    device_shutdown: CancellationToken,
) -> Result<Started, DaemonError> {
    let raw = &settings.raw;
    let data_dir = &settings.raw.storage.data_dir;
    std::fs::create_dir_all(data_dir)?;
    // One daemon per data directory: a second one would write the same frame ids.
    // Taken before the backend is opened: a second daemon must not take the
    // scanner (a DAQ server's one session) from the first.
    let lock_path = data_dir.join("postfitd.lock");
    let lock = std::fs::File::create(&lock_path)?;
    if lock.try_lock().is_err() {
        return Err(DaemonError::Busy(lock_path));
    }
    let scanner = match scanner.as_ref().and_then(ScannerOverride::take) {
        Some(scanner) => scanner,
        None => device::backend::build(
            &raw.device.kind,
            &raw.simulator,
            raw.device.seed,
            &raw.remote,
        )?,
    };
    let durability = durability.unwrap_or_else(|| Arc::new(crate::acquisition::OsDurability));
    let store = Arc::new(FrameStore::open_with(data_dir, durability)?);
    let fit = match store.load_state("fit") {
        Ok(Some(value)) => match serde_json::from_value::<FitRecord>(value) {
            Ok(fit) => {
                tracing::info!(order = fit.fit.order(), source = ?fit.source, locked = fit.locked, "restored the last good fit");
                Some(FitRecord {
                    restored: true,
                    ..fit
                })
            }
            Err(e) => {
                tracing::warn!(error = %e, "the saved fit is unreadable; starting without a fit");
                None
            }
        },
        Ok(None) => None,
        Err(e) => {
            tracing::warn!(error = %e, "the saved fit cannot be read; starting without a fit");
            None
        }
    };
    let prescans = restore_prescans(&store, raw.storage.prescans_kept.get());
    let config = DeviceConfig {
        clock: raw.device.clock,
        // From the backend's own sample rate, not the simulator section's.
        block_samples: settings.block_samples(scanner.info().sample_rate_hz),
        park_slew_v_per_s: raw.device.park_slew_v_per_s,
        rest_v: raw.device.rest_v,
        telemetry_rate_hz: raw.device.telemetry_rate_hz,
        event_capacity: raw.device.event_capacity,
        settings: raw.scan.clone(),
        fit,
        history: 64,
        prescans_kept: raw.storage.prescans_kept,
        prescans,
        max_slew_v_per_s: raw.device.max_slew_v_per_s,
        max_frame_bytes: raw.device.max_frame_mib << 20,
        max_message_bytes: crate::api::MESSAGE_PIXEL_BYTES,
        faults: raw.faults.clone(),
        prescan_pid: raw.device.prescan_schedule(),
        call_deadline: Duration::from_secs_f64(raw.device.call_deadline_s),
    };
    let (handle, thread) = device::spawn(scanner, config, store, device_shutdown)?;
    Ok(Started {
        handle,
        thread,
        lock,
    })
}

/// `device.envelope_map`, read off the async workers; `None` when none is set.
async fn load_envelope_map(
    settings: &Settings,
) -> Result<Option<Arc<crate::envelope_map::EnvelopeMap>>, DaemonError> {
    let Some(path) = settings.raw.device.envelope_map.clone() else {
        return Ok(None);
    };
    // The map is this scanner's when it was measured on the simulator with these
    // parameters.
    let simulator = (settings.raw.device.kind == "simulator")
        .then(|| serde_json::to_value(&settings.raw.simulator).ok())
        .flatten();
    let map = tokio::task::spawn_blocking(move || {
        crate::envelope_map::EnvelopeMap::load(&path, simulator.as_ref())
    })
    .await
    .map_err(|e| DaemonError::EnvelopeMap(format!("device.envelope_map: {e}")))?
    .map_err(DaemonError::EnvelopeMap)?;
    tracing::info!(map = %map.describe(), cells = map.cells.len(), "envelope map loaded");
    Ok(Some(Arc::new(map)))
}

/// The prescans saved by earlier sessions, oldest first, the newest `keep`; one that
/// cannot be read is skipped with a warning (GetPrescan then does not find it).
fn restore_prescans(store: &FrameStore, keep: usize) -> Vec<device::PrescanRecord> {
    let values = match store.load_prescans(keep) {
        Ok(values) => values,
        Err(e) => {
            tracing::warn!(error = %e, "the saved prescans cannot be listed; starting without them");
            return Vec::new();
        }
    };
    let prescans: Vec<device::PrescanRecord> = values
        .into_iter()
        .filter_map(|value| {
            let id = value["id"].as_str().unwrap_or("?").to_owned();
            serde_json::from_value(value)
                .map_err(|e| tracing::warn!(prescan_id = %id, error = %e, "a saved prescan is unreadable; skipping it"))
                .ok()
        })
        .collect();
    if let Some(last) = prescans.last() {
        tracing::info!(count = prescans.len(), last = %last.id, "restored the saved prescans");
    }
    prescans
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_watchdog_is_pinged_only_while_the_heartbeat_is_younger_than_half_its_interval() {
        let w = Duration::from_secs(10);
        assert!(watchdog_may_ping(Duration::from_millis(3), w));
        assert!(watchdog_may_ping(Duration::from_millis(4_999), w));
        assert!(!watchdog_may_ping(Duration::from_secs(5), w));
        assert!(!watchdog_may_ping(Duration::from_secs(3600), w));
    }

    #[test]
    fn binding_beyond_loopback_without_auth_is_warned_of_loudly() {
        let lan: std::net::SocketAddr = "0.0.0.0:50051".parse().unwrap();
        let local: std::net::SocketAddr = "127.0.0.1:50051".parse().unwrap();
        let v6: std::net::SocketAddr = "[::1]:50051".parse().unwrap();
        assert!(
            exposure_warning(lan, false, false)
                .unwrap()
                .contains("WITHOUT AUTH")
        );
        assert!(
            exposure_warning(lan, false, true)
                .unwrap()
                .contains("WITHOUT AUTH")
        );
        assert!(
            exposure_warning(lan, true, false)
                .unwrap()
                .contains("in clear")
        );
        assert_eq!(exposure_warning(lan, true, true), None);
        assert_eq!(exposure_warning(local, false, false), None);
        assert_eq!(exposure_warning(v6, false, false), None);
    }
}
