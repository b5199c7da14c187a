"""``scan-synth``: write a synthetic, labelled SemanticKITTI tree (see ``scan.synth``).

    scan-synth OUT --sequences 00,08 --frames 3 --seed 1

writes ``OUT/sequences/{00,08}/velodyne/00000{0,1,2}.bin``, the matching ``labels/*.label`` and
``OUT/synth.json``. ``--sequences`` takes two-digit names as ``scan-eval`` does: the flag repeated
(``--sequences 00 --sequences 08``) or one comma-separated value (``--sequences 00,08``).
``--sensor`` picks the simulated LiDAR (``scan.synth.sensors.SENSORS``); ``--drive`` makes one
drive per sequence (``scan.synth.drive``) and adds its ``poses.txt``, ``times.txt`` and ``calib.txt``;
``--mount-height 1.5:2.2`` mounts the sensor at a height drawn from that range (metres) per scan, or
per drive with ``--drive``, recorded in ``synth.json``.

    scan-synth --bag drive.mcap --frames 20 --seed 1 --layout ouster
    scan-synth --bag drive.bag --from OUT/sequences/08

write a drive instead (``scan.synth_bag``): the scans as PointCloud2 messages at ``--rate`` Hz in a
driver's byte layout, generated (the first of ``--sequences``, with ``--sensor`` and ``--drive``) or
read from a sequence folder.
"""

from __future__ import annotations

import time
from pathlib import Path

import click
import numpy as np

from scan.runtime.clistyle import CONTEXT, plural, progressbar, setup_logging, verbosity_options, version_option
from scan.synth import check_sequences, write_synthetic_dataset
from scan.synth.dataset import check_mount_range, mount_heights
from scan.synth.sensors import DEFAULT_SENSOR, SENSORS


