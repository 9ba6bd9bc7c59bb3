//! `RegistrationOptions::threads` bounds all of a registration's parallel work: the target's
//! preparation (normals, curvatures, neighbour graph), the setup (the model's packing, the
//! spatial sort), the field builds and the iterations, and the global search's parts.
//!
//! How the threads are counted: the test makes rayon's global pool first, with more threads
//! than any call asks for and named `global-i`, then reads each thread's time on the CPU from
//! Linux's `/proc/self/task/<tid>/schedstat` before and after a call. A thread whose time grew
//! by more than a millisecond worked for the call. Only the pool of the asked size (threads
//! named `d2reg-N-i`) may have: work that escaped to the global pool shows up as time on the
//! `global-*` threads, and there are more of those than asked.
//!
//! One test function, so that no other test of this binary runs rayon work meanwhile.
#![cfg(target_os = "linux")]

use std::collections::HashMap;

use d2reg::cpu::CpuBackend;
use d2reg::global::{register_global, GlobalMethod, GlobalOptions};
use d2reg::registration::prepare_target_with;
use d2reg::{register, register_with, se3, BackendChoice, Metric, PointCloud, RegistrationOptions};

/// More than any call below asks for, so that escaped work spreads over more threads than asked.
const GLOBAL_THREADS: usize = 6;

/// CPU time that counts as work (nanoseconds): far above what a parked thread accrues (none),
/// far below what any of the calls below gives each thread it uses.
const WORKED_NS: u64 = 1_000_000;

/// Each thread of this process: its name and nanoseconds on the CPU so far.
fn cpu_times() -> HashMap<u32, (String, u64)> {
    let mut out = HashMap::new();
    for e in std::fs::read_dir("/proc/self/task").expect("/proc/self/task") {
        let e = e.unwrap();
        let dir = e.path();
        let tid: u32 = e.file_name().to_str().unwrap().parse().unwrap();
        // A thread that ended between the listing and the read is skipped.
        let (Ok(comm), Ok(stat)) = (
            std::fs::read_to_string(dir.join("comm")),
            std::fs::read_to_string(dir.join("schedstat")),
        ) else {
            continue;
        };
        let ns: u64 = stat.split_whitespace().next().unwrap().parse().unwrap();
        out.insert(tid, (comm.trim().to_string(), ns));
    }
    out
}

fn this_thread() -> u32 {
    let link = std::fs::read_link("/proc/thread-self").expect("/proc/thread-self");
    link.file_name().unwrap().to_str().unwrap().parse().unwrap()
}

/// Runs `f` and returns the names of the threads other than the caller that worked for it, and
/// the caller's own CPU time in it.
fn workers(f: impl FnOnce()) -> (Vec<String>, u64) {
    let me = this_thread();
    // A pool's workers spin for a while after their last job before they sleep (rayon's idle
    // rounds): let the previous check's pool settle first, or its spinning is counted as this
    // call's work (seen once in CI: `d2reg-1-0` busy during the 2-thread check).
    std::thread::sleep(std::time::Duration::from_millis(50));
    let before = cpu_times();
    f();
    let after = cpu_times();
    let mut names = Vec::new();
    let mut own = 0;
    for (tid, (name, ns)) in after {
        let grew = ns - before.get(&tid).map_or(0, |b| b.1);
        if tid == me {
            own = grew;
        } else if grew > WORKED_NS {
            names.push(name);
        }
    }
    names.sort();
    (names, own)
}

/// Checks that only threads of the `n`-thread pool worked in `f`, at most `n` of them, and at
/// least one (so that the count measures something); `what` names the call.
fn check(what: &str, n: usize, f: impl FnOnce()) {
    let (names, own) = workers(f);
    eprintln!(
        "{what}, threads {n}: {names:?}, calling thread {:.1} ms",
        own as f64 * 1e-6
    );
    let prefix = format!("d2reg-{n}-");
    let stray: Vec<&String> = names.iter().filter(|s| !s.starts_with(&prefix)).collect();
    assert!(
        stray.is_empty(),
        "{what} with threads = {n} worked on threads outside its pool: {stray:?} (all: {names:?})"
    );
    assert!(
        names.len() <= n,
        "{what} with threads = {n} worked on {} threads: {names:?}",
        names.len()
    );
    assert!(!names.is_empty(), "{what}: no pool thread worked");
}

/// A wavy surface of 22,500 points without normals or curvatures (so that preparing it
/// estimates them), and a scan of it moved a little.
fn pair() -> (PointCloud, PointCloud) {
    let mut target = d2reg::synthetic::model(150);
    target.set_normals(None).unwrap();
    target.set_curvatures(None).unwrap();
    let motion = se3::exp(&nalgebra::Vector6::new(0.05, 0.0, 0.02, 0.03, 0.0, 0.0));
    let source = d2reg::synthetic::scan(20_000, -0.6, 0.0, &motion, 3);
    (source, target)
}

#[test]
fn threads_bound_every_parallel_section_of_a_registration() {
    rayon::ThreadPoolBuilder::new()
        .num_threads(GLOBAL_THREADS)
        .thread_name(|i| format!("global-{i}"))
        .build_global()
        .expect("the global pool is made first, here");
    let (source, target) = pair();
    for n in [1, 2] {
        let opts = RegistrationOptions::default()
            .threads(n)
            .backend(BackendChoice::Cpu);
        check("register", n, || {
            let r = register(&source, &target, &opts).unwrap();
            assert!(r.converged, "{:?}", r.reason);
            assert_eq!(r.backend.threads, Some(n));
        });
        let mut prepared = target.clone();
        check("prepare_target_with", n, || {
            prepare_target_with(&mut prepared, &opts).unwrap();
        });
        check("register_with", n, || {
            let mut be = CpuBackend::new(Some(n)).unwrap();
            register_with(&mut be, &source, &prepared, &opts).unwrap();
        });
        check("register_icp", n, || {
            let point = opts.clone().metric(Metric::Point);
            d2reg::icp::register_icp(&source, &prepared, &point).unwrap();
        });
        check("register_global", n, || {
            let mut be = CpuBackend::new(Some(n)).unwrap();
            let g = GlobalOptions::default()
                .method(GlobalMethod::Multistart)
                .registration(opts.clone());
            register_global(&mut be, &source, &prepared, &g).unwrap();
        });
    }
}
