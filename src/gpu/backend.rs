//! [`GpuBackend`]: the registration stages on wgpu, implementing [`crate::backend::Backend`].
//!
//! Stage by stage, with the CPU twin each shader computes the same function as:
//!
//! | stage | shader | CPU twin |
//! |---|---|---|
//! | field build | `shaders/field_build.wgsl` | `crate::cpu::field_build::field_build_brick` |
//! | linearize | `shaders/linearize.wgsl` | `crate::cpu::linearize::linearize_point` (with `crate::field::lookup`, `crate::field::descend`, `crate::cpu::linearize::accumulate`) |
//! | residual norms | `shaders/linearize.wgsl` (`residual_norms`) | `crate::cpu::linearize::residual_norms` |
//!
//! Data movement per registration: [`Backend::set_data`] uploads the data points once (sorted
//! along a Morton curve, so that neighbouring invocations read neighbouring cells; the sums do not
//! depend on the order beyond rounding, and per-point outputs are put back in the caller's
//! order). Each field is uploaded (or built) once and cached by its id. Per iteration only the
//! pose goes up (80 bytes per pose) and only one row of 32 partial sums per workgroup comes
//! back; the host adds them in `f64`. Where one pose spans more than `GPU_REDUCE_ABOVE`
//! workgroups, `shaders/reduce.wgsl` first sums those rows on the device, recorded in the same
//! submission with buffers prepared once per data chunk: either way an iteration is one
//! submission and one map per data chunk, with no GPU allocation.
//!
//! A field's device copy is found by [`SquaredDistanceField::id`]: build a new field rather than
//! editing one in place, or the device keeps the old contents.
//!
//! Limits: a storage binding holds at most `max_storage_buffer_binding_size` bytes (128 MiB on
//! lavapipe, usually 2-4 GiB on real GPUs). Larger inputs are split:
//! - Data points: into chunks of at most one binding each, one dispatch per chunk; the host adds
//!   the chunks' partial sums.
//! - Field arrays (top grid, cells, model points at 48 bytes each, neighbour graph): an array
//!   larger than one binding is uploaded as up to [`MAX_FIELD_PARTS`] buffers of equal length,
//!   and such a field is linearized by the `*Split` shader modules, whose accessors
//!   (`shaders/field_access_split.wgsl`) pick the binding by index range; `lookup` and `descend`
//!   read the same elements as with one binding (`shaders/field_access.wgsl`), so the results
//!   are those of the CPU twin either way. On lavapipe that is up to 512 MiB per array: about
//!   11M model points. The split modules bind [`SPLIT_STORAGE_BUFFERS`] storage buffers per
//!   shader stage.
//! - The GPU field build reads its inputs (model points, the binning) through accessors that
//!   split those larger than one binding the same way (`shaders/field_build_access_split.wgsl`),
//!   and writes cells larger than one binding in runs of whole bricks, one dispatch and buffer
//!   per binding (read by the linearize stage as a split field). Only a field the build cannot
//!   bind (see [`GpuBackend::build_field_gpu`]) is built by the CPU twin and split for the
//!   linearize stage.
//!
//! An array that even [`MAX_FIELD_PARTS`] bindings cannot hold, or that needs splitting on a
//! device with fewer than [`SPLIT_STORAGE_BUFFERS`] storage buffers per stage, gives
//! [`GpuError::TooLarge`] naming the array, its bytes and the limit; so does any single buffer
//! above `max_buffer_size`. Tests lower the binding limit with
//! `GpuContext::with_storage_binding_limit` to run the split paths on small inputs.

use std::sync::Arc;

use glam::Vec3;

use super::buffers::{map_and_copy, upload_storage, upload_uniform, zeroed};
use super::shaders::ShaderModuleId;
use super::{GpuContext, GpuError};
use crate::backend::{check_subset, covers, Backend, BackendReport, Covers};
// The GPU field build bins the model with the CPU twin's planner (one definition of the grid's
// layout for both), and builds a field with the CPU twin where the device cannot hold it: the
// one arrow from `gpu` to `cpu`, an implementation one. The stage interface is `crate::stage`.
use crate::cpu::field_build::plan_and_bin;
use crate::error::Error;
use crate::field::{
    next_field_id, FieldOptions, Model, SquaredDistanceField, BRICK_CELLS, MODEL_NEIGHBORS,
};
use crate::stage::{LinearSystem, LinearizeParams, PARTIAL_LEN};

/// Invocations per workgroup of every d2reg shader.
const WG: u32 = 256;
/// More workgroups than this per pose are first reduced on the GPU (`shaders/reduce.wgsl`)
/// before coming back.
const GPU_REDUCE_ABOVE: u32 = 4096;
/// Cells times window cells (the `(2·band_cells + 1)³` each cell searches) one field-build
/// dispatch may visit: about 2·10⁹, a fraction of a second on a discrete GPU. A dispatch far
/// longer would trip the watchdog some drivers put on a single GPU task (Windows' TDR, about
/// 2 s), which loses the device mid-build; a 10M-point model at a fine cell is past it.
const FIELD_BUILD_VISITS: u64 = 1 << 31;
/// Fields kept on the device (a registration uses one per stage of its schedule).
const FIELD_CACHE: usize = 6;
/// Most storage bindings one field array is split over (`shaders/field_access_split.wgsl`
/// declares this many per array).
pub const MAX_FIELD_PARTS: usize = 4;
/// Storage buffers per shader stage that the split linearize modules bind: the poses, the data
/// points, the partial sums (or the norms) and [`MAX_FIELD_PARTS`] parts of each of the four
/// field arrays.
pub const SPLIT_STORAGE_BUFFERS: u32 = 3 + 4 * MAX_FIELD_PARTS as u32;

/// Elements per storage binding of each field array of a split field (WGSL `FieldSplit`,
/// `shaders/field_access_split.wgsl`): part `k` of an array holds its elements
/// `k * n .. (k + 1) * n`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FieldSplit {
    /// Top-grid entries per binding.
    pub top: u32,
    /// Cells per binding.
    pub cells: u32,
    /// Model points per binding.
    pub model: u32,
    /// Neighbour-graph entries per binding.
    pub neighbors: u32,
}

/// Per-dispatch constants of `linearize.wgsl` (WGSL `LinearizeDispatch`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LinearizeDispatch {
    /// Data points each invocation visits.
    pub points_per_thread: u32,
    /// Workgroups along x (per pose).
    pub groups: u32,
    /// Poses along y.
    pub n_poses: u32,
    /// Padding to 16 bytes.
    pub pad: u32,
}

