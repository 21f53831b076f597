//! `postfit-sim`: the simulated scanner, offline.
//!
//! - `postfit-sim compare` runs the paper's comparison (open loop, low- and
//!   high-gain PID, postfit of orders 2..5, continuous, refined; fit residuals; drift;
//!   speed) and prints it as a table or, with `--json`, one JSON object a line.
//! - `postfit-sim plant` plays a user's drive waveform on the simulated plant (sensor
//!   off) and writes the motion, so a waveform can be tried before it meets hardware.
//! - `postfit-sim load` starts the real daemon on loopback and measures frames under
//!   200 `WatchStatus` streams and a stalled client, and `GetStatus` latency at
//!   1 000 requests/s ([`crate::load`](mod@crate::load)).
//! - `postfit-sim slow-disk` starts the real daemon on loopback with every `fsync`
//!   slowed and reports the device thread's lateness across a frame save
//!   ([`crate::slow_disk`](mod@crate::slow_disk)).
//! - `postfit-sim probe` plays an adversary against a running daemon on loopback
//!   (answers with pixels never read, idle connections, the largest frame) and
//!   reports what it answered and its memory ([`crate::probe`](mod@crate::probe)).
//! - `postfit-sim fig5` takes the paper's Fig. 5 through the daemon: one frame of the
//!   same grating in each drive mode, side by side, with their figures ([`crate::fig5`](mod@crate::fig5)).
//! - `postfit-sim envelope` maps the scheme's operating envelope through the daemon: a
//!   grid of frames over line rate × range in each drive mode, two frames a cell on a
//!   fresh daemon (virtual clock), written as JSON, CSV and heat maps
//!   ([`crate::envelope`](mod@crate::envelope)).
//!
//! | module | owns |
//! |---|---|
//! | [`report`] | the comparison as rows, its timing, and the paper's figures as PNGs |
//! | [`load`](mod@load) | the load benchmark against the in-process daemon |
//! | [`slow_disk`](mod@slow_disk) | the device's lateness across a slowed frame save |
//! | [`probe`](mod@probe) | an adversary against a running daemon, and the daemon's memory |
//! | [`fig5`](mod@fig5) | Fig. 5 through the daemon: the three drive modes side by side |
//! | [`envelope`](mod@envelope) | the grid of frames over rate × range × mode through the daemon, its files and heat maps |
//!
//! `compare`, `plant`, `params` and `refine-sweep` use only `postfit-core`; `load`,
//! `slow-disk`, `fig5` and `envelope` run the daemon (`postfit`) and talk to it through
//! its public API.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};

use postfit_core::experiment::{Method, Rig, Scenario};
use postfit_core::physics::{HysteresisModel, PlantParams, ScannerParams};

use crate::report::Row;

mod envelope;
mod fig5;
mod load;
mod probe;
mod report;
mod slow_disk;

#[derive(Parser)]
#[command(
    version,
    about = "The postfit scanner simulator, offline: the paper's comparison, and a plant to try drive waveforms on"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The paper's Fig. 5 through the daemon: the same grating imaged open-loop,
    /// closed-loop and postfit (virtual clock), side by side, with their figures.
    Fig5(Fig5Args),
    /// Compare open loop, PID and postfit on the simulated scanner.
    Compare(CompareArgs),
    /// Play a drive waveform (CSV `t_s,drive_v`) on the simulated plant, sensor off.
    Plant(PlantArgs),
    /// Print the simulator's default parameters as TOML, a starting point for `--params`.
    Params(ParamsArgs),
    /// Measure postfit accuracy against the number of learning iterations K, for
    /// continuous fits of order 4 and 5 (how the default K was chosen).
    RefineSweep(SweepArgs),
    /// Start the daemon in-process on loopback and measure it under load: frames with
    /// and without 200 WatchStatus readers and a stalled client (real-time and virtual
    /// clock), and GetStatus latency at 1000 requests/s from 8 clients.
    Load(LoadArgs),
    /// Start the daemon in-process on loopback (real-time clock, temporary data
    /// directory) with every fsync slowed, and report the device thread's lateness and
    /// a command's round trip while frames are saved.
    SlowDisk(SlowDiskArgs),
    /// Play an adversary against a running daemon on loopback (virtual clock: the
    /// probe takes its own frames): answers with pixels never read on one connection,
    /// TCP connections that send nothing, and optionally the largest frame; reports
    /// what the daemon answered and its memory (VmRSS, VmHWM).
    Probe(ProbeArgs),
    /// Serve the simulated scanner behind the DAQ protocol (postfit.daq.v1), as a DAQ
    /// box beside real hardware would: the loop runs here, blocks are clocked out at
    /// the sample rate (real-time) or as fast as they come (virtual), a link model adds
    /// latency and jitter, and a watchdog ramps the drive to rest when the host goes
    /// silent. postfitd drives it with `device.kind = "remote"`.
    DaqServer(DaqServerArgs),
    /// Map the operating envelope through the daemon: frames over a grid of line rate
    /// × range in each drive mode (virtual clock, drift on, a fresh daemon per cell,
    /// two frames a cell: the first and the steady state); writes envelope.json,
    /// envelope.csv and a heat-map PNG per mode, and prints a summary.
    Envelope(EnvelopeArgs),
}

