"""Tests of runtime/postprocess.py against a plain-Python brute force and hand-worked examples."""

from __future__ import annotations

import numpy as np
import pytest

from scan.runtime import postprocess as pp
from scan.runtime.config import ScanConfig
from scan.runtime.labels import map_learning_to_raw
from scan.runtime.postprocess import (PanopticOutput, assemble_labels, find_centroids,
                                      postprocess)

#: The grouping step alone: no instance is dropped afterwards (tests/test_cleanup.py tests that).
_KEEP_ALL = dict(min_instance_points=1, instance_min_score=0.0, small_instance_points=0)
PAPER = ScanConfig(**_KEEP_ALL)
#: An 8 m x 8 m range: a 10 x 10 BEV grid of 0.8 m cells, so random cells crowd their windows.
TINY = ScanConfig(range_min=(-4.0, -4.0, -3.0), range_max=(4.0, 4.0, 1.5), **_KEEP_ALL)
C = PAPER.num_classes  # 19
CAR, BICYCLE, TRUCK, PERSON, ROAD = 1, 2, 4, 6, 9


# ----- the oracle: loops over cells and points, sharing no code with the module ------------------


def oracle_centroids(heat, coords, cfg, top_k, threshold, kernel):
    """Brute-force max-pool NMS. Returns (list of (x, y) float32 pairs, list of float32 scores)."""
    h = cfg.bev_shape[1]
    cells = {}
    for (ix, iy), s in zip(coords.tolist(), heat.tolist()):
        cells[(ix, iy)] = np.float32(s)
    r = kernel // 2
    kept = []
    for (ix, iy), s in cells.items():
        window = [cells[(jx, jy)]
                  for jx in range(ix - r, ix + r + 1) for jy in range(iy - r, iy + r + 1)
                  if (jx, jy) in cells]
        if s == max(window) and s > np.float32(threshold):
            kept.append((ix, iy, s))
    kept.sort(key=lambda t: (-t[2], t[0] * h + t[1]))
    kept = kept[:top_k]
    cents = [(np.float32(cfg.range_min[0] + (ix + 0.5) * cfg.bev_cell[0]),
              np.float32(cfg.range_min[1] + (iy + 0.5) * cfg.bev_cell[1])) for ix, iy, _ in kept]
    return cents, [s for _, _, s in kept]


def oracle_nearest(px, py, cents):
    """Index of the nearest centroid by float32 squared distance, the first one on ties."""
    best, arg = None, -1
    for j, (cx, cy) in enumerate(cents):
        dx = px - cx
        dy = py - cy
        d = dx * dx + dy * dy
        if best is None or d < best:
            best, arg = d, j
    return arg


def oracle_postprocess(xyz, logits, offsets, heat, coords, cfg, top_k, threshold, kernel):
    """Brute-force post-processing. Returns (semantic list, instance list, centroids, scores)."""
    n = xyz.shape[0]
    things = set(cfg.thing_classes)
    semantic = []
    for i in range(n):
        row = logits[i].tolist()
        best = 0
        for j in range(1, len(row)):
            if row[j] > row[best]:
                best = j
        semantic.append(best + 1)
    cents, scores = oracle_centroids(heat, coords, cfg, top_k, threshold, kernel)
    assign = {}
    if cents:
        for i in range(n):
            if semantic[i] in things:
                px = np.float32(xyz[i, 0]) + np.float32(offsets[i, 0])
                py = np.float32(xyz[i, 1]) + np.float32(offsets[i, 1])
                assign[i] = oracle_nearest(px, py, cents)
    used = sorted(set(assign.values()))
    new_id = {old: k + 1 for k, old in enumerate(used)}
    instance = [0] * n
    members = {}
    for i, j in assign.items():
        instance[i] = new_id[j]
        members.setdefault(j, []).append(i)
    out_sem = list(semantic)
    for _j, pts in members.items():
        count = {}
        for i in pts:
            count[semantic[i]] = count.get(semantic[i], 0) + 1
        top = max(count.values())
        winner = min(cls for cls, v in count.items() if v == top)
        for i in pts:
            out_sem[i] = winner
    return (out_sem, instance, [cents[j] for j in used], [scores[j] for j in used])


