//! `postfit-sim load`: the daemon's streams and unary calls under load (DESIGN §6,
//! issue #4), measured against the real daemon ([`postfit::daemon::run`]) started
//! in-process on loopback.
//!
//! Two measurements:
//!
//! 1. **Frames under stream load.** A frame (or several) with no extra load, then on
//!    a fresh daemon the same frames while `streams` clients read `WatchStatus` and
//!    one more client opens `WatchStatus` and `WatchTelemetry` and never reads. Both
//!    on the real-time clock (frame wall time and the device's worst lateness against
//!    its schedule) and on the virtual clock (frame wall time under CPU contention).
//! 2. **`GetStatus` latency** from `status_clients` clients, each on its own
//!    connection and paced with [`tokio::time::interval`], on an idle daemon and
//!    (optionally) while a real-time frame runs.
//!
//! Every daemon gets a fresh temporary data directory and its own tokio runtime on
//! its own thread (as `postfitd` has one), so that the clients, which run on the
//! caller's runtime, are scheduled apart from the server as separate processes would
//! be; on a small machine they still share the cores. Every wait is bounded: a hung
//! daemon or client ends the run with an error, never a hang.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail, ensure};
use serde::Serialize;
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use tonic::transport::{Channel, Endpoint};

use postfit::config::{RawSettings, Settings};
use postfit::device::ClockKind;
use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

/// The DESIGN §6 bound on the frame time under stream load, % of the unloaded one.
pub const FRAME_TIME_TARGET_PCT: f64 = 5.0;
/// The DESIGN §6 bound on the p99 `GetStatus` latency, ms.
pub const STATUS_P99_TARGET_MS: f64 = 5.0;
/// Longest one `GetStatus` of the latency run may take before it counts as an error.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(1);
/// Longest a connection or a stream's first message may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(10);
/// Longest a daemon may take to start or to stop.
const DAEMON_TIMEOUT: Duration = Duration::from_secs(60);
/// How long readers get, after the monitor saw the last frame end, to see it too.
const DRAIN: Duration = Duration::from_secs(5);

/// The scan of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameSize {
    /// Pixels per line.
    pub pixels: u32,
    /// Lines per frame.
    pub lines: u32,
    /// Lines per second.
    pub line_rate_hz: f64,
}

impl std::fmt::Display for FrameSize {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} × {} @ {} lines/s",
            self.pixels, self.lines, self.line_rate_hz
        )
    }
}

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadConfig {
    /// The frame on the real-time clock.
    pub realtime_frame: FrameSize,
    /// Frames per real-time scenario (the same daemon, one after another).
    pub realtime_frames: usize,
    /// The frame on the virtual clock.
    pub virtual_frame: FrameSize,
    /// Frames per virtual-clock scenario.
    pub virtual_frames: usize,
    /// Run the real-time frame scenarios.
    pub realtime: bool,
    /// Run the virtual-clock frame scenarios.
    pub virtual_clock: bool,
    /// `WatchStatus` readers in the loaded scenarios.
    pub streams: usize,
    /// HTTP/2 connections the readers share, round robin (`streams` = one each).
    pub connections: usize,
    /// Add the client that opens `WatchStatus` and `WatchTelemetry` and never reads.
    pub stalled: bool,
    /// The stalled client's HTTP/2 stream and connection window, bytes: how much
    /// its transport takes in before the daemon's side backs up.
    pub stalled_window_bytes: u32,
    /// Run the `GetStatus` latency scenarios.
    pub status: bool,
    /// Also measure `GetStatus` while a real-time frame runs.
    pub status_during_frame: bool,
    /// `GetStatus` clients, one connection each.
    pub status_clients: usize,
    /// `GetStatus` requests per second over all clients.
    pub status_rate_hz: f64,
    /// Measured seconds of the `GetStatus` run.
    pub status_duration_s: f64,
    /// Unmeasured seconds before it, at the same pace.
    pub status_warmup_s: f64,
    /// The simulator's seed.
    pub seed: u64,
    /// Longest any one frame (or the latency run) may take, s.
    pub timeout_s: f64,
}

impl Default for LoadConfig {
    fn default() -> Self {
        Self {
            realtime_frame: FrameSize {
                pixels: 64,
                lines: 32,
                line_rate_hz: 10.0,
            },
            realtime_frames: 1,
            virtual_frame: FrameSize {
                pixels: 256,
                lines: 256,
                line_rate_hz: 4.0,
            },
            virtual_frames: 5,
            realtime: true,
            virtual_clock: true,
            streams: 200,
            connections: 200,
            stalled: true,
            stalled_window_bytes: 65_535,
            status: true,
            status_during_frame: true,
            status_clients: 8,
            status_rate_hz: 1000.0,
            status_duration_s: 10.0,
            status_warmup_s: 1.0,
            seed: 1,
            timeout_s: 120.0,
        }
    }
}

impl LoadConfig {
    /// Checks every value, naming the flag of `postfit-sim load` that sets it.
    ///
    /// # Errors
    /// The first value out of range.
    pub fn validate(&self) -> Result<()> {
        for (flag, n) in [
            ("--realtime-frames", self.realtime_frames),
            ("--virtual-frames", self.virtual_frames),
            ("--status-clients", self.status_clients),
        ] {
            ensure!((1..=1000).contains(&n), "{flag} must be 1 to 1000, got {n}");
        }
        ensure!(
            self.streams <= 10_000,
            "--streams must be 0 to 10000, got {}",
            self.streams
        );
        ensure!(
            self.streams == 0 || (1..=self.streams).contains(&self.connections),
            "--connections must be 1 to --streams ({}), got {}",
            self.streams,
            self.connections
        );
        ensure!(
            self.stalled_window_bytes >= 65_535,
            "--stalled-window must be at least 65535 bytes (the HTTP/2 minimum default), got {}",
            self.stalled_window_bytes
        );
        for (flag, v, lo) in [
            ("--status-rate", self.status_rate_hz, 0.0),
            ("--status-duration-s", self.status_duration_s, 0.0),
            ("--timeout-s", self.timeout_s, 0.0),
        ] {
            ensure!(
                v.is_finite() && v > lo && v <= 1e6,
                "{flag} must be a number > 0 (at most 1e6), got {v}"
            );
        }
        ensure!(
            self.status_warmup_s.is_finite() && (0.0..=600.0).contains(&self.status_warmup_s),
            "--status-warmup-s must be 0 to 600, got {}",
            self.status_warmup_s
        );
        let per_client = self.status_rate_hz / self.status_clients as f64;
        ensure!(
            per_client * self.status_duration_s <= 10_000_000.0,
            "--status-rate × --status-duration-s is over 10 million requests a client"
        );
        // The frames are checked by the daemon's own settings validation.
        for (flag, frame) in [
            ("--realtime-*", self.realtime_frame),
            ("--virtual-*", self.virtual_frame),
        ] {
            let raw = self.raw(ClockKind::Virtual, frame, PathBuf::from("."));
            Settings::validate(raw).with_context(|| format!("the frame of {flag} ({frame})"))?;
        }
        Ok(())
    }

