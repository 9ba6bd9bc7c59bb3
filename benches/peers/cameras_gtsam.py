#!/usr/bin/env python3
"""GTSAM peer for d2reg's multi-camera pose estimation (`d2reg cameras estimate --method ml`).

What it measures: the same maximum-likelihood problem that d2reg solves, built as a GTSAM factor
graph and solved with Levenberg-Marquardt, on the same observation file, scored on the same truth.
It is a peer: it is run beside d2reg in one benchmark run (d2reg's estimate JSON is read with
`--d2reg`, and both are reported side by side on the same truth), not a reference implementation.

Reported, per case: for each camera j >= 1 the relative pose camera-0-from-camera-j against truth,
as position error [mm] (|t_est - t_true|) and z-axis direction error [deg] (angle between the
third columns of the two rotations), averaged over j = 1..n-1 (the paper's metric); GTSAM's final
chi^2 (2 x graph error over the measurement factors, i.e. the sum of squared whitened residuals);
graph build time and the median optimize() time over `--repeat` runs; GTSAM's marginal sigma per
camera (sqrt of the trace of the translation block, and of the two rotation terms that tilt the
z axis), the spread the errors should show. With `--d2reg`: d2reg's
errors on the same truth, the ratio d2reg / GTSAM of the mean position errors, d2reg's `solve_ms`,
and the chi^2 of d2reg's camera poses (object points re-solved by GTSAM with those poses held).

Noise model (fixed by the issue): camera i sees the object at m = (m_x, m_y, m_z) in its own frame
(looking along +z) and reports x = m_x/m_z + N(0, s_image^2), y = m_y/m_z + N(0, s_image^2) and
depth = |m| + N(0, s_depth^2) (range from the camera centre, not z). A missing row = not seen.

Problem built: Pose3 X(j) = world-from-camera-j with world = camera 0's frame; camera 0 is held by
a PriorFactorPose3 of sigma 1e-6 (rad and m) at the identity (a tight prior, not a hard constraint;
the reported relative poses are X(0)^-1 X(j), so its slack does not enter the metric). Point3 L(t)
for each step seen by >= 2 cameras (steps seen by one camera are dropped, as d2reg does). Per
observation: GenericProjectionFactorCal3_S2 with Cal3_S2(1, 1, 0, 0, 0) and isotropic noise s_image
on (x, y), and RangeFactor3D (RangeFactor<Pose3, Point3> in GTSAM 4.3) with noise s_depth.
Initial values: camera poses from d2reg's "initial_poses" when present, else a weighted Kabsch
per camera pair (chained from camera 0 over the pairs with most common steps); object points by
back-projecting each observation into frame 0 with those poses and averaging, weighted by
1 / (s_depth^2 + 2 (depth s_image)^2) (the trace of the back-projected point's covariance). The
Kabsch pair weight is 1 / (that variance for camera a + that for camera b).
Optimiser: LevenbergMarquardtOptimizer, GTSAM's default parameters except relative and absolute
error tolerance 1e-10 and at most 100 iterations. The timing covers optimize() only (the
optimizer's constructor, which evaluates the initial error, is outside it); GTSAM may use TBB
threads where its wheel was built with them.

Run:
    python3 -m venv /work/venv-peers && /work/venv-peers/bin/pip install gtsam numpy
    d2reg cameras estimate OBS.csv --method ml --json d2reg.json
    /work/venv-peers/bin/python benches/peers/cameras_gtsam.py OBS.csv TRUTH.json --d2reg d2reg.json
    /work/venv-peers/bin/python benches/peers/cameras_gtsam.py --grid DIR      # obs_/truth_/d2reg_<cell>_<seed>
    /work/venv-peers/bin/python benches/peers/cameras_gtsam.py --selftest      # no d2reg needed

The self-test (numpy generator: 4 cameras 2.8 m high in the corners of a 4 x 4 m room aimed at
(2, 2, 1), a random-walk object, 10 % dropped rows) checks: factor errors 0 at the truth with
exact measurements; exact data solved to < 0.001 mm; sigma_depth 0.02 m / sigma_image 0.005 over
3000 steps solved to < 5 mm and < 0.1 deg, chi^2/dof in [0.9, 1.1], each error < 3 marginal sigma
(at 300 steps that sigma is ~20 mm, so 5 mm is not a fair bar there); the --grid and --d2reg
reading on stand-in d2reg files.

File formats: observations CSV `step,camera,x,y,depth`; truth JSON {"cameras": [4x4 world-from-
camera, row-major], "sigma_depth", "sigma_image"}; d2reg JSON {"relative_poses": [{"i", "j",
"transform": 4x4 camera-i-from-camera-j, "covariance"}], "initial_poses" (optional): [4x4
camera-0-from-camera-j], "solve_ms"}.
"""
import argparse
import csv
import json
import math
import re
import sys
import tempfile
import time
from collections import defaultdict, deque
from pathlib import Path

