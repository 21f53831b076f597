//! The `postfitd` binary as an operator runs it: configuration errors, and signals.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

fn postfitd() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_postfitd"));
    // Only what the test sets: no operator's POSTFIT_* leaks in.
    for (key, _) in std::env::vars() {
        if key.starts_with("POSTFIT_") {
            c.env_remove(key);
        }
    }
    c
}

#[test]
fn a_bad_configuration_exits_2_with_one_line_naming_the_key() {
    let out = postfitd()
        .env("POSTFIT_SCAN__PIXELS", "0")
        .arg("check-config")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("scan.pixels"), "{err}");
    let out = postfitd()
        .arg("--config")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/postfitd.toml"))
        .arg("check-config")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // --config after the subcommand means the same.
    let out = postfitd()
        .arg("check-config")
        .arg("--config")
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/deploy/postfitd.toml"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// SIGINT stops the daemon even after its log pipe was closed (a crashed log shipper
/// must not leave an undying daemon driving the scanner).
#[test]
fn sigint_stops_the_daemon_even_with_its_stderr_closed() {
    let dir = tempfile::tempdir().unwrap();
    let mut child = postfitd()
        .env("POSTFIT_SERVER__LISTEN", "127.0.0.1:0")
        .env("POSTFIT_METRICS__LISTEN", "127.0.0.1:0")
        .env("POSTFIT_DEVICE__CLOCK", "virtual")
        .env("POSTFIT_STORAGE__DATA_DIR", dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    while !line.contains("serving") {
        line.clear();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "the daemon ended before serving"
        );
    }
    drop(stderr);
    let status = Command::new("kill")
        .arg("-INT")
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(status.success());
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait());
    });
    let exited = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("postfitd did not stop within 30 s of SIGINT")
        .unwrap();
    assert!(exited.success(), "{exited:?}");
    assert!(
        !dir.path().join("frames").read_dir().unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with(".tmp"))
    );
}

/// Tokens never reach the log, even at debug level and for refused calls; the
/// token's name does.
#[test]
fn bearer_tokens_are_never_logged() {
    const TOKEN: &str = "tok-9f8e7d6c5b4a39281706f5e4";
    const WRONG: &str = "wrong-1a2b3c4d5e6f7a8b9c0d1e2f";
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("postfitd.toml");
    std::fs::write(
        &config,
        format!(
            "[[auth.tokens]]\nname = \"dashboard-7\"\nrole = \"observer\"\ntoken = \"{TOKEN}\"\n"
        ),
    )
    .unwrap();
    let mut child = postfitd()
        .arg("--config")
        .arg(&config)
        .env("POSTFIT_SERVER__LISTEN", "127.0.0.1:0")
        .env("POSTFIT_METRICS__LISTEN", "127.0.0.1:0")
        .env("POSTFIT_DEVICE__CLOCK", "virtual")
        .env("POSTFIT_STORAGE__DATA_DIR", dir.path().join("data"))
        .env("POSTFIT_LOGGING__FILTER", "debug")
        .env_remove("RUST_LOG")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut log = String::new();
    let mut line = String::new();
    while !line.contains("serving") {
        line.clear();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "ended before serving:\n{log}"
        );
        log.push_str(&line);
    }
    let addr = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("addr="))
        .expect("the serving line names the address")
        .to_string();
    // Read the rest of the log on a thread until the daemon exits.
    let reader = std::thread::spawn(move || {
        let mut rest = String::new();
        let _ = std::io::Read::read_to_string(&mut stderr, &mut rest);
        rest
    });
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        use postfit::api::pb;
        let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut c = pb::scanner_service_client::ScannerServiceClient::new(channel);
        for (token, path, want) in [
            (TOKEN, "status", tonic::Code::Ok),
            (WRONG, "status", tonic::Code::Unauthenticated),
            (TOKEN, "prescan", tonic::Code::PermissionDenied),
        ] {
            let auth: tonic::metadata::MetadataValue<_> =
                format!("Bearer {token}").parse().unwrap();
            let got = if path == "status" {
                let mut r = tonic::Request::new(pb::GetStatusRequest {});
                r.metadata_mut().insert("authorization", auth);
                c.get_status(r).await.map(drop)
            } else {
                let mut r = tonic::Request::new(pb::StartPrescanRequest::default());
                r.metadata_mut().insert("authorization", auth);
                c.start_prescan(r).await.map(drop)
            };
            assert_eq!(got.err().map_or(tonic::Code::Ok, |s| s.code()), want);
        }
    });
    assert!(
        Command::new("kill")
            .arg("-INT")
            .arg(child.id().to_string())
            .status()
            .unwrap()
            .success()
    );
    assert!(child.wait().unwrap().success());
    log.push_str(&reader.join().unwrap());
    assert!(
        log.contains("dashboard-7"),
        "the refusal names the token's owner:\n{log}"
    );
    assert!(!log.contains(TOKEN), "a token was logged:\n{log}");
    assert!(!log.contains(WRONG), "a presented token was logged:\n{log}");
}

