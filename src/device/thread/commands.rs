//! The commands the device thread answers: while idle (where jobs start) and from
//! between a job's blocks (where most are refused as busy, and a cancel is taken).

use super::super::phase::{Phase, PhaseKind, PhaseTrigger};
use super::super::{
    ClockKind, DeviceError, EventKind, JobInfo, JobKind, ScannerState, Severity, SimFault,
};
use super::Device;
use super::handle::Command;
use postfit_core::scan::{ScanSettings, ScanSettingsPatch};

impl Device {
    /// Answers a command while no job runs; starts jobs.
    pub(super) fn handle_idle(&mut self, command: Command) {
        match command {
            Command::StartPrescan(reply) => self.start_job(JobKind::Prescan, None, reply),
            Command::StartFrame(reply) => self.start_job(JobKind::Frame, None, reply),
            Command::StartFrameIn(mode, reply) => self.start_job(JobKind::Frame, Some(mode), reply),
            Command::CancelJob(id, reply) => {
                let _ = reply.send(self.finished_job(&id));
            }
            Command::SetFit {
                forward,
                backward,
                lock,
                reply,
            } => {
                let _ = reply.send(self.set_fit(forward, backward, lock));
            }
            Command::UpdateSettings(patch, reply) => {
                let _ = reply.send(self.update_settings(&patch));
            }
            Command::InjectFault { fault, at, reply } => {
                let _ = reply.send(self.inject_fault(fault, at));
            }
            Command::SetDrift(on, reply) => {
                let _ = reply.send(self.set_drift(on));
            }
            Command::AdvanceClock(seconds, reply) => {
                let _ = reply.send(self.advance_clock(seconds));
            }
            Command::ClearFault(reply) => {
                let _ = reply.send(self.clear_fault());
            }
        }
    }

    /// Answers a command while a job runs (from between blocks).
    pub(super) fn handle_busy(&mut self, command: Command) {
        let busy = || DeviceError::Busy {
            job_id: self.job_id(),
        };
        match command {
            Command::StartPrescan(reply)
            | Command::StartFrame(reply)
            | Command::StartFrameIn(_, reply) => {
                let refusal = match &self.saving.frame_id {
                    Some(frame_id) => DeviceError::Saving {
                        job_id: self.job_id(),
                        frame_id: frame_id.clone(),
                    },
                    None => busy(),
                };
                let _ = reply.send(Err(refusal));
            }
            Command::CancelJob(id, reply) => match &self.run.job {
                Some(job) if job.id == id && self.saving.frame_id.is_some() => {
                    // The frame is acquired in full: it is kept, not thrown away.
                    tracing::info!("cancel of a job that is saving its frame: the save goes on");
                    let _ = reply.send(Ok(job.clone()));
                }
                Some(job) if job.id == id => {
                    self.run.cancel = true;
                    let mut info = job.clone();
                    info.phase = Phase::Cancelling;
                    let _ = reply.send(Ok(info));
                }
                _ => {
                    let _ = reply.send(self.finished_job(&id));
                }
            },
            Command::SetFit { reply, .. } => {
                let _ = reply.send(Err(busy()));
            }
            Command::UpdateSettings(_, reply) => {
                let _ = reply.send(Err(busy()));
            }
            Command::InjectFault { fault, at, reply } => {
                let _ = reply.send(self.inject_fault(fault, at));
            }
            Command::SetDrift(on, reply) => {
                let _ = reply.send(self.set_drift(on));
            }
            Command::AdvanceClock(_, reply) => {
                let _ = reply.send(Err(if self.config.clock != ClockKind::Virtual {
                    DeviceError::NotVirtualClock
                } else {
                    busy()
                }));
            }
            Command::ClearFault(reply) => {
                let _ = reply.send(Err(busy()));
            }
        }
    }

    /// ClearFault: a WARNING or ERROR fault goes; a CRITICAL one cannot.
    fn clear_fault(&mut self) -> Result<(), DeviceError> {
        match &self.health.fault {
            None => Ok(()),
            Some(f) if f.severity == Severity::Critical => {
                Err(DeviceError::Critical(f.reason.clone()))
            }
            Some(f) => {
                tracing::info!(reason = %f.reason, "fault cleared by a client");
                self.health.fault = None;
                self.health.state = ScannerState::Idle;
                self.publish(EventKind::StateChanged, None);
                Ok(())
            }
        }
    }

