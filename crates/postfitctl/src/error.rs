//! What can stop a `postfitctl` command, the exit status of each, and the one line on
//! stderr that tells a person what happened.

use std::path::PathBuf;

use postfit_proto as pb;

/// Exit status of a usage error (clap's, or a bad `--addr`/`--token`); clap's own 2
/// would collide with gRPC's UNKNOWN.
pub const EXIT_USAGE: u8 = 64;
/// Exit status for an input file whose content is not what was expected.
pub const EXIT_DATA: u8 = 65;
/// Exit status for a local file that could not be read or written.
pub const EXIT_IO: u8 = 74;
/// Exit status when a watched job FAILED.
pub const EXIT_JOB_FAILED: u8 = 10;
/// Exit status when a watched job was CANCELLED (gRPC's CANCELLED).
pub const EXIT_JOB_CANCELLED: u8 = 1;
/// Exit status when Ctrl-C stopped watching a job that goes on (128 + SIGINT).
pub const EXIT_INTERRUPTED: u8 = 130;

/// Why a command did not succeed.
#[derive(Debug, thiserror::Error)]
pub enum CtlError {
    /// A call answered with an error status.
    #[error("{}: {}", code_name(.0.code()), rpc_message(.0))]
    Rpc(Box<tonic::Status>),
    /// The daemon could not be reached at all, or what answered is not its gRPC API.
    #[error("unavailable: cannot connect to {addr} ({reason}); {}", match hint {
        Some(hint) => hint.as_str(),
        None => "is postfitd running there? start it with `postfitd`, or point --addr / \
                 POSTFIT_ADDR at it",
    })]
    Connect {
        /// The address tried.
        addr: String,
        /// What the transport said.
        reason: String,
        /// What to do, when the reason tells (TLS on one side only, an untrusted
        /// certificate, the metrics port).
        hint: Option<String>,
    },
    /// A flag's value is unusable (an address, a token).
    #[error("usage: {0}")]
    Usage(String),
    /// An input file does not hold what it should.
    #[error("{}: {message}", path.display())]
    Data {
        /// The file.
        path: PathBuf,
        /// What is wrong in it.
        message: String,
    },
    /// A local file could not be read or written.
    #[error("{}: {message}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A watched job ended FAILED.
    #[error("job {} failed: {}{}", .0.id, .0.error, kept_prescan(&.0.prescan_id))]
    JobFailed(Box<pb::Job>),
    /// A watched job ended CANCELLED.
    #[error("job {} was cancelled{}", .0.id, if .0.error.is_empty() { String::new() } else { format!(": {}", .0.error) })]
    JobCancelled(Box<pb::Job>),
    /// Standard output was closed (e.g. `postfitctl watch | head`): stop quietly.
    #[error("standard output closed")]
    StdoutClosed,
    /// Ctrl-C stopped the watching; the job goes on.
    #[error(
        "stopped watching; job {0} goes on in the daemon (`postfitctl job get {0}` to see it, \
         `postfitctl job cancel {0}` to stop it)"
    )]
    Interrupted(String),
}

/// Where a failed job's prescan (kept with its failure) is read, if it ran one.
fn kept_prescan(id: &str) -> String {
    if id.is_empty() {
        String::new()
    } else {
        format!(" (its prescan {id} is kept: postfitctl fit prescan {id})")
    }
}

impl CtlError {
    /// The process exit status for this error (see `postfitctl --help`).
    pub fn exit_code(&self) -> u8 {
        match self {
            // tonic::Code is 0..=16, so the cast cannot truncate.
            Self::Rpc(status) => status.code() as u8,
            Self::Connect { .. } => tonic::Code::Unavailable as u8,
            Self::Usage(_) => EXIT_USAGE,
            Self::Data { .. } => EXIT_DATA,
            Self::Io { .. } => EXIT_IO,
            Self::JobFailed(_) => EXIT_JOB_FAILED,
            Self::JobCancelled(_) => EXIT_JOB_CANCELLED,
            Self::Interrupted(_) => EXIT_INTERRUPTED,
            Self::StdoutClosed => 0,
        }
    }

    /// The error as one line: newlines in server messages are folded into spaces.
    pub fn one_line(&self) -> String {
        let text = self.to_string();
        text.split_whitespace().collect::<Vec<_>>().join(" ")
    }

    /// A local I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        Self::Io {
            path: path.into(),
            message: e.to_string(),
        }
    }
}

impl From<tonic::Status> for CtlError {
    fn from(status: tonic::Status) -> Self {
        Self::Rpc(Box::new(status))
    }
}

/// The gRPC name of a code in words, lower case: `not found`, `invalid argument`.
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code;
    match code {
        Code::Ok => "ok",
        Code::Cancelled => "cancelled",
        Code::Unknown => "unknown",
        Code::InvalidArgument => "invalid argument",
        Code::DeadlineExceeded => "deadline exceeded",
        Code::NotFound => "not found",
        Code::AlreadyExists => "already exists",
        Code::PermissionDenied => "permission denied",
        Code::ResourceExhausted => "resource exhausted",
        Code::FailedPrecondition => "failed precondition",
        Code::Aborted => "aborted",
        Code::OutOfRange => "out of range",
        Code::Unimplemented => "unimplemented",
        Code::Internal => "internal",
        Code::Unavailable => "unavailable",
        Code::DataLoss => "data loss",
        Code::Unauthenticated => "unauthenticated",
    }
}

/// What an error status says; a call the daemon does not serve at all says nothing
/// (tonic's own answer), so it is said here.
fn rpc_message(status: &tonic::Status) -> String {
    if status.code() == tonic::Code::Unimplemented && status.message().is_empty() {
        return "the daemon does not serve this call: the simulator's calls (`postfitctl sim …`) are served only when its scanner is the in-process simulator (device.kind = \"simulator\"), and an older postfitd may lack a newer call".into();
    }
    status.message().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_call_the_daemon_does_not_serve_says_so() {
        let e = CtlError::from(tonic::Status::unimplemented(""));
        assert!(
            e.one_line()
                .starts_with("unimplemented: the daemon does not serve this call"),
            "{}",
            e.one_line()
        );
        let e = CtlError::from(tonic::Status::unimplemented("not yet"));
        assert_eq!(e.one_line(), "unimplemented: not yet");
    }

    #[test]
    fn rpc_errors_exit_with_their_code_and_name_it() {
        let e = CtlError::from(tonic::Status::not_found("no frame frame-x"));
        assert_eq!(e.exit_code(), 5);
        assert_eq!(e.one_line(), "not found: no frame frame-x");
        let e = CtlError::from(tonic::Status::invalid_argument("settings.pixels:\n 0"));
        assert_eq!(e.exit_code(), 3);
        assert_eq!(e.one_line(), "invalid argument: settings.pixels: 0");
    }

    #[test]
    fn job_outcomes_have_their_own_codes() {
        let job = pb::Job {
            id: "job-1".into(),
            error: "sensor dropout".into(),
            ..Default::default()
        };
        assert_eq!(CtlError::JobFailed(Box::new(job.clone())).exit_code(), 10);
        assert_eq!(
            CtlError::JobFailed(Box::new(job.clone())).one_line(),
            "job job-1 failed: sensor dropout"
        );
        assert_eq!(CtlError::JobCancelled(Box::new(job)).exit_code(), 1);
        assert_eq!(CtlError::Interrupted("job-1".into()).exit_code(), 130);
    }
}
