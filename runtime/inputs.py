"""Checks on every scan before the graph: no-return points, intensity range, memory budget.

Used by the ``Predictor``, so that every caller (``scan-infer``, an embedding stack) gets them.

* No-return points. Several drivers (Ouster, many PointCloud2 organised clouds) mark a direction
  without a return by a point at exactly (0, 0, 0). Those, like non-finite points, get label 0 and
  are not fed to the model (where they would all land in one voxel under the sensor).
* Intensity. The model's metadata says what intensity it was trained on (``metadata.InputSpec``);
  a scan with values outside that range would be clipped by pre-processing, e.g. an Ouster scan
  (photon counts 1..6000) read by a SemanticKITTI model (reflectance in [0, 1]) becomes intensity
  1.0 everywhere. Such a scan gets a warning naming it, its range and the way out (a scale, or
  ``intensity="none"``), or an ``InputRangeError`` in strict mode.
* Visibility. A scan with fewer than ``MIN_VISIBLE_SHARE`` of its points in the model's range
  (coordinates in millimetres, every intensity NaN, another frame) gets a warning naming it and
  the likely cause, or an ``OutOfViewError`` in strict mode.
* Budget. The graph's memory grows with the voxels (about 500 MB at peak for the real
  SemanticKITTI sample's 39,785 s-voxels, paper config). A scan over ``max_voxels`` s-voxels or
  ``max_points`` points is refused with ``ScanTooLargeError`` giving the counts, before the graph
  runs, instead of exhausting the machine.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from .cleanup import compiled_kernels
from .config import ScanConfig
from .metadata import InputSpec
from .preprocess import Prepared
from .voxel_hash import point_keys

logger = logging.getLogger(__name__)

__all__ = ["DEFAULT_MAX_VOXELS", "DEFAULT_MAX_POINTS", "NONE_INTENSITY", "MIN_VISIBLE_SHARE", "InputRangeError",
           "OutOfViewError", "ScanTooLargeError", "GraphRunError", "InputWarning", "IntensityPolicy", "no_return_mask",
           "prepare_points", "visibility_problem", "warning_summary", "count_voxels", "precheck_budget",
           "check_budget", "check_points_budget", "graph_error"]

#: Default budget of s-voxels per scan: 6x the real SemanticKITTI sample (39,785), above what a
#: single sweep of a 128-beam sensor gives at 0.2 x 0.2 x 0.1 m.
DEFAULT_MAX_VOXELS = 250_000
#: Default budget of points per scan (a 128-beam sensor's dual-return sweep is about 520,000).
DEFAULT_MAX_POINTS = 2_000_000
#: The constant intensity fed with ``intensity="none"``, in the model's [0, 1] units: the mean
#: reflectance of real SemanticKITTI / KITTI-360 scans (0.26-0.30 on the shared samples).
NONE_INTENSITY = 0.28


class InputRangeError(ValueError):
    """A scan whose intensities lie outside the model's declared range (strict mode)."""


class OutOfViewError(InputRangeError):
    """A scan the model cannot see: (nearly) no point inside its range (strict mode)."""


class InputWarning(str):
    """The message of an input check (names the scan); ``kind`` is "intensity", "unseen" or "ground"."""

    kind: str = "intensity"

    def __new__(cls, text: str, kind: str = "intensity") -> "InputWarning":
        obj = super().__new__(cls, text)
        obj.kind = kind
        return obj

    def __reduce__(self):  # keeps the kind across the pipe to a worker's parent
        return (InputWarning, (str(self), self.kind))


#: Below this share of its points in the model's range a scan counts as one the model cannot see.
#: Measured in the paper config's range: the real SemanticKITTI scan 94.5 %, the ten KITTI-360 scans
#: 98-99 %, a nuScenes sweep 87 %, an Ouster OS1-64 scan 65 %; in millimetres or with NaN intensities 0 %.
MIN_VISIBLE_SHARE = 0.10


class ScanTooLargeError(ValueError):
    """A scan over the memory budget (``max_voxels`` / ``max_points``); the message gives the counts."""


