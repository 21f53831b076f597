//! The frame store on disk (its layout and crash safety: `src/acquisition/store.rs`),
//! checked from outside the crate.
//!
//! GSF files are checked with an oracle written here from the format's definition
//! (magic line, `Key = Value` lines, 1..=4 NULs to a multiple of 4, little-endian
//! `f32` row by row), sharing no code with `postfit_gsf`.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::common;

use common::gsf::oracle_read;
use postfit::acquisition::{FrameFiles, FrameStore, GsfImage, StoreError};
use serde_json::{Value, json};

const X_RES: usize = 5;
const Y_RES: usize = 3;
const X_REAL_M: f64 = 2.0e-5;
const Y_REAL_M: f64 = 1.2e-5;

/// A pixel pattern that tells rows from columns and channels apart, metres.
fn pattern(sign: f64, seed: usize) -> Vec<f64> {
    (0..Y_RES)
        .flat_map(|row| {
            (0..X_RES).map(move |col| sign * (1.0 + (100 * row + col + seed) as f64 * 1.7) * 1e-9)
        })
        .collect()
}

fn image<'a>(data: &'a [f64], title: &'a str, extra: &'a [(String, String)]) -> GsfImage<'a> {
    GsfImage {
        x_res: X_RES,
        y_res: Y_RES,
        x_real_m: X_REAL_M,
        y_real_m: Y_REAL_M,
        x_offset_m: 0.0,
        y_offset_m: 0.0,
        z_units: "m",
        title,
        extra,
        data_m: data,
    }
}

/// Saves a frame with trace/retrace channels and a `truth` extra; returns its paths.
fn save_frame(store: &FrameStore, id: &str, seed: usize) -> Vec<PathBuf> {
    let trace = pattern(1.0, seed);
    let retrace = pattern(-1.0, seed);
    let extra = vec![("Frame".to_owned(), id.to_owned())];
    let channels = [
        image(&trace, "Topography (trace)", &extra),
        image(&retrace, "Topography (retrace)", &extra),
    ];
    let meta = json!({ "id": id, "seed": seed, "line_rate_hz": 10.0 });
    let truth = json!({ "rms_error_nm": 0.5 });
    store
        .save(&FrameFiles {
            id,
            meta: &meta,
            channels: &channels,
            channel_names: &["trace", "retrace"],
            extra_json: &[("truth", &truth)],
        })
        .expect("frame saved")
}

fn listed_ids(store: &FrameStore) -> Vec<String> {
    store
        .list()
        .expect("listing")
        .iter()
        .map(|m| m["id"].as_str().expect("id in meta").to_owned())
        .collect()
}

