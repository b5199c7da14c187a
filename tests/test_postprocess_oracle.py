"""The post-processing after the graph gives the labels of its frozen oracle implementation, bit for bit.

``oracle_postprocess.py`` is a frozen copy of the post-processing (grouping, instance cleanup, the
class of out-of-range points) as it was before its searches were made faster. Both search paths,
the compiled kernels (``scan.runtime._postprocess_c``) and the numpy fallback, must give the same
labels, confidences, centroids and scores on the real sample, synthetic scans with clusters at the
range's faces, lattice scans (ties in every distance), empty, one-point and all-out-of-range scans,
and scans segmented from several threads at once. The kernels are also checked against plain
brute-force loops.
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

import oracle_postprocess as oracle
from compiled_path import require_compiled_searches
from scan.runtime import cleanup
from scan.runtime import postprocess as pp
from scan.runtime.config import ScanConfig
from scan.runtime.predictor import Predictor, labels_from_outputs

CFG = ScanConfig()
#: Post-processing settings: the defaults, everything kept, strict filters, wide and zero radii.
SETTINGS = {
    "defaults": {},
    "keep-all": dict(min_instance_points=1, instance_min_score=0.0),
    "strict": dict(min_instance_points=60, instance_min_score=0.6, instance_join_radius=0.5),
    "wide": dict(min_instance_points=20, instance_join_radius=30.0, out_of_range_radius=3.0),
    "zero-radii": dict(instance_join_radius=0.0, out_of_range_radius=0.0),
}


@pytest.fixture(params=["compiled", "numpy"])
def backend(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test once with the compiled kernels and once with the numpy fallback."""
    if request.param == "compiled":
        require_compiled_searches()
    else:
        monkeypatch.setattr(cleanup, "_compiled", None)
    return request.param


def test_the_search_path_is_named(backend: str) -> None:
    """``scan-infer --info`` and ``scan-bench`` print this line."""
    assert cleanup.describe_searches().startswith(f"post-processing searches: {backend}")


# ----- the comparison -----------------------------------------------------------------------------


def assert_same_as_oracle(num_points: int, prep, outputs: dict[str, np.ndarray], config: ScanConfig,
                          rows: np.ndarray | None = None, fed: np.ndarray | None = None) -> np.ndarray:
    """labels_from_outputs equals the oracle: labels, confidences, centroids and scores, bit for bit.

    The oracle predates the small-instance rule (``small_instance_points``), so it is off here; the
    rule has its own brute-force tests in test_cleanup.py."""
    config = config.replace(small_instance_points=0)
    got = labels_from_outputs(num_points, prep, outputs, config, rows, fed)
    want, post = oracle.oracle_labels(num_points, prep, outputs, config, rows, fed)
    assert got.labels.dtype == want.dtype and got.labels.tobytes() == want.tobytes()
    kept = prep.in_range if rows is None else rows[prep.in_range]
    assert got.confidence[kept].tobytes() == post.confidence.astype(np.float32).tobytes()
    assert got.centroids.tobytes() == post.centroids.tobytes()
    assert got.centroid_scores.tobytes() == post.scores.tobytes()
    np.testing.assert_array_equal(got.semantic, want & 0xFFFF)
    np.testing.assert_array_equal(got.instance, want >> 16)
    return got.labels


