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


@pytest.mark.parametrize("tasks", [None, 1])
def test_ray_gives_the_single_process_edges_and_poses(single, tasks, monkeypatch):
    # The test script installs Ray and sets D2REG_REQUIRE_RAY=1: there a missing Ray fails.
    if os.environ.get("D2REG_REQUIRE_RAY") == "1":
        import ray
    else:
        ray = pytest.importorskip("ray")
    if tasks is not None:
        # Tiles of side 2 over the 4 scans: a task registers up to 4 pairs, each of its scans
        # read and prepared once.
        tiles = d2reg._multiway._tiles
        monkeypatch.setattr(d2reg._multiway, "_tiles", lambda jobs, n, _: tiles(jobs, n, tasks))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        r = d2reg.multiway([str(BUNNY / n) for n in NAMES], backend="cpu", threads=1, executor="ray")
    finally:
        ray.shutdown()
    assert edges_without_timings(r) == edges_without_timings(single)
    for a, b in zip(r.poses, single.poses):
        assert np.array_equal(a, b)


def test_tiles_cover_every_pair_once_in_blocks_of_consecutive_scans():
    import json

    n = 60
    jobs = [json.dumps({"i": i, "j": j}) for i in range(n) for j in range(i + 1, n)]
    # About (n/b)^2 / 2 tiles of side b = n / sqrt(2 tasks): 15 gives 4 + 6, 42 gives 2 + 1.
    for tasks, want in [(8, 10), (1, 3), (10**6, len(jobs))]:
        tiles = d2reg._multiway._tiles(jobs, n, tasks)
        assert len(tiles) == want, (tasks, len(tiles))
        assert sorted(k for t in tiles for k in t) == list(range(len(jobs)))
        for t in tiles:
            scans = {json.loads(jobs[k])["i"] for k in t} | {json.loads(jobs[k])["j"] for k in t}
            # A tile of side b names at most 2b scans.
            assert len(scans) <= 2 * max(1, int(n / (2 * tasks) ** 0.5)), (tasks, len(scans))


def test_bad_executor_and_inputs():
    with pytest.raises(d2reg.InvalidInput, match="executor"):
        d2reg.multiway([BUNNY / "bun000.ply", BUNNY / "bun045.ply"], executor="dask")
    with pytest.raises(d2reg.InvalidInput, match="at least 2 scans"):
        d2reg.multiway([BUNNY / "bun000.ply"])
    with pytest.raises(d2reg.InvalidInput, match="loops"):
        d2reg.multiway([BUNNY / "bun000.ply", BUNNY / "bun045.ply"], loops="some")