import numpy as np
import gtsam
from gtsam.symbol_shorthand import L, X

PRIOR_SIGMA = 1e-6
USAGE = ("cameras_gtsam.py OBS.csv TRUTH.json [--d2reg FILE] [--sigma-depth S] [--sigma-image S] "
         "[--repeat N] [--json OUT] | --grid DIR [--repeat N] [--json OUT] | --selftest")


# ---------------------------------------------------------------- input

def read_obs(path):
    """{step: {camera: (x, y, depth)}}, steps in file order."""
    obs = defaultdict(dict)
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        missing = {"step", "camera", "x", "y", "depth"} - set(r.fieldnames or [])
        if missing:
            raise SystemExit(f"{path}: header lacks {sorted(missing)}")
        for row in r:
            s, c = int(row["step"]), int(row["camera"])
            obs[s][c] = (float(row["x"]), float(row["y"]), float(row["depth"]))
    return dict(obs)


def mat4(a):
    m = np.asarray(a, dtype=float).reshape(4, 4)
    return m


def read_truth(path):
    t = json.load(open(path))
    cams = [mat4(c) for c in t["cameras"]]
    return cams, t.get("sigma_depth"), t.get("sigma_image")


def inv(T):
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def chain_from_zero(n, edges):
    """edges: {(a, b): (T_a_from_b, weight)} for both directions; BFS from camera 0, preferring
    heavier edges. Returns [T_0_from_j] or raises with the unreachable cameras."""
    out = [None] * n
    out[0] = np.eye(4)
    adj = defaultdict(list)
    for (a, b), (T, w) in edges.items():
        adj[a].append((w, b, T))
    for a in adj:
        adj[a].sort(key=lambda e: -e[0])
    q = deque([0])
    while q:
        a = q.popleft()
        for _, b, T in adj[a]:
            if b < n and out[b] is None:
                out[b] = out[a] @ T
                q.append(b)
    lost = [j for j in range(n) if out[j] is None]
    if lost:
        raise ValueError(f"cameras {lost} are not connected to camera 0")
    return out


def d2reg_relative(est, n):
    """camera-0-from-camera-j for j = 0..n-1 from d2reg's relative_poses (chained if need be)."""
    edges = {}
    for p in est.get("relative_poses", []):
        i, j, T = int(p["i"]), int(p["j"]), mat4(p["transform"])
        w = 2.0 if 0 in (i, j) else 1.0  # use the direct 0-j pose where d2reg gives one
        edges[(i, j)] = (T, w)
        edges.setdefault((j, i), (inv(T), w))
    return chain_from_zero(n, edges)


# ---------------------------------------------------------------- geometry

def back_project(x, y, depth):
    ray = np.array([x, y, 1.0])
    return depth * ray / np.linalg.norm(ray)


def point_var(depth, s_depth, s_image):
    return s_depth ** 2 + 2.0 * (depth * s_image) ** 2


def weighted_kabsch(P, Q, w):
    """R, t minimising sum w |P - (R Q + t)|^2 (P, Q: k x 3)."""
    w = w / w.sum()
    cp, cq = w @ P, w @ Q
    H = ((Q - cq) * w[:, None]).T @ (P - cp)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cp - R @ cq
    return T


def kabsch_initial(obs, n, s_depth, s_image):
    """camera-0-from-camera-j by weighted Kabsch per pair over common steps, chained from 0."""
    common = defaultdict(list)
    for s, seen in obs.items():
        cs = sorted(seen)
        for ai, a in enumerate(cs):
            for b in cs[ai + 1:]:
                common[(a, b)].append(s)
    edges = {}
    for (a, b), steps in common.items():
        if len(steps) < 3:
            continue
        Pa = np.array([back_project(*obs[s][a]) for s in steps])
        Pb = np.array([back_project(*obs[s][b]) for s in steps])
        w = np.array([1.0 / (point_var(obs[s][a][2], s_depth, s_image)
                             + point_var(obs[s][b][2], s_depth, s_image)) for s in steps])
        T = weighted_kabsch(Pa, Pb, w)
        edges[(a, b)] = (T, len(steps))
        edges[(b, a)] = (inv(T), len(steps))
    return chain_from_zero(n, edges)


