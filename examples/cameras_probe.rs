//! Probe: the particle filter and the ML estimator on one simulated room, errors against the
//! truth at checkpoints and per pair.
//! `cargo run --release --example cameras_probe -- SIGMA_DEPTH SIGMA_IMAGE STEPS SEED PARTICLES`.
use d2reg::cameras::{
    eval, ml, simulate, FilterOptions, LikelihoodEngine, MlOptions, Noise, SimOptions,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().collect();
    let sd: f64 = a.get(1).map_or(Ok(0.02), |s| s.parse())?;
    let si: f64 = a.get(2).map_or(Ok(0.005), |s| s.parse())?;
    let steps: usize = a.get(3).map_or(Ok(500), |s| s.parse())?;
    let seed: u64 = a.get(4).map_or(Ok(1), |s| s.parse())?;
    let particles: usize = a.get(5).map_or(Ok(2000), |s| s.parse())?;
    let noise = Noise {
        sigma_image: si,
        sigma_depth: sd,
    };
    let (obs, truth) = simulate(&SimOptions::default().steps(steps).noise(noise).seed(seed))?;
    let t0 = std::time::Instant::now();
    let sol = ml::estimate(&obs, &MlOptions::default().noise(noise))?;
    let ml_ms = t0.elapsed().as_secs_f64() * 1e3;
    let init: Vec<_> = sol.initial.iter().map(|p| Some(*p)).collect();
    let poses: Vec<_> = sol.poses.iter().map(|p| Some(*p)).collect();
    println!("kabsch {:?}", eval::mean_error(&init, &truth));
    println!(
        "ml     {:?} ({} it, {ml_ms:.1} ms)",
        eval::mean_error(&poses, &truth),
        sol.iterations
    );
    for beta in [0.01, 0.0] {
        let mut pf = d2reg::cameras::ParticleFilter::new(
            4,
            FilterOptions::default()
                .noise(noise)
                .beta(beta)
                .seed(seed)
                .particles(particles),
            LikelihoodEngine::Cpu,
        )?;
        let t0 = std::time::Instant::now();
        for (k, row) in obs.at.iter().enumerate() {
            pf.step(row)?;
            if (k + 1) % 100 == 0 {
                println!(
                    "pf beta {beta} step {} {:?}",
                    k + 1,
                    eval::mean_error(&pf.poses_from_zero(), &truth)
                );
            }
        }
        println!(
            "pf {:.2} ms/step",
            t0.elapsed().as_secs_f64() * 1e3 / obs.at.len() as f64
        );
        for (i, j, e) in pf.estimates() {
            if let Some(e) = e {
                let err = eval::pose_error(&e.transform, &truth.relative(i, j));
                println!(
                    "  pair {i}-{j}: {:.1} mm {:.2} deg",
                    err.position_mm, err.rotation_deg
                );
            }
        }
    }
    Ok(())
}
