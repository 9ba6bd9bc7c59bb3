//! The field builds of the LiDAR pair's registration, one at a time on one thread: the target
//! of `peer_compare` (0.10 m voxel, plane normals) and the fields its default schedule builds
//! (coarse: 0.75 m cells, 3-cell band; fine: 0.15 m cells, 0.225 m band), plus a fine field
//! with a 1-cell band. Medians of 21 builds.
//!
//!     cargo run --release --example field_probe
use std::sync::Arc;
use std::time::Instant;

use d2reg::field::{FieldOptions, Model, SquaredDistanceField};
use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, Metric};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/fast_gicp/");
    let tgt0 = io::read(std::path::Path::new(&format!("{dir}251370668.pcd")))?.cloud;
    let mut tgt = voxel_downsample(&tgt0, 0.10)?;
    prepare_target(&mut tgt, Metric::Plane)?;
    let model = Arc::new(Model::from_cloud(&tgt)?);
    // The schedule's cells and bands on this pair (`d2reg register --json` lists them).
    let (coarse, fine) = (0.749_233_8_f32, 0.149_846_76_f32);
    for (cell, band) in [(coarse, 3.0 * coarse), (fine, 1.5 * fine), (fine, fine)] {
        let o = FieldOptions {
            cell,
            band,
            max_bytes: 1 << 32,
        };
        let mut ms = Vec::new();
        let mut bricks = 0;
        for _ in 0..21 {
            let t = Instant::now();
            let f = pool.install(|| SquaredDistanceField::build(model.clone(), &o))?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
            bricks = f.cells.len() / d2reg::field::BRICK_CELLS as usize;
        }
        ms.sort_by(f64::total_cmp);
        println!(
            "cell {cell:.4} band {band:.4}: {bricks} band bricks, {:.2} ms (median of 21)",
            ms[10]
        );
    }
    Ok(())
}
