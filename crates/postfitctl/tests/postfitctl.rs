//! `postfitctl` as an operator runs it: the real binary as a child process against the
//! real daemon (in this process, virtual clock, loopback, temporary data directory).
//! Its output is checked against the daemon's own answers through the generated
//! client, the GSF files against the project's reader, the PNG against the frame's
//! heights after decoding it with the independent `png` crate.

#[path = "../../../tests/it/common/mod.rs"]
mod common;

use std::path::Path;
use std::process::Output;

use common::{JOB_TIMEOUT, TestDaemon, frame, small};
use postfit::api::pb;
use postfitctl::frame_png;
use serde_json::Value;

/// Runs `postfitctl --addr HOST:PORT ARGS…` (no scheme: the bare form is accepted),
/// with none of the POSTFIT_ environment of the caller, and waits for it (bounded).
async fn ctl(d: &TestDaemon, args: &[&str]) -> Output {
    ctl_at(&d.addr.to_string(), args).await
}

async fn ctl_at(addr: &str, args: &[&str]) -> Output {
    ctl_env(addr, args, &[]).await
}

/// [`ctl_at`] with `env` set for it.
async fn ctl_env(addr: &str, args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut command = tokio::process::Command::new(env!("CARGO_BIN_EXE_postfitctl"));
    command
        .arg("--addr")
        .arg(addr)
        .args(args)
        .env_remove("POSTFIT_ADDR")
        .env_remove("POSTFIT_TOKEN")
        .env_remove("POSTFIT_LEASE")
        .envs(env.iter().copied())
        .stdin(std::process::Stdio::null())
        .kill_on_drop(true);
    tokio::time::timeout(JOB_TIMEOUT, command.output())
        .await
        .unwrap_or_else(|_| panic!("postfitctl {args:?} did not finish within {JOB_TIMEOUT:?}"))
        .expect("postfitctl runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8(o.stdout.clone()).expect("UTF-8 stdout")
}

fn stderr(o: &Output) -> String {
    String::from_utf8(o.stderr.clone()).expect("UTF-8 stderr")
}

/// Asserts success and returns stdout parsed as one JSON document.
fn json_ok(o: &Output) -> Value {
    assert!(o.status.success(), "exit {:?}: {}", o.status, stderr(o));
    serde_json::from_str(&stdout(o)).unwrap_or_else(|e| panic!("{e}: {}", stdout(o)))
}

/// Asserts exit `code` and one line on stderr starting with `prefix`.
fn assert_error(o: &Output, code: i32, prefix: &str) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(code), "stderr: {err}");
    assert_eq!(err.lines().count(), 1, "one line: {err:?}");
    assert!(err.starts_with(prefix), "{err:?} starts with {prefix:?}");
}

#[tokio::test]
async fn whoami_says_the_callers_name_and_role() {
    // Without tokens: anonymous, with every right, and it says the daemon checks none.
    let d = TestDaemon::start(small).await;
    let text = stdout(&ctl(&d, &["whoami"]).await);
    assert!(
        text.lines().any(
            |l| l.starts_with("name") && l.ends_with("anonymous (the daemon checks no tokens)")
        ),
        "{text}"
    );
    assert!(
        text.lines()
            .any(|l| l.starts_with("role") && l.ends_with("ADMIN")),
        "{text}"
    );
    let v = json_ok(&ctl(&d, &["whoami", "--json"]).await);
    assert_eq!(v["role"], "ROLE_ADMIN", "{v}");
    assert_eq!(v["name"], "anonymous", "{v}");
    d.stop().await;
}

#[tokio::test]
async fn status_json_has_the_fields_of_the_status_message() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let want = c
        .get_status(pb::GetStatusRequest {})
        .await
        .unwrap()
        .into_inner();
    let v = json_ok(&ctl(&d, &["status", "--json"]).await);
    // Every field without presence is there, by its proto3 JSON name.
    for key in [
        "state",
        "device",
        "deviceTimeS",
        "maxLatenessS",
        "framesCompleted",
    ] {
        assert!(v.get(key).is_some(), "{key} in {v}");
    }
    assert_eq!(v["state"], "SCANNER_STATE_IDLE");
    assert_eq!(v["framesCompleted"], want.frames_completed.to_string());
    let device = want.device.unwrap();
    assert_eq!(v["device"]["kind"], device.kind.as_str());
    assert_eq!(v["device"]["sampleRateHz"], device.sample_rate_hz);
    assert_eq!(v["device"]["driveMaxV"], device.drive_max_v);
    assert_eq!(v["device"]["clock"], "CLOCK_KIND_VIRTUAL");
    assert!(
        v.get("job").is_none(),
        "no job runs: the optional is left out"
    );

    // The human form names the state and the units.
    let human = ctl(&d, &["status"]).await;
    assert!(human.status.success());
    let text = stdout(&human);
    assert!(
        text.lines()
            .any(|l| l.starts_with("state") && l.ends_with("IDLE")),
        "{text}"
    );
    assert!(text.contains("device time (s)"), "{text}");
    d.stop().await;
}

