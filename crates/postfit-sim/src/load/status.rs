//! The `GetStatus` latency scenarios: on a fresh real-time daemon, idle with a fit in
//! force or while a frame runs throughout, `status_clients` clients each on its own
//! connection send `GetStatus` open loop at a fixed pace (a warm-up, then the
//! measured window). Latencies go into HdrHistograms, one a client, merged at the end.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use tokio::task::JoinSet;
use tonic::transport::Channel;

use postfit::device::ClockKind;
use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

use super::client::{call, lateness, wait_job, watch};
use super::daemon::BenchDaemon;
use super::rows::StatusRun;
use super::stats::LatencyHistogram;
use super::{CONNECT_TIMEOUT, FrameSize, LoadConfig};

/// Longest one `GetStatus` of the latency run may take before it counts as an error.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(1);
/// Requests one `GetStatus` client keeps in flight at most; a tick that finds this
/// many unanswered is skipped (and counted).
const MAX_IN_FLIGHT: usize = 256;

/// What one `GetStatus` client (or, merged, all of them) measured.
struct StatusClientStats {
    /// From sending to the answer.
    latency: LatencyHistogram,
    /// From the time the pacing asked for the request to the answer.
    from_schedule: LatencyHistogram,
    /// Requests sent in the measured window.
    requests: u64,
    /// Of those, failed or unanswered within [`REQUEST_TIMEOUT`].
    errors: u64,
    /// Ticks in the measured window skipped for [`MAX_IN_FLIGHT`].
    skipped: u64,
    /// When the last measured request was answered.
    last_done: Instant,
}

/// One `GetStatus` request: answered in time, when it was due, sent, answered.
struct Outcome {
    /// Answered without error within [`REQUEST_TIMEOUT`].
    ok: bool,
    /// When the pacing asked for it.
    due: tokio::time::Instant,
    /// When it was sent.
    sent: tokio::time::Instant,
    /// When it was answered (or timed out).
    done: tokio::time::Instant,
}

impl StatusClientStats {
    /// Nothing measured yet, the measured window starting at `measure_from`.
    fn new(measure_from: tokio::time::Instant) -> Result<Self> {
        Ok(Self {
            latency: LatencyHistogram::new()?,
            from_schedule: LatencyHistogram::new()?,
            requests: 0,
            errors: 0,
            skipped: 0,
            last_done: measure_from.into_std(),
        })
    }

    /// Counts `o` when it was due in the measured window (from `measure_from`).
    fn record(&mut self, measure_from: tokio::time::Instant, o: Outcome) {
        if o.due < measure_from {
            return;
        }
        self.requests += 1;
        self.last_done = self.last_done.max(o.done.into_std());
        if o.ok {
            self.latency.record(o.done - o.sent);
            self.from_schedule.record(o.done - o.due);
        } else {
            self.errors += 1;
        }
    }

    /// Adds another client's measurements to these.
    fn add(&mut self, other: &Self) -> Result<()> {
        self.latency.add(&other.latency)?;
        self.from_schedule.add(&other.from_schedule)?;
        self.requests += other.requests;
        self.errors += other.errors;
        self.skipped += other.skipped;
        self.last_done = self.last_done.max(other.last_done);
        Ok(())
    }
}

/// The pacing of the latency run, shared by its clients.
#[derive(Debug, Clone, Copy)]
struct Pacing {
    /// Between one client's requests.
    period: Duration,
    /// The first tick (of the warm-up).
    start: tokio::time::Instant,
    /// The measured window's start.
    measure_from: tokio::time::Instant,
    /// Its end: no request is due from then on.
    end: tokio::time::Instant,
}

