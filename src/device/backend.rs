//! `device.kind`: which scanner backends exist, and building the one configured:
//! `simulator` (in-process, from `[simulator]`) or `remote` (a DAQ server over the DAQ
//! protocol, from `[remote]`).
//!
//! A new in-process backend (a DAQ driver) adds its kind to [`KINDS`], a section of
//! its own for its parameters, and an arm in [`build`]; `docs/scanner-backend.md`
//! says what it must implement. Hardware in another process needs no new kind: a DAQ
//! server speaking `postfit.daq.v1` is `remote`.

use postfit_core::physics::{ParamError, ScannerParams};

use super::remote::{RemoteScanner, RemoteSettings};
use super::scanner::{DeviceInfo, Scanner};
use super::simulator::{SimulatedScanner, major_loop_stroke_um, simulator_info};

/// The backends `device.kind` may name.
pub const KINDS: &[&str] = &["simulator", "remote"];

/// Why a backend cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// `device.kind` names no backend.
    #[error("device.kind: `{0}` is not a scanner backend; available: {list}", list = KINDS.join(", "))]
    UnknownKind(String),
    /// The simulator's parameters are invalid.
    #[error("simulator.{}: {} ({})", .0.field, .0.value, .0.expected)]
    Simulator(#[from] ParamError),
    /// The DAQ server cannot be used.
    #[error("device.kind = \"remote\": {0}")]
    Remote(super::ScannerError),
}

/// Builds the backend `kind`: the simulator from `[simulator]` and `seed`, or the
/// DAQ server `[remote]` names (connected, its account of the hardware taken).
///
/// # Errors
/// An unknown kind, parameters the backend refuses, or a DAQ server that does not
/// answer.
pub fn build(
    kind: &str,
    simulator: &ScannerParams,
    seed: u64,
    remote: &RemoteSettings,
) -> Result<Box<dyn Scanner>, BackendError> {
    match kind {
        "simulator" => Ok(Box::new(SimulatedScanner::new(simulator, seed)?)),
        "remote" => Ok(Box::new(
            RemoteScanner::connect(remote).map_err(BackendError::Remote)?,
        )),
        other => Err(BackendError::UnknownKind(other.to_string())),
    }
}

/// What the backend `kind` will report, without starting it (for validating the
/// configuration before anything starts): `None` for a backend known only once it
/// answers (a DAQ server).
///
/// # Errors
/// As [`build`].
pub fn expected_info(
    kind: &str,
    simulator: &ScannerParams,
) -> Result<Option<DeviceInfo>, BackendError> {
    match kind {
        "simulator" => {
            simulator.validate()?;
            Ok(Some(simulator_info(
                simulator,
                major_loop_stroke_um(simulator)?,
            )))
        }
        "remote" => Ok(None),
        other => Err(BackendError::UnknownKind(other.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_kind_is_refused_naming_the_key_and_the_kinds() {
        let err = build(
            "nidaq",
            &ScannerParams::default(),
            1,
            &RemoteSettings::default(),
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(err.starts_with("device.kind"), "{err}");
        assert!(err.contains("nidaq") && err.contains("simulator"), "{err}");
    }

    #[test]
    fn the_simulator_reports_what_its_parameters_say() {
        let params = ScannerParams::default();
        let info = expected_info("simulator", &params).unwrap().unwrap();
        let built = build("simulator", &params, 1, &RemoteSettings::default())
            .unwrap()
            .info();
        assert_eq!(info, built);
        assert_eq!(info.resonance_hz, params.plant.resonance_hz);
        assert!(info.closed_loop && info.min_block_samples == 1);
    }
}
