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
//! 1–2 µm; added as it came, it was frozen into every image line of the frame. So each
//! knot learns as a Kalman filter would ([`learn_step`]): it takes a pass's step by
//! how uncertain it still is against the noise the prescan measured, at once where a
//! pass first measures a correction well above the noise, and then the average of the
//! passes that follow.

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
    /// How far each knot may still be from the correction the scanner needs, as a
    /// variance, V² ([`learn_step`]); `None` where it is not known (learned with no
    /// noise known, or read from a file: it is the learning's state, kept with the
    /// correction the daemon carries from frame to frame, and not written to the
    /// frame's or the fit's record; so a correction read back compares unequal to
    /// the one learned, whose uncertainty is known).
    #[serde(skip)]
    pub uncertainty: Option<KnotVariance>,
    /// The same for the polynomials' shape, per half and orthonormal component of
    /// the fit's basis (here `forward`/`backward` are components, not knots:
    /// [`super::refine::refine_drive`]; the components of order 2 and up learn as
    /// the knots do, offset and slope at once and keep 0), V²; the learning's
    /// state, not written either.
    #[serde(skip)]
    pub shape_uncertainty: Option<KnotVariance>,
}

/// A variance per knot of a [`Correction`], V².
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KnotVariance {
    /// The forward half's knots, V².
    pub forward: Vec<f64>,
    /// The backward half's knots, V².
    pub backward: Vec<f64>,
}

