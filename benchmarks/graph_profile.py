"""Where the graph's time goes: an onnxruntime profile per op type and per submanifold layer.

A study, not part of the package: it reads onnxruntime's profile of a SCAN model on one scan, sums
the node times per op type and per ``SubMConv`` layer (attributed through the node metadata torch's
exporter writes), counts each layer's useful work (2 · C_in · C_out per existing neighbour pair,
centre included) and the FLOP of every matrix product from the profiled shapes, and sets them
against the machine's sgemm rate measured in the same run (``sgemm.py``)::

    python benchmarks/graph_profile.py SCAN.bin -m model.onnx --threads 2 --runs 3 [--json out.json]

Needs the ``export`` extra (onnx) besides the runtime.
"""

from __future__ import annotations

import ast
import bisect
import json
import logging
import math
import os
import statistics
import tempfile
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from scan.runtime import contract
from scan.runtime.config import ScanConfig
from scan.runtime.contract import BEV
from scan.runtime.io import read_bin
from scan.runtime.preprocess import preprocess
from scan.runtime.session import open_model
from sgemm import measure_sgemm  # the sibling script (a script's folder is first on sys.path)

logger = logging.getLogger("scan.benchmarks.graph_profile")

#: Node types that are matrix products (onnxruntime's fused forms included).
MATMUL_OPS = ("MatMul", "Gemm", "FusedMatMul", "FusedGemm")


@dataclass(frozen=True)
class ConvLayer:
    """One submanifold convolution of the exported graph.

    name: torch module path (``blocks.0.ssc.1.conv``); grid: its kernel map's scale index or ``BEV``.
    """

    name: str
    grid: int | str
    in_channels: int
    out_channels: int


def conv_layers(config: ScanConfig) -> list[ConvLayer]:
    """The SubMConv layers of ``ScanModel(config)``'s inference graph, in execution order.

    Mirrors ``scan.model.ScanModel`` without importing torch (the training-only multi-scale
    supervision head is not in the graph); the tests check it against the torch modules.
    """
    c = config.channels
    layers = []
    for i, scale in enumerate(config.block_scales):
        k = config.scales.index(scale)
        layers += [ConvLayer(f"blocks.{i}.ssc.{j}.conv", k, c, c) for j in range(config.ssc_per_block)]
    layers += [ConvLayer(f"bev_ssc.{j}.conv", BEV, c, c) for j in range(config.bev_ssc_layers)]
    return layers


def grid_rows(feeds: dict[str, np.ndarray], config: ScanConfig, grid: int | str) -> int:
    """Active sites M of a convolution grid: the rows its pooling map produces."""
    tables = contract.bev_pool(config) if grid == BEV else contract.scale_pools(config, int(grid))[-1]
    return int(feeds[tables.order].shape[0])


def grid_pairs(feeds: dict[str, np.ndarray], grid: int | str) -> int:
    """Existing (output, input) neighbour pairs of a grid over its non-centre offsets.

    Counted from the buckets, which name every real pair's product once (the chunked pair table
    also holds padding).
    """
    return int(sum(feeds[name].size for name in contract.kernel_map(grid).buckets))


def useful_flop(feeds: dict[str, np.ndarray], config: ScanConfig, layer: ConvLayer) -> int:
    """Useful work of one layer: 2 · C_in · C_out · (M centre products + Σ neighbour pairs)."""
    pairs = grid_rows(feeds, config, layer.grid) + grid_pairs(feeds, layer.grid)
    return 2 * layer.in_channels * layer.out_channels * pairs


def node_layers(model_path: str | os.PathLike) -> dict[str, str]:
    """ONNX node name → torch module path of the SubMConv it belongs to (nodes of no SubMConv absent).

    Read from the node metadata the torch dynamo exporter writes: ``pkg.torch.onnx.name_scopes``
    (module paths from the root, the export wrapper's ``model.`` first) and
    ``pkg.torch.onnx.class_hierarchy`` (their classes, one per scope).
    """
    import onnx

    proto = onnx.load(str(model_path), load_external_data=False)
    out: dict[str, str] = {}
    for node in proto.graph.node:
        props = {p.key: p.value for p in node.metadata_props}
        if "pkg.torch.onnx.name_scopes" not in props or "pkg.torch.onnx.class_hierarchy" not in props:
            continue
        try:
            scopes = ast.literal_eval(props["pkg.torch.onnx.name_scopes"])
            classes = ast.literal_eval(props["pkg.torch.onnx.class_hierarchy"])
        except (ValueError, SyntaxError):
            continue
        for scope, cls in zip(scopes, classes):
            if str(cls).endswith(".SubMConv"):
                out[node.name] = str(scope).removeprefix("model.")
    return out


def original_node_name(profiled: str) -> str:
    """The graph node an onnxruntime profile entry comes from (fused nodes keep the first one's name).

    Fusions are named ``fused <node>`` or ``<node>/<FusionName>``.
    """
    return profiled.removeprefix("fused ").split("/")[0]


