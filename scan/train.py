"""The SCAN training loop: Adam with a one-cycle schedule, checkpoints with exact resume, DDP.

Paper ("Implementation Details"): Adam, 1-cycle schedule, initial learning rate 0.003 rising tenfold
until 40 % of training (epoch 16 of 40) and decaying after, batch 4 per GPU, rotation and flip
augmentation. ``torch.optim.lr_scheduler.OneCycleLR(max_lr=0.03, div_factor=10, pct_start=0.4)``
is exactly that schedule (cosine annealing both ways; it also cycles Adam's beta1 between 0.95 and
0.85, its default, as in Smith's 1-cycle policy).

A run lives in one folder:

* ``config.json``: the model config, the training settings, the data and the world size;
* ``checkpoint.pt``: the latest checkpoint (model, optimiser, scheduler, step, epoch, config, RNG
  states, the attention's redraw counter and generators), replaced atomically;
* ``metrics.jsonl``: one JSON object per line: ``{"type": "train", "step", "epoch", "lr", "loss",
  "heatmap", "offset", "semantic", "semantic_lovasz", "semantic_focal", "voxel", "voxel_b2",
  "voxel_b3", "voxel_b4", "points", "data_seconds", "seconds", "elapsed"}`` per step (loss terms
  averaged over the ranks) and ``{"type": "val", "step", "epoch", "pq", "miou", …}`` after an epoch
  when there is a validation set.

Exact resume. A batch depends only on (seed, epoch, position) (``scan.data``), and the checkpoint
holds every other piece of state that changes while training, so an interrupted run resumed from
its checkpoint ends with the same parameters, bit for bit, as an uninterrupted one (same device,
same thread count). When a run is resumed, the records of ``metrics.jsonl`` past the checkpoint's
step (written after it, before the interruption) are dropped.

Distributed. Under ``torchrun`` (or any launcher that initialises ``torch.distributed``) the model
is wrapped in ``DistributedDataParallel`` (gloo on CPU, NCCL on CUDA); each rank trains on its own
shard of every epoch (``scan.data.epoch_batches``); rank 0 alone writes the run folder.
BatchNorm: ``SyncBatchNorm`` needs GPU tensors (torch 2.13 raises "SyncBatchNorm expected input
tensor to be on GPU" on CPU), so on CPU the model keeps plain BatchNorm: each rank normalises with
its own batch statistics, gradients are averaged by DDP, and the running statistics (buffers) are
broadcast from rank 0 at every forward (``forward_sync_buffers=True``, formerly
``broadcast_buffers``) and once more at the end, so parameters and buffers stay identical on all
ranks. On CUDA with several ranks, BatchNorm is converted to SyncBatchNorm (the state-dict keys are
unchanged, so checkpoints load into the plain model).
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import IO, Any, Callable, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from scan.data import (
    Batch,
    BatchDataset,
    SampleSource,
    epoch_batches,
    feeds_and_targets_to_torch,
    make_batch,
    steps_per_epoch,
)
from scan.losses import LOSS_TERMS, scan_losses
from scan.model import FavorCrossAttention, ScanModel
from scan.runtime.config import ScanConfig
from scan.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    load_model_weights,
    load_training_checkpoint,
    load_weights_into,
    numpy_rng_state,
    save_checkpoint,
    set_numpy_rng_state,
)
from scan.runtime.io import atomic_write_bytes
from scan.targets import HEATMAP_SIGMA_CELLS
from scan.train_settings import TrainSettings

logger = logging.getLogger(__name__)

__all__ = [
    "TrainSettings",
    "TrainResult",
    "DistInfo",
    "init_distributed",
    "shutdown_distributed",
    "train",
    "scheduled_steps",
    "train_step",
    "validate",
    "read_run_config",
    "CHECKPOINT_NAME",
    "METRICS_NAME",
    "CONFIG_NAME",
]

CHECKPOINT_NAME = "checkpoint.pt"
METRICS_NAME = "metrics.jsonl"
CONFIG_NAME = "config.json"

#: Settings that must not change when a run is resumed (they change the schedule or the data).
_RESUME_FIXED = ("epochs", "batch_size", "max_steps", "seed", "lr", "lr_factor", "pct_start",
                 "heatmap_sigma", "augment", "grad_clip", "randomise", "init_weights")


@dataclass(frozen=True)
class TrainResult:
    """Where a call to ``train`` stopped: global step, epoch of the next step, total steps, the last
    metrics record, the run folder and the trained model (unwrapped from DDP)."""

    step: int
    epoch: int
    total_steps: int
    last: dict[str, Any] | None
    run_dir: Path
    model: ScanModel


@dataclass(frozen=True)
class DistInfo:
    """This process's place in a distributed run (rank 0 of 1 when not distributed)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "cpu", *, timeout_s: float = 1800.0) -> DistInfo:
    """Join the process group that ``torchrun`` describes in the environment (``WORLD_SIZE`` > 1).

    Uses gloo on CPU and NCCL on CUDA. Without those variables (a plain ``python -m``), returns a
    single-process ``DistInfo``. Where a group is already initialised, it is used as it is.
    """
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), local_rank, local_world)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    backend = "nccl" if device == "cuda" else "gloo"
    if device == "cuda":
        torch.cuda.set_device(local_rank)
    dist.init_process_group(backend=backend, timeout=timedelta(seconds=timeout_s))
    info = DistInfo(dist.get_rank(), dist.get_world_size(), local_rank, local_world)
    logger.info("rank %d of %d (%s)", info.rank, info.world_size, backend)
    return info


