//! `postfit-sim slow-disk`: the device thread's schedule while a frame is saved to a
//! slow disk.
//!
//! Starts the real daemon ([`postfit::daemon::run_with`]) in-process on 127.0.0.1:0
//! with a fresh temporary data directory, the real-time clock, and every `fsync` of
//! the frame store slowed by `--sync-delay-ms` ([`postfit::acquisition::SlowDurability`],
//! a testing hook of `daemon::RunOptions`, not a configuration key). It runs frames
//! (each with its prescan, so the fit is saved too) and, following `WatchStatus`,
//! reports for each:
//!
//! - the save's wall time, from the job entering its `saving` phase to its
//!   `JOB_ENDED` (published once the frame is durable);
//! - the device's worst lateness on the real-time schedule during the save alone
//!   (`postfit_device_save_max_lateness_seconds`, scraped from `/metrics` after the
//!   job ended): the device keeps sampling the held drive in blocks through the
//!   save, so a device thread stalled by the disk would show here; and the worst
//!   since start (`max_lateness_s` of the status), which includes the prescan and
//!   the fit save between prescan and lead-in;
//! - the round trip of a command the device thread itself must answer (a
//!   `StartFrame`, refused with FAILED_PRECONDITION while the frame is saved) sent
//!   as soon as the save began.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use serde::Serialize;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

use postfit::acquisition::SlowDurability;
use postfit::config::{RawSettings, Settings};
use postfit::device::ClockKind;
use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

/// What to measure.
#[derive(Debug, Clone)]
pub struct SlowDiskConfig {
    /// Pixels per line.
    pub pixels: u32,
    /// Lines per frame.
    pub lines: u32,
    /// Line rate, lines/s.
    pub line_rate_hz: f64,
    /// Added to every file and directory sync, ms.
    pub sync_delay_ms: u64,
    /// Frames, one after another on one daemon.
    pub frames: usize,
    /// Longest wait for any one frame, s.
    pub timeout_s: f64,
}

/// One frame's figures (a `--json` row).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SlowDiskRow {
    /// Which frame of the run (1-based).
    pub frame: usize,
    /// The frame id.
    pub frame_id: String,
    /// Pixels × lines at the line rate.
    pub pixels: u32,
    /// Lines.
    pub lines: u32,
    /// Lines/s.
    pub line_rate_hz: f64,
    /// Delay added to every sync, ms.
    pub sync_delay_ms: u64,
    /// The device's pacing block, ms.
    pub block_ms: f64,
    /// Wall time from `saving` to `JOB_ENDED`, s.
    pub save_s: f64,
    /// Worst lateness during the save alone, s.
    pub save_max_lateness_s: f64,
    /// Worst lateness since the daemon started, at `JOB_ENDED`, s.
    pub max_lateness_since_start_s: f64,
    /// Round trip of a device command during the save, ms.
    pub command_rtt_during_save_ms: f64,
    /// Whether the worst lateness during the save stayed within one block.
    pub within_one_block: bool,
}

/// Runs the measurement.
///
/// # Errors
/// A daemon that does not start, a frame that fails or times out.
pub async fn run(config: &SlowDiskConfig, progress: &dyn Fn(&str)) -> Result<Vec<SlowDiskRow>> {
    let dir = tempfile::tempdir().context("a temporary data directory")?;
    let mut raw = RawSettings::default();
    raw.server.listen = "127.0.0.1:0".into();
    raw.metrics.listen = "127.0.0.1:0".into();
    raw.device.clock = ClockKind::Realtime;
    raw.storage.data_dir = dir.path().to_path_buf();
    raw.scan.pixels = config.pixels;
    raw.scan.lines = config.lines;
    raw.scan.line_rate_hz = config.line_rate_hz;
    let settings = Settings::validate(raw).map_err(|e| anyhow!("settings: {e}"))?;
    let block_ms = settings.raw.device.block_ms;
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .context("binding 127.0.0.1:0")?;
    let addr = listener.local_addr()?;
    let shutdown = CancellationToken::new();
    let options = postfit::daemon::RunOptions {
        durability: Some(Arc::new(SlowDurability {
            delay: Duration::from_millis(config.sync_delay_ms),
        })),
        ..Default::default()
    };
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
    let daemon = tokio::spawn(postfit::daemon::run_with(
        settings,
        listener,
        shutdown.clone(),
        move |serving: &postfit::daemon::Serving| {
            let _ = ready_tx.send(serving.metrics_addr);
        },
        options,
    ));
    let measured = match ready_rx.await {
        Ok(Some(metrics)) => measure(config, (addr, metrics), block_ms, progress).await,
        Ok(None) => Err(anyhow!("the daemon serves no metrics")),
        Err(_) => Err(anyhow!("the daemon stopped before it was ready")),
    };
    shutdown.cancel();
    let stopped = tokio::time::timeout(Duration::from_secs(60), daemon)
        .await
        .context("the daemon did not stop within 60 s")?
        .context("the daemon's task")?;
    stopped.map_err(|e| anyhow!("the daemon: {e}"))?;
    measured
}

