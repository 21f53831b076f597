//! Speed of the simulated scanner: one scan line of closed-loop prescan (plant +
//! sensor + high-gain PID) and one line of open-loop imaging drive, at 100 kHz.
//!
//! `cargo bench --bench simulation`; the throughput is in samples per second, so
//! "× real time" is that figure divided by the sample rate (100 000).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;

use postfit_core::control::PidGains;
use postfit_core::experiment::Scenario;
use postfit_core::postfit::{FitBasis, FitOptions, OpenLoopSequence};

fn simulation(c: &mut Criterion) {
    let scenario = Scenario::default();
    let line = scenario.line().expect("default line");
    let mut group = c.benchmark_group("simulation");
    group.throughput(Throughput::Elements(line.samples() as u64));

    let mut rig = scenario.rig().expect("default rig");
    group.bench_function("closed_loop_line_4hz", |b| {
        b.iter(|| rig.closed_loop(black_box(&line), PidGains::HIGH, 1, None))
    });

    let mut rig = scenario.rig().expect("default rig");
    let average = rig
        .prescan(&line, PidGains::HIGH, scenario.prescan)
        .expect("prescan");
    let fit = FitBasis::for_line(&line)
        .fit(&average, &FitOptions::default())
        .expect("fit")
        .fit;
    rig.set_sensor(false);
    group.bench_function("open_loop_line_4hz", |b| {
        b.iter(|| rig.play(OpenLoopSequence::new(black_box(&fit), &line, 1), None))
    });
    group.finish();
}

criterion_group!(benches, simulation);
criterion_main!(benches);
