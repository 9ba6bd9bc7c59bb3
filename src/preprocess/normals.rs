//! Normals by principal component analysis of each point's neighbourhood.

use glam::{DVec3, Vec3, Vec4};

use crate::cloud::PointCloud;
use crate::error::Error;
use crate::preprocess::curvature::{surface_pass, Keep, PassOut, PassSpec};
use crate::preprocess::neighbors::{point_spacing_with, KdTree, Neighbor};

/// Neighbours used for normals under [`Neighborhood::Auto`] (see there for why).
pub const AUTO_NORMAL_K: usize = 20;

/// Which neighbours of a point its local surface is estimated from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Neighborhood {
    /// The `k` nearest points (the point itself included). At least 3 for normals, 6 for
    /// curvatures.
    Knn(usize),
    /// Every point within this distance (working units), the point itself included.
    Radius(f32),
    /// Every point within this many point spacings of the cloud (the median nearest-neighbour
    /// distance, [`crate::preprocess::point_spacing`]): a radius chosen from the spacing, for
    /// evenly sampled clouds. Noisy curvature needs a larger neighbourhood than
    /// [`Neighborhood::Auto`]'s: the error of the fit falls like σ / ρ³ with ρ its radius
    /// (see the curvature tests: 15 spacings bring a randomly sampled sphere with noise of 0.5%
    /// of its radius, 40% of the spacing, to within 10%).
    Spacings(f32),
    /// Chosen by d2reg: the `k` nearest points with `k` = [`AUTO_NORMAL_K`] (20) for normals
    /// and [`crate::preprocess::AUTO_CURVATURE_K`] (30) for curvatures.
    ///
    /// Why a count and not a radius derived from the point spacing: the spacing of a scan is
    /// not one number. LiDAR density falls with the square of the range, and a radius of a few
    /// median spacings is starved (fewer than 3 points) far from the sensor and needlessly large
    /// near it. k nearest neighbours adapt the radius to the local spacing, which is what a
    /// radius "of a few spacings" aims for: 20 points reach about 2.5 local spacings on a
    /// surface (π r² / h² = 20), enough to average noise in the plane fit (the tilt error falls
    /// like 1/√k) while a surface of curvature κ bends only by about κ r² / 2 over it. The
    /// quadric fit of curvature has 6 unknowns and its error grows like σ / r², so it gets 30
    /// points (about 3 spacings).
    Auto,
}

/// A neighbourhood as actually used (what [`Neighborhood::Auto`] resolved to).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ResolvedNeighborhood {
    /// The `k` nearest points.
    Knn(usize),
    /// All points within this radius.
    Radius(f32),
}

/// How the sign of each normal is chosen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Orientation {
    /// Toward the viewpoint recorded in the cloud ([`PointCloud::viewpoint`]); an error if the
    /// cloud has none.
    FileViewpoint,
    /// Toward this sensor position (world coordinates): `n · (viewpoint - p) >= 0`.
    Viewpoint(DVec3),
    /// Along this direction: `n · d >= 0` for every normal. For the Stanford bunny scans the
    /// scanner looks down -z, so `Direction(Vec3::Z)` points their normals outward (the
    /// origin lies inside the bunny, so a viewpoint at the origin would point them inward).
    Direction(Vec3),
    /// No orientation: the sign PCA gives (deterministic but arbitrary).
    None,
}

/// Options of [`estimate_normals`].
///
/// `#[non_exhaustive]`: outside d2reg start from `NormalOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub struct NormalOptions {
    /// Neighbours of each point.
    pub neighborhood: Neighborhood,
    /// Sign of the normals.
    pub orientation: Orientation,
}

impl Default for NormalOptions {
    /// [`Neighborhood::Auto`], [`Orientation::FileViewpoint`] (most scanners record where they
    /// stood; without it, choose a viewpoint or direction explicitly).
    fn default() -> Self {
        Self {
            neighborhood: Neighborhood::Auto,
            orientation: Orientation::FileViewpoint,
        }
    }
}

crate::options::setters!(NormalOptions {
    neighborhood: Neighborhood,
    orientation: Orientation,
} optional {
});

/// What [`estimate_normals`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NormalReport {
    /// The neighbourhood used.
    pub neighborhood: ResolvedNeighborhood,
    /// Median over points of the distance to the farthest neighbour used (working units).
    pub median_radius: f32,
    /// Median surface variation λ0 / (λ0 + λ1 + λ2) of the neighbourhoods' covariance: 0 for a
    /// perfect plane, 1/3 for an isotropic blob. Small values mean trustworthy normals.
    pub median_surface_variation: f32,
    /// Points whose neighbourhood did not determine a plane (fewer than 3 neighbours, or
    /// collinear ones). They get the orientation direction (toward the viewpoint, or `d`), or
    /// +z without orientation, as a placeholder.
    pub degenerate: usize,
}

