//! What the daemon reports about the refinement of a frame's fit, in one place
//! ([`refinement_of`]): GetFrame's fit, GetPrescan's prescan, and the fit record of the
//! frame's JSON metadata (its `refinement`: the error of each drive measured, why it
//! stopped, whether the learning was carried from the previous frame), which the API
//! does not carry. A field the daemon adds is mapped here; until it is, it is kept as
//! it comes under `unmapped_metadata`, so no new figure is lost.

use serde::Serialize;
use serde_json::Value;

use postfit_proto as pb;

/// What the daemon reported about the refinement of a frame's fit (see
/// [`refinement_of`]); `None` where it reports nothing of the kind.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Refinement {
    /// Learning iterations the refinement ran (GetFrame's `fit.refinements`).
    pub iterations: Option<u32>,
    /// The fit's polynomial order.
    pub fit_order: Option<u32>,
    /// The error of each drive the refinement measured, in order, nm: the first is the
    /// drive it started from (metadata `fit.refinement.errors_um`: the smoothed,
    /// cycle-averaged `reference − reading`).
    pub errors_nm: Option<Vec<f64>>,
    /// Which of those drives was kept (0-based; `None` also when the last correction,
    /// made after the last measurement, was kept).
    pub kept: Option<u64>,
    /// Why it stopped (`at_noise_floor`, `converged`, `max_iterations`).
    pub stop: Option<String>,
    /// The noise the errors are measured through, nm.
    pub noise_floor_nm: Option<f64>,
    /// Whether it started from the correction learned on the previous frame of the
    /// same line.
    pub carried: Option<bool>,
    /// A carried correction that no longer held and was dropped, and why.
    pub carried_rejected: Option<String>,
    /// Device time of the refinement, s.
    pub refinement_s: Option<f64>,
    /// Whether the fit drives with a learned correction beyond its polynomials.
    pub correction: Option<bool>,
    /// The fit's RMS residual against its prescan, forward and backward, V.
    pub fit_residual_rms_v: Option<[f64; 2]>,
    /// The prescan's closed-loop tracking error, nm RMS (GetPrescan).
    pub prescan_tracking_rms_nm: Option<f64>,
    /// Device time of the prescan's recording alone, s (GetPrescan).
    pub prescan_recording_s: Option<f64>,
    /// RMS drive change since the previous frame's fit, V.
    pub drift_since_previous_fit_v: Option<f64>,
    /// Fields of the frame's JSON metadata that this tool does not map (new fields show
    /// up here): of its top level, of its `fit` record and of the fit's `refinement`,
    /// each without the fields mapped (or left out as bulk).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unmapped_metadata: Option<Value>,
}

/// The frame metadata's top-level fields that are mapped elsewhere (or are bulk).
const MAPPED_FRAME_FIELDS: &[&str] = &[
    "id",
    "created_at",
    "instrument",
    "software",
    "settings",
    "fit",
    "prescan_id",
    "started_device_s",
    "duration_s",
    "prescan_duration_s",
    "truth",
    "fidelity",
    "monitor_error_pct",
    "drift_since_previous_fit_v",
    "files",
    "pixels",
    "lines",
    "served_line_rate_hz",
    "warnings",
];

/// The metadata fit record's fields that are mapped (or are bulk: the polynomials,
/// the correction's knots, the settings).
const MAPPED_FIT_FIELDS: &[&str] = &[
    "fit",
    "source",
    "created_at",
    "created_device_s",
    "prescan_id",
    "settings",
    "residual",
    "locked",
    "refinements",
    "correction",
    "refinement",
];

/// The fit's `refinement` record's fields that are mapped.
const MAPPED_REFINEMENT_FIELDS: &[&str] = &[
    "errors_um",
    "kept",
    "stop",
    "noise_floor_um",
    "carried",
    "carried_rejected",
    "duration_s",
];

