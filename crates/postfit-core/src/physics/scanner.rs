//! The whole simulated x-scanner: plant, sensor and drift on one device-time axis.
//!
//! [`ScannerModel::step`] is one sample: the drive is applied, the plant moves, the
//! drift offset is added to give the true position, and the sensor (when on) reads
//! it. Drift coefficients are refreshed every [`DRIFT_UPDATE_SAMPLES`] samples (they
//! move on a scale of minutes); [`ScannerModel::idle`] lets device time pass without
//! stepping the plant, for what-if runs ("30 minutes later").

use serde::{Deserialize, Serialize};

use super::{
    Drift, DriftParams, DriftState, GratingParams, ParamError, Plant, PlantParams, Sensor,
    SensorParams, positive,
};

/// How often (in samples) the drift's effect on `d`, `α` and the offset is refreshed.
pub const DRIFT_UPDATE_SAMPLES: u64 = 1000;

/// Every parameter of the simulated scanner and its sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScannerParams {
    /// Controller, DAC and ADC rate, Hz.
    pub sample_rate_hz: f64,
    /// The piezo plant.
    pub plant: PlantParams,
    /// The displacement sensor.
    pub sensor: SensorParams,
    /// Slow drift of the plant.
    pub drift: DriftParams,
    /// The sample under the tip.
    pub grating: GratingParams,
}

impl Default for ScannerParams {
    fn default() -> Self {
        Self {
            sample_rate_hz: 100_000.0,
            plant: PlantParams::default(),
            sensor: SensorParams::default(),
            drift: DriftParams::default(),
            grating: GratingParams::default(),
        }
    }
}

impl ScannerParams {
    /// Checks every parameter.
    ///
    /// # Errors
    /// The first parameter out of its range, by name.
    pub fn validate(&self) -> Result<(), ParamError> {
        positive("sample_rate_hz", self.sample_rate_hz)?;
        self.plant.validate(self.sample_rate_hz)?;
        self.sensor.validate()?;
        self.drift.validate()?;
        self.grating.validate()
    }

    /// The sample period, s.
    pub fn dt_s(&self) -> f64 {
        1.0 / self.sample_rate_hz
    }
}

/// What one sample produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutput {
    /// The true position at the end of the sample, µm (only a simulator knows it).
    pub true_um: f64,
    /// The sensor's reading at the end of the sample, µm, when the sensor is on.
    pub sensor_um: Option<f64>,
}

/// The simulated scanner.
#[derive(Debug, Clone)]
pub struct ScannerModel {
    /// Sample period, s.
    dt_s: f64,
    /// The piezo.
    plant: Plant,
    /// The displacement sensor.
    sensor: Sensor,
    /// Whether the sensor is read (it is off while imaging).
    sensor_on: bool,
    /// The drift process.
    drift: Drift,
    /// The drift's effect in force.
    drift_state: DriftState,
    /// Whether drift acts (switchable at run time by a simulator client).
    drift_enabled: bool,
    /// Samples stepped since power-on.
    samples: u64,
    /// Device time spent idle (not stepped), s.
    idle_s: f64,
    /// True position at the end of the last sample, µm.
    true_um: f64,
}

impl ScannerModel {
    /// A scanner at rest at 0 V and t = 0, its noise and drift drawn from `seed`.
    ///
    /// # Errors
    /// A parameter that fails [`ScannerParams::validate`].
    pub fn new(params: &ScannerParams, seed: u64) -> Result<Self, ParamError> {
        params.validate()?;
        let dt_s = params.dt_s();
        // Independent streams for the three noise sources.
        let stream = |k: u64| seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(k);
        let mut drift = Drift::new(&params.drift, stream(3))?;
        let drift_state = drift.at(0.0);
        let mut plant = Plant::new(&params.plant, dt_s, stream(1))?;
        plant.set_scales(drift_state.d_scale, drift_state.alpha_scale);
        let mut sensor = Sensor::new(&params.sensor, dt_s, stream(2))?;
        sensor.settle_at(drift_state.offset_um);
        Ok(Self {
            dt_s,
            plant,
            sensor,
            sensor_on: true,
            drift,
            drift_state,
            drift_enabled: true,
            samples: 0,
            idle_s: 0.0,
            true_um: drift_state.offset_um,
        })
    }

