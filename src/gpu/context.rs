//! [`GpuContext`]: the device and queue d2reg runs on, and the pipelines compiled for it.
//!
//! Two ways in:
//! - [`GpuContext::from_device`] for an application that already renders with wgpu: d2reg works
//!   on the host's device and queue and creates no instance or adapter of its own.
//! - [`GpuContext::new_headless`]: d2reg creates an instance on Vulkan, Metal or DX12 (never GL:
//!   wgpu's GL fallback on llvmpipe takes 11-69 s for its first compute dispatch), enumerates the
//!   adapters and picks a discrete GPU, then an integrated one, then a virtual one, then a CPU
//!   adapter (lavapipe); [`GpuContext::adapter_report`] says which one and why the others were
//!   skipped. [`GpuContext::shared_hardware`], what `BackendChoice::Auto` runs on, takes
//!   hardware adapters only ([`is_hardware`]) unless `D2REG_ADAPTER` names one.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::shaders::ShaderModuleId;
use super::{AdapterReport, GpuError, SkippedAdapter};

/// The smallest `max_compute_invocations_per_workgroup` d2reg's shaders need (they use 256
/// invocations per workgroup).
pub const REQUIRED_INVOCATIONS: u32 = 256;

struct Inner {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: Option<wgpu::AdapterInfo>,
    limits: wgpu::Limits,
    features: wgpu::Features,
    skipped: Vec<SkippedAdapter>,
    host_device: bool,
    /// Set by the device-lost callback (headless contexts only: a host's device keeps the host's
    /// callback).
    lost: Arc<Mutex<Option<String>>>,
    /// Compiled pipelines by (module, entry point). Shader modules compile once per context.
    pipelines: Mutex<PipelineCache>,
}

type PipelineCache = HashMap<(ShaderModuleId, &'static str), wgpu::ComputePipeline>;

/// The device and queue d2reg runs on, and the pipelines compiled for them.
///
/// Cheap to clone (an `Arc` inside) and `Send + Sync`: several threads may run d2reg work on one
/// context at the same time. Error scopes are per thread in wgpu, so each thread's errors are
/// reported to that thread.
#[derive(Clone)]
pub struct GpuContext {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter_report())
            .finish_non_exhaustive()
    }
}

// A context is shared across threads; a change in wgpu that broke this would be caught here.
const _: () = {
    const fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<GpuContext>();
};

fn backend_name(b: wgpu::Backend) -> String {
    format!("{b:?}")
}

/// The slot of [`GpuContext::shared`]. A panic elsewhere while the lock was held leaves the slot
/// as valid as before, so a poisoned lock is taken as it is.
fn lock_shared() -> std::sync::MutexGuard<'static, Option<GpuContext>> {
    static SHARED: Mutex<Option<GpuContext>> = Mutex::new(None);
    SHARED.lock().unwrap_or_else(|p| p.into_inner())
}

/// What [`GpuContext::shared_hardware`] found when no hardware adapter was there: the
/// `D2REG_ADAPTER` value it searched under and the listing of what it passed over. Taken before
/// the shared slot when both are held.
fn lock_no_hardware() -> std::sync::MutexGuard<'static, Option<(Option<String>, String)>> {
    static NONE: Mutex<Option<(Option<String>, String)>> = Mutex::new(None);
    NONE.lock().unwrap_or_else(|p| p.into_inner())
}

/// Why the headless search does not use an adapter described by `info`, with compute shaders
/// (`compute`) and `limits`, under the `D2REG_ADAPTER` filter (lower case); `None` when it is a
/// candidate.
fn skip_reason(
    info: &wgpu::AdapterInfo,
    compute: bool,
    limits: &wgpu::Limits,
    name_filter: Option<&str>,
    search: Search,
) -> Option<String> {
    if info.backend == wgpu::Backend::Gl {
        // Not enabled in the instance; kept as a guard should the backend set ever change.
        return Some("GL backend is never used (first dispatch takes 11-69 s)".into());
    }
    if let Some(filter) = name_filter {
        if !info.name.to_lowercase().contains(filter) {
            return Some(format!("name does not contain D2REG_ADAPTER={filter:?}"));
        }
    }
    if !compute {
        return Some("no compute shaders".into());
    }
    if let Some(why) = unsupported_reason(limits) {
        return Some(why);
    }
    if search == Search::Hardware && name_filter.is_none() {
        return software_reason(info.device_type);
    }
    None
}

/// Which adapters a headless search may choose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Search {
    /// Any usable adapter, a CPU adapter (lavapipe) last: `--backend gpu`, [`GpuContext::shared`].
    Any,
    /// Hardware adapters only (discrete, integrated, virtual GPU): what `auto` runs on, since on
    /// a machine whose only adapter is software the CPU backend runs the same stages several
    /// times faster on the same cores. A `D2REG_ADAPTER` filter lifts the restriction: an
    /// adapter named by the user is taken whatever its type.
    Hardware,
}

