//! The prescan job, as named steps over the [`Device`]: approach the line's start
//! closed-loop, record the PID prescan, fit the averaged drive, refine it open-loop
//! with the sensor on, and put the fit in force (a success clears a fault).
//!
//! The closed-loop steps go one sample at a time ([`Device::sample`]): sample `n`'s
//! reading sets sample `n + 1`'s drive. Refinement's drive does not depend on its
//! readings within a cycle, but the learning sequence consumes them as they come, so
//! it steps too.
//!
//! The gates judge the scanner, not its sensor ([`postfit_core::postfit::tracking`]):
//! the sensor's noise is estimated from the prescan's readings, and the tracking error
//! is judged cycle-averaged and smoothed. The refinement runs until its stopping rule
//! ([`Convergence`]) says it has converged, at most `refine_iterations` times, and
//! keeps the best drive it measured. That drive is carried to the next frame of the
//! same line ([`Learned`]), with the drift the frame that drove it measured over its
//! image folded in: the next prescan and fit still run (they check the scanner
//! and the sensor, and are where a fresh refinement starts), the first learning pass
//! checks the carried drive and takes one learning step from it (the drift since the
//! last frame, mostly an offset and a span, with it), and a drive that no longer holds
//! is dropped for a fresh refinement.

use std::time::SystemTime;

use super::phase::{Phase, PhaseKind};
use super::scanner::Reading;
use super::scheme::{Draft, Learned};
use super::thread::{Closures, Device, Pass, Stop};
use super::{FitRecord, FitSource, PrescanCheck, PrescanFailed, PrescanRecord, ScannerState};
use crate::records::{Refinement, RefinementStop};
use postfit_core::control::{Pid, PidGains, ScanLine};
use postfit_core::postfit::correction::correction_window;
use postfit_core::postfit::drift::corrects_live;
use postfit_core::postfit::refine::{refine_drive, sensitivity_um_per_v};
use postfit_core::postfit::sequence::entry_ramp_samples;
use postfit_core::postfit::tracking::{
    K_FLOOR, allowed_um, smooth_periodic, smoothed_rms_um, smoothing_window, split_affine,
    with_common_offset_scaled,
};
use postfit_core::postfit::{
    AveragedCycle, Convergence, Correction, Fit, FitReport, LearningSequence, PrescanSequence,
    TrackingRecorder, TrackingReport, Verdict,
};

/// The smallest part of the line a refinement pass must see the scanner span: a pass
/// is judged by whether the scanner followed its drive (a stuck drive, a saturated
/// sensor span next to nothing), not by its error, since the refinement is judged by
/// where it ends. Its first pass starts from the unrefined fit, which at 1 µm is tens
/// of per cent off (the prescan's noisy drive shakes the hysteresis, and at a small
/// range that is a large part of the loop).
const PASS_MIN_SPAN_FRACTION: f64 = crate::acquisition::monitor::MIN_SPAN_FRACTION;

/// The largest error of a carried drive's pass, as a fraction of the range, that is
/// corrected from that pass alone (one learning step) and used without measuring
/// again, when its shape holds ([`CARRY_TOLERANCE`]): what drift moves between frames
/// is mostly an offset and a span, tens to hundreds of nanometres on a scanner just
/// switched on (creep), which at 1 µm is several per cent of the range. A drive off by
/// more than this (and than [`CARRY_DRIFT_TRACKED_UM`] where the drift is tracked) is
/// not drifted but lost, and is learned pass by pass. The scanner does not answer an
/// offset by the fit's average slope (more, for a shift of its whole loop), so the
/// step leaves part of a large offset either way, and where the drift is tracked it
/// leaves half the common offset on purpose ([`CARRIED_COMMON_OFFSET_SHARE`]): the
/// frame's drift tracking takes it out. A limit of 25 % met the 2 %
/// overhead everywhere but could not bring back a scanner drifted for 30 minutes; 1 %
/// refined most small ranges pass by pass (BENCHMARKS.md, "a faster approach, the
/// carried drive learning in one pass").
const CARRY_AFFINE_MAX_FRACTION: f64 = 0.03;

/// Drift between frames is nanometres, not a part of the range: a minute-long frame
/// at slow lines warms up and creeps by 20–180 nm at any range, 4–36 % of 0.5 µm. Where
/// the frame's drift is tracked (`track_drift` and `monitor_sensor`, with a lead-in), a
/// carried pass off by up to this much, µm, is also corrected in one step: what the
/// step leaves of the offset, the tracking takes out, two thirds of it over the
/// default 2 lead-in lines and the rest in the image's first lines. Of the second
/// frames that 3 % alone refined on for 2–8 passes (after 562b2c3, the noise
/// shrinkage), this and [`CARRY_DRIFT_LIVE_UM`] hold 8 of 9 on Bouc–Wen (0.5–2 µm)
/// and all 13 on Prandtl–Ishlinskii (0.5–5 µm) in one pass (1.97 % of a frame), each
/// within 2 nm RMS of before; 50 nm on every line left 2 and 8 refined on; 200 nm on
/// every line made 0.5 µm at 40 lines/s 44 → 64 nm, where the tracker's gain is 0.05
/// a line (0.025 then; BENCHMARKS.md, "the sensor's noise kept out of the learned
/// drive"). At most [`CARRY_DRIFT_TRACKED_FRACTION`] of the range, on lines not
/// corrected live.
const CARRY_DRIFT_TRACKED_UM: f64 = 0.1;

/// At most this fraction of the range is corrected in one step from a carried pass
/// where the drift is tracked between lines only (not live): on a small scan a step
/// that large walks the hysteresis for lines after it (Bouc–Wen's minor loops do not
/// close), faster than the tracker's gain follows. At 0.5 µm and 40 lines/s a carried
/// pass 95 nm off, corrected in one step, left the image 38 nm off at its first line
/// and 75 nm at its eighth (69 nm RMS, noise 1.24 nm); refined afresh instead, 30.9 nm
/// and 0.46 nm, in 3.15 % of a frame (BENCHMARKS.md, the eleventh session's
/// envelope).
const CARRY_DRIFT_TRACKED_FRACTION: f64 = 0.1;

/// [`CARRY_DRIFT_TRACKED_UM`] on lines also corrected live (2 lines/s and slower),
/// µm: the live loop takes out what the step left of the common offset within a
/// quarter of a second (an eighth, when this was measured). It held the
/// Prandtl–Ishlinskii plant's 2–5 µm frames at 0.25–1 lines/s, whose creep moved
/// them by 120–180 nm, in one pass (2.5 → 3.8 nm RMS at worst, within the 5 nm
/// asked).
const CARRY_DRIFT_LIVE_UM: f64 = 0.2;

