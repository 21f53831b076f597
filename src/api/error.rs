//! Domain errors to gRPC statuses, in one place and exhaustively (no `_` arm: a new
//! error variant must be given a code here).

use tonic::{Code, Status};

use crate::device::DeviceError;

impl From<DeviceError> for Status {
    fn from(e: DeviceError) -> Self {
        let code = match &e {
            DeviceError::Busy { .. } => Code::FailedPrecondition,
            DeviceError::Saving { .. } => Code::FailedPrecondition,
            DeviceError::Setting(_) => Code::InvalidArgument,
            DeviceError::InvalidFit(_) => Code::InvalidArgument,
            DeviceError::FitOutOfRange(_) => Code::OutOfRange,
            DeviceError::NoFit => Code::FailedPrecondition,
            DeviceError::FitLocked => Code::FailedPrecondition,
            DeviceError::Faulted(_) => Code::FailedPrecondition,
            DeviceError::Critical(_) => Code::Unavailable,
            DeviceError::UnknownJob(_) => Code::NotFound,
            DeviceError::UnknownPrescan(_) => Code::NotFound,
            DeviceError::NotSimulator => Code::Unimplemented,
            DeviceError::NotVirtualClock => Code::FailedPrecondition,
            DeviceError::Argument { .. } => Code::InvalidArgument,
            DeviceError::Unavailable => Code::Unavailable,
        };
        Status::new(code, e.to_string())
    }
}

impl From<crate::acquisition::StoreError> for Status {
    fn from(e: crate::acquisition::StoreError) -> Self {
        Status::internal(format!("frame store: {e}"))
    }
}