    /// Applies `drive_v` for one sample.
    #[inline(always)]
    pub fn step(&mut self, drive_v: f64) -> StepOutput {
        let from = self.true_um;
        self.true_um = self.plant.step(drive_v) + self.drift_state.offset_um;
        self.samples += 1;
        if self.samples.is_multiple_of(DRIFT_UPDATE_SAMPLES) {
            self.refresh_drift();
        }
        let sensor_um = self.sensor_on.then(|| self.sensor.read(from, self.true_um));
        StepOutput {
            true_um: self.true_um,
            sensor_um,
        }
    }

    /// Lets `seconds` of device time pass with the drive held, without stepping the
    /// plant sample by sample (it is at rest at its last drive; the drift moves, and
    /// the creep when the plant has any: [`Plant::hold`]).
    pub fn idle(&mut self, seconds: f64) {
        if seconds > 0.0 {
            self.idle_s += seconds;
            self.plant.hold(seconds);
            self.refresh_drift();
            self.true_um = self.plant.position_um() + self.drift_state.offset_um;
            self.sensor.settle_at(self.true_um);
        }
    }

    fn refresh_drift(&mut self) {
        let state = self.drift.at(self.time_s());
        self.drift_state = if self.drift_enabled {
            state
        } else {
            DriftState::NONE
        };
        self.plant
            .set_scales(self.drift_state.d_scale, self.drift_state.alpha_scale);
    }

    /// Switches the drift on or off from now on (its state is kept: switched back on,
    /// it continues where it was).
    pub fn set_drift_enabled(&mut self, enabled: bool) {
        self.drift_enabled = enabled;
        self.refresh_drift();
    }

    /// Whether the scanner drifts.
    pub fn drift_enabled(&self) -> bool {
        self.drift_enabled
    }

    /// Switches the sensor on (it starts from the current position) or off.
    pub fn set_sensor(&mut self, on: bool) {
        if on && !self.sensor_on {
            self.sensor.settle_at(self.true_um);
        }
        self.sensor_on = on;
    }

    /// Whether the sensor is on.
    pub fn sensor_on(&self) -> bool {
        self.sensor_on
    }

    /// Device time since power-on, s.
    pub fn time_s(&self) -> f64 {
        self.samples as f64 * self.dt_s + self.idle_s
    }

    /// The sample period, s.
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// True position now, µm.
    pub fn true_um(&self) -> f64 {
        self.true_um
    }

    /// The voltage at the piezo during the last sample, V.
    pub fn applied_v(&self) -> f64 {
        self.plant.applied_v()
    }

    /// The drive limits `(min, max)`, V.
    pub fn drive_limits_v(&self) -> (f64, f64) {
        let p = self.plant.params();
        (p.drive_min_v, p.drive_max_v)
    }

    /// The plant (for diagnostics: `h`, applied voltage).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_gives_the_same_motion_and_readings() {
        let p = ScannerParams::default();
        let run = |seed| {
            let mut s = ScannerModel::new(&p, seed).unwrap();
            (0..5000)
                .map(|k| s.step(50.0 + 40.0 * (k as f64 * 1e-3).sin()))
                .collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn idle_time_moves_only_the_drift() {
        let mut s = ScannerModel::new(&ScannerParams::default(), 1).unwrap();
        s.idle(1800.0);
        assert!((s.time_s() - 1800.0).abs() < 1e-12);
        // Creep of 0.1 µm/decade over 1800 s alone is 0.33 µm.
        assert!(s.true_um() > 0.2, "offset after 30 min: {}", s.true_um());
    }

    #[test]
    fn idle_time_lets_the_plants_creep_go_on() {
        // Prandtl–Ishlinskii with creep, no drift: held at 50 V for 0.5 s, then idle
        // for 100 s, the position has crept by γ·u·(log10(1 + 100.5/τ) − log10(1 + 0.5/τ)).
        let mut p = ScannerParams {
            plant: PlantParams::preset(crate::physics::HysteresisModel::PrandtlIshlinskii),
            ..ScannerParams::default()
        };
        p.drift.enabled = false;
        p.plant.amplifier_noise_v = 0.0;
        let mut s = ScannerModel::new(&p, 1).unwrap();
        for _ in 0..50_000 {
            s.step(50.0);
        }
        let before = s.true_um();
        s.idle(100.0);
        let u = p.plant.d_um_per_v * 50.0 - s.plant().h_um();
        let law = |t: f64| p.plant.creep_gamma * u * (1.0 + t / p.plant.creep_tau_s).log10();
        let want = law(100.5) - law(0.5);
        let got = s.true_um() - before;
        assert!(
            (got - want).abs() < 0.01 * want,
            "crept {got} µm while idle, log law {want} µm"
        );
    }
}
