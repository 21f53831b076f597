//! Scan settings: what a frame is asked to be (range, pixels, lines, line rate) and
//! how its drive is made (prescan cycles, fit order, refinement, refit policy).
//!
//! Parsed raw (serde, from the config file or a client), validated once into a
//! [`ScanSettings`] whose every field is in range; a [`ScanSettingsPatch`] changes
//! some fields of a valid settings and is validated as a whole.

use serde::{Deserialize, Serialize};

use crate::control::ScanLine;
use crate::postfit::{FitOptions, OrderChoice, PrescanSettings, RefineSettings};

/// How the fit order is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FitOrderMode {
    /// Always `fit_order`.
    Fixed,
    /// The lowest order within a tolerance of the order-5 drive.
    Auto,
}

/// When a frame first re-runs prescan + fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefitPolicy {
    /// Before every frame (the paper's scheme).
    BeforeEveryFrame,
    /// Never: frames use the fit in force.
    Never,
    /// When the fit in force is older than `refit_max_age_s` of device time.
    IfOlderThan,
}

/// How a frame drives the x scanner (the three images of the paper's Fig. 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveMode {
    /// Prescan with the high-gain PID, fit, then the fitted drive open-loop (the
    /// postfitting scheme): undistorted and sharp.
    #[default]
    Postfit,
    /// The regular scan: a linear triangle of drive, the position divided by the
    /// scanner's nominal sensitivity, no compensation: sharp but distorted.
    OpenLoop,
    /// The high-gain PID on the sensor throughout the image, as a closed-loop scanner
    /// images: undistorted but blurred by the sensor's noise.
    ClosedLoop,
}

impl DriveMode {
    /// The name used in the config file, the frame JSON and the metrics' labels.
    pub fn name(self) -> &'static str {
        match self {
            Self::Postfit => "postfit",
            Self::OpenLoop => "open_loop",
            Self::ClosedLoop => "closed_loop",
        }
    }

    /// Whether the sensor is fed back while imaging.
    pub fn feeds_back(self) -> bool {
        self == Self::ClosedLoop
    }
}

/// Valid scan settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScanSettings {
    /// Peak-to-peak length of the x scan (and y), µm.
    pub range_um: f64,
    /// Centre of the scan in x (the fast axis), µm.
    pub offset_um: f64,
    /// Centre of the image in y (the slow axis), µm: the lines run from
    /// `y_offset_um − range_um/2` to `y_offset_um + range_um/2`. It does not change
    /// the x scan line, so a fit made at one y offset drives any other.
    pub y_offset_um: f64,
    /// Pixels per line.
    pub pixels: u32,
    /// Lines per frame.
    pub lines: u32,
    /// Lines per second (trace + retrace per line).
    pub line_rate_hz: f64,
    /// Line periods of a prescan, the first dropped.
    pub prescan_cycles: u32,
    /// Fit order in fixed mode.
    pub fit_order: u32,
    /// Fixed or automatic order.
    pub fit_order_mode: FitOrderMode,
    /// Value continuity at the turnarounds.
    pub fit_continuous: bool,
    /// Most learning iterations after the fit: the refinement stops earlier once its
    /// error stops improving or reaches the sensor's noise floor (0: no refinement).
    pub refine_iterations: u32,
    /// When frames refit.
    pub refit_policy: RefitPolicy,
    /// For `if_older_than`: the oldest fit a frame may use, device seconds.
    pub refit_max_age_s: f64,
    /// Line periods before the first line of a frame.
    pub lead_in_cycles: u32,
    /// How frames drive the scanner.
    pub drive_mode: DriveMode,
    /// In the open-loop modes (postfit, open loop): read the sensor while imaging,
    /// never feeding it back sample by sample, to check each line's tracking and
    /// catch a drive that stops following (and, with `track_drift`, to correct the
    /// drift between lines). Off: the sensor is off while imaging (the paper's scheme).
    pub monitor_sensor: bool,
    /// A frame whose monitored tracking error exceeds this on a line, % of the range,
    /// gets a warning.
    pub monitor_max_error_pct: f64,
    /// In postfit mode with `monitor_sensor`: correct the slow drift (warm-up, creep)
    /// between lines by each line's monitored offset and slope per half, fed forward
    /// to the next lines, and on lines of 0.5 s and longer their common offset live
    /// within the line too ([`crate::postfit::drift`]); the drive's shape within a
    /// line stays the smooth fitted one.
    pub track_drift: bool,
}

