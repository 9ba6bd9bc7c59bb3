//! FPFH on 3DMatch fragments as the global search computes it (the data-derived voxel, normals
//! toward the centroid, radius 5 voxels, at most 100 neighbours) and their matching: medians of
//! `runs` runs, and checksums of the descriptors' bits and of the matches, so that a faster
//! version can show it computes the same.
//!
//!     cargo run --release --example fpfh_probe -- [threads] [runs]
use std::time::Instant;

use d2reg::global::{
    compute_fpfh, default_voxel, match_features, prepare_features_cloud, FeatureNormals,
    MatchOptions,
};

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
        clouds.push((
            path,
            prepare_features_cloud(&c, voxel, FeatureNormals::default())?,
            voxel,
        ));
    }
    d2reg::cpu::in_pool(Some(threads), || -> Result<(), d2reg::Error> {
        let mut feats = Vec::new();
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
                if feats.len() < clouds.len() && t.len() == runs {
                    feats.push(f);
                }
            }
            t.sort_by(f64::total_cmp);
            println!(
                "{path}: {} points, voxel {voxel:.4}: FPFH {:.2} ms (min {:.2}), checksum {sum:016x}",
                c.len(),
                t[t.len() / 2],
                t[0]
            );
        }
        // Matching the two fragments' descriptors (different scenes: only the time and the
        // checksum mean anything), 3,000 matches as the global search asks for.
        let mut t = Vec::new();
        let mut sum = 0u64;
        for _ in 0..runs {
            let t0 = Instant::now();
            let m = match_features(&feats[0], &feats[1], &MatchOptions::default().max(3000));
            t.push(t0.elapsed().as_secs_f64() * 1e3);
            sum = m.iter().fold(0u64, |s, m| {
                s.wrapping_mul(1_000_003)
                    .wrapping_add(((m.source as u64) << 32) | m.target as u64)
                    .wrapping_add(m.ratio.to_bits() as u64)
            });
        }
        t.sort_by(f64::total_cmp);
        println!(
            "matching {} x {}: {:.2} ms (min {:.2}), checksum {sum:016x}",
            feats[0].len(),
            feats[1].len(),
            t[t.len() / 2],
            t[0]
        );
        Ok(())
    })??;
    Ok(())
}
