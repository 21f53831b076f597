//! The human output of `postfitctl`: short aligned `label  value` blocks and one-line
//! events, units in the labels (µm, V, %, s, Hz).

use std::fmt::Write as _;

use postfit_proto as pb;

/// Label column width of the `label  value` blocks.
const LABEL_WIDTH: usize = 22;

/// `rows` as aligned `label  value` lines.
fn block(rows: &[(&str, String)]) -> String {
    let mut out = String::new();
    for (label, value) in rows {
        let _ = writeln!(out, "{label:<LABEL_WIDTH$}{value}");
    }
    out
}

macro_rules! enum_names {
    ($($fn_name:ident: $ty:ident, $prefix:literal;)*) => {
        $(
            /// The enum value's name without its prefix (`IDLE`), or its number.
            pub fn $fn_name(value: i32) -> String {
                pb::$ty::try_from(value).map_or_else(
                    |_| value.to_string(),
                    |v| v.as_str_name().trim_start_matches($prefix).to_owned(),
                )
            }
        )*
    };
}

enum_names! {
    state_name: ScannerState, "SCANNER_STATE_";
    clock_name: ClockKind, "CLOCK_KIND_";
    event_name: EventKind, "EVENT_KIND_";
    job_state_name: JobState, "JOB_STATE_";
    job_kind_name: JobKind, "JOB_KIND_";
    fit_source_name: FitSource, "FIT_SOURCE_";
    order_mode_name: FitOrderMode, "FIT_ORDER_MODE_";
    refit_name: RefitPolicy, "REFIT_POLICY_";
    drive_mode_name: DriveMode, "DRIVE_MODE_";
    sim_fault_name: SimFault, "SIM_FAULT_";
    refinement_stop_name: RefinementStop, "REFINEMENT_STOP_";
    prescan_state_name: PrescanState, "PRESCAN_STATE_";
    prescan_check_name: PrescanCheck, "PRESCAN_CHECK_";
    role_name: Role, "ROLE_";
}

/// An optional value, or `-`.
fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| v.to_string())
}

/// A timestamp in RFC 3339, or `-`.
fn time(t: Option<&prost_types::Timestamp>) -> String {
    opt(t)
}

/// `job-3  FRAME  RUNNING  42.0 %  line 3/8`.
pub fn job_summary(job: &pb::Job) -> String {
    let mut s = format!(
        "{}  {}  {}  {:.1} %",
        job.id,
        job_kind_name(job.kind),
        job_state_name(job.state),
        job.progress * 100.0
    );
    if !job.phase.is_empty() {
        let _ = write!(s, "  {}", job.phase);
    }
    s
}

/// The status block.
pub fn status(s: &pb::Status) -> String {
    let mut rows = vec![("state", state_name(s.state))];
    if let Some(d) = &s.device {
        rows.push((
            "device",
            format!(
                "{}, {} clock, {:.0} Hz sampling, drive {}..{} V, stroke {:.2}..{:.2} µm, y stroke {:.2}..{:.2} µm",
                d.kind,
                clock_name(d.clock).to_lowercase(),
                d.sample_rate_hz,
                d.drive_min_v,
                d.drive_max_v,
                d.stroke_min_um,
                d.stroke_max_um,
                d.y_stroke_min_um,
                d.y_stroke_max_um
            ),
        ));
        rows.push((
            "loop",
            match (d.host_loop, d.tracking) {
                (true, _) => "on the host (the backend turns a sample around)".to_string(),
                (false, true) => {
                    "on the backend (its own PID, with the daemon's checked gains)".to_string()
                }
                (false, false) => "none: prescans and closed-loop frames are refused".to_string(),
            },
        ));
        rows.push((
            "blocks",
            format!(
                "{} queued ahead, {}..{} samples",
                d.queue_blocks, d.min_block_samples, d.max_block_samples
            ),
        ));
    }
    rows.push(("device time (s)", format!("{:.3}", s.device_time_s)));
    rows.push(("max lateness (s)", format!("{:.6}", s.max_lateness_s)));
    rows.push(("frames completed", s.frames_completed.to_string()));
    rows.push((
        "control lease",
        s.control_holder.as_ref().map_or_else(
            || "free".to_owned(),
            |h| format!("held by {h} until {}", time(s.control_expires_at.as_ref())),
        ),
    ));
    rows.push(("job", s.job.as_ref().map_or("-".into(), job_summary)));
    rows.push(("fit", s.fit.as_ref().map_or("none".into(), fit_summary)));
    if let Some(f) = &s.fault {
        let job = if f.job_id.is_empty() {
            String::new()
        } else {
            format!(" (job {})", f.job_id)
        };
        let severity = pb::FaultSeverity::try_from(f.severity)
            .map_or("UNKNOWN", |s| s.as_str_name())
            .trim_start_matches("FAULT_SEVERITY_");
        rows.push((
            "fault",
            format!("{severity}: {} at {:.3} s{job}", f.reason, f.at_device_s),
        ));
    }
    block(&rows)
}

