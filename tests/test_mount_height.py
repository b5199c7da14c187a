"""``scan-synth --mount-height``: sensors mounted at heights drawn from a range, recorded in ``synth.json``.

Oracles: the road-labelled returns of each generated scan (a least-squares plane through them gives
the sensor's height above the road, independently of the runtime's ground check), and the same
scans generated at the sensor's usual height.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from scan.runtime.io import read_bin, read_label
from scan.runtime.sensor_frame import ground_height
from scan.synth import ROAD, frame_seed, generate_scan
from scan.synth.dataset import mount_heights
from scan.synth_cli import main


def _road_plane_height(points: np.ndarray, labels: np.ndarray) -> float:
    """Height (m) of the sensor above the least-squares plane through the road returns 3-20 m away."""
    r = np.hypot(points[:, 0], points[:, 1])
    road = points[((labels & 0xFFFF) == ROAD) & (r > 3.0) & (r < 20.0), :3].astype(np.float64)
    a = np.c_[road[:, :2], np.ones(len(road))]
    return float(-np.linalg.lstsq(a, road[:, 2], rcond=None)[0][2])


def test_mount_heights_are_drawn_in_range_per_scan_or_per_drive():
    h = mount_heights(3, "00", 50, (1.5, 2.2))
    assert h.shape == (50,) and h.min() >= 1.5 and h.max() <= 2.2 and np.ptp(h) > 0.5
    np.testing.assert_array_equal(h, mount_heights(3, "00", 50, (1.5, 2.2)))  # stable
    assert not np.array_equal(h, mount_heights(3, "01", 50, (1.5, 2.2)))
    np.testing.assert_array_equal(h, np.round(h, 3))  # recorded to the millimetre, as drawn
    d = mount_heights(3, "00", 4, (1.5, 2.2), drive=True)
    assert np.all(d == d[0]) and 1.5 <= d[0] <= 2.2
    assert np.all(mount_heights(3, "00", 3, (1.9, 1.9)) == 1.9)
    for bad in ((2.2, 1.5), (0.2, 1.0), (1.5, float("nan"))):
        with pytest.raises(ValueError, match="mounting heights"):
            mount_heights(3, "00", 1, bad)


@pytest.mark.parametrize("sensor", ["VLP-16", "HDL-64E"])
def test_scan_synth_mounts_each_scan_at_its_drawn_height(tmp_path, sensor):
    r = CliRunner().invoke(main, [str(tmp_path), "-s", "00", "-n", "3", "--seed", "4", "--sensor", sensor,
                                  "--mount-height", "1.5:2.2", "-q"])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "synth.json").read_text())["sensor"]
    heights = meta["mount_heights_m"]["00"]
    assert meta["mount_height_range_m"] == [1.5, 2.2] and heights == mount_heights(4, "00", 3, (1.5, 2.2)).tolist()
    assert len(set(heights)) == 3
    for f, h in enumerate(heights):
        points = read_bin(tmp_path / "sequences" / "00" / "velodyne" / f"{f:06d}.bin")
        labels = read_label(tmp_path / "sequences" / "00" / "labels" / f"{f:06d}.label")
        assert abs(_road_plane_height(points, labels) - h) < 0.08, (f, h)
        assert abs(ground_height(points[:, :3]) - h) < 0.12, (f, h)


def test_scan_synth_mounts_a_drive_at_one_height(tmp_path):
    args = ["-s", "00", "-n", "2", "--seed", "4", "--sensor", "VLP-16", "--drive", "-q"]
    assert CliRunner().invoke(main, [str(tmp_path / "usual"), *args]).exit_code == 0
    r = CliRunner().invoke(main, [str(tmp_path / "drawn"), *args, "--mount-height", "1.5:2.2"])
    assert r.exit_code == 0, r.output
    usual = json.loads((tmp_path / "usual" / "synth.json").read_text())["sensor"]
    (h0, h1) = json.loads((tmp_path / "drawn" / "synth.json").read_text())["sensor"]["mount_heights_m"]["00"]
    assert "mount_heights_m" not in usual and h0 == h1
    for f in range(2):
        seqs = [tmp_path / t / "sequences" / "00" for t in ("usual", "drawn")]
        scans = [(read_bin(s / "velodyne" / f"{f:06d}.bin"), read_label(s / "labels" / f"{f:06d}.label")) for s in seqs]
        # The same drive, the sensor moved up by the difference: the road drops by as much.
        lift = _road_plane_height(*scans[1]) - _road_plane_height(*scans[0])
        assert abs(lift - (h0 - usual["height_m"])) < 0.05, (f, lift)


def test_scans_without_the_option_are_those_of_the_usual_height(tmp_path):
    r = CliRunner().invoke(main, [str(tmp_path), "-s", "00", "-n", "1", "--seed", "4", "--sensor", "VLP-16", "-q"])
    assert r.exit_code == 0, r.output
    np.testing.assert_array_equal(read_bin(tmp_path / "sequences" / "00" / "velodyne" / "000000.bin"),
                                  generate_scan(frame_seed(4, "00", 0), "VLP-16").points)


def test_scan_synth_refuses_a_bad_mount_height(tmp_path):
    for bad in ("2.2:1.5", "abc", "1:2:3", "0.3"):
        r = CliRunner().invoke(main, [str(tmp_path / "x"), "--mount-height", bad, "-q"])
        assert r.exit_code == 2 and "--mount-height" in r.output, (bad, r.output)
    assert not (tmp_path / "x").exists()
    (tmp_path / "seq" / "velodyne").mkdir(parents=True)
    r = CliRunner().invoke(main, ["--bag", str(tmp_path / "d.mcap"), "--from", str(tmp_path / "seq"),
                                  "--mount-height", "2.0", "-q"])
    assert r.exit_code == 2 and "--mount-height applies to generated scans" in r.output
