//! What the daemon expects of scan settings before they are applied
//! (PreviewScanSettings): the prescan's gains at the line rate, the learning's device
//! time (a first frame's rate lead-in with it), and what the sensor's noise lets the
//! checks and the refinement see. Pure: the device handle gives it the settings, the
//! schedule, the sample rate, the last prescan's noise estimate and whether a drift
//! rate is carried for the line.

use postfit_core::control::{PidGains, PidSchedule, ScanLine};
use postfit_core::postfit::drift::{RATE_LEAD_IN_LINES, corrects_live};
use postfit_core::postfit::tracking::{K_FLOOR, allowed_um, smoothing_window};
use postfit_core::postfit::{PrescanSettings, RefineSettings};
use postfit_core::scan::{DriveMode, ScanSettings};

use crate::device::prescan::passes_beside_lead_in;

/// The sensor's noise as a prescan estimated it.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseEstimate {
    /// σ, µm.
    pub sigma_um: f64,
    /// The prescan that estimated it.
    pub prescan_id: String,
}

/// What the daemon expects of a set of scan settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SettingsPreview {
    /// The settings as they would be in force.
    pub settings: ScanSettings,
    /// The prescan PID's gains at the line rate.
    pub gains: PidGains,
    /// Where the gains come from, as a person reads it.
    pub gains_source: String,
    /// One line period, s.
    pub line_period_s: f64,
    /// The image's own time, s.
    pub imaging_s: f64,
    /// Line periods of the prescan.
    pub prescan_lines: u32,
    /// Line periods of one refinement pass.
    pub pass_lines: u32,
    /// Most refinement passes (fewer than `refine_iterations` when a rate lead-in
    /// takes lines from them).
    pub max_refinements: u32,
    /// Lead-in lines a frame started now adds to learn the drift's rate (none is
    /// carried for the line), beyond `lead_in_cycles`.
    pub rate_lead_in_lines: u32,
    /// For how much longer a frame of this line starts from the drift rate its
    /// last tracked frame measured, s of device time (`None`: none is carried, or
    /// the settings do not track the drift).
    pub drift_rate_carried_for_s: Option<f64>,
    /// The prescan, one pass and the rate lead-in's lines, % of the imaging time
    /// (the lead-in's lines alone when the frame does not refit).
    pub overhead_min_pct: f64,
    /// The prescan, every pass and the rate lead-in's lines, % of the imaging time.
    pub overhead_max_pct: f64,
    /// Whether a frame at these settings prescans and refines first (postfit, and
    /// the fit in force not kept by its lock or the refit policy).
    pub refits: bool,
    /// The last prescan's noise estimate.
    pub noise: Option<NoiseEstimate>,
    /// What the prescan's tracking check allows at these settings, µm.
    pub tracking_allowed_um: Option<f64>,
    /// The noise left in a refinement pass's measured error, µm.
    pub refinement_floor_um: Option<f64>,
    /// The range below which the noise sets the tracking check, µm.
    pub noise_limited_below_um: Option<f64>,
    /// What a person should know before applying.
    pub warnings: Vec<String>,
}

/// What the scanner's state adds to a preview: what the last prescan and the last
/// frames left.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Standing {
    /// The sensor's noise as the last prescan estimated it.
    pub noise: Option<NoiseEstimate>,
    /// Whether a postfit frame at the settings prescans and refines first (the fit
    /// in force not kept by its lock or the refit policy).
    pub refits: bool,
    /// For how much longer a frame of the settings' line starts from the drift rate
    /// its last tracked frame measured, s of device time (`None`, or below 0: none
    /// is carried for this line).
    pub drift_rate_carried_for_s: Option<f64>,
}

