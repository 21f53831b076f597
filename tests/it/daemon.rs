//! The daemon end to end, through its public gRPC API (issue #3).

use crate::common;

use common::{TestDaemon, frame, long_frame, small, wait_job};
use postfit::api::pb;
use tonic::Code;

#[tokio::test]
async fn every_rpc_answers_and_reflection_and_health_are_served() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Idle as i32);
    assert_eq!(
        status.device.as_ref().unwrap().clock,
        pb::ClockKind::Virtual as i32
    );
    let settings = c
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(settings.pixels, Some(32));
    // No fit or prescan yet: NOT_FOUND, not a made-up answer.
    assert_eq!(
        c.get_fit(pb::GetFitRequest {}).await.unwrap_err().code(),
        Code::NotFound
    );
    assert_eq!(
        c.get_prescan(pb::GetPrescanRequest::default())
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        c.get_job(pb::GetJobRequest { id: "job-x".into() })
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        c.get_frame(pb::GetFrameRequest {
            id: "frame-999999".into(),
            include_pixels: false
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );
    // A prescan job, then everything it made.
    let mut events = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let job = c
        .start_prescan(pb::StartPrescanRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(job.kind, pb::JobKind::Prescan as i32);
    let done = wait_job(&mut events, &job.id).await;
    assert_eq!(done.state, pb::JobState::Done as i32, "{}", done.error);
    let prescan = c
        .get_prescan(pb::GetPrescanRequest {
            id: done.prescan_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(prescan.forward_v.len(), prescan.phase_u.len());
    assert_eq!(
        prescan
            .residuals
            .iter()
            .map(|r| r.order)
            .collect::<Vec<_>>(),
        [2, 3, 4, 5]
    );
    // The default prescan records 3 lines and drops the first.
    assert_eq!(prescan.cycles_used, 2);
    let fit = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    assert_eq!(fit.prescan_id, done.prescan_id);
    assert_eq!(fit.source, pb::FitSource::Prescan as i32);
    assert_eq!(
        c.get_job(pb::GetJobRequest { id: job.id.clone() })
            .await
            .unwrap()
            .into_inner()
            .state,
        pb::JobState::Done as i32
    );
    // Cancelling a finished job answers it as it ended.
    assert_eq!(
        c.cancel_job(pb::CancelJobRequest {
            id: job.id.clone(),
            lease_id: String::new()
        })
        .await
        .unwrap()
        .into_inner()
        .state,
        pb::JobState::Done as i32
    );
    let f = frame(&mut c).await;
    let listed = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.frames[0].id, f.id);
    let lines: Vec<pb::FrameLine> = collect(
        c.watch_frame(pb::WatchFrameRequest { id: f.id.clone() })
            .await
            .unwrap()
            .into_inner(),
    )
    .await;
    assert_eq!(lines.len(), 8);
    let mut telemetry = c
        .watch_telemetry(pb::WatchTelemetryRequest { rate_hz: 100.0 })
        .await
        .unwrap()
        .into_inner();
    let lease = c
        .acquire_control(pb::AcquireControlRequest {
            holder: "test".into(),
            duration_s: 0.0,
        })
        .await
        .unwrap()
        .into_inner();
    c.renew_control(pb::RenewControlRequest {
        lease_id: lease.lease_id.clone(),
        duration_s: 5.0,
    })
    .await
    .unwrap();
    c.start_prescan(pb::StartPrescanRequest {
        lease_id: lease.lease_id.clone(),
    })
    .await
    .unwrap();
    let batch = telemetry.message().await.unwrap().unwrap();
    assert!(!batch.drive_v.is_empty());
    c.release_control(pb::ReleaseControlRequest {
        lease_id: lease.lease_id,
        ..Default::default()
    })
    .await
    .unwrap();
    let mut sim = d.simulator().await;
    let truth = sim
        .get_frame_truth(pb::GetFrameTruthRequest { id: f.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(truth.trace_x_um.len(), 32 * 8);
    assert!(truth.metrics.unwrap().rms_error_pct < 1.0);
    // Reflection v1 and v1alpha both list both services; health answers.
    let channel = d.channel().await;
    for services in [
        reflection_v1(channel.clone()).await,
        reflection_v1alpha(channel.clone()).await,
    ] {
        for want in [
            "postfit.v1.ScannerService",
            "postfit.v1.SimulatorService",
            "grpc.health.v1.Health",
        ] {
            assert!(
                services.iter().any(|s| s == want),
                "{want} not in {services:?}"
            );
        }
    }
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "postfit.v1.ScannerService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    d.stop().await;
}

async fn collect<T>(mut s: tonic::Streaming<T>) -> Vec<T> {
    let mut out = Vec::new();
    while let Some(m) = s.message().await.unwrap() {
        out.push(m);
    }
    out
}

/// The services a reflection endpoint lists; `$v` is `v1` or `v1alpha` (the same
/// messages in two packages).
macro_rules! list_services {
    ($name:ident, $v:ident) => {
        async fn $name(channel: tonic::transport::Channel) -> Vec<String> {
            use tonic_reflection::pb::$v::{
                ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
                server_reflection_request::MessageRequest,
                server_reflection_response::MessageResponse,
            };
            let mut client = ServerReflectionClient::new(channel);
            let req = ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            let mut resp = client
                .server_reflection_info(tokio_stream::iter([req]))
                .await
                .unwrap()
                .into_inner();
            match resp
                .message()
                .await
                .unwrap()
                .unwrap()
                .message_response
                .unwrap()
            {
                MessageResponse::ListServicesResponse(l) => {
                    l.service.into_iter().map(|s| s.name).collect()
                }
                other => panic!("unexpected {other:?}"),
            }
        }
    };
}

list_services!(reflection_v1, v1);
list_services!(reflection_v1alpha, v1alpha);

#[tokio::test]
async fn three_watchers_see_the_same_events_in_the_same_order() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let mut streams = Vec::new();
    for _ in 0..3 {
        streams.push(
            c.watch_status(pb::WatchStatusRequest {})
                .await
                .unwrap()
                .into_inner(),
        );
    }
    let job = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap()
        .into_inner();
    let mut seen = Vec::new();
    for s in &mut streams {
        let mut events = Vec::new();
        while let Some(e) = s.message().await.unwrap() {
            assert_eq!(e.lagged, 0, "three fast readers never lag");
            let ended = e.kind == pb::EventKind::JobEnded as i32;
            let st = e.status.unwrap();
            events.push((
                e.kind,
                st.state,
                st.job.map(|j| (j.id, j.phase, (j.progress * 1e6) as i64)),
                st.device_time_s.to_bits(),
            ));
            if ended {
                break;
            }
        }
        seen.push(events);
    }
    assert!(
        seen[0].len() > 5,
        "a frame makes many events: {}",
        seen[0].len()
    );
    assert_eq!(seen[0], seen[1]);
    assert_eq!(seen[1], seen[2]);
    assert!(
        seen[0]
            .iter()
            .any(|e| e.2.as_ref().is_some_and(|j| j.0 == job.id))
    );
    d.stop().await;
}

#[tokio::test]
async fn a_frame_uses_the_fit_of_the_prescan_run_just_before_it() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let first = frame(&mut c).await;
    let second = frame(&mut c).await;
    for f in [&first, &second] {
        let fit = f.fit.as_ref().unwrap();
        assert!(!f.prescan_id.is_empty());
        assert_eq!(
            fit.prescan_id, f.prescan_id,
            "the frame's fit is its own prescan's"
        );
        let prescan = c
            .get_prescan(pb::GetPrescanRequest {
                id: f.prescan_id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert!(prescan.started_device_s < f.started_device_s);
        assert!(f.prescan_duration_s > 0.0);
    }
    assert_ne!(
        first.prescan_id, second.prescan_id,
        "before every frame, a new prescan"
    );
    assert_ne!(
        first.fit.unwrap().forward,
        second.fit.as_ref().unwrap().forward
    );
    // The fit in force now is the one the second frame used.
    let now = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    assert_eq!(now.forward, second.fit.unwrap().forward);
    assert!(second.drift_since_previous_fit_v.is_some());
    d.stop().await;
}

#[tokio::test]
async fn a_second_job_during_a_frame_is_refused_naming_the_running_job() {
    // A long frame (1 line/s, 4096 lines: 68 simulated minutes) is still running when
    // the next calls arrive; then it is cancelled and the scanner parked.
    let d = TestDaemon::start(long_frame).await;
    let mut c = d.scanner().await;
    let (mut events, job) = common::start_watched(&mut c, true).await;
    for second in [
        c.start_frame(pb::StartFrameRequest::default())
            .await
            .unwrap_err(),
        c.start_prescan(pb::StartPrescanRequest::default())
            .await
            .unwrap_err(),
    ] {
        assert_eq!(second.code(), Code::FailedPrecondition);
        assert!(second.message().contains(&job.id), "{}", second.message());
    }
    let settings = pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            pixels: Some(8),
            ..Default::default()
        }),
        lease_id: String::new(),
    };
    assert_eq!(
        c.update_scan_settings(settings).await.unwrap_err().code(),
        Code::FailedPrecondition
    );
    c.cancel_job(pb::CancelJobRequest {
        id: job.id.clone(),
        lease_id: String::new(),
    })
    .await
    .unwrap();
    let ended = wait_job(&mut events, &job.id).await;
    assert_eq!(ended.state, pb::JobState::Cancelled as i32);
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Idle as i32);
    assert!(
        c.list_frames(pb::ListFramesRequest::default())
            .await
            .unwrap()
            .into_inner()
            .frames
            .is_empty(),
        "no frame from a cancelled job"
    );
    let report = d.stop().await;
    assert_eq!(report.final_drive_v, 0.0, "parked at the rest drive");
}

#[tokio::test]
async fn a_locked_override_is_used_by_the_next_frame_without_a_prescan() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let made = frame(&mut c).await.fit.unwrap();
    let forward = made.forward.clone().unwrap();
    let backward = made.backward.clone().unwrap();
    let set = c
        .set_fit(pb::SetFitRequest {
            forward: Some(forward.clone()),
            backward: Some(backward.clone()),
            lock: true,
            lease_id: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(set.locked);
    assert_eq!(set.source, pb::FitSource::Override as i32);
    let next = frame(&mut c).await;
    assert!(next.prescan_id.is_empty(), "a locked fit runs no prescan");
    assert_eq!(next.prescan_duration_s, 0.0);
    let used = next.fit.unwrap();
    assert_eq!(used.source, pb::FitSource::Override as i32);
    assert_eq!(used.forward.unwrap(), forward);
    assert_eq!(used.backward.unwrap(), backward);
    d.stop().await;
}

/// RMS position error of a frame, from its simulator truth.
fn rms(f: &pb::Frame) -> f64 {
    f.truth.as_ref().expect("simulator truth").rms_error_pct
}

#[tokio::test]
async fn refitting_absorbs_30_minutes_of_drift_and_a_locked_fit_does_not() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let mut sim = d.simulator().await;
    let first = frame(&mut c).await;
    sim.advance_clock(pb::AdvanceClockRequest {
        seconds: 1800.0,
        ..Default::default()
    })
    .await
    .unwrap();
    let refit = frame(&mut c).await;
    assert!(
        rms(&refit) <= 1.5 * rms(&first),
        "auto-refit after 30 min: {} % vs {} %",
        rms(&refit),
        rms(&first)
    );

    // Again, from the start, with the first fit locked through the 30 minutes.
    let d2 = TestDaemon::start(small).await;
    let mut c2 = d2.scanner().await;
    let mut sim2 = d2.simulator().await;
    let first2 = frame(&mut c2).await;
    let fit = first2.fit.clone().unwrap();
    c2.set_fit(pb::SetFitRequest {
        forward: fit.forward,
        backward: fit.backward,
        lock: true,
        lease_id: String::new(),
    })
    .await
    .unwrap();
    sim2.advance_clock(pb::AdvanceClockRequest {
        seconds: 1800.0,
        ..Default::default()
    })
    .await
    .unwrap();
    let stale = frame(&mut c2).await;
    assert!(
        rms(&stale) >= 3.0 * rms(&first2),
        "locked fit after 30 min: {} % vs {} %",
        rms(&stale),
        rms(&first2)
    );
    d.stop().await;
    d2.stop().await;
}

#[tokio::test]
async fn frames_and_the_last_good_fit_survive_a_restart() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let f = frame(&mut c).await;
    let fit = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    let dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    let d = TestDaemon::start_in(&dir, small).await;
    let mut c = d.scanner().await;
    let listed = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.frames.len(), 1);
    assert_eq!(listed.frames[0].id, f.id);
    let restored = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    assert_eq!(restored.forward, fit.forward);
    assert_eq!(restored.prescan_id, fit.prescan_id);
    // The next frame gets the next id.
    let next = frame(&mut c).await;
    assert_ne!(next.id, f.id);
    d.stop().await;
    drop(temp);
}

