//! `device.kind`: which scanner backends exist, and building the one configured.
//!
//! A new backend (a DAQ) adds its kind to [`KINDS`], a section of its own for its
//! parameters, and an arm in [`build`]; `docs/scanner-backend.md` says what it must
//! implement.

use postfit_core::physics::{ParamError, ScannerParams};

use super::scanner::{DeviceInfo, Scanner};
use super::simulator::{SimulatedScanner, major_loop_stroke_um, simulator_info};

/// The backends `device.kind` may name.
pub const KINDS: &[&str] = &["simulator"];

/// Why a backend cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// `device.kind` names no backend.
    #[error("device.kind: `{0}` is not a scanner backend; available: {list}", list = KINDS.join(", "))]
    UnknownKind(String),
    /// The simulator's parameters are invalid.
    #[error("simulator.{}: {} ({})", .0.field, .0.value, .0.expected)]
    Simulator(#[from] ParamError),
}

/// Builds the backend `kind` (the simulator from `[simulator]` and `seed`).
///
/// # Errors
/// An unknown kind, or parameters the backend refuses.
pub fn build(
    kind: &str,
    simulator: &ScannerParams,
    seed: u64,
) -> Result<Box<dyn Scanner>, BackendError> {
    match kind {
        "simulator" => Ok(Box::new(SimulatedScanner::new(simulator, seed)?)),
        other => Err(BackendError::UnknownKind(other.to_string())),
    }
}

/// What the backend `kind` will report, without starting it (for validating the
/// configuration before anything starts).
///
/// # Errors
/// As [`build`].
pub fn expected_info(kind: &str, simulator: &ScannerParams) -> Result<DeviceInfo, BackendError> {
    match kind {
        "simulator" => {
            simulator.validate()?;
            Ok(simulator_info(simulator, major_loop_stroke_um(simulator)?))
        }
        other => Err(BackendError::UnknownKind(other.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_kind_is_refused_naming_the_key_and_the_kinds() {
        let err = build("nidaq", &ScannerParams::default(), 1)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.starts_with("device.kind"), "{err}");
        assert!(err.contains("nidaq") && err.contains("simulator"), "{err}");
    }

    #[test]
    fn the_simulator_reports_what_its_parameters_say() {
        let params = ScannerParams::default();
        let info = expected_info("simulator", &params).unwrap();
        let built = build("simulator", &params, 1).unwrap().info();
        assert_eq!(info, built);
        assert_eq!(info.resonance_hz, params.plant.resonance_hz);
        assert!(info.closed_loop && info.min_block_samples == 1);
    }
}
