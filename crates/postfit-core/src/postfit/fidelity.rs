//! Image fidelity of a simulated frame against the ideal image of its sample.
//!
//! The ideal image is the sample's height at the *reference* position of every
//! sample, binned into pixels exactly as the measured image is (only a simulator
//! knows the sample). Two figures, comparable across drive modes:
//!
//! - *height error*: the RMS over all pixels of `measured − ideal`, nm. Distortion
//!   (edges in the wrong place) and blur both raise it.
//! - *fine contrast*: how much of the sample's fine features survives, as a
//!   modulation ratio (1 = as sharp as the ideal image, 0 = washed out). In each line
//!   the fine features are what remains after subtracting a moving average over one
//!   fine-feature period, at the pixels well inside the raised areas (where the whole
//!   window ±1 period stands above `top_threshold_um`). The ridges run along y, so
//!   that remainder is averaged down each column over a few lines (a drive that
//!   jitters from line to line blurs the average as it blurs the image to the eye; a
//!   distortion that is the same on every line, or a slow drift, does not); the
//!   contrast is the RMS over the columns. Each
//!   image takes its own mask, so a shifted (distorted) image is not penalised for the
//!   shift, only for lost sharpness. The ratio is the measured contrast over the
//!   ideal's.

use serde::{Deserialize, Serialize};

/// The fidelity of one image against its ideal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageFidelity {
    /// RMS of measured − ideal over every pixel, nm.
    pub height_rms_error_nm: f64,
    /// Contrast of the fine features, measured over ideal (1 = perfect); `None` when
    /// the ideal image has no fine features at these pixels.
    pub fine_contrast_ratio: Option<f64>,
}

impl ImageFidelity {
    /// Measures `measured` against `ideal` (both `pixels` wide, row-major, µm); the fine
    /// features repeat every `fine_period_px` pixels along a line and stand on areas
    /// higher than `top_threshold_um`.
    ///
    /// # Panics
    /// When the images differ in size or are not whole lines.
    pub fn measure(
        measured: &[f64],
        ideal: &[f64],
        pixels: usize,
        fine_period_px: f64,
        top_threshold_um: f64,
    ) -> Self {
        assert_eq!(measured.len(), ideal.len(), "images of one size");
        assert!(
            pixels > 0 && measured.len().is_multiple_of(pixels),
            "whole lines"
        );
        let ss: f64 = measured
            .iter()
            .zip(ideal)
            .map(|(m, i)| (m - i).powi(2))
            .sum();
        let height_rms_error_nm = 1000.0 * (ss / measured.len().max(1) as f64).sqrt();
        let window = fine_period_px.round().max(1.0) as usize;
        let ideal_contrast = fine_contrast(ideal, pixels, window, top_threshold_um);
        let measured_contrast = fine_contrast(measured, pixels, window, top_threshold_um);
        // Below a picometre the ideal has no fine features (rounding of the sums).
        let fine_contrast_ratio =
            (ideal_contrast > 1e-6 && window >= 2).then(|| measured_contrast / ideal_contrast);
        Self {
            height_rms_error_nm,
            fine_contrast_ratio,
        }
    }
}

impl ImageFidelity {
    /// The fidelity of two images of one size (trace and retrace) together: the RMS
    /// over both, and the mean contrast ratio (the one that is a number, if only one).
    pub fn both(a: &Self, b: &Self) -> Self {
        let ratio = match (a.fine_contrast_ratio, b.fine_contrast_ratio) {
            (Some(x), Some(y)) => Some((x + y) / 2.0),
            (x, y) => x.or(y),
        };
        Self {
            height_rms_error_nm: ((a.height_rms_error_nm.powi(2) + b.height_rms_error_nm.powi(2))
                / 2.0)
                .sqrt(),
            fine_contrast_ratio: ratio,
        }
    }
}

/// Lines a column average of the fine features spans: a few lines apart the drift has
/// not moved the ridges, while a jitter from line to line has.
pub const CONTRAST_BLOCK_LINES: usize = 4;