#[derive(Args)]
struct DaqServerArgs {
    /// Address to serve on.
    #[arg(long, default_value = "127.0.0.1:50061", value_name = "ADDR")]
    listen: std::net::SocketAddr,
    /// Mean one-way delay the link adds to every message, ms.
    #[arg(long, default_value_t = 0.0, value_name = "MS")]
    latency_ms: f64,
    /// Most the delay departs from the mean, either way (uniform), ms.
    #[arg(long, default_value_t = 0.0, value_name = "MS")]
    jitter_ms: f64,
    /// `realtime` (blocks clocked out at the sample rate; late blocks are underruns)
    /// or `virtual` (as fast as they come).
    #[arg(long, default_value = "realtime", value_parser = ["realtime", "virtual"])]
    clock: String,
    /// The watchdog when the host asks for none, and the most it may ask for, ms.
    #[arg(long, default_value_t = 200, value_name = "MS")]
    watchdog_ms: u64,
    /// The drive the watchdog ramps to, V.
    #[arg(long, default_value_t = 0.0, value_name = "V")]
    rest_v: f64,
    /// The watchdog ramp's slew rate, V/s.
    #[arg(long, default_value_t = 300.0, value_name = "V_PER_S")]
    safe_slew_v_per_s: f64,
    /// Blocks the host is asked to keep queued ahead.
    #[arg(long, default_value_t = 4, value_name = "N")]
    queue_blocks: usize,
    /// Simulator parameters (TOML, as for `compare --params`).
    #[arg(long, value_name = "FILE")]
    params: Option<PathBuf>,
    /// Seed of the simulator's noise and drift and of the link's jitter.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Serve TLS with this certificate chain (PEM); needs --tls-key. Hosts then
    /// connect to `https://…` (`remote.tls_ca` trusting its CA).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Ask every host for a certificate signed by this CA (PEM), and refuse one
    /// without (mutual TLS; the daemon's `remote.tls_cert` and `remote.tls_key`).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
}

#[derive(Args)]
struct EnvelopeArgs {
    /// Directory for envelope.json, envelope.csv and envelope-<mode>.png (created if
    /// missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Simulator parameters (TOML, as for `compare --params`); drift is on whatever
    /// they say.
    #[arg(long, value_name = "FILE")]
    params: Option<PathBuf>,
    /// Seed of the simulator's noise and drift (0 ..= 2^64 − 1).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1,
        allow_negative_numbers = true
    )]
    seed: i128,
    /// Line rates, lines/s, comma-separated, in order; a rate the daemon refuses for a
    /// scan is skipped there, with its reason.
    #[arg(
        long,
        value_name = "HZ,…",
        value_delimiter = ',',
        default_values_t = [0.25, 0.5, 1.0, 2.0, 4.0, 10.0, 20.0, 40.0],
        allow_negative_numbers = true
    )]
    rates: Vec<f64>,
    /// Scan ranges, µm, comma-separated (centred on the default offset); a range the
    /// daemon refuses (beyond the stroke) is a failed cell, with its error.
    #[arg(
        long,
        value_name = "UM,…",
        value_delimiter = ',',
        default_values_t = [0.5, 1.0, 2.0, 5.0, 10.0, 18.0],
        allow_negative_numbers = true
    )]
    ranges: Vec<f64>,
    /// Drive modes, comma-separated.
    #[arg(
        long,
        value_name = "MODE,…",
        value_delimiter = ',',
        value_enum,
        default_values_t = [envelope::Mode::Postfit, envelope::Mode::OpenLoop, envelope::Mode::ClosedLoop]
    )]
    modes: Vec<envelope::Mode>,
    /// Lines per frame.
    #[arg(long, value_name = "N", default_value_t = 16)]
    lines: u32,
    /// Pixels per line.
    #[arg(long, value_name = "N", default_value_t = 256)]
    pixels: u32,
}

#[derive(Args)]
struct ProbeArgs {
    /// The daemon, HOST:PORT on loopback.
    #[arg(long, value_name = "HOST:PORT")]
    addr: std::net::SocketAddr,
    /// The daemon's process id (default: the process listening on --addr's port).
    #[arg(long, value_name = "PID")]
    pid: Option<u32>,
    /// Unread-answer cases, PIXELSxLINES:CALLS[@CONNECTIONS][/get|/watch|/download]
    /// (calls spread round-robin over that many connections, default 1; GetFrame with
    /// pixels, a WatchFrame replay or a GSF download, default get), comma-separated
    /// (empty: none).
    #[arg(long, value_name = "CASES", default_value = "256x256:600,1024x1024:40")]
    unread: String,
    /// How long the unread answers are held before the adversary closes, s (0: at
    /// once); its connections send nothing meanwhile.
    #[arg(long, value_name = "S", default_value_t = 0.0)]
    hold_s: f64,
    /// Idle TCP connections that send nothing (0: none).
    #[arg(long, value_name = "N", default_value_t = 500)]
    idle: usize,
    /// Where the idle connections go (default: --addr; the metrics port, e.g.
    /// 127.0.0.1:9464, for the silent-metrics case).
    #[arg(long, value_name = "HOST:PORT")]
    idle_to: Option<std::net::SocketAddr>,
    /// The loopback address the idle connections come from (e.g. 127.0.0.2, so that
    /// the fresh client, from 127.0.0.1, is another peer); default: the system's.
    #[arg(long, value_name = "IP")]
    idle_from: Option<std::net::IpAddr>,
    /// The idle connections each send one complete HTTP/1.1 request (the page, or
    /// /metrics on another port), then a header line every 5 s.
    #[arg(long)]
    slowloris: bool,
    /// When to count the idle connections still open, s after the last connected.
    #[arg(
        long,
        value_name = "S,S",
        value_delimiter = ',',
        default_value = "5,25"
    )]
    idle_check_s: Vec<f64>,
    /// Also take the largest frame (2048 x 3072) and GetFrame it with its pixels.
    #[arg(long)]
    largest: bool,
    /// Longest wait for one frame job, s.
    #[arg(long, value_name = "S", default_value_t = 600.0)]
    frame_timeout_s: f64,
}

