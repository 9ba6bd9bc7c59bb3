//! Convergence funnels on bun045 → bun000 (downsampled for speed) against the bun.conf truth.

use std::path::{Path, PathBuf};

use d2reg::cpu::CpuBackend;
use d2reg::funnel::{
    bunny_conf_pose, bunny_conf_truth, render_png, run_funnel, starts, FunnelOptions, Prepared,
    Sweep,
};
use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, register_with, se3, Metric, PointCloud, RegistrationOptions};
use nalgebra::{Point3, Vector3};

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

fn pair() -> (PointCloud, PointCloud, nalgebra::Isometry3<f64>) {
    let load = |n: &str| {
        let c = io::read(data(&format!("stanford_bunny/{n}")))
            .unwrap()
            .cloud;
        voxel_downsample(&c, 0.003).unwrap()
    };
    let truth =
        bunny_conf_truth(data("stanford_bunny/bun.conf"), "bun045.ply", "bun000.ply").unwrap();
    (load("bun045.ply"), load("bun000.ply"), truth)
}

#[test]
fn funnel_succeeds_near_the_truth_and_fails_far_from_it() {
    let (src, tgt, truth) = pair();
    let opts = FunnelOptions::default()
        // (Point-to-point on 3 mm voxel centroids is biased by about 1° even from the truth,
        // so it is not asked to succeed here; the full-resolution funnels are in the benchmark.)
        .metrics(vec![Metric::Plane, Metric::Quadric])
        .sweep(Sweep::XzRy {
            n: 3,
            max_translation: 0.01,
            max_angle_deg: 170.0,
            directions: 1,
        });
    let mut be = CpuBackend::new(None).unwrap();
    let r = run_funnel(&mut be, &src, &tgt, &truth, &opts).unwrap();
    assert_eq!(r.starts.len(), 9);
    for m in &r.metrics {
        eprintln!("{}: {:?}", m.metric, m.grid);
        for res in &m.results {
            eprintln!(
                "  {:.3}° {:.3} mm",
                res.rotation_error_deg,
                res.translation_error * 1e3
            );
        }
        // Middle row (0°, offsets of 0 and ±1 cm) must succeed; ±170° about y
        // shows the bunny its back and must not.
        // (Quadric from −1 cm on 3 mm voxels stops at about 0.7° / 1.4 mm: only its centre
        // cell, the truth itself, is required.)
        if m.metric == Metric::Plane {
            assert_eq!(m.grid[1], vec![1.0; 3], "{}", m.metric);
        } else {
            assert_eq!(m.grid[1][1], 1.0, "{}", m.metric);
        }
        assert_eq!(m.grid[0], vec![0.0; 3], "{}", m.metric);
        assert_eq!(m.grid[2], vec![0.0; 3], "{}", m.metric);
        let ok = m.grid.iter().flatten().filter(|&&v| v == 1.0).count();
        assert_eq!(m.successes, ok);
        assert!((m.success_rate - ok as f64 / 9.0).abs() < 1e-12);
        let area = m.funnel_area.unwrap();
        assert!((area - m.success_rate * 4.0 * 0.01 * 170.0).abs() < 1e-12);
        assert!(m.starts_per_second > 0.0);
        for res in &m.results {
            assert_eq!(
                res.success,
                res.rotation_error_deg < 0.5 && res.translation_error < 1e-3
            );
        }
    }
    let png = tempfile::NamedTempFile::with_suffix(".png").unwrap();
    render_png(&r, png.path()).unwrap();
    let bytes = std::fs::read(png.path()).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
    assert_eq!(width, 2 * 430 + 110, "two panels and the colour bar");
}

#[test]
fn so3_starts_have_the_requested_initial_errors() {
    let (src, _, truth) = pair();
    let c = src.centroid().unwrap().as_dvec3() + src.origin();
    let center = truth * Point3::new(c.x, c.y, c.z);
    let sweep = Sweep::So3 {
        angles_deg: vec![10.0, 90.0],
        starts: 5,
        max_translation: 0.05,
        seed: 9,
    };
    let s = starts(&sweep, &truth, center.coords).unwrap();
    assert_eq!(s.len(), 10);
    for (k, st) in s.iter().enumerate() {
        let (dr, _) = se3::distance(&st.initial, &truth);
        let want = if k < 5 { 10.0 } else { 90.0 };
        assert!((dr.to_degrees() - want).abs() < 1e-9, "{}", dr.to_degrees());
        // The source centroid is displaced by exactly the start's translation, within 5 cm.
        let moved = st.initial * Point3::new(c.x, c.y, c.z);
        let t = Vector3::from(st.translation);
        assert!(((moved - center) - t).norm() < 1e-9);
        assert!(t.norm() <= 0.05);
    }
    // Seeded: the same seed repeats the starts, another seed does not.
    assert_eq!(starts(&sweep, &truth, center.coords).unwrap(), s);
    let other = Sweep::So3 {
        angles_deg: vec![10.0, 90.0],
        starts: 5,
        max_translation: 0.05,
        seed: 10,
    };
    assert_ne!(starts(&other, &truth, center.coords).unwrap(), s);
}

