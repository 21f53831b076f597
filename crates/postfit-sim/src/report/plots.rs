//! The paper's figures as PNG files, drawn with `plotters` from the comparison's runs.
//!
//! - `fig3_hysteresis.png` (paper Fig. 3): decaying triangular drive waves, and the
//!   hysteresis loops they give, sensor reading (grey) over true position (black), on
//!   the Bouc–Wen plant; `fig3_hysteresis_pi.png` the same on the Prandtl–Ishlinskii
//!   plant (with its creep), each with the other model's true position (red) for size;
//! - `fig4_tracking.png` (paper Fig. 4): desired (black) and true (red) path over two
//!   lines at 10 lines/s for low-gain PID, high-gain PID and postfit, each with its
//!   position error in nm beside it (at full scale a 30 nm error is invisible);
//! - `fig6_fits.png` (paper Fig. 6): the prescan's averaged controller output (red)
//!   and its polynomial fits of order 2..=5 (black), forward and backward halves;
//! - `fig6_residuals.png`: the same fits as residuals (average − fit), where the
//!   order comparison is visible: 100 V curves hide a 1 V misfit.
//!
//! Units on the axes: drive V, position µm, error nm, time ms, phase `u` of a half line.

use std::ops::Range;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use postfit_core::experiment::{
    ExperimentError, MethodResult, Scenario, Trace, decaying_triangles,
};
use postfit_core::physics::{HysteresisModel, ParamError, PlantParams, ScannerParams};
use postfit_core::postfit::fit::{MAX_ORDER, MIN_ORDER};
use postfit_core::postfit::{
    AveragedCycle, FitBasis, FitError, FitOptions, OrderChoice, Polynomial,
};

/// A figure that could not be written: which file or directory, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct PlotError {
    /// The directory that could not be created or the figure that could not be drawn.
    pub path: PathBuf,
    /// What went wrong there, for a person to read.
    pub message: String,
}

impl PlotError {
    /// Ties a drawing failure to the figure it stopped.
    fn drawing(path: &Path, e: DrawError) -> Self {
        Self {
            path: path.to_path_buf(),
            message: format!("drawing: {}", e.0),
        }
    }
}

/// Why a figure could not be drawn, before it is tied to its file by [`PlotError`].
///
/// `plotters` reports errors generic over its backend, and a figure also needs the
/// simulator and the fit; this collects them all as text, which is all a caller of
/// [`write_all`] can do with them.
#[derive(Debug)]
struct DrawError(String);

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for DrawError {
    fn from(e: DrawingAreaErrorKind<E>) -> Self {
        Self(e.to_string())
    }
}

impl From<ExperimentError> for DrawError {
    fn from(e: ExperimentError) -> Self {
        Self(e.to_string())
    }
}

impl From<ParamError> for DrawError {
    fn from(e: ParamError) -> Self {
        Self(e.to_string())
    }
}

impl From<FitError> for DrawError {
    fn from(e: FitError) -> Self {
        Self(e.to_string())
    }
}

/// A PNG being drawn.
type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// One panel with linear axes.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Font family of every text (fontconfig picks the installed sans-serif).
const FONT: &str = "sans-serif";
/// Figure title size, px.
const TITLE_PX: u32 = 30;
/// Panel caption size, px.
const CAPTION_PX: u32 = 22;
/// Axis description size, px.
const DESC_PX: u32 = 20;
/// Tick label and legend size, px.
const LABEL_PX: u32 = 18;
/// Measured or raw data, drawn under the model (the paper's grey).
const GREY: RGBColor = RGBColor(175, 175, 175);
/// Actual path and prescan output (the paper's red).
const DATA_RED: RGBColor = RGBColor(210, 30, 30);
/// Fig. 3: the other hysteresis model's loops, drawn for size under this one's.
const REFERENCE_RED: RGBColor = RGBColor(235, 110, 110);
/// The zero line of error and residual panels.
const ZERO_LINE: RGBColor = RGBColor(110, 110, 110);

