//! `postfit-sim fig5`: the paper's Fig. 5 taken through the daemon — the same grating
//! imaged in the three drive modes, side by side, with their figures.
//!
//! Starts the real daemon ([`postfit::daemon::run`]) in-process on 127.0.0.1:0 with the
//! virtual clock and its data directory under `--out` (so the frames' GSF files are
//! there to open in Gwyddion), and takes one frame per mode with StartFrame's
//! `drive_mode` override: open loop, closed loop, postfit. The Fig. 5 setting:
//!
//! - the default scanner and scan (18 µm at 4 lines/s, centred in the stroke), at
//!   2048 × 256 pixels: 8.8 nm a pixel across, so the fine features are resolved; in
//!   y at [`Y_OFFSET_UM`], over the same rows of the grating as the figures taken
//!   before the y offset existed (when y was centred on the x offset, 14.1 µm);
//! - a grating whose fine ridges are 50 nm wide every 150 nm on 1.5 µm squares: finer
//!   than the high-gain loop's ≈ 30 nm of jitter can keep sharp (the default ridges,
//!   80 nm every 300 nm, lose less of their contrast to it).
//!
//! Writes `fig5.png` (each mode's trace image, and below it a square zoom onto one
//! square's top near the right edge, where the open-loop distortion is largest; each
//! with axes in µm, a scale bar, and the colour bars at the right) and `fig5.json`
//! (the rows), and returns the rows for the table.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use plotters::prelude::*;
use serde::Serialize;
use tokio_util::sync::CancellationToken;
use tonic::transport::Channel;

use postfit::config::{RawSettings, Settings};
use postfit::device::ClockKind;
use postfit_proto as pb;
use postfit_proto::scanner_service_client::ScannerServiceClient;

/// The Fig. 5 sample's fine ridges: period, µm.
pub const FINE_PITCH_UM: f64 = 0.15;
/// The Fig. 5 sample's fine ridges: width, µm.
pub const FINE_WIDTH_UM: f64 = 0.05;

/// The figure's y offset, µm: −0.9 µm is 14.1 µm less five grating periods (3 µm),
/// so the image covers the rows of squares the figure always had (y was centred on the
/// x offset before `scan.y_offset_um` existed), inside the y stroke (≈ ±10 µm).
pub const Y_OFFSET_UM: f64 = -0.9;

/// What to take.
#[derive(Debug, Clone)]
pub struct Fig5Config {
    /// Where the picture, the rows and the daemon's data directory go.
    pub out: PathBuf,
    /// Pixels per line.
    pub pixels: u32,
    /// Lines per frame.
    pub lines: u32,
    /// Seed of the simulator's noise and drift.
    pub seed: u64,
}

/// One mode's frame and figures (a row of the table and of `fig5.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fig5Row {
    /// `open_loop`, `closed_loop` or `postfit`.
    pub mode: String,
    /// The frame's id (its files are under `<out>/data/frames/<id>/`).
    pub frame_id: String,
    /// RMS true position error, % of the range.
    pub rms_error_pct: f64,
    /// Largest true position error, % of the range.
    pub max_error_pct: f64,
    /// Random (line-to-line) motion, nm RMS.
    pub noise_rms_nm: f64,
    /// RMS height error against the ideal image, nm.
    pub height_rms_error_nm: f64,
    /// Fine-feature contrast over the ideal's (1 = as sharp).
    pub fine_contrast_ratio: f64,
    /// The worst line's monitored tracking error, % (NaN when not monitored).
    pub monitored_worst_pct: f64,
    /// Device time of the frame, prescan included, s.
    pub device_s: f64,
    /// The frame's warnings.
    pub warnings: Vec<String>,
}

/// A frame with its pixels, for the picture.
struct Taken {
    row: Fig5Row,
    frame: pb::Frame,
}

/// The modes, in the paper's order: (a) regular scan, (b) high-gain feedback, (c)
/// postfitting.
const MODES: [(pb::DriveMode, &str, &str); 3] = [
    (pb::DriveMode::OpenLoop, "open_loop", "(a) open loop"),
    (pb::DriveMode::ClosedLoop, "closed_loop", "(b) closed loop"),
    (pb::DriveMode::Postfit, "postfit", "(c) postfit"),
];

