//! `device.kind = "remote"`: the scanner behind a DAQ server, driven over the DAQ
//! protocol (`proto/postfit/daq/v1/daq.proto`) on one bidirectional gRPC stream.
//!
//! [`RemoteScanner`] is a [`Scanner`] like any other to the device thread: its calls
//! send messages and, where the trait waits (a collect, a start, a stop), wait for the
//! answer, within `[remote] call_timeout_ms`. A small runtime of its own carries the
//! stream and sends heartbeats, so the server's watchdog is fed while the daemon lives,
//! whatever the device thread does. A call that finds the link gone, silent or
//! refused fails with [`ScannerError::LinkLost`] (an ERROR fault: the job fails, the
//! device parks as far as the link lets it, and the server has ramped to rest by
//! itself); the next call between streams connects again, so the next job runs after
//! a server restart with no step by hand.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use postfit_proto::daq as pb;
use postfit_proto::daq::daq_service_client::DaqServiceClient;
use tokio::sync::mpsc;

use super::daq_wire as daq;
use super::scanner::{DeviceInfo, DriveSample, Reading, Scanner, ScannerError, StreamMode};
use crate::logging::causes;

/// `[remote]`: where the DAQ server is and how the link is watched.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RemoteSettings {
    /// The DAQ server, `http://host:port`, or `https://host:port` for TLS.
    pub address: String,
    /// With `https://`: the CA (PEM) that signed the server's certificate; empty
    /// trusts the system's roots.
    pub tls_ca: PathBuf,
    /// With `https://`: the name the server's certificate must carry, when it is not
    /// the address's host (empty: the host).
    pub tls_domain: String,
    /// With `https://`, for a server that asks hosts for a certificate (mutual TLS):
    /// the daemon's certificate chain (PEM), with `tls_key`.
    pub tls_cert: PathBuf,
    /// The private key of `tls_cert` (PEM).
    pub tls_key: PathBuf,
    /// The watchdog asked of the server, ms: it ramps the drive to rest when the
    /// daemon is silent that long. Heartbeats go every quarter of it.
    pub watchdog_ms: u32,
    /// How long a call waits for the server's answer, ms (beyond the block's own
    /// duration): past it the link counts as lost.
    pub call_timeout_ms: u32,
    /// How long connecting may take, ms.
    pub connect_timeout_ms: u32,
}

impl Default for RemoteSettings {
    fn default() -> Self {
        Self {
            address: "http://127.0.0.1:50061".into(),
            tls_ca: PathBuf::new(),
            tls_domain: String::new(),
            tls_cert: PathBuf::new(),
            tls_key: PathBuf::new(),
            watchdog_ms: 200,
            call_timeout_ms: 1000,
            connect_timeout_ms: 1000,
        }
    }
}

