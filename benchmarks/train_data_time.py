"""Data time of one training step (``scan.data.make_batch``: pre-processing and targets of a batch)
with the numpy and the compiled pre-processing, side by side.

Synthetic scans (``scan.synth.generate_scan``, seeds 0..) without augmentation (the same work
for either path); the two paths alternate every repeat. Prints the
median (min) wall and CPU ms of ``make_batch`` and of its ``preprocess`` call, per path.

    python benchmarks/train_data_time.py [--batch-size 4] [--repeats 10] [--config small|paper]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import scan.data as data
from scan.runtime import preprocess as pre
from scan.runtime.config import ScanConfig
from scan.synth import generate_scan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--config", choices=["small", "paper"], default="small")
    args = parser.parse_args()
    config = ScanConfig.preset(args.config)
    samples = []
    for seed in range(args.batch_size):
        scan = generate_scan(seed)
        semantic, key = data.instance_keys_kitti(scan.labels)
        samples.append(data.Sample(scan.points, semantic, key, f"synth-{seed}"))
    spent: dict[str, list[float]] = {}
    paths = ["numpy"] + (["compiled"] if pre.compiled_available() else [])
    original = data.preprocess
    for r in range(args.repeats + 2):  # two warm-up rounds (scratch, compiled kernels)
        for path in paths:
            inner = []

            def timed(*a, _path=path, _inner=inner, **k):
                t = time.perf_counter()
                out = original(*a, backend=_path, **k)
                _inner.append(time.perf_counter() - t)
                return out

            data.preprocess = timed
            t0, c0 = time.perf_counter(), time.process_time()
            data.make_batch(samples, config)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            data.preprocess = original
            if r >= 2:
                for key, v in ((f"{path} make_batch wall", wall), (f"{path} make_batch cpu", cpu),
                               (f"{path} preprocess wall", inner[0])):
                    spent.setdefault(key, []).append(v * 1e3)
    points = sum(s.points.shape[0] for s in samples)
    print(f"make_batch of {args.batch_size} synthetic scans ({points} points), config {args.config}, "
          f"{args.repeats} alternating repeats; ms, median (min)")
    for key, v in spent.items():
        print(f"{key:<28} {np.median(v):8.1f} ({min(v):.1f})")
    if len(paths) == 2:
        ratio = np.median(spent["numpy make_batch wall"]) / np.median(spent["compiled make_batch wall"])
        print(f"numpy / compiled, make_batch wall: {ratio:.2f}x")


if __name__ == "__main__":
    main()
