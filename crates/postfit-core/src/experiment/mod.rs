//! The methods of the paper run on the simulated scanner, measured against the truth.
//!
//! A [`Rig`] is the simulated scanner with the sensor reading a controller would see
//! at the start of the next sample. On it, [`Scenario`] runs each method of the
//! comparison (BENCHMARKS.md) the same way: settle into the periodic state for
//! `lead_in_cycles` lines, then record `measure_cycles` lines of true position and
//! measure them ([`TruthMetrics`]).
//!
//! - `open_loop`: a linear triangle drive, calibrated as a commercial AFM's linear
//!   scale is (gain and offset fitted to the true motion, iterated), sensor off;
//! - `pid_low`, `pid_high`: the PID tracks the triangle with the sensor on;
//! - `postfit_order{k}`: prescan with the high-gain PID, fit of order k, open-loop
//!   imaging with the sensor off; `_continuous`: value-continuous at the turnarounds;
//! - `postfit_refined`: order 5, continuous, then `refine.iterations` learning steps.
//!
//! Everything is deterministic from the scenario's seed: every method of one line
//! rate starts from the same scanner, and the postfit variants share one prescan.

use serde::{Deserialize, Serialize};

use crate::control::{PidGains, ScanLine};
use crate::physics::{ParamError, ScannerModel, ScannerParams};
use crate::postfit::{
    AveragedCycle, Fit, FitBasis, FitError, FitOptions, FitReport, LearningSequence,
    OpenLoopSequence, OrderChoice, PrescanError, PrescanSequence, PrescanSettings, RefineSettings,
    TruthMetrics, refine,
};

/// Something that stops a scenario.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExperimentError {
    /// A simulator parameter is invalid.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The line rate cannot be served.
    #[error(transparent)]
    Line(#[from] crate::control::LineError),
    /// The prescan failed.
    #[error(transparent)]
    Prescan(#[from] PrescanError),
    /// The fit failed or leaves the drive limits.
    #[error(transparent)]
    Fit(#[from] FitError),
}

/// The simulated scanner with the controller's view of it.
#[derive(Debug, Clone)]
pub struct Rig {
    /// The simulated scanner.
    pub model: ScannerModel,
    /// The sensor's reading at the start of the next sample (NaN with the sensor off), µm.
    reading_um: f64,
    /// The drive of the last sample, V.
    last_drive_v: f64,
}

/// What a run recorded, sample by sample.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    /// Drive command, V.
    pub drive_v: Vec<f64>,
    /// True position at the start of the sample, µm.
    pub true_um: Vec<f64>,
    /// Sensor reading at the start of the sample, µm (NaN with the sensor off).
    pub sensor_um: Vec<f64>,
}

impl Rig {
    /// A fresh scanner at rest, sensor on.
    ///
    /// # Errors
    /// An invalid parameter.
    pub fn new(params: &ScannerParams, seed: u64) -> Result<Self, ParamError> {
        let model = ScannerModel::new(params, seed)?;
        let reading_um = model.true_um();
        Ok(Self {
            model,
            reading_um,
            last_drive_v: 0.0,
        })
    }

    /// Applies `drive_v` for one sample, recording into `trace` when given.
    ///
    /// The trace pairs the drive of sample `k` with the true position and reading at
    /// the *start* of that sample, the instant `t_k` at which the reference is `ref(k)`
    /// and the controller read the sensor.
    #[inline(always)]
    pub fn step(&mut self, drive_v: f64, trace: Option<&mut Trace>) {
        if let Some(t) = trace {
            t.drive_v.push(drive_v);
            t.true_um.push(self.model.true_um());
            t.sensor_um.push(self.reading_um);
        }
        let out = self.model.step(drive_v);
        self.reading_um = out.sensor_um.unwrap_or(f64::NAN);
        self.last_drive_v = drive_v;
    }

    /// Switches the sensor.
    pub fn set_sensor(&mut self, on: bool) {
        self.model.set_sensor(on);
        self.reading_um = if on { self.model.true_um() } else { f64::NAN };
    }

    /// The sensor's reading at the start of the next sample, µm.
    pub fn reading_um(&self) -> f64 {
        self.reading_um
    }

    /// Runs the PID on `line` for `cycles` lines, sensor on; records when asked.
    pub fn closed_loop(
        &mut self,
        line: &ScanLine,
        gains: PidGains,
        cycles: usize,
        trace: Option<&mut Trace>,
    ) {
        let settings = PrescanSettings {
            cycles: cycles.max(1),
            discard_cycles: 0,
        };
        // With nothing dropped the recording cannot be refused; its average is unused.
        let _ = self.run_prescan(line, gains, settings, trace);
    }

    /// Runs a prescan and returns the averaged controller output.
    ///
    /// # Errors
    /// A prescan that keeps no cycle, or a non-finite reading.
    pub fn prescan(
        &mut self,
        line: &ScanLine,
        gains: PidGains,
        settings: PrescanSettings,
    ) -> Result<AveragedCycle, PrescanError> {
        self.run_prescan(line, gains, settings, None)
    }

    /// The closed loop of a prescan, from where the scanner is, recording when asked.
    fn run_prescan(
        &mut self,
        line: &ScanLine,
        gains: PidGains,
        settings: PrescanSettings,
        mut trace: Option<&mut Trace>,
    ) -> Result<AveragedCycle, PrescanError> {
        self.set_sensor(true);
        let limits = self.model.drive_limits_v();
        let mut seq = PrescanSequence::new(
            line,
            gains,
            settings,
            limits,
            self.last_drive_v,
            self.reading_um,
        )?;
        while let Some(v) = seq.step(self.reading_um) {
            self.step(v, trace.as_deref_mut());
        }
        seq.finish()
    }

    /// Plays a drive table open-loop for `cycles` lines with the sensor as it is.
    pub fn play(&mut self, mut drive: OpenLoopSequence, mut trace: Option<&mut Trace>) {
        while let Some(v) = drive.next_drive() {
            self.step(v, trace.as_deref_mut());
        }
    }

    /// One learning iteration (sensor on) and the refined fit.
    ///
    /// # Errors
    /// Settings that keep no cycle, or a correction that cannot be fitted.
    pub fn learn(
        &mut self,
        basis: &FitBasis,
        fit: &Fit,
        line: &ScanLine,
        settings: &RefineSettings,
    ) -> Result<Fit, ExperimentError> {
        self.set_sensor(true);
        let mut seq = LearningSequence::new(fit, line, settings.cycles, settings.settle_cycles)?;
        while let Some(v) = seq.step(self.reading_um) {
            self.step(v, None);
        }
        Ok(refine(
            basis,
            fit,
            &seq.finish()?,
            line.range_um(),
            settings.learning_gain,
        )?)
    }
}

/// A method of the comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// Calibrated linear triangle drive, open loop.
    OpenLoop,
    /// The low-gain PID, closed loop.
    PidLow,
    /// The high-gain PID, closed loop.
    PidHigh,
    /// Prescan + fit (+ refinement), open loop.
    Postfit {
        /// Polynomial order.
        order: usize,
        /// Value continuity at the turnarounds.
        continuous: bool,
        /// Learning iterations after the fit.
        refinements: usize,
    },
}