/// Estimates a unit normal for every point by PCA of its neighbourhood and stores it in the
/// cloud (replacing any normals; curvature frames, which depend on the normals, are cleared).
///
/// The normal is the eigenvector of the smallest eigenvalue of the neighbours' covariance,
/// computed in f64 on coordinates centred on the neighbourhood with a closed-form symmetric
/// 3x3 eigen solver (nalgebra's iterative solver as a fallback for near-repeated eigenvalues).
/// Each point's result depends only on its neighbourhood, so the output does not depend on the
/// number of threads.
///
/// # Errors
/// [`Error::InvalidInput`] for a neighbourhood of fewer than 3 points or a non-positive radius,
/// a zero or non-finite direction or viewpoint, or [`Orientation::FileViewpoint`] on a cloud
/// without a viewpoint.
pub fn estimate_normals(
    cloud: &mut PointCloud,
    opts: &NormalOptions,
) -> Result<NormalReport, Error> {
    let (out, nb) = normals_pass(cloud, opts, Keep::Report)?;
    let report = out.normal_report(nb);
    out.store(cloud, false)?;
    Ok(report)
}

/// [`estimate_normals`] for a registration's model: also keeps each point's 8 nearest others
/// on the cloud (for the model built next; it costs about 9% of the pass, so only the
/// registration's own preparation asks for it), and computes no report.
pub(crate) fn estimate_normals_for_model(
    cloud: &mut PointCloud,
    opts: &NormalOptions,
) -> Result<(), Error> {
    let (out, _) = normals_pass(cloud, opts, Keep::Graph)?;
    out.store(cloud, false)
}

/// The pass of [`estimate_normals`] and its model twin, and the neighbourhood it used.
fn normals_pass(
    cloud: &PointCloud,
    opts: &NormalOptions,
    keep: Keep,
) -> Result<(PassOut, ResolvedNeighborhood), Error> {
    let orient = resolve_orientation_for(cloud, opts.orientation)?;
    let tree = KdTree::new(cloud.positions());
    let nb = resolve(opts.neighborhood, AUTO_NORMAL_K, 3, "normal", || {
        point_spacing_with(&tree, cloud.positions())
    })?;
    let spec = PassSpec {
        normals: Some((nb, orient)),
        curvatures: None,
        keep,
    };
    Ok((surface_pass(cloud.positions(), &tree, &spec, None), nb))
}

/// Checks a neighbourhood and resolves [`Neighborhood::Auto`] to `Knn(auto_k)` and
/// [`Neighborhood::Spacings`] to a radius (`spacing` is only called then).
pub(crate) fn resolve(
    nb: Neighborhood,
    auto_k: usize,
    min_k: usize,
    what: &str,
    spacing: impl FnOnce() -> Option<f32>,
) -> Result<ResolvedNeighborhood, Error> {
    match nb {
        Neighborhood::Spacings(f) if !(f.is_finite() && f > 0.0) => {
            Err(Error::InvalidInput(format!(
                "{what} estimation needs a finite, positive number of spacings, got Spacings({f})"
            )))
        }
        Neighborhood::Spacings(f) => match spacing() {
            Some(h) if h > 0.0 => Ok(ResolvedNeighborhood::Radius(f * h)),
            _ => Err(Error::InvalidInput(format!(
                "{what} estimation by Spacings({f}): the cloud has no positive point spacing \
                 (fewer than two distinct points)"
            ))),
        },
        Neighborhood::Knn(k) if k < min_k => Err(Error::InvalidInput(format!(
            "{what} estimation needs at least {min_k} neighbours, got Knn({k})"
        ))),
        Neighborhood::Knn(k) => Ok(ResolvedNeighborhood::Knn(k)),
        Neighborhood::Radius(r) if !(r.is_finite() && r > 0.0) => Err(Error::InvalidInput(
            format!("{what} estimation radius must be finite and positive, got Radius({r})"),
        )),
        Neighborhood::Radius(r) => Ok(ResolvedNeighborhood::Radius(r)),
        Neighborhood::Auto => Ok(ResolvedNeighborhood::Knn(auto_k)),
    }
}

/// Orientation in working coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Orient {
    /// Toward a point (working coordinates).
    Toward(Vec3),
    /// Along a unit direction.
    Along(Vec3),
    /// Unoriented.
    Free,
}

