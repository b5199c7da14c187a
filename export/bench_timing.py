"""What ``scan-bench`` measures: stage times of the runtime and of torch, scaling, memory, the machine.

The onnxruntime side is the ``Predictor`` itself (its per-stage ``timings``), so the benchmark times
what users run. The torch side runs the same numpy pre- and post-processing around the torch eager
forward of the same network. Every variant runs the whole scan in turn, in an order that rotates
every repeat, so slow phases of a shared machine hit all of them alike; the ratios measured that
way are what to trust, absolute figures rise with the machine's load.
"""

from __future__ import annotations

import logging
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from scan.runtime import contract
from scan.runtime.config import ScanConfig
from scan.runtime.predictor import Predictor, labels_from_outputs
from scan.runtime.preprocess import preprocess

logger = logging.getLogger(__name__)

#: Point multiples of the scaling table (copies of the scan rotated about z).
SCALING_FACTORS = (1, 2, 4)
#: Idle time (s) before each timed stage when pools spin: onnxruntime's workers spin about 30 ms
#: after a run and libgomp's under 1 ms (measured: the process's CPU time while it sleeps).
SPIN_IDLE_S = 0.1
#: The stages a variant reports, in milliseconds.
STAGES = ("preprocess", "graph", "postprocess")


def summarize(samples: Sequence[float]) -> dict[str, float | int]:
    """Median and spread of timings (ms): n, median, min, p10, p25, p75, p90, max, iqr."""
    a = np.asarray(samples, np.float64)
    if a.size == 0:
        raise ValueError("no samples to summarise")
    p10, p25, p75, p90 = (float(v) for v in np.percentile(a, [10, 25, 75, 90]))
    return {"n": int(a.size), "median": float(np.median(a)), "min": float(a.min()), "p10": p10,
            "p25": p25, "p75": p75, "p90": p90, "max": float(a.max()), "iqr": p75 - p25}


@dataclass
class Variant:
    """One way of segmenting a scan: ``backend`` (onnxruntime or torch) at ``threads`` threads.

    run: points float32[N, >=4] → milliseconds of each of ``STAGES``.
    """

    backend: str
    threads: int
    run: Callable[[np.ndarray], dict[str, float]]

    @property
    def key(self) -> str:
        return f"{self.backend}@{self.threads}"


def predictor_variant(predictor: Predictor, threads: int, backend: str = "onnxruntime") -> Variant:
    """The runtime as users run it: ``predictor(points)``, timed by its own ``timings``; ``backend``
    names the variant (``onnxruntime``, or ``onnxruntime-numpy`` for the other pre-processing path)."""

    def run(points: np.ndarray) -> dict[str, float]:
        return dict(predictor(points).timings)

    return Variant(backend, threads, run)


def torch_variant(model: Any, config: ScanConfig, threads: int) -> Variant:
    """The torch eager forward between the runtime's own numpy pre- and post-processing.

    ``torch.set_num_threads(threads)`` before each call; conversion from and to numpy is part of
    the timed forward (zero-copy on CPU).
    """
    import torch

    def run(points: np.ndarray) -> dict[str, float]:
        t0 = time.perf_counter()
        prep = preprocess(points, config)
        t1 = time.perf_counter()
        torch.set_num_threads(threads)
        with torch.inference_mode():
            out = model({k: torch.from_numpy(v) for k, v in prep.feeds.items()})
        outputs = {k: v.numpy() for k, v in out.items()}
        t2 = time.perf_counter()
        labels_from_outputs(points.shape[0], prep, outputs, config, fed_xyz=points)
        t3 = time.perf_counter()
        return {"preprocess": _ms(t0, t1), "graph": _ms(t1, t2), "postprocess": _ms(t2, t3)}

    return Variant("torch", threads, run)


def torch_model(config: ScanConfig, seed: int = 0) -> Any:
    """A random-initialised ``ScanModel(config)`` in eval mode (torch seeded with ``seed``)."""
    import torch

    from scan.model import ScanModel

    torch.manual_seed(seed)
    return ScanModel(config).eval()


def _ms(t0: float, t1: float) -> float:
    return (t1 - t0) * 1e3


def _idle(seconds: float) -> None:
    if seconds > 0:
        time.sleep(seconds)


def _rotated(items: Sequence[Any], shift: int) -> list[Any]:
    shift %= len(items)
    return list(items[shift:]) + list(items[:shift])