impl Method {
    /// The method's name in the comparison's rows.
    pub fn name(&self) -> String {
        match *self {
            Method::OpenLoop => "open_loop".into(),
            Method::PidLow => "pid_low".into(),
            Method::PidHigh => "pid_high".into(),
            Method::Postfit { refinements, .. } if refinements > 0 => "postfit_refined".into(),
            Method::Postfit {
                order,
                continuous: true,
                ..
            } => format!("postfit_order{order}_continuous"),
            Method::Postfit { order, .. } => format!("postfit_order{order}"),
        }
    }

    /// The methods of the comparison, in its order.
    pub fn all(refinements: usize) -> Vec<Method> {
        let mut m = vec![Method::OpenLoop, Method::PidLow, Method::PidHigh];
        m.extend((2..=5).map(|order| Method::Postfit {
            order,
            continuous: false,
            refinements: 0,
        }));
        m.push(Method::Postfit {
            order: 4,
            continuous: true,
            refinements: 0,
        });
        // Refinement measures position itself, so it can use the fifth order that
        // the prescan fit alone gains little from (BENCHMARKS.md: refinement sweep).
        m.push(Method::Postfit {
            order: 5,
            continuous: true,
            refinements,
        });
        m
    }
}

/// The result of one method.
#[derive(Debug, Clone)]
pub struct MethodResult {
    /// Which method.
    pub method: Method,
    /// Truth metrics of the measured lines.
    pub metrics: TruthMetrics,
    /// The measured lines, sample by sample.
    pub trace: Trace,
    /// The fit used, for postfit methods.
    pub fit: Option<FitReport>,
    /// The averaged controller output it was fitted to, for postfit methods.
    pub prescan: Option<AveragedCycle>,
}