impl Default for ScanSettings {
    fn default() -> Self {
        Self {
            range_um: 18.0,
            offset_um: 14.1,
            // The centre of the simulator's y stroke (and of any y axis driven
            // symmetrically about its rest, where the park leaves it).
            y_offset_um: 0.0,
            pixels: 256,
            lines: 256,
            line_rate_hz: 4.0,
            // The paper records 5; 3 (2 averaged) fit as well, and with refinement the
            // drive is the same (BENCHMARKS.md, the envelope): 2 lines less a frame.
            prescan_cycles: 3,
            // With refinement, order 5 beats the paper's 4 (BENCHMARKS.md, refine-sweep).
            fit_order: 5,
            fit_order_mode: FitOrderMode::Fixed,
            fit_continuous: true,
            // A maximum: most lines converge in 2 to 4 (BENCHMARKS.md, the envelope).
            refine_iterations: 8,
            refit_policy: RefitPolicy::BeforeEveryFrame,
            refit_max_age_s: 600.0,
            lead_in_cycles: 2,
            drive_mode: DriveMode::Postfit,
            monitor_sensor: true,
            monitor_max_error_pct: 1.0,
            track_drift: true,
        }
    }
}

/// A setting out of its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} = {value}: {expected}")]
pub struct SettingError {
    /// The setting's name, as in the config file and the API.
    pub field: &'static str,
    /// The value given, as text.
    pub value: String,
    /// What is allowed.
    pub expected: String,
}

/// A number as an error quotes it: very small or very large ones in exponent form
/// (`1e-300`, not 300 zeros), others as written.
pub fn shown_number(x: f64) -> String {
    if x.is_finite() && x != 0.0 && !(1e-3..1e6).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        x.to_string()
    }
}

/// Most pixels per line or lines per frame.
pub const MAX_PIXELS: u32 = 4096;
/// The smallest scan range, µm (10 nm): a tenth of the simulated sensor's noise, and
/// far below what a displacement-sensed scanner resolves. Smaller ranges are refused
/// rather than run (1e-300 µm once made the approach to the line endless).
pub const MIN_RANGE_UM: f64 = 0.01;
/// Memory a frame job holds per pixel while it acquires and saves: six f64 arrays
/// (trace, retrace, their true positions and their ideal images), the f32 GSF copies,
/// and the truth JSON text (≈ 48 bytes a pixel), bytes.
pub const FRAME_BYTES_PER_PIXEL: u64 = 6 * 8 + 2 * 4 + 48;
/// Bytes a pixel takes in a GetFrame answer with pixels (trace and retrace as f64).
pub const MESSAGE_BYTES_PER_PIXEL: u64 = 2 * 8;
/// The fastest line rate as a fraction of the scanner's resonance: a half line must
/// last at least 25 resonance periods, so that the ringing after a turnaround (decay
/// time Q/(π·f_r), 1.6 ms at the defaults) has died out over most of the line.
pub const MAX_LINE_RATE_PER_RESONANCE: f64 = 1.0 / 50.0;

/// What the hardware and the daemon allow a scan to be: the bounds that
/// [`ScanSettings::validate`] checks beyond each field's own range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Controller, DAC and ADC rate, Hz.
    pub sample_rate_hz: f64,
    /// The x positions the drive reaches, µm (lowest, highest).
    pub stroke_um: (f64, f64),
    /// The y positions the slow axis reaches, µm (lowest, highest).
    pub y_stroke_um: (f64, f64),
    /// The scanner's first resonance, Hz; 0 when unknown (no line-rate bound from it).
    pub resonance_hz: f64,
    /// Most pixels (pixels × lines) in one frame: the memory bound and the message
    /// limit, whichever is lower.
    pub max_frame_pixels: u64,
}

