"""Training data: sample sources, augmentation, epoch sharding and batches.

Sources give ``Sample``s (points, learning ids, instance keys) by index:

* ``KittiSource``: a SemanticKITTI tree (real, or written by ``scan-synth``), via
  ``scan.runtime.dataset.kitti_frames``.
* ``NuScenesSource``: nuScenes panoptic samples listed in a text file (format in its docstring),
  read with ``scan.runtime.dataset.read_nuscenes_sample``; learning ids are the challenge ids 1..16
  directly (train with ``num_classes=16``, ``thing_classes=1..10``).
* ``MemorySource``: samples held in memory (tests, notebooks).

A batch is several scans concatenated and pre-processed together with ``batch=`` scan indices
(``scan.runtime.preprocess``), so the voxels of different scans never meet; its targets come from
``scan.targets.build_targets``.

Determinism. The augmentation of a sample is drawn from ``np.random.default_rng((seed, epoch,
index))``, and the order of an epoch from ``(seed, epoch)``: a batch depends only on (seed, epoch,
its position in the epoch), not on the process, rank, number of loader workers or on where a run
was resumed, which is what makes resuming exact.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from scan.runtime.config import ScanConfig
from scan.runtime.dataset import kitti_frames, read_nuscenes_sample
from scan.runtime.io import ScanFileError, ScanFileNotFoundError, read_bin, read_label
from scan.runtime.preprocess import Prepared, preprocess
from scan.targets import HEATMAP_SIGMA_CELLS, Targets, build_targets, instance_keys_kitti

logger = logging.getLogger(__name__)

__all__ = [
    "Sample",
    "SampleSource",
    "KittiSource",
    "NuScenesSource",
    "MemorySource",
    "Augmentation",
    "random_augmentation",
    "apply_augmentation",
    "SensorRandomisation",
    "random_sensor_randomisation",
    "apply_sensor_randomisation",
    "Batch",
    "make_batch",
    "epoch_batches",
    "steps_per_epoch",
    "BatchDataset",
    "feeds_and_targets_to_torch",
    "targets_to_torch",
    "NUSCENES_INTENSITY_UNIT",
]

#: nuScenes stores intensity as 0..255; the model's ``intensity_unit`` maps it to [0, 1] (in
#: pre-processing, so the runtime applies the same factor to raw sensor values).
NUSCENES_INTENSITY_UNIT = 1.0 / 255.0


@dataclass(frozen=True)
class Sample:
    """One labelled scan.

    points: float32[N, 4] (x, y, z metres, intensity in [0, 1]).
    semantic: int64[N], learning ids 0..C (0 = ignored).
    instance: int64[N], instance key (equal for the points of one object of the scan), -1 for none.
    name: where it came from (for messages).
    """

    points: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    name: str


class SampleSource(Protocol):
    """A finite, indexable set of samples."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...

    def describe(self) -> dict[str, Any]:
        """JSON-able description written into the run's ``config.json``."""
        ...


class KittiSource:
    """The frames of a SemanticKITTI split (or explicit sequences), with labels.

    root: a SemanticKITTI root (see ``scan.runtime.dataset``); split: ``train`` / ``valid`` /
    ``test``, or ``sequences`` instead. Every frame must have a label file.
    """

    def __init__(self, root: str | os.PathLike[str], split: str | None = None, *,
                 sequences: Sequence[str] | None = None, limit: int | None = None) -> None:
        self.root = Path(root)
        self.split = split
        self.frames = kitti_frames(root, split, sequences=sequences, require_labels=True)
        self.limit = limit
        if limit is not None:
            self.frames = self.frames[: int(limit)]

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Sample:
        f = self.frames[index]
        points = read_bin(f.scan_path)
        if f.label_path is None:  # kitti_frames(require_labels=True) should not let this happen
            raise ScanFileNotFoundError(f"{f.scan_path}: no label file for this scan (needed for training)")
        labels = read_label(f.label_path, num_points=points.shape[0])
        semantic, key = instance_keys_kitti(labels)
        return Sample(points, semantic, key, f"{f.sequence}/{f.frame}")

    def describe(self) -> dict[str, Any]:
        return {"dataset": "semantickitti", "root": str(self.root), "split": self.split,
                "frames": len(self.frames), "limit": self.limit}


