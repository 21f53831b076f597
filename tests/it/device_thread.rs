//! The device thread on its own, on the virtual clock, without tonic: only
//! `postfit::device` (and a frame store in a temporary directory). The scanner is the
//! in-tree recording backend over the simulator, so every sample the device wrote is
//! there to check, and the backend fails on cue with each kind of [`ScannerError`].

use std::sync::{Arc, Mutex};

use postfit::acquisition::FrameStore;
use postfit::device::{
    self, ClockKind, Command, DeviceConfig, DeviceError, DeviceEvent, DeviceHandle, EventKind,
    JobState, Phase, PhaseKind, Recorded, RecordingScanner, ScannerError, ScannerState, Script,
    Severity, SimulatedScanner, SpawnError,
};
use postfit_core::control::{PidGains, PidSchedule, SchedulePoint};
use postfit_core::physics::ScannerParams;
use postfit_core::postfit::drift::RATE_LEAD_IN_LINES;
use postfit_core::scan::ScanSettings;
use tokio::sync::broadcast::Receiver;
use tokio_util::sync::CancellationToken;

use crate::common::JOB_TIMEOUT;

const RATE_HZ: f64 = 100_000.0;
const PARK_V_PER_S: f64 = 300.0;
const LINE_RATE_HZ: f64 = 10.0;
const LINES: u32 = 6;
const BLOCK: usize = 1000;
/// Samples of one scan line.
const LINE_SAMPLES: u64 = (RATE_HZ / LINE_RATE_HZ) as u64;

/// The device thread on a recording backend, with a frame store in a temporary
/// directory (`backend_seam` uses it too).
pub(crate) struct Rig {
    pub(crate) handle: DeviceHandle,
    thread: device::DeviceThread,
    shutdown: CancellationToken,
    pub(crate) record: Arc<Mutex<Recorded>>,
    _dir: tempfile::TempDir,
}

fn config() -> DeviceConfig {
    DeviceConfig {
        clock: ClockKind::Virtual,
        block_samples: BLOCK,
        park_slew_v_per_s: PARK_V_PER_S,
        settings: ScanSettings {
            pixels: 32,
            lines: LINES,
            line_rate_hz: LINE_RATE_HZ,
            ..ScanSettings::default()
        },
        ..DeviceConfig::default()
    }
}

fn recording() -> RecordingScanner {
    RecordingScanner::new(Box::new(
        SimulatedScanner::new(&ScannerParams::default(), 3).unwrap(),
    ))
}

fn rig() -> Rig {
    rig_with(config())
}

fn rig_with(config: DeviceConfig) -> Rig {
    rig_on(recording(), config)
}

/// The device thread on `scanner`.
pub(crate) fn rig_on(scanner: RecordingScanner, config: DeviceConfig) -> Rig {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(FrameStore::open(dir.path()).unwrap());
    let record = scanner.record();
    let shutdown = CancellationToken::new();
    let (handle, thread) =
        device::spawn(Box::new(scanner), config, store, shutdown.clone()).unwrap();
    Rig {
        handle,
        thread,
        shutdown,
        record,
        _dir: dir,
    }
}

impl Rig {
    /// Shuts the device down and waits for its thread; the drive it parked at, V.
    pub(crate) async fn stop(self) -> f64 {
        self.shutdown.cancel();
        drop(self.handle);
        tokio::task::spawn_blocking(move || self.thread.join())
            .await
            .unwrap()
            .unwrap()
    }
}

/// Locks the fit in force (SetFit with its own coefficients), so that the next frame
/// does not prescan again.
async fn lock_the_fit(r: &Rig) {
    let fit = r.handle.status().fit.clone().unwrap().fit;
    r.handle
        .request(|reply| Command::SetFit {
            forward: fit.forward.coefficients.clone(),
            backward: fit.backward.coefficients.clone(),
            lock: true,
            reply,
        })
        .await
        .unwrap();
}

