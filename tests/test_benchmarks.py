"""The studies in benchmarks/: per-layer attribution and FLOP counts of a profile, the spconv layer.

They are scripts beside the package, not part of it; this module puts their folder on the path.
Timings are never asserted.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from graph_profile import (  # noqa: E402
    conv_layers,
    matmul_flop,
    original_node_name,
    parse_profile,
    profile_graph,
)

from scan.runtime.config import ScanConfig  # noqa: E402
from scan.runtime.contract import OFFSETS_2D, OFFSETS_3D  # noqa: E402
from scan.runtime.preprocess import preprocess  # noqa: E402
from scan.runtime.session import build_session  # noqa: E402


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


def test_profile_attributes_every_layer(exported_small: Any, tiny_scans: list[np.ndarray]) -> None:
    config = ScanConfig.small()
    prep = preprocess(tiny_scans[0], config)
    prof = profile_graph(exported_small.onnx_path, prep.feeds, config, threads=1, runs=1, spin=False)
    # Per-layer table: every SubMConv of the torch model, each with profiled nodes.
    names = _submconv_names(exported_small.model)
    assert len(names) == 4 * config.ssc_per_block + config.bev_ssc_layers
    assert [r["layer"] for r in prof["layers"]] == names == [c.name for c in conv_layers(config)]
    assert all(r["nodes"] > 0 and r["ms"] > 0 for r in prof["layers"])
    assert {"Gather", "MatMul", "ReduceSum"} <= {r["op_type"] for r in prof["op_types"]}
    assert prof["conv_ms"] <= prof["node_total_ms"]
    # Useful FLOP of a layer = 2 C_in C_out (existing pairs, centre included), counted by brute force.
    c = config.channels
    rows = {r["layer"]: r for r in prof["layers"]}
    first = rows["blocks.0.ssc.0.conv"]
    assert first["sites"] == prep.voxel_coords[0].shape[0]
    assert first["useful_flop"] == 2 * c * c * _brute_force_pairs(prep.voxel_coords[0], list(OFFSETS_3D))
    bev = rows["bev_ssc.0.conv"]
    assert bev["useful_flop"] == 2 * c * c * _brute_force_pairs(prep.bev_coords, list(OFFSETS_2D))
    # The graph's matrix products hold at least the convolutions' useful work (plus chunk padding,
    # per-point layers and attention).
    assert prof["matmul_flop"] > prof["conv_useful_flop"] > 0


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
    session = build_session(model.SerializeToString(), threads=1, profile_prefix=str(tmp_path / "p"), spin=False)
    feeds = {"x": rng.standard_normal((40, 6)).astype(np.float32), "b": rng.standard_normal((40, 3)).astype(np.float32),
             "p": rng.standard_normal((4, 7, 2)).astype(np.float32),
             "q": rng.standard_normal((4, 2, 9)).astype(np.float32)}
    for _ in range(2):
        session.run(None, feeds)
    prof = parse_profile(json.loads(Path(session.end_profiling()).read_text()), skip_runs=1)
    got = sum(matmul_flop(op, *prof["shapes"][n]) for n, (op, _) in prof["nodes"].items())
    assert got == 2 * (40 * 5 * 6 + 5 * 3 * 40 + 4 * 7 * 9 * 2)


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
    assert original_node_name("fused node_Gemm_5") == "node_Gemm_5"
    assert original_node_name("node_matmul_27/MatMulAddFusion") == "node_matmul_27"
    assert original_node_name("node_matmul") == "node_matmul"


def test_layer_comparison_matches_torch(tiny_scans: list[np.ndarray]) -> None:
    """The one-layer study: onnxruntime's layer = torch's layer."""
    from spconv_layer import layer_comparison

    cfg = ScanConfig.small()
    res = layer_comparison(preprocess(tiny_scans[0], cfg), cfg, threads=(1,), repeats=1, spin=False)
    assert res["onnxruntime_ms_1"] > 0 and res["torch_ms_1"] > 0
    assert res["onnxruntime_max_abs_diff_vs_torch"] < 1e-4


def test_spconv_equals_our_layer(tiny_scans: list[np.ndarray]) -> None:
    """spconv's SubMConv3d with our weights gives our output: an independent kernel-offset check."""
    pytest.importorskip("spconv.pytorch", reason="spconv not installed (pip install -e '.[spconv]'): "
                                                 "the independent kernel-offset check did not run")
    from spconv_layer import layer_comparison

    cfg = ScanConfig.small()
    res = layer_comparison(preprocess(tiny_scans[0], cfg), cfg, threads=(1,), repeats=1, spin=False)
    assert res["spconv_max_abs_diff"] < 1e-4


