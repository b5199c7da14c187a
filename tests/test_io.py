"""Scan and label I/O (scan.runtime.io) and the dataset index (scan.runtime.dataset)."""

from __future__ import annotations

import logging
import os
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from helpers import NO_SAMPLE, REAL_LABEL, REAL_SCAN, SAMPLE_ROOT
from scan.runtime import io as sio
from scan.runtime.dataset import (
    DatasetNotFoundError,
    KittiFrame,
    kitti_frames,
    prediction_path,
    read_nuscenes_sample,
)
from scan.runtime.io import (
    ScanFileError,
    ScanFileNotFoundError,
    atomic_write_bytes,
    nuscenes_panoptic_to_challenge,
    pack_label,
    read_bin,
    read_label,
    read_nuscenes_lidarseg,
    read_nuscenes_panoptic,
    read_nuscenes_pcd,
    split_label,
    write_bin,
    write_label,
)
from scan.runtime.labels import (
    KITTI_LEARNING_MAP,
    KITTI_STUFF_IDS,
    NUSCENES_GENERAL_TO_CHALLENGE,
    map_raw_to_learning,
)

SAMPLE_SCAN, SAMPLE_LABEL = REAL_SCAN, REAL_LABEL
needs_sample = pytest.mark.skipif(not SAMPLE_SCAN.is_file(), reason=NO_SAMPLE)


def _points(rng: np.random.Generator, n: int, columns: int = 4) -> np.ndarray:
    return rng.normal(scale=20.0, size=(n, columns)).astype(np.float32)


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


# --------------------------------------------------------------------------------------------------
# Round trips; the byte layout checked against struct (an independent encoder)
# --------------------------------------------------------------------------------------------------


def test_bin_round_trip_and_byte_layout(tmp_path: Path) -> None:
    pts = _points(np.random.default_rng(0), 37)
    pts[3, 0] = np.nan  # legal in the file: readers keep NaN / inf for pre-processing to drop
    pts[5, 2] = -np.inf
    path = write_bin(tmp_path / "a" / "b" / "000001.bin", pts)  # parents are created
    assert path == tmp_path / "a" / "b" / "000001.bin"
    raw = path.read_bytes()
    assert len(raw) == 37 * 16
    assert struct.unpack("<4f", raw[16:32]) == tuple(float(v) for v in pts[1])
    back = read_bin(path)
    assert back.dtype == np.float32 and back.shape == (37, 4)
    np.testing.assert_array_equal(back, pts)  # NaN compares equal position-wise here
    assert np.isnan(back[3, 0]) and back[5, 2] == -np.inf


def test_write_bin_converts_float64_and_rejects_bad_arrays(tmp_path: Path) -> None:
    pts64 = np.random.default_rng(1).uniform(-50, 50, size=(10, 4))
    back = read_bin(write_bin(tmp_path / "x.bin", pts64))
    np.testing.assert_array_equal(back, pts64.astype(np.float32))
    with pytest.raises(ValueError, match=r"points: expected shape \[N, 4\], got \[10, 3\]"):
        write_bin(tmp_path / "y.bin", pts64[:, :3])
    with pytest.raises(ValueError, match="points: expected a float array, got dtype int64"):
        write_bin(tmp_path / "y.bin", np.zeros((3, 4), dtype=np.int64))
    big = pts64.copy()
    big[2, 1] = 1e39  # finite in float64, inf in float32
    with pytest.raises(ValueError, match="1 finite values exceed the float32 range"):
        write_bin(tmp_path / "y.bin", big)
    assert not (tmp_path / "y.bin").exists()


def test_empty_scan_and_labels_round_trip(tmp_path: Path) -> None:
    assert read_bin(write_bin(tmp_path / "e.bin", np.zeros((0, 4), np.float32))).shape == (0, 4)
    assert read_label(write_label(tmp_path / "e.label", np.zeros(0, np.uint32)), num_points=0).shape == (0,)