/// Follows `id` to its end; returns the phases it was seen in (each once, in order)
/// and its last event.
async fn follow(events: &mut Receiver<DeviceEvent>, id: &str) -> (Vec<Phase>, DeviceEvent) {
    let mut phases: Vec<Phase> = Vec::new();
    loop {
        let e = events.recv().await.unwrap();
        let Some(job) = e.status.job.as_ref().filter(|j| j.id == id) else {
            continue;
        };
        if phases.last() != Some(&job.phase) {
            phases.push(job.phase);
        }
        if e.kind == EventKind::JobEnded {
            return (phases, e);
        }
    }
}

/// The position of a phase kind in a job's order.
fn rank(p: Phase) -> usize {
    PhaseKind::ALL
        .iter()
        .position(|k| *k == p.kind())
        .unwrap_or(usize::MAX)
}

#[tokio::test]
async fn a_prescan_then_a_frame_pass_their_phases_in_order() {
    let r = rig();
    let mut events = r.handle.events();
    let job = r.handle.request(Command::StartPrescan).await.unwrap();
    let (phases, end) = follow(&mut events, &job.id).await;
    assert_eq!(end.status.job.as_ref().unwrap().state, JobState::Done);
    let kinds: Vec<PhaseKind> = phases.iter().map(|p| p.kind()).collect();
    // The refinement runs until it converges: at least one iteration, at most the
    // settings' maximum, numbered 1, 2, … of that maximum, then the job is done.
    let refines = kinds.iter().filter(|k| **k == PhaseKind::Refine).count();
    let max = config().settings.refine_iterations;
    assert!((1..=max as usize).contains(&refines), "{phases:?}");
    let mut want = vec![
        PhaseKind::Starting,
        PhaseKind::Approach,
        PhaseKind::Prescan,
        PhaseKind::Fit,
    ];
    want.extend(std::iter::repeat_n(PhaseKind::Refine, refines));
    want.push(PhaseKind::Done);
    assert_eq!(kinds, want, "{phases:?}");
    for (i, phase) in phases[4..4 + refines].iter().enumerate() {
        assert_eq!(
            *phase,
            Phase::Refine {
                iteration: i as u32 + 1,
                of: max
            }
        );
    }
    // A frame on the fit just made (lock it, so the frame does not prescan again).
    lock_the_fit(&r).await;
    let before = r.record.lock().unwrap().drives_v.len();
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    let (phases, end) = follow(&mut events, &job.id).await;
    assert_eq!(
        end.status.job.as_ref().unwrap().state,
        JobState::Done,
        "{phases:?}"
    );
    // Lead-in, every line in order, saving, done; never back to an earlier phase.
    assert_eq!(phases.first(), Some(&Phase::Starting));
    assert!(
        phases.windows(2).all(|w| rank(w[0]) <= rank(w[1])),
        "{phases:?}"
    );
    let lines: Vec<u32> = phases
        .iter()
        .filter_map(|p| match p {
            Phase::Line { line, of } => Some(*line).filter(|_| *of == LINES),
            _ => None,
        })
        .collect();
    assert!(lines.windows(2).all(|w| w[0] < w[1]), "{lines:?}");
    assert_eq!(lines.last(), Some(&LINES), "{phases:?}");
    assert!(phases.contains(&Phase::LeadIn) && phases.contains(&Phase::Saving));
    assert_eq!(phases.last(), Some(&Phase::Done));
    {
        let record = r.record.lock().unwrap();
        // The frame wrote its lines open-loop in whole blocks: the ramp, the lead-in and
        // the lines, and nothing closed-loop; the sensor was on, read to monitor the
        // lines (scan.monitor_sensor), never fed back. After the save, the check that
        // the scanner still follows: 17 held samples, a 4 µm ramp at the park slew
        // rate (at the simulator's nominal 0.1885 µm/V), 17 held samples. The lead-in
        // is RATE_LEAD_IN_LINES long, not the 2 asked: the prescan job measured no
        // drift rate, so the frame's lead-in learns one.
        let frame_samples = record.drives_v.len() - before;
        let check = 2 * 17 + (4.0 / 0.1885 / PARK_V_PER_S * RATE_HZ).ceil() as usize;
        let expected = LINE_SAMPLES as usize * (RATE_LEAD_IN_LINES + LINES as usize) + check;
        assert!(
            frame_samples >= expected && frame_samples < expected + LINE_SAMPLES as usize,
            "{frame_samples} vs {expected}"
        );
        assert_eq!(record.largest_block, BLOCK);
        assert!(record.sensor.iter().any(|&(at, on)| at >= before && on));
    }
    assert_eq!(r.handle.status().frames_completed, 1);
    assert_eq!(r.stop().await, 0.0);
}

