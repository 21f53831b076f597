//! PreviewScanSettings: what the daemon expects of scan settings before they are
//! applied. Oracles: the schedule's documented points, the prescan's own noise
//! estimate (GetPrescan), the frame the daemon stored (GetFrame), UpdateScanSettings'
//! refusal of the same field, and an envelope map written by the test.

use crate::common::{self, TestDaemon, small};
use postfit::api::pb;
use tonic::Code;

fn patch(range_um: f64, line_rate_hz: f64) -> pb::PreviewScanSettingsRequest {
    pb::PreviewScanSettingsRequest {
        settings: Some(pb::ScanSettings {
            range_um: Some(range_um),
            line_rate_hz: Some(line_rate_hz),
            ..Default::default()
        }),
    }
}

#[tokio::test]
async fn a_preview_says_the_gains_the_learning_and_the_noise_and_changes_nothing() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let before = c
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .unwrap()
        .into_inner();

    // Before any prescan: the schedule's gentle point at 1 line/s, the noise unknown.
    let p = c
        .preview_scan_settings(patch(0.5, 1.0))
        .await
        .unwrap()
        .into_inner();
    let s = p.settings.unwrap();
    assert_eq!((s.range_um, s.line_rate_hz), (Some(0.5), Some(1.0)));
    assert_eq!(s.pixels, before.pixels, "unset fields keep their value");
    assert_eq!(p.prescan_gains_source, "schedule: the point from 0 lines/s");
    // The gentle tuning (README, "The operating envelope"): ki 5000, no derivative.
    let g = p.prescan_gains.unwrap();
    assert_eq!((g.ki_v_per_um_s, g.kd_v_s_per_um), (5000.0, 0.0));
    assert!((p.line_period_s - 1.0).abs() < 1e-9);
    let lines = f64::from(before.lines.unwrap());
    assert!((p.imaging_s - lines).abs() < 1e-9);
    // The bounds as the proto states them (the frame below checks them against what
    // a frame took): the prescan and a first pass; each later pass a line shorter.
    let pct = |n: u32| 100.0 * f64::from(n) / lines;
    let first = p.prescan_lines + p.refinement_pass_lines;
    assert!((p.overhead_min_pct - pct(first)).abs() < 1e-9);
    let most = first + (p.max_refinements - 1) * (p.refinement_pass_lines - 1);
    assert!((p.overhead_max_pct - pct(most)).abs() < 1e-9);
    assert!(p.refits);
    assert_eq!(p.sensor_noise_nm, None);
    assert!(
        p.warnings[0].starts_with("No prescan has run yet"),
        "{:?}",
        p.warnings
    );
    assert!(p.measured_here.is_empty() && p.envelope.is_empty());
    // The moderate point from 3 lines/s (README: ki 20 000, kd 0.0002), the
    // high-gain one from 7 (ki 50 000, kd 0.00035).
    for (rate, from, ki, kd) in [(4.0, 3, 20_000.0, 0.0002), (10.0, 7, 50_000.0, 0.00035)] {
        let fast = c
            .preview_scan_settings(patch(18.0, rate))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            fast.prescan_gains_source,
            format!("schedule: the point from {from} lines/s")
        );
        let g = fast.prescan_gains.unwrap();
        assert_eq!(
            (g.ki_v_per_um_s, g.kd_v_s_per_um),
            (ki, kd),
            "{rate} lines/s"
        );
    }

    // A refused field: refused as UpdateScanSettings refuses it, word for word.
    let bad = patch(-1.0, 1.0);
    let previewed = c.preview_scan_settings(bad).await.unwrap_err();
    let updated = c
        .update_scan_settings(pb::UpdateScanSettingsRequest {
            settings: bad.settings,
            lease_id: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(previewed.code(), Code::InvalidArgument);
    assert_eq!(previewed.message(), updated.message());

    // Nothing was applied.
    let after = c
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(after, before);

    // Before the first frame no drift rate is carried: at 10 lines/s (not followed
    // live, the drift tracked) the frame leads in RATE_LEAD_IN_LINES = 4 lines to
    // learn it, 2 beyond the lead_in_cycles asked, taken from the refinement's
    // passes beyond its fourth (8 → 6).
    let ahead = c
        .preview_scan_settings(pb::PreviewScanSettingsRequest::default())
        .await
        .unwrap()
        .into_inner();
    let asked = ahead.settings.as_ref().unwrap();
    assert_eq!(
        (asked.lead_in_cycles, asked.refine_iterations),
        (Some(2), Some(8))
    );
    assert_eq!(ahead.rate_lead_in_lines, 2);
    assert_eq!(ahead.drift_rate_carried_for_s, None);
    assert_eq!(ahead.max_refinements, 6);
    assert!(
        ahead
            .warnings
            .iter()
            .any(|w| w.starts_with("No drift rate is carried")),
        "{:?}",
        ahead.warnings
    );

    // After a frame: the noise as its prescan estimated it, and the frame itself.
    let frame = common::frame(&mut c).await;
    let prescan = c
        .get_prescan(pb::GetPrescanRequest { id: String::new() })
        .await
        .unwrap()
        .into_inner();
    let here = c
        .preview_scan_settings(pb::PreviewScanSettingsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(here.sensor_noise_nm, Some(prescan.sensor_noise_nm));
    assert_eq!(here.sensor_noise_prescan_id, prescan.id);
    let sigma_nm = prescan.sensor_noise_nm;
    assert!(
        (50.0..200.0).contains(&sigma_nm),
        "σ {sigma_nm} nm (the simulator's: 100)"
    );
    let listed: Vec<&str> = here
        .measured_here
        .iter()
        .map(|f| f.label.as_str())
        .collect();
    assert_eq!(listed, [frame.id.as_str()]);
    let m = &here.measured_here[0];
    let fit = frame.fit.as_ref().unwrap();
    assert_eq!(m.refinements, fit.refinements);
    assert_eq!(m.overhead_s, frame.prescan_duration_s);
    assert!((m.overhead_pct - 100.0 * frame.prescan_duration_s / here.imaging_s).abs() < 1e-9);
    assert_eq!(m.rms_error_nm, frame.truth.map(|t| t.rms_error_nm));
    // The learning the preview promised is the learning the frame had: its device
    // time is the prescan, a first pass of refinement_pass_lines and each later pass
    // one line shorter (no settling line), the lead-in lines it added to learn the
    // drift's rate (its settings say how many), plus the approach to the line start
    // (a ramp and a closed-loop settle, a small fraction of a line here).
    let k = fit.refinements;
    let added = frame.settings.as_ref().unwrap().lead_in_cycles.unwrap() - 2;
    assert_eq!(added, ahead.rate_lead_in_lines);
    assert!(k >= 1 && k <= ahead.max_refinements, "{k} passes");
    let lines = ahead.prescan_lines
        + ahead.refinement_pass_lines
        + (k - 1) * (ahead.refinement_pass_lines - 1)
        + added;
    let learnt_s = f64::from(lines) * ahead.line_period_s;
    let approach_s = frame.prescan_duration_s - learnt_s;
    assert!(
        (0.0..0.5 * here.line_period_s).contains(&approach_s),
        "{} s of prescan and refinement for {lines} lines of {} s",
        frame.prescan_duration_s,
        here.line_period_s
    );
    let pct = 100.0 * frame.prescan_duration_s / ahead.imaging_s;
    assert!(
        ahead.overhead_min_pct <= pct
            && pct <= ahead.overhead_max_pct + 100.0 * approach_s / ahead.imaging_s + 1e-9,
        "{pct} % outside {}–{} %",
        ahead.overhead_min_pct,
        ahead.overhead_max_pct
    );
    // The frame measured the rate, and the next frame of the line starts from it
    // for as long as the image took again (its first line to its end, the frame
    // finished a moment ago): no rate lead-in, every pass back.
    let tracking = frame.drift_tracking.as_ref().expect("a tracked frame");
    assert_eq!(tracking.measured_rate_v_per_line.len(), 2);
    let carried = here.drift_rate_carried_for_s.expect("a rate carried");
    let image_s = f64::from(frame.settings.as_ref().unwrap().lines.unwrap()) * here.line_period_s;
    assert!(
        (0.0..=image_s + 1e-9).contains(&carried),
        "carried for {carried} s, the image {image_s} s"
    );
    assert_eq!((here.rate_lead_in_lines, here.max_refinements), (0, 8));
    assert!(
        !here
            .warnings
            .iter()
            .any(|w| w.starts_with("No drift rate is carried")),
        "{:?}",
        here.warnings
    );
    // Another line has no frame yet.
    let other = c
        .preview_scan_settings(patch(5.0, 10.0))
        .await
        .unwrap()
        .into_inner();
    assert!(other.measured_here.is_empty());
    // What the noise allows, from the documented rule: max(5 % of the range, 4
    // floors), the floor σ / √(kept lines × the smoothing window).
    let small = c
        .preview_scan_settings(patch(0.5, 40.0))
        .await
        .unwrap()
        .into_inner();
    let half = 100_000 / 40 / 2;
    let floor = sigma_nm / ((2 * (half / 32)) as f64).sqrt();
    let allowed = small.tracking_allowed_nm.unwrap();
    assert!(
        (allowed - (0.05 * 500.0_f64).max(4.0 * floor)).abs() < 1e-6,
        "{allowed} nm"
    );
    let below = small.noise_limited_below_um.unwrap();
    assert!((below - 4.0 * floor / 1e3 / 0.05).abs() < 1e-9);
    assert_eq!(
        small
            .warnings
            .iter()
            .any(|w| w.starts_with("The range is below")),
        0.5 < below,
        "{:?}",
        small.warnings
    );
    d.stop().await;
}

#[tokio::test]
async fn a_preview_quotes_the_envelope_maps_nearest_cell_and_says_whose_it_is() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("envelope.json");
    // A map of two postfit cells, measured (as far as it says) on this very
    // simulator: its parameters are the daemon's defaults.
    let params = serde_json::to_value(postfit::config::RawSettings::default().simulator).unwrap();
    let frame = |role: &str, passes: u32, nm: f64| {
        serde_json::json!({"role": role, "status": "ok", "error": null,
            "rms_error_nm": nm, "noise_rms_nm": 0.8, "overhead_s": 2.5,
            "refinement": {"iterations": passes}})
    };
    let map = serde_json::json!({
        "tool": "postfit-sim envelope", "seed": 1, "params": params,
        "software": {"daemon_git_commit": "abcdef0123"},
        "cells": [
            {"mode": "postfit", "range_um": 1.0, "line_rate_hz": 4.0,
             "frames": [frame("first_frame", 3, 8.3), frame("steady_state", 1, 5.9)]},
            {"mode": "postfit", "range_um": 18.0, "line_rate_hz": 4.0,
             "frames": [frame("first_frame", 4, 9.3), frame("steady_state", 1, 8.9)]},
        ]
    });
    std::fs::write(&path, map.to_string()).unwrap();
    let at = path.clone();
    let d = TestDaemon::start(move |raw| {
        small(raw);
        raw.device.envelope_map = Some(at);
    })
    .await;
    let mut c = d.scanner().await;
    let p = c
        .preview_scan_settings(patch(2.0, 5.0))
        .await
        .unwrap()
        .into_inner();
    let labels: Vec<&str> = p.envelope.iter().map(|f| f.label.as_str()).collect();
    assert_eq!(labels, ["first frame", "steady state"]);
    assert_eq!(p.envelope[0].refinements, 3);
    assert_eq!(p.envelope[0].rms_error_nm, Some(8.3));
    assert_eq!(p.envelope[1].rms_error_nm, Some(5.9));
    // The cell's 2.5 s of learning at 4 lines/s is 10 line periods: at 5 lines/s
    // 2 s, against this frame's imaging.
    assert_eq!(p.envelope[0].overhead_s, 2.5);
    assert!((p.envelope[0].overhead_pct - 100.0 * 2.0 / p.imaging_s).abs() < 1e-9);
    // Observers see the map's file name, not where it lies on the server.
    assert!(
        p.envelope_source.starts_with("envelope.json ("),
        "{}",
        p.envelope_source
    );
    assert!(!p.envelope_source.contains(dir.path().to_str().unwrap()));
    assert!(
        p.envelope_source
            .contains("measured on this simulated scanner"),
        "{}",
        p.envelope_source
    );
    assert!(
        p.envelope_source
            .contains("the cell at 4 lines/s over 1 µm"),
        "{}",
        p.envelope_source
    );
    // Another drive mode: the map has none.
    let mut closed = patch(2.0, 5.0);
    closed.settings.as_mut().unwrap().drive_mode = pb::DriveMode::ClosedLoop as i32;
    let p = c.preview_scan_settings(closed).await.unwrap().into_inner();
    assert!(p.envelope.is_empty() && p.envelope_source.is_empty());
    d.stop().await;

    // A map that cannot be read stops the start, naming the setting and the file.
    let mut raw = common::raw_settings(&dir.path().join("data"));
    raw.device.envelope_map = Some(dir.path().join("missing.json"));
    let settings = postfit::config::Settings::validate(raw).unwrap();
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .unwrap();
    let err = postfit::daemon::run(
        settings,
        listener,
        tokio_util::sync::CancellationToken::new(),
        |_| {},
    )
    .await
    .unwrap_err();
    let text = err.to_string();
    assert!(
        text.starts_with("device.envelope_map: cannot read"),
        "{text}"
    );
    assert!(text.contains("missing.json"), "{text}");
}

/// What the preview says of `patch`, which is then applied (UpdateScanSettings, no
/// lease held).
async fn preview_then_apply(
    c: &mut postfit::api::pb::scanner_service_client::ScannerServiceClient<
        tonic::transport::Channel,
    >,
    patch: pb::ScanSettings,
) -> pb::ScanSettingsPreview {
    let preview = c
        .preview_scan_settings(pb::PreviewScanSettingsRequest {
            settings: Some(patch),
        })
        .await
        .expect("preview")
        .into_inner();
    c.update_scan_settings(pb::UpdateScanSettingsRequest {
        settings: Some(patch),
        lease_id: String::new(),
    })
    .await
    .expect("update scan settings");
    preview
}

#[tokio::test]
async fn each_frame_leads_in_as_the_preview_before_it_said() {
    // The oracle is the preview's promise (proto: rate_lead_in_lines,
    // drift_rate_carried_for_s) against what each frame then did: the lead-in its
    // settings record and the rate its drift tracking started from. One line
    // throughout (10 lines/s, not corrected live), the lead-in and the tracking
    // changed between frames.
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let lead_in = |frame: &pb::Frame| frame.settings.as_ref().unwrap().lead_in_cycles.unwrap();
    let started = |frame: &pb::Frame| {
        frame
            .drift_tracking
            .as_ref()
            .is_some_and(|t| !t.started_rate_v_per_line.is_empty())
    };
    let said =
        |p: &pb::ScanSettingsPreview| (p.rate_lead_in_lines, p.drift_rate_carried_for_s.is_some());
    let lead_in_of = |cycles: u32| pb::ScanSettings {
        lead_in_cycles: Some(cycles),
        ..Default::default()
    };
    let tracking = |on: bool| pb::ScanSettings {
        track_drift: Some(on),
        ..Default::default()
    };

    // A lead-in of 4 asked: already long enough to learn the rate; nothing added,
    // no pass given up.
    let p = preview_then_apply(&mut c, lead_in_of(4)).await;
    assert_eq!((said(&p), p.max_refinements), ((0, false), 8));
    let first = common::frame(&mut c).await;
    assert_eq!(lead_in(&first), 4);
    assert!(!started(&first), "no rate to start from");
    let measured = &first
        .drift_tracking
        .as_ref()
        .unwrap()
        .measured_rate_v_per_line;
    assert_eq!(measured.len(), 2, "the frame measured the rate");

    // Back to 2 on the same line: the rate is carried, so nothing is added.
    let p = preview_then_apply(&mut c, lead_in_of(2)).await;
    assert_eq!(said(&p), (0, true));
    let second = common::frame(&mut c).await;
    assert_eq!(lead_in(&second), 2);
    assert!(started(&second), "started from the carried rate");

    // Untracked: no rate is said to be carried (the frame does not use it, and
    // clears it), and none is learnt.
    let p = preview_then_apply(&mut c, tracking(false)).await;
    assert_eq!(said(&p), (0, false));
    let third = common::frame(&mut c).await;
    assert_eq!(lead_in(&third), 2);
    assert!(third.drift_tracking.is_none());

    // Tracked again: the untracked frame cleared the rate, so the next one learns
    // it in a lead-in of 4, as the preview says.
    let p = preview_then_apply(&mut c, tracking(true)).await;
    assert_eq!(said(&p), (2, false));
    let fourth = common::frame(&mut c).await;
    assert_eq!(lead_in(&fourth), 2 + p.rate_lead_in_lines);
    assert!(!started(&fourth));
    d.stop().await;
}
