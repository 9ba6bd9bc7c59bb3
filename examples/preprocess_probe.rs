//! The CLI's preprocessing of the LiDAR pair (`d2reg register source.ply target.ply --voxel V
//! --threads T`, default quadric metric), phase by phase: medians of `runs` runs.
//!
//!     cargo run --release --example preprocess_probe -- [threads] [voxel] [runs] [metric]
//!
//! "cli preprocess" is what the CLI's `timings_ms.preprocess` times (both clouds' zero filter
//! and downsampling side by side, then the target's normals and curvatures); the other rows
//! time each phase alone, one after the other.
use std::time::Instant;

use d2reg::preprocess::{remove_zeros, voxel_downsample};
use d2reg::registration::prepare_target;
use d2reg::{io, Metric};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let arg = |i: usize| std::env::args().nth(i);
    let threads: usize = arg(1).and_then(|v| v.parse().ok()).unwrap_or(2);
    let voxel: f64 = arg(2).and_then(|v| v.parse().ok()).unwrap_or(0.1);
    let runs: usize = arg(3).and_then(|v| v.parse().ok()).unwrap_or(15);
    let metric: Metric = arg(4).map_or(Ok(Metric::Quadric), |m| m.parse())?;
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/small_gicp/");
    let src0 = io::read(std::path::Path::new(&format!("{dir}source.ply")))?.cloud;
    let tgt0 = io::read(std::path::Path::new(&format!("{dir}target.ply")))?.cloud;
    let names = [
        "cli preprocess",
        "zeros (both)",
        "voxel source",
        "voxel target",
        "prepare target",
    ];
    let mut t: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let ms = |a: Instant| a.elapsed().as_secs_f64() * 1e3;
    let mut sizes = (0, 0);
    let mut faults = Vec::new();
    d2reg::cpu::in_pool(Some(threads), || -> Result<(), d2reg::Error> {
        for _ in 0..runs {
            let t0 = Instant::now();
            let prep = |c: &d2reg::PointCloud, target: bool| {
                let mut c = voxel_downsample(&remove_zeros(c).0, voxel)?;
                if target {
                    prepare_target(&mut c, metric)?;
                }
                Ok::<_, d2reg::Error>(c)
            };
            let f0 = minor_faults();
            let (s, g) = rayon::join(|| prep(&src0, false), || prep(&tgt0, true));
            t[0].push(ms(t0));
            faults.push(minor_faults() - f0);
            sizes = (s?.len(), g?.len());
            let t0 = Instant::now();
            let (s, g) = (remove_zeros(&src0).0, remove_zeros(&tgt0).0);
            t[1].push(ms(t0));
            let t0 = Instant::now();
            voxel_downsample(&s, voxel)?;
            t[2].push(ms(t0));
            let t0 = Instant::now();
            let mut g = voxel_downsample(&g, voxel)?;
            t[3].push(ms(t0));
            let t0 = Instant::now();
            prepare_target(&mut g, metric)?;
            t[4].push(ms(t0));
        }
        Ok(())
    })??;
    println!(
        "threads {threads}, voxel {voxel}, {metric}: {} source, {} target points; medians of \
         {runs} runs (ms)",
        sizes.0, sizes.1
    );
    println!(
        "  minor page faults in cli preprocess: first run {}, then {:?}",
        faults[0],
        &faults[1..]
    );
    for (name, v) in names.iter().zip(&mut t) {
        let first = v[0];
        v.sort_by(f64::total_cmp);
        println!(
            "  {name:16} {:7.2}   (first {first:.2}, min {:.2}, max {:.2})",
            v[v.len() / 2],
            v[0],
            v[v.len() - 1]
        );
    }
    Ok(())
}

/// Minor page faults of this process so far (Linux: field 10 of /proc/self/stat; 0 elsewhere).
fn minor_faults() -> u64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = &s[s.rfind(')')? + 2..];
            rest.split_whitespace().nth(7)?.parse().ok()
        })
        .unwrap_or(0)
}
