//! The experiment's figures: success against training step per method (the seed paper's
//! Fig. 4 shape), and each method's final success with its interval beside the paper's number.

use std::path::Path;

use anyhow::{Result, anyhow};
use plotters::prelude::*;

use dtpipe_eval::plot::register_font;

use crate::results::{ExperimentResults, pooled_at};

fn e(err: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("drawing an experiment figure: {err}")
}

fn colour(i: usize) -> RGBColor {
    const PALETTE: [RGBColor; 10] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    PALETTE[i % PALETTE.len()]
}

/// Rollout success (%) against training step, one line per method (seeds pooled).
pub fn curves(results: &ExperimentResults, path: &Path) -> Result<()> {
    register_font();
    let series: Vec<(String, Vec<(f64, f64)>)> = results
        .methods
        .iter()
        .map(|m| {
            let mut steps: Vec<u64> = m
                .seeds
                .iter()
                .flat_map(|s| s.curve.iter().map(|p| p.step))
                .collect();
            steps.sort_unstable();
            steps.dedup();
            let points = steps
                .into_iter()
                .map(|step| {
                    let (k, n) = pooled_at(m, step);
                    (step as f64, 100.0 * k as f64 / n.max(1) as f64)
                })
                .collect();
            (m.name.clone(), points)
        })
        .collect();
    let x_max = series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|(x, _)| *x))
        .fold(1.0f64, f64::max);
    dtpipe_core::replace_atomically(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (900, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let title = format!("{}: rollout success during training", results.name);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max * 1.03, 0.0..100.0)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("training step")
            .y_desc("success rate (%)")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .draw()
            .map_err(e)?;
        for (i, (name, points)) in series.iter().enumerate() {
            if points.is_empty() {
                continue;
            }
            let c = colour(i);
            chart
                .draw_series(LineSeries::new(points.iter().copied(), c.stroke_width(2)))
                .map_err(e)?
                .label(name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 3, c.filled())))
                .map_err(e)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(e)?;
        root.present().map_err(e)?;
        Ok(())
    })
}

/// Each method's final success (the curve-chosen checkpoint, fresh episodes, seeds pooled) with
/// its 95% Wilson interval; the seed paper's number as a black cross.
pub fn finals(results: &ExperimentResults, path: &Path) -> Result<()> {
    register_font();
    let n = results.methods.len().max(1);
    let names: Vec<String> = results.methods.iter().map(|m| m.name.clone()).collect();
    dtpipe_core::replace_atomically(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (240 + 110 * n as u32, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("{}: final success (95% Wilson)", results.name),
                ("sans-serif", 20),
            )
            .margin(16)
            .x_label_area_size(70)
            .y_label_area_size(56)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), 0.0..100.0)
            .map_err(e)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    names.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc("success rate (%)")
            .y_label_formatter(&|y| format!("{y:.0}"))
            .draw()
            .map_err(e)?;
        for (i, m) in results.methods.iter().enumerate() {
            let x = i as f64;
            let c = colour(i);
            if let Some(s) = &m.selected {
                let (lo, hi) = (100.0 * s.ci95[0], 100.0 * s.ci95[1]);
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x, lo), (x, hi)],
                        c.stroke_width(2),
                    )))
                    .map_err(e)?;
                chart
                    .draw_series(std::iter::once(Circle::new(
                        (x, 100.0 * s.rate),
                        5,
                        c.filled(),
                    )))
                    .map_err(e)?;
            }
            if let Some(p) = m.paper {
                chart
                    .draw_series(std::iter::once(Cross::new(
                        (x + 0.18, p),
                        5,
                        BLACK.stroke_width(2),
                    )))
                    .map_err(e)?;
            }
        }
        root.present().map_err(e)?;
        Ok(())
    })
}
