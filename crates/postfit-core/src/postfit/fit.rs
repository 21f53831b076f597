//! Least-squares polynomial fit of each half line, in the basis of the coefficient
//! convention (README, Architecture: `u ∈ [−1, 1]` over each half line).
//!
//! A half line has `m` samples at phases `u_j = 2j/m − 1`; the drive is
//! `v(u) = Σ_k c_k u^k` (V, `c_0` first). The Vandermonde matrix of the highest order
//! (5) is factorised once by Householder QR (nalgebra), `A = Q R`; because the
//! columns of lower orders are its leading columns, the same factors give every order
//! 2..=5 for both halves: `c = R_k⁻¹ (Qᵀy)_k`, residual² = `‖y‖² − ‖(Qᵀy)_k‖²`. No
//! normal equations are formed.
//!
//! *Value continuity* (optional) asks the fitted drive to be continuous at the two
//! turnarounds: `forward(1) = backward(−1)` and `backward(1) = forward(−1)`. That is
//! an equality-constrained least-squares problem, solved from the unconstrained
//! solution `c_u` by the Lagrange correction `c = c_u − G Cᵀ (C G Cᵀ)⁻¹ C c_u` with
//! `G = (AᵀA)⁻¹ = R⁻¹R⁻ᵀ`.
//!
//! *Order choice*: fixed (default 4, the paper's) or `auto`: the lowest order whose
//! drive differs from the order-5 drive by at most `auto_tolerance_v` RMS in both
//! halves. The residual alone cannot choose: the averaged controller output still
//! carries sensor noise, which dominates the residual of every order from 3 up.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::prescan::AveragedCycle;
use crate::control::{Half, ScanLine};

/// Lowest order fitted.
pub const MIN_ORDER: usize = 2;
/// Highest order fitted.
pub const MAX_ORDER: usize = 5;
/// Columns of the highest-order basis.
const COLS: usize = MAX_ORDER + 1;

/// A polynomial in the phase `u ∈ [−1, 1]` of a half line, volts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Polynomial {
    /// `c_0, c_1, …`: `v(u) = Σ c_k u^k`.
    pub coefficients: Vec<f64>,
}

impl Polynomial {
    /// `v(u)` by Horner's rule.
    #[inline]
    pub fn eval(&self, u: f64) -> f64 {
        self.coefficients
            .iter()
            .rev()
            .fold(0.0, |acc, c| acc * u + c)
    }

    /// The order (number of coefficients − 1).
    pub fn order(&self) -> usize {
        self.coefficients.len().saturating_sub(1)
    }
}

/// How the order is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OrderChoice {
    /// Always this order (2..=5).
    Fixed(usize),
    /// The lowest order within `auto_tolerance_v` of order 5 (module docs).
    Auto,
}

/// Options of a fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitOptions {
    /// The order, fixed or automatic.
    pub order: OrderChoice,
    /// Whether the drive must be value-continuous at the turnarounds.
    pub continuous: bool,
    /// For `Auto`: how close (RMS volts) to the order-5 drive an order must come.
    pub auto_tolerance_v: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            order: OrderChoice::Fixed(4),
            continuous: false,
            auto_tolerance_v: 0.05,
        }
    }
}

/// A fit that cannot be made or used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// The order asked for is outside 2..=5.
    #[error("fit order {0} is outside {MIN_ORDER}..={MAX_ORDER}")]
    BadOrder(usize),
    /// The data do not match the basis.
    #[error("{half:?} half has {got} samples, the basis expects {want}")]
    Length {
        /// The half concerned.
        half: Half,
        /// Samples given.
        got: usize,
        /// Samples expected.
        want: usize,
    },
    /// The drive leaves the amplifier's limits somewhere.
    #[error(
        "{half:?} drive is {drive_v:.3} V at u = {u:.4}, outside the limits {min_v}..{max_v} V"
    )]
    OutOfLimits {
        /// The half concerned.
        half: Half,
        /// Phase where it leaves.
        u: f64,
        /// The drive there, V.
        drive_v: f64,
        /// Lower limit, V.
        min_v: f64,
        /// Upper limit, V.
        max_v: f64,
    },
    /// A drive that refinement cannot work from.
    #[error("{0}")]
    Degenerate(String),
    /// A coefficient is NaN or infinite.
    #[error("{half:?} coefficient c{index} is not a finite number")]
    NotFinite {
        /// The half concerned.
        half: Half,
        /// Index of the coefficient.
        index: usize,
    },
}

