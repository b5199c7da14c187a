"""Helpers shared by several test modules (imported as ``helpers``; conftest.py keeps only fixtures
and hooks): where the real sample is, the session model's settings, contract checks, PointCloud2
byte layouts, tiny training data and the pre-processing comparisons.

Nothing here imports torch at import time, so test files that need none of it do not pay for it.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scan.runtime.config import ScanConfig
from scan.runtime.pointcloud2 import PointField
from scan.targets import instance_keys_kitti

if TYPE_CHECKING:
    from scan.data import Sample
    from scan.runtime.preprocess import Prepared


# ----- the real sample and the session model -------------------------------------------------------

#: Environment variable naming the real SemanticKITTI sample's root (the folder holding sequences/).
SAMPLE_ENV = "SCAN_LPS_SAMPLE_DIR"
#: The real sample (one scan with panoptic labels, never copied into the repository): $SCAN_LPS_SAMPLE_DIR,
#: else the shared data folder beside the checkout.
SAMPLE_ROOT = Path(os.environ.get(SAMPLE_ENV) or
                   Path(__file__).resolve().parents[2] / "shared" / "data" / "semantickitti-sample")
REAL_SCAN = SAMPLE_ROOT / "sequences" / "00" / "velodyne" / "000000.bin"
REAL_LABEL = SAMPLE_ROOT / "sequences" / "00" / "labels" / "000000.label"
#: The reason every real-data test gives when it skips.
NO_SAMPLE = f"real SemanticKITTI sample not found at {REAL_SCAN} (set {SAMPLE_ENV} to its root)"
#: Seeds of the three session synthetic scans.
SYNTH_SEEDS = (101, 102, 103)
#: Seed of ``torch.manual_seed`` before building the session model.
MODEL_SEED = 0
#: ``extra_metadata`` of the session model's export (test_export checks it arrives in the file).
SESSION_EXTRA_METADATA = {"training": {"data": "none: random initialisation", "steps": 0}}
#: The session model's post-processing: an untrained model's instances are small and weak, so the
#: instance filter is off and the tests see some.
SESSION_CONFIG_CHANGES = {"min_instance_points": 1, "instance_min_score": 0.0, "small_instance_points": 0}


@dataclass(frozen=True)
class ExportedModel:
    """A torch model (eval mode) and the ONNX file exported from it."""

    model: Any  # scan.model.ScanModel; typed loosely so that this module does not import torch
    onnx_path: Path


def points_in_cells(cells: np.ndarray, config: Any, rng: np.random.Generator) -> np.ndarray:
    """One point per s-cell of ``cells`` int[n, 3], at least 0.1 voxel from the cell's faces: float32[n, 4]."""
    lo = np.asarray(config.range_min)
    vs = np.asarray(config.voxel_size)
    u = rng.uniform(0.1, 0.9, size=(len(cells), 3))
    xyz = lo + (np.asarray(cells, np.float64) + u) * vs
    return np.concatenate([xyz, rng.uniform(0, 1, (len(cells), 1))], axis=1).astype(np.float32)


def feeds_to_torch(feeds: dict[str, np.ndarray]) -> dict[str, Any]:
    """Contract arrays (numpy) → CPU torch tensors sharing their memory."""
    import torch

    return {k: torch.from_numpy(v) for k, v in feeds.items()}


def check_feeds(feeds: dict[str, np.ndarray], config: Any) -> None:
    """Raise ValueError naming the first array whose name, dtype or fixed sizes break the contract
    (``scan.runtime.contract.input_specs(config)``, config a ``ScanConfig``)."""
    from scan.runtime.contract import CONTRACT_VERSION, input_specs

    specs = input_specs(config)
    missing = [s.name for s in specs if s.name not in feeds]
    extra = sorted(set(feeds) - {s.name for s in specs})
    if missing or extra:
        raise ValueError(f"feeds differ from contract v{CONTRACT_VERSION}: missing {missing}, extra {extra}")
    for s in specs:
        a = feeds[s.name]
        if str(a.dtype) != s.dtype or a.ndim != len(s.shape):
            raise ValueError(f"{s.name}: expected {s.dtype}{list(s.shape)}, got {a.dtype}{list(a.shape)}")
        for d, want in zip(a.shape, s.shape):
            if isinstance(want, int) and d != want:
                raise ValueError(f"{s.name}: expected {s.dtype}{list(s.shape)}, got {a.dtype}{list(a.shape)}")


# ----- PointCloud2 layouts of common drivers, built byte by byte with struct ------------------

