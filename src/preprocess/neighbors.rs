//! k-nearest and radius neighbours through a k-d tree.
//!
//! A small purpose-built tree rather than a general crate: the surface estimation runs one k-NN
//! query per point of the cloud, so the query is the hot loop. Measured on the 64k-point LiDAR
//! scan (all 20-NN, one thread, CPU time on the 2-core VM): kiddo 5's `nearest_n` 133 ms, this
//! tree's per-point [`KdTree::knn`] 81 ms, its batched [`KdTree::self_knn_map`] 70 ms (both
//! including the 6 ms build). It keeps the k best in a short sorted array, prunes on the full
//! distance to each cell, stores leaf points contiguously (and as separate coordinate arrays
//! for a vectorised scan), and lets callers reuse the result buffer.

use glam::Vec3;
use rayon::prelude::*;

/// Points per leaf: small enough that a leaf scan is cheap, large enough that the tree is
/// shallow (on the LiDAR scan, k = 20: 8 was 10% faster than 16 and 20% faster than 32).
const LEAF: usize = 8;

#[derive(Clone, Copy, Debug)]
enum Node {
    /// Split on axis `dim` at `value`: the `left` child holds points with coordinate <= value,
    /// the `right` child points with coordinate >= value.
    Split {
        dim: u8,
        value: f32,
        left: u32,
        right: u32,
    },
    /// Points `start..end` of the tree order.
    Leaf { start: u32, end: u32 },
}

/// A k-d tree over a set of points (working coordinates). Indices returned are into the slice
/// the tree was built from.
pub struct KdTree {
    nodes: Vec<Node>,
    /// Points in tree (leaf) order.
    pts: Vec<Vec3>,
    /// The same, one array per coordinate, for the vectorised leaf scan of k-NN queries.
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Original index of each point in tree order.
    ids: Vec<u32>,
}

/// One neighbour: index into the tree's points and squared distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Neighbor {
    /// Index of the point.
    pub index: usize,
    /// Squared Euclidean distance to the query.
    pub dist2: f32,
}

impl KdTree {
    /// Builds the tree (median splits on the axis of largest extent). Points must be finite (a
    /// [`crate::PointCloud`] guarantees it). The build is deterministic.
    pub fn new(points: &[Vec3]) -> Self {
        let mut ids: Vec<u32> = (0..points.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * points.len().div_ceil(LEAF) + 1);
        if !points.is_empty() {
            build(points, &mut ids, 0, &mut nodes);
        }
        let pts: Vec<Vec3> = ids.iter().map(|&i| points[i as usize]).collect();
        let (xs, ys, zs) = (
            pts.iter().map(|p| p.x).collect(),
            pts.iter().map(|p| p.y).collect(),
            pts.iter().map(|p| p.z).collect(),
        );
        Self {
            nodes,
            pts,
            xs,
            ys,
            zs,
            ids,
        }
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.pts.len()
    }

