//! `postfit.v1.ScannerService`: every call validated here, answered from the device's
//! published state or by a command to the device thread.

use std::pin::Pin;
use std::sync::Arc;

use tokio::sync::{broadcast, mpsc};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

use super::auth::{Caller, role_name};
use super::connections::{ConnectionHandle, StreamSlot, StreamSlots};
use super::convert::{self, timestamp};
use super::error::{id_arg, quoted};
use super::lease::{LeaseInfo, Leases};
use super::pages;
use super::pb;
use super::pb::scanner_service_server::ScannerService;
use crate::acquisition::FrameStore;
use crate::acquisition::store::ChannelFile;
use crate::api::Role;
use crate::device::{
    Command, DeviceEvent, DeviceHandle, EventKind, FrameLine, FrameMeta, JobKind, JobState,
};
use crate::metrics::{Metrics, StreamKind, StreamMessage};

/// How long after the shutdown began a status stream may wait for the device's last
/// events (the park takes under a second at the defaults).
const STREAM_END_GRACE: std::time::Duration = std::time::Duration::from_secs(3);

/// A server stream of `T`.
type ServerStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// How the service's streams are bounded.
#[derive(Debug, Clone, Copy)]
pub struct StreamLimits {
    /// Telemetry rate of the device, samples/s (streams decimate from it).
    pub telemetry_rate_hz: f64,
    /// Most server streams open at once over all clients.
    pub max_streams: usize,
    /// Messages buffered per stream before its reader lags (the device never waits).
    pub buffer: usize,
}

/// The scanner service.
#[derive(Debug, Clone)]
pub struct ScannerApi {
    /// The device.
    device: DeviceHandle,
    /// The control lease.
    leases: Arc<Leases>,
    /// Daemon shutdown: ends every stream.
    shutdown: CancellationToken,
    /// Stream bounds.
    limits: StreamLimits,
    /// Server streams open now (shared with health's and reflection's).
    slots: StreamSlots,
    /// Counts open streams and lagged messages.
    metrics: Arc<Metrics>,
    /// Whether tokens are checked ([auth] has tokens).
    auth: bool,
    /// The measured envelope that previews quote (`device.envelope_map`).
    envelope: Option<Arc<crate::envelope_map::EnvelopeMap>>,
}

impl ScannerApi {
    /// The service over `device`.
    pub fn new(
        device: DeviceHandle,
        leases: Arc<Leases>,
        shutdown: CancellationToken,
        limits: StreamLimits,
        metrics: Arc<Metrics>,
        auth: bool,
    ) -> Self {
        Self {
            device,
            leases,
            shutdown,
            limits,
            slots: StreamSlots::new(limits.max_streams),
            metrics,
            auth,
            envelope: None,
        }
    }

    /// The service, quoting `envelope` in its previews.
    #[must_use]
    pub fn with_envelope(
        mut self,
        envelope: Option<Arc<crate::envelope_map::EnvelopeMap>>,
    ) -> Self {
        self.envelope = envelope;
        self
    }

    /// Server streams open now.
    pub fn open_streams(&self) -> usize {
        self.slots.open()
    }

    /// The stream slots, for the other services' streams to share.
    pub fn slots(&self) -> StreamSlots {
        self.slots.clone()
    }

    /// Takes a stream slot, or RESOURCE_EXHAUSTED when all are taken.
    fn stream_slot(&self) -> Result<StreamSlot, Status> {
        self.slots.take()
    }

    /// The metadata of a stored frame, from the in-memory index (no file is read).
    fn frame_meta(&self, id: &str) -> Result<Arc<FrameMeta>, Status> {
        self.device
            .frame_index()
            .get(id)
            .ok_or_else(|| Status::not_found(format!("no frame {id}")))
    }

    /// The trace and retrace of a stored frame, µm, read on a blocking thread: files of
    /// another size than `meta` says (what the answer reserved) are DATA_LOSS before
    /// anything is read.
    async fn pixels_um(&self, meta: &FrameMeta) -> Result<(Vec<f64>, Vec<f64>), Status> {
        let store = self.device.store().clone();
        let id = meta.id.clone();
        let size = (meta.pixels as usize, meta.lines as usize);
        blocking(move || {
            Ok((
                channel_um(&store, &id, "trace", size)?,
                channel_um(&store, &id, "retrace", size)?,
            ))
        })
        .await
    }

    /// Spawns `forward` as the body of a stream holding `slot`; it gets the sender
    /// and stops when the client goes away or the daemon shuts down. While it runs it
    /// counts as an open stream of its message's kind in the metrics.
    fn stream<T, F, Fut>(&self, slot: StreamSlot, forward: F) -> ServerStream<T>
    where
        T: StreamMessage + Send + 'static,
        F: FnOnce(mpsc::Sender<Result<T, Status>>) -> Fut,
        Fut: std::future::Future<Output = ()> + Send + 'static,
    {
        self.spawn_stream(slot, self.limits.buffer, forward, std::time::Duration::ZERO)
    }

