//! Forbidden regions for a fit: shapes the curve or surface must keep out of.
//!
//! An [`Obstacle`] answers one question for a point `x`: its signed distance from the region
//! (positive outside), the nearest boundary point (the obstacle's foot point `f^O`) and the
//! outward unit normal there. A fit turns every curve or surface sample `s` closer than the
//! margin `ε_d` into the linear constraint `(f^O − x_c(u))·n^O ≤ 0`: the moved sample stays on
//! the outer side of the obstacle's tangent plane at its foot point. For a convex obstacle that
//! half-space contains the whole obstacle, so the constraint is conservative.

use nalgebra::{SVector, Vector2};

use super::FitError;
use crate::field::{Model, SquaredDistanceField};
use crate::preprocess::KdTree;

/// The nearest boundary point of an obstacle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObstacleFoot<const D: usize> {
    /// Signed distance of the query from the obstacle (negative inside).
    pub distance: f64,
    /// Nearest point on the obstacle's boundary.
    pub foot: SVector<f64, D>,
    /// Outward unit normal at `foot`.
    pub normal: SVector<f64, D>,
}

/// A region a fitted curve or surface must keep out of.
pub trait Obstacle<const D: usize>: Send + Sync {
    /// Signed distance, foot point and outward normal for `x`.
    fn closest(&self, x: &SVector<f64, D>) -> ObstacleFoot<D>;
    /// A short description for reports ("disc centre (1, 0) radius 0.5").
    fn describe(&self) -> String;
    /// Closed outlines in the xy plane for pictures (a single point is a point obstacle's
    /// sample); empty when the obstacle has none.
    fn outline(&self) -> Vec<Vec<[f64; 2]>> {
        Vec::new()
    }
}

/// A disc (2D) or ball (3D).
#[derive(Clone, Debug, PartialEq)]
pub struct Ball<const D: usize> {
    /// Centre.
    pub centre: SVector<f64, D>,
    /// Radius (> 0).
    pub radius: f64,
}

impl<const D: usize> Ball<D> {
    /// A ball; the radius must be positive and finite.
    pub fn new(centre: SVector<f64, D>, radius: f64) -> Result<Self, FitError> {
        if !(radius > 0.0 && radius.is_finite()) || centre.iter().any(|v| !v.is_finite()) {
            return Err(FitError::BadObstacle {
                why: format!("ball radius {radius} at {:?}", centre.as_slice()),
            });
        }
        Ok(Self { centre, radius })
    }
}

impl<const D: usize> Obstacle<D> for Ball<D> {
    fn closest(&self, x: &SVector<f64, D>) -> ObstacleFoot<D> {
        let v = x - self.centre;
        let r = v.norm();
        let normal = if r > 0.0 {
            v / r
        } else {
            let mut e = SVector::<f64, D>::zeros();
            e[0] = 1.0;
            e
        };
        ObstacleFoot {
            distance: r - self.radius,
            foot: self.centre + normal * self.radius,
            normal,
        }
    }
    fn outline(&self) -> Vec<Vec<[f64; 2]>> {
        let c = [self.centre[0], if D > 1 { self.centre[1] } else { 0.0 }];
        vec![(0..=96)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 96.0;
                [c[0] + self.radius * a.cos(), c[1] + self.radius * a.sin()]
            })
            .collect()]
    }
    fn describe(&self) -> String {
        format!(
            "{} centre {:?} radius {}",
            if D == 2 { "disc" } else { "ball" },
            self.centre.as_slice(),
            self.radius
        )
    }
}

/// An axis-aligned box (rectangle in 2D).
#[derive(Clone, Debug, PartialEq)]
pub struct AaBox<const D: usize> {
    /// Lower corner.
    pub lo: SVector<f64, D>,
    /// Upper corner.
    pub hi: SVector<f64, D>,
}

impl<const D: usize> AaBox<D> {
    /// A box with `lo < hi` in every coordinate.
    pub fn new(lo: SVector<f64, D>, hi: SVector<f64, D>) -> Result<Self, FitError> {
        if (0..D).any(|i| !(lo[i] < hi[i]) || !lo[i].is_finite() || !hi[i].is_finite()) {
            return Err(FitError::BadObstacle {
                why: format!("box from {:?} to {:?}", lo.as_slice(), hi.as_slice()),
            });
        }
        Ok(Self { lo, hi })
    }
}