/// Whether `auto` may run on an adapter of type `t`: discrete, integrated and virtual GPUs are
/// hardware; a `Cpu` adapter (lavapipe, llvmpipe, SwiftShader, WARP) computes on this machine's
/// CPU, and `Other` says nothing about where it computes, so neither is chosen unasked.
pub fn is_hardware(t: wgpu::DeviceType) -> bool {
    matches!(
        t,
        wgpu::DeviceType::DiscreteGpu
            | wgpu::DeviceType::IntegratedGpu
            | wgpu::DeviceType::VirtualGpu
    )
}

/// Why `auto` passes over an adapter of type `t` (`None` for hardware): the sentence the result
/// and the command line's report carry.
fn software_reason(t: wgpu::DeviceType) -> Option<String> {
    if is_hardware(t) {
        return None;
    }
    let what = match t {
        wgpu::DeviceType::Cpu => "a software adapter that runs on this machine's CPU",
        _ => "an adapter of type Other, not known to be a GPU",
    };
    Some(format!(
        "{what}: auto runs the CPU backend instead, which is faster on the same cores \
         (--backend gpu, or D2REG_ADAPTER naming it, uses it)"
    ))
}

/// Sorts candidates into the order the headless search tries them: a discrete GPU first, then
/// integrated, virtual, other, and a CPU adapter (lavapipe) last. The sort is stable: among
/// equal types the driver's enumeration order decides.
fn by_preference<T>(candidates: &mut [(T, wgpu::AdapterInfo)]) {
    candidates.sort_by_key(|(_, info)| device_rank(info.device_type));
}

/// Preference order of device types: lower is better.
fn device_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// The limit and feature checks shared by both constructors; `None` when the device is usable.
fn unsupported_reason(limits: &wgpu::Limits) -> Option<String> {
    if limits.max_compute_invocations_per_workgroup < REQUIRED_INVOCATIONS
        || limits.max_compute_workgroup_size_x < REQUIRED_INVOCATIONS
    {
        return Some(format!(
            "max_compute_invocations_per_workgroup = {}, max_compute_workgroup_size_x = {}; \
             d2reg needs {REQUIRED_INVOCATIONS}",
            limits.max_compute_invocations_per_workgroup, limits.max_compute_workgroup_size_x
        ));
    }
    if limits.max_storage_buffers_per_shader_stage < 7 {
        return Some(format!(
            "max_storage_buffers_per_shader_stage = {}; d2reg needs 7",
            limits.max_storage_buffers_per_shader_stage
        ));
    }
    None
}

impl GpuContext {
    /// Wraps a device and queue the host application already has.
    ///
    /// Creates no instance, adapter or device: d2reg's buffers and pipelines live on `device`,
    /// its work is submitted to `queue`. The device's own limits and features are used (enable
    /// [`wgpu::Features::SUBGROUP`] on it for faster reductions). The host's uncaptured-error
    /// handler and device-lost callback are left alone; d2reg catches its own errors with error
    /// scopes.
    ///
    /// # Arguments
    /// - `info`: the adapter's info, if the host has it; it only feeds [`Self::adapter_report`].
    ///
    /// # Errors
    /// [`GpuError::Unsupported`] when the device allows fewer than 256 invocations per workgroup
    /// or fewer than 7 storage buffers per shader stage.
    pub fn from_device(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        info: Option<wgpu::AdapterInfo>,
    ) -> Result<Self, GpuError> {
        let limits = device.limits();
        if let Some(reason) = unsupported_reason(&limits) {
            return Err(GpuError::Unsupported(reason));
        }
        Ok(Self {
            inner: Arc::new(Inner {
                device: device.clone(),
                queue: queue.clone(),
                info,
                features: device.features(),
                limits,
                skipped: Vec::new(),
                host_device: true,
                lost: Arc::new(Mutex::new(None)),
                pipelines: Mutex::new(HashMap::new()),
            }),
        })
    }

    /// Creates its own instance (Vulkan, Metal, DX12; never GL), picks an adapter and creates a
    /// device on it.
    ///
    /// Preference: discrete GPU, integrated GPU, virtual GPU, other, CPU (lavapipe). If the
    /// environment variable `D2REG_ADAPTER` is set, only adapters whose name contains it
    /// (case-insensitive) are considered. The device gets the adapter's own limits (wgpu's
    /// defaults allow only 16 KiB of workgroup memory) and [`wgpu::Features::SUBGROUP`] when
    /// offered.
    ///
    /// # Errors
    /// [`GpuError::NoAdapter`] listing every adapter found and why it was skipped (or saying
    /// that none was found, which usually means no Vulkan driver is installed: on Debian,
    /// `apt-get install mesa-vulkan-drivers` gives lavapipe); [`GpuError::RequestDevice`] when
    /// every usable adapter refused to create a device.
    pub fn new_headless() -> Result<Self, GpuError> {
        pollster::block_on(Self::new_headless_async(Search::Any))
    }

