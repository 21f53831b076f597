//! The records the daemon keeps of its work: the fit in force (persisted as the last
//! good fit) and a stored frame's metadata (its JSON file). The device thread makes
//! them and the frame store writes and indexes them, so they live beside both rather
//! than in either: neither part imports the other's types for them.
//!
//! Times are written as RFC 3339 (UTC, e.g. `2026-12-15T12:19:24.123456789Z`); files
//! written before, with `{"secs_since_epoch": …, "nanos_since_epoch": …}`, still read.
//! A frame's truth metrics are written in the API's names and units (`_pct` of the
//! range, `_nm`); the µm fields of older frames still read. Every field added since
//! the first frames were written is optional on reading.

use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use postfit_core::control::ScanLine;
use postfit_core::postfit::{Correction, Fit, ImageFidelity, OrderResidual, TruthMetrics};
use postfit_core::scan::ScanSettings;

use crate::clock::ClockKind;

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
    /// Wall-clock time it was made (RFC 3339).
    #[serde(with = "rfc3339")]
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
    /// Learning iterations its refinement ran (sensor-on open-loop passes).
    pub refinements: usize,
    /// Restored from disk at start: made in an earlier session, on another device
    /// clock, so its age is unknown (an `if_older_than` policy refits).
    #[serde(default, skip_serializing)]
    pub restored: bool,
    /// The learned correction beyond the polynomials, added to their drive (`None`:
    /// the polynomials alone).
    #[serde(default)]
    pub correction: Option<Correction>,
    /// How the refinement went (`None`: none ran, or a fit saved before it was kept).
    #[serde(default)]
    pub refinement: Option<Refinement>,
}

impl FitRecord {
    /// The drive over one line of `line`: the polynomials and the correction, V.
    pub fn drive_line(&self, line: &ScanLine) -> Vec<f64> {
        postfit_core::postfit::correction::drive_line(&self.fit, self.correction.as_ref(), line)
    }
}

/// The drift correction between lines a frame ended with: what its monitored lines
/// added to the fitted drive, per half, `offset + slope·u` volts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriftTracking {
    /// Lines whose readings were folded in (the lead-in's included).
    pub lines: u32,
    /// Forward half: offset, V.
    pub forward_offset_v: f64,
    /// Forward half: slope over `u`, V.
    pub forward_slope_v: f64,
    /// Backward half: offset, V.
    pub backward_offset_v: f64,
    /// Backward half: slope over `u`, V.
    pub backward_slope_v: f64,
    /// The drift's rate the correction started from, forward and backward offset, V a
    /// line (the two the same, the offset's rate being one for both halves; each half's
    /// own in frames written before the tracker learned it in common, 2026-12-25): what
    /// the last frame of the same line measured (`measured_rate_v_per_line`, the two
    /// halves' mean), scaled to this frame's time since the move to the line (creep
    /// slows as one over it) at its first lead-in line (since 2026-12-25; before, at
    /// its image's middle), and carried on from there slowing so. Absent: it started
    /// from no rate (the first frame since the scanner moved to this line or was
    /// parked, a last frame that measured none (an untracked one included), or one
    /// whose image ended longer ago than it lasted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub started_rate_v_per_line: Option<[f64; 2]>,
    /// The drift's rate this frame measured over its image (the correction's change
    /// over the image's second half, per line), forward and backward offset, V a
    /// line; absent when fewer than 4 image lines were folded in (dropouts do not
    /// count), or none in the image's second half.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measured_rate_v_per_line: Option<[f64; 2]>,
}

/// Why a refinement stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefinementStop {
    /// The error reached the noise floor it is measured through.
    AtNoiseFloor,
    /// The error stopped improving.
    Converged,
    /// The most iterations allowed (`refine_iterations`) ran.
    MaxIterations,
    /// The correction carried from the last frame held at its first pass, and one
    /// learning step from that pass corrected it (the drift since with it).
    Carried,
    /// It failed (a failed prescan's record): the passes measured up to the failure,
    /// no drive kept.
    Failed,
}

