//! The particle filter of Ueda, Nikolaidis, Kamol, Hayashi and Arai: for each camera pair
//! `(i, j)`, `i < j`, a weighted particle set approximating `p(ⁱT_j | observations)` on SE(3).
//!
//! Each step at which both cameras of a pair see the object:
//! 1. **Weighting** (eqs 25-27): every particle's weight is multiplied by
//!    `p(ζ_j | ζ_i, T)` through seven sigma points ([`super::pose_likelihood`]; on the GPU with
//!    `shaders/pose_likelihood.wgsl`, all pairs in one dispatch), tempered where one step's
//!    likelihood is too narrow for the set (below).
//! 2. **Estimate**: the weighted mean (translation mean, rotation by the weighted quaternion
//!    average: the leading eigenvector of `Σ wₙ qₙ qₙᵀ`), and the weighted covariance of the
//!    particles' offsets from it in the tangent space of [`crate::se3`].
//! 3. **Resampling** (when the weights have degenerated): `(1 − α − β) N` particles by systematic resampling of the weights, `α N`
//!    drawn anew from the step's measurements, `β N` from the three-camera constraint; every
//!    weight is then `1/N`.
//!
//! **Decisions where the paper's summary is silent (and why).**
//! - *Sampling from measurements* (eqs 3-19). One synchronised pair of measurements fixes
//!   `ⁱp = ⁱT_j ʲp` and leaves the rotation free: the paper draws a roll about the line of sight
//!   and solves pan and tilt in closed form, whose ± roots need a choice. We draw `ⁱp` and `ʲp`
//!   from the sensor model, the line of sight's direction `u` in camera i's frame uniformly on
//!   the sphere and the roll `ψ` uniformly, and set `R = Rot(u, ψ) · Rot(ʲp̂ → u)`,
//!   `t = ⁱp − R ʲp`: the two-root ambiguity disappears (each direction `u` is one root), and the
//!   rotations so drawn are uniform on SO(3), the uninformative prior that one measurement
//!   leaves. A pair's set starts with all `N` particles drawn so at its first common step.
//! - *Three-camera constraint* (eqs 20-24). For each of `β N` particles: a third camera `k` drawn
//!   uniformly among those whose sets with both `i` and `j` have started, `ⁱT_k` and `ᵏT_j` drawn
//!   from those sets by weight (a set `(k, i)` with `k < i` gives `ⁱT_k` by inversion), composed
//!   `ⁱT_j = ⁱT_k ᵏT_j` (the weight `η w_ik w_kj` is what drawing by weight realises), and moved
//!   by the perturbation below.
//! - *Perturbation* "±5°, ±0.05 m": the α and β particles are moved by a rotation and a
//!   translation with each component uniform in ±5° and ±0.05 m. The resampled particles get a
//!   Gaussian kernel (a regularised particle filter: a static parameter's particles would
//!   otherwise collapse onto copies of a few), whose spread is [`KERNEL_BANDWIDTH`] times the
//!   spread of the best `⌈ESS⌉` particles by weight (at least 20), clamped to [0.01°, 5°] and
//!   [0.1 mm, 0.05 m] (the weighted spread itself is zero when one particle takes all the
//!   weight, which low noise makes common), after shrinking them towards the mean by
//!   `√(1 − h²)` (Liu and West) so that the kernel does not inflate the set at every
//!   resampling. (A kernel with the spread's full 6x6 covariance, rotation and translation
//!   correlated, was tried: no better at high noise, and 60-85 mm instead of 12-21 mm at low
//!   noise on seeds 1-3.)
//! - *When to resample*: when the effective sample size falls below half the set
//!   ([`RESAMPLE_ESS`]). At high noise one step's likelihood barely separates the particles (at
//!   σ_depth 1.0 m, σ_image 0.05 the posterior after 1000 steps is about 1°, so one step's is
//!   about 30° wide), and resampling at 90% of the set, as before, redrew the set (with the
//!   kernel and the α and β particles) every step or two: the fresh α and β particles, 2% of the
//!   set each time, then survived long enough to hold the set's spread at 8-20° and the kernel
//!   at its 5° cap, and the set never narrowed (`examples/cameras_diag.rs`, seed 1). At half the
//!   set the weights carry several steps' evidence between resamplings and the spread falls to
//!   the posterior's, about 1° and 60 mm at 1000 steps there.
//! - *Tempering* (the paper is silent): a step whose likelihood alone would leave fewer than
//!   [`TEMPER_ESS`] of the set effective particles (at low noise early in a run, when the set is
//!   still far wider than one step's likelihood) enters with its log-likelihood scaled by the
//!   largest `φ ≤ 1` that keeps that many (bisection): the set cannot represent a likelihood
//!   narrower than its spacing, and without the scaling it collapsed onto the one particle that
//!   happened to be nearest, 60-120 mm off at σ_depth 0.02 m, from where the kernel's steps,
//!   tied to the collapsed spread, crawled. The evidence so left out is not recovered; at low
//!   noise there is plenty (ML is within 3-4 mm), and at high noise `φ` is 1 on almost every
//!   step.
//! - *The likelihood*: the seven sigma points as an iterated unscented transform, with no
//!   normalisation that depends on the particle ([`super::pose_likelihood`] says why: the
//!   mixture of the seven points that this filter used before has its maximum metres from the
//!   truth at high noise).
//! - *Randomness*: each pair has its own ChaCha8 stream (seeded from the filter's seed and the
//!   pair), and pairs are processed in parallel only where nothing depends on order, so a rerun
//!   with the same seed is bit-identical on the same backend, whatever the thread count.