/// The RMS residual of one order, both halves.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrderResidual {
    /// The order.
    pub order: usize,
    /// RMS residual of the forward half, V.
    pub forward_rms_v: f64,
    /// RMS residual of the backward half, V.
    pub backward_rms_v: f64,
}

/// A fitted drive: one polynomial per half line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fit {
    /// The trace half's drive.
    pub forward: Polynomial,
    /// The retrace half's drive.
    pub backward: Polynomial,
    /// Whether it was fitted value-continuous at the turnarounds.
    pub continuous: bool,
}

impl Fit {
    /// The polynomial of `half`.
    pub fn half(&self, half: Half) -> &Polynomial {
        match half {
            Half::Forward => &self.forward,
            Half::Backward => &self.backward,
        }
    }

    /// The order (of the longer polynomial).
    pub fn order(&self) -> usize {
        self.forward.order().max(self.backward.order())
    }

    /// The drive over one line, sample by sample (forward then backward), V.
    pub fn drive_line(&self, line: &ScanLine) -> Vec<f64> {
        (0..line.samples())
            .map(|k| {
                let (half, j) = line.locate(k);
                self.half(half).eval(line.phase(j))
            })
            .collect()
    }

    /// Checks that each half has 1 to 6 coefficients, every one finite, and that the
    /// drive stays within
    /// `[min_v, max_v]` at every sample of `line` and at `u = 1` of both halves.
    ///
    /// # Errors
    /// [`FitError::NotFinite`] or [`FitError::OutOfLimits`] at the first offence.
    pub fn check(&self, line: &ScanLine, min_v: f64, max_v: f64) -> Result<(), FitError> {
        for half in [Half::Forward, Half::Backward] {
            let p = self.half(half);
            if p.coefficients.is_empty() || p.coefficients.len() > COLS {
                return Err(FitError::BadOrder(p.coefficients.len().saturating_sub(1)));
            }
            if let Some(index) = p.coefficients.iter().position(|c| !c.is_finite()) {
                return Err(FitError::NotFinite { half, index });
            }
            let phases = (0..line.half_samples())
                .map(|j| line.phase(j))
                .chain(std::iter::once(1.0));
            for u in phases {
                let drive_v = p.eval(u);
                if !(min_v..=max_v).contains(&drive_v) {
                    return Err(FitError::OutOfLimits {
                        half,
                        u,
                        drive_v,
                        min_v,
                        max_v,
                    });
                }
            }
        }
        Ok(())
    }

    /// RMS difference between this drive and `other` over one line of `line`, V.
    pub fn rms_difference_v(&self, other: &Fit, line: &ScanLine) -> f64 {
        let a = self.drive_line(line);
        let b = other.drive_line(line);
        (a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
    }
}

/// A fit with the evidence for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// The fit chosen.
    pub fit: Fit,
    /// Its order.
    pub order: usize,
    /// RMS residual of the chosen fit per half (after the continuity constraint).
    pub residual: OrderResidual,
    /// RMS residual of the unconstrained fit of every order 2..=5.
    pub sweep: Vec<OrderResidual>,
}

/// The QR factors of the half-line basis, computed once per half-line length.
#[derive(Debug, Clone)]
pub struct FitBasis {
    /// Samples per half line.
    samples: usize,
    /// Thin `Q`, row-major `samples × COLS`.
    q: Vec<[f64; COLS]>,
    /// Upper-triangular `R`, `COLS × COLS`.
    r: DMatrix<f64>,
}

/// `Qᵀy` and `‖y‖²` of one half.
struct Projection {
    qty: [f64; COLS],
    yy: f64,
}

impl FitBasis {
    /// The basis for half lines of `samples` samples (`u_j = 2j/samples − 1`).
    pub fn new(samples: usize) -> Self {
        let a = DMatrix::from_fn(samples, COLS, |j, k| {
            (2.0 * j as f64 / samples as f64 - 1.0).powi(k as i32)
        });
        let qr = a.qr();
        let q = qr.q();
        let r = qr.r();
        let q = (0..samples)
            .map(|j| std::array::from_fn(|k| q[(j, k)]))
            .collect();
        Self { samples, q, r }
    }

