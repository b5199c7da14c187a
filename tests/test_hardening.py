"""Bad or unusual input that must end in a right result or a named error: model files that ask for
too much memory, decoders given lying sizes, scans the model cannot see, misread layouts, and the
evaluator, renderer and PointCloud2 adapter given what they cannot use."""

from __future__ import annotations

import json
import struct
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from scan.runtime.formats import lzf_decompress, read_pcd, read_ply
from scan.runtime.inputs import OutOfViewError
from scan.runtime.io import ScanFileError, read_bin, read_scan, write_bin, write_label
from scan.runtime.metadata import METADATA_KEY, ModelContractError
from scan.runtime.predictor import Predictor

onnx = pytest.importorskip("onnx", reason="onnx not installed: it edits the model files of these tests")


def edited_model(src: Path, dst: Path, edit) -> Path:
    """A copy of the ONNX file ``src`` whose metadata JSON went through ``edit(meta)`` (in place)."""
    proto = onnx.load(str(src))
    for m in proto.metadata_props:
        if m.key == METADATA_KEY:
            meta = json.loads(m.value)
            edit(meta)
            m.value = json.dumps(meta)
    onnx.save_model(proto, str(dst))
    return dst


# ----- model files: budgets a model cannot lift -------------------------------------------------

@pytest.mark.parametrize("changes, match", [
    ({"voxel_size": [0.001, 0.001, 0.1]}, r"BEV grid of 24,000 x 24,000 = 576,000,000 cells"),
    ({"range_min": [-40000, -40000, -3], "range_max": [40000, 40000, 1.5]}, r"BEV grid of 100,000 x 100,000"),
    ({"voxel_size": [0.2, 0.02, 0.001]}, r"s-voxel grid lines of 4,802 x 4,502"),
    ({"nms_kernel": 1001}, r"nms_kernel must be at most 31"),
])
def test_model_settings_over_the_dense_budgets_are_refused_at_load(exported_small, tmp_path, changes, match):
    def edit(meta):
        meta["config"].update(changes)
        meta.get("postprocess", {}).pop("nms_kernel", None)

    path = edited_model(exported_small.onnx_path, tmp_path / "greedy.onnx", edit)
    with pytest.raises(ModelContractError, match=r"greedy\.onnx: metadata field 'config': .*" + match):
        Predictor(path)


def test_oversized_metadata_entry_is_refused_before_onnxruntime_loads(exported_small, tmp_path, monkeypatch):
    from scan.runtime import session
    from scan.runtime.onnx_weights import metadata_sizes

    path = edited_model(exported_small.onnx_path, tmp_path / "fat.onnx",
                        lambda meta: meta.update(extra="x" * 5_000_000))
    proto = onnx.load(str(path))  # the oracle: the onnx package's reading of the same entries
    assert metadata_sizes(path) == {m.key: len(m.value.encode()) for m in proto.metadata_props}

    def never(*a, **k):
        raise AssertionError("onnxruntime was asked to load the file")

    monkeypatch.setattr(session.ort, "InferenceSession", never)
    with pytest.raises(ModelContractError, match=r"fat\.onnx: metadata entry 'scan_lps' is 5,00\d,\d{3} bytes, more "
                                                 r"than the 4,194,304 .*not loading the file"):
        Predictor(path)


# ----- decoders: sizes checked before allocation -----------------------------------------------

def lying_compressed_pcd(path: Path) -> Path:
    """153 bytes: binary_compressed whose header claims 268,435,455 points (4,294,967,280 bytes)."""
    n = (2**32 - 16) // 16
    head = (f"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
            f"POINTS {n}\nDATA binary_compressed\n").encode()
    body = struct.pack("<II", 153 - len(head) - 8, 2**32 - 16)
    path.write_bytes(head + body + b"\x1f" * (153 - len(head) - 8))
    return path


