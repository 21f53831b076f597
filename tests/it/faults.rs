//! Faults fail safe (issue 4.2), injected through SimulatorService: the prescan-failure
//! policy, the fit-quality gates, a stuck drive in refinement, severities and
//! ClearFault, and a panicking device thread.

use crate::common;

use common::{TestDaemon, run_job, small, wait_job};
use postfit::api::pb;
use postfit::device::PrescanFailure;
use tonic::Code;
use tonic::transport::Channel;

type Scanner = pb::scanner_service_client::ScannerServiceClient<Channel>;
type Sim = pb::simulator_service_client::SimulatorServiceClient<Channel>;

async fn inject(sim: &mut Sim, fault: pb::SimFault, at_phase: &str) {
    sim.inject_fault(pb::InjectFaultRequest {
        fault: fault as i32,
        at_phase: at_phase.into(),
        ..Default::default()
    })
    .await
    .unwrap();
}

async fn status(c: &mut Scanner) -> pb::Status {
    c.get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner()
}

async fn fit(c: &mut Scanner) -> Option<pb::Fit> {
    c.get_fit(pb::GetFitRequest {})
        .await
        .ok()
        .map(|r| r.into_inner())
}

/// The health of the scanner service, which must equal the server's overall health
/// (what probes without a service name ask).
async fn health(channel: Channel) -> i32 {
    let mut h = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut ask = async |service: &str| {
        h.check(tonic_health::pb::HealthCheckRequest {
            service: service.into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status
    };
    let (scanner, overall) = (ask("postfit.v1.ScannerService").await, ask("").await);
    assert_eq!(scanner, overall, "the overall health follows the scanner's");
    scanner
}

const SERVING: i32 = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
const NOT_SERVING: i32 = tonic_health::pb::health_check_response::ServingStatus::NotServing as i32;

#[tokio::test]
async fn a_failed_prescan_aborts_the_frame_keeps_the_good_fit_until_clear_fault() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    let good = run_job(&mut c, true).await;
    assert_eq!(good.state, pb::JobState::Done as i32);
    let good_fit = fit(&mut c).await.unwrap();
    for (fault, words) in [
        (pb::SimFault::SensorDropout, "dropout"),
        (pb::SimFault::SensorSaturation, "tracking"),
    ] {
        inject(&mut sim, fault, "").await;
        let job = run_job(&mut c, true).await;
        assert_eq!(job.state, pb::JobState::Failed as i32, "{fault:?}");
        assert!(job.error.contains(words), "{fault:?}: {}", job.error);
        assert!(job.frame_id.is_empty(), "no frame was made");
        let s = status(&mut c).await;
        assert_eq!(s.state, pb::ScannerState::Fault as i32);
        let f = s.fault.unwrap();
        assert_eq!(f.severity, pb::FaultSeverity::Error as i32);
        assert_eq!(f.job_id, job.id);
        assert_eq!(
            fit(&mut c).await.unwrap(),
            good_fit,
            "the last good fit stays"
        );
        assert_eq!(health(d.channel().await).await, NOT_SERVING);
        // Frames are refused in fault.
        let refused = c
            .start_frame(pb::StartFrameRequest::default())
            .await
            .unwrap_err();
        assert_eq!(refused.code(), Code::FailedPrecondition);
        assert!(refused.message().contains("fault"), "{}", refused.message());
        inject(&mut sim, pb::SimFault::None, "").await;
        // The operator fixed the sensor and clears the fault.
        let after = c
            .clear_fault(pb::ClearFaultRequest::default())
            .await
            .unwrap()
            .into_inner();
        assert_eq!(after.state, pb::ScannerState::Idle as i32);
        assert!(after.fault.is_none());
        assert_eq!(health(d.channel().await).await, SERVING);
    }
    let frames = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(frames.frames.len(), 1, "only the good frame is stored");
    assert_eq!(run_job(&mut c, true).await.state, pb::JobState::Done as i32);
    d.stop().await;
}

#[tokio::test]
async fn under_use_last_good_fit_the_frame_is_taken_with_a_warning() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.faults.prescan_failure = PrescanFailure::UseLastGoodFit;
    })
    .await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    assert_eq!(run_job(&mut c, true).await.state, pb::JobState::Done as i32);
    let good_fit = fit(&mut c).await.unwrap();
    inject(&mut sim, pb::SimFault::SensorDropout, "").await;
    let job = run_job(&mut c, true).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    let frame = c
        .get_frame(pb::GetFrameRequest {
            id: job.frame_id.clone(),
            include_pixels: false,
        })
        .await
        .unwrap()
        .into_inner();
    // The fallback, and (the sensor having failed) the lines taken unmonitored.
    assert_eq!(frame.warnings.len(), 2, "{:?}", frame.warnings);
    assert!(
        frame.warnings[1].contains("not monitored"),
        "{}",
        frame.warnings[1]
    );
    assert!(frame.monitor_error_pct.is_empty());
    assert!(
        frame.warnings[0].contains("last good fit"),
        "{}",
        frame.warnings[0]
    );
    assert!(
        frame.warnings[0].contains("dropout"),
        "{}",
        frame.warnings[0]
    );
    assert!(frame.prescan_id.is_empty(), "no prescan of its own");
    let used = frame.fit.unwrap();
    assert_eq!(used.forward, good_fit.forward);
    assert_eq!(used.backward, good_fit.backward);
    let s = status(&mut c).await;
    assert_eq!(s.state, pb::ScannerState::Fault as i32);
    assert_eq!(s.fault.unwrap().severity, pb::FaultSeverity::Warning as i32);
    // Degraded, frames go on: a probe must not take the instrument out.
    assert_eq!(health(d.channel().await).await, SERVING);
    // The sensor recovers: the next frame's prescan succeeds and clears the warning.
    inject(&mut sim, pb::SimFault::None, "").await;
    let job = run_job(&mut c, true).await;
    assert_eq!(job.state, pb::JobState::Done as i32);
    assert_eq!(status(&mut c).await.state, pb::ScannerState::Idle as i32);
    assert_eq!(health(d.channel().await).await, SERVING);
    d.stop().await;
}

