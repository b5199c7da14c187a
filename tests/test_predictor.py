"""The onnxruntime ``Predictor``: parity with torch, edge cases, determinism, threads, contract checks.

The torch side of every comparison is the session's torch model run on the same pre-processed
feeds; the onnxruntime side is an ``InferenceSession`` of its own (not the ``Predictor``'s) for the
graph outputs, and the ``Predictor`` for the final labels. A random-initialised model gives a
near-uniform heatmap that no cell passes the threshold of and one semantic class everywhere, so the
panoptic agreement is measured again on a perturbed copy (fixture ``perturbed``: the same weights
changed in torch and in the ONNX file's initializers) whose instances form.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import subprocess
import sys
import textwrap
import threading
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import helper, numpy_helper

from scan.export.onnx_export import (
    MIN_ARGMAX_AGREEMENT,
    MIN_PANOPTIC_AGREEMENT,
    TOL_HEATMAP,
    TOL_LOGITS,
    TOL_OFFSETS,
    verify_parity,
)
from scan.runtime import predictor as predictor_module
from scan.runtime.config import ScanConfig
from scan.runtime.contract import CONTRACT_VERSION
from scan.runtime.labels import (
    KITTI_LEARNING_MAP,
    KITTI_LEARNING_MAP_INV,
    KITTI_STUFF_IDS,
    KITTI_THING_IDS,
    map_learning_to_raw,
)
from scan.runtime.metadata import METADATA_KEY, ModelContractError, ModelFileError, ModelLoadError
from scan.runtime.postprocess import assemble_labels, postprocess
from scan.runtime.predictor import NoDefaultModelError, PanopticResult, Predictor
from scan.runtime.preprocess import preprocess

from helpers import ExportedModel

#: bev_out bias of the perturbed model: sigmoid(2 + w·x) is far above the 0.1 threshold.
PERTURBED_BIAS = 2.0
#: Gain on the bev_out weights of the perturbed model, so its heatmap has distinct peaks.
PERTURBED_HEAT_GAIN = 20.0


# ----- helpers ------------------------------------------------------------------------------------


def torch_outputs(model: torch.nn.Module, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The torch model's graph outputs (float32 numpy) on contract feeds."""
    with torch.no_grad():
        out = model({k: torch.from_numpy(v) for k, v in feeds.items()})
    return {k: out[k].numpy() for k in ("semantic_logits", "offsets", "heatmap")}