impl Limits {
    /// Limits for a scanner of `sample_rate_hz`, x and y strokes `stroke_um` and
    /// `y_stroke_um` and `resonance_hz`, with frames bounded by `max_frame_bytes` of
    /// memory and `max_message_bytes` a message.
    pub fn new(
        sample_rate_hz: f64,
        stroke_um: (f64, f64),
        y_stroke_um: (f64, f64),
        resonance_hz: f64,
        max_frame_bytes: u64,
        max_message_bytes: u64,
    ) -> Self {
        Self {
            sample_rate_hz,
            stroke_um,
            y_stroke_um,
            resonance_hz,
            max_frame_pixels: (max_frame_bytes / FRAME_BYTES_PER_PIXEL)
                .min(max_message_bytes / MESSAGE_BYTES_PER_PIXEL),
        }
    }

    /// The fastest line rate the resonance allows, Hz (infinite when unknown).
    pub fn max_line_rate_hz(&self) -> f64 {
        if self.resonance_hz > 0.0 {
            self.resonance_hz * MAX_LINE_RATE_PER_RESONANCE
        } else {
            f64::INFINITY
        }
    }
}
/// Most learning iterations.
pub const MAX_REFINE_ITERATIONS: u32 = 16;
/// Most prescan or lead-in cycles.
pub const MAX_CYCLES: u32 = 100;

impl ScanSettings {
    /// Whether a postfit frame of these settings tracks its drift between lines:
    /// `track_drift`, with the sensor read (`monitor_sensor`) and a lead-in to begin
    /// on (`lead_in_cycles`).
    pub fn tracks_drift(&self) -> bool {
        self.track_drift && self.monitor_sensor && self.lead_in_cycles > 0
    }

