//! k-nearest and radius neighbours through a k-d tree (kiddo's immutable tree: cache-friendly
//! and fast to build, which suits clouds that are built once and queried many times).

use std::num::NonZeroUsize;

use glam::Vec3;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use rayon::prelude::*;

/// A k-d tree over a set of points (working coordinates). Indices returned are into the slice
/// the tree was built from.
pub struct KdTree {
    tree: ImmutableKdTree<f32, u32, 3, 32>,
    len: usize,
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
    /// Builds the tree. Points must be finite (a [`crate::PointCloud`] guarantees it).
    pub fn new(points: &[Vec3]) -> Self {
        let pts: Vec<[f32; 3]> = points.iter().map(|p| p.to_array()).collect();
        Self {
            tree: ImmutableKdTree::new_from_slice(&pts),
            len: points.len(),
        }
    }

    /// Number of points in the tree.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True if the tree has no points.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The nearest point, or `None` for an empty tree.
    pub fn nearest(&self, q: Vec3) -> Option<Neighbor> {
        if self.len == 0 {
            return None;
        }
        let n = self.tree.nearest_one::<SquaredEuclidean>(&q.to_array());
        Some(Neighbor {
            index: n.item as usize,
            dist2: n.distance,
        })
    }

    /// The `k` nearest points, nearest first (fewer if the tree is smaller).
    pub fn knn(&self, q: Vec3, k: usize) -> Vec<Neighbor> {
        let Some(k) = NonZeroUsize::new(k.min(self.len)) else {
            return Vec::new();
        };
        self.tree
            .nearest_n::<SquaredEuclidean>(&q.to_array(), k)
            .into_iter()
            .map(|n| Neighbor {
                index: n.item as usize,
                dist2: n.distance,
            })
            .collect()
    }

    /// All points within `radius` of `q`, nearest first.
    pub fn within_radius(&self, q: Vec3, radius: f32) -> Vec<Neighbor> {
        if self.len == 0 {
            return Vec::new();
        }
        self.tree
            .within::<SquaredEuclidean>(&q.to_array(), radius * radius)
            .into_iter()
            .map(|n| Neighbor {
                index: n.item as usize,
                dist2: n.distance,
            })
            .collect()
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
    fn spacing_of_a_grid_is_its_pitch() {
        let pts: Vec<Vec3> = (0..40)
            .flat_map(|i| (0..40).map(move |j| Vec3::new(i as f32 * 0.01, j as f32 * 0.01, 0.0)))
            .collect();
        let s = point_spacing(&pts).unwrap();
        assert!((s - 0.01).abs() < 1e-6, "{s}");
        assert!(point_spacing(&pts[..1]).is_none());
    }
}