class NuScenesSource:
    """nuScenes panoptic samples listed in a text file.

    List file format: one sample per line, ``PCD_PATH PANOPTIC_PATH`` separated by whitespace (the
    lidar ``.pcd.bin`` and its ``*_panoptic.npz``); relative paths are relative to the list file's
    folder; blank lines and lines starting with ``#`` are skipped. For example::

        # nuScenes v1.0-trainval, panoptic, train
        samples/LIDAR_TOP/n008-…__LIDAR_TOP__1533151603547590.pcd.bin panoptic/v1.0-trainval/3b4f…_panoptic.npz

    Semantic ids are the challenge ids 0..16; the instance key is ``semantic << 16 | instance`` (the
    devkit numbers instances with one counter per scene, so this only keeps the SemanticKITTI form),
    -1 for instance 0. Intensity stays 0..255 as stored: the nuScenes model config has
    ``intensity_unit = 1/255`` and pre-processing applies it.
    """

    def __init__(self, list_file: str | os.PathLike[str], *, limit: int | None = None) -> None:
        self.list_file = Path(list_file)
        if not self.list_file.is_file():
            raise ScanFileNotFoundError(f"{self.list_file}: no such nuScenes list file")
        base = self.list_file.parent
        self.pairs: list[tuple[Path, Path]] = []
        for lineno, line in enumerate(self.list_file.read_text().splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != 2:
                raise ScanFileError(f"{self.list_file}:{lineno}: expected 'PCD_PATH PANOPTIC_PATH', "
                                    f"got {len(parts)} fields")
            self.pairs.append((base / parts[0], base / parts[1]))
        if not self.pairs:
            raise ScanFileError(f"{self.list_file}: lists no samples")
        self.limit = limit
        if limit is not None:
            self.pairs = self.pairs[: int(limit)]

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> Sample:
        pcd, pan = self.pairs[index]
        points, semantic, instance = read_nuscenes_sample(pcd, pan)
        key = np.where(instance > 0, (semantic << 16) | instance, -1)
        return Sample(points, semantic, key, pcd.name)

    def describe(self) -> dict[str, Any]:
        return {"dataset": "nuscenes", "list": str(self.list_file), "samples": len(self.pairs),
                "limit": self.limit}


class MemorySource:
    """Samples held in memory."""

    def __init__(self, samples: Sequence[Sample], name: str = "memory") -> None:
        self.samples = list(samples)
        self.name = name

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Sample:
        return self.samples[index]

    def describe(self) -> dict[str, Any]:
        return {"dataset": self.name, "samples": len(self.samples)}


# --------------------------------------------------------------------------------------------
# Augmentation
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Augmentation:
    """A global transform of a scan's (x, y), applied in this order.

    angle: rotation about z, radians (counter-clockwise, 0 = none).
    flip_x: mirror along the x axis (x → -x); flip_y: y → -y; flip_xy: mirror along both, (x, y) →
    (-x, -y), the "x+y" flip of the Panoptic-PolarNet / Cylinder3D augmentation code that the
    paper's list (x, y and x+y) follows.
    """

    angle: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    flip_xy: bool = False

    def matrix(self) -> np.ndarray:
        """The 2 x 2 linear map of (x, y), float64."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        m = np.array([[c, -s], [s, c]], np.float64)
        d = np.diag([-1.0 if self.flip_x != self.flip_xy else 1.0,
                     -1.0 if self.flip_y != self.flip_xy else 1.0])
        return d @ m


def random_augmentation(rng: np.random.Generator, p: float = 0.5) -> Augmentation:
    """The paper's augmentation: rotation about z in [-π, π], flips along x, y and x+y, each with probability p."""
    rotate, fx, fy, fxy = (rng.random(4) < p).tolist()
    angle = float(rng.uniform(-math.pi, math.pi))
    return Augmentation(angle if rotate else 0.0, bool(fx), bool(fy), bool(fxy))


def apply_augmentation(points: np.ndarray, aug: Augmentation) -> np.ndarray:
    """points float32[N, >=2] → a transformed copy (x, y changed, other columns and the order kept)."""
    out = np.array(points, dtype=np.float32, copy=True)
    xy = points[:, :2].astype(np.float64) @ aug.matrix().T
    out[:, :2] = xy.astype(np.float32)
    return out


# --------------------------------------------------------------------------------------------
# Domain randomisation (sim-to-real)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorRandomisation:
    """A random change of the sensor a scan seems to come from, applied in this order.

    Intensity: ``zero_intensity`` replaces every intensity by 0 (a sensor whose intensity means
    nothing to the model); otherwise i -> clip(gain * i ** gamma + N(0, noise)), and a fraction
    ``intensity_dropout`` of the points report 0. Points: a fraction ``point_dropout`` is removed,
    then ``thinning`` removes a point at range r (m, horizontal) with probability
    thinning * min(r / 50, 1). Pose: the scan is tilted by ``tilt`` (radians about x, then y:
    roll, pitch) about the sensor and shifted by ``dz`` metres in z (another mounting height).
    """

    zero_intensity: bool = False
    intensity_gain: float = 1.0
    intensity_gamma: float = 1.0
    intensity_noise: float = 0.0
    intensity_dropout: float = 0.0
    point_dropout: float = 0.0
    thinning: float = 0.0
    tilt: tuple[float, float] = (0.0, 0.0)
    dz: float = 0.0


def random_sensor_randomisation(rng: np.random.Generator) -> SensorRandomisation:
    """A draw of the training-time domain randomisation (ranges chosen to cover real HDL-64E scans
    and the synthetic sensor's errors; see ``docs/synthetic-data.md``)."""
    u = rng.random(8)
    return SensorRandomisation(
        zero_intensity=bool(u[0] < 0.2),
        intensity_gain=float(np.exp(rng.uniform(-0.4, 0.4))) if u[1] < 0.8 else 1.0,
        intensity_gamma=float(np.exp(rng.uniform(-0.35, 0.35))) if u[2] < 0.6 else 1.0,
        intensity_noise=float(rng.uniform(0.0, 0.05)) if u[3] < 0.5 else 0.0,
        intensity_dropout=float(rng.uniform(0.0, 0.15)) if u[4] < 0.5 else 0.0,
        point_dropout=float(rng.uniform(0.0, 0.2)) if u[5] < 0.5 else 0.0,
        thinning=float(rng.uniform(0.0, 0.5)) if u[6] < 0.4 else 0.0,
        tilt=(float(rng.normal(0.0, math.radians(1.0))), float(rng.normal(0.0, math.radians(1.0))))
        if u[7] < 0.5 else (0.0, 0.0),
        dz=float(rng.uniform(-0.15, 0.15)) if u[7] < 0.5 else 0.0,
    )


def apply_sensor_randomisation(sample: Sample, r: SensorRandomisation, rng: np.random.Generator,
                               unit: float = 1.0) -> Sample:
    """The randomised copy of ``sample``: labels stay aligned with the points that are kept.

    rng draws the per-point choices (noise, dropout); the same generator state gives the same result.
    unit: the model's ``intensity_unit`` (1/255 for nuScenes' raw 0..255): the intensity is
    randomised in the model's [0, 1] units and stored back in the file's.
    """
    p = np.array(sample.points[:, :4], dtype=np.float32, copy=True)
    n = p.shape[0]
    if r.zero_intensity:
        p[:, 3] = 0.0
    else:
        i = np.clip(p[:, 3].astype(np.float64) * unit, 0.0, None) ** r.intensity_gamma * r.intensity_gain
        if r.intensity_noise > 0:
            i = i + rng.normal(0.0, r.intensity_noise, n)
        if r.intensity_dropout > 0:
            i = np.where(rng.random(n) < r.intensity_dropout, 0.0, i)
        p[:, 3] = (np.clip(i, 0.0, 1.0) / unit).astype(np.float32)
    keep = np.ones(n, dtype=bool)
    if r.point_dropout > 0:
        keep &= rng.random(n) >= r.point_dropout
    if r.thinning > 0:
        rr = np.hypot(p[:, 0], p[:, 1])
        keep &= rng.random(n) >= r.thinning * np.minimum(rr / 50.0, 1.0)
    if r.tilt != (0.0, 0.0) or r.dz != 0.0:
        (cr, sr), (cp, sp) = (math.cos(r.tilt[0]), math.sin(r.tilt[0])), (math.cos(r.tilt[1]), math.sin(r.tilt[1]))
        rot = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        xyz = p[:, :3].astype(np.float64) @ rot.T
        xyz[:, 2] += r.dz
        p[:, :3] = xyz.astype(np.float32)
    return Sample(p[keep], sample.semantic[keep], sample.instance[keep], sample.name)


# --------------------------------------------------------------------------------------------
# Batches
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Batch:
    """Several scans pre-processed together: the graph feeds, the targets and where they came from."""

    prepared: Prepared
    targets: Targets
    names: tuple[str, ...]
    num_input_points: int


def make_batch(samples: Sequence[Sample], config: ScanConfig, *,
               sigma: float = HEATMAP_SIGMA_CELLS) -> Batch:
    """Concatenate scans (batch index = position), pre-process them together and build the targets."""
    if not samples:
        raise ValueError("a batch needs at least one sample")
    for s in samples:
        n = s.points.shape[0]
        if s.semantic.shape != (n,) or s.instance.shape != (n,):
            raise ValueError(f"{s.name}: {n} points but {s.semantic.shape[0]} semantic and "
                             f"{s.instance.shape[0]} instance labels")
    points = np.concatenate([s.points[:, :4] for s in samples]).astype(np.float32, copy=False)
    batch = np.concatenate([np.full(s.points.shape[0], i, np.int64) for i, s in enumerate(samples)])
    prepared = preprocess(points, config, batch=batch)
    targets = build_targets(np.concatenate([s.semantic for s in samples]),
                            np.concatenate([s.instance for s in samples]), prepared, config, sigma=sigma)
    return Batch(prepared, targets, tuple(s.name for s in samples), int(points.shape[0]))


def epoch_batches(num_samples: int, *, epoch: int, seed: int, batch_size: int, rank: int = 0,
                  world_size: int = 1, shuffle: bool = True) -> list[list[int]]:
    """The batches (lists of sample indices) of one rank in one epoch.

    As ``DistributedSampler``: the epoch's permutation (from ``(seed, epoch)``; identity without
    shuffle) is padded by wrapping around to a multiple of ``world_size``, rank r takes every
    ``world_size``-th index from r, and its share is cut into batches of ``batch_size`` (the last one
    may be smaller). Every rank gets the same number of batches.
    """
    if num_samples < 1:
        raise ValueError("no samples to train on")
    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} outside 0..{world_size - 1}")
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    if shuffle:
        order = np.random.default_rng((seed, epoch)).permutation(num_samples)
    else:
        order = np.arange(num_samples)
    per_rank = math.ceil(num_samples / world_size)
    padded = np.resize(order, per_rank * world_size)  # np.resize repeats from the start
    mine = padded[rank::world_size].tolist()
    return [mine[i:i + batch_size] for i in range(0, len(mine), batch_size)]


