"""``scan-train``: train SCAN on SemanticKITTI (real or ``scan-synth``) or nuScenes panoptic.

Single process::

    scan-train --data ROOT --split train --val-split valid --config small --epochs 40 \\
        --batch-size 4 -o runs/small

Several processes (CPU ranks use gloo, GPU ranks NCCL)::

    torchrun --nproc-per-node 2 -m scan.train_cli --data ROOT --split train -o runs/ddp ...

``--resume`` continues the run in ``-o/--output`` from its latest checkpoint; options left out are taken
from the run's ``config.json``.
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import click

from scan.runtime.clistyle import (CONTEXT, AliasOption, plural, require_extra, setup_logging, verbosity_options,
                                   version_option)
from scan.runtime.config import ScanConfig
from scan.runtime.io import ScanFileError
from scan.train_settings import TrainSettings, cli_fields, field_type

logger = logging.getLogger(__name__)


def settings_options(f: Callable) -> Callable:
    """One option per ``TrainSettings`` field that has a help text (``train_settings.cli_fields``):
    the field's name (``--heatmap-sigma``), its default and its type, so the command cannot drift
    from the settings. The command receives them as keyword arguments named as the fields."""
    for fld in reversed(cli_fields()):
        meta, flag = fld.metadata, "--" + fld.name.replace("_", "-")
        kind, _ = field_type(fld)
        if kind is bool:
            decls, kwargs = [f"{flag}/--no-{flag[2:]}", fld.name], {}
        else:
            decls = [flag, fld.name]
            if "choices" in meta:
                kwargs = {"type": click.Choice(list(meta["choices"]))}
            elif meta.get("path"):
                kwargs = {"type": click.Path(exists=True, dir_okay=False)}
            elif "min" in meta:
                kwargs = {"type": click.IntRange(min=meta["min"])}
            else:
                kwargs = {"type": kind}
        f = click.option(*decls, cls=AliasOption, hidden_aliases=meta.get("aliases", ()), default=fld.default,
                         show_default=fld.default is not None, help=meta["help"], **kwargs)(f)
    return f


def _source(dataset: str, data: Path, split: str, limit: int | None) -> Any:
    from scan.data import KittiSource, NuScenesSource

    if dataset == "nuscenes":
        if not data.is_dir():
            raise click.ClickException(f"{data}: for --dataset nuscenes, --data is the folder holding "
                                       f"the list files SPLIT.txt (here {split}.txt)")
        return NuScenesSource(data / f"{split}.txt", limit=limit)
    return KittiSource(data, split, limit=limit)


def _model_config(preset: str, dataset: str) -> ScanConfig:
    cfg = ScanConfig.preset(preset)
    if dataset == "nuscenes":
        from scan.data import NUSCENES_INTENSITY_UNIT
        from scan.runtime.labels import class_fields

        cfg = cfg.replace(**class_fields("nuscenes"), intensity_unit=NUSCENES_INTENSITY_UNIT)
    return cfg


@dataclass
class _DataChoice:
    """Where the scans come from: the dataset kind, its folder, the splits and the scan limit."""

    dataset: str
    data: Path | None
    split: str
    val_split: str | None
    limit: int | None


def _is_default(ctx: click.Context, name: str) -> bool:
    return ctx.get_parameter_source(name) == click.core.ParameterSource.DEFAULT


def _set_passive_wait() -> None:
    """Make torch's idle OpenMP threads sleep at once (``--passive-wait``)."""
    # Spinning OpenMP barriers wait out other processes' time slices: up to 10x slower steps
    # when the cores are shared. On an idle machine sleeping costs about 35 % per step instead
    # (measured: small config, real sample, 2 threads, 1.43 vs 1.06 s). libgomp reads the policy
    # once, when torch is first imported, which is after this.
    if "torch" in sys.modules:
        logger.warning("--passive-wait: torch is already imported; OMP_WAIT_POLICY cannot apply")
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


def _from_run(ctx: click.Context, run_dir: Path, opts: dict[str, Any], choice: _DataChoice,
              preset: str) -> ScanConfig:
    """For ``--resume``: the run's model config; fills ``opts`` (the settings options left at their
    defaults) and ``choice`` (what was not given) from the run's config.json, in place."""
    from scan.train import CONFIG_NAME, read_run_config

    cfg_path = run_dir / CONFIG_NAME
    if not cfg_path.is_file():
        raise click.ClickException(f"{cfg_path}: no run to resume here")
    try:
        stored = read_run_config(cfg_path)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    config = ScanConfig.from_dict(stored["model"])
    for fld in cli_fields():
        if fld.metadata["stored"] and _is_default(ctx, fld.name):
            opts[fld.name] = stored["train"].get(fld.name, opts[fld.name])
    data_doc = stored.get("data", {})
    if data_doc.get("dataset") == "nuscenes":
        choice.dataset = "nuscenes"
    if choice.data is None:
        choice.data = Path(data_doc["root"]) if "root" in data_doc else Path(data_doc["list"]).parent
    if choice.limit is None:
        choice.limit = data_doc.get("limit")
    val_doc = stored.get("val_data") or {}
    if choice.val_split is None and val_doc:
        choice.val_split = val_doc.get("split") or Path(val_doc["list"]).stem
    if _is_default(ctx, "split"):
        choice.split = data_doc.get("split") or (Path(data_doc["list"]).stem if "list" in data_doc else choice.split)
    if not _is_default(ctx, "preset") and config != _model_config(preset, choice.dataset):
        raise click.ClickException(f"{cfg_path}: the run was made with another model config than --config {preset}")
    return config


