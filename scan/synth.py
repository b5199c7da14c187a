"""A synthetic, labelled SemanticKITTI-like LiDAR world (numpy only).

There is no SemanticKITTI download on the machines this project is built on, so training and tests
use scans made here: a procedural street scene (road, parking, sidewalks, terrain, buildings,
fences, vegetation, trees, poles, signs, and the eight thing classes placed where they belong) is
ray cast with a simulated 64-beam spinning sensor modelled on the HDL-64E of SemanticKITTI.

Conventions (as SemanticKITTI):

* Sensor frame: origin at the sensor, x forward, y left, z up, metres; the sensor is mounted
  ``SENSOR_HEIGHT`` = 1.73 m above the road, so the road lies at z = -1.73.
* ``SynthScan.points``: float32[N, 4] x, y, z (m), intensity in [0, 1]; points are ordered ring by
  ring (top beam first), azimuth increasing within a ring, like a range image read row by row.
* ``SynthScan.labels``: uint32[N], raw semantic id in the low 16 bits, instance id in the high
  16 bits; instance ids are 1..K within a scan for the eight thing classes and 0 for stuff. A rider
  (bicyclist, motorcyclist) is the person and the two-wheeler as one instance of the rider class.

The ray caster is analytic and vectorised: yawed boxes, vertical cylinders, yawed ellipsoids and
horizontal planes. ``cast_rays`` is the plain reference (every ray against every primitive); the
scan itself uses a range-image caster that tests each primitive only against the block of beams
and azimuth columns its bounding volume covers, with a depth buffer. Porous primitives (leaves,
glass, chain-link fences) let a ray through with a probability drawn from a hash of (ray, primitive),
so both casters agree exactly.

The sensor model: 64 beams from +2.0 to -24.9 degrees (32 at ~1/3 degree, 32 at ~1/2 degree),
2048 azimuth columns of which a few are lost per turn, 80 m range, 2 cm range noise, 5-9 % random
dropout, no return from the sky or past 80 m, none where the ego vehicle's roof blocks the lowest
beams; the vehicle pitches and rolls by a fraction of a degree. Intensity is the material's
reflectivity (with per-point variation) times ``0.55 + 0.45 cos(incidence)``, plus noise. The
ground plane undulates by a few centimetres (more on terrain); returns are moved along their ray
onto it, so every point stays on its beam.

A scan holds every one of the 19 classes: one of each thing class is placed near the sensor first,
and after casting, a class with too few returns gets one more object (or ground patch) where a
trial cast shows it is visible. A few points are unlabeled (0: litter bins, benches, cabinets) or
outliers (1: multipath returns below the road, dust).

Everything random comes from one ``np.random.default_rng(seed)``: a seed gives the same scan,
bit for bit, on every run.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: Bumped whenever a seed would produce a different scan.
SYNTH_VERSION = 1

SENSOR_HEIGHT = 1.73
GROUND_Z = -SENSOR_HEIGHT
MAX_RANGE = 80.0
MIN_RANGE = 1.0
N_AZIMUTH = 2048
RANGE_NOISE_STD = 0.02
#: Elevation of the 64 beams, degrees, top first: an upper block of 32 lasers at ~1/3 degree and a
#: lower block of 32 at ~1/2 degree, like the HDL-64E.
HDL64_ELEVATIONS_DEG: np.ndarray = np.concatenate(
    [np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.9, 32)]
)
HDL64_ELEVATIONS_DEG.setflags(write=False)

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
#: Every class a scan carries (the 19 training classes), raw ids.
CLASS_RAW_IDS: tuple[int, ...] = THING_RAW_IDS + STUFF_RAW_IDS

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
                m &= np.mod(ss - self.s0[k], self.period[k]) < self.duty[k]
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


@dataclass(frozen=True)
class RayHits:
    """Result of ``cast_rays``: ranges: float64[R] metres along the unit direction (inf = no hit);
    ids: int64[R] index of the primitive hit (-1 = none)."""

    ranges: np.ndarray
    ids: np.ndarray


# ------------------------------------------------------------------------------ ray intersection


def _t_box(o, d, c, h, yaw):
    """Entry distance of rays into a yawed box; o, d: triples of broadcastable float64 arrays.

    Rays starting inside the box do not hit it (the sensor is never inside an object).
    """
    cs, sn = math.cos(yaw), math.sin(yaw)
    px, py, pz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    lo = (cs * px + sn * py, -sn * px + cs * py, pz)
    ld = (cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], d[2])
    tn = -np.inf
    tf = np.inf
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for a in range(3):
            inv = 1.0 / ld[a]
            t1 = (-h[a] - lo[a]) * inv
            t2 = (h[a] - lo[a]) * inv
            # fmin/fmax skip the NaN of 0 * inf (a ray in the plane of a face).
            tn = np.fmax(tn, np.fmin(t1, t2))
            tf = np.fmin(tf, np.fmax(t1, t2))
    hit = (tf >= tn) & (tn > _EPS)
    return np.where(hit, tn, np.inf)


def _t_cylinder(o, d, c, h):
    """Entry distance into a vertical cylinder (radius h[0], half height h[2], centre c)."""
    r, hh = h[0], h[2]
    px, py = o[0] - c[0], o[1] - c[1]
    a = d[0] * d[0] + d[1] * d[1]
    b = px * d[0] + py * d[1]
    cc = px * px + py * py - r * r
    disc = b * b - a * cc
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        zs = o[2] + ts * d[2]
        side = (disc >= 0) & (a > 0) & (ts > _EPS) & (np.abs(zs - c[2]) <= hh)
        t = np.where(side, ts, np.inf)
        for zc in (c[2] + hh, c[2] - hh):
            tc = (zc - o[2]) / d[2]
            qx = px + tc * d[0]
            qy = py + tc * d[1]
            cap = (tc > _EPS) & (qx * qx + qy * qy <= r * r) & (tc < t)
            t = np.where(cap, tc, t)
    return t


def _t_ellipsoid(o, d, c, h, yaw):
    """Entry distance into a yawed ellipsoid with radii h."""
    cs, sn = math.cos(yaw), math.sin(yaw)
    px, py, pz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    lx = (cs * px + sn * py) / h[0]
    ly = (-sn * px + cs * py) / h[1]
    lz = pz / h[2]
    dx = (cs * d[0] + sn * d[1]) / h[0]
    dy = (-sn * d[0] + cs * d[1]) / h[1]
    dz = d[2] / h[2]
    a = dx * dx + dy * dy + dz * dz
    b = lx * dx + ly * dy + lz * dz
    cc = lx * lx + ly * ly + lz * lz - 1.0
    disc = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc >= 0) & (t > _EPS), t, np.inf)


def _t_plane(o, d, z):
    """Distance to the horizontal plane at height z (either side)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - o[2]) / d[2]
    return np.where(np.isfinite(t) & (t > _EPS), t, np.inf)


def _t_primitive(scene: Scene, p: int, o, d) -> np.ndarray:
    k = int(scene.kind[p])
    c, h = scene.center[p], scene.size[p]
    if k == BOX:
        return _t_box(o, d, c, h, float(scene.yaw[p]))
    if k == CYLINDER:
        return _t_cylinder(o, d, c, h)
    if k == ELLIPSOID:
        return _t_ellipsoid(o, d, c, h, float(scene.yaw[p]))
    if k == PLANE:
        return _t_plane(o, d, float(c[2]))
    raise ValueError(f"unknown primitive kind {k} at index {p}")


_M64 = (1 << 64) - 1


def pass_through(ray_ids: np.ndarray, prim: int, salt: int, porosity: float) -> np.ndarray:
    """Whether each ray passes through porous primitive ``prim`` (bool, shape of ``ray_ids``).

    A SplitMix64 hash of (ray id, primitive, salt) gives a uniform number per pair, so a decision
    does not depend on which rays are cast together.
    """
    key = np.uint64(((prim + 1) * 0xBF58476D1CE4E5B9 + salt * 0x632BE59BD9B4E019) & _M64)
    z = ray_ids.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) ^ key
    z ^= z >> np.uint64(30)
    z *= np.uint64(0xBF58476D1CE4E5B9)
    z ^= z >> np.uint64(27)
    z *= np.uint64(0x94D049BB133111EB)
    z ^= z >> np.uint64(31)
    u = (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))
    return u < porosity


def cast_rays(origins: np.ndarray, directions: np.ndarray, scene: Scene) -> RayHits:
    """Nearest hit of every ray against every primitive (reference caster, no acceleration).

    origins: float[R, 3] or float[3] metres; directions: float[R, 3], normalised here.
    Ray i uses i as its id in ``pass_through``. Returns ``RayHits`` (ranges in metres along the
    normalised direction, inf and -1 where nothing is hit).
    """
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must be [R, 3], got shape {d.shape}")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("directions contain a zero vector")
    d = d / norm
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    ot, dt = (o[:, 0], o[:, 1], o[:, 2]), (d[:, 0], d[:, 1], d[:, 2])
    ray_ids = np.arange(d.shape[0], dtype=np.int64)
    best = np.full(d.shape[0], np.inf)
    ids = np.full(d.shape[0], -1, dtype=np.int64)
    for p in range(scene.n):
        t = _t_primitive(scene, p, ot, dt)
        if scene.porosity[p] > 0:
            t = np.where(pass_through(ray_ids, p, scene.salt, float(scene.porosity[p])), np.inf, t)
        better = t < best
        best = np.where(better, t, best)
        ids = np.where(better, p, ids)
    return RayHits(best, ids)


def surface_normals(scene: Scene, ids: np.ndarray, hit_points: np.ndarray) -> np.ndarray:
    """Unit outward normals at hit points.

    ids: int64[M] primitive per hit (>= 0); hit_points: float64[M, 3] metres. Returns float64[M, 3].
    """
    n = np.zeros_like(hit_points)
    kind = scene.kind[ids]
    c = scene.center[ids]
    h = scene.size[ids]
    yaw = scene.yaw[ids]
    cs, sn = np.cos(yaw), np.sin(yaw)
    q = hit_points - c
    lx = cs * q[:, 0] + sn * q[:, 1]
    ly = -sn * q[:, 0] + cs * q[:, 1]
    lz = q[:, 2]
    loc = np.stack([lx, ly, lz], axis=1)
    # Box: the face whose slab the point is closest to leaving.
    m = kind == BOX
    if m.any():
        ratio = np.abs(loc[m]) / h[m]
        ax = np.argmax(ratio, axis=1)
        nl = np.zeros((int(m.sum()), 3))
        nl[np.arange(nl.shape[0]), ax] = np.sign(loc[m][np.arange(nl.shape[0]), ax])
        n[m] = nl
    m = kind == ELLIPSOID
    if m.any():
        n[m] = loc[m] / (h[m] ** 2)
    m = kind == CYLINDER
    if m.any():
        # Rotationally symmetric: the local frame works as well as any.
        lm = loc[m]
        side = np.hypot(lm[:, 0], lm[:, 1]) / h[m, 0] >= np.abs(lm[:, 2]) / h[m, 2]
        n[m] = np.stack([np.where(side, lm[:, 0], 0.0), np.where(side, lm[:, 1], 0.0),
                         np.where(side, 0.0, np.sign(lm[:, 2]))], axis=1)
    m = kind == PLANE
    n[m] = (0.0, 0.0, 1.0)
    # Back from the local (yawed) frame.
    out = np.stack([cs * n[:, 0] - sn * n[:, 1], sn * n[:, 0] + cs * n[:, 1], n[:, 2]], axis=1)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.where(norm > 0, norm, 1.0)


