//! What one client connection may hold (issue 12.2): the streams it may open, the
//! bytes of answers it may leave unread, and how long it may stay idle; and health's
//! and reflection's streams counting in `server.max_streams`.

use crate::common;

use bytes::Bytes;
use common::{TestDaemon, small};
use postfit::api::pb;
use prost::Message;

/// A gRPC request body: one uncompressed message.
fn grpc_body(message: &impl Message) -> Bytes {
    let encoded = message.encode_to_vec();
    let mut body = Vec::with_capacity(5 + encoded.len());
    body.push(0);
    body.extend_from_slice(&(encoded.len() as u32).to_be_bytes());
    body.extend_from_slice(&encoded);
    body.into()
}

/// Calls `path` with `message` on `h2`, at most `max` times, until an answer's head
/// carries a status: the answers left unread, and the first refusal (its index, its
/// code and the answer).
async fn call_until_refused(
    h2: &mut h2::client::SendRequest<Bytes>,
    path: &str,
    message: &impl Message,
    max: usize,
) -> (
    Vec<http::Response<h2::RecvStream>>,
    Option<(usize, i32, http::Response<h2::RecvStream>)>,
) {
    let mut unread = Vec::new();
    for i in 0..max {
        let response = call(h2, path, message).await;
        match status_in_head(&response) {
            None => unread.push(response),
            Some(code) => return (unread, Some((i, code, response))),
        }
    }
    (unread, None)
}

/// Sends a unary call on a raw HTTP/2 connection; returns the answer's head and its
/// body, unread.
async fn call(
    h2: &mut h2::client::SendRequest<Bytes>,
    path: &str,
    message: &impl Message,
) -> http::Response<h2::RecvStream> {
    let request = http::Request::post(format!("http://localhost{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap();
    let mut ready = h2.clone().ready().await.expect("a stream slot");
    let (response, mut send) = ready.send_request(request, false).expect("send");
    send.send_data(grpc_body(message), true).expect("body");
    response.await.expect("an answer")
}

/// The grpc-status of a trailers-only answer (an error), if it is one.
fn status_in_head(response: &http::Response<h2::RecvStream>) -> Option<i32> {
    response
        .headers()
        .get("grpc-status")
        .map(|v| v.to_str().unwrap().parse().unwrap())
}

/// A raw HTTP/2 connection to `d` that never reads an answer, the task driving it,
/// and a GetFrame-with-pixels request for a fresh frame of `d`'s settings.
async fn unread_connection(
    d: &TestDaemon,
) -> (
    h2::client::SendRequest<Bytes>,
    tokio::task::JoinHandle<Result<(), h2::Error>>,
    pb::GetFrameRequest,
) {
    let frame = common::frame(&mut d.scanner().await).await;
    let tcp = tokio::net::TcpStream::connect(d.addr).await.unwrap();
    let (h2, connection) = h2::client::handshake(tcp).await.unwrap();
    let get = pb::GetFrameRequest {
        id: frame.id,
        include_pixels: true,
    };
    (h2, tokio::spawn(connection), get)
}

#[tokio::test]
async fn a_connection_that_leaves_its_answers_unread_is_refused_past_its_budget() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        // The largest frame then takes 1 MiB to answer: the smallest budget allowed.
        raw.device.max_frame_mib = 1;
        raw.server.max_response_mib_per_connection = 1;
        raw.server.max_response_mib = 2;
        raw.server.max_streams_per_connection = 300;
    })
    .await;
    // 32 × 8 pixels: 8 KiB reserved an answer, 128 of them a MiB.
    let per_answer = 2 * 32 * 8 * 16;
    let (mut h2, driver, get) = unread_connection(&d).await;
    let path = "/postfit.v1.ScannerService/GetFrame";
    let (unread, refused) = call_until_refused(&mut h2, path, &get, 300).await;
    let (i, code, response) = refused.expect("300 unread answers were all accepted");
    assert_eq!(code, tonic::Code::ResourceExhausted as i32);
    let message = response.headers()["grpc-message"].to_str().unwrap();
    assert!(message.contains("connection"), "{message}");
    // The HTTP/2 flow-control window (64 KiB) lets the first few answers (4 KiB and a
    // little on the wire: half what is reserved) be sent whole; the rest wait,
    // reserved, for a reader that never comes.
    let budget = (1 << 20) / per_answer;
    let window = 65_535 / (per_answer / 2) + 1;
    assert!(
        (budget..=budget + window).contains(&i),
        "refused after {i} answers, where {budget} fit the budget"
    );
    // Small answers are not budgeted: GetStatus still answers on this connection.
    let status = call(
        &mut h2,
        "/postfit.v1.ScannerService/GetStatus",
        &pb::GetStatusRequest {},
    )
    .await;
    assert_eq!(status_in_head(&status), None);
    // Another connection has its own budget.
    let other = d
        .scanner()
        .await
        .max_decoding_message_size(postfit::api::MAX_MESSAGE_BYTES)
        .get_frame(get.clone())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(other.trace_um.len(), 256);
    // The client gives up on its answers (resets the streams): the budget is free.
    drop(unread);
    drop(status);
    let mut freed = false;
    for _ in 0..1000 {
        let response = call(&mut h2, path, &get).await;
        if status_in_head(&response).is_none() {
            freed = true;
            break;
        }
        tokio::task::yield_now().await;
    }
    assert!(
        freed,
        "the budget stayed taken after the answers were dropped"
    );
    // The server said how many calls one connection may have.
    assert_eq!(h2.current_max_send_streams(), 300);
    drop(h2);
    driver.abort();
    d.stop().await;
}

