//! Fast Point Feature Histograms (Rusu, Blodow, Beetz 2009): a 33-bin descriptor of the local
//! shape around each point, invariant to rigid motion, for matching points of two clouds that
//! are not yet aligned.
//!
//! For a pair of points `(p_s, n_s)`, `(p_t, n_t)` with `d = p_t − p_s`, the source of the pair
//! is the point whose normal makes the smaller angle with the line between them (so the features
//! do not depend on the order of the pair). In the Darboux frame `u = n_s`,
//! `v = d × u / |d × u|`, `w = u × v` the pair gives three angles:
//! `α = v · n_t`, `φ = u · d / |d|`, `θ = atan2(w · n_t, u · n_t)` (evaluated by a polynomial to
//! about 3e-7 rad).
//! The simplified histogram (SPFH) of a point bins these over its neighbours within the radius,
//! 11 bins each, each sub-histogram scaled to sum 100. The FPFH adds the neighbours' SPFHs
//! weighted by the inverse of their distance, `FPFH(p) = SPFH(p) + (1/k) Σ SPFH(p_k) / |p − p_k|`,
//! and is scaled again to sum 100 per angle, so that it does not depend on the sampling density.
//!
//! Normals must be oriented consistently across the two clouds (the sign of `n` changes the
//! features): [`super::prepare_features_cloud`] points them toward each cloud's sensor
//! ([`super::FeatureNormals`]).

use glam::Vec3;
use rayon::prelude::*;

use crate::cloud::PointCloud;
use crate::error::Error;
use crate::preprocess::KdTree;

/// Bins per angle.
pub const BINS: usize = 11;
/// Length of a descriptor.
pub const FPFH_LEN: usize = 3 * BINS;

/// One descriptor.
pub type Fpfh = [f32; FPFH_LEN];

/// The three pair angles `(α, φ, θ)` of the module docs, or `None` when the pair does not
/// determine a frame (coincident points, or a normal along the line between them).
pub fn pair_features(ps: Vec3, ns: Vec3, pt: Vec3, nt: Vec3) -> Option<[f32; 3]> {
    let d = pt - ps;
    let len = d.length();
    if !(len > 0.0) {
        return None;
    }
    let dn = d / len;
    let (a1, a2) = (ns.dot(dn), nt.dot(dn));
    // Source = the point whose normal is closer to the connecting line.
    let (u, n2, dir, phi) = if a1.abs() >= a2.abs() {
        (ns, nt, dn, a1)
    } else {
        (nt, ns, -dn, -a2)
    };
    let v = dir.cross(u);
    let vl = v.length();
    if !(vl > 1e-7) {
        return None;
    }
    let v = v / vl;
    let w = u.cross(v);
    Some([v.dot(n2), phi, atan2(w.dot(n2), u.dot(n2))])
}

/// Coefficients of `atan(a) ≈ a · Σ c_k a^{2k}` on `[0, 1]`: a degree-15 odd polynomial fitted
/// here (iteratively reweighted least squares towards the minimax fit), 3.7e-8 rad from the
/// true arctangent before f32 rounding.
const ATAN: [f32; 8] = [
    0.999_999_34,
    -0.333_298_6,
    0.199_465_66,
    -0.139_086_29,
    0.096_421_95,
    -0.055_912_29,
    0.021_862_93,
    -0.004_054_559,
];

/// `atan2(y, x)` in `[-π, π]` to 3e-7 rad (1.3 ulp at ±π), in operations without branches or
/// calls, so that the loops over eight lanes in [`compute_fpfh`] compile to vector
/// instructions. libm's `atan2f` is a call per pair that took about half of the features'
/// time; θ only picks one of 11 bins of 0.57 rad, where the difference moves a pair only if it
/// lies within 3e-7 rad of a bin edge (about one pair in 10^6). `atan2(±0, x)` is ±0 for
/// x ≥ +0 and ±π for x < 0 or x = −0 (the sign of y kept, as libm's), and a NaN gives NaN.
#[inline(always)]
fn atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = (ax.min(ay), ax.max(ay));
    // hi = 0 only for x = y = 0 (lo/hi would be NaN).
    let a = if hi > 0.0 { lo / hi } else { 0.0 };
    let t = a * a;
    let mut p = ATAN[7];
    for &c in ATAN[..7].iter().rev() {
        p = p * t + c;
    }
    let r = a * p;
    let r = if ay > ax {
        std::f32::consts::FRAC_PI_2 - r
    } else {
        r
    };
    let r = if x.is_sign_negative() {
        std::f32::consts::PI - r
    } else {
        r
    };
    // NaN inputs: the comparisons above are false, which leaves r finite; keep NaN.
    let r = if x.is_nan() || y.is_nan() {
        f32::NAN
    } else {
        r
    };
    r.copysign(y)
}

