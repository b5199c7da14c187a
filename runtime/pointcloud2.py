"""Point clouds as vehicle stacks hold them, turned into the runtime's float32[N, 4] (numpy only, no ROS).

Two entry points:

* ``from_structured(array)``: a numpy structured array (fields by name, any layout, any shape,
  e.g. an organised H x W cloud) → float32[N, 4] (x, y, z, intensity), N = array.size, in
  row-major order.
* ``from_pointcloud2(data, fields, point_step=..., ...)`` or ``from_pointcloud2_msg(msg)``: the bytes
  of a ``sensor_msgs/PointCloud2`` message with its field table (name, offset, datatype, count),
  ``point_step``, ``row_step``, ``height`` x ``width`` and ``is_bigendian``. ``msg`` is anything with
  those attributes (a ROS 1/2 message, a rosbags message, a ``SimpleNamespace``).

Organised clouds keep every point, also the NaN ones of directions with no return, so row i of the
result is point i of the message and labels line up with it; the ``Predictor`` gives NaN points and
points at exactly (0, 0, 0) (how several drivers mark a missing return) label 0 without feeding them
to the model. Intensity comes as the driver stores it (Ouster: float32 photon counts in the
thousands; Autoware: uint8 0..255; Velodyne: 0..255 as float32); the ``Predictor`` checks it
against the model's declared range and says how to rescale it.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

__all__ = ["PointField", "POINTFIELD_DTYPES", "INTENSITY_NAMES", "from_structured", "from_pointcloud2",
           "from_pointcloud2_msg", "pointcloud2_dtype"]

#: ``sensor_msgs/PointField`` datatype codes → numpy type (native byte order added later).
POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
#: Field names taken as the intensity, in order of preference (compared case-insensitively).
INTENSITY_NAMES: tuple[str, ...] = ("intensity", "i", "reflectance", "remission", "scalar_intensity")


class PointField:
    """One entry of a PointCloud2 field table (same attributes as ``sensor_msgs/PointField``)."""

    __slots__ = ("name", "offset", "datatype", "count")

    def __init__(self, name: str, offset: int, datatype: int, count: int = 1) -> None:
        self.name, self.offset, self.datatype, self.count = name, int(offset), int(datatype), int(count)

    def __repr__(self) -> str:
        return f"PointField({self.name!r}, offset={self.offset}, datatype={self.datatype}, count={self.count})"


def _field_index(names: Iterable[str]) -> dict[str, str]:
    """Lower-cased name → actual name (the first one wins)."""
    out: dict[str, str] = {}
    for n in names:
        out.setdefault(n.lower(), n)
    return out


def _intensity_name(index: dict[str, str], wanted: str | None) -> str | None:
    if wanted is not None:
        return index.get(wanted.lower())
    return next((index[n] for n in INTENSITY_NAMES if n in index), None)


def from_structured(array: np.ndarray, *, intensity_field: str | None = None, allow_no_intensity: bool = False,
                    source: str = "array") -> np.ndarray:
    """float32[N, 4] (x, y, z, intensity) from a structured array with fields ``x``, ``y``, ``z``.

    array: any shape (flattened in row-major order), any byte order and field offsets.
    intensity_field: the field to use (default: the first of ``INTENSITY_NAMES`` present).
    allow_no_intensity: without an intensity field, give 0 instead of raising (for
    ``intensity="none"`` runs). Raises ValueError naming ``source`` and the fields it has.
    """
    arr = np.asarray(array)
    names = arr.dtype.names
    if names is None:
        raise ValueError(f"{source}: not a structured array (dtype {arr.dtype}); expected fields x, y, z, intensity")
    index = _field_index(names)
    missing = [a for a in "xyz" if a not in index]
    if missing:
        raise ValueError(f"{source}: no field {missing} (fields: {list(names)})")
    inten = _intensity_name(index, intensity_field)
    if inten is None and not allow_no_intensity:
        what = (f"no field {intensity_field!r}" if intensity_field
                else f"no intensity field (looked for {list(INTENSITY_NAMES)})")
        raise ValueError(f"{source}: {what}; fields: {list(names)}. Run with intensity 'none' to feed a constant")
    flat = arr.reshape(-1)
    out = np.zeros((flat.shape[0], 4), np.float32)
    for col, name in enumerate([index["x"], index["y"], index["z"]] + ([inten] if inten else [])):
        field = flat[name]
        if field.ndim != 1:
            raise ValueError(f"{source}: field {name!r} has {field.shape[1:]} values per point, expected 1")
        if field.dtype.kind not in "fiu":
            raise ValueError(f"{source}: field {name!r} has dtype {field.dtype}, expected a number")
        out[:, col] = field
    return out


def pointcloud2_dtype(fields: Sequence[Any], point_step: int, *, is_bigendian: bool = False,
                      source: str = "PointCloud2") -> np.dtype:
    """The numpy structured dtype of one point (itemsize ``point_step``) from a PointField table."""
    endian = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        code = POINTFIELD_DTYPES.get(int(f.datatype))
        if code is None:
            raise ValueError(f"{source}: field {f.name!r} has unknown datatype {f.datatype} (known: 1..8)")
        count = int(getattr(f, "count", 1) or 1)
        size = np.dtype(code).itemsize * count
        if f.offset < 0 or f.offset + size > point_step:
            raise ValueError(f"{source}: field {f.name!r} (offset {f.offset}, {size} bytes) does not fit "
                             f"in point_step {point_step}")
        if f.name in names:
            continue  # some drivers repeat a field; the first one is the one readers use
        names.append(f.name)
        formats.append((endian + code, (count,)) if count > 1 else endian + code)
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)})


def from_pointcloud2(data: bytes | bytearray | memoryview | np.ndarray | list[int], fields: Sequence[Any], *,
                     point_step: int, width: int, height: int = 1, row_step: int | None = None,
                     is_bigendian: bool = False, intensity_field: str | None = None, allow_no_intensity: bool = False,
                     source: str = "PointCloud2") -> np.ndarray:
    """float32[height * width, 4] from the raw bytes of a PointCloud2 message.

    row_step: bytes per row (default ``width * point_step``); rows may carry padding after their
    points. Every point is kept (NaN ones too), row by row. ValueError naming ``source`` for any
    message that cannot be read this way: a buffer shorter than the layout says, a field that does
    not fit, data that are not bytes (a list with a value outside 0..255, a ``str``).
    """
    try:
        return _from_pointcloud2(data, fields, point_step=point_step, width=width, height=height, row_step=row_step,
                                 is_bigendian=is_bigendian, intensity_field=intensity_field,
                                 allow_no_intensity=allow_no_intensity, source=source)
    except (TypeError, OverflowError, ValueError) as e:
        text = str(e)
        if text.startswith(f"{source}:"):
            raise
        raise ValueError(f"{source}: not a readable PointCloud2 ({type(e).__name__}: {text})") from None


def _as_bytes(data: Any, source: str) -> np.ndarray:
    """uint8[...] view of a message's data: bytes-like, a uint8 array, or a list of ints in 0..255."""
    if isinstance(data, (list, tuple)):  # some Python message bindings hand the bytes over as a list of ints
        values = np.asarray(data)
        if values.size and (values.dtype.kind not in "iub" or values.min() < 0 or values.max() > 255):
            raise ValueError(f"{source}: data is a list that is not bytes (values 0..255)")
        return values.astype(np.uint8)
    if isinstance(data, str):
        raise ValueError(f"{source}: data is a str, expected bytes")
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8)
    return np.frombuffer(data, np.uint8)


