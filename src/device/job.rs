//! What the jobs share: the fault gates (tracking, slew cuts, steep fits), the fit
//! override of SetFit, putting a fit in force, the refit policy, and storing a frame.
//! The jobs themselves are in `prescan.rs` and `frame.rs`.

use super::scheme::refit_needed;
use super::thread::{Device, Stop};
use super::{DeviceError, EventKind, FitRecord, FitSource, FrameMeta};
use crate::acquisition::truth::{TRUTH_EXTRA, TRUTH_X_RETRACE, TRUTH_X_TRACE, truth_document};
use crate::acquisition::{BuildFrame, ChannelImage, FrameContent};
use crate::records::TruthJson;
use postfit_core::control::{Half, ScanLine};
use postfit_core::postfit::{Fit, OrderResidual, Polynomial};
use postfit_core::postfit::{FitError, TrackingReport};
use std::time::SystemTime;

impl Device {
    /// A fault when the scanner's own tracking error (cycle-averaged and smoothed, so
    /// that the sensor's noise is left out: [`TrackingReport`]) is not a number or
    /// above what is allowed: `faults.max_tracking_error_pct` of the range, or
    /// [`K_FLOOR`](postfit_core::postfit::tracking::K_FLOOR) noise floors where the
    /// sensor's noise leaves more than that (a small range). A working loop tracks
    /// to ≈ 0.3 %; a saturated sensor, a stuck drive or a range beyond the stroke
    /// show tens of percent. `factor` widens the gate (a refinement's passes, judged
    /// by where the refinement ends).
    pub(super) fn check_tracking(
        &self,
        report: &TrackingReport,
        line: &ScanLine,
        what: &str,
        factor: f64,
    ) -> Result<(), Stop> {
        let max_pct = factor * self.config().faults.max_tracking_error_pct;
        let range = line.range_um();
        let rms_um = report.averaged_rms_um;
        if rms_um.is_nan() || !report.tracked(range, max_pct) {
            let pct = 100.0 * rms_um / range;
            let allowed_um = report.allowed_um(range, max_pct);
            let by_noise = if allowed_um > max_pct / 100.0 * range {
                format!(
                    ", or {:.1} % left by the sensor's noise (σ ≈ {:.0} nm, {:.1} nm after averaging)",
                    100.0 * allowed_um / range,
                    1e3 * report.sensor_noise_um,
                    1e3 * report.noise_floor_um
                )
            } else {
                String::new()
            };
            let times = if factor == 1.0 {
                String::new()
            } else {
                format!("{factor} × ")
            };
            return Err(Stop::Fault(format!(
                "{what}: RMS tracking error {rms_um:.3} µm ({pct:.1} % of the range, at most {max_pct} % allowed by {times}faults.max_tracking_error_pct{by_noise}); the sensor may be saturated, the drive stuck, or the range beyond the scanner's stroke"
            )));
        }
        Ok(())
    }

    /// Puts `record` in force, persists it, tells everyone.
    pub(super) fn install_fit(&mut self, record: FitRecord) {
        match serde_json::to_value(&record) {
            Ok(value) => self.writer().save_fit(value),
            Err(e) => tracing::error!(error = %e, "could not serialise the fit"),
        }
        self.set_fit_record(record);
        self.publish(EventKind::FitUpdated, None);
    }

    /// The fit override of SetFit.
    pub(super) fn set_fit(
        &mut self,
        forward: Vec<f64>,
        backward: Vec<f64>,
        lock: bool,
    ) -> Result<FitRecord, DeviceError> {
        let line = self.settings().validate(self.limits())?;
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
        fit.check(&line, self.info().drive_min_v, self.info().drive_max_v)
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
        self.check_slew(&fit.drive_line(&line), &line)?;
        let order = fit.order();
        let record = FitRecord {
            fit,
            source: FitSource::Override,
            created_at: SystemTime::now(),
            created_device_s: self.io().time_s(),
            prescan_id: None,
            settings: self.settings().clone(),
            residual: OrderResidual {
                order,
                forward_rms_v: 0.0,
                backward_rms_v: 0.0,
            },
            locked: lock,
            refinements: 0,
            restored: false,
            correction: None,
            refinement: None,
        };
        self.install_fit(record.clone());
        Ok(record)
    }

