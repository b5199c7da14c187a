"""Reading and writing scans and labels: SemanticKITTI ``.bin`` / ``.label`` and nuScenes files.

Formats (DESIGN.md, "Label conventions"); every file is a flat little-endian array with no header:

* SemanticKITTI scan ``.bin``: float32 x 4 per point (x, y, z metres, intensity/remission).
* SemanticKITTI ``.label``: uint32 per point, raw semantic id in the low 16 bits, instance id in the
  high 16 bits.
* nuScenes ``.pcd.bin``: float32 x 5 per point (x, y, z metres, intensity, ring index).
* nuScenes lidarseg ``.bin``: uint8 per point, the 32-class general index.
* nuScenes panoptic ``.npz``: key ``data``, uint16 per point = general class * 1000 + instance.

Every bad file raises :class:`ScanFileError` (a ``ValueError``) whose message starts with the path
and says what is wrong, with the numbers; a missing file raises :class:`ScanFileNotFoundError`,
which is also a ``FileNotFoundError``. Readers do not reject NaN or infinite coordinates: the
formats allow them and pre-processing drops such points.

Writers are atomic: the bytes go to a temporary file in the destination folder, which then replaces
the destination with ``os.replace``; on any failure the temporary file is removed and the
destination is left as it was (absent, or with its previous content).
"""

from __future__ import annotations

import logging
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Union

import numpy as np

from .labels import map_nuscenes_general

__all__ = [
    "ScanFileError",
    "ScanFileNotFoundError",
    "atomic_write_bytes",
    "read_bin",
    "read_label",
    "split_label",
    "pack_label",
    "write_bin",
    "write_label",
    "read_nuscenes_pcd",
    "read_nuscenes_lidarseg",
    "read_nuscenes_panoptic",
    "nuscenes_panoptic_to_challenge",
    "NUSCENES_PANOPTIC_DIVISOR",
]

logger = logging.getLogger(__name__)

PathLike = Union[str, "os.PathLike[str]"]

#: nuScenes panoptic word = general class * 1000 + instance.
NUSCENES_PANOPTIC_DIVISOR = 1000
#: nuScenes general (lidarseg) classes are 0..31.
_NUSCENES_NUM_GENERAL = 32

# mkstemp creates files with mode 0600; the finished file should get the mode open() would give.
# The umask can only be read by setting it, so do it once, at import, before threads exist.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


class ScanFileError(ValueError):
    """A scan or label file that cannot be read as its format says (message: path, problem, numbers)."""


class ScanFileNotFoundError(ScanFileError, FileNotFoundError):
    """A scan, label or dataset path that does not exist (also a ``FileNotFoundError``)."""


# --------------------------------------------------------------------------------------------------
# Atomic writing
# --------------------------------------------------------------------------------------------------


