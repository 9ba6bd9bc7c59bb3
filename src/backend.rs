//! The backend interface: the stages the registration loop runs, executed on the CPU
//! ([`crate::cpu::CpuBackend`]) or the GPU ([`crate::gpu`], the `gpu` feature). The loop does
//! not know which.

use std::sync::Arc;

use glam::Vec3;
use serde::Serialize;

use crate::error::Error;
use crate::field::{FieldOptions, Model, SquaredDistanceField};
use crate::stage::{LinearSystem, LinearizeParams};

/// Which data points a call with `n_points` covers under [`Backend::set_data_with_subset`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Covers {
    /// Every data point.
    All,
    /// The leading subset.
    Subset,
}

/// The subset contract of [`Backend::set_data_with_subset`], stated once for every backend:
/// `Ok(subset)` if the subset fits in `all` points, else the message of the error each backend
/// wraps in its own type.
pub(crate) fn check_subset(all: usize, subset: usize) -> Result<usize, String> {
    if subset > all {
        return Err(format!(
            "data subset of {subset} points exceeds the {all} data points"
        ));
    }
    Ok(subset)
}

/// What a call with `n_points` covers (all the points first when the subset is all of them),
/// or the message of the error for any other count.
pub(crate) fn covers(n_points: usize, all: usize, subset: usize) -> Result<Covers, String> {
    if n_points == all {
        Ok(Covers::All)
    } else if n_points == subset {
        Ok(Covers::Subset)
    } else {
        Err(format!(
            "linearize asked for {n_points} data points; the data has {all} (subset {subset})"
        ))
    }
}

/// Which backend to use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendChoice {
    /// A hardware GPU (discrete, integrated or virtual) if one is present, else the CPU. A
    /// software adapter (lavapipe) is used only when `D2REG_ADAPTER` names it: on such a
    /// machine the CPU backend runs the same stages faster on the same cores. Built without
    /// the `gpu` feature: the CPU.
    #[default]
    Auto,
    /// The CPU (rayon).
    Cpu,
    /// The GPU, a software adapter (lavapipe) included; an error if there is no adapter, or
    /// ([`GpuError::NotBuilt`](crate::gpu::GpuError::NotBuilt)) if d2reg was built without its
    /// `gpu` feature.
    Gpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = crate::error::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "gpu" => Ok(Self::Gpu),
            _ => Err(crate::error::Error::InvalidInput(format!(
                "unknown backend '{s}' (expected auto, cpu or gpu)"
            ))),
        }
    }
}

/// What ran a registration.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BackendReport {
    /// `"cpu"`, `"gpu"`, or `"cpu-icp"` (classic ICP, [`crate::icp`]).
    pub kind: String,
    /// CPU threads the backend's CPU work runs on: the CPU backend's stages, or the GPU
    /// backend's field builds where it builds fields with the CPU twin (`None` where it
    /// builds them on the GPU).
    pub threads: Option<usize>,
    /// Adapter name, driver and graphics backend (GPU backend), in one line for people.
    pub adapter: Option<String>,
    /// The same adapter field by field (GPU backend): name, driver, graphics backend, device
    /// type, subgroups, whether it is the host application's device, and the adapters the
    /// headless search skipped and why.
    pub device: Option<crate::gpu::AdapterReport>,
    /// The GPU backend runs on a software adapter, the CPU itself (lavapipe): `auto` never
    /// takes one unless `D2REG_ADAPTER` names it, since the CPU backend runs the same stages
    /// faster on the same cores (BENCHMARKS.md, "GPU backend (lavapipe)").
    pub software: bool,
    /// Why a GPU was not used, when `auto` ran the CPU: each adapter found and why it was
    /// passed over (software, filtered out, too small), or why the GPU failed mid-run.
    pub fallback: Option<String>,
}