def _progress(total: int, quiet: bool, log_every: int, show_bar: bool
              ) -> tuple[Callable[[dict[str, Any]], None], Any]:
    """The ``on_step`` callback that prints progress (a bar on a terminal, else a line every
    ``log_every`` steps) and validation results, and the bar's context manager (or None)."""
    bar_cm = click.progressbar(length=total, label="training", show_pos=True,
                               item_show_func=lambda r: r, file=sys.stdout) if show_bar else None
    bar = bar_cm.__enter__() if bar_cm is not None else None

    def on_step(rec: dict[str, Any]) -> None:
        if rec.get("type") == "val":
            click.echo(f"\nvalidation epoch {rec['epoch']}: PQ {rec['pq']:.4f} mIoU {rec['miou']:.4f} "
                       f"({rec['scans']} scans)")
            return
        if bar is not None:
            bar.update(rec["step"] - bar.pos, f"loss {rec['loss']:.3f}")
        elif not quiet and (rec["step"] % log_every == 0 or rec["step"] == total):
            click.echo(f"step {rec['step']}/{total} epoch {rec['epoch']} lr {rec['lr']:.2e} loss {rec['loss']:.4f} "
                       f"(heatmap {rec['heatmap']:.4f} offset {rec['offset']:.4f} semantic {rec['semantic']:.4f} "
                       f"voxel {rec['voxel']:.4f}) {rec['seconds']:.2f} s/step")

    return on_step, bar_cm


@click.command(context_settings=CONTEXT)
@click.option("--data", type=click.Path(exists=True, path_type=Path),
              help="SemanticKITTI root (the folder holding sequences/), or for --dataset nuscenes a "
                   "folder of list files SPLIT.txt (lines 'PCD_PATH PANOPTIC_PATH').")
@click.option("--dataset", type=click.Choice(["kitti", "nuscenes"]), default="kitti",
              help="Kind of dataset under --data: a SemanticKITTI tree or nuScenes panoptic list files.")
@click.option("--split", default="train", help="Training split (SemanticKITTI: train / valid / test).")
@click.option("--val-split", default=None, help="Validated after every epoch (e.g. valid).")
@click.option("--config", "preset", type=click.Choice(["small", "paper"]), default="small",
              help="Model preset (ScanConfig.small() or the paper's).")
@click.option("-o", "--output", "run_dir", cls=AliasOption, hidden_aliases=("--out",),
              type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Run folder: checkpoint.pt, metrics.jsonl, config.json.")
@click.option("--resume", is_flag=True, help="Continue the run in -o/--output from its checkpoint.")
@click.option("--no-intensity", is_flag=True,
              help="Train an intensity-free model (config use_intensity=False: x, y, z only).")
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Use only the first N training scans.")
@click.option("--passive-wait", is_flag=True,
              help="torch's idle OpenMP threads sleep at once (OMP_WAIT_POLICY=PASSIVE): for a machine "
                   "shared with other work. Default: they spin briefly, as libgomp does.")
@settings_options
@verbosity_options
@version_option("scan-train", torch=True)
@click.pass_context
def main(ctx: click.Context, data: Path | None, dataset: str, split: str, val_split: str | None, preset: str,
         run_dir: Path, resume: bool, no_intensity: bool, limit: int | None, passive_wait: bool,
         verbose: int, quiet: bool, **opts: Any) -> None:
    """Train SCAN; write OUTPUT/checkpoint.pt (latest), OUTPUT/metrics.jsonl and OUTPUT/config.json."""
    setup_logging(verbose, quiet, fmt="%(asctime)s %(levelname)s %(name)s: %(message)s")
    require_extra("scan-train", "train", ["torch"])
    if passive_wait:
        _set_passive_wait()
    from scan.train import init_distributed, scheduled_steps, shutdown_distributed, train

    # opts: the settings options (``settings_options``), by TrainSettings field name.
    choice = _DataChoice(dataset=dataset, data=data, split=split, val_split=val_split, limit=limit)
    config = _from_run(ctx, run_dir, opts, choice, preset) if resume else None
    if choice.data is None:
        raise click.UsageError("--data is required")
    if config is None:
        config = _model_config(preset, choice.dataset)
        if no_intensity:
            config = config.replace(use_intensity=False)

    info = init_distributed(opts["device"])
    try:
        settings = TrainSettings(**opts)
        source = _source(choice.dataset, choice.data, choice.split, choice.limit)
        val_source = _source(choice.dataset, choice.data, choice.val_split, None) if choice.val_split else None
    except (ValueError, ScanFileError, FileNotFoundError) as e:
        raise click.ClickException(str(e)) from None

    total = scheduled_steps(len(source), settings, info.world_size)
    main_rank = info.is_main
    if main_rank:
        click.echo(f"training {plural(len(source), 'scan')} ({choice.dataset} {choice.split}) for {total} steps on "
                   f"{info.world_size} process(es), {settings.device}; run folder {run_dir}")
    on_step, bar_cm = _progress(total, quiet, settings.log_every,
                                show_bar=main_rank and sys.stdout.isatty() and not quiet)
    try:
        result = train(config, settings, source, run_dir, val_source=val_source, resume=resume,
                       on_step=on_step if main_rank else None)
    except (ValueError, ScanFileError, FileNotFoundError, FileExistsError) as e:
        raise click.ClickException(str(e)) from None
    finally:
        if bar_cm is not None:
            bar_cm.__exit__(None, None, None)
    shutdown_distributed()  # after a failure torchrun ends the other ranks; a barrier would wait for them
    if main_rank:
        loss = f"{result.last['loss']:.4f}" if result.last else "n/a"
        click.echo(f"done: step {result.step}/{result.total_steps}, last loss {loss}; "
                   f"checkpoint {run_dir / 'checkpoint.pt'}")


if __name__ == "__main__":  # torchrun -m scan.train_cli
    main()
