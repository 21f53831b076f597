//! `postfit-sim envelope`: the scheme's operating envelope through the daemon — a grid
//! of frames over line rate × scan range in each drive mode, two frames a cell.
//!
//! Every cell (mode, range, rate) gets a **fresh daemon** ([`BenchDaemon::start_with`]:
//! in-process on 127.0.0.1:0, its own runtime and thread, a temporary data directory),
//! on the virtual clock, with the simulator's `--params` (drift on) and `--seed`, and
//! otherwise the daemon's default settings. The cell's range, line rate and size go in
//! through `UpdateScanSettings`; then two frames in a row with StartFrame's
//! `drive_mode`: the first is a fresh daemon's first frame, the second shows what the
//! daemon makes of the same line once it has imaged it (the "steady state": whatever it
//! carries from frame to frame). A fresh daemon per cell keeps the cells apart — no
//! cell inherits the previous one's fit, learning, drift or device time — at the cost
//! of a daemon start each (its settings validation simulates the hysteresis loop once),
//! a few tens of milliseconds in release: the default grid's 144 daemons add seconds
//! to a run of about a minute, where the frames' device time dominates.
//!
//! Per frame it records what the daemon reports: the job's end (an error is kept,
//! never dropped; a fault is cleared with ClearFault before the next frame), the truth
//! metrics of the simulator's frame (GetFrame's `truth`, the daemon's own figures),
//! the learning time (`prescan_duration_s`: prescan + fit + refinement, and the lead-in
//! lines a first frame adds to learn the drift's rate) in device seconds and as
//! % of a 256-line frame's imaging time at the rate, and what it reports of the
//! refinement ([`refinement_of`], the one place that maps it). A cell whose settings
//! the daemon refuses for the line rate is *skipped*, for anything else (a range beyond
//! the stroke) *failed*, each with the daemon's message.
//!
//! Writes `envelope.json` (everything), `envelope.csv` (a row per frame, two per cell)
//! and a heat map per mode ([`heatmap`]), and returns the report for the summary
//! table ([`render_text`]).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, ensure};
use serde::Serialize;
use serde_json::Value;
use tonic::transport::Channel;

use postfit::config::{RawSettings, Settings};
use postfit::device::ClockKind;
use postfit_core::physics::ScannerParams;
use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

use crate::load::client::{call, wait_job, watch};
use crate::load::daemon::BenchDaemon;

mod heatmap;
mod refinement;

pub use refinement::{Refinement, refinement_of};

/// The imaging time the overhead is put against: a frame of this many lines, s =
/// lines / line rate.
pub const REFERENCE_LINES: f64 = 256.0;
/// Longest one frame job may take (wall), before the cell is marked failed.
const FRAME_TIMEOUT: Duration = Duration::from_secs(600);
/// Longest one unary call may take.
const CALL_TIMEOUT: Duration = Duration::from_secs(30);

/// A drive mode of the grid, as `--modes` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Prescan, fit, refine, then the fitted drive open-loop (the scheme).
    Postfit,
    /// The linear triangle of drive, no compensation.
    #[value(alias = "open_loop")]
    OpenLoop,
    /// The high-gain PID on the sensor throughout.
    #[value(alias = "closed_loop")]
    ClosedLoop,
}

impl Mode {
    /// Its name in the files (`postfit`, `open_loop`, `closed_loop`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Postfit => "postfit",
            Self::OpenLoop => "open_loop",
            Self::ClosedLoop => "closed_loop",
        }
    }

    fn drive_mode(self) -> pb::DriveMode {
        match self {
            Self::Postfit => pb::DriveMode::Postfit,
            Self::OpenLoop => pb::DriveMode::OpenLoop,
            Self::ClosedLoop => pb::DriveMode::ClosedLoop,
        }
    }
}

impl Serialize for Mode {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct EnvelopeConfig {
    /// Where the files go.
    pub out: PathBuf,
    /// The simulator's parameters (drift is switched on whatever they say).
    pub params: ScannerParams,
    /// The file they were read from, if any.
    pub params_file: Option<PathBuf>,
    /// The simulator's seed.
    pub seed: u64,
    /// The grid.
    pub grid: Grid,
}

/// The grid asked for, in its order: for each mode, each range, each rate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Grid {
    /// Drive modes.
    pub modes: Vec<Mode>,
    /// Scan ranges, µm.
    pub ranges_um: Vec<f64>,
    /// Line rates, lines/s.
    pub line_rates_hz: Vec<f64>,
    /// Pixels per line.
    pub pixels: u32,
    /// Lines per frame.
    pub lines: u32,
}