def atomic_write_bytes(path: PathLike, data: bytes | bytearray | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically; create the parent folders. Returns ``Path(path)``.

    The bytes go to a hidden temporary file in the same folder (same file system, so the rename is
    atomic), are flushed and fsync'ed, and the file then replaces ``path`` (``os.replace``). On any
    exception, including KeyboardInterrupt, the temporary file is removed and ``path`` keeps its
    previous state. The result gets the permissions a plain ``open(path, "wb")`` would give.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, cannot write a file there")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
            if hasattr(os, "fchmod"):  # POSIX only
                os.fchmod(f.fileno(), 0o666 & ~_UMASK)
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    return path


# --------------------------------------------------------------------------------------------------
# Reading helpers
# --------------------------------------------------------------------------------------------------


def _file_size(path: Path) -> int:
    """Size of a regular file in bytes; ScanFileError (or its not-found subclass) otherwise."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ScanFileNotFoundError(f"{path}: no such file") from None
    except OSError as e:
        raise ScanFileError(f"{path}: cannot stat ({e.strerror or e})") from e
    if path.is_dir():
        raise ScanFileError(f"{path}: is a directory, expected a file")
    return st.st_size


def _read_flat(path: PathLike, dtype: np.dtype, item_count: int, what: str) -> np.ndarray:
    """Read a headerless file of ``item_count`` x ``dtype`` records as a flat native-endian array.

    ``what`` names the records for the message, e.g. ``"points (float32 x 4)"``.
    """
    path = Path(path)
    record_bytes = dtype.itemsize * item_count
    size = _file_size(path)
    if size % record_bytes:
        raise ScanFileError(
            f"{path}: size {size} bytes is not a whole number of {record_bytes}-byte {what} "
            f"({size // record_bytes} whole, {size % record_bytes} bytes left over)"
        )
    try:
        flat = np.fromfile(path, dtype=dtype)
    except OSError as e:
        raise ScanFileError(f"{path}: cannot read ({e.strerror or e})") from e
    if flat.size * dtype.itemsize != size:
        # The file changed between stat and read (e.g. still being written by another process).
        raise ScanFileError(
            f"{path}: read {flat.size * dtype.itemsize} bytes but the file had {size} bytes"
        )
    return flat.astype(dtype.newbyteorder("="), copy=False)


def _check_count(path: PathLike, n: int, num_points: int | None, unit: str) -> None:
    if num_points is not None and n != num_points:
        raise ScanFileError(
            f"{path}: {n} {unit} but the scan has {num_points} points (difference {n - num_points:+d})"
        )


# --------------------------------------------------------------------------------------------------
# SemanticKITTI
# --------------------------------------------------------------------------------------------------


def read_bin(path: PathLike, *, columns: int = 4) -> np.ndarray:
    """Read a point file of float32 x ``columns`` per point (SemanticKITTI ``.bin``: 4 columns).

    Returns float32[N, columns] (x, y, z in metres, then intensity and any further columns).
    NaN and infinite values are returned as they are (legal in the file; pre-processing drops them).
    Raises ScanFileNotFoundError for a missing file, ScanFileError when the size is not a whole
    number of points.
    """
    if int(columns) != columns or columns < 1:
        raise ValueError(f"columns must be a positive integer, got {columns!r}")
    columns = int(columns)
    flat = _read_flat(path, np.dtype("<f4"), columns, f"points (float32 x {columns})")
    return flat.reshape(-1, columns)


def read_label(path: PathLike, *, num_points: int | None = None) -> np.ndarray:
    """Read a SemanticKITTI ``.label`` file: uint32[N] (semantic low 16 bits, instance high 16).

    ``num_points``: when given, the number of points of the matching scan; a different label count
    raises ScanFileError naming both counts.
    """
    labels = _read_flat(path, np.dtype("<u4"), 1, "labels (uint32)")
    _check_count(path, labels.shape[0], num_points, "labels")
    return labels


def split_label(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split SemanticKITTI label words into (semantic, instance).

    labels: uint32[...] (any integer array whose values lie in 0..2**32-1).
    Returns two int64 arrays of the same shape: semantic = ``labels & 0xFFFF`` (raw id) and
    instance = ``labels >> 16``. int64 (not uint32) so that the usual arithmetic on ids
    (differences, ``semantic * 1000 + instance``, ``-1`` sentinels) cannot wrap around.
    """
    words = _as_uint32(np.asarray(labels), "labels")
    return (words & 0xFFFF).astype(np.int64), (words >> 16).astype(np.int64)


def pack_label(semantic: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """Pack raw semantic ids and instance ids into SemanticKITTI label words.

    semantic, instance: integer arrays of the same shape, each in 0..65535 (ValueError otherwise,
    with the offending value and count). Returns uint32 of that shape, ``instance << 16 | semantic``.
    """
    semantic = np.asarray(semantic)
    instance = np.asarray(instance)
    if semantic.shape != instance.shape:
        raise ValueError(f"semantic shape {semantic.shape} differs from instance shape {instance.shape}")
    for name, a in (("semantic", semantic), ("instance", instance)):
        _check_integer_range(a, name, 0, 2**16 - 1)
    return (instance.astype(np.uint32) << np.uint32(16)) | semantic.astype(np.uint32)


def _check_integer_range(a: np.ndarray, name: str, lo: int, hi: int) -> None:
    """ValueError unless ``a`` has an integer dtype and every value lies in lo..hi (inclusive)."""
    if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must have an integer dtype, got {a.dtype}")
    if a.size == 0:
        return
    amin, amax = int(a.min()), int(a.max())
    if amin < lo or amax > hi:
        bad = int(np.count_nonzero((a < lo) | (a > hi)))
        raise ValueError(
            f"{name} must lie in {lo}..{hi}; got values in {amin}..{amax} ({bad} of {a.size} out of range)"
        )


def _as_uint32(a: np.ndarray, name: str) -> np.ndarray:
    _check_integer_range(a, name, 0, 2**32 - 1)
    return a.astype(np.uint32, copy=False)


def write_bin(path: PathLike, points: np.ndarray, *, columns: int = 4) -> Path:
    """Atomically write a point file (SemanticKITTI ``.bin``) of float32[N, columns].

    points: floating array [N, columns] (float64 and float16 are converted to float32); NaN and inf
    are written as they are, but a finite value too large for float32 raises ValueError rather than
    silently becoming inf. Creates the parent folders. Returns ``Path(path)``.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != columns:
        raise ValueError(f"points must have shape [N, {columns}], got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise ValueError(f"points must have a floating dtype, got {points.dtype}")
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below, with numbers
        out = points.astype("<f4", copy=False)
    if out.dtype != points.dtype:
        overflow = np.isinf(out) & np.isfinite(points)
        if overflow.any():
            raise ValueError(
                f"points: {int(overflow.sum())} finite values exceed the float32 range "
                f"(largest magnitude {float(np.abs(points[overflow]).max()):.6g})"
            )
    return atomic_write_bytes(path, np.ascontiguousarray(out).tobytes())


def write_label(path: PathLike, labels: np.ndarray) -> Path:
    """Atomically write a SemanticKITTI ``.label`` file of uint32[N].

    labels: 1-D integer array with values in 0..2**32-1 (other integer dtypes are converted; a value
    out of that range raises ValueError). Creates the parent folders. Returns ``Path(path)``.
    """
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise ValueError(f"labels must have shape [N], got {labels.shape}")
    words = _as_uint32(labels, "labels").astype("<u4", copy=False)
    return atomic_write_bytes(path, np.ascontiguousarray(words).tobytes())


# --------------------------------------------------------------------------------------------------
# nuScenes
# --------------------------------------------------------------------------------------------------


def read_nuscenes_pcd(path: PathLike) -> np.ndarray:
    """Read a nuScenes lidar ``.pcd.bin``: float32[N, 5] (x, y, z metres, intensity, ring index)."""
    return read_bin(path, columns=5)


def read_nuscenes_lidarseg(path: PathLike, *, num_points: int | None = None) -> np.ndarray:
    """Read a nuScenes lidarseg label file: uint8[N], the 32-class general index of each point.

    ``num_points``: when given, a different label count raises ScanFileError naming both counts;
    an index above 31 raises ScanFileError.
    """
    labels = _read_flat(path, np.dtype("u1"), 1, "labels (uint8)")
    _check_count(path, labels.shape[0], num_points, "labels")
    if labels.size and int(labels.max()) >= _NUSCENES_NUM_GENERAL:
        bad = int(np.count_nonzero(labels >= _NUSCENES_NUM_GENERAL))
        raise ScanFileError(
            f"{path}: {bad} labels exceed the general class range 0..{_NUSCENES_NUM_GENERAL - 1} "
            f"(largest {int(labels.max())})"
        )
    return labels


def read_nuscenes_panoptic(path: PathLike, *, num_points: int | None = None) -> np.ndarray:
    """Read a nuScenes panoptic ``.npz``: uint16[N] under key ``data``, general class * 1000 + instance.

    Raises ScanFileNotFoundError for a missing file and ScanFileError for a file that is not an
    ``.npz``, lacks ``data``, holds another dtype or shape, has a class above 31, or (with
    ``num_points``) holds a different number of labels.
    """
    path = Path(path)
    _file_size(path)
    try:
        loaded = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ScanFileError(f"{path}: not a readable .npz archive ({e})") from e
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        # np.load also reads a plain .npy; the panoptic format is an archive with a named array.
        raise ScanFileError(f"{path}: a single .npy array, not an .npz archive with key 'data'")
    try:
        with loaded as npz:
            keys = list(npz.files)
            if "data" not in keys:
                raise ScanFileError(f"{path}: no array 'data' in the .npz (keys: {keys})")
            data = npz["data"]
    except ScanFileError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ScanFileError(f"{path}: not a readable .npz archive ({e})") from e
    if data.dtype.kind != "u" or data.dtype.itemsize != 2:
        raise ScanFileError(f"{path}: 'data' has dtype {data.dtype}, expected uint16")
    if data.ndim != 1:
        raise ScanFileError(f"{path}: 'data' has shape {data.shape}, expected [N]")
    data = data.astype(np.uint16, copy=False)
    _check_count(path, data.shape[0], num_points, "labels")
    if data.size:
        general = data // NUSCENES_PANOPTIC_DIVISOR
        if int(general.max()) >= _NUSCENES_NUM_GENERAL:
            bad = int(np.count_nonzero(general >= _NUSCENES_NUM_GENERAL))
            raise ScanFileError(
                f"{path}: {bad} labels have a general class above {_NUSCENES_NUM_GENERAL - 1} "
                f"(largest label {int(data.max())}, class {int(general.max())})"
            )
    return data


def nuscenes_panoptic_to_challenge(panoptic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Turn nuScenes panoptic words into (challenge semantic id, instance id).

    panoptic: uint16[N] (any integer array), general class * 1000 + instance, class in 0..31.
    Returns int64[N] semantic ids 0..16 (``map_nuscenes_general``; 0 = ignored) and int64[N]
    instance ids ``panoptic % 1000``, unchanged: the nuScenes devkit numbers the instances of a scene
    with one counter across all classes (``generate_panoptic_labels.py``), so merging general
    classes into one challenge class (e.g. the pedestrian kinds) merges no instances. A class above
    31 raises ValueError.
    """
    panoptic = np.asarray(panoptic)
    _check_integer_range(panoptic, "panoptic", 0, _NUSCENES_NUM_GENERAL * NUSCENES_PANOPTIC_DIVISOR - 1)
    words = panoptic.astype(np.int64)
    semantic = map_nuscenes_general(words // NUSCENES_PANOPTIC_DIVISOR)
    return semantic, words % NUSCENES_PANOPTIC_DIVISOR
