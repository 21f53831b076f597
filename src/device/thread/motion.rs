//! Motion: streams of blocks through [`Io`](super::super::io::Io) (open loop, a
//! closed loop on the host or on the backend), the pass that feeds a stream and sees
//! its readings, what happens between blocks, ramps, and the park with its retries and
//! its check that the scanner followed.

use std::time::Instant;

use super::super::EventKind;
use super::super::scanner::{Reading, ScannerError, StreamMode};
use super::{Device, Stop};

/// Speed of every y move that is not a line step, µm/s.
pub const Y_SLEW_UM_PER_S: f64 = 100.0;

/// How many failed blocks a park tolerates before it gives up (a lost device stops it
/// at once).
const PARK_FAILURES: usize = 3;

/// What a streamed pass writes and what it does with the readings.
pub(in crate::device) trait Pass {
    /// Sample `k` of the pass: `(drive_v, reference_um, y_um)` (the drive is not read
    /// in a tracking stream). Called in order, up to the backend's queue ahead of the
    /// readings.
    fn sample(&mut self, k: usize) -> (f64, f64, f64);
    /// Where the block that holds sample `k` should end, if the pass has a say (a
    /// line's end): the first sample of the next block. A block is cut there only
    /// when what comes before is at least the backend's least block.
    fn block_end(&self, k: usize) -> usize {
        let _ = k;
        usize::MAX
    }
    /// The reading of sample `k`, in order; an error stops the pass.
    ///
    /// # Errors
    /// Whatever the pass finds wrong in it.
    fn reading(&mut self, device: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop>;
    /// Whether the pass ends here, before its `n` samples (an open-ended pass: the
    /// hold while a frame is saved). Asked before each block is submitted; once it
    /// says so, nothing more is submitted, the blocks queued are collected, and the
    /// stream ends.
    fn ended(&mut self) -> bool {
        false
    }
}

/// A pass of two closures: the samples, and what sees each reading.
pub(in crate::device) struct Closures<S, E>(pub S, pub E);

impl<S, E> Pass for Closures<S, E>
where
    S: FnMut(usize) -> (f64, f64, f64),
    E: FnMut(usize, &Reading),
{
    #[inline]
    fn sample(&mut self, k: usize) -> (f64, f64, f64) {
        (self.0)(k)
    }

    #[inline]
    fn reading(&mut self, _: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop> {
        (self.1)(k, reading);
        Ok(())
    }
}

/// A pass whose every reading must be a number (a closed loop's).
struct Sighted<'a, P> {
    /// The pass.
    pass: &'a mut P,
    /// What the fault names.
    during: &'a str,
}

impl<P: Pass> Pass for Sighted<'_, P> {
    #[inline]
    fn sample(&mut self, k: usize) -> (f64, f64, f64) {
        self.pass.sample(k)
    }

    fn block_end(&self, k: usize) -> usize {
        self.pass.block_end(k)
    }

    fn ended(&mut self) -> bool {
        self.pass.ended()
    }

    #[inline]
    fn reading(&mut self, device: &mut Device, k: usize, reading: &Reading) -> Result<(), Stop> {
        if !reading.sensor_um.is_some_and(f64::is_finite) {
            return Err(Stop::Fault(dropout(self.during)));
        }
        self.pass.reading(device, k, reading)
    }
}

/// What a fault for a missing reading says.
pub(in crate::device) fn dropout(during: &str) -> String {
    format!("the displacement sensor gave no reading {during} (dropout); check the sensor")
}

impl Device {
    /// Switches the sensor for a job.
    pub(in crate::device) fn sensor(&mut self, on: bool) -> Result<(), Stop> {
        self.io.set_sensor(on).map_err(Stop::Hardware)
    }

    /// One closed-loop sample: `drive_v` on x, `y_um` on y; `reference_um` is for
    /// telemetry. At the end of a block: commands, progress, cancellation.
    #[inline]
    pub(in crate::device) fn sample(
        &mut self,
        drive_v: f64,
        reference_um: f64,
        y_um: f64,
    ) -> Result<Reading, Stop> {
        let reading = self
            .io
            .step(drive_v, reference_um, y_um)
            .map_err(Stop::Hardware)?;
        if self.io.block_due() {
            self.end_block()?;
        }
        Ok(reading)
    }

