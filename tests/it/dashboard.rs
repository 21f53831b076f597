//! The lab dashboard (issue 10): the page served at `/` beside gRPC and gRPC-Web on one
//! port, its frame downloads under the API's auth, and the page itself in a real
//! browser (Debian's chromium driven by playwright-core: `web/tests/dashboard.mjs`).
//!
//! The browser tests need `node`, `/usr/bin/chromium` (or `POSTFIT_CHROMIUM`) and
//! `web/node_modules` (`npm ci` in `web/`). Without them they say SKIPPED, and why, on
//! the terminal and pass; under `CI=true` a missing piece fails them.

use std::io::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use http_body_util::BodyExt;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};

use crate::common::{self, TestDaemon};
use postfit::api::pb;
use postfit::api::{Role, TokenSettings};
use postfit::config::RawSettings;

const OBSERVER: &str = "observer-token-0123456789";
const OPERATOR: &str = "operator-token-0123456789";

/// Longest one browser scenario may take (chromium start included) before it fails.
const BROWSER_TIMEOUT: Duration = Duration::from_secs(120);

/// One browser at a time: two cores, and timings stay sane.
static BROWSER: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// An HTTP/1.1 answer: status, headers, body.
struct Answer {
    status: u16,
    headers: http::HeaderMap,
    body: Vec<u8>,
}

impl Answer {
    fn header(&self, name: &str) -> &str {
        self.headers
            .get(name)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
    }
}

/// One HTTP/1.1 request to `addr`.
async fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: Vec<u8>,
) -> Answer {
    let stream = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let (mut sender, conn) =
        hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(stream))
            .await
            .expect("http handshake");
    tokio::spawn(conn);
    let mut request = hyper::Request::builder()
        .method(method)
        .uri(path)
        .header(hyper::header::HOST, addr.to_string());
    for (k, v) in headers {
        request = request.header(*k, *v);
    }
    let response = sender
        .send_request(
            request
                .body(http_body_util::Full::new(hyper::body::Bytes::from(body)))
                .expect("request"),
        )
        .await
        .expect("response");
    let status = response.status().as_u16();
    let headers = response.headers().clone();
    let body = response
        .into_body()
        .collect()
        .await
        .expect("body")
        .to_bytes()
        .to_vec();
    Answer {
        status,
        headers,
        body,
    }
}

async fn get(addr: SocketAddr, path: &str, token: Option<&str>) -> Answer {
    let auth = token.map(|t| format!("Bearer {t}"));
    let headers: Vec<(&str, &str)> = auth
        .as_deref()
        .map(|a| vec![("authorization", a)])
        .unwrap_or_default();
    http(addr, "GET", path, &headers, Vec::new()).await
}

fn tokens(raw: &mut RawSettings) {
    let t = |name: &str, role, token: &str| TokenSettings {
        name: name.into(),
        role,
        token: token.into(),
    };
    raw.auth.tokens = vec![
        t("wall-screen", Role::Observer, OBSERVER),
        t("afm", Role::Operator, OPERATOR),
    ];
}

/// 32 × 16 pixels at 10 lines/s: a frame takes milliseconds on the virtual clock.
/// Adds the observer's bearer token to a call.
fn observer_token(mut r: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    r.metadata_mut().insert(
        "authorization",
        format!("Bearer {OBSERVER}").parse().expect("header"),
    );
    Ok(r)
}

/// A client of `d` that calls with the observer's token.
async fn observer_client(
    d: &TestDaemon,
) -> pb::scanner_service_client::ScannerServiceClient<
    tonic::service::interceptor::InterceptedService<
        tonic::transport::Channel,
        fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status>,
    >,
> {
    pb::scanner_service_client::ScannerServiceClient::with_interceptor(
        d.channel().await,
        observer_token as fn(_) -> _,
    )
}

fn small_frame(raw: &mut RawSettings) {
    raw.scan.pixels = 32;
    raw.scan.lines = 16;
    raw.scan.line_rate_hz = 10.0;
    raw.scan.refine_iterations = 0;
}

#[tokio::test]
async fn the_page_is_served_at_the_root_beside_grpc_and_grpc_web() {
    let d = TestDaemon::start(small_frame).await;
    let page = get(d.addr, "/", None).await;
    assert_eq!(page.status, 200);
    assert_eq!(page.header("content-type"), "text/html; charset=utf-8");
    let html = String::from_utf8(page.body).expect("utf-8");
    assert!(html.contains("data-testid=\"frame-trace\""), "{html}");
    assert!(html.contains("src=\"app.js\""), "{html}");
    let js = get(d.addr, "/app.js", None).await;
    assert_eq!(js.status, 200);
    assert_eq!(js.header("content-type"), "text/javascript; charset=utf-8");
    assert!(js.body.len() > 10_000, "{} bytes of script", js.body.len());
    let css = get(d.addr, "/app.css", None).await;
    assert_eq!(css.header("content-type"), "text/css; charset=utf-8");
    assert!(page.headers.contains_key("content-security-policy"));
    // Revalidation: the same ETag answers 304.
    let etag = js.header("etag").to_owned();
    let again = http(
        d.addr,
        "GET",
        "/app.js",
        &[("if-none-match", etag.as_str())],
        Vec::new(),
    )
    .await;
    assert_eq!(again.status, 304);

    // gRPC on the same port.
    let mut client = d.scanner().await;
    let status = client
        .get_status(pb::GetStatusRequest {})
        .await
        .expect("GetStatus over gRPC")
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Idle as i32);

    // gRPC-Web on the same port: an empty GetStatusRequest, framed.
    let web = http(
        d.addr,
        "POST",
        "/postfit.v1.ScannerService/GetStatus",
        &[
            ("content-type", "application/grpc-web+proto"),
            ("x-grpc-web", "1"),
        ],
        vec![0, 0, 0, 0, 0],
    )
    .await;
    assert_eq!(web.status, 200);
    assert_eq!(web.header("content-type"), "application/grpc-web+proto");
    let body = String::from_utf8_lossy(&web.body);
    assert!(body.contains("grpc-status:0"), "{body}");
    d.stop().await;
}

/// The page's client knows only ScannerService, as the daemon has it: the descriptors
/// its bundle embeds (protobuf-es `fileDesc("…")`, a base64 string literal whose name
/// the minifier changes) hold no SimulatorService,
/// which a daemon of real hardware does not serve, and their ScannerService has the
/// daemon's methods.
#[tokio::test]
async fn the_bundle_embeds_only_the_service_every_daemon_serves() {
    use base64::Engine as _;
    use prost::Message as _;
    let d = TestDaemon::start(small_frame).await;
    let js = String::from_utf8(get(d.addr, "/app.js", None).await.body).expect("utf-8");
    d.stop().await;
    // Every string literal that is base64 of a FileDescriptorProto naming a .proto
    // file (a descriptor begins with its name, field 1: base64 "C").
    let embedded: Vec<prost_types::FileDescriptorProto> = js
        .split('"')
        .filter(|text| {
            text.len() > 16
                && text.starts_with('C')
                && text
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"+/=".contains(&b))
        })
        .filter_map(|text| {
            let bytes = base64::engine::general_purpose::STANDARD_NO_PAD
                .decode(text.trim_end_matches('='))
                .ok()?;
            let file = prost_types::FileDescriptorProto::decode(&bytes[..]).ok()?;
            file.name().ends_with(".proto").then_some(file)
        })
        .collect();
    assert!(
        embedded
            .iter()
            .any(|f| f.name() == "postfit/v1/scanner.proto"),
        "{:?}",
        embedded.iter().map(|f| f.name()).collect::<Vec<_>>()
    );
    let services: Vec<String> = embedded
        .iter()
        .flat_map(|f| {
            f.service
                .iter()
                .map(|s| format!("{}.{}", f.package(), s.name()))
        })
        .collect();
    assert_eq!(services, ["postfit.v1.ScannerService"]);
    let methods = |s: &prost_types::ServiceDescriptorProto| -> Vec<String> {
        s.method.iter().map(|m| m.name().to_owned()).collect()
    };
    let daemon = prost_types::FileDescriptorSet::decode(postfit::api::pb::FILE_DESCRIPTOR_SET)
        .expect("the daemon's descriptor set");
    let scanner = |files: &[prost_types::FileDescriptorProto]| {
        files
            .iter()
            .flat_map(|f| &f.service)
            .find(|s| s.name() == "ScannerService")
            .map(methods)
    };
    assert_eq!(scanner(&embedded), scanner(&daemon.file));
}