/// Who the caller is: its token's name and role.
pub fn identity(i: &pb::Identity) -> String {
    let name = if i.auth {
        i.name.clone()
    } else {
        format!("{} (the daemon checks no tokens)", i.name)
    };
    block(&[("name", name), ("role", role_name(i.role))])
}

/// `order 5 PRESCAN prescan-2, 4 coefficients/half, locked`.
fn fit_summary(f: &pb::Fit) -> String {
    let mut s = format!("order {} from {}", f.order, fit_source_name(f.source));
    if !f.prescan_id.is_empty() {
        let _ = write!(s, " {}", f.prescan_id);
    }
    if f.locked {
        s.push_str(", locked");
    }
    s
}

/// One line per status event: device time, kind, state, the job, the frame.
pub fn event_line(e: &pb::StatusEvent) -> String {
    let status = e.status.clone().unwrap_or_default();
    let mut s = format!(
        "{:>10.3} s  {:<17} {:<12}",
        status.device_time_s,
        event_name(e.kind),
        state_name(status.state)
    );
    if let Some(job) = &status.job {
        let _ = write!(s, " {}", job_summary(job));
        if !job.error.is_empty() {
            let _ = write!(s, "  error: {}", job.error);
        }
    }
    if !e.frame_id.is_empty() {
        let _ = write!(s, "  frame {}", e.frame_id);
    }
    if e.kind == pb::EventKind::ControlChanged as i32 {
        match &status.control_holder {
            Some(holder) => {
                let until = time(status.control_expires_at.as_ref());
                let _ = write!(s, "  control held by {holder} until {until}");
            }
            None => s.push_str("  control free"),
        }
    }
    if let Some(f) = &status.fault {
        let _ = write!(s, "  fault: {}", f.reason);
    }
    if e.lagged > 0 {
        let _ = write!(s, "  ({} events missed)", e.lagged);
    }
    s.trim_end().to_owned()
}

/// The scan settings block.
pub fn settings(s: &pb::ScanSettings) -> String {
    block(&[
        ("range (µm)", opt(s.range_um)),
        ("offset (µm)", opt(s.offset_um)),
        ("y offset (µm)", opt(s.y_offset_um)),
        ("pixels", opt(s.pixels)),
        ("lines", opt(s.lines)),
        ("line rate (Hz)", opt(s.line_rate_hz)),
        ("prescan cycles", opt(s.prescan_cycles)),
        ("fit order", opt(s.fit_order)),
        ("fit order mode", order_mode_name(s.fit_order_mode)),
        ("fit continuous", opt(s.fit_continuous)),
        ("refine iterations", opt(s.refine_iterations)),
        ("refit policy", refit_name(s.refit_policy)),
        ("refit max age (s)", opt(s.refit_max_age_s)),
        ("lead-in cycles", opt(s.lead_in_cycles)),
        ("drive mode", drive_mode_name(s.drive_mode)),
        ("monitor sensor", opt(s.monitor_sensor)),
        ("monitor max error (%)", opt(s.monitor_max_error_pct)),
        ("track drift", opt(s.track_drift)),
    ])
}

/// The rate lead-in's lines a preview adds to the learning, as a clause.
fn rate_lead_in(added: u32) -> String {
    match added {
        0 => String::new(),
        1 => " + 1 lead-in line to learn the drift's rate".into(),
        n => format!(" + {n} lead-in lines to learn the drift's rate"),
    }
}