# ------------------------------------------------------------------------- range-image caster


def beam_directions(elevations_deg: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """Unit ray directions of a spinning sensor: float64[H, W, 3] for H beams and W columns.

    elevations_deg: float[H] degrees (descending); azimuths: float[W] radians (increasing).
    """
    el = np.radians(np.asarray(elevations_deg, dtype=np.float64))[:, None]
    az = np.asarray(azimuths, dtype=np.float64)[None, :]
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az),
                                        np.sin(el)), axis=-1)


class RangeImageCaster:
    """Depth-buffer ray caster for a sensor at the origin with a regular azimuth grid.

    Each primitive is tested only against the beams whose elevation and the columns whose azimuth
    its bounding volume can cover, which makes a 64 x 2048 scan of ~1,000 primitives cheap.
    ``ranges``/``ids`` (float64/int64 [H, W]) hold the nearest hit so far; ray id = row * W + col.
    ``dirs`` are the beam directions in the sensor frame, ``wdirs`` the same rays in the scene
    frame (``wdirs = world_from_sensor @ dirs``; the sensor may be tilted by a few degrees at most,
    the culling widens its bounds by the tilt angle).
    """

    def __init__(self, elevations_deg: np.ndarray, azimuth0: float, n_azimuth: int,
                 world_from_sensor: np.ndarray | None = None) -> None:
        self.el = np.radians(np.asarray(elevations_deg, dtype=np.float64))
        if np.any(np.diff(self.el) >= 0):
            raise ValueError("elevations must be strictly descending")
        self.w = int(n_azimuth)
        self.az0 = float(azimuth0)
        self.step = 2 * math.pi / self.w
        az = self.az0 + self.step * np.arange(self.w)
        self.dirs = beam_directions(elevations_deg, az)
        rot = np.eye(3) if world_from_sensor is None else np.asarray(world_from_sensor, dtype=np.float64)
        self.tilt = float(math.acos(min(1.0, max(-1.0, rot[2, 2]))))
        if self.tilt > math.radians(5):
            raise ValueError(f"sensor tilt {math.degrees(self.tilt):.1f} deg is over the 5 deg supported")
        self.rot = rot
        self.wdirs = self.dirs @ rot.T
        self.dx = np.ascontiguousarray(self.wdirs[..., 0])
        self.dy = np.ascontiguousarray(self.wdirs[..., 1])
        self.dz = np.ascontiguousarray(self.wdirs[..., 2])
        # A tilt moves a ray's azimuth by at most ~tilt * tan(|elevation|) (< 0.6 tilt here).
        self._col_margin = 1 + math.ceil(self.tilt * 0.6 / self.step)
        h = self.el.shape[0]
        self.ray_ids = np.arange(h * self.w, dtype=np.int64).reshape(h, self.w)
        self.ranges = np.full((h, self.w), np.inf)
        self.ids = np.full((h, self.w), -1, dtype=np.int64)

    def _bounds(self, scene: Scene, p: int):
        """(azimuth interval or None for all, dmin, dmax, zmin, zmax) of primitive p's bounds."""
        k = scene.kind[p]
        c = scene.center[p]
        h = scene.size[p]
        if k == BOX:
            cs, sn = math.cos(scene.yaw[p]), math.sin(scene.yaw[p])
            ux = np.array([cs, sn]) * h[0]
            uy = np.array([-sn, cs]) * h[1]
            corners = c[:2] + np.array([ux + uy, ux - uy, -ux + uy, -ux - uy])
            qx = -(cs * c[0] + sn * c[1])
            qy = -(-sn * c[0] + cs * c[1])
            dmin = math.hypot(max(abs(qx) - h[0], 0.0), max(abs(qy) - h[1], 0.0))
            dmax = float(np.max(np.hypot(corners[:, 0], corners[:, 1])))
            if dmin <= 1e-3:
                return None, 0.0, dmax, c[2] - h[2], c[2] + h[2]
            ac = math.atan2(c[1], c[0])
            rel = np.mod(np.arctan2(corners[:, 1], corners[:, 0]) - ac + math.pi, 2 * math.pi) - math.pi
            return (ac + rel.min(), ac + rel.max()), dmin, dmax, c[2] - h[2], c[2] + h[2]
        r = h[0] if k == CYLINDER else max(h[0], h[1])
        dc = math.hypot(c[0], c[1])
        dmin, dmax = max(dc - r, 0.0), dc + r
        if dc <= r + 1e-3:
            return None, 0.0, dmax, c[2] - h[2], c[2] + h[2]
        ac = math.atan2(c[1], c[0])
        half = math.asin(r / dc)
        return (ac - half, ac + half), dmin, dmax, c[2] - h[2], c[2] + h[2]

    def _block(self, scene: Scene, p: int):
        """(row slice, column index) of the rays primitive p can hit, or None."""
        az, dmin, dmax, z0, z1 = self._bounds(scene, p)
        if dmin > MAX_RANGE:
            return None
        e = [math.atan2(z, dd) for z in (z0, z1) for dd in (dmin, dmax)]
        m = self.tilt + 1e-7
        rows = np.nonzero((self.el >= min(e) - m) & (self.el <= max(e) + m))[0]
        if rows.size == 0:
            return None
        rs = slice(int(rows[0]), int(rows[-1]) + 1)
        if az is None:
            return rs, slice(0, self.w)
        j0 = math.floor((az[0] - self.az0) / self.step) - self._col_margin
        j1 = math.ceil((az[1] - self.az0) / self.step) + self._col_margin
        if j1 - j0 + 1 >= self.w:
            return rs, slice(0, self.w)
        a, b = j0 % self.w, j1 % self.w
        if a <= b:
            return rs, slice(a, b + 1)
        return rs, np.concatenate([np.arange(a, self.w), np.arange(0, b + 1)])

    def _t(self, scene: Scene, p: int, rs, cs) -> np.ndarray:
        d = (self.dx[rs, cs], self.dy[rs, cs], self.dz[rs, cs])
        t = _t_primitive(scene, p, (0.0, 0.0, 0.0), d)
        if scene.porosity[p] > 0:
            t = np.where(pass_through(self.ray_ids[rs, cs], p, scene.salt, float(scene.porosity[p])),
                         np.inf, t)
        return t

    def add(self, scene: Scene, prims: Sequence[int] | range) -> None:
        """Cast primitives ``prims`` of ``scene`` into the depth buffer."""
        for p in prims:
            if scene.kind[p] == PLANE:
                rs, cs = slice(0, self.el.shape[0]), slice(0, self.w)
            else:
                blk = self._block(scene, p)
                if blk is None:
                    continue
                rs, cs = blk
            t = self._t(scene, p, rs, cs)
            cur = self.ranges[rs, cs]
            better = t < cur
            if better.any():
                self.ranges[rs, cs] = np.where(better, t, cur)
                self.ids[rs, cs] = np.where(better, p, self.ids[rs, cs])

    def visible(self, scene: Scene, prims: Sequence[int] | range) -> int:
        """How many rays primitives ``prims`` would win against the current buffer (not committed)."""
        won = []
        for p in prims:
            blk = self._block(scene, p)
            if blk is None:
                continue
            rs, cs = blk
            t = self._t(scene, p, rs, cs)
            ok = (t < self.ranges[rs, cs]) & (t <= MAX_RANGE)
            won.append(self.ray_ids[rs, cs][ok])
        return int(np.unique(np.concatenate(won)).size) if won else 0


# ------------------------------------------------------------------------------- scene building


@dataclass(frozen=True)
class _Part:
    """One primitive of a model, in the model's frame (x forward, y left, z up from its support)."""

    kind: int
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    semantic: int
    refl: float
    tex: float = 0.03
    porosity: float = 0.0
    yaw: float = 0.0


@dataclass(frozen=True)
class _Model:
    """A thing or a piece of stuff: parts plus the half length/width of its footprint (metres)."""

    parts: tuple[_Part, ...]
    half_length: float
    half_width: float
    thing: bool


def _bx(x, y, z0, z1, hl, hw, sem, refl, tex=0.03, por=0.0, yaw=0.0) -> _Part:
    return _Part(BOX, (x, y, (z0 + z1) / 2), (hl, hw, (z1 - z0) / 2), sem, refl, tex, por, yaw)


def _cy(x, y, z0, z1, r, sem, refl, tex=0.03, por=0.0) -> _Part:
    return _Part(CYLINDER, (x, y, (z0 + z1) / 2), (r, r, (z1 - z0) / 2), sem, refl, tex, por)


def _el(x, y, z, rx, ry, rz, sem, refl, tex=0.03, por=0.0, yaw=0.0) -> _Part:
    return _Part(ELLIPSOID, (x, y, z), (rx, ry, rz), sem, refl, tex, por, yaw)