def test_label_round_trip_with_pack_and_split(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    sem = rng.choice(np.array(sorted(KITTI_LEARNING_MAP)), size=500)
    inst = rng.integers(0, 2**16, size=500)
    inst[:3] = [0, 1, 2**16 - 1]
    words = pack_label(sem, inst)
    assert words.dtype == np.uint32
    # Oracle: the packing written out one point at a time.
    assert [int(w) for w in words[:20]] == [int(i) * 65536 + int(s) for s, i in zip(sem[:20], inst[:20])]
    path = write_label(tmp_path / "labels" / "000000.label", words)
    assert path.read_bytes()[:8] == struct.pack("<2I", int(words[0]), int(words[1]))
    back = read_label(path, num_points=500)
    assert back.dtype == np.uint32
    np.testing.assert_array_equal(back, words)
    s2, i2 = split_label(back)
    assert s2.dtype == np.int64 and i2.dtype == np.int64
    np.testing.assert_array_equal(s2, sem)
    np.testing.assert_array_equal(i2, inst)


def test_split_label_hand_worked() -> None:
    # 0x0003_0028: instance 3, semantic 40 (road); 0xFFFF_FFFF: both fields at their maximum.
    sem, inst = split_label(np.array([0x00030028, 0xFFFFFFFF, 10], dtype=np.uint32))
    assert sem.tolist() == [40, 0xFFFF, 10] and inst.tolist() == [3, 0xFFFF, 0]


@pytest.mark.parametrize(
    ("sem", "inst", "pattern"),
    [
        ([2**16], [0], r"semantic must lie in 0\.\.65535; got values in 65536\.\.65536 \(1 of 1"),
        ([1, -1], [0, 0], r"semantic must lie in 0\.\.65535; got values in -1\.\.1 \(1 of 2"),
        ([1], [2**16 + 5], r"instance must lie in 0\.\.65535; got values in 65541"),
        ([1], [-2], r"instance must lie in 0\.\.65535; got values in -2"),
        ([1.0], [0], r"semantic: expected an integer array, got dtype float64"),
        ([1, 2], [0], r"instance: expected shape \[2\] \(the shape of semantic\), got \[1\]"),
    ],
)
def test_pack_label_rejects(sem: list, inst: list, pattern: str) -> None:
    with pytest.raises(ValueError, match=pattern):
        pack_label(np.array(sem), np.array(inst))


def test_write_label_converts_and_checks_range(tmp_path: Path) -> None:
    back = read_label(write_label(tmp_path / "a.label", np.array([0, 40, 2**32 - 1], dtype=np.int64)))
    assert back.tolist() == [0, 40, 2**32 - 1]
    with pytest.raises(ValueError, match=r"labels must lie in 0\.\.4294967295; got values in -1\.\.3"):
        write_label(tmp_path / "b.label", np.array([-1, 3]))
    with pytest.raises(ValueError, match=r"got values in 0\.\.4294967296"):
        write_label(tmp_path / "b.label", np.array([0, 2**32]))
    with pytest.raises(ValueError, match=r"labels: expected shape \[N\], got \[2, 2\]"):
        write_label(tmp_path / "b.label", np.zeros((2, 2), np.uint32))
    with pytest.raises(ValueError, match="labels: expected an integer array, got dtype float32"):
        write_label(tmp_path / "b.label", np.zeros(3, np.float32))
    assert not (tmp_path / "b.label").exists()


def test_nuscenes_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    pts = _points(rng, 50, columns=5)
    pcd = write_bin(tmp_path / "samples" / "LIDAR_TOP" / "s.pcd.bin", pts, columns=5)
    assert pcd.stat().st_size == 50 * 20
    np.testing.assert_array_equal(read_nuscenes_pcd(pcd), pts)

    seg = rng.integers(0, 32, size=50).astype(np.uint8)
    seg_path = tmp_path / "s_lidarseg.bin"
    atomic_write_bytes(seg_path, seg.tobytes())
    back = read_nuscenes_lidarseg(seg_path, num_points=50)
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, seg)

    pan = (seg.astype(np.uint16) * 1000 + rng.integers(0, 30, size=50)).astype(np.uint16)
    pan_path = tmp_path / "s_panoptic.npz"
    np.savez_compressed(pan_path, data=pan)
    back_pan = read_nuscenes_panoptic(pan_path, num_points=50)
    assert back_pan.dtype == np.uint16
    np.testing.assert_array_equal(back_pan, pan)


