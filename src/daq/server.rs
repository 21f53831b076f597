//! A DAQ server: the simulated scanner behind the DAQ protocol, as a DAQ box beside
//! real hardware would serve it (`postfit-sim daq-server`). It offers tracking (the
//! loop runs here, as an FPGA's would: [`TrackingScanner`]), clocks blocks out at the
//! sample rate on the real-time clock (a block that arrives after its first sample
//! was due is an underrun), and keeps the hardware safe by itself: when the host is
//! silent past the watchdog, or the session ends, it ramps the drive to rest at its
//! safe slew rate. One session at a time; the hardware's state outlives sessions, so
//! the daemon and the server each survive the other's restart.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use postfit_proto::daq as pb;
use postfit_proto::daq::daq_service_server::{DaqService, DaqServiceServer};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use super::LinkModel;
use crate::clock::ClockKind;
use crate::device::{
    DriveSample, Reading, Scanner, ScannerError, SimulatedScanner, StreamMode, TrackingScanner,
};
use postfit_core::physics::ScannerParams;

/// How late a block may arrive after its first sample was due before it counts as an
/// underrun: the server's own scheduling on a non-real-time OS, not the link's.
pub const UNDERRUN_GRACE: Duration = Duration::from_micros(500);

/// The most watchdog a host may ask for.
pub const MOST_WATCHDOG: Duration = Duration::from_secs(10);

/// What the server is.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// The simulated scanner's parameters.
    pub params: ScannerParams,
    /// Its seed.
    pub seed: u64,
    /// Real-time (blocks clocked out at the sample rate) or virtual (as fast as the
    /// CPU allows).
    pub clock: ClockKind,
    /// The link's delay, each way.
    pub link: LinkModel,
    /// The watchdog when the host asks for none, and the most it may ask for.
    pub watchdog: Duration,
    /// The rest drive the watchdog ramps to, V.
    pub rest_v: f64,
    /// The safe slew rate of that ramp, V/s.
    pub safe_slew_v_per_s: f64,
    /// Blocks it asks to have queued ahead.
    pub queue_blocks: usize,
    /// Its least block, samples.
    pub min_block_samples: usize,
    /// TLS, when the link leaves the machine: its identity, and the CA whose
    /// certificates it asks of hosts (mutual TLS), if any.
    pub tls: Option<ServerTls>,
}

/// The DAQ server's TLS, in PEM.
#[derive(Clone)]
pub struct ServerTls {
    /// Its certificate chain.
    pub cert: Vec<u8>,
    /// Its private key.
    pub key: Vec<u8>,
    /// The CA that signs the hosts' certificates: a host without one is refused.
    pub client_ca: Option<Vec<u8>>,
}

impl std::fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The key stays out of logs.
        f.debug_struct("ServerTls")
            .field("mutual", &self.client_ca.is_some())
            .finish_non_exhaustive()
    }
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            params: ScannerParams::default(),
            seed: 1,
            clock: ClockKind::Realtime,
            link: LinkModel::NONE,
            watchdog: Duration::from_millis(200),
            rest_v: 0.0,
            safe_slew_v_per_s: 300.0,
            queue_blocks: 4,
            min_block_samples: 1,
            tls: None,
        }
    }
}

/// The hardware, as it is between sessions.
struct Hardware {
    /// The scanner with its loop.
    scanner: TrackingScanner,
    /// The drive held, V.
    drive_v: f64,
}

/// The DAQ service.
#[derive(Clone)]
pub struct DaqServer {
    hardware: Arc<Mutex<Hardware>>,
    config: Arc<ServerConfig>,
    /// Whether a session runs (the one slot).
    busy: Arc<watch::Sender<bool>>,
    /// Ends the session running (a test's "cut the link").
    cut: Arc<Mutex<CancellationToken>>,
}

