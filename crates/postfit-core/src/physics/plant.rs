//! The piezo plant: DAC, drive amplifier, eq. (1) mechanics and eq. (2) hysteresis.
//!
//! The hysteresis `h` is Bouc–Wen's eq. (2) by default, or a Prandtl–Ishlinskii sum of
//! play operators ([`HysteresisModel`], `plant.hysteresis`); either may be followed by
//! logarithmic creep of the quasi-static displacement `d·v − h` (`plant.creep_gamma`,
//! off by default; [`super::creep`]). The mechanics then see `d·v − h + x_c`.
//!
//! One call to [`Plant::step`] is one DAC sample: the commanded voltage is clamped to
//! the drive limits, quantised to the DAC's resolution, and the amplifier adds white
//! noise; that voltage `v` is then held for one sample period (zero-order hold).
//!
//! The hysteresis `h` of eq. (2) sees the drive through a 2nd-order Butterworth low-pass
//! (the band limit) so that the sub-volt dither a high-gain PID puts into the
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

use super::creep::Creep;
use super::hysteresis::BoucWen;
use super::linear::{SecondOrder, SecondOrderState};
use super::prandtl_ishlinskii::{PrandtlIshlinskii, PrandtlIshlinskiiParams};
use super::{ParamError, non_negative, positive};

/// Which hysteresis model the plant's `h` follows (`plant.hysteresis` in the TOML:
/// `"bouc_wen"` or `"prandtl_ishlinskii"`; the kebab-case spellings are accepted too).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HysteresisModel {
    /// Eq. (2), the model the paper fitted: `alpha`, `beta_per_v`, `gamma_per_v`.
    #[default]
    #[serde(alias = "bouc-wen")]
    BoucWen,
    /// A weighted sum of play operators: `[plant.prandtl_ishlinskii]`.
    #[serde(alias = "prandtl-ishlinskii")]
    PrandtlIshlinskii,
}

/// The creep of the Prandtl–Ishlinskii preset, per decade of time (1 %: the low end
/// of what stacked and tube piezos show, 1–2 %).
pub const PRESET_CREEP_GAMMA: f64 = 0.01;

/// Parameters of the piezo plant (defaults: `[simulator.plant]` in deploy/postfitd.toml).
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
    /// The hysteresis model of `h`: Bouc–Wen (the default) or Prandtl–Ishlinskii.
    pub hysteresis: HysteresisModel,
    /// Creep `γ`, per decade of time (dimensionless): after a step `Δu` of the
    /// quasi-static displacement `u = d·v − h` the position goes on moving by
    /// `γ·Δu·log10(1 + t/τ)`; 0 (the default) is no creep.
    pub creep_gamma: f64,
    /// Creep `τ`, s: the time scale of `log10(1 + t/τ)` (creep is linear in `t` well
    /// before it, logarithmic after).
    pub creep_tau_s: f64,
    /// The longest time constant of the creep's lags, s: the log law holds to within
    /// 1 % up to a tenth of it, and creep saturates beyond it.
    pub creep_horizon_s: f64,
    /// The Prandtl–Ishlinskii play operators (used when `hysteresis` selects them).
    pub prandtl_ishlinskii: PrandtlIshlinskiiParams,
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
            hysteresis: HysteresisModel::BoucWen,
            creep_gamma: 0.0,
            creep_tau_s: 0.1,
            creep_horizon_s: 10_000.0,
            prandtl_ishlinskii: PrandtlIshlinskiiParams::default(),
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
        non_negative("plant.amplifier_noise_v", self.amplifier_noise_v)?;
        self.prandtl_ishlinskii.validate()?;
        self.validate_creep()
    }

    /// Checks the creep parameters (also when creep is off, so that a typo is found
    /// before it is switched on).
    fn validate_creep(&self) -> Result<(), ParamError> {
        non_negative("plant.creep_gamma", self.creep_gamma)?;
        if self.creep_gamma > 0.2 {
            return Err(ParamError {
                field: "plant.creep_gamma",
                value: self.creep_gamma,
                expected: "at most 0.2 (20 % of a step per decade of time; piezos creep 1–2 %)",
            });
        }
        positive("plant.creep_tau_s", self.creep_tau_s)?;
        let ratio = self.creep_horizon_s / self.creep_tau_s;
        if !(self.creep_horizon_s.is_finite() && (10.0..=1e12).contains(&ratio)) {
            return Err(ParamError {
                field: "plant.creep_horizon_s",
                value: self.creep_horizon_s,
                expected: "finite, from 10 to 10^12 times plant.creep_tau_s",
            });
        }
        Ok(())
    }

    /// The defaults of a plant with `model` hysteresis: for Bouc–Wen the defaults
    /// themselves (no creep); for Prandtl–Ishlinskii its default plays and
    /// [`PRESET_CREEP_GAMMA`] of creep (what `postfit-sim params --hysteresis
    /// prandtl-ishlinskii` prints).
    pub fn preset(model: HysteresisModel) -> Self {
        match model {
            HysteresisModel::BoucWen => Self::default(),
            HysteresisModel::PrandtlIshlinskii => Self {
                hysteresis: model,
                creep_gamma: PRESET_CREEP_GAMMA,
                ..Self::default()
            },
        }
    }

    /// The DAC's least significant bit, V.
    pub fn dac_lsb_v(&self) -> f64 {
        (self.drive_max_v - self.drive_min_v) / (2f64.powi(self.dac_bits as i32) - 1.0)
    }
}

