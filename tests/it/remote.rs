//! `device.kind = "remote"`: the device thread driving the simulated scanner behind
//! a DAQ server (in-process, on `127.0.0.1:0`, virtual clock) over the DAQ protocol.
//! A short frame through it; a link cut mid-frame (the frame fails naming the link,
//! and the server ramps its drive to rest by itself); and each side's restart, after
//! which the next frame succeeds with no step by hand.

use std::sync::Arc;

use postfit::acquisition::FrameStore;
use postfit::daq::server::{DaqServer, ServerConfig, ServerTls};
use postfit::device::remote::{RemoteScanner, RemoteSettings};
use postfit::device::{
    self, ClockKind, Command, DeviceConfig, DeviceEvent, DeviceHandle, EventKind, JobState, Phase,
    Scanner, ScannerState,
};
use postfit_core::scan::ScanSettings;
use tokio::sync::broadcast::Receiver;
use tokio_util::sync::CancellationToken;

fn server_config() -> ServerConfig {
    ServerConfig {
        clock: ClockKind::Virtual,
        seed: 5,
        ..ServerConfig::default()
    }
}

async fn serve(server: DaqServer, port: u16) -> (std::net::SocketAddr, CancellationToken) {
    let (addr, stop, _) = serve_joined(server, port).await;
    (addr, stop)
}

/// The server on `127.0.0.1:port`, its stop, and its task (which ends once it has
/// stopped serving and let its port go).
async fn serve_joined(
    server: DaqServer,
    port: u16,
) -> (
    std::net::SocketAddr,
    CancellationToken,
    tokio::task::JoinHandle<anyhow::Result<()>>,
) {
    let stop = CancellationToken::new();
    let (addr, serving) = server
        .bind(([127, 0, 0, 1], port).into(), stop.clone())
        .await
        .unwrap();
    (addr, stop, serving)
}

/// Waits (boundedly) until the server's session has ended.
async fn ended_session(server: &DaqServer) {
    tokio::time::timeout(crate::common::JOB_TIMEOUT, server.session_ended())
        .await
        .expect("the session ended");
}

fn settings(addr: std::net::SocketAddr) -> RemoteSettings {
    RemoteSettings {
        address: format!("http://{addr}"),
        watchdog_ms: 100,
        call_timeout_ms: 500,
        ..RemoteSettings::default()
    }
}

struct Daemon {
    handle: DeviceHandle,
    thread: device::DeviceThread,
    shutdown: CancellationToken,
    _dir: tempfile::TempDir,
}

/// The device thread on the DAQ server at `addr`: 4 lines of 32 pixels at 10 lines/s.
async fn daemon(addr: std::net::SocketAddr) -> Daemon {
    daemon_on(settings(addr)).await
}

/// The device thread on the DAQ server `remote` names.
async fn daemon_on(remote: RemoteSettings) -> Daemon {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(FrameStore::open(dir.path()).unwrap());
    let shutdown = CancellationToken::new();
    let config = DeviceConfig {
        clock: ClockKind::Virtual,
        settings: ScanSettings {
            pixels: 32,
            lines: 4,
            line_rate_hz: 10.0,
            ..ScanSettings::default()
        },
        ..DeviceConfig::default()
    };
    // A runtime of its own is in the backend: it is made and dropped off the test's.
    let token = shutdown.clone();
    let (handle, thread) = tokio::task::spawn_blocking(move || {
        let scanner = RemoteScanner::connect(&remote).expect("connected");
        let info = scanner.info();
        assert!(info.tracking && !info.closed_loop, "{info:?}");
        device::spawn(Box::new(scanner), config, store, token).map_err(|e| e.to_string())
    })
    .await
    .unwrap()
    .expect("the device started");
    Daemon {
        handle,
        thread,
        shutdown,
        _dir: dir,
    }
}

impl Daemon {
    async fn frame(&self) -> DeviceEvent {
        let mut events = self.handle.events();
        let job = self.handle.request(Command::StartFrame).await.unwrap();
        follow(&mut events, &job.id, |_| false).await
    }

    async fn stop(self) {
        self.shutdown.cancel();
        drop(self.handle);
        tokio::task::spawn_blocking(move || self.thread.join())
            .await
            .unwrap()
            .unwrap();
    }
}

/// Follows job `id` to its end, calling `at` on each of its events until it says
/// it is done with them.
async fn follow(
    events: &mut Receiver<DeviceEvent>,
    id: &str,
    mut at: impl FnMut(&DeviceEvent) -> bool,
) -> DeviceEvent {
    let mut seen = false;
    loop {
        let e = events.recv().await.unwrap();
        if e.status.job.as_ref().is_none_or(|j| j.id != id) {
            continue;
        }
        if !seen {
            seen = at(&e);
        }
        if e.kind == EventKind::JobEnded {
            return e;
        }
    }
}

fn ended(e: &DeviceEvent) -> (JobState, String) {
    let job = e.status.job.as_ref().unwrap();
    (job.state, job.error.clone().unwrap_or_default())
}

