//! Principal curvatures by a local quadric fit in each point's normal frame, and the shared
//! per-point pass that also estimates normals (one neighbour search for both).
//!
//! Sign convention (the registration engine depends on it): a positive principal curvature
//! means the surface bends toward `+n`, i.e. the centre of curvature lies on the side the
//! normal points to. A sphere of radius r with normals toward its centre has k1 = k2 = +1/r;
//! with outward normals, -1/r.

use std::sync::Arc;

use glam::{DVec3, Vec3, Vec4};
use rayon::prelude::*;

use crate::cloud::{Curvature, NeighborCache, PointCloud};
use crate::error::Error;
use crate::field::MODEL_NEIGHBORS;
use crate::preprocess::neighbors::{point_spacing_with, KdTree, Neighbor};
use crate::preprocess::normals::{
    lane_sum, offset_lanes, pca_normal, resolve, resolve_orientation_for, Neighborhood,
    NormalOptions, NormalReport, Orient, ResolvedNeighborhood, AUTO_NORMAL_K,
};

/// Neighbours used for curvatures under [`Neighborhood::Auto`] (see there for why).
pub const AUTO_CURVATURE_K: usize = 30;

/// Points sampled for [`CurvatureReport::stability`]: enough for a median to about 2%, cheap
/// next to the full pass.
const STABILITY_SAMPLES: usize = 4096;

/// Options of [`estimate_curvatures`].
///
/// `#[non_exhaustive]`: outside d2reg start from `CurvatureOptions::default()`
/// and chain the setters (one per field) or assign the public fields.
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub struct CurvatureOptions {
    /// Neighbours of each point the quadric is fitted to (at least 6).
    pub neighborhood: Neighborhood,
}

impl Default for CurvatureOptions {
    /// [`Neighborhood::Auto`].
    fn default() -> Self {
        Self {
            neighborhood: Neighborhood::Auto,
        }
    }
}

crate::options::setters!(CurvatureOptions {
    neighborhood: Neighborhood,
} optional {
});

/// What [`estimate_curvatures`] did and how trustworthy the result is.
///
/// Medians are over the points whose fit succeeded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CurvatureReport {
    /// The neighbourhood used.
    pub neighborhood: ResolvedNeighborhood,
    /// Median distance to the farthest neighbour used (working units).
    pub median_radius: f32,
    /// Median of |k1| (1 / working units).
    pub median_abs_k1: f32,
    /// Median of |k2|.
    pub median_abs_k2: f32,
    /// Median over points of the RMS height residual of the quadric fit (working units): about
    /// the scan noise when the quadric model holds.
    pub median_residual_rms: f32,
    /// Median over sampled points of the deviation of a point's curvatures from those of its
    /// neighbours: `(|k1 - median_N k1| + |k2 - median_N k2|) / 2`, with the medians over the
    /// point's own (curvature) neighbourhood, itself excluded (1 / working units). A smooth
    /// surface has a smooth curvature field, so this measures the point-to-point noise of the
    /// estimate.
    pub median_deviation: f32,
    /// `median_deviation / ((median |k1| + median |k2|) / 2 + 1 / extent)`, `extent` being the
    /// diagonal of the cloud's bounding box: the noise of the estimate relative to the typical
    /// curvature. Near 0: stable, coherent curvatures. Around 1 or more: the curvature of a
    /// point is mostly noise (expected on a plane, whose true curvature is 0; elsewhere use a
    /// larger neighbourhood). The `1 / extent` term keeps it finite on a perfect plane.
    pub stability: f32,
    /// Points the stability was measured on (an evenly strided sample).
    pub stability_samples: usize,
    /// Points whose fit failed (fewer than 6 neighbours, a singular system, or a zero normal);
    /// they get k1 = k2 = 0 and an arbitrary tangent frame.
    pub degenerate: usize,
}

