//! What one client connection may hold: the server's bounds per connection and in
//! total, beside HTTP/2's own (`server.max_streams_per_connection`, advertised as
//! `SETTINGS_MAX_CONCURRENT_STREAMS`, and the keepalive pings that close a peer that
//! stops answering).
//!
//! - **Idle connections close.** A connection with no request in flight for
//!   `server.idle_timeout_s` is closed ([`Tracked`]), whatever it sends meanwhile: one
//!   that has not begun its first request that long after it was accepted, or its
//!   next that long after its last answer, even while it trickles the request's
//!   headers a byte at a time (a slowloris, on the first request or on any later one
//!   of a keep-alive connection). A client that keeps a stream open is never cut (its
//!   request is in flight); an idle gRPC client reconnects when it next calls.
//! - **Connections are counted.** At most `server.max_connections_per_peer` from one
//!   IP address and `server.max_connections` in all: one more is closed as it is
//!   accepted, and the refusals are logged, at most every 10 s with their count, so a
//!   single client cannot take every file descriptor and lock the others out.
//! - **Large answers are budgeted.** An answer of many bytes reserves what it holds
//!   from its connection's budget and the server's ([`ConnectionHandle::reserve`])
//!   until it has been sent or dropped: GetFrame with pixels and GetFrameTruth their
//!   size; a replay of a stored frame and a download, which stream from the files, a
//!   few lines or a chunk and [`SEND_BUFFER_BYTES`]. Past either budget the call
//!   answers RESOURCE_EXHAUSTED (a download 503), so a client that asks for frames and
//!   never reads them cannot make the daemon hold them all.
//! - **The metrics port is guarded alike.** [`serve_http`] serves a plain HTTP app
//!   (the metrics) with the same idle timeout, caps (over its own connections) and
//!   Host and Origin check.
//! - **Every stream counts.** Health `Watch` and reflection streams take a slot of
//!   `server.max_streams` like the scanner's own streams ([`StreamSlots`]).

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use bytes::Bytes;
use http::{Request, Response};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::time::{Instant, Sleep};
use tonic::Status;
use tonic::transport::server::{Connected, TcpConnectInfo};

use super::origin::OriginPolicy;

/// How connections are bounded.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// A connection with nothing in flight for this long is closed.
    pub idle_timeout: Duration,
    /// Most connections open at once from one IP address.
    pub max_connections_per_peer: usize,
    /// Most connections open at once in all.
    pub max_connections: usize,
    /// Bytes of large answers one connection may have in flight.
    pub max_response_bytes_per_connection: u64,
    /// Bytes of large answers all connections together may have in flight.
    pub max_response_bytes: u64,
}

/// The server's stream slots (`server.max_streams`), shared by the scanner's streams
/// and health's and reflection's.
#[derive(Debug, Clone)]
pub struct StreamSlots {
    open: Arc<AtomicUsize>,
    max: usize,
}

/// A held stream slot; freed when dropped.
#[derive(Debug)]
pub struct StreamSlot(Arc<AtomicUsize>);

impl Drop for StreamSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl StreamSlots {
    /// `max` slots.
    pub fn new(max: usize) -> Self {
        Self {
            open: Arc::new(AtomicUsize::new(0)),
            max,
        }
    }

    /// Streams open now.
    pub fn open(&self) -> usize {
        self.open.load(Ordering::Acquire)
    }

    /// Takes a slot.
    ///
    /// # Errors
    /// RESOURCE_EXHAUSTED when all are taken.
    pub fn take(&self) -> Result<StreamSlot, Status> {
        let max = self.max;
        match self
            .open
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < max).then_some(n + 1)
            }) {
            Ok(_) => Ok(StreamSlot(self.open.clone())),
            Err(_) => Err(Status::resource_exhausted(format!(
                "{max} streams are open, the most this daemon serves (server.max_streams); close one or try later"
            ))),
        }
    }
}

/// One client connection's state.
#[derive(Debug)]
struct Conn {
    /// Requests whose answer has not been sent (or dropped) yet.
    in_flight: AtomicUsize,
    /// Whether a request has ever begun on it.
    served: std::sync::atomic::AtomicBool,
    /// When it was accepted, ms from the epoch.
    accepted_ms: u64,
    /// When its last answer ended, ms from the epoch.
    active_ms: AtomicU64,
    /// Bytes of large answers reserved.
    reserved: AtomicU64,
}

