//! The three metrics compared on the bunny pairs from the same starts: success rate, iterations
//! until the pose settles, and how often the iteration cap is hit. Prints a markdown table.
//!
//!     cargo run --release --example metric_study [-- --voxel 0.001]

use d2reg::cpu::CpuBackend;
use d2reg::registration::prepare_target;
use d2reg::{register_with, Metric, RegistrationOptions};

#[path = "common/bunny.rs"]
mod bunny;
use bunny::{load, pose, starts, voxel_arg, Tally};

fn main() -> Result<(), d2reg::Error> {
    let voxel = voxel_arg();
    let starts_per_angle = 8;
    let angles = [5.0, 15.0, 30.0, 45.0];
    let mut target = load("bun000.ply", voxel)?;
    prepare_target(&mut target, Metric::Quadric)?;
    println!("| pair | start angle | metric | success | median iterations (successes) | cap hit |");
    println!("|---|---|---|---|---|---|");
    for src_name in ["bun045.ply", "bun315.ply"] {
        let source = load(src_name, voxel)?;
        let truth = pose("bun000.ply").inverse() * pose(src_name);
        for &deg in &angles {
            let starts = starts(&target, &truth, deg, starts_per_angle);
            for metric in Metric::ALL {
                let mut t = Tally::default();
                for init in &starts {
                    let mut be = CpuBackend::new(None)?;
                    let opts = RegistrationOptions::default()
                        .metric(metric)
                        .initial(*init)
                        .max_iterations(100);
                    t.add(&register_with(&mut be, &source, &target, &opts)?, &truth);
                }
                let (ok, cap, med) = (t.ok, t.cap, t.median());
                println!("| {src_name} → bun000 | {deg}° | {metric} | {ok}/{starts_per_angle} | {med} | {cap} |");
            }
        }
    }
    Ok(())
}