#[tokio::test]
async fn shutdown_mid_frame_parks_the_scanner_and_leaves_no_half_frame() {
    let d = TestDaemon::start(long_frame).await;
    let mut c = d.scanner().await;
    let job = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap()
        .into_inner();
    // Wait until the frame is really being acquired: its first line arrives.
    let mut lines = c
        .watch_frame(pb::WatchFrameRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let first = lines.message().await.unwrap().unwrap();
    assert_eq!(first.line, 0);
    let frames_dir = d.data_dir.join("frames");
    let (report, _keep) = d.stop_keep().await;
    assert_eq!(report.final_drive_v, 0.0, "parked at the rest drive");
    let left: Vec<String> = std::fs::read_dir(&frames_dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        left.is_empty(),
        "nothing of the interrupted frame stays: {left:?}"
    );
}

#[tokio::test]
async fn a_late_watcher_gets_the_lines_so_far_then_the_rest() {
    let d = TestDaemon::start(|raw| {
        raw.scan.pixels = 16;
        raw.scan.lines = 64;
        raw.scan.line_rate_hz = 10.0;
    })
    .await;
    let mut c = d.scanner().await;
    let job = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap()
        .into_inner();
    let mut early = c
        .watch_frame(pb::WatchFrameRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let first = early.message().await.unwrap().unwrap();
    // Joined after at least one line: a second watcher must still see all 64, in order.
    let late: Vec<pb::FrameLine> = collect(
        c.watch_frame(pb::WatchFrameRequest { id: job.id.clone() })
            .await
            .unwrap()
            .into_inner(),
    )
    .await;
    assert_eq!(
        late.iter().map(|l| l.line).collect::<Vec<_>>(),
        (0..64).collect::<Vec<_>>()
    );
    assert_eq!(late[0], first);
    let mut rest = vec![first];
    rest.extend(collect(early).await);
    assert_eq!(rest, late);
    d.stop().await;
}

#[tokio::test]
async fn the_saved_gsf_files_read_back_as_the_frame() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let f = frame(&mut c).await;
    let full = c
        .get_frame(pb::GetFrameRequest {
            id: f.id.clone(),
            include_pixels: true,
        })
        .await
        .unwrap()
        .into_inner();
    for (channel, pixels_um) in [("trace", &full.trace_um), ("retrace", &full.retrace_um)] {
        let path = d
            .data_dir
            .join(format!("frames/{0}/{0}-{channel}.gsf", f.id));
        assert!(
            full.files.iter().any(|p| d.data_dir.join(p) == path),
            "{path:?} is listed in files"
        );
        let gsf = common::gsf::oracle_read(&std::fs::read(&path).unwrap());
        assert_eq!(gsf.value("XRes"), "32");
        assert_eq!(gsf.value("YRes"), "8");
        assert!(
            (gsf.float("XReal") - 18e-6).abs() < 1e-15,
            "XReal in metres"
        );
        assert!((gsf.float("YReal") - 18e-6).abs() < 1e-15);
        assert_eq!(gsf.value("ZUnits"), "m");
        assert_eq!(gsf.value("XYUnits"), "m");
        // The grating: squares 0.1 µm high, fine ridges 0.01 µm above them, floor 0.
        for (px, um) in gsf.data.iter().zip(pixels_um.iter()) {
            assert!(
                (f64::from(*px) - um * 1e-6).abs() <= 1e-6 * um.abs() * 1e-6 + 1e-15,
                "{px} m vs {um} µm"
            );
            assert!(
                (-1e-9..=0.111e-6).contains(&f64::from(*px)),
                "height {px} m outside the grating's"
            );
        }
        let raised = gsf.data.iter().filter(|&&h| h > 0.05e-6).count();
        assert!(
            raised > 0 && raised < gsf.data.len(),
            "the image shows squares and floor"
        );
    }
    d.stop().await;
}

#[tokio::test]
async fn a_sensor_dropout_faults_the_scanner_until_a_good_prescan() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let mut sim = d.simulator().await;
    let channel = d.channel().await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut health_watch = health
        .watch(tonic_health::pb::HealthCheckRequest {
            service: "postfit.v1.ScannerService".into(),
        })
        .await
        .unwrap()
        .into_inner();
    let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
    let not_serving = tonic_health::pb::health_check_response::ServingStatus::NotServing as i32;
    assert_eq!(
        health_watch.message().await.unwrap().unwrap().status,
        serving
    );
    sim.inject_fault(pb::InjectFaultRequest {
        fault: pb::SimFault::SensorDropout as i32,
        ..Default::default()
    })
    .await
    .unwrap();
    let mut events = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let job = c
        .start_prescan(pb::StartPrescanRequest::default())
        .await
        .unwrap()
        .into_inner();
    let ended = wait_job(&mut events, &job.id).await;
    assert_eq!(ended.state, pb::JobState::Failed as i32);
    assert!(ended.error.contains("dropout"), "{}", ended.error);
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Fault as i32);
    assert!(status.fault.unwrap().reason.contains("sensor"));
    assert_eq!(
        health_watch.message().await.unwrap().unwrap().status,
        not_serving
    );
    // No frame while in fault; a good prescan clears it.
    assert_eq!(
        c.start_frame(pb::StartFrameRequest::default())
            .await
            .unwrap_err()
            .code(),
        Code::FailedPrecondition
    );
    sim.inject_fault(pb::InjectFaultRequest {
        fault: pb::SimFault::None as i32,
        ..Default::default()
    })
    .await
    .unwrap();
    let job = c
        .start_prescan(pb::StartPrescanRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        wait_job(&mut events, &job.id).await.state,
        pb::JobState::Done as i32
    );
    assert_eq!(
        c.get_status(pb::GetStatusRequest {})
            .await
            .unwrap()
            .into_inner()
            .state,
        pb::ScannerState::Idle as i32
    );
    assert_eq!(
        health_watch.message().await.unwrap().unwrap().status,
        serving
    );
    // tonic-health's Watch does not end on shutdown by itself (the daemon's grace
    // period would cut it); a client that is done hangs up.
    drop(health_watch);
    d.stop().await;
}