/// The preview of `settings` (already validated) on a scanner sampled at
/// `sample_rate_hz`, with the prescan `schedule`, the tracking check at
/// `max_tracking_error_pct`, and what the last prescan and frames left.
pub fn preview(
    settings: &ScanSettings,
    schedule: &PidSchedule,
    sample_rate_hz: f64,
    max_tracking_error_pct: f64,
    standing: Standing,
) -> SettingsPreview {
    let Standing {
        noise,
        refits,
        drift_rate_carried_for_s,
    } = standing;
    let line = ScanLine::new(
        sample_rate_hz,
        settings.line_rate_hz,
        settings.offset_um,
        settings.range_um,
    );
    // Validated settings make a line; the nominal period stands in otherwise.
    let (period, served, half) = match &line {
        Ok(line) => (line.period_s(), line.line_rate_hz(), line.half_samples()),
        Err(_) => (
            1.0 / settings.line_rate_hz,
            settings.line_rate_hz,
            (sample_rate_hz / settings.line_rate_hz / 2.0) as usize,
        ),
    };
    // The rate asked picks the point, as in the prescan.
    let asked = settings.line_rate_hz;
    let gains = schedule.gains(asked);
    let gains_source = match schedule.fixed {
        Some(_) => "device.prescan_pid: explicit gains".to_owned(),
        None => {
            let from = schedule
                .points
                .iter()
                .rev()
                .find(|p| p.from_line_rate_hz <= asked)
                .or(schedule.points.first())
                .map_or(0.0, |p| p.from_line_rate_hz);
            format!("schedule: the point from {} lines/s", trim(from))
        }
    };
    let prescan: PrescanSettings = settings.prescan();
    let refine: RefineSettings = settings.refine();
    let postfit = settings.drive_mode == DriveMode::Postfit;
    let imaging_s = f64::from(settings.lines) * period;
    let prescan_lines = prescan.cycles as u32;
    let pass_lines = refine.cycles as u32;
    let refits = postfit && refits;
    // A frame with no drift rate to start from learns one in a lead-in of
    // RATE_LEAD_IN_LINES, as `Device::learns_rate_in_lead_in` decides at its start:
    // the lines it adds are learning time, taken from the refinement's passes.
    let tracked = settings.tracks_drift();
    // A rate is carried only to a tracked postfit frame (any other clears it).
    let drift_rate_carried_for_s =
        drift_rate_carried_for_s.filter(|s| *s >= 0.0 && postfit && tracked);
    let learns_rate = postfit
        && tracked
        && line.as_ref().is_ok_and(|l| !corrects_live(l))
        && drift_rate_carried_for_s.is_none();
    let rate_lead_in_lines = if learns_rate {
        RATE_LEAD_IN_LINES.saturating_sub(settings.lead_in_cycles as usize) as u32
    } else {
        0
    };
    let max_refinements = if refits {
        passes_beside_lead_in(refine.iterations, rate_lead_in_lines as usize) as u32
    } else {
        refine.iterations as u32
    };
    let pct = |lines: u32| 100.0 * f64::from(lines) * period / imaging_s;
    // The first pass runs its settling line; the passes after it start from the last
    // one's periodic state and leave it out (`Device::learning_pass`).
    let later_pass_lines = pass_lines
        .saturating_sub(refine.settle_cycles as u32)
        .max(1);
    let (overhead_min_pct, overhead_max_pct) = match (refits, max_refinements) {
        (false, _) => (pct(rate_lead_in_lines), pct(rate_lead_in_lines)),
        (true, 0) => {
            let lines = prescan_lines + rate_lead_in_lines;
            (pct(lines), pct(lines))
        }
        (true, most) => {
            let first = prescan_lines + pass_lines + rate_lead_in_lines;
            (pct(first), pct(first + (most - 1) * later_pass_lines))
        }
    };
    // The noise floors, as the prescan's check and the refinement compute them.
    let window = smoothing_window(half) as f64;
    let kept = prescan.cycles.saturating_sub(prescan.discard_cycles).max(1) as f64;
    let pass_kept = refine.cycles.saturating_sub(refine.settle_cycles).max(1) as f64;
    let floors = noise.as_ref().map(|n| {
        (
            n.sigma_um / (kept * window).sqrt(),
            n.sigma_um / (pass_kept * window).sqrt(),
        )
    });
    let tracking_allowed_um =
        floors.map(|(floor, _)| allowed_um(settings.range_um, max_tracking_error_pct, floor));
    let noise_limited_below_um =
        floors.map(|(floor, _)| K_FLOOR * floor / (max_tracking_error_pct / 100.0));

    let mut warnings = Vec::new();
    if postfit && !refits {
        warnings.push("The fit in force is kept (it is locked, or the refit policy keeps it for this line): a frame here neither prescans nor refines.".to_owned());
    }
    if refits {
        match (&noise, floors, noise_limited_below_um) {
            (None, _, _) => warnings.push(
                "No prescan has run yet, so the sensor's noise is not known: what it allows is said after the first prescan.".to_owned(),
            ),
            (Some(n), Some((floor, pass_floor)), Some(below)) => {
                if settings.range_um < below {
                    warnings.push(format!(
                        "The range is below what the sensor's noise allows at {} lines/s: with σ = {} nm (from {}), the prescan's tracking check can only tell errors of {} nm ({} % of the range, where faults.max_tracking_error_pct asks for {} %); below {} µm the noise, not the setting, decides. A slower line averages the noise down.",
                        trim(served),
                        trim(n.sigma_um * 1e3),
                        n.prescan_id,
                        trim(K_FLOOR * floor * 1e3),
                        trim(100.0 * K_FLOOR * floor / settings.range_um),
                        trim(max_tracking_error_pct),
                        trim(below),
                    ));
                }
                // The refinement learns what it measures; below its floor it
                // cannot tell the scanner's error from the sensor's noise.
                let target_um = (0.002 * settings.range_um).max(0.005);
                if pass_floor > target_um {
                    warnings.push(format!(
                        "Each refinement pass measures the error through {} nm of sensor noise (one line period at {} lines/s), more than 0.2 % of the range or 5 nm: the refinement cannot tell errors below that apart, and may stop above the target (what frames reached here: the frames measured here, the envelope map). A slower line rate lowers it.",
                        trim(pass_floor * 1e3),
                        trim(served),
                    ));
                }
            }
            _ => {}
        }
        if max_refinements == 0 {
            warnings.push(
                "refine_iterations = 0: the image is driven by the prescan's fit alone, unrefined; at slow lines that is about as far off as open loop.".to_owned(),
            );
        }
    }
    if rate_lead_in_lines > 0 {
        // The passes a refitting frame gives up for the lines (none when it keeps
        // its fit: `max_refinements` is then `refine_iterations`).
        let given_up = refine.iterations as u32 - max_refinements;
        warnings.push(format!(
            "No drift rate is carried for this line (a first frame on it, after a park, after a frame that did not track the drift, or more than an image's length after its last frame): a frame started now leads in {RATE_LEAD_IN_LINES} lines, {rate_lead_in_lines} more than lead_in_cycles, to learn the drift's rate. They are learning time, counted in the overheads{}.",
            match given_up {
                0 => String::new(),
                1 => ", and the refinement gives up a pass for them".to_owned(),
                n => format!(", and the refinement gives up {n} passes for them"),
            }
        ));
    }
    SettingsPreview {
        settings: settings.clone(),
        gains,
        gains_source,
        line_period_s: period,
        imaging_s,
        prescan_lines,
        pass_lines,
        max_refinements,
        rate_lead_in_lines,
        drift_rate_carried_for_s,
        overhead_min_pct,
        overhead_max_pct,
        refits,
        noise,
        tracking_allowed_um,
        refinement_floor_um: floors.map(|(_, pass)| pass),
        noise_limited_below_um,
        warnings,
    }
}

