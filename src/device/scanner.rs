//! The hardware boundary: the [`Scanner`] trait a backend implements (the simulator,
//! the recording backend of the tests, a real DAQ), and the types it speaks.
//!
//! The trait is narrow on purpose: a block of drive samples out (the x drive and the
//! y position of each), the same block of readings back, the sensor switched, time
//! told, and what the hardware is ([`DeviceInfo`]). The backend paces the block by its
//! own sample clock; the device thread is the only caller and never sleeps to pace it.
//! Every call can fail with a typed [`ScannerError`]; the device turns it into a fault
//! and a park. `docs/scanner-backend.md` is the contract in full.

/// What the hardware is, as the backend reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceInfo {
    /// "simulator" or the DAQ's name.
    pub kind: String,
    /// Controller, DAC and ADC rate, Hz.
    pub sample_rate_hz: f64,
    /// Lowest drive, V.
    pub drive_min_v: f64,
    /// Highest drive, V.
    pub drive_max_v: f64,
    /// The x positions the drive reaches (the extremes of the quasi-static hysteresis
    /// loop over the full drive range), µm, lowest first.
    pub stroke_um: (f64, f64),
    /// The y positions the slow axis reaches, µm, lowest first: the images' y range
    /// (`y_offset_um ± range_um/2`) must lie inside it.
    pub y_stroke_um: (f64, f64),
    /// The first resonance of the x axis, Hz; 0 when unknown.
    pub resonance_hz: f64,
    /// The damping ratio ζ of that resonance; 0 when unknown.
    pub damping: f64,
    /// Static gain of drive to x position, µm/V; 0 when unknown.
    pub gain_um_per_v: f64,
    /// −3 dB bandwidth of the displacement sensor, Hz; 0 when unknown.
    pub sensor_bandwidth_hz: f64,
    /// Fewest samples [`Scanner::transfer`] accepts in one call.
    pub min_block_samples: usize,
    /// Most samples [`Scanner::transfer`] accepts in one call.
    pub max_block_samples: usize,
    /// Whether the reading of sample `n` is back before sample `n + 1` must be
    /// written, at the sample rate: what a closed loop (the approach, the prescan)
    /// needs. A DAQ that buffers blocks says `false`, and prescans are refused on it.
    pub closed_loop: bool,
}

/// A backend's [`DeviceInfo`] that the device cannot work with: each bad field, named.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the {kind:?} backend reports a DeviceInfo the device cannot use: {}", problems.join("; "))]
pub struct InvalidDeviceInfo {
    /// The backend's `kind`.
    pub kind: String,
    /// One sentence per bad field, each starting with the field's name.
    pub problems: Vec<String>,
}

impl DeviceInfo {
    /// Checks what the device relies on: a positive sample rate, a drive range and
    /// strokes in order, figures that are numbers (0 where unknown, never negative),
    /// and block bounds of at least one sample with the least at most the most.
    ///
    /// # Errors
    /// [`InvalidDeviceInfo`] naming every bad field.
    pub fn validate(&self) -> Result<(), InvalidDeviceInfo> {
        let mut problems = Vec::new();
        let mut bad = |field: &str, why: String| problems.push(format!("{field} {why}"));
        if self.kind.trim().is_empty() {
            bad("kind", "is empty: a backend names itself".into());
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            bad(
                "sample_rate_hz",
                format!("= {}: not a positive rate", self.sample_rate_hz),
            );
        }
        let finite = |v: f64| v.is_finite();
        if !(finite(self.drive_min_v)
            && finite(self.drive_max_v)
            && self.drive_min_v < self.drive_max_v)
        {
            bad(
                "drive_min_v",
                format!(
                    "= {} and drive_max_v = {}: not a drive range (both numbers, the least below the most)",
                    self.drive_min_v, self.drive_max_v
                ),
            );
        }
        for (field, (lo, hi)) in [
            ("stroke_um", self.stroke_um),
            ("y_stroke_um", self.y_stroke_um),
        ] {
            if !(finite(lo) && finite(hi) && lo <= hi) {
                bad(field, format!("= ({lo}, {hi}): not a range, lowest first"));
            }
        }
        for (field, v) in [
            ("resonance_hz", self.resonance_hz),
            ("damping", self.damping),
            ("gain_um_per_v", self.gain_um_per_v),
            ("sensor_bandwidth_hz", self.sensor_bandwidth_hz),
        ] {
            if !(finite(v) && v >= 0.0) {
                bad(field, format!("= {v}: give a figure ≥ 0 (0 when unknown)"));
            }
        }
        if self.min_block_samples == 0 {
            bad(
                "min_block_samples",
                "= 0: a transfer carries at least one sample".into(),
            );
        }
        // A block is held in memory a few times over: 10 M samples (10 s at 1 MHz)
        // is far beyond any DAQ's, and keeps a wrong figure from a huge allocation.
        const MOST_BLOCK: usize = 10_000_000;
        if self.min_block_samples > MOST_BLOCK || self.max_block_samples > MOST_BLOCK {
            bad(
                "max_block_samples",
                format!(
                    "= {} (min_block_samples = {}): at most {MOST_BLOCK} samples a block",
                    self.max_block_samples, self.min_block_samples
                ),
            );
        } else if self.max_block_samples < self.min_block_samples.max(1) {
            bad(
                "max_block_samples",
                format!(
                    "= {} is below min_block_samples = {}",
                    self.max_block_samples, self.min_block_samples
                ),
            );
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(InvalidDeviceInfo {
                kind: self.kind.clone(),
                problems,
            })
        }
    }
}