/// One raw HTTP/1.1 exchange with the daemon.
async fn http1(addr: std::net::SocketAddr, request: &str, body: &[u8]) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    tcp.write_all(request.as_bytes()).await.unwrap();
    tcp.write_all(body).await.unwrap();
    let mut response = Vec::new();
    tcp.read_to_end(&mut response).await.unwrap();
    String::from_utf8_lossy(&response).to_lowercase()
}

/// A gRPC-Web GetStatus from a page of `origin`.
async fn grpc_web_status(addr: std::net::SocketAddr, origin: &str) -> String {
    // GetStatus with an empty request: one uncompressed frame of length 0.
    let body = [0u8, 0, 0, 0, 0];
    let request = format!(
        "POST /postfit.v1.ScannerService/GetStatus HTTP/1.1\r\nhost: {addr}\r\ncontent-type: application/grpc-web+proto\r\nx-grpc-web: 1\r\norigin: {origin}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
        body.len()
    );
    http1(addr, &request, &body).await
}

#[tokio::test]
async fn browsers_reach_the_api_over_grpc_web_from_the_configured_origins_only() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.cors_origins = vec!["http://dashboard.lab".into()];
    })
    .await;
    let text = grpc_web_status(d.addr, "http://dashboard.lab").await;
    assert!(text.starts_with("http/1.1 200"), "{text}");
    assert!(
        text.contains("content-type: application/grpc-web+proto"),
        "{text}"
    );
    assert!(
        text.contains("access-control-allow-origin: http://dashboard.lab"),
        "{text}"
    );
    assert!(
        text.contains("grpc-status:0"),
        "the trailer frame reports OK: {text}"
    );
    assert!(
        text.contains("simulator"),
        "the Status message names the device: {text}"
    );
    // Another site's page gets no CORS grant: its browser will not let it read (or,
    // after a preflight, send) the call.
    let other = grpc_web_status(d.addr, "http://evil.example").await;
    assert!(!other.contains("access-control-allow-origin"), "{other}");
    // The preflight a browser sends before a call with a token allows the
    // authorization header by name (a `*` would not cover it).
    let preflight = http1(
        d.addr,
        &format!(
            "OPTIONS /postfit.v1.ScannerService/StartFrame HTTP/1.1\r\nhost: {}\r\norigin: http://dashboard.lab\r\naccess-control-request-method: POST\r\naccess-control-request-headers: authorization,content-type,x-grpc-web\r\ncontent-length: 0\r\nconnection: close\r\n\r\n",
            d.addr
        ),
        &[],
    )
    .await;
    assert!(preflight.starts_with("http/1.1 200"), "{preflight}");
    assert!(
        preflight.contains("access-control-allow-headers: authorization,content-type"),
        "{preflight}"
    );
    d.stop().await;
    // By default no origin is granted, and a call from another page is not run at
    // all (not merely unreadable): PERMISSION_DENIED naming server.cors_origins.
    let d = TestDaemon::start(small).await;
    let text = grpc_web_status(d.addr, "http://dashboard.lab").await;
    assert!(!text.contains("access-control-allow-origin"), "{text}");
    assert!(text.contains("grpc-status: 7"), "{text}");
    assert!(text.contains("server.cors_origins"), "{text}");
    d.stop().await;
}