    /// The basis for the halves of `line`.
    pub fn for_line(line: &ScanLine) -> Self {
        Self::new(line.half_samples())
    }

    /// Samples per half line.
    pub fn samples(&self) -> usize {
        self.samples
    }

    fn project(&self, half: Half, y: &[f64]) -> Result<Projection, FitError> {
        if y.len() != self.samples {
            return Err(FitError::Length {
                half,
                got: y.len(),
                want: self.samples,
            });
        }
        let mut qty = [0.0; COLS];
        let mut yy = 0.0;
        for (row, &v) in self.q.iter().zip(y) {
            for k in 0..COLS {
                qty[k] += row[k] * v;
            }
            yy += v * v;
        }
        Ok(Projection { qty, yy })
    }

    /// Coefficients of order `order` from a projection.
    fn solve(&self, p: &Projection, order: usize) -> Vec<f64> {
        let n = order + 1;
        let r = self.r.view((0, 0), (n, n));
        let b = DVector::from_column_slice(&p.qty[..n]);
        let c = r
            .solve_upper_triangular(&b)
            .expect("the Vandermonde basis has full rank");
        c.iter().copied().collect()
    }

    /// RMS residual of order `order` from a projection, V.
    fn rms(&self, p: &Projection, order: usize) -> f64 {
        let explained: f64 = p.qty[..=order].iter().map(|q| q * q).sum();
        ((p.yy - explained).max(0.0) / self.samples as f64).sqrt()
    }

    /// `‖R_k δ‖²`: the extra squared residual of moving order-`k` coefficients by `δ`.
    fn extra_ss(&self, delta: &[f64]) -> f64 {
        let n = delta.len();
        let r = self.r.view((0, 0), (n, n));
        (r * DVector::from_column_slice(delta)).norm_squared()
    }

    /// Fits both halves of `average` with `options`.
    ///
    /// # Errors
    /// [`FitError::BadOrder`] for a fixed order outside 2..=5, [`FitError::Length`]
    /// when a half does not have the basis's length.
    pub fn fit(
        &self,
        average: &AveragedCycle,
        options: &FitOptions,
    ) -> Result<FitReport, FitError> {
        let forward = self.project(Half::Forward, &average.forward)?;
        let backward = self.project(Half::Backward, &average.backward)?;
        let sweep: Vec<OrderResidual> = (MIN_ORDER..=MAX_ORDER)
            .map(|order| OrderResidual {
                order,
                forward_rms_v: self.rms(&forward, order),
                backward_rms_v: self.rms(&backward, order),
            })
            .collect();
        let order = match options.order {
            OrderChoice::Fixed(k) if (MIN_ORDER..=MAX_ORDER).contains(&k) => k,
            OrderChoice::Fixed(k) => return Err(FitError::BadOrder(k)),
            OrderChoice::Auto => self.auto_order(&forward, &backward, options.auto_tolerance_v),
        };
        let mut cf = self.solve(&forward, order);
        let mut cb = self.solve(&backward, order);
        let (mut ss_f, mut ss_b) = (
            self.rms(&forward, order).powi(2) * self.samples as f64,
            self.rms(&backward, order).powi(2) * self.samples as f64,
        );
        if options.continuous {
            let (nf, nb) = self.make_continuous(&cf, &cb);
            let df: Vec<f64> = nf.iter().zip(&cf).map(|(a, b)| a - b).collect();
            let db: Vec<f64> = nb.iter().zip(&cb).map(|(a, b)| a - b).collect();
            ss_f += self.extra_ss(&df);
            ss_b += self.extra_ss(&db);
            (cf, cb) = (nf, nb);
        }
        let m = self.samples as f64;
        Ok(FitReport {
            fit: Fit {
                forward: Polynomial { coefficients: cf },
                backward: Polynomial { coefficients: cb },
                continuous: options.continuous,
            },
            order,
            residual: OrderResidual {
                order,
                forward_rms_v: (ss_f / m).sqrt(),
                backward_rms_v: (ss_b / m).sqrt(),
            },
            sweep,
        })
    }

