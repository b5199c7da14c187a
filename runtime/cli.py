"""``scan-infer``: panoptic labels for LiDAR scans with the ONNX runtime (no torch)."""

from __future__ import annotations

import logging
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import click

from .cli_options import (ctrl_c_exits_130, input_options, output_options, outputs_done, parse_sequences,
                          predictor_options, prepare_output)
from .clistyle import CONTEXT, plural, progressbar, setup_logging, verbosity_options, version_option
from .drive_cli import drive_options


@dataclass(frozen=True)
class Job:
    """One scan to segment and where its labels go."""

    scan: Path
    out: Path


def _scan_files(folder: Path, fmt: str | None) -> list[Path]:
    """The scan files of a folder (sorted): those of ``fmt``, or of any known format by their names."""
    from .io import SCAN_FORMATS, scan_format_for

    if fmt is not None:
        suffixes = SCAN_FORMATS[fmt].suffixes
        return sorted(p for p in folder.iterdir() if p.is_file() and p.name.lower().endswith(suffixes))
    return sorted(p for p in folder.iterdir() if p.is_file() and scan_format_for(p) is not None)


def collect_jobs(inputs: tuple[Path, ...], out: Path, split: str | None, fmt: str | None = None,
                 sequences: tuple[str, ...] = ()) -> list[Job]:
    """Expand the command's inputs into jobs.

    A scan file → ``OUT/<stem>.label``, where the stem drops the whole scan suffix (``x.pcd.bin`` →
    ``x``); a directory of scans → one job each (sorted); a SemanticKITTI root (it has
    ``sequences/``, or ``--split`` or ``--sequences`` is given) →
    ``OUT/sequences/XX/predictions/NNNNNN.label``, the layout the official evaluator reads;
    ``sequences`` (with or without ``split``) keeps only those sequences. ``fmt`` (``--format``)
    forces the input format.
    """
    from .dataset import kitti_frames, kitti_sequences_dir, prediction_path
    from .io import SCAN_FORMATS, scan_format_for, scan_stem

    known = ", ".join(s for f in SCAN_FORMATS.values() for s in f.suffixes)
    jobs: list[Job] = []
    for item in inputs:
        if not item.exists():
            raise click.BadParameter(f"{item}: no such file or directory", param_hint="INPUT")
        if item.is_file():
            if fmt is None and scan_format_for(item) is None:
                raise click.BadParameter(f"{item}: not a scan file ({known}); --format FORMAT reads it anyway",
                                         param_hint="INPUT")
            jobs.append(Job(item, out / (scan_stem(item, fmt) + ".label")))
            continue
        is_root = split is not None or bool(sequences)
        if not is_root:
            try:
                kitti_sequences_dir(item)
                is_root = True
            except (OSError, ValueError):
                is_root = False
        if is_root:
            try:
                frames = kitti_frames(item, None if sequences else split, sequences=list(sequences) or None)
            except (OSError, ValueError) as e:
                raise click.BadParameter(str(e), param_hint="INPUT") from e
            jobs += [Job(f.scan_path, prediction_path(out, f)) for f in frames]
        else:
            scans = _scan_files(item, fmt)
            if not scans:
                raise click.BadParameter(f"{item}: no scans in this directory ({known})", param_hint="INPUT")
            jobs += [Job(b, out / (scan_stem(b, fmt) + ".label")) for b in scans]
    outs = [j.out for j in jobs]
    if len(set(outs)) != len(outs):
        dup = next(o for o in outs if outs.count(o) > 1)
        raise click.BadParameter(f"two inputs would write the same file {dup}; give them separate runs")
    return jobs


@click.command(context_settings=CONTEXT)
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-m", "--model", "model_path", type=click.Path(dir_okay=False, path_type=Path),
              help="ONNX model from scan-export, or a bundled model by name: 'default' (HDL-64E with KITTI "
                   "reflectance) or 'geometry' (x, y, z only, other spinning LiDARs; when installed)  "
                   "[default: default]")
@click.option("-o", "--output", type=click.Path(path_type=Path),
              help="Output folder for the .label (or --output-format) files; for a bag input also a "
                   "labelled bag: NAME.mcap, or a rosbag2 folder with --output-format rosbag2.")
@click.option("--split", type=click.Choice(["train", "valid", "test"]), is_eager=True,
              help="Treat INPUT as a SemanticKITTI root and run this split.")