def time_stages(points: np.ndarray, variants: Sequence[Variant], *, repeats: int, warmup: int,
                idle_s: float = 0.0) -> dict[str, dict[str, list[float]]]:
    """Per-repeat stage times (ms) of each variant on one scan.

    Each repeat runs every variant once on the whole scan, in an order rotated by one every repeat,
    with ``idle_s`` seconds of (untimed) sleep before each, so that thread pools still spinning from
    the previous variant have gone to sleep. end_to_end = preprocess + graph + postprocess of the
    same run. Returns {variant key: {"preprocess", "graph", "postprocess", "end_to_end": [repeats]}}.
    """
    out = {v.key: {s: [] for s in (*STAGES, "end_to_end")} for v in variants}
    for r in range(warmup + repeats):
        for v in _rotated(variants, r):
            _idle(idle_s)
            ms = v.run(points)
            if r >= warmup:
                for stage in STAGES:
                    out[v.key][stage].append(ms[stage])
                out[v.key]["end_to_end"].append(sum(ms[s] for s in STAGES))
        logger.info("%s %d/%d", "warm-up" if r < warmup else "repeat", r + 1 - (0 if r < warmup else warmup),
                 warmup if r < warmup else repeats)
    return out


def replicate_scan(points: np.ndarray, copies: int, *, jitter_m: float = 0.03, seed: int = 0) -> np.ndarray:
    """``copies`` copies of a scan merged, copy k rotated about z by k · 90° (k · 360°/copies when
    copies > 4) and, for k >= 1, moved by Gaussian noise of ``jitter_m`` metres on x, y, z so that
    no two points coincide.

    points: float32[N, >=4] → float32[copies · N, same columns].
    """
    if copies < 1:
        raise ValueError(f"copies must be >= 1, got {copies}")
    rng = np.random.default_rng(seed)
    step = 2 * math.pi / max(copies, 4)
    parts = [points]
    for k in range(1, copies):
        c, s = math.cos(k * step), math.sin(k * step)
        p = points.copy()
        x, y = points[:, 0], points[:, 1]
        p[:, 0] = c * x - s * y
        p[:, 1] = s * x + c * y
        p[:, :3] += rng.normal(0.0, jitter_m, (points.shape[0], 3)).astype(np.float32)
        parts.append(p)
    return np.ascontiguousarray(np.concatenate(parts, axis=0), dtype=np.float32)


def scan_sizes(points: np.ndarray, config: ScanConfig) -> dict[str, int]:
    """Points, points in range, voxels at s and their existing neighbour pairs (centre included)."""
    prep = preprocess(points, config)
    pairs = sum(prep.feeds[name].size for name in contract.kernel_map(0).buckets)
    m0 = int(prep.voxel_coords[0].shape[0])
    return {"points": int(points.shape[0]), "in_range": int(prep.in_range.shape[0]), "voxels_s": m0,
            "pairs_s": m0 + int(pairs)}


def measure_scaling(points: np.ndarray, config: ScanConfig, variant: Variant, *, factors: Sequence[int],
                    repeats: int, warmup: int, idle_s: float = 0.0) -> dict[str, Any]:
    """Graph and end-to-end medians (ms) of one variant on the scan replicated ``factors`` times.

    The sizes take turns within every repeat (rotated order), like the variants of ``time_stages``,
    with ``idle_s`` seconds of sleep before each.
    """
    scans = {f: replicate_scan(points, f) for f in factors}
    samples = time_stages_by_size(scans, variant, repeats=repeats, warmup=warmup, idle_s=idle_s)
    rows = []
    for f in factors:
        rows.append({"factor": f, **scan_sizes(scans[f], config),
                     "graph_ms": statistics.median(samples[f]["graph"]),
                     "end_to_end_ms": statistics.median(samples[f]["end_to_end"]),
                     "graph": summarize(samples[f]["graph"]), "end_to_end": summarize(samples[f]["end_to_end"])})
    for row in rows:
        row["graph_ratio"] = row["graph_ms"] / rows[0]["graph_ms"]
        row["end_to_end_ratio"] = row["end_to_end_ms"] / rows[0]["end_to_end_ms"]
        row["points_ratio"] = row["points"] / rows[0]["points"]
        row["pairs_ratio"] = row["pairs_s"] / rows[0]["pairs_s"]
    last = rows[-1]
    return {"backend": variant.backend, "threads": variant.threads, "base_factor": factors[0], "rows": rows,
            f"ratio_{last['factor']}x_graph": last["graph_ratio"],
            f"ratio_{last['factor']}x_end_to_end": last["end_to_end_ratio"]}


def time_stages_by_size(scans: dict[int, np.ndarray], variant: Variant, *, repeats: int, warmup: int,
                        idle_s: float) -> dict[int, dict[str, list[float]]]:
    """Graph and end-to-end times (ms) of one variant on each scan, the scans taking turns."""
    samples: dict[int, dict[str, list[float]]] = {f: {"graph": [], "end_to_end": []} for f in scans}
    for r in range(warmup + repeats):
        for f in _rotated(list(scans), r):
            _idle(idle_s)
            ms = variant.run(scans[f])
            if r >= warmup:
                samples[f]["graph"].append(ms["graph"])
                samples[f]["end_to_end"].append(sum(ms[s] for s in STAGES))
        logger.info("scaling: repeat %d/%d", r + 1, warmup + repeats)
    return samples


