"""What the runtime reads of an ONNX file's protobuf directly (no ``onnx`` package needed).

onnxruntime does not expose a model's initializers, and the runtime does not depend on ``onnx``;
checking that a file's metadata describes its weights (``metadata.check_channels``) needs only the
name and dims of each initializer, which this reads from the protobuf wire format: ModelProto field 7
(graph) → GraphProto field 5 (initializer, a TensorProto) → TensorProto fields 1 (dims) and 8 (name).
``metadata_sizes`` gives the byte length of each ``metadata_props`` entry (ModelProto field 14, a
StringStringEntryProto: key 1, value 2), so that an oversized one is refused before onnxruntime
loads the file. The file is memory-mapped: only the bytes of the fields walked are read.
"""

from __future__ import annotations

import mmap
from pathlib import Path

__all__ = ["initializer_shapes", "metadata_sizes"]


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    """(value, next index) of the base-128 varint at ``buf[i]``; ValueError past the end."""
    value = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated or overlong varint")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def _fields(buf: bytes, start: int, end: int):
    """Yield (field number, wire type, value) of a message; length-delimited values as (start, end)."""
    i = start
    while i < end:
        key, i = _varint(buf, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
            yield field, wire, value
        elif wire == 2:
            n, i = _varint(buf, i)
            if i + n > end:
                raise ValueError("length-delimited field past the end of its message")
            yield field, wire, (i, i + n)
            i += n
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"unsupported wire type {wire}")


def _tensor(buf: bytes, start: int, end: int) -> tuple[str, tuple[int, ...]]:
    name, dims = "", []
    for field, wire, value in _fields(buf, start, end):
        if field == 1 and wire == 0:
            dims.append(value)
        elif field == 1 and wire == 2:  # packed dims
            j, stop = value
            while j < stop:
                d, j = _varint(buf, j)
                dims.append(d)
        elif field == 8 and wire == 2:
            name = buf[value[0]:value[1]].decode("utf-8", "replace")
    return name, tuple(dims)


def _mapped(path: str | Path):
    """The file's bytes, memory-mapped read-only (an empty file gives b"")."""
    with open(path, "rb") as f:
        try:
            return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except ValueError:  # an empty file cannot be mapped
            return b""


def initializer_shapes(path: str | Path) -> dict[str, tuple[int, ...]]:
    """Name → dims of every initializer of the main graph of an ONNX file. ValueError if unparsable."""
    buf = _mapped(path)
    shapes: dict[str, tuple[int, ...]] = {}
    for field, wire, value in _fields(buf, 0, len(buf)):
        if field == 7 and wire == 2:
            for gfield, gwire, gvalue in _fields(buf, *value):
                if gfield == 5 and gwire == 2:
                    name, dims = _tensor(buf, *gvalue)
                    shapes[name] = dims
    return shapes


def metadata_sizes(path: str | Path) -> dict[str, int]:
    """Key → byte length of the value of every ``metadata_props`` entry of an ONNX file (the key
    itself cut to 200 characters). ValueError if unparsable; reads only the entries' headers."""
    buf = _mapped(path)
    sizes: dict[str, int] = {}
    for field, wire, value in _fields(buf, 0, len(buf)):
        if field == 14 and wire == 2:
            key, length = "", 0
            for efield, ewire, evalue in _fields(buf, *value):
                if efield == 1 and ewire == 2:
                    key = bytes(buf[evalue[0]:min(evalue[1], evalue[0] + 200)]).decode("utf-8", "replace")
                elif efield == 2 and ewire == 2:
                    length = evalue[1] - evalue[0]
            sizes[key] = length
    return sizes