/// Per-dispatch constants of `field_build.wgsl` (WGSL `FieldBuildDispatch`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FieldBuildDispatch {
    /// Band bricks to fill in this dispatch.
    pub n_bricks: u32,
    /// Workgroups along x; the brick slot is `first + wg.y * groups + wg.x`.
    pub groups: u32,
    /// Band-brick slot of this dispatch's first brick: a field whose cells span several
    /// storage bindings is built one binding (one run of slots) at a time, each into its own
    /// buffer.
    pub first: u32,
    /// Brick of that binding's buffer this dispatch's first brick is written to: a binding's
    /// bricks are filled by several dispatches of at most [`GpuBackend::field_build_batch`]
    /// bricks each.
    pub out_first: u32,
}

/// Elements per storage binding of each field-build input that can outgrow one binding (WGSL
/// `FieldBuildSplit`, `shaders/field_build_access_split.wgsl`): part `k` of an input holds its
/// elements `k * n .. (k + 1) * n`. The binning's runs and order (4 bytes per model point, a
/// twelfth of the model points) are bound whole: they fit one binding whenever the model points
/// fit [`MAX_FIELD_PARTS`].
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FieldBuildSplit {
    /// Model points per binding.
    pub points: u32,
    /// Binning top-grid entries per binding.
    pub occ_top: u32,
    /// Binning cells (occupied bricks × cells) per binding.
    pub occ_cells: u32,
    /// Padding to 16 bytes.
    pub pad: u32,
}

/// Storage buffers per shader stage that the split field build (`FieldBuildSplit`) binds: the
/// binning's runs and order, the band bricks, the cells it writes and [`MAX_FIELD_PARTS`]
/// parts of each of the three inputs it splits.
pub const SPLIT_BUILD_STORAGE_BUFFERS: u32 = 4 + 3 * MAX_FIELD_PARTS as u32;

/// One field array on the device: one buffer per storage binding, in order, all but the last
/// holding the same number of elements (the array's entry of [`FieldSplit`]).
struct Parts {
    buffers: Vec<wgpu::Buffer>,
}

impl Parts {
    /// One buffer holding the whole array.
    fn single(buffer: wgpu::Buffer) -> Self {
        Self {
            buffers: vec![buffer],
        }
    }

    /// Part `k`, or part 0 in place of one the array does not have (never read by the shader,
    /// since every index is below the array's length).
    fn part(&self, k: usize) -> &wgpu::Buffer {
        self.buffers.get(k).unwrap_or(&self.buffers[0])
    }
}

/// How one array of `len` elements of `elem` bytes is split over storage bindings: the number
/// of parts and the elements per part.
///
/// # Errors
/// [`GpuError::TooLarge`] naming the array, its bytes and the limit, when even
/// [`MAX_FIELD_PARTS`] bindings cannot hold it.
fn plan_parts(
    ctx: &GpuContext,
    what: &str,
    len: usize,
    elem: usize,
) -> Result<(usize, usize), GpuError> {
    let limits = ctx.limits();
    // A binding never exceeds the buffer behind it.
    let binding = limits
        .max_storage_buffer_binding_size
        .min(limits.max_buffer_size);
    let bytes = len as u64 * elem as u64;
    let per_binding = binding / elem as u64;
    let parts = if per_binding == 0 {
        usize::MAX
    } else {
        (len as u64).div_ceil(per_binding).max(1) as usize
    };
    // u32 indices, and `3 * n` in the shader's range selection must not wrap.
    if parts > MAX_FIELD_PARTS || len > (u32::MAX - 4) as usize {
        return Err(GpuError::TooLarge {
            what: format!(
                "{what} (split over at most {MAX_FIELD_PARTS} storage bindings of {binding} bytes)"
            ),
            bytes,
            limit: MAX_FIELD_PARTS as u64 * binding,
        });
    }
    Ok((parts, len.div_ceil(parts).max(1)))
}

