"""The one model configuration: a frozen dataclass shared by pre-processing, model, export and runtime.

It lives in ``scan.runtime`` (numpy only) because the runtime rebuilds it from an exported model's
metadata; ``scan.ScanConfig`` is the same class.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

from .labels import KITTI_THING_IDS, NUM_KITTI_CLASSES


#: Most cells the padded s-voxel grid may have: voxel keys times a training batch must fit int64.
MAX_GRID_CELLS = 2 ** 48
#: Largest instance id, and so the largest top K: the official SemanticKITTI evaluator reads ids below
#: 32768 (16 bits in a .label, the sign bit kept clear).
MAX_INSTANCE_ID = 32767
#: Budgets of the dense tables whose size the configuration alone sets, so that no model file can
#: ask a scan for more memory than these: the BEV grid of the centroid NMS (float32 and int64 per
#: cell: 192 MB at this bound; the paper's is 120 x 120 = 14,400 cells), one x-line of the padded
#: s-voxel grid, the unit of the neighbour lookup's windows (int32 per cell, three lines at least:
#: 48 MB; the paper's is 482 x 47 = 22,654 cells), and the NMS window (passes over the BEV grid).
MAX_BEV_CELLS = 1 << 24
MAX_GRID_LINE_CELLS = 1 << 22
MAX_NMS_KERNEL = 31

#: Another spelling of ``ScanConfig.intensity_unit`` that saved configs may use (read as it, never written).
_OLD_INTENSITY_UNIT = "intensity_scale"
#: Field checks by kind: (positive ints), (ints >= 0), (positive finite floats).
_POSITIVE_INTS = ("channels", "point_in_features", "ssc_per_block", "attn_heads", "attn_dim_head", "attn_depth",
                  "attn_nb_features", "attn_ff_mult", "attn_redraw_interval", "bev_ssc_layers", "num_classes",
                  "top_k", "nms_kernel", "max_points_per_voxel", "min_instance_points")
_NONNEGATIVE_INTS = ("mss_ssc_layers", "small_instance_points")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def check_top_k(k: Any) -> int:
    """``k`` as an int when it is an integer in 0..MAX_INSTANCE_ID (0: no centroid); ValueError otherwise.

    The one bound on a top K, whether it is a configuration's (which must also be >= 1) or overrides one.
    """
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 0:
        raise ValueError(f"top_k must be an integer >= 0, got {k!r}")
    if k > MAX_INSTANCE_ID:
        raise ValueError(f"top_k must be at most {MAX_INSTANCE_ID} (instance ids must stay below 32768 for the "
                         f"SemanticKITTI evaluator), got {k}")
    return int(k)


def _check_fields(c: "ScanConfig") -> None:
    """Type and range of every field; ValueError starting with the field's name."""
    for name in ("range_min", "range_max", "voxel_size"):
        v = getattr(c, name)
        if not isinstance(v, tuple) or len(v) != 3 or not all(_is_number(x) for x in v):
            raise ValueError(f"{name} must be three finite numbers (x, y, z metres), got {v!r}")
    if not all(x > 0 for x in c.voxel_size):
        raise ValueError(f"voxel_size must be positive on every axis, got {list(c.voxel_size)}")
    if not isinstance(c.block_scales, tuple) or not all(_is_int(x) and x >= 1 for x in c.block_scales):
        raise ValueError(f"block_scales must be positive integers, got {c.block_scales!r}")
    for name in _POSITIVE_INTS + _NONNEGATIVE_INTS:
        v = getattr(c, name)
        lo = 0 if name in _NONNEGATIVE_INTS else 1
        if not _is_int(v) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    if c.point_in_features != 7:
        raise ValueError(f"point_in_features must be 7 (x, y, z, intensity, offset in the voxel), "
                         f"got {c.point_in_features}")
    check_top_k(c.top_k)
    if not _is_number(c.intensity_unit):
        raise ValueError(f"intensity_unit must be a positive finite number, got {c.intensity_unit!r}")
    if not _is_number(c.score_threshold) or not 0.0 <= c.score_threshold < 1.0:
        raise ValueError(f"score_threshold must be a number in [0, 1), got {c.score_threshold!r}")
    if not _is_number(c.instance_min_score) or not 0.0 <= c.instance_min_score <= 1.0:
        raise ValueError(f"instance_min_score must be a number in [0, 1], got {c.instance_min_score!r}")
    if not _is_number(c.small_instance_min_score) or not 0.0 <= c.small_instance_min_score <= 1.0:
        raise ValueError(f"small_instance_min_score must be a number in [0, 1], got {c.small_instance_min_score!r}")
    if not _is_number(c.instance_join_radius) or c.instance_join_radius < 0:
        raise ValueError(f"instance_join_radius must be a finite number >= 0 (metres), got {c.instance_join_radius!r}")
    if not _is_number(c.out_of_range_radius) or c.out_of_range_radius < 0:
        raise ValueError(f"out_of_range_radius must be a finite number >= 0 (metres), got {c.out_of_range_radius!r}")
    if not isinstance(c.use_intensity, bool):
        raise ValueError(f"use_intensity must be true or false, got {c.use_intensity!r}")
    if not isinstance(c.thing_classes, tuple) or not all(_is_int(x) for x in c.thing_classes):
        raise ValueError(f"thing_classes must be integers, got {c.thing_classes!r}")