class _Builder:
    """Collects primitives in the sensor frame; ``freeze`` turns them into a ``Scene``."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []
        self.next_instance = 1

    def add(self, kind, center, size, yaw, porosity, semantic, instance, refl, tex) -> int:
        self.rows.append((kind, center, size, yaw, porosity, semantic, instance, refl, tex))
        return len(self.rows) - 1

    def add_model(self, model: _Model, x: float, y: float, z: float, yaw: float) -> int:
        """Place ``model`` with its origin at (x, y, z), turned by yaw; returns its instance (0: stuff)."""
        inst = 0
        if model.thing:
            inst = self.next_instance
            self.next_instance += 1
        c, s = math.cos(yaw), math.sin(yaw)
        for pt in model.parts:
            lx, ly, lz = pt.center
            self.add(pt.kind, (x + c * lx - s * ly, y + s * lx + c * ly, z + lz), pt.size, yaw + pt.yaw,
                     pt.porosity, pt.semantic, inst if pt.semantic > 1 else 0, pt.refl, pt.tex)
        return inst

    def freeze(self, salt: int, layout: GroundLayout | None) -> Scene:
        r = self.rows
        return Scene(
            kind=np.array([x[0] for x in r], dtype=np.int8),
            center=np.array([x[1] for x in r], dtype=np.float64).reshape(-1, 3),
            size=np.array([x[2] for x in r], dtype=np.float64).reshape(-1, 3),
            yaw=np.array([x[3] for x in r], dtype=np.float64),
            porosity=np.array([x[4] for x in r], dtype=np.float64),
            semantic=np.array([x[5] for x in r], dtype=np.int64),
            instance=np.array([x[6] for x in r], dtype=np.int64),
            reflectivity=np.array([x[7] for x in r], dtype=np.float64),
            texture=np.array([x[8] for x in r], dtype=np.float64),
            salt=salt,
            layout=layout,
        )


class _Occupancy:
    """Ground footprints already taken, on a 0.2 m grid in the street frame (s, v in +-100 m)."""

    CELL = 0.2
    EXT = 100.0

    def __init__(self) -> None:
        n = int(2 * self.EXT / self.CELL)
        self.grid = np.zeros((n, n), dtype=bool)

    def _cells(self, s, v, yaw, hl, hw):
        r = math.hypot(hl, hw)
        n = self.grid.shape[0]
        i0 = max(int((s - r + self.EXT) / self.CELL), 0)
        i1 = min(int((s + r + self.EXT) / self.CELL) + 1, n)
        j0 = max(int((v - r + self.EXT) / self.CELL), 0)
        j1 = min(int((v + r + self.EXT) / self.CELL) + 1, n)
        if i0 >= i1 or j0 >= j1:
            return None
        cs = (np.arange(i0, i1) + 0.5) * self.CELL - self.EXT - s
        cv = (np.arange(j0, j1) + 0.5) * self.CELL - self.EXT - v
        c, sn = math.cos(yaw), math.sin(yaw)
        a = np.abs(c * cs[:, None] + sn * cv[None, :]) <= hl
        b = np.abs(-sn * cs[:, None] + c * cv[None, :]) <= hw
        return (slice(i0, i1), slice(j0, j1)), a & b

    def place(self, s, v, yaw, hl, hw, margin=0.1, force=False) -> bool:
        """Take the footprint if it is free (or ``force``); returns whether it was taken."""
        got = self._cells(s, v, yaw, hl + margin, hw + margin)
        if got is None:
            return False
        sl, m = got
        if not force and np.any(self.grid[sl] & m):
            return False
        got = self._cells(s, v, yaw, hl, hw)
        if got is not None:
            self.grid[got[0]] |= got[1]
        return True


# ------------------------------------------------------------------------------------- models


def _u(rng, a, b) -> float:
    """Uniform in [a, b] (a when the interval is empty)."""
    return float(rng.uniform(a, b)) if b > a else float(a)


def _car(rng) -> _Model:
    big = rng.random() < 0.25
    L = _u(rng, 4.5, 5.3) if big else _u(rng, 3.6, 4.9)
    W = _u(rng, 1.75, 2.0) if big else _u(rng, 1.62, 1.9)
    H = _u(rng, 1.62, 1.98) if big else _u(rng, 1.36, 1.58)
    clr = _u(rng, 0.16, 0.3)
    belt = clr + _u(rng, 0.5, 0.62) + (0.12 if big else 0.0)
    paint = 0.05 + 0.6 * float(rng.beta(1.3, 3.0))
    lc = L * (_u(rng, 0.6, 0.78) if big else _u(rng, 0.45, 0.6))
    xc = -L * _u(rng, 0.0, 0.1) if not big else -(L - lc) / 2 + _u(rng, 0.1, 0.5)
    rw = _u(rng, 0.29, 0.35)
    parts = [
        _bx(0, 0, clr, belt, L / 2, W / 2, CAR, paint),
        _bx(xc, 0, belt, H, lc / 2, W / 2 - _u(rng, 0.05, 0.12), CAR, _u(rng, 0.03, 0.12), por=0.2),
    ]
    for sx in (1, -1):
        for sy in (1, -1):
            parts.append(_bx(sx * (L / 2 - 0.8), sy * (W / 2 - 0.14), 0.0, 2 * rw, rw, 0.12, CAR, 0.06))
        parts.append(_bx(sx * (L / 2 + 0.01), 0, clr + 0.18, clr + 0.3, 0.012, 0.26, CAR, 0.85))
    return _Model(tuple(parts), L / 2 + 0.02, W / 2, True)


def _truck(rng) -> _Model:
    W = _u(rng, 2.35, 2.55)
    semi = rng.random() < 0.5
    lcab, hcab = _u(rng, 1.9, 2.4), _u(rng, 2.7, 3.3)
    lbox = _u(rng, 10.0, 13.6) if semi else _u(rng, 4.0, 7.5)
    hbox, floor = _u(rng, 3.3, 4.0), _u(rng, 1.0, 1.3)
    gap = _u(rng, 0.25, 0.6)
    lt = lcab + gap + lbox
    xf = lt / 2
    cab_refl = _u(rng, 0.1, 0.6)
    box_refl = _u(rng, 0.2, 0.65)
    xb = -lt / 2 + lbox / 2
    parts = [_bx(xf - lcab / 2, 0, 0.5, hcab, lcab / 2, W / 2, TRUCK, cab_refl),
             _bx(xf - lcab / 2 + 0.1, 0, hcab - 0.01, hcab + 0.4, lcab / 2 - 0.3, W / 2 - 0.2, TRUCK,
                 cab_refl) if rng.random() < 0.4 else None,
             _bx(0, 0, 0.55, floor, lt / 2 - 0.2, W / 2 - 0.35, TRUCK, 0.1)]
    if rng.random() < 0.15:  # tanker
        parts.append(_el(xb, 0, floor + (hbox - floor) / 2, lbox / 2, W / 2, (hbox - floor) / 2,
                         TRUCK, box_refl))
    else:
        parts.append(_bx(xb, 0, floor, hbox, lbox / 2, W / 2, TRUCK, box_refl))
    axles = [xf - lcab * 0.55, -lt / 2 + 1.0, -lt / 2 + 2.4]
    if semi:
        axles += [-lt / 2 + 3.8, xf - lcab - gap - 1.0]
    for ax in axles:
        for sy in (1, -1):
            parts.append(_bx(ax, sy * (W / 2 - 0.25), 0.0, 1.0, 0.5, 0.22, TRUCK, 0.06))
    return _Model(tuple(p for p in parts if p is not None), lt / 2, W / 2, True)


def _other_vehicle(rng) -> _Model:
    kind = rng.choice(3, p=[0.45, 0.25, 0.3])
    parts: list[_Part] = []
    if kind == 0:  # bus
        L = _u(rng, 10.5, 13.5) if rng.random() < 0.85 else _u(rng, 17.0, 18.5)
        W, H, clr = _u(rng, 2.45, 2.55), _u(rng, 2.9, 3.35), _u(rng, 0.28, 0.35)
        refl = _u(rng, 0.25, 0.6)
        parts += [_bx(0, 0, clr, H, L / 2, W / 2, OTHER_VEHICLE, refl),
                  _bx(0, 0, clr + 0.9, H - 0.35, L / 2 - 0.3, W / 2 + 0.01, OTHER_VEHICLE, 0.07, por=0.25),
                  _bx(_u(rng, -2, 2), 0, H, H + 0.3, _u(rng, 1.0, 2.0), 0.8, OTHER_VEHICLE, refl)]
        axles = [L / 2 - 2.6, -L / 2 + 3.0] + ([0.0] if L > 15 else [])
        hl, hw, wr = L / 2, W / 2, 0.5
    elif kind == 1:  # caravan
        L, W, H = _u(rng, 5.0, 7.5), _u(rng, 2.1, 2.4), _u(rng, 2.5, 2.9)
        refl = _u(rng, 0.45, 0.75)
        parts += [_bx(0, 0, 0.35, H, L / 2, W / 2, OTHER_VEHICLE, refl),
                  _bx(L / 2 + 0.6, 0, 0.35, 0.5, 0.6, 0.08, OTHER_VEHICLE, 0.15)]
        axles = [-0.2]
        hl, hw, wr = L / 2 + 1.2, W / 2, 0.33
    else:  # trailer
        L, W = _u(rng, 2.0, 4.0), _u(rng, 1.4, 2.1)
        top = 0.55 + _u(rng, 0.35, 1.6)
        refl = _u(rng, 0.15, 0.5)
        parts += [_bx(0, 0, 0.55, top, L / 2, W / 2, OTHER_VEHICLE, refl),
                  _bx(L / 2 + 0.6, 0, 0.4, 0.52, 0.6, 0.06, OTHER_VEHICLE, 0.15)]
        axles = [0.0]
        hl, hw, wr = L / 2 + 1.2, W / 2 + 0.1, 0.3
    for ax in axles:
        for sy in (1, -1):
            parts.append(_bx(ax, sy * (hw - 0.2), 0.0, 2 * wr, wr, 0.15, OTHER_VEHICLE, 0.06))
    return _Model(tuple(parts), hl, hw, True)


def _person_parts(rng, sem: int, x0=0.0, z0=0.0, height=None, stride=None) -> list[_Part]:
    H = height if height is not None else _u(rng, 1.5, 1.95)
    refl = _u(rng, 0.08, 0.55)
    skin = _u(rng, 0.25, 0.5)
    hip, shoulder = 0.48 * H, 0.82 * H
    tw = _u(rng, 0.16, 0.23)
    st = _u(rng, -0.15, 0.15) if stride is None else stride
    lr = _u(rng, 0.06, 0.085)
    return [
        _cy(x0 + st, 0.1, z0, z0 + hip, lr, sem, refl),
        _cy(x0 - st, -0.1, z0, z0 + hip, lr, sem, refl),
        _el(x0, 0, z0 + (hip + shoulder) / 2, _u(rng, 0.11, 0.16), tw, (shoulder - hip) / 2 + 0.05, sem, refl),
        _el(x0, 0, z0 + H - 0.11, 0.1, 0.085, 0.115, sem, skin),
        _cy(x0, tw + 0.05, z0 + 0.5 * H, z0 + 0.8 * H, 0.045, sem, refl),
        _cy(x0, -tw - 0.05, z0 + 0.5 * H, z0 + 0.8 * H, 0.045, sem, refl),
    ]


def _person(rng) -> _Model:
    return _Model(tuple(_person_parts(rng, PERSON)), 0.22, 0.3, True)


def _bicycle_parts(rng, sem: int) -> tuple[list[_Part], float]:
    rw, wb = _u(rng, 0.31, 0.36), _u(rng, 0.98, 1.1)
    refl = _u(rng, 0.1, 0.6)
    parts = [
        _el(wb / 2, 0, rw, rw, 0.03, rw, sem, 0.1),
        _el(-wb / 2, 0, rw, rw, 0.03, rw, sem, 0.1),
        _bx(0.05, 0, 0.72, 0.8, 0.32, 0.03, sem, refl),  # top tube
        _bx(-0.22, 0, 0.35, 0.92, 0.03, 0.03, sem, refl),  # seat tube + post
        _bx(-0.22, 0, 0.92, 0.97, 0.13, 0.07, sem, 0.1),  # saddle
        _bx(wb / 2 - 0.12, 0, rw, 1.0, 0.03, 0.03, sem, refl),  # fork + head tube
        _bx(wb / 2 - 0.12, 0, 1.0, 1.04, 0.03, 0.28, sem, refl),  # handlebar
        _bx(-wb / 4, 0, 0.3, 0.38, wb / 4, 0.04, sem, refl),  # chain stay
    ]
    return parts, wb / 2 + rw


def _rider_parts(rng, sem: int, seat_x: float, seat_z: float, hand_x: float, hand_z: float,
                 helmet: bool) -> list[_Part]:
    refl = _u(rng, 0.08, 0.55)
    torso_h = _u(rng, 0.5, 0.62)
    tx = (seat_x + hand_x) / 2 - 0.05
    return [
        _el(seat_x + 0.1, 0, seat_z - 0.25, 0.22, 0.17, 0.3, sem, refl),  # legs
        _el(tx, 0, seat_z + torso_h / 2 + 0.05, 0.2, _u(rng, 0.17, 0.22), torso_h / 2 + 0.05, sem, refl),
        _el(tx + 0.12, 0, seat_z + torso_h + 0.2, 0.14 if helmet else 0.1, 0.13 if helmet else 0.085,
            0.14 if helmet else 0.115, sem, _u(rng, 0.2, 0.8) if helmet else _u(rng, 0.25, 0.5)),
        _bx((tx + hand_x) / 2, 0.2, hand_z, hand_z + 0.1, abs(hand_x - tx) / 2 + 0.05, 0.05, sem, refl),
        _bx((tx + hand_x) / 2, -0.2, hand_z, hand_z + 0.1, abs(hand_x - tx) / 2 + 0.05, 0.05, sem, refl),
    ]


def _bicycle(rng) -> _Model:
    parts, hl = _bicycle_parts(rng, BICYCLE)
    return _Model(tuple(parts), hl, 0.3, True)


def _bicyclist(rng) -> _Model:
    parts, hl = _bicycle_parts(rng, BICYCLIST)
    parts += _rider_parts(rng, BICYCLIST, -0.22, 0.97, 0.4, 1.0, helmet=rng.random() < 0.5)
    return _Model(tuple(parts), hl, 0.32, True)


def _motorcycle_parts(rng, sem: int) -> tuple[list[_Part], float]:
    rw, wb = _u(rng, 0.29, 0.34), _u(rng, 1.35, 1.6)
    refl = _u(rng, 0.1, 0.7)
    parts = [
        _el(wb / 2, 0, rw, rw, 0.06, rw, sem, 0.08),
        _el(-wb / 2, 0, rw, rw, 0.06, rw, sem, 0.08),
        _el(0.0, 0, 0.6, wb / 2 - 0.05, _u(rng, 0.18, 0.26), 0.3, sem, refl),  # engine + tank
        _bx(-0.3, 0, 0.75, 0.88, 0.35, 0.14, sem, 0.1),  # seat
        _bx(wb / 2 - 0.2, 0, 0.35, 1.05, 0.04, 0.08, sem, refl),  # fork
        _bx(wb / 2 - 0.25, 0, 1.0, 1.06, 0.04, 0.36, sem, refl),  # handlebar
    ]
    return parts, wb / 2 + rw


def _motorcycle(rng) -> _Model:
    parts, hl = _motorcycle_parts(rng, MOTORCYCLE)
    return _Model(tuple(parts), hl, 0.42, True)


def _motorcyclist(rng) -> _Model:
    parts, hl = _motorcycle_parts(rng, MOTORCYCLIST)
    parts += _rider_parts(rng, MOTORCYCLIST, -0.3, 0.88, 0.45, 1.02, helmet=True)
    return _Model(tuple(parts), hl, 0.45, True)


THING_MODELS: dict[int, Callable[[np.random.Generator], _Model]] = {
    CAR: _car, BICYCLE: _bicycle, MOTORCYCLE: _motorcycle, TRUCK: _truck,
    OTHER_VEHICLE: _other_vehicle, PERSON: _person, BICYCLIST: _bicyclist, MOTORCYCLIST: _motorcyclist,
}


def _tree(rng, big: bool = True) -> _Model:
    conifer = rng.random() < 0.15
    r = _u(rng, 0.12, 0.35) if big else _u(rng, 0.07, 0.16)
    ht = _u(rng, 1.8, 4.0) if big else _u(rng, 1.4, 2.4)
    veg = _u(rng, 0.28, 0.5)
    por = _u(rng, 0.25, 0.5)
    trunk_refl = _u(rng, 0.25, 0.45)
    if conifer:
        rx, rz = _u(rng, 1.0, 2.2), _u(rng, 3.0, 6.0)
        ht = _u(rng, 0.8, 1.5)
        parts = [_cy(0, 0, -0.05, ht + rz, r, TRUNK, trunk_refl, 0.05),
                 _el(0, 0, ht + rz, rx, rx, rz, VEGETATION, veg, 0.1, por)]
        return _Model(tuple(parts), r, r, False)
    rx = _u(rng, 1.3, 3.5) if big else _u(rng, 0.8, 1.5)
    rz = rx * _u(rng, 0.7, 1.2)
    parts = [_cy(0, 0, -0.05, ht + rz * 0.6, r, TRUNK, trunk_refl, 0.05),
             _el(0, 0, ht + rz * 0.85, rx, rx * _u(rng, 0.8, 1.1), rz, VEGETATION, veg, 0.1, por,
                 _u(rng, 0, math.pi))]
    for _ in range(int(rng.integers(0, 3))):
        a = _u(rng, 0, 2 * math.pi)
        rr = rx * _u(rng, 0.5, 0.8)
        parts.append(_el(math.cos(a) * rx * 0.6, math.sin(a) * rx * 0.6, ht + rz * _u(rng, 0.6, 1.2),
                         rr, rr, rr * _u(rng, 0.7, 1.0), VEGETATION, veg, 0.1, por))
    return _Model(tuple(parts), r, r, False)


def _bush(rng) -> _Model:
    big = rng.random() < 0.3
    rx, ry = _u(rng, 0.4, 1.6) * (1.6 if big else 1.0), _u(rng, 0.4, 1.4) * (1.4 if big else 1.0)
    rz = _u(rng, 0.4, 1.1) * (1.3 if big else 1.0)
    return _Model((_el(0, 0, rz * 0.65, rx, ry, rz, VEGETATION, _u(rng, 0.28, 0.5), 0.1,
                       _u(rng, 0.05, 0.25)),), rx, ry, False)


def _lamp(rng) -> _Model:
    h, r = _u(rng, 5.0, 9.0), _u(rng, 0.07, 0.14)
    refl = _u(rng, 0.18, 0.4)
    arm = _u(rng, 0.8, 2.5)
    parts = [_cy(0, 0, 0.0, h, r, POLE, refl),
             _bx(arm / 2, 0, h - 0.12, h - 0.04, arm / 2, 0.05, POLE, refl),
             _bx(arm, 0, h - 0.2, h - 0.04, 0.3, 0.15, POLE, refl)]
    if rng.random() < 0.25:  # a sign on the lamp post
        z = _u(rng, 2.2, 3.0)
        hh, hw = _u(rng, 0.5, 0.8), _u(rng, 0.28, 0.42)
        parts.append(_bx(0.0, 0.14, z, z + hh, hw, 0.01, TRAFFIC_SIGN, _u(rng, 0.75, 0.98)))
        parts.append(_bx(0.0, 0.12, z, z + hh, hw, 0.01, TRAFFIC_SIGN, _u(rng, 0.2, 0.4)))
    return _Model(tuple(parts), r + 0.05, r + 0.05, False)


def _sign(rng) -> _Model:
    h, r = _u(rng, 2.0, 3.2), _u(rng, 0.03, 0.05)
    parts = [_cy(0, 0, 0.0, h, r, POLE, _u(rng, 0.2, 0.4))]
    z = h
    for _ in range(1 if rng.random() < 0.6 else 2):
        # Retroreflective face towards +x, a plain metal back behind it.
        refl, back = _u(rng, 0.75, 0.99), _u(rng, 0.2, 0.4)
        half = _u(rng, 0.28, 0.45)
        if rng.random() < 0.5:
            parts.append(_el(0.065, 0, z - half, 0.012, half, half, TRAFFIC_SIGN, refl))
            parts.append(_el(0.045, 0, z - half, 0.012, half, half, TRAFFIC_SIGN, back))
        else:
            parts.append(_bx(0.065, 0, z - 2 * half, z, 0.01, half, TRAFFIC_SIGN, refl))
            parts.append(_bx(0.045, 0, z - 2 * half, z, 0.01, half, TRAFFIC_SIGN, back))
        z -= 2 * half + 0.08
    return _Model(tuple(parts), 0.1, 0.1, False)


def _clutter(rng) -> _Model:
    k = rng.integers(0, 3)
    if k == 0:  # litter bin
        return _Model((_cy(0, 0, 0.0, _u(rng, 0.8, 1.1), _u(rng, 0.22, 0.35), UNLABELED,
                           _u(rng, 0.1, 0.5)),), 0.35, 0.35, False)
    if k == 1:  # bench
        refl = _u(rng, 0.2, 0.5)
        return _Model((_bx(0, 0, 0.4, 0.48, 0.9, 0.22, UNLABELED, refl),
                       _bx(0, -0.2, 0.48, 0.9, 0.9, 0.03, UNLABELED, refl)), 0.9, 0.25, False)
    return _Model((_bx(0, 0, 0.0, _u(rng, 1.0, 1.5), _u(rng, 0.3, 0.6), _u(rng, 0.25, 0.4), UNLABELED,
                       _u(rng, 0.2, 0.6)),), 0.6, 0.4, False)


# ----------------------------------------------------------------------------------- the world


@dataclass
class _Side:
    sgn: int  # -1 right of the road, +1 left
    edge: float  # v of the road edge
    parking: tuple[float, float] | None  # v band of the parking lane (ordered low, high)
    parking_sem: int
    sidewalk: tuple[float, float]
    grass: tuple[float, float] | None
    curb: float
    front: float  # v where the frontage starts
    kind: str  # buildings, gardens, open

    def out(self, v: float, d: float) -> float:
        """v moved d metres away from the road on this side."""
        return v + self.sgn * d

    @property
    def curb_v(self) -> float:
        """v of the curb (inner edge of the raised band)."""
        return self.parking[1 if self.sgn > 0 else 0] if self.parking else self.edge


def _band(a: float, b: float) -> tuple[float, float]:
    return (min(a, b), max(a, b))


@dataclass
class _World:
    """The street being built (all placement is in the street frame: s along, v across)."""

    rng: np.random.Generator
    heading: float
    b: _Builder = field(default_factory=_Builder)
    occ: _Occupancy = field(default_factory=_Occupancy)
    rects: list[tuple] = field(default_factory=list)
    raised: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    lanes: list[tuple[float, int]] = field(default_factory=list)
    road: tuple[float, float] = (0.0, 0.0)
    sides: list[_Side] = field(default_factory=list)
    intervals: list[tuple[float, float]] = field(default_factory=list)
    cross: tuple[float, float, float] | None = None  # (s centre, road half width, sidewalk width)
    salt: int = 0
    road_refl: float = 0.2
    terrain_refl: float = 0.45

    S = 85.0

    def world(self, s: float, v: float) -> tuple[float, float]:
        c, sn = math.cos(self.heading), math.sin(self.heading)
        return c * s - sn * v, sn * s + c * v

    def support(self, s: float, v: float) -> float:
        """Height (sensor frame z) of the surface something standing at (s, v) stands on."""
        z = GROUND_Z
        for s0, s1, v0, v1, top in self.raised:
            if s0 <= s <= s1 and v0 <= v <= v1:
                z = max(z, top)
        return z

    def rect(self, s0, s1, v0, v1, sem, refl, only_over=-1, period=0.0, duty=0.0) -> None:
        self.rects.append((s0, s1, min(v0, v1), max(v0, v1), sem, refl, only_over, period, duty))

    def raised_box(self, s0, s1, v0, v1, top, sem, refl, tex=0.03) -> None:
        """A slab from below the ground to ``top`` metres above it (sidewalks, islands, lawns)."""
        v0, v1 = min(v0, v1), max(v0, v1)
        for a, b in _pieces(s0, s1, 12.0):
            x, y = self.world((a + b) / 2, (v0 + v1) / 2)
            self.b.add(BOX, (x, y, GROUND_Z + (top - 0.3) / 2), ((b - a) / 2, (v1 - v0) / 2, (top + 0.3) / 2),
                       self.heading, 0.0, sem, 0, refl, tex)
        self.raised.append((s0, s1, v0, v1, GROUND_Z + top))

    def place(self, model: _Model, s: float, v: float, yaw: float, margin=0.1, force=False,
              z: float | None = None) -> int | None:
        """Put ``model`` at (s, v) turned by yaw relative to the street; None if the spot is taken."""
        if abs(s) > self.S or abs(v) > self.S:
            return None
        if not self.occ.place(s, v, yaw, model.half_length, model.half_width, margin, force):
            return None
        x, y = self.world(s, v)
        zz = self.support(s, v) if z is None else z
        return self.b.add_model(model, x, y, zz, self.heading + yaw)

    def layout(self) -> GroundLayout:
        r = self.rects
        col = lambda i, dt: np.array([x[i] for x in r], dtype=dt)  # noqa: E731
        return GroundLayout(self.heading, col(0, np.float64), col(1, np.float64), col(2, np.float64),
                            col(3, np.float64), col(4, np.int64), col(5, np.float64), col(6, np.int64),
                            col(7, np.float64), col(8, np.float64),
                            default_reflectivity=self.terrain_refl)


def _pieces(a: float, b: float, n: float) -> list[tuple[float, float]]:
    k = max(1, math.ceil((b - a) / n))
    e = np.linspace(a, b, k + 1)
    return [(float(e[i]), float(e[i + 1])) for i in range(k)]


def _compose_road(w: _World) -> None:
    rng = w.rng
    lane = _u(rng, 2.9, 3.6)
    kind = rng.choice(3, p=[0.55, 0.25, 0.2])
    median = None
    if kind == 0:
        w.lanes = [(0.0, 1), (lane, -1)]
    elif kind == 1:
        w.lanes = [(0.0, 1)] + ([(lane, 1)] if rng.random() < 0.4 else [])
    else:
        k = int(rng.integers(0, 2))
        med = _u(rng, 1.0, 3.0) if rng.random() < 0.7 else 0.0
        base = -k * lane
        w.lanes = [(base, 1), (base + lane, 1), (base + 2 * lane + med, -1), (base + 3 * lane + med, -1)]
        if med > 0:
            median = (base + 1.5 * lane, base + 1.5 * lane + med)
    # A shoulder or bike lane on either side (road too) keeps parked cars off the traffic lanes.
    vr = min(v for v, _ in w.lanes) - lane / 2 - (_u(rng, 0.3, 1.6) if rng.random() < 0.5 else 0.0)
    vl = max(v for v, _ in w.lanes) + lane / 2 + (_u(rng, 0.3, 1.6) if rng.random() < 0.5 else 0.0)
    w.road = (vr, vl)
    S = w.S
    road_refl = w.road_refl = _u(rng, 0.22, 0.38)
    w.terrain_refl = _u(rng, 0.48, 0.65)
    # Cross street.
    if rng.random() < 0.35:
        sx = float(rng.choice([-1, 1])) * _u(rng, 10.0, 40.0)
        w.cross = (sx, _u(rng, 3.0, 5.5), _u(rng, 1.5, 3.5))
        gx = w.cross[1] + w.cross[2]
        w.intervals = [(-S, sx - gx), (sx + gx, S)]
    else:
        w.intervals = [(-S, S)]
    w.rect(-S, S, vr, vl, ROAD, road_refl)
    if w.cross:
        sx, hw, _ = w.cross
        w.rect(sx - hw, sx + hw, -S, S, ROAD, road_refl)
    # Markings (road id; bright paint).
    paint = _u(rng, 0.55, 0.85)
    for i in range(len(w.lanes) - 1):
        (va, da), (vb, db) = w.lanes[i], w.lanes[i + 1]
        vm = (va + vb) / 2 if median is None or not (va < median[0] < vb) else None
        if vm is None:
            continue
        if da != db and rng.random() < 0.5:
            w.rect(-S, S, vm - 0.06, vm + 0.06, ROAD, paint, ROAD)
        else:
            w.rect(-S, S, vm - 0.06, vm + 0.06, ROAD, paint, ROAD, period=9.0, duty=3.0)
    if rng.random() < 0.6:
        for v in (vr + 0.25, vl - 0.25):
            w.rect(-S, S, v - 0.06, v + 0.06, ROAD, paint, ROAD)
    if median is not None:
        sem = OTHER_GROUND if rng.random() < 0.6 else TERRAIN
        for a, b in w.intervals:
            w.raised_box(a, b, median[0], median[1], _u(rng, 0.1, 0.16), sem, _u(rng, 0.38, 0.55), 0.05)
        if sem == TERRAIN and median[1] - median[0] > 1.6:
            for a, b in w.intervals:
                s = a + _u(rng, 0, 10)
                while s < b:
                    w.place(_tree(rng), s, sum(median) / 2, 0.0)
                    s += _u(rng, 8, 20)


def _compose_sides(w: _World) -> None:
    rng = w.rng
    kinds = [str(rng.choice(["buildings", "gardens", "open"], p=[0.5, 0.3, 0.2])) for _ in range(2)]
    if "open" == kinds[0] == kinds[1]:
        kinds[int(rng.integers(0, 2))] = "buildings"
    parking = [rng.random() < 0.55, rng.random() < 0.55]
    parking_sem = [PARKING if rng.random() < 0.75 else ROAD for _ in range(2)]
    if not any(parking[i] and parking_sem[i] == PARKING for i in range(2)):
        i = 0 if rng.random() < 0.7 else 1
        parking[i], parking_sem[i] = True, PARKING
    grass = [rng.random() < 0.5, rng.random() < 0.5]
    if kinds == ["buildings", "buildings"] and not any(grass):
        grass[int(rng.integers(0, 2))] = True
    for i, sgn in enumerate((-1, 1)):
        edge = w.road[0] if sgn < 0 else w.road[1]
        pos = edge
        pk = None
        if parking[i]:
            pw = _u(rng, 2.0, 2.6)
            pk = _band(pos, pos + sgn * pw)
            pos += sgn * pw
        curb = _u(rng, 0.09, 0.16)
        gr = None
        grass_first = grass[i] and rng.random() < 0.6
        if grass_first:
            g = _u(rng, 1.0, 3.0)
            gr = _band(pos, pos + sgn * g)
            pos += sgn * g
        sw = _u(rng, 1.6, 4.5)
        swb = _band(pos, pos + sgn * sw)
        pos += sgn * sw
        if grass[i] and not grass_first:
            g = _u(rng, 1.0, 3.0)
            gr = _band(pos, pos + sgn * g)
            pos += sgn * g
        w.sides.append(_Side(sgn, edge, pk, parking_sem[i], swb, gr, curb, pos, kinds[i]))
    refl_sw = _u(rng, 0.4, 0.56)
    refl_pk = w.road_refl + _u(rng, 0.08, 0.16)  # paving stones: brighter than asphalt
    refl_t = _u(rng, 0.48, 0.65)
    for sd in w.sides:
        for a, b in w.intervals:
            if sd.parking:
                w.rect(a, b, sd.parking[0], sd.parking[1], sd.parking_sem,
                       refl_pk if sd.parking_sem == PARKING else w.road_refl)
            w.raised_box(a, b, sd.sidewalk[0], sd.sidewalk[1], sd.curb, SIDEWALK, refl_sw)
            if sd.grass:
                w.raised_box(a, b, sd.grass[0], sd.grass[1], sd.curb - 0.02, TERRAIN, refl_t, 0.08)
    if w.cross:
        sx, hw, sww = w.cross
        for sd in w.sides:
            v_in = sd.curb_v
            for sgn_s in (-1, 1):
                s0, s1 = sx + sgn_s * hw, sx + sgn_s * (hw + sww)
                w.raised_box(min(s0, s1), max(s0, s1), v_in, sd.sgn * w.S, sd.curb, SIDEWALK, refl_sw)


def _fill_frontage(w: _World) -> None:
    rng = w.rng
    for sd in w.sides:
        for a, b in w.intervals:
            if b - a < 4:
                continue
            if sd.kind == "buildings":
                _buildings(w, sd, a, b)
            elif sd.kind == "gardens":
                _gardens(w, sd, a, b)
            else:
                _open(w, sd, a, b)
    # Along the cross street: a few trees, hedges and buildings set back.
    if w.cross:
        sx, hw, sww = w.cross
        for sgn_s in (-1, 1):
            s_edge = sx + sgn_s * (hw + sww)
            for sd in w.sides:
                v = sd.out(sd.front, _u(rng, 2, 6))
                while abs(v) < w.S:
                    m = _tree(rng) if rng.random() < 0.6 else _bush(rng)
                    w.place(m, s_edge + sgn_s * _u(rng, 1.0, 3.0), v, 0.0)
                    v = sd.out(v, _u(rng, 6, 15))


def _building(w: _World, s0: float, s1: float, v_near: float, sgn: int, depth: float, height: float,
              refl: float, bays: bool = True) -> None:
    rng = w.rng
    m = _Model((_bx(0, 0, -0.2, height, (s1 - s0) / 2, depth / 2, BUILDING, refl, 0.05),), (s1 - s0) / 2,
               depth / 2, False)
    w.place(m, (s0 + s1) / 2, v_near + sgn * depth / 2, float(rng.normal(0, 0.01)), margin=0.0, force=True,
            z=GROUND_Z)
    for _ in range(int(rng.integers(0, 3)) if bays else 0):  # bays, porches, balconies
        L = _u(rng, 1.5, min(5.0, s1 - s0))
        sc = _u(rng, s0 + L / 2, s1 - L / 2) if s1 - s0 > L else (s0 + s1) / 2
        d = _u(rng, 0.4, 1.5)
        z0 = 0.0 if rng.random() < 0.5 else _u(rng, 2.5, 4.0)
        z1 = min(height, z0 + _u(rng, 2.5, 4.0))
        m2 = _Model((_bx(0, 0, z0, z1, L / 2, d / 2, BUILDING, refl, 0.05),), L / 2, d / 2, False)
        w.place(m2, sc, v_near - sgn * d / 2, 0.0, margin=0.0, force=True, z=GROUND_Z)


def _fence(w: _World, s0: float, s1: float, v: float, height=None) -> None:
    rng = w.rng
    h = height if height is not None else _u(rng, 0.8, 2.0)
    th = _u(rng, 0.02, 0.08)
    por = 0.0 if rng.random() < 0.5 else _u(rng, 0.2, 0.5)
    refl = _u(rng, 0.15, 0.45)
    for a, b in _pieces(s0, s1, 10.0):
        m = _Model((_bx(0, 0, 0.0, h, (b - a) / 2, th, FENCE, refl, 0.05, por),), (b - a) / 2, th, False)
        w.place(m, (a + b) / 2, v, 0.0, margin=0.0, force=True)


def _hedge(w: _World, s0: float, s1: float, v: float) -> None:
    rng = w.rng
    h, th = _u(rng, 0.8, 2.2), _u(rng, 0.3, 0.7)
    refl = _u(rng, 0.28, 0.5)
    for a, b in _pieces(s0, s1, 8.0):
        m = _Model((_bx(0, 0, 0.0, h, (b - a) / 2, th, VEGETATION, refl, 0.1, 0.1),), (b - a) / 2, th, False)
        w.place(m, (a + b) / 2, v, 0.0, margin=0.0, force=True)


def _buildings(w: _World, sd: _Side, a: float, b: float) -> None:
    rng = w.rng
    setback = 0.0 if rng.random() < 0.5 else _u(rng, 1.5, 8.0)
    if setback > 0 and rng.random() < 0.4:
        w.rect(a, b, sd.front, sd.out(sd.front, setback), OTHER_GROUND, _u(rng, 0.35, 0.55), TERRAIN)
    s = a + _u(rng, 0, 6)
    while s < b - 5:
        L = min(_u(rng, 8, 30), b - s)
        sb = max(0.0, setback + (_u(rng, -0.5, 0.5) if setback > 0 else 0.0))
        _building(w, s, s + L, sd.out(sd.front, sb), sd.sgn, _u(rng, 8, 18), _u(rng, 4, 20), _u(rng, 0.15, 0.5),
                  bays=sb > 1.6)
        gap = 0.0 if rng.random() < 0.4 else _u(rng, 1.5, 10)
        if gap > 1.5:
            r = rng.random()
            if r < 0.4:
                _fence(w, s + L + 0.2, s + L + gap - 0.2, sd.out(sd.front, 0.3))
            elif r < 0.75:
                w.place(_tree(rng), s + L + gap / 2, sd.out(sd.front, _u(rng, 1.5, 4)), 0.0)
            else:
                _hedge(w, s + L + 0.3, s + L + gap - 0.3, sd.out(sd.front, 0.6))
        s += L + gap
    if setback > 1.5:
        if rng.random() < 0.4:
            _fence(w, a, b, sd.out(sd.front, 0.2), _u(rng, 0.6, 1.4))
        if rng.random() < 0.3:
            _hedge(w, a, b, sd.out(sd.front, setback - 0.6))
        for _ in range(int(rng.poisson(setback * (b - a) / 15))):
            m = _bush(rng) if rng.random() < 0.7 else _tree(rng, big=False)
            w.place(m, _u(rng, a, b), sd.out(sd.front, _u(rng, 0.8, setback - 0.5)), 0.0)


def _gardens(w: _World, sd: _Side, a: float, b: float) -> None:
    rng = w.rng
    line = sd.out(sd.front, _u(rng, 0.05, 0.4))
    s = a
    while s < b - 2:
        L = min(_u(rng, 8, 25), b - s)
        if rng.random() < 0.65:
            _fence(w, s, s + L - 3.2, line)
            if rng.random() < 0.4:
                _hedge(w, s, s + L - 3.2, sd.out(line, 0.8))
        else:
            _hedge(w, s, s + L - 3.2, sd.out(line, 0.4))
        # Driveway through the gap, to the house.
        setback = _u(rng, 4, 12)
        w.rect(s + L - 3.1, s + L - 0.1, sd.front, sd.out(sd.front, setback), OTHER_GROUND,
               _u(rng, 0.35, 0.55), TERRAIN)
        if rng.random() < 0.3:
            w.place(_car(rng), s + L - 1.6, sd.out(sd.front, _u(rng, 3.0, setback - 0.5)), math.pi / 2)
        hl = _u(rng, 4, 7)
        sc = s + L / 2 - 1.5
        if L > 9:
            _building(w, sc - hl, sc + hl, sd.out(sd.front, setback), sd.sgn, _u(rng, 8, 12), _u(rng, 5, 10),
                      _u(rng, 0.2, 0.5))
        for _ in range(int(rng.poisson(5.0))):
            m = _tree(rng, big=rng.random() < 0.5) if rng.random() < 0.4 else _bush(rng)
            w.place(m, _u(rng, s, s + L - 3.5), sd.out(sd.front, _u(rng, 1.0, setback - 0.5)), 0.0)
        s += L


def _open(w: _World, sd: _Side, a: float, b: float) -> None:
    rng = w.rng
    if rng.random() < 0.4:
        _fence(w, a, b, sd.out(sd.front, _u(rng, 0.5, 3.0)))
    for _ in range(int(rng.poisson((b - a) / 6))):
        w.place(_tree(rng), _u(rng, a, b), sd.out(sd.front, _u(rng, 1, 25)), 0.0)
    for _ in range(int(rng.poisson((b - a) / 3))):
        w.place(_bush(rng), _u(rng, a, b), sd.out(sd.front, _u(rng, 1, 20)), 0.0)
    for _ in range(int(rng.poisson(2))):  # terrain mounds, embankments
        rx, ry = _u(rng, 3, 10), _u(rng, 2, 5)
        m = _Model((_el(0, 0, -0.3, rx, ry, _u(rng, 0.5, 1.5), TERRAIN, _u(rng, 0.48, 0.65), 0.08),), rx, ry,
                   False)
        w.place(m, _u(rng, a, b), sd.out(sd.front, _u(rng, ry + 1, 25)), _u(rng, -0.3, 0.3), margin=0.0,
                force=True, z=GROUND_Z)
    if rng.random() < 0.8:  # a wall of vegetation (wood edge)
        v = sd.out(sd.front, _u(rng, 15, 35))
        s = a
        while s < b:
            r = _u(rng, 3, 6)
            m = _Model((_el(0, 0, r * 0.7, r, r, r * _u(rng, 0.8, 1.4), VEGETATION, _u(rng, 0.28, 0.5), 0.1,
                            0.2),), r, r, False)
            w.place(m, s, sd.out(v, _u(rng, -2, 2)), 0.0, margin=0.0, force=True)
            s += r * _u(rng, 1.0, 1.6)
    if rng.random() < 0.5:
        v = sd.out(sd.front, _u(rng, 20, 40))
        s = a + _u(rng, 0, 20)
        while s < b - 8:
            L = _u(rng, 8, 25)
            _building(w, s, min(s + L, b), v, sd.sgn, _u(rng, 8, 15), _u(rng, 4, 12), _u(rng, 0.15, 0.5))
            s += L + _u(rng, 5, 20)


def _furniture(w: _World) -> None:
    """Lamps, signs, street trees, clutter and parked two-wheelers along the sidewalks."""
    rng = w.rng
    for sd in w.sides:
        inner = sd.out(sd.curb_v, 0.4)
        sw_out = sd.sidewalk[1] if sd.sgn > 0 else sd.sidewalk[0]
        for a, b in w.intervals:
            s = a + _u(rng, 0, 25)
            while s < b:
                w.place(_lamp(rng), s, inner if not sd.grass else sum(sd.grass) / 2, math.pi / 2 * -sd.sgn)
                s += _u(rng, 20, 38)
            for _ in range(int(rng.poisson(0.025 * (b - a)))):
                w.place(_sign(rng), _u(rng, a, b), sd.out(sd.curb_v, 0.3), _u(rng, -math.pi, math.pi))
            if sd.grass:
                s = a + _u(rng, 0, 8)
                while s < b:
                    w.place(_tree(rng) if rng.random() < 0.7 else _bush(rng), s, sum(sd.grass) / 2, 0.0)
                    s += _u(rng, 5, 14)
            elif rng.random() < 0.6:
                s = a + _u(rng, 0, 8)
                while s < b:
                    w.place(_tree(rng, big=rng.random() < 0.6), s, sd.out(sd.curb_v, 0.8), 0.0)
                    s += _u(rng, 8, 18)
            for _ in range(int(rng.poisson(0.04 * (b - a)))):
                w.place(_clutter(rng), _u(rng, a, b), sd.out(sw_out, -0.5), 0.0)
            for _ in range(int(rng.poisson(0.02 * (b - a)))):  # bicycle racks
                _bike_rack(w, _u(rng, a, b), sd.out(sw_out, -0.9), int(rng.integers(2, 7)))
            for _ in range(int(rng.poisson(0.012 * (b - a)))):
                w.place(_motorcycle(rng), _u(rng, a, b), sd.out(sw_out, -0.8), math.pi / 2 + _u(rng, -0.3, 0.3))
    if w.cross:  # signs at the corners
        sx, hw, sww = w.cross
        for sd in w.sides:
            for sgn_s in (-1, 1):
                if rng.random() < 0.7:
                    w.place(_sign(rng), sx + sgn_s * (hw + 0.4), sd.out(sd.front, 0.5), _u(rng, -3, 3))


def _bike_rack(w: _World, s: float, v: float, n: int) -> None:
    rng = w.rng
    gap = _u(rng, 0.55, 0.8)
    for i in range(n):
        w.place(_bicycle(rng), s + i * gap, v, math.pi / 2 + _u(rng, -0.15, 0.15), margin=0.0)


def _parked(w: _World) -> None:
    """Vehicles parked bumper to bumper in the parking lanes."""
    rng = w.rng
    for sd in w.sides:
        if not sd.parking:
            continue
        vc = sum(sd.parking) / 2
        face = 0.0 if sd.sgn < 0 else math.pi
        empty = _u(rng, 0.2, 0.8)  # how full the street is varies a lot
        for a, b in w.intervals:
            s = a + _u(rng, 0, 6)
            while s < b:
                if rng.random() < empty:
                    s += _u(rng, 3, 16)
                    continue
                r = _u(rng, 0.3, 1.0)
                if r < 0.92:
                    m = _car(rng)
                elif r < 0.95:
                    m = _other_vehicle(rng)
                elif r < 0.97:
                    m = _truck(rng)
                else:
                    m = _motorcycle(rng)
                yaw = face + (math.pi if rng.random() < 0.1 else 0.0) + float(rng.normal(0, 0.025))
                sc = s + m.half_length
                if m.half_length > 2.8 and abs(sc) < 10 + m.half_length:
                    m = _car(rng)  # no wall of a parked truck right beside the sensor
                    sc = s + m.half_length
                if sc + m.half_length > b:
                    break
                w.place(m, sc, vc + _u(rng, -0.15, 0.15), yaw, margin=0.0)
                s = sc + m.half_length + _u(rng, 0.25, 1.2)


def _traffic(w: _World) -> None:
    rng = w.rng
    for v, d in w.lanes:
        for _ in range(int(rng.poisson(1.0))):
            r = rng.random()
            m = (_car(rng) if r < 0.8 else _truck(rng) if r < 0.87 else _other_vehicle(rng) if r < 0.93
                 else _motorcyclist(rng))
            s = float(rng.choice([-1, 1])) * _u(rng, 7.0 + m.half_length, 60)
            w.place(m, s, v + float(rng.normal(0, 0.2)), (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)),
                    margin=1.0)
    for _ in range(int(rng.poisson(1.0))):
        _a_bicyclist(w, _u(rng, -50, 50))


def _a_bicyclist(w: _World, s: float) -> int | None:
    rng = w.rng
    if rng.random() < 0.5:
        v, yaw = w.road[0] + _u(rng, 0.5, 1.0), 0.0
    else:
        v, yaw = w.road[1] - _u(rng, 0.5, 1.0), math.pi
    if rng.random() < 0.5:  # ride along the parked cars instead
        sd = w.sides[0] if yaw == 0.0 else w.sides[1]
        if sd.parking:
            v = sd.out(sd.edge, -_u(rng, 0.5, 0.9))
    return w.place(_bicyclist(rng), s, v, yaw + float(rng.normal(0, 0.05)), margin=0.3)


def _sidewalk_spot(w: _World, sd: _Side, margin: float = 0.4) -> float:
    lo, hi = sd.sidewalk
    if hi - lo < 2 * margin:
        return (lo + hi) / 2
    return _u(w.rng, lo + margin, hi - margin)


def _pedestrians(w: _World, s_lo: float = -60, s_hi: float = 60, groups: float | None = None,
                 singles: float | None = None) -> None:
    rng = w.rng
    n_groups = int(rng.poisson(2.5)) if groups is None else int(groups)
    n_single = int(rng.poisson(4.0)) if singles is None else int(singles)
    for g in range(n_groups + n_single):
        sd = w.sides[int(rng.integers(0, 2))]
        sc, vc = _u(rng, s_lo, s_hi), _sidewalk_spot(w, sd)
        if g < n_groups:
            _group(w, sc, vc, int(rng.integers(2, 7)))
        else:
            w.place(_person(rng), sc, vc, _u(rng, -math.pi, math.pi))


def _group(w: _World, sc: float, vc: float, n: int) -> int:
    """Up to n persons standing close together around (sc, vc); returns how many were placed."""
    rng = w.rng
    placed = 0
    for _ in range(4 * n):
        if placed == n:
            break
        rad = 0.35 * math.sqrt(n) * math.sqrt(float(rng.random()))
        a = _u(rng, 0, 2 * math.pi)
        if w.place(_person(rng), sc + rad * math.cos(a) * 1.6, vc + rad * math.sin(a), _u(rng, -math.pi, math.pi),
                   margin=0.02) is not None:
            placed += 1
    return placed


def _guaranteed(w: _World) -> None:
    """One of each thing class close to the sensor (placed first, so that the spot is free)."""
    rng = w.rng
    near = lambda: float(rng.choice([-1, 1])) * _u(rng, 5.0, 25.0)  # noqa: E731
    for _ in range(20):
        sd = w.sides[int(rng.integers(0, 2))]
        if _group(w, near(), _sidewalk_spot(w, sd), int(rng.integers(3, 7))) >= 2:
            break
    for _ in range(20):
        if _a_bicyclist(w, near()) is not None:
            break
    for cls in (TRUCK, OTHER_VEHICLE, MOTORCYCLIST, CAR):
        for _ in range(20):
            v, d = w.lanes[int(rng.integers(0, len(w.lanes)))]
            m = THING_MODELS[cls](rng)
            s = float(rng.choice([-1, 1])) * _u(rng, 7.0 + m.half_length, 30.0 + m.half_length)
            if w.place(m, s, v + float(rng.normal(0, 0.2)),
                       (0.0 if d > 0 else math.pi) + float(rng.normal(0, 0.02)), margin=0.8) is not None:
                break
    for cls in (BICYCLE, MOTORCYCLE):
        for _ in range(20):
            sd = w.sides[int(rng.integers(0, 2))]
            v = sd.out(sd.curb_v, 0.6)
            if w.place(THING_MODELS[cls](rng), near(), v, _u(rng, -0.3, 0.3) + (math.pi if rng.random() < 0.5
                                                                                 else 0.0)) is not None:
                break
    for _ in range(20):  # a sign post near the sensor
        sd = w.sides[int(rng.integers(0, 2))]
        if w.place(_sign(rng), near(), sd.out(sd.curb_v, 0.3), _u(rng, -3, 3)) is not None:
            break


def _compose(rng: np.random.Generator) -> _World:
    w = _World(rng=rng, heading=float(rng.normal(0, 0.05)))
    w.salt = int(rng.integers(0, 2**62))
    # The ego vehicle, with room ahead and behind it in its lane.
    w.occ.place(-0.5, 0.0, 0.0, 5.5, 1.0, force=True)
    _compose_road(w)
    _compose_sides(w)
    _fill_frontage(w)
    _furniture(w)
    _guaranteed(w)
    _parked(w)
    _traffic(w)
    _pedestrians(w)
    # The ego vehicle's roof: swallows the lowest beams close to the car.
    w.b.add(BOX, (-0.3, 0.0, -0.54), (0.7, 0.78, 0.12), 0.0, 0.0, SEM_ABSORB, 0, 0.0, 0.0)
    w.b.add(PLANE, (0.0, 0.0, GROUND_Z), (0.0, 0.0, 0.0), 0.0, 0.0, SEM_GROUND, 0, 0.0, 0.02)
    return w


# ----------------------------------------------------------------------------- class guarantee


_MIN_RAYS = 25


def _try_fallback(w: _World, caster: RangeImageCaster, cls: int) -> bool:
    """Add one visible object of class ``cls`` near the sensor; False if no spot works."""
    rng = w.rng
    for attempt in range(60):
        s = float(rng.choice([-1, 1])) * _u(rng, 4.0, 15.0 + attempt)
        sd = w.sides[int(rng.integers(0, 2))]
        road_spot = _u(rng, w.road[0] + 0.6, w.road[1] - 0.6)
        if cls in THING_MODELS:
            m = THING_MODELS[cls](rng)
            if cls in (PERSON, BICYCLE, MOTORCYCLE) and attempt < 25:
                v = _sidewalk_spot(w, sd) if cls == PERSON else sd.out(sd.curb_v, 0.6)
            else:
                v = road_spot
            yaw = _u(rng, -math.pi, math.pi) if cls == PERSON else float(rng.choice([0.0, math.pi]))
        elif cls in (POLE, TRAFFIC_SIGN):
            m, v, yaw = _sign(rng), sd.out(sd.curb_v, 0.3), _u(rng, -3, 3)
        elif cls in (TRUNK, VEGETATION):
            m, v, yaw = _tree(rng, big=cls == VEGETATION), sd.out(sd.curb_v, 0.8), 0.0
        elif cls == FENCE:
            L = _u(rng, 3, 8)
            m = _Model((_bx(0, 0, 0.0, _u(rng, 0.9, 1.6), L / 2, 0.04, FENCE, _u(rng, 0.15, 0.45), 0.05),), L / 2,
                       0.04, False)
            v, yaw = sd.out(sd.front, 0.3), 0.0
        elif cls == BUILDING:
            L = _u(rng, 6, 15)
            m = _Model((_bx(0, 0, -0.2, _u(rng, 4, 10), L / 2, 4.0, BUILDING, _u(rng, 0.15, 0.5), 0.05),), L / 2,
                       4.0, False)
            v, yaw = sd.out(sd.front, 4.5), 0.0
        else:
            return False
        got = w.occ._cells(s, v, yaw, m.half_length + 0.1, m.half_width + 0.1)
        if got is None or np.any(w.occ.grid[got[0]] & got[1]):
            continue
        n0 = len(w.b.rows)
        probe = _Builder()
        probe.rows = list(w.b.rows)
        probe.next_instance = w.b.next_instance
        x, y = w.world(s, v)
        probe.add_model(m, x, y, w.support(s, v), w.heading + yaw)
        scene = probe.freeze(w.salt, None)
        new = range(n0, scene.n)
        if caster.visible(scene, new) >= _MIN_RAYS:
            w.occ.place(s, v, yaw, m.half_length, m.half_width, 0.1, force=True)
            w.b.rows = probe.rows
            w.b.next_instance = probe.next_instance
            caster.add(scene, new)
            return True
    return False


def _ground_patch(w: _World, caster: RangeImageCaster, scene: Scene, cls: int) -> bool:
    """Paint a patch of ground class ``cls`` over visible terrain (or other ground) near the sensor."""
    rng = w.rng
    plane = np.nonzero(scene.kind == PLANE)[0]
    hit = np.isin(caster.ids, plane) & (caster.ranges < 35)
    if not hit.any():
        return False
    pts = caster.wdirs[hit] * caster.ranges[hit][:, None]
    lay = w.layout()
    sem, _ = lay.classify(pts[:, 0], pts[:, 1])
    for canvas in (TERRAIN, OTHER_GROUND, PARKING, ROAD):
        if canvas == cls:
            continue
        idx = np.nonzero(sem == canvas)[0]
        if idx.size < _MIN_RAYS:
            continue
        for _ in range(10):
            i = int(idx[rng.integers(0, idx.size)])
            c, s_ = math.cos(w.heading), math.sin(w.heading)
            ss = c * pts[i, 0] + s_ * pts[i, 1]
            vv = -s_ * pts[i, 0] + c * pts[i, 1]
            hs, hv = _u(rng, 2, 5), _u(rng, 1.5, 3)
            ps = c * pts[:, 0] + s_ * pts[:, 1]
            pv = -s_ * pts[:, 0] + c * pts[:, 1]
            inside = (np.abs(ps - ss) <= hs) & (np.abs(pv - vv) <= hv) & (sem == canvas)
            if inside.sum() >= _MIN_RAYS:
                w.rect(ss - hs, ss + hs, vv - hv, vv + hv, cls, _u(rng, 0.35, 0.55), canvas)
                return True
    return False


# ------------------------------------------------------------------------------------ the scan


def compose_scene(seed: int) -> Scene:
    """The street scene of ``generate_scan(seed)``, before the objects that scan may add to make
    every class visible (those depend on the ray casting). Ground-plane points are labelled by
    ``scene.layout``."""
    w = _compose(np.random.default_rng(seed))
    return w.b.freeze(w.salt, w.layout())


def generate_scan(seed: int) -> SynthScan:
    """A labelled synthetic scan; the same seed gives the same scan, bit for bit.

    Returns ``SynthScan`` with points float32[N, 4] (x, y, z metres in the sensor frame, intensity
    in [0, 1]) and labels uint32[N]; N is 100k-130k. Every one of the 19 classes has points.
    """
    rng = np.random.default_rng(seed)
    w = _compose(rng)
    # The vehicle pitches and rolls a little (and roads slope): the sensor is tilted against the scene.
    pitch = float(np.clip(rng.normal(0.0, math.radians(0.5)), -math.radians(1.5), math.radians(1.5)))
    roll = float(np.clip(rng.normal(0.0, math.radians(0.4)), -math.radians(1.2), math.radians(1.2)))
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    world_from_sensor = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array(
        [[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    az0 = float(rng.uniform(-math.pi, -math.pi + 2 * math.pi / N_AZIMUTH))
    caster = RangeImageCaster(HDL64_ELEVATIONS_DEG, az0, N_AZIMUTH, world_from_sensor)
    scene = w.b.freeze(w.salt, None)
    caster.add(scene, range(scene.n))

    # Guarantee every class (checked on rays, before dropout).
    for _ in range(3):
        scene = w.b.freeze(w.salt, w.layout())
        counts = _class_ray_counts(caster, scene)
        missing = [c for c in CLASS_RAW_IDS if counts.get(c, 0) < _MIN_RAYS]
        if not missing:
            break
        for cls in missing:
            if cls in (PARKING, OTHER_GROUND, TERRAIN, ROAD):
                ok = _ground_patch(w, caster, scene, cls)
            elif cls == SIDEWALK:
                ok = False
            else:
                ok = _try_fallback(w, caster, cls)
            if not ok:
                log.debug("seed %d: could not make class %d visible", seed, cls)
    scene = w.b.freeze(w.salt, w.layout())
    return _to_points(scene, caster, rng)


def _class_ray_counts(caster: RangeImageCaster, scene: Scene) -> dict[int, int]:
    hit = (caster.ids >= 0) & (caster.ranges <= MAX_RANGE)
    ids = caster.ids[hit]
    sem = scene.semantic[ids].copy()
    g = sem == SEM_GROUND
    if g.any() and scene.layout is not None:
        pts = caster.wdirs[hit][g] * caster.ranges[hit][g][:, None]
        sem[g], _ = scene.layout.classify(pts[:, 0], pts[:, 1])
    u, c = np.unique(sem, return_counts=True)
    return {int(a): int(b) for a, b in zip(u, c)}


def _undulation(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, amplitude: float,
                wavelength: tuple[float, float] = (15.0, 60.0), waves: int = 4) -> np.ndarray:
    """A smooth random height field (metres) at x, y (metres), zero at the sensor, |h| <~ amplitude."""
    h = np.zeros_like(x)
    for _ in range(waves):
        k = 2 * math.pi / _u(rng, *wavelength)
        a = _u(rng, 0, 2 * math.pi)
        ph = _u(rng, 0, 2 * math.pi)
        h += (np.sin(k * (math.cos(a) * x + math.sin(a) * y) + ph) - math.sin(ph)) * (amplitude / waves)
    return h


def _to_points(scene: Scene, caster: RangeImageCaster, rng: np.random.Generator) -> SynthScan:
    """Turn the depth buffer into noisy, labelled points (dropout, noise, intensity, outliers)."""
    H, W = caster.ranges.shape
    ids_all = caster.ids
    keep = (ids_all >= 0) & (caster.ranges <= MAX_RANGE) & (caster.ranges >= MIN_RANGE)
    keep &= scene.semantic[np.maximum(ids_all, 0)] != SEM_ABSORB
    keep[:, rng.choice(W, size=int(rng.integers(0, 41)), replace=False)] = False  # lost packets
    n_hit = int(keep.sum())
    p = float(rng.uniform(0.05, 0.09))
    floor = 101_000
    if n_hit * (1 - p) < floor:
        p = max(0.0, 1.0 - floor / max(n_hit, 1))
    keep &= rng.random((H, W)) >= p
    rows, cols = np.nonzero(keep)
    ids = ids_all[rows, cols]
    t = caster.ranges[rows, cols]
    d = caster.wdirs[rows, cols]  # scene frame, for the physics; points are made in the sensor frame
    hitp = d * t[:, None]

    sem = scene.semantic[ids].copy()
    refl = scene.reflectivity[ids].copy()
    ground = sem == SEM_GROUND
    if scene.layout is not None and ground.any():
        sem[ground], refl[ground] = scene.layout.classify(hitp[ground, 0], hitp[ground, 1])
    else:
        sem[ground] = ROAD
    inst = scene.instance[ids].copy()

    n = surface_normals(scene, ids, hitp)
    cos_inc = np.abs(np.sum(n * d, axis=1))
    tex = scene.texture[ids].copy()
    tex[ground] = np.where(sem[ground] == TERRAIN, 0.08, np.where(sem[ground] == PARKING, 0.05, 0.03))
    refl = refl + rng.normal(0.0, 1.0, refl.shape) * tex
    intensity = np.clip(refl * (0.55 + 0.45 * cos_inc) + rng.normal(0.0, 0.015, refl.shape), 0.0, 1.0)

    # The ground is not a perfect plane: move ground-plane returns along their ray onto a gently
    # undulating surface (a few cm on pavement, more on terrain), level under the sensor.
    gp = ground & (scene.kind[ids] == PLANE)
    dz_surf = _undulation(rng, hitp[gp, 0], hitp[gp, 1], _u(rng, 0.01, 0.05))
    dz_surf += np.where(sem[gp] == TERRAIN, 1.0, 0.0) * _undulation(rng, hitp[gp, 0], hitp[gp, 1],
                                                                      _u(rng, 0.05, 0.2), wavelength=(4.0, 20.0))
    t[gp] = t[gp] + np.clip(dz_surf / np.minimum(d[gp, 2], -0.02), -3.0, 3.0)
    # Grass is rough: a couple of cm of height noise, along the ray so the point stays on its beam.
    rough = sem == TERRAIN
    dz_rough = rng.normal(0.0, 0.02, int(rough.sum()))
    t[rough] = t[rough] + np.clip(dz_rough / np.minimum(d[rough, 2], -0.02), -0.5, 0.5)

    # Range noise; leaves let the beam in a little before it returns.
    por = scene.porosity[ids]
    t = t + rng.normal(0.0, RANGE_NOISE_STD, t.shape)
    leafy = (sem == VEGETATION) & (por > 0)
    t[leafy] += np.minimum(rng.exponential(0.12, int(leafy.sum())), 0.5)
    # What the adjustments pushed past the sensor's range gives no return.
    ok = (t <= MAX_RANGE) & (t >= MIN_RANGE)
    d, t, sem, inst, intensity = d[ok], t[ok], sem[ok], inst[ok], intensity[ok]
    xyz = d * t[:, None]

    # Outliers: multipath returns that appear below the road, and a few dust returns.
    road_idx = np.nonzero(sem == ROAD)[0]
    k1 = min(int(rng.poisson(20)), road_idx.size)
    mp = rng.choice(road_idx, size=k1, replace=False) if k1 else np.zeros(0, dtype=np.int64)
    xyz[mp] = d[mp] * np.minimum(t[mp] + rng.uniform(3.0, 25.0, k1), MAX_RANGE)[:, None]
    k2 = int(rng.poisson(8))
    du = rng.choice(t.size, size=min(k2, t.size), replace=False)
    xyz[du] = d[du] * (rng.uniform(0.1, 0.9, du.size) * t[du])[:, None]
    sem[mp], sem[du], inst[mp], inst[du] = OUTLIER, OUTLIER, 0, 0
    intensity[mp] *= 0.3
    intensity[du] = rng.uniform(0.0, 0.1, du.size)

    # Renumber the visible instances 1..K in order of first appearance.
    thing = inst > 0
    if thing.any():
        uniq, first = np.unique(inst[thing], return_index=True)
        order = np.argsort(first)
        new = np.empty(uniq.size, dtype=np.int64)
        new[order] = np.arange(1, uniq.size + 1)
        inst[thing] = new[np.searchsorted(uniq, inst[thing])]

    points = np.empty((t.size, 4), dtype=np.float32)
    points[:, :3] = xyz @ caster.rot  # scene frame -> sensor frame (row vectors: x @ R = R^T x)
    points[:, 3] = intensity
    labels = (sem.astype(np.uint32) & np.uint32(0xFFFF)) | (inst.astype(np.uint32) << np.uint32(16))
    return SynthScan(points=points, labels=labels)


# ---------------------------------------------------------------------------------- datasets


def frame_seed(base_seed: int, sequence: str, frame: int) -> int:
    """Seed of scan ``frame`` of ``sequence`` under ``base_seed`` (stable across runs, 63 bits)."""
    key = f"scan-synth/v{SYNTH_VERSION}/{int(base_seed)}/{sequence}/{int(frame)}".encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") >> 1


_SEQ_RE = re.compile(r"^\d\d$")


def check_sequences(sequences: Sequence[str]) -> tuple[str, ...]:
    """Validated sequence names: two digits each, no repeats. Raises ValueError naming the bad one."""
    seqs = tuple(str(s) for s in sequences)
    if not seqs:
        raise ValueError("no sequences given (expected names like 00 08)")
    for s in seqs:
        if not _SEQ_RE.match(s):
            raise ValueError(f"sequence {s!r} is not two digits (expected e.g. 00, 08)")
    dup = sorted({s for s in seqs if seqs.count(s) > 1})
    if dup:
        raise ValueError(f"sequence(s) given twice: {', '.join(dup)}")
    return seqs


def write_synthetic_dataset(out: Path, sequences: Sequence[str], frames: int, seed: int, *,
                            progress: Callable[[int], None] | None = None) -> int:
    """Write a SemanticKITTI tree of synthetic scans under ``out``; returns the number written.

    Files: ``out/sequences/XX/velodyne/NNNNNN.bin`` and ``out/sequences/XX/labels/NNNNNN.label`` for
    frames 0..frames-1 of each sequence, scan = ``generate_scan(frame_seed(seed, XX, frame))``, plus
    ``out/synth.json`` (generator version, seed, sequences, frames). Every file is written
    atomically. ``progress``, if given, is called after each scan with the number written so far.
    """
    from scan.runtime.io import atomic_write_bytes, write_bin, write_label

    seqs = check_sequences(sequences)
    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    out = Path(out)
    done = 0
    t0 = time.perf_counter()
    for seq in seqs:
        root = out / "sequences" / seq
        for f in range(int(frames)):
            scan = generate_scan(frame_seed(seed, seq, f))
            write_bin(root / "velodyne" / f"{f:06d}.bin", scan.points)
            write_label(root / "labels" / f"{f:06d}.label", scan.labels)
            done += 1
            log.debug("wrote %s/%06d (%d points)", seq, f, scan.points.shape[0])
            if progress is not None:
                progress(done)
    meta = {
        "generator": "scan.synth",
        "version": SYNTH_VERSION,
        "seed": int(seed),
        "sequences": list(seqs),
        "frames": int(frames),
        "frame_seed": "blake2b-64('scan-synth/v{version}/{seed}/{sequence}/{frame}') >> 1",
        "sensor": {"beams": int(HDL64_ELEVATIONS_DEG.size), "azimuth_steps": N_AZIMUTH,
                   "height_m": SENSOR_HEIGHT, "max_range_m": MAX_RANGE},
    }
    atomic_write_bytes(out / "synth.json", (json.dumps(meta, indent=2) + "\n").encode())
    log.info("wrote %d synthetic scans to %s in %.1f s", done, out, time.perf_counter() - t0)
    return done
