//! `loss.png`: training and validation loss against step (plotters, with an embedded font so
//! a headless machine needs no system fonts).

use std::path::Path;
use std::sync::Once;

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::run::MetricsRow;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        // DejaVu Sans is a valid font; failure here would be a packaging bug.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

/// The loss axis, padded by 5%: from the lowest value to the highest one after the first tenth
/// of the run. A GMM's first losses (an NLL in the thousands) would otherwise flatten the rest of
/// the curve to a line; earlier, higher values are drawn at the top edge. `None` without points.
fn loss_axis(points: &[(f64, f64)], x_max: f64) -> Option<(f64, f64)> {
    let lo = points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    if !lo.is_finite() {
        return None;
    }
    let late = points
        .iter()
        .filter(|p| p.0 >= 0.1 * x_max)
        .map(|p| p.1)
        .fold(f64::NEG_INFINITY, f64::max);
    let hi = if late.is_finite() {
        late
    } else {
        points.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max)
    };
    let pad = ((hi - lo) * 0.05).max(1e-3);
    Some((lo - pad, hi + pad))
}

/// Draws the curves of `rows` into `path` (written under a temporary name, then renamed).
pub fn plot_losses(rows: &[MetricsRow], path: &Path, title: &str) -> Result<()> {
    if rows.is_empty() {
        return Ok(());
    }
    register_font();
    let train: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.train_loss.is_finite())
        .map(|r| (r.step as f64, r.train_loss))
        .collect();
    let valid: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| {
            r.val_loss
                .filter(|v| v.is_finite())
                .map(|v| (r.step as f64, v))
        })
        .collect();
    let all: Vec<(f64, f64)> = train.iter().chain(&valid).copied().collect();
    let x_max = all.iter().map(|p| p.0).fold(1.0f64, f64::max);
    let Some((y_min, y_max)) = loss_axis(&all, x_max) else {
        return Ok(());
    };
    let clipped = all.iter().any(|p| p.1 > y_max);
    let clip = |points: &[(f64, f64)]| -> Vec<(f64, f64)> {
        points.iter().map(|&(x, y)| (x, y.min(y_max))).collect()
    };
    let (train, valid) = (clip(&train), clip(&valid));
    let title = if clipped {
        format!("{title} (early losses above {y_max:.3} drawn at the top)")
    } else {
        title.to_owned()
    };
    let title = title.as_str();

    // Drawn under a temporary name that keeps the extension (the encoder picks the format by it).
    dtpipe_core::replace_atomically(path, |tmp| -> Result<()> {
        let root = BitMapBackend::new(tmp, (900, 540)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..x_max, y_min..y_max)
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        chart
            .draw_series(LineSeries::new(train.iter().copied(), &BLUE))
            .map_err(|e| anyhow!("{e}"))?
            .label("train")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
        if !valid.is_empty() {
            chart
                .draw_series(LineSeries::new(valid.iter().copied(), RED.stroke_width(2)))
                .map_err(|e| anyhow!("{e}"))?
                .label("validation")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
        root.present().map_err(|e| anyhow!("{e}"))?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_axis_leaves_out_the_first_tenth_of_the_run() {
        // A GMM-like curve: thousands at first, then below zero.
        let points: Vec<(f64, f64)> = (0..100)
            .map(|s| {
                (
                    s as f64 * 10.0,
                    if s < 5 {
                        3000.0 / (s + 1) as f64
                    } else {
                        1.0 - s as f64 / 50.0
                    },
                )
            })
            .collect();
        let (lo, hi) = loss_axis(&points, 990.0).unwrap();
        assert!(lo < -0.9 && lo > -1.1, "{lo}");
        assert!(hi < 1.0, "{hi}: the early values are left out");
        assert!(loss_axis(&[], 1.0).is_none());
        // A run with points only early still gets an axis over all of them.
        let (lo, hi) = loss_axis(&[(0.0, 5.0), (1.0, 2.0)], 100.0).unwrap();
        assert!(lo < 2.0 && hi > 5.0);
    }
}
