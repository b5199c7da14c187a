"""Reading and writing scans and labels: SemanticKITTI ``.bin`` / ``.label`` and nuScenes files.

Formats (docs/design.md, "Labels"); every file is a flat little-endian array with no header:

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

Other scan formats (PCL ``.pcd``, ``.ply``, ``.npy``) are read by ``scan.runtime.formats``;
``read_scan`` picks the reader from the file name through one table, ``SCAN_FORMATS``.

Writers are atomic (``atomic_write``, the project's one atomic writer): the bytes go to a temporary
file in the destination folder, which then replaces the destination with ``os.replace``; on any
failure the temporary file is removed and the destination is left as it was (absent, or with its
previous content). ``remove_stale_temps`` clears what a killed process left.
"""

from __future__ import annotations

import logging
import math
import os
import secrets
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Union

import numpy as np

from .files import ScanFileError, ScanFileNotFoundError, file_size
from .formats import read_npy, read_pcd, read_ply
from .labels import map_nuscenes_general
from .validate import check_array

__all__ = [
    "ScanFileError",
    "ScanFileNotFoundError",
    "atomic_write",
    "atomic_write_bytes",
    "remove_stale_temps",
    "SCAN_FORMATS",
    "ScanFormat",
    "scan_format_for",
    "scan_stem",
    "read_scan",
    "scan_point_count",
    "check_writable",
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
#: Suffix of the temporary files of ``atomic_write``.
TEMP_SUFFIX = ".tmp"

# --------------------------------------------------------------------------------------------------
# Atomic writing
# --------------------------------------------------------------------------------------------------


def _create_temp(path: Path) -> tuple[int, Path]:
    """Open a new hidden temporary file beside ``path``: (fd, its path), named ``.NAME.XXXXXXXX.tmp``.

    Created with mode 0o666 so that the kernel applies the process's umask as a plain ``open()``
    would (mkstemp's 0600 would need the umask, which can only be read by setting it).
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"{path.parent}: cannot create a temporary file for {path.name}")


def atomic_write(path: PathLike, write: Callable[[Path], None]) -> Path:
    """Make ``path`` atomically from ``write(tmp)``, which fills the (empty, existing) file ``tmp``.

    The one atomic writer of the project: ``tmp`` is a hidden file in the same folder (same file
    system, so the rename is atomic), named ``.NAME.XXXXXXXX.tmp``; once ``write`` returns it is
    fsync'ed and replaces ``path`` (``os.replace``). On any exception, KeyboardInterrupt included,
    ``tmp`` is removed and ``path`` keeps its previous state. Creates the parent folders. The result
    gets the permissions a plain ``open(path, "wb")`` would give. Returns ``Path(path)``.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, cannot write a file there")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(path)
    try:
        os.close(fd)
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_bytes(path: PathLike, data: bytes | bytearray | memoryview) -> Path:
    """Write ``data`` to ``path`` atomically (``atomic_write``); create the parent folders."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(data)

    return atomic_write(path, write)


def check_writable(folder: PathLike) -> Path:
    """Create ``folder`` (and parents) and prove a file can be made in it; OSError naming it otherwise."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = _create_temp(folder / "write-test")
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise OSError(e.errno, f"{folder}: cannot write there ({e.strerror or e})") from e
    return folder


def remove_stale_temps(targets: Iterable[PathLike]) -> list[Path]:
    """Remove the temporary files an interrupted ``atomic_write`` of any of ``targets`` left behind.

    Only temporaries of these exact destinations (``.NAME.XXXXXXXX.tmp`` beside each) are removed,
    so runs writing other files into the same folder are not disturbed. Returns the removed paths.
    """
    by_dir: dict[Path, set[str]] = {}
    for t in targets:
        t = Path(t)
        by_dir.setdefault(t.parent, set()).add(t.name)
    removed: list[Path] = []
    for folder, names in by_dir.items():
        try:
            entries = os.listdir(folder)
        except OSError:
            continue
        for entry in entries:
            if not (entry.startswith(".") and entry.endswith(TEMP_SUFFIX)):
                continue
            target = entry[1: -len(TEMP_SUFFIX)].rpartition(".")[0]
            if target in names:
                try:
                    os.unlink(folder / entry)
                    removed.append(folder / entry)
                except OSError:
                    pass
    return removed


# --------------------------------------------------------------------------------------------------
# Reading helpers
# --------------------------------------------------------------------------------------------------


def _read_flat(path: PathLike, dtype: np.dtype, item_count: int, what: str) -> np.ndarray:
    """Read a headerless file of ``item_count`` x ``dtype`` records as a flat native-endian array.

    ``what`` names the records for the message, e.g. ``"points (float32 x 4)"``.
    """
    path = Path(path)
    record_bytes = dtype.itemsize * item_count
    size = file_size(path)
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


def read_bin(path: PathLike, *, columns: int = 4, check_layout: bool = True) -> np.ndarray:
    """Read a point file of float32 x ``columns`` per point (SemanticKITTI ``.bin``: 4 columns).

    Returns float32[N, columns] (x, y, z in metres, then intensity and any further columns).
    NaN and infinite values are returned as they are (legal in the file; pre-processing drops them).
    Raises ScanFileNotFoundError for a missing file, ScanFileError when the size is not a whole
    number of points, and (4 columns, ``check_layout``) ScanFileError when the file is evidently a
    nuScenes float32 x 5 file whose size also happens to divide by 16.
    """
    if int(columns) != columns or columns < 1:
        raise ValueError(f"columns must be a positive integer, got {columns!r}")
    columns = int(columns)
    _refuse_self_describing(Path(path))
    flat = _read_flat(path, np.dtype("<f4"), columns, f"points (float32 x {columns})")
    if columns == 4 and check_layout and _looks_like_five_columns(flat):
        raise ScanFileError(
            f"{path}: this looks like a float32 x 5 file (nuScenes: x, y, z, intensity 0-255, ring), not "
            f"SemanticKITTI's float32 x 4: read as 5 columns its columns are those of points (or its last column "
            f"holds small whole numbers, ring indices, on every point), and as 4 it would give {flat.size // 4} "
            f"misaligned points instead of {flat.size // 5}. Name it .pcd.bin or pass --format nuscenes "
            f"(read_scan(path, 'nuscenes'))")
    return flat.reshape(-1, columns)


#: The first bytes of the self-describing formats: such a file is never raw float32 (a PCD header
#: read as floats would become points of its text).
_HEADER_MAGIC: tuple[tuple[bytes, str], ...] = (
    (b"# .PCD", "pcd"), (b"VERSION", "pcd"), (b"FIELDS", "pcd"), (b"ply\n", "ply"), (b"ply\r\n", "ply"),
    (b"\x93NUMPY", "npy"))


def _refuse_self_describing(path: Path) -> None:
    """ScanFileError when a file given to the raw float32 reader starts like a PCD, PLY or .npy file."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError:
        return  # _read_flat reports a missing or unreadable file with its own message
    for magic, fmt in _HEADER_MAGIC:
        if head.startswith(magic):
            raise ScanFileError(f"{path}: starts with a {fmt.upper()} header ({head[:len(magic)]!r}), so it is no raw "
                                f"float32 scan: name it {SCAN_FORMATS[fmt].suffixes[0]} or pass --format {fmt} "
                                f"(read_scan(path, {fmt!r}))")


def _looks_like_five_columns(flat: np.ndarray) -> bool:
    """True when a flat float32 array reads as nuScenes' 5 columns: whole-number intensity and ring.

    A SemanticKITTI file seen as 5 columns puts x, y, z and intensity values in turn into the fifth,
    which are almost never all whole numbers in 0..255; a nuScenes file has whole intensities
    (0..255) and rings (0..31) in columns 4 and 5 of every point and fractional coordinates.
    """
    if flat.size % 5 or flat.size < 50:
        return False
    t = flat.reshape(-1, 5)
    tail = t[:, 3:5]
    with np.errstate(invalid="ignore"):
        whole = np.all((tail == np.round(tail)) & (tail >= 0) & (tail <= 255), axis=1)
        coords_whole = float(np.mean(t[:, :3] == np.round(t[:, :3])))
    if float(np.mean(whole)) >= 0.99 and coords_whole < 0.5:
        return True
    return _columns_mixed(flat, 4) and not _columns_mixed(flat, 5)


#: Rows of a file sampled by ``_columns_mixed`` (enough for quantiles within a percent or so).
_MIX_SAMPLE_ROWS = 8192


def _columns_mixed(flat: np.ndarray, columns: int) -> bool:
    """True when every column of ``flat`` read as ``columns`` wide holds the same mixture of values.

    A float32 x 5 file read as 4 columns puts x, y, z, intensity and the fifth value in turn into
    each column (row k starts at value 4k, which walks through all five), so its four columns have
    one distribution. A right reading has columns that differ (x spans tens of metres, z a few,
    intensity [0, 1]). Compared on the 10th, 50th and 90th percentiles, relative to the spread of
    all values.
    """
    t = flat[: flat.size // columns * columns].reshape(-1, columns)
    step = max(1, t.shape[0] // _MIX_SAMPLE_ROWS)
    while math.gcd(step, 20) != 1:  # a stride sharing a factor with 4 or 5 would pick fixed columns
        step += 1
    t = t[::step].astype(np.float64)
    t = t[np.all(np.isfinite(t), axis=1)]
    if t.shape[0] < 50:
        return False
    q = np.percentile(t, [10, 50, 90], axis=0)  # [3, columns]
    lo, hi = np.percentile(t, [10, 90])
    spread = hi - lo
    if not spread > 0:
        return False
    return float(np.max(q.max(axis=1) - q.min(axis=1))) < 0.1 * spread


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
    instance = check_array(instance, "instance", shape=semantic.shape, kind="integer", doc="the shape of semantic")
    for name, a in (("semantic", semantic), ("instance", instance)):
        _check_integer_range(a, name, 0, 2**16 - 1)
    return (instance.astype(np.uint32) << np.uint32(16)) | semantic.astype(np.uint32)


def _check_integer_range(a: np.ndarray, name: str, lo: int, hi: int) -> None:
    """ValueError unless ``a`` has an integer dtype and every value lies in lo..hi (inclusive)."""
    check_array(a, name, kind="integer")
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
    points = check_array(points, "points", shape=("N", columns), kind="float")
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
    labels = check_array(labels, "labels", shape=("N",), kind="integer")
    words = _as_uint32(labels, "labels").astype("<u4", copy=False)
    return atomic_write_bytes(path, np.ascontiguousarray(words).tobytes())


# --------------------------------------------------------------------------------------------------
# nuScenes
# --------------------------------------------------------------------------------------------------


def read_nuscenes_pcd(path: PathLike) -> np.ndarray:
    """Read a nuScenes lidar ``.pcd.bin``: float32[N, 5] (x, y, z metres, intensity 0..255, ring index)."""
    return read_bin(path, columns=5)


# --------------------------------------------------------------------------------------------------
# The reader table: which reader a scan file gets
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScanFormat:
    """One scan file format: its name (``--format``), file name suffixes and reader.

    read(path, allow_no_intensity) returns float32[N, 4] (x, y, z metres, intensity as stored).
    """

    name: str
    suffixes: tuple[str, ...]
    read: Callable[[Path, bool], np.ndarray]
    description: str


def _read_kitti(path: Path, allow_no_intensity: bool) -> np.ndarray:
    return read_bin(path)


def _read_nuscenes(path: Path, allow_no_intensity: bool) -> np.ndarray:
    return np.ascontiguousarray(read_nuscenes_pcd(path)[:, :4])


def _read_pcd(path: Path, allow_no_intensity: bool) -> np.ndarray:
    return read_pcd(path, allow_no_intensity=allow_no_intensity)


def _read_ply(path: Path, allow_no_intensity: bool) -> np.ndarray:
    return read_ply(path, allow_no_intensity=allow_no_intensity)


def _read_npy(path: Path, allow_no_intensity: bool) -> np.ndarray:
    return read_npy(path, allow_no_intensity=allow_no_intensity)


#: Every scan format the runtime reads, by name. A file's format comes from its name: the longest
#: matching suffix wins, so ``x.pcd.bin`` is nuScenes and never SemanticKITTI.
SCAN_FORMATS: dict[str, ScanFormat] = {f.name: f for f in (
    ScanFormat("kitti", (".bin",), _read_kitti, "SemanticKITTI .bin: float32 x 4 (x, y, z, reflectance 0..1)"),
    ScanFormat("nuscenes", (".pcd.bin",), _read_nuscenes,
               "nuScenes .pcd.bin: float32 x 5 (x, y, z, intensity 0..255, ring); the ring is dropped"),
    ScanFormat("pcd", (".pcd",), _read_pcd, "PCL .pcd, DATA ascii / binary / binary_compressed, fields by name"),
    ScanFormat("ply", (".ply",), _read_ply, "PLY ascii / binary, the vertex element's fields by name"),
    ScanFormat("npy", (".npy",), _read_npy, "numpy .npy: [N, >=4] numbers or a structured array with x, y, z"),
)}


def scan_format_for(path: PathLike) -> ScanFormat | None:
    """The format a file's name says (longest matching suffix, case-insensitive), or None."""
    name = Path(path).name.lower()
    best = None
    for fmt in SCAN_FORMATS.values():
        for suffix in fmt.suffixes:
            if name.endswith(suffix) and len(name) > len(suffix) and (best is None or len(suffix) > len(best[1])):
                best = (fmt, suffix)
    return best[0] if best else None


def scan_stem(path: PathLike, format: str | None = None) -> str:
    """The file name without its whole scan suffix: ``x.pcd.bin`` → ``x``, ``000001.bin`` → ``000001``.

    With ``format`` given, that format's suffix is removed when the name has it, else the last one.
    """
    p = Path(path)
    fmt = SCAN_FORMATS.get(format) if format else scan_format_for(p)
    name = p.name
    if fmt is not None:
        for suffix in sorted(fmt.suffixes, key=len, reverse=True):
            if name.lower().endswith(suffix) and len(name) > len(suffix):
                return name[: -len(suffix)]
    known = scan_format_for(p)
    if known is not None:
        return scan_stem(p, known.name)
    return p.stem


def scan_point_count(path: PathLike, format: str | None = None) -> int:
    """Number of points of a scan file; from its size for the headerless formats, else by reading it."""
    path = Path(path)
    fmt = SCAN_FORMATS.get(format) if format else scan_format_for(path)
    if fmt is not None and fmt.name in ("kitti", "nuscenes"):
        size = file_size(path)
        width = 16 if fmt.name == "kitti" else 20
        if size % width:
            raise ScanFileError(f"{path}: size {size} bytes is not a whole number of {width}-byte points")
        return size // width
    return int(read_scan(path, format, allow_no_intensity=True).shape[0])


def read_scan(path: PathLike, format: str | None = None, *, allow_no_intensity: bool = False) -> np.ndarray:
    """Read any supported scan file as float32[N, 4] (x, y, z metres, intensity as stored).

    format: a name of ``SCAN_FORMATS``; None picks it from the file name (``scan_format_for``).
    allow_no_intensity: a file without an intensity field gives 0 there instead of an error (for
    runs that feed the model no intensity). Raises ScanFileError naming the file.
    """
    path = Path(path)
    if format is None:
        fmt = scan_format_for(path)
        if fmt is None:
            known = ", ".join(s for f in SCAN_FORMATS.values() for s in f.suffixes)
            raise ScanFileError(f"{path}: unknown scan format (known suffixes: {known}); pass a format name")
    else:
        fmt = SCAN_FORMATS.get(format)
        if fmt is None:
            raise ValueError(f"unknown scan format {format!r} (known: {sorted(SCAN_FORMATS)})")
    return fmt.read(path, allow_no_intensity)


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
    file_size(path)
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