/// A page that points its own name at 127.0.0.1 (DNS rebinding) is same-origin to its
/// browser, so no preflight stops it: the daemon itself refuses a call addressed to
/// another name, and the frame it asked for is never started.
#[tokio::test]
async fn a_call_addressed_to_another_name_is_refused_and_runs_nothing() {
    let d = TestDaemon::start(small).await;
    let body = [0u8, 0, 0, 0, 0];
    for (host, origin) in [
        ("evil.example:50051", "http://evil.example:50051"),
        ("evil.example:50051", "https://evil.example"),
        ("127.0.0.1", "https://evil.example"),
    ] {
        let request = format!(
            "POST /postfit.v1.ScannerService/StartFrame HTTP/1.1\r\nhost: {host}\r\ncontent-type: application/grpc-web+proto\r\nx-grpc-web: 1\r\norigin: {origin}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
            body.len()
        );
        let text = http1(d.addr, &request, &body).await;
        assert!(text.contains("grpc-status: 7"), "{host} {origin}: {text}");
    }
    // A plain GET of the dashboard under another name: 403.
    let text = http1(
        d.addr,
        "GET / HTTP/1.1\r\nhost: evil.example:50051\r\nconnection: close\r\n\r\n",
        &[],
    )
    .await;
    assert!(text.starts_with("http/1.1 403"), "{text}");
    let mut c = d.scanner().await;
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert!(status.job.is_none(), "a job was started: {:?}", status.job);
    assert_eq!(status.frames_completed, 0);
    d.stop().await;
}

