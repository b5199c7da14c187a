"""``scan-bench``: where the time of one scan goes, on this CPU, in one run.

Measures side by side in one process: pre-processing (numpy), the graph (onnxruntime) and
post-processing (numpy) of the ``Predictor`` at each intra-op thread count; the torch eager forward
of the same model between the same numpy pre- and post-processing; how the time grows with the
number of points; and the peak resident memory of a ``scan-infer`` process. The measurements live
in ``bench_timing``; this module assembles them, prints the table and holds the command.

Fair timing. By default each side waits as its library does when idle, as ``scan-infer`` and
training run: onnxruntime's pool spins (about 30 ms after every run, measured) and torch's OpenMP
threads spin briefly. A spinning pool steals cores from whatever runs next, so the benchmark idles
``SPIN_IDLE_S`` before every timed run and each side runs on cores the other has let go.
``--passive`` makes both sides sleep at once instead (onnxruntime ``allow_spinning = 0``,
``OMP_WAIT_POLICY=PASSIVE``): the setting for a loaded or shared machine, where spinning barriers
wait out other processes' time slices, but on an idle one it slows the graph by about 8 % and torch
by about 30 % (measured on the real sample, 2 threads, 2-core AVX-512 CPU).

Per-op and per-layer profiles, the sgemm rate and the spconv comparison are studies in the
repository's ``benchmarks/`` folder.
"""

from __future__ import annotations

import json
import logging
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from scan.runtime.cleanup import describe_searches
from scan.runtime.clistyle import (CONTEXT, AliasOption, require_extra, scan_format_option, setup_logging,
                                   verbosity_options, version_option)
from scan.runtime.config import ScanConfig
from scan.runtime.metadata import ModelFileError
from scan.runtime.predictor import Predictor
from scan.runtime.preprocess import Prepared, compiled_available, preprocess
from scan.runtime.validate import check_points

from .bench_timing import (
    SCALING_FACTORS,
    SPIN_IDLE_S,
    check_spinning_openmp,
    machine_info,
    measure_scaling,
    passive_openmp,
    peak_rss_mb,
    predictor_variant,
    summarize,
    time_stages,
    torch_model,
    torch_variant,
)

logger = logging.getLogger(__name__)

#: How each side computes the network (the same scan.model.ScanModel, scatter-free submanifold
#: convolutions over the existing neighbour pairs only, voxels sorted by neighbour count).
FORMULATION_ONNX = ("the Predictor: the ONNX graph exported from scan.model.ScanModel with eval-mode "
                    "BatchNorms folded: each submanifold convolution is one Gather of all pairs (chunks of "
                    "Q pairs of one kernel offset), one batched MatMul by the chunks' weights, then Gather + "
                    "ReduceSum per neighbour-count bucket; FAVOR+ attention as MatMuls; fused Gelu")
FORMULATION_TORCH = ("scan.model.ScanModel in torch eager, eval mode, BatchNorms unfolded (the training "
                     "path's forward): the same tables, with the pair products as one index_select + "
                     "matmul per kernel offset (faster in eager torch than one bmm over all chunks), "
                     "then index_select + sum per neighbour-count bucket")


def headline_threads(threads: Sequence[int]) -> int:
    """The thread count of the top-level figures: 2 when measured, else the largest."""
    return 2 if 2 in threads else max(threads)


def _checked_threads(threads: Sequence[int], repeats: int, warmup: int) -> list[int]:
    ts = sorted(set(int(t) for t in threads))
    if not ts or ts[0] < 1:
        raise ValueError(f"threads must be positive integers, got {ts}")
    if repeats < 1 or warmup < 0:
        raise ValueError(f"need repeats >= 1 and warmup >= 0; got {repeats}, {warmup}")
    return ts


