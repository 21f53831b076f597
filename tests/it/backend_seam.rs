//! The scanner seam as streaming hardware meets it: a backend with no host loop that
//! runs the loop itself ([`TrackingScanner`]), blocks queued ahead, and block bounds
//! the device must keep. The device thread runs alone on the virtual clock over the
//! recording backend, which refuses (and records) every call that breaks the
//! contract of the DeviceInfo it reports.

use postfit::device::{
    self, ClockKind, Command, DeviceConfig, DeviceEvent, DeviceInfo, EventKind, JobState,
    RecordingScanner, Scanner, SimulatedScanner, TrackingScanner,
};
use postfit_core::physics::ScannerParams;
use postfit_core::scan::{DriveMode, ScanSettings};
use rand::{RngExt, SeedableRng};
use tokio::sync::broadcast::Receiver;

use crate::device_thread::{Rig, rig_on};

/// A short frame: 4 lines of 32 pixels at 10 lines/s.
fn config(block_samples: usize) -> DeviceConfig {
    DeviceConfig {
        clock: ClockKind::Virtual,
        block_samples,
        settings: ScanSettings {
            pixels: 32,
            lines: 4,
            line_rate_hz: 10.0,
            ..ScanSettings::default()
        },
        ..DeviceConfig::default()
    }
}

fn simulator() -> Box<dyn Scanner> {
    Box::new(SimulatedScanner::new(&ScannerParams::default(), 11).unwrap())
}

/// Runs `command` as a job on `r` to its end; its last event.
async fn job(r: &Rig, command: fn(Reply) -> Command) -> DeviceEvent {
    let mut events = r.handle.events();
    let job = r.handle.request(command).await.unwrap();
    follow(&mut events, &job.id).await
}

async fn follow(events: &mut Receiver<DeviceEvent>, id: &str) -> DeviceEvent {
    loop {
        let e = events.recv().await.unwrap();
        if e.kind == EventKind::JobEnded && e.status.job.as_ref().is_some_and(|j| j.id == id) {
            return e;
        }
    }
}

/// What a job command answers on.
type Reply = tokio::sync::oneshot::Sender<Result<device::JobInfo, device::DeviceError>>;

fn state(e: &DeviceEvent) -> (JobState, Option<String>) {
    let job = e.status.job.as_ref().unwrap();
    (job.state, job.error.clone())
}

/// A prescan, a postfit frame and a closed-loop frame; each must end DONE.
async fn run_jobs(r: &Rig) {
    let commands: [fn(Reply) -> Command; 4] = [
        Command::StartPrescan,
        Command::StartFrame,
        |reply| Command::StartFrameIn(DriveMode::ClosedLoop, reply),
        |reply| Command::StartFrameIn(DriveMode::OpenLoop, reply),
    ];
    for command in commands {
        let end = job(r, command).await;
        assert_eq!(state(&end).0, JobState::Done, "{:?}", state(&end));
    }
}

/// The oracle: the loop run on the backend's side, with the gains and timing the
/// device hands over, applies the very drive the host's loop applies, sample for
/// sample: the approach, the prescan (whose fit is then the same, coefficient for
/// coefficient), the refinement, and a closed-loop frame. Same simulator, same seed.
#[tokio::test]
async fn the_backends_loop_applies_the_drive_the_hosts_loop_applies_sample_for_sample() {
    let host = rig_on(RecordingScanner::new(simulator()), config(1000));
    assert!(host.handle.status().device.closed_loop);
    run_jobs(&host).await;
    let beside = TrackingScanner::new(simulator(), 1, 1).unwrap();
    let side = rig_on(RecordingScanner::new(Box::new(beside)), config(1000));
    let info = side.handle.status().device.clone();
    assert!(!info.closed_loop && info.tracking, "{info:?}");
    run_jobs(&side).await;
    let (fit_host, fit_side) = (
        host.handle.status().fit.clone().unwrap().fit,
        side.handle.status().fit.clone().unwrap().fit,
    );
    assert_eq!(fit_host, fit_side);
    {
        let (h, s) = (host.record.lock().unwrap(), side.record.lock().unwrap());
        assert!(h.violations.is_empty() && s.violations.is_empty());
        // The host closed its loops one sample at a time; the other went through
        // tracking streams, and never a host-loop sample.
        assert_eq!(h.streams.1, 0);
        assert!(s.streams.1 >= 4, "{:?}", s.streams);
        assert_eq!(h.drives_v.len(), s.drives_v.len());
        let first_difference = h
            .drives_v
            .iter()
            .zip(&s.drives_v)
            .position(|(a, b)| a.to_bits() != b.to_bits());
        assert_eq!(first_difference, None, "the drives part");
    }
    host.stop().await;
    side.stop().await;
}

