#!/usr/bin/env python3
"""The bunny workload of issue 21 (item 3): the CLI with its defaults beside small_gicp's VGICP
on the Stanford bunny scans at a 1 mm voxel, over 72 starts, for BENCHMARKS.md.

    cargo build --release --bin d2reg
    /work/venv-o3d/bin/python benches/peers/bunny_vgicp.py [--threads 2] [--voxel 0.001] \
        [--vgicp-resolution 0.01] [--d2reg target/release/d2reg] [-- EXTRA D2REG ARGS]

Pairs: the four 45-degree neighbours of `../shared/data/stanford_bunny` (bun045 -> bun000,
bun315 -> bun000, bun090 -> bun045, bun270 -> bun315), truth from `bun.conf` (T_target_source
= T_world_target^-1 T_world_source). Starts: 18 per pair, the truth turned by 5, 10 or 15
degrees about six random axes (seeded) and moved by 5 mm in a random direction: 72 in all.
Each start runs, in alternating order:
- `d2reg register SRC TGT --init T0 --voxel V --threads T --json -` with no other option
  (quadric, `--backend auto`), timed by its own `timings_ms`: total minus load;
- small_gicp's `align(target, source, init_T_target_source=T0, registration_type="VGICP",
  downsampling_resolution=V, voxel_resolution=R, max_correspondence_distance=R, num_threads=T)`
  on the same clouds, read once as float64 arrays: its downsampling, covariances, voxel map
  and VGICP.
Success: within 1 degree and 2 mm of the truth (bun.conf is good to about 0.09 degrees).
Printed: medians of both times, the median per-start ratio, successes and median errors.
"""
import argparse
import json
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import small_gicp

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "stanford_bunny"
PAIRS = [("bun045", "bun000"), ("bun315", "bun000"), ("bun090", "bun045"), ("bun270", "bun315")]


def conf_poses():
    poses = {}
    for line in (DATA / "bun.conf").read_text().splitlines():
        w = line.split()
        if len(w) == 9 and w[0] == "bmesh":
            t = np.array([float(x) for x in w[2:5]])
            qx, qy, qz, qw = (float(x) for x in w[5:9])
            # bun.conf stores the inverse rotation's quaternion (x, y, z, w): conjugate it.
            r = o3d.geometry.get_rotation_matrix_from_quaternion([qw, -qx, -qy, -qz])
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = r, t
            poses[w[1].removesuffix(".ply")] = m
    return poses


def errors(m, truth):
    d = np.linalg.inv(truth) @ m
    rot = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
    return rot, float(np.linalg.norm(d[:3, 3]))


def starts(truth, rng):
    out = []
    for deg in (5.0, 10.0, 15.0):
        for _ in range(6):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            shift = rng.normal(size=3)
            shift *= 0.005 / np.linalg.norm(shift)
            p = np.eye(4)
            p[:3, :3] = o3d.geometry.get_rotation_matrix_from_axis_angle(axis * np.radians(deg))
            p[:3, 3] = shift
            out.append(p @ truth)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--voxel", type=float, default=0.001)
    ap.add_argument("--vgicp-resolution", type=float, default=0.01)
    ap.add_argument("--d2reg", default="target/release/d2reg")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("extra", nargs="*")
    args = ap.parse_args()
    t, v, res = args.threads, args.voxel, args.vgicp_resolution
    poses = conf_poses()
    rng = np.random.default_rng(args.seed)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        init = Path(tmp) / "init.txt"
        for src_name, tgt_name in PAIRS:
            src_path, tgt_path = DATA / f"{src_name}.ply", DATA / f"{tgt_name}.ply"
            src = np.asarray(o3d.io.read_point_cloud(str(src_path)).points, dtype=np.float64)
            tgt = np.asarray(o3d.io.read_point_cloud(str(tgt_path)).points, dtype=np.float64)
            truth = np.linalg.inv(poses[tgt_name]) @ poses[src_name]

            def run_d2reg(t0):
                np.savetxt(init, t0)
                cmd = [args.d2reg, "register", str(src_path), str(tgt_path), "--init", str(init),
                       "--voxel", str(v), "--threads", str(t), "--json", "-", *args.extra]
                r = json.loads(subprocess.run(cmd, check=True, capture_output=True).stdout)
                tm = r["timings_ms"]
                return tm["total"] - tm["load"], np.array(r["transform"]), r["backend"]["kind"]

            def run_sg(t0):
                w = time.perf_counter()
                r = small_gicp.align(tgt, src, init_T_target_source=t0,
                                     registration_type="VGICP", downsampling_resolution=v,
                                     voxel_resolution=res, max_correspondence_distance=res,
                                     num_threads=t)
                return (time.perf_counter() - w) * 1e3, r.T_target_source

            run_d2reg(truth), run_sg(truth)  # warm-up: page cache, first calls
            for i, t0 in enumerate(starts(truth, rng)):
                if i % 2 == 0:
                    d, s = run_d2reg(t0), run_sg(t0)
                else:
                    s, d = run_sg(t0), run_d2reg(t0)
                rows.append((src_name, d, s, errors(d[1], truth), errors(s[1], truth)))
    med = statistics.median
    ok = lambda e: e[0] <= 1.0 and e[1] <= 0.002
    d_ms = [r[1][0] for r in rows]
    s_ms = [r[2][0] for r in rows]
    ratio = [r[1][0] / r[2][0] for r in rows]
    print(f"bunny, {len(rows)} starts, voxel {v}, {t} threads, VGICP resolution {res}; d2reg "
          f"backend {rows[0][1][2]}, extra args {args.extra}")
    print(f"  d2reg total - load  {med(d_ms):7.1f} ms  (min {min(d_ms):.1f}, max {max(d_ms):.1f})")
    print(f"  small_gicp VGICP    {med(s_ms):7.1f} ms  (min {min(s_ms):.1f}, max {max(s_ms):.1f})")
    print(f"  ratio per start: median {med(ratio):.3f} (min {min(ratio):.3f}, max {max(ratio):.3f})")
    for name, col in (("d2reg", 3), ("small_gicp VGICP", 4)):
        good = [r[col] for r in rows if ok(r[col])]
        print(f"  {name}: {len(good)}/{len(rows)} within 1 deg / 2 mm; median of those "
              f"{med([e[0] for e in good]) if good else float('nan'):.3f} deg, "
              f"{1e3 * med([e[1] for e in good]) if good else float('nan'):.2f} mm")


if __name__ == "__main__":
    main()