#[tokio::test]
async fn a_saturated_sensor_or_a_stuck_drive_faults_the_prescan_and_keeps_the_good_fit() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let mut sim = d.simulator().await;
    let mut events = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let job = c
        .start_prescan(pb::StartPrescanRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        wait_job(&mut events, &job.id).await.state,
        pb::JobState::Done as i32
    );
    let good = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    for fault in [pb::SimFault::SensorSaturation, pb::SimFault::StuckDrive] {
        sim.inject_fault(pb::InjectFaultRequest {
            fault: fault as i32,
            ..Default::default()
        })
        .await
        .unwrap();
        let job = c
            .start_prescan(pb::StartPrescanRequest::default())
            .await
            .unwrap()
            .into_inner();
        let ended = wait_job(&mut events, &job.id).await;
        assert_eq!(ended.state, pb::JobState::Failed as i32, "{fault:?}");
        assert!(
            ended.error.contains("did not track"),
            "{fault:?}: {}",
            ended.error
        );
        let status = c
            .get_status(pb::GetStatusRequest {})
            .await
            .unwrap()
            .into_inner();
        assert_eq!(status.state, pb::ScannerState::Fault as i32, "{fault:?}");
        assert_eq!(
            c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner(),
            good,
            "the last good fit stays in force"
        );
        sim.inject_fault(pb::InjectFaultRequest {
            fault: pb::SimFault::None as i32,
            ..Default::default()
        })
        .await
        .unwrap();
    }
    d.stop().await;
}

#[tokio::test]
async fn settings_change_field_by_field_and_bad_ones_change_nothing() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let before = c
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .unwrap()
        .into_inner();
    let update = |s: pb::ScanSettings| pb::UpdateScanSettingsRequest {
        settings: Some(s),
        lease_id: String::new(),
    };
    let after = c
        .update_scan_settings(update(pb::ScanSettings {
            lines: Some(12),
            ..Default::default()
        }))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(after.lines, Some(12));
    assert_eq!(
        pb::ScanSettings {
            lines: before.lines,
            ..after
        },
        before,
        "unset fields keep their values"
    );
    for (bad, field) in [
        (
            pb::ScanSettings {
                pixels: Some(0),
                ..Default::default()
            },
            "settings.pixels",
        ),
        (
            pb::ScanSettings {
                range_um: Some(f64::NAN),
                ..Default::default()
            },
            "settings.range_um",
        ),
        (
            pb::ScanSettings {
                line_rate_hz: Some(1e6),
                ..Default::default()
            },
            "settings.line_rate_hz",
        ),
        (
            pb::ScanSettings {
                fit_order: Some(9),
                ..Default::default()
            },
            "settings.fit_order",
        ),
        (
            pb::ScanSettings {
                refit_policy: 42,
                ..Default::default()
            },
            "settings.refit_policy",
        ),
    ] {
        let err = c.update_scan_settings(update(bad)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(
            err.message().starts_with(field),
            "{field}: {}",
            err.message()
        );
        assert_eq!(
            c.get_scan_settings(pb::GetScanSettingsRequest {})
                .await
                .unwrap()
                .into_inner(),
            after,
            "nothing changed"
        );
    }
    // A fit override that drives beyond 150 V is refused, naming the coefficients.
    let poly = |c: Vec<f64>| Some(pb::Polynomial { coefficients: c });
    let err = c
        .set_fit(pb::SetFitRequest {
            forward: poly(vec![140.0, 30.0, 0.0]),
            backward: poly(vec![100.0, -20.0, 0.0]),
            lock: false,
            lease_id: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange);
    assert!(
        err.message().contains("forward.coefficients"),
        "{}",
        err.message()
    );
    let err = c
        .set_fit(pb::SetFitRequest {
            forward: poly(vec![1.0, 2.0]),
            backward: poly(vec![1.0, 2.0]),
            lock: false,
            lease_id: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert_eq!(
        c.get_fit(pb::GetFitRequest {}).await.unwrap_err().code(),
        Code::NotFound,
        "no fit was installed"
    );
    d.stop().await;
}

#[tokio::test]
async fn a_held_lease_refuses_other_clients_naming_its_holder() {
    let d = TestDaemon::start(small).await;
    let mut a = d.scanner().await;
    let mut b = d.scanner().await;
    let lease = a
        .acquire_control(pb::AcquireControlRequest {
            holder: "acquisition-pc".into(),
            duration_s: 0.0,
        })
        .await
        .unwrap()
        .into_inner();
    let err = b
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(
        err.message().contains("acquisition-pc"),
        "{}",
        err.message()
    );
    let err = b
        .acquire_control(pb::AcquireControlRequest {
            holder: "dashboard".into(),
            duration_s: 0.0,
        })
        .await
        .unwrap_err();
    assert!(
        err.message().contains("acquisition-pc"),
        "{}",
        err.message()
    );
    // Observers are not affected; the holder commands.
    assert_eq!(
        b.get_status(pb::GetStatusRequest {})
            .await
            .unwrap()
            .into_inner()
            .control_holder
            .as_deref(),
        Some("acquisition-pc")
    );
    a.start_prescan(pb::StartPrescanRequest {
        lease_id: lease.lease_id.clone(),
    })
    .await
    .unwrap();
    a.release_control(pb::ReleaseControlRequest {
        lease_id: lease.lease_id,
        ..Default::default()
    })
    .await
    .unwrap();
    d.stop().await;
}

#[tokio::test]
async fn a_second_daemon_on_the_same_data_directory_refuses_to_start() {
    let d = TestDaemon::start(small).await;
    // Why a second daemon on `raw` did not start.
    let second = |raw| async move {
        let settings = postfit::config::Settings::validate(raw).unwrap();
        let listener = tokio::net::TcpListener::bind(settings.listen)
            .await
            .unwrap();
        postfit::daemon::run(
            settings,
            listener,
            tokio_util::sync::CancellationToken::new(),
            |_| {},
        )
        .await
        .unwrap_err()
        .to_string()
    };
    let err = second(common::raw_settings(&d.data_dir)).await;
    assert!(err.contains("in use by another postfitd"), "{err}");
    // The lock comes before the backend: a second daemon whose backend is a DAQ
    // server (none listens at its address) is refused for the directory, without
    // trying the link (it would take the server's one session from the first).
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let nobody = free.local_addr().unwrap();
    drop(free);
    let mut raw = common::raw_settings(&d.data_dir);
    raw.device.kind = "remote".into();
    raw.remote.address = format!("http://{nobody}");
    let err = second(raw).await;
    assert!(err.contains("in use by another postfitd"), "{err}");
    // The first one is unaffected.
    let mut c = d.scanner().await;
    assert!(c.get_status(pb::GetStatusRequest {}).await.is_ok());
    d.stop().await;
}

#[tokio::test]
async fn watching_a_cancelled_frame_ends_at_once_instead_of_waiting_forever() {
    let d = TestDaemon::start(long_frame).await;
    let mut c = d.scanner().await;
    let (mut events, job) = common::start_watched(&mut c, true).await;
    let frame_id = loop {
        let e = events.message().await.unwrap().expect("status stream");
        if let Some(j) = e.status.and_then(|s| s.job)
            && j.id == job.id
            && j.phase.starts_with("line")
        {
            break j.frame_id;
        }
    };
    c.cancel_job(pb::CancelJobRequest {
        id: job.id.clone(),
        lease_id: String::new(),
    })
    .await
    .unwrap();
    assert_eq!(
        wait_job(&mut events, &job.id).await.state,
        pb::JobState::Cancelled as i32
    );
    // By frame id: never stored, not live: NOT_FOUND, not a stream that never ends.
    let by_frame = tokio::time::timeout(
        common::JOB_TIMEOUT,
        c.watch_frame(pb::WatchFrameRequest { id: frame_id }),
    )
    .await
    .expect("WatchFrame answered")
    .unwrap_err();
    assert_eq!(by_frame.code(), Code::NotFound, "{}", by_frame.message());
    // By job id: the job ended without a frame.
    let by_job = c
        .watch_frame(pb::WatchFrameRequest { id: job.id })
        .await
        .unwrap_err();
    assert_eq!(
        by_job.code(),
        Code::FailedPrecondition,
        "{}",
        by_job.message()
    );
    d.stop().await;
}

#[tokio::test]
async fn a_frame_that_may_not_prescan_and_has_no_fit_is_refused_up_front() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.refit_policy = postfit_core::scan::RefitPolicy::Never;
    })
    .await;
    let mut c = d.scanner().await;
    let err = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.message().contains("no fit"), "{}", err.message());
    assert!(
        c.get_job(pb::GetJobRequest { id: String::new() })
            .await
            .is_err()
    );
    d.stop().await;
}

