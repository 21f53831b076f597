//! The records the daemon keeps of its work: the fit in force (persisted as the last
//! good fit) and a stored frame's metadata (its JSON file). The device thread makes
//! them and the frame store writes and indexes them, so they live beside both rather
//! than in either: neither part imports the other's types for them.

use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use postfit_core::postfit::{Fit, ImageFidelity, OrderResidual, TruthMetrics};
use postfit_core::scan::ScanSettings;

/// Where a fit came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitSource {
    /// Fitted to a prescan.
    Prescan,
    /// Set by a client.
    Override,
}

/// The fit in force, with where it came from (persisted as the last good fit).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitRecord {
    /// The polynomials.
    pub fit: Fit,
    /// Where it came from.
    pub source: FitSource,
    /// Wall-clock time it was made.
    pub created_at: SystemTime,
    /// Device time it was made, s.
    pub created_device_s: f64,
    /// The prescan it was fitted to.
    pub prescan_id: Option<String>,
    /// The scan settings it belongs to.
    pub settings: ScanSettings,
    /// RMS residual against its prescan (zero for an override).
    pub residual: OrderResidual,
    /// Whether later frames keep it.
    pub locked: bool,
    /// Learning iterations it was refined by.
    pub refinements: usize,
    /// Restored from disk at start: made in an earlier session, on another device
    /// clock, so its age is unknown (an `if_older_than` policy refits).
    #[serde(default, skip_serializing)]
    pub restored: bool,
}

/// A stored frame's metadata (the frame's JSON file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    /// `frame-NNNNNN`.
    pub id: String,
    /// Wall-clock time it was completed.
    pub created_at: SystemTime,
    /// The scan settings.
    pub settings: ScanSettings,
    /// The fit that drove it: postfit frames have one, open- and closed-loop frames
    /// none.
    #[serde(default)]
    pub fit: Option<FitRecord>,
    /// The prescan run for it, if one was.
    pub prescan_id: Option<String>,
    /// Device time its first line started, s.
    pub started_device_s: f64,
    /// Device time it took, prescan included, s.
    pub duration_s: f64,
    /// Device time of its prescan + fit (+ refinement), s.
    pub prescan_duration_s: f64,
    /// Truth metrics (simulator only).
    pub truth: Option<TruthMetrics>,
    /// Fidelity against the ideal image of the sample (simulator only).
    #[serde(default)]
    pub fidelity: Option<ImageFidelity>,
    /// Per line, the monitored tracking error, % of the range (`None` for a line the
    /// sensor gave no reading on; empty when the sensor was not monitored).
    #[serde(default)]
    pub monitor_error_pct: Vec<Option<f64>>,
    /// RMS drive change between this frame's fit and the previous one, V.
    pub drift_since_previous_fit_v: Option<f64>,
    /// The frame's files.
    pub files: Vec<String>,
    /// Pixels per line.
    pub pixels: u32,
    /// Lines.
    pub lines: u32,
    /// The line rate actually served (a whole even number of samples per line), Hz;
    /// 0 in frames saved before it was recorded.
    #[serde(default)]
    pub served_line_rate_hz: f64,
    /// Warnings.
    pub warnings: Vec<String>,
}
