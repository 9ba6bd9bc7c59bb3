//! The benchmark protocol of `d2reg::eval` on a tiny fixture in 3DMatch's layout with known
//! answers, and its bad inputs. The fixture's fragments are copies of one bunny scan moved by
//! known motions; its `gt.log` gives one pair its true pose and another a pose 40 cm off, so
//! a correct protocol reports exactly one success of two whatever the registration does right.

use std::path::{Path, PathBuf};
use std::process::Command;

use d2reg::eval::{self, Benchmark, Criteria, EvalError, Selection};
use d2reg::global::GlobalOptions;
use d2reg::preprocess::voxel_downsample;
use d2reg::{se3, Error, RegistrationOptions};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

const SCENE: &str = "bunny-scene";

fn bunny() -> d2reg::PointCloud {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/stanford_bunny/bun000.ply");
    let c = d2reg::io::read(&p).unwrap_or_else(|e| panic!("{e}")).cloud;
    voxel_downsample(&c, 0.002).unwrap()
}

fn write_log(path: &Path, entries: &[(usize, usize, Isometry3<f64>)]) {
    let mut s = String::new();
    for (i, j, t) in entries {
        s += &format!("{i}\t{j}\t3\n");
        for row in se3::to_matrix(t) {
            s += &format!(
                "{:.12} {:.12} {:.12} {:.12}\n",
                row[0], row[1], row[2], row[3]
            );
        }
    }
    std::fs::write(path, s).unwrap();
}

/// The fixture: fragment k is the scan moved by `motions[k]`; pair (0, 1) lists its true
/// pose, pair (0, 2) a pose 40 cm off the truth. Returns the directory and the true poses.
fn fixture(dir: &Path) -> [Isometry3<f64>; 2] {
    let scan = bunny();
    let motions = [
        Isometry3::identity(),
        Isometry3::from_parts(
            Translation3::new(0.05, -0.02, 0.01),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 1.9, -0.4)),
        ),
        Isometry3::from_parts(
            Translation3::new(-0.03, 0.04, 0.02),
            UnitQuaternion::from_scaled_axis(Vector3::new(-1.2, 0.2, 2.2)),
        ),
    ];
    let frag = dir.join("fragments").join(SCENE);
    std::fs::create_dir_all(&frag).unwrap();
    for (k, m) in motions.iter().enumerate() {
        d2reg::io::write_ply(
            frag.join(format!("cloud_bin_{k}.ply")),
            &scan.transformed(m),
        )
        .unwrap();
    }
    // T maps fragment j into fragment i's frame: M_i M_j⁻¹.
    let t01 = motions[0] * motions[1].inverse();
    let t02 = motions[0] * motions[2].inverse();
    let bench = dir.join("benchmarks/3DMatch").join(SCENE);
    std::fs::create_dir_all(&bench).unwrap();
    let wrong = Translation3::new(0.4, 0.0, 0.0) * t02;
    write_log(&bench.join("gt.log"), &[(0, 1, t01), (0, 2, wrong)]);
    // Information of 1000 points for translation (so the protocol RMSE of a pure
    // translation error is its length).
    let mut info = String::new();
    for (i, j) in [(0, 1), (0, 2)] {
        info += &format!("{i} {j} 3\n");
        for r in 0..6 {
            let row: Vec<String> = (0..6)
                .map(|c| if r == c { "1000".into() } else { "0".into() })
                .collect();
            info += &(row.join(" ") + "\n");
        }
    }
    std::fs::write(bench.join("gt.info"), info).unwrap();
    [t01, t02]
}

fn opts() -> GlobalOptions {
    GlobalOptions::default()
        .registration(RegistrationOptions::default().backend(d2reg::BackendChoice::Cpu))
}

#[test]
fn the_protocol_counts_a_right_and_a_wrong_ground_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let [t01, t02] = fixture(tmp.path());
    let pairs = eval::discover(tmp.path(), &Selection::default()).unwrap();
    assert_eq!(pairs.len(), 2);
    assert_eq!(
        (pairs[0].i, pairs[0].j, pairs[0].benchmark),
        (0, 1, Benchmark::ThreeDMatch)
    );
    assert!(pairs[0].source.ends_with("cloud_bin_1.ply"));
    assert!(pairs[0].target.ends_with("cloud_bin_0.ply"));
    assert!(se3::distance(&pairs[0].truth, &t01).1 < 1e-9);
    assert!(pairs[1].information.is_some());
    let mut be = d2reg::cpu::CpuBackend::new(None).unwrap();
    let criteria = Criteria::default();
    let results: Vec<_> = pairs
        .iter()
        .map(|p| eval::evaluate_pair(&mut be, p, &opts(), &criteria).unwrap())
        .collect();
    // The registration finds the true motions (copies of one scan)...
    for (r, t) in results.iter().zip([t01, t02]) {
        let est = se3::from_matrix(&r.transform, 1e-6).unwrap();
        let (dr, dt) = se3::distance(&est, &t);
        assert!(dr.to_degrees() < 1.0 && dt < 0.005, "{r:?}");
        // Copies: every match the true pose maps within 10 cm... most of them.
        assert!(r.matches > 0);
    }
    // ... so the right ground truth is a success and the wrong one, 40 cm off, is not.
    assert!(results[0].success && results[0].translation_error < 0.005);
    assert!(!results[1].success);
    assert!(
        (results[1].translation_error - 0.4).abs() < 0.01,
        "{:?}",
        results[1]
    );
    assert!(
        results[0].match_inlier_ratio > 0.5,
        "{}",
        results[0].match_inlier_ratio
    );
    // The protocol RMSE of the wrong one is its translation error (information 1000 I).
    let rmse = results[1].rmse.unwrap();
    assert!((rmse - results[1].translation_error).abs() < 0.02, "{rmse}");
    let s = eval::summarize(&results, &criteria);
    assert_eq!(s.len(), 2);
    assert_eq!(s[1].scene, "all");
    assert_eq!((s[1].pairs, s[1].successes), (2, 1));
    assert_eq!(s[1].recall, 0.5);
    assert_eq!(s[1].rmse_recall, Some(0.5));
}

