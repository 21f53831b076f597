//! A failed prescan is kept (issue 18, item 8): stored like a good one, with its
//! failure and what it had recorded up to it; the failed job names it; GetPrescan
//! serves it; the fit in force stays the last good one, across a restart too; and
//! the bound on stored prescans counts failed ones.
//!
//! The oracle for "what it had recorded" is where the fault was armed: a dropout
//! armed for `prescan 3` strikes as the third line of the prescan begins, so two
//! whole lines were recorded (the first dropped, one averaged) and the third was
//! cut short after at most a few samples; one armed for `approach` strikes before
//! the recording begins, so nothing was.

use std::num::NonZeroUsize;

use crate::common;

use common::{TestDaemon, run_job, small};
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

async fn prescan(c: &mut Scanner, id: &str) -> Result<pb::Prescan, Code> {
    c.get_prescan(pb::GetPrescanRequest { id: id.into() })
        .await
        .map(|r| r.into_inner())
        .map_err(|s| s.code())
}

async fn fit(c: &mut Scanner) -> pb::Fit {
    c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner()
}

/// A good prescan: its record and the fit it made.
async fn good_prescan(c: &mut Scanner) -> (pb::Prescan, pb::Fit) {
    let job = run_job(c, false).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    let p = prescan(c, &job.prescan_id).await.unwrap();
    assert_eq!(p.state, pb::PrescanState::Succeeded as i32);
    assert_eq!(p.failure, None);
    (p, fit(c).await)
}

/// The failed job's prescan, which it must name, and its failure.
async fn failed_prescan(c: &mut Scanner, job: &pb::Job) -> (pb::Prescan, pb::PrescanFailure) {
    assert_eq!(job.state, pb::JobState::Failed as i32, "{job:?}");
    assert!(
        job.prescan_id.starts_with("prescan-"),
        "the failed job names its prescan: {job:?}"
    );
    let p = prescan(c, &job.prescan_id).await.expect("kept");
    assert_eq!(p.id, job.prescan_id);
    assert_eq!(p.state, pb::PrescanState::Failed as i32);
    let f = p.failure.clone().expect("its failure");
    assert_eq!(f.message, job.error, "the failure is the job's error");
    (p, f)
}

/// The means of 500-sample blocks.
fn block_means(v: &[f64]) -> Vec<f64> {
    v.chunks(500)
        .map(|b| b.iter().sum::<f64>() / b.len() as f64)
        .collect()
}

#[tokio::test]
async fn a_prescan_that_loses_its_sensor_mid_recording_is_kept_with_the_lines_before() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    // No drift (warm-up, creep): the two prescans see the same scanner.
    sim.set_drift(pb::SetDriftRequest {
        enabled: false,
        ..Default::default()
    })
    .await
    .unwrap();
    let (good, good_fit) = good_prescan(&mut c).await;
    // The line's samples, from the good prescan of the same settings: 10 kHz ÷ 10
    // lines/s would be 10 000; the record says so independently of the failed one.
    let samples_per_line = 2 * good.forward_v.len() as u64;
    assert_eq!(samples_per_line, 10_000);
    let lines = good.settings.as_ref().unwrap().prescan_cycles.unwrap();
    assert_eq!(lines, 3);

    inject(&mut sim, pb::SimFault::SensorDropout, "prescan 3").await;
    let job = run_job(&mut c, false).await;
    let (p, f) = failed_prescan(&mut c, &job).await;
    assert_ne!(p.id, good.id);
    assert!(f.message.contains("dropout"), "{}", f.message);
    assert_eq!(f.check, pb::PrescanCheck::SensorDropout as i32);
    assert_eq!(f.phase, "prescan");
    assert_eq!(f.samples_planned, u64::from(lines) * samples_per_line);
    // Two whole lines before the armed third; the third cut short at once.
    assert_eq!(f.lines_recorded, 2);
    assert!(
        (2 * samples_per_line..2 * samples_per_line + 10).contains(&f.samples_recorded),
        "{}",
        f.samples_recorded
    );
    assert_eq!((p.cycles_dropped, p.cycles_used), (1, 1));
    // The one kept line's drive: as long as a whole prescan's, and the same drive
    // but for the loop's noise (the derivative on the sensor's 100 nm puts volts
    // into each sample; 500-sample means leave about a tenth of a volt of it).
    assert_eq!(p.forward_v.len(), good.forward_v.len());
    assert_eq!(p.phase_u, good.phase_u);
    for (half, got, want) in [
        ("forward", &p.forward_v, &good.forward_v),
        ("backward", &p.backward_v, &good.backward_v),
    ] {
        let worst = block_means(got)
            .iter()
            .zip(block_means(want))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // (Seed 1: 0.08 V forward, 0.18 V backward; an average of the wrong lines or
        // count would be volts off.)
        assert!(
            worst < 0.5,
            "{half}: 500-sample means differ by up to {worst} V"
        );
    }
    // Nothing it did not get to: no fit, no refinement, no tracking figures.
    assert!(p.residuals.is_empty(), "{:?}", p.residuals);
    assert_eq!(p.refinement, None);
    assert_eq!((p.tracking_rms_um, p.sensor_noise_nm), (0.0, 0.0));
    assert_eq!(p.gains, good.gains, "the gains it ran with");
    assert!(f.at_device_s > p.started_device_s);

    // GetPrescan with no id: the last one, the failed one.
    assert_eq!(prescan(&mut c, "").await, Ok(p.clone()));
    // The fit in force is unchanged, and names the good prescan.
    let now = fit(&mut c).await;
    assert_eq!(now, good_fit);
    assert_eq!(now.prescan_id, good.id);
    let s = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.fault.unwrap().severity, pb::FaultSeverity::Error as i32);
    // The good one is still there by its id.
    assert_eq!(prescan(&mut c, &good.id).await, Ok(good));
    d.stop().await;
}

