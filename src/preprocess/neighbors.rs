//! k-nearest and radius neighbours through a k-d tree.
//!
//! A small purpose-built tree rather than a general crate: the surface estimation needs the k
//! nearest neighbours of every point of the cloud, so that all-points query is the hot loop,
//! and no crate offers a batched one. Measured on the 64k-point LiDAR scan (all 20-NN, one
//! thread, CPU time on the 2-core VM): kiddo 5's `nearest_n` 133 ms, this tree's per-point
//! [`KdTree::knn`] 81 ms. The batched [`KdTree::self_knn_map`] (one radius search per group of
//! nearby points, then a vectorised distance pass and a selection per point, see there) needs
//! about half the instructions of per-point searches (k = 30: 400 M against 810 M, callgrind).
//! Leaves store their points contiguously and as separate coordinate arrays for vectorised
//! scans; the median splits select on integer keys.

use glam::Vec3;
use rayon::prelude::*;

/// Points per leaf: small enough that a leaf scan is cheap, large enough that the tree is
/// shallow (on the LiDAR scan, k = 20: 8 was 10% faster than 16 and 20% faster than 32).
const LEAF: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq)]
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
            build_parallel(points, &mut ids, 0, &mut nodes);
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
        let mut v = NearestVisit {
            best: (max_dist2, u32::MAX),
        };
        self.visit(0, q, &mut v, 0.0, &mut [0.0; 3]);
        let best = v.best;
        (best.1 != u32::MAX).then_some(Neighbor {
            index: best.1 as usize,
            dist2: best.0,
        })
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
        self.visit(0, q, &mut best, 0.0, &mut [0.0; 3]);
        out.extend(best.keys.iter().map(|&key| {
            let (dist2, t) = unkey(key);
            Neighbor {
                index: self.ids[t] as usize,
                dist2,
            }
        }));
    }

    /// Squared distances from `q` to the points at tree positions `s..e` (one leaf, at most
    /// [`LEAF`]): one loop over the structure-of-arrays copy, which the compiler vectorises.
    #[inline(always)]
    fn leaf_distances(&self, q: Vec3, s: usize, e: usize) -> [f32; LEAF] {
        let mut d = [0.0f32; LEAF];
        let (xs, ys, zs) = (&self.xs[s..e], &self.ys[s..e], &self.zs[s..e]);
        for j in 0..e - s {
            let (dx, dy, dz) = (xs[j] - q.x, ys[j] - q.y, zs[j] - q.z);
            d[j] = dx * dx + dy * dy + dz * dz;
        }
        d
    }

    /// Visits the tree for `v`, nearer child first, skipping subtrees beyond `v.bound()`. `rd`
    /// is the squared distance from `q` to the node's cell and `off[d]` the offset along axis d
    /// that contributes to it (nanoflann's incremental bound): pruning on the whole cell
    /// distance, not only the split plane, visits far fewer nodes on the uneven density of
    /// LiDAR scans. One traversal serves the k-NN, bounded-nearest and radius searches; each
    /// visitor is monomorphised, so its leaf code is inlined as before.
    fn visit<V: Visit>(&self, node: usize, q: Vec3, v: &mut V, rd: f32, off: &mut [f32; 3]) {
        match self.nodes[node] {
            Node::Leaf { start, end } => v.leaf(self, q, start as usize, end as usize),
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
                self.visit(near as usize, q, v, rd, off);
                let old = off[dim];
                let far_rd = rd - old * old + diff * diff;
                // `<=`: a cell at exactly the bound may hold a tie that sorts first.
                if far_rd <= v.bound() {
                    off[dim] = diff;
                    self.visit(far as usize, q, v, far_rd, off);
                    off[dim] = old;
                }
            }
        }
    }

    /// The `k` nearest neighbours of every point of the tree (itself included, nearest first,
    /// ties by tree position), mapped through `f(point_index, neighbours)`; results in
    /// [`leaf_order`](Self::leaf_order). Parallel, deterministic, exact: the neighbour sets
    /// are those of [`knn`](Self::knn) up to the order of equidistant points.
    ///
    /// Why not one [`knn`](Self::knn) per point: each such search walks the tree from the root
    /// and inserts candidates one at a time, about 12,000 instructions per point for k = 30 on
    /// the LiDAR scan. Here the points are taken in groups of up to 8 (`GROUP`) that share a
    /// subtree (so they are close together), and one radius search per group gathers every
    /// point within `R` of the group's centre c into a flat candidate list. For a member q,
    /// every point outside that list is farther than `R - |q - c|` from q, so if q has k
    /// candidates within that distance they are its exact k nearest; they are then found by one
    /// vectorisable distance loop over the list and a selection. `R` is set from the k-th
    /// distances of the previous group (density changes slowly along the tree order), and a
    /// member that the list cannot certify gets its own exact search instead.
    pub fn self_knn_map<T: Send + Default + Clone>(
        &self,
        k: usize,
        f: impl Fn(usize, &[Neighbor]) -> T + Sync,
    ) -> Vec<T> {
        let mut out = vec![T::default(); self.len()];
        self.self_knn_into(k, &mut out, f);
        out
    }

    /// [`Self::self_knn_map`] into `out` (one entry per point, in
    /// [`leaf_order`](Self::leaf_order)): each task writes its own range of `out`, so the results
    /// need no per-task buffers and no second copy (on the LiDAR target they are megabytes of
    /// fresh memory, whose page faults cost more than the copy).
    ///
    /// # Panics
    /// If `out.len()` is not the number of points.
    pub fn self_knn_into<T: Send>(
        &self,
        k: usize,
        out: &mut [T],
        f: impl Fn(usize, &[Neighbor]) -> T + Sync,
    ) {
        assert_eq!(out.len(), self.len(), "one output per point");
        let k = k.min(self.len());
        let mut groups = Vec::new();
        if !self.nodes.is_empty() {
            self.collect_groups(0, &mut groups);
        }
        // A few dozen groups per task, so that each task's first group, which has no previous
        // group to take its radius from, is rare. The groups cover the tree order in order, so
        // a task's groups own one contiguous range of `out`.
        let mut tasks = Vec::with_capacity(groups.len().div_ceil(32));
        let mut rest = out;
        for chunk in groups.chunks(32) {
            let len = (chunk[chunk.len() - 1].1 - chunk[0].0) as usize;
            let (mine, tail) = rest.split_at_mut(len);
            tasks.push((chunk, mine));
            rest = tail;
        }
        tasks
            .into_par_iter()
            .for_each_init(GroupScratch::default, |sc, (chunk, mine)| {
                let base = chunk[0].0 as usize;
                sc.prev_kth = None;
                for &(s, e) in chunk {
                    self.group_knn(s as usize, e as usize, k, sc, |t, nb| {
                        mine[t - base] = f(self.ids[t] as usize, nb)
                    });
                }
            });
    }

    /// The tree-order range of the points under `node`.
    fn node_range(&self, node: usize) -> (u32, u32) {
        let (mut a, mut b) = (node, node);
        let start = loop {
            match self.nodes[a] {
                Node::Leaf { start, .. } => break start,
                Node::Split { left, .. } => a = left as usize,
            }
        };
        let end = loop {
            match self.nodes[b] {
                Node::Leaf { end, .. } => break end,
                Node::Split { right, .. } => b = right as usize,
            }
        };
        (start, end)
    }

    /// The ranges of the largest subtrees of at most [`GROUP`] points, in tree order.
    fn collect_groups(&self, node: usize, out: &mut Vec<(u32, u32)>) {
        let (s, e) = self.node_range(node);
        match self.nodes[node] {
            Node::Split { left, right, .. } if (e - s) as usize > GROUP => {
                self.collect_groups(left as usize, out);
                self.collect_groups(right as usize, out);
            }
            _ => out.push((s, e)),
        }
    }

    /// The k nearest of every point `start..end` (tree order), as in [`Self::self_knn_map`].
    fn group_knn(
        &self,
        start: usize,
        end: usize,
        k: usize,
        sc: &mut GroupScratch,
        mut emit: impl FnMut(usize, &[Neighbor]),
    ) {
        if k == 0 {
            for t in start..end {
                emit(t, &[]);
            }
            return;
        }
        let members = &self.pts[start..end];
        let (lo, hi) = members
            .iter()
            .fold((members[0], members[0]), |(lo, hi), p| {
                (lo.min(*p), hi.max(*p))
            });
        let c = (lo + hi) * 0.5;
        let rho = members
            .iter()
            .map(|p| p.distance_squared(c))
            .fold(0.0f32, f32::max)
            .sqrt();
        let guess = match sc.prev_kth {
            Some(r) => r,
            None => {
                let mut best = Best::new(k);
                self.visit(0, members[0], &mut best, 0.0, &mut [0.0; 3]);
                best.worst_d.sqrt()
            }
        };
        // The margin trades candidates (the list grows with R²) against members left to their
        // own search; 15% keeps those to a few per cent on the LiDAR scan.
        let r = (guess * 1.15 + rho) * (1.0 + 1e-5) + f32::MIN_POSITIVE;
        sc.gather(self, c, r);
        let mut max_kth = 0.0f32;
        let mut prev: Option<(Vec3, f32)> = None;
        for t in start..end {
            let q = self.pts[t];
            // Points outside the list are farther than `cert` from q; shrunk slightly so that
            // rounding in the distances cannot certify a wrong set.
            let cert = (r * (1.0 - 1e-5) - q.distance(c) * (1.0 + 1e-5)).max(0.0);
            // The previous member's k-th distance bounds this one's (triangle inequality), so
            // only candidates within that bound need selecting from.
            let bound = prev.map_or(f32::INFINITY, |(p, rk)| {
                (rk + p.distance(q)) * (1.0 + 1e-5) + f32::MIN_POSITIVE
            });
            let t2 = cert.min(bound);
            let found = sc.select(q, k, t2 * t2);
            if !found {
                // Not certified by the group's list: an exact search of its own (same keys,
                // so the same neighbours a certified list would give), pruned from the start
                // by the triangle-inequality bound (at least k points lie within it).
                let mut best = Best::new(k);
                best.worst_d = bound * bound;
                self.visit(0, q, &mut best, 0.0, &mut [0.0; 3]);
                sc.sorted.clear();
                sc.sorted.extend_from_slice(&best.keys);
            }
            sc.out.clear();
            sc.out.extend(sc.sorted[..k].iter().map(|&key| {
                let (dist2, t) = unkey(key);
                Neighbor {
                    index: self.ids[t] as usize,
                    dist2,
                }
            }));
            max_kth = max_kth.max(sc.out[k - 1].dist2);
            prev = Some((q, sc.out[k - 1].dist2.sqrt()));
            emit(t, &sc.out);
        }
        sc.prev_kth = Some(max_kth.sqrt());
    }

    /// All points within `radius` of `q` (inclusive), nearest first (ties by index).
    pub fn within_radius(&self, q: Vec3, radius: f32) -> Vec<Neighbor> {
        let mut keys = Vec::new();
        self.within_radius_keys(q, radius, &mut keys);
        // Distance bits, then index: the order of (distance, index) for non-negative
        // distances, and an integer sort is about twice as fast as one by comparator.
        keys.sort_unstable();
        keys.into_iter()
            .map(|k| {
                let (dist2, index) = unkey(k);
                Neighbor { index, dist2 }
            })
            .collect()
    }

    /// The points within `radius` of `q` (inclusive) appended to `out` in no particular order,
    /// each as `(squared distance bits << 32) | original index`: sorted, they are nearest first
    /// with ties by index, as [`Self::within_radius`] returns them. For callers that reuse one
    /// buffer over many queries.
    pub fn within_radius_keys(&self, q: Vec3, radius: f32, out: &mut Vec<u64>) {
        if self.is_empty() || radius.is_nan() || radius < 0.0 {
            return;
        }
        let mut v = RadiusVisit {
            r2: radius * radius,
            out,
        };
        self.visit(0, q, &mut v, 0.0, &mut [0.0; 3]);
    }
}

