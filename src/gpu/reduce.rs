//! Column sums of a row-major `f32` matrix on the GPU (`shaders/reduce.wgsl`), the second-level
//! reduction of per-workgroup partial sums. The GPU sums groups of rows in `f32`; the host adds
//! the groups' results in `f64`.

use super::buffers::{chunk_ranges, map_and_copy, upload_storage, upload_uniform, zeroed};
use super::shaders::ShaderModuleId;
use super::{GpuContext, GpuError};

/// Uniform parameters of `shaders/reduce.wgsl` (`ReduceParams` there; a test checks the layout).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ReduceParams {
    /// Rows in the input.
    pub rows: u32,
    /// Floats per row.
    pub width: u32,
    /// Rows summed by one workgroup.
    pub rows_per_group: u32,
    /// Padding to 16 bytes (uniform buffers).
    pub _pad: u32,
}

/// Rows one workgroup sums at least (a few per invocation, so the tree's cost is amortised).
const MIN_ROWS_PER_GROUP: u32 = 2048;

/// CPU twin of [`column_sums`]: the `width` column sums of `data` (row-major), in `f64`.
///
/// # Errors
/// [`GpuError::InvalidInput`] when `width` is 0 or does not divide `data.len()`.
pub fn column_sums_cpu(data: &[f32], width: usize) -> Result<Vec<f64>, GpuError> {
    check_shape(data.len(), width)?;
    let mut out = vec![0.0f64; width];
    for row in data.chunks_exact(width) {
        for (o, &v) in out.iter_mut().zip(row) {
            *o += f64::from(v);
        }
    }
    Ok(out)
}

fn check_shape(len: usize, width: usize) -> Result<(), GpuError> {
    if width == 0 || len % width != 0 {
        return Err(GpuError::InvalidInput(format!(
            "column_sums: {len} floats are not whole rows of width {width}"
        )));
    }
    if width > u32::MAX as usize || len / width > u32::MAX as usize {
        return Err(GpuError::InvalidInput(format!(
            "column_sums: {} rows of width {width} exceed u32 indexing",
            len / width
        )));
    }
    Ok(())
}

/// The `width` column sums of the row-major matrix `data`, computed on the GPU.
///
/// Data larger than one storage binding is split into chunks of whole rows. Each workgroup sums
/// a block of rows in `f32` (a per-invocation running sum, then a tree of 256); the host adds
/// the blocks in `f64`, so the relative error is about `1e-7 * (rows per block / 256)`.
///
/// # Errors
/// [`GpuError::InvalidInput`] when `width` is 0 or does not divide `data.len()`; GPU errors
/// (out of memory, validation, device lost) otherwise.
pub fn column_sums(ctx: &GpuContext, data: &[f32], width: usize) -> Result<Vec<f64>, GpuError> {
    check_shape(data.len(), width)?;
    let mut total = vec![0.0f64; width];
    let max = ctx.limits().max_storage_buffer_binding_size;
    for range in chunk_ranges(data.len(), 4, width, max)? {
        let chunk = &data[range];
        let input = upload_storage(ctx, "reduce input", chunk, wgpu::BufferUsages::empty())?;
        let part = column_sums_of_buffer(ctx, &input, (chunk.len() / width) as u32, width as u32)?;
        for (t, p) in total.iter_mut().zip(part) {
            *t += p;
        }
    }
    Ok(total)
}

/// Column sums of the first `rows` rows of `width` floats in `input` (a storage buffer with
/// `COPY_SRC`), reduced on the GPU and finished on the host in `f64`.
pub(crate) fn column_sums_of_buffer(
    ctx: &GpuContext,
    input: &wgpu::Buffer,
    rows: u32,
    width: u32,
) -> Result<Vec<f64>, GpuError> {
    if rows == 0 {
        return Ok(vec![0.0; width as usize]);
    }
    let sums = PreparedColumnSums::new(ctx, input, rows, width)?;
    let mut encoder = ctx
        .device()
        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("reduce"),
        });
    sums.record(&mut encoder);
    ctx.submit_and_wait(ShaderModuleId::Reduce.name(), encoder)?;
    sums.read(ctx)
}