/// Estimates principal curvatures and directions at every point from its neighbourhood and
/// the cloud's normals, and stores them with [`PointCloud::set_curvatures`].
///
/// For each point p with unit normal n, the neighbours (p included) are expressed in a frame
/// (t1, t2, n) at p and the height function h(u, v) = a u² + b uv + c v² + d u + e v + f is
/// fitted by least squares (f64, coordinates scaled by the neighbourhood radius). The
/// principal curvatures are the eigenvalues of the shape operator I⁻¹ II of that graph at the
/// origin (first fundamental form I from d, e; second from a, b, c), so a tilted normal is
/// corrected rather than mistaken for curvature. k1 >= k2, signs as in the module docs (the
/// cloud's normals decide the sign). e1 and e2 are the principal directions projected onto the
/// plane orthogonal to n, with e2 = n × e1 (so e1, e2, n is right-handed).
///
/// # Errors
/// [`Error::InvalidInput`] if the cloud has no normals or the neighbourhood is too small
/// (fewer than 6 points) or a non-positive radius.
pub fn estimate_curvatures(
    cloud: &mut PointCloud,
    opts: &CurvatureOptions,
) -> Result<CurvatureReport, Error> {
    let Some(normals) = cloud.normals() else {
        return Err(Error::InvalidInput(
            "curvature estimation needs normals: the cloud has none (call estimate_normals first)"
                .into(),
        ));
    };
    let tree = KdTree::new(cloud.positions());
    let nb = resolve(opts.neighborhood, AUTO_CURVATURE_K, 6, "curvature", || {
        point_spacing_with(&tree, cloud.positions())
    })?;
    let spec = PassSpec {
        keep: Keep::Report,
        normals: None,
        curvatures: Some(nb),
    };
    let out = surface_pass(cloud.positions(), &tree, &spec, Some(normals));
    let report = out.curvature_report(cloud.positions(), nb);
    cloud.set_curvatures(Some(out.curvatures))?;
    Ok(report)
}

/// [`estimate_normals`](crate::preprocess::estimate_normals) and [`estimate_curvatures`] in one
/// pass that shares the neighbour search: when both neighbourhoods are counts (or both radii),
/// the larger one is searched once and the normals use its nearest part.
///
/// # Errors
/// As for the two functions.
pub fn estimate_normals_and_curvatures(
    cloud: &mut PointCloud,
    normal_opts: &NormalOptions,
    curvature_opts: &CurvatureOptions,
) -> Result<(NormalReport, CurvatureReport), Error> {
    let (out, nn, nc) =
        normals_and_curvatures_pass(cloud, normal_opts, curvature_opts, Keep::Report)?;
    let nrep = out.normal_report(nn);
    let crep = out.curvature_report(cloud.positions(), nc);
    out.store(cloud, true)?;
    Ok((nrep, crep))
}

/// [`estimate_normals_and_curvatures`] for a registration's model: also keeps the neighbour
/// graph on the cloud (see `normals::estimate_normals_for_model`), and computes no report
/// (whose medians and stability samples cost about a sixth of the pass).
pub(crate) fn estimate_normals_and_curvatures_for_model(
    cloud: &mut PointCloud,
    normal_opts: &NormalOptions,
    curvature_opts: &CurvatureOptions,
) -> Result<(), Error> {
    let (out, _, _) = normals_and_curvatures_pass(cloud, normal_opts, curvature_opts, Keep::Graph)?;
    out.store(cloud, true)
}

/// The shared pass of [`estimate_normals_and_curvatures`] and its model twin, and the
/// neighbourhoods it used.
fn normals_and_curvatures_pass(
    cloud: &PointCloud,
    normal_opts: &NormalOptions,
    curvature_opts: &CurvatureOptions,
    keep: Keep,
) -> Result<(PassOut, ResolvedNeighborhood, ResolvedNeighborhood), Error> {
    let orient = resolve_orientation_for(cloud, normal_opts.orientation)?;
    let tree = KdTree::new(cloud.positions());
    let spacing = std::cell::OnceCell::new();
    let spacing_of = || *spacing.get_or_init(|| point_spacing_with(&tree, cloud.positions()));
    let nn = resolve(
        normal_opts.neighborhood,
        AUTO_NORMAL_K,
        3,
        "normal",
        spacing_of,
    )?;
    let nc = resolve(
        curvature_opts.neighborhood,
        AUTO_CURVATURE_K,
        6,
        "curvature",
        spacing_of,
    )?;
    let spec = PassSpec {
        keep,
        normals: Some((nn, orient)),
        curvatures: Some(nc),
    };
    Ok((surface_pass(cloud.positions(), &tree, &spec, None), nn, nc))
}

