//! Classic ICP as a reference inside d2reg: nearest neighbours from a k-d tree every
//! iteration, point-to-point or point-to-plane, with the same schedule, solver, robust kernels
//! and stopping rules as the field method, so that the two compare on equal terms. Only the
//! source of correspondences differs: an exact k-d tree query per point instead of a field
//! lookup.

use std::sync::Arc;
use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;

use crate::backend::BackendReport;
use crate::cloud::PointCloud;
use crate::cpu::linearize::{
    accumulate, leading, sum_partials, transform, LinearSystem, LinearizeParams, CHUNK, PARTIAL_LEN,
};
use crate::error::Error;
use crate::field::Model;
use crate::preprocess::KdTree;
use crate::registration::{
    run_schedule, setup, Registration, RegistrationOptions, StageSource, Timings,
};

struct TreeSource<'a> {
    tree: KdTree,
    model: Arc<Model>,
    data: &'a [Vec3],
}

impl StageSource for TreeSource<'_> {
    fn begin_stage(
        &mut self,
        _max_distance: f64,
        _cell: f64,
        _timings: &mut Timings,
    ) -> Result<usize, Error> {
        Ok(0)
    }

    fn linearize(&mut self, p: &LinearizeParams) -> Result<LinearSystem, Error> {
        let partials: Vec<[f64; PARTIAL_LEN]> = leading(self.data, p)
            .par_chunks(CHUNK)
            .map(|chunk| {
                let mut acc = [0.0f64; PARTIAL_LEN];
                for &q in chunk {
                    let x = transform(p, q);
                    if let Some(nn) = self.tree.nearest_within(x, p.max_dist2) {
                        accumulate(p, x, &self.model.points[nn.index], nn.dist2, &mut acc);
                    }
                }
                acc
            })
            .collect();
        Ok(LinearSystem::from_partial(&sum_partials(&partials)))
    }

    fn residual_norms(&mut self, p: &LinearizeParams) -> Result<Vec<f32>, Error> {
        Ok(leading(self.data, p)
            .par_iter()
            .map(|&q| {
                let x = transform(p, q);
                match self.tree.nearest(x) {
                    Some(nn) if nn.dist2 <= p.max_dist2 => {
                        let mut acc = [0.0f64; PARTIAL_LEN];
                        accumulate(
                            &LinearizeParams { kernel: 0, ..*p },
                            x,
                            &self.model.points[nn.index],
                            nn.dist2,
                            &mut acc,
                        );
                        (acc[27] as f32).sqrt()
                    }
                    _ => -1.0,
                }
            })
            .collect())
    }
}

/// Classic ICP of `source` to `target` (metric point or plane; quadric works too, with k-d tree
/// foot points). The target must carry normals for the plane metric.
///
/// # Example
/// ```
/// use d2reg::{icp, se3, synthetic, Metric, RegistrationOptions};
/// let target = synthetic::model(60);
/// let motion = se3::exp(&nalgebra::Vector6::new(0.03, 0.0, 0.02, 0.02, 0.0, 0.0));
/// let source = synthetic::scan(2000, -0.5, 0.0, &motion, 2);
/// let r = icp::register_icp(&source, &target, &RegistrationOptions::default().metric(Metric::Plane))?;
/// let (rot, trans) = se3::distance(&r.transform, &motion.inverse());
/// assert!(r.converged && rot < 1e-3 && trans < 1e-3);
/// # Ok::<(), d2reg::Error>(())
/// ```
pub fn register_icp(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    crate::cpu::in_pool(opts.threads, || register_icp_here(source, target, opts))?
}

/// [`register_icp`] on the calling thread's current pool.
fn register_icp_here(
    source: &PointCloud,
    target: &PointCloud,
    opts: &RegistrationOptions,
) -> Result<Registration, Error> {
    let t_start = Instant::now();
    let su = setup(source, target, opts)?;
    let t = Instant::now();
    let pts: Vec<Vec3> = su.model.points.iter().map(|m| Vec3::from(m.p)).collect();
    let tree = KdTree::new(&pts);
    let timings = Timings {
        field: t.elapsed().as_secs_f64() * 1e3,
        ..Default::default()
    };
    let mut src = TreeSource {
        tree,
        model: su.model.clone(),
        data: &su.data,
    };
    let mut o = run_schedule(&su, opts, timings, &mut src)?;
    o.timings.total = t_start.elapsed().as_secs_f64() * 1e3;
    let report = BackendReport {
        kind: "cpu-icp".into(),
        threads: Some(rayon::current_num_threads()),
        ..Default::default()
    };
    Ok(su.finish(o, opts, report))
}