/// What the daemon expects of scan settings (PreviewScanSettings).
pub fn settings_preview(p: &pb::ScanSettingsPreview) -> String {
    let s = p.settings.unwrap_or_default();
    let g = p.prescan_gains.unwrap_or_default();
    let nm = |v: Option<f64>| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.3} nm"));
    let mut out = block(&[
        ("range (µm)", opt(s.range_um)),
        ("line rate (Hz)", opt(s.line_rate_hz)),
        ("drive mode", drive_mode_name(s.drive_mode)),
        (
            "prescan gains",
            format!(
                "kp {} V/µm, ki {} V/(µm·s), kd {} V·s/µm ({})",
                g.kp_v_per_um, g.ki_v_per_um_s, g.kd_v_s_per_um, p.prescan_gains_source
            ),
        ),
        ("line period (s)", format!("{:.6}", p.line_period_s)),
        ("imaging (s)", format!("{:.3}", p.imaging_s)),
        (
            "learning",
            match (p.refits, p.rate_lead_in_lines) {
                (true, added) => format!(
                    "prescan {} lines + {}{}: {:.2}–{:.2} % of the imaging",
                    p.prescan_lines,
                    match p.max_refinements {
                        0 => "no refinement".to_owned(),
                        1 => format!("one pass of {} lines", p.refinement_pass_lines),
                        most => format!(
                            "a first pass of {} lines + up to {} more of {}",
                            p.refinement_pass_lines,
                            most - 1,
                            p.refinement_pass_lines.saturating_sub(1).max(1)
                        ),
                    },
                    rate_lead_in(added),
                    p.overhead_min_pct,
                    p.overhead_max_pct
                ),
                (false, 0) => {
                    "none: the fit in force is kept (or the mode does not learn)".to_owned()
                }
                (false, added) => format!(
                    "the fit in force is kept{}: {:.2} % of the imaging",
                    rate_lead_in(added),
                    p.overhead_min_pct
                ),
            },
        ),
        (
            "drift rate",
            match p.drift_rate_carried_for_s {
                Some(s) => format!("carried from this line's last frame, for {s:.2} s more"),
                None if p.rate_lead_in_lines > 0 => "none carried: learnt in the lead-in".into(),
                None => "none carried".into(),
            },
        ),
        (
            "sensor noise",
            match p.sensor_noise_nm {
                Some(v) => format!("σ {v:.1} nm ({})", p.sensor_noise_prescan_id),
                None => "- (no prescan yet)".into(),
            },
        ),
        ("tracking allowed", nm(p.tracking_allowed_nm)),
        ("refinement floor", nm(p.refinement_noise_floor_nm)),
        (
            "noise-limited below",
            p.noise_limited_below_um
                .map_or_else(|| "-".to_owned(), |v| format!("{v:.3} µm")),
        ),
    ]);
    let expected = |f: &pb::ExpectedFrame| {
        if !f.error.is_empty() {
            return format!("{}: failed: {}", f.label, f.error);
        }
        let mut text = format!(
            "{}: {} passes, {:.2} % ({:.2} s)",
            f.label, f.refinements, f.overhead_pct, f.overhead_s
        );
        if let Some(e) = f.rms_error_nm {
            let _ = write!(text, ", {e:.2} nm RMS");
        }
        if let Some(n) = f.noise_rms_nm {
            let _ = write!(text, ", {n:.2} nm noise");
        }
        text
    };
    for f in &p.measured_here {
        let _ = writeln!(out, "{:<LABEL_WIDTH$}{}", "measured here", expected(f));
    }
    for f in &p.envelope {
        let _ = writeln!(out, "{:<LABEL_WIDTH$}{}", "envelope map", expected(f));
    }
    if !p.envelope_source.is_empty() {
        let _ = writeln!(out, "{:<LABEL_WIDTH$}{}", "map", p.envelope_source);
    }
    for w in &p.warnings {
        let _ = writeln!(out, "{:<LABEL_WIDTH$}{w}", "warning");
    }
    out
}

