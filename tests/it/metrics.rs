//! Prometheus metrics as a scraper sees them: the real daemon, `GET /metrics` over
//! loopback with a plain HTTP client, the exposition read by an independent parser
//! (`prometheus-parse`), every figure checked against what the gRPC API reports.

use crate::common;

use std::net::SocketAddr;

use common::{TestDaemon, small};
use http_body_util::BodyExt;
use postfit::api::pb;
use prometheus_parse::{Scrape, Value};

/// One HTTP/1.1 GET: status, content type, body.
async fn get(addr: SocketAddr, path: &str, accept: Option<&str>) -> (u16, String, String) {
    let stream = tokio::net::TcpStream::connect(addr)
        .await
        .expect("connect to the metrics port");
    let (mut sender, conn) =
        hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(stream))
            .await
            .expect("http handshake");
    tokio::spawn(conn);
    let mut request = hyper::Request::get(path).header(hyper::header::HOST, addr.to_string());
    if let Some(accept) = accept {
        request = request.header(hyper::header::ACCEPT, accept);
    }
    let response = sender
        .send_request(
            request
                .body(http_body_util::Empty::<hyper::body::Bytes>::new())
                .unwrap(),
        )
        .await
        .expect("response");
    let status = response.status().as_u16();
    let content_type = response
        .headers()
        .get(hyper::header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let body = response.into_body().collect().await.unwrap().to_bytes();
    (
        status,
        content_type,
        String::from_utf8(body.to_vec()).expect("utf-8 exposition"),
    )
}

/// Scrapes and parses `/metrics`.
pub(crate) async fn scrape(addr: SocketAddr) -> Scrape {
    let (status, content_type, body) = get(addr, "/metrics", None).await;
    assert_eq!(status, 200, "{body}");
    assert!(
        content_type.starts_with("text/plain; version=0.0.4"),
        "{content_type}"
    );
    Scrape::parse(body.lines().map(|l| Ok(l.to_string()))).expect("parse the exposition")
}

/// The value of the one sample `name{labels…}`.
pub(crate) fn value(s: &Scrape, name: &str, labels: &[(&str, &str)]) -> f64 {
    let found: Vec<_> = s
        .samples
        .iter()
        .filter(|x| x.metric == name && labels.iter().all(|(k, v)| x.labels.get(k) == Some(*v)))
        .collect();
    assert_eq!(
        found.len(),
        1,
        "{name}{labels:?}: {} samples, want one",
        found.len()
    );
    match found[0].value {
        Value::Counter(v) | Value::Gauge(v) | Value::Untyped(v) => v,
        ref other => panic!("{name}: not a plain value: {other:?}"),
    }
}