def _by_threads(samples: dict[str, dict[str, list[float]]]) -> dict[str, dict[str, Any]]:
    """Stage statistics per thread count and backend, with torch / onnxruntime ratios where both ran."""
    out: dict[str, dict[str, Any]] = {}
    for key, stages in samples.items():
        backend, t = key.split("@")
        out.setdefault(t, {})[backend] = {stage: summarize(s) for stage, s in stages.items()}
    for t, rec in out.items():
        if "torch" in rec:
            rec["speedup_vs_torch"] = rec["torch"]["end_to_end"]["median"] / rec["onnxruntime"]["end_to_end"]["median"]
            rec["graph_speedup_vs_torch"] = rec["torch"]["graph"]["median"] / rec["onnxruntime"]["graph"]["median"]
            # The two sides of one repeat run back to back, so the ratio within each repeat is less
            # exposed to slow drifts of the machine than the ratio of medians.
            ort_e2e, torch_e2e = (samples[f"{b}@{t}"]["end_to_end"] for b in ("onnxruntime", "torch"))
            rec["speedup_per_repeat"] = summarize([b / a for a, b in zip(ort_e2e, torch_e2e)])
    return out


def _headline(by_threads: dict[str, dict[str, Any]], main_t: int) -> dict[str, Any]:
    """The top-level figures: medians at the headline thread count."""
    head = by_threads[str(main_t)]
    ort_stats = head["onnxruntime"]
    e2e = ort_stats["end_to_end"]["median"]
    has_torch = "torch" in head
    return {
        "end_to_end_ms": e2e,
        "preprocess_ms": ort_stats["preprocess"]["median"],
        "graph_ms": ort_stats["graph"]["median"],
        "postprocess_ms": ort_stats["postprocess"]["median"],
        "torch_eager_ms": head["torch"]["end_to_end"]["median"] if has_torch else None,
        "torch_forward_ms": head["torch"]["graph"]["median"] if has_torch else None,
        "speedup_vs_torch": head.get("speedup_vs_torch"),
        "speedup_vs_torch_per_repeat": head["speedup_per_repeat"]["median"] if has_torch else None,
        "prepost_fraction": (ort_stats["preprocess"]["median"] + ort_stats["postprocess"]["median"]) / e2e,
    }


def _settings(repeats: int, warmup: int, threads: list[int], scaling_repeats: int, passive: bool,
              idle_s: float) -> dict[str, Any]:
    return {"repeats": repeats, "warmup": warmup, "threads": threads, "scaling_repeats": scaling_repeats,
            "wait": "passive" if passive else "spin", "idle_s": idle_s,
            "timing": "per repeat: every variant segments the whole scan once (numpy pre-processing, graph, "
                      "numpy post-processing), in a rotated order; "
                      + ("onnxruntime sessions without idle spinning" if passive else
                         f"idle pools spin (library defaults), {idle_s:g} s of sleep before every timed run")
                      + "; end_to_end = pre + graph + post of the same run"}


def _scan_info(points: np.ndarray, prep: Prepared, scan_path: str | None) -> dict[str, Any]:
    return {"path": scan_path, "points": int(points.shape[0]), "in_range": int(prep.in_range.shape[0]),
            "voxels": [int(c.shape[0]) for c in prep.voxel_coords], "bev_cells": int(prep.bev_coords.shape[0])}


def _peak_rss(points: np.ndarray, scan_path: str | None, model_path: Path, threads: int,
              pre_processing: str = "auto") -> dict[str, Any]:
    from scan.runtime.io import scan_format_for, write_bin

    with tempfile.TemporaryDirectory(prefix="scan-bench-scan-") as tmp:
        if scan_path is None or scan_format_for(scan_path) is None:  # scan-infer reads a file by its name
            scan_path = str(write_bin(Path(tmp) / "scan.bin", np.ascontiguousarray(points[:, :4])))
        return peak_rss_mb(scan_path, model_path, threads, pre_processing)


