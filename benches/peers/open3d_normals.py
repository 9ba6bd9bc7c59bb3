#!/usr/bin/env python3
"""Open3D's normal estimation (KNN 20, its default orientation) on the LiDAR target scan, the
peer of the `preprocess` criterion bench, at 1 and 2 threads.

    ~/peers/bin/python benches/peers/open3d_normals.py [reps]

The cloud is `small_gicp/target.ply` with its exact (0, 0, 0) returns dropped (64,056 points),
as in `benches/preprocess.rs`. Timed: `estimate_normals` alone (it builds its own k-d tree);
the point cloud is built outside the timer. Threads are capped with `set_max_threads`: Open3D
0.20 parallelises with oneTBB and ignores OMP_NUM_THREADS.
"""
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "small_gicp"


def main():
    reps = int(sys.argv[1]) if len(sys.argv) > 1 else 30
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    pts = np.asarray(o3d.io.read_point_cloud(str(DATA / "target.ply")).points)
    pts = pts[np.any(pts != 0.0, axis=1)]
    print(f"open3d {o3d.__version__}, {len(pts)} points")
    for threads in (1, 2):
        o3d.utility.set_max_threads(threads)
        ts = []
        for _ in range(reps):
            c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
            t = time.perf_counter()
            c.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
            ts.append((time.perf_counter() - t) * 1e3)
        ts.sort()
        print(f"normals knn20, {threads} thread(s): median {ts[len(ts) // 2]:.1f} ms, "
              f"min {ts[0]:.1f} ms over {reps}")


if __name__ == "__main__":
    main()