    /// Fires a simulator fault armed for `phase`, as a job enters it.
    pub(super) fn strike_armed(&mut self, phase: Phase) {
        if self
            .run
            .armed
            .as_ref()
            .is_some_and(|(_, at)| at.matches(phase))
        {
            let Some((fault, _)) = self.run.armed.take() else {
                return;
            };
            if let Some(sim) = self.io.scanner().simulator() {
                tracing::warn!(?fault, %phase, "armed simulator fault strikes");
                sim.inject_fault(fault);
            }
        }
    }

    /// Fires a fault armed for the `index`-th (1-based) of `of` counted steps of
    /// `kind` that the phase does not show (`prescan i`: a prescan's line).
    pub(in crate::device) fn strike_armed_counted(&mut self, kind: PhaseKind, index: u32, of: u32) {
        if self
            .run
            .armed
            .as_ref()
            .is_some_and(|(_, at)| at.matches_counted(kind, index, of))
        {
            let Some((fault, at)) = self.run.armed.take() else {
                return;
            };
            if let Some(sim) = self.io.scanner().simulator() {
                tracing::warn!(?fault, %at, "armed simulator fault strikes");
                sim.inject_fault(fault);
            }
        }
    }

    fn finished_job(&self, id: &str) -> Result<JobInfo, DeviceError> {
        self.publisher
            .job(id)
            .ok_or_else(|| DeviceError::UnknownJob(id.into()))
    }

    fn update_settings(&mut self, patch: &ScanSettingsPatch) -> Result<ScanSettings, DeviceError> {
        let next = patch.apply(&self.scheme.settings);
        next.validate(&self.limits)?;
        if next != self.scheme.settings {
            self.scheme.settings = next;
            self.publish(EventKind::SettingsChanged, None);
        }
        Ok(self.scheme.settings.clone())
    }

    /// `NotSimulator` unless the scanner is one.
    fn simulator_only(&mut self) -> Result<(), DeviceError> {
        self.io
            .scanner()
            .simulator()
            .map(|_| ())
            .ok_or(DeviceError::NotSimulator)
    }

    /// InjectFault: now (`at` is `None`), or armed for a phase.
    pub(super) fn inject_fault(
        &mut self,
        fault: SimFault,
        at: Option<PhaseTrigger>,
    ) -> Result<SimFault, DeviceError> {
        let sim = self
            .io
            .scanner()
            .simulator()
            .ok_or(DeviceError::NotSimulator)?;
        match at {
            None => {
                sim.inject_fault(fault);
                tracing::warn!(?fault, "simulator fault injected");
                let now = sim.fault();
                self.run.armed = None;
                Ok(now)
            }
            Some(at) => {
                tracing::warn!(?fault, %at, "simulator fault armed");
                let now = sim.fault();
                self.run.armed = Some((fault, at));
                Ok(now)
            }
        }
    }

    /// SetDrift.
    pub(super) fn set_drift(&mut self, on: bool) -> Result<bool, DeviceError> {
        let sim = self
            .io
            .scanner()
            .simulator()
            .ok_or(DeviceError::NotSimulator)?;
        sim.set_drift(on);
        Ok(sim.drift_enabled())
    }

    /// AdvanceClock, while idle on the virtual clock.
    fn advance_clock(&mut self, seconds: f64) -> Result<f64, DeviceError> {
        if self.config.clock != ClockKind::Virtual {
            return Err(DeviceError::NotVirtualClock);
        }
        if !(seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0) {
            return Err(DeviceError::Argument {
                field: "seconds",
                message: format!("{seconds} is not in (0, 86400]"),
            });
        }
        self.simulator_only()?;
        if let Err(e) = self.io.idle(seconds) {
            self.hardware_fault_idle(&e);
        }
        self.publish_quiet();
        Ok(self.io.time_s())
    }
}