#[tokio::test]
async fn a_connection_that_sends_nothing_is_closed_after_the_idle_timeout() {
    use tokio::io::AsyncReadExt;
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.idle_timeout_s = 1.0;
    })
    .await;
    // Connected, and silent: not even the HTTP/2 preface.
    let mut tcp = tokio::net::TcpStream::connect(d.addr).await.unwrap();
    let mut buf = [0u8; 64];
    let read = tokio::time::timeout(std::time::Duration::from_secs(60), tcp.read(&mut buf))
        .await
        .expect("the idle connection was still open after a minute");
    assert!(
        matches!(read, Ok(0) | Err(_)),
        "the server sent {read:?} instead of closing"
    );
    d.stop().await;
}

#[tokio::test]
async fn health_and_reflection_streams_count_in_max_streams() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.max_streams = 2;
    })
    .await;
    let mut health = tonic_health::pb::health_client::HealthClient::new(d.channel().await);
    let watch = || tonic_health::pb::HealthCheckRequest {
        service: String::new(),
    };
    let first = health.watch(watch()).await.unwrap().into_inner();
    let mut reflection =
        tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient::new(
            d.channel().await,
        );
    let (_keep_open, requests) = tokio::sync::mpsc::channel(1);
    let second = reflection
        .server_reflection_info(tokio_stream::wrappers::ReceiverStream::new(requests))
        .await
        .unwrap()
        .into_inner();
    // Both slots taken: the scanner's own stream and a third health watch are refused.
    let mut c = d.scanner().await;
    assert_eq!(
        c.watch_status(pb::WatchStatusRequest {})
            .await
            .unwrap_err()
            .code(),
        tonic::Code::ResourceExhausted
    );
    assert_eq!(
        health.watch(watch()).await.unwrap_err().code(),
        tonic::Code::ResourceExhausted
    );
    // One closes: its slot is free again (once the server has seen the reset).
    drop(first);
    let mut opened = false;
    for _ in 0..1000 {
        if c.watch_status(pb::WatchStatusRequest {}).await.is_ok() {
            opened = true;
            break;
        }
        tokio::task::yield_now().await;
    }
    assert!(opened, "the health stream's slot was never freed");
    drop(second);
    d.stop().await;
}

/// A request whose bytes are not its message answers INTERNAL, as gRPC's status-code
/// table says for a request the server cannot parse, and the daemon goes on.
#[tokio::test]
async fn an_undecodable_request_answers_internal_as_grpc_specifies() {
    let d = TestDaemon::start(small).await;
    let tcp = tokio::net::TcpStream::connect(d.addr).await.unwrap();
    let (h2, connection) = h2::client::handshake(tcp).await.unwrap();
    let driver = tokio::spawn(connection);
    let request = http::Request::post("http://localhost/postfit.v1.ScannerService/GetJob")
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap();
    let mut ready = h2.ready().await.unwrap();
    let (response, mut send) = ready.send_request(request, false).unwrap();
    // A length-delimited field (1, the id) claiming 100 bytes where 2 follow.
    send.send_data(
        Bytes::from_static(&[0, 0, 0, 0, 4, 0x0a, 100, b'a', b'b']),
        true,
    )
    .unwrap();
    let code = grpc_status(response.await.unwrap()).await;
    assert_eq!(code, tonic::Code::Internal as i32);
    driver.abort();
    // Still serving.
    d.scanner()
        .await
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap();
    d.stop().await;
}