def synthetic_case(seed: int, config: ScanConfig, n: int = 6000, *, lattice: bool = False,
                   v3: bool = True) -> tuple[np.ndarray, SimpleNamespace, dict[str, np.ndarray]]:
    """(fed points float32[n, 4], a pre-processing stand-in, graph outputs): clusters of points
    (objects), many of them at the range's faces and beyond them, on the BEV grid's cells, with
    heat peaks at the clusters. ``lattice``: coordinates on a 0.25 m grid and quantised scores,
    so that distances and scores tie; ``v3``: the graph gives its argmax and probability."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(config.range_min), np.asarray(config.range_max)
    k = 40
    centres = rng.uniform(lo - [2, 2, 1], hi + [2, 2, 1], (k, 3))
    face = rng.integers(0, 6, k)  # put most clusters on a face of the range
    for j in range(k):
        if rng.random() < 0.7:
            axis, side = face[j] % 3, face[j] // 3
            centres[j, axis] = (hi if side else lo)[axis] + rng.normal(0, 0.4)
    sizes = rng.integers(5, 300, k)
    xyz = np.concatenate([rng.normal(c, [1.0, 1.0, 0.4], (s, 3)) for c, s in zip(centres, sizes)]
                         + [rng.uniform(lo - 3, hi + 3, (max(0, n - int(sizes.sum())), 3))])
    if lattice:
        xyz = np.round(xyz * 4) / 4
    pts = np.concatenate([xyz, rng.uniform(0, 1, (xyz.shape[0], 1))], axis=1).astype(np.float32)
    inside = np.ones(pts.shape[0], dtype=bool)
    for a in range(3):
        inside &= (pts[:, a] >= np.float32(lo[a])) & (pts[:, a] < np.float32(hi[a]))
    in_range = np.flatnonzero(inside)
    points_xyz = np.ascontiguousarray(pts[in_range, :3])
    cell = np.floor((points_xyz[:, :2] - lo[:2]) / np.asarray(config.bev_cell)).astype(np.int64)
    cell = np.minimum(cell, np.asarray(config.bev_shape) - 1)
    lin = np.unique(cell[:, 0] * config.bev_shape[1] + cell[:, 1])
    bev = np.stack([np.zeros_like(lin), lin // config.bev_shape[1], lin % config.bev_shape[1]], axis=1)
    heat = rng.random(lin.shape[0]).astype(np.float32)
    if lattice:
        heat = (np.round(heat * 10) / 10).astype(np.float32)
    m, c = points_xyz.shape[0], config.num_classes
    logits = rng.normal(0, 1, (m, c)).astype(np.float32)
    logits[:, :8] += rng.random((m, 1)).astype(np.float32) * 3  # mostly thing classes
    if lattice:
        logits = np.round(logits)
    offsets = rng.normal(0, 0.8, (m, 2)).astype(np.float32)
    outputs = {"semantic_logits": logits, "offsets": offsets, "heatmap": heat}
    if v3:
        arg = logits.argmax(axis=1)
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        outputs.update(semantic_argmax=arg.astype(np.int64),
                       semantic_probability=(1 / e.sum(axis=1)).astype(np.float32))
    prep = SimpleNamespace(in_range=in_range, points_xyz=points_xyz, bev_coords=bev)
    return pts, prep, outputs


# ----- whole scans --------------------------------------------------------------------------------


@pytest.mark.parametrize("setting", list(SETTINGS))
@pytest.mark.parametrize("lattice", [False, True])
def test_synthetic_scans_match_the_oracle(backend: str, setting: str, lattice: bool) -> None:
    config = CFG.replace(**SETTINGS[setting])
    for seed in range(2):
        pts, prep, outputs = synthetic_case(seed + 10 * lattice, config, lattice=lattice, v3=seed == 0)
        labels = assert_same_as_oracle(pts.shape[0], prep, outputs, config, fed=pts)
        assert (labels[prep.in_range] >> 16).any() or setting == "strict"
        assert_same_as_oracle(pts.shape[0], prep, outputs, config)  # no out-of-range fill
        # A scan whose fed points are a subset of a larger one (rows), as the input checks make it.
        rows = np.arange(pts.shape[0], dtype=np.int64) * 2 + 1
        assert_same_as_oracle(2 * pts.shape[0] + 1, prep, outputs, config, rows=rows, fed=pts)


def test_out_of_range_points_take_classes(backend: str) -> None:
    """The corpus exercises the fill: many out-of-range points get a class, some do not."""
    pts, prep, outputs = synthetic_case(3, CFG)
    labels = assert_same_as_oracle(pts.shape[0], prep, outputs, CFG, fed=pts)
    outside = np.setdiff1d(np.arange(pts.shape[0]), prep.in_range)
    got = (labels[outside] & 0xFFFF) > 0
    assert 50 < got.sum() < outside.size


def _case_of(pts: np.ndarray, config: ScanConfig) -> tuple[SimpleNamespace, dict[str, np.ndarray]]:
    """A pre-processing stand-in and outputs (every point a car, one centroid) for a few points."""
    lo, hi = np.asarray(config.range_min, np.float32), np.asarray(config.range_max, np.float32)
    inside = np.all((pts[:, :3] >= lo) & (pts[:, :3] < hi), axis=1)
    in_range = np.flatnonzero(inside)
    m = in_range.size
    logits = np.zeros((m, config.num_classes), np.float32)
    logits[:, 0] = 4.0
    cell = [[0, config.bev_shape[0] // 2, config.bev_shape[1] // 2]] if m else np.zeros((0, 3), np.int64)
    outputs = {"semantic_logits": logits, "offsets": np.zeros((m, 2), np.float32),
               "heatmap": np.full(len(cell), 0.9, np.float32)}
    prep = SimpleNamespace(in_range=in_range, points_xyz=np.ascontiguousarray(pts[in_range, :3]),
                           bev_coords=np.asarray(cell, np.int64).reshape(-1, 3))
    return prep, outputs


@pytest.mark.parametrize("what", ["empty", "one-in", "one-out", "all-out", "non-finite"])
def test_edge_scans_match_the_oracle(backend: str, what: str) -> None:
    config = CFG.replace(min_instance_points=1)
    pts = {"empty": np.zeros((0, 4)), "one-in": [[1.0, 2.0, -1.0, 0.5]], "one-out": [[60.0, 0, 0, 0.5]],
           "all-out": [[60.0, 0, 0, 0.5], [0, 0, 9.0, 0.1], [-49.0, 47.9, 1.4, 0.2]],
           "non-finite": [[np.nan, 0, 0, 0], [np.inf, 0, 0, 0], [48.2, 0, 0, 0], [47.9, 0, 0, 0]]}[what]
    pts = np.asarray(pts, np.float32).reshape(-1, 4)
    prep, outputs = _case_of(pts, config)
    labels = assert_same_as_oracle(pts.shape[0], prep, outputs, config, fed=pts)
    if what == "non-finite":  # the point 0.3 m beyond the face takes the class of the one inside it
        assert labels[2] == labels[3] & 0xFFFF and labels[0] == labels[1] == 0


@pytest.fixture(scope="module")
def real_case(real_scan: np.ndarray) -> tuple:
    """The bundled model's pre-processing and graph outputs on the real sample, computed once."""
    from scan.runtime.inputs import prepare_points
    from scan.runtime.preprocess import preprocess

    predictor = Predictor(threads=2)
    fed, rows, _ = prepare_points(real_scan, predictor.policy, name="sample")
    prep = preprocess(fed, predictor.config)
    return real_scan.shape[0], prep, predictor.run_graph(prep.feeds), predictor.config, rows, fed


