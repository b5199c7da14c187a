"""The torch → ONNX export: graph rules, dynamic inputs, metadata, checkpoints and ``scan-export``."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper

import scan
from scan.export.cli import main as export_main
from scan.export.onnx_export import (OPSET, _first_seen_ids, all_nodes, build_metadata, check_graph_rules,
                                     load_checkpoint)
from scan.model import ScanModel, parameter_count
from scan.runtime.config import ScanConfig
from scan.runtime.contract import (CONTRACT_VERSION, bev_pool, input_names, input_specs, output_names,
                                   output_specs, point_to_voxel)
from scan.runtime.labels import KITTI_CLASS_NAMES, class_tables
from scan.runtime.metadata import METADATA_KEY
from scan.runtime.predictor import Predictor

from helpers import SESSION_CONFIG_CHANGES, SESSION_EXTRA_METADATA, ExportedModel


@pytest.fixture(scope="module")
def proto(exported_small: ExportedModel) -> onnx.ModelProto:
    return onnx.load(str(exported_small.onnx_path))


def metadata(proto: onnx.ModelProto) -> dict:
    entries = [m for m in proto.metadata_props if m.key == METADATA_KEY]
    assert len(entries) == 1, [m.key for m in proto.metadata_props]
    return json.loads(entries[0].value)


# ----- graph rules --------------------------------------------------------------------------------


def test_file_passes_the_full_checker(exported_small):
    onnx.checker.check_model(str(exported_small.onnx_path), full_check=True)
    # Written atomically: nothing but the model is left in its folder.
    assert sorted(p.name for p in exported_small.onnx_path.parent.iterdir()) == [exported_small.onnx_path.name]


def test_standard_domain_and_opset(proto):
    opsets = {o.domain: o.version for o in proto.opset_import}
    assert set(opsets) <= {"", "ai.onnx"}, opsets
    assert opsets.get("", opsets.get("ai.onnx", 0)) >= 18
    assert not proto.functions
    nodes = list(all_nodes(proto.graph))
    assert len(nodes) > 100
    assert {n.domain for n in nodes} <= {"", "ai.onnx"}


def test_no_scatter_with_reduction(proto):
    for node in all_nodes(proto.graph):
        if node.op_type in ("ScatterND", "ScatterElements"):
            red = {a.name: a.s for a in node.attribute}.get("reduction", b"none")
            assert red in (b"", b"none"), (node.name, node.op_type, red)
    check_graph_rules(proto)  # the exporter's own check passes on its own output


def tiny_scatter_model(op: str, reduction: str | None, *, domain: str = "", opset: int = 18) -> onnx.ModelProto:
    """A one-node model: ``op``(data, indices, updates) with an optional ``reduction`` attribute."""
    idx_shape = [2, 1] if op == "ScatterND" else [2]
    inputs = [helper.make_tensor_value_info("data", TensorProto.FLOAT, [4]),
              helper.make_tensor_value_info("idx", TensorProto.INT64, idx_shape),
              helper.make_tensor_value_info("upd", TensorProto.FLOAT, [2])]
    out = helper.make_tensor_value_info("out", TensorProto.FLOAT, [4])
    attrs = {} if reduction is None else {"reduction": reduction}
    node = helper.make_node(op, ["data", "idx", "upd"], ["out"], name="scatter", domain=domain, **attrs)
    imports = [helper.make_opsetid("", opset)] + ([helper.make_opsetid(domain, 1)] if domain else [])
    return helper.make_model(helper.make_graph([node], "g", inputs, [out]), opset_imports=imports)


@pytest.mark.parametrize("op,reduction", [("ScatterND", "add"), ("ScatterND", "max"),
                                          ("ScatterElements", "add"), ("ScatterElements", "max")])
def test_check_graph_rules_rejects_scatter_reduction(op, reduction):
    model = tiny_scatter_model(op, reduction)
    onnx.checker.check_model(model)  # a valid model: only the project's rule rejects it
    with pytest.raises(RuntimeError, match=rf"{op} with reduction b?'{reduction}'"):
        check_graph_rules(model)


@pytest.mark.parametrize("reduction", [None, "none"])
def test_check_graph_rules_accepts_plain_scatter(reduction):
    check_graph_rules(tiny_scatter_model("ScatterND", reduction))


def test_check_graph_rules_rejects_old_opset_and_other_domains():
    with pytest.raises(RuntimeError, match="opset 16 < 18"):
        check_graph_rules(tiny_scatter_model("ScatterND", None, opset=16))
    with pytest.raises(RuntimeError, match="non-standard domain 'com.microsoft'"):
        check_graph_rules(tiny_scatter_model("ScatterND", None, domain="com.microsoft"))


# ----- inputs and outputs -------------------------------------------------------------------------


def dims(value_info: onnx.ValueInfoProto) -> list[str | int]:
    return [d.dim_param if d.HasField("dim_param") else d.dim_value for d in value_info.type.tensor_type.shape.dim]


def test_inputs_follow_the_contract(proto, exported_small):
    config = exported_small.model.config
    graph_inputs = list(proto.graph.input)
    assert [i.name for i in graph_inputs] == input_names(config)
    dtypes = {"float32": TensorProto.FLOAT, "int64": TensorProto.INT64}
    for spec, vi in zip(input_specs(config), graph_inputs):
        got = dims(vi)
        assert vi.type.tensor_type.elem_type == dtypes[spec.dtype], spec.name
        assert len(got) == len(spec.shape), (spec.name, got, spec.shape)
        for want, d in zip(spec.shape, got):
            if isinstance(want, str):
                assert isinstance(d, str) and d, f"{spec.name}: dimension {want} is fixed ({d}) in the graph"
            else:
                assert d == want, (spec.name, got, spec.shape)
        assert isinstance(got[0], str)  # every table grows with the scan


def test_outputs_follow_the_contract(proto, exported_small):
    config = exported_small.model.config
    outs = {o.name: dims(o) for o in proto.graph.output}
    assert [o.name for o in proto.graph.output] == output_names(config)
    ins = {i.name: dims(i) for i in proto.graph.input}
    n_sym = ins["point_features"][0]
    # One symbol N for every per-point array, one MB for the BEV cells: the graph ties them.
    assert all(ins[point_to_voxel(k)][0] == n_sym for k in range(len(config.scales)))
    assert outs["semantic_logits"] == [n_sym, config.num_classes]
    assert outs["offsets"] == [n_sym, 2]
    assert outs["heatmap"] == [ins[bev_pool(config).order][0]]
    assert [s.name for s in output_specs(config)] == list(outs)


# ----- metadata -----------------------------------------------------------------------------------


def test_metadata(proto, exported_small):
    meta = metadata(proto)
    config = exported_small.model.config
    assert meta["contract_version"] == CONTRACT_VERSION
    assert ScanConfig.from_dict(meta["config"]) == config == ScanConfig.small().replace(**SESSION_CONFIG_CHANGES)
    assert meta["class_tables"] == class_tables()
    assert meta["class_tables"]["names"] == list(KITTI_CLASS_NAMES)
    assert meta["package"] == {"name": "scan-lps", "version": scan.__version__}
    assert meta["torch_version"] == torch.__version__
    assert meta["onnx_opset"] == OPSET == {o.domain: o.version for o in proto.opset_import}[""]
    assert meta["checkpoint_sha256"] is None
    # export_onnx(extra_metadata=...) adds its entries (the session model carries SESSION_EXTRA_METADATA).
    assert meta["training"] == SESSION_EXTRA_METADATA["training"]
    # The runtime reads back the same document.
    pred = Predictor(exported_small.onnx_path)
    assert pred.metadata.raw == meta and pred.config == config
    assert pred.metadata.class_names == list(KITTI_CLASS_NAMES)


def test_extra_metadata_adds_entries_and_may_replace_provenance() -> None:
    config = ScanConfig.small()
    meta = build_metadata(config, checkpoint_sha256="ab" * 32, extra={"training": {"steps": 3}, "torch_version": "x"})
    assert meta["training"] == {"steps": 3} and meta["torch_version"] == "x"
    assert meta["checkpoint_sha256"] == "ab" * 32 and meta["config"] == config.to_dict()


def save_checkpoint(path: Path, model: ScanModel, *, prefix: str = "") -> Path:
    state = {prefix + k: v for k, v in model.state_dict().items()}
    torch.save({"model": state, "config": model.config.to_dict()}, path)
    return path


def test_load_checkpoint_hash_and_weights(tmp_path, exported_small):
    model = exported_small.model
    path = save_checkpoint(tmp_path / "checkpoint.pt", model)
    loaded, sha = load_checkpoint(path)
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest()
    assert not loaded.training and loaded.config == model.config
    want = model.state_dict()
    got = loaded.state_dict()
    assert set(got) == set(want) and all(torch.equal(got[k], want[k]) for k in want)
    assert build_metadata(loaded.config, checkpoint_sha256=sha)["checkpoint_sha256"] == sha
    # DataParallel checkpoints ("module." prefix) load too; another file, another hash.
    path2 = save_checkpoint(tmp_path / "dp.pt", model, prefix="module.")
    loaded2, sha2 = load_checkpoint(path2)
    assert sha2 == hashlib.sha256(path2.read_bytes()).hexdigest() != sha
    assert torch.equal(loaded2.bev_out.weight, model.bev_out.weight)


def test_load_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"absent\.pt: no such checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match=r"junk\.pt: not a readable torch checkpoint"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": {}}, other)
    with pytest.raises(ValueError, match=r"other\.pt: not a SCAN checkpoint"):
        load_checkpoint(other)


# ----- the training-only head ---------------------------------------------------------------------


def value_key(a: np.ndarray) -> tuple:
    """Order-free fingerprint of a tensor's values (finds it transposed or reshaped too)."""
    return (a.size, np.sort(a.astype(np.float32).ravel()).tobytes())