/// A device thread stuck in a scanner call (a driver that never returns) cannot hold
/// the shutdown: once the server has drained (at most shutdown_grace_s), a thread that
/// has shown no sign of life for a second is given up on, said so with what it was
/// doing, and `run` fails (postfitd exits non-zero) instead of hanging. Before, the
/// join ran on the runtime's blocking pool, whose drop waited without limit.
#[tokio::test]
async fn shutdown_with_a_device_thread_stuck_in_a_scanner_call_ends_and_says_why() {
    use postfit::device::{RecordingScanner, SimulatedScanner};
    let scanner = RecordingScanner::new(Box::new(
        SimulatedScanner::new(&Default::default(), 1).unwrap(),
    ));
    let (record, watch) = (scanner.record(), scanner.failures());
    record.lock().unwrap().arm_hang();
    let dir = tempfile::tempdir().unwrap();
    let (daemon, addr, shutdown) = run_on(dir.path(), Box::new(scanner), |raw| {
        raw.server.shutdown_grace_s = 0.5;
        raw.scan.drive_mode = postfit_core::scan::DriveMode::OpenLoop;
    })
    .await;
    let mut c = pb::scanner_service_client::ScannerServiceClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    // The frame's first transfer hangs.
    c.start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap();
    let hung = {
        let watch = watch.clone();
        tokio::task::spawn_blocking(move || watch.wait_hung(common::JOB_TIMEOUT))
            .await
            .unwrap()
    };
    assert!(hung, "the backend call hung");
    let asked = std::time::Instant::now();
    shutdown.cancel();
    let err = tokio::time::timeout(common::JOB_TIMEOUT, daemon)
        .await
        .expect("the shutdown ended")
        .unwrap()
        .expect_err("a stuck device thread is an error");
    let _ = std::io::Write::write_fmt(
        &mut std::io::stderr().lock(),
        format_args!(
            "shutdown with a stuck device thread: returned {:.2} s after the signal (grace 0.5 s + 1 s)\n",
            asked.elapsed().as_secs_f64()
        ),
    );
    let text = err.to_string();
    assert!(
        text.contains("did not stop: it shows no sign of life") && text.contains("stuck"),
        "{text}"
    );
    assert!(
        text.contains("in phase"),
        "it says what the thread was doing: {text}"
    );
    // The call returns at last, and the thread with it.
    watch.release();
}