@pytest.mark.parametrize("decoder", ["python", "c"])
def test_lzf_size_claim_beyond_the_input_is_refused_before_allocation(tmp_path, monkeypatch, decoder):
    if decoder == "python":
        monkeypatch.setitem(sys.modules, "lzf", None)  # import lzf fails: the pure-Python decoder runs
    else:
        pytest.importorskip("lzf", reason="lzf (python-neo-lzf) not installed")
    path = lying_compressed_pcd(tmp_path / "liar.pcd")
    assert path.stat().st_size == 153
    tracemalloc.start()
    try:
        with pytest.raises(ScanFileError, match=r"liar\.pcd: corrupt LZF data: \d+ compressed bytes cannot give the "
                                                r"4,294,967,280 the header says"):
            read_pcd(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, f"{peak} bytes allocated for a 153-byte file"
    with pytest.raises(ScanFileError, match="cannot give"):
        lzf_decompress(b"\x00a", 1000)


# ----- scans the model cannot see --------------------------------------------------------------

def test_scan_in_millimetres_warns_naming_the_cause_and_strict_refuses(exported_small, tiny_scans):
    mm = tiny_scans[0].copy()
    mm[:, :3] *= 1000
    result = Predictor(exported_small.onnx_path, threads=1)(mm, name="mm.bin")
    (warning,) = result.input_warnings
    assert warning.kind == "unseen"
    assert warning.startswith("mm.bin: the model cannot see this scan: 0 of ") and "millimetres" in warning
    assert not result.semantic.any()
    with pytest.raises(OutOfViewError, match=r"mm\.bin: .*millimetres"):
        Predictor(exported_small.onnx_path, threads=1, strict_input=True)(mm, name="mm.bin")
    assert Predictor(exported_small.onnx_path, threads=1)(tiny_scans[0]).input_warnings == ()


def test_nan_intensity_everywhere_warns_and_intensity_none_labels_it(exported_small, tiny_scans):
    scan = tiny_scans[1].copy()
    scan[:, 3] = np.nan
    (warning,) = Predictor(exported_small.onnx_path, threads=1)(scan, name="nan.bin").input_warnings
    assert "NaN intensity" in warning and "--intensity none" in warning
    result = Predictor(exported_small.onnx_path, threads=1, intensity="none")(scan, name="nan.bin")
    assert result.input_warnings == () and np.count_nonzero(result.semantic) > 0.9 * scan.shape[0]


def test_far_points_and_out_of_frame_scans_warn(exported_small, tiny_scans):
    far = tiny_scans[2].copy()
    far[:, :3] = 1e30
    (warning,) = Predictor(exported_small.onnx_path, threads=1)(far, name="far.bin").input_warnings
    assert "outside the model's range" in warning and "in metres?" in warning


def test_scan_infer_counts_unseen_scans_and_strict_input_fails_them(tmp_path, exported_small, tiny_scans):
    from scan.runtime.cli import main

    mm = tiny_scans[0].copy()
    mm[:, :3] *= 1000
    write_bin(tmp_path / "in" / "000000.bin", mm)
    write_bin(tmp_path / "in" / "000001.bin", tiny_scans[1])
    args = [str(tmp_path / "in"), "-m", str(exported_small.onnx_path), "-o", str(tmp_path / "out"), "-q"]
    r = CliRunner().invoke(main, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "2 scans → " in r.stdout and "; 1 the model cannot see (points out of its range)" in r.stdout
    assert f"warning: {tmp_path / 'in' / '000000.bin'}: the model cannot see this scan" in r.stderr
    r = CliRunner().invoke(main, args + ["--strict-input"], catch_exceptions=False)
    assert r.exit_code == 1 and "1 of 2 scans failed" in r.stderr and "millimetres" in r.stderr


# ----- layouts a reader could misread ----------------------------------------------------------

def test_five_column_file_with_fractional_columns_named_bin_is_refused(tmp_path, tiny_scans):
    s = tiny_scans[0][: tiny_scans[0].shape[0] // 4 * 4]
    five = np.concatenate([s, np.random.default_rng(4).uniform(0, 0.1, (s.shape[0], 1)).astype(np.float32)], 1)
    path = write_bin(tmp_path / "000000.bin", five, columns=5)
    assert path.stat().st_size % 16 == 0
    with pytest.raises(ScanFileError, match=r"000000\.bin: this looks like a float32 x 5 file"):
        read_bin(path)
    np.testing.assert_array_equal(read_scan(path, "nuscenes"), s)
    np.testing.assert_array_equal(read_bin(write_bin(tmp_path / "four.bin", s)), s)


def ply_bytes(fmt: str, points: np.ndarray, *, count: int | None = None) -> bytes:
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {points.shape[0] if count is None else count}\n"
            "property float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n")
    return head.encode() + points.astype("<f4").tobytes()


def test_ply_whose_format_line_lies_about_the_byte_order(tmp_path, tiny_scans):
    path = tmp_path / "swapped.ply"
    path.write_bytes(ply_bytes("binary_big_endian", tiny_scans[0]))  # little-endian data
    with pytest.raises(ScanFileError, match=r"swapped\.ply: PLY says binary_big_endian, but .* read as "
                                            r"binary_little_endian they are plausible"):
        read_ply(path)
    path.write_bytes(ply_bytes("binary_little_endian", tiny_scans[0]))
    np.testing.assert_array_equal(read_ply(path), tiny_scans[0])


@pytest.mark.parametrize("header, match", [
    (b"element vertex -5\n", r"'element vertex -5': a negative count"),
    (b"element face -1\nproperty int a\nelement vertex 1\n", r"'element face -1': a negative count"),
    (b"element vertex 1\nproperty\n", r"PLY line 'property': expected 'property TYPE NAME'"),
    (b"element vertex 1\nproperty float x\n", r"property 'x' is declared twice"),
])
def test_bad_ply_headers_are_named(tmp_path, header, match):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\n" + header +
                     b"property float x\nproperty float y\nproperty float z\nproperty float intensity\nend_header\n" +
                     b"\0" * 64)
    with pytest.raises(ScanFileError, match=match) as e:
        read_ply(path)
    assert str(e.value).startswith(f"{path}: ")


PCD_HEAD = "VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"


@pytest.mark.parametrize("extra, match", [
    ("COUNT 1 1 1 1\nWIDTH 10\nHEIGHT 1\nPOINTS 5\n", r"POINTS 5, but WIDTH 10 x HEIGHT 1 = 10"),
    ("COUNT 1 1 1 999999999991\nPOINTS 1\n", r"a point of 3,999,999,999,976 bytes .*more than the whole file"),
])
def test_bad_pcd_headers_are_named(tmp_path, extra, match):
    path = tmp_path / "bad.pcd"
    path.write_bytes((PCD_HEAD + extra + "DATA binary\n").encode() + b"\0" * 160)
    with pytest.raises(ScanFileError, match=match):
        read_pcd(path)


@pytest.mark.parametrize("count", ["0", "-3"])
def test_pcd_count_0_or_negative_reads_one_value(tmp_path, count):
    path = tmp_path / "c.pcd"
    path.write_bytes((PCD_HEAD + f"COUNT 1 1 1 {count}\nPOINTS 2\nDATA ascii\n1 2 3 0.5\n4 5 6 0.25\n").encode())
    np.testing.assert_array_equal(read_pcd(path), [[1, 2, 3, 0.5], [4, 5, 6, 0.25]])


# ----- the PointCloud2 adapter, the renderer and the evaluator ----------------------------------

@pytest.mark.parametrize("data, match", [([1, 2, 300, 4] * 3, "data is a list that is not bytes"),
                                         ("abcdefghijkl", "data is a str, expected bytes")])
def test_pointcloud2_data_that_are_not_bytes_are_value_errors(data, match):
    from scan.runtime.pointcloud2 import PointField, from_pointcloud2

    fields = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7)]
    with pytest.raises(ValueError, match=r"^cloud: " + match):
        from_pointcloud2(data, fields, point_step=12, width=1, source="cloud", allow_no_intensity=True)
    assert from_pointcloud2([0] * 12, fields, point_step=12, width=1, allow_no_intensity=True).tolist() == [[0] * 4]


