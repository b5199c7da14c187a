"""Per-stage CPU time of the pre-processing, two implementations measured side by side.

Not a test (pytest does not collect it): a measurement script. By default it times the
implementation kept as the test oracle (``oracle_preprocess.py``, beside this file) against the
current numpy path of ``scan.runtime.preprocess``; ``--compare compiled`` times the numpy path
against the compiled one (the C extension's kernels). It runs both on the real sample, alternating every repeat, and
prints a markdown table of medians (and minima) of process CPU time per stage. CPU time rather than wall time: on a
shared machine it leaves out the time other processes hold the core (it still includes their
cache pressure).

A stage's time is exclusive (time inside a nested timed function counts for the inner one); "rest"
is the driver's own work (taking the kept points, source → voxel rows, reordering coordinates,
ordering the feeds).

    python tests/bench_preprocess_stages.py [--config small|paper] [--repeats 20] [--compare oracle|compiled] [SCAN.bin]

The compiled path's stages are its C entries: its point pass computes the s-voxel keys with the
features (counted under "crop + point features"); ``grid_group`` (the coarse keys, the grouping and
the pooling buckets' sizes) counts as "voxel keys", ``grid_plan`` (the column masks, the counts
and the order) as the lookup, and ``grid_fill`` writes the kernel maps, the pooling tables, the
source → voxel rows and the coordinates (all counted under "kernel maps").
"""

from __future__ import annotations

import argparse
import collections
import functools
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import oracle_preprocess as before  # noqa: E402
from helpers import REAL_SCAN  # noqa: E402

from scan.runtime import preprocess as after  # noqa: E402
from scan.runtime import preprocess as numpy_path  # noqa: E402
from scan.runtime.config import ScanConfig  # noqa: E402
from scan.runtime.io import read_bin  # noqa: E402

#: The functions of each stage, per implementation.
STAGES: dict[str, dict[str, list[str]]] = {
    "before": {
        "crop + point features": ["crop", "point_features"],
        "voxel keys, sort, unique": ["_point_keys", "_unique_keys", "_key_coords", "_padded_keys",
                                     "unique_voxels", "sparse_align"],
        "neighbour counts, lookups, reorder": ["_reorder", "_key_neighbour_counts", "_key_neighbour_rows",
                                               "_window_rows", "_slabs"],
        "kernel maps": ["conv_tables"],
        "pool tables": ["pool_tables"],
    },
    "after": {
        "crop + point features": ["crop", "point_features"],
        "voxel keys, sort, unique": ["point_keys", "group_keys", "key_coords", "coord_keys", "sparse_align"],
        "neighbour counts, lookups, reorder": ["neighbour_table", "count_order"],
        "kernel maps": ["conv_tables"],
        "pool tables": ["pool_tables"],
    },
    # The compiled path's kernels: functions of its C extension, wrapped where the module calls them.
    "compiled": {
        "crop + point features": ["points_pass"],
        "voxel keys, sort, unique": ["grid_scratch", "grid_group"],
        "neighbour counts, lookups, reorder": ["grid_plan"],
        "kernel maps": ["grid_fill"],
        "pool tables": [],
    },
}

_spent: dict[tuple[str, str], float] = collections.defaultdict(float)
_nested: list[float] = []


def _timed(module: ModuleType, name: str, label: tuple[str, str]) -> None:
    """Replace ``module.name`` (as the module's own code calls it) by a wrapper that adds its
    exclusive CPU time to ``_spent[label]``."""
    func = getattr(module, name)

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        start = time.process_time()
        _nested.append(0.0)
        try:
            return func(*args, **kwargs)
        finally:
            spent = time.process_time() - start
            _spent[label] += spent - _nested.pop()
            if _nested:
                _nested[-1] += spent

    setattr(module, name, wrapper)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scan", nargs="?", default=str(REAL_SCAN))
    parser.add_argument("--config", choices=["small", "paper"], default="small")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--compare", choices=["oracle", "compiled"], default="oracle",
                        help="oracle: the frozen oracle vs the numpy path; compiled: the numpy path vs the C kernels")
    args = parser.parse_args()
    points = read_bin(args.scan)
    config = ScanConfig.preset(args.config)
    if args.compare == "compiled":
        from scan.runtime import preprocess_compiled

        sides = {"before": numpy_path, "compiled": preprocess_compiled._c}
        run = {"before": functools.partial(numpy_path.preprocess, backend="numpy"),
               "compiled": functools.partial(numpy_path.preprocess, backend="compiled")}
        stages = {"before": STAGES["after"], "compiled": STAGES["compiled"]}
        header = ("numpy", "compiled")
    else:
        sides = {"before": before, "after": after}
        run = {"before": before.preprocess, "after": functools.partial(after.preprocess, backend="numpy")}
        stages = STAGES
        header = ("before (pre-#15)", "after")
    for side, module in sides.items():
        for stage, names in stages[side].items():
            for name in names:
                _timed(module, name, (side, stage))
    rows: dict[str, dict[str, list[float]]] = {side: collections.defaultdict(list) for side in sides}
    for _ in range(3):  # warm-up: scratch windows, caches, compiled kernels
        for side in sides:
            run[side](points, config)
    for _ in range(args.repeats):
        for side in sides:
            _spent.clear()
            start = time.process_time()
            run[side](points, config)
            total = time.process_time() - start
            for stage in stages[side]:
                rows[side][stage].append(_spent[(side, stage)] * 1e3)
            rows[side]["rest"].append((total - sum(_spent.values())) * 1e3)
            rows[side]["total"].append(total * 1e3)
    print(f"{args.scan}: {len(points)} points, config {args.config}, {args.repeats} alternating repeats; "
          "CPU ms, median (min)")
    first, second = list(sides)
    print(f"| stage | {header[0]} | {header[1]} | {header[0].split()[0]} / {header[1]} |\n|---|---|---|---|")
    for stage in [*STAGES["before"], "rest", "total"]:
        b, a = np.array(rows[first][stage]), np.array(rows[second][stage])
        ratio = f"{np.median(b) / np.median(a):.2f}×" if np.median(a) else "—"  # a stage the other counts elsewhere
        print(f"| {stage} | {np.median(b):.1f} ({b.min():.1f}) | {np.median(a):.1f} ({a.min():.1f}) | {ratio} |")


if __name__ == "__main__":
    main()