/// One paced `GetStatus` client, open loop: at every tick from `start` it sends a
/// request without waiting for the previous answers (HTTP/2 multiplexes them on its
/// one connection), so a slow answer delays no other request and the rate asked for
/// is the rate sent. Measures the requests due in `[measure_from, end)`.
async fn status_client(channel: Channel, pacing: Pacing) -> Result<StatusClientStats> {
    let client = ScannerServiceClient::new(channel);
    let mut interval = tokio::time::interval_at(pacing.start, pacing.period);
    interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
    let mut stats = StatusClientStats::new(pacing.measure_from)?;
    let mut in_flight = JoinSet::new();
    loop {
        let due = interval.tick().await;
        if due >= pacing.end {
            break;
        }
        while let Some(joined) = in_flight.try_join_next() {
            if let Ok(outcome) = joined {
                stats.record(pacing.measure_from, outcome);
            }
        }
        if in_flight.len() >= MAX_IN_FLIGHT {
            if due >= pacing.measure_from {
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
            stats.record(pacing.measure_from, outcome);
        }
    }
    Ok(stats)
}

/// Runs one client on each of `channels` (staggered over one period, so they do not
/// all ask at once) and merges what they measured; bounded by the run's length plus
/// the timeout (at most a minute).
async fn drive_clients(
    config: &LoadConfig,
    channels: Vec<Channel>,
) -> Result<(StatusClientStats, tokio::time::Instant)> {
    let clients = channels.len();
    let period = Duration::from_secs_f64(clients as f64 / config.status_rate_hz);
    let start = tokio::time::Instant::now() + Duration::from_millis(50);
    let measure_from = start + Duration::from_secs_f64(config.status_warmup_s);
    let end = measure_from + Duration::from_secs_f64(config.status_duration_s);
    let mut tasks = JoinSet::new();
    for (i, channel) in channels.into_iter().enumerate() {
        let offset = period.mul_f64(i as f64 / clients as f64);
        let pacing = Pacing {
            period,
            start: start + offset,
            measure_from,
            end,
        };
        tasks.spawn(status_client(channel, pacing));
    }
    let mut results = Vec::with_capacity(clients);
    let total_s = config.status_warmup_s + config.status_duration_s;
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
    let mut total = StatusClientStats::new(measure_from)?;
    for joined in results {
        total.add(&joined.context("a GetStatus client panicked")??)?;
    }
    Ok((total, measure_from))
}

/// The frame of the run: the real-time one, lengthened when it runs during the load
/// so that it outlasts the warm-up, the run and a few seconds more.
fn frame_for(config: &LoadConfig, during_frame: bool) -> FrameSize {
    let mut frame = config.realtime_frame;
    if during_frame {
        let total_s = config.status_warmup_s + config.status_duration_s;
        let lines = ((total_s + 5.0) * frame.line_rate_hz).ceil();
        frame.lines = frame.lines.max(lines.min(f64::from(u32::MAX)) as u32);
    }
    frame
}

/// Puts the daemon in the state of the run: idle as a daemon in use is, with a fit in
/// force (which `GetStatus` then carries), or with a frame started; returns the frame.
async fn prepare(
    control: &mut ScannerServiceClient<Channel>,
    monitor: &mut tonic::Streaming<pb::StatusEvent>,
    config: &LoadConfig,
    during_frame: bool,
) -> Result<Option<pb::Job>> {
    if during_frame {
        let job = call(
            CONNECT_TIMEOUT,
            "StartFrame",
            control.start_frame(pb::StartFrameRequest::default()),
        )
        .await?;
        return Ok(Some(job));
    }
    let prescan = call(
        CONNECT_TIMEOUT,
        "StartPrescan",
        control.start_prescan(pb::StartPrescanRequest::default()),
    )
    .await?;
    let (ended, _) = wait_job(monitor, &prescan.id, config.timeout()).await?;
    ensure!(
        ended.state == pb::JobState::Done as i32,
        "the prescan before the idle GetStatus run failed: {}",
        ended.error
    );
    Ok(None)
}

/// Cancels the frame that ran under the load and checks that it was still running.
async fn cancel_frame(
    control: &mut ScannerServiceClient<Channel>,
    monitor: &mut tonic::Streaming<pb::StatusEvent>,
    config: &LoadConfig,
    job: &pb::Job,
) -> Result<()> {
    call(
        CONNECT_TIMEOUT,
        "CancelJob",
        control.cancel_job(pb::CancelJobRequest {
            id: job.id.clone(),
            lease_id: String::new(),
        }),
    )
    .await?;
    let (ended, _) = wait_job(monitor, &job.id, config.timeout()).await?;
    ensure!(
        ended.state == pb::JobState::Cancelled as i32,
        "the frame under the GetStatus load ended before the load did: make it longer"
    );
    Ok(())
}

/// The `GetStatus` latency run on a fresh real-time daemon, idle or (`during_frame`)
/// while a frame long enough to outlast it runs.
///
/// # Errors
/// The daemon, the prescan or the frame failed, or a wait ran out.
pub async fn run(
    config: &LoadConfig,
    during_frame: bool,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<StatusRun> {
    let clients = config.status_clients;
    let frame = frame_for(config, during_frame);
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
    let job = prepare(&mut control, &mut monitor, config, during_frame).await?;
    let (total, measure_from) = drive_clients(config, channels).await?;
    let max_lateness_s = lateness(&mut control).await?;
    if let Some(job) = job {
        cancel_frame(&mut control, &mut monitor, config, &job).await?;
    }
    drop(monitor);
    drop(control);
    daemon.stop().await?;
    let measured_s = (total.last_done - measure_from.into_std()).as_secs_f64();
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
        requests: total.requests,
        errors: total.errors,
        skipped: total.skipped,
        achieved_rate_hz: if measured_s > 0.0 {
            (total.requests - total.errors) as f64 / measured_s
        } else {
            0.0
        },
        latency: total.latency.percentiles(),
        latency_from_schedule: total.from_schedule.percentiles(),
        max_lateness_s,
    })
}