/// A whole postfit frame (prescan with the server's loop, refinement, lines) through
/// the DAQ server, then a closed-loop one; the daemon's park leaves the server at rest.
#[tokio::test]
async fn a_frame_runs_through_the_daq_server_with_its_loop() {
    let server = DaqServer::new(server_config()).unwrap();
    let (addr, stop) = serve(server.clone(), 0).await;
    let d = daemon(addr).await;
    let end = d.frame().await;
    assert_eq!(ended(&end).0, JobState::Done, "{:?}", ended(&end));
    let frame = end.status.job.as_ref().unwrap().frame_id.clone().unwrap();
    let meta = d.handle.frame_index().get(&frame).expect("listed");
    assert_eq!(
        meta.instrument.as_ref().unwrap().backend,
        "remote: simulator"
    );
    let mut events = d.handle.events();
    let job = d
        .handle
        .request(|r| Command::StartFrameIn(postfit_core::scan::DriveMode::ClosedLoop, r))
        .await
        .unwrap();
    let end = follow(&mut events, &job.id, |_| false).await;
    assert_eq!(ended(&end).0, JobState::Done, "{:?}", ended(&end));
    d.stop().await;
    // The daemon parked at its rest (0 V), and the session ended.
    ended_session(&server).await;
    assert!(!server.in_session());
    assert!(server.drive_v().abs() < 1e-9, "{} V", server.drive_v());
    stop.cancel();
}

/// The link cut mid-frame: the frame fails naming the link, the scanner faults and
/// parks (on a new session: the server answers again); cleared, the next frame runs.
#[tokio::test]
async fn a_link_cut_mid_frame_fails_the_frame_naming_the_link() {
    let server = DaqServer::new(server_config()).unwrap();
    let (addr, stop) = serve(server.clone(), 0).await;
    let d = daemon(addr).await;
    let mut events = d.handle.events();
    let job = d.handle.request(Command::StartFrame).await.unwrap();
    let cutter = server.clone();
    let end = follow(&mut events, &job.id, move |e| {
        let line = matches!(e.status.job.as_ref().unwrap().phase, Phase::Line { .. });
        if line {
            cutter.cut_link();
        }
        line
    })
    .await;
    let (state, error) = ended(&end);
    assert_eq!(state, JobState::Failed, "{error}");
    assert!(
        error.contains("the link to the backend failed") && error.contains("DAQ server"),
        "{error}"
    );
    assert_eq!(end.status.state, ScannerState::Fault);
    d.handle.request(Command::ClearFault).await.unwrap();
    let end = d.frame().await;
    assert_eq!(ended(&end).0, JobState::Done, "{:?}", ended(&end));
    d.stop().await;
    stop.cancel();
}

