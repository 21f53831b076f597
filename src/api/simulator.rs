//! `postfit.v1.SimulatorService`: faults, drift, simulated time and ground truth.
//! Served only when the device is the simulator.

use tonic::{Request, Response, Status};

use std::sync::Arc;

use super::convert::SimFaultArg;
use super::lease::Leases;
use super::pb;
use super::pb::simulator_service_server::SimulatorService;
use crate::device::{Command, DeviceHandle};

/// The simulator service.
#[derive(Debug, Clone)]
pub struct SimulatorApi {
    /// The device (a simulator).
    device: DeviceHandle,
    /// The control lease: simulator commands change the scanner too.
    leases: Arc<Leases>,
}

impl SimulatorApi {
    /// The service over a simulator `device`.
    pub fn new(device: DeviceHandle, leases: Arc<Leases>) -> Self {
        Self { device, leases }
    }
}

#[tonic::async_trait]
impl SimulatorService for SimulatorApi {
    async fn inject_fault(
        &self,
        request: Request<pb::InjectFaultRequest>,
    ) -> Result<Response<pb::InjectFaultResponse>, Status> {
        let r = request.into_inner();
        self.leases.check(&r.lease_id)?;
        let SimFaultArg(fault) = SimFaultArg::try_from(r.fault)?;
        let at = super::convert::at_phase(&r.at_phase)?;
        let fault = self
            .device
            .request(|reply| Command::InjectFault { fault, at, reply })
            .await?;
        Ok(Response::new(pb::InjectFaultResponse {
            fault: pb::SimFault::from(fault) as i32,
        }))
    }

    async fn set_drift(
        &self,
        request: Request<pb::SetDriftRequest>,
    ) -> Result<Response<pb::SetDriftResponse>, Status> {
        let r = request.into_inner();
        self.leases.check(&r.lease_id)?;
        let enabled = r.enabled;
        let enabled = self
            .device
            .request(|reply| Command::SetDrift(enabled, reply))
            .await?;
        Ok(Response::new(pb::SetDriftResponse { enabled }))
    }

    async fn advance_clock(
        &self,
        request: Request<pb::AdvanceClockRequest>,
    ) -> Result<Response<pb::AdvanceClockResponse>, Status> {
        let r = request.into_inner();
        self.leases.check(&r.lease_id)?;
        let seconds = r.seconds;
        let device_time_s = self
            .device
            .request(|reply| Command::AdvanceClock(seconds, reply))
            .await?;
        Ok(Response::new(pb::AdvanceClockResponse { device_time_s }))
    }

    async fn get_frame_truth(
        &self,
        request: Request<pb::GetFrameTruthRequest>,
    ) -> Result<Response<pb::FrameTruth>, Status> {
        let connection = super::connections::ConnectionHandle::of(&request);
        let id = request.into_inner().id;
        super::error::id_arg("id", &id)?;
        let meta = self
            .device
            .frame_index()
            .get(&id)
            .ok_or_else(|| Status::not_found(format!("no frame {id}")))?;
        // The true positions are as many numbers as the pixels: reserved before they
        // are read, held until the answer is sent.
        let reservation = connection
            .map(|c| c.reserve(super::scanner::pixel_answer_bytes(&meta)))
            .transpose()?;
        let store = self.device.store().clone();
        let read_id = id.clone();
        let truth = super::scanner::blocking(move || {
            // A missing or damaged truth image is DATA_LOSS naming the file.
            Ok(crate::acquisition::truth::read_truth(&store, &read_id)?)
        })
        .await?;
        let truth = truth.ok_or_else(|| {
            Status::not_found(format!(
                "frame {id} has no ground truth (not taken by the simulator)"
            ))
        })?;
        let mut response = Response::new(pb::FrameTruth {
            frame_id: id,
            metrics: meta
                .truth
                .as_ref()
                .map(|m| super::convert::truth(m, meta.fidelity.as_ref())),
            trace_x_um: truth.trace_x_um,
            retrace_x_um: truth.retrace_x_um,
            pixels: meta.pixels,
            lines: meta.lines,
        });
        if let Some(reservation) = reservation {
            response.extensions_mut().insert(reservation);
        }
        Ok(response)
    }
}
