//! What the scheme carries through a job and from frame to frame: the settings and
//! the fit in force, what the last refinement learned, what a running prescan has
//! made so far; and when a frame must refit. Plain data, held by the device thread
//! and worked on by the jobs.

use postfit_core::control::{PidGains, ScanLine};
use postfit_core::postfit::drift::HalfCorrection;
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
    /// The line the scanner was last moved to by a job, and the device time of that
    /// move (its job's start): where creep runs from. A park forgets it.
    pub(super) line_since: Option<(ScanLine, f64)>,
    /// The drift's rate per line the last tracked frame measured over its image:
    /// where the next frame of that line starts its tracker's rate.
    pub(super) drift_rate: Option<DriftRate>,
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

/// The drift's rate a tracked frame measured over its image, and where and when.
#[derive(Debug, Clone, Copy)]
pub(super) struct DriftRate {
    /// The line it was measured on.
    pub(super) line: ScanLine,
    /// Per line, forward and backward halves, V.
    pub(super) rate: [HalfCorrection; 2],
    /// Device time of the image's end, s.
    pub(super) until_s: f64,
    /// The image's length, s.
    pub(super) over_s: f64,
}

impl DriftRate {
    /// The device time up to which a frame of the line starts from this rate, s:
    /// the image's end and its own length again.
    pub(super) fn fresh_until_s(&self) -> f64 {
        self.until_s + self.over_s
    }

    /// The rate to start a frame of the same line from, the frame having started at
    /// device time `started_s`, the scanner having moved to the line at `since_s`,
    /// the rate wanted at `wanted_s` (over the new frame's first lead-in line: its
    /// tracker carries it on from there, slowing line by line as creep does); or
    /// `None` when the image it was measured on ended more than its own length
    /// before the frame started (a refit that outlasts that does not expire it: the
    /// frame decided to start from it when it started). A piezo's creep after a move
    /// runs as the logarithm of the time since (x = x₀·(1 + γ·log₁₀ t/t₀)): its
    /// rate falls as one over that time. The rate was measured over the image's
    /// second half (a quarter of the image before its end) and is scaled by the
    /// ratio of the two times since the move. The later frames of a line come ever
    /// later after the move, and the ratio goes to one (warm-up, whose rate changes
    /// over minutes, then keeps its rate).
    pub(super) fn at(
        &self,
        since_s: f64,
        started_s: f64,
        wanted_s: f64,
    ) -> Option<[HalfCorrection; 2]> {
        if started_s > self.fresh_until_s() {
            return None;
        }
        let measured = self.until_s - 0.25 * self.over_s - since_s;
        let wanted = wanted_s - since_s;
        let scale = measured / wanted;
        if !(scale.is_finite() && scale > 0.0) {
            return None;
        }
        Some(self.rate.map(|r| HalfCorrection {
            offset_v: scale * r.offset_v,
            slope_v: scale * r.slope_v,
        }))
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Creep after a move at `since_s`: x = A·ln(t − t₀), A = 0.1.
    fn creep(since_s: f64, t: f64) -> f64 {
        0.1 * (t - since_s).ln()
    }

    #[test]
    fn a_carried_rate_is_the_creeps_rate_over_the_next_image() {
        // The oracle: logarithmic creep itself. A 1.6 s image ends at 12 s, 2 s after
        // the move to the line at 10 s; its second half saw the creep move at the
        // mean rate (x(12) − x(11.2)) / 0.8 s. The next frame's tracker is made at
        // 12.5 s, its image from 12.7 to 14.3 s: what it needs is the creep's mean
        // rate over that image.
        let (since, until, over) = (10.0, 12.0, 1.6);
        let measured = (creep(since, until) - creep(since, until - over / 2.0)) / (over / 2.0);
        let d = DriftRate {
            line: ScanLine::new(100_000.0, 10.0, 1.0, 14.1).unwrap(),
            rate: [
                HalfCorrection {
                    offset_v: measured,
                    slope_v: 0.5 * measured,
                },
                HalfCorrection {
                    offset_v: -measured,
                    slope_v: 0.0,
                },
            ],
            until_s: until,
            over_s: over,
        };
        let (now, lead, image) = (12.5, 0.2, 1.6);
        let needed = (creep(since, now + lead + image) - creep(since, now + lead)) / image;
        let [f, b] = d
            .at(since, now, now + lead + image / 2.0)
            .expect("within the image's length of its end");
        // To 5 % (the mean rates of a curve taken at the intervals' middles); the
        // unscaled rate is more than twice it.
        assert!(
            (f.offset_v / needed - 1.0).abs() < 0.05,
            "{f:?} for {needed}"
        );
        assert!(measured > 2.0 * needed);
        // Every part scaled alike, signs kept.
        assert!((f.slope_v - 0.5 * f.offset_v).abs() < 1e-12, "{f:?}");
        assert!((b.offset_v + f.offset_v).abs() < 1e-12, "{b:?}");
        // Long after the move the scale goes to one.
        let [late, _] = d.at(-1e6, now, now + lead + image / 2.0).unwrap();
        assert!((late.offset_v / measured - 1.0).abs() < 1e-5, "{late:?}");
        // A frame started more than the image's length after its end: no rate; one
        // started within it keeps it however long its refit then takes.
        assert!(
            d.at(since, until + over + 1e-9, until + over + 1.0)
                .is_none()
        );
        assert!(
            d.at(since, until + over - 1e-9, until + over + 5.0)
                .is_some()
        );
        // A time before the move (a clock that went back): no rate.
        assert!(d.at(since, 5.0, 6.0).is_none());
    }
}