@click.option("--sequences", multiple=True, callback=parse_sequences, metavar="XX",
              help="Treat INPUT as a SemanticKITTI root and run these sequences (of --split, when given); "
                   "repeat the option or separate by commas.")
@click.option("--skip-existing", is_flag=True,
              help="Leave scans whose outputs already exist and are whole (resume a run).")
@click.option("--threads", type=click.IntRange(min=1),
              help="onnxruntime intra-op threads per process [default: all cores / --jobs].")
@click.option("--no-spin", is_flag=True,
              help="onnxruntime's idle threads sleep at once instead of spinning ~30 ms after each scan "
                   "(for cores shared with other work; ~8 % slower graph).")
@input_options
@output_options
@drive_options
@verbosity_options
@version_option("scan-infer")
@ctrl_c_exits_130
def main(inputs: tuple[Path, ...], model_path: Path | None, output: Path | None, split: str | None,
         sequences: tuple[str, ...], skip_existing: bool, threads: int | None, no_spin: bool,
         output_format: str, objects: bool, render_dir: Path | None, jobs: int, shard: tuple[int, int] | None,
         verbose: int, quiet: bool, **input_side: object) -> None:
    """Write SemanticKITTI .label files (or per-point NPZ / PLY / PCD) of panoptic predictions for INPUT scans.

    INPUT: scan files (.bin, .pcd.bin, .pcd, .ply, .npy), directories of them, a SemanticKITTI
    root (with --split or --sequences), or one recorded drive (.mcap, .db3, a rosbag2 folder, a
    ROS 1 .bag: its PointCloud2 messages).
    """
    # input_side stays click's keyword arguments of the input and drive option groups (cli_options),
    # read by option name: typing it would list every option a second time. What leaves this module
    # is typed: predictor_options() makes the Predictor part a PredictorOptions.
    setup_logging(verbose, quiet)
    drive = _drive_input(inputs)
    if drive is not None:
        return _run_drive(drive, locals(), input_side)
    if output is None:
        raise click.UsageError("Missing option '-o' / '--output'.")
    _refuse_drive_options(output_format, input_side)
    # The input checks' warnings are printed by this command (below); the library logs them too.
    logging.getLogger("scan.runtime.inputs").setLevel(logging.INFO if verbose else logging.ERROR)
    from .metadata import ModelFileError
    from .parallel import RunAborted, RunSettings, open_predictor, run_scans, shard as take_shard

    if render_dir is not None:
        from .viz.cli import check_viz

        check_viz()
    fmt = input_side["input_format"]
    all_jobs = collect_jobs(inputs, output, split, fmt, sequences)
    if shard is not None:
        all_jobs = take_shard(all_jobs, *shard)
        if not all_jobs:
            click.echo(f"shard {shard[0]}/{shard[1]} holds no scan", err=True)
            return
    settings = RunSettings(model_path=model_path, threads=threads, spin=not no_spin, output_format=output_format,
                           objects=objects, input_format=fmt,
                           allow_no_intensity=input_side["intensity_mode"] == "none",
                           predictor_options=predictor_options(input_side), output_root=output, render_dir=render_dir)
    tracker = None
    if input_side["track"]:
        if jobs > 1 or shard is not None or skip_existing:
            raise click.BadParameter("--track runs every scan of a sequence in order in one process: "
                                     "drop --jobs, --shard and --skip-existing", param_hint="--track")
        from .tracking import DriveTracker

        tracker = DriveTracker()
    in_workers = jobs > 1 and len(all_jobs) > 1
    try:  # load the model here first: a bad file fails once, clearly, before any worker starts
        predictor = open_predictor(settings, 1 if in_workers else threads)
    except (OSError, ModelFileError) as e:
        raise click.ClickException(str(e)) from e
    if in_workers:
        predictor = None
    removed = prepare_output(all_jobs, output_format, objects,
                             None if render_dir is None else (output, render_dir))
    if removed:
        click.echo(f"removed {plural(removed, 'temporary file')} an interrupted run left", err=True)
    pictures = None if render_dir is None else (output, render_dir)
    todo = [j for j in all_jobs if not (skip_existing and outputs_done(j, fmt, output_format, objects, pictures))]
    if len(todo) < len(all_jobs):
        click.echo(f"skipping {plural(len(all_jobs) - len(todo), 'scan')} whose outputs exist")
    with progressbar(length=len(todo), label="scan-infer", quiet=quiet or len(todo) < 2, show_pos=True) as bar:
        try:
            outcomes = run_scans(todo, settings, jobs=jobs, predictor=predictor, on_done=lambda o: bar.update(1),
                                 tracker=tracker)
        except RunAborted as e:
            aborted = e
        else:
            aborted = None
    if aborted is not None:
        report(aborted.outcomes, output, total=len(todo), aborted=str(aborted))  # exits 1
    else:
        report(outcomes, output)