def parse_profile(events: list[dict[str, Any]], *, skip_runs: int = 1) -> dict[str, Any]:
    """Node times of an onnxruntime profile (chrome trace JSON), per run.

    Runs are the ``model_run`` events; node events (``*_kernel_time``) belong to the run whose window
    holds them; the first ``skip_runs`` runs (allocation, caches) are dropped.
    Returns {"runs": int, "model_run_ms": [per run], "nodes": {profiled name: (op type, [ms per run])},
    "shapes": {profiled name: (input shapes, output shapes)}}, shapes as lists of dims (onnxruntime
    lists no initializer among the inputs).
    """
    runs = sorted((e["ts"], e["ts"] + e["dur"]) for e in events
                  if e.get("cat") == "Session" and e.get("name") == "model_run")
    runs = runs[skip_runs:]
    starts = [r[0] for r in runs]
    nodes: dict[str, tuple[str, list[float]]] = {}
    shapes: dict[str, tuple[list[list[int]], list[list[int]]]] = {}
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        i = bisect.bisect_right(starts, e["ts"]) - 1
        if i < 0 or e["ts"] > runs[i][1]:
            continue  # a skipped run
        name = e["name"][: -len("_kernel_time")]
        args = e.get("args", {})
        op, per_run = nodes.setdefault(name, (args.get("op_name", "?"), [0.0] * len(runs)))
        per_run[i] += e["dur"] / 1e3
        if name not in shapes:
            shapes[name] = tuple([list(next(iter(d.values()))) for d in args.get(key, []) if d]
                                 for key in ("input_type_shape", "output_type_shape"))
    return {"runs": len(runs), "model_run_ms": [(b - a) / 1e3 for a, b in runs], "nodes": nodes,
            "shapes": shapes}


def matmul_flop(op: str, inputs: Sequence[Sequence[int]], outputs: Sequence[Sequence[int]]) -> int:
    """Multiply-adds × 2 of one matrix-product node from its profiled shapes; 0 for other nodes.

    FLOP = 2 · (elements of the output) · K. K comes from the first input A, which is [..., M, K] or,
    transposed, [..., K, M], with M the output's second-to-last size: A[-1] when A[-2] = M (if A is
    square both readings agree), else A[-2]. The second input is often an initializer, which the
    profile does not list, so it is not needed.
    """
    if op not in MATMUL_OPS or not inputs or not outputs or not inputs[0] or not outputs[0]:
        return 0
    a, y = inputs[0], outputs[0]
    if len(a) == 1:
        k = a[0]
    elif len(y) >= 2 and a[-2] == y[-2]:
        k = a[-1]
    else:
        k = a[-2]
    return 2 * math.prod(y) * int(k)


def _profiled_node_ms(model_path: str | os.PathLike, feeds: dict[str, np.ndarray], *, threads: int, runs: int,
                      spin: bool) -> dict[str, Any]:
    """``parse_profile`` of ``runs`` profiled runs after one warm-up, in a session of its own."""
    with tempfile.TemporaryDirectory(prefix="scan-profile-") as tmp:
        opened = open_model(model_path, threads=threads, spin=spin, profile_prefix=str(Path(tmp) / "profile"))
        names = contract.output_names(opened.config)
        for _ in range(runs + 1):
            opened.session.run(names, feeds)
        with open(opened.session.end_profiling()) as f:
            return parse_profile(json.load(f), skip_runs=1)


def _layer_rows(node_ms: dict[str, tuple[str, float]], layer_of: dict[str, str], feeds: dict[str, np.ndarray],
                config: ScanConfig, total: float) -> list[dict[str, Any]]:
    """One row per SubMConv layer: its profiled nodes' time and its useful GFLOP/s."""
    by_layer: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    for name, (_, ms) in node_ms.items():
        layer = layer_of.get(original_node_name(name))
        if layer is not None:
            by_layer[layer][0] += ms
            by_layer[layer][1] += 1
    rows = []
    for layer in conv_layers(config):
        ms, k = by_layer.get(layer.name, (0.0, 0))
        if k == 0:
            logger.warning("no profiled node is attributed to %s", layer.name)
        flop = useful_flop(feeds, config, layer)
        rows.append({
            "layer": layer.name, "grid": contract.kernel_map(layer.grid).prefix, "in_channels": layer.in_channels,
            "out_channels": layer.out_channels, "sites": grid_rows(feeds, config, layer.grid),
            "neighbour_pairs": grid_pairs(feeds, layer.grid), "useful_flop": flop, "ms": ms, "nodes": int(k),
            "useful_gflops": flop / (ms * 1e6) if ms > 0 else None,
            "fraction": ms / total if total else 0.0})
    return rows


