//! Buffer helpers: upload, zeroed storage, read-back, and chunking of data larger than one
//! storage binding.
//!
//! Every allocation runs inside an out-of-memory error scope and checks the device's limits first,
//! so a buffer that cannot exist is a [`GpuError`] naming it, not a wgpu panic.

use std::ops::Range;

use super::{GpuContext, GpuError};

/// wgpu rejects zero-sized bindings; empty buffers get this many bytes instead.
const MIN_BUFFER_BYTES: u64 = 16;

fn check_size(ctx: &GpuContext, what: &str, bytes: u64, binding: bool) -> Result<(), GpuError> {
    let limits = ctx.limits();
    if bytes > limits.max_buffer_size {
        return Err(GpuError::TooLarge {
            what: what.to_string(),
            bytes,
            limit: limits.max_buffer_size,
        });
    }
    let max_binding = limits.max_storage_buffer_binding_size;
    if binding && bytes > max_binding {
        return Err(GpuError::TooLarge {
            what: what.to_string(),
            bytes,
            limit: max_binding,
        });
    }
    Ok(())
}

/// Uploads `data` into a new storage buffer (usage `STORAGE | COPY_DST | COPY_SRC | extra`).
///
/// # Errors
/// [`GpuError::TooLarge`] when `data` exceeds `max_storage_buffer_binding_size` (split it with
/// [`chunk_ranges`] first), [`GpuError::OutOfMemory`] when the allocation fails.
pub fn upload_storage<T: bytemuck::Pod>(
    ctx: &GpuContext,
    label: &str,
    data: &[T],
    extra: wgpu::BufferUsages,
) -> Result<wgpu::Buffer, GpuError> {
    let bytes: &[u8] = bytemuck::cast_slice(data);
    check_size(ctx, label, bytes.len() as u64, true)?;
    let usage = wgpu::BufferUsages::STORAGE
        | wgpu::BufferUsages::COPY_DST
        | wgpu::BufferUsages::COPY_SRC
        | extra;
    if bytes.is_empty() {
        return zeroed(ctx, label, MIN_BUFFER_BYTES, usage);
    }
    let buffer = zeroed(ctx, label, bytes.len() as u64, usage)?;
    write(ctx, label, &buffer, bytes)?;
    Ok(buffer)
}

/// Writes `bytes` at the start of `buffer` through the queue (padded to 4 bytes).
///
/// `create_buffer_init` is not used: it panics when the device is lost, where this returns an
/// error.
fn write(
    ctx: &GpuContext,
    label: &str,
    buffer: &wgpu::Buffer,
    bytes: &[u8],
) -> Result<(), GpuError> {
    let rem = bytes.len() % wgpu::COPY_BUFFER_ALIGNMENT as usize;
    ctx.scoped(label, bytes.len() as u64, || {
        if rem == 0 {
            ctx.queue().write_buffer(buffer, 0, bytes);
        } else {
            let mut padded = bytes.to_vec();
            padded.resize(bytes.len() + wgpu::COPY_BUFFER_ALIGNMENT as usize - rem, 0);
            ctx.queue().write_buffer(buffer, 0, &padded);
        }
    })
}

/// A uniform buffer holding `value` (usage `UNIFORM | COPY_DST`, so it can be rewritten with
/// `queue.write_buffer` each iteration).
///
/// # Errors
/// [`GpuError::OutOfMemory`] when the allocation fails.
pub fn upload_uniform<T: bytemuck::Pod>(
    ctx: &GpuContext,
    label: &str,
    value: &T,
) -> Result<wgpu::Buffer, GpuError> {
    let bytes = bytemuck::bytes_of(value);
    let buffer = zeroed(
        ctx,
        label,
        bytes.len() as u64,
        wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    )?;
    write(ctx, label, &buffer, bytes)?;
    Ok(buffer)
}

/// A zero-filled buffer of `bytes` bytes (at least 16) with `usage`.
///
/// # Errors
/// [`GpuError::TooLarge`] when `bytes` exceeds the device's limits for a storage binding (if
/// `usage` has `STORAGE`) or a buffer; [`GpuError::OutOfMemory`] when the allocation fails.
pub fn zeroed(
    ctx: &GpuContext,
    label: &str,
    bytes: u64,
    usage: wgpu::BufferUsages,
) -> Result<wgpu::Buffer, GpuError> {
    let bytes = bytes.max(MIN_BUFFER_BYTES).next_multiple_of(4);
    check_size(
        ctx,
        label,
        bytes,
        usage.contains(wgpu::BufferUsages::STORAGE),
    )?;
    ctx.scoped(label, bytes, || {
        ctx.device().create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes,
            usage,
            // wgpu zero-initialises buffers that are not mapped at creation.
            mapped_at_creation: false,
        })
    })
}

/// Copies `count` elements of `T` starting at byte `offset` of `src` (which needs `COPY_SRC`)
/// back to the host. Blocks until the GPU has finished all work submitted before it that
/// writes `src`.
///
/// # Errors
/// [`GpuError::Map`] when mapping fails, [`GpuError::DeviceLost`] if the device was lost,
/// [`GpuError::Validation`] for an out-of-range copy.
pub fn read_back<T: bytemuck::Pod>(
    ctx: &GpuContext,
    src: &wgpu::Buffer,
    offset: u64,
    count: usize,
) -> Result<Vec<T>, GpuError> {
    let bytes = (count * std::mem::size_of::<T>()) as u64;
    if bytes == 0 {
        return Ok(Vec::new());
    }
    // Copies and maps need 4-byte multiples.
    let padded = bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
    let staging = zeroed(
        ctx,
        "read-back staging",
        padded,
        wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
    )?;
    let mut encoder = ctx
        .device()
        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("read-back"),
        });
    encoder.copy_buffer_to_buffer(src, offset, &staging, 0, padded);
    ctx.submit_and_wait("read-back copy", encoder)?;
    map_and_copy(ctx, &staging, bytes)
}

