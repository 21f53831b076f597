//! `postfit-sim` as a user runs it: the comparison's JSON contract and the paper's
//! claims it must reproduce (issue #2 figures), the plant tool on waveforms whose
//! answer is known analytically, and the load benchmark's rows on tiny runs whose
//! counts are known (readers, open streams, requests scheduled).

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
    let (rows, stderr) = compare_json(&[]);
    assert!(
        !stderr.contains("warning"),
        "the defaults give no warning: {stderr}"
    );
    rows
}

/// The rows and the stderr of `postfit-sim compare --json --no-timing` with `args`;
/// panics unless the run succeeds.
fn compare_json(args: &[&std::ffi::OsStr]) -> (Vec<Value>, String) {
    let out = postfit_sim()
        .args(["compare", "--json", "--no-timing"])
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stderr}");
    let rows = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    (rows, stderr)
}

/// The exit code and stderr of a run that is expected to fail.
fn failure(args: &[&std::ffi::OsStr]) -> (i32, String) {
    let out = postfit_sim().args(args).output().unwrap();
    assert!(
        !out.status.success(),
        "{args:?} succeeded: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `args` as the `OsStr`s [`compare_json`] and [`failure`] take.
fn os<'a>(args: &[&'a str]) -> Vec<&'a std::ffi::OsStr> {
    args.iter().map(|a| std::ffi::OsStr::new(*a)).collect()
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
    assert_eq!(lines.next(), Some("t_s,drive_v,x_um,h_um,drive_cmd_v"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|f| f.parse().unwrap()).collect())
        .collect();
    // One row per DAC sample from 0 to 0.1 s.
    assert_eq!(rows.len(), 10_001);
    // The first millisecond is the first row's 0 V, held; then 50 V: as commanded
    // (`drive_cmd_v`), and as applied (`drive_v`) to within the 32-bit DAC's LSB, the
    // amplifier being noiseless.
    let lsb_v = 150.0 / 2f64.powi(32);
    assert!(
        rows[..100]
            .iter()
            .all(|r| r[4] == 0.0 && r[1].abs() <= lsb_v)
    );
    assert!(
        rows[100..]
            .iter()
            .all(|r| r[4] == 50.0 && (r[1] - 50.0).abs() <= lsb_v)
    );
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
    assert!(err.contains("drive.csv line 4: t_s"), "{err}");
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
    let parsed: postfit_core::physics::ScannerParams = toml::from_str(&text).unwrap();
    assert_eq!(parsed, postfit_core::physics::ScannerParams::default());
    assert!(text.contains("resonance_hz = 2000.0"), "{text}");
}