    /// The daemon's settings: loopback, metrics on a free port, `frame`.
    fn raw(&self, clock: ClockKind, frame: FrameSize, data_dir: PathBuf) -> RawSettings {
        let mut raw = RawSettings::default();
        raw.server.listen = "127.0.0.1:0".into();
        raw.server.max_streams = raw.server.max_streams.max(self.streams + 16);
        raw.metrics.listen = "127.0.0.1:0".into();
        raw.device.clock = clock;
        raw.device.seed = self.seed;
        raw.storage.data_dir = data_dir;
        raw.scan.pixels = frame.pixels;
        raw.scan.lines = frame.lines;
        raw.scan.line_rate_hz = frame.line_rate_hz;
        raw
    }
}

// ------------------------------------------------------------------ results

/// One frame of a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameTiming {
    /// Wall time from sending `StartFrame` to the monitor's `JOB_ENDED`, s.
    pub wall_s: f64,
    /// Device time of the frame job, prescan included (`Frame.duration_s`), s.
    pub device_s: f64,
    /// Device time of its prescan + fit + refinement, s.
    pub prescan_device_s: f64,
}

/// What the `WatchStatus` readers of a loaded scenario saw.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReaderSummary {
    /// Readers.
    pub readers: usize,
    /// HTTP/2 connections they shared.
    pub connections: usize,
    /// Events (after the snapshot) the monitor, the control client's own stream, saw
    /// during the frames: what every reader should see.
    pub monitor_events: u64,
    /// Fewest events one reader received.
    pub events_min: u64,
    /// Median events per reader.
    pub events_median: u64,
    /// Most events one reader received.
    pub events_max: u64,
    /// Readers that were told `lagged > 0` at least once.
    pub readers_lagged: usize,
    /// Sum of the `lagged` counts over all readers.
    pub lagged_total: u64,
    /// Readers that did not see every frame's `JOB_ENDED`.
    pub readers_missed_end: usize,
    /// How much later than the monitor a reader saw a frame's `JOB_ENDED`: median
    /// over readers and frames, ms (negative: earlier).
    pub end_delay_p50_ms: f64,
    /// Likewise, the worst, ms.
    pub end_delay_max_ms: f64,
}

/// What became of the client that never read. After the frames it starts reading;
/// a prescan is then run so that fresh messages follow its gap and carry the count
/// of those the daemon dropped for it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StalledSummary {
    /// Its HTTP/2 window, bytes.
    pub window_bytes: u32,
    /// Status streams open while the frames ran (the daemon's metrics): the readers,
    /// the monitor and the stalled one.
    pub open_status_streams: u64,
    /// Telemetry streams open while the frames ran.
    pub open_telemetry_streams: u64,
    /// Status events it received on waking (buffered, then the prescan's).
    pub status_received: u64,
    /// The `lagged` counts it was told on its status stream: events dropped for it.
    pub status_lagged: u64,
    /// Telemetry batches it received on waking.
    pub telemetry_received: u64,
    /// The `lagged` counts it was told on its telemetry stream.
    pub telemetry_lagged: u64,
}

/// One frame scenario: a fresh daemon, its frames, its lateness.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameRun {
    /// `realtime` or `virtual`.
    pub clock: String,
    /// `none` or `streams`.
    pub load: String,
    /// The frame.
    pub frame: FrameSize,
    /// Each frame.
    pub frames: Vec<FrameTiming>,
    /// Median frame wall time, s.
    pub wall_median_s: f64,
    /// Shortest, s.
    pub wall_min_s: f64,
    /// Longest, s.
    pub wall_max_s: f64,
    /// The device's worst lateness since start before the first frame, s.
    pub max_lateness_before_s: f64,
    /// The device's worst lateness since start after the last frame, s.
    pub max_lateness_s: f64,
    /// The pacing block, ms (a block later than this would underrun a
    /// double-buffered DAQ).
    pub block_ms: f64,
    /// The readers, in a loaded run.
    pub readers: Option<ReaderSummary>,
    /// The stalled client, in a loaded run with one.
    pub stalled: Option<StalledSummary>,
}

/// Latency percentiles, ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// 99.9th percentile.
    pub p999_ms: f64,
    /// Worst.
    pub max_ms: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles of `ns` (sorted in place); zeros when empty.
    fn of(ns: &mut [u64]) -> Self {
        ns.sort_unstable();
        let at = |p: f64| -> f64 {
            if ns.is_empty() {
                return 0.0;
            }
            let rank = ((p * ns.len() as f64).ceil() as usize).clamp(1, ns.len());
            ns[rank - 1] as f64 * 1e-6
        };
        Self {
            p50_ms: at(0.50),
            p90_ms: at(0.90),
            p99_ms: at(0.99),
            p999_ms: at(0.999),
            max_ms: at(1.0),
        }
    }
}

/// One `GetStatus` latency scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StatusRun {
    /// `idle` or `realtime_frame` (a real-time frame runs throughout).
    pub during: String,
    /// Clients, one connection each.
    pub clients: usize,
    /// Requests per second asked for, over all clients.
    pub target_rate_hz: f64,
    /// Measured seconds (after the warm-up).
    pub duration_s: f64,
    /// Requests the pacing asked for in the measured window (rate × duration).
    pub scheduled: u64,
    /// Requests sent in the measured window.
    pub requests: u64,
    /// Of those, answered with an error or not within the request timeout (1 s).
    pub errors: u64,
    /// Requests not sent because their client already had 256 unanswered.
    pub skipped: u64,
    /// Answered requests per second of measured wall time.
    pub achieved_rate_hz: f64,
    /// Latency from sending a request to its answer.
    pub latency: Percentiles,
    /// Latency from the time the request was due by the pacing (adds the timer's and
    /// the client runtime's delay in sending it).
    pub latency_from_schedule: Percentiles,
    /// The device's worst lateness since start at the end (a frame runs in
    /// `realtime_frame`), s.
    pub max_lateness_s: f64,
}

/// A figure against its DESIGN §6 target.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// What is compared.
    pub what: String,
    /// The measured value.
    pub value: f64,
    /// Its unit.
    pub unit: String,
    /// The target, in words.
    pub target: String,
    /// Whether it was met.
    pub met: bool,
}

