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
    let t0 = std::time::Instant::now();
    let mut c = 0.0;
    for _ in 0..3 {
        c += d2reg::cpu::linearize::linearize_serial(&f, &pts, &p).cost;
    }
    eprintln!("{c} {:?} per pass", t0.elapsed() / 3);
}