/// The job block.
pub fn job(j: &pb::Job) -> String {
    let mut rows = vec![
        ("job", j.id.clone()),
        ("kind", job_kind_name(j.kind)),
        ("state", job_state_name(j.state)),
        ("progress (%)", format!("{:.1}", j.progress * 100.0)),
        ("phase", j.phase.clone()),
    ];
    if !j.error.is_empty() {
        rows.push(("error", j.error.clone()));
    }
    if !j.frame_id.is_empty() {
        rows.push(("frame", j.frame_id.clone()));
    }
    if !j.prescan_id.is_empty() {
        rows.push(("prescan", j.prescan_id.clone()));
    }
    rows.push(("started (device s)", format!("{:.3}", j.started_device_s)));
    if j.ended_device_s > 0.0 {
        rows.push(("ended (device s)", format!("{:.3}", j.ended_device_s)));
    }
    rows.push(("created", time(j.created_at.as_ref())));
    block(&rows)
}

/// Coefficients as `c0 c1 …` with enough digits to reuse.
fn coefficients(p: Option<&pb::Polynomial>) -> String {
    p.map_or_else(
        || "-".into(),
        |p| {
            p.coefficients
                .iter()
                .map(|c| format!("{c:.6}"))
                .collect::<Vec<_>>()
                .join("  ")
        },
    )
}

/// The fit block.
pub fn fit(f: &pb::Fit) -> String {
    let mut rows = vec![
        ("order", f.order.to_string()),
        ("source", fit_source_name(f.source)),
        ("forward c0.. (V)", coefficients(f.forward.as_ref())),
        ("backward c0.. (V)", coefficients(f.backward.as_ref())),
        ("locked", f.locked.to_string()),
        ("continuous", f.continuous.to_string()),
        ("refinements", f.refinements.to_string()),
    ];
    rows.extend(refinement_rows(f.refinement.as_ref()));
    rows.push(("correction", correction_summary(f)));
    if !f.prescan_id.is_empty() {
        rows.push(("prescan", f.prescan_id.clone()));
    }
    if let Some(r) = &f.residual {
        rows.push((
            "residual fwd/bwd (V)",
            format!("{:.4} / {:.4}", r.forward_rms_v, r.backward_rms_v),
        ));
    }
    if let Some(s) = &f.settings {
        rows.push((
            "for range/offset (µm)",
            format!("{} / {}", opt(s.range_um), opt(s.offset_um)),
        ));
        rows.push(("for line rate (Hz)", opt(s.line_rate_hz)));
    }
    rows.push(("created", time(f.created_at.as_ref())));
    rows.push(("created (device s)", format!("{:.3}", f.created_device_s)));
    block(&rows)
}

/// Why a refinement stopped, in words.
fn stop_words(stop: i32) -> String {
    match pb::RefinementStop::try_from(stop) {
        Ok(pb::RefinementStop::Converged) => "converged".into(),
        Ok(pb::RefinementStop::MaxIterations) => "iteration limit reached".into(),
        Ok(pb::RefinementStop::Carried) => "carried correction held".into(),
        Ok(pb::RefinementStop::Failed) => "failed".into(),
        _ => refinement_stop_name(stop).to_lowercase(),
    }
}

/// `4 iterations, errors 102.1 → 35.7 → 18.1 → 8.2 nm, kept #3, converged (noise
/// floor 2.5 nm), carried: no`. Drives are numbered from #0, the one the refinement
/// started from, as `Refinement.kept` numbers them.
pub fn refinement_summary(r: &pb::Refinement) -> String {
    let n = r.errors_nm.len();
    let errors = if n == 0 {
        "none measured".to_owned()
    } else {
        let list: Vec<String> = r.errors_nm.iter().map(|e| format!("{e:.1}")).collect();
        format!("{} nm", list.join(" → "))
    };
    let kept = match r.kept {
        _ if r.stop == pb::RefinementStop::Failed as i32 => "none kept".to_owned(),
        Some(k) => format!("kept #{k}"),
        None => format!("kept #{n} (the last correction, not measured)"),
    };
    let carried = if r.carried {
        "yes (from the previous frame)"
    } else if !r.carried_rejected.is_empty() {
        "rejected, refined afresh"
    } else {
        "no"
    };
    let stop = if r.stop == pb::RefinementStop::AtNoiseFloor as i32 {
        format!("at the noise floor ({:.1} nm)", r.noise_floor_nm)
    } else {
        format!(
            "{} (noise floor {:.1} nm)",
            stop_words(r.stop),
            r.noise_floor_nm
        )
    };
    format!(
        "{} iteration{}, errors {errors}, {kept}, {stop}, carried: {carried}",
        r.iterations,
        if r.iterations == 1 { "" } else { "s" },
    )
}

