//! d2reg on the same pairs and starting poses as `../shared/bench/peers.py`, for side-by-side
//! numbers. The starts come from peers.py's own perturbation function:
//!
//!     ~/peers/bin/python -c "import sys, json; sys.path.insert(0, '../shared/bench'); import peers; \
//!         print(json.dumps([[l, None if d is None else d.tolist()] for l, d in peers.make_perturbations(False)]))" > /tmp/inits_lidar.json
//!     cargo run --release --example peer_compare -- /tmp/inits_lidar.json [threads] [reps] [stride]
//!
//! Pair: fast_gicp 251371071 → 251370668 at a 0.10 m voxel (points with |p|² < 1e-3 dropped,
//! as peers.py does), reference `fast_gicp/relative.txt`, start = T_ref · ΔT. Timed: everything
//! but loading (voxel downsampling of both clouds, target normals and curvatures, fields,
//! iterations), median of `reps` runs; success as in peers.py: within 2.5° and 0.2 m.
//! Each start's block of runs waits for a quiet machine and is redone if other processes ran
//! meanwhile, by peers.py's rule (its `QuietGate`), so both sides are timed alike.
//! `stride` sets `RegistrationOptions::coarse_stride` (default: automatic; 1 = every point in
//! every stage, as before the coarse subset).
//!
//! `peer_compare --serve INITS.json threads [metric]` runs one timed registration (plane metric
//! unless `metric` says `quadric` or `point`) per start index read from stdin and answers each with one JSON line (`ms`, `rot_deg`,
//! `trans_m`, `iterations`, `success`): the d2reg side of `benches/peers/lidar_interleaved.py`,
//! which alternates it run by run with small_gicp, so that both sides meet the same spells of
//! this machine.

use std::path::PathBuf;
use std::time::Instant;

use d2reg::preprocess::voxel_downsample;
use d2reg::registration::prepare_target;
use d2reg::{io, register_with, se3, Metric, PointCloud, RegistrationOptions};
use nalgebra::Isometry3;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data")).join(rel)
}

fn drop_near_origin(c: &PointCloud) -> PointCloud {
    let keep: Vec<usize> = (0..c.len())
        .filter(|&i| c.world(i).length_squared() >= 1e-3)
        .collect();
    c.select(&keep).expect("indices from 0..len")
}

/// CPU ticks busy on the whole machine (user, nice, system, irq, softirq, steal) and used by
/// this process (all threads), from `/proc` (zero where there is none: no gating then).
struct Ticks {
    busy: f64,
    own: f64,
}

impl Ticks {
    fn sample() -> Ticks {
        let read = |p: &str| std::fs::read_to_string(p).unwrap_or_default();
        let stat = read("/proc/stat");
        let v: Vec<f64> = stat
            .lines()
            .next()
            .unwrap_or("")
            .split_whitespace()
            .skip(1)
            .filter_map(|x| x.parse().ok())
            .collect();
        let busy = [0, 1, 2, 5, 6, 7].iter().filter_map(|&i| v.get(i)).sum();
        let own_stat = read("/proc/self/stat");
        // Every field kept in place (the first, the state, is a letter).
        let f: Vec<f64> = own_stat
            .rsplit_once(')')
            .map_or("", |x| x.1)
            .split_whitespace()
            .map(|x| x.parse().unwrap_or(0.0))
            .collect();
        // utime and stime: fields 14 and 15 of the line, 11 and 12 after the name.
        let own = f.get(11).copied().unwrap_or(0.0) + f.get(12).copied().unwrap_or(0.0);
        Ticks { busy, own }
    }

    /// Ticks other processes (and steal) took since `a`.
    fn foreign_since(&self, a: &Ticks) -> f64 {
        (self.busy - a.busy) - (self.own - a.own)
    }
}

/// peers.py's quiet gate, with its rules and constants.
struct Gate {
    hz: f64,
    ncpu: f64,
    waited_s: f64,
    retries: usize,
    flagged: usize,
}

