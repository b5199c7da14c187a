"""``scan-render``: a bird's-eye-view PNG (and optionally a rerun ``.rrd`` recording) of one scan."""

from __future__ import annotations

from pathlib import Path

import click

from ..clistyle import CONTEXT, require_extra, scan_format_option, setup_logging, verbosity_options, version_option
from . import MissingExtraError
from .scene import write_picture


def check_viz(command: str = "scan-infer --render") -> None:
    """Fail at once (click error naming the extra) when Pillow is missing."""
    require_extra(command, "viz", ["PIL"])


@click.command(context_settings=CONTEXT)
@click.argument("scan", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--labels", type=click.Path(dir_okay=False, path_type=Path),
              help="Ground-truth .label file of SCAN (default: in the SemanticKITTI layout, "
                   "sequences/XX/labels/NAME.label for sequences/XX/velodyne/NAME.bin, when it exists).")
@click.option("--pred", type=click.Path(dir_okay=False, path_type=Path), help="Predicted .label file of SCAN.")
@click.option("-m", "--model", "model_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Run this ONNX model, or a bundled one by name (default, geometry), for the prediction "
                   "(implies --infer).")
@click.option("--infer", is_flag=True,
              help="Run the model (bundled unless -m) for the prediction; the default when neither "
                   "--pred nor ground truth is given.")
@click.option("--no-auto-labels", is_flag=True, help="Do not look for ground truth beside SCAN.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              help="PNG to write; needs pip install 'scan-lps[viz]'.")
@click.option("--rrd", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a rerun recording (open it with: rerun FILE); needs pip install 'scan-lps[rerun]'.")
@click.option("--extent", type=click.FloatRange(min=1.0), default=48.0, help="Metres shown each side of the sensor.")
@click.option("--pixel", type=click.FloatRange(min=0.01), default=0.1, help="Metres per pixel.")
@click.option("--point-size", type=click.IntRange(1, 9), default=2, help="Pixels a point covers, a side.")
@click.option("--threads", type=click.IntRange(min=1), help="onnxruntime threads when the model runs.")
@scan_format_option("Format of SCAN")
@verbosity_options
@version_option("scan-render")
def main(scan: Path, labels: Path | None, pred: Path | None, model_path: Path | None, infer: bool,
         no_auto_labels: bool, output: Path | None, rrd: Path | None, extent: float, pixel: float,
         point_size: int, threads: int | None, input_format: str | None, verbose: int, quiet: bool) -> None:
    """Draw SCAN (.bin, .pcd.bin, .pcd, .ply or .npy, by its name or --format) from above, coloured by
    class, with instances and centroids.

    With ground truth and a prediction: both side by side and an error view.
    """
    setup_logging(verbose, quiet)
    if output is None and rrd is None:
        raise click.UsageError("nothing to write: give -o/--output PNG and/or --rrd FILE")
    if output is not None:
        check_viz("scan-render -o")
    if rrd is not None:
        require_extra("scan-render --rrd", "rerun", ["rerun"])
    from ..inputs import GraphRunError
    from ..io import ScanFileError, read_scan
    from .scene import Scene, labels_view, sibling_labels

    try:
        points = read_scan(scan, input_format)
        if labels is None and not no_auto_labels:
            labels = sibling_labels(scan)
        truth = labels_view(labels, points.shape[0], "ground truth") if labels is not None else None
        if pred is not None and (infer or model_path is not None):
            raise click.UsageError("give either --pred FILE or a model to run (--infer / -m), not both")
        prediction = labels_view(pred, points.shape[0], "prediction") if pred is not None else None
        dataset = "semantickitti"
        if pred is None and (infer or model_path is not None or truth is None):
            prediction, dataset = _run_model(points, model_path, threads)
            if dataset != "semantickitti" and truth is not None:
                raise click.UsageError(f"{labels} holds SemanticKITTI classes but the model predicts {dataset} "
                                       "classes: leave out the ground truth (--no-auto-labels)")
    except (ScanFileError, OSError, ValueError, GraphRunError) as e:
        raise click.ClickException(str(e)) from e
    scene = Scene(points[:, :3], truth, prediction, dataset=dataset, name=str(scan))
    try:
        if output is not None:
            write_picture(scene, output, extent=extent, pixel=pixel, point_size=point_size)
            click.echo(f"wrote {output}")
        if rrd is not None:
            from .rrd import write_recording

            write_recording(scene, rrd)
            click.echo(f"wrote {rrd} (view it with: rerun {rrd})")
    except (MissingExtraError, ValueError) as e:
        raise click.ClickException(str(e)) from e


def _run_model(points: object, model_path: Path | None, threads: int | None) -> tuple[object, str]:
    """Segment the points with the model; returns (its View, its class dataset)."""
    from ..metadata import ModelFileError
    from ..predictor import Predictor
    from .scene import result_view

    try:
        predictor = Predictor(model_path, threads=threads)
    except ModelFileError as e:
        raise click.ClickException(str(e)) from e
    result = predictor(points)
    dataset = predictor.dataset
    name = model_path.name if model_path is not None else "bundled model"
    return result_view(result, f"prediction ({name})"), dataset


if __name__ == "__main__":
    main()
