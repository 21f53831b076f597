//! Wall time of one 256 × 256 frame at 4 lines/s (64 s of device time) with its
//! prescan + fit + refinement, on the virtual clock, through the device thread
//! (no gRPC): the target is ≤ 0.5 s (BENCHMARKS.md).
//!
//! `cargo bench --bench frame`.

use std::sync::Arc;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use tokio_util::sync::CancellationToken;

use postfit::acquisition::FrameStore;
use postfit::device::{
    self, ClockKind, Command, DeviceConfig, EventKind, JobState, SimulatedScanner,
};
use postfit_core::physics::ScannerParams;

fn frame(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let store = Arc::new(FrameStore::open(dir.path()).expect("store"));
    let scanner = SimulatedScanner::new(&ScannerParams::default(), 1).expect("scanner");
    let config = DeviceConfig {
        clock: ClockKind::Virtual,
        ..DeviceConfig::default()
    };
    let shutdown = CancellationToken::new();
    let (handle, thread) =
        device::spawn(Box::new(scanner), config, store, shutdown.clone()).expect("device");
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let mut group = c.benchmark_group("frame");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(10));
    group.bench_function("256x256_4hz_with_prescan_virtual_clock", |b| {
        b.iter(|| {
            runtime.block_on(async {
                let mut events = handle.events();
                let job = handle.request(Command::StartFrame).await.expect("start");
                loop {
                    let e = events.recv().await.expect("events");
                    if e.kind == EventKind::JobEnded
                        && e.status.job.as_ref().is_some_and(|j| j.id == job.id)
                    {
                        assert_eq!(e.status.job.as_ref().map(|j| j.state), Some(JobState::Done));
                        break;
                    }
                }
            })
        })
    });
    group.finish();
    shutdown.cancel();
    drop(handle);
    thread.join().expect("device thread");
}

criterion_group!(benches, frame);
criterion_main!(benches);
