//! Multi-camera pose estimation (issue 22): one particle-filter step for 4 cameras (6 pairs,
//! N = 2000) at 1 and 2 threads, the likelihood stage alone on the CPU and on the GPU adapter
//! the headless search picks (lavapipe on the CI machine), and the whole ML solve for 4 cameras
//! x 1000 steps. Targets: a filter step ≤ 20 ms and the ML solve ≤ 20 ms on 2 CPU threads.
//!
//! `cargo bench --bench cameras -- --warm-up-time 1 --measurement-time 5`

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use d2reg::cameras::filter::{pair_input, to_particle};
#[cfg(feature = "gpu")]
use d2reg::cameras::gpu::GpuLikelihood;
use d2reg::cameras::pose_likelihood::{log_likelihoods, LikelihoodParams};
use d2reg::cameras::{
    ml, simulate, FilterOptions, LikelihoodEngine, MlOptions, Noise, Observations, ParticleFilter,
    SimOptions,
};

const NOISE: Noise = Noise {
    sigma_image: 0.1,
    sigma_depth: 0.4,
};

fn room(steps: usize) -> Observations {
    simulate(&SimOptions::default().steps(steps).noise(NOISE).seed(1))
        .unwrap()
        .0
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

/// A filter that has run `warm` steps, and the step after them (all four cameras see it).
fn warmed(obs: &Observations, warm: usize) -> (ParticleFilter, usize) {
    let mut pf = ParticleFilter::new(
        4,
        FilterOptions::default().noise(NOISE),
        LikelihoodEngine::Cpu,
    )
    .unwrap();
    for row in &obs.at[..warm] {
        pf.step(row).unwrap();
    }
    let next = (warm..obs.at.len())
        .find(|&k| obs.at[k].iter().all(Option::is_some))
        .unwrap();
    (pf, next)
}

fn filter_step(c: &mut Criterion) {
    let obs = room(2000);
    // Steps at which all four cameras see the object: all six pairs are weighted.
    let full: Vec<usize> = (200..obs.at.len())
        .filter(|&k| obs.at[k].iter().all(Option::is_some))
        .collect();
    let mut g = c.benchmark_group("cameras_filter_step");
    g.sample_size(30);
    for threads in [1, 2] {
        let p = pool(threads);
        let (mut pf, _) = p.install(|| warmed(&obs, 200));
        let mut k = 0;
        // Successive steps of one run (a step's cost does not depend on the state much).
        g.bench_function(
            format!("4 cameras, 6 pairs, N=2000, {threads} threads"),
            |b| {
                b.iter(|| {
                    let row = &obs.at[full[k % full.len()]];
                    k += 1;
                    p.install(|| pf.step(row).unwrap())
                })
            },
        );
    }
    g.finish();
}

fn likelihood(c: &mut Criterion) {
    let obs = room(50);
    let row = obs
        .at
        .iter()
        .find(|r| r.iter().all(Option::is_some))
        .unwrap();
    let (pf, _) = warmed(&obs, 20);
    let mut particles = Vec::new();
    let mut inputs = Vec::new();
    for (i, j, e) in pf.estimates() {
        let e = e.unwrap();
        inputs.push(pair_input(&row[i].unwrap(), &row[j].unwrap(), &NOISE));
        for k in 0..2000 {
            let xi = nalgebra::Vector6::from_fn(|r, _| 1e-4 * ((k * 7 + r * 13) % 17) as f64);
            particles.push(to_particle(&(d2reg::se3::exp(&xi) * e.transform)));
        }
    }
    let params = LikelihoodParams {
        n_particles: particles.len() as u32,
        per_pair: 2000,
        inv_sigma_image: (1.0 / NOISE.sigma_image) as f32,
        inv_sigma_depth: (1.0 / NOISE.sigma_depth) as f32,
    };
    let mut g = c.benchmark_group("cameras_likelihood");
    g.throughput(Throughput::Elements(particles.len() as u64));
    for threads in [1, 2] {
        let p = pool(threads);
        g.bench_function(format!("cpu, 12000 particles, {threads} threads"), |b| {
            b.iter(|| p.install(|| log_likelihoods(&particles, &inputs, &params)))
        });
    }
    #[cfg(feature = "gpu")]
    match d2reg::gpu::GpuContext::shared() {
        Ok(ctx) => {
            let name = ctx.adapter_report().name;
            let mut stage = GpuLikelihood::new(ctx);
            stage.log_likelihoods(&particles, &inputs, &params).unwrap();
            g.bench_function(format!("gpu ({name}), 12000 particles"), |b| {
                b.iter(|| stage.log_likelihoods(&particles, &inputs, &params).unwrap())
            });
        }
        Err(e) => eprintln!("no GPU adapter, GPU likelihood not measured: {e}"),
    }
    #[cfg(not(feature = "gpu"))]
    eprintln!("built without the gpu feature: GPU likelihood not measured");
    g.finish();
}

fn ml_solve(c: &mut Criterion) {
    let obs = room(1000);
    let opts = MlOptions::default().noise(NOISE);
    let mut g = c.benchmark_group("cameras_ml");
    g.sample_size(20);
    for threads in [1, 2] {
        let p = pool(threads);
        g.bench_function(format!("4 cameras x 1000 steps, {threads} threads"), |b| {
            b.iter(|| p.install(|| ml::estimate(&obs, &opts).unwrap()))
        });
    }
    g.finish();
}

criterion_group!(benches, filter_step, likelihood, ml_solve);
criterion_main!(benches);