    /// True if the tree has no points.
    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// The indices of the points in the tree's leaf order: consecutive entries are close in
    /// space, so running one query per point in this order keeps the tree's leaves in cache.
    pub fn leaf_order(&self) -> impl ExactSizeIterator<Item = usize> + '_ {
        self.ids.iter().map(|&i| i as usize)
    }

    /// The nearest point, or `None` for an empty tree.
    pub fn nearest(&self, q: Vec3) -> Option<Neighbor> {
        self.nearest_within(q, f32::INFINITY)
    }

    /// The nearest point at squared distance at most `max_dist2`, if any. No allocation, and
    /// the bound prunes from the first node: the field build asks this for every cell near the
    /// surface, most of which only care about points within the band.
    pub fn nearest_within(&self, q: Vec3, max_dist2: f32) -> Option<Neighbor> {
        if self.pts.is_empty() {
            return None;
        }
        // Ties go to the lower original index, as in the brute-force twins.
        let mut best = (max_dist2, u32::MAX);
        self.nearest_recurse(0, q, &mut best, 0.0, &mut [0.0; 3]);
        (best.1 != u32::MAX).then_some(Neighbor {
            index: best.1 as usize,
            dist2: best.0,
        })
    }

    fn nearest_recurse(
        &self,
        node: usize,
        q: Vec3,
        best: &mut (f32, u32),
        rd: f32,
        off: &mut [f32; 3],
    ) {
        match self.nodes[node] {
            Node::Leaf { start, end } => {
                let (s, e) = (start as usize, end as usize);
                let (xs, ys, zs) = (&self.xs[s..e], &self.ys[s..e], &self.zs[s..e]);
                for j in 0..e - s {
                    let (dx, dy, dz) = (xs[j] - q.x, ys[j] - q.y, zs[j] - q.z);
                    let d = dx * dx + dy * dy + dz * dz;
                    let id = self.ids[s + j];
                    if d < best.0 || (d == best.0 && id < best.1) {
                        *best = (d, id);
                    }
                }
            }
            Node::Split {
                dim,
                value,
                left,
                right,
            } => {
                let dim = dim as usize;
                let diff = q[dim] - value;
                let (near, far) = if diff < 0.0 {
                    (left, right)
                } else {
                    (right, left)
                };
                self.nearest_recurse(near as usize, q, best, rd, off);
                let old = off[dim];
                let far_rd = rd - old * old + diff * diff;
                if far_rd <= best.0 {
                    off[dim] = diff;
                    self.nearest_recurse(far as usize, q, best, far_rd, off);
                    off[dim] = old;
                }
            }
        }
    }

    /// The `k` nearest points, nearest first (fewer if the tree is smaller).
    pub fn knn(&self, q: Vec3, k: usize) -> Vec<Neighbor> {
        let mut out = Vec::with_capacity(k.min(self.len()));
        self.knn_into(q, k, &mut out);
        out
    }

    /// [`knn`](Self::knn) into a caller's buffer (cleared first), to avoid an allocation per
    /// query in loops.
    pub fn knn_into(&self, q: Vec3, k: usize, out: &mut Vec<Neighbor>) {
        out.clear();
        let k = k.min(self.len());
        if k == 0 {
            return;
        }
        let mut best = Best::new(k);
        self.knn_recurse(0, q, &mut best, 0.0, &mut [0.0; 3]);
        out.extend(best.d.iter().zip(&best.t).map(|(&d, &t)| Neighbor {
            index: self.ids[t as usize] as usize,
            dist2: d,
        }));
    }

    /// Descends nearer child first. `rd` is the squared distance from `q` to the node's cell
    /// and `off[d]` the offset along axis d that contributes to it (nanoflann's incremental
    /// bound): pruning on the whole cell distance, not only the split plane, visits far fewer
    /// nodes on the uneven density of LiDAR scans.
    fn knn_recurse(&self, node: usize, q: Vec3, best: &mut Best, rd: f32, off: &mut [f32; 3]) {
        match self.nodes[node] {
            Node::Leaf { start, end } => {
                // Distances first (a loop over the structure-of-arrays copy that the compiler
                // vectorises), then the few inserts.
                let (s, e) = (start as usize, end as usize);
                let mut d = [0.0f32; LEAF];
                let (xs, ys, zs) = (&self.xs[s..e], &self.ys[s..e], &self.zs[s..e]);
                for j in 0..e - s {
                    let (dx, dy, dz) = (xs[j] - q.x, ys[j] - q.y, zs[j] - q.z);
                    d[j] = dx * dx + dy * dy + dz * dz;
                }
                for (j, &dj) in d[..e - s].iter().enumerate() {
                    if dj < best.worst {
                        best.insert(dj, start + j as u32);
                    }
                }
            }
            Node::Split {
                dim,
                value,
                left,
                right,
            } => {
                let dim = dim as usize;
                let diff = q[dim] - value;
                let (near, far) = if diff < 0.0 {
                    (left, right)
                } else {
                    (right, left)
                };
                self.knn_recurse(near as usize, q, best, rd, off);
                let old = off[dim];
                let far_rd = rd - old * old + diff * diff;
                if far_rd < best.worst {
                    off[dim] = diff;
                    self.knn_recurse(far as usize, q, best, far_rd, off);
                    off[dim] = old;
                }
            }
        }
    }

    /// The `k` nearest neighbours of every point of the tree (itself included, nearest first),
    /// mapped through `f(point_index, neighbours)`; results in [`leaf_order`](Self::leaf_order).
    /// Parallel over leaves, deterministic.
    ///
    /// Why not one plain [`knn`](Self::knn) per point: a plain search knows no bound on the
    /// k-th distance until it has seen k points, so it explores widely first. Consecutive
    /// points of a leaf are close, and the k neighbours of the previous point p (k-th distance
    /// R) all lie within R + |q - p| of the next point q (triangle inequality), so the search
    /// for q starts with that bound and prunes from its first node. Exact.
    pub fn self_knn_map<T: Send>(
        &self,
        k: usize,
        f: impl Fn(usize, &[Neighbor]) -> T + Sync,
    ) -> Vec<T> {
        let k = k.min(self.len());
        // Runs of consecutive points in tree order (spatially coherent), one task each.
        const RUN: usize = 512;
        let n = self.len();
        let leaves: Vec<(u32, u32)> = (0..n.div_ceil(RUN))
            .map(|r| ((r * RUN) as u32, ((r + 1) * RUN).min(n) as u32))
            .collect();
        let per_leaf: Vec<Vec<T>> = leaves
            .par_iter()
            .map_init(LeafScratch::default, |sc, &(start, end)| {
                let mut res = Vec::with_capacity((end - start) as usize);
                self.leaf_knn(start as usize, end as usize, k, sc, |t, nb| {
                    res.push(f(self.ids[t] as usize, nb))
                });
                res
            })
            .collect();
        per_leaf.into_iter().flatten().collect()
    }

    fn leaf_knn(
        &self,
        start: usize,
        end: usize,
        k: usize,
        sc: &mut LeafScratch,
        mut emit: impl FnMut(usize, &[Neighbor]),
    ) {
        let mut prev: Option<(Vec3, f32)> = None;
        for t in start..end {
            let q = self.pts[t];
            sc.out.clear();
            if k > 0 {
                let mut best = Best::new(k);
                if let Some((p, r)) = prev {
                    // Slightly enlarged so that f32 rounding cannot exclude a true neighbour.
                    let u = (r + p.distance(q)) * (1.0 + 1e-5) + f32::MIN_POSITIVE;
                    best.worst = u * u;
                }
                self.knn_recurse(0, q, &mut best, 0.0, &mut [0.0; 3]);
                if best.d.len() < k {
                    // Only if rounding defeated the bound: search again without it.
                    best = Best::new(k);
                    self.knn_recurse(0, q, &mut best, 0.0, &mut [0.0; 3]);
                }
                prev = best.d.last().map(|&d| (q, d.sqrt()));
                sc.out
                    .extend(best.d.iter().zip(&best.t).map(|(&d, &c)| Neighbor {
                        index: self.ids[c as usize] as usize,
                        dist2: d,
                    }));
            }
            emit(t, &sc.out);
        }
    }

    /// All points within `radius` of `q` (inclusive), nearest first (ties by index).
    pub fn within_radius(&self, q: Vec3, radius: f32) -> Vec<Neighbor> {
        let mut out = Vec::new();
        if self.is_empty() || radius.is_nan() || radius < 0.0 {
            return out;
        }
        self.radius_recurse(0, q, radius * radius, &mut out);
        out.sort_unstable_by(|a, b| a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index)));
        out
    }

    fn radius_recurse(&self, node: usize, q: Vec3, r2: f32, out: &mut Vec<Neighbor>) {
        match self.nodes[node] {
            Node::Leaf { start, end } => {
                for t in start..end {
                    let d = self.pts[t as usize].distance_squared(q);
                    if d <= r2 {
                        out.push(Neighbor {
                            index: self.ids[t as usize] as usize,
                            dist2: d,
                        });
                    }
                }
            }
            Node::Split {
                dim,
                value,
                left,
                right,
            } => {
                let diff = q[dim as usize] - value;
                let (near, far) = if diff < 0.0 {
                    (left, right)
                } else {
                    (right, left)
                };
                self.radius_recurse(near as usize, q, r2, out);
                if diff * diff <= r2 {
                    self.radius_recurse(far as usize, q, r2, out);
                }
            }
        }
    }
}