    /// A fault when the slew limit cut more than 0.1 % of the `samples` recorded since
    /// `cut_before`: the recorded drive would not be the one applied, so no fit may be
    /// made from it.
    pub(super) fn check_uncut(
        &self,
        cut_before: u64,
        samples: usize,
        what: &str,
    ) -> Result<(), Stop> {
        let cut = self.io().slew_limited_samples - cut_before;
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
                self.config().max_slew_v_per_s
            )));
        }
        Ok(())
    }

    /// Refuses an override whose drive would change faster than the amplifier's slew
    /// limit anywhere on the line (within a half, or in the jump at a turnaround):
    /// the device would cut such steps, so the scan would not be the one asked for.
    pub(super) fn check_slew(&self, table: &[f64], line: &ScanLine) -> Result<(), DeviceError> {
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
                step * self.info().sample_rate_hz,
                self.config().max_slew_v_per_s
            )));
        }
        Ok(())
    }

    /// Whether a frame must first refit, by policy and lock.
    pub(super) fn needs_refit(&self) -> bool {
        refit_needed(self.fit(), self.settings(), self.io().time_s())
    }

    /// Hands the frame to the writer and holds the scanner until it is durable (see
    /// [`Device::hold_until_durable`]); the files are built on the writer thread.
    /// `Ok(None)`: saved. `Ok(Some(stop))`: saved, but the scanner failed while its
    /// drive was held, and the job is to end with `stop` (whose message says the
    /// frame was saved). `Err`: not saved (with the scanner's error, if it failed
    /// too, as the job's end).
    pub(super) fn save_frame(
        &mut self,
        meta: FrameMeta,
        trace: Vec<f64>,
        retrace: Vec<f64>,
        truth: Option<(Vec<f64>, Vec<f64>)>,
    ) -> Result<Option<Stop>, Stop> {
        let id = meta.id.clone();
        let build: BuildFrame = Box::new(move |meta: &FrameMeta| {
            let to_m = |v: Vec<f64>| v.into_iter().map(|h| h * 1e-6).collect::<Vec<f64>>();
            let s = &meta.settings;
            let mode = s.drive_mode.name();
            let mut extra = vec![
                ("FrameId".to_string(), meta.id.clone()),
                (
                    "LineRateHz".to_string(),
                    meta.served_line_rate_hz.to_string(),
                ),
                ("DriveMode".to_string(), mode.to_string()),
            ];
            if let Some(fit) = &meta.fit {
                extra.push(("FitOrder".to_string(), fit.fit.order().to_string()));
            }
            let channels = vec![
                gsf_channel(
                    s,
                    "trace",
                    &format!("Topography (trace, {mode})"),
                    &extra,
                    to_m(trace),
                ),
                gsf_channel(
                    s,
                    "retrace",
                    &format!("Topography (retrace, {mode})"),
                    &extra,
                    to_m(retrace),
                ),
            ];
            let mut channels = channels;
            let mut extra_json = Vec::new();
            if let Some((tx, rx)) = truth {
                for (name, title, x_um) in [
                    (TRUTH_X_TRACE, "True x position (trace, simulator)", tx),
                    (TRUTH_X_RETRACE, "True x position (retrace, simulator)", rx),
                ] {
                    channels.push(gsf_channel(s, name, title, &extra, to_m(x_um)));
                }
                let metrics = serde_json::to_value(meta.truth.as_ref().map(TruthJson::from))
                    .map_err(|e| format!("truth metrics: {e}"))?;
                extra_json.push((TRUTH_EXTRA.to_string(), truth_document(&meta.id, &metrics)));
            }
            Ok(FrameContent {
                channels,
                extra_json,
            })
        });
        // The job's error is shown to every observer: the files it names are given
        // relative to the data directory (the log has the full paths).
        let data_dir = self.writer().store().data_dir().to_owned();
        let why = |e: crate::acquisition::SaveError| {
            tracing::warn!(frame = %id, error = %e, "the frame could not be saved");
            format!(
                "could not save frame {id}: {}",
                crate::acquisition::relative_to(&e.to_string(), &data_dir)
            )
        };
        let failed = |e| Stop::Failed(why(e));
        let pending = self.writer().save_frame(meta, build).map_err(failed)?;
        let (outcome, stopped) = self.hold_until_durable(&id, &pending);
        // A shutdown that stopped the held drive leaves the job done: its frame is
        // saved, and the daemon parks on its way out. A scanner error fails the job
        // (a fault, a park) whether or not the frame was saved, and says which.
        let stopped = stopped.filter(|s| !matches!(s, Stop::Shutdown));
        match (outcome, stopped) {
            (Ok(_), None) => Ok(None),
            (Ok(_), Some(Stop::Hardware(e))) => Ok(Some(Stop::Hardware(e.with_context(
                &format!("it failed after the frame's lines were taken, while {id} was being saved: {id} is saved"),
            )))),
            (Ok(_), Some(stop)) => Ok(Some(stop)),
            (Err(save), Some(Stop::Hardware(e))) => {
                Err(Stop::Hardware(e.with_context(&format!("and {}", why(save)))))
            }
            (Err(save), _) => Err(failed(save)),
        }
    }
}

/// One channel of a frame as a GSF image named `name`: XReal/YReal the scan range,
/// heights in metres. Row 0 is line 0, the smallest y, which Gwyddion shows at the top
/// (its y axis points down), so `YOffset`, the top-left corner's y, is the image's low
/// edge in y, `y_offset − range/2`; column 0 is the smallest x, so `XOffset` is
/// `offset − range/2`.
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
        y_offset_m: (s.y_offset_um - s.range_um / 2.0) * 1e-6,
        z_units: "m".to_owned(),
        title: title.to_owned(),
        extra: extra.to_vec(),
        data_m,
    }
}
