//! Fast Point Feature Histograms (Rusu, Blodow, Beetz 2009): a 33-bin descriptor of the local
//! shape around each point, invariant to rigid motion, for matching points of two clouds that
//! are not yet aligned.
//!
//! For a pair of points `(p_s, n_s)`, `(p_t, n_t)` with `d = p_t − p_s`, the source of the pair
//! is the point whose normal makes the smaller angle with the line between them (so the features
//! do not depend on the order of the pair). In the Darboux frame `u = n_s`,
//! `v = d × u / |d × u|`, `w = u × v` the pair gives three angles:
//! `α = v · n_t`, `φ = u · d / |d|`, `θ = atan2(w · n_t, u · n_t)`.
//! The simplified histogram (SPFH) of a point bins these over its neighbours within the radius,
//! 11 bins each, each sub-histogram scaled to sum 100. The FPFH adds the neighbours' SPFHs
//! weighted by the inverse of their distance, `FPFH(p) = SPFH(p) + (1/k) Σ SPFH(p_k) / |p − p_k|`,
//! and is scaled again to sum 100 per angle, so that it does not depend on the sampling density.
//!
//! Normals must be oriented consistently across the two clouds (the sign of `n` changes the
//! features): [`super::prepare_features_cloud`] points them toward each cloud's centroid, which
//! moves with the cloud.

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
    Some([v.dot(n2), phi, w.dot(n2).atan2(u.dot(n2))])
}

fn bin(x: f32, lo: f32, hi: f32) -> usize {
    let t = ((x - lo) / (hi - lo) * BINS as f32).floor();
    (t.max(0.0) as usize).min(BINS - 1)
}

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
    let neigh: Vec<Vec<(usize, f32)>> = pts
        .par_iter()
        .enumerate()
        .map(|(i, &p)| {
            let mut v: Vec<(usize, f32)> = tree
                .within_radius(p, radius)
                .into_iter()
                .filter(|n| n.index != i)
                .map(|n| (n.index, n.dist2.sqrt()))
                .collect();
            v.truncate(max_neighbors.max(1));
            v
        })
        .collect();
    let spfh: Vec<Fpfh> = (0..pts.len())
        .into_par_iter()
        .map(|i| {
            let mut h = [0.0f32; FPFH_LEN];
            for &(j, _) in &neigh[i] {
                if let Some([a, phi, theta]) = pair_features(pts[i], normals[i], pts[j], normals[j])
                {
                    h[bin(a, -1.0, 1.0)] += 1.0;
                    h[BINS + bin(phi, -1.0, 1.0)] += 1.0;
                    h[2 * BINS + bin(theta, -std::f32::consts::PI, std::f32::consts::PI)] += 1.0;
                }
            }
            normalize(&mut h);
            h
        })
        .collect();
    Ok((0..pts.len())
        .into_par_iter()
        .map(|i| {
            let mut h = spfh[i];
            let k = neigh[i].len();
            if k > 0 {
                for &(j, d) in &neigh[i] {
                    let w = 1.0 / (k as f32 * d.max(1e-6 * radius));
                    for (x, y) in h.iter_mut().zip(&spfh[j]) {
                        *x += w * y;
                    }
                }
            }
            normalize(&mut h);
            h
        })
        .collect())
}
