//! ListFrames' pages (AIP-158): the size a request asks for, and the page token.
//!
//! A token names the last frame its page served (frames are listed newest first and
//! their numbers only grow), so the next page is the frames numbered below it:
//! a frame saved between two pages is newer than all of them and moves none of
//! them. The token is that frame's id behind a version, hex-encoded: opaque to
//! clients, checked strictly when it comes back, and never echoed in full.

use std::time::SystemTime;

use postfit_core::scan::DriveMode;
use tonic::Status;

use super::convert;
use super::error::quoted;
use super::pb;
use crate::acquisition::store::frame_number;
use crate::records::FrameMeta;

/// Frames in a page when the request gives no size.
pub const DEFAULT_PAGE_SIZE: usize = 50;

/// Most frames in a page: a larger `page_size` is taken as this. A listed frame (no
/// per-line arrays) is about 0.9 KB whatever its lines, a few KB with long warnings,
/// so a full page stays within the 4 MiB a gRPC client receives by default.
pub const MAX_PAGE_SIZE: usize = 1000;

/// Longest page token looked at, bytes; the daemon's own are 30 for six-digit
/// frame numbers.
const MAX_TOKEN_BYTES: usize = 64;

/// What a token's text begins with: the version of its format.
const TOKEN_VERSION: &str = "v1/";

/// The page size of a request: `page_size`, or the deprecated `limit` when
/// `page_size` is 0 (so `limit` is ignored when both are given), or
/// [`DEFAULT_PAGE_SIZE`] when both are 0; at most [`MAX_PAGE_SIZE`].
///
/// # Errors
/// INVALID_ARGUMENT for a negative `page_size`.
pub fn page_size(page_size: i32, limit: u32) -> Result<usize, Status> {
    let asked = match (page_size, limit) {
        (n, _) if n < 0 => {
            return Err(Status::invalid_argument(format!(
                "page_size: {n} is negative; give 0 for the default ({DEFAULT_PAGE_SIZE}) or up to {MAX_PAGE_SIZE}"
            )));
        }
        (0, 0) => DEFAULT_PAGE_SIZE,
        (0, limit) => limit as usize,
        (n, _) => n as usize,
    };
    Ok(asked.min(MAX_PAGE_SIZE))
}

