"""Compiled pre-processing: the same feeds as ``preprocess``'s numpy path, bit for bit.

The loops are a C extension, ``scan.runtime._preprocess_c`` (``runtime/_preprocess_c.c``), built
when the package is installed with a C compiler at hand; without one the install goes on and the
numpy path runs. This module allocates every output with numpy and hands the kernels their memory
(the extension needs no numpy headers to build). The numpy path stays the reference: the tests run
this module against it on the whole oracle corpus.

Per grid the numpy path makes about forty passes over memory; here each grid is a few loops
(``docs/preprocessing.md`` has the design and the figures):

1. a stable LSD radix sort of the sources by key (the same grouping as ``voxel_hash.group_keys``),
   each run of equal consecutive keys sorted as one item (``group``);
2. a uint64 occupancy mask per z column of the grid, so that a neighbour's row is its column's
   first row plus a popcount, the neighbour columns through a window of three x steps swept in key
   order, and a bit per offset with a neighbour for each voxel and its count (``columns``); a
   counting sort of the counts is the contract's order;
3. one pass in key order that writes the pair chunks and the bucket tables, each pair's place
   read off cursors per (offset, count), and pads the chunks (``column_pairs``);
4. one loop over the destinations for the pooling tables, the source rows and the coordinates
   (``pool``).

A grid whose columns are taller than 64 cells, or with 2**31 - 1 voxels or more, uses a merge of
the sorted keys instead (``neighbours_merge``, ``pair_tables``). A scan's feeds are
views into a per-thread block that later scans reuse once nothing refers to them; the
temporaries of a grid come from its other end (``_Arena``).

Every kernel is single-threaded (the cores belong to the graph) and releases the GIL, so a
``Predictor`` called from several threads pre-processes scans in parallel.
"""

from __future__ import annotations

import functools
import math
import sys
import threading

import numpy as np

from . import _preprocess_c as _c
from .config import ScanConfig
from .contract import KernelMap, PoolTables
from .voxel_hash import Grid, group_keys, key_deltas, padded_grid


