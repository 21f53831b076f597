//! postfit: the daemon `postfitd`, which owns an SPM piezo x-scanner and serves the
//! *postfitting* control scheme over gRPC.
//!
//! The scheme itself (physics, control, prescan averaging, fit, refinement, scan
//! settings) lives in the sans-I/O crate `postfit_core`; the generated gRPC code in
//! `postfit_proto`; the GSF format in `postfit_gsf`. This crate is everything that
//! touches the world:
//!
//! | module | owns |
//! |---|---|
//! | [`device`] | the one device thread, the `Scanner` trait and its backends, jobs |
//! | [`acquisition`] | frames on disk: GSF images, JSON metadata, crash-safe store |
//! | [`api`] | the tonic services, validation, auth, lease, errors → `Status` |
//! | [`records`] | the fit in force and a stored frame's metadata, shared by device and store |
//! | [`clock`] | how device time advances, below the device and its records |
//! | [`metrics`] | Prometheus metrics of the daemon, on their own HTTP port |
//! | [`logging`] | the daemon's log lines: format and filter |
//! | [`config`] | assembles each part's settings into one strict tree |
//! | [`daemon`] | wires them together: start, serve, drain, park, stop |
//!
//! Conventions, stated once: positions in µm, voltages in V, time in s, rates in Hz;
//! a scan line is a triangle period of trace (forward) then retrace (backward); the
//! drive of a half line is a polynomial in `u = 2τ/(T/2) − 1 ∈ [−1, 1]`.

pub mod acquisition;
pub mod api;
pub mod clock;
pub mod config;
pub mod daemon;
pub mod daq;
pub mod device;
pub mod envelope_map;
pub mod logging;
pub mod metrics;
pub mod records;
