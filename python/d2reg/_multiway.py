"""Multiway registration with a choice of executor for the pairwise stage."""

import json
import os
from typing import Any, Optional, Sequence

from . import _d2reg
from ._errors import InvalidInput


def _run_job(job: str, threads: Optional[int]) -> str:
    # Module-level, so that Ray can ship it to its workers by reference.
    return _d2reg.run_job(job, threads)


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
    paths, arrays or PointClouds). ``executor="ray"`` runs each pair as a Ray task (the scans
    must be paths, which every task reads itself; call ``ray.init`` first, locally or with a
    cluster's address), then solves the pose graph here; the edges and poses are the same as
    in this process. ``threads`` is each registration's thread count (and each Ray task's
    ``num_cpus``). Other options: ``loops`` ("all", "overlap", "none"), ``initial_poses``
    ((n, 4, 4) T_world_scan), ``voxel``, ``min_fitness``, ``metric``, ``backend``, ``seed``,
    ``tau``, ``keep_zeros``.
    """
    if executor is None:
        return _d2reg.multiway(scans, threads=threads, refine=refine, **options)
    if executor != "ray":
        raise InvalidInput(f"executor must be None or 'ray', got {executor!r}")
    import ray  # only needed here

    if not all(isinstance(s, (str, os.PathLike)) for s in scans):
        raise InvalidInput("executor='ray' needs the scans as paths (each task reads its two)")
    paths = [os.path.abspath(os.fspath(s)) for s in scans]
    task = ray.remote(num_cpus=threads or 1)(_run_job)
    jobs = _d2reg.multiway_jobs(paths, threads=threads, refine=refine, **options)
    edges = ray.get([task.remote(j, threads) for j in jobs])
    result = _d2reg.multiway_solve(len(paths), edges, threads=threads, refine=refine, **options)
    for _ in range(refine):
        jobs = result.refinement_jobs(paths)
        refined = ray.get([task.remote(j, threads) for j in jobs])
        edges = list(edges)
        for job, edge in zip(jobs, refined):
            edges[json.loads(job)["edge"]] = edge
        result = result.solve_refined(edges)
    return result
