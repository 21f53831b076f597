//! The scheme's steps as sample-by-sample state machines, for a device loop to drive.
//!
//! Each sequence is told the sensor's reading at the start of a sample and answers
//! the drive for that sample, until it is done; the caller owns the scanner, the clock
//! and cancellation, and may stop between any two samples. So the same code serves a
//! simulation run as fast as the CPU allows and a hardware-timed device thread.
//!
//! - [`PrescanSequence`]: the high-gain PID tracks the triangle for `cycles` lines,
//!   its output recorded for averaging (the scheme's first step).
//! - [`LearningSequence`]: a fitted drive played open-loop with the sensor on, the
//!   position error recorded for one refinement step.
//! - [`OpenLoopSequence`]: a fitted drive played open-loop (imaging, sensor off).

use super::fit::Fit;
use super::prescan::{AveragedCycle, PrescanError, PrescanRecorder, PrescanSettings};
use crate::control::{Pid, PidGains, ScanLine};

/// Step 1: the closed-loop prescan.
#[derive(Debug, Clone)]
pub struct PrescanSequence {
    /// The reference over one line, sample by sample, µm.
    reference: Vec<f64>,
    /// Index of the next sample within its line.
    phase: usize,
    /// The high-gain controller.
    pid: Pid,
    /// The drive computed during the previous sample, applied in this one, V.
    pending_v: f64,
    /// The first sample whose reading was not a number, if any.
    missing_reading: Option<usize>,
    /// Where its output is averaged.
    recorder: PrescanRecorder,
    /// Samples done.
    k: usize,
}

impl PrescanSequence {
    /// A prescan of `line` starting bumplessly from the drive `start_v` and the
    /// reading `start_um`, with drive limits `[min_v, max_v]`.
    ///
    /// # Errors
    /// [`PrescanError::NothingToAverage`] for settings that keep no cycle.
    pub fn new(
        line: &ScanLine,
        gains: PidGains,
        settings: PrescanSettings,
        (min_v, max_v): (f64, f64),
        start_v: f64,
        start_um: f64,
    ) -> Result<Self, PrescanError> {
        let mut pid = Pid::new(gains, 1.0 / line.sample_rate_hz(), min_v, max_v);
        pid.reset(start_v, start_um);
        Ok(Self {
            reference: line.reference_line(),
            phase: 0,
            pid,
            pending_v: start_v.clamp(min_v, max_v),
            missing_reading: None,
            recorder: PrescanRecorder::new(line, settings)?,
            k: 0,
        })
    }

    /// The drive for the next sample given the reading at its start, or `None` when
    /// the prescan is complete.
    ///
    /// Like a hardware-timed loop, the controller computes during a sample what the DAC
    /// outputs at the next tick: the drive returned now was computed from the previous
    /// reading, and this reading sets the drive of the next sample (aimed at the
    /// reference there). The drive recorded for phase `k` is the one applied at `k`.
    #[inline(always)]
    pub fn step(&mut self, measured_um: f64) -> Option<f64> {
        if self.recorder.is_complete() {
            return None;
        }
        if !measured_um.is_finite() && self.missing_reading.is_none() {
            self.missing_reading = Some(self.k);
        }
        let applied = self.pending_v;
        self.recorder.push(applied);
        self.k += 1;
        self.phase = if self.phase + 1 == self.reference.len() {
            0
        } else {
            self.phase + 1
        };
        self.pending_v = self.pid.update(self.reference[self.phase], measured_um);
        Some(applied)
    }

    /// For a loop that runs elsewhere (the hardware's, with the same gains and
    /// timing): records `applied_v`, the drive the loop applied at the next sample,
    /// given `measured_um`, the reading at that sample's start, as [`Self::step`]
    /// would have. Whether the prescan needs more samples.
    #[inline]
    pub fn observe(&mut self, applied_v: f64, measured_um: f64) -> bool {
        if self.recorder.is_complete() {
            return false;
        }
        if !measured_um.is_finite() && self.missing_reading.is_none() {
            self.missing_reading = Some(self.k);
        }
        self.recorder.push(applied_v);
        self.k += 1;
        !self.recorder.is_complete()
    }

    /// Samples done and samples in all.
    pub fn progress(&self) -> (usize, usize) {
        (self.k, self.recorder.total_samples())
    }