/// The bin of `x` in `[lo, hi)`, values outside in the first or last bin. Truncation, not
/// `floor`: the two agree for every value this can be given (non-negative after the clamp,
/// NaN to the first bin), and without SSE4.1 `floor` is a call into libm, which took 5% of the
/// features' time.
#[inline(always)]
fn bin(x: f32, lo: f32, hi: f32) -> usize {
    let t = (x - lo) / (hi - lo) * BINS as f32;
    (t.max(0.0) as usize).min(BINS - 1)
}

/// `h += w · y`, element by element, in fixed rows of eight that the compiler keeps in vector
/// registers (over the whole 33 it emitted one scalar operation per bin).
#[inline]
fn add_scaled(h: &mut Fpfh, y: &Fpfh, w: f32) {
    let (hr, ht) = h.split_at_mut(32);
    let (yr, yt) = y.split_at(32);
    for (hc, yc) in hr.chunks_exact_mut(8).zip(yr.chunks_exact(8)) {
        for l in 0..8 {
            hc[l] += w * yc[l];
        }
    }
    ht[0] += w * yt[0];
}

/// [`pair_features`] of `(ps, ns)` with eight partners at once, in the same operations and
/// order (glam's scalar `Vec3` sums `x, y, z` left to right, and SIMD arithmetic rounds as
/// scalar does), so every lane equals the scalar result bit for bit; the loops over the lanes
/// compile to vector instructions, where the scalar function ran one pair at a time (a quarter
/// of the features' time). Returns `(α, φ, w·n₂, u·n₂)` per lane and whether the lane has a
/// frame; `θ = atan2(w·n₂, u·n₂)` is left to the caller ([`atan2`], over the lanes).
#[inline(always)]
fn pair_features_lanes(
    ps: Vec3,
    ns: Vec3,
    pt: &[[f32; 8]; 3],
    nt: &[[f32; 8]; 3],
) -> ([[f32; 8]; 4], [bool; 8]) {
    let mut out = [[0.0f32; 8]; 4];
    let mut ok = [false; 8];
    for l in 0..8 {
        let (dx, dy, dz) = (pt[0][l] - ps.x, pt[1][l] - ps.y, pt[2][l] - ps.z);
        let len = (dx * dx + dy * dy + dz * dz).sqrt();
        let (dnx, dny, dnz) = (dx / len, dy / len, dz / len);
        let (ntx, nty, ntz) = (nt[0][l], nt[1][l], nt[2][l]);
        let a1 = ns.x * dnx + ns.y * dny + ns.z * dnz;
        let a2 = ntx * dnx + nty * dny + ntz * dnz;
        let src = a1.abs() >= a2.abs();
        let pick = |a: f32, b: f32| if src { a } else { b };
        let (ux, uy, uz) = (pick(ns.x, ntx), pick(ns.y, nty), pick(ns.z, ntz));
        let (mx, my, mz) = (pick(ntx, ns.x), pick(nty, ns.y), pick(ntz, ns.z));
        let (rx, ry, rz) = (pick(dnx, -dnx), pick(dny, -dny), pick(dnz, -dnz));
        let phi = pick(a1, -a2);
        // v = dir × u, normalised; w = u × v.
        let (vx, vy, vz) = (ry * uz - uy * rz, rz * ux - uz * rx, rx * uy - ux * ry);
        let vl = (vx * vx + vy * vy + vz * vz).sqrt();
        let (vx, vy, vz) = (vx / vl, vy / vl, vz / vl);
        let (wx, wy, wz) = (uy * vz - vy * uz, uz * vx - vz * ux, ux * vy - vx * uy);
        out[0][l] = vx * mx + vy * my + vz * mz;
        out[1][l] = phi;
        out[2][l] = wx * mx + wy * my + wz * mz;
        out[3][l] = ux * mx + uy * my + uz * mz;
        ok[l] = len > 0.0 && vl > 1e-7;
    }
    (out, ok)
}

