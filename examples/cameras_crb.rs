//! The low-noise acceptance of issue 22 against the Cramér-Rao bound: over seeds, the ML
//! estimator's errors of `⁰T_j` beside the covariance it reports (the inverse of the information
//! matrix at the solution, camera block marginal). Prints per pose the position error, the
//! reported 1σ of the position (`√tr Σ_t`), the normalised error `ξᵀ Σ⁻¹ ξ` (χ² with 6 degrees of
//! freedom if the covariance is right), and the probability, under the reported Gaussian, that
//! the position error exceeds 5 mm or the rotation error 0.1° (Monte Carlo, 20,000 draws).
//!
//! `cargo run --release --example cameras_crb -- [SEEDS] [STEPS]`
use d2reg::cameras::{eval, ml, simulate, MlOptions, Noise, SimOptions};
use nalgebra::Vector6;
use rand::{Rng, SeedableRng};

/// A standard normal draw (Box-Muller).
fn gaussian(rng: &mut impl Rng) -> f64 {
    let u: f64 = rng.random::<f64>().max(1e-300);
    let v: f64 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().collect();
    let seeds: u64 = a.get(1).map_or(Ok(20), |s| s.parse())?;
    let steps: usize = a.get(2).map_or(Ok(500), |s| s.parse())?;
    let noise = Noise {
        sigma_image: 0.005,
        sigma_depth: 0.02,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (mut nees, mut over_obs, mut over_pred, mut n) = (Vec::new(), 0usize, 0.0, 0usize);
    let (mut rot_over_obs, mut rot_over_pred, mut any_over_pred) = (0usize, 0.0, 0.0);
    let mut pos = Vec::new();
    for seed in 1..=seeds {
        let (obs, truth) = simulate(&SimOptions::default().steps(steps).noise(noise).seed(seed))?;
        let sol = ml::estimate(&obs, &MlOptions::default().noise(noise))?;
        for j in 1..truth.cameras.len() {
            let r = sol.relative(0, j);
            let t_true = truth.relative(0, j);
            let e = eval::pose_error(&r.transform, &t_true);
            let xi = d2reg::se3::log(&(t_true * r.transform.inverse()));
            let c = r.covariance;
            let q = (xi.transpose() * c.try_inverse().ok_or("singular")? * xi)[0];
            let sd_t = (c[(3, 3)] + c[(4, 4)] + c[(5, 5)]).sqrt() * 1e3;
            // Draws from the reported Gaussian: how often would an estimator at exactly this
            // covariance miss 5 mm or 0.1°?
            let l = c.cholesky().ok_or("not positive definite")?.l();
            let draws = 20_000;
            let (mut miss_t, mut miss_r, mut miss_any) = (0usize, 0usize, 0usize);
            for _ in 0..draws {
                let g = Vector6::from_fn(|_, _| gaussian(&mut rng));
                let d = l * g;
                let ex = d2reg::se3::exp(&d) * r.transform;
                let pe = eval::pose_error(&ex, &r.transform);
                let mt = pe.position_mm > 5.0;
                let mr = pe.rotation_deg > 0.1;
                miss_t += mt as usize;
                miss_r += mr as usize;
                miss_any += (mt || mr) as usize;
            }
            let (pt, pr, pa) = (
                miss_t as f64 / draws as f64,
                miss_r as f64 / draws as f64,
                miss_any as f64 / draws as f64,
            );
            println!(
                "seed {seed:2} 0<-{j}: {:5.2} mm (1σ {sd_t:4.2} mm), {:.4}° ; χ² {q:5.2}; P(>5 mm) {pt:.3}, P(>0.1°) {pr:.3}",
                e.position_mm, e.rotation_deg
            );
            nees.push(q);
            pos.push(e.position_mm);
            over_obs += (e.position_mm > 5.0) as usize;
            rot_over_obs += (e.rotation_deg > 0.1) as usize;
            over_pred += pt;
            rot_over_pred += pr;
            any_over_pred += pa;
            n += 1;
        }
    }
    let mean = nees.iter().sum::<f64>() / n as f64;
    pos.sort_by(f64::total_cmp);
    println!(
        "{n} poses: mean χ² {mean:.2} (6 expected); position median {:.2} mm, max {:.2} mm; beyond 5 mm: {over_obs} observed, {over_pred:.1} expected from the covariance; beyond 0.1°: {rot_over_obs} observed, {rot_over_pred:.1} expected; P(a seed's three poses all within both) under the covariance: {:.3}",
        pos[n / 2],
        pos[n - 1],
        // Product over poses of P(within both), per seed, averaged (independence across poses
        // of one seed is an approximation).
        (1.0 - any_over_pred / n as f64).powi(3)
    );
    Ok(())
}
