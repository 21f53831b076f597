//! The jobs the device thread runs: prescan + fit (+ refinement), frame, and the fit
//! override. Each runs sample by sample through [`Device::sample`], so pacing,
//! commands and cancellation are served between blocks.

use std::sync::Arc;
use std::time::SystemTime;

use super::settings::PrescanFailure;
use super::thread::{Device, Stop};
use super::{
    DeviceError, EventKind, FitRecord, FitSource, FrameLine, FrameMeta, PrescanRecord,
    ScannerState, Severity,
};
use crate::acquisition::{BuildFrame, ChannelImage, FrameContent};
use postfit_core::control::{Half, Pid, PidGains, ScanLine};
use postfit_core::postfit::FitError;
use postfit_core::postfit::truth::TruthAccumulator;
use postfit_core::postfit::{
    Fit, LearningSequence, OrderResidual, Polynomial, PrescanSequence, refine,
};
use postfit_core::scan::RefitPolicy;

impl Device {
    /// A fault when an RMS tracking error is not a number or above
    /// `faults.max_tracking_error_pct` of the range. A working high-gain loop tracks to
    /// ≈ 0.3 %; the default 5 % is far outside that and far below the tens of percent
    /// of a saturated sensor or a stuck drive.
    fn check_tracking(&self, rms_um: f64, line: &ScanLine, what: &str) -> Result<(), Stop> {
        let max_pct = self.config.faults.max_tracking_error_pct;
        let pct = 100.0 * rms_um / line.range_um();
        if rms_um.is_nan() || pct > max_pct {
            return Err(Stop::Fault(format!(
                "{what}: RMS tracking error {rms_um:.3} µm ({pct:.1} % of the range, at most {max_pct} % allowed by faults.max_tracking_error_pct); the sensor may be saturated, the drive stuck, or the range beyond the scanner's stroke"
            )));
        }
        Ok(())
    }

    /// The sensor's reading at the start of the next sample, or a fault naming `during`
    /// when there is none (a dropout): a closed loop must not run blind.
    fn reading(&self, during: &str) -> Result<f64, Stop> {
        if self.reading_um.is_finite() {
            Ok(self.reading_um)
        } else {
            Err(Stop::Fault(format!(
                "the displacement sensor gave no reading {during} (dropout); check the sensor"
            )))
        }
    }

    /// A prescan job: prescan, fit, refine; a success clears a fault.
    pub(super) fn prescan_job(&mut self) -> Result<(), Stop> {
        let line = self.line()?;
        self.progress.1 = self.prescan_samples(&line);
        self.prescan_and_fit(&line)?;
        Ok(())
    }

    fn line(&self) -> Result<ScanLine, Stop> {
        self.settings
            .validate(&self.limits)
            .map_err(|e| Stop::Failed(format!("invalid setting {e}")))
    }

    /// Samples a prescan + refinement takes (for progress).
    fn prescan_samples(&self, line: &ScanLine) -> usize {
        let refine = self.settings.refine();
        line.samples() * (self.settings.prescan_cycles as usize + refine.iterations * refine.cycles)
    }

