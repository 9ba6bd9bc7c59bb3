"""d2reg.multiway in this process and on Ray (local, 2 CPUs): the same edges and poses, and
the scans where bun.conf puts them."""

import os
import pathlib

import numpy as np
import pytest

import d2reg

BUNNY = pathlib.Path(__file__).resolve().parents[3] / "shared" / "data" / "stanford_bunny"
NAMES = ["bun000.ply", "bun045.ply", "bun315.ply", "chin.ply"]

from test_d2reg import bunny_pose, errors  # noqa: E402  (the bun.conf reader)


def edges_without_timings(result):
    return [{k: v for k, v in e.items() if k != "ms"} for e in result.edges]


@pytest.fixture(scope="module")
def single():
    return d2reg.multiway([BUNNY / n for n in NAMES], backend="cpu", threads=1)


def test_single_process_poses_match_bun_conf(single):
    assert single.components == [[0, 1, 2, 3]] and single.left_out == []
    for k, name in enumerate(NAMES):
        want = np.linalg.inv(bunny_pose(NAMES[0])) @ bunny_pose(name)
        rot, trans = errors(single.poses[k], want)
        assert rot < 1.0 and trans < 0.002, (name, rot, trans)
    assert "MultiwayResult(4 scans" in repr(single)


def test_ray_gives_the_single_process_edges_and_poses(single):
    # The test script installs Ray and sets D2REG_REQUIRE_RAY=1: there a missing Ray fails.
    if os.environ.get("D2REG_REQUIRE_RAY") == "1":
        import ray
    else:
        ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        r = d2reg.multiway([str(BUNNY / n) for n in NAMES], backend="cpu", threads=1, executor="ray")
    finally:
        ray.shutdown()
    assert edges_without_timings(r) == edges_without_timings(single)
    for a, b in zip(r.poses, single.poses):
        assert np.array_equal(a, b)


def test_bad_executor_and_inputs():
    with pytest.raises(d2reg.InvalidInput, match="executor"):
        d2reg.multiway([BUNNY / "bun000.ply", BUNNY / "bun045.ply"], executor="dask")
    with pytest.raises(d2reg.InvalidInput, match="at least 2 scans"):
        d2reg.multiway([BUNNY / "bun000.ply"])
    with pytest.raises(d2reg.InvalidInput, match="loops"):
        d2reg.multiway([BUNNY / "bun000.ply", BUNNY / "bun045.ply"], loops="some")
