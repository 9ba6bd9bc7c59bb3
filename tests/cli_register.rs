//! The `register` and `demo` commands, run as a user would.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_d2reg"))
}

/// Fails with the command's stderr unless it succeeded.
fn assert_ok(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `d2reg register FLAGS... SOURCE TARGET`, run to completion.
fn register(flags: &[&dyn AsRef<OsStr>], source: &Path, target: &Path) -> Output {
    bin()
        .arg("register")
        .args(flags.iter().map(|f| AsRef::<OsStr>::as_ref(*f)))
        .arg(source)
        .arg(target)
        .output()
        .unwrap()
}

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

#[test]
fn register_lidar_pair_prints_json_with_the_documented_keys() {
    let out = register(
        &[&"--backend", &"cpu", &"--voxel", &"0.1", &"--json", &"-"],
        &data("small_gicp/source.ply"),
        &data("small_gicp/target.ply"),
    );
    assert_ok(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "transform",
        "converged",
        "iterations",
        "fitness",
        "rmse",
        "backend",
        "timings_ms",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    for key in ["load", "preprocess", "field", "register", "total"] {
        assert!(
            v["timings_ms"][key].as_f64().unwrap() >= 0.0,
            "timings_ms.{key}"
        );
    }
    assert_eq!(v["converged"], true);
    // Against the reference matrix: the translation is about 0.5 m along x.
    let t = &v["transform"];
    let truth = d2reg::io::read_matrix4(data("small_gicp/T_target_source.txt")).unwrap();
    for i in 0..3 {
        let d = t[i][3].as_f64().unwrap() - truth[i][3];
        assert!(d.abs() < 0.05, "translation {i} off by {d}");
    }
}

#[test]
fn init_output_and_bad_arguments() {
    let dir = tempfile::tempdir().unwrap();
    let src = data("stanford_bunny/bun045.ply");
    let tgt = data("stanford_bunny/bun000.ply");
    // A NaN and a non-rigid --init are rejected with a message naming the problem.
    let nan = dir.path().join("nan.txt");
    std::fs::write(&nan, "1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n").unwrap();
    let scaled = dir.path().join("scaled.txt");
    std::fs::write(&scaled, "2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n").unwrap();
    let far = dir.path().join("far.txt");
    std::fs::write(&far, "1 0 0 1e300\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    for (file, needle) in [(&nan, "nan"), (&scaled, "orthonormal"), (&far, "beyond")] {
        let out = register(&[&"--backend", &"cpu", &"--init", file], &src, &tgt);
        let err = String::from_utf8_lossy(&out.stderr).to_lowercase();
        assert!(!out.status.success() && err.contains(needle), "{err}");
    }
    for args in [
        ["--voxel", "0"],
        ["--max-distance", "-1"],
        ["--threads", "0"],
        ["--coarse-stride", "0"],
        ["--cell", "0"],
        ["--cell", "nan"],
    ] {
        let out = register(&[&args[0], &args[1]], &src, &tgt);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(args[0]),
            "{args:?}: {err}"
        );
    }
    // A field cell far too small for the bunny's extent: refused before any allocation, with
    // the grid's dimensions and the memory it would need.
    let out = register(&[&"--backend", &"cpu", &"--cell", &"1e-7"], &src, &tgt);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    let dims = err
        .split_whitespace()
        .find(|w| w.split('x').count() == 3 && w.split('x').all(|d| d.parse::<u64>().is_ok()));
    assert!(dims.is_some(), "no grid dimensions: {err}");
    assert!(err.contains("bytes ("), "no memory figure: {err}");
    // --output refuses to overwrite an input, and writes the moved source otherwise.
    let out = register(&[&"--backend", &"cpu", &"--output", &src], &src, &tgt);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("refusing"));
    let moved = dir.path().join("moved.ply");
    let out = register(
        &[
            &"--backend",
            &"cpu",
            &"--threads",
            &"1",
            &"--output",
            &moved,
        ],
        &src,
        &tgt,
    );
    assert_ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("T_target_source") && text.contains("timings ms"),
        "{text}"
    );
    // Progress on stderr: a line per stage of the schedule, numbered of its total.
    let err = String::from_utf8_lossy(&out.stderr);
    let stages: Vec<&str> = err.lines().filter(|l| l.contains("  stage ")).collect();
    let n = stages.len();
    assert!(n > 1, "{err}");
    for (i, l) in stages.iter().enumerate() {
        assert!(
            l.contains(&format!("stage {}/{n}: max distance", i + 1)),
            "{err}"
        );
    }
    let written = d2reg::io::read(&moved).unwrap().cloud;
    assert_eq!(written.len(), d2reg::io::read(&src).unwrap().cloud.len());
}