def test_nuscenes_panoptic_to_challenge_against_table() -> None:
    general = np.arange(32)
    pan = (general * 1000 + np.arange(32) % 7).astype(np.uint16)
    sem, inst = nuscenes_panoptic_to_challenge(pan)
    assert sem.dtype == np.int64 and inst.dtype == np.int64
    # Oracle: the challenge's mapping as docs/design.md writes it ("Labels"), typed in independently.
    table = {9: 1, 14: 2, 15: 3, 16: 3, 17: 4, 18: 5, 21: 6, 2: 7, 3: 7, 4: 7, 6: 7, 12: 8, 22: 9, 23: 10,
             24: 11, 25: 12, 26: 13, 27: 14, 28: 15, 30: 16}
    assert sem.tolist() == [table.get(g, 0) for g in range(32)]
    assert table == NUSCENES_GENERAL_TO_CHALLENGE
    assert inst.tolist() == [g % 7 for g in range(32)]
    # Hand-worked: 17 (vehicle.car) instance 12 → car (4); 24 (driveable surface) → 11, instance 0.
    s, i = nuscenes_panoptic_to_challenge(np.array([17012, 24000, 3005], dtype=np.uint16))
    assert s.tolist() == [4, 11, 7] and i.tolist() == [12, 0, 5]
    with pytest.raises(ValueError, match=r"panoptic must lie in 0\.\.31999"):
        nuscenes_panoptic_to_challenge(np.array([32000], dtype=np.uint16))


def test_read_nuscenes_sample(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    pts = _points(rng, 20, columns=5)
    pcd = write_bin(tmp_path / "a.pcd.bin", pts, columns=5)
    pan = np.array([17001, 17001, 24000, 9002, 0] * 4, dtype=np.uint16)
    np.savez(tmp_path / "a_panoptic.npz", data=pan)
    p4, sem, inst = read_nuscenes_sample(pcd, tmp_path / "a_panoptic.npz")
    assert p4.dtype == np.float32 and p4.shape == (20, 4) and p4.flags.c_contiguous
    np.testing.assert_array_equal(p4, pts[:, :4])
    assert sem.tolist()[:5] == [4, 4, 11, 1, 0] and inst.tolist()[:5] == [1, 1, 0, 2, 0]

    np.savez(tmp_path / "short_panoptic.npz", data=pan[:19])
    with pytest.raises(ScanFileError) as e:
        read_nuscenes_sample(pcd, tmp_path / "short_panoptic.npz")
    msg = str(e.value)
    assert "short_panoptic.npz" in msg and "19 labels" in msg and "20 points" in msg and "a.pcd.bin" in msg


# --------------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------------


def test_atomic_write_creates_parents_and_replaces(tmp_path: Path) -> None:
    target = tmp_path / "deep" / "er" / "meta.json"
    atomic_write_bytes(target, b'{"a": 1}')
    assert target.read_bytes() == b'{"a": 1}'
    atomic_write_bytes(target, bytearray(b"second"))
    assert target.read_bytes() == b"second"
    assert _leftovers(target.parent) == ["meta.json"]
    # The mode a plain open() would give, not mkstemp's 0600.
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask


@pytest.mark.parametrize("writer", ["bytes", "bin", "label"])
@pytest.mark.parametrize("pre_existing", [False, True])
def test_failed_replace_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, writer: str, pre_existing: bool
) -> None:
    target = tmp_path / "out" / "000000.x"
    if pre_existing:
        target.parent.mkdir()
        target.write_bytes(b"old")
    seen: list[str] = []

    def failing_replace(src: str, dst: object) -> None:
        seen.append(src)
        assert Path(src).parent == target.parent and Path(src).is_file()  # temp file beside the target
        raise OSError(28, "No space left on device (simulated)")

    monkeypatch.setattr(sio.os, "replace", failing_replace)
    with pytest.raises(OSError, match="simulated"):
        if writer == "bytes":
            atomic_write_bytes(target, b"new content")
        elif writer == "bin":
            write_bin(target, np.ones((5, 4), np.float32))
        else:
            write_label(target, np.arange(5, dtype=np.uint32))
    assert len(seen) == 1 and not Path(seen[0]).exists()
    assert _leftovers(target.parent) == (["000000.x"] if pre_existing else [])
    if pre_existing:
        assert target.read_bytes() == b"old"


