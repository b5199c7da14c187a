"""The sensor frame in the runtime contract: the model's mounting height, the user's, the ground check.

Oracles: synthetic scans of sensors mounted at known heights (``scan-synth``'s sensor table), a
hand-built tilted plane, the same scan fed at its own height and lifted by a known amount, and the
real scans' published mounting heights (HDL-64E 1.73 m for SemanticKITTI and KITTI-360, HDL-32E
1.84 m for nuScenes).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from helpers import NO_SAMPLE, REAL_SCAN, SAMPLE_ROOT

from scan.runtime.sensor_frame import DEFAULT_MODEL_HEIGHT_M, SensorFrame, ground_height, model_height
from scan.synth import frame_seed, generate_scan
from scan.synth.sensors import SENSORS


@pytest.mark.parametrize("name", ["HDL-64E", "VLP-16", "OS2-128", "Pandar128"])
def test_ground_height_of_sensors_at_known_heights(name):
    scan = generate_scan(frame_seed(11, "00", 0), name)
    h = ground_height(scan.points[:, :3])
    assert abs(h - SENSORS[name].height_m) < 0.1, (name, h)
    lifted = scan.points[:, :3] - np.float32([0, 0, 0.6])  # the same sensor 0.6 m higher
    assert abs(ground_height(lifted) - h - 0.6) < 0.02


def test_ground_height_of_a_tilted_plane_under_clutter():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-20, 20, (2, 20000))
    z = -1.5 + 0.04 * x - 0.02 * y + rng.normal(0, 0.01, x.size)  # sloped road, 1.5 m under the sensor
    boxes = np.c_[rng.uniform(4, 12, 5000), rng.uniform(-3, 3, 5000), rng.uniform(-1.4, 0.5, 5000)]  # a car
    pts = np.r_[np.c_[x, y, z], boxes]
    assert abs(ground_height(pts) - 1.5) < 0.02
    assert ground_height(pts[:50]) is None  # too few near returns to say
    # Far outliers and non-finite coordinates in the ring are not read.
    bad = np.array([[5, 0, 1e7], [5, 1, -1e9], [np.nan, 1, 1], [4, np.inf, 0], [4, 4, np.nan]])
    assert ground_height(np.r_[bad, pts]) == pytest.approx(ground_height(pts), abs=1e-9)


def _below_road_returns(points: np.ndarray, height: float, share: float, seed: int) -> np.ndarray:
    """points float[N, 3] plus ``share`` of their 3-15 m ring count in sparse returns 0.3-2.5 m below
    a road ``height`` m under the sensor (multipath off wet road or glass), uniform over the ring."""
    rng = np.random.default_rng(seed)
    n = int(share * np.count_nonzero((np.hypot(points[:, 0], points[:, 1]) - 9.0) ** 2 <= 36.0))
    r, a = rng.uniform(3.0, 15.0, n), rng.uniform(-np.pi, np.pi, n)
    ghosts = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-height - 2.5, -height - 0.3, n)]
    return np.r_[points[:, :3], ghosts]


@pytest.mark.parametrize("name", ["HDL-64E", "VLP-16", "OS1-64"])
def test_ground_height_ignores_sparse_returns_below_the_road(name):
    """A quarter more returns, scattered below the road, leave the height where the clean scan has it
    (the lowest 30 % of the ring, with them in it, would put the road 0.5-1 m lower)."""
    scan = generate_scan(frame_seed(12, "00", 0), name).points
    clean = ground_height(scan[:, :3])
    for share in (0.1, 0.25):
        noisy = _below_road_returns(scan, SENSORS[name].height_m, share, seed=3)
        assert abs(ground_height(noisy) - clean) < 0.03, (name, share)
        assert SensorFrame.build({"mounting_height_m": SENSORS[name].height_m}).check_ground(noisy, "x") is None


#: The shared real data beside the SemanticKITTI sample: KITTI-360 scans and other sensors' scans.
KITTI360_SCANS = sorted((SAMPLE_ROOT.parent / "kitti360-sample" / "sequences" / "00" / "velodyne").glob("*.bin"))
OTHER_SENSORS = SAMPLE_ROOT.parent / "other-sensors"
NUSCENES_SWEEP = next(OTHER_SENSORS.glob("*LIDAR_TOP*.pcd.bin"), None) if OTHER_SENSORS.is_dir() else None


def _real_xyz(path: Path, columns: int) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, columns)[:, :3]


@pytest.mark.skipif(not REAL_SCAN.is_file(), reason=NO_SAMPLE)
def test_real_hdl64_scans_sit_at_their_height_and_do_not_warn():
    scans = [REAL_SCAN, *KITTI360_SCANS]
    if not KITTI360_SCANS:
        pytest.skip(f"KITTI-360 sample not found beside {SAMPLE_ROOT}")
    frame = SensorFrame.build(None)  # the bundled model's frame: 1.73 m, nothing given
    for path in scans:
        xyz = _real_xyz(path, 4)
        h = ground_height(xyz)
        assert abs(h - 1.73) < 0.12, (path.name, h)
        assert frame.check_ground(xyz, path.name) is None, path.name


@pytest.mark.skipif(NUSCENES_SWEEP is None, reason=f"nuScenes sweep not found in {OTHER_SENSORS}")
def test_real_nuscenes_sweep_fits_its_height():
    xyz = np.fromfile(NUSCENES_SWEEP, dtype=np.float32).reshape(-1, 5)[:, :3]
    assert abs(ground_height(xyz) - 1.84) < 0.1
    told = SensorFrame.build(None, sensor_height=1.84)
    assert told.check_ground(told.to_model(np.c_[xyz, np.zeros(len(xyz), np.float32)])[:, :3], "sweep") is None
    # Given as 0.4 m lower than it is, the ground is 0.4 m off the model's height: a warning.
    wrong = SensorFrame.build(None, sensor_height=1.44)
    msg = wrong.check_ground(wrong.to_model(np.c_[xyz, np.zeros(len(xyz), np.float32)])[:, :3], "sweep")
    assert msg is not None and msg.startswith("sweep:") and "after the given sensor height" in msg


def test_sensor_frame_moves_points_and_back():
    assert model_height(None) == DEFAULT_MODEL_HEIGHT_M == model_height({"origin": "sensor"})
    assert SensorFrame.build({"mounting_height_m": 1.84}).identity
    f = SensorFrame.build({"mounting_height_m": 1.73}, sensor_height=2.0)
    pts = np.array([[1.0, 2.0, -2.0, 0.3]], dtype=np.float32)
    np.testing.assert_allclose(f.to_model(pts), [[1.0, 2.0, -1.73, 0.3]], atol=1e-6)
    # A pose: the sensor 1.9 m up, 1 m ahead, yawed 90 degrees (its x looks left).
    pose = np.eye(4)
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    pose[:3, 3] = [1.0, 0.0, 1.9]
    g = SensorFrame.build(None, sensor_pose=pose)
    m = g.to_model(pts)
    np.testing.assert_allclose(m[0, :3], [1.0 - 2.0, 1.0, -2.0 + 1.9 - 1.73], atol=1e-6)
    np.testing.assert_allclose(g.to_sensor(m[:, :3]), pts[:, :3], atol=1e-6)
    with pytest.raises(ValueError, match="not both"):
        SensorFrame.build(None, sensor_height=2.0, sensor_pose=pose)
    bad = pose.copy()
    bad[:3, :3] *= 2
    with pytest.raises(ValueError, match="rigid"):
        SensorFrame.build(None, sensor_pose=bad)
    with pytest.raises(ValueError, match="sensor_height"):
        SensorFrame.build(None, sensor_height=-1.0)


def test_predictor_takes_the_sensor_height_and_warns_about_a_far_ground():
    from scan.runtime import Predictor

    scan = generate_scan(frame_seed(5, "08", 0)).points
    lifted = scan.copy()
    lifted[:, 2] -= 0.6  # mounted 2.33 m up
    plain = Predictor()
    told = Predictor(sensor_height=1.73 + 0.6)
    ref = plain(scan, name="own.bin")
    assert not any("ground" in w for w in ref.input_warnings)
    warned = plain(lifted, name="lifted.bin")
    (msg,) = [w for w in warned.input_warnings if "ground" in w]
    assert msg.startswith("lifted.bin:") and "2.3" in msg and "1.73" in msg and "--sensor-height" in msg
    got = told(lifted, name="lifted.bin")
    assert not any("ground" in w for w in got.input_warnings)
    assert np.mean(got.semantic == ref.semantic) > 0.995
    # Coordinates come back in the user's frame: the same points, 0.6 m lower.
    np.testing.assert_allclose(got.in_range_xyz[:, 2], lifted[got.in_range, 2], atol=1e-5)
    assert math.isclose(float(np.mean(got.in_range_xyz[:, 2] - ref.in_range_xyz[:, 2])), -0.6, abs_tol=1e-4)
    assert np.mean(warned.semantic == ref.semantic) < np.mean(got.semantic == ref.semantic)


def test_scan_infer_takes_sensor_height_and_counts_the_far_grounds(tmp_path):
    from click.testing import CliRunner

    from scan.runtime.cli import main
    from scan.runtime.io import read_label, write_bin

    p = generate_scan(frame_seed(5, "08", 0)).points.copy()
    p[:, 2] -= 0.6
    write_bin(tmp_path / "in" / "000000.bin", p)
    r = CliRunner().invoke(main, [str(tmp_path / "in"), "-o", str(tmp_path / "a"), "-q"])
    assert r.exit_code == 0, r.output
    assert "1 whose ground is not at the model's mounting height" in r.output and "2.3" in r.output
    r = CliRunner().invoke(main, [str(tmp_path / "in"), "-o", str(tmp_path / "b"), "-q", "--sensor-height", "2.33"])
    assert r.exit_code == 0, r.output
    assert "ground" not in r.output
    a, b = read_label(tmp_path / "a" / "000000.label"), read_label(tmp_path / "b" / "000000.label")
    assert a.shape == b.shape and np.mean(a != b) > 0.01  # the height changes what the model sees
