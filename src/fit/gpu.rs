//! The curve fit's foot-point stage on the GPU (`shaders/fit_foot_points.wgsl`), twin of the
//! CPU pass (`Shape::foot_points` for [`BSplineCurve`]).
//!
//! One invocation per data point finds the nearest of the curve's search samples (streamed
//! through workgroup memory), runs Newton on `|x(u) − p|²` and writes the foot point, its error
//! form and the basis at the foot parameter, in f32. The data points go up once, when the stage
//! is made ([`GpuFootPoints::new`]); each call uploads the curve (knots, control points,
//! samples: a few kilobytes) and reads back one 96-byte record per point.
//!
//! **Precision.** f32 resolves a foot parameter to about 1e-7 of its span and a coordinate to
//! 1e-7 of its offset from the stage's origin (the data's centroid). The fitting loop's
//! enclosing constraints are held to 1e-9 of the data's radius, below that; so the loop
//! *polishes* each GPU foot point on the host: Newton in f64 from the GPU's parameter (one or
//! two iterations, where the search took up to twelve from a sample) and the error form in
//! f64. The search, which is most of the pass, runs on the GPU; the f32 records are available
//! unpolished through [`GpuFootPoints::records`].

use nalgebra::SVector;

use super::bspline::BSplineCurve;
use super::engine::{FootForm, FootPoint};
use super::shapes::{Foot, Shape};
use super::Method;
use crate::gpu::buffers::{
    chunk_ranges, read_back, record_dispatch, upload_storage, upload_uniform,
};
use crate::gpu::shaders::ShaderModuleId;
use crate::gpu::{GpuContext, GpuError};

/// Invocations per workgroup (`FOOT_WG` in the shader).
pub const FOOT_WG: u32 = 64;

/// The stage's uniform (`FootParams` in the shader).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FootParams {
    /// Points in this dispatch.
    pub n_points: u32,
    /// Search samples.
    pub n_samples: u32,
    /// Degree (at most [`super::bspline::MAX_DEGREE`]).
    pub degree: u32,
    /// Distinct control points.
    pub n_ctrl: u32,
    /// Knots (the unrolled vector on periodic curves).
    pub n_knots: u32,
    /// 1 on closed (periodic) curves.
    pub periodic: u32,
    /// 0 PDM, 1 TDM, 2 SDM.
    pub method: u32,
    /// 2 planar, 3 space curve.
    pub dim: u32,
    /// Parameter domain.
    pub lo: f32,
    /// Parameter domain.
    pub hi: f32,
    /// Newton's step limit (the longest span).
    pub max_step: f32,
    /// Planar curves: +1 left normal, −1 right normal.
    pub normal_sign: f32,
}

/// One data point's result (`FootRecord` in the shader), in the stage's frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FootRecord {
    /// Foot point (xyz) and parameter (w).
    pub x: [f32; 4],
    /// Unit normal of planar curves (xyz; zero in 3D) and the squared distance (w).
    pub normal: [f32; 4],
    /// The symmetric form: `a00, a01, a02, a11`.
    pub a0: [f32; 4],
    /// `a12, a22`, then the first basis function's unrolled index and the order, as u32 bits.
    pub a1: [f32; 4],
    /// Basis values 0..4 at the foot parameter.
    pub w0: [f32; 4],
    /// Basis values 4..8.
    pub w1: [f32; 4],
}

impl FootRecord {
    /// The foot parameter.
    pub fn param(&self) -> f32 {
        self.x[3]
    }

    /// The squared distance of the data point from its foot point.
    pub fn distance_squared(&self) -> f32 {
        self.normal[3]
    }

    /// Unrolled index of the first non-zero basis function, and the number of them.
    pub fn basis_range(&self) -> (u32, u32) {
        (self.a1[2].to_bits(), self.a1[3].to_bits())
    }

    /// The form's entry `(r, c)` (symmetric, `r, c < 3`).
    pub fn form(&self, r: usize, c: usize) -> f32 {
        let (r, c) = if r <= c { (r, c) } else { (c, r) };
        match (r, c) {
            (0, 0) => self.a0[0],
            (0, 1) => self.a0[1],
            (0, 2) => self.a0[2],
            (1, 1) => self.a0[3],
            (1, 2) => self.a1[0],
            _ => self.a1[1],
        }
    }

    /// Basis value `j` (`j < 8`).
    pub fn basis_value(&self, j: usize) -> f32 {
        if j < 4 {
            self.w0[j]
        } else {
            self.w1[j - 4]
        }
    }
}

struct Chunk {
    range: std::ops::Range<usize>,
    points: wgpu::Buffer,
    feet: wgpu::Buffer,
}