#[derive(Args)]
struct Fig5Args {
    /// Directory for fig5.png, fig5.json and the daemon's data (the frames' GSF files).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Pixels per line (the fine ridges need ≤ 15 nm a pixel: 2048 over 18 µm).
    #[arg(long, value_name = "N", default_value_t = 2048)]
    pixels: u32,
    /// Lines per frame (256 at 4 lines/s: 64 s of device time, as the paper's).
    #[arg(long, value_name = "N", default_value_t = 256)]
    lines: u32,
    /// Seed of the simulator's noise and drift (0 ..= 2^64 − 1).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1,
        allow_negative_numbers = true
    )]
    seed: i128,
    /// The rows as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ParamsArgs {
    /// The hysteresis model: `bouc-wen` (the paper's, the default) or
    /// `prandtl-ishlinskii` (play operators, with 1 %/decade of creep).
    #[arg(long, value_enum, default_value_t = Hysteresis::BoucWen)]
    hysteresis: Hysteresis,
}

/// The simulator's hysteresis models, as `--hysteresis` names them.
#[derive(Clone, Copy, clap::ValueEnum)]
enum Hysteresis {
    /// Bouc–Wen, eq. (2) of the paper.
    #[value(alias = "bouc_wen")]
    BoucWen,
    /// Prandtl–Ishlinskii play operators, plus logarithmic creep.
    #[value(alias = "prandtl_ishlinskii")]
    PrandtlIshlinskii,
}

impl From<Hysteresis> for HysteresisModel {
    fn from(h: Hysteresis) -> Self {
        match h {
            Hysteresis::BoucWen => Self::BoucWen,
            Hysteresis::PrandtlIshlinskii => Self::PrandtlIshlinskii,
        }
    }
}

#[derive(Args)]
struct SlowDiskArgs {
    /// Pixels per line.
    #[arg(long, value_name = "N", default_value_t = 32)]
    pixels: u32,
    /// Lines per frame.
    #[arg(long, value_name = "N", default_value_t = 8)]
    lines: u32,
    /// Line rate, lines/s.
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    line_rate: f64,
    /// Delay added to every file and directory sync of the frame store, ms.
    #[arg(long, value_name = "MS", default_value_t = 200)]
    sync_delay_ms: u64,
    /// Frames, one after another.
    #[arg(long, value_name = "N", default_value_t = 3)]
    frames: usize,
    /// Longest wait for one frame, s.
    #[arg(long, value_name = "S", default_value_t = 120.0)]
    timeout_s: f64,
    /// One JSON object a line instead of a table.
    #[arg(long)]
    json: bool,
}

// Numeric arguments accept a leading `-` (`allow_negative_numbers`), so that a
// negative value reaches the validation below and is refused with a message that says
// what is allowed, instead of clap taking `-4` for an unknown flag.

#[derive(Args)]
struct SweepArgs {
    /// Scan line rate, lines per second (> 0); repeat for several (default: 4 and 10).
    #[arg(long = "line-rate", value_name = "HZ", allow_negative_numbers = true)]
    line_rates: Vec<f64>,
    /// Largest K measured.
    #[arg(long, default_value_t = 5)]
    max_k: usize,
    /// Simulator parameters (TOML, as for `compare --params`).
    #[arg(long, value_name = "FILE")]
    params: Option<PathBuf>,
    /// Seed of every noise source and of the drift (0 ..= 2^64 − 1).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1,
        allow_negative_numbers = true
    )]
    seed: i128,
    /// One JSON object a line instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct CompareArgs {
    /// Scan line rate, lines per second (> 0); repeat for several (default: 4 and 10).
    #[arg(long = "line-rate", value_name = "HZ", allow_negative_numbers = true)]
    line_rates: Vec<f64>,
    /// Displacement sensor noise σ, nm RMS (≥ 0) [default: the params' `sensor.noise_um`,
    /// 100 nm by default].
    #[arg(long, value_name = "N", allow_negative_numbers = true)]
    sigma_nm: Option<f64>,
    /// Seed of every noise source and of the drift (0 ..= 2^64 − 1).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1,
        allow_negative_numbers = true
    )]
    seed: i128,
    /// Learning iterations of the `postfit_refined` method (with 0 that row is the
    /// unrefined order-5 continuous fit, `postfit_order5_continuous`).
    #[arg(long, value_name = "K")]
    refinements: Option<usize>,
    /// Simulator parameters (TOML; `postfit-sim params [--hysteresis prandtl-ishlinskii]`
    /// prints a complete file to start from).
    #[arg(long, value_name = "FILE")]
    params: Option<PathBuf>,
    /// One JSON object a line instead of a table.
    #[arg(long)]
    json: bool,
    /// Write the paper's figures (Fig. 3, 4, 6) as PNGs into this directory (created
    /// if missing; checked before the comparison runs); Fig. 3 for both hysteresis
    /// models.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// Leave out the timing rows (they depend on the machine).
    #[arg(long)]
    no_timing: bool,
    /// The gains of the prescan and of the `pid_high` row: `high` (the paper's
    /// high-gain tuning, the default), `moderate` (two fifths of its integral gain,
    /// four sevenths of its derivative), `gentle` (a tenth of its integral gain, no
    /// derivative) or `schedule` (the daemon's default schedule: gentle below 3
    /// lines/s, moderate from 3, high from 7 lines/s).
    #[arg(long, value_enum, default_value_t = PrescanGains::High)]
    prescan_gains: PrescanGains,
}

/// Which PID gains `compare` prescans with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum PrescanGains {
    /// The paper's high-gain tuning at every rate.
    High,
    /// The moderate tuning at every rate.
    Moderate,
    /// The gentle tuning at every rate.
    Gentle,
    /// The daemon's default schedule over the line rate.
    Schedule,
}

