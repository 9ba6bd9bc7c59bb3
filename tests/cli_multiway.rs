//! `d2reg multiway` and `d2reg batch`: the sharded pairwise stage gives the single-process
//! result bit for bit, the outputs, and the bad inputs.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_d2reg"))
}

fn bunny(name: &str) -> String {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny"
    ))
    .join(name)
    .display()
    .to_string()
}

fn scans() -> Vec<String> {
    ["bun000.ply", "bun045.ply", "bun315.ply", "chin.ply"]
        .iter()
        .map(|n| bunny(n))
        .collect()
}

fn run(cmd: &mut Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// The edges without their timings.
fn edges(v: &serde_json::Value) -> Vec<serde_json::Value> {
    v["edges"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let mut e = e.clone();
            e.as_object_mut().unwrap().remove("ms");
            e
        })
        .collect()
}

#[test]
fn sharded_batches_give_the_single_process_edges_and_poses() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let single = d.join("single.json");
    run(bin()
        .arg("multiway")
        .args(scans())
        .args(["--backend", "cpu", "--refine", "0", "--json"])
        .arg(&single)
        .arg("--log")
        .arg(d.join("poses.log"))
        .arg("--output")
        .arg(d.join("merged.ply"))
        .args(["--merge-voxel", "0.002"]));
    let pairs = d.join("pairs.jsonl");
    run(bin()
        .arg("multiway")
        .args(scans())
        .args(["--backend", "cpu", "--pairs-out"])
        .arg(&pairs));
    let lines = std::fs::read_to_string(&pairs).unwrap().lines().count();
    assert_eq!(lines, 6, "4 scans, all pairs");
    for k in 1..=3 {
        run(bin()
            .arg("batch")
            .arg(&pairs)
            .args(["--shard", &format!("{k}/3"), "--out"])
            .arg(d.join(format!("edges{k}.jsonl"))));
    }
    let sharded = d.join("sharded.json");
    // The shards' files in another order: the result does not depend on it.
    run(bin()
        .arg("multiway")
        .args(scans())
        .args(["--backend", "cpu", "--json"])
        .arg(&sharded)
        .arg("--edges")
        .args([3, 1, 2].map(|k| d.join(format!("edges{k}.jsonl")))));
    let (a, b) = (json(&single), json(&sharded));
    assert_eq!(edges(&a), edges(&b));
    assert_eq!(a["poses"], b["poses"]);
    assert_eq!(a["components"], serde_json::json!([[0, 1, 2, 3]]));
    // The .log has one entry per scan, the first the identity; the merged cloud exists.
    let log = std::fs::read_to_string(d.join("poses.log")).unwrap();
    assert_eq!(log.lines().count(), 4 * 5);
    assert!(log.starts_with("0 0 4\n1 0 0 0\n"), "{log}");
    let merged = d2reg::io::read(d.join("merged.ply").as_path())
        .unwrap()
        .cloud;
    assert!(merged.len() > 10_000, "{}", merged.len());
    // The .log reads back as initial poses.
    run(bin()
        .arg("multiway")
        .args(scans())
        .args(["--backend", "cpu", "--loops", "overlap", "--initial-poses"])
        .arg(d.join("poses.log"))
        .arg("--json")
        .arg(d.join("again.json")));
    let again = json(&d.join("again.json"));
    assert_eq!(again["components"], serde_json::json!([[0, 1, 2, 3]]));
}

#[test]
fn bad_inputs_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let manifest = d.join("scans.txt");
    std::fs::write(
        &manifest,
        format!("# scans\n{}\nmissing.ply\n", bunny("bun000.ply")),
    )
    .unwrap();
    let fail = |cmd: &mut Command| {
        let out = cmd.output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let err = fail(bin().arg("multiway").arg("--manifest").arg(&manifest));
    assert!(
        err.contains("line 3") && err.contains("missing.ply"),
        "{err}"
    );
    let err = fail(bin().args(["multiway", &bunny("bun000.ply"), &bunny("bun000.ply")]));
    assert!(err.contains("scans 0 and 1 are the same file"), "{err}");
    let err = fail(bin().args(["multiway", &bunny("bun000.ply")]));
    assert!(err.contains("at least 2 scans"), "{err}");
    let err = fail(bin().args([
        "multiway",
        &bunny("bun000.ply"),
        &bunny("bun045.ply"),
        &bunny("bun090.ply"),
        "--loops",
        "overlap",
    ]));
    assert!(err.contains("initial poses"), "{err}");
    let pairs = d.join("pairs.jsonl");
    std::fs::write(&pairs, "{\"i\": 0}\n").unwrap();
    let err = fail(
        bin()
            .arg("batch")
            .arg(&pairs)
            .args(["--shard", "3/2", "--out"])
            .arg(d.join("e.jsonl")),
    );
    assert!(err.contains("--shard 3/2"), "{err}");
    let err = fail(
        bin()
            .arg("batch")
            .arg(&pairs)
            .arg("--out")
            .arg(d.join("e.jsonl")),
    );
    assert!(err.contains("line 1"), "{err}");
}
