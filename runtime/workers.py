"""Worker processes of ``run_scans(..., jobs=N)``: one scan at a time each, over a pipe of its own.

Each worker is a ``spawn`` process (no onnxruntime thread pool is ever forked) that opens its own
``Predictor`` and then takes (index, task) pairs from its pipe, runs ``parallel._process`` on each
and sends the outcome back. The parent therefore always knows which scan each worker holds:

* a worker that dies (SIGKILL from the kernel's out-of-memory killer, a crash in native code) is
  the error of the scan it had begun (a scan it had not yet read is handed to another worker),
  and a new worker takes its place; when workers keep dying with no scan done in between, the run
  ends with ``RunAborted``;
* a worker that cannot open the model ends the run with ``RunAborted`` naming the model's error;
* workers end with their parent: on Linux the kernel sends them SIGKILL when it dies
  (``prctl(PR_SET_PDEATHSIG)``); elsewhere a thread of the worker watches its parent's pid.
  A killed parent thus leaves no process holding the caller's stdout.

On Ctrl-C (workers ignore SIGINT: the parent decides) no further scan is handed out, each worker
finishes the one it holds and then exits.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from multiprocessing import get_context
from multiprocessing.connection import Connection, wait
from typing import Callable, Sequence

from .parallel import RunAborted, RunSettings, ScanOutcome, ScanTask, _process, open_predictor

__all__ = ["run_in_workers", "die_with_parent"]

logger = logging.getLogger(__name__)

#: Workers that may die in a row, with no scan finished in between, before the run ends.
MAX_DEATHS_IN_A_ROW = 3
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """Make this process end when ``parent_pid`` (its parent) dies: PR_SET_PDEATHSIG on Linux, a
    watching thread elsewhere (or when prctl is unavailable)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0:
                if os.getppid() != parent_pid:  # the parent died before prctl took effect
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_main(conn: Connection, settings: RunSettings, parent_pid: int) -> None:
    """A worker: open the model, then segment each (index, task) received until None or EOF."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    try:
        predictor = open_predictor(settings, settings.threads)
    except Exception as e:  # noqa: BLE001 - reported to the parent, which ends the run
        conn.send(("failed", f"{type(e).__name__}: {e}"))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        index, task = msg
        try:
            conn.send(("started", index))
        except (BrokenPipeError, OSError):
            return
        outcome = _process(predictor, settings, task)
        try:
            conn.send(("done", index, outcome))
        except (BrokenPipeError, OSError):
            return


@dataclass
class _Worker:
    process: object  # multiprocessing.Process
    conn: Connection
    holds: int | None = None  # index of the task it was given and has not answered
    started: bool = False  # it said it began that task (a task it never read is handed out again)


def _death(exitcode: int | None) -> str:
    """Words for a dead worker's exit code (negative: the signal that killed it)."""
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        note = ", as the kernel's out-of-memory killer does" if -exitcode == signal.SIGKILL else ""
        return f"killed by {name}{note}"
    return f"exit status {exitcode}"


class _Pool:
    """N workers, each holding at most one task; the parent's side of the pipes."""

    def __init__(self, settings: RunSettings, jobs: int) -> None:
        self.settings, self.ctx = settings, get_context("spawn")
        self.workers = [self._start() for _ in range(jobs)]

    def _start(self) -> _Worker:
        parent, child = self.ctx.Pipe(duplex=True)
        process = self.ctx.Process(target=_worker_main, args=(child, self.settings, os.getpid()),
                                   name="scan-infer-worker", daemon=True)
        process.start()
        child.close()
        return _Worker(process, parent)

    def replace(self, w: _Worker) -> None:
        w.conn.close()
        w.process.join(timeout=5)
        self.workers[self.workers.index(w)] = self._start()

    def give(self, w: _Worker, index: int, task: ScanTask) -> bool:
        """Hand ``task`` to ``w``; False when its pipe is already broken (it died idle)."""
        try:
            w.conn.send((index, task))
        except (BrokenPipeError, OSError):
            return False
        w.holds, w.started = index, False
        return True

    def stop(self, *, wait_for_scans: bool) -> None:
        """Tell every worker to exit after its scan; join them (or kill them at once)."""
        for w in self.workers:
            try:
                w.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for w in self.workers:
            if not wait_for_scans:
                w.process.kill()
            w.process.join()
            w.conn.close()


