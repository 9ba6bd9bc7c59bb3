#!/usr/bin/env python3
"""Multiway registration of a 3DMatch scene's fragments from no initial poses: d2reg beside
Open3D's multiway pipeline on the same fragments, against each fragment's ground-truth pose
(its .info.txt), for BENCHMARKS.md.

    python benches/peers/multiway_3dmatch.py SCENE_DIR [--fragments N] [--threads 2]
        [--d2reg target/release/d2reg] [--skip-open3d] [--skip-d2reg] [--save OUT.json]
        [--load SAVED.json ...]

`--save` writes each method's poses, kept edges and time; `--load` adds the methods of
earlier saved runs on the same fragments to the table (e.g. the slow Open3D run once, d2reg
after each change).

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
many of those are wrong (relative pose off the truth by more than 15 degrees or 30 cm), the
odometry edges kept that are wrong by the same test (Open3D keeps every consecutive edge with
fitness 0.3 as certain, so one wrong consecutive registration bends its map), and the wall
time of the whole scene. For each wrong loop edge kept, `truth_check` says whether the two
fragments' own geometry moves the ground truth onto it (Open3D installed).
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
    wrong_odometry = 0
    for i, j, z in edges:
        rel = np.linalg.inv(truth[i]) @ truth[j]
        wrong = rot_err_deg(z, rel) > 15 or np.linalg.norm(z[:3, 3] - rel[:3, 3]) > 0.3
        if j == i + 1:
            wrong_odometry += wrong
            continue
        loops_kept += 1
        wrong_kept += wrong
    return {
        "ate_m": float(np.sqrt(np.mean(np.square(pos_err)))),
        "mean_rot_deg": float(np.mean(rot)),
        "max_rot_deg": float(np.max(rot)),
        "left_out": missing,
        "loops_kept": loops_kept,
        "wrong_loops_kept": wrong_kept,
        "wrong_odometry_kept": wrong_odometry,
    }


def truth_check(frags, truth, edges):
    """For each kept loop edge that `evaluate` counts wrong: is the ground truth itself a
    minimum of the pair's alignment? Open3D's point-to-plane ICP (an independent judge, coarse
    to fine, 10 to 2 cm, on 1 cm voxels) starts from the true relative pose; when it ends
    within 5 cm and 1 degree of the edge, the two fragments' own geometry moves the truth onto
    the edge, and the edge disagrees with the ground truth rather than with the data.
    Returns (i, j, the ICP's end off the truth in m, off the edge in m, off the edge in deg)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    out = []
    for i, j, z in edges:
        if j == i + 1:
            continue
        rel = np.linalg.inv(truth[i]) @ truth[j]
        if rot_err_deg(z, rel) <= 15 and np.linalg.norm(z[:3, 3] - rel[:3, 3]) <= 0.3:
            continue
        clouds = []
        for k in (i, j):
            c = o3d.io.read_point_cloud(str(frags[k])).voxel_down_sample(0.01)
            c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
            clouds.append(c)
        r = rel
        for d in (0.1, 0.05, 0.03, 0.02):
            r = reg.registration_icp(
                clouds[1], clouds[0], d, r, reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(max_iteration=60),
            ).transformation
        out.append((i, j, float(np.linalg.norm(r[:3, 3] - rel[:3, 3])),
                    float(np.linalg.norm(r[:3, 3] - z[:3, 3])), rot_err_deg(r, z)))
    return out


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
    ap.add_argument("--skip-d2reg", action="store_true")
    ap.add_argument("--save", help="write each method's poses, kept edges and time here")
    ap.add_argument("--load", nargs="*", default=[], help="saved runs to add to the table")
    args = ap.parse_args()
    # Absolute: the manifest handed to d2reg lives in a temporary folder, and its paths are
    # read relative to it.
    scene = Path(args.scene).resolve()
    frags = sorted(scene.glob("cloud_bin_*.ply"), key=lambda p: int(p.stem.split("_")[-1]))
    if args.fragments:
        frags = frags[: args.fragments]
    truth = [read_info(f.with_suffix(".info.txt")) for f in frags]
    rows, saved = [], {}

    def record(name, poses, kept, wall, fates):
        rows.append((name, evaluate(poses, truth, kept), wall, fates))
        saved[name] = {
            "poses": [None if p is None else np.asarray(p).tolist() for p in poses],
            "kept": [[i, j, np.asarray(z).tolist()] for i, j, z in kept],
            "wall_s": wall,
        }

    if not args.skip_d2reg:
        record("d2reg multiway", *run_d2reg(args.d2reg, frags, args.threads))
    if not args.skip_open3d:
        import os

        os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
        record("Open3D multiway (FPFH + RANSAC + ICP, LM)", *run_open3d(frags, args.threads), None)
    for path in args.load:
        for name, r in json.loads(Path(path).read_text()).items():
            if len(r["poses"]) != len(frags):
                sys.exit(f"{path}: {name} has {len(r['poses'])} poses, this run {len(frags)} fragments")
            poses = [None if p is None else np.array(p) for p in r["poses"]]
            record(f"{name} ({Path(path).name})", poses, [(i, j, np.array(z)) for i, j, z in r["kept"]],
                   r["wall_s"], None)
    print(f"{scene.name}, {len(frags)} fragments, {args.threads} threads")
    print("| method | ATE m | mean / max rotation error deg | loops kept (wrong) | wrong odometry edges kept "
          "| scans left out | time s |")
    print("|---|---|---|---|---|---|---|")
    for name, e, wall, fates in rows:
        print(
            f"| {name} | {e['ate_m']:.3f} | {e['mean_rot_deg']:.2f} / {e['max_rot_deg']:.2f} | "
            f"{e['loops_kept']} ({e['wrong_loops_kept']}) | {e['wrong_odometry_kept']} | {e['left_out']} | {wall:.1f} |"
        )
        if fates:
            print(f"  d2reg edge fates: {fates}")
    try:
        checks = {name: truth_check(frags, truth, [(i, j, np.array(z)) for i, j, z in saved[name]["kept"]])
                  for name, *_ in rows}
    except ImportError:
        checks = {}
    for name, wrong in checks.items():
        for i, j, off_truth, off_edge, off_deg in wrong:
            moved = off_edge <= 0.05 and off_deg <= 1.0
            print(f"  {name}: wrong loop {i}-{j}: ICP from the truth ends {off_truth:.3f} m from it and "
                  f"{off_edge:.3f} m / {off_deg:.2f} deg from the edge"
                  + (" (the data move the truth onto the edge)" if moved else ""))
        saved[name]["truth_check"] = wrong
    if args.save:
        Path(args.save).write_text(json.dumps(saved))


if __name__ == "__main__":
    sys.exit(main())
