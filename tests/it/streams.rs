//! Streams under load (issue 4.5): a limit on concurrent streams, and a client that
//! never reads lags without slowing the device or the other readers.

use crate::common;

use common::{TestDaemon, small, wait_job};
use postfit::api::pb;
use tonic::Code;

#[tokio::test]
async fn streams_past_the_limit_answer_resource_exhausted_until_one_closes() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.max_streams = 3;
    })
    .await;
    let mut c = d.scanner().await;
    let a = c.watch_status(pb::WatchStatusRequest {}).await.unwrap();
    let b = c
        .watch_telemetry(pb::WatchTelemetryRequest { rate_hz: 0.0 })
        .await
        .unwrap();
    let third = c.watch_status(pb::WatchStatusRequest {}).await.unwrap();
    let refused = c.watch_status(pb::WatchStatusRequest {}).await.unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted);
    assert!(
        refused.message().contains("server.max_streams"),
        "{}",
        refused.message()
    );
    let refused = c
        .watch_frame(pb::WatchFrameRequest { id: String::new() })
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted);
    // Unary calls are not streams: they still answer.
    assert!(c.get_status(pb::GetStatusRequest {}).await.is_ok());
    // A client hangs up: its slot frees once the daemon sees the reset (bounded poll).
    drop(third);
    let mut reopened = None;
    for _ in 0..500 {
        match c.watch_status(pb::WatchStatusRequest {}).await {
            Ok(s) => {
                reopened = Some(s);
                break;
            }
            Err(s) if s.code() == Code::ResourceExhausted => {
                tokio::time::sleep(std::time::Duration::from_millis(10)).await;
            }
            Err(s) => panic!("{s}"),
        }
    }
    assert!(
        reopened.is_some(),
        "the closed stream's slot was never freed"
    );
    drop((a, b, reopened));
    d.stop().await;
}

#[tokio::test]
async fn a_client_that_never_reads_lags_and_slows_no_one() {
    // Small buffers, so the stalled reader falls behind within one small frame.
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.device.event_capacity = 8;
        raw.server.stream_buffer = 2;
    })
    .await;
    let mut c = d.scanner().await;
    // The stalled client: its own connection with a small HTTP/2 window, a stream
    // opened and never read while the frames run (flow control stops its bytes at the
    // server after about a kilobyte, so the server's stream falls behind the device's
    // events for certain, not only when a frame happens to publish more than a 64 KiB
    // window's worth).
    let stalled_channel = tonic::transport::Endpoint::from_shared(format!("http://{}", d.addr))
        .expect("endpoint")
        .initial_stream_window_size(Some(1024))
        .initial_connection_window_size(Some(1024))
        .connect()
        .await
        .expect("connect");
    let mut stalled_client = pb::scanner_service_client::ScannerServiceClient::new(stalled_channel);
    let mut stalled = stalled_client
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let mut stalled_telemetry = stalled_client
        .watch_telemetry(pb::WatchTelemetryRequest { rate_hz: 0.0 })
        .await
        .unwrap()
        .into_inner();
    // A reader that keeps up sees every event of the frame, in order, to its end.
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
    assert_eq!(ended.state, pb::JobState::Done as i32, "{}", ended.error);
    // The device went on: more frames run while the stalled streams still wait.
    common::frame(&mut c).await;
    // The stalled reader finally reads: it is told it missed events.
    // Every read is bounded: a stream that never says it lagged fails the test
    // instead of hanging it.
    let read = std::time::Duration::from_secs(10);
    let mut lagged = 0;
    for _ in 0..10_000 {
        let Ok(next) = tokio::time::timeout(read, stalled.message()).await else {
            break;
        };
        let Some(e) = next.unwrap() else {
            break;
        };
        lagged += e.lagged;
        if lagged > 0 {
            break;
        }
    }
    assert!(lagged > 0, "the stalled reader was never told it lagged");
    let mut telemetry_lagged = 0;
    for _ in 0..10_000 {
        let Ok(next) = tokio::time::timeout(read, stalled_telemetry.message()).await else {
            break;
        };
        let Some(b) = next.unwrap() else {
            break;
        };
        telemetry_lagged += b.lagged;
        if telemetry_lagged > 0 {
            break;
        }
    }
    assert!(
        telemetry_lagged > 0,
        "the stalled telemetry reader was never told it lagged"
    );
    drop((stalled, stalled_telemetry, events));
    d.stop().await;
}

