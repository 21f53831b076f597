//! The Prandtl–Ishlinskii hysteresis: a weighted sum of play (backlash) operators.
//!
//! A play of threshold `r` (V) follows its input `v` with a dead band of `±r`:
//! `F_r[v](t) = max(v − r, min(v + r, F_r[v](t⁻)))`. Its complement `v − F_r[v]` (the
//! *stop* operator) lies in `[−r, r]`. The plant's hysteresis state is
//!
//! `h = d · Σ aᵢ (v − F_{rᵢ}[v])`,
//!
//! so the quasi-static position `x = d·v − h = d(1 − Σaᵢ)·v + d·Σ aᵢ F_{rᵢ}[v]` is the
//! classical Prandtl–Ishlinskii model: a linear term plus weighted plays. The weights
//! `aᵢ` are dimensionless fractions of `d`, as Bouc–Wen's `α` is: right after a
//! reversal every stop moves and the slope is `d(1 − Σaᵢ)`; once the input has moved
//! `2rᵢ` from the reversal, stop `i` saturates and the slope rises by `d·aᵢ`.
//!
//! The operator is rate-independent by construction: its output depends on the input's
//! values only, never on time. Between two samples the input is taken to move
//! monotonically (as for Bouc–Wen), and a play is then exact at the sample's end.
//!
//! Units: thresholds and play outputs in V, weights dimensionless.

use serde::{Deserialize, Serialize};

use super::ParamError;

/// Most play operators a model may have (each costs a few operations per sample).
pub const MAX_OPERATORS: usize = 64;

/// One play (backlash) operator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Play {
    /// Half-width `r` of the dead band, V.
    pub threshold_v: f64,
    /// The operator's output, V: the centre of the band the input moves in.
    pub output_v: f64,
}

impl Play {
    /// A play of `threshold_v` whose band is centred on `output_v`.
    pub fn new(threshold_v: f64, output_v: f64) -> Self {
        Self {
            threshold_v,
            output_v,
        }
    }

    /// Moves the input to `input_v` and returns the output, V.
    #[inline(always)]
    pub fn update(&mut self, input_v: f64) -> f64 {
        // max(v − r, min(v + r, y)) as two selects (f64::max/min also order NaNs,
        // which costs several instructions each on this per-sample path).
        let (low, high) = (input_v - self.threshold_v, input_v + self.threshold_v);
        let held = if self.output_v > high {
            high
        } else {
            self.output_v
        };
        self.output_v = if held < low { low } else { held };
        self.output_v
    }
}

/// Parameters of the Prandtl–Ishlinskii hysteresis (`[plant.prandtl_ishlinskii]`).
///
/// The defaults are 24 plays at 5, 10, …, 120 V with weights `aᵢ ∝ e^{−rᵢ/30 V}`,
/// `Σaᵢ = 0.70`, rounded to 4 decimals. The family `aᵢ ∝ e^{−rᵢ/r₀}` was fitted (least
/// squares on the hysteresis state `h`, over the paper's decaying triangles 150 → 25 V
/// and two 0 ↔ 150 V cycles) to the default Bouc–Wen loops: it fits to 0.52–0.53 µm
/// RMS for `r₀` = 25–30 V and `Σ` = 0.70–0.80 (Prandtl–Ishlinskii loops are
/// point-symmetric, Bouc–Wen's with `γ ≠ 0` are not), and `r₀ = 30 V, Σ = 0.70` keeps
/// the major loop's width at mid-drive within 10 % of Bouc–Wen's and its stroke within
/// 0.5 µm. Plays 5 V apart keep the loops nearly smooth, as a real piezo's are: each
/// play adds a kink to the branches, and 8 plays 15 V apart (kinks of up to 0.3·d)
/// cost the order-5 polynomial drive about 0.1 % of accuracy (BENCHMARKS.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PrandtlIshlinskiiParams {
    /// Play thresholds `rᵢ`, V: each > 0, strictly increasing, at most 64.
    pub thresholds_v: Vec<f64>,
    /// Weights `aᵢ` (fractions of `d`, dimensionless), one per threshold: each ≥ 0,
    /// summing to at most 1 (so that the position never falls as the drive rises).
    pub weights: Vec<f64>,
}

impl Default for PrandtlIshlinskiiParams {
    fn default() -> Self {
        Self {
            thresholds_v: (1..=24).map(|i| 5.0 * f64::from(i)).collect(),
            weights: vec![
                0.1095, 0.0927, 0.0784, 0.0664, 0.0562, 0.0476, 0.0403, 0.0341, 0.0289, 0.0244,
                0.0207, 0.0175, 0.0148, 0.0125, 0.0106, 0.0090, 0.0076, 0.0064, 0.0055, 0.0046,
                0.0039, 0.0033, 0.0028, 0.0024,
            ],
        }
    }
}

