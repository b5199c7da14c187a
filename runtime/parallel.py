"""Segmenting many scans: in this process, or in N worker processes, and one shard of a dataset.

``run_scans`` reads each scan, runs a ``Predictor`` on it and writes its outputs
(``scan.runtime.outputs``). With ``jobs > 1`` it starts that many worker processes (``spawn``, so no
onnxruntime thread pool is ever forked), each with its own session of ``threads`` intra-op threads
(default: the usable cores divided by the jobs, at least 1). A scan's outputs do not depend on
which process ran it: the same file, byte for byte.

One rule for a batch, in ``_process`` for one process and for the workers alike: any exception while
reading or segmenting one scan becomes that scan's error in its ``ScanOutcome``, and the others go
on; only a failure of the output folder or of the model (workers that cannot open it) ends the run,
with ``RunAborted``. A worker that dies (the OOM killer's SIGKILL) is the error of the scan it held,
and another takes its place (``scan.runtime.workers``). On Ctrl-C the scans not started are
dropped, the workers finish the scan they hold (so no file is left half written) and the
KeyboardInterrupt propagates.

``shard(items, k, n)`` is every n-th item from the k-th (0-based), which lets a cluster's array
job split a dataset with no coordinator: task k of n runs ``scan-infer ... --shard k/n``.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Protocol, Sequence, TypeVar

from .inputs import GraphRunError, InputRangeError, ScanTooLargeError
from .io import ScanFileError, read_scan
from .outputs import write_outputs

if TYPE_CHECKING:
    from .predictor import PredictorOptions

__all__ = ["ScanTask", "ScanOutcome", "RunSettings", "RunAborted", "usable_cores", "worker_threads", "parse_shard",
           "shard", "picture_path", "run_scans"]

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
    and the input checks' ``warnings`` (``inputs.InputWarning``, each naming the file). ``fatal``:
    the error is the run's (its outputs could not be written), not only the scan's."""

    task: ScanTask
    error: str | None = None
    timings: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    fatal: bool = False


class RunAborted(RuntimeError):
    """The run cannot go on (output folder, model, workers); ``outcomes`` are the scans done so far."""

    def __init__(self, message: str, outcomes: Sequence[ScanOutcome]) -> None:
        super().__init__(message)
        self.outcomes = list(outcomes)


#: The errors the library raises for a bad scan; their messages name it and say what is wrong.
_NAMED_ERRORS = (ScanFileError, InputRangeError, ScanTooLargeError, GraphRunError, ValueError, OSError,
                 MemoryError)


@dataclass(frozen=True)
class RunSettings:
    """How every process segments and writes (picklable: it travels to the workers).

    model_path: ONNX file, None for the bundled model. threads: intra-op threads per process (None:
    onnxruntime's default in one process, ``worker_threads`` in workers). spin: onnxruntime's idle
    threads spin. output_format: a key of ``scan.runtime.outputs.OUTPUT_FORMATS``. objects: also
    write the objects JSON. input_format: a key of ``scan.runtime.io.SCAN_FORMATS``, None for each
    file's name. allow_no_intensity: files without intensity read as 0 there (``--intensity none``).
    predictor_options: the further ``Predictor`` settings (intensity policy, memory budget); None:
    the Predictor's defaults. ``open_predictor`` opens the model with all of these.
    render_dir: draw each scan into this folder, its PNG at the label's path below ``output_root``.
    """

    model_path: Path | None = None
    threads: int | None = None
    spin: bool = True
    output_format: str = "label"
    objects: bool = False
    input_format: str | None = None
    allow_no_intensity: bool = False
    predictor_options: PredictorOptions | None = None
    output_root: Path | None = None
    render_dir: Path | None = None


def open_predictor(settings: RunSettings, threads: int | None) -> Any:
    """The ``Predictor`` of a run: its model, ``threads`` intra-op threads and its settings."""
    from .predictor import Predictor

    options = {} if settings.predictor_options is None else settings.predictor_options.kwargs()
    return Predictor(settings.model_path, threads=threads, spin=settings.spin, **options)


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


def raise_if_interrupted(e: BaseException) -> None:
    """Re-raise the KeyboardInterrupt behind ``e``: a Ctrl-C that lands inside a library's compiled
    code can come out as a SystemError whose cause is the interrupt, and must still stop the run."""
    seen = e
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            raise KeyboardInterrupt from e
        seen = seen.__cause__ or seen.__context__


