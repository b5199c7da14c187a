"""Segmenting a recorded drive: every selected PointCloud2 message of a bag, one after the other,
or replayed at its recorded rate through the live loop (``scan.runtime.stream``).

``segment_drive`` runs the ``Predictor`` on each ``Frame`` and hands the result to a sink (per-frame
files, or a ``LabelledBagWriter``); the input contract applies per message, and a bad message is
that frame's ``FrameOutcome.error`` while the drive goes on. ``replay_realtime`` submits the frames
at the pace of their bag time, as a sensor would deliver them, to a ``LatestFrameLoop``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .bags import Frame, frame_points
from .inputs import GraphRunError
from .outputs import write_outputs
from .stream import LatestFrameLoop, StreamResult

__all__ = ["FrameOutcome", "Sink", "file_sink", "tracked_sink", "segment_drive", "replay_realtime", "stream_sink"]

#: Where a segmented frame goes: ``sink(frame, points float32[N, 4] as read, PanopticResult)``.
Sink = Callable[[Frame, np.ndarray, Any], None]
#: What one frame's failure can be: its layout, the input contract, the graph, the disk.
FRAME_ERRORS = (ValueError, GraphRunError, OSError, MemoryError)


@dataclass(frozen=True)
class FrameOutcome:
    """What became of one frame (its ``name``, ``index`` and ``stamp_ns``; not the message, so that
    a long drive's outcomes stay small): ``error`` (a message naming it) or its stage ``timings``
    (ms), and the input checks' ``warnings``."""

    name: str
    index: int
    stamp_ns: int
    error: str | None = None
    timings: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    #: The sink failed to write (the output folder's failure): the run ends after this frame.
    fatal: bool = False


def file_sink(out: Path, output_format: str, objects: bool = False) -> Sink:
    """A sink writing each frame's per-frame outputs as ``out/NNNNNN_<stamp ns>.label`` (or
    ``output_format``'s suffix), and with ``objects`` its ``.json``."""

    def sink(frame: Frame, points: np.ndarray, result: Any) -> None:
        write_outputs(out / f"{frame.stem}.label", points, result, output_format, objects=objects)

    return sink


def tracked_sink(sink: Sink, tracker: Any, poses: Any = None) -> Sink:
    """A sink that tracks each frame's objects before ``sink`` writes them: ``tracker`` (a
    ``tracking.Tracker``) updates the result at the frame's header stamp, in the world frame when
    ``poses`` (a ``bag_tf.TransformTree``) gives the frame's sensor a pose at that stamp, else in the
    sensor frame. Frames come in bag order; the tracker's time goes into the result's timings
    (``tracking``, ms)."""

    def sink_tracked(frame: Frame, points: np.ndarray, result: Any) -> None:
        t0 = time.perf_counter()
        pose = None if poses is None else poses.pose(frame.frame_id, frame.stamp_ns)
        tracked = tracker.update(result, pose=pose, stamp=frame.stamp_ns / 1e9)
        result.timings["tracking"] = (time.perf_counter() - t0) * 1e3
        sink(frame, points, tracked)

    return sink_tracked


def _named(error: BaseException | str, frame: Frame) -> str:
    """The error's message, prefixed with the frame's name unless it already starts with it."""
    text = str(error) or type(error).__name__
    return text if text.startswith(frame.name.split(" (")[0]) else f"{frame.name}: {text}"


def segment_drive(frames: Iterable[Frame], predictor: Any, sink: Sink, *, allow_no_intensity: bool = False,
                  on_done: Callable[[FrameOutcome], None] | None = None) -> list[FrameOutcome]:
    """Segment every frame in turn and give each result to ``sink``; returns the outcomes in order."""
    outcomes = []
    for frame in frames:
        ident = (frame.name, frame.index, frame.stamp_ns)
        if frame.error is not None:
            outcome = FrameOutcome(*ident, error=frame.error)
        else:
            outcome = _segment_frame(frame, ident, predictor, sink, allow_no_intensity)
        outcomes.append(outcome)
        if on_done is not None:
            on_done(outcome)
        if outcome.fatal:
            from .parallel import RunAborted

            raise RunAborted(outcome.error or "", outcomes)
    return outcomes


def _segment_frame(frame: Frame, ident: tuple, predictor: Any, sink: Sink, allow_no_intensity: bool) -> FrameOutcome:
    """The batch rule for one frame: whatever reading or segmenting it raises is its error (an
    unexpected exception named with its type); an OSError of the sink is the output's, and fatal."""
    try:
        points = frame_points(frame, allow_no_intensity=allow_no_intensity)
        result = predictor(points, name=frame.name)
    except FRAME_ERRORS as e:
        return FrameOutcome(*ident, error=_named(e, frame))
    except Exception as e:  # noqa: BLE001 - a bug on one frame must not end the drive
        from .parallel import raise_if_interrupted

        raise_if_interrupted(e)
        return FrameOutcome(*ident, error=_named(f"unexpected {type(e).__name__} while segmenting it ({e})", frame))
    try:
        sink(frame, points, result)
    except OSError as e:
        return FrameOutcome(*ident, error=f"{e.filename or 'output'}: cannot write the outputs of {frame.name} "
                                          f"({e.strerror or e})", fatal=True)
    return FrameOutcome(*ident, timings=dict(result.timings), warnings=tuple(result.input_warnings))


def replay_realtime(frames: Iterable[Frame], loop: LatestFrameLoop, *, allow_no_intensity: bool = False,
                    speed: float = 1.0, on_submit: Callable[[Frame], None] | None = None) -> list[str]:
    """Submit ``frames`` to ``loop`` at their recorded rate (bag time / ``speed``), as a sensor
    would, each with ``stamp=(frame, points)``; returns the errors of frames that could not be
    decoded (those are not submitted). Decoding a message is part of the caller's callback, so it
    happens here, before the frame's submission time."""
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    errors: list[str] = []
    t0_bag: int | None = None
    t0_wall = 0.0
    for frame in frames:
        if t0_bag is None:
            t0_bag, t0_wall = frame.log_ns, time.perf_counter()
        try:
            points = frame_points(frame, allow_no_intensity=allow_no_intensity)
        except ValueError as e:
            errors.append(_named(e, frame))
            continue
        delay = t0_wall + (frame.log_ns - t0_bag) / 1e9 / speed - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        loop.submit(points, stamp=(frame, points), name=frame.name)
        if on_submit is not None:
            on_submit(frame)
    return errors


def stream_sink(sink: Sink | None, errors: list[str]) -> Callable[[StreamResult], None]:
    """An ``on_result`` for ``replay_realtime``'s loop: the frames it ran go to ``sink``; failures
    (the model's, the sink's) are added to ``errors``."""

    def on_result(out: StreamResult) -> None:
        frame, points = out.stamp
        if out.error is not None:
            errors.append(_named(out.error, frame))
            return
        if sink is not None:
            try:
                sink(frame, points, out.result)
            except FRAME_ERRORS as e:
                errors.append(_named(e, frame))

    return on_result
