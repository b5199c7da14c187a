"""scan-bench: the JSON it writes, its per-layer attribution and FLOP counts, its helpers.

Timings are never asserted; only that they exist, are finite and positive, and agree with each
other where they must (end-to-end = pre + graph + post per repeat, ratios = quotients).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from scan.export.bench import (
    SPIN_IDLE_S,
    Variant,
    _original_node_name,
    conv_layers,
    main,
    make_session,
    matmul_flop,
    parse_profile,
    replicate_scan,
    session_options,
    time_stages,
)
from scan.runtime.config import ScanConfig
from scan.runtime.contract import OFFSETS_2D, OFFSETS_3D
from scan.runtime.io import write_bin
from scan.runtime.preprocess import preprocess

TOP_LEVEL = ("end_to_end_ms", "preprocess_ms", "graph_ms", "postprocess_ms", "torch_eager_ms",
             "speedup_vs_torch", "sgemm_gflops", "conv_useful_gflops", "conv_efficiency",
             "prepost_fraction", "peak_rss_mb")
STAGES = ("preprocess", "graph", "postprocess", "end_to_end")


def _run_bench_report(tmp_path: Path, scan: np.ndarray, model: Path, *extra: str) -> tuple[dict[str, Any], str]:
    """Run scan-bench in-process on ``scan``; return its JSON and its printed report."""
    scan_path = write_bin(tmp_path / "scan.bin", scan)
    out = tmp_path / "bench.json"
    args = [str(scan_path), "-m", str(model), "--json", str(out), "--warmup", "0",
            "--scaling-repeats", "1", "--profile-runs", "1", *extra]
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "SubMConv layer" in res.output and f"wrote {out}" in res.output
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
    assert s["iqr"] == pytest.approx(s["p75"] - s["p25"])


def _submconv_names(model: Any) -> list[str]:
    """Module paths of the SubMConv layers in the inference graph (the MSS head is training-only)."""
    from scan.model import SubMConv

    return [n for n, m in model.named_modules() if isinstance(m, SubMConv) and not n.startswith("mss_")]


def _brute_force_pairs(coords: np.ndarray, offsets: list[tuple[int, ...]]) -> int:
    """Existing (site, site + offset) pairs, centre included, by a set lookup per site and offset."""
    occupied = {tuple(int(v) for v in c) for c in coords}
    count = 0
    for c in occupied:
        for d in offsets:
            n = (c[0],) + tuple(c[1 + i] + d[i] for i in range(len(d)))
            count += n in occupied
    return count


def test_bench_json_layers_and_flops(tmp_path: Path, exported_small: Any, tiny_scans: list[np.ndarray]) -> None:
    scan = tiny_scans[0]
    repeats = 2
    doc, report = _run_bench_report(tmp_path, scan, exported_small.onnx_path, "--threads", "1,2",
                                    "--repeats", str(repeats), "--no-torch")
    config = ScanConfig.small()
    assert doc["model"]["config"] == config.to_dict()
    for key in TOP_LEVEL:
        assert key in doc
        if key in ("torch_eager_ms", "speedup_vs_torch"):
            assert doc[key] is None  # --no-torch
            assert doc["speedup_vs_torch_per_repeat"] is None
        else:
            assert _positive(doc[key]), (key, doc[key])
    assert doc["threads"] == 2 and doc["settings"]["threads"] == [1, 2]
    # By default both sides spin as their libraries do, with a pause before every timed stage.
    assert doc["settings"]["wait"] == "spin" and doc["settings"]["idle_s"] == SPIN_IDLE_S

    # Per thread count: stats ordered, end-to-end = pre + graph + post of the same repeat.
    for t in ("1", "2"):
        rec = doc["by_threads"][t]
        assert set(rec) == {"onnxruntime"}
        st = rec["onnxruntime"]
        for stage in STAGES:
            _check_stats(st[stage], repeats)
        parts = [st[s] for s in ("preprocess", "graph", "postprocess")]
        assert st["end_to_end"]["min"] >= sum(p["min"] for p in parts) * (1 - 1e-9)
        assert st["end_to_end"]["max"] <= sum(p["max"] for p in parts) * (1 + 1e-9)
    head = doc["by_threads"]["2"]["onnxruntime"]
    assert doc["graph_ms"] == head["graph"]["median"] and doc["end_to_end_ms"] == head["end_to_end"]["median"]
    assert doc["prepost_fraction"] == pytest.approx(
        (doc["preprocess_ms"] + doc["postprocess_ms"]) / doc["end_to_end_ms"])
    assert 0 < doc["prepost_fraction"] < 1

    # sgemm: the better shape at 2 threads; efficiency = conv / sgemm.
    assert set(doc["sgemm"]) == {"1", "2"}
    assert doc["sgemm_gflops"] == max(d["gflops"] for d in doc["sgemm"]["2"].values())
    assert all(d["gflops_best"] >= d["gflops"] > 0 for t in doc["sgemm"].values() for d in t.values())
    assert doc["conv_efficiency"] == pytest.approx(doc["conv_useful_gflops"] / doc["sgemm_gflops"])

    # Per-layer table: every SubMConv of the torch model, each with profiled nodes.
    prof = doc["profile"]
    names = _submconv_names(exported_small.model)
    assert len(names) == 4 * config.ssc_per_block + config.bev_ssc_layers
    assert [r["layer"] for r in prof["layers"]] == names == [c.name for c in conv_layers(config)]
    for r in prof["layers"]:
        assert r["nodes"] > 0 and _positive(r["ms"]) and _positive(r["useful_gflops"])
        assert r["useful_gflops"] == pytest.approx(r["useful_flop"] / (r["ms"] * 1e6))
    assert prof["conv_useful_flop"] == sum(r["useful_flop"] for r in prof["layers"])
    assert doc["conv_useful_gflops"] == pytest.approx(prof["conv_useful_flop"] / (prof["conv_ms"] * 1e6))
    assert sum(r["ms"] for r in prof["op_types"]) == pytest.approx(prof["node_total_ms"])
    assert prof["conv_ms"] <= prof["node_total_ms"]
    # The graph's matrix products hold at least the convolutions' useful work (plus chunk padding,
    # per-point layers and attention); the floor is those FLOP at the sgemm rate.
    assert prof["matmul_flop"] > prof["conv_useful_flop"] > 0
    assert doc["matmul_gflop"] == prof["matmul_flop"] / 1e9
    assert doc["matmul_ms_at_sgemm"] == pytest.approx(prof["matmul_flop"] / (doc["sgemm_gflops"] * 1e6))
    assert "matrix products in the graph" in report
    assert {"Gather", "MatMul", "ReduceSum"} <= {r["op_type"] for r in prof["op_types"]}

    # Useful FLOP of a layer = 2 C_in C_out (existing pairs, centre included), counted by brute force.
    prep = preprocess(scan, config)
    c = config.channels
    rows = {r["layer"]: r for r in prof["layers"]}
    first = rows["blocks.0.ssc.0.conv"]
    assert first["sites"] == prep.voxel_coords[0].shape[0]
    assert first["useful_flop"] == 2 * c * c * _brute_force_pairs(prep.voxel_coords[0], list(OFFSETS_3D))
    bev = rows["bev_ssc.0.conv"]
    assert bev["useful_flop"] == 2 * c * c * _brute_force_pairs(prep.bev_coords, list(OFFSETS_2D))
    assert doc["scan"]["voxels"] == [v.shape[0] for v in prep.voxel_coords]

    # Scaling: 1x, 2x, 4x the points, ratios relative to 1x.
    sc = doc["scaling"]
    assert [r["factor"] for r in sc["rows"]] == [1, 2, 4]
    assert [r["points"] for r in sc["rows"]] == [scan.shape[0] * k for k in (1, 2, 4)]
    vox = [r["voxels_s"] for r in sc["rows"]]
    assert vox[0] == prep.voxel_coords[0].shape[0] and vox[0] < vox[1] < vox[2]
    for r in sc["rows"]:
        assert _positive(r["graph_ms"]) and _positive(r["end_to_end_ms"])
        assert r["graph_ratio"] == pytest.approx(r["graph_ms"] / sc["rows"][0]["graph_ms"])
    assert sc["ratio_4x_graph"] == sc["rows"][-1]["graph_ratio"]

    assert doc["peak_rss"]["source"].startswith("VmHWM")
    m = doc["machine"]
    assert m["cpu_count"] >= 1 and m["onnxruntime"] and m["numpy"]


def test_bench_torch_comparison(tmp_path: Path, exported_small: Any, tiny_scans: list[np.ndarray]) -> None:
    # One thread only: on a loaded machine torch's spinning OpenMP barriers (torch is already
    # imported by the fixture, so OMP_WAIT_POLICY cannot apply) make 2-thread forwards take seconds.
    doc = _run_bench(tmp_path, tiny_scans[1], exported_small.onnx_path, "--threads", "1", "--repeats", "1",
                     "--passive")
    assert doc["threads"] == 1 and set(doc["by_threads"]) == {"1"}
    assert doc["settings"]["wait"] == "passive" and doc["settings"]["idle_s"] == 0
    assert "without idle spinning" in doc["settings"]["timing"]
    rec = doc["by_threads"]["1"]
    assert set(rec) == {"onnxruntime", "torch", "speedup_vs_torch", "graph_speedup_vs_torch", "speedup_per_repeat"}
    per = rec["speedup_per_repeat"]
    assert per["n"] == rec["torch"]["end_to_end"]["n"] and per["min"] <= per["median"] <= per["max"]
    # Every per-repeat ratio lies within the extremes of the two sides' times.
    assert per["max"] <= rec["torch"]["end_to_end"]["max"] / rec["onnxruntime"]["end_to_end"]["min"] + 1e-9
    assert per["min"] >= rec["torch"]["end_to_end"]["min"] / rec["onnxruntime"]["end_to_end"]["max"] - 1e-9
    for stage in STAGES:
        _check_stats(rec["torch"][stage], 1)
    # The same numpy pre-processing feeds both sides within a repeat.
    assert rec["torch"]["preprocess"] == rec["onnxruntime"]["preprocess"]
    assert _positive(doc["torch_eager_ms"]) and doc["torch_forward_ms"] < doc["torch_eager_ms"]
    assert doc["speedup_vs_torch"] == pytest.approx(doc["torch_eager_ms"] / doc["end_to_end_ms"])
    assert doc["speedup_vs_torch_per_repeat"] == rec["speedup_per_repeat"]["median"]
    assert "random-init" in doc["formulation"]["torch_weights"]
    assert "eager" in doc["formulation"]["torch"] and "per kernel offset" in doc["formulation"]["torch"]
    assert "batched MatMul" in doc["formulation"]["onnx"]


def test_matmul_flop_reads_k_from_the_first_input() -> None:
    assert matmul_flop("MatMul", [[5, 7]], [[5, 3]]) == 2 * 5 * 3 * 7
    assert matmul_flop("MatMul", [[1, 10, 4]], [[8, 10, 6]]) == 2 * 8 * 10 * 6 * 4  # broadcast A
    # A transposed (FusedMatMul transA): [8, K=100, M=44] -> [8, 44, 16].
    assert matmul_flop("FusedMatMul", [[8, 100, 44], [8, 100, 16]], [[8, 44, 16]]) == 2 * 8 * 44 * 16 * 100
    assert matmul_flop("Gemm", [[6, 6], [6]], [[6, 2]]) == 2 * 6 * 2 * 6  # square A: either reading
    assert matmul_flop("FusedGemm", [[9, 3]], [[9, 4]]) == 2 * 9 * 4 * 3
    assert matmul_flop("Add", [[5, 7], [5, 7]], [[5, 7]]) == 0
    assert matmul_flop("MatMul", [], [[5, 3]]) == 0


def test_matmul_flop_of_a_profiled_graph_equals_a_hand_count(tmp_path: Path) -> None:
    """Shapes from a real onnxruntime profile: MatMul by an initializer, Gemm with transA, batched MatMul."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((6, 5)).astype(np.float32), "W")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "W"], ["a"]),  # [40, 6] @ [6, 5]
         helper.make_node("Gemm", ["a", "b"], ["c"], transA=1),  # [40, 5]^T @ [40, 3] -> [5, 3]
         helper.make_node("MatMul", ["p", "q"], ["d"])],  # [4, 7, 2] @ [4, 2, 9]
        "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 6]),
              helper.make_tensor_value_info("b", TensorProto.FLOAT, [None, 3]),
              helper.make_tensor_value_info("p", TensorProto.FLOAT, [4, 7, 2]),
              helper.make_tensor_value_info("q", TensorProto.FLOAT, [4, 2, 9])],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, None),
         helper.make_tensor_value_info("d", TensorProto.FLOAT, None)], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    session = make_session(model.SerializeToString(), 1, profile_prefix=str(tmp_path / "p"), spin=False)
    feeds = {"x": rng.standard_normal((40, 6)).astype(np.float32), "b": rng.standard_normal((40, 3)).astype(np.float32),
             "p": rng.standard_normal((4, 7, 2)).astype(np.float32), "q": rng.standard_normal((4, 2, 9)).astype(np.float32)}
    for _ in range(2):
        session.run(None, feeds)
    prof = parse_profile(json.loads(Path(session.end_profiling()).read_text()), skip_runs=1)
    got = sum(matmul_flop(op, *prof["shapes"][n]) for n, (op, _) in prof["nodes"].items())
    assert got == 2 * (40 * 5 * 6 + 5 * 3 * 40 + 4 * 7 * 9 * 2)