    /// The process's shared headless context: made by [`Self::new_headless`] on the first call
    /// and handed out again by every later one, with the pipelines already compiled for it.
    /// [`crate::make_backend`] (so [`crate::register`] under `BackendChoice::Auto` or `Gpu`)
    /// runs on it: a program that registers many pairs creates one device and compiles d2reg's
    /// pipelines once, not on every call (which made ten registrations of a 3,000-point pair
    /// on lavapipe 2.4x slower).
    ///
    /// Once that device is lost, the next call makes a new context in its place. A failure is
    /// not remembered: the next call tries again. `D2REG_ADAPTER` is read when the context is
    /// made, so a later change applies only after a device loss. The device lives until
    /// [`Self::release_shared`] or the end of the process; make a private one with
    /// [`Self::new_headless`] to control its lifetime yourself.
    ///
    /// # Errors
    /// Those of [`Self::new_headless`].
    pub fn shared() -> Result<Self, GpuError> {
        let mut slot = lock_shared();
        if let Some(ctx) = slot.as_ref() {
            // Let a pending device-lost callback run before the check.
            let _ = ctx.inner.device.poll(wgpu::PollType::Poll);
            if ctx.check_lost().is_ok() {
                return Ok(ctx.clone());
            }
            log::warn!("the shared GPU device was lost; creating a new one");
        }
        *slot = None;
        let ctx = Self::new_headless()?;
        *slot = Some(ctx.clone());
        Ok(ctx)
    }

    /// The shared context ([`Self::shared`]) if it runs on a hardware GPU ([`is_hardware`]), else
    /// why not: the context `BackendChoice::Auto` runs on. When no shared context exists yet,
    /// the headless search looks at hardware adapters only, so on a machine whose only adapter
    /// is software (lavapipe) no device is created at all. With `D2REG_ADAPTER` set, the adapter
    /// it names is taken whatever its type: the user asked for it.
    ///
    /// On Linux, a machine with no GPU device node (no DRM render node, no NVIDIA, WSL2, Adreno
    /// or Mali node) has no hardware GPU, and the answer comes without creating an instance,
    /// which would load every installed Vulkan driver for nothing.
    ///
    /// The answer "no hardware GPU" is remembered for the process (per `D2REG_ADAPTER` value;
    /// [`Self::release_shared`] forgets it), so that a program registering many pairs on such a
    /// machine enumerates the adapters once.
    ///
    /// # Errors
    /// [`GpuError::NoAdapter`] listing every adapter found and why it was passed over.
    pub fn shared_hardware() -> Result<Self, GpuError> {
        let filter = std::env::var("D2REG_ADAPTER")
            .ok()
            .filter(|s| !s.is_empty());
        let mut none = lock_no_hardware();
        if let Some((f, why)) = none.as_ref() {
            if *f == filter {
                return Err(GpuError::NoAdapter(why.clone()));
            }
        }
        // No GPU device node: no hardware adapter can exist, and creating an instance only to
        // find lavapipe would load every Vulkan driver (28-37 ms on the 2-core VM).
        if filter.is_none() {
            if let Some(why) = super::device_nodes::no_gpu_here() {
                *none = Some((filter, why.clone()));
                return Err(GpuError::NoAdapter(why));
            }
        }
        let mut slot = lock_shared();
        if let Some(ctx) = slot.as_ref() {
            let _ = ctx.inner.device.poll(wgpu::PollType::Poll);
            if ctx.check_lost().is_ok() {
                let t = ctx.inner.info.as_ref().map(|i| i.device_type);
                return match t.and_then(software_reason) {
                    Some(why) if filter.is_none() => {
                        let report = ctx.adapter_report();
                        Err(GpuError::NoAdapter(format!(
                            "{} ({}, {}): {why}",
                            report.name, report.backend, report.device_type
                        )))
                    }
                    _ => Ok(ctx.clone()),
                };
            }
            log::warn!("the shared GPU device was lost; creating a new one");
        }
        *slot = None;
        match pollster::block_on(Self::new_headless_async(Search::Hardware)) {
            Ok(ctx) => {
                *slot = Some(ctx.clone());
                Ok(ctx)
            }
            Err(GpuError::NoAdapter(why)) => {
                *none = Some((filter, why.clone()));
                Err(GpuError::NoAdapter(why))
            }
            Err(e) => Err(e),
        }
    }

    /// Lets go of the shared context ([`Self::shared`]): its device is destroyed once the last
    /// clone in use (a backend still running, say) is dropped, and the next [`Self::shared`]
    /// makes a new one. The `d2reg` command calls it before exiting; a program that wants no
    /// live device at exit (some drivers' exit handlers have misbehaved with one) can too.
    pub fn release_shared() {
        lock_no_hardware().take();
        let old = lock_shared().take();
        drop(old);
    }