/// Uploads `data` as `parts` buffers of `per_part` elements (the last one shorter).
fn upload_parts<T: bytemuck::Pod>(
    ctx: &GpuContext,
    what: &str,
    data: &[T],
    (parts, per_part): (usize, usize),
) -> Result<Parts, GpuError> {
    if parts <= 1 {
        return Ok(Parts::single(upload_storage(ctx, what, data, none())?));
    }
    let buffers = data
        .chunks(per_part)
        .enumerate()
        .map(|(k, chunk)| {
            upload_storage(ctx, &format!("{what} [part {k} of {parts}]"), chunk, none())
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Parts { buffers })
}

/// The [`FieldSplit`] uniform for a field whose arrays (top grid, cells, model points,
/// neighbour graph: `(name, bytes, (parts, per part))` in that order) are planned so, or `None`
/// when each fits one binding.
///
/// # Errors
/// [`GpuError::TooLarge`] naming the array when one needs splitting and the device has fewer
/// than [`SPLIT_STORAGE_BUFFERS`] storage buffers per shader stage; allocation errors.
fn check_split(
    ctx: &GpuContext,
    plans: &[(&str, usize, (usize, usize)); 4],
) -> Result<Option<wgpu::Buffer>, GpuError> {
    let have = ctx.limits().max_storage_buffers_per_shader_stage;
    if let Some((what, bytes, _)) = plans.iter().find(|p| p.2 .0 > 1) {
        if have < SPLIT_STORAGE_BUFFERS {
            return Err(GpuError::TooLarge {
                what: format!(
                    "{what} (larger than one storage binding; splitting it needs \
                     {SPLIT_STORAGE_BUFFERS} storage buffers per shader stage, the \
                     device allows {have})"
                ),
                bytes: *bytes as u64,
                limit: ctx.limits().max_storage_buffer_binding_size,
            });
        }
        let per = plans.map(|p| p.2 .1 as u32);
        let split = FieldSplit {
            top: per[0],
            cells: per[1],
            model: per[2],
            neighbors: per[3],
        };
        return Ok(Some(upload_uniform(ctx, "field split", &split)?));
    }
    Ok(None)
}

/// A field's device copy.
struct DeviceField {
    id: u64,
    grid: wgpu::Buffer,
    /// The [`FieldSplit`] uniform, for a field whose arrays are split over several bindings
    /// (linearized by the `*Split` shader modules); `None` when each array fits one binding.
    split: Option<wgpu::Buffer>,
    top: Parts,
    cells: Parts,
    model: Parts,
    neighbors: Parts,
}

impl DeviceField {
    fn is_split(&self) -> bool {
        self.split.is_some()
    }

    /// Uploads the arrays of `field`, splitting those larger than one storage binding.
    ///
    /// # Errors
    /// [`GpuError::TooLarge`] naming the array when it does not fit [`MAX_FIELD_PARTS`]
    /// bindings, or when it needs splitting and the device has fewer than
    /// [`SPLIT_STORAGE_BUFFERS`] storage buffers per shader stage; allocation errors.
    fn upload(ctx: &GpuContext, field: &SquaredDistanceField) -> Result<Self, GpuError> {
        let model = &field.model;
        let plans = [
            ("field top grid", field.top.len(), 4),
            ("field cells", field.cells.len(), 4),
            (
                "model points",
                model.points.len(),
                std::mem::size_of::<crate::field::ModelPoint>(),
            ),
            (
                "model neighbour graph",
                model.rows.len() * MODEL_NEIGHBORS,
                4,
            ),
        ]
        .map(|(what, len, elem)| plan_parts(ctx, what, len, elem).map(|p| (what, len * elem, p)));
        let mut named = [("", 0, (0, 0)); 4];
        for (slot, r) in named.iter_mut().zip(plans) {
            *slot = r?;
        }
        let split = check_split(ctx, &named)?;
        let plan = named.map(|p| p.2);
        Ok(Self {
            id: field.id,
            grid: upload_uniform(ctx, "field grid", &field.grid)?,
            split,
            top: upload_parts(ctx, "field top grid", &field.top, plan[0])?,
            cells: upload_parts(ctx, "field cells", &field.cells, plan[1])?,
            model: upload_parts(ctx, "model points", &model.points, plan[2])?,
            neighbors: upload_parts(
                ctx,
                "model neighbour graph",
                &model.neighbor_indices(),
                plan[3],
            )?,
        })
    }

    /// Storage bindings per array: top grid, cells, model points, neighbour graph.
    fn parts(&self) -> [usize; 4] {
        [&self.top, &self.cells, &self.model, &self.neighbors].map(|p| p.buffers.len())
    }

    /// The bind group entries of the field: bindings 1-5, and for a split field the
    /// [`FieldSplit`] uniform (10) and parts 1 to 3 of each array (11-22), as declared in
    /// `shaders/field_access.wgsl` and `shaders/field_access_split.wgsl`.
    fn entries(&self) -> Vec<wgpu::BindGroupEntry<'_>> {
        let arrays = [&self.top, &self.cells, &self.model, &self.neighbors];
        let mut out = vec![entry(1, &self.grid)];
        out.extend(part_entries(
            &arrays,
            2,
            self.split.as_ref().map(|s| (10, s)),
        ));
        out
    }
}

/// The bind group entries of arrays that may be split over bindings, as the `*_split.wgsl`
/// access files declare them: part 0 of array `i` at `first + i` (where the one-binding module
/// has the whole array), and with `split = Some((at, uniform))` the split uniform at `at` and
/// part `k` ≥ 1 of array `i` at `at + 1 + i (MAX_FIELD_PARTS − 1) + k − 1`.
fn part_entries<'a>(
    arrays: &[&'a Parts],
    first: u32,
    split: Option<(u32, &'a wgpu::Buffer)>,
) -> Vec<wgpu::BindGroupEntry<'a>> {
    let mut out: Vec<_> = (first..)
        .zip(arrays)
        .map(|(at, a)| entry(at, a.part(0)))
        .collect();
    if let Some((at, uniform)) = split {
        out.push(entry(at, uniform));
        for (i, a) in arrays.iter().enumerate() {
            for k in 1..MAX_FIELD_PARTS {
                let binding = at + 1 + (i * (MAX_FIELD_PARTS - 1) + k - 1) as u32;
                out.push(entry(binding, a.part(k)));
            }
        }
    }
    out
}

/// The data points on the device, in chunks that each fit one storage binding.
struct DeviceData {
    chunks: Vec<(wgpu::Buffer, u32)>,
    /// `order[i]` is the caller's index of the i-th uploaded point.
    order: Vec<u32>,
    /// Points of the subset ([`Backend::set_data_with_subset`]); the first `subset_chunks`
    /// chunks hold exactly them (each run is sorted and chunked on its own).
    subset: usize,
    subset_chunks: usize,
}

impl DeviceData {
    /// How many leading chunks a call with `n_points` covers: all, or the subset's.
    fn chunks_for(&self, n_points: u32) -> Result<usize, GpuError> {
        match covers(n_points as usize, self.order.len(), self.subset)
            .map_err(GpuError::InvalidInput)?
        {
            Covers::All => Ok(self.chunks.len()),
            Covers::Subset => Ok(self.subset_chunks),
        }
    }
}

/// Buffers reused across iterations for one (field, chunk, number of poses).
struct Scratch {
    field_id: u64,
    n_poses: u32,
    chunks: Vec<ChunkScratch>,
}

struct ChunkScratch {
    params: wgpu::Buffer,
    partials: wgpu::Buffer,
    read_back: ReadBack,
    bind_group: wgpu::BindGroup,
    dispatch: LinearizeDispatch,
    n_points: u32,
}

/// How a chunk's partial sums come back to the host.
enum ReadBack {
    /// Every workgroup's row, copied into this mappable buffer.
    Rows(wgpu::Buffer),
    /// Summed on the GPU first (one pose over more than `gpu_reduce_above` workgroups).
    Reduced(super::reduce::PreparedColumnSums),
}

/// The registration stages on a GPU through wgpu (see the module docs).
pub struct GpuBackend {
    ctx: GpuContext,
    data: Option<DeviceData>,
    fields: Vec<DeviceField>,
    scratch: Option<Scratch>,
    points_per_thread: Option<u32>,
    /// Largest data chunk in points (tests lower it to exercise chunking).
    max_chunk_points: Option<usize>,
    field_on_gpu: bool,
    gpu_reduce_above: u32,
    /// See [`GpuBackend::scratch_builds`].
    scratch_builds: usize,
    /// Fields `field_build.wgsl` has built (the others went to the CPU twin).
    gpu_field_builds: usize,
    /// Most bricks per field-build dispatch, when a test sets it.
    field_build_batch: Option<usize>,
    /// Field-build dispatches recorded so far (for tests).
    field_build_dispatches: usize,
}

