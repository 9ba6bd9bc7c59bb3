//! `d2reg fit curve` and `d2reg fit surface` end to end: outputs written and readable, inputs
//! never overwritten, bad input reported as an error that names the problem.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn d2reg(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .args(args)
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Points on the ellipse with semi-axes 2 and 1 (deterministic angles, a small wobble
/// along the normal), as two-column text.
fn ellipse_file(dir: &Path, name: &str, count: usize) -> PathBuf {
    let mut s = String::from("# x y\n");
    for i in 0..count {
        let t = i as f64 * std::f64::consts::TAU / count as f64;
        let w = 0.01 * (7.0 * t).sin();
        let (nx, ny) = (t.cos(), 2.0 * t.sin());
        let l = nx.hypot(ny);
        s += &format!("{} {}\n", 2.0 * t.cos() + w * nx / l, t.sin() + w * ny / l);
    }
    let p = dir.join(name);
    std::fs::write(&p, s).unwrap();
    p
}

#[test]
fn fit_curve_writes_json_png_and_ply() {
    let dir = tempfile::tempdir().unwrap();
    let input = ellipse_file(dir.path(), "e.xyz", 400);
    let (json, png, ply) = (
        dir.path().join("fit.json"),
        dir.path().join("fit.png"),
        dir.path().join("curve.ply"),
    );
    let o = d2reg(&[
        "fit",
        "curve",
        input.to_str().unwrap(),
        "--closed",
        "--control-points",
        "16",
        "--json",
        json.to_str().unwrap(),
        "--png",
        png.to_str().unwrap(),
        "--output",
        ply.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["control_points"].as_array().unwrap().len(), 16);
    assert_eq!(v["closed"], true);
    assert_eq!(v["degree"], 3);
    // The wobble is ±0.01: the fit follows it to within that.
    let rms = v["rms_distance"].as_f64().unwrap();
    assert!(rms < 0.01, "rms {rms}");
    assert!(v["iterations"].as_array().unwrap().len() >= 2);
    let png_bytes = std::fs::read(&png).unwrap();
    assert_eq!(&png_bytes[1..4], b"PNG");
    // The PLY polyline reads back through d2reg's own reader.
    let loaded = d2reg::io::read(&ply).unwrap();
    assert_eq!(loaded.cloud.len(), 320);
    let text = std::fs::read_to_string(&ply).unwrap();
    assert!(text.contains("element edge 320"));
}

#[test]
fn fit_surface_writes_a_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let mut s = String::new();
    for i in 0..40 {
        for j in 0..40 {
            let (x, y) = (i as f64 / 39.0 * 2.0 - 1.0, j as f64 / 39.0 * 2.0 - 1.0);
            s += &format!("{x} {y} {}\n", 0.2 * x * x - 0.1 * y);
        }
    }
    let input = dir.path().join("s.xyz");
    std::fs::write(&input, s).unwrap();
    let (json, ply) = (dir.path().join("s.json"), dir.path().join("s.ply"));
    let o = d2reg(&[
        "fit",
        "surface",
        input.to_str().unwrap(),
        "--control-points",
        "6",
        "5",
        "--json",
        json.to_str().unwrap(),
        "--output",
        ply.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["control_points"].as_array().unwrap().len(), 30);
    // A quadratic graph is in the bicubic space: the fit is exact up to the solver.
    assert!(
        v["rms_distance"].as_f64().unwrap() < 1e-4,
        "{}",
        v["rms_distance"]
    );
    let text = std::fs::read_to_string(&ply).unwrap();
    assert!(text.contains("element face"));
}

#[test]
fn outputs_never_overwrite_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let input = ellipse_file(dir.path(), "e.xyz", 100);
    let before = std::fs::read(&input).unwrap();
    let o = d2reg(&[
        "fit",
        "curve",
        input.to_str().unwrap(),
        "--closed",
        "--output",
        input.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("is an input file"), "{}", stderr(&o));
    assert_eq!(std::fs::read(&input).unwrap(), before);
}

/// Runs `d2reg fit curve FILE --closed EXTRA..` and returns its error message.
fn curve_error(file: &Path, extra: &[&str]) -> String {
    let mut args = vec!["fit", "curve", file.to_str().unwrap(), "--closed"];
    args.extend_from_slice(extra);
    let o = d2reg(&args);
    assert!(
        !o.status.success(),
        "expected a failure: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    stderr(&o)
}

#[test]
fn bad_inputs_are_errors_that_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    // Fewer points than control points.
    let few = ellipse_file(dir.path(), "few.xyz", 8);
    let e = curve_error(&few, &["--control-points", "16"]);
    assert!(
        e.contains("8 data points cannot determine a spline with 16"),
        "{e}"
    );
    // NaN in two-column text.
    let nan = dir.path().join("nan.xyz");
    std::fs::write(&nan, "0 0\n1 0\nnan 1\n").unwrap();
    let e = curve_error(&nan, &[]);
    assert!(e.contains("line 3") && e.contains("not finite"), "{e}");
    // All points on a line.
    let line = dir.path().join("line.xyz");
    let text: String = (0..50).map(|i| format!("{} {}\n", i, 2 * i)).collect();
    std::fs::write(&line, text).unwrap();
    let e = curve_error(&line, &[]);
    assert!(e.contains("lie on a line"), "{e}");
    // A control net larger than the data support: a quarter arc and 40 control points.
    let arc = dir.path().join("arc.xyz");
    let text: String = (0..200)
        .map(|i| {
            let t = i as f64 / 200.0 * std::f64::consts::FRAC_PI_2;
            format!("{} {}\n", 2.0 * t.cos(), t.sin())
        })
        .collect();
    std::fs::write(&arc, text).unwrap();
    let e = curve_error(&arc, &["--control-points", "40"]);
    assert!(e.contains("no data point in its support"), "{e}");
    // Infeasible constraints: two overlapping boxes across the curve's vertex at (2, 0); a
    // sample there is nearest to the face x = 2.2 of one and x = 1.8 of the other.
    let input = ellipse_file(dir.path(), "e.xyz", 300);
    let boxes = dir.path().join("boxes.json");
    std::fs::write(
        &boxes,
        r#"{"boxes": [{"lo": [1.5, -1.0], "hi": [2.2, 1.0]}, {"lo": [1.8, -1.0], "hi": [2.5, 1.0]}]}"#,
    )
    .unwrap();
    let e = curve_error(&input, &["--obstacle", boxes.to_str().unwrap()]);
    assert!(e.contains("infeasible"), "{e}");
    // A malformed obstacle.
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, r#"{"discs": [{"centre": [1.0], "radius": 0.5}]}"#).unwrap();
    let e = curve_error(&input, &["--obstacle", bad.to_str().unwrap()]);
    assert!(e.contains("array of 2 numbers"), "{e}");
    // A slice with no point in it.
    let e = curve_error(&input, &["--slice", "z=5", "--thickness", "0.1"]);
    assert!(e.contains("no point of the 300 lies in the slice"), "{e}");
}

#[test]
fn a_fit_continues_from_its_own_json_and_from_a_hand_written_net() {
    let dir = tempfile::tempdir().unwrap();
    let input = ellipse_file(dir.path(), "e.xy", 400);
    let run = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec!["fit", "curve", input.to_str().unwrap(), "--json", "-"];
        args.extend_from_slice(extra);
        let o = d2reg(&args);
        assert!(o.status.success(), "{extra:?}: {}", stderr(&o));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    // Three steps from the default start, then the rest from the written JSON: the second fit
    // starts where the first stopped (same RMS at its iteration 0) and improves on it.
    let first = run(&[
        "--closed",
        "--control-points",
        "12",
        "--max-iterations",
        "1",
    ]);
    let saved = dir.path().join("first.json");
    std::fs::write(&saved, serde_json::to_vec(&first).unwrap()).unwrap();
    let second = run(&["--initial", saved.to_str().unwrap()]);
    let rms =
        |v: &serde_json::Value, i: usize| v["iterations"][i]["rms_distance"].as_f64().unwrap();
    let first_last = first["rms_distance"].as_f64().unwrap();
    assert!(
        (rms(&second, 0) - first_last).abs() <= 1e-12 * first_last,
        "{} vs {first_last}",
        rms(&second, 0)
    );
    assert!(second["rms_distance"].as_f64().unwrap() < first_last);
    assert_eq!(second["control_points"].as_array().unwrap().len(), 12);
    assert_eq!(second["closed"], true);
    // A hand-written net: an open quadratic with uniform knots over the upper half.
    let hand = dir.path().join("hand.json");
    std::fs::write(
        &hand,
        r#"{"degree": 2, "control_points": [[2, 0], [2, 1], [0, 1.5], [-2, 1], [-2, 0]]}"#,
    )
    .unwrap();
    let h = run(&["--initial", hand.to_str().unwrap()]);
    assert_eq!(h["closed"], false);
    assert_eq!(h["degree"], 2);
    // Bad nets name the problem.
    for (text, what) in [
        (
            r#"{"degree": 3, "closed": true, "control_points": [[0, 0], [1, 0]]}"#,
            "control points",
        ),
        (
            r#"{"degree": 2, "knots": [0, 1], "control_points": [[0, 0], [1, 0], [1, 1]]}"#,
            "\"knots\" has 2 values",
        ),
        (
            r#"{"degree": 2, "control_points": [[0, 0], [1, "a"], [1, 1]]}"#,
            "control_points[1][1]",
        ),
        (
            r#"{"kind": "surface", "degree": 2, "control_points": []}"#,
            "a surface, not a curve",
        ),
        ("not json", "--initial"),
    ] {
        std::fs::write(&hand, text).unwrap();
        let o = d2reg(&[
            "fit",
            "curve",
            input.to_str().unwrap(),
            "--initial",
            hand.to_str().unwrap(),
        ]);
        assert!(!o.status.success(), "{text}");
        let e = stderr(&o);
        assert!(e.contains(what) && e.contains("hand.json"), "{text}: {e}");
    }
}
