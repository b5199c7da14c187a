"""Memory over a long drive: resident memory per frame through the drive path of ``scan-infer`` and
through the live loop, on a synthetic bag of many frames. A study, not part of the package::

    python benchmarks/drive_memory.py --frames 2000 --distinct 10 --step 16 --work /tmp/drive_memory

It writes a bag of ``--frames`` messages cycling ``--distinct`` synthetic scans, each downsampled
to every ``--step``-th point (small frames keep 2,000 of them to minutes), then runs the bundled
model on it three ways, sampling this process's VmRSS after every frame: (1) ``segment_drive``
into per-frame ``.label`` files, (2) the same into a labelled MCAP, (3) ``replay_realtime`` at
``--rate`` through ``LatestFrameLoop``. It prints the peak RSS over the first and last 100 frames
of each, in MB.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import click
import numpy as np


def rss_mb() -> float:
    """This process's resident set size (MB), from /proc/self/status."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def windows(samples: list[float], n: int = 100) -> dict[str, float]:
    return {"first": max(samples[:n]), "last": max(samples[-n:]), "frames": len(samples)}


def make_bag(path: Path, frames: int, distinct: int, step: int, seed: int) -> None:
    from scan.synth import frame_seed, generate_scan
    from scan.synth_bag import write_drive

    scans = [np.ascontiguousarray(generate_scan(frame_seed(seed, "00", i)).points[::step]) for i in range(distinct)]
    write_drive(path, (scans[i % distinct] for i in range(frames)), storage="mcap")


@click.command()
@click.option("--frames", default=2000, show_default=True)
@click.option("--distinct", default=10, show_default=True)
@click.option("--step", default=16, show_default=True)
@click.option("--rate", default=20.0, show_default=True, help="Replay rate of the live loop (Hz of bag time).")
@click.option("--seed", default=11, show_default=True)
@click.option("--work", type=click.Path(path_type=Path), default=Path("/tmp/drive_memory"), show_default=True)
@click.option("--only", type=click.Choice(["labels", "mcap", "live"]), multiple=True,
              help="Run only these paths (each in a fresh process gives figures that do not share a heap).")
def main(frames: int, distinct: int, step: int, rate: float, seed: int, work: Path, only: tuple[str, ...]) -> None:
    from scan.runtime.bag_writer import LabelledBagWriter
    from scan.runtime.bags import iter_frames
    from scan.runtime.drive import file_sink, replay_realtime, segment_drive
    from scan.runtime.predictor import Predictor
    from scan.runtime.stream import LatestFrameLoop

    work.mkdir(parents=True, exist_ok=True)
    bag = work / "drive.mcap"
    if not bag.exists():
        t0 = time.perf_counter()
        make_bag(bag, frames, distinct, step, seed)
        click.echo(f"bag: {frames} frames, {bag.stat().st_size / 1e6:.0f} MB, in {time.perf_counter() - t0:.0f} s")
    predictor = Predictor(threads=2, intensity_scale=1 / 255)
    out: dict[str, dict] = {}

    only = only or ("labels", "mcap", "live")
    samples: list[float] = []
    if "labels" in only:
        t0 = time.perf_counter()
        segment_drive(iter_frames(bag, "/points"), predictor, file_sink(work / "labels", "label"),
                      on_done=lambda o: samples.append(rss_mb()))
        out["scan-infer path, .label files"] = {**windows(samples), "s": time.perf_counter() - t0}
    if "mcap" in only:
        samples = []
        t0 = time.perf_counter()
        target = work / "result.mcap"
        target.unlink(missing_ok=True)
        with LabelledBagWriter(target, "/points") as writer:
            segment_drive(iter_frames(bag, "/points"), predictor, writer.write_frame,
                          on_done=lambda o: samples.append(rss_mb()))
        out["scan-infer path, labelled MCAP"] = {**windows(samples), "s": time.perf_counter() - t0}
    if "live" in only:
        samples = []
        t0 = time.perf_counter()
        loop = LatestFrameLoop(predictor, on_result=lambda r: None)
        replay_realtime(iter_frames(bag, "/points"), loop, speed=rate / 10.0,
                        on_submit=lambda f: samples.append(rss_mb()))
        totals = loop.close()
        out["live loop (replay)"] = {**windows(samples), "s": time.perf_counter() - t0, "done": totals.done,
                                     "dropped": totals.dropped}
    for k, v in out.items():
        click.echo(f"{k}: peak RSS first 100 frames {v['first']:.1f} MB, last 100 {v['last']:.1f} MB "
                   f"({v['frames']} frames, {v['s']:.0f} s)" + (f", done {v['done']}, dropped {v['dropped']}"
                                                                if "done" in v else ""))
    (work / f"memory_{'_'.join(only)}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