fn names_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .expect("readable dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// Runs `f` with a `tracing` subscriber that captures WARN output as text.
fn capture_warnings<T>(f: impl FnOnce() -> T) -> (T, String) {
    #[derive(Clone)]
    struct Buffer(Arc<Mutex<Vec<u8>>>);
    impl std::io::Write for Buffer {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.lock().expect("buffer lock").extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let buffer = Buffer(Arc::default());
    let writer = buffer.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::WARN)
        .with_ansi(false)
        .with_writer(move || writer.clone())
        .finish();
    let out = tracing::subscriber::with_default(subscriber, f);
    let text = String::from_utf8(buffer.0.lock().expect("buffer lock").clone()).expect("UTF-8");
    (out, text)
}

#[test]
fn saved_channels_read_back_exactly_with_an_independent_reader() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    let id = store.next_id();
    assert_eq!(id, "frame-000001");
    let paths = save_frame(&store, &id, 7);

    let frame_dir = store.frames_dir().join(&id);
    let names: Vec<_> = paths
        .iter()
        .map(|p| {
            p.strip_prefix(&frame_dir)
                .expect("inside the frame dir")
                .to_owned()
        })
        .collect();
    assert_eq!(
        names,
        [
            "frame-000001.json",
            "frame-000001-trace.gsf",
            "frame-000001-retrace.gsf",
            "frame-000001-truth.json"
        ]
        .map(PathBuf::from)
    );
    assert_eq!(
        names_in(store.frames_dir()),
        ["frame-000001"],
        "no temporary left"
    );

    for (path, sign, title) in [
        (&paths[1], 1.0, "Topography (trace)"),
        (&paths[2], -1.0, "Topography (retrace)"),
    ] {
        let gsf = oracle_read(&std::fs::read(path).expect("GSF file"));
        assert_eq!(gsf.value("XRes"), "5");
        assert_eq!(gsf.value("YRes"), "3");
        assert_eq!(gsf.float("XReal"), X_REAL_M);
        assert_eq!(gsf.float("YReal"), Y_REAL_M);
        assert_eq!(gsf.value("XYUnits"), "m");
        assert_eq!(gsf.value("ZUnits"), "m");
        assert_eq!(gsf.value("Title"), title);
        assert_eq!(gsf.value("Frame"), id);
        assert_eq!((gsf.header_len + gsf.padding) % 4, 0);
        let want: Vec<u32> = pattern(sign, 7)
            .iter()
            .map(|&v| (v as f32).to_bits())
            .collect();
        let got: Vec<u32> = gsf.data.iter().map(|v| v.to_bits()).collect();
        assert_eq!(got, want, "exact f32 pixels, row by row");
    }

    // The store's own readers agree.
    let trace = store
        .read_channel(&id, "trace")
        .expect("readable")
        .expect("present");
    let want: Vec<f64> = pattern(1.0, 7)
        .iter()
        .map(|&v| f64::from(v as f32))
        .collect();
    assert_eq!(trace, want);
    assert_eq!(
        store.get(&id).expect("readable"),
        Some(json!({ "id": id, "seed": 7, "line_rate_hz": 10.0 }))
    );
    assert_eq!(
        store.read_extra(&id, "truth").expect("readable"),
        Some(json!({ "rms_error_nm": 0.5 }))
    );
    assert_eq!(store.read_channel(&id, "height").expect("no error"), None);
    assert_eq!(store.read_extra(&id, "nothing").expect("no error"), None);
    assert_eq!(store.get("frame-000002").expect("no error"), None);
    assert_eq!(store.get("../frame-000001").expect("no error"), None);
    assert_eq!(
        store
            .read_channel("frame-000001/..", "trace")
            .expect("no error"),
        None
    );
}

#[test]
fn header_padding_is_one_to_four_nuls_for_every_title_length() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    let data = pattern(1.0, 0);
    let mut paddings = std::collections::BTreeSet::new();
    for n in 1..=8 {
        let title = "x".repeat(n);
        let channels = [image(&data, &title, &[])];
        let id = store.next_id();
        let paths = store
            .save(&FrameFiles {
                id: &id,
                meta: &json!({ "id": id }),
                channels: &channels,
                channel_names: &["trace"],
                extra_json: &[],
            })
            .expect("saved");
        let gsf = oracle_read(&std::fs::read(&paths[1]).expect("GSF file"));
        assert_eq!(gsf.value("Title"), title);
        paddings.insert(gsf.padding);
    }
    assert_eq!(paddings.into_iter().collect::<Vec<_>>(), [1, 2, 3, 4]);
}

#[test]
fn ids_strictly_increase_across_threads_and_survive_reopening() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    let first = store.next_id();
    let second = store.next_id();
    assert_eq!(
        (first.as_str(), second.as_str()),
        ("frame-000001", "frame-000002")
    );
    save_frame(&store, &first, 1);
    save_frame(&store, &second, 2);

    let mut ids: Vec<String> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..8)
            .map(|_| s.spawn(|| (0..100).map(|_| store.next_id()).collect::<Vec<_>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| {
                let ids = h.join().expect("thread");
                assert!(
                    ids.windows(2).all(|w| w[0] < w[1]),
                    "increasing within a thread"
                );
                ids
            })
            .collect()
    });
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), 800, "no id handed out twice");
    assert_eq!(ids[0], "frame-000003");

    drop(store);
    let reopened = FrameStore::open(dir.path()).expect("reopen");
    assert_eq!(
        reopened.next_id(),
        "frame-000003",
        "continues after the frames on disk"
    );

    // An id chosen by the caller moves the counter past it.
    save_frame(&reopened, "frame-000040", 3);
    assert_eq!(reopened.next_id(), "frame-000041");
    drop(reopened);
    assert_eq!(
        FrameStore::open(dir.path()).expect("reopen").next_id(),
        "frame-000041"
    );
}

