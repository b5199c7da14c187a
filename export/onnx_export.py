"""torch → ONNX export of the SCAN inference graph, its metadata, and parity verification."""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

import scan
from scan.model import ScanModel, graph_form
from scan.runtime import contract
from scan.runtime.config import ScanConfig
from scan.runtime.contract import BEV, CONTRACT_VERSION, input_names, input_specs, output_names
from scan.runtime.io import atomic_write
from scan.runtime.labels import class_tables
from scan.runtime.metadata import METADATA_KEY, input_section
from scan.runtime.preprocess import preprocess

logger = logging.getLogger(__name__)

OPSET = 18
#: Parity tolerances (absolute) between torch and onnxruntime.
TOL_LOGITS = 1e-4
TOL_OFFSETS = 1e-4
TOL_HEATMAP = 1e-5
TOL_PROBABILITY = 1e-5
MIN_ARGMAX_AGREEMENT = 0.9999
MIN_PANOPTIC_AGREEMENT = 0.999


class _ContractSignature(torch.nn.Module):
    """The model with the contract's tensors as positional inputs and a tuple of outputs (for export)."""

    def __init__(self, model: ScanModel) -> None:
        super().__init__()
        self.model = model
        self.names = input_names(model.config)
        self.outputs = output_names(model.config)

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(dict(zip(self.names, tensors)))
        return tuple(out[n] for n in self.outputs)


