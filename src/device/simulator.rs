//! The simulated scanner: [`postfit_core::physics`] and a grating behind the
//! [`Scanner`] trait, with its own sample clock (as fast as the CPU allows, or paced to
//! the wall clock in short blocks) and the faults a client can inject.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use postfit_core::physics::{Grating, ParamError, ScannerModel, ScannerParams};

use super::ClockKind;
use super::scanner::{
    DeviceInfo, DriveSample, Reading, Scanner, ScannerError, SimFault, SimulatorControl, StreamMode,
};

/// The simulator's sample clock: how its time relates to the wall clock.
#[derive(Debug, Clone)]
struct SampleClock {
    /// Virtual (no pacing) or real-time.
    kind: ClockKind,
    /// Samples between two pacing points (real-time).
    pace_samples: usize,
    /// Samples since the last pacing point.
    since_pace: usize,
    /// Wall and device time the stream started at.
    origin: (Instant, f64),
    /// Worst lateness, s.
    max_lateness_s: f64,
}

impl SampleClock {
    /// After `time_s` of device time: at a pacing point, waits until the wall clock
    /// has caught up with the device (or records how late it is).
    #[inline]
    fn advance(&mut self, samples: usize, time_s: f64) {
        if self.kind != ClockKind::Realtime {
            return;
        }
        self.since_pace += samples;
        if self.since_pace < self.pace_samples {
            return;
        }
        self.since_pace = 0;
        let (wall0, dev0) = self.origin;
        let due = wall0 + Duration::from_secs_f64((time_s - dev0).max(0.0));
        let now = Instant::now();
        if now < due {
            std::thread::sleep(due - now);
        } else {
            self.max_lateness_s = self.max_lateness_s.max((now - due).as_secs_f64());
        }
    }

    /// A new stream starts at device time `time_s`, now.
    fn restart(&mut self, time_s: f64) {
        self.origin = (Instant::now(), time_s);
        self.since_pace = 0;
    }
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
    /// The seed of its noise and drift.
    seed: u64,
    /// The injected fault.
    fault: SimFault,
    /// The drive of the last sample (for a stuck drive), V.
    last_drive_v: f64,
    /// Sensor full scale, µm (what a saturated sensor reads).
    sensor_full_scale_um: f64,
    /// The x positions the drive reaches, µm (lowest, highest).
    stroke_um: (f64, f64),
    /// Its sample clock.
    clock: SampleClock,
    /// Samples counted since it started (its device time).
    samples: u64,
    /// Whether a stream runs.
    streaming: bool,
    /// The blocks submitted and not yet collected: their first sample's index and
    /// their readings (the physics runs when a block is submitted; the clock paces
    /// the collect).
    queued: VecDeque<(u64, Vec<Reading>)>,
    /// Spent reading buffers, for the next blocks.
    spare: Vec<Vec<Reading>>,
}

impl SimulatedScanner {
    /// A simulated scanner at rest on the virtual clock, its noise and drift from
    /// `seed`.
    ///
    /// # Errors
    /// An invalid parameter.
    pub fn new(params: &ScannerParams, seed: u64) -> Result<Self, ParamError> {
        Ok(Self {
            model: ScannerModel::new(params, seed)?,
            grating: Grating::new(&params.grating)?,
            params: params.clone(),
            seed,
            fault: SimFault::None,
            last_drive_v: 0.0,
            sensor_full_scale_um: 30.0,
            stroke_um: major_loop_stroke_um(params)?,
            clock: SampleClock {
                kind: ClockKind::Virtual,
                pace_samples: 1000,
                since_pace: 0,
                origin: (Instant::now(), 0.0),
                max_lateness_s: 0.0,
            },
            samples: 0,
            streaming: false,
            queued: VecDeque::new(),
            spare: Vec::new(),
        })
    }

    /// The physics (for tests).
    pub fn model(&self) -> &ScannerModel {
        &self.model
    }

