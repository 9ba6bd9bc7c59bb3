//! A consensus estimator for putative correspondences that does not rely on luck: second-order
//! spatial compatibility (SC², after Chen, Sun, Wang, Wu, Tian and Huang, "SC²-PCR: A Second
//! Order Spatial Compatibility for Efficient and Robust Point Cloud Registration", CVPR 2022),
//! written from the paper's description.
//!
//! A rigid motion keeps distances, so two correct correspondences `(p_i, q_i)`, `(p_j, q_j)`
//! satisfy `|‖p_i − p_j‖ − ‖q_i − q_j‖| < τ`: they are **compatible** (`C_ij = 1`). A wrong
//! correspondence is compatible with a right one only by chance, and with many right ones
//! almost never. The **second-order** compatibility `S_ij = C_ij · #{k : C_ik = C_jk = 1}`
//! counts the correspondences compatible with both; it is large only inside the consensus set,
//! which is what makes the method robust at high outlier ratios (95% and more).
//!
//! ```text
//! C (bit rows) ─ leading eigenvector of C (spectral score) ─ seeds: best scores, spread in space
//! seed s ─ its 30 compatible correspondences of largest S_sj ─ local S, its leading eigenvector
//!        ─ weighted Kabsch ─ refit to the inliers of all correspondences ─ hypothesis
//! hypotheses ─ ranked by inliers (ties: seed order) ─ distinct ones kept
//! ```
//!
//! What this builds of the paper: the hard first-order matrix, spectral seeds with spatial
//! non-maximum suppression, the two-stage consensus set from second-order counts, weighted
//! Kabsch with the local spectral weights, and inlier counting to rank the hypotheses. It
//! leaves out the paper's soft (Gaussian) compatibility in the eigenvector and its final
//! re-weighted refinement; the field verification that follows in [`super::register_global`]
//! ranks the hypotheses more reliably than either.
//!
//! **Cost.** `C` is `N²` distance tests stored as bits (N = 3000: 1.1 MB); the counts are
//! popcounts of row intersections (`N/64` words each), so a seed costs `deg · N/64` words.
//! **Determinism.** Every sum runs in a fixed order and every ranking breaks ties by index, so
//! the result does not depend on the number of threads.

use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;

use super::ransac::Hypothesis;
use crate::error::Error;
use crate::kabsch::kabsch;

/// Options of [`sc2`].
///
/// `#[non_exhaustive]`: outside d2reg start from `Sc2Options::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub struct Sc2Options {
    /// Compatibility threshold and inlier distance `τ` (world units).
    pub inlier_distance: f64,
    /// The most seeds (each gives one hypothesis).
    pub seeds: usize,
    /// Two seeds' source points are at least this far apart (non-maximum suppression, so that
    /// the seeds do not all come from one patch).
    pub seed_spacing: f64,
    /// Size of each seed's consensus set (the paper's first stage, 30).
    pub consensus: usize,
    /// Hypotheses returned (distinct ones, best first).
    pub keep: usize,
}

impl Default for Sc2Options {
    fn default() -> Self {
        Self {
            inlier_distance: 0.1,
            seeds: 100,
            seed_spacing: 0.0,
            consensus: 30,
            keep: 8,
        }
    }
}

crate::options::setters!(Sc2Options {
    inlier_distance: f64,
    seeds: usize,
    seed_spacing: f64,
    consensus: usize,
    keep: usize,
} optional {
});

/// The compatibility matrix as bit rows: bit `j` of row `i` is `C_ij`.
struct BitMatrix {
    n: usize,
    words: usize,
    bits: Vec<u64>,
}

impl BitMatrix {
    fn row(&self, i: usize) -> &[u64] {
        &self.bits[i * self.words..(i + 1) * self.words]
    }
    fn get(&self, i: usize, j: usize) -> bool {
        self.row(i)[j / 64] >> (j % 64) & 1 == 1
    }
    /// Indices of the set bits of row `i`, ascending.
    fn ones(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        self.row(i).iter().enumerate().flat_map(|(w, &word)| {
            let mut x = word;
            std::iter::from_fn(move || {
                (x != 0).then(|| {
                    let b = x.trailing_zeros() as usize;
                    x &= x - 1;
                    w * 64 + b
                })
            })
        })
    }
    /// `#{k : C_ik = C_jk = 1}`.
    fn common(&self, i: usize, j: usize) -> u32 {
        self.row(i)
            .iter()
            .zip(self.row(j))
            .map(|(a, b)| (a & b).count_ones())
            .sum()
    }
}