def _bn_affine(bn: torch.nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Eval-mode BatchNorm as ``y = a * x + b``: (a, b), each [C]."""
    a = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return a, bn.bias - bn.running_mean * a


def _scale_linear(lin: torch.nn.Linear, a: torch.Tensor, b: torch.Tensor | None) -> torch.nn.Linear:
    """A Linear computing ``a * lin(x) + b`` (b None: no shift)."""
    out = torch.nn.Linear(lin.in_features, lin.out_features, bias=lin.bias is not None or b is not None)
    out.weight.copy_(lin.weight * a[:, None])
    if out.bias is not None:
        base = lin.bias * a if lin.bias is not None else torch.zeros_like(a)
        out.bias.copy_(base + (b if b is not None else 0))
    return out


@torch.no_grad()
def fold_batchnorm(model: ScanModel) -> ScanModel:
    """A copy of an eval-mode model with every BatchNorm folded into the linear map before it.

    BatchNorm after Linear, after a submanifold convolution, and after the split projections
    (``W_p f + gather(W_v v)``, ``Σ W_i p_i + gather(W_A a)``) is an affine map per channel, so it
    moves into those weights and biases: the graph loses one pass over every [N, C] and [M, C]
    tensor it normalised. Same function up to float rounding (parity tests hold for the folded graph).
    """
    from scan.model import SSC, DualBlock, SubMConv

    folded = copy.deepcopy(model).eval()
    for module in list(folded.modules()):
        if isinstance(module, torch.nn.Sequential):
            for i in range(len(module) - 1):
                lin, bn = module[i], module[i + 1]
                if isinstance(lin, torch.nn.Linear) and isinstance(bn, torch.nn.BatchNorm1d):
                    a, b = _bn_affine(bn)
                    module[i] = _scale_linear(lin, a, b)
                    module[i + 1] = torch.nn.Identity()
        elif isinstance(module, SSC):
            a, b = _bn_affine(module.norm)
            conv: SubMConv = module.conv
            conv.weight.mul_(a[None, None, :])
            conv.bias = torch.nn.Parameter(b.clone() if conv.bias is None else conv.bias * a + b)
            module.norm = torch.nn.Identity()
        elif isinstance(module, DualBlock):
            a, b = _bn_affine(module.out_norm)
            module.out_point = _scale_linear(module.out_point, a, None)
            module.out_voxel = _scale_linear(module.out_voxel, a, b)
            module.out_norm = torch.nn.Identity()
    a, b = _bn_affine(folded.fuse_norm)
    folded.fuse_points = torch.nn.ModuleList(_scale_linear(lin, a, None) for lin in folded.fuse_points)
    folded.fuse_attention = _scale_linear(folded.fuse_attention, a, b)
    folded.fuse_norm = torch.nn.Identity()
    return folded


class ErfGelu(torch.nn.Module):
    """Exact (erf) GELU written as ``x * 0.5 * (1 + erf(x / √2))``, the same function as ``nn.GELU()``.

    The exporter lowers ``nn.GELU`` at opset 18 to Div, Erf, Add and two Muls in an order that
    onnxruntime's Gelu fusion does not match (five passes over the [M, 4C] feed-forward tensor);
    written this way the five become one fused Gelu kernel.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * 0.5 * (1.0 + torch.erf(x / math.sqrt(2.0)))


def fusable_activations(model: torch.nn.Module) -> torch.nn.Module:
    """Replace every exact ``nn.GELU`` in ``model`` (in place) by ``ErfGelu``; returns the model."""
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            if isinstance(child, torch.nn.GELU) and child.approximate == "none":
                setattr(module, name, ErfGelu())
    return model


def example_feeds(config: ScanConfig, seed: int = 0) -> dict[str, np.ndarray]:
    """Valid-shaped contract arrays whose every dynamic size is >= 2 and distinct, for tracing.

    torch.export specialises dimensions whose example size is 0 or 1, and may tie dimensions that
    happen to be equal, so real scans (with empty buckets) make poor tracing examples. Values are
    in-range row indices; their geometry is meaningless, which tracing does not need.
    """
    rng = np.random.default_rng(seed)
    specs = input_specs(config)
    n_scales = len(config.scales)
    # Row counts are large and distinct so that tables (small, distinct sizes from 2 up) fit in them.
    sizes: dict[str, int] = {"N": 60001, "MB": 10001}
    sizes.update({f"M{k}": 30001 + 1001 * k for k in range(n_scales)})
    next_size = [2]

    def size(sym: str) -> int:
        if sym not in sizes:
            sizes[sym] = next_size[0]
            next_size[0] += 1
        return sizes[sym]

    shapes = {s.name: tuple(size(d) if isinstance(d, str) else d for d in s.shape) for s in specs}

    def rows(name: str, hi: int) -> np.ndarray:
        return rng.integers(0, hi, size=shapes[name], dtype=np.int64)

    feeds = {s.name: rng.standard_normal(shapes[s.name]).astype(np.float32)
             for s in specs if s.dtype == "float32"}
    for k in range(n_scales):
        feeds[contract.point_to_voxel(k)] = rows(contract.point_to_voxel(k), sizes[f"M{k}"])
    pools = [(contract.points_pool(config), "N", "M0")]
    pools += [(contract.chain_pool(config, k), f"M{k - 1}", f"M{k}") for k in range(1, n_scales)]
    pools += [(contract.bev_pool(config), f"M{n_scales - 1}", "MB")]
    for tables, src, dest in pools:
        for name in tables.buckets:
            feeds[name] = rows(name, sizes[src])
        # The order indexes the concatenated bucket outputs.
        total = sum(shapes[name][0] for name in tables.buckets)
        feeds[tables.order] = rng.integers(0, total, size=sizes[dest], dtype=np.int64)
    grids = [(contract.kernel_map(k), f"M{k}") for k in range(n_scales)] + [(contract.kernel_map(BEV), "MB")]
    for kmap, vox in grids:
        feeds[kmap.pairs] = rows(kmap.pairs, sizes[vox])
        not_centre = np.array([i for i in range(len(kmap.offsets)) if i != kmap.centre], np.int64)
        feeds[kmap.chunk_offset] = rng.choice(not_centre, size=shapes[kmap.chunk_offset])
        products = sizes[f"B{kmap.prefix}"] * sizes[f"Q{kmap.prefix}"]
        for name in kmap.buckets:
            feeds[name] = rows(name, products)
        if sum(shapes[name][0] for name in kmap.buckets) > sizes[vox]:
            raise ValueError(f"cannot make tracing examples for this config: the {kmap.prefix} buckets "
                             f"need more rows than its {sizes[vox]} example voxels")
    return {s.name: feeds[s.name] for s in specs}


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_checkpoint(path: str | os.PathLike) -> tuple[ScanModel, str]:
    """Load a checkpoint (training, or a weights file: a dict with ``model`` or ``state_dict`` and
    ``config``) with ``scan.checkpoint``, which runs no code from the file.

    Returns (model in eval mode, the file's SHA-256). Raises ValueError naming the file when it is
    not a SCAN checkpoint.
    """
    from scan.checkpoint import load_model

    return load_model(path), file_sha256(path)


def build_metadata(config: ScanConfig, *, checkpoint_sha256: str | None,
                   extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON metadata written into the model file (``extra`` adds or replaces top-level entries)."""
    return {
        "contract_version": CONTRACT_VERSION,
        "config": config.to_dict(),
        "class_tables": class_tables(config.num_classes),
        # Provenance, for people and ``scan-infer --info``; the runtime reads the contract version,
        # the config, the class tables and the input section. The graph's input and output names
        # are in the graph.
        "input": input_section(config),
        "package": {"name": "scan-lps", "version": scan.__version__},
        "torch_version": torch.__version__,
        "onnx_opset": OPSET,
        "checkpoint_sha256": checkpoint_sha256,
        **(extra or {}),
    }


def export_onnx(model: ScanModel, out: str | os.PathLike, *, checkpoint_sha256: str | None = None,
                extra_metadata: dict[str, Any] | None = None) -> Path:
    """Export ``model``'s inference graph to one self-contained ONNX file at ``out`` (atomically).

    The graph is the backbone, attention and the three inference heads (the training-only
    multi-scale supervision head is not traced in eval mode). Every point, voxel, pair and bucket
    count is dynamic. Raises RuntimeError when the result breaks a rule of the contract (non-standard
    domain, ScatterND with a reduction, checker failure).
    """
    out = Path(out)
    model = model.eval()
    config = model.config
    wrapper = _ContractSignature(fusable_activations(fold_batchnorm(model))).eval()
    ex = example_feeds(config)
    names = input_names(config)
    args = tuple(torch.from_numpy(ex[n]) for n in names)
    dims = tuple({i: torch.export.Dim.AUTO for i, d in enumerate(s.shape) if isinstance(d, str)}
                 for s in input_specs(config))
    logger.info("tracing the SCAN graph (%d inputs)", len(names))
    with torch.no_grad(), graph_form(wrapper):
        program = torch.onnx.export(wrapper, args, None, dynamo=True, dynamic_shapes=(dims,),
                                    input_names=names, output_names=output_names(config),
                                    opset_version=OPSET, verbose=False)
    proto = program.model_proto
    meta = build_metadata(config, checkpoint_sha256=checkpoint_sha256, extra=extra_metadata)
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta, sort_keys=True)
    check_graph_rules(proto)

    def write(tmp: Path) -> None:
        onnx.save_model(proto, str(tmp), save_as_external_data=False)
        onnx.checker.check_model(str(tmp), full_check=True)

    atomic_write(out, write)
    logger.info("wrote %s (%.1f MB)", out, out.stat().st_size / 1e6)
    return out


def check_graph_rules(proto: onnx.ModelProto) -> None:
    """Standard ONNX domain only, no ScatterND/ScatterElements with a reduction, opset >= 18."""
    opset = {o.domain: o.version for o in proto.opset_import}
    if opset.get("", 0) < 18:
        raise RuntimeError(f"exported opset {opset.get('')} < 18")
    for node in all_nodes(proto.graph):
        if node.domain not in ("", "ai.onnx"):
            raise RuntimeError(f"node {node.name} uses non-standard domain {node.domain!r}")
        if node.op_type in ("ScatterND", "ScatterElements"):
            red = [a for a in node.attribute if a.name == "reduction"]
            if red and red[0].s not in (b"", b"none"):
                raise RuntimeError(f"node {node.name}: {node.op_type} with reduction {red[0].s!r} is forbidden")
    if proto.functions:
        raise RuntimeError("exported graph has local functions; inline them")


def all_nodes(graph: onnx.GraphProto):
    """Every node of a graph, including those of If/Loop/Scan subgraphs."""
    for node in graph.node:
        yield node
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                yield from all_nodes(attr.g)
            elif attr.type == onnx.AttributeProto.GRAPHS:
                for g in attr.graphs:
                    yield from all_nodes(g)


@dataclass(frozen=True)
class ParityReport:
    """Worst differences between torch and onnxruntime over the verified scans (those with in-range points)."""

    scans: int
    max_abs_logits: float
    max_abs_offsets: float
    max_abs_heatmap: float
    argmax_agreement: float
    panoptic_agreement: float
    max_abs_probability: float = 0.0

    @property
    def ok(self) -> bool:
        return (self.max_abs_logits <= TOL_LOGITS and self.max_abs_offsets <= TOL_OFFSETS
                and self.max_abs_heatmap <= TOL_HEATMAP and self.max_abs_probability <= TOL_PROBABILITY
                and self.argmax_agreement >= MIN_ARGMAX_AGREEMENT
                and self.panoptic_agreement >= MIN_PANOPTIC_AGREEMENT)

    def describe(self) -> str:
        return (f"{self.scans} scans: max |Δ| logits {self.max_abs_logits:.2e} (tol {TOL_LOGITS:g}), "
                f"offsets {self.max_abs_offsets:.2e} (tol {TOL_OFFSETS:g}), heatmap "
                f"{self.max_abs_heatmap:.2e} (tol {TOL_HEATMAP:g}), class probability "
                f"{self.max_abs_probability:.2e} (tol {TOL_PROBABILITY:g}); semantic argmax agreement "
                f"{self.argmax_agreement:.6f} (min {MIN_ARGMAX_AGREEMENT}), panoptic label agreement "
                f"{self.panoptic_agreement:.6f} (min {MIN_PANOPTIC_AGREEMENT})")


def _first_seen_ids(labels: np.ndarray) -> np.ndarray:
    """Packed labels uint32[N] with the instance ids (upper 16 bits, 0 = none) renumbered 1, 2, ...
    in the order of each instance's first point; the classes are kept."""
    inst = labels >> 16
    ids, first = np.unique(inst, return_index=True)
    by_first = np.argsort(first, kind="stable")
    by_first = by_first[ids[by_first] != 0]
    new_id = np.zeros(ids.shape[0], np.uint32)
    new_id[by_first] = np.arange(1, by_first.shape[0] + 1, dtype=np.uint32)
    return (labels & np.uint32(0xFFFF)) | (np.take(new_id, np.searchsorted(ids, inst)) << np.uint32(16))


def verify_parity(model: ScanModel, onnx_path: str | os.PathLike, scans: list[np.ndarray], *,
                  threads: int = 2) -> ParityReport:
    """Run torch and onnxruntime on ``scans`` (float32[N, 4] each) and measure their agreement.

    Compares the graph outputs, the semantic argmax (each side's own ``semantic_argmax`` output; the
    logits' argmax for a contract-v2 file), and the final packed panoptic labels (both sides' outputs
    post-processed by the same numpy code), with each side's instances numbered in the order of their
    first point: two centroids whose scores tie to float rounding may be numbered the other way round
    by the two sides, which changes no segment.
    """
    from scan.runtime.predictor import Predictor, labels_from_outputs

    predictor = Predictor(onnx_path, threads=threads)
    config = predictor.config
    model = model.eval()
    worst = dict(logits=0.0, offsets=0.0, heatmap=0.0, probability=0.0)
    agree = tot = pan_agree = compared = 0
    for points in scans:
        prep = preprocess(points, config)
        if prep.in_range.shape[0] == 0:
            continue
        compared += 1
        ort_out = predictor.run_graph(prep.feeds)
        with torch.no_grad():
            t_out = model({k: torch.from_numpy(v) for k, v in prep.feeds.items()})
        t_out = {k: v.numpy() for k, v in t_out.items()}
        worst["logits"] = max(worst["logits"],
                              float(np.abs(ort_out["semantic_logits"] - t_out["semantic_logits"]).max()))
        worst["offsets"] = max(worst["offsets"], float(np.abs(ort_out["offsets"] - t_out["offsets"]).max()))
        if ort_out["heatmap"].size:
            worst["heatmap"] = max(worst["heatmap"], float(np.abs(ort_out["heatmap"] - t_out["heatmap"]).max()))
        if "semantic_argmax" in ort_out:
            worst["probability"] = max(worst["probability"], float(np.abs(
                ort_out["semantic_probability"] - t_out["semantic_probability"]).max()))
            agree += int((ort_out["semantic_argmax"] == t_out["semantic_argmax"]).sum())
        else:  # a contract-v2 file: no argmax output, compare the logits' argmaxes
            agree += int((ort_out["semantic_logits"].argmax(1) == t_out["semantic_argmax"]).sum())
            t_out = {k: v for k, v in t_out.items() if k not in ("semantic_argmax", "semantic_probability")}
        tot += prep.in_range.shape[0]
        la = labels_from_outputs(points.shape[0], prep, ort_out, config, dataset=predictor.dataset).labels
        lb = labels_from_outputs(points.shape[0], prep, t_out, config, dataset=predictor.dataset).labels
        pan_agree += int((_first_seen_ids(la) == _first_seen_ids(lb))[prep.in_range].sum())
    return ParityReport(scans=compared, max_abs_logits=worst["logits"], max_abs_offsets=worst["offsets"],
                        max_abs_heatmap=worst["heatmap"], argmax_agreement=agree / max(tot, 1),
                        panoptic_agreement=pan_agree / max(tot, 1), max_abs_probability=worst["probability"])