    /// Steps 1 and 2: approach the line start closed-loop, prescan, fit, refine; the
    /// new fit goes into force (and to disk as the last good fit).
    pub(super) fn prescan_and_fit(&mut self, line: &ScanLine) -> Result<String, Stop> {
        let started = self.scanner.time_s();
        self.set_state(ScannerState::Prescanning);
        self.set_phase("prescan");
        self.scanner.set_sensor(true);
        // The first reading after switching on.
        let r = self.sample(self.drive_v, f64::NAN, self.y_um)?;
        self.reading_um = r.sensor_um.unwrap_or(f64::NAN);
        self.approach_closed_loop(line)?;
        let (min_v, max_v) = (self.info.drive_min_v, self.info.drive_max_v);
        let settings = self.settings.prescan();
        let mut seq = PrescanSequence::new(
            line,
            PidGains::HIGH,
            settings,
            (min_v, max_v),
            self.drive_v,
            self.reading_um,
        )
        .map_err(|e| Stop::Failed(e.to_string()))?;
        let reference = line.reference_line();
        // Cuts count from the first recorded cycle: the dropped first cycle may start
        // with a step from the approach's last drive.
        let mut cut_before = self.slew_limited_samples;
        let (mut k, mut tracking_ss, mut tracking_n) = (0usize, 0.0, 0usize);
        let record_from = settings.discard_cycles * line.samples();
        while let Some(v) = {
            let reading = self.reading("during the prescan")?;
            if k == record_from {
                cut_before = self.slew_limited_samples;
            }
            if k >= record_from {
                let e = reference[k % reference.len()] - reading;
                tracking_ss += e * e;
                tracking_n += 1;
            }
            seq.step(reading)
        } {
            self.sample(v, reference[k % reference.len()], self.y_um)?;
            k += 1;
        }
        self.check_uncut(cut_before, k.saturating_sub(record_from), "prescan")?;
        let average = seq
            .finish()
            .map_err(|e| Stop::Fault(format!("prescan failed: {e}")))?;
        let duration_s = self.scanner.time_s() - started;
        let tracking_rms_um = if tracking_n > 0 {
            (tracking_ss / tracking_n as f64).sqrt()
        } else {
            f64::NAN
        };
        // A loop that did not track (saturated sensor, stuck drive, unstable loop, a scan
        // beyond the stroke) gives an average that is no drive: never fit it.
        self.check_tracking(
            tracking_rms_um,
            line,
            "the prescan did not track the scan line",
        )?;
        self.set_state(ScannerState::Fitting);
        self.set_phase("fit");
        let options = self.settings.fit_options();
        let fit_clock = std::time::Instant::now();
        let report = self
            .basis(line.half_samples())
            .fit(&average, &options)
            .map_err(|e| Stop::Failed(format!("fit failed: {e}")))?;
        let fit_compute_s = fit_clock.elapsed().as_secs_f64();
        let max_residual_v = self.config.faults.max_fit_residual_v;
        let residual = &report.residual;
        let worst_v = residual.forward_rms_v.max(residual.backward_rms_v);
        if worst_v.is_nan() || worst_v > max_residual_v {
            return Err(Stop::Fault(format!(
                "the fit failed its quality gate: RMS residual {:.3} V forward, {:.3} V backward (order {}), at most {max_residual_v} V allowed by faults.max_fit_residual_v; the prescan was too noisy or did not track",
                residual.forward_rms_v, residual.backward_rms_v, residual.order
            )));
        }
        let mut fit = report.fit.clone();
        fit.check(line, min_v, max_v).map_err(|e| {
            Stop::Failed(format!("the fitted drive leaves the amplifier's range ({e}); reduce range_um or move offset_um"))
        })?;
        let prescan_id = self.next_prescan_id();
        let refine_settings = self.settings.refine();
        for i in 0..refine_settings.iterations {
            self.set_phase(format!("refine {}/{}", i + 1, refine_settings.iterations));
            let mut seq = LearningSequence::new(
                &fit,
                line,
                refine_settings.cycles,
                refine_settings.settle_cycles,
            )
            .map_err(|e| Stop::Failed(e.to_string()))?;
            let mut k = 0usize;
            // From the second line on: the first settles from the last drive.
            let mut cut_before = self.slew_limited_samples;
            while let Some(v) = { seq.step(self.reading("during refinement")?) } {
                if k == line.samples() {
                    cut_before = self.slew_limited_samples;
                }
                self.sample(v, reference[k % reference.len()], self.y_um)?;
                k += 1;
            }
            self.check_uncut(cut_before, k.saturating_sub(line.samples()), "refinement")?;
            let error = seq
                .finish()
                .map_err(|e| Stop::Fault(format!("refinement failed: {e}")))?;
            let n = (error.forward.len() + error.backward.len()) as f64;
            let error_rms_um = (error
                .forward
                .iter()
                .chain(&error.backward)
                .map(|e| e * e)
                .sum::<f64>()
                / n)
                .sqrt();
            self.check_tracking(
                error_rms_um,
                line,
                "the scanner did not follow the fitted drive during refinement",
            )?;
            let basis = self.basis(line.half_samples()).clone();
            let better = refine(
                &basis,
                &fit,
                &error,
                line.range_um(),
                refine_settings.learning_gain,
            )
            .map_err(|e| Stop::Failed(format!("refinement failed: {e}")))?;
            better.check(line, min_v, max_v).map_err(|e| {
                Stop::Failed(format!(
                    "the refined drive leaves the amplifier's range ({e})"
                ))
            })?;
            fit = better;
        }
        // A fit the amplifier cannot follow would be cut on every line of the frame.
        self.check_slew(&fit, line).map_err(|e| {
            Stop::Fault(format!(
                "the fitted drive is too steep for the amplifier: {e}"
            ))
        })?;
        let record = PrescanRecord {
            id: prescan_id.clone(),
            average,
            sweep: report.sweep.clone(),
            cycles_dropped: settings.discard_cycles,
            duration_s,
            started_device_s: started,
            settings: self.settings.clone(),
            tracking_rms_um,
            fit_duration_s: self.scanner.time_s() - started - duration_s,
            fit_compute_s,
        };
        {
            let mut prescans = self
                .publisher
                .shared
                .prescans
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            prescans.push_back(Arc::new(record));
            while prescans.len() > self.config.history {
                prescans.pop_front();
            }
        }
        if let Some(job) = &mut self.job {
            job.prescan_id = Some(prescan_id.clone());
        }
        self.install_fit(FitRecord {
            fit,
            source: FitSource::Prescan,
            created_at: SystemTime::now(),
            created_device_s: self.scanner.time_s(),
            prescan_id: Some(prescan_id.clone()),
            settings: self.settings.clone(),
            residual: report.residual,
            locked: false,
            refinements: refine_settings.iterations,
            restored: false,
        });
        // The scanner tracked and fitted: whatever fault there was is gone.
        if let Some(fault) = self.fault.take() {
            tracing::info!(reason = %fault.reason, "fault cleared by a successful prescan");
        }
        Ok(prescan_id)
    }