#[tokio::test]
async fn a_prescan_that_fails_on_the_approach_recorded_nothing_and_says_so() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    inject(&mut sim, pb::SimFault::SensorDropout, "approach").await;
    let job = run_job(&mut c, false).await;
    let (p, f) = failed_prescan(&mut c, &job).await;
    assert_eq!(f.check, pb::PrescanCheck::SensorDropout as i32);
    assert_eq!(f.phase, "approach");
    assert_eq!((f.samples_recorded, f.lines_recorded), (0, 0));
    assert_eq!(f.samples_planned, 3 * 10_000);
    assert_eq!((p.cycles_used, p.cycles_dropped), (0, 0));
    assert!(p.forward_v.is_empty() && p.backward_v.is_empty() && p.phase_u.is_empty());
    assert!(p.residuals.is_empty());
    // No fit was ever made: none is in force.
    assert_eq!(
        c.get_fit(pb::GetFitRequest {}).await.unwrap_err().code(),
        Code::NotFound
    );
    d.stop().await;
}

#[tokio::test]
async fn a_frame_whose_prescan_does_not_track_names_it_with_its_whole_recording() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    let (good, good_fit) = good_prescan(&mut c).await;
    inject(&mut sim, pb::SimFault::StuckDrive, "prescan").await;
    let job = run_job(&mut c, true).await;
    assert_eq!(job.kind, pb::JobKind::Frame as i32);
    assert!(job.frame_id.is_empty());
    let (p, f) = failed_prescan(&mut c, &job).await;
    assert_eq!(f.check, pb::PrescanCheck::Tracking as i32);
    assert_eq!(f.phase, "prescan");
    // The recording ended (the gate judges it whole): every line, two averaged.
    assert_eq!(f.lines_recorded, 3);
    assert_eq!(f.samples_recorded, f.samples_planned);
    assert_eq!((p.cycles_dropped, p.cycles_used), (1, 2));
    assert_eq!(p.forward_v.len(), good.forward_v.len());
    // What the gate saw, above what it allows (faults.max_tracking_error_pct, 5 % of
    // the range).
    let range_um = p.settings.as_ref().unwrap().range_um.unwrap();
    assert!(
        p.tracking_averaged_nm / 1e3 > 0.05 * range_um,
        "{} nm",
        p.tracking_averaged_nm
    );
    assert!(p.tracking_rms_um > 0.0 && p.sensor_noise_nm > 0.0);
    assert!(p.residuals.is_empty(), "never fitted");
    assert_eq!(fit(&mut c).await, good_fit);
    d.stop().await;
}

#[tokio::test]
async fn a_refinement_that_fails_keeps_the_prescan_its_fit_and_the_passes_so_far() {
    let d = TestDaemon::start(small).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    let (good, good_fit) = good_prescan(&mut c).await;
    inject(&mut sim, pb::SimFault::StuckDrive, "refine 1").await;
    let job = run_job(&mut c, false).await;
    let (p, f) = failed_prescan(&mut c, &job).await;
    assert_eq!(f.check, pb::PrescanCheck::RefinementNotFollowed as i32);
    assert!(f.phase.starts_with("refine 1/"), "{}", f.phase);
    assert_eq!(f.samples_recorded, f.samples_planned);
    assert_eq!((p.cycles_dropped, p.cycles_used), (1, 2));
    // Fitted (the residual of every order, as a good prescan has them), then the
    // first pass failed: no error measured, nothing kept.
    assert_eq!(p.residuals.len(), good.residuals.len());
    let r = p.refinement.expect("its refinement");
    assert_eq!(r.stop, pb::RefinementStop::Failed as i32);
    assert!(r.errors_nm.is_empty(), "{r:?}");
    assert_eq!(r.kept, None);
    assert_eq!(fit(&mut c).await, good_fit);
    d.stop().await;
}