/// Everything measured, as rows (one JSON object a line, with a `table` field).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "table", rename_all = "snake_case")]
pub enum LoadRow {
    /// A frame scenario.
    #[serde(rename = "load_frame")]
    Frame(FrameRun),
    /// A `GetStatus` latency scenario.
    #[serde(rename = "load_status")]
    Status(StatusRun),
    /// A figure against its target.
    #[serde(rename = "load_check")]
    Check(Check),
}

// ------------------------------------------------------------------ daemon

/// A temporary data directory, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Result<Self> {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let path =
            std::env::temp_dir().join(format!("postfit-load-{}-{n}-{tag}", std::process::id()));
        if path.exists() {
            std::fs::remove_dir_all(&path)
                .with_context(|| format!("removing the stale {}", path.display()))?;
        }
        std::fs::create_dir_all(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok(Self(path))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The real daemon on its own runtime and thread.
struct BenchDaemon {
    addr: SocketAddr,
    metrics_addr: Option<SocketAddr>,
    block_ms: f64,
    shutdown: CancellationToken,
    thread: Option<std::thread::JoinHandle<Result<(), String>>>,
    _dir: TempDir,
}

impl BenchDaemon {
    async fn start(config: &LoadConfig, clock: ClockKind, frame: FrameSize) -> Result<Self> {
        let dir = TempDir::new(match clock {
            ClockKind::Realtime => "realtime",
            ClockKind::Virtual => "virtual",
        })?;
        let settings = Settings::validate(config.raw(clock, frame, dir.0.clone()))?;
        let block_ms = settings.raw.device.block_ms;
        let shutdown = CancellationToken::new();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let token = shutdown.clone();
        let thread = std::thread::Builder::new()
            .name("postfitd".into())
            .spawn(move || -> Result<(), String> {
                let runtime = tokio::runtime::Builder::new_multi_thread()
                    .enable_all()
                    .thread_name("postfitd-worker")
                    .build()
                    .map_err(|e| format!("the daemon's runtime: {e}"))?;
                runtime.block_on(async move {
                    let listener = tokio::net::TcpListener::bind(settings.listen)
                        .await
                        .map_err(|e| format!("binding {}: {e}", settings.listen))?;
                    let addr = listener.local_addr().map_err(|e| e.to_string())?;
                    postfit::daemon::run(settings, listener, token, move |serving| {
                        let _ = ready_tx.send((addr, serving.metrics_addr));
                    })
                    .await
                    .map(|_| ())
                    .map_err(|e| e.to_string())
                })
            })
            .context("starting the daemon's thread")?;
        let mut daemon = Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 0)),
            metrics_addr: None,
            block_ms,
            shutdown,
            thread: Some(thread),
            _dir: dir,
        };
        match tokio::time::timeout(DAEMON_TIMEOUT, ready_rx).await {
            Ok(Ok((addr, metrics_addr))) => {
                daemon.addr = addr;
                daemon.metrics_addr = metrics_addr;
                Ok(daemon)
            }
            Ok(Err(_)) => {
                // It stopped before it was ready: say why.
                let why = daemon.join().await.err().unwrap_or_default();
                bail!("the daemon did not start: {why}")
            }
            Err(_) => bail!("the daemon did not start within {DAEMON_TIMEOUT:?}"),
        }
    }

    /// Stops the daemon and waits (bounded) for its thread.
    async fn stop(mut self) -> Result<()> {
        self.shutdown.cancel();
        self.join().await.map_err(|e| anyhow!("the daemon: {e}"))
    }

    async fn join(&mut self) -> Result<(), String> {
        let Some(thread) = self.thread.take() else {
            return Ok(());
        };
        let joined = tokio::time::timeout(
            DAEMON_TIMEOUT,
            tokio::task::spawn_blocking(|| thread.join()),
        )
        .await;
        match joined {
            Ok(Ok(Ok(result))) => result,
            Ok(Ok(Err(_))) => Err("its thread panicked".into()),
            Ok(Err(e)) => Err(e.to_string()),
            Err(_) => Err(format!("it did not stop within {DAEMON_TIMEOUT:?}")),
        }
    }

    async fn channel(&self) -> Result<Channel> {
        connect(self.addr, None).await
    }

    /// Scrapes `GET /metrics` (plain HTTP/1.1 over a TCP socket; bounded).
    async fn metrics(&self) -> Result<String> {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let addr = self.metrics_addr.context("the daemon serves no metrics")?;
        let scrape = async {
            let mut socket = tokio::net::TcpStream::connect(addr).await?;
            socket
                .write_all(b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
                .await?;
            let mut body = Vec::new();
            socket.read_to_end(&mut body).await?;
            anyhow::Ok(String::from_utf8_lossy(&body).into_owned())
        };
        tokio::time::timeout(CONNECT_TIMEOUT, scrape)
            .await
            .context("scraping the metrics timed out")?
    }
}

impl Drop for BenchDaemon {
    fn drop(&mut self) {
        // On an error path: the daemon stops; its thread is left to end on its own.
        self.shutdown.cancel();
    }
}

/// The value of the sample whose line starts with `series ` (0 when absent).
fn metric(text: &str, series: &str) -> u64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .map_or(0, |v| v as u64)
}

/// A channel to `addr`, with `window` as its HTTP/2 stream and connection window.
async fn connect(addr: SocketAddr, window: Option<u32>) -> Result<Channel> {
    let mut endpoint = Endpoint::from_shared(format!("http://{addr}"))?
        .connect_timeout(CONNECT_TIMEOUT)
        .tcp_nodelay(true);
    if let Some(w) = window {
        endpoint = endpoint
            .initial_stream_window_size(w)
            .initial_connection_window_size(w);
    }
    tokio::time::timeout(CONNECT_TIMEOUT, endpoint.connect())
        .await
        .with_context(|| format!("connecting to {addr} timed out"))?
        .with_context(|| format!("connecting to {addr}"))
}

/// A unary call, bounded by `limit`.
async fn call<T>(
    limit: Duration,
    what: &str,
    fut: impl std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>,
) -> Result<T> {
    match tokio::time::timeout(limit, fut).await {
        Ok(Ok(r)) => Ok(r.into_inner()),
        Ok(Err(status)) => Err(anyhow!("{what}: {}: {}", status.code(), status.message())),
        Err(_) => Err(anyhow!("{what}: no answer within {limit:?}")),
    }
}

