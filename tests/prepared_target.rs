//! `PreparedTarget`: one target, its fields built once, many sources and poses.

use d2reg::{register, se3, synthetic, BackendChoice, Error, PreparedTarget, RegistrationOptions};
use nalgebra::{Isometry3, Vector6};

fn cpu() -> RegistrationOptions {
    RegistrationOptions::default()
        .backend(BackendChoice::Cpu)
        .threads(2)
}

fn motion() -> Isometry3<f64> {
    se3::exp(&Vector6::new(0.06, -0.03, 0.02, 0.04, 0.01, -0.02))
}

#[test]
fn registrations_equal_register_bit_for_bit_for_every_source() {
    let target = synthetic::model(60);
    let opts = cpu();
    let mut prepared = PreparedTarget::new(&target, &opts).unwrap();
    assert!(prepared.timings().field > 0.0 && prepared.field_bytes() > 0);
    let start = se3::exp(&Vector6::new(0.01, 0.0, 0.0, 0.0, 0.02, 0.0));
    for seed in [1, 2, 3] {
        let source = synthetic::scan(2500, -0.5, 0.0, &motion(), seed);
        let got = prepared.register(&source, &start).unwrap();
        let want = register(&source, &target, &cpu().initial(start)).unwrap();
        assert_eq!(
            se3::to_matrix(&got.transform),
            se3::to_matrix(&want.transform),
            "seed {seed}"
        );
        assert_eq!(got.iterations, want.iterations);
        assert_eq!(got.information, want.information);
        let (rot, trans) = se3::distance(&got.transform, &motion().inverse());
        assert!(got.converged && rot < 1e-3 && trans < 1e-3, "{rot} {trans}");
        // The fields were built once, by `new`.
        assert_eq!(got.timings.field, 0.0);
    }
}

#[test]
fn batched_scores_equal_single_scores_and_rank_the_truth_first() {
    let target = synthetic::model(60);
    let mut prepared = PreparedTarget::new(&target, &cpu()).unwrap();
    let source = synthetic::scan(2500, -0.5, 0.0, &motion(), 7);
    let truth = motion().inverse();
    let poses: Vec<Isometry3<f64>> = (0..6)
        .map(|k| {
            se3::exp(&Vector6::new(
                0.0,
                0.02 * k as f64,
                0.0,
                0.01 * k as f64,
                0.0,
                0.0,
            )) * truth
        })
        .collect();
    let batch = prepared.score(&source, &poses).unwrap();
    assert_eq!(batch.len(), poses.len());
    for (k, p) in poses.iter().enumerate() {
        let single = prepared.score(&source, std::slice::from_ref(p)).unwrap();
        assert_eq!(single[0], batch[k], "pose {k}");
    }
    // The further from the truth, the higher the cost and the fewer the inliers.
    for w in batch.windows(2) {
        assert!(w[0].cost < w[1].cost, "{batch:?}");
    }
    assert!(batch[0].fitness > 0.9, "{:?}", batch[0]);
    // A registration from a perturbed pose ends at a score no worse than the truth's.
    let r = prepared.register(&source, &poses[2]).unwrap();
    let at_result = prepared.score(&source, &[r.transform]).unwrap()[0];
    assert!(
        at_result.cost <= batch[0].cost * 1.01,
        "{at_result:?} vs {:?}",
        batch[0]
    );
}

#[test]
fn bad_inputs_are_typed_errors() {
    let target = synthetic::model(40);
    let mut prepared = PreparedTarget::new(&target, &cpu()).unwrap();
    let tiny = d2reg::PointCloud::from_world(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]).cloud;
    let e = prepared
        .register(&tiny, &Isometry3::identity())
        .unwrap_err();
    assert!(
        matches!(&e, Error::InvalidInput(m) if m.contains("source cloud has 2 points")),
        "{e}"
    );
    let source = synthetic::scan(500, -0.5, 0.0, &motion(), 1);
    let mut nan = Isometry3::identity();
    nan.translation.vector.x = f64::NAN;
    let e = prepared.score(&source, &[nan]).unwrap_err();
    assert!(
        matches!(&e, Error::InvalidInput(m) if m.contains("non-finite")),
        "{e}"
    );
    let line = d2reg::PointCloud::from_world(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [3.0, 0.0, 0.0],
    ])
    .cloud;
    assert!(matches!(
        PreparedTarget::new(&line, &cpu()),
        Err(Error::Degenerate(_))
    ));
}