def test_failure_during_write_removes_temp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def failing_fsync(fd: int) -> None:
        raise KeyboardInterrupt  # even a BaseException leaves no temp file

    monkeypatch.setattr(sio.os, "fsync", failing_fsync)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(tmp_path / "f.bin", b"abc")
    assert _leftovers(tmp_path) == []


def test_atomic_write_refuses_directory(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(IsADirectoryError, match="is a directory"):
        atomic_write_bytes(tmp_path / "d", b"x")
    assert _leftovers(tmp_path) == ["d"]


# --------------------------------------------------------------------------------------------------
# Bad files: every message names the file and the numbers
# --------------------------------------------------------------------------------------------------


def test_bin_wrong_size(tmp_path: Path) -> None:
    path = tmp_path / "foo.bin"
    path.write_bytes(b"\0" * 17)
    with pytest.raises(ScanFileError) as e:
        read_bin(path)
    msg = str(e.value)
    assert msg.startswith(str(path))
    assert "size 17 bytes is not a whole number of 16-byte points (float32 x 4)" in msg
    assert "1 whole, 1 bytes left over" in msg
    assert isinstance(e.value, ValueError)


def test_pcd_wrong_size(tmp_path: Path) -> None:
    path = tmp_path / "s.pcd.bin"
    path.write_bytes(b"\0" * 32)  # a whole number of KITTI points, but not of nuScenes ones
    with pytest.raises(ScanFileError, match=re.escape(f"{path}: size 32 bytes is not a whole number "
                                                      "of 20-byte points (float32 x 5)")):
        read_nuscenes_pcd(path)


@pytest.mark.parametrize(
    "reader",
    [read_bin, read_label, read_nuscenes_pcd, read_nuscenes_lidarseg, read_nuscenes_panoptic],
)
def test_missing_file(tmp_path: Path, reader) -> None:
    path = tmp_path / "nope" / "000042.bin"
    with pytest.raises(ScanFileNotFoundError) as e:
        reader(path)
    assert str(e.value) == f"{path}: no such file"
    assert isinstance(e.value, ScanFileError) and isinstance(e.value, FileNotFoundError)


def test_directory_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(ScanFileError, match=re.escape(f"{tmp_path}: is a directory")):
        read_bin(tmp_path)


def test_label_wrong_size_and_count(tmp_path: Path) -> None:
    path = tmp_path / "000000.label"
    path.write_bytes(b"\0" * 10)
    with pytest.raises(ScanFileError, match=re.escape(f"{path}: size 10 bytes is not a whole number "
                                                      "of 4-byte labels (uint32)")):
        read_label(path)
    write_label(path, np.zeros(7, np.uint32))
    with pytest.raises(ScanFileError) as e:
        read_label(path, num_points=9)
    assert str(e.value) == f"{path}: 7 labels but the scan has 9 points (difference -2)"
    assert read_label(path, num_points=7).shape == (7,)


def test_lidarseg_count_and_range(tmp_path: Path) -> None:
    path = tmp_path / "x_lidarseg.bin"
    path.write_bytes(bytes([0, 5, 31, 32, 200]))
    with pytest.raises(ScanFileError, match=re.escape(f"{path}: 5 labels but the scan has 4 points")):
        read_nuscenes_lidarseg(path, num_points=4)
    with pytest.raises(ScanFileError,
                       match=re.escape(f"{path}: 2 labels exceed the general class range 0..31 (largest 200)")):
        read_nuscenes_lidarseg(path)


def test_panoptic_bad_files(tmp_path: Path) -> None:
    no_data = tmp_path / "nodata_panoptic.npz"
    np.savez(no_data, labels=np.zeros(3, np.uint16))
    with pytest.raises(ScanFileError, match=re.escape(f"{no_data}: no array 'data' in the .npz (keys: ['labels'])")):
        read_nuscenes_panoptic(no_data)

    wrong_dtype = tmp_path / "dtype_panoptic.npz"
    np.savez(wrong_dtype, data=np.zeros(3, np.int32))
    with pytest.raises(ScanFileError, match=re.escape(f"{wrong_dtype}: 'data' has dtype int32, expected uint16")):
        read_nuscenes_panoptic(wrong_dtype)

    wrong_shape = tmp_path / "shape_panoptic.npz"
    np.savez(wrong_shape, data=np.zeros((2, 3), np.uint16))
    with pytest.raises(ScanFileError, match=re.escape(f"{wrong_shape}: 'data' has shape (2, 3), expected [N]")):
        read_nuscenes_panoptic(wrong_shape)

    ok = tmp_path / "ok_panoptic.npz"
    np.savez_compressed(ok, data=np.array([17001, 24000, 0], np.uint16))
    with pytest.raises(ScanFileError, match=re.escape(f"{ok}: 3 labels but the scan has 123389 points")):
        read_nuscenes_panoptic(ok, num_points=123389)

    big_class = tmp_path / "class_panoptic.npz"
    np.savez(big_class, data=np.array([40001, 5], np.uint16))
    with pytest.raises(ScanFileError, match=re.escape(f"{big_class}: 1 labels have a general class above 31 "
                                                      "(largest label 40001, class 40)")):
        read_nuscenes_panoptic(big_class)

    not_zip = tmp_path / "garbage_panoptic.npz"
    not_zip.write_bytes(b"this is not a zip archive")
    with pytest.raises(ScanFileError, match=re.escape(f"{not_zip}: not a readable .npz archive")):
        read_nuscenes_panoptic(not_zip)

    npy = tmp_path / "plain_panoptic.npz"
    with open(npy, "wb") as f:
        np.save(f, np.zeros(3, np.uint16))
    with pytest.raises(ScanFileError, match=re.escape(f"{npy}: a single .npy array, not an .npz archive")):
        read_nuscenes_panoptic(npy)

    pickled = tmp_path / "pickle_panoptic.npz"
    np.savez(pickled, data=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ScanFileError, match=re.escape(f"{pickled}: not a readable .npz archive")):
        read_nuscenes_panoptic(pickled)


def test_read_bin_columns_argument() -> None:
    with pytest.raises(ValueError, match="columns must be a positive integer"):
        read_bin("whatever.bin", columns=0)


# --------------------------------------------------------------------------------------------------
# The real SemanticKITTI sample
# --------------------------------------------------------------------------------------------------


@needs_sample
def test_real_sample_decodes() -> None:
    pts = read_bin(SAMPLE_SCAN)
    assert pts.shape == (123389, 4) and pts.dtype == np.float32
    assert np.isfinite(pts).all()
    # A Velodyne HDL-64 scan: ranges within ~120 m, sensor about 1.7 m above the road,
    # remission in [0, 1].
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert r.max() < 120.0 and np.median(pts[:, 2]) < 0.0
    assert pts[:, 3].min() >= 0.0 and pts[:, 3].max() <= 1.0

    labels = read_label(SAMPLE_LABEL, num_points=pts.shape[0])
    sem, inst = split_label(labels)
    assert sem.shape == inst.shape == (123389,)
    # Every raw id is one the learning map knows.
    assert set(np.unique(sem).tolist()) <= set(KITTI_LEARNING_MAP)
    learning = map_raw_to_learning(sem)
    # Stuff classes carry no instances; road (raw 40) is a large part of any KITTI scan.
    assert not inst[np.isin(learning, KITTI_STUFF_IDS)].any()
    assert np.count_nonzero(sem == 40) > 10000 and not inst[sem == 40].any()
    # Things do. Instance ids repeat across classes here (moving-car 252 and moving-person 254 both
    # use 1, 2, 3), which is why the evaluator's instance key is the full 32-bit label.
    thing = (learning >= 1) & (learning <= 8) & (inst > 0)
    assert thing.any()
    n_by_full_label = np.unique(labels[thing]).size
    n_by_instance_id = np.unique(inst[thing]).size
    n_by_class_and_id = sum(np.unique(inst[thing & (sem == s)]).size for s in np.unique(sem[thing]))
    assert n_by_full_label == n_by_class_and_id > n_by_instance_id
    # split/pack is lossless on real data.
    np.testing.assert_array_equal(pack_label(sem, inst), labels)


@needs_sample
def test_real_sample_round_trip(tmp_path: Path) -> None:
    pts = read_bin(SAMPLE_SCAN)
    out = write_bin(tmp_path / "copy.bin", pts)
    assert out.read_bytes() == SAMPLE_SCAN.read_bytes()


# --------------------------------------------------------------------------------------------------
# Dataset index
# --------------------------------------------------------------------------------------------------


def _make_tree(root: Path) -> None:
    """Sequences 00 (frames 0..2, label of frame 1 missing) and 08 (frame 0), plus a stray folder."""
    rng = np.random.default_rng(5)
    for seq, frames in (("00", (0, 1, 2)), ("08", (0,))):
        for f in frames:
            pts = _points(rng, 4 + f)
            write_bin(root / "sequences" / seq / "velodyne" / f"{f:06d}.bin", pts)
            if (seq, f) != ("00", 1):
                write_label(root / "sequences" / seq / "labels" / f"{f:06d}.label", np.full(4 + f, 40, np.uint32))
    (root / "sequences" / "README").mkdir()  # no velodyne: ignored when listing everything
    (root / "sequences" / "00" / "velodyne" / "notes.txt").write_text("not a scan")


def test_kitti_frames_all(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _make_tree(tmp_path)
    frames = kitti_frames(tmp_path)
    assert [(f.sequence, f.frame) for f in frames] == [("00", "000000"), ("00", "000001"), ("00", "000002"),
                                                       ("08", "000000")]
    seqs = tmp_path / "sequences"
    assert frames[0] == KittiFrame("00", "000000", seqs / "00/velodyne/000000.bin", seqs / "00/labels/000000.label")
    assert frames[1].label_path is None
    assert frames[3].label_path == seqs / "08/labels/000000.label"
    for f in frames:
        if f.label_path is not None:
            read_label(f.label_path, num_points=read_bin(f.scan_path).shape[0])
    # The sequences folder itself is accepted as the root, and so is ROOT/dataset/sequences.
    assert kitti_frames(seqs) == frames
    # A relative root finds the same frames, their paths relative to it.
    monkeypatch.chdir(tmp_path.parent)
    relative = kitti_frames(Path(tmp_path.name))
    assert [(f.sequence, f.frame) for f in relative] == [(f.sequence, f.frame) for f in frames]
    assert [f.scan_path.resolve() for f in relative] == [f.scan_path for f in frames]
    with pytest.raises(AttributeError):
        frames[0].frame = "x"  # type: ignore[misc]


def test_kitti_frames_dataset_subfolder(tmp_path: Path) -> None:
    _make_tree(tmp_path / "dataset")
    assert [f.frame for f in kitti_frames(tmp_path, sequences=["08"])] == ["000000"]


def test_kitti_frames_split_and_warnings(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _make_tree(tmp_path)
    with caplog.at_level(logging.WARNING, logger="scan.runtime.dataset"):
        valid = kitti_frames(tmp_path, "valid")
    assert [(f.sequence, f.frame) for f in valid] == [("08", "000000")]
    assert not caplog.records
    with caplog.at_level(logging.WARNING, logger="scan.runtime.dataset"):
        train = kitti_frames(tmp_path, "train")
    assert [f.sequence for f in train] == ["00"] * 3
    assert len(caplog.records) == 1  # one summary line, not one per sequence
    m = re.search(r"9 of the 10 sequences of split 'train' have no scans .*: ([\d ]+)$", caplog.records[0].getMessage())
    assert m and m.group(1).split() == ["01", "02", "03", "04", "05", "06", "07", "09", "10"]
    # Explicit sequences; "8" means "08"; duplicates collapse.
    assert [f.sequence for f in kitti_frames(tmp_path, sequences=["8", "00", "08"])] == ["00"] * 3 + ["08"]


def test_kitti_frames_nothing_found(tmp_path: Path) -> None:
    _make_tree(tmp_path)
    with pytest.raises(DatasetNotFoundError) as e:
        kitti_frames(tmp_path, "test")
    msg = str(e.value)
    assert str(tmp_path) in msg and "split 'test'" in msg
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, ScanFileError)
    with pytest.raises(DatasetNotFoundError, match=re.escape(f"{tmp_path / 'nowhere'}: does not exist")) as e2:
        kitti_frames(tmp_path / "nowhere", "valid")
    assert "split 'valid'" in str(e2.value)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetNotFoundError, match="has no sequences folder"):
        kitti_frames(tmp_path / "empty")


def test_kitti_frames_require_labels(tmp_path: Path) -> None:
    _make_tree(tmp_path)
    with pytest.raises(ScanFileNotFoundError) as e:
        kitti_frames(tmp_path, require_labels=True)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "sequences/00/labels/000001.label"))
    assert "000001.bin" in msg and "1 of 4 scans lack labels" in msg
    assert len(kitti_frames(tmp_path, "valid", require_labels=True)) == 1