def test_real_sample_matches_the_oracle(backend: str, real_case: tuple) -> None:
    """The bundled model on the real sample: its defaults, everything kept, and a v2 graph's outputs."""
    n, prep, outputs, config, rows, fed = real_case
    for setting in ("defaults", "keep-all"):
        labels = assert_same_as_oracle(n, prep, outputs, config.replace(**SETTINGS[setting]), rows, fed)
        assert (labels >> 16).max() > 0
    v2 = {k: v for k, v in outputs.items() if k not in ("semantic_argmax", "semantic_probability")}
    assert_same_as_oracle(n, prep, v2, config, rows, fed)


def test_scans_from_several_threads_match_the_oracle(backend: str, small_scans: list[np.ndarray]) -> None:
    """One Predictor, three scans segmented at once (the kernels release the GIL)."""
    from scan.runtime.inputs import prepare_points
    from scan.runtime.preprocess import preprocess

    predictor = Predictor(threads=1)
    config = predictor.config.replace(small_instance_points=0)  # the oracle predates the rule
    cases = []
    for scan in small_scans:
        fed, rows, _ = prepare_points(scan, predictor.policy, name="synthetic")
        prep = preprocess(fed, predictor.config)
        cases.append((scan.shape[0], prep, predictor.run_graph(prep.feeds), rows, fed))
    wanted = [oracle.oracle_labels(n, prep, out, config, rows, fed)[0]
              for n, prep, out, rows, fed in cases]
    got: dict[int, np.ndarray] = {}

    def run(i: int) -> None:
        for _ in range(3):
            n, prep, out, rows, fed = cases[i]
            got[i] = labels_from_outputs(n, prep, out, config, rows, fed).labels

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(cases))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, want in enumerate(wanted):
        assert got[i].tobytes() == want.tobytes()


# ----- the kernels against brute force -----------------------------------------------------------


