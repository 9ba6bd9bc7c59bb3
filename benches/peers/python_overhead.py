#!/usr/bin/env python3
"""What the Python call costs on the LiDAR pair: d2reg's Python call beside the Rust work it
wraps, and beside small_gicp's and Open3D's Python calls on the same arrays, for BENCHMARKS.md.

    pip wheel ./python -w /tmp/wheels && pip install /tmp/wheels/d2reg-*.whl   (release build)
    python benches/peers/python_overhead.py [--reps 15] [--threads 2]

Pair: fast_gicp 251371071 -> 251370668 (`../shared/data/fast_gicp`), read once as float64
arrays; every call starts from those arrays (the identity start), downsamples both clouds at
0.10 m and registers them, with `threads` threads.
- d2reg with its defaults: `d2reg.register(src, tgt, voxel=0.1, threads=t)` (quadric, `auto`),
  and the ratio of its wall time to small_gicp's in the same round (issue 21 item 3).
- d2reg: `d2reg.register(src, tgt, voxel=0.1, metric="plane", backend="cpu", threads=t)`. The
  overhead is the call's wall time minus the library's own `timings_ms["total"]` (the Rust
  pipeline: preparation and registration, timed inside the call): argument parsing, the arrays'
  conversion to clouds, releasing the GIL and building the result. Also from `PointCloud`s made
  once, which leaves out the conversion.
- small_gicp: `small_gicp.align(tgt, src, registration_type="GICP", downsampling_resolution=0.1,
  max_correspondence_distance=1.0, num_threads=t)`.
- Open3D: `voxel_down_sample(0.1)` of both, `estimate_normals` (hybrid radius 0.5 m, 20) of the
  target, `registration_icp` point-to-plane with a 1 m distance.
Calls are interleaved round by round; medians are printed, with the rotation errors against
the pair's `relative.txt`.
"""
import argparse
import statistics
import time
from pathlib import Path

import numpy as np

import d2reg

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "fast_gicp"


def rotation_error_deg(m, truth):
    d = np.linalg.inv(truth) @ m
    return float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    t = args.threads
    src = d2reg.read(DATA / "251371071.pcd").points
    tgt = d2reg.read(DATA / "251370668.pcd").points
    truth = np.loadtxt(DATA / "relative.txt")
    src_cloud, tgt_cloud = d2reg.PointCloud(src), d2reg.PointCloud(tgt)

    calls = {}

    def d2reg_arrays():
        r = d2reg.register(src, tgt, voxel=0.1, metric="plane", backend="cpu", threads=t)
        return r.transform, r.timings_ms["total"]

    def d2reg_clouds():
        r = d2reg.register(src_cloud, tgt_cloud, voxel=0.1, metric="plane", backend="cpu", threads=t)
        return r.transform, r.timings_ms["total"]

    def conversion():
        # What a Rust caller holding the same arrays pays too: PointCloud::from_world of both.
        d2reg.PointCloud(src)
        d2reg.PointCloud(tgt)
        return np.eye(4), None

    def d2reg_defaults():
        # What a user gets with no options but the voxel: the quadric metric, backend auto.
        r = d2reg.register(src, tgt, voxel=0.1, threads=t)
        return r.transform, r.timings_ms["total"]

    calls["d2reg defaults (quadric, auto)"] = d2reg_defaults
    calls["d2reg (arrays)"] = d2reg_arrays
    calls["d2reg (PointClouds)"] = d2reg_clouds
    try:
        import small_gicp

        def sg():
            r = small_gicp.align(
                tgt,
                src,
                registration_type="GICP",
                downsampling_resolution=0.1,
                max_correspondence_distance=1.0,
                num_threads=t,
            )
            return r.T_target_source, None

        calls["small_gicp align (GICP)"] = sg
    except ImportError:
        print("small_gicp not installed: its row is left out")
    try:
        import open3d as o3d

        def o3d_icp():
            s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)).voxel_down_sample(0.1)
            g = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt)).voxel_down_sample(0.1)
            g.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.5, max_nn=20))
            r = o3d.pipelines.registration.registration_icp(
                s, g, 1.0, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane()
            )
            return np.asarray(r.transformation), None

        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        calls["Open3D registration_icp (plane)"] = o3d_icp
    except ImportError:
        print("open3d not installed: its row is left out")

    calls["PointCloud(src), PointCloud(tgt) (the conversion alone)"] = conversion
    wall = {k: [] for k in calls}
    inner = {k: [] for k in calls}
    errs = {}
    for rep in range(args.reps + 1):
        order = list(calls) if rep % 2 == 0 else list(reversed(calls))
        for k in order:
            t0 = time.perf_counter()
            m, rust_ms = calls[k]()
            dt = (time.perf_counter() - t0) * 1e3
            if rep == 0:
                continue  # warm-up round
            wall[k].append(dt)
            if rust_ms is not None:
                inner[k].append(dt - rust_ms)
            errs[k] = None if calls[k] is conversion else rotation_error_deg(m, truth)
    print(f"LiDAR pair, {args.reps} interleaved rounds, {t} threads, medians")
    sg = wall.get("small_gicp align (GICP)")
    if sg:
        for k in ("d2reg defaults (quadric, auto)", "d2reg (arrays)"):
            ratios = [a / b for a, b in zip(wall[k], sg)]
            print(f"{k} / small_gicp, per round: median {statistics.median(ratios):.3f}")
    print("| call | wall ms | Python overhead ms (wall - Rust total) | rotation error deg |")
    print("|---|---|---|---|")
    for k in calls:
        over = f"{statistics.median(inner[k]):.3f}" if inner[k] else "-"
        err = "-" if errs[k] is None else f"{errs[k]:.3f}"
        print(f"| {k} | {statistics.median(wall[k]):.1f} | {over} | {err} |")


if __name__ == "__main__":
    main()