/// The share of a carried pass's common offset (both halves' mean: the whole loop
/// moved by drift since the last frame) that its one learning step takes, where the
/// frame's drift is tracked: its lead-in and drift tracking take the rest (an
/// untracked frame takes it whole, with nothing after it to take the rest). The step
/// is scaled by the fit's average slope, but a scanner answers a shift of its whole
/// loop by more: by its small-signal `d`, once settled, on both simulated plants (a
/// hysteretic loop shifted whole), and on the line right after the shift by 1.0–3.1
/// times the average slope from 0.3 to 15 µm (`postfit-sim plant`, a triangle's
/// halves shifted alike, BENCHMARKS.md). Taken whole, a pass 68 nm off at 18 µm and 4
/// lines/s (Prandtl–Ishlinskii) left the lead-in's first line 40 nm the other way,
/// and the image's lines curved back over its first eight (1.12 nm of noise); half
/// lands the first line within about half the step either way (0.94 nm). The
/// halves' difference, their slopes and the shape are stepped as before.
const CARRIED_COMMON_OFFSET_SHARE: f64 = 0.5;

/// The largest error of a carried drive's pass, µm, that one learning step corrects
/// ([`CARRY_AFFINE_MAX_FRACTION`] of the range, or the drift allowance where the
/// frame's drift is `tracked`, larger on lines also corrected `live`).
fn carried_step_below_um(range_um: f64, tracked: bool, live: bool) -> f64 {
    let drift_um = match (tracked, live) {
        (false, _) => 0.0,
        (true, false) => CARRY_DRIFT_TRACKED_UM.min(CARRY_DRIFT_TRACKED_FRACTION * range_um),
        (true, true) => CARRY_DRIFT_LIVE_UM,
    };
    (CARRY_AFFINE_MAX_FRACTION * range_um).max(drift_um)
}

/// A carried correction holds when its first pass measures, offset and slope left
/// out, at most this many times what the previous frame's refinement ended at (plus
/// the noise floor's allowance), or at most [`CARRY_SHAPE_GOOD_FRACTION`] of the
/// range; past both the scanner has changed, and the refinement starts afresh.
/// Offset and slope are what drift moves between frames (creep, warm-up): the same
/// pass measures them, and corrects them.
const CARRY_TOLERANCE: f64 = 2.0;

/// A carried correction whose shape error is within this fraction of the range
/// holds however well the last frame ended. Its one learning step then takes out
/// most of that shape: the shape's components learn at once what a pass measures
/// well above the noise, so a held drive images below what it measured (and within
/// the 0.1 % asked at 18 µm, where this allows 27 nm). Over 10–18 µm at 0.25 lines/s
/// the last frame ends a few nanometres off (0.02 %), and the warm-up changes the
/// loop's shape over a minute-long frame by up to 0.1 % of the range; this is a
/// margin over that. Twice the last frame's shape alone dropped a drive 14 nm off at
/// 18 µm for a fresh refinement starting 340 nm off (BENCHMARKS.md, "the image's
/// drift carried"). At 0.1 % of the range, Bouc–Wen at 10 µm (both seeds) dropped a
/// drive 10.2 nm off, whose last frame had ended at 2.1 nm: refined afresh, it took 7
/// passes, 5.1 % of a frame, to image 3.2 nm; held, it images 6.7 nm in one pass
/// (BENCHMARKS.md, the fourteenth session).
const CARRY_SHAPE_GOOD_FRACTION: f64 = 0.0015;

/// The largest shape error (offset and slope per half left out), µm, at which a
/// drive carried from the last frame holds: twice what that frame ended at plus the
/// noise floor's allowance ([`CARRY_TOLERANCE`]), or [`CARRY_SHAPE_GOOD_FRACTION`] of
/// `range_um`, whichever is larger. A NaN last shape leaves only the second.
fn carried_holds_below_um(last_shape_um: f64, noise_floor_um: f64, range_um: f64) -> f64 {
    (CARRY_TOLERANCE * last_shape_um + K_FLOOR * noise_floor_um)
        .max(CARRY_SHAPE_GOOD_FRACTION * range_um)
}

/// The passes a refinement keeps however many lines a frame's lead-in takes from it
/// to learn the drift's rate: most refinements have converged by then (3–5 passes
/// over the envelope's grid), and those that go on mostly chase the creep that the
/// lead-in then learns (the Prandtl–Ishlinskii scanner at 4 lines/s: 8 passes, each
/// 10–20 nm off by the creep since the last).
const PASSES_KEPT_FROM_LEAD_IN: usize = 4;

/// The most passes of a refinement of at most `iterations` whose frame's lead-in
/// takes `reserved_lines` from it: one fewer a line, down to
/// [`PASSES_KEPT_FROM_LEAD_IN`] (or `iterations`, when fewer).
pub(super) fn passes_beside_lead_in(iterations: usize, reserved_lines: usize) -> usize {
    iterations
        .saturating_sub(reserved_lines)
        .max(iterations.min(PASSES_KEPT_FROM_LEAD_IN))
}

/// The drive a refinement ends with, and its record.
struct Refined {
    /// The polynomials.
    fit: Fit,
    /// The sampled correction.
    correction: Option<Correction>,
    /// How it went.
    record: Option<Refinement>,
}

/// The slowest closed-loop approach to a line's start, µm/s: the whole stroke (20 µm
/// on the simulator) in 2 s at most, well within what the high-gain loop tracks.
const MIN_APPROACH_UM_PER_S: f64 = 10.0;

/// The speed of the closed-loop approach to `line`'s start, µm/s: the scan speed of a
/// line across the whole stroke (`stroke_um`, when the backend knows it; else the
/// line's own) at the line's rate, never slower than [`MIN_APPROACH_UM_PER_S`]. The
/// prescan's gains are chosen by the line rate alone and track a full-stroke line at
/// that rate (the envelope's 18 µm row), so they track this ramp too. At the line's
/// own scan speed a small range made the approach long: 2 µm back from the check
/// after a save took 0.8 of a line at 1 µm and 4 lines/s, and the 13.6 µm from rest
/// to the start of a 0.5 µm line at 40 lines/s 13.6 lines, 5.3 % of a 256-line frame.
fn approach_speed_um_per_s(line: &ScanLine, stroke_um: (f64, f64)) -> f64 {
    let (lo, hi) = stroke_um;
    let span_um = if hi > lo { hi - lo } else { 0.0 };
    (2.0 * span_um.max(line.range_um()) * line.line_rate_hz()).max(MIN_APPROACH_UM_PER_S)
}