/// Points per group of [`KdTree::self_knn_map`]: larger groups share one radius search among
/// more points but give each member a longer candidate list (on the LiDAR scan, k = 30: 8 took
/// 4% fewer instructions than 16 and 18% fewer than 32, with about 100 candidates per member).
const GROUP: usize = 8;

/// Per-thread buffers of [`KdTree::self_knn_map`]: the candidate list as coordinate arrays
/// (for the vectorised distance loop) and tree positions.
#[derive(Default)]
struct GroupScratch {
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    ts: Vec<u32>,
    dist: Vec<f32>,
    /// Selected candidates as `(dist2 bits << 32) | tree position`: for non-negative floats the
    /// bit pattern orders like the value, so one integer sort orders by distance, then position.
    keys: Vec<u64>,
    /// The selected keys in ascending order.
    sorted: Vec<u64>,
    out: Vec<Neighbor>,
    /// Largest k-th neighbour distance of the previous group of this task.
    prev_kth: Option<f32>,
}

impl GroupScratch {
    /// Replaces the candidate list by every point within `r` of `c`.
    fn gather(&mut self, tree: &KdTree, c: Vec3, r: f32) {
        self.xs.clear();
        self.ys.clear();
        self.zs.clear();
        self.ts.clear();
        tree.visit(
            0,
            c,
            &mut GatherVisit {
                r2: r * r,
                sc: self,
            },
            0.0,
            &mut [0.0; 3],
        );
    }

