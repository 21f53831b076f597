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
            DeviceError::Stalled(_) => Code::Unavailable,
        };
        Status::new(code, e.to_string())
    }
}

/// A stored file as a client may see it: the frame's directory and the file's name,
/// never where the daemon keeps its data (`frame-000001/frame-000001-trace.gsf`).
fn shown(path: &std::path::Path) -> String {
    let mut parts: Vec<_> = path
        .components()
        .rev()
        .take(2)
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    parts.reverse();
    parts.join("/")
}

impl From<crate::acquisition::StoreError> for Status {
    /// A stored frame that cannot be read back is DATA_LOSS, naming the frame's file;
    /// a data directory that cannot be used is UNAVAILABLE with the operating system's
    /// reason. Neither shows the server's directories (the log has the full path).
    fn from(e: crate::acquisition::StoreError) -> Self {
        use crate::acquisition::StoreError as E;
        tracing::warn!(error = %e, "the frame store failed a request");
        match &e {
            E::BadGsf { path, error } => Status::data_loss(format!(
                "{} is damaged ({error}): the frame cannot be read; the daemon's log names the file",
                shown(path)
            )),
            E::Missing { path } => Status::data_loss(format!(
                "{} is missing: the frame is incomplete",
                shown(path)
            )),
            E::NotAFile { path, what } => Status::data_loss(format!(
                "{} is {what}, not a file the store wrote: the frame cannot be read; the daemon's log names the path",
                shown(path)
            )),
            E::Changed { path } => Status::data_loss(format!(
                "{} changed while it was being read (replaced or shortened): read it again",
                shown(path)
            )),
            E::Corrupt { path, error } => Status::data_loss(format!(
                "{} is not valid JSON ({error}): the frame's record is damaged",
                shown(path)
            )),
            E::Io {
                action,
                path,
                error,
            } => {
                // `action` ends with the object ("read frame frame-000001 from").
                Status::unavailable(format!(
                    "the frame store cannot be used: cannot {action} {}: {error}",
                    shown(path)
                ))
            }
            E::BadId { .. }
            | E::BadName { .. }
            | E::ChannelNames { .. }
            | E::Duplicate { .. }
            | E::Encode { .. } => Status::internal(format!("frame store: {e}")),
            E::Exists { id, .. } => {
                Status::internal(format!("frame store: frame {id} exists already"))
            }
        }
    }
}

/// Longest id (of a frame, job, prescan or lease) a request may carry, bytes. The
/// daemon's own ids are under 48; a longer one cannot name anything, and is refused
/// without being echoed (a 16 000-character id once came back inside a NOT_FOUND
/// message larger than grpcio's metadata limit).
pub const MAX_ID_BYTES: usize = 128;

/// Checks a request's id field `field`: at most [`MAX_ID_BYTES`], and no character
/// that does not show as itself ([`super::text`]); returns it.
///
/// # Errors
/// INVALID_ARGUMENT naming the field, quoting at most the id's start.
pub fn id_arg<'a>(field: &str, id: &'a str) -> Result<&'a str, Status> {
    if id.len() > MAX_ID_BYTES {
        return Err(Status::invalid_argument(format!(
            "{field}: {} bytes long, where ids are at most {MAX_ID_BYTES} (it begins {})",
            id.len(),
            quoted(id)
        )));
    }
    if let Some(which) = super::text::first_invisible(id) {
        return Err(Status::invalid_argument(format!(
            "{field}: holds {which}, which does not show as itself; ids are visible text"
        )));
    }
    Ok(id)
}

/// Most characters of client-supplied text quoted in an error or a log line.
pub const MAX_QUOTED_CHARS: usize = 48;

/// Client-supplied `text` as it may be quoted in an error or a log line: in double
/// quotes, control characters (and quotes and backslashes) escaped, cut after
/// [`MAX_QUOTED_CHARS`] characters with `…` and the total length.
pub fn quoted(text: &str) -> String {
    let count = text.chars().count();
    let head: String = text.chars().take(MAX_QUOTED_CHARS).collect();
    let escaped: String = head.chars().flat_map(char::escape_debug).collect();
    if count > MAX_QUOTED_CHARS {
        format!("\"{escaped}…\" ({count} characters)")
    } else {
        format!("\"{escaped}\"")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoted_text_is_escaped_and_cut() {
        assert_eq!(quoted("m\nFAKE \u{1b}[2J"), r#""m\nFAKE \u{1b}[2J""#);
        let long = "x".repeat(16_000);
        let q = quoted(&long);
        assert!(q.len() < 80, "{q}");
        assert!(q.ends_with("(16000 characters)"), "{q}");
    }

    #[test]
    fn ids_past_the_bound_or_with_control_characters_are_refused_without_an_echo() {
        assert_eq!(id_arg("id", "frame-000001").unwrap(), "frame-000001");
        let long = "f".repeat(16_000);
        let e = id_arg("id", &long).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().len() < 200, "{}", e.message());
        let e = id_arg("lease_id", "lease\n\u{1b}[2J").unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(!e.message().contains('\n'));
        assert!(e.message().starts_with("lease_id"));
        // Not echoed: an override would turn the rest of the message around.
        let e = id_arg("id", "frame-\u{202E}100000").unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(!e.message().contains('\u{202E}'), "{}", e.message());
        assert!(e.message().contains("U+202E"), "{}", e.message());
    }
}