impl DaqServer {
    /// A server of the simulated scanner `config` describes, at rest.
    ///
    /// # Errors
    /// Invalid simulator parameters.
    pub fn new(config: ServerConfig) -> anyhow::Result<Self> {
        let mut sim = SimulatedScanner::new(&config.params, config.seed)?;
        if let Some(control) = sim.simulator() {
            control.set_clock(ClockKind::Virtual, 1);
        }
        let scanner =
            TrackingScanner::new(Box::new(sim), config.queue_blocks, config.min_block_samples)?;
        scanner.info().validate()?;
        Ok(Self {
            hardware: Arc::new(Mutex::new(Hardware {
                scanner,
                drive_v: 0.0,
            })),
            config: Arc::new(config),
            busy: Arc::new(watch::Sender::new(false)),
            cut: Arc::new(Mutex::new(CancellationToken::new())),
        })
    }

    /// The drive the hardware holds now, V (waits for a session's end).
    pub fn drive_v(&self) -> f64 {
        self.hardware
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .drive_v
    }

    /// Whether a session runs.
    pub fn in_session(&self) -> bool {
        *self.busy.borrow()
    }

    /// Waits until no session runs (the hardware then rests where its session left
    /// it).
    pub async fn session_ended(&self) {
        let mut slot = self.busy.subscribe();
        // The sender lives as long as `self`: the wait ends only when the slot frees.
        let _ = slot.wait_for(|busy| !*busy).await;
    }

    /// Ends the session running from the server's side, as a server that dies does:
    /// the hardware's thread sees the session end and ramps to rest at once, and the
    /// host's next call finds the session closed. (A host gone silent, the
    /// watchdog's case, is `the_server_ramps_to_rest_by_itself_when_the_host_goes_silent`.)
    pub fn cut_link(&self) {
        self.cut.lock().unwrap_or_else(|e| e.into_inner()).cancel();
    }

    /// Serves on `listener` until `shutdown`.
    ///
    /// # Errors
    /// The transport failed.
    pub async fn serve(
        self,
        listener: tokio::net::TcpListener,
        shutdown: CancellationToken,
    ) -> anyhow::Result<()> {
        use crate::api::reflection;
        // Health's descriptors are in the index, but the DAQ server does not serve it.
        let descriptors =
            reflection::descriptors(pb::FILE_DESCRIPTOR_SET, &["grpc.health.v1.Health"])?;
        let reflection = reflection::v1::ServerReflectionServer::new(reflection::v1::Reflection(
            descriptors.clone(),
        ));
        let reflection_alpha = reflection::v1alpha::ServerReflectionServer::new(
            reflection::v1alpha::Reflection(descriptors),
        );
        // Nagle's algorithm would hold a small answer for the peer's delayed ACK
        // (40 ms): every connection sends at once.
        let incoming = tokio_stream::StreamExt::map(
            tokio_stream::wrappers::TcpListenerStream::new(listener),
            |conn| {
                conn.inspect(|c| {
                    let _ = c.set_nodelay(true);
                })
            },
        );
        let mut builder = tonic::transport::Server::builder();
        if let Some(tls) = &self.config.tls {
            let mut config = tonic::transport::ServerTlsConfig::new()
                .identity(tonic::transport::Identity::from_pem(&tls.cert, &tls.key));
            if let Some(ca) = &tls.client_ca {
                config = config.client_ca_root(tonic::transport::Certificate::from_pem(ca));
            }
            builder = builder.tls_config(config)?;
        }
        builder
            .add_service(DaqServiceServer::new(self).max_decoding_message_size(64 << 20))
            .add_service(reflection)
            .add_service(reflection_alpha)
            .serve_with_incoming_shutdown(incoming, shutdown.cancelled_owned())
            .await?;
        Ok(())
    }

    /// Binds `addr` and serves until `shutdown`; the address bound.
    ///
    /// # Errors
    /// The address cannot be bound.
    pub async fn bind(
        self,
        addr: SocketAddr,
        shutdown: CancellationToken,
    ) -> anyhow::Result<(SocketAddr, tokio::task::JoinHandle<anyhow::Result<()>>)> {
        let listener = tokio::net::TcpListener::bind(addr).await?;
        let local = listener.local_addr()?;
        Ok((local, tokio::spawn(self.serve(listener, shutdown))))
    }
}

#[tonic::async_trait]
impl DaqService for DaqServer {
    type SessionStream = UnboundedReceiverStream<Result<pb::DaqMessage, Status>>;