#[cfg(unix)]
#[test]
fn json_replaces_its_file_and_leaves_other_links_to_it_alone() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let run_json = |json: &Path| {
        register(
            &[&"--backend", &"cpu", &"--voxel", &"0.004", &"--json", &json],
            &data("stanford_bunny/bun045.ply"),
            &data("stanford_bunny/bun000.ply"),
        )
    };
    let is_report = |p: &std::path::Path| {
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
        j["transform"].is_array()
    };
    // An existing --json file that is also linked from elsewhere (not an input), with a mode
    // no new file gets whatever the umask (execute bits): the report replaces the name given
    // and keeps the mode; the other link keeps what it held.
    let keep = dir.path().join("keep.txt");
    std::fs::write(&keep, "kept\n").unwrap();
    let report = dir.path().join("r.json");
    std::fs::hard_link(&keep, &report).unwrap();
    std::fs::set_permissions(&report, std::fs::Permissions::from_mode(0o751)).unwrap();
    assert_ok(&run_json(&report));
    assert_eq!(std::fs::read_to_string(&keep).unwrap(), "kept\n");
    assert!(is_report(&report));
    let mode = std::fs::metadata(&report).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o751, "mode {mode:o}");
    // A symbolic link stays a link, and the file it names gets the report.
    let named = dir.path().join("named.json");
    std::fs::write(&named, "old\n").unwrap();
    let link = dir.path().join("link.json");
    std::os::unix::fs::symlink(&named, &link).unwrap();
    assert_ok(&run_json(&link));
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert!(is_report(&named));
    // A dangling link gets its target created, and stays a link.
    let dangling = dir.path().join("dangling.json");
    std::os::unix::fs::symlink("made.json", &dangling).unwrap();
    assert_ok(&run_json(&dangling));
    assert!(std::fs::symlink_metadata(&dangling)
        .unwrap()
        .file_type()
        .is_symlink());
    assert!(is_report(&dir.path().join("made.json")));
    // A link to a pipe (as /dev/stdout is when output is piped) is written in place.
    let to_stdout = dir.path().join("stdout.json");
    std::os::unix::fs::symlink("/proc/self/fd/1", &to_stdout).unwrap();
    let out = run_json(&to_stdout);
    assert_ok(&out);
    assert!(std::fs::symlink_metadata(&to_stdout)
        .unwrap()
        .file_type()
        .is_symlink());
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("\"transform\""),
        "no report on stdout"
    );
    // A read-only file is refused (as writing it in place would be), and left as it was.
    let ro = dir.path().join("ro.json");
    std::fs::write(&ro, "ro\n").unwrap();
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o444)).unwrap();
    let out = run_json(&ro);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("read-only"), "{e}");
    assert_eq!(std::fs::read_to_string(&ro).unwrap(), "ro\n");
    // No temporary file is left behind, after success or failure.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("d2reg-tmp"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn outputs_never_overwrite_inputs_or_each_other_and_are_checked_first() {
    let dir = tempfile::tempdir().unwrap();
    let src = data("stanford_bunny/bun045.ply");
    let tgt = data("stanford_bunny/bun000.ply");
    // Copies, so that a failure of this test cannot damage the shared scans.
    let (s, t) = (dir.path().join("s.ply"), dir.path().join("t.ply"));
    std::fs::copy(&src, &s).unwrap();
    std::fs::copy(&tgt, &t).unwrap();
    let init = dir.path().join("init.txt");
    std::fs::write(&init, "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let before: Vec<Vec<u8>> = [&s, &t, &init]
        .iter()
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    let run = |extra: &[&std::ffi::OsStr]| {
        let mut flags: Vec<&dyn AsRef<OsStr>> = vec![&"--backend", &"cpu", &"--init", &init];
        flags.extend(extra.iter().map(|e| e as &dyn AsRef<OsStr>));
        let out = register(&flags, &s, &t);
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let os = |p: &std::path::Path| p.as_os_str().to_owned();
    let json = std::ffi::OsString::from("--json");
    let output = std::ffi::OsString::from("--output");
    // --json naming the source, the target (through a path with `..`) or --init.
    std::fs::create_dir(dir.path().join("sub")).unwrap();
    let via_dotdot = dir.path().join("sub/../t.ply");
    for victim in [os(&s), os(&via_dotdot), os(&init)] {
        let e = run(&[&json, &victim]);
        assert!(
            e.contains("--json") && e.contains("refusing to overwrite"),
            "{e}"
        );
    }
    // --json naming a hard link to the target: another path, the same file.
    let link = dir.path().join("link.json");
    std::fs::hard_link(&t, &link).unwrap();
    let e = run(&[&json, &os(&link)]);
    assert!(
        e.contains("--json") && e.contains("refusing to overwrite"),
        "{e}"
    );
    // --output and --json naming one existing file through two hard links.
    let (o1, o2) = (dir.path().join("one.ply"), dir.path().join("two.json"));
    std::fs::write(&o1, "x").unwrap();
    std::fs::hard_link(&o1, &o2).unwrap();
    let e = run(&[&output, &os(&o1), &json, &os(&o2)]);
    assert!(e.contains("--output and --json both name"), "{e}");
    // --json and --output naming one file.
    let same = os(&dir.path().join("o.ply"));
    let e = run(&[&output, &same, &json, &same]);
    assert!(e.contains("--output and --json both name"), "{e}");
    // A missing directory, and a bad extension, fail before any loading or registering.
    let missing = os(&dir.path().join("no/such/dir/r.json"));
    let e = run(&[&json, &missing]);
    assert!(
        e.contains("does not exist") && !e.contains("loading"),
        "{e}"
    );
    let e = run(&[&json, &os(dir.path())]);
    assert!(
        e.contains("is a directory") && !e.contains("loading"),
        "{e}"
    );
    let bad = os(&dir.path().join("o.txt"));
    let e = run(&[&output, &bad]);
    assert!(
        e.contains("unknown extension") && !e.contains("loading"),
        "{e}"
    );
    for (p, b) in [&s, &t, &init].iter().zip(&before) {
        assert_eq!(&std::fs::read(p).unwrap(), b, "{} changed", p.display());
    }
    // The extension's case does not matter.
    let upper = dir.path().join("moved.PLY");
    let out = register(
        &[
            &"--backend",
            &"cpu",
            &"--voxel",
            &"0.004",
            &"--output",
            &upper,
        ],
        &s,
        &t,
    );
    assert_ok(&out);
    assert!(d2reg::io::read(&upper).unwrap().cloud.len() > 1000);
}

#[test]
fn output_keeps_invalid_zero_returns_at_zero() {
    // The LiDAR source marks invalid returns as (0, 0, 0); the registration drops them, and the
    // moved cloud must keep them where downstream tools recognise them.
    let dir = tempfile::tempdir().unwrap();
    let src = data("small_gicp/source.ply");
    let moved = dir.path().join("moved.pcd");
    let out = register(
        &[
            &"--backend",
            &"cpu",
            &"--voxel",
            &"0.1",
            &"--output",
            &moved,
        ],
        &src,
        &data("small_gicp/target.ply"),
    );
    assert_ok(&out);
    let input = d2reg::io::read(&src).unwrap().cloud;
    let written = d2reg::io::read(&moved).unwrap().cloud;
    assert_eq!(written.len(), input.len());
    let zeros = |c: &d2reg::PointCloud| {
        (0..c.len())
            .filter(|&i| c.world(i) == glam::DVec3::ZERO)
            .collect::<Vec<_>>()
    };
    let z = zeros(&input);
    assert!(z.len() > 1000, "the source has {} zero returns", z.len());
    assert_eq!(zeros(&written), z);
    // The valid points did move (about 0.5 m).
    let i = (0..input.len()).find(|i| !z.contains(i)).unwrap();
    assert!((written.world(i) - input.world(i)).length() > 0.3);
}

#[test]
fn demo_runs_without_files_and_reports_each_metric() {
    let out = bin().arg("demo").output().unwrap();
    assert_ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    for m in ["point", "plane", "quadric"] {
        assert!(
            text.lines().any(|l| l.starts_with(m)),
            "no {m} row in:\n{text}"
        );
    }
    assert!(
        text.contains("Reached the true pose: plane") && text.contains("settle in far fewer"),
        "{text}"
    );
    // Numbers that mean nothing are refused, negative ones parsed as numbers (clap took
    // `-1` for a flag); a start no metric recovers is said to be one.
    for (args, needle) in [
        (["--angle", "nan"], "--angle"),
        (["--angle", "inf"], "--angle"),
        (["--noise", "-1"], "--noise"),
        (["--noise", "1e9"], "--noise"),
    ] {
        let out = bin().arg("demo").args(args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "{args:?}: {err}"
        );
    }
    let out = bin().args(["demo", "--angle", "-170"]).output().unwrap();
    assert_ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("Not reached: ") && !text.contains("settle in far fewer"),
        "{text}"
    );
}

