//! The frame job, as named steps over the [`Device`], in one of three drive modes:
//!
//! - postfit: refit by policy (or fall back to the last good fit), take the fit for
//!   the frame, and write its drive open-loop;
//! - open loop: write the linear triangle (position over the nominal sensitivity);
//! - closed loop: the prescan PID on the sensor throughout the image.
//!
//! Then lead in on the first line and acquire the lines (open-loop ones written a block
//! at a time, binned into pixels by [`crate::acquisition::binning`] and published as
//! each ends), and store the frame. In the open-loop modes the sensor is off, or read
//! and never fed back (`scan.monitor_sensor`): each line's tracking error is recorded,
//! and a line the scanner did not follow faults the job, naming the line.

use std::sync::Arc;
use std::time::SystemTime;

use super::phase::Phase;
use super::scanner::Reading;
use super::scheme::DriftRate;
use super::settings::PrescanFailure;
use super::thread::{Device, Pass, Stop};
use super::{EventKind, FitRecord, FrameLine, FrameMeta, ScannerState, Severity};
use crate::acquisition::truth::{TRUTH_EXTRA, TRUTH_X_RETRACE, TRUTH_X_TRACE};
use crate::acquisition::{LineBinning, LineCheck, LineMonitor};
use crate::records::{Instrument, Software};
use postfit_core::control::{Pid, ScanLine};
use postfit_core::postfit::drift::{DriftTracker, RATE_LEAD_IN_LINES, corrects_live};
use postfit_core::postfit::truth::{TruthAccumulator, TruthMetrics};
use postfit_core::postfit::{ImageFidelity, sensitivity_um_per_v};
use postfit_core::scan::{DriveMode, ScanSettings};

/// What the refit step leaves for the frame.
struct Refit {
    /// The prescan run for the frame, if one ran and succeeded.
    prescan_id: Option<String>,
    /// Device time of the prescan + fit (+ refinement), s.
    duration_s: f64,
    /// The frame's warnings so far.
    warnings: Vec<String>,
    /// Whether the prescan failed and the frame falls back to the last good fit (the
    /// sensor is then not to be trusted for monitoring either).
    fell_back: bool,
}

/// The images of a frame, pixel 0 at the left, line 0 first.
struct Acquired {
    /// Trace heights, µm.
    trace: Vec<f64>,
    /// Retrace heights, µm.
    retrace: Vec<f64>,
    /// True x of each trace pixel, µm (simulator).
    trace_x: Vec<f64>,
    /// True x of each retrace pixel, µm (simulator).
    retrace_x: Vec<f64>,
    /// Truth metrics, when the scanner knows its true position.
    truth: Option<TruthMetrics>,
    /// Fidelity against the ideal image, when the scanner knows its sample.
    fidelity: Option<ImageFidelity>,
    /// Per line, its monitored tracking error, % of the range (`None`: no reading);
    /// empty when unmonitored.
    monitor_error_pct: Vec<Option<f64>>,
    /// Monitored lines on which the sensor gave no reading at all.
    blind_lines: u32,
    /// Whether it did.
    has_truth: bool,
    /// Device time the first line started, s.
    first_line_s: f64,
}

/// How a frame's lines are driven.
enum Drive {
    /// One line of drive samples, written open-loop (postfit's fitted drive, or the
    /// open-loop mode's linear triangle).
    Table(Vec<f64>),
    /// Postfit's drive with the drift between lines corrected (`scan.track_drift`):
    /// the fitted line, the line driven now, and what corrects it.
    Tracked {
        /// The fitted drive of one line, V.
        base: Vec<f64>,
        /// The line driven now: `base` plus the correction in force, V.
        table: Vec<f64>,
        /// The correction, learned from each line's monitored readings (boxed: it is
        /// most of the enum's size).
        tracker: Box<DriftTracker>,
    },
    /// The prescan PID on the sensor, sample by sample (closed-loop mode).
    Pid(Pid),
}

/// What the sensor is doing while imaging.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sensing {
    /// Off (the paper's postfitting: sensor off while imaging).
    Off,
    /// Read, never fed back (`scan.monitor_sensor`).
    Monitored,
    /// Fed back (closed-loop mode).
    FedBack,
}

