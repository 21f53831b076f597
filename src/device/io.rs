//! The device's side of the scanner: [`Io`] owns the [`Scanner`], applies the
//! amplifier's slew limit to every sample it writes, keeps the backend's streams
//! (started in a mode, fed blocks ahead, stopped), enforces the block bounds the
//! backend declared, collects the decimated telemetry, and counts samples into blocks
//! (the unit at which the device thread serves commands, publishes progress and
//! checks for cancellation).
//!
//! A host closed loop goes one sample at a time ([`Io::step`]); every other pass is
//! streamed: [`Io::submit`] queues a block (up to [`Io::queue_blocks`] ahead) and
//! [`Io::collect`] takes the oldest block's readings back. The scanner's own sample
//! clock paces both; [`Io`] never sleeps.

use std::collections::VecDeque;

use super::TelemetryBatch;
use super::scanner::{DeviceInfo, DriveSample, Reading, Scanner, ScannerError, StreamMode};

/// Device time between two telemetry samples while idle, s: 20 samples a second,
/// a live reading for the scope that costs nothing.
pub const IDLE_TELEMETRY_PERIOD_S: f64 = 0.05;

/// A block submitted and not yet collected.
struct InFlight {
    /// The samples written (the pass's, then any held to reach the least block).
    block: Vec<DriveSample>,
    /// How many of them are the pass's.
    real: usize,
}

/// The scanner, the slew limit, the streams, telemetry and block counting.
pub(super) struct Io {
    /// The hardware.
    scanner: Box<dyn Scanner>,
    /// What the hardware is.
    pub info: DeviceInfo,
    /// The drive of the last sample collected, V.
    pub drive_v: f64,
    /// The y position of the last sample collected, µm (ideal y axis; 0 at rest).
    pub y_um: f64,
    /// The sensor's last reading (NaN when off or absent), µm.
    pub reading_um: f64,
    /// Largest drive change of one sample, V (the slew limit).
    max_step_v: f64,
    /// Samples whose commanded drive the slew limit cut (or that were not numbers).
    pub slew_limited_samples: u64,
    /// Telemetry being collected.
    telemetry: TelemetryBatch,
    /// Samples between telemetry samples.
    telemetry_every: usize,
    /// Samples since the last telemetry sample.
    telemetry_count: usize,
    /// Device time of the last idle telemetry sample, s.
    idle_sampled_s: f64,
    /// Samples per block.
    block_samples: usize,
    /// Samples left in the current block.
    block_left: usize,
    /// Samples written since the counter was last reset (job progress).
    pub samples_done: usize,
    /// The stream running, if one is.
    stream: Option<StreamMode>,
    /// The index the next block collected must start at.
    next_index: u64,
    /// The drive of the last sample submitted, V (where the slew limit starts).
    submitted_v: f64,
    /// Blocks submitted and not yet collected, oldest first.
    in_flight: VecDeque<InFlight>,
    /// Spent block buffers.
    spare: Vec<Vec<DriveSample>>,
    /// The readings of the block collected last.
    readings: Vec<Reading>,
    /// Idle time not yet a whole sample, s.
    idle_carry_s: f64,
    /// The index of the next sample submitted.
    submit_index: u64,
    /// Cuts are counted from this sample index on ([`Io::cuts_from`]).
    cut_mark: u64,
    /// Samples at or after `cut_mark` the slew limit cut.
    cuts_after_mark: u64,
}

