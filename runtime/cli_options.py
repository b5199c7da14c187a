"""scan-infer's option groups and the checks it makes before the first scan.

The input side (what is read, how it is checked, the memory budget) and the output side
(what is written, how the scans are split up) are grouped here so ``scan.runtime.cli`` stays one
command.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    from .predictor import PredictorOptions


def input_options(f):
    """scan-infer's input-side options, grouped (what is read, how it is checked, the memory budget)."""
    from .clistyle import scan_format_option
    from .inputs import DEFAULT_MAX_POINTS, DEFAULT_MAX_VOXELS

    options = [
        scan_format_option(),
        click.option("--intensity-scale", type=click.FloatRange(min=0, min_open=True), default=1.0,
                     show_default=True, help="Multiply every intensity by this first (e.g. 0.00392 = 1/255 "
                                             "for 0..255 sensors and a SemanticKITTI model)."),
        click.option("--intensity", "intensity_mode", type=click.Choice(["as-is", "none"]), default="as-is",
                     show_default=True, help="'none' feeds the model a constant intensity (for sensors "
                                             "whose intensity means something else; a model trained with "
                                             "intensity does worse that way)."),
        click.option("--strict-input", is_flag=True,
                     help="A scan whose intensities lie outside the model's range, or that the model cannot see "
                          "(nearly no point in its range), is an error, not a warning."),
        click.option("--sensor-height", type=click.FloatRange(min=0, max=10, min_open=True, max_open=True),
                     help="Mounting height of the sensor above the road, metres, when not the model's "
                          "(the points are moved into its frame and back)."),
        click.option("--max-voxels", type=click.IntRange(min=1), default=DEFAULT_MAX_VOXELS, show_default=True,
                     help="Refuse a scan with more s-voxels than this (memory budget)."),
        click.option("--max-points", type=click.IntRange(min=1), default=DEFAULT_MAX_POINTS, show_default=True,
                     help="Refuse a scan with more points than this (memory budget)."),
        click.option("--min-instance-points", type=click.IntRange(min=1), default=None,
                     help="Drop instances with fewer points [default: the model's, 10 for the bundled one]."),
        click.option("--small-instance-points", type=click.IntRange(min=0), default=None,
                     help="An instance with fewer points needs a centroid score of 0.5 (the model's "
                          "small_instance_min_score) [default: the model's, 40 for the bundled one; 0: no such rule]."),
        click.option("--instance-min-score", type=click.FloatRange(0, 1), default=None,
                     help="Drop instances whose centroid score is lower [default: the model's, 0.3]."),
        click.option("--track", is_flag=True,
                     help="Track objects over each sequence (scans in order; a SemanticKITTI sequence's "
                          "poses.txt + calib.txt and times.txt when present): instance ids become track ids, "
                          "--objects gain track_id, age and velocity."),
        click.option("--pre-processing", "pre_processing", type=click.Choice(["auto", "numpy", "compiled"]),
                     default="auto", show_default=True, callback=check_pre_processing,
                     help="auto: compiled (the package's C extension) where it was built, else numpy; "
                          "both give the same labels."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def check_pre_processing(ctx: click.Context, param: click.Parameter, value: str) -> str:
    """--pre-processing compiled needs the C extension: a usage error saying how to build it when missing."""
    from .preprocess import resolve_backend

    try:
        resolve_backend(value)
    except ImportError as e:
        raise click.BadParameter(str(e), ctx=ctx, param=param) from e
    return value


def ctrl_c_exits_130(f):
    """Ctrl-C anywhere in the command: a short note and exit status 130 (the shell convention)."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        try:
            return f(*args, **kwargs)
        except KeyboardInterrupt:
            click.echo("\ninterrupted; labels written so far are complete (rerun with --skip-existing to go on)",
                       err=True)
            sys.exit(130)

    return wrapper


def predictor_options(input_side: dict[str, object]) -> "PredictorOptions":
    """The ``PredictorOptions`` of the input-side options (click's values, by option name)."""
    from .predictor import PredictorOptions

    return PredictorOptions(intensity_scale=input_side["intensity_scale"], intensity=input_side["intensity_mode"],
                            strict_input=input_side["strict_input"], max_voxels=input_side["max_voxels"],
                            max_points=input_side["max_points"], sensor_height=input_side["sensor_height"],
                            min_instance_points=input_side["min_instance_points"],
                            small_instance_points=input_side["small_instance_points"],
                            instance_min_score=input_side["instance_min_score"],
                            pre_processing=input_side["pre_processing"])


def output_files(job, output_format: str, objects: bool, pictures: tuple[Path, Path] | None) -> list[Path]:
    """Every file scan-infer writes for ``job`` (``scan.runtime.cli.Job``): its output in
    ``output_format``, with ``objects`` its ``.json``, with ``pictures`` = (output root, picture
    folder) its PNG."""
    from .outputs import objects_path, output_path
    from .parallel import picture_path

    files = [output_path(job.out, output_format)]
    if objects:
        files.append(objects_path(job.out))
    if pictures is not None:
        files.append(picture_path(pictures[0], pictures[1], job.out))
    return files


def prepare_output(jobs: list, output_format: str = "label", objects: bool = False,
                   pictures: tuple[Path, Path] | None = None) -> int:
    """Check every output folder of ``jobs`` (``scan.runtime.cli.Job``) is writable (click error
    otherwise); remove the temporaries an interrupted run left for the files these jobs write
    (``output_files``). Returns how many were removed."""
    from .io import check_writable, remove_stale_temps

    for folder in sorted({j.out.parent for j in jobs}):
        try:
            check_writable(folder)
        except OSError as e:
            raise click.ClickException(f"{e.strerror}; nothing was segmented") from None
    return len(remove_stale_temps(f for j in jobs for f in output_files(j, output_format, objects, pictures)))


def outputs_done(job, fmt: str | None, output_format: str, objects: bool,
                 pictures: tuple[Path, Path] | None = None) -> bool:
    """True when a job's outputs exist and are whole: its ``output_format`` file holds every point of
    its scan (``outputs.output_is_whole``), with ``objects`` its ``.json`` parses, and with
    ``pictures`` = (output root, picture folder) its PNG is a whole PNG."""
    import json

    from .io import ScanFileError, scan_point_count
    from .outputs import objects_path, output_is_whole, output_path

    files = output_files(job, output_format, objects, pictures)
    if not all(f.is_file() for f in files):
        return False
    try:
        if objects:
            json.loads(objects_path(job.out).read_bytes())
        if pictures is not None:
            with open(files[-1], "rb") as f:
                f.seek(-12, 2)
                if f.read() != b"\x00\x00\x00\x00IEND\xaeB`\x82":  # a PNG ends with its empty IEND chunk
                    return False
        n = scan_point_count(job.scan, fmt)
    except (ScanFileError, OSError, ValueError):
        return False  # a damaged output is redone; a bad scan is run, so that its error is reported
    return output_is_whole(output_path(job.out, output_format), output_format, n)


def parse_sequences(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> tuple[str, ...]:
    """--sequences 08 --sequences 09,10 → ('08', '09', '10'); checked against --split when given."""
    from .labels import KITTI_SPLITS

    names = tuple(f"{int(s):02d}" if s.isdigit() else s for v in value for s in v.replace(",", " ").split())
    split = ctx.params.get("split")
    if split is not None:
        outside = [s for s in names if s not in KITTI_SPLITS[split]]
        if outside:
            raise click.BadParameter(f"{', '.join(outside)} not in split {split!r} "
                                     f"({', '.join(KITTI_SPLITS[split])})", ctx=ctx, param=param)
    return names


def parse_shard_option(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[int, int] | None:
    from .parallel import parse_shard

    if value is None:
        return None
    try:
        return parse_shard(value)
    except ValueError as e:
        raise click.BadParameter(str(e), ctx=ctx, param=param) from None


def show_info(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    """--info MODEL: print what the model file says about itself, then exit."""
    if value is None or ctx.resilient_parsing:
        return
    from .bags import is_bag
    from .modelinfo import describe_model

    if is_bag(Path(value)):
        from .drive_cli import show_drive_info

        click.echo(show_drive_info(Path(value)))
        ctx.exit()
    try:
        from .predictor import resolve_model_path

        click.echo(describe_model(resolve_model_path(value)))
    except (OSError, ValueError) as e:
        raise click.ClickException(str(e)) from e
    ctx.exit()


def one_output_format(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> str:
    """--output-format given at most once: its value ('label' when absent); a repeat is a usage error,
    since click would otherwise keep the last value and silently drop the others."""
    if len(value) > 1:
        raise click.BadParameter(f"given {len(value)} times ({', '.join(value)}); a run writes one format: "
                                 "give it once, and run again for another", ctx=ctx, param=param)
    return value[0] if value else "label"


def output_options(f):
    """scan-infer's output side: what is written, and how the scans are split up."""
    from .outputs import OUTPUT_FORMATS

    for opt in reversed([
        click.option("--output-format", type=click.Choice([*OUTPUT_FORMATS, "rosbag2"]), multiple=True,
                     callback=one_output_format,
                     help="One format a run (given twice, it is refused): label: SemanticKITTI .label words "
                          "[default]; npz, ply, pcd: x, y, z, class, instance and confidence per point, named "
                          "like the .label (same stem); rosbag2 (bag input): a labelled rosbag2 folder at -o."),
        click.option("--objects", is_flag=True,
                     help="Also write each scan's objects (class, points, centroid, oriented box, score) "
                          "as a JSON list, same stem, .json."),
        click.option("--render", "render_dir", type=click.Path(file_okay=False, path_type=Path),
                     help="Also draw each scan from above into this folder (PNG, beside its ground truth when "
                          "the scan has labels/); needs pip install 'scan-lps[viz]'."),
        click.option("--jobs", type=click.IntRange(min=1), default=1,
                     help="Worker processes, each with its own session and --threads (default: cores / jobs)."),
        click.option("--shard", callback=parse_shard_option, metavar="K/N",
                     help="Run only scans K, K+N, K+2N, … of the sorted list (K counts from 0: 0/4 … 3/4)."),
        click.option("--info", callback=show_info, expose_value=False, is_eager=True, metavar="MODEL|BAG",
                     help="Print the model's metadata (config, classes, input, training, parity) and exit; "
                          "'default' or 'geometry' for a bundled model. For a bag: its topics, message counts and "
                          "frame ids."),
    ]):
        f = opt(f)
    return f