/// Every open connection, by peer address.
#[derive(Debug)]
pub struct Connections {
    limits: ConnectionLimits,
    /// The origin of the connections' times.
    epoch: Instant,
    open: Mutex<HashMap<SocketAddr, Arc<Conn>>>,
    /// Bytes of large answers reserved over all connections.
    reserved: AtomicU64,
    /// Stream slots for the health and reflection streams.
    slots: StreamSlots,
    /// Connections refused since the last log line about them, and when that was (ms).
    refused: Mutex<(u64, Option<u64>)>,
}

/// Least time between two log lines about refused connections, ms.
const REFUSED_LOG_EVERY_MS: u64 = 10_000;

/// What HTTP holds of one streamed answer that its client does not read, at most:
/// hyper's send buffer for an HTTP/2 stream and its write queue for an HTTP/1
/// connection (about 400 KiB each, by hyper's defaults), with room to spare. A
/// streamed answer (a replay, a download) reserves it besides what it holds itself.
pub const SEND_BUFFER_BYTES: u64 = 1 << 20;

impl Connections {
    /// An empty registry.
    pub fn new(limits: ConnectionLimits, slots: StreamSlots) -> Arc<Self> {
        Arc::new(Self {
            limits,
            epoch: Instant::now(),
            open: Mutex::new(HashMap::new()),
            reserved: AtomicU64::new(0),
            slots,
            refused: Mutex::new((0, None)),
        })
    }

    /// Tracks an accepted connection ([`Connections::track`]), or closes it (drops
    /// it) when its peer already holds `max_connections_per_peer` or the daemon
    /// `max_connections`; refusals are logged at most every 10 s, with their count.
    pub fn admit<T: Connected<ConnectInfo = TcpConnectInfo>>(
        self: &Arc<Self>,
        io: T,
    ) -> Option<Tracked<T>> {
        let peer = io.connect_info().remote_addr;
        let why = {
            let open = self.open.lock().unwrap_or_else(|e| e.into_inner());
            if open.len() >= self.limits.max_connections {
                Some(format!(
                    "{} connections are open, the most this daemon takes (server.max_connections)",
                    open.len()
                ))
            } else if let Some(peer) = peer {
                let from_peer = open.keys().filter(|a| a.ip() == peer.ip()).count();
                (from_peer >= self.limits.max_connections_per_peer).then(|| {
                    format!(
                        "{} holds {from_peer} connections, the most one address may (server.max_connections_per_peer)",
                        peer.ip()
                    )
                })
            } else {
                None
            }
        };
        let Some(why) = why else {
            return Some(self.track(io));
        };
        let now = self.now_ms();
        let mut refused = self.refused.lock().unwrap_or_else(|e| e.into_inner());
        refused.0 += 1;
        if refused
            .1
            .is_none_or(|last| now.saturating_sub(last) >= REFUSED_LOG_EVERY_MS)
        {
            tracing::warn!(
                refused = refused.0,
                peer = ?peer,
                "connections refused: {why}"
            );
            *refused = (0, Some(now));
        }
        None
    }

    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    /// Connections open now.
    pub fn open(&self) -> usize {
        self.open.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// Bytes of large answers in flight now, over all connections.
    pub fn reserved_bytes(&self) -> u64 {
        self.reserved.load(Ordering::Acquire)
    }

    /// Wraps an accepted connection so that it is tracked and closed when idle.
    pub fn track<T: Connected<ConnectInfo = TcpConnectInfo>>(
        self: &Arc<Self>,
        io: T,
    ) -> Tracked<T> {
        let now = self.now_ms();
        let conn = Arc::new(Conn {
            in_flight: AtomicUsize::new(0),
            served: std::sync::atomic::AtomicBool::new(false),
            accepted_ms: now,
            active_ms: AtomicU64::new(now),
            reserved: AtomicU64::new(0),
        });
        let peer = io.connect_info().remote_addr;
        if let Some(peer) = peer {
            self.open
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .insert(peer, conn.clone());
        }
        Tracked {
            inner: io,
            conn,
            peer,
            registry: self.clone(),
            idle: Box::pin(tokio::time::sleep(self.limits.idle_timeout)),
        }
    }

    fn conn(&self, peer: SocketAddr) -> Option<Arc<Conn>> {
        self.open
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&peer)
            .cloned()
    }
}