#[tokio::test]
async fn with_the_dashboard_disabled_the_root_serves_no_page() {
    let d = TestDaemon::start(|raw| raw.dashboard.enabled = false).await;
    let page = get(d.addr, "/", None).await;
    assert_ne!(page.header("content-type"), "text/html; charset=utf-8");
    assert!(!String::from_utf8_lossy(&page.body).contains("<html"));
    let mut client = d.scanner().await;
    client
        .get_status(pb::GetStatusRequest {})
        .await
        .expect("gRPC still served");
    d.stop().await;
}

#[tokio::test]
async fn frame_files_download_under_the_apis_auth_with_ids_validated() {
    let d = TestDaemon::start(|raw| {
        small_frame(raw);
        tokens(raw);
    })
    .await;
    // A frame, made by the operator.
    let channel = d.channel().await;
    let mut client = pb::scanner_service_client::ScannerServiceClient::with_interceptor(
        channel,
        |mut r: tonic::Request<()>| {
            r.metadata_mut().insert(
                "authorization",
                format!("Bearer {OPERATOR}").parse().expect("header"),
            );
            Ok(r)
        },
    );
    let mut events = client
        .watch_status(pb::WatchStatusRequest {})
        .await
        .expect("watch")
        .into_inner();
    let job = client
        .start_frame(pb::StartFrameRequest::default())
        .await
        .expect("start frame")
        .into_inner();
    let job = common::wait_job(&mut events, &job.id).await;
    let id = job.frame_id;
    let trace = format!("/frames/{id}/{id}-trace.gsf");

    assert_eq!(get(d.addr, &trace, None).await.status, 401);
    assert_eq!(
        get(d.addr, &trace, Some("not-a-token-0000000000"))
            .await
            .status,
        401
    );
    let file = get(d.addr, &trace, Some(OBSERVER)).await;
    assert_eq!(file.status, 200);
    let on_disk =
        std::fs::read(d.data_dir.join(format!("frames/{id}/{id}-trace.gsf"))).expect("gsf");
    assert_eq!(file.body, on_disk);
    assert!(file.header("content-disposition").contains("attachment"));
    let json = get(d.addr, &format!("/frames/{id}/{id}.json"), Some(OBSERVER)).await;
    assert_eq!(json.status, 200);
    assert_eq!(json.header("content-type"), "application/json");
    let meta: serde_json::Value = serde_json::from_slice(&json.body).expect("json");
    assert_eq!(meta["id"], id.as_str());
    // Ids as GetFrame validates them: not a frame id, or no such frame.
    for bad in [
        "/frames/..%2F..%2Fetc/passwd".to_owned(),
        "/frames/frame-999999/frame-999999.json".to_owned(),
        format!("/frames/{id}/..%2F..%2Fpostfitd.lock"),
        format!("/frames/{id}/postfitd.lock"),
    ] {
        assert_eq!(get(d.addr, &bad, Some(OBSERVER)).await.status, 404, "{bad}");
    }
    // Who the caller is, as the page asks it: GetIdentity.
    let mut as_observer = observer_client(&d).await;
    let who = as_observer
        .get_identity(pb::GetIdentityRequest {})
        .await
        .expect("GetIdentity")
        .into_inner();
    assert_eq!(
        who,
        pb::Identity {
            auth: true,
            name: "wall-screen".into(),
            role: pb::Role::Observer as i32,
        }
    );
    let anonymous = d
        .scanner()
        .await
        .get_identity(pb::GetIdentityRequest {})
        .await
        .expect_err("no token");
    assert_eq!(anonymous.code(), tonic::Code::Unauthenticated);
    // The page itself is open: it is what asks for the token. So are the licences
    // of what it bundles.
    assert_eq!(get(d.addr, "/", None).await.status, 200);
    let licenses = get(d.addr, "/licenses.txt", None).await;
    assert_eq!(licenses.status, 200);
    assert_eq!(licenses.header("content-type"), "text/plain; charset=utf-8");
    let text = String::from_utf8_lossy(&licenses.body);
    for package in ["@bufbuild/protobuf", "@connectrpc/connect-web", "uplot"] {
        assert!(text.contains(package), "{package} in licenses.txt");
    }
    assert!(text.contains("Apache License"), "the Apache text is there");
    d.stop().await;
}

/// The download route serves only a frame's own files, as the store wrote them: not
/// a path its metadata was edited to list, not a link planted in place of a GSF, and
/// not a damaged file (GetFrame's DATA_LOSS, as 500 with the same message). A GSF
/// replaced by a directory is that frame's DATA_LOSS, not an unusable store.
#[tokio::test]
async fn downloads_serve_only_the_frames_own_regular_undamaged_files() {
    let d = TestDaemon::start(small_frame).await;
    let mut client = d.scanner().await;
    let id = common::frame(&mut client).await.id;
    let dir = d.data_dir.join(format!("frames/{id}"));
    let meta_path = dir.join(format!("{id}.json"));
    let gsf = dir.join(format!("{id}-trace.gsf"));
    // The metadata edited to list files outside the frame.
    let mut meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&meta_path).unwrap()).unwrap();
    let files = meta["files"].as_array_mut().expect("files");
    files.push("/etc/passwd".into());
    files.push("../../../../../../etc/hostname".into());
    std::fs::write(&meta_path, serde_json::to_vec(&meta).unwrap()).unwrap();
    for name in ["passwd", "hostname"] {
        let answer = get(d.addr, &format!("/frames/{id}/{name}"), None).await;
        assert_eq!(
            answer.status,
            404,
            "{name}: {:?}",
            String::from_utf8_lossy(&answer.body)
        );
    }
    // A symlink in place of the GSF.
    let good = std::fs::read(&gsf).unwrap();
    std::fs::remove_file(&gsf).unwrap();
    std::os::unix::fs::symlink("/etc/hostname", &gsf).unwrap();
    let trace = format!("/frames/{id}/{id}-trace.gsf");
    let answer = get(d.addr, &trace, None).await;
    let body = String::from_utf8_lossy(&answer.body).into_owned();
    assert_eq!(answer.status, 500, "{body}");
    assert!(body.contains("symbolic link"), "{body}");
    let pixels = pb::GetFrameRequest {
        id: id.clone(),
        include_pixels: true,
    };
    let e = client.get_frame(pixels.clone()).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DataLoss, "{}", e.message());
    // A truncated GSF: GetFrame's DATA_LOSS, and the same message as a 500.
    std::fs::remove_file(&gsf).unwrap();
    std::fs::write(&gsf, &good[..good.len() - 7]).unwrap();
    let answer = get(d.addr, &trace, None).await;
    let body = String::from_utf8_lossy(&answer.body).into_owned();
    let e = client.get_frame(pixels.clone()).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DataLoss, "{}", e.message());
    assert_eq!(answer.status, 500, "{body}");
    assert_eq!(body.trim_end(), e.message());
    let replay = pb::WatchFrameRequest { id: id.clone() };
    let e = replay_error(&mut client, replay.clone()).await;
    assert_eq!(e.code(), tonic::Code::DataLoss, "{}", e.message());
    // A NaN in the middle of a GSF of the right length: found by the check before a
    // byte is streamed, as GetFrame finds it.
    let n = common::gsf::oracle_read(&good).data.len();
    let middle = good.len() - 4 * n + 4 * (n / 2);
    let mut nan = good.clone();
    nan[middle..middle + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::remove_file(&gsf).unwrap();
    std::fs::write(&gsf, &nan).unwrap();
    let answer = get(d.addr, &trace, None).await;
    let body = String::from_utf8_lossy(&answer.body).into_owned();
    let e = client.get_frame(pixels.clone()).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DataLoss, "{}", e.message());
    assert!(e.message().contains("NaN"), "{}", e.message());
    assert_eq!((answer.status, body.trim_end()), (500, e.message()));
    let e = replay_error(&mut client, replay).await;
    assert_eq!(e.code(), tonic::Code::DataLoss, "{}", e.message());
    assert!(e.message().contains("NaN"), "{}", e.message());
    // A directory in place of the GSF: this frame's DATA_LOSS, the store still usable.
    std::fs::remove_file(&gsf).unwrap();
    std::fs::create_dir(&gsf).unwrap();
    let e = client.get_frame(pixels).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::DataLoss, "{}", e.message());
    assert!(e.message().contains("directory"), "{}", e.message());
    assert_eq!(get(d.addr, &trace, None).await.status, 500);
    client
        .list_frames(pb::ListFramesRequest::default())
        .await
        .expect("the store is still usable");
    // And the frame's own files still download, with their bytes.
    let json = get(d.addr, &format!("/frames/{id}/{id}-retrace.gsf"), None).await;
    assert_eq!(json.status, 200);
    d.stop().await;
}