impl PrescanGains {
    /// The gains at `line_rate_hz`.
    fn at(self, line_rate_hz: f64) -> postfit_core::control::PidGains {
        use postfit_core::control::{PidGains, PidSchedule};
        match self {
            Self::High => PidGains::HIGH,
            Self::Moderate => PidGains::MODERATE,
            Self::Gentle => PidGains::GENTLE,
            Self::Schedule => PidSchedule::default().gains(line_rate_hz),
        }
    }
}

#[derive(Args)]
struct LoadArgs {
    /// Pixels per line of the real-time frame.
    #[arg(long, value_name = "N", default_value_t = 64)]
    realtime_pixels: u32,
    /// Lines of the real-time frame.
    #[arg(long, value_name = "N", default_value_t = 32)]
    realtime_lines: u32,
    /// Line rate of the real-time frame, lines/s.
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    realtime_line_rate: f64,
    /// Frames per real-time scenario (one daemon, one after another).
    #[arg(long, value_name = "N", default_value_t = 1)]
    realtime_frames: usize,
    /// Pixels per line of the virtual-clock frame.
    #[arg(long, value_name = "N", default_value_t = 256)]
    virtual_pixels: u32,
    /// Lines of the virtual-clock frame.
    #[arg(long, value_name = "N", default_value_t = 256)]
    virtual_lines: u32,
    /// Line rate of the virtual-clock frame, lines/s.
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 4.0,
        allow_negative_numbers = true
    )]
    virtual_line_rate: f64,
    /// Frames per virtual-clock scenario.
    #[arg(long, value_name = "N", default_value_t = 5)]
    virtual_frames: usize,
    /// WatchStatus readers in the loaded frame scenarios.
    #[arg(long, value_name = "N", default_value_t = 200)]
    streams: usize,
    /// HTTP/2 connections the readers share, round robin [default: one per reader].
    #[arg(long, value_name = "N")]
    connections: Option<usize>,
    /// Leave out the client that opens WatchStatus and WatchTelemetry and never reads.
    #[arg(long)]
    no_stalled: bool,
    /// The stalled client's HTTP/2 window (stream and connection), bytes: what its
    /// transport takes in before the daemon's side backs up (65535 is HTTP/2's default).
    #[arg(long, value_name = "BYTES", default_value_t = 65_535)]
    stalled_window: u32,
    /// GetStatus clients, one connection each.
    #[arg(long, value_name = "N", default_value_t = 8)]
    status_clients: usize,
    /// GetStatus requests per second over all clients.
    #[arg(
        long,
        value_name = "HZ",
        default_value_t = 1000.0,
        allow_negative_numbers = true
    )]
    status_rate: f64,
    /// Measured seconds of each GetStatus run.
    #[arg(
        long,
        value_name = "S",
        default_value_t = 10.0,
        allow_negative_numbers = true
    )]
    status_duration_s: f64,
    /// Unmeasured seconds before it, at the same pace.
    #[arg(
        long,
        value_name = "S",
        default_value_t = 1.0,
        allow_negative_numbers = true
    )]
    status_warmup_s: f64,
    /// Skip the GetStatus run during a real-time frame (keep the idle one).
    #[arg(long)]
    no_status_during_frame: bool,
    /// Skip the real-time frame scenarios.
    #[arg(long)]
    no_realtime: bool,
    /// Skip the virtual-clock frame scenarios.
    #[arg(long)]
    no_virtual: bool,
    /// Skip the GetStatus latency runs.
    #[arg(long)]
    no_status: bool,
    /// Seed of the simulator (0 ..= 2^64 − 1).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1,
        allow_negative_numbers = true
    )]
    seed: i128,
    /// Longest one frame may take, s; a hung run ends with an error.
    #[arg(
        long,
        value_name = "S",
        default_value_t = 120.0,
        allow_negative_numbers = true
    )]
    timeout_s: f64,
    /// One JSON object a line (`table`: `load_frame`, `load_status`, `load_check`)
    /// instead of tables.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct PlantArgs {
    /// The drive waveform: CSV with a header and columns `t_s,drive_v`, times
    /// increasing. Played as a DAC would: row i starts at DAC sample
    /// s_i = round((t_i − t_0)/dt) and is held until the next row's sample (rows on the
    /// same sample: the later wins); output runs from sample 0 to s_last inclusive, so
    /// the last row plays for one sample. At most 100 000 000 samples (1000 s at
    /// 100 kHz).
    #[arg(long, value_name = "FILE.csv")]
    drive: PathBuf,
    /// Simulator parameters as TOML (`postfit-sim params` prints the defaults, with
    /// sections `[plant]`, `[sensor]`, `[drift]`, `[grating]`); keys left out keep
    /// their defaults, unknown keys are refused.
    #[arg(long, value_name = "FILE.toml")]
    params: Option<PathBuf>,
    /// Where to write `t_s,drive_v,x_um,h_um,drive_cmd_v`, one row per DAC sample
    /// (default: stdout): the sample's start time, the voltage applied at the piezo
    /// during it (clamped to the drive limits, DAC-quantised, with amplifier noise),
    /// the true position and the hysteresis state at its start, and the commanded
    /// value from the waveform.
    #[arg(long, value_name = "FILE.csv")]
    out: Option<PathBuf>,
    /// Seed of the amplifier noise and the drift (0 ..= 2^64 − 1).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 1,
        allow_negative_numbers = true
    )]
    seed: i128,
    /// Switch the drift off (warm-up, creep, wander).
    #[arg(long)]
    no_drift: bool,
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // The reader went away (`postfit-sim compare | head`): not an error.
        Err(e) if is_broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("postfit-sim: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain()
        .filter_map(|c| c.downcast_ref::<std::io::Error>())
        .any(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
}

/// Writes `text` to stdout, returning (not panicking on) a closed pipe.
fn out(text: &str) -> Result<()> {
    use std::io::Write;
    let mut stdout = std::io::stdout().lock();
    stdout.write_all(text.as_bytes())?;
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Compare(args) => compare(args),
        Command::Plant(args) => plant(args),
        Command::RefineSweep(args) => refine_sweep(args),
        Command::Load(args) => load(args),
        Command::SlowDisk(args) => slow_disk(args),
        Command::Fig5(args) => fig5(args),
        Command::Probe(args) => probe(args),
        Command::Envelope(args) => envelope(args),
        Command::DaqServer(args) => daq_server(args),
        Command::Params(args) => out(&toml::to_string_pretty(&ScannerParams {
            plant: PlantParams::preset(args.hysteresis.into()),
            ..ScannerParams::default()
        })?),
    }
}