def profile_graph(model_path: str | os.PathLike, feeds: dict[str, np.ndarray], config: ScanConfig, *,
                  threads: int, runs: int, spin: bool = True) -> dict[str, Any]:
    """Per-op-type and per-SubMConv-layer times (ms, median over ``runs`` profiled runs).

    Each layer's useful GFLOP/s is ``useful_flop`` over the summed time of the nodes the exporter
    attributes to it; ``matmul_flop`` sums every matrix product of the graph.
    """
    layer_of = node_layers(model_path)
    if not layer_of:
        logger.warning("%s: nodes carry no torch module metadata; no per-layer profile", model_path)
    prof = _profiled_node_ms(model_path, feeds, threads=threads, runs=runs, spin=spin)
    node_ms = {n: (op, statistics.median(t)) for n, (op, t) in prof["nodes"].items()}
    total = sum(ms for _, ms in node_ms.values())
    by_op: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    for op, ms in node_ms.values():
        by_op[op][0] += ms
        by_op[op][1] += 1
    op_rows = [{"op_type": op, "ms": ms, "nodes": int(k), "fraction": ms / total if total else 0.0}
               for op, (ms, k) in sorted(by_op.items(), key=lambda kv: -kv[1][0])]
    layer_rows = _layer_rows(node_ms, layer_of, feeds, config, total)
    conv_ms = sum(r["ms"] for r in layer_rows)
    conv_flop = sum(r["useful_flop"] for r in layer_rows)
    return {
        "threads": threads, "runs": prof["runs"],
        "model_run_ms": statistics.median(prof["model_run_ms"]), "node_total_ms": total,
        "op_types": op_rows, "layers": layer_rows, "conv_ms": conv_ms, "conv_useful_flop": conv_flop,
        "conv_fraction": conv_ms / total if total else 0.0,
        "conv_useful_gflops": conv_flop / (conv_ms * 1e6) if conv_ms > 0 else None,
        "matmul_flop": sum(matmul_flop(op, *prof["shapes"].get(n, ([], []))) for n, (op, _) in node_ms.items()),
    }


def format_profile(p: dict[str, Any], sgemm_gflops: float, *, top_ops: int = 12) -> str:
    """The tables of a ``profile_graph`` result, with the convolutions' efficiency against sgemm."""
    lines = [f"profile @{p['threads']} threads ({p['runs']} runs, median per node): model_run "
             f"{p['model_run_ms']:.1f} ms, node total {p['node_total_ms']:.1f} ms",
             f"{'op type':<22}{'ms':>9}{'share':>8}{'nodes':>7}"]
    lines += [f"{r['op_type']:<22}{r['ms']:>9.2f}{r['fraction']:>8.1%}{r['nodes']:>7}" for r in p["op_types"][:top_ops]]
    lines += ["", f"{'SubMConv layer':<22}{'grid':<10}{'sites':>8}{'pairs':>10}{'GFLOP':>8}{'ms':>9}"
                  f"{'GFLOP/s':>9}{'share':>8}"]
    for r in p["layers"]:
        gf = "—" if r["useful_gflops"] is None else f"{r['useful_gflops']:.1f}"
        lines.append(f"{r['layer']:<22}{r['grid']:<10}{r['sites']:>8}{r['neighbour_pairs']:>10}"
                     f"{r['useful_flop'] / 1e9:>8.3f}{r['ms']:>9.2f}{gf:>9}{r['fraction']:>8.1%}")
    conv = p["conv_useful_gflops"]
    lines.append(f"{'all SubMConv':<40}{p['conv_useful_flop'] / 1e9:>18.3f}{p['conv_ms']:>9.2f}"
                 f"{'—' if conv is None else format(conv, '.1f'):>9}{p['conv_fraction']:>8.1%}")
    lines.append("")
    if conv:
        lines.append(f"convolutions: {conv:.1f} useful GFLOP/s = {conv / sgemm_gflops:.1%} of sgemm "
                     f"({sgemm_gflops:.1f} GFLOP/s)")
    lines.append(f"matrix products in the graph: {p['matmul_flop'] / 1e9:.2f} GFLOP; at the sgemm rate they alone "
                 f"take {p['matmul_flop'] / (sgemm_gflops * 1e6):.1f} ms of the profiled {p['model_run_ms']:.1f} ms")
    return "\n".join(lines)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("scan_file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("-m", "--model", "model_path", required=True,
              type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--threads", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--runs", type=click.IntRange(min=1), default=3, show_default=True,
              help="Profiled runs after one warm-up.")
@click.option("--passive", is_flag=True, help="Idle threads sleep at once (allow_spinning=0).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path))
def main(scan_file: Path, model_path: Path, threads: int, runs: int, passive: bool, json_path: Path | None) -> None:
    """Profile MODEL on SCAN_FILE per op type and per submanifold layer, against this CPU's sgemm."""
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    config = open_model(model_path).config
    prep = preprocess(read_bin(scan_file), config)
    prof = profile_graph(model_path, prep.feeds, config, threads=threads, runs=runs, spin=not passive)
    m0 = grid_rows(prep.feeds, config, 0)
    sgemm = measure_sgemm([threads], {"conv": (m0, config.channels, config.channels), "square": (1024, 1024, 1024)},
                          repeats=5)
    best = max(d["gflops"] for d in sgemm[str(threads)].values())
    click.echo(format_profile(prof, best))
    if json_path is not None:
        json_path.write_text(json.dumps({"profile": prof, "sgemm": sgemm}, indent=2) + "\n")


if __name__ == "__main__":
    main()