    /// Puts the candidates nearest to `q` (by distance, then tree position) in `sorted`,
    /// nearest first for at least the first `k` (which the caller takes; the rest are not in
    /// order), considering only those within squared distance `t2`; false if fewer than `k` are.
    fn select(&mut self, q: Vec3, k: usize, t2: f32) -> bool {
        let n = self.ts.len();
        // Distances first, in a loop over the coordinate arrays that the compiler vectorises;
        // then a branchless compaction (about a third of the candidates pass, so a branch
        // would often be mispredicted; an AVX2 compaction of eight at a time saved only 1% of
        // the LiDAR normals). Buffers only grow: no clearing per query.
        if self.dist.len() < n {
            self.dist.resize(n, 0.0);
            self.keys.resize(n + 1, 0);
        }
        let dist = &mut self.dist[..n];
        let (xs, ys, zs, ts) = (&self.xs[..n], &self.ys[..n], &self.zs[..n], &self.ts[..n]);
        for j in 0..n {
            let (dx, dy, dz) = (xs[j] - q.x, ys[j] - q.y, zs[j] - q.z);
            dist[j] = dx * dx + dy * dy + dz * dz;
        }
        let keys = &mut self.keys[..n + 1];
        let mut m = 0;
        for j in 0..n {
            keys[m] = key(dist[j], ts[j]);
            m += (dist[j] <= t2) as usize;
        }
        if m < k {
            return false;
        }
        // The survivors' squared distances are spread roughly evenly over [0, t2] (on a
        // surface, the number of points within a distance grows with its square), so a bucket
        // pass on the squared distance leaves them nearly sorted, and one insertion sort
        // finishes cheaply. This is O(m) with few mispredicted branches: a quickselect
        // (Wirth's) for the k-th took about 10% more time for the normals on the LiDAR pair
        // (19.2 against 17.3 ms), for fewer instructions, and std's selection plus sort about
        // three times the instructions on these few dozen keys. (Placing only the buckets up
        // to the k-th's, without a branch, cost more than it saved.)
        const BUCKETS: usize = 32;
        let scale = if t2 > 0.0 { BUCKETS as f32 / t2 } else { 0.0 };
        // d2 * scale lies in [0, BUCKETS]; adding 2^23 puts its rounded value in the low
        // mantissa bits, cheaper than a saturating float-to-int cast.
        let bucket = |key: u64| {
            let x = unkey(key).0 * scale + 8_388_608.0;
            (x.to_bits() & 0x7f_ffff).min(BUCKETS as u32) as usize
        };
        let mut start = [0u32; BUCKETS + 1];
        for &key in &self.keys[..m] {
            start[bucket(key)] += 1;
        }
        // Exclusive prefix sums, the running total in a register (a loop of `start[b + 1] +=
        // start[b]` waits on a store per bucket); `end` is the first bucket end at or past the
        // k-th survivor.
        let (mut total, mut end) = (0u32, m);
        for s in &mut start {
            let c = *s;
            *s = total;
            total += c;
            if total as usize >= k && end == m {
                end = total as usize;
            }
        }
        self.sorted.resize(m, 0);
        for &key in &self.keys[..m] {
            let b = bucket(key);
            self.sorted[start[b] as usize] = key;
            start[b] += 1;
        }
        // A bucket's keys all precede the next bucket's (the bucket grows with the distance, and
        // equal distances share one), so only the buckets up to the k-th's need sorting.
        // Insertion sort is quadratic: where many keys share the first buckets (thousands of
        // exact duplicates, all at distance 0, as the invalid (0, 0, 0) returns of a raw LiDAR
        // scan are) it would take seconds, so a long run is selected first and only its k
        // nearest sorted (the caller reads no further).
        let run = &mut self.sorted[..end];
        if run.len() <= INSERTION_SORT_MAX {
            insertion_sort(run);
        } else {
            run.select_nth_unstable(k - 1);
            run[..k].sort_unstable();
        }
        true
    }
}