/// A comparison scenario: the simulator, the scan, and how runs are measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Scenario {
    /// The simulated scanner.
    pub scanner: ScannerParams,
    /// Seed of every noise source.
    pub seed: u64,
    /// Scan lines per second.
    pub line_rate_hz: f64,
    /// Scan length, µm.
    pub range_um: f64,
    /// Scan centre, µm.
    pub offset_um: f64,
    /// The high-gain PID of the prescan.
    pub prescan_gains: PidGains,
    /// How the prescan is recorded.
    pub prescan: PrescanSettings,
    /// How the postfit_refined method refines.
    pub refine: RefineSettings,
    /// Lines run before measuring, so that the hysteresis is periodic.
    pub lead_in_cycles: usize,
    /// Lines measured.
    pub measure_cycles: usize,
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            scanner: ScannerParams::default(),
            seed: 1,
            line_rate_hz: 4.0,
            range_um: 18.0,
            offset_um: 14.1,
            prescan_gains: PidGains::HIGH,
            // The paper's comparison as it was measured (BENCHMARKS.md): a prescan of
            // 5 lines and K = 2 learning iterations of 3 lines, not the daemon's
            // adaptive refinement.
            prescan: PrescanSettings::default(),
            refine: RefineSettings {
                iterations: 2,
                cycles: 3,
                ..RefineSettings::default()
            },
            lead_in_cycles: 2,
            measure_cycles: 4,
        }
    }
}

/// Truth metrics before and after drift (the drift rows of BENCHMARKS.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftResult {
    /// A fresh fit used at once, t ≈ 0.
    pub fresh_0min: TruthMetrics,
    /// The t = 0 fit used `minutes` later.
    pub stale: TruthMetrics,
    /// A fresh prescan + fit at `minutes`.
    pub fresh_later: TruthMetrics,
    /// Minutes between the two.
    pub minutes: f64,
}

impl Scenario {
    /// The scan line of the scenario.
    ///
    /// # Errors
    /// A line rate the sample rate cannot serve.
    pub fn line(&self) -> Result<ScanLine, ExperimentError> {
        Ok(ScanLine::new(
            self.scanner.sample_rate_hz,
            self.line_rate_hz,
            self.offset_um,
            self.range_um,
        )?)
    }

    /// One resonance period in samples (the ringing window).
    fn ringing_window(&self) -> usize {
        (self.scanner.sample_rate_hz / self.scanner.plant.resonance_hz).round() as usize
    }

    /// A fresh rig.
    ///
    /// # Errors
    /// An invalid parameter.
    pub fn rig(&self) -> Result<Rig, ExperimentError> {
        Ok(Rig::new(&self.scanner, self.seed)?)
    }

    fn measure(&self, line: &ScanLine, trace: &Trace) -> TruthMetrics {
        TruthMetrics::measure(line, &trace.true_um, self.ringing_window())
    }

    /// Plays `fit` open-loop, sensor off: lead-in, then the measured lines.
    ///
    /// # Errors
    /// A fit whose drive leaves the limits.
    pub fn image_with(
        &self,
        rig: &mut Rig,
        fit: &Fit,
        line: &ScanLine,
    ) -> Result<(TruthMetrics, Trace), ExperimentError> {
        let (min_v, max_v) = rig.model.drive_limits_v();
        fit.check(line, min_v, max_v)?;
        rig.set_sensor(false);
        rig.play(OpenLoopSequence::new(fit, line, self.lead_in_cycles), None);
        let mut trace = Trace::default();
        rig.play(
            OpenLoopSequence::new(fit, line, self.measure_cycles),
            Some(&mut trace),
        );
        Ok((self.measure(line, &trace), trace))
    }

    /// Runs every method in `methods` at this scenario's line rate.
    ///
    /// # Errors
    /// The first method that fails.
    pub fn run(&self, methods: &[Method]) -> Result<Vec<MethodResult>, ExperimentError> {
        let line = self.line()?;
        let basis = FitBasis::for_line(&line);
        // The postfit methods share one prescan on one scanner.
        let mut prescanned: Option<(Rig, AveragedCycle)> = None;
        let mut out = Vec::new();
        for &method in methods {
            let result = match method {
                Method::OpenLoop => self.open_loop(&line)?,
                Method::PidLow | Method::PidHigh => {
                    let gains = if method == Method::PidLow {
                        PidGains::LOW
                    } else {
                        self.prescan_gains
                    };
                    let mut rig = self.rig()?;
                    rig.closed_loop(&line, gains, self.lead_in_cycles, None);
                    let mut trace = Trace::default();
                    rig.closed_loop(&line, gains, self.measure_cycles, Some(&mut trace));
                    MethodResult {
                        method,
                        metrics: self.measure(&line, &trace),
                        trace,
                        fit: None,
                        prescan: None,
                    }
                }
                Method::Postfit {
                    order,
                    continuous,
                    refinements,
                } => {
                    if prescanned.is_none() {
                        let mut rig = self.rig()?;
                        let average = rig.prescan(&line, self.prescan_gains, self.prescan)?;
                        prescanned = Some((rig, average));
                    }
                    let (rig, average) = prescanned.as_ref().expect("just set");
                    let mut rig = rig.clone();
                    let options = FitOptions {
                        order: OrderChoice::Fixed(order),
                        continuous,
                        ..FitOptions::default()
                    };
                    let report = basis.fit(average, &options)?;
                    let mut fit = report.fit.clone();
                    for _ in 0..refinements {
                        fit = rig.learn(&basis, &fit, &line, &self.refine)?;
                    }
                    let (metrics, trace) = self.image_with(&mut rig, &fit, &line)?;
                    MethodResult {
                        method,
                        metrics,
                        trace,
                        fit: Some(FitReport { fit, ..report }),
                        prescan: Some(average.clone()),
                    }
                }
            };
            out.push(result);
        }
        Ok(out)
    }