/// The record of one refinement: the error of each drive it measured, and how it
/// began and ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Refinement {
    /// The smoothed, cycle-averaged error `reference − reading` of each drive
    /// measured (the reference as the sensor sees it), in order, µm: the first is the
    /// drive it started from (the prescan's fit, or that fit with the correction
    /// carried from the previous frame).
    pub errors_um: Vec<f64>,
    /// Which of them is the drive kept (0-based); `None` when the last correction,
    /// made after the last measurement, was kept (the iterations ran out while the
    /// error still fell).
    pub kept: Option<usize>,
    /// Why it stopped.
    pub stop: RefinementStop,
    /// The noise the errors are measured through (the sensor's σ after the
    /// averaging and smoothing), µm.
    pub noise_floor_um: f64,
    /// Whether it started from the correction learned on the previous frame of the
    /// same line.
    pub carried: bool,
    /// A carried correction that no longer held, and was dropped for a fresh
    /// refinement: what it measured against what it had to (twice what the previous
    /// frame ended at, or 0.15 % of the range).
    pub carried_rejected: Option<String>,
    /// Device time the refinement took, s.
    pub duration_s: f64,
}

/// A stored frame's metadata (the frame's JSON file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    /// `frame-NNNNNN`.
    pub id: String,
    /// Wall-clock time it was completed (RFC 3339, UTC).
    #[serde(with = "rfc3339")]
    pub created_at: SystemTime,
    /// What took it: the scanner backend, its clock, the simulator's seed and
    /// parameters (`None` in frames saved before it was recorded).
    #[serde(default)]
    pub instrument: Option<Instrument>,
    /// The software that took it (`None` in frames saved before it was recorded).
    #[serde(default)]
    pub software: Option<Software>,
    /// The scan settings. In frames saved before `y_offset_um` existed, whose lines
    /// were centred in y on the x offset, it reads as their `offset_um`: where they
    /// were taken.
    #[serde(deserialize_with = "frame_settings::deserialize")]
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
    /// Device time of its learning, s: prescan + fit (+ refinement), and the lead-in
    /// lines it added to learn the drift's rate (a frame that starts without one:
    /// `settings.lead_in_cycles` then counts them).
    pub prescan_duration_s: f64,
    /// Truth metrics (simulator only), written as [`TruthJson`]: the API's
    /// `TruthMetrics` in its units, but for the image's fidelity (in `fidelity`).
    #[serde(default, with = "truth_json")]
    pub truth: Option<TruthMetrics>,
    /// Fidelity against the ideal image of the sample (simulator only): the API's
    /// `TruthMetrics.height_rms_error_nm` and `fine_contrast_ratio`, same names.
    #[serde(default)]
    pub fidelity: Option<ImageFidelity>,
    /// Per line, the monitored tracking error, % of the range (`None` for a line the
    /// sensor gave no reading on; empty when the sensor was not monitored).
    #[serde(default)]
    pub monitor_error_pct: Vec<Option<f64>>,
    /// RMS drive change between this frame's fit and the previous one, V.
    pub drift_since_previous_fit_v: Option<f64>,
    /// The drift correction between lines at the frame's end (`scan.track_drift`;
    /// `None` when it was off, or in frames saved before it existed).
    #[serde(default)]
    pub drift_tracking: Option<DriftTracking>,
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

/// What took a frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instrument {
    /// The scanner backend (`device.kind`, e.g. `simulator`).
    pub backend: String,
    /// How device time advanced: `virtual` (as fast as the CPU allows) or `realtime`.
    pub clock: ClockKind,
    /// The simulator's set-up, when the backend is the simulator.
    #[serde(default)]
    pub simulator: Option<SimulatorSetup>,
}