    /// The first sample whose reading was missing (not a number), if any: the
    /// controller held its drive there, and the prescan cannot be trusted.
    pub fn missing_reading(&self) -> Option<usize> {
        self.missing_reading
    }

    /// Samples recorded so far, and the whole lines among them (the dropped ones
    /// included).
    pub fn recorded(&self) -> (usize, usize) {
        self.recorder.recorded()
    }

    /// The average of the whole kept lines recorded so far, before any missing
    /// reading: what a prescan stopped early had made (`None`: no kept line).
    pub fn partial(&self) -> Option<AveragedCycle> {
        let (_, lines) = self.recorder.recorded();
        let before = self
            .missing_reading
            .map_or(usize::MAX, |k| k / self.reference.len());
        // A line whose reading went missing (the controller held) is not averaged.
        match self.recorder.partial() {
            Some(avg) if lines <= before => Some(avg),
            _ => None,
        }
    }

    /// The averaged controller output.
    ///
    /// # Errors
    /// [`PrescanError::Incomplete`] before the last sample, [`PrescanError::NotFinite`]
    /// when a reading was missing (the index of the first), since the controller then
    /// held its drive and the average is not of a tracking loop.
    pub fn finish(&self) -> Result<AveragedCycle, PrescanError> {
        if let Some(index) = self.missing_reading {
            return Err(PrescanError::NotFinite { index });
        }
        self.recorder.finish()
    }
}

/// A fitted drive over whole lines, as a table of one line's samples.
#[derive(Debug, Clone)]
pub struct OpenLoopSequence {
    /// One line of drive, forward then backward, V.
    table: Vec<f64>,
    /// Index of the next sample within the table.
    phase: usize,
    /// Samples done.
    k: usize,
    /// Samples to play.
    total: usize,
}

impl OpenLoopSequence {
    /// Plays `fit` over `cycles` lines of `line`.
    pub fn new(fit: &Fit, line: &ScanLine, cycles: usize) -> Self {
        Self::from_table(fit.drive_line(line), cycles)
    }

    /// Plays an explicit one-line drive table (V) `cycles` times.
    pub fn from_table(table: Vec<f64>, cycles: usize) -> Self {
        let total = cycles * table.len();
        Self {
            table,
            phase: 0,
            k: 0,
            total,
        }
    }

    /// The drive for the next sample, or `None` when done.
    #[inline]
    pub fn next_drive(&mut self) -> Option<f64> {
        if self.k >= self.total {
            return None;
        }
        let v = self.table[self.phase];
        self.k += 1;
        self.phase = if self.phase + 1 == self.table.len() {
            0
        } else {
            self.phase + 1
        };
        Some(v)
    }

    /// The drive at the very start of the table (where the line begins), V.
    pub fn first_drive(&self) -> f64 {
        self.table[0]
    }

    /// Samples done and samples in all.
    pub fn progress(&self) -> (usize, usize) {
        (self.k, self.total)
    }
}

/// The shortest ramp over which a learning pass enters its drive from the last
/// pass's ([`LearningSequence::entered_from`]), s: three periods of the simulated
/// tube's 2 kHz resonance.
pub const ENTRY_RAMP_S: f64 = 1.5e-3;

/// Periods of the scanner's resonance, where it is known, that the entry ramp lasts
/// at least. A raised-cosine ramp of length `T` leaves a resonance `f` ringing by
/// `|cos(πfT)| / |4f²T² − 1|` of what a step of the same size does: at most 1/35
/// from three periods on.
pub const ENTRY_RAMP_PERIODS: f64 = 3.0;

/// The samples of `line` over which a learning pass enters its drive from the last
/// one: [`ENTRY_RAMP_S`], or [`ENTRY_RAMP_PERIODS`] of a resonance of `resonance_hz`
/// when that is longer (0 or not a number: unknown), at most a quarter of a half line.
pub fn entry_ramp_samples(line: &ScanLine, resonance_hz: f64) -> usize {
    let periods_s = if resonance_hz.is_finite() && resonance_hz > 0.0 {
        ENTRY_RAMP_PERIODS / resonance_hz
    } else {
        0.0
    };
    ((ENTRY_RAMP_S.max(periods_s) * line.sample_rate_hz()).round() as usize)
        .min(line.half_samples() / 4)
}