def _from_pointcloud2(data, fields, *, point_step, width, height, row_step, is_bigendian, intensity_field,
                      allow_no_intensity, source) -> np.ndarray:
    point_step, width, height = int(point_step), int(width), int(height)
    if point_step <= 0 or width < 0 or height < 0:
        raise ValueError(f"{source}: point_step {point_step}, width {width}, height {height} must be positive")
    row_step = width * point_step if row_step is None else int(row_step)
    if row_step < width * point_step:
        raise ValueError(f"{source}: row_step {row_step} < width {width} x point_step {point_step}")
    buf = _as_bytes(data, source)
    need = row_step * height
    if buf.size < need:
        raise ValueError(f"{source}: {buf.size} bytes of data, the layout needs {need} "
                         f"({height} rows x row_step {row_step})")
    dtype = pointcloud2_dtype(fields, point_step, is_bigendian=is_bigendian, source=source)
    if height == 0 or width == 0:
        return np.zeros((0, 4), np.float32)
    rows = buf[:need].reshape(height, row_step)[:, : width * point_step]
    points = np.ascontiguousarray(rows).view(dtype).reshape(height * width)
    return from_structured(points, intensity_field=intensity_field, allow_no_intensity=allow_no_intensity,
                           source=source)


def from_pointcloud2_msg(msg: Any, *, intensity_field: str | None = None, allow_no_intensity: bool = False,
                         source: str = "PointCloud2") -> np.ndarray:
    """``from_pointcloud2`` on a message-like object (attributes of ``sensor_msgs/PointCloud2``)."""
    return from_pointcloud2(msg.data, msg.fields, point_step=msg.point_step, width=msg.width, height=msg.height,
                            row_step=msg.row_step, is_bigendian=bool(msg.is_bigendian),
                            intensity_field=intensity_field, allow_no_intensity=allow_no_intensity, source=source)