impl<const D: usize> Obstacle<D> for AaBox<D> {
    fn closest(&self, x: &SVector<f64, D>) -> ObstacleFoot<D> {
        let inside = (0..D).all(|i| x[i] >= self.lo[i] && x[i] <= self.hi[i]);
        if !inside {
            let mut foot = *x;
            for i in 0..D {
                foot[i] = foot[i].clamp(self.lo[i], self.hi[i]);
            }
            let v = x - foot;
            let d = v.norm();
            return ObstacleFoot {
                distance: d,
                foot,
                normal: v / d,
            };
        }
        // Inside: the nearest face.
        let (mut best, mut axis, mut upper) = (f64::INFINITY, 0, false);
        for i in 0..D {
            let (a, b) = (x[i] - self.lo[i], self.hi[i] - x[i]);
            if a < best {
                (best, axis, upper) = (a, i, false);
            }
            if b < best {
                (best, axis, upper) = (b, i, true);
            }
        }
        let mut foot = *x;
        let mut normal = SVector::<f64, D>::zeros();
        if upper {
            foot[axis] = self.hi[axis];
            normal[axis] = 1.0;
        } else {
            foot[axis] = self.lo[axis];
            normal[axis] = -1.0;
        }
        ObstacleFoot {
            distance: -best,
            foot,
            normal,
        }
    }
    fn describe(&self) -> String {
        format!("box {:?} to {:?}", self.lo.as_slice(), self.hi.as_slice())
    }
    fn outline(&self) -> Vec<Vec<[f64; 2]>> {
        if D < 2 {
            return Vec::new();
        }
        let (a, b) = (self.lo, self.hi);
        vec![vec![
            [a[0], a[1]],
            [b[0], a[1]],
            [b[0], b[1]],
            [a[0], b[1]],
            [a[0], a[1]],
        ]]
    }
}

/// A simple polygon (2D), vertices in either orientation.
#[derive(Clone, Debug, PartialEq)]
pub struct Polygon {
    vertices: Vec<Vector2<f64>>,
}

impl Polygon {
    /// A polygon from at least 3 finite vertices (not repeated at the end).
    pub fn new(vertices: Vec<Vector2<f64>>) -> Result<Self, FitError> {
        if vertices.len() < 3 {
            return Err(FitError::BadObstacle {
                why: format!("polygon with {} vertices (need 3)", vertices.len()),
            });
        }
        if let Some(i) = vertices
            .iter()
            .position(|v| !v.x.is_finite() || !v.y.is_finite())
        {
            return Err(FitError::BadObstacle {
                why: format!("polygon vertex {i} is not finite"),
            });
        }
        let area2: f64 = (0..vertices.len())
            .map(|i| {
                let (a, b) = (vertices[i], vertices[(i + 1) % vertices.len()]);
                a.x * b.y - a.y * b.x
            })
            .sum();
        if !(area2.abs() > 0.0) {
            return Err(FitError::BadObstacle {
                why: "polygon has zero area".into(),
            });
        }
        Ok(Self { vertices })
    }

    /// The vertices.
    pub fn vertices(&self) -> &[Vector2<f64>] {
        &self.vertices
    }

    /// Whether `x` lies inside (even-odd crossing rule).
    pub fn contains(&self, x: &Vector2<f64>) -> bool {
        let n = self.vertices.len();
        let mut inside = false;
        for i in 0..n {
            let (a, b) = (self.vertices[i], self.vertices[(i + 1) % n]);
            if (a.y > x.y) != (b.y > x.y) {
                let xc = a.x + (x.y - a.y) / (b.y - a.y) * (b.x - a.x);
                if x.x < xc {
                    inside = !inside;
                }
            }
        }
        inside
    }
}