impl Io {
    /// `scanner` at rest at `rest_v`, blocks of `block_samples` (clamped into the
    /// backend's bounds).
    pub fn new(
        scanner: Box<dyn Scanner>,
        info: DeviceInfo,
        rest_v: f64,
        max_slew_v_per_s: f64,
        telemetry_rate_hz: f64,
        block_samples: usize,
    ) -> Self {
        let telemetry_every = (info.sample_rate_hz / telemetry_rate_hz.max(1.0))
            .round()
            .max(1.0) as usize;
        let block_samples =
            block_samples.clamp(info.min_block_samples.max(1), info.max_block_samples.max(1));
        Self {
            max_step_v: max_slew_v_per_s / info.sample_rate_hz,
            scanner,
            info,
            drive_v: rest_v,
            y_um: 0.0,
            reading_um: f64::NAN,
            slew_limited_samples: 0,
            telemetry: TelemetryBatch::default(),
            telemetry_every,
            telemetry_count: 0,
            idle_sampled_s: f64::NEG_INFINITY,
            block_samples,
            block_left: block_samples,
            samples_done: 0,
            stream: None,
            next_index: 0,
            submitted_v: rest_v,
            in_flight: VecDeque::new(),
            spare: Vec::new(),
            readings: Vec::with_capacity(block_samples),
            idle_carry_s: 0.0,
            submit_index: 0,
            cut_mark: u64::MAX,
            cuts_after_mark: 0,
        }
    }

    /// The scanner, for what is not sampling (its lifecycle, the simulator's
    /// controls).
    pub fn scanner(&mut self) -> &mut dyn Scanner {
        self.scanner.as_mut()
    }

    /// Device time, s: the sample clock's count over the sample rate.
    pub fn time_s(&self) -> f64 {
        self.scanner.sample_clock() as f64 / self.info.sample_rate_hz
    }

    /// The scanner's worst lateness, s.
    pub fn max_lateness_s(&self) -> f64 {
        self.scanner.max_lateness_s()
    }

    /// Largest drive change of one sample, V.
    pub fn max_step_v(&self) -> f64 {
        self.max_step_v
    }

    /// Blocks a streamed pass keeps submitted ahead.
    pub fn queue_blocks(&self) -> usize {
        self.info.queue_blocks.max(1)
    }

    /// Blocks submitted and not yet collected.
    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// Samples per block.
    pub fn block_samples(&self) -> usize {
        self.block_samples
    }

    /// Switches the sensor (the stream, if any, stopped first); off forgets the last
    /// reading.
    ///
    /// # Errors
    /// The hardware failed.
    pub fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError> {
        self.stop_stream()?;
        if !on {
            self.reading_um = f64::NAN;
        }
        self.scanner.set_sensor(on)
    }

    /// Lets `seconds` pass with the drive held (the stream, if any, stopped first),
    /// as whole samples (the rest carried to the next call).
    ///
    /// # Errors
    /// The hardware failed.
    pub fn idle(&mut self, seconds: f64) -> Result<(), ScannerError> {
        self.stop_stream()?;
        let total_s = self.idle_carry_s + seconds.max(0.0);
        let samples = (total_s * self.info.sample_rate_hz).floor();
        self.idle_carry_s = total_s - samples / self.info.sample_rate_hz;
        if samples >= 1.0 {
            self.scanner.idle(samples as u64)?;
        }
        Ok(())
    }

    /// While the scanner sits idle (no block is written): one telemetry sample about
    /// every [`IDLE_TELEMETRY_PERIOD_S`] of device time (once 90 % of it has passed,
    /// so that a caller woken every period, give or take a sample's rounding of the
    /// time, samples every time), of the drive it holds and the sensor's reading (NaN
    /// while the sensor is off, as it is between jobs), with no reference, for no
    /// line is scanned. Whether one was taken.
    pub fn idle_telemetry(&mut self) -> bool {
        let now = self.time_s();
        if now - self.idle_sampled_s < 0.9 * IDLE_TELEMETRY_PERIOD_S {
            return false;
        }
        self.idle_sampled_s = now;
        let t = &mut self.telemetry;
        t.device_time_s.push(now);
        t.reference_um.push(f64::NAN);
        t.measured_um.push(self.reading_um);
        t.drive_v.push(self.drive_v);
        true
    }

    /// Whether the current block is full: the caller serves commands now.
    #[inline]
    pub fn block_due(&self) -> bool {
        self.block_left == 0
    }

    /// Starts the next block.
    pub fn next_block(&mut self) {
        self.block_left = self.block_samples;
    }

