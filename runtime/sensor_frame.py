"""The sensor frame in the runtime contract: where the model expects its sensor, and where yours is.

A model is trained with its sensor at one mounting height (its metadata's
``input.frame.mounting_height_m``; 1.73 m, SemanticKITTI's, when a file does not say). Points of
a sensor mounted elsewhere are moved into the model's frame before pre-processing and the
coordinates the result carries (centroids, the points objects are measured on) are moved back:

* ``sensor_height`` (m above the road): the points are raised by ``sensor_height - model height``;
* ``sensor_pose``: a 4x4 vehicle-from-sensor transform, the vehicle frame on the road (z = 0 on
  the ground, x forward, z up); the points go through it, then down by the model's height.

Either way the ground of each scan is checked: ``ground_height`` fits the road under the sensor
(a plane through the lowest dense height mode of each cell of the ring 3-15 m around it, moved to
the ring's lowest dense level and refitted on the returns near it), and a scan whose ground lies
more than ``GROUND_TOLERANCE_M`` from the model's height gets a warning naming the scan and the
height found.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from .cleanup import compiled_kernels

#: Mounting height (m) of a model whose metadata gives none: SemanticKITTI's HDL-64E.
DEFAULT_MODEL_HEIGHT_M = 1.73
#: How far (m) a scan's ground may lie from the model's height before it gets a warning: the
#: heights a model sees in training (``--randomise`` moves the sensor by up to 0.15 m) plus what
#: ``ground_height`` is off by on real scans at a known height (up to 0.08 m on the HDL-64E scans).
GROUND_TOLERANCE_M = 0.25
#: The words every ground warning holds (``scan-infer`` counts those scans apart).
GROUND_WARNING = "the ground lies"
#: Horizontal ring (m) around the sensor the ground is read in: past the car body, near enough
#: that the road dominates the lowest returns.
GROUND_RING_M = (3.0, 15.0)
#: Heights (m, sensor frame) a ring point is read at: the road of a sensor up to 10 m high, and
#: no far outlier that would stretch the height bins.
GROUND_Z_RANGE_M = (-10.0, 5.0)
#: The ring's cells: azimuth sectors (a multiple of 4, at most 64: the compiled check splits each
#: quadrant) by range bands (m, at most 8 radii); each gives one ground sample.
GROUND_SECTORS = 12
GROUND_CELL_RADII_M = (3.0, 6.0, 10.0, 15.0)
#: Height bins (m) of a cell, and the share of its fullest bin that makes a bin dense.
GROUND_BIN_M = 0.1
GROUND_DENSE_FRACTION = 0.3
#: Height bins (m) of the ring's returns around the cells' plane, for its lowest dense level.
GROUND_LEVEL_BIN_M = 0.05
#: Fewest returns a cell needs to count, fewest cells a plane needs.
GROUND_CELL_MIN_POINTS = 20
GROUND_MIN_CELLS = 4
#: Bands (m) around the plane within which a cell counts, narrowing as the plane settles.
GROUND_CELL_BANDS_M = (0.5, 0.3, 0.2)
#: Heights (m) around the cells' plane the ring's lowest dense level is looked for in (+-).
GROUND_LEVEL_WINDOW_M = 0.5
#: The final plane is refitted this many times on the returns within GROUND_NEAR_M (m) of it.
GROUND_REFITS = 2
GROUND_NEAR_M = 0.15
#: Most points the check reads (a stride over the scan): a plane needs no more.
GROUND_MAX_POINTS = 30_000
#: The constants above in the layout the compiled check takes (``_postprocess_c.ground_height``).
_GROUND_PARAMS = np.array([*GROUND_RING_M, *GROUND_Z_RANGE_M, GROUND_MAX_POINTS, GROUND_SECTORS, GROUND_BIN_M,
                           GROUND_DENSE_FRACTION, GROUND_LEVEL_BIN_M, GROUND_LEVEL_WINDOW_M, GROUND_NEAR_M,
                           GROUND_REFITS, GROUND_CELL_MIN_POINTS, GROUND_MIN_CELLS, len(GROUND_CELL_RADII_M),
                           *GROUND_CELL_RADII_M, len(GROUND_CELL_BANDS_M), *GROUND_CELL_BANDS_M], dtype=np.float64)


def model_height(frame: dict | None) -> float:
    """The mounting height (m) a model's ``input.frame`` section declares, 1.73 m when absent."""
    value = (frame or {}).get("mounting_height_m")
    return DEFAULT_MODEL_HEIGHT_M if value is None else float(value)


