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
//! cycles and that window, still leaves each knot of a pass's error 5–10 nm off at
//! 4–10 lines/s (σ = 100 nm), as much as the whole shape left to learn at a range of
//! 1–2 µm; added as it came, it was frozen into every image line of the frame. So
//! each step's knots are shrunk by a local Wiener gain ([`shrink_to_signal`]) against
//! the noise the prescan measured, before they are added.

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

/// The variance left of white noise of unit variance after [`smooth_periodic`] twice
/// with `window` samples: the sum of the squares of the triangular kernel it makes.
pub fn twice_smoothed_variance(window: usize) -> f64 {
    let w = window.max(1) as f64;
    // Σ_{|k|<w} (w − |k|)² / w⁴ = (w² + 2 Σ_{m<w} m²) / w⁴.
    (w * w + (w - 1.0) * w * (2.0 * w - 1.0) / 3.0) / w.powi(4)
}

/// Knots on either side of a knot over which [`shrink_to_signal`] measures the step's
/// power: four smoothing windows (knots are half a window apart), so that about eight
/// independent noise samples make the estimate (half as many at a half's ends, where
/// the reach is one-sided), yet a turnaround's correction, a few windows wide, is
/// measured apart from the flat rest of the line.
pub const SHRINK_REACH_KNOTS: usize = 8;

