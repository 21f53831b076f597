//! The piezo plant: DAC, drive amplifier, eq. (1) mechanics and eq. (2) hysteresis.
//!
//! One call to [`Plant::step`] is one DAC sample: the commanded voltage is clamped to
//! the drive limits, quantised to the DAC's resolution, and the amplifier adds white
//! noise; that voltage `v` is then held for one sample period (zero-order hold).
//!
//! The hysteresis `h` of eq. (2) sees the drive through a 2nd-order Butterworth low-pass
//! (the band limit, DESIGN §4) so that the sub-volt dither a high-gain PID puts into the
//! drive does not shake the Bouc–Wen state down; a band limit of 0 drives eq. (2) with
//! `v` itself ("literal"). The mechanics `ẍ + 2ζω ẋ + ω² x = ω² (d v − h)` see the full
//! voltage. Per sample:
//!
//! - literal: `v` jumps at the start of the sample, so `h` jumps by the exact
//!   Bouc–Wen increment there and then stays; the mechanics input is constant;
//! - band-limited: the filtered voltage moves smoothly; its value at the end of the
//!   sample is exact (ZOH discretisation of the filter), `h` is advanced exactly over
//!   that monotone change, and the mechanics see `h` moving linearly across the sample
//!   (first-order hold), which is exact to second order in the sample period.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use super::hysteresis::BoucWen;
use super::linear::{SecondOrder, SecondOrderState};
use super::{ParamError, non_negative, positive};

/// Parameters of the piezo plant (DESIGN §4 defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantParams {
    /// Mechanical resonance `f_n` of the x-scanner, Hz.
    pub resonance_hz: f64,
    /// Damping ratio `ζ` of that resonance (Q = 1/(2ζ)).
    pub damping: f64,
    /// Piezoelectric coefficient `d`, µm/V.
    pub d_um_per_v: f64,
    /// Bouc–Wen `α` (dimensionless): how much of `d·v` the hysteresis can take back.
    pub alpha: f64,
    /// Bouc–Wen `β`, 1/V.
    pub beta_per_v: f64,
    /// Bouc–Wen `γ`, 1/V.
    pub gamma_per_v: f64,
    /// Corner of the 2nd-order Butterworth on the voltage that eq. (2) sees, Hz;
    /// 0 means eq. (2) sees the drive itself.
    pub hysteresis_band_limit_hz: f64,
    /// Lowest voltage the amplifier can produce, V.
    pub drive_min_v: f64,
    /// Highest voltage the amplifier can produce, V.
    pub drive_max_v: f64,
    /// DAC resolution over the drive span, bits.
    pub dac_bits: u32,
    /// RMS of the drive amplifier's white output noise, V.
    pub amplifier_noise_v: f64,
}

impl Default for PlantParams {
    fn default() -> Self {
        Self {
            resonance_hz: 2000.0,
            damping: 0.05,
            d_um_per_v: 0.1885,
            alpha: 0.49,
            beta_per_v: 0.015,
            gamma_per_v: 0.005,
            hysteresis_band_limit_hz: 1000.0,
            drive_min_v: 0.0,
            drive_max_v: 150.0,
            dac_bits: 20,
            amplifier_noise_v: 0.001,
        }
    }
}

impl PlantParams {
    /// Checks that the parameters describe a physical, bounded scanner.
    ///
    /// # Errors
    /// The first parameter out of its range, by name.
    pub fn validate(&self, sample_rate_hz: f64) -> Result<(), ParamError> {
        positive("plant.resonance_hz", self.resonance_hz)?;
        if self.resonance_hz >= sample_rate_hz / 2.0 {
            return Err(ParamError {
                field: "plant.resonance_hz",
                value: self.resonance_hz,
                expected: "below half the sample rate",
            });
        }
        positive("plant.damping", self.damping)?;
        if self.damping >= 1.0 {
            return Err(ParamError {
                field: "plant.damping",
                value: self.damping,
                expected: "below 1 (an underdamped scanner)",
            });
        }
        positive("plant.d_um_per_v", self.d_um_per_v)?;
        non_negative("plant.alpha", self.alpha)?;
        non_negative("plant.beta_per_v", self.beta_per_v)?;
        if !(self.gamma_per_v.is_finite() && self.gamma_per_v.abs() <= self.beta_per_v) {
            return Err(ParamError {
                field: "plant.gamma_per_v",
                value: self.gamma_per_v,
                expected: "|γ| ≤ β, so that the hysteresis loops stay bounded",
            });
        }
        non_negative(
            "plant.hysteresis_band_limit_hz",
            self.hysteresis_band_limit_hz,
        )?;
        if self.hysteresis_band_limit_hz >= sample_rate_hz / 2.0 {
            return Err(ParamError {
                field: "plant.hysteresis_band_limit_hz",
                value: self.hysteresis_band_limit_hz,
                expected: "below half the sample rate (0 for literal eq. 2)",
            });
        }
        if !(self.drive_min_v.is_finite()
            && self.drive_max_v.is_finite()
            && self.drive_max_v > self.drive_min_v)
        {
            return Err(ParamError {
                field: "plant.drive_max_v",
                value: self.drive_max_v,
                expected: "finite and above plant.drive_min_v",
            });
        }
        if !(8..=32).contains(&self.dac_bits) {
            return Err(ParamError {
                field: "plant.dac_bits",
                value: f64::from(self.dac_bits),
                expected: "8 to 32",
            });
        }
        non_negative("plant.amplifier_noise_v", self.amplifier_noise_v)
    }