/// The error a replay (WatchFrame of a stored frame) ends with, before any line.
async fn replay_error(
    client: &mut postfit::api::pb::scanner_service_client::ScannerServiceClient<
        tonic::transport::Channel,
    >,
    request: pb::WatchFrameRequest,
) -> tonic::Status {
    match client.watch_frame(request).await {
        Err(e) => e,
        Ok(stream) => match stream.into_inner().message().await {
            Err(e) => e,
            Ok(line) => panic!("a damaged frame replayed a line: {line:?}"),
        },
    }
}

// ---------------------------------------------------------------- in a browser

/// Why the browser tests cannot run here, if they cannot.
fn browser_missing(web: &Path) -> Option<String> {
    let chromium = std::env::var("POSTFIT_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    if !Path::new(&chromium).exists() {
        return Some(format!(
            "no chromium at {chromium} (apt-get install chromium)"
        ));
    }
    if std::process::Command::new("node")
        .arg("--version")
        .output()
        .map(|o| !o.status.success())
        .unwrap_or(true)
    {
        return Some("no node on PATH".into());
    }
    if !web.join("node_modules/playwright-core").exists() {
        return Some(format!(
            "no {} (run `npm ci` in web/)",
            web.join("node_modules/playwright-core").display()
        ));
    }
    None
}

/// The web folder, or `None` (said on the terminal) when the browser tests are skipped.
fn web_dir(test: &str) -> Option<PathBuf> {
    let web = Path::new(env!("CARGO_MANIFEST_DIR")).join("web");
    let Some(missing) = browser_missing(&web) else {
        return Some(web);
    };
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("browser test {test}: {missing}; CI must run the browser tests");
    }
    // Straight to the terminal, past the test harness's capture: a skip must be seen.
    let _ = writeln!(
        std::io::stderr().lock(),
        "SKIPPED browser test dashboard::{test}: {missing}"
    );
    None
}

/// What a scenario printed: its STEP lines and its RESULT.
struct Run {
    result: serde_json::Value,
}

/// Runs `scenario` of web/tests/dashboard.mjs against `addr`; `on_step` sees each
/// STEP line and may answer on the script's stdin. Fails the test if the script does.
async fn run_scenario<F, Fut>(
    web: &Path,
    addr: SocketAddr,
    scenario: &str,
    options: serde_json::Value,
    mut on_step: F,
) -> Run
where
    F: FnMut(String) -> Fut,
    Fut: std::future::Future<Output = Option<String>>,
{
    let mut child = tokio::process::Command::new("node")
        .arg(web.join("tests/dashboard.mjs"))
        .arg(addr.to_string())
        .arg(scenario)
        .arg(options.to_string())
        .current_dir(web)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("run node");
    let mut stdin = child.stdin.take().expect("stdin");
    let mut lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
    let mut stderr = child.stderr.take().expect("stderr");
    let mut output = String::new();
    let mut result = None;
    let read = async {
        while let Some(line) = lines.next_line().await.expect("read the script") {
            if line.starts_with("GREW") {
                // What grew in the heap, by constructor (POSTFIT_HEAP_SNAPSHOT=1).
                let _ = writeln!(std::io::stderr().lock(), "{line}");
            }
            output.push_str(&line);
            output.push('\n');
            if let Some(json) = line.strip_prefix("RESULT ") {
                result = Some(serde_json::from_str(json).expect("RESULT is json"));
            } else if line.starts_with("STEP ")
                && let Some(answer) = on_step(line).await
            {
                stdin
                    .write_all(format!("{answer}\n").as_bytes())
                    .await
                    .expect("answer the script");
            }
        }
        child.wait().await.expect("node exit")
    };
    let status = tokio::time::timeout(BROWSER_TIMEOUT, read)
        .await
        .unwrap_or_else(|_| {
            panic!("browser scenario {scenario} did not end within {BROWSER_TIMEOUT:?}:\n{output}")
        });
    let mut errors = String::new();
    let _ = tokio::io::AsyncReadExt::read_to_string(&mut stderr, &mut errors).await;
    assert!(
        status.success(),
        "browser scenario {scenario} failed ({status}):\n{output}\n{errors}"
    );
    let result: serde_json::Value =
        result.unwrap_or_else(|| panic!("scenario {scenario} printed no RESULT:\n{output}"));
    assert_eq!(
        result["console_errors"],
        serde_json::json!([]),
        "the page logged errors in {scenario}"
    );
    Run { result }
}

async fn no_steps(_: String) -> Option<String> {
    None
}

/// Pearson's r.
fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