# ----- random cases -----------------------------------------------------------------------------


def random_case(rng, cfg, *, quantised):
    """A small scan: up to 60 points near up to 40 occupied cells; quantised values make ties."""
    w, h = cfg.bev_shape
    m = int(rng.integers(0, min(40, w * h) + 1))
    lin = rng.choice(w * h, size=m, replace=False)
    coords = np.stack([lin // h, lin % h], axis=1).astype(np.int64)
    if quantised:
        heat = (rng.integers(0, 6, m) / 5.0).astype(np.float32)  # plateaus and equal scores
    else:
        heat = rng.random(m, dtype=np.float32)
    n = int(rng.integers(0, 61))
    lo = np.array(cfg.range_min[:2])
    span = np.array(cfg.bev_shape) * np.array(cfg.bev_cell)
    if quantised:
        # On a 0.4 m lattice with 0.4 m-multiple offsets, points fall exactly midway between cell
        # centres (0.8 m apart) and exercise the distance ties.
        xy = lo + 0.4 * rng.integers(0, int(span[0] / 0.4) + 1, (n, 2))
        off = 0.4 * rng.integers(-3, 4, (n, 2))
        logits = rng.integers(0, 3, (n, C)).astype(np.float32)  # equal logits: ties
    else:
        xy = lo + span * rng.random((n, 2))
        off = rng.normal(0.0, 1.0, (n, 2))
        logits = rng.normal(0.0, 1.0, (n, C)).astype(np.float32)
    # Favour thing classes so that most cases have instances.
    logits[:, :8] += rng.random((n, 1)).astype(np.float32) * 2
    xyz = np.concatenate([xy, rng.uniform(-2, 1, (n, 1))], axis=1).astype(np.float32)
    return xyz, logits, off.astype(np.float32), heat, coords


def check_against_oracle(xyz, logits, off, heat, coords, cfg, top_k, threshold, kernel):
    out = postprocess(xyz, logits, off, heat, coords, cfg, top_k=top_k, threshold=threshold,
                      kernel=kernel)
    sem, inst, cents, scores = oracle_postprocess(xyz, logits, off, heat, coords, cfg, top_k,
                                                  threshold, kernel)
    assert out.semantic.dtype == np.int64 and out.instance.dtype == np.int32
    assert out.centroids.dtype == np.float32 and out.scores.dtype == np.float32
    np.testing.assert_array_equal(out.semantic, np.array(sem, dtype=np.int64))
    np.testing.assert_array_equal(out.instance, np.array(inst, dtype=np.int32))
    np.testing.assert_array_equal(out.centroids, np.array(cents, dtype=np.float32).reshape(-1, 2))
    np.testing.assert_array_equal(out.scores, np.array(scores, dtype=np.float32))
    return out


@pytest.mark.parametrize("cfg", [TINY, PAPER], ids=["tiny", "paper"])
@pytest.mark.parametrize("quantised", [False, True], ids=["continuous", "quantised"])
def test_find_centroids_matches_oracle(cfg, quantised):
    rng = np.random.default_rng(7 + quantised)
    for _ in range(150):
        _, _, _, heat, coords = random_case(rng, cfg, quantised=quantised)
        top_k = int(rng.integers(0, 12))
        threshold = float(rng.choice([0.0, 0.1, 0.4, -1.0]))
        kernel = int(rng.choice([1, 3, 5]))
        cents, scores = find_centroids(heat, coords, cfg, top_k=top_k, threshold=threshold,
                                       kernel=kernel)
        want_c, want_s = oracle_centroids(heat, coords, cfg, top_k, threshold, kernel)
        np.testing.assert_array_equal(cents, np.array(want_c, dtype=np.float32).reshape(-1, 2))
        np.testing.assert_array_equal(scores, np.array(want_s, dtype=np.float32))


@pytest.mark.parametrize("grid_always", [False, True], ids=["default", "candidate-grid"])
@pytest.mark.parametrize("quantised", [False, True], ids=["continuous", "quantised"])
def test_postprocess_matches_oracle(quantised, grid_always, monkeypatch):
    if grid_always:  # small cases would use the brute force; force the candidate grid too
        monkeypatch.setattr(pp, "_GRID_MIN_PAIRS", 0)
    rng = np.random.default_rng(11 + 2 * quantised + grid_always)
    seen_instances = 0
    for _ in range(250):
        case = random_case(rng, TINY, quantised=quantised)
        top_k = int(rng.integers(1, 10))
        out = check_against_oracle(*case, TINY, top_k, float(rng.choice([0.0, 0.1, 0.3])),
                                   int(rng.choice([1, 3])))
        seen_instances += out.scores.shape[0]
    assert seen_instances > 200  # the cases did exercise the assignment


def test_postprocess_matches_oracle_with_config_defaults():
    rng = np.random.default_rng(3)
    for _ in range(40):
        xyz, logits, off, heat, coords = random_case(rng, PAPER, quantised=False)
        out = postprocess(xyz, logits, off, heat, coords, PAPER)
        sem, inst, cents, scores = oracle_postprocess(xyz, logits, off, heat, coords, PAPER,
                                                      PAPER.top_k, PAPER.score_threshold,
                                                      PAPER.nms_kernel)
        np.testing.assert_array_equal(out.semantic, sem)
        np.testing.assert_array_equal(out.instance, inst)
        np.testing.assert_array_equal(out.scores, np.array(scores, dtype=np.float32))


def test_cell_order_of_the_input_does_not_matter():
    rng = np.random.default_rng(5)
    for _ in range(30):
        xyz, logits, off, heat, coords = random_case(rng, TINY, quantised=True)
        a = postprocess(xyz, logits, off, heat, coords, TINY, top_k=6, threshold=0.0)
        perm = rng.permutation(heat.shape[0])
        b = postprocess(xyz, logits, off, heat[perm], coords[perm], TINY, top_k=6, threshold=0.0)
        for f in ("semantic", "instance", "centroids", "scores"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


# ----- the nearest-centroid search (candidate grid) at sizes where it is used --------------------


def full_matrix_nearest(qx, qy, c):
    """Test-local reference: the whole P x K float32 distance matrix, first minimum."""
    d = (qx[:, None] - c[None, :, 0]) ** 2 + (qy[:, None] - c[None, :, 1]) ** 2
    return d.argmin(axis=1)


def _f32(*a):
    return [np.ascontiguousarray(x, dtype=np.float32) for x in a]


LAYOUTS = ["uniform", "clustered", "lattice", "one-spot", "ring", "line", "bisector", "far-away"]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_nearest_centroid_equals_full_matrix(layout):
    rng = np.random.default_rng(LAYOUTS.index(layout))
    p, k = 6000, 100
    if layout == "uniform":
        c = rng.uniform(-48, 48, (k, 2))
        q = rng.uniform(-50, 50, (p, 2))
    elif layout == "clustered":
        c = rng.uniform(-40, 40, (k, 2))
        q = c[rng.integers(0, 20, p)] + rng.normal(0, 0.4, (p, 2))
    elif layout == "lattice":  # exact ties everywhere: midpoints of a 0.8 m lattice
        c = 0.8 * rng.integers(-10, 10, (k, 2)) + 0.4
        q = 0.4 * rng.integers(-22, 22, (p, 2))
    elif layout == "one-spot":
        c = rng.uniform(-5, 5, (k, 2))
        q = np.full((p, 2), 1.25)
    elif layout == "ring":  # every centroid equally near the centre: nothing can be pruned
        t = np.linspace(0, 2 * np.pi, k, endpoint=False)
        c = 10 * np.stack([np.cos(t), np.sin(t)], axis=1)
        q = rng.normal(0, 0.5, (p, 2))
    elif layout == "line":  # a degenerate bounding box (zero height)
        c = rng.uniform(-20, 20, (k, 2))
        q = np.stack([rng.uniform(-30, 30, p), np.full(p, 3.0)], axis=1)
    elif layout == "bisector":  # a tiny cloud across the bisector of two distant centroids: its
        # cells are far smaller than their distances, so the candidate bounds are nearly equal
        t = rng.uniform(0, 2 * np.pi, k - 2)
        far = rng.uniform(300, 400, (k - 2, 1)) * np.stack([np.cos(t), np.sin(t)], axis=1)
        c = np.concatenate([[[-100.0, 0.0], [100.0, 0.0]], far])
        q = rng.uniform(-0.05, 0.05, (p, 2))
    else:  # far-away: beyond the grid's coordinate limit, the brute force takes over
        c = rng.uniform(-48, 48, (k, 2))
        q = rng.uniform(-1, 1, (p, 2)) * 1e17
    qx, qy, c = _f32(q[:, 0], q[:, 1], c)
    assert p * k >= pp._GRID_MIN_PAIRS
    got = pp._nearest_centroid(qx, qy, c)
    np.testing.assert_array_equal(got, full_matrix_nearest(qx, qy, c))
    np.testing.assert_array_equal(pp._nearest_brute(qx, qy, c), full_matrix_nearest(qx, qy, c))


def test_candidate_grid_prunes_on_spread_centroids():
    """The grid is not silently falling back: it keeps few candidates per cell."""
    rng = np.random.default_rng(0)
    qx, qy, c = _f32(rng.uniform(-48, 48, 5000), rng.uniform(-48, 48, 5000),
                     rng.uniform(-48, 48, (100, 2)))
    grid = pp._candidate_grid(qx, qy, c)
    assert grid is not None
    _, counts, table = grid
    assert table.shape[0] <= 20 and counts.min() >= 1


# ----- hand-worked examples ---------------------------------------------------------------------


def cell_centre(ix, iy, cfg=PAPER):
    return (cfg.range_min[0] + (ix + 0.5) * 0.8, cfg.range_min[1] + (iy + 0.5) * 0.8)


def heat_of(cells):
    """cells: {(ix, iy): score} -> (heatmap, bev_coords)."""
    coords = np.array(list(cells), dtype=np.int64).reshape(-1, 2)
    return np.array(list(cells.values()), dtype=np.float32), coords


def test_two_peaks_in_one_window_keep_only_the_higher():
    # B (6, 5) sits in the windows of A and C; C (7, 5) does not see A (two cells apart), so C is
    # kept although B, between them, is suppressed: max-pool NMS is not transitive.
    heat, coords = heat_of({(5, 5): 0.9, (6, 5): 0.8, (7, 5): 0.85, (20, 20): 0.3})
    cents, scores = find_centroids(heat, coords, PAPER)
    np.testing.assert_allclose(scores, [0.9, 0.85, 0.3], rtol=0, atol=1e-7)
    np.testing.assert_allclose(cents, [cell_centre(5, 5), cell_centre(7, 5), cell_centre(20, 20)],
                               atol=1e-5)
    np.testing.assert_allclose(cents[0], [-43.6, -43.6], atol=1e-5)
    # Diagonal neighbours are in the 3 x 3 window too.
    heat, coords = heat_of({(5, 5): 0.9, (6, 6): 0.8})
    assert find_centroids(heat, coords, PAPER)[1].tolist() == [np.float32(0.9)]
    # A 1 x 1 kernel suppresses nothing.
    heat, coords = heat_of({(5, 5): 0.9, (6, 6): 0.8})
    assert len(find_centroids(heat, coords, PAPER, kernel=1)[1]) == 2


def test_plateau_keeps_every_equal_local_maximum():
    # Both cells are unchanged by the pooling (each equals its window max): both are kept, in cell
    # order. A lower neighbour of the plateau is suppressed.
    heat, coords = heat_of({(5, 6): 0.5, (5, 5): 0.5, (6, 5): 0.2})
    cents, scores = find_centroids(heat, coords, PAPER)
    np.testing.assert_array_equal(scores, np.float32([0.5, 0.5]))
    np.testing.assert_allclose(cents, [cell_centre(5, 5), cell_centre(5, 6)], atol=1e-5)


def test_unoccupied_cells_are_absent_not_zero():
    # Raw (negative) scores: an isolated cell is a local maximum of the occupied cells; an empty
    # neighbour counted as 0 would have suppressed it.
    heat, coords = heat_of({(3, 3): -0.5, (10, 10): -0.7, (11, 10): -0.2})
    cents, scores = find_centroids(heat, coords, PAPER, threshold=-1.0)
    np.testing.assert_array_equal(scores, np.float32([-0.2, -0.5]))


def test_threshold_is_strict():
    heat, coords = heat_of({(1, 1): 0.1, (5, 5): 0.11, (9, 9): 0.05})
    assert find_centroids(heat, coords, PAPER)[1].tolist() == [np.float32(0.11)]
    assert find_centroids(heat, coords, PAPER, threshold=0.0)[1].tolist() == \
        [np.float32(0.11), np.float32(0.1), np.float32(0.05)]
    assert find_centroids(heat, coords, PAPER, threshold=0.2)[1].shape == (0,)


def test_top_k_keeps_the_best_and_breaks_ties_by_cell_index():
    heat, coords = heat_of({(40, 2): 0.6, (2, 40): 0.6, (10, 10): 0.9, (20, 20): 0.4,
                            (30, 30): 0.7})
    cents, scores = find_centroids(heat, coords, PAPER, top_k=3)
    np.testing.assert_array_equal(scores, np.float32([0.9, 0.7, 0.6]))
    np.testing.assert_allclose(cents[2], cell_centre(2, 40), atol=1e-5)  # (2, 40) before (40, 2)
    assert find_centroids(heat, coords, PAPER, top_k=0)[0].shape == (0, 2)


def one_hot(classes, c=C):
    logits = np.zeros((len(classes), c), dtype=np.float32)
    logits[np.arange(len(classes)), np.asarray(classes) - 1] = 5.0
    return logits


def scan_of(points):
    """points: list of (x, y, learning class, offset x, offset y)."""
    a = np.array(points, dtype=np.float64).reshape(-1, 5)
    xyz = np.concatenate([a[:, :2], np.zeros((len(a), 1))], axis=1).astype(np.float32)
    return xyz, one_hot(a[:, 2].astype(int)), a[:, 3:5].astype(np.float32)


def test_empty_centroid_dropped_and_survivors_renumbered():
    a, b, c = cell_centre(10, 10), cell_centre(30, 30), cell_centre(50, 50)
    heat, coords = heat_of({(10, 10): 0.9, (30, 30): 0.8, (50, 50): 0.7})
    xyz, logits, off = scan_of([
        (a[0] + 0.1, a[1], CAR, 0, 0),
        (c[0] - 2.0, c[1], CAR, 2.0, 0.1),   # far from C, shifted onto it by its offset
        (c[0], c[1] + 0.2, CAR, 0, 0),
        (b[0], b[1], ROAD, 0, 0),            # stuff on top of B: B stays empty
    ])
    out = postprocess(xyz, logits, off, heat, coords, PAPER)
    assert isinstance(out, PanopticOutput)
    assert out.instance.tolist() == [1, 2, 2, 0]
    np.testing.assert_allclose(out.centroids, [a, c], atol=1e-5)
    np.testing.assert_array_equal(out.scores, np.float32([0.9, 0.7]))
    assert out.semantic.tolist() == [CAR, CAR, CAR, ROAD]


def test_majority_vote_relabels_outliers_lower_id_on_ties():
    a, b = cell_centre(10, 10), cell_centre(30, 30)
    heat, coords = heat_of({(10, 10): 0.9, (30, 30): 0.8})
    xyz, logits, off = scan_of([
        (a[0], a[1], CAR, 0, 0), (a[0], a[1], CAR, 0, 0), (a[0], a[1], TRUCK, 0, 0),
        (b[0], b[1], PERSON, 0, 0), (b[0], b[1], BICYCLE, 0, 0),
    ])
    out = postprocess(xyz, logits, off, heat, coords, PAPER)
    assert out.instance.tolist() == [1, 1, 1, 2, 2]
    assert out.semantic.tolist() == [CAR, CAR, CAR, BICYCLE, BICYCLE]


def test_distance_tie_goes_to_the_higher_score_centroid():
    a, b = cell_centre(10, 10), cell_centre(12, 10)
    heat, coords = heat_of({(10, 10): 0.6, (12, 10): 0.9})
    xyz, logits, off = scan_of([((a[0] + b[0]) / 2, a[1], CAR, 0, 0),
                                (a[0], a[1], CAR, 0, 0)])
    out = postprocess(xyz, logits, off, heat, coords, PAPER)
    assert out.instance.tolist() == [1, 2]  # row 0 is B (0.9): the midpoint goes to it


def test_stuff_points_and_no_centroid_get_instance_zero():
    a = cell_centre(10, 10)
    heat, coords = heat_of({(10, 10): 0.9})
    xyz, logits, off = scan_of([(a[0], a[1], ROAD, 0, 0), (a[0], a[1], 15, 0, 0),
                                (a[0], a[1], TRUCK, 0, 0)])
    out = postprocess(xyz, logits, off, heat, coords, PAPER)
    assert out.instance.tolist() == [0, 0, 1]
    assert out.semantic.tolist() == [ROAD, 15, TRUCK]
    # All scores below the threshold: thing points keep their class, instance 0.
    out = postprocess(xyz, logits, off, heat * 0.1, coords, PAPER)
    assert out.instance.tolist() == [0, 0, 0]
    assert out.semantic.tolist() == [ROAD, 15, TRUCK]
    assert out.centroids.shape == (0, 2) and out.scores.shape == (0,)


def test_equal_logits_take_the_lower_learning_id():
    logits = np.zeros((2, C), dtype=np.float32)
    logits[0, [3, 10]] = 1.0   # truck (4) and sidewalk (11) tie
    logits[1, [12, 8]] = 2.0   # building (13) and road (9) tie
    z = np.zeros((2, 3), dtype=np.float32)
    heat, coords = heat_of({})
    out = postprocess(z, logits, z[:, :2], heat, coords, PAPER)
    assert out.semantic.tolist() == [4, 9]


def test_many_instances_have_unique_ids_below_32768():
    # Isolated peaks every other cell: 60 x 60 = 3600 centroids, one point on each.
    ix, iy = np.meshgrid(np.arange(0, 120, 2), np.arange(0, 120, 2), indexing="ij")
    coords = np.stack([ix.ravel(), iy.ravel()], axis=1).astype(np.int64)
    rng = np.random.default_rng(1)
    heat = rng.uniform(0.2, 1.0, coords.shape[0]).astype(np.float32)
    xy = np.array(cell_centre(coords[:, 0], coords[:, 1])).T
    xyz = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1).astype(np.float32)
    out = postprocess(xyz, one_hot([CAR] * len(xy)), np.zeros((len(xy), 2), np.float32),
                      heat, coords, PAPER, top_k=5000)
    assert out.scores.shape == (3600,)
    assert sorted(out.instance.tolist()) == list(range(1, 3601))
    assert out.instance.max() < 32768
    np.testing.assert_array_equal(out.scores, np.sort(heat)[::-1])
    # Each point is the only member of its own cell's instance.
    np.testing.assert_allclose(out.centroids[out.instance - 1], xy, atol=1e-5)


def test_top_k_is_validated():
    heat, coords = heat_of({(1, 1): 0.5})
    assert len(find_centroids(heat, coords, PAPER, top_k=32767)[1]) == 1
    for bad in (32768, -1, 2.5, True):
        with pytest.raises(ValueError, match="top_k"):
            find_centroids(heat, coords, PAPER, top_k=bad)
    with pytest.raises(ValueError, match="top_k"):
        find_centroids(heat, coords, PAPER.replace(top_k=40000))
    with pytest.raises(ValueError, match="kernel"):
        find_centroids(heat, coords, PAPER, kernel=2)
    with pytest.raises(ValueError, match="threshold"):
        find_centroids(heat, coords, PAPER, threshold=float("nan"))


def test_empty_inputs():
    heat, coords = heat_of({(5, 5): 0.9})
    e3, e2 = np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32)
    out = postprocess(e3, np.zeros((0, C), np.float32), e2, heat, coords, PAPER)
    assert out.semantic.shape == (0,) and out.instance.shape == (0,)
    assert out.centroids.shape == (0, 2) and out.scores.shape == (0,)
    xyz, logits, off = scan_of([(0, 0, CAR, 0, 0), (1, 1, ROAD, 0, 0)])
    out = postprocess(xyz, logits, off, np.zeros(0, np.float32), np.zeros((0, 2), np.int64), PAPER)
    assert out.semantic.tolist() == [CAR, ROAD] and out.instance.tolist() == [0, 0]
    cents, scores = find_centroids(np.zeros(0, np.float32), np.zeros((0, 2), np.int64), PAPER)
    assert cents.shape == (0, 2) and cents.dtype == np.float32 and scores.shape == (0,)
    assert assemble_labels(0, np.zeros(0, np.int64), np.zeros(0, np.int64),
                           np.zeros(0, np.int32)).shape == (0,)
    assert assemble_labels(3, np.zeros(0, np.int64), np.zeros(0, np.int64),
                           np.zeros(0, np.int32)).tolist() == [0, 0, 0]


def test_deterministic_across_calls():
    rng = np.random.default_rng(9)
    xyz, logits, off, heat, coords = random_case(rng, TINY, quantised=True)
    a = postprocess(xyz, logits, off, heat, coords, TINY, threshold=0.0)
    b = postprocess(xyz.copy(), logits.copy(), off.copy(), heat.copy(), coords.copy(), TINY,
                    threshold=0.0)
    for f in ("semantic", "instance", "centroids", "scores"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))


