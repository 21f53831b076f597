//! ListFrames pages (AIP-158): newest first, a page at a time, each page continuing
//! where the last ended however many frames are saved meanwhile; a default and a
//! maximum page size; a negative size or a token the daemon did not make refused; the
//! listed frames without their per-line arrays (GetFrame keeps them), so that a full
//! page fits gRPC's default 4 MiB; the deprecated `limit` still a page size.

use crate::common;

use common::{TestDaemon, frame, small};
use postfit::api::pages::{DEFAULT_PAGE_SIZE, MAX_PAGE_SIZE};
use postfit::api::pb;
use postfit::api::pb::scanner_service_client::ScannerServiceClient;
use tonic::Code;
use tonic::transport::Channel;

type Client = ScannerServiceClient<Channel>;

/// One page: its frames' ids and the next page's token.
async fn page(c: &mut Client, page_size: i32, page_token: &str) -> (Vec<String>, String) {
    let r = c
        .list_frames(pb::ListFramesRequest {
            page_size,
            page_token: page_token.into(),
            ..Default::default()
        })
        .await
        .expect("list frames")
        .into_inner();
    (ids(&r.frames), r.next_page_token)
}

fn ids(frames: &[pb::Frame]) -> Vec<String> {
    frames.iter().map(|f| f.id.clone()).collect()
}

fn frame_ids(numbers: impl IntoIterator<Item = u64>) -> Vec<String> {
    numbers
        .into_iter()
        .map(|n| format!("frame-{n:06}"))
        .collect()
}

#[tokio::test]
async fn pages_go_on_where_the_last_ended_while_frames_are_saved_between_them() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    for _ in 0..5 {
        frame(&mut c).await;
    }
    let (first, token) = page(&mut c, 2, "").await;
    assert_eq!(first, frame_ids([5, 4]));
    assert!(!token.is_empty(), "older frames remain");

    // A frame saved between two pages heads the list, and moves no page after it.
    assert_eq!(frame(&mut c).await.id, "frame-000006");
    let (second, token) = page(&mut c, 2, &token).await;
    assert_eq!(second, frame_ids([3, 2]));
    assert!(!token.is_empty());

    // Another one, and a page size changed between pages (AIP-158 allows it).
    assert_eq!(frame(&mut c).await.id, "frame-000007");
    let (last, token) = page(&mut c, 10, &token).await;
    assert_eq!(last, frame_ids([1]));
    assert!(token.is_empty(), "the last page has no next page");

    // Every frame once, newest first, none skipped.
    let all: Vec<String> = [first, second, last].concat();
    assert_eq!(all, frame_ids((1..=5).rev()));
    // From the first page again, the new ones lead; a page ending on the oldest
    // frame is the last.
    let (fresh, token) = page(&mut c, 7, "").await;
    assert_eq!(fresh, frame_ids((1..=7).rev()));
    assert!(token.is_empty(), "{token}");
    let (newest, token) = page(&mut c, 6, "").await;
    assert_eq!(newest, frame_ids((2..=7).rev()));
    let (oldest, end) = page(&mut c, 6, &token).await;
    assert_eq!((oldest, end.as_str()), (frame_ids([1]), ""));
    d.stop().await;
}

#[tokio::test]
async fn the_list_leaves_out_the_per_line_arrays_that_get_frame_carries() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let made = frame(&mut c).await;
    assert_eq!(
        made.monitor_error_pct.len(),
        8,
        "monitored: one figure a line"
    );

    let listed = c
        .list_frames(pb::ListFramesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.next_page_token, "");
    let [one] = listed.frames.as_slice() else {
        panic!("one frame listed: {:?}", ids(&listed.frames));
    };
    assert!(one.monitor_error_pct.is_empty());
    assert!(one.trace_um.is_empty() && one.retrace_um.is_empty());

    let got = c
        .get_frame(pb::GetFrameRequest {
            id: made.id.clone(),
            include_pixels: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.monitor_error_pct, made.monitor_error_pct);
    assert_eq!((got.trace_um.len(), got.retrace_um.len()), (32 * 8, 32 * 8));
    // Everything else is GetFrame's.
    let per_line_cleared = pb::Frame {
        monitor_error_pct: Vec::new(),
        trace_um: Vec::new(),
        retrace_um: Vec::new(),
        ..got
    };
    assert_eq!(*one, per_line_cleared);
    d.stop().await;
}

