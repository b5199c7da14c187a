"""What ``scan-infer`` writes for a scan: SemanticKITTI labels, or one record per point as NPZ, PLY
or PCD, and optionally the scan's objects as JSON. numpy only; every file is written atomically.

Per-point formats hold, for every point of the scan (in the scan's order, points outside the range
included with class 0, instance 0, confidence 0):

========== ======== =========================================================================
field      type     meaning
========== ======== =========================================================================
x, y, z    float32  metres, as read
class      uint16   raw SemanticKITTI id (nuScenes models: challenge id), as in ``.label``
instance   uint16   instance id, 0 for stuff, < 32768
confidence float32  softmax probability of the point's class
========== ======== =========================================================================

- ``npz``: one array per field (``numpy.load(f)["class"]``), uncompressed.
- ``ply``: ``binary_little_endian 1.0``, one ``vertex`` element with these properties (``float``,
  ``ushort``), as CloudCompare, MeshLab, Open3D and plyfile read it.
- ``pcd``: PCL's PCD v0.7, ``DATA binary``, ``FIELDS x y z class instance confidence``,
  ``SIZE 4 4 4 2 2 4``, ``TYPE F F F U U F``, ``COUNT 1 ...``, unorganised (``HEIGHT 1``).

All three are byte for byte the same for the same result (the NPZ's zip entries carry a fixed
date), so runs can be compared file by file.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np

from .io import atomic_write_bytes, write_label
from .objects import SceneObject

__all__ = ["OUTPUT_FORMATS", "POINT_DTYPE", "output_path", "objects_path", "point_table", "encode_npz",
           "encode_ply", "encode_pcd", "encode_objects", "output_is_whole", "write_outputs"]

#: ``--output-format`` choices and the suffix of the file each writes.
OUTPUT_FORMATS: dict[str, str] = {"label": ".label", "npz": ".npz", "ply": ".ply", "pcd": ".pcd"}

#: One record per point of the per-point formats (little-endian, packed).
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("class", "<u2"), ("instance", "<u2"),
                        ("confidence", "<f4")])

# Zip entries carry a modification time; a fixed one keeps NPZ files equal run to run.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_PLY_TYPES = {"<f4": "float", "<u2": "ushort"}
_PCD_TYPES = {"<f4": ("4", "F"), "<u2": ("2", "U")}


def output_path(label_path: Path, fmt: str) -> Path:
    """The file of format ``fmt`` for a scan whose ``.label`` would be ``label_path``: same stem."""
    return label_path.with_suffix(OUTPUT_FORMATS[fmt])


def objects_path(label_path: Path) -> Path:
    """The objects JSON of a scan whose ``.label`` would be ``label_path``: same stem, ``.json``."""
    return label_path.with_suffix(".json")


def point_table(points: np.ndarray, semantic: np.ndarray, instance: np.ndarray,
                confidence: np.ndarray) -> np.ndarray:
    """Structured ``POINT_DTYPE`` [N] of a scan: points float[N, >=3] metres; semantic, instance int[N]
    (0..65535, 0..32767); confidence float32[N]."""
    n = points.shape[0]
    if not (semantic.shape == instance.shape == confidence.shape == (n,)):
        raise ValueError(f"semantic, instance and confidence must have shape ({n},) like the points, got "
                         f"{semantic.shape}, {instance.shape}, {confidence.shape}")
    table = np.empty(n, dtype=POINT_DTYPE)
    for i, k in enumerate("xyz"):
        table[k] = points[:, i]
    table["class"] = semantic
    table["instance"] = instance
    table["confidence"] = confidence
    return table


def encode_npz(table: np.ndarray) -> bytes:
    """An uncompressed ``.npz`` with one array per field of ``table``, reproducible byte for byte."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in table.dtype.names:
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(table[name]), allow_pickle=False)
    return buf.getvalue()