# ----- input validation -------------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    xyz, logits, off = scan_of([(0, 0, CAR, 0, 0), (1, 1, ROAD, 0, 0)])
    heat, coords = heat_of({(5, 5): 0.9, (6, 9): 0.3})
    with pytest.raises(ValueError, match=r"semantic_logits: expected shape \[2, 19\].*got \[2, 20\]"):
        postprocess(xyz, np.zeros((2, 20), np.float32), off, heat, coords, PAPER)
    with pytest.raises(ValueError, match=r"semantic_logits: expected shape \[2, 19\].*got \[3, 19\]"):
        postprocess(xyz, np.zeros((3, 19), np.float32), off, heat, coords, PAPER)
    with pytest.raises(ValueError, match=r"points_xyz: expected shape \[N, 3\], got \[2, 4\]"):
        postprocess(np.zeros((2, 4), np.float32), logits, off, heat, coords, PAPER)
    with pytest.raises(ValueError, match=r"offsets: expected shape \[2, 2\].*got \[2, 3\]"):
        postprocess(xyz, logits, np.zeros((2, 3), np.float32), heat, coords, PAPER)
    with pytest.raises(ValueError, match=r"bev_coords: expected shape \[2, 2\].*M = len\(heatmap\) = 2.*got \[3, 2\]"):
        postprocess(xyz, logits, off, heat, np.zeros((3, 2), np.int64), PAPER)
    with pytest.raises(ValueError, match=r"heatmap: 1 of 2 values are NaN or infinite"):
        postprocess(xyz, logits, off, np.float32([0.5, np.nan]), coords, PAPER)
    with pytest.raises(ValueError, match=r"120 x 120.*ix in \[5, 120\]"):
        find_centroids(heat, np.array([[5, 5], [120, 9]]), PAPER)
    with pytest.raises(ValueError, match=r"iy in \[-1, 5\]"):
        find_centroids(heat, np.array([[5, 5], [6, -1]]), PAPER)
    with pytest.raises(ValueError, match=r"cell \(ix=5, iy=5\) 2 times"):
        find_centroids(heat, np.array([[5, 5], [5, 5]]), PAPER)
    with pytest.raises(ValueError, match="bev_coords: expected an integer array, got dtype float32"):
        find_centroids(heat, coords.astype(np.float32), PAPER)
    bad = logits.copy()
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="semantic_logits: 1 of 38 values are NaN or infinite"):
        postprocess(xyz, bad, off, heat, coords, PAPER)
    bad_off = off.copy()
    bad_off[0, 0] = np.inf  # point 0 is a car: its shifted position is used
    with pytest.raises(ValueError, match="offsets contain NaN or infinite"):
        postprocess(xyz, logits, bad_off, heat, coords, PAPER)
    with pytest.raises(ValueError, match="thing_classes"):
        postprocess(xyz, logits, off, heat, coords, PAPER.replace(thing_classes=(1, 20)))