/// Fig. 3: triangles falling from full drive in this many steps…
const FIG3_CYCLES: usize = 6;
/// …each lasting this long, s.
const FIG3_PERIOD_S: f64 = 0.1;
/// Fig. 3 draws every n-th sample (60 000 samples per curve otherwise).
const FIG3_DECIMATE: usize = 10;
/// Fig. 4: the paper's line rate, lines/s.
const FIG4_RATE_HZ: f64 = 10.0;
/// Fig. 4: lines shown.
const FIG4_LINES: usize = 2;
/// Fig. 6: the paper's imaging line rate, lines/s.
const FIG6_RATE_HZ: f64 = 4.0;
/// Fig. 6 residuals: the moving average that shows the misfit under the noise, as a
/// fraction of the half line.
const RESIDUAL_SMOOTHING: f64 = 0.01;

/// What a panel shows and over which ranges.
struct Axes<'s> {
    /// Caption above the panel.
    caption: &'s str,
    /// Horizontal range, in data units.
    x: Range<f64>,
    /// Vertical range, in data units.
    y: Range<f64>,
    /// Horizontal axis description, with its unit.
    x_desc: &'s str,
    /// Vertical axis description, with its unit.
    y_desc: &'s str,
}

/// Writes the figures into `dir` (created if missing) and returns the files written.
///
/// Fig. 3 is simulated afresh, once per hysteresis model: the model `base` selects
/// with `base`'s parameters, the other with its preset plant
/// ([`PlantParams::preset`], what `postfit-sim params --hysteresis …` prints) and
/// `base`'s sensor, drift and sample rate. Fig. 4 uses the run at 10 lines/s (else the
/// fastest) and Fig. 6 the run at 4 lines/s (else the first). A figure whose data are
/// missing from `runs` (no run, no postfit method) is left out.
///
/// # Errors
/// A [`PlotError`] naming the directory that cannot be created, or the figure that
/// cannot be written (a font that cannot be loaded, a file that cannot be written, a
/// scenario that cannot be simulated or fitted). Figures before it are written.
pub fn write_all(
    dir: &Path,
    base: &Scenario,
    runs: &[(Scenario, Vec<MethodResult>)],
) -> Result<Vec<PathBuf>, PlotError> {
    std::fs::create_dir_all(dir).map_err(|e| PlotError {
        path: dir.to_path_buf(),
        message: format!("creating the directory: {e}"),
    })?;
    let mut written = Vec::new();

    let models = [
        (HysteresisModel::BoucWen, "fig3_hysteresis.png"),
        (HysteresisModel::PrandtlIshlinskii, "fig3_hysteresis_pi.png"),
    ];
    let mut loops = Vec::with_capacity(models.len());
    for (model, file) in models {
        let path = dir.join(file);
        let params = fig3_params(base, model);
        let trace = fig3_trace(&params, base.seed).map_err(|e| PlotError::drawing(&path, e))?;
        loops.push((path, params, trace));
    }
    for (k, (path, params, trace)) in loops.iter().enumerate() {
        let (_, other_params, other) = &loops[1 - k];
        let reference = (model_label(&other_params.plant), other);
        fig3_hysteresis(path, params, trace, reference).map_err(|e| PlotError::drawing(path, e))?;
        written.push(path.clone());
    }

    let tracking_run = runs
        .iter()
        .find(|(s, _)| s.line_rate_hz == FIG4_RATE_HZ)
        .or_else(|| {
            runs.iter()
                .max_by(|a, b| a.0.line_rate_hz.total_cmp(&b.0.line_rate_hz))
        });
    if let Some((scenario, results)) = tracking_run {
        let path = dir.join("fig4_tracking.png");
        if fig4_tracking(&path, scenario, results).map_err(|e| PlotError::drawing(&path, e))? {
            written.push(path);
        }
    }

    let fit_run = runs
        .iter()
        .find(|(s, _)| s.line_rate_hz == FIG6_RATE_HZ)
        .or_else(|| runs.first());
    let prescan = fit_run.and_then(|(s, results)| {
        results
            .iter()
            .find_map(|r| r.prescan.as_ref())
            .map(|p| (s, p))
    });
    if let Some((scenario, average)) = prescan {
        let path = dir.join("fig6_fits.png");
        let fits = fits_by_order(average).map_err(|e| PlotError::drawing(&path, e))?;
        let rate = scenario
            .line()
            .map_err(|e| PlotError::drawing(&path, e.into()))?
            .line_rate_hz();
        fig6_fits(&path, rate, average, &fits, false).map_err(|e| PlotError::drawing(&path, e))?;
        written.push(path);
        let path = dir.join("fig6_residuals.png");
        fig6_fits(&path, rate, average, &fits, true).map_err(|e| PlotError::drawing(&path, e))?;
        written.push(path);
    }
    Ok(written)
}

