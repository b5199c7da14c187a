"""The tracker (scan.runtime.tracking) on hand-built sequences, and its assignment against oracles."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from scan.runtime.labels import KITTI_RAW_NAMES
from scan.runtime.objects import output_learning_ids
from scan.runtime.predictor import PanopticResult
from scan.runtime.tracking import Tracker, assign, hungarian, read_kitti_poses

CAR, PERSON = 10, 30


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    p = np.eye(4)
    p[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    p[:2, 3] = x, y
    return p


def _to_sensor(world_xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(pose)
    pts = np.c_[world_xy, np.zeros(len(world_xy)), np.ones(len(world_xy))]
    return (pts @ inv.T)[:, :3]


def test_crossing_objects_keep_their_ids() -> None:
    """Two cars pass each other 0.6 m apart at 20 m/s each (2 m a scan), in opposite directions:
    after the pass, the detection nearest to a track's last position is the other car's (1.04 m
    against 2 m), its constant-velocity prediction is its own."""
    tr = Tracker()
    seen = []
    for t in range(11):
        a, b = (2.0 * t, 0.3), (21.0 - 2.0 * t, -0.3)
        seen.append(tr.step(np.array([a, b]), np.array([CAR, CAR])).tolist())
    assert all(s == [1, 2] for s in seen), seen


def test_crossing_a_person_at_the_same_spot_is_class_gated() -> None:
    tr = Tracker()
    ids = [tr.step(np.array([(float(t), 0.0), (10.0, t - 10.0)]), np.array([CAR, PERSON])).tolist()
           for t in range(21)]
    assert all(i == [1, 2] for i in ids), ids


@pytest.mark.parametrize("gap,same", [(2, True), (3, True), (5, False)])
def test_occluded_object_comes_back(gap: int, same: bool) -> None:
    """A car at 5 m/s is unseen for ``gap`` scans; it keeps its id when it is back within
    max_misses (3) scans, near where its velocity put it."""
    tr = Tracker(max_misses=3)
    first = [int(tr.step(np.array([(0.5 * t, 3.0)]), np.array([CAR]))[0]) for t in range(5)]
    for _t in range(5, 5 + gap):
        assert tr.step(np.zeros((0, 2)), np.zeros(0, np.int64)).size == 0
    back = int(tr.step(np.array([(0.5 * (5 + gap), 3.0)]), np.array([CAR]))[0])
    assert first == [1] * 5
    assert (back == 1) is same
    if not same:
        assert back == 2  # a new id, never a reused one


def test_parked_car_passed_at_speed_with_poses() -> None:
    """The sensor drives at 15 m/s (1.5 m a scan) past two cars parked 4 m apart, turning slowly; with
    poses the cars stay put in the world frame: same ids, velocity ~ 0."""
    tr = Tracker()
    parked = np.array([[20.0, 4.0], [24.0, 4.0]])
    for t in range(25):
        pose = _pose(1.5 * t, 0.02 * t * t, 0.01 * t)
        res = tr.step(_to_sensor(parked, pose), np.array([CAR, CAR]), pose=pose, stamp=0.1 * t)
        assert res.tolist() == [1, 2]
    for tid in (1, 2):
        assert np.abs(tr.track(tid).velocity).max() < 1e-6


def test_parked_car_passed_at_speed_without_poses() -> None:
    """Without poses the same cars move at -15 m/s in the sensor frame: the constant-velocity model
    follows them after the first step (whose gate the unknown velocity widens)."""
    tr = Tracker()
    parked = np.array([[20.0, 4.0], [24.0, 4.0]])
    for t in range(25):
        res = tr.step(parked - [1.5 * t, 0.0], np.array([CAR, CAR]))
        assert res.tolist() == [1, 2]
    np.testing.assert_allclose(tr.track(1).velocity, [-15.0, 0.0], atol=1e-6)


def test_a_jump_beyond_the_gate_is_a_new_track_and_ids_stay_unique() -> None:
    tr = Tracker(max_misses=0)
    ids = [int(tr.step(np.array([(10.0 * t, 0.0)]), np.array([CAR]))[0]) for t in range(6)]
    assert ids == [1, 2, 3, 4, 5, 6]  # 10 m a scan: beyond every gate; the old track dies unseen


def test_ids_fit_the_instance_bits_and_restart_at_a_free_one() -> None:
    tr = Tracker(max_misses=5)
    tr._next_id = 32766
    a = tr.step(np.array([(0.0, 0.0), (50.0, 0.0)]), np.array([CAR, CAR]))
    assert a.tolist() == [32766, 32767]
    b = tr.step(np.array([(0.0, 0.0), (50.0, 0.0), (100.0, 0.0)]), np.array([CAR, CAR, CAR]))
    assert b.tolist() == [32766, 32767, 1]
    assert tr.step(np.array([(0.0, 0.0), (50.0, 0.0), (100.0, 0.0), (-50.0, 0.0)]),
                   np.array([CAR] * 4)).tolist() == [32766, 32767, 1, 2]


def _brute_min_cost(c: np.ndarray) -> float:
    r, k = c.shape
    if r <= k:
        return min(sum(c[i, p[i]] for i in range(r)) for p in itertools.permutations(range(k), r))
    return _brute_min_cost(c.T)


@pytest.mark.parametrize("shape", [(1, 1), (3, 3), (4, 6), (6, 4), (5, 5)])
def test_hungarian_is_optimal(shape) -> None:
    rng = np.random.default_rng(shape[0] * 10 + shape[1])
    for _ in range(5):
        c = rng.uniform(0, 10, shape)
        c[rng.uniform(size=shape) < 0.2] = 3.0  # ties
        rows, cols = hungarian(c)
        assert len(rows) == min(shape) and len(set(rows)) == len(rows) and len(set(cols)) == len(cols)
        assert c[rows, cols].sum() == pytest.approx(_brute_min_cost(c))


def test_numpy_and_scipy_assignments_agree() -> None:
    pytest.importorskip("scipy", reason="scipy (the tracking extra) is not installed")
    rng = np.random.default_rng(7)
    for n, m in [(8, 8), (12, 7), (5, 15)]:
        cost = rng.uniform(0, 6, (n, m))
        r1, c1 = assign(cost, 4.0, solver="numpy")
        r2, c2 = assign(cost, 4.0, solver="scipy")
        assert (cost[r1, c1] <= 4.0).all()
        assert cost[r1, c1].sum() == pytest.approx(cost[r2, c2].sum()) and len(r1) == len(r2)


def _result(centres: list[tuple[float, float]], n: int = 30) -> PanopticResult:
    """A hand-built result: one car of n points around each centre, then 10 road points."""
    rng = np.random.default_rng(len(centres))
    xyz = np.concatenate([np.c_[rng.normal(c, 0.3, (n, 2)), np.zeros(n)] for c in centres]
                         + [np.zeros((10, 3))]).astype(np.float32)
    inst = np.concatenate([np.full(n, k + 1) for k in range(len(centres))] + [np.zeros(10, np.int64)])
    sem = np.where(inst > 0, CAR, 40).astype(np.int64)
    labels = (inst.astype(np.uint32) << 16) | sem.astype(np.uint32)
    m = len(inst)
    return PanopticResult(semantic=sem, instance=inst, labels=labels,
                          centroids=np.array(centres, np.float32), centroid_scores=np.ones(len(centres), np.float32),
                          confidence=np.ones(m, np.float32), in_range=np.arange(m), in_range_xyz=xyz,
                          class_names=dict(KITTI_RAW_NAMES), learning_ids=output_learning_ids("semantickitti"))


def test_update_writes_track_ids_into_labels_and_objects() -> None:
    tr = Tracker()
    r0 = tr.update(_result([(5.0, 0.0), (-8.0, 2.0)]))
    # next scan: the scan's own ids come in the other order, both cars moved 0.5 m along +x
    r1 = tr.update(_result([(-7.5, 2.0), (5.5, 0.0)]))
    assert sorted(o.track_id for o in r0.objects()) == [1, 2]
    by_track = {o.track_id: o for o in r1.objects()}
    assert by_track[1].centroid[0] == pytest.approx(5.5, abs=0.3) and by_track[1].age == 1
    np.testing.assert_allclose(by_track[2].velocity[:2], [5.0, 0.0], atol=1.5)
    # the label words carry the track ids; the classes are untouched
    np.testing.assert_array_equal(r1.labels >> 16, r1.instance)
    np.testing.assert_array_equal(r1.labels & 0xFFFF, r1.semantic)
    assert set(r1.instance[:30].tolist()) == {2} and set(r1.instance[30:60].tolist()) == {1}
    assert (r1.instance[60:] == 0).all()
    d = by_track[1].to_dict()
    assert d["track_id"] == 1 and len(d["velocity"]) == 3 and "age" in d
    assert (d["label_id"], d["learning_id"], d["class_name"]) == (CAR, 1, "car")
    assert "track_id" not in _result([(0.0, 0.0)]).objects()[0].to_dict()


def test_read_kitti_poses_applies_the_calibration(tmp_path) -> None:
    rng = np.random.default_rng(2)
    cam = [_pose(*rng.uniform(-5, 5, 2), rng.uniform(-1, 1)) for _ in range(3)]
    tr = _pose(0.3, -0.1, 0.2)
    tr[2, 3] = -0.08
    (tmp_path / "poses.txt").write_text("\n".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) for p in cam) + "\n")
    (tmp_path / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: "
                                        + " ".join(f"{v:.12e}" for v in tr[:3].ravel()) + "\n")
    got = read_kitti_poses(tmp_path / "poses.txt", tmp_path / "calib.txt")
    for g, p in zip(got, cam):
        np.testing.assert_allclose(g, np.linalg.inv(tr) @ p @ tr, atol=1e-9)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "poses.txt")[1], cam[1], atol=1e-9)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match="12"):
        read_kitti_poses(tmp_path / "bad.txt")


def test_scan_infer_track_keeps_ids_over_a_static_sequence(tmp_path, small_scans) -> None:
    """Three copies of one scan (sensor at rest, identity poses, 10 Hz stamps) through the bundled
    model: every object keeps its track id, so the three label files are equal, and the objects JSON
    carries the track fields; without --track the same command writes the scan's own ids."""
    import json

    from click.testing import CliRunner

    from scan.runtime.cli import main

    seq = tmp_path / "data" / "sequences" / "08"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(3):
        small_scans[0].tofile(seq / "velodyne" / f"{k:06d}.bin")
    (seq / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    res = CliRunner().invoke(main, [str(tmp_path / "data"), "--sequences", "08", "-o", str(tmp_path / "out"),
                                    "--track", "--objects"])
    assert res.exit_code == 0, res.output
    assert "tracking" in res.output
    pred = tmp_path / "out" / "sequences" / "08" / "predictions"
    labels = [np.fromfile(pred / f"{k:06d}.label", dtype=np.uint32) for k in range(3)]
    assert (labels[0] >> 16).max() > 0, "the bundled model finds no object: the test would test nothing"
    np.testing.assert_array_equal(labels[0], labels[1])
    np.testing.assert_array_equal(labels[0], labels[2])
    objs = json.loads((pred / "000002.json").read_text())
    assert all(o["track_id"] == o["id"] and o["age"] == 2 for o in objs)
    assert all(np.abs(o["velocity"]).max() < 1e-6 for o in objs)
    bad = CliRunner().invoke(main, [str(tmp_path / "data"), "--sequences", "08", "-o", str(tmp_path / "o2"),
                                    "--track", "--jobs", "2"])
    assert bad.exit_code != 0 and "--track" in bad.output


def test_class_groups_join_the_classes_an_object_flips_between() -> None:
    from scan.runtime.objects import output_class_names
    from scan.runtime.tracking import class_groups

    kitti = class_groups(output_class_names("semantickitti"))
    assert kitti[10] == kitti[18] == kitti[20] == kitti[252] == kitti[13]  # car, truck, other-vehicle, moving-car, bus
    assert kitti[11] == kitti[31] == kitti[15] != kitti[10]                # bicycle, bicyclist, motorcycle
    assert kitti[30] == kitti[254] not in (kitti[10], kitti[11])           # person, moving-person
    assert kitti[40] == 1040 and kitti[50] == 1050                         # stuff: a group of its own
    nus = class_groups(output_class_names("nuscenes"))
    assert nus[4] == nus[10] == nus[3] == kitti[10] and nus[7] == kitti[30]  # car, truck, bus; pedestrian


@pytest.mark.parametrize("gate,same", [("class", False), ("group", True)])
def test_an_object_whose_class_flips_keeps_its_id_with_group_gating(gate: str, same: bool) -> None:
    tr = Tracker(gate=gate)
    classes = [CAR, CAR, 18, CAR, 18]  # car, car, truck, car, truck
    groups = [1, 1, 1, 1, 1]
    ids = [int(tr.step(np.array([(5.0 + 0.5 * t, 2.0)]), np.array([c]),
                       groups=np.array([g]) if gate == "group" else None)[0])
           for t, (c, g) in enumerate(zip(classes, groups))]
    assert (ids == [1] * 5) is same, ids


def test_a_fragment_of_a_split_object_takes_its_id_but_neighbours_do_not() -> None:
    """Scan 1 splits the car into two fragments 0.9 m apart; two persons 1.6 m apart stay two."""
    tr = Tracker(merge_radius=1.2)
    tr.step(np.array([(10.0, 0.0), (20.0, 0.0), (21.6, 0.0)]), np.array([CAR, PERSON, PERSON]))
    ids = tr.step(np.array([(10.3, 0.2), (9.5, -0.5), (20.0, 0.0), (21.6, 0.0)]),
                  np.array([CAR, CAR, PERSON, PERSON])).tolist()
    assert ids[:2] == [1, 1] and ids[2:] == [2, 3]
    ids = Tracker().step(np.array([(10.3, 0.2), (9.5, -0.5)]), np.array([CAR, CAR])).tolist()
    assert ids == [1, 2]  # merging is off by default


@pytest.mark.parametrize("speed,same", [(0.0, True), (5.0, False)])
def test_a_parked_car_lives_longer_behind_an_occluder(speed: float, same: bool) -> None:
    """Hidden for 6 scans: a parked car (world frame) survives with max_misses_static=10, a car
    at 5 m/s does not (max_misses 3)."""
    tr = Tracker(max_misses=3, max_misses_static=10)
    for t in range(4):
        tr.step(np.array([(speed * 0.1 * t, 3.0)]), np.array([CAR]))
    for _t in range(6):
        tr.step(np.zeros((0, 2)), np.zeros(0, np.int64))
    back = int(tr.step(np.array([(speed * 0.1 * 10, 3.0)]), np.array([CAR]))[0])
    assert (back == 1) is same
