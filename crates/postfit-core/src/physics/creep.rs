//! Logarithmic creep of the piezo, as a bank of first-order lags.
//!
//! After a step `Δu` of the piezo's quasi-static displacement, a real piezo goes on
//! moving in the same direction by a fixed fraction per decade of time:
//!
//! `x_c(t) = γ · Δu · log10(1 + t/τ)`.
//!
//! As a linear operator on `u` that step response is the superposition
//!
//! `ln(1 + t/τ) = ∫ (1 − e^{−t/θ}) · e^{−τ/θ} d(ln θ)` over all `θ > 0`
//!
//! (Frullani's integral, with `s = 1/θ`: `∫₀^∞ (e^{−sτ} − e^{−s(τ+t)}) ds/s`). On a grid
//! of `n` lags per decade, `θⱼ = τ · 10^{j/n}`, the integrand is smooth in `ln θ` and
//! the sum converges geometrically: a lag of time constant `θⱼ` with weight
//! `cⱼ = (γ/n) · e^{−τ/θⱼ}` gives `Σ cⱼ (1 − e^{−t/θⱼ}) = γ log10(1 + t/τ)` to about
//! 1e-4 relative with `n = 3`. Lags below `τ/30` weigh less than e^{−30} and are left
//! out; the bank ends at the horizon `θ_max`, after which creep saturates (the law then
//! falls short by about `t/θ_max` nepers: within 1 % up to a tenth of the horizon).
//!
//! Each lag follows the input exactly for a zero-order-held input:
//! `z ← u + (z − u)·e^{−Δt/θ}`, stable for every `Δt` (the factor is in (0, 1)).
//!
//! Units: `u` and the output in µm, times in s, `γ` dimensionless (per decade).

/// Lags per decade of time constant.
pub const LAGS_PER_DECADE: u32 = 3;

/// The shortest lag, as a fraction of `τ` (its weight is below e^{−30}).
const SHORTEST_LAG_PER_TAU: f64 = 1.0 / 30.0;

/// One first-order lag of the bank.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Lag {
    /// Its weight `cⱼ`, dimensionless.
    weight: f64,
    /// Its time constant `θⱼ`, s.
    tau_s: f64,
    /// `e^{−Δt/θⱼ}` for one sample.
    decay: f64,
    /// Its state: the input it has followed to, µm.
    state_um: f64,
}

/// The creep operator in motion.
#[derive(Debug, Clone, PartialEq)]
pub struct Creep {
    /// The lags, shortest first.
    lags: Vec<Lag>,
}

impl Creep {
    /// A creep operator at rest (input and output 0) with step response
    /// `gamma · log10(1 + t/tau_s)` up to about `horizon_s / 10`, stepped every `dt_s`.
    /// The arguments are those [`crate::physics::PlantParams::validate`] accepts
    /// (`gamma ≥ 0`, `tau_s > 0`, `horizon_s ≥ 10 tau_s`, `dt_s > 0`).
    pub fn new(gamma: f64, tau_s: f64, horizon_s: f64, dt_s: f64) -> Self {
        let n = f64::from(LAGS_PER_DECADE);
        let first = (n * SHORTEST_LAG_PER_TAU.log10()).floor() as i64;
        let last = (n * (horizon_s / tau_s).log10() + 1e-9).floor() as i64;
        let lags = (first..=last)
            .map(|j| {
                let theta = tau_s * 10f64.powf(j as f64 / n);
                Lag {
                    weight: gamma / n * (-tau_s / theta).exp(),
                    tau_s: theta,
                    decay: (-dt_s / theta).exp(),
                    state_um: 0.0,
                }
            })
            .collect();
        Self { lags }
    }

    /// Holds `input_um` for one sample and returns the creep at its end, µm.
    #[inline]
    pub fn step(&mut self, input_um: f64) -> f64 {
        // Four partial sums: one chain of ~20 dependent adds would be the critical path.
        let mut sums = [0.0; 4];
        let mut chunks = self.lags.chunks_exact_mut(4);
        for chunk in &mut chunks {
            for (sum, lag) in sums.iter_mut().zip(chunk) {
                lag.state_um = input_um + (lag.state_um - input_um) * lag.decay;
                *sum += lag.weight * lag.state_um;
            }
        }
        for lag in chunks.into_remainder() {
            lag.state_um = input_um + (lag.state_um - input_um) * lag.decay;
            sums[0] += lag.weight * lag.state_um;
        }
        (sums[0] + sums[1]) + (sums[2] + sums[3])
    }