def run_benchmark(points: np.ndarray, model_path: str | Path, *, threads: Sequence[int] = (1, 2),
                  repeats: int = 10, warmup: int = 2, torch_module: Any = None, torch_weights: str | None = None,
                  scaling_repeats: int | None = None, scan_path: str | Path | None = None,
                  passive: bool = False, pre_processing: str = "auto") -> dict[str, Any]:
    """Measure everything ``scan-bench`` reports on one scan; returns the JSON document (a dict).

    points: float32[N, >=4] (x, y, z metres, intensity). model_path: a SCAN ONNX file.
    torch_module: the torch model to compare with (None: no torch figures); torch_weights says how
    its weights relate to the ONNX model's. scan_path: the scan as a ``.bin`` for the ``scan-infer``
    memory measurement (None: written to a temporary file). passive: sessions without idle spinning
    and no idle gaps (torch's OpenMP policy is the environment's: see ``passive_openmp``); by
    default the sessions spin as the Predictor's do and every timed run starts after ``SPIN_IDLE_S``
    of sleep. pre_processing: the Predictor's path ("auto", "numpy", "compiled"); when both paths
    are installed, the other one runs too at the headline thread count (``onnxruntime-<path>``).
    Top-level figures are medians at ``headline_threads(threads)`` threads.
    """
    points = check_points(points)
    threads = _checked_threads(threads, repeats, warmup)
    main_t, model_path = headline_threads(threads), Path(model_path)
    idle_s = 0.0 if passive else SPIN_IDLE_S
    predictors = {t: Predictor(model_path, threads=t, spin=not passive, pre_processing=pre_processing)
                  for t in threads}
    config, ran = predictors[main_t].config, predictors[main_t].pre_processing
    prep = preprocess(points, config, backend=ran)
    if prep.in_range.shape[0] == 0:
        raise ValueError("the scan has no point inside the model's range; nothing to benchmark")
    variants = [predictor_variant(predictors[t], t) for t in threads]
    other = {"numpy": "compiled", "compiled": "numpy"}[ran]
    if other == "numpy" or compiled_available():
        variants.append(predictor_variant(Predictor(model_path, threads=main_t, spin=not passive,
                                                    pre_processing=other), main_t, f"onnxruntime-{other}"))
    else:
        other = None
    if torch_module is not None:
        variants += [torch_variant(torch_module, config, t) for t in threads]
    logger.info("timing %s: %d warm-up + %d repeats", ", ".join(v.key for v in variants), warmup, repeats)
    torch_threads = sys.modules["torch"].get_num_threads() if torch_module is not None else None
    try:
        samples = time_stages(points, variants, repeats=repeats, warmup=warmup, idle_s=idle_s)
        logger.info("scaling with the number of points (x%s)", ", x".join(map(str, SCALING_FACTORS)))
        scaling = measure_scaling(points, config, variants[threads.index(main_t)], factors=SCALING_FACTORS,
                                  repeats=scaling_repeats or repeats, warmup=min(warmup, 1), idle_s=idle_s)
    finally:
        if torch_threads is not None:
            sys.modules["torch"].set_num_threads(torch_threads)
    logger.info("peak memory of a scan-infer process")
    rss = _peak_rss(points, None if scan_path is None else str(scan_path), model_path, main_t, ran)
    rss_other = None if other is None else _peak_rss(points, None if scan_path is None else str(scan_path),
                                                     model_path, main_t, other)
    by_threads = _by_threads(samples)
    return {
        **_headline(by_threads, main_t),
        "pre_processing": _paths(by_threads[str(main_t)], ran, other, rss, rss_other),
        "peak_rss_mb": rss["mb"],
        "threads": main_t,
        "scan": _scan_info(points, prep, None if scan_path is None else str(scan_path)),
        "model": {"path": str(model_path), "size_mb": model_path.stat().st_size / 1e6, "config": config.to_dict()},
        "formulation": {"onnx": FORMULATION_ONNX, "torch": FORMULATION_TORCH if torch_module is not None else None,
                        "torch_weights": torch_weights if torch_module is not None else None},
        "settings": _settings(repeats, warmup, threads, scaling_repeats or repeats, passive, idle_s),
        "by_threads": by_threads,
        "scaling": scaling,
        "peak_rss": rss,
        "machine": machine_info(),
    }