def _check_dense_budgets(c: "ScanConfig") -> None:
    """ValueError naming the fields when the configuration's dense tables exceed their budgets."""
    if c.nms_kernel > MAX_NMS_KERNEL:
        raise ValueError(f"nms_kernel must be at most {MAX_NMS_KERNEL}, got {c.nms_kernel}")
    w, h = c.bev_shape
    what = (f"range_min {list(c.range_min)}, range_max {list(c.range_max)}, voxel_size {list(c.voxel_size)} and "
            f"block_scales {list(c.block_scales)}")
    if w * h > MAX_BEV_CELLS:
        raise ValueError(f"voxel_size and the range make a BEV grid of {w:,} x {h:,} = {w * h:,} cells, more than "
                         f"the {MAX_BEV_CELLS:,} post-processing allows (the paper's: 120 x 120); {what}")
    gx, gy, gz = c.grid_shape(1)
    line = (gy + 2) * (gz + 2)
    if line > MAX_GRID_LINE_CELLS:
        raise ValueError(f"voxel_size and the range make s-voxel grid lines of {gy + 2:,} x {gz + 2:,} = {line:,} "
                         f"cells, more than the {MAX_GRID_LINE_CELLS:,} the neighbour lookup allows (the paper's: "
                         f"482 x 47); {what}")