/// What a simulated frame needs to be taken again: the same seed, parameters and
/// drift switch give the same frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimulatorSetup {
    /// `device.seed`: its noise and drift.
    pub seed: u64,
    /// `[simulator]`: every parameter of the simulated scanner and its sample, as
    /// `postfit-sim params` prints them (kept as written, so that a frame still reads
    /// when a later version changes them).
    pub parameters: serde_json::Value,
    /// Whether it drifted (SetDrift), when the frame was taken.
    pub drift: bool,
}

/// The software that took a frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Software {
    /// The `postfit` package version.
    pub version: String,
    /// The git commit it was built from, or `unknown` when built outside a git
    /// checkout (e.g. the Docker build, whose context leaves `.git/` out) without
    /// `POSTFITD_GIT_COMMIT` set.
    pub git_commit: String,
}

impl Software {
    /// This build: the package version and the commit `build.rs` captured.
    pub fn this_build() -> Self {
        Self {
            version: env!("CARGO_PKG_VERSION").to_owned(),
            git_commit: env!("POSTFITD_GIT_COMMIT").to_owned(),
        }
    }
}

/// A frame's truth metrics as its JSON files hold them: the API's `TruthMetrics`
/// names and units (percent of the range, nanometres), the inner-90 % errors, and the
/// range and cycles they refer to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthJson {
    /// RMS position error over whole lines, % of the range.
    pub rms_error_pct: f64,
    /// Largest |position error| over whole lines, % of the range.
    pub max_error_pct: f64,
    /// RMS position error over whole lines, nm.
    pub rms_error_nm: f64,
    /// Largest |position error| over whole lines, nm.
    pub max_error_nm: f64,
    /// RMS position error over the inner 90 % of each half, nm.
    pub rms_error_inner_nm: f64,
    /// Largest |position error| over the inner 90 % of each half, nm.
    pub max_error_inner_nm: f64,
    /// RMS random motion (cycle-to-cycle), nm.
    pub noise_rms_nm: f64,
    /// RMS deterministic high-frequency error, nm.
    pub ringing_rms_nm: f64,
    /// The scan range the percentages refer to, µm.
    pub range_um: f64,
    /// Line periods measured.
    pub cycles: usize,
}

impl From<&TruthMetrics> for TruthJson {
    fn from(m: &TruthMetrics) -> Self {
        Self {
            rms_error_pct: m.rms_error_pct(),
            max_error_pct: m.max_error_pct(),
            rms_error_nm: m.rms_error_um * 1e3,
            max_error_nm: m.max_error_um * 1e3,
            rms_error_inner_nm: m.rms_error_inner_um * 1e3,
            max_error_inner_nm: m.max_error_inner_um * 1e3,
            noise_rms_nm: m.noise_rms_um * 1e3,
            ringing_rms_nm: m.ringing_rms_um * 1e3,
            range_um: m.range_um,
            cycles: m.cycles,
        }
    }
}

impl From<TruthJson> for TruthMetrics {
    fn from(t: TruthJson) -> Self {
        Self {
            rms_error_um: t.rms_error_nm / 1e3,
            max_error_um: t.max_error_nm / 1e3,
            rms_error_inner_um: t.rms_error_inner_nm / 1e3,
            max_error_inner_um: t.max_error_inner_nm / 1e3,
            noise_rms_um: t.noise_rms_nm / 1e3,
            ringing_rms_um: t.ringing_rms_nm / 1e3,
            range_um: t.range_um,
            cycles: t.cycles,
        }
    }
}

/// `Option<TruthMetrics>` written as [`TruthJson`], read as it or as the µm fields of
/// frames saved before.
mod truth_json {
    use super::{TruthJson, TruthMetrics};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// Either form on disk.
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OnDisk {
        Api(TruthJson),
        Legacy(TruthMetrics),
    }