    /// As [`Self::stream`], but the daemon's shutdown does not cut it at once:
    /// `forward` ends it (once the device has stopped), or the client going away, or
    /// [`STREAM_END_GRACE`] after the shutdown began.
    fn stream_to_the_end<T, F, Fut>(&self, slot: StreamSlot, forward: F) -> ServerStream<T>
    where
        T: StreamMessage + Send + 'static,
        F: FnOnce(mpsc::Sender<Result<T, Status>>) -> Fut,
        Fut: std::future::Future<Output = ()> + Send + 'static,
    {
        self.spawn_stream(slot, self.limits.buffer, forward, STREAM_END_GRACE)
    }

    /// The stream of `forward`, through a channel of `buffer` messages, cut `grace`
    /// after the daemon's shutdown began.
    fn spawn_stream<T, F, Fut>(
        &self,
        slot: StreamSlot,
        buffer: usize,
        forward: F,
        grace: std::time::Duration,
    ) -> ServerStream<T>
    where
        T: StreamMessage + Send + 'static,
        F: FnOnce(mpsc::Sender<Result<T, Status>>) -> Fut,
        Fut: std::future::Future<Output = ()> + Send + 'static,
    {
        let (tx, rx) = mpsc::channel(buffer.max(1));
        let closed = tx.clone();
        let shutdown = self.shutdown.clone();
        let body = forward(tx);
        let open = self.metrics.stream_opened(T::KIND);
        tokio::spawn(async move {
            let _slot = slot;
            let _open = open;
            tokio::select! {
                () = body => {}
                () = closed.closed() => {}
                () = async { shutdown.cancelled().await; tokio::time::sleep(grace).await } => {
                    // Tell the client why the stream ends (it was not complete).
                    let _ = closed.try_send(Err(Status::unavailable("the daemon is shutting down")));
                }
            }
        });
        Box::pin(ReceiverStream::new(rx))
    }
}

fn lease_message(l: LeaseInfo) -> pb::ControlLease {
    pb::ControlLease {
        lease_id: l.id,
        holder: l.holder,
        expires_at: Some(timestamp(l.expires_at)),
    }
}

#[tonic::async_trait]
impl ScannerService for ScannerApi {
    async fn get_status(
        &self,
        _: Request<pb::GetStatusRequest>,
    ) -> Result<Response<pb::Status>, Status> {
        Ok(Response::new(convert::status(
            &self.device.status(),
            self.leases.control(),
        )))
    }

    async fn get_identity(
        &self,
        request: Request<pb::GetIdentityRequest>,
    ) -> Result<Response<pb::Identity>, Status> {
        let caller = Caller::of(&request);
        Ok(Response::new(pb::Identity {
            auth: self.auth,
            name: caller.name,
            role: match caller.role {
                Role::Observer => pb::Role::Observer,
                Role::Operator => pb::Role::Operator,
                Role::Admin => pb::Role::Admin,
            } as i32,
        }))
    }

    type WatchStatusStream = ServerStream<pb::StatusEvent>;

    async fn watch_status(
        &self,
        _: Request<pb::WatchStatusRequest>,
    ) -> Result<Response<Self::WatchStatusStream>, Status> {
        let slot = self.stream_slot()?;
        // Subscribe before taking the snapshot, so nothing falls between them.
        let mut events = self.device.events();
        let first = pb::StatusEvent {
            status: Some(convert::status(
                &self.device.status(),
                self.leases.control(),
            )),
            kind: pb::EventKind::Snapshot as i32,
            lagged: 0,
            frame_id: String::new(),
        };
        // Who holds the lease, until when: the snapshot has it, each change after it
        // is an event.
        let mut holders = self.leases.follow();
        holders.mark_unchanged();
        let device = self.device.clone();
        let (leases, metrics) = (self.leases.clone(), self.metrics.clone());
        let (shutdown, stopped) = (self.shutdown.clone(), self.device.stopped());
        // At shutdown a status reader sees the end: the running job's JOB_ENDED
        // (cancelled), the park, the last state, then UNAVAILABLE; not a cut stream.
        Ok(Response::new(self.stream_to_the_end(
            slot,
            move |tx| async move {
                if tx.send(Ok(first)).await.is_err() {
                    return;
                }
                let mut lagged = 0u64;
                let mut stopped = std::pin::pin!(stopped);
                let forward = |event: &DeviceEvent, lagged: &mut u64| {
                    let msg = convert::status_event(event, *lagged, leases.control());
                    *lagged = 0;
                    msg
                };
                loop {
                    // A lease expires unseen unless something looks at it then.
                    let expires = leases.expires();
                    let lapse = async move {
                        match expires {
                            Some(at) => tokio::time::sleep_until(at).await,
                            None => std::future::pending().await,
                        }
                    };
                    tokio::select! {
                        event = events.recv() => match event {
                            Ok(event) => {
                                if tx.send(Ok(forward(&event, &mut lagged))).await.is_err() {
                                    return;
                                }
                            }
                            Err(broadcast::error::RecvError::Lagged(n)) => {
                                metrics.lagged(StreamKind::Status, n);
                                lagged += n;
                            }
                            Err(broadcast::error::RecvError::Closed) => return,
                        },
                        changed = holders.changed() => {
                            if changed.is_err() {
                                return;
                            }
                            let control = holders.borrow_and_update().clone();
                            let msg = pb::StatusEvent {
                                status: Some(convert::status(&device.status(), control)),
                                kind: pb::EventKind::ControlChanged as i32,
                                lagged,
                                frame_id: String::new(),
                            };
                            lagged = 0;
                            if tx.send(Ok(msg)).await.is_err() {
                                return;
                            }
                        }
                        // Looking at it clears an expired lease and tells every follower.
                        () = lapse => {
                            let _ = leases.control();
                        }
                        () = &mut stopped => {
                            // What the device published last, then the end.
                            while let Ok(event) = events.try_recv() {
                                if tx.send(Ok(forward(&event, &mut lagged))).await.is_err() {
                                    return;
                                }
                            }
                            let why = if shutdown.is_cancelled() {
                                "the daemon is shutting down"
                            } else {
                                "the device thread has ended: restart postfitd"
                            };
                            let _ = tx.send(Err(Status::unavailable(why))).await;
                            return;
                        }
                    }
                }
            },
        )))
    }