/// An accepted connection, tracked by [`Connections`]: closed (its reads fail with
/// `TimedOut`) once it has had nothing in flight for the idle timeout.
#[derive(Debug)]
pub struct Tracked<T> {
    inner: T,
    conn: Arc<Conn>,
    peer: Option<SocketAddr>,
    registry: Arc<Connections>,
    idle: Pin<Box<Sleep>>,
}

impl<T> Drop for Tracked<T> {
    fn drop(&mut self) {
        if let Some(peer) = self.peer {
            let mut open = self.registry.open.lock().unwrap_or_else(|e| e.into_inner());
            if open.get(&peer).is_some_and(|c| Arc::ptr_eq(c, &self.conn)) {
                open.remove(&peer);
            }
        }
    }
}

impl<T> Tracked<T> {
    /// Whether the idle timeout has passed; re-arms the timer otherwise.
    fn idle_expired(&mut self, cx: &mut Context<'_>) -> bool {
        let timeout = self.registry.limits.idle_timeout;
        while self.idle.as_mut().poll(cx).is_ready() {
            let now = Instant::now();
            if self.conn.in_flight.load(Ordering::Acquire) > 0 {
                self.idle.as_mut().reset(now + timeout);
                continue;
            }
            // From its accept, or its last answer's end, it has the timeout to begin
            // a request, whatever it sends meanwhile (headers trickled a line at a
            // time would otherwise hold it).
            let active_ms = if self.conn.served.load(Ordering::Acquire) {
                self.conn.active_ms.load(Ordering::Acquire)
            } else {
                self.conn.accepted_ms
            };
            let active = self.registry.epoch + Duration::from_millis(active_ms);
            let deadline = active + timeout;
            if deadline <= now {
                return true;
            }
            self.idle.as_mut().reset(deadline);
        }
        false
    }
}

impl<T: AsyncRead + Unpin> AsyncRead for Tracked<T> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        // What it sends does not keep it open: only a request in flight does, and
        // the end of its last answer starts the timeout again.
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Pending => {
                if self.idle_expired(cx) {
                    if let Some(peer) = self.peer {
                        tracing::debug!(%peer, "closing an idle connection");
                    }
                    Poll::Ready(Err(std::io::Error::new(
                        std::io::ErrorKind::TimedOut,
                        "idle connection closed (server.idle_timeout_s)",
                    )))
                } else {
                    Poll::Pending
                }
            }
            ready => ready,
        }
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Tracked<T> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

impl<T: Connected<ConnectInfo = TcpConnectInfo>> Connected for Tracked<T> {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.inner.connect_info()
    }
}

/// A request's connection, in the request's extensions for the handlers.
#[derive(Debug, Clone)]
pub struct ConnectionHandle {
    conn: Arc<Conn>,
    registry: Arc<Connections>,
}

/// Bytes of a large answer, reserved until it is dropped (with the answer's body).
#[derive(Debug)]
pub struct Reservation {
    handle: ConnectionHandle,
    bytes: u64,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.handle
            .conn
            .reserved
            .fetch_sub(self.bytes, Ordering::AcqRel);
        self.handle
            .registry
            .reserved
            .fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

impl ConnectionHandle {
    /// The connection of `request` (`None` outside a tracked server, e.g. in a unit
    /// test calling a handler directly).
    pub fn of<T>(request: &tonic::Request<T>) -> Option<Self> {
        request.extensions().get::<Self>().cloned()
    }

