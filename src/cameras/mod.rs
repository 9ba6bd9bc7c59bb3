//! Multi-camera pose estimation: the relative poses of depth cameras that watch one moving
//! object, from their synchronised observations of it.
//!
//! Two estimators on one measurement model ([`sensor`]: normalised image coordinates and a
//! range, with Gaussian noise σ_image and σ_depth):
//! - [`filter`]: the particle filters of Ueda, Nikolaidis, Kamol, Hayashi and Arai, one per
//!   camera pair, with sampling from measurements, the three-camera constraint
//!   `ⁱT_j = ⁱT_k ᵏT_j` and a sigma-point likelihood ([`pose_likelihood`], a GPU stage with
//!   this CPU twin: `shaders/pose_likelihood.wgsl`, [`gpu`]).
//! - [`ml`]: the maximum-likelihood solution, a bundle adjustment over the cameras and the
//!   object's positions with the points eliminated (Schur complement), started from weighted
//!   Kabsch per pair or from the filter's output.
//!
//! [`sim`] is the room of the paper's evaluation, [`observations`] the file format users write
//! from their own cameras, [`eval`] the errors against a truth and the paper's grid.
//!
//! Frames: `ⁱT_j` is camera-i-from-camera-j (maps points in camera j's frame into camera i's);
//! covariances are of left increments `ξ = (ω, v)`, rotation first, as in [`crate::se3`].

pub mod error;
pub mod eval;
pub mod filter;
#[cfg(feature = "gpu")]
pub mod gpu;
pub mod ml;
pub mod observations;
#[cfg(feature = "png")]
pub mod png;
pub mod pose_likelihood;
pub mod sensor;
pub mod sim;
pub mod table;

pub use error::CamerasError;
pub use filter::{FilterOptions, LikelihoodEngine, ParticleFilter};
pub use ml::{MlOptions, MlSolution, Robust};
pub use observations::{Observation, Observations};
pub use sensor::{Measurement, Noise};
pub use sim::{simulate, SimOptions, Truth};

use nalgebra::{Isometry3, Matrix6};

/// A relative pose `ⁱT_j` and the covariance of its left increments (rotation first).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelativePose {
    /// `ⁱT_j`.
    pub transform: Isometry3<f64>,
    /// 6x6 covariance of `ξ` in `ⁱT_j ← Exp(ξ) ⁱT_j`.
    pub covariance: Matrix6<f64>,
}

impl RelativePose {
    /// `ʲT_i` with its covariance: `ξ' = −Ad(ʲT_i) ξ`.
    pub fn inverse(&self) -> Self {
        let inv = self.transform.inverse();
        let ad = crate::se3::adjoint(&inv);
        Self {
            transform: inv,
            covariance: ad * self.covariance * ad.transpose(),
        }
    }
}

/// The likelihood engine for a backend choice, with the registration's rules: `Cpu` the CPU
/// twin; `Gpu` the shared GPU context (a software adapter included) or the error saying why
/// there is none; `Auto` a hardware GPU if there is one, else the CPU, with the reason.
///
/// # Errors
/// [`crate::Error::Gpu`] for `Gpu` without an adapter.
pub fn engine_for(
    choice: crate::BackendChoice,
) -> Result<(LikelihoodEngine, Option<String>), crate::Error> {
    #[cfg(feature = "gpu")]
    use crate::gpu::GpuContext;
    match choice {
        crate::BackendChoice::Cpu => Ok((LikelihoodEngine::Cpu, None)),
        #[cfg(feature = "gpu")]
        crate::BackendChoice::Gpu => Ok((
            LikelihoodEngine::Gpu(gpu::GpuLikelihood::new(GpuContext::shared()?)),
            None,
        )),
        #[cfg(not(feature = "gpu"))]
        crate::BackendChoice::Gpu => Err(crate::gpu::GpuError::NotBuilt.into()),
        #[cfg(feature = "gpu")]
        crate::BackendChoice::Auto => match GpuContext::shared_hardware() {
            Ok(ctx) => Ok((LikelihoodEngine::Gpu(gpu::GpuLikelihood::new(ctx)), None)),
            Err(e) => Ok((LikelihoodEngine::Cpu, Some(e.to_string()))),
        },
        #[cfg(not(feature = "gpu"))]
        crate::BackendChoice::Auto => Ok((LikelihoodEngine::Cpu, None)),
    }
}
