//! The experiment's figures: success against training step per method with intervals (the seed
//! paper's Fig. 4 shape), and each method's final success with its interval beside the paper's number.

use std::path::Path;

use anyhow::{Result, anyhow};
use plotters::prelude::*;

use dtpipe_eval::plot::register_font;
use dtpipe_eval::stats::{Z95, wilson_interval};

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

/// A curve point: training step, success (%) and its 95% Wilson interval (%).
struct CurveMark {
    step: f64,
    rate: f64,
    lo: f64,
    hi: f64,
}

/// Rollout success (%) against training step, one line per method (seeds pooled), each point
/// with its 95% Wilson interval: a curve point is 50 episodes or so, and whether two points
/// differ is what a reader of the curve asks first.
pub fn curves(results: &ExperimentResults, path: &Path) -> Result<()> {
    register_font();
    let series: Vec<(String, Vec<CurveMark>)> = results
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
                    let [lo, hi] = wilson_interval(k, n, Z95);
                    CurveMark {
                        step: step as f64,
                        rate: 100.0 * k as f64 / n.max(1) as f64,
                        lo: 100.0 * lo,
                        hi: 100.0 * hi,
                    }
                })
                .collect();
            (m.name.clone(), points)
        })
        .collect();
    let x_max = series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|p| p.step))
        .fold(1.0f64, f64::max);
    // Methods share curve steps: each one's marks sit a little to the side of the step so the
    // intervals do not hide one another.
    let drawn = series.iter().filter(|(_, p)| !p.is_empty()).count().max(1);
    let dodge = x_max * 0.006;
    dtpipe_core::replace_atomically(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (1120, 560)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        // The legend gets its own column: inside the plot it would hide some curve's points.
        let (plot_area, legend_area) = root.split_horizontally(900);
        let title = format!(
            "{}: rollout success during training (95% Wilson)",
            results.name
        );
        let mut chart = ChartBuilder::on(&plot_area)
            .caption(title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..x_max * 1.05, 0.0..100.0)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("training step")
            .y_desc("success rate (%)")
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .draw()
            .map_err(e)?;
        let mut slot = 0usize;
        for (i, (name, points)) in series.iter().enumerate() {
            if points.is_empty() {
                continue;
            }
            let shift = (slot as f64 - (drawn - 1) as f64 / 2.0) * dodge;
            slot += 1;
            let c = colour(i);
            let at = |p: &CurveMark| (p.step + shift, p.rate);
            chart
                .draw_series(LineSeries::new(points.iter().map(at), c.stroke_width(2)))
                .map_err(e)?;
            let y = 60 + 24 * (slot as i32 - 1);
            legend_area
                .draw(&PathElement::new(vec![(0, y), (22, y)], c.stroke_width(2)))
                .map_err(e)?;
            legend_area
                .draw(&Text::new(
                    name.clone(),
                    (28, y - 8),
                    ("sans-serif", 14).into_font(),
                ))
                .map_err(e)?;
            let bar = c.mix(0.6).stroke_width(2);
            chart
                .draw_series(points.iter().map(|p| {
                    let x = p.step + shift;
                    PathElement::new(vec![(x, p.lo), (x, p.hi)], bar)
                }))
                .map_err(e)?;
            chart
                .draw_series(points.iter().map(|p| Circle::new(at(p), 3, c.filled())))
                .map_err(e)?;
        }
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
