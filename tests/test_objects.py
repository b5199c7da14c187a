"""Per-point confidence and the objects of a result (runtime/objects.py): boxes of hand-built scenes,
a brute-force angle sweep, and the Predictor's result."""

from __future__ import annotations

import math

import numpy as np
import pytest

from scan.runtime.config import ScanConfig
from scan.runtime.labels import KITTI_CLASS_NAMES, KITTI_RAW_NAMES
from scan.runtime.objects import convex_hull, min_area_rect, objects_from_labels, output_learning_ids
from scan.runtime.postprocess import class_confidence, postprocess

PAPER = ScanConfig(min_instance_points=1, instance_min_score=0.0, small_instance_points=0)  # the grouping step alone
C = PAPER.num_classes


def box_points(cx: float, cy: float, length: float, width: float, yaw: float, *, n: int = 400,
               seed: int = 0) -> np.ndarray:
    """float64[n + 4, 2]: the four corners of the box and n uniform points inside it."""
    rng = np.random.default_rng(seed)
    local = np.concatenate([[[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]],
                            rng.uniform(-0.5, 0.5, (n, 2))]) * [length, width]
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return local @ rot.T + [cx, cy]


def angle_diff(a: float, b: float) -> float:
    """Distance of two box yaws, modulo pi (a box is the same turned by 180 degrees)."""
    d = (a - b) % math.pi
    return min(d, math.pi - d)


@pytest.mark.parametrize("yaw", [0.0, 0.3, 0.6, 1.2, -0.9, math.pi / 2, -1.5])
def test_rotated_box_is_recovered(yaw):
    pts = box_points(10.0, -5.0, 4.2, 1.8, yaw)
    cx, cy, length, width, got = min_area_rect(pts)
    assert (cx, cy) == pytest.approx((10.0, -5.0), abs=1e-9)
    assert (length, width) == pytest.approx((4.2, 1.8), abs=1e-9)
    assert -math.pi / 2 <= got < math.pi / 2
    assert angle_diff(got, yaw) < 1e-9


def test_box_without_its_corners_is_no_larger_than_any_other_orientation():
    """Brute-force oracle: the bounding box at 20,000 angles is never smaller (to the sweep's step)."""
    rng = np.random.default_rng(3)
    for _trial in range(5):
        pts = rng.normal(size=(60, 2)) * rng.uniform(0.5, 3, 2) + rng.uniform(-20, 20, 2)
        cx, cy, length, width, yaw = min_area_rect(pts)
        th = np.linspace(0, math.pi / 2, 20_000, endpoint=False)
        u = np.stack([np.cos(th), np.sin(th)], 1)
        v = np.stack([-np.sin(th), np.cos(th)], 1)
        pu, pv = pts @ u.T, pts @ v.T
        areas = (pu.max(0) - pu.min(0)) * (pv.max(0) - pv.min(0))
        assert length * width <= areas.min() + 1e-9
        assert length * width >= areas.min() * (1 - 1e-3)
        # every point lies inside the returned box
        d = pts - [cx, cy]
        along = d @ [math.cos(yaw), math.sin(yaw)]
        across = d @ [-math.sin(yaw), math.cos(yaw)]
        assert np.abs(along).max() <= length / 2 + 1e-9 and np.abs(across).max() <= width / 2 + 1e-9
        assert length >= width


def test_convex_hull_against_brute_force():
    """A point is a hull vertex iff all other points lie on one side of a line through it: check
    the returned polygon is convex, counter-clockwise, contains every point, and uses input points."""
    rng = np.random.default_rng(5)
    for n in (3, 10, 17, 200, 3000):
        pts = rng.normal(size=(n, 2))
        hull = convex_hull(pts)
        a, b = hull, np.roll(hull, -1, axis=0)
        edge = b - a
        turn = edge[:, 0] * np.roll(edge, -1, 0)[:, 1] - edge[:, 1] * np.roll(edge, -1, 0)[:, 0]
        assert (turn > 0).all()
        side = (edge[None, :, 0] * (pts[:, None, 1] - a[None, :, 1])
                - edge[None, :, 1] * (pts[:, None, 0] - a[None, :, 0]))
        assert (side >= -1e-12).all()
        assert all((np.abs(pts - h).sum(1) == 0).any() for h in hull)
        # extreme points in many directions are hull vertices
        dirs = np.stack([np.cos(np.arange(64) * 0.1), np.sin(np.arange(64) * 0.1)], 1)
        for i in np.unique(np.argmax(pts @ dirs.T, axis=0)):
            assert (np.abs(hull - pts[i]).sum(1) == 0).any()


