//! Out-of-memory and device loss on the GPU are typed errors, and under `BackendChoice::Auto` a
//! registration that meets one reruns on the CPU and says so in its backend report.
//!
//! The failures are injected with `d2reg::gpu::testing::inject_fault` (armed per thread, off by
//! default): out-of-memory through the submission's own error-scope mapping, device loss by
//! destroying the device so that wgpu loses it for real. `tests/gpu_oom.rs` has an
//! allocation that the driver itself refuses.
//!
//! `register` runs on the process's shared GPU context, and the device-loss fault destroys its
//! device, so these tests take turns ([`serial`]); the next registration after a loss gets a new
//! shared device, which `auto_falls_back_to_the_cpu_when_the_device_is_lost` checks.

mod gpu_common;

use d2reg::gpu::testing::{clear_fault, faults_fired, inject_fault, Fault};
use d2reg::gpu::GpuError;
use d2reg::{se3, synthetic, BackendChoice, Error, Metric, PointCloud, RegistrationOptions};

/// Holds the lock that keeps these tests from running at the same time (a poisoned lock, left
/// by a failed test, still serialises).
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

/// The synthetic surface and a moved scan of it (as in `register`'s example).
fn problem() -> (PointCloud, PointCloud) {
    let target = synthetic::model(60);
    let motion = se3::exp(&nalgebra::Vector6::new(0.05, 0.0, 0.02, 0.03, 0.0, 0.0));
    let source = synthetic::scan(3000, -0.5, 0.0, &motion, 1);
    (source, target)
}

fn opts(backend: BackendChoice) -> RegistrationOptions {
    RegistrationOptions::default()
        .metric(Metric::Plane)
        .backend(backend)
}

/// Registers with `fault` armed after `after` submissions; returns the result and whether the
/// fault fired.
fn register_with_fault(
    choice: BackendChoice,
    fault: Fault,
    after: u32,
) -> (Result<d2reg::Registration, Error>, bool) {
    let (source, target) = problem();
    let fired = faults_fired();
    inject_fault(fault, after);
    let r = d2reg::register(&source, &target, &opts(choice));
    let left = clear_fault();
    (r, left.is_none() && faults_fired() == fired + 1)
}

/// Sets `D2REG_ADAPTER` to this machine's adapter while held, so that `auto` runs on it even
/// when it is a software one (lavapipe), which `auto` passes over unless it is named; the
/// variable's old value comes back on drop. Only under [`serial`]: the environment is the
/// process's.
struct NamedAdapter(Option<std::ffi::OsString>);

impl NamedAdapter {
    fn set(ctx: &d2reg::gpu::GpuContext) -> Self {
        let old = std::env::var_os("D2REG_ADAPTER");
        std::env::set_var("D2REG_ADAPTER", ctx.adapter_report().name);
        Self(old)
    }
}

impl Drop for NamedAdapter {
    fn drop(&mut self) {
        match self.0.take() {
            Some(v) => std::env::set_var("D2REG_ADAPTER", v),
            None => std::env::remove_var("D2REG_ADAPTER"),
        }
    }
}

fn check_auto_falls_back(ctx: &d2reg::gpu::GpuContext, fault: Fault, message: &str) {
    let (source, target) = problem();
    let cpu = d2reg::register(&source, &target, &opts(BackendChoice::Cpu)).unwrap();
    let _named = NamedAdapter::set(ctx);
    // Without a fault, Auto runs on the GPU here (a GPU test: an adapter exists, and it is
    // named, so auto takes it even when it is software).
    let gpu = d2reg::register(&source, &target, &opts(BackendChoice::Auto)).unwrap();
    assert_eq!(gpu.backend.kind, "gpu");
    assert!(gpu.iterations >= 3, "{} iterations", gpu.iterations);
    // Mid-registration: after two submissions.
    let (r, fired) = register_with_fault(BackendChoice::Auto, fault, 2);
    assert!(fired, "the {fault:?} fault did not fire");
    let r = r.unwrap_or_else(|e| panic!("auto must fall back to the CPU, got {e}"));
    assert_eq!(r.backend.kind, "cpu", "{:?}", r.backend);
    let why = r.backend.fallback.as_deref().unwrap_or_default();
    assert!(
        why.starts_with("the GPU failed: ") && why.contains(message),
        "fallback reason: {why:?}"
    );
    eprintln!("{fault:?}: fallback reason {why:?}");
    // The CPU rerun is the CPU backend's registration, bit for bit.
    assert_eq!(r.transform, cpu.transform);
    assert_eq!(r.iterations, cpu.iterations);
    assert_eq!(r.fitness, cpu.fitness);
}

#[test]
fn auto_falls_back_to_the_cpu_when_the_gpu_runs_out_of_memory() {
    let _turn = serial();
    let Some(ctx) = gpu_common::gpu("fault_oom_auto") else {
        return;
    };
    check_auto_falls_back(&ctx, Fault::OutOfMemory, "out of GPU memory");
}

