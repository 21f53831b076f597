//! The hardware boundary: the [`Scanner`] trait a backend implements (the simulator,
//! the recording backend of the tests, a real DAQ), and the types it speaks.
//!
//! The trait is narrow on purpose, and shaped like streaming hardware (a DAQ's
//! continuous output and input, an FPGA's DMA): blocks of samples are submitted ahead
//! ([`Scanner::submit`]) while older ones are clocked out, their readings come back in
//! order tagged with their first sample's index ([`Scanner::collect`]), and a stream
//! is started and stopped as a whole. In a stream the backend either writes the drive
//! it is given (open loop) or, when it offers [`DeviceInfo::tracking`], runs the loop
//! itself ([`StreamMode::Track`]): it tracks the reference with the gains it was
//! handed and returns the drive it applied. Time is the sample clock's count. The
//! device thread is the only caller and never sleeps to pace: the backend's clock
//! does. Every call can fail with a typed [`ScannerError`]; the device turns it into a
//! fault and a park. `docs/scanner-backend.md` is the contract in full.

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
    /// Fewest samples [`Scanner::submit`] accepts in one block.
    pub min_block_samples: usize,
    /// Most samples [`Scanner::submit`] accepts in one block.
    pub max_block_samples: usize,
    /// Whether the reading of sample `n` is back before sample `n + 1` must be
    /// written, at the sample rate: the host can close a loop through the backend one
    /// sample at a time (an in-process simulator). A DAQ that buffers blocks says
    /// `false`; its closed loops need [`DeviceInfo::tracking`].
    pub closed_loop: bool,
    /// Whether the backend runs the loop itself ([`StreamMode::Track`]): an FPGA's PID,
    /// a DAQ server's. The approach, the prescan and closed-loop frames use it when
    /// there is no host loop.
    pub tracking: bool,
    /// Blocks the device keeps submitted ahead of the one whose readings it waits for
    /// (at least 1): what the hardware's output buffer needs not to run dry between two
    /// calls. 1 submits a block and collects it before the next.
    pub queue_blocks: usize,
}

