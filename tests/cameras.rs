//! Multi-camera pose estimation on the simulated room: the acceptance of issue 22 that runs on
//! the CPU (the GPU likelihood's parity is in tests/gpu_cameras.rs, the command line in
//! tests/cli_cameras.rs).

use d2reg::cameras::{
    eval, ml, simulate, FilterOptions, LikelihoodEngine, MlOptions, Noise, ParticleFilter, Robust,
    SimOptions,
};
use nalgebra::Isometry3;

const LOW: Noise = Noise {
    sigma_image: 0.005,
    sigma_depth: 0.02,
};

fn ml_errors(sol: &ml::MlSolution, truth: &d2reg::cameras::Truth) -> Vec<eval::PoseError> {
    (1..truth.cameras.len())
        .map(|j| eval::pose_error(&sol.poses[j], &truth.relative(0, j)))
        .collect()
}

#[test]
fn ml_recovers_every_relative_pose_at_low_noise_as_well_as_the_cramer_rao_bound_allows() {
    // Issue 22: σ_depth 0.02 m, σ_image 0.005, 500 steps: "every relative pose within 5 mm and
    // 0.1°". The reported covariance (the inverse information at the solution: the Cramér-Rao
    // bound) puts each pose's position 1σ at √tr Σ_t = 5.5-5.9 mm here, so E|e_t|² ≥ tr Σ_t >
    // (5 mm)² for any unbiased estimator: 5 mm on every pose of every seed is not attainable
    // (under the covariance about 45% of the poses miss 5 mm, and all three poses of a seed meet
    // both bounds with probability about 0.09; examples/cameras_crb.rs, BENCHMARKS.md). What the
    // test asserts instead, over 20 seeds: the errors are those the covariance predicts (mean
    // normalised squared error ξᵀ Σ⁻¹ ξ near 6, mean squared position error near the mean
    // tr Σ_t) and no error beyond 3 reported standard deviations. (The median pose, 4.87 mm and
    // 0.099° over these 20 seeds, sits on the bounds, as a 1σ of 5.5 mm makes it.)
    let mut pos = Vec::new();
    let mut rot = Vec::new();
    let mut nees = Vec::new();
    let (mut sq, mut tr) = (0.0, 0.0);
    for seed in 1..=20 {
        let (obs, truth) =
            simulate(&SimOptions::default().steps(500).noise(LOW).seed(seed)).unwrap();
        let sol = ml::estimate(&obs, &MlOptions::default().noise(LOW)).unwrap();
        assert!(sol.converged);
        for (j, e) in ml_errors(&sol, &truth).into_iter().enumerate() {
            let r = sol.relative(0, j + 1);
            let c = r.covariance;
            let sd_t = (c[(3, 3)] + c[(4, 4)] + c[(5, 5)]).sqrt() * 1e3;
            let sd_r = (c[(0, 0)] + c[(1, 1)] + c[(2, 2)]).sqrt().to_degrees();
            let xi = d2reg::se3::log(&(truth.relative(0, j + 1) * r.transform.inverse()));
            let q = (xi.transpose() * c.try_inverse().unwrap() * xi)[0];
            eprintln!(
                "seed {seed} pose 0<-{}: {:.2} mm ({sd_t:.2} sd), {:.4}° ({sd_r:.4} sd), χ² {q:.2}",
                j + 1,
                e.position_mm,
                e.rotation_deg
            );
            assert!(e.position_mm < 3.0 * sd_t, "{e:?} vs sd {sd_t} mm");
            assert!(e.rotation_deg < 3.0 * sd_r, "{e:?} vs sd {sd_r}°");
            pos.push(e.position_mm);
            rot.push(e.rotation_deg);
            nees.push(q);
            sq += e.position_mm * e.position_mm;
            tr += sd_t * sd_t;
        }
    }
    let mean_q = nees.iter().sum::<f64>() / nees.len() as f64;
    let ratio = sq / tr;
    pos.sort_by(f64::total_cmp);
    rot.sort_by(f64::total_cmp);
    let (mp, mr) = (pos[pos.len() / 2], rot[rot.len() / 2]);
    eprintln!(
        "{} poses: mean χ² {mean_q:.2} (6 expected), Σ|e_t|² / Σ tr Σ_t {ratio:.2} (1 expected); median {mp:.2} mm, {mr:.4}°; worst {:.2} mm, {:.4}°",
        nees.len(),
        pos[pos.len() - 1],
        rot[rot.len() - 1]
    );
    // 60 poses: the mean of χ²₆ has a standard deviation of about 0.45 if they were independent.
    assert!((4.5..7.5).contains(&mean_q), "mean χ² {mean_q}");
    assert!((0.7..1.3).contains(&ratio), "{ratio}");
}

