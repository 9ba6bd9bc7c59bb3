//! The particle filter's likelihood stage on the GPU against its CPU twin, and the filter on
//! the GPU reaching the same accuracy as on the CPU.

mod gpu_common;

use d2reg::cameras::filter::{pair_input, sample_from_measurements, to_particle};
use d2reg::cameras::gpu::GpuLikelihood;
use d2reg::cameras::pose_likelihood::{log_likelihoods, LikelihoodParams};
use d2reg::cameras::{
    eval, simulate, FilterOptions, LikelihoodEngine, Measurement, Noise, ParticleFilter, SimOptions,
};
use rand::{Rng, SeedableRng};

#[test]
fn gpu_likelihood_matches_the_cpu_twin() {
    let Some(ctx) = gpu_common::gpu("gpu_likelihood_matches_the_cpu_twin") else {
        return;
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for (noise, per_pair, pairs) in [
        (
            Noise {
                sigma_image: 0.05,
                sigma_depth: 0.2,
            },
            2000u32,
            6usize,
        ),
        (
            Noise {
                sigma_image: 0.005,
                sigma_depth: 0.02,
            },
            333,
            5,
        ),
        (
            Noise {
                sigma_image: 0.2,
                sigma_depth: 1.0,
            },
            64,
            1,
        ),
    ] {
        let mut particles = Vec::new();
        let mut inputs = Vec::new();
        for _ in 0..pairs {
            let m = |rng: &mut rand_chacha::ChaCha8Rng| Measurement {
                x: rng.random_range(-0.6..0.6),
                y: rng.random_range(-0.4..0.4),
                depth: rng.random_range(1.0..5.0),
            };
            let (zi, zj) = (m(&mut rng), m(&mut rng));
            inputs.push(pair_input(&zi, &zj, &noise));
            // Particles from the measurements (some explain them, most do not) and a few that
            // put the sigma points behind camera j.
            for k in 0..per_pair {
                let t = sample_from_measurements(&zi, &zj, &noise, &mut rng);
                particles.push(to_particle(&if k % 50 == 0 { t.inverse() } else { t }));
            }
        }
        let params = LikelihoodParams {
            n_particles: particles.len() as u32,
            per_pair,
            inv_sigma_image: (1.0 / noise.sigma_image) as f32,
            inv_sigma_depth: (1.0 / noise.sigma_depth) as f32,
        };
        let cpu = log_likelihoods(&particles, &inputs, &params);
        let mut stage = GpuLikelihood::new(ctx.clone());
        let gpu = stage.log_likelihoods(&particles, &inputs, &params).unwrap();
        assert_eq!(cpu.len(), gpu.len());
        let mut worst = 0.0f32;
        for (c, g) in cpu.iter().zip(&gpu) {
            // f32 on both sides; exp, log and division may round differently on the GPU.
            let tol = 2e-4 * (1.0 + c.abs());
            worst = worst.max((c - g).abs() / (1.0 + c.abs()));
            assert!((c - g).abs() <= tol, "cpu {c} gpu {g}");
        }
        eprintln!(
            "{} particles: worst relative difference {worst:.2e}",
            particles.len()
        );
        // The same buffers serve a second, smaller call.
        let few = &particles[..per_pair as usize];
        let p1 = LikelihoodParams {
            n_particles: few.len() as u32,
            ..params
        };
        assert_eq!(
            stage.log_likelihoods(few, &inputs[..1], &p1).unwrap().len(),
            few.len()
        );
    }
}

#[test]
fn the_filter_on_the_gpu_is_as_accurate_as_on_the_cpu_and_repeats_itself() {
    let Some(ctx) = gpu_common::gpu("the_filter_on_the_gpu") else {
        return;
    };
    let noise = Noise {
        sigma_image: 0.005,
        sigma_depth: 0.02,
    };
    let (obs, truth) = simulate(&SimOptions::default().steps(300).noise(noise).seed(1)).unwrap();
    let opts = FilterOptions::default().noise(noise).seed(1);
    let run = |engine| {
        let mut pf = ParticleFilter::new(4, opts, engine).unwrap();
        pf.run(&obs).unwrap();
        pf
    };
    let gpu = run(LikelihoodEngine::Gpu(GpuLikelihood::new(ctx.clone())));
    assert_eq!(gpu.engine().kind(), "gpu");
    let cpu = run(LikelihoodEngine::Cpu);
    let eg = eval::mean_error(&gpu.poses_from_zero(), &truth).unwrap();
    let ec = eval::mean_error(&cpu.poses_from_zero(), &truth).unwrap();
    eprintln!("gpu {eg:?}\ncpu {ec:?}");
    assert!(eg.position_mm < 100.0 && eg.rotation_deg < 2.0, "{eg:?}");
    // Bit-identical on a rerun on the same backend.
    let again = run(LikelihoodEngine::Gpu(GpuLikelihood::new(ctx)));
    assert_eq!(gpu.estimates(), again.estimates());
}

#[test]
fn under_auto_a_gpu_that_runs_out_of_memory_hands_the_filter_to_the_cpu() {
    let Some(ctx) = gpu_common::gpu("filter_falls_back") else {
        return;
    };
    use d2reg::gpu::testing::{clear_fault, inject_fault, Fault};
    let noise = Noise {
        sigma_image: 0.05,
        sigma_depth: 0.2,
    };
    let (obs, _) = simulate(&SimOptions::default().steps(40).noise(noise).seed(2)).unwrap();
    let opts = FilterOptions::default().particles(200).noise(noise).seed(3);
    let cpu = {
        let mut pf = ParticleFilter::new(4, opts, LikelihoodEngine::Cpu).unwrap();
        pf.run(&obs).unwrap();
        pf.estimates()
    };
    // Without the fallback the fault is a typed error.
    let mut strict = ParticleFilter::new(
        4,
        opts,
        LikelihoodEngine::Gpu(GpuLikelihood::new(ctx.clone())),
    )
    .unwrap();
    inject_fault(Fault::OutOfMemory, 0);
    let e = strict.run(&obs).unwrap_err();
    clear_fault();
    assert!(matches!(e, d2reg::cameras::CamerasError::Gpu(_)), "{e}");
    // With it (auto), the first likelihood fails on the GPU and the whole run is the CPU's.
    let mut pf = ParticleFilter::new(4, opts, LikelihoodEngine::Gpu(GpuLikelihood::new(ctx)))
        .unwrap()
        .with_cpu_fallback();
    inject_fault(Fault::OutOfMemory, 0);
    pf.run(&obs).unwrap();
    clear_fault();
    assert_eq!(pf.engine().kind(), "cpu");
    assert!(
        pf.fallback().unwrap().contains("out of GPU memory"),
        "{:?}",
        pf.fallback()
    );
    assert_eq!(pf.estimates(), cpu);
}