/// First-order compatibility of all pairs. Distances in f32 relative to the clouds' first
/// points: the test compares lengths at the scale of `τ`, far above f32's resolution there.
/// Coordinates as separate arrays so that a row's distance loop runs eight lanes wide.
fn compatibility(p: &[Point3<f64>], q: &[Point3<f64>], tau: f64) -> BitMatrix {
    let n = p.len();
    let words = n.div_ceil(64);
    let soa = |v: &[Point3<f64>]| -> [Vec<f32>; 3] {
        let o = v[0];
        std::array::from_fn(|k| v.iter().map(|x| (x[k] - o[k]) as f32).collect())
    };
    let ([px, py, pz], [qx, qy, qz]) = (soa(p), soa(q));
    let tau = tau as f32;
    let mut bits = vec![0u64; n * words];
    bits.par_chunks_mut(words).enumerate().for_each_init(
        || vec![0u8; n],
        |near, (i, row)| {
            let (ax, ay, az, bx, by, bz) = (px[i], py[i], pz[i], qx[i], qy[i], qz[i]);
            for j in 0..n {
                let lp =
                    ((ax - px[j]).powi(2) + (ay - py[j]).powi(2) + (az - pz[j]).powi(2)).sqrt();
                let lq =
                    ((bx - qx[j]).powi(2) + (by - qy[j]).powi(2) + (bz - qz[j]).powi(2)).sqrt();
                near[j] = ((lp - lq).abs() < tau) as u8;
            }
            near[i] = 0;
            for (word, chunk) in row.iter_mut().zip(near.chunks(64)) {
                *word = chunk
                    .iter()
                    .enumerate()
                    .fold(0u64, |w, (b, &x)| w | (x as u64) << b);
            }
        },
    );
    BitMatrix { n, words, bits }
}

/// The leading eigenvector of the 0/1 matrix `C` by power iteration (spectral matching,
/// Leordeanu and Hebert 2005): a correspondence scores high when it is compatible with many
/// that score high. The rows as index lists (a gather per entry, not a bit walk); a fixed
/// iteration count and ordered sums keep it deterministic. Ten iterations order the seeds as
/// well as thirty: only the ranking is used, and the consensus cluster dominates it early.
fn spectral_scores(c: &BitMatrix) -> Vec<f64> {
    let rows: Vec<Vec<u32>> = (0..c.n)
        .into_par_iter()
        .map(|i| c.ones(i).map(|j| j as u32).collect())
        .collect();
    let mut v = vec![1.0f32; c.n];
    for _ in 0..10 {
        let next: Vec<f32> = rows
            .par_iter()
            .map(|r| r.iter().map(|&j| v[j as usize]).sum::<f32>())
            .collect();
        let norm = next
            .iter()
            .map(|&x| x as f64 * x as f64)
            .sum::<f64>()
            .sqrt();
        if !(norm > 0.0) {
            break;
        }
        v = next.into_iter().map(|x| (x as f64 / norm) as f32).collect();
    }
    v.into_iter().map(f64::from).collect()
}

/// Leading eigenvector of a small symmetric non-negative matrix (row-major, `m × m`).
fn leading_eigenvector(a: &[f64], m: usize) -> Vec<f64> {
    let mut v = vec![1.0f64 / (m as f64).sqrt(); m];
    for _ in 0..30 {
        let mut next = vec![0.0f64; m];
        for (r, x) in next.iter_mut().enumerate() {
            *x = (0..m).map(|k| a[r * m + k] * v[k]).sum();
        }
        let norm = next.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(norm > 0.0) {
            return vec![1.0; m];
        }
        v = next.into_iter().map(|x| x / norm).collect();
    }
    v
}

