"""scan-bench: the JSON it writes, what it times (the Predictor), its helpers.

Timings are never asserted; only that they exist, are finite and positive, and agree with each
other where they must (end-to-end spans pre + graph + post of the same run).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from scan.export.bench import main
from scan.export.bench_timing import SPIN_IDLE_S, Variant, predictor_variant, replicate_scan, time_stages
from scan.runtime.config import ScanConfig
from scan.runtime.io import write_bin
from scan.runtime.preprocess import compiled_available, preprocess, resolve_backend
from scan.runtime.session import session_options

TOP_LEVEL = ("end_to_end_ms", "preprocess_ms", "graph_ms", "postprocess_ms", "torch_eager_ms",
             "speedup_vs_torch", "prepost_fraction", "peak_rss_mb")
STAGES = ("preprocess", "graph", "postprocess", "end_to_end")


def _run_bench_report(tmp_path: Path, scan: np.ndarray, model: Path, *extra: str) -> tuple[dict[str, Any], str]:
    """Run scan-bench in-process on ``scan``; return its JSON and its printed report."""
    scan_path = write_bin(tmp_path / "scan.bin", scan)
    out = tmp_path / "bench.json"
    args = [str(scan_path), "-m", str(model), "--json", str(out), "--warmup", "0",
            "--scaling-repeats", "1", *extra]
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "headline @" in res.output and f"wrote {out}" in res.output
    return json.loads(out.read_text()), res.output


def _run_bench(tmp_path: Path, scan: np.ndarray, model: Path, *extra: str) -> dict[str, Any]:
    """Run scan-bench in-process on ``scan`` and return its JSON."""
    return _run_bench_report(tmp_path, scan, model, *extra)[0]


def _positive(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _check_stats(s: dict[str, float], n: int) -> None:
    assert s["n"] == n
    assert all(_positive(s[k]) for k in ("median", "min", "p10", "p90", "max"))
    assert s["min"] <= s["p10"] <= s["p25"] <= s["median"] <= s["p75"] <= s["p90"] <= s["max"]


def test_bench_json(tmp_path: Path, exported_small: Any, tiny_scans: list[np.ndarray]) -> None:
    scan = tiny_scans[0]
    repeats = 2
    doc, report = _run_bench_report(tmp_path, scan, exported_small.onnx_path, "--threads", "1,2",
                                    "--repeats", str(repeats), "--no-torch")
    from helpers import SESSION_CONFIG_CHANGES

    config = ScanConfig.small().replace(**SESSION_CONFIG_CHANGES)
    assert doc["model"]["config"] == config.to_dict()
    for key in TOP_LEVEL:
        assert key in doc
        if key in ("torch_eager_ms", "speedup_vs_torch"):
            assert doc[key] is None  # --no-torch
            assert doc["speedup_vs_torch_per_repeat"] is None
        else:
            assert _positive(doc[key]), (key, doc[key])
    assert doc["threads"] == 2 and doc["settings"]["threads"] == [1, 2]
    # By default both sides spin as their libraries do, with a pause before every timed run.
    assert doc["settings"]["wait"] == "spin" and doc["settings"]["idle_s"] == SPIN_IDLE_S
    assert "Predictor" in doc["formulation"]["onnx"]

    # Per thread count: stats ordered, end-to-end spans pre + graph + post of the same run.
    # With both pre-processing paths installed, the other one runs beside the headline's at 2 threads.
    pp = doc["pre_processing"]
    assert pp["ran"] == resolve_backend("auto")
    other = {"numpy": "compiled", "compiled": "numpy"}[pp["ran"]] if compiled_available() else None
    assert pp["compared"] == other
    for t in ("1", "2"):
        rec = doc["by_threads"][t]
        assert set(rec) == ({"onnxruntime"} if t == "1" or other is None else {"onnxruntime", f"onnxruntime-{other}"})
        for st in rec.values():
            for stage in STAGES:
                _check_stats(st[stage], repeats)
            parts = [st[s] for s in ("preprocess", "graph", "postprocess")]
            assert st["end_to_end"]["min"] >= sum(p["min"] for p in parts) * (1 - 1e-9)
            assert st["end_to_end"]["max"] <= sum(p["max"] for p in parts) * (1 + 1e-9)
    assert 0 < doc["prepost_fraction"] < 1
    if other is not None:
        for path in ("numpy", "compiled"):
            assert _positive(pp[path]["preprocess_ms"]) and 0 < pp[path]["prepost_fraction"] < 1
            assert _positive(pp[path]["peak_rss_mb"])
        assert pp["speedup"] == pytest.approx(pp["numpy"]["preprocess_ms"] / pp["compiled"]["preprocess_ms"])
        assert f"pre-processing on {doc['machine']['cpu']}" in report

    # The scan's sizes, against the pre-processing run here.
    prep = preprocess(scan, config)
    assert doc["scan"]["voxels"] == [v.shape[0] for v in prep.voxel_coords]
    assert doc["scan"]["in_range"] == prep.in_range.shape[0]

    # Scaling: 1x, 2x, 4x the points, more voxels each time.
    sc = doc["scaling"]
    assert [r["factor"] for r in sc["rows"]] == [1, 2, 4]
    assert [r["points"] for r in sc["rows"]] == [scan.shape[0] * k for k in (1, 2, 4)]
    vox = [r["voxels_s"] for r in sc["rows"]]
    assert vox[0] == prep.voxel_coords[0].shape[0] and vox[0] < vox[1] < vox[2]
    for r in sc["rows"]:
        assert _positive(r["graph_ms"]) and _positive(r["end_to_end_ms"])
    assert sc["rows"][0]["graph_ratio"] == 1.0

    assert doc["peak_rss"]["source"].startswith("VmHWM")
    m = doc["machine"]
    assert m["cpu_count"] >= 1 and m["onnxruntime"] and m["numpy"]
    assert "peak RSS of scan-infer" in report


def test_bench_torch_comparison(tmp_path: Path, exported_small: Any, tiny_scans: list[np.ndarray]) -> None:
    # One thread only: on a loaded machine torch's spinning OpenMP barriers (torch is already
    # imported by the fixture, so OMP_WAIT_POLICY cannot apply) make 2-thread forwards take seconds.
    doc = _run_bench(tmp_path, tiny_scans[1], exported_small.onnx_path, "--threads", "1", "--repeats", "1",
                     "--passive")
    assert doc["threads"] == 1 and set(doc["by_threads"]) == {"1"}
    assert doc["settings"]["wait"] == "passive" and doc["settings"]["idle_s"] == 0
    assert "without idle spinning" in doc["settings"]["timing"]
    rec = doc["by_threads"]["1"]
    assert set(rec) - {"onnxruntime-numpy", "onnxruntime-compiled"} == {
        "onnxruntime", "torch", "speedup_vs_torch", "graph_speedup_vs_torch", "speedup_per_repeat"}
    per = rec["speedup_per_repeat"]
    assert per["n"] == rec["torch"]["end_to_end"]["n"] and per["min"] <= per["median"] <= per["max"]
    # Every per-repeat ratio lies within the extremes of the two sides' times.
    assert per["max"] <= rec["torch"]["end_to_end"]["max"] / rec["onnxruntime"]["end_to_end"]["min"] + 1e-9
    assert per["min"] >= rec["torch"]["end_to_end"]["min"] / rec["onnxruntime"]["end_to_end"]["max"] - 1e-9
    for stage in STAGES:
        _check_stats(rec["torch"][stage], 1)
    assert _positive(doc["torch_eager_ms"]) and doc["torch_forward_ms"] < doc["torch_eager_ms"]
    assert "random-init" in doc["formulation"]["torch_weights"]
    assert "eager" in doc["formulation"]["torch"] and "per kernel offset" in doc["formulation"]["torch"]
    assert "batched MatMul" in doc["formulation"]["onnx"]


def test_session_options_spin_only_when_asked() -> None:
    passive = session_options(2, spin=False)
    assert passive.intra_op_num_threads == 2 and passive.inter_op_num_threads == 1
    for key in ("session.intra_op.allow_spinning", "session.inter_op.allow_spinning"):
        assert passive.get_session_config_entry(key) == "0"
        # Spinning is onnxruntime's default, the Predictor's setting: no entry at all.
        with pytest.raises(RuntimeError, match="does not have configuration"):
            session_options(2).get_session_config_entry(key)


def test_time_stages_idles_outside_the_timed_stages(tiny_scans: list[np.ndarray]) -> None:
    """The pause before each run is slept, not timed: wall time grows by it, stage times do not."""
    import time

    def instant(points: np.ndarray) -> dict[str, float]:
        return {"preprocess": 0.5, "graph": 1.0, "postprocess": 0.25}

    variants = [Variant("a", 1, instant), Variant("b", 2, instant)]
    idle, repeats = 0.05, 2
    t0 = time.perf_counter()
    out = time_stages(tiny_scans[0], variants, repeats=repeats, warmup=1, idle_s=idle)
    wall = time.perf_counter() - t0
    # One pause before each variant of each repeat, warm-up included.
    assert wall >= (repeats + 1) * len(variants) * idle
    for rec in out.values():
        assert rec["graph"] == [1.0, 1.0] and rec["end_to_end"] == [1.75, 1.75]


def test_the_onnxruntime_side_is_the_predictor(predictor: Any, tiny_scans: list[np.ndarray]) -> None:
    """The timed onnxruntime run is ``predictor(points)``, its stages the Predictor's own timings."""
    calls: list[int] = []

    class Recording:
        def __call__(self, points: np.ndarray) -> Any:
            calls.append(points.shape[0])
            return predictor(points)

    out = time_stages(tiny_scans[0], [predictor_variant(Recording(), 2)], repeats=2, warmup=1)
    assert calls == [tiny_scans[0].shape[0]] * 3
    rec = out["onnxruntime@2"]
    assert all(len(v) == 2 for v in rec.values())
    for i in range(2):
        assert rec["end_to_end"][i] == pytest.approx(rec["preprocess"][i] + rec["graph"][i] + rec["postprocess"][i])


