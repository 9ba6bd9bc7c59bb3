#!/usr/bin/env python3
"""Python quadprog (Goldfarb-Idnani, Fortran) and Clarabel on the QPs `cargo bench --bench fit`
dumps to target/fit_qps/*.json (the first constrained step of outer-boundary fits).

Usage: python3 benches/peers/qp_peers.py [DIR]   (DIR defaults to target/fit_qps)

Prints, per QP, the median solve time over repeated runs and the agreement of the solutions
(max |x_quadprog - x_clarabel| relative to max |x|). Our solver's times come from criterion
(group `qp`), in the same session.

The QPs are  min 1/2 x'Hx + g'x  s.t.  A x <= b;  quadprog wants  min 1/2 x'Gx - a'x
s.t.  C'x >= b0, so G = H, a = -g, C = -A', b0 = -b.
"""
import glob
import json
import os
import statistics
import sys
import time

import numpy as np
import quadprog
import clarabel
from scipy import sparse


def load(path):
    with open(path) as f:
        d = json.load(f)
    n = d["n"]
    h = np.array(d["h"]).reshape(n, n)
    g = np.array(d["g"])
    a = np.array(d["a"]).reshape(-1, n)
    b = np.array(d["b"])
    return h, g, a, b


def median_time(fn, min_time=1.0, min_runs=5):
    times = []
    start = time.perf_counter()
    while len(times) < min_runs or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        x = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), x


def solve_quadprog(h, g, a, b):
    return quadprog.solve_qp(h, -g, -a.T.copy(), -b, 0)[0]


def solve_clarabel(h, g, a, b):
    p = sparse.csc_matrix(np.triu(h))
    am = sparse.csc_matrix(a)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    s = clarabel.DefaultSolver(p, g, am, b, [clarabel.NonnegativeConeT(a.shape[0])], settings)
    return np.array(s.solve().x)


def main():
    d = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
        os.path.dirname(__file__), "..", "..", "target", "fit_qps")
    files = sorted(glob.glob(os.path.join(d, "*.json")))
    if not files:
        sys.exit(f"no QPs in {d}: run `cargo bench --bench fit -- qp` first")
    print(f"quadprog {getattr(quadprog, '__version__', '?')}, clarabel {clarabel.__version__}")
    for f in files:
        h, g, a, b = load(f)
        tq, xq = median_time(lambda: solve_quadprog(h, g, a, b))
        tc, xc = median_time(lambda: solve_clarabel(h, g, a, b))
        scale = max(1e-300, np.abs(xq).max())
        print(
            f"{os.path.basename(f)}: n={h.shape[0]} m={a.shape[0]}  "
            f"quadprog {tq * 1e3:.3f} ms  clarabel {tc * 1e3:.3f} ms  "
            f"|x_qp - x_cl|/|x| = {np.abs(xq - xc).max() / scale:.2e}  "
            f"max violation quadprog {max(0.0, (a @ xq - b).max()):.2e}"
        )


if __name__ == "__main__":
    main()
