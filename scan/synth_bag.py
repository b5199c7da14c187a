"""Synthetic drives as bags: scans written as ``sensor_msgs/PointCloud2`` messages in the byte layout
of a common LiDAR driver, one message per scan at a fixed rate (``scan-synth --bag``).

Layouts (little-endian, unorganised: height 1):

* ``velodyne`` (velodyne_pointcloud PointXYZIRT): x y z intensity float32, ring uint16, time float32;
  22 bytes. Intensity 0..255 as float32.
* ``ouster`` (ouster_ros): x y z float32, intensity float32 at 16, t uint32, reflectivity uint16,
  ring uint16, ambient uint16, range uint32 (mm); 48 bytes. Intensity 0..255 as float32 (a real
  Ouster gives photon counts instead).
* ``autoware`` (Autoware's PointXYZIRCAEDT): x y z float32, intensity uint8, return_type uint8,
  channel uint16, azimuth, elevation, distance float32, time_stamp uint32 (ns); 32 bytes.

The synthetic reflectance in [0, 1] is stored as reflectance x 255 (rounded for the uint8 field),
as these drivers report it, so a SemanticKITTI model reads it back with ``--intensity-scale 1/255``.
Ring numbers come from each point's elevation (the nearest of the HDL-64E's beams), per-point time
from its azimuth within the sweep. The bag time of message i is ``start_ns + i / rate``; its header
stamp is 25 ms earlier (the sensor's stamp precedes the recording, as on a vehicle).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np

from scan.runtime.bag_tf import TFMESSAGE, matrix_quaternion
from scan.runtime.bag_writer import BagWriter
from scan.runtime.io import read_bin

__all__ = ["DriverLayout", "DRIVERS", "START_NS", "STAMP_LAG_NS", "driver_cloud", "write_drive", "sequence_scans",
           "sequence_poses"]

F32, U8, U16, U32 = 7, 2, 4, 6
#: Bag time of the first message (ns): 2023-11-14 22:13:20 UTC, fixed so that bags are reproducible.
START_NS = 1_700_000_000_000_000_000
#: Header stamp = bag time - this (ns).
STAMP_LAG_NS = 25_000_000


@dataclass(frozen=True)
class DriverLayout:
    """A driver's point layout: fields (name, offset, PointField datatype) and point_step (bytes)."""

    name: str
    fields: tuple[tuple[str, int, int], ...]
    point_step: int

    @property
    def dtype(self) -> np.dtype:
        codes = {F32: "<f4", U8: "u1", U16: "<u2", U32: "<u4"}
        return np.dtype({"names": [f[0] for f in self.fields], "formats": [codes[f[2]] for f in self.fields],
                         "offsets": [f[1] for f in self.fields], "itemsize": self.point_step})


