//! The y offset (issue 18.9): `ScanSettings.y_offset_um` places the image in y as
//! `offset_um` places the scan in x. It is checked against the y stroke the device
//! reports, recorded in the frame's JSON and GSF files (`YOffset`, the image's top
//! edge as Gwyddion draws it: line 0, the smallest y), and it moves the image over the
//! sample: the oracle is the simulator's own grating ([`Grating::height_um`]) at the
//! lines' y.

use crate::common;

use common::{TestDaemon, small};
use postfit::api::pb;
use postfit::api::pb::scanner_service_client::ScannerServiceClient;
use postfit_core::physics::{Grating, GratingParams};
use tonic::Code;
use tonic::transport::Channel;

/// Sets `edit`'s fields and answers the settings in force.
async fn update(
    c: &mut ScannerServiceClient<Channel>,
    edit: impl FnOnce(&mut pb::ScanSettings),
) -> Result<pb::ScanSettings, tonic::Status> {
    let mut settings = pb::ScanSettings::default();
    edit(&mut settings);
    c.update_scan_settings(pb::UpdateScanSettingsRequest {
        settings: Some(settings),
        ..Default::default()
    })
    .await
    .map(|r| r.into_inner())
}

/// A frame with its pixels.
async fn frame_with_pixels(c: &mut ScannerServiceClient<Channel>) -> pb::Frame {
    let id = common::frame(c).await.id;
    c.get_frame(pb::GetFrameRequest {
        id,
        include_pixels: true,
    })
    .await
    .expect("get frame")
    .into_inner()
}

#[tokio::test]
async fn settings_a_y_offset_off_the_y_stroke_is_invalid_argument_naming_y_offset_um() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let device = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner()
        .device
        .unwrap();
    let (lo, hi) = (device.y_stroke_min_um, device.y_stroke_max_um);
    // The simulator's y axis: as long as its x stroke, centred on 0.
    let x_length = device.stroke_max_um - device.stroke_min_um;
    assert!(x_length > 19.0, "{device:?}");
    assert!((hi - lo - x_length).abs() < 1e-9, "{device:?}");
    assert!((hi + lo).abs() < 1e-9, "{device:?}");
    // Where its loop runs, and its blocks, as the simulator reports them.
    let info = postfit::device::SimulatedScanner::new(&Default::default(), 1)
        .unwrap()
        .info();
    use postfit::device::Scanner as _;
    assert_eq!(
        (device.host_loop, device.tracking),
        (info.closed_loop, info.tracking)
    );
    assert_eq!(
        (
            device.queue_blocks as usize,
            device.min_block_samples as usize,
            device.max_block_samples as usize
        ),
        (
            info.queue_blocks,
            info.min_block_samples,
            info.max_block_samples
        )
    );

    let range = 18.0;
    let before = update(&mut c, |s| s.range_um = Some(range)).await.unwrap();
    assert_eq!(before.y_offset_um, Some(0.0), "the default centres y");
    // Just inside either end: accepted.
    for y in [hi - range / 2.0 - 1e-6, lo + range / 2.0 + 1e-6] {
        let s = update(&mut c, |s| s.y_offset_um = Some(y)).await.unwrap();
        assert_eq!(s.y_offset_um, Some(y));
    }
    let inside = update(&mut c, |s| s.y_offset_um = Some(0.5)).await.unwrap();
    // Just outside either end, or not a number: refused, naming the field and the y
    // stroke's interval, and nothing changes.
    let interval = format!("{lo:.3} to {hi:.3} µm");
    for y in [hi - range / 2.0 + 1e-3, lo + range / 2.0 - 1e-3, 30.0] {
        let err = update(&mut c, |s| s.y_offset_um = Some(y))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
        assert!(
            err.message().starts_with("settings.y_offset_um = "),
            "{}",
            err.message()
        );
        assert!(err.message().contains("y stroke"), "{}", err.message());
        assert!(err.message().contains(&interval), "{}", err.message());
    }
    let err = update(&mut c, |s| s.y_offset_um = Some(f64::NAN))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("settings.y_offset_um"));
    // A range that fits at y = 0.5 but not at y = 5: the offset is named, as for x.
    let err = update(&mut c, |s| s.y_offset_um = Some(5.0))
        .await
        .unwrap_err();
    assert!(err.message().starts_with("settings.y_offset_um"));
    let now = c
        .get_scan_settings(pb::GetScanSettingsRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(now, inside, "a refused update changed nothing");
    d.stop().await;
}