#[tokio::test]
async fn browser_start_frame_runs_to_the_end_and_the_canvas_holds_getframes_pixels() {
    let Some(web) = web_dir("frame") else { return };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(small_frame).await;
    let screenshot = std::env::var("POSTFIT_DASHBOARD_SCREENSHOT").ok();
    let run = run_scenario(
        &web,
        d.addr,
        "frame",
        serde_json::json!({ "screenshot": screenshot }),
        no_steps,
    )
    .await;
    let r = &run.result;
    assert_eq!(r["state"], "idle", "{r}");
    let id = r["frame_id"].as_str().expect("frame id").to_owned();
    assert_eq!(r["lines_text"], "16 of 16 lines");
    // The gallery's thumbnail: the daemon's preview of a 32 × 16 frame is the frame's
    // size, and its label gives the range, the rate and the mode.
    assert_eq!(r["thumb"]["width"], 32, "{}", r["thumb"]);
    assert_eq!(r["thumb"]["height"], 16, "{}", r["thumb"]);
    assert_eq!(r["thumb"]["title"], "", "no preview error: {}", r["thumb"]);
    let label = r["thumb"]["label"].as_str().unwrap_or("");
    assert!(label.contains("18 µm · 10 lines/s · postfit"), "{label}");
    let mut client = d.scanner().await;
    let frame = client
        .get_frame(pb::GetFrameRequest {
            id: id.clone(),
            include_pixels: true,
        })
        .await
        .expect("GetFrame")
        .into_inner();
    let (w, h) = (
        r["width"].as_u64().unwrap_or(0),
        r["height"].as_u64().unwrap_or(0),
    );
    let (px, ln) = (u64::from(frame.pixels), u64::from(frame.lines));
    assert!(
        w % px == 0 && h % ln == 0 && w / px == h / ln && w > 0,
        "canvas {w}×{h} is not an integer multiple of {px}×{ln}"
    );
    let scale = w / px;
    let positions: Vec<f64> = r["positions"]
        .as_array()
        .expect("positions")
        .iter()
        .map(|v| v.as_f64().expect("every pixel painted"))
        .collect();
    // One sample per frame pixel, at the centre of its block.
    let mut canvas = Vec::new();
    for line in 0..ln {
        for pixel in 0..px {
            let (x, y) = (pixel * scale + scale / 2, line * scale + scale / 2);
            canvas.push(positions[(y * w + x) as usize]);
        }
    }
    let corr = correlation(&canvas, &frame.trace_um);
    assert!(corr >= 0.99, "trace canvas against GetFrame: r = {corr}");
    // The colour bar's ticks: heights in nm within the trace's range, each at its
    // share of the bar from the bottom (the lowest height).
    let lo = frame.trace_um.iter().copied().fold(f64::INFINITY, f64::min) * 1e3;
    let hi = frame
        .trace_um
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max)
        * 1e3;
    let bar = r["bar_ticks"].as_array().expect("bar ticks");
    assert!(bar.len() >= 2, "a ticked bar: {bar:?}");
    for tick in bar {
        let v = tick[0].as_f64().unwrap();
        let at: f64 = tick[1]
            .as_str()
            .unwrap()
            .trim_end_matches('%')
            .parse()
            .unwrap();
        assert!((lo..=hi).contains(&v), "{v} nm outside {lo}…{hi}");
        assert!(
            (at - (v - lo) / (hi - lo) * 100.0).abs() < 1e-3,
            "{v} nm at {at} %"
        );
    }
    let _ = writeln!(
        std::io::stderr().lock(),
        "dashboard: first status painted {} ms after navigation; trace canvas r = {corr:.5}",
        r["first_status_ms"]
    );
    d.stop().await;
}

#[tokio::test]
async fn browser_the_fit_panel_shows_each_frames_refinement_and_the_carried_one() {
    let Some(web) = web_dir("refinement") else {
        return;
    };
    let _one = BROWSER.lock().await;
    // Refined as by default (refine_iterations 8), drift tracked (the defaults): the
    // second frame of the same line starts from the first one's correction.
    let d = TestDaemon::start(|raw| {
        small_frame(raw);
        raw.scan.refine_iterations = 8;
    })
    .await;
    let run = run_scenario(&web, d.addr, "refinement", serde_json::json!({}), no_steps).await;
    let shown = run.result["frames"].as_array().expect("frames");
    assert_eq!(shown.len(), 2, "{}", run.result);
    let mut client = d.scanner().await;
    for (i, s) in shown.iter().enumerate() {
        let id = s["frame_id"].as_str().expect("frame id");
        let text = s["text"].as_str().expect("text");
        let fit = client
            .get_frame(pb::GetFrameRequest {
                id: id.into(),
                include_pixels: false,
            })
            .await
            .expect("GetFrame")
            .into_inner()
            .fit
            .expect("a postfit frame has its fit");
        let r = fit.refinement.clone().expect("refined");
        assert_eq!(s["iterations"], r.iterations, "{id}: {text}");
        assert_eq!(s["carried"], r.carried, "{id}: {text}");
        assert!(text.starts_with("refinement: "), "{id}: {text}");
        // One figure per drive measured, then how it ended and the noise floor.
        assert_eq!(
            text.matches(" → ").count(),
            r.errors_nm.len().saturating_sub(1),
            "{id}: {text}"
        );
        assert!(text.contains("; floor "), "{id}: {text}");
        // The plot of the passes: one point a drive measured, GetFrame's errors.
        assert_eq!(s["plotted"], serde_json::json!(r.errors_nm), "{id}");
        assert_eq!(s["plot_drawn"], true, "{id}");
        assert!(
            text.contains(&format!(
                "nm ({}",
                if r.kept.is_some() {
                    "kept #"
                } else {
                    "kept the last"
                }
            )),
            "{id}: {text}"
        );
        assert_eq!(
            text.contains("carried from the last frame"),
            r.carried,
            "{id}: {text}"
        );
        if i == 0 {
            assert!(!r.carried, "the first frame has nothing to carry: {text}");
        }
        if r.carried_rejected.is_empty() {
            assert!(!text.contains("carried correction dropped"), "{id}: {text}");
        } else {
            assert!(
                text.contains(&format!(
                    "carried correction dropped: {}",
                    r.carried_rejected
                )),
                "{id}: {text}"
            );
        }
        if fit.correction_knots > 0 {
            assert!(
                text.contains(&format!(" mV RMS ({} knots a half)", fit.correction_knots)),
                "{id}: {text}"
            );
        } else {
            assert!(
                text.ends_with("no correction beyond the polynomials"),
                "{id}: {text}"
            );
        }
    }
    // The second frame's refinement began from the first one's correction (held, or
    // dropped with its reason: either is shown).
    let second = &shown[1];
    let text = second["text"].as_str().unwrap();
    assert!(
        text.contains("carried from the last frame")
            || text.contains("carried correction dropped: "),
        "the second frame: {text}"
    );
    d.stop().await;
}

#[tokio::test]
async fn browser_hidden_tabs_close_their_streams_so_a_fourth_tab_connects() {
    let Some(web) = web_dir("tabs") else {
        return;
    };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(small_frame).await;
    let run = run_scenario(&web, d.addr, "tabs", serde_json::json!({}), no_steps).await;
    assert_eq!(run.result["fourth_tab_state"], "idle", "{}", run.result);
    d.stop().await;
}

#[tokio::test]
async fn browser_a_second_page_opened_mid_frame_shows_the_same_lines() {
    let Some(web) = web_dir("midframe") else {
        return;
    };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(|raw| {
        // 4096 lines of 100 000 samples each: many seconds of wall time on the virtual
        // clock, time enough to open a second page; the scenario cancels it once
        // compared.
        common::long_frame(raw);
        raw.scan.pixels = 32;
    })
    .await;
    let run = run_scenario(
        &web,
        d.addr,
        "midframe",
        serde_json::json!({ "open_second_at": 50 }),
        no_steps,
    )
    .await;
    assert!(
        run.result["common_lines"].as_u64().unwrap_or(0) >= 50,
        "{}",
        run.result
    );
    d.stop().await;
}

