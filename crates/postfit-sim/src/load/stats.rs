//! The load benchmark's statistics: latency percentiles through an HdrHistogram
//! (`hdrhistogram`, 3 significant figures, so that 10 000 or 10 million requests cost
//! the same memory and every figure is within 0.1 % of the sample it stands for), and
//! the median of a few values.

use std::time::Duration;

use anyhow::{Context, Result};
use hdrhistogram::Histogram;
use serde::Serialize;

/// Significant figures the latency histogram keeps: values are resolved to 0.1 %.
pub const SIGNIFICANT_FIGURES: u8 = 3;
/// The longest latency the histogram tells apart, ns (one hour); longer ones are
/// recorded as one hour. Every request of the benchmark is bounded far below that.
const MAX_TRACKED_NS: u64 = 3_600_000_000_000;

/// Latencies, recorded at a resolution of [`SIGNIFICANT_FIGURES`].
#[derive(Debug, Clone)]
pub struct LatencyHistogram(Histogram<u64>);

impl LatencyHistogram {
    /// An empty histogram from 1 ns to one hour.
    ///
    /// # Errors
    /// Only if the histogram's fixed bounds were invalid (they are not).
    pub fn new() -> Result<Self> {
        Histogram::new_with_bounds(1, MAX_TRACKED_NS, SIGNIFICANT_FIGURES)
            .map(Self)
            .context("creating the latency histogram")
    }

    /// Records one latency (over an hour counts as an hour).
    pub fn record(&mut self, latency: Duration) {
        let ns = u64::try_from(latency.as_nanos()).unwrap_or(u64::MAX);
        self.0.saturating_record(ns);
    }

    /// Adds every latency of `other`.
    ///
    /// # Errors
    /// Only if `other` held values beyond this one's range (both have the same).
    pub fn add(&mut self, other: &Self) -> Result<()> {
        self.0
            .add(&other.0)
            .context("merging the latency histograms")
    }

    /// Latencies recorded.
    #[cfg(test)]
    pub fn len(&self) -> u64 {
        self.0.len()
    }

    /// The percentiles of what was recorded; zeros when nothing was.
    pub fn percentiles(&self) -> Percentiles {
        if self.0.is_empty() {
            return Percentiles::default();
        }
        let ms = |q: f64| self.0.value_at_quantile(q) as f64 * 1e-6;
        Percentiles {
            p50_ms: ms(0.50),
            p90_ms: ms(0.90),
            p99_ms: ms(0.99),
            p999_ms: ms(0.999),
            max_ms: self.0.max() as f64 * 1e-6,
        }
    }
}

/// Latency percentiles, ms. Each is the nearest-rank sample's histogram bucket, read
/// at its top: at most 0.1 % above the sample, never below.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50_ms: f64,
    /// 90th percentile.
    pub p90_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// 99.9th percentile.
    pub p999_ms: f64,
    /// Worst.
    pub max_ms: f64,
}

/// The median of `sorted` (ascending); NaN when empty.
pub fn median(sorted: &[f64]) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `got` is `want` read at the histogram's resolution: not below it, and at most
    /// one part in 10^SIGNIFICANT_FIGURES above.
    fn at_precision(got: f64, want: f64) -> bool {
        let resolution = 10f64.powi(-i32::from(SIGNIFICANT_FIGURES));
        got >= want && got <= want * (1.0 + resolution)
    }

    #[test]
    fn percentiles_are_nearest_rank_at_the_histograms_precision() {
        // 1 ms, 2 ms, …, 1000 ms in reverse order: the nearest-rank p-th percentile is
        // p × 1000 ms exactly.
        let mut h = LatencyHistogram::new().unwrap();
        for i in (1..=1000u64).rev() {
            h.record(Duration::from_millis(i));
        }
        assert_eq!(h.len(), 1000);
        let p = h.percentiles();
        for (got, want) in [
            (p.p50_ms, 500.0),
            (p.p90_ms, 900.0),
            (p.p99_ms, 990.0),
            (p.p999_ms, 999.0),
            (p.max_ms, 1000.0),
        ] {
            assert!(at_precision(got, want), "{got} ms for {want} ms");
        }
    }

    #[test]
    fn small_latencies_are_exact() {
        // Below 2 × 10^3 ns the histogram has single-unit buckets.
        let mut h = LatencyHistogram::new().unwrap();
        for ns in 1..=100u64 {
            h.record(Duration::from_nanos(ns * 10));
        }
        let p = h.percentiles();
        assert_eq!(p.p50_ms, 500.0 * 1e-6);
        assert_eq!(p.p90_ms, 900.0 * 1e-6);
        assert_eq!(p.p99_ms, 990.0 * 1e-6);
        assert_eq!(p.p999_ms, 1000.0 * 1e-6);
        assert_eq!(p.max_ms, 1000.0 * 1e-6);
    }

    #[test]
    fn merged_histograms_count_every_sample_and_empty_is_zero() {
        let mut a = LatencyHistogram::new().unwrap();
        let mut b = LatencyHistogram::new().unwrap();
        assert_eq!(a.percentiles(), Percentiles::default());
        for i in 1..=50u64 {
            a.record(Duration::from_micros(i * 100));
            b.record(Duration::from_micros((i + 50) * 100));
        }
        a.add(&b).unwrap();
        assert_eq!(a.len(), 100);
        let p = a.percentiles();
        assert!(at_precision(p.p50_ms, 5.0), "{}", p.p50_ms);
        assert!(at_precision(p.max_ms, 10.0), "{}", p.max_ms);
        // Beyond the tracked range: recorded as the range's top, not lost.
        a.record(Duration::from_secs(7200));
        assert_eq!(a.len(), 101);
        assert!(at_precision(a.percentiles().max_ms, 3_600_000.0));
    }

    #[test]
    fn median_of_odd_even_and_none() {
        assert_eq!(median(&[1.0, 2.0, 7.0]), 2.0);
        assert_eq!(median(&[1.0, 2.0, 4.0, 7.0]), 3.0);
        assert!(median(&[]).is_nan());
    }
}