impl Obstacle<2> for Polygon {
    fn closest(&self, x: &Vector2<f64>) -> ObstacleFoot<2> {
        let n = self.vertices.len();
        let (mut best, mut foot, mut edge) = (f64::INFINITY, *x, 0);
        for i in 0..n {
            let (a, b) = (self.vertices[i], self.vertices[(i + 1) % n]);
            let ab = b - a;
            let t = ((x - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
            let q = a + ab * t;
            let d = (x - q).norm_squared();
            if d < best {
                (best, foot, edge) = (d, q, i);
            }
        }
        let d = best.sqrt();
        let inside = self.contains(x);
        let normal = if d > 1e-12 {
            let v = (x - foot) / d;
            if inside {
                -v
            } else {
                v
            }
        } else {
            // On the boundary: the edge's outward normal.
            let (a, b) = (self.vertices[edge], self.vertices[(edge + 1) % n]);
            let t = (b - a).normalize();
            let right = Vector2::new(t.y, -t.x);
            let probe = foot + right * 1e-9;
            if self.contains(&probe) {
                -right
            } else {
                right
            }
        };
        ObstacleFoot {
            distance: if inside { -d } else { d },
            foot,
            normal,
        }
    }
    fn describe(&self) -> String {
        format!("polygon of {} vertices", self.vertices.len())
    }
    fn outline(&self) -> Vec<Vec<[f64; 2]>> {
        let mut v: Vec<[f64; 2]> = self.vertices.iter().map(|p| [p.x, p.y]).collect();
        v.push(v[0]);
        vec![v]
    }
}

/// Another point cloud as obstacle: each point thickened into a ball of radius `radius`
/// (nearest point through a k-d tree; the normal points from the nearest point to the query).
pub struct PointObstacle<const D: usize> {
    points: Vec<SVector<f64, D>>,
    tree: KdTree,
    radius: f64,
}

impl<const D: usize> PointObstacle<D> {
    /// An obstacle from at least one finite point and a radius ≥ 0.
    pub fn new(points: Vec<SVector<f64, D>>, radius: f64) -> Result<Self, FitError> {
        if points.is_empty() {
            return Err(FitError::BadObstacle {
                why: "point obstacle without points".into(),
            });
        }
        if !(radius >= 0.0 && radius.is_finite()) {
            return Err(FitError::BadObstacle {
                why: format!("point obstacle radius {radius}"),
            });
        }
        if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(FitError::BadObstacle {
                why: format!("obstacle point {i} is not finite"),
            });
        }
        let pts: Vec<glam::Vec3> = points.iter().map(to_vec3).collect();
        let tree = KdTree::new(&pts);
        Ok(Self {
            points,
            tree,
            radius,
        })
    }
}

/// Another point cloud as obstacle through d2reg's own squared distance field: the cloud's
/// surface, thickened by `radius`, is forbidden. The cloud's normals and principal curvatures
/// are estimated, a [`SquaredDistanceField`] is built over it once, and a query is answered
/// from the field's quadric approximant `F` of the squared distance to the *surface* (the
/// registration's metric): distance `√F − radius`, normal `∇F/|∇F|`, foot `x − distance·normal`.
/// Between the samples this follows the surface, where [`PointObstacle`] sees a string of
/// balls: on a sphere sampled every 5.6 cm the field's distances err by 0.8 mm, the nearest
/// sample's by 34 mm (`tests/fit_field_obstacle.rs`). 3D only: the normals and curvatures of
/// a surface need three dimensions.
///
/// Outside the field's band (`band`, at least the fit's obstacle margin plus `radius`) the
/// distance is reported as the band's width, which no constraint reacts to.
pub struct FieldObstacle {
    field: SquaredDistanceField,
    /// The cloud's f64 origin plus the field frame's centre.
    origin: nalgebra::Vector3<f64>,
    radius: f64,
    band: f64,
    count: usize,
    outline: Vec<Vec<[f64; 2]>>,
}

impl FieldObstacle {
    /// The obstacle of `points` (at least 10 finite points spread over a surface), thickened by
    /// `radius ≥ 0`, answering exactly within `band` of the surface (the field's band; pass at
    /// least the fit's obstacle margin plus `radius`).
    ///
    /// # Errors
    /// [`FitError::BadObstacle`] for too few or non-finite points, a bad radius or band, or a
    /// cloud whose normals cannot be estimated (e.g. all on a line).
    pub fn new(
        points: &[nalgebra::Vector3<f64>],
        radius: f64,
        band: f64,
    ) -> Result<Self, FitError> {
        let bad = |why: String| FitError::BadObstacle { why };
        if points.len() < 10 {
            return Err(bad(format!(
                "a field obstacle needs at least 10 points, got {}",
                points.len()
            )));
        }
        if !(radius >= 0.0 && radius.is_finite()) {
            return Err(bad(format!("field obstacle radius {radius}")));
        }
        if !(band > 0.0 && band.is_finite()) {
            return Err(bad(format!("field obstacle band {band}")));
        }
        let world: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let filtered = crate::PointCloud::from_world(&world);
        if let Some(i) = (0..points.len()).find(|&i| !filtered.kept.contains(&i)) {
            return Err(bad(format!("obstacle point {i} is not finite")));
        }
        let mut cloud = filtered.cloud;
        crate::preprocess::estimate_normals_and_curvatures(
            &mut cloud,
            &crate::preprocess::NormalOptions::default()
                .orientation(crate::preprocess::Orientation::None),
            &crate::preprocess::CurvatureOptions::default(),
        )
        .map_err(|e| bad(format!("field obstacle: {e}")))?;
        let spacing = crate::preprocess::point_spacing(cloud.positions())
            .ok_or_else(|| bad("field obstacle: no point spacing (duplicate points?)".into()))?;
        let model = std::sync::Arc::new(
            Model::from_cloud(&cloud).map_err(|e| bad(format!("field obstacle: {e}")))?,
        );
        // Cells of two spacings, as the registration's finest stage; coarser when the band
        // would need more cells than a field allows.
        let cell = (2.0 * spacing).max(band as f32 / crate::field::MAX_BAND_CELLS as f32);
        let field = SquaredDistanceField::build(
            model.clone(),
            &crate::field::FieldOptions {
                cell,
                band: band as f32,
                max_bytes: 1 << 31,
            },
        )
        .map_err(|e| bad(format!("field obstacle: {e}")))?;
        let c = model.origin + model.center.as_dvec3();
        let outline = points.iter().map(|p| vec![[p.x, p.y]]).collect();
        Ok(Self {
            field,
            origin: nalgebra::Vector3::new(c.x, c.y, c.z),
            radius,
            band,
            count: points.len(),
            outline,
        })
    }
}

impl Obstacle<3> for FieldObstacle {
    fn closest(&self, x: &nalgebra::Vector3<f64>) -> ObstacleFoot<3> {
        let local = x - self.origin;
        let q = glam::Vec3::new(local.x as f32, local.y as f32, local.z as f32);
        let far = ObstacleFoot {
            distance: self.band - self.radius,
            foot: *x,
            normal: nalgebra::Vector3::z(),
        };
        let Some(i) = self.field.nearest(q) else {
            return far;
        };
        let m = self.field.model.points[i as usize];
        let v = |a: [f32; 3]| nalgebra::Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64);
        let (n, e1) = (v(m.n), v(m.e1));
        let e2 = n.cross(&e1);
        let d = local - v(m.p);
        let dn = d.dot(&n);
        let l1 = crate::metric::quadric_lambda(dn as f32, m.k1) as f64;
        let l2 = crate::metric::quadric_lambda(dn as f32, m.k2) as f64;
        let (a1, a2) = (d.dot(&e1), d.dot(&e2));
        let f = l1 * a1 * a1 + l2 * a2 * a2 + dn * dn;
        // ½∇F; at the surface itself (F = 0) the normal is the sample's.
        let g = e1 * (l1 * a1) + e2 * (l2 * a2) + n * dn;
        let normal = if g.norm() > 0.0 { g / g.norm() } else { n };
        let distance = f.max(0.0).sqrt() - self.radius;
        ObstacleFoot {
            distance,
            foot: x - normal * distance,
            normal,
        }
    }
    fn describe(&self) -> String {
        format!(
            "{} points through their squared distance field, radius {}",
            self.count, self.radius
        )
    }
    fn outline(&self) -> Vec<Vec<[f64; 2]>> {
        self.outline.clone()
    }
}

