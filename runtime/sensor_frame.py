"""The sensor frame in the runtime contract: where the model expects its sensor, and where yours is.

A model is trained with its sensor at one mounting height (its metadata's
``input.frame.mounting_height_m``; 1.73 m, SemanticKITTI's, when a file does not say). Points of
a sensor mounted elsewhere are moved into the model's frame before pre-processing and the
coordinates the result carries (centroids, the points objects are measured on) are moved back:

* ``sensor_height`` (m above the road): the points are raised by ``sensor_height - model height``;
* ``sensor_pose``: a 4x4 vehicle-from-sensor transform, the vehicle frame on the road (z = 0 on
  the ground, x forward, z up); the points go through it, then down by the model's height.

Either way the ground of each scan is checked: ``ground_height`` fits the road under the sensor
(a plane through the lowest returns 3-15 m around it, refitted on its inliers), and a scan whose
ground lies more than ``GROUND_TOLERANCE_M`` from the model's height gets a warning naming the
scan and the height found.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

#: Mounting height (m) of a model whose metadata gives none: SemanticKITTI's HDL-64E.
DEFAULT_MODEL_HEIGHT_M = 1.73
#: How far (m) a scan's ground may lie from the model's height before it gets a warning.
GROUND_TOLERANCE_M = 0.25
#: The words every ground warning holds (``scan-infer`` counts those scans apart).
GROUND_WARNING = "the ground lies"
#: Horizontal ring (m) around the sensor the ground is read in: past the car body, near enough
#: that the road dominates the lowest returns.
GROUND_RING_M = (3.0, 15.0)
#: About how many points of a scan ``ground_height`` reads (every k-th).
GROUND_SAMPLE = 8_000


def model_height(frame: dict | None) -> float:
    """The mounting height (m) a model's ``input.frame`` section declares, 1.73 m when absent."""
    value = (frame or {}).get("mounting_height_m")
    return DEFAULT_MODEL_HEIGHT_M if value is None else float(value)


def _plane(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(a, b, c) of the least-squares plane z = a x + b y + c through the points (x, y, z)
    (float64[M] each), from its normal equations (nine dot products of contiguous columns)."""
    sx, sy, xy = x.sum(), y.sum(), x @ y
    normal = np.array([[x @ x, xy, sx], [xy, y @ y, sy], [sx, sy, float(x.shape[0])]])
    return np.linalg.solve(normal + 1e-9 * np.eye(3), np.array([x @ z, y @ z, z.sum()]))


def ground_height(xyz: np.ndarray, min_points: int = 200) -> float | None:
    """Height (m) of the sensor above the ground under it, or None when too few returns are near.

    xyz: float[N, 3] metres in the sensor frame (z up). Fits z = a x + b y + c to the lowest 30 %
    of the points 3-15 m away horizontally, refits on those within 0.15 m of the plane (twice),
    and returns -c. A sloped street or a tilted sensor moves the plane, not its height under the
    sensor; walls, cars and curbs stay out of the lowest returns near the car. At most about
    ``GROUND_SAMPLE`` points are read (a stride over the scan): a plane through a few thousand road
    returns is good to a millimetre, and the check, which runs on every scan, stays well under one.
    """
    p = np.asarray(xyz)[:: max(1, np.shape(xyz)[0] // GROUND_SAMPLE)]
    # Contiguous float64 columns (float32 squares of far points overflow).
    x, y, z = (p[:, k].astype(np.float64) for k in range(3))
    r2 = x * x + y * y
    lo, hi = GROUND_RING_M
    ring = (r2 >= lo * lo) & (r2 <= hi * hi) & np.isfinite(z)
    x, y, z = x[ring], y[ring], z[ring]
    if x.shape[0] < min_points:
        return None
    low = z <= np.percentile(z, 30)
    coef = _plane(x[low], y[low], z[low])
    for _ in range(2):
        near = np.abs(x * coef[0] + y * coef[1] + coef[2] - z) < 0.15
        if np.count_nonzero(near) < min_points // 2:
            break
        coef = _plane(x[near], y[near], z[near])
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

    @property
    def identity(self) -> bool:
        return bool(np.allclose(self.model_from_sensor, np.eye(4), atol=0.0, rtol=0.0))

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
