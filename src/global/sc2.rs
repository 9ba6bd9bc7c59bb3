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
//!      (and, before them, the first `distinctive_seeds` matches in the caller's order)
//! seed s ─ its 30 compatible correspondences of largest S_sj ─ local S, its leading eigenvector
//!        ─ weighted Kabsch ─ refit to the inliers of all correspondences ─ hypothesis
//! hypotheses ─ ranked by inliers (ties: seed order) ─ distinct ones kept
//! ```
//!
//! What this builds of the paper: the hard first-order matrix, spectral seeds with spatial
//! non-maximum suppression (with an option of ours, which the global search uses, to seed
//! from the most distinctive matches too), the two-stage consensus set from second-order
//! counts, weighted Kabsch with the local spectral weights, and inlier counting to rank the
//! hypotheses. It leaves out the paper's soft (Gaussian) compatibility in the eigenvector and
//! its final re-weighted refinement; the field verification that follows in
//! [`super::register_global`] ranks the hypotheses more reliably than either.
//!
//! **Cost.** `C` is `N²` distance tests stored as bits (N = 3000: 1.1 MB); the counts are
//! popcounts of row intersections (`N/64` words each), so a seed costs `deg · N/64` words, and
//! a step of the power iteration `N · 12 · N/64` (the vector as 12 bit planes). On a pair with
//! a large consensus `C` is 40% ones, which is why nothing here walks a row's ones per entry.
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
    /// Seeds taken first from the correspondences in their given order (by distinctiveness,
    /// as [`super::match_features`] orders them), before the best spectral scores fill up to
    /// `seeds`; 0 is the paper's choice, spectral scores alone.
    pub distinctive_seeds: usize,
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
            distinctive_seeds: 0,
            consensus: 30,
            keep: 8,
        }
    }
}

crate::options::setters!(Sc2Options {
    inlier_distance: f64,
    seeds: usize,
    seed_spacing: f64,
    distinctive_seeds: usize,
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
        popcount::and2(self.row(i), self.row(j))
    }
}

/// Population counts of bit rows, with the CPU's `popcnt` instruction where it has one: the
/// x86-64 baseline lacks it, and its software count (a dozen instructions a word) made the
/// second-order counts and the power iteration several times slower.
mod popcount {
    use super::SCORE_BITS;

    /// Runs `$lanes(args)` compiled with `popcnt` when the CPU has it.
    macro_rules! dispatch {
        ($fast:ident, $lanes:ident, $($a:ident),*) => {{
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("popcnt") {
                // SAFETY: the CPU has popcnt, the only feature `$fast` is compiled with.
                return unsafe { $fast($($a),*) };
            }
            $lanes($($a),*)
        }};
    }

    /// `Σ_w popcount(a_w ∧ b_w)`.
    pub(super) fn and2(a: &[u64], b: &[u64]) -> u32 {
        dispatch!(and2_popcnt, and2_lanes, a, b)
    }

    /// `Σ_w popcount(a_w ∧ b_w ∧ c_w)`.
    pub(super) fn and3(a: &[u64], b: &[u64], c: &[u64]) -> u32 {
        dispatch!(and3_popcnt, and3_lanes, a, b, c)
    }