/// One refinement iteration: the drive played open-loop, the sensor's error averaged.
#[derive(Debug, Clone)]
pub struct LearningSequence {
    /// The reference over one line, sample by sample, µm.
    reference: Vec<f64>,
    /// The drive being tried.
    drive: OpenLoopSequence,
    /// Where `reference − measured` is averaged.
    recorder: PrescanRecorder,
    /// What the first samples' drive still holds of the last pass's, against the
    /// drive being tried (applied − tried), V ([`Self::entered_from`]); empty when
    /// the pass starts on its own drive.
    entry: Vec<f64>,
    /// What the last pass's last sample held against the drive being tried there,
    /// V: where the first reading comes from (0 when not entered).
    entry_before_v: f64,
    /// The slope by which a held-back drive moves the reading, µm/V.
    entry_um_per_v: f64,
}

impl LearningSequence {
    /// Plays `fit` for `cycles` lines, the first `settle_cycles` left out of the error.
    ///
    /// # Errors
    /// [`PrescanError::NothingToAverage`] when every cycle would be left out.
    pub fn new(
        fit: &Fit,
        line: &ScanLine,
        cycles: usize,
        settle_cycles: usize,
    ) -> Result<Self, PrescanError> {
        Self::from_table(fit.drive_line(line), line, cycles, settle_cycles)
    }

    /// Plays a one-line drive table of `line` (V, forward then backward) for
    /// `cycles` lines, the first `settle_cycles` left out of the error.
    ///
    /// # Errors
    /// [`PrescanError::NothingToAverage`] when every cycle would be left out.
    pub fn from_table(
        table: Vec<f64>,
        line: &ScanLine,
        cycles: usize,
        settle_cycles: usize,
    ) -> Result<Self, PrescanError> {
        let settings = PrescanSettings {
            cycles,
            discard_cycles: settle_cycles,
        };
        Ok(Self {
            reference: line.reference_line(),
            drive: OpenLoopSequence::from_table(table, cycles),
            recorder: PrescanRecorder::new(line, settings)?,
            entry: Vec::new(),
            entry_before_v: 0.0,
            entry_um_per_v: 0.0,
        })
    }

    /// The pass enters its drive from `previous` (the one-line table the last pass
    /// played, which left the scanner at the line's start) over `ramp_samples`, by a
    /// raised cosine, instead of stepping to it: a pass measured with no settling line
    /// started where the last one ended, and the step between two drives (after the
    /// first learning step at 1 µm, 6 V: the unrefined fit is hundreds of nanometres
    /// off) rang the scanner's resonance at the start of the trace, by up to the
    /// step's size. The pass's error then held the ringing, smoothed into the learned
    /// correction where no later pass could see it (the error is judged smoothed too),
    /// and the image rang with it: 11 nm RMS of a 1 µm trace at 20 lines/s, most of it
    /// in the first 3 ms (BENCHMARKS.md). Within the ramp the reading is taken as
    /// what the drive being tried would have read: the part of the last drive still
    /// held, times `sensitivity_um_per_v` (the fit's average slope), is added back to
    /// the error, and so for the first reading, which the last pass's last sample
    /// left. That is exact on a scanner that answers its drive at once by that
    /// slope, and on a real one leaves part of the ramp's held-back drive in the
    /// first samples' error, as a step left all of it. A `previous` table of another
    /// length than the line's enters nothing.
    #[must_use]
    pub fn entered_from(
        mut self,
        previous: &[f64],
        ramp_samples: usize,
        sensitivity_um_per_v: f64,
    ) -> Self {
        let table = &self.drive.table;
        if previous.len() != table.len() || ramp_samples == 0 {
            return self;
        }
        let n = ramp_samples.min(table.len());
        self.entry_before_v = previous[table.len() - 1] - table[table.len() - 1];
        self.entry = (0..n)
            .map(|k| {
                let taken = 0.5 - 0.5 * (std::f64::consts::PI * k as f64 / n as f64).cos();
                (1.0 - taken) * (previous[k] - table[k])
            })
            .collect();
        self.entry_um_per_v = if sensitivity_um_per_v.is_finite() {
            sensitivity_um_per_v
        } else {
            0.0
        };
        self
    }

    /// The one-line drive table being tried (forward then backward), V: what the
    /// next pass enters from.
    pub fn into_table(self) -> Vec<f64> {
        self.drive.table
    }