#[tokio::test]
async fn the_fit_quality_gates_reject_a_fit_above_their_thresholds() {
    // Thresholds below what a healthy scanner gives: the gate must trip.
    for (gate, words) in [("residual", "quality gate"), ("tracking", "tracking error")] {
        let d = TestDaemon::start(|raw| {
            small(raw);
            match gate {
                "residual" => raw.faults.max_fit_residual_v = 1e-6,
                _ => raw.faults.max_tracking_error_pct = 1e-4,
            }
        })
        .await;
        let mut c = d.scanner().await;
        let job = run_job(&mut c, false).await;
        assert_eq!(job.state, pb::JobState::Failed as i32, "{gate}");
        assert!(job.error.contains(words), "{gate}: {}", job.error);
        assert!(
            fit(&mut c).await.is_none(),
            "{gate}: no fit went into force"
        );
        assert_eq!(
            status(&mut c).await.fault.unwrap().severity,
            pb::FaultSeverity::Error as i32
        );
        d.stop().await;
    }
    // At the shipped thresholds the same prescan passes (the gate is not always shut).
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    assert_eq!(
        run_job(&mut c, false).await.state,
        pb::JobState::Done as i32
    );
    let r = fit(&mut c).await.unwrap().residual.unwrap();
    assert!(r.forward_rms_v < 2.0 && r.backward_rms_v < 2.0, "{r:?}");
    d.stop().await;
}

#[tokio::test]
async fn a_drive_that_sticks_during_refinement_is_detected() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    assert_eq!(
        run_job(&mut c, false).await.state,
        pb::JobState::Done as i32
    );
    let good_fit = fit(&mut c).await.unwrap();
    inject(&mut sim, pb::SimFault::StuckDrive, "refine").await;
    let job = run_job(&mut c, false).await;
    assert_eq!(job.state, pb::JobState::Failed as i32);
    assert!(job.error.contains("refinement"), "{}", job.error);
    assert_eq!(fit(&mut c).await.unwrap(), good_fit);
    assert_eq!(status(&mut c).await.state, pb::ScannerState::Fault as i32);
    d.stop().await;
}

#[tokio::test]
async fn a_panic_in_the_device_thread_is_a_critical_fault_and_commands_answer_unavailable() {
    // Kept up after the fault (not the default): what a client sees meanwhile.
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.faults.exit_on_critical = false;
    })
    .await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    let mut events = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    inject(&mut sim, pb::SimFault::DevicePanic, "line").await;
    let job = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap()
        .into_inner();
    let ended = wait_job(&mut events, &job.id).await;
    assert_eq!(ended.state, pb::JobState::Failed as i32);
    assert!(ended.error.contains("panicked"), "{}", ended.error);
    let s = status(&mut c).await;
    assert_eq!(s.state, pb::ScannerState::Fault as i32);
    let f = s.fault.unwrap();
    assert_eq!(f.severity, pb::FaultSeverity::Critical as i32);
    assert!(f.reason.contains("restart"), "{}", f.reason);
    assert_eq!(health(d.channel().await).await, NOT_SERVING);
    // Every command answers at once, UNAVAILABLE; reads still answer.
    for err in [
        c.start_frame(pb::StartFrameRequest::default())
            .await
            .unwrap_err(),
        c.start_prescan(pb::StartPrescanRequest::default())
            .await
            .unwrap_err(),
        c.clear_fault(pb::ClearFaultRequest::default())
            .await
            .unwrap_err(),
        sim.set_drift(pb::SetDriftRequest::default())
            .await
            .unwrap_err(),
    ] {
        assert_eq!(err.code(), Code::Unavailable, "{}", err.message());
    }
    let job_after = c
        .get_job(pb::GetJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(job_after.state, pb::JobState::Failed as i32);
    // The daemon still stops in order; the supervisor parked the scanner.
    let report = d.stop().await;
    assert_eq!(report.final_drive_v, 0.0);
    assert_eq!(report.critical, None, "stopped by the caller");
}