/// An answer larger than HTTP/2's window is handed whole to the connection's send
/// buffer long before its client reads it: it stays counted until its bytes are
/// freed, so a second one on the same unread connection is refused (each connection
/// once escaped the budget with one answer: 12 connections held 1.1 GiB).
#[tokio::test]
async fn an_answer_waiting_in_the_send_buffer_still_counts_in_the_budget() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.pixels = 192;
        raw.scan.lines = 192;
        // The largest frame then takes 1.23 MiB to answer: a 2 MiB budget holds one
        // 192 × 192 answer (1.13 MiB reserved), not two.
        raw.device.max_frame_mib = 4;
        raw.server.max_response_mib_per_connection = 2;
        raw.server.max_response_mib = 8;
    })
    .await;
    let (mut h2, driver, get) = unread_connection(&d).await;
    let path = "/postfit.v1.ScannerService/GetFrame";
    let first = call(&mut h2, path, &get).await;
    assert_eq!(status_in_head(&first), None);
    let second = call(&mut h2, path, &get).await;
    assert_eq!(
        status_in_head(&second),
        Some(tonic::Code::ResourceExhausted as i32)
    );
    drop((first, second, h2));
    driver.abort();
    d.stop().await;
}

/// Sends a GET on a raw HTTP/2 connection; returns the answer's head, its body unread.
async fn get(
    h2: &mut h2::client::SendRequest<Bytes>,
    path: &str,
) -> http::Response<h2::RecvStream> {
    let request = http::Request::get(format!("http://localhost{path}"))
        .body(())
        .unwrap();
    let mut ready = h2.clone().ready().await.expect("a stream slot");
    let (response, _) = ready.send_request(request, true).expect("send");
    response.await.expect("an answer")
}

