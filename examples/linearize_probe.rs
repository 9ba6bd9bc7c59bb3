//! Instruction-count probe of the CPU linearize stage (run under callgrind).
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
    let metric: u32 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(2);
    let p = d2reg::cpu::linearize::LinearizeParams::new(
        &nalgebra::Isometry3::identity(),
        3.0 * s,
        metric,
        0,
        1.0,
        pts.len() as u32,
    );
    // Passes: 3 by default (enough for callgrind), more for timing (median reported).
    let passes: usize = std::env::args()
        .nth(2)
        .and_then(|a| a.parse().ok())
        .unwrap_or(3);
    let mut c = 0.0;
    let mut times = Vec::new();
    for _ in 0..passes {
        let t0 = std::time::Instant::now();
        c += d2reg::cpu::linearize::linearize_serial(&f, &pts, &p).cost;
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let med = times[times.len() / 2];
    eprintln!(
        "cost {c:.6e}; median {:.2} ms per pass of {} points ({:.1} M points/s, 1 thread)",
        med * 1e3,
        pts.len(),
        pts.len() as f64 / med * 1e-6
    );
}