    /// Moves the reference from where the scanner is to the line's start at the scan
    /// speed, with the high-gain PID closed: the prescan then starts on the line.
    fn approach_closed_loop(&mut self, line: &ScanLine) -> Result<(), Stop> {
        let from = self.reading("when switched on")?;
        let to = line.reference(0);
        let speed_um_per_s = 2.0 * line.range_um() * line.line_rate_hz();
        let dt = 1.0 / self.info.sample_rate_hz;
        let steps = (((to - from).abs() / speed_um_per_s / dt).ceil() as usize).max(1);
        let mut pid = Pid::new(
            PidGains::HIGH,
            dt,
            self.info.drive_min_v,
            self.info.drive_max_v,
        );
        pid.reset(self.drive_v, from);
        for k in 1..=steps {
            let reading = self.reading("on the way to the line start")?;
            let reference = from + (to - from) * k as f64 / steps as f64;
            let v = pid.update(reference, reading);
            self.sample(v, reference, self.y_um)?;
        }
        Ok(())
    }

    /// Puts `record` in force, hands it to the writer to persist (without waiting:
    /// the lead-in follows at once), tells everyone.
    fn install_fit(&mut self, record: FitRecord) {
        match serde_json::to_value(&record) {
            Ok(value) => self.writer.save_fit(value),
            Err(e) => tracing::error!(error = %e, "could not serialise the fit"),
        }
        self.fit = Some(record);
        self.publish(EventKind::FitUpdated, None);
    }

