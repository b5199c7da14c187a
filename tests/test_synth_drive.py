"""Synthetic drives (``scan-synth --drive``): poses, lasting ids and moving things.

The oracles: a static surface scanned from two places lies in one place once both scans are moved
through the written poses (nearest-neighbour distances between the two point sets are those of
the sampling and the range noise, centimetres, against metres without the poses); a moving thing
lies in one place once its known velocity times the time between the scans is taken off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from scan.synth.dataset import TR_VELO_TO_CAM, drive_seed, kitti_camera_poses
from scan.synth.drive import FRAME_DT, MAX_SPEED, compose_drive, ego_speeds
from scan.synth.sensors import get_sensor
from scan.synth_cli import main

SEED, FRAMES, A, B = 8, 20, 0, 5


@pytest.fixture(scope="module")
def drive():
    d = compose_drive(SEED, FRAMES, get_sensor("HDL-64E"))
    return d, {k: d.frame(k) for k in (A, B)}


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


def test_static_things_and_buildings_line_up_through_the_poses(drive):
    d, scans = drive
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
    d, scans = drive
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
    d, scans = drive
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
        assert np.linalg.norm(shift) > 1.0
        # Far away the beams sample a surface sparsely: 1/3 degree between rings.
        tol = 0.03 + 0.006 * float(np.linalg.norm(pa, axis=1).mean())
        assert np.median(_nn(pb - shift, pa)) < tol, i
        assert np.median(_nn(pb, pa)) > 3 * tol, i  # not where it was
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