/// The seed as the simulator takes it.
fn seed(seed: i128) -> Result<u64> {
    u64::try_from(seed).map_err(|_| {
        anyhow::anyhow!("--seed must be a whole number from 0 to 18446744073709551615, got {seed}")
    })
}

/// The line rates to run: the default pair when none is given; each must be finite and
/// > 0; a repeated value is run once, at its first place.
fn line_rates(given: &[f64]) -> Result<Vec<f64>> {
    if given.is_empty() {
        return Ok(vec![4.0, 10.0]);
    }
    let mut rates: Vec<f64> = Vec::with_capacity(given.len());
    for &rate in given {
        if !(rate.is_finite() && rate > 0.0) {
            bail!("--line-rate must be a number > 0, got {rate}");
        }
        if !rates.contains(&rate) {
            rates.push(rate);
        }
    }
    Ok(rates)
}

fn refine_sweep(args: SweepArgs) -> Result<()> {
    let rates = line_rates(&args.line_rates)?;
    let seed = seed(args.seed)?;
    let scanner = load_params(args.params.as_deref())?;
    if !args.json {
        out("RMS position error (% of range) after K learning iterations, continuous fits\n")?;
    }
    for rate in rates {
        let scenario = Scenario {
            scanner: scanner.clone(),
            line_rate_hz: rate,
            seed,
            ..Scenario::default()
        };
        for order in [4, 5] {
            let sweep = scenario.refinement_sweep(order, args.max_k)?;
            if args.json {
                for (k, m) in sweep.iter().enumerate() {
                    let row = serde_json::json!({
                        "table": "refine_sweep", "line_rate_hz": rate, "order": order, "iterations": k,
                        "rms_error_pct": m.rms_error_pct(), "max_error_pct": m.max_error_pct(),
                    });
                    out(&format!("{row}\n"))?;
                }
            } else {
                let cells: Vec<String> = sweep
                    .iter()
                    .enumerate()
                    .map(|(k, m)| format!("K={k}: {:.3}", m.rms_error_pct()))
                    .collect();
                out(&format!(
                    "{rate:>6.2} lines/s, order {order}:  {}\n",
                    cells.join("  ")
                ))?;
            }
        }
    }
    Ok(())
}

/// `postfit-sim daq-server`: serves until Ctrl-C.
fn daq_server(args: DaqServerArgs) -> Result<()> {
    use postfit::daq::LinkModel;
    use postfit::daq::server::{DaqServer, ServerConfig};
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let ms = |v: f64, name: &str| -> Result<std::time::Duration> {
        anyhow::ensure!(
            v.is_finite() && (0.0..=10_000.0).contains(&v),
            "--{name} = {v}: give 0 to 10000 ms"
        );
        Ok(std::time::Duration::from_secs_f64(v / 1e3))
    };
    anyhow::ensure!(
        (1..=postfit::device::MOST_QUEUE_BLOCKS).contains(&args.queue_blocks),
        "--queue-blocks = {}: give 1 to {}",
        args.queue_blocks,
        postfit::device::MOST_QUEUE_BLOCKS
    );
    let config = ServerConfig {
        params: load_params(args.params.as_deref())?,
        seed: args.seed,
        clock: if args.clock == "virtual" {
            postfit::device::ClockKind::Virtual
        } else {
            postfit::device::ClockKind::Realtime
        },
        link: LinkModel {
            latency: ms(args.latency_ms, "latency-ms")?,
            jitter: ms(args.jitter_ms, "jitter-ms")?,
            seed: args.seed,
        },
        watchdog: std::time::Duration::from_millis(args.watchdog_ms.clamp(20, 10_000)),
        rest_v: args.rest_v,
        safe_slew_v_per_s: args.safe_slew_v_per_s,
        queue_blocks: args.queue_blocks,
        min_block_samples: 1,
        tls: match (&args.tls_cert, &args.tls_key) {
            (Some(cert), Some(key)) => {
                let read = |flag: &str, path: &std::path::Path| {
                    std::fs::read(path).with_context(|| format!("--{flag} {}", path.display()))
                };
                Some(postfit::daq::server::ServerTls {
                    cert: read("tls-cert", cert)?,
                    key: read("tls-key", key)?,
                    client_ca: args
                        .tls_client_ca
                        .as_deref()
                        .map(|ca| read("tls-client-ca", ca))
                        .transpose()?,
                })
            }
            _ => None,
        },
    };
    let rt = runtime()?;
    rt.block_on(async move {
        let server = DaqServer::new(config.clone())?;
        let shutdown = tokio_util::sync::CancellationToken::new();
        let (addr, serving) = server.bind(args.listen, shutdown.clone()).await?;
        eprintln!(
            "postfit-sim daq-server: serving the simulated scanner on {}://{addr} ({} clock, link {} ± {} ms, watchdog {} ms); Ctrl-C stops",
            if config.tls.is_some() { "https" } else { "http" },
            args.clock,
            args.latency_ms,
            args.jitter_ms,
            config.watchdog.as_millis()
        );
        tokio::select! {
            r = tokio::signal::ctrl_c() => r?,
            r = serving => r??,
        }
        shutdown.cancel();
        Ok(())
    })
}

