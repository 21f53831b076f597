//! Judging tracking by the scanner, not by its sensor.
//!
//! A displacement sensor with σ = 100 nm of white noise reads a perfectly tracking
//! scanner with an RMS error of 100 nm: 10 % of a 1 µm scan. A gate on that raw figure
//! refuses every small scan, though the scanner itself follows the line to a few nm.
//! So the error `reference − reading` is judged the way the scheme uses it:
//!
//! - averaged phase by phase over the kept cycles (the noise falls by `√cycles`), then
//!   smoothed along the line by a centred moving average of [`smoothing_window`]
//!   samples (by a further `√window`); what is left is the scanner's own error, and the
//!   noise that survives the averaging is [`TrackingReport::noise_floor_um`];
//! - the sensor's noise σ is estimated from the same readings by their second
//!   differences: for white noise on a smooth motion, `Δ²r = r[k+1] − 2r[k] + r[k−1]`
//!   has variance `6σ²`, while a scan's own curvature adds next to nothing at 100 kHz
//!   (a turnaround moves the reading by nanometres per sample). Nothing is configured:
//!   a sensor that got noisier raises the floor; a saturated sensor (a constant
//!   reading) shows no noise, and its error is judged in full.
//!
//! [`TrackingReport::allowed_um`] is then `max(max_pct of the range, K_FLOOR × floor)`:
//! a 0.5 µm scan passes on a working loop, while a stuck drive (the error is the whole
//! triangle), a saturated sensor or a range beyond the stroke fail as before.

use super::prescan::AveragedCycle;

/// How many noise floors of smoothed error a working loop may show before it fails:
/// the smoothed, averaged noise is Gaussian with RMS `floor`, and an RMS over a whole
/// line of it stays within a few per cent of `floor`, so 4 leaves a wide margin.
pub const K_FLOOR: f64 = 4.0;

/// The smoothing window along the line, samples: a 32nd of a half line (at least 1),
/// so that a turnaround's error (a few per cent of a half) is smoothed but kept.
pub fn smoothing_window(half_samples: usize) -> usize {
    (half_samples / 32).max(1)
}

/// What the recorded error says about the scanner and its sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingReport {
    /// RMS of `reference − reading` over every recorded sample, noise included, µm.
    pub raw_rms_um: f64,
    /// RMS of the cycle-averaged, smoothed error: the scanner's own, µm.
    pub averaged_rms_um: f64,
    /// The sensor's noise σ estimated from the readings, µm.
    pub sensor_noise_um: f64,
    /// The RMS noise that survives the averaging and smoothing, µm.
    pub noise_floor_um: f64,
}

/// The largest smoothed error allowed: `max_pct` of `range_um`, or [`K_FLOOR`] noise
/// floors when the sensor's noise leaves more than that, µm.
pub fn allowed_um(range_um: f64, max_pct: f64, noise_floor_um: f64) -> f64 {
    (max_pct / 100.0 * range_um).max(K_FLOOR * noise_floor_um)
}

impl TrackingReport {
    /// [`allowed_um`] for this report's noise floor, µm.
    pub fn allowed_um(&self, range_um: f64, max_pct: f64) -> f64 {
        allowed_um(range_um, max_pct, self.noise_floor_um)
    }

    /// Whether the scanner tracked within [`Self::allowed_um`] (a NaN never does).
    pub fn tracked(&self, range_um: f64, max_pct: f64) -> bool {
        self.averaged_rms_um <= self.allowed_um(range_um, max_pct)
    }
}

/// Accumulates `reference − reading` over whole lines, the first `discard` dropped,
/// and the readings' second differences for the noise estimate.
#[derive(Debug, Clone)]
pub struct TrackingRecorder {
    /// Samples per line.
    samples_per_line: usize,
    /// Leading lines left out.
    discard: usize,
    /// Per-phase sums of the error over the kept lines, µm.
    sums: Vec<f64>,
    /// Phase of the next sample.
    phase: usize,
    /// Line of the next sample.
    line: usize,
    /// Sum of squared errors over the kept samples, µm².
    error_ss: f64,
    /// Kept samples.
    kept: usize,
    /// The two readings before the next one (the older first).
    previous: [f64; 2],
    /// Readings seen in the kept lines (for the second differences).
    readings: usize,
    /// Sum of squared second differences, µm².
    d2_ss: f64,
    /// Second differences summed.
    d2_n: usize,
}