impl RemoteSettings {
    /// Each bad field, named.
    ///
    /// # Errors
    /// `(key, why)` of the first bad field.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        let tls = match self.address.parse::<http::Uri>() {
            Ok(uri) if uri.host().is_some() && uri.scheme_str() == Some("http") => false,
            Ok(uri) if uri.host().is_some() && uri.scheme_str() == Some("https") => true,
            _ => {
                return Err((
                    "remote.address",
                    format!(
                        "`{}` is not an http://host:port (or, for TLS, https://host:port) address",
                        self.address
                    ),
                ));
            }
        };
        let set = [
            ("remote.tls_ca", !self.tls_ca.as_os_str().is_empty()),
            ("remote.tls_domain", !self.tls_domain.is_empty()),
            ("remote.tls_cert", !self.tls_cert.as_os_str().is_empty()),
            ("remote.tls_key", !self.tls_key.as_os_str().is_empty()),
        ];
        if let Some((key, _)) = set.iter().find(|(_, on)| *on).filter(|_| !tls) {
            return Err((
                key,
                format!(
                    "is set but remote.address `{}` is plain http://: give https:// for TLS",
                    self.address
                ),
            ));
        }
        if set[2].1 != set[3].1 {
            return Err((
                "remote.tls_cert",
                "give both remote.tls_cert and remote.tls_key (mutual TLS), or neither".into(),
            ));
        }
        if !(20..=10_000).contains(&self.watchdog_ms) {
            return Err((
                "remote.watchdog_ms",
                format!("= {}: give 20 to 10000 ms", self.watchdog_ms),
            ));
        }
        if !(50..=60_000).contains(&self.call_timeout_ms) {
            return Err((
                "remote.call_timeout_ms",
                format!("= {}: give 50 to 60000 ms", self.call_timeout_ms),
            ));
        }
        if !(50..=60_000).contains(&self.connect_timeout_ms) {
            return Err((
                "remote.connect_timeout_ms",
                format!("= {}: give 50 to 60000 ms", self.connect_timeout_ms),
            ));
        }
        Ok(())
    }

    /// Whether the address asks for TLS (`https://`, in any case).
    pub fn tls(&self) -> bool {
        self.address
            .parse::<http::Uri>()
            .is_ok_and(|uri| uri.scheme_str() == Some("https"))
    }

    /// The link's TLS, its files read: `None` for an `http://` address.
    ///
    /// # Errors
    /// `(key, why)`: a file that cannot be read.
    pub fn client_tls(
        &self,
    ) -> Result<Option<tonic::transport::ClientTlsConfig>, (&'static str, String)> {
        if !self.tls() {
            return Ok(None);
        }
        let read = |key: &'static str, path: &Path| {
            std::fs::read(path).map_err(|e| (key, format!("{}: {e}", path.display())))
        };
        let mut tls = tonic::transport::ClientTlsConfig::new();
        tls = if self.tls_ca.as_os_str().is_empty() {
            tls.with_native_roots()
        } else {
            tls.ca_certificate(tonic::transport::Certificate::from_pem(read(
                "remote.tls_ca",
                &self.tls_ca,
            )?))
        };
        if !self.tls_domain.is_empty() {
            tls = tls.domain_name(self.tls_domain.clone());
        }
        if !self.tls_cert.as_os_str().is_empty() {
            tls = tls.identity(tonic::transport::Identity::from_pem(
                read("remote.tls_cert", &self.tls_cert)?,
                read("remote.tls_key", &self.tls_key)?,
            ));
        }
        Ok(Some(tls))
    }
}

/// One session's link.
struct Link {
    /// The host's messages out.
    tx: mpsc::UnboundedSender<pb::HostMessage>,
    /// The server's messages in (`Err`: the stream ended, and why).
    rx: Receiver<Result<pb::DaqMessage, String>>,
    /// Ends the heartbeats and the stream.
    stop: tokio_util::sync::CancellationToken,
}

impl Drop for Link {
    fn drop(&mut self) {
        self.stop.cancel();
    }
}

/// A block sent and not yet answered.
struct Pending {
    seq: u64,
    first: u64,
    len: usize,
}

/// The scanner behind a DAQ server.
pub struct RemoteScanner {
    settings: RemoteSettings,
    runtime: tokio::runtime::Runtime,
    link: Option<Link>,
    /// What the server said the hardware is (at the first connection: a reconnection
    /// must find the same).
    info: DeviceInfo,
    /// The last sequence number used (heartbeats share it).
    seq: Arc<AtomicU64>,
    /// The sample clock as the server last told it.
    clock: u64,
    /// The drive the hardware was last told to hold, V.
    drive_v: f64,
    /// Blocks sent and not yet answered, oldest first.
    pending: VecDeque<Pending>,
    /// Whether a stream runs.
    streaming: bool,
    /// Wall time of the stream's first readings and its sample then.
    origin: Option<(Instant, u64)>,
    /// The worst lateness seen, s.
    max_lateness_s: f64,
    /// When an idle call last tried to connect again.
    last_attempt: Option<Instant>,
    /// Whether the server is known unreachable (said once).
    unreachable: bool,
    /// Whether the server's clock is virtual.
    virtual_clock: bool,
    /// The heartbeats' interval, ms.
    heartbeat_ms: Arc<AtomicU64>,
    /// The sensor as the device last set it (set again on a new session).
    sensor_on: bool,
}

