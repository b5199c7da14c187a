"""The Predictor's work outside the graph after pre-processing, by path, on one scan, interleaved.

    python benchmarks/postprocess_paths.py SCAN.bin [-m MODEL] [--repeats 15]

Runs the model once, then times on its outputs, round after round in turn: the frozen
implementation the searches replaced (``tests/oracle_postprocess.py``: "before"), today's numpy
fallback ("numpy") and the compiled kernels ("compiled"), each as the post-processing stage
(``labels_from_outputs``: grouping, instance cleanup, the class of out-of-range points, the label
words) plus the ground check every scan gets (``sensor_frame.ground_height_numpy`` on the numpy
path, the compiled ``ground_height`` on the other). Prints min and median milliseconds per stage,
of wall time and of the thread's CPU time (which a loaded machine inflates less: it leaves out the
time the thread waits for a core), checks that the labels are equal bit for bit and the ground
heights of the numpy and compiled paths to 1e-6 m ("before" had another estimate), and names the
CPU.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import oracle_postprocess as oracle  # noqa: E402

from scan.export.bench_timing import machine_info  # noqa: E402
from scan.runtime import cleanup  # noqa: E402
from scan.runtime.inputs import prepare_points  # noqa: E402
from scan.runtime.io import read_bin  # noqa: E402
from scan.runtime.predictor import Predictor, labels_from_outputs  # noqa: E402
from scan.runtime.preprocess import preprocess  # noqa: E402
from scan.runtime.sensor_frame import ground_height, ground_height_numpy  # noqa: E402


def time_paths(points: np.ndarray, model: str | None, repeats: int) -> dict[str, dict[str, list[float]]]:
    """{path: {"post", "ground", "post_cpu", "ground_cpu": [ms]}} over ``repeats`` interleaved rounds
    on one scan (wall and thread CPU time)."""
    predictor = Predictor(model, threads=2)
    fed, rows, _ = prepare_points(predictor.sensor_frame.to_model(points), predictor.policy, name="scan")
    prep = preprocess(fed, predictor.config)
    outputs = predictor.run_graph(prep.feeds)
    # The frozen implementation predates the small-instance rule: compare the paths with it off.
    config, n = predictor.config.replace(small_instance_points=0), points.shape[0]
    kernels = cleanup.compiled_kernels()

    def new(path: str):
        def run() -> np.ndarray:
            cleanup._compiled = kernels if path == "compiled" else None
            try:
                return labels_from_outputs(n, prep, outputs, config, rows, fed).labels
            finally:
                cleanup._compiled = kernels
        return run

    paths = {"before": (lambda: oracle.oracle_labels(n, prep, outputs, config, rows, fed)[0], oracle.ground_height),
             "numpy": (new("numpy"), ground_height_numpy)}
    if kernels is not None:
        paths["compiled"] = (new("compiled"), ground_height)
    want, height = paths["before"][0](), ground_height_numpy(fed[:, :3])
    times: dict[str, dict[str, list[float]]] = {
        p: {"post": [], "ground": [], "post_cpu": [], "ground_cpu": []} for p in paths}
    for _ in range(repeats):
        for path, (post, ground) in paths.items():
            t0, c0 = time.perf_counter(), time.thread_time()
            labels = post()
            t1, c1 = time.perf_counter(), time.thread_time()
            h = ground(fed[:, :3])
            t2, c2 = time.perf_counter(), time.thread_time()
            if labels.tobytes() != want.tobytes():
                raise SystemExit(f"{path}: the labels differ from the frozen implementation's")
            if path != "before" and ((h is None) != (height is None) or (h is not None and abs(h - height) > 1e-6)):
                raise SystemExit(f"{path}: the ground height {h} differs from numpy's {height}")
            for key, ms in (("post", t1 - t0), ("ground", t2 - t1), ("post_cpu", c1 - c0), ("ground_cpu", c2 - c1)):
                times[path][key].append(ms * 1e3)
            time.sleep(0.02)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scan", type=Path)
    ap.add_argument("-m", "--model", default=None, help="ONNX model (default: the bundled one)")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    times = time_paths(read_bin(args.scan), args.model, args.repeats)
    info = machine_info()
    load = (info['load_average'] or [float('nan')])[0]
    print(f"{args.scan.name} on {info['cpu']} (load {load:.1f}), {args.repeats} interleaved rounds, "
          "labels equal bit for bit, ground heights to 1e-6 m; ms, min / median")
    print(f"{'path':<10} {'post wall':>15} {'ground wall':>13} {'post CPU':>15} {'ground CPU':>13} {'sum CPU':>15}")
    for path, t in times.items():
        a = {k: np.asarray(v) for k, v in t.items()}
        cells = [f"{a[k].min():.2f} / {np.median(a[k]):.2f}" for k in ("post", "ground", "post_cpu", "ground_cpu")]
        total = a["post_cpu"] + a["ground_cpu"]
        print(f"{path:<10} {cells[0]:>15} {cells[1]:>13} {cells[2]:>15} {cells[3]:>13} "
              f"{total.min():.2f} / {np.median(total):.2f}")


if __name__ == "__main__":
    main()
