//! Shared set-up for GPU tests, benches and examples (not part of the stable API).
//!
//! GPU tests must not pass silently on a machine without a GPU: when no adapter is found they
//! fail if the environment asks for a GPU (`CI=true` or `D2REG_REQUIRE_GPU=1`) and otherwise
//! print a loud skip notice and return (see `tests/gpu_common/mod.rs`).

use std::sync::OnceLock;

use super::GpuContext;

static CONTEXT: OnceLock<Result<GpuContext, String>> = OnceLock::new();

/// Whether the environment demands a GPU (`CI=true` or `D2REG_REQUIRE_GPU=1`).
pub fn gpu_required() -> bool {
    let ci = std::env::var("CI").is_ok_and(|v| v.eq_ignore_ascii_case("true") || v == "1");
    let req = std::env::var("D2REG_REQUIRE_GPU").is_ok_and(|v| v == "1");
    ci || req
}

/// One headless context per process, shared by every test in it (creating a device on lavapipe
/// costs tens of milliseconds and each one holds memory). `Err` holds the reason none exists.
///
/// The caller decides what a missing GPU means: `tests/gpu_common` fails the test when
/// [`gpu_required`] and otherwise prints a loud skip notice.
pub fn shared_context() -> Result<GpuContext, String> {
    CONTEXT
        .get_or_init(|| GpuContext::new_headless().map_err(|e| e.to_string()))
        .clone()
}