impl Gate {
    /// Waits (at most 60 s) until other processes took at most one tick in 0.1 s.
    fn wait_quiet(&mut self) {
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < 60.0 {
            let a = Ticks::sample();
            std::thread::sleep(std::time::Duration::from_millis(100));
            if Ticks::sample().foreign_since(&a) <= 1.0 {
                break;
            }
        }
        self.waited_s += t0.elapsed().as_secs_f64();
    }
}

/// One registration as timed here: both clouds prepared side by side, as `d2reg register`
/// does, then the registration on the CPU backend.
fn run_once(
    src0: &PointCloud,
    tgt0: &PointCloud,
    metric: Metric,
    initial: Isometry3<f64>,
    coarse_stride: Option<usize>,
) -> Result<d2reg::Registration, d2reg::Error> {
    let (src, tgt) = rayon::join(
        || voxel_downsample(src0, 0.10),
        || -> Result<_, d2reg::Error> {
            let mut tgt = voxel_downsample(tgt0, 0.10)?;
            prepare_target(&mut tgt, metric)?;
            Ok(tgt)
        },
    );
    let (src, tgt) = (src?, tgt?);
    let mut be = d2reg::cpu::CpuBackend::new(None)?;
    let opts = RegistrationOptions::default()
        .metric(metric)
        .initial(initial)
        .coarse_stride(coarse_stride);
    register_with(&mut be, &src, &tgt, &opts)
}

