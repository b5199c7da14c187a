"""``scan-eval``: official-exact SemanticKITTI panoptic evaluation of a folder of predictions
(``--4d``: 4D panoptic LSTQ over sequences).

Never imports torch (works in the lean runtime install).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import click
from click.core import ParameterSource

from scan.runtime.clistyle import CONTEXT, AliasOption, progressbar, setup_logging, verbosity_options, version_option
from scan.evaluate import KITTI_MIN_POINTS, NUSCENES_MIN_POINTS, evaluate_kitti, evaluate_label_files, label_file_pairs
from scan.evaluate4d import evaluate_kitti_4d
from scan.runtime.dataset import DatasetNotFoundError, kitti_sequences_dir
from scan.runtime.io import ScanFileError, atomic_write_bytes
from scan.runtime.labels import KITTI_SPLITS


class _LazyProgress:
    """A click progress bar opened on the first ``(done, total)`` call, once the total is known."""

    def __init__(self, stack: contextlib.ExitStack, quiet: bool = False) -> None:
        self._stack = stack
        self._quiet = quiet
        self._bar: Any = None

    def __call__(self, done: int, total: int) -> None:
        if self._bar is None:
            self._bar = self._stack.enter_context(
                progressbar(length=total, label="Evaluating scans", quiet=self._quiet)
            )
        self._bar.update(1)


def _pct(value: float) -> str:
    return f"{100.0 * value:6.2f}"


#: The per-class tables name each class by both ids: the learning id (the model's, --info's) and the
#: label id (the raw id of the .label files).
_IDS_HEAD = "learn/label"


def _ids(c: dict[str, Any]) -> str:
    return f"{c['learning_id']}/{c.get('label_id', '-')}"


def format_table(result: dict[str, Any]) -> str:
    """The summary and the per-class table of an ``evaluate_kitti`` result, figures in percent."""
    lines = [
        f"scans: {result['num_scans']}   {_scored_what(result)}   min points: {result['min_points']}",
        "",
        f"{'(%)':<22}{'PQ':>7}{'PQ†':>7}{'SQ':>7}{'RQ':>7}{'mIoU':>7}",
        f"{'all classes':<22}{_pct(result['pq'])} {_pct(result['pq_dagger'])} {_pct(result['sq'])} "
        f"{_pct(result['rq'])} {_pct(result['miou'])}",
        f"{'things':<22}{_pct(result['pq_things'])} {'':>6} {_pct(result['sq_things'])} {_pct(result['rq_things'])}",
        f"{'stuff':<22}{_pct(result['pq_stuff'])} {'':>6} {_pct(result['sq_stuff'])} {_pct(result['rq_stuff'])}",
        f"{'present (' + str(len(result['present_classes'])) + ' classes)':<22}{_pct(result['pq_present'])} "
        f"{'':>6} {_pct(result['sq_present'])} {_pct(result['rq_present'])} {_pct(result['miou_present'])}",
        "",
        f"{'class':<16}{_IDS_HEAD:>12}{'PQ':>7}{'SQ':>7}{'RQ':>7}{'IoU':>7}{'TP':>8}{'FP':>8}{'FN':>8}  present",
    ]
    for name, c in result["per_class"].items():
        lines.append(
            f"{name:<16}{_ids(c):>12}{_pct(c['pq'])} {_pct(c['sq'])} {_pct(c['rq'])} {_pct(c['iou'])}"
            f"{c['tp']:>8}{c['fp']:>8}{c['fn']:>8}  {'yes' if c['present'] else 'no'}"
        )
    return "\n".join(lines)


def _scored_what(result: dict[str, Any]) -> str:
    """``split: valid   sequences: 08`` for a tree, ``labels: scan.label`` (or ``labels: N files in DIR``)
    for label files scored outside the layout."""
    if "labels" not in result:
        return f"split: {result.get('split', '-')}   sequences: {' '.join(result.get('sequences', [])) or '-'}"
    files = [Path(f) for f in result["labels"]]
    parents = {f.parent for f in files}
    if len(files) == 1:
        return f"labels: {files[0]}"
    return f"labels: {len(files)} files in {parents.pop()}" if len(parents) == 1 else f"labels: {len(files)} files"


def format_table_4d(result: dict[str, Any]) -> str:
    """The summary and per-class table of an ``evaluate_kitti_4d`` result, figures in percent."""
    lines = [
        f"scans: {result['num_scans']}   split: {result.get('split', '-')}   "
        f"sequences: {' '.join(result.get('sequences', [])) or '-'}   min points: {result['min_points']}",
        "",
        f"{'(%)':<14}{'LSTQ':>7}{'S_assoc':>9}{'S_cls':>7}   tubes {result['num_tubes']}   "
        f"id switches {result['id_switches']}",
        f"{'4D panoptic':<14} {_pct(result['lstq'])}   {_pct(result['s_assoc'])} {_pct(result['s_cls'])}",
        "",
        f"{'class':<16}{_IDS_HEAD:>12}{'assoc':>7}{'IoU':>7}{'tubes':>7}",
    ]
    for name, c in result["per_class"].items():
        assoc = "-" if c["assoc"] is None else _pct(c["assoc"])
        lines.append(f"{name:<16}{_ids(c):>12}{assoc:>7}{_pct(c['iou']):>7}{c['tubes']:>7}")
    return "\n".join(lines)


def _refuse_dataset_option(ctx: click.Context, param: click.Parameter, value: str | None) -> None:
    """``--dataset`` names a dataset kind (scan-train's ``kitti|nuscenes``), never a folder: refuse it here."""
    if value is not None:
        raise click.UsageError("--dataset is scan-train's dataset kind (kitti|nuscenes); scan-eval scores a "
                               "SemanticKITTI tree: give its folder as --data DIR", ctx=ctx)


@click.command(context_settings=CONTEXT)
@click.option(
    "--data", "dataset", type=click.Path(path_type=Path),
    help="SemanticKITTI root holding sequences/XX/velodyne/NNNNNN.bin and labels/NNNNNN.label "
    "(every listed scan needs its label).",
)
@click.option("--dataset", "dataset_kind", hidden=True, expose_value=False, callback=_refuse_dataset_option,
              help="Refused: the dataset kind is scan-train's option; scan-eval's folder is --data.")
@click.option(
    "--labels", "labels", type=click.Path(path_type=Path), default=None,
    help="Instead of --data: a ground-truth .label file, or a folder of them, outside the SemanticKITTI "
    "layout; --predictions is then a .label file or a folder holding the same file names.",
)
@click.option(
    "--predictions", "predictions", required=True, type=click.Path(path_type=Path),
    help="Prediction root holding sequences/XX/predictions/NNNNNN.label (raw ids) for every labelled frame; "
    "with --labels, a .label file or a folder of STEM.label files (as scan-infer SCAN.bin -o FOLDER writes).",
)
@click.option(
    "--split", type=click.Choice(sorted(KITTI_SPLITS)), default="valid", show_default=True,
    help="Split to evaluate (test has no public labels); with --sequences and no --split, the split "
    "holding those sequences.",
)
@click.option(
    "--sequences", multiple=True, metavar="XX",
    help="Evaluate only these sequences of the split (repeat the option or separate by commas: "
    "--sequences 08 --sequences 09, --sequences 08,09).",
)
@click.option(
    "--min-points", type=click.IntRange(min=0), default=KITTI_MIN_POINTS, show_default=True,
    help=f"Smallest unmatched segment counted as FP/FN: {KITTI_MIN_POINTS} for SemanticKITTI "
    f"(nuScenes uses {NUSCENES_MIN_POINTS}).",
)
@click.option(
    "--4d", "four_d", is_flag=True,
    help="4D panoptic evaluation: LSTQ = sqrt(S_assoc * S_cls) over each sequence's instance ids "
    "(from scan-infer --track); ground-truth tubes need more than --min-points points.",
)
@click.option(
    "-o", "--output", "json_path", cls=AliasOption, hidden_aliases=("--json",),
    type=click.Path(dir_okay=False, path_type=Path), default=None,
    help="Also write the full result (fractions in [0, 1]) to this JSON file (atomically).",
)
@verbosity_options
@version_option("scan-eval")
def main(
    dataset: Path | None,
    labels: Path | None,
    predictions: Path,
    split: str,
    sequences: tuple[str, ...],
    min_points: int,
    four_d: bool,
    json_path: Path | None,
    verbose: int,
    quiet: bool,
) -> None:
    """Evaluate panoptic predictions exactly as the official SemanticKITTI evaluator does.

    Prints PQ, PQ†, SQ, RQ (over all, things, stuff and the classes present), mIoU and a
    per-class table; metrics are accumulated over the whole split. With --4d: LSTQ, S_assoc,
    S_cls, id switches and per-class association and IoU.
    """
    setup_logging(verbose, quiet)
    seqs = [s for value in sequences for s in value.replace(",", " ").split()] or None
    try:
        with contextlib.ExitStack() as stack:
            progress = _LazyProgress(stack, quiet)
            if labels is not None:
                _refuse_layout_options(dataset, seqs, four_d)
                result = evaluate_label_files(label_file_pairs(labels, predictions), min_points=min_points,
                                              progress=progress)
            else:
                result = _evaluate_layout(dataset, predictions, _layout_split(split, seqs), seqs, min_points,
                                          four_d, progress)
    except (ScanFileError, FileNotFoundError, ValueError) as e:
        raise click.ClickException(str(e)) from e
    click.echo(format_table_4d(result) if four_d else format_table(result))
    if json_path is not None:
        try:
            atomic_write_bytes(json_path, (json.dumps(result, indent=2) + "\n").encode("utf-8"))
        except OSError as e:
            raise click.ClickException(f"{json_path}: cannot write the JSON result ({e})") from e
        click.echo(f"wrote {json_path}")


def _refuse_layout_options(dataset: Path | None, sequences: list[str] | None, four_d: bool) -> None:
    """UsageError naming the SemanticKITTI-layout options given with ``--labels``, which they cannot apply to."""
    ctx = click.get_current_context()
    given = [name for name, on in (("--data", dataset is not None), ("--sequences", sequences is not None),
                                   ("--split", ctx.get_parameter_source("split") != ParameterSource.DEFAULT),
                                   ("--4d", four_d)) if on]
    if given:
        raise click.UsageError(
            f"--labels scores .label files outside the SemanticKITTI layout; {', '.join(given)} "
            f"{'needs' if len(given) == 1 else 'need'} that layout (give --data ROOT instead of --labels)"
        )


def _layout_split(split: str, sequences: list[str] | None) -> str | None:
    """The split to score: ``--split`` when given; with ``--sequences`` alone, the split holding them
    all (None when they span several), so ``--sequences 00`` needs no ``--split train``."""
    if sequences is None or click.get_current_context().get_parameter_source("split") != ParameterSource.DEFAULT:
        return split
    names = {f"{int(s):02d}" if s.isdigit() else s for s in sequences}
    return next((name for name, seqs in KITTI_SPLITS.items() if names <= set(seqs)), None)


def _evaluate_layout(
    dataset: Path | None,
    predictions: Path,
    split: str | None,
    sequences: list[str] | None,
    min_points: int,
    four_d: bool,
    progress: _LazyProgress,
) -> dict[str, Any]:
    """``evaluate_kitti`` (or ``_4d``) of a SemanticKITTI tree; a split absent from the tree gets an
    error naming the sequences it does hold and the options that score them."""
    if dataset is None:
        raise click.UsageError("give --data ROOT (a SemanticKITTI tree) or --labels FILE|FOLDER (.label files)")
    for name, path in (("--data", dataset), ("--predictions", predictions)):
        if not path.is_dir():
            raise click.BadParameter(f"{path}: no such folder", param_hint=name)
    try:
        return (evaluate_kitti_4d if four_d else evaluate_kitti)(
            dataset, predictions, split, min_points=min_points, sequences=sequences, progress=progress
        )
    except DatasetNotFoundError as e:
        present = _sequences_present(dataset)
        if sequences is not None or not present:
            raise
        splits = sorted({name for name, seqs in KITTI_SPLITS.items() for s in present if s in seqs})
        raise DatasetNotFoundError(
            f"{e}; it holds sequence{'s' if len(present) > 1 else ''} {' '.join(present)} "
            f"(split {' and '.join(splits) or 'none'}): pass --sequences {','.join(present)}"
            + (f" or --split {splits[0]}" if len(splits) == 1 else "")
        ) from None


def _sequences_present(root: Path) -> list[str]:
    """Names of the sequences of a SemanticKITTI tree that hold scans (``XX/velodyne/*.bin``); [] without a tree."""
    try:
        seq_dir = kitti_sequences_dir(root)
    except DatasetNotFoundError:
        return []
    return sorted(p.name for p in seq_dir.iterdir() if p.is_dir() and any((p / "velodyne").glob("*.bin")))


if __name__ == "__main__":  # pragma: no cover
    main()
