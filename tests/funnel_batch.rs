//! Funnel starts in lockstep through the batched-hypotheses call: on the CPU backend the results
//! are bit-identical to one registration per start; on the GPU backend (lavapipe in CI) they
//! agree with the CPU within f32 accuracy.

#[cfg(feature = "gpu")]
mod gpu_common;

use d2reg::cpu::CpuBackend;
use d2reg::funnel::Prepared;
#[cfg(feature = "gpu")]
use d2reg::gpu::GpuBackend;
use d2reg::{se3, synthetic, Metric, RegistrationOptions};
use nalgebra::{Isometry3, Vector6};

fn setup() -> (d2reg::PointCloud, d2reg::PointCloud, Vec<Isometry3<f64>>) {
    let target = synthetic::model(80);
    let source = synthetic::scan(4000, -0.6, 0.001, &Isometry3::identity(), 3);
    // Starts around the truth (identity): a few rotations and translations, one far outside.
    let starts = [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.1, 0.0, 0.05, 0.02, 0.0, 0.0],
        [-0.05, 0.15, 0.0, 0.0, -0.03, 0.01],
        [0.0, 0.0, 0.3, 0.05, 0.05, 0.0],
        [0.0, 0.0, 0.0, 40.0, 0.0, 0.0],
    ]
    .iter()
    .map(|v| se3::exp(&Vector6::from_row_slice(v)))
    .collect();
    (source, target, starts)
}

#[test]
fn cpu_lockstep_batch_is_bit_identical_to_one_run_per_start() {
    let (source, target, starts) = setup();
    for metric in Metric::ALL {
        let mut be = CpuBackend::new(None).unwrap();
        let opts = RegistrationOptions::default().metric(metric);
        let prepared = Prepared::new(&mut be, &source, &target, &opts).unwrap();
        let batch = prepared.register_batch(&mut be, &starts).unwrap();
        assert_eq!(batch.len(), starts.len());
        for (k, (b, init)) in batch.iter().zip(&starts).enumerate() {
            let one = prepared.register(init).unwrap();
            assert_eq!(
                se3::to_matrix(&b.transform),
                se3::to_matrix(&one.transform),
                "{metric} start {k}"
            );
            assert_eq!(
                (b.iterations, b.converged, b.reason),
                (one.iterations, one.converged, one.reason),
                "{metric} start {k}"
            );
        }
        // The far start finds nothing; the others recover the identity.
        assert!(!batch[4].converged && batch[4].fitness == 0.0);
        // (Point-to-point converges linearly and may stop short; its accuracy is tested
        // elsewhere. Here it only has to match the one-by-one runs.)
        if metric != Metric::Point {
            for b in &batch[..4] {
                let (dr, dt) = se3::magnitude(&b.transform);
                assert!(dr < 2e-3 && dt < 2e-3, "{metric}: {dr} {dt}");
            }
        }
    }
}

#[cfg(feature = "gpu")]
#[test]
fn gpu_lockstep_batch_agrees_with_the_cpu() {
    let Some(ctx) = gpu_common::gpu("gpu_lockstep_batch_agrees_with_the_cpu") else {
        return;
    };
    let (source, target, starts) = setup();
    let opts = RegistrationOptions::default().metric(Metric::Quadric);
    let mut cpu = CpuBackend::new(None).unwrap();
    let prepared_cpu = Prepared::new(&mut cpu, &source, &target, &opts).unwrap();
    let reference = prepared_cpu.register_batch(&mut cpu, &starts).unwrap();
    let mut gpu = GpuBackend::new(ctx);
    let prepared = Prepared::new(&mut gpu, &source, &target, &opts).unwrap();
    let batch = prepared.register_batch(&mut gpu, &starts).unwrap();
    assert_eq!(batch[0].backend.kind, "gpu");
    for (k, (g, c)) in batch.iter().zip(&reference).enumerate() {
        assert_eq!(g.converged, c.converged, "start {k}");
        let (dr, dt) = se3::distance(&g.transform, &c.transform);
        assert!(dr < 1e-4 && dt < 1e-4 * 2.0, "start {k}: {dr} rad {dt}");
    }
}
