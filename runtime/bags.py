"""Recorded drives: the ``sensor_msgs/PointCloud2`` messages of ROS 2 bags (MCAP, sqlite3, a rosbag2
folder) and ROS 1 ``.bag`` files, read with ``rosbags`` (pure Python, no ROS install; the ``ros``
extra).

``drive_info(path)`` lists a bag's topics (type, message count, the frame id of each PointCloud2
topic's first message); ``choose_topic`` picks the PointCloud2 topic to run; ``iter_frames`` yields
that topic's messages as ``Frame`` records in recording order, within a ``FrameSelection`` (bag-time
window in seconds from the bag's first message, every n-th message, at most m). A message that
cannot be decoded is that frame's ``error``; the drive goes on. A bag that cannot be opened (a
truncated file, a damaged index) raises ``BagError`` naming the file.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .pointcloud2 import from_pointcloud2_msg

__all__ = ["BAG_SUFFIXES", "POINTCLOUD2", "BagError", "TopicInfo", "DriveInfo", "FrameSelection", "Frame",
           "is_bag", "require_rosbags", "open_bag", "drive_info", "choose_topic", "format_topics",
           "iter_frames", "frame_points", "stamp_ns"]

logger = logging.getLogger(__name__)

#: File suffixes read as bags: MCAP, rosbag2 sqlite3, ROS 1.
BAG_SUFFIXES = (".mcap", ".db3", ".bag")
#: The message type read (rosbags names ROS 1 and ROS 2 types alike).
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ROS_EXTRA = "pip install 'scan-lps[ros]'"


class BagError(ValueError):
    """A bag that cannot be read, or a topic choice that does not fit it (the message names the file)."""


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: name, message type, message count, and for PointCloud2 topics the
    ``header.frame_id`` of the first message (None for other types or an empty topic)."""

    topic: str
    msgtype: str
    count: int
    frame_id: str | None = None


@dataclass(frozen=True)
class DriveInfo:
    """What a bag holds: its path, first and last message time (ns, bag time) and its topics."""

    path: Path
    start_ns: int
    end_ns: int
    topics: tuple[TopicInfo, ...]

    @property
    def pointcloud_topics(self) -> list[TopicInfo]:
        return [t for t in self.topics if t.msgtype == POINTCLOUD2]


@dataclass(frozen=True)
class FrameSelection:
    """Which messages of the topic to run.

    start_s / end_s: bag-time window, seconds from the bag's first message (None: open end);
    every: keep message 0, n, 2n, ... of the window; max_frames: stop after that many kept.
    """

    start_s: float | None = None
    end_s: float | None = None
    every: int = 1
    max_frames: int | None = None

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"every must be >= 1, got {self.every}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {self.max_frames}")
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"the end ({self.end_s} s) must come after the start ({self.start_s} s)")


@dataclass(frozen=True)
class Frame:
    """One message of the topic.

    index: its position among the topic's messages in the window (0-based, before ``every``);
    log_ns: bag time (ns); stamp_ns: ``header.stamp`` (ns); frame_id: ``header.frame_id``;
    msg: the decoded message (None when ``error``); name: what messages call the frame.
    """

    index: int
    log_ns: int
    stamp_ns: int
    frame_id: str
    msg: Any
    name: str
    error: str | None = None

    @property
    def stem(self) -> str:
        """File stem of its per-frame outputs: ``NNNNNN_<stamp ns>``."""
        return f"{self.index:06d}_{self.stamp_ns}"


def is_bag(path: Path) -> bool:
    """A file named ``.mcap``, ``.db3`` or ``.bag``, or a rosbag2 folder (it holds ``metadata.yaml``)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in BAG_SUFFIXES


def require_rosbags() -> Any:
    """The ``rosbags.highlevel`` module, or ImportError saying which extra installs it."""
    try:
        from rosbags import highlevel
    except ImportError as e:
        raise ImportError(f"reading and writing bags needs the optional package 'rosbags': {ROS_EXTRA}") from e
    return highlevel


def stamp_ns(header: Any) -> int:
    """``header.stamp`` in nanoseconds (ROS 1 and ROS 2 headers alike)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _hint(path: Path) -> str:
    if path.suffix.lower() == ".bag":
        return "if the recording was cut off, 'rosbag reindex' repairs a ROS 1 bag"
    if path.suffix.lower() == ".mcap":
        return "if the recording was cut off, 'mcap recover' (the MCAP command-line tool) rewrites what is readable"
    return "if the recording was cut off, 'ros2 bag reindex' rebuilds a rosbag2 folder's metadata"


@contextmanager
def open_bag(path: Path) -> Iterator[Any]:
    """An open ``rosbags.highlevel.AnyReader`` on ``path``; BagError naming the file when it cannot be read."""
    highlevel = require_rosbags()
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    try:
        reader = highlevel.AnyReader([path])
        reader.open()
    except (highlevel.AnyReaderError, OSError, ValueError, KeyError, IndexError) as e:
        raise BagError(f"{path}: cannot read this bag ({e or type(e).__name__}); {_hint(path)}") from None
    try:
        yield reader
    finally:
        reader.close()


def _first_frame_id(reader: Any, connections: list) -> str | None:
    for conn, _, raw in reader.messages(connections=connections):
        try:
            return str(reader.deserialize(raw, conn.msgtype).header.frame_id)
        except Exception:  # noqa: BLE001 - a bad first message only blanks the table's cell
            return None
    return None


