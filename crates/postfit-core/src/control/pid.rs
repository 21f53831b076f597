//! A discrete PID for the prescan, in the form used on hardware-timed loops.
//!
//! `drive = Kp·e + I + D`, with `e = reference − measurement`;
//! - the integral `I` accumulates `Ki·e·dt` (backward rectangle), and stops
//!   accumulating while the output is saturated in the direction `e` would push it
//!   (conditional integration, the anti-windup);
//! - the derivative acts on the measurement only (no kick when the reference turns
//!   around), through a first-order filter of time constant `Tf` (backward Euler):
//!   `D_k = Tf/(Tf+dt)·D_{k−1} − Kd/(Tf+dt)·(y_k − y_{k−1})`;
//! - the output is clamped to the drive limits;
//! - a measurement that is not a number (a sensor dropout) holds the last output and
//!   leaves the controller's state untouched.
//!
//! Units: error in µm, drive in V.

use serde::{Deserialize, Serialize};

/// PID gains and filter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PidGains {
    /// Proportional gain, V/µm.
    pub kp_v_per_um: f64,
    /// Integral gain, V/(µm·s).
    pub ki_v_per_um_s: f64,
    /// Derivative gain, V·s/µm (on the measurement).
    pub kd_v_s_per_um: f64,
    /// Time constant of the derivative's filter, s.
    pub derivative_filter_s: f64,
}

impl PidGains {
    /// The high-gain tuning (`[device.prescan_pid]` defaults), used for the prescan.
    pub const HIGH: Self = Self {
        kp_v_per_um: 0.05,
        ki_v_per_um_s: 5.0e4,
        kd_v_s_per_um: 3.5e-4,
        derivative_filter_s: 20e-6,
    };

    /// The low-gain tuning, for comparison (the paper's Fig. 4a).
    pub const LOW: Self = Self {
        kp_v_per_um: 0.05,
        ki_v_per_um_s: 2.0e3,
        kd_v_s_per_um: 0.0,
        derivative_filter_s: 20e-6,
    };
}

impl Default for PidGains {
    fn default() -> Self {
        Self::HIGH
    }
}

impl PidGains {
    /// The gentle prescan tuning of slow lines: a tenth of [`Self::HIGH`]'s integral
    /// gain and no derivative. Below about 3 lines/s the noise that the high-gain loop
    /// feeds from the sensor into the drive slews faster than the scan itself, and
    /// shakes the hysteresis thinner than the smooth fitted drive then meets
    /// (BENCHMARKS.md, "The prescan schedule"); the gentle loop tracks a slow line
    /// as well, with a tenth of the drive noise.
    pub const GENTLE: Self = Self {
        kp_v_per_um: 0.05,
        ki_v_per_um_s: 5.0e3,
        kd_v_s_per_um: 0.0,
        derivative_filter_s: 20e-6,
    };

    /// The moderate prescan tuning of lines from 3 to 7 lines/s: two fifths of
    /// [`Self::HIGH`]'s integral gain and four sevenths of its derivative. There the
    /// high-gain loop's drive noise shakes the hysteresis of a small scan (Bouc–Wen's
    /// loops do not close), and once the fitted drive takes over the scanner's offset
    /// walks on for several lines: a frame that carries its correction (one pass
    /// before the image) meets the walk in its image (at 1 µm and 4 lines/s, drift
    /// tracking off, 15 nm beyond the creep over the image's first six lines; with
    /// this tuning 2–5 nm). The moderate loop tracks such lines to within what the
    /// refinement takes out; from 7 lines/s on its lag costs more than the walk
    /// (BENCHMARKS.md, "The prescan schedule"). Its closed loop is further inside the
    /// unit circle than [`Self::HIGH`]'s (spectral radius 0.982 on the default
    /// scanner, against 0.984).
    pub const MODERATE: Self = Self {
        kp_v_per_um: 0.05,
        ki_v_per_um_s: 2.0e4,
        kd_v_s_per_um: 2.0e-4,
        derivative_filter_s: 20e-6,
    };
}