/// What the recording step hands to the fit.
struct Recorded {
    /// The averaged controller output.
    average: AveragedCycle,
    /// Device time the recording took, s.
    duration_s: f64,
    /// How the loop tracked, and the sensor's noise, from the kept cycles.
    tracking: TrackingReport,
    /// The gains it ran with.
    gains: PidGains,
}

impl Device {
    /// A prescan job: prescan, fit, refine; a success clears a fault.
    pub(super) fn prescan_job(&mut self) -> Result<(), Stop> {
        let line = self.line()?;
        let started = self.io().time_s();
        self.enter_line(&line, started);
        self.plan_progress(self.prescan_samples(&line));
        self.prescan_and_fit(&line, 0)?;
        Ok(())
    }

    /// The scan line of the settings in force.
    pub(super) fn line(&self) -> Result<ScanLine, Stop> {
        self.settings()
            .validate(self.limits())
            .map_err(|e| Stop::Failed(format!("invalid setting {e}")))
    }

    /// Samples a prescan + refinement takes (for progress).
    pub(super) fn prescan_samples(&self, line: &ScanLine) -> usize {
        let refine = self.settings().refine();
        line.samples()
            * (self.settings().prescan_cycles as usize + refine.iterations * refine.cycles)
    }

    /// Steps 1 and 2: approach the line start closed-loop, prescan, fit, refine; the
    /// new fit goes into force (and to disk as the last good fit). A prescan that
    /// fails (not one cancelled) is kept all the same, with its failure and what it
    /// had recorded, and the job names it; the fit in force stays as it was.
    pub(super) fn prescan_and_fit(
        &mut self,
        line: &ScanLine,
        reserved_lines: usize,
    ) -> Result<String, Stop> {
        let started = self.io().time_s();
        *self.draft() = Draft::default();
        let mut refinement = None;
        let result = self.try_prescan_and_fit(line, started, reserved_lines, &mut refinement);
        let Err(stop) = result else {
            return result;
        };
        if matches!(stop, Stop::Failed(_) | Stop::Fault(_) | Stop::Hardware(_)) {
            let id = self.keep_failed_prescan(line, started, refinement, &stop);
            if let Some(job) = self.job_mut() {
                job.prescan_id = Some(id);
            }
        }
        Err(stop)
    }

    /// `stop`, with `check` named as what failed the prescan (unless a step within
    /// named its own, or the backend failed).
    pub(super) fn failing(&mut self, check: PrescanCheck, stop: Stop) -> Stop {
        if matches!(stop, Stop::Failed(_) | Stop::Fault(_)) {
            self.draft().check.get_or_insert(check);
        }
        stop
    }

    /// Stores the failed prescan's record: what it had made up to `stop` (the whole
    /// kept lines averaged, the residuals if it was fitted, the refinement's passes),
    /// and why it failed. Its id.
    fn keep_failed_prescan(
        &mut self,
        line: &ScanLine,
        started: f64,
        mut refinement: Option<Refinement>,
        stop: &Stop,
    ) -> String {
        let draft = std::mem::take(self.draft());
        let reason = match stop {
            Stop::Failed(m) | Stop::Fault(m) => m.clone(),
            Stop::Hardware(e) => format!("the scanner failed: {e}"),
            Stop::Cancelled | Stop::Shutdown => String::new(),
        };
        let check = match stop {
            Stop::Hardware(_) => PrescanCheck::Hardware,
            _ => draft.check.unwrap_or(PrescanCheck::Other),
        };
        let now = self.io().time_s();
        let phase = self.job().map_or(Phase::Prescan, |j| j.phase);
        let settings = self.settings().prescan();
        let (samples_recorded, lines_recorded) = draft.recorded;
        let duration_s = draft.recording_s.unwrap_or(now - started);
        if let Some(r) = refinement.as_mut() {
            r.stop = RefinementStop::Failed;
            r.kept = None;
            r.duration_s = draft.refine_started_s.map_or(0.0, |from| now - from);
        }
        let finite = |x: f64| Some(x).filter(|x| x.is_finite());
        let id = self.next_prescan_id();
        tracing::warn!(prescan_id = %id, check = check.name(), %phase, samples_recorded, "the prescan failed; its record is kept");
        self.remember_prescan(PrescanRecord {
            id: id.clone(),
            average: draft.average.unwrap_or(AveragedCycle {
                forward: Vec::new(),
                backward: Vec::new(),
                cycles_used: 0,
            }),
            sweep: draft.sweep,
            cycles_dropped: settings.discard_cycles.min(lines_recorded),
            duration_s,
            started_device_s: started,
            settings: self.settings().clone(),
            tracking_rms_um: draft.tracking.and_then(|t| finite(t.raw_rms_um)),
            fit_duration_s: now - started - duration_s,
            fit_compute_s: draft.fit_compute_s,
            tracking_averaged_um: draft.tracking.and_then(|t| finite(t.averaged_rms_um)),
            sensor_noise_um: draft.tracking.and_then(|t| finite(t.sensor_noise_um)),
            gains: draft.gains,
            refinement,
            failure: Some(PrescanFailed {
                reason,
                check,
                phase,
                at_device_s: now,
                samples_recorded,
                samples_planned: settings.cycles * line.samples(),
                lines_recorded,
            }),
        });
        id
    }

