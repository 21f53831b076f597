//! Refinement: learning iterations that correct the fitted drive open-loop.
//!
//! The prescan's fit reproduces the closed loop's *average* drive, but the closed loop
//! itself tracked with an error, and the open-loop scanner meets a slightly different
//! hysteresis history than the noisy closed loop did. One learning iteration runs the
//! fitted drive open-loop with the sensor on for a few line periods, averages the
//! position error `e = reference − measured` phase by phase (sensor noise averages
//! out), and adds `gain · e` to the drive — projected onto the same polynomial basis,
//! order and continuity as the fit, so the correction is as smooth as the fit — and
//! keeps what the polynomials cannot take up as a sampled correction
//! ([`super::correction`]), each knot learning as a Kalman filter does against the
//! sensor's noise. The polynomials' shape (their orthonormal components from order
//! 2) learns the same way, component by component, its uncertainty kept with the
//! sampled correction; offset and slope are taken whole (without a sampled
//! correction, `correction_window_s = 0`, the polynomials take each step whole).
//! The sensor's noise reaches the imaging drive only as the little of it the steps
//! keep: the last step's offset and slope, σ·√(2 / half) (1.4 nm at 10 lines/s, which
//! the frame's drift tracking measures again line by line), and what the shape's
//! components and the knots took of each pass's, which they average over the passes
//! (a whole polynomial step left σ·√((order − 1) / half) of shape, 2.8 nm at 10
//! lines/s, in the drive).
//!
//! The gain is `learning_gain / s`, where `s` (µm/V) is the fit's average slope: the
//! scan range over the forward drive's span. Since the local slope of a hysteretic
//! scanner is between about half and all of `d`, a learning gain of 1 converges.

use serde::{Deserialize, Serialize};

use super::correction::{
    Correction, KnotVariance, kalman_share, knots_for, learn_step, residual_knots,
    twice_smoothed_variance,
};
use super::fit::{Fit, FitBasis, FitError};
use super::prescan::AveragedCycle;
use crate::control::ScanLine;

/// How the fit is refined.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineSettings {
    /// Most learning iterations after the fit (0 = none); the refinement stops
    /// earlier once it has converged ([`Convergence`]).
    pub iterations: usize,
    /// Line periods run by an iteration that settles, the settling ones included.
    /// The daemon settles the first pass after a prescan, or after a carried drive
    /// was dropped; each pass after that runs the rest only, its drive ramped in
    /// from the last pass's ([`super::sequence::LearningSequence::entered_from`]).
    pub cycles: usize,
    /// Leading periods of an iteration that settles left out of the average (the
    /// hysteresis settles into the new drive's periodic state).
    pub settle_cycles: usize,
    /// Fraction of the measured error corrected per iteration.
    pub learning_gain: f64,
    /// Smoothing window of the sampled correction, s (at least one resonance period
    /// of the scanner: [`super::correction`]); 0 learns only the polynomials.
    pub correction_window_s: f64,
}