def test_session_options_spin_only_when_asked() -> None:
    passive = session_options(2, spin=False)
    assert passive.intra_op_num_threads == 2 and passive.inter_op_num_threads == 1
    for key in ("session.intra_op.allow_spinning", "session.inter_op.allow_spinning"):
        assert passive.get_session_config_entry(key) == "0"
        # Spinning is onnxruntime's default, the Predictor's setting: no entry at all.
        with pytest.raises(RuntimeError, match="does not have configuration"):
            session_options(2).get_session_config_entry(key)


def test_time_stages_idles_outside_the_timed_stages(tiny_scans: list[np.ndarray]) -> None:
    """The pause before each stage is slept, not timed: wall time grows by it, stage times do not."""
    import time

    config = ScanConfig.small()
    scan = tiny_scans[0]
    prep = preprocess(scan, config)
    n, nb = prep.in_range.shape[0], prep.bev_coords.shape[0]

    def instant(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"semantic_logits": np.zeros((n, config.num_classes), np.float32),
                "offsets": np.zeros((n, 2), np.float32), "heatmap": np.zeros(nb, np.float32)}

    variants = [Variant("a", 1, instant), Variant("b", 2, instant)]
    idle, repeats = 0.05, 2
    t0 = time.perf_counter()
    out = time_stages(scan, config, variants, repeats=repeats, warmup=0, idle_s=idle)
    wall = time.perf_counter() - t0
    # One pause before each repeat's pre-processing and one before each variant.
    assert wall >= repeats * (1 + len(variants)) * idle
    for rec in out.values():
        assert len(rec["graph"]) == repeats and max(rec["graph"]) < idle * 1e3
    # Every variant of a repeat is fed by that repeat's one pre-processing.
    assert out["a@1"]["preprocess"] == out["b@2"]["preprocess"]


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


