"""Objects of a panoptic result: one record per thing instance, with an oriented footprint box.

``objects_from_labels`` turns per-point classes and instance ids into ``SceneObject`` records:
point count, centroid (mean of the points), the minimum-area rectangle around the points' (x, y)
footprint (rotating calipers over the edges of their 2-D convex hull), the z extent and the
heatmap score of the instance's centre. numpy only.

Box convention: ``yaw`` (radians, in [-pi/2, pi/2)) is the direction of the box's ``length`` axis
from +x towards +y, ``length >= width``; a single point gives a zero-size box with yaw 0, collinear
points a box of width 0 along their line.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping

import numpy as np

from .labels import KITTI_LEARNING_MAP, KITTI_RAW_NAMES, NUSCENES_CLASS_NAMES

__all__ = ["SceneObject", "convex_hull", "instance_groups", "min_area_rect", "objects_from_labels",
           "output_class_names", "output_learning_ids"]

# Hull vertices closer than this (metres) to the hull edge of their neighbours are dropped, so that
# near-collinear float noise does not add edges (and candidate angles) to the calipers.
_HULL_EPS = 1e-9


@dataclass(frozen=True)
class SceneObject:
    """One instance of a scan.

    id: instance id (as in ``PanopticResult.instance``). label_id: its class as label files write it
    (raw SemanticKITTI id, 10 = car; nuScenes challenge id); learning_id: the same class as the model
    and ``--info`` number it (SemanticKITTI 1..19, 1 = car; nuScenes: the challenge id); class_name.
    num_points: points of the instance. centroid: (x, y, z) metres, mean of its points.
    center: (x, y, z) metres, centre of the box (footprint rectangle centre; z midway between
    z_min and z_max). length, width, height: metres (length >= width, along yaw and across it;
    height = z_max - z_min). yaw: radians in [-pi/2, pi/2), direction of the length axis from +x
    towards +y. z_min, z_max: metres. score: heatmap score of the instance's centroid cell.
    track_id, age, velocity: set by ``scan.runtime.tracking`` (then ``id`` is the track id too):
    scans since the track's birth, and (vx, vy, vz) m/s; None (and left out of ``to_dict``)
    otherwise.
    """

    id: int
    label_id: int
    learning_id: int
    class_name: str
    num_points: int
    centroid: tuple[float, float, float]
    center: tuple[float, float, float]
    length: float
    width: float
    height: float
    yaw: float
    z_min: float
    z_max: float
    score: float
    track_id: int | None = None
    age: int | None = None
    velocity: tuple[float, float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (tuples become lists; the track fields only when tracked)."""
        d = asdict(self)
        for k in ("centroid", "center", "velocity"):
            if d[k] is not None:
                d[k] = list(d[k])
        if self.track_id is None:
            for k in ("track_id", "age", "velocity"):
                del d[k]
        return d


def convex_hull(xy: np.ndarray) -> np.ndarray:
    """float64[H, 2]: the convex hull of points xy float[P, 2], counter-clockwise, no collinear
    vertices; H = 1 for coincident points, 2 for collinear ones.

    Andrew's monotone chain. Points strictly inside the octagon of the extreme points in eight
    directions cannot be hull vertices and are dropped first (vectorised), which leaves the Python
    loop a few hundred points at most.
    """
    pts = np.unique(np.asarray(xy, dtype=np.float64).reshape(-1, 2), axis=0)  # sorted by (x, y)
    if pts.shape[0] > 16:
        pts = _drop_interior(pts)
    if pts.shape[0] <= 2:
        return pts

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    lower: list[np.ndarray] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= _HULL_EPS:
            lower.pop()
        lower.append(p)
    upper: list[np.ndarray] = []
    for p in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= _HULL_EPS:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def _drop_interior(pts: np.ndarray) -> np.ndarray:
    """The points of float64[P, 2] (sorted, distinct) not strictly inside the convex polygon of
    their extreme points along eight directions (which keeps every hull vertex)."""
    dirs = np.array([[1, 0], [1, 1], [0, 1], [-1, 1], [-1, 0], [-1, -1], [0, -1], [1, -1]], np.float64)
    ext = np.unique(np.argmax(pts @ dirs.T, axis=0))
    poly = pts[ext]
    if poly.shape[0] < 3:
        return pts
    c = poly.mean(axis=0)
    poly = poly[np.argsort(np.arctan2(poly[:, 1] - c[1], poly[:, 0] - c[0]))]  # counter-clockwise
    a, b = poly, np.roll(poly, -1, axis=0)
    # inside: strictly left of every edge a -> b (with a margin, so boundary points stay)
    side = ((b[:, 0] - a[:, 0])[None] * (pts[:, 1:2] - a[None, :, 1])
            - (b[:, 1] - a[:, 1])[None] * (pts[:, 0:1] - a[None, :, 0]))
    inside = (side > 1e-9).all(axis=1)
    return pts[~inside]