/// Scrapes until `done` holds (the metrics task follows the device's events on its own
/// schedule); at most `POLLS` scrapes, 10 ms apart.
async fn scrape_until(addr: SocketAddr, what: &str, done: impl Fn(&Scrape) -> bool) -> Scrape {
    const POLLS: usize = 1000;
    for _ in 0..POLLS {
        let s = scrape(addr).await;
        if done(&s) {
            return s;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    panic!("{what}: not seen in {POLLS} scrapes");
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * b.abs().max(1.0)
}

#[tokio::test]
async fn two_frames_show_in_the_metrics_as_the_api_reports_them() {
    let d = TestDaemon::start(small).await;
    let addr = d.metrics_addr.expect("metrics are on by default");
    let mut c = d.scanner().await;

    // Before anything ran: every series is there, at zero; the scanner idles.
    let s = scrape(addr).await;
    for outcome in ["done", "failed", "cancelled"] {
        for kind in ["prescan", "frame"] {
            assert_eq!(
                value(
                    &s,
                    "postfit_jobs_total",
                    &[("kind", kind), ("outcome", outcome)]
                ),
                0.0
            );
        }
    }
    assert_eq!(
        value(&s, "postfit_scanner_state", &[("state", "idle")]),
        1.0
    );
    assert_eq!(
        value(
            &s,
            "postfit_build_info",
            &[("version", env!("CARGO_PKG_VERSION"))]
        ),
        1.0
    );
    // Every family has its help text.
    for sample in &s.samples {
        let family = ["_bucket", "_sum", "_count"]
            .iter()
            .find_map(|suffix| sample.metric.strip_suffix(suffix))
            .filter(|base| s.docs.contains_key(*base))
            .unwrap_or(&sample.metric);
        assert!(sample.metric.starts_with("postfit_"), "{}", sample.metric);
        assert!(
            s.docs.get(family).is_some_and(|h| !h.is_empty()),
            "{family} has no help"
        );
    }

    let first = common::frame(&mut c).await;
    let second = common::frame(&mut c).await;
    let status = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let s = scrape_until(addr, "both frame jobs counted, scanner idle", |s| {
        value(
            s,
            "postfit_jobs_total",
            &[("kind", "frame"), ("outcome", "done")],
        ) == 2.0
            && value(s, "postfit_scanner_state", &[("state", "idle")]) == 1.0
            && value(s, "postfit_prescan_duration_seconds_count", &[]) == 2.0
    })
    .await;
    let fit = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    let prescan = c
        .get_prescan(pb::GetPrescanRequest { id: String::new() })
        .await
        .unwrap()
        .into_inner();
    let first_prescan = c
        .get_prescan(pb::GetPrescanRequest {
            id: first.prescan_id.clone(),
        })
        .await
        .unwrap()
        .into_inner();

    // Jobs: the frames' prescans are part of the frame jobs.
    for (kind, outcome) in [
        ("frame", "failed"),
        ("frame", "cancelled"),
        ("prescan", "done"),
    ] {
        assert_eq!(
            value(
                &s,
                "postfit_jobs_total",
                &[("kind", kind), ("outcome", outcome)]
            ),
            0.0
        );
    }
    assert_eq!(value(&s, "postfit_metrics_events_lagged_total", &[]), 0.0);
    assert_eq!(
        value(&s, "postfit_frames_completed_total", &[]),
        status.frames_completed as f64
    );
    assert_eq!(status.frames_completed, 2);

    // The fit in force: residuals as GetFit reports them.
    let residual = fit.residual.expect("fit residual");
    for (direction, want) in [
        ("forward", residual.forward_rms_v),
        ("backward", residual.backward_rms_v),
    ] {
        let got = value(
            &s,
            "postfit_fit_residual_volts",
            &[("direction", direction)],
        );
        assert!(got.is_finite() && got > 0.0, "{direction}: {got}");
        assert!(close(got, want), "{direction}: {got} vs GetFit {want}");
    }

    // Durations: the sum of both prescans' device time; the fit (refinement) is the
    // rest of each frame's prescan_duration_s.
    let prescans_s = first_prescan.duration_s + prescan.duration_s;
    assert!(close(
        value(&s, "postfit_prescan_duration_seconds_sum", &[]),
        prescans_s
    ));
    // A frame's learning also counts the lead-in lines it added to learn the drift's
    // rate (the first frame: the lead-in its settings record beyond the 2 asked).
    let added_s = |f: &pb::Frame| {
        let s = f.settings.as_ref().unwrap();
        f64::from(s.lead_in_cycles.unwrap() - 2) / s.line_rate_hz.unwrap()
    };
    assert!(added_s(&first) > 0.0 && added_s(&second) == 0.0);
    let fits_s = (first.prescan_duration_s - added_s(&first) - first_prescan.duration_s)
        + (second.prescan_duration_s - added_s(&second) - prescan.duration_s);
    assert!(fits_s > 0.0, "small() refines: the fit takes device time");
    let got = value(&s, "postfit_fit_duration_seconds_sum", &[]);
    assert!((got - fits_s).abs() < 1e-9, "{got} vs {fits_s}");
    assert_eq!(value(&s, "postfit_fit_duration_seconds_count", &[]), 2.0);
    assert_eq!(value(&s, "postfit_fit_compute_seconds_count", &[]), 2.0);
    let compute_s = value(&s, "postfit_fit_compute_seconds_sum", &[]);
    assert!(compute_s > 0.0 && compute_s.is_finite(), "{compute_s}");

    // The last frame: drift from the first frame's fit, and its truth.
    let drift = second
        .drift_since_previous_fit_v
        .expect("the second frame has a previous fit");
    assert!(close(value(&s, "postfit_fit_drift_volts", &[]), drift));
    let truth = second.truth.expect("simulated frames carry their truth");
    for (name, want) in [
        (
            "postfit_frame_position_error_rms_ratio",
            truth.rms_error_pct / 100.0,
        ),
        (
            "postfit_frame_position_error_max_ratio",
            truth.max_error_pct / 100.0,
        ),
        (
            "postfit_frame_position_noise_rms_meters",
            truth.noise_rms_nm * 1e-9,
        ),
        (
            "postfit_frame_position_ringing_rms_meters",
            truth.ringing_rms_nm * 1e-9,
        ),
        (
            "postfit_frame_height_error_rms_meters",
            truth
                .height_rms_error_nm
                .expect("the simulator knows its sample")
                * 1e-9,
        ),
        (
            "postfit_frame_fine_contrast_ratio",
            truth.fine_contrast_ratio.unwrap_or(f64::NAN),
        ),
    ] {
        if name == "postfit_frame_fine_contrast_ratio" && want.is_nan() {
            // Not resolved at these pixels: the gauge is not set.
            assert!(s.samples.iter().all(|x| x.metric != name), "{name} set");
            continue;
        }
        let got = value(&s, name, &[("drive_mode", "postfit")]);
        assert!(
            want > 0.0 && (got - want).abs() <= 1e-9 * want,
            "{name}: {got} vs {want}"
        );
    }

    // The device: state set, fault, time, lateness.
    let states: f64 = [
        "idle",
        "prescanning",
        "fitting",
        "scanning",
        "parking",
        "fault",
    ]
    .iter()
    .map(|st| value(&s, "postfit_scanner_state", &[("state", st)]))
    .sum();
    assert_eq!(states, 1.0);
    assert_eq!(value(&s, "postfit_scanner_fault", &[]), 0.0);
    // Read at the scrape, after the GetStatus above: no earlier than it.
    assert!(value(&s, "postfit_device_time_seconds", &[]) >= status.device_time_s);
    assert!(status.device_time_s >= second.started_device_s);
    let lateness = value(&s, "postfit_device_max_lateness_seconds", &[]);
    assert!(
        lateness.is_finite() && lateness >= status.max_lateness_s,
        "{lateness}"
    );
    d.stop().await;
}

#[tokio::test]
async fn stream_clients_are_counted_while_open() {
    let d = TestDaemon::start(small).await;
    let addr = d.metrics_addr.expect("metrics are on by default");
    let mut c = d.scanner().await;
    let status_clients = |s: &Scrape| value(s, "postfit_stream_clients", &[("stream", "status")]);
    assert_eq!(status_clients(&scrape(addr).await), 0.0);
    let mut watch = c
        .watch_status(pb::WatchStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    // The first message is the snapshot: the stream is open on the server.
    watch.message().await.unwrap().expect("snapshot");
    let s = scrape(addr).await;
    assert_eq!(status_clients(&s), 1.0);
    assert_eq!(
        value(&s, "postfit_stream_clients", &[("stream", "telemetry")]),
        0.0
    );
    let telemetry = c
        .watch_telemetry(pb::WatchTelemetryRequest { rate_hz: 0.0 })
        .await
        .unwrap()
        .into_inner();
    let s = scrape(addr).await;
    assert_eq!(
        value(&s, "postfit_stream_clients", &[("stream", "telemetry")]),
        1.0
    );
    drop(watch);
    scrape_until(addr, "the closed WatchStatus uncounted", |s| {
        status_clients(s) == 0.0
    })
    .await;
    // Telemetry is untouched by the other stream's end.
    let s = scrape(addr).await;
    assert_eq!(
        value(&s, "postfit_stream_clients", &[("stream", "telemetry")]),
        1.0
    );
    drop(telemetry);
    scrape_until(addr, "the closed WatchTelemetry uncounted", |s| {
        value(s, "postfit_stream_clients", &[("stream", "telemetry")]) == 0.0
    })
    .await;
    d.stop().await;
}

#[tokio::test]
async fn only_get_metrics_is_served_and_openmetrics_on_request() {
    let d = TestDaemon::start(small).await;
    let addr = d.metrics_addr.expect("metrics are on by default");
    let (status, _, _) = get(addr, "/", None).await;
    assert_eq!(status, 404);
    let (status, _, _) = get(addr, "/metrics/x", None).await;
    assert_eq!(status, 404);
    let (status, content_type, body) = get(
        addr,
        "/metrics",
        Some("application/openmetrics-text;version=1.0.0,text/plain;version=0.0.4;q=0.5"),
    )
    .await;
    assert_eq!(status, 200);
    assert!(
        content_type.starts_with("application/openmetrics-text"),
        "{content_type}"
    );
    assert!(body.ends_with("# EOF\n"), "{body}");
    assert!(body.contains("# TYPE postfit_jobs counter\n"), "{body}");
    d.stop().await;
}

#[tokio::test]
async fn metrics_disabled_bind_nothing_and_a_taken_port_stops_the_start() {
    // Hold a port: a daemon that tried to listen there would fail to start.
    let taken = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = taken.local_addr().unwrap().port();
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.metrics.enabled = false;
        raw.metrics.listen = format!("127.0.0.1:{port}");
    })
    .await;
    assert_eq!(d.metrics_addr, None);
    let mut c = d.scanner().await;
    assert!(c.get_status(pb::GetStatusRequest {}).await.is_ok());
    d.stop().await;

    // Enabled on the taken port: a startup error that names the key, before serving.
    let dir = tempfile::tempdir().unwrap();
    let mut raw = postfit::config::RawSettings::default();
    raw.server.listen = "127.0.0.1:0".into();
    raw.device.clock = postfit::device::ClockKind::Virtual;
    raw.storage.data_dir = dir.path().to_path_buf();
    raw.metrics.listen = format!("127.0.0.1:{port}");
    let settings = postfit::config::Settings::validate(raw).unwrap();
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .unwrap();
    let mut readied = false;
    let err = postfit::daemon::run(
        settings,
        listener,
        tokio_util::sync::CancellationToken::new(),
        |_| readied = true,
    )
    .await
    .unwrap_err();
    assert!(!readied);
    let err = err.to_string();
    assert!(
        err.contains(&format!("127.0.0.1:{port}")) && err.contains("metrics.listen"),
        "{err}"
    );
    drop(taken);
}

#[tokio::test]
async fn a_fault_shows_its_severity_and_the_failed_job() {
    let d = TestDaemon::start(small).await;
    let addr = d.metrics_addr.expect("metrics on");
    let (mut c, mut sim) = (d.scanner().await, d.simulator().await);
    sim.inject_fault(pb::InjectFaultRequest {
        fault: pb::SimFault::SensorDropout as i32,
        ..Default::default()
    })
    .await
    .unwrap();
    assert_eq!(
        common::run_job(&mut c, false).await.state,
        pb::JobState::Failed as i32
    );
    let s = scrape_until(addr, "the failed prescan", |s| {
        value(
            s,
            "postfit_jobs_total",
            &[("kind", "prescan"), ("outcome", "failed")],
        ) == 1.0
    })
    .await;
    // Severity ERROR = 2; the state set says fault.
    assert_eq!(value(&s, "postfit_scanner_fault", &[]), 2.0);
    assert_eq!(
        value(&s, "postfit_scanner_state", &[("state", "fault")]),
        1.0
    );
    assert_eq!(value(&s, "postfit_slew_limited_samples_total", &[]), 0.0);
    d.stop().await;
}

/// One raw HTTP/1.1 request on `tcp` (written whole); what the server sends until it
/// closes the connection or sends a complete head and `Content-Length` body.
async fn raw_request(tcp: &mut tokio::net::TcpStream, request: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    // A write may fail when the server has already closed: that is an answer too.
    if tcp.write_all(request.as_bytes()).await.is_err() {
        return String::new();
    }
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        let read = tokio::time::timeout(std::time::Duration::from_secs(60), tcp.read(&mut buf))
            .await
            .expect("no answer and no close within a minute");
        match read {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
        }
        let text = String::from_utf8_lossy(&got);
        if let Some(head_end) = text.find("\r\n\r\n") {
            let length = text[..head_end]
                .lines()
                .find_map(|l| {
                    l.to_ascii_lowercase()
                        .strip_prefix("content-length:")
                        .map(|v| v.trim().parse::<usize>().unwrap())
                })
                .unwrap_or(0);
            if got.len() >= head_end + 4 + length {
                break;
            }
        }
    }
    String::from_utf8_lossy(&got).into_owned()
}

