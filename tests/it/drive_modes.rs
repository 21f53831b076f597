//! The three drive modes through the daemon (the paper's Fig. 5 in small), the
//! image-quality truth of each, and the sensor read while imaging: a frame whose drive
//! stops following fails, naming where.
//!
//! Oracles: the paper's claims (open loop distorted by ≥ 5 %, closed loop undistorted
//! but noisy, postfit undistorted and sharp), the documented fields of each mode (no
//! prescan or fit outside postfit), and the spec'd error codes.

use tonic::transport::Channel;

use crate::common::{self, TestDaemon, run_frame_in};
use postfit::api::pb;
use postfit::api::pb::scanner_service_client::ScannerServiceClient;
use postfit::config::RawSettings;

type Scanner = ScannerServiceClient<Channel>;

/// The Fig. 5 sample (`postfit-sim fig5`): fine ridges 50 nm wide every 150 nm, at
/// 2048 pixels over 18 µm (8.8 nm a pixel: resolved), 6 lines at 10 lines/s: every
/// mode in well under a second. In y where `postfit-sim fig5` takes it: its 6 lines,
/// 3 µm apart, run over the squares (at y = 0 they would all fall on the squares'
/// edges, y = ±1.5, ±4.5, ±7.5 µm, and image nothing).
fn fig5_small(raw: &mut RawSettings) {
    // `postfit_sim::fig5::Y_OFFSET_UM`.
    raw.scan.y_offset_um = -0.9;
    raw.simulator.grating.fine_pitch_um = 0.15;
    raw.simulator.grating.fine_width_um = 0.05;
    raw.scan.pixels = 2048;
    raw.scan.lines = 6;
    raw.scan.line_rate_hz = 10.0;
    raw.scan.refine_iterations = 2;
}

async fn get(c: &mut Scanner, id: &str) -> pb::Frame {
    c.get_frame(pb::GetFrameRequest {
        id: id.into(),
        include_pixels: false,
    })
    .await
    .unwrap()
    .into_inner()
}

#[tokio::test]
async fn each_mode_images_as_the_paper_says_and_records_its_mode() {
    let d = TestDaemon::start(fig5_small).await;
    let mut c = d.scanner().await;
    let mut frames = Vec::new();
    for mode in [
        pb::DriveMode::OpenLoop,
        pb::DriveMode::ClosedLoop,
        pb::DriveMode::Postfit,
    ] {
        let job = run_frame_in(&mut c, mode).await;
        assert_eq!(
            job.state,
            pb::JobState::Done as i32,
            "{mode:?}: {}",
            job.error
        );
        let frame = get(&mut c, &job.frame_id).await;
        assert_eq!(frame.drive_mode, mode as i32);
        assert_eq!(
            frame.settings.as_ref().unwrap().drive_mode,
            mode as i32,
            "the settings a frame records are the ones it was taken with"
        );
        frames.push(frame);
    }
    let [open, closed, postfit] = [&frames[0], &frames[1], &frames[2]];
    let truth = |f: &pb::Frame| f.truth.unwrap();
    // Only postfit prescans and fits.
    assert!(open.fit.is_none() && open.prescan_id.is_empty());
    assert!(closed.fit.is_none() && closed.prescan_id.is_empty());
    assert!(postfit.fit.is_some() && !postfit.prescan_id.is_empty());
    // Open loop: distorted (the paper's elongated squares), and the monitored sensor
    // says so in a warning.
    assert!(truth(open).max_error_pct >= 5.0, "{:?}", truth(open));
    assert!(
        open.warnings
            .iter()
            .any(|w| w.contains("monitored tracking error")),
        "{:?}",
        open.warnings
    );
    assert_eq!(open.monitor_error_pct.len(), 6);
    let worst_open = open.monitor_error_pct.iter().copied().fold(0.0, f64::max);
    assert!(worst_open > 1.0, "{worst_open}");
    // Closed loop: undistorted but noisy, and its fine features blurred.
    assert!(truth(closed).rms_error_pct <= 0.5, "{:?}", truth(closed));
    assert!(
        truth(closed).noise_rms_nm >= 30.0 * truth(postfit).noise_rms_nm,
        "closed {:?} vs postfit {:?}",
        truth(closed),
        truth(postfit)
    );
    // Postfit: undistorted and sharp; its monitored lines agree.
    assert!(truth(postfit).rms_error_pct <= 0.5, "{:?}", truth(postfit));
    let contrast = |f: &pb::Frame| truth(f).fine_contrast_ratio.expect("resolved at 17.6 nm");
    assert!(
        contrast(postfit) > contrast(closed) + 0.1,
        "postfit {} vs closed {}: {:?} / {:?} / {:?}",
        contrast(postfit),
        contrast(closed),
        truth(open),
        truth(closed),
        truth(postfit)
    );
    assert!(contrast(open) > contrast(closed), "open loop is sharp");
    assert!(postfit.warnings.is_empty(), "{:?}", postfit.warnings);
    let worst_postfit = postfit
        .monitor_error_pct
        .iter()
        .copied()
        .fold(0.0, f64::max);
    assert!(worst_postfit < 1.0, "{worst_postfit}");
    assert!(
        truth(postfit).height_rms_error_nm.unwrap() < truth(open).height_rms_error_nm.unwrap(),
        "the distorted image is further from the ideal"
    );
    // ListFrames shows each frame's mode, newest first.
    let listed = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .unwrap()
        .into_inner();
    let modes: Vec<i32> = listed.frames.iter().map(|f| f.drive_mode).collect();
    assert_eq!(
        modes,
        [
            pb::DriveMode::Postfit as i32,
            pb::DriveMode::ClosedLoop as i32,
            pb::DriveMode::OpenLoop as i32
        ]
    );
    // The GSF title names the mode.
    let gsf = std::fs::read(d.data_dir.join(&open.files[0])).unwrap();
    let header = String::from_utf8_lossy(&gsf[..gsf.len().min(2000)]).into_owned();
    assert!(
        header.contains("Title = Topography (trace, open_loop)"),
        "{header}"
    );
    assert!(header.contains("DriveMode = open_loop"), "{header}");
    d.stop().await;
}

