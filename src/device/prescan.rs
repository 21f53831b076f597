//! The prescan job, as named steps over the [`Device`]: approach the line's start
//! closed-loop, record the PID prescan, fit the averaged drive, refine it open-loop
//! with the sensor on, and put the fit in force (a success clears a fault).
//!
//! The closed-loop steps go one sample at a time ([`Device::sample`]): sample `n`'s
//! reading sets sample `n + 1`'s drive. Refinement's drive does not depend on its
//! readings within a cycle, but the learning sequence consumes them as they come, so
//! it steps too.

use std::time::SystemTime;

use super::phase::Phase;
use super::thread::{Device, Stop};
use super::{FitRecord, FitSource, PrescanRecord, ScannerState};
use postfit_core::control::{Pid, ScanLine};
use postfit_core::postfit::{
    AveragedCycle, Fit, FitReport, LearningSequence, PrescanSequence, refine,
};

/// The slowest closed-loop approach to a line's start, µm/s: the whole stroke (20 µm
/// on the simulator) in 2 s at most, well within what the high-gain loop tracks.
const MIN_APPROACH_UM_PER_S: f64 = 10.0;

/// What the recording step hands to the fit.
struct Recorded {
    /// The averaged controller output.
    average: AveragedCycle,
    /// Device time the recording took, s.
    duration_s: f64,
    /// RMS of `reference − measured` over the recorded cycles, µm.
    tracking_rms_um: f64,
}

impl Device {
    /// A prescan job: prescan, fit, refine; a success clears a fault.
    pub(super) fn prescan_job(&mut self) -> Result<(), Stop> {
        let line = self.line()?;
        self.progress_total = self.prescan_samples(&line);
        self.prescan_and_fit(&line)?;
        Ok(())
    }

    /// The scan line of the settings in force.
    pub(super) fn line(&self) -> Result<ScanLine, Stop> {
        self.settings
            .validate(&self.limits)
            .map_err(|e| Stop::Failed(format!("invalid setting {e}")))
    }

    /// Samples a prescan + refinement takes (for progress).
    pub(super) fn prescan_samples(&self, line: &ScanLine) -> usize {
        let refine = self.settings.refine();
        line.samples() * (self.settings.prescan_cycles as usize + refine.iterations * refine.cycles)
    }

