//! The drive's slew rate is limited on every path (issue 4.2): the device thread runs
//! on a scanner that records every drive it is given, through a prescan, a frame with
//! an override, a cancel mid-line, and a shutdown mid-frame; no step between two
//! samples may exceed the amplifier's limit, and parking ramps at the park rate.

use std::sync::{Arc, Mutex};

use postfit::acquisition::FrameStore;
use postfit::device::{
    self, ClockKind, Command, DeviceConfig, DeviceEvent, DeviceHandle, EventKind, JobState, Phase,
    Recorded, RecordingScanner, SimulatedScanner,
};
use postfit_core::physics::ScannerParams;
use postfit_core::scan::ScanSettings;
use tokio_util::sync::CancellationToken;

/// The shipped limit: 10 V a sample.
const SLEW_V_PER_S: f64 = 1.0e6;
/// A tight limit that the high-gain PID's steps exceed: 0.2 V a sample.
const TIGHT_V_PER_S: f64 = 20_000.0;
const PARK_V_PER_S: f64 = 300.0;
const RATE_HZ: f64 = 100_000.0;

struct Rig {
    handle: DeviceHandle,
    thread: device::DeviceThread,
    shutdown: CancellationToken,
    seen: Arc<Mutex<Recorded>>,
    _dir: tempfile::TempDir,
}

fn rig(max_slew_v_per_s: f64) -> Rig {
    rig_with(max_slew_v_per_s, |_| {})
}

/// The rig with its scan settings changed by `tweak`.
fn rig_with(max_slew_v_per_s: f64, tweak: impl FnOnce(&mut ScanSettings)) -> Rig {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(FrameStore::open(dir.path()).unwrap());
    // The in-tree recording backend over the simulator.
    let scanner = RecordingScanner::new(Box::new(
        SimulatedScanner::new(&ScannerParams::default(), 3).unwrap(),
    ));
    let seen = scanner.record();
    let mut settings = ScanSettings {
        pixels: 32,
        lines: 6,
        line_rate_hz: 10.0,
        ..ScanSettings::default()
    };
    tweak(&mut settings);
    let config = DeviceConfig {
        clock: ClockKind::Virtual,
        park_slew_v_per_s: PARK_V_PER_S,
        max_slew_v_per_s,
        settings,
        ..DeviceConfig::default()
    };
    let shutdown = CancellationToken::new();
    let (handle, thread) =
        device::spawn(Box::new(scanner), config, store, shutdown.clone()).unwrap();
    Rig {
        handle,
        thread,
        shutdown,
        seen,
        _dir: dir,
    }
}

impl Rig {
    /// Shuts the device thread down: the drive it ended at, and every drive it wrote.
    async fn shut_down(self) -> (f64, Arc<Mutex<Recorded>>) {
        self.shutdown.cancel();
        drop(self.handle);
        let thread = self.thread;
        let final_v = tokio::task::spawn_blocking(move || thread.join())
            .await
            .unwrap()
            .unwrap();
        (final_v, self.seen)
    }
}

/// Every drive `seen` finite, and no step beyond `max_step_v`.
fn assert_steps_within(seen: &Recorded, max_step_v: f64) {
    assert_eq!(seen.not_finite, 0);
    assert!(
        seen.max_step_v <= max_step_v * (1.0 + 1e-9),
        "a step of {} V beyond the {} V a sample limit",
        seen.max_step_v,
        max_step_v
    );
}

async fn ended(events: &mut tokio::sync::broadcast::Receiver<DeviceEvent>, id: &str) -> JobState {
    loop {
        let e = events.recv().await.unwrap();
        if e.kind == EventKind::JobEnded
            && let Some(job) = &e.status.job
            && job.id == id
        {
            return job.state;
        }
    }
}