/// What a traversal ([`KdTree::visit`]) does at the leaves, and how far it still looks.
trait Visit {
    /// Squared distance from the query beyond which a subtree is skipped.
    fn bound(&self) -> f32;
    /// Takes the points at tree positions `s..e`.
    fn leaf(&mut self, tree: &KdTree, q: Vec3, s: usize, e: usize);
}

/// The nearest point within a bound; ties go to the lower original index, as in the
/// brute-force twins.
struct NearestVisit {
    best: (f32, u32),
}

impl Visit for NearestVisit {
    #[inline(always)]
    fn bound(&self) -> f32 {
        self.best.0
    }
    #[inline(always)]
    fn leaf(&mut self, t: &KdTree, q: Vec3, s: usize, e: usize) {
        for (j, &d) in t.leaf_distances(q, s, e)[..e - s].iter().enumerate() {
            let id = t.ids[s + j];
            if d < self.best.0 || (d == self.best.0 && id < self.best.1) {
                self.best = (d, id);
            }
        }
    }
}

/// The k nearest, by (distance, tree position).
impl Visit for Best {
    #[inline(always)]
    fn bound(&self) -> f32 {
        self.worst_d
    }
    #[inline(always)]
    fn leaf(&mut self, t: &KdTree, q: Vec3, s: usize, e: usize) {
        // Distances first, then the few inserts.
        for (j, &dj) in t.leaf_distances(q, s, e)[..e - s].iter().enumerate() {
            let kj = key(dj, (s + j) as u32);
            if kj < self.worst {
                self.insert(kj);
            }
        }
    }
}