/// Takes the three frames and draws the figure.
///
/// # Errors
/// A daemon that does not start, a frame that fails, a picture that cannot be written.
pub async fn run(config: &Fig5Config, progress: &dyn Fn(&str)) -> Result<Vec<Fig5Row>> {
    std::fs::create_dir_all(&config.out)
        .with_context(|| format!("creating {}", config.out.display()))?;
    let data_dir = config.out.join("data");
    let mut raw = RawSettings::default();
    raw.server.listen = "127.0.0.1:0".into();
    raw.metrics.enabled = false;
    raw.device.clock = ClockKind::Virtual;
    raw.device.seed = config.seed;
    raw.storage.data_dir = data_dir.clone();
    raw.scan.pixels = config.pixels;
    raw.scan.lines = config.lines;
    raw.scan.y_offset_um = Y_OFFSET_UM;
    raw.simulator.grating.fine_pitch_um = FINE_PITCH_UM;
    raw.simulator.grating.fine_width_um = FINE_WIDTH_UM;
    let settings = Settings::validate(raw).map_err(|e| anyhow!("settings: {e}"))?;
    let listener = tokio::net::TcpListener::bind(settings.listen)
        .await
        .context("binding 127.0.0.1:0")?;
    let addr = listener.local_addr()?;
    let shutdown = CancellationToken::new();
    let daemon = tokio::spawn(postfit::daemon::run(
        settings,
        listener,
        shutdown.clone(),
        |_: &postfit::daemon::Serving| {},
    ));
    let taken = take(addr, progress).await;
    shutdown.cancel();
    let stopped = tokio::time::timeout(Duration::from_secs(60), daemon)
        .await
        .context("the daemon did not stop within 60 s")?
        .context("the daemon's task")?;
    stopped.map_err(|e| anyhow!("the daemon: {e}"))?;
    let taken = taken?;
    let png = config.out.join("fig5.png");
    draw(&png, &taken).map_err(|e| anyhow!("drawing {}: {e}", png.display()))?;
    let rows: Vec<Fig5Row> = taken.into_iter().map(|t| t.row).collect();
    let json = config.out.join("fig5.json");
    std::fs::write(&json, serde_json::to_string_pretty(&rows)?)
        .with_context(|| format!("writing {}", json.display()))?;
    progress(&format!("wrote {} and {}", png.display(), json.display()));
    Ok(rows)
}

/// The three frames, on the running daemon at `addr`.
async fn take(addr: std::net::SocketAddr, progress: &dyn Fn(&str)) -> Result<Vec<Taken>> {
    let channel = Channel::from_shared(format!("http://{addr}"))?
        .connect()
        .await
        .context("connecting to the daemon")?;
    let mut client = ScannerServiceClient::new(channel)
        .max_decoding_message_size(postfit_proto::MAX_MESSAGE_BYTES);
    let mut taken = Vec::new();
    for (mode, name, _) in MODES {
        progress(&format!("frame in {name} mode"));
        let mut events = client
            .watch_status(pb::WatchStatusRequest {})
            .await?
            .into_inner();
        let job = client
            .start_frame(pb::StartFrameRequest {
                drive_mode: mode as i32,
                ..Default::default()
            })
            .await?
            .into_inner();
        let ended = loop {
            let event = events
                .message()
                .await?
                .context("the status stream ended before the frame did")?;
            if event.kind == pb::EventKind::JobEnded as i32
                && let Some(j) = event.status.and_then(|s| s.job)
                && j.id == job.id
            {
                break j;
            }
        };
        if ended.state != pb::JobState::Done as i32 {
            bail!("the {name} frame ended {}: {}", ended.state, ended.error);
        }
        let frame = client
            .get_frame(pb::GetFrameRequest {
                id: ended.frame_id.clone(),
                include_pixels: true,
            })
            .await?
            .into_inner();
        let truth = frame
            .truth
            .context("the simulator's frame has no truth metrics")?;
        taken.push(Taken {
            row: Fig5Row {
                mode: name.into(),
                frame_id: frame.id.clone(),
                rms_error_pct: truth.rms_error_pct,
                max_error_pct: truth.max_error_pct,
                noise_rms_nm: truth.noise_rms_nm,
                height_rms_error_nm: truth.height_rms_error_nm.unwrap_or(f64::NAN),
                fine_contrast_ratio: truth.fine_contrast_ratio.unwrap_or(f64::NAN),
                monitored_worst_pct: frame
                    .monitor_error_pct
                    .iter()
                    .copied()
                    .filter(|e| e.is_finite())
                    .reduce(f64::max)
                    .unwrap_or(f64::NAN),
                device_s: frame.duration_s,
                warnings: frame.warnings.clone(),
            },
            frame,
        });
    }
    Ok(taken)
}