/// The `refinement` row (`-` when none is recorded), and `carried rejected` with the
/// reason when a carried correction was dropped.
fn refinement_rows(r: Option<&pb::Refinement>) -> Vec<(&'static str, String)> {
    let Some(r) = r else {
        return vec![("refinement", "-".into())];
    };
    let mut rows = vec![("refinement", refinement_summary(r))];
    if !r.carried_rejected.is_empty() {
        rows.push(("carried rejected", r.carried_rejected.clone()));
    }
    rows
}

/// The learned correction beyond the polynomials: `64 knots/half, 1.234 mV RMS`.
fn correction_summary(f: &pb::Fit) -> String {
    if f.correction_knots == 0 {
        "none (the polynomials alone)".into()
    } else {
        format!(
            "{} knots/half, {:.3} mV RMS",
            f.correction_knots,
            f.correction_rms_v * 1e3
        )
    }
}

/// A figure the daemon gives as 0 when an older record lacks it: `-` then.
fn recorded(v: f64, digits: usize) -> String {
    if v == 0.0 {
        "-".into()
    } else {
        format!("{v:.digits$}")
    }
}

/// The prescan block: its cycles, tracking (with the sensor's noise, and the
/// scanner's own: cycle-averaged and smoothed), the sensor's noise, the PID's gains, the
/// refinement that followed, and the residual of each order.
pub fn prescan(p: &pb::Prescan) -> String {
    let mut rows = vec![("prescan", p.id.clone())];
    if p.state != pb::PrescanState::Unspecified as i32 {
        rows.push(("state", prescan_state_name(p.state)));
    }
    if let Some(f) = &p.failure {
        rows.extend(failure_rows(p, f));
    }
    rows.extend([
        (
            "cycles",
            format!("{} used, {} dropped", p.cycles_used, p.cycles_dropped),
        ),
        ("duration (s)", format!("{:.3}", p.duration_s)),
        ("tracking RMS (µm)", recorded(p.tracking_rms_um, 4)),
        ("scanner tracking (nm)", recorded(p.tracking_averaged_nm, 2)),
        ("sensor noise (nm)", recorded(p.sensor_noise_nm, 2)),
    ]);
    if let Some(g) = &p.gains {
        rows.push((
            "PID gains",
            format!(
                "kp {} V/µm, ki {} V/(µm·s), kd {} V·s/µm, filter {} µs",
                g.kp_v_per_um,
                g.ki_v_per_um_s,
                g.kd_v_s_per_um,
                g.derivative_filter_s * 1e6
            ),
        ));
    }
    rows.extend(refinement_rows(p.refinement.as_ref()));
    let mut text = block(&rows);
    if p.residuals.is_empty() && p.failure.is_some() {
        let _ = write!(
            text,
            "{:<LABEL_WIDTH$}none: it failed before its fit",
            "residual RMS (V)"
        );
        return text;
    }
    let _ = write!(
        text,
        "{:<LABEL_WIDTH$}order  forward  backward",
        "residual RMS (V)"
    );
    for r in &p.residuals {
        let _ = write!(
            text,
            "\n{:<LABEL_WIDTH$}{:>5}  {:7.4}  {:8.4}",
            "", r.order, r.forward_rms_v, r.backward_rms_v
        );
    }
    text
}