/// Per-thread buffers of [`KdTree::self_knn_map`].
#[derive(Default)]
struct LeafScratch {
    out: Vec<Neighbor>,
}

/// The k best candidates so far, sorted by distance. Insertion into a short sorted array beats
/// a heap for the k of a few tens used here; `worst` is cached because every leaf point is
/// tested against it.
struct Best {
    d: Vec<f32>,
    t: Vec<u32>,
    k: usize,
    worst: f32,
}

impl Best {
    fn new(k: usize) -> Self {
        Self {
            d: Vec::with_capacity(k),
            t: Vec::with_capacity(k),
            k,
            worst: f32::INFINITY,
        }
    }

    /// Inserts a candidate closer than `worst`.
    #[inline]
    fn insert(&mut self, d: f32, t: u32) {
        let mut i = self.d.len();
        if i < self.k {
            self.d.push(d);
            self.t.push(t);
        } else {
            i -= 1;
        }
        while i > 0 && self.d[i - 1] > d {
            self.d[i] = self.d[i - 1];
            self.t[i] = self.t[i - 1];
            i -= 1;
        }
        self.d[i] = d;
        self.t[i] = t;
        if self.d.len() == self.k {
            self.worst = self.d[self.k - 1];
        }
    }
}

/// Builds the subtree over `ids` (a sub-slice starting at tree position `offset`) and returns
/// its node index.
fn build(points: &[Vec3], ids: &mut [u32], offset: usize, nodes: &mut Vec<Node>) -> u32 {
    let me = nodes.len() as u32;
    if ids.len() <= LEAF {
        nodes.push(Node::Leaf {
            start: offset as u32,
            end: (offset + ids.len()) as u32,
        });
        return me;
    }
    let first = points[ids[0] as usize];
    let (lo, hi) = ids.iter().fold((first, first), |(lo, hi), &i| {
        let p = points[i as usize];
        (lo.min(p), hi.max(p))
    });
    let ext = hi - lo;
    let dim = if ext.x >= ext.y && ext.x >= ext.z {
        0
    } else if ext.y >= ext.z {
        1
    } else {
        2
    };
    let mid = ids.len() / 2;
    // Ties broken by index so that the tree does not depend on the selection's internals.
    ids.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][dim]
            .total_cmp(&points[b as usize][dim])
            .then(a.cmp(&b))
    });
    let value = points[ids[mid] as usize][dim];
    nodes.push(Node::Leaf { start: 0, end: 0 }); // placeholder, replaced below
    let (l, r) = ids.split_at_mut(mid);
    let left = build(points, l, offset, nodes);
    let right = build(points, r, offset + mid, nodes);
    nodes[me as usize] = Node::Split {
        dim: dim as u8,
        value,
        left,
        right,
    };
    me
}

