"""Instance filtering and the class of out-of-range points (scan.runtime.cleanup), against brute force."""

from __future__ import annotations

import numpy as np
import pytest

from scan.runtime.cleanup import filter_instances, nearest_index
from scan.runtime.config import ScanConfig
from scan.runtime.postprocess import postprocess


def _brute_nearest(q: np.ndarray, p: np.ndarray, max_distance: float = np.inf) -> np.ndarray:
    out = np.full(len(q), -1)
    for i, x in enumerate(q):
        d = ((p - x) ** 2).sum(axis=1)
        j = int(np.argmin(d))  # lowest index on ties
        if d[j] <= max_distance ** 2:
            out[i] = j
    return out


@pytest.mark.parametrize("max_distance", [np.inf, 1.0, 0.3])
def test_nearest_index_is_the_brute_force(max_distance: float) -> None:
    rng = np.random.default_rng(0)
    lo, hi = np.array([-5.0, -5.0, -3.0]), np.array([5.0, 5.0, 1.5])
    inside = rng.uniform(lo, hi, size=(400, 3))
    inside[:50] = np.round(inside[:50])  # coincident points: ties go to the lowest index
    inside = np.concatenate([inside, inside[:20]])
    q = rng.uniform(lo - 12, hi + 12, size=(600, 3))
    out = ~((q >= lo) & (q < hi)).all(axis=1)
    q = np.concatenate([q[out], np.round(q[out][:40])])
    q = q[~((q >= lo) & (q < hi)).all(axis=1)]
    got = nearest_index(q, inside, lo, hi, max_distance=max_distance)
    np.testing.assert_array_equal(got, _brute_nearest(q, inside, max_distance))


def test_nearest_index_empty() -> None:
    lo, hi = np.zeros(3), np.ones(3)
    assert nearest_index(np.zeros((0, 3)), np.zeros((3, 3)), lo, hi).shape == (0,)
    np.testing.assert_array_equal(nearest_index(np.full((2, 3), 2.0), np.zeros((0, 3)), lo, hi), [-1, -1])


def _brute_filter(xyz, sem, inst, scores, min_points, min_score, radius, small=0, small_score=0.0):
    k = len(scores)
    kept = [((inst == i + 1).sum() >= min_points and (inst == i + 1).sum() > 0 and scores[i] >= min_score
             and ((inst == i + 1).sum() >= small or scores[i] >= small_score))
            for i in range(k)]
    new = {0: 0}
    n = 0
    for i in range(k):
        if kept[i]:
            n += 1
            new[i + 1] = n
        else:
            new[i + 1] = 0
    out = np.array([new[int(v)] for v in inst], dtype=np.int32)
    for i in np.flatnonzero((inst > 0) & (out == 0)):
        best, target = np.inf, 0
        for j in np.flatnonzero(out > 0):
            if sem[j] != sem[i] or new[int(inst[j])] == 0:
                continue
            d = ((xyz[j].astype(np.float64) - xyz[i]) ** 2).sum()
            if d < best:
                best, target = d, out[j]
        out[i] = target if best <= radius ** 2 else 0
    return out, np.array(kept)


@pytest.mark.parametrize("min_points,min_score,radius,small,small_score",
                         [(1, 0.0, 0.0, 0, 0.0), (5, 0.0, 0.0, 0, 0.0), (5, 0.5, 0.0, 0, 0.0), (8, 0.3, 1.5, 0, 0.0),
                          (30, 0.0, 100.0, 0, 0.0), (5, 0.2, 1.5, 14, 0.6), (1, 0.0, 0.0, 12, 0.5)])
