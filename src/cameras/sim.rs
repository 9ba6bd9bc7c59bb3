//! The simulator of Ueda et al.'s evaluation: a 4 m x 4 m room, four depth cameras, an object
//! carried through it by a small robot, and the noise model of [`super::sensor`].
//!
//! **The set-up (our choice; the paper gives only the room and the step length).**
//! - The room spans `x, y ∈ [−2, 2]` m with the floor at `z = 0` (world frame, z up).
//! - The cameras hang 2.5 m high in the four corners, `(±2, ±2, 2.5)`, in the order
//!   (−2, −2), (2, −2), (2, 2), (−2, 2), each aimed at the room's centre at 0.5 m height, with the
//!   image's x axis horizontal. The field of view is 70° x 55° (a Kinect-class sensor):
//!   `|x| ≤ tan 35°`, `|y| ≤ tan 27.5°`, ranges 0.3 m to 8 m. From a corner each camera sees
//!   most of the room but not the floor beneath itself, so observations go missing near the
//!   walls.
//! - The robot starts at a random point of the inner 3.6 m x 3.6 m, turns by a Gaussian angle
//!   (σ = 0.6 rad) and moves 0.5 m per step, reflected off the inner walls; the object's height
//!   is a random walk (σ = 0.25 m per step) reflected into `[0, 1]` m.
//! - Noise: Gaussian on `x`, `y` (σ_image) and on the range (σ_depth), drawn again where the
//!   noisy range would fall below 5 cm (a sensor reports no negative ranges), so the range noise
//!   is a Gaussian truncated there (it matters only at σ_depth = 1 m and short range).
//!
//! Everything is drawn from one seeded ChaCha8 stream: a seed gives the same files on every
//! machine.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::error::CamerasError;
use super::observations::Observations;
use super::sensor::{project, Measurement, Noise};

/// Options of [`simulate`].
///
/// `#[non_exhaustive]`: outside d2reg start from `SimOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub struct SimOptions {
    /// Steps of the robot's walk (the paper: 1000).
    pub steps: usize,
    /// The measurement noise.
    pub noise: Noise,
    /// Seed of the walk and the noise.
    pub seed: u64,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            steps: 1000,
            noise: Noise {
                sigma_image: 0.05,
                sigma_depth: 0.2,
            },
            seed: 1,
        }
    }
}

crate::options::setters!(SimOptions {
    steps: usize,
    noise: Noise,
    seed: u64,
} optional {
});

/// What a simulation knows: the cameras' poses (`world_from_camera`, camera 0 first), the noise,
/// and the object's true path.
#[derive(Clone, Debug, PartialEq)]
pub struct Truth {
    /// World-from-camera pose of each camera.
    pub cameras: Vec<Isometry3<f64>>,
    /// The noise the observations were drawn with.
    pub noise: Noise,
    /// The object's position at each step, in the world frame.
    pub path: Vec<Point3<f64>>,
}

/// The truth file's JSON: `{"cameras": [4x4 row-major world-from-camera], "sigma_depth": ..,
/// "sigma_image": ..}`.
#[derive(Serialize, Deserialize)]
struct TruthFile {
    cameras: Vec<[[f64; 4]; 4]>,
    sigma_depth: f64,
    sigma_image: f64,
}

impl Truth {
    /// The relative pose `ⁱT_j` (camera-i-from-camera-j) of the truth.
    pub fn relative(&self, i: usize, j: usize) -> Isometry3<f64> {
        self.cameras[i].inverse() * self.cameras[j]
    }

    /// The truth file's text.
    pub fn to_json(&self) -> String {
        let f = TruthFile {
            cameras: self.cameras.iter().map(crate::se3::to_matrix).collect(),
            sigma_depth: self.noise.sigma_depth,
            sigma_image: self.noise.sigma_image,
        };
        serde_json::to_string_pretty(&f).unwrap_or_default()
    }

