"""``scan-infer BAG --track``: poses from a bag's /tf (scan.runtime.bag_tf) and the tracked labels,
against the sequence path (``scan-infer SEQUENCES --track`` with poses.txt), which test_tracking
checks on hand-built drives."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from scan.runtime.bag_tf import TransformTree, matrix_quaternion, quaternion_matrix

pytest.importorskip("rosbags", reason="the ros extra (rosbags) is not installed")

from scan.runtime.cli import main  # noqa: E402
from scan.synth_bag import STAMP_LAG_NS, START_NS, write_drive  # noqa: E402


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation about a unit axis by Rodrigues' formula (the oracle of the quaternion code)."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    p = np.eye(4)
    p[:3, :3] = _rodrigues(np.array([0.0, 0.0, 1.0]), yaw)
    p[:2, 3] = x, y
    return p


def test_quaternions_round_trip_and_match_rodrigues() -> None:
    rng = np.random.default_rng(0)
    for angle in [0.0, 1e-9, 0.3, math.pi / 2, math.pi - 1e-7, math.pi, *rng.uniform(0, math.pi, 20)]:
        axis = rng.normal(size=3)
        r = _rodrigues(axis, angle)
        x, y, z, w = matrix_quaternion(r)
        half = angle / 2
        k = axis / np.linalg.norm(axis)
        expected = np.r_[k * math.sin(half), math.cos(half)]
        assert np.allclose([x, y, z, w], expected, atol=1e-7) or np.allclose([x, y, z, w], -expected, atol=1e-7)
        np.testing.assert_allclose(quaternion_matrix(x, y, z, w), r, atol=1e-9)
    with pytest.raises(ValueError, match="quaternion"):
        quaternion_matrix(0, 0, 0, 0)


def test_transform_chain_is_composed_and_interpolated() -> None:
    """odom → base_link moves 1 m in x per 100 ms; base_link → lidar is static (one transform):
    the lidar's pose is their product, the translation interpolated between two stamps."""
    mount = _pose(0.5, 0.0, 0.1)
    tree = TransformTree([("odom", "base_link", k * 100, _pose(float(k), 0.0, 0.0)) for k in (2, 0, 1)]
                         + [("base_link", "lidar", 0, mount)])
    assert tree.root("lidar") == "odom" and tree.root("/lidar") == "odom" and tree.root("camera") is None
    np.testing.assert_allclose(tree.pose("lidar", 100), _pose(1.0, 0.0, 0.0) @ mount, atol=1e-12)
    np.testing.assert_allclose(tree.pose("lidar", 150), _pose(1.5, 0.0, 0.0) @ mount, atol=1e-12)
    np.testing.assert_allclose(tree.pose("lidar", 900), _pose(2.0, 0.0, 0.0) @ mount, atol=1e-12)
    assert tree.pose("camera", 0) is None
    with pytest.raises(ValueError, match="loop"):
        TransformTree([("a", "b", 0, np.eye(4)), ("b", "a", 0, np.eye(4))]).pose("a", 0)


@pytest.mark.parametrize("name", ["drive.mcap", "drive.bag"])
def test_written_poses_read_back_at_the_cloud_stamps(tmp_path, tiny_scans, name) -> None:
    poses = [_pose(1.5 * k, 0.2 * k, 0.05 * k) for k in range(3)]
    write_drive(tmp_path / name, [s[::4] for s in tiny_scans[:3]], poses=poses)
    tree = TransformTree.from_bag(tmp_path / name)
    for k, p in enumerate(poses):
        np.testing.assert_allclose(tree.pose("lidar", START_NS + k * 100_000_000 - STAMP_LAG_NS), p, atol=1e-9)


def _moving_drive(scan: np.ndarray, frames: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The scan seen from a sensor driving 1 m a scan along x: (scans in the sensor frame, poses)."""
    scans, poses = [], []
    for k in range(frames):
        s = scan.copy()
        s[:, 0] -= 1.0 * k
        scans.append(s)
        poses.append(_pose(1.0 * k, 0.0, 0.0))
    return scans, poses


def _sequence(root, scans, poses) -> None:
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for k, s in enumerate(scans):
        s.astype(np.float32).tofile(seq / "velodyne" / f"{k:06d}.bin")
    if poses is not None:
        (seq / "poses.txt").write_text("".join(" ".join(f"{v:.12e}" for v in p[:3].ravel()) + "\n" for p in poses))
    (seq / "times.txt").write_text("".join(f"{0.1 * k:.6f}\n" for k in range(len(scans))))


@pytest.mark.parametrize("with_tf", [True, False])
def test_bag_track_gives_the_labels_of_the_sequence_path(tmp_path, small_scans, with_tf) -> None:
    """The same drive as a bag (poses on /tf, or none) and as a sequence (poses.txt, or none):
    ``--track`` writes the same labels, and the objects carry track id, age and velocity."""
    scans, poses = _moving_drive(small_scans[0], 4)
    bag = tmp_path / "drive.mcap"
    write_drive(bag, [s.copy() for s in scans], poses=poses if with_tf else None)
    _sequence(tmp_path / "data", [s * np.float32([1, 1, 1, 255]) for s in scans], poses if with_tf else None)
    scale = str(1 / 255)
    r = CliRunner().invoke(main, [str(bag), "-o", str(tmp_path / "bag_out"), "--track", "--objects",
                                  "--intensity-scale", scale], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert ("world frame (odom" if with_tf else "sensor frame") in r.output and "tracking" in r.output
    r = CliRunner().invoke(main, [str(tmp_path / "data"), "--sequences", "00", "-o", str(tmp_path / "seq_out"),
                                  "--track", "--intensity-scale", scale], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    got = sorted((tmp_path / "bag_out").glob("*.label"))
    assert len(got) == 4
    for k, f in enumerate(got):
        seq_label = np.fromfile(tmp_path / "seq_out" / "sequences" / "00" / "predictions" / f"{k:06d}.label",
                                dtype=np.uint32)
        np.testing.assert_array_equal(np.fromfile(f, dtype=np.uint32), seq_label)
    assert (np.fromfile(got[-1], dtype=np.uint32) >> 16).max() > 0, "no object: the test would test nothing"
    objs = json.loads(got[-1].with_suffix(".json").read_text())
    assert objs and all(o["track_id"] == o["id"] and len(o["velocity"]) == 3 for o in objs)
    # world frame: the scene stands still; sensor frame: it comes at the sensor at 10 m/s
    vx = np.median([o["velocity"][0] for o in objs if o["age"] >= 2])
    assert abs(vx - (0.0 if with_tf else -10.0)) < 1.5