    /// The drive of the pass's `k`-th sample, V: the table's, or within the entry
    /// ramp what it still holds of the last pass's drive.
    #[inline]
    pub fn drive_at(&self, k: usize) -> f64 {
        let table = &self.drive.table;
        table[k % table.len()] + self.entry.get(k).copied().unwrap_or(0.0)
    }

    /// The error measured against where the scanner was when the reading was taken:
    /// the reading given to [`Self::step`] is the one at the sample's start (the
    /// position after the sample before), taken through a sensor that lags the
    /// position by `sensor_lag_s` (a first-order sensor of bandwidth `f` lags a ramp
    /// by `1/(2πf)`). Without it the drive learned puts the scanner ahead of the
    /// reference by the scan's speed times one sample and the lag, forward on the
    /// trace and back on the retrace: at 18 µm and 40 lines/s on the simulator's 20
    /// kHz sensor at 100 kHz, 26 nm each way.
    #[must_use]
    pub fn measured_as_sensed(mut self, line: &ScanLine, sensor_lag_s: f64) -> Self {
        self.reference =
            line.lagged_reference_line(1.0 / line.sample_rate_hz() + sensor_lag_s.max(0.0));
        self
    }

    /// What the readings are measured against over one line, µm: the reference,
    /// or as the sensor sees it ([`Self::measured_as_sensed`]).
    pub fn reference(&self) -> &[f64] {
        &self.reference
    }

    /// The drive for the next sample given the reading at its start, or `None` when done.
    #[inline]
    pub fn step(&mut self, measured_um: f64) -> Option<f64> {
        let (k, phase) = (self.drive.k, self.drive.phase);
        let v = self.drive.next_drive()? + self.entry.get(k).copied().unwrap_or(0.0);
        // The reading at this sample's start is where the sample before put the
        // scanner: within the entry ramp (and at the first, which the last pass
        // drove), off by what its drive still held back.
        let held_v = match k.checked_sub(1) {
            None => self.entry_before_v,
            Some(j) => self.entry.get(j).copied().unwrap_or(0.0),
        };
        self.recorder
            .push(self.reference[phase] - measured_um + self.entry_um_per_v * held_v);
        Some(v)
    }

    /// Samples done and samples in all.
    pub fn progress(&self) -> (usize, usize) {
        self.drive.progress()
    }

