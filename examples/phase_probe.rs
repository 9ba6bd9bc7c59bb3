//! Where the end-to-end time goes, phase by phase, on the LiDAR pair at 0.10 m (the pair and
//! preprocessing of `peer_compare`, identity start, plane metric): medians of 15 runs.
//!
//!     cargo run --release --example phase_probe -- [threads]
use std::time::Instant;

use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, Metric, RegistrationOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let threads: usize = std::env::args()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/fast_gicp/");
    let src0 = io::read(std::path::Path::new(&format!("{dir}251371071.pcd")))?.cloud;
    let tgt0 = io::read(std::path::Path::new(&format!("{dir}251370668.pcd")))?.cloud;
    let names = [
        "voxel source",
        "voxel target",
        "normals",
        "register",
        "(field)",
        "(iterations)",
        "total",
    ];
    let mut t: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    for _ in 0..15 {
        pool.install(|| -> Result<(), d2reg::Error> {
            let t0 = Instant::now();
            let src = voxel_downsample(&src0, 0.10)?;
            let t1 = Instant::now();
            let mut tgt = voxel_downsample(&tgt0, 0.10)?;
            let t2 = Instant::now();
            prepare_target(&mut tgt, Metric::Plane)?;
            let t3 = Instant::now();
            let mut be = d2reg::cpu::CpuBackend::new(None)?;
            let opts = RegistrationOptions::default().metric(Metric::Plane);
            let r = d2reg::register_with(&mut be, &src, &tgt, &opts)?;
            let t4 = Instant::now();
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            for (k, v) in [
                ms(t0, t1),
                ms(t1, t2),
                ms(t2, t3),
                ms(t3, t4),
                r.timings.field,
                r.timings.register,
                ms(t0, t4),
            ]
            .into_iter()
            .enumerate()
            {
                t[k].push(v);
            }
            Ok(())
        })?;
    }
    println!("threads {threads}, medians of 15 runs (ms)");
    for (name, v) in names.iter().zip(&mut t) {
        v.sort_by(f64::total_cmp);
        println!("  {name:14} {:7.2}", v[v.len() / 2]);
    }
    Ok(())
}