    /// Whether `self` and `other` are clones of one context (one device, one pipeline cache),
    /// as every [`Self::shared`] call returns until its device is lost.
    pub fn same_context(&self, other: &GpuContext) -> bool {
        Arc::ptr_eq(&self.inner, &other.inner)
    }

    async fn new_headless_async(search: Search) -> Result<Self, GpuError> {
        let backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let name_filter = std::env::var("D2REG_ADAPTER")
            .ok()
            .filter(|s| !s.is_empty())
            .map(|s| s.to_lowercase());

        let mut skipped = Vec::new();
        let mut candidates = Vec::new();
        for adapter in instance.enumerate_adapters(backends).await {
            let info = adapter.get_info();
            let compute = adapter
                .get_downlevel_capabilities()
                .flags
                .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS);
            match skip_reason(
                &info,
                compute,
                &adapter.limits(),
                name_filter.as_deref(),
                search,
            ) {
                Some(reason) => skipped.push(SkippedAdapter {
                    name: info.name.clone(),
                    backend: backend_name(info.backend),
                    reason,
                }),
                None => candidates.push((adapter, info)),
            }
        }
        by_preference(&mut candidates);

        let mut failures = Vec::new();
        let mut chosen = None;
        for (adapter, info) in candidates {
            if chosen.is_some() {
                skipped.push(SkippedAdapter {
                    name: info.name.clone(),
                    backend: backend_name(info.backend),
                    reason: format!(
                        "{:?} ranks below the chosen adapter's type",
                        info.device_type
                    ),
                });
                continue;
            }
            let wanted = wgpu::Features::SUBGROUP;
            let desc = wgpu::DeviceDescriptor {
                label: Some("d2reg"),
                required_features: adapter.features() & wanted,
                required_limits: adapter.limits(),
                ..Default::default()
            };
            match adapter.request_device(&desc).await {
                Ok((device, queue)) => chosen = Some((device, queue, info)),
                Err(e) => {
                    let msg = format!("{} ({:?}): {e}", info.name, info.backend);
                    skipped.push(SkippedAdapter {
                        name: info.name.clone(),
                        backend: backend_name(info.backend),
                        reason: format!("request_device failed: {e}"),
                    });
                    failures.push(msg);
                }
            }
        }

        let Some((device, queue, info)) = chosen else {
            if !failures.is_empty() {
                return Err(GpuError::RequestDevice(failures.join("; ")));
            }
            let listing = if skipped.is_empty() {
                "no Vulkan, Metal or DX12 adapter found (is a Vulkan driver installed? \
                 on Debian: apt-get install mesa-vulkan-drivers)"
                    .to_string()
            } else {
                skipped
                    .iter()
                    .map(|s| format!("{} ({}): {}", s.name, s.backend, s.reason))
                    .collect::<Vec<_>>()
                    .join("; ")
            };
            return Err(GpuError::NoAdapter(listing));
        };

