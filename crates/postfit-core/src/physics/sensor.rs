//! The displacement sensor: a first-order low-pass of the true position, white
//! Gaussian noise and a quantiser (a MICROTRAK-like optical triangulation sensor:
//! ~100 nm resolution at 20 kHz bandwidth).

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use super::{ParamError, non_negative, positive};

/// Parameters of the displacement sensor (defaults: `[simulator.sensor]` in deploy/postfitd.toml).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorParams {
    /// −3 dB bandwidth of the sensor's first-order response, Hz.
    pub bandwidth_hz: f64,
    /// RMS of the white noise on each reading, µm (σ; 0.1 µm = 100 nm).
    pub noise_um: f64,
    /// Quantisation step of a reading, µm (0 = not quantised).
    pub resolution_um: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            bandwidth_hz: 20_000.0,
            noise_um: 0.1,
            resolution_um: 0.000_5,
        }
    }
}

impl SensorParams {
    /// Checks the parameters.
    ///
    /// # Errors
    /// The first parameter out of its range, by name.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("sensor.bandwidth_hz", self.bandwidth_hz)?;
        non_negative("sensor.noise_um", self.noise_um)?;
        non_negative("sensor.resolution_um", self.resolution_um)
    }
}

/// The sensor in operation.
#[derive(Debug, Clone)]
pub struct Sensor {
    /// Per-sample decay of the first-order response, `e^{−dt/τ}`.
    decay: f64,
    /// `1 − e^{−dt/τ}`: the weight of the position at the start of a sample.
    from_weight: f64,
    /// `1 − (τ/dt)(1 − e^{−dt/τ})`: the weight of the position's change over it, for
    /// the exact response to a position that moves linearly in a sample.
    slope_weight: f64,
    /// Filtered (noise-free) reading, µm.
    filtered_um: f64,
    /// Quantisation step, µm.
    resolution_um: f64,
    /// Its reciprocal (0 when not quantised), 1/µm.
    per_step: f64,
    /// Noise on each reading, absent when σ = 0.
    noise: Option<Normal<f64>>,
    /// The noise's generator.
    rng: Pcg64Mcg,
}

impl Sensor {
    /// A sensor reading 0 µm, with sample period `dt_s`.
    ///
    /// # Errors
    /// A parameter that fails [`SensorParams::validate`].
    pub fn new(params: &SensorParams, dt_s: f64, seed: u64) -> Result<Self, ParamError> {
        params.validate()?;
        let tau = 1.0 / (2.0 * std::f64::consts::PI * params.bandwidth_hz);
        Ok(Self {
            decay: (-dt_s / tau).exp(),
            from_weight: 1.0 - (-dt_s / tau).exp(),
            slope_weight: 1.0 - tau / dt_s * (1.0 - (-dt_s / tau).exp()),
            filtered_um: 0.0,
            resolution_um: params.resolution_um,
            per_step: if params.resolution_um > 0.0 {
                1.0 / params.resolution_um
            } else {
                0.0
            },
            noise: (params.noise_um > 0.0)
                .then(|| Normal::new(0.0, params.noise_um).expect("validated σ")),
            rng: Pcg64Mcg::seed_from_u64(seed),
        })
    }

    /// Follows the true position from `from_um` to `to_um` over one sample (linearly,
    /// which is exact for the filter) and returns the noisy, quantised reading.
    #[inline(always)]
    pub fn read(&mut self, from_um: f64, to_um: f64) -> f64 {
        self.filtered_um = self.decay * self.filtered_um
            + self.from_weight * from_um
            + self.slope_weight * (to_um - from_um);
        let noisy = self.filtered_um
            + match &self.noise {
                Some(n) => n.sample(&mut self.rng),
                None => 0.0,
            };
        if self.per_step > 0.0 {
            round_fast(noisy * self.per_step) * self.resolution_um
        } else {
            noisy
        }
    }

    /// Sets the filter's state to `position_um` (the sensor was off and is switched on).
    pub fn settle_at(&mut self, position_um: f64) {
        self.filtered_um = position_um;
    }
}

/// `y` rounded to a whole number, without the libm call that baseline x86-64 makes of
/// `f64::round`: adding and subtracting 1.5·2^52 leaves the nearest integer (ties to
/// even) for `|y| < 2^51`; larger values are returned as they are (already whole).
#[inline(always)]
pub(crate) fn round_fast(y: f64) -> f64 {
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 · 2^52
    if y.abs() < 2_251_799_813_685_248.0 {
        // IEEE arithmetic forbids the optimiser to fold (y + M) − M into y.
        (y + MAGIC) - MAGIC
    } else {
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filter_lags_a_ramp_by_its_time_constant() {
        let p = SensorParams {
            noise_um: 0.0,
            resolution_um: 0.0,
            ..SensorParams::default()
        };
        let dt = 1e-5;
        let mut s = Sensor::new(&p, dt, 0).unwrap();
        let slope = 100.0; // µm/s
        let mut y = 0.0;
        for k in 0..2000 {
            y = s.read(slope * k as f64 * dt, slope * (k + 1) as f64 * dt);
        }
        let tau = 1.0 / (2.0 * std::f64::consts::PI * 20_000.0);
        let want = slope * (2000.0 * dt - tau);
        assert!((y - want).abs() < 1e-12, "{y} vs {want}");
    }

    #[test]
    fn fast_rounding_equals_round_ties_even() {
        for y in [
            0.0,
            0.49,
            0.5,
            1.5,
            2.5,
            -0.5,
            -1.49,
            -2.5,
            1234.5,
            1e15 + 0.5,
            -1e17,
            f64::MAX,
        ] {
            assert_eq!(round_fast(y), y.round_ties_even(), "{y}");
        }
    }

    #[test]
    fn noise_has_the_stated_rms() {
        let p = SensorParams {
            resolution_um: 0.0,
            ..SensorParams::default()
        };
        let mut s = Sensor::new(&p, 1e-5, 42).unwrap();
        let n = 200_000;
        let ms: f64 = (0..n).map(|_| s.read(0.0, 0.0).powi(2)).sum::<f64>() / n as f64;
        // 4 standard errors of an RMS estimate from 200 000 samples is ±0.6 %.
        assert!((ms.sqrt() - 0.1).abs() < 0.000_7, "rms {}", ms.sqrt());
    }
}