    /// The calibrated linear drive: `v = a + b·ref`, with `(a, b)` refined until the
    /// least-squares line through the true motion is the reference.
    fn open_loop(&self, line: &ScanLine) -> Result<MethodResult, ExperimentError> {
        let mut rig = self.rig()?;
        rig.set_sensor(false);
        let reference = line.reference_line();
        let (min_v, max_v) = rig.model.drive_limits_v();
        let (mut a, mut b) = (0.0, 1.0 / self.scanner.plant.d_um_per_v);
        let table = |a: f64, b: f64| -> Vec<f64> {
            reference
                .iter()
                .map(|r| (a + b * r).clamp(min_v, max_v))
                .collect()
        };
        for _ in 0..5 {
            let drive = table(a, b);
            rig.play(
                OpenLoopSequence::from_table(drive.clone(), self.lead_in_cycles),
                None,
            );
            let mut trace = Trace::default();
            rig.play(OpenLoopSequence::from_table(drive, 2), Some(&mut trace));
            // Least-squares line x = p + q·v through the motion.
            let n = trace.drive_v.len() as f64;
            let mv = trace.drive_v.iter().sum::<f64>() / n;
            let mx = trace.true_um.iter().sum::<f64>() / n;
            let (mut sxv, mut svv) = (0.0, 0.0);
            for (v, x) in trace.drive_v.iter().zip(&trace.true_um) {
                sxv += (v - mv) * (x - mx);
                svv += (v - mv) * (v - mv);
            }
            let q = sxv / svv;
            let p = mx - q * mv;
            (a, b) = (-p / q, 1.0 / q);
        }
        let drive = table(a, b);
        rig.play(
            OpenLoopSequence::from_table(drive.clone(), self.lead_in_cycles),
            None,
        );
        let mut trace = Trace::default();
        rig.play(
            OpenLoopSequence::from_table(drive, self.measure_cycles),
            Some(&mut trace),
        );
        Ok(MethodResult {
            method: Method::OpenLoop,
            metrics: self.measure(line, &trace),
            trace,
            fit: None,
            prescan: None,
        })
    }

    /// Truth metrics of a continuous fit of `order` after 0, 1, …, `max_k` learning
    /// iterations (one prescan; each K imaged from a copy of the scanner).
    ///
    /// # Errors
    /// A prescan, fit or refinement that fails.
    pub fn refinement_sweep(
        &self,
        order: usize,
        max_k: usize,
    ) -> Result<Vec<TruthMetrics>, ExperimentError> {
        let line = self.line()?;
        let basis = FitBasis::for_line(&line);
        let mut rig = self.rig()?;
        let average = rig.prescan(&line, self.prescan_gains, self.prescan)?;
        let options = FitOptions {
            order: OrderChoice::Fixed(order),
            continuous: true,
            ..FitOptions::default()
        };
        let mut fit = basis.fit(&average, &options)?.fit;
        let mut out = Vec::new();
        for k in 0..=max_k {
            let (metrics, _) = self.image_with(&mut rig.clone(), &fit, &line)?;
            out.push(metrics);
            if k < max_k {
                fit = rig.learn(&basis, &fit, &line, &self.refine)?;
            }
        }
        Ok(out)
    }

