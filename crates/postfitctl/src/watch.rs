//! Following a job to its end (`frame start --watch`, `prescan --watch`) and the
//! endless status stream (`watch`).
//!
//! The status stream is opened *before* the job is started, so no event of the job
//! can be missed (on the virtual clock a small frame is over in well under a
//! second). On a terminal, without `--json`, an indicatif bar on stderr shows the
//! job's progress, its phase, the ETA and, while lines are scanned, lines/s from the
//! phase `line i/N`; otherwise each event of the job is printed as a line. Ctrl-C
//! stops the watching, not the job.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

use super::client::Clients;
use super::error::CtlError;
use super::human;
use super::output::Out;
use postfit_proto as pb;

/// Bar positions for a job's 0..1 progress.
const BAR_STEPS: u64 = 1000;

/// Which job to start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobStart {
    /// StartFrame, in this drive mode (`pb::DriveMode` as i32; 0 = the settings').
    Frame(i32),
    /// StartPrescan.
    Prescan,
}

/// Starts a job, follows it to its end and returns its final record.
///
/// # Errors
/// [`CtlError::Rpc`] when a call fails or the stream ends early (the daemon went
/// away), [`CtlError::JobFailed`] / [`CtlError::JobCancelled`] for a job that did not
/// finish, [`CtlError::Interrupted`] on Ctrl-C, output errors as [`Out::text`].
pub async fn start_and_follow(
    clients: &mut Clients,
    start: JobStart,
    lease_id: String,
    out: &Out,
) -> Result<pb::Job, CtlError> {
    let mut events = clients
        .scanner
        .watch_status(pb::WatchStatusRequest {})
        .await?
        .into_inner();
    let job = match start {
        JobStart::Frame(drive_mode) => {
            clients
                .scanner
                .start_frame(pb::StartFrameRequest {
                    lease_id,
                    drive_mode,
                })
                .await?
        }
        JobStart::Prescan => {
            clients
                .scanner
                .start_prescan(pb::StartPrescanRequest { lease_id })
                .await?
        }
    }
    .into_inner();
    let bar = (!out.json && std::io::stderr().is_terminal()).then(|| progress_bar(&job));
    if bar.is_none() && !out.json {
        out.text(&format!(
            "started {}  {}",
            job.id,
            human::job_kind_name(job.kind)
        ))?;
    }
    let mut rate = LineRate::default();
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    let last = loop {
        let event = tokio::select! {
            event = events.message() => event?,
            _ = &mut ctrl_c => {
                if let Some(bar) = &bar {
                    bar.abandon();
                }
                return Err(CtlError::Interrupted(job.id));
            }
        };
        let Some(event) = event else {
            if let Some(bar) = &bar {
                bar.abandon();
            }
            return Err(CtlError::from(tonic::Status::unavailable(format!(
                "the status stream ended before job {} did (is the daemon shutting down?)",
                job.id
            ))));
        };
        let Some(current) = event.status.as_ref().and_then(|s| s.job.as_ref()) else {
            continue;
        };
        if current.id != job.id {
            continue;
        }
        let current = current.clone();
        match &bar {
            Some(bar) => {
                bar.set_position((current.progress.clamp(0.0, 1.0) * BAR_STEPS as f64) as u64);
                bar.set_message(rate.message(&current.phase));
            }
            None => out.message(&event, human::event_line)?,
        }
        if event.kind == pb::EventKind::JobEnded as i32 {
            if let Some(bar) = &bar {
                bar.finish_and_clear();
            }
            break current;
        }
    };
    match pb::JobState::try_from(last.state) {
        Ok(pb::JobState::Done) => Ok(last),
        Ok(pb::JobState::Cancelled) => Err(CtlError::JobCancelled(Box::new(last))),
        _ => Err(CtlError::JobFailed(Box::new(last))),
    }
}

/// The bar of one job, on stderr.
fn progress_bar(job: &pb::Job) -> ProgressBar {
    let bar = ProgressBar::new(BAR_STEPS);
    let style = ProgressStyle::with_template(
        "{prefix} {spinner} [{bar:32}] {percent:>3}%  {msg}  ETA {eta}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(format!("{} {}", job.id, human::job_kind_name(job.kind)));
    bar.enable_steady_tick(Duration::from_millis(100));
    bar
}

/// Lines per second, from the phases `line i/N` seen and when they were seen.
#[derive(Debug, Default)]
struct LineRate {
    /// The first `line i/N` seen: when and `i`.
    first: Option<(Instant, u32)>,
}

impl LineRate {
    /// The bar message for `phase`: the phase, and lines/s while lines are scanned.
    fn message(&mut self, phase: &str) -> String {
        let Some(line) = parse_line(phase) else {
            return phase.to_owned();
        };
        let now = Instant::now();
        let (t0, line0) = *self.first.get_or_insert((now, line));
        let elapsed = now.duration_since(t0).as_secs_f64();
        if line > line0 && elapsed > 0.0 {
            format!("{phase} · {:.1} lines/s", f64::from(line - line0) / elapsed)
        } else {
            phase.to_owned()
        }
    }
}

/// `i` of a phase `line i/N`.
fn parse_line(phase: &str) -> Option<u32> {
    let rest = phase.strip_prefix("line ")?;
    let (i, _n) = rest.split_once('/')?;
    i.trim().parse().ok()
}

/// Prints status events until Ctrl-C (then returns Ok) or the stream's end.
///
/// # Errors
/// [`CtlError::Rpc`] when the call fails or the daemon ends the stream.
pub async fn watch_status(clients: &mut Clients, out: &Out) -> Result<(), CtlError> {
    let mut events = clients
        .scanner
        .watch_status(pb::WatchStatusRequest {})
        .await?
        .into_inner();
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    loop {
        tokio::select! {
            event = events.message() => match event? {
                Some(event) => out.message(&event, human::event_line)?,
                None => return Err(stream_ended()),
            },
            _ = &mut ctrl_c => return Ok(()),
        }
    }
}

/// Prints telemetry batches until Ctrl-C (then returns Ok) or the stream's end.
///
/// # Errors
/// [`CtlError::Rpc`] when the call fails or the daemon ends the stream.
pub async fn watch_telemetry(
    clients: &mut Clients,
    rate_hz: f64,
    out: &Out,
) -> Result<(), CtlError> {
    let mut batches = clients
        .scanner
        .watch_telemetry(pb::WatchTelemetryRequest { rate_hz })
        .await?
        .into_inner();
    if !out.json {
        out.text(human::TELEMETRY_HEADER)?;
    }
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    loop {
        tokio::select! {
            batch = batches.message() => match batch? {
                Some(batch) => {
                    if batch.lagged > 0 && !out.json {
                        eprintln!("postfitctl: {} telemetry batches missed (reading too slowly)", batch.lagged);
                    }
                    out.message(&batch, human::telemetry_rows)?;
                }
                None => return Err(stream_ended()),
            },
            _ = &mut ctrl_c => return Ok(()),
        }
    }
}

/// The error for a stream the daemon closed.
fn stream_ended() -> CtlError {
    CtlError::from(tonic::Status::unavailable(
        "the daemon ended the stream (is it shutting down?)",
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_phases_are_parsed() {
        assert_eq!(parse_line("line 17/256"), Some(17));
        assert_eq!(parse_line("prescan"), None);
        assert_eq!(parse_line("refine 1/2"), None);
    }
}
