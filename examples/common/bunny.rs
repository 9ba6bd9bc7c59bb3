//! The bunny scans and the random starts shared by `metric_study`, `foot_point_study` and
//! `curvature_study`, so that all three compare their variants from exactly the same poses.

use std::path::PathBuf;

use d2reg::{se3, PointCloud};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3, Vector6};
use rand::{Rng, SeedableRng};

/// A file of `../shared/data/stanford_bunny`.
pub fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/stanford_bunny"
    ))
    .join(rel)
}

/// The pose of a scan in `bun.conf` (its quaternion convention in the data README).
pub fn pose(name: &str) -> Isometry3<f64> {
    let conf = std::fs::read_to_string(data("bun.conf")).expect("bun.conf");
    let line = conf
        .lines()
        .find(|l| l.starts_with("bmesh") && l.contains(name))
        .expect("pose line");
    let v: Vec<f64> = line
        .split_whitespace()
        .skip(2)
        .map(|t| t.parse().expect("number"))
        .collect();
    let q = UnitQuaternion::from_quaternion(Quaternion::new(v[6], -v[3], -v[4], -v[5]));
    Isometry3::from_parts(Translation3::new(v[0], v[1], v[2]), q)
}

/// `n` starts `deg` degrees from `truth` about random axes (seeded by the angle), rotating
/// about the target's centroid so that the start angle is the only error.
pub fn starts(
    target: &PointCloud,
    truth: &Isometry3<f64>,
    deg: f64,
    n: usize,
) -> Vec<Isometry3<f64>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(deg as u64);
    (0..n)
        .map(|_| {
            let axis = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize();
            let w = axis * f64::to_radians(deg);
            let c = target.centroid().unwrap_or_default().as_dvec3() + target.origin();
            let c = Vector3::new(c.x, c.y, c.z);
            let r = se3::exp(&Vector6::new(w.x, w.y, w.z, 0.0, 0.0, 0.0));
            Translation3::from(c) * r * Translation3::from(-c) * truth
        })
        .collect()
}

/// The `--voxel SIZE` argument of the studies, if given: both clouds are downsampled to it.
pub fn voxel_arg() -> Option<f64> {
    std::env::args()
        .skip_while(|a| a != "--voxel")
        .nth(1)
        .and_then(|v| v.parse().ok())
}

/// A bunny scan, downsampled to `voxel` when given.
pub fn load(name: &str, voxel: Option<f64>) -> Result<PointCloud, d2reg::Error> {
    let c = d2reg::io::read(data(name))?.cloud;
    Ok(match voxel {
        Some(v) => d2reg::preprocess::voxel_downsample(&c, v)?,
        None => c,
    })
}

/// Success (within 1° and 2 mm of the truth), iterations of the successes and cap hits over a
/// cell's starts.
#[derive(Default)]
pub struct Tally {
    /// Starts that succeeded.
    pub ok: usize,
    /// Starts that hit the iteration cap.
    pub cap: usize,
    iterations: Vec<usize>,
}

impl Tally {
    /// Counts one registration against the truth.
    pub fn add(&mut self, r: &d2reg::Registration, truth: &Isometry3<f64>) {
        let (dr, dt) = se3::distance(&r.transform, truth);
        self.cap += r.hit_iteration_cap as usize;
        if dr.to_degrees() < 1.0 && dt < 2e-3 {
            self.ok += 1;
            self.iterations.push(r.iterations);
        }
    }

    /// The median iterations of the successes, or "–".
    pub fn median(&mut self) -> String {
        self.iterations.sort_unstable();
        self.iterations
            .get(self.iterations.len() / 2)
            .map_or("–".to_string(), |v| v.to_string())
    }
}
