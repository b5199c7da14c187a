"""The graph contract: the named arrays between pre-processing, the graph and post-processing.

Written once here and used by all three sides: ``runtime/preprocess.py`` produces exactly
``input_specs(config)``, the torch model consumes them by name, the exporter declares them as the
ONNX graph's inputs (in this order), and the ``Predictor`` checks the model file against them.

Index tables are int64 and always index rows that exist (no -1 sentinels), so the graph needs no
masking: every table below is a plain ``Gather`` index.

Symbols in the shapes: ``N`` in-range points, ``M{k}`` voxels at scale index ``k`` (scale
``config.scales[k]`` times s), ``MB`` occupied BEV cells, ``B…`` and ``Q…`` the number and size of
the pair chunks of a convolution grid, ``T…`` bucket sizes.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

from .config import ScanConfig

#: Bumped whenever a name, dtype, shape or meaning below changes.
CONTRACT_VERSION = 3
#: Versions the runtime still runs. Version 2 has the same inputs and only the first three outputs
#: (no ``semantic_argmax`` / ``semantic_probability``): its files run, with that work done in numpy.
SUPPORTED_CONTRACT_VERSIONS = (2, 3)

#: The 27 offsets of a 3x3x3 kernel, in the order of a dense ``conv3d`` weight flattened over
#: (x, y, z) = (D, H, W); index 13 is the centre.
OFFSETS_3D: tuple[tuple[int, int, int], ...] = tuple(itertools.product((-1, 0, 1), repeat=3))
CENTRE_3D = 13
#: The 9 offsets of a 3x3 kernel over (x, y) = (H, W); index 4 is the centre.
OFFSETS_2D: tuple[tuple[int, int], ...] = tuple(itertools.product((-1, 0, 1), repeat=2))
CENTRE_2D = 4
NEIGHBOURS_3D = [o for i, o in enumerate(OFFSETS_3D) if i != CENTRE_3D]  # 26
NEIGHBOURS_2D = [o for i, o in enumerate(OFFSETS_2D) if i != CENTRE_2D]  # 8
#: Name of the BEV grid where a scale index would go (``kernel_map("bev")``).
BEV = "bev"


@dataclass(frozen=True)
class TensorSpec:
    """One named array of the contract: dtype and symbolic shape (ints are fixed sizes)."""

    name: str
    dtype: str
    shape: tuple[str | int, ...]
    doc: str


def pool_bucket_count(max_children: int) -> int:
    """Number of power-of-two buckets (capacities 1, 2, 4, …) that hold ``max_children`` sources."""
    return int(max_children - 1).bit_length() + 1


def chain_pool_children(config: ScanConfig, k: int) -> int:
    """Most children one voxel at scale index ``k`` can have at scale index ``k - 1``."""
    f = config.scales[k] // config.scales[k - 1]
    return f ** 3


def bev_pool_children(config: ScanConfig) -> int:
    """Most voxels of the last scale that flatten into one BEV cell (the grid's z size)."""
    return config.grid_shape(config.scales[-1])[2]


@dataclass(frozen=True)
class PoolTables:
    """The table names of one max-pooling map: ``buckets[b]`` holds destinations of capacity 2**b."""

    prefix: str
    buckets: tuple[str, ...]
    order: str

    @property
    def names(self) -> list[str]:
        return [*self.buckets, self.order]


@dataclass(frozen=True)
class KernelMap:
    """The table names of one submanifold convolution grid and its kernel.

    ``buckets[j - 1]`` lists the rows with exactly j neighbours; ``offsets`` are the kernel's offsets
    (index ``centre`` is the centre), so ``len(buckets) == len(offsets) - 1``.
    """

    prefix: str
    pairs: str
    chunk_offset: str
    buckets: tuple[str, ...]
    offsets: tuple[tuple[int, ...], ...]
    centre: int

    @property
    def names(self) -> list[str]:
        return [self.pairs, self.chunk_offset, *self.buckets]

    @property
    def neighbours(self) -> list[tuple[int, ...]]:
        """The offsets without the centre, in kernel order: the columns of a neighbour table."""
        return [o for i, o in enumerate(self.offsets) if i != self.centre]


@functools.lru_cache(maxsize=64)
def _pool_tables(prefix: str, max_children: int) -> PoolTables:
    buckets = tuple(f"{prefix}_{b}" for b in range(pool_bucket_count(max_children)))
    return PoolTables(prefix, buckets, f"{prefix}_order")


def points_pool(config: ScanConfig) -> PoolTables:
    """Points → voxels at scale index 0."""
    return _pool_tables("pool_pts", config.max_points_per_voxel)


def chain_pool(config: ScanConfig, k: int) -> PoolTables:
    """Voxels at scale index ``k - 1`` → voxels at scale index ``k`` (k >= 1)."""
    if not 1 <= k < len(config.scales):
        raise ValueError(f"no pooling map into scale index {k} (scales {config.scales})")
    return _pool_tables(f"pool_{k}", chain_pool_children(config, k))


def bev_pool(config: ScanConfig) -> PoolTables:
    """Voxels at the last scale index → occupied BEV cells."""
    return _pool_tables("pool_bev", bev_pool_children(config))


def scale_pools(config: ScanConfig, k: int) -> list[PoolTables]:
    """The maps that take point features to voxels at scale index ``k``, in the order they apply."""
    return [points_pool(config)] + [chain_pool(config, i) for i in range(1, k + 1)]


@functools.lru_cache(maxsize=64)
def kernel_map(grid: int | str) -> KernelMap:
    """The kernel map of the grid at scale index ``grid`` (3x3x3 kernel), or of ``BEV`` (3x3)."""
    if grid == BEV:
        prefix, offsets, centre = "conv_bev", OFFSETS_2D, CENTRE_2D
    elif isinstance(grid, int) and grid >= 0:
        prefix, offsets, centre = f"conv_{grid}", OFFSETS_3D, CENTRE_3D
    else:
        raise ValueError(f"no convolution grid {grid!r}: a scale index or {BEV!r}")
    buckets = tuple(f"{prefix}_bucket_{j}" for j in range(1, len(offsets)))
    return KernelMap(prefix, f"{prefix}_pairs", f"{prefix}_chunk_offset", buckets, offsets, centre)


def point_to_voxel(k: int) -> str:
    """Name of the table giving each point's voxel row at scale index ``k``."""
    return f"p2v_{k}"


def pool_specs(tables: PoolTables, dest: str, src: str) -> list[TensorSpec]:
    """The tables of one max-pooling map from ``src`` rows to ``dest`` rows."""
    specs = [
        TensorSpec(name, "int64", (f"T{name}", 2 ** b),
                   f"rows of {src} pooled into each destination of capacity-{2 ** b} bucket {b}, "
                   "padded by repeating a row of the same destination")
        for b, name in enumerate(tables.buckets)
    ]
    specs.append(TensorSpec(tables.order, "int64", (dest,),
                            f"for each {dest} row, its row in the concatenation of the buckets"))
    return specs


def conv_specs(kmap: KernelMap, vox: str) -> list[TensorSpec]:
    """Kernel-map tables of one submanifold convolution grid.

    The neighbour pairs of all offsets are cut into chunks of Q pairs of one offset each, so the
    graph multiplies them all with one Gather and one batched MatMul (each chunk by its offset's
    weight) and the products land in one tensor [B * Q, C], with no concatenation.
    """
    p = kmap.prefix
    specs = [
        TensorSpec(kmap.pairs, "int64", (f"B{p}", f"Q{p}"),
                   "input row of each neighbour pair, in chunks of Q pairs of one kernel offset; the "
                   "chunks of an offset are consecutive and hold its pairs by increasing output row; "
                   "an offset's last chunk is padded by repeating its last pair (those products are "
                   "never read)"),
        TensorSpec(kmap.chunk_offset, "int64", (f"B{p}",),
                   "kernel offset of each chunk: its index in the kernel's offsets (never the centre)"),
    ]
    specs += [
        TensorSpec(name, "int64", (f"T{p}_{j}", j),
                   f"for the {vox} rows with exactly {j} neighbours (contiguous, after those with "
                   f"fewer), their rows in the pair products flattened to [B * Q, C]")
        for j, name in enumerate(kmap.buckets, start=1)
    ]
    return specs


def input_specs(config: ScanConfig) -> list[TensorSpec]:
    """The graph inputs, in ONNX input order."""
    n_scales = len(config.scales)
    specs = [
        TensorSpec("point_features", "float32", ("N", config.point_in_features),
                   "normalised x, y, z, intensity and offset to the s-voxel centre (in voxels)"),
    ]
    specs += [TensorSpec(point_to_voxel(k), "int64", ("N",), f"voxel row of each point at scale index {k}")
              for k in range(n_scales)]
    specs += pool_specs(points_pool(config), "M0", "points")
    for k in range(1, n_scales):
        specs += pool_specs(chain_pool(config, k), f"M{k}", f"voxels at scale index {k - 1}")
    specs += pool_specs(bev_pool(config), "MB", f"voxels at scale index {n_scales - 1}")
    for k in range(n_scales):
        specs += conv_specs(kernel_map(k), f"M{k}")
    specs += conv_specs(kernel_map(BEV), "MB")
    specs.append(TensorSpec("attn_coords", "float32", (f"M{n_scales - 1}", 3),
                            "integer voxel coordinates (x, y, z) at the attention scale"))
    return specs


def output_specs(config: ScanConfig, version: int = CONTRACT_VERSION) -> list[TensorSpec]:
    """The graph outputs of contract ``version`` (one of ``SUPPORTED_CONTRACT_VERSIONS``), in ONNX
    output order."""
    specs = [
        TensorSpec("semantic_logits", "float32", ("N", config.num_classes),
                   "per-point class logits; logit k is learning id k + 1"),
        TensorSpec("offsets", "float32", ("N", 2), "per-point (x, y) offset to its centroid, metres"),
        TensorSpec("heatmap", "float32", ("MB",), "centroid score of each occupied BEV cell, in [0, 1]"),
    ]
    if version >= 3:
        # The per-point argmax and softmax passes over [N, C] run in the graph's threads: numpy needs
        # ~13 ms for them on 120k points (a reduction along a short inner axis), onnxruntime ~3 ms.
        specs += [
            TensorSpec("semantic_argmax", "int64", ("N",),
                       "index of each point's largest logit (learning id - 1; the first on ties)"),
            TensorSpec("semantic_probability", "float32", ("N",),
                       "softmax probability of that class (the largest of the point's softmax)"),
        ]
    return specs


def input_names(config: ScanConfig) -> list[str]:
    """Names of ``input_specs(config)``."""
    return list(_input_names(config))


@functools.lru_cache(maxsize=16)
def _input_names(config: ScanConfig) -> tuple[str, ...]:
    """``input_names`` once per configuration (pre-processing asks for them with every scan)."""
    return tuple(s.name for s in input_specs(config))


def output_names(config: ScanConfig, version: int = CONTRACT_VERSION) -> list[str]:
    """Names of ``output_specs(config, version)``."""
    return [s.name for s in output_specs(config, version)]