    type WatchTelemetryStream = ServerStream<pb::TelemetryBatch>;

    async fn watch_telemetry(
        &self,
        request: Request<pb::WatchTelemetryRequest>,
    ) -> Result<Response<Self::WatchTelemetryStream>, Status> {
        let rate = request.into_inner().rate_hz;
        if !(rate.is_finite() && rate >= 0.0) {
            return Err(Status::invalid_argument(format!(
                "rate_hz = {rate}: give 0 (the default) or a rate > 0"
            )));
        }
        let device_rate = self.limits.telemetry_rate_hz;
        let mut decimator = convert::TelemetryDecimator::new(rate, device_rate);
        let slot = self.stream_slot()?;
        let mut batches = self.device.telemetry();
        let metrics = self.metrics.clone();
        Ok(Response::new(self.stream(slot, move |tx| async move {
            let mut lagged = 0u64;
            loop {
                match batches.recv().await {
                    Ok(batch) => {
                        let msg = decimator.batch(&batch, lagged);
                        // Nothing kept at this reader's rate, nothing to tell: no
                        // message (a slow reader would get empty ones many times a
                        // second).
                        if msg.device_time_s.is_empty() && lagged == 0 {
                            continue;
                        }
                        lagged = 0;
                        if tx.send(Ok(msg)).await.is_err() {
                            return;
                        }
                    }
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        metrics.lagged(StreamKind::Telemetry, n);
                        lagged += n;
                    }
                    Err(broadcast::error::RecvError::Closed) => return,
                }
            }
        })))
    }

    async fn get_scan_settings(
        &self,
        _: Request<pb::GetScanSettingsRequest>,
    ) -> Result<Response<pb::ScanSettings>, Status> {
        Ok(Response::new(convert::settings(
            &self.device.status().settings,
        )))
    }

    async fn update_scan_settings(
        &self,
        request: Request<pb::UpdateScanSettingsRequest>,
    ) -> Result<Response<pb::ScanSettings>, Status> {
        let r = request.into_inner();
        self.leases.check(&r.lease_id)?;
        let patch = convert::settings_patch(r.settings.unwrap_or_default())?;
        let settings = self
            .device
            .request(|reply| Command::UpdateSettings(patch, reply))
            .await
            .map_err(|e| match e {
                // Name the field as the client sent it.
                crate::device::DeviceError::Setting(e) => {
                    Status::invalid_argument(format!("settings.{e}"))
                }
                other => Status::from(other),
            })?;
        Ok(Response::new(convert::settings(&settings)))
    }

    async fn preview_scan_settings(
        &self,
        request: Request<pb::PreviewScanSettingsRequest>,
    ) -> Result<Response<pb::ScanSettingsPreview>, Status> {
        let patch = convert::settings_patch(request.into_inner().settings.unwrap_or_default())?;
        let preview = self.device.preview_settings(&patch).map_err(|e| match e {
            // As UpdateScanSettings names it.
            crate::device::DeviceError::Setting(e) => {
                Status::invalid_argument(format!("settings.{e}"))
            }
            other => Status::from(other),
        })?;
        let next = &preview.settings;
        // The newest three at this line among the newest MAX_EXAMINED frames.
        let here = self
            .device
            .frame_index()
            .page(None, 3, |meta| {
                meta.settings.drive_mode == next.drive_mode && meta.settings.same_line_as(next)
            })
            .frames;
        let cell = self.envelope.as_deref().and_then(|map| {
            Some((
                map,
                map.nearest(next.drive_mode, next.range_um, next.line_rate_hz)?,
            ))
        });
        Ok(Response::new(convert::settings_preview(
            &preview, &here, cell,
        )))
    }

    async fn start_prescan(
        &self,
        request: Request<pb::StartPrescanRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        self.leases.check(&request.into_inner().lease_id)?;
        let job = self.device.request(Command::StartPrescan).await?;
        Ok(Response::new((&job).into()))
    }

    async fn get_prescan(
        &self,
        request: Request<pb::GetPrescanRequest>,
    ) -> Result<Response<pb::Prescan>, Status> {
        let id = request.into_inner().id;
        id_arg("id", &id)?;
        let prescan = self
            .device
            .prescan((!id.is_empty()).then_some(id.as_str()))
            .ok_or_else(|| {
                if id.is_empty() {
                    Status::not_found("no prescan has run yet; call StartPrescan or StartFrame")
                } else {
                    Status::not_found(format!("no prescan {id} (only the most recent are kept)"))
                }
            })?;
        Ok(Response::new(prescan.as_ref().into()))
    }

    async fn get_fit(&self, _: Request<pb::GetFitRequest>) -> Result<Response<pb::Fit>, Status> {
        let status = self.device.status();
        let fit = status
            .fit
            .as_ref()
            .ok_or_else(|| Status::not_found("no fit in force yet; run StartPrescan"))?;
        Ok(Response::new(fit.into()))
    }

    async fn set_fit(
        &self,
        request: Request<pb::SetFitRequest>,
    ) -> Result<Response<pb::Fit>, Status> {
        let r = request.into_inner();
        self.leases.check(&r.lease_id)?;
        let forward = r
            .forward
            .ok_or_else(|| Status::invalid_argument("forward: required (3 to 6 coefficients)"))?;
        let backward = r
            .backward
            .ok_or_else(|| Status::invalid_argument("backward: required (3 to 6 coefficients)"))?;
        let record = self
            .device
            .request(|reply| Command::SetFit {
                forward: forward.coefficients,
                backward: backward.coefficients,
                lock: r.lock,
                reply,
            })
            .await?;
        Ok(Response::new((&record).into()))
    }

    async fn start_frame(
        &self,
        request: Request<pb::StartFrameRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let request = request.into_inner();
        self.leases.check(&request.lease_id)?;
        let job = match super::convert::drive_mode_from(request.drive_mode, "drive_mode")? {
            Some(mode) => {
                self.device
                    .request(|reply| Command::StartFrameIn(mode, reply))
                    .await?
            }
            None => self.device.request(Command::StartFrame).await?,
        };
        Ok(Response::new((&job).into()))
    }

    type WatchFrameStream = ServerStream<pb::FrameLine>;

    async fn watch_frame(
        &self,
        request: Request<pb::WatchFrameRequest>,
    ) -> Result<Response<Self::WatchFrameStream>, Status> {
        let connection = ConnectionHandle::of(&request);
        let id = request.into_inner().id;
        id_arg("id", &id)?;
        let slot = self.stream_slot()?;
        // Subscribe first, then decide: nothing that happens from here on is missed.
        let (lines, current) = self.device.frame_lines();
        let events = self.device.events();
        // A frame is live while its job runs: while its lines come, and while it is
        // saved (all its lines are then in memory, as they will be stored). A frame
        // whose job failed or was cancelled is never completed: not live, and not
        // stored.
        let live_job = |frame: &str| {
            current
                .as_ref()
                .filter(|c| {
                    c.frame_id == frame
                        && self
                            .device
                            .job(&c.job_id)
                            .is_some_and(|j| !j.state.is_final())
                })
                .map(|c| c.job_id.clone())
        };
        let job_id = if id.is_empty() {
            match &self.device.status().job {
                Some(j) if j.kind == JobKind::Frame => j.id.clone(),
                _ => {
                    return Err(Status::failed_precondition(
                        "no frame is being acquired; give a frame or job id",
                    ));
                }
            }
        } else if id.starts_with("frame-") {
            match live_job(&id) {
                Some(job) => job,
                None => {
                    return self
                        .stored_frame_lines(slot, connection.as_ref(), &id)
                        .await;
                }
            }
        } else {
            let job = self
                .device
                .job(&id)
                .ok_or_else(|| Status::not_found(format!("no frame or job {id}")))?;
            if job.kind != JobKind::Frame {
                return Err(Status::failed_precondition(format!(
                    "job {id} is a prescan; it makes no frame"
                )));
            }
            if job.state.is_final() {
                return match job.frame_id {
                    Some(frame) if job.state == JobState::Done => {
                        self.stored_frame_lines(slot, connection.as_ref(), &frame)
                            .await
                    }
                    _ => Err(Status::failed_precondition(format!(
                        "job {id} ended without a frame: {}",
                        job.error.unwrap_or_default()
                    ))),
                };
            }
            id
        };
        let so_far = current
            .filter(|c| c.job_id == job_id)
            .map(|c| c.lines)
            .unwrap_or_default();
        let (device, metrics) = (self.device.clone(), self.metrics.clone());
        Ok(Response::new(self.stream(slot, move |tx| {
            follow_frame(tx, device, job_id, so_far, lines, events, metrics)
        })))
    }

    async fn get_frame(
        &self,
        request: Request<pb::GetFrameRequest>,
    ) -> Result<Response<pb::Frame>, Status> {
        let connection = ConnectionHandle::of(&request);
        let r = request.into_inner();
        let meta = self.frame_meta(id_arg("id", &r.id)?)?;
        let mut frame = pb::Frame::from(meta.as_ref());
        // The pixels are the bulk of the answer: reserved before they are read, held
        // until the answer is sent.
        let reservation = match (&connection, r.include_pixels) {
            (Some(c), true) => Some(c.reserve(pixel_answer_bytes(&meta))?),
            _ => None,
        };
        if r.include_pixels {
            (frame.trace_um, frame.retrace_um) = self.pixels_um(&meta).await?;
        }
        let mut response = Response::new(frame);
        if let Some(reservation) = reservation {
            response.extensions_mut().insert(reservation);
        }
        Ok(response)
    }

    async fn get_frame_preview(
        &self,
        request: Request<pb::GetFramePreviewRequest>,
    ) -> Result<Response<pb::FramePreview>, Status> {
        let r = request.into_inner();
        let side = match r.max_side {
            0 => DEFAULT_PREVIEW_SIDE,
            s if s <= MAX_PREVIEW_SIDE => s as usize,
            s => {
                return Err(Status::invalid_argument(format!(
                    "max_side = {s}: give 0 (for {DEFAULT_PREVIEW_SIDE}) or 1 to {MAX_PREVIEW_SIDE}"
                )));
            }
        };
        let meta = self.frame_meta(id_arg("id", &r.id)?)?;
        let store = self.device.store().clone();
        let id = meta.id.clone();
        let size = (meta.pixels as usize, meta.lines as usize);
        let preview = blocking(move || preview(&store, &id, size, side)).await?;
        Ok(Response::new(preview))
    }

    async fn list_frames(
        &self,
        request: Request<pb::ListFramesRequest>,
    ) -> Result<Response<pb::ListFramesResponse>, Status> {
        // A page (AIP-158) from memory, without the per-line arrays: no file is read,
        // and the answer is bounded whatever the frames' size or number. But a frames
        // directory that is gone or unreadable (a disk unmounted, permissions changed)
        // is said so, not answered with a list the store can no longer back.
        let r = request.into_inner();
        #[allow(deprecated)] // `limit`: still honoured for clients that predate pages.
        let size = pages::page_size(r.page_size, r.limit)?;
        let before = pages::page_start(&r.page_token)?;
        let keep = pages::Filter::of(&r)?;
        let store = self.device.store().clone();
        blocking(move || Ok(store.check_usable()?)).await?;
        let page = self
            .device
            .frame_index()
            .page(before, size, |meta| keep.keeps(meta));
        let next_page_token = page
            .next
            .as_deref()
            .map(pages::next_page_token)
            .unwrap_or_default();
        let frames = page
            .frames
            .iter()
            .map(|meta| convert::listed_frame(meta))
            .collect();
        Ok(Response::new(pb::ListFramesResponse {
            frames,
            next_page_token,
        }))
    }

    async fn get_job(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let id = request.into_inner().id;
        let job = self.device.job(id_arg("id", &id)?).ok_or_else(|| {
            Status::not_found(format!("no job {id} (only the most recent are kept)"))
        })?;
        Ok(Response::new((&job).into()))
    }

    async fn cancel_job(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let r = request.into_inner();
        id_arg("id", &r.id)?;
        self.leases.check(&r.lease_id)?;
        let job = self
            .device
            .request(|reply| Command::CancelJob(r.id, reply))
            .await?;
        Ok(Response::new((&job).into()))
    }

    async fn acquire_control(
        &self,
        request: Request<pb::AcquireControlRequest>,
    ) -> Result<Response<pb::ControlLease>, Status> {
        let caller = Caller::of(&request);
        let r = request.into_inner();
        let lease = self.leases.acquire(&r.holder, r.duration_s)?;
        // The holder is checked printable (no control or formatting characters).
        tracing::info!(
            caller = %caller.name,
            holder = %quoted(&lease.holder),
            "control lease acquired"
        );
        Ok(Response::new(lease_message(lease)))
    }

    async fn renew_control(
        &self,
        request: Request<pb::RenewControlRequest>,
    ) -> Result<Response<pb::ControlLease>, Status> {
        let r = request.into_inner();
        Ok(Response::new(lease_message(
            self.leases
                .renew(id_arg("lease_id", &r.lease_id)?, r.duration_s)?,
        )))
    }

    async fn release_control(
        &self,
        request: Request<pb::ReleaseControlRequest>,
    ) -> Result<Response<pb::ReleaseControlResponse>, Status> {
        let caller = Caller::of(&request);
        let r = request.into_inner();
        if r.force {
            if caller.role < Role::Admin {
                return Err(Status::permission_denied(format!(
                    "force: freeing someone else's lease needs the admin role; the token {:?} has {}",
                    caller.name,
                    role_name(caller.role)
                )));
            }
            if let Some(holder) = self.leases.force_release() {
                tracing::warn!(caller = %caller.name, holder = %quoted(&holder), "control lease forced free");
            }
        } else {
            self.leases.release(id_arg("lease_id", &r.lease_id)?)?;
        }
        Ok(Response::new(pb::ReleaseControlResponse {}))
    }

    async fn clear_fault(
        &self,
        request: Request<pb::ClearFaultRequest>,
    ) -> Result<Response<pb::Status>, Status> {
        self.leases.check(&request.into_inner().lease_id)?;
        self.device.request(Command::ClearFault).await?;
        Ok(Response::new(convert::status(
            &self.device.status(),
            self.leases.control(),
        )))
    }
}