def _paths(head: dict[str, Any], ran: str, other: str | None, rss: dict[str, Any],
           rss_other: dict[str, Any] | None) -> dict[str, Any]:
    """The two pre-processing paths side by side at the headline thread count: per path its
    pre-processing and end-to-end medians (ms), pre + post share and scan-infer peak RSS (MB)."""

    def figures(stats: dict[str, Any], mb: float) -> dict[str, float]:
        pre, post, e2e = (stats[s]["median"] for s in ("preprocess", "postprocess", "end_to_end"))
        return {"preprocess_ms": pre, "end_to_end_ms": e2e, "prepost_fraction": (pre + post) / e2e,
                "peak_rss_mb": mb}

    out: dict[str, Any] = {"ran": ran, "compared": other, ran: figures(head["onnxruntime"], rss["mb"])}
    if other is not None:
        out[other] = figures(head[f"onnxruntime-{other}"], rss_other["mb"])
        out["speedup"] = out["numpy"]["preprocess_ms"] / out["compiled"]["preprocess_ms"]
    return out


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------
def _f(v: float | None, fmt: str = ".1f") -> str:
    return "—" if v is None else format(v, fmt)


def _header_lines(res: dict[str, Any]) -> list[str]:
    sc, cfg, m, st = res["scan"], res["model"]["config"], res["machine"], res["settings"]
    wait = ("idle threads sleep (--passive)" if st.get("wait") == "passive" else
            f"idle threads spin as their libraries do, {st.get('idle_s', 0):g} s pause before each timed run")
    return [
        f"scan: {sc['path'] or 'synthetic (scan.synth.generate_scan(seed=0))'}: {sc['points']} points, "
        f"{sc['in_range']} in range; voxels {' / '.join(map(str, sc['voxels']))} at "
        f"{'/'.join(str(s) + 's' for s in sorted(set(cfg['block_scales'])))}, {sc['bev_cells']} BEV cells",
        f"model: {res['model']['path']} (C={cfg['channels']}, {res['model']['size_mb']:.1f} MB)",
        f"machine: {m['cpu']}, {m['usable_cpus']} usable CPUs, load {_f((m['load_average'] or [None])[0], '.2f')}; "
        f"onnxruntime {m['onnxruntime']}, numpy {m['numpy']}, torch {m['torch'] or '—'}",
        f"{st['repeats']} repeats after {st['warmup']} warm-up; {wait}; torch OMP_WAIT_POLICY "
        f"{m.get('omp_wait_policy') or 'unset'}; ms, median [p10–p90]",
        ""]


def _stage_lines(res: dict[str, Any]) -> list[str]:
    threads = list(map(str, res["settings"]["threads"]))
    cols = [(t, b) for t in threads for b in res["by_threads"][t]
            if b in ("onnxruntime", "torch") or b.startswith("onnxruntime-")]
    lines = [f"{'stage':<14}" + "".join(f"{b + '@' + t:>22}" for t, b in cols)]
    for stage in ("preprocess", "graph", "postprocess", "end_to_end"):
        cells = [res["by_threads"][t][b][stage] for t, b in cols]
        lines.append(f"{stage if stage != 'graph' else 'graph/forward':<14}"
                     + "".join(f"{s['median']:.1f} [{s['p10']:.1f}–{s['p90']:.1f}]".rjust(22) for s in cells))
    for t in threads:
        rec = res["by_threads"][t]
        if "speedup_vs_torch" in rec:
            per = rec["speedup_per_repeat"]
            lines.append(f"speedup vs torch @{t}: end-to-end {rec['speedup_vs_torch']:.2f}x "
                         f"(per repeat {per['median']:.2f}x [{per['p10']:.2f}–{per['p90']:.2f}]), "
                         f"graph {rec['graph_speedup_vs_torch']:.2f}x")
    lines.append(f"onnxruntime side: {res['formulation']['onnx']}")
    if res["formulation"]["torch"]:
        lines.append(f"torch side: {res['formulation']['torch']}")
    if res["formulation"]["torch_weights"]:
        lines.append(f"torch weights: {res['formulation']['torch_weights']}")
    return lines + [""]


def _scaling_lines(s: dict[str, Any]) -> list[str]:
    lines = [f"scaling ({s['backend']} @{s['threads']}, copies rotated about z):",
             f"{'x':>3}{'points':>10}{'voxels s':>10}{'graph ms':>10}{'ratio':>7}{'e2e ms':>10}{'ratio':>7}"]
    lines += [f"{r['factor']:>3}{r['points']:>10}{r['voxels_s']:>10}{r['graph_ms']:>10.1f}"
              f"{r['graph_ratio']:>7.2f}{r['end_to_end_ms']:>10.1f}{r['end_to_end_ratio']:>7.2f}" for r in s["rows"]]
    return lines + [""]


