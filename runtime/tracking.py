"""Instance ids that last over a drive: a multi-object tracker on the objects of each scan. numpy only
(scipy's ``linear_sum_assignment`` is used when installed, the ``tracking`` extra; a numpy
Hungarian solver gives the same assignment otherwise).

Each scan's objects (``PanopticResult.objects()``) are matched to the live tracks:

* Motion prediction: every track predicts its centroid (x, y of the mean of its points) with a
  constant velocity. With a pose per scan (sensor → world, 4 x 4; KITTI ``poses.txt`` through
  ``read_kitti_poses``) tracks live in the world frame, so a parked car stays put however fast
  the sensor moves; without poses they live in the sensor frame and the ego motion is part of
  every track's velocity.
* Association: gated by class group (an object only matches a track of its group in
  ``CLASS_GROUPS``: vehicles, two-wheelers, persons, so that a van seen as a car, then a truck,
  stays one track; ``gate="class"`` asks for the same class), on the distance between the
  object's centroid and the track's prediction, at most ``max_distance`` metres (3; plus
  ``max_speed`` x dt for a track seen once, whose velocity is unknown); one-to-one with the least
  total distance (Hungarian). The object's newest class is the track's.
* A matched track takes the object's position and updates its velocity (exponential smoothing);
  an unmatched track survives ``max_misses`` scans (coasting on its velocity); an unmatched
  object starts a track. Ids are 1, 2, 3, … in order of birth, unique over the drive up to
  ``MAX_INSTANCE_ID`` (32767, the label's instance bits the official evaluator reads); after that
  they restart at the lowest id no live track holds.

``Tracker.update(result, pose=None, stamp=None)`` returns the result with the track ids as its
instance ids (``labels`` too) and objects that carry ``track_id``, ``age`` and ``velocity``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .postprocess import MAX_INSTANCE_ID

__all__ = ["CLASS_GROUPS", "Tracker", "DriveTracker", "Track", "assign", "class_groups", "hungarian",
           "instance_centroids", "read_kitti_poses", "read_kitti_times"]

# Cost of a forbidden pair in the assignment matrix: far above any gated distance.
_FORBIDDEN = 1e9


@dataclass
class Track:
    """One tracked object. position / velocity: float64[2] metres and m/s in the tracking frame
    (world with poses, sensor otherwise). age: scans since birth; hits: scans matched;
    misses: scans unmatched since the last match; stamp: seconds of the last update; group: the
    key that gates its association (its class, or the class's group)."""

    id: int
    label_id: int
    position: np.ndarray
    velocity: np.ndarray
    stamp: float
    age: int = 0
    hits: int = 1
    misses: int = 0
    group: int = 0


#: Classes one object may flip between from scan to scan (a van seen as a car, then as a truck; a
#: bicyclist as a bicycle): ``Tracker(gate="group")`` associates within these groups, by class name.
CLASS_GROUPS = {"vehicle": ("car", "truck", "bus", "other-vehicle", "on-rails", "trailer", "construction_vehicle"),
                "two-wheeler": ("bicycle", "motorcycle", "bicyclist", "motorcyclist"),
                "person": ("person", "pedestrian")}


def class_groups(class_names: Mapping[int, str]) -> dict[int, int]:
    """Class id → association group: 1, 2, 3 for the groups of ``CLASS_GROUPS`` (a ``moving-``
    class with its static twin), 1000 + id for a class outside them (its own group)."""
    member = {name: k + 1 for k, names in enumerate(CLASS_GROUPS.values()) for name in names}
    return {int(c): member.get(str(n).removeprefix("moving-"), 1000 + int(c)) for c, n in class_names.items()}


def hungarian(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost one-to-one assignment of a float[R, C] matrix (finite): (rows, cols), int64,
    min(R, C) pairs sorted by row. Shortest augmenting paths with potentials, O(n^2 m)."""
    c = np.asarray(cost, dtype=np.float64)
    transposed = c.shape[0] > c.shape[1]
    if transposed:
        c = c.T
    n, m = c.shape
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    u, v = np.zeros(n + 1), np.zeros(m + 1)
    owner = np.zeros(m + 1, dtype=np.int64)  # owner[j]: row (1-based) assigned to column j; 0: none
    for i in range(1, n + 1):
        owner[0] = i
        j0 = 0
        minv = np.full(m + 1, np.inf)
        way = np.zeros(m + 1, dtype=np.int64)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = owner[j0]
            free = ~used[1:]
            cur = c[i0 - 1] - u[i0] - v[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[owner[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if owner[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            owner[j0] = owner[j1]
            j0 = j1
    cols = np.flatnonzero(owner[1:] > 0)
    rows = owner[1:][cols] - 1
    if transposed:
        rows, cols = cols, rows
    order = np.argsort(rows)
    return rows[order].astype(np.int64), cols[order].astype(np.int64)


def assign(cost: np.ndarray, gate: np.ndarray, *, solver: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Pairs (rows, cols) of the minimum-cost assignment of float[R, C] ``cost`` among the pairs with
    ``cost <= gate`` (gate broadcasts against cost); solver "scipy", "numpy" or "auto" (scipy when
    installed). The solvers agree on the total cost; pairs beyond the gate are never returned."""
    allowed = np.asarray(cost) <= gate
    c = np.where(allowed, cost, _FORBIDDEN)
    if solver not in ("auto", "scipy", "numpy"):
        raise ValueError(f"solver must be auto, scipy or numpy, got {solver!r}")
    rows = cols = None
    if solver != "numpy":
        try:
            from scipy.optimize import linear_sum_assignment
        except ImportError:
            if solver == "scipy":
                raise
        else:
            rows, cols = linear_sum_assignment(c)
    if rows is None:
        rows, cols = hungarian(c)
    ok = allowed[rows, cols]
    return np.asarray(rows)[ok].astype(np.int64), np.asarray(cols)[ok].astype(np.int64)


def read_kitti_times(path: str | Path) -> np.ndarray:
    """float64[F]: seconds of each scan from a KITTI ``times.txt`` (one number a line)."""
    try:
        t = np.loadtxt(path, dtype=np.float64, ndmin=1)
    except ValueError as e:
        raise ValueError(f"{path}: not a KITTI times.txt (one number of seconds a line): {e}") from None
    return t


def _read_tr(calib: str | Path) -> np.ndarray:
    """float64[4, 4]: the velodyne → camera transform ``Tr`` of a KITTI ``calib.txt``."""
    for line in Path(calib).read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            vals = np.array(rest.split(), dtype=np.float64)
            if vals.size != 12:
                raise ValueError(f"{calib}: Tr has {vals.size} numbers, expected 12 (3 x 4)")
            return np.vstack([vals.reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
    raise ValueError(f"{calib}: no 'Tr:' line (the velodyne to camera transform)")


def read_kitti_poses(poses: str | Path, calib: str | Path | None = None) -> np.ndarray:
    """float64[F, 4, 4]: sensor → world pose of each scan from a KITTI ``poses.txt`` (12 numbers a
    line, row-major 3 x 4, camera frame). With ``calib`` (its ``Tr``), the LiDAR poses
    Tr^-1 · P · Tr, as SemanticKITTI defines them; without, the poses as written."""
    try:
        vals = np.loadtxt(poses, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise ValueError(f"{poses}: not a KITTI poses.txt: {e}") from None
    if vals.shape[1] != 12:
        raise ValueError(f"{poses}: {vals.shape[1]} numbers a line, expected 12 (a 3 x 4 pose)")
    p = np.tile(np.eye(4), (vals.shape[0], 1, 1))
    p[:, :3, :] = vals.reshape(-1, 3, 4)
    if calib is not None:
        tr = _read_tr(calib)
        p = np.linalg.inv(tr)[None] @ p @ tr[None]
    return p


def instance_centroids(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The instances of one scan: (int64[D] their ids > 0, increasing; float64[D, 3] the mean of their
    points, metres; int64[D] the class of each, read at one of its points).

    xyz: float[M, 3] metres; semantic: int[M] classes; instance: int[M] ids >= 0 (0: none).
    """
    inst = np.asarray(instance, dtype=np.int64)
    xyz = np.asarray(xyz, dtype=np.float64)
    k = int(inst.max(initial=0))
    counts = np.bincount(inst, minlength=k + 1)
    present = np.flatnonzero(counts[1:] > 0) + 1
    cent = np.stack([np.bincount(inst, weights=xyz[:, a], minlength=k + 1) for a in range(3)], axis=1)
    cent = cent[present] / counts[present, None]
    first = np.zeros(k + 1, dtype=np.int64)
    first[inst[::-1]] = np.arange(inst.size)[::-1]
    return present, cent, np.asarray(semantic, dtype=np.int64)[first[present]]


class Tracker:
    """Tracks objects over the scans of one drive (see the module's docstring).

    max_distance: metres between an object and a track's prediction for them to match.
    max_speed: m/s an object may move between a track's first and second scan (its velocity is not
    known yet): widens that track's gate by max_speed x dt. max_misses: scans a track survives
    unmatched. max_misses_static: the same for a track slower than ``static_speed`` m/s (a parked
    car hidden behind a passing one; None: max_misses). merge_radius: metres within which an
    object that no track takes joins the object of its group matched nearest to it (a fragment of
    a split object; 0: never). gate: "class" (an object matches tracks of its class) or "group"
    (of its ``CLASS_GROUPS`` group; ``update`` reads the groups from the result's class names).
    period: seconds between scans when no stamps are given (10 Hz).
    smoothing: weight of the newest velocity measurement. solver: the assignment ("auto", "scipy",
    "numpy").
    """

    def __init__(self, *, max_distance: float = 3.0, max_speed: float = 20.0, max_misses: int = 3,
                 max_misses_static: int | None = None, static_speed: float = 1.0, merge_radius: float = 0.0,
                 gate: str = "group", period: float = 0.1, smoothing: float = 0.5, solver: str = "auto") -> None:
        if not (max_distance > 0 and max_speed >= 0 and max_misses >= 0 and period > 0 and 0 < smoothing <= 1
                and merge_radius >= 0 and static_speed >= 0
                and (max_misses_static is None or max_misses_static >= 0)):
            raise ValueError("max_distance and period must be > 0, max_speed, max_misses, max_misses_static, "
                             f"static_speed and merge_radius >= 0, smoothing in (0, 1]; got {max_distance}, "
                             f"{period}, {max_speed}, {max_misses}, {max_misses_static}, {static_speed}, "
                             f"{merge_radius}, {smoothing}")
        self.max_distance, self.max_speed, self.max_misses = float(max_distance), float(max_speed), int(max_misses)
        self.max_misses_static = self.max_misses if max_misses_static is None else int(max_misses_static)
        self.static_speed, self.merge_radius = float(static_speed), float(merge_radius)
        if gate not in ("class", "group"):
            raise ValueError(f"gate must be 'class' or 'group', got {gate!r}")
        self.period, self.smoothing, self.solver, self.gate = float(period), float(smoothing), solver, gate
        self.tracks: list[Track] = []
        self._next_id = 1
        self._stamp: float | None = None

    def _new_id(self) -> int:
        """The next id: 1, 2, … up to MAX_INSTANCE_ID, then the lowest id no live track holds."""
        if self._next_id <= MAX_INSTANCE_ID:
            self._next_id += 1
            return self._next_id - 1
        live = np.zeros(MAX_INSTANCE_ID + 2, dtype=bool)
        live[[t.id for t in self.tracks]] = True
        live[0] = True
        return int(np.argmin(live))

    def _frame_xy(self, centroids: np.ndarray, n: int, pose: np.ndarray | None) -> np.ndarray:
        """float64[n, 2]: the objects' x, y in the tracking frame (world with a pose)."""
        xyz = np.asarray(centroids, dtype=np.float64)
        xyz = xyz.reshape(n, xyz.shape[-1] if xyz.ndim == 2 else 2)
        if xyz.shape[1] < 2 or not np.isfinite(xyz).all():
            raise ValueError(f"centroids must be finite float[{n}, >=2] metres, got shape {xyz.shape}")
        if pose is None:
            return xyz[:, :2]
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError(f"pose must be a finite 4 x 4 sensor-to-world matrix, got shape {pose.shape}")
        pts = np.zeros((n, 3))
        pts[:, :xyz.shape[1]] = xyz[:, :3]
        return (pts @ pose[:3, :3].T + pose[:3, 3])[:, :2]

    def step(self, centroids: np.ndarray, classes: np.ndarray, *, pose: np.ndarray | None = None,
             stamp: float | None = None, groups: np.ndarray | None = None) -> np.ndarray:
        """Associate one scan's objects; returns int64[D] their track ids.

        centroids: float[D, >=2] metres in the sensor frame (x, y used); classes: int[D] label ids;
        pose: float[4, 4] sensor → world, or None (sensor frame: give all scans a pose or none);
        stamp: seconds (None: the last stamp + ``period``); groups: int[D], the key that gates
        association (objects only match tracks of their group; None: the class itself).
        """
        cls = np.asarray(classes, dtype=np.int64).reshape(-1)
        grp = cls if groups is None else np.asarray(groups, dtype=np.int64).reshape(-1)
        xy = self._frame_xy(centroids, cls.shape[0], pose)
        now = (self._stamp + self.period if self._stamp is not None else 0.0) if stamp is None else float(stamp)
        dt = self.period if self._stamp is None else max(now - self._stamp, 1e-6)
        self._stamp = now
        ids = np.zeros(cls.shape[0], dtype=np.int64)
        matched_tracks: set[int] = set()
        if self.tracks and cls.size:
            pred = np.array([t.position + t.velocity * (now - t.stamp) for t in self.tracks])
            cost = np.linalg.norm(xy[:, None, :] - pred[None], axis=2)
            fresh = np.array([t.hits == 1 for t in self.tracks])
            gate = self.max_distance + np.where(fresh, self.max_speed * dt, 0.0)[None, :]
            same = grp[:, None] == np.array([t.group for t in self.tracks])[None, :]
            rows, cols = assign(np.where(same, cost, np.inf), np.where(same, gate, -1.0), solver=self.solver)
            for d, k in zip(rows.tolist(), cols.tolist()):
                self._update(self.tracks[k], xy[d], now, int(cls[d]))
                ids[d] = self.tracks[k].id
                matched_tracks.add(k)
        self._merge_fragments(ids, xy, grp)
        survivors = []
        for k, t in enumerate(self.tracks):
            if k not in matched_tracks:
                t.misses += 1
                t.age += 1
            static = t.hits > 1 and float(np.hypot(*t.velocity)) < self.static_speed
            if t.misses <= (self.max_misses_static if static else self.max_misses):
                survivors.append(t)
        self.tracks = survivors
        for d in np.flatnonzero(ids == 0).tolist():
            t = Track(id=self._new_id(), label_id=int(cls[d]), position=xy[d].copy(), velocity=np.zeros(2),
                      stamp=now, group=int(grp[d]))
            self.tracks.append(t)
            ids[d] = t.id
        return ids

    def _merge_fragments(self, ids: np.ndarray, xy: np.ndarray, grp: np.ndarray) -> None:
        """Unmatched objects (id 0) within ``merge_radius`` of a matched object of their group take
        its id (in place): a split object stays one track."""
        if self.merge_radius <= 0:
            return
        matched, free = np.flatnonzero(ids > 0), np.flatnonzero(ids == 0)
        if not matched.size or not free.size:
            return
        d = np.linalg.norm(xy[free][:, None] - xy[matched][None], axis=2)
        d[grp[free][:, None] != grp[matched][None, :]] = np.inf
        near = d.argmin(axis=1)
        ok = d[np.arange(free.size), near] <= self.merge_radius
        ids[free[ok]] = ids[matched[near[ok]]]

    def _update(self, t: Track, xy: np.ndarray, now: float, label_id: int) -> None:
        """A track matched at ``xy`` (tracking frame) at time ``now`` by an object of ``label_id``."""
        t.label_id = label_id
        measured = (xy - t.position) / max(now - t.stamp, 1e-6)
        t.velocity = measured if t.hits == 1 else (1 - self.smoothing) * t.velocity + self.smoothing * measured
        t.position, t.stamp = xy.copy(), now
        t.hits += 1
        t.age += 1
        t.misses = 0

    def track(self, track_id: int) -> Track | None:
        """The live track of ``track_id``, or None."""
        return next((t for t in self.tracks if t.id == track_id), None)

    def update(self, result, pose: np.ndarray | None = None, stamp: float | None = None):
        """Track one ``PanopticResult``; returns a copy whose instance ids (and ``labels``) are
        track ids and whose ``objects()`` carry ``track_id``, ``age`` and ``velocity`` (m/s, x y z
        in the scan's sensor axes: the object's own velocity over the ground with poses, relative
        to the sensor without). Objects are associated on the mean of their points."""
        present, cent, classes = instance_centroids(result.in_range_xyz, np.asarray(result.semantic)[result.in_range],
                                                    np.asarray(result.instance)[result.in_range])
        groups = None
        if self.gate == "group":
            table = class_groups(result.class_names)
            groups = np.array([table.get(int(c), 1000 + int(c)) for c in classes], dtype=np.int64)
        ids = self.step(cent, classes, pose=pose, stamp=stamp, groups=groups)
        lut = np.zeros(int(np.asarray(result.instance).max(initial=0)) + 1, dtype=np.int64)
        lut[present] = ids
        rot = np.eye(3) if pose is None else np.asarray(pose, dtype=np.float64)[:3, :3]
        tracks = {}
        for scan_id, tid in zip(present.tolist(), ids.tolist()):
            t = self.track(tid)
            v = rot.T @ np.array([t.velocity[0], t.velocity[1], 0.0])
            tracks[tid] = (scan_id, t.age, tuple(float(x) for x in v))
        instance = lut[result.instance]
        labels = (instance.astype(np.uint32) << np.uint32(16)) | (result.labels & np.uint32(0xFFFF))
        return dataclasses.replace(result, instance=instance, labels=labels, tracks=tracks)


class DriveTracker:
    """One ``Tracker`` per drive for ``scan-infer --track``: scans arrive in time order, each named
    by its file. A drive is a SemanticKITTI sequence (``sequences/XX/velodyne/NNNNNN.bin``, with
    ``poses.txt`` and ``calib.txt`` for the world frame and ``times.txt`` for the stamps when the
    sequence has them; frame NNNNNN is row NNNNNN) or else the folder holding the scans (sensor
    frame, ``Tracker.period`` apart). tracker_options: ``Tracker`` keyword arguments."""

    def __init__(self, **tracker_options: float) -> None:
        self.options = tracker_options
        self._drives: dict[Path, tuple[Tracker, np.ndarray | None, np.ndarray | None]] = {}

    def _drive(self, scan: Path) -> tuple[Path, tuple[Tracker, np.ndarray | None, np.ndarray | None]]:
        seq = scan.parent.parent if scan.parent.name == "velodyne" else scan.parent
        if seq not in self._drives:
            poses = times = None
            if scan.parent.name == "velodyne" and (seq / "poses.txt").is_file():
                calib = seq / "calib.txt"
                poses = read_kitti_poses(seq / "poses.txt", calib if calib.is_file() else None)
            if scan.parent.name == "velodyne" and (seq / "times.txt").is_file():
                times = read_kitti_times(seq / "times.txt")
            self._drives[seq] = (Tracker(**self.options), poses, times)
        return seq, self._drives[seq]

    def update(self, scan: str | Path, result):
        """``Tracker.update`` of the scan's drive, with its pose and stamp when the drive has them."""
        scan = Path(scan)
        seq, (tracker, poses, times) = self._drive(scan)
        pose = stamp = None
        if poses is not None or times is not None:
            stem = scan.name.split(".")[0]
            if not stem.isdigit():
                raise ValueError(f"{scan}: a scan of a sequence with poses.txt / times.txt must be named by "
                                 "its frame number (NNNNNN.bin)")
            k = int(stem)
            for name, table in (("poses.txt", poses), ("times.txt", times)):
                if table is not None and k >= len(table):
                    raise ValueError(f"{seq / name}: {len(table)} rows, but scan {scan.name} is frame {k}")
            pose = None if poses is None else poses[k]
            stamp = None if times is None else float(times[k])
        return tracker.update(result, pose=pose, stamp=stamp)
