#!/usr/bin/env python3
"""Multiway registration of a 3DMatch scene's fragments from no initial poses: d2reg beside
Open3D's multiway pipeline on the same fragments, against each fragment's ground-truth pose
(its .info.txt), for BENCHMARKS.md.

    python benches/peers/multiway_3dmatch.py SCENE_DIR [--fragments N] [--threads 2]
        [--d2reg target/release/d2reg] [--skip-open3d]

d2reg: `d2reg multiway --manifest ... --backend cpu --threads T --json` (all pairs, global
search per pair, cycle test, line process, one refinement round; defaults otherwise).
Open3D (0.17+), as its multiway tutorial and the 3DMatch pipelines do: per fragment a 5 cm
voxel downsampling, normals (radius 10 cm, 30) and FPFH (radius 25 cm, 100); per pair
`registration_ransac_based_on_feature_matching` (mutual filter, 7.5 cm, point-to-point,
ransac_n 3, edge-length 0.9 and distance checkers, 100k iterations, 0.999), refined by
point-to-plane ICP at 5 cm on the downsampled clouds, kept when its fitness exceeds 0.3 (as
d2reg's default), with `get_information_matrix_from_point_clouds`; odometry edges for
consecutive fragments, loop edges (uncertain) for the others; `global_optimization` with
Levenberg-Marquardt, max_correspondence_distance 7.5 cm, edge_prune_threshold 0.25,
reference node 0.

Reported per method: ATE (RMSE of the fragment positions after mapping fragment 0's
estimated pose onto its true one), mean and largest rotation error, loop edges kept and how
many of those are wrong (relative pose off the truth by more than 15 degrees or 30 cm), and
the wall time of the whole scene.
"""
import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def read_info(path):
    rows = [l.split() for l in Path(path).read_text().splitlines() if l.strip()]
    return np.array([[float(v) for v in r] for r in rows[1:5]])


def rot_err_deg(a, b):
    d = a[:3, :3].T @ b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))


def evaluate(poses, truth, edges):
    """poses: list of 4x4 or None (T_world_fragment in fragment 0's frame)."""
    align = truth[0] @ np.linalg.inv(poses[0])
    pos_err, rot = [], []
    missing = 0
    for p, t in zip(poses, truth):
        if p is None:
            missing += 1
            continue
        q = align @ p
        pos_err.append(np.linalg.norm(q[:3, 3] - t[:3, 3]))
        rot.append(rot_err_deg(q, t))
    wrong_kept = 0
    loops_kept = 0
    for i, j, z in edges:
        if j == i + 1:
            continue
        loops_kept += 1
        rel = np.linalg.inv(truth[i]) @ truth[j]
        if rot_err_deg(z, rel) > 15 or np.linalg.norm(z[:3, 3] - rel[:3, 3]) > 0.3:
            wrong_kept += 1
    return {
        "ate_m": float(np.sqrt(np.mean(np.square(pos_err)))),
        "mean_rot_deg": float(np.mean(rot)),
        "max_rot_deg": float(np.max(rot)),
        "left_out": missing,
        "loops_kept": loops_kept,
        "wrong_loops_kept": wrong_kept,
    }


def run_d2reg(binary, frags, threads):
    with tempfile.TemporaryDirectory() as d:
        manifest = Path(d) / "scans.txt"
        manifest.write_text("\n".join(str(f) for f in frags) + "\n")
        out = Path(d) / "out.json"
        t = time.perf_counter()
        subprocess.run(
            [binary, "multiway", "--manifest", str(manifest), "--backend", "cpu",
             "--threads", str(threads), "--json", str(out)],
            check=True, stderr=subprocess.DEVNULL,
        )
        wall = time.perf_counter() - t
        m = json.loads(out.read_text())
    poses = [None if p is None else np.array(p) for p in m["poses"]]
    kept = [(e["i"], e["j"], np.array(e["transform"])) for e in m["edges"] if e["fate"] == "kept"]
    fates = {}
    for e in m["edges"]:
        fates[e["fate"]] = fates.get(e["fate"], 0) + 1
    return poses, kept, wall, fates


