//! Closed-loop stability of a PID tuning on a scanner, checked before the gains drive
//! hardware.
//!
//! The loop is linearised and discretised exactly as the device runs it, one sample
//! `dt` at a time:
//! - the plant is the 2nd-order resonance `ẍ + 2ζω ẋ + ω² x = ω² g v` (`g` the
//!   static gain, µm/V; hysteresis only takes gain away, so it is left out, which is
//!   the conservative side), the drive held over each sample (zero-order hold);
//! - the displacement sensor is a first-order low-pass of the position at its
//!   bandwidth, read at the end of each sample;
//! - the PID is [`super::Pid`] without its clamps: `Kp·e`, the backward-rectangle
//!   integral, and the filtered derivative on the measurement; the reading at the end
//!   of sample `n` sets the drive of sample `n + 1`.
//!
//! The loop is stable when every eigenvalue of the resulting state matrix lies inside
//! the unit circle; [`check_pid`] refuses a tuning whose spectral radius reaches
//! `1 − margin`.

use nalgebra::{Matrix3, SMatrix};

use super::PidGains;

/// What the stability check needs to know about the scanner it closes the loop on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopPlant {
    /// Controller, DAC and ADC rate, Hz.
    pub sample_rate_hz: f64,
    /// The first resonance of the axis, Hz.
    pub resonance_hz: f64,
    /// Its damping ratio ζ.
    pub damping: f64,
    /// Static gain of drive to position, µm/V.
    pub gain_um_per_v: f64,
    /// −3 dB bandwidth of the displacement sensor, Hz.
    pub sensor_bandwidth_hz: f64,
}

/// Why a tuning is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StabilityError {
    /// A gain or a plant parameter is not a usable number.
    #[error("{name} = {value} is not a finite number ≥ 0 (or > 0 where it must be)")]
    NotANumber {
        /// The parameter.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The closed loop is unstable (or too close to it).
    #[error(
        "the closed loop is unstable on this scanner: spectral radius {radius:.4} (at most {limit:.4}), an oscillation near {frequency_hz:.0} Hz grows (resonance {resonance_hz} Hz, damping {damping}); lower kp_v_per_um or kd_v_s_per_um"
    )]
    Unstable {
        /// The largest eigenvalue magnitude of the closed loop.
        radius: f64,
        /// The largest allowed.
        limit: f64,
        /// The frequency of the least stable mode, Hz.
        frequency_hz: f64,
        /// The plant's resonance, Hz.
        resonance_hz: f64,
        /// The plant's damping.
        damping: f64,
    },
}

/// The closed loop's state matrix (state: position, velocity, sensor reading, the
/// previous reading, the integral and the derivative term).
fn closed_loop(gains: &PidGains, plant: &LoopPlant) -> SMatrix<f64, 6, 6> {
    let dt = 1.0 / plant.sample_rate_hz;
    let w = 2.0 * std::f64::consts::PI * plant.resonance_hz;
    let z = plant.damping;
    // ZOH of the plant by the augmented exponential [[A, B], [0, 0]]·dt.
    let aug = Matrix3::new(
        0.0,
        1.0,
        0.0,
        -w * w,
        -2.0 * z * w,
        w * w * plant.gain_um_per_v,
        0.0,
        0.0,
        0.0,
    ) * dt;
    let e = aug.exp();
    let (a11, a12, a21, a22) = (e[(0, 0)], e[(0, 1)], e[(1, 0)], e[(1, 1)]);
    let (b1, b2) = (e[(0, 2)], e[(1, 2)]);
    // The sensor: s' = a·s + (1 − a)·x (the position held over the sample).
    let tau = 1.0 / (2.0 * std::f64::consts::PI * plant.sensor_bandwidth_hz);
    let a = (-dt / tau).exp();
    // The PID as Pid::update computes it.
    let tf = gains.derivative_filter_s;
    let dd = tf / (tf + dt);
    let dg = gains.kd_v_s_per_um / (tf + dt);
    let ig = gains.ki_v_per_um_s * dt;
    let kp = gains.kp_v_per_um;
    // With r = 0: e = −s; D = dd·D₋ − dg·(s − s₋); I = I₋ − ig·s; u = −kp·s + I + D.
    // u as a row over the state [x, ẋ, s, s₋, I₋, D₋]:
    let u = [0.0, 0.0, -kp - ig - dg, dg, 1.0, dd];
    let mut m = SMatrix::<f64, 6, 6>::zeros();
    for j in 0..6 {
        // x' = a11 x + a12 ẋ + b1 u; ẋ' = a21 x + a22 ẋ + b2 u.
        m[(0, j)] = b1 * u[j];
        m[(1, j)] = b2 * u[j];
        // I = I₋ − ig·s, D = dd·D₋ − dg·(s − s₋).
    }
    m[(0, 0)] += a11;
    m[(0, 1)] += a12;
    m[(1, 0)] += a21;
    m[(1, 1)] += a22;
    m[(2, 2)] = a;
    m[(2, 0)] = 1.0 - a;
    m[(3, 2)] = 1.0;
    // Without an integral gain the integral is a constant offset of the drive, not a
    // mode of the loop (it would sit at exactly 1).
    m[(4, 4)] = if ig > 0.0 { 1.0 } else { 0.0 };
    m[(4, 2)] = -ig;
    m[(5, 5)] = dd;
    m[(5, 2)] = -dg;
    m[(5, 3)] = dg;
    m
}

