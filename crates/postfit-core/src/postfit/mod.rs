//! The postfitting scheme (docs/architecture.md) as plain functions: average the prescan's
//! controller output phase by phase, fit one polynomial per half line, evaluate the
//! fit into the open-loop drive, refine it with sensor-on learning cycles, and — in
//! simulation — measure the truth.
//!
//! Nothing here touches hardware, threads or clocks; the caller feeds samples in.

pub mod correction;
pub mod drift;
pub mod fidelity;
pub mod fit;
pub mod prescan;
pub mod refine;
pub mod sequence;
pub mod tracking;
pub mod truth;

pub use correction::Correction;
pub use fidelity::ImageFidelity;
pub use fit::{
    Fit, FitBasis, FitError, FitOptions, FitReport, OrderChoice, OrderResidual, Polynomial,
};
pub use prescan::{AveragedCycle, PrescanError, PrescanRecorder, PrescanSettings};
pub use refine::{Convergence, RefineSettings, Verdict, refine, sensitivity_um_per_v};
pub use sequence::{LearningSequence, OpenLoopSequence, PrescanSequence};
pub use tracking::{TrackingRecorder, TrackingReport};
pub use truth::{TruthAccumulator, TruthMetrics};