/// The fields of `object` not in `known` (`None`: none, or not an object).
fn unmapped(object: Option<&Value>, known: &[&str]) -> Option<serde_json::Map<String, Value>> {
    let extra: serde_json::Map<String, Value> = object?
        .as_object()?
        .iter()
        .filter(|(k, _)| !known.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    (!extra.is_empty()).then_some(extra)
}

/// What the daemon reports about a frame's refinement, from GetFrame, GetPrescan (the
/// frame's prescan, if it ran one) and the frame's JSON metadata (the fit record's
/// `refinement`, which the API does not carry). The one place that maps it: a field
/// the daemon adds is read here; until then it is kept under `unmapped_metadata`.
pub fn refinement_of(
    frame: &pb::Frame,
    prescan: Option<&pb::Prescan>,
    metadata: Option<&Value>,
) -> Refinement {
    let fit = frame.fit.as_ref();
    let fit_record = metadata
        .and_then(|m| m.get("fit"))
        .filter(|f| f.is_object());
    let refined = fit_record
        .and_then(|f| f.get("refinement"))
        .filter(|r| r.is_object());
    let field = |name: &str| refined.and_then(|r| r.get(name));
    let nm = |v: &Value| v.as_f64().map(|um| um * 1e3);
    let mut extra = unmapped(metadata, MAPPED_FRAME_FIELDS).unwrap_or_default();
    let mut fit_extra = unmapped(fit_record, MAPPED_FIT_FIELDS).unwrap_or_default();
    if let Some(r) = unmapped(refined, MAPPED_REFINEMENT_FIELDS) {
        fit_extra.insert("refinement".into(), Value::Object(r));
    }
    if !fit_extra.is_empty() {
        extra.insert("fit".into(), Value::Object(fit_extra));
    }
    Refinement {
        iterations: fit.map(|f| f.refinements),
        fit_order: fit.map(|f| f.order),
        errors_nm: field("errors_um")
            .and_then(Value::as_array)
            .map(|e| e.iter().filter_map(nm).collect()),
        kept: field("kept").and_then(Value::as_u64),
        stop: field("stop").and_then(Value::as_str).map(str::to_owned),
        noise_floor_nm: field("noise_floor_um").and_then(nm),
        carried: field("carried").and_then(Value::as_bool),
        carried_rejected: field("carried_rejected")
            .and_then(Value::as_str)
            .map(str::to_owned),
        refinement_s: field("duration_s").and_then(Value::as_f64),
        correction: fit_record
            .filter(|f| f.get("refinements").is_some())
            .map(|f| f.get("correction").is_some_and(|c| !c.is_null())),
        fit_residual_rms_v: fit
            .and_then(|f| f.residual)
            .map(|r| [r.forward_rms_v, r.backward_rms_v]),
        prescan_tracking_rms_nm: prescan.map(|p| p.tracking_rms_um * 1e3),
        prescan_recording_s: prescan.map(|p| p.duration_s),
        drift_since_previous_fit_v: frame.drift_since_previous_fit_v,
        unmapped_metadata: (!extra.is_empty()).then_some(Value::Object(extra)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refinement_maps_the_fit_and_its_record_and_keeps_unknown_metadata_fields() {
        let frame = pb::Frame {
            fit: Some(pb::Fit {
                order: 5,
                refinements: 3,
                residual: Some(pb::OrderResidual {
                    order: 5,
                    forward_rms_v: 0.1,
                    backward_rms_v: 0.2,
                }),
                ..Default::default()
            }),
            drift_since_previous_fit_v: Some(0.01),
            ..Default::default()
        };
        let prescan = pb::Prescan {
            tracking_rms_um: 0.03,
            duration_s: 1.25,
            ..Default::default()
        };
        // The fit record as the daemon writes it, with fields this tool does not know.
        let meta = serde_json::json!({
            "id": "frame-000001",
            "fit": {
                "refinements": 3, "fit": {}, "correction": { "forward": [0.0], "backward": [0.0] },
                "refinement": {
                    "errors_um": [0.05, 0.02, 0.01], "kept": 2, "stop": "converged",
                    "noise_floor_um": 0.004, "carried": true, "carried_rejected": null,
                    "duration_s": 0.75, "new_figure": 7,
                },
                "origin": "carried",
            },
            "drift_tracking": [0.5, 0.1],
        });
        let r = refinement_of(&frame, Some(&prescan), Some(&meta));
        assert_eq!(r.iterations, Some(3));
        assert_eq!(r.fit_order, Some(5));
        let errors = r.errors_nm.unwrap();
        assert_eq!(errors.len(), 3);
        assert!((errors[0] - 50.0).abs() < 1e-9 && (errors[2] - 10.0).abs() < 1e-9);
        assert_eq!(r.kept, Some(2));
        assert_eq!(r.stop.as_deref(), Some("converged"));
        assert!((r.noise_floor_nm.unwrap() - 4.0).abs() < 1e-9);
        assert_eq!((r.carried, r.carried_rejected), (Some(true), None));
        assert_eq!(r.refinement_s, Some(0.75));
        assert_eq!(r.correction, Some(true));
        assert_eq!(r.fit_residual_rms_v, Some([0.1, 0.2]));
        assert!((r.prescan_tracking_rms_nm.unwrap() - 30.0).abs() < 1e-9);
        assert_eq!(r.prescan_recording_s, Some(1.25));
        assert_eq!(
            r.unmapped_metadata,
            Some(serde_json::json!({
                "drift_tracking": [0.5, 0.1],
                "fit": { "origin": "carried", "refinement": { "new_figure": 7 } },
            }))
        );
        // A frame without a fit, prescan or metadata reports nothing.
        let bare = refinement_of(&pb::Frame::default(), None, None);
        assert_eq!(bare, Refinement::default());
    }
}