/// At shutdown a status reader sees the end of what was running: the job's JOB_ENDED
/// (cancelled), the scanner's last state, then UNAVAILABLE, rather than a stream cut
/// in the middle of a frame.
#[tokio::test]
async fn a_status_reader_sees_the_running_job_end_and_the_park_before_the_stream_ends() {
    // On the real-time clock: the park then takes wall time (a fraction of a
    // second), and a stream cut at the shutdown would miss it.
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.lines = 4096;
        raw.device.clock = postfit::device::ClockKind::Realtime;
    })
    .await;
    let (mut events, job) = common::start_watched(&mut d.scanner().await, true).await;
    // The frame's job is running when the shutdown begins.
    tokio::time::timeout(common::JOB_TIMEOUT, async {
        loop {
            let e = events.message().await.unwrap().unwrap();
            if e.status.and_then(|s| s.job).is_some_and(|j| j.id == job.id) {
                break;
            }
        }
    })
    .await
    .expect("the job started");
    let stopping = tokio::spawn(d.stop());
    let mut seen = Vec::new();
    let end = tokio::time::timeout(common::JOB_TIMEOUT, async {
        loop {
            match events.message().await {
                Ok(Some(e)) => seen.push(e),
                Ok(None) => return None,
                Err(status) => return Some(status),
            }
        }
    })
    .await
    .expect("the stream ended");
    let end = end.expect("the stream ended with a status, not silently");
    assert_eq!(end.code(), Code::Unavailable);
    assert!(end.message().contains("shutting down"), "{}", end.message());
    let ended = seen
        .iter()
        .find(|e| e.kind == pb::EventKind::JobEnded as i32)
        .and_then(|e| e.status.clone()?.job)
        .expect("the job's end was sent");
    assert_eq!(ended.id, job.id);
    assert_eq!(ended.state, pb::JobState::Cancelled as i32);
    let last = seen.last().unwrap().status.clone().unwrap();
    assert_eq!(last.state, pb::ScannerState::Idle as i32, "parked, idle");
    assert!(last.job.is_none());
    assert_eq!(stopping.await.unwrap().final_drive_v, 0.0);
}

/// On the real-time clock an idle scanner is still sampled for the scope: telemetry
/// flows with no job, the drive it holds at rest (`device.rest_v`), no reference
/// (no line is scanned), and no reading (the sensor is off between jobs), at about
/// 20 samples a second of device time.
#[tokio::test]
async fn an_idle_scanner_on_the_real_time_clock_sends_its_held_drive_as_telemetry() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.device.clock = postfit::device::ClockKind::Realtime;
        raw.device.rest_v = 7.5;
    })
    .await;
    let mut c = d.scanner().await;
    let mut stream = c
        .watch_telemetry(pb::WatchTelemetryRequest { rate_hz: 0.0 })
        .await
        .unwrap()
        .into_inner();
    let mut samples = Vec::new();
    tokio::time::timeout(common::JOB_TIMEOUT, async {
        while samples.len() < 5 {
            let b = stream.message().await.unwrap().expect("a batch");
            for i in 0..b.device_time_s.len() {
                samples.push((
                    b.device_time_s[i],
                    b.reference_um[i],
                    b.measured_um[i],
                    b.drive_v[i],
                ));
            }
        }
    })
    .await
    .expect("idle telemetry within the job timeout");
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Idle as i32);
    assert!(status.job.is_none(), "no job ran");
    for &(_, reference, measured, drive) in &samples {
        assert_eq!(drive, 7.5, "{samples:?}");
        assert!(reference.is_nan() && measured.is_nan(), "{samples:?}");
    }
    let gaps: Vec<f64> = samples.windows(2).map(|w| w[1].0 - w[0].0).collect();
    assert!(
        gaps.iter().all(|g| *g >= 0.045),
        "at most ~20 a second: {gaps:?}"
    );
    // And at least one a second: a live reading, however loaded the machine (the
    // device thread wakes every 50 ms).
    assert!(gaps.iter().all(|g| *g <= 1.0), "a live reading: {gaps:?}");
    drop(stream);
    d.stop().await;
}