    /// `n` open-loop samples from `sample(k)` = `(drive_v, reference_um, y_um)`,
    /// streamed a block at a time; `each(k, reading)` sees every reading in order.
    pub(in crate::device) fn open_loop(
        &mut self,
        n: usize,
        sample: impl FnMut(usize) -> (f64, f64, f64),
        each: impl FnMut(usize, &Reading),
    ) -> Result<(), Stop> {
        self.stream(n, StreamMode::OpenLoop, &mut Closures(sample, each))
    }

    /// An open-loop stream of `n` samples of `pass`.
    pub(in crate::device) fn open_loop_pass(
        &mut self,
        n: usize,
        pass: &mut impl Pass,
    ) -> Result<(), Stop> {
        self.stream(n, StreamMode::OpenLoop, pass)
    }

    /// One stream of `n` samples in `mode` (open loop, or the backend's loop
    /// tracking each sample's reference): blocks of the device's length submitted up
    /// to the backend's queue ahead, each collected block's readings handed to
    /// `pass` in order, and between blocks commands, progress and cancellation. The
    /// stream is stopped at the end (the drive holds), and at once on any error (what
    /// was queued is dropped).
    pub(in crate::device) fn stream(
        &mut self,
        n: usize,
        mode: StreamMode,
        pass: &mut impl Pass,
    ) -> Result<(), Stop> {
        let result = self.stream_inner(n, mode, pass);
        let stopped = self.io.stop_stream().map_err(Stop::Hardware);
        result.and(stopped)
    }

    fn stream_inner(
        &mut self,
        n: usize,
        mode: StreamMode,
        pass: &mut impl Pass,
    ) -> Result<(), Stop> {
        // A pass that ends before its first sample starts nothing.
        if n == 0 || pass.ended() {
            return Ok(());
        }
        self.io.start_stream(mode).map_err(Stop::Hardware)?;
        let (depth, block) = (self.io.queue_blocks(), self.io.block_samples());
        let (mut submitted, mut delivered) = (0usize, 0usize);
        let mut readings = Vec::with_capacity(block);
        let mut ended = false;
        loop {
            while submitted < n && self.io.in_flight() < depth && !ended {
                if pass.ended() {
                    ended = true;
                    break;
                }
                let mut m = block.min(n - submitted);
                let to_end = pass.block_end(submitted).saturating_sub(submitted);
                if to_end > 0 && to_end < m && to_end >= self.info.min_block_samples {
                    m = to_end;
                }
                let from = submitted;
                self.io
                    .submit(m, |i| pass.sample(from + i))
                    .map_err(Stop::Hardware)?;
                submitted += m;
            }
            if self.io.in_flight() == 0 {
                return Ok(());
            }
            let (_, got) = self.io.collect().map_err(Stop::Hardware)?;
            readings.clear();
            readings.extend_from_slice(got);
            for r in &readings {
                pass.reading(self, delivered, r)?;
                delivered += 1;
            }
            self.end_block()?;
        }
    }

    /// A closed-loop pass of `n` samples: `pass.sample(k)` gives each sample's
    /// reference and y (its drive is not read), and the loop runs where the backend
    /// lets it: on the host one sample at a time with `pid` (which goes on from where
    /// it is), or on the backend's side with `pid`'s `gains`, started bumplessly from
    /// the drive held and the last reading. A reading that is not a number faults
    /// naming `during`: a closed loop must not run blind.
    pub(in crate::device) fn closed_pass(
        &mut self,
        n: usize,
        pid: &mut postfit_core::control::Pid,
        gains: postfit_core::control::PidGains,
        during: &str,
        pass: &mut impl Pass,
    ) -> Result<(), Stop> {
        if self.info.closed_loop {
            for k in 0..n {
                let (_, reference_um, y_um) = pass.sample(k);
                let measured = self.reading(during)?;
                let v = pid.update(reference_um, measured);
                let reading = self.sample(v, reference_um, y_um)?;
                pass.reading(self, k, &reading)?;
            }
            return Ok(());
        }
        let start_um = self.reading(during)?;
        let mode = self.tracking_mode(gains, start_um, 0)?;
        self.stream(n, mode, &mut Sighted { pass, during })
    }

