//! Diagnosis of the particle filter on one simulated room: per pair (0, j), every 50 steps, the
//! effective sample size, the estimate's error, the particle nearest the truth, the set's spread,
//! and the cumulative sigma-point log-likelihood of the estimate against that of the truth and of
//! the likelihood's own maximiser near the truth (found by a pattern search from the truth).
//!
//! The same search is run for other readings of eqs 25-27 over the whole run, in f64: the
//! unscented transform in camera j's measurement space (`unscented`), each camera's sigma points
//! reduced to a 3-D Gaussian (`3d`), the Laplace approximation of the exact pairwise marginal
//! (`laplace`), and the iterated unscented transform (`utK`, `DIAG_PASSES=K`, default 2;
//! `DIAG_LINONLY=1` for the covariance `R_j + A R_i Aᵀ` the filter's stage uses). `DIAG_DET=0`
//! drops their `−½ ln det` normalisation; `DIAG_ONLY_LIKELIHOOD=1` stops before the filter.
//! The ESS printed is after the step's resampling.
//!
//! `cargo run --release --example cameras_diag -- SIGMA_DEPTH SIGMA_IMAGE STEPS SEED [BETA]`
use d2reg::cameras::filter::{pair_input, to_particle};
use d2reg::cameras::pose_likelihood::{particle_log_likelihood, LikelihoodParams};
use d2reg::cameras::{
    eval, ml, simulate, FilterOptions, LikelihoodEngine, Measurement, MlOptions, Noise,
    ParticleFilter, SimOptions,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// A pair's common measurements.
type Rows = [(Measurement, Measurement)];
/// A cumulative log-likelihood of a pose over a pair's rows.
type Score<'a> = dyn Fn(&Isometry3<f64>, &Rows) -> f64 + 'a;
/// Predicted mean, covariance and regression of one unscented pass.
type Stats = (Vector3<f64>, nalgebra::Matrix3<f64>, nalgebra::Matrix3<f64>);

fn moved(t: &Isometry3<f64>, xi: &[f64; 6]) -> Isometry3<f64> {
    let r = UnitQuaternion::from_scaled_axis(Vector3::new(xi[0], xi[1], xi[2]));
    Isometry3::from_parts(
        Translation3::from(t.translation.vector + Vector3::new(xi[3], xi[4], xi[5])),
        r * t.rotation,
    )
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().collect();
    let sd: f64 = a.get(1).map_or(Ok(1.0), |s| s.parse())?;
    let si: f64 = a.get(2).map_or(Ok(0.05), |s| s.parse())?;
    let steps: usize = a.get(3).map_or(Ok(1000), |s| s.parse())?;
    let seed: u64 = a.get(4).map_or(Ok(1), |s| s.parse())?;
    let beta: f64 = a.get(5).map_or(Ok(0.01), |s| s.parse())?;
    let noise = Noise {
        sigma_image: si,
        sigma_depth: sd,
    };
    let (obs, truth) = simulate(&SimOptions::default().steps(steps).noise(noise).seed(seed))?;
    let det_w: f64 = std::env::var("DIAG_DET").map_or(1.0, |v| v.parse().unwrap());
    let params = LikelihoodParams {
        n_particles: 1,
        per_pair: 1,
        inv_sigma_image: (1.0 / si) as f32,
        inv_sigma_depth: (1.0 / sd) as f32,
    };
    let pair_rows = |i: usize, j: usize, upto: usize| -> Vec<(Measurement, Measurement)> {
        obs.at[..upto]
            .iter()
            .filter_map(|r| Some((r[i]?, r[j]?)))
            .collect()
    };
    let cum = |t: &Isometry3<f64>, rows: &[(Measurement, Measurement)]| -> f64 {
        let p = to_particle(t);
        rows.iter()
            .map(|(zi, zj)| {
                f64::from(particle_log_likelihood(
                    &p,
                    &pair_input(zi, zj, &noise),
                    &params,
                ))
            })
            .sum()
    };
    // The unscented reading of eqs 25-27 in f64: the seven sigma points moved into camera j and
    // projected, their weighted mean and covariance plus camera j's noise a Gaussian for ζ_j.
    let cum_ut = |t: &Isometry3<f64>, rows: &[(Measurement, Measurement)]| -> f64 {
        let inv = t.inverse();
        let rj = nalgebra::Matrix3::from_diagonal(&Vector3::new(si * si, si * si, sd * sd));
        rows.iter()
            .map(|(zi, zj)| {
                let sig = d2reg::cameras::sensor::sigma_points(zi, &noise);
                let mut h = [Vector3::zeros(); 7];
                for k in 0..7 {
                    let p = inv * nalgebra::Point3::from(sig[k]);
                    if p.z <= 1e-6 {
                        return -1e7;
                    }
                    h[k] = Vector3::new(p.x / p.z, p.y / p.z, p.coords.norm());
                }
                let w = d2reg::cameras::sensor::SIGMA_WEIGHTS;
                let mean: Vector3<f64> = (0..7).map(|k| h[k] * w[k]).sum();
                let mut cov = rj;
                for k in 0..7 {
                    let d = h[k] - mean;
                    cov += d * d.transpose() * w[k];
                }
                let e = Vector3::new(zj.x, zj.y, zj.depth) - mean;
                let ci = cov.try_inverse().unwrap();
                -0.5 * (e.transpose() * ci * e)[0] - det_w * 0.5 * cov.determinant().ln()
            })
            .sum()
    };
    // The iterated unscented reading: pass 1 as above gives the regression A of ζ_j's
    // prediction on camera i's measurement u and the corrected u*; pass 2 re-centres the
    // sigma points at u* and scores r = ζ_j − f̄* − A*(ζ_i − u*) under Rj + P_sig*, no log-det.
    let ut_pass = |inv: &Isometry3<f64>, u: &Measurement| -> Option<Stats> {
        let sig = d2reg::cameras::sensor::sigma_points(u, &noise);
        let mut h = [Vector3::zeros(); 7];
        for k in 0..7 {
            let p = inv * nalgebra::Point3::from(sig[k]);
            if p.z <= 1e-6 {
                return None;
            }
            h[k] = Vector3::new(p.x / p.z, p.y / p.z, p.coords.norm());
        }
        let w = d2reg::cameras::sensor::SIGMA_WEIGHTS;
        let mean: Vector3<f64> = (0..7).map(|k| h[k] * w[k]).sum();
        let mut cov = nalgebra::Matrix3::zeros();
        for k in 0..7 {
            let d = h[k] - mean;
            cov += d * d.transpose() * w[k];
        }
        let sc = [si, si, sd];
        let a = nalgebra::Matrix3::from_columns(&[
            (h[1] - h[2]) / (4.0 * sc[0]),
            (h[3] - h[4]) / (4.0 * sc[1]),
            (h[5] - h[6]) / (4.0 * sc[2]),
        ]);
        Some((mean, cov, a))
    };
    let lin_only = std::env::var("DIAG_LINONLY").is_ok();
    let passes: usize = std::env::var("DIAG_PASSES").map_or(2, |v| v.parse().unwrap());
    let cum_ut2 = |t: &Isometry3<f64>, rows: &[(Measurement, Measurement)]| -> f64 {
        let inv = t.inverse();
        let rj = nalgebra::Matrix3::from_diagonal(&Vector3::new(si * si, si * si, sd * sd));
        rows.iter()
            .map(|(zi, zj)| {
                let zjv = Vector3::new(zj.x, zj.y, zj.depth);
                let ziv = Vector3::new(zi.x, zi.y, zi.depth);
                let mut u = *zi;
                let mut out = -1e7;
                for _ in 0..passes {
                    let Some((m, c, a)) = ut_pass(&inv, &u) else {
                        return out;
                    };
                    let uv = Vector3::new(u.x, u.y, u.depth);
                    let r = zjv - m - a * (ziv - uv);
                    let p = if lin_only {
                        rj + a * rj * a.transpose()
                    } else {
                        rj + c
                    };
                    let pi = p.try_inverse().unwrap();
                    out = -0.5 * (r.transpose() * pi * r)[0];
                    let un = ziv + rj * a.transpose() * pi * r;
                    u = Measurement {
                        x: un.x,
                        y: un.y,
                        depth: un.z.max(0.05),
                    };
                }
                out
            })
            .sum()
    };
    let maximise = |rows: &[(Measurement, Measurement)],
                    start: Isometry3<f64>,
                    f: &Score<'_>|
     -> (Isometry3<f64>, f64) {
        let mut best = start;
        let mut lb = f(&best, rows);
        let (mut sr, mut st) = (2f64.to_radians(), 0.05);
        while sr > 1e-4 {
            let mut improved = false;
            for k in 0..6 {
                for s in [-1.0, 1.0] {
                    let mut xi = [0.0; 6];
                    xi[k] = s * if k < 3 { sr } else { st };
                    let c = moved(&best, &xi);
                    let l = f(&c, rows);
                    if l > lb {
                        lb = l;
                        best = c;
                        improved = true;
                    }
                }
            }
            if !improved {
                sr *= 0.5;
                st *= 0.5;
            }
        }
        (best, lb)
    };
    for j in 1..4 {
        let rows = pair_rows(0, j, obs.at.len());
        let t_true = truth.relative(0, j);
        let (b, l) = maximise(&rows, t_true, &cum_ut2);
        let e = eval::pose_error(&b, &t_true);
        println!(
            "pair 0-{j}: ut{passes} L(truth) {:.1}, its maximiser L {l:.1} err {:.0} mm {:.2} deg",
            cum_ut2(&t_true, &rows),
            e.position_mm,
            e.rotation_deg
        );
    }
    // The 3-D reading: each camera's seven sigma points give the mean and covariance of the
    // object in its frame; ζ_j's likelihood is N(μ_i − T μ_j; 0, Σ_i + R Σ_j Rᵀ).
    let moments = |z: &Measurement| {
        let sig = d2reg::cameras::sensor::sigma_points(z, &noise);
        let w = d2reg::cameras::sensor::SIGMA_WEIGHTS;
        let mean: Vector3<f64> = (0..7).map(|k| sig[k] * w[k]).sum();
        let mut cov = nalgebra::Matrix3::zeros();
        for k in 0..7 {
            let d = sig[k] - mean;
            cov += d * d.transpose() * w[k];
        }
        (mean, cov)
    };
    let cum_3d = |t: &Isometry3<f64>, rows: &[(Measurement, Measurement)]| -> f64 {
        let r = t.rotation.to_rotation_matrix().into_inner();
        rows.iter()
            .map(|(zi, zj)| {
                let (mi, ci) = moments(zi);
                let (mj, cj) = moments(zj);
                let d = mi - (r * mj + t.translation.vector);
                let s = ci + r * cj * r.transpose();
                -0.5 * (d.transpose() * s.try_inverse().unwrap() * d)[0]
                    - det_w * 0.5 * s.determinant().ln()
            })
            .sum()
    };
    // The Laplace approximation of the exact marginal (flat prior in 3-D): the object's best
    // position for the two measurements by Gauss-Newton, its cost and the log-determinant.
    let cum_laplace = |t: &Isometry3<f64>, rows: &[(Measurement, Measurement)]| -> f64 {
        let inv = t.inverse();
        let wi = nalgebra::Matrix3::from_diagonal(&Vector3::new(
            1.0 / (si * si),
            1.0 / (si * si),
            1.0 / (sd * sd),
        ));
        let rinv = inv.rotation.to_rotation_matrix().into_inner();
        rows.iter()
            .map(|(zi, zj)| {
                let (mi, ci) = moments(zi);
                let (mj, cj) = moments(zj);
                // Start: the 3-D Gaussian product.
                let r = t.rotation.to_rotation_matrix().into_inner();
                let a = ci.try_inverse().unwrap();
                let b = (r * cj * r.transpose()).try_inverse().unwrap();
                let mut p =
                    (a + b).try_inverse().unwrap() * (a * mi + b * (r * mj + t.translation.vector));
                let zi_v = Vector3::new(zi.x, zi.y, zi.depth);
                let zj_v = Vector3::new(zj.x, zj.y, zj.depth);
                let mut cost = f64::INFINITY;
                let mut h = nalgebra::Matrix3::identity();
                for _ in 0..8 {
                    let pj = inv * nalgebra::Point3::from(p);
                    if p.z <= 1e-3 || pj.z <= 1e-3 {
                        return -1e4;
                    }
                    let hi = Vector3::new(p.x / p.z, p.y / p.z, p.norm());
                    let hj = Vector3::new(pj.x / pj.z, pj.y / pj.z, pj.coords.norm());
                    let ji = d2reg::cameras::sensor::project_jacobian(&p);
                    let jj = d2reg::cameras::sensor::project_jacobian(&pj.coords) * rinv;
                    let (ei, ej) = (zi_v - hi, zj_v - hj);
                    cost = (ei.transpose() * wi * ei)[0] + (ej.transpose() * wi * ej)[0];
                    h = ji.transpose() * wi * ji + jj.transpose() * wi * jj;
                    let g = ji.transpose() * wi * ei + jj.transpose() * wi * ej;
                    p += h.try_inverse().unwrap() * g;
                }
                -0.5 * cost - det_w * 0.5 * h.determinant().ln()
            })
            .sum()
    };
    for (name, f) in [("3d", &cum_3d as &Score), ("laplace", &cum_laplace)] {
        for j in 1..4 {
            let rows = pair_rows(0, j, obs.at.len());
            let t_true = truth.relative(0, j);
            let (b, l) = maximise(&rows, t_true, f);
            let e = eval::pose_error(&b, &t_true);
            println!(
                "pair 0-{j}: {name} L(truth) {:.1}, its maximiser L {l:.1} err {:.0} mm {:.2} deg",
                f(&t_true, &rows),
                e.position_mm,
                e.rotation_deg
            );
        }
    }
    for j in 1..4 {
        let rows = pair_rows(0, j, obs.at.len());
        let t_true = truth.relative(0, j);
        let (b, l) = maximise(&rows, t_true, &cum_ut);
        let e = eval::pose_error(&b, &t_true);
        println!(
            "pair 0-{j}: unscented L(truth) {:.1}, its maximiser L {l:.1} err {:.0} mm {:.2} deg",
            cum_ut(&t_true, &rows),
            e.position_mm,
            e.rotation_deg
        );
    }
    let sol = ml::estimate(&obs, &MlOptions::default().noise(noise))?;
    // The sigma-point likelihood's own maximiser near the truth, for the whole run.
    for j in 1..4 {
        let rows = pair_rows(0, j, obs.at.len());
        let t_true = truth.relative(0, j);
        let mut best = t_true;
        let mut lb = cum(&best, &rows);
        let (mut sr, mut st) = (2f64.to_radians(), 0.05);
        while sr > 1e-4 {
            let mut improved = false;
            for k in 0..6 {
                for s in [-1.0, 1.0] {
                    let mut xi = [0.0; 6];
                    xi[k] = s * if k < 3 { sr } else { st };
                    let c = moved(&best, &xi);
                    let l = cum(&c, &rows);
                    if l > lb {
                        lb = l;
                        best = c;
                        improved = true;
                    }
                }
            }
            if !improved {
                sr *= 0.5;
                st *= 0.5;
            }
        }
        let e = eval::pose_error(&best, &t_true);
        let ml_t = sol.relative(0, j).transform;
        let em = eval::pose_error(&ml_t, &t_true);
        println!(
            "pair 0-{j}: {} common steps; L(truth) {:.1}, L(ML) {:.1} (ML err {:.0} mm {:.2} deg), sigma-point maximiser L {:.1} err {:.0} mm {:.2} deg",
            rows.len(),
            cum(&t_true, &rows),
            cum(&ml_t, &rows),
            em.position_mm,
            em.rotation_deg,
            lb,
            e.position_mm,
            e.rotation_deg
        );
    }
    if std::env::var("DIAG_ONLY_LIKELIHOOD").is_ok() {
        return Ok(());
    }
    let mut pf = ParticleFilter::new(
        4,
        FilterOptions::default().noise(noise).beta(beta).seed(seed),
        LikelihoodEngine::Cpu,
    )?;
    for (k, row) in obs.at.iter().enumerate() {
        pf.step(row)?;
        let show = k < 10 || (k + 1) % 50 == 0;
        if !show {
            continue;
        }
        for j in 1..4 {
            let Some((poses, w)) = pf.particles(0, j) else {
                continue;
            };
            let t_true = truth.relative(0, j);
            let est = pf.estimate(0, j).unwrap();
            let e = eval::pose_error(&est.transform, &t_true);
            let ess = 1.0 / w.iter().map(|x| x * x).sum::<f64>();
            // The nearest particle in a combined metric (1° ~ 35 mm).
            let (mut nd, mut nr, mut nt) = (f64::INFINITY, 0.0, 0.0);
            let mut within = 0;
            for p in poses {
                let pe = eval::pose_error(p, &t_true);
                let d = pe.rotation_deg / 5.0 + pe.position_mm / 200.0;
                if d < nd {
                    (nd, nr, nt) = (d, pe.rotation_deg, pe.position_mm);
                }
                if pe.rotation_deg < 5.0 && pe.position_mm < 200.0 {
                    within += 1;
                }
            }
            let c = est.covariance;
            let sdr = ((c[(0, 0)] + c[(1, 1)] + c[(2, 2)]) / 3.0)
                .sqrt()
                .to_degrees();
            let sdt = ((c[(3, 3)] + c[(4, 4)] + c[(5, 5)]) / 3.0).sqrt() * 1e3;
            let rows = pair_rows(0, j, k + 1);
            let (le, lt) = (cum(&est.transform, &rows), cum(&t_true, &rows));
            println!(
                "step {:4} 0-{j}: ess {ess:7.1} err {:6.0} mm {:6.2} deg | nearest {nr:5.1} deg {nt:5.0} mm, {within:4} within 5 deg/200 mm | spread {sdr:5.2} deg {sdt:5.0} mm | L(est) - L(truth) {:8.1}",
                k + 1,
                e.position_mm,
                e.rotation_deg,
                le - lt
            );
        }
    }
    Ok(())
}