/// Sets up one panel: caption, ranges, mesh, axis descriptions, fonts.
fn chart<'a, 'b>(area: &'a Area<'b>, axes: &Axes) -> Result<Chart<'a, 'b>, DrawError> {
    let mut chart = ChartBuilder::on(area)
        .caption(axes.caption, (FONT, CAPTION_PX))
        .margin(12)
        .margin_right(36)
        .x_label_area_size(60)
        .y_label_area_size(90)
        .build_cartesian_2d(axes.x.clone(), axes.y.clone())?;
    chart
        .configure_mesh()
        .light_line_style(WHITE)
        .bold_line_style(BLACK.mix(0.12))
        .x_desc(axes.x_desc)
        .y_desc(axes.y_desc)
        .label_style((FONT, LABEL_PX))
        .axis_desc_style((FONT, DESC_PX))
        .x_labels(8)
        .y_labels(7)
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .draw()?;
    Ok(chart)
}

/// A tick label: at most three decimals, trailing zeros dropped (`150`, `-0.5`).
fn tick(v: &f64) -> String {
    let text = format!("{v:.3}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    if text == "-0" {
        "0".into()
    } else {
        text.into()
    }
}

/// Draws one curve, with an entry in the legend when `label` is given, drawn in the
/// curve's own colour and width.
fn curve(
    chart: &mut Chart,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    width: u32,
    label: Option<&str>,
) -> Result<(), DrawError> {
    let style = color.stroke_width(width);
    let series = chart.draw_series(LineSeries::new(points, style))?;
    if let Some(label) = label {
        series
            .label(label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 24, y)], style));
    }
    Ok(())
}

/// Draws the legend in `position`.
fn legend<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    position: SeriesLabelPosition,
) -> Result<(), DrawError> {
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FONT, LABEL_PX))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .draw()?;
    Ok(())
}

/// The range of `values` widened by `pad` of its span on each side.
fn span(values: impl IntoIterator<Item = f64>, pad: f64) -> Range<f64> {
    let (lo, hi) = values
        .into_iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return 0.0..1.0;
    }
    let margin = ((hi - lo) * pad).max(1e-9);
    lo - margin..hi + margin
}

/// A new white canvas of `size` px at `path`, with `title` on top; returns the area
/// under the title.
fn canvas<'a>(path: &'a Path, size: (u32, u32), title: &str) -> Result<Area<'a>, DrawError> {
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE)?;
    Ok(root.titled(title, (FONT, TITLE_PX))?)
}

/// The scanner Fig. 3 is drawn on for `model`: `base`'s own when it selects that
/// model, else `base` with that model's preset plant.
fn fig3_params(base: &Scenario, model: HysteresisModel) -> ScannerParams {
    if base.scanner.plant.hysteresis == model {
        base.scanner.clone()
    } else {
        ScannerParams {
            plant: PlantParams::preset(model),
            ..base.scanner.clone()
        }
    }
}

/// The decaying triangles of Fig. 3 played on `params`, from full drive.
fn fig3_trace(params: &ScannerParams, seed: u64) -> Result<Trace, DrawError> {
    let peak_v = params.plant.drive_max_v;
    Ok(decaying_triangles(
        params,
        seed,
        peak_v,
        FIG3_CYCLES,
        FIG3_PERIOD_S,
    )?)
}

/// The plant's hysteresis (and creep) for a title or legend.
fn model_label(plant: &PlantParams) -> String {
    let name = match plant.hysteresis {
        HysteresisModel::BoucWen => "Bouc–Wen",
        HysteresisModel::PrandtlIshlinskii => "Prandtl–Ishlinskii",
    };
    if plant.creep_gamma > 0.0 {
        format!("{name} + creep {:.1} %/decade", plant.creep_gamma * 100.0)
    } else {
        name.to_string()
    }
}