def test_bench_rejects_bad_inputs(tmp_path: Path) -> None:
    not_onnx = tmp_path / "model.onnx"
    not_onnx.write_bytes(b"not an onnx file")
    bad_scan = tmp_path / "bad.bin"
    bad_scan.write_bytes(b"\0" * 10)  # not a whole number of 16-byte points
    res = CliRunner().invoke(main, [str(bad_scan), "-m", str(not_onnx), "--no-torch", "-q"])
    assert res.exit_code != 0 and "bad.bin" in res.output
    good = write_bin(tmp_path / "ok.bin", np.zeros((4, 4), np.float32))
    res = CliRunner().invoke(main, [str(good), "-m", str(not_onnx), "--no-torch", "-q"])
    assert res.exit_code != 0 and "model.onnx" in res.output and "cannot load" in res.output
    res = CliRunner().invoke(main, [str(good), "-m", str(not_onnx), "--config", "small"])
    assert res.exit_code != 0 and "not both" in res.output
    res = CliRunner().invoke(main, [str(good), "-m", str(not_onnx), "--threads", "0,2"])
    assert res.exit_code != 0 and "thread" in res.output
    res = CliRunner().invoke(main, [str(good), "-m", str(tmp_path / "missing.onnx")])
    assert res.exit_code != 0 and "missing.onnx" in res.output