def min_area_rect(xy: np.ndarray) -> tuple[float, float, float, float, float]:
    """The minimum-area rectangle around points xy float[P, 2] (metres), P >= 1.

    Returns (cx, cy, length, width, yaw): centre, side along yaw (>= the other side), side across,
    and yaw in [-pi/2, pi/2) radians. One side of a minimum-area rectangle lies on a hull edge
    (Freeman and Shapira, 1975), so only the hull edges' directions are tried; among rectangles of
    equal area (to 1e-12 relative) the first edge of the hull wins, which makes it deterministic.
    """
    hull = convex_hull(xy)
    if hull.shape[0] == 1:
        return float(hull[0, 0]), float(hull[0, 1]), 0.0, 0.0, 0.0
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.arctan2(edges[:, 1], edges[:, 0]) % (math.pi / 2)  # a rectangle repeats every 90 deg
    u = np.stack([np.cos(angles), np.sin(angles)], axis=1)        # [E, 2] side directions
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    pu, pv = hull @ u.T, hull @ v.T                                # [H, E] projections
    eu, ev = pu.max(axis=0) - pu.min(axis=0), pv.max(axis=0) - pv.min(axis=0)
    area = eu * ev
    best = int(np.flatnonzero(area <= area.min() * (1 + 1e-12) + 1e-300)[0])
    mu = 0.5 * (pu[:, best].max() + pu[:, best].min())
    mv = 0.5 * (pv[:, best].max() + pv[:, best].min())
    cx, cy = mu * u[best] + mv * v[best]
    length, width, yaw = float(eu[best]), float(ev[best]), float(angles[best])
    if width > length:
        length, width, yaw = width, length, yaw + math.pi / 2
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2
    return float(cx), float(cy), length, width, yaw


def instance_groups(instance: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """The points of each instance: [(id, int64 indices, ascending)] for every id > 0, by increasing id."""
    instance = np.asarray(instance, dtype=np.int64)
    idx = np.flatnonzero(instance > 0)
    if idx.size == 0:
        return []
    order = idx[np.argsort(instance[idx], kind="stable")]
    ids, starts = np.unique(instance[order], return_index=True)
    return [(int(i), g) for i, g in zip(ids, np.split(order, starts[1:]))]


def objects_from_labels(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray,
                        centroid_scores: np.ndarray,
                        class_names: Mapping[int, str], learning_ids: Mapping[int, int]) -> list[SceneObject]:
    """One ``SceneObject`` per instance id > 0, by increasing id.

    xyz: float[N, 3] metres; semantic: int[N] label ids (one per instance, as the
    post-processing's majority vote leaves them); instance: int[N], 0 = no instance;
    centroid_scores: float32[K], row k the score of instance k + 1; class_names: label id → name
    (an id it lacks gets ``"class-<id>"``); learning_ids: label id → learning id (0 when it lacks it:
    ignored).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    objects = []
    for inst_id, rows in instance_groups(instance):
        n = rows.shape[0]
        p = xyz[rows]
        cls = int(np.bincount(np.asarray(semantic)[rows]).argmax())
        cx, cy, length, width, yaw = min_area_rect(p[:, :2])
        z0, z1 = float(p[:, 2].min()), float(p[:, 2].max())
        score = float(centroid_scores[inst_id - 1]) if inst_id - 1 < len(centroid_scores) else float("nan")
        objects.append(SceneObject(
            id=int(inst_id), label_id=cls, learning_id=int(learning_ids.get(cls, 0)),
            class_name=class_names.get(cls, f"class-{cls}"), num_points=int(n),
            centroid=tuple(float(c) for c in p.mean(axis=0)), center=(cx, cy, 0.5 * (z0 + z1)),
            length=length, width=width, height=z1 - z0, yaw=yaw, z_min=z0, z_max=z1, score=score))
    return objects


def output_class_names(dataset: str) -> dict[int, str]:
    """Class id → name for the ids a model of ``dataset`` (``ModelMetadata.dataset``) writes: raw
    SemanticKITTI ids ("semantickitti") or nuScenes challenge ids ("nuscenes")."""
    _check_dataset(dataset)
    if dataset == "semantickitti":
        return dict(KITTI_RAW_NAMES)
    return dict(enumerate(NUSCENES_CLASS_NAMES))


def _check_dataset(dataset: object) -> None:
    """ValueError unless ``dataset`` names a dataset whose class tables the runtime has (a class
    count or a typo would otherwise silently give another dataset's names)."""
    if dataset not in ("semantickitti", "nuscenes"):
        raise ValueError(f"dataset must be 'semantickitti' or 'nuscenes', got {dataset!r}")


def output_learning_ids(dataset: str) -> dict[int, int]:
    """Label id → learning id for the ids a model of ``dataset`` (``ModelMetadata.dataset``) writes:
    SemanticKITTI raw ids through the learning map (10 car → 1, 11 bicycle → 2), nuScenes challenge
    ids unchanged."""
    _check_dataset(dataset)
    if dataset == "semantickitti":
        return dict(KITTI_LEARNING_MAP)
    return {i: i for i in range(len(NUSCENES_CLASS_NAMES))}
