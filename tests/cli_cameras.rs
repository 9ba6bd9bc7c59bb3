//! `d2reg cameras`: simulate, estimate on the files a user would write, the JSON, and every
//! bad-input path's error naming the file, line, field and value.

use std::path::Path;
use std::process::{Command, Output};

fn d2reg(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .arg("cameras")
        .args(args)
        .output()
        .unwrap()
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "stdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails(out: &Output) -> String {
    assert!(
        !out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn simulate_then_estimate_with_each_method_and_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let obs = dir.path().join("obs.csv");
    let text = ok(&d2reg(&[
        "simulate",
        "--sigma-depth",
        "0.05",
        "--sigma-image",
        "0.01",
        "--steps",
        "200",
        "--seed",
        "3",
        "--out",
        s(&obs),
    ]));
    assert!(text.contains("camera 3: saw the object"), "{text}");
    let truth = dir.path().join("obs.truth.json");
    assert!(
        truth.exists(),
        "the truth is written beside the observations"
    );
    let header = std::fs::read_to_string(&obs).unwrap();
    assert!(header.starts_with("step,camera,x,y,depth\n"));
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    assert_eq!(t["cameras"].as_array().unwrap().len(), 4);
    assert_eq!(t["sigma_depth"], 0.05);
    for method in ["ml", "pf+ml"] {
        let json = dir
            .path()
            .join(format!("{}.json", method.replace('+', "_")));
        let out = d2reg(&[
            "estimate",
            s(&obs),
            "--truth",
            s(&truth),
            "--method",
            method,
            "--particles",
            "500",
            "--backend",
            "cpu",
            "--json",
            s(&json),
        ]);
        let text = ok(&out);
        assert!(text.contains("0<-1") && text.contains("2<-3"), "{text}");
        assert!(
            text.contains("mean error of the poses to camera 0"),
            "{text}"
        );
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let poses = v["relative_poses"].as_array().unwrap();
        assert_eq!(poses.len(), 6, "every pair, camera 0 first");
        assert_eq!(
            (poses[0]["i"].as_u64(), poses[0]["j"].as_u64()),
            (Some(0), Some(1))
        );
        // The transform is camera-i-from-camera-j: compare 0<-1 with the truth's matrices.
        let m = |v: &serde_json::Value| -> nalgebra::Matrix4<f64> {
            let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
            nalgebra::Matrix4::from_fn(|r, c| rows[r][c])
        };
        let w0 = m(&t["cameras"][0]);
        let w1 = m(&t["cameras"][1]);
        let want = w0.try_inverse().unwrap() * w1;
        let got = m(&poses[0]["transform"]);
        let dt = (got.fixed_view::<3, 1>(0, 3) - want.fixed_view::<3, 1>(0, 3)).norm();
        assert!(dt < 0.03, "{method}: 0<-1 translation off by {dt} m");
        let cov: Vec<Vec<f64>> = serde_json::from_value(poses[0]["covariance"].clone()).unwrap();
        assert_eq!(cov.len(), 6);
        assert!(cov[3][3] > 0.0 && cov[3][3] < 1e-3, "{:?}", cov[3]);
        assert!(v["initial_poses"].as_array().is_some_and(|a| a.len() == 4));
        assert!(
            v["mean_error"]["position_mm"].as_f64().unwrap() < 30.0,
            "{}",
            v["mean_error"]
        );
    }
    // Without a truth the noise must be given.
    let e = fails(&d2reg(&["estimate", s(&obs)]));
    assert!(
        e.contains("--sigma-depth") && e.contains("--sigma-image"),
        "{e}"
    );
    let text = ok(&d2reg(&[
        "estimate",
        s(&obs),
        "--sigma-depth",
        "0.05",
        "--sigma-image",
        "0.01",
    ]));
    assert!(!text.contains("error "), "no truth, no errors: {text}");
    // A noise ten times too small (or depths that are z, or pixels) is flagged: the residuals
    // are far larger than the noise given explains.
    let out = d2reg(&[
        "estimate",
        s(&obs),
        "--sigma-depth",
        "0.005",
        "--sigma-image",
        "0.001",
    ]);
    ok(&out);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("warning: the residuals are") && e.contains("not z"),
        "{e}"
    );
    let out = d2reg(&["estimate", s(&obs), "--truth", s(&truth)]);
    assert!(
        !String::from_utf8_lossy(&out.stderr).contains("warning"),
        "the right noise: no warning"
    );
    // `--json -`: standard output is the JSON alone (the report goes to standard error).
    let out = d2reg(&["estimate", s(&obs), "--truth", s(&truth), "--json", "-"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON alone on stdout");
    assert!(
        v["ml"]["chi2_per_dof"].as_f64().unwrap() < 2.0,
        "{}",
        v["ml"]
    );
    // The JSON may not replace an input.
    let e = fails(&d2reg(&[
        "estimate",
        s(&obs),
        "--truth",
        s(&truth),
        "--json",
        s(&obs),
    ]));
    assert!(e.contains("input file"), "{e}");
    assert!(std::fs::read_to_string(&obs)
        .unwrap()
        .starts_with("step,camera"));
}

#[test]
fn each_bad_observation_file_gets_an_error_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let good_rows = |n: usize, cams: &[usize]| {
        let mut t = String::new();
        for step in 0..n {
            for &c in cams {
                t += &format!("{step},{c},0.{c}1,0.0{step},{}\n", 2.0 + c as f64 * 0.1);
            }
        }
        t
    };
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "nan.csv",
            "step,camera,x,y,depth\n0,0,0.1,0.1,2\n0,1,0.1,0.1,NaN\n".into(),
            "nan.csv:3: field depth = NaN",
        ),
        (
            "neg.csv",
            "step,camera,x,y,depth\n0,0,0.1,0.1,2\n0,1,0.1,0.1,-1.5\n".into(),
            "neg.csv:3: field depth = -1.5",
        ),
        (
            "order.csv",
            "step,camera,x,y,depth\n5,0,0.1,0.1,2\n4,1,0.1,0.1,2\n".into(),
            "step 4 comes after step 5",
        ),
        (
            "unknown.csv",
            "step,camera,x,y,depth\n0,0,0.1,0.1,2\n0,9999,0.1,0.1,2\n".into(),
            "camera 9999 is unknown",
        ),
        (
            "gap.csv",
            format!("step,camera,x,y,depth\n{}", good_rows(5, &[0, 2])),
            "camera 1 has no observations",
        ),
        (
            "apart.csv",
            format!(
                "step,camera,x,y,depth\n{}5,2,0.1,0.1,2\n",
                good_rows(5, &[0, 1])
            ),
            "never see the object at the same step",
        ),
        (
            "few.csv",
            format!(
                "step,camera,x,y,depth\n{}5,1,0.1,0.1,2\n5,2,0.1,0.1,2\n",
                good_rows(5, &[0, 1])
            ),
            "only 1 step",
        ),
        (
            "header.csv",
            "t,cam,u,v,r\n0,0,0.1,0.1,2\n".into(),
            "the header must be `step,camera,x,y,depth`",
        ),
        (
            "field.csv",
            "step,camera,x,y,depth\n0,0,0.1,zero,2\n".into(),
            "field.csv:2: field y = \"zero\"",
        ),
    ];
    for (name, text, want) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let e = fails(&d2reg(&[
            "estimate",
            s(&path),
            "--sigma-depth",
            "0.1",
            "--sigma-image",
            "0.01",
        ]));
        assert!(e.contains(want), "{name}: {e}");
        assert!(!e.contains("panicked"), "{name}: {e}");
    }
    // A missing file, and a truth with fewer cameras than the observations use.
    let e = fails(&d2reg(&[
        "estimate",
        "/no/such/obs.csv",
        "--sigma-depth",
        "0.1",
        "--sigma-image",
        "0.1",
    ]));
    assert!(e.contains("/no/such/obs.csv"), "{e}");
    let obs = dir.path().join("sim.csv");
    ok(&d2reg(&["simulate", "--steps", "50", "--out", s(&obs)]));
    let truth = dir.path().join("two.json");
    std::fs::write(
        &truth,
        r#"{"cameras": [[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]], [[1,0,0,1],[0,1,0,0],[0,0,1,0],[0,0,0,1]]], "sigma_depth": 0.2, "sigma_image": 0.05}"#,
    )
    .unwrap();
    let e = fails(&d2reg(&["estimate", s(&obs), "--truth", s(&truth)]));
    assert!(
        e.contains("camera 2 is unknown") && e.contains("the truth has 2 cameras"),
        "{e}"
    );
    // Bad options.
    let e = fails(&d2reg(&[
        "simulate",
        "--sigma-depth",
        "-1",
        "--out",
        s(&dir.path().join("x.csv")),
    ]));
    assert!(e.contains("sigma_depth = -1"), "{e}");
    let e = fails(&d2reg(&[
        "estimate",
        s(&obs),
        "--method",
        "pf",
        "--particles",
        "3",
        "--sigma-depth",
        "0.1",
        "--sigma-image",
        "0.1",
    ]));
    assert!(e.contains("particles = 3"), "{e}");
}
