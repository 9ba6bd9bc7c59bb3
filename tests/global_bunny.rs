//! Global registration on the Stanford bunny pairs from uniformly random rotations and
//! translations up to 5 cm (the source cloud itself is moved, so the searches see a new pose
//! every time), against the `bun.conf` ground truth.

use std::path::PathBuf;

use d2reg::cpu::CpuBackend;
use d2reg::funnel::bunny_conf_truth;
use d2reg::global::{register_global, GlobalOptions};
use d2reg::registration::prepare_target;
use d2reg::{io, se3, Metric, PointCloud, RegistrationOptions};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

fn load(rel: &str) -> PointCloud {
    io::read(data(rel)).unwrap_or_else(|e| panic!("{e}")).cloud
}

use d2reg::funnel::random_motion;

/// Starts per pair: 6 in CI (`D2REG_GLOBAL_STARTS` sets more; the benchmark runs 50), and
/// `D2REG_GLOBAL_METHOD` (both, sc2, fpfh, multistart, all) picks the searches.
fn starts() -> usize {
    std::env::var("D2REG_GLOBAL_STARTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(6)
}

fn check(source: &str, seed: u64) {
    let src = load(&format!("stanford_bunny/{source}"));
    let mut tgt = load("stanford_bunny/bun000.ply");
    prepare_target(&mut tgt, Metric::Plane).unwrap();
    let truth = bunny_conf_truth(data("stanford_bunny/bun.conf"), source, "bun000.ply").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = starts();
    let mut ok = 0;
    for k in 0..n {
        let m = random_motion(&mut rng, 0.05);
        let moved = src.transformed(&m);
        let truth_k = truth * m.inverse();
        let mut be = CpuBackend::new(None).unwrap();
        let method = std::env::var("D2REG_GLOBAL_METHOD")
            .ok()
            .map(|m| m.parse().unwrap())
            .unwrap_or_default();
        let opts = GlobalOptions::default()
            .method(method)
            .registration(RegistrationOptions::default().metric(Metric::Plane))
            .seed(k as u64);
        let g = register_global(&mut be, &moved, &tgt, &opts).unwrap();
        let (dr, dt) = se3::distance(&g.registration.transform, &truth_k);
        let success = dr.to_degrees() < 0.5 && dt < 1e-3;
        ok += success as usize;
        eprintln!(
            "{source} start {k}: motion {:.1}°, {:.1} mm -> error {:.3}° {:.3} mm, from {:?}, {} corr, {:.0} ms {:?}",
            m.rotation.angle().to_degrees(),
            m.translation.vector.norm() * 1e3,
            dr.to_degrees(),
            dt * 1e3,
            g.initial_from,
            g.correspondences,
            g.timings.total,
            g.timings
        );
    }
    assert!(
        ok as f64 >= 0.95 * n as f64,
        "{source}: {ok} of {n} global registrations within 0.5° and 1 mm"
    );
}

#[test]
fn bun045_global_from_random_poses() {
    check("bun045.ply", 45);
}

#[test]
fn bun315_global_from_random_poses() {
    check("bun315.ply", 315);
}