impl Grid {
    /// Checks the lists (each value finite and > 0, none empty) and drops repeats,
    /// keeping each value's first place; what the daemon refuses it says per cell.
    ///
    /// # Errors
    /// An empty list, or a value that is not a number > 0.
    pub fn new(
        modes: &[Mode],
        ranges_um: &[f64],
        line_rates_hz: &[f64],
        pixels: u32,
        lines: u32,
    ) -> Result<Self> {
        let positive = |flag: &str, values: &[f64]| -> Result<Vec<f64>> {
            ensure!(!values.is_empty(), "{flag}: give at least one value");
            let mut kept: Vec<f64> = Vec::new();
            for &v in values {
                ensure!(
                    v.is_finite() && v > 0.0,
                    "{flag}: every value must be a number > 0, got {v}"
                );
                if !kept.contains(&v) {
                    kept.push(v);
                }
            }
            Ok(kept)
        };
        ensure!(!modes.is_empty(), "--modes: give at least one mode");
        let mut kept_modes = Vec::new();
        for &m in modes {
            if !kept_modes.contains(&m) {
                kept_modes.push(m);
            }
        }
        Ok(Self {
            modes: kept_modes,
            ranges_um: positive("--ranges", ranges_um)?,
            line_rates_hz: positive("--rates", line_rates_hz)?,
            pixels,
            lines,
        })
    }

    /// Cells in the grid.
    pub fn cells(&self) -> usize {
        self.modes.len() * self.ranges_um.len() * self.line_rates_hz.len()
    }
}

/// How a cell or a frame ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Done (a frame), or both frames done (a cell).
    Ok,
    /// The daemon refused the cell's settings (but for the line rate), a frame job
    /// failed, or the daemon could not be reached.
    Failed,
    /// The daemon refused the line rate for this scan: not run.
    Skipped,
}

impl Outcome {
    fn word(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Failed => "failed",
            Self::Skipped => "skipped",
        }
    }
}

/// The scan a frame was taken with, as the daemon echoes it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameScan {
    /// `settings.range_um`.
    pub range_um: Option<f64>,
    /// `settings.offset_um`.
    pub offset_um: Option<f64>,
    /// `settings.line_rate_hz` (as asked).
    pub line_rate_hz: Option<f64>,
    /// The rate served.
    pub served_line_rate_hz: f64,
    /// Pixels per line.
    pub pixels: u32,
    /// Lines.
    pub lines: u32,
    /// How it drove the scanner (`postfit`, `open_loop`, `closed_loop`).
    pub drive_mode: String,
}

/// One frame of a cell.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameRecord {
    /// 1 (the first frame) or 2 (the steady state).
    pub index: usize,
    /// `first_frame` or `steady_state`.
    pub role: &'static str,
    /// Done, failed, or skipped (the cell's settings were refused: not run).
    pub status: Outcome,
    /// Why it failed or was not run: the daemon's message.
    pub error: Option<String>,
    /// The job.
    pub job_id: Option<String>,
    /// The frame, when the job made one.
    pub frame_id: Option<String>,
    /// The scan it was taken with.
    pub scan: Option<FrameScan>,
    /// RMS position error, % of the range (truth).
    pub rms_error_pct: Option<f64>,
    /// RMS position error, nm (truth).
    pub rms_error_nm: Option<f64>,
    /// Largest position error, % of the range (truth).
    pub max_error_pct: Option<f64>,
    /// Random (line-to-line) motion, nm RMS (truth).
    pub noise_rms_nm: Option<f64>,
    /// Deterministic high-frequency error, nm RMS (truth).
    pub ringing_rms_nm: Option<f64>,
    /// RMS height error against the ideal image, nm (truth).
    pub height_rms_error_nm: Option<f64>,
    /// Fine-feature contrast over the ideal's (truth).
    pub fine_contrast_ratio: Option<f64>,
    /// The worst line's monitored tracking error, % (when monitored).
    pub monitored_worst_pct: Option<f64>,
    /// Device time of the frame, prescan included, s.
    pub device_s: Option<f64>,
    /// Device time of its learning (prescan + fit + refinement, and a first frame's
    /// rate lead-in), s (0 when none ran).
    pub overhead_s: Option<f64>,
    /// `overhead_s` over a 256-line frame's imaging time at the rate asked, %.
    pub overhead_pct: Option<f64>,
    /// What the daemon reports of the refinement.
    pub refinement: Option<Refinement>,
    /// The frame's warnings.
    pub warnings: Vec<String>,
    /// Wall time of the frame (job, GetFrame, GetPrescan), s.
    pub wall_s: f64,
}

