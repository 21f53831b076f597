//! The recording backend: any [`Scanner`] (the simulator, in the tests) behind a
//! scanner that records every sample it is given and every sensor switch, and fails
//! on cue with any [`ScannerError`] — what a test needs to check the slew limit on
//! every path, the park's ramp, and that each kind of backend error faults and parks.
//!
//! It goes through the same trait as any backend: the device cannot tell it from the
//! scanner it wraps. The record is shared ([`RecordingScanner::record`]), so a test
//! reads it, or arms a [`Script`], while the device thread runs.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use super::scanner::{
    DeviceInfo, DriveSample, Reading, Scanner, ScannerError, SimulatorControl, StreamMode,
};

/// When the backend fails, and how.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Script {
    /// Fail the submit that would write the `n`-th sample (1-based) after the script
    /// was armed, whatever the stream.
    pub after_samples: u64,
    /// The error. [`ScannerError::DeviceLost`] stays: every later call fails too;
    /// any other fails `times` transfers in a row.
    pub error: ScannerError,
    /// How many transfers in a row fail (at least 1).
    pub times: u32,
}

/// What the recorder saw.
#[derive(Debug, Default)]
pub struct Recorded {
    /// Every drive written, in order, V.
    pub drives_v: Vec<f64>,
    /// Every y written, in order, µm.
    pub ys_um: Vec<f64>,
    /// The sensor switches: (samples written before it, on).
    pub sensor: Vec<(usize, bool)>,
    /// Largest |Δv| between consecutive samples, V.
    pub max_step_v: f64,
    /// Samples given a drive that is not a number.
    pub not_finite: usize,
    /// The largest block one submit wrote.
    pub largest_block: usize,
    /// The smallest block one submit wrote (0 before the first).
    pub smallest_block: usize,
    /// Blocks submitted.
    pub transfers: usize,
    /// The most blocks queued (submitted, not yet collected) at once.
    pub deepest_queue: usize,
    /// Streams started, by mode: (open loop, tracking).
    pub streams: (usize, usize),
    /// Every call that broke the contract of the DeviceInfo it reports (each also
    /// refused): what a strict backend would refuse.
    pub violations: Vec<String>,
    /// The errors returned: (samples written before it, error).
    pub failures: Vec<(usize, ScannerError)>,
    /// The script in force.
    script: Option<Script>,
    /// Samples written since the script was armed.
    since_armed: u64,
    /// Whether the sensor is on.
    sensor_on: bool,
    /// A lost device stays lost.
    lost: Option<ScannerError>,
    /// Hang the next transfer (a call that never returns) until released.
    hang_armed: bool,
    /// A transfer is hung now.
    pub hung: bool,
    /// The hung transfer may return.
    released: bool,
    /// The stream running.
    stream: Option<StreamMode>,
    /// Blocks submitted and not yet collected.
    queued: usize,
    /// The y of each tracked block not yet collected (its drive is booked when it
    /// comes back).
    tracked_ys: std::collections::VecDeque<Vec<f64>>,
}

impl Recorded {
    /// Arms `script` from now on (its count starts at zero).
    pub fn arm(&mut self, script: Script) {
        self.script = Some(script);
        self.since_armed = 0;
    }

    /// Hangs the next transfer, as a driver stuck in a call does, until
    /// [`FailureWatch::release`] (or a minute, so that a test that never releases it
    /// ends); it then fails as a lost device.
    pub fn arm_hang(&mut self) {
        self.hang_armed = true;
        self.released = false;
    }

    /// Whether the device was lost.
    pub fn lost(&self) -> bool {
        self.lost.is_some()
    }

    /// Fails the transfer of `block` if the script says so.
    fn scripted_failure(&mut self, block: usize) -> Option<ScannerError> {
        if let Some(lost) = &self.lost {
            return Some(lost.clone());
        }
        let script = self.script.clone()?;
        if self.since_armed + (block as u64) < script.after_samples {
            self.since_armed += block as u64;
            return None;
        }
        let error = script.error.clone();
        if script.times > 1 {
            self.script = Some(Script {
                times: script.times - 1,
                ..script
            });
        } else {
            self.script = None;
        }
        if matches!(error, ScannerError::DeviceLost(_)) {
            self.lost = Some(error.clone());
        }
        Some(error)
    }

    /// A call that breaks the contract: recorded, and refused.
    fn violation(&mut self, what: String) -> ScannerError {
        self.violations.push(what.clone());
        ScannerError::Refused(what)
    }

