//! A simulated frame's ground truth on disk: the true x position at the centre of
//! every pixel, as two GSF images beside the frame's topography, and a small
//! `<id>-truth.json` (the truth metrics, the names of the two images).
//!
//! ```text
//! frame-000001-truth.json            {"metrics": …, "x_position_files": {…}}
//! frame-000001-truth-x-trace.gsf     true x of each trace pixel, m (f32)
//! frame-000001-truth-x-retrace.gsf   likewise for the retrace
//! ```
//!
//! A 1024 × 1024 frame's truth takes 8.4 MB so (two 4 MiB images) where the JSON
//! arrays it replaced took 49 MB (see BENCHMARKS.md). GSF stores 32-bit floats: a
//! position of up to 30 µm is rounded by at most 1 pm, far below the nanometres the
//! truth metrics report. Frames saved before keep their truth as JSON arrays
//! (`trace_x_um`, `retrace_x_um` in `<id>-truth.json`), and [`read_truth`] reads
//! both.

use serde_json::Value;

use super::store::{FrameStore, StoreError};

/// The extra JSON document of the truth: `<id>-truth.json`.
pub const TRUTH_EXTRA: &str = "truth";
/// The channel of the trace's true x positions: `<id>-truth-x-trace.gsf`.
pub const TRUTH_X_TRACE: &str = "truth-x-trace";
/// The channel of the retrace's true x positions: `<id>-truth-x-retrace.gsf`.
pub const TRUTH_X_RETRACE: &str = "truth-x-retrace";

/// A frame's true x positions, row-major (line 0 first), pixel 0 at the left, µm.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthPositions {
    /// Trace pixels.
    pub trace_x_um: Vec<f64>,
    /// Retrace pixels.
    pub retrace_x_um: Vec<f64>,
}

/// The small truth document of frame `id`: its metrics (as in the frame's metadata)
/// and the names of the two position images.
pub fn truth_document(id: &str, metrics: &Value) -> Value {
    serde_json::json!({
        "metrics": metrics,
        "x_position_files": {
            "trace": format!("{id}-{TRUTH_X_TRACE}.gsf"),
            "retrace": format!("{id}-{TRUTH_X_RETRACE}.gsf"),
            "units": "m",
        },
    })
}

/// The true x positions of frame `id`, or `None` if it has no truth (not taken by
/// the simulator, or no such frame). Reads the GSF images, or the JSON arrays of a
/// frame saved before they were introduced.
///
/// # Errors
///
/// [`StoreError::Corrupt`] for a truth document that is not valid JSON or whose
/// arrays are not numbers, [`StoreError::BadGsf`] for an unreadable image,
/// [`StoreError::Missing`] if the document names an image that is not there,
/// [`StoreError::Io`] if a file cannot be read.
pub fn read_truth(store: &FrameStore, id: &str) -> Result<Option<TruthPositions>, StoreError> {
    let Some(document) = store.read_extra(id, TRUTH_EXTRA)? else {
        return Ok(None);
    };
    let json_path = || {
        store
            .frames_dir()
            .join(id)
            .join(format!("{id}-{TRUTH_EXTRA}.json"))
    };
    if document.get("trace_x_um").is_some() {
        // Saved before the positions moved to GSF images.
        let array = |key: &str| -> Result<Vec<f64>, StoreError> {
            serde_json::from_value(document[key].clone()).map_err(|error| StoreError::Corrupt {
                path: json_path(),
                error,
            })
        };
        return Ok(Some(TruthPositions {
            trace_x_um: array("trace_x_um")?,
            retrace_x_um: array("retrace_x_um")?,
        }));
    }
    let channel = |name: &str| -> Result<Vec<f64>, StoreError> {
        let data = store
            .read_channel(id, name)?
            .ok_or_else(|| StoreError::Missing {
                path: store.frames_dir().join(id).join(format!("{id}-{name}.gsf")),
            })?;
        Ok(data.into_iter().map(|m| m * 1e6).collect())
    };
    Ok(Some(TruthPositions {
        trace_x_um: channel(TRUTH_X_TRACE)?,
        retrace_x_um: channel(TRUTH_X_RETRACE)?,
    }))
}