/// The foot-point stage for one set of data points on a context.
pub struct GpuFootPoints<const D: usize> {
    ctx: GpuContext,
    origin: SVector<f64, D>,
    chunks: Vec<Chunk>,
}

fn method_code(m: Method) -> u32 {
    match m {
        Method::Pdm => 0,
        Method::Tdm => 1,
        Method::Sdm => 2,
    }
}

impl<const D: usize> GpuFootPoints<D> {
    /// Uploads `points` (relative to their centroid) for the foot-point passes of one fit.
    ///
    /// # Errors
    /// [`GpuError::InvalidInput`] unless `D` is 2 or 3; out of memory. Points beyond one
    /// binding or one dispatch are split into several.
    pub fn new(ctx: GpuContext, points: &[SVector<f64, D>]) -> Result<Self, GpuError> {
        if !(2..=3).contains(&D) {
            return Err(GpuError::InvalidInput(format!(
                "fit_foot_points: curves in 2 or 3 dimensions, not {D}"
            )));
        }
        let origin = if points.is_empty() {
            SVector::zeros()
        } else {
            points.iter().sum::<SVector<f64, D>>() / points.len() as f64
        };
        let rec = std::mem::size_of::<FootRecord>();
        // A chunk is one dispatch: at most one binding of records and one dimension of
        // workgroups.
        let max_groups = ctx.limits().max_compute_workgroups_per_dimension as u64;
        let max_bytes = ctx
            .limits()
            .max_storage_buffer_binding_size
            .min(max_groups * FOOT_WG as u64 * rec as u64);
        let mut chunks = Vec::new();
        for range in chunk_ranges(points.len(), rec, FOOT_WG as usize, max_bytes)? {
            let local: Vec<[f32; 4]> = points[range.clone()]
                .iter()
                .map(|p| to_f32x4(&(p - origin)))
                .collect();
            let p = upload_storage(
                &ctx,
                "fit_foot_points points",
                &local,
                wgpu::BufferUsages::empty(),
            )?;
            let f = crate::gpu::buffers::zeroed(
                &ctx,
                "fit_foot_points records",
                (range.len() * rec) as u64,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            )?;
            chunks.push(Chunk {
                range,
                points: p,
                feet: f,
            });
        }
        Ok(Self {
            ctx,
            origin,
            chunks,
        })
    }

    /// The context it runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// The point the records' coordinates are relative to (the data's centroid).
    pub fn origin(&self) -> SVector<f64, D> {
        self.origin
    }

    /// The raw f32 records of every data point on `curve`, searching from `samples_per_span`
    /// samples per knot span, with the error forms of `method`.
    ///
    /// # Errors
    /// Out of memory, device lost, validation; [`GpuError::InvalidInput`] for a curve the
    /// shader cannot take (degree above 7).
    pub fn records(
        &self,
        curve: &BSplineCurve<D>,
        method: Method,
        samples_per_span: usize,
    ) -> Result<Vec<FootRecord>, GpuError> {
        let search = curve.search_samples(samples_per_span.max(1));
        self.run(curve, method, &search)
    }

    /// The foot points of the data on `curve` (as [`super::curve_foot_points`], from the f32
    /// records without polishing).
    ///
    /// # Errors
    /// As [`Self::records`].
    pub fn foot_points(
        &self,
        curve: &BSplineCurve<D>,
        samples_per_span: usize,
    ) -> Result<Vec<FootPoint<D>>, GpuError> {
        Ok(self
            .records(curve, Method::Pdm, samples_per_span.max(2))?
            .iter()
            .map(|r| {
                let mut point = self.origin;
                for k in 0..D {
                    point[k] += r.x[k] as f64;
                }
                FootPoint {
                    param: [r.param() as f64, 0.0],
                    point,
                    distance: (r.distance_squared() as f64).sqrt(),
                }
            })
            .collect())
    }

    /// The fitting loop's foot points: the GPU's search, then each point polished on the host
    /// (f64 Newton from the GPU's parameter, f64 form; see the module docs).
    pub(crate) fn feet(
        &self,
        curve: &BSplineCurve<D>,
        points: &[SVector<f64, D>],
        method: Method,
        samples_per_span: usize,
    ) -> Result<Vec<Foot<D>>, GpuError> {
        let uploaded = self.chunks.last().map_or(0, |c| c.range.end);
        if points.len() != uploaded {
            return Err(GpuError::InvalidInput(format!(
                "fit_foot_points: {} points given, {uploaded} uploaded",
                points.len()
            )));
        }
        let search = curve.search_samples(samples_per_span);
        let records = self.run(curve, method, &search)?;
        let starts: Vec<f64> = records.iter().map(|r| r.param() as f64).collect();
        Ok(curve.feet_from(points, &starts, method, &search))
    }