def format_report(res: dict[str, Any]) -> str:
    """The human-readable table of a ``run_benchmark`` result."""
    lines = _header_lines(res) + _stage_lines(res) + _scaling_lines(res["scaling"])
    pp = res.get("pre_processing")
    if pp is not None and pp["compared"] is not None:
        c, n = pp["compiled"], pp["numpy"]
        lines.append(f"pre-processing on {res['machine']['cpu']} @{res['threads']} threads: compiled "
                     f"{c['preprocess_ms']:.1f} ms, numpy {n['preprocess_ms']:.1f} ms ({pp['speedup']:.2f}x); "
                     f"pre+post {c['prepost_fraction']:.1%} vs {n['prepost_fraction']:.1%} of end to end; "
                     f"peak RSS {c['peak_rss_mb']:.0f} vs {n['peak_rss_mb']:.0f} MB; the headline ran {pp['ran']}")
    elif pp is not None:
        lines.append(f"pre-processing: {pp['ran']} only (the compiled path's C extension was not built)")
    lines.append(describe_searches())
    lines.append(f"headline @{res['threads']} threads: end-to-end {res['end_to_end_ms']:.1f} ms (pre "
                 f"{res['preprocess_ms']:.1f}, graph {res['graph_ms']:.1f}, post {res['postprocess_ms']:.1f}; "
                 f"pre+post {res['prepost_fraction']:.1%}), torch eager {_f(res['torch_eager_ms'])} ms, speedup "
                 f"{_f(res['speedup_vs_torch'], '.2f')}x; peak RSS of scan-infer {res['peak_rss_mb']:.0f} MB")
    return "\n".join(lines)


def write_json(path: Path, doc: dict[str, Any]) -> None:
    """Write ``doc`` as JSON to ``path`` atomically (temporary file in the same folder, then replace)."""
    from scan.runtime.io import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode())


# ----------------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------------
def _parse_threads(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, ...]:
    try:
        ts = tuple(sorted({int(v) for v in value.split(",") if v.strip()}))
    except ValueError:
        raise click.BadParameter(f"expected a comma-separated list of integers, got {value!r}") from None
    if not ts or ts[0] < 1:
        raise click.BadParameter(f"thread counts must be >= 1, got {value!r}")
    return ts


@click.command(context_settings=CONTEXT)
@click.argument("scan_file", required=False, type=click.Path(path_type=Path))
@click.option("-m", "--model", "model_path", type=click.Path(dir_okay=False, path_type=Path),
              help="ONNX model from scan-export (its torch comparison uses a random-init model of the same config).")
@click.option("--config", "preset", type=click.Choice(["paper", "small"]),
              help="Without -m: export a random-init model of this config first (paper: about a minute).")
@click.option("--seed", type=int, default=0, show_default=True, help="torch seed of the random-init models.")
@click.option("--repeats", type=click.IntRange(min=1), default=10, show_default=True, help="Timed runs per variant.")
@click.option("--warmup", type=click.IntRange(min=0), default=2, show_default=True, help="Untimed runs first.")
@click.option("--threads", default="1,2", show_default=True, callback=_parse_threads,
              help="Comma-separated intra-op thread counts.")
@click.option("--scaling-repeats", type=click.IntRange(min=1),
              help="Repeats of the 1x/2x/4x scaling table (default: --repeats).")
@click.option("--no-torch", is_flag=True, help="Skip the torch eager comparison.")
@click.option("--passive", is_flag=True,
              help="Idle threads sleep at once on both sides (onnxruntime allow_spinning=0, "
                   "OMP_WAIT_POLICY=PASSIVE): for a loaded machine. Default: both spin as their libraries "
                   "do, with a pause before each timed run.")
@click.option("--pre-processing", "pre_processing", type=click.Choice(["auto", "numpy", "compiled"]),
              default="auto", show_default=True,
              help="The Predictor's pre-processing path (auto: compiled where its C extension was built); with both "
                   "installed the other path is timed beside it.")
