"""The compiled post-processing kernels against numpy, on hand-built inputs.

Oracles: numpy's ``isfinite`` for the finiteness test; the numpy fallback of ``scan_outputs`` (a
take through the id table, then the packing) for the assemble kernel; ``argmax + 1`` and
``flatnonzero`` for the classes kernel; the numpy grouping (shift, nearest centroid, majority
vote) for the grouping kernel; a point-by-point search and the per-class numpy searches
for the join of dropped points; the numpy fallback of
``outside_nearest`` (the shell search) for the out-of-range fill, with the in-range rows in scan
order and shuffled (the kernel's two ways of finding the rows outside them).
"""

from __future__ import annotations

import numpy as np
import pytest
from compiled_path import require_compiled_searches

from scan.runtime import cleanup
from scan.runtime.labels import KITTI_LEARNING_INV_LUT
from scan.runtime.config import ScanConfig
from scan.runtime.postprocess import _assign_instances, _classes, find_centroids, scan_outputs
from scan.runtime.validate import all_finite, check_array


@pytest.fixture(autouse=True)
def _compiled() -> None:
    require_compiled_searches()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_finiteness_test_finds_every_bad_value(dtype):
    info = np.finfo(dtype)
    for n in (0, 1, 4095, 4096, 4097, 10000):
        a = np.linspace(-1.0, 1.0, n, dtype=dtype) * info.max
        assert all_finite(a)
        for bad in (np.nan, np.inf, -np.inf, -np.nan):
            for pos in {0, n // 2, n - 1} if n else ():
                b = a.copy()
                b[pos] = bad
                assert not all_finite(b) and not all_finite(b.reshape(1, -1)), (n, bad, pos)
    edge = np.array([info.max, -info.max, info.tiny, info.tiny / 4, -0.0, 0.0], dtype=dtype)  # largest, subnormal
    assert all_finite(edge)
    with pytest.raises(ValueError, match="1 of 6 values are NaN or infinite"):
        check_array(np.r_[edge[:5], np.inf].astype(dtype), "x", finite=True)
    assert all_finite(np.ones((4, 6), dtype)[:, ::2])  # not contiguous: the numpy test


def _both_paths(monkeypatch, fn, *args):
    """fn(*args) with the compiled kernels, then with the numpy fallback."""
    got = fn(*args)
    monkeypatch.setattr(cleanup, "_compiled", None)
    want = fn(*args)
    monkeypatch.undo()
    return got, want


def test_assemble_with_and_without_the_id_table(monkeypatch):
    rng = np.random.default_rng(3)
    n = 5000
    rows = rng.permutation(n)
    kept, fill = np.sort(rows[:3000]), rows[3000:3400]
    sem = rng.integers(0, 20, kept.size)
    inst = rng.integers(0, 32768, kept.size).astype(np.int32)
    conf = rng.random(kept.size).astype(np.float32)
    fill_cls = rng.integers(0, 20, fill.size)
    for lut in (None, KITTI_LEARNING_INV_LUT):
        got, want = _both_paths(monkeypatch, scan_outputs, n, kept, sem, inst, conf, fill, fill_cls, lut)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype and g.tobytes() == w.tobytes()
    labels = got[0]
    assert np.array_equal(labels[kept] & 0xFFFF, KITTI_LEARNING_INV_LUT[sem])
    assert np.array_equal(labels[fill], KITTI_LEARNING_INV_LUT[fill_cls])
    assert not labels[rows[3400:]].any()
    # Ascending kept and fill points (the predictor's: one pass), fill points at both ends, none kept or filled.
    order = np.argsort(fill)
    ends = np.setdiff1d(np.arange(n), kept)[[0, -1]]
    for k_rows, f_rows, f_cls in ((kept, fill[order], fill_cls[order]), (kept, ends, fill_cls[:2]),
                                  (kept[:0], fill[order], fill_cls[order]), (kept, fill[:0], fill_cls[:0])):
        args = (n, k_rows, sem[:k_rows.size], inst[:k_rows.size], conf[:k_rows.size], f_rows, f_cls)
        for lut in (None, KITTI_LEARNING_INV_LUT):
            got, want = _both_paths(monkeypatch, scan_outputs, *args, lut)
            for g, w in zip(got, want):
                assert g.dtype == w.dtype and g.tobytes() == w.tobytes()
    # A fill point among the kept ones, or repeated: the general path (the later write wins), both alike.
    for f_rows in (np.r_[kept[5], fill[order][1:]], np.r_[fill[order][:3], fill[order][2:]]):
        got, want = _both_paths(monkeypatch, scan_outputs, n, kept, sem, inst, conf, f_rows,
                                np.resize(fill_cls, f_rows.size), None)
        for g, w in zip(got, want):
            assert g.tobytes() == w.tobytes()
    with pytest.raises(ValueError, match="outside the id table"):
        scan_outputs(n, kept, np.full(kept.size, 20), inst, conf, fill, fill_cls, KITTI_LEARNING_INV_LUT)
    with pytest.raises(ValueError, match="outside the id table"):
        scan_outputs(n, kept, sem, inst, conf, np.sort(fill), np.full(fill.size, 20), KITTI_LEARNING_INV_LUT)
    with pytest.raises(ValueError, match="out of bounds"):
        scan_outputs(n, np.r_[kept[:-1], n], sem, inst, conf, fill, fill_cls)


def test_out_of_range_fill_with_ascending_and_shuffled_rows(monkeypatch):
    rng = np.random.default_rng(4)
    lo, hi = np.array([-10.0, -10.0, -2.0]), np.array([10.0, 10.0, 1.0])
    fed = np.c_[rng.uniform(-13, 13, (20000, 2)), rng.uniform(-3.5, 2.5, 20000), rng.random(20000)]
    fed[::97, :3] = np.round(fed[::97, :3])  # lattice points: ties in the distances
    fed[5::501, 1] = np.nan
    fed = fed.astype(np.float32)
    inside = np.flatnonzero(((fed[:, :3] >= lo) & (fed[:, :3] <= hi)).all(axis=1))
    filled = 0
    for rows in (inside, rng.permutation(inside), inside[:0]):
        points = fed[rows, :3]
        for radius in (0.0, 0.4, 1.0, 3.0):
            got, want = _both_paths(monkeypatch, cleanup.outside_nearest, fed, rows, points, lo, hi, radius)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), (rows.size, radius)
            filled = max(filled, got[0].size)
    assert filled > 1000  # the wider radii reach many outside points
    with pytest.raises(ValueError, match="out of bounds"):
        cleanup.outside_nearest(fed, np.r_[inside, fed.shape[0]], fed[np.r_[inside, 0], :3], lo, hi, 1.0)