    /// The backend's loop for a tracking stream from the drive held and `start_um`.
    ///
    /// # Errors
    /// The backend offers no loop (nor does the host).
    pub(in crate::device) fn tracking_mode(
        &self,
        gains: postfit_core::control::PidGains,
        start_um: f64,
        delay_samples: usize,
    ) -> Result<StreamMode, Stop> {
        if !self.info.tracking {
            return Err(Stop::Failed(format!(
                "the {} backend can neither turn a sample around nor run a loop itself: it cannot close a loop; set a fit (SetFit) and the refit policy to never",
                self.info.kind
            )));
        }
        Ok(StreamMode::Track(crate::device::scanner::TrackingLoop {
            gains,
            drive_min_v: self.info.drive_min_v,
            drive_max_v: self.info.drive_max_v,
            max_step_v: self.io.max_step_v(),
            start_v: self.io.drive_v,
            start_um,
            delay_samples,
        }))
    }

    /// One sample at the drive held, for the sensor's first reading after it was
    /// switched on (a host loop sample, or the least block the backend takes).
    pub(in crate::device) fn first_reading(&mut self) -> Result<(), Stop> {
        let (drive_v, y_um) = (self.io.drive_v, self.io.y_um);
        if self.info.closed_loop {
            self.sample(drive_v, f64::NAN, y_um).map(|_| ())
        } else {
            self.open_loop(1, |_| (drive_v, f64::NAN, y_um), |_, _| {})
        }
    }

    /// Between blocks: telemetry, commands, progress, shutdown and cancellation.
    pub(in crate::device) fn end_block(&mut self) -> Result<(), Stop> {
        self.publisher.shared.heartbeat.beat();
        self.io.next_block();
        self.inbox.idle_mark = Instant::now();
        self.flush_telemetry();
        while let Ok(command) = self.inbox.commands.try_recv() {
            self.handle_busy(command);
        }
        let (done, total) = (self.io.samples_done, self.run.progress_total);
        if total > 0 {
            let fraction = (done as f64 / total as f64).min(1.0);
            if fraction - self.run.progress_published >= 0.01 {
                self.run.progress_published = fraction;
                if let Some(job) = &mut self.run.job {
                    job.progress = fraction;
                }
                self.remember_job();
                self.publish(EventKind::JobProgress, None);
            }
        }
        if self.inbox.shutdown.is_cancelled() {
            return Err(Stop::Shutdown);
        }
        if self.run.cancel {
            return Err(Stop::Cancelled);
        }
        Ok(())
    }

    /// Sends the telemetry collected since the last batch, if any.
    pub(super) fn flush_telemetry(&mut self) {
        if let Some(batch) = self.io.take_telemetry() {
            self.publisher.telemetry(batch);
        }
    }

    /// Ramps the x drive to `target_v` at the park slew rate and y to `target_y_um` at
    /// [`Y_SLEW_UM_PER_S`], together, sensor as it is, open-loop. Cancellation and
    /// shutdown stop it; a backend error stops it.
    pub(in crate::device) fn ramp_to(
        &mut self,
        target_v: f64,
        target_y_um: f64,
    ) -> Result<(), Stop> {
        let (x0, y0, steps) = self.ramp_plan(target_v, target_y_um);
        self.open_loop(
            steps,
            |k| {
                let f = (k + 1) as f64 / steps as f64;
                (
                    x0 + (target_v - x0) * f,
                    f64::NAN,
                    y0 + (target_y_um - y0) * f,
                )
            },
            |_, _| {},
        )
    }

    /// Where a ramp starts and how many samples it takes.
    fn ramp_plan(&self, target_v: f64, target_y_um: f64) -> (f64, f64, usize) {
        let dt = 1.0 / self.info.sample_rate_hz;
        let (x0, y0) = (self.io.drive_v, self.io.y_um);
        let x_steps = (target_v - x0).abs() / (self.config.park_slew_v_per_s * dt);
        let y_steps = (target_y_um - y0).abs() / (Y_SLEW_UM_PER_S * dt);
        (x0, y0, x_steps.max(y_steps).ceil() as usize)
    }