/// The start `delta` (peers.py's perturbation, applied on the reference) as a pose.
fn start_pose(
    reference: &Isometry3<f64>,
    label: &str,
    delta: &Option<[[f64; 4]; 4]>,
) -> Result<Isometry3<f64>, String> {
    match delta {
        None => Ok(Isometry3::identity()),
        Some(d) => Ok(reference
            * se3::from_matrix(d, 1e-6).map_err(|e| format!("{label}: {}", e.message()))?),
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args: Vec<String> = std::env::args().collect();
    let serve = args.get(1).is_some_and(|a| a == "--serve");
    if serve {
        args.remove(1);
    }
    let inits: Vec<(String, Option<[[f64; 4]; 4]>)> =
        serde_json::from_str(&std::fs::read_to_string(args.get(1).ok_or(
            "usage: peer_compare INITS.json [threads] [reps] [stride], or \
             peer_compare --serve INITS.json [threads] [point|plane|quadric]",
        )?)?)?;
    let threads: usize = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(1);
    let reps: usize = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(5);
    let coarse_stride: Option<usize> = args.get(4).and_then(|v| v.parse().ok());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let src0 = drop_near_origin(&io::read(data("fast_gicp/251371071.pcd"))?.cloud);
    let tgt0 = drop_near_origin(&io::read(data("fast_gicp/251370668.pcd"))?.cloud);
    let m = io::read_matrix4(data("fast_gicp/relative.txt"))?;
    // The shipped matrix has about 6 significant digits: project onto SO(3) as peers.py does.
    let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
    let svd = r.svd(true, true);
    let mut rot = svd.u.unwrap() * svd.v_t.unwrap();
    if rot.determinant() < 0.0 {
        rot = -rot;
    }
    let reference = Isometry3::from_parts(
        nalgebra::Translation3::new(m[0][3], m[1][3], m[2][3]),
        nalgebra::UnitQuaternion::from_matrix(&rot),
    );
    if serve {
        let metric: Metric = match args.get(3) {
            Some(m) => m.parse().map_err(|e| format!("metric {m:?}: {e}"))?,
            None => Metric::Plane,
        };
        return serve_starts(&pool, &src0, &tgt0, &reference, &inits, metric);
    }
    let mut gate = Gate {
        // USER_HZ, 100 on Linux.
        hz: 100.0,
        ncpu: std::thread::available_parallelism().map_or(1, |n| n.get()) as f64,
        waited_s: 0.0,
        retries: 0,
        flagged: 0,
    };
    println!("threads {threads}, reps {reps}; pair fast_gicp 251371071 -> 251370668 @0.10 m");
    println!("| metric | start | ms (median) | iterations | rot err ° | trans err m | success |");
    println!("|---|---|---|---|---|---|---|");
    for metric in [Metric::Plane, Metric::Quadric] {
        let mut times_all = Vec::new();
        let mut ok = 0;
        for (label, delta) in &inits {
            let init = start_pose(&reference, label, delta)?;
            let mut times = Vec::new();
            let mut last = None;
            // The block of `reps` runs is gated as peers.py gates its blocks: wait for a quiet
            // machine, and redo the block (up to 6 tries) if other processes took more than one
            // tick or 5% of the capacity meanwhile.
            for attempt in 0..6 {
                gate.wait_quiet();
                let a = Ticks::sample();
                let t_block = Instant::now();
                times.clear();
                for _ in 0..reps {
                    let t = Instant::now();
                    let r = pool.install(|| run_once(&src0, &tgt0, metric, init, coarse_stride))?;
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                    last = Some(r);
                }
                let foreign = Ticks::sample().foreign_since(&a);
                let capacity = t_block.elapsed().as_secs_f64() * gate.hz * gate.ncpu;
                if foreign <= (0.05 * capacity).max(1.0) {
                    break;
                }
                gate.retries += 1;
                if attempt == 5 {
                    gate.flagged += 1;
                }
            }
            times.sort_by(f64::total_cmp);
            let med = times[times.len() / 2];
            times_all.push(med);
            let r = last.ok_or("no run")?;
            let (dr, dt) = se3::distance(&r.transform, &reference);
            let success = dr.to_degrees() < 2.5 && dt < 0.2;
            ok += success as usize;
            println!(
                "| {metric} | {label} | {med:.1} | {} | {:.3} | {:.4} | {} |",
                r.iterations,
                dr.to_degrees(),
                dt,
                if success { "Y" } else { "." }
            );
        }
        times_all.sort_by(f64::total_cmp);
        println!(
            "| {metric} | **median over starts** | **{:.1}** | | | | {ok}/{} |",
            times_all[times_all.len() / 2],
            inits.len()
        );
    }
    println!(
        "quiet gate (as peers.py): waited {:.1} s, {} blocks retried, {} still disturbed",
        gate.waited_s, gate.retries, gate.flagged
    );
    Ok(())
}

/// The `--serve` loop: one registration under `metric` per start index on stdin, one JSON line
/// each on stdout (flushed, so that the driver can time the other side next).
fn serve_starts(
    pool: &rayon::ThreadPool,
    src0: &PointCloud,
    tgt0: &PointCloud,
    reference: &Isometry3<f64>,
    inits: &[(String, Option<[[f64; 4]; 4]>)],
    metric: Metric,
) -> Result<(), Box<dyn std::error::Error>> {
    use std::io::{BufRead, Write};
    let mut out = std::io::stdout().lock();
    for line in std::io::stdin().lock().lines() {
        let line = line?;
        let i: usize = line
            .trim()
            .parse()
            .map_err(|e| format!("start index {line:?}: {e}"))?;
        let (label, delta) = inits.get(i).ok_or(format!("no start {i}"))?;
        let init = start_pose(reference, label, delta)?;
        let t = Instant::now();
        let r = pool.install(|| run_once(src0, tgt0, metric, init, None))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let (dr, dt) = se3::distance(&r.transform, reference);
        let v = serde_json::json!({
            "ms": ms,
            "rot_deg": dr.to_degrees(),
            "trans_m": dt,
            "iterations": r.iterations,
            "success": dr.to_degrees() < 2.5 && dt < 0.2,
        });
        writeln!(out, "{v}")?;
        out.flush()?;
    }
    Ok(())
}
