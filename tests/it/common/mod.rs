//! One helper for every integration test: the real daemon on `127.0.0.1:0` with the
//! virtual clock and a temporary data directory, and clients for it.
#![allow(dead_code)]

pub mod gsf;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

use postfit::api::pb;
use postfit::api::pb::scanner_service_client::ScannerServiceClient;
use postfit::api::pb::simulator_service_client::SimulatorServiceClient;
use postfit::config::{RawSettings, Settings};
use postfit::daemon::{DaemonError, StopReport};

/// A running daemon.
pub struct TestDaemon {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Where its metrics are served (`None` with metrics disabled).
    pub metrics_addr: Option<SocketAddr>,
    /// Its data directory.
    pub data_dir: PathBuf,
    /// Keeps a temporary data directory alive.
    _temp: Option<tempfile::TempDir>,
    shutdown: CancellationToken,
    task: JoinHandle<Result<StopReport, DaemonError>>,
}

/// A frame long enough (4096 lines at 1 line/s: 68 simulated minutes, seconds of
/// wall time) to be still running when the next calls arrive.
pub fn long_frame(raw: &mut RawSettings) {
    raw.scan.pixels = 16;
    raw.scan.lines = 4096;
    raw.scan.line_rate_hz = 1.0;
    raw.scan.refine_iterations = 0;
}

/// Small, fast scan settings: 32 × 8 pixels at 10 lines/s.
pub fn small(raw: &mut RawSettings) {
    raw.scan.pixels = 32;
    raw.scan.lines = 8;
    raw.scan.line_rate_hz = 10.0;
}

/// The test settings: loopback, port 0, the virtual clock and `data_dir`, then `tweak`.
///
/// The only generic step of a start. The starts below are plain functions that return
/// [`TestDaemon::launch`]'s one future: an `async fn` generic over `tweak` would be
/// compiled once for every closure a test passes (a hundred copies of the start).
fn test_settings(data_dir: &Path, tweak: impl FnOnce(&mut RawSettings)) -> Settings {
    let mut raw = raw_settings(data_dir);
    tweak(&mut raw);
    Settings::validate(raw).expect("valid test settings")
}

/// The test settings before validation, for a test that runs the daemon itself: every
/// listener on 127.0.0.1 port 0 (a developer's own postfitd may hold the defaults),
/// the virtual clock, `data_dir`, warnings only in the log.
pub fn raw_settings(data_dir: &Path) -> RawSettings {
    let mut raw = RawSettings::default();
    raw.server.listen = "127.0.0.1:0".into();
    raw.device.clock = postfit::device::ClockKind::Virtual;
    raw.storage.data_dir = data_dir.to_path_buf();
    raw.logging.filter = "warn".into();
    raw.metrics.listen = "127.0.0.1:0".into();
    raw
}

/// Rewrites stored frame 1's metadata with `edit`, then stores copies of it numbered
/// `numbers`, each edited too (`edit` sees each copy's id).
pub fn restamp_and_copy(
    data_dir: &Path,
    numbers: impl IntoIterator<Item = u64>,
    edit: impl Fn(&mut serde_json::Value),
) {
    let first = data_dir.join("frames/frame-000001/frame-000001.json");
    let mut meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&first).expect("frame 1")).expect("metadata");
    edit(&mut meta);
    std::fs::write(&first, meta.to_string()).expect("frame 1 rewritten");
    store_copies(data_dir, "frame-000001", numbers, edit);
}

impl TestDaemon {
    /// Starts a daemon in a fresh temporary data directory; `tweak` edits the settings.
    pub fn start(tweak: impl FnOnce(&mut RawSettings)) -> impl Future<Output = Self> {
        Self::start_with(postfit::daemon::RunOptions::default(), tweak)
    }

    /// Starts a daemon in a fresh temporary data directory with `options` (test hooks
    /// such as a gated sync); `tweak` edits the settings.
    pub fn start_with(
        options: postfit::daemon::RunOptions,
        tweak: impl FnOnce(&mut RawSettings),
    ) -> impl Future<Output = Self> {
        let temp = tempfile::tempdir().expect("temp dir");
        let settings = test_settings(temp.path(), tweak);
        Self::launch(temp.path().to_path_buf(), settings, options, Some(temp))
    }

    /// Starts a daemon on `data_dir` (kept after stop, for restart tests).
    pub fn start_in(
        data_dir: &Path,
        tweak: impl FnOnce(&mut RawSettings),
    ) -> impl Future<Output = Self> {
        Self::start_in_with(data_dir, postfit::daemon::RunOptions::default(), tweak)
    }