/// Under systemd (`Type=notify`): READY=1 once serving, STOPPING=1 on SIGTERM, on the
/// datagram socket named by NOTIFY_SOCKET, as sd_notify(3) specifies.
#[test]
fn systemd_is_told_ready_then_stopping() {
    use std::os::unix::net::UnixDatagram;
    let dir = tempfile::tempdir().unwrap();
    let socket_path = dir.path().join("notify.sock");
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    // A bound on the wait, not a pause: each receive returns as soon as a message is in.
    socket
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let mut child = postfitd()
        .env("NOTIFY_SOCKET", &socket_path)
        .env("POSTFIT_SERVER__LISTEN", "127.0.0.1:0")
        .env("POSTFIT_METRICS__LISTEN", "127.0.0.1:0")
        .env("POSTFIT_DEVICE__CLOCK", "virtual")
        .env("POSTFIT_STORAGE__DATA_DIR", dir.path().join("data"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut buf = [0u8; 4096];
    let mut receive = |what: &str| {
        let n = socket
            .recv(&mut buf)
            .unwrap_or_else(|e| panic!("no {what} notification within 30 s: {e}"));
        String::from_utf8(buf[..n].to_vec()).unwrap()
    };
    let ready = receive("READY=1");
    let lines: Vec<&str> = ready.lines().collect();
    assert!(lines.contains(&"READY=1"), "{ready:?}");
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("STATUS=serving on 127.0.0.1:")
                && l.contains("metrics on 127.0.0.1:")),
        "{ready:?}"
    );
    let status = Command::new("kill")
        .arg("-TERM")
        .arg(child.id().to_string())
        .status()
        .unwrap();
    assert!(status.success());
    let stopping = receive("STOPPING=1");
    assert_eq!(stopping.lines().collect::<Vec<_>>(), ["STOPPING=1"]);
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait());
    });
    let exited = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("postfitd did not stop within 30 s of SIGTERM")
        .unwrap();
    assert!(exited.success(), "{exited:?}");
}

/// A `postfitd` under a fake systemd: `NOTIFY_SOCKET` a datagram socket of the test's,
/// the watchdog at `watchdog_ms`. Returns the child, the socket, and the gRPC address
/// (from the READY status).
fn under_systemd(
    dir: &std::path::Path,
    watchdog_ms: u64,
    env: &[(&str, &str)],
) -> (Daemon, std::os::unix::net::UnixDatagram, String) {
    let path = dir.join("notify.sock");
    let socket = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
    socket
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let mut command = postfitd();
    command
        .env("NOTIFY_SOCKET", &path)
        .env("WATCHDOG_USEC", (watchdog_ms * 1000).to_string())
        .env("POSTFIT_SERVER__LISTEN", "127.0.0.1:0")
        .env("POSTFIT_METRICS__ENABLED", "false")
        .env("POSTFIT_DEVICE__CLOCK", "virtual")
        .env("POSTFIT_STORAGE__DATA_DIR", dir.join("data"))
        .env("POSTFIT_SCAN__PIXELS", "32")
        .env("POSTFIT_SCAN__LINES", "8")
        .env("POSTFIT_SCAN__LINE_RATE_HZ", "10")
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    for (key, value) in env {
        command.env(key, value);
    }
    let child = Daemon(Some(command.spawn().unwrap()));
    let ready = next_notification(&socket, |m| m.contains("READY=1"));
    let addr = ready
        .lines()
        .find_map(|l| l.strip_prefix("STATUS=serving on "))
        .and_then(|s| s.split([',', ' ']).next())
        .unwrap_or_else(|| panic!("no address in {ready:?}"))
        .to_string();
    (child, socket, addr)
}

