"""The Predictor's work outside the graph and ``preprocess()``, stage by stage, one scan in a loop.

    python benchmarks/predictor_stages.py SCAN.bin [-m MODEL] [--repeats 20] [--no-spin]

Each round runs what ``Predictor.__call__`` runs, in its order: ``check_points``,
``sensor_frame.to_model``, ``prepare_points`` (no-return points, the intensity check), the ground
check, ``preprocess()`` and the graph (not timed: they run between the scans, so that every stage
meets the caches as it does in the ``Predictor``), the budget and visibility checks around
``preprocess()`` ("budget"), and ``labels_from_outputs`` (the post-processing). The
``Predictor``'s "preprocess" timing is ``preprocess()`` plus the stages from ``to_model`` to
"budget". Prints min and median milliseconds of each stage and of their sum, as thread CPU
time (what a loaded machine inflates least) and wall time, the peak RSS and a checksum of the
labels. Run it on two commits in turn to compare them.
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from scan.export.bench_timing import machine_info
from scan.runtime.inputs import check_budget, precheck_budget, prepare_points, visibility_problem
from scan.runtime.io import read_bin
from scan.runtime.predictor import Predictor, labels_from_outputs
from scan.runtime.preprocess import preprocess
from scan.runtime.validate import check_points

STAGES = ("check_points", "to_model", "prepare_points", "ground", "budget", "postprocess")


def checks_after(prep: Any, fed: np.ndarray, p: Predictor) -> None:
    """The ``Predictor``'s checks after ``preprocess()``: the voxel and point budget, visibility."""
    check_budget(prep, name="scan", max_voxels=p.max_voxels, max_points=p.max_points)
    visibility_problem(fed, int(prep.in_range.shape[0]), p.config, name="scan")


def time_stages(points: np.ndarray, model: str | None, repeats: int, spin: bool = True
                ) -> tuple[dict[str, dict[str, list[float]]], np.ndarray]:
    """({stage or "sum": {"cpu", "wall": [ms per round]}}, the last round's labels) over ``repeats``
    rounds on one scan (float32[N, >=4])."""
    p = Predictor(model, threads=2, spin=spin)
    times = {k: {"cpu": [], "wall": []} for k in (*STAGES, "sum")}

    def timed(stage: str, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        c0, t0 = time.thread_time(), time.perf_counter()
        out = fn(*args, **kwargs)
        times[stage]["cpu"].append((time.thread_time() - c0) * 1e3)
        times[stage]["wall"].append((time.perf_counter() - t0) * 1e3)
        return out

    labels = np.zeros(0, np.uint32)
    for _ in range(repeats):
        q = timed("check_points", check_points, points, name="scan")
        m = timed("to_model", p.sensor_frame.to_model, q)
        fed, rows, _ = timed("prepare_points", prepare_points, m, p.policy, name="scan")
        timed("ground", p.sensor_frame.check_ground, m[:, :3], "scan")
        c0, t0 = time.thread_time(), time.perf_counter()
        precheck_budget(fed, p.config, name="scan", max_voxels=p.max_voxels)
        c1, t1 = time.thread_time(), time.perf_counter()
        prep = preprocess(fed, p.config, backend=p.pre_processing)
        timed("budget", checks_after, prep, fed, p)
        times["budget"]["cpu"][-1] += (c1 - c0) * 1e3
        times["budget"]["wall"][-1] += (t1 - t0) * 1e3
        outputs = p.run_graph(prep.feeds)
        labels = timed("postprocess", labels_from_outputs, m.shape[0], prep, outputs, p.config, rows, fed,
                       dataset=p.dataset).labels
        for key in ("cpu", "wall"):
            times["sum"][key].append(sum(times[s][key][-1] for s in STAGES))
    return times, labels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scan", type=Path)
    ap.add_argument("-m", "--model", default=None, help="ONNX model (default: the bundled one)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-spin", action="store_true", help="Predictor(spin=False): idle graph threads sleep")
    args = ap.parse_args()
    times, labels = time_stages(read_bin(args.scan), args.model, args.repeats, spin=not args.no_spin)
    info = machine_info()
    print(f"{args.scan.name} on {info['cpu']} (load {(info['load_average'] or [float('nan')])[0]:.1f}), "
          f"{args.repeats} rounds, the first two left out; ms, min / median")
    print(f"{'stage':<15} {'CPU':>15} {'wall':>15}")
    for stage, t in times.items():
        cells = [f"{np.min(t[k][2:]):.3f} / {np.median(t[k][2:]):.3f}" for k in ("cpu", "wall")]
        print(f"{stage:<15} {cells[0]:>15} {cells[1]:>15}")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {rss:.1f} MB; labels checksum {int(labels.astype(np.int64).sum())}")


if __name__ == "__main__":
    main()