#[tokio::test]
async fn a_frames_lines_are_written_at_the_y_the_proto_gives_them() {
    // ScanSettings.y_offset_um (proto): line l at
    // y_offset_um − range_um/2 + (l + ½)·range_um/lines.
    let (range_um, y_offset_um) = (4.0, -3.25);
    let line_y =
        |l: u32| y_offset_um - range_um / 2.0 + (f64::from(l) + 0.5) * range_um / f64::from(LINES);
    let mut config = config();
    config.settings.range_um = range_um;
    config.settings.y_offset_um = y_offset_um;
    let r = rig_with(config);
    let mut events = r.handle.events();
    // The prescan first and its fit locked, so that the frame's samples are the frame's.
    let job = r.handle.request(Command::StartPrescan).await.unwrap();
    let (_, end) = follow(&mut events, &job.id).await;
    assert_eq!(end.status.job.as_ref().unwrap().state, JobState::Done);
    lock_the_fit(&r).await;
    let before = r.record.lock().unwrap().ys_um.len();
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    let (phases, end) = follow(&mut events, &job.id).await;
    assert_eq!(
        end.status.job.as_ref().unwrap().state,
        JobState::Done,
        "{phases:?}"
    );
    {
        let record = r.record.lock().unwrap();
        // The y written, as runs of one value: the ramp from the park's y = 0 moves it
        // a little every sample; each line holds it for a whole line period (the first
        // also through the lead-in, the last through the check after the save).
        let mut runs: Vec<(f64, usize)> = Vec::new();
        for &y in &record.ys_um[before..] {
            match runs.last_mut() {
                Some((value, n)) if *value == y => *n += 1,
                _ => runs.push((y, 1)),
            }
        }
        let held: Vec<f64> = runs
            .iter()
            .filter(|&&(_, n)| n as u64 >= LINE_SAMPLES)
            .map(|&(y, _)| y)
            .collect();
        assert_eq!(held.len(), LINES as usize, "{runs:?}");
        for (l, &y) in (0..LINES).zip(&held) {
            assert!(
                (y - line_y(l)).abs() < 1e-12,
                "line {l}: y {y}, not {}",
                line_y(l)
            );
        }
        // The oracle's own numbers: −5.25 + (l + ½)·⅔ µm.
        assert!((line_y(0) - -4.916_666_666_666_667).abs() < 1e-12);
        assert!((line_y(LINES - 1) - -1.583_333_333_333_333).abs() < 1e-12);
    }
    r.stop().await;
}

#[tokio::test]
async fn a_cancel_parks_at_the_park_slew_rate() {
    // A 2 µm line drives the scanner between about 64 and 85 V, above the 20 V from
    // which the ramp is judged, wherever in a line the cancel lands (the default 18 µm
    // line passes 10 V at every line's end, where a block ends: a cancel taken there
    // left no drive above 20 V to start from). 64 lines: the cancel lands long before
    // the frame's end, however late it comes.
    let mut settings = config();
    settings.settings.range_um = 2.0;
    settings.settings.lines = 64;
    let r = rig_with(settings);
    let mut events = r.handle.events();
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    loop {
        let e = events.recv().await.unwrap();
        // At least the second line (progress events may step over one).
        if e.status
            .job
            .as_ref()
            .is_some_and(|j| matches!(j.phase, Phase::Line { line, .. } if line >= 2))
        {
            break;
        }
    }
    let cancelled_at = r.record.lock().unwrap().drives_v.len();
    r.handle
        .request(|reply| Command::CancelJob(job.id.clone(), reply))
        .await
        .unwrap();
    let (phases, end) = follow(&mut events, &job.id).await;
    let ended = end.status.job.as_ref().unwrap();
    assert_eq!(ended.state, JobState::Cancelled);
    assert_eq!(phases.last(), Some(&Phase::Parking), "{phases:?}");
    assert_eq!(end.status.state, ScannerState::Idle);
    assert!(end.status.fault.is_none());
    {
        let record = r.record.lock().unwrap();
        let after = &record.drives_v[cancelled_at..];
        // From where the line was to rest: no step steeper than the park rate once the
        // ramp starts (its last drive above 20 V), and it ends at rest.
        let start = after.iter().rposition(|&v| v > 20.0).unwrap();
        let ramp = &after[start..];
        let park_step_v = PARK_V_PER_S / RATE_HZ;
        let steepest = ramp
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        assert!(
            steepest <= park_step_v * (1.0 + 1e-6),
            "{steepest} V a sample"
        );
        assert!(
            ramp.len() as f64 >= 20.0 / park_step_v,
            "{} samples",
            ramp.len()
        );
        assert_eq!(*ramp.last().unwrap(), 0.0);
    }
    r.stop().await;
}