/// Reads until the server closes `tcp` (at most a minute); whether it sent nothing.
async fn closed_without_a_word(tcp: &mut tokio::net::TcpStream) -> bool {
    use tokio::io::AsyncReadExt;
    let mut buf = [0u8; 64];
    let read = tokio::time::timeout(std::time::Duration::from_secs(60), tcp.read(&mut buf))
        .await
        .expect("the connection was still open after a minute");
    matches!(read, Ok(0) | Err(_))
}

#[tokio::test]
async fn the_metrics_port_closes_idle_connections_as_the_grpc_port_does() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.idle_timeout_s = 1.0;
    })
    .await;
    let addr = d.metrics_addr.expect("metrics served");
    // Silent from the start: closed.
    let mut silent = tokio::net::TcpStream::connect(addr).await.unwrap();
    assert!(closed_without_a_word(&mut silent).await);
    // One scrape, then silence on the kept-alive connection: closed after the answer.
    let mut kept = tokio::net::TcpStream::connect(addr).await.unwrap();
    let answer = raw_request(
        &mut kept,
        &format!("GET /metrics HTTP/1.1\r\nhost: {addr}\r\n\r\n"),
    )
    .await;
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    assert!(closed_without_a_word(&mut kept).await);
    d.stop().await;
}

#[tokio::test]
async fn the_metrics_port_caps_a_peers_connections_and_answers_only_its_own_host() {
    const PER_PEER: usize = 4;
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.max_connections_per_peer = PER_PEER;
    })
    .await;
    let addr = d.metrics_addr.expect("metrics served");
    let scrape = format!("GET /metrics HTTP/1.1\r\nhost: {addr}\r\n\r\n");
    // PER_PEER connections from 127.0.0.1, one of them scraping: all admitted (the
    // answer proves the last one is tracked before the next connects).
    let mut held = Vec::new();
    for _ in 0..PER_PEER - 1 {
        held.push(tokio::net::TcpStream::connect(addr).await.unwrap());
    }
    let mut scraper = tokio::net::TcpStream::connect(addr).await.unwrap();
    let answer = raw_request(&mut scraper, &scrape).await;
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    // One more from the same address is closed unanswered.
    let mut one_more = tokio::net::TcpStream::connect(addr).await.unwrap();
    let refused = raw_request(&mut one_more, &scrape).await;
    assert_eq!(
        refused, "",
        "past max_connections_per_peer the server answered"
    );
    // The admitted ones are still served.
    let again = raw_request(&mut scraper, &scrape).await;
    assert!(again.starts_with("HTTP/1.1 200"), "{again}");
    // The loopback Host check of the gRPC port: a foreign Host, a missing Host and a
    // foreign page are refused with 403; the daemon's own name is answered.
    drop(held);
    let cases = [
        ("host: evil.example\r\n".to_string(), "403"),
        (String::new(), "403"),
        (
            format!("host: {addr}\r\norigin: http://evil.example\r\n"),
            "403",
        ),
        (format!("host: localhost:{}\r\n", addr.port()), "200"),
    ];
    for (headers, code) in cases {
        let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
        let answer = raw_request(
            &mut tcp,
            &format!("GET /metrics HTTP/1.1\r\n{headers}connection: close\r\n\r\n"),
        )
        .await;
        assert!(
            answer.starts_with(&format!("HTTP/1.1 {code}")),
            "{headers:?}: {answer}"
        );
    }
    d.stop().await;
}
