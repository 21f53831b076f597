//! The stalled client of a loaded frame scenario: on its own connection with a small
//! HTTP/2 window it opens `WatchStatus` and `WatchTelemetry` (full rate) and reads
//! nothing while the frames run. Afterwards it wakes and reads, and a prescan makes
//! fresh messages, which carry the `lagged` counts of what the daemon dropped for it.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::{Context, Result};
use tonic::transport::Channel;

use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

use super::CONNECT_TIMEOUT;
use super::client::{call, connect};
use super::rows::StalledSummary;

/// How long the telemetry must stay quiet after the wake-up prescan has ended before
/// the stalled client counts its streams drained.
const QUIET: Duration = Duration::from_secs(1);

/// The client that opened its streams and reads nothing.
pub struct StalledClient {
    /// Kept so that its connection stays open.
    _client: ScannerServiceClient<Channel>,
    /// Its `WatchStatus`, unread.
    status: tonic::Streaming<pb::StatusEvent>,
    /// Its `WatchTelemetry`, unread.
    telemetry: tonic::Streaming<pb::TelemetryBatch>,
    /// Its HTTP/2 window, bytes.
    window_bytes: u32,
}

/// What the daemon's metrics said while the frames ran: streams open.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct OpenStreams {
    /// Status streams open.
    pub status: u64,
    /// Telemetry streams open.
    pub telemetry: u64,
}

impl StalledClient {
    /// Connects to `addr` with `window_bytes` as its stream and connection window and
    /// opens both streams.
    ///
    /// # Errors
    /// The connection or either stream failed or did not open in time.
    pub async fn open(addr: SocketAddr, window_bytes: u32) -> Result<Self> {
        let channel = connect(addr, Some(window_bytes)).await?;
        let mut client = ScannerServiceClient::new(channel);
        let status = call(
            CONNECT_TIMEOUT,
            "stalled WatchStatus",
            client.watch_status(pb::WatchStatusRequest {}),
        )
        .await?;
        let telemetry = call(
            CONNECT_TIMEOUT,
            "stalled WatchTelemetry",
            client.watch_telemetry(pb::WatchTelemetryRequest { rate_hz: 0.0 }),
        )
        .await?;
        Ok(Self {
            _client: client,
            status,
            telemetry,
            window_bytes,
        })
    }

    /// The stalled client reads at last: everything buffered for it, then, while a
    /// prescan (started through `control`) makes fresh messages, the `lagged` counts
    /// they carry. Ends when the prescan has ended and its telemetry has been quiet
    /// for a second.
    ///
    /// # Errors
    /// The prescan could not start, a stream failed or ended, or the streams did not
    /// drain within `limit`.
    pub async fn wake(
        mut self,
        control: &mut ScannerServiceClient<Channel>,
        open: OpenStreams,
        limit: Duration,
    ) -> Result<StalledSummary> {
        let mut summary = StalledSummary {
            window_bytes: self.window_bytes,
            open_status_streams: open.status,
            open_telemetry_streams: open.telemetry,
            status_received: 0,
            status_lagged: 0,
            telemetry_received: 0,
            telemetry_lagged: 0,
        };
        let job = call(
            CONNECT_TIMEOUT,
            "StartPrescan",
            control.start_prescan(pb::StartPrescanRequest::default()),
        )
        .await?;
        tokio::time::timeout(limit, self.drain(&job.id, &mut summary))
            .await
            .context("the stalled client's streams did not drain in time")??;
        Ok(summary)
    }

    /// Reads both streams into `summary` until job `id` has ended on the status
    /// stream and the telemetry has been quiet for [`QUIET`].
    async fn drain(&mut self, id: &str, summary: &mut StalledSummary) -> Result<()> {
        let mut ended = false;
        loop {
            tokio::select! {
                message = self.status.message(), if !ended => {
                    let event = message
                        .context("stalled WatchStatus")?
                        .context("stalled WatchStatus ended")?;
                    summary.status_received += 1;
                    summary.status_lagged += event.lagged;
                    if event.kind == pb::EventKind::JobEnded as i32
                        && event.status.and_then(|s| s.job).is_some_and(|j| j.id == id)
                    {
                        ended = true;
                    }
                }
                message = tokio::time::timeout(QUIET, self.telemetry.message()) => {
                    match message {
                        Ok(message) => {
                            let batch = message
                                .context("stalled WatchTelemetry")?
                                .context("stalled WatchTelemetry ended")?;
                            summary.telemetry_received += 1;
                            summary.telemetry_lagged += batch.lagged;
                        }
                        Err(_) if ended => return Ok(()),
                        Err(_) => {}
                    }
                }
            }
        }
    }
}
