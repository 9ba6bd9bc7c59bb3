//! The interface of the stages, shared by the registration loop and every backend
//! ([`crate::Backend`]): the per-iteration parameters that go to a stage ([`LinearizeParams`],
//! the uniform of `shaders/linearize.wgsl`) and the normal equations that come back
//! ([`LinearSystem`], unpacked from [`PARTIAL_LEN`] partial sums).
//!
//! Why a module of its own: the CPU backend ([`crate::cpu`]) and the GPU backend
//! ([`crate::gpu`]) both implement the stages, and neither should depend on the other for the
//! types of its interface.

use bytemuck::{Pod, Zeroable};
use nalgebra::{Isometry3, Matrix6, Vector6};

use crate::error::Error;
use crate::metric::{Metric, RobustKernel};

/// Floats in one partial sum (WGSL `PARTIAL_LEN`): 21 (H, upper triangle row-major) + 6 (b) +
/// cost + inliers + Σ|x − f|² + 2 padding.
pub const PARTIAL_LEN: usize = 32;

/// The per-iteration uniform of the linearize stage (80 bytes; WGSL `LinearizeParams`).
///
/// The fields are public because this is the shader boundary: the struct is uploaded as it is
/// (`Pod`), and `tests/gpu_layout.rs` checks each field's offset against the WGSL struct.
/// Make it with [`LinearizeParams::new`], which takes the [`Metric`] and [`RobustKernel`]
/// enums; the `u32` codes exist only for the shader. Both backends refuse a value whose codes
/// name no metric or kernel ([`LinearizeParams::check`]) rather than run a default.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct LinearizeParams {
    /// Rows of `[R | t]`: `x_i = rows[i].xyz · q + rows[i].w`.
    pub rows: [[f32; 4]; 3],
    /// Squared maximum correspondence distance.
    pub max_dist2: f32,
    /// Robust kernel scale.
    pub scale: f32,
    /// [`Metric::code`] of the metric ([`LinearizeParams::metric`] reads it back).
    pub metric: u32,
    /// [`RobustKernel::code`] of the kernel ([`LinearizeParams::kernel`] reads it back).
    pub kernel: u32,
    /// Number of data points.
    pub n_points: u32,
    /// Padding to the WGSL struct's 16-byte size multiple: always zero, read by nobody. (Public
    /// only so that the layout test can take its offset.)
    pub pad: [u32; 3],
}

impl LinearizeParams {
    /// Parameters for pose `t` (field frame ← data frame): correspondences within `max_dist`,
    /// rows of `metric`, weights of `kernel` at scale `scale`, over the first `n_points` data
    /// points.
    pub fn new(
        t: &Isometry3<f64>,
        max_dist: f32,
        metric: Metric,
        kernel: RobustKernel,
        scale: f32,
        n_points: u32,
    ) -> Self {
        let r = t.rotation.to_rotation_matrix();
        let tr = t.translation.vector;
        let row = |i: usize| {
            [
                r[(i, 0)] as f32,
                r[(i, 1)] as f32,
                r[(i, 2)] as f32,
                tr[i] as f32,
            ]
        };
        Self {
            rows: [row(0), row(1), row(2)],
            max_dist2: max_dist * max_dist,
            scale,
            metric: metric.code(),
            kernel: kernel.code(),
            n_points,
            pad: [0; 3],
        }
    }

    /// The metric whose code [`Self::metric`](field@Self::metric) holds, if any.
    pub fn metric(&self) -> Option<Metric> {
        Metric::from_code(self.metric)
    }

    /// The kernel whose code [`Self::kernel`](field@Self::kernel) holds, if any.
    pub fn kernel(&self) -> Option<RobustKernel> {
        RobustKernel::from_code(self.kernel)
    }

    /// `Ok` if the codes name a metric and a kernel. The stages themselves (both twins) treat
    /// any other metric code as the quadric and any other kernel code as none, as the shader's
    /// `switch` defaults do; the backends call this first so that a value written field by
    /// field with a wrong code is an error, not a silent quadric.
    ///
    /// # Errors
    /// [`Error::InvalidInput`] naming the code.
    pub fn check(&self) -> Result<(), Error> {
        if self.metric().is_none() {
            return Err(Error::InvalidInput(format!(
                "linearize parameters: metric code {} names no metric (0 point, 1 plane, 2 \
                 quadric)",
                self.metric
            )));
        }
        if self.kernel().is_none() {
            return Err(Error::InvalidInput(format!(
                "linearize parameters: kernel code {} names no robust kernel (0 to 4)",
                self.kernel
            )));
        }
        Ok(())
    }
}

/// The reduced normal equations of one iteration, in f64.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearSystem {
    /// `Σ w JᵀJ` (symmetric).
    pub h: Matrix6<f64>,
    /// `Σ w Jᵀ r`.
    pub b: Vector6<f64>,
    /// `Σ ρ(e)` over inliers.
    pub cost: f64,
    /// Number of data points with a correspondence within the maximum distance.
    pub inliers: u64,
    /// `Σ |x − f|²` over inliers (for the inlier RMSE).
    pub sq_dist: f64,
}

impl LinearSystem {
    /// Unpacks a reduced partial-sum vector (the layout of [`PARTIAL_LEN`]).
    pub fn from_partial(p: &[f64; PARTIAL_LEN]) -> Self {
        let mut h = Matrix6::zeros();
        let mut k = 0;
        for i in 0..6 {
            for j in i..6 {
                h[(i, j)] = p[k];
                h[(j, i)] = p[k];
                k += 1;
            }
        }
        Self {
            h,
            b: Vector6::from_column_slice(&p[21..27]),
            cost: p[27],
            inliers: p[28].round() as u64,
            sq_dist: p[29],
        }
    }
}