    /// Books a block's drive: written (open loop) or applied (tracking, at collect).
    fn book_drives(&mut self, drives: impl Iterator<Item = (f64, f64)>) {
        for (v, y) in drives {
            if !v.is_finite() {
                self.not_finite += 1;
            }
            if let Some(&last) = self.drives_v.last() {
                self.max_step_v = self.max_step_v.max((v - last).abs());
            }
            self.drives_v.push(v);
            self.ys_um.push(y);
        }
    }

    /// Books a block written.
    fn book(&mut self, drive: &[DriveSample]) {
        self.transfers += 1;
        self.largest_block = self.largest_block.max(drive.len());
        self.smallest_block = if self.transfers == 1 {
            drive.len()
        } else {
            self.smallest_block.min(drive.len())
        };
        if matches!(self.stream, Some(StreamMode::Track(_))) {
            self.tracked_ys
                .push_back(drive.iter().map(|d| d.y_um).collect());
            return;
        }
        for d in drive {
            if !d.drive_v.is_finite() {
                self.not_finite += 1;
            }
            if let Some(&last) = self.drives_v.last() {
                self.max_step_v = self.max_step_v.max((d.drive_v - last).abs());
            }
            self.drives_v.push(d.drive_v);
            self.ys_um.push(d.y_um);
        }
    }
}

/// A scanner that records what it is given and fails on cue.
pub struct RecordingScanner {
    /// The scanner that does the work.
    inner: Box<dyn Scanner>,
    /// The record, shared with the test.
    record: Arc<Mutex<Recorded>>,
    /// Told of every failure returned.
    failed: Arc<Condvar>,
    /// What it reports instead of `inner`'s DeviceInfo, if set.
    info: Option<DeviceInfo>,
}

/// Waits for the recording scanner's failures (and blocks), from another thread.
#[derive(Clone)]
pub struct FailureWatch {
    record: Arc<Mutex<Recorded>>,
    failed: Arc<Condvar>,
}

impl FailureWatch {
    /// Blocks until the backend has returned at least `n` errors, or `timeout`
    /// passes; whether it had.
    pub fn wait(&self, n: usize, timeout: Duration) -> bool {
        let record = self.record.lock().unwrap_or_else(|e| e.into_inner());
        let (record, _) = self
            .failed
            .wait_timeout_while(record, timeout, |r| r.failures.len() < n)
            .unwrap_or_else(|e| e.into_inner());
        record.failures.len() >= n
    }

    /// Blocks until the backend has taken at least `n` blocks, or `timeout` passes;
    /// whether it had.
    pub fn wait_blocks(&self, n: usize, timeout: Duration) -> bool {
        let record = self.record.lock().unwrap_or_else(|e| e.into_inner());
        let (record, _) = self
            .failed
            .wait_timeout_while(record, timeout, |r| r.transfers < n)
            .unwrap_or_else(|e| e.into_inner());
        record.transfers >= n
    }

    /// Blocks until a transfer hangs ([`Recorded::arm_hang`]), or `timeout` passes;
    /// whether one did.
    pub fn wait_hung(&self, timeout: Duration) -> bool {
        let record = self.record.lock().unwrap_or_else(|e| e.into_inner());
        let (record, _) = self
            .failed
            .wait_timeout_while(record, timeout, |r| !r.hung)
            .unwrap_or_else(|e| e.into_inner());
        record.hung
    }

    /// Lets a hung transfer return (failing as a lost device).
    pub fn release(&self) {
        self.record
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .released = true;
        self.failed.notify_all();
    }
}

impl RecordingScanner {
    /// Records what `inner` is given.
    pub fn new(inner: Box<dyn Scanner>) -> Self {
        Self {
            inner,
            record: Arc::new(Mutex::new(Recorded::default())),
            failed: Arc::new(Condvar::new()),
            info: None,
        }
    }

    /// Reports `info` instead of the wrapped scanner's (a backend that describes
    /// itself wrongly).
    #[must_use]
    pub fn with_info(mut self, info: DeviceInfo) -> Self {
        self.info = Some(info);
        self
    }

    /// The record, to read or arm while the device runs.
    pub fn record(&self) -> Arc<Mutex<Recorded>> {
        self.record.clone()
    }

    /// A way to wait for the failures it returns.
    pub fn failures(&self) -> FailureWatch {
        FailureWatch {
            record: self.record.clone(),
            failed: self.failed.clone(),
        }
    }