impl ScannerApi {
    /// Every line of a stored frame, read from its files a line at a time (on the
    /// blocking pool), after both files were checked whole.
    ///
    /// A replay holds a few lines, not the frame: those in its channel
    /// ([`REPLAY_BUFFER`] of them), the one being encoded, and HTTP/2's send buffer.
    /// That much ([`replay_held_bytes`]) is reserved from the connection's and the
    /// daemon's budgets until the stream has ended, so many replays that a client
    /// never reads are bounded, and refused past the budgets, whatever the frame's size.
    async fn stored_frame_lines(
        &self,
        slot: StreamSlot,
        connection: Option<&ConnectionHandle>,
        id: &str,
    ) -> Result<Response<ServerStream<pb::FrameLine>>, Status> {
        let meta = self.frame_meta(id)?;
        let reservation = connection
            .map(|c| c.reserve(replay_held_bytes(&meta)))
            .transpose()?;
        let (pixels, lines) = (meta.pixels as usize, meta.lines);
        let store = self.device.store().clone();
        let read_id = id.to_owned();
        let files = blocking(move || {
            let open = |channel: &str| {
                store.open_channel(&read_id, channel)?.ok_or_else(|| {
                    Status::data_loss(format!("frame {read_id}: the {channel} file is missing"))
                })
            };
            Ok((open("trace")?, open("retrace")?))
        })
        .await?;
        for (channel, file) in [("trace", &files.0), ("retrace", &files.1)] {
            let (x, y) = file.size();
            if (x, y) != (pixels, lines as usize) {
                return Err(Status::data_loss(format!(
                    "frame {id}: its {channel} file holds {x} × {y} pixels where its metadata says {pixels} × {lines}"
                )));
            }
        }
        let id = id.to_string();
        let monitored = meta.monitor_error_pct.clone();
        let mut response = Response::new(self.spawn_stream(
            slot,
            REPLAY_BUFFER,
            move |tx| async move {
                let files = Arc::new(files);
                for l in 0..lines {
                    let opened = files.clone();
                    let read = blocking(move || {
                        let (trace, retrace) = &*opened;
                        Ok((trace.line(l as usize)?, retrace.line(l as usize)?))
                    })
                    .await;
                    let (trace_m, retrace_m) = match read {
                        Ok(line) => line,
                        Err(status) => {
                            let _ = tx.send(Err(status)).await;
                            return;
                        }
                    };
                    let line = pb::FrameLine {
                        frame_id: id.clone(),
                        line: l,
                        lines,
                        trace_um: trace_m.into_iter().map(|m| m * 1e6).collect(),
                        retrace_um: retrace_m.into_iter().map(|m| m * 1e6).collect(),
                        monitor_error_pct: monitored.get(l as usize).copied().flatten(),
                    };
                    if tx.send(Ok(line)).await.is_err() {
                        return;
                    }
                }
            },
            std::time::Duration::ZERO,
        ));
        if let Some(reservation) = reservation {
            response.extensions_mut().insert(reservation);
        }
        Ok(response)
    }
}

