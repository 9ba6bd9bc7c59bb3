//! Does a better foot point help? The engine's foot point is the model sample nearest to the
//! transformed data point. This study moves it onto the local quadric surface of that sample,
//! the graph h(u, v) = (κ1 u² + κ2 v²) / 2 over its tangent frame (e1, e2, n). It also tilts the
//! normal to that surface: n' ∝ n − κ1 u e1 − κ2 v e2. It then compares iterations and success
//! with the nearest sample, from the starts of `examples/metric_study.rs` (bunny pairs, 5° to
//! 45°, 8 random axes each), for the plane and quadric metrics.
//!
//!     cargo run --release --example foot_point_study [-- --voxel 0.003]
//!
//! The projected foot point is built as a study, not as a metric of the engine. It runs through
//! a [`Backend`] that wraps the CPU backend and changes only the per-point foot point. The GPU
//! twin and the registration loop are untouched.

use std::sync::Arc;

use d2reg::backend::{Backend, BackendReport};
use d2reg::cpu::linearize::{
    accumulate, metric_rows, sum_partials, transform, LinearSystem, LinearizeParams, PARTIAL_LEN,
};
use d2reg::cpu::CpuBackend;
use d2reg::field::{descend, lookup, FieldOptions, Model, ModelPoint};
use d2reg::registration::prepare_target;
use d2reg::SquaredDistanceField;
use d2reg::{register_with, Error, Metric, RegistrationOptions};
use glam::Vec3;
use rayon::prelude::*;

#[path = "common/bunny.rs"]
mod bunny;
use bunny::{load, pose, starts, voxel_arg, Tally};

/// The sample `m` moved to the point of its local quadric surface above (or below) `x`, with
/// the surface's normal there. Tangential offsets are clamped to the sample's own spacing
/// (twice its certain-nearest radius), beyond which the quadric is an extrapolation.
fn projected(m: &ModelPoint, x: Vec3) -> ModelPoint {
    let (p, n, e1) = (Vec3::from(m.p), Vec3::from(m.n), Vec3::from(m.e1));
    let e2 = n.cross(e1);
    let d = x - p;
    let lim = 2.0 * m.r2.sqrt();
    let (u, v) = (d.dot(e1).clamp(-lim, lim), d.dot(e2).clamp(-lim, lim));
    let h = 0.5 * (m.k1 * u * u + m.k2 * v * v);
    let foot = p + u * e1 + v * e2 + h * n;
    let n2 = (n - m.k1 * u * e1 - m.k2 * v * e2).normalize_or(n);
    let e1b = (e1 - n2 * e1.dot(n2)).normalize_or(e1);
    ModelPoint {
        p: foot.to_array(),
        n: n2.to_array(),
        e1: e1b.to_array(),
        ..*m
    }
}

/// The CPU backend with projected foot points in `linearize` and `residual_norms`.
struct ProjectedFoot {
    cpu: CpuBackend,
    data: Vec<Vec3>,
}

impl ProjectedFoot {
    fn foot(
        field: &SquaredDistanceField,
        p: &LinearizeParams,
        q: Vec3,
    ) -> Option<(Vec3, ModelPoint, f32)> {
        let x = transform(p, q);
        let start = lookup(&field.grid, &field.top, &field.cells, x)?;
        let (idx, dist2) = descend(&field.model, x, start);
        (dist2 <= p.max_dist2).then(|| (x, projected(&field.model.points[idx as usize], x), dist2))
    }
}

impl Backend for ProjectedFoot {
    fn report(&self) -> BackendReport {
        self.cpu.report()
    }
    fn build_field(
        &mut self,
        model: Arc<Model>,
        opts: &FieldOptions,
    ) -> Result<SquaredDistanceField, Error> {
        self.cpu.build_field(model, opts)
    }
    fn set_data_with_subset(&mut self, points: &[Vec3], subset: usize) -> Result<(), Error> {
        self.data = points.to_vec();
        self.cpu.set_data_with_subset(points, subset)
    }
    fn linearize(
        &mut self,
        field: &SquaredDistanceField,
        p: &LinearizeParams,
    ) -> Result<LinearSystem, Error> {
        // The coarse stages ask for the leading subset of the data.
        let partials: Vec<[f64; PARTIAL_LEN]> = self.data[..p.n_points as usize]
            .par_chunks(4096)
            .map(|chunk| {
                let mut acc = [0.0f64; PARTIAL_LEN];
                for &q in chunk {
                    if let Some((x, m, dist2)) = Self::foot(field, p, q) {
                        accumulate(p, x, &m, dist2, &mut acc);
                    }
                }
                acc
            })
            .collect();
        Ok(LinearSystem::from_partial(&sum_partials(&partials)))
    }
    fn residual_norms(
        &mut self,
        field: &SquaredDistanceField,
        p: &LinearizeParams,
    ) -> Result<Vec<f32>, Error> {
        Ok(self.data[..p.n_points as usize]
            .par_iter()
            .map(|&q| match Self::foot(field, p, q) {
                None => -1.0,
                Some((x, m, _)) => {
                    let d = x - Vec3::from(m.p);
                    let mut rows = [(Vec3::ZERO, 0.0f32); 3];
                    let n = metric_rows(p.metric, &m, d, &mut rows);
                    rows[..n]
                        .iter()
                        .map(|(a, s)| (s * d.dot(*a)).powi(2))
                        .sum::<f32>()
                        .sqrt()
                }
            })
            .collect())
    }
}

fn main() -> Result<(), Error> {
    let starts_per_angle = 8;
    let angles = [5.0, 15.0, 30.0, 45.0];
    // Both clouds voxel-downsampled when asked: a sparser model moves the nearest sample
    // farther from the true foot point, where projecting it should matter more.
    let voxel = voxel_arg();
    let mut target = load("bun000.ply", voxel)?;
    prepare_target(&mut target, Metric::Quadric)?;
    println!("| pair | start angle | metric | foot point | success | median iterations (successes) | cap hit |");
    println!("|---|---|---|---|---|---|---|");
    for src_name in ["bun045.ply", "bun315.ply"] {
        let source = load(src_name, voxel)?;
        let truth = pose("bun000.ply").inverse() * pose(src_name);
        for &deg in &angles {
            let starts = starts(&target, &truth, deg, starts_per_angle);
            for metric in [Metric::Plane, Metric::Quadric] {
                for projected_foot in [false, true] {
                    let mut t = Tally::default();
                    for init in &starts {
                        let opts = RegistrationOptions::default()
                            .metric(metric)
                            .initial(*init)
                            .max_iterations(100);
                        let r = if projected_foot {
                            let mut be = ProjectedFoot {
                                cpu: CpuBackend::new(None)?,
                                data: Vec::new(),
                            };
                            register_with(&mut be, &source, &target, &opts)?
                        } else {
                            register_with(&mut CpuBackend::new(None)?, &source, &target, &opts)?
                        };
                        t.add(&r, &truth);
                    }
                    let (ok, cap, med) = (t.ok, t.cap, t.median());
                    let foot = if projected_foot {
                        "on the local quadric"
                    } else {
                        "nearest sample"
                    };
                    println!("| {src_name} → bun000 | {deg}° | {metric} | {foot} | {ok}/{starts_per_angle} | {med} | {cap} |");
                }
            }
        }
    }
    Ok(())
}