    /// Reads a truth file (the path is not part of it: `path` is empty).
    ///
    /// # Errors
    /// [`CamerasError::Truth`] naming what is missing or wrong (a matrix that is not a rigid
    /// motion, a noise that is not positive).
    pub fn parse(text: &str, file: &str) -> Result<Self, CamerasError> {
        let bad = |problem: String| CamerasError::Truth {
            file: file.into(),
            problem,
        };
        let f: TruthFile = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        let noise = Noise {
            sigma_image: f.sigma_image,
            sigma_depth: f.sigma_depth,
        };
        if let Some(problem) = noise.problem() {
            return Err(bad(problem));
        }
        if f.cameras.len() < 2 {
            return Err(bad(format!(
                "{} camera(s); at least 2 are needed",
                f.cameras.len()
            )));
        }
        let cameras = f
            .cameras
            .iter()
            .enumerate()
            .map(|(k, m)| {
                crate::se3::from_matrix(m, 1e-6)
                    .map_err(|e| bad(format!("cameras[{k}]: {}", e.message())))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            cameras,
            noise,
            path: Vec::new(),
        })
    }

    /// Reads a truth file.
    ///
    /// # Errors
    /// [`CamerasError::Io`] and those of [`Self::parse`].
    pub fn read(path: &std::path::Path) -> Result<Self, CamerasError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CamerasError::Io {
            file: file.clone(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &file)
    }
}

/// Half-extent of the room in x and y, metres.
pub const ROOM_HALF: f64 = 2.0;
/// Height of the cameras, metres.
pub const CAMERA_HEIGHT: f64 = 2.5;
/// Largest |x| in view: tan 35°.
pub const FOV_X: f64 = 0.700_207_538_209_709_9;
/// Largest |y| in view: tan 27.5°.
pub const FOV_Y: f64 = 0.520_567_051_971_962_3;
/// Nearest range the cameras measure, metres.
pub const MIN_RANGE: f64 = 0.3;
/// Farthest range the cameras measure, metres.
pub const MAX_RANGE: f64 = 8.0;