/// Kabsch on the correspondences `idx` (weighted), then one refit to every
/// correspondence within `tau`; `None` if the set is degenerate.
fn fit_and_refit(
    p: &[Point3<f64>],
    q: &[Point3<f64>],
    idx: &[usize],
    weights: &[f64],
    tau: f64,
) -> Option<(Isometry3<f64>, usize)> {
    let sp: Vec<Point3<f64>> = idx.iter().map(|&k| p[k]).collect();
    let sq: Vec<Point3<f64>> = idx.iter().map(|&k| q[k]).collect();
    let mut t = kabsch(&sp, &sq, Some(weights)).ok()?;
    let tau2 = tau * tau;
    let inliers_of = |t: &Isometry3<f64>| -> Vec<usize> {
        (0..p.len())
            .filter(|&k| (t * p[k] - q[k]).norm_squared() <= tau2)
            .collect()
    };
    let mut inl = inliers_of(&t);
    for _ in 0..1 {
        if inl.len() < 3 {
            break;
        }
        let sp: Vec<Point3<f64>> = inl.iter().map(|&k| p[k]).collect();
        let sq: Vec<Point3<f64>> = inl.iter().map(|&k| q[k]).collect();
        let Ok(t2) = kabsch(&sp, &sq, None) else {
            break;
        };
        let inl2 = inliers_of(&t2);
        if inl2.len() < inl.len() {
            break;
        }
        t = t2;
        inl = inl2;
    }
    Some((t, inl.len()))
}