@dataclass(frozen=True)
class ScanConfig:
    """Settings of the SCAN network, its voxel grids and its post-processing.

    The defaults are the paper's (AAAI 2022, "Implementation Details"); ``ScanConfig.small()`` is a
    narrower preset for CPU training and tests.
    """

    #: Voxelisation space, metres: x, y in [-48, 48], z in [-3, 1.5].
    range_min: tuple[float, float, float] = (-48.0, -48.0, -3.0)
    range_max: tuple[float, float, float] = (48.0, 48.0, 1.5)
    #: Base voxel size s, metres.
    voxel_size: tuple[float, float, float] = (0.2, 0.2, 0.1)
    #: Scale of each block b1..b4 in units of s (paper: s, 2s, 4s, 4s).
    block_scales: tuple[int, int, int, int] = (1, 2, 4, 4)
    #: Feature channels C of every block.
    channels: int = 64
    #: Input features per point: x, y, z, intensity (normalised) and the offset to its s-voxel centre.
    point_in_features: int = 7
    #: The unit of the model's intensity: the factor on the stored intensity before it is clipped to
    #: [0, 1]: 1 for SemanticKITTI (stored in [0, 1]), 1/255 for nuScenes (stored as 0..255). Part of
    #: the model, so a runtime fed raw sensor values needs no dataset-specific code. (A user's rescale
    #: of a sensor's values is ``Predictor(intensity_scale=)`` / ``--intensity-scale``, applied first.)
    intensity_unit: float = 1.0
    #: False for an intensity-free model: pre-processing feeds it a constant 0 in place of every
    #: point's intensity, in training and in the runtime alike, so it works with any sensor whatever
    #: its intensity means.
    use_intensity: bool = True
    #: Submanifold 3x3x3 layers per block. The paper says "SSC layers"; two is the usual choice.
    ssc_per_block: int = 2
    #: Attention (GKA / FAVOR+): 8 heads x 16 channels, depth 2, non-causal.
    attn_heads: int = 8
    attn_dim_head: int = 16
    attn_depth: int = 2
    #: Random features per head; performer-pytorch's default is dim_head * ln(dim_head) ≈ 44.
    attn_nb_features: int = 44
    #: Feed-forward expansion in each attention layer (performer-pytorch default 4).
    attn_ff_mult: int = 4
    #: In training, orthogonal random features are redrawn every this many forward passes.
    attn_redraw_interval: int = 1000
    #: Submanifold 3x3 layers of the BEV sparse centroid head before its 1x1 output.
    bev_ssc_layers: int = 2
    #: Submanifold layers of each multi-scale sparse supervision head (training only).
    mss_ssc_layers: int = 1
    #: Semantic classes predicted (SemanticKITTI: 19; nuScenes: 16; ``labels.class_fields``).
    num_classes: int = NUM_KITTI_CLASSES
    #: Learning ids (1-based) that are things.
    thing_classes: tuple[int, ...] = KITTI_THING_IDS
    #: Post-processing defaults (paper: top K = 100, threshold 0.1).
    top_k: int = 100
    score_threshold: float = 0.1
    nms_kernel: int = 3
    #: Instances with fewer points than this, or a centroid score below ``instance_min_score``, are
    #: dropped after grouping (and small ones with a low score, below); their points join the nearest
    #: kept instance of their class within ``instance_join_radius`` metres, else get instance 0
    #: (``runtime/cleanup.py``).
    min_instance_points: int = 10
    instance_min_score: float = 0.3
    instance_join_radius: float = 2.0
    #: An instance with fewer points than this is kept only with a score of at least
    #: ``small_instance_min_score`` (a far car of 15 points is found with a high score, a phantom
    #: of 15 points with a low one: docs/runtime.md has the measurement). 0 points: no such rule.
    small_instance_points: int = 40
    small_instance_min_score: float = 0.5
    #: A point outside the voxel range takes the class of its nearest in-range point when that is
    #: at most this many metres away (instance 0); farther ones keep class 0.
    out_of_range_radius: float = 1.0
    #: Points that may pool into one s-voxel. Max-pooling tables are padded to powers of two up to this;
    #: a real sensor puts at most a few hundred points into 0.2 x 0.2 x 0.1 m, so this never binds on
    #: real scans, and it bounds the work an adversarial file can ask for.
    max_points_per_voxel: int = 1024

    def __post_init__(self) -> None:
        _check_fields(self)
        if self.channels < 4 or self.channels % 2:
            raise ValueError("channels must be an even number >= 4")
        if len(self.block_scales) != 4 or self.block_scales[0] != 1:
            raise ValueError("block_scales must be four scales starting at 1")
        for a, b in zip(self.block_scales, self.block_scales[1:]):
            if b not in (a, 2 * a):
                raise ValueError("each block scale must equal or double the previous one")
        if self.block_scales[2] != self.block_scales[3]:
            raise ValueError("blocks b3 and b4 share one scale (the attention aligns b2 to it)")
        if any(mx <= mn for mn, mx in zip(self.range_min, self.range_max)):
            raise ValueError("range_max must exceed range_min on every axis")
        if self.nms_kernel < 1 or self.nms_kernel % 2 == 0:
            raise ValueError("nms_kernel must be an odd number >= 1")
        if not self.intensity_unit > 0:
            raise ValueError("intensity_unit must be positive")
        if self.max_points_per_voxel < 1 or self.max_points_per_voxel & (self.max_points_per_voxel - 1):
            raise ValueError("max_points_per_voxel must be a power of two")
        bad = [c for c in self.thing_classes if not 1 <= c <= self.num_classes]
        if bad or len(set(self.thing_classes)) != len(self.thing_classes):
            raise ValueError(f"thing_classes must be distinct learning ids in 1..num_classes={self.num_classes}, "
                             f"got {list(self.thing_classes)}")
        cells = 1
        for g in self.grid_shape(1):
            cells *= g + 2
        if cells > MAX_GRID_CELLS:
            raise ValueError(f"voxel_size {list(self.voxel_size)} over the range makes a grid of {cells:.3g} cells, "
                             f"more than {MAX_GRID_CELLS:.3g} (voxel hash keys must fit int64)")
        _check_dense_budgets(self)

    # ----- derived geometry -------------------------------------------------------------------
    @property
    def scales(self) -> tuple[int, ...]:
        """Distinct voxel scales used by the backbone, in units of s (paper: 1, 2, 4)."""
        return tuple(sorted(set(self.block_scales)))

    @property
    def attn_inner(self) -> int:
        """Attention inner width, heads x dim_head (paper: 128)."""
        return self.attn_heads * self.attn_dim_head

    def grid_shape(self, scale: int) -> tuple[int, int, int]:
        """Voxel grid size (x, y, z) at ``scale`` times s; the last cell may overhang the range."""
        return tuple(
            int(math.ceil(round((mx - mn) / (vs * scale), 6)))
            for mn, mx, vs in zip(self.range_min, self.range_max, self.voxel_size)
        )  # type: ignore[return-value]

    @property
    def bev_scale(self) -> int:
        """BEV grid scale in units of s: that of the attention (b4)."""
        return self.block_scales[3]

    @property
    def bev_shape(self) -> tuple[int, int]:
        """BEV grid (w, h) (paper: 120 x 120)."""
        g = self.grid_shape(self.bev_scale)
        return g[0], g[1]

    @property
    def bev_cell(self) -> tuple[float, float]:
        """BEV cell size in metres (paper: 0.8 x 0.8)."""
        return self.voxel_size[0] * self.bev_scale, self.voxel_size[1] * self.bev_scale

    # ----- presets and (de)serialisation ------------------------------------------------------
    @classmethod
    def paper(cls) -> "ScanConfig":
        """The paper's configuration (C = 64, 8 x 16 attention, depth 2)."""
        return cls()

    @classmethod
    def small(cls) -> "ScanConfig":
        """A narrower preset for CPU training and fast tests (C = 32, 4 x 8 attention, depth 1)."""
        return cls(channels=32, attn_heads=4, attn_dim_head=8, attn_depth=1, attn_nb_features=16,
                   attn_ff_mult=2, ssc_per_block=1, bev_ssc_layers=1)

    @classmethod
    def preset(cls, name: str) -> "ScanConfig":
        """``"paper"`` or ``"small"``."""
        if name == "paper":
            return cls.paper()
        if name == "small":
            return cls.small()
        raise ValueError(f"unknown config preset {name!r} (use 'paper' or 'small')")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ScanConfig":
        """Inverse of ``to_dict``. Unknown keys are an error naming them.

        A saved config may give ``intensity_unit`` as ``intensity_scale`` (the bundled
        ``scan_default.pt`` does; the name now means the user's rescale): it is read as ``intensity_unit``.
        """
        if not isinstance(d, dict):
            raise ValueError(f"a ScanConfig is a JSON object of fields, got {type(d).__name__}")
        if _OLD_INTENSITY_UNIT in d:
            if "intensity_unit" in d:
                raise ValueError(f"a ScanConfig gives both intensity_unit and its other spelling {_OLD_INTENSITY_UNIT}")
            d = {("intensity_unit" if k == _OLD_INTENSITY_UNIT else k): v for k, v in d.items()}
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"unknown ScanConfig fields: {unknown}")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        return cls(**kw)

    def replace(self, **changes: Any) -> "ScanConfig":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


__all__ = ["ScanConfig"]