/// The table, with the paper's expectations beside the figures.
pub fn render_text(rows: &[Fig5Row]) -> String {
    let mut out = String::from(
        "mode          RMS %   max %   noise nm   height err nm   fine contrast   monitored worst %\n",
    );
    for r in rows {
        out.push_str(&format!(
            "{:<12} {:>6.3} {:>7.3} {:>10.2} {:>15.2} {:>15.3} {:>19.3}\n",
            r.mode,
            r.rms_error_pct,
            r.max_error_pct,
            r.noise_rms_nm,
            r.height_rms_error_nm,
            r.fine_contrast_ratio,
            r.monitored_worst_pct
        ));
    }
    let by = |mode: &str| rows.iter().find(|r| r.mode == mode);
    if let (Some(open), Some(closed), Some(postfit)) =
        (by("open_loop"), by("closed_loop"), by("postfit"))
    {
        let mark = |ok: bool| if ok { "met" } else { "MISSED" };
        out.push_str("\nagainst the paper's Fig. 5\n");
        out.push_str(&format!(
            "  {:<7} open loop distorted: max error {:.2} % (≥ 5 %)\n",
            mark(open.max_error_pct >= 5.0),
            open.max_error_pct
        ));
        out.push_str(&format!(
            "  {:<7} closed loop undistorted: RMS {:.3} % (≤ 0.5 %)\n",
            mark(closed.rms_error_pct <= 0.5),
            closed.rms_error_pct
        ));
        out.push_str(&format!(
            "  {:<7} closed loop noisy: {:.1}× postfit's noise (≥ 30×)\n",
            mark(closed.noise_rms_nm >= 30.0 * postfit.noise_rms_nm),
            closed.noise_rms_nm / postfit.noise_rms_nm
        ));
        out.push_str(&format!(
            "  {:<7} closed loop blurred: fine contrast {:.3} against postfit's {:.3}\n",
            mark(closed.fine_contrast_ratio < postfit.fine_contrast_ratio - 0.1),
            closed.fine_contrast_ratio,
            postfit.fine_contrast_ratio
        ));
        out.push_str(&format!(
            "  {:<7} postfit undistorted and sharp: RMS {:.3} % (≤ 0.5 %), noise {:.2} nm (≤ 1 nm)\n",
            mark(postfit.rms_error_pct <= 0.5 && postfit.noise_rms_nm <= 1.0),
            postfit.rms_error_pct,
            postfit.noise_rms_nm
        ));
    }
    out
}

/// The whole images' colour scale, µm: the grating's floor to just above its top.
const WHOLE_UM: (f64, f64) = (0.0, 0.115);
/// The zooms' colour scale, µm: the squares' tops, so that the ridges show.
const ZOOM_UM: (f64, f64) = (0.095, 0.115);
/// The zoom: one square's top near the right edge, where the open-loop distortion is
/// largest, 1.5 × 1.5 µm (x, then y).
const ZOOM_X_UM: (f64, f64) = (18.0, 19.5);
const ZOOM_Y_UM: (f64, f64) = (3.0, 4.5);

/// A tick label: at most three decimals, trailing zeros dropped.
fn tick(v: &f64) -> String {
    let text = format!("{v:.3}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    if text == "-0" {
        "0".into()
    } else {
        text.into()
    }
}

