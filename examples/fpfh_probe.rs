//! FPFH on 3DMatch fragments as the global search computes it (the data-derived voxel, normals
//! toward the centroid, radius 5 voxels, at most 100 neighbours): medians of `runs` runs, and a
//! checksum of the descriptors' bits, so that a faster version can show it computes the same.
//!
//!     cargo run --release --example fpfh_probe -- [threads] [runs]
use std::time::Instant;

use d2reg::global::{compute_fpfh, default_voxel, prepare_features_cloud};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize| std::env::args().nth(i);
    let threads: usize = arg(1).and_then(|v| v.parse().ok()).unwrap_or(2);
    let runs: usize = arg(2).and_then(|v| v.parse().ok()).unwrap_or(15);
    let dir = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/3dmatch/fragments/"
    );
    let mut clouds = Vec::new();
    for (scene, i) in [
        ("7-scenes-redkitchen", 0),
        ("sun3d-home_at-home_at_scan1_2013_jan_1", 20),
    ] {
        let path = format!("{dir}{scene}/cloud_bin_{i}.ply");
        let c = d2reg::io::read(std::path::Path::new(&path))?.cloud;
        let voxel = default_voxel(&c)?;
        clouds.push((path, prepare_features_cloud(&c, voxel)?, voxel));
    }
    d2reg::cpu::in_pool(Some(threads), || -> Result<(), d2reg::Error> {
        for (path, c, voxel) in &clouds {
            let radius = (5.0 * voxel) as f32;
            let mut t = Vec::new();
            let mut sum = 0u64;
            for _ in 0..runs {
                let t0 = Instant::now();
                let f = compute_fpfh(c, radius, 100)?;
                t.push(t0.elapsed().as_secs_f64() * 1e3);
                sum = f.iter().flatten().fold(0u64, |s, x| {
                    s.wrapping_mul(1_000_003).wrapping_add(x.to_bits() as u64)
                });
            }
            t.sort_by(f64::total_cmp);
            println!(
                "{path}: {} points, voxel {voxel:.4}: FPFH {:.2} ms (min {:.2}), checksum {sum:016x}",
                c.len(),
                t[t.len() / 2],
                t[0]
            );
        }
        Ok(())
    })??;
    Ok(())
}
