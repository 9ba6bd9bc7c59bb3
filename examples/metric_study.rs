//! The three metrics compared on the bunny pairs from the same starts: success rate, iterations
//! until the pose settles, and how often the iteration cap is hit. Prints a markdown table.
//!
//!     cargo run --release --example metric_study [-- --voxel 0.001]

use std::path::PathBuf;

use d2reg::cpu::CpuBackend;
use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, register_with, se3, Metric, PointCloud, RegistrationOptions};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny"
    ))
    .join(rel)
}

fn pose(name: &str) -> Isometry3<f64> {
    let conf = std::fs::read_to_string(data("bun.conf")).expect("bun.conf");
    let line = conf
        .lines()
        .find(|l| l.starts_with("bmesh") && l.contains(name))
        .expect("pose line");
    let v: Vec<f64> = line
        .split_whitespace()
        .skip(2)
        .map(|t| t.parse().expect("number"))
        .collect();
    let q = UnitQuaternion::from_quaternion(Quaternion::new(v[6], -v[3], -v[4], -v[5]));
    Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), q)
}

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
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(deg as u64);
            let starts: Vec<Isometry3<f64>> = (0..starts_per_angle)
                .map(|_| {
                    let axis = Vector3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    )
                    .normalize();
                    let w = axis * f64::to_radians(deg);
                    // Rotate about the target's centroid so that the start angle is the only error.
                    let c = target.centroid().unwrap_or_default().as_dvec3() + target.origin();
                    let c = Vector3::new(c.x, c.y, c.z);
                    let r = se3::exp(&Vector6::new(w.x, w.y, w.z, 0.0, 0.0, 0.0));
                    let about_c = Translation3::from(c) * r * Translation3::from(-c);
                    about_c * truth
                })
                .collect();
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