def test_single_point_and_duplicates():
    assert min_area_rect(np.array([[1.5, -2.0]])) == (1.5, -2.0, 0.0, 0.0, 0.0)
    assert min_area_rect(np.array([[1.5, -2.0]] * 5)) == (1.5, -2.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("yaw", [0.0, 0.4, math.pi / 2, -1.1])
def test_collinear_points_give_a_zero_width_box_along_the_line(yaw):
    t = np.array([-2.0, -0.5, 0.0, 1.0, 3.0, 1.0])
    pts = np.stack([5 + t * math.cos(yaw), 1 + t * math.sin(yaw)], 1)
    cx, cy, length, width, got = min_area_rect(pts)
    assert length == pytest.approx(5.0, abs=1e-9) and width == pytest.approx(0.0, abs=1e-9)
    assert (cx, cy) == pytest.approx((5 + 0.5 * math.cos(yaw), 1 + 0.5 * math.sin(yaw)), abs=1e-9)
    assert angle_diff(got, yaw) < 1e-9


def test_objects_of_a_hand_built_scene():
    car = box_points(8.0, 3.0, 4.0, 1.7, 0.5, n=300, seed=1)
    person = box_points(-2.0, -6.0, 0.6, 0.5, -0.2, n=40, seed=2)
    road = np.random.default_rng(4).uniform(-20, 20, (100, 2))
    xy = np.concatenate([road, car, person])
    z = np.concatenate([np.full(100, -1.7), np.linspace(-1.6, -0.1, len(car)), np.linspace(-1.7, 0.1, len(person))])
    xyz = np.concatenate([xy, z[:, None]], 1).astype(np.float32)
    semantic = np.concatenate([np.full(100, 40), np.full(len(car), 10), np.full(len(person), 30)])
    instance = np.concatenate([np.zeros(100, int), np.full(len(car), 2), np.full(len(person), 1)])
    scores = np.float32([0.8, 0.6])
    objs = objects_from_labels(xyz, semantic, instance, scores, KITTI_RAW_NAMES, output_learning_ids("semantickitti"))
    assert [o.id for o in objs] == [1, 2]
    p, c = objs
    # label ids as the .label holds them (raw: 30 person, 10 car), learning ids as --info prints them (6, 1)
    assert (p.label_id, p.learning_id, p.class_name, p.num_points, p.score) == (30, 6, "person", len(person),
                                                                                  pytest.approx(0.8))
    assert (c.label_id, c.learning_id, c.class_name, c.num_points, c.score) == (10, 1, "car", len(car),
                                                                                  pytest.approx(0.6))
    # float32 coordinates: a few micrometres of rounding
    assert (c.length, c.width) == pytest.approx((4.0, 1.7), abs=1e-5)
    assert angle_diff(c.yaw, 0.5) < 1e-5
    assert c.center == pytest.approx((8.0, 3.0, -0.85), abs=1e-5)
    assert (c.z_min, c.z_max, c.height) == pytest.approx((-1.6, -0.1, 1.5), abs=1e-6)
    assert c.centroid == pytest.approx(tuple(xyz[instance == 2].astype(np.float64).mean(0)), abs=1e-9)
    d = c.to_dict()
    assert d["centroid"] == list(c.centroid) and d["class_name"] == "car"
    assert list(d)[:4] == ["id", "label_id", "learning_id", "class_name"] and "class_id" not in d
    assert (d["label_id"], d["learning_id"]) == (10, 1)
    assert objects_from_labels(xyz, semantic, np.zeros(len(xyz), int), scores, KITTI_RAW_NAMES,
                               output_learning_ids("semantickitti")) == []


def softmax64(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits.astype(np.float64) - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def test_confidence_is_the_softmax_of_the_final_class():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 3, (500, C)).astype(np.float32)
    logits[:5] = 0.0                                   # uniform: 1 / C
    logits[5, 3] = 200.0                               # huge logit: no overflow, p of class 4 = 1
    sem = np.argmax(logits, axis=1) + 1
    sem[6] = (sem[6] % C) + 1                          # a class chosen by the vote, not the argmax
    got = class_confidence(logits, sem)
    want = softmax64(logits)[np.arange(500), sem - 1]
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-30)
    assert got[:5] == pytest.approx(1 / C) and got[5] == 1.0
    # the far-off class of an extreme row: probability 0, no warning or NaN
    assert class_confidence(logits[5:6], np.array([1]))[0] == 0.0


def test_postprocess_confidence_follows_the_majority_vote():
    cell = (10, 10)
    cx = PAPER.range_min[0] + (cell[0] + 0.5) * PAPER.bev_cell[0]
    cy = PAPER.range_min[1] + (cell[1] + 0.5) * PAPER.bev_cell[1]
    xyz = np.float32([[cx, cy, 0], [cx, cy, 0], [cx, cy, 0]])
    logits = np.zeros((3, C), np.float32)
    logits[0, 0] = 2.0   # car
    logits[1, 0] = 2.0   # car
    logits[2, 3] = 1.0   # truck, outvoted: its confidence is that of car
    out = postprocess(xyz, logits, np.zeros((3, 2), np.float32), np.float32([0.9]),
                      np.array([cell]), PAPER)
    assert out.semantic.tolist() == [1, 1, 1]
    np.testing.assert_allclose(out.confidence, softmax64(logits)[:, 0], rtol=1e-6)