def brute_radius_nearest(q: np.ndarray, c: np.ndarray, radius: float) -> np.ndarray:
    """Row of the nearest candidate by float64 (dx² + dy²) + dz², the lowest on ties, within the radius."""
    c = c.astype(np.float64)
    out = np.full(q.shape[0], -1, dtype=np.int64)
    for i, x in enumerate(q.astype(np.float64)):
        e = (c - x) ** 2
        d = (e[:, 0] + e[:, 1]) + e[:, 2]
        j = int(np.argmin(d))
        if d[j] <= radius * radius:
            out[i] = j
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("radius", [0.0, 0.25, 1.0, 7.5])
def test_radius_nearest_is_the_brute_force(backend: str, dtype: type, radius: float) -> None:
    rng = np.random.default_rng(int(radius * 4))
    c = rng.uniform(-6, 6, (500, 3))
    c[:200] = np.round(c[:200] * 2) / 2  # a lattice: equal distances
    c = np.concatenate([c, c[:30]]).astype(dtype)  # duplicates: the lower row wins
    q = np.concatenate([rng.uniform(-9, 9, (400, 3)), np.round(rng.uniform(-7, 7, (200, 3)) * 4) / 4, c[:20] + 0.0])
    np.testing.assert_array_equal(cleanup.radius_nearest(q, c, radius), brute_radius_nearest(q, c, radius))


def test_radius_nearest_skips_the_inside_box_and_odd_inputs(backend: str) -> None:
    rng = np.random.default_rng(5)
    c = rng.uniform(-5, 5, (800, 3)).astype(np.float32)
    q = rng.uniform(-7, 7, (300, 3))
    lo, hi = np.full(3, -3.0, np.float32), np.full(3, 3.0, np.float32)
    inner = np.all((c > lo) & (c < hi), axis=1)
    rows = np.flatnonzero(~inner)
    want = brute_radius_nearest(q, c[rows], 1.5)
    want[want >= 0] = rows[want[want >= 0]]
    np.testing.assert_array_equal(cleanup.radius_nearest(q, c, 1.5, skip=(lo, hi)), want)
    # One candidate, far queries, huge coordinates (one cell), no candidate or query.
    np.testing.assert_array_equal(cleanup.radius_nearest([[0, 0, 0], [1e30, 0, 0]], [[0.5, 0, 0]], 1.0), [0, -1])
    big = np.array([[1e300, 0, 0], [-1e300, 0, 0], [1e300, 1, 0]])
    np.testing.assert_array_equal(cleanup.radius_nearest(big, big, 2.0), [0, 1, 2])
    assert cleanup.radius_nearest(np.zeros((0, 3)), c, 1.0).shape == (0,)
    np.testing.assert_array_equal(cleanup.radius_nearest(q[:3], np.zeros((0, 3)), 1.0), [-1, -1, -1])
    with pytest.raises(ValueError, match="radius"):
        cleanup.radius_nearest(q, c, float("nan"))


@pytest.mark.parametrize("n", [0, 1, 3, 4, 5, 7, 8, 13])
def test_radius_nearest_skip_box_edges(backend: str, n: int) -> None:
    """Candidates on the skip box's faces, just inside and outside, in every lane of a group of
    four and in the tail after the last full group."""
    rng = np.random.default_rng(n)
    lo, hi = np.full(3, -1.0, np.float32), np.full(3, 1.0, np.float32)
    edge = np.float32([-1.0, np.nextafter(np.float32(-1), np.float32(0)), 1.0,
                       np.nextafter(np.float32(1), np.float32(0)), 0.0, 1.5])
    c = rng.choice(edge, (n, 3)).astype(np.float32)
    q = rng.uniform(-2.5, 2.5, (40, 3))
    rows = np.flatnonzero(~np.all((c > lo) & (c < hi), axis=1))
    want = brute_radius_nearest(q, c[rows], 1.2) if rows.size else np.full(q.shape[0], -1)
    want[want >= 0] = rows[want[want >= 0]]
    np.testing.assert_array_equal(cleanup.radius_nearest(q, c, 1.2, skip=(lo, hi)), want)


