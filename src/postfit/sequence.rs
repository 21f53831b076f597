//! The scheme's steps as sample-by-sample state machines, for a device loop to drive.
//!
//! Each sequence is told the sensor's reading at the start of a sample and answers
//! the drive for that sample, until it is done; the caller owns the scanner, the clock
//! and cancellation, and may stop between any two samples. So the same code serves a
//! simulation run as fast as the CPU allows and a hardware-timed device thread.
//!
//! - [`PrescanSequence`]: the high-gain PID tracks the triangle for `cycles` lines,
//!   its output recorded for averaging (step 1 of DESIGN §1).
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

    /// Samples done and samples in all.
    pub fn progress(&self) -> (usize, usize) {
        (self.k, self.recorder.total_samples())
    }

    /// The averaged controller output.
    ///
    /// # Errors
    /// [`PrescanError::Incomplete`] before the last sample, [`PrescanError::NotFinite`]
    /// for a non-finite reading that reached the drive.
    pub fn finish(&self) -> Result<AveragedCycle, PrescanError> {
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

/// One refinement iteration: the drive played open-loop, the sensor's error averaged.
#[derive(Debug, Clone)]
pub struct LearningSequence {
    /// The reference over one line, sample by sample, µm.
    reference: Vec<f64>,
    /// The drive being tried.
    drive: OpenLoopSequence,
    /// Where `reference − measured` is averaged.
    recorder: PrescanRecorder,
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
        let settings = PrescanSettings {
            cycles,
            discard_cycles: settle_cycles,
        };
        Ok(Self {
            reference: line.reference_line(),
            drive: OpenLoopSequence::new(fit, line, cycles),
            recorder: PrescanRecorder::new(line, settings)?,
        })
    }

    /// The drive for the next sample given the reading at its start, or `None` when done.
    #[inline]
    pub fn step(&mut self, measured_um: f64) -> Option<f64> {
        let phase = self.drive.phase;
        let v = self.drive.next_drive()?;
        self.recorder.push(self.reference[phase] - measured_um);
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