    fn try_prescan_and_fit(
        &mut self,
        line: &ScanLine,
        started: f64,
        reserved_lines: usize,
        refinement: &mut Option<Refinement>,
    ) -> Result<String, Stop> {
        if !self.info().closed_loop && !self.info().tracking {
            return Err(Stop::Failed(format!(
                "the {} backend can neither turn a sample around nor run a loop itself: it cannot prescan; set a fit (SetFit) and the refit policy to never",
                self.info().kind
            )));
        }
        self.set_state(ScannerState::Prescanning);
        self.set_phase(Phase::Approach);
        self.sensor(true)?;
        self.first_reading()?;
        // The approach faults only for want of a reading.
        self.approach_closed_loop(line, self.io().y_um)
            .map_err(|e| self.failing(PrescanCheck::SensorDropout, e))?;
        self.set_phase(Phase::Prescan);
        let recorded = self.record_prescan(line, started)?;
        self.set_state(ScannerState::Fitting);
        self.set_phase(Phase::Fit);
        let fit_clock = std::time::Instant::now();
        let report = self.fit_average(line, &recorded.average)?;
        let fit_compute_s = fit_clock.elapsed().as_secs_f64();
        self.draft().fit_compute_s = fit_compute_s;
        self.draft().refine_started_s = Some(self.io().time_s());
        let refined = self.refine_fit(
            line,
            report.fit.clone(),
            &recorded.tracking,
            reserved_lines,
            refinement,
        )?;
        let fit = refined.fit;
        let table =
            postfit_core::postfit::correction::drive_line(&fit, refined.correction.as_ref(), line);
        // A fit the amplifier cannot follow would be cut on every line of the frame.
        self.check_slew(&table, line)
            .map_err(|e| {
                Stop::Fault(format!(
                    "the fitted drive is too steep for the amplifier: {e}"
                ))
            })
            .map_err(|e| self.failing(PrescanCheck::SteepDrive, e))?;
        let prescan_id = self.next_prescan_id();
        let refinements = refined.record.as_ref().map_or(0, |r| r.errors_um.len());
        self.remember_prescan(PrescanRecord {
            id: prescan_id.clone(),
            average: recorded.average,
            sweep: report.sweep.clone(),
            cycles_dropped: self.settings().prescan().discard_cycles,
            duration_s: recorded.duration_s,
            started_device_s: started,
            settings: self.settings().clone(),
            tracking_rms_um: Some(recorded.tracking.raw_rms_um),
            fit_duration_s: self.io().time_s() - started - recorded.duration_s,
            fit_compute_s,
            tracking_averaged_um: Some(recorded.tracking.averaged_rms_um),
            sensor_noise_um: Some(recorded.tracking.sensor_noise_um),
            gains: Some(recorded.gains),
            refinement: refined.record.clone(),
            failure: None,
        });
        if let Some(job) = self.job_mut() {
            job.prescan_id = Some(prescan_id.clone());
        }
        self.install_fit(FitRecord {
            fit,
            source: FitSource::Prescan,
            created_at: SystemTime::now(),
            created_device_s: self.io().time_s(),
            prescan_id: Some(prescan_id.clone()),
            settings: self.settings().clone(),
            residual: report.residual,
            locked: false,
            refinements,
            restored: false,
            correction: refined.correction,
            refinement: refined.record,
        });
        // The scanner tracked and fitted: whatever fault there was is gone.
        self.clear_fault_by_prescan();
        Ok(prescan_id)
    }

    /// The sensor's reading at the start of the next sample, or a fault naming `during`
    /// when there is none (a dropout): a closed loop must not run blind.
    pub(super) fn reading(&self, during: &str) -> Result<f64, Stop> {
        if self.io().reading_um.is_finite() {
            Ok(self.io().reading_um)
        } else {
            Err(Stop::Fault(super::thread::dropout(during)))
        }
    }

    /// Moves the reference from where the scanner is to the line's start at the scan
    /// speed, with the prescan PID closed (and y from where it is to `y_to_um`): the
    /// prescan (or a closed-loop frame) then starts on the line.
    pub(super) fn approach_closed_loop(
        &mut self,
        line: &ScanLine,
        y_to_um: f64,
    ) -> Result<(), Stop> {
        let y_from = self.io().y_um;
        let from = self.reading("when switched on")?;
        let to = line.reference(0);
        let speed_um_per_s = approach_speed_um_per_s(line, self.info().stroke_um);
        let dt = 1.0 / self.info().sample_rate_hz;
        let steps = (((to - from).abs() / speed_um_per_s / dt).ceil() as usize).max(1);
        let gains = self.prescan_gains();
        let mut pid = Pid::new(gains, dt, self.info().drive_min_v, self.info().drive_max_v);
        pid.reset(self.io().drive_v, from);
        let ramp = |k: usize| {
            let f = (k + 1) as f64 / steps as f64;
            (
                f64::NAN,
                from + (to - from) * f,
                y_from + (y_to_um - y_from) * f,
            )
        };
        self.closed_pass(
            steps,
            &mut pid,
            gains,
            "on the way to the line start",
            &mut Closures(ramp, |_: usize, _: &Reading| {}),
        )
    }

    /// The prescan PID's gains for the line in force: the schedule's point for the
    /// line rate asked for, or the operator's explicit gains. The rate asked, not the
    /// one served: a line is a whole number of samples, so 3 lines/s at 100 kHz is
    /// served at 2.99994, and a point "from 3 lines/s" serves it.
    pub(super) fn prescan_gains(&self) -> PidGains {
        self.config()
            .prescan_pid
            .gains(self.settings().line_rate_hz)
    }