/// Maps `staging` (a `MAP_READ` buffer whose writes have been submitted) and copies its first
/// `bytes` bytes out as `T`s.
pub(crate) fn map_and_copy<T: bytemuck::Pod>(
    ctx: &GpuContext,
    staging: &wgpu::Buffer,
    bytes: u64,
) -> Result<Vec<T>, GpuError> {
    let padded = bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
    let slice = staging.slice(0..padded);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        // The receiver lives until after the poll below; a send error cannot happen.
        let _ = tx.send(r);
    });
    // Waits for the map callback of this buffer (and any other work queued before it).
    ctx.device()
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| GpuError::Map(format!("waiting for the read-back map: {e}")))?;
    ctx.check_lost()?;
    let mapped = match rx.try_recv() {
        Ok(r) => Ok(r),
        // Another thread's poll may have run our callback's work but not yet delivered it;
        // block until it arrives.
        Err(_) => rx.recv(),
    };
    match mapped {
        Ok(Ok(())) => {}
        Ok(Err(e)) => {
            // A host application's lost device fails the map without saying why.
            ctx.host_device_lost("a failed read-back map")?;
            return Err(GpuError::Map(format!("map_async failed: {e}")));
        }
        Err(_) => return Err(GpuError::Map("map callback dropped".into())),
    }
    let out = {
        let view = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Map(format!("get_mapped_range: {e}")))?;
        // pod_collect_to_vec copies, so the mapped bytes need no particular alignment.
        bytemuck::pod_collect_to_vec::<u8, T>(&view[..bytes as usize])
    };
    staging.unmap();
    Ok(out)
}

/// Splits `len` elements of `elem_bytes` bytes each into consecutive ranges of whole elements,
/// each at most `max_bytes` long, so that every range fits one storage binding.
///
/// Pass the device's `limits().max_storage_buffer_binding_size`. With `group` > 1 every range
/// except the last holds a multiple of `group` elements (rows of a matrix, points of a
/// workgroup).
///
/// # Errors
/// [`GpuError::TooLarge`] when one group of elements is already larger than `max_bytes`.
pub fn chunk_ranges(
    len: usize,
    elem_bytes: usize,
    group: usize,
    max_bytes: u64,
) -> Result<Vec<Range<usize>>, GpuError> {
    let group = group.max(1);
    let group_bytes = (elem_bytes * group) as u64;
    if group_bytes == 0 {
        return Err(GpuError::InvalidInput(
            "chunk_ranges: element size must be positive".into(),
        ));
    }
    if group_bytes > max_bytes {
        return Err(GpuError::TooLarge {
            what: format!("a group of {group} elements of {elem_bytes} bytes"),
            bytes: group_bytes,
            limit: max_bytes,
        });
    }
    let per_chunk = (max_bytes / group_bytes) as usize * group;
    let mut out = Vec::new();
    let mut start = 0;
    while start < len {
        let end = (start + per_chunk).min(len);
        out.push(start..end);
        start = end;
    }
    Ok(out)
}

/// Runs one compute pass to completion: binds `entries` as group 0 of `pipeline`, records it
/// over `groups` workgroups and waits for it, inside the context's error scopes under the name
/// `module` (so a validation error names the shader). The single-dispatch stages (field build,
/// residual norms, second-level reduction) go through here.
pub(crate) fn dispatch_and_wait(
    ctx: &GpuContext,
    module: &str,
    label: &str,
    pipeline: &wgpu::ComputePipeline,
    entries: &[wgpu::BindGroupEntry],
    groups: [u32; 3],
) -> Result<(), GpuError> {
    let encoder = ctx.scoped(module, 0, || {
        let bind_group = ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &pipeline.get_bind_group_layout(0),
            entries,
        });
        let mut encoder = ctx
            .device()
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        record_dispatch(&mut encoder, label, pipeline, &bind_group, groups);
        encoder
    })?;
    ctx.submit_and_wait(module, encoder)
}

/// Records one compute pass into `encoder`: `pipeline` with `bind_group` 0 over `groups`
/// workgroups. Every dispatch of the backend goes through here.
pub fn record_dispatch(
    encoder: &mut wgpu::CommandEncoder,
    label: &str,
    pipeline: &wgpu::ComputePipeline,
    bind_group: &wgpu::BindGroup,
    groups: [u32; 3],
) {
    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: Some(label),
        timestamp_writes: None,
    });
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, bind_group, &[]);
    pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_everything_and_respect_the_limit() {
        for (len, elem, group, max) in [
            (0usize, 4usize, 1usize, 64u64),
            (1, 4, 1, 4),
            (100, 12, 1, 120),
            (1000, 12, 7, 1000),
            (1001, 4, 256, 4096),
        ] {
            let r = chunk_ranges(len, elem, group, max).unwrap();
            let mut next = 0;
            for (i, c) in r.iter().enumerate() {
                assert_eq!(c.start, next);
                assert!(c.end > c.start);
                assert!((c.len() * elem) as u64 <= max);
                if i + 1 < r.len() {
                    assert_eq!(c.len() % group, 0);
                }
                next = c.end;
            }
            assert_eq!(next, len);
        }
    }

    #[test]
    fn a_group_larger_than_the_limit_is_an_error() {
        let e = chunk_ranges(10, 16, 4, 32).unwrap_err();
        assert!(
            matches!(
                e,
                GpuError::TooLarge {
                    bytes: 64,
                    limit: 32,
                    ..
                }
            ),
            "{e}"
        );
    }
}