#[tokio::test]
async fn browser_a_page_that_acquires_control_runs_a_frame_with_it_every_page_shows_the_holder_and_a_closed_page_gives_it_back()
 {
    let Some(web) = web_dir("lease") else { return };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(small_frame).await;
    let run = run_scenario(&web, d.addr, "lease", serde_json::json!({}), no_steps).await;
    let r = &run.result;
    // The page calls itself "dashboard <tab id>" (its holder name).
    let holder = r["holder_two"].as_str().unwrap_or("");
    assert!(holder.starts_with("dashboard "), "{r}");
    // The second page's lease: the first page showed its expiry, and closing the
    // second page gave it back before it would have lapsed.
    assert!(
        r["expiry_on_one"]
            .as_str()
            .unwrap_or("")
            .starts_with("expires "),
        "{r}"
    );
    assert!(
        r["freed_before_lapse_ms"].as_f64().unwrap_or(0.0) > 0.0,
        "{r}"
    );
    eprintln!(
        "dashboard: the lease seen by the second page {} ms after the first clicked Acquire (polled every 50 ms)",
        r["seen_by_two_ms"]
    );
    let mut client = d.scanner().await;
    let status = client
        .get_status(pb::GetStatusRequest {})
        .await
        .expect("status")
        .into_inner();
    assert_eq!(status.control_holder, None, "released: {r}");
    assert_eq!(status.frames_completed, 1, "{r}");
    let frame = client
        .get_frame(pb::GetFrameRequest {
            id: r["frame_id"].as_str().unwrap_or("").into(),
            include_pixels: false,
        })
        .await
        .expect("the frame the holding page ran is stored");
    assert_eq!(frame.into_inner().lines, 16);
    d.stop().await;
}

#[tokio::test]
async fn browser_an_observer_sees_disabled_controls_and_a_forced_call_is_refused() {
    let Some(web) = web_dir("observer") else {
        return;
    };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(|raw| {
        small_frame(raw);
        tokens(raw);
    })
    .await;
    let run = run_scenario(
        &web,
        d.addr,
        "observer",
        serde_json::json!({ "token": OBSERVER }),
        no_steps,
    )
    .await;
    let r = &run.result;
    assert!(r["role"].as_str().unwrap_or("").contains("observer"), "{r}");
    assert!(
        r["message"]
            .as_str()
            .unwrap_or("")
            .contains("PERMISSION_DENIED"),
        "{r}"
    );
    // The refused call changed nothing: no job ran.
    let mut client = observer_client(&d).await;
    let status = client
        .get_status(pb::GetStatusRequest {})
        .await
        .expect("status")
        .into_inner();
    assert_eq!(status.state, pb::ScannerState::Idle as i32);
    assert!(status.job.is_none(), "{:?}", status.job);
    assert_eq!(status.frames_completed, 0);
    d.stop().await;
}

#[tokio::test]
async fn browser_a_refused_setting_is_shown_at_its_field_and_changes_nothing() {
    let Some(web) = web_dir("settings") else {
        return;
    };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(small_frame).await;
    let run = run_scenario(
        &web,
        d.addr,
        "settings",
        serde_json::json!({ "bad_pixels": 1 }),
        no_steps,
    )
    .await;
    let r = &run.result;
    let error = r["error"].as_str().unwrap_or("");
    assert!(error.contains("pixels"), "{r}");
    assert!(error.ends_with("(in force: 32)"), "{r}");
    assert_eq!(r["before"], "32");
    assert_eq!(r["marked"], true, "the refused value is marked: {r}");
    assert_eq!(
        r["cleared"],
        serde_json::json!({ "error": "", "marked": false }),
        "an edit clears the refusal: {r}"
    );
    let settings = d
        .scanner()
        .await
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .expect("settings")
        .into_inner();
    assert_eq!(
        settings.pixels,
        Some(32),
        "the refused submit changed nothing"
    );
    d.stop().await;
}

#[tokio::test]
async fn browser_a_flat_frame_at_a_y_offset_shows_a_flat_colour_bar_and_its_y_axis() {
    let Some(web) = web_dir("flat") else {
        return;
    };
    let _one = BROWSER.lock().await;
    // 1 µm at x = 14.1 µm lies between the grating's columns of squares (13.5..15 µm):
    // every height is 0, wherever y is (tests/it/y_offset.rs has the oracle).
    let d = TestDaemon::start(|raw| {
        small_frame(raw);
        raw.scan.range_um = 1.0;
        raw.scan.y_offset_um = 2.25;
    })
    .await;
    let run = run_scenario(
        &web,
        d.addr,
        "flat",
        serde_json::json!({
            "bad_y_offset_um": 50,
            "good_y_offset_um": -1.5,
            "screenshot": std::env::var("POSTFIT_DASHBOARD_FLAT_SCREENSHOT").ok(),
        }),
        no_steps,
    )
    .await;
    let r = &run.result;
    let frame = d
        .scanner()
        .await
        .get_frame(pb::GetFrameRequest {
            id: r["frame_id"].as_str().expect("frame id").to_owned(),
            include_pixels: true,
        })
        .await
        .expect("GetFrame")
        .into_inner();
    assert!(frame.trace_um.iter().all(|&h| h == 0.0), "a flat frame");
    // Said so, not a range: one colour in the bar and the image, the map's middle.
    assert_eq!(r["bar_max"], "flat: 0.00 nm", "{r}");
    assert_eq!(r["bar_min"], "", "{r}");
    assert_eq!(r["bar_colours"], serde_json::json!([r["middle"]]), "{r}");
    assert_eq!(r["trace_colours"], serde_json::json!([r["middle"]]), "{r}");
    // The axes, ticked: x over 13.6 … 14.6 µm (1 µm around the x offset) at the
    // multiples of 0.2 µm, at their share of the width from the left; y over 1.75 …
    // 2.75 µm (around the y offset) at the multiples of 0.2 µm, line 0 (the lowest
    // y) at the top. A flat bar has no ticks: there is no range to tick.
    let ticks = |axis: &str, lo: f64, want: &[f64]| {
        let got = r[axis].as_array().unwrap_or_else(|| panic!("{axis}: {r}"));
        assert_eq!(got.len(), want.len(), "{axis}: {r}");
        for (tick, &v) in got.iter().zip(want) {
            assert!((tick[0].as_f64().unwrap() - v).abs() < 1e-9, "{axis}: {r}");
            let at: f64 = tick[1]
                .as_str()
                .unwrap()
                .trim_end_matches('%')
                .parse()
                .unwrap();
            assert!(
                (at - (v - lo) * 100.0).abs() < 1e-3,
                "{axis} {v} at {at} %: {r}"
            );
            assert_eq!(tick[2], format!("{v}"), "{axis}: {r}");
        }
    };
    ticks("xticks", 13.6, &[13.6, 13.8, 14.0, 14.2, 14.4, 14.6]);
    ticks("yticks", 1.75, &[1.8, 2.0, 2.2, 2.4, 2.6]);
    assert_eq!(r["bar_ticks"], "", "{r}");
    // The settings form's y offset: shown, refused at its field off the y stroke,
    // applied inside it.
    assert_eq!(r["y_field"], "2.25", "{r}");
    let error = r["y_error"].as_str().unwrap_or("");
    assert!(
        error.starts_with("settings.y_offset_um = 50") && error.contains("y stroke"),
        "{r}"
    );
    assert_eq!(r["y_note"], "refused: nothing was changed", "{r}");
    assert_eq!(r["y_field_after"], "-1.5", "{r}");
    let settings = d
        .scanner()
        .await
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .expect("settings")
        .into_inner();
    assert_eq!(settings.y_offset_um, Some(-1.5));
    d.stop().await;
}