def drive_info(path: Path) -> DriveInfo:
    """The topics of a bag (sorted by name) with counts and, for PointCloud2 topics, their frame id."""
    with open_bag(path) as reader:
        topics = []
        for name, info in sorted(reader.topics.items()):
            msgtype = info.msgtype or "?"
            frame = _first_frame_id(reader, info.connections) if msgtype == POINTCLOUD2 else None
            topics.append(TopicInfo(name, msgtype, int(info.msgcount), frame))
        empty = reader.message_count == 0
        start, end = (0, 0) if empty else (int(reader.start_time), int(reader.end_time))
    return DriveInfo(Path(path), start, end, tuple(topics))


def format_topics(info: DriveInfo) -> str:
    """The table ``scan-infer --info BAG`` prints: one row per topic, then the bag's time span."""
    rows = [("topic", "type", "messages", "frame id")]
    rows += [(t.topic, t.msgtype, f"{t.count:,}", t.frame_id or "-") for t in info.topics]
    widths = [max(len(r[k]) for r in rows) for k in range(4)]
    lines = ["  ".join(c.rjust(w) if k == 2 else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))).rstrip()
             for r in rows]
    span = (info.end_ns - info.start_ns) / 1e9
    n = len(info.topics)
    lines.append(f"{info.path}: {n} topic{'' if n == 1 else 's'}, {len(info.pointcloud_topics)} PointCloud2; "
                 f"bag time {info.start_ns / 1e9:.3f} .. {info.end_ns / 1e9:.3f} s ({span:.1f} s)")
    return "\n".join(lines)


def choose_topic(info: DriveInfo, topic: str | None) -> TopicInfo:
    """The PointCloud2 topic to run: ``topic``, or the only one the bag has; BagError with the table otherwise."""
    clouds = info.pointcloud_topics
    if topic is not None:
        named = next((t for t in info.topics if t.topic == topic), None)
        if named is None:
            raise BagError(f"{info.path}: no topic {topic!r}; the bag has:\n{format_topics(info)}")
        if named.msgtype != POINTCLOUD2:
            raise BagError(f"{info.path}: topic {topic!r} holds {named.msgtype}, not {POINTCLOUD2}")
        return named
    if len(clouds) == 1:
        return clouds[0]
    if not clouds:
        raise BagError(f"{info.path}: no {POINTCLOUD2} topic in this bag; it has:\n{format_topics(info)}")
    raise BagError(f"{info.path}: {len(clouds)} {POINTCLOUD2} topics; choose one with --topic:\n"
                   f"{format_topics(info)}")


def _window(reader: Any, selection: FrameSelection) -> tuple[int | None, int | None]:
    """(start, stop) in bag-time ns for rosbags' ``messages``."""
    if reader.message_count == 0:
        return None, None
    t0 = int(reader.start_time)
    start = None if selection.start_s is None else t0 + int(round(selection.start_s * 1e9))
    stop = None if selection.end_s is None else t0 + int(round(selection.end_s * 1e9))
    return start, stop


def _decode(reader: Any, conn: Any, raw: bytes, index: int, log_ns: int, label: str) -> Frame:
    name = f"{label}#{index}"
    try:
        msg = reader.deserialize(raw, conn.msgtype)
        stamp, frame_id = stamp_ns(msg.header), str(msg.header.frame_id)
    except Exception as e:  # noqa: BLE001 - any decoding failure is this frame's error, the drive goes on
        return Frame(index, log_ns, log_ns, "", None, name, error=f"{name}: cannot decode the message ({e})")
    return Frame(index, log_ns, stamp, frame_id, msg, f"{name} (stamp {stamp / 1e9:.6f})")


def iter_frames(path: Path, topic: str, selection: FrameSelection = FrameSelection()) -> Iterator[Frame]:
    """The messages of ``topic`` in bag-time order, within ``selection``, as ``Frame`` records.

    A message that fails to decode comes as a Frame with ``error`` set. A bag whose data breaks off
    part way raises BagError naming the file and how many messages were read.
    """
    path = Path(path)
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise BagError(f"{path}: no topic {topic!r}")
        start, stop = _window(reader, selection)
        kept, index = 0, -1
        messages = reader.messages(connections=conns, start=start, stop=stop)
        while selection.max_frames is None or kept < selection.max_frames:
            try:
                item = next(messages, None)
            except Exception as e:  # noqa: BLE001 - rosbags raises many kinds on damaged data
                raise BagError(f"{path}: the bag's data breaks off after {index + 1} messages of {topic} "
                               f"({e or type(e).__name__}); {_hint(path)}") from None
            if item is None:
                return
            conn, log_ns, raw = item
            index += 1
            if index % selection.every:
                continue
            kept += 1
            yield _decode(reader, conn, raw, index, int(log_ns), f"{path}:{topic}")


def frame_points(frame: Frame, *, allow_no_intensity: bool = False) -> np.ndarray:
    """float32[height * width, 4] of a frame's PointCloud2 (``from_pointcloud2_msg``); ValueError
    naming the frame when its layout is wrong (no x field, a short buffer, ...)."""
    if frame.msg is None:
        raise ValueError(frame.error or f"{frame.name}: no message")
    return from_pointcloud2_msg(frame.msg, allow_no_intensity=allow_no_intensity, source=frame.name)