/// The next notification `want` accepts (at most 1000, each within 30 s).
fn next_notification(
    socket: &std::os::unix::net::UnixDatagram,
    want: impl Fn(&str) -> bool,
) -> String {
    let mut buf = [0u8; 4096];
    for _ in 0..1000 {
        let n = socket
            .recv(&mut buf)
            .expect("no notification from postfitd within 30 s");
        let message = String::from_utf8_lossy(&buf[..n]).trim_end().to_owned();
        if want(&message) {
            return message;
        }
    }
    panic!("1000 notifications, none of them the one awaited");
}

/// Makes the device thread of the daemon at `addr` panic at its next frame's lines.
fn panic_the_device_thread(addr: &str) {
    use postfit::api::pb;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let url = format!("http://{addr}");
        let mut sim = pb::simulator_service_client::SimulatorServiceClient::connect(url.clone())
            .await
            .unwrap();
        sim.inject_fault(pb::InjectFaultRequest {
            fault: pb::SimFault::DevicePanic as i32,
            at_phase: "line".into(),
            ..Default::default()
        })
        .await
        .unwrap();
        let mut c = pb::scanner_service_client::ScannerServiceClient::connect(url)
            .await
            .unwrap();
        c.start_frame(pb::StartFrameRequest::default())
            .await
            .unwrap();
    });
}

/// A child `postfitd`, killed if the test fails before it exits.
struct Daemon(Option<std::process::Child>);

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Waits (at most 60 s) for `daemon` to exit.
fn exit_status(mut daemon: Daemon) -> std::process::ExitStatus {
    let mut child = daemon.0.take().expect("running");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait());
    });
    rx.recv_timeout(Duration::from_secs(60))
        .expect("postfitd did not exit within 60 s")
        .unwrap()
}

/// Under systemd's watchdog the daemon pings while its device thread is alive; when
/// the thread is gone (kept up with `exit_on_critical = false`) it stops pinging and
/// tells systemd to act (`WATCHDOG=trigger`).
#[test]
fn the_watchdog_is_pinged_only_while_the_device_thread_is_alive() {
    let dir = tempfile::tempdir().unwrap();
    let (child, socket, addr) = under_systemd(
        dir.path(),
        400,
        &[("POSTFIT_FAULTS__EXIT_ON_CRITICAL", "false")],
    );
    next_notification(&socket, |m| m == "WATCHDOG=1");
    panic_the_device_thread(&addr);
    next_notification(&socket, |m| m.contains("WATCHDOG=trigger"));
    let status = Command::new("kill")
        .arg("-TERM")
        .arg(child.0.as_ref().unwrap().id().to_string())
        .status()
        .unwrap();
    assert!(status.success());
    assert!(exit_status(child).success());
}

/// A CRITICAL fault (here a device-thread panic) ends the process, after the park,
/// with status 70, so that `Restart=on-failure` brings it back.
#[test]
fn a_critical_fault_exits_70_for_the_service_manager_to_restart() {
    let dir = tempfile::tempdir().unwrap();
    let (child, _socket, addr) = under_systemd(dir.path(), 10_000, &[]);
    panic_the_device_thread(&addr);
    assert_eq!(
        exit_status(child).code(),
        Some(i32::from(postfit::daemon::EXIT_CRITICAL))
    );
}
