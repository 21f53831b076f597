//! What the data directory keeps for a lab notebook: the recent prescans across a
//! restart, the frame JSON's provenance (time, clock, scanner, software) and truth in
//! the API's units, and the compact truth files.

use std::num::NonZeroUsize;

use crate::common;

use common::{TestDaemon, run_job, small};
use postfit::api::pb;
use tonic::Code;

/// The prescan `id` (the latest with an empty id), or the gRPC code refusing it.
async fn prescan(
    c: &mut pb::scanner_service_client::ScannerServiceClient<tonic::transport::Channel>,
    id: &str,
) -> Result<pb::Prescan, Code> {
    c.get_prescan(pb::GetPrescanRequest { id: id.into() })
        .await
        .map(tonic::Response::into_inner)
        .map_err(|s| s.code())
}

/// Asserts `got` is prescan `want`, field for field, naming the first difference
/// (a prescan's samples are too many to print whole).
fn assert_same(got: Result<pb::Prescan, Code>, want: &pb::Prescan) {
    let got = got.unwrap_or_else(|code| panic!("prescan {}: {code:?}", want.id));
    for (name, a, b) in [
        ("forward_v", &got.forward_v, &want.forward_v),
        ("backward_v", &got.backward_v, &want.backward_v),
        ("phase_u", &got.phase_u, &want.phase_u),
    ] {
        assert_eq!(a.len(), b.len(), "{}: {name} length", want.id);
        if let Some(i) = (0..a.len()).find(|&i| a[i].to_bits() != b[i].to_bits()) {
            panic!("{}: {name}[{i}] is {} instead of {}", want.id, a[i], b[i]);
        }
    }
    let strip = |p: &pb::Prescan| pb::Prescan {
        forward_v: Vec::new(),
        backward_v: Vec::new(),
        phase_u: Vec::new(),
        ..p.clone()
    };
    assert_eq!(strip(&got), strip(want));
}

#[tokio::test]
async fn prescans_survive_a_restart_and_only_the_newest_kept_are() {
    let keep_two = |raw: &mut postfit::config::RawSettings| {
        small(raw);
        raw.storage.prescans_kept = NonZeroUsize::new(2).unwrap();
    };
    let d = TestDaemon::start(keep_two).await;
    let mut c = d.scanner().await;
    let mut made = Vec::new();
    for _ in 0..3 {
        let job = run_job(&mut c, false).await;
        assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
        made.push(prescan(&mut c, &job.prescan_id).await.expect("just made"));
    }
    // The bound holds in memory already: the first is gone.
    assert_eq!(prescan(&mut c, &made[0].id).await, Err(Code::NotFound));
    let dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;

    let d = TestDaemon::start_in(&dir, keep_two).await;
    let mut c = d.scanner().await;
    // The same prescans, field for field: the latest, and the one before by id.
    assert_same(prescan(&mut c, "").await, &made[2]);
    assert_same(prescan(&mut c, &made[1].id).await, &made[1]);
    assert_eq!(prescan(&mut c, &made[0].id).await, Err(Code::NotFound));
    let files = std::fs::read_dir(dir.join("prescans")).unwrap().count();
    assert_eq!(files, 2, "the oldest prescan's file is removed");

    // A new prescan gets an id of its own (even within the same second's boot
    // stamp), becomes the latest, and pushes the oldest kept out.
    let job = run_job(&mut c, false).await;
    assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    assert!(
        made.iter().all(|p| p.id != job.prescan_id),
        "{}",
        job.prescan_id
    );
    assert_eq!(prescan(&mut c, "").await.map(|p| p.id), Ok(job.prescan_id));
    assert_eq!(prescan(&mut c, &made[1].id).await, Err(Code::NotFound));
    assert_same(prescan(&mut c, &made[2].id).await, &made[2]);
    d.stop().await;
    drop(temp);
}

/// A frame's metadata file, as written.
fn frame_json(data_dir: &std::path::Path, id: &str) -> serde_json::Value {
    let path = data_dir.join("frames").join(id).join(format!("{id}.json"));
    serde_json::from_slice(&std::fs::read(&path).expect("frame JSON")).expect("valid JSON")
}

