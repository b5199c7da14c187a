"""scan-infer's outputs (runtime/outputs.py) read back by other libraries, --objects, --jobs, --shard,
--sequences, --info and --version."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result

from scan.runtime.cli import main
from scan.runtime.io import read_label, write_bin
from scan.runtime.outputs import encode_pcd, encode_ply, point_table
from scan.runtime.parallel import parse_shard, shard


def run(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def files_under(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def scan_dir(tmp_path: Path, scans: list[np.ndarray]) -> Path:
    src = tmp_path / "scans"
    for i, s in enumerate(scans):
        write_bin(src / f"{i:06d}.bin", s)
    return src


@pytest.fixture(scope="module")
def results(predictor, tiny_scans):
    return [predictor(s) for s in tiny_scans]


def sample_table(n: int = 50, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, 20, (n, 4)).astype(np.float32)
    return point_table(pts, rng.integers(0, 260, n), rng.integers(0, 32768, n), rng.uniform(0, 1, n).astype(np.float32))


def test_ply_read_back_by_plyfile():
    plyfile = pytest.importorskip("plyfile", reason="plyfile not installed: pip install plyfile")
    import io

    table = sample_table()
    ply = plyfile.PlyData.read(io.BytesIO(encode_ply(table)))
    v = ply["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "class", "instance", "confidence"]
    for name in table.dtype.names:
        np.testing.assert_array_equal(v[name], table[name])
    assert v["class"].dtype == np.uint16 and v["x"].dtype == np.float32


def test_pcd_read_back_by_pypcd4(tmp_path):
    pypcd4 = pytest.importorskip("pypcd4", reason="pypcd4 not installed: pip install pypcd4")
    table = sample_table()
    path = tmp_path / "a.pcd"
    path.write_bytes(encode_pcd(table))
    pc = pypcd4.PointCloud.from_path(path)
    assert list(pc.fields) == ["x", "y", "z", "class", "instance", "confidence"]
    assert pc.points == len(table)
    arr = pc.numpy()
    for i, name in enumerate(table.dtype.names):
        np.testing.assert_array_equal(arr[:, i], table[name].astype(arr.dtype))


def test_pcd_header_follows_the_pcl_spec():
    """Hand-worked: the header lines PCL's reader requires, in its order, and packed records."""
    table = sample_table(3)
    data = encode_pcd(table)
    head, body = data.split(b"DATA binary\n")
    lines = head.decode().splitlines()
    assert lines[1:] == ["VERSION 0.7", "FIELDS x y z class instance confidence", "SIZE 4 4 4 2 2 4",
                         "TYPE F F F U U F", "COUNT 1 1 1 1 1 1", "WIDTH 3", "HEIGHT 1",
                         "VIEWPOINT 0 0 0 1 0 0 0", "POINTS 3"]
    assert len(body) == 3 * (4 * 4 + 2 * 2)


def test_cli_output_format_given_twice_is_refused(tmp_path, tiny_scans):
    """A repeated --output-format is a usage error naming both values, before any model is opened
    or anything is written (click alone would keep the last value and drop the first)."""
    src = scan_dir(tmp_path, tiny_scans[:1])
    out = tmp_path / "out"
    r = run(src, "-m", tmp_path / "absent.onnx", "-o", out, "--output-format", "npz", "--output-format", "ply")
    assert r.exit_code == 2, r.output
    assert "--output-format" in r.output and "npz, ply" in r.output and "given 2 times" in r.output
    assert not out.exists()
    assert "given twice, it is refused" in " ".join(run("--help").output.split())