/// The four cameras of the room: world-from-camera, in the corners, aimed at (0, 0, 0.5).
pub fn room_cameras() -> Vec<Isometry3<f64>> {
    let target = Point3::new(0.0, 0.0, 0.5);
    [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
        .iter()
        .map(|&(sx, sy)| {
            let eye = Point3::new(sx * ROOM_HALF, sy * ROOM_HALF, CAMERA_HEIGHT);
            look_at(eye, target)
        })
        .collect()
}

/// World-from-camera of a camera at `eye` looking at `target`, image x horizontal (y down).
fn look_at(eye: Point3<f64>, target: Point3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Whether a camera sees a point `p` given in its own frame.
pub fn in_view(p: &Vector3<f64>) -> bool {
    let r = p.norm();
    p.z > 0.0
        && (p.x / p.z).abs() <= FOV_X
        && (p.y / p.z).abs() <= FOV_Y
        && (MIN_RANGE..=MAX_RANGE).contains(&r)
}

/// A standard normal draw (Box-Muller; `rand`'s distributions live in another crate).
pub(crate) fn gaussian(rng: &mut impl Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `v` reflected into `[lo, hi]`.
fn reflect(mut v: f64, lo: f64, hi: f64) -> f64 {
    for _ in 0..4 {
        if v < lo {
            v = 2.0 * lo - v;
        } else if v > hi {
            v = 2.0 * hi - v;
        } else {
            break;
        }
    }
    v.clamp(lo, hi)
}

/// Simulates the room: the robot's walk, what each camera sees, and the noisy measurements.
///
/// # Errors
/// [`CamerasError::InvalidParameter`] for a non-positive noise or zero steps.
pub fn simulate(opts: &SimOptions) -> Result<(Observations, Truth), CamerasError> {
    opts.noise.check()?;
    if opts.steps == 0 {
        return Err(CamerasError::InvalidParameter(
            "steps = 0: the simulation needs at least one step".into(),
        ));
    }
    let cameras = room_cameras();
    let inv: Vec<Isometry3<f64>> = cameras.iter().map(|c| c.inverse()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let inner = ROOM_HALF - 0.2;
    let mut pos = Vector3::new(
        rng.random_range(-inner..inner),
        rng.random_range(-inner..inner),
        rng.random_range(0.0..1.0),
    );
    let mut heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let mut path = Vec::with_capacity(opts.steps);
    let mut steps = Vec::new();
    let mut at = Vec::new();
    for s in 0..opts.steps {
        if s > 0 {
            heading += 0.6 * gaussian(&mut rng);
            let (nx, ny) = (pos.x + 0.5 * heading.cos(), pos.y + 0.5 * heading.sin());
            let (rx, ry) = (reflect(nx, -inner, inner), reflect(ny, -inner, inner));
            if rx != nx {
                heading = std::f64::consts::PI - heading;
            }
            if ry != ny {
                heading = -heading;
            }
            pos = Vector3::new(rx, ry, reflect(pos.z + 0.25 * gaussian(&mut rng), 0.0, 1.0));
        }
        let world = Point3::from(pos);
        path.push(world);
        let mut row = vec![None; cameras.len()];
        for (c, w_c) in inv.iter().enumerate() {
            let p = (w_c * world).coords;
            if !in_view(&p) {
                continue;
            }
            let clean = project(&p).expect("in view means in front");
            let x = clean.x + opts.noise.sigma_image * gaussian(&mut rng);
            let y = clean.y + opts.noise.sigma_image * gaussian(&mut rng);
            let depth = loop {
                let d = clean.depth + opts.noise.sigma_depth * gaussian(&mut rng);
                if d >= 0.05 {
                    break d;
                }
            };
            row[c] = Some(Measurement { x, y, depth });
        }
        if row.iter().any(Option::is_some) {
            steps.push(s as u64);
            at.push(row);
        }
    }
    let truth = Truth {
        cameras,
        noise: opts.noise,
        path,
    };
    let obs = Observations {
        n_cameras: truth.cameras.len(),
        steps,
        at,
    };
    Ok((obs, truth))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cameras_see_most_of_the_walk_and_the_files_round_trip() {
        let (obs, truth) = simulate(&SimOptions {
            steps: 400,
            seed: 3,
            ..Default::default()
        })
        .unwrap();
        // Every camera sees the object often, and every pair sees it together.
        for c in 0..4 {
            let k = obs.count(c);
            assert!(k > 200, "camera {c} saw {k} of 400 steps");
        }
        for i in 0..4 {
            for j in i + 1..4 {
                assert!(obs.common(i, j) > 100, "{i}-{j}: {}", obs.common(i, j));
            }
        }
        // The walk stays in the room at 0.5 m per step (less at a reflection).
        for w in truth.path.windows(2) {
            let d = (w[1].xy() - w[0].xy()).norm();
            assert!(d <= 0.5 + 1e-9, "{d}");
        }
        assert!(truth
            .path
            .iter()
            .all(|p| p.x.abs() <= 2.0 && p.y.abs() <= 2.0 && (0.0..=1.0).contains(&p.z)));
        let back = Observations::parse(&obs.to_csv(), None, "sim").unwrap();
        assert_eq!(back, obs);
        let t = Truth::parse(&truth.to_json(), "truth").unwrap();
        for (a, b) in t.cameras.iter().zip(&truth.cameras) {
            assert!((a.to_homogeneous() - b.to_homogeneous()).abs().max() < 1e-12);
        }
        // The measurements follow the noise model: the range error's spread is σ_depth.
        let inv = truth.cameras[0].inverse();
        let errs: Vec<f64> = obs
            .steps
            .iter()
            .zip(&obs.at)
            .filter_map(|(&s, row)| {
                row[0].map(|m| m.depth - (inv * truth.path[s as usize]).coords.norm())
            })
            .collect();
        let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
        assert!((rms - 0.2).abs() < 0.03, "range error rms {rms}");
        // Seeded: the same files again.
        let (again, _) = simulate(&SimOptions {
            steps: 400,
            seed: 3,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(again, obs);
    }
}