    /// Every data point's foot point with its error form and normal, from the f32 records
    /// (as [`super::curve_foot_forms`] computes them on the CPU).
    ///
    /// # Errors
    /// As [`Self::records`].
    pub fn foot_forms(
        &self,
        curve: &BSplineCurve<D>,
        method: Method,
        samples_per_span: usize,
    ) -> Result<Vec<FootForm<D>>, GpuError> {
        Ok(self
            .records(curve, method, samples_per_span.max(2))?
            .iter()
            .map(|r| FootForm::from(&self.to_foot(r)))
            .collect())
    }

    /// One record as a foot point in world coordinates (f32 precision).
    fn to_foot(&self, r: &FootRecord) -> Foot<D> {
        let mut x = self.origin;
        let mut normal = SVector::<f64, D>::zeros();
        let mut a = nalgebra::SMatrix::<f64, D, D>::zeros();
        for i in 0..D {
            x[i] += r.x[i] as f64;
            normal[i] = r.normal[i] as f64;
            for j in 0..D {
                a[(i, j)] = r.form(i, j) as f64;
            }
        }
        Foot {
            param: [r.param() as f64, 0.0],
            x,
            a,
            normal,
        }
    }

    fn run(
        &self,
        curve: &BSplineCurve<D>,
        method: Method,
        search: &super::shapes::SearchSamples<D>,
    ) -> Result<Vec<FootRecord>, GpuError> {
        let ctx = &self.ctx;
        let k = &curve.knots;
        if k.degree() > 7 {
            return Err(GpuError::InvalidInput(format!(
                "fit_foot_points: degree {} above the shader's 7",
                k.degree()
            )));
        }
        let (lo, hi) = k.domain();
        let knots: Vec<f32> = k.knots().iter().map(|&t| t as f32).collect();
        let control: Vec<[f32; 4]> = curve
            .control
            .iter()
            .map(|c| to_f32x4(&(c - self.origin)))
            .collect();
        let samples: Vec<[f32; 4]> = search
            .x
            .iter()
            .zip(&search.params)
            .map(|(x, &u)| {
                let mut s = to_f32x4(&(x - self.origin));
                s[3] = u as f32;
                s
            })
            .collect();
        let kb = upload_storage(
            ctx,
            "fit_foot_points knots",
            &knots,
            wgpu::BufferUsages::empty(),
        )?;
        let cb = upload_storage(
            ctx,
            "fit_foot_points control points",
            &control,
            wgpu::BufferUsages::empty(),
        )?;
        let sb = upload_storage(
            ctx,
            "fit_foot_points samples",
            &samples,
            wgpu::BufferUsages::empty(),
        )?;
        let id = ShaderModuleId::FitFootPoints;
        let pipeline = ctx.pipeline(id, "foot_points")?;
        let mut out = Vec::with_capacity(self.chunks.last().map_or(0, |c| c.range.end));
        for chunk in &self.chunks {
            let params = FootParams {
                n_points: chunk.range.len() as u32,
                n_samples: samples.len() as u32,
                degree: k.degree() as u32,
                n_ctrl: k.len() as u32,
                n_knots: knots.len() as u32,
                periodic: k.is_periodic() as u32,
                method: method_code(method),
                dim: D as u32,
                lo: lo as f32,
                hi: hi as f32,
                max_step: search.max_step as f32,
                normal_sign: search.normal_sign as f32,
            };
            let ub = upload_uniform(ctx, "fit_foot_points params", &params)?;
            let bind_group = ctx.scoped(id.name(), 0, || {
                ctx.device().create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("fit_foot_points"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &[
                        bind_entry(0, &chunk.points),
                        bind_entry(1, &kb),
                        bind_entry(2, &cb),
                        bind_entry(3, &sb),
                        bind_entry(4, &chunk.feet),
                        bind_entry(5, &ub),
                    ],
                })
            })?;
            let groups = (chunk.range.len() as u32).div_ceil(FOOT_WG);
            let encoder = ctx.scoped(id.name(), 0, || {
                let mut encoder =
                    ctx.device()
                        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                            label: Some("fit_foot_points"),
                        });
                record_dispatch(
                    &mut encoder,
                    "fit_foot_points",
                    &pipeline,
                    &bind_group,
                    [groups, 1, 1],
                );
                encoder
            })?;
            ctx.submit_and_wait(id.name(), encoder)?;
            out.extend(read_back::<FootRecord>(
                ctx,
                &chunk.feet,
                0,
                chunk.range.len(),
            )?);
        }
        Ok(out)
    }
}