#[test]
fn printed_prandtl_ishlinskii_params_read_back_as_its_preset() {
    use postfit_core::physics::{HysteresisModel, PlantParams, ScannerParams};
    let out = postfit_sim()
        .args(["params", "--hysteresis", "prandtl-ishlinskii"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let parsed: ScannerParams = toml::from_str(&text).unwrap();
    let preset = ScannerParams {
        plant: PlantParams::preset(HysteresisModel::PrandtlIshlinskii),
        ..ScannerParams::default()
    };
    assert_eq!(parsed, preset);
    for line in [
        "hysteresis = \"prandtl_ishlinskii\"",
        "creep_gamma = 0.01",
        "[plant.prandtl_ishlinskii]",
    ] {
        assert!(text.contains(line), "{line}: {text}");
    }
    // The kebab-case spelling is accepted in a file too.
    let kebab: ScannerParams =
        toml::from_str("[plant]\nhysteresis = \"prandtl-ishlinskii\"\n").unwrap();
    assert_eq!(kebab.plant.hysteresis, HysteresisModel::PrandtlIshlinskii);
}

/// Writes the Prandtl–Ishlinskii preset, its creep set to `creep_gamma`, into `dir`.
fn prandtl_ishlinskii_params(dir: &std::path::Path, creep_gamma: f64) -> PathBuf {
    use postfit_core::physics::{HysteresisModel, PlantParams, ScannerParams};
    let params = ScannerParams {
        plant: PlantParams {
            creep_gamma,
            ..PlantParams::preset(HysteresisModel::PrandtlIshlinskii)
        },
        ..ScannerParams::default()
    };
    let path = dir.join(format!("pi-creep-{creep_gamma}.toml"));
    std::fs::write(&path, toml::to_string(&params).unwrap()).unwrap();
    path
}

/// RMS error, %, of `name` at `rate`.
fn rms(rows: &[Value], name: &str, rate: f64) -> f64 {
    method(rows, name, rate)["rms_error_pct"].as_f64().unwrap()
}

/// The order of the methods that holds on either hysteresis model: each postfit step
/// (order 2, 3, continuous order 4, refined) is better than the one before, open loop
/// is worst and the low-gain PID worse than the refined drive, and the high-gain PID
/// is ≥ 30× noisier than every postfit drive.
fn assert_the_methods_keep_their_order(rows: &[Value], rate: f64) {
    let chain = [
        "open_loop",
        "postfit_order2",
        "postfit_order3",
        "postfit_order4_continuous",
        "postfit_refined",
    ];
    for pair in chain.windows(2) {
        let (a, b) = (rms(rows, pair[0], rate), rms(rows, pair[1], rate));
        assert!(a > b, "{} {a} % ≤ {} {b} % at {rate}", pair[0], pair[1]);
    }
    assert!(rms(rows, "pid_low", rate) > rms(rows, "postfit_refined", rate));
    let pid_noise = method(rows, "pid_high", rate)["noise_rms_nm"]
        .as_f64()
        .unwrap();
    for name in &chain[1..] {
        let noise = method(rows, name, rate)["noise_rms_nm"].as_f64().unwrap();
        assert!(pid_noise >= 30.0 * noise, "{name} {noise} nm at {rate}");
    }
}

#[test]
fn postfit_needs_no_model_of_the_hysteresis_on_prandtl_ishlinskii() {
    // Hysteresis alone (creep off): the methods keep their order and the refined
    // drive meets ≤ 0.2 % RMS at both rates, as on Bouc–Wen (measured 0.166 % and
    // 0.174 %, BENCHMARKS.md).
    let dir = temp_dir("pi-no-creep");
    let params = prandtl_ishlinskii_params(&dir, 0.0);
    let (rows, stderr) = compare_json(&[std::ffi::OsStr::new("--params"), params.as_os_str()]);
    assert!(!stderr.contains("warning"), "{stderr}");
    for rate in [4.0, 10.0] {
        assert_the_methods_keep_their_order(&rows, rate);
        let refined = rms(&rows, "postfit_refined", rate);
        assert!(refined <= 0.2, "postfit_refined {refined} % at {rate}");
        let max = method(&rows, "open_loop", rate)["max_error_pct"]
            .as_f64()
            .unwrap();
        assert!((10.0..=15.0).contains(&max), "open loop max {max} %");
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn creep_costs_the_refined_drive_its_margin_and_more_learning_wins_it_back() {
    // The preset's creep (1 %/decade) goes on after the move from rest to the scan:
    // with the default K = 2 the refined drive misses 0.2 % (measured 0.254 % and
    // 0.240 %; BENCHMARKS.md says why), which is checked here only as a regression
    // bound; K = 5 learns long enough after the move to meet it (0.178 %, 0.176 %).
    let dir = temp_dir("pi-creep");
    let params = prandtl_ishlinskii_params(&dir, 0.01);
    let file = [std::ffi::OsStr::new("--params"), params.as_os_str()];
    let (rows, _) = compare_json(&file);
    for rate in [4.0, 10.0] {
        assert_the_methods_keep_their_order(&rows, rate);
        let refined = rms(&rows, "postfit_refined", rate);
        assert!(refined <= 0.3, "postfit_refined {refined} % at {rate}");
    }
    let mut more = file.to_vec();
    more.extend(os(&["--refinements", "5"]));
    let (rows, _) = compare_json(&more);
    for rate in [4.0, 10.0] {
        let refined = rms(&rows, "postfit_refined", rate);
        assert!(
            refined <= 0.2,
            "K = 5: postfit_refined {refined} % at {rate}"
        );
    }
    std::fs::remove_dir_all(dir).ok();
}

/// Runs `plant` on the CSV text `drive` with `extra` arguments and returns its output
/// rows, header checked.
fn plant_rows(dir: &std::path::Path, drive: &str, extra: &[&std::ffi::OsStr]) -> Vec<Vec<f64>> {
    let drive_path = dir.join("drive.csv");
    std::fs::write(&drive_path, drive).unwrap();
    let out = postfit_sim()
        .args(["plant", "--no-drift", "--drive"])
        .arg(&drive_path)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t_s,drive_v,x_um,h_um,drive_cmd_v"));
    lines
        .map(|l| l.split(',').map(|f| f.parse().unwrap()).collect())
        .collect()
}

#[test]
fn plant_starts_each_row_at_its_rounded_sample_and_plays_the_last_row_for_one_sample() {
    let dir = temp_dir("plant-rule");
    let params = dir.join("linear.toml");
    std::fs::write(&params, LINEAR_PARAMS).unwrap();
    // 0.3 / 1e-5 is 29 999.999…: the 7 V row starts at sample 30 000 and is played.
    let rows = plant_rows(
        &dir,
        "t_s,drive_v\n0,0\n0.3,7\n",
        &[std::ffi::OsStr::new("--params"), params.as_os_str()],
    );
    assert_eq!(rows.len(), 30_001);
    assert!(rows[..30_000].iter().all(|r| r[4] == 0.0));
    let last = rows.last().unwrap();
    assert_eq!(last[4], 7.0);
    assert!(
        (last[1] - 7.0).abs() <= 150.0 / 2f64.powi(32),
        "applied {}",
        last[1]
    );
    assert!((last[0] - 0.3).abs() < 1e-9, "t = {}", last[0]);

    // At the default 100 kHz, whatever the float error of t_end / dt: a row per sample
    // from 0 to round(t_end / dt), the last one the last row's value.
    let dt_s: f64 = 1e-5;
    for t_end in [0.3, 0.7, 1.0] {
        let drive = format!("t_s,drive_v\n0,10\n{},20\n{t_end},30\n", t_end / 2.0);
        let rows = plant_rows(&dir, &drive, &[]);
        let expected = (t_end / dt_s).round() as usize + 1;
        assert_eq!(rows.len(), expected, "t_end = {t_end}");
        assert_eq!(rows.last().unwrap()[4], 30.0, "t_end = {t_end}");
        assert_eq!(rows[expected - 2][4], 20.0, "t_end = {t_end}");
        assert_eq!(rows[0][4], 10.0, "t_end = {t_end}");
    }

    // Rows that round to the same sample: the later one wins.
    let rows = plant_rows(
        &dir,
        "t_s,drive_v\n0,1\n0.000011,2\n0.000012,3\n0.00002,4\n",
        &[],
    );
    assert_eq!(
        rows.iter().map(|r| r[4]).collect::<Vec<_>>(),
        [1.0, 3.0, 4.0]
    );
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn plant_refuses_a_waveform_longer_than_its_cap_at_once() {
    let dir = temp_dir("plant-long");
    let drive = dir.join("drive.csv");
    std::fs::write(&drive, "t_s,drive_v\n0,0\n1e7,7\n").unwrap();
    let (code, err) = failure(&[
        std::ffi::OsStr::new("plant"),
        std::ffi::OsStr::new("--drive"),
        drive.as_os_str(),
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("at most 100000000 samples"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn plant_says_an_empty_or_rowless_file_is_so_and_names_it() {
    let dir = temp_dir("plant-empty");
    let drive = dir.join("drive.csv");
    for (text, expected) in [
        (
            "",
            "drive.csv is empty: expected a header `t_s,drive_v` and rows",
        ),
        ("t_s,drive_v\n", "drive.csv has a header but no rows"),
        ("t_s,drive_v\n0,1\n0.1,2,3\n", "drive.csv line 3:"),
        (
            "t_s,drive_v\n0,1\n0.1,x\n",
            "drive.csv line 3: drive_v `x` is not a number",
        ),
        ("time,volts\n0,1\n", "drive.csv: no column `t_s`"),
    ] {
        std::fs::write(&drive, text).unwrap();
        let (code, err) = failure(&[
            std::ffi::OsStr::new("plant"),
            std::ffi::OsStr::new("--drive"),
            drive.as_os_str(),
        ]);
        assert_eq!(code, 1, "{text:?}: {err}");
        assert!(err.contains(expected), "{text:?}: {err}");
        assert_eq!(err.lines().count(), 1, "one line: {err}");
    }
    std::fs::remove_dir_all(dir).ok();
}

/// The `noise_rms_nm` of `pid_high` at each default line rate.
fn pid_high_noise_nm(rows: &[Value]) -> [f64; 2] {
    [4.0, 10.0].map(|rate| {
        method(rows, "pid_high", rate)["noise_rms_nm"]
            .as_f64()
            .unwrap()
    })
}

#[test]
fn compare_takes_the_sensor_noise_from_params_unless_sigma_nm_is_given() {
    let dir = temp_dir("sigma");
    let params = dir.join("quiet.toml");
    std::fs::write(&params, "[sensor]\nnoise_um = 0.01\n").unwrap();
    let default = pid_high_noise_nm(&compare_json(&[]).0);
    let quiet =
        pid_high_noise_nm(&compare_json(&[std::ffi::OsStr::new("--params"), params.as_os_str()]).0);
    let overridden = pid_high_noise_nm(
        &compare_json(&[
            std::ffi::OsStr::new("--params"),
            params.as_os_str(),
            std::ffi::OsStr::new("--sigma-nm"),
            std::ffi::OsStr::new("100"),
        ])
        .0,
    );
    for i in 0..2 {
        // The loop passes sensor noise through at about a third (33 nm of 100 nm).
        assert!((25.0..45.0).contains(&default[i]), "default {default:?}");
        assert!(quiet[i] < 10.0, "10 nm sensor: {quiet:?} vs {default:?}");
        assert_eq!(
            overridden[i], default[i],
            "--sigma-nm 100 overrides the file"
        );
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn compare_refuses_negative_numbers_with_what_it_accepts() {
    for (args, expected) in [
        (
            ["--sigma-nm", "-5"],
            "--sigma-nm must be a number ≥ 0, got -5",
        ),
        (
            ["--line-rate", "-4"],
            "--line-rate must be a number > 0, got -4",
        ),
        (
            ["--line-rate", "0"],
            "--line-rate must be a number > 0, got 0",
        ),
        (
            ["--line-rate", "inf"],
            "--line-rate must be a number > 0, got inf",
        ),
        (["--seed", "-1"], "--seed must be a whole number"),
    ] {
        let (code, err) = failure(&os(&["compare", "--no-timing", args[0], args[1]]));
        assert_eq!(code, 1, "{args:?}: {err}");
        assert!(err.contains(expected), "{args:?}: {err}");
        assert_eq!(err.lines().count(), 1, "one line: {err}");
    }
    // A bad rate among good ones is refused before anything runs.
    let out = postfit_sim()
        .args([
            "compare",
            "--no-timing",
            "--line-rate",
            "4",
            "--line-rate",
            "-4",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(out.stdout.is_empty(), "nothing printed before the refusal");
    // A flag is still not a number.
    let (code, _) = failure(&os(&["compare", "--line-rate", "--json"]));
    assert_eq!(code, 2, "a usage error, as clap reports it");
}

#[test]
fn compare_runs_a_repeated_line_rate_once_in_the_order_given() {
    let (rows, _) = compare_json(&os(&[
        "--line-rate",
        "10",
        "--line-rate",
        "4",
        "--line-rate",
        "10",
    ]));
    let rates: Vec<f64> = rows
        .iter()
        .filter(|r| r["table"] == "methods" && r["method"] == "pid_high")
        .map(|r| r["line_rate_hz"].as_f64().unwrap())
        .collect();
    assert_eq!(rates, [10.0, 4.0]);
}

#[test]
fn compare_refuses_a_plots_path_that_is_a_file_before_running() {
    let dir = temp_dir("plots-file");
    let file = dir.join("not-a-dir");
    std::fs::write(&file, "").unwrap();
    let out = postfit_sim()
        .args(["compare", "--no-timing", "--plots"])
        .arg(&file)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("exists and is not a directory"), "{err}");
    assert!(out.stdout.is_empty(), "the comparison did not run");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn compare_without_refinements_names_the_last_row_postfit_order5_continuous() {
    let (rows, _) = compare_json(&os(&["--refinements", "0", "--line-rate", "10"]));
    let names: Vec<&str> = rows
        .iter()
        .filter(|r| r["table"] == "methods")
        .map(|r| r["method"].as_str().unwrap())
        .collect();
    assert_eq!(names.last(), Some(&"postfit_order5_continuous"));
    assert!(!names.contains(&"postfit_refined"), "{names:?}");
}

#[test]
fn compare_warns_once_when_the_high_gain_pid_does_not_track() {
    let dir = temp_dir("untracked");
    let params = dir.join("stiff.toml");
    // The default high-gain tuning is unstable on a 4 kHz resonance.
    std::fs::write(&params, "[plant]\nresonance_hz = 4000.0\n").unwrap();
    let (rows, stderr) = compare_json(&[std::ffi::OsStr::new("--params"), params.as_os_str()]);
    let rms = method(&rows, "pid_high", 10.0)["rms_error_pct"]
        .as_f64()
        .unwrap();
    assert!(rms > 2.0, "the oracle: pid_high does not track ({rms} %)");
    let warnings: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("postfit-sim: warning:"))
        .collect();
    assert_eq!(warnings.len(), 1, "{stderr}");
    assert!(warnings[0].contains("pid_high"), "{stderr}");
    assert!(warnings[0].contains("postfit row"), "{stderr}");
    std::fs::remove_dir_all(dir).ok();
}

/// The rows of `postfit-sim load --json` with `args`; panics unless the run succeeds.
fn load_json(args: &[&str]) -> Vec<Value> {
    let out = postfit_sim()
        .args(["load", "--json"])
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect()
}

#[test]
fn load_on_the_virtual_clock_counts_every_reader_and_the_stalled_clients_streams() {
    let rows = load_json(&[
        "--no-realtime",
        "--no-status",
        "--virtual-frames",
        "1",
        "--virtual-pixels",
        "32",
        "--virtual-lines",
        "8",
        "--streams",
        "3",
    ]);
    let tables: Vec<&str> = rows.iter().map(|r| r["table"].as_str().unwrap()).collect();
    assert_eq!(
        tables,
        ["load_frame", "load_frame", "load_check", "load_check"]
    );
    let (base, loaded) = (&rows[0], &rows[1]);
    assert_eq!(
        (base["clock"].as_str(), base["load"].as_str()),
        (Some("virtual"), Some("none"))
    );
    assert_eq!(loaded["load"], "streams");
    assert!(base["readers"].is_null() && base["stalled"].is_null());
    // Every reader was streaming before the frame began: each sees what the monitor saw.
    let readers = &loaded["readers"];
    assert_eq!(readers["readers"], 3);
    assert_eq!(readers["readers_missed_end"], 0);
    assert_eq!(readers["events_min"], readers["monitor_events"]);
    assert_eq!(readers["events_max"], readers["monitor_events"]);
    // The daemon's metrics while the frame ran: 3 readers + the monitor + the stalled
    // client on WatchStatus, the stalled client alone on WatchTelemetry.
    let stalled = &loaded["stalled"];
    assert_eq!(stalled["open_status_streams"], 5);
    assert_eq!(stalled["open_telemetry_streams"], 1);
    assert_eq!(stalled["window_bytes"], 65_535);
}

#[test]
fn load_status_sends_every_scheduled_request_and_orders_its_percentiles() {
    // 2 clients × 20 req/s for 0.5 s: 20 requests due in the measured window.
    let rows = load_json(&[
        "--no-realtime",
        "--no-virtual",
        "--no-status-during-frame",
        "--status-clients",
        "2",
        "--status-rate",
        "40",
        "--status-duration-s",
        "0.5",
        "--status-warmup-s",
        "0",
    ]);
    let tables: Vec<&str> = rows.iter().map(|r| r["table"].as_str().unwrap()).collect();
    assert_eq!(tables, ["load_status", "load_check"]);
    let s = &rows[0];
    assert_eq!(s["during"], "idle");
    assert_eq!(s["scheduled"], 20);
    let sent = s["requests"].as_u64().unwrap() + s["skipped"].as_u64().unwrap();
    assert_eq!(sent, 20, "{s}");
    let l = &s["latency"];
    let p: Vec<f64> = ["p50_ms", "p90_ms", "p99_ms", "p999_ms", "max_ms"]
        .iter()
        .map(|k| l[k].as_f64().unwrap())
        .collect();
    assert!(p[0] > 0.0 && p.windows(2).all(|w| w[0] <= w[1]), "{l}");
}

#[test]
fn envelope_keeps_every_frame_of_its_grid_with_the_daemons_refusals() {
    let dir = temp_dir("envelope");
    // 18 µm is the default scan; 50 µm is beyond the simulated stroke (≈ 20 µm), and
    // 50 lines/s beyond the resonance's limit (40 lines/s at 2 kHz).
    let out = postfit_sim()
        .args(["envelope", "--out"])
        .arg(&dir)
        .args([
            "--modes", "postfit", "--ranges", "18,50", "--rates", "20,50",
        ])
        .args(["--pixels", "16", "--lines", "4", "--seed", "3"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let json: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("envelope.json")).unwrap()).unwrap();
    assert_eq!(
        json["grid"],
        serde_json::json!({
            "modes": ["postfit"], "ranges_um": [18.0, 50.0], "line_rates_hz": [20.0, 50.0],
            "pixels": 16, "lines": 4,
        })
    );
    assert_eq!(json["seed"], 3);
    assert_eq!(json["clock"], "virtual");
    assert_eq!(json["params"]["drift"]["enabled"], true);
    let cells = json["cells"].as_array().unwrap();
    let grid: Vec<(f64, f64)> = cells
        .iter()
        .map(|c| {
            assert_eq!(c["mode"], "postfit");
            let frames: Vec<&Value> = c["frames"].as_array().unwrap().iter().collect();
            assert_eq!(frames.len(), 2, "{c}");
            assert_eq!(
                (frames[0]["index"].as_u64(), frames[1]["index"].as_u64()),
                (Some(1), Some(2))
            );
            (
                c["range_um"].as_f64().unwrap(),
                c["line_rate_hz"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        grid,
        [(18.0, 20.0), (18.0, 50.0), (50.0, 20.0), (50.0, 50.0)]
    );

    // The default scan at a rate it allows: both frames taken, as asked, with the
    // daemon's truth figures (the nm figure is the % one of the 18 µm range).
    let ok = &cells[0];
    assert_eq!(ok["status"], "ok", "{ok}");
    for f in ok["frames"].as_array().unwrap() {
        assert_eq!(f["status"], "ok", "{f}");
        let scan = &f["scan"];
        assert_eq!(
            (
                &scan["range_um"],
                &scan["line_rate_hz"],
                &scan["pixels"],
                &scan["lines"]
            ),
            (
                &Value::from(18.0),
                &Value::from(20.0),
                &Value::from(16),
                &Value::from(4)
            )
        );
        assert_eq!(scan["drive_mode"], "postfit");
        let pct = f["rms_error_pct"].as_f64().unwrap();
        let nm = f["rms_error_nm"].as_f64().unwrap();
        assert!(
            pct > 0.0 && (nm - pct / 100.0 * 18_000.0).abs() < 1e-6 * nm,
            "{f}"
        );
        assert!(f["noise_rms_nm"].as_f64().unwrap() > 0.0, "{f}");
        // A postfit frame prescans: its overhead is that time over 256 lines at 20/s.
        let overhead_s = f["overhead_s"].as_f64().unwrap();
        assert!(overhead_s > 0.0, "{f}");
        let pct = f["overhead_pct"].as_f64().unwrap();
        assert!(
            (pct - 100.0 * overhead_s / (256.0 / 20.0)).abs() < 1e-9,
            "{f}"
        );
    }
    // Too fast for the scanner: skipped with the daemon's reason, kept.
    let fast = &cells[1];
    assert_eq!(fast["status"], "skipped", "{fast}");
    assert!(
        fast["reason"].as_str().unwrap().contains("line_rate_hz"),
        "{fast}"
    );
    // Beyond the stroke: failed with the daemon's error, at either rate, kept.
    for wide in &cells[2..] {
        assert_eq!(wide["status"], "failed", "{wide}");
        let why = wide["reason"].as_str().unwrap();
        assert!(why.contains("range_um") && why.contains("stroke"), "{why}");
        for f in wide["frames"].as_array().unwrap() {
            assert_eq!(f["status"], "failed");
            assert_eq!(f["error"].as_str(), Some(why));
        }
    }

    // One CSV row per frame of the grid, agreeing with the JSON.
    let mut csv = csv::Reader::from_path(dir.join("envelope.csv")).unwrap();
    let header = csv.headers().unwrap().clone();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let rows: Vec<(f64, f64, u64, String)> = csv
        .records()
        .map(|r| {
            let r = r.unwrap();
            (
                r[col("range_um")].parse().unwrap(),
                r[col("line_rate_hz")].parse().unwrap(),
                r[col("frame")].parse().unwrap(),
                r[col("cell_status")].to_owned(),
            )
        })
        .collect();
    let expected: Vec<(f64, f64, u64, String)> = cells
        .iter()
        .flat_map(|c| {
            [1, 2].map(|i| {
                (
                    c["range_um"].as_f64().unwrap(),
                    c["line_rate_hz"].as_f64().unwrap(),
                    i,
                    c["status"].as_str().unwrap().to_owned(),
                )
            })
        })
        .collect();
    assert_eq!(rows, expected);

    let png = std::fs::read(dir.join("envelope-postfit.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
    assert!(!dir.join("envelope-open_loop.png").exists());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("postfit: 4 cells, 1 ok, 2 failed, 1 skipped"),
        "{stdout}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn envelope_refuses_a_rate_that_is_not_a_number_above_zero_before_running() {
    let dir = temp_dir("envelope-bad");
    let (_, stderr) = failure(&os(&[
        "envelope",
        "--out",
        dir.to_str().unwrap(),
        "--rates",
        "4,-1",
    ]));
    assert!(
        stderr.contains("--rates") && stderr.contains("-1"),
        "{stderr}"
    );
    assert!(!dir.join("envelope.json").exists());
}
