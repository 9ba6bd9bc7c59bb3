//! The likelihood stage on the GPU (`shaders/pose_likelihood.wgsl`), twin of
//! [`super::pose_likelihood::log_likelihoods`]. Buffers are made once and grown when a call
//! needs more; each call uploads the particles and the pairs' inputs, dispatches one invocation
//! per particle and reads back one f32 each.

use crate::gpu::buffers::{record_dispatch, zeroed};
use crate::gpu::shaders::ShaderModuleId;
use crate::gpu::{GpuContext, GpuError};

use super::pose_likelihood::{LikelihoodParams, PairInput, Particle};

/// Invocations per workgroup (`LIKELIHOOD_WG` in the shader).
pub const LIKELIHOOD_WG: u32 = 64;

struct Buffers {
    capacity: usize,
    pairs: usize,
    particles: wgpu::Buffer,
    inputs: wgpu::Buffer,
    output: wgpu::Buffer,
    staging: wgpu::Buffer,
    params: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
}

/// The GPU likelihood stage on a context.
pub struct GpuLikelihood {
    ctx: GpuContext,
    buffers: Option<Buffers>,
}

impl GpuLikelihood {
    /// The stage on `ctx` (the pipeline compiles at the first call).
    pub fn new(ctx: GpuContext) -> Self {
        Self { ctx, buffers: None }
    }

    /// The context it runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    fn ensure(&mut self, particles: usize, pairs: usize) -> Result<(), GpuError> {
        if let Some(b) = &self.buffers {
            if b.capacity >= particles && b.pairs >= pairs {
                return Ok(());
            }
        }
        let ctx = &self.ctx;
        let capacity = particles.max(1).next_power_of_two();
        let pairs = pairs.max(1).next_power_of_two();
        let id = ShaderModuleId::PoseLikelihood;
        let storage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        let p = zeroed(
            ctx,
            "pose_likelihood particles",
            (capacity * std::mem::size_of::<Particle>()) as u64,
            storage,
        )?;
        let i = zeroed(
            ctx,
            "pose_likelihood inputs",
            (pairs * std::mem::size_of::<PairInput>()) as u64,
            storage,
        )?;
        let o = zeroed(
            ctx,
            "pose_likelihood output",
            (capacity * 4) as u64,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        )?;
        let s = zeroed(
            ctx,
            "pose_likelihood read-back",
            (capacity * 4) as u64,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        )?;
        let u = zeroed(
            ctx,
            "pose_likelihood params",
            std::mem::size_of::<LikelihoodParams>() as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        )?;
        let pipeline = ctx.pipeline(id, "log_likelihoods")?;
        let bind_group = ctx.scoped(id.name(), 0, || {
            ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("pose_likelihood"),
                layout: &pipeline.get_bind_group_layout(0),
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: p.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: i.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: o.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 3,
                        resource: u.as_entire_binding(),
                    },
                ],
            })
        })?;
        self.buffers = Some(Buffers {
            capacity,
            pairs,
            particles: p,
            inputs: i,
            output: o,
            staging: s,
            params: u,
            bind_group,
        });
        Ok(())
    }

    /// `log p(ζ_j | ζ_i, T)` of every particle, particle `n` against `inputs[n / per_pair]`.
    ///
    /// # Errors
    /// [`GpuError::InvalidInput`] when `inputs` has fewer pairs than the particles need;
    /// [`GpuError::TooLarge`] past the device's workgroup or buffer limits; out of memory,
    /// device lost, validation.
    pub fn log_likelihoods(
        &mut self,
        particles: &[Particle],
        inputs: &[PairInput],
        params: &LikelihoodParams,
    ) -> Result<Vec<f32>, GpuError> {
        let n = particles.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        let per = params.per_pair.max(1) as usize;
        if inputs.len() < n.div_ceil(per) || params.n_particles as usize != n {
            return Err(GpuError::InvalidInput(format!(
                "pose_likelihood: {n} particles ({} in params) at {per} per pair need {} pair \
                 inputs, got {}",
                params.n_particles,
                n.div_ceil(per),
                inputs.len()
            )));
        }
        let groups = (n as u32).div_ceil(LIKELIHOOD_WG);
        let max = self.ctx.limits().max_compute_workgroups_per_dimension;
        if groups > max {
            return Err(GpuError::TooLarge {
                what: format!("pose_likelihood: {n} particles in one dispatch"),
                bytes: groups as u64,
                limit: max as u64,
            });
        }
        self.ensure(n, inputs.len())?;
        let ctx = &self.ctx;
        let b = self.buffers.as_ref().expect("ensured");
        let id = ShaderModuleId::PoseLikelihood;
        let pipeline = ctx.pipeline(id, "log_likelihoods")?;
        let bytes = (n * 4) as u64;
        let encoder = ctx.scoped(id.name(), bytes, || {
            let q = ctx.queue();
            q.write_buffer(&b.particles, 0, bytemuck::cast_slice(particles));
            q.write_buffer(&b.inputs, 0, bytemuck::cast_slice(inputs));
            q.write_buffer(&b.params, 0, bytemuck::bytes_of(params));
            let mut encoder =
                ctx.device()
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                        label: Some("pose_likelihood"),
                    });
            record_dispatch(
                &mut encoder,
                "pose_likelihood",
                &pipeline,
                &b.bind_group,
                [groups, 1, 1],
            );
            encoder.copy_buffer_to_buffer(&b.output, 0, &b.staging, 0, bytes);
            encoder
        })?;
        ctx.submit_and_wait(id.name(), encoder)?;
        crate::gpu::buffers::map_and_copy(ctx, &b.staging, bytes)
    }
}