    async fn session(
        &self,
        request: Request<Streaming<pb::HostMessage>>,
    ) -> Result<Response<Self::SessionStream>, Status> {
        // A host that reconnects (after a cut link, a restart) may find its old
        // session still ending: its watchdog and ramp to rest come first.
        let patience = 2 * self.config.watchdog + Duration::from_millis(500);
        let deadline = Instant::now() + patience;
        let mut slot = self.busy.subscribe();
        while !self
            .busy
            .send_if_modified(|busy| !std::mem::replace(busy, true))
        {
            let freed = tokio::time::timeout_at(deadline, slot.wait_for(|busy| !*busy)).await;
            if !matches!(freed, Ok(Ok(_))) {
                return Err(Status::resource_exhausted(
                    "a session runs: the DAQ server serves one host at a time",
                ));
            }
        }
        let cut = CancellationToken::new();
        *self.cut.lock().unwrap_or_else(|e| e.into_inner()) = cut.clone();
        let mut inbound = request.into_inner();
        let link = self.config.link;
        // In: the host's messages, delayed by the link, to the hardware's thread.
        let (in_tx, in_rx) = mpsc::unbounded_channel::<(Instant, pb::HostMessage)>();
        let (hw_tx, hw_rx) = std::sync::mpsc::channel::<(Instant, pb::HostMessage)>();
        let cut_in = cut.clone();
        tokio::spawn(async move {
            loop {
                tokio::select! {
                    () = cut_in.cancelled() => break,
                    m = inbound.message() => match m {
                        Ok(Some(m)) => {
                            if in_tx.send((Instant::now(), m)).is_err() {
                                break;
                            }
                        }
                        _ => break,
                    },
                }
            }
        });
        tokio::spawn(link.carry(in_rx, move |m| hw_tx.send((Instant::now(), m)).is_ok()));
        // Out: the hardware's answers, delayed by the link, to the host.
        let (out_tx, out_rx) = mpsc::unbounded_channel::<(Instant, pb::DaqMessage)>();
        let (client_tx, client_rx) = mpsc::unbounded_channel();
        let cut_out = cut.clone();
        tokio::spawn(link.carry(out_rx, move |m| {
            !cut_out.is_cancelled() && client_tx.send(Ok(m)).is_ok()
        }));
        let (hardware, config, busy) = (
            self.hardware.clone(),
            self.config.clone(),
            self.busy.clone(),
        );
        /// Frees the server for the next session however the session ends (a panic
        /// included, after which the hardware is ramped to rest), or if its thread
        /// cannot start.
        struct Free(Arc<watch::Sender<bool>>);
        impl Drop for Free {
            fn drop(&mut self) {
                self.0.send_replace(false);
            }
        }
        let free = Free(busy);
        std::thread::Builder::new()
            .name("daq-hardware".into())
            .spawn(move || {
                let _free = free;
                let mut hw = hardware.lock().unwrap_or_else(|e| e.into_inner());
                let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    Session::new(&mut hw, &config, out_tx).run(&hw_rx);
                }));
                if run.is_err() {
                    tracing::error!("the session panicked: ramping the drive to rest");
                    let (tx, _) = mpsc::unbounded_channel();
                    let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        Session::new(&mut hw, &config, tx).ramp_to_rest("the session panicked");
                    }));
                }
            })
            .map_err(|e| Status::internal(format!("cannot start the session: {e}")))?;
        Ok(Response::new(UnboundedReceiverStream::new(client_rx)))
    }
}

/// The real-time clock of a stream: where its first block arrived.
struct StreamClock {
    /// Wall time of the first block's start.
    origin: std::time::Instant,
    /// Its first sample.
    origin_sample: u64,
}

/// One session on the hardware's own thread.
struct Session<'a> {
    hw: &'a mut Hardware,
    config: &'a ServerConfig,
    out: mpsc::UnboundedSender<(Instant, pb::DaqMessage)>,
    /// The watchdog in force.
    watchdog: Duration,
    /// The stream running: its mode, and the index its next block must start at.
    stream: Option<(StreamMode, u64)>,
    /// Its real-time clock, once its first block came.
    clock: Option<StreamClock>,
    /// Reading buffer.
    readings: Vec<Reading>,
    /// Whether the sensor is on.
    sensor_on: bool,
}