impl std::fmt::Debug for GpuBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuBackend")
            .field("ctx", &self.ctx)
            .finish_non_exhaustive()
    }
}

/// 30-bit Morton code of a point quantised to 1024 steps per axis of `(lo, hi)`.
fn morton(p: Vec3, lo: Vec3, inv: Vec3) -> u32 {
    fn spread(v: u32) -> u32 {
        let mut x = v & 0x3ff;
        x = (x | (x << 16)) & 0x030000ff;
        x = (x | (x << 8)) & 0x0300f00f;
        x = (x | (x << 4)) & 0x030c30c3;
        x = (x | (x << 2)) & 0x09249249;
        x
    }
    let q = ((p - lo) * inv).clamp(Vec3::ZERO, Vec3::splat(1023.0));
    spread(q.x as u32) | (spread(q.y as u32) << 1) | (spread(q.z as u32) << 2)
}

impl GpuBackend {
    /// A backend on `ctx` (from [`GpuContext::new_headless`] or a host's device through
    /// [`GpuContext::from_device`]).
    pub fn new(ctx: GpuContext) -> Self {
        Self {
            data: None,
            fields: Vec::new(),
            scratch: None,
            points_per_thread: None,
            max_chunk_points: None,
            gpu_reduce_above: GPU_REDUCE_ABOVE,
            scratch_builds: 0,
            gpu_field_builds: 0,
            field_build_batch: None,
            field_build_dispatches: 0,
            // On a CPU adapter (lavapipe) the field build's divergent window search runs about
            // 5x slower than the rayon twin on the same cores (13.7 s vs 2.5 s for the LiDAR
            // schedule), so Backend::build_field uses the CPU twin there.
            field_on_gpu: !ctx
                .adapter_info()
                .is_some_and(|i| i.device_type == wgpu::DeviceType::Cpu),
            ctx,
        }
    }

    /// Bricks per field-build dispatch for a grid whose cells search a window of
    /// `band_cells` around them: as many as keep a dispatch within about 2·10⁹ visits of a
    /// cell to a window cell (a fraction of a second on a discrete GPU, well inside the 2 s
    /// watchdog some drivers put on one GPU task), or what
    /// [`GpuBackend::set_field_build_batch`] set.
    pub fn field_build_batch(&self, band_cells: u32) -> usize {
        self.field_build_batch.unwrap_or_else(|| {
            let window = u64::from(2 * band_cells + 1).pow(3);
            (FIELD_BUILD_VISITS / (u64::from(BRICK_CELLS) * window)).max(1) as usize
        })
    }

    /// Sets the most bricks per field-build dispatch (`None`: by the window, see
    /// [`GpuBackend::field_build_batch`]), so that tests reach the batched build on small
    /// fields.
    #[doc(hidden)]
    pub fn set_field_build_batch(&mut self, bricks: Option<usize>) {
        self.field_build_batch = bricks.map(|b| b.max(1));
    }

    /// Field-build dispatches recorded so far, every field included.
    #[doc(hidden)]
    pub fn field_build_dispatches(&self) -> usize {
        self.field_build_dispatches
    }

    /// Whether [`Backend::build_field`] runs `field_build.wgsl` (true) or the CPU twin (false).
    /// The default is true except on CPU adapters such as lavapipe.
    pub fn set_field_build_on_gpu(&mut self, on_gpu: bool) {
        self.field_on_gpu = on_gpu;
    }

    /// How many fields this backend has built with `field_build.wgsl`; the others (on a CPU
    /// adapter by default, or with inputs larger than one storage binding) went to the CPU twin.
    pub fn gpu_field_builds(&self) -> usize {
        self.gpu_field_builds
    }

    /// The context this backend runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Fixes the data points each linearize invocation visits (`None`: chosen from the data
    /// size and the device type). For benchmarks.
    pub fn set_points_per_thread(&mut self, ppt: Option<u32>) {
        self.points_per_thread = ppt.map(|p| p.max(1));
        self.scratch = None;
    }

    /// Caps the data points per storage binding below the device's limit, so that tests can
    /// exercise the multi-chunk path on small data. Takes effect at the next `set_data`.
    #[doc(hidden)]
    pub fn set_max_chunk_points(&mut self, n: Option<usize>) {
        self.max_chunk_points = n.map(|n| n.max(1));
    }

    /// How many storage buffers the uploaded data points occupy (0 before any upload): one
    /// unless the cloud exceeds the device's largest storage binding (or the test cap of
    /// `set_max_chunk_points`).
    pub fn data_chunks(&self) -> usize {
        self.data.as_ref().map_or(0, |d| d.chunks.len())
    }

    /// How many data chunks the current per-chunk buffers sum on the GPU
    /// (`shaders/reduce.wgsl`) before read-back: those of a single-pose call over more than
    /// `gpu_reduce_above` workgroups; 0 after a batch of several poses. For tests.
    #[doc(hidden)]
    pub fn gpu_reduced_chunks(&self) -> usize {
        self.scratch.as_ref().map_or(0, |s| {
            (s.chunks.iter())
                .filter(|c| matches!(c.read_back, ReadBack::Reduced(_)))
                .count()
        })
    }

    /// How many times the per-chunk linearize buffers (poses, partial sums, read-back, second
    /// level reduction, bind groups) were made: once per data, field and pose count, not per
    /// iteration. For tests.
    #[doc(hidden)]
    pub fn scratch_builds(&self) -> usize {
        self.scratch_builds
    }

    /// Lowers the workgroup count above which one pose's partials are reduced on the GPU
    /// (`shaders/reduce.wgsl`) before read-back, so that tests reach that path on small data.
    #[doc(hidden)]
    pub fn set_gpu_reduce_above(&mut self, groups: u32) {
        self.gpu_reduce_above = groups;
        self.scratch = None;
    }