/// Every point within squared distance `r2`, appended to a group's candidate list.
struct GatherVisit<'a> {
    r2: f32,
    sc: &'a mut GroupScratch,
}

impl Visit for GatherVisit<'_> {
    #[inline(always)]
    fn bound(&self) -> f32 {
        self.r2
    }
    #[inline(always)]
    fn leaf(&mut self, t: &KdTree, q: Vec3, s: usize, e: usize) {
        // Not through `leaf_distances`: testing each distance as it is formed took 2% fewer
        // instructions in the normal estimation, whose group gathers this is.
        let (xs, ys, zs) = (&t.xs[s..e], &t.ys[s..e], &t.zs[s..e]);
        for j in 0..e - s {
            let (dx, dy, dz) = (xs[j] - q.x, ys[j] - q.y, zs[j] - q.z);
            if dx * dx + dy * dy + dz * dz <= self.r2 {
                self.sc.xs.push(xs[j]);
                self.sc.ys.push(ys[j]);
                self.sc.zs.push(zs[j]);
                self.sc.ts.push((s + j) as u32);
            }
        }
    }
}

/// Every point within squared distance `r2`, as a [`key`] of its original index.
struct RadiusVisit<'a> {
    r2: f32,
    out: &'a mut Vec<u64>,
}

impl Visit for RadiusVisit<'_> {
    #[inline(always)]
    fn bound(&self) -> f32 {
        self.r2
    }
    #[inline(always)]
    fn leaf(&mut self, t: &KdTree, q: Vec3, s: usize, e: usize) {
        for (j, &d) in t.leaf_distances(q, s, e)[..e - s].iter().enumerate() {
            if d <= self.r2 {
                self.out.push(key(d, t.ids[s + j]));
            }
        }
    }
}