impl<'a> Session<'a> {
    fn new(
        hw: &'a mut Hardware,
        config: &'a ServerConfig,
        out: mpsc::UnboundedSender<(Instant, pb::DaqMessage)>,
    ) -> Self {
        Self {
            hw,
            config,
            out,
            watchdog: config.watchdog,
            stream: None,
            clock: None,
            readings: Vec::new(),
            sensor_on: false,
        }
    }

    fn send(&self, seq: u64, body: pb::daq_message::Body) {
        let _ = self.out.send((
            Instant::now(),
            pb::DaqMessage {
                seq,
                body: Some(body),
            },
        ));
    }

    fn done(&self, seq: u64) {
        self.send(
            seq,
            pb::daq_message::Body::Done(pb::Done {
                sample_clock: self.hw.scanner.sample_clock(),
            }),
        );
    }

    fn fail(&self, seq: u64, e: &ScannerError) {
        self.send(
            seq,
            pb::daq_message::Body::Failure(super::failure_to_proto(e)),
        );
    }

    /// Serves the host until it goes silent or leaves; then ramps to rest.
    fn run(mut self, rx: &std::sync::mpsc::Receiver<(Instant, pb::HostMessage)>) {
        use std::sync::mpsc::RecvTimeoutError;
        // Hello first.
        match rx.recv_timeout(self.config.watchdog.max(Duration::from_secs(5))) {
            Ok((_, m)) => match m.body {
                Some(pb::host_message::Body::Hello(hello)) => {
                    if hello.watchdog_ms > 0 {
                        self.watchdog = Duration::from_millis(u64::from(hello.watchdog_ms))
                            .min(self.config.watchdog)
                            .min(MOST_WATCHDOG);
                    }
                    tracing::info!(client = %hello.client, watchdog_ms = self.watchdog.as_millis() as u64, "a host connected");
                    self.send(
                        m.seq,
                        pb::daq_message::Body::Welcome(pb::Welcome {
                            info: Some(super::info_to_proto(&self.hw.scanner.info())),
                            sample_clock: self.hw.scanner.sample_clock(),
                            drive_v: self.hw.drive_v,
                            server: format!("postfit-sim daq-server {}", env!("CARGO_PKG_VERSION")),
                            watchdog_ms: self.watchdog.as_millis() as u32,
                            virtual_clock: self.config.clock == ClockKind::Virtual,
                        }),
                    );
                }
                _ => {
                    self.fail(
                        m.seq,
                        &ScannerError::Refused("a session starts with Hello".into()),
                    );
                    return;
                }
            },
            Err(_) => return,
        }
        // The watchdog counts from the last message heard, not the last one
        // handled: blocks queued ahead are clocked out after they came.
        let mut heard = std::time::Instant::now();
        let why = loop {
            let now = std::time::Instant::now();
            // A stream with no block for a watchdog past its last sample: the host's
            // link lives (heartbeats come) but nothing feeds the output (its device
            // thread hangs). The output has run dry; the hardware is made safe.
            if let Some(end) = self.starved_at()
                && now >= end
            {
                let e = ScannerError::Underrun(format!(
                    "no block came for {} ms after the stream's last sample: the output ran dry, and the drive was ramped to rest",
                    self.watchdog.as_millis()
                ));
                tracing::warn!(%e, "a stream starved");
                self.fail(0, &e);
                self.ramp_to_rest("the stream starved");
                continue;
            }
            let mut left = (heard + self.watchdog).saturating_duration_since(now);
            if let Some(end) = self.starved_at() {
                left = left.min(end.saturating_duration_since(now));
            }
            match rx.recv_timeout(left) {
                Ok((arrived, m)) => {
                    heard = heard.max(arrived.into_std());
                    self.handle(arrived, m);
                }
                Err(RecvTimeoutError::Timeout) => {
                    break format!(
                        "the host was silent for {} ms (the watchdog)",
                        self.watchdog.as_millis()
                    );
                }
                Err(RecvTimeoutError::Disconnected) => break "the session ended".to_owned(),
            }
        };
        self.ramp_to_rest(&why);
    }