def shutdown_distributed() -> None:
    """Leave the process group cleanly: wait for every rank, then destroy the group.

    A rank that exits with the group still alive closes its gloo connections under the others, whose
    gloo threads may then abort the process (SIGABRT) when they see the closed peer; a loaded
    machine, where ranks finish far apart, makes that likely. No-op without a group.
    """
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def _dist_info() -> DistInfo:
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")),
                        int(os.environ.get("LOCAL_WORLD_SIZE", str(dist.get_world_size()))))
    return DistInfo()


# --------------------------------------------------------------------------------------------
# Files of a run
# --------------------------------------------------------------------------------------------
def _write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as indented JSON, atomically (never half written)."""
    atomic_write_bytes(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def read_run_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``config.json`` of a run folder, checked: ValueError naming the file and what is wrong.

    Returns the document with ``model`` (a ScanConfig dict), ``train`` (a TrainSettings dict) and
    ``data`` (the training data's description), each validated.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (ValueError, RecursionError) as e:  # JSONDecodeError, bad UTF-8, deep nesting
        raise ValueError(f"{path}: not valid JSON ({str(e)[:200] or type(e).__name__}); the run folder's "
                         f"config is damaged (start a new run, or restore it)") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    missing = [k for k in ("model", "train", "data") if not isinstance(doc.get(k), dict)]
    if missing:
        raise ValueError(f"{path}: no {missing} section (a run folder's config.json has model, train and data)")
    if not ({"root", "list"} & set(doc["data"])):
        raise ValueError(f"{path}: its data section names no 'root' or 'list' (where the training scans are)")
    try:
        ScanConfig.from_dict(doc["model"])
        TrainSettings.from_dict(doc["train"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: {e}") from None
    return doc


def _truncate_metrics(path: Path, step: int) -> None:
    """Keep the records of ``metrics.jsonl`` up to ``step`` (drop those written after the checkpoint)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by the interruption
        if int(rec.get("step", 0)) <= step:
            kept.append(line)
    atomic_write_bytes(path, "".join(line + "\n" for line in kept).encode())


def _attention_modules(model: nn.Module) -> list[FavorCrossAttention]:
    return [m for m in model.modules() if isinstance(m, FavorCrossAttention)]