    /// The PID prescan: runs the sequence closed-loop, checks the slew limit did not
    /// cut the recorded drive and that the loop tracked, and returns the average.
    fn record_prescan(&mut self, line: &ScanLine, started: f64) -> Result<Recorded, Stop> {
        let (min_v, max_v) = (self.info().drive_min_v, self.info().drive_max_v);
        let settings = self.settings().prescan();
        let gains = self.prescan_gains();
        let mut seq = PrescanSequence::new(
            line,
            gains,
            settings,
            (min_v, max_v),
            self.io().drive_v,
            self.io().reading_um,
        )
        .map_err(|e| Stop::Failed(e.to_string()))?;
        let reference = line.reference_line();
        self.draft().gains = Some(gains);
        // Cuts count from the first recorded cycle: the dropped first cycle may start
        // with a step from the approach's last drive.
        let mut cut_before = self.io().slew_limited_samples;
        let mut tracking = TrackingRecorder::new(line.samples(), settings.discard_cycles);
        let n = line.samples();
        let record_from = settings.discard_cycles * n;
        let (looped, k) = if self.info().closed_loop {
            let mut k = 0usize;
            let looped = loop {
                if k.is_multiple_of(n) && k < seq.progress().1 {
                    // A fault armed for this line (`prescan i`) strikes as it begins.
                    self.strike_armed_counted(
                        PhaseKind::Prescan,
                        (k / n) as u32 + 1,
                        settings.cycles as u32,
                    );
                }
                let reading = match self.reading("during the prescan") {
                    Ok(reading) => reading,
                    Err(e) => break Err(self.failing(PrescanCheck::SensorDropout, e)),
                };
                if k == record_from {
                    cut_before = self.io().slew_limited_samples;
                }
                if k < seq.progress().1 {
                    tracking.push(reference[k % reference.len()], reading);
                }
                let Some(v) = seq.step(reading) else {
                    break Ok(());
                };
                if let Err(e) = self.sample(v, reference[k % reference.len()], self.io().y_um) {
                    break Err(e);
                }
                k += 1;
            };
            (looped, k)
        } else {
            // The loop on the backend's side, with the same gains and the prescan's
            // timing (the drive computed during a sample, applied at the next).
            let total = seq.progress().1;
            let start_um = self.io().reading_um;
            let looped = self.tracking_mode(gains, start_um, 1).and_then(|mode| {
                let from = self.io().sample_clock() + record_from as u64;
                self.count_cuts_from(from);
                let mut pass = TrackedPrescan {
                    seq: &mut seq,
                    tracking: &mut tracking,
                    reference: &reference,
                    y_um: self.io().y_um,
                    cycles: settings.cycles as u32,
                    measured_um: start_um,
                };
                self.stream(total, mode, &mut pass)
            });
            cut_before = self.io().slew_limited_samples - self.io().cuts_counted();
            (looped, seq.progress().0)
        };
        self.draft().recorded = seq.recorded();
        let average = seq.finish();
        // What a failure from here on keeps: every kept line averaged, or (stopped
        // early) the whole ones recorded.
        self.draft().average = average.clone().ok().or_else(|| seq.partial());
        looped?;
        self.draft().recording_s = Some(self.io().time_s() - started);
        self.check_uncut(cut_before, k.saturating_sub(record_from), "prescan")
            .map_err(|e| self.failing(PrescanCheck::SlewCut, e))?;
        let average = average
            .map_err(|e| Stop::Fault(format!("prescan failed: {e}")))
            .map_err(|e| self.failing(PrescanCheck::SensorDropout, e))?;
        let tracking = tracking.finish();
        self.draft().tracking = Some(tracking);
        // A loop that did not track (saturated sensor, stuck drive, unstable loop, a scan
        // beyond the stroke) gives an average that is no drive: never fit it.
        self.check_tracking(
            &tracking,
            line,
            "the prescan did not track the scan line",
            1.0,
        )
        .map_err(|e| self.failing(PrescanCheck::Tracking, e))?;
        Ok(Recorded {
            average,
            duration_s: self.io().time_s() - started,
            tracking,
            gains,
        })
    }

    /// The least-squares fit of the average (orders 2..=5 by the settings), through
    /// the quality gate and inside the amplifier's range.
    fn fit_average(&mut self, line: &ScanLine, average: &AveragedCycle) -> Result<FitReport, Stop> {
        let (min_v, max_v) = (self.info().drive_min_v, self.info().drive_max_v);
        let options = self.settings().fit_options();
        let report = self
            .basis(line.half_samples())
            .fit(average, &options)
            .map_err(|e| Stop::Failed(format!("fit failed: {e}")))?;
        self.draft().sweep = report.sweep.clone();
        let max_residual_v = self.config().faults.max_fit_residual_v;
        let residual = &report.residual;
        let worst_v = residual.forward_rms_v.max(residual.backward_rms_v);
        if worst_v.is_nan() || worst_v > max_residual_v {
            self.draft().check = Some(PrescanCheck::FitResidual);
            return Err(Stop::Fault(format!(
                "the fit failed its quality gate: RMS residual {:.3} V forward, {:.3} V backward (order {}), at most {max_residual_v} V allowed by faults.max_fit_residual_v; the prescan was too noisy or did not track",
                residual.forward_rms_v, residual.backward_rms_v, residual.order
            )));
        }
        report
            .fit
            .check(line, min_v, max_v)
            .map_err(|e| {
                Stop::Failed(format!("the fitted drive leaves the amplifier's range ({e}); reduce range_um or move offset_um"))
            })
            .map_err(|e| self.failing(PrescanCheck::DriveRange, e))?;
        Ok(report)
    }