impl Default for RefineSettings {
    fn default() -> Self {
        Self {
            iterations: 8,
            cycles: 2,
            settle_cycles: 1,
            learning_gain: 1.0,
            correction_window_s: 5e-4,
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
    let (scaled, _) = scaled_error(fit, error_um, range_um, learning_gain)?;
    let change = basis.fit_like(&scaled, fit)?;
    Ok(Fit {
        forward: sum(&fit.forward, &change.forward),
        backward: sum(&fit.backward, &change.backward),
        continuous: fit.continuous,
    })
}

/// `error_um` times the learning step's gain, `learning_gain / s` (V per µm; `s`
/// the fit's average slope, [`sensitivity_um_per_v`]), and that gain.
///
/// # Errors
/// [`FitError::Degenerate`] when the fit's forward drive does not rise.
fn scaled_error(
    fit: &Fit,
    error_um: &AveragedCycle,
    range_um: f64,
    learning_gain: f64,
) -> Result<(AveragedCycle, f64), FitError> {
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
    Ok((scaled, gain))
}

/// One learning step of the whole drive: the polynomials corrected as [`refine`]
/// does, their shape by the share `shape_step` gives each component, and what the
/// whole polynomial step could not take up of the smoothed error added to the
/// sampled correction ([`super::correction`]), which starts from zero when there is
/// none, knot by knot by how uncertain each knot still is against the sensor's noise
/// ([`learn_step`]): `noise_um` is
/// the noise of one sample of `error_um` (the sensor's σ over the square root of the
/// cycles averaged; 0 when none is known). A `window` of 0 samples keeps the
/// correction as it is, and the polynomials take the whole step (there is no
/// correction to keep their shape's uncertainty in).
///
/// # Errors
/// As [`refine`].
pub fn refine_drive(
    basis: &FitBasis,
    (fit, correction): (&Fit, Option<&Correction>),
    error_um: &AveragedCycle,
    line: &ScanLine,
    learning_gain: f64,
    window: usize,
    noise_um: f64,
) -> Result<(Fit, Option<Correction>), FitError> {
    if window == 0 {
        let better = refine(basis, fit, error_um, line.range_um(), learning_gain)?;
        return Ok((better, correction.cloned()));
    }
    let (scaled, gain) = scaled_error(fit, error_um, line.range_um(), learning_gain)?;
    // The step's components along the fit's basis, and the whole polynomial step
    // they make (as `refine` takes it).
    let components = basis.components(&scaled, fit.order())?;
    let change = basis.from_components(&components, fit.continuous);
    let knots = correction.map_or_else(
        || knots_for(line.half_samples(), window),
        |c| c.forward.len(),
    );
    // The knots learn what the whole polynomial step leaves, whatever share of it
    // the polynomials take.
    let step = residual_knots(&scaled, &change, line, window, knots);
    // The noise of one knot: the error's per-sample noise, scaled and smoothed as
    // the step was.
    let sample_variance = (gain * noise_um).powi(2);
    let knot_variance = sample_variance * twice_smoothed_variance(window);
    let mut next = learn_step(correction, &step, knot_variance);
    // The polynomials' shape learns as the knots do, component by orthonormal
    // component, each as noisy as one sample.
    let prior = correction.and_then(|c| c.shape_uncertainty.as_ref());
    let (taken, shape_uncertainty) = shape_step(components, prior, sample_variance);
    next.shape_uncertainty = shape_uncertainty;
    let taken = basis.from_components(&taken, fit.continuous);
    let learned = Fit {
        forward: sum(&fit.forward, &taken.forward),
        backward: sum(&fit.backward, &taken.backward),
        continuous: fit.continuous,
    };
    Ok((learned, Some(next)))
}

/// The components of a polynomial step from this one on are its shape; the lower
/// ones (offset and slope) are taken whole.
const SHAPE_FROM: usize = 2;

/// The share of a polynomial step's `components` ([`FitBasis::components`], per
/// half) that the drive takes, and how uncertain each component is left (0 for
/// offset and slope, which keep none): offset and slope whole (drift moves them
/// from pass to pass, and the frame's tracking is judged against them; on a
/// continuous fit the continuity's projection then spreads what the shape's share
/// leaves at the turnarounds over all the coefficients); the shape's components by
/// [`learn_step`]'s rule, against the noise variance `v` of one component, the step's power the mean square of the
/// half's shape components (as a knot's is its neighbours'). So a shape the sensor
/// measures well above its noise is taken at once, and one at the noise is averaged
/// over the passes (and carried frames) that follow, where each step taken whole
/// would leave one pass's noise in the drive (σ·√(4 / half) over a half line of
/// order 5: 2.8 nm at 10 lines/s). `v` not a positive number (no noise known): the
/// whole step, the uncertainty unknown.
fn shape_step(
    mut components: [Vec<f64>; 2],
    prior: Option<&KnotVariance>,
    v: f64,
) -> ([Vec<f64>; 2], Option<KnotVariance>) {
    if !(v.is_finite() && v > 0.0) {
        return (components, None);
    }
    let learn = |c: &mut [f64], prior: Option<&[f64]>| -> Vec<f64> {
        let prior = prior.filter(|u| u.len() == c.len());
        let shape = &c[SHAPE_FROM.min(c.len())..];
        let power = shape.iter().map(|x| x * x).sum::<f64>() / shape.len().max(1) as f64;
        c.iter_mut()
            .enumerate()
            .map(|(k, x)| {
                if k < SHAPE_FROM {
                    return 0.0;
                }
                let (share, left) = kalman_share(prior.map(|u| u[k]), power, v);
                *x *= share;
                left
            })
            .collect()
    };
    let [forward, backward] = &mut components;
    let uncertainty = KnotVariance {
        forward: learn(forward, prior.map(|p| &p.forward[..])),
        backward: learn(backward, prior.map(|p| &p.backward[..])),
    };
    (components, Some(uncertainty))
}

/// `a + b`, coefficient by coefficient (the shorter one padded with zeros).
fn sum(a: &super::fit::Polynomial, b: &super::fit::Polynomial) -> super::fit::Polynomial {
    let n = a.coefficients.len().max(b.coefficients.len());
    let at = |p: &super::fit::Polynomial, k: usize| p.coefficients.get(k).copied().unwrap_or(0.0);
    super::fit::Polynomial {
        coefficients: (0..n).map(|k| at(a, k) + at(b, k)).collect(),
    }
}

/// A refinement whose measured error is within this many noise floors has reached
/// what the sensor can tell: the measurement is `√(error² + floor²)`, so at 1.2
/// floors the scanner's own error is two thirds of a floor. At 1.5 (its own error
/// one floor) the small ranges from 10 lines/s stopped with the error the image then
/// showed still at the floor (8 nm at 1 µm); 1.2 spends a pass or two more there,
/// within the first frame's 5 % (BENCHMARKS.md, "a refinement that stops nearer its
/// floor"); 1.0 measured no better.
pub const STOP_FLOORS: f64 = 1.2;

/// Two rises in a row diverge when they leave the error above this many times the
/// best: a learning loop that has gone unstable grows geometrically, while one that
/// has converged wobbles by the noise and the drift of its measurement.
pub const DIVERGED_FACTOR: f64 = 2.0;

/// An error that no longer falls by at least this fraction of the best so far has
/// stopped improving.
pub const MIN_IMPROVEMENT: f64 = 0.15;

/// What the stopping rule makes of the error measured after an iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Go on learning.
    Continue,
    /// Stop: the error reached the noise floor it is measured through.
    AtNoiseFloor,
    /// Stop: the error fell by less than [`MIN_IMPROVEMENT`] of the best, twice in a
    /// row (a rise counting as one).
    StoppedImproving,
    /// Fail: the error grew over two iterations in a row, to more than
    /// [`DIVERGED_FACTOR`] times the best.
    Diverged {
        /// The iteration (1-based) whose error was the second rise.
        iteration: usize,
        /// The errors of the three iterations, the oldest first, µm.
        errors_um: [f64; 3],
    },
}

/// The stopping rule of a refinement: fed the error measured of each drive in turn
/// (the prescan's fit first), it says when to stop; the drive to keep is the best.
///
/// - an error within [`STOP_FLOORS`] noise floors is as good as the sensor can
///   tell: stop;
/// - an error below the last one that fell by less than [`MIN_IMPROVEMENT`] of the
///   best so far has converged, if the pass before it did not improve either (a
///   rise included): stop. One such pass goes on, near the floor too: a refinement
///   far above it can stall for a pass and then fall again (over 18 µm at 10
///   lines/s, seed 2: 114 → 42.2 → 36.1 → 11.9 nm), and near it a pass cannot show
///   the 15 % that the learning still makes, since the shape's components and the
///   knots average each pass's noise (their Kalman share). One stall within 3
///   floors stopped refinements a pass or two short: Bouc–Wen at 2 µm and 10
///   lines/s measured 10.7 nm through an 8 nm floor and imaged 5.87 nm, two passes
///   more 4.68 nm (BENCHMARKS.md, the thirteenth session's "Two stalls to stop");
/// - a pass back below the best after a rise goes on, however little below: the
///   learning is recovering from a step it overshot with (a scanner answers a
///   shift of its whole loop by more than the fit's average slope), not stalling a
///   second time. Counted as a stall, it stopped a refinement at 62.5 nm through an
///   11 nm floor (Bouc–Wen, 2 µm at 40 lines/s, seed 2: 70.9 → 105.3 → 62.5 nm; two
///   passes more, 25.0);
/// - an error above the last one goes on once (one rise can be the hysteresis
///   settling into the new drive); a second rise in a row stops, and fails (it
///   diverges) when it leaves the error more than [`DIVERGED_FACTOR`] times the best
///   and above what is acceptable (an error the gate would pass that wobbles with
///   the drift of its measurement is not a learning loop gone unstable).
///
/// An error that stopped improving above `acceptable_um` (the gate the refinement's
/// end must pass) goes on learning instead, until the iterations run out: a slow
/// start is not a reason to stop short.
#[derive(Debug, Clone, PartialEq)]
pub struct Convergence {
    /// Every error measured, in order, µm.
    errors_um: Vec<f64>,
    /// Below this error, stopping for want of improvement is allowed, µm.
    acceptable_um: f64,
}

impl Default for Convergence {
    fn default() -> Self {
        Self::new()
    }
}

impl Convergence {
    /// A rule that has seen nothing, and stops for want of improvement at any error.
    pub fn new() -> Self {
        Self::with_acceptable(f64::INFINITY)
    }