#[inline(always)]
fn normalize(h: &mut Fpfh) {
    for k in 0..3 {
        let s: f32 = h[k * BINS..(k + 1) * BINS].iter().sum();
        if s > 0.0 {
            for x in &mut h[k * BINS..(k + 1) * BINS] {
                *x *= 100.0 / s;
            }
        }
    }
}

/// The SPFH of point `i` from its neighbours `nb` (index, distance), with the CPU's widest
/// vectors: compiled with AVX2 where the CPU has it, so that the loops over the eight lanes are
/// one 8-wide instruction each rather than two 4-wide ones. IEEE arithmetic: bit-identical to
/// the baseline build (Rust does not contract multiplies and adds into FMAs).
fn spfh(pts: &[Vec3], normals: &[Vec3], i: usize, nb: &[(u32, f32)]) -> Fpfh {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, the only feature `spfh_avx2` is compiled with.
        return unsafe { spfh_avx2(pts, normals, i, nb) };
    }
    spfh_lanes(pts, normals, i, nb)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn spfh_avx2(pts: &[Vec3], normals: &[Vec3], i: usize, nb: &[(u32, f32)]) -> Fpfh {
    spfh_lanes(pts, normals, i, nb)
}

/// [`spfh`] for any instruction set.
#[inline(always)]
fn spfh_lanes(pts: &[Vec3], normals: &[Vec3], i: usize, nb: &[(u32, f32)]) -> Fpfh {
    let mut h = [0.0f32; FPFH_LEN];
    // Eight partners at a time; a short last group repeats its first partner in the spare
    // lanes, which are then skipped.
    for group in nb.chunks(8) {
        let mut pt = [[0.0f32; 8]; 3];
        let mut nt = [[0.0f32; 8]; 3];
        for l in 0..8 {
            let j = group[if l < group.len() { l } else { 0 }].0 as usize;
            for a in 0..3 {
                pt[a][l] = pts[j][a];
                nt[a][l] = normals[j][a];
            }
        }
        let ([alpha, phi, wn, un], ok) = pair_features_lanes(pts[i], normals[i], &pt, &nt);
        let mut theta = [0.0f32; 8];
        for l in 0..8 {
            theta[l] = atan2(wn[l], un[l]);
        }
        for l in 0..group.len() {
            if !ok[l] {
                continue;
            }
            h[bin(alpha[l], -1.0, 1.0)] += 1.0;
            h[BINS + bin(phi[l], -1.0, 1.0)] += 1.0;
            h[2 * BINS + bin(theta[l], -std::f32::consts::PI, std::f32::consts::PI)] += 1.0;
        }
    }
    normalize(&mut h);
    h
}