impl Device {
    /// A frame job in `mode`: for postfit refit by policy and take the fit; lead in,
    /// acquire the lines, store the frame.
    pub(super) fn frame_job(&mut self, mode: DriveMode) -> Result<(), Stop> {
        let line = self.line()?;
        let mut settings = self.settings().clone();
        settings.drive_mode = mode;
        let started = self.io().time_s();
        self.enter_line(&line, started);
        let refit = mode == DriveMode::Postfit && self.needs_refit();
        // Whether this frame will learn the drift's rate in its lead-in (it has none
        // to start from), decided now, as the carried rate's expiry is (a rate the
        // refit outlasts is still the one this frame starts from): the lines it adds
        // are taken from the refinement's most passes.
        let learns_rate =
            mode == DriveMode::Postfit && self.learns_rate_in_lead_in(&line, &settings, started);
        let reserved_lines = if learns_rate {
            RATE_LEAD_IN_LINES.saturating_sub(settings.lead_in_cycles as usize)
        } else {
            0
        };
        let frame_samples =
            line.samples() * (settings.lead_in_cycles as usize + settings.lines as usize);
        let prescan_samples = if refit {
            self.prescan_samples(&line)
        } else {
            0
        };
        self.plan_progress(frame_samples + prescan_samples);
        let sensing = match mode {
            DriveMode::ClosedLoop => Sensing::FedBack,
            _ if settings.monitor_sensor => Sensing::Monitored,
            _ => Sensing::Off,
        };
        if sensing == Sensing::FedBack && !self.info().closed_loop && !self.info().tracking {
            return Err(Stop::Failed(format!(
                "the {} backend can neither turn a sample around nor run a loop itself: it cannot image in closed-loop mode",
                self.info().kind
            )));
        }
        let (record, refit_result, drift_v) = if mode == DriveMode::Postfit {
            let previous_fit = self.fit().map(|f| f.fit.clone());
            let refit_result =
                self.refit_for_frame(&line, &settings, (refit, reserved_lines), started)?;
            let record = self.fit_for_frame(&line, &settings)?;
            let drift_v = previous_fit
                .filter(|_| refit_result.prescan_id.is_some())
                .map(|prev| prev.rms_difference_v(&record.fit, &line));
            (Some(record), refit_result, drift_v)
        } else {
            let none = Refit {
                prescan_id: None,
                duration_s: 0.0,
                warnings: Vec::new(),
                fell_back: false,
            };
            (None, none, None)
        };
        let Refit {
            prescan_id,
            duration_s: prescan_duration_s,
            mut warnings,
            fell_back,
        } = refit_result;
        let sensing = if fell_back && sensing == Sensing::Monitored {
            warnings.push(
                "the lines were not monitored: the sensor failed the prescan, so its readings are not trusted for this frame".into(),
            );
            Sensing::Off
        } else {
            sensing
        };
        let mut started_rate = None;
        // The lead-in lines this frame added to learn the drift's rate: learning
        // time, as the prescan's.
        let mut rate_lead_in_lines = 0;
        let mut drive = match (&record, mode) {
            (Some(record), DriveMode::Postfit)
                if settings.track_drift && sensing == Sensing::Monitored =>
            {
                let base = record.drive_line(&line);
                let sensitivity = sensitivity_um_per_v(&record.fit, line.range_um());
                let mut tracker = DriftTracker::new(&line, sensitivity)
                    .sensed_with_lag(self.info().sensor_lag_s());
                // The rate over the lead-in's first line, from now (the tracker
                // carries it on from line to line as creep slows), judged fresh as
                // of the frame's start.
                started_rate = self.drift_rate_of(&line, started, 0.5 * line.period_s());
                match started_rate {
                    Some(rate) => {
                        tracker.start_rate(rate);
                        // What it starts from (the offset's rate one for both halves).
                        started_rate = Some(tracker.rate());
                    }
                    // No rate to start from: a lead-in long enough to learn it, its
                    // lines taken from the refinement's.
                    None if learns_rate => {
                        rate_lead_in_lines =
                            RATE_LEAD_IN_LINES.saturating_sub(settings.lead_in_cycles as usize);
                        settings.lead_in_cycles += rate_lead_in_lines as u32;
                        tracker = tracker.learning_rate_in_lead_in();
                    }
                    None => {}
                }
                Drive::Tracked {
                    table: base.clone(),
                    base,
                    tracker: Box::new(tracker),
                }
            }
            (Some(record), _) => Drive::Table(record.drive_line(&line)),
            (None, DriveMode::OpenLoop) => Drive::Table(self.linear_drive(&line)?),
            (None, _) => {
                let dt = 1.0 / self.info().sample_rate_hz;
                let pid = Pid::new(
                    self.prescan_gains(),
                    dt,
                    self.info().drive_min_v,
                    self.info().drive_max_v,
                );
                Drive::Pid(pid)
            }
        };
        if rate_lead_in_lines > 0 {
            self.plan_progress(
                frame_samples + prescan_samples + rate_lead_in_lines * line.samples(),
            );
        }
        let frame_id = self.writer().next_id();
        if let Some(job) = self.job_mut() {
            job.frame_id = Some(frame_id.clone());
        }
        // From the moment the frame has an id, WatchFrame can follow it.
        self.publisher().begin_frame(&frame_id, &self.job_id());
        self.sensor(sensing != Sensing::Off)?;
        self.set_state(ScannerState::Scanning);
        self.set_phase(Phase::LeadIn);
        let (acquired, cut) = self.drive_frame(&line, &settings, &mut drive, sensing, &frame_id)?;
        let drift_tracking = match &drive {
            Drive::Tracked { tracker, .. } => {
                if let Some(record) = &record {
                    self.carry_drift(&line, tracker, record);
                }
                use postfit_core::control::Half;
                let until_s = self.io().time_s();
                let measured_rate = tracker
                    .image_rate(Half::Forward)
                    .zip(tracker.image_rate(Half::Backward))
                    .map(|(f, b)| [f, b]);
                self.set_drift_rate(measured_rate.map(|rate| DriftRate {
                    line,
                    rate,
                    until_s,
                    over_s: until_s - acquired.first_line_s,
                }));
                let (f, b) = (
                    tracker.total_correction(Half::Forward),
                    tracker.total_correction(Half::Backward),
                );
                Some(crate::records::DriftTracking {
                    lines: tracker.lines() as u32,
                    forward_offset_v: f.offset_v,
                    forward_slope_v: f.slope_v,
                    backward_offset_v: b.offset_v,
                    backward_slope_v: b.slope_v,
                    started_rate_v_per_line: started_rate.map(|r| r.map(|h| h.offset_v)),
                    measured_rate_v_per_line: measured_rate.map(|r| r.map(|h| h.offset_v)),
                })
            }
            _ => {
                // An untracked frame measured no rate: the next one starts from none.
                self.set_drift_rate(None);
                None
            }
        };
        if cut > 0 && mode != DriveMode::ClosedLoop {
            warnings.push(format!(
                "the amplifier's slew limit cut {cut} samples of this frame's drive (device.max_slew_v_per_s): the scan was not the one asked for there"
            ));
        }
        if let Some((line_no, worst)) = acquired
            .monitor_error_pct
            .iter()
            .enumerate()
            .filter_map(|(l, e)| e.map(|e| (l, e)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            && worst > settings.monitor_max_error_pct
        {
            warnings.push(format!(
                "the monitored tracking error reached {worst:.2} % of the range (line {} of {}), above scan.monitor_max_error_pct = {} %: the image is distorted by about that much",
                line_no + 1,
                settings.lines,
                settings.monitor_max_error_pct
            ));
        }
        if acquired.blind_lines > 0 {
            warnings.push(format!(
                "the sensor gave no reading on {} of {} lines (dropout): those lines were not monitored",
                acquired.blind_lines, settings.lines
            ));
        }
        let has_truth = acquired.has_truth;
        let rel = |name: &str| format!("frames/{frame_id}/{frame_id}{name}");
        let mut files = vec![rel("-trace.gsf"), rel("-retrace.gsf"), rel(".json")];
        if has_truth {
            files.push(rel(&format!("-{TRUTH_EXTRA}.json")));
            files.push(rel(&format!("-{TRUTH_X_TRACE}.gsf")));
            files.push(rel(&format!("-{TRUTH_X_RETRACE}.gsf")));
        }
        let meta = FrameMeta {
            id: frame_id.clone(),
            created_at: SystemTime::now(),
            instrument: Some(Instrument {
                backend: self.info().kind.clone(),
                clock: self.config().clock,
                simulator: self.simulator().map(|sim| sim.setup()),
            }),
            software: Some(Software::this_build()),
            settings: settings.clone(),
            fit: record,
            prescan_id,
            started_device_s: acquired.first_line_s,
            duration_s: self.io().time_s() - started,
            // The lead-in lines that learned the drift's rate are learning time too.
            prescan_duration_s: prescan_duration_s + rate_lead_in_lines as f64 * line.period_s(),
            truth: acquired.truth,
            fidelity: acquired.fidelity,
            monitor_error_pct: acquired.monitor_error_pct,
            drift_since_previous_fit_v: drift_v,
            drift_tracking,
            files,
            pixels: settings.pixels,
            lines: settings.lines,
            served_line_rate_hz: line.line_rate_hz(),
            warnings,
        };
        let Acquired {
            trace,
            retrace,
            trace_x,
            retrace_x,
            ..
        } = acquired;
        self.set_phase(Phase::Saving);
        let after = self.save_frame(
            meta,
            trace,
            retrace,
            has_truth.then_some((trace_x, retrace_x)),
        )?;
        // Saved: counted and told, even when the scanner failed on the way (the
        // frame's lines were all taken before), and then the job fails.
        if after.is_none() {
            self.check_after_save();
        }
        self.count_frame();
        self.publish(EventKind::FrameCompleted, Some(frame_id));
        after.map_or(Ok(()), Err)
    }

    /// A frame has driven `record`'s drive to its last line with the drift corrected
    /// by `tracker`: when that drive is the one the last refinement learned, it is
    /// carried to the next frame with the drift the tracker measured over the image
    /// folded in ([`DriftTracker::image_drift`]). The next frame's first pass then
    /// measures mostly the drift since this frame's last line (the save, the check,
    /// the prescan), not the frame's own too: at 0.25 lines/s a 16-line frame lasts a
    /// minute, over which a scanner just switched on creeps by tens to hundreds of
    /// nanometres, several per cent of a small range, and more than a carried drive's
    /// one learning step may correct (BENCHMARKS.md, "the image's drift carried").
    /// A folded drive that fails the refinement's own check (the amplifier's range)
    /// is not carried folded: its first pass would drive it unchecked.
    fn carry_drift(&mut self, line: &ScanLine, tracker: &DriftTracker, record: &FitRecord) {
        let Some(mut learned) = self.take_learned() else {
            return;
        };
        if learned.fit == record.fit && learned.correction == record.correction {
            let folded = tracker.folded_into(&learned.fit);
            if self
                .check_refined(line, &folded, learned.correction.as_ref())
                .is_ok()
            {
                learned.fit = folded;
            }
        }
        self.set_learned(Some(learned));
    }

    /// The open-loop mode's drive: the linear triangle, each position divided by the
    /// scanner's nominal sensitivity over its stroke (the drive range maps linearly
    /// onto the stroke, as a regular AFM's linear calibration does), no compensation.
    fn linear_drive(&self, line: &ScanLine) -> Result<Vec<f64>, Stop> {
        let (lo_um, hi_um) = self.info().stroke_um;
        let (min_v, max_v) = (self.info().drive_min_v, self.info().drive_max_v);
        if hi_um.partial_cmp(&lo_um) != Some(std::cmp::Ordering::Greater) {
            return Err(Stop::Failed(format!(
                "the {} backend does not know its stroke: it cannot image in open-loop mode",
                self.info().kind
            )));
        }
        let volts_per_um = (max_v - min_v) / (hi_um - lo_um);
        Ok(line
            .reference_line()
            .iter()
            .map(|x| (min_v + (x - lo_um) * volts_per_um).clamp(min_v, max_v))
            .collect())
    }

    /// Whether a postfit frame of `settings` on `line`, started at `started_s`, learns
    /// the drift's rate in its lead-in ([`RATE_LEAD_IN_LINES`] long at least): it
    /// tracks its drift (with a lead-in), on lines the live correction does not
    /// follow within (faster than 2 lines/s), and has no rate the last frame of the
    /// line measured to start from.
    fn learns_rate_in_lead_in(
        &self,
        line: &ScanLine,
        settings: &ScanSettings,
        started_s: f64,
    ) -> bool {
        settings.tracks_drift()
            && !corrects_live(line)
            && self.drift_rate_of(line, started_s, 0.0).is_none()
    }

    /// Prescans when the policy asks; under `use_last_good_fit` a prescan that faults
    /// falls back to the fit in force with a warning. `reserved_lines` of the
    /// refinement's passes go to the frame's lead-in (it learns the drift's rate).
    fn refit_for_frame(
        &mut self,
        line: &ScanLine,
        settings: &ScanSettings,
        (refit, reserved_lines): (bool, usize),
        started: f64,
    ) -> Result<Refit, Stop> {
        let mut warnings = Vec::new();
        if !refit {
            return Ok(Refit {
                prescan_id: None,
                duration_s: 0.0,
                warnings,
                fell_back: false,
            });
        }
        let prescan_id = match self.prescan_and_fit(line, reserved_lines) {
            Ok(id) => Some(id),
            Err(Stop::Fault(reason)) if self.may_use_last_good_fit(settings) => {
                warnings.push(self.fall_back_to_last_good_fit(&reason)?);
                None
            }
            Err(stop) => return Err(stop),
        };
        Ok(Refit {
            fell_back: prescan_id.is_none(),
            prescan_id,
            duration_s: self.io().time_s() - started,
            warnings,
        })
    }

    /// The fit in force, if it belongs to these settings and stays in the amplifier's
    /// range.
    fn fit_for_frame(&self, line: &ScanLine, settings: &ScanSettings) -> Result<FitRecord, Stop> {
        let record = match self.fit() {
            Some(f) if f.settings.same_line_as(settings) => f.clone(),
            Some(_) => {
                return Err(Stop::Failed(
                    "the fit in force was made for other scan settings (range, offset or line rate); run a prescan".into(),
                ));
            }
            None => {
                return Err(Stop::Failed(
                    "no fit in force; run a prescan first (refit policy is never)".into(),
                ));
            }
        };
        record
            .fit
            .check(line, self.info().drive_min_v, self.info().drive_max_v)
            .map_err(|e| {
                Stop::Failed(format!(
                    "the fit in force leaves the amplifier's range: {e}"
                ))
            })?;
        Ok(record)
    }

    /// Goes to the first line's start (a ramp open-loop, the approach closed-loop),
    /// then runs the lead-in cycles and the lines as one pass: open-loop in one
    /// stream, or closed-loop (on the host, or in one tracking stream on the
    /// backend). Returns the lines and the samples of them the slew limit cut.
    fn drive_frame(
        &mut self,
        line: &ScanLine,
        settings: &ScanSettings,
        drive: &mut Drive,
        sensing: Sensing,
        frame_id: &str,
    ) -> Result<(Acquired, u64), Stop> {
        let y0 = line_y_um(settings, 0);
        match drive {
            Drive::Table(table) => self.ramp_to(table[0], y0)?,
            Drive::Tracked { table, tracker, .. } => {
                self.ramp_to(table[0], y0)?;
                // Creep runs from the move to the line: its time, now the lead-in
                // begins.
                if let Some(since_s) = self.time_on_line() {
                    tracker.set_time_since_move(since_s);
                }
            }
            Drive::Pid(pid) => {
                self.first_reading()?;
                self.approach_closed_loop(line, y0)?;
                pid.reset(self.io().drive_v, self.reading("at the line start")?);
            }
        }
        let sample = self.simulator().map(|sim| sim.sample_truth());
        let lead = settings.lead_in_cycles as usize;
        let n = line.samples() * (lead + settings.lines as usize);
        let pid = match drive {
            Drive::Pid(pid) => Some(pid.clone()),
            _ => None,
        };
        if lead == 0
            && let Drive::Tracked { tracker, .. } = &mut *drive
        {
            tracker.begin_image();
        }
        let mut pass = FramePass::new(self, line, settings, sensing, frame_id, sample, drive);
        // Cuts count in the image's lines: the lead-in may start with a step.
        let first_line = self.io().sample_clock() + (lead * line.samples()) as u64;
        pass.first_line_s = first_line as f64 / self.info().sample_rate_hz;
        self.count_cuts_from(first_line);
        if let Some(mut pid) = pid {
            let gains = self.prescan_gains();
            self.closed_pass(n, &mut pid, gains, "while imaging closed-loop", &mut pass)?;
        } else {
            self.open_loop_pass(n, &mut pass)?;
        }
        let cut = self.io().cuts_counted();
        Ok((pass.finish(), cut))
    }

    /// Faults when a monitored pass shows the scanner did not follow its drive (a
    /// stuck drive, a saturated sensor). A pass with no reading at all (a dropout)
    /// cannot be checked: the caller counts it.
    fn check_followed(&self, check: Option<LineCheck>, during: &str) -> Result<(), Stop> {
        match check {
            Some(c) if !c.followed() => Err(Stop::Fault(format!(
                "{during}: the scanner stopped following its drive: the sensor saw it span {:.3} µm of the {:.3} µm line (tracking error {:.1} % of the range); the drive may be stuck or the sensor saturated",
                c.span_um, c.range_um, c.error_pct
            ))),
            _ => Ok(()),
        }
    }

    /// Whether a failed prescan may fall back to the fit in force: by policy, and only
    /// for a fit made for the same scan line.
    fn may_use_last_good_fit(&self, settings: &ScanSettings) -> bool {
        self.config().faults.prescan_failure == PrescanFailure::UseLastGoodFit
            && self
                .fit()
                .is_some_and(|f| f.settings.same_line_as(settings))
    }

    /// After a failed prescan under `use_last_good_fit`: a WARNING fault, the sensor
    /// off, and the warning the frame carries.
    fn fall_back_to_last_good_fit(&mut self, reason: &str) -> Result<String, Stop> {
        let (prescan, made_s) = match self.fit() {
            Some(fit) => (
                fit.prescan_id
                    .clone()
                    .unwrap_or_else(|| "an override".into()),
                fit.created_device_s,
            ),
            None => return Err(Stop::Fault(reason.to_string())),
        };
        // The failed prescan is kept, and the job names it.
        let failed = self
            .job()
            .and_then(|j| j.prescan_id.as_deref())
            .map_or(String::new(), |id| format!(", {id}"));
        let warning = format!(
            "the prescan before this frame{failed} failed ({reason}); the frame was taken with the last good fit ({prescan}, made at device time {made_s:.1} s) instead (faults.prescan_failure = use_last_good_fit)",
        );
        self.fault_now(Severity::Warning, warning.clone());
        self.sensor(false)?;
        Ok(warning)
    }
}

/// The y position of line `l`, µm: the lines' centres across the range, centred on
/// the y offset (line 0 the smallest y).
fn line_y_um(settings: &ScanSettings, l: usize) -> f64 {
    settings.y_offset_um - settings.range_um / 2.0
        + settings.range_um * (l as f64 + 0.5) / settings.lines as f64
}

/// Live lines carry what the GSF file will hold (f32 metres), so a watcher sees the
/// same numbers live and from the store.
fn as_stored(v: &[f64]) -> Vec<f64> {
    v.iter()
        .map(|h| f64::from((h * 1e-6) as f32) * 1e6)
        .collect()
}

/// A frame's lead-in cycles and lines as one pass: the drive of each sample, and
/// each line's readings binned, checked and published as the line ends.
struct FramePass<'a> {
    /// One line's reference, µm.
    reference: Vec<f64>,
    /// The same as the sensor sees it, the sensor's lag later, µm: what an open-loop
    /// line's readings are judged against, and the setpoint its telemetry shows.
    sensed: Vec<f64>,
    /// The frame's settings.
    settings: &'a ScanSettings,
    /// What the sensor does.
    sensing: Sensing,
    /// The frame.
    frame_id: &'a str,
    /// Its job.
    job_id: String,
    /// How the lines are driven (the table, or its drift-corrected form; a
    /// closed-loop frame's samples are references only).
    drive: &'a mut Drive,
    /// The live drift offset, V (reaches the samples not yet written).
    live_v: f64,
    /// The drive range, V.
    drive_range_v: (f64, f64),
    /// Lead-in cycles.
    lead: usize,
    /// How samples become pixels.
    binning: LineBinning,
    /// The images, µm.
    trace: Vec<f64>,
    retrace: Vec<f64>,
    trace_x: Vec<f64>,
    retrace_x: Vec<f64>,
    /// The ideal images of the sample, µm (simulator).
    ideal_trace: Vec<f64>,
    ideal_retrace: Vec<f64>,
    /// The sample under the tip, when the scanner knows it.
    sample: Option<postfit_core::physics::Grating>,
    /// This line's heights, true x and ideal heights, per sample.
    heights: Vec<f64>,
    xs: Vec<f64>,
    ideal: Vec<f64>,
    /// This cycle's tracking check.
    monitor: LineMonitor,
    /// Each line's monitored error.
    monitor_error_pct: Vec<Option<f64>>,
    /// Monitored lines with no reading.
    blind_lines: u32,
    /// The truth figures.
    truth: TruthAccumulator,
    /// Whether every reading had the true x.
    has_truth: bool,
    /// Device time the first line started, s.
    first_line_s: f64,
}

impl<'a> FramePass<'a> {
    fn new(
        device: &Device,
        line: &ScanLine,
        settings: &'a ScanSettings,
        sensing: Sensing,
        frame_id: &'a str,
        sample: Option<postfit_core::physics::Grating>,
        drive: &'a mut Drive,
    ) -> Self {
        let (pixels, lines) = (settings.pixels as usize, settings.lines as usize);
        let reference = line.reference_line();
        let samples = reference.len();
        let ringing_window = (device.info().sample_rate_hz / 2000.0).round() as usize;
        let images = |on: bool| {
            if on {
                vec![0.0; pixels * lines]
            } else {
                Vec::new()
            }
        };
        // Where the sensor sees a scanner on the reference (it lags the position).
        let sensed = line.lagged_reference_line(device.info().sensor_lag_s());
        Self {
            // The readings judged against it.
            monitor: LineMonitor::new(&sensed, line.range_um()),
            reference,
            sensed,
            settings,
            sensing,
            frame_id,
            job_id: device.job_id(),
            drive,
            live_v: 0.0,
            drive_range_v: (device.info().drive_min_v, device.info().drive_max_v),
            lead: settings.lead_in_cycles as usize,
            binning: LineBinning::new(line.half_samples(), pixels),
            trace: vec![0.0; pixels * lines],
            retrace: vec![0.0; pixels * lines],
            trace_x: vec![0.0; pixels * lines],
            retrace_x: vec![0.0; pixels * lines],
            ideal_trace: images(sample.is_some()),
            ideal_retrace: images(sample.is_some()),
            sample,
            heights: vec![0.0; samples],
            xs: vec![0.0; samples],
            ideal: vec![0.0; samples],
            monitor_error_pct: Vec::new(),
            blind_lines: 0,
            // The noise over blocks of 4 lines, as `postfit-sim compare` measures 4
            // lines: a long frame's slow drift is distortion, not noise.
            truth: TruthAccumulator::with_noise_blocks(line, ringing_window, 4),
            has_truth: true,
            first_line_s: f64::NAN,
        }
    }

