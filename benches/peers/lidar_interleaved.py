#!/usr/bin/env python3
"""d2reg beside small_gicp GICP on the LiDAR pair at 0.10 m, run by run, for BENCHMARKS.md.

    cargo build --release --example peer_compare
    ~/peers/bin/python benches/peers/lidar_interleaved.py [--reps 5] [--threads 1 2] \
        [--d2reg target/release/examples/peer_compare] [--out interleaved.json] \
        [--sg-downsample-threads 1] [--metric plane|quadric|point]

Why this and not `peers.py` followed by `peer_compare`: this VM has slow spells that are not
other processes (the same binary's pass takes 1.5x longer for minutes at a time), so two
programs timed one after the other can meet different spells. Here each round times one full
small_gicp pipeline and one full d2reg pipeline on the same start, back to back, in alternating
order, and every ratio compares two runs a fraction of a second apart. Rounds follow each other
without a pause (see the comment in `worker`), after one warm-up round per start.

Pair, starts, success rule and small_gicp's settings are `../shared/bench/peers.py`'s (imported
from there): fast_gicp 251371071 -> 251370668, points with |p|^2 < 1e-3 dropped, its ten starts
(`make_perturbations(False)`), GICP with k = 20, max correspondence distance 1 m, 50 iterations,
num_threads = the thread count. Timed for small_gicp: voxel downsampling of both clouds (with
the thread count by default; peers.py uses one thread there, `--sg-downsample-threads 1`, so the
default is the kinder measure for small_gicp at 2 threads),
both k-d trees, normals and covariances of both clouds, and `align`. For d2reg,
`peer_compare --serve` times, in its own process, the same span of its pipeline (both clouds
downsampled, target normals, fields, registration; plane metric unless `--metric` says
otherwise); loading is outside both.

A round is redone (up to 6 times, after waiting for a quiet machine) when processes other than
the two sides took more than one tick or 5% of the capacity meanwhile, by peers.py's QuietGate
rule.
Each thread count runs in its own process with OMP_NUM_THREADS set, as in peers.py.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT.parent / "shared" / "bench"
sys.path.insert(0, str(BENCH))
import peers  # noqa: E402  (the peers' own settings and starts)

DATA = ROOT.parent / "shared" / "data"
VOXEL, MAX_CORR = 0.10, 1.0


def ticks(pids):
    """System-wide busy ticks and the ticks of the processes `pids` (this one and d2reg's)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:9]]
    busy = v[0] + v[1] + v[2] + v[5] + v[6] + v[7]
    own = 0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            p = f.read().rsplit(")", 1)[1].split()
        own += int(p[11]) + int(p[12])
    return busy, own


def foreign(a, b):
    return (b[0] - a[0]) - (b[1] - a[1])


def worker(args):
    import small_gicp

    nth = args.threads[0]
    drop = lambda x: x[np.einsum("ij,ij->i", x, x) >= 1e-3]  # noqa: E731 (as peers.py)
    import open3d as o3d

    src = drop(np.asarray(o3d.io.read_point_cloud(str(DATA / "fast_gicp" / "251371071.pcd")).points))
    tgt = drop(np.asarray(o3d.io.read_point_cloud(str(DATA / "fast_gicp" / "251370668.pcd")).points))
    src, tgt = np.ascontiguousarray(src, dtype=np.float64), np.ascontiguousarray(tgt, dtype=np.float64)
    ref = peers.orthonormalize(np.loadtxt(DATA / "fast_gicp" / "relative.txt"))
    starts = peers.make_perturbations(False)
    inits = tempfile.NamedTemporaryFile("w", suffix=".json", delete=False)
    json.dump([[label, None if d is None else d.tolist()] for label, d in starts], inits)
    inits.close()

    ds = args.sg_downsample_threads or nth

    def small_gicp_once(T0):
        s = small_gicp.voxelgrid_sampling(src, VOXEL, ds)
        t = small_gicp.voxelgrid_sampling(tgt, VOXEL, ds)
        st, tt = small_gicp.KdTree(s, nth), small_gicp.KdTree(t, nth)
        small_gicp.estimate_normals_covariances(s, st, peers.KNN, nth)
        small_gicp.estimate_normals_covariances(t, tt, peers.KNN, nth)
        return small_gicp.align(t, s, tt, T0, "GICP", MAX_CORR, nth, peers.MAX_ITER)

    d2 = subprocess.Popen([args.d2reg, "--serve", inits.name, str(nth), args.metric], stdin=subprocess.PIPE,
                          stdout=subprocess.PIPE, text=True)

    def d2reg_once(i):
        d2.stdin.write(f"{i}\n")
        d2.stdin.flush()
        line = d2.stdout.readline()
        if not line:
            raise RuntimeError("peer_compare --serve ended early")
        return json.loads(line)

    pids = [os.getpid(), d2.pid]
    hz, ncpu = os.sysconf("SC_CLK_TCK"), os.cpu_count() or 1
    rows = []
    retries = flagged = 0
    poses = [np.eye(4) if D is None else ref @ D for _, D in starts]
    acc = []
    # Warm-up of both sides, start by start; small_gicp's result gives its accuracy (it is
    # deterministic), d2reg's comes with every timed run.
    for i, T0 in enumerate(poses):
        res = small_gicp_once(T0)
        acc.append(peers.pose_error(ref, np.asarray(res.T_target_source)))
        d2reg_once(i)
    sg_ms = [[] for _ in starts]
    d2_ms = [[] for _ in starts]
    d2_last = [None for _ in starts]
    def settle():
        # After small_gicp returns, libgomp's worker keeps spinning for its next parallel
        # region (GOMP_SPINCOUNT, 300k pause instructions: about 10-15 ms here) and would take
        # a core from d2reg's two threads (measured: d2reg 25.5 ms at 2 threads with
        # OMP_WAIT_POLICY=passive, 28.3 ms without). So each side is followed by 20 ms of busy
        # waiting here, long enough for that spin to end, short of an idle pause (below).
        t_end = time.perf_counter() + 0.020
        while time.perf_counter() < t_end:
            pass

    # Rounds back to back, with no idle pause: this VM runs a program that starts after an idle
    # pause slower for its first tens of milliseconds (both sides: small_gicp 49 -> 56-60 ms,
    # d2reg 22 -> 29-36 ms at 2 threads after 0.15 s pauses), and neither side's steady speed
    # should be judged by that. Each start's pair alternates which side goes first.
    for r in range(args.reps):
        for i, T0 in enumerate(poses):
            for attempt in range(6):
                a = ticks(pids)
                t_round = time.perf_counter()
                pair = {}
                for side in (("sg", "d2") if (r + i) % 2 == 0 else ("d2", "sg")):
                    if side == "sg":
                        t0 = time.perf_counter()
                        small_gicp_once(T0)
                        pair["sg"] = 1e3 * (time.perf_counter() - t0)
                    else:
                        d2_last[i] = d2reg_once(i)
                        pair["d2"] = d2_last[i]["ms"]
                    settle()
                f = foreign(a, ticks(pids))
                if f <= max(1.0, 0.05 * (time.perf_counter() - t_round) * hz * ncpu):
                    break
                retries += 1
                if attempt == 5:
                    flagged += 1
                peers.QuietGate().wait_quiet()
            sg_ms[i].append(pair["sg"])
            d2_ms[i].append(pair["d2"])
    for i, (label, _) in enumerate(starts):
        ratios = [d / s for d, s in zip(d2_ms[i], sg_ms[i])]
        sg_rot, sg_trans = acc[i]
        last = d2_last[i]
        rows.append(dict(start=label, small_gicp_ms=sg_ms[i], d2reg_ms=d2_ms[i], ratios=ratios,
                         small_gicp_rot_deg=sg_rot, small_gicp_trans_m=sg_trans,
                         small_gicp_success=sg_rot < 2.5 and sg_trans < 0.2,
                         d2reg_rot_deg=last["rot_deg"], d2reg_trans_m=last["trans_m"],
                         d2reg_iterations=last["iterations"], d2reg_success=last["success"]))
        print(f"[{nth} thread(s)] {label:>16}: small_gicp {statistics.median(sg_ms[i]):6.1f} ms, "
              f"d2reg {statistics.median(d2_ms[i]):6.1f} ms, ratio {statistics.median(ratios):.3f} "
              f"(runs {min(ratios):.3f}-{max(ratios):.3f})", file=sys.stderr, flush=True)
    d2.stdin.close()
    d2.wait()
    os.unlink(inits.name)
    json.dump(dict(threads=nth, reps=args.reps, small_gicp_downsample_threads=ds, rows=rows,
                   gate_retries=retries, gate_flagged=flagged), sys.stdout)


def summary(res):
    med = statistics.median
    rows = res["rows"]
    all_r = [x for row in rows for x in row["ratios"]]
    per_start = [med(row["ratios"]) for row in rows]
    sg = med([med(row["small_gicp_ms"]) for row in rows])
    d2 = med([med(row["d2reg_ms"]) for row in rows])
    return dict(
        threads=res["threads"], small_gicp_ms_median_over_starts=sg, d2reg_ms_median_over_starts=d2,
        ratio_of_medians=d2 / sg, ratio_median_of_runs=med(all_r), ratio_per_start_max=max(per_start),
        ratio_runs_min=min(all_r), ratio_runs_max=max(all_r),
        runs_over_half=sum(r > 0.5 for r in all_r), runs=len(all_r),
        small_gicp_rot_deg_median=med([row["small_gicp_rot_deg"] for row in rows]),
        d2reg_rot_deg_median=med([row["d2reg_rot_deg"] for row in rows]),
        small_gicp_success=sum(row["small_gicp_success"] for row in rows),
        d2reg_success=sum(row["d2reg_success"] for row in rows), starts=len(rows),
        gate_retries=res["gate_retries"], gate_flagged=res["gate_flagged"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--d2reg", default=str(ROOT / "target" / "release" / "examples" / "peer_compare"))
    ap.add_argument("--out", default="interleaved.json")
    ap.add_argument("--metric", default="plane", choices=["point", "plane", "quadric"],
                    help="d2reg's metric (plane, as every earlier sitting; quadric is the CLI's default)")
    ap.add_argument("--sg-downsample-threads", type=int, default=0,
                    help="threads of small_gicp's voxel downsampling (default: the thread count; "
                         "1 is peers.py's recipe)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker(args)
    out = []
    for nth in args.threads:
        env = dict(os.environ, OMP_NUM_THREADS=str(nth))
        cmd = [sys.executable, __file__, "--worker", "--threads", str(nth), "--reps", str(args.reps),
               "--d2reg", args.d2reg, "--sg-downsample-threads", str(args.sg_downsample_threads),
               "--metric", args.metric]
        res = json.loads(subprocess.run(cmd, env=env, check=True, stdout=subprocess.PIPE, text=True).stdout)
        res["summary"] = summary(res)
        out.append(res)
        print(json.dumps(res["summary"], indent=1))
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