/// The stages of one registration, executed by a backend.
///
/// `Send`, so that a registration can run its work, the backend's calls included, inside the
/// thread pool that [`crate::RegistrationOptions::threads`] asks for (`rayon::ThreadPool::install`
/// runs its closure on one of the pool's threads).
pub trait Backend: Send {
    /// What this backend is.
    fn report(&self) -> BackendReport;
    /// Builds the squared distance field of `model`.
    fn build_field(
        &mut self,
        model: Arc<Model>,
        opts: &FieldOptions,
    ) -> Result<SquaredDistanceField, Error>;
    /// Builds the fields of `model` for several options, in order. The default builds them one
    /// after another; the CPU backend builds them side by side, so that one build's serial
    /// parts (binning, layout) overlap the other's parallel scatter.
    fn build_fields(
        &mut self,
        model: Arc<Model>,
        opts: &[FieldOptions],
    ) -> Result<Vec<SquaredDistanceField>, Error> {
        opts.iter()
            .map(|o| self.build_field(model.clone(), o))
            .collect()
    }
    /// Sets the data points (data frame) for the following calls; called once per registration.
    /// Every point is used: calls must pass `n_points = points.len()`.
    fn set_data(&mut self, points: &[Vec3]) -> Result<(), Error> {
        self.set_data_with_subset(points, points.len())
    }
    /// [`set_data`](Self::set_data) where the first `subset` points also serve on their own
    /// (the coarse stages' sample): a call then passes `n_points` = `subset` for them, or
    /// `points.len()` for all. Any other `n_points` is an [`Error::InvalidInput`].
    fn set_data_with_subset(&mut self, points: &[Vec3], subset: usize) -> Result<(), Error>;
    /// Linearizes the first `params.n_points` data points (all, or the subset) at the pose in
    /// `params` and reduces them to normal equations.
    fn linearize(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<LinearSystem, Error>;
    /// Per-point residual norms (negative: no correspondence), for robust scale estimation.
    fn residual_norms(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<Vec<f32>, Error>;
    /// Linearizes the same data at many poses (batched hypotheses).
    fn linearize_batch(
        &mut self,
        field: &SquaredDistanceField,
        params: &[LinearizeParams],
    ) -> Result<Vec<LinearSystem>, Error> {
        params.iter().map(|p| self.linearize(field, p)).collect()
    }
}

/// A backend for `choice`: `Cpu` → [`crate::cpu::CpuBackend`] (with `threads`); `Gpu` →
/// [`crate::gpu::GpuBackend`] on the process's shared headless context
/// (`gpu::GpuContext::shared`), or the error that says why there is none;
/// `Auto` → the GPU on a hardware adapter (`gpu::GpuContext::shared_hardware`), else
/// the CPU, with the reason each adapter was passed over in [`BackendReport::fallback`].
///
/// Built without the `gpu` feature, `Auto` is the CPU and `Gpu` is
/// [`GpuError::NotBuilt`](crate::gpu::GpuError::NotBuilt).
pub fn make_backend(
    choice: BackendChoice,
    threads: Option<usize>,
) -> Result<Box<dyn Backend>, Error> {
    use crate::cpu::CpuBackend;
    #[cfg(feature = "gpu")]
    use crate::gpu::{GpuBackend, GpuContext};
    match choice {
        BackendChoice::Cpu => Ok(Box::new(CpuBackend::new(threads)?)),
        #[cfg(feature = "gpu")]
        BackendChoice::Gpu => Ok(Box::new(GpuBackend::new(GpuContext::shared()?))),
        #[cfg(not(feature = "gpu"))]
        BackendChoice::Gpu => Err(Error::Gpu(crate::gpu::GpuError::NotBuilt)),
        #[cfg(feature = "gpu")]
        BackendChoice::Auto => match GpuContext::shared_hardware() {
            Ok(ctx) => Ok(Box::new(GpuBackend::new(ctx))),
            Err(e) => {
                log::info!("auto: no hardware GPU, using the CPU: {e}");
                Ok(Box::new(
                    CpuBackend::new(threads)?.with_fallback(e.to_string()),
                ))
            }
        },
        // No fallback note: without the feature there is no GPU to pass over, so the report
        // of a CPU run looks the same as under `Cpu`.
        #[cfg(not(feature = "gpu"))]
        BackendChoice::Auto => Ok(Box::new(CpuBackend::new(threads)?)),
    }
}

/// True for GPU failures that the CPU can recover from by running the same registration:
/// out of memory, device loss, and inputs beyond the device's buffer limits even when split
/// over several bindings (not validation errors, which are bugs to report).
pub fn recoverable_on_cpu(e: &Error) -> bool {
    use crate::gpu::GpuError;
    matches!(
        e,
        Error::Gpu(
            GpuError::OutOfMemory { .. } | GpuError::DeviceLost(_) | GpuError::TooLarge { .. }
        )
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Without the `gpu` feature the CPU runs `Auto` and asking for the GPU says why it cannot.
    #[cfg(not(feature = "gpu"))]
    #[test]
    fn without_the_gpu_feature_auto_is_the_cpu_and_gpu_an_error_naming_the_feature() {
        let auto = make_backend(BackendChoice::Auto, Some(1)).unwrap();
        assert_eq!(auto.report().kind, "cpu");
        let e = make_backend(BackendChoice::Gpu, Some(1)).err().unwrap();
        assert!(
            matches!(e, Error::Gpu(crate::gpu::GpuError::NotBuilt)),
            "{e}"
        );
        assert!(e.to_string().contains("`gpu` feature"), "{e}");
        let e = crate::cameras::engine_for(BackendChoice::Gpu)
            .err()
            .unwrap();
        assert!(e.to_string().contains("`gpu` feature"), "{e}");
    }

    #[test]
    fn the_cpu_is_always_there() {
        assert_eq!(
            make_backend(BackendChoice::Cpu, Some(1))
                .unwrap()
                .report()
                .kind,
            "cpu"
        );
    }
}