def test_scan_render_reads_a_pcd_as_its_points(tmp_path, tiny_scans):
    """The picture of a .pcd is that of its points (read from a .bin, drawn under the .pcd's name)."""
    pytest.importorskip("PIL", reason="Pillow not installed: pip install 'scan-lps[viz]'")
    from scan.runtime.viz.cli import main as render_main
    from scan.runtime.viz.scene import write_picture
    from scan.runtime.viz.scene import Scene, labels_view

    pts = tiny_scans[0]
    pcd = tmp_path / "s.pcd"
    pcd.write_bytes((PCD_HEAD + f"COUNT 1 1 1 1\nPOINTS {len(pts)}\nDATA binary\n").encode()
                    + pts.astype("<f4").tobytes())
    labels = write_label(tmp_path / "s.label", np.full(len(pts), 40, np.uint32))
    r = CliRunner().invoke(render_main, [str(pcd), "--pred", str(labels), "-o", str(tmp_path / "pcd.png"), "-q"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    expected = read_bin(write_bin(tmp_path / "s.bin", pts))[:, :3]
    scene = Scene(expected, None, labels_view(labels, len(pts), "prediction"), dataset="semantickitti", name=str(pcd))
    write_picture(scene, tmp_path / "oracle.png")
    assert (tmp_path / "pcd.png").read_bytes() == (tmp_path / "oracle.png").read_bytes()


def test_scan_eval_refuses_invalid_class_ids_naming_the_file(tmp_path, tiny_scans):
    from scan.eval_cli import main as eval_main
    from scan.evaluate import evaluate_kitti

    root, pred = tmp_path / "kitti", tmp_path / "pred"
    n = 50
    write_bin(root / "sequences" / "08" / "velodyne" / "000000.bin", tiny_scans[0][:n])
    write_label(root / "sequences" / "08" / "labels" / "000000.label", np.full(n, 40, np.uint32))
    bad = write_label(pred / "sequences" / "08" / "predictions" / "000000.label", np.full(n, 0xFFFFFFFF, np.uint32))
    with pytest.raises(ScanFileError, match=r"000000\.label: 50 of 50 predicted labels have class ids that are not "
                                            r"SemanticKITTI raw ids \(65535\)"):
        evaluate_kitti(root, pred, "valid")
    r = CliRunner().invoke(eval_main, ["--data", str(root), "--predictions", str(pred), "-q"])
    assert r.exit_code == 1 and str(bad) in r.output and "Traceback" not in r.output, r.output
    write_label(bad, np.full(n, 40, np.uint32))
    assert evaluate_kitti(root, pred, "valid")["miou"] > 0
