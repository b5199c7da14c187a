"""Numpy pre-processing: everything data-dependent happens here, so the graph only gathers and reduces.

One scan (or a batch of scans for training) becomes the named arrays of ``contract.input_specs``:
voxel hashing at every scale and on the BEV grid (``voxel_hash``), point → voxel rows, max-pooling
tables (points → s-voxels → 2s → 4s → BEV), and submanifold kernel maps ordered for a scatter-free
convolution.

Voxel order. At every scale the voxels are sorted by their number of occupied neighbours (stable,
so ties keep the order of their keys, which keeps spatial neighbours close in memory). The
convolution then sums the neighbour products of each neighbour-count bucket with one Gather +
ReduceSum over a contiguous block of rows, with no scatter at all (ScatterND with a reduction is
racy in onnxruntime and ScatterElements is single-threaded).

Every grid is built the same way: its sources (the points, or the finer grid's voxels) are grouped
by key with one sort, its neighbours are looked up once in key order (``voxel_hash.neighbour_table``)
and everything else (the count order, the kernel maps, the pooling tables, the source → voxel rows)
is read off those two without another sort of the sources or another lookup.

This module is the reference. Where the package was built with its C extension
(``scan.runtime._preprocess_c``: any install that found a C compiler) ``preprocess`` runs
``preprocess_compiled``'s kernels instead, which give the same output bit for bit; ``backend``
chooses.
"""

from __future__ import annotations

import functools
import importlib.util
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from .config import ScanConfig
from .contract import (
    BEV,
    KernelMap,
    PoolTables,
    bev_pool,
    chain_pool,
    input_names,
    kernel_map,
    point_to_voxel,
    points_pool,
)
from .validate import check_array, check_points
from .voxel_hash import Grid, KeyGroups, coord_keys, group_keys, key_coords, neighbour_table, point_keys


@dataclass(frozen=True)
class Prepared:
    """The output of ``preprocess``.

    feeds: the graph inputs of the contract (name → array).
    in_range: int64[N] indices, into the input points, of the points kept (finite and in range).
    points_xyz: float32[N, 3], metres, of those points.
    batch: int64[N] scan index of each kept point (all 0 for one scan).
    voxel_coords: per scale index, int64[Mk, 4] (batch, x, y, z) in the contract's voxel order.
    bev_coords: int64[MB, 3] (batch, ix, iy) of the occupied BEV cells, in the heatmap's order.
    """

    feeds: dict[str, np.ndarray]
    in_range: np.ndarray
    points_xyz: np.ndarray
    batch: np.ndarray
    voxel_coords: list[np.ndarray]
    bev_coords: np.ndarray


def crop(points: np.ndarray, config: ScanConfig) -> np.ndarray:
    """Indices (int64[N_in]) of the points with finite x, y, z, intensity inside the range [min, max)."""
    lo = np.asarray(config.range_min, np.float32)
    hi = np.asarray(config.range_max, np.float32)
    # Column by column: numpy's [N, 3] broadcasts and axis-1 reductions run ~10x slower than 1-D loops.
    # A NaN fails both range tests and, with finite bounds, so does an infinity; only the
    # intensity needs its own finiteness test.
    ok = np.isfinite(points[:, 3])
    for a in range(3):
        col = points[:, a]
        if not (np.isfinite(lo[a]) and np.isfinite(hi[a])):
            ok &= np.isfinite(col)
        ok &= col >= lo[a]
        ok &= col < hi[a]
    return np.flatnonzero(ok).astype(np.int64, copy=False)