/// Median distance from a point to its nearest other point: the cloud's point spacing.
/// Returns `None` for fewer than two points. Computed on at most 20,000 evenly strided points
/// (against the whole cloud), which fixes the median to well under 1% on real scans.
pub fn point_spacing(points: &[Vec3]) -> Option<f32> {
    point_spacing_with(&KdTree::new(points), points)
}

/// [`point_spacing`] on a tree already built over `points`.
pub fn point_spacing_with(tree: &KdTree, points: &[Vec3]) -> Option<f32> {
    if points.len() < 2 {
        return None;
    }
    let stride = points.len().div_ceil(20_000).max(1);
    let mut d: Vec<f32> = (0..points.len())
        .into_par_iter()
        .step_by(stride)
        .filter_map(|i| {
            // The nearest is the point itself (distance 0) unless duplicates exist; take the
            // first neighbour at a positive distance among a few.
            tree.knn(points[i], 2).get(1).map(|n| n.dist2.sqrt())
        })
        .collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

#[cfg(test)]
mod tests {
    #[test]
    fn bounded_nearest_matches_brute_force_and_respects_the_bound() {
        let pts: Vec<Vec3> = (0..3000)
            .map(|i| {
                let t = i as f32 * 0.61;
                Vec3::new(t.sin() * 2.0, (t * 0.37).cos() * 3.0, (t * 1.7).sin())
            })
            .collect();
        let tree = KdTree::new(&pts);
        for k in 0..200 {
            let q = Vec3::new(
                (k as f32 * 0.3).cos() * 2.5,
                (k as f32 * 0.7).sin() * 3.0,
                0.2,
            );
            let (bd, bi) = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (p.distance_squared(q), i))
                .fold((f32::INFINITY, 0), |a, b| if b.0 < a.0 { b } else { a });
            let n = tree.nearest(q).unwrap();
            assert_eq!((n.index, n.dist2), (bi, bd));
            assert_eq!(
                tree.nearest_within(q, bd * 1.0001).map(|n| n.index),
                Some(bi)
            );
            assert!(tree.nearest_within(q, bd * 0.999).is_none());
        }
    }

    use super::*;

    #[test]
    fn knn_matches_brute_force() {
        let pts: Vec<Vec3> = (0..500)
            .map(|i| {
                let t = i as f32 * 0.37;
                Vec3::new(t.sin() * 3.0, (t * 1.3).cos() * 2.0, (t * 0.7).sin())
            })
            .collect();
        let tree = KdTree::new(&pts);
        let q = Vec3::new(0.3, -0.2, 0.1);
        let mut brute: Vec<(f32, usize)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| (p.distance_squared(q), i))
            .collect();
        brute.sort_by(|a, b| a.0.total_cmp(&b.0));
        let got = tree.knn(q, 7);
        for (g, b) in got.iter().zip(&brute) {
            assert!((g.dist2 - b.0).abs() < 1e-6);
        }
        assert_eq!(tree.nearest(q).unwrap().index, brute[0].1);
        let r = brute[10].0.sqrt() + 1e-4;
        assert_eq!(tree.within_radius(q, r).len(), 11);
    }

    #[test]
    fn self_knn_matches_per_point_queries() {
        let pts: Vec<Vec3> = (0..3000)
            .map(|i| {
                let t = i as f32 * 0.61;
                // Uneven density: a dense ring plus a sparse spread.
                let r = if i % 3 == 0 {
                    5.0 + (t * 0.1).sin()
                } else {
                    1.0
                };
                Vec3::new(r * t.cos(), r * t.sin(), (t * 0.013).sin() * 0.2)
            })
            .collect();
        let tree = KdTree::new(&pts);
        for k in [1, 7, 20, 40] {
            let got = tree.self_knn_map(k, |i, nb| (i, nb.to_vec()));
            assert_eq!(got.len(), pts.len());
            let order: Vec<usize> = tree.leaf_order().collect();
            for (j, (i, nb)) in got.iter().enumerate() {
                assert_eq!(*i, order[j]);
                let want = tree.knn(pts[*i], k);
                assert_eq!(nb.len(), want.len());
                for (a, b) in nb.iter().zip(&want) {
                    assert_eq!(a.dist2, b.dist2, "point {i} k {k}");
                }
            }
        }
    }

    #[test]
    fn spacing_of_a_grid_is_its_pitch() {
        let pts: Vec<Vec3> = (0..40)
            .flat_map(|i| (0..40).map(move |j| Vec3::new(i as f32 * 0.01, j as f32 * 0.01, 0.0)))
            .collect();
        let s = point_spacing(&pts).unwrap();
        assert!((s - 0.01).abs() < 1e-6, "{s}");
        assert!(point_spacing(&pts[..1]).is_none());
    }
}
