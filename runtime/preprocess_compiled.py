"""Compiled pre-processing: the same feeds as ``preprocess``'s numpy path, bit for bit.

The loops are a C extension, ``scan.runtime._preprocess_c`` (``runtime/_preprocess_c.c``,
``runtime/preprocess_grid.c``), built when the package is installed with a C compiler at hand;
without one the install goes on and the numpy path runs. The numpy path stays the reference: the
tests run this module against it on the whole oracle corpus.

A scan is one call for its points (``point_pass``: crop, features, s-voxel keys) and three per
grid (``build_grid``): ``grid_group`` groups the sources, ``grid_plan`` looks their neighbours up
and orders the voxels, and returns the layout of every table of the grid in one block (every
size computed in C), ``grid_fill`` writes them all there; Python takes one view per table.
Per grid (``docs/preprocessing.md`` has the design and the figures):

1. a stable LSD radix sort of the sources by key (the same grouping as ``voxel_hash.group_keys``),
   each run of equal consecutive keys sorted as one item;
2. a uint64 occupancy mask per z column of the grid, so that a neighbour's row is its column's
   first row plus a popcount, the neighbour columns through a window of three x steps swept in key
   order, and a bit per offset with a neighbour for each voxel and its count; a counting sort of
   the counts is the contract's order;
3. one pass in key order that writes the pair chunks and the bucket tables, each pair's place
   read off cursors per (offset, count), and pads the chunks;
4. one loop over the destinations for the pooling tables and the coordinates; the source rows
   written by the runs of equal keys, in source order.

A grid whose columns are taller than 64 cells, or with ``MAX_COLUMN_VOXELS`` voxels or more,
uses a merge of the sorted keys instead. A scan's feeds are views into a per-thread block that
later scans reuse once nothing refers to them; the scratch of a grid comes from its other end
(``_Arena``).

Every call is single-threaded (the cores belong to the graph) and releases the GIL, so a
``Predictor`` called from several threads pre-processes scans in parallel.
"""

from __future__ import annotations

import functools
import math
import sys
import threading
from dataclasses import dataclass

import numpy as np

from . import _preprocess_c as _c
from .config import ScanConfig
from .contract import BEV, KernelMap, PoolTables, bev_pool, chain_pool, kernel_map, point_to_voxel, points_pool
from .voxel_hash import Grid, key_deltas, padded_grid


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


def _i64(values) -> np.ndarray:
    """``values`` as a C-contiguous int64 array (the kernels' integer buffers)."""
    return np.ascontiguousarray(values, np.int64)


@functools.lru_cache(maxsize=16)
def _point_constants(config: ScanConfig) -> tuple[tuple, tuple[int, int, int]]:
    """``points_pass``' arguments from ``config`` (the range and voxel size in float32 and float64,
    the range's centre and half size, the intensity unit and switch, the grid and its padded dims),
    and the s-grid's shape."""
    lo32, hi32 = np.asarray(config.range_min, np.float32), np.asarray(config.range_max, np.float32)
    grid = config.grid_shape(1)
    constants = (lo32, hi32, np.asarray(config.range_min, np.float64), np.asarray(config.voxel_size, np.float32),
                 np.asarray(config.voxel_size, np.float64), (lo32 + hi32) / 2, (hi32 - lo32) / 2,
                 float(np.float32(config.intensity_unit)), int(bool(config.use_intensity)), _i64(grid),
                 _i64(padded_grid(grid, 1).dims))
    for c in constants:
        if isinstance(c, np.ndarray):
            c.flags.writeable = False  # shared by every call
    return constants, grid