/// Most blocks a backend may ask to have queued.
pub const MOST_QUEUE_BLOCKS: usize = 64;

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
    /// How long the displacement sensor's reading lags the position on a ramp, s:
    /// `1/(2π·bandwidth)` for the first-order sensor the bandwidth describes; 0 when
    /// the bandwidth is unknown.
    pub fn sensor_lag_s(&self) -> f64 {
        if self.sensor_bandwidth_hz.is_finite() && self.sensor_bandwidth_hz > 0.0 {
            1.0 / (2.0 * std::f64::consts::PI * self.sensor_bandwidth_hz)
        } else {
            0.0
        }
    }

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
        if self.queue_blocks == 0 || self.queue_blocks > MOST_QUEUE_BLOCKS {
            bad(
                "queue_blocks",
                format!(
                    "= {}: give 1 to {MOST_QUEUE_BLOCKS} blocks queued",
                    self.queue_blocks
                ),
            );
        }
        if self.closed_loop && self.min_block_samples > 1 {
            bad(
                "closed_loop",
                format!(
                    "= true with min_block_samples = {}: a host loop writes one sample at a time",
                    self.min_block_samples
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

/// One sample written: the x drive (open loop) or the x reference (tracking), and the
/// y position it is taken at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveSample {
    /// The x drive, V (already inside the drive range and the slew limit). In a
    /// tracking stream the backend's loop sets the drive, and this is not read.
    pub drive_v: f64,
    /// Where x should be, µm: what a tracking stream's loop follows (in an open-loop
    /// stream it is for the record only, and may be NaN).
    pub reference_um: f64,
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
    /// The drive applied over the sample, V: the one written (open loop) or the one
    /// the backend's loop computed (tracking).
    pub drive_v: f64,
    /// Whether the backend's loop had its drive cut by the slew limit at this sample
    /// (tracking only; in open loop the device limits the drive before writing it).
    pub slew_limited: bool,
    /// The true x position, µm: only a simulator knows it.
    pub true_x_um: Option<f64>,
}

impl Default for Reading {
    fn default() -> Self {
        Self {
            sensor_um: None,
            height_um: f64::NAN,
            drive_v: f64::NAN,
            slew_limited: false,
            true_x_um: None,
        }
    }
}

/// The loop a tracking stream runs on the backend's side: the gains the device's
/// stability check passed, the drive range, the slew limit, and the bumpless start.
///
/// Its timing is a hardware-timed loop's, the same as the host's. With `m(j)` the
/// reading at the end of sample `j` and `m(−1) = start_um`, sample `k` applies
/// `PID(reference(k), m(k − 1 − delay_samples))` for `k ≥ delay_samples`, and
/// `start_v` before: 0 for a loop that computes between two samples, 1 for one that
/// computes during a whole sample and outputs at the next tick (the prescan's). The
/// PID clamps into the drive range and holds its output on a reading that is not a
/// number; the drive is then cut to `max_step_v` from the one before it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingLoop {
    /// The PID's gains.
    pub gains: postfit_core::control::PidGains,
    /// Lowest drive, V.
    pub drive_min_v: f64,
    /// Highest drive, V.
    pub drive_max_v: f64,
    /// Largest drive change of one sample, V.
    pub max_step_v: f64,
    /// The drive held when the stream starts, V (the PID's integrator starts there).
    pub start_v: f64,
    /// The sensor's reading when the stream starts, µm.
    pub start_um: f64,
    /// Whole samples the loop's computation takes (0 or 1; see above).
    pub delay_samples: usize,
}

/// What a stream does with the samples it is given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StreamMode {
    /// Writes each sample's drive.
    OpenLoop,
    /// Runs the loop on the backend's side: each sample's reference is tracked.
    Track(TrackingLoop),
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
    /// The link to a backend in another process failed (silent past its deadline,
    /// closed, refused): what was streaming is lost, and the backend's side keeps the
    /// hardware safe by itself. The next call between streams connects again.
    #[error("the link to the backend failed: {0}")]
    LinkLost(String),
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
            Self::LinkLost(m) => Self::LinkLost(add(m)),
        }
    }

    /// How bad a fault the error makes: an underrun, a limit or a refused call is an
    /// ERROR (the job stops, the scanner parks, a client clears it or a prescan does);
    /// a lost device is CRITICAL (nothing drives the scanner until a restart).
    pub fn severity(&self) -> super::Severity {
        match self {
            Self::DeviceLost(_) => super::Severity::Critical,
            Self::Underrun(_) | Self::LimitHit(_) | Self::Refused(_) | Self::LinkLost(_) => {
                super::Severity::Error
            }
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

/// The scanner hardware, streamed block by block by the device thread.
///
/// The lifecycle: [`Scanner::open`] once before anything else; then streams, each
/// [`Scanner::start`]ed in a mode, fed with [`Scanner::submit`] (up to
/// [`DeviceInfo::queue_blocks`] blocks ahead), drained with [`Scanner::collect`], and
/// [`Scanner::stop`]ped (the drive holds its last sample); between streams, the sensor
/// switched and idle time; [`Scanner::close`] once at the end, after the park. Every
/// block carries between [`DeviceInfo::min_block_samples`] and
/// [`DeviceInfo::max_block_samples`] samples; a host closed loop (only with
/// [`DeviceInfo::closed_loop`]) submits and collects one sample at a time.
pub trait Scanner: Send {
    /// What the hardware is.
    fn info(&self) -> DeviceInfo;
    /// Makes the hardware ready (connects, arms, checks it answers); called once,
    /// before any other call but [`Scanner::info`].
    ///
    /// # Errors
    /// The hardware cannot be used: the daemon does not start.
    fn open(&mut self) -> Result<(), ScannerError> {
        Ok(())
    }
    /// Switches the displacement sensor on or off (between streams).
    ///
    /// # Errors
    /// The hardware failed.
    fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError>;
    /// Starts a stream in `mode` from the drive held now: its first submitted sample
    /// is the one after the sample clock's count at this call.
    ///
    /// # Errors
    /// The hardware failed, or it cannot run `mode` (`Refused`).
    fn start(&mut self, mode: StreamMode) -> Result<(), ScannerError>;
    /// Queues `block` (one sample after the other at the sample rate, each held over
    /// its sample) behind the ones submitted before. Returns once it is queued; the
    /// device keeps up to [`DeviceInfo::queue_blocks`] blocks submitted and not yet
    /// collected.
    ///
    /// # Errors
    /// The hardware failed, or the block breaks the contract (`Refused`).
    fn submit(&mut self, block: &[DriveSample]) -> Result<(), ScannerError>;
    /// The readings of the oldest block submitted and not yet collected, in `readings`
    /// (resized to the block's length), each taken at the end of its sample; returns
    /// the sample index of the block's first sample. Waits until they are in: the
    /// backend's sample clock paces the caller.
    ///
    /// # Errors
    /// The hardware failed (an `Underrun` when the stream ran dry between two
    /// submits); the readings are then not to be used.
    fn collect(&mut self, readings: &mut Vec<Reading>) -> Result<u64, ScannerError>;
    /// Ends the stream after what was submitted (the device collects every block it
    /// submitted first): the drive holds the last sample written.
    ///
    /// # Errors
    /// The hardware failed.
    fn stop(&mut self) -> Result<(), ScannerError>;
    /// Device time: the samples the sample clock has counted since the device started.
    fn sample_clock(&self) -> u64;
    /// Lets `samples` sample periods pass between streams with the drive held and
    /// nothing sampled (idle time).
    ///
    /// # Errors
    /// The hardware failed.
    fn idle(&mut self, samples: u64) -> Result<(), ScannerError>;
    /// Releases the hardware, its drive parked; called once, at the end.
    ///
    /// # Errors
    /// The hardware failed (logged: the daemon is stopping).
    fn close(&mut self) -> Result<(), ScannerError> {
        Ok(())
    }
    /// The drive the hardware holds, V, when the backend knows it better than the
    /// device's own account: a DAQ server that restarted (at rest) while the daemon
    /// had left the drive elsewhere. The device takes it at the start of each stream,
    /// so that no ramp starts from a drive the hardware does not hold. `None` (the
    /// default): the drive is the last one written.
    fn held_drive_v(&self) -> Option<f64> {
        None
    }
    /// Whether the sample clock runs as fast as it is fed, not at the wall clock's
    /// pace (a simulator on the virtual clock behind a DAQ server): what
    /// `device.clock = "virtual"` needs of a backend that is not the in-process
    /// simulator. Hardware says `false` (the default).
    fn virtual_clock(&self) -> bool {
        false
    }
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
            tracking: false,
            queue_blocks: 1,
        }
    }

    #[test]
    fn the_sensors_lag_is_its_first_order_time_constant_and_none_when_unknown() {
        // A first-order sensor of bandwidth f lags a ramp by 1/(2πf): 7.96 µs at 20 kHz.
        assert!((good().sensor_lag_s() - 7.957_747e-6).abs() < 1e-11);
        let unknown = DeviceInfo {
            sensor_bandwidth_hz: 0.0,
            ..good()
        };
        assert_eq!(unknown.sensor_lag_s(), 0.0);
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
                    closed_loop: false,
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
            (
                DeviceInfo {
                    queue_blocks: 0,
                    ..good()
                },
                "queue_blocks = 0",
            ),
            (
                DeviceInfo {
                    queue_blocks: 65,
                    ..good()
                },
                "queue_blocks = 65",
            ),
            (
                DeviceInfo {
                    min_block_samples: 16,
                    ..good()
                },
                "closed_loop = true with min_block_samples = 16",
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
