//! Times the surface-estimation pass and its parts on one thread: run under
//! `perf stat -e task-clock` for CPU time when the machine is shared.
//!
//! `cargo run --release --example surface_probe -- [tree|knn20|knn30|normals|both] [reps]`

use std::time::Instant;

use d2reg::preprocess::{
    estimate_normals, estimate_normals_and_curvatures, remove_zeros, CurvatureOptions, KdTree,
    NormalOptions, Orientation,
};
use glam::DVec3;

fn main() {
    let mut args = std::env::args().skip(1);
    let what = args.next().unwrap_or_else(|| "both".into());
    let reps: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(10);
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/small_gicp/target.ply"
    );
    let cloud = d2reg::io::read(std::path::Path::new(path))
        .expect("read")
        .cloud;
    let cloud = remove_zeros(&cloud).0;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let nopts = NormalOptions::default().orientation(Orientation::Viewpoint(DVec3::ZERO));
    let mut times = Vec::new();
    let mut sink = 0usize;
    for _ in 0..reps {
        let t = Instant::now();
        pool.install(|| match what.as_str() {
            "tree" => sink += KdTree::new(cloud.positions()).len(),
            "knn20" | "knn30" => {
                let k = if what == "knn20" { 20 } else { 30 };
                let tree = KdTree::new(cloud.positions());
                sink += tree.self_knn_map(k, |_, nb| nb.len()).len();
            }
            "normals" => {
                let mut c = cloud.clone();
                estimate_normals(&mut c, &nopts).expect("normals");
                sink += c.len();
            }
            _ => {
                let mut c = cloud.clone();
                estimate_normals_and_curvatures(&mut c, &nopts, &CurvatureOptions::default())
                    .expect("both");
                sink += c.len();
            }
        });
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "{what}: {} points, median {:.1} ms, min {:.1} ms over {reps} ({sink})",
        cloud.len(),
        times[reps / 2],
        times[0]
    );
}
