"""Seeded fuzzing of the PCD, PLY and PointCloud2 readers (hypothesis): whatever the bytes, a reader
returns float32[N, 4] or raises its named error (``ScanFileError`` for files, ``ValueError`` naming
the source for PointCloud2), never another exception. The default run tries a few hundred inputs
per reader (about 20 s in all); ``-m slow`` runs the longer pass. Inputs that once crashed a reader
are kept below as regression cases."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis", reason="hypothesis not installed: pip install 'scan-lps[dev]'")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from scan.runtime.formats import read_pcd, read_ply  # noqa: E402
from scan.runtime.io import ScanFileError  # noqa: E402
from scan.runtime.pointcloud2 import PointField, from_pointcloud2  # noqa: E402

#: Examples per reader: the default run, and the slow pass.
QUICK, LONG = 150, 1500


def fuzz_settings(examples: int):
    return settings(max_examples=examples, deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


NUMBERS = st.sampled_from(["0", "1", "2", "3", "4", "8", "-1", "-3", "5", "10", "999999999991", "1e3", "x", ""])
NAMES = st.sampled_from(["x", "y", "z", "intensity", "i", "rgb", "_", "x", "normal_x", "ring", "t"])


@st.composite
def pcd_files(draw) -> bytes:
    """A PCD header built from plausible and hostile pieces, over a random or well-formed body."""
    k = draw(st.integers(0, 6))
    fields = draw(st.lists(NAMES, min_size=k, max_size=k))
    sizes = draw(st.lists(st.sampled_from(["1", "2", "4", "8", "3", "0"]), min_size=k, max_size=k + 1))
    types = draw(st.lists(st.sampled_from(["F", "I", "U", "X", "f"]), min_size=k, max_size=k))
    counts = draw(st.lists(NUMBERS, min_size=k, max_size=k))
    lines = ["VERSION 0.7", "FIELDS " + " ".join(fields), "SIZE " + " ".join(sizes), "TYPE " + " ".join(types)]
    if draw(st.booleans()):
        lines.append("COUNT " + " ".join(counts))
    for key in draw(st.lists(st.sampled_from(["WIDTH", "HEIGHT", "POINTS"]), max_size=4)):
        lines.append(f"{key} {draw(NUMBERS)}")
    lines.append("DATA " + draw(st.sampled_from(["ascii", "binary", "binary_compressed", "bogus", ""])))
    order = draw(st.permutations(range(len(lines)))) if draw(st.booleans()) else range(len(lines))
    header = "\n".join(lines[i] for i in order) + "\n"
    body = draw(st.one_of(st.binary(max_size=300),
                          st.lists(st.floats(allow_nan=True, width=32), max_size=40).map(
                              lambda v: np.asarray(v, "<f4").tobytes()),
                          st.lists(st.floats(-1e3, 1e3), max_size=40).map(lambda v: " ".join(map(str, v)).encode())))
    return header.encode() + body


@st.composite
def ply_files(draw) -> bytes:
    """A PLY header of random elements and properties (hostile counts and types) over a random body."""
    lines = ["ply", "format " + draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian", "x"]))
             + " 1.0"]
    for _ in range(draw(st.integers(0, 3))):
        lines.append(f"element {draw(st.sampled_from(['vertex', 'face', 'edge']))} {draw(NUMBERS)}")
        for _ in range(draw(st.integers(0, 5))):
            lines.append(draw(st.one_of(
                st.tuples(st.sampled_from(["float", "double", "uchar", "int", "short", "bogus"]), NAMES).map(
                    lambda t: f"property {t[0]} {t[1]}"),
                st.just("property list uchar int vertex_indices"), st.just("property"), st.just("property float"),
                st.just("comment hi"), st.just("obj_info x"))))
    if draw(st.booleans()):
        lines.insert(draw(st.integers(1, len(lines))), draw(st.sampled_from(["", "weird line", "element", "format"])))
    header = "\n".join(lines) + "\nend_header\n"
    body = draw(st.one_of(st.binary(max_size=300),
                          st.lists(st.floats(-1e3, 1e3), max_size=40).map(lambda v: "\n".join(
                              " ".join(map(str, v[i:i + 4])) for i in range(0, len(v), 4)).encode())))
    return header.encode() + body


def mutated(valid: bytes):
    """Byte flips, truncations and insertions of a valid file."""
    return st.tuples(st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)), max_size=6),
                     st.integers(0, len(valid))).map(lambda t: _mutate(valid, *t))


def _mutate(valid: bytes, flips: list[tuple[int, int]], cut: int) -> bytes:
    data = bytearray(valid)
    for pos, value in flips:
        data[pos] = value
    return bytes(data[:cut])


VALID_PCD = (b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\n"
             b"POINTS 3\nDATA binary\n" + np.arange(12, dtype="<f4").tobytes())
VALID_PLY = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
             b"property float z\nproperty float intensity\nend_header\n" + np.arange(12, dtype="<f4").tobytes())


def check_file_reader(reader, tmp_path, data: bytes) -> None:
    path = tmp_path / ("f.pcd" if reader is read_pcd else "f.ply")
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out = reader(path, allow_no_intensity=True)
    except ScanFileError as e:
        assert str(e).startswith(str(path)), str(e)
        return
    assert out.dtype == np.float32 and out.ndim == 2 and out.shape[1] == 4


def run_fuzz(examples: int, strategy, check) -> None:
    fuzz_settings(examples)(given(strategy)(check))()


@pytest.mark.parametrize("reader, strategy", [(read_pcd, pcd_files()), (read_pcd, mutated(VALID_PCD)),
                                              (read_ply, ply_files()), (read_ply, mutated(VALID_PLY))],
                         ids=["pcd-headers", "pcd-mutations", "ply-headers", "ply-mutations"])
def test_file_readers_fuzz_quick(tmp_path, reader, strategy):
    run_fuzz(QUICK, strategy, lambda data: check_file_reader(reader, tmp_path, data))


@pytest.mark.slow
@pytest.mark.parametrize("reader, strategy", [(read_pcd, pcd_files()), (read_pcd, mutated(VALID_PCD)),
                                              (read_ply, ply_files()), (read_ply, mutated(VALID_PLY))],
                         ids=["pcd-headers", "pcd-mutations", "ply-headers", "ply-mutations"])
def test_file_readers_fuzz_long(tmp_path, reader, strategy):
    run_fuzz(LONG, strategy, lambda data: check_file_reader(reader, tmp_path, data))


@st.composite
def pointcloud2_messages(draw) -> dict:
    """A PointCloud2 field table, layout and data, any of them hostile."""
    fields = [PointField(draw(NAMES), draw(st.integers(-4, 40)), draw(st.integers(0, 9)), draw(st.integers(-2, 3)))
              for _ in range(draw(st.integers(0, 6)))]
    data = draw(st.one_of(st.binary(max_size=400), st.lists(st.integers(-5, 300), max_size=100),
                          st.text(max_size=40), st.just(np.zeros(7, np.float32))))
    return dict(data=data, fields=fields, point_step=draw(st.integers(-1, 48)), width=draw(st.integers(-1, 12)),
                height=draw(st.integers(-1, 4)), row_step=draw(st.none() | st.integers(-1, 600)),
                is_bigendian=draw(st.booleans()), allow_no_intensity=draw(st.booleans()))


def check_pointcloud2(msg: dict) -> None:
    try:
        out = from_pointcloud2(msg.pop("data"), msg.pop("fields"), source="cloud", **msg)
    except ValueError as e:
        assert str(e).startswith("cloud: "), str(e)
        return
    assert out.dtype == np.float32 and out.shape[1:] == (4,)


def test_pointcloud2_fuzz_quick():
    run_fuzz(4 * QUICK, pointcloud2_messages(), check_pointcloud2)


@pytest.mark.slow
def test_pointcloud2_fuzz_long():
    run_fuzz(4 * LONG, pointcloud2_messages(), check_pointcloud2)


# ----- inputs that crashed a reader, kept ------------------------------------------------------

REGRESSIONS_PLY = [
    b"ply\nformat ascii 1.0\nelement vertex 1\nproperty\nend_header\n1 2 3 4\n",  # bare property: IndexError
    b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float x\n"
    b"property float y\nproperty float z\nend_header\n" + b"\0" * 16,  # duplicate property: numpy's ValueError
    b"ply\nformat binary_little_endian 1.0\nelement face -2\nproperty int a\nelement vertex 1\nproperty float x\n"
    b"property float y\nproperty float z\nend_header\n" + b"\0" * 12,  # negative count before the vertices
    b"ply\nformat binary_little_endian 1.0\nelement vertex -5\nproperty float x\nproperty float y\n"
    b"property float z\nend_header\n" + b"\0" * 60,  # negative vertex count: read the whole body
    b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nend_header\n",  # no properties: zero itemsize
]
REGRESSIONS_PCD = [
    b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 999999999991\nPOINTS 1\nDATA binary\n" + b"\0" * 12,
    b"VERSION 0.7\nFIELDS\nSIZE\nTYPE\nPOINTS 3\nDATA binary\n",  # no fields: zero itemsize
    b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 10\nHEIGHT 1\nPOINTS 5\nDATA binary\n" + b"\0" * 120,
]


@pytest.mark.parametrize("data", REGRESSIONS_PLY, ids=[f"ply{i}" for i in range(len(REGRESSIONS_PLY))])
def test_ply_crash_inputs_are_named_errors(tmp_path, data):
    with pytest.raises(ScanFileError):
        read_ply(_write(tmp_path / "c.ply", data), allow_no_intensity=True)


@pytest.mark.parametrize("data", REGRESSIONS_PCD, ids=[f"pcd{i}" for i in range(len(REGRESSIONS_PCD))])
def test_pcd_crash_inputs_are_named_errors(tmp_path, data):
    with pytest.raises(ScanFileError):
        read_pcd(_write(tmp_path / "c.pcd", data), allow_no_intensity=True)


def _write(path, data: bytes):
    path.write_bytes(data)
    return path