    /// Checks every field, the geometry at the sample rate, the scan against the
    /// stroke and the image against the y stroke, the line rate against the resonance and the frame against the memory
    /// bound of `limits`, returning the line. Nothing is allocated before the checks.
    ///
    /// # Errors
    /// The first field out of range, by name, with what is allowed.
    pub fn validate(&self, limits: &Limits) -> Result<ScanLine, SettingError> {
        let sample_rate_hz = limits.sample_rate_hz;
        let bad = |field: &'static str, value: String, expected: String| {
            Err(SettingError {
                field,
                value,
                expected,
            })
        };
        if !(self.range_um.is_finite() && self.range_um >= MIN_RANGE_UM && self.range_um <= 1000.0)
        {
            return bad(
                "range_um",
                shown_number(self.range_um),
                format!("a number ≥ {MIN_RANGE_UM} µm (10 nm) and ≤ 1000 µm"),
            );
        }
        if !self.offset_um.is_finite() || self.offset_um.abs() > 1000.0 {
            return bad(
                "offset_um",
                shown_number(self.offset_um),
                "a finite number within ±1000 µm".into(),
            );
        }
        if !self.y_offset_um.is_finite() || self.y_offset_um.abs() > 1000.0 {
            return bad(
                "y_offset_um",
                shown_number(self.y_offset_um),
                "a finite number within ±1000 µm".into(),
            );
        }
        if !(2..=MAX_PIXELS).contains(&self.pixels) {
            return bad(
                "pixels",
                self.pixels.to_string(),
                format!("2 to {MAX_PIXELS}"),
            );
        }
        if !(1..=MAX_PIXELS).contains(&self.lines) {
            return bad(
                "lines",
                self.lines.to_string(),
                format!("1 to {MAX_PIXELS}"),
            );
        }
        let frame_pixels = u64::from(self.pixels) * u64::from(self.lines);
        if frame_pixels > limits.max_frame_pixels {
            return bad(
                "pixels",
                format!(
                    "{} (× lines {} = {frame_pixels} pixels)",
                    self.pixels, self.lines
                ),
                format!(
                    "pixels × lines at most {} (the frame must fit the daemon's frame memory bound and one GetFrame message)",
                    limits.max_frame_pixels
                ),
            );
        }
        let (low, high) = (
            self.offset_um - self.range_um / 2.0,
            self.offset_um + self.range_um / 2.0,
        );
        let (min_um, max_um) = limits.stroke_um;
        if low < min_um || high > max_um {
            let field = if self.range_um > max_um - min_um {
                "range_um"
            } else {
                "offset_um"
            };
            return bad(
                field,
                format!(
                    "{} (the scan spans {low:.3} to {high:.3} µm)",
                    if field == "range_um" {
                        self.range_um
                    } else {
                        self.offset_um
                    }
                ),
                format!(
                    "a scan within the scanner's stroke, {min_um:.3} to {max_um:.3} µm: offset_um ± range_um/2 inside it"
                ),
            );
        }
        let (low, high) = (
            self.y_offset_um - self.range_um / 2.0,
            self.y_offset_um + self.range_um / 2.0,
        );
        let (min_um, max_um) = limits.y_stroke_um;
        if low < min_um || high > max_um {
            let field = if self.range_um > max_um - min_um {
                "range_um"
            } else {
                "y_offset_um"
            };
            return bad(
                field,
                format!(
                    "{} (the image spans {low:.3} to {high:.3} µm in y)",
                    if field == "range_um" {
                        self.range_um
                    } else {
                        self.y_offset_um
                    }
                ),
                format!(
                    "an image within the scanner's y stroke, {min_um:.3} to {max_um:.3} µm: y_offset_um ± range_um/2 inside it"
                ),
            );
        }
        if self.line_rate_hz > limits.max_line_rate_hz() {
            return bad(
                "line_rate_hz",
                shown_number(self.line_rate_hz),
                format!(
                    "at most {} lines/s: a half line must last ≥ 25 periods of the {} Hz resonance",
                    limits.max_line_rate_hz(),
                    limits.resonance_hz
                ),
            );
        }
        let line = ScanLine::new(
            sample_rate_hz,
            self.line_rate_hz,
            self.offset_um,
            self.range_um,
        )
        .map_err(|e| SettingError {
            field: "line_rate_hz",
            value: shown_number(self.line_rate_hz),
            expected: e.to_string(),
        })?;
        if self.pixels as usize > line.half_samples() {
            return bad(
                "pixels",
                self.pixels.to_string(),
                format!(
                    "at most {} at {} lines/s (one sample per pixel)",
                    line.half_samples(),
                    self.line_rate_hz
                ),
            );
        }
        if !(2..=MAX_CYCLES).contains(&self.prescan_cycles) {
            return bad(
                "prescan_cycles",
                self.prescan_cycles.to_string(),
                format!("2 to {MAX_CYCLES} (the first is dropped)"),
            );
        }
        if !(2..=5).contains(&self.fit_order) {
            return bad("fit_order", self.fit_order.to_string(), "2 to 5".into());
        }
        if self.refine_iterations > MAX_REFINE_ITERATIONS {
            return bad(
                "refine_iterations",
                self.refine_iterations.to_string(),
                format!("0 to {MAX_REFINE_ITERATIONS}"),
            );
        }
        if !(self.refit_max_age_s.is_finite() && self.refit_max_age_s > 0.0) {
            return bad(
                "refit_max_age_s",
                shown_number(self.refit_max_age_s),
                "a number of seconds > 0".into(),
            );
        }
        if self.lead_in_cycles > MAX_CYCLES {
            return bad(
                "lead_in_cycles",
                self.lead_in_cycles.to_string(),
                format!("0 to {MAX_CYCLES}"),
            );
        }
        if !(self.monitor_max_error_pct.is_finite()
            && self.monitor_max_error_pct > 0.0
            && self.monitor_max_error_pct <= 100.0)
        {
            return bad(
                "monitor_max_error_pct",
                shown_number(self.monitor_max_error_pct),
                "a percentage > 0 and ≤ 100".into(),
            );
        }
        Ok(line)
    }

    /// The prescan recording these settings ask for.
    pub fn prescan(&self) -> PrescanSettings {
        PrescanSettings {
            cycles: self.prescan_cycles as usize,
            discard_cycles: 1,
        }
    }

    /// The fit these settings ask for.
    pub fn fit_options(&self) -> FitOptions {
        FitOptions {
            order: match self.fit_order_mode {
                FitOrderMode::Fixed => OrderChoice::Fixed(self.fit_order as usize),
                FitOrderMode::Auto => OrderChoice::Auto,
            },
            continuous: self.fit_continuous,
            ..FitOptions::default()
        }
    }

    /// The refinement these settings ask for.
    pub fn refine(&self) -> RefineSettings {
        RefineSettings {
            iterations: self.refine_iterations as usize,
            ..RefineSettings::default()
        }
    }

    /// Whether a fit made for `other` drives this scan (same line geometry: the x
    /// range, offset and line rate; y does not enter the x drive).
    pub fn same_line_as(&self, other: &ScanSettings) -> bool {
        self.range_um == other.range_um
            && self.offset_um == other.offset_um
            && self.line_rate_hz == other.line_rate_hz
    }
}