def _rng_state(device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "numpy": numpy_rng_state(),
                             "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    set_numpy_rng_state(state["numpy"])
    random.setstate(state["python"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def load_init_weights(model: ScanModel, path: str | os.PathLike[str]) -> None:
    """Load the model weights of ``path`` into ``model`` (fine-tuning, ``--init-weights``).

    The file is a weights file as shipped beside a model (``models/scan_default.pt``), a training
    checkpoint or a bare state dict, read by ``scan.checkpoint.load_model_weights`` (``weights_only``,
    so loading it runs no code). Raises ValueError naming the file when it holds no weights that fit.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weights file (--init-weights)")
    load_weights_into(model, load_model_weights(path), path)


def _attention_state(model: nn.Module) -> dict[str, Any]:
    # The random-feature redraw schedule lives outside the state dict (a forward counter and one
    # generator per attention), yet it decides the projections after the next redraw: exact resume
    # needs it.
    # Stored under its old key "train_steps", so that existing checkpoints resume.
    return {"train_steps": getattr(model, "training_forwards", None),
            "generators": [m._generator.get_state() for m in _attention_modules(model)]}


def _load_attention_state(model: nn.Module, state: dict[str, Any]) -> None:
    mods = _attention_modules(model)
    gens = state.get("generators", [])
    if len(gens) != len(mods):
        raise ValueError(f"checkpoint has {len(gens)} attention generators, the model {len(mods)}")
    for m, g in zip(mods, gens):
        m._generator.set_state(g)
    if state.get("train_steps") is not None:
        model.training_forwards = int(state["train_steps"])


# --------------------------------------------------------------------------------------------
# Steps
# --------------------------------------------------------------------------------------------
def train_step(model: nn.Module, optimizer: torch.optim.Optimizer, batch: Batch, device: torch.device, *,
               grad_clip: float | None = None) -> dict[str, torch.Tensor]:
    """One optimiser step on a batch; returns the detached loss terms (``LOSS_TERMS``)."""
    feeds, targets = feeds_and_targets_to_torch(batch, device)
    model.train()
    outputs = model(feeds)
    losses = scan_losses(outputs, targets)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    return {k: v.detach() for k, v in losses.items()}


@torch.no_grad()
def validate(model: ScanModel, source: SampleSource, config: ScanConfig, device: torch.device, *,
             max_scans: int | None = None, sigma: float = HEATMAP_SIGMA_CELLS,
             min_points: int | None = None) -> dict[str, Any]:
    """Panoptic quality and inference-mode losses of ``model`` on (up to ``max_scans`` of) ``source``.

    Each scan goes through the model in eval mode, ``scan.runtime.postprocess.postprocess`` and
    ``scan.evaluate.PanopticEvaluator`` (points outside the range predicted 0, as the runtime does).
    Returns pq, pq_things, pq_stuff, sq, rq, miou, the mean heatmap / offset / semantic losses and
    the number of scans.
    """
    from scan.evaluate import KITTI_MIN_POINTS, NUSCENES_MIN_POINTS, PanopticEvaluator
    from scan.runtime.labels import dataset_of
    from scan.runtime.postprocess import postprocess

    nuscenes = dataset_of(config.num_classes) == "nuscenes"
    # The evaluator's default class names come from the dataset's class tables.
    evaluator = PanopticEvaluator(
        num_classes=config.num_classes, thing_ids=config.thing_classes,
        min_points=min_points if min_points is not None else (NUSCENES_MIN_POINTS if nuscenes else KITTI_MIN_POINTS))
    was_training = model.training
    model.eval()
    sums = {"heatmap": 0.0, "offset": 0.0, "semantic": 0.0}
    num_scans = len(source) if max_scans is None else min(len(source), max_scans)
    try:
        for i in range(num_scans):
            sample = source[i]
            batch = make_batch([sample], config, sigma=sigma)
            feeds, targets = feeds_and_targets_to_torch(batch, device)
            outputs = model(feeds)
            losses = scan_losses(outputs, targets)
            for k in sums:
                sums[k] += float(losses[k])
            post = postprocess(batch.prepared.points_xyz, outputs["semantic_logits"].cpu().numpy(),
                               outputs["offsets"].cpu().numpy(), outputs["heatmap"].cpu().numpy(),
                               batch.prepared.bev_coords[:, 1:], config)
            total = sample.points.shape[0]
            pred_sem = np.zeros(total, np.int64)
            pred_inst = np.zeros(total, np.int64)
            pred_sem[batch.prepared.in_range] = post.semantic
            pred_inst[batch.prepared.in_range] = post.instance
            evaluator.add(pred_sem, pred_inst, sample.semantic, np.maximum(sample.instance, 0))
    finally:
        model.train(was_training)
    res = evaluator.result()
    out_rec = {k: res[k] for k in ("pq", "pq_dagger", "pq_things", "pq_stuff", "sq", "rq", "miou")}
    out_rec.update({f"val_{k}": v / max(num_scans, 1) for k, v in sums.items()})
    out_rec["scans"] = num_scans
    return out_rec


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------
def _identity(x: Any) -> Any:
    return x


def _loader(dataset: BatchDataset, workers: int) -> Iterator[Batch]:
    """The batches of ``dataset`` in order: in this process (``workers`` 0) or from a DataLoader."""
    if workers <= 0:
        return (dataset[j] for j in range(len(dataset)))
    return iter(torch.utils.data.DataLoader(dataset, batch_size=None, shuffle=False, num_workers=workers,
                                            collate_fn=_identity, prefetch_factor=2))


def _reduce_mean(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The mean of ``values`` over the ranks (``values`` itself when not distributed)."""
    if info.distributed:
        values = values.clone()
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        values /= info.world_size
    return values


def _check_resume(ckpt: dict[str, Any], config: ScanConfig, settings: TrainSettings, info: DistInfo,
                  num_samples: int, path: Path) -> None:
    """Raise ValueError naming ``path`` when the checkpoint was made with another config, other
    fixed settings (``_RESUME_FIXED``), another number of training scans or another world size."""
    saved_cfg = ScanConfig.from_dict(ckpt["config"])
    if saved_cfg != config:
        diff = sorted(k for k, v in config.to_dict().items() if saved_cfg.to_dict().get(k) != v)
        raise ValueError(f"{path}: the checkpoint's model config differs in {diff}")
    saved = ckpt["settings"]
    diff = [f"{k}: checkpoint {saved.get(k)!r}, now {getattr(settings, k)!r}"
            for k in _RESUME_FIXED if saved.get(k) != getattr(settings, k)]
    if ckpt.get("samples") != num_samples:
        diff.append(f"training scans: checkpoint {ckpt.get('samples')}, now {num_samples}")
    if ckpt.get("world_size", 1) != info.world_size:
        diff.append(f"world size: checkpoint {ckpt.get('world_size', 1)}, now {info.world_size}")
    if diff:
        raise ValueError(f"{path}: cannot resume with different settings ({'; '.join(diff)})")


def scheduled_steps(num_samples: int, settings: TrainSettings, world_size: int = 1) -> int:
    """Optimiser steps the one-cycle schedule spans: epochs x steps per epoch, capped at max_steps."""
    total = steps_per_epoch(num_samples, settings.batch_size, world_size) * settings.epochs
    if settings.max_steps is not None:
        total = min(total, settings.max_steps)
    return total


def _train_device(settings: TrainSettings, info: DistInfo) -> torch.device:
    """This rank's device; also sets torch's thread count (``settings.threads``, or the cores
    divided by the CPU ranks on this machine)."""
    if settings.device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda: torch reports no CUDA device")
        device = torch.device("cuda", info.local_rank)
    else:
        device = torch.device("cpu")
    if settings.threads is not None:
        torch.set_num_threads(settings.threads)
    elif device.type == "cpu" and info.local_world_size > 1:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // info.local_world_size))
    return device


@dataclass
class _Run:
    """What the pieces of one rank's training loop share; ``step`` (global steps done) and ``last``
    (the latest train record) change as it goes."""

    config: ScanConfig
    settings: TrainSettings
    info: DistInfo
    device: torch.device
    model: ScanModel
    net: nn.Module  # the model as trained: ``model`` itself, or wrapped in DDP
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    run_dir: Path
    num_samples: int
    epoch_steps: int
    total_steps: int
    step: int = 0
    metrics_file: IO[str] | None = None
    on_step: Callable[[dict[str, Any]], None] | None = None
    last: dict[str, Any] | None = None

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / CHECKPOINT_NAME


def _build(config: ScanConfig, settings: TrainSettings, device: torch.device, total_steps: int
           ) -> tuple[ScanModel, torch.optim.Optimizer, torch.optim.lr_scheduler.OneCycleLR]:
    """Seed the RNGs, then make the model (on ``device``), Adam and the one-cycle schedule."""
    torch.manual_seed(settings.seed)
    np.random.seed(settings.seed % 2**32)
    random.seed(settings.seed)
    model = ScanModel(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=settings.lr)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=settings.lr * settings.lr_factor, total_steps=total_steps,
        div_factor=settings.lr_factor, pct_start=settings.pct_start)
    return model, optimizer, scheduler


def _resume(run: _Run) -> None:
    """Restore the model, optimiser, schedule, attention and RNG states and the step from the
    checkpoint (after checking it matches), and drop the metrics written after it."""
    path = run.checkpoint_path
    ckpt = load_training_checkpoint(path)
    _check_resume(ckpt, run.config, run.settings, run.info, run.num_samples, path)
    run.model.load_state_dict(ckpt["model"])
    run.optimizer.load_state_dict(ckpt["optimizer"])
    run.scheduler.load_state_dict(ckpt["scheduler"])
    _load_attention_state(run.model, ckpt["attention"])
    _set_rng_state(ckpt["rng"], run.device)
    run.step = int(ckpt["step"])
    if run.info.is_main:
        _truncate_metrics(run.run_dir / METRICS_NAME, run.step)
    logger.info("resumed %s at step %d of %d", path, run.step, run.total_steps)


def _start(run: _Run, source: SampleSource, val_source: SampleSource | None) -> None:
    """A new run: refuse an existing checkpoint, load ``init_weights``, write config.json and an
    empty metrics.jsonl (rank 0)."""
    if run.checkpoint_path.exists():  # checked on every rank, so that no rank is left waiting for rank 0
        raise FileExistsError(f"{run.checkpoint_path}: a run already exists here (resume it, or use another folder)")
    settings = run.settings
    if settings.init_weights is not None:  # every rank, so that they start equal
        load_init_weights(run.model, settings.init_weights)
        logger.info("initialised from the weights of %s", settings.init_weights)
    if run.info.is_main:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        _write_json(run.run_dir / CONFIG_NAME, {
            "model": run.config.to_dict(), "train": settings.to_dict(), "data": source.describe(),
            "val_data": val_source.describe() if val_source is not None else None,
            "world_size": run.info.world_size, "steps_per_epoch": run.epoch_steps, "total_steps": run.total_steps,
        })
        (run.run_dir / METRICS_NAME).write_text("")


def _distributed_net(model: ScanModel, info: DistInfo, device: torch.device) -> nn.Module:
    """``model`` as trained on this rank: itself, or in DDP (with SyncBatchNorm on CUDA)."""
    if not info.distributed:
        return model
    net: nn.Module = model
    if device.type == "cuda":
        net = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return nn.parallel.DistributedDataParallel(
        net, device_ids=[device.index] if device.type == "cuda" else None, forward_sync_buffers=True)


def _save(run: _Run, epoch: int) -> None:
    """Write the checkpoint at ``run.step`` (rank 0; other ranks do nothing). ``epoch``: that of the
    next step."""
    if not run.info.is_main:
        return
    state = {
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
        "model": run.model.state_dict(), "optimizer": run.optimizer.state_dict(),
        "scheduler": run.scheduler.state_dict(), "step": run.step, "epoch": epoch,
        "total_steps": run.total_steps, "samples": run.num_samples,
        "config": run.config.to_dict(), "settings": run.settings.to_dict(), "world_size": run.info.world_size,
        "rng": _rng_state(run.device), "attention": _attention_state(run.model),
    }
    save_checkpoint(run.checkpoint_path, state)
    logger.debug("checkpoint at step %d: %s", run.step, run.checkpoint_path)


def _emit(run: _Run, rec: dict[str, Any]) -> None:
    """Append a metrics record to metrics.jsonl and hand it to ``on_step`` (rank 0 only)."""
    if run.metrics_file is None:
        return
    run.metrics_file.write(json.dumps(rec) + "\n")
    run.metrics_file.flush()
    if run.on_step is not None:
        run.on_step(rec)


def _optimiser_step(run: _Run, batch: Batch, epoch: int, t_data: float, t_start: float) -> None:
    """One step on ``batch``: train, advance the schedule, record the loss terms (mean over the
    ranks) and times (s since ``t_data``, when this batch's loading began, and ``t_start``).
    Raises FloatingPointError, after a checkpoint, when the loss is not finite."""
    t0 = time.perf_counter()
    lr = run.scheduler.get_last_lr()[0]
    losses = train_step(run.net, run.optimizer, batch, run.device, grad_clip=run.settings.grad_clip)
    run.scheduler.step()
    run.step += 1
    values = _reduce_mean(torch.stack([losses[k] for k in LOSS_TERMS]).float(), run.info).cpu()
    t1 = time.perf_counter()
    rec: dict[str, Any] = {"type": "train", "step": run.step, "epoch": epoch, "lr": lr}
    rec.update({k: float(v) for k, v in zip(LOSS_TERMS, values.tolist())})
    rec.update({"points": batch.num_input_points, "data_seconds": round(t0 - t_data, 4),
                "seconds": round(t1 - t_data, 4), "elapsed": round(t1 - t_start, 3)})
    run.last = rec
    if not math.isfinite(rec["loss"]):
        _save(run, epoch)
        raise FloatingPointError(f"loss is {rec['loss']} at step {run.step} (batch {batch.names})")
    _emit(run, rec)
    if run.metrics_file is not None and (run.step % run.settings.log_every == 0 or run.step == run.total_steps):
        logger.info("step %d/%d epoch %d lr %.2e loss %.4f (heatmap %.4f offset %.4f "
                    "semantic %.4f voxel %.4f) %.2f s/step", run.step, run.total_steps, epoch, lr,
                    rec["loss"], rec["heatmap"], rec["offset"], rec["semantic"],
                    rec["voxel"], rec["seconds"])


def _train_epoch(run: _Run, source: SampleSource, epoch: int, stop_after: int | None, t_start: float) -> bool:
    """Train the rest of ``epoch`` (from ``run.step``), checkpointing every ``checkpoint_every``
    steps within it. Returns True when stopped by ``stop_after`` within the epoch (after a checkpoint)."""
    settings = run.settings
    batches = epoch_batches(run.num_samples, epoch=epoch, seed=settings.seed, batch_size=settings.batch_size,
                            rank=run.info.rank, world_size=run.info.world_size)
    skip = run.step - epoch * run.epoch_steps
    dataset = BatchDataset(source, batches[skip:], run.config, epoch=epoch, seed=settings.seed,
                      augment=settings.augment, sigma=settings.heatmap_sigma, randomise=settings.randomise)
    t_data = time.perf_counter()
    for batch in _loader(dataset, settings.workers):
        _optimiser_step(run, batch, epoch, t_data, t_start)
        epoch_done = run.step % run.epoch_steps == 0
        if stop_after is not None and run.step >= stop_after and not epoch_done:
            _save(run, epoch)
            return True
        if run.step % settings.checkpoint_every == 0 and not epoch_done:
            _save(run, epoch)
        if run.step >= run.total_steps:
            break
        t_data = time.perf_counter()
    return False


def _end_epoch(run: _Run, epoch: int, val_source: SampleSource | None) -> None:
    """After a complete ``epoch``: validate (rank 0; the others wait), then checkpoint."""
    if val_source is not None:
        if run.info.is_main:
            val = validate(run.model, val_source, run.config, run.device, max_scans=run.settings.val_max_scans,
                           sigma=run.settings.heatmap_sigma)
            logger.info("validation after epoch %d: PQ %.4f mIoU %.4f (%d scans)",
                        epoch, val["pq"], val["miou"], val["scans"])
            _emit(run, {"type": "val", "step": run.step, "epoch": epoch, **val})
        if run.info.distributed:
            dist.barrier()
    _save(run, epoch + 1)


def _loop(run: _Run, source: SampleSource, val_source: SampleSource | None, stop_after: int | None) -> None:
    """Train epoch by epoch from ``run.step`` up to the total (or ``stop_after``); the last
    checkpoint is always written."""
    start_step = run.step
    t_start = time.perf_counter()
    stopped = False
    while run.step < run.total_steps and not stopped:
        epoch = run.step // run.epoch_steps
        stopped = _train_epoch(run, source, epoch, stop_after, t_start)
        if run.step % run.epoch_steps == 0 and not stopped:  # the epoch is complete
            _end_epoch(run, epoch, val_source)
            if stop_after is not None and run.step >= stop_after:
                stopped = True
    if run.step >= run.total_steps and run.step % run.epoch_steps != 0 and run.step > start_step:
        _save(run, run.step // run.epoch_steps)


def train(config: ScanConfig, settings: TrainSettings, source: SampleSource, run_dir: str | os.PathLike[str], *,
          val_source: SampleSource | None = None, resume: bool = False, stop_after: int | None = None,
          on_step: Callable[[dict[str, Any]], None] | None = None) -> TrainResult:
    """Train (or, with ``resume``, continue training) a SCAN model; write the run folder.

    config: the model; settings: how to train; source: training samples; run_dir: the run folder.
    val_source: validated after every epoch (rank 0). resume: continue from ``run_dir/checkpoint.pt``
    (its model config and fixed settings must match). stop_after: stop once this global step is
    done, after writing a checkpoint (an interruption, for tests and time-boxed jobs). on_step: called
    on rank 0 with each metrics record. Runs distributed when a process group is initialised
    (``init_distributed``).
    """
    run_dir = Path(run_dir)
    info = _dist_info()
    device = _train_device(settings, info)
    num_samples = len(source)
    epoch_steps = steps_per_epoch(num_samples, settings.batch_size, info.world_size)
    total = scheduled_steps(num_samples, settings, info.world_size)
    model, optimizer, scheduler = _build(config, settings, device, total)
    run = _Run(config=config, settings=settings, info=info, device=device, model=model, net=model,
               optimizer=optimizer, scheduler=scheduler, run_dir=run_dir, num_samples=num_samples,
               epoch_steps=epoch_steps, total_steps=total, on_step=on_step)
    if resume:
        _resume(run)
    else:
        _start(run, source, val_source)
    run.net = _distributed_net(model, info, device)
    run.metrics_file = open(run_dir / METRICS_NAME, "a") if info.is_main else None
    try:
        _loop(run, source, val_source, stop_after)
    finally:
        if run.metrics_file is not None:
            run.metrics_file.close()
    if info.distributed:
        # DDP syncs buffers at the start of a forward, so after the last step each rank still holds
        # its own last BatchNorm statistics; give every rank rank 0's (those in the checkpoint).
        for buf in model.buffers():
            dist.broadcast(buf, 0)
    return TrainResult(step=run.step, epoch=run.step // epoch_steps, total_steps=total, last=run.last,
                       run_dir=run_dir, model=model)