#[test]
fn list_is_newest_first() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    assert!(store.list().expect("listing").is_empty());
    for seed in 0..3 {
        save_frame(&store, &store.next_id(), seed);
    }
    save_frame(&store, "frame-000010", 9);
    assert_eq!(
        listed_ids(&store),
        [
            "frame-000010",
            "frame-000003",
            "frame-000002",
            "frame-000001"
        ]
    );
}

#[test]
fn leftover_of_a_crash_is_removed_on_open_and_never_listed() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    save_frame(&store, &store.next_id(), 1);
    drop(store);

    // A crash mid-write: a temporary frame directory with a half-written file.
    let tmp = dir.path().join("frames").join(".tmp-frame-000009");
    std::fs::create_dir(&tmp).expect("tmp dir");
    std::fs::write(tmp.join("frame-000009.json"), b"{\"id\": \"frame-0").expect("half file");
    std::fs::write(tmp.join("frame-000009-trace.gsf"), b"Gwyddion Simple").expect("half file");

    let (store, warnings) = capture_warnings(|| FrameStore::open(dir.path()).expect("reopen"));
    assert!(!tmp.exists(), "leftover removed");
    assert!(warnings.contains("WARN"), "{warnings}");
    assert!(
        warnings.contains(".tmp-frame-000009"),
        "names what it removed: {warnings}"
    );
    assert_eq!(listed_ids(&store), ["frame-000001"]);
    assert_eq!(store.get("frame-000009").expect("no error"), None);
    assert_eq!(
        store.next_id(),
        "frame-000002",
        "an incomplete frame takes no number"
    );

    // A clean open says nothing.
    drop(store);
    let (_, quiet) = capture_warnings(|| FrameStore::open(dir.path()).expect("reopen"));
    assert_eq!(quiet, "");
}

#[test]
fn a_frame_with_corrupt_metadata_is_skipped_with_a_warning() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    for seed in 0..3 {
        save_frame(&store, &store.next_id(), seed);
    }
    let meta = store
        .frames_dir()
        .join("frame-000002")
        .join("frame-000002.json");
    std::fs::write(&meta, b"{not json").expect("corrupt it");
    // A stray directory that is not a frame is ignored too.
    std::fs::create_dir(store.frames_dir().join("notes")).expect("stray dir");

    let (ids, warnings) = capture_warnings(|| listed_ids(&store));
    assert_eq!(ids, ["frame-000003", "frame-000001"]);
    assert!(
        warnings.contains("frame-000002"),
        "names the frame: {warnings}"
    );

    let err = store.get("frame-000002").expect_err("corrupt");
    assert!(matches!(err, StoreError::Corrupt { .. }), "{err}");
    assert!(
        err.to_string().contains(&meta.display().to_string()),
        "{err}"
    );
}

#[test]
fn state_round_trips_atomically_and_survives_reopening() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    assert_eq!(store.load_state("fit").expect("no error"), None);

    let fit = json!({ "order": 4, "forward": [0.1, 2.5, -0.03, 0.004, 1e-5] });
    store.save_state("fit", &fit).expect("saved");
    assert_eq!(
        store.load_state("fit").expect("readable"),
        Some(fit.clone())
    );
    let newer = json!({ "order": 3, "forward": [0.2, 2.4, -0.01, 0.002] });
    store.save_state("fit.json", &newer).expect("overwritten");
    assert_eq!(
        names_in(dir.path()),
        ["fit.json", "frames", "prescans"],
        "one file, no temporary left"
    );
    drop(store);

    let store = FrameStore::open(dir.path()).expect("reopen");
    assert_eq!(store.load_state("fit.json").expect("readable"), Some(newer));

    let path = dir.path().join("fit.json");
    std::fs::write(&path, b"{\"order\": 4, \"forw").expect("corrupt it");
    let err = store.load_state("fit").expect_err("corrupt");
    assert!(
        err.to_string().contains(&path.display().to_string()),
        "{err}"
    );

    for bad in ["", "../fit", "a/b", ".tmp-fit"] {
        let err = store.save_state(bad, &json!(1)).expect_err("bad name");
        assert!(matches!(err, StoreError::BadName { .. }), "{bad:?}: {err}");
    }
}

