//! Wall-clock speed of the simulation and of the fit, for the comparison's timing rows.
//! Benchmarks with statistics live in `benches/`; these are single, honest readings
//! taken on the machine that prints them.

use std::time::Instant;

use postfit_core::control::PidGains;
use postfit_core::experiment::{ExperimentError, Scenario};
use postfit_core::postfit::{FitBasis, FitOptions, OrderChoice};

/// Closed-loop simulation speed (plant + sensor + PID at the sample rate), in multiples
/// of real time, over `device_s` seconds of device time.
///
/// # Errors
/// A scenario that cannot run.
pub fn closed_loop_speed(scenario: &Scenario, device_s: f64) -> Result<f64, ExperimentError> {
    let line = scenario.line()?;
    let mut rig = scenario.rig()?;
    let cycles = (device_s / line.period_s()).ceil().max(1.0) as usize;
    let start = Instant::now();
    rig.closed_loop(&line, PidGains::HIGH, cycles, None);
    let wall = start.elapsed().as_secs_f64();
    Ok(cycles as f64 * line.period_s() / wall)
}

/// Time of one fit of a prescan (orders 2..=5 compared, both halves, the chosen order
/// solved), in ms: `(cold, warm)`, cold including the QR factorisation of the basis,
/// warm with the basis already factorised (as the daemon keeps it per line length).
/// Warm is the mean over `repeats` fits.
///
/// # Errors
/// A scenario that cannot run.
pub fn fit_time_ms(scenario: &Scenario, repeats: usize) -> Result<(f64, f64), ExperimentError> {
    let line = scenario.line()?;
    let mut rig = scenario.rig()?;
    let average = rig.prescan(&line, scenario.prescan_gains, scenario.prescan)?;
    let options = FitOptions {
        order: OrderChoice::Fixed(4),
        continuous: true,
        ..FitOptions::default()
    };
    let start = Instant::now();
    let basis = FitBasis::for_line(&line);
    let first = basis.fit(&average, &options)?;
    let cold = start.elapsed().as_secs_f64() * 1e3;
    let repeats = repeats.max(1);
    let start = Instant::now();
    let mut order_sum = 0;
    for _ in 0..repeats {
        order_sum +=
            std::hint::black_box(basis.fit(std::hint::black_box(&average), &options)?).order;
    }
    let warm = start.elapsed().as_secs_f64() * 1e3 / repeats as f64;
    debug_assert_eq!(order_sum, repeats * first.order);
    Ok((cold, warm))
}
