#!/usr/bin/env python3
"""The CLI with its defaults beside small_gicp's Python `align` on the LiDAR pair, round by
round (issue 21 item 3, "the CLI's own timings_ms in a loop"), for BENCHMARKS.md.

    cargo build --release --bin d2reg
    /work/venv-o3d/bin/python benches/peers/cli_loop.py [--reps 15] [--threads 2] \
        [--d2reg target/release/d2reg] [--voxel 0.1] [-- EXTRA D2REG ARGS]

Pair: `../shared/data/small_gicp` (source.ply to target.ply, `T_target_source.txt` the
reference). Each round runs, in alternating order:
- `d2reg register source.ply target.ply --voxel V --threads T --json -` with no other option
  (so quadric and `--backend auto`, what a user gets), timed by the command's own
  `timings_ms`: total minus load (everything but reading the two files), and by the wall time
  of the whole process (loading and start-up included) for reference;
- small_gicp's `align(target, source, registration_type="GICP", downsampling_resolution=V,
  max_correspondence_distance=1.0, num_threads=T)` on the same clouds, read once as float64
  arrays: its downsampling, k-d trees, covariances and GICP.
Printed: medians (d2reg's also split into its preprocess, field and register timings), the
median of the per-round ratios, and both rotation errors against the reference (degrees).
"""
import argparse
import json
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import small_gicp

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "small_gicp"


def rotation_error_deg(m, truth):
    d = np.linalg.inv(truth) @ m
    return float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--voxel", type=float, default=0.1)
    ap.add_argument("--d2reg", default="target/release/d2reg")
    ap.add_argument("extra", nargs="*")
    args = ap.parse_args()
    t = args.threads
    truth = np.loadtxt(DATA / "T_target_source.txt")
    src = np.asarray(o3d.io.read_point_cloud(str(DATA / "source.ply")).points, dtype=np.float64)
    tgt = np.asarray(o3d.io.read_point_cloud(str(DATA / "target.ply")).points, dtype=np.float64)
    cmd = [args.d2reg, "register", str(DATA / "source.ply"), str(DATA / "target.ply"),
           "--voxel", str(args.voxel), "--threads", str(t), "--json", "-", *args.extra]

    def run_d2reg():
        w = time.perf_counter()
        out = subprocess.run(cmd, check=True, capture_output=True).stdout
        wall = (time.perf_counter() - w) * 1e3
        r = json.loads(out)
        tm = r["timings_ms"]
        parts = (tm["preprocess"], tm["field"], tm["register"])
        return (tm["total"] - tm["load"], wall, np.array(r["transform"]), r["backend"]["kind"],
                parts)

    def run_sg():
        w = time.perf_counter()
        r = small_gicp.align(tgt, src, registration_type="GICP",
                             downsampling_resolution=args.voxel,
                             max_correspondence_distance=1.0, num_threads=t)
        return (time.perf_counter() - w) * 1e3, r.T_target_source

    run_d2reg(), run_sg()  # warm-up: page cache, the Python side's first call
    rows = []
    for i in range(args.reps):
        if i % 2 == 0:
            d, s = run_d2reg(), run_sg()
        else:
            s, d = run_sg(), run_d2reg()
        rows.append((d, s))
    med = lambda v: statistics.median(v)
    d_ms = [d[0] for d, _ in rows]
    d_wall = [d[1] for d, _ in rows]
    s_ms = [s[0] for _, s in rows]
    ratio = [d[0] / s[0] for d, s in rows]
    print(f"LiDAR pair, voxel {args.voxel}, {t} threads, {args.reps} rounds; d2reg backend "
          f"{rows[0][0][3]}, extra args {args.extra}")
    print(f"  d2reg total - load  {med(d_ms):7.1f} ms  (min {min(d_ms):.1f}, max {max(d_ms):.1f});"
          f" process wall {med(d_wall):.1f} ms")
    parts = [med([d[4][k] for d, _ in rows]) for k in range(3)]
    print(f"  of which (medians)   preprocess {parts[0]:.1f}, field {parts[1]:.1f}, "
          f"register {parts[2]:.1f} ms")
    print(f"  small_gicp align    {med(s_ms):7.1f} ms  (min {min(s_ms):.1f}, max {max(s_ms):.1f})")
    print(f"  ratio per round: median {med(ratio):.3f} (min {min(ratio):.3f}, max {max(ratio):.3f})")
    print(f"  rotation error: d2reg {rotation_error_deg(rows[-1][0][2], truth):.3f} deg, "
          f"small_gicp {rotation_error_deg(rows[-1][1][1], truth):.3f} deg")


if __name__ == "__main__":
    main()
