#!/usr/bin/env python3
"""Open3D's global pipeline (FPFH + RANSAC on features, then point-to-plane ICP) on the same
random starts as d2reg's `--global` acceptance test, for BENCHMARKS.md.

    cargo run --release --example global_starts -- 50 > /tmp/global_starts.json
    ~/peers/bin/python benches/peers/open3d_global.py /tmp/global_starts.json

Settings follow Open3D's own global-registration tutorial at d2reg's voxel (target bounding-box
diagonal / 50): normals radius 2 voxels, FPFH radius 5 voxels, mutual filter, RANSAC distance
1.5 voxels with edge-length (0.9) and distance checkers, 100k iterations / 0.999 confidence;
then point-to-plane ICP on the full clouds (normals from 20 neighbours) with a coarse-to-fine
max distance 3 voxels → 1 voxel → 2 mm. Success as for d2reg: within 0.5° and 1 mm. Single
thread (Open3D capped with set_max_threads when available).
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "stanford_bunny"


def load(name):
    return o3d.io.read_point_cloud(str(DATA / name))


def errors(T_est, T_ref):
    E = np.linalg.inv(T_ref) @ T_est
    c = np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(c))), float(np.linalg.norm(E[:3, 3]))


def main():
    starts = json.load(open(sys.argv[1]))
    if hasattr(o3d.utility, "set_max_threads"):
        o3d.utility.set_max_threads(1)
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    target = load("bun000.ply")
    diag = np.linalg.norm(target.get_max_bound() - target.get_min_bound())
    v = diag / 50.0
    sources = {}
    rows = []
    for s in starts:
        if s["pair"] not in sources:
            sources[s["pair"]] = load(s["pair"])
        src = o3d.geometry.PointCloud(sources[s["pair"]])
        src.transform(np.array(s["motion"]))
        t0 = time.perf_counter()
        tgt = o3d.geometry.PointCloud(target)
        clouds = []
        for c in (src, tgt):
            d = c.voxel_down_sample(v)
            d.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
            f = o3d.pipelines.registration.compute_fpfh_feature(d, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
            clouds.append((d, f))
        (sd, sf), (td, tf) = clouds
        ransac = o3d.pipelines.registration.registration_ransac_based_on_feature_matching(
            sd, td, sf, tf, True, 1.5 * v,
            o3d.pipelines.registration.TransformationEstimationPointToPoint(False), 3,
            [o3d.pipelines.registration.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             o3d.pipelines.registration.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
            o3d.pipelines.registration.RANSACConvergenceCriteria(100000, 0.999))
        for c in (src, tgt):
            c.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
        T = ransac.transformation
        for dist in (3 * v, v, 0.002):
            T = o3d.pipelines.registration.registration_icp(
                src, tgt, dist, T, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50)).transformation
        ms = (time.perf_counter() - t0) * 1e3
        dr, dt = errors(T, np.array(s["truth"]))
        rows.append((s["pair"], s["k"], ms, dr, dt, dr < 0.5 and dt < 1e-3))
        print(f"{s['pair']} start {s['k']}: {dr:.3f} deg {dt * 1e3:.3f} mm {ms:.0f} ms {'ok' if rows[-1][5] else 'FAIL'}", flush=True)
    for pair in sorted({r[0] for r in rows}):
        rs = [r for r in rows if r[0] == pair]
        ok = sum(r[5] for r in rs)
        print(f"{pair}: {ok}/{len(rs)} within 0.5 deg / 1 mm, median {np.median([r[2] for r in rs]):.0f} ms per start")


if __name__ == "__main__":
    main()