/// Runs a prescan, then a frame on its fit whose backend fails with `error` half-way
/// through its third line; returns the rig, the job's last event and the lines
/// published.
async fn frame_failing_with(error: ScannerError) -> (Rig, DeviceEvent, usize) {
    let mut never = config();
    never.settings.refit_policy = postfit_core::scan::RefitPolicy::Never;
    let r = rig_with(never);
    let (mut lines, _) = r.handle.frame_lines();
    let mut events = r.handle.events();
    let job = r.handle.request(Command::StartPrescan).await.unwrap();
    let (_, end) = follow(&mut events, &job.id).await;
    assert_eq!(end.status.job.as_ref().unwrap().state, JobState::Done);
    // The frame's samples: the ramp to the first line's y (the longer of the two
    // ramps: the drive ends the refinement near the line start), the lead-in (the
    // prescan job measured no drift rate: RATE_LEAD_IN_LINES cycles, which learn
    // one), 2.5 lines.
    let s = &config().settings;
    let y0_um = s.offset_um - s.range_um / 2.0 + s.range_um * 0.5 / f64::from(s.lines);
    let ramp = (y0_um / device::Y_SLEW_UM_PER_S * RATE_HZ).ceil() as u64;
    r.record.lock().unwrap().arm(Script {
        after_samples: ramp + (RATE_LEAD_IN_LINES as u64 + 2) * LINE_SAMPLES + LINE_SAMPLES / 2,
        error,
        times: 1,
    });
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    let (phases, end) = follow(&mut events, &job.id).await;
    assert!(
        phases.contains(&Phase::Line { line: 3, of: LINES }),
        "{phases:?}"
    );
    let mut published = 0;
    while lines.try_recv().is_ok() {
        published += 1;
    }
    (r, end, published)
}

#[tokio::test]
async fn an_underrun_or_a_limit_mid_frame_faults_and_parks() {
    for (error, text) in [
        (
            ScannerError::Underrun("the output FIFO ran dry".into()),
            "the scanner failed: underrun: the output FIFO ran dry",
        ),
        (
            ScannerError::LimitHit("amplifier over-current".into()),
            "the scanner failed: limit hit: amplifier over-current",
        ),
    ] {
        let (r, end, published) = frame_failing_with(error).await;
        let job = end.status.job.as_ref().unwrap();
        assert_eq!(job.state, JobState::Failed);
        assert_eq!(job.error.as_deref(), Some(text));
        assert_eq!(job.frame_id, None);
        // Two whole lines made it out; the third did not.
        assert_eq!(published, 2);
        let status = r.handle.status();
        assert_eq!(status.state, ScannerState::Fault);
        let fault = status.fault.as_ref().unwrap();
        assert_eq!(fault.severity, Severity::Error);
        assert_eq!(fault.reason, text);
        assert_eq!(status.frames_completed, 0);
        // Parked: after the failed block, a ramp at the park rate to rest.
        {
            let record = r.record.lock().unwrap();
            let (failed_at, _) = record.failures[0].clone();
            let park = &record.drives_v[failed_at..];
            let park_step_v = PARK_V_PER_S / RATE_HZ;
            assert!(!park.is_empty());
            assert!(
                park.windows(2)
                    .all(|w| (w[1] - w[0]).abs() <= park_step_v * (1.0 + 1e-6))
            );
            assert_eq!(*park.last().unwrap(), 0.0);
        }
        // An ERROR fault: a frame is refused until it is cleared; a prescan clears it.
        let refused = r.handle.request(Command::StartFrame).await.unwrap_err();
        assert!(matches!(refused, DeviceError::Faulted(_)), "{refused}");
        let mut events = r.handle.events();
        let job = r.handle.request(Command::StartPrescan).await.unwrap();
        let (_, end) = follow(&mut events, &job.id).await;
        assert_eq!(end.status.job.as_ref().unwrap().state, JobState::Done);
        assert!(r.handle.status().fault.is_none());
        r.stop().await;
    }
}