#[tokio::test]
async fn no_path_steps_the_drive_faster_than_the_slew_limit() {
    let r = rig(SLEW_V_PER_S);
    let max_step = SLEW_V_PER_S / RATE_HZ;
    let mut events = r.handle.events();
    // Prescan (the high-gain PID, the approach ramp) and a frame.
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    assert_eq!(ended(&mut events, &job.id).await, JobState::Done);
    // An override: a valid drive within the limits, then a frame with it.
    let status = r.handle.status();
    let fit = status.fit.as_ref().unwrap().fit.clone();
    let record = r
        .handle
        .request(|reply| Command::SetFit {
            forward: fit.forward.coefficients.clone(),
            backward: fit.backward.coefficients.clone(),
            lock: true,
            reply,
        })
        .await
        .unwrap();
    assert!(record.locked);
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    assert_eq!(ended(&mut events, &job.id).await, JobState::Done);
    // The shipped limit cut nothing here: it bounds faults, not the scheme.
    assert_eq!(r.handle.status().slew_limited_samples, 0);
    let (_, seen) = r.shut_down().await;
    assert_steps_within(&seen.lock().unwrap(), max_step);

    // A cancel and a shutdown, each in the middle of a frame, park. 64 lines: they
    // land mid-frame however late they come. A 2 µm line drives the scanner between
    // about 64 and 85 V, above the 20 V from which the park is judged, wherever in a
    // line they land (the default 18 µm line passes 10 V at every line's end, where a
    // block may end).
    let r = rig_with(SLEW_V_PER_S, |s| {
        s.lines = 64;
        s.range_um = 2.0;
    });
    let mut events = r.handle.events();
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    loop {
        let e = events.recv().await.unwrap();
        if e.status
            .job
            .as_ref()
            .is_some_and(|j| matches!(j.phase, Phase::Line { .. }))
        {
            break;
        }
    }
    // The prescan is done: its PID may have had a sample cut (a sensor-noise spike
    // through its derivative, about one in 10^5 samples: deploy/postfitd.toml); the
    // lines, the cancel and its park must have none.
    let cut_before_lines = r.handle.status().slew_limited_samples;
    r.handle
        .request(|reply| Command::CancelJob(job.id.clone(), reply))
        .await
        .unwrap();
    assert_eq!(ended(&mut events, &job.id).await, JobState::Cancelled);
    assert_eq!(
        r.handle.status().slew_limited_samples,
        cut_before_lines,
        "the lines or the park were cut"
    );
    let after_cancel = *r.seen.lock().unwrap().drives_v.last().unwrap();
    assert!(
        after_cancel.abs() < 1e-9,
        "the cancel parked at 0 V: {after_cancel}"
    );
    // A shutdown in the middle of a frame parks too.
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    loop {
        let e = events.recv().await.unwrap();
        if e.status
            .job
            .as_ref()
            .is_some_and(|j| j.id == job.id && matches!(j.phase, Phase::Line { .. }))
        {
            break;
        }
    }
    let parks_from = r.seen.lock().unwrap().drives_v.len();
    let (final_v, seen) = r.shut_down().await;
    assert_eq!(final_v, 0.0);
    let seen = seen.lock().unwrap();
    assert_steps_within(&seen, max_step);
    // The park after shutdown falls at no more than the park rate (0.003 V a sample),
    // and reaches rest.
    let park = &seen.drives_v[parks_from..];
    let park_start = park
        .iter()
        .rposition(|&v| v > 20.0)
        .expect("the park starts from a line, above 20 V");
    let ramp = &park[park_start..];
    let steepest = ramp
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    assert!(
        steepest <= PARK_V_PER_S / RATE_HZ * (1.0 + 1e-6),
        "park step {steepest} V"
    );
    assert_eq!(*ramp.last().unwrap(), 0.0);
}

#[tokio::test]
async fn a_tight_slew_limit_cuts_the_pid_steps_and_is_counted() {
    // 20 000 V/s is 0.2 V a sample: the high-gain PID's noisy steps exceed it, so the
    // limiter acts (and the status counts it) while no step passes it.
    let r = rig(TIGHT_V_PER_S);
    let max_step = TIGHT_V_PER_S / RATE_HZ;
    let mut events = r.handle.events();
    let job = r.handle.request(Command::StartPrescan).await.unwrap();
    // A prescan whose drive was cut is no basis for a fit: it faults, naming the limit.
    assert_eq!(ended(&mut events, &job.id).await, JobState::Failed);
    let status = r.handle.status();
    assert!(status.slew_limited_samples > 0);
    assert!(status.fit.is_none());
    let reason = &status.fault.as_ref().expect("a fault").reason;
    assert!(reason.contains("max_slew_v_per_s"), "{reason}");
    let max_seen = r.seen.lock().unwrap().max_step_v;
    assert!(max_seen <= max_step * (1.0 + 1e-9), "{max_seen}");
    r.shutdown.cancel();
    drop(r.handle);
    tokio::task::spawn_blocking(move || r.thread.join())
        .await
        .unwrap()
        .unwrap();
}
