"""Type stubs of the extension module d2reg._d2reg (written by hand; tests/test_stubs.py checks
that every public name and parameter here exists in the module and the other way round)."""

import os
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

ArrayLike = Union[npt.NDArray[np.float32], npt.NDArray[np.float64], Sequence[Sequence[float]]]
PathLike = Union[str, "os.PathLike[str]"]
CloudLike = Union["PointCloud", ArrayLike, PathLike]

class PointCloud:
    """A point cloud: float64 world coordinates with optional normals."""

    def __init__(self, points: ArrayLike, normals: Optional[ArrayLike] = None) -> None: ...
    @property
    def points(self) -> npt.NDArray[np.float64]:
        """(N, 3) world coordinates."""
    @property
    def normals(self) -> Optional[npt.NDArray[np.float32]]:
        """(N, 3) unit normals, or None."""
    def __len__(self) -> int: ...

class Registration:
    """The result of a registration; `transform` is T_target_source."""

    @property
    def transform(self) -> npt.NDArray[np.float64]: ...
    @property
    def converged(self) -> bool: ...
    @property
    def reason(self) -> str: ...
    @property
    def iterations(self) -> int: ...
    @property
    def fitness(self) -> float: ...
    @property
    def rmse(self) -> float: ...
    @property
    def information(self) -> npt.NDArray[np.float64]:
        """6x6 information matrix H, rotation first, about `field_center`."""
    def information_about(self, center: Sequence[float]) -> npt.NDArray[np.float64]: ...
    @property
    def field_center(self) -> List[float]: ...
    @property
    def degeneracy(self) -> Dict[str, Any]: ...
    @property
    def backend(self) -> Dict[str, Any]: ...
    @property
    def timings_ms(self) -> Dict[str, float]: ...
    @property
    def history(self) -> List[Dict[str, Any]]: ...
    @property
    def stages(self) -> List[Dict[str, Any]]: ...
    @property
    def metric(self) -> str: ...
    @property
    def global_search(self) -> Optional[Dict[str, Any]]: ...
    def to_dict(self) -> Dict[str, Any]: ...

class Scores:
    """Scores of K poses from Target.score, in the order of the poses."""

    @property
    def cost(self) -> npt.NDArray[np.float64]: ...
    @property
    def inliers(self) -> npt.NDArray[np.int64]: ...
    @property
    def fitness(self) -> npt.NDArray[np.float64]: ...
    def __len__(self) -> int: ...

class Target:
    """A target prepared once (normals, curvatures, fields) for many registrations."""

    def __init__(
        self,
        target: CloudLike,
        *,
        metric: str = "quadric",
        backend: str = "auto",
        voxel: Optional[float] = None,
        max_distance: Optional[float] = None,
        max_iterations: Optional[int] = None,
        kernel: Optional[str] = None,
        kernel_scale: Optional[float] = None,
        threads: Optional[int] = None,
        keep_zeros: bool = False,
    ) -> None: ...
    def register(
        self, source: CloudLike, *, init: Optional[npt.ArrayLike] = None
    ) -> Registration: ...
    def score(self, source: CloudLike, poses: npt.ArrayLike) -> Scores: ...
    @property
    def cloud(self) -> PointCloud: ...
    @property
    def backend(self) -> Dict[str, Any]: ...
    @property
    def timings_ms(self) -> Dict[str, float]: ...

class MultiwayResult:
    """The result of a multiway registration."""

    @property
    def poses(self) -> List[Optional[npt.NDArray[np.float64]]]: ...
    @property
    def components(self) -> List[List[int]]: ...
    @property
    def left_out(self) -> List[int]: ...
    @property
    def edges(self) -> List[Dict[str, Any]]: ...
    @property
    def tau(self) -> float: ...
    @property
    def timings_ms(self) -> Dict[str, float]: ...
    def to_dict(self) -> Dict[str, Any]: ...
    def refinement_jobs(self, paths: Sequence[PathLike]) -> List[str]: ...
    def solve_refined(self, edges: Sequence[str]) -> "MultiwayResult": ...

def read(path: PathLike) -> PointCloud: ...
def write(path: PathLike, cloud: CloudLike) -> None: ...
def register(
    source: CloudLike,
    target: CloudLike,
    *,
    init: Optional[npt.ArrayLike] = None,
    metric: str = "quadric",
    backend: str = "auto",
    voxel: Optional[float] = None,
    max_distance: Optional[float] = None,
    max_iterations: Optional[int] = None,
    kernel: Optional[str] = None,
    kernel_scale: Optional[float] = None,
    threads: Optional[int] = None,
    global_search: bool = False,
    global_normals: str = "sensor",
    seed: Optional[int] = None,
    keep_zeros: bool = False,
) -> Registration: ...
def funnel(
    source: CloudLike,
    target: CloudLike,
    truth: npt.ArrayLike,
    *,
    metrics: Optional[Sequence[str]] = None,
    sweep: str = "xz-ry",
    grid: int = 15,
    angles: Optional[Sequence[float]] = None,
    max_translation: float = 0.05,
    starts: Optional[int] = None,
    seed: int = 0,
    rotation_tolerance: float = 0.5,
    translation_tolerance: float = 0.001,
    backend: str = "cpu",
    threads: Optional[int] = None,
    voxel: Optional[float] = None,
) -> Dict[str, Any]: ...
def multiway(
    scans: Sequence[CloudLike],
    *,
    loops: str = "all",
    initial_poses: Optional[npt.ArrayLike] = None,
    voxel: Optional[float] = None,
    min_fitness: float = 0.3,
    refine: int = 1,
    metric: str = "quadric",
    backend: str = "auto",
    threads: Optional[int] = None,
    seed: int = 0,
    tau: Optional[float] = None,
    keep_zeros: bool = False,
) -> MultiwayResult: ...
def multiway_jobs(paths: Sequence[PathLike], **options: Any) -> List[str]: ...
def run_job(job: str, threads: Optional[int] = None) -> str: ...
def run_jobs(jobs: List[str], threads: Optional[int] = None) -> List[str]: ...
def multiway_solve(n: int, edges: Sequence[str], **options: Any) -> MultiwayResult: ...
def fit_closed_curve(
    points: npt.ArrayLike,
    *,
    control_points: int = 24,
    degree: int = 3,
    method: str = "sdm",
    enclose: Optional[str] = None,
    smoothing: Optional[float] = None,
    max_iterations: Optional[int] = None,
    init_shape: str = "ellipse",
    scale: float = 1.2,
    samples: int = 400,
) -> Dict[str, Any]: ...
def estimate_cameras(
    observations: PathLike,
    *,
    sigma_depth: float,
    sigma_image: float,
    robust: str = "none",
    robust_scale: float = 3.0,
) -> Dict[str, Any]: ...