/// Sorts a nearly sorted short slice in place.
/// Longest run of keys [`GroupScratch::select`] insertion-sorts; longer ones are selected.
const INSERTION_SORT_MAX: usize = 256;

fn insertion_sort(v: &mut [u64]) {
    for i in 1..v.len() {
        let x = v[i];
        let mut j = i;
        while j > 0 && v[j - 1] > x {
            v[j] = v[j - 1];
            j -= 1;
        }
        v[j] = x;
    }
}

/// The k best candidates so far, as ascending [`key`]s (distance, then tree position, so that
/// ties are resolved the same way whatever order the search visits them in). Insertion into a
/// short sorted array beats a heap for the k of a few tens used here; `worst` is cached because
/// every leaf point is tested against it.
struct Best {
    keys: Vec<u64>,
    k: usize,
    /// The k-th key once there are k, else `u64::MAX`.
    worst: u64,
    /// Its squared distance (infinite until there are k), for pruning cells.
    worst_d: f32,
}

/// The sort key of a candidate at squared distance `d2` (non-negative, so its bit pattern
/// orders like its value) and tree position `t`.
#[inline]
fn key(d2: f32, t: u32) -> u64 {
    ((d2.to_bits() as u64) << 32) | t as u64
}

/// The squared distance and tree position of a [`key`].
#[inline]
fn unkey(key: u64) -> (f32, usize) {
    (
        f32::from_bits((key >> 32) as u32),
        (key & 0xffff_ffff) as usize,
    )
}

impl Best {
    fn new(k: usize) -> Self {
        Self {
            keys: Vec::with_capacity(k),
            k,
            worst: u64::MAX,
            worst_d: f32::INFINITY,
        }
    }

    /// Inserts a candidate smaller than `worst`.
    #[inline]
    fn insert(&mut self, key: u64) {
        let mut i = self.keys.len();
        if i < self.k {
            self.keys.push(key);
        } else {
            i -= 1;
        }
        while i > 0 && self.keys[i - 1] > key {
            self.keys[i] = self.keys[i - 1];
            i -= 1;
        }
        self.keys[i] = key;
        if self.keys.len() == self.k {
            self.worst = self.keys[self.k - 1];
            self.worst_d = unkey(self.worst).0;
        }
    }
}

/// Subtrees with more points than this are built with their two halves in parallel.
const PARALLEL_BUILD: usize = 8192;