def run_open3d(frags, threads):
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    t = time.perf_counter()
    clouds, feats = [], []
    for f in frags:
        c = o3d.io.read_point_cloud(str(f)).voxel_down_sample(0.05)
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
        feats.append(reg.compute_fpfh_feature(c, o3d.geometry.KDTreeSearchParamHybrid(radius=0.25, max_nn=100)))
        clouds.append(c)
    n = len(frags)
    graph = reg.PoseGraph()
    odometry = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odometry))
    kept = []
    for i in range(n):
        for j in range(i + 1, n):
            # Open3D's edge (s, t) maps s into t: source j, target i gives T_i_j.
            r = reg.registration_ransac_based_on_feature_matching(
                clouds[j], clouds[i], feats[j], feats[i], True, 0.075,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(0.075)],
                reg.RANSACConvergenceCriteria(100000, 0.999),
            )
            icp = reg.registration_icp(clouds[j], clouds[i], 0.05, r.transformation, reg.TransformationEstimationPointToPlane())
            if icp.fitness < 0.3:
                if j == i + 1:
                    # The chain needs a node per fragment: an odometry edge Open3D's tutorial
                    # would add anyway, as uncertain, so the optimisation may prune it.
                    pass
                else:
                    continue
            info = reg.get_information_matrix_from_point_clouds(clouds[j], clouds[i], 0.05, icp.transformation)
            z = icp.transformation
            if j == i + 1:
                odometry = odometry @ z
                graph.nodes.append(reg.PoseGraphNode(odometry.copy()))
                graph.edges.append(reg.PoseGraphEdge(j, i, z, info, uncertain=icp.fitness < 0.3))
            else:
                graph.edges.append(reg.PoseGraphEdge(j, i, z, info, uncertain=True))
            kept.append((i, j, z))
    reg.global_optimization(
        graph, reg.GlobalOptimizationLevenbergMarquardt(), reg.GlobalOptimizationConvergenceCriteria(),
        reg.GlobalOptimizationOption(max_correspondence_distance=0.075, edge_prune_threshold=0.25, reference_node=0),
    )
    wall = time.perf_counter() - t
    poses = [np.asarray(node.pose) for node in graph.nodes]
    # The loop edges that survived the pruning.
    survived = {(e.target_node_id, e.source_node_id) for e in graph.edges}
    kept = [(i, j, z) for i, j, z in kept if (i, j) in survived]
    return poses, kept, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--fragments", type=int, default=0, help="first N fragments (0: all)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--d2reg", default=str(ROOT / "target" / "release" / "d2reg"))
    ap.add_argument("--skip-open3d", action="store_true")
    args = ap.parse_args()
    # Absolute: the manifest handed to d2reg lives in a temporary folder, and its paths are
    # read relative to it.
    scene = Path(args.scene).resolve()
    frags = sorted(scene.glob("cloud_bin_*.ply"), key=lambda p: int(p.stem.split("_")[-1]))
    if args.fragments:
        frags = frags[: args.fragments]
    truth = [read_info(f.with_suffix(".info.txt")) for f in frags]
    rows = []
    poses, kept, wall, fates = run_d2reg(args.d2reg, frags, args.threads)
    rows.append(("d2reg multiway", evaluate(poses, truth, kept), wall, fates))
    if not args.skip_open3d:
        import os

        os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
        poses, kept, wall = run_open3d(frags, args.threads)
        rows.append(("Open3D multiway (FPFH + RANSAC + ICP, LM)", evaluate(poses, truth, kept), wall, None))
    print(f"{scene.name}, {len(frags)} fragments, {args.threads} threads")
    print("| method | ATE m | mean / max rotation error deg | loops kept (wrong) | scans left out | time s |")
    print("|---|---|---|---|---|---|")
    for name, e, wall, fates in rows:
        print(
            f"| {name} | {e['ate_m']:.3f} | {e['mean_rot_deg']:.2f} / {e['max_rot_deg']:.2f} | "
            f"{e['loops_kept']} ({e['wrong_loops_kept']}) | {e['left_out']} | {wall:.1f} |"
        )
        if fates:
            print(f"  d2reg edge fates: {fates}")


if __name__ == "__main__":
    sys.exit(main())