#[test]
fn auto_falls_back_to_the_cpu_when_the_device_is_lost() {
    let _turn = serial();
    let Some(ctx) = gpu_common::gpu("fault_lost_auto") else {
        return;
    };
    check_auto_falls_back(&ctx, Fault::DeviceLost, "GPU device lost");
    // The shared device is gone; the next registration runs on a new one.
    let (source, target) = problem();
    let r = d2reg::register(&source, &target, &opts(BackendChoice::Gpu))
        .expect("a new shared device after the loss");
    assert_eq!(r.backend.kind, "gpu");
}

#[test]
fn the_gpu_backend_returns_the_typed_error_instead() {
    let _turn = serial();
    if gpu_common::gpu("fault_gpu_choice").is_none() {
        return;
    }
    let (r, fired) = register_with_fault(BackendChoice::Gpu, Fault::OutOfMemory, 2);
    assert!(fired);
    match r {
        Err(Error::Gpu(GpuError::OutOfMemory { what, .. })) => {
            assert!(what.starts_with("linearize"), "{what}");
        }
        other => panic!("expected OutOfMemory, got {:?}", other.map(|r| r.backend)),
    }
    let (r, fired) = register_with_fault(BackendChoice::Gpu, Fault::DeviceLost, 2);
    assert!(fired);
    assert!(
        matches!(r, Err(Error::Gpu(GpuError::DeviceLost(_)))),
        "expected DeviceLost, got {:?}",
        r.map(|r| r.backend)
    );
}

#[test]
fn a_released_shared_context_is_replaced_by_a_new_one() {
    // Here rather than in gpu_context.rs: releasing the shared context must not race with the
    // tests there that compare it with itself.
    let _turn = serial();
    let Some(first) = gpu_common::gpu("release_shared") else {
        return;
    };
    assert!(d2reg::gpu::GpuContext::shared()
        .unwrap()
        .same_context(&first));
    d2reg::gpu::GpuContext::release_shared();
    let next = d2reg::gpu::GpuContext::shared().expect("a new shared context");
    assert!(!next.same_context(&first));
    // The released one still works for whoever holds it.
    let (source, target) = problem();
    let mut be = d2reg::gpu::GpuBackend::new(first);
    let r = d2reg::register_with(&mut be, &source, &target, &opts(BackendChoice::Gpu));
    assert!(r.is_ok_and(|r| r.converged));
}

#[test]
fn a_fault_armed_on_one_thread_does_not_reach_another() {
    let _turn = serial();
    if gpu_common::gpu("fault_thread_local").is_none() {
        return;
    }
    inject_fault(Fault::OutOfMemory, 0);
    let other = std::thread::spawn(|| {
        let (source, target) = problem();
        d2reg::register(&source, &target, &opts(BackendChoice::Gpu)).map(|r| r.backend.kind)
    })
    .join()
    .expect("thread");
    assert_eq!(other.unwrap(), "gpu");
    assert_eq!(clear_fault(), Some(Fault::OutOfMemory), "still armed here");
}

#[test]
fn faults_in_the_gpu_field_build_are_typed_errors_too() {
    // On lavapipe the registrations above build their fields with the CPU twin, so their
    // faults land in linearize; here the shader builds the field, on a private context (the
    // device-loss fault destroys the device it runs on).
    let _turn = serial();
    if gpu_common::gpu("fault_field_build").is_none() {
        return;
    }
    let model =
        std::sync::Arc::new(d2reg::field::Model::from_cloud(&synthetic::model(60)).unwrap());
    let field_opts = d2reg::field::FieldOptions {
        cell: 0.05,
        band: 0.1,
        max_bytes: 1 << 30,
    };
    for fault in [Fault::OutOfMemory, Fault::DeviceLost] {
        let ctx = d2reg::gpu::GpuContext::new_headless().unwrap();
        let mut gpu = d2reg::gpu::GpuBackend::new(ctx);
        gpu.set_field_build_on_gpu(true);
        let fired = faults_fired();
        inject_fault(fault, 0);
        let r = d2reg::backend::Backend::build_field(&mut gpu, model.clone(), &field_opts);
        assert!(
            clear_fault().is_none() && faults_fired() == fired + 1,
            "{fault:?} fired"
        );
        match (fault, r) {
            (Fault::OutOfMemory, Err(Error::Gpu(GpuError::OutOfMemory { what, .. }))) => {
                assert!(what.starts_with("field_build"), "{what}");
            }
            (Fault::DeviceLost, Err(Error::Gpu(GpuError::DeviceLost(_)))) => {}
            (f, r) => panic!("{f:?}: got {:?}", r.map(|f| f.allocated_bricks())),
        }
        assert_eq!(
            gpu.gpu_field_builds(),
            0,
            "{fault:?}: no field from a failed build"
        );
    }
}