fn bind_entry(binding: u32, b: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry {
        binding,
        resource: b.as_entire_binding(),
    }
}

fn to_f32x4<const D: usize>(v: &SVector<f64, D>) -> [f32; 4] {
    let mut o = [0.0f32; 4];
    for k in 0..D.min(3) {
        o[k] = v[k] as f32;
    }
    o
}

/// A curve whose foot points come from the GPU stage: the fitting loop runs on it unchanged
/// (it is a [`Shape`] like the curve itself). A GPU failure mid-fit (out of memory, device
/// lost) switches the rest of the fit to the CPU pass; [`GpuCurve::failure`] says why.
#[derive(Clone)]
pub(crate) struct GpuCurve<const D: usize> {
    pub curve: BSplineCurve<D>,
    stage: std::sync::Arc<GpuStage<D>>,
}

struct GpuStage<const D: usize> {
    gpu: GpuFootPoints<D>,
    failure: std::sync::Mutex<Option<GpuError>>,
}

impl<const D: usize> GpuCurve<D> {
    pub fn new(curve: BSplineCurve<D>, gpu: GpuFootPoints<D>) -> Self {
        Self {
            curve,
            stage: std::sync::Arc::new(GpuStage {
                gpu,
                failure: std::sync::Mutex::new(None),
            }),
        }
    }

    /// The report of what ran the foot points.
    pub fn report(&self) -> crate::BackendReport {
        let ctx = self.stage.gpu.context();
        let a = ctx.adapter_report();
        let failure = self.failure();
        crate::BackendReport {
            kind: if failure.is_some() { "cpu" } else { "gpu" }.into(),
            threads: failure.is_some().then(rayon::current_num_threads),
            adapter: Some(format!(
                "{} ({}, {} {}, {})",
                a.name, a.device_type, a.driver, a.driver_info, a.backend
            )),
            software: ctx
                .adapter_info()
                .is_some_and(|i| i.device_type == wgpu::DeviceType::Cpu),
            fallback: failure.map(|e| format!("the GPU failed during the fit: {e}")),
            device: Some(a),
        }
    }

    /// The GPU error that stopped the stage, if it is one the CPU cannot stand in for (a
    /// validation error is a bug to report, not a reason to switch backends).
    pub fn take_fatal(&self) -> Option<GpuError> {
        let mut f = self.stage.failure.lock().ok()?;
        // What `crate::backend::recoverable_on_cpu` lets the registration recover from.
        let fatal = f.as_ref().is_some_and(|e| {
            !matches!(
                e,
                GpuError::OutOfMemory { .. } | GpuError::DeviceLost(_) | GpuError::TooLarge { .. }
            )
        });
        if fatal {
            f.take()
        } else {
            None
        }
    }

    /// The GPU error that switched the fit to the CPU, if one did.
    pub fn failure(&self) -> Option<String> {
        self.stage
            .failure
            .lock()
            .ok()
            .and_then(|f| f.as_ref().map(ToString::to_string))
    }
}

impl<const D: usize> Shape<D> for GpuCurve<D> {
    type At<'a> = <BSplineCurve<D> as Shape<D>>::At<'a>;
    fn basis_at(&self) -> Self::At<'_> {
        self.curve.basis_at()
    }
    fn control(&self) -> &[SVector<f64, D>] {
        self.curve.control()
    }
    fn control_mut(&mut self) -> &mut [SVector<f64, D>] {
        self.curve.control_mut()
    }
    fn foot_points(
        &self,
        points: &[SVector<f64, D>],
        method: Method,
        per_span: usize,
    ) -> Vec<Foot<D>> {
        let failed = self.stage.failure.lock().map_or(true, |f| f.is_some());
        if !failed {
            match self.stage.gpu.feet(&self.curve, points, method, per_span) {
                Ok(feet) => return feet,
                Err(e) => {
                    log::warn!("fit: the GPU foot-point stage failed, using the CPU: {e}");
                    if let Ok(mut f) = self.stage.failure.lock() {
                        *f = Some(e);
                    }
                }
            }
        }
        self.curve.foot_points(points, method, per_span)
    }
    fn samples(&self, per_span: usize) -> Vec<super::shapes::Sample<D>> {
        self.curve.samples(per_span)
    }
    fn gram(&self) -> Vec<f64> {
        self.curve.gram()
    }
    fn can_enclose(&self) -> bool {
        self.curve.can_enclose()
    }
}