#[test]
fn clouds_that_never_meet_exit_3_and_write_no_output() {
    // The bunny moved 10 m away from itself: no source point comes near the target.
    let dir = tempfile::tempdir().unwrap();
    let moved = dir.path().join("moved.ply");
    let json = dir.path().join("r.json");
    let far = dir.path().join("far.txt");
    std::fs::write(&far, "1 0 0 10\n0 1 0 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let out = register(
        &[
            &"--backend",
            &"cpu",
            &"--init",
            &far,
            &"--output",
            &moved,
            &"--json",
            &json,
        ],
        &data("stanford_bunny/bun045.ply"),
        &data("stanford_bunny/bun000.ply"),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(
        err.contains("nothing was registered") && err.contains("--output was not written"),
        "{err}"
    );
    assert!(!moved.exists());
    // The report is still written, and says why, in the words the text output uses too.
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(v["reason"], "no_correspondences");
    assert!(String::from_utf8_lossy(&out.stdout).contains("(no_correspondences)"));
}

#[test]
fn robust_kernels_are_chosen_on_the_command_line() {
    let src = data("stanford_bunny/bun045.ply");
    let tgt = data("stanford_bunny/bun000.ply");
    let out = register(
        &[
            &"--backend",
            &"cpu",
            &"--voxel",
            &"0.003",
            &"--kernel",
            &"geman-mcclure",
            &"--kernel-scale",
            &"0.002",
            &"--json",
            &"-",
        ],
        &src,
        &tgt,
    );
    assert_ok(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["kernel"], "geman-mcclure");
    assert_eq!(v["converged"], true);
    for (args, needle) in [
        (vec!["--kernel", "bogus"], "expected none, huber"),
        (vec!["--kernel-scale", "0.01"], "needs a --kernel"),
        (
            vec!["--kernel", "huber", "--kernel-scale", "-1"],
            "--kernel-scale must be positive",
        ),
    ] {
        let flags: Vec<&dyn AsRef<OsStr>> = args.iter().map(|a| a as &dyn AsRef<OsStr>).collect();
        let out = register(&flags, &src, &tgt);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn negative_values_reach_the_checks_and_init_errors_name_the_flag() {
    let src = data("stanford_bunny/bun045.ply");
    let tgt = data("stanford_bunny/bun000.ply");
    for args in [
        ["--max-iterations", "-1"],
        ["--seed", "-1"],
        ["--threads", "-2"],
    ] {
        let out = register(&[&args[0], &args[1]], &src, &tgt);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(args[0]) && !err.contains("unexpected argument"),
            "{args:?}: {err}"
        );
    }
    let out = register(&[&"--init", &"no-such-matrix.txt"], &src, &tgt);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--init: no-such-matrix.txt"),
        "{err}"
    );
    // A cloud passed as --init by mistake is refused without being read whole.
    let out = register(&[&"--init", &tgt], &src, &tgt);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("not a small text file"),
        "{err}"
    );
}