DRIVERS: dict[str, DriverLayout] = {
    "velodyne": DriverLayout("velodyne", (("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32),
                                          ("ring", 16, U16), ("time", 18, F32)), 22),
    "ouster": DriverLayout("ouster", (("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32),
                                      ("t", 20, U32), ("reflectivity", 24, U16), ("ring", 26, U16),
                                      ("ambient", 28, U16), ("range", 32, U32)), 48),
    "autoware": DriverLayout("autoware", (("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, U8),
                                          ("return_type", 13, U8), ("channel", 14, U16), ("azimuth", 16, F32),
                                          ("elevation", 20, F32), ("distance", 24, F32), ("time_stamp", 28, U32)), 32),
}


def _rings(xyz: np.ndarray) -> np.ndarray:
    """uint16[N]: the HDL-64E beam nearest each point's elevation, 0 = the top beam."""
    from scan.synth import HDL64_ELEVATIONS_DEG

    beams = np.sort(np.asarray(HDL64_ELEVATIONS_DEG, np.float64))[::-1]  # top first
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    asc = beams[::-1]
    i = np.clip(np.searchsorted(asc, elev), 1, len(asc) - 1)
    nearest = np.where(np.abs(asc[i] - elev) < np.abs(asc[i - 1] - elev), i, i - 1)
    return (len(asc) - 1 - nearest).astype(np.uint16)


def driver_cloud(points: np.ndarray, driver: str, period_s: float = 0.1) -> np.ndarray:
    """A structured array [N] of ``DRIVERS[driver]`` holding points float32[N, 4] (x, y, z metres,
    reflectance in [0, 1]): intensity x 255, ring, time within the sweep (``period_s``)."""
    layout = DRIVERS[driver]
    xyz = points[:, :3].astype(np.float64)
    cloud = np.zeros(points.shape[0], layout.dtype)
    for k, a in enumerate("xyz"):
        cloud[a] = points[:, k]
    inten = points[:, 3] * np.float32(255)
    dist = np.linalg.norm(xyz, axis=1)
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    t = (np.pi - azimuth) / (2 * np.pi) * period_s  # the sweep starts behind the sensor
    ring = _rings(xyz)
    if driver == "velodyne":
        cloud["intensity"], cloud["ring"], cloud["time"] = inten, ring, t
    elif driver == "ouster":
        cloud["intensity"], cloud["ring"] = inten, ring
        cloud["t"] = np.round(t * 1e9).astype(np.uint32)
        cloud["reflectivity"] = np.round(inten).astype(np.uint16)
        cloud["range"] = np.round(dist * 1e3).astype(np.uint32)
    else:
        cloud["intensity"] = np.clip(np.round(inten), 0, 255).astype(np.uint8)
        cloud["return_type"], cloud["channel"] = 1, ring
        cloud["azimuth"], cloud["distance"] = azimuth, dist
        cloud["elevation"] = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
        cloud["time_stamp"] = np.round(t * 1e9).astype(np.uint32)
    return cloud


def _message(bag: BagWriter, cloud: np.ndarray, layout: DriverLayout, stamp: int, frame_id: str, seq: int):
    t = bag.types
    fields = [t["PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in layout.fields]
    return t["PointCloud2"](header=bag.header(stamp, frame_id, seq), height=1, width=cloud.shape[0], fields=fields,
                            is_bigendian=False, point_step=layout.point_step,
                            row_step=layout.point_step * cloud.shape[0], data=cloud.view(np.uint8).reshape(-1),
                            is_dense=True)


def _tf_message(bag: BagWriter, pose: np.ndarray, stamp: int, parent: str, child: str):
    """A ``tf2_msgs/TFMessage`` holding one transform child → parent (float[4, 4] ``pose``)."""
    t = bag.store.types
    x, y, z, w = matrix_quaternion(pose[:3, :3])
    tr = t["geometry_msgs/msg/Transform"](
        translation=t["geometry_msgs/msg/Vector3"](x=float(pose[0, 3]), y=float(pose[1, 3]), z=float(pose[2, 3])),
        rotation=t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    stamped = t["geometry_msgs/msg/TransformStamped"](header=bag.header(stamp, parent), child_frame_id=child,
                                                      transform=tr)
    return t[TFMESSAGE](transforms=[stamped])


def write_drive(target: Path, scans: Iterable[np.ndarray], *, driver: str = "velodyne", topic: str = "/points",
                frame_id: str = "lidar", rate_hz: float = 10.0, storage: str = "sqlite3",
                start_ns: int = START_NS, poses: Sequence[np.ndarray] | None = None,
                world_frame: str = "odom") -> int:
    """Write ``scans`` (float32[N, 4] each) as a drive at ``target`` (``.mcap``, ``.db3``, ROS 1
    ``.bag``, or a rosbag2 folder of ``storage``), one PointCloud2 per scan; returns the count.
    poses: float[4, 4] sensor → world of each scan, written on ``/tf`` (``frame_id`` in
    ``world_frame``, at the cloud's stamp and bag time) as a vehicle's odometry is."""
    if driver not in DRIVERS:
        raise ValueError(f"unknown driver layout {driver!r}; known: {', '.join(DRIVERS)}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    layout, period = DRIVERS[driver], 1.0 / rate_hz
    n = 0
    with BagWriter(Path(target), storage=storage) as bag:
        conn = bag.add_connection(topic, "sensor_msgs/msg/PointCloud2")
        tf_conn = None if poses is None else bag.add_connection("/tf", TFMESSAGE)
        for i, points in enumerate(scans):
            log_ns = start_ns + int(round(i * period * 1e9))
            if tf_conn is not None:
                if i >= len(poses):
                    raise ValueError(f"{len(poses)} poses for more scans than that")
                bag.write(tf_conn, log_ns, _tf_message(bag, np.asarray(poses[i], np.float64), log_ns - STAMP_LAG_NS,
                                                       world_frame, frame_id))
            cloud = driver_cloud(np.asarray(points, np.float32), driver, period)
            bag.write(conn, log_ns, _message(bag, cloud, layout, log_ns - STAMP_LAG_NS, frame_id, i))
            n += 1
    return n


def sequence_scans(folder: Path) -> Iterator[np.ndarray]:
    """The scans of a synthetic (or SemanticKITTI) sequence, in name order: ``folder/velodyne/*.bin``,
    or ``folder/*.bin``; ValueError naming the folder when it holds none."""
    folder = Path(folder)
    scan_dir = folder / "velodyne" if (folder / "velodyne").is_dir() else folder
    files = sorted(scan_dir.glob("*.bin"))
    if not files:
        raise ValueError(f"{folder}: no .bin scans (looked in {scan_dir})")
    return (read_bin(f) for f in files)


def sequence_poses(folder: Path) -> np.ndarray | None:
    """float64[F, 4, 4] sensor poses of a SemanticKITTI sequence folder (``poses.txt``, through
    ``calib.txt``'s ``Tr`` when it has one), or None when it has no ``poses.txt``."""
    from scan.runtime.tracking import read_kitti_poses

    folder = Path(folder)
    if not (folder / "poses.txt").is_file():
        return None
    calib = folder / "calib.txt"
    return read_kitti_poses(folder / "poses.txt", calib if calib.is_file() else None)