    /// Starts a stream in `mode`, unless one in that mode runs (an open-loop stream
    /// goes on; a tracking stream always starts afresh, from the drive held now).
    ///
    /// # Errors
    /// The hardware failed, or cannot run `mode`.
    pub fn start_stream(&mut self, mode: StreamMode) -> Result<(), ScannerError> {
        if self.stream == Some(StreamMode::OpenLoop) && mode == StreamMode::OpenLoop {
            return Ok(());
        }
        self.stop_stream()?;
        self.scanner.start(mode)?;
        if let Some(held) = self.scanner.held_drive_v()
            && held.is_finite()
            && (held - self.drive_v).abs() > 1e-9
        {
            tracing::warn!(
                held_v = held,
                believed_v = self.drive_v,
                "the backend holds another drive than the device last wrote (it restarted): going on from the one it holds"
            );
            self.drive_v = held;
        }
        self.stream = Some(mode);
        self.next_index = self.scanner.sample_clock();
        self.submit_index = self.next_index;
        self.submitted_v = self.drive_v;
        Ok(())
    }

    /// The sample clock's count now.
    pub fn sample_clock(&self) -> u64 {
        self.scanner.sample_clock()
    }

    /// Counts the samples the slew limit cuts from sample index `index` on (open
    /// loop: as they are written; tracking: as the backend reports them).
    pub fn count_cuts_from(&mut self, index: u64) {
        self.cut_mark = index;
        self.cuts_after_mark = 0;
    }

    /// The samples cut since [`Io::count_cuts_from`]'s index.
    pub fn cuts_counted(&self) -> u64 {
        self.cuts_after_mark
    }

    /// Ends the stream, if one runs. Blocks still queued (a pass stopped by a cancel
    /// or a fault) are collected first: the hardware plays what it was given, and the
    /// device must know the drive it holds; their readings are booked and otherwise
    /// dropped. A failing collect ends that (the hardware is not asked twice).
    ///
    /// # Errors
    /// The hardware failed.
    pub fn stop_stream(&mut self) -> Result<(), ScannerError> {
        while !self.in_flight.is_empty() {
            if self.collect().is_err() {
                break;
            }
        }
        for f in self.in_flight.drain(..) {
            self.spare.push(f.block);
        }
        self.submitted_v = self.drive_v;
        if self.stream.take().is_some() {
            self.scanner.stop()?;
        }
        Ok(())
    }

    /// The amplifier's slew limit, on every path (scan lines, overrides, the PID,
    /// ramps): a commanded step larger than one sample's worth is cut; a drive that is
    /// not a number holds the last one.
    #[inline]
    fn limit(&mut self, index: u64, previous_v: f64, drive_v: f64) -> f64 {
        let step = drive_v - previous_v;
        let limited = if !drive_v.is_finite() {
            previous_v
        } else if step.abs() > self.max_step_v {
            previous_v + self.max_step_v.copysign(step)
        } else {
            return drive_v;
        };
        self.count_cut(index);
        limited
    }

    /// One sample cut by the slew limit.
    #[inline]
    fn count_cut(&mut self, index: u64) {
        self.slew_limited_samples += 1;
        if index >= self.cut_mark {
            self.cuts_after_mark += 1;
        }
    }

    /// One sample of a host closed loop, read back before the next is computed:
    /// `drive_v` on x, `y_um` on y; `reference_um` is for telemetry. Needs
    /// [`DeviceInfo::closed_loop`].
    ///
    /// # Errors
    /// The hardware failed, or it cannot turn a sample around (`Refused`).
    #[inline]
    pub fn step(
        &mut self,
        drive_v: f64,
        reference_um: f64,
        y_um: f64,
    ) -> Result<Reading, ScannerError> {
        if !self.info.closed_loop {
            return Err(ScannerError::Refused(format!(
                "the {} backend cannot turn a sample around: no host loop",
                self.info.kind
            )));
        }
        self.start_stream(StreamMode::OpenLoop)?;
        if !self.in_flight.is_empty() {
            // A host loop needs the last reading: what a pass left queued comes first.
            return Err(ScannerError::Refused(
                "a host loop sample with blocks still queued".into(),
            ));
        }
        self.submit(1, |_| (drive_v, reference_um, y_um))?;
        let (_, readings) = self.collect()?;
        Ok(readings[0])
    }