class _Arena:
    """This thread's memory for one scan's feeds, reused by a later scan once nothing refers to it.

    Each scan's feeds are views into one block (``take``, from its start); ``begin`` starts a scan
    in the same block when no view of it is alive any more (the caller dropped the last scan's
    feeds), else in a new one. The temporaries of a grid come from the block's other end
    (``temp``) and go back with ``release``, so the block is as large as the feeds plus the largest
    grid's temporaries. Fresh memory costs a page fault per 4 KiB page on first touch (on the VMs
    measured, about as much as the pre-processing itself), and the allocator hands large blocks
    back to the system after every scan; a block a scan fits in and that stays is faulted in once.
    """

    def __init__(self) -> None:
        self.block = np.empty(0, np.uint8)
        self.used = 0  # bytes taken from the start
        self.top = 0  # bytes taken from the end
        self.wanted = 0

    def begin(self) -> None:
        """Start a scan: reuse the block if nothing else refers to it and the last scan fitted."""
        # References: this attribute and getrefcount's own argument. Any view of the block is a third.
        if sys.getrefcount(self.block) > 2 or self.block.shape[0] < self.wanted:
            self.block = np.empty(-(-max(self.wanted, self.block.shape[0]) // 64) * 64, np.uint8)
        self.used = self.top = self.wanted = 0

    def take(self, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """An uninitialised array of ``shape`` and ``dtype`` for this scan (a view into the block;
        a plain array when the block is full, and the next scan gets a block that fits)."""
        nbytes = math.prod(shape) * _itemsize(dtype)
        start = -(-self.used // 64) * 64
        # ``used`` and ``top`` count what the scan asked for, also past the block's end, so
        # ``wanted`` is its need.
        self.used = start + nbytes
        self.wanted = max(self.wanted, self.used + self.top)
        if self.used + self.top > self.block.shape[0]:
            return np.empty(shape, dtype)
        return np.ndarray(shape, dtype, self.block, start)  # a view: its base is the block

    def temp(self, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """As ``take``, for a temporary: from the block's end, until ``release``."""
        nbytes = math.prod(shape) * _itemsize(dtype)
        self.top += -(-nbytes // 64) * 64
        self.wanted = max(self.wanted, -(-self.used // 64) * 64 + self.top)
        start = self.block.shape[0] - self.top
        if start < self.used:
            return np.empty(shape, dtype)
        return np.ndarray(shape, dtype, self.block, start)

    def release(self, mark: int) -> None:
        """Hand back the temporaries taken since ``top`` was ``mark``: the caller holds none of them
        any more (later ones overwrite them)."""
        self.top = mark


_local = threading.local()


@functools.lru_cache(maxsize=16)
def _itemsize(dtype: type) -> int:
    """Bytes per item of ``dtype`` (``np.dtype`` costs about as much as taking the view)."""
    return np.dtype(dtype).itemsize


def _arena() -> _Arena:
    """This thread's block for a scan."""
    arena = getattr(_local, "arena", None)
    if arena is None:
        arena = _local.arena = _Arena()
    return arena


def begin_scan() -> None:
    """Start the feeds of a scan in this thread's arena (``_Arena.begin``)."""
    _arena().begin()


def gather(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``np.take(table, rows)`` of int64[T] and int64[N] arrays into the scan's arena (an IndexError
    for a row out of range)."""
    out = _arena().take(rows.shape, np.int64)
    _c.gather(_i64(table), table.shape[0], _i64(rows), rows.shape[0], out)
    return out


def _i64(values) -> np.ndarray:
    """``values`` as a C-contiguous int64 array (the kernels' integer buffers)."""
    return np.ascontiguousarray(values, np.int64)


def point_pass(points: np.ndarray, batch: np.ndarray | None,
               config: ScanConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, Grid]:
    """Crop, features and s-voxel keys of checked float32[N, C] points (``batch``: int64[N] or None).

    Returns (keep int64[N'], xyz float32[N', 3], point_features float32[N', 7], keys int64[N'],
    point_batch int64[N'], the padded s-grid), as ``crop``, ``point_features`` and ``point_keys``.
    """
    points = np.ascontiguousarray(points, np.float32)
    n, c = points.shape
    lo32, hi32 = np.asarray(config.range_min, np.float32), np.asarray(config.range_max, np.float32)
    vs32 = np.asarray(config.voxel_size, np.float32)
    grid = config.grid_shape(1)
    dims = padded_grid(grid, 1).dims
    # Outputs for every point, the kept ones first (their first rows are returned). Only the
    # features are a feed: the kept rows, coordinates and batch go into results that callers may
    # keep (``PanopticResult``), which must not hold on to the scan's block.
    feats = _arena().take((n, 7), np.float32)
    keep, xyz = np.empty(n, np.int64), np.empty((n, 3), np.float32)
    keys, pbatch = np.empty(n, np.int64), np.empty(n, np.int64)
    m = _c.points_pass(points, n, c, lo32, hi32, np.asarray(config.range_min, np.float64), vs32,
                       np.asarray(config.voxel_size, np.float64), (lo32 + hi32) / 2, (hi32 - lo32) / 2,
                       float(np.float32(config.intensity_unit)), int(bool(config.use_intensity)), _i64(grid),
                       _i64(dims), None if batch is None else _i64(batch), keep, feats, xyz, keys, pbatch)
    keep, feats, xyz, keys, pbatch = keep[:m], feats[:m], xyz[:m], keys[:m], pbatch[:m]
    # The padded grid counts the scans up to the last one that kept a point, as the numpy path's.
    scans = int(pbatch.max()) + 1 if batch is not None and m else 1
    return keep, xyz, feats, keys, pbatch, padded_grid(grid, scans)


def coarse_keys(coords: np.ndarray, factor: int, grid: tuple[int, int, int], scans: int, *,
                flatten: bool = False) -> tuple[np.ndarray, Grid]:
    """Keys int64[M] of the cells of ``grid`` (GX, GY, GZ) holding (batch, x, y, z) int64[M, 4]
    voxels floored by ``factor`` (z dropped with ``flatten``), and the padded grid, as
    ``preprocess.sparse_align`` and ``voxel_hash.coord_keys`` give them. scans: the finer grid's
    scans (its padded grid's), which are the voxels' largest batch + 1 (every grid holds a voxel
    of every scan that kept a point), so no pass over the batch column is needed."""
    coords = _i64(coords)
    m = coords.shape[0]
    padded = padded_grid(grid, scans if m else 1)
    keys = np.empty(m, np.int64)
    _c.coarse_keys(coords, m, int(factor), _i64(padded.dims), int(flatten), keys)
    return keys, padded


#: Voxels of a grid the column masks take (their voxel and column rows are int32); more use the merge.
MAX_COLUMN_VOXELS = 2**31 - 1


def _grouped(keys: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sorted unique keys, sources, runs) of int64[S] keys in [0, cells), as ``group_keys``."""
    n = keys.shape[0]
    if max(cells - 1, 1).bit_length() + max(n - 1, 0).bit_length() > 62:  # (key, index) overflows int64
        groups = group_keys(keys, cells)
        return groups.keys, groups.sources, groups.runs
    arena = _arena()
    # ``group`` writes up to three items past the last source.
    uniq, sources, runs = arena.temp((n,), np.int64), arena.temp((n + 3,), np.int64), arena.temp((n,), np.int64)
    mark = arena.top
    m = _c.group(_i64(keys), n, max(cells, 1), uniq, sources, runs, arena.temp((3 * n + 1,), np.int64))
    arena.release(mark)
    return uniq[:m], sources[:n], runs[:m]


@functools.lru_cache(maxsize=32)
def _runs(offsets: tuple[tuple[int, ...], ...], dims: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """The kernel offsets (kernel order, components in {-1, 0, 1}) grouped for the two lookups.

    For the merge: runs of consecutive key deltas (``delta``, ``run_first``, ``run_len``). For the
    column masks: one run per neighbour column (``col_dxy``: its x steps then its y steps,
    ``col_valid``: bit d + 1 for each z step d, ``col_first``: its first offset), and each offset's
    run and z step + 1 (``run_of``, ``step_of``).
    """
    k = len(offsets)
    delta = key_deltas(list(offsets), dims)
    if k > 255 or np.any(np.diff(delta) <= 0) or any(abs(int(c)) > 1 for o in offsets for c in o):
        raise ValueError(f"compiled pre-processing: kernel offsets must be within one cell, fewer than "
                         f"256 and in ascending key order, got {offsets}")
    run_first = np.flatnonzero(np.diff(delta, prepend=delta[0] - 2) != 1)
    steps = np.zeros((k, 3), np.int64)
    steps[:, : len(offsets[0])] = offsets
    col_delta = steps[:, 0] * dims[1] + steps[:, 1]
    col_first = np.flatnonzero(np.diff(col_delta, prepend=col_delta[0] - 1) != 0)
    if k > 32:
        raise ValueError(f"compiled pre-processing: at most 32 kernel offsets, got {k}")
    out = {"delta": delta, "run_first": run_first, "run_len": np.diff(run_first, append=k),
           "run_of": np.cumsum(np.diff(col_delta, prepend=col_delta[0] - 1) != 0) - 1, "step_of": steps[:, 2] + 1,
           "col_first": col_first, "col_dxy": np.concatenate([steps[col_first, 0], steps[col_first, 1]]),
           "col_valid": np.add.reduceat(np.left_shift(1, steps[:, 2] + 1), col_first).astype(np.int64)}
    for v in out.values():
        v.flags.writeable = False
    return out



def _count_order(counts: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The contract's order from neighbour counts uint8[M] in [0, K]: a stable counting sort.
    Returns (order int64[M], rank int64[M], hist int64[K + 1] voxels per count)."""
    m, tmp = counts.shape[0], _arena().temp
    order, rank, hist = tmp((m,), np.int64), tmp((m,), np.int64), np.empty(k + 1, np.int64)
    _c.count_order(counts, m, k, order, rank, hist)
    return order, rank, hist


def _chunks(per_offset: np.ndarray, n_pairs: int, k: int, pair_chunk_size) -> tuple[int, np.ndarray, np.ndarray]:
    """(Q, chunks int64[K], chunk_ends int64[K]) of the pairs per offset int64[K]: each offset's
    pairs in chunks of Q, its chunks ending at flat row chunk_ends[o]."""
    q = pair_chunk_size(n_pairs, k)
    chunks = -(-per_offset // q)
    return q, chunks, np.cumsum(chunks) * q


def _merge_tables(uniq: np.ndarray, runs: dict[str, np.ndarray], k: int,
                  pair_chunk_size) -> tuple[np.ndarray, ...]:
    """``_kernel_tables`` by a merge of the sorted keys (any grid)."""
    m = uniq.shape[0]
    rows, offs = np.empty(m * k, np.int32), np.empty(m * k, np.uint8)
    counts, per_offset = np.empty(m, np.int64), np.empty(k, np.int64)
    n_pairs = _c.neighbours_merge(uniq, m, runs["delta"], k, runs["run_first"], runs["run_len"],
                                  runs["run_first"].shape[0], rows, offs, counts, per_offset)
    order, rank, hist = _count_order(counts.astype(np.uint8), k)  # K < 256 (``_runs``)
    q, chunks, chunk_ends = _chunks(per_offset, n_pairs, k, pair_chunk_size)
    pairs = _arena().take((int(chunk_ends[-1]),), np.int64)
    product = _arena().take((n_pairs,), np.int64)
    _c.pair_tables(rows, offs, n_pairs, counts, order, rank, m, chunk_ends - chunks * q, chunk_ends, k, pairs,
                   product)
    return pairs, q, chunks, product, hist, order, rank


def _column_tables(uniq: np.ndarray, padded: Grid, runs: dict[str, np.ndarray], k: int,
                   pair_chunk_size) -> tuple[np.ndarray, ...]:
    """``_kernel_tables`` through the z-column occupancy masks (columns of 3 to 64 cells)."""
    arena = _arena()
    m, n_runs, tmp = uniq.shape[0], runs["col_first"].shape[0], arena.temp
    col_start, col_mask, near = tmp((m + 1,), np.int64), tmp((m + 1,), np.uint64), tmp((m * n_runs,), np.int32)
    bits_of, counts = tmp((m,), np.uint32), tmp((m,), np.uint8)
    voxel_col, voxel_z, by_count = tmp((m,), np.int32), tmp((m,), np.uint8), np.empty((k, k + 1), np.int64)
    gy, mark = padded.dims[1], arena.top
    n_col = _c.columns(uniq, m, padded.dims[2], runs["col_dxy"], n_runs, runs["col_valid"], runs["col_first"], k,
                       col_start, col_mask, near, bits_of, counts, voxel_col, voxel_z, by_count,
                       tmp((m + 1,), np.int64), gy, tmp((3 * (gy + 2),), np.int32))
    arena.release(mark)  # the lines and the window
    order, rank, hist = _count_order(counts, k)
    per_offset = by_count.sum(axis=1)
    n_pairs = int(per_offset.sum())
    q, chunks, chunk_ends = _chunks(per_offset, n_pairs, k, pair_chunk_size)
    pairs, product = arena.take((int(chunk_ends[-1]),), np.int64), arena.take((n_pairs,), np.int64)
    _c.column_pairs(col_start, col_mask, near, n_col, n_runs, voxel_col, voxel_z, bits_of, counts, rank, m,
                    runs["run_of"], runs["step_of"], k, by_count, hist, chunk_ends - chunks * q, per_offset, chunk_ends,
                    pairs, pairs.shape[0], product, n_pairs)
    return pairs, q, chunks, product, hist, order, rank


def _kernel_tables(uniq: np.ndarray, padded: Grid, offsets: tuple[tuple[int, ...], ...],
                   pair_chunk_size) -> tuple[np.ndarray, ...]:
    """(pairs int64[B * Q], Q, per_offset chunks int64[K], product int64[P], hist int64[K + 1],
    order int64[M], rank int64[M]) of sorted unique keys ``uniq`` on ``padded``: by column masks
    where the grid allows, else by a merge."""
    runs = _runs(offsets, padded.dims)
    gz = padded.dims[2]
    if 3 <= gz <= 64 and uniq.shape[0] < MAX_COLUMN_VOXELS:
        return _column_tables(uniq, padded, runs, len(offsets), pair_chunk_size)
    return _merge_tables(uniq, runs, len(offsets), pair_chunk_size)


def _pool_sizes(runs: np.ndarray, buckets: int) -> np.ndarray:
    """Destinations int64[buckets] per pooling bucket of the groups with runs int64[G] sources (called
    right after the grouping, while ``runs`` is in cache)."""
    sizes = np.empty(buckets, np.int64)
    _c.pool_sizes(runs, runs.shape[0], buckets, sizes)
    return sizes


def _pool_tables(uniq: np.ndarray, sources: np.ndarray, runs: np.ndarray, sizes: np.ndarray, order: np.ndarray,
                 padded: Grid, pool: PoolTables) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """``preprocess.pool_tables`` of the grouped sources (sorted keys int64[G], sources int64[S], runs
    int64[G], ``_pool_sizes``) into the destinations ``order`` int64[G] (the groups in the new order),
    with each source's destination and the destinations' coordinates, in the scan's arena:
    (coords int64[G, 4], source_rows int64[S], pooling feeds)."""
    buckets, g, arena = len(pool.buckets), runs.shape[0], _arena()
    n_flat = int(np.sum(sizes << np.arange(buckets)))
    flat, pool_rows = arena.take((n_flat,), np.int64), arena.take((g,), np.int64)
    source_rows, coords = arena.take((sources.shape[0],), np.int64), arena.take((g, 4), np.int64)
    _c.pool(sources, sources.shape[0], runs, g, order, sizes, buckets, flat, n_flat, pool_rows,
            arena.temp((g,), np.int64), uniq, _i64(padded.dims), source_rows, coords)
    feeds, start = {}, 0
    for b, name in enumerate(pool.buckets):
        n = int(sizes[b]) << b
        feeds[name] = flat[start: start + n].reshape(-1, 1 << b)
        start += n
    feeds[pool.order] = pool_rows
    return coords, source_rows, feeds


@functools.lru_cache(maxsize=64)
def _chunk_kernels(kmap: KernelMap) -> np.ndarray:
    """The kernel index int64[K] (the centre left out) of each neighbour offset of ``kmap``."""
    kernel_index = np.arange(len(kmap.offsets) - 1, dtype=np.int64)
    kernel_index[kernel_index >= kmap.centre] += 1
    kernel_index.flags.writeable = False
    return kernel_index


def build_grid(keys: np.ndarray, padded: Grid, kmap: KernelMap, pool: PoolTables,
               pair_chunk_size) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One grid from the keys int64[S] of its sources' voxels on ``padded``, as
    ``preprocess.build_grid``: (coords int64[M, 4] in count order, source_rows int64[S], feeds).

    pair_chunk_size: ``preprocess.pair_chunk_size`` (passed in: that module imports this one).
    """
    mark = _arena().top
    uniq, sources, runs = _grouped(keys, padded.cells)
    sizes = _pool_sizes(runs, len(pool.buckets))
    neighbours = tuple(kmap.neighbours)
    k = len(neighbours)
    pairs, q, chunks, product, hist, order, _ = _kernel_tables(uniq, padded, neighbours, pair_chunk_size)
    feeds: dict[str, np.ndarray] = {kmap.pairs: pairs.reshape(-1, q),
                                    kmap.chunk_offset: np.repeat(_chunk_kernels(kmap), chunks)}
    start = 0
    for j in range(1, k + 1):
        n = int(hist[j]) * j
        feeds[kmap.buckets[j - 1]] = product[start: start + n].reshape(-1, j)
        start += n
    coords, source_rows, pool_feeds = _pool_tables(uniq, sources, runs, sizes, order, padded, pool)
    feeds.update(pool_feeds)
    _arena().release(mark)  # the grid's temporaries
    return coords, source_rows, feeds
