//! The gRPC API: `ScannerService`, `SimulatorService` (simulator only), health,
//! reflection (v1 and v1alpha) and gRPC-Web with CORS, on one port; beside them the lab
//! dashboard's page and downloads ([`dashboard`]).
//!
//! Handlers validate their input here (`convert`), map domain errors to statuses in
//! one place (`error`), and never touch the hardware: they talk to the device thread
//! through its [`crate::device::DeviceHandle`].

pub mod auth;
pub mod connections;
pub mod convert;
pub mod dashboard;
pub mod error;
pub mod lease;
pub mod origin;
pub mod pages;
pub mod reflection;
pub mod scanner;
pub mod settings;
pub mod simulator;
pub mod text;

use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tower_http::cors::{Any, CorsLayer};

use crate::device::DeviceHandle;
use pb::scanner_service_server::ScannerServiceServer;
use pb::simulator_service_server::SimulatorServiceServer;

pub use postfit_proto as pb;
pub use postfit_proto::{MAX_MESSAGE_BYTES, MESSAGE_RESERVE_BYTES};

/// Bytes of a GetFrame answer its pixels may take: the message limit less what the
/// rest of the answer needs (96 MiB). Bounds a frame's pixels × lines.
pub const MESSAGE_PIXEL_BYTES: u64 = (MAX_MESSAGE_BYTES - MESSAGE_RESERVE_BYTES) as u64;
pub use settings::{AuthSettings, DashboardSettings, Role, ServerSettings, TokenSettings};

/// How the API serves: limits, auth, TLS.
#[derive(Debug, Clone)]
pub struct ApiConfig {
    /// Telemetry rate of the device, samples/s (streams decimate from it).
    pub telemetry_rate_hz: f64,
    /// Most server streams open at once over all clients.
    pub max_streams: usize,
    /// Messages buffered per stream before its reader lags.
    pub stream_buffer: usize,
    /// Largest request message decoded, bytes.
    pub max_request_bytes: usize,
    /// Most concurrent streams (calls) on one HTTP/2 connection, advertised to clients.
    pub max_streams_per_connection: u32,
    /// Idle connections, and the bytes of large answers in flight.
    pub connections: connections::ConnectionLimits,
    /// Bearer tokens (off when empty).
    pub auth: Arc<auth::Auth>,
    /// PEM certificate chain and key, for TLS.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// Web origins whose pages may call the API with gRPC-Web (`*`: any); none by
    /// default, so that no web page a lab PC opens can drive the scanner.
    pub cors_origins: Vec<String>,
    /// Serve the lab dashboard at `/` (`dashboard.enabled`).
    pub dashboard: bool,
    /// The measured envelope PreviewScanSettings quotes (`device.envelope_map`).
    pub envelope: Option<Arc<crate::envelope_map::EnvelopeMap>>,
}

/// CORS for browser dashboards: only the configured origins get the headers that let
/// a page read the answer; with none, cross-origin calls fail in the browser. The
/// request headers are listed (a `*` would not cover `authorization`).
fn cors_layer(origins: &[String]) -> Result<CorsLayer, http::header::InvalidHeaderValue> {
    use http::{HeaderName, Method, header};
    let layer = CorsLayer::new()
        .allow_methods([Method::POST, Method::OPTIONS])
        .allow_headers([
            header::AUTHORIZATION,
            header::CONTENT_TYPE,
            HeaderName::from_static("x-grpc-web"),
            HeaderName::from_static("x-user-agent"),
            HeaderName::from_static("grpc-timeout"),
        ])
        .expose_headers([
            HeaderName::from_static("grpc-status"),
            HeaderName::from_static("grpc-message"),
            HeaderName::from_static("grpc-status-details-bin"),
        ]);
    Ok(if origins.iter().any(|o| o == "*") {
        layer.allow_origin(Any)
    } else if origins.is_empty() {
        layer
    } else {
        let list = origins
            .iter()
            .map(|o| http::HeaderValue::from_str(o))
            .collect::<Result<Vec<_>, _>>()?;
        layer.allow_origin(tower_http::cors::AllowOrigin::list(list))
    })
}

