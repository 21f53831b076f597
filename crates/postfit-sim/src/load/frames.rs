//! The frame scenarios: on a fresh daemon, frames one after another, with no extra
//! load or while `WatchStatus` readers stream (every one past its snapshot before the
//! first frame starts) and, optionally, a [stalled client](super::stalled) never
//! reads. Measures each frame's wall time, the device's worst lateness, and what the
//! readers saw against the control client's own stream (the monitor).

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

use postfit::device::ClockKind;
use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

use super::client::{call, lateness, wait_job, watch};
use super::daemon::{BenchDaemon, metric};
use super::rows::{FrameRun, FrameTiming, ReaderSummary, StalledSummary};
use super::stalled::{OpenStreams, StalledClient};
use super::stats::median;
use super::{CONNECT_TIMEOUT, FrameSize, LoadConfig, clock_name};

/// How long readers get, after the monitor saw the last frame end, to see it too.
const DRAIN: Duration = Duration::from_secs(5);

/// One frame scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scenario {
    /// The daemon's clock.
    pub clock: ClockKind,
    /// The frame.
    pub frame: FrameSize,
    /// Frames, one after another.
    pub frames: usize,
    /// `WatchStatus` readers (0: none).
    pub streams: usize,
    /// Add the stalled client.
    pub stalled: bool,
}

impl Scenario {
    /// Whether anything beyond the control client is connected.
    fn loaded(&self) -> bool {
        self.streams > 0 || self.stalled
    }

    /// The progress line announcing it.
    fn describe(&self) -> String {
        let load = if self.loaded() {
            format!(
                "{} WatchStatus readers{}",
                self.streams,
                if self.stalled {
                    " + 1 stalled client"
                } else {
                    ""
                }
            )
        } else {
            "no extra load".into()
        };
        format!(
            "load: {} clock, {}, {} frame(s), {load}",
            clock_name(self.clock),
            self.frame,
            self.frames
        )
    }
}