impl FrameRecord {
    /// A frame that was not taken (or that failed before it made one).
    fn not_taken(index: usize, status: Outcome, error: String) -> Self {
        Self {
            index,
            role: role(index),
            status,
            error: Some(error),
            job_id: None,
            frame_id: None,
            scan: None,
            rms_error_pct: None,
            rms_error_nm: None,
            max_error_pct: None,
            noise_rms_nm: None,
            ringing_rms_nm: None,
            height_rms_error_nm: None,
            fine_contrast_ratio: None,
            monitored_worst_pct: None,
            device_s: None,
            overhead_s: None,
            overhead_pct: None,
            refinement: None,
            warnings: Vec::new(),
            wall_s: 0.0,
        }
    }
}

fn role(index: usize) -> &'static str {
    if index == 1 {
        "first_frame"
    } else {
        "steady_state"
    }
}

/// One cell: a mode, a range and a rate, on a fresh daemon.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Cell {
    /// The drive mode.
    pub mode: Mode,
    /// The scan range asked for, µm.
    pub range_um: f64,
    /// The line rate asked for, lines/s.
    pub line_rate_hz: f64,
    /// Ok (both frames done), failed (either failed, or the settings were refused),
    /// skipped (the line rate was refused for this scan).
    pub status: Outcome,
    /// Why it was skipped or failed: the daemon's first error.
    pub reason: Option<String>,
    /// The settings the daemon put in force (UpdateScanSettings' answer, see
    /// [`settings_json`]).
    pub settings: Option<Value>,
    /// Wall time to start the daemon, s.
    pub daemon_start_s: f64,
    /// Wall time of the whole cell, daemon start and stop included, s.
    pub wall_s: f64,
    /// The first frame and the second (always two).
    pub frames: Vec<FrameRecord>,
}

/// The software that ran the grid.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SoftwareInfo {
    /// `postfit-sim`'s version.
    pub postfit_sim_version: &'static str,
    /// The daemon's version and git commit (as its frames record them).
    pub daemon_version: String,
    /// The git commit the daemon was built from.
    pub daemon_git_commit: String,
}

/// Everything `envelope.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Envelope {
    /// `postfit-sim envelope`.
    pub tool: &'static str,
    /// The software.
    pub software: SoftwareInfo,
    /// The simulator's seed.
    pub seed: u64,
    /// The `--params` file, if one was given.
    pub params_file: Option<PathBuf>,
    /// The simulator's parameters as run (drift on).
    pub params: ScannerParams,
    /// `virtual`.
    pub clock: &'static str,
    /// Whether the simulated scanner drifted.
    pub drift: bool,
    /// How daemons were started: `fresh_per_cell`.
    pub daemon: &'static str,
    /// The daemon's default scan settings, in force but for range, rate and size.
    pub default_scan_settings: postfit_core::scan::ScanSettings,
    /// The grid asked for.
    pub grid: Grid,
    /// The imaging time the overhead is put against, lines.
    pub overhead_reference_lines: f64,
    /// Wall time of the whole grid, s.
    pub wall_s: f64,
    /// The cells, in the grid's order.
    pub cells: Vec<Cell>,
}

/// The daemon's settings for one cell: its defaults, loopback, no metrics, the virtual
/// clock, the seed and the simulator's parameters.
fn daemon_settings(config: &EnvelopeConfig, data_dir: PathBuf) -> Result<Settings> {
    let mut raw = RawSettings::default();
    raw.server.listen = "127.0.0.1:0".into();
    raw.metrics.enabled = false;
    raw.device.clock = ClockKind::Virtual;
    raw.device.seed = config.seed;
    raw.storage.data_dir = data_dir;
    raw.simulator = config.params.clone();
    Settings::validate(raw).map_err(|e| anyhow!("the daemon's settings: {e}"))
}

