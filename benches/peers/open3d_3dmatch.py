#!/usr/bin/env python3
"""Open3D's global pipeline (FPFH + RANSAC + point-to-plane ICP) on the 3DMatch / 3DLoMatch
pairs that `d2reg eval 3dmatch DIR --limit N` picks, as a peer for BENCHMARKS.md.

    python benches/peers/open3d_3dmatch.py ../shared/data/3dmatch \\
        --limit 10 --threads 2 --json /tmp/o3d.json

(python: a virtual environment with `pip install open3d numpy`; Open3D 0.20.0 was measured.)

DIR has fragments/<scene>/cloud_bin_<k>.ply and benchmarks/<3DMatch|3DLoMatch>/<scene>/gt.log,
whose entries (`i j n` then a 4x4 matrix) map fragment j into fragment i's frame: the pair
registers SOURCE = cloud_bin_j onto TARGET = cloud_bin_i and the matrix is T_target_source.
Pair selection as d2reg's: lists in order 3DMatch, 3DLoMatch; scenes sorted; with --limit N
below a scene's count, pairs[k * len // N] for k in 0..N-1, else all of them.

Settings are those of Open3D's global-registration tutorial: 5 cm voxel downsampling, normals
from a hybrid search (0.10 m, 30 neighbours), FPFH (0.25 m, 100 neighbours), RANSAC on mutual
feature matches (distance 1.5 voxels, point-to-point without scale, 3 points, edge-length 0.9
and distance checkers, 100 000 iterations / 0.999 confidence), then point-to-plane ICP on the
fragments as read (normals 0.10 m / 30) at 0.4 voxels from the RANSAC result.

Measures, per pair: success (rotation error <= 15 deg and translation error <= 0.30 m, as
d2reg's eval), the errors, and the time of everything but reading the two files (downsampling,
normals, features, RANSAC, ICP). Per-pair lines go to stderr as they come; the table (per list
and scene, and "all" per list: pairs, recall, median RE / TE of successes, median time) to
stdout. Threads: `o3d.utility.set_max_threads` (Open3D 0.20 runs on oneTBB and ignores
OMP_NUM_THREADS, which is set as well for builds without it). RANSAC seeded with
`o3d.utility.random.seed(0)`; with several threads its result can still vary from run to run.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

LISTS = {"3dmatch": "3DMatch", "3dlomatch": "3DLoMatch"}
VOXEL = 0.05
RE_MAX_DEG, TE_MAX_M = 15.0, 0.30


def read_gt_log(path):
    """[(i, j, T)] in file order."""
    rows = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    out = []
    for k in range(0, len(rows), 5):
        i, j = int(rows[k][0]), int(rows[k][1])
        T = np.array([[float(x) for x in r] for r in rows[k + 1:k + 5]])
        out.append((i, j, T))
    return out


def select_pairs(root, benchmarks, limit):
    """[(list, scene, i, j, T)] in d2reg's order."""
    out = []
    for name in benchmarks:
        bdir = root / "benchmarks" / name
        if not bdir.is_dir():
            continue
        for scene in sorted(p.name for p in bdir.iterdir() if p.is_dir()):
            pairs = read_gt_log(bdir / scene / "gt.log")
            if limit is not None and limit < len(pairs):
                pairs = [pairs[k * len(pairs) // limit] for k in range(limit)]
            out += [(name, scene, i, j, T) for i, j, T in pairs]
    return out


def preprocess(pcd):
    down = pcd.voxel_down_sample(VOXEL)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * VOXEL, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL, max_nn=100))
    return down, fpfh


def register(source, target):
    """T_target_source from Open3D's tutorial pipeline (clouds as read, left unchanged)."""
    reg = o3d.pipelines.registration
    src_down, src_fpfh = preprocess(source)
    tgt_down, tgt_fpfh = preprocess(target)
    dist = 1.5 * VOXEL
    ransac = reg.registration_ransac_based_on_feature_matching(
        src_down, tgt_down, src_fpfh, tgt_fpfh, True, dist,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    normals = o3d.geometry.KDTreeSearchParamHybrid(radius=2 * VOXEL, max_nn=30)
    source.estimate_normals(normals)
    target.estimate_normals(normals)
    icp = reg.registration_icp(source, target, 0.4 * VOXEL, ransac.transformation,
                               reg.TransformationEstimationPointToPlane())
    return np.asarray(icp.transformation)


def errors(T, T_gt):
    c = (np.trace(T_gt[:3, :3].T @ T[:3, :3]) - 1.0) / 2.0
    re = float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    te = float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))
    return re, te