def test_bench_reads_scans_through_the_reader_table(tmp_path: Path, exported_small: Any,
                                                   tiny_scans: list[np.ndarray], write_every_format: Any) -> None:
    """scan-bench reads every format by its name (a nuScenes x__LIDAR_TOP__1.pcd.bin too) or by
    --format, and refuses a .pcd forced as raw float32."""
    import click

    from scan.export.bench import _points

    pts = tiny_scans[0][:, :4]
    files = write_every_format(pts, tmp_path / "scans", stem="x__LIDAR_TOP__1")
    for name, path in files.items():
        np.testing.assert_array_equal(_points(path), pts, err_msg=name)
    with pytest.raises(click.ClickException, match="starts with a PCD header"):
        _points(files["pcd"], "kitti")
    odd = tmp_path / "scan.dat"  # a name no format claims: --format says it, the memory child gets a .bin
    odd.write_bytes(files["npy"].read_bytes())
    out = tmp_path / "b.json"
    res = CliRunner().invoke(main, [str(odd), "--format", "npy", "-m", str(exported_small.onnx_path), "--no-torch",
                                    "--repeats", "1", "--warmup", "0", "--threads", "1", "--scaling-repeats", "1",
                                    "-o", str(out), "-q"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["scan"]["path"] == str(odd) and doc["scan"]["points"] == pts.shape[0]
    assert doc["peak_rss_mb"] > 0


def test_replicate_scan_rotates_copies_about_z() -> None:
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(-40, 40, (500, 3)), rng.uniform(0, 1, (500, 1))], axis=1).astype(np.float32)
    out = replicate_scan(pts, 4, jitter_m=0.03, seed=1)
    assert out.shape == (2000, 4) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:500], pts)  # copy 0 untouched
    x, y = pts[:, 0], pts[:, 1]
    expected = {1: (-y, x), 2: (-x, -y), 3: (y, -x)}  # rotations by 90°, 180°, 270°
    for k, (ex, ey) in expected.items():
        copy = out[500 * k: 500 * (k + 1)]
        dev = np.abs(np.stack([copy[:, 0] - ex, copy[:, 1] - ey, copy[:, 2] - pts[:, 2]]))
        assert 0 < dev.max() < 0.03 * 6  # jittered by a few cm, never more
        np.testing.assert_array_equal(copy[:, 3], pts[:, 3])
    assert len(np.unique(out[:, :3], axis=0)) == 2000
    with pytest.raises(ValueError):
        replicate_scan(pts, 0)