/// Paper Fig. 3: (a) the decaying triangles, (b) the hysteresis loops of `trace`,
/// played on `params`, over the other model's true position `reference` (its label
/// and trace, the same drive).
fn fig3_hysteresis(
    path: &Path,
    params: &ScannerParams,
    trace: &Trace,
    reference: (String, &Trace),
) -> Result<(), DrawError> {
    let peak_v = params.plant.drive_max_v;
    let ms_per_sample = 1e3 / params.sample_rate_hz;
    let noise_nm = params.sensor.noise_um * 1e3;

    let root = canvas(
        path,
        (1700, 950),
        &format!(
            "Fig. 3 — hysteresis of the simulated x-scanner: {} (open loop, sensor on)",
            model_label(&params.plant)
        ),
    )?;
    let (left, right) = root.split_horizontally(720);

    let drive: Vec<(f64, f64)> = trace
        .drive_v
        .iter()
        .enumerate()
        .step_by(FIG3_DECIMATE)
        .map(|(k, &v)| (k as f64 * ms_per_sample, v))
        .collect();
    let mut a = chart(
        &left,
        &Axes {
            caption: &format!(
                "(a) {FIG3_CYCLES} triangles of {:.0} ms, decaying from {peak_v:.0} V",
                FIG3_PERIOD_S * 1e3
            ),
            x: 0.0..trace.drive_v.len() as f64 * ms_per_sample,
            y: span(trace.drive_v.iter().copied(), 0.04),
            x_desc: "time (ms)",
            y_desc: "drive (V)",
        },
    )?;
    curve(&mut a, drive, BLACK, 2, None)?;

    let loop_of = |drive: &[f64], positions: &[f64]| -> Vec<(f64, f64)> {
        drive
            .iter()
            .zip(positions)
            .step_by(FIG3_DECIMATE)
            .map(|(&v, &x)| (v, x))
            .collect()
    };
    let mut b = chart(
        &right,
        &Axes {
            caption: "(b) hysteresis loops",
            x: span(trace.drive_v.iter().copied(), 0.04),
            y: span(
                trace.sensor_um.iter().chain(&reference.1.true_um).copied(),
                0.04,
            ),
            x_desc: "drive (V)",
            y_desc: "position (µm)",
        },
    )?;
    curve(
        &mut b,
        loop_of(&trace.drive_v, &trace.sensor_um),
        GREY,
        3,
        Some(&format!("sensor reading (σ = {noise_nm:.0} nm)")),
    )?;
    curve(
        &mut b,
        loop_of(&reference.1.drive_v, &reference.1.true_um),
        REFERENCE_RED,
        // 2 px: a 1 px line of many short segments reads as dotted against the
        // legend's solid stroke.
        2,
        Some(&format!("{}: true position, for size", reference.0)),
    )?;
    curve(
        &mut b,
        loop_of(&trace.drive_v, &trace.true_um),
        BLACK,
        1,
        Some("true position (model)"),
    )?;
    legend(&mut b, SeriesLabelPosition::UpperLeft)?;
    root.present()?;
    Ok(())
}

/// One tracking panel's data: caption and the true path against the reference.
struct Tracking {
    /// Panel tag, `(a)` ….
    tag: &'static str,
    /// Caption with the method and its figures.
    caption: String,
    /// Reference path, (ms, µm).
    desired: Vec<(f64, f64)>,
    /// True path, (ms, µm).
    actual: Vec<(f64, f64)>,
    /// True − reference, (ms, nm).
    error: Vec<(f64, f64)>,
}

