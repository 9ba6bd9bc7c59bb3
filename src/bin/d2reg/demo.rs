//! `d2reg demo`: registration on a built-in surface, no files needed.

use d2reg::cpu::CpuBackend;
use d2reg::{se3, synthetic, Metric, RegistrationOptions};
use nalgebra::Vector6;

/// Arguments of `d2reg demo`.
#[derive(clap::Args)]
pub struct DemoArgs {
    /// Rotation of the scan away from the truth, degrees.
    #[arg(long, default_value_t = 12.0)]
    pub angle: f64,
    /// Noise along the normal, as a fraction of the model's size.
    #[arg(long, default_value_t = 0.001)]
    pub noise: f64,
    /// Random seed of the scan.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

pub fn run(args: &DemoArgs) -> Result<(), d2reg::Error> {
    let model = synthetic::model(160);
    let a = args.angle.to_radians();
    // A motion about a tilted axis with a translation of a few percent of the size (2 units).
    let axis = nalgebra::Vector3::new(0.3, -0.5, 0.8).normalize() * a;
    let motion = se3::exp(&Vector6::new(axis.x, axis.y, axis.z, 0.06, -0.04, 0.05));
    let scan = synthetic::scan(20_000, -0.5, args.noise * 2.0, &motion, args.seed);
    let truth = motion.inverse();
    let (tr, tt) = se3::magnitude(&truth);
    println!(
        "d2reg demo: a curved surface (2 x 2 units, {} samples with exact normals and curvatures)",
        model.len()
    );
    println!(
        "and a partial scan of it ({} points over 75% of the surface, noise {:.4} units), moved by {:.2} deg and {:.4} units.",
        scan.len(),
        args.noise * 2.0,
        tr.to_degrees(),
        tt
    );
    println!();
    println!(
        "{:<8} {:>10} {:>12} {:>11} {:>9} {:>8} {:>9}",
        "metric", "iterations", "rot err deg", "trans err", "fitness", "rmse", "ms"
    );
    for metric in Metric::ALL {
        let mut backend = CpuBackend::new(None)?;
        let opts = RegistrationOptions {
            metric,
            ..Default::default()
        };
        let r = d2reg::register_with(&mut backend, &scan, &model, &opts)?;
        let (dr, dt) = se3::distance(&r.transform, &truth);
        println!(
            "{:<8} {:>10} {:>12.4} {:>11.6} {:>9.3} {:>8.5} {:>9.1}{}",
            metric.to_string(),
            r.iterations,
            dr.to_degrees(),
            dt,
            r.fitness,
            r.rmse,
            r.timings.total,
            if r.converged { "" } else { "  (not converged)" }
        );
    }
    println!();
    println!("Point-to-plane and the curvature-aware quadric settle in far fewer iterations than point-to-point.");
    Ok(())
}