def run_in_workers(tasks: Sequence[ScanTask], settings: RunSettings, jobs: int,
                   on_done: Callable[[ScanOutcome], None] | None) -> list[ScanOutcome]:
    """``run_scans`` with ``jobs`` worker processes; outcomes in the order of ``tasks``."""
    run = _Run(tasks, on_done)
    pool = _Pool(settings, jobs)
    graceful = False
    try:
        run.feed(pool)
        graceful = True
    except RunAborted as e:
        graceful = True
        run.drain(pool)  # the scans the other workers hold are finished and counted
        raise RunAborted(str(e), run.outcomes()) from None
    except KeyboardInterrupt:
        graceful = True  # the workers finish the scan they hold, so no file is left half written
        raise
    finally:
        pool.stop(wait_for_scans=graceful)
    return run.outcomes()


class _Run:
    """The parent's bookkeeping: tasks not yet handed out, outcomes received, deaths in a row."""

    def __init__(self, tasks: Sequence[ScanTask], on_done) -> None:
        self.tasks, self.on_done = tasks, on_done
        self.todo = deque(range(len(tasks)))
        self.done: dict[int, ScanOutcome] = {}
        self.deaths = 0

    def outcomes(self) -> list[ScanOutcome]:
        return [self.done[i] for i in sorted(self.done)]

    def finish(self, index: int, outcome: ScanOutcome) -> None:
        self.done[index] = outcome
        if self.on_done is not None:
            self.on_done(outcome)

    def hand_out(self, pool: _Pool) -> None:
        """Give every idle worker the next task; a worker found dead is replaced (no scan lost)."""
        for k in range(len(pool.workers)):
            w = pool.workers[k]
            if w.holds is None and self.todo:
                if pool.give(w, self.todo[0], self.tasks[self.todo[0]]):
                    self.todo.popleft()
                else:
                    self.died(pool, w, None)

    def died(self, pool: _Pool, w: _Worker, index: int | None) -> None:
        """A worker is dead: its scan (if it held one) gets the error, and a new worker starts."""
        w.process.join(timeout=5)
        how = _death(w.process.exitcode)
        self.deaths += 1
        if index is not None and not w.started:
            self.todo.appendleft(index)  # it died before reading the task: not that scan's fault
        elif index is not None:
            scan = self.tasks[index].scan
            logger.warning("worker process %s died (%s) holding %s", w.process.pid, how, scan)
            self.finish(index, ScanOutcome(self.tasks[index], error=f"{scan}: the worker process segmenting it "
                                           f"died ({how}); a new worker took its place"))
        if self.deaths > MAX_DEATHS_IN_A_ROW:
            raise RunAborted(f"worker processes keep dying ({self.deaths} in a row, the last {how}); "
                             "the run cannot go on", self.outcomes())
        pool.replace(w)

    def receive(self, w: _Worker) -> bool:
        """Take a worker's answer if one is waiting; True when it answered."""
        try:
            msg = w.conn.recv()
        except (EOFError, OSError):
            return False
        if msg[0] == "failed":
            raise RunAborted(f"a worker process cannot open the model: {msg[1]}", self.outcomes())
        if msg[0] == "started":
            w.started = True
            return True
        _, index, outcome = msg
        w.holds, self.deaths = None, 0
        self.finish(index, outcome)
        if outcome.fatal:
            raise RunAborted(outcome.error or "", self.outcomes())
        return True

    def feed(self, pool: _Pool) -> None:
        """Hand out tasks and collect outcomes until every task has one (RunAborted if it cannot)."""
        while True:
            self.hand_out(pool)
            busy = [w for w in pool.workers if w.holds is not None]
            if not busy:
                if not self.todo:
                    return
                continue
            ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy])
            for w in busy:
                if w.conn in ready or w.conn.poll():
                    if not self.receive(w):  # end of file: it is gone
                        self.died(pool, w, w.holds)
                elif w.process.sentinel in ready:
                    self.died(pool, w, w.holds)

    def drain(self, pool: _Pool) -> None:
        """After an abort: wait for the scans the live workers hold and record their outcomes."""
        for w in pool.workers:
            if w.holds is None or not w.process.is_alive():
                continue
            while w.conn in wait([w.conn, w.process.sentinel]):
                try:
                    msg = w.conn.recv()
                except (EOFError, OSError):
                    break
                if msg[0] == "done":
                    w.holds = None
                    self.finish(msg[1], msg[2])
                    break