/// The commit the checkout is at, as `git` says, or `unknown` outside git: what the
/// build must have captured.
fn expected_commit() -> String {
    std::process::Command::new("git")
        .args(["-C", env!("CARGO_MANIFEST_DIR"), "rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|out| out.status.success())
        .map(|out| String::from_utf8(out.stdout).unwrap().trim().to_owned())
        .unwrap_or_else(|| "unknown".to_owned())
}

/// Small scan settings and seed 7 (what the frame must record).
fn seeded(raw: &mut postfit::config::RawSettings) {
    small(raw);
    raw.scan.pixels = 16;
    raw.device.seed = 7;
}

#[tokio::test]
async fn the_frame_json_records_time_instrument_software_and_truth_in_api_units() {
    let d = TestDaemon::start(seeded).await;
    let mut sim = d.simulator().await;
    sim.set_drift(pb::SetDriftRequest {
        enabled: false,
        ..Default::default()
    })
    .await
    .unwrap();
    let mut c = d.scanner().await;
    let f = common::frame(&mut c).await;
    let json = frame_json(&d.data_dir, &f.id);

    // created_at: RFC 3339 in UTC, the instant the API reports.
    let text = json["created_at"].as_str().expect("created_at is text");
    assert!(text.ends_with('Z'), "UTC: {text}");
    let at = time::OffsetDateTime::parse(text, &time::format_description::well_known::Rfc3339)
        .unwrap_or_else(|e| panic!("{text} is not RFC 3339: {e}"));
    let api = f.created_at.expect("created_at");
    assert_eq!(at.unix_timestamp(), api.seconds, "{text}");
    assert_eq!(i64::from(at.nanosecond()), i64::from(api.nanos), "{text}");

    // The instrument: backend, clock, and the simulator's seed, parameters and drift.
    let instrument = &json["instrument"];
    assert_eq!(instrument["backend"], "simulator");
    assert_eq!(instrument["clock"], "virtual");
    let mut expected = postfit::config::RawSettings::default();
    seeded(&mut expected);
    assert_eq!(instrument["simulator"]["seed"], 7);
    assert_eq!(
        instrument["simulator"]["parameters"],
        serde_json::to_value(&expected.simulator).unwrap()
    );
    assert_eq!(instrument["simulator"]["drift"], false);

    // The software: the package version and the commit built from.
    assert_eq!(json["software"]["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(json["software"]["git_commit"], expected_commit().as_str());

    // Truth: the API's names and units, the same numbers; no µm field left.
    let truth = &json["truth"];
    let api = f.truth.expect("simulator truth");
    for (key, want) in [
        ("rms_error_pct", api.rms_error_pct),
        ("max_error_pct", api.max_error_pct),
        ("rms_error_nm", api.rms_error_nm),
        ("noise_rms_nm", api.noise_rms_nm),
        ("ringing_rms_nm", api.ringing_rms_nm),
    ] {
        assert_eq!(truth[key].as_f64(), Some(want), "truth.{key}");
    }
    assert_eq!(
        json["fidelity"]["height_rms_error_nm"].as_f64(),
        api.height_rms_error_nm
    );
    let keys: Vec<&String> = truth.as_object().unwrap().keys().collect();
    assert!(
        keys.iter().all(|k| !k.ends_with("_um") || *k == "range_um"),
        "{keys:?}"
    );
    assert_eq!(truth["range_um"].as_f64(), Some(18.0));
    d.stop().await;
}

#[tokio::test]
async fn the_truth_is_two_gsf_images_and_old_json_truth_still_reads() {
    let d = TestDaemon::start(seeded).await;
    let mut c = d.scanner().await;
    let f = common::frame(&mut c).await;
    let id = f.id.clone();
    let dir = d.data_dir.join("frames").join(&id);
    let truth = d
        .simulator()
        .await
        .get_frame_truth(pb::GetFrameTruthRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(truth.metrics, f.truth, "the frame's own metrics");

    // The positions are GSF images (read by the independent oracle), listed with
    // the frame's files; GetFrameTruth returns their pixels in µm.
    for (name, served) in [
        ("truth-x-trace", &truth.trace_x_um),
        ("truth-x-retrace", &truth.retrace_x_um),
    ] {
        let file = format!("{id}-{name}.gsf");
        assert!(
            f.files.contains(&format!("frames/{id}/{file}")),
            "{file} in {:?}",
            f.files
        );
        let bytes = std::fs::read(dir.join(&file)).unwrap();
        let gsf = common::gsf::oracle_read(&bytes);
        assert_eq!(gsf.value("XRes"), "16");
        assert_eq!(gsf.value("YRes"), "8");
        assert_eq!(gsf.value("ZUnits"), "m");
        assert_eq!(bytes.len(), gsf.header_len + gsf.padding + 4 * 16 * 8);
        let um: Vec<f64> = gsf.data.iter().map(|&m| f64::from(m) * 1e6).collect();
        assert_eq!(&um, served, "{file}");
        // True positions of a 18 µm scan centred on 14.1 µm, tracked to < 1 %.
        assert!(um.iter().all(|x| (4.0..24.2).contains(x)), "{file}: {um:?}");
    }
    // The JSON keeps the metrics only.
    let small_json = std::fs::read(dir.join(format!("{id}-truth.json"))).unwrap();
    let doc: serde_json::Value = serde_json::from_slice(&small_json).unwrap();
    assert!(doc.get("trace_x_um").is_none());
    assert_eq!(
        doc["metrics"]["rms_error_pct"].as_f64(),
        Some(f.truth.unwrap().rms_error_pct)
    );
    assert!(small_json.len() < 2048, "{} bytes", small_json.len());

    // A frame saved before: its truth a JSON document with the arrays in µm.
    let old_trace: Vec<f64> = (0..16 * 8).map(|i| 5.0 + f64::from(i) / 8.0).collect();
    let old_retrace: Vec<f64> = old_trace.iter().rev().copied().collect();
    let dir_path = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    for name in ["truth-x-trace", "truth-x-retrace"] {
        std::fs::remove_file(dir.join(format!("{id}-{name}.gsf"))).unwrap();
    }
    let old = serde_json::json!({
        "trace_x_um": old_trace,
        "retrace_x_um": old_retrace,
        "metrics": { "rms_error_um": 0.1, "max_error_um": 0.2, "rms_error_inner_um": 0.1,
            "max_error_inner_um": 0.2, "noise_rms_um": 0.003, "ringing_rms_um": 0.003,
            "range_um": 18.0, "cycles": 8 },
    });
    std::fs::write(dir.join(format!("{id}-truth.json")), old.to_string()).unwrap();
    let d = TestDaemon::start_in(&dir_path, seeded).await;
    let read = d
        .simulator()
        .await
        .get_frame_truth(pb::GetFrameTruthRequest { id: id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(read.trace_x_um, old_trace);
    assert_eq!(read.retrace_x_um, old_retrace);
    d.stop().await;
    drop(temp);
}

/// The measurement in BENCHMARKS.md ("Frame files"), not a check: the truth files of
/// a 1024 × 1024 frame, and the size the JSON arrays they replaced would have had
/// for the same positions. `cargo test --test it lab_records::truth_files_of_a_1024 --
/// --ignored --nocapture`.
#[tokio::test]
#[ignore = "a measurement: 1024 x 1024 pixels, seconds of CPU"]
async fn truth_files_of_a_1024_square_frame() {
    let d = TestDaemon::start(|raw| {
        raw.scan.pixels = 1024;
        raw.scan.lines = 1024;
    })
    .await;
    let mut c = d.scanner().await;
    let f = common::frame(&mut c).await;
    let truth = d
        .simulator()
        .await
        .max_decoding_message_size(64 << 20)
        .get_frame_truth(pb::GetFrameTruthRequest { id: f.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let dir = d.data_dir.join("frames").join(&f.id);
    let mut total = 0;
    for name in ["truth.json", "truth-x-trace.gsf", "truth-x-retrace.gsf"] {
        let len = std::fs::metadata(dir.join(format!("{}-{name}", f.id)))
            .unwrap()
            .len();
        total += len;
        eprintln!("{name}: {len} bytes");
    }
    let metrics = serde_json::json!({ "rms_error_um": 0.0 });
    let old = serde_json::json!({
        "trace_x_um": truth.trace_x_um,
        "retrace_x_um": truth.retrace_x_um,
        "metrics": metrics,
    });
    let old_len = format!("{old:#}\n").len();
    eprintln!("truth now: {total} bytes; as the JSON arrays written before: {old_len} bytes");
    d.stop().await;
}

#[tokio::test]
async fn a_missing_truth_image_is_data_loss_naming_the_file() {
    let d = TestDaemon::start(seeded).await;
    let f = common::frame(&mut d.scanner().await).await;
    let data_dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    let file = format!("{}-truth-x-retrace.gsf", f.id);
    std::fs::remove_file(data_dir.join("frames").join(&f.id).join(&file)).unwrap();
    let d = TestDaemon::start_in(&data_dir, seeded).await;
    let status = d
        .simulator()
        .await
        .get_frame_truth(pb::GetFrameTruthRequest { id: f.id.clone() })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::DataLoss, "{}", status.message());
    assert!(status.message().contains(&file), "{}", status.message());
    d.stop().await;
    drop(temp);
}

/// A stored image cut short (a disk that lost its tail) answers DATA_LOSS naming the
/// frame's file, not INTERNAL, and without the server's directories; WatchFrame of
/// the stored frame and GetFrameTruth likewise.
#[tokio::test]
async fn a_truncated_image_is_data_loss_naming_the_file_but_no_server_path() {
    let d = TestDaemon::start(seeded).await;
    let f = common::frame(&mut d.scanner().await).await;
    let dir = d.data_dir.join("frames").join(&f.id);
    for name in ["retrace", "truth-x-trace"] {
        let path = dir.join(format!("{}-{name}.gsf", f.id));
        let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        file.set_len(1000).unwrap();
    }
    let server_dir = d.data_dir.display().to_string();
    let mut c = d.scanner().await;
    let pixels = c
        .get_frame(pb::GetFrameRequest {
            id: f.id.clone(),
            include_pixels: true,
        })
        .await
        .unwrap_err();
    let watched = match c
        .watch_frame(pb::WatchFrameRequest { id: f.id.clone() })
        .await
    {
        Ok(_) => panic!("WatchFrame of a damaged frame answered"),
        Err(e) => e,
    };
    let truth = d
        .simulator()
        .await
        .get_frame_truth(pb::GetFrameTruthRequest { id: f.id.clone() })
        .await
        .unwrap_err();
    for (status, file) in [
        (pixels, "retrace.gsf"),
        (watched, "retrace.gsf"),
        (truth, "truth-x-trace.gsf"),
    ] {
        assert_eq!(status.code(), Code::DataLoss, "{}", status.message());
        let named = format!("{}/{}-{file}", f.id, f.id);
        assert!(status.message().contains(&named), "{}", status.message());
        assert!(
            !status.message().contains(&server_dir),
            "{}",
            status.message()
        );
    }
    d.stop().await;
}