/// A learning step's sampled part with the sensor's noise shrunk out of it: each knot
/// is scaled by `max(0, 1 − v / P)` (a local Wiener gain), where `v` is the variance
/// the sensor's noise gives one knot and `P` the step's mean square over the knots
/// within [`SHRINK_REACH_KNOTS`] of it.
///
/// Where the step is mostly noise (at a small range the shape left to learn is a few
/// nm, and the noise a knot carries, σ/√(1.5 × window) after the double smoothing,
/// is 5–10 nm at 4–10 lines/s) it adds little, so the drive does not freeze one
/// pass's noise into every image line; where the step stands well above the noise
/// (the turnarounds at fast lines, the first pass's shape at a large range) it adds
/// nearly all of itself. What a shrunk step leaves, the next pass measures again; the
/// noise a step lets through is measured again below the noise too and mostly shrunk
/// again, so over many steps (frame after carried frame) it settles at about 0.6 of
/// one pass's, where a step that added everything leaves one whole pass's.
///
/// `v` is taken as the smoothed noise's variance, [`twice_smoothed_variance`]; the
/// knots of [`residual_knots`] also have the polynomial step subtracted, fitted from
/// the same noise, which leaves them 0.85–0.92 v mid-line and 0.4–0.7 v on the few
/// knots next to a turnaround (order 5, 10 and 40 lines/s), and 1.1–1.5 v on the
/// turnaround's own knot, whose smoothing reaches across into the other half: next
/// to a turnaround the step is shrunk somewhat more than the Wiener gain would, and
/// learned over more passes. An exact `v` per knot (from the basis's `Q` and the
/// continuity constraint) is left undone. It assumes the
/// sensor's noise is white, as the prescan's estimate of σ does.
/// A `knot_variance` that is not positive (no noise known) keeps the step as it is.
pub fn shrink_to_signal(step: &mut Correction, knot_variance: f64) {
    if knot_variance.is_nan() || knot_variance <= 0.0 {
        return;
    }
    for half in [&mut step.forward, &mut step.backward] {
        let n = half.len();
        let power: Vec<f64> = (0..n)
            .map(|i| {
                let (a, b) = (
                    i.saturating_sub(SHRINK_REACH_KNOTS),
                    (i + SHRINK_REACH_KNOTS + 1).min(n),
                );
                half[a..b].iter().map(|x| x * x).sum::<f64>() / (b - a) as f64
            })
            .collect();
        for (x, p) in half.iter_mut().zip(power) {
            // A NaN step leaves a NaN power over its reach, and those knots unshrunk:
            // the drive's range check refuses the NaN.
            *x *= if p > 0.0 {
                (1.0 - knot_variance / p).max(0.0)
            } else {
                1.0
            };
        }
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

    /// White noise of σ, smoothed twice by `window` and sampled at `knots` knots
    /// half a window apart, as [`residual_knots`] samples a learning pass's error.
    fn noise_knots(seed: u64, sigma: f64, window: usize, knots: usize) -> Vec<f64> {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let normal = Normal::new(0.0, sigma).unwrap();
        let n = knots * window / 2;
        let x: Vec<f64> = (0..n).map(|_| normal.sample(&mut rng)).collect();
        let s = smooth_periodic(&smooth_periodic(&x, window), window);
        (0..knots).map(|i| s[i * window / 2]).collect()
    }

    fn rms(x: &[f64]) -> f64 {
        (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
    }

    #[test]
    fn the_twice_smoothed_variance_is_the_kernels_squared_norm() {
        // The oracle: smooth a unit impulse twice and sum the squares of what comes out.
        for window in [1, 2, 3, 7, 50, 3125] {
            let mut impulse = vec![0.0; 4 * window + 8];
            impulse[2 * window] = 1.0;
            let kernel = smooth_periodic(&smooth_periodic(&impulse, window), window);
            let norm: f64 = kernel.iter().map(|k| k * k).sum();
            let formula = twice_smoothed_variance(window);
            assert!(
                (formula - norm).abs() < 1e-12 * norm.max(1.0),
                "window {window}: {formula} vs {norm}"
            );
        }
    }

    #[test]
    fn noise_alone_is_shrunk_out_and_a_turnarounds_correction_is_kept() {
        let (sigma, window, knots) = (1.0, 50, 128);
        let v = sigma * sigma * twice_smoothed_variance(window);
        // Pure noise: over 20 seeds, a third of it is added (a ninth of its power),
        // at most 60 %.
        let mut ratios = Vec::new();
        for seed in 0..20 {
            let noise = noise_knots(seed, sigma, window, knots);
            let before = rms(&noise);
            assert!(
                (before / v.sqrt() - 1.0).abs() < 0.35,
                "{before} vs {}",
                v.sqrt()
            );
            let mut step = Correction {
                forward: noise.clone(),
                backward: noise_knots(seed + 100, sigma, window, knots),
            };
            shrink_to_signal(&mut step, v);
            let after = rms(&step.forward).max(rms(&step.backward));
            assert!(after < 0.6 * before, "seed {seed}: {after} of {before}");
            ratios.push(after / before);
        }
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        assert!(mean < 0.45, "{ratios:?}");
        // A turnaround's correction 10 noise σ high and a few windows wide, on the
        // same noise: it is kept to within 5 %, while the flat rest is shrunk to a
        // third, as noise alone.
        let bump = |i: usize| 10.0 * v.sqrt() * (-((i as f64 - 6.0) / 4.0).powi(2)).exp();
        let noise = noise_knots(7, sigma, window, knots);
        let mut step = Correction {
            forward: (0..knots).map(|i| bump(i) + noise[i]).collect(),
            backward: (0..knots).map(bump).collect(),
        };
        let clean = step.backward.clone();
        shrink_to_signal(&mut step, v);
        let kept_peak = step.forward[6] / bump(6);
        assert!(
            (kept_peak - 1.0).abs() < 0.05 + noise[6].abs() / bump(6),
            "{kept_peak}"
        );
        assert!(
            rms(&step.forward[40..]) < 0.5 * rms(&noise[40..]),
            "flat part: {} of {}",
            rms(&step.forward[40..]),
            rms(&noise[40..])
        );
        // Without noise, the same correction is kept within 10 %, knot for knot, where
        // it stands above the noise (it is measured against its neighbours' power).
        for (i, (a, b)) in step.backward.iter().zip(&clean).enumerate() {
            if b.abs() > 3.0 * v.sqrt() {
                assert!((a / b - 1.0).abs() < 0.1, "knot {i}: {a} vs {b}");
            }
        }
        // No noise known: the step is kept as it is.
        let mut same = Correction {
            forward: noise.clone(),
            backward: noise.clone(),
        };
        shrink_to_signal(&mut same, 0.0);
        shrink_to_signal(&mut same, f64::NAN);
        assert_eq!(same.forward, noise);
    }

    #[test]
    fn noise_let_through_settles_below_one_pass_of_it_over_many_steps() {
        // A scanner that needs no correction, learned step after step (frame after
        // frame, carried): each pass measures what the correction has become plus
        // fresh noise, and the shrunk step adds it. What a step lets through is
        // measured again below the noise and mostly shrunk again, so it walks up
        // over the steps; it settles below a whole pass's noise, which a step that
        // added everything would leave (measured, the larger half: 0.46 σ_k after one
        // step, 0.45–0.74 over 40 steps, 0.57 on average).
        let (sigma, window, knots) = (1.0, 50, 128);
        let v = sigma * sigma * twice_smoothed_variance(window);
        let mut c = Correction::zero(knots);
        let mut levels = Vec::new();
        for step in 0..40 {
            let measured = |c: &[f64], seed: u64| -> Vec<f64> {
                let noise = noise_knots(seed, sigma, window, knots);
                c.iter().zip(noise).map(|(c, n)| -c + n).collect()
            };
            let mut d = Correction {
                forward: measured(&c.forward, 1000 + step),
                backward: measured(&c.backward, 2000 + step),
            };
            shrink_to_signal(&mut d, v);
            for (c, d) in c.forward.iter_mut().zip(&d.forward) {
                *c += d;
            }
            for (c, d) in c.backward.iter_mut().zip(&d.backward) {
                *c += d;
            }
            levels.push(rms(&c.forward).max(rms(&c.backward)) / v.sqrt());
        }
        assert!(levels[0] < 0.6, "{levels:?}");
        assert!(levels.iter().all(|l| *l < 0.8), "{levels:?}");
        let settled = levels[10..].iter().sum::<f64>() / 30.0;
        assert!(settled < 0.65, "{levels:?}");
    }
}