pub(crate) fn resolve_orientation_for(cloud: &PointCloud, o: Orientation) -> Result<Orient, Error> {
    let toward = |vp: DVec3| -> Result<Orient, Error> {
        if !vp.is_finite() {
            return Err(Error::InvalidInput(format!(
                "normal orientation viewpoint {vp:?} is not finite"
            )));
        }
        Ok(Orient::Toward((vp - cloud.origin()).as_vec3()))
    };
    match o {
        Orientation::FileViewpoint => match cloud.viewpoint() {
            Some(vp) => toward(vp),
            None => Err(Error::InvalidInput(
                "normal orientation FileViewpoint: the cloud records no viewpoint; give a Viewpoint or Direction"
                    .into(),
            )),
        },
        Orientation::Viewpoint(vp) => toward(vp),
        Orientation::Direction(d) => {
            if !d.is_finite() || d.length_squared() == 0.0 {
                return Err(Error::InvalidInput(format!(
                    "normal orientation direction {d:?} must be finite and non-zero"
                )));
            }
            Ok(Orient::Along(d.normalize()))
        }
        Orientation::None => Ok(Orient::Free),
    }
}

impl Orient {
    /// Flips `n` (estimated at `p`) to satisfy the orientation.
    pub(crate) fn apply(self, p: Vec3, n: DVec3) -> DVec3 {
        let d = match self {
            Orient::Toward(vp) => (vp - p).as_dvec3(),
            Orient::Along(d) => d.as_dvec3(),
            Orient::Free => return n,
        };
        if n.dot(d) < 0.0 {
            -n
        } else {
            n
        }
    }

    /// Placeholder normal where the neighbourhood gives none.
    pub(crate) fn fallback(self, p: Vec3) -> Vec3 {
        match self {
            Orient::Toward(vp) => (vp - p).try_normalize().unwrap_or(Vec3::Z),
            Orient::Along(d) => d,
            Orient::Free => Vec3::Z,
        }
    }
}

/// The unit normal and surface variation of the neighbourhood `nb` of `p`, or `None` if it has
/// fewer than 3 points or does not span a plane.
pub(crate) fn pca_normal(pts: &[Vec3], p: Vec3, nb: &[Neighbor]) -> Option<(DVec3, f64)> {
    let m = nb.len();
    if m < 3 {
        return None;
    }
    // Offsets from the query point keep the sums small; the covariance is then centred
    // exactly (cov = E[d dᵀ] - E[d] E[d]ᵀ) without a second pass. Four neighbours at a time,
    // one per lane of a `Vec4` (SIMD), in f32: each lane sums a quarter of the neighbours of
    // a neighbourhood a few spacings wide, far inside f32's range and precision for the normal
    // (the lanes are added, and the eigenproblem solved, in f64).
    let mut acc = [Vec4::ZERO; 9];
    for chunk in nb.chunks(4) {
        let [dx, dy, dz] = offset_lanes(pts, p, chunk);
        acc[0] += dx;
        acc[1] += dy;
        acc[2] += dz;
        acc[3] += dx * dx;
        acc[4] += dx * dy;
        acc[5] += dx * dz;
        acc[6] += dy * dy;
        acc[7] += dy * dz;
        acc[8] += dz * dz;
    }
    let mo = acc.map(lane_sum);
    let s = DVec3::new(mo[0], mo[1], mo[2]);
    let c = [mo[3], mo[4], mo[5], mo[6], mo[7], mo[8]];
    let inv = 1.0 / m as f64;
    let mu = s * inv;
    let cov = [
        c[0] * inv - mu.x * mu.x,
        c[1] * inv - mu.x * mu.y,
        c[2] * inv - mu.x * mu.z,
        c[3] * inv - mu.y * mu.y,
        c[4] * inv - mu.y * mu.z,
        c[5] * inv - mu.z * mu.z,
    ];
    let (n, ev) = smallest_eigenvector(cov)?;
    let tr = ev[0] + ev[1] + ev[2];
    Some((n, if tr > 0.0 { ev[0].max(0.0) / tr } else { 0.0 }))
}

/// The offsets `pts[b.index] - p` of up to four neighbours as x, y and z lanes (missing
/// neighbours are zero, which adds nothing to any moment): the input of the lane-wise sums of
/// [`pca_normal`] and the curvature fit.
#[inline(always)]
pub(crate) fn offset_lanes(pts: &[Vec3], p: Vec3, chunk: &[Neighbor]) -> [Vec4; 3] {
    let (mut dx, mut dy, mut dz) = ([0.0f32; 4], [0.0f32; 4], [0.0f32; 4]);
    for (l, b) in chunk.iter().enumerate() {
        let d = pts[b.index] - p;
        (dx[l], dy[l], dz[l]) = (d.x, d.y, d.z);
    }
    [Vec4::from(dx), Vec4::from(dy), Vec4::from(dz)]
}

/// The sum of a lane-wise partial sum, in f64.
#[inline(always)]
pub(crate) fn lane_sum(a: Vec4) -> f64 {
    let a = a.as_dvec4();
    (a.x + a.y) + (a.z + a.w)
}

