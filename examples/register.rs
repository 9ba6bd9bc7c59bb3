//! Registers two point cloud files with the library and prints the result.
//!
//!     cargo run --release --example register -- SOURCE TARGET
//!
//! Without arguments it uses the bunny pair in `../shared/data`.

use std::path::PathBuf;

use d2reg::preprocess::remove_zeros;
use d2reg::{io, register, se3, Metric, RegistrationOptions};

fn main() -> Result<(), d2reg::Error> {
    let mut args = std::env::args().skip(1);
    let data = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny"
    ));
    let source = args
        .next()
        .map(PathBuf::from)
        .unwrap_or_else(|| data.join("bun045.ply"));
    let target = args
        .next()
        .map(PathBuf::from)
        .unwrap_or_else(|| data.join("bun000.ply"));
    let src = remove_zeros(&io::read(&source)?.cloud).0;
    let tgt = remove_zeros(&io::read(&target)?.cloud).0;
    let r = register(
        &src,
        &tgt,
        &RegistrationOptions::default().metric(Metric::Quadric),
    )?;
    let (rot, trans) = se3::magnitude(&r.transform);
    println!("T_target_source = {:?}", se3::to_matrix(&r.transform));
    println!(
        "motion {:.3} deg, {:.5}; converged {} ({:?}) in {} iterations",
        rot.to_degrees(),
        trans,
        r.converged,
        r.reason,
        r.iterations
    );
    println!(
        "fitness {:.3}, inlier rmse {:.6}, {:.1} ms",
        r.fitness, r.rmse, r.timings.total
    );
    Ok(())
}
