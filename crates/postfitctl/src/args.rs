//! The command line of `postfitctl`, as clap derive types: parsed once in
//! [`crate::commands::run`], which dispatches it.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

use postfit_proto as pb;

/// Exit codes and output rules, shown by `postfitctl --help`.
const AFTER_HELP: &str = "\
Output: short aligned text with units in the labels; with --json one JSON document per
response or per stream message (JSON lines), canonical proto3 JSON as grpcurl prints it
with -emit-defaults (lowerCamelCase names, enums by name, 64-bit integers as strings,
timestamps in RFC 3339; a proto3 `optional` field that is unset is left out).
Streams (watch, telemetry, --watch) run until their end or Ctrl-C.

Exit status:
  0      OK (also: watch/telemetry stopped with Ctrl-C)
  1..16  the gRPC status code of the call that failed, e.g. 3 INVALID_ARGUMENT,
         5 NOT_FOUND, 9 FAILED_PRECONDITION, 14 UNAVAILABLE (daemon not there, or
         not spoken to: TLS on one side only, an untrusted certificate, the metrics
         port; the message says what to do),
         16 UNAUTHENTICATED; under --watch, 1 (CANCELLED) when the job was cancelled
  10     under --watch: the job FAILED (its error is printed)
  64     usage error (bad flag or value, a missing argument, bad --addr or --token,
         --png not naming a .png file)
  65     an input file is not what was expected (e.g. fit set --file)
  74     a local file could not be read or written
  130    Ctrl-C while a --watch followed a job: the job goes on in the daemon
Errors are one line on stderr: `postfitctl: <code name>: <message>`.";

/// `postfitctl`: the operators' command line for `postfitd`, over its public gRPC API.
#[derive(Debug, Parser)]
#[command(
    name = "postfitctl",
    version,
    about = "Operate a postfit daemon (postfitd) over gRPC",
    long_about = "Operate a postfit daemon (postfitd) over its public gRPC API: status, \
                  scan settings, prescan and fit, frames (as GSF files and PNG pictures), \
                  jobs, the control lease, and the simulator's knobs.",
    after_help = AFTER_HELP
)]
pub struct Cli {
    /// The daemon: http://HOST:PORT, https://HOST:PORT, or HOST:PORT (http, or https
    /// when --ca is given); without a port, 50051.
    #[arg(
        long,
        global = true,
        env = "POSTFIT_ADDR",
        default_value = "http://127.0.0.1:50051"
    )]
    pub addr: String,
    /// Bearer token, sent as `authorization: Bearer <token>` on every call.
    #[arg(long, global = true, env = "POSTFIT_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Control lease id, filled into the `lease_id` of every mutating call.
    #[arg(long, global = true, env = "POSTFIT_LEASE")]
    pub lease: Option<String>,
    /// Machine output: one JSON document per response or stream message.
    #[arg(long, global = true)]
    pub json: bool,
    /// CA certificate (PEM) to trust for an https:// daemon (default: the system's roots).
    #[arg(long, global = true, value_name = "FILE")]
    pub ca: Option<PathBuf>,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The daemon's and scanner's state now.
    Status,
    /// Who this client is to the daemon: its token's name and role (GetIdentity).
    Whoami,
    /// Follow status events (one line each) until Ctrl-C.
    Watch,
    /// Follow live samples (time, reference, measured position, drive) until Ctrl-C.
    Telemetry {
        /// Samples per second of device time; 0 (the default), or a rate at or above
        /// the daemon's telemetry rate (device.telemetry_rate_hz, 1 kHz by default),
        /// gives every sample.
        #[arg(long, default_value_t = 0.0)]
        rate_hz: f64,
    },
    /// Show or change the scan settings.
    #[command(subcommand)]
    Settings(SettingsCommand),
    /// Run a prescan + fit (+ refinement) now.
    Prescan {
        /// Follow the job to its end with a progress bar.
        #[arg(long)]
        watch: bool,
    },
    /// Show or override the fit in force.
    #[command(subcommand)]
    Fit(FitCommand),
    /// Acquire a frame.
    #[command(subcommand)]
    Frame(FrameCommand),
    /// Stored frames.
    #[command(subcommand)]
    Frames(FramesCommand),
    /// A job's state, or cancel it.
    #[command(subcommand)]
    Job(JobCommand),
    /// The control lease.
    #[command(subcommand)]
    Control(ControlCommand),
    /// The simulator's knobs (only when the daemon's device is the simulator).
    #[command(subcommand)]
    Sim(SimCommand),
    /// Faults: clear one once its cause is dealt with.
    #[command(subcommand)]
    Fault(FaultCommand),
}