#[test]
fn settings_a_y_offset_off_the_y_stroke_in_the_scan_section_stops_the_start() {
    // Validated only, never served; the listeners are port 0 all the same.
    let at = |y_offset_um: f64| {
        let mut raw = postfit::config::RawSettings::default();
        raw.server.listen = "127.0.0.1:0".into();
        raw.metrics.listen = "127.0.0.1:0".into();
        raw.scan.y_offset_um = y_offset_um;
        postfit::config::Settings::validate(raw)
    };
    let err = at(12.0).expect_err("refused").to_string();
    assert!(err.starts_with("scan.y_offset_um: 12"), "{err}");
    assert!(err.contains("y stroke"), "{err}");
    at(-0.5).expect("inside the y stroke");
}

#[tokio::test]
async fn a_frame_at_a_y_offset_records_it_in_its_json_and_its_gsf_yoffset() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let (range, x, y) = (4.0, 14.1, -3.25);
    update(&mut c, |s| {
        s.range_um = Some(range);
        s.y_offset_um = Some(y);
    })
    .await
    .unwrap();
    let frame = common::frame(&mut c).await;
    assert_eq!(frame.settings.unwrap().y_offset_um, Some(y), "GetFrame");
    let dir = d.data_dir.join("frames").join(&frame.id);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join(format!("{}.json", frame.id))).unwrap())
            .unwrap();
    assert_eq!(json["settings"]["y_offset_um"], y, "the frame's JSON");
    assert_eq!(json["settings"]["offset_um"], x);
    // Gwyddion's top-left corner: row 0 is line 0, the image's smallest y.
    let (top_m, left_m) = ((y - range / 2.0) * 1e-6, (x - range / 2.0) * 1e-6);
    assert!((top_m - -5.25e-6).abs() < 1e-18);
    for name in ["trace", "retrace", "truth-x-trace", "truth-x-retrace"] {
        let path = dir.join(format!("{}-{name}.gsf", frame.id));
        // The independent reader (tests/it/common/gsf.rs), not the writer's crate.
        let gsf = common::gsf::oracle_read(&std::fs::read(&path).unwrap());
        let value = |key: &str| gsf.float(key);
        assert!(
            (value("YOffset") - top_m).abs() < 1e-18,
            "{name}: YOffset {}",
            value("YOffset")
        );
        assert!((value("XOffset") - left_m).abs() < 1e-18, "{name}");
        assert_eq!(value("YReal"), range * 1e-6, "{name}");
    }
    // A restarted daemon reads it back from the JSON.
    let (_, temp) = d.stop_keep().await;
    let dir = temp.as_ref().unwrap().path();
    let d = TestDaemon::start_in(dir, small).await;
    let again = d
        .scanner()
        .await
        .get_frame(pb::GetFrameRequest {
            id: frame.id.clone(),
            include_pixels: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.settings.unwrap().y_offset_um, Some(y));
    d.stop().await;
}

/// The y of line `l` of `lines` centred on `y_offset` over `range`, µm: the lines'
/// centres, line 0 the smallest y.
fn line_y(y_offset: f64, range: f64, lines: usize, l: usize) -> f64 {
    y_offset - range / 2.0 + range * (l as f64 + 0.5) / lines as f64
}

