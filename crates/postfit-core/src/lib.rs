//! postfit-core: the postfitting scheme for an SPM piezo x-scanner, sans I/O.
//!
//! Before every image a high-gain PID prescans a few lines with the displacement
//! sensor; its output, averaged and fitted with one polynomial per scan direction,
//! then drives the scanner open-loop, sensor off, while the image is taken (Chen et
//! al., "Postfitting control scheme for periodic piezoscanner driving", Jpn. J. Appl.
//! Phys. 45, 1917 (2006), doi:10.1143/JJAP.45.1917).
//!
//! Everything in this crate is synchronous and deterministic: it steps on an explicit
//! sample period, draws noise from seeded generators, and never reads a clock, opens
//! a file or awaits. The daemon (`postfitd`) and the offline tools (`postfit-sim`)
//! build on it; the compiler keeps it from reaching them.
//!
//! | module | owns |
//! |---|---|
//! | [`physics`] | the simulated world: piezo plant eqs (1)–(2), sensor, drift, grating |
//! | [`control`] | the PID, the triangle reference and scan-line geometry |
//! | [`postfit`] | prescan averaging, polynomial fit, refinement, the truth metrics of a drive |
//! | [`scan`] | the scan settings an operator sets, and the limits they are checked against |
//! | [`experiment`] | the methods of the paper run on the simulator, for comparison |
//!
//! Conventions, stated once: positions in µm, voltages in V, time in s, rates in Hz;
//! a scan line is a triangle period of trace (forward) then retrace (backward); the
//! drive of a half line is a polynomial in `u = 2τ/(T/2) − 1 ∈ [−1, 1]`.

pub mod control;
pub mod experiment;
pub mod physics;
pub mod postfit;
pub mod scan;