fn log_path(dir: &Path) -> PathBuf {
    dir.join("benchmarks/3DMatch").join(SCENE).join("gt.log")
}

fn layout(dir: &Path, log: &str) {
    std::fs::create_dir_all(dir.join("fragments").join(SCENE)).unwrap();
    std::fs::create_dir_all(log_path(dir).parent().unwrap()).unwrap();
    std::fs::write(log_path(dir), log).unwrap();
}

const IDENTITY: &str = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";

#[test]
fn an_empty_pair_list_is_an_error_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    layout(tmp.path(), "\n\n");
    let e = eval::discover(tmp.path(), &Selection::default()).unwrap_err();
    assert!(
        matches!(e, EvalError::Empty { ref file } if file.ends_with("gt.log")),
        "{e}"
    );
}

#[test]
fn a_missing_fragment_is_named_with_its_pair() {
    let tmp = tempfile::tempdir().unwrap();
    layout(tmp.path(), &format!("0 7 8\n{IDENTITY}"));
    let e = eval::discover(tmp.path(), &Selection::default()).unwrap_err();
    match e {
        EvalError::MissingFragment { file, i, j, .. } => {
            assert!(file.ends_with("cloud_bin_7.ply") || file.ends_with("cloud_bin_0.ply"));
            assert_eq!((i, j), (0, 7));
        }
        other => panic!("{other}"),
    }
}

#[test]
fn malformed_gt_log_lines_are_errors_with_their_line() {
    let tmp = tempfile::tempdir().unwrap();
    for (log, line, words) in [
        (format!("0 1\n{IDENTITY}"), 1, "pair header"),
        (format!("0 x 3\n{IDENTITY}"), 1, "field j = 'x'"),
        (
            "0 1 3\n1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n".to_string(),
            4,
            "column 4",
        ),
        (
            "0 1 3\n1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n".to_string(),
            3,
            "4 numbers",
        ),
        (
            "0 1 3\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n".to_string(),
            1,
            "rotation",
        ),
        ("0 1 3\n1 0 0 0\n0 1 0 0\n".to_string(), 1, "2 of its 4"),
    ] {
        layout(tmp.path(), &log);
        let e = eval::discover(tmp.path(), &Selection::default()).unwrap_err();
        match &e {
            EvalError::Parse {
                line: l, problem, ..
            } => {
                assert_eq!(*l, line, "{e}");
                assert!(problem.contains(words), "{e}");
            }
            other => panic!("{log:?}: {other}"),
        }
        assert!(e.to_string().contains("gt.log:"), "{e}");
    }
}

#[test]
fn a_directory_not_in_the_layout_or_an_unknown_scene_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let e = eval::discover(tmp.path(), &Selection::default()).unwrap_err();
    assert!(e.to_string().contains("no benchmarks/ folder"), "{e}");
    layout(tmp.path(), &format!("0 1 3\n{IDENTITY}"));
    let e = eval::discover(
        tmp.path(),
        &Selection {
            scenes: vec!["kitchen".into()],
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("scene 'kitchen'"), "{e}");
    let e = eval::discover(
        tmp.path(),
        &Selection {
            benchmarks: vec![Benchmark::ThreeDLoMatch],
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("benchmarks/3DLoMatch"), "{e}");
    // Through the library's error type too.
    let lib: Error = e.into();
    assert!(lib.to_string().contains("3DLoMatch"));
}

#[test]
fn the_cli_reports_recall_and_json() {
    let tmp = tempfile::tempdir().unwrap();
    fixture(tmp.path());
    let out = Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .args(["eval", "3dmatch"])
        .arg(tmp.path())
        .args(["--backend", "cpu", "--json", "-"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let all = &doc["summaries"][1];
    assert_eq!(all["scene"], "all");
    assert_eq!(all["pairs"], 2);
    assert_eq!(all["successes"], 1);
    assert_eq!(doc["pairs"].as_array().unwrap().len(), 2);
    // The table goes to stderr when the JSON takes stdout.
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("recall") && err.contains("50.0%"), "{err}");

    let out = Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .args(["eval", "3dmatch"])
        .arg(tmp.path().join("nowhere"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no benchmarks/ folder"));
}
