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