/// What a [`surface_pass`] keeps besides the normals and curvatures.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Keep {
    /// What the reports need: per-point radii, variations, residuals, stability samples.
    Report,
    /// Each point's [`MODEL_NEIGHBORS`] nearest others (when the neighbourhoods are counts of
    /// at least that many), for the registration's model; no report.
    Graph,
}

/// What a [`surface_pass`] computes.
pub(crate) struct PassSpec {
    /// Estimate normals from this neighbourhood, oriented so.
    pub normals: Option<(ResolvedNeighborhood, Orient)>,
    /// Fit curvatures on this neighbourhood (with the estimated normals, or the given ones).
    pub curvatures: Option<ResolvedNeighborhood>,
    /// What else to keep.
    pub keep: Keep,
}

/// Per-point results of a [`surface_pass`], in the cloud's order. The report's inputs (radii,
/// variations, residuals, flags, samples) are empty unless the pass kept them
/// ([`Keep::Report`]).
pub(crate) struct PassOut {
    pub normals: Vec<Vec3>,
    normal_radius: Vec<f32>,
    variation: Vec<f32>,
    normal_ok: Vec<bool>,
    pub curvatures: Vec<Curvature>,
    curv_radius: Vec<f32>,
    residual: Vec<f32>,
    curv_ok: Vec<bool>,
    /// The curvature neighbourhoods of an evenly strided sample of points (point, neighbours),
    /// kept for [`CurvatureReport::stability`] so that the report needs no second search.
    samples: Vec<(usize, Vec<u32>)>,
    /// Each point's [`MODEL_NEIGHBORS`] nearest other points, nearest first, if
    /// [`Keep::Graph`] asked for them and the neighbourhoods held them.
    pub graph: Option<Vec<[u32; MODEL_NEIGHBORS]>>,
}

impl PassOut {
    /// Puts the normals (if the pass estimated them), the curvatures (if `curvatures`) and the
    /// neighbour graph (or none) on `cloud`.
    pub(crate) fn store(self, cloud: &mut PointCloud, curvatures: bool) -> Result<(), Error> {
        if !self.normals.is_empty() {
            cloud.set_curvatures(None)?;
            cloud.set_normals(Some(self.normals))?;
        }
        if curvatures {
            cloud.set_curvatures(Some(self.curvatures))?;
        }
        cloud.neighbors = NeighborCache(self.graph.map(Arc::new));
        Ok(())
    }
}

/// The [`MODEL_NEIGHBORS`] nearest points other than `i` in `nb` (the nearest `nb.len()` points,
/// nearest first), in that order with ties to the lower index; `None` if `nb` has too few.
fn nearest_others(i: usize, nb: &[Neighbor]) -> Option<[u32; MODEL_NEIGHBORS]> {
    // The least keys (distance bits, index) kept sorted by insertion; non-negative f32
    // distances order as their bit patterns. `nb` is nearest first, so no point beyond the
    // distance of its (MODEL_NEIGHBORS + 1)-th entry can be among the nearest others: the scan
    // stops there (ties at that distance included, so the tie rule still decides).
    let cutoff = nb.get(MODEL_NEIGHBORS).map_or(f32::INFINITY, |b| b.dist2);
    let mut top = [u64::MAX; MODEL_NEIGHBORS];
    let mut n = 0;
    for b in nb
        .iter()
        .take_while(|b| b.dist2 <= cutoff)
        .filter(|b| b.index != i)
    {
        let key = (b.dist2.to_bits() as u64) << 32 | b.index as u64;
        if key >= top[MODEL_NEIGHBORS - 1] {
            continue;
        }
        let mut j = MODEL_NEIGHBORS - 1;
        while j > 0 && top[j - 1] > key {
            top[j] = top[j - 1];
            j -= 1;
        }
        top[j] = key;
        n += 1;
    }
    (n >= MODEL_NEIGHBORS).then(|| top.map(|k| k as u32))
}