@click.option("--track", is_flag=True,
              help="SCAN_FILE is a drive's sequence folder (velodyne/*.bin, poses.txt): time the tracker beside "
                   "the Predictor's stages over its scans, at the first --threads count.")
@click.option("--max-frames", type=click.IntRange(min=1), help="With --track: the first N scans of the drive.")
@click.option("-o", "--output", "json_path", cls=AliasOption, hidden_aliases=("--json",),
              type=click.Path(dir_okay=False, path_type=Path), help="Write the results to this JSON file.")
@scan_format_option("Format of SCAN_FILE")
@verbosity_options
@version_option("scan-bench")
def main(scan_file: Path | None, model_path: Path | None, preset: str | None, seed: int, repeats: int, warmup: int,
         threads: tuple[int, ...], scaling_repeats: int | None, no_torch: bool, passive: bool,
         pre_processing: str, track: bool, max_frames: int | None, json_path: Path | None,
         input_format: str | None, verbose: int, quiet: bool) -> None:
    """Benchmark pre-processing, graph and post-processing of SCAN_FILE (.bin, .pcd.bin, .pcd, .ply or
    .npy, by its name or --format; default: a synthetic scan).

    Measures the runtime at each --threads count against the torch eager forward of the same model,
    the growth of time with 1x, 2x and 4x the points, and the peak memory of scan-infer.
    """
    setup_logging(verbose, quiet)
    if track or (scan_file is not None and scan_file.is_dir()):
        return _drive_main(scan_file, model_path, threads, passive, track, max_frames, json_path, quiet)
    if preset is not None:
        require_extra("scan-bench --config", "export", ["torch", "onnx", "onnxscript"])
    handler = None
    if not quiet:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("scan-bench: %(message)s"))
        bench_log = logging.getLogger("scan.export")
        bench_log.addHandler(handler)
        bench_log.setLevel(logging.INFO)
        bench_log.propagate = False
    try:
        _main(BenchRequest(scan_file=scan_file, model_path=model_path, preset=preset, seed=seed, repeats=repeats,
                           warmup=warmup, threads=threads, scaling_repeats=scaling_repeats, no_torch=no_torch,
                           json_path=json_path, passive=passive, pre_processing=pre_processing,
                           input_format=input_format))
    finally:
        if handler is not None:
            bench_log.removeHandler(handler)
            bench_log.propagate = True


def _drive_main(sequence: Path | None, model_path: Path | None, threads: tuple[int, ...], passive: bool, track: bool,
                max_frames: int | None, json_path: Path | None, quiet: bool) -> None:
    """``scan-bench SEQUENCE --track`` (``bench_drive``)."""
    from scan.runtime.clistyle import progressbar

    from .bench_drive import drive_scans, format_drive_report, run_drive_benchmark

    if not track or sequence is None or not sequence.is_dir():
        raise click.UsageError("--track times a drive: give its sequence folder (and a folder only with --track)")
    try:
        total = len(drive_scans(sequence)[:max_frames])
        with progressbar(length=total, label="scan-bench --track", quiet=quiet) as bar:
            res = run_drive_benchmark(sequence, _model_path(model_path, None), threads=threads[0], spin=not passive,
                                      max_frames=max_frames, progress=lambda done, total: bar.update(1))
    except (ValueError, ModelFileError) as e:
        raise click.ClickException(str(e)) from e
    res["machine"] = machine_info()
    click.echo(format_drive_report(res))
    if json_path is not None:
        write_json(json_path, res)
        click.echo(f"wrote {json_path}")


def _model_path(model_path: Path | None, preset: str | None) -> Path | None:
    """The model file to time (None: a preset is exported later); usage errors as click exceptions."""
    if model_path is not None and preset is not None:
        raise click.UsageError("give -m MODEL or --config PRESET, not both")
    if model_path is None and preset is None:
        from scan.runtime.predictor import NoDefaultModelError, default_model_path

        try:
            return default_model_path()
        except NoDefaultModelError:
            raise click.UsageError("no bundled default model: give -m MODEL.onnx or --config paper|small") from None
    if model_path is not None and not model_path.is_file():
        raise click.BadParameter(f"{model_path}: no such model file", param_hint="-m/--model")
    return model_path