    /// The y of cycle `c` (the lead-in's on the first line), µm.
    fn y_um(&self, c: usize) -> f64 {
        line_y_um(self.settings, c.saturating_sub(self.lead))
    }

    /// A cycle has ended: the drift correction learns from it and drives every sample
    /// not yet written. With one block queued that is the next line from its start;
    /// with more, the rest of a line already begun (a step of the correction's change,
    /// a fraction of a nanometre): waiting for the line after would put the
    /// correction between lines a whole line late, and its integral action rings
    /// (the image's noise tripled at 4 lines/s with 4 blocks queued).
    fn learn_drift(&mut self) {
        if let Drive::Tracked {
            base,
            table,
            tracker,
        } = &mut *self.drive
        {
            tracker.end_line();
            tracker.apply(base, table);
            // The live offset gave up the share the correction took over.
            self.live_v = tracker.live_v();
        }
    }

    /// Line `l` has been read: binned, checked, published.
    fn end_line(&mut self, device: &mut Device, l: usize) -> Result<(), Stop> {
        let (pixels, lines) = (self.settings.pixels as usize, self.settings.lines as usize);
        let row = l * pixels..(l + 1) * pixels;
        self.binning.bin(
            &self.heights,
            &mut self.trace[row.clone()],
            &mut self.retrace[row.clone()],
        );
        self.binning.bin(
            &self.xs,
            &mut self.trace_x[row.clone()],
            &mut self.retrace_x[row.clone()],
        );
        if let Some(g) = &self.sample {
            let y = line_y_um(self.settings, l);
            for (h, r) in self.ideal.iter_mut().zip(&self.reference) {
                *h = g.height_um(*r, y);
            }
            self.binning.bin(
                &self.ideal,
                &mut self.ideal_trace[row.clone()],
                &mut self.ideal_retrace[row.clone()],
            );
        }
        let check = (self.sensing != Sensing::Off).then(|| self.monitor.finish());
        if let Some(check) = check {
            device.check_followed(check, &format!("line {} of {lines}", l + 1))?;
            self.monitor_error_pct.push(check.map(|c| c.error_pct));
            self.blind_lines += u32::from(check.is_none());
        }
        device.publisher().line(Arc::new(FrameLine {
            frame_id: self.frame_id.to_string(),
            job_id: self.job_id.clone(),
            line: l as u32,
            lines: lines as u32,
            trace_um: as_stored(&self.trace[row.clone()]),
            retrace_um: as_stored(&self.retrace[row]),
            monitor_error_pct: check.flatten().map(|c| c.error_pct),
        }));
        Ok(())
    }