use nalgebra::{
    Isometry3, Matrix4, Matrix6, Quaternion, Translation3, UnitQuaternion, Vector3, Vector6,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::error::CamerasError;
use super::observations::Observations;
use super::pose_likelihood::{self, LikelihoodParams, PairInput, Particle};
use super::sensor::{back_project, sigma_points, Measurement, Noise, SIGMA_WEIGHTS};
use super::sim::gaussian;
use super::RelativePose;

/// Resampling happens when the effective sample size `1 / Σ w²` falls below this fraction of the
/// set.
pub const RESAMPLE_ESS: f64 = 0.5;

/// A step whose likelihood alone would leave fewer effective particles than this fraction of
/// the set is tempered: its log-likelihood is scaled by the largest `φ ≤ 1` that keeps this many.
pub const TEMPER_ESS: f64 = 0.1;

/// Bandwidth of the regularisation kernel relative to the particles' spread; the particles are
/// first shrunk towards the mean by `√(1 − h²)` (Liu and West 2001), so that the kernel keeps
/// the set's mean and covariance instead of inflating them at every resampling.
pub const KERNEL_BANDWIDTH: f64 = 0.3;

/// The fewest particles whose spread sets the kernel's (the best by weight).
const ELITE_MIN: usize = 20;

/// Options of the particle filter (the paper's values by default).
///
/// `#[non_exhaustive]`: outside d2reg start from `FilterOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub struct FilterOptions {
    /// Particles per pair (the paper: 2000).
    pub particles: usize,
    /// Fraction of particles drawn anew from the measurements at each resampling (1%).
    pub alpha: f64,
    /// Fraction drawn from the three-camera constraint (1%); 0 turns the constraint off.
    pub beta: f64,
    /// Largest rotation of the perturbation, per axis, in degrees (5°).
    pub perturb_degrees: f64,
    /// Largest translation of the perturbation, per axis, in metres (0.05 m).
    pub perturb_metres: f64,
    /// The measurement noise the likelihood assumes.
    pub noise: Noise,
    /// Seed of every random draw.
    pub seed: u64,
}

impl Default for FilterOptions {
    fn default() -> Self {
        Self {
            particles: 2000,
            alpha: 0.01,
            beta: 0.01,
            perturb_degrees: 5.0,
            perturb_metres: 0.05,
            noise: Noise {
                sigma_image: 0.05,
                sigma_depth: 0.2,
            },
            seed: 1,
        }
    }
}

crate::options::setters!(FilterOptions {
    particles: usize,
    alpha: f64,
    beta: f64,
    perturb_degrees: f64,
    perturb_metres: f64,
    noise: Noise,
    seed: u64,
} optional {
});