def test_training_head_is_not_in_the_graph(proto, exported_small):
    model = exported_small.model
    inits = [numpy_helper.to_array(t) for t in proto.graph.initializer]
    keys = {value_key(a) for a in inits}
    params = dict(model.named_parameters())
    mss = {n: p for n, p in params.items() if n.startswith("mss_")}
    assert mss, "the model has a multi-scale supervision head"
    for name, p in mss.items():
        if p.numel() > 1 and torch.unique(p).numel() > 1:  # constants (BN init) are not fingerprints
            assert value_key(p.detach().numpy()) not in keys, f"{name} is in the exported graph"
    # Control: same-shaped inference weights are found by the same fingerprint (in their exported,
    # BatchNorm-folded form).
    from scan.export.onnx_export import fold_batchnorm

    folded = dict(fold_batchnorm(model).named_parameters())
    for name in ("semantic_head.1.weight", "blocks.1.ssc.0.conv.weight"):
        assert value_key(folded[name].detach().numpy()) in keys, name
    # And by count: the graph holds no more numbers than the inference parameters and buffers.
    buffers = sum(b.numel() for n, b in model.named_buffers() if not n.startswith("mss_"))
    stored = sum(a.size for a in inits)
    assert parameter_count(model) - parameter_count(model, inference_only=True) == sum(p.numel() for p in mss.values())
    assert stored <= parameter_count(model, inference_only=True) + buffers


