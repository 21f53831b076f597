//! What the scheme carries through a job and from frame to frame: the settings and
//! the fit in force, what the last refinement learned, what a running prescan has
//! made so far; and when a frame must refit. Plain data, held by the device thread
//! and worked on by the jobs.

use postfit_core::control::PidGains;
use postfit_core::postfit::tracking::TrackingReport;
use postfit_core::postfit::{AveragedCycle, Correction, Fit, FitBasis, OrderResidual};
use postfit_core::scan::{RefitPolicy, ScanSettings};

use super::{FitRecord, PrescanCheck};

/// What the jobs work with between frames.
pub(super) struct Scheme {
    /// Scan settings in force.
    pub(super) settings: ScanSettings,
    /// The fit in force.
    pub(super) fit: Option<FitRecord>,
    /// The fit basis, cached per half-line length.
    pub(super) basis: Option<FitBasis>,
    /// What the last refinement learned, for the next frame of the same line.
    pub(super) learned: Option<Learned>,
    /// What the running prescan has made so far, kept as its record if it fails.
    pub(super) draft: Draft,
}

/// The drive a refinement kept, for the next frame of the same line: its polynomials
/// and its sampled correction. A frame that drives it folds the drift its tracker
/// measured over the image into the polynomials (`Device::carry_drift`).
#[derive(Debug, Clone)]
pub(super) struct Learned {
    /// The settings of the line it was learned on (range, offset, line rate).
    pub(super) settings: ScanSettings,
    /// The kept drive's polynomials, V.
    pub(super) fit: Fit,
    /// The sampled correction kept.
    pub(super) correction: Option<Correction>,
    /// The error the kept drive measured with its offset and slope per half left out
    /// (what drift between frames does not change), µm.
    pub(super) final_shape_um: f64,
}

/// What a prescan job has made so far: the record of a prescan that fails is what
/// it had made up to the failure, nothing more.
#[derive(Debug, Default)]
pub(super) struct Draft {
    /// The check that failed, as the step that failed named it.
    pub(super) check: Option<PrescanCheck>,
    /// The PID gains it ran with.
    pub(super) gains: Option<PidGains>,
    /// The average of the whole kept lines (all of them once the recording ended).
    pub(super) average: Option<AveragedCycle>,
    /// Samples recorded, and the whole lines among them.
    pub(super) recorded: (usize, usize),
    /// Device time from the start to the end of the recording, s.
    pub(super) recording_s: Option<f64>,
    /// The recording's tracking report, once it ended.
    pub(super) tracking: Option<TrackingReport>,
    /// The fit's residual per order, once it was fitted.
    pub(super) sweep: Vec<OrderResidual>,
    /// Wall-clock time the fit took, s.
    pub(super) fit_compute_s: f64,
    /// Device time the refinement started, s.
    pub(super) refine_started_s: Option<f64>,
}

/// Whether a frame at `settings` must first refit (prescan, fit, refine), with `fit`
/// in force at device time `now_s`: by the refit policy and the fit's lock.
pub(super) fn refit_needed(fit: Option<&FitRecord>, settings: &ScanSettings, now_s: f64) -> bool {
    let Some(fit) = fit else {
        return settings.refit_policy != RefitPolicy::Never;
    };
    if fit.locked {
        return false;
    }
    if !fit.settings.same_line_as(settings) {
        return settings.refit_policy != RefitPolicy::Never;
    }
    match settings.refit_policy {
        RefitPolicy::BeforeEveryFrame => true,
        RefitPolicy::Never => false,
        RefitPolicy::IfOlderThan => {
            fit.restored || now_s - fit.created_device_s > settings.refit_max_age_s
        }
    }
}