/// A replay of a stored frame (WatchFrame) and a download stream from the frame's
/// files: each holds, and reserves, a few lines or one chunk and HTTP/2's send buffer,
/// not the frame (64 unread replays of a 1024² frame once took the daemon from 29 MB
/// to 1.47 GB, and 128 unread downloads 525 MB a connection). Many more fit a
/// connection's budget than whole frames would, they are refused past it, and read to
/// the end they are exactly the frame's files.
#[tokio::test]
async fn replays_and_downloads_stream_and_count_in_the_budget_by_what_they_hold() {
    const MIB: u64 = 1 << 20;
    let (pixels, lines) = (800u64, 800u64);
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.pixels = pixels as u32;
        raw.scan.lines = lines as u32;
        raw.scan.refine_iterations = 0;
        // The largest frame's answer (64 MiB at 104 B a pixel, answered at 32 B a
        // pixel) must fit a connection's budget: 20 MiB.
        raw.device.max_frame_mib = 64;
        raw.server.max_response_mib_per_connection = 20;
        raw.server.max_response_mib = 100;
        raw.server.max_streams_per_connection = 300;
    })
    .await;
    let (mut h2, driver, get_frame) = unread_connection(&d).await;
    let id = get_frame.id.clone();
    let budget = 20 * MIB;
    let whole = 2 * pixels * lines * 16; // GetFrame's pixels, 19.5 MiB
    // The spec'd bound of a replay: 4 lines buffered, one read, one encoded, as f64
    // and encoded (2 × 16 B a pixel of a line), and the 1 MiB send buffer.
    let replay_held = 6 * 2 * pixels * 16 + MIB;
    assert!(replay_held < whole / 10);

    let path = "/postfit.v1.ScannerService/WatchFrame";
    let replay = pb::WatchFrameRequest { id: id.clone() };
    let (unread, refused) = call_until_refused(&mut h2, path, &replay, 100).await;
    let (i, code, _) = refused.expect("100 unread replays were all served");
    assert_eq!(code, tonic::Code::ResourceExhausted as i32);
    assert_eq!(
        i as u64,
        budget / replay_held,
        "unread replays of a 19.5 MiB frame served in a 20 MiB budget"
    );
    // Read to the end by a client that reads, it is the frame's files, line by line.
    let trace = gsf_of(&d, &id, "trace");
    let retrace = gsf_of(&d, &id, "retrace");
    let mut stream = d
        .scanner()
        .await
        .watch_frame(replay)
        .await
        .unwrap()
        .into_inner();
    let mut n = 0usize;
    while let Some(line) = stream.message().await.unwrap() {
        let row = |g: &common::gsf::OracleGsf| -> Vec<f64> {
            g.data[n * pixels as usize..(n + 1) * pixels as usize]
                .iter()
                .map(|&v| f64::from(v) * 1e6)
                .collect()
        };
        assert_eq!((line.line as usize, line.lines as u64), (n, lines));
        assert_eq!(line.trace_um, row(&trace), "trace line {n}");
        assert_eq!(line.retrace_um, row(&retrace), "retrace line {n}");
        n += 1;
    }
    assert_eq!(n as u64, lines);
    // The client gives up on its unread replays: the budget is free again, all of it
    // (the frame's whole answer, 19.5 of the 20 MiB, fits only then).
    drop(unread);
    let mut freed = false;
    for _ in 0..1000 {
        let response = call(&mut h2, "/postfit.v1.ScannerService/GetFrame", &get_frame).await;
        if status_in_head(&response).is_none() {
            freed = true;
            break;
        }
        tokio::task::yield_now().await;
    }
    assert!(
        freed,
        "the budget stayed taken after the replays were dropped"
    );

    // Downloads: a 2.4 MiB GSF reserves its 64 KiB chunk and the send buffer, so an
    // unread connection is answered 503 with Retry-After once those fill the budget
    // (HTTP/2's 64 KiB window lets none of them through whole).
    let (mut h2_down, down_driver) = {
        let tcp = tokio::net::TcpStream::connect(d.addr).await.unwrap();
        let (h2, connection) = h2::client::handshake(tcp).await.unwrap();
        (h2, tokio::spawn(connection))
    };
    let name = format!("{id}-trace.gsf");
    let file = format!("/frames/{id}/{name}");
    let on_disk = std::fs::read(d.data_dir.join(format!("frames/{id}/{name}"))).unwrap();
    let download_held = 64 * 1024 + MIB;
    assert!(on_disk.len() as u64 > 2 * download_held);
    let mut unread = Vec::new();
    let mut refused = None;
    for i in 0..100 {
        let response = get(&mut h2_down, &file).await;
        if response.status() == 200 {
            unread.push(response);
        } else {
            refused = Some((i, response));
            break;
        }
    }
    let (i, response) = refused.expect("100 unread downloads were all served");
    assert_eq!(response.status(), 503);
    assert_eq!(response.headers()["retry-after"], "1");
    assert_eq!(
        i as u64,
        budget / download_held,
        "unread downloads of a {} byte file served in a 20 MiB budget",
        on_disk.len()
    );
    drop((unread, response, h2_down));
    down_driver.abort();
    // Read whole, a download is the file, with its length announced.
    let response = http1_get(&d, &file).await;
    assert_eq!(response.0, 200);
    assert_eq!(response.1, Some(on_disk.len() as u64));
    assert!(response.2 == on_disk, "the downloaded bytes are the file's");
    drop(h2);
    driver.abort();
    d.stop().await;
}

/// Channel `channel` of frame `id`, read from its GSF file by the tests' own reader.
fn gsf_of(d: &TestDaemon, id: &str, channel: &str) -> common::gsf::OracleGsf {
    let path = d.data_dir.join(format!("frames/{id}/{id}-{channel}.gsf"));
    common::gsf::oracle_read(&std::fs::read(path).unwrap())
}

/// GET `path` over HTTP/1.1, read whole: the status, the Content-Length, the body.
async fn http1_get(d: &TestDaemon, path: &str) -> (u16, Option<u64>, Vec<u8>) {
    use http_body_util::BodyExt;
    let tcp = tokio::net::TcpStream::connect(d.addr).await.unwrap();
    let (mut send, connection) =
        hyper::client::conn::http1::handshake(hyper_util::rt::TokioIo::new(tcp))
            .await
            .unwrap();
    let driver = tokio::spawn(connection);
    let request = http::Request::get(path)
        .header(http::header::HOST, d.addr.to_string())
        .body(http_body_util::Empty::<Bytes>::new())
        .unwrap();
    let response = send.send_request(request).await.unwrap();
    let status = response.status().as_u16();
    let length = response
        .headers()
        .get(http::header::CONTENT_LENGTH)
        .map(|v| v.to_str().unwrap().parse().unwrap());
    let body = response
        .into_body()
        .collect()
        .await
        .unwrap()
        .to_bytes()
        .to_vec();
    driver.abort();
    (status, length, body)
}