#[derive(Clone, Copy, Default)]
struct PointOut {
    normal: Vec3,
    normal_radius: f32,
    variation: f32,
    normal_ok: bool,
    curv: Curvature,
    curv_radius: f32,
    residual: f32,
    curv_ok: bool,
    graph: Option<[u32; MODEL_NEIGHBORS]>,
}

fn query(tree: &KdTree, p: Vec3, nb: ResolvedNeighborhood) -> Vec<Neighbor> {
    let mut v = Vec::new();
    query_into(tree, p, nb, &mut v);
    v
}

fn query_into(tree: &KdTree, p: Vec3, nb: ResolvedNeighborhood, out: &mut Vec<Neighbor>) {
    match nb {
        ResolvedNeighborhood::Knn(k) => tree.knn_into(p, k, out),
        ResolvedNeighborhood::Radius(r) => *out = tree.within_radius(p, r),
    }
}

/// The part of a neighbour list (nearest first) that `nb` selects.
fn prefix(all: &[Neighbor], nb: ResolvedNeighborhood) -> &[Neighbor] {
    match nb {
        ResolvedNeighborhood::Knn(k) => &all[..k.min(all.len())],
        ResolvedNeighborhood::Radius(r) => &all[..all.partition_point(|b| b.dist2 <= r * r)],
    }
}

/// One search covering both neighbourhoods, if they are of the same kind.
fn shared(a: ResolvedNeighborhood, b: ResolvedNeighborhood) -> Option<ResolvedNeighborhood> {
    use ResolvedNeighborhood::*;
    match (a, b) {
        (Knn(x), Knn(y)) => Some(Knn(x.max(y))),
        (Radius(x), Radius(y)) => Some(Radius(x.max(y))),
        _ => None,
    }
}

