//! Probe of the CPU linearize stage on bun000 (cell 2 × spacing, 200k data points near the
//! model), one thread: instruction counts under callgrind, or timings.
//!
//! `linearize_probe [MODE] [PASSES]`. MODE 0, 1, 2: the whole stage under the point, plane or
//! quadric metric (default 2); 8: transform and cell lookup only; 9: lookup and descent (the
//! correspondence search) only. PASSES: 3 by default (enough for callgrind); the median and the
//! fastest pass are printed.
use std::sync::Arc;

fn main() {
    let mut t = d2reg::io::read(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny/bun000.ply"
    )))
    .unwrap()
    .cloud;
    d2reg::registration::prepare_target(&mut t, d2reg::Metric::Quadric).unwrap();
    let model = Arc::new(d2reg::field::Model::from_cloud(&t).unwrap());
    let s = d2reg::preprocess::point_spacing(t.positions()).unwrap();
    let f = d2reg::SquaredDistanceField::build(
        model.clone(),
        &d2reg::field::FieldOptions {
            cell: 2.0 * s,
            band: 3.0 * s,
            max_bytes: 1 << 31,
        },
    )
    .unwrap();
    let pts: Vec<glam::Vec3> = (0..200_000)
        .map(|i| {
            glam::Vec3::from(model.points[i % model.points.len()].p)
                + glam::Vec3::splat(((i % 5) as f32 - 2.0) * 0.2 * s)
        })
        .collect();
    let arg = |k: usize, default: usize| {
        std::env::args()
            .nth(k)
            .and_then(|a| a.parse().ok())
            .unwrap_or(default)
    };
    let mode = arg(1, 2) as u32;
    let passes = arg(2, 3).max(1);
    let p = d2reg::stage::LinearizeParams::new(
        &nalgebra::Isometry3::identity(),
        3.0 * s,
        d2reg::Metric::from_code(mode.min(2)).expect("codes 0 to 2 are metrics"),
        d2reg::RobustKernel::None,
        1.0,
        pts.len() as u32,
    );
    let mut c = 0.0;
    let mut times = Vec::new();
    for _ in 0..passes {
        let t0 = std::time::Instant::now();
        match mode {
            8 => {
                for &q in &pts {
                    let x = d2reg::cpu::linearize::transform(&p, q);
                    if let Some(i) = d2reg::field::lookup(&f.grid, &f.top, &f.cells, x) {
                        c += i as f64;
                    }
                }
            }
            9 => {
                for &q in &pts {
                    if let Some((_, i, d)) = d2reg::cpu::linearize::correspond(&p, &f, q) {
                        c += d as f64 + i as f64;
                    }
                }
            }
            _ => c += d2reg::cpu::linearize::linearize_serial(&f, &pts, &p).cost,
        }
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let med = times[times.len() / 2];
    eprintln!(
        "mode {mode}: checksum {c:.6e}; median {:.2} ms, fastest {:.2} ms per pass of {} points \
         ({:.1} M points/s at the median, 1 thread)",
        med * 1e3,
        times[0] * 1e3,
        pts.len(),
        pts.len() as f64 / med * 1e-6
    );
}
