"""How to train: ``TrainSettings``, the one table of the training settings (torch-free).

Each field carries its default, its type and, for those ``scan-train`` sets, its option's help in
the field's metadata; ``scan.train_cli`` builds its options from these fields, so a setting has one
name (the option is the field's name, ``heatmap_sigma`` -> ``--heatmap-sigma``) and one default.
Runs store ``TrainSettings.to_dict()`` in their ``config.json``, under the same names.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, Field, asdict, dataclass, field, fields
from typing import Any

from scan.targets import HEATMAP_SIGMA_CELLS

__all__ = ["TrainSettings", "cli_fields"]


def _opt(default: Any, help: str, *, stored: bool = True, **click: Any) -> Any:
    """A field that ``scan-train`` sets. stored: a resumed run keeps its stored value unless the
    option is given (False: per invocation, such as threads). click: extra ``click.option`` keywords
    (``min``, ``choices``, ``path``, ``aliases``: hidden spellings)."""
    return field(default=default, metadata={"help": help, "stored": stored, **click})


@dataclass(frozen=True)
class TrainSettings:
    """How to train (the model itself is described by ``ScanConfig``).

    epochs: passes over the training set (paper: 40). batch_size: scans per step and rank (paper: 4).
    max_steps: cap on the optimiser steps; the one-cycle schedule spans min(epochs x steps per
    epoch, max_steps) steps. seed: model initialisation, data order and augmentation.
    lr: initial learning rate (paper: 0.003); lr_factor: the peak is lr x lr_factor (paper: tenfold),
    reached at pct_start of training (paper: epoch 16 of 40 = 0.4).
    heatmap_sigma: Gaussian σ of the centroid heatmap, BEV cells. augment: rotation + flips.
    randomise: sensor domain randomisation (``scan.data.random_sensor_randomisation``: intensity
    scale, gamma, noise and dropout, point dropout, range thinning, tilt and height).
    init_weights: start from the model weights of this file (fine-tuning) instead of a random init.
    grad_clip: max global gradient norm, or None (the paper clips nothing).
    checkpoint_every: steps between checkpoints (also written after each epoch and at the end).
    log_every: steps between progress log lines. workers: data-loader processes (0 = in the
    training process). threads: torch intra-op threads (None: the cores divided by the ranks on this
    machine). device: "cpu" or "cuda". val_max_scans: validate on at most this many scans.
    """

    epochs: int = _opt(40, "Passes over the training scans.", min=1)
    batch_size: int = _opt(4, "Scans per step and process.", min=1)
    max_steps: int | None = _opt(None, "Cap on optimiser steps; the one-cycle schedule spans the capped run.", min=1)
    seed: int = _opt(0, "Seed of the initialisation, the data order and the augmentation.")
    lr: float = _opt(0.003, "Initial learning rate (peak: ten times it).")
    lr_factor: float = 10.0
    pct_start: float = 0.4
    heatmap_sigma: float = _opt(HEATMAP_SIGMA_CELLS, "Heatmap Gaussian sigma, BEV cells.", aliases=("--sigma",))
    augment: bool = _opt(True, "Rotation and flips.")
    randomise: bool = _opt(False, "Sensor domain randomisation for sim-to-real: intensity scale, gamma, noise and "
                                  "dropout (some scans without intensity), point dropout, range thinning, tilt, "
                                  "height.")
    init_weights: str | None = _opt(None, "Fine-tune: start from the model weights of this file (a weights file such "
                                          "as models/scan_default.pt, a training checkpoint or a bare state dict) "
                                          "instead of a random initialisation.", path=True)
    grad_clip: float | None = _opt(None, "Clip the gradient norm to this.")
    checkpoint_every: int = _opt(100, "Steps between checkpoints.", min=1)
    log_every: int = _opt(10, "Steps between progress lines.", stored=False, min=1)
    workers: int = _opt(0, "Data-loader processes.", stored=False, min=0)
    threads: int | None = _opt(None, "torch threads per process [default: cores / processes on this machine].",
                               stored=False, min=1)
    device: str = _opt("cpu", "Where to train (cuda: NCCL ranks).", stored=False, choices=("cpu", "cuda"))
    val_max_scans: int | None = _opt(None, "Validate on at most N scans.", min=1)

    def __post_init__(self) -> None:
        _check_setting_types(self)
        if not (math.isfinite(self.lr) and self.lr > 0 and math.isfinite(self.lr_factor) and self.lr_factor > 0):
            raise ValueError(f"lr and lr_factor must be positive finite numbers, got {self.lr!r}, {self.lr_factor!r}")
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, {self.batch_size}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if not 0.0 < self.pct_start < 1.0:
            raise ValueError(f"pct_start must lie in (0, 1), got {self.pct_start}")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda', got {self.device!r}")
        if self.checkpoint_every < 1 or self.log_every < 1:
            raise ValueError("checkpoint_every and log_every must be >= 1")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainSettings":
        """Inverse of ``to_dict``. Unknown keys are an error naming them (as ``ScanConfig.from_dict``);
        fields a file lacks (an older run) take their defaults."""
        if not isinstance(data, dict):
            raise ValueError(f"training settings are a JSON object of fields, got {type(data).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown TrainSettings fields: {unknown}")
        return cls(**data)


def field_type(f: Field) -> tuple[type, bool]:
    """(int, float, bool or str; whether None is allowed) of a TrainSettings field, from its annotation."""
    kinds = f.type.split(" | ")
    return {"int": int, "float": float, "bool": bool, "str": str}[kinds[0]], "None" in kinds[1:]


def _check_setting_types(settings: TrainSettings) -> None:
    """ValueError naming the first field whose value has the wrong type (ints for floats are fine)."""
    for f in fields(settings):
        kind, optional = field_type(f)
        v = getattr(settings, f.name)
        if v is None and optional:
            continue
        if kind is float:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        elif kind is int:
            ok = isinstance(v, int) and not isinstance(v, bool)
        else:
            ok = isinstance(v, kind)
        if not ok:
            want = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}[kind]
            raise ValueError(f"{f.name} must be {want}{' or null' if optional else ''}, got {v!r:.60}")


def cli_fields() -> list[Field]:
    """The fields ``scan-train`` has an option for, in order (those with a help text)."""
    return [f for f in fields(TrainSettings) if "help" in f.metadata and f.default is not MISSING]