def test_outside_nearest_in_range_rows_in_any_order(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ascending in-range rows take the gap walk, any others the table of fed rows: the same answer."""
    require_compiled_searches()
    pts, prep, _ = synthetic_case(3, CFG)
    lo, hi = np.asarray(CFG.range_min), np.asarray(CFG.range_max)
    want = cleanup.outside_nearest(pts, prep.in_range, prep.points_xyz, lo, hi, 1.0)
    assert want[0].size > 20
    perm = np.random.default_rng(0).permutation(prep.in_range.shape[0])
    got = cleanup.outside_nearest(pts, prep.in_range[perm], prep.points_xyz[perm], lo, hi, 1.0)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(perm[got[1]], want[1])
    for i in range(1, 6):  # one step out of order (or repeated), at each end and between
        rows = prep.in_range.copy()
        rows[[i, -i]] = rows[[-i, i]] if i % 2 else rows[[i - 1, -i - 1]]
        with monkeypatch.context() as m:
            m.setattr(cleanup, "_compiled", None)
            expect = cleanup.outside_nearest(pts, rows, prep.points_xyz, lo, hi, 1.0)
        for g, w in zip(cleanup.outside_nearest(pts, rows, prep.points_xyz, lo, hi, 1.0), expect):
            np.testing.assert_array_equal(g, w)
    with pytest.raises(ValueError, match="out of bounds"):
        cleanup.outside_nearest(pts, np.array([-1, 2 ** 62]), prep.points_xyz[:2], lo, hi, 1.0)


def test_outside_nearest_matches_the_numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled fill (one pass over the scan) against the numpy one, with NaN and inf points."""
    if not cleanup.compiled_available():
        pytest.skip("the optional scan.runtime._postprocess_c extension is not built")
    pts, prep, _ = synthetic_case(7, CFG, lattice=True)
    pts[::97, 1] = np.nan
    pts[5::89, 2] = np.inf
    lo, hi = np.asarray(CFG.range_min), np.asarray(CFG.range_max)
    for radius in (0.0, 0.5, 1.0, 4.0):
        got = cleanup.outside_nearest(pts, prep.in_range, prep.points_xyz, lo, hi, radius)
        with monkeypatch.context() as m:
            m.setattr(cleanup, "_compiled", None)
            want = cleanup.outside_nearest(pts, prep.in_range, prep.points_xyz, lo, hi, radius)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype == np.int64
            np.testing.assert_array_equal(g, w)
        assert not np.isin(got[0], prep.in_range).any() and (got[0].size > 20 or radius == 0.0)
    with pytest.raises(ValueError, match="out of bounds"):
        cleanup.outside_nearest(pts[:10], np.array([3, 12]), prep.points_xyz[:2], lo, hi, 1.0)


def test_nearest_centroid_is_the_brute_force(backend: str) -> None:
    rng = np.random.default_rng(3)
    for k, p, scale in ((2, 50, 1.0), (40, 3000, 1.0), (300, 2000, 1.0), (5, 10, 1e20), (7, 500, 1.0),
                        (13, 800, 1.0), (9, 30, 1e20), (-6, 400, 1.0)):
        c = (np.round(rng.uniform(-20, 20, (abs(k), 2))) * scale).astype(np.float32)
        if k < 0:  # each centroid three times: equal distances in different lanes of a group of four
            c = np.repeat(c, 3, axis=0)
        q = (np.round(rng.uniform(-25, 25, (p, 2)) * 2) / 2 * scale).astype(np.float32)  # ties, overflow
        with np.errstate(over="ignore"):  # the squares of the 1e20 case overflow to inf: index 0
            got = pp._nearest_centroid(q[:, 0].copy(), q[:, 1].copy(), c)
            np.testing.assert_array_equal(got, pp._nearest_brute(q[:, 0].copy(), q[:, 1].copy(), c))


@pytest.mark.parametrize("min_points,min_score,radius", [(5, 0.0, 0.0), (8, 0.3, 1.5), (30, 0.0, 100.0),
                                                         (60, 0.5, 2.0)])
def test_filter_instances_matches_the_oracle(backend: str, min_points: int, min_score: float, radius: float) -> None:
    rng = np.random.default_rng(min_points)
    n, k = 3000, 60
    xyz = (np.round(rng.uniform(-10, 10, size=(n, 3)) * 2) / 2).astype(np.float32)  # ties
    inst = rng.integers(0, k + 1, n).astype(np.int32)
    inst[inst == 4] = 0
    sem = rng.integers(1, 5, k + 1)[inst]
    scores = np.sort(rng.uniform(0, 1, k).astype(np.float32))[::-1]
    got = cleanup.filter_instances(xyz, sem, inst, scores, min_points=min_points, min_score=min_score,
                                   join_radius=radius)
    want = oracle.filter_instances(xyz, sem, inst, scores, min_points=min_points, min_score=min_score,
                                   join_radius=radius)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.tobytes() == w.tobytes()