def _points(scan_file: Path | None, input_format: str | None = None) -> np.ndarray:
    """float32[N, 4] of SCAN_FILE through the reader table (``input_format`` or its name), else a synthetic scan."""
    from scan.runtime.io import ScanFileError, read_scan

    if scan_file is None:
        from scan.synth import generate_scan

        logger.info("no scan given: generating scan.synth.generate_scan(seed=0)")
        return generate_scan(seed=0).points
    try:
        return read_scan(scan_file, input_format)
    except ScanFileError as e:
        raise click.ClickException(str(e)) from e


def _export_preset(preset: str, seed: int, folder: Path) -> tuple[Any, Path]:
    """A random-init torch model of ``preset`` and its ONNX export in ``folder``."""
    try:
        module = torch_model(ScanConfig.preset(preset), seed)
    except ImportError as e:
        raise click.ClickException(f"--config needs torch to export a model ({e}); give -m MODEL") from e
    from scan.export.onnx_export import export_onnx

    path = folder / f"scan_{preset}_random.onnx"
    logger.info("exporting a random-init %s model (seed %d) to a temporary file …", preset, seed)
    t0 = time.perf_counter()
    export_onnx(module, path)
    logger.info("exported in %.0f s", time.perf_counter() - t0)
    return module, path


def _torch_twin(model_path: Path, seed: int) -> Any:
    """A random-init torch model of the file's config (None when torch is not importable)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        logger.info("torch is not importable: no torch comparison")
        return None
    try:
        config = Predictor(model_path, threads=1).config
    except ModelFileError as e:
        raise click.ClickException(str(e)) from e
    return torch_model(config, seed)


@dataclass(frozen=True)
class BenchRequest:
    """What one ``scan-bench`` run measures: its options by name (their meaning in the options' help)."""

    scan_file: Path | None
    model_path: Path | None
    preset: str | None
    seed: int
    repeats: int
    warmup: int
    threads: tuple[int, ...]
    scaling_repeats: int | None
    no_torch: bool
    json_path: Path | None
    passive: bool
    pre_processing: str
    input_format: str | None = None


def _main(req: BenchRequest) -> None:
    """Run the benchmark ``req`` asks for, print its report and write its JSON."""
    if not req.no_torch and req.passive:
        passive_openmp()
    elif not req.no_torch:
        check_spinning_openmp()
    model_path = _model_path(req.model_path, req.preset)
    points = _points(req.scan_file, req.input_format)
    with tempfile.TemporaryDirectory(prefix="scan-bench-") as tmp:
        module, weights = None, None
        if req.preset is not None:
            module, model_path = _export_preset(req.preset, req.seed, Path(tmp))
            weights = "the same model as the ONNX graph (same weights)"
            module = None if req.no_torch else module
        elif not req.no_torch:
            module = _torch_twin(model_path, req.seed)
            weights = ("a random-init torch model of the model file's config (an ONNX file cannot "
                       "rebuild torch weights): the same FLOPs, other weights")
        try:
            res = run_benchmark(points, model_path, threads=req.threads, repeats=req.repeats, warmup=req.warmup,
                                torch_module=module, torch_weights=weights, scaling_repeats=req.scaling_repeats,
                                scan_path=req.scan_file, passive=req.passive, pre_processing=req.pre_processing)
        except ImportError as e:  # --pre-processing compiled without the C extension
            raise click.ClickException(str(e)) from e
        except ModelFileError as e:
            raise click.ClickException(str(e)) from e
        except ValueError as e:
            raise click.ClickException(f"{req.scan_file or 'the synthetic scan'}: {e}") from e
        except RuntimeError as e:  # the scan-infer child of the memory measurement failed
            raise click.ClickException(f"benchmark failed: {e}") from e
        if req.preset is not None:
            res["model"]["path"] = f"(temporary) random-init {req.preset} export"
            res["model"]["exported_preset"] = req.preset
    click.echo(format_report(res))
    if req.json_path is not None:
        try:
            write_json(req.json_path, res)
        except OSError as e:
            raise click.ClickException(f"{req.json_path}: cannot write the results ({e.strerror or e})") from e
        click.echo(f"wrote {req.json_path}")


if __name__ == "__main__":
    main()
