"""The compiled ground check (``_postprocess_c.ground_height``) against its numpy reference.

Oracle: ``sensor_frame.ground_height_numpy``, run on the same points. The heights must agree to
1e-6 m and be None on the same scans, so that the warning decision is the same: synthetic scans of
several sensors at several heights, tilted, with sparse returns below the road, lattice points on
the sectors' edges and the axes (signed zeros too), an empty ring, too few points, NaN, infinite and
huge coordinates, strided and many-column arrays; and the real scans where they are present.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from compiled_path import require_compiled_searches
from helpers import NO_SAMPLE, REAL_SCAN, SAMPLE_ROOT

from scan.runtime import cleanup, sensor_frame
from scan.runtime.sensor_frame import GROUND_SECTORS, SensorFrame, ground_height, ground_height_numpy
from scan.synth import frame_seed, generate_scan
from scan.synth.sensors import SENSORS


@pytest.fixture(autouse=True)
def _compiled() -> None:
    require_compiled_searches()


def _agree(xyz: np.ndarray, min_points: int = 200) -> float | None:
    """The compiled height of xyz, asserted equal to numpy's to 1e-6 m (or both None)."""
    got, want = ground_height(xyz, min_points), ground_height_numpy(xyz, min_points)
    assert (got is None) == (want is None), (got, want)
    if want is not None:
        assert abs(got - want) <= 1e-6, (got, want)
    return got


def _tilt(xyz: np.ndarray, degrees: float, axis: int) -> np.ndarray:
    """xyz rotated by ``degrees`` about the x (axis 0) or y (axis 1) axis, as float32."""
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) if axis == 0 else np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return (xyz.astype(np.float64) @ rot.T).astype(np.float32)


@pytest.mark.parametrize("name", ["HDL-64E", "VLP-16", "OS1-64", "Pandar128"])
def test_synthetic_sensors_at_several_heights_and_tilts(name):
    xyz = generate_scan(frame_seed(21, "00", 0), name).points[:, :3]
    for lift in (-0.8, 0.0, 0.45, 1.6):
        h = _agree(xyz - np.float32([0, 0, lift]))
        assert abs(h - SENSORS[name].height_m - lift) < 0.12, (name, lift, h)
    for degrees, axis in ((4.0, 0), (-6.0, 1)):
        _agree(_tilt(xyz, degrees, axis))


def test_sparse_returns_below_the_road_and_clutter():
    rng = np.random.default_rng(5)
    x, y = rng.uniform(-20, 20, (2, 30000))
    road = np.c_[x, y, -1.6 + 0.03 * x + rng.normal(0, 0.02, x.size)]
    car = np.c_[rng.uniform(4, 12, 6000), rng.uniform(-3, 3, 6000), rng.uniform(-1.5, 0.4, 6000)]
    r, a = rng.uniform(3, 15, 4000), rng.uniform(-np.pi, np.pi, 4000)
    ghosts = np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-4.0, -1.9, 4000)]
    pts = rng.permutation(np.r_[road, car, ghosts]).astype(np.float32)
    assert abs(_agree(pts) - 1.6) < 0.03
    for min_points in (1, 7, 5000, 40000):
        _agree(pts, min_points)


def _edge_points(rng: np.random.Generator, n_per_edge: int) -> np.ndarray:
    """float32 points in the ring on every sector edge (as float32 rounds them) and the axes, with
    signed zeros, at heights spread over 2 m so that no plane holds half of them."""
    rays = []
    for k in range(GROUND_SECTORS):
        angle = -math.pi + k * 2 * math.pi / GROUND_SECTORS
        r = rng.uniform(3.0, 15.0, n_per_edge)
        rays.append(np.c_[r * math.cos(angle), r * math.sin(angle)])
    xy = np.concatenate(rays).astype(np.float32)
    axis = np.r_[3.0, 6.0, 10.0, 15.0, rng.uniform(3, 15, 40)].astype(np.float32)
    zero = np.zeros_like(axis)
    signed = np.r_[np.c_[-axis, zero], np.c_[-axis, -zero], np.c_[axis, -zero], np.c_[zero, axis],
                   np.c_[-zero, -axis], np.c_[zero, -axis]]
    xy = np.r_[xy, signed, np.c_[axis, axis], np.c_[-axis, axis]]
    z = -1.7 + np.round(rng.uniform(-1.0, 1.0, xy.shape[0]), 1)  # heights on the 0.1 m bin lattice
    return np.c_[xy, z].astype(np.float32)


def _ring_count(xyz: np.ndarray) -> int:
    """How many points lie 3-15 m from the sensor (all within the height range here)."""
    r2 = (xyz[:, :2].astype(np.float64) ** 2).sum(axis=1)
    return int(np.count_nonzero((r2 >= 9.0) & (r2 <= 225.0)))


def test_lattice_points_on_sector_edges_and_axes():
    """Where a single point's cell matters, points on the edges, the axes and the ring's radii go
    where numpy puts them. With min_points at the ring's count and no plane holding half of the
    points, no refit runs: the height is that of the cells' plane, which every point's cell moves
    (one point turned 1e-4 rad across an edge moves it by up to 1e-4 m)."""
    rng = np.random.default_rng(8)
    pts = _edge_points(rng, 400)
    x, y = np.meshgrid(np.arange(-15, 16, 1.0), np.arange(-15, 16, 1.0))  # an integer lattice with its axes
    lattice = np.c_[x.ravel(), y.ravel(), -1.7 + 0.1 * (x.ravel() % 7)].astype(np.float32)
    for scan in (pts, np.r_[pts, lattice], np.r_[lattice, pts]):
        assert _agree(scan, min_points=_ring_count(scan)) is not None
        assert _agree(scan, min_points=50) is not None