/// One point of a prescan PID schedule: the gains from a line rate up to the next
/// point's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchedulePoint {
    /// The lowest line rate these gains serve, lines/s.
    pub from_line_rate_hz: f64,
    /// Proportional gain, V/µm.
    pub kp_v_per_um: f64,
    /// Integral gain, V/(µm·s).
    pub ki_v_per_um_s: f64,
    /// Derivative gain, V·s/µm (on the measurement).
    pub kd_v_s_per_um: f64,
    /// Time constant of the derivative's filter, s.
    pub derivative_filter_s: f64,
}

impl SchedulePoint {
    /// The point's gains from `from_line_rate_hz` on.
    pub const fn new(from_line_rate_hz: f64, g: PidGains) -> Self {
        Self {
            from_line_rate_hz,
            kp_v_per_um: g.kp_v_per_um,
            ki_v_per_um_s: g.ki_v_per_um_s,
            kd_v_s_per_um: g.kd_v_s_per_um,
            derivative_filter_s: g.derivative_filter_s,
        }
    }

    /// Its gains.
    pub fn gains(&self) -> PidGains {
        PidGains {
            kp_v_per_um: self.kp_v_per_um,
            ki_v_per_um_s: self.ki_v_per_um_s,
            kd_v_s_per_um: self.kd_v_s_per_um,
            derivative_filter_s: self.derivative_filter_s,
        }
    }
}

/// The default schedule: [`PidGains::GENTLE`] below 3 lines/s,
/// [`PidGains::MODERATE`] from 3 lines/s, [`PidGains::HIGH`] from 7 lines/s on
/// (measured: BENCHMARKS.md, "The prescan schedule").
pub const DEFAULT_SCHEDULE: [SchedulePoint; 3] = [
    SchedulePoint::new(0.0, PidGains::GENTLE),
    SchedulePoint::new(3.0, PidGains::MODERATE),
    SchedulePoint::new(7.0, PidGains::HIGH),
];

/// The prescan's PID gains as a function of the line rate: the points of a schedule,
/// or one set of gains at every rate when the operator gives them explicitly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PidSchedule {
    /// The points, by rising `from_line_rate_hz`, the first from 0.
    pub points: Vec<SchedulePoint>,
    /// Explicit gains that override the points at every line rate.
    pub fixed: Option<PidGains>,
}

impl Default for PidSchedule {
    fn default() -> Self {
        Self {
            points: DEFAULT_SCHEDULE.to_vec(),
            fixed: None,
        }
    }
}

impl PidSchedule {
    /// One set of gains at every line rate.
    pub fn fixed(gains: PidGains) -> Self {
        Self {
            points: DEFAULT_SCHEDULE.to_vec(),
            fixed: Some(gains),
        }
    }

    /// The gains for lines of `line_rate_hz`: the override, or the last point whose
    /// `from_line_rate_hz` is at most the rate (the first point below every point).
    pub fn gains(&self, line_rate_hz: f64) -> PidGains {
        if let Some(g) = self.fixed {
            return g;
        }
        self.points
            .iter()
            .rev()
            .find(|p| p.from_line_rate_hz <= line_rate_hz)
            .or(self.points.first())
            .map_or(PidGains::HIGH, SchedulePoint::gains)
    }

    /// Every set of gains the schedule can give (each must close a stable loop).
    pub fn all(&self) -> Vec<PidGains> {
        match self.fixed {
            Some(g) => vec![g],
            None => self.points.iter().map(SchedulePoint::gains).collect(),
        }
    }

    /// Checks the points' order: at least one, the first from 0 lines/s, rising.
    ///
    /// # Errors
    /// A description of the first offence, naming the point (0-based).
    pub fn check_points(&self) -> Result<(), String> {
        let Some(first) = self.points.first() else {
            return Err(
                "the schedule has no point; give at least one, from_line_rate_hz = 0".into(),
            );
        };
        if first.from_line_rate_hz != 0.0 {
            return Err(format!(
                "[0].from_line_rate_hz = {}: the first point must start at 0 lines/s",
                first.from_line_rate_hz
            ));
        }
        for (i, w) in self.points.windows(2).enumerate() {
            if !(w[1].from_line_rate_hz.is_finite()
                && w[1].from_line_rate_hz > w[0].from_line_rate_hz)
            {
                return Err(format!(
                    "[{}].from_line_rate_hz = {}: the points must rise in from_line_rate_hz",
                    i + 1,
                    w[1].from_line_rate_hz
                ));
            }
        }
        Ok(())
    }
}

