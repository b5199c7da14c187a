"""One C x C submanifold layer at the finest scale: onnxruntime vs torch eager vs spconv (CPU).

A study, not part of the package. The same weights and voxels on every side. spconv
(``pip install spconv``, CPU build) runs with one torch thread; its CPU path was measured to give
wrong results with more. Its output against ours is an independent check of the kernel-offset
convention::

    python benchmarks/spconv_layer.py SCAN.bin --config paper --threads 1,2 --repeats 10

Needs the ``export`` extra (torch, onnx).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import click
import numpy as np

from graph_profile import ConvLayer, grid_rows, useful_flop
from scan.runtime import contract
from scan.runtime.config import ScanConfig
from scan.runtime.io import read_bin
from scan.runtime.preprocess import Prepared, preprocess
from scan.runtime.session import build_session

#: Seconds slept before each timed function, so that a pool still spinning from the last one has stopped.
IDLE_S = 0.1


def median_ms(fn: Callable[[], Any], repeats: int, idle_s: float) -> float:
    """Median wall time (ms) of ``repeats`` calls of ``fn`` after one untimed call."""
    time.sleep(idle_s)
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def _layer_onnx(conv: Any, config: ScanConfig, names: list[str]) -> bytes:
    """The layer alone, exported in the graph's form with every size dynamic but a bucket's width."""
    import torch

    from scan.export.onnx_export import example_feeds
    from scan.model import graph_form

    class OneLayer(torch.nn.Module):
        def __init__(self, layer: Any) -> None:
            super().__init__()
            self.layer = layer

        def forward(self, x: Any, *tables: Any) -> Any:
            return self.layer(x, tables[0], tables[1], list(tables[2:]))

    ex = example_feeds(config)
    rows = ex[contract.points_pool(config).order].shape[0]
    args = (torch.randn(rows, config.channels),) + tuple(torch.from_numpy(ex[n]) for n in names[1:])
    pairs = contract.kernel_map(0).pairs
    dims = tuple({i: torch.export.Dim.AUTO for i in range(a.ndim if n in ("x", pairs) else 1)}
                 for n, a in zip(names, args))
    with torch.no_grad(), graph_form(conv):
        program = torch.onnx.export(OneLayer(conv).eval(), args, None, dynamo=True,
                                    dynamic_shapes=(dims[0], dims[1:]), input_names=names,
                                    opset_version=18, verbose=False)
    return program.model_proto.SerializeToString()


def _spconv(conv: Any, x: Any, prep: Prepared, config: ScanConfig, ours: Any, repeats: int,
            idle_s: float) -> dict[str, Any]:
    """spconv's time and its largest difference from ours; empty figures when it is not installed."""
    import torch

    try:
        import spconv
        import spconv.pytorch as spconv_torch
    except ImportError:
        return {"spconv_ms_1": None, "spconv": "not installed (pip install spconv)"}
    c = config.channels
    coords = torch.from_numpy(prep.voxel_coords[0].astype(np.int32))
    shape = list(config.grid_shape(1))
    sc = spconv_torch.SubMConv3d(c, c, 3, bias=False, indice_key="bench")
    with torch.no_grad():
        # spconv 2.x keeps [Cout, kx, ky, kz, Cin]; ours is [k(dx, dy, dz), Cin, Cout].
        sc.weight.copy_(conv.weight.reshape(3, 3, 3, c, c).permute(4, 0, 1, 2, 3))

        def run() -> Any:
            return sc(spconv_torch.SparseConvTensor(x, coords, shape, 1)).features

        return {"spconv_max_abs_diff": float((run() - ours).abs().max()),
                "spconv_ms_1": median_ms(run, repeats, idle_s), "spconv": spconv.__version__}


def layer_comparison(prep: Prepared, config: ScanConfig, *, threads: Sequence[int], repeats: int,
                     seed: int = 0, spin: bool = True) -> dict[str, Any]:
    """Time one C x C layer at scale index 0 on each side; medians in ms, spconv's include its index build."""
    import torch

    from scan.model import SubMConv

    c = config.channels
    idle_s = IDLE_S if spin else 0.0
    kmap = contract.kernel_map(0)
    names = ["x", *kmap.names]
    torch.manual_seed(seed)
    conv = SubMConv(c, c).eval()
    m = grid_rows(prep.feeds, config, 0)
    x = torch.randn(m, c, generator=torch.Generator().manual_seed(seed))
    pairs, chunk_offset, *buckets = (torch.from_numpy(prep.feeds[n]) for n in kmap.names)
    out: dict[str, Any] = {"voxels": m,
                           "useful_gflop": useful_flop(prep.feeds, config, ConvLayer("layer", 0, c, c)) / 1e9}
    saved = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        with torch.no_grad():
            ours = conv(x, pairs, chunk_offset, buckets)
            out["torch_ms_1"] = median_ms(lambda: conv(x, pairs, chunk_offset, buckets), repeats, idle_s)
        model = _layer_onnx(conv, config, names)
        ort_feeds = {"x": x.numpy(), **{n: prep.feeds[n] for n in kmap.names}}
        for t in sorted(set(threads) | {1}):
            sess = build_session(model, threads=t, spin=spin)
            got = sess.run(None, ort_feeds)[0]
            out[f"onnxruntime_ms_{t}"] = median_ms(lambda s=sess: s.run(None, ort_feeds), repeats, idle_s)
            out["onnxruntime_max_abs_diff_vs_torch"] = float(np.abs(got - ours.numpy()).max())
        out.update(_spconv(conv, x, prep, config, ours, repeats, idle_s))
    finally:
        torch.set_num_threads(saved)
    if out.get("spconv_ms_1"):
        out["speedup_vs_spconv_1thread"] = out["spconv_ms_1"] / out["onnxruntime_ms_1"]
    return out


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("scan_file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--config", "preset", type=click.Choice(["paper", "small"]), default="paper", show_default=True)
@click.option("--threads", default="1,2", show_default=True, help="Comma-separated onnxruntime thread counts.")
@click.option("--repeats", type=click.IntRange(min=1), default=10, show_default=True)
def main(scan_file: Path, preset: str, threads: str, repeats: int) -> None:
    """Time one finest-scale layer of PRESET on SCAN_FILE: onnxruntime, torch eager and spconv."""
    config = ScanConfig.preset(preset)
    res = layer_comparison(preprocess(read_bin(scan_file), config), config,
                           threads=[int(t) for t in threads.split(",")], repeats=repeats)
    for key, value in res.items():
        click.echo(f"{key}: {value}")


if __name__ == "__main__":
    main()