/// Lines a replay of a stored frame reads ahead of its reader: it reads from disk, so
/// it never lags; a few lines keep the stream flowing.
const REPLAY_BUFFER: usize = 4;

/// Bytes a replay of a stored frame holds at most while its reader does not read:
/// the lines in its channel, one being read and one being encoded (as f64 and
/// encoded), and HTTP/2's send buffer; or the whole frame's answer, if less.
pub(super) fn replay_held_bytes(meta: &FrameMeta) -> u64 {
    let line = 2 * u64::from(meta.pixels) * postfit_core::scan::MESSAGE_BYTES_PER_PIXEL;
    let held = (REPLAY_BUFFER as u64 + 2) * line + super::connections::SEND_BUFFER_BYTES;
    held.min(pixel_answer_bytes(meta))
}

/// Bytes a frame's pixels take in memory while answered: the trace and retrace as f64
/// in the message, and again encoded.
pub(super) fn pixel_answer_bytes(meta: &FrameMeta) -> u64 {
    2 * u64::from(meta.pixels) * u64::from(meta.lines) * postfit_core::scan::MESSAGE_BYTES_PER_PIXEL
}

/// Runs `read` (file I/O) on tokio's blocking pool, off the async workers.
pub(super) async fn blocking<T: Send + 'static>(
    read: impl FnOnce() -> Result<T, Status> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(read)
        .await
        .map_err(|e| Status::internal(format!("reading the frame store failed: {e}")))?
}