def test_parse_profile_assigns_nodes_to_runs() -> None:
    def run(ts: int, dur: int) -> dict[str, Any]:
        return {"cat": "Session", "name": "model_run", "ts": ts, "dur": dur}

    def node(name: str, op: str, ts: int, dur: int) -> dict[str, Any]:
        return {"cat": "Node", "name": f"{name}_kernel_time", "ts": ts, "dur": dur, "args": {"op_name": op}}

    events = [run(0, 100), node("a", "MatMul", 10, 50),  # warm-up run, dropped
              run(200, 100), node("a", "MatMul", 210, 30), node("fused b", "FusedGemm", 250, 20),
              {"cat": "Node", "name": "a_fence_before", "ts": 205, "dur": 0},
              run(400, 80), node("a", "MatMul", 410, 40), node("a", "MatMul", 460, 4)]
    prof = parse_profile(events, skip_runs=1)
    assert prof["runs"] == 2 and prof["model_run_ms"] == [0.1, 0.08]
    assert prof["nodes"]["a"][0] == "MatMul" and prof["nodes"]["a"][1] == pytest.approx([0.03, 0.044])
    assert prof["nodes"]["fused b"] == ("FusedGemm", [0.02, 0.0])
    assert _original_node_name("fused node_Gemm_5") == "node_Gemm_5"
    assert _original_node_name("node_matmul_27/MatMulAddFusion") == "node_matmul_27"
    assert _original_node_name("node_matmul") == "node_matmul"


