//! The gRPC API: `ScannerService`, `SimulatorService` (simulator only), health,
//! reflection (v1 and v1alpha) and gRPC-Web with CORS, on one port.
//!
//! Handlers validate their input here (`convert`), map domain errors to statuses in
//! one place (`error`), and never touch the hardware: they talk to the device thread
//! through its [`crate::device::DeviceHandle`].

pub mod convert;
pub mod error;
pub mod lease;
pub mod pb;
pub mod scanner;
pub mod simulator;

use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;
use tokio_util::sync::CancellationToken;
use tower_http::cors::{Any, CorsLayer};

use crate::device::{DeviceHandle, ScannerState};
use pb::scanner_service_server::ScannerServiceServer;
use pb::simulator_service_server::SimulatorServiceServer;

/// Largest message the daemon sends: a 2048 × 2048 frame's pixels as doubles fit.
/// Clients reading big frames with GetFrame must raise their own receive limit (or
/// use WatchFrame, one line a message).
pub const MAX_MESSAGE_BYTES: usize = 96 * 1024 * 1024;

/// Serves the API on `listener` until `shutdown` is cancelled; its streams count in
/// `metrics`.
///
/// # Errors
/// When the server cannot be built or fails.
pub async fn serve(
    listener: TcpListener,
    device: DeviceHandle,
    telemetry_rate_hz: f64,
    shutdown: CancellationToken,
    metrics: Arc<crate::metrics::Metrics>,
) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let leases = Arc::new(lease::Leases::new(
        Duration::from_secs(10),
        Duration::from_secs(3600),
    ));
    let scanner = scanner::ScannerApi::new(
        device.clone(),
        leases,
        shutdown.clone(),
        telemetry_rate_hz,
        metrics,
    );
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<ScannerServiceServer<scanner::ScannerApi>>()
        .await;
    tokio::spawn(watch_health(device.clone(), health, shutdown.clone()));
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let cors = CorsLayer::new()
        .allow_origin(Any)
        .allow_headers(Any)
        .allow_methods(Any)
        .expose_headers(Any);
    let simulator = device
        .is_simulator()
        .then(|| SimulatorServiceServer::new(simulator::SimulatorApi::new(device.clone())));
    let router = tonic::transport::Server::builder()
        .accept_http1(true)
        .trace_fn(|request| tracing::info_span!("rpc", path = %request.uri().path()))
        .layer(cors)
        .layer(tonic_web::GrpcWebLayer::new())
        .add_service(
            ScannerServiceServer::new(scanner).max_encoding_message_size(MAX_MESSAGE_BYTES),
        )
        .add_optional_service(simulator)
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    router
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown.cancelled_owned())
        .await?;
    Ok(())
}

/// Health follows the scanner: NOT_SERVING while in fault.
async fn watch_health(
    device: DeviceHandle,
    health: tonic_health::server::HealthReporter,
    shutdown: CancellationToken,
) {
    let mut status = device.watch_status();
    let mut faulted = false;
    loop {
        let now = status.borrow_and_update().state == ScannerState::Fault;
        if now != faulted {
            faulted = now;
            if faulted {
                health
                    .set_not_serving::<ScannerServiceServer<scanner::ScannerApi>>()
                    .await;
            } else {
                health
                    .set_serving::<ScannerServiceServer<scanner::ScannerApi>>()
                    .await;
            }
        }
        tokio::select! {
            changed = status.changed() => if changed.is_err() { break },
            () = shutdown.cancelled() => break,
        }
    }
    health
        .set_not_serving::<ScannerServiceServer<scanner::ScannerApi>>()
        .await;
}