class GraphRunError(RuntimeError):
    """onnxruntime failed on one scan (e.g. an allocation failure); the message names the scan."""


@dataclass(frozen=True)
class IntensityPolicy:
    """How a scan's intensity column is turned into what the model reads, and checked.

    spec: what the model declares; config: its configuration. scale: factor on the raw values
    first. mode: "as-is" or "none" (feed ``NONE_INTENSITY``). strict: out-of-range is an error.
    """

    spec: InputSpec
    config: ScanConfig
    scale: float = 1.0
    mode: str = "as-is"
    strict: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("as-is", "none"):
            raise ValueError(f"intensity must be 'as-is' or 'none', got {self.mode!r}")
        if not (isinstance(self.scale, (int, float)) and math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"intensity_scale must be a positive finite number, got {self.scale!r}")

    def apply(self, points: np.ndarray, name: str,
              stats: tuple[int, float, float] | None = None) -> tuple[np.ndarray, list[str]]:
        """(points with the intensity the model gets, warnings). points: float32[N, >=4]; stats: the
        (count, min, max) of its finite intensities when known (see ``check``)."""
        if not self.config.use_intensity:
            return points, []  # pre-processing feeds the intensity-free model a constant itself
        if self.mode == "none":
            out = points.copy()
            out[:, 3] = np.float32(NONE_INTENSITY / self.config.intensity_unit)
            return out, []
        if self.scale != 1.0:
            points = points.copy()
            points[:, 3] *= np.float32(self.scale)
        problem = self.check(points[:, 3], name, stats if self.scale == 1.0 else None)
        if problem is None:
            return points, []
        if self.strict:
            raise InputRangeError(problem)
        logger.warning("%s", problem)
        return points, [InputWarning(problem, "intensity")]

    def check(self, intensity: np.ndarray, name: str,
              stats: tuple[int, float, float] | None = None) -> str | None:
        """None when the finite intensities lie in the declared range, else the message.

        stats: (count, min, max) of the finite values of ``intensity`` when already known (the
        compiled input summary); the array is then read only to word a message.
        """
        rng = self.spec.intensity_range
        if rng is None:
            return None
        lo, hi = rng
        tol = 1e-6 * max(1.0, abs(hi))
        if stats is not None and (stats[0] == 0 or (stats[1] >= lo - tol and stats[2] <= hi + tol)):
            return None
        finite = intensity[np.isfinite(intensity)]
        if finite.size == 0:
            return None
        vmin, vmax = float(finite.min()), float(finite.max())
        if vmin >= lo - tol and vmax <= hi + tol:
            return None
        outside = int(np.count_nonzero((finite < lo - tol) | (finite > hi + tol)))
        clipped = " (every point then reads the same value)" if float(np.percentile(finite, 5)) > hi else ""
        scale_note = "" if self.scale == 1.0 else f" after intensity_scale {self.scale:g}"
        return (f"{name}: intensities span {vmin:.4g}..{vmax:.4g}{scale_note}, but the model expects "
                f"{self.spec.meaning} in [{lo:g}, {hi:g}]: {outside:,} of {finite.size:,} points "
                f"({100 * outside / finite.size:.1f} %) lie outside and are clipped to the range{clipped}. "
                f"Rescale them with intensity_scale={_suggest_scale(vmax, hi):.4g} "
                f"(scan-infer --intensity-scale), or feed a constant with intensity='none' (--intensity none)")


def _suggest_scale(vmax: float, hi: float) -> float:
    """A scale that brings ``vmax`` into [0, hi]: 1/255 for 8-bit values, else by the power of two above."""
    if vmax <= 0:
        return 1.0
    if vmax <= 255.5:
        return hi / 255.0
    return hi / float(2 ** math.ceil(math.log2(vmax)))


def _share_in_range(xyz: np.ndarray, config: ScanConfig) -> float:
    lo, hi = np.asarray(config.range_min), np.asarray(config.range_max)
    with np.errstate(invalid="ignore"):
        return float(np.mean(np.all((xyz >= lo) & (xyz < hi), axis=1))) if xyz.shape[0] else 0.0


