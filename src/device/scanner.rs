//! The hardware boundary: the [`Scanner`] trait, and [`SimulatedScanner`] over
//! [`postfit_core::physics`].
//!
//! The trait is narrow on purpose: a sample in (the x drive and the y position), the
//! readings out, the sensor switched, the limits reported. A real DAQ implements it
//! without touching `api/` or `postfit/`; the device thread is the only caller.

use postfit_core::physics::{Grating, ParamError, ScannerModel, ScannerParams};

/// What the hardware is.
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
    /// The first resonance of the x axis, Hz; 0 when unknown.
    pub resonance_hz: f64,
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

/// The scanner hardware, driven sample by sample by the device thread.
pub trait Scanner: Send {
    /// What the hardware is.
    fn info(&self) -> DeviceInfo;
    /// Switches the displacement sensor on or off.
    fn set_sensor(&mut self, on: bool);
    /// Applies `drive_v` to x for one sample with y at `y_um`; returns the readings at
    /// the end of the sample.
    fn step(&mut self, drive_v: f64, y_um: f64) -> Reading;
    /// Device time, s since the device started.
    fn time_s(&self) -> f64;
    /// Lets `seconds` pass with the drive held and nothing sampled (idle time).
    fn idle(&mut self, seconds: f64);
    /// The simulator's controls, when this is a simulator.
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
}

/// The simulated scanner and the grating under its tip.
#[derive(Debug, Clone)]
pub struct SimulatedScanner {
    /// The physics.
    model: ScannerModel,
    /// The sample.
    grating: Grating,
    /// The parameters, for rebuilding the model when drift is switched.
    params: ScannerParams,
    /// The injected fault.
    fault: SimFault,
    /// The drive of the last sample (for a stuck drive), V.
    last_drive_v: f64,
    /// Sensor full scale, µm (what a saturated sensor reads).
    sensor_full_scale_um: f64,
    /// The x positions the drive reaches, µm (lowest, highest).
    stroke_um: (f64, f64),
}

impl SimulatedScanner {
    /// A simulated scanner at rest, its noise and drift from `seed`.
    ///
    /// # Errors
    /// An invalid parameter.
    pub fn new(params: &ScannerParams, seed: u64) -> Result<Self, ParamError> {
        Ok(Self {
            model: ScannerModel::new(params, seed)?,
            grating: Grating::new(&params.grating)?,
            params: params.clone(),
            fault: SimFault::None,
            last_drive_v: 0.0,
            sensor_full_scale_um: 30.0,
            stroke_um: major_loop_stroke_um(params)?,
        })
    }

    /// The physics (for tests).
    pub fn model(&self) -> &ScannerModel {
        &self.model
    }
}

/// The stroke of the simulated piezo: the extremes of its quasi-static major
/// hysteresis loop (a slow full-range drive cycle, drift off), µm. With hysteresis a
/// scan cannot reach the ends of `d · [min, max]`: at the defaults the loop spans
/// ≈ 4.1 to 24.2 µm, not 0 to 28.3.
///
/// # Errors
/// An invalid parameter.
pub fn major_loop_stroke_um(params: &ScannerParams) -> Result<(f64, f64), ParamError> {
    let mut model = ScannerModel::new(params, 0)?;
    model.set_drift_enabled(false);
    let (lo, hi) = (params.plant.drive_min_v, params.plant.drive_max_v);
    // One second a cycle: slow against the resonance, so the motion is quasi-static.
    let half = (params.sample_rate_hz * 0.5).round().max(2.0) as usize;
    let mut extremes = (f64::INFINITY, f64::NEG_INFINITY);
    for cycle in 0..2 {
        for k in 0..2 * half {
            let f = if k < half {
                k as f64 / half as f64
            } else {
                (2 * half - k) as f64 / half as f64
            };
            let x = model.step(lo + (hi - lo) * f).true_um;
            // The first cycle starts off the loop (virgin curve); use the second.
            if cycle == 1 {
                extremes = (extremes.0.min(x), extremes.1.max(x));
            }
        }
    }
    Ok(extremes)
}

impl Scanner for SimulatedScanner {
    fn info(&self) -> DeviceInfo {
        let (drive_min_v, drive_max_v) = self.model.drive_limits_v();
        DeviceInfo {
            kind: "simulator".into(),
            sample_rate_hz: self.params.sample_rate_hz,
            drive_min_v,
            drive_max_v,
            stroke_um: self.stroke_um,
            resonance_hz: self.params.plant.resonance_hz,
        }
    }

    fn set_sensor(&mut self, on: bool) {
        self.model.set_sensor(on);
    }

    #[inline]
    fn step(&mut self, drive_v: f64, y_um: f64) -> Reading {
        if self.fault == SimFault::DevicePanic {
            self.fault = SimFault::None;
            panic!("simulated driver failure (SIM_FAULT_DEVICE_PANIC)");
        }
        let drive = if self.fault == SimFault::StuckDrive {
            self.last_drive_v
        } else {
            drive_v
        };
        self.last_drive_v = drive;
        let out = self.model.step(drive);
        let sensor_um = out.sensor_um.map(|s| match self.fault {
            SimFault::SensorDropout => f64::NAN,
            SimFault::SensorSaturation => self.sensor_full_scale_um,
            _ => s,
        });
        Reading {
            sensor_um,
            height_um: self.grating.height_um(out.true_um, y_um),
            true_x_um: Some(out.true_um),
        }
    }

    fn time_s(&self) -> f64 {
        self.model.time_s()
    }

    fn idle(&mut self, seconds: f64) {
        self.model.idle(seconds);
    }

    fn simulator(&mut self) -> Option<&mut dyn SimulatorControl> {
        Some(self)
    }
}

impl SimulatorControl for SimulatedScanner {
    fn inject_fault(&mut self, fault: SimFault) {
        self.fault = fault;
    }

    fn fault(&self) -> SimFault {
        self.fault
    }

    fn set_drift(&mut self, enabled: bool) {
        self.model.set_drift_enabled(enabled);
    }

    fn drift_enabled(&self) -> bool {
        self.model.drift_enabled()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stroke_is_inside_the_linear_range_and_holds_the_default_scan() {
        let params = ScannerParams::default();
        let (lo, hi) = major_loop_stroke_um(&params).unwrap();
        let d = params.plant.d_um_per_v;
        // Hysteresis takes from both ends of d·[0, 150 V] = 0..28.3 µm.
        assert!(lo > d * params.plant.drive_min_v + 1.0, "{lo}");
        assert!(hi < d * params.plant.drive_max_v - 1.0, "{hi}");
        // The default 18 µm scan at 14.1 µm (5.1..23.1 µm) fits, as it does in practice
        // (the prescan tracks it), with about 1 µm to spare at each end.
        assert!(lo < 14.1 - 9.0 && hi > 14.1 + 9.0, "{lo}..{hi}");
        assert!(hi - lo < 21.0, "{lo}..{hi}");
    }
}