impl PrandtlIshlinskiiParams {
    /// Checks thresholds and weights.
    ///
    /// # Errors
    /// The first list or entry out of its range, by name.
    pub fn validate(&self) -> Result<(), ParamError> {
        const THRESHOLDS: &str = "plant.prandtl_ishlinskii.thresholds_v";
        const WEIGHTS: &str = "plant.prandtl_ishlinskii.weights";
        let n = self.thresholds_v.len();
        if n == 0 || n > MAX_OPERATORS {
            return Err(ParamError {
                field: THRESHOLDS,
                value: n as f64,
                expected: "a list of 1 to 64 thresholds (its length is the value)",
            });
        }
        if self.weights.len() != n {
            return Err(ParamError {
                field: WEIGHTS,
                value: self.weights.len() as f64,
                expected: "one weight per threshold (the number of weights is the value)",
            });
        }
        let mut previous = 0.0;
        for &r in &self.thresholds_v {
            if !(r.is_finite() && r > previous) {
                return Err(ParamError {
                    field: THRESHOLDS,
                    value: r,
                    expected: "finite thresholds > 0 V, strictly increasing",
                });
            }
            previous = r;
        }
        for &a in &self.weights {
            if !(a.is_finite() && a >= 0.0) {
                return Err(ParamError {
                    field: WEIGHTS,
                    value: a,
                    expected: "finite weights ≥ 0",
                });
            }
        }
        let sum: f64 = self.weights.iter().sum();
        if sum > 1.0 {
            return Err(ParamError {
                field: WEIGHTS,
                value: sum,
                expected: "weights summing to at most 1 (the value is their sum), so that the position never falls as the drive rises",
            });
        }
        Ok(())
    }
}

/// The Prandtl–Ishlinskii operator in motion: its plays and their weights.
#[derive(Debug, Clone, PartialEq)]
pub struct PrandtlIshlinskii {
    /// The plays, in the order of the parameters.
    plays: Vec<Play>,
    /// Their weights `aᵢ`.
    weights: Vec<f64>,
}

impl PrandtlIshlinskii {
    /// The operator in its virgin state at input 0 V (every play output 0), from
    /// parameters that passed [`PrandtlIshlinskiiParams::validate`].
    pub fn new(params: &PrandtlIshlinskiiParams) -> Self {
        Self {
            plays: params
                .thresholds_v
                .iter()
                .map(|&r| Play::new(r, 0.0))
                .collect(),
            weights: params.weights.clone(),
        }
    }

    /// Moves the input to `input_v` and returns the weighted stop sum
    /// `Σ aᵢ (v − F_{rᵢ}[v])`, V (`h / d`).
    #[inline]
    pub fn update(&mut self, input_v: f64) -> f64 {
        // Four partial sums, not one: a single chain of additions would be the
        // per-sample critical path (24 dependent adds), the plays themselves are not.
        let mut sums = [0.0; 4];
        let mut plays = self.plays.chunks_exact_mut(4);
        let mut weights = self.weights.chunks_exact(4);
        for (p, a) in (&mut plays).zip(&mut weights) {
            for k in 0..4 {
                sums[k] += a[k] * (input_v - p[k].update(input_v));
            }
        }
        for (p, a) in plays.into_remainder().iter_mut().zip(weights.remainder()) {
            sums[0] += a * (input_v - p.update(input_v));
        }
        (sums[0] + sums[1]) + (sums[2] + sums[3])
    }

    /// The classical Prandtl–Ishlinskii output after moving to `input_v`:
    /// `(1 − Σaᵢ)·v + Σ aᵢ F_{rᵢ}[v]`, V (the quasi-static position divided by `d`).
    pub fn output(&mut self, input_v: f64) -> f64 {
        input_v - self.update(input_v)
    }

