"""The sensor's pose from a bag's transforms (``tf2_msgs/TFMessage`` on ``/tf`` and ``/tf_static``), so
that ``scan-infer BAG --track`` tracks in the world frame when the recording holds the vehicle's
odometry.

``TransformTree.from_bag(path)`` reads every TFMessage of the bag (any topic of that type) into one
edge per child frame: its parent and the child → parent transforms over time. ``pose(frame_id,
stamp_ns)`` composes the chain from ``frame_id`` up to the tree's root (the frame without a
parent, e.g. ``odom`` or ``map``), each edge at its transform nearest in time to the stamp, linearly
interpolated in translation between the two around it (rotation: the nearer one; at 10 Hz odometry
the rotation between two transforms is a degree or two). A frame no transform names has no pose
(None), and the tracker then works in the sensor frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["TFMESSAGE", "TransformTree", "quaternion_matrix", "matrix_quaternion"]

TFMESSAGE = "tf2_msgs/msg/TFMessage"


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """float64[3, 3] rotation of a quaternion (normalised first); ValueError for a zero quaternion."""
    q = np.array([x, y, z, w], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"not a rotation quaternion: {q.tolist()}")
    x, y, z, w = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a float[3, 3] rotation, w >= 0 (Shepperd's method, stable for every angle)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    cand = [tr, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(cand))
    if k == 0:
        s = 2 * np.sqrt(1 + tr)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif k == 1:
        s = 2 * np.sqrt(1 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 2:
        s = 2 * np.sqrt(1 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2 * np.sqrt(1 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    q = np.array(q) * (1 if q[3] >= 0 else -1)
    return tuple(float(v) for v in q)  # type: ignore[return-value]


@dataclass(frozen=True)
class _Edge:
    """child → parent transforms: stamps int64[T] ns, increasing; matrices float64[T, 4, 4]."""

    parent: str
    stamps: np.ndarray
    matrices: np.ndarray

    def at(self, stamp_ns: int) -> np.ndarray:
        """The transform at ``stamp_ns``: translation interpolated between the two around it
        (clamped to the first / last), rotation of the nearer one."""
        i = int(np.searchsorted(self.stamps, stamp_ns))
        if i == 0 or i == self.stamps.size:
            return self.matrices[min(i, self.stamps.size - 1)]
        t0, t1 = self.stamps[i - 1], self.stamps[i]
        a = float(stamp_ns - t0) / float(t1 - t0)
        out = self.matrices[i if a >= 0.5 else i - 1].copy()
        out[:3, 3] = (1 - a) * self.matrices[i - 1][:3, 3] + a * self.matrices[i][:3, 3]
        return out


class TransformTree:
    """The transforms of a bag, child frame → ``_Edge`` (see the module docstring)."""

    def __init__(self, transforms: list[tuple[str, str, int, np.ndarray]]) -> None:
        """transforms: (parent, child, stamp ns, float[4, 4] child → parent) in any order. A child
        with two parents over the recording keeps the first one read (tf's own rule: one parent)."""
        by_child: dict[str, tuple[str, list[tuple[int, np.ndarray]]]] = {}
        for parent, child, stamp, m in transforms:
            entry = by_child.setdefault(child, (parent, []))
            if entry[0] == parent:
                entry[1].append((int(stamp), np.asarray(m, dtype=np.float64)))
        self.edges: dict[str, _Edge] = {}
        for child, (parent, items) in by_child.items():
            items.sort(key=lambda it: it[0])
            self.edges[child] = _Edge(parent, np.array([s for s, _ in items], dtype=np.int64),
                                      np.stack([m for _, m in items]))

    @classmethod
    def from_bag(cls, path: Path) -> "TransformTree":
        """Every ``tf2_msgs/TFMessage`` of the bag at ``path`` (``bags.open_bag``'s errors)."""
        from .bags import open_bag, stamp_ns

        found: list[tuple[str, str, int, np.ndarray]] = []
        with open_bag(Path(path)) as reader:
            conns = [c for c in reader.connections if c.msgtype == TFMESSAGE]
            for conn, _, raw in reader.messages(connections=conns) if conns else ():
                for tf in reader.deserialize(raw, conn.msgtype).transforms:
                    t, q = tf.transform.translation, tf.transform.rotation
                    m = np.eye(4)
                    m[:3, :3] = quaternion_matrix(q.x, q.y, q.z, q.w)
                    m[:3, 3] = (t.x, t.y, t.z)
                    found.append((str(tf.header.frame_id).lstrip("/"), str(tf.child_frame_id).lstrip("/"),
                                  stamp_ns(tf.header), m))
        return cls(found)

    def root(self, frame_id: str) -> str | None:
        """The frame at the top of ``frame_id``'s chain, or None when no transform names it as a child."""
        frame, seen = frame_id.lstrip("/"), set()
        if frame not in self.edges:
            return None
        while frame in self.edges and frame not in seen:
            seen.add(frame)
            frame = self.edges[frame].parent
        return frame

    def pose(self, frame_id: str, stamp_ns: int) -> np.ndarray | None:
        """float64[4, 4] ``frame_id`` → root at ``stamp_ns``, or None (see the module docstring);
        ValueError when the chain loops."""
        frame = frame_id.lstrip("/")
        if frame not in self.edges:
            return None
        out, seen = np.eye(4), set()
        while frame in self.edges:
            if frame in seen:
                raise ValueError(f"the transforms loop: {frame!r} is its own ancestor")
            seen.add(frame)
            edge = self.edges[frame]
            out = edge.at(stamp_ns) @ out
            frame = edge.parent
        return out