    /// Parks: ramps to the rest drive and y = 0 at the park slew rate. Neither
    /// cancellation nor shutdown stops it; a failed block is retried from where the
    /// drive is, up to [`PARK_FAILURES`] times; a lost device ends it at once.
    ///
    /// # Errors
    /// The backend error that ended the park early.
    pub(in crate::device) fn park(&mut self) -> Result<(), ScannerError> {
        let (target_v, target_y_um) = (self.config.rest_v, 0.0);
        let mut failures = 0;
        loop {
            let (x0, y0, steps) = self.ramp_plan(target_v, target_y_um);
            let result = self.open_loop(
                steps,
                |k| {
                    let f = (k + 1) as f64 / steps as f64;
                    (
                        x0 + (target_v - x0) * f,
                        f64::NAN,
                        y0 + (target_y_um - y0) * f,
                    )
                },
                |_, _| {},
            );
            match result {
                Ok(()) => return Ok(()),
                // Commands were served between blocks; the park goes on.
                Err(Stop::Cancelled | Stop::Shutdown | Stop::Failed(_) | Stop::Fault(_)) => {}
                Err(Stop::Hardware(e)) => {
                    failures += 1;
                    tracing::error!(error = %e, failures, "a block of the park failed");
                    if matches!(e, ScannerError::DeviceLost(_)) || failures >= PARK_FAILURES {
                        return Err(e);
                    }
                }
            }
        }
    }

    /// Parks ([`Device::park`]) with the sensor on, and checks the scanner followed
    /// ([`followed`]). The reason the scanner may not be at rest, if it failed.
    pub(in crate::device) fn verified_park(&mut self) -> Result<(), String> {
        let from_v = self.io.drive_v;
        let before = self.held_reading();
        let parked = self.park();
        let after = self.held_reading();
        if let Err(e) = parked {
            return Err(format!(
                "could not park: {e}; the drive is left at {:.2} V",
                self.io.drive_v
            ));
        }
        let expected_um = (self.config.rest_v - from_v).abs() * self.info.gain_um_per_v;
        followed(
            "the park",
            from_v,
            self.config.rest_v,
            expected_um,
            before,
            after,
        )
        .map_err(|e| format!("{e}; the scanner may not be at rest"))
    }

    /// The sensor's reading at the drive held where it is, averaged over
    /// [`HELD_READINGS`] samples after a settling one (switched on first), or `None`
    /// (a dropout, or the scanner failed).
    pub(super) fn held_reading(&mut self) -> Option<f64> {
        self.io.set_sensor(true).ok()?;
        let (drive_v, y_um) = (self.io.drive_v, self.io.y_um);
        let (mut sum, mut n, mut blind) = (0.0, 0usize, false);
        // Commands served between blocks may stop it (a cancel, the shutdown): the
        // readings taken count; only the hardware failing leaves none.
        let read = self.open_loop(
            HELD_READINGS + 1,
            |_| (drive_v, f64::NAN, y_um),
            |k, r| match r.sensor_um {
                Some(x) if x.is_finite() => {
                    if k > 0 {
                        sum += x;
                        n += 1;
                    }
                }
                _ => blind = true,
            },
        );
        if matches!(read, Err(Stop::Hardware(_))) || blind || n == 0 {
            return None;
        }
        Some(sum / n as f64)
    }

    /// Largest drive change of one sample, V.
    pub(in crate::device) fn max_step_v(&self) -> f64 {
        self.io.max_step_v()
    }
}

/// The smallest move a ramp must make for [`followed`] to judge it, µm: from near
/// rest a park moves the scanner too little to tell a stuck drive from the sensor's
/// noise (σ ≈ 0.1 µm a reading, 0.025 µm averaged over [`HELD_READINGS`]).
const CHECK_MIN_UM: f64 = 2.0;

/// The least part of its nominal move a ramp must show: right after the drive
/// reverses, the hysteresis loop is at its flattest (36 % of the nominal gain over
/// the 4 µm check, the least seen over the integration tests' 108 frames; a stuck
/// drive or a saturated sensor shows 0–1 %).
const CHECK_MIN_FRACTION: f64 = 0.15;

/// The ramp of the check after a frame's save, µm.
pub(super) const CHECK_MOVE_UM: f64 = 4.0;

/// Readings averaged for a held position.
const HELD_READINGS: usize = 16;