    pub fn serialize<S: Serializer>(m: &Option<TruthMetrics>, s: S) -> Result<S::Ok, S::Error> {
        m.as_ref().map(TruthJson::from).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<TruthMetrics>, D::Error> {
        Ok(Option::<OnDisk>::deserialize(d)?.map(|t| match t {
            OnDisk::Api(t) => t.into(),
            OnDisk::Legacy(m) => m,
        }))
    }
}

/// A frame's [`ScanSettings`], read with the y offset its lines had: a frame saved
/// before `y_offset_um` existed was imaged at y centred on its `offset_um`.
mod frame_settings {
    use postfit_core::scan::ScanSettings;
    use serde::{Deserialize, Deserializer, de::Error as _};

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<ScanSettings, D::Error> {
        let mut value = serde_json::Value::deserialize(d)?;
        if let Some(map) = value.as_object_mut()
            && !map.contains_key("y_offset_um")
        {
            let x = map
                .get("offset_um")
                .cloned()
                .unwrap_or_else(|| ScanSettings::default().offset_um.into());
            map.insert("y_offset_um".to_owned(), x);
        }
        ScanSettings::deserialize(value).map_err(D::Error::custom)
    }
}

/// A `SystemTime` written as RFC 3339 in UTC, read as that or as serde's
/// `{"secs_since_epoch", "nanos_since_epoch"}` of files written before.
mod rfc3339 {
    use std::time::SystemTime;

    use serde::{Deserialize, Deserializer, Serializer, de::Error as _, ser::Error as _};
    use time::OffsetDateTime;
    use time::format_description::well_known::Rfc3339;

    /// Either form on disk.
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OnDisk {
        Text(String),
        Legacy(SystemTime),
    }

