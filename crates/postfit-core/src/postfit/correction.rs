//! The learned correction that the fit's polynomials cannot carry.
//!
//! The fit is the paper's polynomial per half line, and the refinement corrects those
//! polynomials first. What is left, mostly the error just after each turnaround at fast
//! line rates (the scanner's resonance rings, the hysteresis turns), needs more than
//! six coefficients. So each learning step also keeps the part of the smoothed error
//! the polynomials did not take up, as a table of values at equally spaced knots of
//! `u ∈ [−1, 1]` per half, linearly interpolated between them and added to the
//! polynomial drive.
//!
//! The correction is as smooth as the error it learns from: the error is smoothed
//! twice by a centred moving average ([`super::tracking::smooth_periodic`]) of
//! [`correction_window`] samples, at least one resonance period of the scanner (a
//! window shorter than that lets the learning feed the resonance: it diverges), and
//! the knots are half a window apart. The sensor's noise, averaged over the learning
//! cycles and that window, leaves it at a few nm.

use serde::{Deserialize, Serialize};

use super::fit::Fit;
use super::prescan::AveragedCycle;
use super::tracking::smooth_periodic;
use crate::control::{Half, ScanLine};

/// Most knots per half line.
pub const MAX_KNOTS: usize = 256;

/// Fewest knots per half line.
pub const MIN_KNOTS: usize = 8;

/// The correction's smoothing window, samples: `window_s` of the sample rate, and at
/// least a 64th of a half line.
pub fn correction_window(half_samples: usize, sample_rate_hz: f64, window_s: f64) -> usize {
    ((window_s * sample_rate_hz).round() as usize)
        .max(half_samples / 64)
        .clamp(1, half_samples.max(1))
}

/// Knots per half line for a smoothing window: two a window, within
/// [`MIN_KNOTS`]..=[`MAX_KNOTS`].
pub fn knots_for(half_samples: usize, window: usize) -> usize {
    (2 * half_samples / window.max(1)).clamp(MIN_KNOTS, MAX_KNOTS)
}

/// A drive correction per half line, V at equally spaced knots of `u`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Correction {
    /// The forward half's values, V, at `u_i = −1 + 2i/(n − 1)`.
    pub forward: Vec<f64>,
    /// The backward half's values, V.
    pub backward: Vec<f64>,
}

impl Correction {
    /// No correction, on `knots` knots per half.
    pub fn zero(knots: usize) -> Self {
        Self {
            forward: vec![0.0; knots.max(2)],
            backward: vec![0.0; knots.max(2)],
        }
    }

    /// The knots of `half`.
    pub fn half(&self, half: Half) -> &[f64] {
        match half {
            Half::Forward => &self.forward,
            Half::Backward => &self.backward,
        }
    }

    /// The correction of `half` at `u ∈ [−1, 1]`, V (linear between knots).
    pub fn eval(&self, half: Half, u: f64) -> f64 {
        interpolate(self.half(half), u)
    }

    /// RMS of the knots of both halves, V: how much the polynomials were corrected.
    pub fn rms_v(&self) -> f64 {
        let n = (self.forward.len() + self.backward.len()).max(1) as f64;
        (self
            .forward
            .iter()
            .chain(&self.backward)
            .map(|v| v * v)
            .sum::<f64>()
            / n)
            .sqrt()
    }

    /// Whether every knot is finite.
    pub fn is_finite(&self) -> bool {
        self.forward
            .iter()
            .chain(&self.backward)
            .all(|v| v.is_finite())
    }

    /// Adds the correction to a one-line drive table of `line` (forward then backward).
    pub fn add_to(&self, table: &mut [f64], line: &ScanLine) {
        for (k, v) in table.iter_mut().enumerate() {
            let (half, j) = line.locate(k);
            *v += self.eval(half, line.phase(j));
        }
    }
}

/// The one-line drive table of `fit` with `correction` added (when there is one), V.
pub fn drive_line(fit: &Fit, correction: Option<&Correction>, line: &ScanLine) -> Vec<f64> {
    let mut table = fit.drive_line(line);
    if let Some(c) = correction {
        c.add_to(&mut table, line);
    }
    table
}

/// Linear interpolation of equally spaced `knots` over `u ∈ [−1, 1]`.
fn interpolate(knots: &[f64], u: f64) -> f64 {
    let n = knots.len();
    if n == 0 {
        return 0.0;
    }
    if n == 1 {
        return knots[0];
    }
    let x = ((u + 1.0) / 2.0 * (n - 1) as f64).clamp(0.0, (n - 1) as f64);
    let i = (x.floor() as usize).min(n - 2);
    let f = x - i as f64;
    knots[i] * (1.0 - f) + knots[i + 1] * f
}

/// The smoothed signal of a whole line (forward then backward), the part `fitted`
/// explains removed, sampled at `knots` per half: what a learning step adds to the
/// correction, V.
///
/// `signal` is the wanted change of drive per sample (the error times the learning
/// gain, V); `fitted` is the polynomial change the step already makes from it.
pub fn residual_knots(
    signal: &AveragedCycle,
    fitted: &Fit,
    line: &ScanLine,
    window: usize,
    knots: usize,
) -> Correction {
    let whole: Vec<f64> = signal
        .forward
        .iter()
        .chain(&signal.backward)
        .copied()
        .collect();
    let smoothed = smooth_periodic(&smooth_periodic(&whole, window), window);
    let half = line.half_samples();
    let sample = |h: Half, offset: usize| -> Vec<f64> {
        let p = fitted.half(h);
        (0..knots)
            .map(|i| {
                let u = -1.0 + 2.0 * i as f64 / (knots - 1) as f64;
                // The sample nearest the knot (u_j = 2j/half − 1).
                let j = (((u + 1.0) / 2.0 * half as f64).round() as usize).min(half - 1);
                smoothed[offset + j] - p.eval(u)
            })
            .collect()
    };
    Correction {
        forward: sample(Half::Forward, 0),
        backward: sample(Half::Backward, half),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_is_linear_between_knots_and_exact_on_them() {
        let c = Correction {
            forward: vec![0.0, 1.0, 4.0],
            backward: vec![2.0, 2.0],
        };
        assert_eq!(c.eval(Half::Forward, -1.0), 0.0);
        assert_eq!(c.eval(Half::Forward, 0.0), 1.0);
        assert_eq!(c.eval(Half::Forward, 1.0), 4.0);
        assert!((c.eval(Half::Forward, 0.5) - 2.5).abs() < 1e-12);
        assert_eq!(c.eval(Half::Backward, 0.3), 2.0);
    }

    #[test]
    fn windows_and_knots_follow_the_line() {
        // 20 lines/s at 100 kHz: 2500 samples a half, a 0.5 ms window = 50 samples.
        assert_eq!(correction_window(2500, 1e5, 5e-4), 50);
        assert_eq!(knots_for(2500, 50), 100);
        // 0.25 lines/s: the 64th of a half (3125 samples) wins, knots capped.
        assert_eq!(correction_window(200_000, 1e5, 5e-4), 3125);
        assert_eq!(knots_for(200_000, 3125), 128);
        assert_eq!(knots_for(100, 100), MIN_KNOTS);
    }
}