#[test]
fn a_prepared_run_equals_register_with_and_the_funnel_ignores_thread_count() {
    let (src, mut tgt, truth) = pair();
    prepare_target(&mut tgt, Metric::Quadric).unwrap();
    let init = se3::exp(&nalgebra::Vector6::new(0.1, -0.2, 0.05, 0.01, 0.0, -0.01)) * truth;
    let opts = RegistrationOptions::default()
        .metric(Metric::Quadric)
        .initial(init);
    let mut be = CpuBackend::new(None).unwrap();
    let direct = register_with(&mut be, &src, &tgt, &opts).unwrap();
    let prepared = Prepared::new(&mut be, &src, &tgt, &opts).unwrap();
    let shared = prepared.register(&init).unwrap();
    assert_eq!(
        se3::to_matrix(&direct.transform),
        se3::to_matrix(&shared.transform)
    );
    assert_eq!(direct.iterations, shared.iterations);

    let fopts = |threads| {
        FunnelOptions::default()
            .metrics(vec![Metric::Plane])
            .sweep(Sweep::So3 {
                angles_deg: vec![30.0, 60.0],
                starts: 3,
                max_translation: 0.03,
                seed: 4,
            })
            .threads(Some(threads))
    };
    let one = run_funnel(&mut be, &src, &tgt, &truth, &fopts(1)).unwrap();
    let two = run_funnel(&mut be, &src, &tgt, &truth, &fopts(2)).unwrap();
    assert_eq!(one.threads, 1);
    assert_eq!(two.threads, 2);
    assert_eq!(one.metrics[0].results, two.metrics[0].results);
    assert_eq!(one.metrics[0].rate_by_angle.len(), 2);
}

#[test]
fn bad_funnel_inputs_are_refused_with_their_values() {
    let (src, tgt, truth) = pair();
    let mut be = CpuBackend::new(None).unwrap();
    let run = |sweep, metrics: Vec<Metric>, be: &mut CpuBackend| {
        let opts = FunnelOptions::default().metrics(metrics).sweep(sweep);
        run_funnel(be, &src, &tgt, &truth, &opts)
            .unwrap_err()
            .to_string()
    };
    let grid = |n, directions, t: f64| Sweep::XzRy {
        n,
        max_translation: t,
        max_angle_deg: 10.0,
        directions,
    };
    assert!(run(grid(1, 1, 0.01), vec![Metric::Point], &mut be).contains("got 1"));
    assert!(run(grid(3, 0, 0.01), vec![Metric::Point], &mut be).contains("direction"));
    assert!(run(grid(3, 1, f64::NAN), vec![Metric::Point], &mut be).contains("NaN"));
    assert!(run(grid(3, 1, 0.01), vec![], &mut be).contains("metric"));
    let so3 = Sweep::So3 {
        angles_deg: vec![],
        starts: 2,
        max_translation: 0.0,
        seed: 0,
    };
    assert!(run(so3, vec![Metric::Point], &mut be).contains("angle"));

    let conf = "camera 0 0 0 0 0 0 1\nbmesh a.ply 0 0 0 0 0 0 1\nbmesh b.ply 0 0 x 0 0 0 1\n";
    let f = Path::new("bun.conf");
    assert!(bunny_conf_pose(conf, f, "a.ply").is_ok());
    let e = bunny_conf_pose(conf, f, "b.ply").unwrap_err().to_string();
    assert!(e.contains("line 3"), "{e}");
    let e = bunny_conf_pose(conf, f, "c.ply").unwrap_err().to_string();
    assert!(e.contains("c.ply"), "{e}");
    let e = bunny_conf_truth(Path::new("/nonexistent/bun.conf"), "a", "b").unwrap_err();
    assert!(e.to_string().contains("/nonexistent/bun.conf"));
}