def test_predictor_result_confidence_and_objects(predictor, tiny_scans):
    from scan.runtime.preprocess import preprocess

    points = tiny_scans[0].copy()
    points[:7, 0] = 500.0                              # outside the range
    res = predictor(points)
    prep = preprocess(points, predictor.config)
    logits = predictor.run_graph(prep.feeds)["semantic_logits"]
    assert res.confidence.dtype == np.float32 and res.confidence.shape == (points.shape[0],)
    outside = np.setdiff1d(np.arange(points.shape[0]), prep.in_range)
    assert outside.size >= 7 and (res.confidence[outside] == 0).all()
    inside = res.confidence[prep.in_range]
    assert ((inside > 0) & (inside <= 1)).all()
    # the argmax points (the vote may relabel others) carry the top softmax probability
    top = softmax64(logits).max(axis=1)
    from scan.runtime.labels import map_learning_to_raw

    argmax_raw = map_learning_to_raw(np.argmax(logits, axis=1) + 1)
    same = res.semantic[prep.in_range] == argmax_raw
    assert same.mean() > 0.5
    np.testing.assert_allclose(inside[same], top[same], rtol=1e-5)
    objs = res.objects()
    assert objs, "the session model finds no instance in this scan: the loop below would test nothing"
    ids = np.unique(res.instance[res.instance > 0])
    assert [o.id for o in objs] == ids.tolist()
    for o in objs:
        m = res.instance == o.id
        assert o.num_points == int(m.sum())
        assert o.label_id == int(res.semantic[m][0]) and o.class_name == KITTI_RAW_NAMES[o.label_id]
        assert KITTI_CLASS_NAMES[o.learning_id] == o.class_name  # the two ids name one class
        assert o.score == pytest.approx(float(res.centroid_scores[o.id - 1]))
        assert o.centroid == pytest.approx(tuple(points[m, :3].astype(np.float64).mean(0)), abs=1e-4)
        assert o.length >= o.width >= 0 and o.z_min <= o.z_max


def test_postprocess_with_the_graphs_argmax_matches_the_numpy_path():
    """Given the graph's argmax and probability (contract v3), labels equal the numpy path's and the
    confidence equals the float64 softmax, for the vote-changed point too."""
    cell = (10, 10)
    cx = PAPER.range_min[0] + (cell[0] + 0.5) * PAPER.bev_cell[0]
    cy = PAPER.range_min[1] + (cell[1] + 0.5) * PAPER.bev_cell[1]
    rng = np.random.default_rng(3)
    xyz = np.float32([[cx, cy, 0]] * 3 + [[cx + 5, cy, 0]] * 40)
    logits = rng.normal(0, 2, (43, C)).astype(np.float32)
    logits[:3] = 0.0
    logits[0, 0] = logits[1, 0] = 2.0              # car
    logits[2, 3] = 1.0                             # truck, outvoted to car
    logits[3:, 8] += 6.0                           # road: stuff, no instance
    heat, bev = np.float32([0.9]), np.array([cell])
    offs = np.zeros((43, 2), np.float32)
    p64 = softmax64(logits)
    want = postprocess(xyz, logits, offs, heat, bev, PAPER)
    got = postprocess(xyz, logits, offs, heat, bev, PAPER, semantic_argmax=np.argmax(p64, axis=1),
                      semantic_probability=p64.max(axis=1).astype(np.float32))
    np.testing.assert_array_equal(got.semantic, want.semantic)
    np.testing.assert_array_equal(got.instance, want.instance)
    assert got.semantic[:3].tolist() == [1, 1, 1] and got.instance[:3].tolist() == [1, 1, 1]
    np.testing.assert_allclose(got.confidence, p64[np.arange(43), got.semantic - 1], rtol=1e-6)
    assert got.confidence.dtype == np.float32


@pytest.mark.parametrize("argmax, prob, match", [
    (np.zeros(3, np.int64), None, "give both or neither"),
    (None, np.ones(3, np.float32), "give both or neither"),
    (np.array([0, 1, C]), np.ones(3, np.float32), f"0..{C - 1}"),
    (np.array([0, 1, -1]), np.ones(3, np.float32), f"0..{C - 1}"),
    (np.zeros(2, np.int64), np.ones(3, np.float32), "semantic_argmax"),
    (np.zeros(3, np.float32), np.ones(3, np.float32), "semantic_argmax"),
    (np.zeros(3, np.int64), np.float32([1, np.nan, 1]), "semantic_probability"),
])
def test_postprocess_refuses_bad_graph_class_outputs(argmax, prob, match):
    xyz = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match=match):
        postprocess(xyz, np.zeros((3, C), np.float32), np.zeros((3, 2), np.float32), np.float32([0.9]),
                    np.array([[10, 10]]), PAPER, semantic_argmax=argmax, semantic_probability=prob)


def test_output_tables_refuse_an_unknown_dataset() -> None:
    """A class count or a typo is refused, never answered with another dataset's table."""
    from scan.runtime.objects import output_class_names

    for bad in (19, "kitti", None):
        with pytest.raises(ValueError, match="semantickitti"):
            output_class_names(bad)
        with pytest.raises(ValueError, match="semantickitti"):
            output_learning_ids(bad)