impl FilterOptions {
    fn check(&self) -> Result<(), CamerasError> {
        let bad = |m: String| Err(CamerasError::InvalidParameter(m));
        self.noise.check()?;
        if self.particles < 10 || self.particles > 1 << 22 {
            return bad(format!(
                "particles = {}: must be between 10 and {}",
                self.particles,
                1 << 22
            ));
        }
        for (name, v) in [("alpha", self.alpha), ("beta", self.beta)] {
            if !(0.0..=0.5).contains(&v) {
                return bad(format!("{name} = {v}: must be in [0, 0.5]"));
            }
        }
        for (name, v) in [
            ("perturbation degrees", self.perturb_degrees),
            ("perturbation metres", self.perturb_metres),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(format!("{name} = {v}: must be finite and non-negative"));
            }
        }
        Ok(())
    }
}

/// Where the likelihood stage runs.
pub enum LikelihoodEngine {
    /// The CPU twin ([`pose_likelihood::log_likelihoods`]).
    Cpu,
    /// The GPU (`shaders/pose_likelihood.wgsl`; the `gpu` feature).
    #[cfg(feature = "gpu")]
    Gpu(super::gpu::GpuLikelihood),
}

impl LikelihoodEngine {
    /// `"cpu"` or `"gpu"`.
    pub fn kind(&self) -> &'static str {
        match self {
            LikelihoodEngine::Cpu => "cpu",
            #[cfg(feature = "gpu")]
            LikelihoodEngine::Gpu(_) => "gpu",
        }
    }

    fn run(
        &mut self,
        particles: &[Particle],
        inputs: &[PairInput],
        params: &LikelihoodParams,
    ) -> Result<Vec<f32>, CamerasError> {
        match self {
            LikelihoodEngine::Cpu => {
                Ok(pose_likelihood::log_likelihoods(particles, inputs, params))
            }
            #[cfg(feature = "gpu")]
            LikelihoodEngine::Gpu(g) => Ok(g.log_likelihoods(particles, inputs, params)?),
        }
    }
}

/// One pair's particle set.
#[derive(Clone, Debug)]
struct PairSet {
    i: usize,
    j: usize,
    poses: Vec<Isometry3<f64>>,
    /// Normalised weights (sum 1) once started.
    weights: Vec<f64>,
    started: bool,
    rng: ChaCha8Rng,
    estimate: Option<RelativePose>,
    /// Steps at which this pair was weighted.
    updates: usize,
}

/// The particle filter over every camera pair.
pub struct ParticleFilter {
    opts: FilterOptions,
    n_cameras: usize,
    sets: Vec<PairSet>,
    engine: LikelihoodEngine,
    steps: usize,
    /// Whether a GPU failure the CPU can recover from (out of memory, device lost, too large)
    /// moves the likelihood to the CPU (`auto`'s rule) instead of failing the step.
    fall_back: bool,
    fallback: Option<String>,
}

/// A pair's set as resampling reads it: started, poses, weights.
type Snapshot = (bool, Vec<Isometry3<f64>>, Vec<f64>);

