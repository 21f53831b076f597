//! Truth metrics of a simulated motion against the ideal triangle.
//!
//! From `M` whole line periods of true position `x` (only a simulator knows it):
//! - *position error* `x − ref`, RMS and max over every sample of every period, and
//!   over the inner 90 % of each half (`|u| ≤ 0.9`, away from the turnarounds);
//! - *noise*: the random part of the motion, what blurs an image: the RMS deviation
//!   of each period from the phase-averaged period, after removing at each phase a
//!   linear trend across the periods (slow drift distorts an image, it does not blur
//!   it, and it is measured on its own), corrected for the two degrees of freedom per
//!   phase (`M/(M−2)`, so `M ≥ 3`);
//! - *ringing*: the deterministic high-frequency remainder, the RMS of the averaged
//!   period's error minus its moving average over one resonance period (a window that
//!   nulls the resonance and passes what is slower than about half of it).
//!
//! Errors are in µm; the `_pct` accessors give percent of the scan range.

use serde::{Deserialize, Serialize};

use crate::control::ScanLine;

/// Truth metrics of one run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthMetrics {
    /// RMS position error over whole lines, µm.
    pub rms_error_um: f64,
    /// Largest |position error| over whole lines, µm.
    pub max_error_um: f64,
    /// RMS position error over the inner 90 % of each half, µm.
    pub rms_error_inner_um: f64,
    /// Largest |position error| over the inner 90 % of each half, µm.
    pub max_error_inner_um: f64,
    /// RMS random motion (cycle-to-cycle), µm.
    pub noise_rms_um: f64,
    /// RMS deterministic high-frequency error, µm.
    pub ringing_rms_um: f64,
    /// The scan range the percentages refer to, µm.
    pub range_um: f64,
    /// Line periods measured.
    pub cycles: usize,
}

impl TruthMetrics {
    /// Measures `positions` (whole periods of `line`, starting at sample 0 of a line);
    /// `ringing_window` is one resonance period in samples.
    ///
    /// # Panics
    /// When `positions` is not a whole number (≥ 3) of periods.
    pub fn measure(line: &ScanLine, positions: &[f64], ringing_window: usize) -> Self {
        let n = line.samples();
        assert!(
            positions.len() % n == 0 && positions.len() >= 3 * n,
            "need ≥ 3 whole periods"
        );
        let cycles = positions.len() / n;
        let reference = line.reference_line();
        let mut mean = vec![0.0; n];
        for period in positions.chunks_exact(n) {
            for (m, x) in mean.iter_mut().zip(period) {
                *m += x / cycles as f64;
            }
        }
        // Per phase, the slope across periods c = 0..M of a least-squares line.
        let centre = (cycles - 1) as f64 / 2.0;
        let scc: f64 = (0..cycles).map(|c| (c as f64 - centre).powi(2)).sum();
        let mut slope = vec![0.0; n];
        for (c, period) in positions.chunks_exact(n).enumerate() {
            let w = (c as f64 - centre) / scc;
            for (s, x) in slope.iter_mut().zip(period) {
                *s += w * x;
            }
        }
        let inner = |k: usize| line.phase(line.locate(k).1).abs() <= 0.9;
        let (mut ss, mut max, mut ss_in, mut max_in, mut count_in, mut ss_noise) =
            (0.0, 0.0f64, 0.0, 0.0f64, 0usize, 0.0);
        for (c, period) in positions.chunks_exact(n).enumerate() {
            let dc = c as f64 - centre;
            for k in 0..n {
                let e = period[k] - reference[k];
                ss += e * e;
                max = max.max(e.abs());
                if inner(k) {
                    ss_in += e * e;
                    max_in = max_in.max(e.abs());
                    count_in += 1;
                }
                ss_noise += (period[k] - mean[k] - slope[k] * dc).powi(2);
            }
        }
        let total = positions.len() as f64;
        let mean_error: Vec<f64> = mean.iter().zip(&reference).map(|(m, r)| m - r).collect();
        Self {
            rms_error_um: (ss / total).sqrt(),
            max_error_um: max,
            rms_error_inner_um: (ss_in / count_in as f64).sqrt(),
            max_error_inner_um: max_in,
            noise_rms_um: (ss_noise / (total * (cycles - 2) as f64 / cycles as f64)).sqrt(),
            ringing_rms_um: high_pass_rms(&mean_error, ringing_window.max(1)),
            range_um: line.range_um(),
            cycles,
        }
    }