def point_features(xyz: np.ndarray, intensity: np.ndarray, config: ScanConfig) -> np.ndarray:
    """The network's per-point input, float32[N, 7].

    Columns: x, y, z scaled to [-1, 1] over the range; intensity times ``config.intensity_unit``,
    clipped to [0, 1] (0 for every point when ``config.use_intensity`` is False); the point's
    offset from its s-voxel centre in voxel units ([-0.5, 0.5)). The paper feeds (x, y, z, intensity);
    the offset within the voxel restores the sub-voxel position that max pooling otherwise loses, as
    the dual point/voxel networks SCAN builds on (DRINet, same group) do.
    """
    lo = np.asarray(config.range_min, np.float32)
    hi = np.asarray(config.range_max, np.float32)
    vs = np.asarray(config.voxel_size, np.float32)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    n = xyz.shape[0]
    out = np.empty((n, 7), np.float32)
    # Column by column through contiguous scratch: 1-D contiguous loops (SIMD) are several times
    # faster than [N, 3] broadcasts or strided columns, and the float32 operations (and so the
    # rounding) are the same as the broadcast expressions'.
    col = np.empty(n, np.float32)
    rel = np.empty(n, np.float32)
    fl = np.empty(n, np.float32)
    for a in range(3):
        col[:] = xyz[:, a]
        np.subtract(col, centre[a], out=rel)
        np.divide(rel, half[a], out=rel)
        out[:, a] = rel
        np.subtract(col, lo[a], out=rel)
        np.divide(rel, vs[a], out=rel)
        np.floor(rel, out=fl)
        np.subtract(rel, fl, out=rel)
        np.subtract(rel, np.float32(0.5), out=rel)
        out[:, 4 + a] = rel
    if not config.use_intensity:
        out[:, 3] = 0.0
        return out
    np.multiply(intensity, np.float32(config.intensity_unit), out=col)
    np.clip(col, 0.0, 1.0, out=col)
    out[:, 3] = col
    return out


@dataclass(frozen=True)
class VoxelGrid:
    """The voxels of one grid in the contract's order, and how its sources map to them.

    coords: int64[M, 4] (batch, x, y, z) in neighbour-count order.
    source_rows: int64[S] row (in ``coords``) of the voxel of each source.
    feeds: the grid's kernel-map and pooling tables.
    """

    coords: np.ndarray
    source_rows: np.ndarray
    feeds: dict[str, np.ndarray]


#: Largest chunk of neighbour pairs (rows of one batched-MatMul slice).
MAX_PAIR_CHUNK = 1024


