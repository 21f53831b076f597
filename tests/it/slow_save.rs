//! A frame whose save is held up: the writer blocks in the first `fsync` of the
//! frame's files until the test opens a gate (a hook through `daemon::RunOptions`,
//! no sleep, no timing asserted). Meanwhile the device thread serves commands —
//! StartFrame is refused naming the saving job and its frame, CancelJob answers
//! without stopping the save — and nothing claims the frame exists: no final
//! directory, not listed, no `JOB_ENDED`. Once the gate opens, `JOB_ENDED` (DONE,
//! with the frame id) is published only after the frame is under its final name.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use tonic::Code;

use crate::common;

use common::{JOB_TIMEOUT, SyncGate as Gate, TestDaemon, small, start_watched};
use postfit::api::pb;

fn frame_dir(data_dir: &Path, id: &str) -> PathBuf {
    data_dir.join("frames").join(id)
}

#[tokio::test]
async fn a_held_save_publishes_job_ended_only_once_durable_and_the_device_keeps_serving() {
    let gate = Arc::new(Gate::default());
    let options = postfit::daemon::RunOptions {
        durability: Some(gate.clone()),
        ..Default::default()
    };
    let d = TestDaemon::start_with(options, small).await;
    let mut c = d.scanner().await;
    let (mut events, job) = start_watched(&mut c, true).await;

    // Follows the events on its own; notes, at JOB_ENDED, whether the gate was open
    // and the frame was under its final name.
    let opened = Arc::new(AtomicBool::new(false));
    let data_dir = d.data_dir.clone();
    let (job_id, seen_open) = (job.id.clone(), opened.clone());
    let ended = tokio::spawn(async move {
        while let Some(event) = events.message().await.expect("status stream") {
            if event.kind == pb::EventKind::JobEnded as i32
                && let Some(j) = event.status.and_then(|s| s.job)
                && j.id == job_id
            {
                let final_dir = frame_dir(&data_dir, &j.frame_id);
                let complete = final_dir.join(format!("{}.json", j.frame_id)).is_file()
                    && final_dir
                        .join(format!("{}-trace.gsf", j.frame_id))
                        .is_file()
                    && final_dir
                        .join(format!("{}-retrace.gsf", j.frame_id))
                        .is_file();
                return (j, seen_open.load(Ordering::SeqCst), complete);
            }
        }
        panic!("the status stream ended before the job did");
    });

    let held = {
        let gate = gate.clone();
        tokio::task::spawn_blocking(move || gate.wait_held(JOB_TIMEOUT))
            .await
            .unwrap()
    };
    assert!(held, "the frame's save reached its first sync");

    // The writer is stuck. The job runs, saving, and says which frame.
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .expect("status")
        .into_inner();
    let running = status
        .job
        .expect("the job still runs while its frame is saved");
    assert_eq!(running.id, job.id);
    assert_eq!(running.state, pb::JobState::Running as i32);
    assert_eq!(running.phase, "saving");
    let frame_id = running.frame_id.clone();
    assert_eq!(frame_id, "frame-000001");

    // Nothing claims the frame exists yet.
    assert!(!frame_dir(&d.data_dir, &frame_id).exists());
    assert!(
        d.data_dir
            .join("frames")
            .join(format!(".tmp-{frame_id}"))
            .is_dir()
    );
    let listed = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .expect("list")
        .into_inner();
    assert!(
        listed.frames.is_empty(),
        "a frame not durable is not listed"
    );
    let get = c
        .get_frame(pb::GetFrameRequest {
            id: frame_id.clone(),
            include_pixels: false,
        })
        .await
        .expect_err("not stored yet");
    assert_eq!(get.code(), Code::NotFound);

    // The device thread answers commands: a new frame is refused naming the saving
    // job and its frame; a cancel answers with the job and does not stop the save.
    let refused = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .expect_err("no second job while saving");
    assert_eq!(refused.code(), Code::FailedPrecondition);
    assert!(
        refused.message().contains(&job.id)
            && refused.message().contains(&frame_id)
            && refused.message().contains("saving"),
        "{}",
        refused.message()
    );
    let cancelled = c
        .cancel_job(pb::CancelJobRequest {
            id: job.id.clone(),
            lease_id: String::new(),
        })
        .await
        .expect("CancelJob is served while saving")
        .into_inner();
    assert_eq!(cancelled.state, pb::JobState::Running as i32);
    assert_eq!(cancelled.phase, "saving");
    let settings = c
        .update_scan_settings(pb::UpdateScanSettingsRequest {
            settings: Some(pb::ScanSettings {
                lines: Some(16),
                ..Default::default()
            }),
            lease_id: String::new(),
        })
        .await
        .expect_err("settings are refused while a job runs");
    assert_eq!(settings.code(), Code::FailedPrecondition);
    assert!(!ended.is_finished(), "no JOB_ENDED while the save is held");

    opened.store(true, Ordering::SeqCst);
    gate.open();
    let (ended, was_open, complete) = tokio::time::timeout(JOB_TIMEOUT, ended)
        .await
        .expect("the job ends once the gate opens")
        .expect("event task");
    assert!(was_open, "JOB_ENDED came after the gate opened");
    assert!(
        complete,
        "JOB_ENDED came with the frame under its final name"
    );
    assert_eq!(ended.state, pb::JobState::Done as i32, "{}", ended.error);
    assert_eq!(
        ended.frame_id, frame_id,
        "the cancel did not drop the frame"
    );

    let listed = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .expect("list")
        .into_inner();
    assert_eq!(listed.frames.len(), 1);
    assert_eq!(listed.frames[0].id, frame_id);
    let stored = c
        .get_frame(pb::GetFrameRequest {
            id: frame_id.clone(),
            include_pixels: true,
        })
        .await
        .expect("stored")
        .into_inner();
    assert_eq!(stored.trace_um.len(), 32 * 8);
    // The next frame is accepted now.
    common::frame(&mut c).await;
    d.stop().await;
}
