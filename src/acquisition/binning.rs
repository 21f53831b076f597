//! Pixel binning: a scan line's samples (the trace half, then the retrace half) into
//! the pixel values of the trace and retrace images.
//!
//! Pixel `p` of a half of `n` samples and `P` pixels holds the mean of the samples
//! `j` with `⌊j·P/n⌋ = p`, counted from the left: the trace runs left to right, so
//! its sample `j` falls in pixel `⌊j·P/n⌋`; the retrace runs right to left, so its
//! sample `j` falls in pixel `P − 1 − ⌊j·P/n⌋`. Both images have pixel 0 at the left.
//! A pixel no sample falls in (fewer samples than pixels) is 0.

/// The bins of one line length and pixel count, computed once per frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LineBinning {
    /// Pixels per line.
    pixels: usize,
    /// The pixel of each sample of the trace half, from the left.
    pixel_of: Vec<usize>,
    /// Samples per pixel (the same for both halves, mirrored).
    counts: Vec<usize>,
}

impl LineBinning {
    /// The bins of a line of `2 · half_samples` samples into `pixels` pixels.
    pub fn new(half_samples: usize, pixels: usize) -> Self {
        let pixel_of: Vec<usize> = (0..half_samples)
            .map(|j| j * pixels / half_samples.max(1))
            .collect();
        let mut counts = vec![0usize; pixels];
        for &p in &pixel_of {
            counts[p] += 1;
        }
        Self {
            pixels,
            pixel_of,
            counts,
        }
    }

    /// Samples in a line.
    pub fn line_samples(&self) -> usize {
        2 * self.pixel_of.len()
    }

    /// Bins `line` (the trace half then the retrace half) into `trace` and `retrace`
    /// (one value per pixel, pixel 0 at the left), overwriting them.
    ///
    /// # Panics
    /// When the lengths are not [`LineBinning::line_samples`] and the pixel count:
    /// the caller sizes them from the same scan settings.
    pub fn bin(&self, line: &[f64], trace: &mut [f64], retrace: &mut [f64]) {
        assert_eq!(line.len(), self.line_samples(), "samples in the line");
        assert_eq!(trace.len(), self.pixels, "trace pixels");
        assert_eq!(retrace.len(), self.pixels, "retrace pixels");
        let half = self.pixel_of.len();
        trace.fill(0.0);
        retrace.fill(0.0);
        for (&p, &v) in self.pixel_of.iter().zip(&line[..half]) {
            trace[p] += v;
        }
        for (&p, &v) in self.pixel_of.iter().zip(&line[half..]) {
            retrace[self.pixels - 1 - p] += v;
        }
        for (p, t) in trace.iter_mut().enumerate() {
            *t /= self.counts[p].max(1) as f64;
        }
        for (p, r) in retrace.iter_mut().enumerate() {
            *r /= self.counts[self.pixels - 1 - p].max(1) as f64;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_known_profile_bins_as_by_hand() {
        // 6 samples a half into 3 pixels: two samples a pixel.
        // Trace (left to right): 1 2 | 3 4 | 5 6  → 1.5, 3.5, 5.5.
        // Retrace (right to left): 60 50 | 40 30 | 20 10 → pixel 2 = 55, 1 = 35, 0 = 15.
        let line = [
            1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 60.0, 50.0, 40.0, 30.0, 20.0, 10.0,
        ];
        let b = LineBinning::new(6, 3);
        let (mut trace, mut retrace) = (vec![9.0; 3], vec![9.0; 3]);
        b.bin(&line, &mut trace, &mut retrace);
        assert_eq!(trace, [1.5, 3.5, 5.5]);
        assert_eq!(retrace, [15.0, 35.0, 55.0]);
    }

    #[test]
    fn uneven_bins_average_what_falls_in_them() {
        // 5 samples into 2 pixels: ⌊j·2/5⌋ = 0 0 0 1 1.
        let line = [3.0, 6.0, 9.0, 10.0, 20.0, 1.0, 1.0, 1.0, 4.0, 8.0];
        let b = LineBinning::new(5, 2);
        let (mut trace, mut retrace) = (vec![0.0; 2], vec![0.0; 2]);
        b.bin(&line, &mut trace, &mut retrace);
        assert_eq!(trace, [6.0, 15.0]);
        // Retrace samples 0..3 (1, 1, 1) are at the right (pixel 1), 3..5 (4, 8) left.
        assert_eq!(retrace, [6.0, 1.0]);
    }

    #[test]
    fn a_pixel_no_sample_falls_in_is_zero() {
        let b = LineBinning::new(2, 4);
        let (mut trace, mut retrace) = (vec![7.0; 4], vec![7.0; 4]);
        b.bin(&[1.0, 2.0, 3.0, 4.0], &mut trace, &mut retrace);
        assert_eq!(trace, [1.0, 0.0, 2.0, 0.0]);
        assert_eq!(retrace, [0.0, 4.0, 0.0, 3.0]);
    }

    #[test]
    fn a_linear_scan_of_a_linear_profile_bins_to_the_pixel_centres() {
        // Heights equal to x on a line of 1000 samples a half over 10 pixels: each
        // pixel's mean is the mean of its 100 sample positions.
        let n = 1000;
        let x = |j: usize| j as f64 / n as f64;
        let mut line: Vec<f64> = (0..n).map(x).collect();
        line.extend((0..n).map(|j| 1.0 - (j + 1) as f64 / n as f64));
        let b = LineBinning::new(n, 10);
        let (mut trace, mut retrace) = (vec![0.0; 10], vec![0.0; 10]);
        b.bin(&line, &mut trace, &mut retrace);
        for p in 0..10 {
            let centre = (p as f64 + 0.5) / 10.0 - 0.5 / n as f64;
            assert!((trace[p] - centre).abs() < 1e-12, "{p}: {}", trace[p]);
            assert!((retrace[p] - centre).abs() < 1e-12, "{p}: {}", retrace[p]);
        }
    }
}
