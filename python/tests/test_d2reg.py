"""Tests of the d2reg Python package against the command line, the library's own invariants
and the ground truth of the bunny scans."""

import json
import os
import pathlib
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import d2reg

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data"
BUNNY = DATA / "stanford_bunny"
PAIRS = [("bun045.ply", "bun000.ply"), ("bun315.ply", "bun000.ply"), ("bun270.ply", "bun315.ply")]


def cli():
    """The d2reg binary: $D2REG_CLI (the test script sets it, and then it must exist), else
    the workspace's debug build."""
    given = os.environ.get("D2REG_CLI")
    if given:
        assert pathlib.Path(given).is_file(), f"D2REG_CLI={given} does not exist"
        return given
    built = ROOT / "target" / "debug" / "d2reg"
    if not built.is_file():
        pytest.skip("no d2reg binary (cargo build, or set D2REG_CLI)")
    return str(built)


def bunny_pose(name):
    """T_common_scan from bun.conf (see the data README: quaternion (-qx, -qy, -qz, qw))."""
    for line in (BUNNY / "bun.conf").read_text().splitlines():
        if line.startswith("bmesh") and name in line:
            v = [float(t) for t in line.split()[2:]]
            t, (qx, qy, qz, qw) = v[:3], v[3:7]
            x, y, z, w = -qx, -qy, -qz, qw
            r = np.array(
                [
                    [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
                ]
            )
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = r, t
            return m
    raise KeyError(name)


def errors(m, truth):
    """(rotation error in degrees, translation error) of 4x4 m against truth."""
    d = np.linalg.inv(truth) @ m
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return angle, np.linalg.norm(d[:3, 3])


@pytest.fixture(scope="module")
def bunny():
    return {name: d2reg.read(BUNNY / name) for name in ["bun000.ply", "bun045.ply", "bun315.ply"]}


@pytest.mark.parametrize("source,target", PAIRS)
def test_register_equals_the_cli_bit_for_bit(source, target):
    out = subprocess.run(
        [cli(), "register", str(BUNNY / source), str(BUNNY / target), "--backend", "cpu", "--json", "-"],
        check=True,
        capture_output=True,
        text=True,
    )
    want = json.loads(out.stdout)
    r = d2reg.register(BUNNY / source, BUNNY / target, backend="cpu")
    assert r.transform.tolist() == want["transform"]
    assert r.iterations == want["iterations"]
    assert r.converged == want["converged"]
    assert r.fitness == want["fitness"] and r.rmse == want["rmse"]
    assert r.information.tolist() == want["information"]
    # And the result is right.
    truth = np.linalg.inv(bunny_pose(target)) @ bunny_pose(source)
    rot, trans = errors(r.transform, truth)
    assert rot < 1.0 and trans < 0.002, (rot, trans)


def test_arrays_of_both_dtypes_and_any_order_give_the_cli_result(bunny):
    src, tgt = bunny["bun045.ply"].points, bunny["bun000.ply"].points
    base = d2reg.register(src, tgt, backend="cpu")
    # The same float64 values in Fortran order, as a strided view, and as PointClouds.
    wide = np.zeros((src.shape[0], 6))
    wide[:, ::2] = src
    for s in [np.asfortranarray(src), wide[:, ::2], d2reg.PointCloud(src)]:
        if isinstance(s, np.ndarray):
            assert not s.flags.c_contiguous
        r = d2reg.register(s, tgt, backend="cpu")
        assert np.array_equal(r.transform, base.transform)
    # float32 points are other numbers (rounded): the same answer to well below the noise.
    r32 = d2reg.register(src.astype(np.float32), np.asfortranarray(tgt.astype(np.float32)), backend="cpu")
    rot, trans = errors(r32.transform, base.transform)
    assert rot < 0.01 and trans < 1e-5, (rot, trans)
    # Paths as str, pathlib.Path, and the clouds read from them agree.
    by_path = d2reg.register(str(BUNNY / "bun045.ply"), BUNNY / "bun000.ply", backend="cpu")
    assert np.array_equal(by_path.transform, base.transform)


def test_point_cloud_round_trips_points_and_normals(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(500, 3)) + [4.0e5, 5.0e6, 100.0]  # georeferenced magnitudes
    nrm = rng.normal(size=(500, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    c = d2reg.PointCloud(pts, normals=nrm)
    assert len(c) == 500 and c.points.dtype == np.float64
    # f32 offsets from an f64 origin: sub-millimetre at 5,000 km.
    assert np.abs(c.points - pts).max() < 1e-3
    assert np.abs(c.normals - nrm).max() < 1e-6
    path = tmp_path / "c.ply"
    d2reg.write(path, c)
    back = d2reg.read(path)
    assert np.abs(back.points - pts).max() < 1e-3
    assert np.abs(back.normals - nrm).max() < 1e-6
    assert "500 points, with normals" in repr(back)


def test_prepared_target_equals_register_and_scores_batch_as_single(bunny):
    src, tgt = bunny["bun045.ply"], bunny["bun000.ply"]
    target = d2reg.Target(tgt, backend="cpu")
    assert target.timings_ms["field"] > 0
    r = target.register(src)
    want = d2reg.register(src, tgt, backend="cpu")
    assert np.array_equal(r.transform, want.transform)
    assert r.timings_ms["field"] == 0  # the fields were built once, by Target
    truth = np.linalg.inv(bunny_pose("bun000.ply")) @ bunny_pose("bun045.ply")
    poses = np.stack([truth, r.transform, np.eye(4), want.transform @ np.diag([1.0, 1, 1, 1])])
    poses[3, :3, 3] += 0.003
    batch = target.score(src, poses)
    assert len(batch) == 4
    for k in range(4):
        one = target.score(src, poses[k])
        assert one.cost[0] == batch.cost[k] and one.inliers[0] == batch.inliers[k]
    # The registration's pose scores at least as well as the truth, both far better than the
    # identity and a 3 mm offset.
    assert batch.cost[1] <= batch.cost[0] * 1.05
    assert batch.cost[0] < batch.cost[3] < batch.cost[2]
    assert batch.fitness[1] > 0.9
    # A start near the truth converges to the same pose as from the identity.
    r2 = target.register(src, init=truth)
    rot, trans = errors(r2.transform, r.transform)
    assert rot < 0.05 and trans < 1e-4


@pytest.mark.parametrize(
    "make,kind,words",
    [
        (lambda: d2reg.PointCloud(np.zeros((5, 2))), d2reg.InvalidInput, "shape (N, 3), got (5, 2)"),
        (lambda: d2reg.PointCloud(np.zeros((5, 3), dtype=np.int64)), d2reg.InvalidInput, "dtype int64"),
        (lambda: d2reg.PointCloud(np.array([[0, 0, 0], [1, np.nan, 0.0]])), d2reg.InvalidInput, "points[1]"),
        (lambda: d2reg.PointCloud(np.zeros((4, 3)), normals=np.zeros((3, 3))), d2reg.InvalidInput, "normals has 3 rows"),
        (lambda: d2reg.read("/nonexistent/cloud.ply"), d2reg.ReadError, "/nonexistent/cloud.ply"),
        (lambda: d2reg.register(np.zeros((2, 3)), np.eye(3)), d2reg.InvalidInput, "2 points"),
        (lambda: d2reg.register(BUNNY / "bun045.ply", BUNNY / "bun000.ply", metric="plain"), d2reg.InvalidInput, "metric"),
        (lambda: d2reg.register(BUNNY / "bun045.ply", BUNNY / "bun000.ply", init=np.ones((4, 4))), d2reg.InvalidInput, "init"),
        (lambda: d2reg.register(BUNNY / "bun045.ply", BUNNY / "bun000.ply", init=np.eye(3)), d2reg.InvalidInput, "(4, 4)"),
        (lambda: d2reg.register(BUNNY / "bun045.ply", BUNNY / "bun000.ply", voxel=-1.0), d2reg.InvalidInput, "voxel"),
        (lambda: d2reg.register(BUNNY / "bun045.ply", BUNNY / "bun000.ply", threads=0), d2reg.InvalidInput, "threads"),
        (lambda: d2reg.register(BUNNY / "bun045.ply", BUNNY / "bun000.ply", init=np.eye(4), global_search=True), d2reg.InvalidInput, "global search"),
        (lambda: d2reg.register(BUNNY / "bun045.ply", BUNNY / "bun000.ply", global_search=True, global_normals="inward"), d2reg.InvalidInput, "sensor or centroid"),
        (lambda: d2reg.write("/nonexistent/dir/out.ply", np.eye(3)), d2reg.WriteError, "/nonexistent/dir"),
        (lambda: d2reg.write("out.txt", np.eye(3)), d2reg.InvalidInput, "unknown extension"),
    ],
)
def test_bad_input_raises_the_typed_error(make, kind, words):
    with pytest.raises(kind) as e:
        make()
    assert isinstance(e.value, d2reg.Error)
    assert words in str(e.value), str(e.value)


def test_malformed_file_is_a_read_error_naming_it(tmp_path):
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\nfoo\n")
    with pytest.raises(d2reg.ReadError) as e:
        d2reg.read(bad)
    assert "bad.ply" in str(e.value) and isinstance(e.value, OSError)


def test_gpu_error_when_no_adapter_matches():
    # In a fresh interpreter: the GPU context is made once per process.
    code = (
        "import d2reg, numpy as np\n"
        "try:\n"
        "    d2reg.register(np.random.rand(100, 3), np.random.rand(100, 3), backend='gpu', metric='point')\n"
        "except d2reg.GpuError as e:\n"
        "    print('GpuError', isinstance(e, d2reg.Error), e)\n"
    )
    env = dict(os.environ, D2REG_ADAPTER="no-such-adapter-anywhere")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.startswith("GpuError True"), out.stdout + out.stderr


def test_threads_bound_the_pool_and_do_not_change_the_result(bunny):
    src, tgt = bunny["bun315.ply"], bunny["bun000.ply"]
    one = d2reg.register(src, tgt, backend="cpu", threads=1)
    two = d2reg.register(src, tgt, backend="cpu", threads=2)
    assert one.backend["threads"] == 1 and two.backend["threads"] == 2
    assert np.array_equal(one.transform, two.transform)


def test_registration_releases_the_gil(bunny):
    """While one thread registers, another runs Python code. Were the GIL held for the call,
    the other thread could not run a single bytecode between the call's start and end."""
    src, tgt = bunny["bun045.ply"], bunny["bun000.ply"]
    span = {}
    ticks = []
    stop = threading.Event()

    def work():
        span["start"] = time.perf_counter()
        d2reg.register(src, tgt, backend="cpu", threads=1)
        span["end"] = time.perf_counter()

    def spin():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    spinner = threading.Thread(target=spin)
    spinner.start()
    worker = threading.Thread(target=work)
    worker.start()
    worker.join()
    stop.set()
    spinner.join()
    start, end = span["start"], span["end"]
    inside = [t for t in ticks if start < t < end]
    # The spinner wakes every millisecond or so; the registration takes far longer.
    assert end - start > 0.02
    assert len(inside) >= 0.25 * (end - start) / 0.002, (len(inside), end - start)


def test_python_threads_register_in_parallel(bunny):
    """Two registrations in two Python threads give each the result it gets alone."""
    pairs = [(bunny["bun045.ply"], bunny["bun000.ply"]), (bunny["bun315.ply"], bunny["bun000.ply"])]
    alone = [d2reg.register(s, t, backend="cpu", threads=1).transform for s, t in pairs]
    got = [None, None]

    def run(i):
        s, t = pairs[i]
        got[i] = d2reg.register(s, t, backend="cpu", threads=1).transform

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for a, g in zip(alone, got):
        assert np.array_equal(a, g)


def test_global_search_from_a_far_pose(bunny):
    src, tgt = bunny["bun045.ply"], bunny["bun000.ply"]
    # Turn the source 120 degrees about z: far outside the local basin.
    c, s = np.cos(2.1), np.sin(2.1)
    turn = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    moved = src.points @ turn[:3, :3].T
    r = d2reg.register(moved, tgt, backend="cpu", global_search=True, seed=1)
    truth = np.linalg.inv(bunny_pose("bun000.ply")) @ bunny_pose("bun045.ply") @ np.linalg.inv(turn)
    rot, trans = errors(r.transform, truth)
    assert rot < 1.0 and trans < 0.002, (rot, trans)
    g = r.global_search
    assert g is not None and g["initial"].shape == (4, 4) and "candidates" in g
    assert "global" in r.to_dict()


def test_repr_reads_as_a_summary(bunny):
    r = d2reg.register(bunny["bun045.ply"], bunny["bun000.ply"], backend="cpu")
    text = repr(r)
    assert text.startswith("Registration(converged=True") and "fitness=" in text
    assert set(r.timings_ms) >= {"preprocess", "field", "register", "total"}
    assert len(r.history) == r.iterations
    assert r.degeneracy["condition"] > 1


def test_funnel_counts_the_starts_that_reach_the_truth(bunny):
    truth = np.linalg.inv(bunny_pose("bun000.ply")) @ bunny_pose("bun045.ply")
    f = d2reg.funnel(
        bunny["bun045.ply"], bunny["bun000.ply"], truth, metrics=["plane"], grid=3, angles=[10.0],
        max_translation=0.01, threads=2,
    )
    (plane,) = f["metrics"]
    assert plane["metric"] == "plane" and len(f["starts"]) == 3 * 3 * 2
    assert len(plane["results"]) == len(f["starts"])
    # Starts within 10 degrees and 1 cm of the truth on the bunny: all of them converge to it.
    assert plane["successes"] == len(f["starts"]), plane["results"]
    with pytest.raises(d2reg.InvalidInput, match="sweep"):
        d2reg.funnel(bunny["bun045.ply"], bunny["bun000.ply"], truth, sweep="spiral")


def test_fit_closed_curve_to_an_ellipse_and_enclose_it():
    t = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    rng = np.random.default_rng(5)
    pts = np.stack([2.0 * np.cos(t), np.sin(t)], axis=1) + rng.normal(scale=0.01, size=(300, 2))
    f = d2reg.fit_closed_curve(pts, control_points=16)
    assert f["control"].shape == (16, 2) and f["samples"].shape == (400, 2)
    # The noise is 1 cm: the fit lies within it.
    assert f["rms_distance"] < 0.02, f["rms_distance"]
    # Enclosing: every point inside the curve (the samples' polygon contains them).
    e = d2reg.fit_closed_curve(pts, control_points=16, enclose="outer")
    poly = e["samples"]
    x, y = pts[:, 0], pts[:, 1]
    inside = np.zeros(len(pts), dtype=bool)
    for k in range(len(poly)):
        (x1, y1), (x2, y2) = poly[k], poly[(k + 1) % len(poly)]
        crosses = (y1 > y) != (y2 > y)
        inside ^= crosses & (x < (x2 - x1) * (y - y1) / (y2 - y1 + 1e-300) + x1)
    # A point outside the samples' polygon must lie on the curve (active constraints touch
    # it): within 1 mm of the polygon, against 1 cm of noise.
    seg_a, seg_b = poly, np.roll(poly, -1, axis=0)
    d = seg_b - seg_a
    t = np.clip(((pts[:, None, :] - seg_a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
    dist = np.linalg.norm(pts[:, None, :] - (seg_a + t[..., None] * d), axis=-1).min(axis=1)
    assert np.all(inside | (dist < 1e-3)), dist[~inside].max()
    assert inside.mean() > 0.5
    with pytest.raises(d2reg.InvalidInput, match=r"\(N, 2\)"):
        d2reg.fit_closed_curve(np.zeros((5, 3)))
    with pytest.raises(d2reg.InvalidInput, match="method"):
        d2reg.fit_closed_curve(pts, method="lsq")


def test_estimate_cameras_equals_the_cli(tmp_path):
    obs = tmp_path / "obs.csv"
    subprocess.run([cli(), "cameras", "simulate", "--steps", "300", "--seed", "3", "--out", str(obs)],
                   check=True, capture_output=True)
    out = subprocess.run(
        [cli(), "cameras", "estimate", str(obs), "--method", "ml", "--sigma-depth", "0.2",
         "--sigma-image", "0.05", "--json", "-"],
        check=True, capture_output=True, text=True,
    )
    want = json.loads(out.stdout)
    got = d2reg.estimate_cameras(obs, sigma_depth=0.2, sigma_image=0.05)
    rows = {(r["i"], r["j"]): r for r in want["relative_poses"]}
    assert len(got["relative"]) == len(rows) > 0
    for r in got["relative"]:
        assert r["transform"].tolist() == rows[(r["i"], r["j"])]["transform"]
        assert r["covariance"].tolist() == rows[(r["i"], r["j"])]["covariance"]
    assert got["converged"]
    with pytest.raises(d2reg.InvalidInput, match="sigma"):
        d2reg.estimate_cameras(obs, sigma_depth=-1.0, sigma_image=0.05)
    with pytest.raises(d2reg.Error):
        d2reg.estimate_cameras(tmp_path / "missing.csv", sigma_depth=0.2, sigma_image=0.05)


def test_read_warns_of_dropped_points(tmp_path):
    p = tmp_path / "nan.xyz"
    p.write_text("0 0 0\n1 0 0\nnan 1 0\n0 1 0\n")
    with pytest.warns(UserWarning, match="1 points with a non-finite coordinate"):
        c = d2reg.read(p)
    assert len(c) == 3