impl RemoteScanner {
    /// Connects to the DAQ server `settings` names and takes its account of the
    /// hardware.
    ///
    /// # Errors
    /// No server answers there, or it does not speak the protocol.
    pub fn connect(settings: &RemoteSettings) -> Result<Self, ScannerError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("postfit-daq-link")
            .enable_all()
            .build()
            .map_err(|e| ScannerError::LinkLost(format!("cannot start the link's runtime: {e}")))?;
        let mut me = Self {
            settings: settings.clone(),
            runtime,
            link: None,
            info: DeviceInfo {
                kind: String::new(),
                sample_rate_hz: 1.0,
                drive_min_v: 0.0,
                drive_max_v: 0.0,
                stroke_um: (0.0, 0.0),
                y_stroke_um: (0.0, 0.0),
                resonance_hz: 0.0,
                damping: 0.0,
                gain_um_per_v: 0.0,
                sensor_bandwidth_hz: 0.0,
                min_block_samples: 1,
                max_block_samples: 1,
                closed_loop: false,
                tracking: false,
                queue_blocks: 1,
            },
            seq: Arc::new(AtomicU64::new(0)),
            clock: 0,
            drive_v: f64::NAN,
            pending: VecDeque::new(),
            streaming: false,
            origin: None,
            max_lateness_s: 0.0,
            last_attempt: None,
            unreachable: false,
            virtual_clock: false,
            heartbeat_ms: Arc::new(AtomicU64::new(50)),
            sensor_on: false,
        };
        let welcome = me.open_link()?;
        me.info = daq::info_from_proto(&welcome.info.unwrap_or_default());
        me.drive_v = welcome.drive_v;
        me.virtual_clock = welcome.virtual_clock;
        tracing::info!(address = %settings.address, server = %welcome.server, kind = %me.info.kind, watchdog_ms = welcome.watchdog_ms, "connected to the DAQ server");
        Ok(me)
    }

    /// A new session: connect, Hello, Welcome.
    fn open_link(&mut self) -> Result<pb::Welcome, ScannerError> {
        let address = self.settings.address.clone();
        let connect_timeout = Duration::from_millis(u64::from(self.settings.connect_timeout_ms));
        let heartbeat_ms = self.heartbeat_ms.clone();
        heartbeat_ms.store(
            u64::from(self.settings.watchdog_ms / 4).max(5),
            Ordering::SeqCst,
        );
        let (tx, out_rx) = mpsc::unbounded_channel::<pb::HostMessage>();
        let (in_tx, rx) = std::sync::mpsc::channel();
        let stop = tokio_util::sync::CancellationToken::new();
        let seq = self.seq.clone();
        let lost = |e: String| ScannerError::LinkLost(format!("the DAQ server at {address}: {e}"));
        let tls = self
            .settings
            .client_tls()
            .map_err(|(key, why)| lost(format!("{key}: {why}")))?;
        let cert_hint = tls.is_some() && self.settings.tls_cert.as_os_str().is_empty();
        let started = self.runtime.block_on(async {
            let mut endpoint = tonic::transport::Endpoint::from_shared(address.clone())
                .map_err(|e| e.to_string())?
                .connect_timeout(connect_timeout)
                .tcp_nodelay(true);
            if let Some(tls) = tls {
                endpoint = endpoint
                    .tls_config(tls)
                    .map_err(|e| format!("the TLS settings cannot be used ({e})"))?;
            }
            let channel = tokio::time::timeout(connect_timeout, endpoint.connect())
                .await
                .map_err(|_| "no answer to the connection".to_owned())?
                .map_err(|e| format!("cannot connect ({})", causes(&e)))?;
            let mut client = DaqServiceClient::new(channel).max_decoding_message_size(64 << 20);
            let outbound = tokio_stream::wrappers::UnboundedReceiverStream::new(out_rx);
            let inbound = tokio::time::timeout(connect_timeout, client.session(outbound))
                .await
                .map_err(|_| "no answer to the session".to_owned())?
                .map_err(|s| match std::error::Error::source(&s).map(causes) {
                    // The transport failed under the call: a server that wants a
                    // host's certificate drops the connection after the handshake.
                    Some(below) => format!(
                        "the session was refused: {}: {below}{}",
                        s.message(),
                        if cert_hint {
                            " (a server that asks hosts for a certificate refuses one without: remote.tls_cert and remote.tls_key)"
                        } else {
                            ""
                        }
                    ),
                    None => format!("the session was refused: {}", s.message()),
                })?
                .into_inner();
            Ok::<_, String>(inbound)
        });
        let mut inbound = started.map_err(&lost)?;
        let stop_in = stop.clone();
        self.runtime.spawn(async move {
            loop {
                tokio::select! {
                    () = stop_in.cancelled() => break,
                    m = inbound.message() => {
                        let end = match m {
                            Ok(Some(m)) => in_tx.send(Ok(m)).is_err(),
                            Ok(None) => { let _ = in_tx.send(Err("the server closed the session".into())); true }
                            Err(s) => { let _ = in_tx.send(Err(format!("the stream failed: {}", s.message()))); true }
                        };
                        if end { break; }
                    }
                }
            }
        });
        let beat_tx = tx.clone();
        let stop_beat = stop.clone();
        self.runtime.spawn(async move {
            loop {
                let every = Duration::from_millis(heartbeat_ms.load(Ordering::SeqCst));
                tokio::select! {
                    () = stop_beat.cancelled() => break,
                    () = tokio::time::sleep(every) => {
                        let m = pb::HostMessage {
                            seq: seq.fetch_add(1, Ordering::SeqCst) + 1,
                            body: Some(pb::host_message::Body::Heartbeat(pb::Heartbeat {})),
                        };
                        if beat_tx.send(m).is_err() { break; }
                    }
                }
            }
        });
        self.link = Some(Link { tx, rx, stop });
        self.pending.clear();
        self.streaming = false;
        let hello = pb::host_message::Body::Hello(pb::Hello {
            client: format!("postfitd {}", env!("CARGO_PKG_VERSION")),
            watchdog_ms: self.settings.watchdog_ms,
        });
        let seq = self.send(hello)?;
        match self.answer(seq, Duration::ZERO)? {
            pb::daq_message::Body::Welcome(w) => {
                self.clock = w.sample_clock;
                // The watchdog the server took: heartbeats every quarter of it.
                if w.watchdog_ms > 0 {
                    self.heartbeat_ms
                        .store(u64::from(w.watchdog_ms / 4).max(5), Ordering::SeqCst);
                }
                Ok(w)
            }
            _ => Err(self.lose("the server did not answer Hello with Welcome")),
        }
    }

    /// The link is gone: dropped, and the error that says so.
    fn lose(&mut self, why: &str) -> ScannerError {
        self.link = None;
        self.pending.clear();
        self.streaming = false;
        ScannerError::LinkLost(format!(
            "the DAQ server at {}: {why}",
            self.settings.address
        ))
    }

    /// Between streams: connects again if the link was lost, and checks the server is
    /// the same hardware, where the daemon left it.
    fn ensure_link(&mut self) -> Result<(), ScannerError> {
        // What came while nothing was asked: heartbeats, or the news that the
        // session ended (a server restart, a cut link).
        if let Some(link) = &self.link {
            loop {
                match link.rx.try_recv() {
                    Ok(Ok(_)) => {}
                    Ok(Err(why)) => {
                        tracing::warn!(%why, "the DAQ server's session ended; connecting again");
                        self.link = None;
                        break;
                    }
                    Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                        self.link = None;
                        break;
                    }
                    Err(std::sync::mpsc::TryRecvError::Empty) => break,
                }
            }
        }
        if self.link.is_some() {
            return Ok(());
        }
        let welcome = self.open_link()?;
        let info = daq::info_from_proto(&welcome.info.unwrap_or_default());
        if info != self.info {
            return Err(self
                .lose("it reconnected reporting other hardware than at start: restart postfitd"));
        }
        if self.drive_v.is_finite() && (welcome.drive_v - self.drive_v).abs() > 1e-6 {
            tracing::warn!(
                held_v = welcome.drive_v,
                left_v = self.drive_v,
                "the DAQ server reconnected holding another drive than the daemon left (it restarted, or its watchdog ramped to rest)"
            );
        }
        self.drive_v = welcome.drive_v;
        tracing::info!(address = %self.settings.address, "reconnected to the DAQ server");
        // A new session starts with the sensor off; the device may have it on.
        if self.sensor_on {
            self.call(pb::host_message::Body::SetSensor(pb::SetSensor {
                on: true,
            }))?;
        }
        Ok(())
    }

    /// Sends `body`; its sequence number.
    fn send(&mut self, body: pb::host_message::Body) -> Result<u64, ScannerError> {
        let seq = self.seq.fetch_add(1, Ordering::SeqCst) + 1;
        let Some(link) = &self.link else {
            return Err(self.lose("not connected"));
        };
        if link
            .tx
            .send(pb::HostMessage {
                seq,
                body: Some(body),
            })
            .is_err()
        {
            return Err(self.lose("the link closed"));
        }
        Ok(seq)
    }

    /// Waits for the answer to `seq` (within the call timeout plus `beyond`),
    /// passing over heartbeats and answers to dropped blocks; a Failure is its error.
    fn answer(
        &mut self,
        seq: u64,
        beyond: Duration,
    ) -> Result<pb::daq_message::Body, ScannerError> {
        let deadline = Instant::now()
            + beyond
            + Duration::from_millis(u64::from(self.settings.call_timeout_ms));
        loop {
            let Some(link) = &self.link else {
                return Err(self.lose("not connected"));
            };
            let left = deadline.saturating_duration_since(Instant::now());
            let message = match link.rx.recv_timeout(left) {
                Ok(Ok(m)) => m,
                Ok(Err(why)) => return Err(self.lose(&why)),
                Err(RecvTimeoutError::Timeout) => {
                    let ms = self.settings.call_timeout_ms;
                    return Err(self.lose(&format!(
                        "no answer within {ms} ms (remote.call_timeout_ms)"
                    )));
                }
                Err(RecvTimeoutError::Disconnected) => return Err(self.lose("the link closed")),
            };
            let Some(body) = message.body else { continue };
            match body {
                pb::daq_message::Body::Heartbeat(_) => {}
                pb::daq_message::Body::Failure(f) if message.seq == seq || message.seq == 0 => {
                    return Err(daq::failure_from_proto(&f));
                }
                body if message.seq == seq => return Ok(body),
                _ => {}
            }
        }
    }

    /// A call answered with Done; the server's sample clock after it.
    fn call(&mut self, body: pb::host_message::Body) -> Result<(), ScannerError> {
        let seq = self.send(body)?;
        match self.answer(seq, Duration::ZERO)? {
            pb::daq_message::Body::Done(d) => {
                self.clock = d.sample_clock;
                Ok(())
            }
            _ => Err(self.lose("an answer that is not Done")),
        }
    }
}