    /// Queues `n` samples (1 to [`Io::block_samples`]) generated by `sample(i)` as
    /// `(drive_v, reference_um, y_um)` in the stream running: the drive slew-limited
    /// (open loop) or not read (tracking). A block shorter than the backend's least is
    /// filled out with its last sample held.
    ///
    /// # Errors
    /// The hardware failed, or no stream runs (`Refused`).
    pub fn submit(
        &mut self,
        n: usize,
        mut sample: impl FnMut(usize) -> (f64, f64, f64),
    ) -> Result<(), ScannerError> {
        let Some(mode) = self.stream else {
            return Err(ScannerError::Refused("a block with no stream".into()));
        };
        let n = n.clamp(1, self.block_samples);
        let mut block = self.spare.pop().unwrap_or_default();
        block.clear();
        let open = mode == StreamMode::OpenLoop;
        let mut previous_v = self.submitted_v;
        for i in 0..n {
            let (drive_v, reference_um, y_um) = sample(i);
            let drive_v = if open {
                let v = self.limit(self.submit_index + i as u64, previous_v, drive_v);
                previous_v = v;
                v
            } else {
                f64::NAN
            };
            block.push(DriveSample {
                drive_v,
                reference_um,
                y_um,
            });
        }
        let least = self.info.min_block_samples.max(1);
        if let Some(&last) = block.last() {
            block.resize(n.max(least), last);
        }
        self.submitted_v = previous_v;
        let result = self.scanner.submit(&block);
        match result {
            Ok(()) => {
                self.submit_index += block.len() as u64;
                self.in_flight.push_back(InFlight { block, real: n });
                Ok(())
            }
            Err(e) => {
                self.spare.push(block);
                Err(e)
            }
        }
    }

    /// The readings of the oldest block queued (the pass's samples only), and its
    /// first sample's index; books the block (drive, position, telemetry, counts).
    ///
    /// # Errors
    /// The hardware failed, or its readings break the contract: not one per sample,
    /// or not the samples next in the stream (samples lost: an `Underrun`).
    pub fn collect(&mut self) -> Result<(u64, &[Reading]), ScannerError> {
        let Some(flight) = self.in_flight.pop_front() else {
            return Err(ScannerError::Refused("collect with nothing queued".into()));
        };
        let mut readings = std::mem::take(&mut self.readings);
        let first = match self.scanner.collect(&mut readings) {
            Ok(first) => first,
            Err(e) => {
                self.readings = readings;
                self.spare.push(flight.block);
                return Err(e);
            }
        };
        let expected = self.next_index;
        let len = flight.block.len();
        let broken = if readings.len() != len {
            Some(ScannerError::Refused(format!(
                "the backend returned {} readings for a block of {len} samples",
                readings.len()
            )))
        } else if first != expected {
            Some(ScannerError::Underrun(format!(
                "the block read back starts at sample {first}, the stream was at sample {expected}: samples were lost"
            )))
        } else {
            None
        };
        if let Some(e) = broken {
            self.readings = readings;
            self.spare.push(flight.block);
            return Err(e);
        }
        self.next_index = first + len as u64;
        self.book(&flight.block, &readings, first);
        self.readings = readings;
        self.spare.push(flight.block);
        Ok((first, &self.readings[..flight.real]))
    }