/// [`build`], with the halves of large subtrees built side by side (`rayon::join`) into their
/// own node lists and then appended in the serial build's preorder (the node, its left subtree,
/// its right subtree), with child indices shifted: the tree is identical to the serial one.
fn build_parallel(points: &[Vec3], ids: &mut [u32], offset: usize, nodes: &mut Vec<Node>) {
    if ids.len() <= PARALLEL_BUILD {
        build(
            points,
            ids,
            offset,
            nodes,
            &mut Vec::with_capacity(ids.len()),
        );
        return;
    }
    let (dim, value, mid) = split(points, ids, &mut Vec::with_capacity(ids.len()));
    let (l, r) = ids.split_at_mut(mid);
    let (left, right) = rayon::join(
        || {
            let mut v = Vec::new();
            build_parallel(points, l, offset, &mut v);
            v
        },
        || {
            let mut v = Vec::new();
            build_parallel(points, r, offset + mid, &mut v);
            v
        },
    );
    let me = nodes.len() as u32;
    let (lb, rb) = (me + 1, me + 1 + left.len() as u32);
    nodes.push(Node::Split {
        dim,
        value,
        left: lb,
        right: rb,
    });
    for (sub, base) in [(left, lb), (right, rb)] {
        nodes.extend(sub.into_iter().map(|n| match n {
            Node::Split {
                dim,
                value,
                left,
                right,
            } => Node::Split {
                dim,
                value,
                left: left + base,
                right: right + base,
            },
            leaf => leaf,
        }));
    }
}

/// Splits `ids` at its median along the axis of largest extent: rearranges it so that the
/// first `mid` are at or below the returned value on axis `dim` and the rest at or above.
fn split(points: &[Vec3], ids: &mut [u32], scratch: &mut Vec<u64>) -> (u8, f32, usize) {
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
    // The median by one integer selection on (coordinate, index) keys: ties broken by index, so
    // that the tree does not depend on the selection's internals, and about four times fewer
    // instructions than selecting indices with a comparator that looks the points up.
    scratch.clear();
    scratch.extend(
        ids.iter()
            .map(|&i| ((ordered_bits(points[i as usize][dim]) as u64) << 32) | i as u64),
    );
    scratch.select_nth_unstable(mid);
    for (id, &k) in ids.iter_mut().zip(scratch.iter()) {
        *id = k as u32;
    }
    (dim as u8, points[ids[mid] as usize][dim], mid)
}

/// Builds the subtree over `ids` (a sub-slice starting at tree position `offset`) and returns
/// its node index. `scratch` is reused by every level.
fn build(
    points: &[Vec3],
    ids: &mut [u32],
    offset: usize,
    nodes: &mut Vec<Node>,
    scratch: &mut Vec<u64>,
) -> u32 {
    let me = nodes.len() as u32;
    if ids.len() <= LEAF {
        nodes.push(Node::Leaf {
            start: offset as u32,
            end: (offset + ids.len()) as u32,
        });
        return me;
    }
    let (dim, value, mid) = split(points, ids, scratch);
    nodes.push(Node::Leaf { start: 0, end: 0 }); // placeholder, replaced below
    let (l, r) = ids.split_at_mut(mid);
    let left = build(points, l, offset, nodes, scratch);
    let right = build(points, r, offset + mid, nodes, scratch);
    nodes[me as usize] = Node::Split {
        dim,
        value,
        left,
        right,
    };
    me
}