/// Runs SC² on correspondences `corr` between `source` and `target` points (world
/// coordinates) and returns up to `opts.keep` distinct hypotheses (more than 5° or 5 inlier
/// distances apart), best first; [`Hypothesis::iteration`] is the seed's rank. Empty when
/// there are fewer than 3 correspondences or no seed has a consensus.
///
/// # Errors
/// [`Error::InvalidInput`] for a correspondence index beyond its cloud or a non-positive
/// inlier distance.
pub fn sc2(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    corr: &[(u32, u32)],
    opts: &Sc2Options,
) -> Result<Vec<Hypothesis>, Error> {
    super::ransac::check_correspondences(source, target, corr)?;
    let tau = opts.inlier_distance;
    if !(tau > 0.0 && tau.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "SC² inlier distance must be positive and finite, got {tau}"
        )));
    }
    if corr.len() < 3 {
        return Ok(Vec::new());
    }
    let p: Vec<Point3<f64>> = corr.iter().map(|&(i, _)| source[i as usize]).collect();
    let q: Vec<Point3<f64>> = corr.iter().map(|&(_, j)| target[j as usize]).collect();
    let c = compatibility(&p, &q, tau);
    let score = spectral_scores(&c);

    // Seeds: best spectral scores first (ties by index), at least `seed_spacing` apart.
    let mut order: Vec<usize> = (0..c.n).collect();
    order.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));
    let spacing2 = opts.seed_spacing * opts.seed_spacing;
    let mut seeds: Vec<usize> = Vec::new();
    for &i in &order {
        if seeds.len() >= opts.seeds.max(1) {
            break;
        }
        if score[i] <= 0.0 {
            break;
        }
        if seeds
            .iter()
            .all(|&s| (p[s] - p[i]).norm_squared() >= spacing2)
        {
            seeds.push(i);
        }
    }

    let k1 = opts.consensus.max(3);
    let found: Vec<Hypothesis> = seeds
        .par_iter()
        .enumerate()
        .filter_map(|(rank, &s)| {
            // First stage: the seed's compatible correspondences with the largest S_sj.
            let mut cand: Vec<(u32, usize)> = c.ones(s).map(|j| (c.common(s, j), j)).collect();
            if cand.len() < 2 {
                return None;
            }
            cand.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
            cand.truncate(k1 - 1);
            let mut set: Vec<usize> = std::iter::once(s).chain(cand.iter().map(|x| x.1)).collect();
            set.sort_unstable();
            // Second stage: S restricted to the set, and its leading eigenvector as weights.
            let m = set.len();
            let mut mask = vec![0u64; c.words];
            for &k in &set {
                mask[k / 64] |= 1 << (k % 64);
            }
            let mut local = vec![0.0f64; m * m];
            for a in 0..m {
                for b in a + 1..m {
                    if c.get(set[a], set[b]) {
                        let n: u32 = c
                            .row(set[a])
                            .iter()
                            .zip(c.row(set[b]))
                            .zip(&mask)
                            .map(|((x, y), z)| (x & y & z).count_ones())
                            .sum();
                        local[a * m + b] = n as f64;
                        local[b * m + a] = n as f64;
                    }
                }
            }
            let w = leading_eigenvector(&local, m);
            let (transform, inliers) = fit_and_refit(&p, &q, &set, &w, tau)?;
            (inliers >= 3).then_some(Hypothesis {
                transform,
                inliers,
                iteration: rank,
            })
        })
        .collect();
    Ok(super::ransac::best_distinct(found, opts.keep, tau, |h| h))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::se3;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Source points, target points, the true motion and the count of right correspondences.
    type Problem = (Vec<Point3<f64>>, Vec<Point3<f64>>, Isometry3<f64>, usize);

    /// `n` correspondences of which a share `outliers` are wrong: source points in a 2 m
    /// box, inliers mapped by `t` with ±1 cm noise, outliers mapped to random target points.
    fn problem(n: usize, outliers: f64, seed: u64) -> Problem {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let t = Isometry3::from_parts(
            Translation3::new(0.7, -1.2, 0.4),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.9, -2.1, 0.6)),
        );
        let wrong = (n as f64 * outliers).round() as usize;
        let mut p = Vec::new();
        let mut q = Vec::new();
        for k in 0..n {
            let x = Point3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            p.push(x);
            if k < wrong {
                q.push(
                    t * Point3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    ),
                );
            } else {
                let e = Vector3::new(
                    rng.random_range(-0.01..0.01),
                    rng.random_range(-0.01..0.01),
                    rng.random_range(-0.01..0.01),
                );
                q.push(t * x + e);
            }
        }
        (p, q, t, n - wrong)
    }

    #[test]
    fn recovers_the_motion_at_outlier_ratios_up_to_95_percent() {
        for (outliers, seed) in [(0.5, 1), (0.8, 2), (0.9, 3), (0.95, 4), (0.95, 5)] {
            let (p, q, t, right) = problem(1000, outliers, seed);
            let corr: Vec<(u32, u32)> = (0..p.len() as u32).map(|k| (k, k)).collect();
            let hyps = sc2(
                &p,
                &q,
                &corr,
                &Sc2Options {
                    inlier_distance: 0.05,
                    seed_spacing: 0.1,
                    ..Default::default()
                },
            )
            .unwrap();
            let best = &hyps[0];
            let (dr, dt) = se3::distance(&best.transform, &t);
            assert!(
                dr.to_degrees() < 1.0 && dt < 0.02,
                "{outliers}: {:.3}°, {dt:.4} off",
                dr.to_degrees()
            );
            // Every right correspondence is an inlier, and few wrong ones are.
            assert!(
                best.inliers >= right && best.inliers <= right + right / 5 + 5,
                "{outliers}: {} inliers, {right} right",
                best.inliers
            );
        }
    }

    #[test]
    fn compatibility_is_the_distance_test_and_has_no_diagonal() {
        let (p, q, _, _) = problem(150, 0.5, 7);
        let c = compatibility(&p, &q, 0.05);
        for i in 0..p.len() {
            assert!(!c.get(i, i));
            for j in 0..p.len() {
                if i != j {
                    let d = ((p[i] - p[j]).norm() - (q[i] - q[j]).norm()).abs();
                    // Away from the threshold, f32 and f64 agree.
                    if (d - 0.05).abs() > 1e-5 {
                        assert_eq!(c.get(i, j), d < 0.05, "{i} {j}: {d}");
                    }
                }
            }
            let counted = c.ones(i).count();
            assert_eq!(counted, (0..p.len()).filter(|&j| c.get(i, j)).count());
        }
        let brute: u32 = (0..p.len()).filter(|&k| c.get(3, k) && c.get(9, k)).count() as u32;
        assert_eq!(c.common(3, 9), brute);
    }

    #[test]
    fn does_not_depend_on_the_thread_count() {
        let (p, q, _, _) = problem(600, 0.9, 11);
        let corr: Vec<(u32, u32)> = (0..p.len() as u32).map(|k| (k, k)).collect();
        let opts = Sc2Options {
            inlier_distance: 0.05,
            ..Default::default()
        };
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| sc2(&p, &q, &corr, &opts).unwrap())
        };
        assert_eq!(run(1), run(2));
    }

    #[test]
    fn too_few_or_bad_correspondences() {
        let p = vec![Point3::origin(); 4];
        assert!(sc2(&p, &p, &[(0, 0), (1, 1)], &Sc2Options::default())
            .unwrap()
            .is_empty());
        assert!(sc2(&p, &p, &[(0, 9)], &Sc2Options::default()).is_err());
        let bad = Sc2Options {
            inlier_distance: 0.0,
            ..Default::default()
        };
        assert!(sc2(&p, &p, &[(0, 0), (1, 1), (2, 2)], &bad).is_err());
    }
}
