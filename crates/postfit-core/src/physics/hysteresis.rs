//! The Bouc–Wen hysteresis of eq. (2), advanced exactly over one monotone input step.
//!
//! Eq. (2), `ḣ = α d v̇ − β |v̇| h − γ v̇ |h|`, is rate-independent: dividing by `v̇`
//! gives `dh/dv = αd − β sgn(dv) h − γ |h|`, an ODE in the input itself. Within one
//! monotone step it is linear in `h` on each side of `h = 0`, so its solution is a
//! piecewise exponential with at most one switch (where `h` crosses zero). That makes
//! the increment per DAC step exact, whatever the step size.
//!
//! Units: `h` in µm, `v` in V, `β`, `γ` in 1/V, `αd` in µm/V.

/// The coefficients of eq. (2) at one moment (drift may move them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoucWen {
    /// `α·d`, µm/V: the slope with which `h` follows the input from `h = 0`.
    pub alpha_d_um_per_v: f64,
    /// `β`, 1/V: the direction-symmetric part of the loop's shape.
    pub beta_per_v: f64,
    /// `γ`, 1/V: the direction-asymmetric part of the loop's shape.
    pub gamma_per_v: f64,
}

impl BoucWen {
    /// Returns `h` after the input has moved monotonically by `dv` volts from a state
    /// `h0` (µm). Exact for any `dv`, provided `αd ≥ 0` and `β ≥ |γ|` (the loops are
    /// then bounded; [`crate::physics::PlantParams::validate`] enforces it).
    #[inline]
    pub fn advance(&self, h0: f64, dv: f64) -> f64 {
        // Falling input is rising input for g = −h: dg/dw = αd − β g − γ|g|, w = −v.
        if dv >= 0.0 {
            self.advance_rising(h0, dv)
        } else {
            -self.advance_rising(-h0, -dv)
        }
    }

    /// `dh/dv = a − β h − γ|h|` for a rising input (`dv ≥ 0`).
    #[inline(always)]
    fn advance_rising(&self, h0: f64, dv: f64) -> f64 {
        let a = self.alpha_d_um_per_v;
        let mut h = h0;
        let mut rest = dv;
        if h < 0.0 {
            // Below zero, |h| = −h: dh/dv = a − (β − γ) h, which pulls h up towards 0.
            let lambda = self.beta_per_v - self.gamma_per_v;
            let rate = a - lambda * h;
            let end = h + rate * relaxation(lambda, rest);
            // The solution moves monotonically; if it ends below zero it never crossed.
            if end <= 0.0 || rate <= 0.0 {
                return end;
            }
            // The input span after which h reaches 0: rate · relaxation(λ, s) = −h.
            let target = -h / rate;
            let to_zero = if (lambda * target).abs() < 1e-12 {
                target
            } else {
                -(-lambda * target).ln_1p() / lambda
            };
            if to_zero >= rest {
                // Rounding: the crossing lies at the very end of the step.
                return end.min(0.0);
            }
            h = 0.0;
            rest -= to_zero;
        }
        // At or above zero, |h| = h: dh/dv = a − (β + γ) h.
        let lambda = self.beta_per_v + self.gamma_per_v;
        h + (a - lambda * h) * relaxation(lambda, rest)
    }

    /// `dh/dv` at state `h` for an input moving in the direction of `sign` (±1): the
    /// right-hand side of eq. (2) divided by `v̇`, for oracles and diagnostics.
    pub fn slope(&self, h: f64, sign: f64) -> f64 {
        self.alpha_d_um_per_v - self.beta_per_v * sign * h - self.gamma_per_v * h.abs()
    }
}

/// `(1 − e^{−λs}) / λ`: how far a linear relaxation `y' = r − λ y` moves per unit
/// initial rate `r` over an input span `s` (equals `s` when `λ = 0`).
#[inline(always)]
fn relaxation(lambda: f64, s: f64) -> f64 {
    let x = lambda * s;
    if x.abs() < 1e-3 {
        // Taylor series s·(1 − x/2 + x²/6 − x³/24 + x⁴/120); the first omitted term is
        // below 1e-18 relative. Evaluated by Estrin's scheme (pairs in parallel) rather
        // than Horner's: this is on the simulator's per-sample critical path.
        const C2: f64 = -1.0 / 2.0;
        const C3: f64 = 1.0 / 6.0;
        const C4: f64 = -1.0 / 24.0;
        const C5: f64 = 1.0 / 120.0;
        let x2 = x * x;
        let low = 1.0 + C2 * x;
        let high = C3 + C4 * x;
        s * (low + x2 * (high + x2 * C5))
    } else {
        -(-x).exp_m1() / lambda
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_bw() -> BoucWen {
        BoucWen {
            alpha_d_um_per_v: 0.49 * 0.1885,
            beta_per_v: 0.015,
            gamma_per_v: 0.005,
        }
    }

    /// Fine-step RK4 of dh/dv over `dv`, the oracle for the closed form.
    fn rk4(bw: &BoucWen, h0: f64, dv: f64, steps: usize) -> f64 {
        let sign = dv.signum();
        let f = |h: f64| bw.slope(h, sign);
        let dz = dv / steps as f64;
        let mut h = h0;
        for _ in 0..steps {
            let k1 = f(h);
            let k2 = f(h + 0.5 * dz * k1);
            let k3 = f(h + 0.5 * dz * k2);
            let k4 = f(h + dz * k3);
            h += dz / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
        }
        h
    }

    #[test]
    fn closed_form_equals_fine_step_rk4() {
        let bw = default_bw();
        // Small DAC-like steps, large jumps, both directions, and starts on both sides
        // of zero so that the zero crossing inside a step is exercised.
        let cases = [
            (0.0, 1e-4),
            (0.0, -1e-4),
            (2.0, 0.01),
            (-2.0, 0.01),
            (-0.3, 5.0),
            (0.3, -5.0),
            (4.0, -80.0),
            (-4.0, 150.0),
            (-9.0, 0.5),
            (1e-6, -1e-3),
        ];
        for (h0, dv) in cases {
            let exact = bw.advance(h0, dv);
            // The kink at h = 0 costs RK4 its order there; enough steps keep it exact
            // to well below the tolerance.
            let reference = rk4(&bw, h0, dv, 200_000);
            assert!(
                (exact - reference).abs() < 1e-9,
                "h0={h0} dv={dv}: closed form {exact} vs rk4 {reference}"
            );
        }
    }

    #[test]
    fn many_small_steps_equal_one_large_step() {
        let bw = default_bw();
        let (mut h, h0) = (-1.5, -1.5);
        for _ in 0..10_000 {
            h = bw.advance(h, 0.003);
        }
        assert!((h - bw.advance(h0, 30.0)).abs() < 1e-12);
    }

    #[test]
    fn literal_coefficients_without_shape_terms_are_linear() {
        let bw = BoucWen {
            alpha_d_um_per_v: 0.1,
            beta_per_v: 0.0,
            gamma_per_v: 0.0,
        };
        assert!((bw.advance(0.2, 3.0) - 0.5).abs() < 1e-15);
        assert!((bw.advance(0.2, -3.0) + 0.1).abs() < 1e-15);
    }
}