/// Opens `WatchStatus` and reads its snapshot.
async fn watch(
    client: &mut ScannerServiceClient<Channel>,
) -> Result<tonic::Streaming<pb::StatusEvent>> {
    let mut stream = call(
        CONNECT_TIMEOUT,
        "WatchStatus",
        client.watch_status(pb::WatchStatusRequest {}),
    )
    .await?;
    let first = tokio::time::timeout(CONNECT_TIMEOUT, stream.message())
        .await
        .context("WatchStatus: no snapshot in time")??
        .context("WatchStatus ended before its snapshot")?;
    ensure!(
        first.kind == pb::EventKind::Snapshot as i32,
        "WatchStatus: the first message is not the snapshot"
    );
    Ok(stream)
}

/// The device's worst lateness since start, s.
async fn lateness(client: &mut ScannerServiceClient<Channel>) -> Result<f64> {
    let status = call(
        CONNECT_TIMEOUT,
        "GetStatus",
        client.get_status(pb::GetStatusRequest {}),
    )
    .await?;
    Ok(status.max_lateness_s)
}

/// Reads `events` until job `id` ends; returns the job and the events read.
async fn wait_job(
    events: &mut tonic::Streaming<pb::StatusEvent>,
    id: &str,
    limit: Duration,
) -> Result<(pb::Job, u64)> {
    let wait = async {
        let mut n = 0u64;
        while let Some(event) = events.message().await? {
            n += 1;
            if event.kind == pb::EventKind::JobEnded as i32
                && let Some(job) = event.status.and_then(|s| s.job)
                && job.id == id
            {
                return Ok((job, n));
            }
        }
        bail!("the status stream ended before job {id} did")
    };
    tokio::time::timeout(limit, wait)
        .await
        .with_context(|| format!("job {id} did not end within {limit:?}"))?
}

/// Runs `n` frames one after another; returns their timings, the events the monitor
/// saw, and the instant it saw each frame end.
async fn run_frames(
    client: &mut ScannerServiceClient<Channel>,
    monitor: &mut tonic::Streaming<pb::StatusEvent>,
    n: usize,
    limit: Duration,
) -> Result<(Vec<FrameTiming>, u64, Vec<Instant>)> {
    let mut timings = Vec::with_capacity(n);
    let mut ends = Vec::with_capacity(n);
    let mut events = 0;
    for _ in 0..n {
        let t0 = Instant::now();
        let job = call(
            CONNECT_TIMEOUT,
            "StartFrame",
            client.start_frame(pb::StartFrameRequest::default()),
        )
        .await?;
        let (job, seen) = wait_job(monitor, &job.id, limit).await?;
        let t1 = Instant::now();
        events += seen;
        ends.push(t1);
        ensure!(
            job.state == pb::JobState::Done as i32,
            "frame job {} did not finish: {}",
            job.id,
            job.error
        );
        let frame = call(
            CONNECT_TIMEOUT,
            "GetFrame",
            client.get_frame(pb::GetFrameRequest {
                id: job.frame_id.clone(),
                include_pixels: false,
            }),
        )
        .await?;
        timings.push(FrameTiming {
            wall_s: (t1 - t0).as_secs_f64(),
            device_s: frame.duration_s,
            prescan_device_s: frame.prescan_duration_s,
        });
    }
    Ok((timings, events, ends))
}

/// What one `WatchStatus` reader saw.
struct ReaderStats {
    events: u64,
    lagged_total: u64,
    lagged_messages: u64,
    ends: Vec<Instant>,
}

/// A reader: opens `WatchStatus`, says it is ready, reads every event until it has
/// seen `frames` frame jobs end or `stop` fires.
async fn reader(
    channel: Channel,
    ready: tokio::sync::mpsc::Sender<()>,
    frames: usize,
    stop: CancellationToken,
) -> Result<ReaderStats> {
    let mut client = ScannerServiceClient::new(channel);
    let mut stream = watch(&mut client).await?;
    ready.send(()).await.ok();
    drop(ready);
    let mut stats = ReaderStats {
        events: 0,
        lagged_total: 0,
        lagged_messages: 0,
        ends: Vec::with_capacity(frames),
    };
    while stats.ends.len() < frames {
        tokio::select! {
            message = stream.message() => {
                let Some(event) = message.context("WatchStatus")? else {
                    bail!("WatchStatus ended early");
                };
                stats.events += 1;
                if event.lagged > 0 {
                    stats.lagged_total += event.lagged;
                    stats.lagged_messages += 1;
                }
                if event.kind == pb::EventKind::JobEnded as i32
                    && event.status.and_then(|s| s.job).is_some_and(|j| j.kind == pb::JobKind::Frame as i32)
                {
                    stats.ends.push(Instant::now());
                }
            }
            () = stop.cancelled() => break,
        }
    }
    Ok(stats)
}

fn median(sorted: &[f64]) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

fn clock_name(clock: ClockKind) -> &'static str {
    match clock {
        ClockKind::Realtime => "realtime",
        ClockKind::Virtual => "virtual",
    }
}

/// The stalled client reads at last: everything buffered for it, then, while a
/// prescan makes fresh messages, the `lagged` counts they carry. Ends when the
/// prescan has ended and its telemetry has been quiet for a second.
async fn wake_stalled(
    control: &mut ScannerServiceClient<Channel>,
    status: &mut tonic::Streaming<pb::StatusEvent>,
    telemetry: &mut tonic::Streaming<pb::TelemetryBatch>,
    limit: Duration,
) -> Result<StalledSummary> {
    let mut summary = StalledSummary {
        window_bytes: 0,
        open_status_streams: 0,
        open_telemetry_streams: 0,
        status_received: 0,
        status_lagged: 0,
        telemetry_received: 0,
        telemetry_lagged: 0,
    };
    let job = call(
        CONNECT_TIMEOUT,
        "StartPrescan",
        control.start_prescan(pb::StartPrescanRequest::default()),
    )
    .await?;
    let read = async {
        let mut ended = false;
        loop {
            tokio::select! {
                message = status.message(), if !ended => {
                    let event = message.context("stalled WatchStatus")?.context("stalled WatchStatus ended")?;
                    summary.status_received += 1;
                    summary.status_lagged += event.lagged;
                    if event.kind == pb::EventKind::JobEnded as i32
                        && event.status.and_then(|s| s.job).is_some_and(|j| j.id == job.id)
                    {
                        ended = true;
                    }
                }
                message = tokio::time::timeout(Duration::from_secs(1), telemetry.message()) => {
                    match message {
                        Ok(message) => {
                            let batch = message.context("stalled WatchTelemetry")?.context("stalled WatchTelemetry ended")?;
                            summary.telemetry_received += 1;
                            summary.telemetry_lagged += batch.lagged;
                        }
                        Err(_) if ended => return anyhow::Ok(()),
                        Err(_) => {}
                    }
                }
            }
        }
    };
    tokio::time::timeout(limit, read)
        .await
        .context("the stalled client's streams did not drain in time")??;
    Ok(summary)
}