    /// The DAC's least significant bit, V.
    pub fn dac_lsb_v(&self) -> f64 {
        (self.drive_max_v - self.drive_min_v) / (2f64.powi(self.dac_bits as i32) - 1.0)
    }
}

/// The piezo plant in motion: state of the mechanics, the band-limit filter and `h`.
#[derive(Debug, Clone)]
pub struct Plant {
    /// The validated parameters, kept for limits and the DAC step.
    params: PlantParams,
    /// The DAC's least significant bit, V (cached: it is used every sample).
    lsb_v: f64,
    /// Its reciprocal, 1/V.
    per_lsb: f64,
    /// Eq. (1) discretised at the sample period.
    mechanics: SecondOrder,
    /// Position (µm) and velocity of the mechanics.
    motion: SecondOrderState,
    /// The Butterworth in front of eq. (2), absent in literal mode.
    band_limit: Option<SecondOrder>,
    /// State of that filter: its output is the voltage eq. (2) sees.
    band_state: SecondOrderState,
    /// The voltage eq. (2) saw at the end of the previous sample, V.
    hysteresis_input_v: f64,
    /// The hysteresis state `h`, µm.
    h_um: f64,
    /// Eq. (2)'s coefficients in force (drift moves `α·d`).
    bouc_wen: BoucWen,
    /// `d` in force, µm/V (drift moves it).
    d_um_per_v: f64,
    /// The voltage actually at the piezo during the last sample, V.
    applied_v: f64,
    /// Amplifier noise, absent when its RMS is 0.
    noise: Option<Normal<f64>>,
    /// The amplifier noise's generator.
    rng: Pcg64Mcg,
}

impl Plant {
    /// A plant at rest (drive 0 V, `x = h = 0`) with sample period `dt_s`.
    ///
    /// # Errors
    /// A parameter that fails [`PlantParams::validate`].
    pub fn new(params: &PlantParams, dt_s: f64, seed: u64) -> Result<Self, ParamError> {
        positive("sample_rate_hz", 1.0 / dt_s)?;
        params.validate(1.0 / dt_s)?;
        let band_limit = (params.hysteresis_band_limit_hz > 0.0).then(|| {
            SecondOrder::new(
                params.hysteresis_band_limit_hz,
                std::f64::consts::FRAC_1_SQRT_2,
                dt_s,
            )
        });
        let noise = (params.amplifier_noise_v > 0.0)
            .then(|| Normal::new(0.0, params.amplifier_noise_v).expect("validated RMS"));
        Ok(Self {
            mechanics: SecondOrder::new(params.resonance_hz, params.damping, dt_s),
            motion: SecondOrderState::default(),
            band_limit,
            band_state: SecondOrderState::default(),
            hysteresis_input_v: 0.0,
            h_um: 0.0,
            bouc_wen: BoucWen {
                alpha_d_um_per_v: params.alpha * params.d_um_per_v,
                beta_per_v: params.beta_per_v,
                gamma_per_v: params.gamma_per_v,
            },
            d_um_per_v: params.d_um_per_v,
            applied_v: 0.0,
            noise,
            rng: Pcg64Mcg::seed_from_u64(seed),
            lsb_v: params.dac_lsb_v(),
            per_lsb: 1.0 / params.dac_lsb_v(),
            params: params.clone(),
        })
    }

    /// Scales `d` and `α` from their nominal values (drift); takes effect next sample.
    pub fn set_scales(&mut self, d_scale: f64, alpha_scale: f64) {
        self.d_um_per_v = self.params.d_um_per_v * d_scale;
        self.bouc_wen.alpha_d_um_per_v = self.params.alpha * alpha_scale * self.d_um_per_v;
    }