def initial_points(obs, steps, poses0, s_depth, s_image):
    """Each observation back-projected into frame 0 and averaged, inverse-variance weighted."""
    pts = {}
    for s in steps:
        acc, wsum = np.zeros(3), 0.0
        for c, (x, y, d) in obs[s].items():
            w = 1.0 / point_var(d, s_depth, s_image)
            acc += w * (poses0[c][:3, :3] @ back_project(x, y, d) + poses0[c][:3, 3])
            wsum += w
        pts[s] = acc / wsum
    return pts


def pose_errors(rel_est, rel_true):
    """Per camera j >= 1: (position error mm, z-axis angle deg)."""
    pos, ang = [], []
    for Te, Tt in zip(rel_est[1:], rel_true[1:]):
        pos.append(1000.0 * float(np.linalg.norm(Te[:3, 3] - Tt[:3, 3])))
        c = float(np.clip(Te[:3, 2] @ Tt[:3, 2], -1.0, 1.0))
        ang.append(math.degrees(math.acos(c)))
    return pos, ang


# ---------------------------------------------------------------- GTSAM

def gpose(T):
    return gtsam.Pose3(gtsam.Rot3(T[:3, :3]), gtsam.Point3(*T[:3, 3]))


def build(obs, n, s_depth, s_image, poses0):
    """Measurement factor graph, prior on camera 0, and initial values."""
    steps = [s for s in obs if len(obs[s]) >= 2]
    K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    img_noise = gtsam.noiseModel.Isotropic.Sigma(2, s_image)
    rng_noise = gtsam.noiseModel.Isotropic.Sigma(1, s_depth)
    meas = gtsam.NonlinearFactorGraph()
    for s in steps:
        for c, (x, y, d) in obs[s].items():
            meas.add(gtsam.GenericProjectionFactorCal3_S2(np.array([x, y]), img_noise, X(c), L(s), K))
            meas.add(gtsam.RangeFactor3D(X(c), L(s), d, rng_noise))
    graph = gtsam.NonlinearFactorGraph(meas)
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)))
    values = gtsam.Values()
    for j in range(n):
        values.insert(X(j), gpose(poses0[j]))
    for s, p in initial_points(obs, steps, poses0, s_depth, s_image).items():
        values.insert(L(s), gtsam.Point3(*p))
    return graph, meas, values, steps


def lm_params():
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(1e-10)
    p.setMaxIterations(100)
    return p


def rel_from_values(v, n):
    P0 = v.atPose3(X(0)).matrix()
    return [inv(P0) @ v.atPose3(X(j)).matrix() for j in range(n)]