    /// The learning iterations: each runs the drive open-loop with the sensor on,
    /// checks the scanner followed it, and corrects it by the measured error, until
    /// the stopping rule says it has converged (at most `refine_iterations` times).
    /// It starts from what the last frame of the same line learned, when that still
    /// holds, and keeps the best drive it measured. `reserved_lines` of its most
    /// iterations beyond the first [`PASSES_KEPT_FROM_LEAD_IN`] (a later pass is one
    /// line) go to the frame's lead-in instead, which learns the drift's rate there
    /// (`Device::learns_rate_in_lead_in`): at the defaults the longest learning is then
    /// what it was (a refinement that converges sooner leaves the lead-in's lines on
    /// top).
    fn refine_fit(
        &mut self,
        line: &ScanLine,
        fit0: Fit,
        prescan: &TrackingReport,
        reserved_lines: usize,
        record: &mut Option<Refinement>,
    ) -> Result<Refined, Stop> {
        let mut refine_settings = self.settings().refine();
        refine_settings.iterations =
            passes_beside_lead_in(refine_settings.iterations, reserved_lines);
        if refine_settings.iterations == 0 {
            self.set_learned(None);
            return Ok(Refined {
                fit: fit0,
                correction: None,
                record: None,
            });
        }
        let started = self.io().time_s();
        let half = line.half_samples();
        let window = if refine_settings.correction_window_s > 0.0 {
            correction_window(
                half,
                self.info().sample_rate_hz,
                refine_settings.correction_window_s,
            )
        } else {
            0
        };
        // The noise the learning passes' errors are measured through.
        let kept = refine_settings
            .cycles
            .saturating_sub(refine_settings.settle_cycles)
            .max(1);
        let noise_floor_um =
            prescan.sensor_noise_um / ((kept * smoothing_window(half)) as f64).sqrt();
        // The noise of one sample of a pass's averaged error.
        let noise_of = |error: &AveragedCycle| {
            prescan.sensor_noise_um / (error.cycles_used.max(1) as f64).sqrt()
        };
        let carried = self
            .take_learned()
            .filter(|l| l.settings.same_line_as(self.settings()));
        let last_shape_um = carried.as_ref().map_or(f64::NAN, |l| l.final_shape_um);
        // Whether the frame will track its drift from its lead-in on (what a one-step
        // correction of a large offset leaves, its tracking takes out). A later frame
        // that falls back to this fit unmonitored (`use_last_good_fit` after a failed
        // prescan) drives it untracked, what the step left included, as it does any
        // drift since; its warning says the lines were not monitored.
        let tracked = self.settings().tracks_drift();
        let step_below_um =
            carried_step_below_um(line.range_um(), tracked, tracked && corrects_live(line));
        let (mut fit, mut correction) = match &carried {
            // The drive the last frame kept (with the drift that frame measured over
            // its image folded in): its first pass measures what drift did since,
            // and corrects its offset and slope. Adding what the last frame
            // learned to this prescan's fit instead measured worse on both
            // plants, at every range but 18 µm on Bouc–Wen's slowest lines: the
            // prescan's fit changes from frame to frame by more than the drift does
            // (its noisy drive shakes the hysteresis loop, and the scanner comes back
            // from the park each time), and its change is mostly offset and slope,
            // which the first pass measures anyway (BENCHMARKS.md).
            Some(l) => (l.fit.clone(), l.correction.clone()),
            None => (fit0.clone(), None),
        };
        // The caller's: a refinement that fails keeps its passes in the prescan's record.
        let record = record.insert(Refinement {
            errors_um: Vec::new(),
            kept: None,
            stop: RefinementStop::MaxIterations,
            noise_floor_um,
            carried: carried.is_some(),
            carried_rejected: None,
            duration_s: 0.0,
        });
        // Stopping short for want of improvement only where the end gate would pass.
        let acceptable_um = allowed_um(
            line.range_um(),
            self.config().faults.max_tracking_error_pct,
            noise_floor_um,
        );
        let mut rule = Convergence::with_acceptable(acceptable_um);
        // Each drive measured, with its error's shape (offset and slope left out).
        let mut measured: Vec<(Fit, Option<Correction>, f64)> = Vec::new();
        let mut final_shape_um = f64::NAN;
        let of = refine_settings.iterations as u32;
        let basis = self.basis(half).clone();
        // The drive table the last pass played.
        let mut played: Option<Vec<f64>> = None;
        for i in 0..refine_settings.iterations {
            self.set_phase(Phase::Refine {
                iteration: i as u32 + 1,
                of,
            });
            // A pass right after the prescan (or after a carried drive was dropped)
            // settles into its drive first; a refined drive differs from the one just
            // run by a correction, so the next pass measures at once, its drive
            // ramped in from the last one's (no step at the line's start to ring the
            // resonance).
            let settle = i == 0 || record.carried_rejected.is_some() && measured.is_empty();
            // A pass without a settling line enters its drive from the last pass's.
            let entered_from = played.take().filter(|_| !settle);
            let (error, table) =
                self.learning_pass(line, &fit, correction.as_ref(), entered_from.as_deref())?;
            played = Some(table);
            let error_um = smoothed_rms_um(&error);
            let (_, shape) = split_affine(&error);
            let shape_um = smoothed_rms_um(&shape);
            if i == 0 && record.carried {
                let holds_below_um =
                    carried_holds_below_um(last_shape_um, noise_floor_um, line.range_um());
                let holds = shape_um <= holds_below_um; // a NaN shape does not hold
                if !holds {
                    let why = format!(
                        "the correction carried from the last frame measured {:.1} nm (offset and slope left out), above {:.1} nm ({CARRY_TOLERANCE} × the {:.1} nm it ended at, plus the noise, or {} % of the range): refined afresh",
                        1e3 * shape_um,
                        1e3 * holds_below_um,
                        1e3 * last_shape_um,
                        100.0 * CARRY_SHAPE_GOOD_FRACTION
                    );
                    tracing::info!(%why, "a carried correction no longer holds");
                    record.carried = false;
                    record.carried_rejected = Some(why);
                    (fit, correction) = (fit0.clone(), None);
                    continue;
                }
                if error_um <= step_below_um {
                    // It holds: one learning step from this pass corrects what drift
                    // moved since the last frame (its offset and slope) and goes on
                    // learning its shape, frame by frame; the frame's drift
                    // tracking takes out what the step left of a large offset, and
                    // the part of the common offset the step leaves to it.
                    let share = if tracked {
                        CARRIED_COMMON_OFFSET_SHARE
                    } else {
                        1.0
                    };
                    let step = with_common_offset_scaled(&error, share);
                    (fit, correction) = refine_drive(
                        &basis,
                        (&fit, correction.as_ref()),
                        &step,
                        line,
                        refine_settings.learning_gain,
                        window,
                        noise_of(&error),
                    )
                    .map_err(|e| Stop::Failed(format!("refinement failed: {e}")))?;
                    self.check_refined(line, &fit, correction.as_ref())
                        .map_err(|e| self.failing(PrescanCheck::DriveRange, e))?;
                    record.errors_um.push(error_um);
                    final_shape_um = shape_um;
                    record.stop = RefinementStop::Carried;
                    break;
                }
                // It holds, but drift moved it by a large part of the line: it is
                // refined from here, pass by pass.
                tracing::info!(
                    error_nm = 1e3 * error_um,
                    "the carried correction holds; the drift since the last frame is refined"
                );
            }
            measured.push((fit.clone(), correction.clone(), shape_um));
            record.errors_um.push(error_um);
            final_shape_um = shape_um;
            match rule.push(error_um, noise_floor_um) {
                Verdict::Continue => {}
                Verdict::AtNoiseFloor => {
                    record.stop = RefinementStop::AtNoiseFloor;
                    break;
                }
                Verdict::StoppedImproving => {
                    record.stop = RefinementStop::Converged;
                    break;
                }
                Verdict::Diverged {
                    iteration,
                    errors_um: [a, b, c],
                } => {
                    self.draft().check = Some(PrescanCheck::RefinementDiverged);
                    return Err(Stop::Fault(format!(
                        "the refinement diverged: the error grew over two iterations, {:.1} → {:.1} → {:.1} nm at iteration {iteration} of {of}; the scanner may have changed during the refinement, or refine settings may not suit it",
                        1e3 * a,
                        1e3 * b,
                        1e3 * c
                    )));
                }
            }
            let (better, better_correction) = refine_drive(
                &basis,
                (&fit, correction.as_ref()),
                &error,
                line,
                refine_settings.learning_gain,
                window,
                noise_of(&error),
            )
            .map_err(|e| Stop::Failed(format!("refinement failed: {e}")))?;
            self.check_refined(line, &better, better_correction.as_ref())
                .map_err(|e| self.failing(PrescanCheck::DriveRange, e))?;
            (fit, correction) = (better, better_correction);
        }
        if matches!(
            record.stop,
            RefinementStop::AtNoiseFloor | RefinementStop::Converged
        ) {
            let best = rule.best().unwrap_or(0);
            record.kept = Some(best);
            let kept;
            (fit, correction, kept) = measured.swap_remove(best);
            final_shape_um = kept;
        }
        let final_error_um = match record.kept {
            Some(k) => record.errors_um[k],
            None => record.errors_um.last().copied().unwrap_or(f64::NAN),
        };
        // Where it ended must pass the gate itself (a carried drive by its shape: its
        // offset and slope were corrected after its pass).
        let ended_um = if record.stop == RefinementStop::Carried {
            final_shape_um
        } else {
            final_error_um
        };
        let how = match record.stop {
            RefinementStop::MaxIterations => "with its iterations spent",
            RefinementStop::Carried => "on the carried correction",
            RefinementStop::AtNoiseFloor | RefinementStop::Converged => "converged",
            // Only a failed prescan's record is marked so, after this.
            RefinementStop::Failed => "failed",
        };
        self.check_tracking(
            &TrackingReport {
                raw_rms_um: f64::NAN,
                averaged_rms_um: ended_um,
                sensor_noise_um: prescan.sensor_noise_um,
                noise_floor_um,
            },
            line,
            &format!(
                "the refinement ended {how} after {} iterations",
                record.errors_um.len()
            ),
            1.0,
        )
        .map_err(|e| self.failing(PrescanCheck::Tracking, e))?;
        record.duration_s = self.io().time_s() - started;
        self.set_learned(Some(Learned {
            settings: self.settings().clone(),
            fit: fit.clone(),
            correction: correction.clone(),
            final_shape_um,
        }));
        Ok(Refined {
            fit,
            correction,
            record: Some(record.clone()),
        })
    }