/// `fault …`
#[derive(Debug, Subcommand)]
pub enum FaultCommand {
    /// Clear a WARNING or ERROR fault (a CRITICAL one needs a restart of postfitd);
    /// prints the status after.
    Clear,
}

/// `settings …`
#[derive(Debug, Subcommand)]
pub enum SettingsCommand {
    /// The scan settings in force.
    Get,
    /// Change some settings; the ones not given keep their values.
    Set(SettingsSet),
    /// What the daemon expects of settings changed as `set` would change them (the
    /// prescan's gains, the learning's time, what the sensor's noise allows, frames
    /// measured there); applies nothing.
    Preview(SettingsSet),
}

/// Every field of ScanSettings, each optional.
#[derive(Debug, Args, Default)]
pub struct SettingsSet {
    /// Peak-to-peak scan length (x and y), µm.
    #[arg(long)]
    pub range_um: Option<f64>,
    /// Centre of the x scan (the fast axis), µm.
    #[arg(long, allow_negative_numbers = true)]
    pub offset_um: Option<f64>,
    /// Centre of the image in y (the slow axis), µm; 0 is the middle of the
    /// simulator's y stroke (GetStatus's device: y stroke).
    #[arg(long, allow_negative_numbers = true)]
    pub y_offset_um: Option<f64>,
    /// Pixels per line.
    #[arg(long)]
    pub pixels: Option<u32>,
    /// Lines per frame.
    #[arg(long)]
    pub lines: Option<u32>,
    /// Lines per second (trace + retrace); the daemon serves the nearest whole even
    /// number of samples.
    #[arg(long)]
    pub line_rate_hz: Option<f64>,
    /// Line periods a prescan records (the first one dropped).
    #[arg(long)]
    pub prescan_cycles: Option<u32>,
    /// Fit order for fixed mode, 2..5.
    #[arg(long)]
    pub fit_order: Option<u32>,
    /// Fixed or automatic fit order.
    #[arg(long, value_enum)]
    pub fit_order_mode: Option<FitOrderModeArg>,
    /// Fit value-continuous at the turnarounds.
    #[arg(long, value_name = "BOOL")]
    pub fit_continuous: Option<bool>,
    /// Learning iterations after the fit (0 = none).
    #[arg(long)]
    pub refine_iterations: Option<u32>,
    /// When frames refit.
    #[arg(long, value_enum)]
    pub refit_policy: Option<RefitPolicyArg>,
    /// For if-older-than: the oldest fit a frame may use, s of device time.
    #[arg(long)]
    pub refit_max_age_s: Option<f64>,
    /// Line periods run before the first line of a frame.
    #[arg(long)]
    pub lead_in_cycles: Option<u32>,
    /// How frames drive the scanner (prescan, fit and refit apply to postfit only).
    #[arg(long, value_enum)]
    pub drive_mode: Option<DriveModeArg>,
    /// Postfit and open-loop modes: read the sensor while imaging (never sample by
    /// sample; with --track-drift, each line's offset and slope) to check each line;
    /// false is the paper's sensor-off.
    #[arg(long, value_name = "BOOL")]
    pub monitor_sensor: Option<bool>,
    /// A monitored line's tracking error above this, % of the range, warns the frame.
    #[arg(long)]
    pub monitor_max_error_pct: Option<f64>,
    /// Postfit with a monitored sensor: correct the slow drift between lines by each
    /// line's monitored offset and slope (true or false)
    #[arg(long, value_name = "BOOL")]
    pub track_drift: Option<bool>,
}