/// Runs the grid and writes the files; `progress` hears each cell as it starts and
/// ends (`done` of `total` cells).
///
/// # Errors
/// An output directory that cannot be made or written, or parameters the daemon
/// refuses (a cell's own trouble is that cell's, in its record).
pub async fn run(
    config: &EnvelopeConfig,
    progress: &dyn Fn(usize, usize, &str),
) -> Result<Envelope> {
    std::fs::create_dir_all(&config.out)
        .with_context(|| format!("creating {}", config.out.display()))?;
    // Refused parameters would fail every cell alike: say so once, before the grid.
    daemon_settings(config, config.out.clone())?;
    let started = Instant::now();
    let total = config.grid.cells();
    let mut cells = Vec::with_capacity(total);
    for &mode in &config.grid.modes {
        for &range_um in &config.grid.ranges_um {
            for &rate in &config.grid.line_rates_hz {
                let label = format!("{} {range_um} µm {rate} lines/s", mode.name());
                progress(cells.len(), total, &label);
                cells.push(run_cell(config, mode, range_um, rate).await);
            }
        }
    }
    progress(cells.len(), total, "writing the files");
    let software = postfit::records::Software::this_build();
    let envelope = Envelope {
        tool: "postfit-sim envelope",
        software: SoftwareInfo {
            postfit_sim_version: env!("CARGO_PKG_VERSION"),
            daemon_version: software.version,
            daemon_git_commit: software.git_commit,
        },
        seed: config.seed,
        params_file: config.params_file.clone(),
        params: config.params.clone(),
        clock: "virtual",
        drift: config.params.drift.enabled,
        daemon: "fresh_per_cell",
        default_scan_settings: RawSettings::default().scan,
        grid: config.grid.clone(),
        overhead_reference_lines: REFERENCE_LINES,
        wall_s: started.elapsed().as_secs_f64(),
        cells,
    };
    write_files(&config.out, &envelope)?;
    Ok(envelope)
}

/// The JSON, the CSV and the heat maps.
fn write_files(out: &Path, envelope: &Envelope) -> Result<()> {
    let json = out.join("envelope.json");
    std::fs::write(&json, serde_json::to_string_pretty(envelope)?)
        .with_context(|| format!("writing {}", json.display()))?;
    let csv = out.join("envelope.csv");
    write_csv(&csv, envelope).with_context(|| format!("writing {}", csv.display()))?;
    for &mode in &envelope.grid.modes {
        let png = out.join(format!("envelope-{}.png", mode.name()));
        heatmap::draw(&png, envelope, mode)
            .map_err(|e| anyhow!("drawing {}: {e}", png.display()))?;
    }
    Ok(())
}

/// The CSV's columns, one row per frame.
const CSV_HEADER: &[&str] = &[
    "mode",
    "range_um",
    "line_rate_hz",
    "pixels",
    "lines",
    "cell_status",
    "frame",
    "role",
    "status",
    "error",
    "frame_id",
    "served_line_rate_hz",
    "rms_error_pct",
    "rms_error_nm",
    "max_error_pct",
    "noise_rms_nm",
    "ringing_rms_nm",
    "height_rms_error_nm",
    "fine_contrast_ratio",
    "monitored_worst_pct",
    "device_s",
    "overhead_s",
    "overhead_pct",
    "refine_iterations",
    "refine_errors_nm",
    "refine_stop",
    "refine_carried",
    "refine_correction",
    "fit_order",
    "prescan_tracking_rms_nm",
    "drift_since_previous_fit_v",
    "warnings",
];

fn write_csv(path: &Path, envelope: &Envelope) -> Result<()> {
    let num = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
    let mut w = csv::Writer::from_path(path)?;
    w.write_record(CSV_HEADER)?;
    for cell in &envelope.cells {
        for f in &cell.frames {
            let r = f.refinement.as_ref();
            let row: Vec<String> = vec![
                cell.mode.name().into(),
                cell.range_um.to_string(),
                cell.line_rate_hz.to_string(),
                envelope.grid.pixels.to_string(),
                envelope.grid.lines.to_string(),
                cell.status.word().into(),
                f.index.to_string(),
                f.role.into(),
                f.status.word().into(),
                f.error.clone().unwrap_or_default(),
                f.frame_id.clone().unwrap_or_default(),
                num(f.scan.as_ref().map(|s| s.served_line_rate_hz)),
                num(f.rms_error_pct),
                num(f.rms_error_nm),
                num(f.max_error_pct),
                num(f.noise_rms_nm),
                num(f.ringing_rms_nm),
                num(f.height_rms_error_nm),
                num(f.fine_contrast_ratio),
                num(f.monitored_worst_pct),
                num(f.device_s),
                num(f.overhead_s),
                num(f.overhead_pct),
                r.and_then(|r| r.iterations)
                    .map(|n| n.to_string())
                    .unwrap_or_default(),
                r.and_then(|r| r.errors_nm.as_ref())
                    .map(|e| e.iter().map(f64::to_string).collect::<Vec<_>>().join(";"))
                    .unwrap_or_default(),
                r.and_then(|r| r.stop.clone()).unwrap_or_default(),
                r.and_then(|r| r.carried)
                    .map(|c| c.to_string())
                    .unwrap_or_default(),
                r.and_then(|r| r.correction)
                    .map(|c| c.to_string())
                    .unwrap_or_default(),
                r.and_then(|r| r.fit_order)
                    .map(|n| n.to_string())
                    .unwrap_or_default(),
                num(r.and_then(|r| r.prescan_tracking_rms_nm)),
                num(r.and_then(|r| r.drift_since_previous_fit_v)),
                f.warnings.join(" | "),
            ];
            w.write_record(&row)?;
        }
    }
    w.flush()?;
    Ok(())
}

