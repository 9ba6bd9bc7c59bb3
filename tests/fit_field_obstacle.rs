//! A point cloud as a forbidden region through d2reg's own squared distance field
//! (`fit::FieldObstacle`): its distances against a sphere's exact ones, and a surface fit kept
//! under a scanned sheet that the data rise through.

use d2reg::fit::{self, init, FieldObstacle, FitOptions, Obstacle};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `n` points spread evenly over the sphere of `radius` about `c` (a Fibonacci lattice).
fn sphere(c: Vector3<f64>, radius: f64, n: usize) -> Vec<Vector3<f64>> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            let t = golden * i as f64;
            c + Vector3::new(r * t.cos(), r * t.sin(), z) * radius
        })
        .collect()
}

#[test]
fn field_obstacle_distances_follow_a_sphere_between_its_samples() {
    let c = Vector3::new(5.0, -2.0, 1.0);
    let (big_r, thick) = (1.0, 0.05);
    let cloud = sphere(c, big_r, 4000);
    let obstacle = FieldObstacle::new(&cloud, thick, 0.3).unwrap();
    // The same cloud as a string of balls (nearest sample): what the field improves on.
    let balls = fit::PointObstacle::new(cloud.clone(), thick).unwrap();
    let mut worst_balls: f64 = 0.0;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut worst: f64 = 0.0;
    let mut worst_normal: f64 = 0.0;
    for _ in 0..2000 {
        let dir = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        )
        .normalize();
        let r: f64 = big_r + rng.random_range(-0.2..0.2);
        let x = c + dir * r;
        let f = obstacle.closest(&x);
        // The shell |r − R| < thick is forbidden.
        let exact = (r - big_r).abs() - thick;
        worst = worst.max((f.distance - exact).abs());
        if r > big_r {
            worst_balls = worst_balls.max((balls.closest(&x).distance - exact).abs());
        }
        // The normal points away from the sphere's surface: outward outside, inward inside.
        // (Within the distance error of the surface the side is not determined.)
        let away = if r > big_r { dir } else { -dir };
        if (r - big_r).abs() > 5e-3 {
            worst_normal = worst_normal.max((f.normal - away).norm());
        }
        assert!((f.foot - (x - f.normal * f.distance)).norm() < 1e-9);
    }
    eprintln!(
        "sphere: worst distance error {worst:.2e} (nearest sample outside: {worst_balls:.2e}), \
         worst normal error {worst_normal:.2e}"
    );
    assert!(worst_balls > 10.0 * worst, "{worst_balls} vs {worst}");
    // The lattice's spacing is about 0.056: a nearest-sample distance would err by up to
    // spacing²/(8R) + (spacing/2)²/... ≈ 1e-3 off the surface; the quadric is exact for a
    // sphere up to the curvature estimate's error.
    assert!(worst < 2e-3, "distance error {worst}");
    assert!(worst_normal < 0.08, "normal error {worst_normal}");
    // Far outside the band: reported as the band's width, which no constraint reacts to.
    let far = obstacle.closest(&(c + Vector3::new(3.0, 0.0, 0.0)));
    assert!((far.distance - (0.3 - thick)).abs() < 1e-12, "{far:?}");
}

#[test]
fn field_obstacles_refuse_bad_clouds() {
    let line: Vec<Vector3<f64>> = (0..50).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
    for (pts, radius, band, what) in [
        (line[..5].to_vec(), 0.0, 1.0, "at least 10"),
        (line.clone(), -1.0, 1.0, "radius"),
        (line.clone(), 0.0, 0.0, "band"),
        (
            {
                let mut v = sphere(Vector3::zeros(), 1.0, 100);
                v[7].y = f64::NAN;
                v
            },
            0.0,
            1.0,
            "point 7",
        ),
    ] {
        let e = FieldObstacle::new(&pts, radius, band).err().unwrap();
        assert!(e.to_string().contains(what), "{e} (expected {what})");
    }
}