@pytest.mark.parametrize("fmt", ["npz", "ply", "pcd"])
def test_cli_point_formats(tmp_path, exported_small, tiny_scans, results, fmt):
    src = scan_dir(tmp_path, tiny_scans[:2])
    out = tmp_path / "out"
    r = run(src, "-m", exported_small.onnx_path, "-o", out, "--output-format", fmt, "-q")
    assert r.exit_code == 0, r.output
    assert files_under(out) == [f"00000{i}.{fmt}" for i in range(2)]
    for i in range(2):
        path = out / f"00000{i}.{fmt}"
        res, pts = results[i], tiny_scans[i]
        if fmt == "npz":
            got = np.load(path)
            cols = {k: got[k] for k in got.files}
        elif fmt == "ply":
            plyfile = pytest.importorskip("plyfile", reason="plyfile not installed")
            v = plyfile.PlyData.read(str(path))["vertex"]
            cols = {k: v[k] for k in ("x", "y", "z", "class", "instance", "confidence")}
        else:
            pypcd4 = pytest.importorskip("pypcd4", reason="pypcd4 not installed")
            pc = pypcd4.PointCloud.from_path(path)
            cols = {k: pc.numpy((k,))[:, 0] for k in pc.fields}
        np.testing.assert_array_equal(np.stack([cols["x"], cols["y"], cols["z"]], 1), pts[:, :3])
        np.testing.assert_array_equal(cols["class"], res.semantic)
        np.testing.assert_array_equal(cols["instance"], res.instance)
        np.testing.assert_array_equal(cols["confidence"], res.confidence)


def test_cli_objects_json(tmp_path, exported_small, tiny_scans, results):
    src = scan_dir(tmp_path, tiny_scans[:2])
    out = tmp_path / "out"
    r = run(src, "-m", exported_small.onnx_path, "-o", out, "--objects", "-q")
    assert r.exit_code == 0, r.output
    assert files_under(out) == ["000000.json", "000000.label", "000001.json", "000001.label"]
    for i in range(2):
        got = json.loads((out / f"00000{i}.json").read_text())
        want = [o.to_dict() for o in results[i].objects()]
        assert [o["id"] for o in got] == [o["id"] for o in want]
        for g, w in zip(got, want):
            assert g.keys() == w.keys()
            assert ((g["label_id"], g["learning_id"], g["class_name"], g["num_points"])
                    == (w["label_id"], w["learning_id"], w["class_name"], w["num_points"]))
            assert g["centroid"] == pytest.approx(w["centroid"], abs=1e-6)
            assert g["yaw"] == pytest.approx(w["yaw"], abs=1e-6)


def test_jobs_2_writes_the_same_bytes_as_jobs_1(tmp_path, exported_small, tiny_scans):
    src = scan_dir(tmp_path, tiny_scans)
    outs = {}
    for jobs in (1, 2):
        for fmt in ("label", "npz"):
            out = tmp_path / f"out{jobs}_{fmt}"
            r = run(src, "-m", exported_small.onnx_path, "-o", out, "--output-format", fmt, "--objects",
                    "--jobs", jobs, "-q")
            assert r.exit_code == 0, r.output
            assert "3 scans →" in r.stdout
            outs[jobs, fmt] = {f: (out / f).read_bytes() for f in files_under(out)}
    for fmt in ("label", "npz"):
        assert len(outs[1, fmt]) == 6
        assert outs[1, fmt] == outs[2, fmt]


def test_jobs_report_bad_scans_per_scan(tmp_path, exported_small, tiny_scans):
    src = scan_dir(tmp_path, tiny_scans[:2])
    bad = src / "000005.bin"
    bad.write_bytes(b"x" * 17)
    r = run(src, "-m", exported_small.onnx_path, "-o", tmp_path / "out", "--jobs", 2, "-q")
    assert r.exit_code == 1
    assert f"error: {bad}: size 17 bytes" in r.stderr and "1 of 3 scans failed" in r.stderr
    assert files_under(tmp_path / "out") == ["000000.label", "000001.label"]


def test_shard_parsing_and_cover():
    assert parse_shard("0/1") == (0, 1) and parse_shard("3/4") == (3, 4)
    for bad in ("4/4", "-1/4", "1/0", "1", "a/b", "1/2/3"):
        with pytest.raises(ValueError):
            parse_shard(bad)
    items = list(range(11))
    parts = [shard(items, k, 3) for k in range(3)]
    assert sorted(sum(parts, [])) == items and parts[1] == [1, 4, 7, 10]