/// Why the daemon refused a cell's settings: skipped when it names the line rate.
fn refusal(status: &tonic::Status) -> (Outcome, String) {
    let message = format!(
        "UpdateScanSettings: {:?}: {}",
        status.code(),
        status.message()
    );
    let rate = status.code() == tonic::Code::InvalidArgument
        && status.message().starts_with("settings.line_rate_hz");
    (
        if rate {
            Outcome::Skipped
        } else {
            Outcome::Failed
        },
        message,
    )
}

/// One cell on a fresh daemon: its settings, two frames, the daemon stopped. Whatever
/// goes wrong (the daemon does not start, answer or stop) is the cell's, in its record.
async fn run_cell(config: &EnvelopeConfig, mode: Mode, range_um: f64, line_rate_hz: f64) -> Cell {
    let started = Instant::now();
    let mut cell = Cell {
        mode,
        range_um,
        line_rate_hz,
        status: Outcome::Ok,
        reason: None,
        settings: None,
        daemon_start_s: 0.0,
        wall_s: 0.0,
        frames: Vec::new(),
    };
    let daemon = match BenchDaemon::start_with("postfit-envelope-", |dir| {
        daemon_settings(config, dir)
    })
    .await
    {
        Ok(d) => d,
        Err(e) => {
            let why = format!("{e:#}");
            cell.frames = (1..=2)
                .map(|i| FrameRecord::not_taken(i, Outcome::Failed, why.clone()))
                .collect();
            cell.status = Outcome::Failed;
            cell.reason = Some(why);
            cell.wall_s = started.elapsed().as_secs_f64();
            return cell;
        }
    };
    cell.daemon_start_s = started.elapsed().as_secs_f64();
    let taken = take_cell(&daemon, config, mode, range_um, line_rate_hz, &mut cell).await;
    let stopped = daemon.stop().await;
    if let Err(e) = taken {
        // The daemon could not be reached: the cell failed, the grid goes on.
        let why = format!("{e:#}");
        while cell.frames.len() < 2 {
            let i = cell.frames.len() + 1;
            cell.frames
                .push(FrameRecord::not_taken(i, Outcome::Failed, why.clone()));
        }
        cell.reason.get_or_insert(why);
    }
    if cell.status == Outcome::Ok && cell.frames.iter().any(|f| f.status != Outcome::Ok) {
        cell.status = Outcome::Failed;
        cell.reason = cell.frames.iter().find_map(|f| f.error.clone());
    }
    if let Err(e) = stopped {
        // Its frames stand; the daemon that did not stop cleanly fails the cell.
        cell.status = Outcome::Failed;
        let why = format!("stopping the daemon: {e:#}");
        cell.reason = Some(match cell.reason.take() {
            Some(first) => format!("{first}; {why}"),
            None => why,
        });
    }
    cell.wall_s = started.elapsed().as_secs_f64();
    cell
}

/// The cell's settings and its two frames, on `daemon`.
async fn take_cell(
    daemon: &BenchDaemon,
    config: &EnvelopeConfig,
    mode: Mode,
    range_um: f64,
    line_rate_hz: f64,
    cell: &mut Cell,
) -> Result<()> {
    let mut client = ScannerServiceClient::new(daemon.channel().await?)
        .max_decoding_message_size(postfit_proto::MAX_MESSAGE_BYTES);
    let update = pb::UpdateScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            range_um: Some(range_um),
            line_rate_hz: Some(line_rate_hz),
            pixels: Some(config.grid.pixels),
            lines: Some(config.grid.lines),
            ..Default::default()
        }),
        lease_id: String::new(),
    };
    let answer = tokio::time::timeout(CALL_TIMEOUT, client.update_scan_settings(update))
        .await
        .context("UpdateScanSettings: no answer in time")?;
    match answer {
        Ok(settings) => cell.settings = Some(settings_json(&settings.into_inner())),
        Err(status) => {
            let (outcome, why) = refusal(&status);
            cell.status = outcome;
            cell.frames = (1..=2)
                .map(|i| FrameRecord::not_taken(i, outcome, why.clone()))
                .collect();
            cell.reason = Some(why);
            return Ok(());
        }
    }
    for index in 1..=2 {
        let record = take_frame(&mut client, daemon.data_dir(), mode, line_rate_hz, index).await;
        let failed = record.status != Outcome::Ok;
        cell.frames.push(record);
        if failed {
            clear_fault(&mut client).await?;
        }
    }
    Ok(())
}