#[test]
fn an_unwritable_data_dir_fails_with_a_clear_error() {
    // Tests may run as root, where permission bits do not stop writes; a data dir
    // whose parent is a regular file cannot be created by anyone.
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, b"").expect("file");
    let data_dir = file.join("data");
    let err = FrameStore::open(&data_dir).expect_err("cannot create");
    let text = err.to_string();
    assert!(matches!(err, StoreError::Io { .. }), "{text}");
    assert!(
        text.contains(&data_dir.join("frames").display().to_string()),
        "{text}"
    );
    assert!(text.contains("check storage.data_dir"), "{text}");

    // The frames directory disappearing under an open store: saving fails cleanly.
    let data_dir = dir.path().join("data");
    let store = FrameStore::open(&data_dir).expect("open");
    std::fs::remove_dir(store.frames_dir()).expect("remove frames");
    std::fs::write(store.frames_dir(), b"").expect("file in its place");
    let data = pattern(1.0, 0);
    let channels = [image(&data, "", &[])];
    let err = store
        .save(&FrameFiles {
            id: &store.next_id(),
            meta: &json!({}),
            channels: &channels,
            channel_names: &["trace"],
            extra_json: &[],
        })
        .expect_err("frames is a file");
    let text = err.to_string();
    assert!(
        text.starts_with("cannot write frame frame-000001 to "),
        "{text}"
    );
    assert!(text.contains("check storage.data_dir"), "{text}");
    let err = store.save_state("fit", &json!(1));
    assert!(
        err.is_ok(),
        "the data dir itself is still writable: {err:?}"
    );
}

#[test]
fn existing_and_malformed_ids_are_refused_and_bad_frames_write_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = FrameStore::open(dir.path()).expect("open");
    let id = store.next_id();
    save_frame(&store, &id, 1);
    let before =
        std::fs::read(store.frames_dir().join(&id).join(format!("{id}-trace.gsf"))).expect("saved");

    let data = pattern(1.0, 5);
    let channels = [image(&data, "", &[])];
    let meta = json!({ "id": id });
    let frame = |id| FrameFiles {
        id,
        meta: &meta,
        channels: &channels,
        channel_names: &["trace"],
        extra_json: &[],
    };
    let err = store.save(&frame(&id)).expect_err("exists");
    assert!(matches!(err, StoreError::Exists { .. }), "{err}");
    let after = std::fs::read(store.frames_dir().join(&id).join(format!("{id}-trace.gsf")))
        .expect("still there");
    assert_eq!(before, after, "the existing frame is untouched");

    for bad in ["../frame-000002", "frame-2", "frame-000002/x", "", "frames"] {
        let err = store.save(&frame(bad)).expect_err("bad id");
        assert!(matches!(err, StoreError::BadId { .. }), "{bad:?}: {err}");
    }

    let mut nan = pattern(1.0, 0);
    nan[7] = f64::NAN;
    let channels = [image(&nan, "", &[])];
    let err = store
        .save(&FrameFiles {
            id: "frame-000002",
            meta: &json!({}),
            channels: &channels,
            channel_names: &["trace"],
            extra_json: &[],
        })
        .expect_err("NaN pixel");
    assert!(matches!(err, StoreError::Encode { .. }), "{err}");
    assert!(err.to_string().contains("row 1, column 2"), "{err}");

    let good = [image(&data, "", &[])];
    for (names, what) in [
        (&["trace", "trace"][..], "duplicate"),
        (&["../x"][..], "traversal"),
        (&[][..], "missing name"),
    ] {
        let channels = if names.len() == 2 {
            &[good[0], good[0]][..]
        } else {
            &good[..]
        };
        let result = store.save(&FrameFiles {
            id: "frame-000002",
            meta: &json!({}),
            channels,
            channel_names: names,
            extra_json: &[],
        });
        assert!(result.is_err(), "{what}");
    }
    let value: Value = json!(1);
    let err = store
        .save(&FrameFiles {
            id: "frame-000002",
            meta: &json!({}),
            channels: &good,
            channel_names: &["trace"],
            extra_json: &[("a.b", &value)],
        })
        .expect_err("dotted extra");
    assert!(
        matches!(err, StoreError::BadName { what: "extra", .. }),
        "{err}"
    );

    assert_eq!(
        names_in(store.frames_dir()),
        ["frame-000001"],
        "nothing else was written"
    );
    assert_eq!(names_in(dir.path()), ["frames", "prescans"]);
}