#[test]
fn the_ml_covariance_matches_the_errors_over_seeds() {
    // The reported 6x6 covariance is the marginal of the camera block: the normalised squared
    // error ξᵀ Σ⁻¹ ξ of each pose averages 6 (χ² with 6 degrees of freedom) over seeds.
    let noise = Noise {
        sigma_image: 0.05,
        sigma_depth: 0.2,
    };
    let mut nees = Vec::new();
    for seed in 1..=8 {
        let (obs, truth) =
            simulate(&SimOptions::default().steps(400).noise(noise).seed(seed)).unwrap();
        let sol = ml::estimate(&obs, &MlOptions::default().noise(noise)).unwrap();
        for (i, j) in [(0, 1), (0, 2), (0, 3), (1, 2), (2, 3)] {
            let r = sol.relative(i, j);
            let xi = d2reg::se3::log(&(truth.relative(i, j) * r.transform.inverse()));
            let inv = r.covariance.try_inverse().unwrap();
            nees.push((xi.transpose() * inv * xi)[0]);
        }
    }
    let mean = nees.iter().sum::<f64>() / nees.len() as f64;
    eprintln!(
        "mean normalised error {mean:.2} over {} poses (6 expected)",
        nees.len()
    );
    assert!((3.0..10.0).contains(&mean), "{mean}");
}

fn run_filter(obs: &d2reg::cameras::Observations, opts: FilterOptions) -> ParticleFilter {
    let mut pf = ParticleFilter::new(obs.n_cameras, opts, LikelihoodEngine::Cpu).unwrap();
    pf.run(obs).unwrap();
    pf
}

#[test]
fn the_filter_recovers_the_poses_at_low_noise_and_the_constraint_is_what_makes_it() {
    // Issue 22: the filter within 50 mm and 1° at low noise, 500 steps; and without the
    // three-camera constraint (β = 0) the same filter, N = 2000, does worse.
    let (obs, truth) = simulate(&SimOptions::default().steps(500).noise(LOW).seed(1)).unwrap();
    let opts = FilterOptions::default().noise(LOW).seed(1);
    let pf = run_filter(&obs, opts);
    let with = eval::mean_error(&pf.poses_from_zero(), &truth).unwrap();
    for j in 1..4 {
        let e = eval::pose_error(&pf.estimate(0, j).unwrap().transform, &truth.relative(0, j));
        eprintln!("filter 0<-{j}: {e:?}");
        assert!(e.position_mm < 50.0 && e.rotation_deg < 1.0, "{e:?}");
    }
    let without = run_filter(&obs, opts.beta(0.0));
    let without = eval::mean_error(&without.poses_from_zero(), &truth).unwrap();
    eprintln!("with the constraint {with:?}, without {without:?}");
    assert!(
        without.position_mm > 2.0 * with.position_mm,
        "{without:?} vs {with:?}"
    );
    // The filter's output refined by ML reaches the ML solution from Kabsch.
    let init: Vec<Isometry3<f64>> = pf
        .poses_from_zero()
        .into_iter()
        .map(|p| p.unwrap())
        .collect();
    let mo = MlOptions::default().noise(LOW);
    let refined = ml::refine(&obs, &init, &mo).unwrap();
    let direct = ml::estimate(&obs, &mo).unwrap();
    assert!(
        (refined.cost - direct.cost).abs() < 1e-6 * direct.cost,
        "{} vs {}",
        refined.cost,
        direct.cost
    );
}