/// A figure to three significant digits, without trailing zeros.
fn trim(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let digits = (2 - x.abs().log10().floor() as i32).max(0) as usize;
    let text = format!("{x:.digits$}");
    if text.contains('.') {
        text.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A preview of a frame that refits (prescans and refines first), a drift rate
    /// carried for its line (no rate lead-in).
    fn learning(
        s: &ScanSettings,
        schedule: &PidSchedule,
        rate: f64,
        pct: f64,
        noise: Option<NoiseEstimate>,
    ) -> SettingsPreview {
        let standing = Standing {
            noise,
            refits: true,
            drift_rate_carried_for_s: Some(10.0),
        };
        preview(s, schedule, rate, pct, standing)
    }

    /// The same with no drift rate carried, and whether it refits.
    fn first(s: &ScanSettings, refits: bool) -> SettingsPreview {
        let standing = Standing {
            refits,
            ..Standing::default()
        };
        preview(s, &PidSchedule::default(), 1e5, 5.0, standing)
    }

    fn settings(range_um: f64, line_rate_hz: f64) -> ScanSettings {
        ScanSettings {
            range_um,
            line_rate_hz,
            lines: 256,
            ..ScanSettings::default()
        }
    }

    fn noise(sigma_um: f64) -> Option<NoiseEstimate> {
        Some(NoiseEstimate {
            sigma_um,
            prescan_id: "prescan-000001".into(),
        })
    }

    #[test]
    fn the_gains_are_the_schedules_point_for_the_rate_or_the_override() {
        let schedule = PidSchedule::default();
        for rate in [0.25, 1.0, 2.5, 4.0, 6.5, 7.0, 40.0] {
            let p = learning(&settings(18.0, rate), &schedule, 1e5, 5.0, None);
            assert_eq!(p.gains, schedule.gains(rate), "{rate} lines/s");
            let from = match rate {
                r if r < 3.0 => "0",
                r if r < 7.0 => "3",
                _ => "7",
            };
            assert_eq!(
                p.gains_source,
                format!("schedule: the point from {from} lines/s")
            );
        }
        // The line rate asked decides, as in the prescan: 3 lines/s at 100 kHz is a
        // line of 33 334 samples, served at 2.99994 lines/s, and the point from 3
        // serves it.
        let p = learning(&settings(18.0, 3.0), &schedule, 1e5, 5.0, None);
        let served = ScanLine::new(1e5, 3.0, 0.0, 18.0).unwrap().line_rate_hz();
        assert!(served < 3.0);
        assert_eq!(p.gains, PidGains::MODERATE);
        assert_eq!(p.gains_source, "schedule: the point from 3 lines/s");
        let fixed = PidSchedule {
            fixed: Some(PidGains::GENTLE),
            ..PidSchedule::default()
        };
        let p = learning(&settings(18.0, 10.0), &fixed, 1e5, 5.0, None);
        assert_eq!(p.gains, PidGains::GENTLE);
        assert_eq!(p.gains_source, "device.prescan_pid: explicit gains");
    }

    #[test]
    fn the_overhead_is_the_prescan_and_the_passes_over_the_imaging_time() {
        // 4 lines/s at 100 kHz: 25 000 samples a line, exactly 0.25 s.
        let s = settings(18.0, 4.0);
        let p = learning(&s, &PidSchedule::default(), 1e5, 5.0, None);
        assert!((p.line_period_s - 0.25).abs() < 1e-12);
        assert!((p.imaging_s - 64.0).abs() < 1e-9);
        let (pre, pass, most) = (s.prescan_cycles, 2, s.refine_iterations);
        assert_eq!(
            (p.prescan_lines, p.pass_lines, p.max_refinements),
            (pre, pass, most)
        );
        // The first pass 2 lines (its settling one too), each later one 1.
        let pct = |lines: u32| 100.0 * f64::from(lines) / 256.0;
        assert!((p.overhead_min_pct - pct(pre + pass)).abs() < 1e-9);
        assert!((p.overhead_max_pct - pct(pre + pass + (most - 1))).abs() < 1e-9);
        // A fit kept by its lock or the policy: nothing learnt before the image.
        let standing = Standing {
            drift_rate_carried_for_s: Some(0.0),
            ..Standing::default()
        };
        let kept = preview(&s, &PidSchedule::default(), 1e5, 5.0, standing);
        assert!(!kept.refits);
        assert_eq!((kept.overhead_min_pct, kept.overhead_max_pct), (0.0, 0.0));
        assert!(
            kept.warnings[0].starts_with("The fit in force is kept"),
            "{:?}",
            kept.warnings
        );
        // Other modes do not learn.
        let open = ScanSettings {
            drive_mode: DriveMode::OpenLoop,
            ..s
        };
        let p = learning(&open, &PidSchedule::default(), 1e5, 5.0, None);
        assert_eq!((p.overhead_min_pct, p.overhead_max_pct), (0.0, 0.0));
        assert!(p.warnings.is_empty(), "{:?}", p.warnings);
    }

    #[test]
    fn a_frame_with_no_drift_rate_carried_leads_in_to_learn_one_and_says_so() {
        // 4 lines/s, lead_in_cycles 2: RATE_LEAD_IN_LINES − 2 lines more, and the
        // refinement's 8 passes give up as many (`passes_beside_lead_in`).
        let s = settings(18.0, 4.0);
        let (pre, pass, most) = (s.prescan_cycles, 2, s.refine_iterations);
        let added = RATE_LEAD_IN_LINES as u32 - s.lead_in_cycles;
        assert_eq!(added, 2);
        let p = first(&s, true);
        assert_eq!(p.rate_lead_in_lines, added);
        assert_eq!(p.drift_rate_carried_for_s, None);
        assert_eq!(p.max_refinements, most - added);
        let pct = |lines: u32| 100.0 * f64::from(lines) / 256.0;
        assert!((p.overhead_min_pct - pct(pre + pass + added)).abs() < 1e-9);
        let longest = pre + pass + (most - added - 1) + added;
        assert!((p.overhead_max_pct - pct(longest)).abs() < 1e-9);
        assert!(
            p.warnings
                .iter()
                .any(|w| w.starts_with("No drift rate is carried")
                    && w.contains("gives up 2 passes")),
            "{:?}",
            p.warnings
        );
        // A rate carried, but no longer fresh: the same.
        let standing = Standing {
            refits: true,
            drift_rate_carried_for_s: Some(-0.1),
            ..Standing::default()
        };
        let expired = preview(&s, &PidSchedule::default(), 1e5, 5.0, standing);
        assert_eq!(expired.rate_lead_in_lines, added);
        assert_eq!(expired.drift_rate_carried_for_s, None);
        // A fit kept: the lead-in's lines alone.
        let kept = first(&s, false);
        assert_eq!(kept.rate_lead_in_lines, added);
        assert_eq!(kept.max_refinements, most);
        assert_eq!(
            (kept.overhead_min_pct, kept.overhead_max_pct),
            (pct(added), pct(added))
        );
        assert!(
            kept.warnings[1].starts_with("No drift rate is carried"),
            "{:?}",
            kept.warnings
        );
        // A lead-in already as long: nothing added, nothing given up.
        let long = ScanSettings {
            lead_in_cycles: RATE_LEAD_IN_LINES as u32,
            ..s.clone()
        };
        let p = first(&long, true);
        assert_eq!((p.rate_lead_in_lines, p.max_refinements), (0, most));
        // No lead-in, the drift untracked, the sensor not read: no rate learnt.
        for untracked in [
            ScanSettings {
                lead_in_cycles: 0,
                ..s.clone()
            },
            ScanSettings {
                track_drift: false,
                ..s.clone()
            },
            ScanSettings {
                monitor_sensor: false,
                ..s.clone()
            },
        ] {
            let p = first(&untracked, true);
            assert_eq!((p.rate_lead_in_lines, p.max_refinements), (0, most));
        }
        // A carried rate is said only to settings that track the drift (any other
        // frame clears it).
        for (settings, said) in [
            (s.clone(), Some(10.0)),
            (
                ScanSettings {
                    track_drift: false,
                    ..s.clone()
                },
                None,
            ),
            (
                ScanSettings {
                    drive_mode: DriveMode::ClosedLoop,
                    ..s.clone()
                },
                None,
            ),
        ] {
            let standing = Standing {
                refits: true,
                drift_rate_carried_for_s: Some(10.0),
                ..Standing::default()
            };
            let p = preview(&settings, &PidSchedule::default(), 1e5, 5.0, standing);
            assert_eq!(p.drift_rate_carried_for_s, said);
            assert_eq!(p.rate_lead_in_lines, 0);
        }
        // 2 lines/s and slower: the live correction follows the drift in the line.
        let slow = settings(18.0, 2.0);
        assert!(corrects_live(&ScanLine::new(1e5, 2.0, 0.0, 18.0).unwrap()));
        assert_eq!(first(&slow, true).rate_lead_in_lines, 0);
        // Other modes do not track.
        let open = ScanSettings {
            drive_mode: DriveMode::OpenLoop,
            ..s
        };
        let p = first(&open, true);
        assert_eq!(p.rate_lead_in_lines, 0);
        assert_eq!((p.overhead_min_pct, p.overhead_max_pct), (0.0, 0.0));
    }

    #[test]
    fn the_noise_floors_follow_the_averaging_and_warn_below_the_range_they_allow() {
        // σ = 100 nm at 40 lines/s: 1250 samples a half line, a smoothing window of
        // 39; the prescan keeps 2 of its 3 lines, a pass 1 of its 2.
        let sigma = 0.1;
        let s = settings(0.5, 40.0);
        let p = learning(&s, &PidSchedule::default(), 1e5, 5.0, noise(sigma));
        let floor = sigma / (2.0 * 39.0_f64).sqrt();
        let pass_floor = sigma / 39.0_f64.sqrt();
        assert!((p.refinement_floor_um.unwrap() - pass_floor).abs() < 1e-12);
        let below = K_FLOOR * floor / 0.05;
        assert!((p.noise_limited_below_um.unwrap() - below).abs() < 1e-12);
        assert!(below > 0.5, "{below} µm");
        assert!((p.tracking_allowed_um.unwrap() - K_FLOOR * floor).abs() < 1e-12);
        assert_eq!(p.warnings.len(), 2, "{:?}", p.warnings);
        assert!(
            p.warnings[0].starts_with("The range is below"),
            "{:?}",
            p.warnings
        );
        assert!(p.warnings[0].contains("prescan-000001"), "{:?}", p.warnings);
        assert!(
            p.warnings[1].contains("refinement pass"),
            "{:?}",
            p.warnings
        );
        // 18 µm at 4 lines/s: far above what the noise allows, no warning.
        let p = learning(
            &settings(18.0, 4.0),
            &PidSchedule::default(),
            1e5,
            5.0,
            noise(sigma),
        );
        assert!(p.warnings.is_empty(), "{:?}", p.warnings);
        assert!(
            (p.tracking_allowed_um.unwrap() - 0.9).abs() < 1e-12,
            "5 % of 18 µm"
        );
        // Before any prescan: said, and no floor is made up.
        let p = learning(&s, &PidSchedule::default(), 1e5, 5.0, None);
        assert_eq!(p.refinement_floor_um, None);
        assert!(
            p.warnings[0].starts_with("No prescan has run yet"),
            "{:?}",
            p.warnings
        );
    }

    #[test]
    fn figures_are_trimmed_to_three_digits() {
        assert_eq!(trim(0.1234), "0.123");
        assert_eq!(trim(12.0), "12");
        assert_eq!(trim(3.0), "3");
        assert_eq!(trim(0.0), "0");
        assert_eq!(trim(1234.6), "1235");
    }
}