#: Runs ``scan-infer`` in a fresh interpreter, then writes the process's VmHWM (KiB) to argv[1].
_RSS_CHILD = """
import sys
from scan.runtime.cli import main
try:
    main(sys.argv[2:], standalone_mode=False)
finally:
    with open("/proc/self/status") as f:
        hwm = next(line.split()[1] for line in f if line.startswith("VmHWM:"))
    with open(sys.argv[1], "w") as f:
        f.write(hwm)
"""


def peak_rss_mb(scan_path: str | os.PathLike, model_path: str | os.PathLike, threads: int,
                pre_processing: str = "auto") -> dict[str, Any]:
    """Peak resident memory (MB = 1e6 bytes) of a ``scan-infer`` process segmenting one scan.

    The child reports its own ``VmHWM``. Its rusage ``ru_maxrss`` would not do: Linux carries the
    high-water mark of the memory a child had before ``exec`` (shared with this big parent under
    vfork) into it. Where /proc is missing, ``ru_maxrss`` is reported as an upper bound.
    """
    with tempfile.TemporaryDirectory(prefix="scan-bench-infer-") as tmp:
        hwm_file = Path(tmp) / "vmhwm.txt"
        args = [str(scan_path), "-m", str(model_path), "-o", str(Path(tmp) / "labels"), "--threads", str(threads),
                "--pre-processing", pre_processing, "-q"]
        with open(Path(tmp) / "stderr.txt", "w+") as err:
            proc = subprocess.Popen([sys.executable, "-c", _RSS_CHILD, str(hwm_file), *args],
                                    stdout=subprocess.DEVNULL, stderr=err)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            if proc.returncode != 0:
                err.seek(0)
                raise RuntimeError(f"scan-infer failed (exit {proc.returncode}): {err.read().strip()[-2000:]}")
        try:
            kib, source = int(hwm_file.read_text()), "VmHWM of the scan-infer process"
        except (OSError, ValueError):
            kib, source = usage.ru_maxrss, "ru_maxrss (upper bound: includes the parent's pages before exec)"
    return {"mb": kib * 1024 / 1e6, "source": source,
            "command": f"scan-infer SCAN.bin -m MODEL -o OUT --threads {threads} --pre-processing {pre_processing} -q"}


def passive_openmp() -> str | None:
    """Make torch's OpenMP threads sleep rather than spin while idle, if torch is not loaded yet.

    For ``--passive``, where the onnxruntime sessions do not spin either, so both sides wait alike.
    On a shared machine a spinning OpenMP barrier waits out other processes' time slices at every
    parallel op: measured here under a load of 5 on 2 cores, torch at 2 threads took 6-7 s per
    forward of a small model instead of 60 ms. libgomp reads ``OMP_WAIT_POLICY`` once, when torch is
    first imported. Returns the policy in effect (None: the library default, spinning for a while).
    """
    if "torch" not in sys.modules:
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    elif os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE":
        logger.warning("torch was imported before OMP_WAIT_POLICY=PASSIVE could be set; its idle "
                    "threads spin, which inflates its multi-thread figures on a loaded machine")
    return os.environ.get("OMP_WAIT_POLICY")


def check_spinning_openmp() -> str | None:
    """Warn when torch's OpenMP threads will not spin although the benchmark lets both sides spin.

    ``OMP_WAIT_POLICY=PASSIVE`` in the environment (the test suite and ``scan-train --passive-wait``
    set it) makes torch about 30 % slower at 2 threads on an idle machine (measured on the real
    sample), which flatters the speed-up. Returns the policy in effect.
    """
    policy = os.environ.get("OMP_WAIT_POLICY")
    if (policy or "").upper() == "PASSIVE":
        logger.warning("OMP_WAIT_POLICY=PASSIVE is set: torch's idle threads sleep while onnxruntime's "
                    "spin, which slows torch on an idle machine; unset it or pass --passive")
    return policy


def machine_info() -> dict[str, Any]:
    """CPU, load and library versions of this run."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    info: dict[str, Any] = {
        "cpu": cpu, "cpu_count": os.cpu_count(), "usable_cpus": usable,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "platform": platform.platform(), "python": platform.python_version(),
        "onnxruntime": ort.__version__, "numpy": np.__version__, "torch": None,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }
    if "torch" in sys.modules:
        info["torch"] = sys.modules["torch"].__version__
    return info