/// A failed prescan's rows: why, where, and what it had recorded (never more than
/// it recorded: a prescan that failed before a whole kept line averaged none).
fn failure_rows(p: &pb::Prescan, f: &pb::PrescanFailure) -> Vec<(&'static str, String)> {
    let check = prescan_check_name(f.check).to_lowercase().replace('_', " ");
    let lines_planned = p
        .settings
        .as_ref()
        .and_then(|s| s.prescan_cycles)
        .unwrap_or(0);
    let recorded = if f.samples_recorded == 0 {
        format!(
            "nothing: it failed before the recording began (0 of {} samples)",
            f.samples_planned
        )
    } else {
        let averaged = if p.cycles_used == 0 {
            "none averaged (no whole line kept)".to_owned()
        } else {
            format!("{} averaged, {} dropped", p.cycles_used, p.cycles_dropped)
        };
        format!(
            "{} of {lines_planned} lines ({} of {} samples); {averaged}",
            f.lines_recorded, f.samples_recorded, f.samples_planned
        )
    };
    vec![
        ("failure", f.message.clone()),
        (
            "failed check",
            format!(
                "{check} (phase {}, device time {:.3} s)",
                f.phase, f.at_device_s
            ),
        ),
        ("recorded", recorded),
        (
            "fit",
            "none made from it (the fit in force was kept)".to_owned(),
        ),
    ]
}

/// The drift correction a frame ended with: `12 lines; forward offset +1.234 mV,
/// slope -0.456 mV; backward …`.
fn drift_tracking_summary(d: &pb::DriftTracking) -> String {
    format!(
        "{} lines; forward offset {:+.3} mV, slope {:+.3} mV; backward offset {:+.3} mV, slope {:+.3} mV",
        d.lines,
        d.forward_offset_v * 1e3,
        d.forward_slope_v * 1e3,
        d.backward_offset_v * 1e3,
        d.backward_slope_v * 1e3
    )
}

/// The truth metrics as `RMS 0.12 % (21 nm), max 0.4 %, noise 0.5 nm`.
fn truth_summary(t: &pb::TruthMetrics) -> String {
    format!(
        "RMS {:.3} % ({:.1} nm), max {:.3} %, noise {:.2} nm, ringing {:.2} nm",
        t.rms_error_pct, t.rms_error_nm, t.max_error_pct, t.noise_rms_nm, t.ringing_rms_nm
    )
}

/// The image's fidelity against the ideal image of the sample.
fn fidelity_summary(t: &pb::TruthMetrics) -> Option<String> {
    let height = t.height_rms_error_nm?;
    Some(format!(
        "height error {height:.2} nm RMS, fine-feature contrast {}",
        t.fine_contrast_ratio
            .map_or("- (not resolved at these pixels)".to_owned(), |r| format!(
                "{r:.3} of the ideal"
            ))
    ))
}

/// When a frame's job ran, in device time: the API gives the first line's start and
/// the duration of the whole job (prescan and lead-in included); the lines take
/// `lines / served_line_rate_hz`, so finished − started = duration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTimes {
    /// The job started (its prescan, if any, first), s.
    pub started_s: f64,
    /// The first line started, s.
    pub first_line_s: f64,
    /// The last line ended, s.
    pub finished_s: f64,
}

impl FrameTimes {
    /// The times of `f`.
    pub fn of(f: &pb::Frame) -> Self {
        let lines_s = if f.served_line_rate_hz > 0.0 {
            f64::from(f.lines) / f.served_line_rate_hz
        } else {
            0.0
        };
        let finished_s = f.started_device_s + lines_s;
        Self {
            started_s: finished_s - f.duration_s,
            first_line_s: f.started_device_s,
            finished_s,
        }
    }
}

