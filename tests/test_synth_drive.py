"""Synthetic drives (``scan-synth --drive``): poses, lasting ids and moving things.

The oracles: a static surface scanned from two places lies in one place once both scans are moved
through the written poses (nearest-neighbour distances between the two point sets are those of
the sampling and the range noise, centimetres, against metres without the poses); a moving thing
lies in one place once its known velocity times the time between the scans is taken off.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from click.testing import CliRunner

from scan.synth.dataset import TR_VELO_TO_CAM, drive_seed, kitti_camera_poses
from scan.synth.drive import FRAME_DT, MAX_SPEED, compose_drive, ego_speeds
from scan.synth.sensors import get_sensor
from scan.synth_cli import main

SEED, FRAMES, A, B = 59, 20, 0, 5
TURN_FRAMES = 60


def _turning_drive(side: int, start: int = 0):
    """The first drive of TURN_FRAMES frames from seed ``start`` on that turns to ``side`` (+1 left)
    by 80 degrees at least, with a moving thing within 25 m of the sensor over the second before
    (the frames ``_case`` follows moving things over)."""
    for seed in range(start, start + 200):
        d = compose_drive(seed, TURN_FRAMES, get_sensor("HDL-64E"))
        if d.turn is None or d.turn.side != side or np.abs(_heading(d.poses)).max() < math.radians(80):
            continue
        b = int(np.nonzero(np.abs(_heading(d.poses)) > math.radians(80))[0][0])
        for i in d.velocities:
            rows = d.scene.instance == i
            near = [np.hypot(*(d.center[rows, :2].mean(0) + d.row_velocity[rows, :2][0] * d.times[k]
                               - d.ego_xy_yaw[k, :2])) < 25.0 for k in (b - 10, b)]
            if all(near):
                return d
    raise AssertionError(f"no drive turns to side {side}")


def _heading(poses: np.ndarray) -> np.ndarray:
    """float64[F] yaw (rad) of the sensor's x axis in the frame of scan 0, unwrapped."""
    return np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))


@functools.cache
def _case(name: str):
    """A drive, some of its scans, the pair of scans that line up static things and the pair that
    follows the moving ones. Straight: scans A and B. Turning (left, right): scan a before its arc
    and scan b past 80 degrees of it; the moving things are followed over the second before b."""
    if name == "straight":
        d = compose_drive(SEED, FRAMES, get_sensor("HDL-64E"))
        assert d.turn is None
        return d, {k: d.frame(k) for k in (A, B)}, (A, B), (A, B)
    d = _turning_drive(1 if name == "left" else -1)
    yaw = np.abs(_heading(d.poses))
    a = int(np.nonzero(d.ego_sv[:, 0] < d.turn.a0 - 1.0)[0][-1])
    b = int(np.nonzero(yaw > math.radians(80))[0][0])
    return d, {k: d.frame(k) for k in (a, b - 10, b)}, (a, b), (b - 10, b)


@pytest.fixture(scope="module", params=["straight", "left", "right"])
def drive(request):
    return _case(request.param)


