//! The three metrics compared on the bunny pairs from the same starts: success rate, iterations
//! until the pose settles, and how often the iteration cap is hit. Prints a markdown table.
//!
//!     cargo run --release --example metric_study [-- --voxel 0.001]

use d2reg::cpu::CpuBackend;
use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, register_with, se3, Metric, PointCloud, RegistrationOptions};

#[path = "common/bunny.rs"]
mod bunny;
use bunny::{data, pose, starts};

fn main() -> Result<(), d2reg::Error> {
    let voxel: Option<f64> = std::env::args()
        .skip_while(|a| a != "--voxel")
        .nth(1)
        .and_then(|v| v.parse().ok());
    let starts_per_angle = 8;
    let angles = [5.0, 15.0, 30.0, 45.0];
    let load = |n: &str| -> Result<PointCloud, d2reg::Error> {
        let c = io::read(&data(n))?.cloud;
        Ok(match voxel {
            Some(v) => voxel_downsample(&c, v)?,
            None => c,
        })
    };
    let mut target = load("bun000.ply")?;
    prepare_target(&mut target, Metric::Quadric)?;
    println!("| pair | start angle | metric | success | median iterations (successes) | cap hit |");
    println!("|---|---|---|---|---|---|");
    for src_name in ["bun045.ply", "bun315.ply"] {
        let source = load(src_name)?;
        let truth = pose("bun000.ply").inverse() * pose(src_name);
        for &deg in &angles {
            let starts = starts(&target, &truth, deg, starts_per_angle);
            for metric in Metric::ALL {
                let (mut ok, mut cap, mut its) = (0, 0, Vec::new());
                for init in &starts {
                    let mut be = CpuBackend::new(None)?;
                    let opts = RegistrationOptions {
                        metric,
                        initial: *init,
                        max_iterations: 100,
                        ..Default::default()
                    };
                    let r = register_with(&mut be, &source, &target, &opts)?;
                    let (dr, dt) = se3::distance(&r.transform, &truth);
                    cap += r.hit_iteration_cap as usize;
                    if dr.to_degrees() < 1.0 && dt < 2e-3 {
                        ok += 1;
                        its.push(r.iterations);
                    }
                }
                its.sort_unstable();
                let med = its
                    .get(its.len() / 2)
                    .map_or("–".to_string(), |v| v.to_string());
                println!("| {src_name} → bun000 | {deg}° | {metric} | {ok}/{starts_per_angle} | {med} | {cap} |");
            }
        }
    }
    Ok(())
}