    /// The averaged position error `reference − measured`, µm.
    ///
    /// # Errors
    /// As [`PrescanRecorder::finish`].
    pub fn finish(&self) -> Result<AveragedCycle, PrescanError> {
        self.recorder.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::physics::{ScannerModel, ScannerParams};
    use crate::postfit::fit::Polynomial;

    fn line() -> ScanLine {
        ScanLine::new(100_000.0, 50.0, 14.1, 18.0).unwrap() // 2000 samples
    }

    /// The oracle: a linear, instantaneous scanner `x = 0.1 µm/V · v − 1 µm` read
    /// through the simulator's first-order 20 kHz sensor (noise-free), which lags a
    /// ramp by exactly `1/(2π · 20 kHz)` = 7.96 µs, the reading given to each step
    /// being the position after the sample before. Learned with the lag named, the
    /// scanner itself sits on the reference; learned as read, it runs ahead of it by
    /// the scan's speed times one sample and the lag (25.9 nm at 18 µm and 40
    /// lines/s), forward on the trace and back on the retrace.
    #[test]
    fn a_drive_learned_through_a_lagging_sensor_puts_the_scanner_on_the_reference() {
        use crate::physics::sensor::{Sensor, SensorParams};
        let line = ScanLine::new(100_000.0, 40.0, 14.1, 18.0).unwrap(); // 2500 samples
        let params = SensorParams {
            bandwidth_hz: 20_000.0,
            noise_um: 0.0,
            resolution_um: 0.0,
        };
        let lag_s = 1.0 / (2.0 * std::f64::consts::PI * 20_000.0);
        let speed_um_per_s = 2.0 * 18.0 * 40.0;
        let ahead_um = speed_um_per_s * (1e-5 + lag_s);
        let n = line.samples();
        let half = line.half_samples();
        let reference = line.reference_line();
        // The mean of `x − reference` over the inner 80 % of each half, after four
        // learning steps (gain 1, the scanner's own sensitivity) and a last pass.
        let learned = |sensed: Option<f64>| -> (f64, f64) {
            let mut table: Vec<f64> = reference.iter().map(|r| (r + 1.0) / 0.1).collect();
            let mut sensor = Sensor::new(&params, 1e-5, 1).unwrap();
            let mut x = 0.1 * table[n - 1] - 1.0;
            sensor.settle_at(x);
            let mut reading = x;
            let mut truth = Vec::new();
            for _ in 0..5 {
                let mut seq = LearningSequence::from_table(table.clone(), &line, 2, 1).unwrap();
                if let Some(lag_s) = sensed {
                    seq = seq.measured_as_sensed(&line, lag_s);
                }
                truth.clear();
                while let Some(v) = seq.step(reading) {
                    let to = 0.1 * v - 1.0;
                    reading = sensor.read(x, to);
                    x = to;
                    truth.push(x);
                }
                let error = seq.finish().unwrap();
                for (t, e) in table
                    .iter_mut()
                    .zip(error.forward.iter().chain(&error.backward))
                {
                    *t += e / 0.1;
                }
            }
            // The last pass's measured (second) line.
            let last = &truth[n..];
            let inner = |from: usize| {
                let (a, b) = (from + half / 10, from + half - half / 10);
                (a..b).map(|k| last[k] - reference[k]).sum::<f64>() / (b - a) as f64
            };
            (inner(0), inner(half))
        };
        let (trace, retrace) = learned(None);
        assert!(
            (trace / ahead_um - 1.0).abs() < 0.1 && (retrace / ahead_um + 1.0).abs() < 0.1,
            "as read: {:.2} / {:.2} nm, expected ±{:.2}",
            1e3 * trace,
            1e3 * retrace,
            1e3 * ahead_um
        );
        let (trace, retrace) = learned(Some(lag_s));
        assert!(
            trace.abs() < 0.05 * ahead_um && retrace.abs() < 0.05 * ahead_um,
            "as sensed: {:.2} / {:.2} nm, against {:.2}",
            1e3 * trace,
            1e3 * retrace,
            1e3 * ahead_um
        );
    }

    /// The shipped loop: PrescanSequence (one-sample computation delay) on the full
    /// scanner model with its 20 kHz sensor, noise-free: it must track and stay stable.
    #[test]
    fn the_prescan_loop_tracks_the_triangle_on_the_scanner_model() {
        let mut params = ScannerParams::default();
        params.sensor.noise_um = 0.0;
        params.plant.amplifier_noise_v = 0.0;
        params.drift.enabled = false;
        let mut model = ScannerModel::new(&params, 1).unwrap();
        let line = ScanLine::new(100_000.0, 10.0, 14.1, 18.0).unwrap();
        let settings = PrescanSettings {
            cycles: 6,
            discard_cycles: 1,
        };
        let mut seq = PrescanSequence::new(
            &line,
            PidGains::HIGH,
            settings,
            (0.0, 150.0),
            0.0,
            model.true_um(),
        )
        .unwrap();
        let mut reading = model.true_um();
        let mut errors = Vec::new();
        let mut k = 0;
        while let Some(v) = seq.step(reading) {
            if k >= 4 * line.samples() {
                errors.push((line.reference(k) - model.true_um()).abs());
            }
            reading = model.step(v).sensor_um.unwrap();
            k += 1;
        }
        // In the last two lines, the loop follows the 360 µm/s triangle: a stable loop
        // stays within tens of nm of it, an unstable one runs to the limits.
        let rms = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
        assert!(rms < 0.1, "RMS tracking error {rms} µm");
        assert!(seq.finish().is_ok());
    }

    #[test]
    fn the_drive_recorded_at_phase_k_is_the_drive_applied_at_k() {
        // A loop whose drive we can predict: Kp only, no I, no D, on a reading that is
        // the sample index. The drive applied at k was computed from reading k − 1.
        let gains = PidGains {
            kp_v_per_um: 1.0,
            ki_v_per_um_s: 0.0,
            kd_v_s_per_um: 0.0,
            derivative_filter_s: 1e-5,
        };
        let line = line();
        let settings = PrescanSettings {
            cycles: 2,
            discard_cycles: 1,
        };
        let mut seq = PrescanSequence::new(&line, gains, settings, (-1e6, 1e6), 7.0, 0.0).unwrap();
        let mut applied = Vec::new();
        let mut k = 0usize;
        while let Some(v) = seq.step(k as f64) {
            applied.push(v);
            k += 1;
        }
        assert_eq!(applied[0], 7.0, "the first sample plays the start drive");
        for (k, &v) in applied.iter().enumerate().skip(1) {
            // Bumpless start: the integral holds the start drive (7 V, Ki = 0), plus
            // e = ref(k) − reading(k − 1), aimed at the sample it is applied in.
            let want = 7.0 + line.reference(k) - (k - 1) as f64;
            assert!((v - want).abs() < 1e-12, "k = {k}: {v} vs {want}");
        }
        let avg = seq.finish().unwrap();
        let n = line.samples();
        assert!(
            (avg.forward[3] - applied[n + 3]).abs() < 1e-12,
            "the average keeps the second line"
        );
    }

    #[test]
    fn a_missing_reading_fails_the_prescan_at_its_index() {
        let line = line();
        let settings = PrescanSettings {
            cycles: 2,
            discard_cycles: 1,
        };
        let mut seq =
            PrescanSequence::new(&line, PidGains::HIGH, settings, (0.0, 150.0), 10.0, 1.0).unwrap();
        let mut k = 0usize;
        while let Some(v) = seq.step(if k == 1234 { f64::NAN } else { 1.0 }) {
            assert!(v.is_finite(), "a missing reading never reaches the drive");
            k += 1;
        }
        assert_eq!(seq.finish(), Err(PrescanError::NotFinite { index: 1234 }));
    }

    /// The entry ramp's length: 1.5 ms, or three periods of a slower resonance, at
    /// most a quarter of a half line.
    #[test]
    fn the_entry_ramp_lasts_three_resonance_periods_and_at_least_1_5_ms() {
        let line = ScanLine::new(100_000.0, 4.0, 14.1, 1.0).unwrap(); // half 12 500
        assert_eq!(entry_ramp_samples(&line, 2000.0), 150);
        assert_eq!(entry_ramp_samples(&line, 0.0), 150);
        assert_eq!(entry_ramp_samples(&line, f64::NAN), 150);
        assert_eq!(entry_ramp_samples(&line, 500.0), 600);
        let fast = ScanLine::new(100_000.0, 200.0, 14.1, 1.0).unwrap(); // half 250
        assert_eq!(entry_ramp_samples(&fast, 2000.0), 62);
    }

    /// The oracle: a scanner that answers its drive at once, `x = s·v + c`, the
    /// reading at a sample's start being the position the sample before left. A pass
    /// entered from another drive plays the raised-cosine blend over the ramp and
    /// the new drive after it, and records at every phase, the first included (read
    /// where the last pass's drive left the scanner), exactly the error the new
    /// drive itself makes there; over two lines too, the second not entered.
    #[test]
    fn a_pass_entered_from_another_drive_records_the_new_drives_error() {
        let line = ScanLine::new(100_000.0, 20.0, 14.1, 1.0).unwrap(); // 5000 samples
        let (s, c) = (0.1, -1.0);
        let n = line.samples();
        let reference = line.reference_line();
        let old: Vec<f64> = reference.iter().map(|r| (r - c) / s).collect();
        // The new drive: 5 V up (0.5 µm), and a bump after the turnaround.
        let new: Vec<f64> = old
            .iter()
            .enumerate()
            .map(|(k, v)| v + 5.0 + 0.3 * (-(k as f64) / 200.0).exp())
            .collect();
        let own = |j: usize| reference[j] - s * new[(j + n - 1) % n] - c;
        let ramp = 150;
        for cycles in [1, 2] {
            let mut seq = LearningSequence::from_table(new.clone(), &line, cycles, 0)
                .unwrap()
                .entered_from(&old, ramp, s);
            let mut x = s * old[n - 1] + c;
            let mut k = 0usize;
            while let Some(v) = seq.step(x) {
                assert_eq!(v, seq.drive_at(k));
                let taken = 0.5 - 0.5 * (std::f64::consts::PI * k as f64 / ramp as f64).cos();
                let want = if k < ramp {
                    old[k] + taken * (new[k] - old[k])
                } else {
                    new[k % n]
                };
                assert!((v - want).abs() < 1e-12, "sample {k}: {v} against {want}");
                x = s * v + c;
                k += 1;
            }
            assert_eq!(k, cycles * n);
            let e = seq.finish().unwrap();
            let e: Vec<f64> = e.forward.iter().chain(&e.backward).copied().collect();
            for (j, e) in e.iter().enumerate() {
                assert!(
                    (e - own(j)).abs() < 1e-9,
                    "{cycles} lines, phase {j}: {e} against {}",
                    own(j)
                );
            }
        }
        // A table of another length enters nothing: the pass steps to its drive.
        let seq = LearningSequence::from_table(new.clone(), &line, 1, 0)
            .unwrap()
            .entered_from(&old[1..], ramp, s);
        assert_eq!(seq.drive_at(0), new[0]);
    }

    /// The oracle: a linear scanner with the simulator's 2 kHz resonance (Q = 10),
    /// integrated exactly ([`SecondOrder`]). A drive that moves the line by 0.5 µm,
    /// stepped to at the line's start, rings the resonance by about that much; entered
    /// over the 1.5 ms raised cosine, it rings by at most the ramp's analytic share
    /// of it, `|cos(πfT)| / |4f²T² − 1|` = 1/35 at fT = 3 (with the damping's
    /// `e^{ζωT/2}`, the ramp's centre being half a ramp later than the step).
    #[test]
    fn entering_a_drive_over_the_ramp_leaves_the_resonance_all_but_still() {
        use crate::physics::linear::{SecondOrder, SecondOrderState};
        let fs = 100_000.0;
        let (f, zeta) = (2000.0, 0.05);
        let line = ScanLine::new(fs, 20.0, 14.1, 1.0).unwrap(); // 5000 samples
        let s = 0.1;
        let n = line.samples();
        let old: Vec<f64> = line.reference_line().iter().map(|r| r / s).collect();
        let new: Vec<f64> = old.iter().map(|v| v + 5.0).collect();
        let plant = SecondOrder::new(f, zeta, 1.0 / fs);
        // The old drive, played into its periodic state.
        let mut state = SecondOrderState {
            x: s * old[0],
            v: 0.0,
        };
        let mut periodic = vec![0.0; n];
        for line_index in 0..10 {
            for (k, v) in old.iter().enumerate() {
                plant.step(&mut state, s * v, s * v);
                if line_index == 9 {
                    periodic[k] = state.x;
                }
            }
        }
        let ramp = entry_ramp_samples(&line, f);
        // The largest departure from the new drive's periodic response (the old one
        // 0.5 µm up) over the rest of the half line after the ramp, µm.
        let ringing = |entered: bool| -> f64 {
            let mut seq = LearningSequence::from_table(new.clone(), &line, 1, 0).unwrap();
            if entered {
                seq = seq.entered_from(&old, ramp, s);
            }
            let mut st = state;
            let mut worst = 0.0f64;
            let mut k = 0usize;
            while let Some(v) = seq.step(st.x) {
                plant.step(&mut st, s * v, s * v);
                if (ramp..line.half_samples()).contains(&k) {
                    worst = worst.max((st.x - periodic[k] - 0.5).abs());
                }
                k += 1;
            }
            worst
        };
        let (stepped, entered) = (ringing(false), ringing(true));
        let ft = f * ramp as f64 / fs;
        let share = (std::f64::consts::PI * ft).cos().abs() / (4.0 * ft * ft - 1.0).abs();
        let damping_gain = (zeta * 2.0 * std::f64::consts::PI * f * ramp as f64 / fs / 2.0).exp();
        assert!(stepped > 0.1, "the step rings: {stepped} µm");
        assert!(
            entered <= 1.2 * share * damping_gain * stepped,
            "entered {entered} µm against {stepped} µm stepped (share {share:.4})"
        );
    }

    #[test]
    fn learning_pairs_the_reference_at_k_with_the_reading_at_k() {
        let line = line();
        let fit = Fit {
            forward: Polynomial {
                coefficients: vec![50.0, 40.0],
            },
            backward: Polynomial {
                coefficients: vec![50.0, -40.0],
            },
            continuous: false,
        };
        let mut seq = LearningSequence::new(&fit, &line, 2, 1).unwrap();
        let mut k = 0usize;
        // Read exactly the reference plus 0.25 µm: the error must be −0.25 everywhere.
        while let Some(v) = seq.step(line.reference(k) + 0.25) {
            let (half, j) = line.locate(k);
            assert!((v - fit.half(half).eval(line.phase(j))).abs() < 1e-12);
            k += 1;
        }
        let e = seq.finish().unwrap();
        assert!(
            e.forward
                .iter()
                .chain(&e.backward)
                .all(|x| (x + 0.25).abs() < 1e-12)
        );
    }
}