#[tokio::test]
async fn a_lost_device_mid_frame_is_a_critical_fault_and_nothing_drives_it() {
    let (r, end, published) =
        frame_failing_with(ScannerError::DeviceLost("USB unplugged".into())).await;
    let job = end.status.job.as_ref().unwrap();
    assert_eq!(job.state, JobState::Failed);
    assert_eq!(
        job.error.as_deref(),
        Some("the scanner failed: device lost: USB unplugged")
    );
    assert_eq!(published, 2);
    let status = r.handle.status();
    assert_eq!(status.state, ScannerState::Fault);
    assert_eq!(status.fault.as_ref().unwrap().severity, Severity::Critical);
    {
        let record = r.record.lock().unwrap();
        // The park tried once and stopped: a lost device takes no samples.
        let (failed_at, _) = record.failures[0];
        assert_eq!(record.drives_v.len(), failed_at);
        assert!(record.lost());
    }
    // Nothing starts on it, and the fault cannot be cleared.
    for refused in [
        r.handle.request(Command::StartPrescan).await.unwrap_err(),
        r.handle.request(Command::StartFrame).await.unwrap_err(),
        r.handle.request(Command::ClearFault).await.unwrap_err(),
    ] {
        assert!(matches!(refused, DeviceError::Critical(_)), "{refused}");
    }
    r.stop().await;
}

#[tokio::test]
async fn an_unstable_prescan_pid_is_refused_when_the_device_starts() {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(FrameStore::open(dir.path()).unwrap());
    let config = DeviceConfig {
        // An unstable point of the schedule is refused like an unstable override.
        prescan_pid: PidSchedule {
            points: vec![
                SchedulePoint::new(0.0, PidGains::GENTLE),
                SchedulePoint::new(
                    3.0,
                    PidGains {
                        kd_v_s_per_um: 10.0 * PidGains::HIGH.kd_v_s_per_um,
                        ..PidGains::HIGH
                    },
                ),
            ],
            fixed: None,
        },
        ..config()
    };
    let err = device::spawn(
        Box::new(recording()),
        config,
        store,
        CancellationToken::new(),
    )
    .err()
    .unwrap();
    assert!(matches!(err, SpawnError::UnstablePid(_)), "{err}");
    let text = err.to_string();
    assert!(text.starts_with("device.prescan_pid: "), "{text}");
    assert!(text.contains("unstable"), "{text}");
}

/// A real-time open-loop frame (no prescan, 6 lines at 10 lines/s) on the recording
/// backend, its save held at the first sync of its files: the drive is being held.
struct HeldSave {
    gate: Arc<crate::common::SyncGate>,
    store: Arc<FrameStore>,
    record: Arc<Mutex<Recorded>>,
    failures: device::FailureWatch,
    shutdown: CancellationToken,
    handle: DeviceHandle,
    thread: device::DeviceThread,
    events: Receiver<DeviceEvent>,
    job: device::JobInfo,
    _dir: tempfile::TempDir,
}