impl Scanner for RemoteScanner {
    fn info(&self) -> DeviceInfo {
        self.info.clone()
    }

    fn set_sensor(&mut self, on: bool) -> Result<(), ScannerError> {
        self.ensure_link()?;
        self.call(pb::host_message::Body::SetSensor(pb::SetSensor { on }))?;
        self.sensor_on = on;
        Ok(())
    }

    fn start(&mut self, mode: StreamMode) -> Result<(), ScannerError> {
        self.ensure_link()?;
        let track = match mode {
            StreamMode::OpenLoop => None,
            StreamMode::Track(mut l) => {
                // From the drive the hardware holds (after a reconnect it may not be
                // the one the device last wrote).
                if self.drive_v.is_finite() {
                    l.start_v = self.drive_v;
                }
                Some(daq::loop_to_proto(&l))
            }
        };
        self.call(pb::host_message::Body::Start(pb::StartStream { track }))?;
        self.streaming = true;
        self.origin = None;
        Ok(())
    }

    fn submit(&mut self, block: &[DriveSample]) -> Result<(), ScannerError> {
        let first = self.clock + self.pending.iter().map(|p| p.len as u64).sum::<u64>();
        let body = pb::host_message::Body::Block(pb::Block {
            first_sample: first,
            drive_v: block.iter().map(|d| d.drive_v).collect(),
            reference_um: block.iter().map(|d| d.reference_um).collect(),
            y_um: block.iter().map(|d| d.y_um).collect(),
        });
        let seq = self.send(body)?;
        self.pending.push_back(Pending {
            seq,
            first,
            len: block.len(),
        });
        Ok(())
    }