    /// Reserves `bytes` for an answer, from this connection's budget and the server's.
    ///
    /// # Errors
    /// RESOURCE_EXHAUSTED when either would be exceeded: the client should read the
    /// answers it asked for first.
    pub fn reserve(&self, bytes: u64) -> Result<Arc<Reservation>, Status> {
        let limits = self.registry.limits;
        let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
        let take = |counter: &AtomicU64, max: u64| {
            counter
                .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                    (n + bytes <= max).then_some(n + bytes)
                })
                .is_ok()
        };
        if !take(
            &self.conn.reserved,
            limits.max_response_bytes_per_connection,
        ) {
            return Err(Status::resource_exhausted(format!(
                "this connection already has {:.1} MiB of answers not yet read, and this one is {:.1} MiB (at most {:.0} MiB a connection, server.max_response_mib_per_connection): read them first",
                mib(self.conn.reserved.load(Ordering::Acquire)),
                mib(bytes),
                mib(limits.max_response_bytes_per_connection)
            )));
        }
        if !take(&self.registry.reserved, limits.max_response_bytes) {
            self.conn.reserved.fetch_sub(bytes, Ordering::AcqRel);
            return Err(Status::resource_exhausted(format!(
                "the daemon already has {:.1} MiB of answers in flight to its clients (at most {:.0} MiB, server.max_response_mib); try again shortly",
                mib(self.registry.reserved.load(Ordering::Acquire)),
                mib(limits.max_response_bytes)
            )));
        }
        Ok(Arc::new(Reservation {
            handle: self.clone(),
            bytes,
        }))
    }
}

/// Holds a request in flight on its connection until its answer's body is done.
#[derive(Debug)]
struct InFlight(ConnectionHandle);

impl Drop for InFlight {
    fn drop(&mut self) {
        let now = self.0.registry.now_ms();
        self.0.conn.active_ms.store(now, Ordering::Release);
        self.0.conn.in_flight.fetch_sub(1, Ordering::AcqRel);
    }
}

/// What an answer's body holds until it is sent or dropped.
#[derive(Debug, Default)]
struct Held {
    _in_flight: Option<InFlight>,
    reservation: Option<Arc<Reservation>>,
    _slot: Option<StreamSlot>,
}

/// A chunk of a large answer, holding its share of the budget while it is buffered.
struct ReservedChunk {
    bytes: Bytes,
    _reservation: Arc<Reservation>,
}

impl AsRef<[u8]> for ReservedChunk {
    fn as_ref(&self) -> &[u8] {
        &self.bytes
    }
}

/// A body that keeps [`Held`] until it ends or is dropped.
struct HeldBody {
    inner: tonic::body::Body,
    held: Option<Held>,
}

impl http_body::Body for HeldBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Bytes>, Status>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        match polled {
            // The body has been handed over whole: the stream's slot and the request's
            // place in flight are free. Its bytes may still wait in HTTP/2's send
            // buffer for a client that does not read: each chunk holds the reservation
            // until it is freed, so the budget counts them until then.
            Poll::Ready(None) => {
                self.held = None;
                Poll::Ready(None)
            }
            Poll::Ready(Some(Ok(frame))) => {
                let reservation = self.held.as_ref().and_then(|h| h.reservation.clone());
                Poll::Ready(Some(Ok(match reservation {
                    Some(reservation) => frame.map_data(|bytes| {
                        Bytes::from_owner(ReservedChunk {
                            bytes,
                            _reservation: reservation,
                        })
                    }),
                    None => frame,
                })))
            }
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Streams of health and reflection, which take a slot of `server.max_streams`.
fn is_foreign_stream(path: &str) -> bool {
    path == "/grpc.health.v1.Health/Watch"
        || path == "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"
        || path == "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"
}

/// The layer that ties each request to its connection, and refuses a request not
/// addressed to this daemon or from a web page not allowed ([`OriginPolicy`]).
#[derive(Debug, Clone)]
pub struct ConnectionLayer {
    registry: Arc<Connections>,
    origins: Arc<OriginPolicy>,
}

impl ConnectionLayer {
    /// Over `registry`, admitting requests by `origins`.
    pub fn new(registry: Arc<Connections>, origins: OriginPolicy) -> Self {
        Self {
            registry,
            origins: Arc::new(origins),
        }
    }
}

impl<S> tower::Layer<S> for ConnectionLayer {
    type Service = ConnectionService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        ConnectionService {
            inner,
            registry: self.registry.clone(),
            origins: self.origins.clone(),
        }
    }
}

/// The service of [`ConnectionLayer`].
#[derive(Debug, Clone)]
pub struct ConnectionService<S> {
    inner: S,
    registry: Arc<Connections>,
    origins: Arc<OriginPolicy>,
}

type ServiceFuture<E> =
    Pin<Box<dyn Future<Output = Result<Response<tonic::body::Body>, E>> + Send + 'static>>;