async fn held_save() -> HeldSave {
    let gate = Arc::new(crate::common::SyncGate::default());
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(FrameStore::open_with(dir.path(), gate.clone()).unwrap());
    let scanner = recording();
    let (record, failures) = (scanner.record(), scanner.failures());
    let shutdown = CancellationToken::new();
    let mut config = config();
    config.clock = ClockKind::Realtime;
    config.settings.drive_mode = postfit_core::scan::DriveMode::OpenLoop;
    let (handle, thread) =
        device::spawn(Box::new(scanner), config, store.clone(), shutdown.clone()).unwrap();
    let events = handle.events();
    let job = handle.request(Command::StartFrame).await.unwrap();
    let held = {
        let gate = gate.clone();
        tokio::task::spawn_blocking(move || gate.wait_held(JOB_TIMEOUT))
            .await
            .unwrap()
    };
    assert!(held, "the save reached its first sync");
    HeldSave {
        gate,
        store,
        record,
        failures,
        shutdown,
        handle,
        thread,
        events,
        job,
        _dir: dir,
    }
}

impl HeldSave {
    /// Waits (boundedly) until the backend has taken `more` blocks beyond those it
    /// has now; whether it did.
    async fn held_for(&self, more: usize) -> bool {
        let (watch, now) = (self.failures.clone(), self.record.lock().unwrap().transfers);
        tokio::task::spawn_blocking(move || watch.wait_blocks(now + more, JOB_TIMEOUT))
            .await
            .unwrap()
    }

    /// Shuts the device down and joins it.
    async fn stop(self) {
        self.shutdown.cancel();
        drop(self.handle);
        let thread = self.thread;
        tokio::task::spawn_blocking(move || thread.join())
            .await
            .unwrap()
            .unwrap();
        drop(self.store);
    }
}

/// On the real-time clock the scanner's drive is held, block by block in one stream,
/// while a frame is saved. A scanner error then (here a tripped limit, the backend's answer to a
/// held block) is kept: the job fails naming it, the scanner faults and is parked,
/// and the frame, saved all the same, is listed. Before, the error was dropped, the
/// hold spun unpaced until the save ended, and the job ended DONE.
#[tokio::test]
async fn a_scanner_error_while_a_frame_is_saved_on_the_real_time_clock_fails_the_job_and_parks() {
    let mut h = held_save().await;
    assert_eq!(h.handle.status().job.as_ref().unwrap().phase, Phase::Saving);
    // The drive is held by one stream running on, block after block, as a DAQ's
    // output task runs (not a stream started and stopped every block): three more
    // blocks, and at most the hold's own stream started meanwhile.
    let streams = h.record.lock().unwrap().streams.0;
    assert!(h.held_for(3).await, "the drive is held block after block");
    let started = h.record.lock().unwrap().streams.0 - streams;
    assert!(started <= 1, "{started} streams started for 3 held blocks");
    // The next held block trips a limit; then the save is let through.
    h.record.lock().unwrap().arm(Script {
        after_samples: 1,
        error: ScannerError::LimitHit("end stop (test)".into()),
        times: 1,
    });
    let failures = h.failures.clone();
    let failed = tokio::task::spawn_blocking(move || failures.wait(1, JOB_TIMEOUT))
        .await
        .unwrap();
    assert!(failed, "a held block met the armed failure");
    h.gate.open();

    let (_, end) = follow(&mut h.events, &h.job.id).await;
    let ended = end.status.job.clone().unwrap();
    assert_eq!(ended.state, JobState::Failed, "{ended:?}");
    let error = ended.error.clone().unwrap_or_default();
    assert!(error.contains("limit hit: end stop (test)"), "{error}");
    assert!(
        error.contains("frame-000001 is saved"),
        "the job says its frame was kept: {error}"
    );
    // The frame was told as completed, as any saved frame is.
    assert_eq!(end.status.frames_completed, 1);
    let fault = end.status.fault.clone().expect("a fault");
    assert_eq!(fault.severity, Severity::Error);
    assert_eq!(end.status.state, ScannerState::Fault);
    // Parked: the last drive written is the rest drive.
    let last = *h.record.lock().unwrap().drives_v.last().unwrap();
    assert!(last.abs() < 1e-9, "parked at {last} V");
    // The frame was saved and is listed.
    let index = h.handle.frame_index();
    assert_eq!(index.len(), 1);
    assert!(index.get("frame-000001").is_some());
    h.stop().await;
}