/// The bits of `x` as an unsigned integer that orders like [`f32::total_cmp`].
fn ordered_bits(x: f32) -> u32 {
    let b = x.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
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
    use super::*;

    #[test]
    fn parallel_build_equals_the_serial_build() {
        // Large enough for several parallel levels, with duplicate coordinates (ties).
        let pts: Vec<Vec3> = (0..70_000)
            .map(|i| {
                let t = i as f32 * 0.37;
                Vec3::new(
                    (t.sin() * 50.0).round() * 0.1,
                    (t * 0.13).cos() * 5.0,
                    (i % 97) as f32,
                )
            })
            .collect();
        let tree = KdTree::new(&pts);
        let mut ids: Vec<u32> = (0..pts.len() as u32).collect();
        let mut nodes = Vec::new();
        build(&pts, &mut ids, 0, &mut nodes, &mut Vec::new());
        assert_eq!(tree.ids, ids);
        assert_eq!(tree.nodes, nodes);
        assert!(pts.len() > 4 * PARALLEL_BUILD);
    }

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

    /// Checks `self_knn_map` against brute force: the distances are exactly the k smallest,
    /// nearest first, and every index is distinct and at its stated distance.
    fn check_self_knn_exact(pts: &[Vec3], ks: &[usize]) {
        let tree = KdTree::new(pts);
        for &k in ks {
            let got = tree.self_knn_map(k, |i, nb| (i, nb.to_vec()));
            assert_eq!(got.len(), pts.len());
            for (i, nb) in &got {
                let q = pts[*i];
                let mut brute: Vec<f32> = pts.iter().map(|p| p.distance_squared(q)).collect();
                brute.sort_by(f32::total_cmp);
                assert_eq!(nb.len(), k.min(pts.len()), "point {i} k {k}");
                let mut seen = std::collections::HashSet::new();
                for (j, b) in nb.iter().enumerate() {
                    assert_eq!(b.dist2, brute[j], "point {i} k {k} rank {j}");
                    assert_eq!(pts[b.index].distance_squared(q), b.dist2);
                    assert!(seen.insert(b.index), "point {i}: index {} twice", b.index);
                }
            }
        }
    }

    #[test]
    fn self_knn_is_exact_on_ties_duplicates_and_density_changes() {
        // An integer lattice: every distance is tied many times over.
        let lattice: Vec<Vec3> = (0..12)
            .flat_map(|i| {
                (0..12)
                    .flat_map(move |j| (0..3).map(move |l| Vec3::new(i as f32, j as f32, l as f32)))
            })
            .collect();
        check_self_knn_exact(&lattice, &[1, 6, 19, 27, 60]);
        // Clusters of exact duplicates (k-th distance 0 for small k) among scattered points.
        let mut dup: Vec<Vec3> = (0..40)
            .flat_map(|c| {
                let p = Vec3::new(
                    (c as f32 * 0.7).sin() * 3.0,
                    (c as f32 * 1.3).cos() * 3.0,
                    0.0,
                );
                std::iter::repeat_n(p, 1 + c % 9)
            })
            .collect();
        dup.extend((0..300).map(|i| {
            let t = i as f32 * 0.37;
            Vec3::new(t.sin() * 4.0, (t * 0.9).cos() * 4.0, (t * 2.1).sin() * 0.1)
        }));
        check_self_knn_exact(&dup, &[1, 4, 9, 30]);
        // One point repeated far more often than the longest run the selection insertion-sorts
        // (a raw LiDAR scan's invalid returns at the origin), beside a surface.
        let mut many = vec![Vec3::ZERO; 3 * INSERTION_SORT_MAX];
        many.extend((0..500).map(|i| {
            let t = i as f32 * 0.37;
            Vec3::new(
                t.sin() * 4.0,
                (t * 0.9).cos() * 4.0,
                1.0 + (t * 2.1).sin() * 0.1,
            )
        }));
        check_self_knn_exact(&many, &[8, 20]);
        // A scan-like density that falls with the square of the range from a sensor, so that
        // neighbouring groups differ in density and some members need their own search.
        let scan: Vec<Vec3> = (0..4000)
            .map(|i| {
                let a = i as f32 * 2.399_963; // golden angle
                let r = 0.5 + 20.0 * (i as f32 / 4000.0).powi(2);
                Vec3::new(r * a.cos(), r * a.sin(), 0.05 * (r * 0.3).sin())
            })
            .collect();
        check_self_knn_exact(&scan, &[20, 30]);
        // Fewer points than k.
        check_self_knn_exact(&scan[..5], &[3, 5, 8]);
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