def visibility_problem(fed: np.ndarray, in_range: int, config: ScanConfig, *, name: str) -> str | None:
    """None when at least ``MIN_VISIBLE_SHARE`` of a scan's points reach the model, else a message
    naming the scan and the likely cause (NaN intensities, units, no finite point, another frame).

    fed: float32[N, 4] the points given to pre-processing (no-return points dropped); in_range:
    how many of them it kept. An empty scan is not judged.
    """
    if fed.shape[0] == 0 or in_range >= MIN_VISIBLE_SHARE * fed.shape[0]:
        return None
    xyz = fed[:, :3].astype(np.float64)
    finite = np.all(np.isfinite(xyz), axis=1)
    n = int(finite.sum())  # NaN rows of an organised cloud are no-returns, not points to see
    if n and in_range >= MIN_VISIBLE_SHARE * n:
        return None
    head = (f"{name}: the model cannot see this scan: {in_range:,} of {n:,} points "
            f"({100 * in_range / max(n, 1):.1f} %) reach it")
    if not n:
        return f"{head}; no point has finite coordinates"
    nan_intensity = finite & ~np.isfinite(fed[:, 3])
    if config.use_intensity and nan_intensity.sum() > 0.5 * finite.sum():
        return (f"{head}; {int(nan_intensity.sum()):,} points have a NaN intensity and are dropped. "
                f"Feed a constant intensity with intensity='none' (scan-infer --intensity none)")
    pts = xyz[finite]
    dist = float(np.median(np.hypot(pts[:, 0], pts[:, 1])))
    box = ", ".join(f"{a} {lo:g}..{hi:g}" for a, lo, hi in zip("xyz", config.range_min, config.range_max))
    for factor, unit in ((1000, "millimetres"), (100, "centimetres")):
        if _share_in_range(pts / factor, config) >= 0.5:
            return (f"{head}: the median point is {dist:,.0f} units from the sensor, and divided by {factor} "
                    f"most points fall in the model's range ({box} m). The coordinates look like {unit}; "
                    f"convert them to metres")
    return (f"{head}: they lie outside the model's range ({box} m; the median point is {dist:,.4g} m from the "
            f"sensor). Are the points in the sensor's frame (origin at the sensor, z up), in metres?")


def warning_summary(warnings: list[tuple[str, ...]]) -> str:
    """'; N with intensities outside the model's range; M the model cannot see' for the summary line
    (counts of scans, from each scan's warnings), '' when there are none."""
    kinds = [{getattr(w, "kind", "intensity") for w in ws} for ws in warnings]
    texts = (("intensity", "with intensities outside the model's range"),
             ("unseen", "the model cannot see (points out of its range)"),
             ("ground", "whose ground is not at the model's mounting height"))
    notes = [f"{n} {text}" for kind, text in texts if (n := sum(kind in s for s in kinds))]
    return "".join(f"; {n}" for n in notes)


def no_return_mask(points: np.ndarray) -> np.ndarray:
    """bool[N]: points at exactly (0, 0, 0), how several drivers mark a direction with no return."""
    return (points[:, 0] == 0) & (points[:, 1] == 0) & (points[:, 2] == 0)


def prepare_points(points: np.ndarray, policy: IntensityPolicy, *, name: str
                   ) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    """(points to pre-process, their rows in ``points`` or None for all, warnings).

    Drops the no-return points (they get label 0) and applies the intensity policy. Where the
    compiled kernels are built, one pass over the scan counts the no-return points and bounds the
    intensities (``_postprocess_c.points_summary``); a scan with neither no-return points nor
    intensities outside the range is then read only once, and the result is the same.
    """
    summary = _points_summary(points)
    origin = no_return_mask(points) if summary is None or summary[0] else None
    rows = None
    if origin is not None and origin.any():
        rows = np.flatnonzero(~origin).astype(np.int64)
        points = points[rows]
        logger.debug("%s: %d no-return points at the origin get label 0", name, int(origin.sum()))
    fed, warnings = policy.apply(points, name, None if summary is None else summary[1:])
    return fed, rows, warnings