    /// The components of `signal` along the basis's orthonormal columns of orders
    /// 0..=`order`, per half (`Qᵀy`: offset, slope, then the shape, each orthogonal
    /// to the lower orders over the half's samples). White noise of variance `s²`
    /// per sample gives each component the variance `s²`.
    ///
    /// # Errors
    /// [`FitError::Length`] when a half does not have the basis's length,
    /// [`FitError::BadOrder`] for an order outside 0..=5.
    pub fn components(
        &self,
        signal: &AveragedCycle,
        order: usize,
    ) -> Result<[Vec<f64>; 2], FitError> {
        if order > MAX_ORDER {
            return Err(FitError::BadOrder(order));
        }
        let forward = self.project(Half::Forward, &signal.forward)?;
        let backward = self.project(Half::Backward, &signal.backward)?;
        Ok([
            forward.qty[..=order].to_vec(),
            backward.qty[..=order].to_vec(),
        ])
    }

    /// The polynomials whose components ([`FitBasis::components`]) are `components`
    /// (`R⁻¹c` per half), made continuous at the turnarounds when `continuous`: of
    /// `components(y, k)`, the order-`k` least-squares fit of `y`, as
    /// [`FitBasis::fit`] makes it.
    pub fn from_components(&self, [forward, backward]: &[Vec<f64>; 2], continuous: bool) -> Fit {
        let solve = |c: &[f64]| {
            let mut qty = [0.0; COLS];
            qty[..c.len()].copy_from_slice(c);
            self.solve(&Projection { qty, yy: 0.0 }, c.len() - 1)
        };
        let (mut cf, mut cb) = (solve(forward), solve(backward));
        if continuous {
            (cf, cb) = self.make_continuous(&cf, &cb);
        }
        Fit {
            forward: Polynomial { coefficients: cf },
            backward: Polynomial { coefficients: cb },
            continuous,
        }
    }

    /// Fits a correction (any signal on both halves) with the same order and
    /// continuity as `like`, for refinement.
    ///
    /// # Errors
    /// [`FitError::Length`] when a half does not have the basis's length.
    pub fn fit_like(&self, signal: &AveragedCycle, like: &Fit) -> Result<Fit, FitError> {
        let options = FitOptions {
            order: OrderChoice::Fixed(like.order()),
            continuous: like.continuous,
            ..FitOptions::default()
        };
        Ok(self.fit(signal, &options)?.fit)
    }

    /// The lowest order within `tolerance_v` RMS of order 5, in both halves.
    fn auto_order(&self, forward: &Projection, backward: &Projection, tolerance_v: f64) -> usize {
        let top_f = self.solve(forward, MAX_ORDER);
        let top_b = self.solve(backward, MAX_ORDER);
        let m = self.samples as f64;
        for order in MIN_ORDER..MAX_ORDER {
            let close = |p: &Projection, top: &[f64]| {
                let mut c = self.solve(p, order);
                c.resize(COLS, 0.0);
                let d: Vec<f64> = c.iter().zip(top).map(|(a, b)| a - b).collect();
                (self.extra_ss(&d) / m).sqrt() <= tolerance_v
            };
            if close(forward, &top_f) && close(backward, &top_b) {
                return order;
            }
        }
        MAX_ORDER
    }

    /// The continuity-constrained coefficients nearest (in the least-squares sense)
    /// to the unconstrained `cf`, `cb` of one order.
    fn make_continuous(&self, cf: &[f64], cb: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = cf.len();
        let r = self.r.view((0, 0), (n, n)).into_owned();
        continuous_projection(cf, cb, &r, &r)
    }
}