def pair_chunk_size(total_pairs: int, offsets: int) -> int:
    """Chunk size Q (a power of two, 16..MAX_PAIR_CHUNK) for ``total_pairs`` pairs over ``offsets`` offsets.

    Each offset's last chunk is padded, so the padding is below ``offsets * Q`` rows; Q about a
    quarter of the mean pairs per offset keeps it near 10 % (measured on the real sample: chunks of
    256 to 2048 pairs run at the same speed, 4096 slower).
    """
    q = max(total_pairs // (4 * max(offsets, 1)), 16)
    return min(1 << (q.bit_length() - 1), MAX_PAIR_CHUNK)


def count_order(table: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The contract's voxel order of one grid: by number of occupied neighbours, ties in key order.

    table: int32[M, K] key-order neighbour rows or -1 (``neighbour_table``). Returns (order int64[M],
    the key-order row of each new row; rank int64[M], its inverse; counts uint8[M] (int64 for 256
    offsets or more), the neighbours of each voxel in the new order, ascending; the table's rows
    in the new order, int32[M, K], still holding key-order rows).
    """
    m, k = table.shape
    valid = (table >= 0).view(np.uint8)
    # einsum sums the short rows several times faster than sum(axis=1); uint8 holds K < 256.
    counts = np.einsum("ij->i", valid) if k < 256 else valid.sum(axis=1, dtype=np.int64)
    # Stable, so ties keep key order; numpy sorts the uint8 counts with a radix sort.
    order = np.argsort(counts, kind="stable")
    rank = np.empty(m, np.int64)
    rank[order] = np.arange(m, dtype=np.int64)
    return order, rank, np.take(counts, order), np.take(table, order, axis=0)


def conv_tables(table: np.ndarray, rank: np.ndarray, counts: np.ndarray, kmap: KernelMap) -> dict[str, np.ndarray]:
    """Kernel-map arrays of one grid.

    table: int32[M, K] neighbour rows (key order) or -1 over K non-centre offsets, in the kernel's
    offset order with the centre (kernel index ``kmap.centre``) left out, its rows in the new order;
    rank, counts: ``count_order``'s (rank int64[M] maps key-order rows to new ones).
    Returns, by the names of ``kmap``: ``pairs`` int64[B, Q] (input rows of the pairs, in chunks of
    Q pairs of one offset, by offset then output row; each offset's last chunk padded with its last
    pair), ``chunk_offset`` int64[B] (kernel index of each chunk's offset) and ``buckets[j - 1]``
    (for the block of rows with j neighbours, their rows in the flattened pair products [B * Q]).
    """
    m, k = table.shape
    # The pairs voxel-major (each voxel's pairs by offset): the order of the bucket tables. The flat
    # index of a pair in [M, K] is voxel * K + offset.
    flat = np.flatnonzero(table >= 0)
    n_pairs = flat.shape[0]
    inputs = np.take(table, flat)  # key-order input rows, int32
    offset = flat.astype(np.int32) if k * m < 2**31 else flat  # int32 division: several times faster
    del flat
    offset -= (offset // k) * k  # np.remainder has no fast path for a constant divisor
    if k < 2**16 - 1:  # k + 1 must fit too: it bounds the searchsorted below
        offset = offset.astype(np.uint16)
    # The pairs offset-major, by output row within an offset (a stable radix sort of uint16).
    by_offset = np.argsort(offset, kind="stable")
    # Each offset's run in that order from its sorted offsets (cheaper than a bincount).
    bounds = np.searchsorted(np.take(offset, by_offset), np.arange(k + 1, dtype=offset.dtype)).tolist()
    del offset
    q = pair_chunk_size(n_pairs, k)
    chunks = [-(-(bounds[o + 1] - bounds[o]) // q) for o in range(k)]
    product = np.empty(n_pairs, np.int64)
    pairs = np.empty(sum(chunks) * q, np.int64)
    sources = np.take(inputs, by_offset)
    del inputs
    base = 0
    for o in range(k):
        # Offset o's pairs fill its chunks from flat row ``base`` on, in output order, written in
        # place (``out=``; "clip" skips numpy's buffer, every index is valid); its last chunk is
        # padded with its last pair (any valid row would do: its products are never read).
        first, n = bounds[o], bounds[o + 1] - bounds[o]
        if not n:
            continue
        product[by_offset[first: first + n]] = np.arange(base, base + n, dtype=np.int64)
        np.take(rank, sources[first: first + n], out=pairs[base: base + n], mode="clip")
        end = base + chunks[o] * q
        pairs[base + n: end] = pairs[base + n - 1]
        base = end
    kernel_index = np.arange(k, dtype=np.int64)
    kernel_index[kernel_index >= kmap.centre] += 1
    out: dict[str, np.ndarray] = {
        kmap.pairs: pairs.reshape(-1, q),
        kmap.chunk_offset: np.repeat(kernel_index, chunks),
    }
    # Voxel-major, the product rows of consecutive voxels are the bucket tables one after another
    # (voxels are sorted by neighbour count, and each lists its pairs by offset).
    rows = np.searchsorted(counts, np.arange(k + 2)).tolist()
    start = 0
    for j in range(1, k + 1):
        n = (rows[j + 1] - rows[j]) * j
        out[kmap.buckets[j - 1]] = product[start: start + n].reshape(-1, j)
        start += n
    return out


def pool_tables(groups: KeyGroups, order: np.ndarray, tables: PoolTables) -> dict[str, np.ndarray]:
    """Max-pooling tables from the sources of ``groups`` into their voxels, in the order ``order``.

    groups: the sources grouped by voxel (key order); order: int64[M] key-order voxel of each
    destination row. A destination with c sources goes to bucket b = ceil(log2 c), capped at
    ``len(tables.buckets) - 1``; its row lists its sources (in increasing index) padded to 2**b by repeating its
    last source (max is idempotent, so padding does not change the result). Sources beyond the last
    capacity are left out of the max: the cap is ``config.max_points_per_voxel``, far above what a
    real sensor puts in one voxel. ``tables.order[d]`` is the row of destination d in the
    concatenation of the bucket outputs.
    """
    buckets = len(tables.buckets)
    num_dest = order.shape[0]
    counts = np.take(groups.runs, order)
    # The sources of destination d are groups.sources[last[d] - counts[d] + 1: last[d] + 1].
    last = np.cumsum(groups.runs)
    last -= 1
    last = np.take(last, order)
    b_of = _pool_buckets(counts, buckets)
    # The destinations of each bucket in increasing order, from one stable sort (a radix sort on
    # uint8) rather than a scan of all destinations per bucket.
    by_bucket = np.argsort(b_of, kind="stable")
    sizes = np.bincount(b_of, minlength=buckets).tolist()
    rows = np.empty(num_dest, np.int64)
    rows[by_bucket] = np.arange(num_dest, dtype=np.int64)
    out: dict[str, np.ndarray] = {}
    pos = 0
    for b in range(buckets):
        ds = by_bucket[pos: pos + sizes[b]]
        end = np.take(last, ds)
        if b == 0:  # one source each: its own row, no padding
            out[tables.buckets[0]] = np.take(groups.sources, end).reshape(-1, 1)
        else:
            j = np.take(counts, ds)
            np.subtract(end, j, out=j)  # the row before the first source
            j = j[:, None] + np.arange(1, (1 << b) + 1, dtype=np.int64)[None, :]
            np.minimum(j, end[:, None], out=j)
            out[tables.buckets[b]] = np.take(groups.sources, j)
        pos += sizes[b]
    out[tables.order] = rows
    return out


def _pool_buckets(counts: np.ndarray, buckets: int) -> np.ndarray:
    """Bucket uint8[D] of destinations with ``counts`` int64[D] (>= 1) sources: ceil(log2 c), capped at
    ``buckets - 1``."""
    if buckets > 21:  # a table would be large: compute it
        # ceil(log2 c) for c >= 1 is the bit length of c - 1, which frexp gives exactly as its exponent.
        b_of = np.frexp((counts - 1).astype(np.float64))[1]
        return np.minimum(b_of, buckets - 1).astype(np.uint8)
    return np.take(_bucket_table(buckets), np.minimum(counts - 1, 1 << (buckets - 1)))


@functools.lru_cache(maxsize=8)
def _bucket_table(buckets: int) -> np.ndarray:
    """uint8[2**(buckets - 1) + 1]: entry c - 1 is the bucket of a destination with c sources."""
    c = np.arange(1, (1 << (buckets - 1)) + 2, dtype=np.int64)
    table = np.minimum(np.frexp((c - 1).astype(np.float64))[1], buckets - 1).astype(np.uint8)
    table.flags.writeable = False
    return table


def build_grid(keys: np.ndarray, padded: Grid, kmap: KernelMap, pool: PoolTables) -> VoxelGrid:
    """One grid from the keys int64[S] of its sources' voxels on ``padded``: its voxels in count
    order, the source → voxel rows, and its kernel maps (``kmap``) and pooling tables (``pool``)."""
    groups = group_keys(keys, padded.cells)
    table = neighbour_table(groups.keys, padded, kmap.neighbours)
    # Rebinding drops the key-order table, so its memory serves the kernel maps' temporaries.
    order, rank, counts, table = count_order(table)
    feeds = conv_tables(table, rank, counts, kmap)
    del table
    feeds.update(pool_tables(groups, order, pool))
    source_rows = np.empty(keys.shape[0], np.int64)
    source_rows[groups.sources] = np.repeat(rank, groups.runs)
    # The keys in the new order, then their coordinates: one int64 per voxel moved, not four.
    return VoxelGrid(key_coords(np.take(groups.keys, order), padded), source_rows, feeds)


def sparse_align(coords: np.ndarray, factor: int, grid: tuple[int, int, int]) -> tuple[np.ndarray, Grid]:
    """The paper's sparse alignment SA: the keys int64[M] of the coarse voxel of each fine voxel.

    coords: int64[M, 4] (batch, x, y, z) at the fine scale, floored by ``factor`` onto the coarse
    ``grid``. The features of a coarse voxel are the max over its fine voxels (its pooling tables).
    """
    coarse = np.empty_like(coords)
    coarse[:, 0] = coords[:, 0]
    for a in (1, 2, 3):  # column by column: ~2x faster than one floor_divide on the [M, 3] slice
        np.floor_divide(coords[:, a], factor, out=coarse[:, a])
    return coord_keys(coarse, grid)


#: The pre-processing paths: "numpy" (the reference, always there) and "compiled" (the C
#: extension, the same feeds bit for bit). "auto" picks compiled when the extension was built.
BACKENDS = ("numpy", "compiled")
#: What to do where the extension is missing: build the package with a C compiler at hand.
_BUILD_HINT = "reinstall scan-lps with a C compiler at hand (gcc, clang or MSVC)"


def compiled_available() -> bool:
    """Whether the compiled path can run (the C extension ``scan.runtime._preprocess_c`` was built)."""
    return importlib.util.find_spec("scan.runtime._preprocess_c") is not None


def resolve_backend(backend: str | None = "auto") -> str:
    """The path that ``backend`` ("auto" or None, "numpy", "compiled") runs: one of ``BACKENDS``.

    Raises ValueError for another name and ImportError for "compiled" without the C extension.
    """
    if backend in (None, "auto"):
        return "compiled" if compiled_available() else "numpy"
    if backend not in BACKENDS:
        raise ValueError(f"pre-processing must be one of auto, {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "compiled" and not compiled_available():
        raise ImportError(f"compiled pre-processing needs the C extension, which this install lacks: {_BUILD_HINT}")
    return backend


def describe_backend(backend: str | None = "auto") -> str:
    """One line saying which pre-processing path ``backend`` runs here, e.g. for ``--info``."""
    try:
        name = resolve_backend(backend)
    except ImportError as e:
        return f"pre-processing: {backend} is not available ({e})"
    if name == "compiled":
        return "pre-processing: compiled (C extension); --pre-processing numpy runs the reference"
    hint = "" if compiled_available() else f" (the compiled path's C extension was not built: {_BUILD_HINT})"
    return f"pre-processing: numpy{hint}"


def _compiled() -> ModuleType:
    """The compiled path's module, imported (and the C extension with it) on first use."""
    from . import preprocess_compiled

    return preprocess_compiled


def _point_stage(points: np.ndarray, batch: np.ndarray | None, config: ScanConfig,
                 fast: ModuleType | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, Grid]:
    """(keep int64[N'], xyz float32[N', 3], point_features float32[N', 7], s-voxel keys int64[N'],
    point batch int64[N'], padded s-grid) of checked points, by ``fast`` (the compiled module) or numpy."""
    if fast is not None:
        return fast.point_pass(points, batch, config)
    keep = crop(points, config)
    kept = np.take(points, keep, axis=0)  # ~2x faster than points[keep] for rows this short
    xyz = np.empty((keep.shape[0], 3), np.float32)
    for a in range(3):  # column by column: ~5x faster than copying the [N, 3] slice at once
        xyz[:, a] = kept[:, a]
    point_batch = np.zeros(keep.shape[0], np.int64) if batch is None else batch[keep]
    keys, padded = point_keys(xyz, None if batch is None else point_batch, config)
    return keep, xyz, point_features(xyz, kept[:, 3], config), keys, point_batch, padded


def _coarse(coords: np.ndarray, factor: int, grid: tuple[int, int, int], *, flatten: bool = False
            ) -> tuple[np.ndarray, Grid]:
    """Keys and padded grid of the coarse cells of int64[M, 4] voxels (the BEV cells with ``flatten``)."""
    if not flatten:
        return sparse_align(coords, factor, grid)
    flattened = coords.copy()
    flattened[:, 3] = 0
    return coord_keys(flattened, grid)


def _numpy_grids(keys: np.ndarray, padded: Grid, config: ScanConfig
                 ) -> tuple[list[np.ndarray], np.ndarray, dict[str, np.ndarray]]:
    """Every grid of a scan from its points' s-voxel keys int64[N] on the padded s-grid ``padded``:
    (voxel coords int64[Mk, 4] per scale, BEV cells int64[MB, 4], the grids' feeds)."""
    scales, feeds = config.scales, {}
    grids: list[VoxelGrid] = []
    for k, sc in enumerate(scales):
        if k == 0:
            pool = points_pool(config)
        else:
            keys, padded = _coarse(grids[-1].coords, sc // scales[k - 1], config.grid_shape(sc))
            pool = chain_pool(config, k)
        grids.append(build_grid(keys, padded, kernel_map(k), pool))
        feeds.update(grids[-1].feeds)
        rows = grids[-1].source_rows
        feeds[point_to_voxel(k)] = rows if k == 0 else np.take(rows, feeds[point_to_voxel(k - 1)])
    last_grid = config.grid_shape(scales[-1])
    keys, padded = _coarse(grids[-1].coords, 1, (last_grid[0], last_grid[1], 1), flatten=True)
    bev = build_grid(keys, padded, kernel_map(BEV), bev_pool(config))
    feeds.update(bev.feeds)
    return [g.coords for g in grids], bev.coords, feeds


def preprocess(points: np.ndarray, config: ScanConfig, *, batch: np.ndarray | None = None,
               backend: str | None = "auto") -> Prepared:
    """Turn one scan (or a batch) into the graph inputs of the contract.

    points: float32[N, >=4] (x, y, z in metres, intensity in [0, 1], extra columns ignored).
    batch: optional int64[N] scan index of each point (training batches); default all 0.
    backend: "auto" (compiled where the C extension was built), "numpy" or "compiled" (``resolve_backend``);
    both give the same output bit for bit.
    Points with a non-finite value or outside [range_min, range_max) are dropped (see ``in_range``).
    """
    fast = _compiled() if resolve_backend(backend) == "compiled" else None
    points = check_points(points)
    if batch is not None:
        batch = check_array(batch, "batch", shape=(points.shape[0],), kind="integer",
                            doc="scan index of each point").astype(np.int64, copy=False)
        if batch.size and batch.min() < 0:
            raise ValueError(f"batch: scan indices must be non-negative, got {int(batch.min())}")
    if fast is not None:
        fast.begin_scan()
    keep, xyz, features, keys, point_batch, padded = _point_stage(points, batch, config, fast)
    grids = _numpy_grids if fast is None else fast.scan_grids
    voxel_coords, bev_coords, feeds = grids(keys, padded, config)
    feeds["point_features"] = features
    feeds["attn_coords"] = voxel_coords[-1][:, 1:].astype(np.float32)

    # Feed dicts in contract order make ONNX feeding and debugging predictable.
    ordered = {n: np.ascontiguousarray(feeds[n]) for n in input_names(config)}
    return Prepared(feeds=ordered, in_range=keep, points_xyz=xyz, batch=point_batch,
                    voxel_coords=voxel_coords, bev_coords=bev_coords[:, :3])