#[tokio::test]
async fn browser_the_page_says_disconnected_and_comes_back_after_a_restart() {
    let Some(web) = web_dir("restart") else {
        return;
    };
    let _one = BROWSER.lock().await;
    let temp = tempfile::tempdir().expect("temp dir");
    let dir = temp.path().to_path_buf();
    let first = TestDaemon::start_in(&dir, small_frame).await;
    let addr = first.addr;
    let daemon = std::sync::Arc::new(tokio::sync::Mutex::new(Some(first)));
    let run = run_scenario(&web, addr, "restart", serde_json::json!({}), |step| {
        let (daemon, dir) = (daemon.clone(), dir.clone());
        async move {
            let mut slot = daemon.lock().await;
            if step.starts_with("STEP connected") {
                if let Some(d) = slot.take() {
                    d.stop().await;
                }
                None
            } else if step.starts_with("STEP disconnected") {
                let again = TestDaemon::start_in(&dir, |raw| {
                    small_frame(raw);
                    raw.server.listen = addr.to_string();
                })
                .await;
                *slot = Some(again);
                Some("GO".to_owned())
            } else {
                None
            }
        }
    })
    .await;
    assert_eq!(run.result["disconnected_text"], "disconnected");
    assert_eq!(run.result["state_after"], "idle");
    if let Some(d) = daemon.lock().await.take() {
        d.stop().await;
    }
}

#[tokio::test]
async fn browser_fifty_frames_in_one_page_keep_the_js_heap_bounded() {
    let Some(web) = web_dir("heap") else { return };
    let _one = BROWSER.lock().await;
    // Open-loop frames: the page's work per frame is the same as for postfit ones, and
    // without a prescan each takes a fraction of the device time.
    let d = TestDaemon::start(|raw| {
        small_frame(raw);
        raw.scan.drive_mode = postfit_core::scan::DriveMode::OpenLoop;
    })
    .await;
    // 50 in the suite; more for BENCHMARKS (`POSTFIT_HEAP_FRAMES=300`).
    let frames: u64 = std::env::var("POSTFIT_HEAP_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(50);
    let run = run_scenario(
        &web,
        d.addr,
        "heap",
        serde_json::json!({ "frames": frames, "snapshot": std::env::var("POSTFIT_HEAP_SNAPSHOT").is_ok() }),
        no_steps,
    )
    .await;
    let heap = run.result["heap"].as_array().expect("heap figures").clone();
    let bytes = |i: usize| heap[i]["bytes"].as_f64().unwrap_or(f64::NAN);
    let (after5, after50) = (bytes(0), bytes(heap.len() - 1));
    let _ = writeln!(
        std::io::stderr().lock(),
        "dashboard: JS heap after 5 frames {:.2} MB, after {frames} {:.2} MB ({heap:?})",
        after5 / 1e6,
        after50 / 1e6
    );
    // Bounded: 45 more frames may not grow the heap by 1 MB (measured: +0.2 MB, compiled
    // code and performance entries; with @connectrpc/connect 2.3.0, which keeps every
    // message of a stream alive until the stream ends, it grew by 13 MB).
    assert!(
        after50 < after5 + 1e6,
        "the heap grew from {after5} to {after50} bytes over {} frames",
        frames - 5
    );
    // The gallery's second page: the 12 frames before the newest 12, and back.
    let gallery = &run.result["gallery"];
    let want: Vec<String> = (frames - 23..=frames - 12)
        .rev()
        .map(|n| format!("frame-{n:06}"))
        .collect();
    assert_eq!(gallery["second_page"], serde_json::json!(want), "{gallery}");
    assert_eq!(gallery["back_on_first"], true, "{gallery}");
    d.stop().await;
}

#[tokio::test]
async fn browser_the_gallery_filters_by_drive_mode_and_date_through_the_daemon() {
    let Some(web) = web_dir("filter") else { return };
    let _one = BROWSER.lock().await;
    // Thirty stored frames: frame n on 2026-01-(1 + n / 10) at noon UTC (the same
    // date in any time zone within 11 hours of it), in the modes postfit, closed
    // loop, open loop by n % 3 (1, 2, 0).
    let d = TestDaemon::start(small_frame).await;
    let mut c = d.scanner().await;
    common::frame(&mut c).await;
    let dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    let edit = |meta: &mut serde_json::Value| {
        let n: u64 = meta["id"].as_str().unwrap()[6..].parse().unwrap();
        let mode = ["open_loop", "postfit", "closed_loop"][(n % 3) as usize];
        meta["settings"]["drive_mode"] = mode.into();
        meta["created_at"] = format!("2026-01-{:02}T12:{:02}:00Z", 1 + n / 10, n % 60).into();
        if mode != "postfit" {
            meta["fit"] = serde_json::Value::Null;
        }
    };
    common::restamp_and_copy(&dir, 2..=30, edit);
    let d = TestDaemon::start_in(&dir, small_frame).await;
    let run = run_scenario(
        &web,
        d.addr,
        "filter",
        serde_json::json!({ "day": "2026-01-02", "empty_day": "2026-02-01" }),
        no_steps,
    )
    .await;
    let ids = |numbers: &[u64]| -> serde_json::Value {
        numbers.iter().map(|n| format!("frame-{n:06}")).collect()
    };
    let shown = &run.result;
    // Every frame: the newest twelve.
    let newest: Vec<u64> = (19..=30).rev().collect();
    assert_eq!(shown["all"], ids(&newest), "{shown}");
    // Open loop: the ten frames with n % 3 = 0.
    let open: Vec<u64> = (1..=30_u64).rev().filter(|n| n.is_multiple_of(3)).collect();
    assert_eq!(shown["open_loop"], ids(&open), "{shown}");
    // 2 January: frames 10 to 19; of them open loop, 18, 15, 12.
    let day: Vec<u64> = (10..=19).rev().collect();
    assert_eq!(shown["day"], ids(&day), "{shown}");
    assert_eq!(shown["open_loop_that_day"], ids(&[18, 15, 12]), "{shown}");
    // "From" after "to" is said; a day with no frame says so; "every frame" brings
    // the newest back.
    assert_eq!(
        shown["reversed_text"], "the “to” date is before the “from” date",
        "{shown}"
    );
    assert_eq!(shown["empty_day"], ids(&[]), "{shown}");
    assert_eq!(
        shown["empty_text"], "no frame matches the filter",
        "{shown}"
    );
    assert_eq!(shown["cleared"], ids(&newest), "{shown}");
    d.stop().await;
    drop(temp);
}

#[tokio::test]
async fn browser_the_settings_form_previews_the_values_typed_as_the_daemon_expects_them() {
    let Some(web) = web_dir("preview") else {
        return;
    };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(small_frame).await;
    let mut c = d.scanner().await;
    // A frame first: the noise is measured, and the line in force has a frame.
    let frame = common::frame(&mut c).await;
    let before = c
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .unwrap()
        .into_inner();
    let run = run_scenario(
        &web,
        d.addr,
        "preview",
        serde_json::json!({ "range_um": 0.5, "line_rate_hz": 40,
                            "head": "Expected at 40 lines/s over 500 nm, postfit:" }),
        no_steps,
    )
    .await;
    let r = &run.result;
    let preview = |range_um: Option<f64>, line_rate_hz: Option<f64>| {
        let mut c = c.clone();
        async move {
            c.preview_scan_settings(pb::PreviewScanSettingsRequest {
                settings: Some(pb::ScanSettings {
                    range_um,
                    line_rate_hz,
                    ..Default::default()
                }),
            })
            .await
            .unwrap()
            .into_inner()
        }
    };
    let warnings = |p: &pb::ScanSettingsPreview| -> serde_json::Value {
        p.warnings.iter().map(|w| format!("⚠ {w}")).collect()
    };
    // The settings in force: the frame just taken is listed, and the daemon's own
    // words are shown.
    let here = preview(None, None).await;
    assert_eq!(
        r["in_force"]["here"][0].as_str().unwrap().split(':').next(),
        Some(frame.id.as_str()),
        "{r}"
    );
    assert_eq!(r["in_force"]["warnings"], warnings(&here), "{r}");
    let gains = r["in_force"]["gains"][0].as_str().unwrap();
    assert!(gains.contains(&here.prescan_gains_source), "{gains}");
    // Typed, before Apply: what the daemon says of 0.5 µm at 40 lines/s, its
    // warnings included (the noise sets the check there).
    let typed = preview(Some(0.5), Some(40.0)).await;
    assert!(!typed.warnings.is_empty());
    assert_eq!(r["typed"]["warnings"], warnings(&typed), "{r}");
    assert_eq!(
        r["typed"]["here"],
        serde_json::json!([]),
        "no frame at that line"
    );
    let noise = r["typed"]["noise"][0].as_str().unwrap();
    assert!(noise.contains(&typed.sensor_noise_prescan_id), "{noise}");
    // The line in force carries the frame's drift rate, and says so; the typed line
    // has none, and its learning names the lead-in's added lines.
    let carried = here.drift_rate_carried_for_s.expect("the frame's rate");
    let rate_line = r["in_force"]["drift_rate"][0].as_str().unwrap_or_default();
    assert!(
        rate_line.starts_with("drift rate: carried from this line's last frame"),
        "{r}"
    );
    let shown: f64 = rate_line
        .split("for ")
        .nth(1)
        .and_then(|t| t.split(" s more").next())
        .and_then(|t| t.parse().ok())
        .unwrap_or(f64::NAN);
    assert!(
        (shown - carried).abs() <= 5e-3 * carried,
        "{rate_line} (the daemon: {carried} s)"
    );
    assert_eq!(typed.drift_rate_carried_for_s, None);
    assert_eq!(r["typed"]["drift_rate"], serde_json::json!([]), "{r}");
    assert_eq!(typed.rate_lead_in_lines, 2);
    let overhead = r["typed"]["overhead"][0].as_str().unwrap();
    assert!(
        overhead.contains("2 lead-in lines more to learn the drift's rate"),
        "{overhead}"
    );
    // A value the daemon refuses: said in the preview and at its field, in the
    // words UpdateScanSettings uses (at the field with the value in force, as a
    // refused submit says it).
    let refused = c
        .update_scan_settings(pb::UpdateScanSettingsRequest {
            settings: Some(pb::ScanSettings {
                range_um: Some(-1.0),
                line_rate_hz: Some(40.0),
                ..Default::default()
            }),
            lease_id: String::new(),
        })
        .await
        .unwrap_err();
    let in_force = before.range_um.expect("the range in force");
    assert_eq!(
        r["refused"]["field"],
        format!("{} (in force: {in_force})", refused.message()),
        "{r}"
    );
    assert_eq!(
        r["refused"]["preview"],
        format!("the daemon would refuse this: {}", refused.message()),
        "{r}"
    );
    // Nothing was applied.
    let after = c
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(after, before);
    d.stop().await;
}

#[tokio::test]
async fn browser_a_cancelled_frame_is_said_not_kept_and_the_panel_shows_the_newest_stored_one() {
    let Some(web) = web_dir("cancel") else { return };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(small_frame).await;
    let mut c = d.scanner().await;
    let stored = common::frame(&mut c).await.id;
    // The next frame long enough to be cancelled mid-way.
    c.update_scan_settings(pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            lines: Some(4096),
            ..Default::default()
        }),
        lease_id: String::new(),
    })
    .await
    .unwrap();
    let run = run_scenario(
        &web,
        d.addr,
        "cancel",
        serde_json::json!({ "stored": stored }),
        no_steps,
    )
    .await;
    let r = &run.result;
    let live = r["live"].as_str().unwrap_or("");
    assert_ne!(live, stored, "the live frame was shown: {r}");
    assert_eq!(
        r["shown"],
        stored.as_str(),
        "back to the newest stored frame: {r}"
    );
    // Said as what happened, and nothing in red as a refused call.
    let messages = r["messages"].as_array().expect("messages");
    assert!(
        messages.iter().any(|m| {
            let text = m["text"].as_str().unwrap_or("");
            text.contains("not kept") && text.contains("cancelled")
        }),
        "{r}"
    );
    assert!(messages.iter().all(|m| m["kind"] != "error"), "{r}");
    // And it is not stored.
    let listed = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.frames.len(), 1);
    d.stop().await;
}