    /// One learning pass: the drive open-loop with the sensor on for the refinement's
    /// cycles, with their settling ones, or without them when it is `entered_from`
    /// the one-line drive table the last pass played (then its drive ramps from that
    /// one: [`LearningSequence::entered_from`]); the scanner must follow it (span at
    /// least [`PASS_MIN_SPAN_FRACTION`] of the line). Returns the averaged error
    /// `reference − reading` (the reference as the sensor sees it, a sample and its
    /// lag later: [`LearningSequence::measured_as_sensed`]), µm, and the drive table
    /// played.
    fn learning_pass(
        &mut self,
        line: &ScanLine,
        fit: &Fit,
        correction: Option<&Correction>,
        entered_from: Option<&[f64]>,
    ) -> Result<(AveragedCycle, Vec<f64>), Stop> {
        let mut refine_settings = self.settings().refine();
        if entered_from.is_some() {
            refine_settings.cycles -= refine_settings
                .settle_cycles
                .min(refine_settings.cycles - 1);
            refine_settings.settle_cycles = 0;
        }
        // The setpoint the telemetry shows against each sample's own reading: the
        // reference as the sensor sees it, its lag later (the learning measures one
        // sample later again: `measured_as_sensed`).
        let lag_s = self.info().sensor_lag_s();
        let sensed = line.lagged_reference_line(lag_s);
        let table = postfit_core::postfit::correction::drive_line(fit, correction, line);
        let mut seq = LearningSequence::from_table(
            table,
            line,
            refine_settings.cycles,
            refine_settings.settle_cycles,
        )
        .map_err(|e| Stop::Failed(e.to_string()))?
        .measured_as_sensed(line, lag_s);
        if let Some(previous) = entered_from {
            seq = seq.entered_from(
                previous,
                entry_ramp_samples(line, self.info().resonance_hz),
                sensitivity_um_per_v(fit, line.range_um()),
            );
        }
        // Cuts count in the measured lines: a settling line may start with a step
        // from the last drive.
        let measure_from = refine_settings.settle_cycles * line.samples();
        let total = seq.progress().1;
        let from = self.io().sample_clock() + measure_from as u64;
        self.count_cuts_from(from);
        let mut pass = LearningPass {
            seq: &mut seq,
            reference: &sensed,
            y_um: self.io().y_um,
            measured_um: self.io().reading_um,
        };
        self.open_loop_pass(total, &mut pass)?;
        let cut_before = self.io().slew_limited_samples - self.io().cuts_counted();
        self.check_uncut(cut_before, total.saturating_sub(measure_from), "refinement")
            .map_err(|e| self.failing(PrescanCheck::SlewCut, e))?;
        let error = seq
            .finish()
            .map_err(|e| Stop::Fault(format!("refinement failed: {e}")))?;
        // The averaged reading, smoothed: what the scanner did, the noise left out.
        let reading: Vec<f64> = seq
            .reference()
            .iter()
            .zip(error.forward.iter().chain(&error.backward))
            .map(|(r, e)| r - e)
            .collect();
        let reading = smooth_periodic(&reading, smoothing_window(line.half_samples()));
        let (lo, hi) = reading
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
                (lo.min(x), hi.max(x))
            });
        let span_um = hi - lo;
        // NaN (no reading at all) fails too.
        if span_um.is_nan() || span_um < PASS_MIN_SPAN_FRACTION * line.range_um() {
            self.draft().check = Some(PrescanCheck::RefinementNotFollowed);
            return Err(Stop::Fault(format!(
                "the scanner did not follow the fitted drive during refinement: the sensor saw it span {span_um:.3} µm of the {:.3} µm line (RMS tracking error {:.1} % of the range); the sensor may be saturated, the drive stuck, or the range beyond the scanner's stroke",
                line.range_um(),
                100.0 * smoothed_rms_um(&error) / line.range_um()
            )));
        }
        Ok((error, seq.into_table()))
    }

    /// A refined drive must stay within the amplifier's range at every sample.
    pub(super) fn check_refined(
        &self,
        line: &ScanLine,
        fit: &Fit,
        correction: Option<&Correction>,
    ) -> Result<(), Stop> {
        let (min_v, max_v) = (self.info().drive_min_v, self.info().drive_max_v);
        fit.check(line, min_v, max_v).map_err(|e| {
            Stop::Failed(format!(
                "the refined drive leaves the amplifier's range ({e})"
            ))
        })?;
        if let Some(c) = correction {
            let table = postfit_core::postfit::correction::drive_line(fit, Some(c), line);
            if !c.is_finite() {
                return Err(Stop::Failed(
                    "the refined correction is not a number".into(),
                ));
            }
            if let Some((k, v)) = table
                .iter()
                .enumerate()
                .find(|(_, v)| !(min_v..=max_v).contains(*v))
            {
                return Err(Stop::Failed(format!(
                    "the refined drive leaves the amplifier's range: {v:.3} V at sample {k} of the line, outside [{min_v}, {max_v}] V"
                )));
            }
        }
        Ok(())
    }
}