#[tokio::test]
async fn by_default_a_critical_fault_stops_the_daemon_after_parking_so_that_it_is_restarted() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    inject(&mut sim, pb::SimFault::DevicePanic, "line").await;
    c.start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap();
    // Nobody cancels it: the daemon stops by itself, the scanner parked at rest.
    let report = d.stopped_by_itself().await;
    assert_eq!(report.final_drive_v, 0.0);
    let reason = report.critical.expect("stopped for the CRITICAL fault");
    assert!(reason.contains("panicked"), "{reason}");
}

#[tokio::test]
async fn under_use_last_good_fit_an_error_fault_still_refuses_a_frame_that_would_not_prescan() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.faults.prescan_failure = PrescanFailure::UseLastGoodFit;
    })
    .await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    assert_eq!(run_job(&mut c, true).await.state, pb::JobState::Done as i32);
    inject(&mut sim, pb::SimFault::StuckDrive, "").await;
    assert_eq!(
        run_job(&mut c, false).await.state,
        pb::JobState::Failed as i32
    );
    assert_eq!(
        status(&mut c).await.fault.unwrap().severity,
        pb::FaultSeverity::Error as i32
    );
    // A frame that would image on the old fit without checking the scanner: refused.
    c.update_scan_settings(pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            refit_policy: pb::RefitPolicy::Never as i32,
            ..Default::default()
        }),
        ..Default::default()
    })
    .await
    .unwrap();
    let refused = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::FailedPrecondition);
    // One that prescans first may go: it falls back to the last good fit, with a warning.
    c.update_scan_settings(pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            refit_policy: pb::RefitPolicy::BeforeEveryFrame as i32,
            ..Default::default()
        }),
        ..Default::default()
    })
    .await
    .unwrap();
    let job = run_job(&mut c, true).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    let frame = c
        .get_frame(pb::GetFrameRequest {
            id: job.frame_id,
            include_pixels: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(
        frame.warnings.iter().any(|w| w.contains("last good fit")),
        "{:?}",
        frame.warnings
    );
    d.stop().await;
}

#[tokio::test]
async fn at_phase_names_a_phase_or_is_refused_naming_the_field() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    for bad in ["scanning", "line x", "prescan 0", "fit 2", "lin"] {
        let err = sim
            .inject_fault(pb::InjectFaultRequest {
                fault: pb::SimFault::SensorDropout as i32,
                at_phase: bad.into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{bad}");
        assert!(err.message().starts_with("at_phase: "), "{}", err.message());
        assert!(err.message().contains("lead-in"), "{}", err.message());
    }
    // Nothing was armed: a prescan runs clean.
    assert_eq!(
        run_job(&mut c, false).await.state,
        pb::JobState::Done as i32
    );
    // One line by number ("line 3", "line 3/8": the count is what the status
    // shows): the driver panics as the frame enters its third line, and the failed
    // job's record shows where it was.
    inject(&mut sim, pb::SimFault::DevicePanic, "line 3/8").await;
    let mut events = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let job = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap()
        .into_inner();
    let ended = wait_job(&mut events, &job.id).await;
    assert_eq!(ended.state, pb::JobState::Failed as i32);
    assert!(ended.error.contains("panicked"), "{}", ended.error);
    assert_eq!(ended.phase, "line 3/8");
    d.stop().await;
}

/// Every kind of fault, armed for every phase a frame job passes, fires there and
/// leaves the scanner failed safe: an ERROR (or, for the panic, CRITICAL) fault with
/// health NOT_SERVING, never a DONE job on a scanner that silently failed (a stuck
/// drive armed at `saving` once gave DONE, IDLE and SERVING). `parking` fires on a
/// job that parks (one cancelled mid-lines), and its park is verified.
#[tokio::test]
async fn every_fault_kind_fires_in_every_phase_and_fails_safe() {
    let kinds = [
        pb::SimFault::SensorDropout,
        pb::SimFault::SensorSaturation,
        pb::SimFault::StuckDrive,
    ];
    let phases = [
        "starting", "approach", "prescan", "fit", "refine", "lead-in", "line", "line 3/8", "saving",
    ];
    let mut failures = Vec::new();
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    for kind in kinds {
        for phase in phases {
            // A healthy scanner, no fault.
            inject(&mut sim, pb::SimFault::None, "").await;
            c.clear_fault(pb::ClearFaultRequest::default()).await.ok();
            inject(&mut sim, kind, phase).await;
            let job = run_job(&mut c, true).await;
            let s = status(&mut c).await;
            let fault = s.fault.clone().unwrap_or_default();
            let safe = fault.severity >= pb::FaultSeverity::Error as i32
                && s.state == pb::ScannerState::Fault as i32
                && health(d.channel().await).await == NOT_SERVING;
            if !safe || fault.reason.contains("did not fire") {
                failures.push(format!(
                    "{kind:?} at {phase}: job {:?} ({}), state {:?}, fault {:?}",
                    pb::JobState::try_from(job.state),
                    job.error,
                    pb::ScannerState::try_from(s.state),
                    fault.reason
                ));
            }
        }
    }
    d.stop().await;
    // Parking: a frame cancelled mid-lines parks; a stuck drive armed for it is seen.
    // (4096 lines: the cancel comes long before the frame's end, however loaded the
    // machine; at 512, a cancel 1.3 s late found the frame done. A 2 µm line at the
    // default offset, 14.1 µm, drives the scanner between about 65 and 85 V; the rest,
    // 10 V, lies far outside: wherever in a line the cancel lands, the park moves
    // at least 10 µm and is checked. A park shorter than the check's least move, 2 µm,
    // is not checked, by design. The default 18 µm line sweeps 5 to 145 V, across
    // any rest inside the amplifier's range: at a rest of 100 V, then 50 V, a cancel
    // that landed where the line's drive passed the rest asked for a park too short
    // to be checked, and the case passed or failed with the timing.)
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.lines = 4096;
        raw.scan.range_um = 2.0;
        raw.device.rest_v = 10.0;
    })
    .await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    inject(&mut sim, pb::SimFault::StuckDrive, "parking").await;
    let mut events = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let job = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap()
        .into_inner();
    let mut lines = c
        .watch_frame(pb::WatchFrameRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    lines.message().await.unwrap().expect("a first line");
    c.cancel_job(pb::CancelJobRequest {
        id: job.id.clone(),
        ..Default::default()
    })
    .await
    .unwrap();
    let ended = wait_job(&mut events, &job.id).await;
    assert_eq!(ended.state, pb::JobState::Cancelled as i32);
    let s = status(&mut c).await;
    let reason = s.fault.map(|f| f.reason).unwrap_or_default();
    if !reason.contains("did not follow the park") {
        failures.push(format!("StuckDrive at parking: fault {reason:?}"));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    d.stop().await;
}

/// A fault armed for a phase the next job does not reach is reported as unfired when
/// that job ends (a WARNING naming it), and disarmed: it does not wait for a later,
/// longer job.
#[tokio::test]
async fn a_fault_armed_for_a_phase_the_job_does_not_reach_is_reported_unfired() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    inject(&mut sim, pb::SimFault::StuckDrive, "line 99").await;
    let job = run_job(&mut c, true).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    let fault = status(&mut c).await.fault.expect("reported");
    assert_eq!(fault.severity, pb::FaultSeverity::Warning as i32);
    assert!(
        fault.reason.contains("did not fire") && fault.reason.contains("line 99"),
        "{}",
        fault.reason
    );
    // Disarmed: the next frame is clean.
    c.clear_fault(pb::ClearFaultRequest::default())
        .await
        .unwrap();
    assert_eq!(run_job(&mut c, true).await.state, pb::JobState::Done as i32);
    assert!(status(&mut c).await.fault.is_none());
    // `line i/n` with i > n, or n = 0, is refused.
    for bad in ["line 5/0", "line 3/2"] {
        let err = sim
            .inject_fault(pb::InjectFaultRequest {
                fault: pb::SimFault::StuckDrive as i32,
                at_phase: bad.into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{bad}");
    }
    d.stop().await;
}

/// A panic armed for `saving` fires there (at the first sample after the save: the
/// check that the scanner still follows), a CRITICAL fault like a panic anywhere.
#[tokio::test]
async fn a_panic_armed_for_saving_fires() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.faults.exit_on_critical = false;
    })
    .await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    inject(&mut sim, pb::SimFault::DevicePanic, "saving").await;
    let job = run_job(&mut c, true).await;
    assert_eq!(job.state, pb::JobState::Failed as i32, "{}", job.error);
    assert!(job.error.contains("panicked"), "{}", job.error);
    let fault = status(&mut c).await.fault.expect("a fault");
    assert_eq!(fault.severity, pb::FaultSeverity::Critical as i32);
    d.stop().await;
}
