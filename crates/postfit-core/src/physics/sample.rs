//! The sample under the tip: a square calibration grating with fine features.
//!
//! Raised squares of side `duty · pitch` on a square lattice of period `pitch`
//! (like the Ted Pella grating of the paper's Fig. 5). Each square carries narrow
//! ridges running along y, narrower than the displacement sensor's noise, so that
//! x-jitter of the drive blurs them visibly while distortion shows as pitch drift.

use serde::{Deserialize, Serialize};

use super::{ParamError, finite, non_negative, positive};

/// Parameters of the grating.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GratingParams {
    /// Lattice period in x and y, µm.
    pub pitch_um: f64,
    /// Fraction of the period covered by a square, in each direction (0..1).
    pub duty: f64,
    /// Height of a square above the floor, µm.
    pub height_um: f64,
    /// Period of the fine ridges on top of the squares, µm.
    pub fine_pitch_um: f64,
    /// Width of one fine ridge, µm.
    pub fine_width_um: f64,
    /// Height of the fine ridges above the square's top, µm.
    pub fine_height_um: f64,
    /// Position of a lattice corner in x, µm (where the first square starts).
    pub origin_x_um: f64,
    /// Position of a lattice corner in y, µm.
    pub origin_y_um: f64,
}

impl Default for GratingParams {
    fn default() -> Self {
        Self {
            pitch_um: 3.0,
            duty: 0.5,
            height_um: 0.1,
            fine_pitch_um: 0.3,
            fine_width_um: 0.08,
            fine_height_um: 0.01,
            origin_x_um: 0.0,
            origin_y_um: 0.0,
        }
    }
}

impl GratingParams {
    /// Checks the parameters.
    ///
    /// # Errors
    /// The first parameter out of its range, by name.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("grating.pitch_um", self.pitch_um)?;
        if !(self.duty > 0.0 && self.duty < 1.0) {
            return Err(ParamError {
                field: "grating.duty",
                value: self.duty,
                expected: "between 0 and 1",
            });
        }
        non_negative("grating.height_um", self.height_um)?;
        positive("grating.fine_pitch_um", self.fine_pitch_um)?;
        positive("grating.fine_width_um", self.fine_width_um)?;
        non_negative("grating.fine_height_um", self.fine_height_um)?;
        finite("grating.origin_x_um", self.origin_x_um)?;
        finite("grating.origin_y_um", self.origin_y_um)
    }
}

/// A grating ready to be sampled.
#[derive(Debug, Clone)]
pub struct Grating {
    /// The validated parameters.
    params: GratingParams,
}

impl Grating {
    /// A grating with the given parameters.
    ///
    /// # Errors
    /// A parameter that fails [`GratingParams::validate`].
    pub fn new(params: &GratingParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self {
            params: params.clone(),
        })
    }

    /// The height at `(x_um, y_um)`, µm.
    pub fn height_um(&self, x_um: f64, y_um: f64) -> f64 {
        let p = &self.params;
        let fx = frac((x_um - p.origin_x_um) / p.pitch_um);
        let fy = frac((y_um - p.origin_y_um) / p.pitch_um);
        if fx >= p.duty || fy >= p.duty {
            return 0.0;
        }
        let along = frac(fx * p.pitch_um / p.fine_pitch_um) * p.fine_pitch_um;
        let ridge = if along < p.fine_width_um {
            p.fine_height_um
        } else {
            0.0
        };
        p.height_um + ridge
    }

    /// The parameters.
    pub fn params(&self) -> &GratingParams {
        &self.params
    }
}

/// `x − ⌊x⌋ ∈ [0, 1)`, without the libm `fmod` that `rem_euclid` costs (this runs
/// every sample of a frame). Exact for |x| < 2^52; a NaN gives NaN (no square).
#[inline]
fn frac(x: f64) -> f64 {
    if x.is_nan() {
        return f64::NAN;
    }
    if x.abs() >= 4_503_599_627_370_496.0 {
        return 0.0;
    }
    let t = x as i64 as f64;
    let f = x - t;
    if f < 0.0 { f + 1.0 } else { f }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frac_equals_rem_euclid() {
        for x in [
            0.0,
            0.25,
            1.0,
            2.75,
            -0.25,
            -1.0,
            -3.5,
            1e10 + 0.5,
            -7.0 / 3.0,
        ] {
            assert!(
                (frac(x) - x.rem_euclid(1.0)).abs() < 1e-12,
                "{x}: {} vs {}",
                frac(x),
                x.rem_euclid(1.0)
            );
        }
    }

    #[test]
    fn squares_ridges_and_floor_are_where_the_parameters_put_them() {
        let g = Grating::new(&GratingParams::default()).unwrap();
        assert_eq!(g.height_um(2.0, 0.5), 0.0); // beyond the square in x (duty 0.5 of 3 µm)
        assert_eq!(g.height_um(0.5, 2.0), 0.0); // beyond it in y
        assert!((g.height_um(0.02, 0.5) - 0.11).abs() < 1e-15); // on a ridge
        assert!((g.height_um(0.2, 0.5) - 0.1).abs() < 1e-15); // between ridges
        assert!((g.height_um(3.2, 3.5) - 0.1).abs() < 1e-15); // next lattice cell
    }
}
