//! RANSAC over Kabsch on 3-point samples of putative correspondences.
//!
//! Each iteration draws 3 correspondences, rejects the sample early unless its triangle has
//! (nearly) the same edge lengths in both clouds (a rigid motion preserves them, and the test is
//! far cheaper than fitting and scoring), fits the rigid motion by Kabsch and counts the
//! correspondences it maps within the inlier distance. Iteration `i` draws from the ChaCha8
//! stream `i` of the seed, and the best hypotheses are ranked by (inliers, then iteration), so
//! the result is the same whatever the number of threads.

use nalgebra::{Isometry3, Point3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::Error;
use crate::kabsch::kabsch;
use crate::se3;

/// Options of [`ransac`].
///
/// Left exhaustive, with no `Default`: the inlier distance and the edge bounds are in the data's
/// units, so [`crate::global::register_global`] derives every field from its voxel and a direct
/// caller must give them all.
#[derive(Clone, Debug, PartialEq)]
pub struct RansacOptions {
    /// Samples drawn.
    pub iterations: usize,
    /// A correspondence is an inlier of a hypothesis if it maps within this distance.
    pub inlier_distance: f64,
    /// Edge-length consistency: every edge's shorter/longer ratio across the clouds must reach
    /// this (Open3D's and PCL's usual 0.9).
    pub edge_similarity: f64,
    /// Shortest triangle edge accepted (degenerate, nearly coincident samples give unstable
    /// rotations).
    pub min_edge: f64,
    /// Seed of the sample streams.
    pub seed: u64,
    /// Hypotheses returned (distinct ones, best first).
    pub keep: usize,
}

/// One pose hypothesis.
#[derive(Clone, Debug, PartialEq)]
pub struct Hypothesis {
    /// `T_target_source` (world coordinates).
    pub transform: Isometry3<f64>,
    /// Correspondences it maps within the inlier distance.
    pub inliers: usize,
    /// The iteration that drew it.
    pub iteration: usize,
}

/// Runs RANSAC on correspondences `corr` between `source` and `target` points (world
/// coordinates) and returns up to `keep` distinct hypotheses (more than 5° or 5 inlier distances
/// apart), best first, each refitted by Kabsch to its inliers. Empty if no sample passed.
///
/// # Errors
/// [`Error::InvalidInput`] for a correspondence whose index is beyond its cloud.
pub fn ransac(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    corr: &[(u32, u32)],
    opts: &RansacOptions,
) -> Result<Vec<Hypothesis>, Error> {
    check_correspondences(source, target, corr)?;
    if corr.len() < 3 {
        return Ok(Vec::new());
    }
    let eps2 = opts.inlier_distance * opts.inlier_distance;
    let count = |t: &Isometry3<f64>| {
        corr.iter()
            .filter(|&&(i, j)| (t * source[i as usize] - target[j as usize]).norm_squared() <= eps2)
            .count()
    };
    let found: Vec<Hypothesis> = (0..opts.iterations)
        .into_par_iter()
        .filter_map(|it| {
            let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
            rng.set_stream(it as u64);
            let n = corr.len();
            let a = rng.random_range(0..n);
            let mut b = rng.random_range(0..n - 1);
            b += (b >= a) as usize;
            let mut c = rng.random_range(0..n - 2);
            for m in [a.min(b), a.max(b)] {
                c += (c >= m) as usize;
            }
            let s = [a, b, c].map(|k| source[corr[k].0 as usize]);
            let d = [a, b, c].map(|k| target[corr[k].1 as usize]);
            for (x, y) in [(0, 1), (1, 2), (0, 2)] {
                let (ls, lt) = ((s[x] - s[y]).norm(), (d[x] - d[y]).norm());
                if ls.min(lt) < opts.min_edge || ls.min(lt) < opts.edge_similarity * ls.max(lt) {
                    return None;
                }
            }
            let t = kabsch(&s, &d, None).ok()?;
            let inliers = count(&t);
            (inliers >= 3).then_some(Hypothesis {
                transform: t,
                inliers,
                iteration: it,
            })
        })
        .collect();
    Ok(best_distinct(found, opts.keep, opts.inlier_distance, |h| {
        refit(source, target, corr, h, eps2)
    }))
}

/// Up to `keep` hypotheses of `found`, best first (most inliers, then the earliest sample or
/// seed), each passed through `finish` (a refit) and kept only if it is more than 5° or 5
/// inlier distances from every one kept before it: RANSAC and SC² both end so.
pub(crate) fn best_distinct(
    mut found: Vec<Hypothesis>,
    keep: usize,
    inlier_distance: f64,
    mut finish: impl FnMut(Hypothesis) -> Hypothesis,
) -> Vec<Hypothesis> {
    found.sort_by(|x, y| {
        y.inliers
            .cmp(&x.inliers)
            .then(x.iteration.cmp(&y.iteration))
    });
    let mut out: Vec<Hypothesis> = Vec::new();
    for h in found {
        if out.len() >= keep {
            break;
        }
        let h = finish(h);
        let distinct = out.iter().all(|o| {
            let (dr, dt) = se3::distance(&o.transform, &h.transform);
            dr > 5f64.to_radians() || dt > 5.0 * inlier_distance
        });
        if distinct {
            out.push(h);
        }
    }
    out
}

/// [`Error::InvalidInput`] naming the first correspondence whose index is beyond its cloud.
pub(crate) fn check_correspondences(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    corr: &[(u32, u32)],
) -> Result<(), Error> {
    if let Some((k, &(i, j))) = corr
        .iter()
        .enumerate()
        .find(|(_, &(i, j))| i as usize >= source.len() || j as usize >= target.len())
    {
        return Err(Error::InvalidInput(format!(
            "correspondence {k} is ({i}, {j}), beyond the {} source or {} target points",
            source.len(),
            target.len()
        )));
    }
    Ok(())
}

/// Refits a hypothesis by Kabsch to its inliers (twice: the inlier set can grow).
fn refit(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    corr: &[(u32, u32)],
    mut h: Hypothesis,
    eps2: f64,
) -> Hypothesis {
    for _ in 0..2 {
        let (p, q): (Vec<Point3<f64>>, Vec<Point3<f64>>) = corr
            .iter()
            .filter(|&&(i, j)| {
                (h.transform * source[i as usize] - target[j as usize]).norm_squared() <= eps2
            })
            .map(|&(i, j)| (source[i as usize], target[j as usize]))
            .unzip();
        let Ok(t) = kabsch(&p, &q, None) else { break };
        let inliers = corr
            .iter()
            .filter(|&&(i, j)| (t * source[i as usize] - target[j as usize]).norm_squared() <= eps2)
            .count();
        if inliers < h.inliers {
            break;
        }
        h.transform = t;
        h.inliers = inliers;
    }
    h
}