    /// The fit override of SetFit.
    pub(super) fn set_fit(
        &mut self,
        forward: Vec<f64>,
        backward: Vec<f64>,
        lock: bool,
    ) -> Result<FitRecord, DeviceError> {
        let line = self.settings.validate(&self.limits)?;
        for (name, c) in [("forward", &forward), ("backward", &backward)] {
            if !(3..=6).contains(&c.len()) {
                return Err(DeviceError::InvalidFit(format!(
                    "{name} has {} coefficients; give 3 to 6 (orders 2 to 5), c0 first",
                    c.len()
                )));
            }
            if let Some(i) = c.iter().position(|x| !x.is_finite()) {
                return Err(DeviceError::InvalidFit(format!(
                    "{name}.coefficients[{i}] is not a finite number"
                )));
            }
        }
        if forward.len() != backward.len() {
            return Err(DeviceError::InvalidFit(format!(
                "forward has {} coefficients and backward {}; give both the same order",
                forward.len(),
                backward.len()
            )));
        }
        let fit = Fit {
            forward: Polynomial {
                coefficients: forward,
            },
            backward: Polynomial {
                coefficients: backward,
            },
            continuous: false,
        };
        fit.check(&line, self.info.drive_min_v, self.info.drive_max_v)
            .map_err(|e| match &e {
                FitError::OutOfLimits { half, .. } => {
                    let name = if *half == Half::Forward {
                        "forward"
                    } else {
                        "backward"
                    };
                    DeviceError::FitOutOfRange(format!("{name}.coefficients: {e}"))
                }
                _ => DeviceError::InvalidFit(e.to_string()),
            })?;
        self.check_slew(&fit, &line)?;
        let order = fit.order();
        let record = FitRecord {
            fit,
            source: FitSource::Override,
            created_at: SystemTime::now(),
            created_device_s: self.scanner.time_s(),
            prescan_id: None,
            settings: self.settings.clone(),
            residual: OrderResidual {
                order,
                forward_rms_v: 0.0,
                backward_rms_v: 0.0,
            },
            locked: lock,
            refinements: 0,
            restored: false,
        };
        self.install_fit(record.clone());
        Ok(record)
    }

    /// A fault when the slew limit cut more than 0.1 % of the `samples` recorded since
    /// `cut_before`: the recorded drive would not be the one applied, so no fit may be
    /// made from it.
    fn check_uncut(&self, cut_before: u64, samples: usize, what: &str) -> Result<(), Stop> {
        let cut = self.slew_limited_samples - cut_before;
        // The high-gain PID steps past the limit on rare samples (a sensor-noise spike
        // through the derivative): a few in 10⁵ change the averaged drive by nothing
        // measurable. More than 0.1 % is a loop that rings or a limit set too low.
        if cut > 0 && cut as f64 <= 1e-3 * samples as f64 {
            tracing::info!(cut, samples, what, "the slew limit cut a few samples");
            return Ok(());
        }
        if cut > 0 {
            return Err(Stop::Fault(format!(
                "the amplifier's slew limit cut {cut} samples of the {what} (device.max_slew_v_per_s = {} V/s): the recorded drive is not the applied one; the loop may be unstable, or the limit too low",
                self.config.max_slew_v_per_s
            )));
        }
        Ok(())
    }

    /// Refuses an override whose drive would change faster than the amplifier's slew
    /// limit anywhere on the line (within a half, or in the jump at a turnaround):
    /// the device would cut such steps, so the scan would not be the one asked for.
    fn check_slew(&self, fit: &Fit, line: &ScanLine) -> Result<(), DeviceError> {
        let table = fit.drive_line(line);
        let n = table.len();
        let (k, step) = (0..n)
            .map(|k| (k, (table[(k + 1) % n] - table[k]).abs()))
            .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
        if step > self.max_step_v() {
            let half = line.half_samples();
            let field = if k + 1 == half || k + 1 == n {
                "forward.coefficients and backward.coefficients (the jump at a turnaround)"
            } else if k < half {
                "forward.coefficients"
            } else {
                "backward.coefficients"
            };
            return Err(DeviceError::FitOutOfRange(format!(
                "{field}: the drive changes by {step:.3} V in one sample ({:.0} V/s); at most {:.0} V/s (device.max_slew_v_per_s)",
                step * self.info.sample_rate_hz,
                self.config.max_slew_v_per_s
            )));
        }
        Ok(())
    }