    fn collect(&mut self, readings: &mut Vec<Reading>) -> Result<u64, ScannerError> {
        let Some(p) = self.pending.pop_front() else {
            return Err(ScannerError::Refused(
                "collect with no block submitted".into(),
            ));
        };
        // The block takes its own time to be clocked out, behind those before it.
        let queued_s =
            (p.first + p.len as u64).saturating_sub(self.clock) as f64 / self.info.sample_rate_hz;
        let r = match self.answer(p.seq, Duration::from_secs_f64(queued_s))? {
            pb::daq_message::Body::Readings(r) => r,
            _ => return Err(self.lose("an answer to a block that is not its readings")),
        };
        let n = p.len;
        let sized = |v: &[f64]| v.is_empty() || v.len() == n;
        if r.first_sample != p.first
            || r.drive_v.len() != n
            || r.height_um.len() != n
            || !sized(&r.sensor_um)
            || !sized(&r.true_x_um)
        {
            return Err(self.lose(&format!(
                "readings for sample {} ({} of them) answered a block of {n} at sample {}",
                r.first_sample,
                r.drive_v.len(),
                p.first
            )));
        }
        readings.clear();
        readings.extend((0..n).map(|i| Reading {
            sensor_um: r.sensor_um.get(i).copied(),
            height_um: r.height_um[i],
            drive_v: r.drive_v[i],
            slew_limited: false,
            true_x_um: r.true_x_um.get(i).copied(),
        }));
        for &i in &r.slew_limited {
            if let Some(reading) = readings.get_mut(i as usize) {
                reading.slew_limited = true;
            }
        }
        self.clock = p.first + n as u64;
        if let Some(last) = readings.last() {
            self.drive_v = last.drive_v;
        }
        // Lateness: how far the readings come behind the stream's own clock, counted
        // from its first readings.
        let now = Instant::now();
        match self.origin {
            None => self.origin = Some((now, self.clock)),
            Some((t0, s0)) => {
                let due = (self.clock - s0) as f64 / self.info.sample_rate_hz;
                let late = now.duration_since(t0).as_secs_f64() - due;
                if late > self.max_lateness_s {
                    tracing::debug!(
                        late_ms = late * 1e3,
                        sample = p.first,
                        since_stream_start = self.clock - s0,
                        "readings later than ever"
                    );
                    self.max_lateness_s = late;
                }
            }
        }
        Ok(p.first)
    }