/// The scan settings an answer reports, as JSON (unset fields as null).
fn settings_json(s: &pb::ScanSettings) -> Value {
    serde_json::json!({
        "range_um": s.range_um,
        "offset_um": s.offset_um,
        "pixels": s.pixels,
        "lines": s.lines,
        "line_rate_hz": s.line_rate_hz,
        "prescan_cycles": s.prescan_cycles,
        "fit_order": s.fit_order,
        "fit_continuous": s.fit_continuous,
        "refine_iterations": s.refine_iterations,
        "lead_in_cycles": s.lead_in_cycles,
        "monitor_sensor": s.monitor_sensor,
        "fit_order_mode": pb::FitOrderMode::try_from(s.fit_order_mode).ok().map(|m| m.as_str_name()),
        "refit_policy": pb::RefitPolicy::try_from(s.refit_policy).ok().map(|p| p.as_str_name()),
        "drive_mode": pb::DriveMode::try_from(s.drive_mode).ok().map(|m| m.as_str_name()),
    })
}

/// Clears the daemon's fault, if it is in one, so the next frame can run.
async fn clear_fault(client: &mut ScannerServiceClient<Channel>) -> Result<()> {
    let status = call(
        CALL_TIMEOUT,
        "GetStatus",
        client.get_status(pb::GetStatusRequest {}),
    )
    .await?;
    if status.state == pb::ScannerState::Fault as i32 {
        call(
            CALL_TIMEOUT,
            "ClearFault",
            client.clear_fault(pb::ClearFaultRequest::default()),
        )
        .await?;
    }
    Ok(())
}

/// One frame: StartFrame in `mode`, its job followed to the end, then its figures; a
/// failure at any step is the frame's, with the daemon's message.
async fn take_frame(
    client: &mut ScannerServiceClient<Channel>,
    data_dir: &Path,
    mode: Mode,
    line_rate_hz: f64,
    index: usize,
) -> FrameRecord {
    let started = Instant::now();
    let mut record = match frame_figures(client, data_dir, mode, line_rate_hz, index).await {
        Ok(record) => record,
        Err(e) => FrameRecord::not_taken(index, Outcome::Failed, format!("{e:#}")),
    };
    record.wall_s = started.elapsed().as_secs_f64();
    record
}

/// A frame's job, and the daemon's figures of the frame it made.
async fn frame_figures(
    client: &mut ScannerServiceClient<Channel>,
    data_dir: &Path,
    mode: Mode,
    line_rate_hz: f64,
    index: usize,
) -> Result<FrameRecord> {
    let mut events = watch(client).await?;
    let job = call(
        CALL_TIMEOUT,
        "StartFrame",
        client.start_frame(pb::StartFrameRequest {
            drive_mode: mode.drive_mode() as i32,
            ..Default::default()
        }),
    )
    .await?;
    let (ended, _) = wait_job(&mut events, &job.id, FRAME_TIMEOUT).await?;
    drop(events);
    if ended.state != pb::JobState::Done as i32 {
        let state = pb::JobState::try_from(ended.state)
            .map(|s| s.as_str_name())
            .unwrap_or("JOB_STATE_?");
        let mut record = FrameRecord::not_taken(
            index,
            Outcome::Failed,
            format!("the frame job ended {state}: {}", ended.error),
        );
        record.job_id = Some(job.id);
        return Ok(record);
    }
    let frame = call(
        CALL_TIMEOUT,
        "GetFrame",
        client.get_frame(pb::GetFrameRequest {
            id: ended.frame_id.clone(),
            include_pixels: false,
        }),
    )
    .await?;
    let prescan = if frame.prescan_id.is_empty() {
        None
    } else {
        Some(
            call(
                CALL_TIMEOUT,
                "GetPrescan",
                client.get_prescan(pb::GetPrescanRequest {
                    id: frame.prescan_id.clone(),
                }),
            )
            .await?,
        )
    };
    let metadata = frame_metadata(data_dir, &frame);
    Ok(record_of(
        index,
        job.id,
        line_rate_hz,
        &frame,
        prescan.as_ref(),
        metadata.as_ref(),
    ))
}