def _check_sequences(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> tuple[str, ...]:
    try:
        return check_sequences([s for v in value for s in v.replace(",", " ").split()] or ["00"])
    except ValueError as e:
        raise click.BadParameter(str(e), ctx=ctx, param=param) from None


def _mount_range(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, float] | None:
    """``LO:HI`` or one height ``H`` (metres) -> (lo, hi)."""
    if value is None:
        return None
    try:
        parts = [float(v) for v in value.split(":")]
        if len(parts) not in (1, 2):
            raise ValueError(f"expected LO:HI or one height in metres, got {value!r}")
        return check_mount_range((parts[0], parts[-1]))
    except ValueError as e:
        raise click.BadParameter(str(e), ctx=ctx, param=param) from None


@click.command(context_settings=CONTEXT)
@click.argument("out", required=False, type=click.Path(file_okay=False, dir_okay=True, writable=True, path_type=Path))
@click.option("-o", "--output", type=click.Path(file_okay=False, dir_okay=True, writable=True, path_type=Path),
              help="Output folder (the same as the OUT argument; give one of the two).")
@click.option("--sequences", "-s", multiple=True, metavar="XX", callback=_check_sequences,
              help="Sequence names, two digits each: repeat the option or separate by commas "
                   "(--sequences 00 --sequences 08, --sequences 00,08)  [default: 00]")
@click.option("--frames", "-n", type=click.IntRange(min=1), default=10, show_default=True,
              help="Scans per sequence.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Base seed; scan i of sequence XX uses scan.synth.frame_seed(seed, XX, i).")
@click.option("--sensor", type=click.Choice(list(SENSORS), case_sensitive=False), default=DEFAULT_SENSOR,
              show_default=True, metavar="NAME",
              help=f"The simulated LiDAR (beam table, columns, mounting height, intensity unit): "
                   f"{', '.join(SENSORS)}.")
@click.option("--drive", is_flag=True,
              help="One drive per sequence: the sensor moves through one street at 10 Hz (0-15 m/s, with "
                   "stops), traffic and walkers move, ids last over the drive; writes poses.txt, times.txt "
                   "and calib.txt as SemanticKITTI does.")
@click.option("--mount-height", "mount_height", metavar="LO:HI", callback=_mount_range,
              help="Mount the sensor at a height (m above the road) drawn uniformly from LO:HI per scan, "
                   "or per drive with --drive (e.g. 1.5:2.2; one value H for all), instead of its usual "
                   "one; synth.json records each scan's.")
@click.option("--bag", type=click.Path(path_type=Path),
              help="Write a drive instead: .mcap, .db3, ROS 1 .bag, or a rosbag2 folder (sqlite3).")
@click.option("--from", "from_dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="With --bag: the scans of this sequence folder (its velodyne/*.bin) instead of new ones.")
@click.option("--layout", type=click.Choice(["velodyne", "ouster", "autoware"]), default="velodyne",
              show_default=True, help="With --bag: the driver's PointCloud2 layout.")
@click.option("--rate", type=click.FloatRange(min=0, min_open=True), default=10.0, show_default=True,
              help="With --bag: messages per second of bag time.")
@click.option("--topic", default="/points", show_default=True, help="With --bag: the topic.")
@verbosity_options
@version_option("scan-synth")
def main(out: Path | None, output: Path | None, sequences: tuple[str, ...], frames: int, seed: int, sensor: str,
         drive: bool, mount_height: tuple[float, float] | None, bag: Path | None, from_dir: Path | None, layout: str,
         rate: float, topic: str, verbose: int, quiet: bool) -> None:
    """Write synthetic labelled LiDAR scans as a SemanticKITTI tree under OUT (or -o/--output), or a drive (--bag)."""
    setup_logging(verbose, quiet)
    if bag is not None:
        if out is not None or output is not None:
            raise click.UsageError("--bag writes a drive instead of a tree: give --bag or OUT, not both")
        return _write_bag(bag, from_dir, sequences[0], frames, seed, sensor, drive, mount_height, layout, rate,
                          topic, quiet)
    if (out is None) == (output is None):
        raise click.UsageError("give the output folder once: OUT or -o/--output")
    out = out if out is not None else output
    total = len(sequences) * frames
    t0 = time.perf_counter()
    with progressbar(length=total, label=f"synthesising {plural(total, 'scan')}", quiet=quiet, show_pos=True) as bar:
        done = [0]

        def progress(n: int) -> None:
            bar.update(n - done[0])
            done[0] = n

        n = write_synthetic_dataset(out, sequences, frames, seed, sensor=sensor, drive=drive,
                                    mount_height=mount_height, progress=progress)
    dt = time.perf_counter() - t0
    points = sum((out / "sequences" / s / "velodyne" / f"{f:06d}.bin").stat().st_size // 16
                 for s in sequences for f in range(frames))
    what = f"{plural(n, 'scan')} ({plural(len(sequences), 'drive')})" if drive else plural(n, 'scan')
    click.echo(f"wrote {what}, {points:,} points, to {out} in {dt:.1f} s ({dt / max(n, 1):.2f} s per scan)")


def _write_bag(bag: Path, from_dir: Path | None, sequence: str, frames: int, seed: int, sensor: str, drive: bool,
               mount_height: tuple[float, float] | None, layout: str, rate: float, topic: str, quiet: bool) -> None:
    """scan-synth --bag: generated scans of ``sensor`` (a moving sensor with ``drive``, mounted at
    heights drawn from ``mount_height``), or those of --from, as a drive."""
    if from_dir is not None and mount_height is not None:
        raise click.UsageError("--mount-height applies to generated scans, not to those of --from")
    try:
        from scan.synth_bag import sequence_poses, sequence_scans, write_drive
    except ImportError as e:
        raise click.ClickException(str(e)) from None
    from scan.synth import get_sensor, synthetic_sequence
    from scan.synth.sensors import KITTI_INTENSITY_MAX

    t0 = time.perf_counter()
    try:
        with progressbar(length=frames, label=f"synthesising {plural(frames, 'scan')}",
                         quiet=quiet or from_dir is not None, show_pos=True) as bar:
            spec = get_sensor(sensor)
            heights = None if mount_height is None else mount_heights(seed, sequence, frames, mount_height, drive=drive)
            made, world = (synthetic_sequence(sequence, frames, seed, spec, drive, heights) if from_dir is None
                           else (None, None))

            def generated():
                # The bag layouts carry reflectance x 255, as the drivers report it: back from the
                # sensor's own unit first.
                to_reflectance = np.float32(KITTI_INTENSITY_MAX / spec.intensity_max)
                for scan in made:
                    points = scan.points.copy()
                    points[:, 3] *= to_reflectance
                    yield points
                    bar.update(1)

            scans = sequence_scans(from_dir) if from_dir is not None else generated()
            poses = world.poses if world is not None else sequence_poses(from_dir) if from_dir is not None else None
            n = write_drive(bag, scans, driver=layout, topic=topic, rate_hz=rate, poses=poses)
    except (ValueError, OSError, ImportError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"wrote {plural(n, 'message')} on {topic} ({layout} layout, {rate:g} Hz) to {bag} "
               f"in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":  # pragma: no cover
    main()