/// One frame scenario on a fresh daemon: `streams` readers (0 = no load) and the
/// stalled client when `stalled`.
async fn frame_scenario(
    config: &LoadConfig,
    clock: ClockKind,
    frame: FrameSize,
    frames: usize,
    streams: usize,
    stalled: bool,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<FrameRun> {
    let loaded = streams > 0 || stalled;
    progress(&format!(
        "load: {} clock, {frame}, {frames} frame(s), {}",
        clock_name(clock),
        if loaded {
            format!(
                "{streams} WatchStatus readers{}",
                if stalled { " + 1 stalled client" } else { "" }
            )
        } else {
            "no extra load".into()
        }
    ));
    let limit = Duration::from_secs_f64(config.timeout_s);
    let daemon = BenchDaemon::start(config, clock, frame).await?;
    let mut control = ScannerServiceClient::new(daemon.channel().await?);
    let mut monitor = watch(&mut control).await?;

    // The stalled client: its own connection, a small window, never read.
    let mut stalled_streams = None;
    if stalled {
        let channel = connect(daemon.addr, Some(config.stalled_window_bytes)).await?;
        let mut client = ScannerServiceClient::new(channel);
        let status = call(
            CONNECT_TIMEOUT,
            "stalled WatchStatus",
            client.watch_status(pb::WatchStatusRequest {}),
        )
        .await?;
        let telemetry = call(
            CONNECT_TIMEOUT,
            "stalled WatchTelemetry",
            client.watch_telemetry(pb::WatchTelemetryRequest { rate_hz: 0.0 }),
        )
        .await?;
        stalled_streams = Some((client, status, telemetry));
    }

    // The readers: every one has its snapshot before the first frame starts.
    let stop = CancellationToken::new();
    let mut readers = JoinSet::new();
    if streams > 0 {
        let connections = config.connections.min(streams);
        let mut channels = Vec::with_capacity(connections);
        for _ in 0..connections {
            channels.push(daemon.channel().await?);
        }
        let (ready_tx, mut ready_rx) = tokio::sync::mpsc::channel(streams);
        for i in 0..streams {
            readers.spawn(reader(
                channels[i % connections].clone(),
                ready_tx.clone(),
                frames,
                stop.clone(),
            ));
        }
        drop(ready_tx);
        let all_ready = async {
            for _ in 0..streams {
                if ready_rx.recv().await.is_none() {
                    return false;
                }
            }
            true
        };
        match tokio::time::timeout(limit, all_ready).await {
            Ok(true) => {}
            Ok(false) => {
                // A reader failed before it was ready: its error says why.
                while let Some(joined) = readers.join_next().await {
                    joined??;
                }
                bail!("a reader ended before it was ready");
            }
            Err(_) => bail!("the readers were not all streaming within {limit:?}"),
        }
    }
    let metrics_before = if stalled {
        Some(daemon.metrics().await?)
    } else {
        None
    };

    let max_lateness_before_s = lateness(&mut control).await?;
    let (timings, monitor_events, monitor_ends) =
        run_frames(&mut control, &mut monitor, frames, limit).await?;
    let max_lateness_s = lateness(&mut control).await?;

    // The readers should have seen the last frame end by now, or within the drain.
    let mut stats = Vec::with_capacity(streams);
    let drain = async {
        while let Some(joined) = readers.join_next().await {
            stats.push(joined);
        }
    };
    if tokio::time::timeout(DRAIN, drain).await.is_err() {
        stop.cancel();
        let rest = async {
            while let Some(joined) = readers.join_next().await {
                stats.push(joined);
            }
        };
        if tokio::time::timeout(CONNECT_TIMEOUT, rest).await.is_err() {
            readers.abort_all();
            bail!("readers did not stop");
        }
    }
    let mut reader_stats = Vec::with_capacity(stats.len());
    for joined in stats {
        reader_stats.push(joined.context("a reader panicked")??);
    }

    // Now the stalled client wakes up and reads: what it finds buffered, and the lag
    // it is told of with the first messages after its gap (a prescan makes some).
    let stalled_summary = match stalled_streams.take() {
        Some((_client, mut status, mut telemetry)) => {
            let open = metrics_before.unwrap_or_default();
            let wake = wake_stalled(&mut control, &mut status, &mut telemetry, limit).await?;
            Some(StalledSummary {
                window_bytes: config.stalled_window_bytes,
                open_status_streams: metric(&open, r#"postfit_stream_clients{stream="status"}"#),
                open_telemetry_streams: metric(
                    &open,
                    r#"postfit_stream_clients{stream="telemetry"}"#,
                ),
                ..wake
            })
        }
        None => None,
    };

    let readers_summary = (streams > 0).then(|| {
        let mut events: Vec<u64> = reader_stats.iter().map(|r| r.events).collect();
        events.sort_unstable();
        let mut delays: Vec<f64> = reader_stats
            .iter()
            .flat_map(|r| {
                r.ends.iter().zip(&monitor_ends).map(|(&seen, &monitor)| {
                    if seen >= monitor {
                        (seen - monitor).as_secs_f64() * 1e3
                    } else {
                        -(monitor - seen).as_secs_f64() * 1e3
                    }
                })
            })
            .collect();
        delays.sort_by(f64::total_cmp);
        ReaderSummary {
            readers: streams,
            connections: config.connections.min(streams),
            monitor_events,
            events_min: events.first().copied().unwrap_or(0),
            events_median: events.get(events.len() / 2).copied().unwrap_or(0),
            events_max: events.last().copied().unwrap_or(0),
            readers_lagged: reader_stats
                .iter()
                .filter(|r| r.lagged_messages > 0)
                .count(),
            lagged_total: reader_stats.iter().map(|r| r.lagged_total).sum(),
            readers_missed_end: reader_stats
                .iter()
                .filter(|r| r.ends.len() < frames)
                .count(),
            end_delay_p50_ms: median(&delays),
            end_delay_max_ms: delays.last().copied().unwrap_or(f64::NAN),
        }
    });

    // Every client goes away first, so the daemon's graceful stop has nothing to wait
    // for (the stalled streams would hold it for the grace period otherwise).
    drop(monitor);
    drop(control);
    let block_ms = daemon.block_ms;
    daemon.stop().await?;

    let mut walls: Vec<f64> = timings.iter().map(|t| t.wall_s).collect();
    walls.sort_by(f64::total_cmp);
    Ok(FrameRun {
        clock: clock_name(clock).into(),
        load: if loaded { "streams" } else { "none" }.into(),
        frame,
        wall_median_s: median(&walls),
        wall_min_s: walls[0],
        wall_max_s: walls[walls.len() - 1],
        frames: timings,
        max_lateness_before_s,
        max_lateness_s,
        block_ms,
        readers: readers_summary,
        stalled: stalled_summary,
    })
}

/// What one `GetStatus` client measured.
struct StatusClientStats {
    latency_ns: Vec<u64>,
    from_schedule_ns: Vec<u64>,
    requests: u64,
    errors: u64,
    skipped: u64,
    last_done: Instant,
}

/// One `GetStatus` request: answered in time, when it was due, sent, answered.
struct Outcome {
    ok: bool,
    due: tokio::time::Instant,
    sent: tokio::time::Instant,
    done: tokio::time::Instant,
}

impl StatusClientStats {
    /// Counts `o` when it was due in the measured window (from `measure_from`).
    fn record(&mut self, measure_from: tokio::time::Instant, o: Outcome) {
        if o.due < measure_from {
            return;
        }
        self.requests += 1;
        self.last_done = self.last_done.max(o.done.into_std());
        if o.ok {
            self.latency_ns.push((o.done - o.sent).as_nanos() as u64);
            self.from_schedule_ns
                .push((o.done - o.due).as_nanos() as u64);
        } else {
            self.errors += 1;
        }
    }
}

/// Requests one `GetStatus` client keeps in flight at most; a tick that finds this
/// many unanswered is skipped (and counted).
const MAX_IN_FLIGHT: usize = 256;

/// One paced `GetStatus` client, open loop: at every tick from `start` it sends a
/// request without waiting for the previous answers (HTTP/2 multiplexes them on its
/// one connection), so a slow answer delays no other request and the rate asked for
/// is the rate sent. Measures the requests due in `[measure_from, end)`.
async fn status_client(
    channel: Channel,
    period: Duration,
    start: tokio::time::Instant,
    measure_from: tokio::time::Instant,
    end: tokio::time::Instant,
) -> StatusClientStats {
    let client = ScannerServiceClient::new(channel);
    let mut interval = tokio::time::interval_at(start, period);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let expected = ((end - measure_from).as_secs_f64() / period.as_secs_f64()).ceil() as usize;
    let mut stats = StatusClientStats {
        latency_ns: Vec::with_capacity(expected + 1),
        from_schedule_ns: Vec::with_capacity(expected + 1),
        requests: 0,
        errors: 0,
        skipped: 0,
        last_done: measure_from.into_std(),
    };
    let mut in_flight = JoinSet::new();
    loop {
        let due = interval.tick().await;
        if due >= end {
            break;
        }
        while let Some(joined) = in_flight.try_join_next() {
            if let Ok(outcome) = joined {
                stats.record(measure_from, outcome);
            }
        }
        if in_flight.len() >= MAX_IN_FLIGHT {
            if due >= measure_from {
                stats.skipped += 1;
            }
            continue;
        }
        let mut client = client.clone();
        in_flight.spawn(async move {
            let sent = tokio::time::Instant::now();
            let answer =
                tokio::time::timeout(REQUEST_TIMEOUT, client.get_status(pb::GetStatusRequest {}))
                    .await;
            Outcome {
                ok: matches!(answer, Ok(Ok(_))),
                due,
                sent,
                done: tokio::time::Instant::now(),
            }
        });
    }
    // Every request is bounded by REQUEST_TIMEOUT, so this ends.
    while let Some(joined) = in_flight.join_next().await {
        if let Ok(outcome) = joined {
            stats.record(measure_from, outcome);
        }
    }
    stats
}

/// The `GetStatus` latency run on a fresh real-time daemon, idle or (`during_frame`)
/// while a frame long enough to outlast it runs.
async fn status_scenario(
    config: &LoadConfig,
    during_frame: bool,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<StatusRun> {
    let clients = config.status_clients;
    let total_s = config.status_warmup_s + config.status_duration_s;
    let mut frame = config.realtime_frame;
    if during_frame {
        // Long enough to run through the warm-up, the run and a few seconds more.
        let lines = ((total_s + 5.0) * frame.line_rate_hz).ceil();
        frame.lines = frame.lines.max(lines.min(f64::from(u32::MAX)) as u32);
    }
    progress(&format!(
        "load: GetStatus, {clients} clients × {:.0} req/s for {} s (+{} s warm-up), {}",
        config.status_rate_hz / clients as f64,
        config.status_duration_s,
        config.status_warmup_s,
        if during_frame {
            format!("during a real-time frame ({frame})")
        } else {
            "idle daemon".into()
        }
    ));
    let daemon = BenchDaemon::start(config, ClockKind::Realtime, frame).await?;
    let mut control = ScannerServiceClient::new(daemon.channel().await?);
    let mut monitor = watch(&mut control).await?;
    let mut channels = Vec::with_capacity(clients);
    for _ in 0..clients {
        channels.push(daemon.channel().await?);
    }
    if !during_frame {
        // Idle as a daemon in use is: with a fit in force, which GetStatus carries.
        let prescan = call(
            CONNECT_TIMEOUT,
            "StartPrescan",
            control.start_prescan(pb::StartPrescanRequest::default()),
        )
        .await?;
        let (ended, _) = wait_job(
            &mut monitor,
            &prescan.id,
            Duration::from_secs_f64(config.timeout_s),
        )
        .await?;
        ensure!(
            ended.state == pb::JobState::Done as i32,
            "the prescan before the idle GetStatus run failed: {}",
            ended.error
        );
    }
    let job = if during_frame {
        Some(
            call(
                CONNECT_TIMEOUT,
                "StartFrame",
                control.start_frame(pb::StartFrameRequest::default()),
            )
            .await?,
        )
    } else {
        None
    };
    let period = Duration::from_secs_f64(clients as f64 / config.status_rate_hz);
    let start = tokio::time::Instant::now() + Duration::from_millis(50);
    let measure_from = start + Duration::from_secs_f64(config.status_warmup_s);
    let end = measure_from + Duration::from_secs_f64(config.status_duration_s);
    let mut tasks = JoinSet::new();
    for (i, channel) in channels.into_iter().enumerate() {
        // Staggered over one period, so the clients do not all ask at once.
        let offset = period.mul_f64(i as f64 / clients as f64);
        tasks.spawn(status_client(
            channel,
            period,
            start + offset,
            measure_from,
            end,
        ));
    }
    let mut results = Vec::with_capacity(clients);
    let limit = Duration::from_secs_f64(total_s + config.timeout_s.min(60.0));
    let all = async {
        while let Some(joined) = tasks.join_next().await {
            results.push(joined);
        }
    };
    if tokio::time::timeout(limit, all).await.is_err() {
        tasks.abort_all();
        bail!("the GetStatus clients did not finish within {limit:?}");
    }
    let mut latency = Vec::new();
    let mut from_schedule = Vec::new();
    let (mut requests, mut errors, mut skipped) = (0, 0, 0);
    let mut last_done = measure_from.into_std();
    for joined in results {
        let s = joined.context("a GetStatus client panicked")?;
        latency.extend(s.latency_ns);
        from_schedule.extend(s.from_schedule_ns);
        requests += s.requests;
        errors += s.errors;
        skipped += s.skipped;
        last_done = last_done.max(s.last_done);
    }
    let max_lateness_s = lateness(&mut control).await?;
    if let Some(job) = job {
        call(
            CONNECT_TIMEOUT,
            "CancelJob",
            control.cancel_job(pb::CancelJobRequest {
                id: job.id.clone(),
                lease_id: String::new(),
            }),
        )
        .await?;
        let (ended, _) = wait_job(
            &mut monitor,
            &job.id,
            Duration::from_secs_f64(config.timeout_s),
        )
        .await?;
        ensure!(
            ended.state == pb::JobState::Cancelled as i32,
            "the frame under the GetStatus load ended before the load did: make it longer"
        );
    }
    drop(monitor);
    drop(control);
    daemon.stop().await?;
    let measured_s = (last_done - measure_from.into_std()).as_secs_f64();
    Ok(StatusRun {
        during: if during_frame {
            "realtime_frame"
        } else {
            "idle"
        }
        .into(),
        clients,
        target_rate_hz: config.status_rate_hz,
        duration_s: config.status_duration_s,
        scheduled: (config.status_rate_hz * config.status_duration_s).round() as u64,
        requests,
        errors,
        skipped,
        achieved_rate_hz: if measured_s > 0.0 {
            (requests - errors) as f64 / measured_s
        } else {
            0.0
        },
        latency: Percentiles::of(&mut latency),
        latency_from_schedule: Percentiles::of(&mut from_schedule),
        max_lateness_s,
    })
}

/// The DESIGN §6 checks of the measured runs.
pub fn checks(rows: &[LoadRow]) -> Vec<Check> {
    let mut out = Vec::new();
    let runs: Vec<&FrameRun> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Frame(f) => Some(f),
            _ => None,
        })
        .collect();
    for clock in ["realtime", "virtual"] {
        let base = runs.iter().find(|r| r.clock == clock && r.load == "none");
        let loaded = runs
            .iter()
            .find(|r| r.clock == clock && r.load == "streams");
        let (Some(base), Some(loaded)) = (base, loaded) else {
            continue;
        };
        let change = (loaded.wall_median_s / base.wall_median_s - 1.0) * 100.0;
        out.push(Check {
            what: format!("{clock}: median frame wall time under stream load, change"),
            value: change,
            unit: "%".into(),
            target: format!("≤ {FRAME_TIME_TARGET_PCT} %"),
            met: change <= FRAME_TIME_TARGET_PCT,
        });
        if clock == "realtime" {
            let ms = loaded.max_lateness_s * 1e3;
            out.push(Check {
                what: format!(
                    "realtime: device's worst lateness under stream load (without: {:.3} ms)",
                    base.max_lateness_s * 1e3
                ),
                value: ms,
                unit: "ms".into(),
                target: format!(
                    "no deadline missed: < one {} ms pacing block",
                    loaded.block_ms
                ),
                met: ms < loaded.block_ms,
            });
        }
        if let Some(r) = &loaded.readers {
            out.push(Check {
                what: format!("{clock}: readers told lagged > 0"),
                value: r.readers_lagged as f64,
                unit: "readers".into(),
                target: "0 (the device publishes a few hundred events a frame)".into(),
                met: r.readers_lagged == 0 && r.readers_missed_end == 0,
            });
        }
    }
    for row in rows {
        if let LoadRow::Status(s) = row {
            out.push(Check {
                what: format!(
                    "GetStatus p99 latency, {} ({} clients, {} req/s asked, {:.0} achieved, {} errors)",
                    s.during, s.clients, s.target_rate_hz, s.achieved_rate_hz, s.errors
                ),
                value: s.latency.p99_ms,
                unit: "ms".into(),
                target: format!("≤ {STATUS_P99_TARGET_MS} ms on loopback"),
                met: s.latency.p99_ms <= STATUS_P99_TARGET_MS
                    && s.errors == 0
                    && s.skipped == 0
                    && s.achieved_rate_hz >= 0.95 * s.target_rate_hz,
            });
        }
    }
    out
}

/// Runs every scenario `config` asks for; `progress` hears one line as each starts.
/// The rows end with the checks against DESIGN §6.
///
/// # Errors
/// A configuration out of range, a daemon that fails, a client that fails or a wait
/// that runs out.
pub async fn run(config: &LoadConfig, progress: &(dyn Fn(&str) + Sync)) -> Result<Vec<LoadRow>> {
    config.validate()?;
    let mut rows = Vec::new();
    let mut clocks = Vec::new();
    if config.realtime {
        clocks.push((
            ClockKind::Realtime,
            config.realtime_frame,
            config.realtime_frames,
        ));
    }
    if config.virtual_clock {
        clocks.push((
            ClockKind::Virtual,
            config.virtual_frame,
            config.virtual_frames,
        ));
    }
    for (clock, frame, frames) in clocks {
        let base = frame_scenario(config, clock, frame, frames, 0, false, progress)
            .await
            .with_context(|| format!("{} clock, no load", clock_name(clock)))?;
        rows.push(LoadRow::Frame(base));
        let loaded = frame_scenario(
            config,
            clock,
            frame,
            frames,
            config.streams,
            config.stalled,
            progress,
        )
        .await
        .with_context(|| format!("{} clock, under stream load", clock_name(clock)))?;
        rows.push(LoadRow::Frame(loaded));
    }
    if config.status {
        let mut cases = vec![false];
        if config.status_during_frame {
            cases.push(true);
        }
        for during_frame in cases {
            let run = status_scenario(config, during_frame, progress)
                .await
                .context("GetStatus latency")?;
            rows.push(LoadRow::Status(run));
        }
    }
    let checks = checks(&rows);
    rows.extend(checks.into_iter().map(LoadRow::Check));
    Ok(rows)
}

/// The rows as human-readable tables.
pub fn render_text(rows: &[LoadRow]) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let frames: Vec<&FrameRun> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Frame(f) => Some(f),
            _ => None,
        })
        .collect();
    if !frames.is_empty() {
        out.push_str("frames                                 load     n  wall s median (min–max)  device s  max lateness ms (before)\n");
        for f in &frames {
            let device = f.frames.first().map_or(f64::NAN, |t| t.device_s);
            let _ = writeln!(
                out,
                "{:<38} {:<7} {:>2}  {:>8.3} ({:.3}–{:.3})  {:>8.3}  {:>8.3} ({:.3})",
                format!("{} {}", f.clock, f.frame),
                f.load,
                f.frames.len(),
                f.wall_median_s,
                f.wall_min_s,
                f.wall_max_s,
                device,
                f.max_lateness_s * 1e3,
                f.max_lateness_before_s * 1e3,
            );
        }
        let loaded: Vec<&&FrameRun> = frames.iter().filter(|f| f.readers.is_some()).collect();
        if !loaded.is_empty() {
            out.push_str("\nreaders      readers/conns  events per reader min/median/max (monitor)  lagged readers (total)  missed end  JOB_ENDED delay ms p50/max\n");
            for f in &loaded {
                if let Some(r) = &f.readers {
                    let _ = writeln!(
                        out,
                        "{:<12} {:>7}/{:<5}  {:>10}/{}/{} ({})  {:>21} ({})  {:>10}  {:.2}/{:.2}",
                        f.clock,
                        r.readers,
                        r.connections,
                        r.events_min,
                        r.events_median,
                        r.events_max,
                        r.monitor_events,
                        r.readers_lagged,
                        r.lagged_total,
                        r.readers_missed_end,
                        r.end_delay_p50_ms,
                        r.end_delay_max_ms,
                    );
                }
            }
        }
        if frames.iter().any(|f| f.stalled.is_some()) {
            out.push_str("\nstalled client  window B  open status/telemetry streams  on waking: status received (lagged)  telemetry received (lagged)\n");
            for f in &frames {
                if let Some(s) = &f.stalled {
                    let _ = writeln!(
                        out,
                        "{:<14}  {:>8}  {:>29}  {:>34}  {:>27}",
                        f.clock,
                        s.window_bytes,
                        format!("{}/{}", s.open_status_streams, s.open_telemetry_streams),
                        format!("{} ({})", s.status_received, s.status_lagged),
                        format!("{} ({})", s.telemetry_received, s.telemetry_lagged),
                    );
                }
            }
        }
    }
    let status: Vec<&StatusRun> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Status(s) => Some(s),
            _ => None,
        })
        .collect();
    if !status.is_empty() {
        if !out.is_empty() {
            out.push('\n');
        }
        out.push_str("GetStatus        clients  asked/s  achieved/s  sent/asked       errors   p50 ms   p90 ms   p99 ms  p99.9 ms   max ms  p99/max from schedule ms  max lateness ms\n");
        for s in status {
            let (l, q) = (&s.latency, &s.latency_from_schedule);
            let _ = writeln!(
                out,
                "{:<16} {:>7}  {:>7.0}  {:>10.1}  {:>15}  {:>6}  {:>7.3}  {:>7.3}  {:>7.3}  {:>8.3}  {:>7.3}  {:>11.3}/{:<12.3} {:>8.3}",
                s.during,
                s.clients,
                s.target_rate_hz,
                s.achieved_rate_hz,
                format!("{}/{}", s.requests, s.scheduled),
                s.errors,
                l.p50_ms,
                l.p90_ms,
                l.p99_ms,
                l.p999_ms,
                l.max_ms,
                q.p99_ms,
                q.max_ms,
                s.max_lateness_s * 1e3,
            );
        }
    }
    let checks: Vec<&Check> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Check(c) => Some(c),
            _ => None,
        })
        .collect();
    if !checks.is_empty() {
        out.push_str("\nagainst DESIGN §6\n");
        for c in checks {
            let _ = writeln!(
                out,
                "  {:<7} {:>+9.3} {:<8} target {:<46} {}",
                if c.met { "met" } else { "MISSED" },
                c.value,
                c.unit,
                c.target,
                c.what
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let mut ns: Vec<u64> = (1..=1000).rev().map(|i| i * 1_000_000).collect();
        let p = Percentiles::of(&mut ns);
        assert_eq!(p.p50_ms, 500.0);
        assert_eq!(p.p90_ms, 900.0);
        assert_eq!(p.p99_ms, 990.0);
        assert_eq!(p.p999_ms, 999.0);
        assert_eq!(p.max_ms, 1000.0);
        let empty = Percentiles::of(&mut []);
        assert_eq!(empty.max_ms, 0.0);
    }

    #[test]
    fn metric_reads_one_series() {
        let text = "# HELP x\npostfit_stream_lagged_messages_total{stream=\"status\"} 12\npostfit_stream_lagged_messages_total{stream=\"telemetry\"} 3400\n";
        assert_eq!(
            metric(
                text,
                r#"postfit_stream_lagged_messages_total{stream="telemetry"}"#
            ),
            3400
        );
        assert_eq!(
            metric(
                text,
                r#"postfit_stream_lagged_messages_total{stream="status"}"#
            ),
            12
        );
        assert_eq!(metric(text, "postfit_absent"), 0);
    }

    #[test]
    fn the_defaults_are_valid_and_bad_values_name_their_flag() {
        LoadConfig::default().validate().unwrap();
        let bad = LoadConfig {
            connections: 0,
            ..LoadConfig::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("--connections")
        );
        let bad = LoadConfig {
            virtual_frame: FrameSize {
                pixels: 1,
                lines: 8,
                line_rate_hz: 4.0,
            },
            ..LoadConfig::default()
        };
        assert!(format!("{:#}", bad.validate().unwrap_err()).contains("pixels"));
    }

    #[test]
    fn checks_compare_loaded_with_unloaded() {
        let run = |load: &str, wall: f64, lateness: f64| {
            LoadRow::Frame(FrameRun {
                clock: "realtime".into(),
                load: load.into(),
                frame: LoadConfig::default().realtime_frame,
                frames: vec![],
                wall_median_s: wall,
                wall_min_s: wall,
                wall_max_s: wall,
                max_lateness_before_s: 0.0,
                max_lateness_s: lateness,
                block_ms: 10.0,
                readers: None,
                stalled: None,
            })
        };
        let c = checks(&[run("none", 4.0, 0.001), run("streams", 4.3, 0.02)]);
        assert_eq!(c.len(), 2);
        assert!((c[0].value - 7.5).abs() < 1e-9 && !c[0].met);
        assert!((c[1].value - 20.0).abs() < 1e-9 && !c[1].met);
        let c = checks(&[run("none", 4.0, 0.001), run("streams", 4.1, 0.002)]);
        assert!(c.iter().all(|c| c.met));
    }
}