/// The hysteresis operator of a plant, with the coefficients drift moves.
#[derive(Debug, Clone)]
enum Hysteresis {
    /// Eq. (2), advanced exactly over each monotone step (drift moves `α·d`).
    BoucWen(BoucWen),
    /// Plays: `h = d·Σ aᵢ (v − Fᵢ[v])`, advanced by the change of the stop sum.
    PrandtlIshlinskii {
        /// The plays and their weights.
        operator: PrandtlIshlinskii,
        /// The weighted stop sum at the end of the last sample, V.
        stop_sum_v: f64,
        /// `d` times the drift's scale of the weights, µm/V.
        scale_um_per_v: f64,
    },
}

impl Hysteresis {
    /// `h` after the input has moved monotonically from `from_v` to `to_v`, from `h_um`.
    ///
    /// Prandtl–Ishlinskii's `h` moves by `scale · Δ(stop sum)`, so that a drift of the
    /// scale changes the slope from now on, as it does for Bouc–Wen, without a jump.
    #[inline(always)]
    fn advance(&mut self, h_um: f64, from_v: f64, to_v: f64) -> f64 {
        match self {
            Self::BoucWen(bw) => bw.advance(h_um, to_v - from_v),
            Self::PrandtlIshlinskii {
                operator,
                stop_sum_v,
                scale_um_per_v,
            } => {
                let sum = operator.update(to_v);
                let h = h_um + *scale_um_per_v * (sum - *stop_sum_v);
                *stop_sum_v = sum;
                h
            }
        }
    }