    /// Data points per invocation for a chunk of `n` points evaluated under `n_poses` poses.
    fn choose_ppt(&self, n: u32, n_poses: u32) -> u32 {
        // Never more workgroups along x than the device dispatches, whatever was asked for.
        let max_x = self
            .ctx
            .limits()
            .max_compute_workgroups_per_dimension
            .max(1);
        let least = n.div_ceil(WG.saturating_mul(max_x)).max(1);
        if let Some(p) = self.points_per_thread {
            // Nor more points per invocation than one workgroup needs for all of them (keeps
            // the workgroup and point counts in u32).
            return p.clamp(least, n.div_ceil(WG).max(1));
        }
        let is_cpu = self
            .ctx
            .adapter_info()
            .is_some_and(|i| i.device_type == wgpu::DeviceType::Cpu);
        // A CPU adapter (lavapipe) runs a few workgroups at a time: long per-invocation loops
        // amortise the reduction. A GPU wants many workgroups in flight, counted over all the
        // poses of a batch: each pose's workgroups write a row of partial sums that is read
        // back (batches are not reduced on the device), so K poses of 1M points at one group
        // per 256 points would bring back K x 500 KB.
        let target_groups = if is_cpu { 16 } else { 1024 };
        let per_pose = (target_groups / n_poses.max(1)).max(1);
        n.div_ceil(WG * per_pose).clamp(1, 64).max(least)
    }

    /// The linearize module for a field whose arrays are split over several bindings (`split`)
    /// or fit one each.
    fn linearize_module(&self, split: bool) -> ShaderModuleId {
        match (self.ctx.has_subgroups(), split) {
            (true, false) => ShaderModuleId::LinearizeSubgroup,
            (false, false) => ShaderModuleId::LinearizeTree,
            (true, true) => ShaderModuleId::LinearizeSubgroupSplit,
            (false, true) => ShaderModuleId::LinearizeTreeSplit,
        }
    }

    /// Storage bindings per array (top grid, cells, model points, neighbour graph) of every
    /// field on the device, most recently used last; for tests of the split path.
    #[doc(hidden)]
    pub fn device_field_parts(&self) -> Vec<(u64, [usize; 4])> {
        self.fields.iter().map(|f| (f.id, f.parts())).collect()
    }

    /// Uploads (or finds) the device copy of `field`, most recently used last.
    fn device_field(&mut self, field: &SquaredDistanceField) -> Result<usize, GpuError> {
        if let Some(i) = self.fields.iter().position(|f| f.id == field.id) {
            let f = self.fields.remove(i);
            self.fields.push(f);
            return Ok(self.fields.len() - 1);
        }
        let f = DeviceField::upload(&self.ctx, field)?;
        self.push_field(f);
        Ok(self.fields.len() - 1)
    }

    fn push_field(&mut self, f: DeviceField) {
        if self.fields.len() >= FIELD_CACHE {
            self.fields.remove(0);
        }
        self.fields.push(f);
    }

    fn data(&self) -> Result<&DeviceData, GpuError> {
        self.data.as_ref().ok_or_else(|| {
            GpuError::InvalidInput("set_data must be called before linearize".into())
        })
    }