/// The prescan with the loop on the backend's side: the reference out, the drive the
/// loop applied and the sensor back, recorded as the host's loop records them.
struct TrackedPrescan<'a> {
    /// The prescan's record of the drive.
    seq: &'a mut PrescanSequence,
    /// Its record of the tracking.
    tracking: &'a mut TrackingRecorder,
    /// One line's reference, µm.
    reference: &'a [f64],
    /// The line's y, µm.
    y_um: f64,
    /// The prescan's lines.
    cycles: u32,
    /// The reading at the start of the next sample, µm.
    measured_um: f64,
}

impl Pass for TrackedPrescan<'_> {
    #[inline]
    fn sample(&mut self, k: usize) -> (f64, f64, f64) {
        (
            f64::NAN,
            self.reference[k % self.reference.len()],
            self.y_um,
        )
    }

    fn reading(&mut self, device: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop> {
        let n = self.reference.len();
        if k.is_multiple_of(n) {
            // A fault armed for this line (`prescan i`) strikes as it is read.
            device.strike_armed_counted(PhaseKind::Prescan, (k / n) as u32 + 1, self.cycles);
        }
        if !self.measured_um.is_finite() {
            let e = Stop::Fault(super::thread::dropout("during the prescan"));
            return Err(device.failing(PrescanCheck::SensorDropout, e));
        }
        self.tracking.push(self.reference[k % n], self.measured_um);
        self.seq.observe(reading.drive_v, self.measured_um);
        self.measured_um = reading.sensor_um.unwrap_or(f64::NAN);
        Ok(())
    }
}

/// A refinement's learning pass: the table open-loop, the sensor's error averaged
/// against the reading at each sample's start, as the host's loop averaged it.
struct LearningPass<'a> {
    /// The drive, and where the error is averaged.
    seq: &'a mut LearningSequence,
    /// One line's reference as the sensor sees it (the setpoint its telemetry shows), µm.
    reference: &'a [f64],
    /// The line's y, µm.
    y_um: f64,
    /// The reading at the start of the next sample, µm.
    measured_um: f64,
}

impl Pass for LearningPass<'_> {
    #[inline]
    fn sample(&mut self, k: usize) -> (f64, f64, f64) {
        (
            self.seq.drive_at(k),
            self.reference[k % self.reference.len()],
            self.y_um,
        )
    }

    #[inline]
    fn reading(&mut self, device: &mut Device, _: usize, reading: &Reading) -> Result<(), Stop> {
        if !self.measured_um.is_finite() {
            let e = Stop::Fault(super::thread::dropout("during refinement"));
            return Err(device.failing(PrescanCheck::SensorDropout, e));
        }
        self.seq.step(self.measured_um);
        self.measured_um = reading.sensor_um.unwrap_or(f64::NAN);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The approach runs at a full-stroke line's speed at the line's rate, at the
    /// line's own when the stroke is unknown, and never below the floor.
    #[test]
    fn the_approach_runs_at_a_full_stroke_lines_speed() {
        let line = ScanLine::new(100_000.0, 4.0, 14.1, 1.0).unwrap();
        assert_eq!(
            approach_speed_um_per_s(&line, (0.0, 25.0)),
            2.0 * 25.0 * 4.0
        );
        assert_eq!(
            approach_speed_um_per_s(&line, (0.0, 0.0)),
            MIN_APPROACH_UM_PER_S
        );
        let wide = ScanLine::new(100_000.0, 40.0, 10.0, 18.0).unwrap();
        assert_eq!(
            approach_speed_um_per_s(&wide, (0.0, 0.0)),
            2.0 * 18.0 * 40.0
        );
    }

    #[test]
    fn a_carried_drive_holds_within_twice_its_last_shape_or_0_15_per_cent() {
        // 18 µm, a last frame ended 3.7 nm off with a 1.2 nm noise floor: twice that
        // plus four floors is 12.2 nm, below 0.15 % of the range (27 nm), which holds.
        let below = carried_holds_below_um(0.0037, 0.0012, 18.0);
        assert!((below - 0.027).abs() < 1e-12, "{below}");
        // 1 µm, the same: 0.15 % is 1.5 nm, and twice the last shape rules.
        let below = carried_holds_below_um(0.0037, 0.0012, 1.0);
        assert!(
            (below - (2.0 * 0.0037 + 4.0 * 0.0012)).abs() < 1e-12,
            "{below}"
        );
        // No last shape known: only the range's allowance.
        let below = carried_holds_below_um(f64::NAN, 0.0012, 18.0);
        assert!((below - 0.027).abs() < 1e-12, "{below}");
    }

    #[test]
    fn a_lead_in_that_learns_the_rate_takes_its_lines_from_the_refinements_later_passes() {
        // The defaults: 8 passes, 2 lead-in lines more: 6 (the learning's longest as
        // before: each pass after the first is a line).
        assert_eq!(passes_beside_lead_in(8, 2), 6);
        assert_eq!(passes_beside_lead_in(8, 0), 8);
        // Never below four passes, nor above what was asked.
        assert_eq!(passes_beside_lead_in(5, 2), 4);
        assert_eq!(passes_beside_lead_in(4, 2), 4);
        assert_eq!(passes_beside_lead_in(2, 2), 2);
        assert_eq!(passes_beside_lead_in(0, 2), 0);
        assert_eq!(passes_beside_lead_in(16, 20), 4);
    }

    #[test]
    fn a_carried_pass_is_corrected_in_one_step_within_3_per_cent_or_the_drift_allowance() {
        // 18 µm: 3 % of the range (540 nm) rules, tracked or not.
        for (tracked, live) in [(false, false), (true, false), (true, true)] {
            let below = carried_step_below_um(18.0, tracked, live);
            assert!((below - 0.54).abs() < 1e-12, "{below}");
        }
        // 0.5 µm: 15 nm untracked; tracked, a tenth of the range (50 nm, under the
        // 100 nm allowance); 200 nm tracked and live.
        assert!((carried_step_below_um(0.5, false, false) - 0.015).abs() < 1e-12);
        assert!((carried_step_below_um(0.5, false, true) - 0.015).abs() < 1e-12);
        assert!((carried_step_below_um(0.5, true, false) - 0.05).abs() < 1e-12);
        assert!((carried_step_below_um(0.5, true, true) - 0.2).abs() < 1e-12);
        // 1 µm and more, tracked: the 100 nm allowance.
        assert!((carried_step_below_um(1.0, true, false) - 0.1).abs() < 1e-12);
        assert!((carried_step_below_um(2.0, true, false) - 0.1).abs() < 1e-12);
        // 5 µm, live: 200 nm is above 3 % (150 nm).
        assert!((carried_step_below_um(5.0, true, true) - 0.2).abs() < 1e-12);
    }
}
