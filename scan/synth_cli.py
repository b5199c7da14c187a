"""``scan-synth``: write a synthetic, labelled SemanticKITTI tree (see ``scan.synth``).

    scan-synth OUT --sequences 00,08 --frames 3 --seed 1

writes ``OUT/sequences/{00,08}/velodyne/00000{0,1,2}.bin``, the matching ``labels/*.label`` and
``OUT/synth.json``. ``--sequences`` takes two-digit names as ``scan-eval`` does: the flag repeated
(``--sequences 00 --sequences 08``) or one comma-separated value (``--sequences 00,08``).
``--sensor`` picks the simulated LiDAR (``scan.synth.sensors.SENSORS``); ``--drive`` makes one
drive per sequence (``scan.synth.drive``) and adds its ``poses.txt``, ``times.txt`` and ``calib.txt``.
"""

from __future__ import annotations

import time
from pathlib import Path

import click

from scan.runtime.clistyle import CONTEXT, plural, progressbar, setup_logging, verbosity_options, version_option
from scan.synth import check_sequences, write_synthetic_dataset
from scan.synth.sensors import DEFAULT_SENSOR, SENSORS


def _check_sequences(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> tuple[str, ...]:
    try:
        return check_sequences([s for v in value for s in v.replace(",", " ").split()] or ["00"])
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
@verbosity_options
@version_option("scan-synth")
def main(out: Path | None, output: Path | None, sequences: tuple[str, ...], frames: int, seed: int, sensor: str,
         drive: bool, verbose: int, quiet: bool) -> None:
    """Write synthetic labelled LiDAR scans as a SemanticKITTI tree under OUT (or -o/--output)."""
    setup_logging(verbose, quiet)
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

        n = write_synthetic_dataset(out, sequences, frames, seed, sensor=sensor, drive=drive, progress=progress)
    dt = time.perf_counter() - t0
    points = sum((out / "sequences" / s / "velodyne" / f"{f:06d}.bin").stat().st_size // 16
                 for s in sequences for f in range(frames))
    what = f"{plural(n, 'scan')} ({plural(len(sequences), 'drive')})" if drive else plural(n, 'scan')
    click.echo(f"wrote {what}, {points:,} points, to {out} in {dt:.1f} s ({dt / max(n, 1):.2f} s per scan)")


if __name__ == "__main__":  # pragma: no cover
    main()
