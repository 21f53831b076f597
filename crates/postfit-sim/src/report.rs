//! The comparison of BENCHMARKS.md as rows (for the terminal or one JSON object a line),
//! the speed figures that go with it, and the paper's figures as PNG files.
//!
//! This is the only part of the library that reads a clock ([`timing`]) or writes
//! files ([`plots`]); the numbers themselves come from [`postfit_core::experiment`].

pub mod plots;
pub mod timing;

use serde::Serialize;

use postfit_core::experiment::{DriftResult, MethodResult};
use postfit_core::postfit::TruthMetrics;

/// One row of the comparison. Serialised with a `table` field naming its table.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "table", rename_all = "snake_case")]
pub enum Row {
    /// One method at one line rate.
    Methods {
        /// `open_loop`, `pid_low`, `pid_high`, `postfit_order2` … `postfit_refined`.
        method: String,
        /// Scan lines per second.
        line_rate_hz: f64,
        /// RMS position error over whole lines, % of range.
        rms_error_pct: f64,
        /// Largest position error, % of range.
        max_error_pct: f64,
        /// RMS position error over the inner 90 % of each half, % of range.
        rms_error_inner_pct: f64,
        /// Largest position error over the inner 90 %, % of range.
        max_error_inner_pct: f64,
        /// RMS position error over whole lines, nm.
        rms_error_nm: f64,
        /// Random (cycle-to-cycle) motion, nm RMS.
        noise_rms_nm: f64,
        /// Deterministic high-frequency error, nm RMS.
        ringing_rms_nm: f64,
    },
    /// RMS residual of the prescan fit of one order.
    FitResidual {
        /// Scan lines per second.
        line_rate_hz: f64,
        /// Polynomial order.
        order: usize,
        /// Forward half, V RMS.
        forward_rms_v: f64,
        /// Backward half, V RMS.
        backward_rms_v: f64,
    },
    /// Accuracy before and after drift.
    Drift {
        /// `fresh_0min`, `stale_30min` or `fresh_30min`.
        case: String,
        /// Scan lines per second.
        line_rate_hz: f64,
        /// RMS position error, % of range.
        rms_error_pct: f64,
        /// Largest position error, % of range.
        max_error_pct: f64,
    },
    /// A speed figure.
    Timing {
        /// What was timed.
        what: String,
        /// The figure.
        value: f64,
        /// Its unit.
        unit: String,
    },
}

/// The method rows and the fit-residual rows of one line rate.
pub fn method_rows(line_rate_hz: f64, results: &[MethodResult]) -> Vec<Row> {
    let mut rows: Vec<Row> = results
        .iter()
        .map(|r| {
            let m = &r.metrics;
            Row::Methods {
                method: r.method.name(),
                line_rate_hz,
                rms_error_pct: m.rms_error_pct(),
                max_error_pct: m.max_error_pct(),
                rms_error_inner_pct: m.rms_error_inner_pct(),
                max_error_inner_pct: m.max_error_inner_pct(),
                rms_error_nm: m.rms_error_um * 1e3,
                noise_rms_nm: m.noise_rms_um * 1e3,
                ringing_rms_nm: m.ringing_rms_um * 1e3,
            }
        })
        .collect();
    // Every postfit method shares the prescan, so any one of them has the sweep.
    if let Some(report) = results.iter().find_map(|r| r.fit.as_ref()) {
        rows.extend(report.sweep.iter().map(|s| Row::FitResidual {
            line_rate_hz,
            order: s.order,
            forward_rms_v: s.forward_rms_v,
            backward_rms_v: s.backward_rms_v,
        }));
    }
    rows
}

/// The drift rows.
pub fn drift_rows(line_rate_hz: f64, drift: &DriftResult) -> Vec<Row> {
    let minutes = drift.minutes.round();
    let row = |case: String, m: &TruthMetrics| Row::Drift {
        case,
        line_rate_hz,
        rms_error_pct: m.rms_error_pct(),
        max_error_pct: m.max_error_pct(),
    };
    vec![
        row("fresh_0min".into(), &drift.fresh_0min),
        row(format!("stale_{minutes}min"), &drift.stale),
        row(format!("fresh_{minutes}min"), &drift.fresh_later),
    ]
}

/// The rows as a human-readable table, one section per table.
pub fn render_text(rows: &[Row]) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let mut section = "";
    for row in rows {
        let (name, header) = match row {
            Row::Methods { .. } => (
                "methods",
                "method                      lines/s   RMS %   max %  inner RMS %  inner max %   RMS nm  noise nm  ringing nm",
            ),
            Row::FitResidual { .. } => (
                "fit_residual",
                "fit residual                lines/s  order  forward V RMS  backward V RMS",
            ),
            Row::Drift { .. } => (
                "drift",
                "drift                       lines/s   RMS %   max %",
            ),
            Row::Timing { .. } => ("timing", "timing"),
        };
        if name != section {
            if !section.is_empty() {
                out.push('\n');
            }
            out.push_str(header);
            out.push('\n');
            section = name;
        }
        let _ = match row {
            Row::Methods {
                method,
                line_rate_hz,
                rms_error_pct,
                max_error_pct,
                rms_error_inner_pct,
                max_error_inner_pct,
                rms_error_nm,
                noise_rms_nm,
                ringing_rms_nm,
            } => writeln!(
                out,
                "{method:<27} {line_rate_hz:>7.2} {rms_error_pct:>7.3} {max_error_pct:>7.3} {rms_error_inner_pct:>12.3} {max_error_inner_pct:>12.3} {rms_error_nm:>8.1} {noise_rms_nm:>9.2} {ringing_rms_nm:>11.2}"
            ),
            Row::FitResidual {
                line_rate_hz,
                order,
                forward_rms_v,
                backward_rms_v,
            } => writeln!(
                out,
                "{:<27} {line_rate_hz:>7.2} {order:>6} {forward_rms_v:>14.4} {backward_rms_v:>15.4}",
                ""
            ),
            Row::Drift {
                case,
                line_rate_hz,
                rms_error_pct,
                max_error_pct,
            } => {
                writeln!(
                    out,
                    "{case:<27} {line_rate_hz:>7.2} {rms_error_pct:>7.3} {max_error_pct:>7.3}"
                )
            }
            Row::Timing { what, value, unit } => writeln!(out, "  {what:<40} {value:>12.4} {unit}"),
        };
    }
    out
}