impl TrackingRecorder {
    /// A recorder for lines of `samples_per_line`, the first `discard` left out.
    pub fn new(samples_per_line: usize, discard: usize) -> Self {
        Self {
            samples_per_line,
            discard,
            sums: vec![0.0; samples_per_line],
            phase: 0,
            line: 0,
            error_ss: 0.0,
            kept: 0,
            previous: [f64::NAN; 2],
            readings: 0,
            d2_ss: 0.0,
            d2_n: 0,
        }
    }

    /// Records one sample: the reference and the sensor's reading at its start, µm.
    #[inline(always)]
    pub fn push(&mut self, reference_um: f64, reading_um: f64) {
        if self.line >= self.discard {
            let e = reference_um - reading_um;
            self.sums[self.phase] += e;
            self.error_ss += e * e;
            self.kept += 1;
            if self.readings >= 2 {
                let d2 = reading_um - 2.0 * self.previous[1] + self.previous[0];
                if d2.is_finite() {
                    self.d2_ss += d2 * d2;
                    self.d2_n += 1;
                }
            }
            self.previous = [self.previous[1], reading_um];
            self.readings += 1;
        }
        self.phase += 1;
        if self.phase == self.samples_per_line {
            self.phase = 0;
            self.line += 1;
        }
    }

    /// The report over the kept whole lines (NaN figures when none was kept).
    pub fn finish(&self) -> TrackingReport {
        let lines = self.line.saturating_sub(self.discard);
        let raw_rms_um = (self.error_ss / self.kept as f64).sqrt();
        let sensor_noise_um = if self.d2_n > 0 {
            (self.d2_ss / self.d2_n as f64 / 6.0).sqrt()
        } else {
            f64::NAN
        };
        if lines == 0 {
            return TrackingReport {
                raw_rms_um,
                averaged_rms_um: f64::NAN,
                sensor_noise_um,
                noise_floor_um: f64::NAN,
            };
        }
        let mean: Vec<f64> = self.sums.iter().map(|s| s / lines as f64).collect();
        let half = self.samples_per_line / 2;
        let window = smoothing_window(half);
        let smoothed = smooth_periodic(&mean, window);
        let averaged_rms_um =
            (smoothed.iter().map(|e| e * e).sum::<f64>() / smoothed.len() as f64).sqrt();
        TrackingReport {
            raw_rms_um,
            averaged_rms_um,
            sensor_noise_um,
            noise_floor_um: sensor_noise_um / ((lines * window) as f64).sqrt(),
        }
    }
}

/// The RMS of an averaged error over both halves after smoothing it along the line
/// (the [`smoothing_window`] of its half length), µm: how the refinement judges the
/// error it learns from.
pub fn smoothed_rms_um(error: &AveragedCycle) -> f64 {
    let line: Vec<f64> = error
        .forward
        .iter()
        .chain(&error.backward)
        .copied()
        .collect();
    let smoothed = smooth_periodic(&line, smoothing_window(error.forward.len()));
    (smoothed.iter().map(|e| e * e).sum::<f64>() / smoothed.len().max(1) as f64).sqrt()
}

/// An averaged error split into its affine part per half (`a + b·u` by least squares:
/// what drift changes, an offset and a span) and the rest (its shape), in that order.
pub fn split_affine(error: &AveragedCycle) -> (AveragedCycle, AveragedCycle) {
    let split = |e: &[f64]| -> (Vec<f64>, Vec<f64>) {
        let n = e.len().max(1);
        let u = |j: usize| 2.0 * j as f64 / n as f64 - 1.0;
        let (mut su, mut suu, mut se, mut seu) = (0.0, 0.0, 0.0, 0.0);
        for (j, &x) in e.iter().enumerate() {
            su += u(j);
            suu += u(j) * u(j);
            se += x;
            seu += x * u(j);
        }
        let m = n as f64;
        let det = m * suu - su * su;
        let (a, b) = if det.abs() > 0.0 {
            ((se * suu - su * seu) / det, (m * seu - su * se) / det)
        } else {
            (se / m, 0.0)
        };
        let affine: Vec<f64> = (0..e.len()).map(|j| a + b * u(j)).collect();
        let shape = e.iter().zip(&affine).map(|(x, f)| x - f).collect();
        (affine, shape)
    };
    let (fa, fs) = split(&error.forward);
    let (ba, bs) = split(&error.backward);
    let cycles_used = error.cycles_used;
    (
        AveragedCycle {
            forward: fa,
            backward: ba,
            cycles_used,
        },
        AveragedCycle {
            forward: fs,
            backward: bs,
            cycles_used,
        },
    )
}