/// One channel of a stored frame, µm (blocking file I/O): checked whole, then read a
/// line at a time straight into the answer's numbers, so that reading it holds no
/// copy of the file besides them; DATA_LOSS unless it is `size` (pixels, lines).
fn channel_um(
    store: &FrameStore,
    id: &str,
    channel: &str,
    size: (usize, usize),
) -> Result<Vec<f64>, Status> {
    let file = open_channel(store, id, channel, size)?;
    let (pixels, lines) = size;
    let mut um = Vec::with_capacity(pixels * lines);
    for line in 0..lines {
        um.extend(file.line(line)?.into_iter().map(|m| m * 1e6));
    }
    Ok(um)
}

/// One channel file of a stored frame, checked whole; DATA_LOSS when it is missing or
/// not `size` (pixels, lines).
fn open_channel(
    store: &FrameStore,
    id: &str,
    channel: &str,
    size: (usize, usize),
) -> Result<ChannelFile, Status> {
    let file = store
        .open_channel(id, channel)?
        .ok_or_else(|| Status::data_loss(format!("frame {id}: the {channel} file is missing")))?;
    let (pixels, lines) = file.size();
    if (pixels, lines) != size {
        return Err(Status::data_loss(format!(
            "frame {id}: its {channel} file holds {pixels} × {lines} pixels where its metadata says {} × {}",
            size.0, size.1
        )));
    }
    Ok(file)
}

