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

/// Reads the x, y, z float properties of a binary little-endian PLY file (test data only; the
/// library's readers live in `d2reg::io`). Drops the points at exactly (0, 0, 0), which are the
/// invalid returns of the LiDAR pair.
pub fn read_ply_xyz(path: &str) -> Vec<Vec3> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let end = b"end_header\n";
    let header_len = bytes
        .windows(end.len())
        .position(|w| w == end)
        .unwrap_or_else(|| panic!("{path}: no end_header"))
        + end.len();
    let header = std::str::from_utf8(&bytes[..header_len]).expect("ASCII header");
    assert!(
        header.contains("binary_little_endian"),
        "{path}: not binary LE"
    );
    let mut count = 0usize;
    let mut props: Vec<(String, usize)> = Vec::new();
    for line in header.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.as_slice() {
            ["element", "vertex", n] => count = n.parse().expect("vertex count"),
            ["property", ty, name] => {
                let size = match *ty {
                    "float" | "float32" | "int" | "uint" => 4,
                    "double" | "float64" => 8,
                    "uchar" | "char" | "uint8" => 1,
                    "short" | "ushort" => 2,
                    other => panic!("{path}: property type {other}"),
                };
                props.push((name.to_string(), size));
            }
            _ => {}
        }
    }
    let stride: usize = props.iter().map(|p| p.1).sum();
    let offset = |name: &str| {
        let mut o = 0;
        for (n, s) in &props {
            if n == name {
                return o;
            }
            o += s;
        }
        panic!("{path}: no property {name}")
    };
    let (ox, oy, oz) = (offset("x"), offset("y"), offset("z"));
    let f = |b: &[u8], o: usize| f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    bytes[header_len..header_len + count * stride]
        .chunks_exact(stride)
        .map(|r| Vec3::new(f(r, ox), f(r, oy), f(r, oz)))
        .filter(|p| p.length_squared() >= 1e-3)
        .collect()
}

/// A cloud from world points with a zero origin.
pub fn cloud(points: Vec<Vec3>) -> d2reg::PointCloud {
    d2reg::PointCloud::new(DVec3::ZERO, points).expect("finite points")
}
