//! Speed of one fit of a prescan: orders 2..=5 compared, both halves, the chosen
//! order solved (value-continuous and not), with the basis factorised once ("warm",
//! as the daemon keeps it per line length) and from scratch ("cold").
//!
//! `cargo bench --bench fit`.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

use postfit_core::control::PidGains;
use postfit_core::experiment::Scenario;
use postfit_core::postfit::{FitBasis, FitOptions, OrderChoice};

fn fit(c: &mut Criterion) {
    let scenario = Scenario::default();
    let line = scenario.line().expect("default line");
    let mut rig = scenario.rig().expect("default rig");
    let average = rig
        .prescan(&line, PidGains::HIGH, scenario.prescan)
        .expect("prescan");
    let basis = FitBasis::for_line(&line);
    let mut group = c.benchmark_group("fit");
    for (name, options) in [
        ("order4_warm", FitOptions::default()),
        (
            "order4_continuous_warm",
            FitOptions {
                continuous: true,
                ..FitOptions::default()
            },
        ),
        (
            "auto_warm",
            FitOptions {
                order: OrderChoice::Auto,
                ..FitOptions::default()
            },
        ),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| basis.fit(black_box(&average), &options))
        });
    }
    group.bench_function("order4_cold", |b| {
        b.iter(|| FitBasis::for_line(black_box(&line)).fit(&average, &FitOptions::default()))
    });
    group.finish();
}

criterion_group!(benches, fit);
criterion_main!(benches);
