//! The envelope of one drive mode as a PNG of heat maps (`plotters`): a row of panels
//! per figure (RMS error %, RMS error nm, noise nm, success, prescan overhead %), the
//! first frame on the left and the steady state on the right; in each panel the line
//! rate runs across and the range up. Every cell carries its number as text; a failed
//! frame is dark red with `FAIL`, a skipped cell light grey, crossed, with `skip`.
//! Colours are viridis on a log scale, shared by the two panels of a row.

use std::path::Path;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{Cell, Envelope, FrameRecord, Mode, Outcome, sig3};

/// Font family of every text (fontconfig picks the installed sans-serif).
const FONT: &str = "sans-serif";
/// A cell of a panel, px.
const CELL_W: i32 = 74;
/// A cell of a panel, px.
const CELL_H: i32 = 30;
/// The narrowest panel, px (its caption's width).
const MIN_PANEL_W: i32 = 640;
/// Room left of a panel's cells for the range labels, px.
const LEFT: i32 = 70;
/// Room above a panel's cells for its caption and scale, px.
const CAPTION: i32 = 44;
/// Room below a panel's cells for the rate labels and the axis title, px.
const BOTTOM: i32 = 44;
/// Between panels and at the edges, px.
const MARGIN: i32 = 16;
/// The figure's title, px.
const TITLE: i32 = 60;
/// A failed frame.
const FAILED: RGBColor = RGBColor(150, 20, 20);
/// A skipped cell.
const SKIPPED: RGBColor = RGBColor(222, 222, 222);
/// A frame done, in the success panel.
const DONE: RGBColor = RGBColor(60, 160, 80);

