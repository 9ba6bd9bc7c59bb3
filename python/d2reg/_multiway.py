"""Multiway registration with a choice of executor for the pairwise stage."""

import json
import math
import os
from typing import Any, Dict, List, Optional, Sequence, Tuple

from . import _d2reg
from ._errors import InvalidInput


def _run_jobs(jobs: List[str], threads: Optional[int]) -> List[str]:
    # Module-level, so that Ray can ship it to its workers by reference.
    return _d2reg.run_jobs(jobs, threads)


def _tiles(jobs: List[str], n: int, tasks: int) -> List[List[int]]:
    """The jobs' indices grouped by tiles of the n x n pair matrix, about `tasks` groups.

    A task reads and prepares each of its scans once, so a tile of side b costs 2b
    preparations for up to b^2 pairs, where one pair per task costs two per pair; a tile
    of pairs (i, j) with i, j in b consecutive scans also holds the odometry edges and the
    short loops together. The side is chosen so that the tiles are about `tasks` (there are
    about (n/b)^2 / 2 of them), one pair per task when there are more tasks than pairs.
    """
    side = max(1, int(n / math.sqrt(2 * max(tasks, 1))))
    groups: Dict[Tuple[int, int], List[int]] = {}
    for k, job in enumerate(jobs):
        d = json.loads(job)
        groups.setdefault((d["i"] // side, d["j"] // side), []).append(k)
    return list(groups.values())


def _run_on_ray(ray: Any, jobs: List[str], n: int, threads: Optional[int]) -> List[str]:
    """Every job's edge, in order, from Ray tasks over tiles of the pair matrix, four tasks
    per task slot of the cluster (so that a slow tile does not leave the others idle)."""
    slots = max(1, int(ray.cluster_resources().get("CPU", 1)) // (threads or 1))
    tiles = _tiles(jobs, n, 4 * slots)
    task = ray.remote(num_cpus=threads or 1)(_run_jobs)
    results = ray.get([task.remote([jobs[k] for k in tile], threads) for tile in tiles])
    edges: List[str] = [""] * len(jobs)
    for tile, out in zip(tiles, results):
        for k, edge in zip(tile, out):
            edges[k] = edge
    return edges


def multiway(
    scans: Sequence[Any],
    *,
    executor: Optional[str] = None,
    threads: Optional[int] = None,
    refine: int = 1,
    **options: Any,
) -> "_d2reg.MultiwayResult":
    """Registers many scans into one map.

    ``executor=None`` runs every pairwise registration in this process (``scans`` may be
    paths, arrays or PointClouds). ``executor="ray"`` runs the pairs as Ray tasks, each a tile
    of the pair matrix (pairs among a few consecutive scans; about four tasks per CPU slot of
    the cluster), so that a task reads and prepares each of its scans once (the scans must be
    paths; call ``ray.init`` first, locally or with a cluster's address), then solves the pose
    graph here; the edges and poses are the same as in this process. ``threads`` is each
    registration's thread count (and each Ray task's ``num_cpus``). Other options: ``loops``
    ("all", "overlap", "none"), ``initial_poses`` ((n, 4, 4) T_world_scan), ``voxel``,
    ``min_fitness``, ``metric``, ``backend``, ``seed``, ``tau``, ``keep_zeros``.
    """
    if executor is None:
        return _d2reg.multiway(scans, threads=threads, refine=refine, **options)
    if executor != "ray":
        raise InvalidInput(f"executor must be None or 'ray', got {executor!r}")
    import ray  # only needed here

    if not all(isinstance(s, (str, os.PathLike)) for s in scans):
        raise InvalidInput("executor='ray' needs the scans as paths (each task reads its own)")
    paths = [os.path.abspath(os.fspath(s)) for s in scans]
    jobs = _d2reg.multiway_jobs(paths, threads=threads, refine=refine, **options)
    edges = _run_on_ray(ray, jobs, len(paths), threads)
    result = _d2reg.multiway_solve(len(paths), edges, threads=threads, refine=refine, **options)
    for _ in range(refine):
        jobs = result.refinement_jobs(paths)
        refined = _run_on_ray(ray, jobs, len(paths), threads)
        edges = list(edges)
        for job, edge in zip(jobs, refined):
            edges[json.loads(job)["edge"]] = edge
        result = result.solve_refined(edges)
    return result