impl SettingsSet {
    /// The update as the API's message: unset flags stay unset.
    pub fn to_pb(&self) -> pb::ScanSettings {
        pb::ScanSettings {
            range_um: self.range_um,
            offset_um: self.offset_um,
            y_offset_um: self.y_offset_um,
            pixels: self.pixels,
            lines: self.lines,
            line_rate_hz: self.line_rate_hz,
            prescan_cycles: self.prescan_cycles,
            fit_order: self.fit_order,
            fit_order_mode: self
                .fit_order_mode
                .map_or(pb::FitOrderMode::Unspecified, Into::into)
                as i32,
            fit_continuous: self.fit_continuous,
            refine_iterations: self.refine_iterations,
            refit_policy: self
                .refit_policy
                .map_or(pb::RefitPolicy::Unspecified, Into::into) as i32,
            refit_max_age_s: self.refit_max_age_s,
            lead_in_cycles: self.lead_in_cycles,
            drive_mode: self
                .drive_mode
                .map_or(pb::DriveMode::Unspecified, Into::into) as i32,
            monitor_sensor: self.monitor_sensor,
            monitor_max_error_pct: self.monitor_max_error_pct,
            track_drift: self.track_drift,
        }
    }
}

/// `--drive-mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DriveModeArg {
    /// Prescan + fit, then the fitted drive open-loop (undistorted and sharp).
    Postfit,
    /// The regular scan: a linear triangle, no compensation (sharp, distorted).
    OpenLoop,
    /// The high-gain PID on the sensor throughout (undistorted, blurred by noise).
    ClosedLoop,
}

impl From<DriveModeArg> for pb::DriveMode {
    fn from(m: DriveModeArg) -> Self {
        match m {
            DriveModeArg::Postfit => Self::Postfit,
            DriveModeArg::OpenLoop => Self::OpenLoop,
            DriveModeArg::ClosedLoop => Self::ClosedLoop,
        }
    }
}

/// `--fit-order-mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FitOrderModeArg {
    /// Always `--fit-order`.
    Fixed,
    /// The lowest order whose drive is close to the order-5 drive.
    Auto,
}

impl From<FitOrderModeArg> for pb::FitOrderMode {
    fn from(m: FitOrderModeArg) -> Self {
        match m {
            FitOrderModeArg::Fixed => Self::Fixed,
            FitOrderModeArg::Auto => Self::Auto,
        }
    }
}

/// `--refit-policy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RefitPolicyArg {
    /// Prescan + fit before every frame (the paper's scheme).
    BeforeEveryFrame,
    /// Frames use the fit in force.
    Never,
    /// Refit when the fit is older than --refit-max-age-s.
    IfOlderThan,
}

impl From<RefitPolicyArg> for pb::RefitPolicy {
    fn from(p: RefitPolicyArg) -> Self {
        match p {
            RefitPolicyArg::BeforeEveryFrame => Self::BeforeEveryFrame,
            RefitPolicyArg::Never => Self::Never,
            RefitPolicyArg::IfOlderThan => Self::IfOlderThan,
        }
    }
}

/// `fit …`
#[derive(Debug, Subcommand)]
pub enum FitCommand {
    /// The fit in force.
    Get,
    /// Override the fit in force with coefficients from a file.
    #[command(
        long_about = "Override the fit in force with coefficients from a JSON file: either \
                      {\"forward\":[c0,c1,..],\"backward\":[c0,..]} (volts, c0 first, 3..6 \
                      coefficients each), or what `postfitctl fit get --json` prints \
                      (its other fields are ignored), so get -> edit -> set round-trips."
    )]
    Set {
        /// The JSON file (`-` for standard input).
        #[arg(long, value_name = "FIT.json")]
        file: PathBuf,
        /// Keep this fit through later frames instead of refitting.
        #[arg(long)]
        lock: bool,
    },
    /// A prescan (the last, or a named one): cycles, duration, tracking error, and the
    /// fit residual of each order 2..5 (`--json` adds the averaged drive).
    Prescan {
        /// The prescan's id ("prescan-…"); the last one when left out.
        id: Option<String>,
    },
}

/// `frame …`
#[derive(Debug, Subcommand)]
pub enum FrameCommand {
    /// Start acquiring a frame (postfit: by the refit policy, prescan + fit first).
    Start {
        /// Follow the job to its end with a progress bar.
        #[arg(long)]
        watch: bool,
        /// This frame's drive mode (default: the scan settings' drive_mode).
        #[arg(long, value_enum)]
        drive_mode: Option<DriveModeArg>,
    },
}