def _plane(q: np.ndarray) -> np.ndarray:
    """(a, b, c) of the least-squares plane z = a x + b y + c through q (float64[M, 3])."""
    a = np.c_[q[:, 0], q[:, 1], np.ones(q.shape[0])]
    return np.linalg.solve(a.T @ a + 1e-9 * np.eye(3), a.T @ q[:, 2])


def _residual(q: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """|z - plane(x, y)| (m) of q float64[M, 3] against the plane (a, b, c)."""
    return np.abs(q[:, 0] * coef[0] + q[:, 1] * coef[1] + coef[2] - q[:, 2])


def _cell_grounds(q: np.ndarray) -> np.ndarray:
    """One ground sample per cell of the ring: float64[K, 3], the mean point of each cell's lowest
    dense height mode.

    q: float64[M, 3] ring points. Cells are ``GROUND_SECTORS`` azimuth sectors by the radii
    ``GROUND_CELL_RADII_M``; heights are binned by ``GROUND_BIN_M``. A cell's ground is its lowest
    bin holding at least ``GROUND_DENSE_FRACTION`` of its fullest bin (with the bin above it, so a
    surface split by a bin edge is read whole): sparse returns below the road (multipath, noise)
    are not dense, and walls, cars and vegetation stand on the ground, above it.
    """
    sector = ((np.arctan2(q[:, 1], q[:, 0]) + np.pi) * (GROUND_SECTORS / (2 * np.pi))).astype(np.int64)
    sector = np.minimum(sector, GROUND_SECTORS - 1)
    ring = np.searchsorted(GROUND_CELL_RADII_M[1:-1], np.hypot(q[:, 0], q[:, 1]))
    cell = sector * (len(GROUND_CELL_RADII_M) - 1) + ring
    n_cells = GROUND_SECTORS * (len(GROUND_CELL_RADII_M) - 1)
    z0 = float(q[:, 2].min())
    zbin = ((q[:, 2] - z0) / GROUND_BIN_M).astype(np.int64)
    n_bins = int(zbin.max()) + 2
    key = cell * n_bins + zbin
    counts = np.bincount(key, minlength=n_cells * n_bins).reshape(n_cells, n_bins)
    dense = counts >= np.maximum(GROUND_DENSE_FRACTION * counts.max(axis=1, keepdims=True), 1)
    low = np.argmax(dense, axis=1)  # the lowest dense bin of each cell
    full = counts.sum(axis=1) >= GROUND_CELL_MIN_POINTS
    mode_key = np.arange(n_cells) * n_bins + low
    take = full[cell] & ((key == mode_key[cell]) | (key == mode_key[cell] + 1))
    n = np.bincount(cell[take], minlength=n_cells)
    sums = np.stack([np.bincount(cell[take], weights=q[take, k], minlength=n_cells) for k in range(3)], axis=1)
    keep = n > 0
    return sums[keep] / n[keep, None]


def _robust_plane(cells: np.ndarray) -> np.ndarray:
    """(a, b, c) of a plane through most of the cell grounds float64[K, 3]: from a level plane at
    their median height, refitted on the cells within a shrinking band of it, so that a ditch, a
    raised lawn or a car filling a cell does not move the plane."""
    coef = np.array([0.0, 0.0, float(np.median(cells[:, 2]))])
    for band in GROUND_CELL_BANDS_M:
        inl = cells[_residual(cells, coef) < band]
        if inl.shape[0] < GROUND_MIN_CELLS:
            break
        coef = _plane(inl)
    return coef


def _lowest_dense_level(q: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """The plane (a, b, c) moved along z to the lowest dense level of the ring points q float64[M, 3]
    around it (within +-``GROUND_LEVEL_WINDOW_M``): the road, where raised sidewalks and lawns
    outnumber it in the ring and pulled the cells' plane up to them. Dense: a ``GROUND_LEVEL_BIN_M``
    bin holding at least ``GROUND_DENSE_FRACTION`` of the fullest."""
    d = q[:, 2] - (q[:, 0] * coef[0] + q[:, 1] * coef[1] + coef[2])
    d = d[np.abs(d) < GROUND_LEVEL_WINDOW_M]
    if d.size == 0:
        return coef
    counts = np.bincount(((d + GROUND_LEVEL_WINDOW_M) / GROUND_LEVEL_BIN_M).astype(np.int64))
    lowest = int(np.argmax(counts >= GROUND_DENSE_FRACTION * counts.max()))
    return coef + np.array([0.0, 0.0, GROUND_LEVEL_BIN_M * (lowest + 0.5) - GROUND_LEVEL_WINDOW_M])


def ground_height(xyz: np.ndarray, min_points: int = 200) -> float | None:
    """Height (m) of the sensor above the ground under it, or None when too few returns are near.

    xyz: float[N, 3] metres in the sensor frame (z up). In the ring 3-15 m around the sensor, each
    cell (azimuth sector by range band) gives the mean point of its lowest dense height mode; a
    plane is fitted to those cells robustly (the cells far from it are dropped), moved down to the
    lowest dense level of the ring's returns around it, then refitted on the returns within 0.15 m
    of it (twice); the result is -c of z = a x + b y + c. A sloped street or a tilted sensor moves
    the plane, not its height under the sensor; sparse returns below the road, walls, cars, curbs
    and raised sidewalks do not. At most ~30,000 points are read (a stride over the scan): a
    plane needs no more.

    float32 points (any strides) go to the compiled kernel (``_postprocess_c``, a fraction of a
    millisecond) when it is built: it selects the points, sectors and bins numpy does and gives its
    height to rounding (1e-12 m); otherwise, and for other dtypes, ``ground_height_numpy`` runs.
    """
    arr = np.asarray(xyz)
    kernels = compiled_kernels()
    if (kernels is not None and arr.dtype == np.float32 and arr.ndim == 2 and arr.shape[1] >= 3
            and min_points >= 1):
        return kernels.ground_height(arr, int(min_points), _GROUND_PARAMS)
    return ground_height_numpy(arr, min_points)


def ground_height_numpy(xyz: np.ndarray, min_points: int = 200) -> float | None:
    """``ground_height`` in numpy: the reference of the compiled kernel and its fallback (a few ms)."""
    p = np.asarray(xyz)[:, :3]
    p = p[:: max(1, p.shape[0] // GROUND_MAX_POINTS)].astype(np.float64)  # float32 squares of far points overflow
    r2 = p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1]
    lo, hi = GROUND_RING_M
    q = p[(r2 >= lo * lo) & (r2 <= hi * hi) & (p[:, 2] > GROUND_Z_RANGE_M[0]) & (p[:, 2] < GROUND_Z_RANGE_M[1])]
    if q.shape[0] < min_points:
        return None
    cells = _cell_grounds(q)
    if cells.shape[0] < GROUND_MIN_CELLS:
        return None
    coef = _lowest_dense_level(q, _robust_plane(cells))
    for _ in range(GROUND_REFITS):
        near = _residual(q, coef) < GROUND_NEAR_M
        if near.sum() < min_points // 2:
            break
        coef = _plane(q[near])
    return float(-coef[2])


@dataclass(frozen=True)
class SensorFrame:
    """How points of the user's sensor reach the model's frame.

    model_height_m: what the model expects. model_from_sensor: float64[4, 4] (identity when the
    user gave neither height nor pose: the sensor is taken to sit where the model expects it).
    """

    model_height_m: float
    model_from_sensor: np.ndarray

    @classmethod
    def build(cls, frame: dict | None, sensor_height: float | None = None,
              sensor_pose: np.ndarray | None = None) -> SensorFrame:
        """From the model's ``input.frame`` and the user's height (m) or vehicle-from-sensor pose."""
        h_model = model_height(frame)
        if sensor_height is not None and sensor_pose is not None:
            raise ValueError("give the sensor's height or its pose, not both")
        base = np.eye(4)
        if sensor_pose is not None:
            base = np.asarray(sensor_pose, dtype=np.float64)
            if base.shape != (4, 4) or not np.isfinite(base).all():
                raise ValueError(f"sensor_pose must be a finite 4x4 matrix, got shape {base.shape}")
            rot = base[:3, :3]
            if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0 or \
                    not np.allclose(base[3], [0, 0, 0, 1]):
                raise ValueError("sensor_pose must be a rigid transform (a rotation and a translation)")
        elif sensor_height is not None:
            if not np.isfinite(sensor_height) or not 0.0 < float(sensor_height) < 10.0:
                raise ValueError(f"sensor_height must be in (0, 10) m, got {sensor_height}")
            base[2, 3] = float(sensor_height)
        else:
            base[2, 3] = h_model
        down = np.eye(4)
        down[2, 3] = -h_model
        return cls(h_model, down @ base)

    @functools.cached_property
    def identity(self) -> bool:
        """Whether the transform is exactly the identity (asked three times a scan: computed once)."""
        return bool(np.array_equal(self.model_from_sensor, np.eye(4)))

    def to_model(self, points: np.ndarray) -> np.ndarray:
        """points float32[N, >=4] in the user's sensor frame -> the same in the model's frame (a new
        array; the other columns unchanged)."""
        if self.identity:
            return points
        t = self.model_from_sensor
        out = points.copy()
        out[:, :3] = (points[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(points.dtype)
        return out

    def to_sensor(self, xyz: np.ndarray) -> np.ndarray:
        """float[M, 3] model-frame points -> float32[M, 3] in the user's sensor frame."""
        if self.identity:
            return xyz
        inv = np.linalg.inv(self.model_from_sensor)
        return (np.asarray(xyz, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)

    def check_ground(self, model_xyz: np.ndarray, name: str) -> str | None:
        """A warning naming ``name`` when the ground of the model-frame points float[N, 3] lies more
        than ``GROUND_TOLERANCE_M`` from the model's height; None when it fits or cannot be read."""
        h = ground_height(model_xyz)
        if h is None or abs(h - self.model_height_m) <= GROUND_TOLERANCE_M:
            return None
        told = "" if self.identity else " after the given sensor height/pose"
        return (f"{name}: {GROUND_WARNING} {h:.2f} m below the sensor{told}, the model expects "
                f"{self.model_height_m:.2f} m: give the sensor's mounting height (sensor_height=..., "
                f"scan-infer --sensor-height) or its pose")


def result_to_sensor(result, frame: SensorFrame):
    """``result`` (a ``predictor.PanopticResult``) with its coordinates (centroids, the in-range
    points objects are measured on) moved from the model's frame back to the user's sensor frame."""
    if frame.identity:
        return result
    c = np.asarray(result.centroids, dtype=np.float64).reshape(-1, 2)
    # Centroids are on the model's ground plane (bird's-eye view): back with z on it.
    c3 = np.c_[c, np.full(c.shape[0], -frame.model_height_m)]
    return dataclasses.replace(result, in_range_xyz=frame.to_sensor(result.in_range_xyz),
                               centroids=frame.to_sensor(c3)[:, :2].astype(np.float32))