@pytest.mark.slow
def test_bench_exports_a_preset(tmp_path: Path, tiny_scans: list[np.ndarray]) -> None:
    scan_path = write_bin(tmp_path / "scan.bin", tiny_scans[2])
    out = tmp_path / "bench.json"
    res = CliRunner().invoke(main, [str(scan_path), "--config", "small", "--threads", "1", "--repeats", "1",
                                    "--warmup", "0", "--scaling-repeats", "1", "--profile-runs", "1",
                                    "--json", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["model"]["exported_preset"] == "small"
    assert doc["formulation"]["torch_weights"].startswith("the same model")
    assert _positive(doc["torch_eager_ms"]) and _positive(doc["speedup_vs_torch"])


def test_layer_comparison_against_spconv(tiny_scans) -> None:
    """The one-layer comparison runs; where spconv is installed its output equals ours."""
    pytest.importorskip("torch")
    from scan.export.bench import layer_comparison
    from scan.runtime.config import ScanConfig
    from scan.runtime.preprocess import preprocess

    cfg = ScanConfig.small()
    res = layer_comparison(preprocess(tiny_scans[0], cfg), cfg, threads=(1,), repeats=1)
    assert res["onnxruntime_ms_1"] > 0 and res["torch_ms_1"] > 0
    assert res["onnxruntime_max_abs_diff_vs_torch"] < 1e-4
    if res["spconv_ms_1"] is not None:
        assert res["spconv_max_abs_diff"] < 1e-4
        assert res["speedup_vs_spconv_1thread"] > 0