def test_object_quality_match_objects_is_the_brute_force() -> None:
    from object_quality import match_objects

    rng = np.random.default_rng(4)
    n = 3000
    gs, gi = rng.integers(1, 3, n), rng.integers(0, 8, n)
    # predictions: the ground truth with a fifth of the points relabelled at random
    ps, pi = gs.copy(), gi.copy()
    flip = rng.uniform(size=n) < 0.2
    ps[flip], pi[flip] = rng.integers(1, 3, flip.sum()), rng.integers(0, 10, flip.sum())
    got = match_objects(ps, pi, gs, gi, (1, 2), gt_min_points=150)
    want = {"objects": 0, "tp": 0, "gt": 0, "gt_matched": 0, "small_objects": 0}
    matched_gt = set()
    for c in (1, 2):
        preds = [p for p in range(1, 10) if ((ps == c) & (pi == p)).any()]
        gts = [g for g in range(1, 8) if ((gs == c) & (gi == g)).sum() >= 150]
        want["objects"] += len(preds)
        want["gt"] += len(gts)
        want["small_objects"] += sum(((ps == c) & (pi == p)).sum() < 150 for p in preds)
        for p in preds:
            pm = (ps == c) & (pi == p)
            for g in gts:
                gm = (gs == c) & (gi == g)
                if (pm & gm).sum() / (pm | gm).sum() >= 0.5:
                    want["tp"] += 1
                    matched_gt.add((c, g))
    want["gt_matched"] = len(matched_gt)
    assert {k: got[k] for k in want} == want
    assert want["tp"] > 0 and want["objects"] > want["tp"]


def test_track_sequence_drive_is_rigid_and_written_as_kitti(tmp_path) -> None:
    from track_sequence import drive_frames, write_drive

    from scan.runtime.tracking import read_kitti_poses

    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-20, 20, (200, 3)), rng.uniform(0, 1, 200)].astype(np.float32)
    labels = np.where(np.arange(200) < 50, (1 << 16) | 10, 40).astype(np.uint32)  # car id 1 (odd: moves)
    frames = list(drive_frames(pts, labels, 3, speed=10.0, car_speed=5.0))
    write_drive(tmp_path, iter(frames))
    seq = tmp_path / "sequences" / "08"
    poses = read_kitti_poses(seq / "poses.txt", seq / "calib.txt")
    for k, (sensor, _, _pose) in enumerate(frames):
        world = sensor[:, :3] @ poses[k][:3, :3].T + poses[k][:3, 3]
        np.testing.assert_allclose(world[50:], pts[50:, :3], atol=1e-4)  # the static points stay put
        np.testing.assert_allclose(world[:50, 1], pts[:50, 1] + 0.5 * k, atol=1e-4)  # the car moves 5 m/s
        np.testing.assert_array_equal(np.fromfile(seq / "labels" / f"{k:06d}.label", np.uint32), labels)


def test_postprocess_paths_times_every_path_on_equal_labels(tiny_scans: list[np.ndarray]) -> None:
    """Two interleaved rounds on a small scan: every path timed, the labels checked equal (it exits otherwise)."""
    from postprocess_paths import time_paths

    from scan.runtime.cleanup import compiled_available

    times = time_paths(tiny_scans[0], None, repeats=2)
    assert set(times) == {"before", "numpy"} | ({"compiled"} if compiled_available() else set())
    for t in times.values():
        assert {k: len(v) for k, v in t.items()} == {"post": 2, "ground": 2, "post_cpu": 2, "ground_cpu": 2}


