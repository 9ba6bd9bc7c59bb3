//! SC² on real matches as the global search runs it: two 3DMatch fragment pairs of redkitchen
//! (one with a large overlap, one with a small one), their FPFH matches (3,000, the global
//! search's settings), then `sc2` with the global search's options, `runs` times: the median
//! time and a checksum of the hypotheses' bits, so that a faster version can show it computes
//! the same. Also a target for `perf record` that holds SC² alone.
//!
//!     cargo run --release --example sc2_probe -- [threads] [runs]
use std::time::Instant;

use d2reg::global::{
    compute_fpfh, default_voxel, match_features, prepare_features_cloud, sc2, FeatureNormals,
    MatchOptions, Sc2Options,
};
use nalgebra::Point3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize| std::env::args().nth(i);
    let threads: usize = arg(1).and_then(|v| v.parse().ok()).unwrap_or(2);
    let runs: usize = arg(2).and_then(|v| v.parse().ok()).unwrap_or(15);
    let dir = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/3dmatch/fragments/7-scenes-redkitchen/"
    );
    let read = |i: usize| d2reg::io::read(format!("{dir}cloud_bin_{i}.ply")).map(|r| r.cloud);
    d2reg::cpu::in_pool(Some(threads), || -> Result<(), d2reg::Error> {
        for (i, j) in [(0, 1), (0, 5)] {
            let (target, source) = (read(i)?, read(j)?);
            let voxel = default_voxel(&source)?.max(default_voxel(&target)?);
            let (s, t) = (
                prepare_features_cloud(&source, voxel, FeatureNormals::default())?,
                prepare_features_cloud(&target, voxel, FeatureNormals::default())?,
            );
            let radius = (5.0 * voxel) as f32;
            let (fs, ft) = (
                compute_fpfh(&s, radius, 100)?,
                compute_fpfh(&t, radius, 100)?,
            );
            let m = match_features(&fs, &ft, &MatchOptions::default().max(3000));
            let corr: Vec<(u32, u32)> = m.iter().map(|m| (m.source, m.target)).collect();
            let world = |c: &d2reg::PointCloud| -> Vec<Point3<f64>> {
                c.world_points().into_iter().map(Point3::from).collect()
            };
            let (sw, tw) = (world(&s), world(&t));
            let opts = Sc2Options::default()
                .inlier_distance(2.0 * voxel)
                .seeds(100)
                .seed_spacing(2.0 * voxel)
                .consensus(30)
                .keep(100);
            let mut times = Vec::new();
            let mut sum = 0u64;
            let mut count = 0;
            for _ in 0..runs {
                let t0 = Instant::now();
                let h = sc2(&sw, &tw, &corr, &opts)?;
                times.push(t0.elapsed().as_secs_f64() * 1e3);
                count = h.len();
                sum = h.iter().fold(0u64, |s, h| {
                    let m = h.transform.to_homogeneous();
                    m.iter()
                        .fold(s, |s, x| {
                            s.wrapping_mul(1_000_003).wrapping_add(x.to_bits())
                        })
                        .wrapping_add(h.inliers as u64)
                });
            }
            times.sort_by(f64::total_cmp);
            println!(
                "redkitchen {j} -> {i}: {} matches, {count} hypotheses: SC² {:.2} ms (min {:.2}), checksum {sum:016x}",
                corr.len(),
                times[times.len() / 2],
                times[0]
            );
        }
        Ok(())
    })??;
    Ok(())
}