#[test]
fn a_rerun_with_the_same_seed_is_bit_identical_whatever_the_thread_count() {
    let (obs, _) = simulate(
        &SimOptions::default()
            .steps(60)
            .noise(Noise {
                sigma_image: 0.05,
                sigma_depth: 0.2,
            })
            .seed(4),
    )
    .unwrap();
    let opts = FilterOptions::default().particles(500).seed(9);
    let on = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| run_filter(&obs, opts).estimates())
    };
    let a = on(1);
    assert_eq!(a, on(2));
    assert_eq!(a, on(1));
    // Another seed draws other particles.
    let b = run_filter(&obs, opts.seed(10)).estimates();
    assert_ne!(a, b);
}

#[test]
fn robust_kernels_resist_outliers_that_pull_the_gaussian_solution() {
    // One observation in ten replaced by a gross error (a wrong blob: 1 m off in range, 0.3 in
    // the image); Huber and Cauchy stay near the truth, the Gaussian solution does not.
    let noise = Noise {
        sigma_image: 0.01,
        sigma_depth: 0.05,
    };
    let (mut obs, truth) =
        simulate(&SimOptions::default().steps(300).noise(noise).seed(5)).unwrap();
    let mut k = 0usize;
    for row in &mut obs.at {
        for m in row.iter_mut().flatten() {
            k += 1;
            if k % 10 == 0 {
                m.depth += 1.0;
                m.x += 0.3;
            }
        }
    }
    let solve = |robust| {
        let sol = ml::estimate(&obs, &MlOptions::default().noise(noise).robust(robust)).unwrap();
        let poses: Vec<_> = sol.poses.iter().map(|p| Some(*p)).collect();
        eval::mean_error(&poses, &truth).unwrap()
    };
    let plain = solve(Robust::None);
    let huber = solve(Robust::Huber(3.0));
    let cauchy = solve(Robust::Cauchy(3.0));
    eprintln!("none {plain:?}\nhuber {huber:?}\ncauchy {cauchy:?}");
    assert!(
        huber.position_mm < 0.5 * plain.position_mm,
        "{huber:?} vs {plain:?}"
    );
    assert!(
        cauchy.position_mm < 0.5 * plain.position_mm,
        "{cauchy:?} vs {plain:?}"
    );
    assert!(cauchy.position_mm < 30.0, "{cauchy:?}");
}

#[test]
fn bad_truth_files_and_unusable_starting_poses_are_typed_errors() {
    use d2reg::cameras::{CamerasError, Truth};
    let cases = [
        ("{", "truth.json"),
        (
            r#"{"cameras": [[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]], "sigma_depth": 0.2, "sigma_image": 0.05}"#,
            "cameras[1]",
        ),
        (
            r#"{"cameras": [[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]], "sigma_depth": -1, "sigma_image": 0.05}"#,
            "sigma_depth = -1",
        ),
        (
            r#"{"cameras": [[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]], "sigma_depth": 0.2, "sigma_image": 0.05}"#,
            "at least 2",
        ),
    ];
    for (text, want) in cases {
        let e = Truth::parse(text, "truth.json").unwrap_err();
        assert!(matches!(e, CamerasError::Truth { .. }), "{e}");
        assert!(e.to_string().contains(want), "{text}: {e}");
    }
    let noise = Noise {
        sigma_image: 0.05,
        sigma_depth: 0.2,
    };
    let (obs, truth) = simulate(&SimOptions::default().steps(100).noise(noise).seed(1)).unwrap();
    let mo = MlOptions::default().noise(noise);
    let e = ml::refine(&obs, &[Isometry3::identity(); 3], &mo).unwrap_err();
    assert!(
        e.to_string().contains("3 initial poses for 4 cameras"),
        "{e}"
    );
    // Camera 1 turned to face away: the object is behind it.
    let mut init: Vec<Isometry3<f64>> = (0..4).map(|c| truth.relative(0, c)).collect();
    init[1] *= Isometry3::rotation(nalgebra::Vector3::new(0.0, std::f64::consts::PI, 0.0));
    let e = ml::refine(&obs, &init, &mo).unwrap_err();
    assert!(e.to_string().contains("behind a camera"), "{e}");
}