/// One sample written: the x drive and the y position it is taken at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveSample {
    /// The x drive, V (already inside the drive range and the slew limit).
    pub drive_v: f64,
    /// The y position, µm.
    pub y_um: f64,
}

/// The readings of one sample, taken at its end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// The displacement sensor, µm, when it is on (NaN when it gives no reading).
    pub sensor_um: Option<f64>,
    /// The sample's height under the tip (the AFM's topography channel), µm.
    pub height_um: f64,
    /// The true x position, µm: only a simulator knows it.
    pub true_x_um: Option<f64>,
}

impl Default for Reading {
    fn default() -> Self {
        Self {
            sensor_um: None,
            height_um: f64::NAN,
            true_x_um: None,
        }
    }
}

/// Why a backend call failed. Each kind has its severity: see [`ScannerError::severity`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ScannerError {
    /// The output stream ran dry (the host did not write in time) or the input
    /// overflowed: samples were lost, so the block's readings are not the drive's.
    #[error("underrun: {0}")]
    Underrun(String),
    /// The hardware stopped answering (unplugged, powered off, driver gone).
    #[error("device lost: {0}")]
    DeviceLost(String),
    /// A hardware limit tripped (an end stop, the amplifier's over-current or
    /// over-temperature protection): the hardware refused the drive.
    #[error("limit hit: {0}")]
    LimitHit(String),
    /// The call broke the contract (a block outside the sizes [`DeviceInfo`] allows).
    #[error("refused by the backend: {0}")]
    Refused(String),
}

impl ScannerError {
    /// The same error, its message followed by `context` (its kind, and so its
    /// severity, kept).
    #[must_use]
    pub fn with_context(self, context: &str) -> Self {
        let add = |m: String| format!("{m}; {context}");
        match self {
            Self::Underrun(m) => Self::Underrun(add(m)),
            Self::DeviceLost(m) => Self::DeviceLost(add(m)),
            Self::LimitHit(m) => Self::LimitHit(add(m)),
            Self::Refused(m) => Self::Refused(add(m)),
        }
    }

    /// How bad a fault the error makes: an underrun, a limit or a refused call is an
    /// ERROR (the job stops, the scanner parks, a client clears it or a prescan does);
    /// a lost device is CRITICAL (nothing drives the scanner until a restart).
    pub fn severity(&self) -> super::Severity {
        match self {
            Self::DeviceLost(_) => super::Severity::Critical,
            Self::Underrun(_) | Self::LimitHit(_) | Self::Refused(_) => super::Severity::Error,
        }
    }
}

/// A fault a simulator can be told to have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimFault {
    /// No fault.
    None,
    /// The sensor gives no reading (NaN).
    SensorDropout,
    /// The sensor reads its full-scale value.
    SensorSaturation,
    /// The drive stays at its last value whatever is commanded.
    StuckDrive,
    /// The driver panics at its next sample, once (tests the daemon's supervision).
    DevicePanic,
}

/// The scanner hardware, driven block by block by the device thread.
///
/// Closed loops call [`Scanner::transfer`] with one sample at a time (and need
/// [`DeviceInfo::closed_loop`]); open-loop passes (ramps, lead-in, imaging) write whole
/// blocks of up to the device's block length.
pub trait Scanner: Send {
    /// What the hardware is.
    fn info(&self) -> DeviceInfo;
    /// Switches the displacement sensor on or off.
    ///
    /// # Errors
    /// The hardware failed.
    fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError>;
    /// Writes `drive` (one sample after the other at the sample rate, the drive held
    /// over each) and fills `readings` (as long as `drive`) with the readings at the
    /// end of each sample. Returns when the block's readings are in: the backend's
    /// sample clock paces the caller.
    ///
    /// # Errors
    /// The hardware failed; the readings are then not to be used.
    fn transfer(
        &mut self,
        drive: &[DriveSample],
        readings: &mut [Reading],
    ) -> Result<(), ScannerError>;
    /// Device time, s since the device started: the sample clock's count.
    fn time_s(&self) -> f64;
    /// Lets `seconds` pass with the drive held and nothing sampled (idle time); the
    /// next transfer starts a new stream from here.
    ///
    /// # Errors
    /// The hardware failed.
    fn idle(&mut self, seconds: f64) -> Result<(), ScannerError>;
    /// The worst lateness of the sample clock against the wall clock, s (0 for a
    /// clock that does not follow the wall clock).
    fn max_lateness_s(&self) -> f64 {
        0.0
    }
    /// The simulator's controls, when this is a simulator: what only a simulator
    /// knows or can do (faults, drift, its clock, the sample under the tip).
    fn simulator(&mut self) -> Option<&mut dyn SimulatorControl> {
        None
    }
}

