"""``scan-infer DRIVE``: a recorded drive (MCAP, rosbag2 sqlite3 or folder, ROS 1 bag) in, per-frame
files or a labelled bag out, or a replay at the recorded rate through the live loop (``--realtime``).

The options here only apply when INPUT is a bag; ``scan.runtime.cli`` hands such a run over to
``run_drive``.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

import click

from .clistyle import plural, progressbar
from .parallel import RunAborted

__all__ = ["drive_options", "run_drive", "show_drive_info"]


def drive_options(f):
    """scan-infer's options for a bag input (topic, window, output bag, live replay)."""
    for opt in reversed([
        click.option("--topic", help="PointCloud2 topic of a bag input (default: the bag's only one)."),
        click.option("--start", "start_s", type=float,
                     help="Bag input: first message at this bag time, seconds after the bag's first message."),
        click.option("--end", "end_s", type=float,
                     help="Bag input: no message at or after this bag time (seconds after the first message)."),
        click.option("--every", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Bag input: every N-th message of the window."),
        click.option("--max-frames", type=click.IntRange(min=1), help="Bag input: at most this many messages."),
        click.option("--bag-storage", type=click.Choice(["mcap", "sqlite3"]), default="mcap", show_default=True,
                     help="Storage of a rosbag2 folder written with --output-format rosbag2."),
        click.option("--realtime", is_flag=True,
                     help="Bag input: replay the messages at their recorded rate through the live loop "
                          "(newest frame wins) and print frames in, done, dropped and latencies; -o is optional."),
        click.option("--deadline-ms", type=click.FloatRange(min=0, min_open=True),
                     help="With --realtime: drop a frame that waited longer than this for the model."),
    ]):
        f = opt(f)
    return f


def show_drive_info(path: Path) -> str:
    """The topic table of ``scan-infer --info BAG``."""
    from .bags import BagError, drive_info, format_topics

    try:
        return format_topics(drive_info(path))
    except (BagError, ImportError) as e:
        raise click.ClickException(str(e)) from None


def _refuse_scan_options(params: dict[str, Any]) -> None:
    for flag, bad in (("--jobs", params["jobs"] > 1), ("--shard", params["shard"] is not None),
                      ("--split / --sequences", params["split"] is not None or params["sequences"]),
                      ("--skip-existing", params["skip_existing"]), ("--render", params["render_dir"] is not None),
                      ("--format", params["input_format"] is not None)):
        if bad:
            raise click.UsageError(f"{flag} applies to scan files, not to a bag input")


def _sink_and_writer(output: Path | None, output_format: str, objects: bool, storage: str, topic: str,
                     dataset: str):
    """(sink, context manager to hold open around the run, what the summary calls the output)."""
    from contextlib import nullcontext

    from .bag_writer import LabelledBagWriter, remove_stale_bag_temps
    from .drive import file_sink
    from .io import check_writable

    if output is None:
        return None, nullcontext(), None
    if output.suffix.lower() == ".mcap" or output_format == "rosbag2":
        if objects:
            raise click.UsageError("--objects writes JSON files; a labelled bag has the objects on <topic>/objects")
        writer = LabelledBagWriter(output, topic, storage=storage, dataset=dataset)
        try:
            writer.check_target()
            check_writable(output.parent)
        except OSError as e:
            raise click.ClickException(f"{e}; nothing was segmented") from None
        remove_stale_bag_temps(output)
        return writer.write_frame, writer, output
    try:
        check_writable(output)
    except OSError as e:
        raise click.ClickException(f"{e.strerror}; nothing was segmented") from None
    return file_sink(output, output_format, objects), nullcontext(), output


def run_drive(bag: Path, params: dict[str, Any], predictor: Any) -> None:
    """The whole ``scan-infer BAG ...`` run; ``params`` are the command's parameters."""
    from .bags import BagError, FrameSelection, choose_topic, drive_info, iter_frames

    _refuse_scan_options(params)
    if params["output"] is None and not params["realtime"]:
        raise click.UsageError("Missing option '-o' / '--output' (only --realtime runs without one).")
    try:
        selection = FrameSelection(params["start_s"], params["end_s"], params["every"], params["max_frames"])
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    try:
        info = drive_info(bag)
        topic = choose_topic(info, params["topic"])
    except (BagError, ImportError) as e:
        raise click.ClickException(str(e)) from None
    sink, holder, shown = _sink_and_writer(params["output"], params["output_format"], params["objects"],
                                           params["bag_storage"], topic.topic, predictor.dataset)
    if sink is not None and params.get("track", False):
        sink = _tracking(bag, sink, params["quiet"])
    frames = iter_frames(bag, topic.topic, selection)
    allow = params["intensity_mode"] == "none"
    total = _expected_frames(topic.count, selection)
    try:
        with holder:
            if params["realtime"]:
                errors, totals, model_ms = _realtime(frames, predictor, sink, allow, params, total)
            else:
                outcomes = _batch(frames, predictor, sink, allow, params["quiet"], total)
    except BagError as e:
        raise click.ClickException(str(e)) from None
    except RunAborted as e:
        from .cli import report

        report(e.outcomes, shown, unit="frame", total=total, aborted=str(e))  # exits 1
    if params["realtime"]:
        _report_realtime(bag, topic.topic, totals, model_ms, errors, shown)
    else:
        from .cli import report

        report(outcomes, shown, unit="frame")


def _tracking(bag: Path, sink: Any, quiet: bool) -> Any:
    """``sink`` behind a tracker: in the world frame when the bag's transforms (/tf, /tf_static) give
    the clouds' frame a pose, else in the sensor frame (constant velocity)."""
    from .bag_tf import TransformTree
    from .bags import BagError
    from .drive import tracked_sink
    from .tracking import Tracker

    try:
        tree = TransformTree.from_bag(bag)
    except (BagError, ValueError) as e:
        raise click.ClickException(f"{bag}: cannot read its transforms for --track ({e})") from None
    if not quiet:
        roots = sorted({e.parent for e in tree.edges.values()} - set(tree.edges))
        where = f"the world frame ({', '.join(roots)}, from the bag's /tf)" if tree.edges else \
            "the sensor frame (the bag has no /tf)"
        click.echo(f"tracking in {where}", err=True)
    return tracked_sink(sink, Tracker(), tree if tree.edges else None)


def _expected_frames(count: int, selection: Any) -> int:
    n = -(-count // selection.every)
    return n if selection.max_frames is None else min(n, selection.max_frames)


def _batch(frames, predictor, sink, allow: bool, quiet: bool, total: int) -> list:
    from .drive import segment_drive

    with progressbar(length=total, label="scan-infer", quiet=quiet or total < 2, show_pos=True) as bar:
        return segment_drive(frames, predictor, sink, allow_no_intensity=allow, on_done=lambda o: bar.update(1))


def _realtime(frames, predictor, sink, allow: bool, params: dict[str, Any], total: int):
    from .drive import replay_realtime, stream_sink
    from .stream import LatestFrameLoop

    errors: list[str] = []
    model_ms: list[float] = []
    forward = stream_sink(sink, errors)

    def on_result(out) -> None:
        if out.error is None:
            model_ms.append(sum(v for k, v in out.timings.items() if k != "wait"))
        forward(out)

    loop = LatestFrameLoop(predictor, deadline_ms=params["deadline_ms"], on_result=on_result, name="realtime")
    try:
        with progressbar(length=total, label="replaying", quiet=params["quiet"] or total < 2, show_pos=True) as bar:
            errors += replay_realtime(frames, loop, allow_no_intensity=allow, on_submit=lambda f: bar.update(1))
    finally:
        totals = loop.close(drain=True)
    return errors, totals, model_ms


def _report_realtime(bag: Path, topic: str, totals: Any, model_ms: list[float], errors: list[str],
                     output: Path | None) -> None:
    """Print the live loop's totals as a small table, then the errors; exit 1 when a frame failed."""
    med = f"{statistics.median(model_ms):.0f}" if model_ms else "-"
    click.echo(f"realtime replay of {bag} {topic}: model median {med} ms a frame"
               + (f"; {plural(totals.done, 'frame')} → {output}" if output is not None else ""))
    head = ("frames in", "done", "dropped", "stale", "failed", "latency p50 ms", "p95 ms", "max ms")
    row = (totals.frames_in, totals.done, totals.dropped, totals.dropped_stale, len(errors),
           f"{totals.latency_p50_ms:.0f}", f"{totals.latency_p95_ms:.0f}", f"{totals.latency_max_ms:.0f}")
    widths = [max(len(h), len(str(v))) for h, v in zip(head, row)]
    click.echo("  ".join(h.rjust(w) for h, w in zip(head, widths)))
    click.echo("  ".join(str(v).rjust(w) for v, w in zip(row, widths)))
    for e in errors:
        click.echo(f"error: {e}", err=True)
    if errors:
        click.echo(f"{plural(len(errors), 'frame')} failed", err=True)
        raise SystemExit(1)
