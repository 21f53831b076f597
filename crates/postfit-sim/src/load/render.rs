//! The rows of `postfit-sim load` as human-readable tables: frames, readers, the
//! stalled client, `GetStatus`, and the checks, each table present only when a row
//! of its kind is.

use std::fmt::Write;

use super::rows::{Check, FrameRun, LoadRow, StatusRun};

/// The rows as human-readable tables.
pub fn render_text(rows: &[LoadRow]) -> String {
    let frames: Vec<&FrameRun> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Frame(f) => Some(f),
            _ => None,
        })
        .collect();
    let status: Vec<&StatusRun> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Status(s) => Some(s),
            _ => None,
        })
        .collect();
    let checks: Vec<&Check> = rows
        .iter()
        .filter_map(|r| match r {
            LoadRow::Check(c) => Some(c),
            _ => None,
        })
        .collect();
    let mut out = String::new();
    if !frames.is_empty() {
        frames_table(&mut out, &frames);
        readers_table(&mut out, &frames);
        stalled_table(&mut out, &frames);
    }
    if !status.is_empty() {
        if !out.is_empty() {
            out.push('\n');
        }
        status_table(&mut out, &status);
    }
    if !checks.is_empty() {
        checks_table(&mut out, &checks);
    }
    out
}

/// One line a frame scenario: wall time, device time, lateness.
fn frames_table(out: &mut String, frames: &[&FrameRun]) {
    out.push_str("frames                                 load     n  wall s median (min–max)  device s  max lateness ms (before)\n");
    for f in frames {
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
}

/// What the readers of the loaded scenarios saw; nothing when none had readers.
fn readers_table(out: &mut String, frames: &[&FrameRun]) {
    let loaded: Vec<(&FrameRun, _)> = frames
        .iter()
        .filter_map(|f| f.readers.as_ref().map(|r| (*f, r)))
        .collect();
    if loaded.is_empty() {
        return;
    }
    out.push_str("\nreaders      readers/conns  events per reader min/median/max (monitor)  lagged readers (total)  missed end  JOB_ENDED delay ms p50/max\n");
    for (f, r) in loaded {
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

/// What the stalled client found on waking; nothing when no scenario had one.
fn stalled_table(out: &mut String, frames: &[&FrameRun]) {
    if !frames.iter().any(|f| f.stalled.is_some()) {
        return;
    }
    out.push_str("\nstalled client  window B  open status/telemetry streams  on waking: status received (lagged)  telemetry received (lagged)\n");
    for f in frames {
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

/// One line a `GetStatus` scenario: rate, errors, percentiles.
fn status_table(out: &mut String, status: &[&StatusRun]) {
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

/// Each check, met or MISSED.
fn checks_table(out: &mut String, checks: &[&Check]) {
    out.push_str("\nagainst the targets\n");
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_table_appears_only_with_its_rows() {
        assert_eq!(render_text(&[]), "");
        let check = LoadRow::Check(Check {
            what: "GetStatus p99 latency, idle".into(),
            value: 0.5,
            unit: "ms".into(),
            target: "≤ 5 ms on loopback".into(),
            met: false,
        });
        let text = render_text(&[check]);
        assert!(!text.contains("frames ") && !text.contains("GetStatus  "));
        assert!(text.contains("MISSED"), "{text}");
        assert!(text.contains("GetStatus p99 latency, idle"), "{text}");
    }
}