/// Some fields of [`ScanSettings`] to change; `None` keeps the value.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScanSettingsPatch {
    /// New `range_um`.
    pub range_um: Option<f64>,
    /// New `offset_um`.
    pub offset_um: Option<f64>,
    /// New `y_offset_um`.
    pub y_offset_um: Option<f64>,
    /// New `pixels`.
    pub pixels: Option<u32>,
    /// New `lines`.
    pub lines: Option<u32>,
    /// New `line_rate_hz`.
    pub line_rate_hz: Option<f64>,
    /// New `prescan_cycles`.
    pub prescan_cycles: Option<u32>,
    /// New `fit_order`.
    pub fit_order: Option<u32>,
    /// New `fit_order_mode`.
    pub fit_order_mode: Option<FitOrderMode>,
    /// New `fit_continuous`.
    pub fit_continuous: Option<bool>,
    /// New `refine_iterations`.
    pub refine_iterations: Option<u32>,
    /// New `refit_policy`.
    pub refit_policy: Option<RefitPolicy>,
    /// New `refit_max_age_s`.
    pub refit_max_age_s: Option<f64>,
    /// New `lead_in_cycles`.
    pub lead_in_cycles: Option<u32>,
    /// New `drive_mode`.
    pub drive_mode: Option<DriveMode>,
    /// New `monitor_sensor`.
    pub monitor_sensor: Option<bool>,
    /// New `monitor_max_error_pct`.
    pub monitor_max_error_pct: Option<f64>,
    /// New `track_drift`.
    pub track_drift: Option<bool>,
}