    pub fn serialize<S: Serializer>(t: &SystemTime, s: S) -> Result<S::Ok, S::Error> {
        let text = OffsetDateTime::from(*t)
            .format(&Rfc3339)
            .map_err(S::Error::custom)?;
        s.serialize_str(&text)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<SystemTime, D::Error> {
        match OnDisk::deserialize(d)? {
            OnDisk::Text(text) => OffsetDateTime::parse(&text, &Rfc3339)
                .map(SystemTime::from)
                .map_err(|e| D::Error::custom(format!("`{text}` is not an RFC 3339 time: {e}"))),
            OnDisk::Legacy(t) => Ok(t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use std::time::{Duration, UNIX_EPOCH};

    /// A frame's metadata as the first versions wrote it: serde's `SystemTime`
    /// (seconds and nanoseconds since the epoch), truth metrics in µm, and none of
    /// the fields added since (fidelity, monitor, served line rate, instrument,
    /// software).
    fn legacy_frame() -> serde_json::Value {
        let mut settings = serde_json::to_value(ScanSettings::default()).unwrap();
        settings.as_object_mut().unwrap().remove("y_offset_um");
        let time =
            json!({ "secs_since_epoch": 1_765_800_000u64, "nanos_since_epoch": 123_456_789 });
        json!({
            "id": "frame-000001",
            "created_at": time,
            "settings": settings,
            "fit": {
                "fit": {
                    "forward": { "coefficients": [1.0, 2.0, 0.5] },
                    "backward": { "coefficients": [1.0, -2.0, 0.5] },
                    "continuous": true,
                },
                "source": "prescan",
                "created_at": time,
                "created_device_s": 3.0,
                "prescan_id": "prescan-1-0001",
                "settings": settings,
                "residual": { "order": 2, "forward_rms_v": 0.01, "backward_rms_v": 0.02 },
                "locked": false,
                "refinements": 2,
            },
            "prescan_id": "prescan-1-0001",
            "started_device_s": 4.0,
            "duration_s": 2.0,
            "prescan_duration_s": 0.5,
            "truth": {
                "rms_error_um": 0.25, "max_error_um": 0.5,
                "rms_error_inner_um": 0.125, "max_error_inner_um": 0.375,
                "noise_rms_um": 0.0625, "ringing_rms_um": 0.03125,
                "range_um": 18.0, "cycles": 8,
            },
            "drift_since_previous_fit_v": null,
            "files": [],
            "pixels": 16,
            "lines": 8,
            "warnings": [],
        })
    }

    #[test]
    fn frames_written_before_still_load() {
        let meta: FrameMeta = serde_json::from_value(legacy_frame()).expect("loads");
        let at = UNIX_EPOCH + Duration::new(1_765_800_000, 123_456_789);
        assert_eq!(meta.created_at, at);
        assert_eq!(meta.fit.as_ref().unwrap().created_at, at);
        let truth = meta.truth.unwrap();
        assert_eq!((truth.rms_error_um, truth.ringing_rms_um), (0.25, 0.03125));
        assert_eq!((meta.instrument, meta.software), (None, None));
        assert_eq!(meta.served_line_rate_hz, 0.0);
        // Saved before the y offset: its lines were centred in y on the x offset.
        assert_eq!(meta.settings.y_offset_um, meta.settings.offset_um);
        assert_eq!(meta.settings.offset_um, 14.1);
    }

    #[test]
    fn a_frames_y_offset_is_kept_through_its_json() {
        let mut frame = legacy_frame();
        frame["settings"]["y_offset_um"] = json!(-2.5);
        let meta: FrameMeta = serde_json::from_value(frame).expect("loads");
        assert_eq!(meta.settings.y_offset_um, -2.5);
        let again: FrameMeta =
            serde_json::from_value(serde_json::to_value(&meta).unwrap()).expect("loads");
        assert_eq!(again.settings, meta.settings);
        let mut frame = legacy_frame();
        frame["settings"]["y_offset_um"] = json!("up");
        assert!(serde_json::from_value::<FrameMeta>(frame).is_err());
    }

    #[test]
    fn times_are_rfc3339_in_utc_and_truth_is_in_the_api_units() {
        let mut meta: FrameMeta = serde_json::from_value(legacy_frame()).unwrap();
        meta.instrument = Some(Instrument {
            backend: "simulator".into(),
            clock: ClockKind::Virtual,
            simulator: Some(SimulatorSetup {
                seed: 7,
                parameters: json!({ "sample_rate_hz": 100000.0 }),
                drift: true,
            }),
        });
        meta.software = Some(Software::this_build());
        let written = serde_json::to_value(&meta).unwrap();
        // 1 765 800 000 s after the epoch is 2025-12-15 12:00:00 UTC.
        assert_eq!(written["created_at"], "2025-12-15T12:00:00.123456789Z");
        assert_eq!(
            written["fit"]["created_at"],
            "2025-12-15T12:00:00.123456789Z"
        );
        let truth = &written["truth"];
        assert_eq!(truth["rms_error_pct"], 100.0 * 0.25 / 18.0);
        assert_eq!(truth["max_error_pct"], 100.0 * 0.5 / 18.0);
        assert_eq!(truth["rms_error_nm"], 250.0);
        assert_eq!(truth["max_error_nm"], 500.0);
        assert_eq!(truth["rms_error_inner_nm"], 125.0);
        assert_eq!(truth["max_error_inner_nm"], 375.0);
        assert_eq!(truth["noise_rms_nm"], 62.5);
        assert_eq!(truth["ringing_rms_nm"], 31.25);
        assert_eq!(truth["cycles"], 8);
        assert!(truth.get("rms_error_um").is_none());
        assert_eq!(written["instrument"]["clock"], "virtual");
        assert_eq!(written["software"]["version"], env!("CARGO_PKG_VERSION"));
        let commit = written["software"]["git_commit"].as_str().unwrap();
        assert!(
            commit == "unknown"
                || (commit.len() == 40 && commit.bytes().all(|b| b.is_ascii_hexdigit())),
            "{commit:?}"
        );
        // And it reads back as it was.
        let read: FrameMeta = serde_json::from_value(written).unwrap();
        assert_eq!(read, meta);
    }

    #[test]
    fn a_time_that_is_not_rfc3339_is_refused_naming_it() {
        let mut v = legacy_frame();
        v["created_at"] = json!("yesterday");
        let err = serde_json::from_value::<FrameMeta>(v)
            .unwrap_err()
            .to_string();
        assert!(err.contains("yesterday"), "{err}");
    }
}