def steps_per_epoch(num_samples: int, batch_size: int, world_size: int = 1) -> int:
    """Optimiser steps in one epoch (batches per rank)."""
    return math.ceil(math.ceil(num_samples / world_size) / batch_size)


class BatchDataset(torch.utils.data.Dataset):
    """The batches of one epoch on one rank, built on demand (a ``DataLoader`` with ``batch_size=None``).

    Item j is ``make_batch`` of the j-th batch of ``epoch_batches``, each sample augmented with its
    own (seed, epoch, index) generator when ``augment`` is on (rotation and flips), and its sensor
    randomised (``random_sensor_randomisation``) when ``randomise`` is on.
    """

    def __init__(self, source: SampleSource, batches: list[list[int]], config: ScanConfig, *,
                 epoch: int, seed: int, augment: bool, sigma: float = HEATMAP_SIGMA_CELLS,
                 randomise: bool = False) -> None:
        self.source, self.batches, self.config = source, batches, config
        self.epoch, self.seed, self.augment, self.sigma = epoch, seed, augment, sigma
        self.randomise = randomise

    def __len__(self) -> int:
        return len(self.batches)

    def sample(self, index: int) -> Sample:
        """Sample ``index`` of the source, augmented for this epoch."""
        s = self.source[index]
        if self.randomise:
            rng = np.random.default_rng((self.seed, self.epoch, index, 1))
            s = apply_sensor_randomisation(s, random_sensor_randomisation(rng), rng, self.config.intensity_unit)
        if not self.augment:
            return s
        aug = random_augmentation(np.random.default_rng((self.seed, self.epoch, index)))
        return Sample(apply_augmentation(s.points, aug), s.semantic, s.instance, s.name)

    def __getitem__(self, j: int) -> Batch:
        return make_batch([self.sample(i) for i in self.batches[j]], self.config, sigma=self.sigma)