    fn stop(&mut self) -> Result<(), ScannerError> {
        self.pending.clear();
        self.streaming = false;
        if self.link.is_none() {
            return Ok(());
        }
        self.call(pb::host_message::Body::Stop(pb::StopStream {}))
    }

    fn sample_clock(&self) -> u64 {
        self.clock
    }

    /// Idle time is told to the server; while no job runs, a lost link is not a
    /// fault of anything: it is tried again at most once a second (the server keeps
    /// its own hardware safe meanwhile, and the next job connects or fails).
    fn idle(&mut self, samples: u64) -> Result<(), ScannerError> {
        if self.link.is_none() {
            if self
                .last_attempt
                .is_some_and(|t| t.elapsed() < Duration::from_secs(1))
            {
                return Ok(());
            }
            self.last_attempt = Some(Instant::now());
        }
        let told = self
            .ensure_link()
            .and_then(|()| self.call(pb::host_message::Body::Idle(pb::Idle { samples })));
        match told {
            Err(ScannerError::LinkLost(why)) => {
                if !self.unreachable {
                    tracing::warn!(%why, "the DAQ server cannot be reached while idle; the next job connects again");
                    self.unreachable = true;
                }
                Ok(())
            }
            other => {
                if other.is_ok() && self.unreachable {
                    tracing::info!("the DAQ server answers again");
                    self.unreachable = false;
                }
                other
            }
        }
    }

    fn close(&mut self) -> Result<(), ScannerError> {
        self.link = None;
        Ok(())
    }

    fn max_lateness_s(&self) -> f64 {
        self.max_lateness_s
    }

    fn virtual_clock(&self) -> bool {
        self.virtual_clock
    }

    fn held_drive_v(&self) -> Option<f64> {
        Some(self.drive_v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each bad `[remote]` is refused naming its key: TLS files with a plain address,
    /// a certificate without its key, a scheme that is neither.
    #[test]
    fn remote_settings_name_their_bad_key() {
        let https = RemoteSettings {
            address: "https://daq.lab:50061".into(),
            ..RemoteSettings::default()
        };
        assert_eq!(https.validate(), Ok(()));
        let cases = [
            (
                RemoteSettings {
                    tls_ca: "ca.pem".into(),
                    ..RemoteSettings::default()
                },
                "remote.tls_ca",
            ),
            (
                RemoteSettings {
                    tls_domain: "daq.lab".into(),
                    ..RemoteSettings::default()
                },
                "remote.tls_domain",
            ),
            (
                RemoteSettings {
                    tls_cert: "host.pem".into(),
                    ..https.clone()
                },
                "remote.tls_cert",
            ),
            (
                RemoteSettings {
                    tls_key: "host.key".into(),
                    ..https.clone()
                },
                "remote.tls_cert",
            ),
            (
                RemoteSettings {
                    address: "ftp://daq.lab:50061".into(),
                    ..RemoteSettings::default()
                },
                "remote.address",
            ),
        ];
        for (settings, key) in cases {
            assert_eq!(
                settings.validate().map_err(|(k, _)| k),
                Err(key),
                "{settings:?}"
            );
        }
        // A file that is not there is named by its key when the link is built.
        let missing = RemoteSettings {
            tls_ca: "/nonexistent/ca.pem".into(),
            ..https
        };
        assert_eq!(
            missing.client_tls().err().map(|(k, _)| k),
            Some("remote.tls_ca")
        );
    }
}