    /// Starts a daemon on `data_dir` with `options`.
    pub fn start_in_with(
        data_dir: &Path,
        options: postfit::daemon::RunOptions,
        tweak: impl FnOnce(&mut RawSettings),
    ) -> impl Future<Output = Self> {
        let settings = test_settings(data_dir, tweak);
        Self::launch(data_dir.to_path_buf(), settings, options, None)
    }

    /// Starts the daemon with `settings` on `data_dir`; `temp` is the temporary data
    /// directory it keeps alive, if any.
    async fn launch(
        data_dir: PathBuf,
        settings: Settings,
        options: postfit::daemon::RunOptions,
        temp: Option<tempfile::TempDir>,
    ) -> Self {
        // Bind first: the port is known and the server is ready when `run` starts.
        let listener = tokio::net::TcpListener::bind(settings.listen)
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let shutdown = CancellationToken::new();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(postfit::daemon::run_with(
            settings,
            listener,
            shutdown.clone(),
            move |serving: &postfit::daemon::Serving| {
                let _ = ready_tx.send(serving.metrics_addr);
            },
            options,
        ));
        let metrics_addr = ready_rx.await.expect("daemon ready");
        Self {
            addr,
            metrics_addr,
            data_dir,
            _temp: temp,
            shutdown,
            task,
        }
    }

    /// A channel to the daemon.
    pub async fn channel(&self) -> Channel {
        Channel::from_shared(format!("http://{}", self.addr))
            .expect("uri")
            .connect()
            .await
            .expect("connect")
    }

    /// A ScannerService client.
    pub async fn scanner(&self) -> ScannerServiceClient<Channel> {
        ScannerServiceClient::new(self.channel().await)
    }

    /// A SimulatorService client.
    pub async fn simulator(&self) -> SimulatorServiceClient<Channel> {
        SimulatorServiceClient::new(self.channel().await)
    }

    /// Shuts the daemon down and waits for it; returns how it stopped.
    pub async fn stop(self) -> StopReport {
        self.shutdown.cancel();
        self.task
            .await
            .expect("daemon task")
            .expect("daemon stopped cleanly")
    }

    /// Waits for the daemon to stop by itself (a CRITICAL fault under
    /// `faults.exit_on_critical`), at most a minute.
    pub async fn stopped_by_itself(self) -> StopReport {
        tokio::time::timeout(std::time::Duration::from_secs(60), self.task)
            .await
            .expect("the daemon did not stop by itself within a minute")
            .expect("daemon task")
            .expect("daemon stopped cleanly")
    }

    /// Shuts down, keeping the data directory (returned) for a restart.
    pub async fn stop_keep(mut self) -> (StopReport, Option<tempfile::TempDir>) {
        let temp = self._temp.take();
        (self.stop().await, temp)
    }
}

/// Runs a frame to its end (following WatchStatus, no sleeps) and returns the frame.
pub async fn frame(client: &mut ScannerServiceClient<Channel>) -> pb::Frame {
    let mut events = client
        .watch_status(pb::WatchStatusRequest {})
        .await
        .expect("watch")
        .into_inner();
    let job = client
        .start_frame(pb::StartFrameRequest::default())
        .await
        .expect("start frame")
        .into_inner();
    let job = wait_job(&mut events, &job.id).await;
    assert_eq!(
        job.state,
        pb::JobState::Done as i32,
        "frame job failed: {}",
        job.error
    );
    client
        .get_frame(pb::GetFrameRequest {
            id: job.frame_id,
            include_pixels: false,
        })
        .await
        .expect("get frame")
        .into_inner()
}

/// Longest any test waits for a job: a bug fails the test instead of hanging CI.
pub const JOB_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(120);

/// Reads status events until job `id` ends; returns its final record.
pub async fn wait_job(events: &mut tonic::Streaming<pb::StatusEvent>, id: &str) -> pb::Job {
    tokio::time::timeout(JOB_TIMEOUT, wait_job_forever(events, id))
        .await
        .unwrap_or_else(|_| panic!("job {id} did not end within {JOB_TIMEOUT:?}"))
}

async fn wait_job_forever(events: &mut tonic::Streaming<pb::StatusEvent>, id: &str) -> pb::Job {
    while let Some(event) = events.message().await.expect("status stream") {
        if event.kind == pb::EventKind::JobEnded as i32
            && let Some(job) = event.status.and_then(|s| s.job)
            && job.id == id
        {
            return job;
        }
    }
    panic!("status stream ended before job {id} did");
}