def test_empty_ring_few_points_and_bad_coordinates():
    rng = np.random.default_rng(2)
    assert _agree(np.zeros((0, 3), np.float32)) is None
    near = np.c_[rng.uniform(-2, 2, (5000, 2)), np.full(5000, -1.7)].astype(np.float32)  # inside 3 m
    far = np.c_[rng.uniform(16, 40, (5000, 2)), np.full(5000, -1.7)].astype(np.float32)  # past 15 m
    assert _agree(np.r_[near, far]) is None
    x, y = rng.uniform(-14, 14, (2, 3000))
    flat = np.c_[x, y, np.full(x.size, -1.7)].astype(np.float32)
    assert _agree(flat[:150]) is None  # too few ring points to say
    assert _agree(flat[:, :3] * np.float32([1, 1, 0]) + np.float32([0, 0, 6.0])) is None  # above the height range
    bad = np.array([[5, 0, 1e7], [5, 1, -1e9], [np.nan, 1, 1], [4, np.inf, 0], [4, 4, np.nan], [1e30, 1e30, -1.7],
                    [-3e38, 3e38, 0], [5, 5, -np.inf]], dtype=np.float32)
    for scan in (np.r_[bad, flat], np.r_[flat, bad], np.tile(bad, (200, 1))):
        _agree(scan)
    one_sector = flat[(flat[:, 1] > 0.01 * flat[:, 0]) & (flat[:, 1] < 0.3 * flat[:, 0])]  # 3 cells: too few
    assert _agree(np.repeat(one_sector, 4, axis=0), min_points=20) is None


def test_strided_wide_and_other_dtype_arrays():
    scan = generate_scan(frame_seed(22, "00", 1), "HDL-64E").points
    five = np.c_[scan, scan[:, :1]].astype(np.float32)
    h = _agree(scan[:, :3])
    assert _agree(five) == h and _agree(five[:, :3]) == h  # any column count, any row stride
    assert _agree(np.asfortranarray(scan[:, :3])) == h
    _agree(scan[::-1, :3])  # negative strides: another stride phase, its own numpy answer
    assert ground_height(scan[:, :3].astype(np.float64)) == ground_height_numpy(scan[:, :3])  # float64: numpy
    big = np.tile(scan, (4, 1))  # past the 30,000 points read: a stride of 4 rows
    _agree(big[:, :3])


def test_the_warning_is_the_same_on_either_path(monkeypatch):
    xyz = generate_scan(frame_seed(23, "00", 0), "VLP-16").points[:, :3]
    frame = SensorFrame.build(None)
    for lift in (0.0, -0.2, 0.3, -0.6):
        lifted = xyz - np.float32([0, 0, lift])
        compiled = frame.check_ground(lifted, "scan")
        monkeypatch.setattr(cleanup, "_compiled", None)
        assert sensor_frame.compiled_kernels() is None
        assert frame.check_ground(lifted, "scan") == compiled, lift
        monkeypatch.undo()


KITTI360 = sorted((SAMPLE_ROOT.parent / "kitti360-sample" / "sequences" / "00" / "velodyne").glob("*.bin"))
OTHER = sorted((SAMPLE_ROOT.parent / "other-sensors").glob("*.bin"))


@pytest.mark.skipif(not REAL_SCAN.is_file(), reason=NO_SAMPLE)
def test_real_scans():
    """The real sample, the KITTI-360 scans and the other sensors' scans (where they are present)."""
    for path in [REAL_SCAN, *KITTI360, *OTHER]:
        cols = 5 if path.name.endswith(".pcd.bin") else 4
        xyz = np.fromfile(path, dtype=np.float32).reshape(-1, cols)[:, :3]
        assert _agree(xyz) is not None, path.name


def test_the_kernel_refuses_constants_it_cannot_follow():
    """Sectors that do not split each quadrant, more radii than it holds, height bins past uint16:
    a clear error, not a wrong height."""
    from scan.runtime.sensor_frame import _GROUND_PARAMS

    kernel = cleanup.compiled_kernels().ground_height
    xyz = generate_scan(frame_seed(24, "00", 0), "VLP-16").points[:, :3]
    assert kernel(xyz, 200, _GROUND_PARAMS) == pytest.approx(ground_height_numpy(xyz), abs=1e-6)
    sectors = _GROUND_PARAMS.copy()
    sectors[5] = 10  # GROUND_SECTORS
    fine_bins = _GROUND_PARAMS.copy()
    fine_bins[6] = 1e-5  # GROUND_BIN_M
    for bad in (sectors, fine_bins, _GROUND_PARAMS[:-1], np.r_[_GROUND_PARAMS[:14], 9, np.arange(9.0), 0]):
        with pytest.raises(ValueError, match="malformed parameter array"):
            kernel(xyz, 200, bad)
    with pytest.raises(ValueError, match="float32"):
        kernel(xyz.astype(np.float64), 200, _GROUND_PARAMS)
