//! One scan line: a triangle period of `samples` DAC samples at the sample rate.
//!
//! A line is trace (forward) then retrace (backward), each half `samples / 2` long.
//! Sample `j` of a half has phase `u_j = 2 j / (samples / 2) − 1`, so `u` runs from
//! −1 at the start of the half towards +1 at its end (the coefficient convention of
//! the README's coefficient convention: `u = 2τ/(T/2) − 1`, `τ` the time since the half began). In the forward
//! half the reference moves from `offset − range/2` to `offset + range/2`:
//! `ref = offset + (range/2)·u`; in the backward half `ref = offset − (range/2)·u`.
//!
//! The sample rate fixes what line rates are possible: a line is an even whole number
//! of samples. [`ScanLine::new`] picks the nearest one and reports the actual rate.

/// A half of a scan line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Half {
    /// Trace: the reference moves from `offset − range/2` to `offset + range/2`.
    Forward,
    /// Retrace: back again.
    Backward,
}

/// A line rate or geometry that the sample rate cannot serve.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LineError {
    /// The line rate is not a finite positive number.
    #[error("line rate {0} Hz is not a finite number > 0")]
    BadRate(f64),
    /// Too few samples per half line to follow a triangle.
    #[error(
        "line rate {line_rate_hz} Hz leaves {half} samples per half line at {sample_rate_hz} Hz; at least {min} are needed"
    )]
    TooFast {
        /// Asked-for line rate, Hz.
        line_rate_hz: f64,
        /// The sample rate, Hz.
        sample_rate_hz: f64,
        /// Samples per half line it would give.
        half: usize,
        /// The least accepted.
        min: usize,
    },
    /// More samples per line than the daemon will hold.
    #[error(
        "line rate {line_rate_hz} Hz needs {samples} samples per line; at most {max} are allowed"
    )]
    TooSlow {
        /// Asked-for line rate, Hz.
        line_rate_hz: f64,
        /// Samples per line it would give.
        samples: usize,
        /// The most accepted.
        max: usize,
    },
}

/// The geometry of one scan line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanLine {
    /// Samples per line (trace + retrace), even.
    samples: usize,
    /// The sample rate, Hz.
    sample_rate_hz: f64,
    /// Centre of the scan, µm.
    offset_um: f64,
    /// Peak-to-peak length of the scan, µm.
    range_um: f64,
}

impl ScanLine {
    /// Fewest samples in a half line.
    pub const MIN_HALF_SAMPLES: usize = 32;
    /// Most samples in a line (10 s at 100 kHz).
    pub const MAX_SAMPLES: usize = 1_000_000;

    /// The line closest to `line_rate_hz` at `sample_rate_hz` (an even number of samples).
    ///
    /// # Errors
    /// A rate that is not positive and finite, or that gives a line shorter than
    /// `2 · MIN_HALF_SAMPLES` or longer than `MAX_SAMPLES`.
    pub fn new(
        sample_rate_hz: f64,
        line_rate_hz: f64,
        offset_um: f64,
        range_um: f64,
    ) -> Result<Self, LineError> {
        if !(line_rate_hz.is_finite() && line_rate_hz > 0.0) {
            return Err(LineError::BadRate(line_rate_hz));
        }
        let exact = sample_rate_hz / line_rate_hz;
        if exact > Self::MAX_SAMPLES as f64 {
            return Err(LineError::TooSlow {
                line_rate_hz,
                samples: exact as usize,
                max: Self::MAX_SAMPLES,
            });
        }
        let half = (exact / 2.0).round() as usize;
        if half < Self::MIN_HALF_SAMPLES {
            return Err(LineError::TooFast {
                line_rate_hz,
                sample_rate_hz,
                half,
                min: Self::MIN_HALF_SAMPLES,
            });
        }
        Ok(Self {
            samples: 2 * half,
            sample_rate_hz,
            offset_um,
            range_um,
        })
    }

    /// Samples per line.
    pub fn samples(&self) -> usize {
        self.samples
    }

    /// Samples per half line.
    pub fn half_samples(&self) -> usize {
        self.samples / 2
    }

    /// The line rate actually served, Hz.
    pub fn line_rate_hz(&self) -> f64 {
        self.sample_rate_hz / self.samples as f64
    }

    /// Line period, s.
    pub fn period_s(&self) -> f64 {
        self.samples as f64 / self.sample_rate_hz
    }