/// A PID controller in operation.
#[derive(Debug, Clone)]
pub struct Pid {
    /// The gains.
    gains: PidGains,
    /// Lower output limit, V.
    min_v: f64,
    /// Upper output limit, V.
    max_v: f64,
    /// The last output, V: held when a measurement is not a number.
    last_output_v: f64,
    /// Integral term, V.
    integral_v: f64,
    /// Filtered derivative term, V.
    derivative_v: f64,
    /// `Tf/(Tf+dt)`: the derivative filter's memory per sample.
    derivative_decay: f64,
    /// `Kd/(Tf+dt)`, V/µm: the derivative's gain per measured step.
    derivative_gain: f64,
    /// `Ki·dt`, V/µm: what one sample of error adds to the integral.
    integral_gain: f64,
    /// The previous measurement, µm.
    last_measurement_um: f64,
}

impl Pid {
    /// A controller with output limits `[min_v, max_v]`, at rest.
    pub fn new(gains: PidGains, dt_s: f64, min_v: f64, max_v: f64) -> Self {
        let tf = gains.derivative_filter_s;
        Self {
            gains,
            min_v,
            max_v,
            integral_v: 0.0,
            derivative_v: 0.0,
            derivative_decay: tf / (tf + dt_s),
            derivative_gain: gains.kd_v_s_per_um / (tf + dt_s),
            integral_gain: gains.ki_v_per_um_s * dt_s,
            last_measurement_um: 0.0,
            last_output_v: min_v,
        }
    }

    /// Starts bumplessly: the output is `drive_v` while the error is zero, and the
    /// derivative sees no step from `measurement_um`.
    pub fn reset(&mut self, drive_v: f64, measurement_um: f64) {
        self.integral_v = drive_v.clamp(self.min_v, self.max_v);
        self.derivative_v = 0.0;
        self.last_measurement_um = measurement_um;
        self.last_output_v = self.integral_v;
    }

    /// One controller update: returns the drive for the coming sample, V.
    #[inline(always)]
    pub fn update(&mut self, reference_um: f64, measurement_um: f64) -> f64 {
        if !measurement_um.is_finite() {
            // A missing reading must not poison the integral: hold the output, and let
            // the caller (who sees the reading too) decide whether that is a fault.
            return self.last_output_v;
        }
        let e = reference_um - measurement_um;
        self.derivative_v = self.derivative_decay * self.derivative_v
            - self.derivative_gain * (measurement_um - self.last_measurement_um);
        self.last_measurement_um = measurement_um;
        let p_and_d = self.gains.kp_v_per_um * e + self.derivative_v;
        let candidate = self.integral_v + self.integral_gain * e;
        let unclamped = p_and_d + candidate;
        // Conditional integration: keep the new integral unless the output saturates
        // and the error pushes it further into saturation.
        let winding_up = (unclamped > self.max_v && e > 0.0) || (unclamped < self.min_v && e < 0.0);
        let out = if winding_up {
            (p_and_d + self.integral_v).clamp(self.min_v, self.max_v)
        } else {
            self.integral_v = candidate;
            unclamped.clamp(self.min_v, self.max_v)
        };
        self.last_output_v = out;
        out
    }

