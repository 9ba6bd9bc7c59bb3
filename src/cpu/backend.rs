//! The CPU backend: the stages on rayon, optionally in a pool of bounded size.

use std::sync::Arc;

use glam::Vec3;
use rayon::prelude::*;

use crate::backend::{Backend, BackendReport};
use crate::cpu::linearize::{self, LinearSystem, LinearizeParams};
use crate::error::Error;
use crate::field::{FieldOptions, Model, SquaredDistanceField};

/// A rayon pool of `threads` threads, or `None` (rayon's global pool) for `None`; zero threads
/// is an error naming the value.
pub fn thread_pool(threads: Option<usize>) -> Result<Option<rayon::ThreadPool>, Error> {
    match threads {
        None => Ok(None),
        Some(0) => Err(Error::InvalidInput(
            "--threads must be at least 1, got 0".into(),
        )),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map(Some)
            .map_err(|e| Error::InvalidInput(format!("cannot start {n} threads: {e}"))),
    }
}

/// Runs every stage on the CPU. Needs no GPU device at all.
pub struct CpuBackend {
    points: Vec<Vec3>,
    pool: Option<Arc<rayon::ThreadPool>>,
    fallback: Option<String>,
}

impl CpuBackend {
    /// A backend on rayon's global pool (`threads = None`) or a pool of `threads` threads.
    pub fn new(threads: Option<usize>) -> Result<Self, Error> {
        Ok(Self {
            points: Vec::new(),
            pool: thread_pool(threads)?.map(Arc::new),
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

    fn set_data(&mut self, points: &[Vec3]) -> Result<(), Error> {
        self.points = points.to_vec();
        Ok(())
    }

    fn linearize(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<LinearSystem, Error> {
        Ok(self.run(|| linearize::linearize(field, &self.points, params)))
    }

    fn residual_norms(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<Vec<f32>, Error> {
        Ok(self.run(|| linearize::residual_norms(field, &self.points, params)))
    }

    fn linearize_batch(
        &mut self,
        field: &SquaredDistanceField,
        params: &[LinearizeParams],
    ) -> Result<Vec<LinearSystem>, Error> {
        // Parallel over hypotheses, each one sequential over its points: no nested splitting.
        let pts = &self.points;
        Ok(self.run(|| {
            params
                .par_iter()
                .map(|p| linearize::linearize_serial(field, pts, p))
                .collect()
        }))
    }
}