    fn handle(&mut self, arrived: Instant, m: pb::HostMessage) {
        use pb::host_message::Body;
        let seq = m.seq;
        let result = match m.body {
            Some(Body::Heartbeat(_)) => return,
            Some(Body::SetSensor(s)) => self.hw.scanner.set_sensor(s.on).map(|()| {
                self.sensor_on = s.on;
            }),
            Some(Body::Start(s)) => {
                let mode = s.track.as_ref().map_or(StreamMode::OpenLoop, |l| {
                    StreamMode::Track(super::loop_from_proto(l))
                });
                self.stop_stream();
                self.hw.scanner.start(mode).map(|()| {
                    self.stream = Some((mode, self.hw.scanner.sample_clock()));
                    self.clock = None;
                })
            }
            Some(Body::Block(b)) => {
                self.block(seq, arrived, &b);
                return;
            }
            Some(Body::Stop(_)) => {
                self.stop_stream();
                Ok(())
            }
            Some(Body::Idle(i)) => {
                if self.stream.is_some() {
                    Err(ScannerError::Refused("idle while a stream runs".into()))
                } else {
                    self.hw.scanner.idle(i.samples)
                }
            }
            Some(Body::Hello(_)) | None => Err(ScannerError::Refused(
                "a message the session does not take here".into(),
            )),
        };
        match result {
            Ok(()) => self.done(seq),
            Err(e) => self.fail(seq, &e),
        }
    }

    /// When a real-time stream that has started clocking out starves: a watchdog
    /// after its last queued sample is due.
    fn starved_at(&self) -> Option<std::time::Instant> {
        if self.config.clock != ClockKind::Realtime {
            return None;
        }
        let ((_, next), c) = (self.stream?, self.clock.as_ref()?);
        let rate = self.hw.scanner.info().sample_rate_hz;
        Some(
            c.origin
                + Duration::from_secs_f64((next - c.origin_sample) as f64 / rate)
                + self.watchdog,
        )
    }

    fn stop_stream(&mut self) {
        if self.stream.take().is_some() {
            let _ = self.hw.scanner.stop();
        }
        self.clock = None;
    }