def summarise(rows):
    ok = [r for r in rows if r["success"]]
    med = lambda xs: float(np.median(xs)) if xs else None
    return {"pairs": len(rows), "recall_pct": 100.0 * len(ok) / len(rows),
            "median_re_deg": med([r["re_deg"] for r in ok]),
            "median_te_cm": med([100.0 * r["te_m"] for r in ok]),
            "median_ms": med([r["ms"] for r in rows])}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=Path, help="3DMatch folder (fragments/, benchmarks/)")
    ap.add_argument("--benchmark", choices=["3dmatch", "3dlomatch", "both"], default="both")
    ap.add_argument("--limit", type=int, help="pairs per scene and list, spread evenly")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, help="write per-pair results and summaries here")
    args = ap.parse_args()

    os.environ["OMP_NUM_THREADS"] = str(args.threads)  # before the import; 0.20 ignores it
    global o3d
    import open3d as o3d
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    has_set_threads = hasattr(o3d.utility, "set_max_threads")
    if has_set_threads:
        o3d.utility.set_max_threads(args.threads)
    o3d.utility.random.seed(0)

    benchmarks = list(LISTS.values()) if args.benchmark == "both" else [LISTS[args.benchmark]]
    pairs = select_pairs(args.dir, benchmarks, args.limit)
    if not pairs:
        sys.exit(f"no pairs under {args.dir}/benchmarks")
    print(f"open3d {o3d.__version__}, {len(pairs)} pairs, threads {args.threads} "
          f"(set_max_threads {'used' if has_set_threads else 'absent: OMP_NUM_THREADS'})",
          file=sys.stderr)

    rows = []
    for name, scene, i, j, T_gt in pairs:
        frag = lambda k: str(args.dir / "fragments" / scene / f"cloud_bin_{k}.ply")
        source, target = o3d.io.read_point_cloud(frag(j)), o3d.io.read_point_cloud(frag(i))
        t0 = time.perf_counter()
        T = register(source, target)
        ms = 1e3 * (time.perf_counter() - t0)
        re, te = errors(T, T_gt)
        ok = re <= RE_MAX_DEG and te <= TE_MAX_M
        rows.append({"benchmark": name, "scene": scene, "i": i, "j": j, "success": ok,
                     "re_deg": re, "te_m": te, "ms": ms, "transform": T.tolist()})
        print(f"{name:9} {scene} {i:>3} {j:>3} {'ok  ' if ok else 'FAIL'} "
              f"RE {re:7.2f} deg  TE {te:6.3f} m  {ms:8.1f} ms", file=sys.stderr)

    summaries = []
    for name in benchmarks:
        in_list = [r for r in rows if r["benchmark"] == name]
        scenes = sorted({r["scene"] for r in in_list})
        for scene in scenes + ["all"] if in_list else []:
            sel = in_list if scene == "all" else [r for r in in_list if r["scene"] == scene]
            summaries.append({"benchmark": name, "scene": scene, **summarise(sel)})

    fmt = lambda x, p: "-" if x is None else f"{x:.{p}f}"
    print(f"{'list':10} {'scene':40} {'pairs':>5} {'recall%':>8} {'RE deg':>7} "
          f"{'TE cm':>6} {'ms':>8}")
    for s in summaries:
        print(f"{s['benchmark']:10} {s['scene']:40} {s['pairs']:5d} {s['recall_pct']:8.1f} "
              f"{fmt(s['median_re_deg'], 2):>7} {fmt(s['median_te_cm'], 1):>6} "
              f"{fmt(s['median_ms'], 1):>8}")

    if args.json:
        meta = {"open3d": o3d.__version__, "threads": args.threads,
                "set_max_threads": has_set_threads, "voxel_m": VOXEL, "limit": args.limit,
                "re_max_deg": RE_MAX_DEG, "te_max_m": TE_MAX_M}
        args.json.write_text(json.dumps({"meta": meta, "pairs": rows, "summaries": summaries},
                                        indent=1))


if __name__ == "__main__":
    main()