/// A runtime for a subcommand that drives a daemon.
fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the runtime")
}

/// A runtime for a subcommand that drives a daemon, and its progress lines on stderr,
/// timed from now.
fn runtime_with_progress() -> Result<(tokio::runtime::Runtime, impl Fn(&str))> {
    let runtime = runtime()?;
    let start = std::time::Instant::now();
    Ok((runtime, move |line: &str| {
        eprintln!("[{:6.1} s] {line}", start.elapsed().as_secs_f64())
    }))
}

fn fig5(args: Fig5Args) -> Result<()> {
    let config = fig5::Fig5Config {
        out: args.out,
        pixels: args.pixels,
        lines: args.lines,
        seed: seed(args.seed)?,
    };
    let (runtime, progress) = runtime_with_progress()?;
    let rows = runtime.block_on(fig5::run(&config, &progress))?;
    if args.json {
        out(&format!("{}\n", serde_json::to_string_pretty(&rows)?))
    } else {
        out(&fig5::render_text(&rows))
    }
}

fn envelope(args: EnvelopeArgs) -> Result<()> {
    let mut params = load_params(args.params.as_deref())?;
    if !params.drift.enabled {
        eprintln!(
            "postfit-sim: note: the envelope runs with drift on ([drift] enabled = false in the params is overridden)"
        );
        params.drift.enabled = true;
    }
    let config = envelope::EnvelopeConfig {
        out: args.out,
        params,
        params_file: args.params,
        seed: seed(args.seed)?,
        grid: envelope::Grid::new(
            &args.modes,
            &args.ranges,
            &args.rates,
            args.pixels,
            args.lines,
        )?,
    };
    let bar = indicatif::ProgressBar::new(config.grid.cells() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} cells {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let runtime = runtime()?;
    let report = runtime.block_on(envelope::run(&config, &|done, _, what| {
        bar.set_position(done as u64);
        bar.set_message(what.to_owned());
    }));
    bar.finish_and_clear();
    let report = report?;
    out(&envelope::render_text(&report))?;
    eprintln!(
        "wrote {}/envelope.json, envelope.csv and envelope-<mode>.png",
        config.out.display()
    );
    Ok(())
}

fn probe(args: ProbeArgs) -> Result<()> {
    let secs = |what: &str, s: f64| -> Result<std::time::Duration> {
        if !(s.is_finite() && s > 0.0 && s <= 3600.0) {
            bail!("{what} {s}: give a time in (0, 3600] s");
        }
        Ok(std::time::Duration::from_secs_f64(s))
    };
    let config = probe::ProbeConfig {
        addr: args.addr,
        pid: args.pid,
        unread: probe::parse_cases(&args.unread)?,
        idle_connections: args.idle,
        idle: probe::IdleConfig {
            to: args.idle_to.unwrap_or(args.addr),
            from: args.idle_from,
            slowloris: args.slowloris,
        },
        idle_checks: args
            .idle_check_s
            .iter()
            .map(|&s| secs("--idle-check-s", s))
            .collect::<Result<_>>()?,
        hold: if args.hold_s == 0.0 {
            std::time::Duration::ZERO
        } else {
            secs("--hold-s", args.hold_s)?
        },
        largest: args.largest,
        frame_timeout: secs("--frame-timeout-s", args.frame_timeout_s)?,
    };
    let (runtime, progress) = runtime_with_progress()?;
    let report = runtime.block_on(probe::run(&config, &progress))?;
    out(&probe::render_text(&report))
}

fn slow_disk(args: SlowDiskArgs) -> Result<()> {
    if !(args.line_rate.is_finite() && args.line_rate > 0.0) {
        bail!("--line-rate {}: give a rate > 0 lines/s", args.line_rate);
    }
    if args.frames == 0 {
        bail!("--frames 0: give at least one frame");
    }
    if !(args.timeout_s.is_finite() && args.timeout_s > 0.0) {
        bail!("--timeout-s {}: give a time > 0 s", args.timeout_s);
    }
    let config = slow_disk::SlowDiskConfig {
        pixels: args.pixels,
        lines: args.lines,
        line_rate_hz: args.line_rate,
        sync_delay_ms: args.sync_delay_ms,
        frames: args.frames,
        timeout_s: args.timeout_s,
    };
    let (runtime, progress) = runtime_with_progress()?;
    let rows = runtime.block_on(slow_disk::run(&config, &progress))?;
    if args.json {
        for row in &rows {
            out(&format!("{}\n", serde_json::to_string(row)?))?;
        }
    } else {
        out(&slow_disk::render_text(&rows))?;
    }
    Ok(())
}

fn load(args: LoadArgs) -> Result<()> {
    use crate::load::{self, FrameSize, LoadConfig};
    let config = LoadConfig {
        realtime_frame: FrameSize {
            pixels: args.realtime_pixels,
            lines: args.realtime_lines,
            line_rate_hz: args.realtime_line_rate,
        },
        realtime_frames: args.realtime_frames,
        virtual_frame: FrameSize {
            pixels: args.virtual_pixels,
            lines: args.virtual_lines,
            line_rate_hz: args.virtual_line_rate,
        },
        virtual_frames: args.virtual_frames,
        realtime: !args.no_realtime,
        virtual_clock: !args.no_virtual,
        streams: args.streams,
        connections: args.connections.unwrap_or(args.streams.max(1)),
        stalled: !args.no_stalled,
        stalled_window_bytes: args.stalled_window,
        status: !args.no_status,
        status_during_frame: !args.no_status_during_frame,
        status_clients: args.status_clients,
        status_rate_hz: args.status_rate,
        status_duration_s: args.status_duration_s,
        status_warmup_s: args.status_warmup_s,
        seed: seed(args.seed)?,
        timeout_s: args.timeout_s,
    };
    config.validate()?;
    let (runtime, progress) = runtime_with_progress()?;
    let rows = runtime.block_on(load::run(&config, &progress))?;
    if args.json {
        for row in &rows {
            out(&format!("{}\n", serde_json::to_string(row)?))?;
        }
    } else {
        out(&load::render_text(&rows))?;
    }
    Ok(())
}

fn load_params(path: Option<&Path>) -> Result<ScannerParams> {
    let params = match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => ScannerParams::default(),
    };
    params.validate()?;
    Ok(params)
}

