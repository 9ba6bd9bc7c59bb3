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

/// `--global-normals` takes sensor or centroid, names a wrong value, and needs `--global`.
#[test]
fn register_global_normals_are_parsed_and_checked() {
    let run = |extra: &[&str]| {
        d2reg()
            .args(["register", &bunny("bun315.ply"), &bunny("bun000.ply")])
            .args(extra)
            .output()
            .unwrap()
    };
    let bad = run(&["--global", "--global-normals", "inward"]);
    assert_eq!(bad.status.code(), Some(2));
    let e = String::from_utf8_lossy(&bad.stderr);
    assert!(
        e.contains("'inward'") && e.contains("sensor or centroid"),
        "{e}"
    );
    let alone = run(&["--global-normals", "centroid"]);
    assert_eq!(alone.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&alone.stderr).contains("--global"));
    let ok = run(&[
        "--global",
        "--global-normals",
        "centroid",
        "--metric",
        "plane",
        "--voxel",
        "0.002",
    ]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
}

#[test]
fn funnel_cli_per_metric_runs_equal_one_library_call_over_all_metrics() {
    // The command runs one metric at a time (to report progress); its results must be those
    // of `run_funnel` over every metric at once, whose target preparation order (the plane
    // metric's normals, then the quadric's curvatures on them) it repeats.
    use d2reg::funnel::{bunny_conf_truth, run_funnel, FunnelOptions, Sweep};
    use d2reg::preprocess::{remove_zeros, voxel_downsample};
    let out = d2reg()
        .args(["funnel", &bunny("bun045.ply"), &bunny("bun000.ply")])
        .args(["--truth-bunny-conf", &bunny("bun.conf")])
        .args([
            "--metric", "all", "--grid", "2", "--angles", "20", "--voxel", "0.004",
        ])
        .args([
            "--max-translation",
            "0.01",
            "--starts",
            "1",
            "--threads",
            "1",
        ])
        .args(["--backend", "cpu", "--json", "-"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("funnel: metric quadric (3 of 3)"));
    let cli: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let read = |n: &str| {
        let c = remove_zeros(&d2reg::io::read(bunny(n)).unwrap().cloud).0;
        voxel_downsample(&c, 0.004).unwrap()
    };
    let truth = bunny_conf_truth(bunny("bun.conf"), "bun045.ply", "bun000.ply").unwrap();
    let opts = FunnelOptions::default()
        .metrics(d2reg::Metric::ALL.to_vec())
        .sweep(Sweep::XzRy {
            n: 2,
            max_translation: 0.01,
            max_angle_deg: 20.0,
            directions: 1,
        })
        .rotation_tolerance_deg(0.5)
        .translation_tolerance(1e-3)
        .registration(Default::default())
        .threads(Some(1));
    let mut backend = d2reg::make_backend(d2reg::BackendChoice::Cpu, Some(1)).unwrap();
    let lib = run_funnel(
        backend.as_mut(),
        &read("bun045.ply"),
        &read("bun000.ply"),
        &truth,
        &opts,
    )
    .unwrap();
    assert_eq!(cli["metrics"].as_array().unwrap().len(), lib.metrics.len());
    for (c, l) in cli["metrics"].as_array().unwrap().iter().zip(&lib.metrics) {
        let c = c["results"].as_array().unwrap();
        assert_eq!(c.len(), l.results.len());
        for (cr, lr) in c.iter().zip(&l.results) {
            assert_eq!(cr["iterations"], lr.iterations, "{}", l.metric);
            // Equal up to the JSON's decimal round trip (serde_json may miss the last bit).
            let d = cr["rotation_error_deg"].as_f64().unwrap() - lr.rotation_error_deg;
            assert!(
                d.abs() <= 1e-12 * lr.rotation_error_deg.max(1.0),
                "{}: {d}",
                l.metric
            );
            let d = cr["translation_error"].as_f64().unwrap() - lr.translation_error;
            assert!(d.abs() <= 1e-15, "{}: {d}", l.metric);
        }
    }
    assert_eq!(cli["backend"]["kind"], "cpu");
}