/// FPFH descriptors of every point of `cloud` (which must carry normals) from its neighbours
/// within `radius`, at most `max_neighbors` of them (the nearest). A point with no usable pair
/// gets an all-zero descriptor. Each point's result depends only on its neighbourhood, so the
/// output does not depend on the number of threads.
///
/// # Errors
/// [`Error::InvalidInput`] if the cloud has no normals or `radius` is not positive.
pub fn compute_fpfh(
    cloud: &PointCloud,
    radius: f32,
    max_neighbors: usize,
) -> Result<Vec<Fpfh>, Error> {
    let normals = cloud
        .normals()
        .ok_or_else(|| Error::InvalidInput("FPFH needs normals on the cloud".into()))?;
    if !(radius > 0.0 && radius.is_finite()) {
        return Err(Error::InvalidInput(format!(
            "FPFH radius must be positive and finite, got {radius}"
        )));
    }
    let pts = cloud.positions();
    let tree = KdTree::new(pts);
    let keep = max_neighbors.max(1);
    // Each point's nearest `keep` others within the radius, with their distances, in one flat
    // list (`start[i]..start[i + 1]`): chunks of points search with one reused buffer, where
    // a vector per point cost an allocation each.
    // Per chunk: each point's neighbour count, and the neighbours (index, distance).
    type Chunk = (Vec<u32>, Vec<(u32, f32)>);
    let chunks: Vec<Chunk> = (0..pts.len())
        .collect::<Vec<_>>()
        .par_chunks(64)
        .map_init(Vec::new, |keys: &mut Vec<u64>, chunk| {
            let mut counts = Vec::with_capacity(chunk.len());
            let mut list = Vec::with_capacity(chunk.len() * keep);
            for &i in chunk {
                keys.clear();
                tree.within_radius_keys(pts[i], radius, keys);
                // Nearest first, ties by index (the key order), as `within_radius` gives them.
                keys.sort_unstable();
                let before = list.len();
                list.extend(
                    keys.iter()
                        .map(|&k| ((k & 0xffff_ffff) as u32, f32::from_bits((k >> 32) as u32)))
                        .filter(|&(j, _)| j as usize != i)
                        .take(keep)
                        .map(|(j, d2)| (j, d2.sqrt())),
                );
                counts.push((list.len() - before) as u32);
            }
            (counts, list)
        })
        .collect();
    let mut start = Vec::with_capacity(pts.len() + 1);
    start.push(0usize);
    let mut neigh = Vec::with_capacity(chunks.iter().map(|c| c.1.len()).sum());
    for (counts, list) in chunks {
        for c in counts {
            start.push(start[start.len() - 1] + c as usize);
        }
        neigh.extend(list);
    }
    let of = |i: usize| &neigh[start[i]..start[i + 1]];
    let spfh: Vec<Fpfh> = (0..pts.len())
        .into_par_iter()
        .map(|i| spfh(pts, normals, i, of(i)))
        .collect();
    Ok((0..pts.len())
        .into_par_iter()
        .map(|i| {
            let mut h = spfh[i];
            let nb = of(i);
            let k = nb.len();
            for &(j, d) in nb {
                let w = 1.0 / (k as f32 * d.max(1e-6 * radius));
                add_scaled(&mut h, &spfh[j as usize], w);
            }
            normalize(&mut h);
            h
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    /// The descriptors straight from the module docs' formulas: every other point within the
    /// radius by brute force, nearest first (ties by index), the nearest `max` of them.
    fn naive_fpfh(pts: &[Vec3], normals: &[Vec3], radius: f32, max: usize) -> Vec<Fpfh> {
        let neigh: Vec<Vec<(usize, f32)>> = (0..pts.len())
            .map(|i| {
                let mut v: Vec<(f32, usize)> = (0..pts.len())
                    .filter(|&j| j != i)
                    .map(|j| (pts[i].distance_squared(pts[j]), j))
                    .filter(|&(d2, _)| d2 <= radius * radius)
                    .collect();
                v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                v.into_iter()
                    .take(max)
                    .map(|(d2, j)| (j, d2.sqrt()))
                    .collect()
            })
            .collect();
        let spfh: Vec<Fpfh> = (0..pts.len())
            .map(|i| {
                let mut h = [0.0f32; FPFH_LEN];
                for &(j, _) in &neigh[i] {
                    if let Some(f) = pair_features(pts[i], normals[i], pts[j], normals[j]) {
                        let pi = std::f32::consts::PI;
                        for (k, (x, lo, hi)) in
                            [(f[0], -1.0, 1.0), (f[1], -1.0, 1.0), (f[2], -pi, pi)]
                                .into_iter()
                                .enumerate()
                        {
                            let b = (((x - lo) / (hi - lo) * BINS as f32).floor().max(0.0)
                                as usize)
                                .min(BINS - 1);
                            h[k * BINS + b] += 1.0;
                        }
                    }
                }
                normalize(&mut h);
                h
            })
            .collect();
        (0..pts.len())
            .map(|i| {
                let mut h = spfh[i];
                let k = neigh[i].len() as f32;
                for &(j, d) in &neigh[i] {
                    let w = 1.0 / (k * d.max(1e-6 * radius));
                    for (x, y) in h.iter_mut().zip(&spfh[j]) {
                        *x += w * y;
                    }
                }
                normalize(&mut h);
                h
            })
            .collect()
    }

    #[test]
    fn eight_lanes_equal_the_scalar_pair_features_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let unit = |rng: &mut rand_chacha::ChaCha8Rng| {
            Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize()
        };
        for case in 0..2000 {
            let ps = Vec3::new(
                rng.random_range(-1.0..1.0),
                0.3,
                rng.random_range(-1.0..1.0),
            );
            let ns = unit(&mut rng);
            let mut pt = [[0.0f32; 8]; 3];
            let mut nt = [[0.0f32; 8]; 3];
            let mut pairs = Vec::new();
            for l in 0..8 {
                // Degenerate partners too: the point itself, a normal along the line, the
                // same normal, equal angles on both ends.
                let (p, n) = match (case + l) % 11 {
                    0 => (ps, ns),
                    1 => (ps + ns * 0.5, ns),
                    2 => (ps + Vec3::new(0.1, 0.2, 0.3), ns),
                    3 => (ps + Vec3::X, Vec3::Z),
                    _ => (
                        ps + unit(&mut rng) * rng.random_range(0.01..1.0),
                        unit(&mut rng),
                    ),
                };
                let ns = if (case + l) % 11 == 3 { Vec3::Z } else { ns };
                for a in 0..3 {
                    pt[a][l] = p[a];
                    nt[a][l] = n[a];
                }
                pairs.push((ns, p, n));
            }
            for (l, &(ns_l, p, n)) in pairs.iter().enumerate() {
                let ([alpha, phi, wn, un], ok) = pair_features_lanes(ps, ns_l, &pt, &nt);
                let want = pair_features(ps, ns_l, p, n);
                assert_eq!(ok[l], want.is_some(), "case {case} lane {l}");
                if let Some([a, f, t]) = want {
                    assert_eq!(
                        [alpha[l], phi[l], atan2(wn[l], un[l])].map(f32::to_bits),
                        [a, f, t].map(f32::to_bits),
                        "case {case} lane {l}"
                    );
                }
            }
        }
    }

    #[test]
    fn descriptors_equal_the_formulas_evaluated_by_brute_force() {
        // A wavy sheet with normals, a duplicate point (distance 0, a pair without a frame)
        // and a radius that holds more neighbours than `max` for most points, so that the
        // truncation to the nearest is exercised.
        let mut pts = Vec::new();
        let mut normals = Vec::new();
        for i in 0..30 {
            for j in 0..30 {
                let (x, y) = (i as f32 * 0.1, j as f32 * 0.1 + 0.013 * (i % 3) as f32);
                let z = 0.2 * (1.3 * x).sin() * (0.7 * y).cos();
                let (dx, dy) = (
                    0.26 * (1.3 * x).cos() * (0.7 * y).cos(),
                    -0.14 * (1.3 * x).sin() * (0.7 * y).sin(),
                );
                pts.push(Vec3::new(x, y, z));
                normals.push(Vec3::new(-dx, -dy, 1.0).normalize());
            }
        }
        pts.push(pts[100]);
        normals.push(normals[100]);
        let mut cloud = PointCloud::new(DVec3::ZERO, pts.clone()).unwrap();
        cloud.set_normals(Some(normals.clone())).unwrap();
        for (radius, max) in [(0.35, 100), (0.35, 12), (0.15, 100)] {
            let got = compute_fpfh(&cloud, radius, max).unwrap();
            let want = naive_fpfh(&pts, &normals, radius, max);
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(
                    g.map(f32::to_bits),
                    w.map(f32::to_bits),
                    "point {i}, radius {radius}, max {max}"
                );
            }
        }
    }

    #[test]
    fn polynomial_atan2_is_within_4e7_of_the_true_angle_with_libms_signs_and_special_values() {
        let mut worst = 0.0f64;
        for k in 0..200_000 {
            // Directions all round at four lengths (the axes and signed zeros come below).
            let ang = k as f64 / 200_000.0 * std::f64::consts::TAU - std::f64::consts::PI;
            let r = [1e-3, 0.7, 1.0, 3.0][k % 4];
            let (y, x) = ((r * ang.sin()) as f32, (r * ang.cos()) as f32);
            let want = (y as f64).atan2(x as f64);
            worst = worst.max((atan2(y, x) as f64 - want).abs());
        }
        // libm's own atan2f is within one ulp, 2.4e-7 at ±π.
        assert!(worst < 4e-7, "worst error {worst:e} rad");
        let pi = std::f32::consts::PI;
        for (y, x) in [
            (0.0f32, 1.0f32),
            (-0.0, 1.0),
            (0.0, -1.0),
            (-0.0, -1.0),
            (1.0, 0.0),
            (-1.0, 0.0),
            (0.0, 0.0),
            (-0.0, 0.0),
            (0.0, -0.0),
            (1.0, 1.0),
            (-1.0, -1.0),
        ] {
            let (got, want) = (atan2(y, x), y.atan2(x));
            assert!(
                (got - want).abs() <= 4e-7,
                "atan2({y}, {x}) = {got}, libm {want}"
            );
            assert_eq!(
                got.is_sign_negative(),
                want.is_sign_negative(),
                "atan2({y}, {x})"
            );
        }
        assert_eq!(atan2(0.0, -1.0), pi);
        assert_eq!(atan2(-0.0, -1.0), -pi);
        assert!(atan2(f32::NAN, 1.0).is_nan() && atan2(1.0, f32::NAN).is_nan());
    }
}
