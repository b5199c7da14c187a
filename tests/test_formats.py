"""Scan formats chosen by what the file is: the reader table, PCD / PLY / NPY readers, LZF, layout checks.

PCD and PLY files are written by other libraries (pypcd4, plyfile) when installed, the oracle for
our numpy readers; those tests skip with a visible reason otherwise.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from scan.runtime.formats import _lzf_decompress_py, lzf_decompress, read_npy, read_pcd, read_ply
from scan.runtime.io import (
    SCAN_FORMATS,
    ScanFileError,
    atomic_write,
    atomic_write_bytes,
    read_bin,
    read_scan,
    remove_stale_temps,
    scan_format_for,
    scan_stem,
    write_bin,
)


def cloud(n: int = 257, seed: int = 0) -> np.ndarray:
    """float32[n, 4]: fractional coordinates in ±40 m, reflectance in [0, 1]."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-40, 40, (n, 3))
    xyz[:, 2] = rng.uniform(-2.5, 1.0, n)
    return np.concatenate([xyz, rng.uniform(0, 1, (n, 1))], 1).astype(np.float32)


def nuscenes_points(n: int, seed: int = 1) -> np.ndarray:
    """float32[n, 5] as a nuScenes sweep: fractional x, y, z, whole intensity 0..255, ring 0..31."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n, 5), np.float32)
    pts[:, :3] = cloud(n, seed)[:, :3]
    pts[:, 3] = rng.integers(0, 256, n)
    pts[:, 4] = rng.integers(0, 32, n)
    return pts


# ----- the table and names --------------------------------------------------------------------------

@pytest.mark.parametrize("name, fmt, stem", [
    ("000001.bin", "kitti", "000001"),
    ("n008-2018__LIDAR_TOP__1533151603547590.pcd.bin", "nuscenes", "n008-2018__LIDAR_TOP__1533151603547590"),
    ("x.PCD.BIN", "nuscenes", "x"),
    ("cloud.pcd", "pcd", "cloud"),
    ("a.b.ply", "ply", "a.b"),
    ("scan.npy", "npy", "scan"),
])
def test_format_from_name_and_stem(name, fmt, stem):
    assert scan_format_for(name).name == fmt
    assert scan_stem(name) == stem


def test_unknown_suffix_is_an_error_naming_the_file(tmp_path):
    p = tmp_path / "scan.xyz"
    p.write_bytes(b"1 2 3")
    assert scan_format_for(p) is None
    with pytest.raises(ScanFileError, match=r"scan\.xyz: unknown scan format"):
        read_scan(p)
    with pytest.raises(ValueError, match="unknown scan format 'las'"):
        read_scan(p, "las")


def test_nuscenes_pcd_bin_is_read_as_five_columns(tmp_path):
    # 34,688 points x 20 bytes also divides by 16: read as KITTI it would be 43,360 misaligned points.
    pts = nuscenes_points(34_688)
    path = write_bin(tmp_path / "n015__LIDAR_TOP__1.pcd.bin", pts, columns=5)
    assert path.stat().st_size % 16 == 0
    got = read_scan(path)
    assert got.shape == (34_688, 4)
    np.testing.assert_array_equal(got, pts[:, :4])


def test_five_column_file_named_bin_is_refused_not_misread(tmp_path):
    pts = nuscenes_points(34_688)
    path = write_bin(tmp_path / "000000.bin", pts, columns=5)
    with pytest.raises(ScanFileError, match=r"000000\.bin: this looks like a float32 x 5 file.*43360 misaligned"):
        read_scan(path)
    with pytest.raises(ScanFileError, match="--format nuscenes"):
        read_bin(path)
    np.testing.assert_array_equal(read_scan(path, "nuscenes"), pts[:, :4])


def test_kitti_scans_are_not_mistaken_for_five_columns(tmp_path):
    # Sizes that divide by 20: the layout check looks at them, and must let them through.
    for seed in range(5):
        pts = cloud(1000, seed)
        np.testing.assert_array_equal(read_scan(write_bin(tmp_path / f"{seed}.bin", pts)), pts)


def test_real_scan_passes_the_layout_check(real_scan):
    assert real_scan.shape == (123389, 4)


# ----- PCD ---------------------------------------------------------------------------------------

def _pypcd4():
    return pytest.importorskip("pypcd4", reason="pypcd4 not installed: pip install pypcd4 (oracle for the PCD reader)")


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_written_by_pypcd4(tmp_path, encoding):
    pypcd4 = _pypcd4()
    pts = nuscenes_points(1001)
    ring = pts[:, 4].astype(np.uint16)
    t = np.linspace(0, 0.1, len(pts)).astype(np.float64)
    pc = pypcd4.PointCloud.from_points([pts[:, 0], pts[:, 1], pts[:, 2], ring, pts[:, 3], t],
                                       ("x", "y", "z", "ring", "intensity", "time"),
                                       (np.float32, np.float32, np.float32, np.uint16, np.float32, np.float64))
    path = tmp_path / f"c_{encoding}.pcd"
    pc.save(path, encoding=pypcd4.Encoding(encoding))
    got = read_scan(path)
    want = pts[:, :4]
    if encoding == "ascii":
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    else:
        np.testing.assert_array_equal(got, want)


def test_pcd_organised_cloud_keeps_nan_points(tmp_path):
    n = 6
    body = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    body["x"] = [1, np.nan, 3, 4, np.nan, 6]
    body["intensity"] = np.arange(n) / 10
    header = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              "WIDTH 3\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 6\nDATA binary\n").encode()
    path = tmp_path / "org.pcd"
    path.write_bytes(header + body.tobytes())
    got = read_pcd(path)
    assert got.shape == (6, 4)
    np.testing.assert_array_equal(np.isnan(got[:, 0]), [False, True, False, False, True, False])
    np.testing.assert_allclose(got[:, 3], np.arange(n) / 10, rtol=1e-6)


@pytest.mark.parametrize("body, match", [
    (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary\n" + b"\0" * 12, "no intensity field"),
    (b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nPOINTS 3\nDATA binary\n" + b"\0" * 20,
     "20 bytes, 3 points of 16 bytes need 48"),
    (b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nPOINTS 2\nDATA ascii\n1 2 3 4\n5 6 7\n",
     "7 values, 2 points x 4 need 8"),
    (b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nPOINTS 2\nDATA binary_compressed\n"
     b"\x05\0\0\0\x20\0\0\0\xff\xff\xff\xff\xff", "corrupt LZF"),
    (b"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 3\nTYPE F F F F\nPOINTS 1\nDATA binary\n", "TYPE F SIZE 3"),
    (b"VERSION 0.7\nFIELDS x y z intensity\n", "no end of header|no SIZE line"),
])
def test_bad_pcd_files_name_the_problem(tmp_path, body, match):
    path = tmp_path / "bad.pcd"
    path.write_bytes(body)
    with pytest.raises(ScanFileError, match=match) as e:
        read_scan(path)
    assert str(path) in str(e.value)


def test_pcd_without_intensity_feeds_zero_when_allowed(tmp_path):
    path = tmp_path / "xyz.pcd"
    path.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1.5 2 3\n")
    np.testing.assert_array_equal(read_scan(path, allow_no_intensity=True), [[1.5, 2, 3, 0]])


# ----- LZF ---------------------------------------------------------------------------------------

def test_pure_python_lzf_matches_the_c_library():
    lzf = pytest.importorskip("lzf", reason="lzf (python-neo-lzf) not installed: the C LZF oracle")
    rng = np.random.default_rng(3)
    for data in [bytes(1000), rng.integers(0, 4, 5000, dtype=np.uint8).tobytes(),
                 cloud(2000).tobytes(), b"abcabcabcabcabcabcabcabcabcabcabc" * 30]:
        packed = lzf.compress(data, 2 * len(data) + 16)
        assert _lzf_decompress_py(packed, len(data), "t") == data
        assert lzf_decompress(packed, len(data)) == data


def test_pure_python_lzf_hand_worked_stream():
    # literal run "ab" (ctrl 1), then a back reference of length 4 at distance 2 (ctrl (2 << 5) | 0, off 1).
    assert _lzf_decompress_py(bytes([1, ord("a"), ord("b"), 2 << 5, 1]), 6, "t") == b"ababab"
    with pytest.raises(ScanFileError, match="corrupt LZF"):
        _lzf_decompress_py(bytes([2 << 5, 9]), 6, "t")


# ----- PLY ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, byte_order", [(True, "="), (False, "<"), (False, ">")])
def test_ply_written_by_plyfile(tmp_path, text, byte_order):
    plyfile = pytest.importorskip("plyfile",
                                  reason="plyfile not installed: pip install plyfile (oracle for the PLY reader)")
    pts = cloud(333)
    vertex = np.zeros(len(pts), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("intensity", "f8")])
    for i, a in enumerate("xyz"):
        vertex[a] = pts[:, i]
    vertex["intensity"] = pts[:, 3]
    face = np.zeros(2, [("vertex_indices", "i4", (3,))])
    path = tmp_path / "c.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"), plyfile.PlyElement.describe(face, "face")],
                    text=text, byte_order=byte_order).write(str(path))
    got = read_scan(path)
    if text:
        np.testing.assert_allclose(got, pts, rtol=1e-6, atol=1e-6)
    else:
        np.testing.assert_array_equal(got, pts)


def test_bad_ply_names_the_problem(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
                     b"property float y\nproperty float z\nproperty float intensity\nend_header\n" + b"\0" * 16)
    with pytest.raises(ScanFileError, match=r"bad\.ply: PLY body has 16 bytes, 10 vertices of 16 bytes need 160"):
        read_ply(path)
    path.write_bytes(b"plx\n")
    with pytest.raises(ScanFileError, match="does not start with b.ply"):
        read_ply(path)


# ----- NPY ---------------------------------------------------------------------------------------

def test_npy_plain_and_structured(tmp_path):
    pts = cloud(50)
    np.save(tmp_path / "a.npy", pts.astype(np.float64))
    np.testing.assert_array_equal(read_scan(tmp_path / "a.npy"), pts)
    rec = np.zeros(50, [("intensity", "<u1"), ("x", ">f4"), ("y", "<f8"), ("z", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["intensity"] = pts[:, 0], pts[:, 1], pts[:, 2], 7
    np.save(tmp_path / "b.npy", rec)
    got = read_npy(tmp_path / "b.npy")
    np.testing.assert_array_equal(got[:, :3], pts[:, :3])
    assert (got[:, 3] == 7).all()
    np.save(tmp_path / "c.npy", pts[:, :3])
    with pytest.raises(ScanFileError, match=r"c\.npy: array float32\[50, 3\]"):
        read_scan(tmp_path / "c.npy")
    np.save(tmp_path / "d.npy", np.array([{"a": 1}], dtype=object))
    with pytest.raises(ScanFileError, match=r"d\.npy: not a readable"):
        read_scan(tmp_path / "d.npy")


def test_every_format_in_the_table_reads_a_file(tmp_path, write_every_format):
    pts = cloud(40)
    files = write_every_format(pts, tmp_path)
    assert set(files) == set(SCAN_FORMATS)
    for name, path in files.items():
        np.testing.assert_array_equal(read_scan(path), pts, err_msg=name)
        np.testing.assert_array_equal(read_scan(path, name), pts, err_msg=name)


def test_raw_float32_reader_refuses_self_describing_files(tmp_path, write_every_format):
    """A PCD, PLY or .npy file forced through the raw float32 readers (--format kitti or nuscenes)
    is refused by its header, never read as points of its header's bytes."""
    files = write_every_format(cloud(40), tmp_path)
    commented = tmp_path / "c.pcd"
    commented.write_bytes(b"# .PCD v0.7 - Point Cloud Data file format\n" + files["pcd"].read_bytes())
    for fmt, path in (("pcd", files["pcd"]), ("pcd", commented), ("ply", files["ply"]), ("npy", files["npy"])):
        for raw in ("kitti", "nuscenes"):
            match = rf"{path.name}: starts with a {fmt.upper()} header.*--format {fmt}"
            with pytest.raises(ScanFileError, match=match):
                read_scan(path, raw)
    assert files["npy"].stat().st_size % 16 == 0  # without the header check it would read as 4 columns


# ----- the one atomic writer --------------------------------------------------------------------

def test_atomic_write_mode_follows_the_umask_read_at_write_time(tmp_path):
    old = os.umask(0o077)
    try:
        p = atomic_write_bytes(tmp_path / "a.label", b"x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
        os.umask(0o022)
        p = atomic_write_bytes(tmp_path / "b.label", b"x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
    finally:
        os.umask(old)


def test_atomic_write_callback_failure_leaves_nothing(tmp_path):
    def write(tmp: Path) -> None:
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "m.onnx", write)
    assert list(tmp_path.iterdir()) == []


def test_remove_stale_temps_only_of_the_given_targets(tmp_path):
    mine = [tmp_path / ".000001.label.ab12cd34.tmp", tmp_path / ".000001.label.k_9xq2mz.tmp"]
    other = [tmp_path / ".000002.label.ab12cd34.tmp", tmp_path / ".000001.label.tmpx", tmp_path / "000001.label"]
    for p in mine + other:
        p.write_bytes(b"")
    removed = remove_stale_temps([tmp_path / "000001.label", tmp_path / "sub" / "x.label"])
    assert sorted(removed) == sorted(mine)
    assert all(p.exists() for p in other)