def test_filter_instances_is_the_brute_force(min_points, min_score, radius, small, small_score) -> None:
    rng = np.random.default_rng(min_points)
    n, k = 300, 25
    xyz = rng.uniform(-10, 10, size=(n, 3)).astype(np.float32)
    inst = rng.integers(0, k + 1, n).astype(np.int32)
    inst[inst == 4] = 0  # an instance with no point
    sem = rng.integers(1, 4, k + 1)[inst]  # one class per instance
    scores = np.sort(rng.uniform(0, 1, k).astype(np.float32))[::-1]
    got, kept = filter_instances(xyz, sem, inst, scores, min_points=min_points, min_score=min_score,
                                 join_radius=radius, small_points=small, small_min_score=small_score)
    want, want_kept = _brute_filter(xyz, sem, inst, scores, min_points, min_score, radius, small, small_score)
    np.testing.assert_array_equal(kept, want_kept)
    np.testing.assert_array_equal(got, want)
    ids = np.unique(got[got > 0])
    np.testing.assert_array_equal(ids, np.arange(1, len(ids) + 1))  # consecutive
    if ids.size:
        assert np.bincount(got)[1:].min() >= min(min_points, 1) and len(ids) == kept.sum()


def test_postprocess_drops_small_instances() -> None:
    """Two cars: 40 points around (0, 0), 3 points at (10, 0); the 3-point one is dropped."""
    cfg = ScanConfig.small().replace(min_instance_points=10)
    rng = np.random.default_rng(1)
    xyz = np.concatenate([rng.normal(0, 0.5, (40, 3)), [[10, 0, 0], [10.2, 0, 0], [10, 0.2, 0]]]).astype(np.float32)
    logits = np.zeros((43, cfg.num_classes), np.float32)
    logits[:, 0] = 5.0  # car
    offsets = np.zeros((43, 2), np.float32)
    w, h = cfg.bev_shape

    def cell(x, y):
        return [int((x - cfg.range_min[0]) / cfg.bev_cell[0]), int((y - cfg.range_min[1]) / cfg.bev_cell[1])]

    coords = np.array([cell(0, 0), cell(10, 0)])
    heat = np.array([0.9, 0.8], np.float32)
    out = postprocess(xyz, logits, offsets, heat, coords, cfg)
    assert set(np.unique(out.instance)) == {0, 1}
    assert (out.instance[:40] == 1).all() and (out.instance[40:] == 0).all()
    assert (out.semantic == 1).all() and out.scores.shape == (1,) and out.centroids.shape == (1, 2)
    joined = postprocess(xyz, logits, offsets, heat, coords, cfg.replace(instance_join_radius=20.0))
    assert (joined.instance == 1).all()
    low = postprocess(xyz, logits, offsets, heat, coords, cfg.replace(min_instance_points=1, instance_min_score=0.85))
    assert (low.instance[:40] == 1).all() and (low.instance[40:] == 0).all()


def test_predictor_and_scan_infer_override_the_minimum(tmp_path, small_scans) -> None:
    """The bundled model's defaults (10 points, score 0.3, 0.5 under 40 points) and their overrides: no object under the
    minimum size in the result, and none at all when the minimum exceeds every instance."""
    from click.testing import CliRunner

    from scan.runtime.cli import main
    from scan.runtime.predictor import Predictor

    default = Predictor(threads=1)
    c = default.config
    assert (c.min_instance_points, c.instance_min_score, c.small_instance_points, c.small_instance_min_score) == \
        (10, 0.3, 40, 0.5)
    objs = default(small_scans[0]).objects()
    assert objs and min(o.num_points for o in objs) >= 10 and min(o.score for o in objs) >= 0.3
    assert all(o.score >= 0.5 for o in objs if o.num_points < 40)
    loose = Predictor(threads=1, min_instance_points=1, instance_min_score=0.0,
                      small_instance_points=0)(small_scans[0]).objects()
    assert len(loose) > len(objs) and min(o.num_points for o in loose) < 10
    assert any(o.score < 0.5 for o in loose if o.num_points < 40)
    with pytest.raises(ValueError, match="instance_min_score"):
        Predictor(instance_min_score=2.0)
    small_scans[0].tofile(tmp_path / "a.bin")
    r = CliRunner().invoke(main, [str(tmp_path / "a.bin"), "-o", str(tmp_path / "out"),
                                  "--min-instance-points", "100000"])
    assert r.exit_code == 0, r.output
    assert (np.fromfile(tmp_path / "out" / "a.label", np.uint32) >> 16).max() == 0
