//! `d2reg info` on real files: the JSON it prints parses and holds the README's facts.

use std::process::Command;

fn info(args: &[&str]) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .arg("info")
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

const SOURCE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../shared/data/small_gicp/source.ply"
);

#[test]
fn info_json_on_the_lidar_scan() {
    let v = info(&[SOURCE, "--json"]);
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    let mut want = [
        "format", "points", "fields", "bbox_min", "bbox_max", "spacing", "dropped", "normals",
    ];
    want.sort();
    let mut keys = keys;
    keys.sort();
    assert_eq!(keys, want);
    assert_eq!(v["format"], "PLY binary_little_endian");
    assert_eq!(v["points"], 69792);
    assert_eq!(v["dropped"], 0);
    assert_eq!(
        v["fields"],
        serde_json::json!(["x", "y", "z", "scalar_intensity"])
    );
    // README: about 42 m x 58 m x 12 m.
    let ext: Vec<f64> = (0..3)
        .map(|i| v["bbox_max"][i].as_f64().unwrap() - v["bbox_min"][i].as_f64().unwrap())
        .collect();
    let mut sorted = ext.clone();
    sorted.sort_by(f64::total_cmp);
    assert!(
        (sorted[0] - 12.0).abs() < 3.0 && (sorted[2] - 58.0).abs() < 8.0,
        "{ext:?}"
    );
    let s = v["spacing"].as_f64().unwrap();
    assert!(s > 0.0 && s < 1.0, "spacing {s}");
    assert!(v["normals"].is_null(), "the scan has no normals");
}

#[test]
fn info_counts_the_normals_registration_cannot_use() {
    // PCL's bun0.pcd carries normals; a copy with two of them NaN and one zero.
    let bun0 = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/pcl/bun0.pcd");
    let v = info(&[bun0, "--json"]);
    assert_eq!(v["normals"]["count"], 397);
    assert_eq!(v["normals"]["unusable"], 0);
    let text = std::fs::read_to_string(bun0).unwrap();
    let (head, body) = text.split_at(text.find("DATA ascii\n").unwrap() + 11);
    let mut lines: Vec<String> = body.lines().map(str::to_string).collect();
    for (i, n) in [(3, "nan nan nan"), (10, "nan 0 1"), (20, "0 0 0")] {
        let mut f: Vec<&str> = lines[i].split_whitespace().collect();
        let n: Vec<&str> = n.split(' ').collect();
        f[3..6].copy_from_slice(&n);
        lines[i] = f.join(" ");
    }
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad_normals.pcd");
    std::fs::write(&bad, format!("{head}{}\n", lines.join("\n"))).unwrap();
    let v = info(&[bad.to_str().unwrap(), "--json"]);
    assert_eq!(v["normals"]["count"], 397);
    assert_eq!(v["normals"]["unusable"], 3);
    // And `register` onto that file as the target leaves those three points out, says so, and
    // registers (before, a NaN normal could end a stage at once as "converged").
    let bun4 = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/pcl/bun4.pcd");
    let out = Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .args(["register", "--backend", "cpu", "--metric", "plane", bun4])
        .arg(&bad)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("leaving those 3 target points out"), "{err}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("converged: true"));
}

#[test]
fn info_drop_zeros_counts_the_invalid_returns() {
    let v = info(&[SOURCE, "--json", "--drop-zeros"]);
    assert_eq!(v["points"], 69792 - 5107);
    assert_eq!(v["dropped"], 5107);
}

#[test]
fn info_text_and_errors() {
    let bunny = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data/pcl/bun0.pcd");
    let out = Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .args(["info", bunny])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    assert!(
        text.contains("points:   397") && text.contains("PCD ascii"),
        "{text}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .args(["info", "/no/such/file.ply"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/file.ply"));
}

#[test]
fn info_when_drop_zeros_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("zeros.xyz");
    std::fs::write(&p, "0 0 0\n0 0 0\nnan 1 2\n").unwrap();
    let v = info(&[p.to_str().unwrap(), "--json", "--drop-zeros"]);
    assert_eq!(v["points"], 0);
    assert_eq!(v["dropped"], 3, "one non-finite point and two zeros");
    assert!(v["bbox_min"].is_null() && v["spacing"].is_null(), "{v}");
    assert_eq!(v["format"], "XYZ text");
}