/// Above this RMS error, % of range, the high-gain PID does not track, and the postfit
/// rows, all fitted to its output, say nothing (it is 0.2–0.4 % at the defaults).
const PID_HIGH_TRACKING_LIMIT_PCT: f64 = 2.0;

/// Makes `dir` a directory to write figures into, before any time is spent on the
/// comparison.
fn prepare_plot_dir(dir: &Path) -> Result<()> {
    if dir.exists() && !dir.is_dir() {
        bail!(
            "--plots {}: exists and is not a directory (give a directory to write the PNGs into)",
            dir.display()
        );
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("--plots {}: cannot create the directory", dir.display()))
}

fn compare(args: CompareArgs) -> Result<()> {
    // Everything the user typed is checked before the first simulation.
    let rates = line_rates(&args.line_rates)?;
    let seed = seed(args.seed)?;
    if let Some(sigma_nm) = args.sigma_nm
        && !(sigma_nm.is_finite() && sigma_nm >= 0.0)
    {
        bail!("--sigma-nm must be a number ≥ 0, got {sigma_nm}");
    }
    let mut scanner = load_params(args.params.as_deref())?;
    if let Some(sigma_nm) = args.sigma_nm {
        scanner.sensor.noise_um = sigma_nm * 1e-3;
    }
    if let Some(dir) = &args.plots {
        prepare_plot_dir(dir)?;
    }
    let mut base = Scenario {
        scanner,
        seed,
        ..Scenario::default()
    };
    if let Some(k) = args.refinements {
        base.refine.iterations = k;
    }
    let methods = Method::all(base.refine.iterations);
    let emit = |rows: &[Row]| -> Result<()> {
        if args.json {
            for row in rows {
                out(&format!("{}\n", serde_json::to_string(row)?))?;
            }
        } else {
            out(&format!("{}\n", report::render_text(rows)))?;
        }
        Ok(())
    };
    let mut runs = Vec::new();
    let mut untracked = Vec::new();
    for &rate in &rates {
        let scenario = Scenario {
            line_rate_hz: rate,
            prescan_gains: args.prescan_gains.at(rate),
            ..base.clone()
        };
        let results = scenario
            .run(&methods)
            .with_context(|| format!("at {rate} lines/s"))?;
        emit(&report::method_rows(
            scenario.line()?.line_rate_hz(),
            &results,
        ))?;
        let pid_high = results
            .iter()
            .find(|r| r.method == Method::PidHigh)
            .map(|r| r.metrics.rms_error_pct());
        if let Some(rms) = pid_high.filter(|&rms| rms > PID_HIGH_TRACKING_LIMIT_PCT || rms.is_nan())
        {
            untracked.push(format!("{rms:.1} % at {rate} lines/s"));
        }
        runs.push((scenario, results));
    }
    if !untracked.is_empty() {
        eprintln!(
            "postfit-sim: warning: pid_high does not track (RMS error {}; limit {PID_HIGH_TRACKING_LIMIT_PCT} %), and every postfit row is fitted to its output, so those rows are meaningless; with --params, check that the default high-gain tuning suits the plant (e.g. its resonance)",
            untracked.join(", ")
        );
    }
    // Drift is measured at 10 lines/s, as the comparison states it.
    let drift_scenario = Scenario {
        line_rate_hz: 10.0,
        ..base.clone()
    };
    let drift = drift_scenario.drift(30.0).context("drift scenario")?;
    emit(&report::drift_rows(10.0, &drift))?;
    if !args.no_timing {
        let speed = report::timing::closed_loop_speed(&base, 20.0)?;
        let (cold, warm) = report::timing::fit_time_ms(&base, 200)?;
        let timing = |what: &str, value: f64, unit: &str| Row::Timing {
            what: what.into(),
            value,
            unit: unit.into(),
        };
        emit(&[
            timing("closed_loop_simulation_speed", speed, "x_real_time"),
            timing("fit_time_warm", warm, "ms"),
            timing("fit_time_cold", cold, "ms"),
        ])?;
    }
    if let Some(dir) = &args.plots {
        let written = report::plots::write_all(dir, &base, &runs)?;
        for p in written {
            eprintln!("wrote {}", p.display());
        }
    }
    Ok(())
}

/// The most DAC samples `plant` plays (1000 s at the default 100 kHz): a waveform
/// longer than that is more likely a typo in `t_s` than a wish to wait for hours.
const MAX_PLANT_SAMPLES: u64 = 100_000_000;