def _drive_input(inputs: tuple[Path, ...]) -> Path | None:
    """The bag of a drive run (None for scan inputs); a bag mixed with other inputs is refused."""
    from .bags import is_bag

    bags = [p for p in inputs if is_bag(p)]
    if not bags:
        return None
    if len(inputs) > 1:
        raise click.UsageError("give one bag alone as INPUT (one drive per run)")
    return bags[0]


def _refuse_drive_options(output_format: str, input_side: dict) -> None:
    """UsageError when an option that only applies to a bag input is given with scan files."""
    given = [flag for flag, used in (
        ("--output-format rosbag2", output_format == "rosbag2"), ("--realtime", input_side["realtime"]),
        ("--topic", input_side["topic"] is not None), ("--start", input_side["start_s"] is not None),
        ("--end", input_side["end_s"] is not None), ("--every", input_side["every"] != 1),
        ("--max-frames", input_side["max_frames"] is not None),
        ("--deadline-ms", input_side["deadline_ms"] is not None)) if used]
    if given:
        raise click.UsageError(f"{', '.join(given)}: for a bag input only (.mcap, .db3, a rosbag2 folder, .bag)")


def _run_drive(bag: Path, params: dict, input_side: dict) -> None:
    """Open the model once and run the drive (``scan.runtime.drive_cli``)."""
    from .drive_cli import run_drive
    from .metadata import ModelFileError
    from .predictor import Predictor

    logging.getLogger("scan.runtime.inputs").setLevel(logging.INFO if params["verbose"] else logging.ERROR)
    logging.getLogger("scan.runtime.stream").setLevel(logging.INFO if params["verbose"] else logging.ERROR)
    try:
        predictor = Predictor(params["model_path"], threads=params["threads"], spin=not params["no_spin"],
                              **predictor_options(input_side).kwargs())
    except (OSError, ModelFileError) as e:
        raise click.ClickException(str(e)) from e
    run_drive(bag, {**params, **input_side}, predictor)


def report(outcomes: list, output: Path, unit: str = "scan", *, total: int | None = None,
           aborted: str | None = None) -> None:
    """Print the run's summary line, its input warnings and errors; exit 1 when a scan failed or
    the run was ``aborted`` (its message) after ``outcomes`` of ``total`` scans."""
    from .inputs import warning_summary

    failures = [o.error for o in outcomes if o.error is not None and not o.fatal]
    warned = [w for o in outcomes for w in o.warnings]
    times = {k: [o.timings[k] for o in outcomes if o.error is None] for k in ("preprocess", "graph", "postprocess")}
    done = len(times["graph"])
    if done:
        med = {k: statistics.median(v) for k, v in times.items()}
        note = warning_summary([o.warnings for o in outcomes])
        tracking = [o.timings["tracking"] for o in outcomes if o.error is None and "tracking" in o.timings]
        if tracking:
            med["tracking"] = statistics.median(tracking)
        track_note = f", tracking {med['tracking']:.1f}" if tracking else ""
        click.echo(f"{plural(done, unit)} → {output}; median ms: preprocess {med['preprocess']:.1f}, graph "
                   f"{med['graph']:.1f}, postprocess {med['postprocess']:.1f}{track_note}, total "
                   f"{sum(med.values()):.1f}{note}")
    for w in warned:
        click.echo(f"warning: {w}", err=True)
    for f in failures:
        click.echo(f"error: {f}", err=True)
    if aborted is not None:
        click.echo(f"error: {aborted}", err=True)
        click.echo(f"run ended after {len(outcomes)} of {plural(total or len(outcomes), unit)}: {done} written, "
                   f"{len(failures)} failed; rerun with --skip-existing to go on", err=True)
        sys.exit(1)
    if failures:
        click.echo(f"{len(failures)} of {plural(len(outcomes), unit)} failed", err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