/// A scanner call that hangs becomes a fault within `device.call_deadline_s`, not a
/// hang: the status (GetStatus and the WatchStatus streams) shows a CRITICAL fault
/// saying the device thread is stuck, health goes NOT_SERVING, a command is refused
/// with UNAVAILABLE at once, and the daemon keeps answering meanwhile.
#[tokio::test]
async fn a_hung_scanner_call_is_a_critical_fault_within_its_deadline_and_the_daemon_answers() {
    use postfit::device::{RecordingScanner, SimulatedScanner};
    let scanner = RecordingScanner::new(Box::new(
        SimulatedScanner::new(&Default::default(), 1).unwrap(),
    ));
    let (record, watch) = (scanner.record(), scanner.failures());
    record.lock().unwrap().arm_hang();
    let dir = tempfile::tempdir().unwrap();
    let (daemon, addr, shutdown) = run_on(dir.path(), Box::new(scanner), |raw| {
        raw.device.call_deadline_s = 0.3;
        raw.scan.drive_mode = postfit_core::scan::DriveMode::OpenLoop;
    })
    .await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut c = pb::scanner_service_client::ScannerServiceClient::new(channel.clone());
    let mut events = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    c.start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap();
    let hung = {
        let watch = watch.clone();
        tokio::task::spawn_blocking(move || watch.wait_hung(common::JOB_TIMEOUT))
            .await
            .unwrap()
    };
    assert!(hung, "the backend call hung");
    // Every status reader is told.
    let fault = tokio::time::timeout(common::JOB_TIMEOUT, async {
        loop {
            let e = events.message().await.unwrap().expect("an event");
            if let Some(f) = e.status.and_then(|s| s.fault)
                && f.severity == pb::FaultSeverity::Critical as i32
            {
                return (e.kind, f);
            }
        }
    })
    .await
    .expect("a critical fault within the deadline");
    assert_eq!(fault.0, pb::EventKind::Fault as i32);
    assert!(
        fault.1.reason.contains("has not answered"),
        "{}",
        fault.1.reason
    );
    assert!(
        fault.1.reason.contains("device.call_deadline_s = 0.3"),
        "{}",
        fault.1.reason
    );
    // GetStatus answers, and says the same.
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Fault as i32);
    assert!(status.fault.unwrap().reason.contains("stuck"));
    // A command is refused at once, naming why.
    let refused = c
        .start_frame(pb::StartFrameRequest::default())
        .await
        .unwrap_err();
    assert_eq!(
        refused.code(),
        tonic::Code::Unavailable,
        "{}",
        refused.message()
    );
    assert!(
        refused.message().contains("has not answered"),
        "{}",
        refused.message()
    );
    // Health says the scanner is not served.
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let answer = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        answer.status,
        tonic_health::pb::health_check_response::ServingStatus::NotServing as i32
    );
    // Released, the call fails as a lost device; the daemon stops (by itself on the
    // critical fault, or at the shutdown) and the test's threads end.
    watch.release();
    shutdown.cancel();
    let _ = tokio::time::timeout(common::JOB_TIMEOUT, daemon)
        .await
        .expect("the daemon stopped");
}

/// Runs the daemon in `data_dir` on `scanner` with the test settings and `tweak`;
/// returns its task (its result is how it stopped), address and shutdown.
async fn run_on(
    data_dir: &std::path::Path,
    scanner: Box<dyn postfit::device::Scanner>,
    tweak: impl FnOnce(&mut postfit::config::RawSettings),
) -> (
    tokio::task::JoinHandle<Result<postfit::daemon::StopReport, postfit::daemon::DaemonError>>,
    std::net::SocketAddr,
    tokio_util::sync::CancellationToken,
) {
    let mut raw = common::raw_settings(data_dir);
    tweak(&mut raw);
    let settings = postfit::config::Settings::validate(raw).unwrap();
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let shutdown = tokio_util::sync::CancellationToken::new();
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
    let options = postfit::daemon::RunOptions {
        scanner: Some(postfit::daemon::ScannerOverride::new(scanner)),
        ..Default::default()
    };
    let daemon = tokio::spawn(postfit::daemon::run_with(
        settings,
        listener,
        shutdown.clone(),
        move |_| {
            let _ = ready_tx.send(());
        },
        options,
    ));
    ready_rx.await.unwrap();
    (daemon, addr, shutdown)
}

/// Two frames of one 0.5 µm line at 2 lines/s; the second's refinement record.
async fn second_frames_refinement(track_drift: bool) -> pb::Refinement {
    let d = TestDaemon::start(move |raw| {
        raw.scan.pixels = 32;
        raw.scan.lines = 16;
        raw.scan.range_um = 0.5;
        raw.scan.line_rate_hz = 2.0;
        raw.scan.track_drift = track_drift;
    })
    .await;
    let mut c = d.scanner().await;
    frame(&mut c).await;
    let second = frame(&mut c).await;
    d.stop().await;
    second
        .fit
        .expect("a postfit frame has its fit")
        .refinement
        .expect("refined")
}

#[tokio::test]
async fn drift_of_more_than_3_per_cent_of_a_small_range_is_corrected_in_one_step_only_where_it_is_tracked()
 {
    // The rule (src/device/prescan.rs, carried_step_below_um): a carried drive whose
    // first pass is off by more than 3 % of the range (15 nm at 0.5 µm) but at most
    // 200 nm (2 lines/s: the offset is corrected live) is corrected in that one step
    // when the frame tracks its drift, and refined on, pass by pass, when it does not.
    let tracked = second_frames_refinement(true).await;
    assert!(tracked.carried, "{tracked:?}");
    let first_nm = tracked.errors_nm[0];
    assert!(
        first_nm > 15.0 && first_nm <= 200.0,
        "the scenario no longer drifts between 3 % and the allowance: {tracked:?}"
    );
    assert_eq!(
        tracked.stop,
        pb::RefinementStop::Carried as i32,
        "{tracked:?}"
    );
    assert_eq!(tracked.errors_nm.len(), 1, "{tracked:?}");

    let untracked = second_frames_refinement(false).await;
    assert!(
        untracked.errors_nm[0] > 15.0,
        "the scenario no longer drifts over 3 %: {untracked:?}"
    );
    assert_ne!(
        untracked.stop,
        pb::RefinementStop::Carried as i32,
        "{untracked:?}"
    );
    assert!(untracked.errors_nm.len() > 1, "{untracked:?}");
}