/// The spectral radius of the closed loop and the frequency of its least stable mode,
/// Hz.
///
/// # Errors
/// A gain or plant parameter that is not a usable number.
pub fn spectral_radius(gains: &PidGains, plant: &LoopPlant) -> Result<(f64, f64), StabilityError> {
    let positive = [
        ("sample_rate_hz", plant.sample_rate_hz),
        ("resonance_hz", plant.resonance_hz),
        ("damping", plant.damping),
        ("gain_um_per_v", plant.gain_um_per_v),
        ("sensor_bandwidth_hz", plant.sensor_bandwidth_hz),
        ("derivative_filter_s", gains.derivative_filter_s),
    ];
    for (name, value) in positive {
        if !(value.is_finite() && value > 0.0) {
            return Err(StabilityError::NotANumber { name, value });
        }
    }
    let non_negative = [
        ("kp_v_per_um", gains.kp_v_per_um),
        ("ki_v_per_um_s", gains.ki_v_per_um_s),
        ("kd_v_s_per_um", gains.kd_v_s_per_um),
    ];
    for (name, value) in non_negative {
        if !(value.is_finite() && value >= 0.0) {
            return Err(StabilityError::NotANumber { name, value });
        }
    }
    let eigen = closed_loop(gains, plant).complex_eigenvalues();
    let worst = eigen
        .iter()
        .copied()
        .fold(None::<nalgebra::Complex<f64>>, |w, e| match w {
            Some(w) if w.norm() >= e.norm() => Some(w),
            _ => Some(e),
        })
        .unwrap_or_default();
    let frequency_hz = worst.arg().abs() * plant.sample_rate_hz / (2.0 * std::f64::consts::PI);
    Ok((worst.norm(), frequency_hz))
}

/// Checks that `gains` close a stable loop on `plant`, with every mode decaying by at
/// least `margin` (a fraction, e.g. 1e-4) per sample.
///
/// # Errors
/// [`StabilityError::Unstable`] for a loop that does not decay; a parameter that is
/// not a usable number.
pub fn check_pid(gains: &PidGains, plant: &LoopPlant, margin: f64) -> Result<f64, StabilityError> {
    let (radius, frequency_hz) = spectral_radius(gains, plant)?;
    let limit = 1.0 - margin;
    if radius.is_nan() || radius >= limit {
        return Err(StabilityError::Unstable {
            radius,
            limit,
            frequency_hz,
            resonance_hz: plant.resonance_hz,
            damping: plant.damping,
        });
    }
    Ok(radius)
}

