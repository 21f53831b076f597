//! The device's side of the scanner: [`Io`] owns the [`Scanner`], applies the
//! amplifier's slew limit to every sample on every path, collects the decimated
//! telemetry, and counts samples into blocks (the unit at which the device thread
//! serves commands, publishes progress and checks for cancellation).
//!
//! Closed loops go one sample at a time ([`Io::step`]); open-loop passes write up to
//! the rest of the current block in one [`Scanner::transfer`] ([`Io::write`]). The
//! scanner's own sample clock paces both; [`Io`] never sleeps.

use super::TelemetryBatch;
use super::scanner::{DeviceInfo, DriveSample, Reading, Scanner, ScannerError};

/// Device time between two telemetry samples while idle, s: 20 samples a second,
/// a live reading for the scope that costs nothing.
pub const IDLE_TELEMETRY_PERIOD_S: f64 = 0.05;

/// The scanner, the slew limit, telemetry and block counting.
pub(super) struct Io {
    /// The hardware.
    scanner: Box<dyn Scanner>,
    /// What the hardware is.
    pub info: DeviceInfo,
    /// The drive of the last sample, V.
    pub drive_v: f64,
    /// The y position of the last sample, µm (ideal y axis; 0 at rest).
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
    /// The block being written.
    out: Vec<DriveSample>,
    /// The reference of each sample being written, µm (telemetry only).
    refs: Vec<f64>,
    /// The readings of the block written.
    readings: Vec<Reading>,
}

impl Io {
    /// `scanner` at rest at `rest_v`, blocks of `block_samples` (at most what the
    /// backend takes in one transfer).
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
            out: Vec::with_capacity(block_samples),
            refs: Vec::with_capacity(block_samples),
            readings: Vec::with_capacity(block_samples),
        }
    }

    /// The scanner, for what is not sampling (its time, the simulator's controls).
    pub fn scanner(&mut self) -> &mut dyn Scanner {
        self.scanner.as_mut()
    }

    /// Device time, s.
    pub fn time_s(&self) -> f64 {
        self.scanner.time_s()
    }

    /// The scanner's worst lateness, s.
    pub fn max_lateness_s(&self) -> f64 {
        self.scanner.max_lateness_s()
    }

    /// Largest drive change of one sample, V.
    pub fn max_step_v(&self) -> f64 {
        self.max_step_v
    }

    /// Switches the sensor; off forgets the last reading.
    ///
    /// # Errors
    /// The hardware failed.
    pub fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError> {
        if !on {
            self.reading_um = f64::NAN;
        }
        self.scanner.set_sensor(on)
    }

    /// Lets `seconds` pass with the drive held.
    ///
    /// # Errors
    /// The hardware failed.
    pub fn idle(&mut self, seconds: f64) -> Result<(), ScannerError> {
        self.scanner.idle(seconds)
    }

    /// While the scanner sits idle (no block is written): one telemetry sample about
    /// every [`IDLE_TELEMETRY_PERIOD_S`] of device time (once 90 % of it has passed,
    /// so that a caller woken every period, give or take a sample's rounding of the
    /// time, samples every time), of the drive it holds and the sensor's reading (NaN
    /// while the sensor is off, as it is between jobs), with no reference, for no
    /// line is scanned. Whether one was taken.
    pub fn idle_telemetry(&mut self) -> bool {
        let now = self.scanner.time_s();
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

    /// Samples that still fit into the current block (at least 1).
    #[inline]
    pub fn block_room(&self) -> usize {
        self.block_left.max(1)
    }

    /// The amplifier's slew limit, on every path (scan lines, overrides, the PID,
    /// ramps): a commanded step larger than one sample's worth is cut; a drive that is
    /// not a number holds the last one.
    #[inline]
    fn limit(&mut self, previous_v: f64, drive_v: f64) -> f64 {
        let step = drive_v - previous_v;
        if !drive_v.is_finite() {
            self.slew_limited_samples += 1;
            previous_v
        } else if step.abs() > self.max_step_v {
            self.slew_limited_samples += 1;
            previous_v + self.max_step_v.copysign(step)
        } else {
            drive_v
        }
    }

    /// One sample, read back before the next is computed (a closed loop): `drive_v`
    /// on x, `y_um` on y; `reference_um` is for telemetry.
    ///
    /// # Errors
    /// The hardware failed.
    #[inline]
    pub fn step(
        &mut self,
        drive_v: f64,
        reference_um: f64,
        y_um: f64,
    ) -> Result<Reading, ScannerError> {
        let drive_v = self.limit(self.drive_v, drive_v);
        let t0 = self.scanner.time_s();
        let sample = [DriveSample { drive_v, y_um }];
        let mut reading = [Reading::default()];
        self.scanner.transfer(&sample, &mut reading)?;
        self.after(&sample, std::slice::from_ref(&reference_um), &reading, t0);
        Ok(reading[0])
    }

    /// Writes `n` samples (at most [`Io::block_room`]) generated by `sample(i)` as
    /// `(drive_v, reference_um, y_um)`, open-loop, in one transfer, and returns their
    /// readings.
    ///
    /// # Errors
    /// The hardware failed.
    pub fn write(
        &mut self,
        n: usize,
        mut sample: impl FnMut(usize) -> (f64, f64, f64),
    ) -> Result<&[Reading], ScannerError> {
        let mut out = std::mem::take(&mut self.out);
        let mut refs = std::mem::take(&mut self.refs);
        let mut readings = std::mem::take(&mut self.readings);
        out.clear();
        refs.clear();
        let mut previous_v = self.drive_v;
        for i in 0..n {
            let (drive_v, reference_um, y_um) = sample(i);
            let drive_v = self.limit(previous_v, drive_v);
            previous_v = drive_v;
            out.push(DriveSample { drive_v, y_um });
            refs.push(reference_um);
        }
        readings.clear();
        readings.resize(n, Reading::default());
        let t0 = self.scanner.time_s();
        let result = self.scanner.transfer(&out, &mut readings);
        if result.is_ok() {
            self.after(&out, &refs, &readings, t0);
        }
        self.out = out;
        self.refs = refs;
        self.readings = readings;
        result.map(|()| &self.readings[..n])
    }

    /// Books a transferred block: the drive and position it left, its telemetry, the
    /// block and progress counts.
    #[inline]
    fn after(&mut self, out: &[DriveSample], refs: &[f64], readings: &[Reading], t0: f64) {
        let Some((last, reading)) = out.last().zip(readings.last()) else {
            return;
        };
        self.drive_v = last.drive_v;
        self.y_um = last.y_um;
        self.reading_um = reading.sensor_um.unwrap_or(f64::NAN);
        let dt = 1.0 / self.info.sample_rate_hz;
        for (i, ((d, r), reading)) in out.iter().zip(refs).zip(readings).enumerate() {
            self.telemetry_count += 1;
            if self.telemetry_count >= self.telemetry_every {
                self.telemetry_count = 0;
                let t = &mut self.telemetry;
                t.device_time_s.push(t0 + (i + 1) as f64 * dt);
                t.reference_um.push(*r);
                t.measured_um.push(reading.sensor_um.unwrap_or(f64::NAN));
                t.drive_v.push(d.drive_v);
            }
        }
        self.samples_done += out.len();
        self.block_left = self.block_left.saturating_sub(out.len());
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
}