/// Under `use_last_good_fit` the frame is taken with the last good fit; its job
/// names the prescan that failed (kept with its failure), the frame none of its own.
#[tokio::test]
async fn a_frame_that_falls_back_names_its_failed_prescan() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.faults.prescan_failure = PrescanFailure::UseLastGoodFit;
    })
    .await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    let (good, good_fit) = good_prescan(&mut c).await;
    // No frame has measured a drift rate: the preview expects the frame to learn
    // one in its lead-in. It cannot know that the prescan will fail.
    let ahead = c
        .preview_scan_settings(pb::PreviewScanSettingsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ahead.rate_lead_in_lines, 2);
    inject(&mut sim, pb::SimFault::SensorDropout, "prescan 2").await;
    let job = run_job(&mut c, true).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    assert!(job.prescan_id.starts_with("prescan-") && job.prescan_id != good.id);
    let p = prescan(&mut c, &job.prescan_id).await.unwrap();
    assert_eq!(p.state, pb::PrescanState::Failed as i32);
    let f = p.failure.unwrap();
    assert_eq!(f.check, pb::PrescanCheck::SensorDropout as i32);
    // One whole line before the armed second: the dropped one, nothing averaged.
    assert_eq!(f.lines_recorded, 1);
    assert_eq!((p.cycles_dropped, p.cycles_used), (1, 0));
    assert!(p.forward_v.is_empty());
    let frame = c
        .get_frame(pb::GetFrameRequest {
            id: job.frame_id.clone(),
            include_pixels: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(frame.prescan_id.is_empty(), "no prescan of its own");
    assert!(
        frame.warnings[0].contains(&job.prescan_id) && frame.warnings[0].contains(&f.message),
        "{:?}",
        frame.warnings
    );
    assert_eq!(frame.fit.unwrap().prescan_id, good.id);
    // The sensor failed the prescan, so the frame reads none (proto:
    // rate_lead_in_lines): no drift tracked, no rate lead-in, the lead-in asked.
    assert!(frame.drift_tracking.is_none());
    assert_eq!(frame.settings.unwrap().lead_in_cycles, Some(2));
    assert_eq!(fit(&mut c).await, good_fit);
    d.stop().await;
}

/// A run of failures is bounded like good prescans (`storage.prescans_kept`), in
/// memory and on disk; a restart finds the failed ones with their failure, and the
/// fit it restores is still the last good one.
#[tokio::test]
async fn failed_prescans_count_towards_the_bound_and_a_restart_keeps_the_good_fit() {
    let keep_two = |raw: &mut postfit::config::RawSettings| {
        small(raw);
        raw.storage.prescans_kept = NonZeroUsize::new(2).unwrap();
    };
    let d = TestDaemon::start(keep_two).await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    let (good, good_fit) = good_prescan(&mut c).await;
    let mut failed = Vec::new();
    for _ in 0..3 {
        inject(&mut sim, pb::SimFault::SensorDropout, "prescan 2").await;
        let job = run_job(&mut c, false).await;
        failed.push(failed_prescan(&mut c, &job).await.0);
        inject(&mut sim, pb::SimFault::None, "").await;
    }
    // The newest two are kept; the good one and the first failure are gone.
    assert_eq!(prescan(&mut c, &good.id).await, Err(Code::NotFound));
    assert_eq!(prescan(&mut c, &failed[0].id).await, Err(Code::NotFound));
    assert_eq!(prescan(&mut c, &failed[2].id).await, Ok(failed[2].clone()));
    assert_eq!(fit(&mut c).await, good_fit);
    let dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    let files = std::fs::read_dir(dir.join("prescans")).unwrap().count();
    assert_eq!(
        files, 2,
        "the failed prescans' files count towards the bound"
    );

    let d = TestDaemon::start_in(&dir, keep_two).await;
    let mut c = d.scanner().await;
    // The failed ones, as they were served (their failure and partial record read
    // back from disk).
    assert_eq!(prescan(&mut c, "").await, Ok(failed[2].clone()));
    assert_eq!(prescan(&mut c, &failed[1].id).await, Ok(failed[1].clone()));
    // The restored fit is the last good one, from its prescan, not a failed one.
    let restored = fit(&mut c).await;
    assert_eq!(restored.prescan_id, good.id);
    assert_eq!(
        (restored.forward, restored.backward),
        (good_fit.forward, good_fit.backward)
    );
    d.stop().await;
    drop(temp);
}