/// A drive waveform read from CSV: `(t_s, drive_v)` rows, times strictly increasing.
fn read_waveform(path: &Path) -> Result<Vec<(f64, f64)>> {
    let name = path.display();
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("opening {name}"))?;
    let headers = reader
        .headers()
        .with_context(|| format!("{name} line 1 (the header)"))?
        .clone();
    if headers.iter().all(str::is_empty) {
        bail!("{name} is empty: expected a header `t_s,drive_v` and rows");
    }
    let col = |column: &str| {
        headers.iter().position(|h| h == column).with_context(|| {
            format!("{name}: no column `{column}` (the header must name t_s and drive_v)")
        })
    };
    let (ti, vi) = (col("t_s")?, col("drive_v")?);
    let mut waveform: Vec<(f64, f64)> = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| csv_error(&name, e))?;
        let line = record.position().map_or(0, csv::Position::line);
        let field = |idx: usize, column: &str| -> Result<f64> {
            let text = record.get(idx).unwrap_or("");
            let v: f64 = text.parse().with_context(|| {
                format!("{name} line {line}: {column} `{text}` is not a number")
            })?;
            if !v.is_finite() {
                bail!("{name} line {line}: {column} `{text}` is not finite");
            }
            Ok(v)
        };
        let (t, v) = (field(ti, "t_s")?, field(vi, "drive_v")?);
        if let Some(&(prev, _)) = waveform.last()
            && t <= prev
        {
            bail!("{name} line {line}: t_s {t} does not increase (previous {prev})");
        }
        waveform.push((t, v));
    }
    if waveform.is_empty() {
        bail!("{name} has a header but no rows: expected rows `t_s,drive_v`");
    }
    Ok(waveform)
}

/// A CSV reading error as `FILE line N: what`, where csv knows the line.
fn csv_error(name: &impl std::fmt::Display, e: csv::Error) -> anyhow::Error {
    match e.kind() {
        csv::ErrorKind::UnequalLengths {
            pos: Some(pos),
            expected_len,
            len,
        } => anyhow::anyhow!(
            "{name} line {}: {len} fields, but the header has {expected_len}",
            pos.line()
        ),
        csv::ErrorKind::Utf8 {
            pos: Some(pos),
            err,
        } => {
            anyhow::anyhow!("{name} line {}: not UTF-8 text ({err})", pos.line())
        }
        _ => anyhow::Error::new(e).context(format!("reading {name}")),
    }
}

/// The DAC sample at which each row of `waveform` starts: `round((t_i − t_0)/dt)`.
/// A row holds until the next row's start (of rows that start at the same sample the
/// later wins), and the last row plays for exactly one sample, so the output has
/// `starts.last() + 1` samples.
///
/// Rounding, not flooring: `0.3 / 1e-5` is 29 999.999…, and the row at 0.3 s belongs to
/// sample 30 000, not to nothing.
///
/// # Errors
/// More than [`MAX_PLANT_SAMPLES`] samples.
fn dac_starts(waveform: &[(f64, f64)], dt_s: f64, sample_rate_hz: f64) -> Result<Vec<u64>> {
    let t0 = waveform[0].0;
    let duration_s = waveform[waveform.len() - 1].0 - t0;
    let last = (duration_s / dt_s).round();
    // Compared as a float first: a huge (or infinite) `last` never becomes an integer.
    if last >= MAX_PLANT_SAMPLES as f64 || last.is_nan() {
        bail!(
            "the waveform lasts {duration_s} s, {} DAC samples at {sample_rate_hz} Hz; plant plays at most {MAX_PLANT_SAMPLES} samples ({} s at this rate)",
            last + 1.0,
            MAX_PLANT_SAMPLES as f64 / sample_rate_hz
        );
    }
    Ok(waveform
        .iter()
        .map(|&(t, _)| ((t - t0) / dt_s).round() as u64)
        .collect())
}

fn plant(args: PlantArgs) -> Result<()> {
    let seed = seed(args.seed)?;
    let mut params = load_params(args.params.as_deref())?;
    if args.no_drift {
        params.drift.enabled = false;
    }
    let waveform = read_waveform(&args.drive)?;
    let dt = params.dt_s();
    let starts = dac_starts(&waveform, dt, params.sample_rate_hz)
        .with_context(|| args.drive.display().to_string())?;
    let samples = starts[starts.len() - 1] + 1;
    let mut rig = Rig::new(&params, seed)?;
    rig.set_sensor(false);
    let (min_v, max_v) = rig.model.drive_limits_v();
    let t0 = waveform[0].0;
    let out: Box<dyn std::io::Write> = match &args.out {
        Some(p) => {
            Box::new(std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?)
        }
        None => Box::new(std::io::stdout().lock()),
    };
    let mut writer = csv::Writer::from_writer(std::io::BufWriter::new(out));
    writer.write_record(["t_s", "drive_v", "x_um", "h_um", "drive_cmd_v"])?;
    let (mut row, mut clamped) = (0usize, 0u64);
    for k in 0..samples {
        while row + 1 < starts.len() && starts[row + 1] <= k {
            row += 1;
        }
        let command_v = waveform[row].1;
        if !(min_v..=max_v).contains(&command_v) {
            clamped += 1;
        }
        // The row of sample k: the state at its start, and the voltage applied during
        // it, which the plant knows only once it has stepped.
        let t = t0 + k as f64 * dt;
        let x = rig.model.true_um();
        let h = rig.model.plant().h_um();
        rig.step(command_v, None);
        let applied_v = rig.model.applied_v();
        writer.write_record(&[
            format!("{t:.9}"),
            format!("{applied_v}"),
            format!("{x:.6}"),
            format!("{h:.6}"),
            format!("{command_v}"),
        ])?;
    }
    writer.flush()?;
    if clamped > 0 {
        eprintln!(
            "postfit-sim: warning: {clamped} of {samples} samples were outside the drive limits {min_v}..{max_v} V and were clamped"
        );
    }
    Ok(())
}
