#!/usr/bin/env python3
"""small_gicp's cost per point per iteration on the three workloads of
`examples/kernel_workloads.rs` (issue 21, item 4: the LiDAR pair at full resolution, a 3DMatch
pair and bun045 onto bun000, each at its reference pose), for BENCHMARKS.md beside d2reg's linearize stage.

    python benches/peers/kernel_small_gicp.py [THREADS]     # python: a venv with small_gicp, numpy

Each workload: the source at its reference pose against the full-resolution target, small_gicp's
normals and covariances from 20 neighbours (not timed), then `align` with a maximum
correspondence distance of 3 target spacings (d2reg's finest stage) for 1 and for 11
iterations (convergence criteria off); the cost of one iteration is the difference / 10, per
source point. Medians of 7 runs. This is what small_gicp spends per point per iteration
(correspondence search by k-d tree, the factor, the reduction), the counterpart of one
d2reg linearize call.
"""
import sys
import time
from pathlib import Path

import numpy as np
import small_gicp

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def ply_xyz(path):
    """x, y, z of a binary little-endian or ascii PLY of floats (the files used here)."""
    raw = path.read_bytes()
    end = raw.index(b"end_header") + len(b"end_header")
    end += 2 if raw[end:end + 2] == b"\r\n" else 1
    header = raw[:end].decode("ascii").splitlines()
    n = next(int(l.split()[2]) for l in header if l.startswith("element vertex"))
    props = [l.split() for l in header if l.startswith("property")]
    if any("ascii" in l for l in header if l.startswith("format")):
        rows = raw[end:].decode("ascii").split("\n")[:n]
        return np.array([[float(v) for v in r.split()[:3]] for r in rows], dtype=np.float64)
    sizes = {"float": 4, "float32": 4, "double": 8, "float64": 8, "uchar": 1, "uint8": 1,
             "int": 4, "int32": 4, "uint": 4, "uint32": 4, "short": 2, "ushort": 2}
    kinds = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1",
             "uint8": "u1", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "short": "i2", "ushort": "u2"}
    dt = np.dtype([(p[2], "<" + kinds[p[1]]) for p in props])
    assert dt.itemsize == sum(sizes[p[1]] for p in props)
    a = np.frombuffer(raw[end:end + n * dt.itemsize], dtype=dt)
    return np.stack([a["x"], a["y"], a["z"]], axis=1).astype(np.float64)


def gt_log(path, i, j):
    lines = [l for l in path.read_text().splitlines() if l.strip()]
    for k in range(0, len(lines), 5):
        a, b = map(int, lines[k].split()[:2])
        if (a, b) == (i, j):
            return np.array([[float(v) for v in lines[k + r].split()] for r in range(1, 5)])
    raise KeyError((i, j))


def bunny_conf(path, name):
    """World-from-scan pose of `name` in a `bun.conf` (tx ty tz qx qy qz qw; the rotation is
    the conjugate quaternion's, as `d2reg::funnel::bunny_conf_pose` reads it)."""
    for line in path.read_text().splitlines():
        f = line.split()
        if len(f) == 9 and f[0] == "bmesh" and f[1] == name:
            tx, ty, tz, qx, qy, qz, qw = map(float, f[2:])
            w, x, y, z = qw, -qx, -qy, -qz
            n = (w * w + x * x + y * y + z * z) ** 0.5
            w, x, y, z = w / n, x / n, y / n, z / n
            M = np.eye(4)
            M[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
            M[:3, 3] = [tx, ty, tz]
            return M
    raise KeyError(name)


def spacing(points, nth):
    """Median nearest-neighbour distance (d2reg's point spacing)."""
    c = small_gicp.PointCloud(points)
    tree = small_gicp.KdTree(c, nth)
    _, d2 = tree.batch_knn_search(points, 2, nth)
    return float(np.median(np.sqrt(np.asarray(d2)[:, 1])))


def main():
    nth = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    workloads = [
        ("lidar", DATA / "small_gicp/source.ply", DATA / "small_gicp/target.ply",
         np.loadtxt(DATA / "small_gicp/T_target_source.txt")),
        ("3dmatch", DATA / "3dmatch/fragments/7-scenes-redkitchen/cloud_bin_1.ply",
         DATA / "3dmatch/fragments/7-scenes-redkitchen/cloud_bin_0.ply",
         gt_log(DATA / "3dmatch/benchmarks/3DMatch/7-scenes-redkitchen/gt.log", 0, 1)),
        ("bunny", DATA / "stanford_bunny/bun045.ply", DATA / "stanford_bunny/bun000.ply",
         np.linalg.inv(bunny_conf(DATA / "stanford_bunny/bun.conf", "bun000.ply"))
         @ bunny_conf(DATA / "stanford_bunny/bun.conf", "bun045.ply")),
    ]
    for name, sp, tp, T in workloads:
        S, Tg = ply_xyz(sp), ply_xyz(tp)
        s, t = small_gicp.PointCloud(S), small_gicp.PointCloud(Tg)
        st, tt = small_gicp.KdTree(s, nth), small_gicp.KdTree(t, nth)
        small_gicp.estimate_normals_covariances(s, st, 20, nth)
        small_gicp.estimate_normals_covariances(t, tt, 20, nth)
        mc = 3.0 * spacing(Tg, nth)
        for kind in ["ICP", "PLANE_ICP", "GICP"]:
            def run(iters):
                t0 = time.perf_counter()
                small_gicp.align(t, s, tt, T, kind, mc, nth, iters, 0.0, 0.0)
                return time.perf_counter() - t0
            one = np.median([run(1) for _ in range(7)])
            eleven = np.median([run(11) for _ in range(7)])
            per = (eleven - one) / 10
            print(f"{name:8} {kind:9} {len(S):>7} points, max distance {mc:.3f}: "
                  f"{per * 1e3:.2f} ms per iteration, {per * 1e9 / len(S):.1f} ns/point ({nth} threads)")


if __name__ == "__main__":
    main()
