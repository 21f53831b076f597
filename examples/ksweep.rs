//! scratch
use postfit::experiment::{Method, Scenario};
use postfit::postfit::RefineSettings;
fn main() {
    for rate in [4.0, 10.0] {
        for order in [4usize, 5] {
            for cont in [false, true] {
                let mut line = format!("{rate} Hz order {order} cont {cont}:");
                for k in 0..=4 {
                    let s = Scenario {
                        line_rate_hz: rate,
                        refine: RefineSettings {
                            iterations: k,
                            cycles: 3,
                            settle_cycles: 1,
                            learning_gain: 1.0,
                        },
                        ..Scenario::default()
                    };
                    let r = s
                        .run(&[Method::Postfit {
                            order,
                            continuous: cont,
                            refinements: k,
                        }])
                        .unwrap();
                    line += &format!(
                        " K{k}={:.3}/{:.2}",
                        r[0].metrics.rms_error_pct(),
                        r[0].metrics.max_error_pct()
                    );
                }
                println!("{line}");
            }
        }
    }
}