/// The preview's longest side when none is asked for, pixels.
const DEFAULT_PREVIEW_SIDE: usize = 128;
/// The longest preview side granted, pixels (256 KiB of answer).
const MAX_PREVIEW_SIDE: u32 = 512;

/// The trace of frame `id` (`size`: its pixels and lines) block-averaged to at most
/// `side` × `side`, read line by line, and scaled to 8 bits.
fn preview(
    store: &FrameStore,
    id: &str,
    size: (usize, usize),
    side: usize,
) -> Result<pb::FramePreview, Status> {
    let file = open_channel(store, id, "trace", size)?;
    let (pixels, lines) = size;
    let blocks = block_means(pixels, lines, side, |line| {
        Ok(file.line(line)?.into_iter().map(|m| m * 1e6).collect())
    })?;
    Ok(quantized(id, blocks))
}

/// Block means of a `pixels` × `lines` image read one line at a time, at most `side`
/// blocks a side (`w` × `h`): pixel `p` of line `l` goes to block `(⌊p·w/pixels⌋,
/// ⌊l·h/lines⌋)`. Returns `(w, h, means)`; a block with no finite pixel is NaN.
fn block_means(
    pixels: usize,
    lines: usize,
    side: usize,
    mut line: impl FnMut(usize) -> Result<Vec<f64>, Status>,
) -> Result<(usize, usize, Vec<f64>), Status> {
    let (w, h) = (pixels.min(side).max(1), lines.min(side).max(1));
    let mut sums = vec![(0.0, 0u32); w * h];
    for l in 0..lines {
        let row = l * h / lines.max(1);
        for (p, v) in line(l)?.into_iter().enumerate().take(pixels) {
            if v.is_finite() {
                let cell = &mut sums[row * w + p * w / pixels];
                cell.0 += v;
                cell.1 += 1;
            }
        }
    }
    let means = sums
        .into_iter()
        .map(|(sum, n)| if n > 0 { sum / f64::from(n) } else { f64::NAN })
        .collect();
    Ok((w, h, means))
}

/// Block means scaled to 0..=255 between their lowest and highest (NaN: 0).
fn quantized(id: &str, (w, h, means): (usize, usize, Vec<f64>)) -> pb::FramePreview {
    let (lo, hi) = means
        .iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (0.0, 0.0) };
    let span = hi - lo;
    let trace = means
        .iter()
        .map(|&v| {
            if v.is_finite() && span > 0.0 {
                (255.0 * (v - lo) / span).round().clamp(0.0, 255.0) as u8
            } else {
                0
            }
        })
        .collect();
    pb::FramePreview {
        id: id.to_owned(),
        pixels: w as u32,
        lines: h as u32,
        trace,
        min_um: lo,
        max_um: hi,
    }
}

