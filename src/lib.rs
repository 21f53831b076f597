//! postfit: accurate, low-noise driving of an SPM piezo x-scanner by *postfitting*.
//!
//! Before every image a high-gain PID prescans a few lines with the displacement
//! sensor; its output, averaged and fitted with one polynomial per scan direction,
//! then drives the scanner open-loop, sensor off, while the image is taken
//! (`../shared/paper/`, DESIGN §1).
//!
//! The crate is cut so that the science is sans-I/O:
//!
//! | module | owns |
//! |---|---|
//! | [`physics`] | the simulated world: piezo plant eqs (1)–(2), sensor, drift, grating |
//! | [`control`] | the PID, the triangle reference and scan-line geometry |
//! | [`postfit`] | prescan averaging, polynomial fit, refinement, truth metrics |
//! | [`experiment`] | the methods of the paper run on the simulator, for comparison |
//! | [`report`] | the comparison as table rows and PNG figures (writes files) |
//! | [`acquisition`] | frames on disk: GSF images, JSON metadata, crash-safe store |
//! | [`ctl`] | `postfitctl`, the operators' CLI over the public gRPC API |
//! | [`metrics`] | Prometheus metrics of the daemon, on their own HTTP port |
//!
//! Conventions, stated once: positions in µm, voltages in V, time in s, rates in Hz;
//! a scan line is a triangle period of trace (forward) then retrace (backward); the
//! drive of a half line is a polynomial in `u = 2τ/(T/2) − 1 ∈ [−1, 1]`.

pub mod acquisition;
pub mod api;
pub mod config;
pub mod control;
pub mod ctl;
pub mod daemon;
pub mod device;
pub mod experiment;
pub mod metrics;
pub mod physics;
pub mod postfit;
pub mod report;
pub mod scan;
