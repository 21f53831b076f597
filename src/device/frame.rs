//! The frame job, as named steps over the [`Device`]: refit by policy (or fall back to
//! the last good fit), take the fit for the frame, lead in on the first line, acquire
//! the lines open-loop with the sensor off (each written a block at a time, binned
//! into pixels by [`crate::acquisition::binning`] and published as it ends), then
//! store the frame.

use std::sync::Arc;
use std::time::SystemTime;

use super::phase::Phase;
use super::settings::PrescanFailure;
use super::thread::{Device, Stop};
use super::{EventKind, FitRecord, FrameLine, FrameMeta, ScannerState, Severity};
use crate::acquisition::LineBinning;
use postfit_core::control::ScanLine;
use postfit_core::postfit::truth::{TruthAccumulator, TruthMetrics};
use postfit_core::scan::ScanSettings;

/// What the refit step leaves for the frame.
struct Refit {
    /// The prescan run for the frame, if one ran and succeeded.
    prescan_id: Option<String>,
    /// Device time of the prescan + fit (+ refinement), s.
    duration_s: f64,
    /// The frame's warnings so far.
    warnings: Vec<String>,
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
    /// Whether it did.
    has_truth: bool,
    /// Device time the first line started, s.
    first_line_s: f64,
}

impl Device {
    /// A frame job: refit by policy, lead in, acquire the lines, store the frame.
    pub(super) fn frame_job(&mut self) -> Result<(), Stop> {
        let line = self.line()?;
        let settings = self.settings.clone();
        let started = self.io.time_s();
        let refit = self.needs_refit();
        let frame_samples =
            line.samples() * (settings.lead_in_cycles as usize + settings.lines as usize);
        self.progress_total = frame_samples
            + if refit {
                self.prescan_samples(&line)
            } else {
                0
            };
        let previous_fit = self.fit.as_ref().map(|f| f.fit.clone());
        let Refit {
            prescan_id,
            duration_s: prescan_duration_s,
            mut warnings,
        } = self.refit_for_frame(&line, &settings, refit, started)?;
        let record = self.fit_for_frame(&line, &settings)?;
        let frame_id = self.writer.next_id();
        if let Some(job) = &mut self.job {
            job.frame_id = Some(frame_id.clone());
        }
        // From the moment the frame has an id, WatchFrame can follow it.
        self.publisher.begin_frame(&frame_id, &self.job_id());
        // Step 3: the sensor off, the fitted drive.
        self.sensor(false)?;
        self.set_state(ScannerState::Scanning);
        self.set_phase(Phase::LeadIn);
        let table = record.fit.drive_line(&line);
        self.lead_in(&line, &settings, &table)?;
        let cut_before = self.io.slew_limited_samples;
        let acquired = self.acquire_lines(&line, &settings, &table, &frame_id)?;
        let cut = self.io.slew_limited_samples - cut_before;
        if cut > 0 {
            warnings.push(format!(
                "the amplifier's slew limit cut {cut} samples of this frame's drive (device.max_slew_v_per_s): the scan was not the fitted one there"
            ));
        }
        let drift_v = previous_fit
            .filter(|_| prescan_id.is_some())
            .map(|prev| prev.rms_difference_v(&record.fit, &line));
        let has_truth = acquired.has_truth;
        let rel = |name: &str| format!("frames/{frame_id}/{frame_id}{name}");
        let mut files = vec![rel("-trace.gsf"), rel("-retrace.gsf"), rel(".json")];
        if has_truth {
            files.push(rel("-truth.json"));
        }
        let meta = FrameMeta {
            id: frame_id.clone(),
            created_at: SystemTime::now(),
            settings: settings.clone(),
            fit: record,
            prescan_id,
            started_device_s: acquired.first_line_s,
            duration_s: self.io.time_s() - started,
            prescan_duration_s,
            truth: acquired.truth,
            drift_since_previous_fit_v: drift_v,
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
        self.save_frame(
            meta,
            trace,
            retrace,
            has_truth.then_some((trace_x, retrace_x)),
        )?;
        self.frames_completed += 1;
        self.publish(EventKind::FrameCompleted, Some(frame_id));
        Ok(())
    }

    /// The running job's id ("" outside a job).
    fn job_id(&self) -> String {
        self.job.as_ref().map(|j| j.id.clone()).unwrap_or_default()
    }

    /// Prescans when the policy asks; under `use_last_good_fit` a prescan that faults
    /// falls back to the fit in force with a warning.
    fn refit_for_frame(
        &mut self,
        line: &ScanLine,
        settings: &ScanSettings,
        refit: bool,
        started: f64,
    ) -> Result<Refit, Stop> {
        let mut warnings = Vec::new();
        if !refit {
            return Ok(Refit {
                prescan_id: None,
                duration_s: 0.0,
                warnings,
            });
        }
        let prescan_id = match self.prescan_and_fit(line) {
            Ok(id) => Some(id),
            Err(Stop::Fault(reason)) if self.may_use_last_good_fit(settings) => {
                warnings.push(self.fall_back_to_last_good_fit(&reason)?);
                None
            }
            Err(stop) => return Err(stop),
        };
        Ok(Refit {
            prescan_id,
            duration_s: self.io.time_s() - started,
            warnings,
        })
    }

    /// The fit in force, if it belongs to these settings and stays in the amplifier's
    /// range.
    fn fit_for_frame(&self, line: &ScanLine, settings: &ScanSettings) -> Result<FitRecord, Stop> {
        let record = match &self.fit {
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
            .check(line, self.info.drive_min_v, self.info.drive_max_v)
            .map_err(|e| {
                Stop::Failed(format!(
                    "the fit in force leaves the amplifier's range: {e}"
                ))
            })?;
        Ok(record)
    }

    /// Ramps to the first line's start and runs the lead-in cycles on it.
    fn lead_in(
        &mut self,
        line: &ScanLine,
        settings: &ScanSettings,
        table: &[f64],
    ) -> Result<(), Stop> {
        let reference = line.reference_line();
        let y0 = line_y_um(settings, 0);
        self.ramp_to(table[0], y0)?;
        let n = table.len() * settings.lead_in_cycles as usize;
        self.open_loop(
            n,
            |k| (table[k % table.len()], reference[k % reference.len()], y0),
            |_, _| {},
        )
    }

    /// The lines: each written open-loop, binned, and published as it ends.
    fn acquire_lines(
        &mut self,
        line: &ScanLine,
        settings: &ScanSettings,
        table: &[f64],
        frame_id: &str,
    ) -> Result<Acquired, Stop> {
        let (pixels, lines) = (settings.pixels as usize, settings.lines as usize);
        let reference = line.reference_line();
        let binning = LineBinning::new(line.half_samples(), pixels);
        let mut trace = vec![0.0; pixels * lines];
        let mut retrace = vec![0.0; pixels * lines];
        let mut trace_x = vec![0.0; pixels * lines];
        let mut retrace_x = vec![0.0; pixels * lines];
        let mut heights = vec![0.0; table.len()];
        let mut xs = vec![0.0; table.len()];
        let ringing_window = (self.info.sample_rate_hz / 2000.0).round() as usize;
        let mut truth = TruthAccumulator::new(line, ringing_window);
        let mut has_truth = true;
        let first_line_s = self.io.time_s();
        let job_id = self.job_id();
        for l in 0..lines {
            self.set_phase_quiet(Phase::Line {
                line: l as u32 + 1,
                of: lines as u32,
            });
            let y = line_y_um(settings, l);
            self.open_loop(
                table.len(),
                |k| (table[k], reference[k], y),
                |k, reading| {
                    let x = reading.true_x_um.unwrap_or(f64::NAN);
                    has_truth &= reading.true_x_um.is_some();
                    truth.push(x);
                    heights[k] = reading.height_um;
                    xs[k] = x;
                },
            )?;
            let row = l * pixels..(l + 1) * pixels;
            binning.bin(&heights, &mut trace[row.clone()], &mut retrace[row.clone()]);
            binning.bin(&xs, &mut trace_x[row.clone()], &mut retrace_x[row.clone()]);
            self.publisher.line(Arc::new(FrameLine {
                frame_id: frame_id.to_string(),
                job_id: job_id.clone(),
                line: l as u32,
                lines: lines as u32,
                trace_um: as_stored(&trace[row.clone()]),
                retrace_um: as_stored(&retrace[row]),
            }));
        }
        Ok(Acquired {
            truth: if has_truth { truth.finish() } else { None },
            trace,
            retrace,
            trace_x,
            retrace_x,
            has_truth,
            first_line_s,
        })
    }

    /// Whether a failed prescan may fall back to the fit in force: by policy, and only
    /// for a fit made for the same scan line.
    fn may_use_last_good_fit(&self, settings: &ScanSettings) -> bool {
        self.config.faults.prescan_failure == PrescanFailure::UseLastGoodFit
            && self
                .fit
                .as_ref()
                .is_some_and(|f| f.settings.same_line_as(settings))
    }

    /// After a failed prescan under `use_last_good_fit`: a WARNING fault, the sensor
    /// off, and the warning the frame carries.
    fn fall_back_to_last_good_fit(&mut self, reason: &str) -> Result<String, Stop> {
        let (prescan, made_s) = match &self.fit {
            Some(fit) => (
                fit.prescan_id
                    .clone()
                    .unwrap_or_else(|| "an override".into()),
                fit.created_device_s,
            ),
            None => return Err(Stop::Fault(reason.to_string())),
        };
        let warning = format!(
            "the prescan before this frame failed ({reason}); the frame was taken with the last good fit ({prescan}, made at device time {made_s:.1} s) instead (faults.prescan_failure = use_last_good_fit)",
        );
        self.raise_fault(Severity::Warning, warning.clone());
        self.state = ScannerState::Fault;
        self.publish(EventKind::Fault, None);
        self.sensor(false)?;
        Ok(warning)
    }
}

/// The y position of line `l`, µm: the lines' centres across the range.
fn line_y_um(settings: &ScanSettings, l: usize) -> f64 {
    settings.offset_um - settings.range_um / 2.0
        + settings.range_um * (l as f64 + 0.5) / settings.lines as f64
}

/// Live lines carry what the GSF file will hold (f32 metres), so a watcher sees the
/// same numbers live and from the store.
fn as_stored(v: &[f64]) -> Vec<f64> {
    v.iter()
        .map(|h| f64::from((h * 1e-6) as f32) * 1e6)
        .collect()
}