    /// Books a collected block: the drive and position it left, its telemetry, the
    /// block and progress counts.
    #[inline]
    fn book(&mut self, block: &[DriveSample], readings: &[Reading], first: u64) {
        let Some((last, reading)) = block.last().zip(readings.last()) else {
            return;
        };
        let tracking = matches!(self.stream, Some(StreamMode::Track(_)));
        self.drive_v = if tracking {
            reading.drive_v
        } else {
            last.drive_v
        };
        self.y_um = last.y_um;
        self.reading_um = reading.sensor_um.unwrap_or(f64::NAN);
        let rate = self.info.sample_rate_hz;
        for (i, (d, reading)) in block.iter().zip(readings).enumerate() {
            if tracking && reading.slew_limited {
                self.count_cut(first + i as u64);
            }
            self.telemetry_count += 1;
            if self.telemetry_count >= self.telemetry_every {
                self.telemetry_count = 0;
                let t = &mut self.telemetry;
                t.device_time_s.push((first + i as u64 + 1) as f64 / rate);
                t.reference_um.push(d.reference_um);
                t.measured_um.push(reading.sensor_um.unwrap_or(f64::NAN));
                t.drive_v
                    .push(if tracking { reading.drive_v } else { d.drive_v });
            }
        }
        self.samples_done += block.len();
        self.block_left = self.block_left.saturating_sub(block.len());
    }