    /// What was acquired.
    fn finish(self) -> Acquired {
        let settings = self.settings;
        let pixels = settings.pixels as usize;
        let fidelity = self.sample.as_ref().map(|g| {
            let p = g.params();
            let pixel_um = settings.range_um / pixels as f64;
            // A ridge narrower than two pixels is aliased, not resolved: no contrast.
            let period_px = if p.fine_width_um >= 2.0 * pixel_um {
                p.fine_pitch_um / pixel_um
            } else {
                0.0
            };
            let of = |image: &[f64], ideal: &[f64]| {
                ImageFidelity::measure(image, ideal, pixels, period_px, p.height_um / 2.0)
            };
            ImageFidelity::both(
                &of(&self.trace, &self.ideal_trace),
                &of(&self.retrace, &self.ideal_retrace),
            )
        });
        let has_truth = self.has_truth;
        Acquired {
            blind_lines: self.blind_lines,
            truth: if has_truth { self.truth.finish() } else { None },
            fidelity: has_truth.then_some(fidelity).flatten(),
            monitor_error_pct: self.monitor_error_pct,
            trace: self.trace,
            retrace: self.retrace,
            trace_x: self.trace_x,
            retrace_x: self.retrace_x,
            has_truth,
            first_line_s: self.first_line_s,
        }
    }
}

impl Pass for FramePass<'_> {
    #[inline]
    fn sample(&mut self, k: usize) -> (f64, f64, f64) {
        let samples = self.reference.len();
        let (c, i) = (k / samples, k % samples);
        let y = self.y_um(c);
        let v = match &mut *self.drive {
            Drive::Table(table) => table.get(i).copied().unwrap_or(f64::NAN),
            Drive::Tracked { table, .. } => {
                let (lo, hi) = self.drive_range_v;
                (table[i] + self.live_v).clamp(lo, hi)
            }
            Drive::Pid(_) => f64::NAN,
        };
        // A loop's setpoint is the reference itself; an open-loop line's readings
        // are set against the reference as the sensor sees it.
        let setpoint = match &*self.drive {
            Drive::Pid(_) => self.reference[i],
            Drive::Table(_) | Drive::Tracked { .. } => self.sensed[i],
        };
        (v, setpoint, y)
    }