    /// RMS error, % of range.
    pub fn rms_error_pct(&self) -> f64 {
        100.0 * self.rms_error_um / self.range_um
    }

    /// Max error, % of range.
    pub fn max_error_pct(&self) -> f64 {
        100.0 * self.max_error_um / self.range_um
    }

    /// RMS error over the inner 90 %, % of range.
    pub fn rms_error_inner_pct(&self) -> f64 {
        100.0 * self.rms_error_inner_um / self.range_um
    }

    /// Max error over the inner 90 %, % of range.
    pub fn max_error_inner_pct(&self) -> f64 {
        100.0 * self.max_error_inner_um / self.range_um
    }
}

/// RMS of `x` minus its circular moving average over `window` samples.
fn high_pass_rms(x: &[f64], window: usize) -> f64 {
    let n = x.len();
    let half = window / 2;
    let mut acc: f64 = (0..window).map(|i| x[(i + n - half) % n]).sum();
    let mut ss = 0.0;
    for k in 0..n {
        let avg = acc / window as f64;
        ss += (x[k] - avg).powi(2);
        acc += x[(k + window - half) % n] - x[(k + n - half) % n];
    }
    (ss / n as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_known_offset_and_known_noise_are_measured() {
        let line = ScanLine::new(100_000.0, 100.0, 10.0, 18.0).unwrap(); // 1000 samples
        let reference = line.reference_line();
        // 0.1 µm offset, plus ±0.05 µm in the pattern +,−,−,+ over four periods: pure
        // noise with no linear trend, whose deviations from the mean are all 0.05 µm.
        let signs = [1.0, -1.0, -1.0, 1.0];
        let x: Vec<f64> = signs
            .iter()
            .flat_map(|s| reference.iter().map(move |r| r + 0.1 + 0.05 * s))
            .collect();
        let m = TruthMetrics::measure(&line, &x, 50);
        assert!((m.rms_error_um - (0.1f64.powi(2) + 0.05f64.powi(2)).sqrt()).abs() < 1e-12);
        assert!((m.max_error_um - 0.15).abs() < 1e-12);
        // Four periods, two degrees of freedom per phase: 0.05 µm · √(4/2).
        assert!(
            (m.noise_rms_um - 0.05 * 2f64.sqrt()).abs() < 1e-12,
            "{}",
            m.noise_rms_um
        );
        assert!(m.ringing_rms_um < 1e-12, "a constant error has no ringing");
        assert!((m.rms_error_pct() - 100.0 * m.rms_error_um / 18.0).abs() < 1e-12);
    }

    #[test]
    fn slow_drift_is_error_but_not_noise() {
        let line = ScanLine::new(100_000.0, 100.0, 10.0, 18.0).unwrap();
        let reference = line.reference_line();
        // The whole motion creeps by 10 nm per line: no random part at all.
        let x: Vec<f64> = (0..5)
            .flat_map(|c| reference.iter().map(move |r| r + 0.01 * c as f64))
            .collect();
        let m = TruthMetrics::measure(&line, &x, 50);
        assert!(m.noise_rms_um < 1e-12, "{}", m.noise_rms_um);
        assert!(m.rms_error_um > 0.01);
    }

    #[test]
    fn white_noise_is_measured_at_its_rms() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let line = ScanLine::new(100_000.0, 10.0, 10.0, 18.0).unwrap();
        let reference = line.reference_line();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
        let noise = Normal::new(0.0, 0.02).unwrap();
        let x: Vec<f64> = (0..4)
            .flat_map(|_| reference.clone())
            .map(|r| r + noise.sample(&mut rng))
            .collect();
        let m = TruthMetrics::measure(&line, &x, 50);
        // 40 000 samples, 20 000 degrees of freedom: the estimate is within 1.5 %.
        assert!(
            (m.noise_rms_um / 0.02 - 1.0).abs() < 0.015,
            "{}",
            m.noise_rms_um
        );
    }

    #[test]
    fn ringing_at_the_resonance_is_kept_and_slow_error_is_not() {
        let n = 1000;
        let ring: Vec<f64> = (0..n)
            .map(|k| (2.0 * std::f64::consts::PI * k as f64 / 50.0).sin())
            .collect();
        assert!((high_pass_rms(&ring, 50) - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-9);
        let slow: Vec<f64> = (0..n)
            .map(|k| (2.0 * std::f64::consts::PI * k as f64 / 1000.0).sin())
            .collect();
        assert!(high_pass_rms(&slow, 50) < 0.01);
    }
}
