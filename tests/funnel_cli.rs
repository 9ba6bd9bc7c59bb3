//! `d2reg funnel` and `d2reg register --global` from the command line.

use std::process::Command;

fn d2reg() -> Command {
    Command::new(env!("CARGO_BIN_EXE_d2reg"))
}

fn bunny(n: &str) -> String {
    format!(
        "{}/../shared/data/stanford_bunny/{n}",
        env!("CARGO_MANIFEST_DIR")
    )
}

#[test]
fn funnel_cli_writes_json_and_png() {
    let dir = tempfile::tempdir().unwrap();
    let (json, png) = (dir.path().join("f.json"), dir.path().join("f.png"));
    let out = d2reg()
        .args(["funnel", &bunny("bun045.ply"), &bunny("bun000.ply")])
        .args(["--truth-bunny-conf", &bunny("bun.conf")])
        .args([
            "--metric", "plane", "--grid", "2", "--angles", "5", "--voxel", "0.004",
        ])
        .args(["--max-translation", "0.005", "--starts", "1"])
        .arg("--json")
        .arg(&json)
        .arg("--png")
        .arg(&png)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let m = &doc["metrics"][0];
    assert_eq!(m["metric"], "plane");
    assert_eq!(m["results"].as_array().unwrap().len(), 4);
    // ±5° and ±5 mm from the truth are well inside the plane metric's funnel.
    assert_eq!(m["successes"], 4, "{m}");
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    // Both were written through temporary files that are gone.
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains("d2reg-tmp")), "{names:?}");
}

#[test]
fn funnel_cli_refuses_bad_arguments() {
    let run = |extra: &[&str]| {
        let out = d2reg()
            .args(["funnel", &bunny("bun045.ply"), &bunny("bun000.ply")])
            .args(extra)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    assert!(run(&[]).contains("--truth"));
    let conf = bunny("bun.conf");
    assert!(run(&["--truth-bunny-conf", &conf, "--sweep", "spiral"]).contains("spiral"));
    assert!(run(&["--truth-bunny-conf", &conf, "--angles", "1,x"]).contains("'x'"));
    assert!(run(&["--truth-bunny-conf", &conf, "--metric", "nope"]).contains("nope"));
    // Sweeps too large to run (a typo's worth) are refused by count, not by an abort in the
    // allocator.
    let e = run(&["--truth-bunny-conf", &conf, "--grid", "100000"]);
    assert!(
        e.contains("20000000000 starts") && e.contains("at most 1000000"),
        "{e}"
    );
    let e = run(&[
        "--truth-bunny-conf",
        &conf,
        "--sweep",
        "so3",
        "--starts",
        "100000000000",
    ]);
    assert!(e.contains("starts per metric; at most"), "{e}");
    // Outputs never overwrite an input or each other.
    let dir = tempfile::tempdir().unwrap();
    let both = dir.path().join("f.png");
    let both = both.to_str().unwrap();
    let e = run(&["--truth-bunny-conf", &conf, "--json", both, "--png", both]);
    assert!(e.contains("--json") && e.contains("--png"), "{e}");
    let e = run(&["--truth-bunny-conf", &conf, "--json", &bunny("bun045.ply")]);
    assert!(e.contains("refusing to overwrite"), "{e}");
    let e = run(&["--truth-bunny-conf", &conf, "--json", &conf]);
    assert!(e.contains("refusing to overwrite"), "{e}");
    let jpg = dir.path().join("f.jpg");
    let e = run(&["--truth-bunny-conf", &conf, "--png", jpg.to_str().unwrap()]);
    assert!(e.contains("name it .png"), "{e}");
}

#[test]
fn register_global_reports_where_the_initial_pose_came_from() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("g.json");
    let out = d2reg()
        .args(["register", &bunny("bun315.ply"), &bunny("bun000.ply")])
        .args([
            "--global", "--metric", "plane", "--voxel", "0.002", "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let from = doc["global"]["initial_from"].as_str().unwrap();
    assert!(from == "fpfh_ransac" || from == "multistart", "{from}");
    let w = doc["global"]["winner"].as_u64().unwrap() as usize;
    assert_eq!(doc["global"]["candidates"][w]["from"], from);
    assert_eq!(doc["converged"], true);
}