def _scan_error(task: ScanTask, e: BaseException) -> str:
    """The message of a scan's error: the library's named errors as they are, anything else with its
    type (a reader or post-processing bug must not end the batch, and must still say what it was)."""
    text = str(e) or type(e).__name__
    if not isinstance(e, _NAMED_ERRORS):
        logger.debug("%s: unexpected error", task.scan, exc_info=e)
        text = f"unexpected {type(e).__name__} while reading or segmenting it ({text})"
    return text if str(task.scan) in text else f"{task.scan}: {text}"


def _process(predictor, settings: RunSettings, task: ScanTask, tracker=None) -> ScanOutcome:
    """Read, segment (and track, with a ``tracking.DriveTracker``) and write one scan: the one rule of
    a batch, in one process or in a worker.

    Any exception while reading or segmenting the scan (or drawing its picture) becomes its
    ``error``. An OSError while writing its outputs is the output folder's failure: the outcome is
    ``fatal`` and the run ends. KeyboardInterrupt propagates.
    """
    try:
        points = read_scan(task.scan, settings.input_format, allow_no_intensity=settings.allow_no_intensity)
        result = predictor(points, name=str(task.scan))
        if tracker is not None:
            t0 = time.perf_counter()
            result = tracker.update(task.scan, result)
            result = replace(result, timings={**result.timings, "tracking": (time.perf_counter() - t0) * 1e3})
    except Exception as e:  # noqa: BLE001 - the batch rule: whatever one scan raises is its error
        raise_if_interrupted(e)
        return ScanOutcome(task, error=_scan_error(task, e))
    try:
        write_outputs(task.out, points, result, settings.output_format, objects=settings.objects)
        if settings.render_dir is not None:
            from .viz.scene import render_for_infer

            png = picture_path(settings.output_root, settings.render_dir, task.out)
            render_for_infer(task.scan, points, result, png, predictor.dataset)
    except OSError as e:
        where = e.filename or task.out.parent
        return ScanOutcome(task, error=f"{where}: cannot write the outputs of {task.scan} ({e.strerror or e})",
                           fatal=True)
    except Exception as e:  # noqa: BLE001 - e.g. a picture that cannot be drawn: this scan's error
        return ScanOutcome(task, error=_scan_error(task, e))
    return ScanOutcome(task, timings=dict(result.timings), warnings=tuple(result.input_warnings))


def picture_path(output_root: Path, render_dir: Path, label: Path) -> Path:
    """Where ``--render`` draws a scan whose label is ``label``: its path below ``output_root``,
    under ``render_dir``, .png."""
    return render_dir / label.relative_to(output_root).with_suffix(".png")


def run_scans(tasks: Sequence[ScanTask], settings: RunSettings, *, jobs: int = 1, predictor=None,
              on_done: Callable[[ScanOutcome], None] | None = None, tracker=None) -> list[ScanOutcome]:
    """Segment ``tasks`` and write their outputs; returns the outcomes in the order of ``tasks``.

    jobs: processes (1: here, with ``predictor`` if given, else a new one). tracker: a
    ``tracking.DriveTracker`` that every result goes through, in order (jobs must be 1). on_done: called in this
    process with each outcome as it arrives (progress). A bad scan is its outcome's error and the
    others go on. ``RunAborted`` (with the outcomes so far) when the run cannot go on: an output
    folder that fails, workers that cannot open the model or keep dying (``scan.runtime.workers``).
    """
    if jobs < 1 or (tracker is not None and jobs != 1):
        raise ValueError(f"jobs must be >= 1 (exactly 1 with a tracker), got {jobs}")
    if jobs > 1 and len(tasks) > 1:
        from .workers import run_in_workers

        jobs = min(jobs, len(tasks))
        per = RunSettings(**{**settings.__dict__, "threads": worker_threads(jobs, settings.threads)})
        logger.info("%d worker processes, %d intra-op threads each", jobs, per.threads)
        return run_in_workers(tasks, per, jobs, on_done)
    if predictor is None:
        predictor = open_predictor(settings, settings.threads)
    done: list[ScanOutcome] = []
    for task in tasks:
        done.append(_process(predictor, settings, task, tracker))
        if on_done is not None:
            on_done(done[-1])
        if done[-1].fatal:
            raise RunAborted(done[-1].error or "", done)
    return done
