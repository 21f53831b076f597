//! `postfitctl`, the operators' command line: every call of the public gRPC API
//! (`postfit.v1.ScannerService`, `postfit.v1.SimulatorService`) through the generated
//! client in [`postfit_proto`], nothing else. `src/main.rs` only calls
//! [`main`].
//!
//! ```text
//! postfitctl [--addr URL] [--token T] [--lease ID] [--json] [--ca PEM] COMMAND
//!   status                               the daemon's and scanner's state
//!   watch                                status events, one line each, until Ctrl-C
//!   telemetry [--rate-hz HZ]             live samples until Ctrl-C
//!   settings get | set [--range-um ..] [--offset-um ..] [--pixels ..] [--lines ..]
//!       [--line-rate-hz ..] [--prescan-cycles ..] [--fit-order ..]
//!       [--fit-order-mode fixed|auto] [--fit-continuous BOOL] [--refine-iterations ..]
//!       [--refit-policy before-every-frame|never|if-older-than] [--refit-max-age-s ..]
//!       [--lead-in-cycles ..]
//!   prescan [--watch]                    prescan + fit (+ refinement) now
//!   fit get | set --file FIT.json [--lock]
//!   frame start [--watch]                acquire a frame
//!   frames list [--limit N]
//!   frames get ID [--gsf DIR] [--png FILE] [--channel trace|retrace] [--level]
//!       [--colormap viridis|gold|gray]
//!   job get ID | cancel ID
//!   control acquire [--holder NAME] [--duration-s S] | renew ID | release ID
//!   sim fault none|dropout|saturation|stuck | drift on|off | truth FRAME_ID
//!       | advance SECONDS
//! ```
//!
//! **Connection.** `--addr` (env `POSTFIT_ADDR`, default `http://127.0.0.1:50051`)
//! takes a URL or a bare `HOST:PORT` (http, or https when `--ca` is given). An
//! https address is verified against `--ca FILE` (PEM) or else the system's roots
//! (rustls). `--token` (env `POSTFIT_TOKEN`) is sent as `authorization: Bearer
//! <token>` on every call; `--lease` (env `POSTFIT_LEASE`) fills the `lease_id` of
//! the mutating calls (settings set, prescan, fit set, frame start, job cancel).
//! Replies up to 128 MiB are accepted (a 2048 × 2048 frame's pixels).
//!
//! **Output.** Human: short aligned blocks, units in the labels. `--json`: one JSON
//! document per response or per stream message (JSON lines) in canonical proto3 JSON,
//! as grpcurl prints with `-emit-defaults` (see [`json`]). `frames get` prints the
//! frame's metadata only; its pixels go to the files asked for.
//!
//! **Watching a job** (`frame start --watch`, `prescan --watch`): the status stream is
//! opened before the job is started; on a terminal a progress bar (phase, ETA, lines/s)
//! on stderr, otherwise (or with `--json`) each event of the job as a line. It ends
//! with the job; Ctrl-C only stops the watching (the job goes on, and the message
//! says how to follow or cancel it).
//!
//! **Frame files.** `--gsf DIR` writes `<id>-trace.gsf` and `<id>-retrace.gsf` with
//! the daemon's own GSF writer ([`postfit_gsf`]) from the API's heights
//! (µm → m), so a remote operator gets the same files as the daemon's data directory
//! holds. `--png FILE` draws one channel ([`crate::frame_png`]): raw heights
//! (Gwyddion's default), or with `--level` less their mean plane.
//!
//! **Exit status** ([`error`]): 0 OK; 1..16 the gRPC code of the failed call (3
//! INVALID_ARGUMENT, 5 NOT_FOUND, 9 FAILED_PRECONDITION, 14 UNAVAILABLE also when no
//! daemon answers, 16 UNAUTHENTICATED, …); under `--watch` 10 when the job FAILED and
//! 1 (CANCELLED) when it was cancelled; 64 usage error; 65 bad input file; 74 local
//! file error; 130 Ctrl-C while watching a job. Every error is one line on stderr,
//! `postfitctl: <code name>: <message>`.
//!
//! | module | owns |
//! |---|---|
//! | [`args`] | the command line (clap), parsed into requests |
//! | [`client`] | the connection: address, TLS, token and lease interceptor |
//! | [`commands`] | one function per command, calling the API |
//! | [`watch`] | following a job's events to its end, with a progress bar |
//! | [`human`] | the human-readable output blocks |
//! | [`json`] | canonical proto3 JSON output, from the descriptor set |
//! | [`output`] | stdout handling (a closed pipe ends quietly) |
//! | [`fit_file`] | reading a fit for `fit set` from JSON |
//! | [`frame_png`] | drawing a frame channel as a PNG (colour map, axes, scale bar) |
//! | [`error`] | errors and the exit codes they map to |

pub mod args;
pub mod client;
pub mod commands;
pub mod error;
pub mod fit_file;
pub mod frame_png;
pub mod human;
pub mod json;
pub mod output;
pub mod watch;

use std::ffi::OsString;
use std::process::ExitCode;

use clap::Parser;

pub use args::Cli;
pub use error::CtlError;

/// Parses `args` (the program name first), runs the command and returns the exit
/// status, having printed any error as one line on stderr.
pub fn main<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<OsString> + Clone,
{
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => return usage_error(&e),
    };
    let out = output::Out::new(cli.json);
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("postfitctl: cannot start the async runtime: {e}");
            return ExitCode::from(error::EXIT_IO);
        }
    };
    match runtime.block_on(commands::run(cli, &out)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(CtlError::StdoutClosed) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("postfitctl: {}", e.one_line());
            ExitCode::from(e.exit_code())
        }
    }
}

/// `--help` and `--version` print and exit 0; any other clap error is one line on
/// stderr and exit 64.
fn usage_error(e: &clap::Error) -> ExitCode {
    if !e.use_stderr() {
        let _ = e.print();
        return ExitCode::SUCCESS;
    }
    let text = e.render().to_string();
    let first = text
        .lines()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("invalid command line")
        .trim_start_matches("error: ")
        .trim();
    eprintln!("postfitctl: usage: {first} (see `postfitctl --help`)");
    ExitCode::from(error::EXIT_USAGE)
}