# ----- scan-export --------------------------------------------------------------------------------


def test_cli_needs_exactly_one_source(tmp_path):
    runner = CliRunner()
    r = runner.invoke(export_main, ["-o", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2 and "exactly one of --checkpoint" in r.output
    ckpt = tmp_path / "c.pt"
    ckpt.write_bytes(b"x")
    r = runner.invoke(export_main, ["--checkpoint", str(ckpt), "--random-init", "-o", str(tmp_path / "m.onnx")])
    assert r.exit_code == 2 and "exactly one of" in r.output
    assert not (tmp_path / "m.onnx").exists()


def test_cli_bad_checkpoint(tmp_path):
    runner = CliRunner()
    out = tmp_path / "m.onnx"
    missing = tmp_path / "missing.pt"
    r = runner.invoke(export_main, ["--checkpoint", str(missing), "-o", str(out)])
    assert r.exit_code == 1, r.output
    assert f"{missing}: no such checkpoint" in r.output
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 64)
    r = runner.invoke(export_main, ["--checkpoint", str(junk), "-o", str(out)])
    assert r.exit_code == 1 and f"{junk}: not a readable torch checkpoint" in r.output
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["junk.pt"]


@pytest.mark.slow
def test_cli_random_init_with_verify(tmp_path):
    """``scan-export --random-init --config small -o X --verify`` (exports again: ~1 min)."""
    out = tmp_path / "small.onnx"
    r = CliRunner().invoke(export_main, ["--random-init", "--config", "small", "-o", str(out), "--verify"])
    assert r.exit_code == 0, r.output
    assert "parity: 3 scans" in r.output and f"wrote {out}" in r.output
    meta = metadata(onnx.load(str(out)))
    assert ScanConfig.from_dict(meta["config"]) == ScanConfig.small() and meta["checkpoint_sha256"] is None
    assert Predictor(out).config == ScanConfig.small()


@pytest.mark.slow
def test_cli_checkpoint_export_records_its_hash(tmp_path, exported_small):
    ckpt = save_checkpoint(tmp_path / "checkpoint.pt", exported_small.model)
    out = tmp_path / "from_ckpt.onnx"
    r = CliRunner().invoke(export_main, ["--checkpoint", str(ckpt), "-o", str(out)])
    assert r.exit_code == 0, r.output
    meta = metadata(onnx.load(str(out)))
    assert meta["checkpoint_sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    # Same weights as the session file: the initializers are equal.
    a = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(out)).graph.initializer}
    b = {t.name: numpy_helper.to_array(t) for t in onnx.load(str(exported_small.onnx_path)).graph.initializer}
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_fold_batchnorm_keeps_the_function(tiny_scans) -> None:
    """Folding eval-mode BatchNorms into the preceding linear maps changes outputs only by rounding."""
    import torch

    from scan.export.onnx_export import fold_batchnorm
    from helpers import feeds_to_torch
    from scan.model import ScanModel
    from scan.runtime.config import ScanConfig
    from scan.runtime.preprocess import preprocess

    torch.manual_seed(3)
    model = ScanModel(ScanConfig.small()).eval()
    gen = torch.Generator().manual_seed(4)
    n_bn = 0
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):  # non-trivial statistics, so folding has work to do
            n_bn += 1
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen) * 0.3)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen) * 0.1)
    folded = fold_batchnorm(model)
    assert n_bn > 0
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in model.modules())  # the original is untouched
    feeds = feeds_to_torch(preprocess(tiny_scans[0], model.config).feeds)
    with torch.no_grad():
        a, b = model(feeds), folded(feeds)
    for name in ("semantic_logits", "offsets", "heatmap"):
        torch.testing.assert_close(b[name], a[name], rtol=1e-4, atol=1e-5)