/// The margin the daemon asks of a prescan tuning: every mode decays by 10⁻⁴ a sample
/// at least (a time constant under 10⁴ samples, 0.1 s at 100 kHz).
pub const DEFAULT_MARGIN: f64 = 1e-4;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Pid;
    use crate::physics::{ScannerModel, ScannerParams};

    fn default_plant() -> LoopPlant {
        let p = ScannerParams::default();
        LoopPlant {
            sample_rate_hz: p.sample_rate_hz,
            resonance_hz: p.plant.resonance_hz,
            damping: p.plant.damping,
            gain_um_per_v: p.plant.d_um_per_v,
            sensor_bandwidth_hz: p.sensor.bandwidth_hz,
        }
    }

    /// Runs `gains` closed on the simulated scanner (drift off) holding a position
    /// after a 0.5 µm step, and returns the RMS of the drive about its mean over the
    /// last 2 ms of 200 ms, V: a few volts of sensor noise through the gains when the
    /// loop holds, tens of volts against the clamps when it oscillates.
    fn simulate(gains: PidGains) -> f64 {
        let params = ScannerParams::default();
        let mut model = ScannerModel::new(&params, 7).unwrap();
        model.set_drift_enabled(false);
        model.set_sensor(true);
        let dt = 1.0 / params.sample_rate_hz;
        let (lo, hi) = (params.plant.drive_min_v, params.plant.drive_max_v);
        let mut pid = Pid::new(gains, dt, lo, hi);
        // Settle open-loop at mid-range first.
        let mut v = 75.0;
        let mut reading = f64::NAN;
        for _ in 0..20_000 {
            reading = model.step(v).sensor_um.unwrap_or(f64::NAN);
        }
        pid.reset(v, reading);
        let target = reading + 0.5;
        let n = 20_000;
        let mut tail = Vec::new();
        for k in 0..n {
            v = pid.update(target, reading);
            reading = model.step(v).sensor_um.unwrap_or(f64::NAN);
            if k >= n - 200 {
                tail.push(v);
            }
        }
        let mean = tail.iter().sum::<f64>() / tail.len() as f64;
        (tail.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / tail.len() as f64).sqrt()
    }

    #[test]
    fn the_shipped_high_and_low_tunings_are_stable_on_the_default_scanner() {
        let plant = default_plant();
        let high = check_pid(&PidGains::HIGH, &plant, DEFAULT_MARGIN).unwrap();
        let low = check_pid(&PidGains::LOW, &plant, DEFAULT_MARGIN).unwrap();
        assert!(high < 1.0 && low < 1.0, "{high} {low}");
    }

    #[test]
    fn every_point_of_the_default_schedule_is_stable_on_both_plants() {
        // Both plants share the linear dynamics the check sees; the check also runs
        // the loop on the scanner model (ringing_rms: a stable loop settles).
        let plant = default_plant();
        for gains in super::super::PidSchedule::default().all() {
            let radius = check_pid(&gains, &plant, DEFAULT_MARGIN).unwrap();
            assert!(radius < 1.0 - DEFAULT_MARGIN, "{gains:?}: {radius}");
            // A held loop: volts of sensor noise through the gains, not tens of volts.
            assert!(
                simulate(gains) < 5.0,
                "{gains:?} does not hold on the model"
            );
        }
    }

    #[test]
    fn a_small_proportional_gain_alone_keeps_the_plants_own_poles() {
        // kp alone, small: the closed loop's slowest modes are the open plant's
        // (an analytic anchor). (Kp is not what limits this loop: at the resonance
        // the derivative and the integral dominate; 10× Kp is still stable here.)
        let gains = PidGains {
            kp_v_per_um: 0.01,
            ki_v_per_um_s: 0.0,
            kd_v_s_per_um: 0.0,
            derivative_filter_s: 20e-6,
        };
        let (radius, _) = spectral_radius(&gains, &default_plant()).unwrap();
        // The plant's own poles: |z| = exp(−ζω·dt).
        let p = default_plant();
        let open =
            (-p.damping * 2.0 * std::f64::consts::PI * p.resonance_hz / p.sample_rate_hz).exp();
        assert!(radius < 1.0, "{radius}");
        assert!((radius - open).abs() < 0.01, "{radius} vs {open}");
    }

    #[test]
    fn ten_times_the_derivative_or_the_integral_gain_is_refused_and_oscillates_in_simulation() {
        let plant = default_plant();
        for gains in [
            PidGains {
                kd_v_s_per_um: 10.0 * PidGains::HIGH.kd_v_s_per_um,
                ..PidGains::HIGH
            },
            PidGains {
                ki_v_per_um_s: 10.0 * PidGains::HIGH.ki_v_per_um_s,
                ..PidGains::HIGH
            },
        ] {
            let err = check_pid(&gains, &plant, DEFAULT_MARGIN).unwrap_err();
            assert!(matches!(err, StabilityError::Unstable { .. }), "{err}");
            // The same tuning on the full simulated scanner (hysteresis, noise, clamps,
            // fine steps of one sample) does not hold the step: the drive oscillates
            // against its limits instead of settling.
            let drive_rms_v = simulate(gains);
            assert!(drive_rms_v > 20.0, "{gains:?}: {drive_rms_v} V");
        }
        // And the shipped one settles to the sensor's noise.
        let drive_rms_v = simulate(PidGains::HIGH);
        assert!(drive_rms_v < 5.0, "{drive_rms_v} V");
    }

    #[test]
    fn a_gain_that_is_not_a_number_is_named() {
        let gains = PidGains {
            kp_v_per_um: f64::NAN,
            ..PidGains::HIGH
        };
        let err = spectral_radius(&gains, &default_plant()).unwrap_err();
        assert!(err.to_string().starts_with("kp_v_per_um"), "{err}");
    }
}
