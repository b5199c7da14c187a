"""Readers of self-describing point cloud files: PCL ``.pcd``, ``.ply`` and numpy ``.npy`` (numpy only).

Each returns float32[N, 4] (x, y, z, intensity as stored), fields found by name (``x``, ``y``,
``z`` and the first of ``pointcloud2.INTENSITY_NAMES``), and raises ``ScanFileError`` naming the
file and what is wrong. ``scan.runtime.io.read_scan`` picks the reader from the file name.

They are small numpy readers rather than a dependency: a point file needs only its vertex fields,
both formats are a text header over a flat array, and every bad file must become a
``ScanFileError`` with the numbers. They are tested against files written by ``pypcd4`` and
``plyfile``. PCD ``binary_compressed`` needs LZF: the ``lzf`` module (``pip install
scan-lps[formats]``, the C library: 11 ms for the 123k-point real sample) when installed, otherwise
a pure-Python decoder (0.26 s for it, about 2 s per million points).
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np

from .files import ScanFileError, file_size
from .pointcloud2 import from_structured

__all__ = ["read_pcd", "read_ply", "read_npy", "lzf_decompress"]

logger = logging.getLogger(__name__)

#: Largest header we read before giving up (a real one is a few hundred bytes).
_MAX_HEADER = 1 << 16
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_header(path: Path, end_of_header, magic: bytes = b"",
                 limit: int = _MAX_HEADER) -> tuple[list[str], int, bytes]:
    """Header lines, the byte offset of the body and the whole file (bytes)."""
    file_size(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ScanFileError(f"{path}: cannot read ({e.strerror or e})") from e
    if magic and not raw.startswith(magic):
        raise ScanFileError(f"{path}: does not start with {magic!r} (starts with {raw[:8]!r})")
    lines, pos = [], 0
    while True:
        nl = raw.find(b"\n", pos, limit)
        if nl < 0:
            raise ScanFileError(f"{path}: no end of header in the first {min(len(raw), limit)} bytes")
        line = raw[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        lines.append(line)
        if end_of_header(line):
            return lines, pos, raw


# --------------------------------------------------------------------------------------------------
# LZF (PCD binary_compressed)
# --------------------------------------------------------------------------------------------------


#: The most bytes LZF can give per input byte: a back reference of 3 bytes copies at most 264.
LZF_MAX_RATIO = 88


def lzf_decompress(data: bytes, out_len: int, *, source: str = "data") -> bytes:
    """Decompress an LZF block of known decompressed size (liblzf's format); ScanFileError if corrupt.

    A size more than ``LZF_MAX_RATIO`` times the input cannot be right and is refused before
    anything is allocated, so a small file cannot claim gigabytes.
    """
    if out_len > LZF_MAX_RATIO * len(data):
        raise ScanFileError(f"{source}: corrupt LZF data: {len(data):,} compressed bytes cannot give the "
                            f"{out_len:,} the header says (LZF gives at most {LZF_MAX_RATIO} bytes per byte)")
    try:
        import lzf  # type: ignore[import-not-found]
    except ImportError:
        return _lzf_decompress_py(data, out_len, source)
    try:
        out = lzf.decompress(bytes(data), out_len + 1)
    except Exception as e:  # noqa: BLE001 - the C module raises plain ValueError/SystemError
        raise ScanFileError(f"{source}: corrupt LZF data ({e})") from e
    if out is None or len(out) != out_len:
        raise ScanFileError(f"{source}: corrupt LZF data: decompresses to {0 if out is None else len(out)} bytes, "
                            f"the header says {out_len}")
    return out


def _lzf_decompress_py(data: bytes, out_len: int, source: str) -> bytes:
    """Pure-Python liblzf decoder: literal runs (ctrl < 32) and back references (ctrl >= 32)."""
    out = bytearray(out_len)
    ip = op = 0
    n = len(data)
    try:
        while ip < n:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:  # literal run of ctrl + 1 bytes
                length = ctrl + 1
                if ip + length > n or op + length > out_len:
                    raise IndexError("literal run past the end")
                out[op:op + length] = data[ip:ip + length]
                ip += length
                op += length
                continue
            length = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if length == 7:
                length += data[ip]
                ip += 1
            ref -= data[ip]
            ip += 1
            length += 2
            if ref < 0 or op + length > out_len:
                raise IndexError("back reference out of range")
            if ref + length <= op:
                out[op:op + length] = out[ref:ref + length]
            else:  # overlapping: the copied bytes repeat with period op - ref
                for k in range(length):
                    out[op + k] = out[ref + k]
            op += length
    except IndexError as e:
        raise ScanFileError(f"{source}: corrupt LZF data ({e} at input byte {ip})") from None
    if op != out_len:
        raise ScanFileError(f"{source}: corrupt LZF data: decompresses to {op} bytes, the header says {out_len}")
    return bytes(out)


# --------------------------------------------------------------------------------------------------
# PCD
# --------------------------------------------------------------------------------------------------


def _pcd_header(path: Path, lines: list[str]) -> dict[str, list[str]]:
    head: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        head[key.upper()] = vals
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in head:
            raise ScanFileError(f"{path}: PCD header has no {key} line")
    return head


def _pcd_dtype(path: Path, head: dict[str, list[str]], max_point_bytes: int) -> tuple[np.dtype, int]:
    """Structured dtype of one packed point, and the point count (a point may not exceed the file)."""
    fields, sizes, types = head["FIELDS"], head["SIZE"], head["TYPE"]
    counts = head.get("COUNT", ["1"] * len(fields))
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise ScanFileError(f"{path}: PCD header has {len(fields)} FIELDS, {len(sizes)} SIZE, {len(types)} TYPE "
                            f"and {len(counts)} COUNT entries")
    if not fields:
        raise ScanFileError(f"{path}: PCD header lists no FIELDS")
    names, formats, itemsize = [], [], 0
    for i, (name, size, typ, count) in enumerate(zip(fields, sizes, types, counts)):
        try:
            code = _PCD_TYPES[(typ.upper(), int(size))]
            c = int(count)
        except (KeyError, ValueError):
            raise ScanFileError(f"{path}: PCD field {name!r} has TYPE {typ} SIZE {size} COUNT {count}") from None
        if name == "_" or name in names:  # PCL writes "_" for padding
            name = f"_pad{i}"
        names.append(name)
        # COUNT 0 or below means one value, as PCL's reader takes it.
        formats.append(("<" + code, (c,)) if c > 1 else "<" + code)
        itemsize += int(size) * max(c, 1)
    if itemsize > max_point_bytes:
        raise ScanFileError(f"{path}: PCD header makes a point of {itemsize:,} bytes (SIZE x COUNT), more than the "
                            f"whole file ({max_point_bytes:,} bytes)")
    dtype = np.dtype({"names": names, "formats": formats})
    return dtype, _pcd_points(path, head)


def _pcd_points(path: Path, head: dict[str, list[str]]) -> int:
    """The point count: POINTS, which must equal WIDTH x HEIGHT when both are given."""
    try:
        points = int(head["POINTS"][0]) if "POINTS" in head else int(head["WIDTH"][0]) * int(head["HEIGHT"][0])
        grid = (int(head["WIDTH"][0]), int(head["HEIGHT"][0])) if "WIDTH" in head and "HEIGHT" in head else None
    except (KeyError, ValueError, IndexError):
        raise ScanFileError(f"{path}: PCD header has no usable POINTS or WIDTH/HEIGHT") from None
    if points < 0:
        raise ScanFileError(f"{path}: PCD header says {points} points")
    if grid is not None and grid[0] * grid[1] != points:
        raise ScanFileError(f"{path}: PCD header says POINTS {points}, but WIDTH {grid[0]} x HEIGHT {grid[1]} "
                            f"= {grid[0] * grid[1]}")
    return points


def read_pcd(path: str | Path, *, allow_no_intensity: bool = False) -> np.ndarray:
    """Read a PCL ``.pcd`` (DATA ascii, binary or binary_compressed): float32[N, 4].

    Points are returned in file order, NaN ones included (organised clouds keep their layout).
    """
    path = Path(path)
    lines, body, raw = _read_header(path, lambda line: line.upper().startswith("DATA"))
    head = _pcd_header(path, lines)
    dtype, n = _pcd_dtype(path, head, len(raw))
    mode = head["DATA"][0].lower() if head["DATA"] else ""
    if mode == "ascii":
        arr = _pcd_ascii(path, raw[body:], dtype, n)
    elif mode == "binary":
        need = n * dtype.itemsize
        if len(raw) - body < need:
            raise ScanFileError(f"{path}: PCD body has {len(raw) - body} bytes, {n} points of "
                                f"{dtype.itemsize} bytes need {need}")
        arr = np.frombuffer(raw, dtype, count=n, offset=body)
    elif mode == "binary_compressed":
        arr = _pcd_compressed(path, raw[body:], dtype, n)
    else:
        raise ScanFileError(f"{path}: PCD DATA {mode!r}, expected ascii, binary or binary_compressed")
    return _points(arr, path, allow_no_intensity)


def _pcd_ascii(path: Path, text: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    width = sum(int(np.prod(dtype[i].shape or (1,))) for i in range(len(dtype.names)))
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError as e:
        raise ScanFileError(f"{path}: PCD ascii body has a value that is not a number ({e})") from None
    if values.size != n * width:
        raise ScanFileError(f"{path}: PCD ascii body has {values.size} values, {n} points x {width} need {n * width}")
    table = values.reshape(n, width)
    flat = np.dtype({"names": list(dtype.names), "formats": ["<f8"] * len(dtype.names)})
    out = np.zeros(n, flat)
    col = 0
    for name in dtype.names:
        out[name] = table[:, col]  # the first value of a multi-count field; only scalars are used
        col += int(np.prod(dtype[name].shape or (1,)))
    return out


def _pcd_compressed(path: Path, body: bytes, dtype: np.dtype, n: int) -> np.ndarray:
    """binary_compressed: uint32 compressed size, uint32 size, LZF of the fields stored one after another."""
    if len(body) < 8:
        raise ScanFileError(f"{path}: PCD binary_compressed body has {len(body)} bytes, not even its sizes")
    csize, usize = struct.unpack("<II", body[:8])
    if usize != n * dtype.itemsize:
        raise ScanFileError(f"{path}: PCD binary_compressed holds {usize} bytes, {n} points of {dtype.itemsize} "
                            f"bytes need {n * dtype.itemsize}")
    if csize > len(body) - 8:
        raise ScanFileError(f"{path}: PCD binary_compressed says {csize} compressed bytes, "
                            f"the file has {len(body) - 8}")
    data = lzf_decompress(body[8:8 + csize], usize, source=str(path)) if usize else b""
    out = np.zeros(n, dtype)
    pos = 0
    for name in dtype.names:  # column-major: all values of a field, then the next field
        sub = dtype[name]
        nbytes = sub.itemsize * n
        out[name] = np.frombuffer(data, sub.base, count=n * max(1, int(np.prod(sub.shape or (1,)))),
                                  offset=pos).reshape((n,) + sub.shape)
        pos += nbytes
    return out


# --------------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------------


def _ply_elements(path: Path, lines: list[str]) -> tuple[str, list[tuple[str, int, list[tuple[str, str] | None]]]]:
    """(format, [(element name, count, [(property, numpy code) or None for a list property])])."""
    if not lines or lines[0] != "ply":
        raise ScanFileError(f"{path}: not a PLY file (first line {lines[0][:20]!r} is not 'ply')")
    fmt = ""
    elements: list[tuple[str, int, list]] = []
    for line in lines[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info", "end_header"):
            continue
        if parts[0] == "format" and len(parts) >= 2:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                count = int(parts[2])
            except ValueError:
                raise ScanFileError(f"{path}: PLY line {line!r}: count is not an integer") from None
            if count < 0:
                raise ScanFileError(f"{path}: PLY line {line!r}: a negative count")
            elements.append((parts[1], count, []))
        elif parts[0] == "property" and elements:
            _ply_property(path, line, parts, elements[-1][2])
        else:
            raise ScanFileError(f"{path}: PLY header line {line!r} not understood")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ScanFileError(f"{path}: PLY format {fmt!r}, expected ascii, binary_little_endian or binary_big_endian")
    return fmt, elements


def _ply_property(path: Path, line: str, parts: list[str], props: list) -> None:
    """Append one ``property`` line's (name, numpy code), or None for a list property, to ``props``."""
    if len(parts) >= 2 and parts[1] == "list":
        props.append(None)
        return
    if len(parts) != 3 or parts[1] not in _PLY_TYPES:
        raise ScanFileError(f"{path}: PLY line {line!r}: expected 'property TYPE NAME' with a known type")
    if any(p is not None and p[0] == parts[2] for p in props):
        raise ScanFileError(f"{path}: PLY line {line!r}: property {parts[2]!r} is declared twice")
    props.append((parts[2], _PLY_TYPES[parts[1]]))


def _check_byte_order(path: Path, arr: np.ndarray, fmt: str) -> None:
    """ScanFileError when x, y, z read in the declared byte order are absurd (beyond 1e9 m, or
    denormal) on most points but plausible in the other order: the header's format line is wrong."""
    cols = [arr[k] for k in ("x", "y", "z") if k in (arr.dtype.names or ()) and arr.dtype[k].kind == "f"
            and arr.dtype[k].itemsize > 1 and arr.dtype[k].shape == ()]
    if not cols or arr.shape[0] == 0:
        return
    with np.errstate(over="ignore", invalid="ignore"):
        finite = np.all([np.isfinite(c.astype(np.float64)) for c in cols], axis=0)  # NaN rows: no returns
    if not finite.any():
        return
    cols = [c[finite] for c in cols]

    def absurd(values: np.ndarray) -> float:
        with np.errstate(over="ignore", invalid="ignore"):
            v = np.abs(values.astype(np.float64))
        return float(np.mean(~np.isfinite(v) | (v > 1e9) | ((v > 0) & (v < 1e-30))))

    # Bytes in the wrong order scatter the exponents: about half the values leave [1e-30, 1e9].
    here = max(absurd(c) for c in cols)
    swapped = max(absurd(c.view(c.dtype.newbyteorder())) for c in cols)
    if here > 0.25 and swapped < 0.05:
        other = "binary_little_endian" if fmt == "binary_big_endian" else "binary_big_endian"
        raise ScanFileError(f"{path}: PLY says {fmt}, but read that way {100 * here:.0f} % of the coordinates are "
                            f"absurd (e.g. {float(cols[0][0]):.3g}); read as {other} they are plausible. The file's "
                            f"format line is wrong")


def read_ply(path: str | Path, *, allow_no_intensity: bool = False) -> np.ndarray:
    """Read the ``vertex`` element of a ``.ply`` (ascii or binary, either endianness): float32[N, 4].

    Elements before ``vertex`` must have fixed-size properties (a point file has none before it).
    """
    path = Path(path)
    lines, body, raw = _read_header(path, lambda line: line == "end_header", magic=b"ply")
    fmt, elements = _ply_elements(path, lines)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ScanFileError(f"{path}: PLY has no 'vertex' element (elements: {names})")
    endian = ">" if fmt == "binary_big_endian" else "<"
    skip_bytes = skip_rows = 0
    for name, count, props in elements[: names.index("vertex")]:
        if any(p is None for p in props):
            raise ScanFileError(f"{path}: PLY element {name!r} before 'vertex' has a list property; not supported")
        skip_bytes += count * sum(np.dtype(p[1]).itemsize for p in props)
        skip_rows += count
    _, n, props = elements[names.index("vertex")]
    if any(p is None for p in props):
        raise ScanFileError(f"{path}: PLY 'vertex' element has a list property; not supported")
    if not props:
        raise ScanFileError(f"{path}: PLY 'vertex' element has no properties")
    dtype = np.dtype([(p[0], endian + p[1]) for p in props])
    if fmt == "ascii":
        text = raw[body:].decode("ascii", "replace").splitlines()[skip_rows: skip_rows + n]
        if len(text) < n:
            raise ScanFileError(f"{path}: PLY ascii body has {len(text)} vertex lines, the header says {n}")
        try:
            table = np.array([row.split()[: len(props)] for row in text], dtype=np.float64).reshape(n, len(props))
        except ValueError as e:
            raise ScanFileError(f"{path}: PLY ascii vertex rows are not {len(props)} numbers each ({e})") from None
        arr = np.zeros(n, [(p[0], "<f8") for p in props])
        for i, p in enumerate(props):
            arr[p[0]] = table[:, i]
    else:
        need = body + skip_bytes + n * dtype.itemsize
        if len(raw) < need:
            raise ScanFileError(f"{path}: PLY body has {len(raw) - body} bytes, {n} vertices of {dtype.itemsize} "
                                f"bytes need {need - body}")
        arr = np.frombuffer(raw, dtype, count=n, offset=body + skip_bytes)
        _check_byte_order(path, arr, fmt)
    return _points(arr, path, allow_no_intensity)


# --------------------------------------------------------------------------------------------------
# NPY
# --------------------------------------------------------------------------------------------------


def read_npy(path: str | Path, *, allow_no_intensity: bool = False) -> np.ndarray:
    """Read a ``.npy`` (no pickles): a numeric [N, >=4] array or a structured array with x, y, z fields."""
    path = Path(path)
    file_size(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ScanFileError(f"{path}: not a readable .npy array ({e})") from e
    if not isinstance(arr, np.ndarray):
        arr.close()
        raise ScanFileError(f"{path}: an .npz archive, expected one .npy array")
    if arr.dtype.names is not None:
        return _points(arr, path, allow_no_intensity)
    if arr.ndim != 2 or arr.shape[1] < 4 or arr.dtype.kind not in "fiu":
        raise ScanFileError(f"{path}: array {arr.dtype}{list(arr.shape)}, expected numbers of shape [N, >=4] "
                            "(x, y, z, intensity) or a structured array with fields x, y, z")
    return np.ascontiguousarray(arr[:, :4], dtype=np.float32)


def _points(arr: np.ndarray, path: Path, allow_no_intensity: bool) -> np.ndarray:
    try:
        return from_structured(arr, allow_no_intensity=allow_no_intensity, source=str(path))
    except ValueError as e:
        raise ScanFileError(str(e)) from None
