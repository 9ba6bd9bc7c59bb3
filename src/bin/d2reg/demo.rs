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
    if !(args.angle.is_finite() && args.angle.abs() <= 180.0) {
        return Err(d2reg::Error::InvalidInput(format!(
            "--angle must be between -180 and 180 degrees, got {}",
            args.angle
        )));
    }
    // Past a fiftieth of the size (a standard deviation of 0.04 on a 2-unit surface whose
    // bumps are 0.2 high) the noise buries the surface's shape: nothing left to show.
    if !(0.0..=0.02).contains(&args.noise) {
        return Err(d2reg::Error::InvalidInput(format!(
            "--noise must be between 0 and 0.02 (a fraction of the model's size), got {}",
            args.noise
        )));
    }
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
    // Per metric: iterations, and whether it reached the truth.
    let mut outcomes = Vec::new();
    for metric in Metric::ALL {
        let mut backend = CpuBackend::new(None)?;
        let opts = RegistrationOptions::default().metric(metric);
        let r = d2reg::register_with(&mut backend, &scan, &model, &opts)?;
        let (dr, dt) = se3::distance(&r.transform, &truth);
        // Near the truth: within a tenth of a degree and a thousandth of the size, widened
        // with the noise (at the largest --noise the errors grow to about a degree). A stage
        // can converge to another pose (a wide start), which the demo, knowing the truth, names.
        let outcome = if !r.converged {
            Outcome::NotConverged
        } else if dr.to_degrees() < 0.1 + 50.0 * args.noise && dt < 2e-3 + args.noise {
            Outcome::Reached
        } else {
            Outcome::Elsewhere
        };
        outcomes.push((metric, r.iterations, outcome, dr.to_degrees()));
        println!(
            "{:<8} {:>10} {:>12.4} {:>11.6} {:>9.3} {:>8.5} {:>9.1}{}",
            metric.to_string(),
            r.iterations,
            dr.to_degrees(),
            dt,
            r.fitness,
            r.rmse,
            r.timings.total,
            match outcome {
                Outcome::NotConverged => "  (not converged)",
                Outcome::Elsewhere => "  (converged, away from the truth)",
                Outcome::Reached => "",
            }
        );
    }
    println!();
    println!("{}", summary(&outcomes));
    Ok(())
}

/// One metric's run: iterations, outcome, rotation error in degrees.
type Row = (Metric, usize, Outcome, f64);

/// The closing sentence, from what the metrics did (point-to-point first).
fn summary(outcomes: &[Row]) -> String {
    let list = |pick: &dyn Fn(Outcome) -> bool, what: &dyn Fn(&Row) -> String| {
        outcomes
            .iter()
            .filter(|o| pick(o.2))
            .map(what)
            .collect::<Vec<_>>()
            .join(", ")
    };
    let reached = list(&|o| o == Outcome::Reached, &|o| {
        format!("{} ({} iterations)", o.0, o.1)
    });
    let missed = list(&|o| o != Outcome::Reached, &|o| {
        let why = match o.2 {
            Outcome::NotConverged => "did not converge",
            _ => "converged",
        };
        format!(
            "{} ({why} after {} iterations, {:.2}° from the truth)",
            o.0, o.1, o.3
        )
    });
    let mut text = String::new();
    if !reached.is_empty() {
        text += &format!("Reached the true pose: {reached}. ");
    }
    if !missed.is_empty() {
        text += &format!("Not reached: {missed}. ");
    }
    // The claim the demo exists to show, made only when this run shows it.
    let point = outcomes[0];
    let others = &outcomes[1..];
    if others.iter().all(|o| o.2 == Outcome::Reached)
        && (point.2 != Outcome::Reached || others.iter().all(|o| 2 * o.1 <= point.1))
    {
        text += "Point-to-plane and the curvature-aware quadric settle in far fewer iterations \
                 than point-to-point.";
    } else if !missed.is_empty() {
        text += "A smaller --angle or --noise is nearer the basin.";
    }
    text.trim_end().to_string()
}

/// How a metric's registration ended, against the known truth.
#[derive(Clone, Copy, PartialEq)]
enum Outcome {
    Reached,
    NotConverged,
    Elsewhere,
}
