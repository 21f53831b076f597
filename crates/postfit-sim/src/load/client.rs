//! The benchmark's gRPC client side: a bounded connect, a bounded unary call, and
//! the `WatchStatus` helpers every scenario uses (open past the snapshot, wait for a
//! job's end, read the device's lateness).

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail, ensure};
use tonic::transport::{Channel, Endpoint};

use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

use super::CONNECT_TIMEOUT;

/// A channel to `addr`, with `window` as its HTTP/2 stream and connection window.
pub async fn connect(addr: SocketAddr, window: Option<u32>) -> Result<Channel> {
    let mut endpoint = Endpoint::from_shared(format!("http://{addr}"))?
        .connect_timeout(CONNECT_TIMEOUT)
        .tcp_nodelay(true);
    if let Some(w) = window {
        endpoint = endpoint
            .initial_stream_window_size(w)
            .initial_connection_window_size(w);
    }
    tokio::time::timeout(CONNECT_TIMEOUT, endpoint.connect())
        .await
        .with_context(|| format!("connecting to {addr} timed out"))?
        .with_context(|| format!("connecting to {addr}"))
}

/// A unary call, bounded by `limit`.
pub async fn call<T>(
    limit: Duration,
    what: &str,
    fut: impl std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>,
) -> Result<T> {
    match tokio::time::timeout(limit, fut).await {
        Ok(Ok(r)) => Ok(r.into_inner()),
        Ok(Err(status)) => Err(anyhow!("{what}: {}: {}", status.code(), status.message())),
        Err(_) => Err(anyhow!("{what}: no answer within {limit:?}")),
    }
}

/// Opens `WatchStatus` and reads its snapshot.
pub async fn watch(
    client: &mut ScannerServiceClient<Channel>,
) -> Result<tonic::Streaming<pb::StatusEvent>> {
    let mut stream = call(
        CONNECT_TIMEOUT,
        "WatchStatus",
        client.watch_status(pb::WatchStatusRequest {}),
    )
    .await?;
    let first = tokio::time::timeout(CONNECT_TIMEOUT, stream.message())
        .await
        .context("WatchStatus: no snapshot in time")??
        .context("WatchStatus ended before its snapshot")?;
    ensure!(
        first.kind == pb::EventKind::Snapshot as i32,
        "WatchStatus: the first message is not the snapshot"
    );
    Ok(stream)
}

/// The device's worst lateness since start, s.
pub async fn lateness(client: &mut ScannerServiceClient<Channel>) -> Result<f64> {
    let status = call(
        CONNECT_TIMEOUT,
        "GetStatus",
        client.get_status(pb::GetStatusRequest {}),
    )
    .await?;
    Ok(status.max_lateness_s)
}

/// Reads `events` until job `id` ends; returns the job and the events read.
pub async fn wait_job(
    events: &mut tonic::Streaming<pb::StatusEvent>,
    id: &str,
    limit: Duration,
) -> Result<(pb::Job, u64)> {
    let wait = async {
        let mut n = 0u64;
        while let Some(event) = events.message().await? {
            n += 1;
            if event.kind == pb::EventKind::JobEnded as i32
                && let Some(job) = event.status.and_then(|s| s.job)
                && job.id == id
            {
                return Ok((job, n));
            }
        }
        bail!("the status stream ended before job {id} did")
    };
    tokio::time::timeout(limit, wait)
        .await
        .with_context(|| format!("job {id} did not end within {limit:?}"))?
}
