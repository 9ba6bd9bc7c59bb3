//! Shared set-up for GPU tests, benches and examples (not part of the stable API), and a
//! fault-injection hook ([`inject_fault`]) that makes a submission fail with out-of-memory or
//! device loss, so that the CPU fallback of `BackendChoice::Auto` can be tested.
//!
//! GPU tests must not pass silently on a machine without a GPU: when no adapter is found they
//! fail if the environment asks for a GPU (`CI=true` or `D2REG_REQUIRE_GPU=1`) and otherwise
//! print a loud skip notice and return (see `tests/gpu_common/mod.rs`).

use std::cell::Cell;

use super::GpuContext;

/// Whether the environment demands a GPU (`CI=true` or `D2REG_REQUIRE_GPU=1`).
pub fn gpu_required() -> bool {
    let ci = std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true") || v == "1");
    let req = std::env::var("D2REG_REQUIRE_GPU").is_ok_and(|v| v == "1");
    ci || req
}

/// The process's shared headless context ([`GpuContext::shared`], the one
/// [`crate::make_backend`] uses), so that a test process creates one device rather than one
/// per test (each costs time on lavapipe and holds memory). `Err` holds the reason none exists.
///
/// The caller decides what a missing GPU means: `tests/gpu_common` fails the test when
/// [`gpu_required`] and otherwise prints a loud skip notice.
pub fn shared_context() -> Result<GpuContext, String> {
    GpuContext::shared().map_err(|e| e.to_string())
}

/// A failure that [`inject_fault`] makes a later GPU submission report. Test-only fault
/// injection, off unless armed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fault {
    /// The submission's out-of-memory error scope reports an error, as wgpu's does when the
    /// device cannot allocate; it reaches the caller through the same mapping as a real one:
    /// [`super::GpuError::OutOfMemory`] naming the operation.
    OutOfMemory,
    /// The device is destroyed just before the submission (`wgpu::Device::destroy`), so wgpu
    /// loses it for real and fires the device-lost callback: [`super::GpuError::DeviceLost`]
    /// from then on, for every user of the device. Arm it only where no other thread is using
    /// the device: `register` runs on [`GpuContext::shared`], whose next caller then gets a
    /// new device.
    DeviceLost,
}

thread_local! {
    /// The armed fault and how many submissions of this thread to let pass first.
    static ARMED: Cell<Option<(Fault, u32)>> = const { Cell::new(None) };
    /// Faults fired on this thread.
    static FIRED: Cell<u32> = const { Cell::new(0) };
}

/// Arms `fault` for the calling thread: after `after` more GPU submissions by this thread
/// succeed, the next one fails with it (error scopes are per thread in wgpu, and so is this).
/// Replaces any fault armed before.
pub fn inject_fault(fault: Fault, after: u32) {
    ARMED.with(|a| a.set(Some((fault, after))));
}

/// Disarms this thread's fault; returns it if it had not fired yet.
pub fn clear_fault() -> Option<Fault> {
    ARMED.with(|a| a.take()).map(|(f, _)| f)
}

/// How many injected faults have fired on this thread.
pub fn faults_fired() -> u32 {
    FIRED.with(Cell::get)
}

/// Called by every submission: the fault to report now, if one is armed and due.
pub(crate) fn take_due_fault() -> Option<Fault> {
    ARMED.with(|a| match a.get() {
        None => None,
        Some((fault, 0)) => {
            a.set(None);
            FIRED.with(|n| n.set(n.get() + 1));
            Some(fault)
        }
        Some((fault, n)) => {
            a.set(Some((fault, n - 1)));
            None
        }
    })
}