@pytest.mark.parametrize("seed", range(4))
def test_grouping_matches_numpy(monkeypatch, seed):
    """Lattice points and offsets (equal distances), few classes (equal votes), unused centroids."""
    rng = np.random.default_rng(seed)
    n, k, c = 3000, int(rng.integers(1, 40)), 19
    xyz = (rng.integers(-40, 40, (n, 3)) * 0.5).astype(np.float32)
    offs = (rng.integers(-4, 5, (n, 2)) * 0.5).astype(np.float32)
    centroids = (rng.integers(-40, 40, (k, 2)) * 0.5).astype(np.float32)
    semantic = rng.integers(1, 4 if seed % 2 else c + 1, n).astype(np.int64)
    things = np.sort(rng.choice(n, int(rng.integers(0, n)), replace=False)).astype(np.int64)
    sem_c, sem_n = semantic.copy(), semantic.copy()
    got = _assign_instances(xyz, offs, sem_c, things, centroids, c)
    monkeypatch.setattr(cleanup, "_compiled", None)
    want = _assign_instances(xyz, offs, sem_n, things, centroids, c)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and np.array_equal(g, w)
    assert np.array_equal(sem_c, sem_n)
    monkeypatch.undo()
    bad = offs.copy()
    bad[things[:1], 1] = np.nan
    for _ in range(2):  # compiled, then numpy: the same error, nothing written
        before = sem_c.copy()
        if things.size:
            with pytest.raises(ValueError, match="offsets contain NaN or infinite values at thing points"):
                _assign_instances(xyz, bad, sem_c, things, centroids, c)
            assert np.array_equal(sem_c, before)
        monkeypatch.setattr(cleanup, "_compiled", None)


def test_classes_and_thing_rows(monkeypatch):
    rng = np.random.default_rng(6)
    argmax = rng.integers(0, 19, 10000)
    for things in (np.arange(1, 9), np.array([], np.int64), np.arange(1, 20)):
        got, want = _both_paths(monkeypatch, _classes, argmax, things, 19)
        assert all(g.dtype == w.dtype == np.int64 and np.array_equal(g, w) for g, w in zip(got, want))
        assert np.array_equal(got[1], np.flatnonzero(np.isin(argmax + 1, things)))
    for bad in (19, -1):
        with pytest.raises(ValueError, match=r"semantic_argmax must lie in 0..18 .* got \[-?\d+, \d+\]"):
            _classes(np.r_[argmax, bad], np.arange(1, 9), 19)


def _join_brute(xyz, semantic, instance, drop, kept, radius):
    """Point by point: the instance of the nearest kept point of the same class within the radius
    (float64 (dx² + dy²) + dz², the lowest row on ties: argmin's first), else 0."""
    out = np.zeros(drop.size, dtype=np.int32)
    p = xyz.astype(np.float64)
    for i, d in enumerate(drop):
        same = kept[semantic[kept] == semantic[d]]
        if same.size == 0:
            continue
        e = p[same] - p[d]
        d2 = (e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1]) + e[:, 2] * e[:, 2]
        j = int(np.argmin(d2))
        if d2[j] <= radius * radius:
            out[i] = instance[same[j]]
    return out


