//! The global search's defaults on real low-overlap room scans: a sample of the 3DLoMatch
//! lists (10-30% overlap) of the two scenes in `../shared/data/3dmatch`, against their
//! `gt.log`, as `d2reg eval 3dmatch` scores them.

use d2reg::cpu::CpuBackend;
use d2reg::eval::{self, Benchmark, Criteria, Selection};
use d2reg::global::{FeatureNormals, GlobalOptions};
use d2reg::{BackendChoice, RegistrationOptions};

/// Successes of `opts` on `pairs`.
fn successes(pairs: &[eval::PairSpec], opts: &GlobalOptions) -> usize {
    let mut be = CpuBackend::new(None).unwrap();
    let criteria = Criteria::default();
    pairs
        .iter()
        .map(|p| eval::evaluate_pair(&mut be, p, opts, &criteria).unwrap())
        .filter(|r| r.success)
        .count()
}

/// Half of the benchmark's low-overlap pairs register with no option set, and the
/// sensor-facing normals are what carries them: the same search with normals toward each
/// fragment's centroid registers clearly fewer (on all 814 pairs: 54.4% against 36.0%).
#[test]
fn the_defaults_register_half_of_a_3dlomatch_sample() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/3dmatch");
    let pairs = eval::discover(
        dir,
        &Selection {
            benchmarks: vec![Benchmark::ThreeDLoMatch],
            scenes: Vec::new(),
            limit: Some(20),
        },
    )
    .unwrap();
    assert_eq!(pairs.len(), 40);
    let opts = GlobalOptions::default()
        .registration(RegistrationOptions::default().backend(BackendChoice::Cpu));
    let sensor = successes(&pairs, &opts);
    let centroid = successes(
        &pairs,
        &opts.clone().feature_normals(FeatureNormals::Centroid),
    );
    eprintln!("3DLoMatch sample: {sensor} of 40 (sensor), {centroid} of 40 (centroid)");
    assert!(2 * sensor >= pairs.len(), "{sensor} of {}", pairs.len());
    assert!(
        sensor >= centroid + 4,
        "sensor {sensor}, centroid {centroid}"
    );
}
