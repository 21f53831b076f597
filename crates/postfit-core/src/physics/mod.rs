//! The simulated world: the piezo x-scanner of eqs (1)–(2) (or, instead of eq. (2),
//! Prandtl–Ishlinskii hysteresis, and optionally creep), its displacement sensor, slow
//! drift of its parameters, and the sample it scans.
//!
//! Everything here is synchronous and deterministic: it steps on an explicit sample
//! period, draws noise from seeded generators, and never reads a clock. Units: µm,
//! V, s, Hz, unless a name says otherwise. The defaults are those listed in `[simulator]` of deploy/postfitd.toml
//! (and printed by `postfit-sim params`).

pub mod creep;
pub mod drift;
pub mod hysteresis;
pub mod linear;
pub mod plant;
pub mod prandtl_ishlinskii;
pub mod sample;
pub mod scanner;
pub mod sensor;

pub use creep::Creep;
pub use drift::{Drift, DriftParams, DriftState};
pub use hysteresis::BoucWen;
pub use plant::{HysteresisModel, Plant, PlantParams};
pub use prandtl_ishlinskii::{PrandtlIshlinskii, PrandtlIshlinskiiParams};
pub use sample::{Grating, GratingParams};
pub use scanner::{ScannerModel, ScannerParams, StepOutput};
pub use sensor::{Sensor, SensorParams};

/// A physics parameter that cannot describe a real scanner.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid simulator parameter `{field}` = {value}: {expected}")]
pub struct ParamError {
    /// Dotted path of the offending parameter, as in the TOML file.
    pub field: &'static str,
    /// The value given.
    pub value: f64,
    /// What would have been accepted.
    pub expected: &'static str,
}

/// Returns `Ok` when `value` is finite and strictly positive.
pub(crate) fn positive(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ParamError {
            field,
            value,
            expected: "a finite number > 0",
        })
    }
}

/// Returns `Ok` when `value` is finite and not negative.
pub(crate) fn non_negative(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(ParamError {
            field,
            value,
            expected: "a finite number ≥ 0",
        })
    }
}

/// Returns `Ok` when `value` is finite.
pub(crate) fn finite(field: &'static str, value: f64) -> Result<(), ParamError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(ParamError {
            field,
            value,
            expected: "a finite number",
        })
    }
}
