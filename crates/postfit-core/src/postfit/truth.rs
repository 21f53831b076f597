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
//!   nulls the resonance and passes what is slower than about half of it). The average
//!   of `M` periods still carries the noise's high-frequency part divided by `√M`;
//!   for a noisy drive (the high-gain PID) that residue, not ringing, dominates.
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
        let mut acc = TruthAccumulator::new(line, ringing_window);
        for &x in positions {
            acc.push(x);
        }
        assert!(acc.phase == 0, "need whole periods");
        acc.finish().expect("need ≥ 3 whole periods")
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

/// Truth metrics accumulated sample by sample, for runs too long to keep (a frame is
/// millions of samples): per phase the sums `Σe`, `Σe²` and `Σc·e` over periods `c`.
/// The per-phase linear trend of the noise is removed in closed form:
/// `SS = Σe² − (Σe)²/M − (Σc·e − c̄·Σe)²/Σ(c − c̄)²`.
#[derive(Debug, Clone)]
pub struct TruthAccumulator {
    /// The reference over one line, µm.
    reference: Vec<f64>,
    /// Whether each phase is in the inner 90 % of its half.
    inner: Vec<bool>,
    /// Per phase: Σe.
    sum: Vec<f64>,
    /// Per phase: Σe².
    sum_sq: Vec<f64>,
    /// Per phase: Σc·e.
    sum_ce: Vec<f64>,
    /// Index of the next sample within its line.
    phase: usize,
    /// Whole periods pushed.
    cycles: usize,
    /// Largest |e|.
    max: f64,
    /// Largest |e| in the inner 90 %.
    max_inner: f64,
    /// The ringing window, samples.
    ringing_window: usize,
    /// The scan range, µm.
    range_um: f64,
    /// Lines per noise block (0: the noise over the whole run).
    noise_block: usize,
    /// The block being filled: per phase Σe, Σe², Σc·e (c counted within the block).
    block_sums: Vec<[f64; 3]>,
    /// Whole periods in the block being filled.
    block_cycles: usize,
    /// Pooled noise sum of squares over the finished blocks, µm², and its degrees of
    /// freedom.
    pooled: (f64, f64),
}

impl TruthAccumulator {
    /// An empty accumulator for periods of `line`.
    pub fn new(line: &ScanLine, ringing_window: usize) -> Self {
        let n = line.samples();
        Self {
            reference: line.reference_line(),
            inner: (0..n)
                .map(|k| line.phase(line.locate(k).1).abs() <= 0.9)
                .collect(),
            sum: vec![0.0; n],
            sum_sq: vec![0.0; n],
            sum_ce: vec![0.0; n],
            phase: 0,
            cycles: 0,
            max: 0.0,
            max_inner: 0.0,
            ringing_window: ringing_window.max(1),
            range_um: line.range_um(),
            noise_block: 0,
            block_sums: Vec::new(),
            block_cycles: 0,
            pooled: (0.0, 0.0),
        }
    }

    /// Like [`TruthAccumulator::new`], but the noise is measured over consecutive
    /// blocks of `lines` periods (each with its own per-phase trend, as a
    /// `lines`-period run is measured) and pooled: over a long frame the drift is
    /// slow but not linear, and a single trend would count its curvature as noise. A
    /// last block of fewer than 3 periods is left out of the noise.
    pub fn with_noise_blocks(line: &ScanLine, ringing_window: usize, lines: usize) -> Self {
        let mut acc = Self::new(line, ringing_window);
        acc.noise_block = lines.max(3);
        acc.block_sums = vec![[0.0; 3]; acc.reference.len()];
        acc
    }

    /// Adds the finished block's noise to the pool and starts the next.
    fn close_block(&mut self) {
        let m = self.block_cycles;
        if m >= 3 {
            let mf = m as f64;
            let centre = (mf - 1.0) / 2.0;
            let scc: f64 = (0..m).map(|c| (c as f64 - centre).powi(2)).sum();
            let mut ss = 0.0;
            for [s, s2, sce] in &self.block_sums {
                let trend = sce - centre * s;
                ss += (s2 - s * s / mf - trend * trend / scc).max(0.0);
            }
            self.pooled.0 += ss;
            self.pooled.1 += self.reference.len() as f64 * (mf - 2.0);
        }
        self.block_sums.iter_mut().for_each(|b| *b = [0.0; 3]);
        self.block_cycles = 0;
    }

