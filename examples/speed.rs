//! scratch
use postfit::experiment::Scenario;
fn main() {
    let mut s = Scenario::default();
    let arg = std::env::args().nth(1).unwrap_or_default();
    if arg.contains('a') {
        s.scanner.plant.amplifier_noise_v = 0.0;
    }
    if arg.contains('s') {
        s.scanner.sensor.noise_um = 0.0;
    }
    if arg.contains('q') {
        s.scanner.sensor.resolution_um = 0.0;
    }
    if arg.contains('h') {
        s.scanner.plant.alpha = 0.0;
    }
    if arg.contains('d') {
        s.scanner.drift.enabled = false;
    }
    println!(
        "{arg}: {:.0}",
        postfit::report::timing::closed_loop_speed(&s, 20.0).unwrap()
    );
}
