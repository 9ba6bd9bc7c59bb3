//! The picture of `d2reg cameras table` (feature `png`): position error against steps, one panel
//! per noise cell, one line per estimator (medians over seeds, log scale).

use std::path::Path;

use super::table::{CellResult, ESTIMATORS};
use crate::error::Error;

/// Draws `results` into a PNG at `path` (through a temporary file, renamed once complete).
///
/// # Errors
/// [`Error::InvalidInput`] when no font is found or the drawing fails.
pub fn render_table(results: &[CellResult], path: impl AsRef<Path>) -> Result<(), Error> {
    let path = path.as_ref();
    crate::funnel::png::ensure_font()?;
    let done = crate::io::replace_file(path, Some("png"), |tmp, file| {
        drop(file);
        draw(results, tmp).map_err(std::io::Error::other)?;
        crate::io::sync_if_file(&std::fs::OpenOptions::new().write(true).open(tmp)?)
    });
    done.map_err(|e| Error::InvalidInput(format!("cannot draw {}: {e}", path.display())))
}

fn draw(results: &[CellResult], path: &Path) -> Result<(), String> {
    use plotters::prelude::*;
    let mut cells: Vec<(f64, f64)> = Vec::new();
    for r in results {
        if !cells.contains(&(r.sigma_depth, r.sigma_image)) {
            cells.push((r.sigma_depth, r.sigma_image));
        }
    }
    let cols = 3usize;
    let rows = cells.len().div_ceil(cols).max(1);
    let root =
        BitMapBackend::new(path, (360 * cols as u32, 280 * rows as u32 + 40)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let (title, body) = root.split_vertically(40);
    title
        .titled(
            "relative poses to camera 0: position error (mm, median over seeds) vs steps",
            ("sans-serif", 20),
        )
        .map_err(|e| e.to_string())?;
    let panels = body.split_evenly((rows, cols));
    let palette = [RED, BLUE, GREEN, MAGENTA];
    let max_steps = results.iter().map(|r| r.steps).max().unwrap_or(1) as f64;
    for (panel, &(sd, si)) in panels.iter().zip(&cells) {
        let here: Vec<&CellResult> = results
            .iter()
            .filter(|r| r.sigma_depth == sd && r.sigma_image == si)
            .collect();
        let finite = here
            .iter()
            .map(|r| r.median_position_mm)
            .filter(|v| v.is_finite() && *v > 0.0);
        let lo = finite.clone().fold(f64::INFINITY, f64::min).max(0.1) / 1.5;
        let hi = finite.fold(0.0f64, f64::max).max(lo * 10.0) * 1.5;
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("σ_depth {sd} m, σ_image {si}"), ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..max_steps * 1.05, (lo..hi).log_scale())
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_labels(5)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .light_line_style(WHITE)
            .x_desc("steps")
            .y_desc("mm")
            .draw()
            .map_err(|e| e.to_string())?;
        for (k, name) in ESTIMATORS.iter().enumerate() {
            let color = palette[k % palette.len()];
            let pts: Vec<(f64, f64)> = here
                .iter()
                .filter(|r| r.estimator == *name && r.median_position_mm.is_finite())
                .map(|r| (r.steps as f64, r.median_position_mm.max(lo)))
                .collect();
            if pts.is_empty() {
                continue;
            }
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| e.to_string())?
                .label(*name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            chart
                .draw_series(pts.into_iter().map(|p| Circle::new(p, 3, color.filled())))
                .map_err(|e| e.to_string())?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 11))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}