def test_predictor_stages_times_every_stage(tiny_scans: list[np.ndarray]) -> None:
    """Three rounds on a small scan: every stage and the sum timed, the labels those of the Predictor."""
    from predictor_stages import STAGES, time_stages

    from scan.runtime.predictor import Predictor

    times, labels = time_stages(tiny_scans[0], None, repeats=3)
    assert set(times) == {*STAGES, "sum"}
    assert all(len(t["cpu"]) == len(t["wall"]) == 3 for t in times.values())
    np.testing.assert_allclose(times["sum"]["cpu"], np.sum([times[s]["cpu"] for s in STAGES], axis=0))
    np.testing.assert_array_equal(labels, Predictor(None, threads=2)(tiny_scans[0]).labels)


def test_drive_assoc_oracle_and_shuffled_ids() -> None:
    from drive_assoc import oracle_ids, shuffled_ids

    gt_sem = np.array([1, 1, 1, 6, 6, 9, 9, 1])
    gt_inst = np.array([3, 3, 3, 4, 4, 0, 0, 0])
    pred = np.array([1, 1, 2, 2, 2, 5, 0, 7])
    got, fresh = oracle_ids(pred, gt_sem, gt_inst, 100)
    # instance 1 lies on car 3; 2 on car 3 (1 point) and person 4 (2 points); 5 on stuff; 7 on a car without id
    assert got.tolist() == [(1 << 16) | 3] * 2 + [(6 << 16) | 4] * 3 + [100, 0, 101] and fresh == 102
    rng = np.random.default_rng(1)
    inst = np.array([0, 5, 5, 9, 0, 2])
    s = shuffled_ids(inst, rng)
    assert (s == 0).tolist() == (inst == 0).tolist() and sorted(set(s[s > 0].tolist())) == [1, 2, 3]
    assert s[1] == s[2] and len({s[1], s[3], s[5]}) == 3


def test_drive_picture_colours_tracks(tmp_path) -> None:
    pytest.importorskip("PIL", reason="the viz extra (Pillow) is not installed")
    from drive_picture import render_strip

    from scan.runtime.viz.palette import instance_colours

    seq, pred = tmp_path / "sequences" / "00", tmp_path / "pred" / "sequences" / "00" / "predictions"
    (seq / "velodyne").mkdir(parents=True)
    pred.mkdir(parents=True)
    rng = np.random.default_rng(0)
    poses = []
    for k in range(3):
        road = np.c_[rng.uniform(-20, 20, (400, 2)), np.full(400, -1.7), np.zeros(400)]
        car = np.c_[rng.uniform(4, 6, (100, 1)), rng.uniform(2, 3.5, (100, 1)), rng.uniform(-1.5, 0, (100, 1)),
                    np.zeros((100, 1))]
        car[:, 0] -= k  # a parked car seen from a sensor 1 m further along x each scan
        np.r_[road, car].astype(np.float32).tofile(seq / "velodyne" / f"{k:06d}.bin")
        np.r_[np.full(400, 40), np.full(100, (7 << 16) | 10)].astype(np.uint32).tofile(pred / f"{k:06d}.label")
        poses.append(f"1 0 0 {k} 0 1 0 0 0 0 1 0")
    (seq / "poses.txt").write_text("\n".join(poses) + "\n")
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    img = np.asarray(render_strip(tmp_path, tmp_path / "pred", "00", [0, 2], extent=10.0, pixel=0.1))
    colour = instance_colours(np.array([7]))[0]
    panel = img[28:, :200]
    rows, cols = np.nonzero((panel == colour).all(axis=2))
    assert rows.size > 50  # track 7 is drawn in its colour: x 4..6 m ahead (rows 40-60), y 2..3.5 m left
    assert 38 <= np.median(rows) <= 62 and 63 <= np.median(cols) <= 82