impl Correction {
    /// No correction, on `knots` knots per half, its uncertainty not known.
    pub fn zero(knots: usize) -> Self {
        Self {
            forward: vec![0.0; knots.max(2)],
            backward: vec![0.0; knots.max(2)],
            uncertainty: None,
            shape_uncertainty: None,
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
        uncertainty: None,
        shape_uncertainty: None,
    }
}

/// The variance left of white noise of unit variance after [`smooth_periodic`] twice
/// with `window` samples: the sum of the squares of the triangular kernel it makes.
pub fn twice_smoothed_variance(window: usize) -> f64 {
    let w = window.max(1) as f64;
    // Σ_{|k|<w} (w − |k|)² / w⁴ = (w² + 2 Σ_{m<w} m²) / w⁴.
    (w * w + (w - 1.0) * w * (2.0 * w - 1.0) / 3.0) / w.powi(4)
}

/// Knots on either side of a knot over which [`learn_step`] measures a step's local
/// power: four smoothing windows (knots are half a window apart), so that about eight
/// independent noise samples make the estimate (half as many at a half's ends, where
/// the reach is one-sided), yet a turnaround's correction, a few windows wide, is
/// measured apart from the flat rest of the line.
pub const POWER_REACH_KNOTS: usize = 8;

/// A knot already learned learns afresh from a step only where the step's local
/// power is more than this many noise variances: then what the scanner needs there
/// has changed (the hysteresis settling into a new drive, the plant answering a
/// correction by more or less than it was asked, drift between frames), not just the
/// noise. Pure noise measured over [`POWER_REACH_KNOTS`] (about eight independent
/// samples) is above 3 variances on 0.2 % of the knots. 2 let more noise back in (1
/// µm at 10 lines/s: 7.52 nm on a first frame, against 6.84 at 3), and relearning
/// only above 3 × (uncertainty + noise) learned the fast lines' turnarounds too slowly
/// (2 µm at 40 lines/s: 25.7 nm, against 19.2 before any of this and 15.9 at 3);
/// BENCHMARKS.md, "the sampled correction learned as a Kalman filter".
pub const RELEARN_NOISES: f64 = 3.0;

/// A knot averages at most this many passes: its uncertainty is kept at least the
/// noise's variance over this many, so that it goes on learning, at 1/17 of each step or
/// more, what the scanner's need changes by slowly (warm-up, a creeping loop) and
/// what a step stood too little above the noise to be taken at once (a plant that
/// answers a step by less than it was asked, a knot the first step left at zero),
/// while the noise it lets in stays about 0.2 of one pass's (0.13–0.17 without this
/// limit on other seeds, 0.6 judged by the Wiener gain alone: oracle tests below).
/// Without it, a knot frame after carried frame became certain, and a change below
/// [`RELEARN_NOISES`] (up to 1.4 of a knot's noise, 13 nm at 1 µm and 10 lines/s) was
/// never learned.
pub const MAX_AVERAGED_PASSES: f64 = 16.0;

/// The share of a step that a learned value takes, and how uncertain it is left, V²
/// ([`learn_step`]'s rule): against a noise variance `v`, with the step's local power
/// `power` and the value's own uncertainty `prior` (`None`, or not a number ≥ 0:
/// not known, the Wiener gain). A NaN power (a NaN step) takes the whole step.
pub(crate) fn kalman_share(prior: Option<f64>, power: f64, v: f64) -> (f64, f64) {
    let p = match prior.filter(|u| u.is_finite() && *u >= 0.0) {
        Some(u) => u.max(power - RELEARN_NOISES * v),
        None => (power - v).max(0.0),
    };
    let share = if power.is_nan() { 1.0 } else { p / (p + v) };
    (share, ((1.0 - share) * p).max(v / MAX_AVERAGED_PASSES))
}

/// The mean square of `half`'s knots within [`POWER_REACH_KNOTS`] of each knot.
fn local_power(half: &[f64]) -> Vec<f64> {
    let n = half.len();
    (0..n)
        .map(|i| {
            let (a, b) = (
                i.saturating_sub(POWER_REACH_KNOTS),
                (i + POWER_REACH_KNOTS + 1).min(n),
            );
            half[a..b].iter().map(|x| x * x).sum::<f64>() / (b - a) as f64
        })
        .collect()
}

/// One learning step of the sampled correction, knot by knot as a Kalman filter
/// learns: `step` is what a pass measured the correction still lacks (its smoothed
/// error less the polynomials' share, [`residual_knots`]), each knot of it with the
/// noise's variance `v` (`knot_variance`, V²). A knot uncertain by `p` (a variance,
/// V²) takes the share `p / (p + v)` of its step, and is then uncertain by
/// `(1 − share)·p`. `p` is the correction's own ([`Correction::uncertainty`]), or,
/// where the step's local power `P` (its mean square over [`POWER_REACH_KNOTS`])
/// says the knot is further off than that, `P − RELEARN_NOISES·v`
/// ([`RELEARN_NOISES`]); where the correction has no uncertainty (the first step, or
/// a correction recorded without it) it is `P − v`, at least 0, which makes the share
/// the local Wiener gain `max(0, 1 − v/P)`.
///
/// So a knot learns at once where a pass first measures a correction well above the
/// noise (the turnarounds at fast lines, the first pass's shape at a large range),
/// then averages the passes that follow (its share falls as one over their count,
/// down to 1/17: [`MAX_AVERAGED_PASSES`]),
/// and adds little where the step is mostly noise (at a small range the shape left
/// to learn is a few nm, and the noise a knot carries, σ/√(1.5 × window) after the
/// double smoothing, is 5–10 nm at 4–10 lines/s). Judged by the Wiener gain alone at
/// every step, a knot where the scanner needs nothing sees the noise an earlier step
/// let in as signal, and takes the next pass's noise with it: learned pass after pass
/// (frame after carried frame) that settled at about 0.6 of one pass's noise, most of
/// the image's error at 1–2 µm from 10 lines/s (BENCHMARKS.md).
///
/// `v` is taken as the smoothed noise's variance, [`twice_smoothed_variance`]; the
/// knots of [`residual_knots`] also have the polynomial step subtracted, fitted from
/// the same noise, which leaves them 0.85–0.92 v mid-line and 0.4–0.7 v on the few
/// knots next to a turnaround (order 5, 10 and 40 lines/s), and 1.1–1.5 v on the
/// turnaround's own knot, whose smoothing reaches across into the other half. An
/// exact `v` per knot (from the basis's `Q` and the continuity constraint) is left
/// undone. It assumes the sensor's noise is white, as the prescan's estimate of σ
/// does. A knot is left uncertain by at least `v /` [`MAX_AVERAGED_PASSES`]. A
/// `knot_variance` that is not a positive number (no noise known) adds the step as it
/// is, and leaves the uncertainty unknown.
pub fn learn_step(
    correction: Option<&Correction>,
    step: &Correction,
    knot_variance: f64,
) -> Correction {
    let mut next = correction
        .filter(|c| {
            c.forward.len() == step.forward.len() && c.backward.len() == step.backward.len()
        })
        .cloned()
        .unwrap_or_else(|| Correction::zero(step.forward.len()));
    let known = next.uncertainty.take().filter(|u| {
        u.forward.len() == next.forward.len() && u.backward.len() == next.backward.len()
    });
    let v = knot_variance;
    if !v.is_finite() || v <= 0.0 {
        for (c, d) in next.forward.iter_mut().zip(&step.forward) {
            *c += d;
        }
        for (c, d) in next.backward.iter_mut().zip(&step.backward) {
            *c += d;
        }
        return next;
    }
    let learn = |values: &mut [f64], step: &[f64], prior: Option<&[f64]>| -> Vec<f64> {
        let power = local_power(step);
        values
            .iter_mut()
            .zip(step)
            .zip(power)
            .enumerate()
            .map(|(i, ((value, z), power))| {
                let (share, left) = kalman_share(prior.map(|u| u[i]), power, v);
                *value += share * z;
                left
            })
            .collect()
    };
    let forward = learn(
        &mut next.forward,
        &step.forward,
        known.as_ref().map(|u| &u.forward[..]),
    );
    let backward = learn(
        &mut next.backward,
        &step.backward,
        known.as_ref().map(|u| &u.backward[..]),
    );
    next.uncertainty = Some(KnotVariance { forward, backward });
    next
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_is_linear_between_knots_and_exact_on_them() {
        let c = knots(vec![0.0, 1.0, 4.0], vec![2.0, 2.0]);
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

    /// A correction made of two halves of knots (no uncertainty).
    fn knots(forward: Vec<f64>, backward: Vec<f64>) -> Correction {
        Correction {
            forward,
            backward,
            uncertainty: None,
            shape_uncertainty: None,
        }
    }

    #[test]
    fn a_first_step_keeps_a_turnarounds_correction_and_shrinks_noise_out() {
        // The first step (no uncertainty known yet) is the local Wiener gain
        // max(0, 1 − v/P) of the step's power P over its reach.
        let (sigma, window, n) = (1.0, 50, 128);
        let v = sigma * sigma * twice_smoothed_variance(window);
        // Pure noise: over 20 seeds, a third of it is added (a ninth of its power),
        // at most 60 %.
        let mut ratios = Vec::new();
        for seed in 0..20 {
            let noise = noise_knots(seed, sigma, window, n);
            let before = rms(&noise);
            assert!(
                (before / v.sqrt() - 1.0).abs() < 0.35,
                "{before} vs {}",
                v.sqrt()
            );
            let step = knots(noise.clone(), noise_knots(seed + 100, sigma, window, n));
            let learned = learn_step(None, &step, v);
            let after = rms(&learned.forward).max(rms(&learned.backward));
            assert!(after < 0.6 * before, "seed {seed}: {after} of {before}");
            ratios.push(after / before);
        }
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        assert!(mean < 0.45, "{ratios:?}");
        // A turnaround's correction 10 noise σ high and a few windows wide, on the
        // same noise: it is kept to within 5 %, while the flat rest is shrunk to a
        // third, as noise alone.
        let bump = |i: usize| 10.0 * v.sqrt() * (-((i as f64 - 6.0) / 4.0).powi(2)).exp();
        let noise = noise_knots(7, sigma, window, n);
        let step = knots(
            (0..n).map(|i| bump(i) + noise[i]).collect(),
            (0..n).map(bump).collect(),
        );
        let learned = learn_step(None, &step, v);
        let kept_peak = learned.forward[6] / bump(6);
        assert!(
            (kept_peak - 1.0).abs() < 0.05 + noise[6].abs() / bump(6),
            "{kept_peak}"
        );
        assert!(
            rms(&learned.forward[40..]) < 0.5 * rms(&noise[40..]),
            "flat part: {} of {}",
            rms(&learned.forward[40..]),
            rms(&noise[40..])
        );
        // Without noise, the same correction is kept within 10 %, knot for knot, where
        // it stands above the noise (it is measured against its neighbours' power).
        for (i, (a, b)) in learned.backward.iter().zip(&step.backward).enumerate() {
            if b.abs() > 3.0 * v.sqrt() {
                assert!((a / b - 1.0).abs() < 0.1, "knot {i}: {a} vs {b}");
            }
        }
        // The oracle for each knot, the power over its reach computed here: it takes
        // max(0, 1 − v/P) of its step, and is left uncertain by v·(P − v)/P (that
        // share times v), at least v / MAX_AVERAGED_PASSES.
        let u = learned
            .uncertainty
            .as_ref()
            .expect("an uncertainty per knot");
        assert_eq!((u.forward.len(), u.backward.len()), (n, n));
        for (i, z) in step.forward.iter().enumerate() {
            let reach = i.saturating_sub(POWER_REACH_KNOTS)..(i + POWER_REACH_KNOTS + 1).min(n);
            let power = step.forward[reach.clone()]
                .iter()
                .map(|x| x * x)
                .sum::<f64>()
                / reach.len() as f64;
            let share = (1.0 - v / power).max(0.0);
            assert!(
                (learned.forward[i] - share * z).abs() < 1e-12 * v.sqrt(),
                "knot {i}"
            );
            let left = (share * v).max(v / MAX_AVERAGED_PASSES);
            assert!(
                (u.forward[i] - left).abs() < 1e-12 * v,
                "knot {i}: {} vs {left}",
                u.forward[i]
            );
        }
        assert!(u.backward[6] > 0.9 * v, "{} of {v}", u.backward[6]);
        let none = learn_step(None, &step, f64::INFINITY);
        assert_eq!(
            (none.forward.clone(), none.uncertainty),
            (step.forward.clone(), None)
        );
        // No noise known: the step is added as it is, its uncertainty unknown.
        let same = knots(noise.clone(), noise.clone());
        for v in [0.0, f64::NAN] {
            let added = learn_step(None, &same, v);
            assert_eq!(added.forward, noise);
            assert_eq!(added.uncertainty, None);
        }
    }

    /// What a correction becomes over `steps` passes on a scanner that needs `need`
    /// on each half, each pass measuring what the correction still lacks plus fresh
    /// noise of σ = 1 smoothed over `window`; with `forget` the correction's
    /// uncertainty is dropped before each step (each step judged by its Wiener gain
    /// alone). Returns the largest half's RMS distance to the need after each step.
    fn learn_passes(
        need: &dyn Fn(usize) -> f64,
        start: Correction,
        steps: u64,
        seed: u64,
        forget: bool,
    ) -> (Correction, Vec<f64>) {
        let (window, n) = (50, start.forward.len());
        let v = twice_smoothed_variance(window);
        let mut c = start;
        let mut levels = Vec::new();
        for step in 0..steps {
            let measured = |c: &[f64], seed: u64| -> Vec<f64> {
                let noise = noise_knots(seed, 1.0, window, n);
                c.iter()
                    .zip(noise)
                    .enumerate()
                    .map(|(i, (c, e))| need(i) - c + e)
                    .collect()
            };
            let d = knots(
                measured(&c.forward, 1_000_000 * seed + 2 * step),
                measured(&c.backward, 1_000_000 * seed + 2 * step + 1),
            );
            if forget {
                c.uncertainty = None;
            }
            c = learn_step(Some(&c), &d, v);
            let off = |h: &[f64]| {
                let e: Vec<f64> = h.iter().enumerate().map(|(i, x)| x - need(i)).collect();
                rms(&e)
            };
            levels.push(off(&c.forward).max(off(&c.backward)) / v.sqrt());
        }
        (c, levels)
    }

    #[test]
    fn noise_learned_pass_after_pass_is_averaged_down_not_taken_in() {
        // A scanner that needs no correction, learned step after step (frame after
        // frame, carried): each pass measures what the correction has become plus
        // fresh noise. Judged by the Wiener gain alone at every step, a knot sees the
        // noise an earlier step let in as signal and takes the next pass's noise with
        // it: the correction settles at about 0.6 σ_k (measured over these seeds:
        // 0.25–0.45 after one step, 0.25–0.87 over 40, 0.59–0.63 on average from the
        // tenth). Learned as a Kalman filter, each knot keeps how uncertain it is
        // and averages the passes (at most MAX_AVERAGED_PASSES of them): after the
        // same first step, 0.20–0.24 at the tenth and at the fortieth, 0.20–0.22 on
        // average from the tenth (0.13–0.17 with no such limit, on seeds 0, 7, 42).
        let nothing = |_: usize| 0.0;
        for seed in [1, 2, 3] {
            let (_, wiener) = learn_passes(&nothing, Correction::zero(128), 40, seed, true);
            let (_, kalman) = learn_passes(&nothing, Correction::zero(128), 40, seed, false);
            assert!((kalman[0] - wiener[0]).abs() < 1e-12, "the same first step");
            assert!(kalman[0] < 0.6, "{kalman:?}");
            let settled = |l: &[f64]| l[10..].iter().sum::<f64>() / 30.0;
            assert!(settled(&wiener) > 0.4, "{wiener:?}");
            assert!(
                settled(&kalman) < 0.5 * settled(&wiener),
                "{kalman:?} vs {wiener:?}"
            );
            assert!(kalman[10..].iter().all(|l| *l < 0.35), "{kalman:?}");
        }
    }

    /// A turnaround's correction of `a` knot noise σ (of [`learn_passes`]'
    /// window) at its peak, knot 20, four knots wide.
    fn bump(a: f64) -> impl Fn(usize) -> f64 {
        let sigma = twice_smoothed_variance(50).sqrt();
        move |i: usize| a * sigma * (-((i as f64 - 20.0) / 4.0).powi(2)).exp()
    }

    #[test]
    fn a_change_of_what_the_scanner_needs_is_learned_afresh() {
        // A turnaround's correction learned over 20 passes (its knots then averaging,
        // their uncertainty a fraction of the noise's), after which the scanner
        // needs twice as much (the hysteresis settling into a new drive): the knots
        // whose step stands above RELEARN_NOISES × the noise learn afresh, and the
        // new need is met within two passes, where a knot left to average would take
        // tens. The oracle is the need itself.
        let v: f64 = twice_smoothed_variance(50);
        let before = bump(10.0);
        let (learned, levels) = learn_passes(&before, Correction::zero(128), 20, 4, false);
        assert!(levels[19] < 0.3, "{levels:?}");
        let u = learned.uncertainty.clone().unwrap();
        assert!(u.forward[20] < 0.2 * v, "{} of {v}", u.forward[20]);
        let after = bump(20.0);
        let (relearned, levels) = learn_passes(&after, learned, 2, 5, false);
        // Two passes on: the peak within 10 % of the new need (a knot left to
        // average, its share 1/21 to 1/17 by now, would have taken a tenth of the
        // change: 55 % of the new need), and the whole within 0.6 of a noise σ (the
        // relearned knots take one pass's noise again).
        let peak = relearned.forward[20] / after(20);
        assert!((peak - 1.0).abs() < 0.1, "{peak}");
        assert!(levels[1] < 0.6, "{levels:?}");
    }

    #[test]
    fn a_need_that_changes_slowly_or_stands_little_above_the_noise_is_learned() {
        // The oracle is the need. (a) A bump 1.5 noise σ high, which a first step
        // takes little of and a later one not afresh (its power stays below
        // RELEARN_NOISES): learned over the passes all the same, as their average.
        // Measured over four seeds, its peak 0.92–1.16 of the need after 60 passes;
        // with no limit on the passes averaged, one seed's first step left the peak's
        // knots at zero share, and they stayed at zero (the peak 7e-11 of the need),
        // another's at 0.81.
        let v: f64 = twice_smoothed_variance(50);
        let small = bump(1.5);
        let peaks: Vec<f64> = (6..10u64)
            .map(|seed| {
                let (learned, _) = learn_passes(&small, Correction::zero(128), 60, seed, false);
                learned.forward[20] / small(20)
            })
            .collect();
        assert!(peaks.iter().all(|p| (p - 1.0).abs() < 0.25), "{peaks:?}");
        // (b) Learned, then the need grows slowly: by 0.02 noise σ a pass at its
        // peak over 50 passes (a whole noise σ in all, under the relearning
        // threshold). A knot sharing at least 1/17 of each step lags a steady ramp
        // by at most 16 steps of it (0.32 σ); then, the ramp stopped, the lag
        // falls as (16/17) a pass. Measured: at most 0.20 σ during the ramp, within
        // 0.16 σ 40 passes after it; with no limit on the passes averaged, the lag
        // 0.54 σ at the ramp's end and still 0.41 σ 50 passes later.
        let (learned, _) = learn_passes(&bump(5.0), Correction::zero(128), 40, 7, false);
        let mut c = learned;
        let mut lags = Vec::new();
        for k in 0..100u64 {
            let a = 5.0 + 0.02 * (k.min(50) as f64);
            let (next, _) = learn_passes(&bump(a), c, 1, 100 + k, false);
            c = next;
            lags.push((bump(a)(20) - c.forward[20]) / v.sqrt());
        }
        assert!(lags[40..50].iter().all(|l| *l < 0.45), "{lags:?}");
        assert!(lags[90..].iter().all(|l| l.abs() < 0.3), "{lags:?}");
    }

    #[test]
    fn an_uncertainty_that_does_not_fit_the_knots_is_not_used() {
        // A correction whose uncertainty has other knots than it (built by other
        // code than learn_step) learns as a first step does, no uncertainty known.
        let v = twice_smoothed_variance(50);
        let noise = noise_knots(5, 1.0, 50, 64);
        let step = knots(noise.clone(), noise.clone());
        let mut odd = Correction::zero(64);
        odd.uncertainty = Some(KnotVariance {
            forward: vec![v; 3],
            backward: vec![v; 3],
        });
        assert_eq!(learn_step(Some(&odd), &step, v), learn_step(None, &step, v));
        // A correction on other knots than the step's is started afresh.
        let other = Correction::zero(32);
        assert_eq!(
            learn_step(Some(&other), &step, v),
            learn_step(None, &step, v)
        );
    }
}