    /// Whether a frame must first refit, by policy and lock.
    pub(super) fn needs_refit(&self) -> bool {
        let Some(fit) = &self.fit else {
            return self.settings.refit_policy != RefitPolicy::Never;
        };
        if fit.locked {
            return false;
        }
        if !fit.settings.same_line_as(&self.settings) {
            return self.settings.refit_policy != RefitPolicy::Never;
        }
        match self.settings.refit_policy {
            RefitPolicy::BeforeEveryFrame => true,
            RefitPolicy::Never => false,
            RefitPolicy::IfOlderThan => {
                fit.restored
                    || self.scanner.time_s() - fit.created_device_s > self.settings.refit_max_age_s
            }
        }
    }

    /// A frame job: refit by policy, lead in, acquire the lines, store the frame.
    pub(super) fn frame_job(&mut self) -> Result<(), Stop> {
        let line = self.line()?;
        let settings = self.settings.clone();
        let started = self.scanner.time_s();
        let (pixels, lines) = (settings.pixels as usize, settings.lines as usize);
        let refit = self.needs_refit();
        let frame_samples = line.samples() * (settings.lead_in_cycles as usize + lines);
        self.progress.1 = frame_samples
            + if refit {
                self.prescan_samples(&line)
            } else {
                0
            };
        let previous_fit = self.fit.as_ref().map(|f| f.fit.clone());
        let mut warnings = Vec::new();
        let prescan_id = if refit {
            match self.prescan_and_fit(&line) {
                Ok(id) => Some(id),
                Err(Stop::Fault(reason)) if self.may_use_last_good_fit(&settings) => {
                    let warning = self.fall_back_to_last_good_fit(&reason);
                    warnings.push(warning);
                    None
                }
                Err(stop) => return Err(stop),
            }
        } else {
            None
        };
        let prescan_duration_s = if refit {
            self.scanner.time_s() - started
        } else {
            0.0
        };
        let record = match &self.fit {
            Some(f) if f.settings.same_line_as(&settings) => f.clone(),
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
            .check(&line, self.info.drive_min_v, self.info.drive_max_v)
            .map_err(|e| {
                Stop::Failed(format!(
                    "the fit in force leaves the amplifier's range: {e}"
                ))
            })?;
        let frame_id = self.writer.next_id();
        if let Some(job) = &mut self.job {
            job.frame_id = Some(frame_id.clone());
        }
        // From the moment the frame has an id, WatchFrame can follow it.
        {
            let mut frame = self
                .publisher
                .shared
                .frame
                .lock()
                .unwrap_or_else(|e| e.into_inner());
            let job_id = self.job.as_ref().map(|j| j.id.clone()).unwrap_or_default();
            *frame = Some(super::FrameInProgress {
                frame_id: frame_id.clone(),
                job_id,
                lines: Vec::new(),
            });
        }
        // Step 3: the sensor off, the fitted drive.
        self.scanner.set_sensor(false);
        self.reading_um = f64::NAN;
        self.set_state(ScannerState::Scanning);
        self.set_phase("lead-in");
        let table = record.fit.drive_line(&line);
        let reference = line.reference_line();
        let y_of = |l: usize| {
            settings.offset_um - settings.range_um / 2.0
                + settings.range_um * (l as f64 + 0.5) / lines as f64
        };
        self.ramp_to(table[0], y_of(0), true)?;
        for _ in 0..settings.lead_in_cycles {
            for k in 0..table.len() {
                self.sample(table[k], reference[k], y_of(0))?;
            }
        }
        let half = line.half_samples();
        let pixel_of: Vec<usize> = (0..half).map(|j| j * pixels / half).collect();
        let mut trace = vec![0.0; pixels * lines];
        let mut retrace = vec![0.0; pixels * lines];
        let mut trace_x = vec![0.0; pixels * lines];
        let mut retrace_x = vec![0.0; pixels * lines];
        let mut counts = vec![0usize; pixels];
        let ringing_window = (self.info.sample_rate_hz / 2000.0).round() as usize;
        let mut truth = TruthAccumulator::new(&line, ringing_window);
        let mut has_truth = true;
        let first_line_s = self.scanner.time_s();
        let cut_before = self.slew_limited_samples;
        for l in 0..lines {
            self.set_phase_quiet(format!("line {}/{}", l + 1, lines));
            let y = y_of(l);
            counts.iter_mut().for_each(|c| *c = 0);
            let row = l * pixels;
            for (k, (&v, &r)) in table.iter().zip(&reference).enumerate() {
                let reading = self.sample(v, r, y)?;
                let (half_kind, j) = line.locate(k);
                let p = match half_kind {
                    Half::Forward => pixel_of[j],
                    Half::Backward => pixels - 1 - pixel_of[j],
                };
                let x = reading.true_x_um.unwrap_or(f64::NAN);
                has_truth &= reading.true_x_um.is_some();
                truth.push(x);
                let (image, xs) = match half_kind {
                    Half::Forward => (&mut trace, &mut trace_x),
                    Half::Backward => (&mut retrace, &mut retrace_x),
                };
                image[row + p] += reading.height_um;
                xs[row + p] += x;
                if half_kind == Half::Forward {
                    counts[p] += 1;
                }
            }
            // Both halves have the same bins (mirrored), so one count serves both.
            for p in 0..pixels {
                let n = counts[p].max(1) as f64;
                trace[row + p] /= n;
                trace_x[row + p] /= n;
            }
            for p in 0..pixels {
                let n = counts[pixels - 1 - p].max(1) as f64;
                retrace[row + p] /= n;
                retrace_x[row + p] /= n;
            }
            // Live lines carry what the GSF file will hold (f32 metres), so a watcher
            // sees the same numbers live and from the store.
            let as_stored = |v: &[f64]| {
                v.iter()
                    .map(|h| f64::from((h * 1e-6) as f32) * 1e6)
                    .collect()
            };
            let msg = Arc::new(FrameLine {
                frame_id: frame_id.clone(),
                job_id: self.job.as_ref().map(|j| j.id.clone()).unwrap_or_default(),
                line: l as u32,
                lines: lines as u32,
                trace_um: as_stored(&trace[row..row + pixels]),
                retrace_um: as_stored(&retrace[row..row + pixels]),
            });
            {
                let mut frame = self
                    .publisher
                    .shared
                    .frame
                    .lock()
                    .unwrap_or_else(|e| e.into_inner());
                if let Some(current) = frame.as_mut() {
                    current.lines.push(msg.clone());
                }
                let _ = self.publisher.lines.send(msg);
            }
        }
        let cut = self.slew_limited_samples - cut_before;
        if cut > 0 {
            warnings.push(format!(
                "the amplifier's slew limit cut {cut} samples of this frame's drive (device.max_slew_v_per_s): the scan was not the fitted one there"
            ));
        }
        let metrics = if has_truth { truth.finish() } else { None };
        let drift_v = previous_fit
            .filter(|_| prescan_id.is_some())
            .map(|prev| prev.rms_difference_v(&record.fit, &line));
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
            started_device_s: first_line_s,
            duration_s: self.scanner.time_s() - started,
            prescan_duration_s,
            truth: metrics,
            drift_since_previous_fit_v: drift_v,
            files,
            pixels: pixels as u32,
            lines: lines as u32,
            served_line_rate_hz: line.line_rate_hz(),
            warnings,
        };
        self.set_phase("saving");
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

    /// Whether a failed prescan may fall back to the fit in force: by policy, and only
    /// for a fit made for the same scan line.
    fn may_use_last_good_fit(&self, settings: &postfit_core::scan::ScanSettings) -> bool {
        self.config.faults.prescan_failure == PrescanFailure::UseLastGoodFit
            && self
                .fit
                .as_ref()
                .is_some_and(|f| f.settings.same_line_as(settings))
    }

    /// After a failed prescan under `use_last_good_fit`: a WARNING fault, the sensor
    /// off, and the warning the frame carries.
    fn fall_back_to_last_good_fit(&mut self, reason: &str) -> String {
        let fit = self.fit.as_ref().expect("checked by may_use_last_good_fit");
        let warning = format!(
            "the prescan before this frame failed ({reason}); the frame was taken with the last good fit ({}, made at device time {:.1} s) instead (faults.prescan_failure = use_last_good_fit)",
            fit.prescan_id.as_deref().unwrap_or("an override"),
            fit.created_device_s
        );
        self.raise_fault(Severity::Warning, warning.clone());
        self.state = ScannerState::Fault;
        self.publish(EventKind::Fault, None);
        self.scanner.set_sensor(false);
        self.reading_um = f64::NAN;
        warning
    }

    /// Sets the phase without publishing an event (progress events carry it).
    fn set_phase_quiet(&mut self, phase: String) {
        self.strike_armed(&phase);
        if let Some(job) = &mut self.job {
            job.phase = phase;
        }
    }

    /// Hands the frame to the writer and holds the scanner until it is durable (see
    /// [`Device::hold_until_durable`]); the files are built on the writer thread.
    fn save_frame(
        &mut self,
        meta: FrameMeta,
        trace: Vec<f64>,
        retrace: Vec<f64>,
        truth: Option<(Vec<f64>, Vec<f64>)>,
    ) -> Result<(), Stop> {
        let id = meta.id.clone();
        let build: BuildFrame = Box::new(move |meta: &FrameMeta| {
            let to_m = |v: Vec<f64>| v.into_iter().map(|h| h * 1e-6).collect::<Vec<f64>>();
            let s = &meta.settings;
            let extra = vec![
                ("FrameId".to_string(), meta.id.clone()),
                (
                    "LineRateHz".to_string(),
                    meta.served_line_rate_hz.to_string(),
                ),
                ("FitOrder".to_string(), meta.fit.fit.order().to_string()),
            ];
            let channels = vec![
                gsf_channel(s, "trace", "Topography (trace)", &extra, to_m(trace)),
                gsf_channel(s, "retrace", "Topography (retrace)", &extra, to_m(retrace)),
            ];
            let extra_json = truth
                .map(|(tx, rx)| {
                    let value = serde_json::json!({ "trace_x_um": tx, "retrace_x_um": rx, "metrics": meta.truth });
                    ("truth".to_string(), value)
                })
                .into_iter()
                .collect();
            Ok(FrameContent {
                channels,
                extra_json,
            })
        });
        let failed = |e: crate::acquisition::SaveError| {
            Stop::Failed(format!("could not save frame {id}: {e}"))
        };
        let pending = self.writer.save_frame(meta, build).map_err(failed)?;
        self.hold_until_durable(&id, &pending).map_err(failed)?;
        Ok(())
    }
}

/// One channel of a frame as a GSF image named `name`: XReal/YReal the scan range,
/// heights in metres. Row 0 is line 0, the smallest y (`offset − range/2`), which
/// Gwyddion shows at the top (its y axis points down); column 0 is the smallest x.
fn gsf_channel(
    s: &postfit_core::scan::ScanSettings,
    name: &str,
    title: &str,
    extra: &[(String, String)],
    data_m: Vec<f64>,
) -> ChannelImage {
    ChannelImage {
        name: name.to_owned(),
        x_res: s.pixels as usize,
        y_res: s.lines as usize,
        x_real_m: s.range_um * 1e-6,
        y_real_m: s.range_um * 1e-6,
        x_offset_m: (s.offset_um - s.range_um / 2.0) * 1e-6,
        y_offset_m: (s.offset_um - s.range_um / 2.0) * 1e-6,
        z_units: "m".to_owned(),
        title: title.to_owned(),
        extra: extra.to_vec(),
        data_m,
    }
}