    /// Applies `command_v` for one sample and returns the position at its end, µm.
    ///
    /// The command is clamped to the drive limits (a NaN command parks at the lower
    /// limit), quantised by the DAC, and the amplifier's noise is added.
    #[inline(always)]
    pub fn step(&mut self, command_v: f64) -> f64 {
        // The amplifier's noise rides on the DAC output, and its rails bound the sum.
        let noisy = self.dac(command_v) + self.amplifier_noise();
        let v = noisy.clamp(self.params.drive_min_v, self.params.drive_max_v);
        self.applied_v = v;
        let (h_start, h_end) = match &self.band_limit {
            Some(filter) => {
                filter.step(&mut self.band_state, v, v);
                let seen = self.band_state.x;
                let h0 = self.h_um;
                self.h_um = self.bouc_wen.advance(h0, seen - self.hysteresis_input_v);
                self.hysteresis_input_v = seen;
                (h0, self.h_um)
            }
            None => {
                self.h_um = self
                    .bouc_wen
                    .advance(self.h_um, v - self.hysteresis_input_v);
                self.hysteresis_input_v = v;
                (self.h_um, self.h_um)
            }
        };
        let w0 = self.d_um_per_v * v - h_start;
        self.mechanics
            .step_by(&mut self.motion, w0, h_start - h_end);
        self.motion.x
    }

    /// The clamped, quantised DAC output for `command_v`.
    #[inline]
    fn dac(&self, command_v: f64) -> f64 {
        let p = &self.params;
        let clamped = if command_v.is_nan() {
            p.drive_min_v
        } else {
            command_v.clamp(p.drive_min_v, p.drive_max_v)
        };
        let steps = super::sensor::round_fast((clamped - p.drive_min_v) * self.per_lsb);
        p.drive_min_v + steps * self.lsb_v
    }

    #[inline]
    fn amplifier_noise(&mut self) -> f64 {
        match &self.noise {
            Some(n) => n.sample(&mut self.rng),
            None => 0.0,
        }
    }

    /// Position at the end of the last sample, µm (without drift offsets).
    pub fn position_um(&self) -> f64 {
        self.motion.x
    }

    /// The hysteresis state `h`, µm.
    pub fn h_um(&self) -> f64 {
        self.h_um
    }

    /// The voltage at the piezo during the last sample, V (after DAC and noise).
    pub fn applied_v(&self) -> f64 {
        self.applied_v
    }

    /// The parameters this plant was built with.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's Fig. 3 input: a triangle whose peaks decay, as a DAC staircase.
    fn decaying_triangle(dt: f64) -> Vec<f64> {
        let period_s = 0.02;
        let per = (period_s / dt) as usize;
        let mut out = Vec::new();
        for cycle in 0..6 {
            let peak = 140.0 * (1.0 - cycle as f64 / 7.0);
            for j in 0..per {
                let p = j as f64 / per as f64;
                let tri = if p < 0.5 { 2.0 * p } else { 2.0 - 2.0 * p };
                out.push(5.0 + peak * tri);
            }
        }
        out
    }

    /// Fine-step RK4 of the continuous eqs (1)–(2), band limit included, for a
    /// staircase input. In literal mode each DAC jump becomes a steep ramp over the
    /// first 1/1000 of the sample (eq. 2 is rate-independent, so `h` sees the same
    /// increment, and the mechanics barely notice the 10 ns: < 0.05 nm here).
    fn reference_plant(p: &PlantParams, dt: f64, drive: &[f64], substeps: usize) -> Vec<f64> {
        let w = 2.0 * std::f64::consts::PI * p.resonance_hz;
        let wb = 2.0 * std::f64::consts::PI * p.hysteresis_band_limit_hz;
        let literal = p.hysteresis_band_limit_hz == 0.0;
        let bw = BoucWen {
            alpha_d_um_per_v: p.alpha * p.d_um_per_v,
            beta_per_v: p.beta_per_v,
            gamma_per_v: p.gamma_per_v,
        };
        // State: x, ẋ, vf, v̇f, h.  In literal mode vf is the ramped drive itself.
        let mut s = [0.0f64; 5];
        let mut prev_v = 0.0;
        let mut out = Vec::with_capacity(drive.len());
        let ramp_t = dt / 1000.0;
        for &v in drive {
            // `ramping`: inside the literal mode's steep ramp, where the drive seen by
            // eq. (2) moves at (v − prev_v)/ramp_t; the mechanics see that ramp too.
            let deriv = |s: &[f64; 5], tau: f64, ramping: bool| -> [f64; 5] {
                let (drive, vfd) = if literal {
                    if ramping {
                        (prev_v + (v - prev_v) * tau / ramp_t, (v - prev_v) / ramp_t)
                    } else {
                        (v, 0.0)
                    }
                } else {
                    (v, s[3])
                };
                let hd = bw.slope(s[4], vfd.signum()) * vfd;
                let band = if literal {
                    [0.0, 0.0]
                } else {
                    [s[3], wb * wb * (v - s[2]) - 2.0f64.sqrt() * wb * s[3]]
                };
                [
                    s[1],
                    w * w * (p.d_um_per_v * drive - s[4] - s[0]) - 2.0 * p.damping * w * s[1],
                    band[0],
                    band[1],
                    hd,
                ]
            };
            // Finer steps through the literal ramp, the rest of the sample coarser.
            let mut segments = vec![(0.0, dt, substeps, false)];
            if literal {
                segments = vec![(0.0, ramp_t, substeps, true), (ramp_t, dt, substeps, false)];
            }
            for (a, b, n, ramping) in segments {
                let hstep = (b - a) / n as f64;
                for i in 0..n {
                    let tau = a + i as f64 * hstep;
                    let add = |s: &[f64; 5], k: &[f64; 5], f: f64| {
                        let mut r = *s;
                        for j in 0..5 {
                            r[j] += f * k[j];
                        }
                        r
                    };
                    let k1 = deriv(&s, tau, ramping);
                    let k2 = deriv(&add(&s, &k1, 0.5 * hstep), tau + 0.5 * hstep, ramping);
                    let k3 = deriv(&add(&s, &k2, 0.5 * hstep), tau + 0.5 * hstep, ramping);
                    let k4 = deriv(&add(&s, &k3, hstep), tau + hstep, ramping);
                    for j in 0..5 {
                        s[j] += hstep / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
                    }
                }
            }
            prev_v = v;
            out.push(s[0]);
        }
        out
    }