/// The frame's JSON metadata file, as the daemon wrote it (`None` if it has none or
/// it does not read).
fn frame_metadata(data_dir: &Path, frame: &pb::Frame) -> Option<Value> {
    let name = format!("{}.json", frame.id);
    let file = frame.files.iter().find(|f| f.ends_with(&name))?;
    let text = std::fs::read_to_string(data_dir.join(file)).ok()?;
    serde_json::from_str(&text).ok()
}

/// A done frame's record from the daemon's answers.
fn record_of(
    index: usize,
    job_id: String,
    line_rate_hz: f64,
    frame: &pb::Frame,
    prescan: Option<&pb::Prescan>,
    metadata: Option<&Value>,
) -> FrameRecord {
    let truth = frame.truth.as_ref();
    let settings = frame.settings.unwrap_or_default();
    let drive_mode = pb::DriveMode::try_from(frame.drive_mode)
        .map(|m| {
            m.as_str_name()
                .trim_start_matches("DRIVE_MODE_")
                .to_lowercase()
        })
        .unwrap_or_default();
    FrameRecord {
        index,
        role: role(index),
        status: Outcome::Ok,
        error: None,
        job_id: Some(job_id),
        frame_id: Some(frame.id.clone()),
        scan: Some(FrameScan {
            range_um: settings.range_um,
            offset_um: settings.offset_um,
            line_rate_hz: settings.line_rate_hz,
            served_line_rate_hz: frame.served_line_rate_hz,
            pixels: frame.pixels,
            lines: frame.lines,
            drive_mode,
        }),
        rms_error_pct: truth.map(|t| t.rms_error_pct),
        rms_error_nm: truth.map(|t| t.rms_error_nm),
        max_error_pct: truth.map(|t| t.max_error_pct),
        noise_rms_nm: truth.map(|t| t.noise_rms_nm),
        ringing_rms_nm: truth.map(|t| t.ringing_rms_nm),
        height_rms_error_nm: truth.and_then(|t| t.height_rms_error_nm),
        fine_contrast_ratio: truth.and_then(|t| t.fine_contrast_ratio),
        monitored_worst_pct: frame
            .monitor_error_pct
            .iter()
            .copied()
            .filter(|e| e.is_finite())
            .reduce(f64::max),
        device_s: Some(frame.duration_s),
        overhead_s: Some(frame.prescan_duration_s),
        overhead_pct: Some(overhead_pct(frame.prescan_duration_s, line_rate_hz)),
        refinement: Some(refinement_of(frame, prescan, metadata)),
        warnings: frame.warnings.clone(),
        wall_s: 0.0,
    }
}

/// `overhead_s` as % of a [`REFERENCE_LINES`]-line frame's imaging time at
/// `line_rate_hz`.
pub fn overhead_pct(overhead_s: f64, line_rate_hz: f64) -> f64 {
    100.0 * overhead_s / (REFERENCE_LINES / line_rate_hz)
}

/// A figure of a frame for the table: 3 significant digits, `FAIL` for a failed frame,
/// `-` for one not run or a figure not reported.
fn figure(frame: &FrameRecord, value: Option<f64>) -> String {
    match frame.status {
        Outcome::Failed => "FAIL".into(),
        Outcome::Skipped => "-".into(),
        Outcome::Ok => value.map_or_else(|| "-".into(), sig3),
    }
}