    /// One block clocked out, its readings sent back.
    fn block(&mut self, seq: u64, arrived: Instant, b: &pb::Block) {
        let Some((_, next)) = self.stream else {
            return self.fail(seq, &ScannerError::Refused("a block with no stream".into()));
        };
        let n = b.drive_v.len();
        if b.reference_um.len() != n || b.y_um.len() != n || n == 0 {
            return self.fail(
                seq,
                &ScannerError::Refused(format!(
                    "a block of {n} drives, {} references and {} ys",
                    b.reference_um.len(),
                    b.y_um.len()
                )),
            );
        }
        if b.first_sample != next {
            return self.fail(
                seq,
                &ScannerError::Refused(format!(
                    "a block starting at sample {}, the stream is at sample {next}",
                    b.first_sample
                )),
            );
        }
        let rate = self.hw.scanner.info().sample_rate_hz;
        let realtime = self.config.clock == ClockKind::Realtime;
        if realtime {
            let arrived = arrived.into_std();
            match &self.clock {
                None => {
                    self.clock = Some(StreamClock {
                        origin: arrived,
                        origin_sample: b.first_sample,
                    });
                }
                Some(c) => {
                    let due = c.origin
                        + Duration::from_secs_f64((b.first_sample - c.origin_sample) as f64 / rate);
                    if arrived > due + UNDERRUN_GRACE {
                        let late = arrived - due;
                        let e = ScannerError::Underrun(format!(
                            "the output FIFO ran dry at sample {}: its block came {:.1} ms after it was due",
                            b.first_sample,
                            late.as_secs_f64() * 1e3
                        ));
                        tracing::warn!(%e, "underrun");
                        self.stop_stream();
                        return self.fail(seq, &e);
                    }
                }
            }
        }
        let samples: Vec<DriveSample> = (0..n)
            .map(|i| DriveSample {
                drive_v: b.drive_v[i],
                reference_um: b.reference_um[i],
                y_um: b.y_um[i],
            })
            .collect();
        let result = self
            .hw
            .scanner
            .submit(&samples)
            .and_then(|()| self.hw.scanner.collect(&mut self.readings));
        if let Err(e) = result {
            self.stop_stream();
            return self.fail(seq, &e);
        }
        if let Some(last) = self.readings.last() {
            self.hw.drive_v = last.drive_v;
        }
        self.stream = self.stream.map(|(mode, _)| (mode, next + n as u64));
        if realtime && let Some(c) = &self.clock {
            // The readings are in when the block has been clocked out.
            let end = c.origin
                + Duration::from_secs_f64((next + n as u64 - c.origin_sample) as f64 / rate);
            let now = std::time::Instant::now();
            if end > now {
                std::thread::sleep(end - now);
            }
        }
        tracing::trace!(
            first = b.first_sample,
            n,
            since_arrival_ms = arrived.elapsed().as_secs_f64() * 1e3,
            "block clocked out"
        );
        let r = &self.readings;
        let truth: Vec<f64> = r.iter().filter_map(|r| r.true_x_um).collect();
        self.send(
            seq,
            pb::daq_message::Body::Readings(pb::Readings {
                first_sample: b.first_sample,
                sensor_um: if self.sensor_on {
                    r.iter().map(|r| r.sensor_um.unwrap_or(f64::NAN)).collect()
                } else {
                    Vec::new()
                },
                height_um: r.iter().map(|r| r.height_um).collect(),
                drive_v: r.iter().map(|r| r.drive_v).collect(),
                slew_limited: r
                    .iter()
                    .enumerate()
                    .filter(|(_, r)| r.slew_limited)
                    .map(|(i, _)| i as u32)
                    .collect(),
                true_x_um: if truth.len() == r.len() {
                    truth
                } else {
                    Vec::new()
                },
            }),
        );
    }

    /// Stops what runs and ramps the drive to rest at the safe slew rate, paced on
    /// the real-time clock.
    fn ramp_to_rest(&mut self, why: &str) {
        self.stop_stream();
        let info = self.hw.scanner.info();
        let from = self.hw.drive_v;
        let to = self.config.rest_v;
        let step = self.config.safe_slew_v_per_s / info.sample_rate_hz;
        let n = ((to - from).abs() / step).ceil() as usize;
        let started = std::time::Instant::now();
        if n > 0 {
            let least = info.min_block_samples.max(1);
            let chunk = ((info.sample_rate_hz / 1000.0) as usize).max(least);
            let _ = self.hw.scanner.start(StreamMode::OpenLoop);
            let mut k = 0;
            while k < n {
                let m = chunk.min(n - k).max(least);
                let block: Vec<DriveSample> = (0..m)
                    .map(|i| {
                        let f = ((k + i + 1) as f64 / n as f64).min(1.0);
                        DriveSample {
                            drive_v: from + (to - from) * f,
                            reference_um: f64::NAN,
                            y_um: 0.0,
                        }
                    })
                    .collect();
                if self
                    .hw
                    .scanner
                    .submit(&block)
                    .and_then(|()| self.hw.scanner.collect(&mut self.readings))
                    .is_err()
                {
                    break;
                }
                k += m;
                self.hw.drive_v = block.last().map_or(to, |d| d.drive_v);
                if self.config.clock == ClockKind::Realtime {
                    let due = started + Duration::from_secs_f64(k as f64 / info.sample_rate_hz);
                    let now = std::time::Instant::now();
                    if due > now {
                        std::thread::sleep(due - now);
                    }
                }
            }
            let _ = self.hw.scanner.stop();
        }
        let _ = self.hw.scanner.set_sensor(false);
        let ramp_ms = started.elapsed().as_secs_f64() * 1e3;
        if n > 0 {
            tracing::warn!(
                why,
                from_v = from,
                rest_v = self.hw.drive_v,
                ramp_ms,
                "the drive was ramped to rest"
            );
        } else {
            tracing::info!(why, rest_v = self.hw.drive_v, "the drive is at rest");
        }
    }
}
