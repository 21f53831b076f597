//! `postfit-sim` as a user runs it: the comparison's JSON contract and the paper's
//! claims it must reproduce (issue #2 figures), and the plant tool on waveforms whose
//! answer is known analytically.

use std::path::PathBuf;
use std::process::Command;

use serde_json::Value;

fn postfit_sim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_postfit-sim"))
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("postfit-sim-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The rows of `postfit-sim compare --json --no-timing` at the default settings.
fn compare_rows() -> Vec<Value> {
    let out = postfit_sim()
        .args(["compare", "--json", "--no-timing"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect()
}

fn method<'a>(rows: &'a [Value], name: &str, rate: f64) -> &'a Value {
    rows.iter()
        .find(|r| r["table"] == "methods" && r["method"] == name && r["line_rate_hz"] == rate)
        .unwrap_or_else(|| panic!("no methods row for {name} at {rate} lines/s"))
}

#[test]
fn compare_reproduces_the_papers_claims_in_its_json_contract() {
    let rows = compare_rows();
    let names = [
        "open_loop",
        "pid_low",
        "pid_high",
        "postfit_order2",
        "postfit_order3",
        "postfit_order4",
        "postfit_order5",
        "postfit_order4_continuous",
        "postfit_refined",
    ];
    for rate in [4.0, 10.0] {
        for name in names {
            let row = method(&rows, name, rate);
            for field in [
                "rms_error_pct",
                "max_error_pct",
                "noise_rms_nm",
                "ringing_rms_nm",
            ] {
                assert!(
                    row[field].as_f64().is_some_and(f64::is_finite),
                    "{name} {field}: {row}"
                );
            }
        }
        // Open loop: the 10–15 % the paper cites.
        let max = method(&rows, "open_loop", rate)["max_error_pct"]
            .as_f64()
            .unwrap();
        assert!(
            (10.0..=15.0).contains(&max),
            "open loop max {max} % at {rate}"
        );
        // High-gain PID is accurate but noisy: ≥ 30× the noise of every postfit drive.
        let pid_noise = method(&rows, "pid_high", rate)["noise_rms_nm"]
            .as_f64()
            .unwrap();
        for name in names.iter().filter(|n| n.starts_with("postfit")) {
            let noise = method(&rows, name, rate)["noise_rms_nm"].as_f64().unwrap();
            assert!(
                pid_noise >= 30.0 * noise,
                "{name} noise {noise} nm vs pid_high {pid_noise} nm at {rate}"
            );
        }
        // Refinement: ≤ 0.2 % RMS at both rates.
        let refined = method(&rows, "postfit_refined", rate)["rms_error_pct"]
            .as_f64()
            .unwrap();
        assert!(refined <= 0.2, "postfit_refined {refined} % at {rate}");
        // The fit residual falls from order 2 to 5 in both directions.
        let residuals: Vec<&Value> = rows
            .iter()
            .filter(|r| r["table"] == "fit_residual" && r["line_rate_hz"] == rate)
            .collect();
        assert_eq!(
            residuals
                .iter()
                .map(|r| r["order"].as_u64().unwrap())
                .collect::<Vec<_>>(),
            [2, 3, 4, 5]
        );
        for dir in ["forward_rms_v", "backward_rms_v"] {
            let r: Vec<f64> = residuals.iter().map(|r| r[dir].as_f64().unwrap()).collect();
            assert!(r.windows(2).all(|w| w[1] < w[0]), "{dir} at {rate}: {r:?}");
        }
    }
    // The paper's order 4 at its imaging rate.
    let order4 = method(&rows, "postfit_order4", 4.0)["rms_error_pct"]
        .as_f64()
        .unwrap();
    assert!(order4 <= 0.5, "postfit_order4 {order4} % at 4 lines/s");
    // Drift: a fit made at t = 0 is ≥ 3× worse 30 minutes later than a fresh one.
    let drift = |case: &str| {
        rows.iter()
            .find(|r| r["table"] == "drift" && r["case"] == case)
            .unwrap_or_else(|| panic!("no drift row {case}"))["rms_error_pct"]
            .as_f64()
            .unwrap()
    };
    assert!(drift("stale_30min") >= 3.0 * drift("fresh_30min"));
    assert!(drift("fresh_0min") > 0.0);
    assert!(
        !rows.iter().any(|r| r["table"] == "timing"),
        "--no-timing prints no timing rows"
    );
}

/// A linear, noiseless, drift-free scanner: its answer to a held drive is `d·v`.
const LINEAR_PARAMS: &str = r#"
sample_rate_hz = 100000.0
[plant]
alpha = 0.0
amplifier_noise_v = 0.0
dac_bits = 32
[drift]
enabled = false
"#;

#[test]
fn plant_holds_each_waveform_value_until_the_next_row_and_settles_to_d_times_v() {
    let dir = temp_dir("plant");
    let params = dir.join("linear.toml");
    std::fs::write(&params, LINEAR_PARAMS).unwrap();
    // Rows every 1 ms: 0 V, then 50 V held; 0.1 s in all.
    let mut csv = String::from("t_s,drive_v\n0,0\n");
    for k in 1..=100 {
        csv.push_str(&format!("{},50\n", k as f64 * 1e-3));
    }
    let drive = dir.join("drive.csv");
    std::fs::write(&drive, csv).unwrap();
    let out_path = dir.join("motion.csv");
    let status = postfit_sim()
        .args(["plant", "--drive"])
        .arg(&drive)
        .arg("--params")
        .arg(&params)
        .arg("--out")
        .arg(&out_path)
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(&out_path).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t_s,drive_v,x_um,h_um"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|f| f.parse().unwrap()).collect())
        .collect();
    // One row per DAC sample from 0 to 0.1 s.
    assert_eq!(rows.len(), 10_001);
    // The first millisecond is the first row's 0 V, held; then 50 V.
    assert!(rows[..100].iter().all(|r| r[1] == 0.0));
    assert!(rows[100..].iter().all(|r| r[1] == 50.0));
    // Q = 10 at 2 kHz has decayed (e^{−ζω·99 ms} ≈ 1e-27) onto d·v.
    let last = rows.last().unwrap();
    assert!((last[2] - 0.1885 * 50.0).abs() < 1e-6, "x = {}", last[2]);
    assert_eq!(last[3], 0.0, "α = 0: no hysteresis");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn plant_refuses_a_waveform_whose_time_goes_back_and_names_the_line() {
    let dir = temp_dir("plant-bad");
    let drive = dir.join("drive.csv");
    std::fs::write(&drive, "t_s,drive_v\n0,1\n0.001,2\n0.0005,3\n").unwrap();
    let out = postfit_sim()
        .args(["plant", "--drive"])
        .arg(&drive)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 4"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn params_with_an_unknown_key_are_refused_by_name() {
    let dir = temp_dir("params-bad");
    let params = dir.join("typo.toml");
    std::fs::write(&params, "[plant]\nresonanse_hz = 2000.0\n").unwrap();
    let out = postfit_sim()
        .args(["compare", "--no-timing", "--params"])
        .arg(&params)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("resonanse_hz"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn printed_default_params_read_back_as_the_defaults() {
    let out = postfit_sim().arg("params").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let parsed: postfit::physics::ScannerParams = toml::from_str(&text).unwrap();
    assert_eq!(parsed, postfit::physics::ScannerParams::default());
    assert!(text.contains("resonance_hz = 2000.0"), "{text}");
}