def test_cli_shards_split_the_scans(tmp_path, exported_small, tiny_scans):
    src = scan_dir(tmp_path, tiny_scans)
    out = tmp_path / "out"
    seen = []
    for k in range(2):
        r = run(src, "-m", exported_small.onnx_path, "-o", out / str(k), "--shard", f"{k}/2", "-q")
        assert r.exit_code == 0, r.output
        seen.append(files_under(out / str(k)))
    assert seen == [["000000.label", "000002.label"], ["000001.label"]]
    r = run(src, "-m", exported_small.onnx_path, "-o", out, "--shard", "2/2")
    assert r.exit_code == 2 and "0 <= K < N" in r.output


def test_sequences_and_missing_sequence_summary(tmp_path, exported_small, tiny_scans):
    root = tmp_path / "kitti"
    write_bin(root / "sequences" / "00" / "velodyne" / "000000.bin", tiny_scans[0])
    write_bin(root / "sequences" / "08" / "velodyne" / "000000.bin", tiny_scans[1])
    out = tmp_path / "pred"
    r = run(root, "--sequences", "8", "-m", exported_small.onnx_path, "-o", out)
    assert r.exit_code == 0, r.output
    assert files_under(out) == ["sequences/08/predictions/000000.label"]
    assert "1 scan →" in r.stdout
    r = run(root, "--split", "train", "-m", exported_small.onnx_path, "-o", out)
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stderr.splitlines() if "sequences" in ln and "no scans" in ln]
    assert len(lines) == 1 and "01 02 03 04 05 06 07 09 10" in lines[0], r.stderr
    r = run(root, "--split", "train", "-m", exported_small.onnx_path, "-o", out, "-q")
    assert r.exit_code == 0 and r.stderr == "", r.stderr
    r = run(root, "--split", "valid", "--sequences", "00", "-m", exported_small.onnx_path, "-o", out)
    assert r.exit_code == 2 and "not in split 'valid'" in r.output
    read_label(out / "sequences" / "00" / "predictions" / "000000.label")


def test_info_and_version(exported_small):
    r = run("--info", exported_small.onnx_path)
    assert r.exit_code == 0, r.output
    assert "graph contract: v3" in r.stdout and "channels: 32" in r.stdout
    # both ids, named: learning_id 1 / label_id 10 (the raw id the objects JSON writes) for car
    assert "learning_id/label_id name): things 1/10 car, 2/11 bicycle" in r.stdout
    assert "stuff 9/40 road" in r.stdout and "19/81 traffic-sign" in r.stdout
    assert "outputs semantic_logits, offsets, heatmap, semantic_argmax, semantic_probability" in r.stdout
    assert 'intensity_range: [0.0, 1.0]' in r.stdout
    r = run("--info", exported_small.onnx_path.parent / "missing.onnx")
    assert r.exit_code == 1 and "no such model file" in r.output
    r = run("--version")
    assert r.exit_code == 0 and re.match(r"scan-infer: scan-lps \S+, onnxruntime \S+, numpy \S+", r.stdout)


def test_ctrl_c_cancels_the_rest_and_leaves_no_partial_file(tmp_path, exported_small, tiny_scans):
    """KeyboardInterrupt in the parent (here raised by the progress callback after the first scan):
    the scans not started are dropped, the workers finish theirs, nothing is half written."""
    from scan.runtime.cli import Job
    from scan.runtime.parallel import RunSettings, run_scans

    src = scan_dir(tmp_path, tiny_scans * 4)
    out = tmp_path / "out"
    jobs = [Job(p, out / (p.stem + ".label")) for p in sorted(src.glob("*.bin"))]

    def interrupt(outcome):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_scans(jobs, RunSettings(model_path=exported_small.onnx_path, output_format="npz"), jobs=2,
                  on_done=interrupt)
    written = files_under(out)
    assert 1 <= len(written) < len(jobs)
    assert all(f.endswith(".npz") for f in written), written  # no temporary file left behind
    for f in written:
        assert set(np.load(out / f).files) == {"x", "y", "z", "class", "instance", "confidence"}
