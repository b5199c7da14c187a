"""Labelled drives out: a ROS 2 bag (one MCAP file, or a rosbag2 folder with MCAP or sqlite3 storage)
holding, for every segmented input message, a ``sensor_msgs/PointCloud2`` on ``<topic>/panoptic``
and a ``visualization_msgs/MarkerArray`` on ``<topic>/objects``, the message types that Foxglove and
RViz 2 display. Written with ``rosbags`` (the ``ros`` extra).

``<topic>/panoptic`` keeps the input's header (stamp, frame_id), height and width (an organised
cloud stays organised, so point i is point i of the input) and carries, per point:

========== ========= ====== ==============================================================
field      datatype  offset meaning
========== ========= ====== ==============================================================
x, y, z    FLOAT32   0-8    metres, as read
intensity  FLOAT32   12     as the message stored it (before any ``intensity_scale``)
label      UINT16    16     label id (raw SemanticKITTI id; nuScenes models: challenge id), 0 outside the range
instance   UINT32    20     instance id, 0 for stuff
confidence FLOAT32   24     softmax probability of the point's class
========== ========= ====== ==============================================================

``point_step`` 28 (two bytes of padding after ``label`` keep every field aligned), little-endian.

``<topic>/objects`` holds a DELETEALL marker (so a viewer drops the previous frame's boxes), then per
object a CUBE (namespace ``boxes``: the oriented box, centre and yaw about z, class colour at 50 %
opacity) and a TEXT_VIEW_FACING marker (namespace ``labels``: ``"car 3"``, half a metre above the
box), both with the object's id. The bag is built in a hidden temporary folder beside the target and
renamed into place when complete; an interrupted run leaves no partial bag.
"""

from __future__ import annotations

import math
import os
import secrets
import shutil
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .bags import Frame, require_rosbags
from .io import TEMP_SUFFIX, atomic_write
from .objects import SceneObject

__all__ = ["PANOPTIC_DTYPE", "PANOPTIC_FIELDS", "panoptic_cloud", "panoptic_msg", "object_markers",
           "BagWriter", "LabelledBagWriter", "remove_stale_bag_temps"]

#: One point of ``<topic>/panoptic`` (little-endian, 28 bytes).
PANOPTIC_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "label", "instance", "confidence"],
                           "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<u4", "<f4"],
                           "offsets": [0, 4, 8, 12, 16, 20, 24], "itemsize": 28})
#: (name, offset, PointField datatype) of ``PANOPTIC_DTYPE``: FLOAT32 7, UINT16 4, UINT32 6.
PANOPTIC_FIELDS: tuple[tuple[str, int, int], ...] = (
    ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("label", 16, 4), ("instance", 20, 6),
    ("confidence", 24, 7))
_TYPES = ("sensor_msgs/msg/PointCloud2", "visualization_msgs/msg/MarkerArray")
_CUBE, _TEXT, _DELETEALL = 1, 9, 3
_STORAGES = ("mcap", "sqlite3")


def panoptic_cloud(points: np.ndarray, result: Any) -> np.ndarray:
    """Structured ``PANOPTIC_DTYPE`` [N]: points float32[N, 4] as read, result its ``PanopticResult``."""
    n = points.shape[0]
    cloud = np.zeros(n, PANOPTIC_DTYPE)
    for k, name in enumerate(("x", "y", "z", "intensity")):
        cloud[name] = points[:, k]
    cloud["label"] = result.semantic
    cloud["instance"] = result.instance
    cloud["confidence"] = result.confidence
    return cloud


_SHORT_NAMES = ("builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration", "std_msgs/msg/Header",
                "std_msgs/msg/ColorRGBA", "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/PointField",
                "sensor_msgs/msg/CompressedImage", "geometry_msgs/msg/Point", "geometry_msgs/msg/Pose",
                "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/Vector3", "visualization_msgs/msg/Marker",
                "visualization_msgs/msg/MarkerArray", "visualization_msgs/msg/MeshFile")


def _types(store: Any) -> dict[str, Any]:
    """Short name (``PointCloud2``, ``Time``, ...) → message class of ``store``, for the types used here."""
    return {k.rsplit("/", 1)[1]: store.types[k] for k in _SHORT_NAMES if k in store.types}