    /// A rule that stops for want of improvement only at or below `acceptable_um`.
    pub fn with_acceptable(acceptable_um: f64) -> Self {
        Self {
            errors_um: Vec::new(),
            acceptable_um,
        }
    }

    /// The errors measured so far, in order, µm.
    pub fn errors_um(&self) -> &[f64] {
        &self.errors_um
    }

    /// The index of the lowest error measured (the best drive), if any.
    pub fn best(&self) -> Option<usize> {
        (0..self.errors_um.len()).min_by(|&a, &b| self.errors_um[a].total_cmp(&self.errors_um[b]))
    }

    /// Records the error of the next drive, measured through `noise_floor_um`, and
    /// judges it.
    pub fn push(&mut self, error_um: f64, noise_floor_um: f64) -> Verdict {
        let best_before = self.best().map(|i| self.errors_um[i]);
        self.errors_um.push(error_um);
        let e = &self.errors_um;
        let n = e.len();
        if n >= 3 && e[n - 1] > e[n - 2] && e[n - 2] > e[n - 3] {
            if best_before.is_some_and(|best| e[n - 1] > DIVERGED_FACTOR * best)
                && e[n - 1] > self.acceptable_um
            {
                return Verdict::Diverged {
                    iteration: n - 1,
                    errors_um: [e[n - 3], e[n - 2], e[n - 1]],
                };
            }
            if error_um <= self.acceptable_um {
                return Verdict::StoppedImproving;
            }
            return Verdict::Continue;
        }
        if error_um <= STOP_FLOORS * noise_floor_um {
            return Verdict::AtNoiseFloor;
        }
        if n >= 2 && error_um > e[n - 2] {
            return Verdict::Continue;
        }
        let stalled = |i: usize| {
            e[..i]
                .iter()
                .copied()
                .reduce(f64::min)
                .is_some_and(|best| e[i] > (1.0 - MIN_IMPROVEMENT) * best)
        };
        // A pass back below the best after a rise is the learning recovering from
        // the step it overshot with, not a second stall.
        let recovered = n >= 3 && e[n - 2] > e[n - 3] && best_before.is_some_and(|b| error_um < b);
        match best_before {
            Some(best)
                if error_um > (1.0 - MIN_IMPROVEMENT) * best && error_um <= self.acceptable_um =>
            {
                if stalled(n - 2) && !recovered {
                    Verdict::StoppedImproving
                } else {
                    Verdict::Continue
                }
            }
            _ => Verdict::Continue,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::postfit::fit::Polynomial;

    #[test]
    fn the_stopping_rule_on_known_error_sequences() {
        // Geometric convergence to a floor of 10 nm, measured through a 1 nm floor.
        let mut rule = Convergence::new();
        // Far above the floor (19 floors) one stalled pass goes on, two stop.
        let seq = [1.0, 0.3, 0.1, 0.04, 0.02, 0.019, 0.0185];
        let verdicts: Vec<Verdict> = seq.iter().map(|&e| rule.push(e, 0.001)).collect();
        assert!(
            verdicts[..6].iter().all(|v| *v == Verdict::Continue),
            "{verdicts:?}"
        );
        assert_eq!(verdicts[6], Verdict::StoppedImproving);
        assert_eq!(rule.best(), Some(6));
        // Near the floor too (within 3 floors), one stalled pass goes on; a second
        // stops, and the best is kept.
        let mut rule = Convergence::new();
        let verdicts: Vec<Verdict> = [1.0, 0.3, 0.1, 0.04, 0.02, 0.019, 0.0188]
            .iter()
            .map(|&e| rule.push(e, 0.007))
            .collect();
        assert_eq!(verdicts[5], Verdict::Continue, "{verdicts:?}");
        assert_eq!(verdicts[6], Verdict::StoppedImproving, "{verdicts:?}");
        assert_eq!(rule.best(), Some(6));
        // A stall, then a pass that improves, then a stall again: the stalls are not
        // in a row, and it goes on.
        let mut rule = Convergence::new();
        let verdicts: Vec<Verdict> = [1.0, 0.3, 0.1, 0.095, 0.05, 0.048]
            .iter()
            .map(|&e| rule.push(e, 0.007))
            .collect();
        assert!(
            verdicts.iter().all(|v| *v == Verdict::Continue),
            "{verdicts:?}"
        );
        // The stall the seed-2 envelope met: 42.2 → 36.1 nm through an 8 nm floor goes
        // on (the next pass measured 11.9).
        let mut rule = Convergence::new();
        rule.push(0.114, 0.008);
        rule.push(0.0422, 0.008);
        assert_eq!(rule.push(0.0361, 0.008), Verdict::Continue);
        assert_eq!(rule.push(0.0119, 0.008), Verdict::Continue);
        // A rise, then a pass back below the best, if by less than 15 %, is the
        // learning recovering from a step it overshot with: it goes on (seed 2, 2 µm
        // at 40 lines/s: 533.6 → 70.9 → 105.3 → 62.5, then 26.2 and 25.0 nm).
        let mut rule = Convergence::with_acceptable(0.1);
        for e in [0.5336, 0.0709, 0.1053] {
            assert_eq!(rule.push(e, 0.011), Verdict::Continue);
        }
        assert_eq!(rule.push(0.0625, 0.011), Verdict::Continue);
        assert_eq!(rule.push(0.0262, 0.011), Verdict::Continue);
        // An error within STOP_FLOORS noise floors stops at once.
        let mut rule = Convergence::new();
        assert_eq!(rule.push(0.5, 0.01), Verdict::Continue);
        assert_eq!(rule.push(0.013, 0.01), Verdict::Continue);
        assert_eq!(rule.push(0.0115, 0.01), Verdict::AtNoiseFloor);
        // One rise goes on; a fall after it that is no better than the best stops,
        // and the best stays the drive before the rise.
        let mut rule = Convergence::new();
        rule.push(0.2, 0.0);
        assert_eq!(rule.push(0.25, 0.0), Verdict::Continue);
        assert_eq!(rule.push(0.22, 0.0), Verdict::StoppedImproving);
        assert_eq!(rule.best(), Some(0));
        // Two rises in a row to more than DIVERGED_FACTOR times the best, above what
        // is acceptable, diverge, naming the iteration and the three errors; two
        // small ones only stop, and so do two large ones within what is acceptable.
        let mut rule = Convergence::with_acceptable(0.1);
        rule.push(0.2, 0.0);
        rule.push(0.25, 0.0);
        assert_eq!(
            rule.push(0.41, 0.0),
            Verdict::Diverged {
                iteration: 2,
                errors_um: [0.2, 0.25, 0.41]
            }
        );
        let mut rule = Convergence::new();
        rule.push(0.2, 0.0);
        rule.push(0.3, 0.0);
        assert_eq!(rule.push(0.39, 0.0), Verdict::StoppedImproving);
        let mut rule = Convergence::with_acceptable(1.0);
        rule.push(0.2, 0.0);
        rule.push(0.25, 0.0);
        assert_eq!(rule.push(0.41, 0.0), Verdict::StoppedImproving);
        // Above what is acceptable, a plateau goes on learning.
        let mut rule = Convergence::with_acceptable(0.05);
        rule.push(0.2, 0.0);
        assert_eq!(rule.push(0.19, 0.0), Verdict::Continue);
        assert_eq!(rule.push(0.04, 0.0), Verdict::Continue);
        // (no floor known: every error is far above it, and two stalls stop)
        assert_eq!(rule.push(0.039, 0.0), Verdict::Continue);
        assert_eq!(rule.push(0.0385, 0.0), Verdict::StoppedImproving);
        // A NaN error (a blind sensor) never counts as converged.
        let mut rule = Convergence::new();
        assert_eq!(rule.push(f64::NAN, 0.01), Verdict::Continue);
    }

    /// Six learning steps on a static linear scanner x = 0.1·v − 1 (inverse
    /// v = 10·(x + 1)) asked for `line`'s triangle with a bump of `bump_um` after each
    /// turnaround, which no order-5 polynomial carries; each pass read with white
    /// noise of `sigma_um` (seeded), the learning told `noise_um`. From a drive of the
    /// right offset and `slope_v` per half. Returns the RMS of the drive learned
    /// against the exact inverse, V, and the sampled correction.
    fn learn_a_bump(
        line: &ScanLine,
        bump_um: f64,
        slope_v: f64,
        window: usize,
        (sigma_um, noise_um, seed): (f64, f64, u64),
    ) -> (f64, Option<Correction>) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let basis = FitBasis::for_line(line);
        let half = line.half_samples();
        let bump = |u: f64| bump_um * (-((u + 0.9) / 0.05).powi(2)).exp();
        let wanted = |k: usize| {
            let (h, j) = line.locate(k);
            let u = line.phase(j);
            line.reference_at(h, u) + bump(u)
        };
        let inverse: Vec<f64> = (0..line.samples())
            .map(|k| 10.0 * (wanted(k) + 1.0))
            .collect();
        let half_fit = |slope: f64| Polynomial {
            coefficients: vec![110.0, slope, 0.0, 0.0, 0.0, 0.0],
        };
        let (mut f, mut c) = (
            Fit {
                forward: half_fit(slope_v),
                backward: half_fit(-slope_v),
                continuous: false,
            },
            None,
        );
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let normal = Normal::new(0.0, sigma_um).unwrap();
        for _ in 0..6 {
            let table = crate::postfit::correction::drive_line(&f, c.as_ref(), line);
            let e: Vec<f64> = (0..line.samples())
                .map(|k| wanted(k) - (0.1 * table[k] - 1.0) + normal.sample(&mut rng))
                .collect();
            let error = AveragedCycle {
                forward: e[..half].to_vec(),
                backward: e[half..].to_vec(),
                cycles_used: 1,
            };
            (f, c) = refine_drive(
                &basis,
                (&f, c.as_ref()),
                &error,
                line,
                1.0,
                window,
                noise_um,
            )
            .unwrap();
        }
        let table = crate::postfit::correction::drive_line(&f, c.as_ref(), line);
        let rms = (table
            .iter()
            .zip(&inverse)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            / table.len() as f64)
            .sqrt();
        (rms, c)
    }

    #[test]
    fn a_known_inverse_is_recovered_beyond_what_the_polynomial_carries() {
        // A 0.3 µm bump over 18 µm at 20 lines/s, read without noise. The exact drive
        // is the inverse of that reference; the learning must find it to within the
        // smoothing of its window.
        let line = ScanLine::new(100_000.0, 20.0, 10.0, 18.0).unwrap(); // 5000 samples
        let half = line.half_samples();
        let window = 50;
        let (polynomial_only, none) = learn_a_bump(&line, 0.3, 90.0, 0, (0.0, 0.0, 1));
        let (with_correction, some) = learn_a_bump(&line, 0.3, 90.0, window, (0.0, 0.0, 1));
        assert!(none.is_none());
        assert_eq!(some.unwrap().forward.len(), 2 * half / window);
        // The polynomial leaves the bump (≈ 3 V high, 1 V RMS-ish over its width);
        // the correction recovers the inverse to the smoothing's blur of it.
        assert!(
            polynomial_only > 0.3,
            "polynomial only: {polynomial_only} V RMS"
        );
        assert!(
            with_correction < 0.1 * polynomial_only,
            "{with_correction} V RMS vs {polynomial_only}"
        );
    }

    #[test]
    fn the_sensors_noise_is_kept_out_of_the_learned_drive() {
        // The scanner of the test above over 1 µm at 10 lines/s, with a 60 nm bump
        // after each turnaround to learn (the polynomials leave 15 nm of it), read
        // through a sensor of σ = 100 nm (the simulated one's): each pass's error
        // carries σ/√(1.5 × 78) ≈ 9 nm of noise per knot after the smoothing. The
        // oracle is the known inverse: the drive learned with the noise kept out is
        // nearer to it than one that adds each pass's noise as it comes, and than the
        // polynomials alone (which take in no knot's noise, and leave the bump).
        let line = ScanLine::new(100_000.0, 10.0, 10.0, 1.0).unwrap(); // 10 000 samples
        let window =
            crate::postfit::correction::correction_window(line.half_samples(), 100_000.0, 5e-4);
        assert_eq!(window, 78);
        let sigma = 0.1;
        // The position error the drive leaves, µm RMS (the scanner's 0.1 µm/V).
        let run = |window: usize, read: (f64, f64, u64)| {
            0.1 * learn_a_bump(&line, 0.06, 5.0, window, read).0
        };
        // Without noise, the bump is learned whole (its noise told as 1 nm).
        let clean = run(window, (0.0, 0.001, 1));
        assert!(clean < 1e-4, "{clean} µm");
        // Measured before the polynomials' shape learned as the knots do: 8.3–10.0
        // nm with each pass's noise added whole, 7.8–8.5 nm with the polynomials
        // alone, 3.2–4.4 nm learned knot by knot against the noise (4.6–5.8 nm when
        // each step was only shrunk by its Wiener gain).
        for seed in 1..=4 {
            let noisy = run(window, (sigma, 0.0, seed));
            let polynomials = run(0, (sigma, sigma, seed));
            let learned = run(window, (sigma, sigma, seed));
            assert!(
                learned < 0.6 * noisy.min(polynomials),
                "seed {seed}: {learned} µm learned, {noisy} µm added whole, {polynomials} µm polynomials alone"
            );
        }
    }

    #[test]
    fn the_polynomials_shape_averages_the_noise_and_takes_a_real_change_at_once() {
        // The learning loop of one half's components, the scanner needing none: each
        // pass measures what the drive still misses plus noise of variance v on
        // every component, and the drive takes shape_step's share of it. Offset and
        // slope are taken whole: each pass leaves the last pass's noise in them,
        // variance v (a deadbeat loop). A shape component averages its passes down
        // to what the floor on its uncertainty keeps learning: a share s = 1/17 of
        // each pass (MAX_AVERAGED_PASSES + 1), whose noise settles at s/(2 − s)·v =
        // v/33, and what the passes whose noise alone lifts the half's shape power
        // above RELEARN_NOISES noises let in (χ² of 4 components above 12.25:
        // 1.6 % of them): 0.068 v measured, against the whole step's v.
        use crate::postfit::correction::MAX_AVERAGED_PASSES;
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let v: f64 = 4e-4;
        let noise = Normal::new(0.0, v.sqrt()).unwrap();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
        let mut need = [0.0; 6];
        let mut drive = [[0.0; 6]; 2];
        let mut prior: Option<KnotVariance> = None;
        let mut pass =
            |need: &[f64; 6], drive: &mut [[f64; 6]; 2], prior: &mut Option<KnotVariance>| {
                let measured: [Vec<f64>; 2] = std::array::from_fn(|h| {
                    (0..6)
                        .map(|k| need[k] - drive[h][k] + noise.sample(&mut rng))
                        .collect()
                });
                let (taken, left) = shape_step(measured, prior.as_ref(), v);
                for (d, t) in drive.iter_mut().zip(&taken) {
                    for (dk, tk) in d.iter_mut().zip(t) {
                        *dk += tk;
                    }
                }
                *prior = left;
            };
        let (mut affine, mut shape, mut n) = (0.0, 0.0, 0);
        for i in 0..2000 {
            pass(&need, &mut drive, &mut prior);
            if i >= 100 {
                for d in &drive {
                    affine += d[..2].iter().map(|x| x * x).sum::<f64>();
                    shape += d[2..].iter().map(|x| x * x).sum::<f64>();
                }
                n += 1;
            }
        }
        let affine = affine / (4 * n) as f64;
        let shape = shape / (8 * n) as f64;
        assert!(
            (affine / v - 1.0).abs() < 0.1,
            "offset, slope: {} v",
            affine / v
        );
        let s = 1.0 / (MAX_AVERAGED_PASSES + 1.0);
        let settled = s / (2.0 - s);
        assert!(
            settled < shape / v && shape / v < 0.1,
            "shape: {} v, the floor's {settled} v",
            shape / v
        );
        // The uncertainty the floor keeps, v / MAX_AVERAGED_PASSES, on every shape
        // component.
        let left = prior.as_ref().unwrap();
        assert!(
            left.forward[2..]
                .iter()
                .all(|u| (u / v - 1.0 / MAX_AVERAGED_PASSES).abs() < 1e-12),
            "{left:?}"
        );
        // A change the sensor measures well above its noise (10 noises on one
        // component) is taken at once, not at the floor's 1/17 (which would leave
        // 9.4 noises of it).
        need[3] = 10.0 * v.sqrt();
        pass(&need, &mut drive, &mut prior);
        for d in &drive {
            let left = (need[3] - d[3]).abs() / v.sqrt();
            assert!(left < 3.0, "{left} noises left of 10");
        }
        // No noise known: the step whole, the uncertainty unknown.
        let step = [vec![1.0; 6], vec![2.0; 6]];
        let (taken, left) = shape_step(step.clone(), None, 0.0);
        assert_eq!((taken, left), (step, None));
    }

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