/// The peer of a request, plaintext or TLS.
pub(crate) fn peer<B>(request: &Request<B>) -> Option<SocketAddr> {
    let extensions = request.extensions();
    extensions
        .get::<TcpConnectInfo>()
        .and_then(TcpConnectInfo::remote_addr)
        .or_else(|| {
            extensions
                .get::<tonic::transport::server::TlsConnectInfo<TcpConnectInfo>>()
                .and_then(|tls| tls.get_ref().remote_addr())
        })
        // An axum app served by [`serve_http`] (the metrics port).
        .or_else(|| {
            extensions
                .get::<axum::extract::ConnectInfo<HttpPeer>>()
                .map(|info| info.0.0)
        })
}

/// A listener for a plain HTTP app beside the gRPC port (the metrics port) whose
/// connections are admitted, counted and closed when idle as the gRPC port's are.
#[derive(Debug)]
struct Admitting {
    listener: tokio::net::TcpListener,
    registry: Arc<Connections>,
}

impl axum::serve::Listener for Admitting {
    type Io = Tracked<tokio::net::TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        loop {
            // axum's own accept logs and retries what accepting fails with (a full
            // file table among them).
            let (tcp, addr) = axum::serve::Listener::accept(&mut self.listener).await;
            // Small answers go out at once (as on the gRPC port).
            let _ = tcp.set_nodelay(true);
            if let Some(tracked) = self.registry.admit(tcp) {
                return (tracked, addr);
            }
        }
    }

    fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }
}

/// The peer of a connection of [`Admitting`], in its requests' extensions.
#[derive(Debug, Clone, Copy)]
struct HttpPeer(SocketAddr);

impl axum::extract::connect_info::Connected<axum::serve::IncomingStream<'_, Admitting>>
    for HttpPeer
{
    fn connect_info(stream: axum::serve::IncomingStream<'_, Admitting>) -> Self {
        Self(*stream.remote_addr())
    }
}

/// Serves `app` on `listener` until `shutdown` with the gRPC port's guards: the
/// connection caps and the idle timeout of `limits` (counted apart from the gRPC
/// port's connections) and the Host and Origin check of `origins`.
///
/// # Errors
/// When serving fails.
pub async fn serve_http(
    listener: tokio::net::TcpListener,
    app: axum::Router,
    limits: ConnectionLimits,
    origins: OriginPolicy,
    shutdown: tokio_util::sync::CancellationToken,
) -> std::io::Result<()> {
    let registry = Connections::new(limits, StreamSlots::new(0));
    let app = app.layer(ConnectionLayer::new(registry.clone(), origins));
    axum::serve(
        Admitting { listener, registry },
        app.into_make_service_with_connect_info::<HttpPeer>(),
    )
    .with_graceful_shutdown(shutdown.cancelled_owned())
    .await
}

impl<S> ConnectionService<S> {
    /// Whether the request is addressed to this daemon from an allowed page; the
    /// refusal to answer if not (PERMISSION_DENIED for gRPC, 403 otherwise).
    fn admit<B>(&self, request: &Request<B>) -> Result<(), Response<tonic::body::Body>> {
        let header = |name: http::header::HeaderName| {
            request.headers().get(name).and_then(|v| v.to_str().ok())
        };
        // Each header as received: absent, or present and text or not.
        let raw =
            |name: http::header::HeaderName| request.headers().get(name).map(|v| v.to_str().ok());
        let to = super::origin::Addressed {
            host: raw(http::header::HOST),
            authority: request.uri().authority().map(http::uri::Authority::as_str),
            origin: raw(http::header::ORIGIN),
        };
        let Err(why) = self.origins.check(to) else {
            return Ok(());
        };
        tracing::warn!(path = %request.uri().path(), peer = ?peer(request), "refused: {why}");
        let grpc =
            header(http::header::CONTENT_TYPE).is_some_and(|t| t.starts_with("application/grpc"));
        Err(if grpc {
            Status::permission_denied(why).into_http()
        } else {
            let mut response = Response::new(tonic::body::Body::new(http_body_util::Full::new(
                Bytes::from(format!("{why}\n")),
            )));
            *response.status_mut() = http::StatusCode::FORBIDDEN;
            response
        })
    }
}