/// The frame block (metadata; pixels go to files).
pub fn frame(f: &pb::Frame) -> String {
    let s = f.settings.unwrap_or_default();
    let mut rows = vec![
        ("frame", f.id.clone()),
        ("created", time(f.created_at.as_ref())),
        ("drive mode", drive_mode_name(f.drive_mode)),
        ("size (px)", format!("{} × {}", f.pixels, f.lines)),
        (
            "range/offset (µm)",
            format!("{} / {}", opt(s.range_um), opt(s.offset_um)),
        ),
        ("y offset (µm)", opt(s.y_offset_um)),
        ("line rate (Hz)", format!("{}", f.served_line_rate_hz)),
    ];
    let times = FrameTimes::of(f);
    rows.extend([
        ("started (device s)", format!("{:.3}", times.started_s)),
        (
            "first line (device s)",
            format!("{:.3}", times.first_line_s),
        ),
        ("finished (device s)", format!("{:.3}", times.finished_s)),
        ("duration (s)", format!("{:.3}", f.duration_s)),
        ("prescan+fit (s)", format!("{:.3}", f.prescan_duration_s)),
    ]);
    if !f.prescan_id.is_empty() {
        rows.push(("prescan", f.prescan_id.clone()));
    }
    if let Some(fit) = &f.fit {
        rows.push(("fit", fit_summary(fit)));
        if let Some(r) = &fit.refinement {
            rows.extend(refinement_rows(Some(r)));
        }
    }
    if let Some(d) = f.drift_since_previous_fit_v {
        rows.push(("fit drift (V RMS)", format!("{d:.4}")));
    }
    if let Some(d) = &f.drift_tracking {
        rows.push(("drift tracking", drift_tracking_summary(d)));
    }
    if let Some(t) = &f.truth {
        rows.push(("truth", truth_summary(t)));
        if let Some(fidelity) = fidelity_summary(t) {
            rows.push(("image vs ideal", fidelity));
        }
    }
    let monitored: Vec<f64> = f
        .monitor_error_pct
        .iter()
        .copied()
        .filter(|e| e.is_finite())
        .collect();
    if !monitored.is_empty() {
        let worst = monitored.iter().copied().fold(0.0, f64::max);
        let mean = monitored.iter().sum::<f64>() / monitored.len() as f64;
        let how = if f.drive_mode == pb::DriveMode::ClosedLoop as i32 {
            "the loop's own tracking error"
        } else {
            "sensor read, not fed back"
        };
        rows.push((
            "monitored error (%)",
            format!("mean {mean:.3}, worst line {worst:.3} ({how})"),
        ));
    }
    for w in &f.warnings {
        rows.push(("warning", w.clone()));
    }
    for file in &f.files {
        rows.push(("file (daemon side)", file.clone()));
    }
    block(&rows)
}

/// Stored frames as a table, newest first.
pub fn frames(list: &pb::ListFramesResponse) -> String {
    let mut out = format!(
        "{:<16} {:<28} {:<11} {:>11} {:>10} {:>9} {:>9} {:>7}\n",
        "frame", "created", "mode", "size (px)", "range (µm)", "rate (Hz)", "time (s)", "RMS %"
    );
    for f in &list.frames {
        let s = f.settings.unwrap_or_default();
        let _ = writeln!(
            out,
            "{:<16} {:<28} {:<11} {:>11} {:>10} {:>9} {:>9.2} {:>7}",
            f.id,
            // To the second: the column's width.
            time(
                f.created_at
                    .map(|t| prost_types::Timestamp { nanos: 0, ..t })
                    .as_ref()
            ),
            drive_mode_name(f.drive_mode),
            format!("{}×{}", f.pixels, f.lines),
            opt(s.range_um),
            format!("{:.3}", f.served_line_rate_hz),
            f.duration_s,
            f.truth
                .as_ref()
                .map_or("-".into(), |t| format!("{:.3}", t.rms_error_pct)),
        );
    }
    if !list.next_page_token.is_empty() {
        let _ = writeln!(
            out,
            "(the newest {}; older frames are stored: --limit 0 lists them all)",
            list.frames.len()
        );
    }
    out
}

/// The lease block, with the line to paste into a shell.
pub fn lease(l: &pb::ControlLease) -> String {
    let mut out = block(&[
        ("lease", l.lease_id.clone()),
        ("holder", l.holder.clone()),
        ("expires", time(l.expires_at.as_ref())),
    ]);
    let _ = writeln!(out, "\nexport POSTFIT_LEASE={}", l.lease_id);
    out
}