    /// The record, locked (a poisoned lock still holds the record).
    fn lock(&self) -> MutexGuard<'_, Recorded> {
        self.record.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Scanner for RecordingScanner {
    fn info(&self) -> DeviceInfo {
        self.info.clone().unwrap_or_else(|| self.inner.info())
    }

    fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError> {
        {
            let mut record = self.lock();
            if let Some(lost) = &record.lost {
                return Err(lost.clone());
            }
            if record.stream.is_some() {
                return Err(record.violation("the sensor switched while a stream runs".into()));
            }
            let at = record.drives_v.len();
            record.sensor.push((at, on));
            record.sensor_on = on;
        }
        self.inner.set_sensor(on)
    }

    fn start(&mut self, mode: StreamMode) -> Result<(), ScannerError> {
        let tracking = self.info().tracking;
        {
            let mut record = self.lock();
            if let Some(lost) = &record.lost {
                return Err(lost.clone());
            }
            if record.stream.is_some() {
                return Err(record.violation("start with a stream running".into()));
            }
            match mode {
                StreamMode::Track(_) if !tracking => {
                    return Err(record.violation(
                        "a tracking stream on a backend that reports no tracking".into(),
                    ));
                }
                StreamMode::Track(_) => record.streams.1 += 1,
                StreamMode::OpenLoop => record.streams.0 += 1,
            }
            record.stream = Some(mode);
            record.queued = 0;
            record.tracked_ys.clear();
        }
        self.inner.start(mode)
    }

    fn submit(&mut self, block: &[DriveSample]) -> Result<(), ScannerError> {
        let info = self.info();
        {
            let mut record = self.lock();
            if record.hang_armed {
                record.hang_armed = false;
                record.hung = true;
                self.failed.notify_all();
                let (mut record, _) = self
                    .failed
                    .wait_timeout_while(record, Duration::from_secs(60), |r| !r.released)
                    .unwrap_or_else(|e| e.into_inner());
                record.hung = false;
                let lost = ScannerError::DeviceLost("the hung call was released".into());
                record.lost = Some(lost.clone());
                return Err(lost);
            }
            if record.stream.is_none() {
                return Err(record.violation("a block submitted with no stream".into()));
            }
            let n = block.len();
            if n < info.min_block_samples || n > info.max_block_samples {
                return Err(record.violation(format!(
                    "a block of {n} samples, outside {}..={}",
                    info.min_block_samples, info.max_block_samples
                )));
            }
            let queued = record.queued;
            if queued >= info.queue_blocks {
                return Err(record.violation(format!(
                    "a block submitted with {queued} queued, at most {}",
                    info.queue_blocks
                )));
            }
            if let Some(error) = record.scripted_failure(n) {
                let at = record.drives_v.len();
                record.failures.push((at, error.clone()));
                self.failed.notify_all();
                return Err(error);
            }
            record.book(block);
            record.queued += 1;
            record.deepest_queue = record.deepest_queue.max(record.queued);
            self.failed.notify_all();
        }
        self.inner.submit(block)
    }

    fn collect(&mut self, readings: &mut Vec<Reading>) -> Result<u64, ScannerError> {
        {
            let mut record = self.lock();
            if let Some(lost) = &record.lost {
                return Err(lost.clone());
            }
            if record.queued == 0 {
                return Err(record.violation("collect with nothing queued".into()));
            }
            record.queued -= 1;
        }
        let first = self.inner.collect(readings)?;
        let mut record = self.lock();
        if matches!(record.stream, Some(StreamMode::Track(_))) {
            // What the backend's loop applied; y as it was written.
            let ys = record.tracked_ys.pop_front().unwrap_or_default();
            record.book_drives(readings.iter().map(|r| r.drive_v).zip(ys));
        }
        Ok(first)
    }

    fn stop(&mut self) -> Result<(), ScannerError> {
        {
            let mut record = self.lock();
            if let Some(lost) = &record.lost {
                return Err(lost.clone());
            }
            if record.stream.take().is_none() {
                return Err(record.violation("stop with no stream".into()));
            }
            record.queued = 0;
        }
        self.inner.stop()
    }

    fn sample_clock(&self) -> u64 {
        self.inner.sample_clock()
    }

    fn idle(&mut self, samples: u64) -> Result<(), ScannerError> {
        {
            let mut record = self.lock();
            if let Some(lost) = &record.lost {
                return Err(lost.clone());
            }
            if record.stream.is_some() {
                return Err(record.violation("idle while a stream runs".into()));
            }
        }
        self.inner.idle(samples)
    }

    fn max_lateness_s(&self) -> f64 {
        self.inner.max_lateness_s()
    }

    fn simulator(&mut self) -> Option<&mut dyn SimulatorControl> {
        self.inner.simulator()
    }
}
