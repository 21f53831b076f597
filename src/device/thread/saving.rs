//! Saving: a frame held until the writer reports it durable (the scanner held and
//! paced meanwhile on the real-time clock), the check after the save, and the
//! prescans' records.

use std::time::{Duration, Instant};

use super::super::scanner::Reading;
use super::super::{ClockKind, PrescanRecord, Severity};
use super::motion::{CHECK_MOVE_UM, Pass, followed};
use super::{Device, Stop};
use crate::acquisition::{PendingFrame, SaveOutcome};

impl Device {
    /// Holds the scanner where it is until the writer reports frame `frame_id`
    /// durable (or failed), serving commands meanwhile: on the real-time clock it
    /// keeps sampling the held drive, paced in blocks (so the schedule, and its
    /// lateness, go on through the save); on the virtual clock no device time passes,
    /// as when idle, and commands are served every few milliseconds of wall time.
    /// While it waits, StartFrame and StartPrescan are refused naming the frame
    /// ([`DeviceError::Saving`](crate::device::DeviceError::Saving)), and CancelJob of this job answers with the job and
    /// does not stop the save; a shutdown waits for the save too.
    pub(in crate::device) fn hold_until_durable(
        &mut self,
        frame_id: &str,
        pending: &PendingFrame,
    ) -> (SaveOutcome, Option<Stop>) {
        self.saving.frame_id = Some(frame_id.to_owned());
        // What stopped the held drive on the real-time clock (a scanner error, a
        // shutdown): kept for the job's end, and from then on the save is waited for
        // as on the virtual clock, the scanner no longer driven (a failed backend is
        // not called again; a shutdown parks after the save).
        let mut stopped: Option<Stop> = None;
        // The lateness the save adds ([`Hold`]).
        let mut worst_s = 0.0_f64;
        // The writer's answer, once taken (it is sent once).
        let mut outcome = None;
        if self.config.clock == ClockKind::Realtime {
            // The held drive, one open-ended stream until the writer reports (the
            // hardware's output task runs on, as it does through a frame). A cancel
            // is not taken while saving; a shutdown or a backend error stops the
            // drive here (the save is waited for regardless), and the job ends with
            // it.
            let mut hold = Hold {
                pending,
                drive_v: self.io.drive_v,
                y_um: self.io.y_um,
                outcome: None,
                origin: None,
                worst_s: 0.0,
            };
            let held = self.open_loop_pass(usize::MAX, &mut hold);
            worst_s = hold.worst_s;
            outcome = hold.outcome.take();
            if let Err(stop) = held {
                if let Stop::Hardware(e) = &stop {
                    tracing::error!(frame = %frame_id, error = %e, "the scanner failed while the frame was being saved; the save goes on, the job fails");
                }
                stopped = Some(stop);
            }
        }
        // What is left of the save (all of it on the virtual clock), waited for with
        // the scanner not driven: commands served every few milliseconds.
        let outcome = loop {
            if let Some(outcome) = outcome.take().or_else(|| pending.try_outcome()) {
                break outcome;
            }
            self.publisher.shared.heartbeat.beat();
            if let Some(outcome) = pending.wait(Duration::from_millis(2)) {
                break outcome;
            }
            while let Ok(command) = self.inbox.commands.try_recv() {
                self.handle_busy(command);
            }
        };
        self.saving.frame_id = None;
        self.saving.last_max_lateness_s = worst_s;
        (outcome, stopped)
    }

    /// After a frame is saved (the drive held meanwhile), checks that the scanner
    /// still follows its drive: a ramp of [`CHECK_MOVE_UM`] towards the middle of the
    /// drive range, with the sensor on ([`followed`]). The frame is saved and stays
    /// good; a scanner that failed meanwhile (a stuck drive, a dead sensor) is an
    /// ERROR fault before the next job relies on it. A scanner already known degraded
    /// (a fault in force, e.g. a dead sensor under `use_last_good_fit`) is not
    /// judged again: its fault says so.
    pub(in crate::device) fn check_after_save(&mut self) {
        if self.health.fault.is_some() {
            return;
        }
        let from_v = self.io.drive_v;
        let step_v = CHECK_MOVE_UM / self.info.gain_um_per_v;
        let (min_v, max_v) = (self.info.drive_min_v, self.info.drive_max_v);
        let direction = if from_v < 0.5 * (min_v + max_v) {
            1.0
        } else {
            -1.0
        };
        let to_v = (from_v + direction * step_v).clamp(min_v, max_v);
        let before = self.held_reading();
        let moved = self.ramp_to(to_v, self.io.y_um);
        let after = self.held_reading();
        let result = match moved {
            Err(Stop::Hardware(e)) => Err(format!("the scanner failed: {e}")),
            _ => followed(
                "the check after the save",
                from_v,
                to_v,
                (to_v - from_v).abs() * self.info.gain_um_per_v,
                before,
                after,
            ),
        };
        if let Err(reason) = result {
            self.raise_fault(
                Severity::Error,
                format!("after the frame was saved: {reason}; the frame itself is complete"),
            );
        }
    }

    /// Saves `record` where GetPrescan finds it: in memory and, through the writer,
    /// in `data_dir/prescans/` (the oldest beyond `storage.prescans_kept` dropped).
    pub(in crate::device) fn remember_prescan(&mut self, record: PrescanRecord) {
        match serde_json::to_value(&record) {
            Ok(value) => {
                self.saving
                    .writer
                    .save_prescan(&record.id, value, self.config.prescans_kept)
            }
            Err(e) => {
                tracing::error!(error = %e, prescan_id = %record.id, "could not serialise the prescan")
            }
        }
        self.publisher.remember_prescan(record);
    }
}

/// The drive held while a frame is saved: its samples, the writer's answer (which
/// ends it, and is taken here once), and the lateness it adds: wall time running
/// ahead of the device time its delivered samples make, from the end of its first
/// block on (the scanner paces each block to its own sample clock, so at a block's
/// end the two agree; where the save begins, mid-block, the simulator may be up to a
/// block ahead, which is not lateness). The scanner's own worst figure since start stays in
/// `Io::max_lateness_s`.
struct Hold<'a> {
    pending: &'a PendingFrame,
    drive_v: f64,
    y_um: f64,
    outcome: Option<SaveOutcome>,
    origin: Option<(Instant, f64)>,
    worst_s: f64,
}

impl Pass for Hold<'_> {
    fn sample(&mut self, _: usize) -> (f64, f64, f64) {
        (self.drive_v, f64::NAN, self.y_um)
    }

    fn reading(&mut self, device: &mut Device, k: usize, _: &Reading) -> Result<(), Stop> {
        if (k + 1).is_multiple_of(device.io.block_samples()) {
            // Device time as the samples delivered tell it (a backend's sample clock
            // may count the blocks queued ahead too).
            let now_s = (k + 1) as f64 / device.info.sample_rate_hz;
            let (wall0, device0) = *self.origin.get_or_insert_with(|| (Instant::now(), now_s));
            let late_s = wall0.elapsed().as_secs_f64() - (now_s - device0);
            self.worst_s = self.worst_s.max(late_s);
        }
        Ok(())
    }

    fn ended(&mut self) -> bool {
        if self.outcome.is_none() {
            self.outcome = self.pending.try_outcome();
        }
        self.outcome.is_some()
    }
}