def point_pass(points: np.ndarray, batch: np.ndarray | None,
               config: ScanConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, Grid]:
    """Crop, features and s-voxel keys of checked float32[N, C] points (``batch``: int64[N] or None).

    Returns (keep int64[N'], xyz float32[N', 3], point_features float32[N', 7], keys int64[N'],
    point_batch int64[N'], the padded s-grid), as ``crop``, ``point_features`` and ``point_keys``.
    """
    points = np.ascontiguousarray(points, np.float32)
    n, c = points.shape
    constants, grid = _point_constants(config)
    # Outputs for every point, the kept ones first (their first rows are returned). Only the
    # features are a feed: the kept rows, coordinates and batch go into results that callers may
    # keep (``PanopticResult``), which must not hold on to the scan's block.
    feats = _arena().take((n, 7), np.float32)
    keep, xyz, keys = np.empty(n, np.int64), np.empty((n, 3), np.float32), np.empty(n, np.int64)
    pbatch = None if batch is None else np.empty(n, np.int64)
    m = _c.points_pass(points, n, c, *constants, None if batch is None else _i64(batch), keep, feats, xyz, keys,
                       pbatch)
    keep, feats, xyz, keys = keep[:m], feats[:m], xyz[:m], keys[:m]
    if pbatch is None:  # one scan: zeros that cost nothing until they are read
        return keep, xyz, feats, keys, np.zeros(m, np.int64), padded_grid(grid, 1)
    pbatch = pbatch[:m]
    # The padded grid counts the scans up to the last one that kept a point, as the numpy path's.
    scans = int(pbatch.max()) + 1 if m else 1
    return keep, xyz, feats, keys, pbatch, padded_grid(grid, scans)


#: Voxels of a grid the column masks take (their voxel and column rows are int32); more use the merge.
MAX_COLUMN_VOXELS = 2**31 - 1


@functools.lru_cache(maxsize=32)
def _params(offsets: tuple[tuple[int, ...], ...], kernel_index: tuple[int, ...],
            dims: tuple[int, int, int]) -> np.ndarray:
    """The kernel offsets (kernel order, components in {-1, 0, 1}, the centre left out) as the C
    entries take them, int64: K, R, the merge's runs, then for the column masks one run per
    neighbour column (its x steps, its y steps, ``valid``: bit d + 1 for each z step d, its first
    offset), each offset's run and z step + 1, and for the merge each offset's key delta and the
    runs of consecutive deltas (first, length); last each offset's kernel index."""
    k = len(offsets)
    delta = key_deltas(list(offsets), dims)
    if k > 32 or np.any(np.diff(delta) <= 0) or any(abs(int(c)) > 1 for o in offsets for c in o):
        raise ValueError(f"compiled pre-processing: kernel offsets must be within one cell, at most 32 and in "
                         f"ascending key order, got {offsets}")
    run_first = np.flatnonzero(np.diff(delta, prepend=delta[0] - 2) != 1)
    steps = np.zeros((k, 3), np.int64)
    steps[:, : len(offsets[0])] = offsets
    col_delta = steps[:, 0] * dims[1] + steps[:, 1]
    fresh = np.diff(col_delta, prepend=col_delta[0] - 1) != 0
    col_first = np.flatnonzero(fresh)
    col_valid = np.add.reduceat(np.left_shift(1, steps[:, 2] + 1), col_first)
    params = np.concatenate([[k, col_first.shape[0], run_first.shape[0]], steps[col_first, 0], steps[col_first, 1],
                             col_valid, col_first, np.cumsum(fresh) - 1, steps[:, 2] + 1, delta, run_first,
                             np.diff(run_first, append=k), kernel_index]).astype(np.int64)
    params.flags.writeable = False
    return params


@dataclass(frozen=True)
class _GridSpec:
    """What a grid's three calls need that does not depend on the scan (``_spec``)."""

    params: np.ndarray  # ``_params``
    dims: np.ndarray  # the padded grid's dims, int64[3]
    cells_per_scan: int
    names: tuple[str, ...]  # the feed names of the layout's views (``grid_plan``), the last three left out
    buckets: int
    factor: int
    flatten: int


@functools.lru_cache(maxsize=64)
def _spec(kmap: KernelMap, pool: PoolTables, dims: tuple[int, int, int], factor: int, flatten: bool) -> _GridSpec:
    """The static part of a grid with kernel map ``kmap`` and pooling tables ``pool`` on a padded
    grid of ``dims``, its sources floored by ``factor`` (0: they are keys)."""
    kernel_index = tuple(i for i in range(len(kmap.offsets)) if i != kmap.centre)
    dims64 = np.array(dims, np.int64)
    dims64.flags.writeable = False
    return _GridSpec(_params(tuple(kmap.neighbours), kernel_index, dims), dims64, math.prod(dims),
                     (kmap.pairs, kmap.chunk_offset, *kmap.buckets, *pool.buckets, pool.order), len(pool.buckets),
                     factor, int(flatten))