def chi2_at_poses(meas, steps, obs, n, poses0, s_depth, s_image):
    """chi^2 of the given camera-0-from-camera-j poses with the object points re-solved (poses held
    by priors of sigma 1e-9), so d2reg's poses are scored on exactly GTSAM's cost."""
    g = gtsam.NonlinearFactorGraph(meas)
    v = gtsam.Values()
    for j in range(n):
        g.add(gtsam.PriorFactorPose3(X(j), gpose(poses0[j]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
        v.insert(X(j), gpose(poses0[j]))
    for s, p in initial_points(obs, steps, poses0, s_depth, s_image).items():
        v.insert(L(s), gtsam.Point3(*p))
    r = gtsam.LevenbergMarquardtOptimizer(g, v, lm_params()).optimize()
    return 2.0 * meas.error(r)


def solve(obs_path, truth_path, d2reg_path=None, s_depth=None, s_image=None, repeat=5):
    obs = read_obs(obs_path)
    truth, td, ti = read_truth(truth_path)
    s_depth = s_depth if s_depth is not None else td
    s_image = s_image if s_image is not None else ti
    if s_depth is None or s_image is None:
        raise SystemExit("sigma_depth / sigma_image: not in the truth JSON, give --sigma-depth/--sigma-image")
    n = len(truth)
    top = max(c for seen in obs.values() for c in seen)
    if top >= n:
        raise SystemExit(f"{obs_path}: camera {top} but the truth has {n} cameras")
    rel_true = [inv(truth[0]) @ T for T in truth]
    est = json.load(open(d2reg_path)) if d2reg_path else None

    t0 = time.perf_counter()
    if est is not None and est.get("initial_poses"):
        poses0, init_from = [mat4(T) for T in est["initial_poses"]], "d2reg initial_poses"
    else:
        poses0, init_from = kabsch_initial(obs, n, s_depth, s_image), "own weighted Kabsch"
    t1 = time.perf_counter()
    graph, meas, values, steps = build(obs, n, s_depth, s_image, poses0)
    t2 = time.perf_counter()

    times, result, iters = [], None, None
    for _ in range(max(1, repeat)):
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params())
        a = time.perf_counter()
        result = opt.optimize()
        times.append(1000.0 * (time.perf_counter() - a))
        iters = opt.iterations()
    rel = rel_from_values(result, n)
    pos, ang = pose_errors(rel, rel_true)
    # GTSAM's marginal covariance of X(j) (tangent [rotation, translation] in camera j's frame;
    # camera 0 is held, so it is that of camera-0-from-camera-j): the errors to expect.
    marg = gtsam.Marginals(graph, result)
    covs = [marg.marginalCovariance(X(j)) for j in range(1, n)]
    pred_pos = [1000.0 * math.sqrt(np.trace(S[3:, 3:])) for S in covs]
    pred_ang = [math.degrees(math.sqrt(S[0, 0] + S[1, 1])) for S in covs]
    ipos, iang = pose_errors(poses0, rel_true)
    out = {
        "obs": str(obs_path), "truth": str(truth_path), "cameras": n,
        "steps_used": len(steps), "steps_dropped": len(obs) - len(steps),
        "observations_used": sum(len(obs[s]) for s in steps),
        "sigma_depth": s_depth, "sigma_image": s_image,
        "gtsam_version": gtsam_version(), "initial_from": init_from,
        "kabsch_ms": 1000.0 * (t1 - t0) if init_from.startswith("own") else None,
        "build_ms": 1000.0 * (t2 - t1),
        "optimize_ms": float(np.median(times)), "optimize_ms_all": times, "iterations": iters,
        "chi2_initial": 2.0 * meas.error(values), "chi2": 2.0 * meas.error(result),
        "residuals": 3 * sum(len(obs[s]) for s in steps),
        "unknowns": 6 * (n - 1) + 3 * len(steps),
        "initial_pos_mm": float(np.mean(ipos)), "initial_z_deg": float(np.mean(iang)),
        "gtsam_pos_mm": float(np.mean(pos)), "gtsam_z_deg": float(np.mean(ang)),
        "gtsam_pos_mm_per_camera": pos, "gtsam_z_deg_per_camera": ang,
        "gtsam_sigma_pos_mm_per_camera": pred_pos, "gtsam_sigma_z_deg_per_camera": pred_ang,
        "gtsam_poses": [T.tolist() for T in rel],
    }
    if est is not None:
        drel = d2reg_relative(est, n)
        dpos, dang = pose_errors(drel, rel_true)
        out.update({
            "d2reg": str(d2reg_path),
            "d2reg_pos_mm": float(np.mean(dpos)), "d2reg_z_deg": float(np.mean(dang)),
            "d2reg_pos_mm_per_camera": dpos, "d2reg_z_deg_per_camera": dang,
            "pos_ratio_d2reg_over_gtsam": float(np.mean(dpos) / np.mean(pos)) if np.mean(pos) > 0 else None,
            "d2reg_solve_ms": est.get("solve_ms"),
            "d2reg_chi2_points_resolved": chi2_at_poses(meas, steps, obs, n, drel, s_depth, s_image),
            "d2reg_reported": {k: v for k, v in est.items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
        })
    return out


def gtsam_version():
    try:
        from importlib.metadata import version
        return version("gtsam")
    except Exception:
        return getattr(gtsam, "__version__", "unknown")


# ---------------------------------------------------------------- reporting

def f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def print_case(r):
    print(f"{r['obs']}: {r['cameras']} cameras, {r['steps_used']} steps used "
          f"({r['steps_dropped']} seen by one camera dropped), {r['observations_used']} observations; "
          f"sigma_depth {r['sigma_depth']}, sigma_image {r['sigma_image']}; gtsam {r['gtsam_version']}")
    print(f"  initial ({r['initial_from']}): {r['initial_pos_mm']:.3f} mm, {r['initial_z_deg']:.4f} deg; "
          f"chi2 {r['chi2_initial']:.3f}")
    print(f"  GTSAM LM: {r['gtsam_pos_mm']:.3f} mm, {r['gtsam_z_deg']:.4f} deg; chi2 {r['chi2']:.3f} "
          f"({r['residuals']} residuals, {r['unknowns']} unknowns); {r['iterations']} iterations; "
          f"build {r['build_ms']:.2f} ms, optimize {r['optimize_ms']:.2f} ms (median of {len(r['optimize_ms_all'])})")
    print("  per camera j>=1 [mm, deg]: " + ", ".join(
        f"{j + 1}: {p:.3f}/{a:.4f}" for j, (p, a) in enumerate(zip(r["gtsam_pos_mm_per_camera"], r["gtsam_z_deg_per_camera"]))))
    print("  GTSAM marginal sigma per camera [mm, deg]: " + ", ".join(
        f"{j + 1}: {p:.3f}/{a:.4f}" for j, (p, a) in enumerate(zip(r["gtsam_sigma_pos_mm_per_camera"], r["gtsam_sigma_z_deg_per_camera"]))))
    if "d2reg_pos_mm" in r:
        print(f"  d2reg: {r['d2reg_pos_mm']:.3f} mm, {r['d2reg_z_deg']:.4f} deg; position ratio d2reg/GTSAM "
              f"{f(r['pos_ratio_d2reg_over_gtsam'])}; chi2 at d2reg's poses (points re-solved) "
              f"{r['d2reg_chi2_points_resolved']:.3f}; solve_ms {f(r['d2reg_solve_ms'], '{:.2f}')} vs GTSAM "
              f"optimize {r['optimize_ms']:.2f} ms")


def spread(vals):
    v = [x for x in vals if x is not None]
    if not v:
        return "-"
    q1, m, q3 = np.percentile(v, [25, 50, 75])
    return f"{m:.3g} [{q1:.3g}, {q3:.3g}]"


def grid(dirpath, repeat):
    d = Path(dirpath)
    cases = defaultdict(list)
    for p in sorted(d.glob("obs_*.csv")):
        m = re.fullmatch(r"obs_(.+)_([^_]+)\.csv", p.name)
        if not m:
            print(f"skipping {p.name}: not obs_<cell>_<seed>.csv", file=sys.stderr)
            continue
        cases[m.group(1)].append(m.group(2))
    if not cases:
        raise SystemExit(f"{d}: no obs_<cell>_<seed>.csv")
    results, summary = [], {}
    for cell in sorted(cases):
        rows = []
        for seed in sorted(cases[cell]):
            tr = d / f"truth_{cell}_{seed}.json"
            dr = d / f"d2reg_{cell}_{seed}.json"
            if not tr.exists():
                print(f"skipping {cell} seed {seed}: no {tr.name}", file=sys.stderr)
                continue
            try:
                r = solve(d / f"obs_{cell}_{seed}.csv", tr, dr if dr.exists() else None, repeat=repeat)
            except (ValueError, RuntimeError, KeyError) as e:
                print(f"{cell} seed {seed}: failed: {e}", file=sys.stderr)
                continue
            r["cell"], r["seed"] = cell, seed
            rows.append(r)
        results += rows
        keys = ["gtsam_pos_mm", "gtsam_z_deg", "d2reg_pos_mm", "d2reg_z_deg", "pos_ratio_d2reg_over_gtsam",
                "optimize_ms", "build_ms", "d2reg_solve_ms", "chi2", "d2reg_chi2_points_resolved"]
        summary[cell] = {"seeds": len(rows), **{k: [r.get(k) for r in rows] for k in keys}}
    cols = ["cell", "seeds", "GTSAM mm", "GTSAM deg", "d2reg mm", "d2reg deg", "d2reg/GTSAM mm",
            "GTSAM opt ms", "GTSAM build ms", "d2reg solve_ms"]
    table = [[c, str(s["seeds"])] + [spread(s[k]) for k in
             ["gtsam_pos_mm", "gtsam_z_deg", "d2reg_pos_mm", "d2reg_z_deg", "pos_ratio_d2reg_over_gtsam",
              "optimize_ms", "build_ms", "d2reg_solve_ms"]] for c, s in summary.items()]
    w = [max(len(r[i]) for r in table + [cols]) for i in range(len(cols))]
    print("median [25th, 75th percentile] over seeds")
    print("  ".join(h.ljust(w[i]) for i, h in enumerate(cols)))
    for r in table:
        print("  ".join(x.ljust(w[i]) for i, x in enumerate(r)))
    return {"cases": results, "cells": summary}


# ---------------------------------------------------------------- self-test

def look_at(c, g):
    z = (g - c) / np.linalg.norm(g - c)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = c
    return T


def generate(dirpath, tag, seed, steps=300, s_depth=0.02, s_image=0.005, dropout=0.1, noise=1.0):
    """4 cameras high in the corners of a 4 x 4 m room aimed at its centre; random-walk object.
    The noise drawn is `noise` x the sigmas written to the truth (0: exact measurements)."""
    rng = np.random.default_rng(seed)
    centre = np.array([2.0, 2.0, 1.0])
    cams = [look_at(np.array([x, y, 2.8]), centre) for x, y in [(0, 0), (4, 0), (4, 4), (0, 4)]]
    p, rows = centre.copy(), []
    lo, hi = np.array([0.5, 0.5, 0.2]), np.array([3.5, 3.5, 2.0])
    for t in range(steps):
        p = np.clip(p + rng.normal(0.0, 0.06, 3), lo, hi)
        for i, T in enumerate(cams):
            m = inv(T)[:3, :3] @ p + inv(T)[:3, 3]
            if m[2] <= 0.1 or abs(m[0] / m[2]) > 0.9 or abs(m[1] / m[2]) > 0.7 or rng.random() < dropout:
                continue
            e = noise * rng.normal(0.0, 1.0, 3) * [s_image, s_image, s_depth]
            rows.append((t, i, m[0] / m[2] + e[0], m[1] / m[2] + e[1], np.linalg.norm(m) + e[2]))
    obs = Path(dirpath) / f"obs_{tag}_{seed}.csv"
    with open(obs, "w") as fo:
        fo.write("step,camera,x,y,depth\n")
        for r in rows:
            fo.write(f"{r[0]},{r[1]},{r[2]:.12f},{r[3]:.12f},{r[4]:.12f}\n")
    truth = Path(dirpath) / f"truth_{tag}_{seed}.json"
    json.dump({"cameras": [T.tolist() for T in cams], "sigma_depth": s_depth, "sigma_image": s_image}, open(truth, "w"))
    return obs, truth


def check_factors():
    """Zero-noise measurements at the true values give zero factor error; the inverse pose
    convention (camera-from-world passed as the pose) does not."""
    rng = np.random.default_rng(7)
    K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
    worst, wrong = 0.0, []
    for _ in range(5):
        T = look_at(rng.uniform(-3, 3, 3), rng.uniform(-0.5, 0.5, 3))
        pw = T[:3, 3] + 2.0 * T[:3, 2] + rng.uniform(-0.5, 0.5, 3)  # ahead of the camera
        m = inv(T)[:3, :3] @ pw + inv(T)[:3, 3]
        meas_xy, rng_d = np.array([m[0] / m[2], m[1] / m[2]]), float(np.linalg.norm(m))
        fp = gtsam.GenericProjectionFactorCal3_S2(meas_xy, gtsam.noiseModel.Isotropic.Sigma(2, 0.01), X(0), L(0), K)
        fr = gtsam.RangeFactor3D(X(0), L(0), rng_d, gtsam.noiseModel.Isotropic.Sigma(1, 0.01))
        for pose, bucket in ((T, None), (inv(T), wrong)):
            v = gtsam.Values()
            v.insert(X(0), gpose(pose))
            v.insert(L(0), gtsam.Point3(*pw))
            e = fp.error(v) + fr.error(v)
            if bucket is None:
                worst = max(worst, e)
            else:
                bucket.append(e)
        cam = gtsam.PinholeCameraCal3_S2(gpose(T), K)
        worst = max(worst, float(np.linalg.norm(cam.project(gtsam.Point3(*pw)) - meas_xy)))
    return worst, min(wrong)


def selftest():
    print(f"gtsam {gtsam_version()}, numpy {np.__version__}")
    worst, wrong = check_factors()
    print(f"factor check: error at the true values, zero noise: {worst:.3g} (want ~0); "
          f"with the pose inverted: {wrong:.3g} (want >> 0)")
    ok = worst < 1e-12 and wrong > 1e-3
    with tempfile.TemporaryDirectory() as tmp:
        print("exact measurements (no noise drawn), 300 steps:")
        obs, truth = generate(tmp, "exact", 1, steps=300, noise=0.0)
        r = solve(obs, truth, repeat=1)
        print_case(r)
        good = r["gtsam_pos_mm"] < 1e-3 and r["gtsam_z_deg"] < 1e-4
        print(f"  errors < 0.001 mm and < 0.0001 deg: {'yes' if good else 'NO'}")
        ok = ok and good
        # At sigma_depth 0.02 m / sigma_image 0.005 the estimator's own spread (GTSAM's marginal
        # sigma) is ~20 mm at 300 steps; 3000 steps bring it to ~3 mm, under the 5 mm bar.
        print("low noise (sigma_depth 0.02 m, sigma_image 0.005), 3000 steps:")
        obs, truth = generate(tmp, "low", 1, steps=3000)
        r = solve(obs, truth, repeat=1)
        print_case(r)
        good = r["gtsam_pos_mm"] < 5.0 and r["gtsam_z_deg"] < 0.1
        dof = r["residuals"] - r["unknowns"]
        within = all(e < 3.0 * s for e, s in zip(r["gtsam_pos_mm_per_camera"], r["gtsam_sigma_pos_mm_per_camera"]))
        print(f"  chi2/dof {r['chi2'] / dof:.3f} (want ~1); errors < 5 mm and < 0.1 deg: "
              f"{'yes' if good else 'NO'}; each position error < 3 marginal sigma: {'yes' if within else 'NO'}")
        ok = ok and good and within and 0.9 < r["chi2"] / dof < 1.1
        # The --d2reg and --grid paths, with a stand-in d2reg file (GTSAM's own Kabsch start as
        # both initial_poses and the answer): exercises the reading, not d2reg.
        print("grid path with stand-in d2reg files (d2reg = the Kabsch start, solve_ms 0):")
        gdir = Path(tmp) / "grid"
        gdir.mkdir()
        for cell, sd, si in (("low", 0.02, 0.005), ("high", 0.05, 0.01)):
            for seed in (2, 3):
                o, _ = generate(gdir, cell, seed, steps=150, s_depth=sd, s_image=si)
                init = kabsch_initial(read_obs(o), 4, sd, si)
                json.dump({"relative_poses": [{"i": 0, "j": j, "transform": init[j].tolist(),
                                               "covariance": np.eye(6).tolist()} for j in range(1, 4)],
                           "initial_poses": [T.tolist() for T in init], "solve_ms": 0.0},
                          open(gdir / f"d2reg_{cell}_{seed}.json", "w"))
        g = grid(gdir, repeat=1)
        ok = ok and len(g["cases"]) == 4 and all(c.get("pos_ratio_d2reg_over_gtsam") for c in g["cases"])
    print("selftest:", "PASS" if ok else "FAIL")
    return 0 if ok else 1


# ---------------------------------------------------------------- main

def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], usage=USAGE)
    ap.add_argument("obs", nargs="?")
    ap.add_argument("truth", nargs="?")
    ap.add_argument("--d2reg", help="d2reg's estimate JSON (cameras estimate --method ml --json)")
    ap.add_argument("--sigma-depth", type=float)
    ap.add_argument("--sigma-image", type=float)
    ap.add_argument("--repeat", type=int, default=5, help="optimize() runs; the median is reported")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("--grid", help="directory of obs_/truth_/d2reg_<cell>_<seed> files")
    ap.add_argument("--selftest", action="store_true")
    a = ap.parse_args()
    if a.selftest:
        return selftest()
    if a.grid:
        out = grid(a.grid, a.repeat)
    elif a.obs and a.truth:
        out = solve(a.obs, a.truth, a.d2reg, a.sigma_depth, a.sigma_image, a.repeat)
        print_case(out)
    else:
        ap.error("give OBS TRUTH, --grid DIR or --selftest")
    if a.json:
        json.dump(out, open(a.json, "w"), indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