#[test]
fn gpu_without_an_adapter_is_a_clear_error_and_auto_falls_back_to_the_cpu() {
    let src = data("stanford_bunny/bun045.ply");
    let tgt = data("stanford_bunny/bun000.ply");
    // D2REG_ADAPTER filters adapters by name: no adapter is called this.
    let out = bin()
        .env("D2REG_ADAPTER", "no-such-adapter-xyz")
        .args(["register", "--backend", "gpu"])
        .arg(&src)
        .arg(&tgt)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_lowercase();
    assert!(!out.status.success() && err.contains("adapter"), "{err}");
    let out = bin()
        .env("D2REG_ADAPTER", "no-such-adapter-xyz")
        .args(["register", "--backend", "auto", "--json", "-"])
        .arg(&src)
        .arg(&tgt)
        .output()
        .unwrap();
    assert_ok(&out);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["backend"]["kind"], "cpu");
    assert!(
        v["backend"]["fallback"]
            .as_str()
            .unwrap_or("")
            .to_lowercase()
            .contains("adapter"),
        "{}",
        v["backend"]
    );
}

#[test]
fn a_headless_gpu_run_prints_no_spurious_wayland_errors() {
    // Without a desktop session (no XDG_RUNTIME_DIR), Mesa's device-select layer would make
    // libwayland print "error: XDG_RUNTIME_DIR is invalid ..." when the GPU context is created;
    // the CLI turns that layer off. Only meaningful where an adapter exists (lavapipe in CI),
    // so this asks for the GPU explicitly (auto passes over a software adapter).
    let out = bin()
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("NODEVICE_SELECT")
        .args([
            "register",
            "--backend",
            "gpu",
            "--voxel",
            "0.25",
            "--json",
            "-",
        ])
        .arg(data("small_gicp/source.ply"))
        .arg(data("small_gicp/target.ply"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let Some(here) = d2reg::gpu::testing::shared_context().ok() else {
        assert!(
            !d2reg::gpu::testing::gpu_required(),
            "a GPU is required: {stderr}"
        );
        assert!(
            !out.status.success() && stderr.contains("adapter"),
            "{stderr}"
        );
        return;
    };
    assert!(out.status.success(), "{stderr}");
    assert!(!stderr.contains("XDG_RUNTIME_DIR"), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["backend"]["kind"], "gpu", "{}", v["backend"]);
    assert!(v["backend"]["fallback"].is_null(), "{}", v["backend"]);
    // The adapter field by field: the one this machine's headless search picks (the process
    // under test made its own, by the same search).
    let here = here.adapter_report();
    let device = &v["backend"]["device"];
    assert!(!here.name.is_empty());
    assert_eq!(device["name"], here.name.as_str(), "{device}");
    assert_eq!(device["driver"], here.driver.as_str(), "{device}");
    assert_eq!(device["backend"], here.backend.as_str(), "{device}");
    assert_eq!(device["device_type"], here.device_type.as_str(), "{device}");
    assert_eq!(device["subgroups"], here.subgroups, "{device}");
    assert!(device["skipped"].is_array(), "{device}");
    // A software adapter is reported as one, and the text output says what it means.
    let software = v["backend"]["software"].as_bool().unwrap();
    assert_eq!(software, here.device_type == "Cpu", "{}", v["backend"]);
    let out = bin()
        .args(["register", "--backend", "gpu", "--voxel", "0.25"])
        .arg(data("small_gicp/source.ply"))
        .arg(data("small_gicp/target.ply"))
        .output()
        .unwrap();
    assert_ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        text.contains("a software GPU, which runs on this machine's CPU"),
        software,
        "{text}"
    );
}

#[test]
fn auto_runs_on_a_hardware_gpu_only_and_says_why_it_passed_over_the_others() {
    // Issue 21: `auto` must not choose a software adapter (lavapipe) over the CPU backend,
    // which runs the same stages several times faster on the same cores; a software adapter
    // only when asked for (`--backend gpu`, above, or D2REG_ADAPTER naming it).
    let run = |adapter: Option<&str>| {
        let mut cmd = bin();
        cmd.env_remove("D2REG_ADAPTER");
        if let Some(a) = adapter {
            cmd.env("D2REG_ADAPTER", a);
        }
        let out = cmd
            .args(["register", "--voxel", "0.25", "--json", "-"])
            .arg(data("small_gicp/source.ply"))
            .arg(data("small_gicp/target.ply"))
            .output()
            .unwrap();
        assert_ok(&out);
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["backend"].clone()
    };
    let here = d2reg::gpu::testing::shared_context().ok();
    if here.is_none() {
        assert!(!d2reg::gpu::testing::gpu_required(), "a GPU is required");
    }
    let backend = run(None);
    match here.as_ref().map(|c| c.adapter_report()) {
        // Linux without a GPU device node (CI's VM): no hardware GPU can be there, so auto
        // chose the CPU without loading the Vulkan drivers, and says so; lavapipe is still
        // taken when named.
        Some(a) if d2reg::gpu::linux_gpu_device_node().is_none() && cfg!(target_os = "linux") => {
            assert_eq!(backend["kind"], "cpu", "{backend}");
            let why = backend["fallback"].as_str().unwrap_or_default();
            assert!(why.contains("no GPU device node"), "{why}");
            assert!(why.contains("--backend gpu"), "{why}");
            let named = run(Some(&a.name));
            assert_eq!(named["kind"], "gpu", "{named}");
            assert_eq!(named["software"], a.device_type == "Cpu", "{named}");
        }
        // Only a software adapter here, beside a device node: the CPU ran, and the report
        // names the adapter and why it was passed over.
        Some(a) if a.device_type == "Cpu" || a.device_type == "Other" => {
            assert_eq!(backend["kind"], "cpu", "{backend}");
            let why = backend["fallback"].as_str().unwrap_or_default();
            assert!(why.contains(&a.name), "{why}");
            assert!(why.contains("software") || why.contains("Other"), "{why}");
            assert!(why.contains("--backend gpu"), "{why}");
            // Named by the user, it is taken.
            let named = run(Some(&a.name));
            assert_eq!(named["kind"], "gpu", "{named}");
            assert_eq!(named["software"], a.device_type == "Cpu", "{named}");
        }
        // A hardware GPU: auto runs on it.
        Some(a) => {
            assert_eq!(backend["kind"], "gpu", "{backend}");
            assert_eq!(backend["device"]["name"], a.name.as_str(), "{backend}");
        }
        // No adapter at all: the CPU, saying so.
        None => {
            assert_eq!(backend["kind"], "cpu", "{backend}");
            assert!(backend["fallback"].is_string(), "{backend}");
        }
    }
    // A name that matches nothing: the CPU, and the reason names the filter.
    let none = run(Some("no-such-adapter-xyz"));
    assert_eq!(none["kind"], "cpu", "{none}");
}

#[test]
fn more_threads_than_cpus_are_clamped_with_a_warning() {
    // --threads bounds the threads used; asking for far more than the machine has must not
    // start them all (a hundred thousand threads made a run take minutes).
    let out = register(
        &[
            &"--backend",
            &"cpu",
            &"--voxel",
            &"0.004",
            &"--threads",
            &"100000",
        ],
        &data("stanford_bunny/bun045.ply"),
        &data("stanford_bunny/bun000.ply"),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert_eq!(err.matches("--threads 100000: ").count(), 1, "{err}");
}

#[test]
fn a_source_of_only_invalid_zero_returns_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let zeros = dir.path().join("zeros.ply");
    let mut text = String::from(
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
    );
    text += &"0 0 0\n".repeat(5);
    std::fs::write(&zeros, text).unwrap();
    let out = register(
        &[&"--backend", &"cpu"],
        &zeros,
        &data("stanford_bunny/bun000.ply"),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("zeros.ply: 5 of its 5 points are at exactly (0, 0, 0)")
            && err.contains("--keep-zeros"),
        "{err}"
    );
}

#[test]
fn clouds_on_one_line_are_refused_by_role() {
    let dir = tempfile::tempdir().unwrap();
    let line = dir.path().join("line.xyz");
    let rows: String = (0..40)
        .map(|i| format!("{} 0 0\n", i as f32 * 0.01))
        .collect();
    std::fs::write(&line, rows).unwrap();
    let bunny = data("stanford_bunny/bun000.ply");
    for (source, target, role) in [(&line, &bunny, "source"), (&bunny, &line, "target")] {
        let out = register(&[&"--backend", &"cpu"], source, target);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{role}: {err}");
        assert!(
            err.contains(&format!("{role} cloud's")) && err.contains("one line"),
            "{role}: {err}"
        );
    }
}