/// Whether the scanner followed a ramp of its drive `from_v` → `to_v`, which should
/// move it about `expected_um`, by its held readings `before` and after: both there
/// (a dead sensor cannot tell), and, for a move above [`CHECK_MIN_UM`], at least
/// [`CHECK_MIN_FRACTION`] of it. `what` names the ramp in the reason.
pub(super) fn followed(
    what: &str,
    from_v: f64,
    to_v: f64,
    expected_um: f64,
    before: Option<f64>,
    after: Option<f64>,
) -> Result<(), String> {
    let (Some(before), Some(after)) = (before, after) else {
        return Err(format!(
            "the displacement sensor gave no reading during {what}: it cannot be verified; check the sensor"
        ));
    };
    let moved_um = (after - before).abs();
    if expected_um > CHECK_MIN_UM && moved_um < CHECK_MIN_FRACTION * expected_um {
        return Err(format!(
            "the scanner did not follow {what}: the drive ramped {from_v:.2} → {to_v:.2} V, which should move it about {expected_um:.2} µm, and the sensor saw {moved_um:.3} µm (a stuck drive or amplifier?)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::testing::{Rig, rig};
    use super::*;
    use crate::device::{RecordingScanner, Script, TrackingScanner};
    use postfit_core::control::Pid;

    /// The rig with its drive ramped to `v` and the record's mark there.
    fn at(v: f64) -> (Rig, usize) {
        let mut r = rig(RecordingScanner::new);
        r.device.ramp_to(v, 0.0).expect("the ramp");
        assert_eq!(r.device.io.drive_v, v);
        let mark = r.record.lock().unwrap().drives_v.len();
        (r, mark)
    }

    fn arm(r: &Rig, error: ScannerError, times: u32) {
        r.record.lock().unwrap().arm(Script {
            after_samples: 5_000,
            error,
            times,
        });
    }

    /// A park's drives from `mark` on: towards rest, never back, each step within
    /// the park's slew rate.
    fn assert_a_safe_ramp(r: &Rig, mark: usize) {
        let step_v = r.device.config.park_slew_v_per_s / r.device.info.sample_rate_hz;
        let record = r.record.lock().unwrap();
        let drives = &record.drives_v[mark - 1..];
        for w in drives.windows(2) {
            let down = w[0] - w[1];
            assert!(
                (0.0..=step_v * (1.0 + 1e-9)).contains(&down),
                "{} → {} V (at most {step_v} V down a sample)",
                w[0],
                w[1]
            );
        }
    }

    /// Two failed blocks in a row: the park goes on from where the drive is, and ends
    /// at rest, its ramp unbroken.
    #[test]
    fn a_park_rides_out_two_failed_blocks_and_ends_at_rest() {
        let (mut r, mark) = at(60.0);
        arm(&r, ScannerError::Underrun("a late block (test)".into()), 2);
        r.device.park().expect("the park");
        assert_eq!(r.device.io.drive_v, r.device.config.rest_v);
        assert_eq!(r.record.lock().unwrap().failures.len(), 2);
        assert_eq!(r.record.lock().unwrap().drives_v.last(), Some(&0.0));
        assert_a_safe_ramp(&r, mark);
    }

    /// Three failed blocks: the park gives up ([`PARK_FAILURES`]) with the last
    /// error, short of rest.
    #[test]
    fn a_park_gives_up_after_three_failed_blocks() {
        let (mut r, mark) = at(60.0);
        arm(&r, ScannerError::Underrun("a late block (test)".into()), 10);
        let e = r.device.park().expect_err("three failures end the park");
        assert!(matches!(e, ScannerError::Underrun(_)), "{e}");
        assert_eq!(r.record.lock().unwrap().failures.len(), 3);
        let left = r.device.io.drive_v;
        assert!(0.0 < left && left < 60.0, "{left} V");
        assert_a_safe_ramp(&r, mark);
    }

    /// A lost device ends the park at once: no retry.
    #[test]
    fn a_park_stops_at_once_when_the_device_is_lost() {
        let (mut r, _) = at(60.0);
        arm(&r, ScannerError::DeviceLost("unplugged (test)".into()), 1);
        let e = r.device.park().expect_err("a lost device ends the park");
        assert!(matches!(e, ScannerError::DeviceLost(_)), "{e}");
        assert_eq!(r.record.lock().unwrap().failures.len(), 1);
    }

    /// Neither a shutdown nor a cancel stops a park.
    #[test]
    fn a_park_goes_on_through_a_shutdown_and_a_cancel() {
        let (mut r, mark) = at(60.0);
        r.device.inbox.shutdown.cancel();
        r.device.run.cancel = true;
        r.device.park().expect("the park");
        assert_eq!(r.device.io.drive_v, 0.0);
        assert_a_safe_ramp(&r, mark);
        // A ramp that is not a park stops at its first block's end.
        let before = r.record.lock().unwrap().drives_v.len();
        assert_eq!(r.device.ramp_to(60.0, 0.0), Err(Stop::Shutdown));
        let written = r.record.lock().unwrap().drives_v.len() - before;
        assert!(written <= r.device.io.block_samples() * r.device.io.queue_blocks());
    }

    /// `n` samples of a closed pass towards `target_um` from the drive held, with the
    /// prescan's gains at 4 lines/s; the mean of the last `tail` readings.
    fn settle(r: &mut Rig, n: usize, tail: usize) -> (f64, f64) {
        let d = &mut r.device;
        d.sensor(true).unwrap();
        d.first_reading().unwrap();
        let target_um = d.io.reading_um + 2.0;
        let gains = d.config.prescan_pid.gains(4.0);
        let mut pid = Pid::new(
            gains,
            1.0 / d.info.sample_rate_hz,
            d.info.drive_min_v,
            d.info.drive_max_v,
        );
        pid.reset(d.io.drive_v, d.io.reading_um);
        let (mut sum, mut count) = (0.0, 0);
        let mut pass = Closures(
            |_| (f64::NAN, target_um, 0.0),
            |k, reading: &Reading| {
                if k >= n - tail {
                    sum += reading.sensor_um.expect("the sensor is on");
                    count += 1;
                }
            },
        );
        d.closed_pass(n, &mut pid, gains, "the test's pass", &mut pass)
            .expect("the pass");
        (target_um, sum / count as f64)
    }

    /// On a backend with no host loop that runs one itself, a closed pass is one
    /// tracking stream in whole blocks (a host loop is a transfer a sample), and the
    /// loop settles on its reference as the host's does: the integral action leaves
    /// no steady error beyond the sensor's noise averaged (σ = 0.1 µm over 2000
    /// readings: 2 nm).
    #[test]
    fn a_closed_pass_runs_on_the_backends_loop_when_there_is_no_host_loop() {
        let (n, tail) = (20_000, 2_000);
        let mut host = rig(RecordingScanner::new);
        assert!(host.device.info.closed_loop);
        let (target, mean) = settle(&mut host, n, tail);
        assert!((mean - target).abs() < 0.01, "host: {mean} µm for {target}");
        let host_transfers = host.record.lock().unwrap().transfers;
        assert!(host_transfers >= n, "{host_transfers}");

        let mut hw = rig(|sim| {
            RecordingScanner::new(Box::new(TrackingScanner::new(sim, 4, 1).expect("a loop")))
        });
        assert!(!hw.device.info.closed_loop && hw.device.info.tracking);
        assert!(matches!(
            hw.device.io.step(0.0, 0.0, 0.0),
            Err(ScannerError::Refused(_))
        ));
        let before = hw.record.lock().unwrap().transfers;
        let (target, mean) = settle(&mut hw, n, tail);
        assert!(
            (mean - target).abs() < 0.01,
            "backend: {mean} µm for {target}"
        );
        let record = hw.record.lock().unwrap();
        let blocks = n.div_ceil(hw.device.io.block_samples());
        // The first reading's block, then the pass's.
        assert_eq!(record.transfers - before, 1 + blocks);
        assert_eq!(record.streams.1, 1, "one tracking stream");
        assert!(record.violations.is_empty(), "{:?}", record.violations);
    }

    /// A backend with neither loop: the pass fails naming the backend, and nothing
    /// is driven.
    #[test]
    fn a_closed_pass_fails_on_a_backend_with_no_loop_at_all() {
        let mut r = rig(|sim| {
            let info = crate::device::DeviceInfo {
                closed_loop: false,
                tracking: false,
                ..sim.info()
            };
            RecordingScanner::new(sim).with_info(info)
        });
        let d = &mut r.device;
        d.sensor(true).unwrap();
        d.first_reading().unwrap();
        let before = r.record.lock().unwrap().drives_v.len();
        let gains = d.config.prescan_pid.gains(4.0);
        let mut pid = Pid::new(gains, 1e-5, d.info.drive_min_v, d.info.drive_max_v);
        let mut pass = Closures(|_| (f64::NAN, 1.0, 0.0), |_, _: &Reading| {});
        match d.closed_pass(100, &mut pid, gains, "the test's pass", &mut pass) {
            Err(Stop::Failed(why)) => assert!(why.contains("cannot close a loop"), "{why}"),
            other => panic!("{other:?}"),
        }
        assert_eq!(r.record.lock().unwrap().drives_v.len(), before);
    }
}