/// On the real-time clock a frame whose save takes a while (held at its first sync
/// for three held blocks) ends DONE: the writer's answer, which ends the hold, is
/// the job's, the frame is listed and nothing faults.
#[tokio::test]
async fn a_frame_saved_while_the_drive_is_held_on_the_real_time_clock_ends_done() {
    let mut h = held_save().await;
    assert!(h.held_for(3).await, "the drive is held block after block");
    h.gate.open();
    let (_, end) = follow(&mut h.events, &h.job.id).await;
    let ended = end.status.job.clone().unwrap();
    assert_eq!(ended.state, JobState::Done, "{ended:?}");
    assert_eq!(ended.frame_id.as_deref(), Some("frame-000001"));
    assert!(end.status.fault.is_none(), "{:?}", end.status.fault);
    assert!(h.handle.frame_index().get("frame-000001").is_some());
    h.stop().await;
}

/// A backend whose DeviceInfo cannot be used is refused at start, naming each bad
/// field, before anything relies on it: block bounds out of order used to panic in
/// `Io::new`, and a sample rate of 0 made every duration infinite.
#[test]
fn a_backend_that_describes_itself_wrongly_is_refused_at_start_naming_the_fields() {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(FrameStore::open(dir.path()).unwrap());
    let sim = SimulatedScanner::new(&ScannerParams::default(), 3).unwrap();
    let info = device::DeviceInfo {
        sample_rate_hz: 0.0,
        min_block_samples: 512,
        max_block_samples: 64,
        closed_loop: false,
        ..postfit::device::Scanner::info(&sim)
    };
    let scanner = RecordingScanner::new(Box::new(sim)).with_info(info);
    let Err(e) = device::spawn(Box::new(scanner), config(), store, CancellationToken::new()) else {
        panic!("a backend with a sample rate of 0 was started");
    };
    let SpawnError::DeviceInfo(e) = &e else {
        panic!("not a DeviceInfo refusal: {e}");
    };
    assert_eq!(e.kind, "simulator");
    assert_eq!(e.problems.len(), 2, "{e}");
    let text = e.to_string();
    assert!(
        text.contains("sample_rate_hz = 0: not a positive rate"),
        "{text}"
    );
    assert!(
        text.contains("max_block_samples = 64 is below min_block_samples = 512"),
        "{text}"
    );
}

/// What the configuration checks against the simulator's figures is checked again at
/// start against what the backend reports: a rest drive outside its drive range, and
/// a scan beyond its stroke, are refused naming the key.
#[test]
fn the_rest_drive_and_the_scan_are_checked_against_the_backend_at_start() {
    let start = |info: fn(device::DeviceInfo) -> device::DeviceInfo, rest_v: f64| {
        let dir = tempfile::tempdir().unwrap();
        let store = Arc::new(FrameStore::open(dir.path()).unwrap());
        let sim = SimulatedScanner::new(&ScannerParams::default(), 3).unwrap();
        let reported = info(postfit::device::Scanner::info(&sim));
        let scanner = RecordingScanner::new(Box::new(sim)).with_info(reported);
        let config = DeviceConfig { rest_v, ..config() };
        match device::spawn(Box::new(scanner), config, store, CancellationToken::new()) {
            Ok(_) => None,
            Err(e) => Some(e.to_string()),
        }
    };
    // The backend drives 0 to 60 V: a rest drive of 100 V is refused.
    let e = start(
        |i| device::DeviceInfo {
            drive_max_v: 60.0,
            ..i
        },
        100.0,
    )
    .expect("refused");
    assert!(e.starts_with("device.rest_v: = 100 V is outside"), "{e}");
    assert!(e.contains("0..60 V"), "{e}");
    // Its stroke is 5 µm: the default 18 µm scan is refused.
    let e = start(
        |i| device::DeviceInfo {
            stroke_um: (0.0, 5.0),
            ..i
        },
        0.0,
    )
    .expect("refused");
    assert!(
        e.starts_with("scan: on the \"simulator\" backend")
            || e.starts_with("scan: on the simulator backend"),
        "{e}"
    );
    assert!(e.contains("range_um"), "{e}");
}