/// What a row of panels shows.
enum Figure {
    /// A number of each done frame.
    Value(&'static str, fn(&FrameRecord) -> Option<f64>),
    /// Done or failed.
    Success,
}

const FIGURES: [Figure; 5] = [
    Figure::Value("RMS position error, % of the range", |f| f.rms_error_pct),
    Figure::Value("RMS position error, nm", |f| f.rms_error_nm),
    Figure::Value("noise (line-to-line motion), nm RMS", |f| f.noise_rms_nm),
    Figure::Success,
    Figure::Value(
        "learning (prescan, fit, refinement, rate lead-in), % of 256 lines",
        |f| f.overhead_pct,
    ),
];

/// Draws `mode`'s heat maps into `path`.
///
/// # Errors
/// A font that cannot be loaded or a file that cannot be written.
pub fn draw(
    path: &Path,
    envelope: &Envelope,
    mode: Mode,
) -> Result<(), Box<dyn std::error::Error>> {
    let g = &envelope.grid;
    let (columns, rows) = (g.line_rates_hz.len() as i32, g.ranges_um.len() as i32);
    // Wide enough for the captions however few the rates.
    let panel_w = (LEFT + columns * CELL_W + MARGIN).max(MIN_PANEL_W);
    let panel_h = CAPTION + rows * CELL_H + BOTTOM;
    let width = MARGIN + 2 * (panel_w + MARGIN);
    let height = TITLE + FIGURES.len() as i32 * (panel_h + MARGIN);
    let root = BitMapBackend::new(path, (width as u32, height as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let title = TextStyle::from((FONT, 24).into_font());
    let small = TextStyle::from((FONT, 15).into_font());
    root.draw_text(
        &format!(
            "postfit-sim envelope: {} mode, {} × {} pixels, seed {}, virtual clock, drift {}",
            mode.name(),
            g.pixels,
            g.lines,
            envelope.seed,
            if envelope.drift { "on" } else { "off" }
        ),
        &title,
        (MARGIN, 8),
    )?;
    root.draw_text(
        "left: a fresh daemon's first frame; right: the second frame on the same line (steady state); FAIL dark red, skipped grey",
        &small,
        (MARGIN, 38),
    )?;
    let cells: Vec<&Cell> = envelope.cells.iter().filter(|c| c.mode == mode).collect();
    let cell_at = |range: f64, rate: f64| {
        cells
            .iter()
            .find(|c| c.range_um == range && c.line_rate_hz == rate)
            .copied()
    };
    for (row, figure) in FIGURES.iter().enumerate() {
        let top = TITLE + row as i32 * (panel_h + MARGIN);
        let scale = match figure {
            Figure::Value(_, value) => Some(LogScale::of(
                cells
                    .iter()
                    .flat_map(|c| c.frames.iter())
                    .filter(|f| f.status == Outcome::Ok)
                    .filter_map(value),
            )),
            Figure::Success => None,
        };
        for frame in 0..2 {
            let left = MARGIN + frame as i32 * (panel_w + MARGIN);
            let caption = match figure {
                Figure::Value(name, _) => name.to_string(),
                Figure::Success => "success (frame done)".into(),
            };
            let which = if frame == 0 {
                "first frame"
            } else {
                "steady state"
            };
            root.draw_text(
                &format!("{caption} — {which}"),
                &TextStyle::from((FONT, 17).into_font()),
                (left, top),
            )?;
            let scale_text = match &scale {
                Some(s) => s.describe(),
                None => "green: done; dark red: failed; grey: skipped".into(),
            };
            root.draw_text(&scale_text, &small, (left, top + 21))?;
            let x0 = left + LEFT;
            let y0 = top + CAPTION;
            for (j, &range) in g.ranges_um.iter().enumerate() {
                // The largest range at the top.
                let y = y0 + (rows - 1 - j as i32) * CELL_H;
                root.draw_text(
                    &format!("{range} µm"),
                    &small.pos(Pos::new(HPos::Right, VPos::Center)),
                    (x0 - 6, y + CELL_H / 2),
                )?;
                for (i, &rate) in g.line_rates_hz.iter().enumerate() {
                    let x = x0 + i as i32 * CELL_W;
                    let (fill, text) = match cell_at(range, rate) {
                        Some(c) => look(c, &c.frames[frame], figure, scale.as_ref()),
                        None => (WHITE, String::new()),
                    };
                    root.draw(&Rectangle::new(
                        [(x, y), (x + CELL_W, y + CELL_H)],
                        fill.filled(),
                    ))?;
                    if fill == SKIPPED {
                        root.draw(&PathElement::new(
                            vec![(x, y + CELL_H), (x + CELL_W, y)],
                            RGBColor(170, 170, 170).stroke_width(1),
                        ))?;
                    }
                    root.draw(&Rectangle::new(
                        [(x, y), (x + CELL_W, y + CELL_H)],
                        WHITE.stroke_width(1),
                    ))?;
                    let ink = if luminance(fill) < 140.0 {
                        WHITE
                    } else {
                        BLACK
                    };
                    root.draw_text(
                        &text,
                        &TextStyle::from((FONT, 15).into_font())
                            .color(&ink)
                            .pos(Pos::new(HPos::Center, VPos::Center)),
                        (x + CELL_W / 2, y + CELL_H / 2),
                    )?;
                }
            }
            let below = y0 + rows * CELL_H;
            for (i, &rate) in g.line_rates_hz.iter().enumerate() {
                root.draw_text(
                    &format!("{rate}"),
                    &small.pos(Pos::new(HPos::Center, VPos::Top)),
                    (x0 + i as i32 * CELL_W + CELL_W / 2, below + 4),
                )?;
            }
            root.draw_text(
                "line rate, lines/s →   (range ↑)",
                &small.pos(Pos::new(HPos::Center, VPos::Top)),
                (x0 + columns * CELL_W / 2, below + 23),
            )?;
        }
    }
    root.present()?;
    Ok(())
}

/// A cell's colour and text in one panel.
fn look(
    cell: &Cell,
    frame: &FrameRecord,
    figure: &Figure,
    scale: Option<&LogScale>,
) -> (RGBColor, String) {
    match (cell.status, frame.status) {
        (Outcome::Skipped, _) | (_, Outcome::Skipped) => (SKIPPED, "skip".into()),
        (_, Outcome::Failed) => (FAILED, "FAIL".into()),
        (_, Outcome::Ok) => match figure {
            Figure::Success => (DONE, "ok".into()),
            Figure::Value(_, value) => match (value(frame), scale) {
                (Some(v), Some(s)) => (s.colour(v), sig3(v)),
                _ => (WHITE, "-".into()),
            },
        },
    }
}

/// Perceived brightness, 0–255.
fn luminance(c: RGBColor) -> f64 {
    0.299 * f64::from(c.0) + 0.587 * f64::from(c.1) + 0.114 * f64::from(c.2)
}

/// The colours of a row of panels: viridis over log10 of the values' span (values
/// ≤ 0 take the lowest colour).
struct LogScale {
    /// The smallest value > 0 and the largest, if any.
    span: Option<(f64, f64)>,
}

impl LogScale {
    fn of(values: impl Iterator<Item = f64>) -> Self {
        let span = values.filter(|v| v.is_finite() && *v > 0.0).fold(
            None,
            |span: Option<(f64, f64)>, v| match span {
                None => Some((v, v)),
                Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
            },
        );
        Self { span }
    }

    fn colour(&self, v: f64) -> RGBColor {
        let t = match self.span {
            _ if !(v.is_finite() && v > 0.0) => 0.0,
            Some((lo, hi)) if hi > lo => (v.log10() - lo.log10()) / (hi.log10() - lo.log10()),
            _ => 0.5,
        };
        ViridisRGB::get_color(t.clamp(0.0, 1.0))
    }

    fn describe(&self) -> String {
        match self.span {
            Some((lo, hi)) => format!(
                "colour: log scale, {} (purple) to {} (yellow)",
                sig3(lo),
                sig3(hi)
            ),
            None => "colour: no value above 0".into(),
        }
    }
}