/// The server keeps the hardware safe by itself: a host that drove the scanner to
/// 30 V and then went silent (its stream open, nothing sent, not even heartbeats)
/// finds the session ended by the watchdog and the drive ramped to rest.
#[tokio::test]
async fn the_server_ramps_to_rest_by_itself_when_the_host_goes_silent() {
    use pb::host_message::Body;
    use postfit_proto::daq as pb;
    let server = DaqServer::new(server_config()).unwrap();
    let (addr, stop) = serve(server.clone(), 0).await;
    let mut client = pb::daq_service_client::DaqServiceClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let mut inbound = client
        .session(tokio_stream::wrappers::UnboundedReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let send = |seq: u64, body: Body| {
        tx.send(pb::HostMessage {
            seq,
            body: Some(body),
        })
        .unwrap();
    };
    send(
        1,
        Body::Hello(pb::Hello {
            client: "test".into(),
            watchdog_ms: 50,
        }),
    );
    let welcome = inbound.message().await.unwrap().unwrap();
    let Some(pb::daq_message::Body::Welcome(w)) = welcome.body else {
        panic!("{welcome:?}");
    };
    assert_eq!(w.watchdog_ms, 50);
    assert_eq!(w.drive_v, 0.0);
    send(2, Body::Start(pb::StartStream { track: None }));
    assert!(matches!(
        inbound.message().await.unwrap().unwrap().body,
        Some(pb::daq_message::Body::Done(_))
    ));
    // A ramp to 30 V over 1000 samples (3 V/ms), then silence.
    let n = 1000;
    send(
        3,
        Body::Block(pb::Block {
            first_sample: w.sample_clock,
            drive_v: (1..=n)
                .map(|k| 30.0 * f64::from(k) / f64::from(n))
                .collect(),
            reference_um: vec![f64::NAN; n as usize],
            y_um: vec![0.0; n as usize],
        }),
    );
    let readings = inbound.message().await.unwrap().unwrap();
    let Some(pb::daq_message::Body::Readings(r)) = readings.body else {
        panic!("{readings:?}");
    };
    assert_eq!(*r.drive_v.last().unwrap(), 30.0);
    // The session ends (the stream closes) once the watchdog has tripped and the
    // ramp is done.
    while inbound.message().await.ok().flatten().is_some() {}
    ended_session(&server).await;
    assert!(!server.in_session());
    assert_eq!(server.drive_v(), 0.0, "at rest");
    drop(tx);
    stop.cancel();
}

/// Each side survives the other's restart: a daemon stopped and started again on
/// the same server, and a server stopped and started again (same port) under the
/// same daemon; after each the next frame succeeds with no step by hand.
#[tokio::test]
async fn each_side_survives_the_others_restart() {
    let server = DaqServer::new(server_config()).unwrap();
    let (addr, stop, serving) = serve_joined(server.clone(), 0).await;
    let d = daemon(addr).await;
    assert_eq!(ended(&d.frame().await).0, JobState::Done);
    d.stop().await;
    // A new daemon on the same server.
    ended_session(&server).await;
    let d = daemon(addr).await;
    assert_eq!(ended(&d.frame().await).0, JobState::Done);
    // The server goes away and comes back on its port, at rest (a new process).
    stop.cancel();
    server.cut_link();
    tokio::time::timeout(crate::common::JOB_TIMEOUT, serving)
        .await
        .expect("the server stopped")
        .unwrap()
        .unwrap();
    let again = DaqServer::new(server_config()).unwrap();
    let (_, stop) = serve(again.clone(), addr.port()).await;
    let end = d.frame().await;
    assert_eq!(ended(&end).0, JobState::Done, "{:?}", ended(&end));
    assert!(d.handle.status().fault.is_none());
    d.stop().await;
    stop.cancel();
}

/// A certificate for `name` signed by `ca` (for a server, or for a client): its PEM
/// chain and its key.
fn signed(
    ca: &rcgen::Issuer<'static, rcgen::KeyPair>,
    name: &str,
    server: bool,
) -> (String, String) {
    let mut params = rcgen::CertificateParams::new(vec![name.to_string()]).unwrap();
    params.extended_key_usages.push(if server {
        rcgen::ExtendedKeyUsagePurpose::ServerAuth
    } else {
        rcgen::ExtendedKeyUsagePurpose::ClientAuth
    });
    let key = rcgen::KeyPair::generate().unwrap();
    (
        params.signed_by(&key, ca).unwrap().pem(),
        key.serialize_pem(),
    )
}

/// The link over mutual TLS (a CA that signs the server's and the daemon's
/// certificates): a frame runs; a host that does not trust the server's CA, one
/// without a certificate of its own, and one in plain text are each refused, naming
/// the DAQ server.
#[tokio::test]
async fn the_link_runs_over_mutual_tls_and_refuses_hosts_it_cannot_trust() {
    let dir = tempfile::tempdir().unwrap();
    let mut params = rcgen::CertificateParams::new(Vec::new()).unwrap();
    params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let ca_pem = params.self_signed(&ca_key).unwrap().pem();
    let ca = rcgen::Issuer::new(params, ca_key);
    let (server_cert, server_key) = signed(&ca, "daq.lab", true);
    let (host_cert, host_key) = signed(&ca, "postfitd", false);
    let file = |name: &str, pem: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, pem).unwrap();
        path
    };
    let server = DaqServer::new(ServerConfig {
        tls: Some(ServerTls {
            cert: server_cert.into_bytes(),
            key: server_key.into_bytes(),
            client_ca: Some(ca_pem.clone().into_bytes()),
        }),
        ..server_config()
    })
    .unwrap();
    let (addr, stop) = serve(server.clone(), 0).await;
    let trusted = RemoteSettings {
        address: format!("https://{addr}"),
        tls_ca: file("ca.pem", &ca_pem),
        tls_domain: "daq.lab".into(),
        tls_cert: file("host.pem", &host_cert),
        tls_key: file("host.key", &host_key),
        ..settings(addr)
    };
    trusted.validate().unwrap();
    let other = rcgen::generate_simple_self_signed(vec!["daq.lab".to_string()]).unwrap();
    let refused = [
        (
            "a CA that did not sign the server's certificate",
            "invalid peer certificate",
            RemoteSettings {
                tls_ca: file("other.pem", &other.cert.pem()),
                ..trusted.clone()
            },
        ),
        (
            "no certificate of the host's own",
            "remote.tls_cert and remote.tls_key",
            RemoteSettings {
                tls_cert: Default::default(),
                tls_key: Default::default(),
                ..trusted.clone()
            },
        ),
        ("plain text", "the session was refused", settings(addr)),
    ];
    for (what, cause, remote) in refused {
        let refused = tokio::task::spawn_blocking(move || RemoteScanner::connect(&remote).err())
            .await
            .unwrap();
        match refused {
            Some(device::ScannerError::LinkLost(why)) => {
                assert!(
                    why.contains("the DAQ server at") && why.contains(cause),
                    "{what}: {why}"
                )
            }
            other => panic!("{what}: {other:?}"),
        }
    }
    let d = daemon_on(trusted).await;
    let end = d.frame().await;
    assert_eq!(ended(&end).0, JobState::Done, "{:?}", ended(&end));
    d.stop().await;
    stop.cancel();
}
