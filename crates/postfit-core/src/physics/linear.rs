//! Exact discretisation of a damped second-order linear system.
//!
//! The system is `ẍ + 2ζω ẋ + ω² x = ω² w(t)` with unit DC gain. Between two samples
//! the input `w` is taken to move linearly from `w0` to `w1` (first-order hold); a
//! zero-order hold is the special case `w1 == w0`. For an input that really is
//! piecewise linear the update is exact: it is the matrix exponential of the
//! system augmented with the input and its slope, computed once with nalgebra.
//!
//! The same block serves the scanner's mechanics (eq. 1) and the 2nd-order
//! Butterworth band limit in front of the hysteresis (ζ = 1/√2).

use nalgebra::Matrix4;

/// One sample period of `ẍ + 2ζω ẋ + ω² x = ω² w`, precomputed.
#[derive(Debug, Clone)]
pub struct SecondOrder {
    /// State transition `e^{A dt}`, row-major: the free response over one sample.
    phi: [[f64; 2]; 2],
    /// Response to a constant input of 1 held over the sample.
    hold: [f64; 2],
    /// Response to an input that ramps from 0 to 1 over the sample.
    ramp: [f64; 2],
}

/// The state of a [`SecondOrder`]: position and velocity.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SecondOrderState {
    /// Output (position), in the input's units.
    pub x: f64,
    /// Its time derivative, in the input's units per second.
    pub v: f64,
}

impl SecondOrder {
    /// Discretises the system with natural frequency `natural_hz`, damping ratio
    /// `damping` and sample period `dt_s`.
    pub fn new(natural_hz: f64, damping: f64, dt_s: f64) -> Self {
        let w = 2.0 * std::f64::consts::PI * natural_hz;
        // Augmented state [x, v, w, dw/dt]: the input holds its slope over the sample.
        #[rustfmt::skip]
        let m = Matrix4::new(
            0.0,    1.0,                  0.0,   0.0,
            -w * w, -2.0 * damping * w,   w * w, 0.0,
            0.0,    0.0,                  0.0,   1.0,
            0.0,    0.0,                  0.0,   0.0,
        ) * dt_s;
        let e = m.exp();
        Self {
            phi: [[e[(0, 0)], e[(0, 1)]], [e[(1, 0)], e[(1, 1)]]],
            hold: [e[(0, 2)], e[(1, 2)]],
            // The slope column multiplies (w1 - w0) / dt.
            ramp: [e[(0, 3)] / dt_s, e[(1, 3)] / dt_s],
        }
    }

    /// Advances `state` by one sample while the input moves linearly from `w0` to `w1`.
    #[inline(always)]
    pub fn step(&self, state: &mut SecondOrderState, w0: f64, w1: f64) {
        self.step_by(state, w0, w1 - w0);
    }

    /// As [`Self::step`], with the input's change over the sample given as `dw`.
    #[inline(always)]
    pub fn step_by(&self, state: &mut SecondOrderState, w0: f64, dw: f64) {
        let x = self.phi[0][0] * state.x
            + self.phi[0][1] * state.v
            + self.hold[0] * w0
            + self.ramp[0] * dw;
        let v = self.phi[1][0] * state.x
            + self.phi[1][1] * state.v
            + self.hold[1] * w0
            + self.ramp[1] * dw;
        state.x = x;
        state.v = v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Unit step response of the underdamped system, from the textbook.
    fn analytic_step(natural_hz: f64, damping: f64, t: f64) -> f64 {
        let w = 2.0 * std::f64::consts::PI * natural_hz;
        let wd = w * (1.0 - damping * damping).sqrt();
        1.0 - (-damping * w * t).exp()
            * ((wd * t).cos() + damping / (1.0 - damping * damping).sqrt() * (wd * t).sin())
    }

    /// Unit ramp (w = t) response of the underdamped system, from the textbook.
    fn analytic_ramp(natural_hz: f64, damping: f64, t: f64) -> f64 {
        let w = 2.0 * std::f64::consts::PI * natural_hz;
        let wd = w * (1.0 - damping * damping).sqrt();
        t - 2.0 * damping / w
            + (-damping * w * t).exp()
                * (2.0 * damping / w * (wd * t).cos()
                    + (2.0 * damping * damping - 1.0) / wd * (wd * t).sin())
    }

    #[test]
    fn zero_order_hold_equals_the_analytic_step_response() {
        let dt = 1e-5;
        let sys = SecondOrder::new(2000.0, 0.05, dt);
        let mut s = SecondOrderState::default();
        for k in 1..=5000 {
            sys.step(&mut s, 1.0, 1.0);
            let want = analytic_step(2000.0, 0.05, k as f64 * dt);
            assert!((s.x - want).abs() < 1e-12, "k={k}: {} vs {want}", s.x);
        }
    }

    #[test]
    fn first_order_hold_equals_the_analytic_ramp_response() {
        let dt = 1e-5;
        let sys = SecondOrder::new(2000.0, 0.05, dt);
        let mut s = SecondOrderState::default();
        for k in 1..=3000 {
            let (t0, t1) = ((k - 1) as f64 * dt, k as f64 * dt);
            sys.step(&mut s, t0, t1);
            let want = analytic_ramp(2000.0, 0.05, t1);
            assert!((s.x - want).abs() < 1e-14, "k={k}: {} vs {want}", s.x);
        }
    }
}
