//! The CPU backend: the stages on rayon, optionally in a pool of bounded size.

use std::sync::Arc;

use glam::Vec3;
use rayon::prelude::*;

use crate::backend::{check_subset, covers, Backend, BackendReport};
use crate::cpu::linearize;
use crate::error::Error;
use crate::field::{FieldOptions, Model, SquaredDistanceField};
use crate::stage::{LinearSystem, LinearizeParams};

/// Pools of up to this many threads, or as many as the machine has CPUs if that is more, are
/// kept for the process (see [`thread_pool`]).
const CACHED_POOL_THREADS: usize = 64;

/// The pools made so far, by thread count.
static POOLS: std::sync::Mutex<Vec<(usize, Arc<rayon::ThreadPool>)>> =
    std::sync::Mutex::new(Vec::new());

/// A rayon pool of `threads` threads, or `None` (the caller's current pool: rayon's global pool,
/// or the pool the caller runs in) for `None`; zero threads is an error naming the value.
///
/// Pools of at most 64 threads (or as many as the machine has CPUs, if more) are made once per
/// thread count and kept for the process: every registration with the same `threads` (its
/// setup, the CPU backend's stages, a funnel's or a global search's parts) then runs on the
/// same threads, so the bound holds across them, and a call pays no thread start-up. Larger
/// pools are made per call and end with it. The pools' threads are named `d2reg-N-i` (N
/// threads, the i-th).
pub fn thread_pool(threads: Option<usize>) -> Result<Option<Arc<rayon::ThreadPool>>, Error> {
    let n = match threads {
        None => return Ok(None),
        Some(0) => {
            return Err(Error::InvalidInput(
                "threads must be at least 1, got 0".into(),
            ))
        }
        Some(n) => n,
    };
    let cpus = std::thread::available_parallelism().map_or(1, |c| c.get());
    let cached = n <= CACHED_POOL_THREADS.max(cpus);
    // A poisoned lock only means another thread panicked while holding it; the list itself is
    // still consistent (entries are pushed whole).
    let mut pools = POOLS.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, p)) = pools.iter().find(|(m, _)| *m == n) {
        return Ok(Some(p.clone()));
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .thread_name(move |i| format!("d2reg-{n}-{i}"))
        .build()
        .map(Arc::new)
        .map_err(|e| Error::InvalidInput(format!("cannot start {n} threads: {e}")))?;
    if cached {
        pools.push((n, pool.clone()));
    }
    Ok(Some(pool))
}

/// Runs `f` on [`thread_pool`]`(threads)`: every rayon call inside it (parallel iterators,
/// `join`) uses at most `threads` threads. `None` runs `f` on the calling thread's current pool.
/// Called from inside a pool of that many threads already (a registration's own nested calls),
/// `f` runs at once on the calling thread.
pub fn in_pool<R: Send>(threads: Option<usize>, f: impl FnOnce() -> R + Send) -> Result<R, Error> {
    if let Some(n) = threads.filter(|&n| n > 0) {
        if rayon::current_thread_index().is_some() && rayon::current_num_threads() == n {
            return Ok(f());
        }
    }
    Ok(match thread_pool(threads)? {
        Some(p) => p.install(f),
        None => f(),
    })
}

/// Runs every stage on the CPU. Needs no GPU device at all.
pub struct CpuBackend {
    points: Vec<Vec3>,
    /// The prefix of `points` that may also be linearized on its own.
    subset: usize,
    pool: Option<Arc<rayon::ThreadPool>>,
    fallback: Option<String>,
}

impl CpuBackend {
    /// A backend on rayon's global pool (`threads = None`) or a pool of `threads` threads.
    pub fn new(threads: Option<usize>) -> Result<Self, Error> {
        Ok(Self {
            points: Vec::new(),
            subset: 0,
            pool: thread_pool(threads)?,
            fallback: None,
        })
    }

    /// Records why this CPU backend runs instead of a GPU (reported in the result).
    pub fn with_fallback(mut self, reason: String) -> Self {
        self.fallback = Some(reason);
        self
    }

    fn run<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        match &self.pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }

    /// The points a call with `p.n_points` covers: all of them or the subset.
    fn points_for(&self, p: &LinearizeParams) -> Result<&[Vec3], Error> {
        p.check()?;
        let n = p.n_points as usize;
        covers(n, self.points.len(), self.subset).map_err(Error::InvalidInput)?;
        Ok(&self.points[..n])
    }

    /// Threads this backend uses.
    pub fn threads(&self) -> usize {
        self.pool
            .as_ref()
            .map_or_else(rayon::current_num_threads, |p| p.current_num_threads())
    }
}

impl Backend for CpuBackend {
    fn report(&self) -> BackendReport {
        BackendReport {
            kind: "cpu".into(),
            threads: Some(self.threads()),
            adapter: None,
            device: None,
            software: false,
            fallback: self.fallback.clone(),
        }
    }

    fn build_field(
        &mut self,
        model: Arc<Model>,
        opts: &FieldOptions,
    ) -> Result<SquaredDistanceField, Error> {
        self.run(|| SquaredDistanceField::build(model, opts))
    }

    fn build_fields(
        &mut self,
        model: Arc<Model>,
        opts: &[FieldOptions],
    ) -> Result<Vec<SquaredDistanceField>, Error> {
        self.run(|| {
            opts.par_iter()
                .map(|o| SquaredDistanceField::build(model.clone(), o))
                .collect()
        })
    }