/// Sends the lines of frame job `job_id`: `so_far` first, then live ones in order,
/// until the last line; an error when the job ends without completing its frame.
async fn follow_frame(
    tx: mpsc::Sender<Result<pb::FrameLine, Status>>,
    device: DeviceHandle,
    job_id: String,
    so_far: Vec<Arc<FrameLine>>,
    mut lines: broadcast::Receiver<Arc<FrameLine>>,
    mut events: broadcast::Receiver<DeviceEvent>,
    metrics: Arc<Metrics>,
) {
    let mut next = 0u32;
    for line in &so_far {
        if tx.send(Ok(line.as_ref().into())).await.is_err() {
            return;
        }
        next = line.line + 1;
        if next == line.lines {
            return;
        }
    }
    // Set once the job ended well: its lines are all in the buffer, drain them.
    let mut draining = false;
    // The job may have ended between the caller's look and the subscription: then its
    // JobEnded is not coming; look at the job itself once.
    if let Some(job) = device.job(&job_id).filter(|j| j.state.is_final()) {
        if job.state == JobState::Done {
            draining = true;
        } else {
            let why = job.error.unwrap_or_default();
            let _ = tx
                .send(Err(Status::aborted(format!(
                    "the frame job ended before the frame was complete: {why}"
                ))))
                .await;
            return;
        }
    }
    loop {
        tokio::select! {
            line = lines.recv() => match line {
                Ok(line) if line.job_id == job_id && line.line == next => {
                    if tx.send(Ok(line.as_ref().into())).await.is_err() {
                        return;
                    }
                    next += 1;
                    if next == line.lines {
                        return;
                    }
                }
                Ok(_) => {}
                Err(broadcast::error::RecvError::Lagged(n)) => {
                    metrics.lagged(StreamKind::Frame, n);
                    let _ = tx.send(Err(Status::data_loss(format!("this reader fell {n} lines behind; read the frame with GetFrame")))).await;
                    return;
                }
                Err(broadcast::error::RecvError::Closed) => return,
            },
            event = events.recv(), if !draining => {
                // On a lag the JobEnded may be among the missed: ask for the job itself.
                let ended = match event {
                    Ok(e) if e.kind == EventKind::JobEnded => e.status.job.clone().filter(|j| j.id == job_id),
                    Ok(_) => None,
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        metrics.lagged(StreamKind::Frame, n);
                        device.job(&job_id).filter(|j| j.state.is_final())
                    }
                    Err(broadcast::error::RecvError::Closed) => return,
                };
                if let Some(job) = ended {
                    if job.state == JobState::Done {
                        draining = true;
                    } else {
                        let why = job.error.unwrap_or_default();
                        let _ = tx.send(Err(Status::aborted(format!("the frame job ended before the frame was complete: {why}")))).await;
                        return;
                    }
                }
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 6 × 6 image `v = x + 10·y`, read line by line.
    fn ramp(line: usize) -> Result<Vec<f64>, Status> {
        Ok((0..6).map(|x| x as f64 + 10.0 * line as f64).collect())
    }

    #[test]
    fn block_means_average_each_block_of_a_known_image() {
        // 3 × 3 blocks of 2 × 2: the mean of x + 10·y over x ∈ {2i, 2i+1}, y ∈ {2j, 2j+1}.
        let (w, h, means) = block_means(6, 6, 3, ramp).unwrap();
        assert_eq!((w, h), (3, 3));
        for j in 0..3 {
            for i in 0..3 {
                let want = (2 * i) as f64 + 0.5 + 10.0 * ((2 * j) as f64 + 0.5);
                assert_eq!(means[j * 3 + i], want, "block ({i}, {j})");
            }
        }
        // A side beyond the image keeps it as it is.
        let (w, h, means) = block_means(6, 6, 128, ramp).unwrap();
        assert_eq!((w, h), (6, 6));
        assert_eq!(
            means,
            (0..6).flat_map(|l| ramp(l).unwrap()).collect::<Vec<_>>()
        );
        // Uneven blocks: 6 pixels into 4 take 2, 1, 2, 1 (pixel p to block ⌊4p/6⌋).
        let (w, _, means) = block_means(6, 1, 4, ramp).unwrap();
        assert_eq!(w, 4);
        assert_eq!(&means[..4], &[0.5, 2.0, 3.5, 5.0]);
    }

    #[test]
    fn a_block_without_finite_pixels_is_nan_and_scales_to_zero() {
        let line = |_| Ok(vec![f64::NAN, f64::NAN, 1.0, 3.0]);
        let (w, h, means) = block_means(4, 1, 2, line).unwrap();
        assert_eq!((w, h), (2, 1));
        assert!(means[0].is_nan());
        assert_eq!(means[1], 2.0);
        let p = quantized("f", (w, h, means));
        assert_eq!(p.trace, vec![0, 0]);
        assert_eq!((p.min_um, p.max_um), (2.0, 2.0), "flat: min = max");
    }

    #[test]
    fn the_lowest_block_is_0_the_highest_255_linear_between() {
        let p = quantized("f", (4, 1, vec![-1.0, 0.0, 0.5, 1.0]));
        assert_eq!(p.trace, vec![0, 128, 191, 255]);
        assert_eq!((p.min_um, p.max_um), (-1.0, 1.0));
        assert_eq!((p.pixels, p.lines), (4, 1));
    }
}
