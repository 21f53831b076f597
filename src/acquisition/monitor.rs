//! The sensor read while imaging (never fed back in the open-loop modes): per line, how
//! far the scanner was from the reference, and whether it moved at all.
//!
//! The displacement sensor is noisy (100 nm RMS a sample in the simulator), so a line's
//! readings are first averaged over [`MONITOR_BINS`] segments of each half line (one
//! segment of 4 lines/s at 100 kHz is 390 samples: the noise falls to about 5 nm); the
//! line's *tracking error* is the RMS over the segments of `mean reading − mean
//! reference`, and its *span* is the distance between the lowest and the highest
//! segment mean. A scanner that stops following its drive (a stuck amplifier, a
//! saturated sensor) spans a small part of the line: [`LineCheck::followed`].

use super::LineBinning;

/// Segments each half line is averaged over.
pub const MONITOR_BINS: usize = 32;

/// The smallest part of the line's length a followed line spans. Hysteresis and creep
/// distort a scan by some percent; a line that spans less than half its length did
/// not follow its drive.
pub const MIN_SPAN_FRACTION: f64 = 0.5;

/// What one monitored line showed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineCheck {
    /// RMS of the segment-averaged `reading − reference`, % of the range.
    pub error_pct: f64,
    /// The span of the segment-averaged readings, µm.
    pub span_um: f64,
    /// The range the line should span, µm.
    pub range_um: f64,
}

impl LineCheck {
    /// Whether the scanner followed its drive over this line.
    pub fn followed(&self) -> bool {
        self.span_um >= MIN_SPAN_FRACTION * self.range_um
    }
}

/// Collects one line's readings and checks them against the reference.
#[derive(Debug, Clone)]
pub struct LineMonitor {
    /// The segments of a line.
    binning: LineBinning,
    /// The readings of the line being taken, µm (NaN for none).
    readings: Vec<f64>,
    /// Segment means, trace half.
    trace: Vec<f64>,
    /// Segment means, retrace half.
    retrace: Vec<f64>,
    /// Segment means of the reference, trace half.
    ref_trace: Vec<f64>,
    /// Segment means of the reference, retrace half.
    ref_retrace: Vec<f64>,
    /// The scan range, µm.
    range_um: f64,
}

impl LineMonitor {
    /// A monitor for lines with this `reference` (one whole line, trace then retrace)
    /// and `range_um`.
    pub fn new(reference: &[f64], range_um: f64) -> Self {
        let half = reference.len() / 2;
        let bins = MONITOR_BINS.min(half.max(1));
        let binning = LineBinning::new(half, bins);
        let (mut ref_trace, mut ref_retrace) = (vec![0.0; bins], vec![0.0; bins]);
        binning.bin(reference, &mut ref_trace, &mut ref_retrace);
        Self {
            binning,
            readings: vec![f64::NAN; reference.len()],
            trace: vec![0.0; bins],
            retrace: vec![0.0; bins],
            ref_trace,
            ref_retrace,
            range_um,
        }
    }

    /// Records sample `k`'s reading (`None`: the sensor gave none).
    #[inline]
    pub fn push(&mut self, k: usize, reading_um: Option<f64>) {
        self.readings[k] = reading_um.unwrap_or(f64::NAN);
    }

    /// The check of the line recorded, and a fresh start for the next; `None` when no
    /// segment had a reading throughout.
    pub fn finish(&mut self) -> Option<LineCheck> {
        self.binning
            .bin(&self.readings, &mut self.trace, &mut self.retrace);
        self.readings.fill(f64::NAN);
        let (mut ss, mut n) = (0.0, 0usize);
        let (mut low, mut high) = (f64::INFINITY, f64::NEG_INFINITY);
        let measured = self.trace.iter().chain(&self.retrace);
        let reference = self.ref_trace.iter().chain(&self.ref_retrace);
        for (m, r) in measured.zip(reference) {
            if !m.is_finite() {
                continue;
            }
            ss += (m - r).powi(2);
            n += 1;
            low = low.min(*m);
            high = high.max(*m);
        }
        (n > 0).then(|| LineCheck {
            error_pct: 100.0 * (ss / n as f64).sqrt() / self.range_um,
            span_um: high - low,
            range_um: self.range_um,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A triangle line of `n` samples from 0 to `range` and back.
    fn triangle(n: usize, range: f64) -> Vec<f64> {
        let half = n / 2;
        (0..n)
            .map(|k| {
                if k < half {
                    range * k as f64 / half as f64
                } else {
                    range * (n - k) as f64 / half as f64
                }
            })
            .collect()
    }

    #[test]
    fn a_constant_offset_is_its_own_error_and_the_line_is_followed() {
        let reference = triangle(2000, 10.0);
        let mut m = LineMonitor::new(&reference, 10.0);
        for (k, r) in reference.iter().enumerate() {
            m.push(k, Some(r + 0.05));
        }
        let check = m.finish().unwrap();
        assert!((check.error_pct - 0.5).abs() < 1e-9, "{}", check.error_pct);
        assert!(check.followed());
    }

    #[test]
    fn a_scanner_that_stays_put_did_not_follow() {
        let reference = triangle(2000, 10.0);
        let mut m = LineMonitor::new(&reference, 10.0);
        for k in 0..reference.len() {
            m.push(k, Some(3.0));
        }
        let check = m.finish().unwrap();
        assert!(check.span_um < 1e-12);
        assert!(!check.followed());
        // A triangle against a constant at 3 of 10 µm: RMS √(E[(x − 3)²]) for x
        // uniform on [0, 10] = √(100/3 − 30 + 9) = 3.51 µm, 35 % of the range (to the
        // segments' rounding).
        assert!((check.error_pct - 35.1).abs() < 1.0, "{}", check.error_pct);
    }

    #[test]
    fn sensor_noise_averages_out_over_the_segments() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let reference = triangle(25_000, 18.0);
        let mut m = LineMonitor::new(&reference, 18.0);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.1).unwrap();
        for (k, r) in reference.iter().enumerate() {
            m.push(k, Some(r + noise.sample(&mut rng)));
        }
        let check = m.finish().unwrap();
        // 0.1 µm a sample over 390 samples a segment: ≈ 5 nm, 0.03 % of 18 µm.
        assert!(check.error_pct < 0.06, "{}", check.error_pct);
        assert!(check.followed());
    }

    #[test]
    fn no_readings_give_no_check_and_each_line_starts_afresh() {
        let reference = triangle(200, 1.0);
        let mut m = LineMonitor::new(&reference, 1.0);
        assert_eq!(m.finish(), None);
        for (k, r) in reference.iter().enumerate() {
            m.push(k, Some(*r));
        }
        assert!(m.finish().unwrap().error_pct < 1e-12);
        assert_eq!(m.finish(), None, "the readings are forgotten");
    }
}