/// The second-level reduction of one buffer, prepared once: its parameters, output, read-back
/// buffer, pipeline and bind group. The linearize stage keeps one per large data chunk and
/// records it into the submission of the pass that fills its input, so that an iteration costs
/// one submission and one map per chunk and allocates nothing on the GPU.
pub(crate) struct PreparedColumnSums {
    width: u32,
    groups: u32,
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    output: wgpu::Buffer,
    staging: wgpu::Buffer,
    /// Bound in `bind_group`; kept so that its lifetime is visibly this struct's.
    _params: wgpu::Buffer,
}

impl PreparedColumnSums {
    /// Prepares the sums of the first `rows` (at least one) rows of `width` floats in `input`.
    pub(crate) fn new(
        ctx: &GpuContext,
        input: &wgpu::Buffer,
        rows: u32,
        width: u32,
    ) -> Result<Self, GpuError> {
        let max_groups = ctx.limits().max_compute_workgroups_per_dimension.max(1);
        let rows_per_group = MIN_ROWS_PER_GROUP.max(rows.max(1).div_ceil(max_groups));
        let groups = rows.max(1).div_ceil(rows_per_group);
        let params = ReduceParams {
            rows,
            width,
            rows_per_group,
            _pad: 0,
        };
        let out_bytes = groups as u64 * width as u64 * 4;
        let output = zeroed(
            ctx,
            "reduce output",
            out_bytes,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        )?;
        let staging = zeroed(
            ctx,
            "reduce read-back",
            out_bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT),
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        )?;
        let uniform = upload_uniform(ctx, "reduce params", &params)?;
        let pipeline = ctx.pipeline(ShaderModuleId::Reduce, "column_sums")?;
        let bind_group = ctx.scoped(ShaderModuleId::Reduce.name(), 0, || {
            ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("reduce"),
                layout: &pipeline.get_bind_group_layout(0),
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: input.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: output.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: uniform.as_entire_binding(),
                    },
                ],
            })
        })?;
        Ok(Self {
            width,
            groups,
            pipeline,
            bind_group,
            output,
            staging,
            _params: uniform,
        })
    }

    /// Records the reduction and the copy of its per-group sums to the read-back buffer.
    pub(crate) fn record(&self, encoder: &mut wgpu::CommandEncoder) {
        super::buffers::record_dispatch(
            encoder,
            "reduce",
            &self.pipeline,
            &self.bind_group,
            [self.groups, 1, 1],
        );
        let bytes = self.groups as u64 * self.width as u64 * 4;
        encoder.copy_buffer_to_buffer(&self.output, 0, &self.staging, 0, bytes);
    }

    /// After the recorded work was submitted: the column sums, the groups added in `f64`.
    pub(crate) fn read(&self, ctx: &GpuContext) -> Result<Vec<f64>, GpuError> {
        let width = self.width as usize;
        let bytes = (self.groups as usize * width * 4) as u64;
        let partials: Vec<f32> = map_and_copy(ctx, &self.staging, bytes)?;
        let mut total = vec![0.0f64; width];
        for row in partials.chunks_exact(width) {
            for (t, &p) in total.iter_mut().zip(row) {
                *t += f64::from(p);
            }
        }
        Ok(total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bind_group_the_shader_rejects_is_an_error_naming_the_shader() {
        // A real module through the backend's own path: an input buffer without STORAGE usage
        // cannot be bound to reduce.wgsl; the error scope turns wgpu's validation error into a
        // value that names the module, and the device stays usable.
        let Ok(ctx) = crate::gpu::testing::shared_context() else {
            assert!(!crate::gpu::testing::gpu_required(), "no adapter");
            return;
        };
        let input = ctx.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some("not a storage buffer"),
            size: 4 * 40,
            usage: wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        match PreparedColumnSums::new(&ctx, &input, 10, 4) {
            Err(GpuError::Validation { shader, message }) => {
                assert_eq!(shader, ShaderModuleId::Reduce.name());
                assert!(!message.is_empty());
            }
            Err(e) => panic!("expected a validation error, got {e:?}"),
            Ok(_) => panic!("expected a validation error, got a bind group"),
        }
        let data: Vec<f32> = (0..40).map(|i| i as f32).collect();
        let sums = column_sums(&ctx, &data, 4).unwrap();
        assert_eq!(sums, column_sums_cpu(&data, 4).unwrap());
    }
}