/// Runs the per-point estimation. Points are visited in the tree's leaf order (consecutive
/// queries touch the same leaves and positions, which keeps them in cache on an unsorted scan)
/// and the results are put back in the cloud's order. Every point's result
/// depends only on its own neighbourhood, so the output does not depend on the thread count.
pub(crate) fn surface_pass(
    pts: &[Vec3],
    tree: &KdTree,
    spec: &PassSpec,
    given: Option<&[Vec3]>,
) -> PassOut {
    let n = pts.len();
    let order: Vec<usize> = tree.leaf_order().collect();
    let common = match (spec.normals, spec.curvatures) {
        (Some((a, _)), Some(b)) => shared(a, b),
        (Some((a, _)), None) => Some(a),
        (None, Some(b)) => Some(b),
        (None, None) => None,
    };
    let stride = n.div_ceil(STABILITY_SAMPLES).max(1);
    let report = spec.keep == Keep::Report;
    // The report's curvature neighbourhoods of every `stride`-th point, in whatever order the
    // tasks finish; sorted by point below, so the report does not depend on it.
    let samples = std::sync::Mutex::new(Vec::new());
    let work = |i: usize, all: Option<&[Neighbor]>| -> PointOut {
        let p = pts[i];
        let mut o = PointOut::default();
        let mut normal = given.map(|g| g[i].as_dvec3());
        if let Some((nn, orient)) = spec.normals {
            let own;
            let nb = match all {
                Some(v) => prefix(v, nn),
                None => {
                    own = query(tree, p, nn);
                    &own[..]
                }
            };
            o.normal_radius = nb.last().map_or(0.0, |b| b.dist2.sqrt());
            if spec.keep == Keep::Graph && matches!(nn, ResolvedNeighborhood::Knn(_)) {
                o.graph = nearest_others(i, nb);
            }
            match pca_normal(pts, p, nb) {
                Some((nrm, var)) => {
                    let nrm = orient.apply(p, nrm);
                    o.normal = nrm.as_vec3();
                    o.variation = var as f32;
                    o.normal_ok = true;
                    // Curvatures use the stored (f32) normal, so that this combined pass
                    // and two separate passes agree (to the order of summation).
                    normal = Some(o.normal.as_dvec3());
                }
                None => {
                    o.normal = orient.fallback(p);
                    normal = None;
                }
            }
        }
        if let Some(nc) = spec.curvatures {
            let own;
            let nb = match all {
                Some(v) => prefix(v, nc),
                None => {
                    own = query(tree, p, nc);
                    &own[..]
                }
            };
            o.curv_radius = nb.last().map_or(0.0, |b| b.dist2.sqrt());
            if report && i % stride == 0 {
                let nb: Vec<u32> = nb.iter().map(|b| b.index as u32).collect();
                // A poisoned lock means another point's work panicked, which the pass
                // propagates anyway.
                samples
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push((i, nb));
            }
            let nrm = normal.and_then(|v| v.try_normalize());
            match nrm.and_then(|nrm| fit_quadric(pts, p, nrm, nb)) {
                Some((c, res)) => {
                    o.curv = c;
                    o.residual = res as f32;
                    o.curv_ok = true;
                }
                None => o.curv = flat_frame(nrm.unwrap_or(DVec3::Z)),
            }
        }
        o
    };
    let results: Vec<PointOut> = match common {
        // The common case (counts): all-points k-NN, batched per tree leaf.
        Some(ResolvedNeighborhood::Knn(k)) => tree.self_knn_map(k, |i, nb| work(i, Some(nb))),
        _ => order
            .par_iter()
            .with_min_len(256)
            .map_init(Vec::new, |buf, &i| {
                let all = common.map(|q| {
                    query_into(tree, pts[i], q, buf);
                    &buf[..]
                });
                work(i, all)
            })
            .collect(),
    };
    // Back into the cloud's order, straight into the arrays the caller keeps (the report's
    // inputs only when asked for: they would be a megabyte of fresh memory, whose page faults
    // cost more than filling it).
    let with = |on: bool| if on { n } else { 0 };
    let mut out = PassOut {
        normals: vec![Vec3::ZERO; with(spec.normals.is_some())],
        normal_radius: vec![0.0; with(report && spec.normals.is_some())],
        variation: vec![0.0; with(report && spec.normals.is_some())],
        normal_ok: vec![false; with(report && spec.normals.is_some())],
        curvatures: vec![Curvature::default(); with(spec.curvatures.is_some())],
        curv_radius: vec![0.0; with(report && spec.curvatures.is_some())],
        residual: vec![0.0; with(report && spec.curvatures.is_some())],
        curv_ok: vec![false; with(report && spec.curvatures.is_some())],
        samples: Vec::new(),
        graph: (spec.keep == Keep::Graph).then(|| vec![[0u32; MODEL_NEIGHBORS]; n]),
    };
    let mut graph_complete = true;
    for (&i, o) in order.iter().zip(results) {
        if let Some(v) = out.normals.get_mut(i) {
            *v = o.normal;
        }
        if let Some(v) = out.curvatures.get_mut(i) {
            *v = o.curv;
        }
        if report {
            if spec.normals.is_some() {
                out.normal_radius[i] = o.normal_radius;
                out.variation[i] = o.variation;
                out.normal_ok[i] = o.normal_ok;
            }
            if spec.curvatures.is_some() {
                out.curv_radius[i] = o.curv_radius;
                out.residual[i] = o.residual;
                out.curv_ok[i] = o.curv_ok;
            }
        }
        if let Some(g) = out.graph.as_mut() {
            match o.graph {
                Some(row) => g[i] = row,
                None => graph_complete = false,
            }
        }
    }
    if !graph_complete {
        out.graph = None;
    }
    out.samples = samples.into_inner().unwrap_or_else(|e| e.into_inner());
    out.samples.sort_unstable_by_key(|s| s.0);
    out
}