    /// Prepares (or reuses) the per-chunk buffers and bind groups for `n_poses` poses.
    fn scratch(&mut self, field_slot: usize, n_poses: u32) -> Result<(), GpuError> {
        let field_id = self.fields[field_slot].id;
        if let Some(s) = &self.scratch {
            if s.field_id == field_id && s.n_poses == n_poses {
                return Ok(());
            }
        }
        let f = &self.fields[field_slot];
        let module = self.linearize_module(f.is_split());
        let pipeline = self.ctx.pipeline(module, "linearize")?;
        let layout = pipeline.get_bind_group_layout(0);
        let data = self.data()?;
        let mut chunks = Vec::new();
        for (points, n) in &data.chunks {
            let ppt = self.choose_ppt(*n, n_poses);
            let groups = n.div_ceil(WG * ppt).max(1);
            let dispatch = LinearizeDispatch {
                points_per_thread: ppt,
                groups,
                n_poses,
                pad: 0,
            };
            let ctx = &self.ctx;
            let params = zeroed(
                ctx,
                "linearize poses",
                n_poses as u64 * std::mem::size_of::<LinearizeParams>() as u64,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            )?;
            let partial_bytes = n_poses as u64 * groups as u64 * PARTIAL_LEN as u64 * 4;
            let partials = zeroed(
                ctx,
                "linearize partial sums",
                partial_bytes,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            )?;
            let dispatch_buf = upload_uniform(ctx, "linearize dispatch", &dispatch)?;
            let mut entries = f.entries();
            entries.extend([
                entry(0, &params),
                entry(6, points),
                entry(7, &partials),
                entry(8, &dispatch_buf),
            ]);
            let bind_group = ctx.scoped(module.name(), 0, || {
                ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("linearize"),
                    layout: &layout,
                    entries: &entries,
                })
            })?;
            // Many workgroups and one pose: their partials are summed on the GPU first.
            let read_back = if n_poses == 1 && groups > self.gpu_reduce_above {
                ReadBack::Reduced(super::reduce::PreparedColumnSums::new(
                    ctx,
                    &partials,
                    groups,
                    PARTIAL_LEN as u32,
                )?)
            } else {
                ReadBack::Rows(zeroed(
                    ctx,
                    "linearize read-back",
                    partial_bytes,
                    wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                )?)
            };
            chunks.push(ChunkScratch {
                params,
                partials,
                read_back,
                bind_group,
                dispatch,
                n_points: *n,
            });
        }
        self.scratch_builds += 1;
        self.scratch = Some(Scratch {
            field_id,
            n_poses,
            chunks,
        });
        Ok(())
    }

    /// Linearizes the data at every pose of `poses` (at most 65535) in one dispatch per data
    /// chunk, returning one system per pose.
    fn linearize_poses(
        &mut self,
        field: &SquaredDistanceField,
        poses: &[LinearizeParams],
    ) -> Result<Vec<LinearSystem>, GpuError> {
        let slot = self.device_field(field)?;
        let k = poses.len() as u32;
        self.scratch(slot, k)?;
        let module = self.linearize_module(self.fields[slot].is_split());
        let pipeline = self.ctx.pipeline(module, "linearize")?;
        let ctx = &self.ctx;
        let scratch = self
            .scratch
            .as_ref()
            .ok_or_else(|| GpuError::InvalidInput("no scratch buffers".into()))?;
        // The scratch chunks mirror the data chunks; one dispatch covers one point count.
        let n_points = poses.first().map_or(0, |p| p.n_points);
        if poses.iter().any(|p| p.n_points != n_points) {
            return Err(GpuError::InvalidInput(
                "the poses of one batch must cover the same data points".into(),
            ));
        }
        let used = &scratch.chunks[..self.data()?.chunks_for(n_points)?];
        let mut totals = vec![[0.0f64; PARTIAL_LEN]; poses.len()];
        let mut upload = Vec::with_capacity(poses.len());
        let mut encoder = ctx
            .device()
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("linearize"),
            });
        for c in used {
            upload.clear();
            upload.extend(poses.iter().map(|p| LinearizeParams {
                n_points: c.n_points,
                ..*p
            }));
            ctx.queue()
                .write_buffer(&c.params, 0, bytemuck::cast_slice(&upload));
            super::buffers::record_dispatch(
                &mut encoder,
                "linearize",
                &pipeline,
                &c.bind_group,
                [c.dispatch.groups, k, 1],
            );
            match &c.read_back {
                ReadBack::Reduced(r) => r.record(&mut encoder),
                ReadBack::Rows(staging) => {
                    encoder.copy_buffer_to_buffer(&c.partials, 0, staging, 0, c.partials.size())
                }
            }
        }
        ctx.submit_and_wait(module.name(), encoder)?;
        for c in used {
            let rows = c.dispatch.groups as usize;
            match &c.read_back {
                ReadBack::Reduced(r) => {
                    // Reduced on the GPU in the same submission; only its per-group sums come
                    // back.
                    for (t, v) in totals[0].iter_mut().zip(r.read(ctx)?) {
                        *t += v;
                    }
                }
                ReadBack::Rows(staging) => {
                    let bytes = (poses.len() * rows * PARTIAL_LEN * 4) as u64;
                    let partials: Vec<f32> = map_and_copy(ctx, staging, bytes)?;
                    for (pose, total) in totals.iter_mut().enumerate() {
                        let block =
                            &partials[pose * rows * PARTIAL_LEN..(pose + 1) * rows * PARTIAL_LEN];
                        for row in block.chunks_exact(PARTIAL_LEN) {
                            for (t, &v) in total.iter_mut().zip(row) {
                                *t += f64::from(v);
                            }
                        }
                    }
                }
            }
        }
        Ok(totals.iter().map(LinearSystem::from_partial).collect())
    }

    /// Evaluates `poses` (K hypotheses of the same data cloud) against one field: one dispatch
    /// per data chunk with K accumulators, so the data is read once per pose but uploaded and
    /// bound once. Returns one [`LinearSystem`] per pose, in order.
    ///
    /// # Errors
    /// [`GpuError::InvalidInput`] without data ([`Backend::set_data`]); GPU errors otherwise.
    pub fn linearize_hypotheses(
        &mut self,
        field: &SquaredDistanceField,
        poses: &[LinearizeParams],
    ) -> Result<Vec<LinearSystem>, GpuError> {
        let max_y = self
            .ctx
            .limits()
            .max_compute_workgroups_per_dimension
            .max(1) as usize;
        let mut out = Vec::with_capacity(poses.len());
        for batch in poses.chunks(max_y) {
            out.extend(self.linearize_poses(field, batch)?);
        }
        Ok(out)
    }

    /// Builds the field of `model` with `shaders/field_build.wgsl` (binning on the host, as for
    /// the CPU backend) and keeps its device copy for the linearize stage.
    ///
    /// Inputs larger than one storage binding (model points, the binning's top grid and occupied
    /// cells) are split over up to [`MAX_FIELD_PARTS`] bindings each and read by the
    /// `FieldBuildSplit` module (`shaders/field_build_access_split.wgsl`); the model points'
    /// buffers then serve the linearize stage as they are. Cells larger than one binding are
    /// built in runs of whole bricks, one dispatch and one buffer per binding, which the
    /// linearize stage reads as a split field; the neighbour graph and the top grid are split
    /// on upload likewise. A field the build shader cannot bind (an input or the cells beyond
    /// [`MAX_FIELD_PARTS`] bindings, the runs, order or band-brick list beyond one, or a device
    /// with fewer than [`SPLIT_BUILD_STORAGE_BUFFERS`] storage buffers per stage where
    /// splitting is needed) is built by the CPU twin instead (the same cells), and split for
    /// the linearize stage at its first use.
    pub fn build_field_gpu(
        &mut self,
        model: Arc<Model>,
        opts: &FieldOptions,
    ) -> Result<SquaredDistanceField, Error> {
        let (grid, bins, top) = plan_and_bin(&model, opts)?;
        let n_bricks = bins.band_bricks.len();
        let ctx = &self.ctx;
        let limits = ctx.limits();
        let binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        // Inputs read through accessors that split them when needed (`FieldBuildSplit`, in
        // this order), and inputs bound whole.
        let split_inputs = [
            (
                "model points",
                model.points.len(),
                std::mem::size_of::<crate::field::ModelPoint>(),
            ),
            ("binning top grid", bins.occ_top.len(), 4),
            ("binning cells", bins.occ_cells.len(), 4),
        ]
        .map(|(what, len, elem)| (what, len * elem, plan_parts(ctx, what, len, elem)));
        let whole = [
            ("binning runs", bins.run_start.len() * 4),
            ("binning order", bins.sorted.len() * 4),
            ("band bricks", n_bricks * 4),
        ];
        // Runs of whole bricks per cell buffer: the split accessors pick a cell's binding by
        // its index over a fixed count per binding, so no brick may straddle two.
        let brick_bytes = BRICK_CELLS as u64 * 4;
        let per_part_bricks = if n_bricks as u64 * brick_bytes <= binding {
            n_bricks.max(1)
        } else {
            (binding / brick_bytes) as usize
        };
        let parts = n_bricks.div_ceil(per_part_bricks.max(1)).max(1);
        let inputs_split = split_inputs
            .iter()
            .any(|(_, _, p)| p.as_ref().is_ok_and(|p| p.0 > 1));
        let have = limits.max_storage_buffers_per_shader_stage;
        let refusal = if let Some((what, bytes)) = whole.iter().find(|w| w.1 as u64 > binding) {
            Some(format!(
                "{what} ({bytes} bytes) exceed one storage binding ({binding} bytes)"
            ))
        } else if let Some((what, bytes, _)) = split_inputs.iter().find(|(_, _, p)| p.is_err()) {
            Some(format!(
                "{what} ({bytes} bytes) exceed {MAX_FIELD_PARTS} storage bindings of \
                 {binding} bytes"
            ))
        } else if per_part_bricks == 0 || parts > MAX_FIELD_PARTS {
            Some(format!(
                "field cells ({} bytes) exceed {MAX_FIELD_PARTS} storage bindings of {binding} \
                 bytes",
                n_bricks as u64 * brick_bytes
            ))
        } else if inputs_split && have < SPLIT_BUILD_STORAGE_BUFFERS {
            Some(format!(
                "splitting the build's inputs needs {SPLIT_BUILD_STORAGE_BUFFERS} storage \
                 buffers per shader stage, the device allows {have}"
            ))
        } else {
            None
        };
        if let Some(why) = refusal {
            log::info!("{why}: building the field with the CPU twin");
            drop(bins);
            return SquaredDistanceField::build(model, opts);
        }
        let model_bytes = split_inputs[0].1;
        // Every plan is Ok here (checked above).
        let [model_plan, occ_top_plan, cells_in_plan] =
            split_inputs.map(|(_, _, p)| p.unwrap_or((1, 1)));
        let neighbor_graph = model.neighbor_indices();
        let per_part_cells = per_part_bricks * BRICK_CELLS as usize;
        let plans = [
            ("field top grid", top.len(), 4),
            ("model neighbour graph", neighbor_graph.len(), 4),
        ]
        .map(|(what, len, elem)| plan_parts(ctx, what, len, elem).map(|p| (what, len * elem, p)));
        let [top_plan, neighbor_plan] = plans;
        let (top_plan, neighbor_plan) = (top_plan?, neighbor_plan?);
        let split = check_split(
            ctx,
            &[
                top_plan,
                (
                    "field cells",
                    n_bricks * brick_bytes as usize,
                    (parts, per_part_cells),
                ),
                ("model points", model_bytes, model_plan),
                neighbor_plan,
            ],
        )?;
        let grid_buf = upload_uniform(ctx, "field grid", &grid)?;
        let none = wgpu::BufferUsages::empty();
        let model_parts = upload_parts(ctx, "model points", &model.points, model_plan)?;
        let occ_top = upload_parts(ctx, "binning top grid", &bins.occ_top, occ_top_plan)?;
        let occ_cells = upload_parts(ctx, "binning cells", &bins.occ_cells, cells_in_plan)?;
        let run_start = upload_storage(ctx, "binning runs", &bins.run_start, none)?;
        let sorted = upload_storage(ctx, "binning order", &bins.sorted, none)?;
        let band = upload_storage(ctx, "band bricks", &bins.band_bricks, none)?;
        let (module, build_split) = if inputs_split {
            let per = [model_plan, occ_top_plan, cells_in_plan].map(|p| p.1 as u32);
            let uniform = FieldBuildSplit {
                points: per[0],
                occ_top: per[1],
                occ_cells: per[2],
                pad: 0,
            };
            let buf = upload_uniform(ctx, "field build split", &uniform)?;
            (ShaderModuleId::FieldBuildSplit, Some(buf))
        } else {
            (ShaderModuleId::FieldBuild, None)
        };
        let pipeline = ctx.pipeline(module, "field_build")?;
        let max_x = limits.max_compute_workgroups_per_dimension.max(1);
        let mut cells = Vec::with_capacity(n_bricks * BRICK_CELLS as usize);
        let mut cell_buffers = Vec::with_capacity(parts);
        for k in 0..parts {
            let first = k * per_part_bricks;
            let count = per_part_bricks.min(n_bricks - first);
            let n_cells = count * BRICK_CELLS as usize;
            let label = if parts > 1 {
                format!("field cells [part {k} of {parts}]")
            } else {
                "field cells".to_string()
            };
            let cells_buf = zeroed(
                ctx,
                &label,
                n_cells as u64 * 4,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            )?;
            // The binding's bricks in batches, one dispatch (and wait) each: no GPU task
            // outlasts a driver's watchdog however large the field.
            let batch = self.field_build_batch(grid.band_cells);
            for out_first in (0..count).step_by(batch) {
                let n = batch.min(count - out_first);
                let groups = (n as u32).min(max_x);
                let rows = (n as u32).div_ceil(groups);
                let dispatch = FieldBuildDispatch {
                    n_bricks: n as u32,
                    groups,
                    first: (first + out_first) as u32,
                    out_first: out_first as u32,
                };
                let dispatch_buf = upload_uniform(ctx, "field build dispatch", &dispatch)?;
                let mut entries = vec![
                    entry(0, &grid_buf),
                    entry(4, &run_start),
                    entry(5, &sorted),
                    entry(6, &band),
                    entry(7, &cells_buf),
                    entry(8, &dispatch_buf),
                ];
                // The splittable inputs at 1-3, and with split inputs the uniform at 9 and
                // their further parts from 10 (`shaders/field_build_access*.wgsl`).
                entries.extend(part_entries(
                    &[&model_parts, &occ_top, &occ_cells],
                    1,
                    build_split.as_ref().map(|b| (9, b)),
                ));
                super::buffers::dispatch_and_wait(
                    ctx,
                    module.name(),
                    "field_build",
                    &pipeline,
                    &entries,
                    [groups, rows, 1],
                )?;
                self.field_build_dispatches += 1;
            }
            if count > 0 {
                cells.extend(super::buffers::read_back::<u32>(
                    ctx, &cells_buf, 0, n_cells,
                )?);
            }
            cell_buffers.push(cells_buf);
        }
        let id = next_field_id();
        self.gpu_field_builds += 1;
        self.push_field(DeviceField {
            id,
            grid: grid_buf,
            split,
            top: upload_parts(ctx, "field top grid", &top, top_plan.2)?,
            cells: Parts {
                buffers: cell_buffers,
            },
            model: model_parts,
            neighbors: upload_parts(
                ctx,
                "model neighbour graph",
                &neighbor_graph,
                neighbor_plan.2,
            )?,
        });
        Ok(SquaredDistanceField {
            id,
            grid,
            top,
            cells,
            model,
        })
    }

    /// Per data point residual norms (negative: no correspondence), in the order of the points
    /// given to `set_data`.
    pub fn residual_norms_gpu(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<Vec<f32>, GpuError> {
        let slot = self.device_field(field)?;
        let f = &self.fields[slot];
        let module = self.linearize_module(f.is_split());
        let pipeline = self.ctx.pipeline(module, "residual_norms")?;
        let ctx = &self.ctx;
        let data = self.data()?;
        let used = data.chunks_for(params.n_points)?;
        let mut sorted_norms = Vec::with_capacity(params.n_points as usize);
        for (points, n) in &data.chunks[..used] {
            let blocks = n.div_ceil(WG).max(1);
            let max_x = ctx.limits().max_compute_workgroups_per_dimension.max(1);
            let groups = blocks.min(max_x);
            let rows = blocks.div_ceil(groups);
            let p = LinearizeParams {
                n_points: *n,
                ..*params
            };
            let params_buf = upload_storage(ctx, "residual pose", &[p], none())?;
            let dispatch = LinearizeDispatch {
                points_per_thread: 1,
                groups,
                n_poses: 1,
                pad: 0,
            };
            let dispatch_buf = upload_uniform(ctx, "residual dispatch", &dispatch)?;
            let norms = zeroed(
                ctx,
                "residual norms",
                *n as u64 * 4,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            )?;
            let mut entries = f.entries();
            entries.extend([
                entry(0, &params_buf),
                entry(6, points),
                entry(8, &dispatch_buf),
                entry(9, &norms),
            ]);
            super::buffers::dispatch_and_wait(
                ctx,
                module.name(),
                "residual_norms",
                &pipeline,
                &entries,
                [groups, rows, 1],
            )?;
            sorted_norms.extend(super::buffers::read_back::<f32>(
                ctx,
                &norms,
                0,
                *n as usize,
            )?);
        }
        // The subset's chunks come first and hold exactly the caller's first points.
        let mut out = vec![-1.0f32; params.n_points as usize];
        for (v, &i) in sorted_norms.iter().zip(&data.order) {
            out[i as usize] = *v;
        }
        Ok(out)
    }

    /// Uploads the data points (see [`Backend::set_data`]).
    pub fn set_data_gpu(&mut self, points: &[Vec3]) -> Result<(), GpuError> {
        self.set_data_gpu_with_subset(points, points.len())
    }

    /// Uploads the data points with a subset (see [`Backend::set_data_with_subset`]): the
    /// subset `points[..subset]` and the rest are each sorted in Z-order and chunked on their
    /// own, subset first, so that the subset is a run of whole chunks.
    pub fn set_data_gpu_with_subset(
        &mut self,
        points: &[Vec3],
        subset: usize,
    ) -> Result<(), GpuError> {
        if points.len() > u32::MAX as usize {
            return Err(GpuError::InvalidInput(format!(
                "{} data points exceed u32 indexing",
                points.len()
            )));
        }
        check_subset(points.len(), subset).map_err(GpuError::InvalidInput)?;
        let (lo, hi) = points
            .iter()
            .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), &p| {
                (lo.min(p), hi.max(p))
            });
        let inv = Vec3::splat(1023.0) / (hi - lo).max(Vec3::splat(1e-20));
        let mut order: Vec<u32> = Vec::with_capacity(points.len());
        let max = self.ctx.limits().max_storage_buffer_binding_size;
        let mut ranges = Vec::new();
        let mut subset_chunks = 0;
        for run in [0..subset, subset..points.len()] {
            let mut keyed: Vec<(u32, u32)> = run
                .clone()
                .map(|i| (morton(points[i], lo, inv), i as u32))
                .collect();
            // Stable on ties through the index, so the upload is deterministic.
            keyed.sort_unstable();
            order.extend(keyed.iter().map(|k| k.1));
            let mut rs = super::buffers::chunk_ranges(run.len(), 16, WG as usize, max)?;
            if let Some(cap) = self.max_chunk_points {
                rs = rs
                    .into_iter()
                    .flat_map(|r| {
                        let mut v = Vec::new();
                        let mut s = r.start;
                        while s < r.end {
                            let e = (s + cap).min(r.end);
                            v.push(s..e);
                            s = e;
                        }
                        v
                    })
                    .collect();
            }
            ranges.extend(
                rs.into_iter()
                    .map(|r| r.start + run.start..r.end + run.start),
            );
            if run.start == 0 {
                subset_chunks = ranges.len();
            }
        }
        let packed: Vec<[f32; 4]> = order
            .iter()
            .map(|&i| {
                let p = points[i as usize];
                [p.x, p.y, p.z, 0.0]
            })
            .collect();
        let mut chunks = Vec::with_capacity(ranges.len());
        for r in ranges {
            let n = r.len() as u32;
            let buf = upload_storage(&self.ctx, "data points", &packed[r], none())?;
            chunks.push((buf, n));
        }
        self.data = Some(DeviceData {
            chunks,
            order,
            subset,
            subset_chunks,
        });
        self.scratch = None;
        Ok(())
    }
}

