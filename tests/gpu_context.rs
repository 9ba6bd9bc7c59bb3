//! GpuContext: adapter choice, errors as values, thread safety, and the reduce shader against
//! its CPU twin.

mod gpu_common;

use d2reg::gpu::{buffers, column_sums, reduce::column_sums_cpu, GpuContext, GpuError};
use rand::{Rng, SeedableRng};

// Static assertion: a context can be shared between threads.
const _: () = {
    const fn send_sync<T: Send + Sync>() {}
    send_sync::<GpuContext>();
};

fn random_matrix(rows: usize, width: usize, seed: u64) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..rows * width)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect()
}

fn assert_close(gpu: &[f64], cpu: &[f64], scale: f64) {
    assert_eq!(gpu.len(), cpu.len());
    for (i, (g, c)) in gpu.iter().zip(cpu).enumerate() {
        // f32 partial sums: error grows with the rows per block (2048) times f32 epsilon.
        assert!(
            (g - c).abs() <= 1e-5 * scale,
            "column {i}: gpu {g} cpu {c} (scale {scale})"
        );
    }
}

#[test]
fn adapter_report_names_the_adapter_and_is_serializable() {
    let Some(ctx) = gpu_common::gpu("adapter_report") else {
        return;
    };
    let report = ctx.adapter_report();
    assert!(!report.name.is_empty());
    assert_ne!(report.backend, "Gl", "the GL backend must never be chosen");
    assert!(!report.host_device);
    let json = serde_json::to_string(&report).expect("serializable");
    assert!(json.contains(&report.name.replace('"', "\\\"")));
    eprintln!("adapter: {json}");
}

#[test]
fn the_device_has_the_adapters_limits_not_wgpus_defaults() {
    let Some(ctx) = gpu_common::gpu("adapter_limits") else {
        return;
    };
    let info = ctx
        .adapter_info()
        .expect("a headless context knows its adapter")
        .clone();
    let backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    });
    let adapter = pollster::block_on(instance.enumerate_adapters(backends))
        .into_iter()
        .find(|a| a.get_info() == info)
        .expect("the context's adapter is enumerated again");
    assert_eq!(*ctx.limits(), adapter.limits());
    // Where they differ from wgpu's defaults (lavapipe: larger workgroup and buffer limits),
    // this test tells the two apart.
    let differs = adapter.limits() != wgpu::Limits::default();
    eprintln!("adapter limits differ from wgpu's defaults: {differs}");
    if d2reg::gpu::testing::gpu_required() {
        assert!(differs, "the required adapter has wgpu's default limits");
    }
}

#[test]
fn column_sums_match_the_cpu_twin() {
    let Some(ctx) = gpu_common::gpu("column_sums") else {
        return;
    };
    for (rows, width, seed) in [
        (1, 1, 1),
        (255, 3, 2),
        (4097, 27, 3),
        (300_000, 1, 4),
        (0, 5, 5),
    ] {
        let data = random_matrix(rows, width, seed);
        let gpu = column_sums(&ctx, &data, width).expect("gpu sums");
        let cpu = column_sums_cpu(&data, width).expect("cpu sums");
        assert_close(&gpu, &cpu, (rows as f64).sqrt().max(1.0));
    }
}

#[test]
fn column_sums_reject_ragged_input() {
    let Some(ctx) = gpu_common::gpu("column_sums_ragged") else {
        return;
    };
    let e = column_sums(&ctx, &[1.0, 2.0, 3.0], 2).unwrap_err();
    assert!(
        matches!(e, GpuError::InvalidInput(ref m) if m.contains("width 2")),
        "{e}"
    );
    let e = column_sums(&ctx, &[1.0], 0).unwrap_err();
    assert!(matches!(e, GpuError::InvalidInput(_)), "{e}");
}

#[test]
fn two_threads_on_one_context_both_get_correct_sums() {
    let Some(ctx) = gpu_common::gpu("two_threads") else {
        return;
    };
    let results: Vec<(Vec<f64>, Vec<f64>)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2u64)
            .map(|t| {
                let ctx = &ctx;
                s.spawn(move || {
                    let mut out = Vec::new();
                    for round in 0..5u64 {
                        let data = random_matrix(50_000 + 777 * t as usize, 6, 100 * t + round);
                        let gpu = column_sums(ctx, &data, 6).expect("gpu sums");
                        let cpu = column_sums_cpu(&data, 6).expect("cpu sums");
                        out.push((gpu, cpu));
                    }
                    out
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("thread finished"))
            .collect()
    });
    assert_eq!(results.len(), 10);
    for (gpu, cpu) in &results {
        assert_close(gpu, cpu, 250.0);
    }
}