    /// Steps 1 and 2: approach the line start closed-loop, prescan, fit, refine; the
    /// new fit goes into force (and to disk as the last good fit).
    pub(super) fn prescan_and_fit(&mut self, line: &ScanLine) -> Result<String, Stop> {
        if !self.info.closed_loop {
            return Err(Stop::Failed(format!(
                "the {} backend cannot close a loop at its sample rate: it cannot prescan; set a fit (SetFit) and the refit policy to never",
                self.info.kind
            )));
        }
        let started = self.io.time_s();
        self.set_state(ScannerState::Prescanning);
        self.set_phase(Phase::Approach);
        self.sensor(true)?;
        // The first reading after switching on.
        self.sample(self.io.drive_v, f64::NAN, self.io.y_um)?;
        self.approach_closed_loop(line, self.io.y_um)?;
        self.set_phase(Phase::Prescan);
        let recorded = self.record_prescan(line, started)?;
        self.set_state(ScannerState::Fitting);
        self.set_phase(Phase::Fit);
        let fit_clock = std::time::Instant::now();
        let report = self.fit_average(line, &recorded.average)?;
        let fit_compute_s = fit_clock.elapsed().as_secs_f64();
        let prescan_id = self.next_prescan_id();
        let fit = self.refine_fit(line, report.fit.clone())?;
        // A fit the amplifier cannot follow would be cut on every line of the frame.
        self.check_slew(&fit, line).map_err(|e| {
            Stop::Fault(format!(
                "the fitted drive is too steep for the amplifier: {e}"
            ))
        })?;
        let refine_settings = self.settings.refine();
        self.remember_prescan(PrescanRecord {
            id: prescan_id.clone(),
            average: recorded.average,
            sweep: report.sweep.clone(),
            cycles_dropped: self.settings.prescan().discard_cycles,
            duration_s: recorded.duration_s,
            started_device_s: started,
            settings: self.settings.clone(),
            tracking_rms_um: recorded.tracking_rms_um,
            fit_duration_s: self.io.time_s() - started - recorded.duration_s,
            fit_compute_s,
        });
        if let Some(job) = &mut self.job {
            job.prescan_id = Some(prescan_id.clone());
        }
        self.install_fit(FitRecord {
            fit,
            source: FitSource::Prescan,
            created_at: SystemTime::now(),
            created_device_s: self.io.time_s(),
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

    /// The sensor's reading at the start of the next sample, or a fault naming `during`
    /// when there is none (a dropout): a closed loop must not run blind.
    pub(super) fn reading(&self, during: &str) -> Result<f64, Stop> {
        if self.io.reading_um.is_finite() {
            Ok(self.io.reading_um)
        } else {
            Err(Stop::Fault(format!(
                "the displacement sensor gave no reading {during} (dropout); check the sensor"
            )))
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
        let y_from = self.io.y_um;
        let from = self.reading("when switched on")?;
        let to = line.reference(0);
        // At the scan speed, but never slower than MIN_APPROACH_UM_PER_S: a small range
        // at a slow rate must not make the approach (device time ∝ 1/range) endless.
        let speed_um_per_s =
            (2.0 * line.range_um() * line.line_rate_hz()).max(MIN_APPROACH_UM_PER_S);
        let dt = 1.0 / self.info.sample_rate_hz;
        let steps = (((to - from).abs() / speed_um_per_s / dt).ceil() as usize).max(1);
        let mut pid = Pid::new(
            self.config.prescan_pid,
            dt,
            self.info.drive_min_v,
            self.info.drive_max_v,
        );
        pid.reset(self.io.drive_v, from);
        for k in 1..=steps {
            let reading = self.reading("on the way to the line start")?;
            let f = k as f64 / steps as f64;
            let reference = from + (to - from) * f;
            let v = pid.update(reference, reading);
            self.sample(v, reference, y_from + (y_to_um - y_from) * f)?;
        }
        Ok(())
    }

    /// The PID prescan: runs the sequence closed-loop, checks the slew limit did not
    /// cut the recorded drive and that the loop tracked, and returns the average.
    fn record_prescan(&mut self, line: &ScanLine, started: f64) -> Result<Recorded, Stop> {
        let (min_v, max_v) = (self.info.drive_min_v, self.info.drive_max_v);
        let settings = self.settings.prescan();
        let mut seq = PrescanSequence::new(
            line,
            self.config.prescan_pid,
            settings,
            (min_v, max_v),
            self.io.drive_v,
            self.io.reading_um,
        )
        .map_err(|e| Stop::Failed(e.to_string()))?;
        let reference = line.reference_line();
        // Cuts count from the first recorded cycle: the dropped first cycle may start
        // with a step from the approach's last drive.
        let mut cut_before = self.io.slew_limited_samples;
        let (mut k, mut tracking_ss, mut tracking_n) = (0usize, 0.0, 0usize);
        let record_from = settings.discard_cycles * line.samples();
        while let Some(v) = {
            let reading = self.reading("during the prescan")?;
            if k == record_from {
                cut_before = self.io.slew_limited_samples;
            }
            if k >= record_from {
                let e = reference[k % reference.len()] - reading;
                tracking_ss += e * e;
                tracking_n += 1;
            }
            seq.step(reading)
        } {
            self.sample(v, reference[k % reference.len()], self.io.y_um)?;
            k += 1;
        }
        self.check_uncut(cut_before, k.saturating_sub(record_from), "prescan")?;
        let average = seq
            .finish()
            .map_err(|e| Stop::Fault(format!("prescan failed: {e}")))?;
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
        Ok(Recorded {
            average,
            duration_s: self.io.time_s() - started,
            tracking_rms_um,
        })
    }

    /// The least-squares fit of the average (orders 2..=5 by the settings), through
    /// the quality gate and inside the amplifier's range.
    fn fit_average(&mut self, line: &ScanLine, average: &AveragedCycle) -> Result<FitReport, Stop> {
        let (min_v, max_v) = (self.info.drive_min_v, self.info.drive_max_v);
        let options = self.settings.fit_options();
        let report = self
            .basis(line.half_samples())
            .fit(average, &options)
            .map_err(|e| Stop::Failed(format!("fit failed: {e}")))?;
        let max_residual_v = self.config.faults.max_fit_residual_v;
        let residual = &report.residual;
        let worst_v = residual.forward_rms_v.max(residual.backward_rms_v);
        if worst_v.is_nan() || worst_v > max_residual_v {
            return Err(Stop::Fault(format!(
                "the fit failed its quality gate: RMS residual {:.3} V forward, {:.3} V backward (order {}), at most {max_residual_v} V allowed by faults.max_fit_residual_v; the prescan was too noisy or did not track",
                residual.forward_rms_v, residual.backward_rms_v, residual.order
            )));
        }
        report.fit.check(line, min_v, max_v).map_err(|e| {
            Stop::Failed(format!("the fitted drive leaves the amplifier's range ({e}); reduce range_um or move offset_um"))
        })?;
        Ok(report)
    }

    /// The learning iterations: each runs the fit open-loop with the sensor on,
    /// checks the scanner followed it, and corrects the fit by the measured error.
    fn refine_fit(&mut self, line: &ScanLine, mut fit: Fit) -> Result<Fit, Stop> {
        let (min_v, max_v) = (self.info.drive_min_v, self.info.drive_max_v);
        let refine_settings = self.settings.refine();
        let reference = line.reference_line();
        let of = refine_settings.iterations as u32;
        for i in 0..refine_settings.iterations {
            self.set_phase(Phase::Refine {
                iteration: i as u32 + 1,
                of,
            });
            let mut seq = LearningSequence::new(
                &fit,
                line,
                refine_settings.cycles,
                refine_settings.settle_cycles,
            )
            .map_err(|e| Stop::Failed(e.to_string()))?;
            let mut k = 0usize;
            // From the second line on: the first settles from the last drive.
            let mut cut_before = self.io.slew_limited_samples;
            while let Some(v) = { seq.step(self.reading("during refinement")?) } {
                if k == line.samples() {
                    cut_before = self.io.slew_limited_samples;
                }
                self.sample(v, reference[k % reference.len()], self.io.y_um)?;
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
        Ok(fit)
    }
}
