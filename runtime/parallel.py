"""Segmenting many scans: in this process, or in N worker processes, and one shard of a dataset.

``run_scans`` reads each scan, runs a ``Predictor`` on it and writes its outputs
(``scan.runtime.outputs``). With ``jobs > 1`` it starts that many worker processes (``spawn``, so no
onnxruntime thread pool is ever forked), each with its own session of ``threads`` intra-op threads
(default: the usable cores divided by the jobs, at least 1). A scan's outputs do not depend on
which process ran it: the same file, byte for byte. A bad scan is reported in its ``ScanOutcome``
and the others go on. On Ctrl-C the scans not started are cancelled, the workers finish the scan
they hold (so no file is left half written) and the KeyboardInterrupt propagates.

``shard(items, k, n)`` is every n-th item from the k-th (0-based), which lets a cluster's array
job split a dataset with no coordinator: task k of n runs ``scan-infer ... --shard k/n``.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Callable, Protocol, Sequence, TypeVar

from .inputs import GraphRunError
from .io import ScanFileError, read_scan
from .outputs import write_outputs

__all__ = ["ScanTask", "ScanOutcome", "RunSettings", "usable_cores", "worker_threads", "parse_shard", "shard",
           "run_scans"]

logger = logging.getLogger(__name__)
T = TypeVar("T")


class ScanTask(Protocol):
    """One scan to segment (``scan.runtime.cli.Job``): where it is and the ``.label`` path its
    outputs are named after (picklable, for the workers)."""

    scan: Path
    out: Path


@dataclass(frozen=True)
class ScanOutcome:
    """What became of one scan: ``error`` (a message naming the file) or its stage ``timings`` (ms),
    and the input checks' ``warnings`` (each naming the file)."""

    task: ScanTask
    error: str | None = None
    timings: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class RunSettings:
    """How every process segments and writes (picklable: it travels to the workers).

    model_path: ONNX file, None for the bundled model. threads: intra-op threads per process (None:
    onnxruntime's default in one process, ``worker_threads`` in workers). spin: onnxruntime's idle
    threads spin. output_format: a key of ``scan.runtime.outputs.OUTPUT_FORMATS``. objects: also
    write the objects JSON. input_format: a key of ``scan.runtime.io.SCAN_FORMATS``, None for each
    file's name. allow_no_intensity: files without intensity read as 0 there (``--intensity none``).
    predictor_options: further ``Predictor`` keyword arguments (intensity policy, memory budget).
    render_dir: draw each scan into this folder, its PNG at the label's path below ``output_root``.
    """

    model_path: Path | None = None
    threads: int | None = None
    spin: bool = True
    output_format: str = "label"
    objects: bool = False
    input_format: str | None = None
    allow_no_intensity: bool = False
    predictor_options: dict = field(default_factory=dict)
    output_root: Path | None = None
    render_dir: Path | None = None


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def worker_threads(jobs: int, threads: int | None = None) -> int:
    """Intra-op threads of each of ``jobs`` workers: ``threads`` if given, else cores // jobs (>= 1)."""
    return threads if threads is not None else max(1, usable_cores() // jobs)


def parse_shard(text: str) -> tuple[int, int]:
    """'K/N' -> (K, N) with 0 <= K < N; ValueError with the reason otherwise."""
    try:
        k_text, n_text = text.split("/")
        k, n = int(k_text), int(n_text)
    except ValueError:
        raise ValueError(f"expected K/N with integers, e.g. 0/4, got {text!r}") from None
    if n < 1 or not 0 <= k < n:
        raise ValueError(f"K/N needs N >= 1 and 0 <= K < N (K counts from 0), got {text!r}")
    return k, n


def shard(items: Sequence[T], k: int, n: int) -> list[T]:
    """Items k, k + n, k + 2n, ... of ``items`` (0 <= k < n): the n shards are disjoint and cover them."""
    return list(items[k::n])


def _process(predictor, settings: RunSettings, task: ScanTask, tracker=None) -> ScanOutcome:
    """Read, segment (and track, with a ``tracking.DriveTracker``) and write one scan; scan, graph
    and file errors become the outcome's message."""
    try:
        points = read_scan(task.scan, settings.input_format, allow_no_intensity=settings.allow_no_intensity)
        result = predictor(points, name=str(task.scan))
        if tracker is not None:
            t0 = time.perf_counter()
            result = tracker.update(task.scan, result)
            result.timings["tracking"] = (time.perf_counter() - t0) * 1e3
        write_outputs(task.out, points, result, settings.output_format, objects=settings.objects)
        if settings.render_dir is not None:
            from .viz.cli import render_for_infer

            png = settings.render_dir / task.out.relative_to(settings.output_root).with_suffix(".png")
            render_for_infer(task.scan, points, result, png, predictor.config.num_classes)
    except (ScanFileError, ValueError, OSError, GraphRunError, MemoryError) as e:
        text = str(e) or type(e).__name__
        return ScanOutcome(task, error=text if str(task.scan) in text else f"{task.scan}: {text}")
    return ScanOutcome(task, timings=dict(result.timings), warnings=tuple(result.input_warnings))


# ----- worker processes ---------------------------------------------------------------------------

_worker: tuple[object, RunSettings] | None = None


def _init_worker(settings: RunSettings) -> None:
    """Worker start: ignore Ctrl-C (the parent decides) and open this worker's own session."""
    from .predictor import Predictor

    global _worker
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _worker = (Predictor(settings.model_path, threads=settings.threads, spin=settings.spin,
                         **settings.predictor_options), settings)


def _run_in_worker(task: ScanTask) -> ScanOutcome:
    assert _worker is not None, "worker not initialised"
    predictor, settings = _worker
    return _process(predictor, settings, task)


def run_scans(tasks: Sequence[ScanTask], settings: RunSettings, *, jobs: int = 1, predictor=None,
              on_done: Callable[[ScanOutcome], None] | None = None, tracker=None) -> list[ScanOutcome]:
    """Segment ``tasks`` and write their outputs; returns the outcomes in the order of ``tasks``.

    jobs: processes (1: here, with ``predictor`` if given, else a new one). tracker: a
    ``tracking.DriveTracker`` that every result goes through, in order (jobs must be 1). on_done: called in this
    process with each outcome as it arrives (progress). The model must load (the caller checks it):
    a worker that cannot open it stops the run with the pool's error.
    """
    if jobs < 1 or (tracker is not None and jobs != 1):
        raise ValueError(f"jobs must be >= 1 (exactly 1 with a tracker), got {jobs}")
    done: dict[int, ScanOutcome] = {}
    if jobs == 1 or len(tasks) <= 1:
        if predictor is None:
            from .predictor import Predictor

            predictor = Predictor(settings.model_path, threads=settings.threads, spin=settings.spin,
                                  **settings.predictor_options)
        for i, task in enumerate(tasks):
            done[i] = _process(predictor, settings, task, tracker)
            if on_done is not None:
                on_done(done[i])
        return [done[i] for i in range(len(tasks))]

    jobs = min(jobs, len(tasks))
    per = RunSettings(**{**settings.__dict__, "threads": worker_threads(jobs, settings.threads)})
    logger.info("%d worker processes, %d intra-op threads each", jobs, per.threads)
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn"), initializer=_init_worker,
                               initargs=(per,))
    try:
        pending: dict[Future, int] = {pool.submit(_run_in_worker, t): i for i, t in enumerate(tasks)}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                i = pending.pop(fut)
                done[i] = fut.result()
                if on_done is not None:
                    on_done(done[i])
    except BaseException:
        # Ctrl-C (or a broken pool): drop what has not started; workers finish the scan they hold.
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return [done[i] for i in range(len(tasks))]
