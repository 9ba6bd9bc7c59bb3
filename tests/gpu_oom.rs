//! An allocation the device really refuses is [`GpuError::OutOfMemory`] naming the buffer, from
//! wgpu's out-of-memory error scope, and never a panic; the device stays usable.
//!
//! lavapipe allocates device memory from the process's own address space. Mesa 22.3.6's (the
//! one CI installs) maps it when the memory is allocated, so lowering `RLIMIT_AS` a little above
//! what the process already maps makes the driver fail a 1 GiB allocation with
//! `VK_ERROR_OUT_OF_DEVICE_MEMORY`, which wgpu reports to the out-of-memory scope. (A buffer
//! above `max_buffer_size` would be a validation error instead, and d2reg refuses it as
//! `TooLarge` before wgpu sees it.) The limit is process-wide, so this file holds this one test.
//!
//! Mesa 25.0.7's lavapipe maps the memory only when it is first used, so the allocation succeeds
//! (and using it under the limit crashes the driver with SIGSEGV instead of reporting an
//! error); there, and on real GPUs, whose memory the address space does not bound, the test says
//! so and returns without using the buffer. On Mesa 22 it must see the refusal.

mod gpu_common;

use d2reg::gpu::{buffers, column_sums, GpuContext, GpuError};

/// The process's mapped address space in bytes (`VmSize`).
fn vm_size() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    let kb: u64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmSize:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmSize");
    kb * 1024
}

fn set_address_space_limit(bytes: libc::rlim_t) -> libc::rlimit {
    let mut old = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: plain system calls on valid pointers to rlimit structs.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_AS, &mut old), 0);
        let new = libc::rlimit {
            rlim_cur: bytes.min(old.rlim_max),
            rlim_max: old.rlim_max,
        };
        assert_eq!(libc::setrlimit(libc::RLIMIT_AS, &new), 0);
    }
    old
}

#[test]
#[cfg(target_os = "linux")]
fn an_allocation_the_driver_refuses_is_an_out_of_memory_error_naming_the_buffer() {
    if gpu_common::gpu("real_oom").is_none() {
        return;
    }
    // A private device: the shared one must not see this.
    let ctx = GpuContext::new_headless().expect("a headless context");
    let report = ctx.adapter_report();
    if report.device_type != "Cpu" {
        eprintln!(
            "===== SKIPPED real_oom: {} is not a CPU adapter; the address-space limit does not \
             bound its memory =====",
            report.name
        );
        return;
    }
    // Warm up: compile a pipeline and run it once, so the driver's own set-up is mapped before
    // the limit.
    let data = [1.0f32, 2.0, 3.0, 4.0];
    assert_eq!(column_sums(&ctx, &data, 2).unwrap(), vec![4.0, 6.0]);
    let bytes: u64 = (1u64 << 30).min(ctx.limits().max_buffer_size);
    let old = set_address_space_limit(vm_size() + (256 << 20));
    // Not STORAGE: only max_buffer_size applies, which 1 GiB is within, so the request reaches
    // the driver.
    let r = buffers::zeroed(
        &ctx,
        "refused test buffer",
        bytes,
        wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
    );
    // SAFETY: restoring the limits read above.
    unsafe {
        assert_eq!(libc::setrlimit(libc::RLIMIT_AS, &old), 0);
    }
    match r {
        Err(GpuError::OutOfMemory { ref what, bytes: b }) => {
            assert_eq!(what, "refused test buffer");
            assert_eq!(b, bytes);
        }
        Err(e) => panic!("expected OutOfMemory, got {e}"),
        Ok(_) if report.driver_info.starts_with("Mesa 22.") => {
            panic!("the driver accepted {bytes} bytes with 256 MiB of address space left")
        }
        Ok(_) => {
            eprintln!(
                "===== SKIPPED real_oom: {} ({}) accepted {bytes} bytes with 256 MiB of address \
                 space left (it maps device memory lazily); nothing refused =====",
                report.name, report.driver_info
            );
            return;
        }
    }
    assert!(d2reg::backend::recoverable_on_cpu(&d2reg::Error::Gpu(
        r.unwrap_err()
    )));
    // A refused allocation does not lose the device: the same context still computes.
    assert_eq!(column_sums(&ctx, &data, 2).unwrap(), vec![4.0, 6.0]);
    let small = buffers::zeroed(&ctx, "after", 1 << 20, wgpu::BufferUsages::COPY_DST);
    assert!(small.is_ok());
}