#[tokio::test]
async fn a_frame_at_a_y_offset_images_another_part_of_the_grating() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    // The simulator's sample: 1.5 µm squares every 3 µm from the origin, 100 nm high,
    // ridges on top (GratingParams's defaults, which `small` keeps).
    let p = GratingParams::default();
    let grating = Grating::new(&p).unwrap();
    let on_square = |x: f64, y: f64| grating.height_um(x, y) >= p.height_um;
    let range = 1.0;
    let (pixels, lines) = (32, 8);

    // The default centre, 1 µm: x = 13.6..14.6 µm lies between the squares' columns
    // (13.5..15 µm), so nothing is there, wherever y is.
    update(&mut c, |s| s.range_um = Some(range)).await.unwrap();
    for k in 0..=100 {
        let x = 14.1 - range / 2.0 + range * f64::from(k) / 100.0;
        assert!(!on_square(x, 0.75), "the oracle: x = {x}");
    }
    let flat = frame_with_pixels(&mut c).await;
    assert_eq!(flat.settings.unwrap().y_offset_um, Some(0.0));
    assert!(
        flat.trace_um.iter().all(|&h| h == 0.0),
        "{:?}",
        flat.trace_um
    );

    // x = 12.25..13.25 µm: inside a column of squares (12..13.5 µm), with 0.25 µm to
    // spare for the position error. At y = 0 the image straddles a square's lower edge
    // (y = 0): the first half of the lines (y < 0) is floor, the second square.
    let x = 12.75;
    for k in 0..=100 {
        let xk = x - range / 2.0 + range * f64::from(k) / 100.0;
        assert!(on_square(xk, 0.75), "the oracle: x = {xk}");
    }
    update(&mut c, |s| s.offset_um = Some(x)).await.unwrap();
    let edge = frame_with_pixels(&mut c).await;
    let row = |f: &pb::Frame, l: usize| f.trace_um[l * pixels..(l + 1) * pixels].to_vec();
    for l in 0..lines {
        let y = line_y(0.0, range, lines, l);
        let heights = row(&edge, l);
        if on_square(x, y) {
            assert!(
                heights.iter().all(|&h| h >= p.height_um - 1e-6),
                "line {l} (y = {y}) is on a square: {heights:?}"
            );
        } else {
            assert!(
                heights.iter().all(|&h| h == 0.0),
                "line {l} (y = {y}) is between squares: {heights:?}"
            );
        }
    }
    assert_eq!(
        (0..lines)
            .filter(|&l| on_square(x, line_y(0.0, range, lines, l)))
            .count(),
        lines / 2,
        "the oracle: half the lines on the square"
    );

    // The y offset alone moves the image: the same x line (its fit drives any y, so
    // frames no longer refit), y = 0.25..1.25 µm all on the square, 1.75..2.75 µm all
    // between the squares' rows (1.5..3 µm).
    update(&mut c, |s| {
        s.refit_policy = pb::RefitPolicy::Never as i32;
        s.y_offset_um = Some(0.75);
    })
    .await
    .unwrap();
    let square = frame_with_pixels(&mut c).await;
    assert!(square.prescan_id.is_empty(), "no refit for a y offset");
    assert_eq!(square.settings.unwrap().y_offset_um, Some(0.75));
    for l in 0..lines {
        assert!(on_square(x, line_y(0.75, range, lines, l)), "the oracle");
        let heights = row(&square, l);
        assert!(
            heights.iter().all(|&h| h >= p.height_um - 1e-6),
            "line {l}: {heights:?}"
        );
    }
    // Not flat: the ridges on top (10 nm high) show.
    let (lo, hi) = square
        .trace_um
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &h| {
            (lo.min(h), hi.max(h))
        });
    assert!(hi - lo > p.fine_height_um / 2.0, "{lo}..{hi} µm");

    update(&mut c, |s| s.y_offset_um = Some(2.25))
        .await
        .unwrap();
    let gap = frame_with_pixels(&mut c).await;
    for l in 0..lines {
        assert!(!on_square(x, line_y(2.25, range, lines, l)), "the oracle");
    }
    assert!(gap.trace_um.iter().all(|&h| h == 0.0), "{:?}", gap.trace_um);
    d.stop().await;
}