def targets_to_torch(targets: Targets, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """The targets as the tensors ``scan.losses.scan_losses`` reads."""
    t = {
        "semantic": torch.from_numpy(targets.semantic),
        "offsets": torch.from_numpy(targets.offsets),
        "offset_mask": torch.from_numpy(targets.offset_mask),
        "heatmap": torch.from_numpy(targets.heatmap),
    }
    for i, (soft, mask) in enumerate(zip(targets.voxel_soft, targets.voxel_mask)):
        t[f"voxel_soft_{i}"] = torch.from_numpy(soft)
        t[f"voxel_mask_{i}"] = torch.from_numpy(mask)
    return {k: v.to(device) for k, v in t.items()}


def feeds_and_targets_to_torch(batch: Batch, device: torch.device | str = "cpu"
                               ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Graph feeds (plus ``attn_batch`` for several scans) and targets as tensors on ``device``."""
    feeds = {k: torch.from_numpy(v).to(device) for k, v in batch.prepared.feeds.items()}
    if len(batch.names) > 1:
        # Scan index of each attention-scale voxel: keeps the global attention within each scan
        # (a training-only model input, not part of the graph contract).
        feeds["attn_batch"] = torch.from_numpy(
            np.ascontiguousarray(batch.prepared.voxel_coords[-1][:, 0])).to(device)
    return feeds, targets_to_torch(batch.targets, device)
