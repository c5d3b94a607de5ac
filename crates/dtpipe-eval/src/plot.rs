//! The target-return sweep figure: achieved return and success rate against the target the
//! policy was conditioned on (the seed paper's "return conditioning controls quality" plot).

use std::path::Path;
use std::sync::Once;

use anyhow::{Result, anyhow, ensure};
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::report::Report;

static FONT: Once = Once::new();

/// Registers the embedded DejaVu Sans as plotters' `sans-serif` (once per process), so figures
/// need no system fonts.
pub fn register_font() {
    FONT.call_once(|| {
        // DejaVu Sans is a valid font; failure here would be a packaging bug.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn e(err: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("drawing the sweep figure: {err}")
}

/// Draws `report`'s sweep into `path` (PNG; written under a temporary name, then renamed).
/// Left: mean achieved return against target return, with the line achieved = target.
/// Right: success rate with its 95% Wilson interval.
pub fn plot_sweep(report: &Report, path: &Path, title: &str) -> Result<()> {
    let points: Vec<_> = report
        .results
        .iter()
        .filter_map(|r| r.target_rtg.map(|t| (f64::from(t), r)))
        .filter(|(_, r)| r.finished > 0)
        .collect();
    ensure!(
        points.len() >= 2,
        "a sweep figure needs at least two target returns with finished episodes"
    );
    register_font();
    let (x_min, x_max) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (x, _)| {
            (lo.min(*x), hi.max(*x))
        });
    let x_pad = ((x_max - x_min) * 0.05).max(1.0);
    let x_range = (x_min - x_pad)..(x_max + x_pad);
    let y_max = points
        .iter()
        .map(|(x, r)| r.mean_return.max(*x))
        .fold(1.0f64, f64::max)
        * 1.05;
    let y_min = points
        .iter()
        .map(|(_, r)| r.mean_return)
        .fold(0.0f64, f64::min);

    // Drawn under a temporary name that keeps the extension (the encoder picks the format by it).
    dtpipe_core::replace_atomically(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (1200, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let root = root.titled(title, ("sans-serif", 22)).map_err(e)?;
        let (left, right) = root.split_horizontally(600);

        let mut chart = ChartBuilder::on(&left)
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x_range.clone(), y_min..y_max)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("target return")
            .y_desc("achieved return (mean)")
            .draw()
            .map_err(e)?;
        chart
            .draw_series(LineSeries::new(
                [(x_range.start, x_range.start), (x_range.end, x_range.end)],
                BLACK.mix(0.3),
            ))
            .map_err(e)?
            .label("achieved = target")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.3)));
        chart
            .draw_series(LineSeries::new(
                points.iter().map(|(x, r)| (*x, r.mean_return)),
                BLUE.stroke_width(2),
            ))
            .map_err(e)?
            .label("policy")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(
                points
                    .iter()
                    .map(|(x, r)| Circle::new((*x, r.mean_return), 4, BLUE.filled())),
            )
            .map_err(e)?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(e)?;

        let mut chart = ChartBuilder::on(&right)
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x_range, 0.0..100.0)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("target return")
            .y_desc("success rate (%), 95% Wilson interval")
            .draw()
            .map_err(e)?;
        chart
            .draw_series(points.iter().map(|(x, r)| {
                PathElement::new(
                    vec![
                        (*x, 100.0 * r.success_ci95[0]),
                        (*x, 100.0 * r.success_ci95[1]),
                    ],
                    RED.mix(0.5).stroke_width(2),
                )
            }))
            .map_err(e)?;
        chart
            .draw_series(LineSeries::new(
                points.iter().map(|(x, r)| (*x, 100.0 * r.success_rate)),
                RED.stroke_width(2),
            ))
            .map_err(e)?;
        chart
            .draw_series(
                points
                    .iter()
                    .map(|(x, r)| Circle::new((*x, 100.0 * r.success_rate), 4, RED.filled())),
            )
            .map_err(e)?;
        root.present().map_err(e)?;
        Ok(())
    })
}
