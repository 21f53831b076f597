//! `postfit-sim`: the simulated scanner, offline.
//!
//! - `postfit-sim compare` runs the comparison of DESIGN §6 (open loop, low- and
//!   high-gain PID, postfit of orders 2..5, continuous, refined; fit residuals; drift;
//!   speed) and prints it as a table or, with `--json`, one JSON object a line.
//! - `postfit-sim plant` plays a user's drive waveform on the simulated plant (sensor
//!   off) and writes the motion, so a waveform can be tried before it meets hardware.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};

use postfit::experiment::{Method, Rig, Scenario};
use postfit::physics::ScannerParams;
use postfit::report::{self, Row};

#[derive(Parser)]
#[command(
    version,
    about = "The postfit scanner simulator, offline: the paper's comparison, and a plant to try drive waveforms on"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Compare open loop, PID and postfit on the simulated scanner (DESIGN §6).
    Compare(CompareArgs),
    /// Play a drive waveform (CSV `t_s,drive_v`) on the simulated plant, sensor off.
    Plant(PlantArgs),
    /// Print the simulator's default parameters as TOML, a starting point for `--params`.
    Params,
    /// Measure postfit accuracy against the number of learning iterations K, for
    /// continuous fits of order 4 and 5 (how the default K was chosen).
    RefineSweep(SweepArgs),
}

#[derive(Args)]
struct SweepArgs {
    /// Scan line rate, lines per second; repeat for several (default: 4 and 10).
    #[arg(long = "line-rate", value_name = "HZ")]
    line_rates: Vec<f64>,
    /// Largest K measured.
    #[arg(long, default_value_t = 5)]
    max_k: usize,
    /// Seed of every noise source and of the drift.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// One JSON object a line instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct CompareArgs {
    /// Scan line rate, lines per second; repeat for several (default: 4 and 10).
    #[arg(long = "line-rate", value_name = "HZ")]
    line_rates: Vec<f64>,
    /// Displacement sensor noise σ, nm RMS.
    #[arg(long, value_name = "N", default_value_t = 100.0)]
    sigma_nm: f64,
    /// Seed of every noise source and of the drift.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Learning iterations of the `postfit_refined` method.
    #[arg(long, value_name = "K")]
    refinements: Option<usize>,
    /// Simulator parameters (TOML; `postfit-sim params` prints the defaults to start from).
    #[arg(long, value_name = "FILE")]
    params: Option<PathBuf>,
    /// One JSON object a line instead of a table.
    #[arg(long)]
    json: bool,
    /// Write the paper's figures (Fig. 3, 4, 6) as PNGs into this directory.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// Leave out the timing rows (they depend on the machine).
    #[arg(long)]
    no_timing: bool,
}

#[derive(Args)]
struct PlantArgs {
    /// The drive waveform: CSV with a header and columns `t_s,drive_v`; it is played
    /// as a DAC would, each value held until the next row's time.
    #[arg(long, value_name = "FILE.csv")]
    drive: PathBuf,
    /// Simulator parameters as TOML (`postfit-sim params` prints the defaults, with
    /// sections `[plant]`, `[sensor]`, `[drift]`, `[grating]`); keys left out keep
    /// their defaults, unknown keys are refused.
    #[arg(long, value_name = "FILE.toml")]
    params: Option<PathBuf>,
    /// Where to write `t_s,drive_v,x_um,h_um`, one row per DAC sample (default: stdout).
    #[arg(long, value_name = "FILE.csv")]
    out: Option<PathBuf>,
    /// Seed of the amplifier noise and the drift.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Switch the drift off (warm-up, creep, wander).
    #[arg(long)]
    no_drift: bool,
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // The reader went away (`postfit-sim compare | head`): not an error.
        Err(e) if is_broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("postfit-sim: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain()
        .filter_map(|c| c.downcast_ref::<std::io::Error>())
        .any(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
}

/// Writes `text` to stdout, returning (not panicking on) a closed pipe.
fn out(text: &str) -> Result<()> {
    use std::io::Write;
    let mut stdout = std::io::stdout().lock();
    stdout.write_all(text.as_bytes())?;
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Compare(args) => compare(args),
        Command::Plant(args) => plant(args),
        Command::RefineSweep(args) => refine_sweep(args),
        Command::Params => {
            out(&toml::to_string_pretty(&ScannerParams::default())?)
        }
    }
}

fn refine_sweep(args: SweepArgs) -> Result<()> {
    let rates = if args.line_rates.is_empty() {
        vec![4.0, 10.0]
    } else {
        args.line_rates.clone()
    };
    if !args.json {
        out("RMS position error (% of range) after K learning iterations, continuous fits\n")?;
    }
    for rate in rates {
        let scenario = Scenario {
            line_rate_hz: rate,
            seed: args.seed,
            ..Scenario::default()
        };
        for order in [4, 5] {
            let sweep = scenario.refinement_sweep(order, args.max_k)?;
            if args.json {
                for (k, m) in sweep.iter().enumerate() {
                    let row = serde_json::json!({
                        "table": "refine_sweep", "line_rate_hz": rate, "order": order, "iterations": k,
                        "rms_error_pct": m.rms_error_pct(), "max_error_pct": m.max_error_pct(),
                    });
                    out(&format!("{row}\n"))?;
                }
            } else {
                let cells: Vec<String> = sweep
                    .iter()
                    .enumerate()
                    .map(|(k, m)| format!("K={k}: {:.3}", m.rms_error_pct()))
                    .collect();
                out(&format!("{rate:>6.2} lines/s, order {order}:  {}\n", cells.join("  ")))?;
            }
        }
    }
    Ok(())
}

fn load_params(path: Option<&Path>) -> Result<ScannerParams> {
    let params = match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => ScannerParams::default(),
    };
    params.validate()?;
    Ok(params)
}

