//! The funnel's PNG heat maps (feature `png`, on by default: plotters and a font found at run
//! time).

use std::path::Path;

use super::{FunnelResult, Sweep};
use crate::error::Error;

/// Font files tried, in order, for the text of the PNG (the `D2REG_FONT` environment variable
/// first). d2reg ships no font; Debian's `fonts-dejavu-core` provides the first.
const FONT_PATHS: [&str; 5] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/Library/Fonts/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Registers a font with plotters once per process.
pub(crate) fn ensure_font() -> Result<(), Error> {
    use std::sync::OnceLock;
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let env = std::env::var("D2REG_FONT").ok();
        let candidates = env.iter().map(String::as_str).chain(FONT_PATHS);
        for p in candidates {
            if let Ok(bytes) = std::fs::read(p) {
                // plotters keeps fonts for the whole process: leak the one copy.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(
                    "sans-serif",
                    plotters::style::FontStyle::Normal,
                    bytes,
                )
                .is_ok()
                {
                    return Ok(());
                }
            }
        }
        Err(format!(
            "no usable font for the PNG text: tried $D2REG_FONT and {FONT_PATHS:?} \
             (install fonts-dejavu-core or set D2REG_FONT to a .ttf file)"
        ))
    })
    .clone()
    .map_err(Error::InvalidInput)
}

/// Draws the funnel as a PNG: for [`Sweep::XzRy`] one heat map per metric side by side
/// (translation offset in mm across, rotation about y in degrees up, colour the share of the
/// cell's starts that succeeded) with a colour bar; for [`Sweep::So3`] the success rate
/// against the start angle, one line per metric.
///
/// The image format follows `path`'s extension (PNG for `.png`; the command line accepts only
/// that). The picture is drawn into a temporary file beside `path` and renamed over it once
/// complete, as the cloud writers do: a failed drawing leaves no partial file, and other hard
/// links to a replaced file keep their contents.
pub fn render_png(result: &FunnelResult, path: impl AsRef<Path>) -> Result<(), Error> {
    let path = path.as_ref();
    ensure_font()?;
    let err = |e: String| Error::InvalidInput(format!("cannot draw {}: {e}", path.display()));
    // Drawn into a temporary file that keeps `path`'s extension, since the image encoder
    // chooses the format by it; synced before the rename, like the cloud writers' files.
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("png");
    let done = crate::io::replace_file(path, Some(ext), |tmp, file| {
        drop(file);
        match &result.sweep {
            Sweep::XzRy {
                n,
                max_translation,
                max_angle_deg,
                ..
            } => draw_grid(result, tmp, *n, *max_translation, *max_angle_deg),
            Sweep::So3 { angles_deg, .. } => draw_so3(result, tmp, angles_deg),
        }
        .map_err(std::io::Error::other)?;
        // Write access: Windows flushes only handles that may write.
        crate::io::sync_if_file(&std::fs::OpenOptions::new().write(true).open(tmp)?)
    })
    .map_err(|e| e.to_string());
    done.map_err(err)
}

fn share_color(v: f64) -> plotters::style::RGBColor {
    use plotters::style::colors::colormaps::{ColorMap, ViridisRGB};
    ViridisRGB.get_color(v.clamp(0.0, 1.0) as f32)
}

fn draw_grid(
    result: &FunnelResult,
    path: &Path,
    n: usize,
    max_t: f64,
    max_a: f64,
) -> Result<(), String> {
    use plotters::prelude::*;
    let m = result.metrics.len() as u32;
    let (panel, bar) = (430u32, 110u32);
    let root = BitMapBackend::new(path, (panel * m + bar, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let title = format!(
        "convergence funnel: share of starts ending within {}° and {} mm of the truth",
        result.rotation_tolerance_deg,
        result.translation_tolerance * 1e3
    );
    let body = root
        .titled(&title, ("sans-serif", 16))
        .map_err(|e| e.to_string())?;
    let (panels, legend) = body.split_horizontally(panel * m);
    let (tmm, dt, da) = (
        max_t * 1e3,
        2.0 * max_t * 1e3 / (n - 1) as f64,
        2.0 * max_a / (n - 1) as f64,
    );
    for (mf, area) in result
        .metrics
        .iter()
        .zip(panels.split_evenly((1, m as usize)))
    {
        let caption = format!(
            "{}: {:.0}% of {} starts",
            mf.metric,
            mf.success_rate * 100.0,
            mf.results.len()
        );
        let mut chart = ChartBuilder::on(&area)
            .caption(caption, ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(45)
            .y_label_area_size(50)
            .build_cartesian_2d(
                (-tmm - dt / 2.0)..(tmm + dt / 2.0),
                (-max_a - da / 2.0)..(max_a + da / 2.0),
            )
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("translation offset along x, z (mm)")
            .y_desc("rotation about y (deg)")
            .axis_desc_style(("sans-serif", 14))
            .draw()
            .map_err(|e| e.to_string())?;
        let cells = (0..n).flat_map(|j| (0..n).map(move |i| (i, j)));
        chart
            .draw_series(cells.map(|(i, j)| {
                let x = -tmm + i as f64 * dt;
                let y = -max_a + j as f64 * da;
                Rectangle::new(
                    [(x - dt / 2.0, y - da / 2.0), (x + dt / 2.0, y + da / 2.0)],
                    share_color(mf.grid[j][i]).filled(),
                )
            }))
            .map_err(|e| e.to_string())?;
    }
    // Colour bar.
    let mut chart = ChartBuilder::on(&legend)
        .caption("share", ("sans-serif", 14))
        .margin_top(40)
        .margin_bottom(50)
        .margin_left(5)
        .margin_right(35)
        .y_label_area_size(40)
        .build_cartesian_2d(0.0..1.0, 0.0..1.0)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| e.to_string())?;
    chart
        .draw_series((0..100).map(|k| {
            let v = k as f64 / 100.0;
            Rectangle::new([(0.0, v), (1.0, v + 0.01)], share_color(v + 0.005).filled())
        }))
        .map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())
}

fn draw_so3(result: &FunnelResult, path: &Path, angles: &[f64]) -> Result<(), String> {
    use plotters::prelude::*;
    let root = BitMapBackend::new(path, (720, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let amax = angles.iter().copied().fold(0.0f64, f64::max).max(1.0);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "success within {}° and {} mm vs. start angle",
                result.rotation_tolerance_deg,
                result.translation_tolerance * 1e3
            ),
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..amax * 1.05, 0.0..1.05)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc("start rotation angle (deg)")
        .y_desc("success rate")
        .draw()
        .map_err(|e| e.to_string())?;
    let palette = [RED, BLUE, GREEN, MAGENTA, CYAN];
    for (k, mf) in result.metrics.iter().enumerate() {
        let color = palette[k % palette.len()];
        let pts: Vec<(f64, f64)> = mf.rate_by_angle.clone();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(|e| e.to_string())?
            .label(mf.metric.to_string())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart
            .draw_series(pts.into_iter().map(|p| Circle::new(p, 4, color.filled())))
            .map_err(|e| e.to_string())?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerLeft)
        .draw()
        .map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())
}