/// A stored frame's record (its JSON file).
fn frame_record(d: &TestDaemon, frame_id: &str) -> serde_json::Value {
    let path = d
        .data_dir
        .join("frames")
        .join(frame_id)
        .join(format!("{frame_id}.json"));
    serde_json::from_slice(&std::fs::read(&path).expect("the frame's record")).unwrap()
}

/// A record's rate (`started_rate_v_per_line`, `measured_rate_v_per_line`): its two
/// halves, or `None` when absent.
fn rate_of(tracking: &serde_json::Value, key: &str) -> Option<[f64; 2]> {
    let values = tracking.get(key)?.as_array()?;
    assert_eq!(values.len(), 2, "{tracking}");
    Some([0, 1].map(|i| values[i].as_f64().expect("a number")))
}

#[tokio::test]
async fn the_next_frame_of_the_same_line_starts_its_drift_tracking_from_the_last_ones_rate() {
    // The rule (src/device/scheme.rs, DriftRate::at): a frame's tracker starts from
    // the rate the last tracked frame of the same line measured, scaled down by one
    // factor below 1 (the later time since the move to the line: creep slows), and
    // from no rate on the first frame after a move to the line or a park, or once
    // the last image ended longer ago than it lasted. The records say which.
    let d = TestDaemon::start(|raw| {
        raw.scan.pixels = 32;
        // 64 lines: a 6.4 s image, so that no case below passes by the rate's expiry
        // but the last one.
        raw.scan.lines = 64;
        raw.scan.range_um = 1.0;
        raw.scan.line_rate_hz = 10.0;
    })
    .await;
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    let set_range = |range_um: f64| pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            range_um: Some(range_um),
            ..Default::default()
        }),
        lease_id: String::new(),
    };
    let mut ids = Vec::new();
    ids.push(frame(&mut c).await.id); // 0: the first on the line
    ids.push(frame(&mut c).await.id); // 1: from 0's rate
    c.update_scan_settings(set_range(2.0)).await.unwrap();
    ids.push(frame(&mut c).await.id); // 2: another line
    c.update_scan_settings(set_range(1.0)).await.unwrap();
    ids.push(frame(&mut c).await.id); // 3: back, after a move: from none
    ids.push(frame(&mut c).await.id); // 4: from 3's rate
    // A frame cancelled in its lines parks: the next starts from none.
    let (mut events, job) = common::start_watched(&mut c, true).await;
    loop {
        let e = events.message().await.unwrap().expect("status stream");
        if e.status
            .and_then(|s| s.job)
            .is_some_and(|j| j.id == job.id && j.phase.starts_with("line"))
        {
            break;
        }
    }
    c.cancel_job(pb::CancelJobRequest {
        id: job.id.clone(),
        lease_id: String::new(),
    })
    .await
    .unwrap();
    assert_eq!(
        wait_job(&mut events, &job.id).await.state,
        pb::JobState::Cancelled as i32
    );
    ids.push(frame(&mut c).await.id); // 5: after the park: from none
    // Long after the last image (its length is 6.4 s): from none.
    sim.advance_clock(pb::AdvanceClockRequest {
        seconds: 10.0,
        lease_id: String::new(),
    })
    .await
    .unwrap();
    ids.push(frame(&mut c).await.id); // 6: too late: from none
    let frames: Vec<_> = ids.iter().map(|id| frame_record(&d, id)).collect();
    d.stop().await;
    let records: Vec<_> = frames.iter().map(|f| f["drift_tracking"].clone()).collect();
    let time = |i: usize, key: &str| frames[i][key].as_f64().expect(key);
    let started = |i: usize| rate_of(&records[i], "started_rate_v_per_line");
    let measured = |i: usize| {
        rate_of(&records[i], "measured_rate_v_per_line")
            .unwrap_or_else(|| panic!("frame {i} measured its drift: {}", records[i]))
    };
    for i in [0, 2, 3, 5, 6] {
        assert_eq!(started(i), None, "frame {i}: {}", records[i]);
    }
    for (from, to) in [(0, 1), (3, 4)] {
        let (m, s) = (measured(from), started(to).expect("started from a rate"));
        assert!(m.iter().all(|v| v.is_finite() && *v != 0.0), "{m:?}");
        // One rate for both halves (drift moves the whole loop): the two halves'
        // mean, scaled.
        assert!((s[0] - s[1]).abs() < 1e-12, "frame {to}: {s:?} from {m:?}");
        let scale = s[0] / (0.5 * (m[0] + m[1]));
        // The scale from the records' times alone: the move to the line at the first
        // frame's start (its lines' end less its duration), the rate measured a
        // quarter image before that end, wanted over the next frame's first lead-in
        // line (its 2 lead-in lines of 0.1 s before its image; the tracker carries
        // the rate on from there, slowing as creep does).
        let image = 64.0 / 10.0;
        let moved = time(from, "started_device_s") + image - time(from, "duration_s");
        let measured_at = time(from, "started_device_s") + 0.75 * image;
        let wanted_at = time(to, "started_device_s") - 2.0 * 0.1 + 0.5 * 0.1;
        let expected = (measured_at - moved) / (wanted_at - moved);
        assert!(expected > 0.0 && expected < 1.0, "{expected}");
        // To 2 % (the ramp to the line's start before the lead-in: milliseconds).
        assert!(
            (scale / expected - 1.0).abs() < 0.02,
            "frame {to}: scale {scale}, from the times {expected}"
        );
    }
}