/// The pairs `(i, j)`, `i < j`, camera 0 first.
pub fn pairs(n: usize) -> Vec<(usize, usize)> {
    (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .collect()
}

impl ParticleFilter {
    /// A filter for `n_cameras` cameras, with the likelihood on `engine`.
    ///
    /// # Errors
    /// [`CamerasError::InvalidParameter`] for options out of range or fewer than 2 cameras.
    pub fn new(
        n_cameras: usize,
        opts: FilterOptions,
        engine: LikelihoodEngine,
    ) -> Result<Self, CamerasError> {
        opts.check()?;
        if n_cameras < 2 {
            return Err(CamerasError::InvalidParameter(format!(
                "{n_cameras} camera(s): relative poses need at least 2"
            )));
        }
        let sets = pairs(n_cameras)
            .into_iter()
            .enumerate()
            .map(|(k, (i, j))| {
                let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
                rng.set_stream(k as u64 + 1);
                PairSet {
                    i,
                    j,
                    poses: Vec::new(),
                    weights: Vec::new(),
                    started: false,
                    rng,
                    estimate: None,
                    updates: 0,
                }
            })
            .collect();
        Ok(Self {
            opts,
            n_cameras,
            sets,
            engine,
            steps: 0,
            fall_back: false,
            fallback: None,
        })
    }

    /// Under `auto`: a GPU that runs out of memory, is lost or cannot hold the particles
    /// mid-run is replaced by the CPU twin for the rest of the run (the likelihood of that step
    /// is recomputed on the CPU, so the run goes on as if it had started there), and
    /// [`Self::fallback`] says why.
    pub fn with_cpu_fallback(mut self) -> Self {
        self.fall_back = true;
        self
    }

    /// Why the likelihood moved from the GPU to the CPU, if it did.
    pub fn fallback(&self) -> Option<&str> {
        self.fallback.as_deref()
    }

    /// The engine the likelihood runs on.
    pub fn engine(&self) -> &LikelihoodEngine {
        &self.engine
    }

    /// Steps processed.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Processes one step: `row[c]` is camera `c`'s measurement, if it saw the object.
    ///
    /// # Errors
    /// [`CamerasError::InvalidParameter`] when `row` has the wrong length or the GPU fails.
    pub fn step(&mut self, row: &[Option<Measurement>]) -> Result<(), CamerasError> {
        if row.len() != self.n_cameras {
            return Err(CamerasError::InvalidParameter(format!(
                "a step with {} cameras for a filter of {}",
                row.len(),
                self.n_cameras
            )));
        }
        self.steps += 1;
        let n = self.opts.particles;
        let noise = self.opts.noise;
        // Pairs that see the object together now: new ones start from the measurements, the
        // others are weighted.
        let mut weigh = Vec::new();
        for (k, s) in self.sets.iter_mut().enumerate() {
            let (Some(zi), Some(zj)) = (row[s.i], row[s.j]) else {
                continue;
            };
            if s.started {
                weigh.push(k);
            } else {
                let rng = &mut s.rng;
                s.poses = (0..n)
                    .map(|_| sample_from_measurements(&zi, &zj, &noise, rng))
                    .collect();
                s.weights = vec![1.0 / n as f64; n];
                s.started = true;
                s.estimate = Some(weighted_mean(&s.poses, &s.weights));
            }
        }
        if weigh.is_empty() {
            return Ok(());
        }
        // One call for every pair to weigh (one GPU dispatch).
        let mut particles = Vec::with_capacity(weigh.len() * n);
        let mut inputs = Vec::with_capacity(weigh.len());
        for &k in &weigh {
            let s = &self.sets[k];
            let (zi, zj) = (row[s.i].expect("seen"), row[s.j].expect("seen"));
            inputs.push(pair_input(&zi, &zj, &noise));
            particles.extend(s.poses.iter().map(to_particle));
        }
        let params = LikelihoodParams {
            n_particles: particles.len() as u32,
            per_pair: n as u32,
            inv_sigma_image: (1.0 / noise.sigma_image) as f32,
            inv_sigma_depth: (1.0 / noise.sigma_depth) as f32,
        };
        let ll = match self.engine.run(&particles, &inputs, &params) {
            Err(CamerasError::Gpu(e))
                if self.fall_back
                    && matches!(
                        e,
                        crate::gpu::GpuError::OutOfMemory { .. }
                            | crate::gpu::GpuError::DeviceLost(_)
                            | crate::gpu::GpuError::TooLarge { .. }
                    ) =>
            {
                log::warn!("the GPU likelihood failed ({e}); going on on the CPU");
                self.fallback = Some(format!("the GPU failed: {e}"));
                self.engine = LikelihoodEngine::Cpu;
                self.engine.run(&particles, &inputs, &params)?
            }
            r => r?,
        };
        // Weights and estimates, pair by pair in parallel (each touches its own set only).
        let mut slot_of = vec![None; self.sets.len()];
        for (slot, &k) in weigh.iter().enumerate() {
            slot_of[k] = Some(slot);
        }
        self.sets
            .par_iter_mut()
            .enumerate()
            .filter_map(|(k, s)| slot_of[k].map(|slot| (slot, s)))
            .for_each(|(slot, s)| {
                let l = &ll[slot * n..(slot + 1) * n];
                let phi = temper(&s.weights, l, TEMPER_ESS * n as f64);
                s.weights = reweigh(&s.weights, l, phi);
                s.updates += 1;
                s.estimate = Some(weighted_mean(&s.poses, &s.weights));
            });
        // Resample the pairs whose weights have degenerated (effective sample size below
        // RESAMPLE_ESS of the set): between resamplings the weights carry the evidence of several steps.
        let resample_now: Vec<bool> = self
            .sets
            .iter()
            .enumerate()
            .map(|(k, s)| {
                let ess = 1.0 / s.weights.iter().map(|x| x * x).sum::<f64>();
                slot_of[k].is_some() && ess < RESAMPLE_ESS * n as f64
            })
            .collect();
        if !resample_now.iter().any(|&r| r) {
            return Ok(());
        }
        // Resampling reads every set as weighted now (the constraint draws from the others)
        // and writes its own: a snapshot first, so the order of pairs does not matter.
        let snapshot: Vec<Snapshot> = self
            .sets
            .iter()
            .map(|s| (s.started, s.poses.clone(), s.weights.clone()))
            .collect();
        let opts = self.opts;
        let n_cameras = self.n_cameras;
        self.sets
            .par_iter_mut()
            .enumerate()
            .filter(|(k, _)| resample_now[*k])
            .for_each(|(_, s)| {
                let (zi, zj) = (row[s.i].expect("seen"), row[s.j].expect("seen"));
                resample(s, &zi, &zj, &opts, n_cameras, &snapshot);
            });
        Ok(())
    }

    /// Runs every step of `obs`.
    ///
    /// # Errors
    /// Those of [`Self::step`].
    pub fn run(&mut self, obs: &Observations) -> Result<(), CamerasError> {
        for row in &obs.at {
            self.step(row)?;
        }
        Ok(())
    }

    /// The current estimate of `ⁱT_j` (any `i ≠ j`; `(j, i)` is the inverse of `(i, j)`'s set),
    /// `None` before the pair has seen the object together.
    pub fn estimate(&self, i: usize, j: usize) -> Option<RelativePose> {
        let (a, b) = (i.min(j), i.max(j));
        let s = self.sets.iter().find(|s| s.i == a && s.j == b)?;
        let e = s.estimate?;
        if i < j {
            Some(e)
        } else {
            Some(e.inverse())
        }
    }

    /// The particle set of pair `(min(i, j), max(i, j))`: poses `ⁱT_j` for `i < j` and their
    /// normalised weights; `None` before the pair has started.
    pub fn particles(&self, i: usize, j: usize) -> Option<(&[Isometry3<f64>], &[f64])> {
        let (a, b) = (i.min(j), i.max(j));
        let s = self.sets.iter().find(|s| s.i == a && s.j == b)?;
        s.started
            .then_some((s.poses.as_slice(), s.weights.as_slice()))
    }

    /// The estimate of every pair `(i, j)`, `i < j`, camera 0 first (`None` where a pair never
    /// saw the object together).
    pub fn estimates(&self) -> Vec<(usize, usize, Option<RelativePose>)> {
        self.sets.iter().map(|s| (s.i, s.j, s.estimate)).collect()
    }

    /// The poses `⁰T_j` of every camera, `j = 0..n` (`⁰T_0` the identity): from the pair
    /// `(0, j)` where it has started, else through the first camera `k` with `(0, k)` and
    /// `(k, j)` both started; `None` for a camera reached by neither.
    pub fn poses_from_zero(&self) -> Vec<Option<Isometry3<f64>>> {
        (0..self.n_cameras)
            .map(|j| {
                if j == 0 {
                    return Some(Isometry3::identity());
                }
                if let Some(e) = self.estimate(0, j) {
                    return Some(e.transform);
                }
                (1..self.n_cameras).filter(|&k| k != j).find_map(|k| {
                    Some(self.estimate(0, k)?.transform * self.estimate(k, j)?.transform)
                })
            })
            .collect()
    }
}

/// The weights `w ∝ w · exp(φ l)`, normalised.
fn reweigh(weights: &[f64], l: &[f32], phi: f64) -> Vec<f64> {
    let logw: Vec<f64> = weights
        .iter()
        .zip(l)
        .map(|(w, &l)| w.ln() + phi * f64::from(l))
        .collect();
    let top = logw.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let mut out: Vec<f64> = logw.iter().map(|lw| (lw - top).exp()).collect();
    let sum: f64 = out.iter().sum();
    for w in &mut out {
        *w /= sum;
    }
    out
}

fn ess_of(w: &[f64]) -> f64 {
    1.0 / w.iter().map(|x| x * x).sum::<f64>()
}

/// The tempering exponent of one step (see the module docs): 1 when the step's likelihood
/// leaves at least `target` effective particles, else the largest `φ` (bisection, 12 halvings)
/// for which `w · exp(φ l)` does.
fn temper(weights: &[f64], l: &[f32], target: f64) -> f64 {
    if ess_of(&reweigh(weights, l, 1.0)) >= target {
        return 1.0;
    }
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..12 {
        let mid = 0.5 * (lo + hi);
        if ess_of(&reweigh(weights, l, mid)) >= target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo.max(1.0 / 4096.0)
}

/// The stage input of one pair: camera i's sigma points (with log-weights) and camera j's
/// measurement, in f32.
pub fn pair_input(zi: &Measurement, zj: &Measurement, noise: &Noise) -> PairInput {
    let sig = sigma_points(zi, noise);
    let mut input = PairInput {
        zj: [zj.x as f32, zj.y as f32, zj.depth as f32, 0.0],
        zi: [zi.x as f32, zi.y as f32, zi.depth as f32, 0.0],
        ..Default::default()
    };
    for k in 0..7 {
        input.sigma[k] = [
            sig[k].x as f32,
            sig[k].y as f32,
            sig[k].z as f32,
            SIGMA_WEIGHTS[k] as f32,
        ];
    }
    input
}

/// A pose as the stage's f32 particle.
pub fn to_particle(t: &Isometry3<f64>) -> Particle {
    let q = t.rotation.coords;
    let v = t.translation.vector;
    Particle {
        q: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
        t: [v.x as f32, v.y as f32, v.z as f32, 0.0],
    }
}

/// A measurement drawn from the sensor model around `z` (range kept above 5 cm).
fn noisy(z: &Measurement, noise: &Noise, rng: &mut impl Rng) -> Measurement {
    Measurement {
        x: z.x + noise.sigma_image * gaussian(rng),
        y: z.y + noise.sigma_image * gaussian(rng),
        depth: (z.depth + noise.sigma_depth * gaussian(rng)).max(0.05),
    }
}

/// A unit vector uniform on the sphere.
fn unit_vector(rng: &mut impl Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(gaussian(rng), gaussian(rng), gaussian(rng));
        let n = v.norm();
        if n > 1e-9 {
            return v / n;
        }
    }
}

/// One particle from the measurements of a pair (see the module docs): `ⁱp`, `ʲp` from the
/// sensor model, the line of sight `u` and the roll uniform, `t = ⁱp − R ʲp`.
pub fn sample_from_measurements(
    zi: &Measurement,
    zj: &Measurement,
    noise: &Noise,
    rng: &mut impl Rng,
) -> Isometry3<f64> {
    let pi = back_project(&noisy(zi, noise, rng));
    let pj = back_project(&noisy(zj, noise, rng));
    let u = unit_vector(rng);
    let roll = rng.random_range(0.0..std::f64::consts::TAU);
    let align = UnitQuaternion::rotation_between(&pj, &u).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    let spin = UnitQuaternion::from_scaled_axis(u * roll);
    let r = spin * align;
    Isometry3::from_parts(Translation3::from(pi - r * pj), r)
}

/// `T` moved by a rotation and a translation with each component uniform in `±deg` degrees and
/// `±m` metres (left increment).
fn perturb_uniform(t: &Isometry3<f64>, deg: f64, m: f64, rng: &mut impl Rng) -> Isometry3<f64> {
    let a = deg.to_radians();
    let mut xi = Vector6::zeros();
    for k in 0..3 {
        if a > 0.0 {
            xi[k] = rng.random_range(-a..=a);
        }
        if m > 0.0 {
            xi[k + 3] = rng.random_range(-m..=m);
        }
    }
    jitter(t, &xi)
}

/// `T` with the increment `ξ = (ω, v)` applied on the left, rotating about `T`'s own position
/// (so a rotation jitter does not swing the camera about the origin).
fn jitter(t: &Isometry3<f64>, xi: &Vector6<f64>) -> Isometry3<f64> {
    let r = UnitQuaternion::from_scaled_axis(Vector3::new(xi[0], xi[1], xi[2]));
    Isometry3::from_parts(
        Translation3::from(t.translation.vector + Vector3::new(xi[3], xi[4], xi[5])),
        r * t.rotation,
    )
}

/// The weighted mean pose and the weighted covariance of the offsets from it.
fn weighted_mean(poses: &[Isometry3<f64>], w: &[f64]) -> RelativePose {
    let mut m = Matrix4::zeros();
    let mut t = Vector3::zeros();
    let reference = poses[0].rotation.coords;
    for (p, &wk) in poses.iter().zip(w) {
        let mut q = p.rotation.coords;
        if q.dot(&reference) < 0.0 {
            q = -q;
        }
        m += q * q.transpose() * wk;
        t += p.translation.vector * wk;
    }
    let eig = m.symmetric_eigen();
    let (imax, _) =
        eig.eigenvalues
            .iter()
            .enumerate()
            .fold(
                (0, f64::NEG_INFINITY),
                |b, (k, &v)| if v > b.1 { (k, v) } else { b },
            );
    let q = eig.eigenvectors.column(imax);
    let rot = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
    let mean = Isometry3::from_parts(Translation3::from(t), rot);
    let mut cov = Matrix6::zeros();
    for (p, &wk) in poses.iter().zip(w) {
        let d = offset(p, &mean);
        cov += d * d.transpose() * wk;
    }
    RelativePose {
        transform: mean,
        covariance: cov,
    }
}

/// The offset of `p` from `mean` as `(rotation vector of R_p R_meanᵀ, t_p − t_mean)`, the
/// coordinates [`jitter`] moves particles in.
fn offset(p: &Isometry3<f64>, mean: &Isometry3<f64>) -> Vector6<f64> {
    let w = (p.rotation * mean.rotation.inverse()).scaled_axis();
    let v = p.translation.vector - mean.translation.vector;
    Vector6::new(w.x, w.y, w.z, v.x, v.y, v.z)
}

/// The pose `ⁱT_j` of particle `a` in the snapshot, from the stored set `(min, max)`.
fn draw_relative(
    snapshot: &[Snapshot],
    n_cameras: usize,
    i: usize,
    j: usize,
    rng: &mut impl Rng,
) -> Option<Isometry3<f64>> {
    let (a, b) = (i.min(j), i.max(j));
    let k = pair_index(n_cameras, a, b);
    let (started, poses, weights) = &snapshot[k];
    if !started {
        return None;
    }
    let u: f64 = rng.random();
    let mut acc = 0.0;
    let mut pick = poses.len() - 1;
    for (n, w) in weights.iter().enumerate() {
        acc += w;
        if u < acc {
            pick = n;
            break;
        }
    }
    let t = poses[pick];
    Some(if i < j { t } else { t.inverse() })
}

/// The index of pair `(i, j)`, `i < j`, in [`pairs`]`(n)`.
fn pair_index(n: usize, i: usize, j: usize) -> usize {
    i * n - i * (i + 1) / 2 + (j - i - 1)
}

/// Resamples one pair's set (see the module docs).
fn resample(
    s: &mut PairSet,
    zi: &Measurement,
    zj: &Measurement,
    opts: &FilterOptions,
    n_cameras: usize,
    snapshot: &[Snapshot],
) {
    let n = s.poses.len();
    let n_alpha = (opts.alpha * n as f64).round() as usize;
    let thirds: Vec<usize> = (0..n_cameras)
        .filter(|&k| {
            k != s.i
                && k != s.j
                && snapshot[pair_index(n_cameras, s.i.min(k), s.i.max(k))].0
                && snapshot[pair_index(n_cameras, s.j.min(k), s.j.max(k))].0
        })
        .collect();
    let n_beta = if thirds.is_empty() {
        0
    } else {
        (opts.beta * n as f64).round() as usize
    };
    let n_keep = n - n_alpha - n_beta;
    // The kernel's spread: half that of the best 5% of the particles, clamped.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| s.weights[b].total_cmp(&s.weights[a]));
    let ess = 1.0 / s.weights.iter().map(|x| x * x).sum::<f64>();
    let elite = &order[..(ess.round() as usize).clamp(ELITE_MIN, n)];
    let elite_poses: Vec<Isometry3<f64>> = elite.iter().map(|&k| s.poses[k]).collect();
    let uniform = vec![1.0 / elite.len() as f64; elite.len()];
    let spread = weighted_mean(&elite_poses, &uniform).covariance;
    let h = KERNEL_BANDWIDTH;
    let rot_sd = (h * ((spread[(0, 0)] + spread[(1, 1)] + spread[(2, 2)]) / 3.0).sqrt()).clamp(
        0.01f64.to_radians(),
        opts.perturb_degrees.to_radians().max(0.01f64.to_radians()),
    );
    let tr_sd = (h * ((spread[(3, 3)] + spread[(4, 4)] + spread[(5, 5)]) / 3.0).sqrt())
        .clamp(1e-4, opts.perturb_metres.max(1e-4));
    let shrink = (1.0 - h * h).sqrt();
    let mean = s.estimate.map_or(s.poses[0], |e| e.transform);
    // Systematic resampling.
    let rng = &mut s.rng;
    let mut out = Vec::with_capacity(n);
    let u0: f64 = rng.random::<f64>() / n_keep.max(1) as f64;
    let mut acc = s.weights[0];
    let mut idx = 0;
    for m in 0..n_keep {
        let u = u0 + m as f64 / n_keep as f64;
        while u > acc && idx + 1 < n {
            idx += 1;
            acc += s.weights[idx];
        }
        let xi = Vector6::new(
            rot_sd * gaussian(rng),
            rot_sd * gaussian(rng),
            rot_sd * gaussian(rng),
            tr_sd * gaussian(rng),
            tr_sd * gaussian(rng),
            tr_sd * gaussian(rng),
        );
        let towards = offset(&s.poses[idx], &mean) * shrink;
        out.push(jitter(&jitter(&mean, &towards), &xi));
    }
    for _ in 0..n_alpha {
        let t = sample_from_measurements(zi, zj, &opts.noise, rng);
        out.push(perturb_uniform(
            &t,
            opts.perturb_degrees,
            opts.perturb_metres,
            rng,
        ));
    }
    for _ in 0..n_beta {
        let k = thirds[rng.random_range(0..thirds.len())];
        let ik = draw_relative(snapshot, n_cameras, s.i, k, rng).expect("started");
        let kj = draw_relative(snapshot, n_cameras, k, s.j, rng).expect("started");
        out.push(perturb_uniform(
            &(ik * kj),
            opts.perturb_degrees,
            opts.perturb_metres,
            rng,
        ));
    }
    s.poses = out;
    s.weights = vec![1.0 / n as f64; n];
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_indices_follow_the_pair_order() {
        for n in 2..6 {
            for (k, (i, j)) in pairs(n).into_iter().enumerate() {
                assert_eq!(pair_index(n, i, j), k);
            }
        }
    }

    #[test]
    fn a_particle_drawn_from_measurements_explains_them_and_its_rotations_are_uniform() {
        let noise = Noise {
            sigma_image: 1e-9,
            sigma_depth: 1e-9,
        };
        let zi = Measurement {
            x: 0.1,
            y: -0.2,
            depth: 3.0,
        };
        let zj = Measurement {
            x: -0.3,
            y: 0.05,
            depth: 2.0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut mean_axis_z = 0.0;
        let n = 4000;
        for _ in 0..n {
            let t = sample_from_measurements(&zi, &zj, &noise, &mut rng);
            let pi = t * nalgebra::Point3::from(back_project(&zj));
            assert!((pi.coords - back_project(&zi)).norm() < 1e-6);
            // For uniform rotations the image of a fixed axis is uniform on the sphere: its
            // z component averages 0 with variance 1/3.
            mean_axis_z += (t.rotation * Vector3::z()).z;
        }
        mean_axis_z /= n as f64;
        assert!(
            mean_axis_z.abs() < 4.0 * (1.0f64 / 3.0 / n as f64).sqrt(),
            "{mean_axis_z}"
        );
    }
}