#[tokio::test]
async fn the_default_page_is_50_a_larger_size_is_1000_and_a_full_page_fits_4_mib() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    frame(&mut c).await;
    let dir = d.data_dir.clone();
    let (_, temp) = d.stop_keep().await;
    // 1100 frames of 4096 lines: with their monitor figures a page of 1000 would be
    // some 40 MB; the default page of 50 alone over 1 MB.
    let total = 1100_u64;
    common::store_copies(&dir, "frame-000001", 2..=total, |meta| {
        meta["lines"] = 4096.into();
        meta["monitor_error_pct"] = vec![0.5; 4096].into();
    });

    let d = TestDaemon::start_in(&dir, small).await;
    // The test's client keeps tonic's default: at most 4 MiB a message, as grpcurl.
    let mut c = d.scanner().await;
    let (default, token) = page(&mut c, 0, "").await;
    assert_eq!(DEFAULT_PAGE_SIZE, 50);
    assert_eq!(default, frame_ids((total - 49..=total).rev()));
    assert!(!token.is_empty());

    assert_eq!(MAX_PAGE_SIZE, 1000);
    let (full, token) = page(&mut c, 5000, "").await;
    assert_eq!(full, frame_ids((total - 999..=total).rev()));
    let (rest, end) = page(&mut c, i32::MAX, &token).await;
    assert_eq!(rest, frame_ids((1..=total - 1000).rev()));
    assert_eq!(end, "");
    d.stop().await;
    drop(temp);
}

#[tokio::test]
async fn a_negative_page_size_or_a_token_it_did_not_make_is_invalid_argument() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    frame(&mut c).await;
    frame(&mut c).await;
    let (_, token) = page(&mut c, 1, "").await;
    assert!(!token.is_empty());

    let long = "7".repeat(20_000);
    let cases: Vec<(&str, i32, String, &str)> = vec![
        ("negative size", -1, String::new(), "page_size"),
        ("most negative size", i32::MIN, token.clone(), "page_size"),
        ("garbage", 0, "garbage".into(), "page_token"),
        ("a frame id", 0, "frame-000002".into(), "page_token"),
        (
            "cut short",
            0,
            token[..token.len() - 2].into(),
            "page_token",
        ),
        (
            "changed",
            0,
            format!("{}{}", &token[..token.len() - 1], "x"),
            "page_token",
        ),
        (
            "control characters",
            0,
            "\u{202e}tok\nen\u{0}".into(),
            "page_token",
        ),
        ("long", 0, long.clone(), "page_token"),
    ];
    for (case, page_size, page_token, field) in cases {
        let e = c
            .list_frames(pb::ListFramesRequest {
                page_size,
                page_token: page_token.clone(),
                ..Default::default()
            })
            .await
            .expect_err(case);
        assert_eq!(e.code(), Code::InvalidArgument, "{case}: {e:?}");
        let m = e.message();
        assert!(m.starts_with(field), "{case}: {m}");
        assert!(
            !m.contains('\n') && !m.contains('\u{202e}') && !m.contains('\0'),
            "{case}: {m:?}"
        );
        assert!(m.len() < 400, "{case}: {} bytes", m.len());
    }
    // The daemon's own token still works after all that.
    assert_eq!(
        page(&mut c, 1, &token).await,
        (frame_ids([1]), String::new())
    );
    d.stop().await;
}

