//! Slow drift of the scanner: warm-up, logarithmic creep and an offset wander.
//!
//! - Warm-up moves `d` and `α` by a few percent towards their warm values with a time
//!   constant of minutes: `scale(t) = 1 + f · (1 − e^{−t/τ})`.
//! - Creep adds a position offset that grows by a fixed amount per decade of time,
//!   `c · log10(1 + t/t₀)`.
//! - Wander is an Ornstein–Uhlenbeck offset (stationary RMS `σ`, correlation time
//!   `τ_w`), advanced exactly between the instants it is asked for, from its own seed.
//!
//! Time is device time in seconds since the scanner was switched on.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use super::{ParamError, finite, non_negative, positive};

/// Parameters of the drift model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriftParams {
    /// Whether the scanner drifts at all.
    pub enabled: bool,
    /// Warm-up time constant, s.
    pub warmup_tau_s: f64,
    /// Relative change of `d` when warm (0.05 = +5 %).
    pub d_warmup_frac: f64,
    /// Relative change of `α` when warm.
    pub alpha_warmup_frac: f64,
    /// Creep offset per decade of time, µm.
    pub creep_um_per_decade: f64,
    /// Time after which creep starts to count decades, s.
    pub creep_t0_s: f64,
    /// Stationary RMS of the offset wander, µm.
    pub wander_rms_um: f64,
    /// Correlation time of the wander, s.
    pub wander_tau_s: f64,
}

impl Default for DriftParams {
    fn default() -> Self {
        Self {
            enabled: true,
            warmup_tau_s: 300.0,
            d_warmup_frac: 0.05,
            alpha_warmup_frac: -0.05,
            creep_um_per_decade: 0.1,
            creep_t0_s: 1.0,
            wander_rms_um: 0.03,
            wander_tau_s: 600.0,
        }
    }
}

impl DriftParams {
    /// Checks the parameters.
    ///
    /// # Errors
    /// The first parameter out of its range, by name.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("drift.warmup_tau_s", self.warmup_tau_s)?;
        finite("drift.d_warmup_frac", self.d_warmup_frac)?;
        if self.d_warmup_frac <= -0.5 {
            return Err(ParamError {
                field: "drift.d_warmup_frac",
                value: self.d_warmup_frac,
                expected: "above −0.5",
            });
        }
        finite("drift.alpha_warmup_frac", self.alpha_warmup_frac)?;
        if self.alpha_warmup_frac <= -1.0 {
            return Err(ParamError {
                field: "drift.alpha_warmup_frac",
                value: self.alpha_warmup_frac,
                expected: "above −1",
            });
        }
        finite("drift.creep_um_per_decade", self.creep_um_per_decade)?;
        positive("drift.creep_t0_s", self.creep_t0_s)?;
        non_negative("drift.wander_rms_um", self.wander_rms_um)?;
        positive("drift.wander_tau_s", self.wander_tau_s)
    }
}

/// The drift's effect at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftState {
    /// Multiplier on the nominal `d`.
    pub d_scale: f64,
    /// Multiplier on the nominal `α`.
    pub alpha_scale: f64,
    /// Offset added to the position, µm (creep + wander).
    pub offset_um: f64,
}

impl DriftState {
    /// No drift at all.
    pub const NONE: Self = Self {
        d_scale: 1.0,
        alpha_scale: 1.0,
        offset_um: 0.0,
    };
}

/// The drift process.
#[derive(Debug, Clone)]
pub struct Drift {
    /// The validated parameters.
    params: DriftParams,
    /// Device time of the last evaluation, s.
    last_t_s: f64,
    /// Wander at `last_t_s`, µm.
    wander_um: f64,
    /// The wander's generator.
    rng: Pcg64Mcg,
}

impl Drift {
    /// The drift process at t = 0, wander drawn from its stationary distribution.
    ///
    /// # Errors
    /// A parameter that fails [`DriftParams::validate`].
    pub fn new(params: &DriftParams, seed: u64) -> Result<Self, ParamError> {
        params.validate()?;
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let z: f64 = StandardNormal.sample(&mut rng);
        Ok(Self {
            params: params.clone(),
            last_t_s: 0.0,
            wander_um: params.wander_rms_um * z,
            rng,
        })
    }

    /// The drift at device time `t_s`. Calls must not go back in time; a call for an
    /// earlier time returns the state at the last time asked for.
    pub fn at(&mut self, t_s: f64) -> DriftState {
        let p = &self.params;
        if !p.enabled {
            return DriftState::NONE;
        }
        if t_s > self.last_t_s {
            let rho = (-(t_s - self.last_t_s) / p.wander_tau_s).exp();
            let z: f64 = StandardNormal.sample(&mut self.rng);
            self.wander_um = rho * self.wander_um + p.wander_rms_um * (1.0 - rho * rho).sqrt() * z;
            self.last_t_s = t_s;
        }
        let t = self.last_t_s;
        let warm = 1.0 - (-t / p.warmup_tau_s).exp();
        DriftState {
            d_scale: 1.0 + p.d_warmup_frac * warm,
            alpha_scale: 1.0 + p.alpha_warmup_frac * warm,
            offset_um: p.creep_um_per_decade * (1.0 + t / p.creep_t0_s).log10() + self.wander_um,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_up_follows_its_exponential() {
        let p = DriftParams {
            wander_rms_um: 0.0,
            ..DriftParams::default()
        };
        let mut d = Drift::new(&p, 3).unwrap();
        let s = d.at(300.0);
        let want = 1.0 + 0.05 * (1.0 - (-1.0f64).exp());
        assert!((s.d_scale - want).abs() < 1e-15);
        assert!((s.offset_um - 0.1 * 301f64.log10()).abs() < 1e-15);
    }

    #[test]
    fn same_seed_same_wander() {
        let p = DriftParams::default();
        let (mut a, mut b) = (Drift::new(&p, 9).unwrap(), Drift::new(&p, 9).unwrap());
        for t in [1.0, 10.0, 100.0, 1800.0] {
            assert_eq!(a.at(t), b.at(t));
        }
    }

    #[test]
    fn disabled_drift_is_none() {
        let p = DriftParams {
            enabled: false,
            ..DriftParams::default()
        };
        assert_eq!(Drift::new(&p, 1).unwrap().at(1e4), DriftState::NONE);
    }
}
