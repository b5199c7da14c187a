"""A live loop that keeps up with a sensor: the newest frame wins (numpy and threading only).

A stack's callback hands every scan to ``LatestFrameLoop.submit(points, stamp)``, which never
blocks: it puts the scan in a one-place slot and returns. One worker thread runs the ``Predictor``
on whatever the slot holds when it is free, so it always takes the newest scan. A scan still in the
slot when a newer one arrives is *overtaken*: dropped and counted. With ``deadline_ms`` a scan that
waited longer than that before the worker got to it is *stale*: dropped and counted too. Nothing
queues up, so the latency of a scan (submission to result) stays under one model time plus the wait
for the scan in progress, however slow the model is against the sensor's rate.

Each ``StreamResult`` carries its stamp, its latency, its wait and the predictor's stage times;
``totals()`` gives the running counts (frames in, done, failed, dropped overtaken / stale) and the
latency p50 / p95 (over the last ``history`` results) and max at any time. Results go to
``on_result`` (called in the worker thread: publish from there) and ``latest()``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

__all__ = ["StreamResult", "StreamTotals", "LatestFrameLoop"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class StreamResult:
    """One scan the worker ran.

    seq: submission number (0-based); stamp: what ``submit`` was given; result: the
    ``PanopticResult`` (None when ``error``); submitted / started / finished: ``time.perf_counter()``
    seconds; timings: ms of ``wait`` (slot to worker) and the predictor's stages.
    """

    seq: int
    stamp: Any
    result: Any
    error: str | None
    submitted: float
    started: float
    finished: float
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def latency_ms(self) -> float:
        """Milliseconds from ``submit`` to the result."""
        return (self.finished - self.submitted) * 1e3

    @property
    def wait_ms(self) -> float:
        """Milliseconds the scan waited in the slot."""
        return (self.started - self.submitted) * 1e3


@dataclass(frozen=True)
class StreamTotals:
    """Running counts: frames_in = done + failed + dropped_overtaken + dropped_stale + waiting + running.

    Latencies in ms over the last ``history`` results (``latency_max_ms``: over all); NaN before the first.
    """

    frames_in: int
    done: int
    failed: int
    dropped_overtaken: int
    dropped_stale: int
    waiting: int
    running: int
    latency_p50_ms: float
    latency_p95_ms: float
    latency_max_ms: float

    @property
    def dropped(self) -> int:
        return self.dropped_overtaken + self.dropped_stale

    def line(self) -> str:
        """One line for a log or a terminal."""
        stale = f" ({self.dropped_stale} stale)" if self.dropped_stale else ""
        return (f"frames in {self.frames_in}, done {self.done}, failed {self.failed}, dropped {self.dropped}{stale}; "
                f"latency ms p50 {self.latency_p50_ms:.0f}, p95 {self.latency_p95_ms:.0f}, "
                f"max {self.latency_max_ms:.0f}")


@dataclass
class _Pending:
    seq: int
    points: np.ndarray
    stamp: Any
    submitted: float
    name: str
    taken: float = 0.0


class LatestFrameLoop:
    """Latest-frame-wins worker around a ``Predictor`` (anything called as ``predictor(points, name=)``).

    deadline_ms: drop a scan that waited longer than this for the worker (None: no deadline).
    on_result: called with each ``StreamResult`` in the worker thread (its exceptions are logged).
    history: how many latest latencies the percentiles cover. name: prefix of the scans' names in
    messages (``name#seq``). Use as a context manager, or call ``close()``.
    """

    def __init__(self, predictor: Callable[..., Any], *, deadline_ms: float | None = None,
                 on_result: Callable[[StreamResult], None] | None = None, history: int = 4096,
                 name: str = "stream") -> None:
        if deadline_ms is not None and not deadline_ms > 0:
            raise ValueError(f"deadline_ms must be positive, got {deadline_ms}")
        self.predictor = predictor
        self.deadline_s = None if deadline_ms is None else deadline_ms / 1e3
        self.on_result = on_result
        self.name = name
        self._cond = threading.Condition()
        self._slot: _Pending | None = None
        self._running = False
        self._closing = False
        self._seq = 0
        self._counts = dict(done=0, failed=0, overtaken=0, stale=0)
        self._latencies: deque[float] = deque(maxlen=history)
        self._max_latency = float("nan")
        self._latest: StreamResult | None = None
        self._thread = threading.Thread(target=self._work, name=f"{name}-worker", daemon=True)
        self._thread.start()

    # ----- the stack's side -----------------------------------------------------------------------

    def submit(self, points: np.ndarray, stamp: Any = None, *, name: str | None = None) -> int:
        """Hand over a scan (float32[N, >=4], not modified afterwards by the caller); never blocks
        on the model. Returns its sequence number. A scan still waiting is dropped (overtaken).
        name: what the predictor's messages call it (default ``<loop name>#<seq>``)."""
        with self._cond:
            # Both times are read under the lock, so a scan that started before another was
            # submitted never had that one waiting (the invariant the tests check).
            now = time.perf_counter()
            if self._closing:
                raise RuntimeError(f"{self.name}: submit after close")
            if self._slot is not None:
                self._counts["overtaken"] += 1
            seq = self._seq
            self._seq += 1
            self._slot = _Pending(seq, points, stamp, now, name or f"{self.name}#{seq}")
            self._cond.notify_all()
        return seq

    def latest(self) -> StreamResult | None:
        """The newest result so far (None before the first)."""
        with self._cond:
            return self._latest

    def totals(self) -> StreamTotals:
        """The running counts and latency statistics (consistent with each other)."""
        with self._cond:
            c = dict(self._counts)
            lat = np.asarray(self._latencies, np.float64)
            waiting, running = int(self._slot is not None), int(self._running)
            frames_in, top = self._seq, self._max_latency
        p50, p95 = (float(np.percentile(lat, 50)), float(np.percentile(lat, 95))) if lat.size else (float("nan"),) * 2
        return StreamTotals(frames_in, c["done"], c["failed"], c["overtaken"], c["stale"], waiting, running,
                            p50, p95, top)

    def close(self, *, drain: bool = True, timeout: float | None = None) -> StreamTotals:
        """Stop the worker: with ``drain`` after the waiting scan (if any) ran, else dropping it
        (counted as overtaken). Returns the final totals."""
        with self._cond:
            self._closing = True
            if not drain and self._slot is not None:
                self._slot = None
                self._counts["overtaken"] += 1
            self._cond.notify_all()
        self._thread.join(timeout)
        return self.totals()

    def __enter__(self) -> "LatestFrameLoop":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close(drain=exc[0] is None)

    # ----- the worker -----------------------------------------------------------------------------

    def _take(self) -> _Pending | None:
        """The newest scan that is not stale, once there is one (None: closing and nothing left)."""
        with self._cond:
            while True:
                while self._slot is None and not self._closing:
                    self._cond.wait()
                item, self._slot = self._slot, None
                if item is None:
                    return None
                item.taken = time.perf_counter()
                if self.deadline_s is not None and item.taken - item.submitted > self.deadline_s:
                    self._counts["stale"] += 1
                    continue
                self._running = True
                return item

    def _run(self, item: _Pending) -> StreamResult:
        started = item.taken
        result, error, timings = None, None, {}
        try:
            result = self.predictor(item.points, name=item.name)
            timings = dict(getattr(result, "timings", {}))
        except Exception as e:  # noqa: BLE001 - a live loop outlives any one bad scan
            error = str(e) or type(e).__name__
            logger.warning("%s: %s", item.name, error)
        finished = time.perf_counter()
        return StreamResult(item.seq, item.stamp, result, error, item.submitted, started, finished,
                            {"wait": (started - item.submitted) * 1e3, **timings})

    def _work(self) -> None:
        while True:
            item = self._take()
            if item is None:
                return
            out = self._run(item)
            with self._cond:
                self._counts["failed" if out.error else "done"] += 1
                if out.error is None:
                    self._latencies.append(out.latency_ms)
                    self._max_latency = (out.latency_ms if not self._max_latency >= out.latency_ms
                                         else self._max_latency)
                    self._latest = out
                self._running = False
            if self.on_result is not None:
                try:
                    self.on_result(out)
                except Exception:  # noqa: BLE001
                    logger.exception("%s: on_result failed on #%d", self.name, out.seq)