/// Paper Fig. 4: tracking by low-gain PID, high-gain PID and postfit. Returns false
/// (nothing written) when none of those methods is in `results`.
fn fig4_tracking(
    path: &Path,
    scenario: &Scenario,
    results: &[MethodResult],
) -> Result<bool, DrawError> {
    const PANELS: [(&str, &str); 4] = [
        ("pid_low", "low-gain PID"),
        ("pid_high", "high-gain PID"),
        ("postfit_order4", "postfit, order 4"),
        ("postfit_refined", "postfit, refined"),
    ];
    let line = scenario.line()?;
    let ms_per_sample = 1e3 / line.sample_rate_hz();
    let shown = (FIG4_LINES * line.samples()).min(
        results
            .iter()
            .map(|r| r.trace.true_um.len())
            .min()
            .unwrap_or(0),
    );
    let panels: Vec<Tracking> = PANELS
        .iter()
        .filter_map(|(name, title)| {
            let r = results.iter().find(|r| r.method.name() == *name)?;
            Some((title, r))
        })
        .zip(["(a)", "(b)", "(c)", "(d)"])
        .map(|((title, r), tag)| {
            let m = &r.metrics;
            let t = |k: usize| k as f64 * ms_per_sample;
            let x = &r.trace.true_um[..shown];
            Tracking {
                tag,
                caption: format!(
                    "{tag} {title}: RMS error {:.2} % ({:.0} nm), noise {:.1} nm",
                    m.rms_error_pct(),
                    m.rms_error_um * 1e3,
                    m.noise_rms_um * 1e3
                ),
                desired: (0..shown).map(|k| (t(k), line.reference(k))).collect(),
                actual: x.iter().enumerate().map(|(k, &x)| (t(k), x)).collect(),
                error: x
                    .iter()
                    .enumerate()
                    .map(|(k, &x)| (t(k), (x - line.reference(k)) * 1e3))
                    .collect(),
            }
        })
        .collect();
    if panels.is_empty() {
        return Ok(false);
    }

    // The low-gain PID's error is ten times the others': it gets its own scale, the
    // rest share one, so that noise is compared like with like.
    let abs_max = |p: &Tracking| p.error.iter().fold(0.0f64, |m, &(_, e)| m.max(e.abs()));
    let shared_nm = panels.iter().skip(1).map(abs_max).fold(0.0, f64::max);
    let time = 0.0..shown as f64 * ms_per_sample;
    let position = span(
        panels
            .iter()
            .flat_map(|p| p.actual.iter().chain(&p.desired).map(|&(_, x)| x)),
        0.05,
    );

    let root = canvas(
        path,
        (1800, 330 * panels.len() as u32 + 60),
        &format!(
            "Fig. 4 — tracking at {:.0} lines/s: desired path (black), true path (red), error",
            line.line_rate_hz()
        ),
    )?;
    let rows = root.split_evenly((panels.len(), 1));
    for (i, (row, p)) in rows.iter().zip(&panels).enumerate() {
        let (left, right) = row.split_horizontally(800);
        let mut pos = chart(
            &left,
            &Axes {
                caption: &p.caption,
                x: time.clone(),
                y: position.clone(),
                x_desc: "time (ms)",
                y_desc: "position (µm)",
            },
        )?;
        curve(&mut pos, p.actual.clone(), DATA_RED, 3, None)?;
        curve(&mut pos, p.desired.clone(), BLACK, 1, None)?;

        let limit = 1.1 * if i == 0 { abs_max(p) } else { shared_nm };
        let mut err = chart(
            &right,
            &Axes {
                caption: &format!("{} position error (true − desired)", p.tag),
                x: time.clone(),
                y: -limit..limit,
                x_desc: "time (ms)",
                y_desc: "error (nm)",
            },
        )?;
        curve(
            &mut err,
            vec![(time.start, 0.0), (time.end, 0.0)],
            ZERO_LINE,
            1,
            None,
        )?;
        curve(&mut err, p.error.clone(), DATA_RED, 1, None)?;
    }
    root.present()?;
    Ok(true)
}

/// One order's fit of both halves, evaluated at the samples, with its residual.
struct OrderFit {
    /// The order.
    order: usize,
    /// Fitted drive of the forward half, V, sample by sample.
    forward_v: Vec<f64>,
    /// Fitted drive of the backward half, V, sample by sample.
    backward_v: Vec<f64>,
    /// RMS residual of the forward half, V.
    forward_rms_v: f64,
    /// RMS residual of the backward half, V.
    backward_rms_v: f64,
}

/// The phase of sample `j` of a half of `len` samples.
fn phase(j: usize, len: usize) -> f64 {
    2.0 * j as f64 / len as f64 - 1.0
}

/// Fits `average` with every order 2..=5 (not value-continuous, as the paper).
fn fits_by_order(average: &AveragedCycle) -> Result<Vec<OrderFit>, DrawError> {
    let basis = FitBasis::new(average.forward.len());
    (MIN_ORDER..=MAX_ORDER)
        .map(|order| {
            let report = basis.fit(
                average,
                &FitOptions {
                    order: OrderChoice::Fixed(order),
                    continuous: false,
                    ..FitOptions::default()
                },
            )?;
            let eval = |p: &Polynomial, len: usize| -> Vec<f64> {
                (0..len).map(|j| p.eval(phase(j, len))).collect()
            };
            Ok(OrderFit {
                order,
                forward_v: eval(&report.fit.forward, average.forward.len()),
                backward_v: eval(&report.fit.backward, average.backward.len()),
                forward_rms_v: report.residual.forward_rms_v,
                backward_rms_v: report.residual.backward_rms_v,
            })
        })
        .collect()
}