/// `frames list`: which frames, and how many.
#[derive(Debug, Args)]
pub struct FramesList {
    /// At most this many, the newest (0 = all).
    #[arg(long, default_value_t = 0)]
    pub limit: u32,
    /// Only frames taken in this drive mode.
    #[arg(long, value_enum)]
    pub drive_mode: Option<DriveModeArg>,
    /// Only frames completed at or after this time: RFC 3339
    /// (`2026-12-24T09:00:00Z`) or a date (`2026-12-24`, its start in UTC).
    #[arg(long, value_parser = parse_since)]
    pub since: Option<prost_types::Timestamp>,
    /// Only frames completed before this time (RFC 3339), or up to the end of this
    /// date (`2026-12-24`: the whole day in UTC, so `--since D --until D` is day D).
    #[arg(long, value_parser = parse_until)]
    pub until: Option<prost_types::Timestamp>,
}

/// A time as `--since` takes it (a date: its start).
fn parse_since(text: &str) -> Result<prost_types::Timestamp, String> {
    parse_time(text, 0)
}

/// A time as `--until` takes it (a date: the start of the next day).
fn parse_until(text: &str) -> Result<prost_types::Timestamp, String> {
    parse_time(text, 86_400)
}

/// RFC 3339, or a date `YYYY-MM-DD` (UTC) moved on by `date_end_s`.
fn parse_time(text: &str, date_end_s: i64) -> Result<prost_types::Timestamp, String> {
    let date_only = text.len() == 10 && text.as_bytes().get(4) == Some(&b'-');
    let mut t: prost_types::Timestamp = text.parse().map_err(|_| {
        format!(
            "{text:?} is not a time: give RFC 3339 (2026-12-24T09:00:00Z) or a date (2026-12-24)"
        )
    })?;
    if date_only {
        t.seconds += date_end_s;
    }
    Ok(t)
}

/// `frames …`
#[derive(Debug, Subcommand)]
pub enum FramesCommand {
    /// Stored frames, newest first (fetched a page of ListFrames at a time).
    List(FramesList),
    /// One stored frame; optionally its channels as GSF files and a PNG picture.
    Get(FramesGet),
    /// Follow a frame's lines as they are acquired (the lines so far first), one line
    /// of output each; ends with the frame.
    Watch {
        /// A frame id, or the id of the job acquiring it; the frame being acquired
        /// when left out.
        id: Option<String>,
    },
}

/// `frames get ID …`
#[derive(Debug, Args)]
pub struct FramesGet {
    /// The frame's id ("frame-…").
    pub id: String,
    /// Write `<ID>-trace.gsf` and `<ID>-retrace.gsf` (Gwyddion Simple Field, metres)
    /// into this directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub gsf: Option<PathBuf>,
    /// Render the channel as a PNG picture (the name must end in .png): height colour
    /// map with a colour bar in nm, axes and a scale bar in µm, one block of pixels per
    /// data pixel, line 0 at the top (as Gwyddion shows it).
    #[arg(long, value_name = "FILE")]
    pub png: Option<PathBuf>,
    /// The channel of the picture.
    #[arg(long, value_enum, default_value_t = ChannelArg::Trace)]
    pub channel: ChannelArg,
    /// Subtract the least-squares mean plane from the picture (the GSF files stay raw).
    #[arg(long)]
    pub level: bool,
    /// Colour map of the picture.
    #[arg(long, value_enum, default_value_t = ColormapArg::Viridis)]
    pub colormap: ColormapArg,
}

/// `--channel`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ChannelArg {
    /// Forward half lines.
    Trace,
    /// Backward half lines.
    Retrace,
}

/// `--colormap`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ColormapArg {
    /// Perceptually uniform, colour-blind safe (matplotlib's default).
    Viridis,
    /// Black - brown - gold - white, like Gwyddion's default palette.
    Gold,
    /// Black to white.
    Gray,
}

/// `job …`
#[derive(Debug, Subcommand)]
pub enum JobCommand {
    /// A job's state and progress.
    Get {
        /// The job's id ("job-…").
        id: String,
    },
    /// Cancel a job (the scanner is parked safely).
    Cancel {
        /// The job's id.
        id: String,
    },
}

