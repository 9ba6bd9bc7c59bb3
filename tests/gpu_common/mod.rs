//! Shared by the GPU test files: get the process-wide GPU context or skip loudly.
#![allow(dead_code)]

use d2reg::gpu::GpuContext;

/// The shared headless context; `None` (after a loud notice) when there is no adapter and the
/// environment does not demand one. Fails the test when `CI=true` or `D2REG_REQUIRE_GPU=1`.
pub fn gpu(test: &str) -> Option<GpuContext> {
    match d2reg::gpu::testing::shared_context() {
        Ok(c) => Some(c),
        Err(reason) => {
            if d2reg::gpu::testing::gpu_required() {
                panic!("{test}: a GPU is required (CI=true or D2REG_REQUIRE_GPU=1) but: {reason}");
            }
            eprintln!("\n===== SKIPPED: no GPU adapter ({test}): {reason} =====\n");
            None
        }
    }
}