def _points_summary(points: np.ndarray) -> tuple[int, int, float, float] | None:
    """(rows at (0, 0, 0), finite intensities of the other rows, their min, their max) of float32
    [N, >=4] points in native byte order, by the compiled kernel; None without it or for another
    array."""
    kernels = compiled_kernels()
    if (kernels is None or points.dtype != np.float32 or not points.dtype.isnative or points.ndim != 2
            or points.shape[1] < 4):
        return None
    return kernels.points_summary(points)


def _counts(prep: Prepared) -> tuple[int, list[int], int]:
    pairs = sum(int(v.size) for k, v in prep.feeds.items() if k.endswith("_pairs"))
    return int(prep.in_range.shape[0]), [int(c.shape[0]) for c in prep.voxel_coords], pairs


def check_points_budget(num_points: int, *, name: str, max_points: int) -> None:
    """ScanTooLargeError when a scan has more points than ``max_points`` (before pre-processing)."""
    if num_points > max_points:
        raise ScanTooLargeError(f"{name}: {num_points:,} points, over the budget of max_points={max_points:,}; "
                                "raise max_points (scan-infer --max-points) if this machine has the memory")


def count_voxels(points: np.ndarray, config: ScanConfig) -> tuple[int, int]:
    """(in-range points, occupied s-voxels) of a scan, by hashing alone (no tables built).

    points: float32[N, >=4]. Cheap next to pre-processing, which needs several times this memory.
    """
    lo = np.asarray(config.range_min, np.float32)
    hi = np.asarray(config.range_max, np.float32)
    xyz = points[:, :3]
    with np.errstate(invalid="ignore"):
        ok = np.all((xyz >= lo) & (xyz < hi), axis=1) & np.isfinite(points[:, 3])
    keys, _ = point_keys(xyz[ok], None, config)  # the pre-processing's own keys
    return int(keys.size), int(np.unique(keys).size)


def precheck_budget(points: np.ndarray, config: ScanConfig, *, name: str, max_voxels: int) -> None:
    """Refuse a scan over the voxel budget before pre-processing (which would need GBs for it).

    Only scans with more points than ``max_voxels`` can exceed it, so others cost nothing here.
    """
    if points.shape[0] <= max_voxels:
        return
    n, m = count_voxels(points, config)
    if m > max_voxels:
        raise ScanTooLargeError(
            f"{name}: {n:,} points in range in {m:,} s-voxels: over the budget of max_voxels={max_voxels:,}. "
            f"The graph's memory grows with the voxels (about 500 MB at peak for 39,785 s-voxels, paper "
            f"config); raise max_voxels (scan-infer --max-voxels) if this machine has the memory")


def check_budget(prep: Prepared, *, name: str, max_voxels: int, max_points: int) -> None:
    """ScanTooLargeError when a pre-processed scan is over the voxel or point budget."""
    n, voxels, pairs = _counts(prep)
    if voxels and voxels[0] > max_voxels or n > max_points:
        raise ScanTooLargeError(
            f"{name}: {n:,} points in range, {' / '.join(f'{v:,}' for v in voxels)} voxels at the "
            f"{len(voxels)} scales and {pairs:,} neighbour pairs: over the budget of max_voxels={max_voxels:,} "
            f"s-voxels / max_points={max_points:,} points. The graph's memory grows with the voxels (about 500 MB "
            f"at peak for 39,785 s-voxels, paper config); raise max_voxels (scan-infer --max-voxels) if this "
            f"machine has the memory")


def graph_error(e: BaseException, prep: Prepared, *, name: str) -> GraphRunError:
    """A GraphRunError naming the scan, its sizes and onnxruntime's message."""
    n, voxels, pairs = _counts(prep)
    msg = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
    return GraphRunError(f"{name}: onnxruntime failed on this scan ({type(e).__name__}: {msg}); it had {n:,} "
                         f"points in range, {voxels[0] if voxels else 0:,} s-voxels and {pairs:,} neighbour pairs")
