"""``scan-bench SEQUENCE --track``: the tracker's cost beside the Predictor's stages, over the scans of
one drive, in one process.

Every scan of the sequence (``velodyne/*.bin``, in name order) runs through the ``Predictor`` and
then through ``scan.runtime.tracking.DriveTracker`` (world frame when the sequence has
``poses.txt``, as ``scan-infer --track``). Per scan: pre-processing, graph, post-processing (the
Predictor's own timings), tracking, and end to end (from the points in memory to the tracked
result; reading the file is left out). The report gives the medians and the tracker's share of the
end-to-end median.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any, Callable

from scan.runtime.io import read_scan
from scan.runtime.predictor import Predictor
from scan.runtime.tracking import DriveTracker

__all__ = ["drive_scans", "run_drive_benchmark", "format_drive_report"]

STAGES = ("preprocess", "graph", "postprocess", "tracking", "end_to_end")


def drive_scans(sequence: Path) -> list[Path]:
    """The scans of a sequence folder (``velodyne/*.bin``, or ``*.bin``) in name order; ValueError when none."""
    folder = sequence / "velodyne" if (sequence / "velodyne").is_dir() else sequence
    scans = sorted(folder.glob("*.bin"))
    if not scans:
        raise ValueError(f"{sequence}: no .bin scans (looked in {folder}); --track times a drive: give its "
                         "sequence folder")
    return scans


def run_drive_benchmark(sequence: str | Path, model_path: str | Path | None, *, threads: int | None = None,
                        spin: bool = True, max_frames: int | None = None,
                        progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Time every scan of the drive in ``sequence`` (or its first ``max_frames``); returns a dict:
    ``frames``, ``poses`` (bool), ``median_ms`` and ``samples_ms`` (stage → list, ``STAGES``),
    ``tracking_share`` (median tracking / median end to end), ``objects_median``, ``threads``."""
    sequence = Path(sequence)
    scans = drive_scans(sequence)[:max_frames]
    predictor = Predictor(model_path, threads=threads, spin=spin)
    tracker = DriveTracker()
    samples: dict[str, list[float]] = {k: [] for k in STAGES}
    objects = []
    for done, scan in enumerate(scans, start=1):
        points = read_scan(scan)
        t0 = time.perf_counter()
        result = predictor(points, name=str(scan))
        t1 = time.perf_counter()
        tracked = tracker.update(scan, result)
        t2 = time.perf_counter()
        for k in ("preprocess", "graph", "postprocess"):
            samples[k].append(float(result.timings[k]))
        samples["tracking"].append((t2 - t1) * 1e3)
        samples["end_to_end"].append((t2 - t0) * 1e3)
        objects.append(len(tracked.tracks or {}))
        if progress is not None:
            progress(done, len(scans))
    med = {k: statistics.median(v) for k, v in samples.items()}
    return {"sequence": str(sequence), "frames": len(scans), "poses": (sequence / "poses.txt").is_file(),
            "threads": threads, "median_ms": med, "samples_ms": samples,
            "tracking_share": med["tracking"] / med["end_to_end"], "objects_median": statistics.median(objects)}


def format_drive_report(res: dict[str, Any]) -> str:
    """The table ``scan-bench SEQUENCE --track`` prints."""
    frame = "world frame (poses.txt)" if res["poses"] else "sensor frame (no poses.txt)"
    lines = [f"{res['frames']} scans of {res['sequence']}, tracked in the {frame}; "
             f"median {res['objects_median']:g} objects a scan",
             f"{'stage':<14}{'median ms':>10}{'share':>8}"]
    total = res["median_ms"]["end_to_end"]
    for k in STAGES:
        v = res["median_ms"][k]
        lines.append(f"{k.replace('_', ' '):<14}{v:>10.1f}{100 * v / total:>7.1f}%")
    lines.append(f"the tracker takes {100 * res['tracking_share']:.2f} % of the end-to-end time")
    return "\n".join(lines)