    /// The telemetry collected since the last call, if any.
    pub fn take_telemetry(&mut self) -> Option<TelemetryBatch> {
        (!self.telemetry.drive_v.is_empty()).then(|| std::mem::take(&mut self.telemetry))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::SimulatedScanner;

    fn io(rest_v: f64) -> Io {
        let scanner = SimulatedScanner::new(&Default::default(), 3).expect("the default simulator");
        let info = scanner.info();
        Io::new(Box::new(scanner), info, rest_v, 1e6, 1000.0, 1000)
    }

    #[test]
    fn idle_telemetry_is_the_held_drive_at_most_every_period_without_a_reference() {
        let mut io = io(12.5);
        assert!(io.idle_telemetry(), "the first idle moment is sampled");
        // Not again before (most of) a period of device time has passed.
        io.idle(IDLE_TELEMETRY_PERIOD_S / 2.0).unwrap();
        assert!(!io.idle_telemetry());
        io.idle(IDLE_TELEMETRY_PERIOD_S / 2.0).unwrap();
        assert!(io.idle_telemetry());
        for _ in 0..3 {
            io.idle(IDLE_TELEMETRY_PERIOD_S).unwrap();
            assert!(io.idle_telemetry());
        }
        let b = io.take_telemetry().expect("a batch");
        assert_eq!(b.drive_v, [12.5; 5]);
        assert!(
            b.reference_um.iter().all(|r| r.is_nan()),
            "no line, no reference"
        );
        assert!(
            b.measured_um.iter().all(|m| m.is_nan()),
            "the sensor is off"
        );
        let t = &b.device_time_s;
        assert!(
            t.windows(2)
                .all(|w| w[1] - w[0] >= 0.9 * IDLE_TELEMETRY_PERIOD_S),
            "{t:?}"
        );
        assert!(io.take_telemetry().is_none(), "taken once");
    }

    /// An open-loop stream on a recording backend of the default simulator: `rate`
    /// samples a second, slew limit `slew_v_per_s`, telemetry at 1 kHz, blocks of
    /// `block`, the backend's least block `least`.
    fn recorded(
        slew_v_per_s: f64,
        block: usize,
        least: usize,
    ) -> (
        Io,
        std::sync::Arc<std::sync::Mutex<crate::device::Recorded>>,
    ) {
        let sim = SimulatedScanner::new(&Default::default(), 3).expect("the default simulator");
        let info = DeviceInfo {
            min_block_samples: least,
            ..sim.info()
        };
        let scanner = crate::device::RecordingScanner::new(Box::new(sim)).with_info(info.clone());
        let record = scanner.record();
        let mut io = Io::new(Box::new(scanner), info, 0.0, slew_v_per_s, 1000.0, block);
        io.start_stream(StreamMode::OpenLoop).expect("a stream");
        (io, record)
    }

    /// The slew limit: a commanded step of 10 V at 1 V a sample is written as the
    /// ramp 1, 2, …, 10 V, nine samples cut (the tenth step is 1 V, within it); a
    /// drive that is not a number holds the last one and is counted; cuts are
    /// counted from the mark on only.
    #[test]
    fn the_slew_limit_cuts_a_step_into_a_ramp_and_counts_each_cut() {
        let rate = SimulatedScanner::new(&Default::default(), 3)
            .unwrap()
            .info()
            .sample_rate_hz;
        let (mut io, record) = recorded(rate, 1000, 1);
        assert_eq!(io.max_step_v(), 1.0);
        io.count_cuts_from(5);
        io.submit(14, |i| {
            (if i == 12 { f64::NAN } else { 10.0 }, f64::NAN, 0.0)
        })
        .unwrap();
        io.collect().unwrap();
        let drives = record.lock().unwrap().drives_v.clone();
        let expected: Vec<f64> = (1..=10).chain([10, 10, 10, 10]).map(f64::from).collect();
        assert_eq!(drives, expected);
        assert_eq!(io.slew_limited_samples, 9 + 1);
        // Samples 5..=8 were cut, and the NaN at 12.
        assert_eq!(io.cuts_counted(), 4 + 1);
        assert_eq!(io.drive_v, 10.0);
        // The next block starts from where the last one ended: no new step.
        io.submit(3, |_| (9.5, f64::NAN, 0.0)).unwrap();
        io.collect().unwrap();
        assert_eq!(io.slew_limited_samples, 10);
        assert_eq!(io.drive_v, 9.5);
    }

    /// Telemetry keeps every (sample rate / telemetry rate)-th sample with its own
    /// device time and drive, across blocks.
    #[test]
    fn telemetry_keeps_one_sample_in_every_decimation_with_its_time() {
        let (mut io, _) = recorded(1e9, 250, 1);
        let rate = io.info.sample_rate_hz;
        let every = (rate / 1000.0).round() as usize;
        let drive = |k: usize| k as f64 * 1e-3;
        let mut k = 0;
        while k < 10 * every {
            io.submit(250, |i| (drive(k + i), f64::NAN, 0.0)).unwrap();
            io.collect().unwrap();
            k += 250;
        }
        let batch = io.take_telemetry().expect("a batch");
        assert_eq!(batch.drive_v.len(), 10);
        for (j, (v, t)) in batch.drive_v.iter().zip(&batch.device_time_s).enumerate() {
            let sample = (j + 1) * every - 1;
            assert_eq!(*v, drive(sample), "telemetry sample {j}");
            assert_eq!(*t, (sample + 1) as f64 / rate, "telemetry sample {j}");
        }
        assert!(io.take_telemetry().is_none(), "taken once");
    }

    /// Block counting: a block is due once its samples are written, whatever the
    /// submits' sizes; progress counts every sample the backend played; a submit
    /// shorter than the backend's least block is filled out with its last sample
    /// held, and only its own readings come back.
    #[test]
    fn blocks_are_counted_and_a_short_block_is_filled_out_to_the_least() {
        let (mut io, record) = recorded(1e9, 1000, 50);
        for n in [400, 500] {
            io.submit(n, |_| (1.0, f64::NAN, 0.0)).unwrap();
            io.collect().unwrap();
            assert!(!io.block_due());
        }
        io.submit(100, |_| (1.0, f64::NAN, 0.0)).unwrap();
        io.collect().unwrap();
        assert!(io.block_due());
        io.next_block();
        assert!(!io.block_due());
        assert_eq!(io.samples_done, 1000);
        // Ten samples, the backend's least is 50: 40 more of the last held.
        io.submit(10, |i| (1.0 + i as f64 * 0.1, f64::NAN, 0.0))
            .unwrap();
        let (first, readings) = io.collect().unwrap();
        assert_eq!((first, readings.len()), (1000, 10));
        let record = record.lock().unwrap();
        assert_eq!(record.smallest_block, 50);
        assert!(record.drives_v[1010..].iter().all(|&v| v == 1.9));
        assert_eq!(io.samples_done, 1050);
        assert_eq!(io.drive_v, 1.9);
        // The block size is clamped into the backend's bounds.
        drop(record);
        let (io, _) = recorded(1e9, 5, 50);
        assert_eq!(io.block_samples(), 50);
    }
}