F32, F64, U8, U16, U32 = 7, 8, 2, 4, 6
#: struct codes of the PointField datatypes.
CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}


def pack(fields: list[PointField], point_step: int, rows: list[dict[str, float]], *, big: bool = False) -> bytes:
    """Bytes of points laid out as the fields say (zero padding between fields)."""
    out = bytearray()
    endian = ">" if big else "<"
    for row in rows:
        buf = bytearray(point_step)
        for f in fields:
            value = row.get(f.name, 0)
            code = CODES[f.datatype]
            struct.pack_into(endian + code, buf, f.offset, value if code in "fd" else int(value))
        out += buf
    return bytes(out)


def sample_rows(n: int, seed: int, intensity_max: float) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    inten = rng.integers(0, int(intensity_max) + 1, n)
    return [{"x": float(x), "y": float(y), "z": float(z), "intensity": float(i), "ring": k % 32,
             "time": 0.001 * k, "t": k * 1000, "reflectivity": 7, "ambient": 3, "range": 12345, "timestamp": 1.5e9,
             "tag": 16, "line": k % 6, "return_type": 1, "channel": k % 128, "azimuth": 0.1, "elevation": -0.2,
             "distance": 10.0, "time_stamp": k}
            for k, ((x, y, z), i) in enumerate(zip(xyz, inten))]


def expected(rows: list[dict[str, float]]) -> np.ndarray:
    return np.array([[r["x"], r["y"], r["z"], r["intensity"]] for r in rows], np.float32)


LAYOUTS = {
    # velodyne_pointcloud PointXYZIRT: x y z intensity float32, ring uint16, time float32 (22 bytes).
    "velodyne": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
                  PointField("intensity", 12, F32), PointField("ring", 16, U16), PointField("time", 18, F32)], 22, 255),
    # ouster_ros: x y z at 0, 4, 8, padding, intensity float32 at 16, t uint32, reflectivity uint16,
    # ring uint16, ambient uint16, range uint32, 48-byte point step (photon counts up to thousands).
    "ouster": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
                PointField("intensity", 16, F32), PointField("t", 20, U32), PointField("reflectivity", 24, U16),
                PointField("ring", 26, U16), PointField("ambient", 28, U16), PointField("range", 32, U32)], 48, 5939),
    # Hesai: x y z intensity float32, timestamp float64, ring uint16: packed 26 bytes.
    "hesai": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
               PointField("intensity", 12, F32), PointField("timestamp", 16, F64), PointField("ring", 24, U16)],
              26, 255),
    # Livox ROS driver (PointXYZRTL-style): x y z intensity float32, tag uint8, line uint8, timestamp float64: 26 bytes.
    "livox": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
               PointField("intensity", 12, F32), PointField("tag", 16, U8), PointField("line", 17, U8),
               PointField("timestamp", 18, F64)], 26, 255),
    # Autoware XYZIRCAEDT: intensity uint8, return_type uint8, channel uint16, azimuth, elevation,
    # distance float32, time_stamp uint32: 32 bytes.
    "autoware": ([PointField("x", 0, F32), PointField("y", 4, F32), PointField("z", 8, F32),
                  PointField("intensity", 12, U8), PointField("return_type", 13, U8), PointField("channel", 14, U16),
                  PointField("azimuth", 16, F32), PointField("elevation", 20, F32), PointField("distance", 24, F32),
                  PointField("time_stamp", 28, U32)], 32, 255),
}


# ----- tiny training data ---------------------------------------------------------------------------