def _ply_header(dtype: np.dtype, n: int) -> bytes:
    props = "".join(f"property {_PLY_TYPES[dtype[k].str]} {k}\n" for k in dtype.names)
    return (f"ply\nformat binary_little_endian 1.0\ncomment scan-lps panoptic prediction\n"
            f"element vertex {n}\n{props}end_header\n").encode("ascii")


def _pcd_header(dtype: np.dtype, n: int) -> bytes:
    names = dtype.names
    sizes, types = zip(*(_PCD_TYPES[dtype[k].str] for k in names))
    return ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(names)}\nSIZE {' '.join(sizes)}\nTYPE {' '.join(types)}\n"
            f"COUNT {' '.join('1' for _ in names)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {n}\nDATA binary\n").encode("ascii")


def encode_ply(table: np.ndarray) -> bytes:
    """A ``binary_little_endian`` PLY with one ``vertex`` element, one property per field."""
    return _ply_header(table.dtype, table.shape[0]) + table.tobytes()


def encode_pcd(table: np.ndarray) -> bytes:
    """A PCD v0.7 file, ``DATA binary`` (records packed in field order, little-endian)."""
    return _pcd_header(table.dtype, table.shape[0]) + table.tobytes()


def output_is_whole(path: Path, fmt: str, n: int) -> bool:
    """True when ``path`` is a whole output of format ``fmt`` for a scan of ``n`` points: a label or
    PLY / PCD of exactly the size that encoding gives, an NPZ whose every field has ``n`` values."""
    try:
        size = path.stat().st_size
    except OSError:
        return False
    if fmt == "label":
        return size == 4 * n
    if fmt in ("ply", "pcd"):
        header = (_ply_header if fmt == "ply" else _pcd_header)(POINT_DTYPE, n)
        with open(path, "rb") as f:
            head = f.read(len(header))
        return size == len(header) + n * POINT_DTYPE.itemsize and head == header
    try:
        with np.load(path, allow_pickle=False) as npz:
            return sorted(npz.files) == sorted(POINT_DTYPE.names) and all(npz[k].shape == (n,) for k in npz.files)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, AttributeError):
        return False


def _rounded(value, digits: int):
    """Floats of a JSON-ready value rounded to ``digits`` decimals (lists and dicts recursively)."""
    if isinstance(value, float):
        return round(value, digits)
    if isinstance(value, list):
        return [_rounded(v, digits) for v in value]
    if isinstance(value, dict):
        return {k: _rounded(v, digits) for k, v in value.items()}
    return value


def encode_objects(objects: Sequence[SceneObject]) -> bytes:
    """The JSON list of a scan's objects (``SceneObject.to_dict``), one object per line, UTF-8.

    Floats are rounded to 6 decimals (a micrometre, a microradian): float32 points carry no more.
    """
    rows = [json.dumps(_rounded(o.to_dict(), 6), allow_nan=False) for o in objects]
    return ("[\n" + ",\n".join(rows) + "\n]\n" if rows else "[]\n").encode("utf-8")


def write_outputs(label_path: Path, points: np.ndarray, result, fmt: str, *, objects: bool = False) -> list[Path]:
    """Write a scan's result in format ``fmt`` (a key of ``OUTPUT_FORMATS``) next to ``label_path``
    (same stem), and with ``objects`` its ``.json`` objects list. Returns the paths written.

    points: float32[N, >=3] the scan; result: its ``PanopticResult``.
    """
    if fmt not in OUTPUT_FORMATS:
        raise ValueError(f"unknown output format {fmt!r}; known: {', '.join(OUTPUT_FORMATS)}")
    path = output_path(label_path, fmt)
    if fmt == "label":
        write_label(path, result.labels)
    else:
        table = point_table(points, result.semantic, result.instance, result.confidence)
        encode = {"npz": encode_npz, "ply": encode_ply, "pcd": encode_pcd}[fmt]
        atomic_write_bytes(path, encode(table))
    written = [path]
    if objects:
        written.append(atomic_write_bytes(objects_path(label_path), encode_objects(result.objects())))
    return written