    /// The sample rate, Hz.
    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }

    /// Centre of the scan, µm.
    pub fn offset_um(&self) -> f64 {
        self.offset_um
    }

    /// Peak-to-peak scan length, µm.
    pub fn range_um(&self) -> f64 {
        self.range_um
    }

    /// The half and the index within it of sample `k` of a line (any `k`; lines repeat).
    #[inline]
    pub fn locate(&self, k: usize) -> (Half, usize) {
        let j = k % self.samples;
        let half = self.half_samples();
        if j < half {
            (Half::Forward, j)
        } else {
            (Half::Backward, j - half)
        }
    }

    /// The phase `u ∈ [−1, 1)` of index `j` within a half.
    #[inline]
    pub fn phase(&self, j: usize) -> f64 {
        2.0 * j as f64 / self.half_samples() as f64 - 1.0
    }

    /// The reference position at phase `u` of a half, µm.
    #[inline]
    pub fn reference_at(&self, half: Half, u: f64) -> f64 {
        let a = 0.5 * self.range_um * u;
        match half {
            Half::Forward => self.offset_um + a,
            Half::Backward => self.offset_um - a,
        }
    }

    /// The reference at sample `k` of a line, µm.
    #[inline]
    pub fn reference(&self, k: usize) -> f64 {
        let (half, j) = self.locate(k);
        self.reference_at(half, self.phase(j))
    }

    /// The reference over one whole line, sample by sample, µm.
    pub fn reference_line(&self) -> Vec<f64> {
        (0..self.samples).map(|k| self.reference(k)).collect()
    }

    /// The reference `lag_s` later: what a sensor that lags the position by `lag_s`
    /// reads of a scanner that follows the reference, sample by sample, µm
    /// (linear between samples, periodic over the line).
    pub fn lagged_reference_line(&self, lag_s: f64) -> Vec<f64> {
        let base = self.reference_line();
        let n = self.samples as f64;
        let shift = lag_s * self.sample_rate_hz;
        (0..self.samples)
            .map(|k| {
                let t = (k as f64 - shift).rem_euclid(n);
                let i = t.floor() as usize % self.samples;
                let f = t - t.floor();
                base[i] * (1.0 - f) + base[(i + 1) % self.samples] * f
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lagged_reference_is_the_reference_that_long_before() {
        let line = ScanLine::new(100_000.0, 40.0, 10.0, 18.0).unwrap();
        let (r, n) = (line.reference_line(), line.samples());
        // A whole number of samples: the reference shifted, around the line's end.
        let one = line.lagged_reference_line(1e-5);
        assert!((one[10] - r[9]).abs() < 1e-12 && (one[0] - r[n - 1]).abs() < 1e-12);
        // Half a sample: the mean of the two around it.
        let half = line.lagged_reference_line(5e-6);
        assert!((half[10] - 0.5 * (r[9] + r[10])).abs() < 1e-12);
        // None: the reference itself.
        assert_eq!(line.lagged_reference_line(0.0), r);
    }

    #[test]
    fn four_lines_per_second_at_100_khz_is_25000_samples() {
        let line = ScanLine::new(100_000.0, 4.0, 10.0, 18.0).unwrap();
        assert_eq!(line.samples(), 25_000);
        assert_eq!(line.line_rate_hz(), 4.0);
        assert_eq!(line.reference(0), 1.0);
        assert_eq!(line.reference(12_500), 19.0);
        assert_eq!(line.phase(0), -1.0);
        // Halfway through the forward half the scanner is at the centre.
        assert_eq!(line.reference(6_250), 10.0);
    }

    #[test]
    fn a_line_rate_between_samples_is_rounded_to_an_even_count() {
        let line = ScanLine::new(100_000.0, 3.0, 10.0, 18.0).unwrap();
        assert_eq!(line.samples(), 33_334);
        assert!((line.line_rate_hz() - 100_000.0 / 33_334.0).abs() < 1e-12);
    }

    #[test]
    fn rates_the_sample_rate_cannot_serve_are_refused() {
        assert!(matches!(
            ScanLine::new(100_000.0, 5_000.0, 0.0, 1.0),
            Err(LineError::TooFast { .. })
        ));
        assert!(matches!(
            ScanLine::new(100_000.0, 0.01, 0.0, 1.0),
            Err(LineError::TooSlow { .. })
        ));
        assert!(matches!(
            ScanLine::new(100_000.0, f64::NAN, 0.0, 1.0),
            Err(LineError::BadRate(_))
        ));
    }
}
