"""Scene types and constants of the synthetic world: class ids, primitives, the ground layout.

Sensor frame (as SemanticKITTI): origin at the sensor, x forward, y left, z up, metres; the sensor
is mounted ``SENSOR_HEIGHT`` above the road, so the road lies at z = ``GROUND_Z``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SENSOR_HEIGHT = 1.73
GROUND_Z = -SENSOR_HEIGHT
MAX_RANGE = 80.0
MIN_RANGE = 1.0

# Raw SemanticKITTI ids.
UNLABELED, OUTLIER = 0, 1
CAR, BICYCLE, MOTORCYCLE, TRUCK, OTHER_VEHICLE = 10, 11, 15, 18, 20
PERSON, BICYCLIST, MOTORCYCLIST = 30, 31, 32
ROAD, PARKING, SIDEWALK, OTHER_GROUND = 40, 44, 48, 49
BUILDING, FENCE, VEGETATION, TRUNK, TERRAIN, POLE, TRAFFIC_SIGN = 50, 51, 70, 71, 72, 80, 81
THING_RAW_IDS: tuple[int, ...] = (CAR, BICYCLE, MOTORCYCLE, TRUCK, OTHER_VEHICLE, PERSON, BICYCLIST,
                                  MOTORCYCLIST)
STUFF_RAW_IDS: tuple[int, ...] = (ROAD, PARKING, SIDEWALK, OTHER_GROUND, BUILDING, FENCE, VEGETATION,
                                  TRUNK, TERRAIN, POLE, TRAFFIC_SIGN)
#: The 19 training classes, raw ids (a scan carries the stuff classes, cars and the rare thing
#: classes its street holds).
CLASS_RAW_IDS: tuple[int, ...] = THING_RAW_IDS + STUFF_RAW_IDS

def uniform(rng: np.random.Generator, a: float, b: float) -> float:
    """Uniform in [a, b] (a when the interval is empty)."""
    return float(rng.uniform(a, b)) if b > a else float(a)


# Primitive kinds.
BOX, CYLINDER, ELLIPSOID, PLANE = 0, 1, 2, 3
#: Semantic of a primitive whose points are labelled by the ground layout (the ground plane).
SEM_GROUND = -1
#: Semantic of a primitive that swallows the ray without a return (the ego vehicle's roof).
SEM_ABSORB = -2

_EPS = 1e-6


# ----------------------------------------------------------------------------------------- API types


@dataclass(frozen=True)
class SynthScan:
    """One synthetic scan."""

    points: np.ndarray  # float32[N, 4] x, y, z (m), intensity [0, 1]
    labels: np.ndarray  # uint32[N] semantic | (instance << 16)


@dataclass(frozen=True)
class GroundLayout:
    """Labels of the ground plane: rectangles in the street frame, painted in order.

    The street frame is the sensor frame turned by ``heading`` about z: s along the street, v across
    it (to the left). Rectangle k covers s0[k] <= s <= s1[k], v0[k] <= v <= v1[k]; where ``period[k]``
    > 0 it is a dashed marking that covers only the first ``duty[k]`` metres of every period. It
    paints ``semantic[k]`` and ``reflectivity[k]`` over what lies below, but only over points whose
    current class is ``only_over[k]`` when that is >= 0. Points no rectangle covers are ``default``.
    Where ``dash_along_v[k]`` (bool[K]; None: nowhere) a dashed marking runs along v, not s (the
    centre line of a cross street).
    """

    heading: float
    s0: np.ndarray  # float64[K], metres
    s1: np.ndarray
    v0: np.ndarray
    v1: np.ndarray
    semantic: np.ndarray  # int64[K] raw ids
    reflectivity: np.ndarray  # float64[K]
    only_over: np.ndarray  # int64[K], -1 = over anything
    period: np.ndarray  # float64[K] metres, 0 = solid
    duty: np.ndarray  # float64[K] metres
    default_semantic: int = TERRAIN
    default_reflectivity: float = 0.45
    dash_along_v: np.ndarray | None = None

    def classify(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Class and reflectivity of ground points.

        x, y: float64[M] sensor-frame metres. Returns (int64[M] raw ids, float64[M] reflectivity).
        """
        c, s = math.cos(self.heading), math.sin(self.heading)
        ss = c * x + s * y
        vv = -s * x + c * y
        sem = np.full(x.shape, self.default_semantic, dtype=np.int64)
        refl = np.full(x.shape, self.default_reflectivity, dtype=np.float64)
        for k in range(self.s0.shape[0]):
            m = (ss >= self.s0[k]) & (ss <= self.s1[k]) & (vv >= self.v0[k]) & (vv <= self.v1[k])
            if self.period[k] > 0:
                across = self.dash_along_v is not None and bool(self.dash_along_v[k])
                along = vv - self.v0[k] if across else ss - self.s0[k]
                m &= np.mod(along, self.period[k]) < self.duty[k]
            if self.only_over[k] >= 0:
                m &= sem == self.only_over[k]
            sem[m] = self.semantic[k]
            refl[m] = self.reflectivity[k]
        return sem, refl


@dataclass(frozen=True)
class Scene:
    """P analytic primitives (structure of arrays) and the layout that labels the ground.

    kind: int8[P] BOX, CYLINDER, ELLIPSOID or PLANE.
    center: float64[P, 3] metres (a plane is z = center[2], horizontal and unbounded).
    size: float64[P, 3] metres: box half extents along its own x, y, z; cylinder (radius, radius,
        half height), axis vertical; ellipsoid radii along its own x, y, z.
    yaw: float64[P] radians about +z (boxes and ellipsoids).
    porosity: float64[P] in [0, 1): chance that a ray passes through (see ``pass_through``).
    semantic: int64[P] raw SemanticKITTI id, SEM_GROUND (labelled by ``layout``) or SEM_ABSORB.
    instance: int64[P] instance id (0 = stuff).
    reflectivity, texture: float64[P] material reflectivity and the std of its per-point variation.
    salt: mixes into the porosity hash so that scenes do not share leaf gaps.
    """

    kind: np.ndarray
    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    porosity: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    reflectivity: np.ndarray
    texture: np.ndarray
    salt: int = 0
    layout: GroundLayout | None = None

    @property
    def n(self) -> int:
        return int(self.kind.shape[0])