/// Serves the API on `listener` until `shutdown` is cancelled; its streams count in
/// `metrics`.
///
/// # Errors
/// When the server cannot be built (a bad certificate) or fails.
pub async fn serve(
    listener: TcpListener,
    device: DeviceHandle,
    config: ApiConfig,
    shutdown: CancellationToken,
    metrics: Arc<crate::metrics::Metrics>,
) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let leases = Arc::new(lease::Leases::new(
        Duration::from_secs(10),
        Duration::from_secs(3600),
    ));
    let scanner = scanner::ScannerApi::new(
        device.clone(),
        leases.clone(),
        shutdown.clone(),
        scanner::StreamLimits {
            telemetry_rate_hz: config.telemetry_rate_hz,
            max_streams: config.max_streams,
            buffer: config.stream_buffer,
        },
        metrics,
        config.auth.enabled(),
    )
    .with_envelope(config.envelope.clone());
    let registry = connections::Connections::new(config.connections, scanner.slots());
    let local_addr = listener.local_addr()?;
    let (health, health_service) = tonic_health::server::health_reporter();
    set_health(&health, true).await;
    tokio::spawn(watch_health(device.clone(), health, shutdown.clone()));
    let hidden: &[&str] = if device.is_simulator() {
        &[]
    } else {
        &["postfit.v1.SimulatorService"]
    };
    let descriptors = reflection::descriptors(pb::FILE_DESCRIPTOR_SET, hidden)?;
    let reflection_v1 = reflection::v1::ServerReflectionServer::new(reflection::v1::Reflection(
        descriptors.clone(),
    ));
    let reflection_v1alpha = reflection::v1alpha::ServerReflectionServer::new(
        reflection::v1alpha::Reflection(descriptors),
    );
    let cors = cors_layer(&config.cors_origins)?;
    let max_request = config.max_request_bytes;
    let simulator = device.is_simulator().then(|| {
        SimulatorServiceServer::new(simulator::SimulatorApi::new(device.clone(), leases))
            .max_decoding_message_size(max_request)
    });
    // TCP options belong to the incoming stream (the builder's apply only to a
    // listener it binds itself): no Nagle delay on small answers (GetStatus p99 went
    // from 9 ms to 0.6 ms on loopback), keepalive to find dead peers.
    let incoming = tonic::transport::server::TcpIncoming::from(listener)
        .with_nodelay(Some(true))
        .with_keepalive(Some(Duration::from_secs(60)));
    // Each connection counted (past the caps it is closed at once), tracked: closed
    // when idle, its large answers budgeted.
    let tracker = registry.clone();
    let incoming = tokio_stream::StreamExt::filter_map(incoming, move |accepted| match accepted {
        Ok(tcp) => tracker.admit(tcp).map(Ok),
        Err(e) => Some(Err(e)),
    });
    let mut builder = tonic::transport::Server::builder();
    if let Some((cert, key)) = &config.tls {
        builder = builder.tls_config(
            tonic::transport::ServerTlsConfig::new()
                .identity(tonic::transport::Identity::from_pem(cert, key)),
        )?;
    }
    let router = builder
        .accept_http1(true)
        // Dead peers (a laptop that went to sleep holding streams) are found and their
        // streams closed.
        .http2_keepalive_interval(Some(Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(Duration::from_secs(10)))
        // SETTINGS_MAX_CONCURRENT_STREAMS: one connection cannot hold more calls.
        .max_concurrent_streams(Some(config.max_streams_per_connection))
        .trace_fn(|request| tracing::info_span!("rpc", path = %request.uri().path()))
        // Outermost: every request, the dashboard's too, is tied to its connection.
        .layer(connections::ConnectionLayer::new(
            registry,
            origin::OriginPolicy {
                loopback: local_addr.ip().is_loopback(),
                cors_origins: config.cors_origins.clone(),
            },
        ))
        // Then: the page and its downloads are answered before CORS and gRPC-Web
        // (same origin; their auth is the dashboard's own, over the same tokens).
        .layer(dashboard::DashboardLayer::new(
            config.dashboard,
            config.auth.clone(),
            device.clone(),
        ))
        .layer(cors)
        .layer(tonic_web::GrpcWebLayer::new())
        .layer(auth::AuthLayer::new(config.auth.clone()))
        .add_service(
            ScannerServiceServer::new(scanner)
                .max_encoding_message_size(MAX_MESSAGE_BYTES)
                .max_decoding_message_size(max_request),
        )
        .add_optional_service(simulator)
        .add_service(health_service.max_decoding_message_size(max_request))
        .add_service(reflection_v1.max_decoding_message_size(max_request))
        .add_service(reflection_v1alpha.max_decoding_message_size(max_request));
    router
        .serve_with_incoming_shutdown(incoming, shutdown.cancelled_owned())
        .await?;
    Ok(())
}