/// Runs `scenario` on a fresh daemon.
///
/// # Errors
/// The daemon, a reader, the stalled client or a frame failed, or a wait ran out.
pub async fn run(
    config: &LoadConfig,
    scenario: &Scenario,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<FrameRun> {
    progress(&scenario.describe());
    let limit = config.timeout();
    let daemon = BenchDaemon::start(config, scenario.clock, scenario.frame).await?;
    let mut control = ScannerServiceClient::new(daemon.channel().await?);
    let mut monitor = watch(&mut control).await?;
    let stalled = if scenario.stalled {
        Some(StalledClient::open(daemon.addr, config.stalled_window_bytes).await?)
    } else {
        None
    };
    let readers = Readers::start(&daemon, config, scenario, limit).await?;
    let open = if stalled.is_some() {
        open_streams(&daemon).await?
    } else {
        OpenStreams::default()
    };

    let max_lateness_before_s = lateness(&mut control).await?;
    let (timings, monitor_events, monitor_ends) =
        run_frames(&mut control, &mut monitor, scenario.frames, limit).await?;
    let max_lateness_s = lateness(&mut control).await?;
    let reader_stats = readers.collect().await?;

    // Now the stalled client wakes up and reads: what it finds buffered, and the lag
    // it is told of with the first messages after its gap (a prescan makes some).
    let stalled_summary: Option<StalledSummary> = match stalled {
        Some(client) => Some(client.wake(&mut control, open, limit).await?),
        None => None,
    };
    let readers_summary = (scenario.streams > 0).then(|| {
        summarize_readers(
            &reader_stats,
            config.connections.min(scenario.streams),
            monitor_events,
            &monitor_ends,
            scenario.frames,
        )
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
        clock: clock_name(scenario.clock).into(),
        load: if scenario.loaded() { "streams" } else { "none" }.into(),
        frame: scenario.frame,
        wall_median_s: median(&walls),
        wall_min_s: walls.first().copied().unwrap_or(f64::NAN),
        wall_max_s: walls.last().copied().unwrap_or(f64::NAN),
        frames: timings,
        max_lateness_before_s,
        max_lateness_s,
        block_ms,
        readers: readers_summary,
        stalled: stalled_summary,
    })
}

/// The status and telemetry streams open now, from the daemon's metrics.
async fn open_streams(daemon: &BenchDaemon) -> Result<OpenStreams> {
    let scrape = daemon.metrics().await?;
    Ok(OpenStreams {
        status: metric(&scrape, "postfit_stream_clients", &[("stream", "status")])?,
        telemetry: metric(
            &scrape,
            "postfit_stream_clients",
            &[("stream", "telemetry")],
        )?,
    })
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
    /// Events after the snapshot.
    events: u64,
    /// Sum of the `lagged` counts it was told.
    lagged_total: u64,
    /// Events that carried `lagged > 0`.
    lagged_messages: u64,
    /// When it saw each frame job end.
    ends: Vec<Instant>,
}

/// The readers of a scenario, all streaming.
struct Readers {
    /// Their tasks.
    tasks: JoinSet<Result<ReaderStats>>,
    /// Cancelled to stop those that have not seen every frame end.
    stop: CancellationToken,
}

impl Readers {
    /// Starts `scenario.streams` readers on `config.connections` shared connections
    /// and waits (within `limit`) until every one has its snapshot.
    async fn start(
        daemon: &BenchDaemon,
        config: &LoadConfig,
        scenario: &Scenario,
        limit: Duration,
    ) -> Result<Self> {
        let mut readers = Self {
            tasks: JoinSet::new(),
            stop: CancellationToken::new(),
        };
        let streams = scenario.streams;
        if streams == 0 {
            return Ok(readers);
        }
        let connections = config.connections.min(streams);
        let mut channels = Vec::with_capacity(connections);
        for _ in 0..connections {
            channels.push(daemon.channel().await?);
        }
        let (ready_tx, mut ready_rx) = tokio::sync::mpsc::channel(streams);
        for i in 0..streams {
            readers.tasks.spawn(reader(
                channels[i % connections].clone(),
                ready_tx.clone(),
                scenario.frames,
                readers.stop.clone(),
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
            Ok(true) => Ok(readers),
            Ok(false) => {
                // A reader failed before it was ready: its error says why.
                while let Some(joined) = readers.tasks.join_next().await {
                    joined??;
                }
                bail!("a reader ended before it was ready");
            }
            Err(_) => bail!("the readers were not all streaming within {limit:?}"),
        }
    }

    /// Waits for the readers, which should have seen the last frame end by now or
    /// within [`DRAIN`]; then stops the rest (bounded).
    async fn collect(mut self) -> Result<Vec<ReaderStats>> {
        let mut joined = Vec::with_capacity(self.tasks.len());
        let drain = async {
            while let Some(one) = self.tasks.join_next().await {
                joined.push(one);
            }
        };
        if tokio::time::timeout(DRAIN, drain).await.is_err() {
            self.stop.cancel();
            let rest = async {
                while let Some(one) = self.tasks.join_next().await {
                    joined.push(one);
                }
            };
            if tokio::time::timeout(CONNECT_TIMEOUT, rest).await.is_err() {
                self.tasks.abort_all();
                bail!("readers did not stop");
            }
        }
        joined
            .into_iter()
            .map(|one| one.context("a reader panicked")?)
            .collect()
    }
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

/// What the readers saw against the monitor: events each, lag, and how much later
/// than the monitor each saw each frame end.
fn summarize_readers(
    stats: &[ReaderStats],
    connections: usize,
    monitor_events: u64,
    monitor_ends: &[Instant],
    frames: usize,
) -> ReaderSummary {
    let mut events: Vec<u64> = stats.iter().map(|r| r.events).collect();
    events.sort_unstable();
    let mut delays_ms: Vec<f64> = stats
        .iter()
        .flat_map(|r| {
            r.ends
                .iter()
                .zip(monitor_ends)
                .map(|(&seen, &monitor)| signed_ms(seen, monitor))
        })
        .collect();
    delays_ms.sort_by(f64::total_cmp);
    ReaderSummary {
        readers: stats.len(),
        connections,
        monitor_events,
        events_min: events.first().copied().unwrap_or(0),
        events_median: events.get(events.len() / 2).copied().unwrap_or(0),
        events_max: events.last().copied().unwrap_or(0),
        readers_lagged: stats.iter().filter(|r| r.lagged_messages > 0).count(),
        lagged_total: stats.iter().map(|r| r.lagged_total).sum(),
        readers_missed_end: stats.iter().filter(|r| r.ends.len() < frames).count(),
        end_delay_p50_ms: median(&delays_ms),
        end_delay_max_ms: delays_ms.last().copied().unwrap_or(f64::NAN),
    }
}

/// `later − earlier` in ms, negative when `later` came first.
fn signed_ms(later: Instant, earlier: Instant) -> f64 {
    if later >= earlier {
        (later - earlier).as_secs_f64() * 1e3
    } else {
        -(earlier - later).as_secs_f64() * 1e3
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readers_are_summarized_against_the_monitor() {
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        let monitor_ends = [ms(100), ms(200)];
        let stats = [
            // Saw both ends, 2 ms and 4 ms after the monitor.
            ReaderStats {
                events: 10,
                lagged_total: 0,
                lagged_messages: 0,
                ends: vec![ms(102), ms(204)],
            },
            // Saw the first 1 ms before the monitor, missed the second, lagged twice.
            ReaderStats {
                events: 7,
                lagged_total: 5,
                lagged_messages: 2,
                ends: vec![ms(99)],
            },
            ReaderStats {
                events: 12,
                lagged_total: 0,
                lagged_messages: 0,
                ends: vec![ms(100), ms(206)],
            },
        ];
        let s = summarize_readers(&stats, 2, 10, &monitor_ends, 2);
        assert_eq!((s.readers, s.connections, s.monitor_events), (3, 2, 10));
        assert_eq!((s.events_min, s.events_median, s.events_max), (7, 10, 12));
        assert_eq!((s.readers_lagged, s.lagged_total), (1, 5));
        assert_eq!(s.readers_missed_end, 1);
        // Delays −1, 0, 2, 4, 6 ms: median 2, worst 6.
        assert!((s.end_delay_p50_ms - 2.0).abs() < 1e-9, "{s:?}");
        assert!((s.end_delay_max_ms - 6.0).abs() < 1e-9, "{s:?}");
    }
}