    /// Sets the coefficients for `d` in force and the drift's scale of `α` (or of the
    /// weights).
    fn set_scales(&mut self, params: &PlantParams, d_um_per_v: f64, alpha_scale: f64) {
        match self {
            Self::BoucWen(bw) => bw.alpha_d_um_per_v = params.alpha * alpha_scale * d_um_per_v,
            Self::PrandtlIshlinskii { scale_um_per_v, .. } => {
                *scale_um_per_v = alpha_scale * d_um_per_v;
            }
        }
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
    /// The hysteresis operator with its coefficients in force (drift moves them).
    hysteresis: Hysteresis,
    /// The creep of `d·v − h`, absent when `creep_gamma` is 0.
    creep: Option<Creep>,
    /// The creep's output at the end of the last sample, µm.
    creep_um: f64,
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
        let hysteresis = match params.hysteresis {
            HysteresisModel::BoucWen => Hysteresis::BoucWen(BoucWen {
                alpha_d_um_per_v: params.alpha * params.d_um_per_v,
                beta_per_v: params.beta_per_v,
                gamma_per_v: params.gamma_per_v,
            }),
            HysteresisModel::PrandtlIshlinskii => Hysteresis::PrandtlIshlinskii {
                operator: PrandtlIshlinskii::new(&params.prandtl_ishlinskii),
                stop_sum_v: 0.0,
                scale_um_per_v: params.d_um_per_v,
            },
        };
        let creep = (params.creep_gamma > 0.0).then(|| {
            Creep::new(
                params.creep_gamma,
                params.creep_tau_s,
                params.creep_horizon_s,
                dt_s,
            )
        });
        Ok(Self {
            mechanics: SecondOrder::new(params.resonance_hz, params.damping, dt_s),
            motion: SecondOrderState::default(),
            band_limit,
            band_state: SecondOrderState::default(),
            hysteresis_input_v: 0.0,
            h_um: 0.0,
            hysteresis,
            creep,
            creep_um: 0.0,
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
        self.hysteresis
            .set_scales(&self.params, self.d_um_per_v, alpha_scale);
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
                self.h_um = self.hysteresis.advance(h0, self.hysteresis_input_v, seen);
                self.hysteresis_input_v = seen;
                (h0, self.h_um)
            }
            None => {
                self.h_um = self
                    .hysteresis
                    .advance(self.h_um, self.hysteresis_input_v, v);
                self.hysteresis_input_v = v;
                (self.h_um, self.h_um)
            }
        };
        let w0 = self.d_um_per_v * v - h_start;
        match &mut self.creep {
            None => self
                .mechanics
                .step_by(&mut self.motion, w0, h_start - h_end),
            Some(creep) => {
                // The lags follow the displacement at the sample's end, held over it
                // (they are ≥ τ/30 slow, so where in the sample makes no difference).
                let c0 = self.creep_um;
                let c1 = creep.step(self.d_um_per_v * v - h_end);
                self.creep_um = c1;
                self.mechanics
                    .step_by(&mut self.motion, w0 + c0, (h_start - h_end) + (c1 - c0));
            }
        }
        self.motion.x
    }

