//! The operating envelope as a map the daemon serves (`device.envelope_map`): the
//! `envelope.json` that `postfit-sim envelope` writes, read once at start, and asked
//! for the measured cell nearest a line rate and a range (PreviewScanSettings).
//!
//! The map is a measurement of one scanner: the simulator with the parameters it
//! records. The daemon says whether those are its own; a map of another plant (or
//! of the simulator, on hardware) is still shown, with that said.

use std::path::{Path, PathBuf};

use postfit_core::scan::DriveMode;
use serde_json::Value;

/// One frame of a cell: the first frame on a fresh daemon, or the steady state.
#[derive(Debug, Clone, PartialEq)]
pub struct MapFrame {
    /// `first frame` or `steady state`.
    pub label: String,
    /// Why it failed, if it did.
    pub error: Option<String>,
    /// Refinement passes it used.
    pub refinements: Option<u32>,
    /// Device time of its learning (prescan + fit + refinement, and a first frame's
    /// rate lead-in), s.
    pub overhead_s: Option<f64>,
    /// RMS position error, nm.
    pub rms_error_nm: Option<f64>,
    /// Position noise, nm.
    pub noise_rms_nm: Option<f64>,
}

/// A cell of the grid: one drive mode at one line rate and range.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// The drive mode.
    pub mode: DriveMode,
    /// The range, µm.
    pub range_um: f64,
    /// The line rate asked for, lines/s.
    pub line_rate_hz: f64,
    /// Its frames, in the order taken.
    pub frames: Vec<MapFrame>,
}

/// A measured envelope.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvelopeMap {
    /// The file it was read from.
    pub path: PathBuf,
    /// The simulator's seed.
    pub seed: u64,
    /// The daemon's commit that measured it.
    pub commit: String,
    /// Whether it was measured on this scanner: the simulator with these parameters.
    pub this_scanner: bool,
    /// The cells.
    pub cells: Vec<Cell>,
}

impl EnvelopeMap {
    /// Reads `path`. `simulator` is the daemon's `[simulator]` section as JSON when
    /// its device is the simulator (`None` for hardware): the map is this scanner's
    /// when its recorded parameters are those.
    ///
    /// # Errors
    /// A file that cannot be read, is not JSON, or is not what `postfit-sim envelope`
    /// writes, naming the file and what is wrong.
    pub fn load(path: &Path, simulator: Option<&Value>) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("device.envelope_map: cannot read {}: {e}", path.display()))?;
        let value: Value = serde_json::from_str(&text)
            .map_err(|e| format!("device.envelope_map: {} is not JSON: {e}", path.display()))?;
        Self::parse(path, &value, simulator)
            .map_err(|e| format!("device.envelope_map: {}: {e}", path.display()))
    }

    fn parse(path: &Path, v: &Value, simulator: Option<&Value>) -> Result<Self, String> {
        if v["tool"] != "postfit-sim envelope" {
            return Err("not an envelope.json of `postfit-sim envelope` (no \"tool\": \"postfit-sim envelope\")".into());
        }
        let cells = v["cells"]
            .as_array()
            .ok_or("no \"cells\" array")?
            .iter()
            .enumerate()
            .map(|(i, c)| cell(c).map_err(|e| format!("cell {i}: {e}")))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            path: path.to_path_buf(),
            seed: v["seed"].as_u64().unwrap_or(0),
            commit: v["software"]["daemon_git_commit"]
                .as_str()
                .unwrap_or("unknown")
                .to_owned(),
            this_scanner: simulator.is_some_and(|params| *params == v["params"]),
            cells,
        })
    }

    /// The cell of `mode` nearest `line_rate_hz` and `range_um`, both on a log scale
    /// (the grid is geometric), if the map has that mode.
    pub fn nearest(&self, mode: DriveMode, range_um: f64, line_rate_hz: f64) -> Option<&Cell> {
        let distance = |c: &Cell| {
            (c.range_um / range_um).ln().powi(2) + (c.line_rate_hz / line_rate_hz).ln().powi(2)
        };
        self.cells
            .iter()
            .filter(|c| c.mode == mode)
            .min_by(|a, b| distance(a).total_cmp(&distance(b)))
    }

    /// What the map is, as a person reads it.
    pub fn describe(&self) -> String {
        let short: String = self.commit.chars().take(7).collect();
        // The file's name, not where it lies on the server: observers see this.
        let name = self.path.file_name().map_or_else(
            || self.path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        format!(
            "{} (postfit-sim envelope, seed {}, daemon {}){}",
            name,
            self.seed,
            short,
            if self.this_scanner {
                ": measured on this simulated scanner"
            } else {
                ": measured on another scanner (a simulator with other parameters than this daemon's), so only a guide here"
            }
        )
    }
}

fn cell(c: &Value) -> Result<Cell, String> {
    let mode = match c["mode"].as_str() {
        Some("postfit") => DriveMode::Postfit,
        Some("open_loop") => DriveMode::OpenLoop,
        Some("closed_loop") => DriveMode::ClosedLoop,
        other => return Err(format!("mode {other:?} is not a drive mode")),
    };
    let number = |key: &str| {
        c[key]
            .as_f64()
            .filter(|x| x.is_finite() && *x > 0.0)
            .ok_or_else(|| format!("no positive {key}"))
    };
    let frames = c["frames"]
        .as_array()
        .map(|frames| frames.iter().map(map_frame).collect())
        .unwrap_or_default();
    Ok(Cell {
        mode,
        range_um: number("range_um")?,
        line_rate_hz: number("line_rate_hz")?,
        frames,
    })
}