    /// A fit made at t ≈ 0, used `minutes` later, against a fresh prescan then
    /// (order 4, as the paper).
    ///
    /// # Errors
    /// A prescan or fit that fails.
    pub fn drift(&self, minutes: f64) -> Result<DriftResult, ExperimentError> {
        let line = self.line()?;
        let basis = FitBasis::for_line(&line);
        let options = FitOptions::default();
        let mut rig = self.rig()?;
        let first = basis
            .fit(
                &rig.prescan(&line, self.prescan_gains, self.prescan)?,
                &options,
            )?
            .fit;
        let (fresh_0min, _) = self.image_with(&mut rig, &first, &line)?;
        rig.model.idle(minutes * 60.0 - rig.model.time_s());
        let (stale, _) = self.image_with(&mut rig, &first, &line)?;
        let later = basis
            .fit(
                &rig.prescan(&line, self.prescan_gains, self.prescan)?,
                &options,
            )?
            .fit;
        let (fresh_later, _) = self.image_with(&mut rig, &later, &line)?;
        Ok(DriftResult {
            fresh_0min,
            stale,
            fresh_later,
            minutes,
        })
    }
}

/// The paper's Fig. 3 experiment: a series of triangles of decaying amplitude (open
/// loop, sensor on), from rest. Peaks fall from `peak_v` in `cycles` equal steps, each
/// triangle lasting `period_s`; the trace holds every sample.
///
/// # Errors
/// An invalid parameter.
pub fn decaying_triangles(
    params: &ScannerParams,
    seed: u64,
    peak_v: f64,
    cycles: usize,
    period_s: f64,
) -> Result<Trace, ParamError> {
    let mut rig = Rig::new(params, seed)?;
    let per = (period_s * params.sample_rate_hz).round().max(2.0) as usize;
    let (min_v, _) = rig.model.drive_limits_v();
    let mut trace = Trace::default();
    for c in 0..cycles {
        let peak = min_v + (peak_v - min_v) * (1.0 - c as f64 / cycles as f64);
        let table: Vec<f64> = (0..per)
            .map(|j| {
                let p = j as f64 / per as f64;
                min_v + (peak - min_v) * if p < 0.5 { 2.0 * p } else { 2.0 - 2.0 * p }
            })
            .collect();
        rig.play(OpenLoopSequence::from_table(table, 1), Some(&mut trace));
    }
    Ok(trace)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn short() -> Scenario {
        // 50 lines/s keeps the runs short; the physics is the default.
        Scenario {
            line_rate_hz: 50.0,
            lead_in_cycles: 1,
            measure_cycles: 3,
            ..Scenario::default()
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_comparison() {
        let methods = [
            Method::PidHigh,
            Method::Postfit {
                order: 4,
                continuous: true,
                refinements: 1,
            },
        ];
        let a = short().run(&methods).unwrap();
        let b = short().run(&methods).unwrap();
        // Bit for bit (the sensor column is NaN while it is off, and NaN ≠ NaN).
        let bits = |t: &Trace| -> Vec<u64> {
            t.drive_v
                .iter()
                .chain(&t.true_um)
                .chain(&t.sensor_um)
                .map(|v| v.to_bits())
                .collect()
        };
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.metrics, y.metrics);
            assert!(
                bits(&x.trace) == bits(&y.trace),
                "{} differs between runs",
                x.method.name()
            );
        }
        let c = Scenario { seed: 2, ..short() }.run(&methods).unwrap();
        assert!(
            bits(&a[0].trace) != bits(&c[0].trace),
            "another seed, another noise"
        );
    }

    #[test]
    fn postfit_methods_share_one_prescan_and_use_the_order_asked_for() {
        let methods = [
            Method::Postfit {
                order: 2,
                continuous: false,
                refinements: 0,
            },
            Method::Postfit {
                order: 5,
                continuous: true,
                refinements: 0,
            },
        ];
        let r = short().run(&methods).unwrap();
        assert_eq!(r[0].prescan, r[1].prescan);
        assert_eq!(r[0].fit.as_ref().unwrap().order, 2);
        let fit = &r[1].fit.as_ref().unwrap().fit;
        assert_eq!(fit.order(), 5);
        assert!((fit.forward.eval(1.0) - fit.backward.eval(-1.0)).abs() < 1e-9);
    }

    #[test]
    fn open_loop_calibration_centres_the_motion_on_the_reference() {
        let r = short().run(&[Method::OpenLoop]).unwrap();
        let line = short().line().unwrap();
        // The calibrated line through the motion is the reference: the mean error is
        // small next to the hysteresis error itself.
        let reference = line.reference_line();
        let mean_error: f64 = r[0]
            .trace
            .true_um
            .iter()
            .enumerate()
            .map(|(k, x)| x - reference[k % line.samples()])
            .sum::<f64>()
            / r[0].trace.true_um.len() as f64;
        assert!(
            mean_error.abs() < 0.05 * r[0].metrics.rms_error_um,
            "mean {mean_error} µm"
        );
    }
}