#[tokio::test]
async fn frame_start_watch_follows_the_job_to_its_end_and_the_frame_is_listed() {
    let d = TestDaemon::start(small).await;
    let out = ctl(&d, &["frame", "start", "--watch", "--json"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let events: Vec<Value> = stdout(&out)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    assert!(events.len() >= 2, "progress and the end: {events:?}");
    let last = events.last().unwrap();
    assert_eq!(last["kind"], "EVENT_KIND_JOB_ENDED");
    let job = &last["status"]["job"];
    assert_eq!(job["state"], "JOB_STATE_DONE");
    assert_eq!(job["kind"], "JOB_KIND_FRAME");
    let job_id = job["id"].as_str().unwrap();
    let frame_id = job["frameId"].as_str().unwrap().to_owned();
    assert!(frame_id.starts_with("frame-"), "{frame_id}");
    // Every event printed is of this job; progress never goes back.
    let mut progress = 0.0;
    for e in &events {
        assert_eq!(e["status"]["job"]["id"], job_id);
        let p = e["status"]["job"]["progress"].as_f64().unwrap();
        assert!(p >= progress, "{p} after {progress}");
        progress = p;
    }

    // The daemon agrees.
    let mut c = d.scanner().await;
    let record = c
        .get_job(pb::GetJobRequest { id: job_id.into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(record.state, pb::JobState::Done as i32);
    assert_eq!(record.frame_id, frame_id);

    let list = json_ok(&ctl(&d, &["frames", "list", "--json"]).await);
    let frames = list["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 1);
    assert_eq!(frames[0]["id"], frame_id.as_str());
    assert_eq!(frames[0]["pixels"], 32);
    assert_eq!(frames[0]["lines"], 8);

    // The stored frame's lines, one JSON message each, equal GetFrame's pixels.
    let out = ctl(&d, &["frames", "watch", &frame_id, "--json"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<Value> = stdout(&out)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 8);
    let pixels = c
        .get_frame(pb::GetFrameRequest {
            id: frame_id.clone(),
            include_pixels: true,
        })
        .await
        .unwrap()
        .into_inner();
    for (l, line) in lines.iter().enumerate() {
        assert_eq!(line["line"], l as u64);
        let trace: Vec<f64> = line["traceUm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        // Equal to the last bit but for serde_json's default float parsing (1 ulp).
        for (a, b) in trace.iter().zip(&pixels.trace_um[l * 32..(l + 1) * 32]) {
            assert!((a - b).abs() <= 1e-15 * b.abs(), "line {l}: {a} vs {b}");
        }
        assert_eq!(trace.len(), 32);
    }
    // The prescan behind the fit: residuals of orders 2..5, as GetPrescan has them.
    let p = json_ok(&ctl(&d, &["fit", "prescan", "--json"]).await);
    let want = c
        .get_prescan(pb::GetPrescanRequest { id: String::new() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(p["id"], want.id.as_str());
    assert_eq!(
        p["residuals"].as_array().unwrap().len(),
        want.residuals.len()
    );
    assert_eq!(want.residuals.len(), 4);

    // Without a terminal and without --json: the events as text lines, then the job.
    let out = ctl(&d, &["prescan", "--watch"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.starts_with("started job-"), "{text}");
    assert!(text.contains("JOB_ENDED"), "{text}");
    assert!(
        text.lines()
            .any(|l| l.starts_with("state") && l.ends_with("DONE")),
        "{text}"
    );
    d.stop().await;
}

#[tokio::test]
async fn a_failed_job_under_watch_exits_10_with_its_error() {
    let d = TestDaemon::start(small).await;
    let inject = json_ok(&ctl(&d, &["sim", "fault", "dropout", "--json"]).await);
    assert_eq!(inject["fault"], "SIM_FAULT_SENSOR_DROPOUT");
    let out = ctl(&d, &["prescan", "--watch", "--json"]).await;
    assert_error(&out, 10, "postfitctl: job job-");
    assert!(stderr(&out).contains("failed: "), "{}", stderr(&out));
    assert!(stderr(&out).contains("dropout"), "{}", stderr(&out));
    // The scanner is in fault, a frame is refused (FAILED_PRECONDITION = 9), and
    // `fault clear` brings it back once the sensor is fixed.
    let status = json_ok(&ctl(&d, &["status", "--json"]).await);
    assert_eq!(status["state"], "SCANNER_STATE_FAULT");
    assert_eq!(status["fault"]["severity"], "FAULT_SEVERITY_ERROR");
    assert_error(&ctl(&d, &["frame", "start"]).await, 9, "postfitctl: ");
    json_ok(&ctl(&d, &["sim", "fault", "none", "--json"]).await);
    let cleared = json_ok(&ctl(&d, &["fault", "clear", "--json"]).await);
    assert_eq!(cleared["state"], "SCANNER_STATE_IDLE");
    d.stop().await;
}

/// A failed prescan is kept: `prescan --watch` says where, and `fit prescan ID`
/// shows its failure, the check that failed and what it had recorded, as GetPrescan
/// has them (a dropout armed for the prescan's third line: two whole lines before).
#[tokio::test]
async fn a_failed_prescan_is_shown_with_its_failure_and_what_it_recorded() {
    let d = TestDaemon::start(small).await;
    let out = ctl(&d, &["sim", "fault", "dropout", "--at-phase", "prescan 3"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let out = ctl(&d, &["prescan", "--watch"]).await;
    assert_error(&out, 10, "postfitctl: job job-");
    let mut c = d.scanner().await;
    let want = c
        .get_prescan(pb::GetPrescanRequest { id: String::new() })
        .await
        .unwrap()
        .into_inner();
    let failure = want.failure.clone().expect("a failed prescan");
    assert!(
        stderr(&out).contains(&format!(
            "(its prescan {} is kept: postfitctl fit prescan {})",
            want.id, want.id
        )),
        "{}",
        stderr(&out)
    );
    let out = ctl(&d, &["fit", "prescan", &want.id]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert_eq!(row_text(&text, "state"), "FAILED", "{text}");
    assert_eq!(row_text(&text, "failure"), failure.message, "{text}");
    assert!(failure.message.contains("dropout"), "{}", failure.message);
    assert_eq!(
        row_text(&text, "failed check"),
        format!(
            "sensor dropout (phase prescan, device time {:.3} s)",
            failure.at_device_s
        ),
        "{text}"
    );
    assert_eq!(
        row_text(&text, "recorded"),
        format!(
            "2 of 3 lines ({} of 30000 samples); 1 averaged, 1 dropped",
            failure.samples_recorded
        ),
        "{text}"
    );
    assert_eq!(row_text(&text, "tracking RMS (µm)"), "-", "{text}");
    assert_eq!(
        row_text(&text, "residual RMS (V)"),
        "none: it failed before its fit",
        "{text}"
    );
    // --json: the message as GetPrescan answers it, failure and state by name.
    let v = json_ok(&ctl(&d, &["fit", "prescan", &want.id, "--json"]).await);
    assert_eq!(v["state"], "PRESCAN_STATE_FAILED");
    assert_eq!(v["failure"]["check"], "PRESCAN_CHECK_SENSOR_DROPOUT");
    assert_eq!(v["failure"]["linesRecorded"], 2);
    assert_eq!(v["cyclesUsed"], 1);
    d.stop().await;
}

/// Pearson correlation.
fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}

/// Decodes an RGB(A) PNG: (width, height, RGB bytes row by row).
fn decode_png(path: &Path) -> (u32, u32, Vec<[u8; 3]>) {
    let decoder = png::Decoder::new(std::fs::File::open(path).expect("the PNG exists"));
    let mut reader = decoder.read_info().expect("a PNG header");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("a PNG frame");
    let channels = match info.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        other => panic!("unexpected colour type {other:?}"),
    };
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    let pixels = buf[..info.buffer_size()]
        .chunks(channels)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    (info.width, info.height, pixels)
}

/// `frames list` follows ListFrames' pages (at most 1000 frames each): every frame,
/// newest first, each once; `--limit N` the newest N, with the token of what is left.
#[tokio::test]
async fn frames_list_follows_the_pages_up_to_the_limit() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    frame(&mut c).await;
    let dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    let total = 1205_u64;
    common::store_copies(&dir, "frame-000001", 2..=total, |_| {});
    let d = TestDaemon::start_in(&dir, small).await;

    let ids = |v: &Value| -> Vec<String> {
        v["frames"]
            .as_array()
            .expect("frames")
            .iter()
            .map(|f| f["id"].as_str().expect("id").to_owned())
            .collect()
    };
    let newest = |n: u64| -> Vec<String> {
        (1..=total)
            .rev()
            .take(n as usize)
            .map(|n| format!("frame-{n:06}"))
            .collect()
    };
    let token = |v: &Value| v["nextPageToken"].as_str().unwrap_or_default().to_owned();

    // Every frame: two pages.
    let all = json_ok(&ctl(&d, &["frames", "list", "--json"]).await);
    assert_eq!(ids(&all), newest(total));
    assert_eq!(token(&all), "", "nothing left");
    let zero = json_ok(&ctl(&d, &["frames", "list", "--limit", "0", "--json"]).await);
    assert_eq!(ids(&zero), newest(total));

    // Up to a limit within the first page, and across two pages.
    for limit in [3, 1000, 1100] {
        let arg = limit.to_string();
        let some = json_ok(&ctl(&d, &["frames", "list", "--limit", &arg, "--json"]).await);
        assert_eq!(ids(&some), newest(limit), "--limit {limit}");
        // The rest begins after the last one shown.
        let rest = next_page_ids(&d, &token(&some)).await;
        assert_eq!(
            rest.first().map(String::as_str),
            newest(limit + 1).last().map(String::as_str)
        );
    }
    // A limit past the end is every frame.
    let more = json_ok(&ctl(&d, &["frames", "list", "--limit", "5000", "--json"]).await);
    assert_eq!(ids(&more), newest(total));

    // The table: a row per frame, and says when older ones are left out.
    let out = ctl(&d, &["frames", "list", "--limit", "2"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        text.contains("frame-001205") && text.contains("frame-001204"),
        "{text}"
    );
    assert!(!text.contains("frame-001203"), "{text}");
    d.stop().await;
    drop(temp);
}

/// `frames list --drive-mode M --since T --until T` lists only the frames of that
/// mode completed in [since, until), following the pages as without a filter.
#[tokio::test]
async fn frames_list_filters_by_drive_mode_and_time() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    frame(&mut c).await;
    let dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    // Frame n completed at minute n of 2026 (frame 1 too, rewritten); every third
    // one open loop.
    let total = 1205_u64;
    let edit = |meta: &mut Value| {
        let n: u64 = meta["id"].as_str().unwrap()[6..].parse().unwrap();
        let open = n.is_multiple_of(3);
        meta["settings"]["drive_mode"] = if open { "open_loop" } else { "postfit" }.into();
        meta["created_at"] = format!("2026-01-01T{:02}:{:02}:00Z", n / 60, n % 60).into();
        if open {
            meta["fit"] = Value::Null;
        }
    };
    common::restamp_and_copy(&dir, 2..=total, edit);
    let d = TestDaemon::start_in(&dir, small).await;
    let ids = |out: &Output| -> Vec<String> {
        json_ok(out)["frames"]
            .as_array()
            .map(|frames| {
                frames
                    .iter()
                    .map(|f| f["id"].as_str().expect("id").to_owned())
                    .collect()
            })
            .unwrap_or_default()
    };
    let frames = |numbers: &mut dyn Iterator<Item = u64>| -> Vec<String> {
        numbers.map(|n| format!("frame-{n:06}")).collect()
    };
    // One mode, across two pages of a thousand.
    let open = ctl(
        &d,
        &["frames", "list", "--drive-mode", "open-loop", "--json"],
    )
    .await;
    assert_eq!(
        ids(&open),
        frames(&mut (1..=total).rev().filter(|n: &u64| n.is_multiple_of(3)))
    );
    // A window: minutes 10 to 19, as RFC 3339.
    let args = [
        "frames",
        "list",
        "--since",
        "2026-01-01T00:10:00Z",
        "--until",
        "2026-01-01T00:20:00Z",
        "--json",
    ];
    assert_eq!(ids(&ctl(&d, &args).await), frames(&mut (10..20).rev()));
    let with_mode = [&args[..6], &["--drive-mode", "open-loop", "--json"]].concat();
    assert_eq!(
        ids(&ctl(&d, &with_mode).await),
        frames(&mut [18, 15, 12].into_iter())
    );
    // A date is its start in UTC: every frame of 2026-01-01, none after.
    let day = ctl(
        &d,
        &[
            "frames",
            "list",
            "--since",
            "2026-01-01",
            "--limit",
            "3",
            "--json",
        ],
    )
    .await;
    assert_eq!(ids(&day), frames(&mut [1205, 1204, 1203].into_iter()));
    let after = ctl(&d, &["frames", "list", "--since", "2026-01-02", "--json"]).await;
    assert_eq!(ids(&after), Vec::<String>::new());
    // A date as --until is the whole day: --since D --until D is day D (every frame
    // here, frames 1 to 1205 being minutes of 1 January).
    let args = [
        "frames",
        "list",
        "--since",
        "2026-01-01",
        "--until",
        "2026-01-01",
        "--json",
    ];
    assert_eq!(ids(&ctl(&d, &args).await), frames(&mut (1..=total).rev()));
    // A window that holds no time is refused before any call, naming the flags; a
    // time that is not one likewise.
    let args = [
        "frames",
        "list",
        "--since",
        "2026-01-03",
        "--until",
        "2026-01-01",
    ];
    let empty = ctl(&d, &args).await;
    assert_eq!(empty.status.code(), Some(64), "{}", stderr(&empty));
    assert!(
        stderr(&empty).contains("--until (2026-01-02T00:00:00Z) is not after --since"),
        "{}",
        stderr(&empty)
    );
    let bad = ctl(&d, &["frames", "list", "--since", "yesterday"]).await;
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("is not a time"), "{}", stderr(&bad));
    d.stop().await;
    drop(temp);
}

/// The ids of the ListFrames page after `token`, from the daemon itself.
async fn next_page_ids(d: &TestDaemon, token: &str) -> Vec<String> {
    assert!(!token.is_empty(), "older frames remain");
    d.scanner()
        .await
        .list_frames(pb::ListFramesRequest {
            page_size: 1,
            page_token: token.into(),
            ..Default::default()
        })
        .await
        .expect("the next page")
        .into_inner()
        .frames
        .into_iter()
        .map(|f| f.id)
        .collect()
}

#[tokio::test]
async fn frames_get_png_shows_the_grating_and_gsf_files_hold_the_frame() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let id = frame(&mut c).await.id;
    let data = c
        .get_frame(pb::GetFrameRequest {
            id: id.clone(),
            include_pixels: true,
        })
        .await
        .unwrap()
        .into_inner();
    let (pixels, lines) = (data.pixels as usize, data.lines as usize);
    assert_eq!((pixels, lines), (32, 8));

    let dir = tempfile::tempdir().unwrap();
    let png_path = dir.path().join("f.png");
    let gsf_dir = dir.path().join("gsf");
    let out = ctl(
        &d,
        &[
            "frames",
            "get",
            &id,
            "--png",
            png_path.to_str().unwrap(),
            "--gsf",
            gsf_dir.to_str().unwrap(),
            "--json",
        ],
    )
    .await;
    let meta = json_ok(&out);
    assert_eq!(meta["id"], id.as_str());
    assert_eq!(meta["traceUm"], Value::Array(vec![]), "pixels go to files");

    // The designed size: 32 × 8 pixels become 16 × 64 blocks, a 512 × 512 image area
    // inside margins of 84 (left), 56 (top), 86 (bottom) and 148 (colour bar) pixels.
    let layout = frame_png::layout(pixels, lines);
    assert_eq!(
        (
            layout.scale_x,
            layout.scale_y,
            layout.image_width,
            layout.image_height
        ),
        (16, 64, 512, 512)
    );
    let (width, height, rgb) = decode_png(&png_path);
    assert_eq!((width, height), (84 + 512 + 148, 56 + 512 + 86));
    assert_eq!((width, height), (layout.width, layout.height));

    // Pixel-exact: every block is one colour. Its lightness follows the height.
    let at = |x: u32, y: u32| rgb[(y * width + x) as usize];
    let luma =
        |c: [u8; 3]| 0.2126 * f64::from(c[0]) + 0.7152 * f64::from(c[1]) + 0.0722 * f64::from(c[2]);
    let mut block_luma = Vec::with_capacity(pixels * lines);
    for row in 0..lines as u32 {
        for column in 0..pixels as u32 {
            let x0 = layout.image_left + column * layout.scale_x;
            let y0 = layout.image_top + row * layout.scale_y;
            let colour = at(x0, y0);
            for dy in 0..layout.scale_y {
                for dx in 0..layout.scale_x {
                    assert_eq!(at(x0 + dx, y0 + dy), colour, "block ({row}, {column})");
                }
            }
            block_luma.push(luma(colour));
        }
    }
    let heights = &data.trace_um;
    let r = correlation(&block_luma, heights);
    assert!(r > 0.9, "pixel lightness vs height: r = {r}");
    let column_means = |v: &[f64]| -> Vec<f64> {
        (0..pixels)
            .map(|p| (0..lines).map(|l| v[l * pixels + p]).sum::<f64>() / lines as f64)
            .collect()
    };
    let row_means = |v: &[f64]| -> Vec<f64> {
        (0..lines)
            .map(|l| v[l * pixels..(l + 1) * pixels].iter().sum::<f64>() / pixels as f64)
            .collect()
    };
    let r = correlation(&column_means(&block_luma), &column_means(heights));
    assert!(r > 0.9, "column profile: r = {r}");
    // Line 0 at the top: the row profile matches only when not flipped.
    let r = correlation(&row_means(&block_luma), &row_means(heights));
    assert!(r > 0.9, "row profile: r = {r}");
    let (argmax, _) = heights
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    let (argmin, _) = heights
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    let brightest = block_luma.iter().copied().fold(f64::MIN, f64::max);
    let darkest = block_luma.iter().copied().fold(f64::MAX, f64::min);
    assert_eq!(
        block_luma[argmax], brightest,
        "the highest pixel is the lightest"
    );
    assert_eq!(
        block_luma[argmin], darkest,
        "the lowest pixel is the darkest"
    );

    // The GSF files, read back with the project's reader, hold GetFrame's heights in
    // metres, and describe the image as the daemon's own files do.
    for (name, want) in [("trace", &data.trace_um), ("retrace", &data.retrace_um)] {
        let path = gsf_dir.join(format!("{id}-{name}.gsf"));
        let ours = postfit_gsf::read_gsf(&std::fs::read(&path).unwrap())
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!((ours.x_res, ours.y_res), (pixels, lines));
        let want_m: Vec<f32> = want.iter().map(|h| (h * 1e-6) as f32).collect();
        assert_eq!(ours.data, want_m, "{name}");
        let daemon_path = d
            .data_dir
            .join("frames")
            .join(&id)
            .join(format!("{id}-{name}.gsf"));
        let daemon = postfit_gsf::read_gsf(&std::fs::read(&daemon_path).unwrap()).unwrap();
        for key in [
            "XRes",
            "YRes",
            "XReal",
            "YReal",
            "XOffset",
            "YOffset",
            "XYUnits",
            "ZUnits",
            "Title",
            "FrameId",
            "FitOrder",
            "DriveMode",
        ] {
            assert_eq!(ours.value(key), daemon.value(key), "{name} {key}");
        }
    }
    d.stop().await;
}

/// The value of `label`'s row in a human block.
fn human_row<'a>(text: &'a str, label: &str) -> Option<&'a str> {
    text.lines()
        .find(|l| l.starts_with(label) && l[label.len()..].starts_with("  "))
        .map(|l| l[label.len()..].trim())
}

/// `settings preview` answers what PreviewScanSettings says, in the table and as
/// JSON, and applies nothing; a refused value is the daemon's INVALID_ARGUMENT.
#[tokio::test]
async fn settings_preview_shows_what_the_daemon_expects_and_applies_nothing() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    frame(&mut c).await;
    let before = stdout(&ctl(&d, &["settings", "get"]).await);
    let args = [
        "settings",
        "preview",
        "--range-um",
        "0.5",
        "--line-rate-hz",
        "40",
    ];
    let v = json_ok(&ctl(&d, &[&args[..], &["--json"]].concat()).await);
    let want = c
        .preview_scan_settings(pb::PreviewScanSettingsRequest {
            settings: Some(pb::ScanSettings {
                range_um: Some(0.5),
                line_rate_hz: Some(40.0),
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(v["settings"]["rangeUm"], 0.5);
    assert_eq!(v["prescanGainsSource"], want.prescan_gains_source);
    assert_eq!(
        v["sensorNoiseNm"],
        serde_json::json!(want.sensor_noise_nm.unwrap())
    );
    assert_eq!(v["warnings"], serde_json::json!(want.warnings));
    let text = stdout(&ctl(&d, &args).await);
    assert_eq!(human_row(&text, "range (µm)"), Some("0.5"), "{text}");
    let gains = human_row(&text, "prescan gains").unwrap_or_default();
    assert!(
        gains.ends_with(&format!("({})", want.prescan_gains_source)),
        "{text}"
    );
    let warnings: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("warning").map(str::trim))
        .collect();
    assert_eq!(warnings, want.warnings, "{text}");
    // Another line than the frame's: no drift rate carried, learnt in a lead-in
    // whose added lines the learning names.
    assert_eq!(want.rate_lead_in_lines, 2);
    let learning = human_row(&text, "learning").unwrap_or_default();
    assert!(
        learning.contains(" + 2 lead-in lines to learn the drift's rate"),
        "{text}"
    );
    assert_eq!(
        human_row(&text, "drift rate"),
        Some("none carried: learnt in the lead-in"),
        "{text}"
    );
    assert_eq!(
        stdout(&ctl(&d, &["settings", "get"]).await),
        before,
        "nothing applied"
    );
    assert_error(
        &ctl(&d, &["settings", "preview", "--pixels", "0"]).await,
        3,
        "postfitctl: invalid argument: settings.pixels",
    );
    d.stop().await;
}

#[tokio::test]
async fn a_y_offset_is_set_and_shown_and_a_flat_frame_draws_a_bar_that_says_flat() {
    // 1 µm at the default x centre, 14.1 µm, lies between the grating's squares: a
    // frame of zeros (tests/it/y_offset.rs checks it against the grating).
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.range_um = 1.0;
    })
    .await;
    assert_error(
        &ctl(&d, &["settings", "set", "--y-offset-um", "50"]).await,
        3,
        "postfitctl: invalid argument: settings.y_offset_um = 50",
    );
    let s = json_ok(&ctl(&d, &["settings", "set", "--y-offset-um", "-2.25", "--json"]).await);
    assert_eq!(s["yOffsetUm"], -2.25);
    let shown = stdout(&ctl(&d, &["settings", "get"]).await);
    assert_eq!(human_row(&shown, "y offset (µm)"), Some("-2.25"), "{shown}");
    let status = stdout(&ctl(&d, &["status"]).await);
    assert!(status.contains(", y stroke -10."), "{status}");

    let mut c = d.scanner().await;
    let id = frame(&mut c).await.id;
    let dir = tempfile::tempdir().unwrap();
    let png_path = dir.path().join("flat.png");
    let gsf_dir = dir.path().join("gsf");
    let out = ctl(
        &d,
        &[
            "frames",
            "get",
            &id,
            "--png",
            png_path.to_str().unwrap(),
            "--gsf",
            gsf_dir.to_str().unwrap(),
        ],
    )
    .await;
    assert!(out.status.success(), "{}", stderr(&out));
    let shown = stdout(&out);
    assert_eq!(human_row(&shown, "y offset (µm)"), Some("-2.25"), "{shown}");
    // The copied GSF files place the image as the daemon's: its top edge in y.
    for name in ["trace", "retrace"] {
        let gsf = postfit_gsf::read_gsf(
            &std::fs::read(gsf_dir.join(format!("{id}-{name}.gsf"))).unwrap(),
        )
        .unwrap();
        let y: f64 = gsf.value("YOffset").unwrap().parse().unwrap();
        assert!((y - -2.75e-6).abs() < 1e-18, "{name}: YOffset {y}");
        assert!(gsf.data.iter().all(|&h| h == 0.0), "{name}: a flat frame");
    }
    // The picture: the image and its whole colour bar in one colour, the map's middle.
    let layout = frame_png::layout(32, 8);
    let (width, _, rgb) = decode_png(&png_path);
    let at = |x: u32, y: u32| rgb[(y * width + x) as usize];
    let middle = frame_png::Colormap::Viridis.colour(0.5);
    let middle = [middle.0, middle.1, middle.2];
    for y in layout.image_top..layout.image_top + layout.image_height {
        assert_eq!(at(layout.image_left + 5, y), middle, "image at row {y}");
        for x in layout.bar_left..layout.bar_left + layout.bar_width {
            assert_eq!(at(x, y), middle, "colour bar at ({x}, {y})");
        }
    }
    d.stop().await;
}

#[tokio::test]
async fn exit_codes_follow_the_grpc_code_and_errors_are_one_line() {
    let d = TestDaemon::start(small).await;
    assert_error(
        &ctl(&d, &["job", "get", "nope"]).await,
        5,
        "postfitctl: not found: ",
    );
    assert_error(
        &ctl(&d, &["settings", "set", "--pixels", "0"]).await,
        3,
        "postfitctl: invalid argument: ",
    );
    // Usage errors: 64, one line, not clap's 2.
    assert_error(
        &ctl(&d, &["frames", "get"]).await,
        64,
        "postfitctl: usage: ",
    );
    assert_error(
        &ctl(&d, &["--bogus", "status"]).await,
        64,
        "postfitctl: usage: ",
    );
    assert_error(
        &ctl(&d, &["sim", "fault", "gremlins"]).await,
        64,
        "postfitctl: usage: ",
    );
    let help = ctl(&d, &["--help"]).await;
    assert_eq!(help.status.code(), Some(0));
    assert!(stdout(&help).contains("Exit status:"), "{}", stdout(&help));
    // Nothing changed: the settings are the test's.
    let s = json_ok(&ctl(&d, &["settings", "get", "--json"]).await);
    assert_eq!(s["pixels"], 32);
    d.stop().await;

    // A daemon that is not there: 14, naming the address tried.
    let free = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = free.local_addr().unwrap().to_string();
    drop(free);
    let out = ctl_at(&addr, &["status"]).await;
    assert_error(&out, 14, "postfitctl: unavailable: ");
    assert!(
        stderr(&out).contains(&format!("http://{addr}")),
        "{}",
        stderr(&out)
    );
    assert!(stderr(&out).contains("postfitd"), "{}", stderr(&out));
}

#[tokio::test]
async fn usage_errors_name_what_is_missing_or_wrong_and_exit_64() {
    // Refused before any connection: no daemon is needed (nothing listens on port 1).
    let at = "127.0.0.1:1";
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["frames", "get"],
            &["not provided: <ID>", "postfitctl frames get --help"],
        ),
        (
            &["settings", "set", "--refit-policy", "sometimes"],
            &["'sometimes'", "before-every-frame, never, if-older-than"],
        ),
        (
            &["sim", "fault", "gremlins"],
            &["none, dropout, saturation, stuck, panic"],
        ),
        (
            &["control", "renew"],
            &["control renew needs the lease id", "POSTFIT_LEASE"],
        ),
        (
            &["control", "release"],
            &["control release needs the lease id", "POSTFIT_LEASE"],
        ),
        (
            &["frames", "get", "frame-000001", "--png", "f.jpg"],
            &["only PNG", ".png"],
        ),
    ];
    for (args, wants) in cases {
        let out = ctl_at(at, args).await;
        assert_error(&out, 64, "postfitctl: usage: ");
        for want in *wants {
            assert!(
                stderr(&out).contains(want),
                "{args:?}: {want:?} in {}",
                stderr(&out)
            );
        }
    }
    // An address with a port that is not one.
    let out = ctl_at("foo:bar", &["status"]).await;
    assert_error(&out, 64, "postfitctl: usage: --addr foo:bar: port `bar`");
}

#[tokio::test]
async fn fit_get_json_then_fit_set_file_round_trips() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    assert_eq!(
        common::run_job(&mut c, false).await.state,
        pb::JobState::Done as i32
    );

    let got = ctl(&d, &["fit", "get", "--json"]).await;
    let mut fit = json_ok(&got);
    assert_eq!(fit["source"], "FIT_SOURCE_PRESCAN");
    // Edit: move the forward half by 0.25 V, as an operator would.
    let c0 = fit["forward"]["coefficients"][0].as_f64().unwrap();
    fit["forward"]["coefficients"][0] = Value::from(c0 + 0.25);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("fit.json");
    std::fs::write(&file, fit.to_string()).unwrap();
    let set = json_ok(
        &ctl(
            &d,
            &[
                "fit",
                "set",
                "--file",
                file.to_str().unwrap(),
                "--lock",
                "--json",
            ],
        )
        .await,
    );
    assert_eq!(set["source"], "FIT_SOURCE_OVERRIDE");

    let want = |half: &str| -> Vec<f64> {
        fit[half]["coefficients"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let in_force = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    assert_eq!(in_force.forward.unwrap().coefficients, want("forward"));
    assert_eq!(in_force.backward.unwrap().coefficients, want("backward"));
    assert_eq!(in_force.source, pb::FitSource::Override as i32);
    assert!(in_force.locked);

    // The plain form, too; a file of the wrong shape is refused before any call.
    std::fs::write(
        &file,
        serde_json::json!({"forward": want("backward"), "backward": want("forward")}).to_string(),
    )
    .unwrap();
    let out = ctl(&d, &["fit", "set", "--file", file.to_str().unwrap()]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let in_force = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    assert_eq!(in_force.forward.unwrap().coefficients, want("backward"));
    assert!(!in_force.locked);
    std::fs::write(&file, r#"{"forward": [1, 2, 3]}"#).unwrap();
    assert_error(
        &ctl(&d, &["fit", "set", "--file", file.to_str().unwrap()]).await,
        65,
        "postfitctl: ",
    );
    d.stop().await;
}

/// A lab CA and a server certificate it signed for 127.0.0.1 and localhost, written
/// into `dir` as `ca.pem`, `server.pem` and `server.key` (what the README's openssl
/// commands make); returns their paths.
fn lab_certificates(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};

    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    let key = KeyPair::generate().unwrap();
    let cert = CertificateParams::new(vec!["127.0.0.1".to_owned(), "localhost".to_owned()])
        .unwrap()
        .signed_by(&key, &*ca)
        .unwrap();
    let paths = (
        dir.join("ca.pem"),
        dir.join("server.pem"),
        dir.join("server.key"),
    );
    std::fs::write(&paths.0, ca.pem()).unwrap();
    std::fs::write(&paths.1, cert.pem()).unwrap();
    std::fs::write(&paths.2, key.serialize_pem()).unwrap();
    paths
}

#[tokio::test]
async fn a_tls_daemon_is_reached_with_its_ca_and_each_mismatch_says_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    let (ca_file, cert, key) = lab_certificates(dir.path());
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.server.tls_cert = cert;
        raw.server.tls_key = key;
    })
    .await;
    let ca = ca_file.to_str().unwrap();
    let addr = d.addr.to_string();

    // HOST:PORT with --ca means https.
    let v = json_ok(&ctl_at(&addr, &["--ca", ca, "status", "--json"]).await);
    assert_eq!(v["state"], "SCANNER_STATE_IDLE");
    // Not trusted without the CA: the daemon is unreachable, and --ca is the way.
    let out = ctl_at(&format!("https://{addr}"), &["status"]).await;
    assert_error(
        &out,
        14,
        &format!("postfitctl: unavailable: cannot connect to https://{addr}"),
    );
    assert!(stderr(&out).contains("UnknownIssuer"), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("give the lab CA with --ca FILE"),
        "{}",
        stderr(&out)
    );
    // Plaintext to the TLS port: told to use https:// and --ca (not a bare
    // "transport error").
    let out = ctl_at(&addr, &["status"]).await;
    assert_error(&out, 14, "postfitctl: unavailable: ");
    assert!(
        stderr(&out).contains(&format!(
            "the server speaks TLS: use https://{addr} and --ca"
        )),
        "{}",
        stderr(&out)
    );
    // The metrics port serves plain HTTP: https to it is told to use http://, and
    // plaintext gRPC to it is told it is the metrics endpoint.
    let metrics = d.metrics_addr.expect("metrics served").to_string();
    let out = ctl_at(&format!("https://{metrics}"), &["--ca", ca, "status"]).await;
    assert_error(&out, 14, "postfitctl: unavailable: ");
    assert!(
        stderr(&out).contains(&format!("plaintext, not TLS: use http://{metrics}")),
        "{}",
        stderr(&out)
    );
    let out = ctl_at(&metrics, &["status"]).await;
    assert_error(&out, 14, "postfitctl: unavailable: ");
    assert!(
        stderr(&out).contains("this looks like postfitd's metrics endpoint"),
        "{}",
        stderr(&out)
    );
    d.stop().await;
}

#[tokio::test]
async fn the_lease_fills_the_mutating_calls() {
    let d = TestDaemon::start(small).await;
    let lease = json_ok(&ctl(&d, &["control", "acquire", "--holder", "test", "--json"]).await);
    assert_eq!(lease["holder"], "test");
    let id = lease["leaseId"].as_str().unwrap().to_owned();
    // Without it: refused, naming the holder.
    let out = ctl(&d, &["settings", "set", "--lines", "16"]).await;
    assert_error(&out, 9, "postfitctl: failed precondition: ");
    assert!(stderr(&out).contains("test"), "{}", stderr(&out));
    // With it: done.
    let s = json_ok(
        &ctl(
            &d,
            &["--lease", &id, "settings", "set", "--lines", "16", "--json"],
        )
        .await,
    );
    assert_eq!(s["lines"], 16);
    assert!(ctl(&d, &["control", "release", &id]).await.status.success());
    let status = json_ok(&ctl(&d, &["status", "--json"]).await);
    assert!(status.get("controlHolder").is_none(), "{status}");
    d.stop().await;
}

/// A lease's expiry, from its JSON.
fn expires_at(lease: &Value) -> std::time::SystemTime {
    let text = lease["expiresAt"].as_str().expect("expiresAt");
    let t: prost_types::Timestamp = text.parse().unwrap_or_else(|e| panic!("{text}: {e}"));
    t.try_into().unwrap()
}

#[tokio::test]
async fn renew_keeps_the_leases_own_duration_and_renew_and_release_take_the_lease_from_env() {
    let d = TestDaemon::start(small).await;
    let addr = d.addr.to_string();
    let acquired =
        json_ok(&ctl(&d, &["control", "acquire", "--duration-s", "600", "--json"]).await);
    let id = acquired["leaseId"].as_str().unwrap().to_owned();
    // Renewed without a duration and without the id on the command line (from
    // POSTFIT_LEASE): for its own 600 s again, so it expires no earlier than before
    // (the daemon's default is 10 s).
    let env = [("POSTFIT_LEASE", id.as_str())];
    let renewed = json_ok(&ctl_env(&addr, &["control", "renew", "--json"], &env).await);
    assert_eq!(renewed["leaseId"], id.as_str());
    assert!(
        expires_at(&renewed) >= expires_at(&acquired),
        "renewing shortened the lease: {acquired} then {renewed}"
    );
    // A shorter duration asked for is granted.
    let short = json_ok(
        &ctl(
            &d,
            &[
                "--lease",
                &id,
                "control",
                "renew",
                "--duration-s",
                "30",
                "--json",
            ],
        )
        .await,
    );
    assert!(expires_at(&short) < expires_at(&renewed), "{short}");
    // Released by the id in POSTFIT_LEASE.
    let out = ctl_env(&addr, &["control", "release"], &env).await;
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(stdout(&out).trim(), format!("released {id}"));
    let status = json_ok(&ctl(&d, &["status", "--json"]).await);
    assert!(status.get("controlHolder").is_none(), "{status}");
    d.stop().await;
}

/// The value of the human output's row `label`, as a number.
fn row(text: &str, label: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(label).filter(|rest| rest.starts_with(' ')))
        .unwrap_or_else(|| panic!("no row {label:?} in {text}"))
        .trim()
        .parse()
        .unwrap_or_else(|e| panic!("{label}: {e} in {text}"))
}

#[tokio::test]
async fn frames_get_times_add_up_and_the_png_goes_where_it_can() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.pixels = 16;
    })
    .await;
    let out = ctl(&d, &["frame", "start", "--watch", "--json"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let last: Value = serde_json::from_str(stdout(&out).lines().last().unwrap()).unwrap();
    let job = &last["status"]["job"];
    let frame_id = job["frameId"].as_str().unwrap();
    let job_started = job["startedDeviceS"].as_f64().unwrap();
    let job_ended = job["endedDeviceS"].as_f64().unwrap();

    let out = ctl(&d, &["frames", "get", frame_id]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let started = row(&text, "started (device s)");
    let first_line = row(&text, "first line (device s)");
    let finished = row(&text, "finished (device s)");
    let duration = row(&text, "duration (s)");
    // Printed to 1 ms: the job's own start, and finished − started = duration.
    assert!(
        (started - job_started).abs() < 1.5e-3,
        "{started} vs job {job_started}"
    );
    assert!((finished - started - duration).abs() < 2e-3, "{text}");
    assert!(started < first_line && first_line < finished, "{text}");
    assert!(
        finished <= job_ended + 1e-3,
        "{finished} after the job ended at {job_ended}"
    );

    // A picture that cannot be written there: one line, exit 74, nothing left behind.
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-dir").join("f.png");
    let out = ctl(
        &d,
        &[
            "frames",
            "get",
            frame_id,
            "--png",
            missing.to_str().unwrap(),
        ],
    )
    .await;
    assert_error(&out, 74, &format!("postfitctl: {}: ", missing.display()));
    assert!(
        stderr(&out).contains("No such file or directory"),
        "{}",
        stderr(&out)
    );
    let out = ctl(
        &d,
        &[
            "frames",
            "get",
            frame_id,
            "--png",
            dir.path().to_str().unwrap(),
        ],
    )
    .await;
    assert_error(&out, 64, "postfitctl: usage: --png ");
    let png = dir.path().join("F.PNG");
    let out = ctl(
        &d,
        &["frames", "get", frame_id, "--png", png.to_str().unwrap()],
    )
    .await;
    assert!(out.status.success(), "{}", stderr(&out));
    let (width, _, _) = decode_png(&png);
    assert_eq!(width, frame_png::layout(16, 8).width);
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        left,
        vec![std::ffi::OsString::from("F.PNG")],
        "no temporary file left"
    );
    d.stop().await;
}

#[tokio::test]
async fn an_armed_fault_is_printed_as_armed_and_strikes_at_its_phase() {
    let d = TestDaemon::start(small).await;
    let out = ctl(&d, &["sim", "fault", "saturation", "--at-phase", "prescan"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        text.lines().any(|l| l.starts_with("armed")
            && l.contains("SENSOR_SATURATION")
            && l.ends_with("when a job next enters prescan")),
        "{text}"
    );
    assert!(
        text.lines()
            .any(|l| l.starts_with("fault now") && l.ends_with("NONE")),
        "{text}"
    );
    // It strikes in the prescan: the job fails with the saturation.
    let out = ctl(&d, &["prescan", "--watch"]).await;
    assert_error(&out, 10, "postfitctl: job job-");
    assert!(stderr(&out).contains("saturat"), "{}", stderr(&out));
    d.stop().await;
}

#[tokio::test]
async fn a_frame_refused_for_a_locked_fit_says_the_lock_is_the_cause() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    assert_eq!(
        common::run_job(&mut c, false).await.state,
        pb::JobState::Done as i32
    );
    let fit = json_ok(&ctl(&d, &["fit", "get", "--json"]).await);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("fit.json");
    std::fs::write(&file, fit.to_string()).unwrap();
    json_ok(
        &ctl(
            &d,
            &[
                "fit",
                "set",
                "--file",
                file.to_str().unwrap(),
                "--lock",
                "--json",
            ],
        )
        .await,
    );
    // Another line rate: the locked fit is not for it, and the policy (before every
    // frame) is not what stops the frame.
    let s = json_ok(&ctl(&d, &["settings", "set", "--line-rate-hz", "8", "--json"]).await);
    assert_eq!(s["refitPolicy"], "REFIT_POLICY_BEFORE_EVERY_FRAME");
    let out = ctl(&d, &["frame", "start"]).await;
    assert_error(
        &out,
        9,
        "postfitctl: failed precondition: the fit in force is locked",
    );
    let err = stderr(&out);
    assert!(err.contains("postfitctl prescan"), "{err}");
    assert!(!err.contains("set the refit policy"), "{err}");
    // As it says: a prescan replaces the locked fit, and frames go again.
    let out = ctl(&d, &["prescan", "--watch"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let out = ctl(&d, &["frame", "start", "--watch"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    d.stop().await;
}

#[tokio::test]
async fn the_token_is_sent_as_a_bearer_authorization_header() {
    // A server that only looks at the header: it answers PERMISSION_DENIED when the
    // token arrived as `Bearer s3cret`, UNAUTHENTICATED otherwise.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let check = |request: tonic::Request<()>| -> Result<tonic::Request<()>, tonic::Status> {
        match request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
        {
            Some("Bearer s3cret") => Err(tonic::Status::permission_denied("token received")),
            Some(other) => Err(tonic::Status::unauthenticated(format!("got {other}"))),
            None => Err(tonic::Status::unauthenticated("no token")),
        }
    };
    let (_, health) = tonic_health::server::health_reporter();
    let shutdown = tokio_util::sync::CancellationToken::new();
    let server = tokio::spawn(
        tonic::transport::Server::builder()
            .layer(tonic::service::InterceptorLayer::new(check))
            .add_service(health)
            .serve_with_incoming_shutdown(
                tokio_stream::wrappers::TcpListenerStream::new(listener),
                shutdown.clone().cancelled_owned(),
            ),
    );
    let out = ctl_at(&addr, &["--token", "s3cret", "status"]).await;
    assert_error(&out, 7, "postfitctl: permission denied: token received");
    let out = ctl_at(&addr, &["status"]).await;
    assert_error(&out, 16, "postfitctl: unauthenticated: no token");
    shutdown.cancel();
    server.await.unwrap().unwrap();
}

/// The text after `label` on its row of the human output.
fn row_text<'a>(text: &'a str, label: &str) -> &'a str {
    text.lines()
        .find_map(|l| l.strip_prefix(label).filter(|rest| rest.starts_with(' ')))
        .unwrap_or_else(|| panic!("no row {label:?} in {text}"))
        .trim()
}

#[tokio::test]
async fn the_refinement_the_prescans_noise_and_the_drift_tracking_are_shown() {
    // The defaults refine (refine_iterations 8) and track drift (monitor_sensor and
    // track_drift on).
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let f = frame(&mut c).await;
    let fit = f.fit.clone().expect("a postfit frame has its fit");
    let r = fit.refinement.clone().expect("the frame's fit was refined");
    assert!(r.iterations >= 1, "{r:?}");
    assert_eq!(r.iterations as usize, r.errors_nm.len());
    assert_eq!(fit.refinements, r.iterations);
    let errors: Vec<String> = r.errors_nm.iter().map(|e| format!("{e:.1}")).collect();

    // frames get: the refinement line, as GetFrame has it, and the drift tracking.
    let out = ctl(&d, &["frames", "get", &f.id]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let line = row_text(&text, "refinement");
    let n = r.iterations;
    assert!(
        line.starts_with(&format!(
            "{n} iteration{}, errors {} nm, kept #",
            if n == 1 { "" } else { "s" },
            errors.join(" → ")
        )),
        "{line}"
    );
    let floor = format!("{:.1} nm)", r.noise_floor_nm);
    assert!(
        line.contains(&format!("(noise floor {floor}"))
            || line.contains(&format!("at the noise floor ({floor}")),
        "{line}"
    );
    assert!(line.ends_with("carried: no"), "the first frame: {line}");
    let tracking = f.drift_tracking.expect("drift tracked by default");
    assert!(
        row_text(&text, "drift tracking")
            .starts_with(&format!("{} lines; forward offset ", tracking.lines)),
        "{text}"
    );
    // --json carries them, by their proto3 JSON names.
    let v = json_ok(&ctl(&d, &["frames", "get", &f.id, "--json"]).await);
    let errors_json: Vec<f64> = v["fit"]["refinement"]["errorsNm"]
        .as_array()
        .expect("errorsNm")
        .iter()
        .map(|e| e.as_f64().unwrap())
        .collect();
    assert_eq!(errors_json.len(), r.errors_nm.len());
    for (a, b) in errors_json.iter().zip(&r.errors_nm) {
        assert!((a - b).abs() <= 1e-12 * b.abs(), "{a} vs {b}");
    }
    assert_eq!(v["fit"]["refinement"]["iterations"], n);
    assert!(
        v["fit"]["refinement"]["stop"]
            .as_str()
            .unwrap()
            .starts_with("REFINEMENT_STOP_")
    );
    assert_eq!(v["driftTracking"]["lines"], tracking.lines);

    // fit get: the same refinement, and the correction's summary.
    let out = ctl(&d, &["fit", "get"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        row_text(&text, "refinement").contains(&errors.join(" → ")),
        "{text}"
    );
    let in_force = c.get_fit(pb::GetFitRequest {}).await.unwrap().into_inner();
    let correction = row_text(&text, "correction");
    if in_force.correction_knots > 0 {
        assert_eq!(
            correction,
            format!(
                "{} knots/half, {:.3} mV RMS",
                in_force.correction_knots,
                in_force.correction_rms_v * 1e3
            )
        );
    } else {
        assert!(correction.starts_with("none"), "{correction}");
    }

    // fit prescan: the sensor's noise, the averaged tracking error, the gains, the
    // refinement, as GetPrescan has them.
    let p = c
        .get_prescan(pb::GetPrescanRequest { id: String::new() })
        .await
        .unwrap()
        .into_inner();
    assert!(
        p.sensor_noise_nm > 0.0 && p.tracking_averaged_nm > 0.0,
        "{p:?}"
    );
    assert_eq!(
        p.refinement, fit.refinement,
        "the prescan's refinement is its fit's"
    );
    let out = ctl(&d, &["fit", "prescan"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        (row(&text, "sensor noise (nm)") - p.sensor_noise_nm).abs() <= 0.005 + 1e-9,
        "{text}"
    );
    assert!(
        (row(&text, "scanner tracking (nm)") - p.tracking_averaged_nm).abs() <= 0.005 + 1e-9,
        "{text}"
    );
    assert!(row_text(&text, "PID gains").starts_with("kp "), "{text}");
    assert!(
        row_text(&text, "refinement").contains(&errors.join(" → ")),
        "{text}"
    );
    assert!(
        text.contains("residual RMS (V)      order  forward  backward"),
        "{text}"
    );
    let v = json_ok(&ctl(&d, &["fit", "prescan", "--json"]).await);
    assert_eq!(v["sensorNoiseNm"], p.sensor_noise_nm);
    assert_eq!(v["gains"]["kpVPerUm"], p.gains.unwrap().kp_v_per_um);
    assert_eq!(v["refinement"]["iterations"], n);

    // prescan --watch ends with how the prescan went.
    let out = ctl(&d, &["prescan", "--watch"]).await;
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(
        row_text(&text, "sensor noise (nm)").parse::<f64>().is_ok(),
        "{text}"
    );
    assert!(
        row_text(&text, "refinement").contains(" iteration"),
        "{text}"
    );
    d.stop().await;
}