/// The centred moving average of `values` over `window` samples (shorter at the ends).
fn moving_average(values: &[f64], window: usize) -> Vec<f64> {
    let half = window / 2;
    let mut prefix = Vec::with_capacity(values.len() + 1);
    prefix.push(0.0);
    for v in values {
        prefix.push(prefix.last().copied().unwrap_or(0.0) + v);
    }
    (0..values.len())
        .map(|j| {
            let lo = j.saturating_sub(half);
            let hi = (j + half + 1).min(values.len());
            (prefix[hi] - prefix[lo]) / (hi - lo) as f64
        })
        .collect()
}

/// Paper Fig. 6: the prescan average and its fits, orders 2..=5 by row, forward and
/// backward by column. With `residuals`, each cell shows average − fit instead (grey)
/// and its moving average (black), on one scale for all cells.
fn fig6_fits(
    path: &Path,
    line_rate_hz: f64,
    average: &AveragedCycle,
    fits: &[OrderFit],
    residuals: bool,
) -> Result<(), DrawError> {
    let title = if residuals {
        format!(
            "Fig. 6 residuals — prescan average − fit at {line_rate_hz:.0} lines/s: raw (grey), \
             moving average over {:.0} % of a half line (black)",
            RESIDUAL_SMOOTHING * 100.0
        )
    } else {
        format!(
            "Fig. 6 — averaged prescan controller output (red) and polynomial fit (black), \
             {line_rate_hz:.0} lines/s"
        )
    };
    let root = canvas(path, (1700, 1400), &title)?;
    let cells = root.split_evenly((fits.len(), 2));
    let residual_of = |data: &[f64], fit: &[f64]| -> Vec<f64> {
        data.iter().zip(fit).map(|(d, f)| d - f).collect()
    };
    let residual_range = span(
        fits.iter().flat_map(|f| {
            residual_of(&average.forward, &f.forward_v)
                .into_iter()
                .chain(residual_of(&average.backward, &f.backward_v))
        }),
        0.03,
    );
    let drive_range = span(
        average.forward.iter().chain(&average.backward).copied(),
        0.05,
    );
    // Row by row: (half, averaged output, fitted drive, RMS residual) of each order.
    let panels = fits.iter().flat_map(|f| {
        [
            (
                f.order,
                "forward (left to right)",
                &average.forward,
                &f.forward_v,
                f.forward_rms_v,
            ),
            (
                f.order,
                "backward (right to left)",
                &average.backward,
                &f.backward_v,
                f.backward_rms_v,
            ),
        ]
    });

    for (cell, (order, name, data, fitted, rms)) in cells.iter().zip(panels) {
        let len = data.len();
        let at_phase = |values: &[f64]| -> Vec<(f64, f64)> {
            values
                .iter()
                .enumerate()
                .map(|(j, &v)| (phase(j, len), v))
                .collect()
        };
        let caption = format!("order {order}, {name}: RMS residual {rms:.3} V");
        if residuals {
            let r = residual_of(data, fitted);
            let window = ((len as f64 * RESIDUAL_SMOOTHING).round() as usize).max(1);
            let mut c = chart(
                cell,
                &Axes {
                    caption: &caption,
                    x: -1.0..1.0,
                    y: residual_range.clone(),
                    x_desc: "phase u",
                    y_desc: "average − fit (V)",
                },
            )?;
            curve(&mut c, at_phase(&r), GREY, 1, None)?;
            curve(&mut c, vec![(-1.0, 0.0), (1.0, 0.0)], ZERO_LINE, 1, None)?;
            curve(
                &mut c,
                at_phase(&moving_average(&r, window)),
                BLACK,
                2,
                None,
            )?;
        } else {
            let mut c = chart(
                cell,
                &Axes {
                    caption: &caption,
                    x: -1.0..1.0,
                    y: drive_range.clone(),
                    x_desc: "phase u",
                    y_desc: "drive (V)",
                },
            )?;
            curve(&mut c, at_phase(data), DATA_RED, 1, None)?;
            curve(&mut c, at_phase(fitted), BLACK, 2, None)?;
        }
    }
    root.present()?;
    Ok(())
}
