//! Pictures of curve fits (feature `png`): the data, the fitted curve, its control polygon and
//! the obstacles, in the xy plane.

use std::path::Path;

use nalgebra::SVector;

use super::{BSplineCurve, Obstacle};
use crate::error::Error;

/// Draws `points`, `curve` (sampled), its control polygon and the `obstacles`' outlines into a
/// PNG at `path` (xy projection for 3D curves), shifted by `offset` (the fit's local frame
/// back to world coordinates), with `title` on top. Written through a temporary file and a
/// rename, like the cloud writers.
pub fn render_curve_png<const D: usize>(
    points: &[SVector<f64, D>],
    curve: &BSplineCurve<D>,
    obstacles: &[&dyn Obstacle<D>],
    title: &str,
    offset: [f64; 2],
    path: impl AsRef<Path>,
) -> Result<(), Error> {
    let path = path.as_ref();
    crate::funnel::png::ensure_font()?;
    let err = |e: String| Error::InvalidInput(format!("cannot draw {}: {e}", path.display()));
    let xy = |p: &SVector<f64, D>| (p[0] + offset[0], if D > 1 { p[1] } else { 0.0 } + offset[1]);
    let samples: Vec<(f64, f64)> = {
        let mut s: Vec<(f64, f64)> = curve
            .sample(40 * curve.control.len().max(8))
            .iter()
            .map(|(_, x)| xy(x))
            .collect();
        if curve.is_closed() {
            s.push(s[0]);
        }
        s
    };
    let mut polygon: Vec<(f64, f64)> = curve.control.iter().map(xy).collect();
    if curve.is_closed() {
        polygon.push(polygon[0]);
    }
    let outlines: Vec<Vec<(f64, f64)>> = obstacles
        .iter()
        .flat_map(|o| o.outline())
        .map(|l| {
            l.into_iter()
                .map(|p| (p[0] + offset[0], p[1] + offset[1]))
                .collect()
        })
        .collect();
    let data: Vec<(f64, f64)> = points.iter().map(xy).collect();
    // One scale on both axes, around everything drawn.
    let all = data
        .iter()
        .chain(&samples)
        .chain(&polygon)
        .chain(outlines.iter().flatten());
    let (mut lo, mut hi) = (
        (f64::INFINITY, f64::INFINITY),
        (f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for &(x, y) in all {
        lo = (lo.0.min(x), lo.1.min(y));
        hi = (hi.0.max(x), hi.1.max(y));
    }
    let span = (hi.0 - lo.0).max(hi.1 - lo.1).max(1e-12) * 1.08;
    let c = (0.5 * (lo.0 + hi.0), 0.5 * (lo.1 + hi.1));
    let (w, h) = (900u32, 900u32);
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("png");
    crate::io::replace_file(path, Some(ext), |tmp, file| {
        drop(file);
        draw(
            tmp,
            (w, h),
            title,
            (c.0 - span / 2.0, c.0 + span / 2.0),
            (c.1 - span / 2.0, c.1 + span / 2.0),
            &data,
            &samples,
            &polygon,
            &outlines,
        )
        .map_err(std::io::Error::other)?;
        crate::io::sync_if_file(&std::fs::OpenOptions::new().write(true).open(tmp)?)
    })
    .map_err(|e| err(e.to_string()))
}

fn draw(
    path: &Path,
    size: (u32, u32),
    title: &str,
    xr: (f64, f64),
    yr: (f64, f64),
    data: &[(f64, f64)],
    curve: &[(f64, f64)],
    polygon: &[(f64, f64)],
    outlines: &[Vec<(f64, f64)>],
) -> Result<(), String> {
    use plotters::prelude::*;
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .disable_mesh()
        .draw()
        .map_err(|e| e.to_string())?;
    let grey = RGBColor(120, 120, 120);
    chart
        .draw_series(data.iter().map(|&p| Circle::new(p, 1, grey.filled())))
        .map_err(|e| e.to_string())?;
    let red = RGBColor(200, 40, 40);
    for o in outlines {
        if o.len() == 1 {
            chart
                .draw_series(std::iter::once(Circle::new(o[0], 2, red.filled())))
                .map_err(|e| e.to_string())?;
        } else {
            chart
                .draw_series(std::iter::once(Polygon::new(o.clone(), red.mix(0.25))))
                .map_err(|e| e.to_string())?;
            chart
                .draw_series(LineSeries::new(o.clone(), red.stroke_width(2)))
                .map_err(|e| e.to_string())?;
        }
    }
    let green = RGBColor(40, 150, 60);
    chart
        .draw_series(LineSeries::new(polygon.to_vec(), green.stroke_width(1)))
        .map_err(|e| e.to_string())?;
    chart
        .draw_series(polygon.iter().map(|&p| Circle::new(p, 3, green.filled())))
        .map_err(|e| e.to_string())?;
    let blue = RGBColor(30, 80, 200);
    chart
        .draw_series(LineSeries::new(curve.to_vec(), blue.stroke_width(2)))
        .map_err(|e| e.to_string())?;
    root.present().map_err(|e| e.to_string())?;
    Ok(())
}

/// Draws a surface fit seen along its normal at the patch centre: the data coloured by their
/// signed distance from the surface (blue below, red above, saturated at `±3 × RMS`) and the
/// surface's iso-parameter lines, into a PNG at `path`.
pub fn render_surface_png(
    points: &[SVector<f64, 3>],
    surface: &super::BSplineSurface,
    title: &str,
    path: impl AsRef<Path>,
) -> Result<(), Error> {
    let path = path.as_ref();
    crate::funnel::png::ensure_font()?;
    let err = |e: String| Error::InvalidInput(format!("cannot draw {}: {e}", path.display()));
    let (ul, uh) = surface.knots_u.domain();
    let (vl, vh) = surface.knots_v.domain();
    let mid = surface.eval(0.5 * (ul + uh), 0.5 * (vl + vh));
    let n = mid.du.cross(&mid.dv).normalize();
    let e1 = mid.du.normalize();
    let e2 = n.cross(&e1);
    let o = mid.x;
    let proj = |p: &SVector<f64, 3>| ((p - o).dot(&e1), (p - o).dot(&e2));
    let feet = super::surface_foot_points(surface, points, 8);
    let signed: Vec<f64> = feet
        .iter()
        .zip(points)
        .map(|(f, p)| {
            let s = surface.eval(f.param[0], f.param[1]);
            let nn = s.du.cross(&s.dv).normalize();
            (p - f.point).dot(&nn)
        })
        .collect();
    let rms = (signed.iter().map(|d| d * d).sum::<f64>() / signed.len().max(1) as f64).sqrt();
    let sat = (3.0 * rms).max(1e-300);
    let data: Vec<((f64, f64), f64)> = points
        .iter()
        .zip(&signed)
        .map(|(p, &d)| (proj(p), (d / sat).clamp(-1.0, 1.0)))
        .collect();
    let mut lines: Vec<Vec<(f64, f64)>> = Vec::new();
    let k = 10;
    for i in 0..=k {
        let u = ul + (uh - ul) * i as f64 / k as f64;
        lines.push(
            (0..=60)
                .map(|j| proj(&surface.eval(u, vl + (vh - vl) * j as f64 / 60.0).x))
                .collect(),
        );
        let v = vl + (vh - vl) * i as f64 / k as f64;
        lines.push(
            (0..=60)
                .map(|j| proj(&surface.eval(ul + (uh - ul) * j as f64 / 60.0, v).x))
                .collect(),
        );
    }
    let (mut lo, mut hi) = (
        (f64::INFINITY, f64::INFINITY),
        (f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for &(x, y) in data.iter().map(|(p, _)| p).chain(lines.iter().flatten()) {
        lo = (lo.0.min(x), lo.1.min(y));
        hi = (hi.0.max(x), hi.1.max(y));
    }
    let span = (hi.0 - lo.0).max(hi.1 - lo.1).max(1e-12) * 1.08;
    let c = (0.5 * (lo.0 + hi.0), 0.5 * (lo.1 + hi.1));
    let title = format!("{title} (colour: signed distance, saturated at ±{sat:.2e})");
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("png");
    crate::io::replace_file(path, Some(ext), |tmp, file| {
        drop(file);
        (|| -> Result<(), String> {
            use plotters::prelude::*;
            let root = BitMapBackend::new(tmp, (900, 900)).into_drawing_area();
            root.fill(&WHITE).map_err(|e| e.to_string())?;
            let mut chart = ChartBuilder::on(&root)
                .caption(&title, ("sans-serif", 15))
                .margin(12)
                .x_label_area_size(30)
                .y_label_area_size(40)
                .build_cartesian_2d(
                    c.0 - span / 2.0..c.0 + span / 2.0,
                    c.1 - span / 2.0..c.1 + span / 2.0,
                )
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .disable_mesh()
                .draw()
                .map_err(|e| e.to_string())?;
            chart
                .draw_series(data.iter().map(|&(p, t)| {
                    let col = if t >= 0.0 {
                        RGBColor(255, (255.0 * (1.0 - t)) as u8, (255.0 * (1.0 - t)) as u8)
                    } else {
                        RGBColor((255.0 * (1.0 + t)) as u8, (255.0 * (1.0 + t)) as u8, 255)
                    };
                    Circle::new(p, 2, col.filled())
                }))
                .map_err(|e| e.to_string())?;
            for l in &lines {
                chart
                    .draw_series(LineSeries::new(l.clone(), BLACK.mix(0.5)))
                    .map_err(|e| e.to_string())?;
            }
            root.present().map_err(|e| e.to_string())
        })()
        .map_err(std::io::Error::other)?;
        crate::io::sync_if_file(&std::fs::OpenOptions::new().write(true).open(tmp)?)
    })
    .map_err(|e| err(e.to_string()))
}