/// What only a simulator can do.
pub trait SimulatorControl {
    /// Injects a fault (or clears it with [`SimFault::None`]).
    fn inject_fault(&mut self, fault: SimFault);
    /// The fault in force.
    fn fault(&self) -> SimFault;
    /// Switches the drift on or off.
    fn set_drift(&mut self, enabled: bool);
    /// Whether it drifts.
    fn drift_enabled(&self) -> bool;
    /// How its time advances: paced to the wall clock every `pace_samples` samples,
    /// or as fast as the CPU allows.
    fn set_clock(&mut self, clock: super::ClockKind, pace_samples: usize);
    /// Its seed, parameters and drift switch, for a frame's record.
    fn setup(&self) -> crate::records::SimulatorSetup;
    /// The sample under the tip: a frame is measured against the ideal image of it.
    fn sample_truth(&self) -> postfit_core::physics::Grating;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> DeviceInfo {
        DeviceInfo {
            kind: "test".into(),
            sample_rate_hz: 1e5,
            drive_min_v: 0.0,
            drive_max_v: 150.0,
            stroke_um: (0.0, 25.0),
            y_stroke_um: (-10.0, 10.0),
            resonance_hz: 2000.0,
            damping: 0.05,
            gain_um_per_v: 0.19,
            sensor_bandwidth_hz: 2e4,
            min_block_samples: 1,
            max_block_samples: 10_000,
            closed_loop: true,
        }
    }

    #[test]
    fn a_device_info_is_checked_field_by_field_and_every_bad_one_is_named() {
        assert_eq!(good().validate(), Ok(()));
        // Unknown dynamics (0) are allowed.
        let unknown = DeviceInfo {
            resonance_hz: 0.0,
            damping: 0.0,
            gain_um_per_v: 0.0,
            sensor_bandwidth_hz: 0.0,
            stroke_um: (0.0, 0.0),
            ..good()
        };
        assert_eq!(unknown.validate(), Ok(()));
        let table: Vec<(DeviceInfo, &str)> = vec![
            (
                DeviceInfo {
                    kind: " ".into(),
                    ..good()
                },
                "kind is empty",
            ),
            (
                DeviceInfo {
                    sample_rate_hz: 0.0,
                    ..good()
                },
                "sample_rate_hz = 0: not a positive rate",
            ),
            (
                DeviceInfo {
                    sample_rate_hz: f64::NAN,
                    ..good()
                },
                "sample_rate_hz = NaN",
            ),
            (
                DeviceInfo {
                    sample_rate_hz: -1.0,
                    ..good()
                },
                "sample_rate_hz = -1",
            ),
            (
                DeviceInfo {
                    drive_min_v: 10.0,
                    drive_max_v: 5.0,
                    ..good()
                },
                "drive_min_v = 10 and drive_max_v = 5",
            ),
            (
                DeviceInfo {
                    drive_max_v: f64::INFINITY,
                    ..good()
                },
                "drive_max_v = inf",
            ),
            (
                DeviceInfo {
                    stroke_um: (5.0, 1.0),
                    ..good()
                },
                "stroke_um = (5, 1)",
            ),
            (
                DeviceInfo {
                    y_stroke_um: (f64::NAN, 1.0),
                    ..good()
                },
                "y_stroke_um = (NaN, 1)",
            ),
            (
                DeviceInfo {
                    resonance_hz: -1.0,
                    ..good()
                },
                "resonance_hz = -1",
            ),
            (
                DeviceInfo {
                    damping: f64::NAN,
                    ..good()
                },
                "damping = NaN",
            ),
            (
                DeviceInfo {
                    gain_um_per_v: -0.1,
                    ..good()
                },
                "gain_um_per_v = -0.1",
            ),
            (
                DeviceInfo {
                    sensor_bandwidth_hz: f64::NEG_INFINITY,
                    ..good()
                },
                "sensor_bandwidth_hz = -inf",
            ),
            (
                DeviceInfo {
                    min_block_samples: 0,
                    ..good()
                },
                "min_block_samples = 0",
            ),
            (
                DeviceInfo {
                    min_block_samples: 64,
                    max_block_samples: 32,
                    ..good()
                },
                "max_block_samples = 32 is below min_block_samples = 64",
            ),
            (
                DeviceInfo {
                    max_block_samples: usize::MAX,
                    ..good()
                },
                "at most 10000000 samples a block",
            ),
        ];
        for (info, says) in table {
            let e = info.validate().expect_err(says);
            assert_eq!(e.problems.len(), 1, "{e}");
            assert!(e.to_string().contains(says), "{e} (want {says:?})");
            assert!(
                e.to_string().starts_with("the \"test\" backend") || info.kind.trim().is_empty(),
                "{e}"
            );
        }
        // Several at once: each named.
        let many = DeviceInfo {
            sample_rate_hz: 0.0,
            min_block_samples: 0,
            max_block_samples: 0,
            ..good()
        };
        let e = many.validate().unwrap_err();
        assert_eq!(e.problems.len(), 3, "{e}");
    }
}