/// `control …`
#[derive(Debug, Subcommand)]
pub enum ControlCommand {
    /// Take the control lease; prints its id (pass it with --lease or POSTFIT_LEASE).
    Acquire {
        /// Who asks (shown to others refused while the lease is held).
        #[arg(long, default_value = "postfitctl")]
        holder: String,
        /// Lease duration, s (0 = the daemon's default, 10 s).
        #[arg(long, default_value_t = 0.0)]
        duration_s: f64,
    },
    /// Extend a held lease; without --duration-s by its own duration (as acquired or
    /// last renewed), so a renewal never shortens it unless asked to.
    Renew {
        /// The lease id (default: --lease / POSTFIT_LEASE).
        id: Option<String>,
        /// New duration from now, s, which becomes the lease's own (0 = the lease's own
        /// duration).
        #[arg(long, default_value_t = 0.0)]
        duration_s: f64,
    },
    /// Give a lease back; with --force (admin token), free whoever's lease it is.
    Release {
        /// The lease id (default: --lease / POSTFIT_LEASE; not needed with --force).
        id: Option<String>,
        /// Free the lease in force whoever holds it (admin role).
        #[arg(long)]
        force: bool,
    },
}

/// `sim …`
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Inject (or clear, with `none`) a fault of the simulated hardware.
    Fault {
        /// The fault.
        #[arg(value_enum)]
        fault: SimFaultArg,
        /// Arm it to strike when a job next enters this phase instead of now: starting,
        /// approach, prescan, fit, refine, lead-in, line, saving or parking; `refine I`
        /// and `line I` name the I-th (1-based), e.g. --at-phase "line 3", and
        /// `prescan I` the I-th line of the prescan's recording.
        #[arg(long, value_name = "PHASE")]
        at_phase: Option<String>,
    },
    /// Switch the simulated drift (warm-up, creep, wander) on or off.
    Drift {
        /// on or off.
        #[arg(value_enum)]
        state: OnOff,
    },
    /// The simulator's ground truth of a frame: true x positions and truth metrics.
    Truth {
        /// The frame's id.
        frame_id: String,
    },
    /// Let simulated time pass with the scanner at rest (virtual clock only).
    Advance {
        /// How long, s (> 0, at most one day).
        seconds: f64,
    },
}

/// `sim fault`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SimFaultArg {
    /// Clear the injected fault.
    None,
    /// The sensor stops answering.
    Dropout,
    /// The sensor reads full scale.
    Saturation,
    /// The drive is stuck at its last value.
    Stuck,
    /// The driver panics at its next sample (tests the daemon's supervision).
    Panic,
}

impl From<SimFaultArg> for pb::SimFault {
    fn from(f: SimFaultArg) -> Self {
        match f {
            SimFaultArg::None => Self::None,
            SimFaultArg::Dropout => Self::SensorDropout,
            SimFaultArg::Saturation => Self::SensorSaturation,
            SimFaultArg::Stuck => Self::StuckDrive,
            SimFaultArg::Panic => Self::DevicePanic,
        }
    }
}

/// `sim drift on|off`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnOff {
    /// Enabled.
    On,
    /// Disabled.
    Off,
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn settings_set_leaves_unset_flags_unset() {
        let cli = Cli::try_parse_from([
            "postfitctl",
            "settings",
            "set",
            "--pixels",
            "64",
            "--offset-um",
            "-1.5",
            "--y-offset-um",
            "-2.25",
            "--refit-policy",
            "if-older-than",
            "--fit-continuous",
            "false",
        ])
        .expect("valid");
        let Command::Settings(SettingsCommand::Set(set)) = cli.command else {
            panic!("settings set");
        };
        let pb = set.to_pb();
        assert_eq!(pb.pixels, Some(64));
        assert_eq!(pb.offset_um, Some(-1.5));
        assert_eq!(pb.y_offset_um, Some(-2.25));
        assert_eq!(pb.fit_continuous, Some(false));
        assert_eq!(pb.refit_policy, pb::RefitPolicy::IfOlderThan as i32);
        assert_eq!(pb.fit_order_mode, pb::FitOrderMode::Unspecified as i32);
        assert_eq!(
            (pb.lines, pb.range_um, pb.lead_in_cycles),
            (None, None, None)
        );
    }
}
