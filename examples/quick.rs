//! scratch
use postfit::experiment::{Method, Scenario};
fn main() {
    for rate in [4.0, 10.0] {
        let s = Scenario {
            line_rate_hz: rate,
            ..Scenario::default()
        };
        let t = std::time::Instant::now();
        let res = s.run(&Method::all(2)).unwrap();
        for r in &res {
            let m = r.metrics;
            println!(
                "{rate} {:28} rms {:.3}% max {:.3}% inner {:.3}% noise {:.2} nm ring {:.2} nm",
                r.method.name(),
                m.rms_error_pct(),
                m.max_error_pct(),
                m.rms_error_inner_pct(),
                m.noise_rms_um * 1e3,
                m.ringing_rms_um * 1e3
            );
            if let Some(f) = &r.fit {
                if r.method.name() == "postfit_order4" {
                    for o in &f.sweep {
                        println!(
                            "   order {} {:.4} {:.4}",
                            o.order, o.forward_rms_v, o.backward_rms_v
                        );
                    }
                    println!("   {:?}", f.fit);
                }
            }
        }
        println!("took {:?}", t.elapsed());
        let d = s.drift(30.0).unwrap();
        println!(
            "drift fresh0 {:.3} stale {:.3} fresh30 {:.3}",
            d.fresh_0min.rms_error_pct(),
            d.stale.rms_error_pct(),
            d.fresh_later.rms_error_pct()
        );
    }
}