/// Eigenvector of the smallest eigenvalue of the symmetric matrix `a` = (xx, xy, xz, yy, yz,
/// zz), and the eigenvalues in ascending order. `None` if the two smallest eigenvalues are
/// (numerically) equal, so that no unique normal exists (a line, a point, a blob).
pub(crate) fn smallest_eigenvector(a: [f64; 6]) -> Option<(DVec3, [f64; 3])> {
    let [xx, xy, xz, yy, yz, zz] = a;
    let scale = xx
        .abs()
        .max(yy.abs())
        .max(zz.abs())
        .max(xy.abs())
        .max(xz.abs())
        .max(yz.abs());
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    // Closed form (trigonometric solution of the characteristic cubic), on the matrix scaled
    // to unit size so that no intermediate under- or overflows.
    let (xx, xy, xz, yy, yz, zz) = (
        xx / scale,
        xy / scale,
        xz / scale,
        yy / scale,
        yz / scale,
        zz / scale,
    );
    let q = (xx + yy + zz) / 3.0;
    let p1 = xy * xy + xz * xz + yz * yz;
    let p2 = (xx - q).powi(2) + (yy - q).powi(2) + (zz - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p < 1e-12 {
        return None; // isotropic
    }
    let (bxx, byy, bzz) = ((xx - q) / p, (yy - q) / p, (zz - q) / p);
    let (bxy, bxz, byz) = (xy / p, xz / p, yz / p);
    let det = bxx * (byy * bzz - byz * byz) - bxy * (bxy * bzz - byz * bxz)
        + bxz * (bxy * byz - byy * bxz);
    let r = (det / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l_max = q + 2.0 * p * phi.cos();
    let l_min = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
    let l_mid = 3.0 * q - l_max - l_min;
    let ev = [l_min * scale, l_mid * scale, l_max * scale];
    // The eigenvector is orthogonal to the rows of A - λ I; the largest cross product of two
    // rows is the best-conditioned estimate of it.
    let r0 = DVec3::new(xx - l_min, xy, xz);
    let r1 = DVec3::new(xy, yy - l_min, yz);
    let r2 = DVec3::new(xz, yz, zz - l_min);
    let cands = [r0.cross(r1), r0.cross(r2), r1.cross(r2)];
    let best = cands
        .iter()
        .copied()
        .max_by(|a, b| a.length_squared().total_cmp(&b.length_squared()))?;
    let len2 = best.length_squared();
    // |cross| ~ (λmid - λmin)(λmax - λmin); when the smaller gap is tiny the closed form loses
    // accuracy: refine with nalgebra's iterative solver, and give up if the gap is truly zero.
    let gap = (l_mid - l_min) * (l_max - l_min);
    if gap > 1e-6 && len2 > 1e-18 {
        return Some((best / len2.sqrt(), ev));
    }
    let m = nalgebra::Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz);
    let eig = nalgebra::SymmetricEigen::new(m);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let (e0, e1) = (eig.eigenvalues[idx[0]], eig.eigenvalues[idx[1]]);
    if e1 - e0 < 1e-9 {
        return None;
    }
    let v = eig.eigenvectors.column(idx[0]);
    let ev = [e0 * scale, e1 * scale, eig.eigenvalues[idx[2]] * scale];
    Some((DVec3::new(v[0], v[1], v[2]).normalize(), ev))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_form_eigen_matches_nalgebra() {
        // Deterministic pseudo-random symmetric matrices, including nearly flat ones.
        let mut s = 12345u64;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for t in 0..2000 {
            // A = R diag(l) Rᵀ with a random rotation.
            let q = glam::DQuat::from_xyzw(rnd(), rnd(), rnd(), rnd()).normalize();
            let flat = if t % 2 == 0 { 1e-4 } else { 0.3 };
            let l = [flat * rnd().abs(), 0.5 + rnd().abs(), 2.0 + rnd().abs()];
            let r = glam::DMat3::from_quat(q);
            let a = r * glam::DMat3::from_diagonal(DVec3::from(l)) * r.transpose();
            let (n, ev) = smallest_eigenvector([
                a.x_axis.x, a.y_axis.x, a.z_axis.x, a.y_axis.y, a.z_axis.y, a.z_axis.z,
            ])
            .expect("distinct eigenvalues");
            let truth = r.x_axis;
            assert!(n.dot(truth).abs() > 1.0 - 1e-9, "{t}: {n:?} vs {truth:?}");
            assert!((ev[0] - l[0]).abs() < 1e-9 * l[2], "{ev:?} vs {l:?}");
        }
    }

    #[test]
    fn repeated_smallest_eigenvalue_has_no_normal() {
        assert!(smallest_eigenvector([1.0, 0.0, 0.0, 1.0, 0.0, 3.0]).is_none());
        assert!(smallest_eigenvector([0.0; 6]).is_none());
    }
}
