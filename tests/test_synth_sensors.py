"""The sensor table of ``scan-synth --sensor``: each simulated sensor's beam pattern against its table.

The oracle is geometry: every return lies on its beam's ray (range noise, rough ground and
outliers move a point along its ray), so in the sensor frame a point's azimuth is its column's and,
for sensors whose beams leave one optical centre, its elevation is its beam's calibrated one.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner

from scan.synth import frame_seed, generate_scan
from scan.synth.sensors import DEFAULT_SENSOR, SENSORS, get_sensor
from scan.synth_cli import main

SEED = frame_seed(3, "00", 0)


@pytest.fixture(scope="module")
def scans() -> dict[str, object]:
    return {name: generate_scan(SEED, name) for name in SENSORS}


def _split(scan) -> np.ndarray:
    return (scan.labels & 0xFFFF).astype(np.int64)


def test_the_table_holds_the_published_layouts():
    t = SENSORS
    assert set(t) == {"HDL-64E", "HDL-32E", "VLP-16", "VLP-32C", "OS1-64", "OS1-128", "OS2-128", "Pandar128"}
    for s in t.values():
        assert np.all(np.diff(s.elevations_deg) < 0), s.name
    # Hand-checked against the datasheets' figures.
    np.testing.assert_allclose(t["HDL-32E"].elevations_deg, np.linspace(10.67, -30.67, 32), atol=0.011)
    np.testing.assert_allclose(t["VLP-16"].elevations_deg, np.arange(15, -16, -2))
    assert t["VLP-32C"].elevations[:3] == (15.0, 10.333, 7.0) and t["VLP-32C"].elevations[-1] == -25.0
    assert abs(t["VLP-32C"].min_spacing_deg - 1 / 3) < 1e-3
    assert t["OS1-64"].beams == 64 and t["OS1-128"].beams == t["OS2-128"].beams == t["Pandar128"].beams == 128
    assert abs(t["OS2-128"].elevations[0] - t["OS2-128"].elevations[-1] - 22.5) < 1e-9
    assert abs(t["Pandar128"].elevations[0] - 14.436) < 1e-9 and abs(t["Pandar128"].elevations[-1] + 25.016) < 1e-9
    assert t["HDL-64E"].beams == 64 and t["HDL-64E"].columns == 2048 and t["HDL-64E"].height_m == 1.73
    assert get_sensor("os1-64") is t["OS1-64"]
    with pytest.raises(ValueError, match="unknown sensor 'HDL-65'.*VLP-16"):
        get_sensor("HDL-65")


def test_the_default_sensor_is_the_scan_of_today():
    a, b = generate_scan(SEED), generate_scan(SEED, DEFAULT_SENSOR)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.labels, b.labels)


def _columns_on_grid(az: np.ndarray, columns: int) -> float:
    """Largest distance (in columns) of the azimuths of one beam from a grid of 2 pi / columns."""
    step = 2 * math.pi / columns
    k = (az - az[0]) / step
    return float(np.max(np.abs(k - np.round(k))))


@pytest.mark.parametrize("name", list(SENSORS))
def test_beam_pattern_matches_the_table(scans, name):
    spec, scan = SENSORS[name], scans[name]
    p = scan.points.astype(np.float64)
    horiz = np.hypot(p[:, 0], p[:, 1])
    el = np.degrees(np.arctan2(p[:, 2], horiz))
    az = np.arctan2(p[:, 1], p[:, 0])
    table = spec.elevations_deg
    if name == DEFAULT_SENSOR:
        # HDL-64E lasers sit 0.12-0.23 m above the origin: far away their rays look as from it.
        far = horiz > 30
        ring = np.argmin(np.abs(el[far, None] - table[None, :]), axis=1)
        assert np.abs(el[far] - table[ring]).max() < 0.15 + 0.23 / 30 * 57.3 + 0.01
        ok = far
        # Only the upper block reaches that far; the points come ring by ring, each from azimuth
        # -pi to pi, so the rings are counted where the azimuth starts again.
        assert spec.beams - 1 <= int(np.sum(np.diff(az) < -math.pi)) <= spec.beams + 2
        assert np.unique(ring).size >= 20
    else:
        ring = np.argmin(np.abs(el[:, None] - table[None, :]), axis=1)
        # Within the calibration spread (a third of the smallest gap) of its beam, never nearer another.
        assert np.abs(el - table[ring]).max() <= spec.min_spacing_deg / 3 + 1e-4
        ok = np.ones(el.shape, dtype=bool)
        rings = np.unique(ring)
        assert rings.size >= spec.beams - (2 if spec.beams <= 32 else 4), (rings.size, spec.beams)
    assert el[ok].max() <= table[0] + 0.5 and el[ok].min() >= table[-1] - 0.5
    counts = np.bincount(ring, minlength=spec.beams)
    assert counts.max() <= spec.columns
    # The densest beams return most of their columns (open sky and dropout take some; of the
    # HDL-64E only the returns past 30 m are counted).
    assert np.sort(counts)[-3] > 0.5 * spec.columns * (0.2 if name == DEFAULT_SENSOR else 1.0)
    # Each beam's returns lie on its column grid: 2 pi / columns apart. The HDL-64E's beams are
    # told apart by the order of the points (azimuth rises within a ring) rather than elevation.
    if name == DEFAULT_SENSOR:
        starts = np.r_[0, np.nonzero(np.diff(az) < 0)[0] + 1, az.size]
        runs = sorted((starts[i + 1] - starts[i], starts[i]) for i in range(starts.size - 1))[-5:]
        # A ring's last column can lie past +pi and so open the next run: its ends are left out.
        beams = [np.arange(a + 1, a + n - 1) for n, a in runs]
    else:
        beams = [np.nonzero(ring == r)[0] for r in np.argsort(counts)[-5:]]
    for sel in beams:
        assert _columns_on_grid(az[sel], spec.columns) < 0.02, name
        assert _columns_on_grid(az[sel], spec.columns + 7) > 0.2


@pytest.mark.parametrize("name", list(SENSORS))
def test_intensity_and_height_are_the_sensors(scans, name):
    spec, scan = SENSORS[name], scans[name]
    i = scan.points[:, 3].astype(np.float64)
    assert i.min() >= 0 and i.max() <= spec.intensity_max + 1e-6
    q = i / spec.intensity_step
    assert np.abs(q - np.round(q)).max() < 1e-3
    assert np.mean(i > spec.intensity_max * 0.3) > 0.01  # the whole unit is used, not KITTI's [0, 1]
    sem = _split(scan)
    p = scan.points
    # The road from where the lowest beam first reaches it (the OS2's at 10 m), 8 m further.
    r0 = spec.height_m / math.tan(math.radians(-spec.elevations[-1]))
    near = (sem == 40) & (np.hypot(p[:, 0], p[:, 1]) < max(r0, 2.5) + 8.0)
    a = np.c_[p[near, 0], p[near, 1], np.ones(int(near.sum()))].astype(np.float64)
    coef, *_ = np.linalg.lstsq(a, p[near, 2].astype(np.float64), rcond=None)
    assert abs(coef[2] + spec.height_m) < 0.15


def test_cli_writes_scans_of_the_sensor(tmp_path):
    from scan.runtime.io import read_bin

    out = tmp_path / "s"
    res = CliRunner().invoke(main, [str(out), "--frames", "1", "--seed", "3", "--sensor", "VLP-16"])
    assert res.exit_code == 0, res.output
    pts = read_bin(out / "sequences" / "00" / "velodyne" / "000000.bin")
    np.testing.assert_array_equal(pts, generate_scan(SEED, "VLP-16").points)
    res = CliRunner().invoke(main, [str(tmp_path / "t"), "--sensor", "VLP-17"])
    assert res.exit_code == 2 and "vlp-16" in res.output.lower()