    /// The play operators (for diagnostics).
    pub fn plays(&self) -> &[Play] {
        &self.plays
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_play_follows_its_hand_computed_sequence() {
        // Threshold 1 V from output 0: the band is [v − 1, v + 1] around the output.
        let mut play = Play::new(1.0, 0.0);
        let input = [0.0, 2.0, 3.0, 2.5, 1.0, 1.5, -1.0, 0.0, -3.0, -2.5];
        // By hand: inside the band the output holds; at its edge it is dragged along.
        let expected = [0.0, 1.0, 2.0, 2.0, 2.0, 2.0, 0.0, 0.0, -2.0, -2.0];
        let got: Vec<f64> = input.iter().map(|&v| play.update(v)).collect();
        assert_eq!(got, expected);
    }

    #[test]
    fn a_weighted_sum_follows_its_hand_computed_sequence() {
        // Plays of 1 V and 2 V, weights 0.25 and 0.5.
        let params = PrandtlIshlinskiiParams {
            thresholds_v: vec![1.0, 2.0],
            weights: vec![0.25, 0.5],
        };
        params.validate().unwrap();
        let mut pi = PrandtlIshlinskii::new(&params);
        // Stops v − F: play 1 then play 2, by hand.
        //   v = 3:  F1 = 2, F2 = 1  → stops 1, 2  → 0.25 + 1.0 = 1.25
        //   v = 1:  F1 = 2, F2 = 1  → stops −1, 0 → −0.25
        //   v = −2: F1 = −1, F2 = 0 → stops −1, −2 → −1.25
        //   v = 0:  F1 = −1, F2 = 0 → stops 1, 0  → 0.25
        let sums: Vec<f64> = [3.0, 1.0, -2.0, 0.0]
            .iter()
            .map(|&v| pi.update(v))
            .collect();
        assert_eq!(sums, [1.25, -0.25, -1.25, 0.25]);
        // The classical output (1 − Σa)·v + Σ aᵢ Fᵢ at v = 0: 0.25·(−1) + 0.5·0.
        assert_eq!(pi.output(0.0), -0.25);
    }

    /// A piecewise linear path through `vertices`, `per_segment` samples a segment
    /// (vertices included, so every reversal is a sample at any speed).
    fn path(vertices: &[f64], per_segment: usize) -> Vec<f64> {
        let mut out = vec![vertices[0]];
        for pair in vertices.windows(2) {
            for j in 1..=per_segment {
                out.push(pair[0] + (pair[1] - pair[0]) * j as f64 / per_segment as f64);
            }
        }
        out
    }

    #[test]
    fn the_output_is_rate_independent() {
        // Decaying triangles with minor loops, traversed slowly (7 samples a segment)
        // and 12 times faster-and-finer resampled (84): at the common points the
        // outputs agree, since the operator sees only the path, never time.
        let vertices = [0.0, 150.0, 20.0, 120.0, 60.0, 90.0, 10.0, 75.0, 70.0, 140.0];
        let params = PrandtlIshlinskiiParams::default();
        let run = |per: usize| -> Vec<f64> {
            let mut pi = PrandtlIshlinskii::new(&params);
            path(&vertices, per)
                .into_iter()
                .map(|v| pi.update(v))
                .collect()
        };
        let (slow, fine) = (run(7), run(84));
        let worst = slow
            .iter()
            .enumerate()
            .map(|(k, s)| (s - fine[12 * k]).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-12, "worst difference {worst} V");
        // The loops are real: the output at 75 V depends on where the drive came from.
        let spread = slow.iter().cloned().fold(f64::MIN, f64::max)
            - slow.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread > 20.0, "stop sum spread {spread} V");
    }

    #[test]
    fn the_default_parameters_are_valid() {
        let p = PrandtlIshlinskiiParams::default();
        p.validate().unwrap();
        assert_eq!(p.thresholds_v.len(), p.weights.len());
        // Σ = 0.70 before rounding each weight to 4 decimals.
        let sum: f64 = p.weights.iter().sum();
        assert!((sum - 0.70).abs() < 5e-4, "{sum}");
        // aᵢ ∝ e^{−rᵢ/30 V}, to the rounding.
        for (r, a) in p.thresholds_v.iter().zip(&p.weights) {
            let want = 0.70 * (-r / 30.0).exp()
                / (1..=24)
                    .map(|i| (-5.0 * f64::from(i) / 30.0).exp())
                    .sum::<f64>();
            assert!((a - want).abs() < 6e-5, "r = {r} V: {a} vs {want}");
        }
    }

    #[test]
    fn invalid_parameters_are_refused_by_name() {
        let bad = |thresholds_v: Vec<f64>, weights: Vec<f64>| {
            PrandtlIshlinskiiParams {
                thresholds_v,
                weights,
            }
            .validate()
            .unwrap_err()
        };
        let e = bad(vec![], vec![]);
        assert_eq!(e.field, "plant.prandtl_ishlinskii.thresholds_v");
        let e = bad(vec![1.0, 2.0], vec![0.1]);
        assert_eq!(e.field, "plant.prandtl_ishlinskii.weights");
        assert_eq!(e.value, 1.0);
        let e = bad(vec![2.0, 1.0], vec![0.1, 0.1]);
        assert_eq!(e.field, "plant.prandtl_ishlinskii.thresholds_v");
        assert_eq!(e.value, 1.0);
        let e = bad(vec![0.0], vec![0.1]);
        assert_eq!(e.field, "plant.prandtl_ishlinskii.thresholds_v");
        let e = bad(vec![1.0, 2.0], vec![0.6, f64::NAN]);
        assert_eq!(e.field, "plant.prandtl_ishlinskii.weights");
        let e = bad(vec![1.0, 2.0], vec![0.6, 0.5]);
        assert_eq!(e.field, "plant.prandtl_ishlinskii.weights");
        assert!((e.value - 1.1).abs() < 1e-12);
    }
}