/// The trailers' (or a trailers-only head's) grpc-status of a raw HTTP/2 answer.
async fn grpc_status(response: http::Response<h2::RecvStream>) -> i32 {
    let (head, mut body) = response.into_parts();
    let trailers = loop {
        match body.data().await {
            Some(Ok(_)) => continue,
            Some(Err(e)) => panic!("{e}"),
            None => break body.trailers().await.unwrap(),
        }
    };
    head.headers
        .get("grpc-status")
        .or_else(|| trailers.as_ref().and_then(|t| t.get("grpc-status")))
        .expect("a grpc-status")
        .to_str()
        .unwrap()
        .parse()
        .unwrap()
}

/// Reflection answers a name it does not know with NOT_FOUND on the stream, quoting
/// at most 48 characters of it, and goes on; `$v` is `v1` or `v1alpha`.
macro_rules! reflection_quotes_little {
    ($name:ident, $v:ident) => {
        #[tokio::test]
        async fn $name() {
            use tonic_reflection::pb::$v::{
                ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
                server_reflection_request::MessageRequest,
                server_reflection_response::MessageResponse,
            };
            let d = TestDaemon::start(small).await;
            let channel = tonic::transport::Channel::from_shared(format!("http://{}", d.addr))
                .unwrap()
                .connect()
                .await
                .unwrap();
            let mut client = ServerReflectionClient::new(channel);
            let long = "postfit.v1.".to_string() + &"N".repeat(20_000);
            let ask = |m| ServerReflectionRequest {
                host: String::new(),
                message_request: Some(m),
            };
            let requests = [
                ask(MessageRequest::FileContainingSymbol(long.clone())),
                ask(MessageRequest::FileByFilename("../".repeat(7_000))),
                ask(MessageRequest::ListServices(String::new())),
            ];
            let mut answers = client
                .server_reflection_info(tokio_stream::iter(requests))
                .await
                .expect("the stream opens")
                .into_inner();
            for _ in 0..2 {
                let answer = answers.message().await.expect("an answer, not an error");
                match answer.unwrap().message_response.unwrap() {
                    MessageResponse::ErrorResponse(e) => {
                        assert_eq!(e.error_code, tonic::Code::NotFound as i32);
                        assert!(e.error_message.chars().count() < 120, "{}", e.error_message);
                        assert!(
                            e.error_message.contains("bytes in all"),
                            "{}",
                            e.error_message
                        );
                    }
                    other => panic!("{other:?}"),
                }
            }
            match answers
                .message()
                .await
                .unwrap()
                .unwrap()
                .message_response
                .unwrap()
            {
                MessageResponse::ListServicesResponse(l) => assert!(
                    l.service
                        .iter()
                        .any(|s| s.name == "postfit.v1.ScannerService"),
                    "{l:?}"
                ),
                other => panic!("{other:?}"),
            }
            assert!(
                answers.message().await.unwrap().is_none(),
                "the stream ends"
            );
            d.stop().await;
        }
    };
}

reflection_quotes_little!(
    reflection_v1_quotes_at_most_48_characters_of_an_unknown_name,
    v1
);
reflection_quotes_little!(
    reflection_v1alpha_quotes_at_most_48_characters_of_an_unknown_name,
    v1alpha
);

/// A reflection request whose bytes are not a request, or that asks nothing, ends
/// the stream with INVALID_ARGUMENT (it once ended OK with no answer).
#[tokio::test]
async fn a_garbage_reflection_request_is_invalid_argument() {
    let d = TestDaemon::start(small).await;
    let tcp = tokio::net::TcpStream::connect(d.addr).await.unwrap();
    let (h2, connection) = h2::client::handshake(tcp).await.unwrap();
    let driver = tokio::spawn(connection);
    for version in ["v1", "v1alpha"] {
        // A length-delimited field claiming 100 bytes where 2 follow; and an empty
        // request (no message_request).
        for body in [
            Bytes::from_static(&[0, 0, 0, 0, 4, 0x0a, 100, b'a', b'b']),
            Bytes::from_static(&[0, 0, 0, 0, 0]),
        ] {
            let path = format!(
                "http://localhost/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo"
            );
            let request = http::Request::post(path)
                .header("content-type", "application/grpc")
                .header("te", "trailers")
                .body(())
                .unwrap();
            let mut ready = h2.clone().ready().await.unwrap();
            let (response, mut send) = ready.send_request(request, false).unwrap();
            send.send_data(body.clone(), true).unwrap();
            let code = grpc_status(response.await.unwrap()).await;
            assert_eq!(
                code,
                tonic::Code::InvalidArgument as i32,
                "{version} {body:?}"
            );
        }
    }
    driver.abort();
    d.stop().await;
}