/// The coefficients nearest to `cf`, `cb` in the metrics `‖R_f·δ‖`, `‖R_b·δ‖` (the
/// least-squares metrics of each half's basis) that satisfy the turnaround
/// continuity `f(1) = b(−1)`, `b(1) = f(−1)`: `c = c_u − G Cᵀ (C G Cᵀ)⁻¹ C c_u` with
/// `G = blockdiag(R_f⁻¹R_f⁻ᵀ, R_b⁻¹R_b⁻ᵀ)`.
pub(crate) fn continuous_projection(
    cf: &[f64],
    cb: &[f64],
    rf: &DMatrix<f64>,
    rb: &DMatrix<f64>,
) -> (Vec<f64>, Vec<f64>) {
    let n = cf.len();
    let gram_inverse = |r: &DMatrix<f64>| {
        let r_inv = r
            .solve_upper_triangular(&DMatrix::identity(n, n))
            .expect("the basis has full rank");
        &r_inv * r_inv.transpose()
    };
    let alt = |k: usize| if k.is_multiple_of(2) { 1.0 } else { -1.0 };
    // Constraints C·[cf; cb] = 0, rows: f(1) − b(−1), b(1) − f(−1).
    let mut c = DMatrix::zeros(2, 2 * n);
    for k in 0..n {
        c[(0, k)] = 1.0;
        c[(0, n + k)] = -alt(k);
        c[(1, k)] = -alt(k);
        c[(1, n + k)] = 1.0;
    }
    let mut g = DMatrix::zeros(2 * n, 2 * n);
    g.view_mut((0, 0), (n, n)).copy_from(&gram_inverse(rf));
    g.view_mut((n, n), (n, n)).copy_from(&gram_inverse(rb));
    let x = DVector::from_iterator(2 * n, cf.iter().chain(cb).copied());
    let gct = &g * c.transpose();
    let s = &c * &gct;
    let lambda = s
        .lu()
        .solve(&(&c * &x))
        .expect("two independent constraints");
    let y = x - gct * lambda;
    (
        y.rows(0, n).iter().copied().collect(),
        y.rows(n, n).iter().copied().collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    use rand_pcg::Pcg64Mcg;

    const M: usize = 12_500;

    fn sampled(p: &Polynomial, noise_v: f64, seed: u64) -> Vec<f64> {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let n = Normal::new(0.0, noise_v).unwrap();
        (0..M)
            .map(|j| p.eval(2.0 * j as f64 / M as f64 - 1.0) + n.sample(&mut rng))
            .collect()
    }

    fn known() -> (Polynomial, Polynomial) {
        (
            Polynomial {
                coefficients: vec![52.0, 48.0, -3.0, 1.5, 0.8],
            },
            Polynomial {
                coefficients: vec![49.0, -47.0, 2.5, -1.0, -0.6],
            },
        )
    }

    /// The known polynomials with 0.5 V of noise (seeds 3 and 4), as averaged over
    /// `cycles_used`.
    fn known_with_noise(cycles_used: usize) -> AveragedCycle {
        let (f, b) = known();
        AveragedCycle {
            forward: sampled(&f, 0.5, 3),
            backward: sampled(&b, 0.5, 4),
            cycles_used,
        }
    }

    #[test]
    fn recovers_known_coefficients_from_noisy_samples() {
        let (f, b) = known();
        let avg = AveragedCycle {
            forward: sampled(&f, 0.5, 1),
            backward: sampled(&b, 0.5, 2),
            cycles_used: 4,
        };
        let report = FitBasis::new(M).fit(&avg, &FitOptions::default()).unwrap();
        // With σ = 0.5 V on 12 500 samples the coefficients' standard errors are
        // below 0.03 V; 0.1 V is more than 3 of them.
        for (got, want) in report.fit.forward.coefficients.iter().zip(&f.coefficients) {
            assert!((got - want).abs() < 0.1, "forward {got} vs {want}");
        }
        for (got, want) in report.fit.backward.coefficients.iter().zip(&b.coefficients) {
            assert!((got - want).abs() < 0.1, "backward {got} vs {want}");
        }
        // The residual of the true order is the noise.
        assert!((report.residual.forward_rms_v - 0.5).abs() < 0.02);
    }

    #[test]
    fn components_and_back_are_the_least_squares_fit_and_white_noise_has_its_variance() {
        // From a known polynomial with noise: the components turned back into
        // polynomials are the fit of the same order and continuity, coefficient by
        // coefficient.
        let avg = known_with_noise(1);
        let basis = FitBasis::new(M);
        for order in [2, 4, 5] {
            for continuous in [false, true] {
                let options = FitOptions {
                    order: OrderChoice::Fixed(order),
                    continuous,
                    ..FitOptions::default()
                };
                let want = basis.fit(&avg, &options).unwrap().fit;
                let components = basis.components(&avg, order).unwrap();
                assert_eq!(components[0].len(), order + 1);
                let got = basis.from_components(&components, continuous);
                assert_eq!(got.continuous, continuous);
                for (g, w) in [
                    (&got.forward, &want.forward),
                    (&got.backward, &want.backward),
                ] {
                    for (a, b) in g.coefficients.iter().zip(&w.coefficients) {
                        assert!((a - b).abs() < 1e-9 * b.abs().max(1.0), "{a} vs {b}");
                    }
                }
            }
        }
        assert!(matches!(
            basis.components(&avg, 6),
            Err(FitError::BadOrder(6))
        ));
        // White noise of σ per sample: each orthonormal component has variance σ²
        // (200 draws × 6 components; the mean square's standard error is 6 %).
        let zero = Polynomial {
            coefficients: vec![0.0],
        };
        let sigma = 0.3;
        let squares: Vec<f64> = (0..200)
            .flat_map(|seed| {
                let noise = AveragedCycle {
                    forward: sampled(&zero, sigma, 100 + seed),
                    backward: sampled(&zero, sigma, 1000 + seed),
                    cycles_used: 1,
                };
                let [forward, _] = basis.components(&noise, 5).unwrap();
                forward.into_iter().map(|c| c * c)
            })
            .collect();
        let mean = squares.iter().sum::<f64>() / squares.len() as f64;
        assert!(
            (mean / (sigma * sigma) - 1.0).abs() < 0.2,
            "{mean} against σ² = {}",
            sigma * sigma
        );
    }

    #[test]
    fn exact_data_are_fitted_exactly_and_residuals_fall_with_order() {
        let truth = Polynomial {
            coefficients: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        };
        let y = sampled(&truth, 0.0, 0);
        let avg = AveragedCycle {
            forward: y.clone(),
            backward: y,
            cycles_used: 1,
        };
        let basis = FitBasis::new(M);
        let options = FitOptions {
            order: OrderChoice::Fixed(5),
            ..FitOptions::default()
        };
        let report = basis.fit(&avg, &options).unwrap();
        for (got, want) in report
            .fit
            .forward
            .coefficients
            .iter()
            .zip(&truth.coefficients)
        {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
        let rms: Vec<f64> = report.sweep.iter().map(|r| r.forward_rms_v).collect();
        assert!(rms.windows(2).all(|w| w[1] < w[0]), "{rms:?}");
        assert!(rms[3] < 1e-9);
    }

    /// Oracle for the constrained fit: minimise over both halves with the two
    /// constraints eliminated by substitution, solved by a dense SVD least squares.
    fn constrained_by_substitution(fy: &[f64], by: &[f64], order: usize) -> (Vec<f64>, Vec<f64>) {
        let n = order + 1;
        // Unknowns: cf[0..n], cb[2..n] free; cb0, cb1 from the constraints
        //   Σcf = Σ(−1)^k cb,  Σcb = Σ(−1)^k cf.
        // Adding and subtracting: cb0 + Σ_{even k≥2} cb_k = Σ_{even} cf_k,
        //                         −cb1 − Σ_{odd k≥3} cb_k = Σ_{odd} cf_k ... solved below.
        let u = |j: usize| 2.0 * j as f64 / M as f64 - 1.0;
        let free = n + (n - 2);
        let mut a = DMatrix::zeros(2 * M, free);
        let mut y = DVector::zeros(2 * M);
        for j in 0..M {
            let uj = u(j);
            for k in 0..n {
                a[(j, k)] = uj.powi(k as i32);
            }
            y[j] = fy[j];
            // cb0 = Σ_even cf − Σ_{even≥2} cb ; cb1 = −Σ_odd cf − Σ_{odd≥3} cb
            let row = M + j;
            for k in 0..n {
                let coef = if k % 2 == 0 { 1.0 } else { -uj };
                a[(row, k)] = coef;
            }
            for k in 2..n {
                let sub = if k % 2 == 0 { 1.0 } else { uj };
                a[(row, n + k - 2)] = uj.powi(k as i32) - sub;
            }
            y[row] = by[j];
        }
        let sol = a.svd(true, true).solve(&y, 1e-14).unwrap();
        let cf: Vec<f64> = sol.rows(0, n).iter().copied().collect();
        let mut cb = vec![0.0; n];
        let even_f: f64 = cf.iter().step_by(2).sum();
        let odd_f: f64 = cf.iter().skip(1).step_by(2).sum();
        for k in 2..n {
            cb[k] = sol[n + k - 2];
        }
        cb[0] = even_f - (2..n).step_by(2).map(|k| cb[k]).sum::<f64>();
        cb[1] = -odd_f - (3..n).step_by(2).map(|k| cb[k]).sum::<f64>();
        (cf, cb)
    }

    #[test]
    fn continuity_constraint_matches_an_independent_solution_and_holds() {
        let avg = known_with_noise(4);
        let basis = FitBasis::new(M);
        let options = FitOptions {
            continuous: true,
            ..FitOptions::default()
        };
        let report = basis.fit(&avg, &options).unwrap();
        let fit = &report.fit;
        assert!((fit.forward.eval(1.0) - fit.backward.eval(-1.0)).abs() < 1e-9);
        assert!((fit.backward.eval(1.0) - fit.forward.eval(-1.0)).abs() < 1e-9);
        let (cf, cb) = constrained_by_substitution(&avg.forward, &avg.backward, 4);
        for (got, want) in fit.forward.coefficients.iter().zip(&cf) {
            assert!((got - want).abs() < 1e-7, "forward {got} vs {want}");
        }
        for (got, want) in fit.backward.coefficients.iter().zip(&cb) {
            assert!((got - want).abs() < 1e-7, "backward {got} vs {want}");
        }
        // The constrained residual, computed from the correction, equals the direct one.
        let direct = (avg
            .forward
            .iter()
            .enumerate()
            .map(|(j, y)| (y - fit.forward.eval(2.0 * j as f64 / M as f64 - 1.0)).powi(2))
            .sum::<f64>()
            / M as f64)
            .sqrt();
        assert!((report.residual.forward_rms_v - direct).abs() < 1e-9);
    }

    #[test]
    fn without_continuity_the_fit_is_the_unconstrained_solution() {
        let (f, b) = known();
        let avg = AveragedCycle {
            forward: sampled(&f, 0.5, 5),
            backward: sampled(&b, 0.5, 6),
            cycles_used: 4,
        };
        let fit = FitBasis::new(M)
            .fit(&avg, &FitOptions::default())
            .unwrap()
            .fit;
        // Oracle: dense SVD least squares of each half on its own.
        for (half, y) in [(&fit.forward, &avg.forward), (&fit.backward, &avg.backward)] {
            let a = DMatrix::from_fn(M, 5, |j, k| {
                (2.0 * j as f64 / M as f64 - 1.0).powi(k as i32)
            });
            let sol = a
                .svd(true, true)
                .solve(&DVector::from_column_slice(y), 1e-14)
                .unwrap();
            for (got, want) in half.coefficients.iter().zip(sol.iter()) {
                assert!((got - want).abs() < 1e-8, "{got} vs {want}");
            }
        }
        assert!(!fit.continuous);
    }

    #[test]
    fn auto_order_picks_the_lowest_order_close_to_order_5() {
        let (f, b) = known(); // true order 4; the order-4 term is 0.8 V, far above 0.05 V
        let avg = AveragedCycle {
            forward: sampled(&f, 0.2, 7),
            backward: sampled(&b, 0.2, 8),
            cycles_used: 4,
        };
        let options = FitOptions {
            order: OrderChoice::Auto,
            ..FitOptions::default()
        };
        assert_eq!(FitBasis::new(M).fit(&avg, &options).unwrap().order, 4);
        let options = FitOptions {
            order: OrderChoice::Fixed(7),
            ..FitOptions::default()
        };
        assert_eq!(
            FitBasis::new(M).fit(&avg, &options).unwrap_err(),
            FitError::BadOrder(7)
        );
    }

    #[test]
    fn a_drive_that_leaves_the_limits_is_refused() {
        let line = ScanLine::new(100_000.0, 4.0, 10.0, 18.0).unwrap();
        let fit = Fit {
            forward: Polynomial {
                coefficients: vec![78.0, 75.0],
            }, // 153 V at u = 1
            backward: Polynomial {
                coefficients: vec![75.0, -70.0],
            },
            continuous: false,
        };
        match fit.check(&line, 0.0, 150.0) {
            Err(FitError::OutOfLimits {
                half: Half::Forward,
                drive_v,
                ..
            }) => assert!(drive_v > 150.0),
            other => panic!("expected OutOfLimits, got {other:?}"),
        }
        let ok = Fit {
            forward: Polynomial {
                coefficients: vec![75.0, 70.0],
            },
            ..fit
        };
        assert!(ok.check(&line, 0.0, 150.0).is_ok());
    }
}