class MemoModel(torch.nn.Module):
    """A torch model that computes each distinct feed set once (torch is the slow side here).

    The direct comparisons and ``verify_parity`` pre-process the same scans into the same feeds, so
    ``verify_parity`` gets the very outputs the direct comparison measured, and each scan goes
    through torch once. Keyed by a hash of every feed array's bytes and shape.
    """

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model.eval()
        self.config = model.config
        self.memo: dict[str, dict[str, torch.Tensor]] = {}

    def forward(self, feeds: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        h = hashlib.sha1()
        for name in sorted(feeds):
            a = feeds[name].numpy()
            h.update(name.encode() + str(a.shape).encode() + a.tobytes())
        key = h.hexdigest()
        if key not in self.memo:
            self.memo[key] = self.model(feeds)
        return self.memo[key]


def ort_session(path: Path, threads: int = 2) -> ort.InferenceSession:
    """A plain onnxruntime session, independent of the ``Predictor``."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def ort_outputs(session: ort.InferenceSession, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    names = ["semantic_logits", "offsets", "heatmap"]
    return dict(zip(names, session.run(names, feeds)))


def labels_of(points: np.ndarray, outputs: dict[str, np.ndarray], config: ScanConfig) -> np.ndarray:
    """uint32[N] packed labels of a scan from graph outputs, by the runtime's post-processing."""
    prep = preprocess(points, config)
    post = postprocess(prep.points_xyz, outputs["semantic_logits"], outputs["offsets"],
                       outputs["heatmap"], prep.bev_coords[:, 1:], config)
    return assemble_labels(points.shape[0], prep.in_range, map_learning_to_raw(post.semantic), post.instance)


def relabel_instances(labels: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``labels`` (uint32[N] packed) with each instance id renamed to the reference's id that covers
    most of its points, where that naming is one to one.

    Instance ids number the centroids by score; two centroids whose scores tie in float32 (a
    saturated sigmoid) may come out in either order in torch and onnxruntime, which swaps two ids
    over the same segments. Renaming by overlap compares the segmentation, not that order.
    """
    inst, ref = labels >> 16, reference >> 16
    mapping: dict[int, int] = {}
    for i in np.unique(inst[inst > 0]):
        ids, counts = np.unique(ref[inst == i], return_counts=True)
        mapping[int(i)] = int(ids[counts.argmax()])
    if len(set(mapping.values())) != len(mapping):
        return labels  # not one to one: leave the ids as they are (the agreement then counts it)
    renamed = inst.copy()
    for i, j in mapping.items():
        renamed[inst == i] = j
    return (labels & 0xFFFF) | (renamed.astype(np.uint32) << 16)


@dataclass(frozen=True)
class Parity:
    """Measured agreement of torch and onnxruntime on one scan."""

    name: str
    max_logits: float
    max_offsets: float
    max_heatmap: float
    argmax_agreement: float
    panoptic_agreement: float
    instances: int


def measure_parity(name: str, model: torch.nn.Module, session: ort.InferenceSession, predictor: Predictor,
                   points: np.ndarray) -> Parity:
    """Compare torch and onnxruntime on one scan, graph outputs and final labels."""
    config = predictor.config
    prep = preprocess(points, config)
    t = torch_outputs(model, prep.feeds)
    o = ort_outputs(session, prep.feeds)
    for k in t:
        assert o[k].shape == t[k].shape, (name, k, o[k].shape, t[k].shape)
    result = predictor(points)
    torch_labels = relabel_instances(labels_of(points, t, config), result.labels)
    in_range = prep.in_range
    return Parity(
        name=name,
        max_logits=float(np.abs(o["semantic_logits"] - t["semantic_logits"]).max()),
        max_offsets=float(np.abs(o["offsets"] - t["offsets"]).max()),
        max_heatmap=float(np.abs(o["heatmap"] - t["heatmap"]).max()),
        argmax_agreement=float(np.mean(o["semantic_logits"].argmax(1) == t["semantic_logits"].argmax(1))),
        panoptic_agreement=float(np.mean(result.labels[in_range] == torch_labels[in_range])),
        instances=int(result.instance.max(initial=0)),
    )


def in_range_mask(points: np.ndarray, config: ScanConfig) -> np.ndarray:
    """bool[N]: finite rows inside [range_min, range_max), by a plain loop (oracle of the crop)."""
    out = np.zeros(points.shape[0], bool)
    for i, p in enumerate(points.astype(np.float64)):
        out[i] = bool(np.isfinite(p[:4]).all()) and all(
            lo <= v < hi for v, lo, hi in zip(p[:3], config.range_min, config.range_max))
    return out


def assert_parity(p: Parity) -> None:
    assert p.max_logits <= TOL_LOGITS, p
    assert p.max_offsets <= TOL_OFFSETS, p
    assert p.max_heatmap <= TOL_HEATMAP, p
    assert p.argmax_agreement >= MIN_ARGMAX_AGREEMENT, p
    assert p.panoptic_agreement >= MIN_PANOPTIC_AGREEMENT, p


def onnx_copy(src: Path, dst: Path, edit) -> Path:
    """Save a copy of an ONNX file after ``edit(proto)`` changed it."""
    proto = onnx.load(str(src))
    edit(proto)
    onnx.save_model(proto, str(dst))
    return dst


def metadata_of(proto: onnx.ModelProto) -> dict:
    (entry,) = [m for m in proto.metadata_props if m.key == METADATA_KEY]
    return json.loads(entry.value)


def set_metadata(proto: onnx.ModelProto, meta: dict) -> None:
    for m in proto.metadata_props:
        if m.key == METADATA_KEY:
            m.value = json.dumps(meta)


# ----- fixtures -----------------------------------------------------------------------------------


def sync_initializers(proto: onnx.ModelProto, model: torch.nn.Module, names: list[str]) -> None:
    """Overwrite the ONNX initializers ``model.<name>`` with the torch parameters ``<name>``."""
    params = dict(model.named_parameters())
    inits = {t.name: t for t in proto.graph.initializer}
    for name in names:
        init = inits[f"model.{name}"]  # KeyError: the exporter renamed or folded it
        value = params[name].detach().numpy()
        assert tuple(init.dims) == value.shape, (name, tuple(init.dims), value.shape)
        init.CopyFrom(numpy_helper.from_array(value.astype(np.float32), init.name))


@pytest.fixture(scope="module")
def perturbed(exported_small: ExportedModel, small_scans: list[np.ndarray],
              tmp_path_factory: pytest.TempPathFactory) -> ExportedModel:
    """The session model perturbed so that instances form, in torch and (same weights) in ONNX.

    ``bev_out.bias`` = +2 lifts every heatmap cell far above the threshold, so the NMS peaks become
    centroids; its weights are scaled up so those peaks are distinct. The random semantic head is
    near-constant (one class wins everywhere, usually a stuff class); its last layer is scaled by 30
    and its bias set to centre each logit on a scan, so the per-point variations pick the class and
    things and stuff mix.
    """
    model = copy.deepcopy(exported_small.model).eval()
    head = model.semantic_head[1]
    captured: list[torch.Tensor] = []
    hook = head.register_forward_hook(lambda mod, inputs, output: captured.append(inputs[0].detach()))
    torch_outputs(model, preprocess(small_scans[0], model.config).feeds)
    hook.remove()
    mean_features = captured[0].mean(dim=0)
    with torch.no_grad():
        model.bev_out.bias.fill_(PERTURBED_BIAS)
        # Distinct peaks, as a trained heatmap has: a near-flat random heatmap makes NMS decide
        # between neighbours that differ by float rounding, which no two implementations agree on.
        model.bev_out.weight.mul_(PERTURBED_HEAT_GAIN)
        head.weight.mul_(30.0)
        head.bias.copy_(-(head.weight @ mean_features))
    changed = ["bev_out.weight", "bev_out.bias", "semantic_head.1.weight", "semantic_head.1.bias"]
    path = onnx_copy(exported_small.onnx_path, tmp_path_factory.mktemp("perturbed") / "perturbed.onnx",
                     lambda proto: sync_initializers(proto, model, changed))
    return ExportedModel(model=MemoModel(model), onnx_path=path)


@pytest.fixture(scope="module")
def random_model(exported_small: ExportedModel) -> MemoModel:
    """The session's torch model, each scan computed once in this module."""
    return MemoModel(exported_small.model)


@pytest.fixture(scope="module")
def perturbed_predictor(perturbed: ExportedModel) -> Predictor:
    return Predictor(perturbed.onnx_path, threads=2)


@pytest.fixture(scope="module")
def session(exported_small: ExportedModel) -> ort.InferenceSession:
    return ort_session(exported_small.onnx_path)


# ----- parity -------------------------------------------------------------------------------------


def check_report_matches(report, results: list[Parity]) -> None:
    """verify_parity's figures equal the direct measurement's (same torch outputs, same feeds)."""
    assert report.scans == len(results)
    assert report.ok, report.describe()
    for field_name, attr in (("max_abs_logits", "max_logits"), ("max_abs_offsets", "max_offsets"),
                             ("max_abs_heatmap", "max_heatmap")):
        # onnxruntime is run again by verify_parity; it is deterministic (see the determinism test).
        assert getattr(report, field_name) == pytest.approx(max(getattr(p, attr) for p in results), abs=1e-7)


def test_parity_synthetic_scans(random_model, session, predictor, small_scans):
    """Graph outputs within 1e-4 / 1e-4 / 1e-5, argmax >= 99.99 %, labels >= 99.9 %, and verify_parity agrees."""
    results = [measure_parity(f"synth{i}", random_model, session, predictor, s) for i, s in enumerate(small_scans)]
    for p in results:
        assert_parity(p)
    check_report_matches(verify_parity(random_model, predictor.path, small_scans), results)


def test_parity_real_sample(random_model, session, predictor, real_scan):
    """The full real SemanticKITTI scan (123,389 points)."""
    p = measure_parity("real", random_model, session, predictor, real_scan)
    assert_parity(p)
    check_report_matches(verify_parity(random_model, predictor.path, [real_scan]), [p])


def test_parity_with_instances(perturbed, perturbed_predictor, small_scans):
    """The perturbed model forms instances on every scan, and the panoptic labels still agree."""
    sess = ort_session(perturbed.onnx_path)
    results = [measure_parity(f"synth{i}", perturbed.model, sess, perturbed_predictor, s)
               for i, s in enumerate(small_scans)]
    for p in results:
        assert p.instances > 0, p
        assert_parity(p)
    check_report_matches(verify_parity(perturbed.model, perturbed.onnx_path, small_scans), results)


def test_verify_parity_detects_a_mismatch(perturbed, exported_small, small_scans):
    """verify_parity of the perturbed torch model against the unperturbed file is not ok."""
    report = verify_parity(perturbed.model, exported_small.onnx_path, small_scans[:1])
    assert not report.ok
    assert report.max_abs_heatmap > 0.5 and report.panoptic_agreement < MIN_PANOPTIC_AGREEMENT


# ----- the result ---------------------------------------------------------------------------------


def test_result_fields(perturbed_predictor, small_scans):
    """Packing, raw ids, instance range, stuff → 0, one class per instance, the nearest class
    outside the range."""
    outside = np.array([[60.0, 0, 0, 0.5], [0, 0, 3.0, 0.5], [np.nan, 1, 1, 0.5], [1, 1, 1, np.inf]], np.float32)
    points = np.concatenate([outside[:2], small_scans[0], outside[2:]])
    r = perturbed_predictor(points)
    assert isinstance(r, PanopticResult)
    n = points.shape[0]
    assert r.labels.dtype == np.uint32 and r.labels.shape == (n,)
    assert r.semantic.shape == r.instance.shape == (n,)
    assert set(np.unique(r.semantic)) <= set(KITTI_LEARNING_MAP_INV.values())
    assert r.instance.min() >= 0 and r.instance.max() < 32768
    usable = in_range_mask(points, perturbed_predictor.config)
    assert not usable[[0, 1, n - 2, n - 1]].any() and usable.sum() > 0.9 * small_scans[0].shape[0]
    # Outside the range: the class of the nearest in-range point within out_of_range_radius
    # (brute force over all in-range points), instance 0, confidence 0; else label 0.
    inside = np.flatnonzero(usable)
    radius = perturbed_predictor.config.out_of_range_radius
    for i in np.flatnonzero(~usable):
        d2 = ((points[inside, :3].astype(np.float64) - points[i, :3]) ** 2).sum(axis=1)
        j = inside[int(np.argmin(d2))] if np.isfinite(points[i, :3]).all() else None
        want = r.semantic[j] if j is not None and d2.min() <= radius ** 2 else 0
        assert r.labels[i] == want and r.confidence[i] == 0, (i, points[i], r.labels[i], want)
    assert np.all(r.labels[[0, 1, n - 2, n - 1]] == 0)
    assert np.all(r.semantic[usable] != 0), "in-range points always get a class"
    learning = np.array([KITTI_LEARNING_MAP[int(s)] for s in r.semantic])
    stuff = np.isin(learning, KITTI_STUFF_IDS)
    assert stuff.any() and np.all(r.instance[stuff] == 0)
    ids = np.unique(r.instance[r.instance > 0])
    assert ids.size > 0
    # Ids are 1..K' (dropped centroids renumbered), one thing class per instance (majority vote).
    np.testing.assert_array_equal(ids, np.arange(1, ids.size + 1))
    assert r.centroids.shape == (ids.size, 2) and r.centroid_scores.shape == (ids.size,)
    for i in ids:
        classes = np.unique(learning[r.instance == i])
        assert classes.size == 1 and classes[0] in KITTI_THING_IDS
    assert set(r.timings) == {"preprocess", "graph", "postprocess"}
    assert all(v >= 0 for v in r.timings.values())
    # Against the graph's own logits: a point of no instance keeps its argmax class, as a raw id.
    prep = preprocess(points, perturbed_predictor.config)
    argmax = perturbed_predictor.run_graph(prep.feeds)["semantic_logits"].argmax(1) + 1
    raw_argmax = np.array([KITTI_LEARNING_MAP_INV[int(k)] for k in argmax])
    alone = r.instance[prep.in_range] == 0
    assert alone.sum() > 100
    np.testing.assert_array_equal(r.semantic[prep.in_range][alone], raw_argmax[alone])


# ----- edge cases ---------------------------------------------------------------------------------

EDGE_CASES = {
    "one point": np.array([[5.0, 3.0, -1.0, 0.5]], np.float32),
    "five points": np.array([[5.0, 3.0, -1.0, 0.5], [5.1, 3.0, -1.0, 0.5], [10, -7, 0, 0.1],
                             [-20, 30, 1.0, 1.0], [5.05, 3.01, -1.02, 0.2]], np.float32),
    "one voxel, three points": np.array([[5.0, 3.0, -1.0, 0.5]] * 3, np.float32),
    "all outside": np.array([[100, 0, 0, 0.5], [0, 0, 5, 0.5], [0, 0, -10, 0.1], [48.0, 0, 0, 0.2]], np.float32),
    "empty": np.zeros((0, 4), np.float32),
    "non-finite rows": np.array([[np.nan, 0, 0, 0.5], [5.0, 3.0, -1.0, 0.5], [1, 1, np.inf, 0.5],
                                 [2, 2, 0, np.nan], [-np.inf, 2, 0, 0.3]], np.float32),
}


@pytest.mark.parametrize("case", list(EDGE_CASES))
@pytest.mark.parametrize("which", ["random", "perturbed"])
def test_edge_cases(case, which, predictor, perturbed_predictor, exported_small, perturbed):
    """Tiny, empty, out-of-range and non-finite scans: no crash, right length, 0 where not usable, torch parity."""
    pred, model = (predictor, exported_small.model) if which == "random" else (perturbed_predictor, perturbed.model)
    points = EDGE_CASES[case]
    r = pred(points)
    n = points.shape[0]
    assert r.labels.shape == (n,) and r.labels.dtype == np.uint32
    usable = in_range_mask(points, pred.config)
    assert np.all(r.labels[~usable] == 0)
    assert np.all(r.labels[usable] & 0xFFFF != 0)
    assert r.instance.max(initial=0) < 32768
    if usable.any():
        prep = preprocess(points, pred.config)
        np.testing.assert_array_equal(r.labels, labels_of(points, torch_outputs(model, prep.feeds), pred.config))


def test_bad_point_arrays_are_refused(predictor):
    with pytest.raises(ValueError, match=r"shape \[N, >=4\].*\[5, 3\]"):
        predictor(np.zeros((5, 3), np.float32))
    with pytest.raises(ValueError, match="dtype"):
        predictor(np.array([["a", "b", "c", "d"]]))


# ----- determinism and threads --------------------------------------------------------------------


def test_two_thread_runs_are_bitwise_identical(perturbed, synth_scans):
    """Two sessions with 2 intra-op threads, and two runs of one, give identical outputs and labels."""
    points = synth_scans[0]
    a, b = Predictor(perturbed.onnx_path, threads=2), Predictor(perturbed.onnx_path, threads=2)
    prep = preprocess(points, a.config)
    outs = [a.run_graph(prep.feeds), a.run_graph(prep.feeds), b.run_graph(prep.feeds)]
    for o in outs[1:]:
        for k in outs[0]:
            assert np.array_equal(outs[0][k], o[k]), k
    ra, rb = a(points), b(points)
    assert ra.instance.max() > 0
    np.testing.assert_array_equal(ra.labels, rb.labels)
    np.testing.assert_array_equal(ra.centroids, rb.centroids)


def test_spin_option_sets_the_session_and_not_the_results(perturbed, perturbed_predictor, small_scans):
    """spin=False: onnxruntime's workers sleep when idle; the labels are the same."""
    keys = ("session.intra_op.allow_spinning", "session.inter_op.allow_spinning")
    quiet = Predictor(perturbed.onnx_path, threads=2, spin=False)
    for key in keys:
        assert quiet.session.get_session_options().get_session_config_entry(key) == "0"
        with pytest.raises(RuntimeError, match="does not have configuration"):  # the default: spinning
            perturbed_predictor.session.get_session_options().get_session_config_entry(key)
    np.testing.assert_array_equal(quiet(small_scans[0]).labels, perturbed_predictor(small_scans[0]).labels)


def test_concurrent_calls_match_sequential(perturbed_predictor, small_scans, tiny_scans):
    """4 Python threads calling one Predictor at once give the sequential labels."""
    scans = small_scans + tiny_scans[:1]
    expected = [perturbed_predictor(s).labels for s in scans]
    jobs = [[(t + j) % len(scans) for j in range(2)] for t in range(4)]
    got: dict[tuple[int, int], np.ndarray] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(4)

    def work(t: int) -> None:
        try:
            barrier.wait()
            for j, s in enumerate(jobs[t]):
                got[(t, j)] = perturbed_predictor(scans[s]).labels
        except BaseException as e:  # surfaced below: an exception in a thread would pass silently
            errors.append(e)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    assert len(got) == 8
    for (t, j), labels in got.items():
        np.testing.assert_array_equal(labels, expected[jobs[t][j]])


# ----- the contract -------------------------------------------------------------------------------


def test_other_contract_version_is_refused(exported_small, tmp_path):
    def edit(proto):
        meta = metadata_of(proto)
        meta["contract_version"] = CONTRACT_VERSION + 1
        set_metadata(proto, meta)

    path = onnx_copy(exported_small.onnx_path, tmp_path / "v2.onnx", edit)
    with pytest.raises(ModelContractError) as e:
        Predictor(path)
    msg = str(e.value)
    assert str(path) in msg and f"version {CONTRACT_VERSION + 1}" in msg and f"version {CONTRACT_VERSION}" in msg


def test_graph_class_outputs_match_a_numpy_softmax(predictor, small_scans):
    """Contract v3's semantic_argmax / semantic_probability against a float64 numpy softmax of the
    graph's own logits (first maximum on ties, as numpy's argmax)."""
    for points in small_scans:
        out = predictor.run_graph(preprocess(points, predictor.config).feeds)
        logits = out["semantic_logits"].astype(np.float64)
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        assert out["semantic_argmax"].dtype == np.int64
        np.testing.assert_array_equal(out["semantic_argmax"], np.argmax(out["semantic_logits"], axis=1))
        np.testing.assert_allclose(out["semantic_probability"], (e / e.sum(axis=1, keepdims=True)).max(axis=1),
                                   rtol=1e-5)


def test_contract_v2_file_still_runs(exported_small, predictor, small_scans, tmp_path):
    """A version-2 file (no semantic_argmax / semantic_probability outputs) runs, its argmax and
    confidence computed in numpy: the same labels, the confidence within float32 rounding."""
    def edit(proto):
        meta = metadata_of(proto)
        meta["contract_version"] = 2
        set_metadata(proto, meta)
        keep = [o for o in proto.graph.output if o.name not in ("semantic_argmax", "semantic_probability")]
        del proto.graph.output[:]
        proto.graph.output.extend(keep)

    old = Predictor(onnx_copy(exported_small.onnx_path, tmp_path / "v2.onnx", edit), threads=2)
    assert old.metadata.contract_version == 2 and len(old.session.get_outputs()) == 3
    assert predictor.metadata.contract_version == CONTRACT_VERSION == 3
    for points in small_scans:
        a, b = old(points), predictor(points)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_allclose(a.confidence, b.confidence, rtol=1e-5)


def test_a_file_onnxruntime_cannot_load_is_a_load_error(exported_small, tmp_path):
    """Not ONNX, or cut short: a ModelLoadError (not a contract error) naming the file, with
    onnxruntime's own message; the CLIs catch both kinds as ModelFileError."""
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"this is not a protobuf" * 10)
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(exported_small.onnx_path.read_bytes()[:5000])
    for path in (garbage, truncated):
        with pytest.raises(ModelLoadError) as e:
            Predictor(path)
        assert not isinstance(e.value, ModelContractError) and isinstance(e.value, ModelFileError)
        msg = str(e.value)
        assert msg.startswith(f"{path}: onnxruntime cannot load it (") and str(e.value.__cause__) in msg
    from click.testing import CliRunner

    from scan.runtime.cli import main

    scan = tmp_path / "scan.bin"
    np.zeros((4, 4), np.float32).tofile(scan)
    res = CliRunner().invoke(main, [str(scan), "-m", str(garbage), "-o", str(tmp_path / "o")])
    assert res.exit_code != 0 and "garbage.onnx: onnxruntime cannot load it" in res.output, res.output


def test_missing_metadata_is_refused(exported_small, tmp_path):
    path = onnx_copy(exported_small.onnx_path, tmp_path / "nometa.onnx", lambda p: p.metadata_props.clear())
    with pytest.raises(ModelContractError, match=rf"nometa\.onnx.*no '{METADATA_KEY}' entry"):
        Predictor(path)


def test_broken_metadata_is_refused(exported_small, tmp_path):
    def edit(proto):
        for m in proto.metadata_props:
            if m.key == METADATA_KEY:
                m.value = "{not json"

    path = onnx_copy(exported_small.onnx_path, tmp_path / "badjson.onnx", edit)
    with pytest.raises(ModelContractError, match="not valid JSON"):
        Predictor(path)

    def edit_config(proto):
        meta = metadata_of(proto)
        meta["config"]["no_such_field"] = 1
        set_metadata(proto, meta)

    path = onnx_copy(exported_small.onnx_path, tmp_path / "badconfig.onnx", edit_config)
    with pytest.raises(ModelContractError, match="no_such_field"):
        Predictor(path)


def test_missing_graph_input_is_refused(exported_small, tmp_path):
    """A graph whose 'attn_coords' is a constant, not an input: the message names the missing input."""

    def edit(proto):
        (inp,) = [i for i in proto.graph.input if i.name == "attn_coords"]
        proto.graph.input.remove(inp)
        const = helper.make_node("Constant", [], ["attn_coords"],
                                 value=numpy_helper.from_array(np.zeros((1, 3), np.float32)))
        proto.graph.node.insert(0, const)

    path = onnx_copy(exported_small.onnx_path, tmp_path / "noattn.onnx", edit)
    ort_session(path)  # the file itself is a valid model: only the contract check refuses it
    with pytest.raises(ModelContractError, match=r"noattn\.onnx.*missing \['attn_coords'\]"):
        Predictor(path)


def test_config_wanting_other_inputs_is_refused(exported_small, tmp_path):
    """Metadata whose config implies more pooling buckets than the graph has."""

    def edit(proto):
        meta = metadata_of(proto)
        meta["config"]["max_points_per_voxel"] = 2 * meta["config"]["max_points_per_voxel"]
        set_metadata(proto, meta)

    path = onnx_copy(exported_small.onnx_path, tmp_path / "morebuckets.onnx", edit)
    with pytest.raises(ModelContractError, match=r"missing \['pool_pts_11'\]"):
        Predictor(path)


def test_not_onnx_file_is_refused(tmp_path):
    path = tmp_path / "garbage.onnx"
    path.write_bytes(b"this is not an ONNX model\x00\x01\x02" * 10)
    with pytest.raises(ModelLoadError) as e:
        Predictor(path)
    assert str(path) in str(e.value) and "cannot load" in str(e.value)
    with pytest.raises(FileNotFoundError, match=r"absent\.onnx: no such model file"):
        Predictor(tmp_path / "absent.onnx")
    with pytest.raises(ValueError, match="threads"):
        Predictor(path, threads=0)


def test_no_default_model_installed(monkeypatch, tmp_path):
    """Predictor() looks in scan.models; an empty models folder gives a clear error."""
    monkeypatch.setattr(predictor_module, "resources", SimpleNamespace(files=lambda package: tmp_path))
    with pytest.raises(NoDefaultModelError, match="no default model is installed"):
        Predictor()


def test_default_model_is_used_when_installed(monkeypatch, tmp_path, exported_small):
    """The same lookup finds a model file of the default name (control for the test above)."""
    (tmp_path / predictor_module.DEFAULT_MODEL_NAME).write_bytes(exported_small.onnx_path.read_bytes())
    monkeypatch.setattr(predictor_module, "resources", SimpleNamespace(files=lambda package: tmp_path))
    assert Predictor().path == tmp_path / predictor_module.DEFAULT_MODEL_NAME


# ----- torch-free -----------------------------------------------------------------------------------

TORCH_FREE = textwrap.dedent("""
    import sys
    for blocked in ("torch", "onnx", "onnxscript"):
        sys.modules[blocked] = None  # any import of them now raises ImportError
    model, scan_path, out_dir = sys.argv[1:4]
    import numpy as np
    import scan.runtime
    from scan.runtime import Predictor
    from scan.runtime.cli import main
    from scan.runtime.io import read_bin, read_label
    points = read_bin(scan_path)
    result = Predictor(model, threads=2)(points)
    assert result.labels.shape == (points.shape[0],)
    main([scan_path, "-m", model, "-o", out_dir, "-q", "--threads", "2"], standalone_mode=False)
    written = read_label(out_dir + "/scan.label", num_points=points.shape[0])
    assert np.array_equal(written, result.labels)
    leaked = sorted(m for m in sys.modules
                    if m.split(".")[0] in ("torch", "onnx", "onnxscript") and sys.modules[m] is not None)
    assert not leaked, leaked
    print("TORCH-FREE OK", int(result.instance.max()))
""")


def test_runtime_runs_without_torch(perturbed, perturbed_predictor, tiny_scans, tmp_path):
    from scan.runtime.io import read_label, write_bin

    scan_path = write_bin(tmp_path / "scan.bin", tiny_scans[0])
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-c", TORCH_FREE, str(perturbed.onnx_path), str(scan_path), str(out)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert proc.returncode == 0, proc.stderr
    assert "TORCH-FREE OK" in proc.stdout
    labels = read_label(out / "scan.label")
    np.testing.assert_array_equal(labels, perturbed_predictor(tiny_scans[0]).labels)


# ----- the paper configuration (slow) ---------------------------------------------------------------


@pytest.mark.slow
def test_parity_paper_config(tmp_path, small_scans, real_scan):
    """The paper's configuration (C = 64, depth-2 attention): export takes minutes on 2 cores."""
    from scan.export.onnx_export import export_onnx
    from scan.model import ScanModel

    torch.manual_seed(0)
    model = ScanModel(ScanConfig.paper()).eval()
    path = export_onnx(model, tmp_path / "paper.onnx")
    pred = Predictor(path, threads=2)
    sess = ort_session(path)
    scans = small_scans + [real_scan]
    for i, s in enumerate(scans):
        p = measure_parity(f"paper{i}", model, sess, pred, s)
        print(p)
        assert_parity(p)
    report = verify_parity(model, path, scans)
    print(report.describe())
    assert report.ok, report.describe()


def test_nuscenes_outputs_are_challenge_ids() -> None:
    """A 16-class (nuScenes) model's labels carry its challenge ids, not SemanticKITTI raw ids."""
    from scan.runtime.config import ScanConfig
    from scan.runtime.labels import class_tables
    from scan.runtime.predictor import labels_from_outputs
    from scan.runtime.preprocess import preprocess

    cfg = ScanConfig(num_classes=16, thing_classes=tuple(range(1, 11)), intensity_unit=1 / 255)
    assert class_tables(16)["dataset"] == "nuscenes" and class_tables(19)["dataset"] == "semantickitti"
    pts = np.array([[1.0, 2.0, -1.0, 100.0], [60.0, 0.0, 0.0, 5.0]], np.float32)
    prep = preprocess(pts, cfg)
    logits = np.zeros((1, 16), np.float32)
    logits[0, 12] = 5.0  # learning/challenge id 13 = sidewalk
    out = {"semantic_logits": logits, "offsets": np.zeros((1, 2), np.float32),
           "heatmap": np.zeros(prep.bev_coords.shape[0], np.float32)}
    res = labels_from_outputs(2, prep, out, cfg)
    assert res.semantic.tolist() == [13, 0] and res.instance.tolist() == [0, 0]