def _world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """float64[N, 3] points of a scan in the frame of scan 0."""
    return points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def _nn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point of a (float64[N, 3]) to its nearest point of b (brute force)."""
    d = np.full(a.shape[0], np.inf)
    for i in range(0, b.shape[0], 2000):
        d = np.minimum(d, np.sqrt(((a[:, None, :] - b[None, i:i + 2000, :]) ** 2).sum(-1)).min(1))
    return d


def _things(scan) -> dict[int, np.ndarray]:
    inst = scan.labels >> 16
    return {int(i): np.nonzero(inst == i)[0] for i in np.unique(inst[inst > 0])}


def test_static_things_and_buildings_line_up_through_the_poses():
    d, scans, (A, B), _ = _case("straight")
    assert np.linalg.norm(d.poses[B][:3, 3]) > 5.0  # the sensor has moved
    ta, tb = _things(scans[A]), _things(scans[B])
    # Well-sampled things (a few points seen through a car's glass land on its far side, which
    # the other scan may not see).
    static = [i for i in ta if i in tb and i not in d.velocities and ta[i].size > 300 and tb[i].size > 300]
    assert len(static) >= 3
    for i in static:
        pa = _world(scans[A].points[ta[i]], d.poses[A])
        q = tb[i][:: max(1, tb[i].size // 400)]  # query points: a sample is enough
        pb = _world(scans[B].points[q], d.poses[B])
        assert np.median(_nn(pb, pa)) < 0.08, i
        raw = scans[B].points[q, :3].astype(np.float64)  # without the poses: far off
        assert np.median(_nn(raw, pa)) > 0.5, i
    # Buildings (stuff: no id) within 40 m of both sensor positions.
    wa, wb = (_world(scans[k].points, d.poses[k]) for k in (A, B))
    mid = (d.poses[A][:3, 3] + d.poses[B][:3, 3]) / 2
    sel = [np.nonzero(((scans[k].labels & 0xFFFF) == 50) & (np.linalg.norm(w - mid, axis=1) < 40))[0][::7]
           for k, w in ((A, wa), (B, wb))]
    assert sel[0].size > 200 and sel[1].size > 200
    assert np.median(_nn(wb[sel[1]], wa[sel[0]])) < 0.15


def test_the_road_relief_stays_where_it_is(drive):
    """The road's centimetre relief is the world's: under the same spot (within 0.15 m) both scans
    give the same height to about a centimetre (a relief drawn per frame: 5-6 cm apart)."""
    d, scans, (A, B), _ = drive
    wa, wb = (_world(scans[k].points, d.poses[k]) for k in (A, B))
    mid = (d.poses[A][:3, 3] + d.poses[B][:3, 3]) / 2
    road = [((scans[k].labels & 0xFFFF) == 40) & (np.hypot(*(w[:, :2] - mid[:2]).T) < 15)
            for k, w in ((A, wa), (B, wb))]
    ra, rb = wa[road[0]], wb[road[1]][::20]
    gaps = []
    for p in rb:
        dd = np.hypot(ra[:, 0] - p[0], ra[:, 1] - p[1])
        j = int(np.argmin(dd))
        if dd[j] < 0.15:
            gaps.append(abs(p[2] - ra[j, 2]))
    assert len(gaps) > 150
    assert np.median(gaps) < 0.02


def test_ids_last_and_moving_things_move_by_speed_times_dt(drive):
    d, scans, _, (A, B) = drive
    ta, tb = _things(scans[A]), _things(scans[B])
    dt = d.times[B] - d.times[A]
    assert abs(dt - (B - A) * FRAME_DT) < 1e-12
    semantic = lambda scan, rows: set(np.unique(scan.labels[rows] & 0xFFFF).tolist())  # noqa: E731
    moving = 0
    for i in set(ta) & set(tb):
        assert semantic(scans[A], ta[i]) == semantic(scans[B], tb[i]), i  # an id keeps its object
        if i not in d.velocities or ta[i].size < 100 or tb[i].size < 100:
            continue
        pa = _world(scans[A].points[ta[i]], d.poses[A])
        pb = _world(scans[B].points[tb[i]], d.poses[B])
        shift = d.velocities[i] * dt
        assert np.linalg.norm(shift) > 0.5
        # Far away the beams sample a surface sparsely: 1/3 degree between rings. The scan that
        # sees less of the thing is held against the other.
        tol = 0.03 + 0.006 * float(np.linalg.norm(pa, axis=1).mean())
        small, big = sorted((pb - shift, pa), key=len)
        assert np.median(_nn(small, big)) < tol, i
        assert np.median(_nn(pb, pa)) > 2 * tol, i  # not where it was
        moving += 1
    assert moving >= 1
    # Ids are the world's: 1..K over the drive, never renumbered per scan.
    assert max(tb) > len(tb)


def test_ego_speeds_span_stops_to_15_m_s_and_poses_follow_them():
    rng = np.random.default_rng(0)
    v = np.stack([ego_speeds(rng, 300) for _ in range(10)])
    assert v.min() == 0.0 and 14.0 < v.max() <= MAX_SPEED
    assert np.mean(v == 0.0) > 0.03  # stops
    acc = np.diff(v, axis=1) / FRAME_DT
    assert acc.max() <= 2.5 + 1e-9 and acc.min() >= -3.5 - 1e-9
    d = compose_drive(3, 40, get_sensor("VLP-16"))
    step = np.linalg.norm(np.diff(d.poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(step, d.speeds[:-1] * FRAME_DT, rtol=0.01, atol=1e-6)
    np.testing.assert_array_equal(d.poses[0], np.eye(4))


def _read_rows(path) -> np.ndarray:
    rows = np.loadtxt(path, ndmin=2)
    m = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    m[:, :3, :4] = rows.reshape(-1, 3, 4)
    return m


def test_cli_writes_a_semantickitti_sequence(tmp_path):
    from scan.runtime.io import read_bin, read_label

    out = tmp_path / "d"
    res = CliRunner().invoke(main, [str(out), "--drive", "--frames", "3", "--seed", "4", "-s", "00", "--sensor",
                                    "OS1-64"])
    assert res.exit_code == 0, res.output
    assert res.output.strip().splitlines()[-1].startswith("wrote 3 scans (1 drive)")
    root = out / "sequences" / "00"
    assert sorted(p.name for p in root.iterdir()) == ["calib.txt", "labels", "poses.txt", "times.txt", "velodyne"]
    d = compose_drive(drive_seed(4, "00"), 3, get_sensor("OS1-64"))
    for k in range(3):
        scan = d.frame(k)
        np.testing.assert_array_equal(read_bin(root / "velodyne" / f"{k:06d}.bin"), scan.points)
        np.testing.assert_array_equal(read_label(root / "labels" / f"{k:06d}.label"), scan.labels)
    np.testing.assert_allclose(np.loadtxt(root / "times.txt"), [0.0, 0.1, 0.2])
    calib = dict(line.split(":", 1) for line in (root / "calib.txt").read_text().splitlines())
    assert set(calib) == {"P0", "P1", "P2", "P3", "Tr"}
    tr = np.eye(4)
    tr[:3] = np.array(calib["Tr"].split(), dtype=np.float64).reshape(3, 4)
    np.testing.assert_allclose(tr, TR_VELO_TO_CAM)
    cam = _read_rows(root / "poses.txt")
    assert cam.shape == (3, 4, 4)
    np.testing.assert_allclose(cam, kitti_camera_poses(d.poses), atol=1e-8)
    # What the semantic-kitti-api does with them gives the velodyne poses back.
    np.testing.assert_allclose(np.linalg.inv(tr) @ cam @ tr, d.poses, atol=1e-8)
    assert math.isclose(abs(np.linalg.det(cam[2, :3, :3])), 1.0, rel_tol=1e-6)


def test_a_stop_before_a_junction_stands_at_the_line_and_drives_on():
    from scan.synth.drive import stop_before

    speeds = np.r_[np.linspace(8.0, 14.0, 40), np.full(80, 14.0)]
    out = stop_before(speeds, 70.0, 25)
    pos = np.r_[0.0, np.cumsum(out[:-1] * FRAME_DT)]
    standing = np.nonzero(out == 0.0)[0]
    assert standing.size >= 25 and np.all(np.diff(standing) == 1)  # one stop, at least the wait
    assert 68.5 <= pos[standing[0]] <= 70.0  # at the line, not past it
    acc = np.diff(out) / FRAME_DT
    assert acc.min() >= -3.5 - 1e-9 and acc.max() <= 2.5 + 1e-9
    assert out[-1] > out[standing[-1]] and np.all(out <= speeds + 1e-12)
    np.testing.assert_array_equal(out[:10], speeds[:10])  # unchanged until it must brake
    assert stop_before(speeds, 2.0, 10) is None  # too close to brake for at 3.5 m/s^2
    assert stop_before(np.full(20, 5.0), 500.0, 10) is None  # the drive never gets there


def test_turns_are_quarter_circles_of_bounded_curvature_driven_slowly():
    """Over 60 drives: some turn left, some right, the rest go straight. A turn that the drive
    completes turns the poses by 90 degrees; its curvature (from the pose positions) stays under
    1 / MIN_TURN_RADIUS and reaches at least 1 / 15 m; on the arc the speed is at most 6 m/s and
    the lateral acceleration at most LATERAL_ACCEL; the sensor points where it drives."""
    from scan.synth.junction import LATERAL_ACCEL, MIN_TURN_RADIUS, TURN_SPEED

    sides = []
    for seed in range(60):
        d = compose_drive(seed, TURN_FRAMES, get_sensor("VLP-16"))
        yaw = _heading(d.poses)
        acc = np.diff(d.speeds) / FRAME_DT
        assert acc.max() <= 2.5 + 1e-9 and acc.min() >= -3.5 - 1e-9
        if d.turn is None:
            assert abs(math.degrees(yaw[-1])) < 5.0, seed
            continue
        sides.append(d.turn.side)
        xy = d.poses[:, :2, 3]
        step = np.diff(xy, axis=0)
        ds = np.linalg.norm(step, axis=1)
        # (1 mm: the VLP-16 sits above the body's pitch axis, which rocks a little at a stop.)
        np.testing.assert_allclose(ds, d.speeds[:-1] * FRAME_DT, rtol=0.01, atol=1e-3)
        moving = ds > 0.1
        travel = np.arctan2(step[:, 1], step[:, 0])
        assert np.abs(np.degrees(np.angle(np.exp(1j * (travel - yaw[:-1]))[moving]))).max() < 4.0, seed
        # Curvature over two steps that both move: their heading change over their mean length.
        pair = moving[:-1] & moving[1:]
        kappa = np.abs(np.angle(np.exp(1j * np.diff(travel))))[pair] / ((ds[:-1] + ds[1:]) / 2)[pair]
        assert kappa.max() <= 1.02 / MIN_TURN_RADIUS, seed
        on_arc = np.nonzero(pair)[0][kappa > 1 / 30] + 1
        if d.ego_sv[-1, 0] >= d.turn.s_lane - 1e-9 and abs(d.ego_sv[-1, 1]) > d.turn.radius + 2.0:  # completed
            assert abs(abs(math.degrees(yaw[-1])) - 90.0) < 3.0, seed
            assert math.copysign(1.0, yaw[-1]) == d.turn.side
            assert kappa.max() >= 0.95 / 15.0, seed
        assert np.all(d.speeds[on_arc] <= TURN_SPEED[1] + 1e-9), seed
        assert np.all(d.speeds[on_arc] ** 2 * kappa[kappa > 1 / 30] <= 1.1 * LATERAL_ACCEL), seed
    assert 1 in sides and -1 in sides and len(sides) >= 4


def _inside(scene, center: np.ndarray, yaw: np.ndarray, p: np.ndarray) -> np.ndarray:
    """bool[P]: whether the point p (float64[3], scene frame) lies in each solid primitive."""
    from scan.synth.scene import BOX, CYLINDER, ELLIPSOID

    d = p[None, :] - center
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    h = scene.size
    box = np.all(np.abs(local) <= h, axis=1)
    cyl = (np.hypot(d[:, 0], d[:, 1]) <= h[:, 0]) & (np.abs(d[:, 2]) <= h[:, 2])
    ell = ((local / np.maximum(h, 1e-9)) ** 2).sum(1) <= 1.0
    k = scene.kind
    return np.where(k == BOX, box, np.where(k == CYLINDER, cyl, np.where(k == ELLIPSOID, ell, False)))


@pytest.mark.parametrize("name", ["straight", "left", "right"])
def test_nothing_stands_or_drives_where_the_ego_drives(name):
    """At every frame the ego's footprint (4.2 x 1.7 m about the sensor, at 5 cm and 1 m above the
    road) lies in no primitive at that frame's place: no kerb, slab, tree, pole, parked or moving
    thing (the car's own roof, which rides with it, aside)."""
    from scan.synth.scene import GROUND_Z, SEM_ABSORB

    d = _case(name)[0]
    solid = d.scene.semantic != SEM_ABSORB
    grid = [(x, y, z) for x in np.linspace(-1.9, 2.3, 8) for y in np.linspace(-0.85, 0.85, 4)
            for z in (GROUND_Z + 0.05, GROUND_Z + 1.0)]
    for k in range(d.frames):
        x, y, yw = d.ego_xy_yaw[k]
        c, s = math.cos(yw), math.sin(yw)
        center = d.center + d.row_velocity * d.times[k]
        for gx, gy, gz in grid:
            p = np.array([x + c * gx - s * gy, y + s * gx + c * gy, gz])
            hit = _inside(d.scene, center, d.yaw, p) & solid
            assert not hit.any(), (name, k, d.scene.semantic[hit], d.scene.instance[hit])


def test_after_the_turn_the_cross_street_goes_on_like_the_main_street():
    """Past 80 degrees of a turn, the scan ahead along the cross street holds its road, sidewalks,
    frontage and things, and the scan is as full as the one before the turn."""
    d, scans, (a, b), _ = _case("left")
    p, sem = scans[b].points, scans[b].labels & 0xFFFF
    ahead = (p[:, 0] > 5.0) & (p[:, 0] < 50.0) & (np.abs(p[:, 1]) < 25.0)
    classes = set(np.unique(sem[ahead]).tolist())
    assert {40, 48} <= classes  # road and sidewalk
    assert classes & {50, 51, 70, 72}  # frontage: building, fence, vegetation, terrain
    assert len(np.unique((scans[b].labels >> 16)[ahead & ((scans[b].labels >> 16) > 0)])) >= 2
    assert scans[b].points.shape[0] > 0.8 * scans[a].points.shape[0]


@pytest.mark.parametrize("name", ["left", "right"])
def test_static_surfaces_line_up_across_the_turn(name):
    """Through a 80-90 degree turn, the trunks, poles and signs within 25 m of both sensors that
    scan b sees fall on those scan a sees: 50-85 % of their points within 0.1 m with the poses,
    none without them, 21-26 % with scan b's pose turned by 1 degree. (Facades and vehicles are
    seen from other sides after the turn; thin vertical things from all sides.)"""
    ckdtree = pytest.importorskip("scipy.spatial").cKDTree
    d, scans, (a, b), _ = _case(name)
    sensors = d.poses[a][:3, 3], d.poses[b][:3, 3]

    def poles(k: int) -> np.ndarray:
        w = _world(scans[k].points, d.poses[k])
        near = np.all([np.linalg.norm(w - o, axis=1) < 25.0 for o in sensors], axis=0)
        return _world(scans[k].points[np.isin(scans[k].labels & 0xFFFF, (71, 80, 81)) & near], np.eye(4))

    pa, pb = poles(a), poles(b)
    assert pa.shape[0] > 500 and pb.shape[0] > 500
    tree = ckdtree(_world(pa, d.poses[a]))
    share = lambda pose: float(np.mean(tree.query(_world(pb, pose))[0] < 0.1))  # noqa: E731
    turned = d.poses[b].copy()
    c, s = math.cos(math.radians(1.0)), math.sin(math.radians(1.0))
    turned[:3, :3] = turned[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert share(d.poses[b]) > 0.4
    assert share(np.eye(4)) < 0.02 and share(turned) < 0.7 * share(d.poses[b])


def test_a_turning_drive_is_the_same_for_its_seed():
    d = _case("right")[0]
    e = compose_drive(d.seed, TURN_FRAMES, get_sensor("HDL-64E"))
    assert e.turn == d.turn
    np.testing.assert_array_equal(e.poses, d.poses)
    np.testing.assert_array_equal(e.scene.center, d.scene.center)
    k = int(np.argmax(np.abs(_heading(d.poses)) > math.radians(45)))
    fa, fb = d.frame(k), e.frame(k)
    np.testing.assert_array_equal(fa.points, fb.points)
    np.testing.assert_array_equal(fa.labels, fb.labels)


def test_a_dashed_marking_along_v_is_dashed_along_v():
    """Hand-worked: a dashed line (9 m period, 3 m dash) from s = -10 to 10 and v = 0 to 20 over
    plain road: along v its dashes cover v in [0, 3] and [9, 12]; along s (the default) it covers
    s in [-10, -7] and [-1, 2]."""
    from scan.synth.scene import GroundLayout

    def layout(across):
        one = lambda x: np.array([x], dtype=np.float64)  # noqa: E731
        return GroundLayout(0.0, one(-10), one(10), one(0), one(20), np.array([40]), one(0.8), np.array([-1]), one(9),
                            one(3), default_semantic=72, dash_along_v=None if across is None else np.array([across]))

    x = np.array([0.0, 0.0, 0.0, -9.0, 1.0, 5.0])
    y = np.array([1.0, 5.0, 10.0, 5.0, 5.0, 1.0])
    np.testing.assert_array_equal(layout(True).classify(x, y)[0], [40, 72, 40, 72, 72, 40])
    np.testing.assert_array_equal(layout(None).classify(x, y)[0], [40, 40, 40, 40, 40, 72])
    np.testing.assert_array_equal(layout(False).classify(x, y)[0], layout(None).classify(x, y)[0])