/// `error` with its common offset (the mean of the two halves' means: what moving the
/// whole loop changes) scaled by `share`; the halves' difference and their shapes are
/// kept. A learning step given it takes that share of the common offset.
pub fn with_common_offset_scaled(error: &AveragedCycle, share: f64) -> AveragedCycle {
    let mean = |e: &[f64]| e.iter().sum::<f64>() / e.len().max(1) as f64;
    let common = 0.5 * (mean(&error.forward) + mean(&error.backward));
    let less = (1.0 - share) * common;
    let scaled = |e: &[f64]| e.iter().map(|x| x - less).collect();
    AveragedCycle {
        forward: scaled(&error.forward),
        backward: scaled(&error.backward),
        cycles_used: error.cycles_used,
    }
}

/// A centred moving average of `window` samples over a periodic signal (a scan line
/// repeats, so its end wraps to its start): `O(n)` by a running sum.
pub fn smooth_periodic(x: &[f64], window: usize) -> Vec<f64> {
    let n = x.len();
    if n == 0 || window <= 1 {
        return x.to_vec();
    }
    let w = window.min(n);
    let back = w / 2;
    let at = |i: isize| x[i.rem_euclid(n as isize) as usize];
    let mut sum: f64 = (0..w as isize).map(|d| at(d - back as isize)).sum();
    let mut out = Vec::with_capacity(n);
    for j in 0..n as isize {
        out.push(sum / w as f64);
        sum += at(j + w as isize - back as isize) - at(j - back as isize);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    use rand_pcg::Pcg64Mcg;

    /// A triangle of `range` over `n` samples, read with white noise σ, with the
    /// scanner lagging the reference by `lag_um` everywhere.
    fn record(n: usize, lines: usize, range: f64, sigma: f64, lag_um: f64) -> TrackingReport {
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let noise = Normal::new(0.0, sigma).unwrap();
        let mut rec = TrackingRecorder::new(n, 1);
        for _ in 0..lines {
            for j in 0..n {
                let p = j as f64 / n as f64;
                let tri = range * if p < 0.5 { 2.0 * p } else { 2.0 - 2.0 * p };
                rec.push(tri, tri - lag_um + noise.sample(&mut rng));
            }
        }
        rec.finish()
    }

    #[test]
    fn the_noise_estimate_recovers_a_known_sigma() {
        for sigma in [0.01, 0.1, 0.5] {
            let r = record(20_000, 4, 18.0, sigma, 0.0);
            let rel = (r.sensor_noise_um - sigma).abs() / sigma;
            assert!(rel < 0.02, "σ {sigma}: estimated {}", r.sensor_noise_um);
            // Raw: the noise itself; averaged and smoothed: the floor, 1/√(3·312) of it.
            assert!((r.raw_rms_um - sigma).abs() / sigma < 0.02);
            let floor = sigma / (3.0 * 312.0f64).sqrt();
            assert!((r.noise_floor_um - floor).abs() / floor < 0.03);
            assert!(r.averaged_rms_um < 1.5 * floor, "{r:?}");
        }
    }

    #[test]
    fn a_small_scan_on_a_noisy_sensor_passes_and_a_stuck_one_fails() {
        // 0.5 µm at σ = 100 nm: raw 20 % of the range, the scanner itself on the line.
        let r = record(20_000, 4, 0.5, 0.1, 0.0);
        assert!(100.0 * r.raw_rms_um / 0.5 > 15.0);
        assert!(r.tracked(0.5, 5.0), "{r:?}");
        // A scanner 50 nm off the line (10 %) is seen through the same noise.
        let off = record(20_000, 4, 0.5, 0.1, 0.05);
        assert!((off.averaged_rms_um - 0.05).abs() < 0.005, "{off:?}");
        assert!(!off.tracked(0.5, 5.0));
        // A stuck drive: the reading stays put while the reference runs.
        let mut rec = TrackingRecorder::new(20_000, 1);
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let noise = Normal::new(0.0, 0.1).unwrap();
        for _ in 0..4 {
            for j in 0..20_000 {
                let p = j as f64 / 20_000.0;
                let tri = 0.5 * if p < 0.5 { 2.0 * p } else { 2.0 - 2.0 * p };
                rec.push(tri, 0.25 + noise.sample(&mut rng));
            }
        }
        assert!(!rec.finish().tracked(0.5, 5.0));
        // A saturated sensor reads a constant: no noise, judged in full.
        let mut rec = TrackingRecorder::new(1000, 1);
        for _ in 0..3 {
            for j in 0..1000 {
                rec.push(j as f64 / 100.0, 20.0);
            }
        }
        let r = rec.finish();
        assert_eq!(r.sensor_noise_um, 0.0);
        assert!(!r.tracked(10.0, 5.0));
    }

    #[test]
    fn an_offset_and_a_slope_are_split_from_a_shape() {
        let n = 1000;
        let u = |j: usize| 2.0 * j as f64 / n as f64 - 1.0;
        let shape = |j: usize| (3.0 * u(j) * u(j) - 1.0) * 0.01; // orthogonal to 1 and u
        let e = AveragedCycle {
            forward: (0..n).map(|j| 0.5 + 0.2 * u(j) + shape(j)).collect(),
            backward: (0..n).map(|j| -0.1 + shape(j)).collect(),
            cycles_used: 1,
        };
        let (affine, rest) = split_affine(&e);
        for j in [0, 250, 999] {
            assert!((affine.forward[j] - (0.5 + 0.2 * u(j))).abs() < 1e-4);
            assert!((affine.backward[j] + 0.1).abs() < 1e-4);
            assert!((rest.forward[j] - shape(j)).abs() < 1e-4);
        }
    }

    #[test]
    fn the_common_offset_is_scaled_and_the_halves_difference_and_shapes_kept() {
        // Halves at means 0.3 and 0.1 µm (common 0.2, difference ±0.1) with shapes
        // of mean zero: a quarter of the common offset (0.05) leaves means 0.15 and
        // −0.05.
        let n = 1000;
        let u = |j: usize| 2.0 * j as f64 / n as f64 - 1.0 + 1.0 / n as f64;
        let e = AveragedCycle {
            forward: (0..n).map(|j| 0.3 + 0.05 * u(j)).collect(),
            backward: (0..n)
                .map(|j| 0.1 + 0.02 * (3.0 * u(j) * u(j) - 1.0))
                .collect(),
            cycles_used: 2,
        };
        let quarter = with_common_offset_scaled(&e, 0.25);
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!((mean(&quarter.forward) - 0.15).abs() < 1e-4);
        assert!((mean(&quarter.backward) + 0.05).abs() < 1e-4);
        for j in [0, 400, 999] {
            assert!((quarter.forward[j] - e.forward[j] + 0.15).abs() < 1e-4);
            assert!((quarter.backward[j] - e.backward[j] + 0.15).abs() < 1e-4);
        }
        assert_eq!(quarter.cycles_used, 2);
        assert_eq!(with_common_offset_scaled(&e, 1.0), e);
    }

    #[test]
    fn smoothing_is_a_centred_periodic_moving_average() {
        let x: Vec<f64> = (0..10).map(|i| i as f64).collect();
        let s = smooth_periodic(&x, 3);
        // Centred: (9 + 0 + 1)/3 at the start (it wraps), (3 + 4 + 5)/3 in the middle.
        assert!((s[0] - 10.0 / 3.0).abs() < 1e-12);
        assert!((s[4] - 4.0).abs() < 1e-12);
        assert!((s[9] - (8.0 + 9.0 + 0.0) / 3.0).abs() < 1e-12);
        // A constant is kept; the mean is kept for any window.
        assert!(
            smooth_periodic(&[2.0; 7], 4)
                .iter()
                .all(|v| (v - 2.0).abs() < 1e-12)
        );
        let m: f64 = smooth_periodic(&x, 4).iter().sum::<f64>() / 10.0;
        assert!((m - 4.5).abs() < 1e-12);
    }
}