@pytest.mark.slow
def test_bench_exports_a_preset(tmp_path: Path, tiny_scans: list[np.ndarray]) -> None:
    scan_path = write_bin(tmp_path / "scan.bin", tiny_scans[2])
    out = tmp_path / "bench.json"
    res = CliRunner().invoke(main, [str(scan_path), "--config", "small", "--threads", "1", "--repeats", "1",
                                    "--warmup", "0", "--scaling-repeats", "1", "--json", str(out)],
                            catch_exceptions=False)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["model"]["exported_preset"] == "small"
    assert doc["formulation"]["torch_weights"].startswith("the same model")
    assert _positive(doc["torch_eager_ms"]) and _positive(doc["speedup_vs_torch"])


def test_bench_track_times_the_tracker_beside_the_stages(tmp_path: Path, exported_small: Any,
                                                         tiny_scans: list[np.ndarray]) -> None:
    seq = tmp_path / "sequences" / "00"
    for k in range(3):
        write_bin(seq / "velodyne" / f"{k:06d}.bin", tiny_scans[0])
    (seq / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3)
    out = tmp_path / "drive.json"
    res = CliRunner().invoke(main, [str(seq), "--track", "-m", str(exported_small.onnx_path), "--threads", "1",
                                    "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "3 scans of" in res.output and "world frame" in res.output and "of the end-to-end time" in res.output
    doc = json.loads(out.read_text())
    assert doc["frames"] == 3 and doc["poses"] is True
    for k in ("preprocess", "graph", "postprocess", "tracking", "end_to_end"):
        assert len(doc["samples_ms"][k]) == 3 and all(_positive(v) for v in doc["samples_ms"][k])
    for a, b, c, t, e in zip(*(doc["samples_ms"][k] for k in ("preprocess", "graph", "postprocess", "tracking",
                                                              "end_to_end"))):
        assert a + b + c + t <= e * 1.001  # the stages lie inside the end-to-end span
    assert 0 < doc["tracking_share"] < 1
    bad = CliRunner().invoke(main, [str(seq / "velodyne" / "000000.bin"), "--track", "-m",
                                    str(exported_small.onnx_path)])
    assert bad.exit_code == 2 and "sequence folder" in bad.output