/// The token of the page that follows one whose last (oldest) frame is `last_id`.
pub fn next_page_token(last_id: &str) -> String {
    format!("{TOKEN_VERSION}{last_id}")
        .bytes()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Where a request's page begins: `None` for the first page (an empty token), else
/// the number of the frame the previous page ended with (the page holds the frames
/// numbered below it).
///
/// # Errors
/// INVALID_ARGUMENT for a token that [`next_page_token`] did not make, quoting at
/// most its start.
pub fn page_start(token: &str) -> Result<Option<u64>, Status> {
    if token.is_empty() {
        return Ok(None);
    }
    if token.len() > MAX_TOKEN_BYTES {
        return Err(Status::invalid_argument(format!(
            "page_token: {} bytes long, where ListFrames' page tokens are at most {MAX_TOKEN_BYTES} (it begins {}); pass back a next_page_token as it came, or none for the first page",
            token.len(),
            quoted(token)
        )));
    }
    decode(token).ok_or_else(|| {
        Status::invalid_argument(format!(
            "page_token: {} is not a page token of ListFrames; pass back a next_page_token as it came, or none for the first page",
            quoted(token)
        ))
    })
}

/// Which frames a listing holds: ListFramesRequest's drive mode and time window.
#[derive(Debug, Clone, Copy, Default)]
pub struct Filter {
    mode: Option<DriveMode>,
    after: Option<SystemTime>,
    before: Option<SystemTime>,
}

impl Filter {
    /// The filter a request asks for.
    ///
    /// # Errors
    /// INVALID_ARGUMENT for a drive mode that is not one, a timestamp out of range,
    /// or `created_before` not after `created_after`.
    pub fn of(r: &pb::ListFramesRequest) -> Result<Self, Status> {
        // google.protobuf.Timestamp's own range: 0001-01-01 to 9999-12-31, with
        // nanos in [0, 10⁹).
        let time = |t: &Option<prost_types::Timestamp>, field: &str| {
            t.map(|t| {
                let valid = (-62_135_596_800..=253_402_300_799).contains(&t.seconds)
                    && (0..1_000_000_000).contains(&t.nanos);
                valid
                    .then(|| SystemTime::try_from(t).ok())
                    .flatten()
                    .ok_or_else(|| {
                        Status::invalid_argument(format!(
                            "{field}: seconds {} and nanos {} are not a timestamp (years 1 to 9999, nanos 0 to 999999999)",
                            t.seconds, t.nanos
                        ))
                    })
            })
            .transpose()
        };
        let filter = Self {
            mode: convert::drive_mode_from(r.drive_mode, "drive_mode")?,
            after: time(&r.created_after, "created_after")?,
            before: time(&r.created_before, "created_before")?,
        };
        if let (Some(after), Some(before)) = (&r.created_after, &r.created_before)
            && filter.before <= filter.after
        {
            return Err(Status::invalid_argument(format!(
                "created_before ({before}) is not after created_after ({after}): no frame could match"
            )));
        }
        Ok(filter)
    }

    /// Whether the listing holds this frame.
    pub fn keeps(&self, meta: &FrameMeta) -> bool {
        self.mode
            .is_none_or(|mode| meta.settings.drive_mode == mode)
            && self.after.is_none_or(|after| meta.created_at >= after)
            && self.before.is_none_or(|before| meta.created_at < before)
    }
}

/// The frame number in a token, if it is exactly what [`next_page_token`] makes.
fn decode(token: &str) -> Option<Option<u64>> {
    let hex = token.as_bytes();
    if !hex.len().is_multiple_of(2) {
        return None;
    }
    let digit = |b: u8| match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        _ => None,
    };
    let bytes: Vec<u8> = hex
        .chunks_exact(2)
        .map(|pair| Some(digit(pair[0])? << 4 | digit(pair[1])?))
        .collect::<Option<_>>()?;
    let text = std::str::from_utf8(&bytes).ok()?;
    let id = text.strip_prefix(TOKEN_VERSION)?;
    frame_number(id).map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    #[test]
    fn the_page_size_defaults_caps_and_refuses_a_negative_one() {
        assert_eq!(page_size(0, 0).unwrap(), DEFAULT_PAGE_SIZE);
        assert_eq!(page_size(7, 0).unwrap(), 7);
        assert_eq!(page_size(MAX_PAGE_SIZE as i32, 0).unwrap(), MAX_PAGE_SIZE);
        assert_eq!(page_size(i32::MAX, 0).unwrap(), MAX_PAGE_SIZE);
        // The deprecated limit: used only when page_size is 0, capped alike.
        assert_eq!(page_size(0, 3).unwrap(), 3);
        assert_eq!(page_size(0, u32::MAX).unwrap(), MAX_PAGE_SIZE);
        assert_eq!(page_size(5, 3).unwrap(), 5);
        for bad in [-1, i32::MIN] {
            let e = page_size(bad, 3).unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument);
            assert!(e.message().starts_with("page_size:"), "{}", e.message());
        }
    }

    #[test]
    fn a_token_comes_back_as_the_frame_it_names() {
        assert_eq!(page_start("").unwrap(), None);
        for (id, number) in [
            ("frame-000001", 1),
            ("frame-123456", 123_456),
            ("frame-1234567", 1_234_567),
        ] {
            let token = next_page_token(id);
            assert!(!token.contains("frame"), "opaque: {token}");
            assert!(token.len() <= MAX_TOKEN_BYTES, "{token}");
            assert_eq!(page_start(&token).unwrap(), Some(number), "{token}");
        }
    }

    #[test]
    fn a_token_the_daemon_did_not_make_is_refused_without_being_echoed() {
        let good = next_page_token("frame-000042");
        let hex = |text: &str| text.bytes().map(|b| format!("{b:02x}")).collect::<String>();
        let long = "ab".repeat(20_000);
        for bad in [
            "frame-000042".to_string(),
            "garbage".into(),
            good.to_uppercase(),
            good[1..].into(),
            format!("{good}00"),
            hex("v2/frame-000042"),
            hex("v1/frame-42"),
            hex("v1/frame-000042/.."),
            hex("v1/job-000042"),
            "\u{202e}\n\u{0}".into(),
            "é".repeat(3),
            long.clone(),
        ] {
            let e = page_start(&bad).unwrap_err();
            assert_eq!(e.code(), Code::InvalidArgument, "{bad:?}");
            assert!(e.message().starts_with("page_token: "), "{}", e.message());
            assert!(!e.message().contains('\n') && !e.message().contains('\u{202e}'));
            assert!(e.message().len() < 400, "{} bytes", e.message().len());
        }
        let e = page_start(&long).unwrap_err();
        assert!(e.message().contains("40000 bytes long"), "{}", e.message());
    }
}