#[tokio::test]
async fn the_settings_mode_is_used_and_an_unknown_mode_is_refused() {
    let d = TestDaemon::start(common::small).await;
    let mut c = d.scanner().await;
    let set = |mode: i32| pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            drive_mode: mode,
            ..Default::default()
        }),
        lease_id: String::new(),
    };
    let refused = c.update_scan_settings(set(7)).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument);
    assert!(
        refused.message().starts_with("settings.drive_mode"),
        "{}",
        refused.message()
    );
    let refused = c
        .start_frame(pb::StartFrameRequest {
            drive_mode: 9,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), tonic::Code::InvalidArgument);
    assert!(
        refused.message().starts_with("drive_mode"),
        "{}",
        refused.message()
    );
    let s = c
        .update_scan_settings(set(pb::DriveMode::OpenLoop as i32))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.drive_mode, pb::DriveMode::OpenLoop as i32);
    // UNSPECIFIED keeps it (as every unset field does).
    let s = c.update_scan_settings(set(0)).await.unwrap().into_inner();
    assert_eq!(s.drive_mode, pb::DriveMode::OpenLoop as i32);
    let job = common::run_job(&mut c, true).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    assert!(
        job.prescan_id.is_empty(),
        "an open-loop frame does not prescan"
    );
    assert_eq!(
        get(&mut c, &job.frame_id).await.drive_mode,
        pb::DriveMode::OpenLoop as i32
    );
    d.stop().await;
}

#[tokio::test]
async fn a_drive_stuck_during_the_lead_in_or_the_lines_fails_the_frame_naming_where() {
    let d = TestDaemon::start(common::small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    for (mode, at_phase, named) in [
        // The first frame's lead-in learns the drift's rate: RATE_LEAD_IN_LINES.
        (pb::DriveMode::Postfit, "lead-in", "lead-in cycle 1 of 4"),
        (pb::DriveMode::Postfit, "line 3", "line 3 of 8"),
        (pb::DriveMode::OpenLoop, "line 5", "line 5 of 8"),
        (pb::DriveMode::ClosedLoop, "line 2", "line 2 of 8"),
    ] {
        sim.inject_fault(pb::InjectFaultRequest {
            fault: pb::SimFault::StuckDrive as i32,
            at_phase: at_phase.into(),
            ..Default::default()
        })
        .await
        .unwrap();
        let job = run_frame_in(&mut c, mode).await;
        assert_eq!(
            job.state,
            pb::JobState::Failed as i32,
            "{mode:?} {at_phase}"
        );
        assert!(
            job.error.contains(named) && job.error.contains("stopped following"),
            "{mode:?} {at_phase}: {}",
            job.error
        );
        let status = c
            .get_status(pb::GetStatusRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(status.state, pb::ScannerState::Fault as i32);
        assert!(status.fault.is_some());
        // Heal the scanner: clear the simulator's fault, then the daemon's.
        sim.inject_fault(pb::InjectFaultRequest {
            fault: pb::SimFault::None as i32,
            ..Default::default()
        })
        .await
        .unwrap();
        c.clear_fault(pb::ClearFaultRequest::default())
            .await
            .unwrap();
    }
    d.stop().await;
}

#[tokio::test]
async fn with_monitoring_off_the_sensor_stays_off_and_nothing_is_monitored() {
    let d = TestDaemon::start(|raw| {
        common::small(raw);
        raw.scan.monitor_sensor = false;
    })
    .await;
    let mut c = d.scanner().await;
    let job = run_frame_in(&mut c, pb::DriveMode::OpenLoop).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    let frame = get(&mut c, &job.frame_id).await;
    assert!(frame.monitor_error_pct.is_empty());
    assert!(
        frame.warnings.iter().all(|w| !w.contains("monitored")),
        "{:?}",
        frame.warnings
    );
    // The documented limitation: a stuck drive then goes unnoticed by the daemon.
    d.stop().await;
}

#[tokio::test]
async fn the_smallest_range_is_a_job_that_ends() {
    // 10 nm (the documented minimum) at 10 lines/s: before the approach had a speed
    // floor, its device time grew as 1/range.
    let d = TestDaemon::start(|raw| {
        common::small(raw);
        raw.scan.range_um = postfit_core::scan::MIN_RANGE_UM;
    })
    .await;
    let mut c = d.scanner().await;
    for mode in [pb::DriveMode::OpenLoop, pb::DriveMode::Postfit] {
        let job = run_frame_in(&mut c, mode).await;
        assert!(
            job.state == pb::JobState::Done as i32 || job.state == pb::JobState::Failed as i32,
            "{mode:?}: {job:?}"
        );
        // The approach covers at most the stroke at ≥ 10 µm/s: ≤ 2 s of device time
        // before the lines (16 of them at 10 lines/s, plus lead-in and prescan).
        assert!(job.ended_device_s - job.started_device_s < 30.0, "{job:?}");
        c.clear_fault(pb::ClearFaultRequest::default()).await.ok();
    }
    d.stop().await;
}
