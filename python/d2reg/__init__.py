"""d2reg: point cloud registration in the squared distance field, on the GPU or the CPU.

    import d2reg
    r = d2reg.register("source.ply", "target.ply")
    print(r.transform, r.converged, r.fitness)

``register`` takes arrays, ``PointCloud`` objects or paths and gives ``T_target_source``, as
Open3D's ``registration_icp`` and small_gicp's ``align`` do. Every call releases the GIL while it
works. Errors are ``d2reg.Error`` subclasses: ``ReadError``, ``WriteError``, ``InvalidInput``,
``GpuError``.
"""

from ._errors import Error, GpuError, InvalidInput, ReadError, WriteError
from ._multiway import multiway
from ._d2reg import (
    MultiwayResult,
    PointCloud,
    Registration,
    Scores,
    Target,
    __version__,
    estimate_cameras,
    fit_closed_curve,
    funnel,
    read,
    register,
    write,
)

__all__ = [
    "Error",
    "GpuError",
    "InvalidInput",
    "MultiwayResult",
    "PointCloud",
    "ReadError",
    "Registration",
    "Scores",
    "Target",
    "WriteError",
    "__version__",
    "estimate_cameras",
    "fit_closed_curve",
    "funnel",
    "multiway",
    "read",
    "register",
    "write",
]