fn map_frame(f: &Value) -> MapFrame {
    let label = match f["role"].as_str() {
        Some("first_frame") => "first frame".to_owned(),
        Some("steady_state") => "steady state".to_owned(),
        Some(other) => other.replace('_', " "),
        None => "frame".to_owned(),
    };
    let error = match f["status"].as_str() {
        Some("ok") => None,
        _ => Some(
            f["error"]
                .as_str()
                .unwrap_or("failed (no reason recorded)")
                .to_owned(),
        ),
    };
    MapFrame {
        label,
        error,
        refinements: f["refinement"]["iterations"]
            .as_u64()
            .map(|n| n.min(u64::from(u32::MAX)) as u32),
        overhead_s: f["overhead_s"].as_f64(),
        rms_error_nm: f["rms_error_nm"].as_f64(),
        noise_rms_nm: f["noise_rms_nm"].as_f64(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn map(params: Value) -> Value {
        let frame = |role: &str, passes: u64, nm: f64| {
            json!({"role": role, "status": "ok", "error": null, "rms_error_nm": nm,
                   "noise_rms_nm": 0.5, "overhead_s": 1.25,
                   "refinement": {"iterations": passes}})
        };
        let cell = |mode: &str, range: f64, rate: f64| {
            json!({"mode": mode, "range_um": range, "line_rate_hz": rate,
                   "frames": [frame("first_frame", 4, range), frame("steady_state", 1, rate)]})
        };
        json!({
            "tool": "postfit-sim envelope", "seed": 1, "params": params,
            "software": {"daemon_git_commit": "0123456789abcdef"},
            "cells": [cell("postfit", 1.0, 1.0), cell("postfit", 1.0, 10.0),
                      cell("postfit", 10.0, 1.0), cell("open_loop", 1.0, 4.0),
                      {"mode": "postfit", "range_um": 18.0, "line_rate_hz": 40.0,
                       "frames": [{"role": "first_frame", "status": "failed", "error": "prescan failed"}]}]
        })
    }

    #[test]
    fn the_nearest_cell_is_nearest_on_log_scales_in_its_mode() {
        let m = EnvelopeMap::parse(Path::new("e.json"), &map(json!({"a": 1})), None).unwrap();
        let at = |range, rate| {
            let c = m.nearest(DriveMode::Postfit, range, rate).unwrap();
            (c.range_um, c.line_rate_hz)
        };
        assert_eq!(at(1.0, 1.0), (1.0, 1.0));
        // 3 lines/s is nearer 1 than 10 on a log scale (ln 3 < ln 10/3).
        assert_eq!(at(1.0, 3.0), (1.0, 1.0));
        assert_eq!(at(1.0, 4.0), (1.0, 10.0));
        assert_eq!(at(4.0, 1.0), (10.0, 1.0));
        let open = m.nearest(DriveMode::OpenLoop, 18.0, 0.25).unwrap();
        assert_eq!((open.range_um, open.line_rate_hz), (1.0, 4.0));
        assert!(m.nearest(DriveMode::ClosedLoop, 1.0, 1.0).is_none());
        let c = m.nearest(DriveMode::Postfit, 1.0, 1.0).unwrap();
        assert_eq!(c.frames[0].label, "first frame");
        assert_eq!(c.frames[0].refinements, Some(4));
        assert_eq!(c.frames[1].label, "steady state");
        // A failed frame keeps its reason.
        let failed = m.nearest(DriveMode::Postfit, 18.0, 40.0).unwrap();
        assert_eq!(failed.frames[0].error.as_deref(), Some("prescan failed"));
    }

    #[test]
    fn the_map_is_this_scanners_only_with_the_same_simulator_parameters() {
        let params = json!({"sample_rate_hz": 1e5});
        let mine = EnvelopeMap::parse(Path::new("e.json"), &map(params.clone()), Some(&params));
        assert!(mine.unwrap().this_scanner);
        let other = json!({"sample_rate_hz": 2e5});
        let theirs = EnvelopeMap::parse(Path::new("e.json"), &map(params.clone()), Some(&other));
        assert!(!theirs.as_ref().unwrap().this_scanner);
        assert!(theirs.unwrap().describe().contains("another scanner"));
        let hardware = EnvelopeMap::parse(Path::new("e.json"), &map(params), None).unwrap();
        assert!(!hardware.this_scanner);
        assert!(hardware.describe().contains("daemon 0123456"));
    }

    #[test]
    fn a_file_that_is_not_an_envelope_is_refused_with_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.json");
        let e = EnvelopeMap::load(&path, None).unwrap_err();
        assert!(e.starts_with("device.envelope_map: cannot read"), "{e}");
        std::fs::write(&path, "{").unwrap();
        let e = EnvelopeMap::load(&path, None).unwrap_err();
        assert!(e.contains("is not JSON"), "{e}");
        std::fs::write(&path, r#"{"tool": "something else"}"#).unwrap();
        let e = EnvelopeMap::load(&path, None).unwrap_err();
        assert!(e.contains("not an envelope.json"), "{e}");
        let mut bad = map(json!({}));
        bad["cells"][2]["mode"] = "sideways".into();
        std::fs::write(&path, bad.to_string()).unwrap();
        let e = EnvelopeMap::load(&path, None).unwrap_err();
        assert!(e.contains("cell 2: mode Some(\"sideways\")"), "{e}");
    }
}