@lru_cache(maxsize=None)
def tiny_arrays(seed: int, stride: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Points float32[n, 4] and label words uint32[n] of a cropped synthetic scan (cached by its arguments)."""
    from scan.synth import generate_scan

    s = generate_scan(seed)
    p = s.points
    idx = np.flatnonzero((np.abs(p[:, 0]) < radius) & (np.abs(p[:, 1]) < radius))[::stride]
    return np.ascontiguousarray(p[idx]), np.ascontiguousarray(s.labels[idx])


def tiny_sample(seed: int, stride: int = 32, radius: float = 20.0) -> "Sample":
    """A synthetic scan cropped to |x|, |y| < radius and every stride-th point (~3k points)."""
    from scan.data import Sample  # imports torch: only the training tests call this
    points, labels = tiny_arrays(seed, stride, radius)
    sem, key = instance_keys_kitti(labels)
    return Sample(points.copy(), sem, key, f"synth-{seed}")


def write_tiny_tree(root: Path, frames: dict[str, list[int]]) -> Path:
    """A SemanticKITTI tree of tiny synthetic scans: {sequence: [seeds]}."""
    from scan.runtime.io import write_bin, write_label
    for seq, seeds in frames.items():
        for f, seed in enumerate(seeds):
            points, labels = tiny_arrays(seed, 32, 20.0)
            write_bin(root / "sequences" / seq / "velodyne" / f"{f:06d}.bin", points)
            write_label(root / "sequences" / seq / "labels" / f"{f:06d}.label", labels)
    return root


def box_points(cx: float, cy: float, z: float, nx: int, ny: int, step: float) -> np.ndarray:
    """A grid of nx x ny points centred on (cx, cy) (its mean is exactly (cx, cy) up to rounding)."""
    xs = cx + (np.arange(nx) - (nx - 1) / 2) * step
    ys = cy + (np.arange(ny) - (ny - 1) / 2) * step
    g = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    return np.concatenate([g, np.full((g.shape[0], 1), z), np.full((g.shape[0], 1), 0.5)], 1)


# ----- pre-processing comparisons -------------------------------------------------------------------

SMALL = ScanConfig.small()
PAPER = ScanConfig.paper()
CONFIGS = {"small": SMALL, "paper": PAPER}


def assert_same(got: Prepared, want: Prepared) -> None:
    """Every field and feed of ``got`` equals ``want``'s: names and order, dtype, shape and bytes."""
    assert list(got.feeds) == list(want.feeds)
    for name in want.feeds:
        g, w = got.feeds[name], want.feeds[name]
        assert (g.dtype, g.shape) == (w.dtype, w.shape), name
        assert g.tobytes() == w.tobytes(), f"{name}: values differ"
    for field in ("in_range", "points_xyz", "batch", "bev_coords"):
        g, w = getattr(got, field), getattr(want, field)
        assert (g.dtype, g.shape) == (w.dtype, w.shape), field
        assert g.tobytes() == w.tobytes(), f"{field}: values differ"
    assert len(got.voxel_coords) == len(want.voxel_coords)
    for k, (g, w) in enumerate(zip(got.voxel_coords, want.voxel_coords)):
        assert (g.dtype, g.shape) == (w.dtype, w.shape), f"voxel_coords[{k}]"
        assert g.tobytes() == w.tobytes(), f"voxel_coords[{k}]: values differ"


def face_points(config: ScanConfig, rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """Points exactly on s-cell faces (and one float32 step either side), the range's bounds, and
    out-of-range and non-finite values: float32[~3n, 4]."""
    lo = np.asarray(config.range_min, np.float64)
    vs = np.asarray(config.voxel_size, np.float64)
    grid = np.asarray(config.grid_shape(1))
    # A patch near the origin plus some cells anywhere in the grid.
    cells = np.concatenate([rng.integers(grid // 2 - 6, grid // 2 + 6, (n // 2, 3)),
                            rng.integers(0, grid + 1, (n // 2, 3))])
    on = (lo + cells * vs).astype(np.float32)
    pts = [on, np.nextafter(on, np.float32(-np.inf)), np.nextafter(on, np.float32(np.inf))]
    xyz = np.concatenate(pts)
    edges = np.array([config.range_min, config.range_max,
                      np.nextafter(np.asarray(config.range_max, np.float32), np.float32(-np.inf)),
                      [np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf]], np.float32)
    xyz = np.concatenate([xyz, edges])
    inten = rng.uniform(-0.2, 1.3, (xyz.shape[0], 1)).astype(np.float32)
    inten[::97] = np.nan
    return np.concatenate([xyz, inten], axis=1)


def crowded_scan(rng: np.random.Generator) -> np.ndarray:
    """3,000 points in one s-voxel, 1,100 in another and 2,000 spread around: float32[6100, 4]."""
    vs = np.asarray(SMALL.voxel_size, np.float32)
    lo = np.asarray(SMALL.range_min, np.float32)
    a = lo + (np.array([240, 240, 20]) + rng.uniform(0.1, 0.9, (3000, 3))) * vs
    b = lo + (np.array([241, 240, 20]) + rng.uniform(0.1, 0.9, (1100, 3))) * vs
    c = rng.uniform([-20, -20, -2], [20, 20, 1], (2000, 3))
    xyz = np.concatenate([a, b, c]).astype(np.float32)
    return np.concatenate([xyz, rng.uniform(0, 1, (xyz.shape[0], 1)).astype(np.float32)], axis=1)