    /// The integral term, V (the controller's memory of the drive).
    pub fn integral_v(&self) -> f64 {
        self.integral_v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_schedule_picks_the_last_point_at_or_below_the_rate() {
        let s = PidSchedule::default();
        assert_eq!(s.gains(0.25), PidGains::GENTLE);
        assert_eq!(s.gains(2.99), PidGains::GENTLE);
        assert_eq!(s.gains(3.0), PidGains::MODERATE);
        assert_eq!(s.gains(6.99), PidGains::MODERATE);
        assert_eq!(s.gains(7.0), PidGains::HIGH);
        assert_eq!(s.gains(40.0), PidGains::HIGH);
        assert!(s.check_points().is_ok());
        // An override holds at every rate.
        let f = PidSchedule::fixed(PidGains::LOW);
        assert_eq!(f.gains(0.5), PidGains::LOW);
        assert_eq!(f.gains(10.0), PidGains::LOW);
        assert_eq!(f.all(), vec![PidGains::LOW]);
        // Points that do not start at 0 or do not rise are named.
        let mut bad = PidSchedule::default();
        bad.points[1].from_line_rate_hz = 0.0;
        assert!(bad.check_points().unwrap_err().starts_with("[1]."));
        bad.points.clear();
        assert!(bad.check_points().is_err());
    }
    use crate::physics::{Plant, PlantParams};

    #[test]
    fn high_gain_pid_closes_a_stable_loop_on_the_plant() {
        // Noise-free sensor (the plant's position itself): a step of the reference is
        // followed, settles, and stays settled.
        let dt = 1e-5;
        let p = PlantParams {
            amplifier_noise_v: 0.0,
            ..PlantParams::default()
        };
        let mut plant = Plant::new(&p, dt, 0).unwrap();
        let mut pid = Pid::new(PidGains::HIGH, dt, 0.0, 150.0);
        pid.reset(0.0, 0.0);
        let mut x = 0.0;
        let mut worst_late = 0.0f64;
        for k in 0..20_000 {
            let v = pid.update(10.0, x);
            x = plant.step(v);
            if k > 10_000 {
                worst_late = worst_late.max((x - 10.0).abs());
            }
        }
        // Integral action removes the steady error down to the DAC step (27 pm).
        assert!(worst_late < 1e-4, "error after settling: {worst_late} µm");
    }

    #[test]
    fn integral_does_not_wind_up_against_the_limit() {
        // No derivative: the release below must come from the integral alone.
        let gains = PidGains {
            kd_v_s_per_um: 0.0,
            ..PidGains::HIGH
        };
        let mut pid = Pid::new(gains, 1e-5, 0.0, 150.0);
        pid.reset(0.0, 0.0);
        // An unreachable reference for a long time...
        for _ in 0..100_000 {
            pid.update(1e3, 0.0);
        }
        assert!(pid.integral_v() <= 150.0 + 1e-9);
        // ...then a reachable one: the output leaves the limit at once. Had the
        // integral wound up over 1 s at Ki = 5e4, it would hold ~5e7 V and the output
        // would stay at the limit for seconds.
        let v = pid.update(0.0, 10.0);
        assert!(v < 150.0, "{v}");
    }

    #[test]
    fn a_missing_reading_holds_the_output_and_does_not_poison_the_state() {
        let mut pid = Pid::new(PidGains::HIGH, 1e-5, 0.0, 150.0);
        pid.reset(40.0, 5.0);
        let before = pid.update(5.5, 5.0);
        assert_eq!(pid.update(5.5, f64::NAN), before);
        assert_eq!(pid.update(5.5, f64::INFINITY), before);
        let after = pid.update(5.5, 5.0);
        assert!(
            after.is_finite() && after > before,
            "{after} after {before}"
        );
    }

    #[test]
    fn derivative_acts_on_the_measurement_only() {
        let g = PidGains {
            kp_v_per_um: 0.0,
            ki_v_per_um_s: 0.0,
            ..PidGains::HIGH
        };
        let mut pid = Pid::new(g, 1e-5, -1e3, 1e3);
        pid.reset(0.0, 0.0);
        assert_eq!(pid.update(5.0, 0.0), 0.0); // a reference step: no kick
        let v = pid.update(5.0, 1.0); // a measurement step: a kick against it
        assert!((v - (-3.5e-4 / 3e-5)).abs() < 1e-9, "{v}");
    }
}