        let lost = Arc::new(Mutex::new(None));
        {
            let lost = Arc::clone(&lost);
            device.set_device_lost_callback(move |reason, message| {
                log::error!("GPU device lost ({reason:?}): {message}");
                if let Ok(mut slot) = lost.lock() {
                    *slot = Some(format!("{reason:?}: {message}"));
                }
            });
        }
        // wgpu's default handler panics; d2reg catches its errors in scopes, so anything that
        // reaches here escaped a scope and is logged instead.
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| {
            log::error!("uncaptured wgpu error: {e}");
        }));
        log::info!(
            "d2reg GPU: {} ({:?}, {:?}, driver {} {})",
            info.name,
            info.backend,
            info.device_type,
            info.driver,
            info.driver_info
        );
        Ok(Self {
            inner: Arc::new(Inner {
                limits: device.limits(),
                features: device.features(),
                device,
                queue,
                info: Some(info),
                skipped,
                host_device: false,
                lost,
                pipelines: Mutex::new(HashMap::new()),
            }),
        })
    }

    /// The same device with subgroup operations hidden, so the workgroup-memory reductions run
    /// (for tests and benchmarks that compare the two reductions on one device).
    pub fn without_subgroups(&self) -> Self {
        self.derived(
            self.inner.limits.clone(),
            self.inner.features - wgpu::Features::SUBGROUP,
        )
    }

    /// The same device, with `max_storage_buffer_binding_size` lowered to `bytes` (never raised)
    /// in everything d2reg plans: data chunks, field arrays split over several bindings, and
    /// the size checks of [`super::buffers`]. Lets tests run the multi-binding paths on small
    /// inputs; the device itself is unchanged.
    #[doc(hidden)]
    pub fn with_storage_binding_limit(&self, bytes: u64) -> Self {
        let mut limits = self.inner.limits.clone();
        limits.max_storage_buffer_binding_size = limits.max_storage_buffer_binding_size.min(bytes);
        self.derived(limits, self.inner.features)
    }

    /// The same device, with `max_compute_workgroups_per_dimension` lowered to `n` (never
    /// raised, at least 1) in everything d2reg plans, so that tests reach the dispatches that
    /// wrap their workgroups into a second dimension, and the batches of hypotheses, on small
    /// inputs (a real device needs 16.7M points in one chunk for that).
    #[doc(hidden)]
    pub fn with_max_workgroups_per_dimension(&self, n: u32) -> Self {
        let mut limits = self.inner.limits.clone();
        limits.max_compute_workgroups_per_dimension =
            limits.max_compute_workgroups_per_dimension.min(n.max(1));
        self.derived(limits, self.inner.features)
    }

    /// The same device, with `max_storage_buffers_per_shader_stage` lowered to `n` (never
    /// raised), so that tests can check what d2reg does on a device with few storage bindings.
    #[doc(hidden)]
    pub fn with_storage_buffers_per_stage(&self, n: u32) -> Self {
        let mut limits = self.inner.limits.clone();
        limits.max_storage_buffers_per_shader_stage =
            limits.max_storage_buffers_per_shader_stage.min(n);
        self.derived(limits, self.inner.features)
    }

    /// A context on the same device and queue with other limits or features (its own pipeline
    /// cache, the same device-lost state).
    fn derived(&self, limits: wgpu::Limits, features: wgpu::Features) -> Self {
        let i = &self.inner;
        Self {
            inner: Arc::new(Inner {
                device: i.device.clone(),
                queue: i.queue.clone(),
                info: i.info.clone(),
                limits,
                features,
                skipped: i.skipped.clone(),
                host_device: i.host_device,
                lost: Arc::clone(&i.lost),
                pipelines: Mutex::new(HashMap::new()),
            }),
        }
    }

    /// The wgpu device.
    pub fn device(&self) -> &wgpu::Device {
        &self.inner.device
    }

    /// The wgpu queue.
    pub fn queue(&self) -> &wgpu::Queue {
        &self.inner.queue
    }

    /// The device's limits.
    pub fn limits(&self) -> &wgpu::Limits {
        &self.inner.limits
    }

    /// The device's enabled features.
    pub fn features(&self) -> wgpu::Features {
        self.inner.features
    }

    /// The adapter's info, when known (always for [`Self::new_headless`]; for
    /// [`Self::from_device`] when the host passed it).
    pub fn adapter_info(&self) -> Option<&wgpu::AdapterInfo> {
        self.inner.info.as_ref()
    }

    /// Whether subgroup operations are enabled (the linearize and reduce shaders then use
    /// `subgroupAdd` instead of a workgroup-memory tree).
    pub fn has_subgroups(&self) -> bool {
        self.inner.features.contains(wgpu::Features::SUBGROUP)
    }

    /// Which adapter this context runs on, and which were skipped and why.
    pub fn adapter_report(&self) -> AdapterReport {
        let (name, driver, driver_info, backend, device_type) = match &self.inner.info {
            Some(i) => (
                i.name.clone(),
                i.driver.clone(),
                i.driver_info.clone(),
                backend_name(i.backend),
                format!("{:?}", i.device_type),
            ),
            None => (
                "host device (adapter info not given)".into(),
                String::new(),
                String::new(),
                "unknown".into(),
                "unknown".into(),
            ),
        };
        AdapterReport {
            name,
            driver,
            driver_info,
            backend,
            device_type,
            subgroups: self.has_subgroups(),
            host_device: self.inner.host_device,
            skipped: self.inner.skipped.clone(),
        }
    }

    /// `Err(DeviceLost)` once the device-lost callback has fired (headless contexts).
    pub(crate) fn check_lost(&self) -> Result<(), GpuError> {
        match self.inner.lost.lock() {
            Ok(slot) => match &*slot {
                Some(msg) => Err(GpuError::DeviceLost(msg.clone())),
                None => Ok(()),
            },
            Err(_) => Err(GpuError::DeviceLost("device-lost state poisoned".into())),
        }
    }

    /// After an error on a host application's device (made by [`Self::from_device`]), whether
    /// that device is lost. d2reg installs no device-lost callback there (the host owns it) and
    /// wgpu drops the device-lost errors of calls on a lost device, so a lost device would
    /// otherwise show up only as validation errors on invalid objects, which `auto` does not
    /// recover from. The probe: an empty submission, waited for; on a lost device the
    /// submission never happens and the wait names an index that does not exist. On d2reg's
    /// own devices the callback answers instead.
    pub(crate) fn host_device_lost(&self, after: &str) -> Result<(), GpuError> {
        if !self.inner.host_device {
            return Ok(());
        }
        let index = self.inner.queue.submit(std::iter::empty());
        match self.inner.device.poll(wgpu::PollType::Wait {
            submission_index: Some(index),
            timeout: None,
        }) {
            Err(wgpu::PollError::WrongSubmissionIndex(..)) => Err(GpuError::DeviceLost(format!(
                "the host application's device is lost (an empty submission was refused after \
                 {after})"
            ))),
            _ => Ok(()),
        }
    }

    /// Runs `f` inside validation, out-of-memory and internal error scopes and turns what they
    /// catch into a [`GpuError`] naming `what` (a shader or operation). `bytes` is reported with
    /// out-of-memory errors.
    pub(crate) fn scoped<T>(
        &self,
        what: &str,
        bytes: u64,
        f: impl FnOnce() -> T,
    ) -> Result<T, GpuError> {
        self.scoped_inner(what, bytes, false, f)
    }

    /// [`Self::scoped`]; with `injected_oom` (the test hook [`super::testing::inject_fault`])
    /// the out-of-memory scope reports an error even if wgpu's did not.
    fn scoped_inner<T>(
        &self,
        what: &str,
        bytes: u64,
        injected_oom: bool,
        f: impl FnOnce() -> T,
    ) -> Result<T, GpuError> {
        self.check_lost()?;
        let device = &self.inner.device;
        // Scopes are a per-thread stack: pushed and popped in reverse order on this thread.
        let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
        let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = f();
        let mut errors = pollster::block_on(async {
            [
                validation.pop().await,
                oom.pop().await,
                internal.pop().await,
            ]
        });
        if injected_oom && errors[1].is_none() {
            errors[1] = Some(wgpu::Error::OutOfMemory {
                source: Box::new(std::io::Error::other(
                    "out-of-memory fault injected by d2reg::gpu::testing",
                )),
            });
        }
        if let Some(e) = errors.into_iter().flatten().next() {
            // A lost device shows up first as validation errors on its objects; a non-blocking
            // poll delivers the device-lost callback so the error can say what happened.
            let _ = device.poll(wgpu::PollType::Poll);
            self.check_lost()?;
            self.host_device_lost(what)?;
            return Err(match e {
                wgpu::Error::OutOfMemory { .. } => GpuError::OutOfMemory {
                    what: what.to_string(),
                    bytes,
                },
                wgpu::Error::Validation { description, .. } => GpuError::Validation {
                    shader: what.to_string(),
                    message: description,
                },
                wgpu::Error::Internal { description, .. } => GpuError::Internal {
                    what: what.to_string(),
                    message: description,
                },
            });
        }
        Ok(value)
    }

    /// The compute pipeline for `entry` in shader module `id`, compiled on first use and cached.
    ///
    /// The layout is derived from the shader (bind group 0 holds all bindings).
    ///
    /// # Errors
    /// [`GpuError::Validation`] naming the shader when it does not compile on this device, and
    /// [`GpuError::Unsupported`] when it needs subgroups and the device has none.
    pub(crate) fn pipeline(
        &self,
        id: ShaderModuleId,
        entry: &'static str,
    ) -> Result<wgpu::ComputePipeline, GpuError> {
        let key = (id, entry);
        // Compiled while holding the lock: the bind group layouts of a pipeline with a derived
        // layout are exclusive to it, so two threads must never end up with two pipelines for
        // one key (a bind group made for one would not fit the other).
        let mut cache = self.lock_pipelines()?;
        if let Some(p) = cache.get(&key) {
            return Ok(p.clone());
        }
        if id.needs_subgroups() && !self.has_subgroups() {
            return Err(GpuError::Unsupported(format!(
                "shader {} needs wgpu::Features::SUBGROUP, which the device lacks",
                id.name()
            )));
        }
        let source = id.source();
        let label = format!("{}::{entry}", id.name());
        let pipeline = self.scoped(&label, 0, || {
            let module = self
                .inner
                .device
                .create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(id.name()),
                    source: wgpu::ShaderSource::Wgsl(source.into()),
                });
            self.inner
                .device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&label),
                    layout: None,
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    cache: None,
                })
        })?;
        cache.insert(key, pipeline.clone());
        Ok(pipeline)
    }

    fn lock_pipelines(&self) -> Result<std::sync::MutexGuard<'_, PipelineCache>, GpuError> {
        self.inner.pipelines.lock().map_err(|_| GpuError::Internal {
            what: "pipeline cache".into(),
            message: "a thread panicked while holding the cache lock".into(),
        })
    }

    /// Submits `encoder`'s commands and blocks until the GPU has finished them.
    pub(crate) fn submit_and_wait(
        &self,
        what: &str,
        encoder: wgpu::CommandEncoder,
    ) -> Result<(), GpuError> {
        let fault = super::testing::take_due_fault();
        if fault == Some(super::testing::Fault::DeviceLost) {
            log::warn!("test fault injection: destroying the device before {what}");
            self.inner.device.destroy();
        }
        let injected_oom = fault == Some(super::testing::Fault::OutOfMemory);
        let index = self.scoped_inner(what, 0, injected_oom, || {
            self.inner.queue.submit([encoder.finish()])
        })?;
        self.wait_for(what, index)
    }

    /// Blocks until submission `index` has finished.
    pub(crate) fn wait_for(
        &self,
        what: &str,
        index: wgpu::SubmissionIndex,
    ) -> Result<(), GpuError> {
        self.inner
            .device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: None,
            })
            .map_err(|e| {
                // A submission to a lost device fails without a scoped error, and the wait then
                // names a submission index that never existed; wgpu delivers the device-lost
                // callback at its next maintenance, which a non-blocking poll runs.
                let _ = self.inner.device.poll(wgpu::PollType::Poll);
                self.check_lost()
                    .and_then(|()| self.host_device_lost(what))
                    .err()
                    .unwrap_or_else(|| GpuError::Map(format!("waiting for {what}: {e}")))
            })?;
        self.check_lost()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(
        name: &str,
        device_type: wgpu::DeviceType,
        backend: wgpu::Backend,
    ) -> wgpu::AdapterInfo {
        wgpu::AdapterInfo {
            name: name.into(),
            vendor: 0,
            device: 0,
            device_type,
            device_pci_bus_id: String::new(),
            driver: String::new(),
            driver_info: String::new(),
            backend,
            subgroup_min_size: 4,
            subgroup_max_size: 128,
            transient_saves_memory: None,
            limit_bucket: None,
        }
    }

    #[test]
    fn the_headless_search_skips_what_it_cannot_use_and_says_why() {
        use wgpu::{Backend, DeviceType};
        let ok = wgpu::Limits::default();
        let gpu = info("Some GPU", DeviceType::DiscreteGpu, Backend::Vulkan);
        assert_eq!(skip_reason(&gpu, true, &ok, None, Search::Any), None);
        let gl = info("Some GPU", DeviceType::DiscreteGpu, Backend::Gl);
        assert!(skip_reason(&gl, true, &ok, None, Search::Any)
            .unwrap()
            .contains("GL backend"));
        let why = skip_reason(&gpu, true, &ok, Some("llvmpipe"), Search::Any).unwrap();
        assert!(why.contains("D2REG_ADAPTER=\"llvmpipe\""), "{why}");
        // The filter is matched against the lower-cased name.
        assert_eq!(
            skip_reason(&gpu, true, &ok, Some("some g"), Search::Any),
            None
        );
        assert!(skip_reason(&gpu, false, &ok, None, Search::Any)
            .unwrap()
            .contains("compute"));
        let small = wgpu::Limits {
            max_compute_invocations_per_workgroup: REQUIRED_INVOCATIONS / 2,
            ..ok.clone()
        };
        let why = skip_reason(&gpu, true, &small, None, Search::Any).unwrap();
        assert!(why.contains(&REQUIRED_INVOCATIONS.to_string()), "{why}");
    }

    #[test]
    fn auto_passes_over_software_adapters_unless_one_is_named() {
        use wgpu::{Backend, DeviceType};
        let ok = wgpu::Limits::default();
        for t in [
            DeviceType::DiscreteGpu,
            DeviceType::IntegratedGpu,
            DeviceType::VirtualGpu,
        ] {
            let gpu = info("Some GPU", t, Backend::Vulkan);
            assert!(is_hardware(t));
            assert_eq!(skip_reason(&gpu, true, &ok, None, Search::Hardware), None);
        }
        let lvp = info(
            "llvmpipe (LLVM 15.0.6, 256 bits)",
            DeviceType::Cpu,
            Backend::Vulkan,
        );
        let why = skip_reason(&lvp, true, &ok, None, Search::Hardware).unwrap();
        assert!(
            why.contains("software") && why.contains("CPU backend"),
            "{why}"
        );
        assert!(
            why.contains("--backend gpu") && why.contains("D2REG_ADAPTER"),
            "{why}"
        );
        let other = info("Mystery", DeviceType::Other, Backend::Vulkan);
        let why = skip_reason(&other, true, &ok, None, Search::Hardware).unwrap();
        assert!(why.contains("Other"), "{why}");
        // `--backend gpu` takes the software adapter; so does auto once the user names it.
        assert_eq!(skip_reason(&lvp, true, &ok, None, Search::Any), None);
        assert_eq!(
            skip_reason(&lvp, true, &ok, Some("llvmpipe"), Search::Hardware),
            None
        );
        // A filter that does not match still skips, for the filter's reason.
        let why = skip_reason(&lvp, true, &ok, Some("nvidia"), Search::Hardware).unwrap();
        assert!(why.contains("D2REG_ADAPTER"), "{why}");
    }

    #[test]
    fn a_real_gpu_is_tried_before_a_software_one_in_the_drivers_order() {
        use wgpu::{Backend, DeviceType};
        let mut c: Vec<(u32, wgpu::AdapterInfo)> = [
            (0, DeviceType::Cpu),
            (1, DeviceType::IntegratedGpu),
            (2, DeviceType::Other),
            (3, DeviceType::DiscreteGpu),
            (4, DeviceType::VirtualGpu),
            (5, DeviceType::DiscreteGpu),
            (6, DeviceType::Cpu),
        ]
        .into_iter()
        .map(|(i, t)| (i, info(&format!("adapter {i}"), t, Backend::Vulkan)))
        .collect();
        by_preference(&mut c);
        let order: Vec<u32> = c.iter().map(|(i, _)| *i).collect();
        assert_eq!(order, [3, 5, 1, 4, 2, 0, 6]);
    }

    fn ctx() -> Option<GpuContext> {
        match crate::gpu::testing::shared_context() {
            Ok(c) => Some(c),
            Err(reason) => {
                assert!(
                    !crate::gpu::testing::gpu_required(),
                    "a GPU is required but: {reason}"
                );
                // Straight to the stderr handle, which libtest does not capture.
                use std::io::Write;
                let _ = writeln!(
                    std::io::stderr(),
                    "===== SKIPPED: no GPU adapter: {reason} ====="
                );
                None
            }
        }
    }

    #[test]
    fn a_validation_error_is_a_value_naming_the_shader() {
        let Some(ctx) = ctx() else { return };
        let r = ctx.scoped("broken_test_shader", 0, || {
            ctx.device()
                .create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some("broken"),
                    source: wgpu::ShaderSource::Wgsl(
                        "@compute @workgroup_size(1) fn main() { let x: f32 = 1u; }".into(),
                    ),
                })
        });
        match r {
            Err(GpuError::Validation { shader, message }) => {
                assert_eq!(shader, "broken_test_shader");
                assert!(!message.is_empty());
            }
            other => panic!("expected a validation error, got {other:?}"),
        }
        // The scope stack is balanced afterwards: a valid operation succeeds.
        assert!(ctx
            .scoped("ok", 0, || ctx.device().limits().max_buffer_size)
            .is_ok());
    }

    #[test]
    fn a_buffer_above_max_buffer_size_is_a_validation_error_not_out_of_memory() {
        // What wgpu itself says about a buffer the device cannot have by its limits (the
        // buffer helpers refuse it earlier as TooLarge): a validation error, which the CPU
        // fallback must not hide.
        let Some(ctx) = ctx() else { return };
        let size = ctx.limits().max_buffer_size + 4;
        let e = ctx
            .scoped("oversized test buffer", size, || {
                ctx.device().create_buffer(&wgpu::BufferDescriptor {
                    label: Some("oversized test buffer"),
                    size,
                    usage: wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            })
            .unwrap_err();
        assert!(
            matches!(e, GpuError::Validation { ref shader, .. } if shader == "oversized test buffer"),
            "{e}"
        );
        assert!(!crate::backend::recoverable_on_cpu(&crate::Error::Gpu(e)));
        assert!(ctx.scoped("ok", 0, || ()).is_ok());
    }

    #[test]
    fn an_injected_out_of_memory_fault_fires_once_on_this_thread() {
        use crate::gpu::testing::{clear_fault, faults_fired, inject_fault, Fault};
        let Some(ctx) = ctx() else { return };
        let run = || {
            let encoder = ctx
                .device()
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            ctx.submit_and_wait("empty test submission", encoder)
        };
        let fired = faults_fired();
        inject_fault(Fault::OutOfMemory, 1);
        assert!(run().is_ok(), "one submission passes first");
        let e = run().unwrap_err();
        assert!(
            matches!(e, GpuError::OutOfMemory { ref what, .. } if what == "empty test submission"),
            "{e}"
        );
        assert!(run().is_ok(), "fires once");
        assert_eq!(faults_fired(), fired + 1);
        assert_eq!(clear_fault(), None);
    }

    #[test]
    fn a_dispatch_error_is_caught_at_submit() {
        let Some(ctx) = ctx() else { return };
        // Dispatching more workgroups than the device allows is a validation error of the pass.
        let pipeline = ctx
            .pipeline(ShaderModuleId::Reduce, "column_sums")
            .expect("reduce compiles");
        let mut encoder = ctx
            .device()
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
            pass.set_pipeline(&pipeline);
            // No bind group set: invalid.
            pass.dispatch_workgroups(1, 1, 1);
        }
        let e = ctx
            .submit_and_wait("reduce (no bind group)", encoder)
            .unwrap_err();
        assert!(
            matches!(e, GpuError::Validation { ref shader, .. } if shader == "reduce (no bind group)"),
            "{e}"
        );
    }
}
