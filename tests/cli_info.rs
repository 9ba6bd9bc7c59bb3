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
        "format", "points", "fields", "bbox_min", "bbox_max", "spacing", "dropped",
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