impl<S, B, R> tower::Service<Request<B>> for ConnectionService<S>
where
    S: tower::Service<Request<B>, Response = Response<R>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    R: http_body::Body<Data = Bytes> + Send + 'static,
    R::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    type Response = Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = ServiceFuture<S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: Request<B>) -> Self::Future {
        if let Err(why) = self.admit(&request) {
            return Box::pin(async move { Ok(why) });
        }
        let mut held = Held::default();
        if let Some(conn) = peer(&request).and_then(|p| self.registry.conn(p)) {
            conn.in_flight.fetch_add(1, Ordering::AcqRel);
            conn.served.store(true, Ordering::Release);
            let handle = ConnectionHandle {
                conn,
                registry: self.registry.clone(),
            };
            held._in_flight = Some(InFlight(handle.clone()));
            request.extensions_mut().insert(handle);
        }
        if is_foreign_stream(request.uri().path()) {
            match self.registry.slots.take() {
                Ok(slot) => held._slot = Some(slot),
                Err(status) => {
                    return Box::pin(async move { Ok(status.into_http()) });
                }
            }
        }
        let future = self.inner.call(request);
        Box::pin(async move {
            let mut response = future.await?;
            held.reservation = response.extensions_mut().remove::<Arc<Reservation>>();
            Ok(response.map(|inner| {
                tonic::body::Body::new(HeldBody {
                    inner: tonic::body::Body::new(inner),
                    held: Some(held),
                })
            }))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// A duplex pipe that says it is a TCP connection from `peer`.
    struct Fake(tokio::io::DuplexStream, SocketAddr);

    impl AsyncRead for Fake {
        fn poll_read(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            buf: &mut ReadBuf<'_>,
        ) -> Poll<std::io::Result<()>> {
            Pin::new(&mut self.0).poll_read(cx, buf)
        }
    }

    impl Connected for Fake {
        type ConnectInfo = TcpConnectInfo;

        fn connect_info(&self) -> TcpConnectInfo {
            TcpConnectInfo {
                local_addr: None,
                remote_addr: Some(self.1),
            }
        }
    }

    fn registry(idle_s: u64, per_connection: u64, total: u64) -> Arc<Connections> {
        Connections::new(
            ConnectionLimits {
                idle_timeout: Duration::from_secs(idle_s),
                max_connections_per_peer: 2,
                max_connections: 3,
                max_response_bytes_per_connection: per_connection,
                max_response_bytes: total,
            },
            StreamSlots::new(4),
        )
    }

    fn connect(registry: &Arc<Connections>, port: u16) -> (Tracked<Fake>, tokio::io::DuplexStream) {
        let (server, client) = tokio::io::duplex(64);
        let peer = SocketAddr::from(([127, 0, 0, 1], port));
        (registry.track(Fake(server, peer)), client)
    }

    #[tokio::test(start_paused = true)]
    async fn a_connection_that_begins_no_request_is_closed_whatever_it_trickles() {
        let r = registry(20, 100, 100);
        let (mut server, mut client) = connect(&r, 5);
        let started = Instant::now();
        let mut buf = [0u8; 8];
        // A byte every 4 s, for ever: never a whole request.
        let trickle = async {
            loop {
                tokio::time::sleep(Duration::from_secs(4)).await;
                if client.write_all(b"x").await.is_err() {
                    return;
                }
            }
        };
        let read = async {
            loop {
                match server.read(&mut buf).await {
                    Ok(_) => {}
                    Err(e) => return e,
                }
            }
        };
        let e = tokio::select! {
            () = trickle => panic!("the trickle ended first"),
            e = read => e,
        };
        assert_eq!(e.kind(), std::io::ErrorKind::TimedOut);
        assert_eq!(started.elapsed(), Duration::from_secs(20));
    }

    #[tokio::test(start_paused = true)]
    async fn a_keep_alive_connection_trickling_its_next_request_is_closed_after_the_idle_timeout() {
        let r = registry(20, 100, 100);
        let (mut server, mut client) = connect(&r, 1);
        assert_eq!(r.open(), 1);
        // It has served a request, whose answer ends now.
        let conn = r.conn(SocketAddr::from(([127, 0, 0, 1], 1))).unwrap();
        conn.served.store(true, Ordering::Release);
        conn.active_ms.store(r.now_ms(), Ordering::Release);
        let started = Instant::now();
        // Then it trickles the next request's headers, a byte every 5 s: that does
        // not keep it open (a slowloris held 243 of 256 fds this way).
        let trickle = async {
            loop {
                tokio::time::sleep(Duration::from_secs(5)).await;
                if client.write_all(b"x").await.is_err() {
                    return;
                }
            }
        };
        let mut buf = [0u8; 8];
        let read = async {
            loop {
                if let Err(e) = server.read(&mut buf).await {
                    return e;
                }
            }
        };
        let e = tokio::select! {
            () = trickle => panic!("the trickle ended first"),
            e = read => e,
        };
        assert_eq!(e.kind(), std::io::ErrorKind::TimedOut);
        assert_eq!(started.elapsed(), Duration::from_secs(20));
        drop(server);
        assert_eq!(r.open(), 0);
    }

    #[tokio::test]
    async fn connections_past_the_caps_per_peer_and_in_all_are_refused() {
        let r = registry(20, 100, 100);
        let fake = |ip: [u8; 4], port: u16| {
            let (server, client) = tokio::io::duplex(64);
            (Fake(server, SocketAddr::from((ip, port))), client)
        };
        // Two from one address (the cap per peer), the third refused.
        let (a1, _c1) = fake([10, 0, 0, 1], 1);
        let (a2, _c2) = fake([10, 0, 0, 1], 2);
        let (a3, _c3) = fake([10, 0, 0, 1], 3);
        let a1 = r.admit(a1).expect("first");
        let _a2 = r.admit(a2).expect("second");
        assert!(r.admit(a3).is_none(), "a third from one address");
        // Another address still connects, up to the total (3).
        let (b1, _d1) = fake([10, 0, 0, 2], 1);
        let _b1 = r.admit(b1).expect("another address");
        let (b2, _d2) = fake([10, 0, 0, 2], 2);
        assert!(r.admit(b2).is_none(), "past the total");
        // A connection closes: its place is free.
        drop(a1);
        let (b3, _d3) = fake([10, 0, 0, 2], 3);
        assert!(r.admit(b3).is_some());
    }

    #[tokio::test(start_paused = true)]
    async fn a_connection_with_a_request_in_flight_is_never_idle() {
        let r = registry(20, 100, 100);
        let (mut server, _client) = connect(&r, 2);
        let conn = r.conn(SocketAddr::from(([127, 0, 0, 1], 2))).unwrap();
        let handle = ConnectionHandle {
            conn,
            registry: r.clone(),
        };
        handle.conn.in_flight.fetch_add(1, Ordering::AcqRel);
        let in_flight = InFlight(handle);
        let mut buf = [0u8; 8];
        // An hour with a stream open: still readable (the read is merely pending).
        let read = tokio::time::timeout(Duration::from_secs(3600), server.read(&mut buf)).await;
        assert!(read.is_err(), "the read ended: {read:?}");
        // The stream ends: 20 s later the connection is closed.
        let ended = Instant::now();
        drop(in_flight);
        let e = server.read(&mut buf).await.unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::TimedOut);
        assert_eq!(ended.elapsed(), Duration::from_secs(20));
    }

    #[tokio::test]
    async fn answers_are_budgeted_per_connection_and_in_total() {
        let r = registry(20, 100, 150);
        let (_a, _ca) = connect(&r, 3);
        let (_b, _cb) = connect(&r, 4);
        let handle = |port| ConnectionHandle {
            conn: r.conn(SocketAddr::from(([127, 0, 0, 1], port))).unwrap(),
            registry: r.clone(),
        };
        let (a, b) = (handle(3), handle(4));
        let first = a.reserve(60).unwrap();
        let e = a.reserve(41).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("this connection"), "{}", e.message());
        let _second = a.reserve(40).unwrap();
        // 100 of 150 taken: the other connection gets 50, not 51.
        let e = b.reserve(51).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("the daemon"), "{}", e.message());
        assert_eq!(r.reserved_bytes(), 100, "a refusal reserves nothing");
        drop(first);
        let _third = b.reserve(100).unwrap();
        assert_eq!(r.reserved_bytes(), 140);
    }

    #[test]
    fn slots_are_bounded_and_freed() {
        let slots = StreamSlots::new(2);
        let a = slots.take().unwrap();
        let _b = slots.take().unwrap();
        assert_eq!(
            slots.take().unwrap_err().code(),
            tonic::Code::ResourceExhausted
        );
        drop(a);
        assert_eq!(slots.open(), 1);
        slots.take().unwrap();
    }
}