    fn noiseless(band_limit_hz: f64) -> PlantParams {
        PlantParams {
            amplifier_noise_v: 0.0,
            dac_bits: 32,
            hysteresis_band_limit_hz: band_limit_hz,
            ..PlantParams::default()
        }
    }

    fn compare_with_reference(band_limit_hz: f64) {
        let dt = 1e-5;
        let p = noiseless(band_limit_hz);
        let drive = decaying_triangle(dt);
        let mut plant = Plant::new(&p, dt, 1).unwrap();
        let fast: Vec<f64> = drive.iter().map(|&v| plant.step(v)).collect();
        let reference = reference_plant(&p, dt, &drive, 8);
        let worst = fast
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // 1 nm = 1e-3 µm, over a 14 µm decaying triangle with its hysteresis loops.
        assert!(
            worst < 1e-3,
            "band limit {band_limit_hz} Hz: worst deviation {worst} µm"
        );
        let span = reference.iter().cloned().fold(f64::MIN, f64::max);
        assert!(
            span > 10.0,
            "the test drive should move the scanner by > 10 µm, moved {span}"
        );
    }

    #[test]
    fn band_limited_plant_matches_a_fine_step_integration_within_1_nm() {
        compare_with_reference(1000.0);
    }

    #[test]
    fn literal_plant_matches_a_fine_step_integration_within_1_nm() {
        compare_with_reference(0.0);
    }

    #[test]
    fn linear_plant_settles_to_d_times_v() {
        let p = PlantParams {
            alpha: 0.0,
            ..noiseless(1000.0)
        };
        let mut plant = Plant::new(&p, 1e-5, 1).unwrap();
        let mut x = 0.0;
        for _ in 0..100_000 {
            x = plant.step(50.0);
        }
        assert!((x - 50.0 * p.d_um_per_v).abs() < 1e-9);
    }

    #[test]
    fn drive_is_clamped_to_the_limits() {
        let mut plant = Plant::new(&noiseless(1000.0), 1e-5, 1).unwrap();
        plant.step(1e6);
        assert_eq!(plant.applied_v(), 150.0);
        plant.step(-3.0);
        assert_eq!(plant.applied_v(), 0.0);
        plant.step(f64::NAN);
        assert_eq!(plant.applied_v(), 0.0);
    }

    #[test]
    fn dac_quantises_to_its_lsb() {
        let p = PlantParams {
            amplifier_noise_v: 0.0,
            dac_bits: 8,
            ..PlantParams::default()
        };
        let mut plant = Plant::new(&p, 1e-5, 1).unwrap();
        let lsb = 150.0 / 255.0;
        plant.step(1.3 * lsb);
        assert!((plant.applied_v() - lsb).abs() < 1e-12);
    }

    #[test]
    fn invalid_parameters_are_refused_by_name() {
        let p = PlantParams {
            gamma_per_v: 0.1,
            ..PlantParams::default()
        };
        let err = Plant::new(&p, 1e-5, 1).unwrap_err();
        assert_eq!(err.field, "plant.gamma_per_v");
        let p = PlantParams {
            resonance_hz: f64::NAN,
            ..PlantParams::default()
        };
        assert_eq!(
            Plant::new(&p, 1e-5, 1).unwrap_err().field,
            "plant.resonance_hz"
        );
    }
}