/// The block-bounds property: over backends of many shapes (blocks queued ahead,
/// least and most block, the device's own block length, seeded), no call breaks the
/// contract through a prescan, a postfit, a closed-loop and an open-loop frame and
/// the park: every block within the bounds, never more queued than declared, and
/// the queue used to its depth.
#[tokio::test]
async fn no_call_breaks_the_backends_block_bounds_or_its_queue() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(20);
    for case in 0..6 {
        let queue = rng.random_range(1..=6usize);
        let least = if case == 0 {
            1
        } else {
            rng.random_range(2..=400usize)
        };
        let most = rng.random_range(least.max(50)..=4000);
        let block = rng.random_range(1..=3000usize);
        let beside = TrackingScanner::new(simulator(), queue, least).unwrap();
        let info = DeviceInfo {
            max_block_samples: most,
            ..beside.info()
        };
        let r = rig_on(
            RecordingScanner::new(Box::new(beside)).with_info(info),
            config(block),
        );
        run_jobs(&r).await;
        let shape = format!("queue {queue}, blocks {least}..={most}, device block {block}");
        // The park at the end too.
        let record = r.record.clone();
        r.stop().await;
        let record = record.lock().unwrap();
        assert!(
            record.violations.is_empty(),
            "{shape}: {:?}",
            record.violations
        );
        assert!(
            record.smallest_block >= least,
            "{shape}: {}",
            record.smallest_block
        );
        assert!(
            record.largest_block <= most,
            "{shape}: {}",
            record.largest_block
        );
        assert_eq!(record.deepest_queue, queue, "{shape}");
        assert!(record.streams.1 >= 4, "{shape}: {:?}", record.streams);
    }
}

/// A frame cancelled mid-line on a backend with blocks queued ahead: the hardware
/// plays what it was given, so the device collects those blocks before it stops the
/// stream, and the park starts from the drive the hardware holds. Before, the park
/// started from the last drive collected, three blocks behind: a step of tens of
/// volts at the amplifier.
#[tokio::test]
async fn a_cancel_with_blocks_queued_parks_from_the_drive_the_hardware_holds() {
    let beside = TrackingScanner::new(simulator(), 4, 1).unwrap();
    // 64 lines: the cancel lands mid-frame however late it comes (on 4 lines, a
    // cancel delayed by a loaded machine found the frame done).
    let mut settings = config(1000);
    settings.settings.lines = 64;
    let r = rig_on(RecordingScanner::new(Box::new(beside)), settings);
    let mut events = r.handle.events();
    let job = r.handle.request(Command::StartFrame).await.unwrap();
    loop {
        let e = events.recv().await.unwrap();
        let Some(j) = e.status.job.as_ref().filter(|j| j.id == job.id) else {
            continue;
        };
        // At least the second line (progress events may step over one).
        if matches!(j.phase, device::Phase::Line { line, .. } if line >= 2) {
            break;
        }
    }
    let in_lines = r.record.lock().unwrap().drives_v.len() - 1000;
    let id = job.id.clone();
    r.handle
        .request(|reply| Command::CancelJob(id, reply))
        .await
        .unwrap();
    let end = follow(&mut events, &job.id).await;
    assert_eq!(state(&end).0, JobState::Cancelled);
    let record = r.record.clone();
    r.stop().await;
    let record = record.lock().unwrap();
    assert!(record.violations.is_empty(), "{:?}", record.violations);
    // Lines and ramps step by well under a volt a sample here (the prescan's PID
    // does not, and is left out); a park from a stale drive would not.
    // From a line before the cancel to the end: the lines, the cancel, the park.
    let steepest = record.drives_v[in_lines..]
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    assert!(steepest < 1.0, "a step of {steepest} V");
    assert_eq!(*record.drives_v.last().unwrap(), 0.0, "parked at rest");
}