#[tokio::test]
#[allow(deprecated)] // `limit` is deprecated; old clients still send it.
async fn the_deprecated_limit_is_the_page_size_when_page_size_is_not_given() {
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    for _ in 0..3 {
        frame(&mut c).await;
    }
    let mut list = async |limit: u32, page_size: i32, page_token: &str| {
        let r = c
            .list_frames(pb::ListFramesRequest {
                limit,
                page_size,
                page_token: page_token.into(),
                ..Default::default()
            })
            .await
            .expect("list frames")
            .into_inner();
        (ids(&r.frames), r.next_page_token)
    };
    // The newest `limit`, as before, now with a token for the rest.
    let (newest, token) = list(2, 0, "").await;
    assert_eq!(newest, frame_ids([3, 2]));
    let (rest, end) = list(2, 0, &token).await;
    assert_eq!((rest, end.as_str()), (frame_ids([1]), ""));
    // limit 0 is the default page (all three here).
    assert_eq!(list(0, 0, "").await, (frame_ids([3, 2, 1]), String::new()));
    // Both given: page_size is used, limit ignored.
    assert_eq!(list(1, 3, "").await.0, frame_ids([3, 2, 1]));
    assert_eq!(list(3, 1, "").await.0, frame_ids([3]));
    d.stop().await;
}