def _header(t: dict[str, Any], stamp: int, frame_id: str, seq: int = 0) -> Any:
    """A ``std_msgs/Header`` (stamp in ns) of the store behind ``t`` (ROS 1 headers carry ``seq``)."""
    extra = {"seq": seq} if "seq" in t["Header"].__dataclass_fields__ else {}
    return t["Header"](**extra, stamp=t["Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000),
                       frame_id=frame_id)


def panoptic_msg(store: Any, frame: Frame, points: np.ndarray, result: Any) -> Any:
    """The ``sensor_msgs/msg/PointCloud2`` of a segmented frame (rosbags class of ``store``), with
    the input message's header, height and width."""
    t = _types(store)
    src = frame.msg
    height, width = int(src.height), int(src.width)
    if height * width != points.shape[0]:
        height, width = 1, points.shape[0]
    cloud = panoptic_cloud(points, result)
    fields = [t["PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in PANOPTIC_FIELDS]
    return t["PointCloud2"](header=_header(t, frame.stamp_ns, frame.frame_id), height=height, width=width,
                            fields=fields, is_bigendian=False, point_step=PANOPTIC_DTYPE.itemsize,
                            row_step=PANOPTIC_DTYPE.itemsize * width,
                            data=cloud.view(np.uint8).reshape(-1), is_dense=bool(src.is_dense))


def _marker(t: dict[str, Any], header: Any, ns: str, ident: int, kind: int, action: int = 0, *,
            position=(0.0, 0.0, 0.0), yaw: float = 0.0, scale=(1.0, 1.0, 1.0), rgba=(1.0, 1.0, 1.0, 1.0),
            text: str = "") -> Any:
    pose = t["Pose"](position=t["Point"](x=float(position[0]), y=float(position[1]), z=float(position[2])),
                     orientation=t["Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
    return t["Marker"](
        header=header, ns=ns, id=int(ident), type=kind, action=action, pose=pose,
        scale=t["Vector3"](x=float(scale[0]), y=float(scale[1]), z=float(scale[2])),
        color=t["ColorRGBA"](r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3])),
        lifetime=t["Duration"](sec=0, nanosec=0), frame_locked=False, points=[], colors=[], texture_resource="",
        texture=t["CompressedImage"](header=t["Header"](stamp=t["Time"](sec=0, nanosec=0), frame_id=""),
                                     format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text=text, mesh_resource="",
        mesh_file=t["MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False)


def _class_rgb(label_id: int, dataset: str) -> tuple[float, float, float]:
    from .viz.palette import KITTI_RGB_LUT, NUSCENES_RGB_LUT

    lut = KITTI_RGB_LUT if dataset == "semantickitti" else NUSCENES_RGB_LUT
    r, g, b = lut[label_id] if 0 <= label_id < len(lut) else (255, 255, 255)
    return r / 255.0, g / 255.0, b / 255.0


def object_markers(store: Any, frame: Frame, objects: Sequence[SceneObject], dataset: str = "semantickitti") -> Any:
    """The ``visualization_msgs/msg/MarkerArray`` of a frame's objects: DELETEALL, then a box and a
    text marker per object (ids = object ids)."""
    t = _types(store)
    header = _header(t, frame.stamp_ns, frame.frame_id)
    markers = [_marker(t, header, "", 0, _CUBE, _DELETEALL)]
    for o in objects:
        rgb = _class_rgb(o.label_id, dataset)
        # A box of zero size (one point, or collinear points) is drawn 5 cm thick so that it shows.
        size = (max(o.length, 0.05), max(o.width, 0.05), max(o.height, 0.05))
        markers.append(_marker(t, header, "boxes", o.id, _CUBE, position=o.center, yaw=o.yaw, scale=size,
                               rgba=(*rgb, 0.5)))
        markers.append(_marker(t, header, "labels", o.id, _TEXT, position=(o.center[0], o.center[1], o.z_max + 0.5),
                               scale=(0.0, 0.0, 0.8), rgba=(*rgb, 1.0), text=f"{o.class_name} {o.id}"))
    return t["MarkerArray"](markers=markers)


def _temp_name(target: Path) -> Path:
    return target.parent / f".{target.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}"


def remove_stale_bag_temps(target: Path) -> list[Path]:
    """Remove the temporary folders an interrupted ``LabelledBagWriter`` of ``target`` left beside it."""
    target = Path(target)
    removed = []
    if not target.parent.is_dir():
        return removed
    for entry in target.parent.iterdir():
        name = entry.name
        if (entry.is_dir() and name.startswith(f".{target.name}.") and name.endswith(TEMP_SUFFIX)
                and len(name) == len(target.name) + 10 + len(TEMP_SUFFIX)):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


def _fsync_tree(folder: Path) -> None:
    for p in folder.rglob("*"):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())


class BagWriter:
    """Context manager writing messages to a new bag at ``target``, atomically.

    By the target's name: ``*.mcap`` one MCAP file, ``*.db3`` one rosbag2 sqlite3 file, ``*.bag`` a
    ROS 1 bag; anything else a rosbag2 folder with ``storage`` "mcap" or "sqlite3" (it must not
    exist yet, or be empty). ``types`` maps short type names (``PointCloud2``, ``Header``, ...) to
    the message classes of the bag's type store (ROS 2 Humble, or ROS 1 Noetic for ``.bag``). The
    bag is built in a hidden ``.NAME.XXXXXXXX.tmp`` folder beside the target and moved into place
    when the block ends without an exception; otherwise nothing is left.
    """

    def __init__(self, target: Path, *, storage: str = "mcap") -> None:
        if storage not in _STORAGES:
            raise ValueError(f"storage must be one of {_STORAGES}, got {storage!r}")
        self.target = Path(target)
        suffix = self.target.suffix.lower()
        self.kind = {".mcap": "mcap", ".db3": "db3", ".bag": "ros1"}.get(suffix, "folder")
        self.storage = {"mcap": "mcap", "db3": "sqlite3"}.get(self.kind, storage)
        self._tmp: Path | None = None
        self._writer: Any = None

    def check_target(self) -> None:
        """OSError when ``target`` cannot be written (a folder, or a folder bag that exists and is not empty)."""
        if self.kind != "folder":
            if self.target.is_dir():
                raise IsADirectoryError(f"{self.target}: is a directory, cannot write a bag file there")
        elif self.target.exists() and (not self.target.is_dir() or any(self.target.iterdir())):
            raise FileExistsError(f"{self.target}: exists; a rosbag2 folder is written new (remove it first)")

    @property
    def _inner(self) -> Path:
        """The writer's own path inside the temporary folder (named as the target, as ros2 bag names it)."""
        assert self._tmp is not None
        return self._tmp / (self.target.name if self.kind in ("folder", "ros1") else self.target.stem)

    def __enter__(self) -> "BagWriter":
        require_rosbags()
        from rosbags.typesys import Stores, get_typestore

        self.check_target()
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = _temp_name(self.target)
        self._tmp.mkdir()
        try:
            if self.kind == "ros1":
                from rosbags.rosbag1 import Writer as Writer1

                self.store = get_typestore(Stores.ROS1_NOETIC)
                if "tf2_msgs/msg/TFMessage" not in self.store.types:  # Noetic's store lacks tf2_msgs
                    from rosbags.typesys import get_types_from_msg

                    self.store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                           "tf2_msgs/msg/TFMessage"))
                self._writer = Writer1(self._inner)
            else:
                from rosbags.rosbag2 import StoragePlugin, Writer

                self.store = get_typestore(Stores.ROS2_HUMBLE)
                plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
                self._writer = Writer(self._inner, version=9, storage_plugin=plugin)
            self._writer.open()
        except BaseException:
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise
        self.types = _types(self.store)
        return self

    def add_connection(self, topic: str, msgtype: str) -> Any:
        """A connection for ``topic`` of ``msgtype`` (e.g. ``sensor_msgs/msg/PointCloud2``)."""
        return self._writer.add_connection(topic, msgtype, typestore=self.store)

    def write(self, connection: Any, log_ns: int, msg: Any) -> None:
        """Serialise ``msg`` (a class of ``types``) for the bag and add it at bag time ``log_ns``."""
        serialize = self.store.serialize_ros1 if self.kind == "ros1" else self.store.serialize_cdr
        self._writer.write(connection, int(log_ns), serialize(msg, connection.msgtype))

    def header(self, stamp: int, frame_id: str, seq: int = 0) -> Any:
        """A ``std_msgs/Header`` of this bag's type store (ROS 1 headers carry ``seq``)."""
        return _header(self.types, stamp, frame_id, seq)

    def __exit__(self, exc_type, exc, tb) -> bool:
        assert self._tmp is not None
        try:
            if exc_type is None:
                self._writer.close()
                self._finish()
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)
        return False

    def _finish(self) -> None:
        inner = self._inner
        if self.kind == "ros1":
            atomic_write(self.target, lambda tmp: os.replace(inner, tmp))
        elif self.kind != "folder":
            atomic_write(self.target, lambda tmp: os.replace(inner / f"{inner.name}.{self.kind}", tmp))
        else:
            _fsync_tree(inner)
            if self.target.is_dir():
                self.target.rmdir()  # empty (checked on entry)
            os.rename(inner, self.target)


class LabelledBagWriter(BagWriter):
    """A ``BagWriter`` of a labelled drive: ``<topic>/panoptic`` and ``<topic>/objects`` for each frame.

    target: ``*.mcap`` one MCAP file, anything else a rosbag2 folder (``storage`` "mcap" or
    "sqlite3"). topic: the input topic. dataset: class palette of the markers ("semantickitti" or
    "nuscenes").
    """

    def __init__(self, target: Path, topic: str, *, storage: str = "mcap", dataset: str = "semantickitti") -> None:
        super().__init__(target, storage=storage)
        if self.kind in ("db3", "ros1"):
            raise ValueError(f"{target}: a labelled drive is written as NAME.mcap or a rosbag2 folder")
        self.topic = topic.rstrip("/")
        self.dataset = dataset
        self.count = 0

    def __enter__(self) -> "LabelledBagWriter":
        super().__enter__()
        self._clouds = self.add_connection(f"{self.topic}/panoptic", _TYPES[0])
        self._markers = self.add_connection(f"{self.topic}/objects", _TYPES[1])
        return self

    def write_frame(self, frame: Frame, points: np.ndarray, result: Any) -> None:
        """Add one segmented frame (points float32[N, 4] as read, result its ``PanopticResult``) at
        the input message's bag time."""
        self.write(self._clouds, frame.log_ns, panoptic_msg(self.store, frame, points, result))
        self.write(self._markers, frame.log_ns, object_markers(self.store, frame, result.objects(), self.dataset))
        self.count += 1