fn compare(args: CompareArgs) -> Result<()> {
    let mut scanner = load_params(args.params.as_deref())?;
    if !(args.sigma_nm.is_finite() && args.sigma_nm >= 0.0) {
        bail!(
            "--sigma-nm must be a finite number ≥ 0, got {}",
            args.sigma_nm
        );
    }
    scanner.sensor.noise_um = args.sigma_nm * 1e-3;
    let mut base = Scenario {
        scanner,
        seed: args.seed,
        ..Scenario::default()
    };
    if let Some(k) = args.refinements {
        base.refine.iterations = k;
    }
    let rates = if args.line_rates.is_empty() {
        vec![4.0, 10.0]
    } else {
        args.line_rates.clone()
    };
    let methods = Method::all(base.refine.iterations);
    let emit = |rows: &[Row]| -> Result<()> {
        if args.json {
            for row in rows {
                out(&format!("{}\n", serde_json::to_string(row)?))?;
            }
        } else {
            out(&format!("{}\n", report::render_text(rows)))?;
        }
        Ok(())
    };
    let mut runs = Vec::new();
    for &rate in &rates {
        let scenario = Scenario {
            line_rate_hz: rate,
            ..base.clone()
        };
        let results = scenario
            .run(&methods)
            .with_context(|| format!("at {rate} lines/s"))?;
        emit(&report::method_rows(
            scenario.line()?.line_rate_hz(),
            &results,
        ))?;
        runs.push((scenario, results));
    }
    // DESIGN §6: drift at 10 lines/s.
    let drift_scenario = Scenario {
        line_rate_hz: 10.0,
        ..base.clone()
    };
    let drift = drift_scenario.drift(30.0).context("drift scenario")?;
    emit(&report::drift_rows(10.0, &drift))?;
    if !args.no_timing {
        let speed = report::timing::closed_loop_speed(&base, 20.0)?;
        let (cold, warm) = report::timing::fit_time_ms(&base, 200)?;
        let timing = |what: &str, value: f64, unit: &str| Row::Timing {
            what: what.into(),
            value,
            unit: unit.into(),
        };
        emit(&[
            timing("closed_loop_simulation_speed", speed, "x_real_time"),
            timing("fit_time_warm", warm, "ms"),
            timing("fit_time_cold", cold, "ms"),
        ])?;
    }
    if let Some(dir) = &args.plots {
        let written = report::plots::write_all(dir, &base, &runs)?;
        for p in written {
            eprintln!("wrote {}", p.display());
        }
    }
    Ok(())
}

fn plant(args: PlantArgs) -> Result<()> {
    let mut params = load_params(args.params.as_deref())?;
    if args.no_drift {
        params.drift.enabled = false;
    }
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(&args.drive)
        .with_context(|| format!("opening {}", args.drive.display()))?;
    let headers = reader.headers()?.clone();
    let col = |name: &str| {
        headers.iter().position(|h| h == name).with_context(|| {
            format!(
                "{}: no column `{name}` (the header must name t_s and drive_v)",
                args.drive.display()
            )
        })
    };
    let (ti, vi) = (col("t_s")?, col("drive_v")?);
    let mut waveform: Vec<(f64, f64)> = Vec::new();
    for (i, record) in reader.records().enumerate() {
        let line = i + 2;
        let record = record.with_context(|| format!("{} line {line}", args.drive.display()))?;
        let field = |idx: usize, name: &str| -> Result<f64> {
            let text = record.get(idx).unwrap_or("");
            let v: f64 = text
                .parse()
                .with_context(|| format!("line {line}: {name} `{text}` is not a number"))?;
            if !v.is_finite() {
                bail!("line {line}: {name} is not finite");
            }
            Ok(v)
        };
        let (t, v) = (field(ti, "t_s")?, field(vi, "drive_v")?);
        if let Some(&(prev, _)) = waveform.last() {
            if t <= prev {
                bail!("line {line}: t_s {t} does not increase (previous {prev})");
            }
        }
        waveform.push((t, v));
    }
    if waveform.is_empty() {
        bail!("{}: no rows", args.drive.display());
    }
    let mut rig = Rig::new(&params, args.seed)?;
    rig.set_sensor(false);
    let (min_v, max_v) = rig.model.drive_limits_v();
    let dt = params.dt_s();
    let (t0, t_end) = (waveform[0].0, waveform[waveform.len() - 1].0);
    let samples = ((t_end - t0) / dt).floor() as usize + 1;
    let out: Box<dyn std::io::Write> = match &args.out {
        Some(p) => {
            Box::new(std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?)
        }
        None => Box::new(std::io::stdout().lock()),
    };
    let mut writer = csv::Writer::from_writer(std::io::BufWriter::new(out));
    writer.write_record(["t_s", "drive_v", "x_um", "h_um"])?;
    let (mut row, mut clamped) = (0usize, 0usize);
    for k in 0..samples {
        let t = t0 + k as f64 * dt;
        while row + 1 < waveform.len() && waveform[row + 1].0 <= t + 1e-12 * dt.max(t.abs()) {
            row += 1;
        }
        let v = waveform[row].1;
        if !(min_v..=max_v).contains(&v) {
            clamped += 1;
        }
        let x = rig.model.true_um();
        let h = rig.model.plant().h_um();
        writer.write_record(&[
            format!("{t:.9}"),
            format!("{v}"),
            format!("{x:.6}"),
            format!("{h:.6}"),
        ])?;
        rig.step(v, None);
    }
    writer.flush()?;
    if clamped > 0 {
        eprintln!(
            "postfit-sim: warning: {clamped} of {samples} samples were outside the drive limits {min_v}..{max_v} V and were clamped"
        );
    }
    Ok(())
}