fn none() -> wgpu::BufferUsages {
    wgpu::BufferUsages::empty()
}

fn entry(binding: u32, buffer: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry {
        binding,
        resource: buffer.as_entire_binding(),
    }
}

impl Backend for GpuBackend {
    fn report(&self) -> BackendReport {
        let a = self.ctx.adapter_report();
        BackendReport {
            kind: "gpu".into(),
            threads: (!self.field_on_gpu).then(rayon::current_num_threads),
            adapter: Some(format!(
                "{} ({}, {} {}, {})",
                a.name, a.device_type, a.driver, a.driver_info, a.backend
            )),
            software: self
                .ctx
                .adapter_info()
                .is_some_and(|i| i.device_type == wgpu::DeviceType::Cpu),
            fallback: None,
            device: Some(a),
        }
    }

    fn build_field(
        &mut self,
        model: Arc<Model>,
        opts: &FieldOptions,
    ) -> Result<SquaredDistanceField, Error> {
        if self.field_on_gpu {
            self.build_field_gpu(model, opts)
        } else {
            SquaredDistanceField::build(model, opts)
        }
    }

    fn set_data_with_subset(&mut self, points: &[Vec3], subset: usize) -> Result<(), Error> {
        Ok(self.set_data_gpu_with_subset(points, subset)?)
    }

    fn linearize(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<LinearSystem, Error> {
        params.check()?;
        let mut v = self.linearize_hypotheses(field, std::slice::from_ref(params))?;
        v.pop().ok_or_else(|| {
            Error::Gpu(GpuError::Internal {
                what: "linearize".into(),
                message: "no system returned".into(),
            })
        })
    }

    fn residual_norms(
        &mut self,
        field: &SquaredDistanceField,
        params: &LinearizeParams,
    ) -> Result<Vec<f32>, Error> {
        params.check()?;
        Ok(self.residual_norms_gpu(field, params)?)
    }

    fn linearize_batch(
        &mut self,
        field: &SquaredDistanceField,
        params: &[LinearizeParams],
    ) -> Result<Vec<LinearSystem>, Error> {
        for p in params {
            p.check()?;
        }
        Ok(self.linearize_hypotheses(field, params)?)
    }
}