pub(crate) fn to_vec3<const D: usize>(p: &SVector<f64, D>) -> glam::Vec3 {
    glam::Vec3::new(
        p[0] as f32,
        if D > 1 { p[1] as f32 } else { 0.0 },
        if D > 2 { p[2] as f32 } else { 0.0 },
    )
}

impl<const D: usize> Obstacle<D> for PointObstacle<D> {
    fn closest(&self, x: &SVector<f64, D>) -> ObstacleFoot<D> {
        // The tree answers in f32; the nearest is then measured in f64 among the candidate and
        // its few neighbours (ties within f32 resolution).
        let near = self.tree.knn(to_vec3(x), 4);
        let (mut best, mut q) = (f64::INFINITY, self.points[0]);
        for nb in near {
            let p = self.points[nb.index];
            let d = (x - p).norm_squared();
            if d < best {
                (best, q) = (d, p);
            }
        }
        let d = best.sqrt();
        let normal = if d > 0.0 {
            (x - q) / d
        } else {
            let mut e = SVector::<f64, D>::zeros();
            e[0] = 1.0;
            e
        };
        ObstacleFoot {
            distance: d - self.radius,
            foot: q + normal * self.radius,
            normal,
        }
    }
    fn describe(&self) -> String {
        format!("{} points, radius {}", self.points.len(), self.radius)
    }
    fn outline(&self) -> Vec<Vec<[f64; 2]>> {
        self.points
            .iter()
            .map(|p| vec![[p[0], if D > 1 { p[1] } else { 0.0 }]])
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signed_distances_and_normals() {
        let disc = Ball::new(Vector2::new(1.0, 0.0), 0.5).unwrap();
        let f = disc.closest(&Vector2::new(2.0, 0.0));
        assert!((f.distance - 0.5).abs() < 1e-15 && (f.foot.x - 1.5).abs() < 1e-15);
        assert!(disc.closest(&Vector2::new(1.1, 0.0)).distance < 0.0);

        let bx = AaBox::new(Vector2::new(0.0, 0.0), Vector2::new(2.0, 1.0)).unwrap();
        let f = bx.closest(&Vector2::new(1.0, 0.9));
        assert!((f.distance + 0.1).abs() < 1e-12 && f.normal == Vector2::new(0.0, 1.0));
        let f = bx.closest(&Vector2::new(3.0, 2.0));
        assert!((f.distance - 2f64.sqrt()).abs() < 1e-12);

        // The same square as a polygon in both orientations agrees with the box.
        let sq = vec![
            Vector2::new(0.0, 0.0),
            Vector2::new(2.0, 0.0),
            Vector2::new(2.0, 1.0),
            Vector2::new(0.0, 1.0),
        ];
        let mut rev = sq.clone();
        rev.reverse();
        for poly in [Polygon::new(sq).unwrap(), Polygon::new(rev).unwrap()] {
            for q in [
                Vector2::new(1.0, 0.9),
                Vector2::new(3.0, 2.0),
                Vector2::new(-0.5, 0.5),
                Vector2::new(0.3, 0.2),
            ] {
                let (a, b) = (poly.closest(&q), bx.closest(&q));
                assert!((a.distance - b.distance).abs() < 1e-12, "{q:?}");
                assert!(
                    (a.normal - b.normal).norm() < 1e-9,
                    "{q:?}: {:?} {:?}",
                    a.normal,
                    b.normal
                );
            }
            let on = poly.closest(&Vector2::new(1.0, 1.0));
            assert!(
                on.distance.abs() < 1e-15 && (on.normal - Vector2::new(0.0, 1.0)).norm() < 1e-12
            );
        }

        let pts =
            PointObstacle::new(vec![Vector2::new(0.0, 0.0), Vector2::new(1.0, 0.0)], 0.25).unwrap();
        let f = pts.closest(&Vector2::new(1.0, 1.0));
        assert!(
            (f.distance - 0.75).abs() < 1e-12 && (f.foot - Vector2::new(1.0, 0.25)).norm() < 1e-12
        );
    }

    #[test]
    fn bad_obstacles_are_refused() {
        assert!(Ball::new(Vector2::new(0.0, 0.0), -1.0).is_err());
        assert!(AaBox::new(Vector2::new(0.0, 0.0), Vector2::new(0.0, 1.0)).is_err());
        assert!(Polygon::new(vec![Vector2::new(0.0, 0.0), Vector2::new(1.0, 0.0)]).is_err());
        assert!(PointObstacle::<2>::new(vec![], 0.1).is_err());
    }
}