/// A preview is the frame's trace averaged over blocks, scaled to 8 bits: checked
/// against GetFrame's own pixels, averaged here over the same blocks (pixel `p` of
/// line `l` into block `⌊p·w/pixels⌋, ⌊l·h/lines⌋`).
#[tokio::test]
async fn a_preview_is_the_trace_block_averaged_to_8_bits_and_bounded_in_size() {
    let d = TestDaemon::start(|raw| {
        small(raw);
        raw.scan.pixels = 50;
        raw.scan.lines = 12;
    })
    .await;
    let mut c = d.scanner().await;
    let id = frame(&mut c).await.id;
    let f = c
        .get_frame(pb::GetFrameRequest {
            id,
            include_pixels: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!((f.pixels, f.lines), (50, 12));
    let preview = |max_side| pb::GetFramePreviewRequest {
        id: f.id.clone(),
        max_side,
    };
    let p = c.get_frame_preview(preview(8)).await.unwrap().into_inner();
    assert_eq!((p.pixels, p.lines), (8, 8));
    assert_eq!(p.trace.len(), 64);
    let (w, h) = (8usize, 8usize);
    let (px, ln) = (f.pixels as usize, f.lines as usize);
    let mut want = vec![(0.0, 0.0); w * h];
    for l in 0..ln {
        for x in 0..px {
            let cell = &mut want[(l * h / ln) * w + x * w / px];
            cell.0 += f.trace_um[l * px + x];
            cell.1 += 1.0;
        }
    }
    let means: Vec<f64> = want.iter().map(|(s, n)| s / n).collect();
    let lo = means.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = means.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!((p.min_um - lo).abs() < 1e-9 && (p.max_um - hi).abs() < 1e-9);
    assert!(hi > lo, "the test frame has contrast");
    for (k, (&v, m)) in p.trace.iter().zip(&means).enumerate() {
        let back = p.min_um + f64::from(v) / 255.0 * (p.max_um - p.min_um);
        assert!(
            (back - m).abs() <= 0.5 / 255.0 * (hi - lo) + 1e-12,
            "block {k}: {back} µm from the preview, {m} µm averaged here"
        );
    }
    // The default side (128) keeps a frame smaller than it as it is.
    let whole = c.get_frame_preview(preview(0)).await.unwrap().into_inner();
    assert_eq!((whole.pixels, whole.lines), (50, 12));
    // Out of bounds: refused, as an unknown frame is.
    let too_big = c.get_frame_preview(preview(513)).await.unwrap_err();
    assert_eq!(too_big.code(), Code::InvalidArgument);
    assert!(too_big.message().contains("512"), "{}", too_big.message());
    let none = c
        .get_frame_preview(pb::GetFramePreviewRequest {
            id: "frame-999999".into(),
            max_side: 0,
        })
        .await
        .unwrap_err();
    assert_eq!(none.code(), Code::NotFound);
    d.stop().await;
}

/// Every page of a filtered listing, walked one frame a page by its tokens.
async fn walk(c: &mut Client, filter: pb::ListFramesRequest) -> Vec<pb::Frame> {
    let mut frames = Vec::new();
    let mut token = String::new();
    for _ in 0..20 {
        let r = c
            .list_frames(pb::ListFramesRequest {
                page_size: 1,
                page_token: token.clone(),
                ..filter.clone()
            })
            .await
            .expect("list frames")
            .into_inner();
        frames.extend(r.frames);
        if r.next_page_token.is_empty() {
            return frames;
        }
        token = r.next_page_token;
    }
    panic!("a listing of five frames did not end in twenty pages");
}

#[tokio::test]
async fn a_filter_by_drive_mode_and_time_lists_only_its_frames_page_by_page() {
    use common::run_frame_in;
    use pb::DriveMode::{ClosedLoop, OpenLoop, Postfit};
    let d = TestDaemon::start(small).await;
    let mut c = d.scanner().await;
    let modes = [OpenLoop, ClosedLoop, OpenLoop, Postfit, OpenLoop];
    for mode in modes {
        let job = run_frame_in(&mut c, mode).await;
        assert_eq!(job.state, pb::JobState::Done as i32, "{}", job.error);
    }
    let all = walk(&mut c, pb::ListFramesRequest::default()).await;
    assert_eq!(ids(&all), frame_ids([5, 4, 3, 2, 1]));
    let when = |f: &pb::Frame| f.created_at.expect("created_at");

    // One mode: only its frames, page by page.
    let open = walk(
        &mut c,
        pb::ListFramesRequest {
            drive_mode: OpenLoop as i32,
            ..Default::default()
        },
    )
    .await;
    assert_eq!(ids(&open), frame_ids([5, 3, 1]));
    let closed = walk(
        &mut c,
        pb::ListFramesRequest {
            drive_mode: ClosedLoop as i32,
            ..Default::default()
        },
    )
    .await;
    assert_eq!(ids(&closed), frame_ids([2]));

    // A time window, half open: [created_at of frame 2, created_at of frame 5).
    let window = pb::ListFramesRequest {
        created_after: Some(when(&all[3])),
        created_before: Some(when(&all[0])),
        ..Default::default()
    };
    let expected: Vec<String> = all
        .iter()
        .filter(|f| {
            let t = std::time::SystemTime::try_from(when(f)).unwrap();
            t >= std::time::SystemTime::try_from(when(&all[3])).unwrap()
                && t < std::time::SystemTime::try_from(when(&all[0])).unwrap()
        })
        .map(|f| f.id.clone())
        .collect();
    assert_eq!(
        expected,
        frame_ids([4, 3, 2]),
        "frames complete one after another"
    );
    assert_eq!(ids(&walk(&mut c, window.clone()).await), expected);
    // Both at once.
    let both = walk(
        &mut c,
        pb::ListFramesRequest {
            drive_mode: OpenLoop as i32,
            ..window
        },
    )
    .await;
    assert_eq!(ids(&both), frame_ids([3]));

    // Refused: a mode that is not one, and a window that holds no time.
    for (bad, field) in [
        (
            pb::ListFramesRequest {
                drive_mode: 9,
                ..Default::default()
            },
            "drive_mode",
        ),
        (
            pb::ListFramesRequest {
                created_after: Some(when(&all[0])),
                created_before: Some(when(&all[0])),
                ..Default::default()
            },
            "created_before",
        ),
        (
            pb::ListFramesRequest {
                created_after: Some(prost_types::Timestamp {
                    seconds: 1,
                    nanos: -5,
                }),
                ..Default::default()
            },
            "created_after",
        ),
    ] {
        let e = c.list_frames(bad).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {}", e.message());
        assert!(e.message().starts_with(field), "{}", e.message());
    }
    d.stop().await;
}