/// z = 0.3 sin 2x cos 2y over [−1, 1]², with the crest z = 0.3 at (π/4, 0).
fn wave(count: usize, seed: u64) -> Vec<Vector3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count)
        .map(|_| {
            let (x, y): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            Vector3::new(x, y, 0.3 * (2.0 * x).sin() * (2.0 * y).cos())
        })
        .collect()
}

#[test]
fn a_scanned_sheet_keeps_the_surface_under_it() {
    let pts = wave(2500, 2);
    // A sheet at z = 0.2 over the crest, scanned at 2 cm: the data rise to 0.3 through it.
    let (x0, x1, y0, y1, h) = (0.45, 1.1, -0.35, 0.35, 0.2);
    let mut sheet = Vec::new();
    for i in 0..=((x1 - x0) / 0.02) as usize {
        for j in 0..=((y1 - y0) / 0.02) as usize {
            sheet.push(Vector3::new(x0 + 0.02 * i as f64, y0 + 0.02 * j as f64, h));
        }
    }
    let margin = 0.08;
    let obstacle = FieldObstacle::new(&sheet, 0.0, 1.5 * margin).unwrap();
    let patch = init::plane_patch(&pts, 8, 8, 3).unwrap();
    let opts = FitOptions::default().obstacle_margin(margin);
    let free = fit::fit_surface(&pts, &patch, &[], &opts).unwrap();
    let kept = fit::fit_surface(&pts, &patch, &[&obstacle], &opts).unwrap();
    // Highest point of each fit over the sheet's footprint (inset by one sample spacing).
    let highest = |s: &fit::BSplineSurface| {
        let mut top = f64::NEG_INFINITY;
        for i in 0..=200 {
            for j in 0..=200 {
                let x = s.eval(i as f64 / 200.0, j as f64 / 200.0).x;
                if x.x > x0 + 0.02 && x.x < x1 - 0.02 && x.y > y0 + 0.02 && x.y < y1 - 0.02 {
                    top = top.max(x.z);
                }
            }
        }
        top
    };
    let (free_top, kept_top) = (highest(&free.surface), highest(&kept.surface));
    let last = kept.history.last().unwrap();
    eprintln!(
        "sheet at z = {h}: free fit rises to {free_top:.4}, kept fit to {kept_top:.6} \
         ({} steps, rms {:.4}, obstacle violation {:.1e})",
        kept.history.len() - 1,
        last.rms_distance,
        last.obstacle_violation
    );
    assert!(
        free_top > h + 0.05,
        "the data must rise through the sheet: {free_top}"
    );
    assert!(
        last.obstacle_violation <= 1e-6,
        "{}",
        last.obstacle_violation
    );
    // Between the constrained samples (4x denser here) the surface may bulge by the chord's
    // sagitta; the constraint samples themselves are held to 1e-6.
    assert!(
        kept_top <= h + 2e-3,
        "the surface rises to {kept_top} through the sheet at {h}"
    );
}

#[test]
fn the_cli_takes_a_cloud_obstacle_through_its_field_in_3d() {
    let dir = std::env::temp_dir().join(format!("d2reg_field_obstacle_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let write = |name: &str, pts: &[Vector3<f64>]| {
        let path = dir.join(name);
        let text: String = pts
            .iter()
            .map(|p| format!("{} {} {}\n", p.x, p.y, p.z))
            .collect();
        std::fs::write(&path, text).unwrap();
        path
    };
    let data = write("wave.xyz", &wave(2500, 3));
    let mut sheet = Vec::new();
    for i in 0..=32 {
        for j in 0..=35 {
            sheet.push(Vector3::new(
                0.45 + 0.02 * i as f64,
                -0.35 + 0.02 * j as f64,
                0.2,
            ));
        }
    }
    let sheet = write("sheet.xyz", &sheet);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_d2reg"))
        .args(["fit", "surface"])
        .arg(&data)
        .arg("--obstacle")
        .arg(&sheet)
        .args(["--obstacle-margin", "0.08", "--json", "-"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let what = doc["obstacles"][0].as_str().unwrap();
    assert!(what.contains("squared distance field"), "{what}");
    assert!(doc["obstacle_violation"].as_f64().unwrap() <= 1e-6, "{doc}");
    let _ = std::fs::remove_dir_all(&dir);
}
