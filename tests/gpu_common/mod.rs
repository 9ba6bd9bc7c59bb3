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
            // Written to the stderr handle directly: libtest captures eprintln! of passing
            // tests, and a skip must be visible in a plain `cargo test`.
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "\n===== SKIPPED: no GPU adapter ({test}): {reason} =====\n"
            );
            None
        }
    }
}

use glam::{DVec3, Vec3};

/// The positions of a point cloud file read with `d2reg::io::read`, in world coordinates, minus
/// the points at exactly (0, 0, 0) (the invalid returns of the LiDAR pair).
pub fn read_xyz(path: &str) -> Vec<Vec3> {
    let loaded = d2reg::io::read(std::path::Path::new(path)).unwrap_or_else(|e| panic!("{e}"));
    let (cloud, _) = d2reg::preprocess::filter::remove_zeros(&loaded.cloud);
    (0..cloud.len()).map(|i| cloud.world(i).as_vec3()).collect()
}

/// A cloud from world points with a zero origin.
pub fn cloud(points: Vec<Vec3>) -> d2reg::PointCloud {
    d2reg::PointCloud::new(DVec3::ZERO, points).expect("finite points")
}