    /// One sample of the physics and the injected fault.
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
        self.samples += 1;
        Reading {
            sensor_um,
            height_um: self.grating.height_um(out.true_um, y_um),
            drive_v,
            slew_limited: false,
            true_x_um: Some(out.true_um),
        }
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

/// The y stroke of the simulated scanner, µm, from its x stroke: the simulated y axis
/// is ideal (the y commanded is the y under the tip), as long as the x stroke and
/// centred on y = 0, its rest, where the park leaves it (a tube scanner's y is driven
/// symmetrically about its rest): ≈ ±10.0 µm at the defaults.
pub fn y_stroke_um(stroke_um: (f64, f64)) -> (f64, f64) {
    let half = (stroke_um.1 - stroke_um.0) / 2.0;
    (-half, half)
}

/// What the simulated scanner reports about itself, from its parameters and stroke.
pub fn simulator_info(params: &ScannerParams, stroke_um: (f64, f64)) -> DeviceInfo {
    DeviceInfo {
        kind: "simulator".into(),
        sample_rate_hz: params.sample_rate_hz,
        drive_min_v: params.plant.drive_min_v,
        drive_max_v: params.plant.drive_max_v,
        stroke_um,
        y_stroke_um: y_stroke_um(stroke_um),
        resonance_hz: params.plant.resonance_hz,
        damping: params.plant.damping,
        gain_um_per_v: params.plant.d_um_per_v,
        sensor_bandwidth_hz: params.sensor.bandwidth_hz,
        min_block_samples: 1,
        max_block_samples: 1 << 20,
        closed_loop: true,
        tracking: false,
        queue_blocks: 1,
    }
}

impl Scanner for SimulatedScanner {
    fn info(&self) -> DeviceInfo {
        let (drive_min_v, drive_max_v) = self.model.drive_limits_v();
        DeviceInfo {
            drive_min_v,
            drive_max_v,
            ..simulator_info(&self.params, self.stroke_um)
        }
    }

    fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError> {
        self.model.set_sensor(on);
        Ok(())
    }

    fn start(&mut self, mode: StreamMode) -> Result<(), ScannerError> {
        if let StreamMode::Track(_) = mode {
            return Err(ScannerError::Refused(
                "the simulator does not run a loop of its own: close it on the host".into(),
            ));
        }
        self.streaming = true;
        Ok(())
    }

    #[inline]
    fn submit(&mut self, block: &[DriveSample]) -> Result<(), ScannerError> {
        if !self.streaming {
            return Err(ScannerError::Refused(
                "a block was submitted with no stream started".into(),
            ));
        }
        let first = self.samples;
        let mut readings = self.spare.pop().unwrap_or_default();
        readings.clear();
        readings.extend(block.iter().map(|d| self.step(d.drive_v, d.y_um)));
        self.queued.push_back((first, readings));
        Ok(())
    }

    #[inline]
    fn collect(&mut self, readings: &mut Vec<Reading>) -> Result<u64, ScannerError> {
        let Some((first, block)) = self.queued.pop_front() else {
            return Err(ScannerError::Refused(
                "collect with no block submitted".into(),
            ));
        };
        // The readings are in when the wall clock reaches the block's end.
        let end_s = (first + block.len() as u64) as f64 / self.params.sample_rate_hz;
        self.clock.advance(block.len(), end_s);
        let spent = std::mem::replace(readings, block);
        self.spare.push(spent);
        Ok(first)
    }

    fn stop(&mut self) -> Result<(), ScannerError> {
        self.streaming = false;
        self.queued.clear();
        Ok(())
    }

    fn sample_clock(&self) -> u64 {
        self.samples
    }

    fn idle(&mut self, samples: u64) -> Result<(), ScannerError> {
        if self.streaming {
            return Err(ScannerError::Refused("idle while a stream runs".into()));
        }
        self.model.idle(samples as f64 / self.params.sample_rate_hz);
        self.samples += samples;
        self.clock
            .restart(self.samples as f64 / self.params.sample_rate_hz);
        Ok(())
    }

    fn max_lateness_s(&self) -> f64 {
        self.clock.max_lateness_s
    }