    /// `Σ_b 2^b Σ_w popcount(row_w ∧ plane_{w,b})` with the planes of word `w` at
    /// `planes[w · SCORE_BITS..]`: a bit row times a vector stored as bit planes.
    pub(super) fn product(row: &[u64], planes: &[u64]) -> u64 {
        dispatch!(product_popcnt, product_lanes, row, planes)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    unsafe fn and2_popcnt(a: &[u64], b: &[u64]) -> u32 {
        and2_lanes(a, b)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    unsafe fn and3_popcnt(a: &[u64], b: &[u64], c: &[u64]) -> u32 {
        and3_lanes(a, b, c)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "popcnt")]
    unsafe fn product_popcnt(row: &[u64], planes: &[u64]) -> u64 {
        product_lanes(row, planes)
    }

    #[inline(always)]
    fn and2_lanes(a: &[u64], b: &[u64]) -> u32 {
        a.iter().zip(b).map(|(x, y)| (x & y).count_ones()).sum()
    }

    #[inline(always)]
    fn and3_lanes(a: &[u64], b: &[u64], c: &[u64]) -> u32 {
        a.iter()
            .zip(b)
            .zip(c)
            .map(|((x, y), z)| (x & y & z).count_ones())
            .sum()
    }

    #[inline(always)]
    fn product_lanes(row: &[u64], planes: &[u64]) -> u64 {
        let mut acc = [0u32; SCORE_BITS];
        for (&r, pl) in row.iter().zip(planes.chunks_exact(SCORE_BITS)) {
            if r != 0 {
                for (a, &p) in acc.iter_mut().zip(pl) {
                    *a += (r & p).count_ones();
                }
            }
        }
        acc.iter().enumerate().map(|(b, &a)| (a as u64) << b).sum()
    }
}

/// First-order compatibility of all pairs. Distances in f32 relative to the clouds' first
/// points: the test compares lengths at the scale of `τ`, far above f32's resolution there.
/// Coordinates as separate arrays so that a row's distance loop runs eight lanes wide, and each
/// row's bits come straight from the comparisons, 64 at a time.
fn compatibility(p: &[Point3<f64>], q: &[Point3<f64>], tau: f64) -> BitMatrix {
    let n = p.len();
    let words = n.div_ceil(64);
    let soa = |v: &[Point3<f64>]| -> [Vec<f32>; 3] {
        let o = v[0];
        std::array::from_fn(|k| {
            let mut c: Vec<f32> = v.iter().map(|x| (x[k] - o[k]) as f32).collect();
            // Padding to whole words; the padded columns' bits are cleared below.
            c.resize(words * 64, 0.0);
            c
        })
    };
    let ([px, py, pz], [qx, qy, qz]) = (soa(p), soa(q));
    let cols = Columns {
        p: [&px, &py, &pz],
        q: [&qx, &qy, &qz],
        tau: tau as f32,
    };
    let mut bits = vec![0u64; n * words];
    bits.par_chunks_mut(words).enumerate().for_each(|(i, row)| {
        compatibility_row(&cols, i, row);
        row[i / 64] &= !(1u64 << (i % 64));
        if n % 64 != 0 {
            row[words - 1] &= (1u64 << (n % 64)) - 1;
        }
    });
    BitMatrix { n, words, bits }
}

/// The coordinates of both sides' correspondences, padded to whole words, and `τ`.
struct Columns<'a> {
    p: [&'a [f32]; 3],
    q: [&'a [f32]; 3],
    tau: f32,
}

/// Row `i` of `C` into `row` (every column, `i`'s own and the padding included).
fn compatibility_row(c: &Columns, i: usize, row: &mut [u64]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, the only feature `compatibility_row_avx2` is compiled with.
        return unsafe { compatibility_row_avx2(c, i, row) };
    }
    compatibility_row_lanes(c, i, row)
}

/// [`compatibility_row_lanes`] compiled with AVX2: eight columns per instruction. IEEE
/// arithmetic in the same order, so the bits are those of the baseline build.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn compatibility_row_avx2(c: &Columns, i: usize, row: &mut [u64]) {
    compatibility_row_lanes(c, i, row)
}

/// One word of the row per 64 columns: `|‖p_i − p_j‖ − ‖q_i − q_j‖| < τ` for each column `j`,
/// computed into 64 floats (a loop LLVM vectorises) and packed eight comparisons at a time.
#[inline(always)]
fn compatibility_row_lanes(c: &Columns, i: usize, row: &mut [u64]) {
    let [px, py, pz] = c.p;
    let [qx, qy, qz] = c.q;
    let (ax, ay, az, bx, by, bz) = (px[i], py[i], pz[i], qx[i], qy[i], qz[i]);
    let mut d = [0.0f32; 64];
    for (w, word) in row.iter_mut().enumerate() {
        let r = w * 64..w * 64 + 64;
        let (px, py, pz) = (&px[r.clone()], &py[r.clone()], &pz[r.clone()]);
        let (qx, qy, qz) = (&qx[r.clone()], &qy[r.clone()], &qz[r]);
        for j in 0..64 {
            let (ux, uy, uz) = (ax - px[j], ay - py[j], az - pz[j]);
            let (vx, vy, vz) = (bx - qx[j], by - qy[j], bz - qz[j]);
            let lp = (ux * ux + uy * uy + uz * uz).sqrt();
            let lq = (vx * vx + vy * vy + vz * vz).sqrt();
            d[j] = (lp - lq).abs();
        }
        let mut bits = 0u64;
        for (k, eight) in d.chunks_exact(8).enumerate() {
            let mut byte = 0u64;
            for (b, &x) in eight.iter().enumerate() {
                byte |= ((x < c.tau) as u64) << b;
            }
            bits |= byte << (8 * k);
        }
        *word = bits;
    }
}

/// Bits of the quantised vector in [`spectral_scores`]' power iteration.
const SCORE_BITS: usize = 12;

