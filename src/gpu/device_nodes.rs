//! Whether this machine has a GPU at all, answered without loading a graphics driver.
//!
//! Creating a Vulkan instance loads every installed driver (Mesa installs lavapipe, radv, anv
//! and hasvk together), and on the 2-core VM that alone took 28-37 ms, about as long as the
//! whole registration of the LiDAR pair on the CPU. `BackendChoice::Auto` only wants a hardware
//! GPU, and on Linux every hardware GPU driver reaches its device through a device node, so
//! when none exists `auto` can choose the CPU backend without creating an instance. On other
//! systems there is no such cheap test and the adapters are enumerated as before.

use std::path::{Path, PathBuf};

/// The device nodes Linux GPU drivers open: DRM render nodes (`dri/renderD*`: Mesa's radv,
/// anv, hasvk, nvk, turnip, panvk, v3dv and venus, AMD's own drivers, PowerVR), NVIDIA's
/// proprietary driver (`nvidia0`, `nvidia1`, ...), WSL2's paravirtual GPU (`dxg`), and the
/// Android-style Adreno and Mali nodes (`kgsl*`, `mali*`). A display-only DRM device
/// (`dri/card*` without a render node, as a VM's emulated display adapter has) cannot run
/// compute and does not count.
pub(crate) fn gpu_device_node(dev: &Path) -> Option<PathBuf> {
    let names = |dir: &Path| -> Vec<String> {
        std::fs::read_dir(dir)
            .map(|entries| {
                entries
                    .filter_map(|e| e.ok())
                    .filter_map(|e| e.file_name().into_string().ok())
                    .collect()
            })
            .unwrap_or_default()
    };
    let mut render: Vec<String> = names(&dev.join("dri"))
        .into_iter()
        .filter(|n| n.starts_with("renderD"))
        .collect();
    render.sort();
    if let Some(n) = render.into_iter().next() {
        return Some(dev.join("dri").join(n));
    }
    let mut other: Vec<String> = names(dev)
        .into_iter()
        .filter(|n| {
            let nvidia = n
                .strip_prefix("nvidia")
                .is_some_and(|rest| !rest.is_empty() && rest.bytes().all(|b| b.is_ascii_digit()));
            nvidia || n == "dxg" || n.starts_with("kgsl") || n.starts_with("mali")
        })
        .collect();
    other.sort();
    other.into_iter().next().map(|n| dev.join(n))
}

/// The GPU device node that makes `BackendChoice::Auto` look for a hardware GPU on this
/// machine (the first of `/dev/dri/renderD*`, `/dev/nvidia<N>`, `/dev/dxg`, `/dev/kgsl*`,
/// `/dev/mali*`), `None` when there is none; always `None` off Linux, where `auto` enumerates
/// the adapters whatever this says.
pub fn linux_gpu_device_node() -> Option<PathBuf> {
    if cfg!(target_os = "linux") {
        gpu_device_node(Path::new("/dev"))
    } else {
        None
    }
}

/// Why `auto` need not look for a hardware GPU on this machine, or `None` when it must look
/// (a GPU device node exists, or the system is not Linux and gives no cheap answer).
pub(crate) fn no_gpu_here() -> Option<String> {
    if !cfg!(target_os = "linux") {
        return None;
    }
    match linux_gpu_device_node() {
        Some(_) => None,
        None => Some(
            "no GPU device node on this machine (/dev/dri/renderD*, /dev/nvidia*, /dev/dxg, \
             /dev/kgsl*, /dev/mali*), so no hardware GPU: auto runs the CPU backend without \
             loading the Vulkan drivers (--backend gpu, or D2REG_ADAPTER naming an adapter, \
             looks for software adapters too)"
                .into(),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev_with(files: &[&str]) -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        for f in files {
            let p = d.path().join(f);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, b"").unwrap();
        }
        d
    }

    #[test]
    fn a_render_node_or_a_vendor_node_is_a_gpu_and_nothing_else_is() {
        // A VM without a GPU: terminals, loop devices, kvm, an emulated display adapter.
        let none = dev_with(&["tty0", "loop0", "kvm", "null", "dri/card0", "nvidiactl"]);
        assert_eq!(gpu_device_node(none.path()), None);
        // An empty or missing /dev says the same, without an error.
        assert_eq!(gpu_device_node(&none.path().join("missing")), None);
        for (files, want) in [
            (
                &["dri/card0", "dri/renderD129", "dri/renderD128"][..],
                "dri/renderD128",
            ),
            (&["nvidiactl", "nvidia-uvm", "nvidia0"][..], "nvidia0"),
            (&["dxg"][..], "dxg"),
            (&["kgsl-3d0"][..], "kgsl-3d0"),
            (&["mali0"][..], "mali0"),
        ] {
            let d = dev_with(files);
            assert_eq!(
                gpu_device_node(d.path()),
                Some(d.path().join(want)),
                "{files:?}"
            );
        }
    }
}