# ----- assemble_labels --------------------------------------------------------------------------


def test_assemble_labels_packs_words_and_zeroes_out_of_range():
    in_range = np.array([4, 0, 2], dtype=np.int64)
    sem_raw = map_learning_to_raw(np.array([CAR, ROAD, PERSON]))  # 10, 40, 30
    inst = np.array([3, 0, 32767], dtype=np.int32)
    labels = assemble_labels(6, in_range, sem_raw, inst)
    assert labels.dtype == np.uint32 and labels.shape == (6,)
    assert labels.tolist() == [40, 0, (32767 << 16) | 30, 0, (3 << 16) | 10, 0]
    assert (labels & 0xFFFF).tolist() == [40, 0, 30, 0, 10, 0]
    assert (labels >> 16).tolist() == [0, 0, 32767, 0, 3, 0]


def test_assemble_labels_from_postprocess_output():
    rng = np.random.default_rng(2)
    xyz, logits, off, heat, coords = random_case(rng, TINY, quantised=False)
    while xyz.shape[0] < 5:
        xyz, logits, off, heat, coords = random_case(rng, TINY, quantised=False)
    out = postprocess(xyz, logits, off, heat, coords, TINY, threshold=0.0)
    n_total = xyz.shape[0] + 7
    in_range = np.sort(rng.choice(n_total, xyz.shape[0], replace=False))
    labels = assemble_labels(n_total, in_range, map_learning_to_raw(out.semantic), out.instance)
    outside = np.setdiff1d(np.arange(n_total), in_range)
    assert (labels[outside] == 0).all()
    np.testing.assert_array_equal(labels[in_range] & 0xFFFF, map_learning_to_raw(out.semantic))
    np.testing.assert_array_equal(labels[in_range] >> 16, out.instance)