impl ScanSettingsPatch {
    /// `base` with this patch applied (not yet validated).
    pub fn apply(&self, base: &ScanSettings) -> ScanSettings {
        ScanSettings {
            range_um: self.range_um.unwrap_or(base.range_um),
            offset_um: self.offset_um.unwrap_or(base.offset_um),
            y_offset_um: self.y_offset_um.unwrap_or(base.y_offset_um),
            pixels: self.pixels.unwrap_or(base.pixels),
            lines: self.lines.unwrap_or(base.lines),
            line_rate_hz: self.line_rate_hz.unwrap_or(base.line_rate_hz),
            prescan_cycles: self.prescan_cycles.unwrap_or(base.prescan_cycles),
            fit_order: self.fit_order.unwrap_or(base.fit_order),
            fit_order_mode: self.fit_order_mode.unwrap_or(base.fit_order_mode),
            fit_continuous: self.fit_continuous.unwrap_or(base.fit_continuous),
            refine_iterations: self.refine_iterations.unwrap_or(base.refine_iterations),
            refit_policy: self.refit_policy.unwrap_or(base.refit_policy),
            refit_max_age_s: self.refit_max_age_s.unwrap_or(base.refit_max_age_s),
            lead_in_cycles: self.lead_in_cycles.unwrap_or(base.lead_in_cycles),
            drive_mode: self.drive_mode.unwrap_or(base.drive_mode),
            monitor_sensor: self.monitor_sensor.unwrap_or(base.monitor_sensor),
            track_drift: self.track_drift.unwrap_or(base.track_drift),
            monitor_max_error_pct: self
                .monitor_max_error_pct
                .unwrap_or(base.monitor_max_error_pct),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_in_errors_are_short_whatever_their_size() {
        assert_eq!(shown_number(1e-300), "1e-300");
        assert_eq!(shown_number(-1e308), "-1e308");
        assert_eq!(shown_number(0.0099), "0.0099");
        assert_eq!(shown_number(4.0), "4");
        assert_eq!(shown_number(f64::NAN), "NaN");
        assert_eq!(shown_number(0.0), "0");
    }

    /// The simulator's limits at the defaults: 100 kHz, 4.1–24.1 µm in x, ±10 µm in
    /// y, 2 kHz.
    fn limits() -> Limits {
        Limits::new(
            100_000.0,
            (4.1, 24.1),
            (-10.0, 10.0),
            2000.0,
            1 << 30,
            96 << 20,
        )
    }

    #[test]
    fn defaults_are_valid_and_serve_4_lines_per_second() {
        let line = ScanSettings::default().validate(&limits()).unwrap();
        assert_eq!(line.samples(), 25_000);
    }

    #[test]
    fn each_bad_field_is_named() {
        let cases: Vec<(ScanSettingsPatch, &str)> = vec![
            (
                ScanSettingsPatch {
                    range_um: Some(f64::NAN),
                    ..Default::default()
                },
                "range_um",
            ),
            (
                ScanSettingsPatch {
                    range_um: Some(-1.0),
                    ..Default::default()
                },
                "range_um",
            ),
            (
                ScanSettingsPatch {
                    offset_um: Some(f64::INFINITY),
                    ..Default::default()
                },
                "offset_um",
            ),
            (
                ScanSettingsPatch {
                    pixels: Some(1_000_000_000),
                    ..Default::default()
                },
                "pixels",
            ),
            (
                ScanSettingsPatch {
                    lines: Some(0),
                    ..Default::default()
                },
                "lines",
            ),
            (
                ScanSettingsPatch {
                    line_rate_hz: Some(0.0),
                    ..Default::default()
                },
                "line_rate_hz",
            ),
            (
                ScanSettingsPatch {
                    line_rate_hz: Some(5000.0),
                    ..Default::default()
                },
                "line_rate_hz",
            ),
            (
                // Above resonance / 50 = 40 lines/s (the sample rate would serve it).
                ScanSettingsPatch {
                    line_rate_hz: Some(41.0),
                    pixels: Some(64),
                    ..Default::default()
                },
                "line_rate_hz",
            ),
            (
                ScanSettingsPatch {
                    range_um: Some(30.0),
                    ..Default::default()
                },
                "range_um",
            ),
            (
                // 14.1 ± 9 µm fits; 20 + 9 µm leaves the stroke's top, 24.1 µm.
                ScanSettingsPatch {
                    offset_um: Some(20.0),
                    ..Default::default()
                },
                "offset_um",
            ),
            (
                ScanSettingsPatch {
                    offset_um: Some(-1.0),
                    range_um: Some(1.0),
                    ..Default::default()
                },
                "offset_um",
            ),
            (
                ScanSettingsPatch {
                    y_offset_um: Some(f64::NAN),
                    ..Default::default()
                },
                "y_offset_um",
            ),
            (
                // 0 ± 9 µm fits the y stroke, ±10 µm; 1.5 + 9 µm leaves its top.
                ScanSettingsPatch {
                    y_offset_um: Some(1.5),
                    ..Default::default()
                },
                "y_offset_um",
            ),
            (
                ScanSettingsPatch {
                    y_offset_um: Some(-9.6),
                    range_um: Some(1.0),
                    ..Default::default()
                },
                "y_offset_um",
            ),
            (
                // 4096 × 4096 pixels: 1.4 GiB of frame memory, 256 MiB a message.
                ScanSettingsPatch {
                    pixels: Some(4096),
                    lines: Some(4096),
                    line_rate_hz: Some(1.0),
                    ..Default::default()
                },
                "pixels",
            ),
            (
                ScanSettingsPatch {
                    prescan_cycles: Some(1),
                    ..Default::default()
                },
                "prescan_cycles",
            ),
            (
                ScanSettingsPatch {
                    fit_order: Some(6),
                    ..Default::default()
                },
                "fit_order",
            ),
            (
                ScanSettingsPatch {
                    refine_iterations: Some(17),
                    ..Default::default()
                },
                "refine_iterations",
            ),
            (
                ScanSettingsPatch {
                    refit_max_age_s: Some(0.0),
                    ..Default::default()
                },
                "refit_max_age_s",
            ),
            (
                // 40 lines/s leaves 1250 samples a half line: fewer than 2000 pixels.
                ScanSettingsPatch {
                    line_rate_hz: Some(40.0),
                    pixels: Some(2000),
                    lines: Some(16),
                    ..Default::default()
                },
                "pixels",
            ),
        ];
        for (patch, field) in cases {
            let err = patch
                .apply(&ScanSettings::default())
                .validate(&limits())
                .unwrap_err();
            assert_eq!(err.field, field, "{patch:?}");
        }
    }

    #[test]
    fn the_frame_bound_is_the_lower_of_memory_and_message() {
        // 96 MiB / 16 B = 6 291 456 pixels; 1 GiB / 104 B = 10 324 440.
        assert_eq!(limits().max_frame_pixels, 6_291_456);
        let small = Limits::new(
            100_000.0,
            (4.1, 24.1),
            (-10.0, 10.0),
            2000.0,
            104 * 1000,
            96 << 20,
        );
        assert_eq!(small.max_frame_pixels, 1000);
        let ok = ScanSettings {
            pixels: 2048,
            lines: 3072,
            line_rate_hz: 1.0,
            ..ScanSettings::default()
        };
        assert!(ok.validate(&limits()).is_ok());
        let too_many = ScanSettings { lines: 3073, ..ok };
        assert_eq!(too_many.validate(&limits()).unwrap_err().field, "pixels");
    }

    #[test]
    fn the_image_must_stay_inside_the_y_stroke() {
        // A y stroke narrower than the x one: the y check alone refuses.
        let narrow = Limits {
            y_stroke_um: (-2.0, 3.0),
            ..limits()
        };
        let at = |range_um: f64, y_offset_um: f64| ScanSettings {
            range_um,
            y_offset_um,
            ..ScanSettings::default()
        };
        // Edges exactly on the stroke's ends are inside.
        assert!(at(5.0, 0.5).validate(&narrow).is_ok());
        assert!(at(1.0, -1.5).validate(&narrow).is_ok());
        let err = at(1.0, 2.6).validate(&narrow).unwrap_err();
        assert_eq!(err.field, "y_offset_um");
        assert_eq!(err.value, "2.6 (the image spans 2.100 to 3.100 µm in y)");
        assert_eq!(
            err.expected,
            "an image within the scanner's y stroke, -2.000 to 3.000 µm: y_offset_um ± range_um/2 inside it"
        );
        assert_eq!(
            at(1.0, -1.6).validate(&narrow).unwrap_err().field,
            "y_offset_um"
        );
        // Wider than the y stroke: the range is at fault, wherever it is centred.
        let err = at(5.5, 0.5).validate(&narrow).unwrap_err();
        assert_eq!(err.field, "range_um");
        assert!(
            err.expected.contains("y stroke, -2.000 to 3.000 µm"),
            "{err}"
        );
    }

    #[test]
    fn the_y_offset_leaves_the_x_line_alone() {
        let base = ScanSettings::default();
        let moved = ScanSettings {
            y_offset_um: -0.75,
            ..base.clone()
        };
        assert!(moved.same_line_as(&base));
        assert_eq!(moved.validate(&limits()), base.validate(&limits()));
    }

    #[test]
    fn an_empty_patch_changes_nothing() {
        let base = ScanSettings {
            pixels: 64,
            ..ScanSettings::default()
        };
        assert_eq!(ScanSettingsPatch::default().apply(&base), base);
    }
}
