//! Refinement: learning iterations that correct the fitted drive open-loop.
//!
//! The prescan's fit reproduces the closed loop's *average* drive, but the closed loop
//! itself tracked with an error, and the open-loop scanner meets a slightly different
//! hysteresis history than the noisy closed loop did. One learning iteration runs the
//! fitted drive open-loop with the sensor on for a few line periods, averages the
//! position error `e = reference − measured` phase by phase (sensor noise averages
//! out), and adds `gain · e` to the drive — projected onto the same polynomial basis,
//! order and continuity as the fit, so the correction is as smooth as the fit and the
//! sensor's noise never reaches the imaging drive.
//!
//! The gain is `learning_gain / s`, where `s` (µm/V) is the fit's average slope: the
//! scan range over the forward drive's span. Since the local slope of a hysteretic
//! scanner is between about half and all of `d`, a learning gain of 1 converges.

use serde::{Deserialize, Serialize};

use super::fit::{Fit, FitBasis, FitError};
use super::prescan::AveragedCycle;
use crate::control::Half;

/// How the fit is refined.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineSettings {
    /// Learning iterations after the fit (0 = none).
    pub iterations: usize,
    /// Line periods run per iteration, the settling ones included.
    pub cycles: usize,
    /// Leading periods of each iteration left out of the average (the hysteresis
    /// settles into the new drive's periodic state).
    pub settle_cycles: usize,
    /// Fraction of the measured error corrected per iteration.
    pub learning_gain: f64,
}

impl Default for RefineSettings {
    fn default() -> Self {
        Self {
            iterations: 2,
            cycles: 3,
            settle_cycles: 1,
            learning_gain: 1.0,
        }
    }
}

/// The fit's average slope, µm/V: `range_um` over the forward drive's span.
pub fn sensitivity_um_per_v(fit: &Fit, range_um: f64) -> f64 {
    let span = fit.forward.eval(1.0) - fit.forward.eval(-1.0);
    range_um / span
}

/// One learning step: `fit` corrected by `error_um` (averaged `reference − measured`
/// over both halves, µm) with gain `learning_gain / sensitivity`.
///
/// # Errors
/// [`FitError::Length`] when the error's halves do not match the basis,
/// [`FitError::Degenerate`] when the fit's forward drive does not rise.
pub fn refine(
    basis: &FitBasis,
    fit: &Fit,
    error_um: &AveragedCycle,
    range_um: f64,
    learning_gain: f64,
) -> Result<Fit, FitError> {
    let sensitivity = sensitivity_um_per_v(fit, range_um);
    if !(sensitivity.is_finite() && sensitivity > 0.0) {
        // A flat or reversed forward drive: no gain can be derived from it.
        return Err(FitError::Degenerate(format!(
            "the forward drive spans {:.3} V; refinement needs a drive that rises over the forward half",
            fit.forward.eval(1.0) - fit.forward.eval(-1.0)
        )));
    }
    let gain = learning_gain / sensitivity;
    let scaled = AveragedCycle {
        forward: error_um.forward.iter().map(|e| gain * e).collect(),
        backward: error_um.backward.iter().map(|e| gain * e).collect(),
        cycles_used: error_um.cycles_used,
    };
    let correction = basis.fit_like(&scaled, fit)?;
    let add = |half: Half| {
        let mut c = fit.half(half).coefficients.clone();
        for (ci, di) in c.iter_mut().zip(&correction.half(half).coefficients) {
            *ci += di;
        }
        super::fit::Polynomial { coefficients: c }
    };
    Ok(Fit {
        forward: add(Half::Forward),
        backward: add(Half::Backward),
        continuous: fit.continuous,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::postfit::fit::Polynomial;

    #[test]
    fn a_linear_scanner_is_corrected_in_one_step() {
        // A linear scanner with an offset: the measured error is constant, and one
        // step with gain 1 removes all of it because the sensitivity (18 µm over a
        // 180 V span = 0.1 µm/V) is exact.
        let m = 1000;
        let basis = FitBasis::new(m);
        let range = 18.0;
        let fit = Fit {
            forward: Polynomial {
                coefficients: vec![100.0, 90.0, 0.0, 0.0, 0.0],
            },
            backward: Polynomial {
                coefficients: vec![100.0, -90.0, 0.0, 0.0, 0.0],
            },
            continuous: false,
        };
        // Wanted: x = 10 ± 9u. The scanner is x = 0.1·v − 1, so the drive must be
        // 10 V higher everywhere than the fit's 100 ± 90u.
        let u = |j: usize| 2.0 * j as f64 / m as f64 - 1.0;
        let err = |p: &Polynomial, dir: f64| -> Vec<f64> {
            (0..m)
                .map(|j| (10.0 + dir * 9.0 * u(j)) - (0.1 * p.eval(u(j)) - 1.0))
                .collect()
        };
        let e = AveragedCycle {
            forward: err(&fit.forward, 1.0),
            backward: err(&fit.backward, -1.0),
            cycles_used: 2,
        };
        let better = refine(&basis, &fit, &e, range, 1.0).unwrap();
        assert!((better.forward.coefficients[0] - 110.0).abs() < 1e-9);
        assert!((better.forward.coefficients[1] - 90.0).abs() < 1e-9);
        assert!((better.backward.coefficients[0] - 110.0).abs() < 1e-9);
    }
}
