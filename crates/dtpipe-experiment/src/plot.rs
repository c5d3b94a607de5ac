//! The experiment's figures: success against training step per method with intervals (the seed
//! paper's Fig. 4 shape), and each method's final success with its interval beside the paper's number.

use std::path::Path;

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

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

/// Pixels before a legend name: its line key and a gap.
const LEGEND_KEY: u32 = 28;
/// The final-success figure's width per method, and its labels' line length and height.
const FINAL_COLUMN: u32 = 130;
const FINAL_LABEL_CHARS: usize = 16;
const FINAL_LINE: u32 = 16;

/// `text` in lines of at most `width` characters, broken between words (a longer word gets a
/// line of its own); never empty.
fn wrap_words(text: &str, width: usize) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    for word in text.split_whitespace() {
        match lines.last_mut() {
            Some(line) if line.chars().count() + 1 + word.chars().count() <= width => {
                line.push(' ');
                line.push_str(word);
            }
            _ => lines.push(word.to_string()),
        }
    }
    if lines.is_empty() {
        lines.push(String::new());
    }
    lines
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
    let legend_font = ("sans-serif", 14).into_font();
    // The legend column is as wide as its longest name: rows are named by what they change
    // ("DT-3, bonus from dones, PH×16 MH×5"), and a clipped name hides the difference.
    let widest = series
        .iter()
        .map(|(name, _)| legend_font.box_size(name).map_or(0, |(w, _)| w))
        .max()
        .unwrap_or(0);
    let legend_width = (LEGEND_KEY + widest + 16).max(220);
    dtpipe_core::replace_atomically(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (900 + legend_width, 560)).into_drawing_area();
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
                    (LEGEND_KEY as i32, y - 8),
                    legend_font.clone(),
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
    // Row names are long and neighbours share their first words: each is wrapped to its own
    // column under its mark, where one line each would run into the next.
    let labels: Vec<Vec<String>> = results
        .methods
        .iter()
        .map(|m| wrap_words(&m.name, FINAL_LABEL_CHARS))
        .collect();
    let label_lines = labels.iter().map(Vec::len).max().unwrap_or(1) as u32;
    let label_font = ("sans-serif", 13).into_font();
    dtpipe_core::replace_atomically(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(
            tmp,
            (
                240 + FINAL_COLUMN * n as u32,
                470 + FINAL_LINE * label_lines,
            ),
        )
        .into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                format!("{}: final success (95% Wilson)", results.name),
                ("sans-serif", 20),
            )
            .margin(16)
            .x_label_area_size(16 + FINAL_LINE * label_lines)
            .y_label_area_size(56)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), 0.0..100.0)
            .map_err(e)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_label_formatter(&|_| String::new())
            .y_desc("success rate (%)")
            .y_label_formatter(&|y| format!("{y:.0}"))
            .draw()
            .map_err(e)?;
        let centred = TextStyle::from(label_font.clone()).pos(Pos::new(HPos::Center, VPos::Top));
        for (i, lines) in labels.iter().enumerate() {
            let (x, y) = chart.backend_coord(&(i as f64, 0.0));
            for (l, line) in lines.iter().enumerate() {
                root.draw(&Text::new(
                    line.clone(),
                    (x, y + 8 + (FINAL_LINE as i32) * l as i32),
                    centred.clone(),
                ))
                .map_err(e)?;
            }
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_wrap_between_words_and_keep_every_word() {
        let name = "DT-3, bonus from dones, PH×16 MH×5";
        let lines = wrap_words(name, 16);
        assert_eq!(lines, ["DT-3, bonus from", "dones, PH×16", "MH×5"]);
        assert_eq!(lines.join(" "), name);
        // A word longer than the line gets a line of its own, whole.
        assert_eq!(
            wrap_words("BC superlongmethodname x", 6),
            ["BC", "superlongmethodname", "x"]
        );
        assert_eq!(wrap_words("BC", 16), ["BC"]);
        assert_eq!(wrap_words("", 16), [""]);
    }
}