/// `v` to about 3 significant digits, in a short form.
pub fn sig3(v: f64) -> String {
    let a = v.abs();
    if !v.is_finite() {
        format!("{v}")
    } else if a == 0.0 {
        "0".into()
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else if a >= 0.01 {
        format!("{v:.3}")
    } else {
        format!("{v:.1e}")
    }
}

/// The summary: per mode a line per cell, first frame / steady state.
pub fn render_text(envelope: &Envelope) -> String {
    let mut out = String::new();
    let g = &envelope.grid;
    for &mode in &g.modes {
        let cells: Vec<&Cell> = envelope.cells.iter().filter(|c| c.mode == mode).collect();
        let count = |o: Outcome| cells.iter().filter(|c| c.status == o).count();
        let _ = writeln!(
            out,
            "{}: {} × {} pixels, seed {}; each figure first frame / steady state; overhead: prescan + fit + refinement (+ a first frame's rate lead-in), % of a 256-line frame's imaging time; iter: refinement iterations; carried: learning carried from the previous frame",
            mode.name(),
            g.pixels,
            g.lines,
            envelope.seed
        );
        let _ = writeln!(
            out,
            "{:>8} {:>7}  {:<7} {:>15} {:>15} {:>15} {:>15} {:>6} {:>7}",
            "range µm",
            "lines/s",
            "status",
            "RMS %",
            "RMS nm",
            "noise nm",
            "overhead %",
            "iter",
            "carried"
        );
        for c in &cells {
            let pair = |value: fn(&FrameRecord) -> Option<f64>| {
                let [a, b] = [&c.frames[0], &c.frames[1]].map(|f| figure(f, value(f)));
                format!("{a} / {b}")
            };
            let per_frame = |text: fn(&Refinement) -> Option<String>| {
                c.frames
                    .iter()
                    .map(|f| f.refinement.as_ref().and_then(text).unwrap_or("-".into()))
                    .collect::<Vec<_>>()
                    .join("/")
            };
            let _ = write!(
                out,
                "{:>8} {:>7}  {:<7} {:>15} {:>15} {:>15} {:>15} {:>6} {:>7}",
                c.range_um,
                c.line_rate_hz,
                c.status.word(),
                pair(|f| f.rms_error_pct),
                pair(|f| f.rms_error_nm),
                pair(|f| f.noise_rms_nm),
                pair(|f| f.overhead_pct),
                per_frame(|r| r.iterations.map(|n| n.to_string())),
                per_frame(|r| r.carried.map(|c| if c { "yes" } else { "no" }.into())),
            );
            if let Some(why) = &c.reason {
                let _ = write!(out, "  {why}");
            }
            out.push('\n');
        }
        let _ = writeln!(
            out,
            "{}: {} cells, {} ok, {} failed, {} skipped\n",
            mode.name(),
            cells.len(),
            count(Outcome::Ok),
            count(Outcome::Failed),
            count(Outcome::Skipped)
        );
    }
    let _ = writeln!(
        out,
        "{} cells in {:.1} s wall (a fresh daemon per cell)",
        envelope.cells.len(),
        envelope.wall_s
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_keeps_the_order_drops_repeats_and_refuses_non_positive_values() {
        let g = Grid::new(
            &[Mode::ClosedLoop, Mode::Postfit, Mode::ClosedLoop],
            &[2.0, 1.0, 2.0],
            &[4.0, 0.5],
            16,
            4,
        )
        .unwrap();
        assert_eq!(g.modes, [Mode::ClosedLoop, Mode::Postfit]);
        assert_eq!(g.ranges_um, [2.0, 1.0]);
        assert_eq!(g.cells(), 8);
        let e = Grid::new(&[Mode::Postfit], &[1.0], &[-4.0], 16, 4).unwrap_err();
        assert!(e.to_string().contains("--rates"), "{e}");
        let e = Grid::new(&[Mode::Postfit], &[f64::NAN], &[4.0], 16, 4).unwrap_err();
        assert!(e.to_string().contains("--ranges"), "{e}");
    }

    #[test]
    fn a_refused_line_rate_is_a_skip_anything_else_a_failure() {
        let rate = tonic::Status::invalid_argument(
            "settings.line_rate_hz = 50: at most 40 lines/s: a half line must last ≥ 25 periods",
        );
        let (outcome, why) = refusal(&rate);
        assert_eq!(outcome, Outcome::Skipped);
        assert!(why.contains("at most 40 lines/s"), "{why}");
        let range = tonic::Status::invalid_argument("settings.range_um = 50: a scan within");
        assert_eq!(refusal(&range).0, Outcome::Failed);
        let busy = tonic::Status::failed_precondition("settings.line_rate_hz: a job runs");
        assert_eq!(refusal(&busy).0, Outcome::Failed);
    }

    #[test]
    fn overhead_is_put_against_256_lines_at_the_rate() {
        // 256 lines at 4 lines/s image for 64 s: 3.2 s is 5 %.
        assert!((overhead_pct(3.2, 4.0) - 5.0).abs() < 1e-12);
        assert_eq!(sig3(0.0), "0");
        assert_eq!(sig3(0.012345), "0.012");
        assert_eq!(sig3(12.345), "12.3");
        assert_eq!(sig3(1234.5), "1234");
    }
}