#[test]
fn buffers_beyond_the_binding_limit_are_typed_errors() {
    let Some(ctx) = gpu_common::gpu("too_large") else {
        return;
    };
    let limit = ctx.limits().max_storage_buffer_binding_size;
    let e = buffers::zeroed(
        &ctx,
        "huge test buffer",
        limit + 4,
        wgpu::BufferUsages::STORAGE,
    )
    .unwrap_err();
    assert!(
        matches!(e, GpuError::TooLarge { ref what, bytes, .. } if what == "huge test buffer" && bytes == limit + 4),
        "{e}"
    );
}

#[test]
fn read_back_returns_what_was_uploaded() {
    let Some(ctx) = gpu_common::gpu("read_back") else {
        return;
    };
    let data: Vec<u32> = (0..1000u32)
        .map(|i| i.wrapping_mul(2_654_435_761))
        .collect();
    let buf = buffers::upload_storage(&ctx, "round trip", &data, wgpu::BufferUsages::empty())
        .expect("upload");
    let back: Vec<u32> = buffers::read_back(&ctx, &buf, 400, 10).expect("read back");
    assert_eq!(back, data[100..110]);
}

#[test]
fn from_device_uses_the_hosts_device() {
    // A host application's own device: d2reg must run on it without creating another.
    let Some(shared) = gpu_common::gpu("from_device") else {
        return;
    };
    let ctx = GpuContext::from_device(shared.device(), shared.queue(), None).expect("wrap");
    let report = ctx.adapter_report();
    assert!(report.host_device);
    let data = random_matrix(1000, 2, 9);
    let gpu = column_sums(&ctx, &data, 2).expect("sums on host device");
    assert_close(&gpu, &column_sums_cpu(&data, 2).unwrap(), 40.0);
}

#[test]
fn the_shared_context_is_one_device_for_the_whole_process() {
    // `register` under auto or gpu runs on `GpuContext::shared`: every call, from any thread,
    // must get the same device (and its compiled pipelines), not a new one.
    let Some(first) = gpu_common::gpu("shared_context") else {
        return;
    };
    let again = GpuContext::shared().expect("the shared context");
    assert!(again.same_context(&first));
    let other = std::thread::spawn(GpuContext::shared)
        .join()
        .expect("thread")
        .expect("the shared context on another thread");
    assert!(other.same_context(&first));
    // A private context is another one (so the comparison above can fail).
    let private = GpuContext::new_headless().expect("a private context");
    assert!(!private.same_context(&first));
}

#[test]
fn a_destroyed_device_gives_errors_not_panics() {
    // A private context (not the shared one), whose device is destroyed under it.
    if gpu_common::gpu("device_lost").is_none() {
        return;
    }
    let ctx = GpuContext::new_headless().expect("a second headless context");
    ctx.device().destroy();
    let e = column_sums(&ctx, &[1.0, 2.0, 3.0, 4.0], 2).unwrap_err();
    assert!(matches!(e, GpuError::DeviceLost(_)), "{e}");
    eprintln!("after destroy: {e}");
}

#[test]
fn a_host_device_lost_under_d2reg_is_reported_as_lost() {
    // A host application's device (wrapped with from_device, so d2reg has no device-lost
    // callback of its own on it) destroyed under d2reg: the error must still say the device
    // is lost, which is what lets `auto` rerun on the CPU.
    if gpu_common::gpu("host_device_lost").is_none() {
        return;
    }
    let own = GpuContext::new_headless().expect("a private headless context");
    let host = GpuContext::from_device(own.device(), own.queue(), None).expect("wrap");
    host.device().destroy();
    let e = column_sums(&host, &[1.0, 2.0, 3.0, 4.0], 2).unwrap_err();
    eprintln!("host device after destroy: {e}");
    assert!(matches!(e, GpuError::DeviceLost(_)), "{e}");
}