#[tokio::test]
async fn browser_the_scope_triggered_on_the_line_start_draws_one_whole_line_from_its_start() {
    let Some(web) = web_dir("scope") else { return };
    let _one = BROWSER.lock().await;
    // Open loop at 1 line/s: the page asks 20 samples a device second on the
    // virtual clock, 20 a line.
    let d = TestDaemon::start(|raw| {
        small_frame(raw);
        raw.scan.drive_mode = postfit_core::scan::DriveMode::OpenLoop;
        raw.scan.line_rate_hz = 1.0;
        raw.scan.lines = 8;
    })
    .await;
    let run = run_scenario(&web, d.addr, "scope", serde_json::json!({}), no_steps).await;
    let line = &run.result["line"];
    let xs: Vec<f64> = line["x"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let reference: Vec<f64> = line["reference"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().expect("a reference at every sample of a line"))
        .collect();
    // From the line's start: x begins at 0 and spans one line period (1 s) to
    // within a telemetry sample (1/20 s) at each end.
    assert_eq!(xs[0], 0.0, "{line}");
    let span = xs[xs.len() - 1];
    assert!(
        (0.9 - 1e-9..=1.0 + 1e-9).contains(&span),
        "a line of {span} s: {line}"
    );
    // It starts and ends at the left turnaround, the reference's minimum over the
    // line, offset − range / 2 (14.1 − 9 µm), to within a sample's travel
    // (18 µm · 2 per line / 20 samples).
    let low = reference.iter().copied().fold(f64::INFINITY, f64::min);
    let high = reference.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!(
        (reference[0] - low).abs() < 1e-9
            && (reference[reference.len() - 1] - low).abs() < 1.8 + 1e-9,
        "{reference:?}"
    );
    assert!(
        (low - 5.1).abs() <= 1.8 && (high - 23.1).abs() <= 1.8,
        "{low} to {high} µm"
    );
    assert_eq!(
        run.result["state"],
        format!("line of {} s", trim3(span)),
        "the page says the span it draws"
    );
    d.stop().await;
}

#[tokio::test]
async fn browser_the_scope_shows_the_held_drive_of_an_idle_scanner_on_the_real_time_clock() {
    let Some(web) = web_dir("scope idle") else {
        return;
    };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(|raw| {
        small_frame(raw);
        raw.device.clock = postfit::device::ClockKind::Realtime;
        raw.device.rest_v = 7.5;
    })
    .await;
    let run = run_scenario(
        &web,
        d.addr,
        "scope",
        serde_json::json!({ "idle": true }),
        no_steps,
    )
    .await;
    let idle = &run.result["idle"];
    let drive = idle["drive"].as_array().unwrap();
    assert!(drive.len() >= 5, "{idle}");
    assert!(drive.iter().all(|v| v.as_f64() == Some(7.5)), "{idle}");
    // No line, no reference; the sensor off: no reading and no error.
    for series in ["reference", "measured", "errorNm"] {
        assert!(
            idle[series]
                .as_array()
                .unwrap()
                .iter()
                .all(serde_json::Value::is_null),
            "{series}: {idle}"
        );
    }
    d.stop().await;
}

/// As the page's `trim`: at most 3 decimals, no trailing zeros.
fn trim3(v: f64) -> String {
    let text = format!("{v:.3}");
    text.trim_end_matches('0').trim_end_matches('.').to_owned()
}

/// The PNG text chunk that lists the settings fields a screenshot shows.
const SCREENSHOT_FIELDS_KEY: &str = "postfit:settings-fields";

/// Rewrites the PNG at `path` with [`SCREENSHOT_FIELDS_KEY`] = `fields`.
fn mark_screenshot_fields(path: &Path, fields: &str) {
    let bytes = std::fs::read(path).expect("the screenshot");
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .expect("a PNG");
    let mut pixels = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut pixels).expect("its pixels");
    let file = std::fs::File::create(path).expect("rewrite the screenshot");
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), info.width, info.height);
    encoder.set_color(info.color_type);
    encoder.set_depth(info.bit_depth);
    encoder
        .add_text_chunk(SCREENSHOT_FIELDS_KEY.into(), fields.into())
        .expect("a text chunk");
    let mut writer = encoder.write_header().expect("a header");
    writer
        .write_image_data(&pixels[..info.buffer_size()])
        .expect("the pixels");
}