    fn simulator(&mut self) -> Option<&mut dyn SimulatorControl> {
        Some(self)
    }
}

impl SimulatorControl for SimulatedScanner {
    fn sample_truth(&self) -> Grating {
        self.grating.clone()
    }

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

    fn set_clock(&mut self, clock: ClockKind, pace_samples: usize) {
        self.clock.kind = clock;
        self.clock.pace_samples = pace_samples.max(1);
        self.clock
            .restart(self.samples as f64 / self.params.sample_rate_hz);
    }

    fn setup(&self) -> crate::records::SimulatorSetup {
        crate::records::SimulatorSetup {
            seed: self.seed,
            // A struct of numbers, strings and booleans: it always serialises.
            parameters: serde_json::to_value(&self.params).unwrap_or_default(),
            drift: self.model.drift_enabled(),
        }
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

    fn drive(n: usize) -> Vec<DriveSample> {
        (0..n)
            .map(|k| DriveSample {
                drive_v: 50.0 + 0.1 * k as f64,
                reference_um: f64::NAN,
                y_um: 3.0,
            })
            .collect()
    }

    #[test]
    fn a_block_reads_what_the_same_samples_one_by_one_read() {
        let params = ScannerParams::default();
        let mut a = SimulatedScanner::new(&params, 5).unwrap();
        let mut b = SimulatedScanner::new(&params, 5).unwrap();
        for s in [&mut a, &mut b] {
            s.set_sensor(true).unwrap();
            s.start(StreamMode::OpenLoop).unwrap();
        }
        let drive = drive(500);
        let mut block = Vec::new();
        a.submit(&drive).unwrap();
        assert_eq!(a.collect(&mut block).unwrap(), 0);
        assert_eq!(block.len(), 500);
        let mut one = Vec::new();
        for (k, (d, expect)) in drive.iter().zip(&block).enumerate() {
            b.submit(std::slice::from_ref(d)).unwrap();
            assert_eq!(b.collect(&mut one).unwrap(), k as u64);
            assert_eq!(&one[0], expect);
        }
        assert_eq!(a.sample_clock(), 500);
        assert_eq!(b.sample_clock(), 500);
        assert!((a.model().time_s() - 500.0 / params.sample_rate_hz).abs() < 1e-12);
    }

    #[test]
    fn blocks_queued_ahead_come_back_in_order_tagged_with_their_first_sample() {
        let mut s = SimulatedScanner::new(&ScannerParams::default(), 1).unwrap();
        s.start(StreamMode::OpenLoop).unwrap();
        let d = drive(30);
        s.submit(&d[..10]).unwrap();
        s.submit(&d[10..25]).unwrap();
        s.submit(&d[25..]).unwrap();
        let mut r = Vec::new();
        assert_eq!(s.collect(&mut r).unwrap(), 0);
        assert_eq!(r.len(), 10);
        assert_eq!(s.collect(&mut r).unwrap(), 10);
        assert_eq!(r.len(), 15);
        assert_eq!(r[0].drive_v, d[10].drive_v);
        assert_eq!(s.collect(&mut r).unwrap(), 25);
        assert!(matches!(s.collect(&mut r), Err(ScannerError::Refused(_))));
        s.stop().unwrap();
        s.idle(70).unwrap();
        assert_eq!(s.sample_clock(), 100);
    }

    #[test]
    fn it_refuses_blocks_outside_a_stream_and_a_loop_of_its_own() {
        let mut s = SimulatedScanner::new(&ScannerParams::default(), 1).unwrap();
        let err = s.submit(&drive(3)).unwrap_err();
        assert!(matches!(err, ScannerError::Refused(_)), "{err}");
        assert_eq!(s.sample_clock(), 0);
        assert!(!s.info().tracking);
        let track = StreamMode::Track(crate::device::scanner::TrackingLoop {
            gains: postfit_core::control::PidGains::HIGH,
            drive_min_v: 0.0,
            drive_max_v: 150.0,
            max_step_v: 1.0,
            start_v: 0.0,
            start_um: 0.0,
            delay_samples: 0,
        });
        assert!(matches!(s.start(track), Err(ScannerError::Refused(_))));
    }
}