    /// Holds the last drive for `seconds` without stepping (device time passing at
    /// rest). Without creep nothing moves; with creep it goes on exactly for that time
    /// and the mechanics are put at rest at their new equilibrium `d·v − h + x_c`.
    pub fn hold(&mut self, seconds: f64) {
        if let Some(creep) = &mut self.creep {
            let u = self.d_um_per_v * self.applied_v - self.h_um;
            self.creep_um = creep.hold(u, seconds);
            self.motion = SecondOrderState {
                x: u + self.creep_um,
                v: 0.0,
            };
        }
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

    /// The creep `x_c` at the end of the last sample, µm (0 without creep).
    pub fn creep_um(&self) -> f64 {
        self.creep_um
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

    /// Triangles 0 → `peak` → 0 V of `period_s` each, as a DAC staircase at `dt`.
    fn triangles(dt: f64, period_s: f64, peaks: &[f64]) -> Vec<f64> {
        let per = (period_s / dt).round() as usize;
        let mut out = Vec::new();
        for &peak in peaks {
            for j in 0..per {
                let p = j as f64 / per as f64;
                out.push(peak * if p < 0.5 { 2.0 * p } else { 2.0 - 2.0 * p });
            }
        }
        out
    }

    /// The positions of `plant` under `drive`.
    fn play(p: &PlantParams, dt: f64, drive: &[f64]) -> Vec<f64> {
        let mut plant = Plant::new(p, dt, 1).unwrap();
        drive.iter().map(|&v| plant.step(v)).collect()
    }

    /// Width of the loop of the last of `cycles` triangles at half its peak, µm: the
    /// falling branch's position minus the rising branch's, where each crosses the
    /// half-peak drive (both branches are monotone in the drive).
    fn half_peak_width(drive: &[f64], x: &[f64], cycles: usize, peak: f64) -> f64 {
        let per = drive.len() / cycles;
        let (start, mid) = ((cycles - 1) * per, (cycles - 1) * per + per / 2);
        let at = |range: std::ops::Range<usize>| {
            let k = range
                .min_by(|&a, &b| {
                    (drive[a] - peak / 2.0)
                        .abs()
                        .total_cmp(&(drive[b] - peak / 2.0).abs())
                })
                .unwrap();
            x[k]
        };
        at(mid..start + per) - at(start..mid)
    }

    #[test]
    fn prandtl_ishlinskii_h_is_d_times_the_weighted_stop_sum() {
        // Literal mode, no noise: h is exactly d·Σ aᵢ (v − Fᵢ[v]) of the drive itself.
        let p = PlantParams {
            hysteresis: HysteresisModel::PrandtlIshlinskii,
            ..noiseless(0.0)
        };
        let dt = 1e-5;
        let drive = triangles(dt, 0.01, &[150.0, 100.0, 40.0]);
        let mut plant = Plant::new(&p, dt, 1).unwrap();
        let mut oracle = PrandtlIshlinskii::new(&p.prandtl_ishlinskii);
        let mut worst: f64 = 0.0;
        for &v in &drive {
            plant.step(v);
            let want = p.d_um_per_v * oracle.update(plant.applied_v());
            worst = worst.max((plant.h_um() - want).abs());
        }
        assert!(worst < 1e-9, "worst |h − d·stop sum| = {worst} µm");
        assert_eq!(plant.creep_um(), 0.0);
    }

    #[test]
    fn creep_after_a_step_follows_the_log_law_in_the_plant() {
        // 0 → 50 V (through the band limit), held 3 s: once the resonance has rung
        // down (50 ms), x − u follows γ·u·log10(1 + t/τ) to 0.5 % (u = d·v − h).
        let p = PlantParams {
            creep_gamma: 0.02,
            ..PlantParams::preset(HysteresisModel::PrandtlIshlinskii)
        };
        let p = PlantParams {
            amplifier_noise_v: 0.0,
            dac_bits: 32,
            ..p
        };
        let dt = 1e-5;
        let mut plant = Plant::new(&p, dt, 1).unwrap();
        let checks = [0.05, 0.1, 0.3, 1.0, 3.0];
        let mut next = 0;
        for k in 1..=300_000 {
            let x = plant.step(50.0);
            let t = k as f64 * dt;
            if next < checks.len() && (t - checks[next]).abs() < dt / 2.0 {
                let u = p.d_um_per_v * 50.0 - plant.h_um();
                let want = p.creep_gamma * u * (1.0 + t / p.creep_tau_s).log10();
                let rel = (x - u - want) / want;
                assert!(
                    rel.abs() < 5e-3,
                    "t = {t} s: creep {} µm, log law {want} µm",
                    x - u
                );
                next += 1;
            }
        }
        assert_eq!(next, checks.len());
        // Held on for 100 s more in one step: the law goes on (within 1 %, a hundredth
        // of the horizon).
        plant.hold(100.0);
        let u = p.d_um_per_v * 50.0 - plant.h_um();
        let want = p.creep_gamma * u * (1.0 + 103.0 / p.creep_tau_s).log10();
        let rel = (plant.position_um() - u - want) / want;
        assert!(rel.abs() < 1e-2, "after 103 s: {:.3} %", 100.0 * rel);
    }

    #[test]
    fn prandtl_ishlinskii_loops_are_the_size_of_bouc_wens() {
        // The paper's Fig. 3 drive: triangles of 100 ms (here three at full drive for
        // the major loop, then the decaying ones), the Prandtl–Ishlinskii preset (with
        // its creep) against the default Bouc–Wen plant, noiseless.
        let dt = 1e-5;
        let bw = noiseless(1000.0);
        let pi = PlantParams {
            amplifier_noise_v: 0.0,
            dac_bits: 32,
            ..PlantParams::preset(HysteresisModel::PrandtlIshlinskii)
        };
        let major = triangles(dt, 0.1, &[150.0; 3]);
        let (xb, xp) = (play(&bw, dt, &major), play(&pi, dt, &major));
        let (wb, wp) = (
            half_peak_width(&major, &xb, 3, 150.0),
            half_peak_width(&major, &xp, 3, 150.0),
        );
        let last = |x: &[f64]| {
            let tail = &x[2 * x.len() / 3..];
            let lo = tail.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = tail.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            (lo, hi)
        };
        let ((bl, bh), (pl, ph)) = (last(&xb), last(&xp));
        println!(
            "major loop at 75 V: Bouc–Wen {wb:.3} µm, Prandtl–Ishlinskii {wp:.3} µm ({:+.1} %); stroke {bl:.2}..{bh:.2} vs {pl:.2}..{ph:.2} µm",
            100.0 * (wp / wb - 1.0)
        );
        assert!((wp / wb - 1.0).abs() < 0.3, "{wp} vs {wb}");
        assert!((pl - bl).abs() < 1.0 && (ph - bh).abs() < 1.0);
        // The decaying triangles (150 → 25 V): each loop's width at half its peak.
        // The four largest (peaks 150 to 75 V) agree within 30 %; below that the models
        // part (Bouc–Wen's loops near 0 V are thin and, lacking Prandtl–Ishlinskii's
        // wiping-out property, not closed after one cycle; creep tilts the smallest),
        // so those are printed, not checked.
        for c in 0..6 {
            let peak = 150.0 * (1.0 - c as f64 / 6.0);
            let mut peaks = vec![150.0; 2];
            peaks.extend((0..=c).map(|k| 150.0 * (1.0 - k as f64 / 6.0)));
            let drive = triangles(dt, 0.1, &peaks);
            let n = peaks.len();
            let (b, p) = (
                half_peak_width(&drive, &play(&bw, dt, &drive), n, peak),
                half_peak_width(&drive, &play(&pi, dt, &drive), n, peak),
            );
            println!(
                "loop {c} (peak {peak:.0} V) at {:.1} V: Bouc–Wen {b:.3} µm, Prandtl–Ishlinskii {p:.3} µm ({:+.1} %)",
                peak / 2.0,
                100.0 * (p / b - 1.0)
            );
            if c <= 3 {
                assert!((p / b - 1.0).abs() < 0.3, "loop {c}: {p} vs {b}");
            }
        }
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
        let refused = |p: PlantParams| Plant::new(&p, 1e-5, 1).unwrap_err().field;
        let pi = PlantParams::preset(HysteresisModel::PrandtlIshlinskii);
        assert_eq!(
            refused(PlantParams {
                creep_gamma: -0.01,
                ..pi.clone()
            }),
            "plant.creep_gamma"
        );
        assert_eq!(
            refused(PlantParams {
                creep_tau_s: 0.0,
                ..pi.clone()
            }),
            "plant.creep_tau_s"
        );
        assert_eq!(
            refused(PlantParams {
                creep_horizon_s: 0.5,
                ..pi.clone()
            }),
            "plant.creep_horizon_s"
        );
        assert_eq!(
            refused(PlantParams {
                prandtl_ishlinskii: PrandtlIshlinskiiParams {
                    thresholds_v: vec![10.0],
                    weights: vec![1.5],
                },
                ..pi
            }),
            "plant.prandtl_ishlinskii.weights"
        );
    }
}