/// Every frame, on the running daemon at `addr` (API, metrics).
async fn measure(
    config: &SlowDiskConfig,
    (addr, metrics): (SocketAddr, SocketAddr),
    block_ms: f64,
    progress: &dyn Fn(&str),
) -> Result<Vec<SlowDiskRow>> {
    let channel = Channel::from_shared(format!("http://{addr}"))?
        .connect()
        .await
        .context("connecting to the daemon")?;
    let mut client = ScannerServiceClient::new(channel);
    let timeout = Duration::from_secs_f64(config.timeout_s);
    let mut rows = Vec::new();
    for n in 1..=config.frames {
        progress(&format!("frame {n}/{}", config.frames));
        let frame = one_frame(&mut client, config, block_ms, n);
        let mut row = tokio::time::timeout(timeout, frame)
            .await
            .map_err(|_| anyhow!("frame {n} did not end within {timeout:?}"))??;
        let text = scrape(metrics).await?;
        row.save_max_lateness_s = sample(&text, "postfit_device_save_max_lateness_seconds")
            .context("no postfit_device_save_max_lateness_seconds in /metrics")?;
        row.within_one_block = row.save_max_lateness_s <= block_ms * 1e-3;
        rows.push(row);
    }
    Ok(rows)
}

/// One frame: start it, follow it, probe the device during its save.
async fn one_frame(
    client: &mut ScannerServiceClient<Channel>,
    config: &SlowDiskConfig,
    block_ms: f64,
    n: usize,
) -> Result<SlowDiskRow> {
    let mut events = client
        .watch_status(pb::WatchStatusRequest {})
        .await?
        .into_inner();
    let job = client
        .start_frame(pb::StartFrameRequest::default())
        .await?
        .into_inner();
    let mut save_start: Option<Instant> = None;
    let mut rtt_ms = f64::NAN;
    while let Some(event) = events.message().await? {
        let Some(status) = event.status else { continue };
        let Some(j) = status.job.as_ref().filter(|j| j.id == job.id) else {
            continue;
        };
        if save_start.is_none() && j.phase == "saving" {
            save_start = Some(Instant::now());
            let sent = Instant::now();
            let refused = client
                .start_frame(pb::StartFrameRequest::default())
                .await
                .err()
                .context("a StartFrame during the save was accepted")?;
            rtt_ms = sent.elapsed().as_secs_f64() * 1e3;
            if refused.code() != tonic::Code::FailedPrecondition {
                bail!("StartFrame during the save: {refused}");
            }
        }
        if event.kind == pb::EventKind::JobEnded as i32 {
            if j.state != pb::JobState::Done as i32 {
                bail!("frame job {} ended {}: {}", j.id, j.state, j.error);
            }
            let started = save_start.context("the job ended without a saving phase")?;
            return Ok(SlowDiskRow {
                frame: n,
                frame_id: j.frame_id.clone(),
                pixels: config.pixels,
                lines: config.lines,
                line_rate_hz: config.line_rate_hz,
                sync_delay_ms: config.sync_delay_ms,
                block_ms,
                save_s: started.elapsed().as_secs_f64(),
                save_max_lateness_s: f64::NAN,
                max_lateness_since_start_s: status.max_lateness_s,
                command_rtt_during_save_ms: rtt_ms,
                within_one_block: false,
            });
        }
    }
    bail!("the status stream ended before the frame job did")
}

/// `GET /metrics` over a plain TCP socket (HTTP/1.1, bounded).
async fn scrape(addr: SocketAddr) -> Result<String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let get = async {
        let mut socket = tokio::net::TcpStream::connect(addr).await?;
        socket
            .write_all(b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
            .await?;
        let mut body = Vec::new();
        socket.read_to_end(&mut body).await?;
        anyhow::Ok(String::from_utf8_lossy(&body).into_owned())
    };
    tokio::time::timeout(Duration::from_secs(10), get)
        .await
        .context("scraping the metrics timed out")?
}

/// The value of the sample whose line starts with `series `.
fn sample(text: &str, series: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse::<f64>().ok())
}

/// The rows as a table.
pub fn render_text(rows: &[SlowDiskRow]) -> String {
    let mut text = String::from(
        "frame         size      sync delay  save       worst lateness: save / since start  StartFrame rtt during save  save within one block\n",
    );
    for r in rows {
        text.push_str(&format!(
            "{:<12}  {:>3}x{:<3}   {:>5} ms    {:>6.3} s   {:>7.3} ms / {:>7.3} ms              {:>7.3} ms                  {} ({} ms)\n",
            r.frame_id,
            r.pixels,
            r.lines,
            r.sync_delay_ms,
            r.save_s,
            r.save_max_lateness_s * 1e3,
            r.max_lateness_since_start_s * 1e3,
            r.command_rtt_during_save_ms,
            if r.within_one_block { "yes" } else { "NO" },
            r.block_ms
        ));
    }
    text
}
