//! A backend that runs the loop beside the hardware, as an FPGA's PID or a DAQ
//! server's does: [`TrackingScanner`] puts a [`StreamMode::Track`] loop in front of any
//! backend that can turn a sample around (the simulator), and reports itself as a
//! streaming DAQ would — no host loop, tracking offered, blocks queued ahead, a least
//! block. The device then closes every loop (the approach, the prescan, closed-loop
//! frames) through it, block by block. `postfit-sim daq-server` serves the simulator
//! behind one, and the tests use it for the path without a host loop.

use std::collections::VecDeque;

use postfit_core::control::Pid;

use super::scanner::{
    DeviceInfo, DriveSample, Reading, Scanner, ScannerError, SimulatorControl, StreamMode,
    TrackingLoop,
};

/// The loop of a tracking stream, running.
struct Running {
    /// The controller.
    pid: Pid,
    /// What it was handed.
    spec: TrackingLoop,
    /// The readings not yet used, oldest first (`m(−1)` first).
    readings: VecDeque<f64>,
    /// Samples applied so far in the stream.
    k: usize,
    /// The drive of the last sample, V.
    applied_v: f64,
}

impl Running {
    /// The drive of the next sample, for `reference_um`, and whether the slew limit
    /// cut it.
    #[inline]
    fn next(&mut self, reference_um: f64) -> (f64, bool) {
        let wanted = if self.k < self.spec.delay_samples {
            self.spec.start_v
        } else {
            let m = self.readings.pop_front().unwrap_or(f64::NAN);
            self.pid.update(reference_um, m)
        };
        self.k += 1;
        let step = wanted - self.applied_v;
        let (v, cut) = if step.abs() > self.spec.max_step_v {
            (self.applied_v + self.spec.max_step_v.copysign(step), true)
        } else {
            (wanted, false)
        };
        self.applied_v = v;
        (v, cut)
    }
}

/// A host-loop backend with the loop moved to its side.
pub struct TrackingScanner {
    /// The backend that turns a sample around.
    inner: Box<dyn Scanner>,
    /// What it reports.
    info: DeviceInfo,
    /// The tracking loop, while a tracking stream runs.
    running: Option<Running>,
    /// The tracking stream's blocks not yet run, and their first sample's index.
    queued: VecDeque<(u64, Vec<DriveSample>)>,
    /// The index of the next sample submitted in a tracking stream.
    next_index: u64,
    /// The inner backend's readings of one sample.
    one: Vec<Reading>,
}

impl TrackingScanner {
    /// `inner` (which must report a host loop) behind a loop of its own, reporting
    /// `queue_blocks` blocks queued and blocks of at least `min_block_samples`.
    ///
    /// # Errors
    /// `inner` cannot turn a sample around (`Refused`).
    pub fn new(
        inner: Box<dyn Scanner>,
        queue_blocks: usize,
        min_block_samples: usize,
    ) -> Result<Self, ScannerError> {
        let inner_info = inner.info();
        if !inner_info.closed_loop {
            return Err(ScannerError::Refused(format!(
                "the {} backend cannot turn a sample around: no loop can run beside it",
                inner_info.kind
            )));
        }
        let info = DeviceInfo {
            closed_loop: false,
            tracking: true,
            queue_blocks,
            min_block_samples,
            max_block_samples: inner_info.max_block_samples.max(min_block_samples),
            ..inner_info
        };
        Ok(Self {
            inner,
            info,
            running: None,
            queued: VecDeque::new(),
            next_index: 0,
            one: Vec::with_capacity(1),
        })
    }
}

impl Scanner for TrackingScanner {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn open(&mut self) -> Result<(), ScannerError> {
        self.inner.open()
    }

    fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError> {
        self.inner.set_sensor(on)
    }

    fn start(&mut self, mode: StreamMode) -> Result<(), ScannerError> {
        self.inner.start(StreamMode::OpenLoop)?;
        self.queued.clear();
        self.running = match mode {
            StreamMode::OpenLoop => None,
            StreamMode::Track(spec) => {
                let mut pid = Pid::new(
                    spec.gains,
                    1.0 / self.info.sample_rate_hz,
                    spec.drive_min_v,
                    spec.drive_max_v,
                );
                pid.reset(spec.start_v, spec.start_um);
                self.next_index = self.inner.sample_clock();
                Some(Running {
                    pid,
                    spec,
                    readings: VecDeque::from([spec.start_um]),
                    k: 0,
                    applied_v: spec.start_v,
                })
            }
        };
        Ok(())
    }

    fn submit(&mut self, block: &[DriveSample]) -> Result<(), ScannerError> {
        if self.running.is_none() {
            return self.inner.submit(block);
        }
        self.queued.push_back((self.next_index, block.to_vec()));
        self.next_index += block.len() as u64;
        Ok(())
    }

    fn collect(&mut self, readings: &mut Vec<Reading>) -> Result<u64, ScannerError> {
        let Some(running) = &mut self.running else {
            return self.inner.collect(readings);
        };
        let Some((first, block)) = self.queued.pop_front() else {
            return Err(ScannerError::Refused(
                "collect with no block submitted".into(),
            ));
        };
        readings.clear();
        for d in &block {
            let (v, cut) = running.next(d.reference_um);
            self.inner.submit(&[DriveSample {
                drive_v: v,
                reference_um: d.reference_um,
                y_um: d.y_um,
            }])?;
            self.inner.collect(&mut self.one)?;
            let mut r = self.one[0];
            r.drive_v = v;
            r.slew_limited = cut;
            running.readings.push_back(r.sensor_um.unwrap_or(f64::NAN));
            readings.push(r);
        }
        Ok(first)
    }

    fn stop(&mut self) -> Result<(), ScannerError> {
        self.running = None;
        self.queued.clear();
        self.inner.stop()
    }

    fn sample_clock(&self) -> u64 {
        self.inner.sample_clock()
    }

    fn idle(&mut self, samples: u64) -> Result<(), ScannerError> {
        self.inner.idle(samples)
    }

    fn close(&mut self) -> Result<(), ScannerError> {
        self.inner.close()
    }

    fn max_lateness_s(&self) -> f64 {
        self.inner.max_lateness_s()
    }

    fn simulator(&mut self) -> Option<&mut dyn SimulatorControl> {
        self.inner.simulator()
    }
}