def test_kitti_frames_bad_arguments(tmp_path: Path) -> None:
    _make_tree(tmp_path)
    with pytest.raises(ValueError, match="unknown split 'val'"):
        kitti_frames(tmp_path, "val")
    with pytest.raises(ValueError, match="not both"):
        kitti_frames(tmp_path, "train", sequences=["00"])
    with pytest.raises(TypeError, match="list of names"):
        kitti_frames(tmp_path, sequences="00")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a sequence name"):
        kitti_frames(tmp_path, sequences=["../00"])


def test_frames_sorted_numerically(tmp_path: Path) -> None:
    for name in ("10", "9", "100"):
        write_bin(tmp_path / "sequences" / "00" / "velodyne" / f"{name}.bin", np.zeros((1, 4), np.float32))
    assert [f.frame for f in kitti_frames(tmp_path)] == ["9", "10", "100"]


def test_prediction_path(tmp_path: Path) -> None:
    frame = KittiFrame("08", "000123", tmp_path / "x.bin", None)
    assert prediction_path(tmp_path / "out", frame) == tmp_path / "out/sequences/08/predictions/000123.label"
    assert prediction_path(str(tmp_path), frame) == tmp_path / "sequences/08/predictions/000123.label"


@needs_sample
def test_kitti_frames_real_sample() -> None:
    frames = kitti_frames(SAMPLE_ROOT)
    assert frames == [KittiFrame("00", "000000", SAMPLE_SCAN, SAMPLE_LABEL)]
    assert kitti_frames(SAMPLE_ROOT, "train", require_labels=True) == frames
    assert kitti_frames(SAMPLE_ROOT / "sequences") == frames