def test_erf_gelu_equals_torch_gelu() -> None:
    """The export's GELU is torch's exact GELU (oracle: ``F.gelu`` in float64)."""
    from scan.export.onnx_export import ErfGelu, fusable_activations

    x = torch.linspace(-8, 8, 4001, dtype=torch.float64)
    torch.testing.assert_close(ErfGelu()(x), torch.nn.functional.gelu(x), rtol=0, atol=1e-15)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.GELU(approximate="tanh"))
    fusable_activations(net)
    assert isinstance(net[1], ErfGelu) and isinstance(net[2], torch.nn.GELU)  # tanh GELU is another function


def test_onnxruntime_fuses_the_feed_forward_gelu(tmp_path, exported_small) -> None:
    """No Erf is left after onnxruntime's graph optimisation: the GELU pattern was recognised."""
    import onnxruntime as ort

    proto = onnx.load(str(exported_small.onnx_path))
    assert any(n.op_type == "Erf" for n in proto.graph.node)  # the exported graph is standard ONNX
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(exported_small.onnx_path), options, providers=["CPUExecutionProvider"])
    optimized = onnx.load(str(tmp_path / "optimized.onnx"))
    assert not any(n.op_type == "Erf" for n in optimized.graph.node)
    assert any(n.op_type == "Gelu" for n in optimized.graph.node)


def test_parity_labels_are_compared_up_to_instance_numbering():
    """Two sides that number the same two cars 5, 2 and 1, 7 agree; a point moved to the other car,
    or another class, does not (hand-worked)."""
    car, road = 10, 40
    a = np.array([car | 5 << 16, road, car | 2 << 16, car | 5 << 16, road, car | 2 << 16], np.uint32)
    b = np.array([car | 1 << 16, road, car | 7 << 16, car | 1 << 16, road, car | 7 << 16], np.uint32)
    np.testing.assert_array_equal(_first_seen_ids(a) >> 16, [1, 0, 2, 1, 0, 2])
    np.testing.assert_array_equal(_first_seen_ids(a), _first_seen_ids(b))
    moved = b.copy()
    moved[3] = car | 7 << 16
    assert (_first_seen_ids(a) != _first_seen_ids(moved)).sum() == 1
    other_class = b.copy()
    other_class[1] = 48
    assert (_first_seen_ids(a) != _first_seen_ids(other_class)).sum() == 1
