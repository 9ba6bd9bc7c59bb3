//! Read throughput: a generated 1M-point binary PLY (x y z intensity, float) and real files
//! (a 70k-point LiDAR scan as PLY and PCD, an ASCII bunny scan).

use std::hint::black_box;
use std::io::Write;
use std::path::{Path, PathBuf};

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

/// Writes a 1M-point binary little-endian PLY once (deterministic values, no RNG needed).
fn make_ply(dir: &Path) -> PathBuf {
    let n = 1_000_000usize;
    let path = dir.join("bench_1m.ply");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    write!(
        f,
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n\
         property float y\nproperty float z\nproperty float intensity\nend_header\n"
    )
    .unwrap();
    for i in 0..n {
        let t = i as f32 * 1e-3;
        for v in [
            t.sin() * 20.0,
            t.cos() * 20.0,
            (i % 977) as f32 * 0.01,
            (i % 255) as f32,
        ] {
            f.write_all(&v.to_le_bytes()).unwrap();
        }
    }
    f.flush().unwrap();
    path
}

fn bench_read(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let big = make_ply(dir.path());
    let data = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"));
    let files = [
        ("ply_binary_1M_generated", big),
        ("ply_binary_70k_source", data.join("small_gicp/source.ply")),
        (
            "pcd_binary_70k_251371071",
            data.join("fast_gicp/251371071.pcd"),
        ),
        (
            "ply_ascii_40k_bun000",
            data.join("stanford_bunny/bun000.ply"),
        ),
    ];
    let mut g = c.benchmark_group("read");
    for (name, path) in &files {
        let bytes = std::fs::metadata(path).unwrap().len();
        g.throughput(Throughput::Bytes(bytes));
        g.bench_function(*name, |b| {
            b.iter(|| black_box(d2reg::io::read(black_box(path)).unwrap().cloud.len()))
        });
    }
    g.finish();
}

criterion_group!(benches, bench_read);
criterion_main!(benches);