    fn block_end(&self, k: usize) -> usize {
        let samples = self.reference.len();
        (k / samples + 1) * samples
    }

    fn reading(&mut self, device: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop> {
        let samples = self.reference.len();
        let (c, i) = (k / samples, k % samples);
        if let Drive::Tracked { tracker, .. } = &mut *self.drive {
            tracker.push(i, reading.sensor_um);
            self.live_v = tracker.live_v();
        }
        self.monitor.push(i, reading.sensor_um);
        if c < self.lead {
            if i + 1 == samples {
                if self.sensing != Sensing::Off {
                    device.check_followed(
                        self.monitor.finish(),
                        &format!("lead-in cycle {} of {}", c + 1, self.lead),
                    )?;
                } else {
                    self.monitor.finish();
                }
                self.learn_drift();
                if c + 1 == self.lead
                    && let Drive::Tracked { tracker, .. } = &mut *self.drive
                {
                    tracker.begin_image();
                }
            }
            return Ok(());
        }
        let l = c - self.lead;
        if i == 0 {
            let lines = self.settings.lines;
            device.set_phase_quiet(Phase::Line {
                line: l as u32 + 1,
                of: lines,
            });
        }
        let x = reading.true_x_um.unwrap_or(f64::NAN);
        self.has_truth &= reading.true_x_um.is_some();
        self.truth.push(x);
        self.heights[i] = reading.height_um;
        self.xs[i] = x;
        if i + 1 == samples {
            self.learn_drift();
            self.end_line(device, l)?;
        }
        Ok(())
    }
}