/// Side by side: each mode's trace image (top) and the zoom onto one square's top
/// (below), each with axes in µm, a scale bar, and the colour bars of both scales at
/// the right. y grows upward (line 0, the lowest y, at the bottom), as on the axes.
fn draw(path: &Path, taken: &[Taken]) -> Result<(), Box<dyn std::error::Error>> {
    // Plot areas, px: the whole image and the zoom are square.
    const IMAGE: u32 = 512;
    const ZOOM: u32 = 300;
    const Y_AXIS: u32 = 58;
    const X_AXIS: u32 = 46;
    const GAP: u32 = 28;
    const HEAD: u32 = 56;
    const BAR_COLUMN: u32 = 150;
    const FOOT: u32 = 40;
    let column = Y_AXIS + IMAGE + GAP;
    let width = 12 + taken.len() as u32 * column + BAR_COLUMN;
    let zoom_head = HEAD + IMAGE + X_AXIS + 24;
    let height = zoom_head + 26 + ZOOM + X_AXIS + FOOT;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE)?;
    let style = TextStyle::from(("sans-serif", 17).into_font());
    let small = TextStyle::from(("sans-serif", 14).into_font());
    let label_font = ("sans-serif", 14);
    // One image of a frame's trace in a square chart over `x` × `y` µm, coloured over
    // `scale` µm, with ticked axes and a scale bar of `bar_um`.
    let image = |area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
                 f: &pb::Frame,
                 x: (f64, f64),
                 y: (f64, f64),
                 scale: (f64, f64),
                 bar_um: f64|
     -> Result<(), Box<dyn std::error::Error>> {
        let (pixels, lines) = (f.pixels as usize, f.lines as usize);
        let s = f.settings.unwrap_or_default();
        let range = s.range_um.unwrap_or(18.0);
        let (fx0, fy0) = (
            s.offset_um.unwrap_or(0.0) - range / 2.0,
            s.y_offset_um.unwrap_or(0.0) - range / 2.0,
        );
        let mut chart = ChartBuilder::on(area)
            .x_label_area_size(X_AXIS)
            .y_label_area_size(Y_AXIS)
            .build_cartesian_2d(x.0..x.1, y.0..y.1)?;
        let plot = chart.plotting_area().strip_coord_spec();
        let (w, h) = plot.dim_in_pixel();
        for py in 0..h {
            // Row py from the top: y falls from y.1 to y.0.
            let yv = y.1 - (y.1 - y.0) * (py as f64 + 0.5) / h as f64;
            let line = ((yv - fy0) / range * lines as f64).floor();
            for px in 0..w {
                let xv = x.0 + (x.1 - x.0) * (px as f64 + 0.5) / w as f64;
                let pixel = ((xv - fx0) / range * pixels as f64).floor();
                let inside =
                    (0.0..lines as f64).contains(&line) && (0.0..pixels as f64).contains(&pixel);
                let colour = if inside {
                    let h = f.trace_um[line as usize * pixels + pixel as usize];
                    ViridisRGB::get_color(((h - scale.0) / (scale.1 - scale.0)).clamp(0.0, 1.0))
                } else {
                    RGBColor(220, 220, 220)
                };
                plot.draw_pixel((px as i32, py as i32), &colour)?;
            }
        }
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("x (µm)")
            .y_desc("y (µm)")
            .label_style(label_font)
            .axis_desc_style(label_font)
            .x_labels(7)
            .y_labels(7)
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .draw()?;
        // The scale bar: white with a black edge, lower left, its length above it.
        let (sx, sy) = (x.0 + 0.06 * (x.1 - x.0), y.0 + 0.06 * (y.1 - y.0));
        let thick = 0.015 * (y.1 - y.0);
        chart.draw_series(std::iter::once(Rectangle::new(
            [(sx, sy), (sx + bar_um, sy + thick)],
            WHITE.filled(),
        )))?;
        chart.draw_series(std::iter::once(Rectangle::new(
            [(sx, sy), (sx + bar_um, sy + thick)],
            BLACK.stroke_width(1),
        )))?;
        let text = if bar_um >= 1.0 {
            format!("{} µm", tick(&bar_um))
        } else {
            format!("{} nm", tick(&(bar_um * 1e3)))
        };
        chart.draw_series(std::iter::once(Text::new(
            text,
            (sx, sy + thick),
            TextStyle::from(("sans-serif", 15).into_font())
                .color(&WHITE)
                .pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Left,
                    plotters::style::text_anchor::VPos::Bottom,
                )),
        )))?;
        Ok(())
    };
    for (n, t) in taken.iter().enumerate() {
        let f = &t.frame;
        let s = f.settings.unwrap_or_default();
        let range = s.range_um.unwrap_or(18.0);
        let (x0, y0) = (
            s.offset_um.unwrap_or(0.0) - range / 2.0,
            s.y_offset_um.unwrap_or(0.0) - range / 2.0,
        );
        let left = 12 + n as u32 * column;
        root.draw_text(MODES[n].2, &style, (left as i32, 6))?;
        root.draw_text(
            &format!(
                "RMS {:.2} %, max {:.2} %, noise {:.1} nm, contrast {:.2}",
                t.row.rms_error_pct,
                t.row.max_error_pct,
                t.row.noise_rms_nm,
                t.row.fine_contrast_ratio
            ),
            &small,
            (left as i32, 28),
        )?;
        let whole = root
            .clone()
            .shrink((left, HEAD), (Y_AXIS + IMAGE, IMAGE + X_AXIS));
        image(&whole, f, (x0, x0 + range), (y0, y0 + range), WHOLE_UM, 5.0)?;
        root.draw_text(
            &format!(
                "zoom: one square's top, {}–{} × {}–{} µm",
                ZOOM_X_UM.0, ZOOM_X_UM.1, ZOOM_Y_UM.0, ZOOM_Y_UM.1
            ),
            &small,
            (left as i32, zoom_head as i32),
        )?;
        let zoom = root
            .clone()
            .shrink((left, zoom_head + 26), (Y_AXIS + ZOOM, ZOOM + X_AXIS));
        image(&zoom, f, ZOOM_X_UM, ZOOM_Y_UM, ZOOM_UM, 0.5)?;
    }
    // The colour bars, beside the images they colour: the bar in the left third,
    // ticks and their heights in nm to its right.
    let bars = 12 + taken.len() as u32 * column;
    for (top, size, scale, step) in [
        (HEAD, IMAGE, WHOLE_UM, 20.0),
        (zoom_head + 26, ZOOM, ZOOM_UM, 5.0),
    ] {
        root.draw_text("height (nm)", &small, (bars as i32, top as i32 - 18))?;
        let area = root.clone().shrink((bars, top), (BAR_COLUMN - 20, size));
        let nm = (scale.0 * 1e3, scale.1 * 1e3);
        let chart = ChartBuilder::on(&area).build_cartesian_2d(0.0..1.0, nm.0..nm.1)?;
        let steps = 200;
        let plot = chart.plotting_area();
        plot.draw(&Rectangle::new(
            [(0.0, nm.0), (0.25, nm.1)],
            BLACK.stroke_width(1),
        ))?;
        for k in 0..steps {
            let (a, b) = (k as f64 / steps as f64, (k + 1) as f64 / steps as f64);
            let v = |u: f64| nm.0 + (nm.1 - nm.0) * u;
            plot.draw(&Rectangle::new(
                [(0.0, v(a)), (0.25, v(b))],
                ViridisRGB::get_color((a + b) / 2.0).filled(),
            ))?;
        }
        let mut v = (nm.0 / step).ceil() * step;
        while v <= nm.1 + 1e-9 {
            plot.draw(&PathElement::new(
                [(0.25, v), (0.32, v)],
                BLACK.stroke_width(1),
            ))?;
            plot.draw(&Text::new(
                tick(&v),
                (0.36, v),
                TextStyle::from(label_font.into_font()).pos(
                    plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Left,
                        plotters::style::text_anchor::VPos::Center,
                    ),
                ),
            ))?;
            v += step;
        }
    }
    if let Some(first) = taken.first() {
        let f = &first.frame;
        root.draw_text(
            &format!(
                "postfit-sim fig5: trace images of one grating through the daemon, {} µm, {} × {} at {} lines/s, virtual clock",
                f.settings.unwrap_or_default().range_um.unwrap_or(0.0),
                f.pixels,
                f.lines,
                f.served_line_rate_hz
            ),
            &small,
            (12, (height - 28) as i32),
        )?;
    }
    root.present()?;
    Ok(())
}