/// The README's screenshot shows every field of the settings form: a field added to
/// the form without retaking it (the command on [`bench_first_status_and_line_latency_with_a_screenshot`])
/// fails here. Reads the fields from `web/src/settings.ts` and from the picture's
/// text chunk; needs no browser.
#[test]
fn the_readmes_screenshot_shows_every_settings_field() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let source = std::fs::read_to_string(root.join("web/src/settings.ts")).expect("settings.ts");
    let form: std::collections::BTreeSet<&str> = source
        .split("{ name: \"")
        .skip(1)
        .filter_map(|rest| rest.split('"').next())
        .collect();
    assert!(form.contains("range_um") && form.len() >= 10, "{form:?}");
    let png = std::fs::read(root.join("docs/dashboard.png")).expect("docs/dashboard.png");
    let reader = png::Decoder::new(std::io::Cursor::new(png))
        .read_info()
        .expect("a PNG");
    let shown: std::collections::BTreeSet<&str> = reader
        .info()
        .uncompressed_latin1_text
        .iter()
        .find(|t| t.keyword == SCREENSHOT_FIELDS_KEY)
        .map(|t| t.text.split(' ').collect())
        .unwrap_or_default();
    let missing: Vec<_> = form.difference(&shown).collect();
    assert!(
        missing.is_empty(),
        "docs/dashboard.png lacks the settings fields {missing:?}: retake it with\n  POSTFIT_DASHBOARD_SCREENSHOT=$PWD/docs/dashboard.png cargo test --test it dashboard::bench -- --ignored --nocapture"
    );
}

/// Figures for BENCHMARKS.md and the README's screenshot (by hand, not in CI):
///
/// ```sh
/// POSTFIT_DASHBOARD_SCREENSHOT=$PWD/docs/dashboard.png \
///   cargo test --test it dashboard::bench -- --ignored --nocapture
/// ```
///
/// On the real-time clock: five page loads (navigation to the first status painted),
/// then a 64 × 64 frame at 8 lines/s started over gRPC, its lines followed both by a
/// native tonic client and by the page; a line's latency is the time from its arrival
/// at the native client to its paint on the page's canvas (wall clock, one machine).
/// FrameLine carries no device timestamp, so the device → native-client part (one
/// loopback hop of the same stream) is not in the figure.
#[tokio::test]
#[ignore = "a benchmark and the README's screenshot: run by hand"]
async fn bench_first_status_and_line_latency_with_a_screenshot() {
    let Some(web) = web_dir("bench") else { return };
    let _one = BROWSER.lock().await;
    let d = TestDaemon::start(|raw| {
        raw.device.clock = postfit::device::ClockKind::Realtime;
        raw.scan.pixels = 64;
        raw.scan.lines = 64;
        raw.scan.line_rate_hz = 8.0;
        raw.scan.refine_iterations = 0;
    })
    .await;
    let arrivals = std::sync::Arc::new(tokio::sync::Mutex::new(Vec::<(u32, f64)>::new()));
    let watcher = std::sync::Arc::new(tokio::sync::Mutex::new(None));
    let screenshot = std::env::var("POSTFIT_DASHBOARD_SCREENSHOT").ok();
    let mut client = d.scanner().await;
    let run = run_scenario(
        &web,
        d.addr,
        "bench",
        serde_json::json!({ "loads": 5, "at_line": 36, "screenshot": screenshot }),
        |step| {
            let (arrivals, watcher, mut client) =
                (arrivals.clone(), watcher.clone(), client.clone());
            async move {
                if !step.starts_with("STEP ready") {
                    return None;
                }
                let job = client
                    .start_frame(pb::StartFrameRequest::default())
                    .await
                    .expect("start frame")
                    .into_inner();
                let mut lines = client
                    .watch_frame(pb::WatchFrameRequest { id: job.id })
                    .await
                    .expect("watch frame")
                    .into_inner();
                *watcher.lock().await = Some(tokio::spawn(async move {
                    while let Ok(Some(line)) = lines.message().await {
                        let now = std::time::SystemTime::now()
                            .duration_since(std::time::UNIX_EPOCH)
                            .map(|t| t.as_secs_f64() * 1e3)
                            .unwrap_or(f64::NAN);
                        arrivals.lock().await.push((line.line, now));
                    }
                }));
                Some("GO".to_owned())
            }
        },
    )
    .await;
    if let Some(task) = watcher.lock().await.take() {
        let _ = task.await;
    }
    if let Some(path) = &screenshot {
        // The settings fields it shows, kept in the picture itself (a PNG text chunk)
        // for `the_readmes_screenshot_shows_every_settings_field`.
        let fields: Vec<&str> = run.result["shown_fields"]
            .as_array()
            .expect("the fields shown")
            .iter()
            .filter_map(serde_json::Value::as_str)
            .collect();
        mark_screenshot_fields(Path::new(path), &fields.join(" "));
    }
    let painted: Vec<Option<f64>> = run.result["painted_epoch_ms"]
        .as_array()
        .expect("painted")
        .iter()
        .map(serde_json::Value::as_f64)
        .collect();
    let mut latency: Vec<f64> = arrivals
        .lock()
        .await
        .iter()
        .filter_map(|&(line, at)| {
            painted
                .get(line as usize)
                .copied()
                .flatten()
                .map(|p| p - at)
        })
        .collect();
    latency.sort_by(f64::total_cmp);
    let pct = |q: f64| latency[((latency.len() - 1) as f64 * q).round() as usize];
    let _ = writeln!(
        std::io::stderr().lock(),
        "bench: first status painted (ms after navigation) {}; line native-client → canvas over {} lines: median {:.1} ms, p90 {:.1} ms, max {:.1} ms",
        run.result["first_status_ms"],
        latency.len(),
        pct(0.5),
        pct(0.9),
        pct(1.0)
    );
    let _ = client.get_status(pb::GetStatusRequest {}).await;
    d.stop().await;
}