    /// Holds `input_um` for `seconds` (any length, in one exact step) and returns the
    /// creep at the end, µm.
    pub fn hold(&mut self, input_um: f64, seconds: f64) -> f64 {
        for lag in &mut self.lags {
            let decay = (-seconds.max(0.0) / lag.tau_s).exp();
            lag.state_um = input_um + (lag.state_um - input_um) * decay;
        }
        self.output_um()
    }

    /// The creep now, µm.
    pub fn output_um(&self) -> f64 {
        self.lags.iter().map(|l| l.weight * l.state_um).sum()
    }

    /// The bank's step response at `t_s` for a unit step at 0 (what the lags add up to,
    /// without stepping them).
    pub fn step_response(&self, t_s: f64) -> f64 {
        self.lags
            .iter()
            .map(|l| l.weight * -(-t_s / l.tau_s).exp_m1())
            .sum()
    }

    /// How many lags the bank holds.
    pub fn lags(&self) -> usize {
        self.lags.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The log law of the module doc.
    fn law(gamma: f64, tau_s: f64, t_s: f64) -> f64 {
        gamma * (1.0 + t_s / tau_s).log10()
    }

    #[test]
    fn a_stepped_unit_step_follows_the_log_law_over_six_decades() {
        // γ = 2 %/decade, τ = 0.1 s, horizon 10⁴ s, stepped at 1 ms up to 100 s: the
        // response sampled at 1 ms … 100 s (from τ/100 to horizon/100) is within 0.3 %
        // of γ log10(1 + t/τ). Tolerance: quadrature ripple ≈ 1e-4, truncation at the
        // horizon ≈ (t/θ_max)/ln(1 + t/τ) = 0.14 % at 100 s.
        let (gamma, tau, horizon, dt) = (0.02, 0.1, 1e4, 1e-3);
        let mut creep = Creep::new(gamma, tau, horizon, dt);
        let checks = [1e-3, 1e-2, 0.1, 1.0, 10.0, 100.0];
        let mut next = 0;
        let steps = (100.0 / dt).round() as usize;
        for k in 1..=steps {
            let out = creep.step(1.0);
            let t = k as f64 * dt;
            if next < checks.len() && (t - checks[next]).abs() < dt / 2.0 {
                let want = law(gamma, tau, t);
                let rel = (out - want) / want;
                assert!(
                    rel.abs() < 3e-3,
                    "t = {t} s: creep {out}, log law {want} ({:.4} %)",
                    100.0 * rel
                );
                next += 1;
            }
        }
        assert_eq!(next, checks.len(), "every check time was reached");
    }

    #[test]
    fn the_bank_saturates_beyond_its_horizon_and_is_linear() {
        let creep = Creep::new(0.01, 0.1, 1e3, 1e-5);
        // 3 lags a decade from τ/30 to 10⁴ τ: 5 + 12 + 1 = 18.
        assert_eq!(creep.lags(), 18);
        // Far beyond the horizon the response stops growing.
        let (a, b) = (creep.step_response(1e6), creep.step_response(1e7));
        assert!((b - a).abs() < 1e-9, "{a} vs {b}");
        // A stepped run equals the closed-form response of the bank (linearity and the
        // exact update), and a held step of the same length equals both.
        let mut stepped = creep.clone();
        let mut out = 0.0;
        for _ in 0..20_000 {
            out = stepped.step(2.5);
        }
        let t = 20_000.0 * 1e-5;
        assert!((out - 2.5 * creep.step_response(t)).abs() < 1e-12);
        let mut held = creep.clone();
        assert!((held.hold(2.5, t) - out).abs() < 1e-12);
    }

    #[test]
    fn going_back_undoes_the_creep() {
        // Up by 1 for 10 s, then back to 0: the creep decays back towards 0 (it is a
        // linear operator on u, with no memory of its own beyond the lags).
        let mut creep = Creep::new(0.01, 0.1, 1e4, 1e-3);
        let up = creep.hold(1.0, 10.0);
        let back = creep.hold(0.0, 1e6);
        assert!(up > 0.019 && up < 0.021, "{up}");
        assert!(back.abs() < 1e-6, "{back}");
    }
}
