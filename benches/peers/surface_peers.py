#!/usr/bin/env python3
"""The surface acceptance case against SciPy and geomdl least squares on the same 8 x 8 net.

Data: a 50 x 50 grid over [-1, 1]^2 on z = 0.3 sin(2x) cos(2y), Gaussian noise 0.005 along z
(seed 5; a grid because geomdl's approximate_surface takes gridded points). Fits:
  d2reg      `d2reg fit surface --control-points 8 8` (SDM, plane patch start), via its JSON;
  scipy      bisplrep with the clamped uniform cubic knots of an 8 x 8 net (task=-1: least
             squares in z on fixed knots);
  geomdl     fitting.approximate_surface(ctrlpts_size 8 x 8, cubic).
Each is measured the same way: the RMS orthogonal distance of the data from the surface, by
Gauss-Newton projection on the surface's own parameterisation (a graph z(x, y) for scipy).

Usage: python3 benches/peers/surface_peers.py [path/to/d2reg]   (default target/release/d2reg)
"""
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
from scipy import interpolate
from geomdl import fitting


def data():
    rng = np.random.default_rng(5)
    xs = np.linspace(-1, 1, 50)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    z = 0.3 * np.sin(2 * x) * np.cos(2 * y) + rng.normal(0, 0.005, x.shape)
    return np.stack([x.ravel(), y.ravel(), z.ravel()], 1)


def project(p, ev, start, lo, hi, iters=12):
    """Gauss-Newton on |s(u, v) - p|^2; ev(u, v) -> (s, s_u, s_v)."""
    u = np.array(start, float)
    for _ in range(iters):
        s, su, sv = ev(u[0], u[1])
        r = s - p
        jt = np.array([su, sv])
        h = jt @ jt.T
        step = np.linalg.solve(h + 1e-14 * np.eye(2), -(jt @ r))
        u = np.clip(u + step, lo, hi)
    s, _, _ = ev(u[0], u[1])
    return np.linalg.norm(s - p)


def rms_scipy(pts, tck):
    def ev(x, y):
        z = interpolate.bisplev(x, y, tck)
        zx = interpolate.bisplev(x, y, tck, dx=1)
        zy = interpolate.bisplev(x, y, tck, dy=1)
        return np.array([x, y, z]), np.array([1.0, 0.0, zx]), np.array([0.0, 1.0, zy])
    d = [project(p, ev, p[:2], [-1, -1], [1, 1]) for p in pts]
    return float(np.sqrt(np.mean(np.square(d))))


def rms_geomdl(pts, surf):
    def ev(u, v):
        d = surf.derivatives(u, v, order=1)
        return np.array(d[0][0]), np.array(d[1][0]), np.array(d[0][1])
    out = []
    for k, p in enumerate(pts):
        # Gridded data: the point's grid position is a good start.
        i, j = divmod(k, 50)
        out.append(project(p, ev, [i / 49, j / 49], [0, 0], [1, 1]))
    return float(np.sqrt(np.mean(np.square(out))))


def main():
    exe = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
        os.path.dirname(__file__), "..", "..", "target", "release", "d2reg")
    pts = data()
    with tempfile.TemporaryDirectory() as d:
        f = os.path.join(d, "wave.xyz")
        np.savetxt(f, pts)
        j = os.path.join(d, "fit.json")
        subprocess.run([exe, "fit", "surface", f, "--control-points", "8", "8",
                        "--json", j], check=True, capture_output=True)
        ours = json.load(open(j))
    # SciPy: clamped uniform cubic knots for 8 coefficients per direction.
    inner = np.linspace(-1, 1, 6)[1:-1]
    t = np.concatenate([[-1] * 4, inner, [1] * 4])
    tck = interpolate.bisplrep(pts[:, 0], pts[:, 1], pts[:, 2], kx=3, ky=3, task=-1,
                               tx=t, ty=t)
    r_scipy = rms_scipy(pts, tck)
    surf = fitting.approximate_surface(pts.tolist(), 50, 50, 3, 3, ctrlpts_size_u=8,
                                       ctrlpts_size_v=8)
    r_geomdl = rms_geomdl(pts, surf)
    print(f"noise 0.005; RMS orthogonal distance: d2reg SDM {ours['rms_distance']:.6f} "
          f"({len(ours['iterations']) - 1} steps), scipy bisplrep {r_scipy:.6f}, "
          f"geomdl approximate_surface {r_geomdl:.6f}")


if __name__ == "__main__":
    main()