/// Sets both the server's overall health (`""`, what probes without a service name
/// ask) and the scanner service's.
async fn set_health(health: &tonic_health::server::HealthReporter, serving: bool) {
    use tonic_health::ServingStatus;
    let status = if serving {
        ServingStatus::Serving
    } else {
        ServingStatus::NotServing
    };
    health.set_service_status("", status).await;
    health
        .set_service_status("postfit.v1.ScannerService", status)
        .await;
}

/// Health follows the scanner: NOT_SERVING while an ERROR or CRITICAL fault is in
/// force (frames are refused; whatever the state while a job runs), until ClearFault or
/// a good prescan; and at shutdown. A WARNING (degraded: frames go on with the last good
/// fit) is SERVING, so that a load balancer or probe does not take a working
/// instrument out; the degradation shows in Status (`fault.severity`) and the metrics
/// (`postfit_scanner_fault` 1).
async fn watch_health(
    device: DeviceHandle,
    health: tonic_health::server::HealthReporter,
    shutdown: CancellationToken,
) {
    let mut status = device.watch_status();
    let mut faulted = false;
    let mut stalled = false;
    // A stuck device thread publishes nothing: its heartbeat is looked at a few times
    // per deadline, and the stall told to every status reader when it begins.
    let mut look =
        tokio::time::interval((device.call_deadline() / 4).max(Duration::from_millis(50)));
    look.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        let stall = device.stalled();
        if stall.is_some() != stalled {
            stalled = stall.is_some();
            match &stall {
                Some(why) => {
                    tracing::error!(reason = %why, "the device thread is stuck");
                    device.publish_stall();
                }
                None => tracing::warn!("the device thread answers again after a stall"),
            }
        }
        let now = stalled
            || status
                .borrow_and_update()
                .fault
                .as_ref()
                .is_some_and(|f| f.severity >= crate::device::Severity::Error);
        if now != faulted {
            faulted = now;
            set_health(&health, !faulted).await;
        }
        tokio::select! {
            changed = status.changed() => if changed.is_err() { break },
            _ = look.tick() => {}
            () = shutdown.cancelled() => break,
        }
    }
    set_health(&health, false).await;
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    /// The largest frame allowed (2048 × 3072, the pixel bound) fits one GetFrame
    /// answer with its pixels, with room to spare for a warning and a monitor figure
    /// on every line (it once came to 100 663 920 bytes against a 96 MiB limit).
    #[test]
    fn the_largest_frame_with_pixels_fits_one_message() {
        let (pixels, lines) = (2048_u32, 3072_u32);
        let n = (pixels * lines) as usize;
        assert_eq!(n as u64 * 16, MESSAGE_PIXEL_BYTES, "the bound's frame");
        let frame = pb::Frame {
            id: "frame-999999".into(),
            pixels,
            lines,
            trace_um: vec![-12.345_678_9; n],
            retrace_um: vec![12.345_678_9; n],
            monitor_error_pct: vec![0.123; lines as usize],
            warnings: vec!["w".repeat(200); lines as usize],
            settings: Some(pb::ScanSettings::default()),
            fit: Some(pb::Fit::default()),
            ..Default::default()
        };
        let len = frame.encoded_len();
        assert!(len <= MAX_MESSAGE_BYTES, "{len} > {MAX_MESSAGE_BYTES}");
        assert!(len > 96 << 20, "{len}: the pixels alone are 96 MiB");
    }
}