fn bounds_diagonal(pts: &[Vec3]) -> f32 {
    let Some(first) = pts.first() else {
        return 0.0;
    };
    let (lo, hi) = pts
        .iter()
        .fold((*first, *first), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
    (hi - lo).length()
}

/// Median of the values whose flag is set (0 if none).
fn median_where(v: &[f32], ok: &[bool]) -> f32 {
    let mut w: Vec<f32> = v
        .iter()
        .zip(ok)
        .filter(|(_, &k)| k)
        .map(|(x, _)| *x)
        .collect();
    median(&mut w)
}

fn median(w: &mut [f32]) -> f32 {
    if w.is_empty() {
        return 0.0;
    }
    let mid = w.len() / 2;
    *w.select_nth_unstable_by(mid, f32::total_cmp).1
}

impl PassOut {
    pub(crate) fn normal_report(&self, nb: ResolvedNeighborhood) -> NormalReport {
        let all = vec![true; self.normal_radius.len()];
        NormalReport {
            neighborhood: nb,
            median_radius: median_where(&self.normal_radius, &all),
            median_surface_variation: median_where(&self.variation, &self.normal_ok),
            degenerate: self.normal_ok.iter().filter(|&&k| !k).count(),
        }
    }

    pub(crate) fn curvature_report(
        &self,
        pts: &[Vec3],
        nb: ResolvedNeighborhood,
    ) -> CurvatureReport {
        let ok = &self.curv_ok;
        let abs1: Vec<f32> = self.curvatures.iter().map(|c| c.k1.abs()).collect();
        let abs2: Vec<f32> = self.curvatures.iter().map(|c| c.k2.abs()).collect();
        let (m1, m2) = (median_where(&abs1, ok), median_where(&abs2, ok));
        let all = vec![true; ok.len()];
        let mut dev: Vec<f32> = self
            .samples
            .par_iter()
            .filter(|(i, _)| ok[*i])
            .filter_map(|(i, nbrs)| {
                let i = *i;
                let (mut a, mut b): (Vec<f32>, Vec<f32>) = nbrs
                    .iter()
                    .map(|&x| x as usize)
                    .filter(|&x| x != i && ok[x])
                    .map(|x| (self.curvatures[x].k1, self.curvatures[x].k2))
                    .unzip();
                if a.len() < 2 {
                    return None;
                }
                let c = self.curvatures[i];
                Some(((c.k1 - median(&mut a)).abs() + (c.k2 - median(&mut b)).abs()) / 2.0)
            })
            .collect();
        let samples = dev.len();
        let md = median(&mut dev);
        let extent = bounds_diagonal(pts);
        let floor = if extent > 0.0 { 1.0 / extent } else { 1.0 };
        CurvatureReport {
            neighborhood: nb,
            median_radius: median_where(&self.curv_radius, &all),
            median_abs_k1: m1,
            median_abs_k2: m2,
            median_residual_rms: median_where(&self.residual, ok),
            median_deviation: md,
            stability: md / ((m1 + m2) / 2.0 + floor),
            stability_samples: samples,
            degenerate: ok.iter().filter(|&&k| !k).count(),
        }
    }
}

/// The right-handed tangent frame (t1, t2 = n × t1) of a unit normal, chosen deterministically.
fn tangent_frame(n: DVec3) -> (DVec3, DVec3) {
    let t1 = n.any_orthonormal_vector();
    (t1, n.cross(t1))
}

/// Zero curvatures in some tangent frame of `n` (for points whose fit failed).
fn flat_frame(n: DVec3) -> Curvature {
    let (t1, t2) = tangent_frame(n);
    Curvature {
        k1: 0.0,
        k2: 0.0,
        e1: t1.as_vec3().to_array(),
        e2: t2.as_vec3().to_array(),
    }
}

/// Fits h(u, v) = a u² + b uv + c v² + d u + e v + f to the neighbourhood of `p` in the frame of
/// the unit normal `n`; returns the curvature frame and the RMS height residual, or `None` if
/// the neighbourhood has fewer than 6 points or does not determine the quadric.
fn fit_quadric(pts: &[Vec3], p: Vec3, n: DVec3, nb: &[Neighbor]) -> Option<(Curvature, f64)> {
    let m = nb.len();
    if m < 6 {
        return None;
    }
    let rho = nb.iter().map(|b| b.dist2).fold(0.0f32, f32::max).sqrt() as f64;
    if rho.is_nan() || rho <= 0.0 {
        return None;
    }
    // Coordinates scaled by 1/ρ: the normal equations then have entries of order one whatever
    // the units, which keeps the 6x6 solve well conditioned.
    let s = 1.0 / rho;
    let (t1, t2) = tangent_frame(n);
    // One pass over the neighbours: the normal equations need only the moments of (u, v) up to
    // degree 4 and of h times the basis; the residual follows from them at the solution
    // (|r|² = Σh² - xᵀAᵀh). Four neighbours at a time, one per lane of a `Vec4` (SIMD on every
    // target glam vectorises): the 21 running moments of a scalar loop spilled out of the
    // registers and took about three times the instructions. The lanes hold f32 sums of at
    // most a quarter of the neighbours each, in coordinates scaled by 1/ρ (entries of order
    // one); they are added in f64, and the solve is f64.
    let (t1f, t2f, nf) = ((t1 * s).as_vec3(), (t2 * s).as_vec3(), (n * s).as_vec3());
    let mut acc = [Vec4::ZERO; 21];
    for chunk in nb.chunks(4) {
        let [dx, dy, dz] = offset_lanes(pts, p, chunk);
        let u = dx * t1f.x + dy * t1f.y + dz * t1f.z;
        let v = dx * t2f.x + dy * t2f.y + dz * t2f.z;
        let h = dx * nf.x + dy * nf.y + dz * nf.z;
        let (uu, vv, w) = (u * u, v * v, u * v);
        // Written out: an iterator over a temporary array of the 21 terms cost as much again.
        acc[0] += uu * uu;
        acc[1] += uu * w;
        acc[2] += uu * vv;
        acc[3] += w * vv;
        acc[4] += vv * vv;
        acc[5] += uu * u;
        acc[6] += uu * v;
        acc[7] += u * vv;
        acc[8] += vv * v;
        acc[9] += uu;
        acc[10] += w;
        acc[11] += vv;
        acc[12] += u;
        acc[13] += v;
        acc[14] += uu * h;
        acc[15] += w * h;
        acc[16] += vv * h;
        acc[17] += u * h;
        acc[18] += v * h;
        acc[19] += h;
        acc[20] += h * h;
    }
    let mo = acc.map(lane_sum);
    let [u4, u3v, u2v2, uv3, v4, u3, u2v, uv2, v3, u2, uv, v2, su, sv, ..] = mo;
    let atb = [mo[14], mo[15], mo[16], mo[17], mo[18], mo[19]];
    let hh = mo[20];
    // Basis (u², uv, v², u, v, 1): upper triangle of AᵀA.
    let mf = m as f64;
    let ata = [
        [u4, u3v, u2v2, u3, u2v, u2],
        [0.0, u2v2, uv3, u2v, uv2, uv],
        [0.0, 0.0, v4, uv2, v3, v2],
        [0.0, 0.0, 0.0, u2, uv, su],
        [0.0, 0.0, 0.0, 0.0, v2, sv],
        [0.0, 0.0, 0.0, 0.0, 0.0, mf],
    ];
    let x = solve_spd6(ata, atb)?;
    let ss = (hh - (0..6).map(|j| x[j] * atb[j]).sum::<f64>()).max(0.0);
    let residual = (ss / m as f64).sqrt() * rho;
    let (a, b, c, d, e) = (x[0] * s, x[1] * s, x[2] * s, x[3], x[4]);
    // Shape operator S = I⁻¹ II of the graph at (0, 0), in the (x_u, x_v) basis.
    let (ee, ff, gg) = (1.0 + d * d, d * e, 1.0 + e * e);
    let w = (1.0 + d * d + e * e).sqrt();
    let (l, mm, nn) = (2.0 * a / w, b / w, 2.0 * c / w);
    let det_i = ee * gg - ff * ff;
    let s11 = (gg * l - ff * mm) / det_i;
    let s12 = (gg * mm - ff * nn) / det_i;
    let s21 = (ee * mm - ff * l) / det_i;
    let s22 = (ee * nn - ff * mm) / det_i;
    let half_tr = (s11 + s22) / 2.0;
    let disc = (half_tr * half_tr - (s11 * s22 - s12 * s21))
        .max(0.0)
        .sqrt();
    let (k1, k2) = (half_tr + disc, half_tr - disc);
    // Eigenvector of k1 from whichever row of S - k1 I is better conditioned.
    let va = (s12, k1 - s11);
    let vb = (k1 - s22, s21);
    let v = if va.0 * va.0 + va.1 * va.1 >= vb.0 * vb.0 + vb.1 * vb.1 {
        va
    } else {
        vb
    };
    // x_u = t1 + d n, x_v = t2 + e n; projected onto the plane orthogonal to n.
    let e1 = (t1 * v.0 + t2 * v.1).try_normalize().unwrap_or(t1);
    let e2 = n.cross(e1);
    if !(k1.is_finite() && k2.is_finite()) {
        return None;
    }
    let curv = Curvature {
        k1: k1 as f32,
        k2: k2 as f32,
        e1: e1.as_vec3().to_array(),
        e2: e2.as_vec3().to_array(),
    };
    Some((curv, residual))
}

/// Solves A x = b for a symmetric positive definite 6x6 A (upper triangle given) by Cholesky;
/// `None` if A is (numerically) singular.
// Index loops mirror the textbook recurrences, which iterator chains would obscure.
#[allow(clippy::needless_range_loop)]
fn solve_spd6(a: [[f64; 6]; 6], b: [f64; 6]) -> Option<[f64; 6]> {
    let mut l = [[0.0f64; 6]; 6];
    let max_diag = (0..6).map(|i| a[i][i]).fold(0.0, f64::max);
    for j in 0..6 {
        let mut d = a[j][j];
        for k in 0..j {
            d -= l[j][k] * l[j][k];
        }
        if d.is_nan() || d <= 1e-12 * max_diag {
            return None;
        }
        let dj = d.sqrt();
        l[j][j] = dj;
        for i in j + 1..6 {
            let mut v = a[j][i];
            for k in 0..j {
                v -= l[i][k] * l[j][k];
            }
            l[i][j] = v / dj;
        }
    }
    let mut y = [0.0f64; 6];
    for i in 0..6 {
        let mut v = b[i];
        for k in 0..i {
            v -= l[i][k] * y[k];
        }
        y[i] = v / l[i][i];
    }
    let mut x = [0.0f64; 6];
    for i in (0..6).rev() {
        let mut v = y[i];
        for k in i + 1..6 {
            v -= l[k][i] * x[k];
        }
        x[i] = v / l[i][i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn cholesky_solves_a_known_system() {
        // A = Mᵀ M for a fixed well-conditioned M; check A x = b.
        let mut a = [[0.0; 6]; 6];
        for i in 0..6 {
            for j in 0..6 {
                a[i][j] = (0..6)
                    .map(|k| ((k * 7 + i * 3) % 5) as f64 * ((k * 7 + j * 3) % 5) as f64)
                    .sum::<f64>()
                    + if i == j { 1.0 } else { 0.0 };
            }
        }
        let b = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let x = solve_spd6(a, b).unwrap();
        for i in 0..6 {
            let r: f64 = (0..6).map(|j| a[i][j] * x[j]).sum();
            assert!((r - b[i]).abs() < 1e-9, "{r} vs {}", b[i]);
        }
        let mut sing = [[0.0; 6]; 6];
        sing[0][0] = 1.0;
        assert!(solve_spd6(sing, b).is_none());
    }
}