@pytest.mark.parametrize("seed", range(3))
def test_join_of_dropped_points_one_search_for_all_classes(monkeypatch, seed):
    rng = np.random.default_rng(seed)
    n = 1500
    # A coarse lattice: many equal distances, so the lowest-row rule decides.
    xyz = (rng.integers(-8, 8, (n, 3)) * 0.5).astype(np.float32) if seed == 0 else \
        rng.normal(0, 3, (n, 3)).astype(np.float32)
    semantic = rng.integers(1, 6, n).astype(np.int64)
    instance = rng.integers(1, 40, n).astype(np.int32)
    rows = rng.permutation(n)
    drop, kept = np.sort(rows[:300]), np.sort(rows[300:700])
    semantic[drop[:20]] = 9  # a class with no kept point
    for radius in (0.0, 0.5, 2.0, 50.0):
        got, want = _both_paths(monkeypatch, cleanup._join_targets, xyz, semantic, instance, drop, kept, radius)
        assert got.dtype == want.dtype == np.int32
        assert np.array_equal(got, want), radius
        assert np.array_equal(got, _join_brute(xyz, semantic, instance, drop, kept, radius)), radius
    empty = np.zeros(0, np.int64)
    for d, k in ((empty, kept), (drop, empty)):
        got, want = _both_paths(monkeypatch, cleanup._join_targets, xyz, semantic, instance, d, k, 2.0)
        assert np.array_equal(got, want) and not got.any()
    with pytest.raises(ValueError, match="out of bounds"):
        cleanup.compiled_kernels().join_nearest(xyz, np.array([n]), kept, semantic, 2.0, np.empty(1, np.int64))


def _centroids_both(monkeypatch, heat, coords, config, **kw):
    got = find_centroids(heat, coords, config, **kw)
    monkeypatch.setattr(cleanup, "_compiled", None)
    want = find_centroids(heat, coords, config, **kw)
    monkeypatch.undo()
    return got, want


@pytest.mark.parametrize("seed", range(3))
def test_centroid_cells_and_nms_match_numpy(monkeypatch, seed):
    rng = np.random.default_rng(seed)
    config = ScanConfig()
    w, h = config.bev_shape
    edges = np.r_[np.arange(40), w * h - 1 - np.arange(40), np.arange(0, w * h, h)]  # corners, edges
    cells = rng.permutation(np.unique(np.r_[rng.choice(w * h, size=4000, replace=False), edges]))
    m = cells.size
    coords = np.stack([cells // h, cells % h], axis=1)
    heat = rng.choice(np.float32([0.05, 0.1, 0.3, 0.5, 0.9]), m) if seed == 0 else rng.random(m, dtype=np.float32)
    for kernel in (1, 3, 5, 9, 11):
        for threshold in (0.1, 0.45):
            (c1, s1), (c2, s2) = _centroids_both(monkeypatch, heat, coords, config, kernel=kernel,
                                                 threshold=threshold, top_k=32767)
            assert c1.tobytes() == c2.tobytes() and s1.tobytes() == s2.tobytes(), (kernel, threshold)
            assert s1.size > 0
    strided = np.repeat(heat, 2)[::2]
    (c1, _), (c2, _) = _centroids_both(monkeypatch, strided, coords, config)
    assert c1.tobytes() == c2.tobytes()
    # The cells as a column slice of the pre-processing's (batch, ix, iy) rows, read in place.
    sliced = np.concatenate([np.zeros((m, 1), np.int64), coords], axis=1)[:, 1:]
    (c3, s3), (c4, s4) = _centroids_both(monkeypatch, heat, sliced, config)
    assert c3.tobytes() == c4.tobytes() == _centroids_both(monkeypatch, heat, coords, config)[0][0].tobytes()


def test_bad_heatmap_cells_give_the_same_errors(monkeypatch):
    config = ScanConfig()
    w, h = config.bev_shape
    coords = np.array([[0, 0], [3, 4], [w - 1, h - 1]])
    heat = np.float32([0.5, 0.6, 0.7])
    cases = [(np.array([[0, 0], [3, h], [1, 1]]), heat, "must lie on the"),
             (np.array([[0, 0], [-1, 4], [1, 1]]), heat, "must lie on the"),
             (np.array([[0, 0], [2 ** 62, 4], [1, -2 ** 63]]), heat, "must lie on the"),
             (np.array([[0, 0], [3, 4], [3, 4]]), heat, "lists cell"),
             (np.array([[0, 0], [3, 4], [3, 4]]), np.float32([0.5, np.nan, 0.7]), "NaN"),
             (coords, np.float32([0.5, np.inf, 0.7]), "infinite")]
    for c, hm, match in cases:
        texts = []
        for compiled in (True, False):
            with monkeypatch.context() as mp:
                if not compiled:
                    mp.setattr(cleanup, "_compiled", None)
                with pytest.raises(ValueError, match=match) as err:
                    find_centroids(hm, c, config)
            texts.append(str(err.value))
        assert texts[0] == texts[1]