@functools.lru_cache(maxsize=16)
def _scan_specs(config: ScanConfig) -> tuple[_GridSpec, ...]:
    """The grids of a scan of ``config``: its scales, then the BEV grid."""
    scales, specs = config.scales, []
    for k, sc in enumerate(scales):
        pool = chain_pool(config, k) if k else points_pool(config)
        dims = padded_grid(config.grid_shape(sc), 1).dims
        specs.append(_spec(kernel_map(k), pool, dims, sc // scales[k - 1] if k else 0, False))
    gx, gy, _ = config.grid_shape(scales[-1])
    specs.append(_spec(kernel_map(BEV), bev_pool(config), padded_grid((gx, gy, 1), 1).dims, 1, True))
    return tuple(specs)


def build_grid(sources: np.ndarray, padded: Grid, kmap: KernelMap, pool: PoolTables, *, factor: int = 0,
               flatten: bool = False, finer_rows: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """One grid, as ``preprocess.build_grid``: (coords int64[M, 4] in count order, source_rows
    int64[S], feeds, the points' rows int64[P]).

    sources: the keys int64[S] of its sources' voxels on ``padded`` (``factor`` 0), or the finer
    grid's voxels int64[S, 4] (batch, x, y, z), floored by ``factor`` onto ``padded`` (z dropped with
    ``flatten``: the BEV cells). finer_rows: int64[P] each point's row at the finer grid, whose
    rows here are the last output (empty without it).
    """
    return _grid(sources, _spec(kmap, pool, padded.dims, factor, flatten), padded.cells, finer_rows)


def _grid(sources: np.ndarray, spec: _GridSpec, cells: int, finer_rows: np.ndarray | None
          ) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """``build_grid`` of a grid of ``spec`` with ``cells`` cells over its scans."""
    arena, n, params = _arena(), sources.shape[0], spec.params
    mark = arena.top
    groups_bytes, sort_bytes = _c.grid_scratch(n, spec.factor)
    groups, grouped = arena.temp((groups_bytes,), np.uint8), arena.top
    work_bytes = _c.grid_group(sources, n, spec.factor, spec.flatten, spec.dims, cells, params, spec.buckets,
                               MAX_COLUMN_VOXELS, groups, arena.temp((sort_bytes,), np.uint8))
    arena.release(grouped)  # the sort's scratch: the lookup's work takes its place
    work, layout = arena.temp((work_bytes,), np.uint8), np.empty(1 + 3 * (len(spec.names) + 3), np.int64)
    _c.grid_plan(groups, params, 0 if finer_rows is None else finer_rows.shape[0], work, layout)
    lay = layout.tolist()
    out = arena.take((lay[0],), np.uint8)
    _c.grid_fill(groups, work, params, out, finer_rows)
    arena.release(mark)
    views = [np.ndarray((rows, cols) if cols else (rows,), np.int64, out, at)
             for at, rows, cols in zip(lay[1::3], lay[2::3], lay[3::3])]
    return views[-3], views[-2], dict(zip(spec.names, views)), views[-1]


def scan_grids(keys: np.ndarray, padded: Grid, config: ScanConfig
               ) -> tuple[list[np.ndarray], np.ndarray, dict[str, np.ndarray]]:
    """Every grid of a scan from its points' s-voxel keys int64[N] on the padded s-grid ``padded``:
    (voxel coords int64[Mk, 4] per scale, BEV cells int64[MB, 4], the grids' feeds), as the numpy
    path's ``preprocess._numpy_grids``. A coarse grid takes its scans from the finer grid (every grid
    holds a voxel of every scan that kept a point), so no pass over the batch column is needed."""
    *specs, bev_spec = _scan_specs(config)
    scans = padded.cells // specs[0].cells_per_scan
    feeds, voxel_coords, sources, rows = {}, [], keys, None
    for k, spec in enumerate(specs):
        scans = scans if sources.shape[0] else 1
        coords, source_rows, grid_feeds, p2v = _grid(sources, spec, scans * spec.cells_per_scan, rows)
        feeds.update(grid_feeds)
        rows = p2v if k else source_rows
        feeds[point_to_voxel(k)] = rows
        voxel_coords.append(coords)
        sources = coords
    scans = scans if sources.shape[0] else 1
    bev, _, bev_feeds, _ = _grid(sources, bev_spec, scans * bev_spec.cells_per_scan, None)
    feeds.update(bev_feeds)
    return voxel_coords, bev, feeds