    /// Adds the true position of the next sample (periods start at sample 0 of a line).
    #[inline]
    pub fn push(&mut self, x_um: f64) {
        let k = self.phase;
        let e = x_um - self.reference[k];
        self.sum[k] += e;
        self.sum_sq[k] += e * e;
        self.sum_ce[k] += self.cycles as f64 * e;
        self.max = self.max.max(e.abs());
        if self.inner[k] {
            self.max_inner = self.max_inner.max(e.abs());
        }
        if self.noise_block > 0 {
            let b = &mut self.block_sums[k];
            b[0] += e;
            b[1] += e * e;
            b[2] += self.block_cycles as f64 * e;
        }
        self.phase += 1;
        if self.phase == self.reference.len() {
            self.phase = 0;
            self.cycles += 1;
            if self.noise_block > 0 {
                self.block_cycles += 1;
                if self.block_cycles == self.noise_block {
                    self.close_block();
                }
            }
        }
    }

    /// The metrics of the whole periods pushed, or `None` with fewer than 3.
    pub fn finish(&self) -> Option<TruthMetrics> {
        let mut metrics = self.finish_whole()?;
        if self.noise_block > 0 {
            let mut last = self.clone();
            last.close_block();
            if last.pooled.1 > 0.0 {
                metrics.noise_rms_um = (last.pooled.0 / last.pooled.1).sqrt();
            }
        }
        Some(metrics)
    }

    /// The metrics with the noise over the whole run.
    fn finish_whole(&self) -> Option<TruthMetrics> {
        let m = self.cycles;
        if m < 3 {
            return None;
        }
        let mf = m as f64;
        let centre = (mf - 1.0) / 2.0;
        let scc: f64 = (0..m).map(|c| (c as f64 - centre).powi(2)).sum();
        let (mut ss, mut ss_in, mut count_in, mut ss_noise) = (0.0, 0.0, 0usize, 0.0);
        for k in 0..self.reference.len() {
            ss += self.sum_sq[k];
            if self.inner[k] {
                ss_in += self.sum_sq[k];
                count_in += m;
            }
            let trend = self.sum_ce[k] - centre * self.sum[k];
            ss_noise +=
                (self.sum_sq[k] - self.sum[k] * self.sum[k] / mf - trend * trend / scc).max(0.0);
        }
        let total = (m * self.reference.len()) as f64;
        let mean_error: Vec<f64> = self.sum.iter().map(|s| s / mf).collect();
        Some(TruthMetrics {
            rms_error_um: (ss / total).sqrt(),
            max_error_um: self.max,
            rms_error_inner_um: (ss_in / count_in as f64).sqrt(),
            max_error_inner_um: self.max_inner,
            noise_rms_um: (ss_noise / (total * (mf - 2.0) / mf)).sqrt(),
            ringing_rms_um: high_pass_rms(&mean_error, self.ringing_window),
            range_um: self.range_um,
            cycles: m,
        })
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
        // Zero up to the rounding of the closed-form sums (1 fm).
        assert!(m.noise_rms_um < 1e-9, "{}", m.noise_rms_um);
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
    fn blocks_keep_a_slow_curved_drift_out_of_the_noise() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let line = ScanLine::new(100_000.0, 100.0, 10.0, 18.0).unwrap(); // 1000 samples
        let reference = line.reference_line();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let noise = Normal::new(0.0, 0.002).unwrap();
        // 64 lines drifting along a parabola by 0.2 µm, plus 2 nm of white noise.
        let x: Vec<f64> = (0..64)
            .flat_map(|c| {
                let drift = 0.2 * (c as f64 / 63.0).powi(2);
                reference.iter().map(move |r| r + drift).collect::<Vec<_>>()
            })
            .map(|x| x + noise.sample(&mut rng))
            .collect();
        let whole = TruthMetrics::measure(&line, &x, 50);
        let mut blocks = TruthAccumulator::with_noise_blocks(&line, 50, 4);
        for &v in &x {
            blocks.push(v);
        }
        let blocks = blocks.finish().unwrap();
        // The whole run's single trend leaves the parabola's curvature as "noise";
        // blocks of 4 lines measure the white noise (64 000 samples: within 2 %).
        assert!(whole.noise_rms_um > 0.005, "{}", whole.noise_rms_um);
        assert!(
            (blocks.noise_rms_um / 0.002 - 1.0).abs() < 0.02,
            "{}",
            blocks.noise_rms_um
        );
        // Everything else is the whole run's.
        assert_eq!(blocks.rms_error_um, whole.rms_error_um);
        assert_eq!(blocks.max_error_um, whole.max_error_um);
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