/// The simulator's truth of a frame: the metrics and the size.
pub fn truth(t: &pb::FrameTruth) -> String {
    let mut rows = vec![
        ("frame", t.frame_id.clone()),
        ("size (px)", format!("{} × {}", t.pixels, t.lines)),
    ];
    if let Some(m) = &t.metrics {
        rows.push(("RMS error (%)", format!("{:.4}", m.rms_error_pct)));
        rows.push(("max error (%)", format!("{:.4}", m.max_error_pct)));
        rows.push(("RMS error (nm)", format!("{:.2}", m.rms_error_nm)));
        rows.push(("noise (nm RMS)", format!("{:.3}", m.noise_rms_nm)));
        rows.push(("ringing (nm RMS)", format!("{:.3}", m.ringing_rms_nm)));
    }
    rows.push((
        "true x (µm)",
        "per pixel in --json (traceXUm, retraceXUm)".into(),
    ));
    block(&rows)
}

/// The header of the telemetry columns.
pub const TELEMETRY_HEADER: &str = "      t (s)  reference (µm)  measured (µm)  drive (V)";

/// One telemetry batch as rows of the columns of [`TELEMETRY_HEADER`].
pub fn telemetry_rows(b: &pb::TelemetryBatch) -> String {
    let mut out = String::new();
    let n = b.device_time_s.len();
    let at = |v: &[f64], i: usize| v.get(i).copied().unwrap_or(f64::NAN);
    for i in 0..n {
        let _ = writeln!(
            out,
            "{:>11.5} {:>15.4} {:>14.4} {:>10.4}",
            b.device_time_s[i],
            at(&b.reference_um, i),
            at(&b.measured_um, i),
            at(&b.drive_v, i)
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_control_change_names_the_holder_or_says_control_is_free() {
        let mut e = pb::StatusEvent {
            kind: pb::EventKind::ControlChanged as i32,
            status: Some(pb::Status {
                control_holder: Some("afm-a".into()),
                ..Default::default()
            }),
            ..Default::default()
        };
        let line = event_line(&e);
        assert!(line.contains("CONTROL_CHANGED"), "{line}");
        assert!(line.contains("control held by afm-a until "), "{line}");
        e.status.as_mut().unwrap().control_holder = None;
        let line = event_line(&e);
        assert!(line.ends_with("control free"), "{line}");
    }

    #[test]
    fn enum_names_lose_their_prefix() {
        assert_eq!(state_name(pb::ScannerState::Scanning as i32), "SCANNING");
        assert_eq!(job_state_name(pb::JobState::Done as i32), "DONE");
        assert_eq!(state_name(99), "99");
    }

    #[test]
    fn a_refinement_reads_as_one_line() {
        let r = pb::Refinement {
            errors_nm: vec![102.1, 35.7, 18.1, 8.2],
            kept: Some(3),
            stop: pb::RefinementStop::Converged as i32,
            noise_floor_nm: 2.5,
            iterations: 4,
            ..Default::default()
        };
        assert_eq!(
            refinement_summary(&r),
            "4 iterations, errors 102.1 → 35.7 → 18.1 → 8.2 nm, kept #3, converged (noise floor 2.5 nm), carried: no"
        );
        let carried = pb::Refinement {
            errors_nm: vec![9.0],
            kept: None,
            stop: pb::RefinementStop::Carried as i32,
            carried: true,
            iterations: 1,
            ..r.clone()
        };
        assert_eq!(
            refinement_summary(&carried),
            "1 iteration, errors 9.0 nm, kept #1 (the last correction, not measured), carried correction held (noise floor 2.5 nm), carried: yes (from the previous frame)"
        );
        let rejected = pb::Refinement {
            carried_rejected: "measured 40.0 nm, above 12.0 nm".into(),
            ..r
        };
        let rows = refinement_rows(Some(&rejected));
        assert!(
            rows[0].1.ends_with("carried: rejected, refined afresh"),
            "{rows:?}"
        );
        assert_eq!(
            rows[1],
            ("carried rejected", "measured 40.0 nm, above 12.0 nm".into())
        );
        assert_eq!(refinement_rows(None), vec![("refinement", "-".into())]);
    }

    #[test]
    fn blocks_are_aligned() {
        let text = block(&[("a", "1".into()), ("longer (µm)", "2".into())]);
        for line in text.lines() {
            assert_eq!(line.chars().count(), LABEL_WIDTH + 1, "{line:?}");
        }
    }
}
