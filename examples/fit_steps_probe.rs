//! The cost of each further SDM step in a curve fit (10,000 points of the noisy ellipse, 64
//! control points, the bench's start one step into the fit): `fit_curve` with 0, 1, 2, 5 and 10
//! steps, the median time of `runs` calls and the page faults per call (minor faults of this
//! process, from /proc/self/stat), so that a change to the loop's buffers shows what it saves
//! in a long fit, not only in the bench's single step.
//!
//!     cargo run --release --example fit_steps_probe -- [threads] [runs]
use std::f64::consts::TAU;
use std::time::Instant;

use d2reg::fit::{self, init, FitOptions};
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn minor_faults() -> u64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Field 10 (minflt), counted after the command name's closing parenthesis.
    stat.rsplit_once(')')
        .and_then(|(_, rest)| rest.split_whitespace().nth(7))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn main() {
    let arg = |i: usize| std::env::args().nth(i);
    let threads: usize = arg(1).and_then(|v| v.parse().ok()).unwrap_or(2);
    let runs: usize = arg(2).and_then(|v| v.parse().ok()).unwrap_or(15);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let pts: Vec<Vector2<f64>> = (0..10_000)
        .map(|_| {
            let t: f64 = rng.random_range(0.0..TAU);
            let n = Vector2::new(t.cos(), 2.0 * t.sin()).normalize();
            let s: f64 = rng.random_range(-1.0..1.0);
            Vector2::new(2.0 * t.cos(), t.sin()) + n * (0.02 * s)
        })
        .collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    pool.install(|| {
        let start = init::circle(Vector2::zeros(), 3.0, 64, 3).unwrap();
        let warm = fit::fit_curve(&pts, &start, &[], &FitOptions::default().max_iterations(1))
            .unwrap()
            .curve;
        let mut base = 0.0;
        for steps in [0usize, 1, 2, 5, 10] {
            let o = FitOptions::default().max_iterations(steps).tolerance(0.0);
            let mut times = Vec::new();
            let mut faults = 0;
            let mut out = None;
            for _ in 0..runs {
                let f0 = minor_faults();
                let t0 = Instant::now();
                let r = fit::fit_curve(&pts, &warm, &[], &o).unwrap();
                times.push(t0.elapsed().as_secs_f64() * 1e3);
                faults += minor_faults() - f0;
                out = Some(r);
            }
            times.sort_by(f64::total_cmp);
            let t = times[times.len() / 2];
            if steps == 0 {
                base = t;
            }
            let r = out.unwrap();
            let trials: usize = r.history.iter().map(|h| h.trials).sum();
            println!(
                "{steps:2} steps ({trials:2} trials): {t:7.2} ms, {:.2} ms per step beyond the 0-step call, {} faults per call, rms {:.6}",
                if steps > 0 { (t - base) / steps as f64 } else { 0.0 },
                faults / runs as u64,
                r.history.last().unwrap().rms_distance
            );
        }
    });
}