/// The fine features' contrast: each line minus its moving average over `window`
/// pixels, at the pixels whose ±`window` neighbourhood stands wholly above
/// `threshold_um`; averaged down each column over blocks of [`CONTRAST_BLOCK_LINES`]
/// lines (the ridges run along y, so a column of the ideal image holds one value of
/// them, and a drive that jitters from line to line blurs the average as it blurs the
/// image to the eye; a slow drift over the frame does not), then the RMS over the
/// columns and blocks, weighted by the lines averaged; 0 when no pixel qualifies.
fn fine_contrast(image: &[f64], pixels: usize, window: usize, threshold_um: f64) -> f64 {
    let half = window / 2;
    let mut prefix = Vec::with_capacity(pixels + 1);
    let mut run = vec![0usize; pixels];
    let (mut ss, mut n) = (0.0, 0usize);
    for block in image.chunks(pixels * CONTRAST_BLOCK_LINES) {
        let mut column_sum = vec![0.0; pixels];
        let mut column_n = vec![0usize; pixels];
        for line in block.chunks_exact(pixels) {
            // Prefix sums: the moving average in O(1) a pixel.
            prefix.clear();
            prefix.push(0.0);
            let mut acc = 0.0;
            for &h in line {
                acc += h;
                prefix.push(acc);
            }
            // Pixels above the threshold in a row, ending at each pixel.
            for (i, &h) in line.iter().enumerate() {
                run[i] = if h > threshold_um {
                    1 + if i > 0 { run[i - 1] } else { 0 }
                } else {
                    0
                };
            }
            for i in window..pixels.saturating_sub(window) {
                // The whole of [i − window, i + window] above the threshold.
                if run[i + window] < 2 * window + 1 {
                    continue;
                }
                let (lo, hi) = (i - half, i - half + window);
                let average = (prefix[hi] - prefix[lo]) / window as f64;
                column_sum[i] += line[i] - average;
                column_n[i] += 1;
            }
        }
        for (sum, &count) in column_sum.iter().zip(&column_n) {
            if count > 0 {
                ss += count as f64 * (sum / count as f64).powi(2);
                n += count;
            }
        }
    }
    if n == 0 { 0.0 } else { (ss / n as f64).sqrt() }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lines of `pixels` with raised tops from pixel 40 to 200 (0.1 µm) carrying a
    /// sinusoid of amplitude `a` µm and period `p` pixels.
    fn image(pixels: usize, lines: usize, a: f64, p: usize) -> Vec<f64> {
        (0..lines)
            .flat_map(|_| {
                (0..pixels).map(move |i| {
                    if (40..200).contains(&i) {
                        0.1 + a * (2.0 * std::f64::consts::PI * i as f64 / p as f64).sin()
                    } else {
                        0.0
                    }
                })
            })
            .collect()
    }

    #[test]
    fn an_image_equal_to_its_ideal_is_perfect() {
        let ideal = image(256, 4, 0.005, 16);
        let f = ImageFidelity::measure(&ideal, &ideal, 256, 16.0, 0.05);
        assert_eq!(f.height_rms_error_nm, 0.0);
        assert!((f.fine_contrast_ratio.unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_known_blur_keeps_the_dirichlet_fraction_of_the_contrast() {
        // A moving average over w pixels multiplies a sinusoid of period p by
        // |sin(π w / p) / (w sin(π / p))| (the Dirichlet kernel): the oracle.
        let (pixels, p, w) = (256, 16usize, 5usize);
        let ideal = image(pixels, 3, 0.005, p);
        let mut blurred = ideal.clone();
        for (line_in, line_out) in ideal.chunks(pixels).zip(blurred.chunks_mut(pixels)) {
            for i in 42..198 {
                line_out[i] = line_in[i - w / 2..=i + w / 2].iter().sum::<f64>() / w as f64;
            }
        }
        let f = ImageFidelity::measure(&blurred, &ideal, pixels, p as f64, 0.05);
        let pi = std::f64::consts::PI;
        let expected =
            ((pi * w as f64 / p as f64).sin() / (w as f64 * (pi / p as f64).sin())).abs();
        let ratio = f.fine_contrast_ratio.unwrap();
        assert!((ratio - expected).abs() < 0.02, "{ratio} vs {expected}");
        assert!(f.height_rms_error_nm > 0.0);
    }

    #[test]
    fn a_shifted_image_keeps_its_contrast_but_not_its_heights() {
        let (pixels, p) = (256, 16usize);
        let ideal = image(pixels, 2, 0.005, p);
        // Everything 7 pixels to the right: a distortion, not a blur.
        let shifted: Vec<f64> = ideal
            .chunks(pixels)
            .flat_map(|l| (0..pixels).map(move |i| if i >= 7 { l[i - 7] } else { 0.0 }))
            .collect();
        let f = ImageFidelity::measure(&shifted, &ideal, pixels, p as f64, 0.05);
        let ratio = f.fine_contrast_ratio.unwrap();
        assert!((ratio - 1.0).abs() < 0.03, "{ratio}");
        // Two 0.1 µm edges misplaced by 7 of 256 pixels: at least √(14/256)·100 nm.
        assert!(f.height_rms_error_nm > 20.0, "{}", f.height_rms_error_nm);
    }

    #[test]
    fn lines_jittered_against_each_other_lose_their_contrast() {
        // Two lines whose ridges are half a period apart: each line is sharp, but the
        // image's ridges are gone (their column averages cancel); a third line in step
        // with the first leaves a third of the amplitude.
        let (pixels, p) = (256, 16usize);
        let one = image(pixels, 1, 0.005, p);
        let shifted: Vec<f64> = (0..pixels)
            .map(|i| {
                if (40..200).contains(&i) {
                    0.1 - (one[i] - 0.1)
                } else {
                    0.0
                }
            })
            .collect();
        let ideal = image(pixels, 2, 0.005, p);
        let two: Vec<f64> = one.iter().chain(&shifted).copied().collect();
        let f = ImageFidelity::measure(&two, &ideal, pixels, p as f64, 0.05);
        assert!(
            f.fine_contrast_ratio.unwrap() < 1e-9,
            "{:?}",
            f.fine_contrast_ratio
        );
        let ideal = image(pixels, 3, 0.005, p);
        let three: Vec<f64> = two.iter().chain(&one).copied().collect();
        let f = ImageFidelity::measure(&three, &ideal, pixels, p as f64, 0.05);
        let ratio = f.fine_contrast_ratio.unwrap();
        assert!((ratio - 1.0 / 3.0).abs() < 1e-9, "{ratio}");
    }

    #[test]
    fn no_fine_features_at_these_pixels_gives_no_ratio() {
        let flat = image(256, 2, 0.0, 16);
        let f = ImageFidelity::measure(&flat, &flat, 256, 16.0, 0.05);
        assert_eq!(f.fine_contrast_ratio, None);
        let f = ImageFidelity::measure(&flat, &flat, 256, 1.0, 0.05);
        assert_eq!(
            f.fine_contrast_ratio, None,
            "features below a pixel cannot be resolved"
        );
    }
}