/// Subscribes to WatchStatus, then starts a frame (or a prescan): nothing of the job
/// is missed. Returns the event stream and the job as accepted.
pub async fn start_watched(
    client: &mut ScannerServiceClient<Channel>,
    frame: bool,
) -> (tonic::Streaming<pb::StatusEvent>, pb::Job) {
    let events = client
        .watch_status(pb::WatchStatusRequest {})
        .await
        .expect("watch")
        .into_inner();
    let job = if frame {
        client.start_frame(pb::StartFrameRequest::default()).await
    } else {
        client
            .start_prescan(pb::StartPrescanRequest::default())
            .await
    }
    .expect("start the job")
    .into_inner();
    (events, job)
}

/// Starts a frame (or a prescan) and follows WatchStatus to the job's end; returns
/// its final record.
pub async fn run_job(client: &mut ScannerServiceClient<Channel>, frame: bool) -> pb::Job {
    let (mut events, job) = start_watched(client, frame).await;
    wait_job(&mut events, &job.id).await
}

/// Starts a frame in `mode` (StartFrame's override) and follows WatchStatus to the
/// job's end; returns its final record.
pub async fn run_frame_in(
    client: &mut ScannerServiceClient<Channel>,
    mode: pb::DriveMode,
) -> pb::Job {
    let mut events = client
        .watch_status(pb::WatchStatusRequest {})
        .await
        .expect("watch")
        .into_inner();
    let job = client
        .start_frame(pb::StartFrameRequest {
            drive_mode: mode as i32,
            ..Default::default()
        })
        .await
        .expect("start the frame")
        .into_inner();
    wait_job(&mut events, &job.id).await
}

/// Stores copies of frame `template`'s metadata (a stopped daemon's) as frames
/// `numbers`, each edited by `edit` after its id is set: only the metadata file, all
/// that the frame index reads at start, so a restarted daemon lists them (their
/// GSF files are absent: GetFrame with pixels would be DATA_LOSS). For many frames
/// fast.
pub fn store_copies(
    data_dir: &Path,
    template: &str,
    numbers: impl IntoIterator<Item = u64>,
    edit: impl Fn(&mut serde_json::Value),
) {
    let frames = data_dir.join("frames");
    let text = std::fs::read_to_string(frames.join(template).join(format!("{template}.json")))
        .expect("the template's metadata");
    let mut meta: serde_json::Value = serde_json::from_str(&text).expect("metadata");
    for n in numbers {
        let id = format!("frame-{n:06}");
        meta["id"] = id.clone().into();
        edit(&mut meta);
        let dir = frames.join(&id);
        std::fs::create_dir(&dir).expect("frame dir");
        std::fs::write(dir.join(format!("{id}.json")), meta.to_string()).expect("metadata");
    }
}

/// Holds every sync of a file in a frame's temporary directory until opened; other
/// syncs (the fit, directories) pass.
#[derive(Debug, Default)]
pub struct SyncGate {
    /// (syncs that reached the gate, open).
    state: std::sync::Mutex<(u32, bool)>,
    changed: std::sync::Condvar,
}

impl SyncGate {
    /// Whether `path` is a file being written into a frame's temporary directory.
    fn holds(path: &Path) -> bool {
        path.parent()
            .and_then(Path::file_name)
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with(".tmp-frame-"))
    }

    /// Waits (bounded) until a sync is held at the gate.
    pub fn wait_held(&self, timeout: std::time::Duration) -> bool {
        let state = self.state.lock().unwrap();
        let (state, _) = self
            .changed
            .wait_timeout_while(state, timeout, |(held, _)| *held == 0)
            .unwrap();
        state.0 > 0
    }

    pub fn open(&self) {
        self.state.lock().unwrap().1 = true;
        self.changed.notify_all();
    }
}

impl postfit::acquisition::Durability for SyncGate {
    fn sync_file(&self, file: &std::fs::File, path: &Path) -> std::io::Result<()> {
        if Self::holds(path) {
            let mut state = self.state.lock().unwrap();
            state.0 += 1;
            self.changed.notify_all();
            // Bounded: a test that never opens fails instead of hanging.
            let (state, timeout) = self
                .changed
                .wait_timeout_while(state, JOB_TIMEOUT, |(_, open)| !*open)
                .unwrap();
            drop(state);
            assert!(!timeout.timed_out(), "the test never opened the gate");
        }
        postfit::acquisition::OsDurability.sync_file(file, path)
    }

    fn sync_dir(&self, dir: &Path) -> std::io::Result<()> {
        postfit::acquisition::OsDurability.sync_dir(dir)
    }
}