/// The leading eigenvector of the 0/1 matrix `C` by power iteration (spectral matching,
/// Leordeanu and Hebert 2005): a correspondence scores high when it is compatible with many
/// that score high. Ten iterations order the seeds as well as thirty: only the ranking is used,
/// and the consensus cluster dominates it early.
///
/// The vector is quantised to [`SCORE_BITS`]-bit integers (scaled so that its largest entry is
/// `2^SCORE_BITS − 1`) and stored as bit planes laid out like `C`'s rows, so that a row's
/// product is `Σ_b 2^b · popcount(row ∧ plane_b)`: exact integer arithmetic, the same in any
/// order and on any thread count, and a cost per row of `SCORE_BITS · N/64` word operations
/// whatever the row's density. (Sums of `v_j` over each row's set bits cost a dependent
/// addition per entry, and on a pair with a large consensus `C` is 40% ones: that was two
/// thirds of SC²'s time.) Entries under half a level (1/8190 of the largest) drop to zero,
/// which changes the ranking of the top seeds by no more than that rounding.
fn spectral_scores(c: &BitMatrix) -> Vec<f64> {
    let (n, words) = (c.n, c.words);
    let top = (1u64 << SCORE_BITS) - 1;
    let mut q = vec![top; n];
    let mut planes = vec![0u64; words * SCORE_BITS];
    let mut y = vec![0u64; n];
    for _ in 0..10 {
        planes.fill(0);
        for (j, &x) in q.iter().enumerate() {
            let (w, bit) = (j / 64, 1u64 << (j % 64));
            for (b, plane) in planes[w * SCORE_BITS..(w + 1) * SCORE_BITS]
                .iter_mut()
                .enumerate()
            {
                if x >> b & 1 == 1 {
                    *plane |= bit;
                }
            }
        }
        y = (0..n)
            .into_par_iter()
            .map(|i| popcount::product(c.row(i), &planes))
            .collect();
        let most = y.iter().copied().max().unwrap_or(0);
        if most == 0 {
            break;
        }
        // Rounded to the nearest of the 2^SCORE_BITS levels, in integers.
        for (x, &v) in q.iter_mut().zip(&y) {
            *x = ((v as u128 * top as u128 + most as u128 / 2) / most as u128) as u64;
        }
    }
    y.into_iter().map(|x| x as f64).collect()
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

    // Seeds, at least `seed_spacing` apart: spectral scores ranked best first (ties by index).
    let mut order: Vec<usize> = (0..c.n).collect();
    order.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));
    let spacing2 = opts.seed_spacing * opts.seed_spacing;
    let mut seeds: Vec<usize> = Vec::new();
    // The most distinctive matches first (the caller's order), then the spectral scores. The
    // leading eigenvector belongs to the largest consistent cluster; at low overlap that is
    // often a wrong one (repeated structure), and the whole neighbourhood of its members ranks
    // above the right consensus. The matches' own order knows nothing of clusters.
    let take = opts.distinctive_seeds.min(opts.seeds.max(1));
    for i in 0..c.n {
        if seeds.len() >= take {
            break;
        }
        if score[i] > 0.0
            && seeds
                .iter()
                .all(|&s| (p[s] - p[i]).norm_squared() >= spacing2)
        {
            seeds.push(i);
        }
    }
    for &i in &order {
        if seeds.len() >= opts.seeds.max(1) {
            break;
        }
        if seeds.contains(&i) {
            continue;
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
            // The k1 − 1 largest counts (ties: lower index), found by selection rather than by
            // sorting the whole row (a thousand or more entries on a pair with a large
            // consensus); the order among them does not matter, the set is sorted below.
            let by_count = |a: &(u32, usize), b: &(u32, usize)| b.0.cmp(&a.0).then(a.1.cmp(&b.1));
            if cand.len() > k1 - 1 {
                cand.select_nth_unstable_by(k1 - 2, by_count);
                cand.truncate(k1 - 1);
            }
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
                        let n = popcount::and3(c.row(set[a]), c.row(set[b]), &mask);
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

    /// A large wrong cluster (correspondences consistent with another motion) owns the leading
    /// eigenvector, so spectral seeds alone never reach the small right one; seeds from the
    /// front of the matches' order (where the right ones are put here, as the most distinctive)
    /// do.
    #[test]
    fn distinctive_seeds_reach_a_consensus_that_the_spectral_scores_rank_below_a_larger_one() {
        let (mut p, mut q, t, _) = problem(30, 0.0, 11);
        let (pw, _, _, _) = problem(300, 0.0, 12);
        // The wrong cluster: another motion's correspondences in the same box, after the
        // right ones; both sets in one list.
        let other = Isometry3::from_parts(
            Translation3::new(-0.5, 0.3, 1.1),
            UnitQuaternion::from_scaled_axis(Vector3::new(-1.3, 0.4, 2.2)),
        );
        p.extend(pw.iter().copied());
        q.extend(pw.iter().map(|x| other * x));
        let corr: Vec<(u32, u32)> = (0..p.len() as u32).map(|k| (k, k)).collect();
        let run = |distinctive| {
            sc2(
                &p,
                &q,
                &corr,
                &Sc2Options {
                    inlier_distance: 0.05,
                    seed_spacing: 0.1,
                    seeds: 10,
                    distinctive_seeds: distinctive,
                    keep: 10,
                    ..Default::default()
                },
            )
            .unwrap()
        };
        let finds = |hyps: &[Hypothesis], m: &Isometry3<f64>| {
            hyps.iter().any(|h| {
                let (dr, dt) = se3::distance(&h.transform, m);
                dr.to_degrees() < 1.0 && dt < 0.02
            })
        };
        let spectral = run(0);
        assert!(finds(&spectral, &other), "the large cluster is found");
        assert!(
            !finds(&spectral, &t),
            "spectral seeds alone miss the small one"
        );
        let mixed = run(3);
        assert!(finds(&mixed, &t), "a distinctive seed finds the small one");
        assert!(
            finds(&mixed, &other),
            "and the spectral seeds still the large one"
        );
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
    fn popcounts_are_the_plain_counts() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let words = 5;
        let row = |rng: &mut ChaCha8Rng| -> Vec<u64> { (0..words).map(|_| rng.random()).collect() };
        let (a, b, c) = (row(&mut rng), row(&mut rng), row(&mut rng));
        let bit = |v: &[u64], k: usize| v[k / 64] >> (k % 64) & 1;
        let n = words * 64;
        let two: u32 = (0..n).map(|k| (bit(&a, k) & bit(&b, k)) as u32).sum();
        let three: u32 = (0..n)
            .map(|k| (bit(&a, k) & bit(&b, k) & bit(&c, k)) as u32)
            .sum();
        assert_eq!(popcount::and2(&a, &b), two);
        assert_eq!(popcount::and3(&a, &b, &c), three);
        // A vector of SCORE_BITS-bit integers as planes: the product is Σ_k a_k x_k.
        let x: Vec<u64> = (0..n)
            .map(|_| rng.random_range(0..1u64 << SCORE_BITS))
            .collect();
        let mut planes = vec![0u64; words * SCORE_BITS];
        for (k, &v) in x.iter().enumerate() {
            for b in 0..SCORE_BITS {
                planes[(k / 64) * SCORE_BITS + b] |= (v >> b & 1) << (k % 64);
            }
        }
        let dot: u64 = (0..n).map(|k| bit(&a, k) * x[k]).sum();
        assert_eq!(popcount::product(&a, &planes), dot);
    }

    /// The quantised power iteration ranks the correspondences as a plain f64 power iteration
    /// of the same matrix does, at the top where the seeds come from.
    #[test]
    fn spectral_scores_rank_like_a_float_power_iteration() {
        let (p, q, _, _) = problem(800, 0.8, 13);
        let c = compatibility(&p, &q, 0.05);
        let got = spectral_scores(&c);
        let mut v = vec![1.0f64; c.n];
        for _ in 0..10 {
            let next: Vec<f64> = (0..c.n).map(|i| c.ones(i).map(|j| v[j]).sum()).collect();
            let norm = next.iter().map(|x| x * x).sum::<f64>().sqrt();
            v = next.into_iter().map(|x| x / norm).collect();
        }
        let top = |s: &[f64], k: usize| -> Vec<usize> {
            let mut o: Vec<usize> = (0..s.len()).collect();
            o.sort_by(|&a, &b| s[b].total_cmp(&s[a]).then(a.cmp(&b)));
            o.truncate(k);
            o.sort_unstable();
            o
        };
        // The 160 right correspondences are the top 160 of both.
        assert_eq!(top(&got, 160), top(&v, 160));
        assert_eq!(top(&v, 160), (640..800).collect::<Vec<_>>());
        // And the scores are proportional, to the quantisation.
        let (mg, mv) = (
            got.iter().cloned().fold(0.0, f64::max),
            v.iter().cloned().fold(0.0, f64::max),
        );
        for (g, f) in got.iter().zip(&v) {
            assert!((g / mg - f / mv).abs() < 2e-3, "{} {}", g / mg, f / mv);
        }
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
