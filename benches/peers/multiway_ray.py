#!/usr/bin/env python3
"""A 3DMatch scene's multiway registration in one process and on Ray with 2 local workers, for
BENCHMARKS.md: the wall time of each and whether they agree.

    python benches/peers/multiway_ray.py SCENE_DIR [--fragments N]

In-process: `d2reg.multiway(paths, backend="cpu", threads=2)` (every pair with both cores).
Ray: `ray.init(num_cpus=2)`, `d2reg.multiway(paths, backend="cpu", threads=1,
executor="ray")` (two one-thread tasks at a time); Ray's start-up is outside the time.
"""
import argparse
import time
from pathlib import Path

import numpy as np
import ray

import d2reg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--fragments", type=int, default=0)
    args = ap.parse_args()
    frags = sorted(Path(args.scene).glob("cloud_bin_*.ply"), key=lambda p: int(p.stem.split("_")[-1]))
    if args.fragments:
        frags = frags[: args.fragments]
    paths = [str(p) for p in frags]
    t = time.perf_counter()
    single = d2reg.multiway(paths, backend="cpu", threads=2)
    t_single = time.perf_counter() - t
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        t = time.perf_counter()
        distributed = d2reg.multiway(paths, backend="cpu", threads=1, executor="ray")
        t_ray = time.perf_counter() - t
    finally:
        ray.shutdown()
    same = all(np.array_equal(a, b) for a, b in zip(single.poses, distributed.poses))
    print(f"{Path(args.scene).name}, {len(paths)} fragments, {len(single.edges)} pairs")
    print(f"| in-process, 2 threads | {t_single:.1f} s |")
    print(f"| Ray, 2 local workers of 1 thread | {t_ray:.1f} s |")
    print(f"poses identical: {same}")


if __name__ == "__main__":
    main()