    fn set_data_with_subset(&mut self, points: &[Vec3], subset: usize) -> Result<(), Error> {
        self.subset = check_subset(points.len(), subset).map_err(Error::InvalidInput)?;
        self.points = points.to_vec();
        Ok(())
    }

    fn linearize(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<LinearSystem, Error> {
        let pts = self.points_for(params)?;
        Ok(self.run(|| linearize::linearize(field, pts, params)))
    }

    fn residual_norms(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<Vec<f32>, Error> {
        let pts = self.points_for(params)?;
        Ok(self.run(|| linearize::residual_norms(field, pts, params)))
    }

    fn linearize_batch(
        &mut self,
        field: &SquaredDistanceField,
        params: &[LinearizeParams],
    ) -> Result<Vec<LinearSystem>, Error> {
        // Parallel over hypotheses, each one sequential over its points: no nested splitting.
        let pts: Vec<&[Vec3]> = params
            .iter()
            .map(|p| self.points_for(p))
            .collect::<Result<_, _>>()?;
        Ok(self.run(|| {
            params
                .par_iter()
                .zip(pts)
                .map(|(p, pts)| linearize::linearize_serial(field, pts, p))
                .collect()
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::FieldOptions;
    use nalgebra::Isometry3;

    #[test]
    fn a_subset_call_linearizes_exactly_the_leading_points() {
        let model = crate::cpu::linearize::tests::wavy_model();
        let field = SquaredDistanceField::build(
            model.clone(),
            &FieldOptions {
                cell: 0.05,
                band: 0.1,
                max_bytes: 1 << 30,
            },
        )
        .unwrap();
        let data: Vec<Vec3> = model
            .points
            .iter()
            .map(|m| Vec3::from(m.p) + 0.01)
            .collect();
        let mut be = CpuBackend::new(Some(1)).unwrap();
        be.set_data_with_subset(&data, 1000).unwrap();
        let p = |n: usize| {
            LinearizeParams::new(
                &Isometry3::identity(),
                0.1,
                crate::metric::Metric::Plane,
                crate::metric::RobustKernel::None,
                1.0,
                n as u32,
            )
        };
        for n in [1000, data.len()] {
            let got = be.linearize(&field, &p(n)).unwrap();
            let want = linearize::linearize(&field, &data[..n], &p(n));
            assert_eq!(got.inliers, want.inliers);
            assert_eq!(got.h, want.h);
            assert!(got.inliers as usize > n / 2);
            assert_eq!(be.residual_norms(&field, &p(n)).unwrap().len(), n);
        }
        assert!(be.linearize(&field, &p(999)).is_err());
        assert!(be.residual_norms(&field, &p(999)).is_err());
        assert!(be.linearize_batch(&field, &[p(1000), p(999)]).is_err());
        assert!(be.set_data_with_subset(&data, data.len() + 1).is_err());
        // Codes written field by field that name no metric or kernel are refused, not run as
        // the quadric (or no kernel).
        let mut bad = p(1000);
        bad.metric = 3;
        let e = be.linearize(&field, &bad).unwrap_err();
        assert!(
            matches!(&e, Error::InvalidInput(m) if m.contains("metric code 3")),
            "{e}"
        );
        let mut bad = p(1000);
        bad.kernel = 5;
        assert!(be.residual_norms(&field, &bad).is_err());
        assert!(be.linearize_batch(&field, &[p(1000), bad]).is_err());
    }

    #[test]
    fn pools_are_kept_per_size_and_nested_calls_run_in_place() {
        assert!(matches!(thread_pool(Some(0)), Err(Error::InvalidInput(m)) if m.contains("got 0")));
        assert!(thread_pool(None).unwrap().is_none());
        let (a, b) = (thread_pool(Some(2)).unwrap(), thread_pool(Some(2)).unwrap());
        assert!(Arc::ptr_eq(&a.unwrap(), &b.unwrap()), "one pool per size");
        // A registration's nested calls (register → register_prepared → register_with) stay on
        // the outer call's pool and thread.
        let (outer, inner) = in_pool(Some(2), || {
            let outer = std::thread::current().id();
            let inner = in_pool(Some(2), || {
                assert_eq!(rayon::current_num_threads(), 2);
                std::thread::current().id()
            })
            .unwrap();
            (outer, inner)
        })
        .unwrap();
        assert_eq!(outer, inner);
        let name = in_pool(Some(1), || std::thread::current().name().map(String::from)).unwrap();
        assert_eq!(name.as_deref(), Some("d2reg-1-0"));
    }

    #[test]
    fn fields_built_together_equal_fields_built_alone() {
        let model = crate::cpu::linearize::tests::wavy_model();
        let opts = [(0.05, 0.1), (0.02, 0.03), (0.1, 0.3)].map(|(cell, band)| FieldOptions {
            cell,
            band,
            max_bytes: 1 << 30,
        });
        let mut be = CpuBackend::new(Some(2)).unwrap();
        let together = be.build_fields(model.clone(), &opts).unwrap();
        assert_eq!(together.len(), 3);
        for (f, o) in together.iter().zip(&opts) {
            let alone = be.build_field(model.clone(), o).unwrap();
            assert_eq!(f.grid, alone.grid);
            assert_eq!(f.top, alone.top);
            assert_eq!(f.cells, alone.cells);
        }
        let too_big = FieldOptions {
            cell: 1e-5,
            band: 1e-5,
            max_bytes: 1 << 20,
        };
        assert!(be.build_fields(model, &[opts[0], too_big]).is_err());
    }
}
