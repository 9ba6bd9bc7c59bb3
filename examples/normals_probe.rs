//! The target normals of the LiDAR pair at 0.10 m (`prepare_target`, plane metric, as
//! `phase_probe` times them): median and fastest of `runs` runs, for A/B comparisons of the
//! neighbour search.
//!
//!     cargo run --release --example normals_probe -- [threads] [runs]
use std::time::Instant;

use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, Metric};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize, d: usize| {
        std::env::args()
            .nth(i)
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let (threads, runs) = (arg(1, 1), arg(2, 40));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/fast_gicp/");
    let tgt0 = io::read(std::path::Path::new(&format!("{dir}251370668.pcd")))?.cloud;
    let tgt = voxel_downsample(&tgt0, 0.10)?;
    let mut t = Vec::with_capacity(runs);
    let mut check = 0.0f64;
    for _ in 0..runs {
        let mut c = tgt.clone();
        let t0 = Instant::now();
        pool.install(|| prepare_target(&mut c, Metric::Plane))?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
        check = c
            .normals()
            .map_or(0.0, |n| n.iter().map(|v| v.x.abs() as f64).sum());
    }
    t.sort_by(f64::total_cmp);
    println!(
        "{} points, {threads} thread(s): median {:.2} ms, fastest {:.2} ms (checksum {check:.6})",
        tgt.len(),
        t[t.len() / 2],
        t[0]
    );
    Ok(())
}