def test_assemble_labels_validates():
    ok = np.array([0, 1]), np.array([10, 40]), np.array([1, 0])
    with pytest.raises(ValueError, match="below 32768"):
        assemble_labels(3, ok[0], ok[1], np.array([32768, 0]))
    with pytest.raises(ValueError, match="0..2"):
        assemble_labels(3, np.array([0, 3]), ok[1], ok[2])
    with pytest.raises(ValueError, match="more than once"):
        assemble_labels(3, np.array([1, 1]), ok[1], ok[2])
    with pytest.raises(ValueError, match="65535"):
        assemble_labels(3, ok[0], np.array([10, 70000]), ok[2])
    with pytest.raises(ValueError, match="equal lengths.*2, 3 and 2"):
        assemble_labels(3, ok[0], np.array([10, 40, 50]), ok[2])
    with pytest.raises(ValueError, match="flatnonzero"):
        assemble_labels(2, np.array([True, False]), ok[1][:1], ok[2][:1])
    with pytest.raises(ValueError, match="num_points"):
        assemble_labels(-1, ok[0], ok[1], ok[2])
    with pytest.raises(ValueError, match=r"instance: expected shape 1-D, got \[2, 1\]"):
        assemble_labels(3, ok[0], ok[1], ok[2][:, None])
    with pytest.raises(ValueError, match="semantic_raw: expected an integer array, got dtype float64"):
        assemble_labels(3, ok[0], ok[1].astype(float), ok[2])
