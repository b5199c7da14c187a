"""Compiled pre-processing (numba): the same feeds as ``preprocess``'s numpy path, bit for bit.

Imported only when the compiled path runs (``preprocess(..., backend="compiled")``), so that
``import scan.runtime`` never loads numba. The numpy path stays the reference: the tests run this
module against it on the whole oracle corpus.

Per grid the numpy path makes about forty passes over memory; here each grid is a few loops
(``docs/preprocessing.md`` has the design and the figures):

1. a stable LSD radix sort of the sources by key (the same grouping as ``voxel_hash.group_keys``);
2. a uint64 occupancy mask per z column of the grid, so that a neighbour's row is its column's
   first row plus a popcount (``_columns``), and one pass that gives each voxel a bit per offset
   with a neighbour and its count (``_column_counts``); a counting sort of the counts is the
   contract's order;
3. one pass in key order that writes the pair chunks and the bucket tables, each pair's place
   read off cursors per (offset, count) (``_column_pairs``);
4. one loop each for the pooling tables, the source rows and the coordinates.

A grid whose columns are too tall or too many for the masks uses a merge of the sorted keys
instead (``_neighbours_merge``, ``_pair_tables``). A scan's feeds are views into a per-thread
block that later scans reuse once nothing refers to them (``_Arena``).

Every kernel is single-threaded (the cores belong to the graph) and releases the GIL, so a
``Predictor`` called from several threads pre-processes scans in parallel. Compiled code is cached
on disk (``cache=True``): next to this file when that is writable, else in numba's user cache
folder (``NUMBA_CACHE_DIR`` overrides both); with no writable place it compiles in memory.
"""

from __future__ import annotations

import functools
import logging
import math
import sys
import threading
import warnings

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from .config import ScanConfig
from .contract import KernelMap, PoolTables
from .voxel_hash import Grid, _scratch_grid, group_keys, key_deltas, padded_grid

logger = logging.getLogger(__name__)


def _jit(func):
    """``numba.njit`` with the on-disk cache when a cache folder is usable, else without it."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", numba.NumbaWarning)
            return numba.njit(cache=True, nogil=True, error_model="numpy")(func)
    except RuntimeError as e:  # numba found no writable cache location for this file
        logger.warning("numba cannot cache the compiled pre-processing (%s); it compiles on every start", e)
        return numba.njit(nogil=True, error_model="numpy")(func)


@_jit
def _crop(points, lo32, hi32):  # pragma: no cover - compiled
    """``preprocess.crop``: int64[N'] indices of the points with finite values inside [lo, hi)."""
    n = points.shape[0]
    keep = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        ok = np.isfinite(points[i, 3])
        for a in range(3):
            v = points[i, a]
            ok &= (v >= lo32[a]) & (v < hi32[a]) & np.isfinite(v)
        keep[m] = i
        m += ok
    return keep[:m].copy()


@_jit
def _points_pass(points, keep, lo32, lo64, vs32, vs64, centre, half, intensity_unit, use_intensity,
                 grid, dims, batch, has_batch, feats):  # pragma: no cover - compiled
    """Point features and s-voxel keys of the kept points ``keep`` int64[N'] of float32[N, C].

    Writes the features float32[N', 7] into ``feats``; returns (xyz float32[N', 3], feats, keys
    int64[N'], point_batch int64[N']).
    The float operations are ``point_features``' and ``voxel_hash.point_keys``' one by one (float32
    for the features, float64 for the keys), in loops over contiguous columns that LLVM vectorises.
    """
    m = keep.shape[0]
    xyz = np.empty((m, 3), np.float32)
    col = np.empty(m, np.float32)
    out = np.empty(m, np.float32)
    out2 = np.empty(m, np.float32)
    key = np.zeros(m, np.float64)
    half32 = np.float32(0.5)
    for a in range(3):
        for r in range(m):
            col[r] = points[keep[r], a]
        c, h, lo, vs, lo_d, vs_d = centre[a], half[a], lo32[a], vs32[a], lo64[a], vs64[a]
        top = np.float64(grid[a] - 1)
        scale = np.float64(dims[a]) if a else 0.0
        for r in range(m):
            v = col[r]
            out[r] = (v - c) / h
            rel = (v - lo) / vs
            out2[r] = (rel - np.floor(rel)) - half32
            cell = np.floor((np.float64(v) - lo_d) / vs_d)
            key[r] = key[r] * scale + (min(max(cell, 0.0), top) + 1.0)
        for r in range(m):
            xyz[r, a] = col[r]
            feats[r, a] = out[r]
            feats[r, 4 + a] = out2[r]
    for r in range(m):
        t = points[keep[r], 3] * intensity_unit
        # np.clip's order of tests: -0.0 stays -0.0.
        t = np.float32(0.0) if t < 0 else t
        feats[r, 3] = (np.float32(1.0) if t > 1 else t) if use_intensity else np.float32(0.0)
    keys = np.empty(m, np.int64)
    pbatch = np.zeros(m, np.int64)
    cells = np.int64(dims[0]) * dims[1] * dims[2]
    for r in range(m):
        keys[r] = np.int64(key[r])
    if has_batch:
        for r in range(m):
            pbatch[r] = batch[keep[r]]
            keys[r] += pbatch[r] * cells
    return xyz, feats, keys, pbatch


@_jit
def _group(keys, cells):  # pragma: no cover - compiled
    """Sources int64[S] keys in [0, cells) grouped by key: (sorted unique keys int64[M], sources
    int64[S] sorted by key and by index within a key, runs int64[M]).

    An LSD radix sort (digits of at most 12 bits, all histograms from one read) of (key, index)
    packed into one int64, so each key's sources keep their index order, as a stable sort would.
    """
    n = keys.shape[0]
    shift = 0
    while (np.int64(1) << shift) < n:
        shift += 1
    bits = 1
    while (np.int64(1) << bits) < cells:
        bits += 1
    passes = (bits + 11) // 12
    width = (bits + passes - 1) // passes
    mask = (np.int64(1) << width) - 1
    count = np.zeros((passes, (1 << width) + 1), np.int64)
    packed = np.empty(n, np.int64)
    for i in range(n):
        packed[i] = (keys[i] << shift) | i
        for p in range(passes):
            count[p, ((keys[i] >> (p * width)) & mask) + 1] += 1
    other = np.empty(n, np.int64)
    for p in range(passes):
        for d in range(1 << width):
            count[p, d + 1] += count[p, d]
        digit_shift = shift + p * width
        for i in range(n):
            d = (packed[i] >> digit_shift) & mask
            j = count[p, d]
            count[p, d] = j + 1
            other[j] = packed[i]
        packed, other = other, packed
    index_mask = (np.int64(1) << shift) - 1
    m = 0
    previous = -1
    for i in range(n):
        k = packed[i] >> shift
        m += k != previous
        previous = k
    uniq = np.empty(m, np.int64)
    runs = np.zeros(m, np.int64)
    g = -1
    previous = -1
    for i in range(n):
        k = packed[i] >> shift
        if k != previous:
            g += 1
            uniq[g] = k
            previous = k
        runs[g] += 1
        other[i] = packed[i] & index_mask
    return uniq, other, runs


@intrinsic
def _popcount(typingctx, x):  # pragma: no cover - compiled
    """The number of set bits of a uint64 (LLVM's ctpop: one instruction where the CPU has it)."""
    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return types.uint64(types.uint64), codegen


@intrinsic
def _ctz(typingctx, x):  # pragma: no cover - compiled
    """The number of trailing zero bits of a non-zero uint64 (LLVM's cttz)."""
    def codegen(context, builder, signature, args):
        return builder.cttz(args[0], ir.Constant(ir.IntType(1), 1))

    return types.uint64(types.uint64), codegen


@_jit
def _columns(keys, gz, run_delta, lut):  # pragma: no cover - compiled
    """The z columns of sorted unique keys int64[M] and their neighbour columns.

    A column is a (batch, x, y) line of the padded grid: ``gz`` (<= 64) cells, one bit each in a
    uint64 occupancy mask. The row of the voxel at z in a column is the column's first row plus
    the set bits below z. run_delta: int64[R] column key difference of each neighbour column;
    lut: int32 scratch of -1 over all columns of the grid (left all -1 again). Returns (col_start
    int64[C + 1], col_mask uint64[C + 1] (column C is empty: where a missing neighbour points),
    voxel_col int64[M], z int64[M] of each voxel, neighbour columns int64[C, R]).
    """
    m = keys.shape[0]
    n_col = 0
    previous = -1
    for i in range(m):
        ck = keys[i] // gz
        n_col += ck != previous
        previous = ck
    col_key = np.empty(n_col, np.int64)
    col_start = np.zeros(n_col + 1, np.int64)
    col_mask = np.zeros(n_col + 1, np.uint64)
    voxel_col = np.empty(m, np.int64)
    z = np.empty(m, np.int64)
    c = -1
    previous = -1
    for i in range(m):
        ck = keys[i] // gz
        if ck != previous:
            c += 1
            col_key[c] = ck
            col_start[c] = i
            previous = ck
        z[i] = keys[i] - ck * gz
        col_mask[c] |= np.uint64(1) << np.uint64(z[i])
        voxel_col[i] = c
    for j in range(n_col):
        lut[col_key[j]] = j
    near = np.empty((n_col, run_delta.shape[0]), np.int64)
    for j in range(n_col):
        for r in range(run_delta.shape[0]):
            x = lut[col_key[j] + run_delta[r]]
            near[j, r] = x if x >= 0 else n_col
    for j in range(n_col):
        lut[col_key[j]] = -1
    return col_start, col_mask, voxel_col, z, near


@_jit
def _column_counts(col_mask, voxel_col, z, near, run_valid, run_first, kk):  # pragma: no cover - compiled
    """Which offsets of each voxel have a neighbour, from ``_columns``: (bits uint32[M], bit o for
    offset o; counts int64[M]; by_count int64[K, K + 1], entry [o, c] the pairs of offset o whose
    output voxel has c neighbours).

    run_valid / run_first: int64[R], a 3-bit mask of each run's z steps (bit d + 1 for step d) and
    its first offset (a run is the offsets of one neighbour column, by z step).
    """
    m, n_runs = voxel_col.shape[0], run_valid.shape[0]
    # The cells z - 1, z, z + 1 of a column, packed onto the run's offsets: entry [valid, cells].
    packed = np.zeros((8, 8), np.uint32)
    for valid in range(8):
        for cells in range(8):
            o, bits = 0, 0
            for d in range(3):
                if (valid >> d) & 1:
                    bits |= ((cells >> d) & 1) << o
                    o += 1
            packed[valid, cells] = bits
    bits_of = np.empty(m, np.uint32)
    counts = np.empty(m, np.int64)
    by_count = np.zeros((kk, kk + 1), np.int64)
    for i in range(m):
        below = np.uint64(z[i] - 1)  # the z - 1 cell: a voxel's z is >= 1 (padding)
        c = voxel_col[i]
        nb = np.uint32(0)
        for r in range(n_runs):
            cells = (col_mask[near[c, r]] >> below) & np.uint64(7)
            nb |= packed[run_valid[r], cells] << np.uint32(run_first[r])
        n = np.int64(_popcount(np.uint64(nb)))
        bits_of[i] = nb
        counts[i] = n
        while nb:
            by_count[np.int64(_ctz(np.uint64(nb))), n] += 1
            nb &= nb - np.uint32(1)
    return bits_of, counts, by_count


@_jit
def _column_pairs(col_start, col_mask, voxel_col, z, near, bits_of, counts, rank, run_of, step_of, cursor,
                  product_start, row_start, pairs, product):  # pragma: no cover - compiled
    """Fill pairs int64[B * Q] (offset-major, by output row) and product rows int64[P] (voxel-major
    in the new order, each voxel's pairs by offset), visiting the voxels in key order through the
    columns of ``_columns`` and the offset bits of ``_column_counts``.

    run_of / step_of: int64[K], each offset's run (neighbour column) and z step + 1. The new order
    sorts the voxels by neighbour count, ties in key order, so a pair's place is known in key
    order: cursor int64[K, K + 1] is the next flat pair row of offset o for output voxels with c
    neighbours, and voxel v's product rows start at product_start[c] + (rank[v] - row_start[c]) * c.
    The offsets' padding is left to the caller.
    """
    m = voxel_col.shape[0]
    one = np.uint64(1)
    for v in range(m):
        nb = bits_of[v]
        n = counts[v]
        w = product_start[n] + (rank[v] - row_start[n]) * n
        below = z[v] - 1
        c = voxel_col[v]
        while nb:
            o = np.int64(_ctz(np.uint64(nb)))
            nb &= nb - np.uint32(1)
            j = near[c, run_of[o]]
            mk = col_mask[j]
            row = col_start[j] + np.int64(_popcount(mk & ((one << np.uint64(below + step_of[o])) - one)))
            pos = cursor[o, n]
            cursor[o, n] = pos + 1
            pairs[pos] = rank[row]
            product[w] = pos
            w += 1


@_jit
def _pad_chunks(pairs, base, per_offset, chunk_ends):  # pragma: no cover - compiled
    """Pad each offset's last chunk of ``pairs`` with its last pair (offset o's pairs fill
    base[o] .. base[o] + per_offset[o], its chunks end at chunk_ends[o])."""
    for o in range(base.shape[0]):
        end = base[o] + per_offset[o]
        if per_offset[o]:
            for j in range(end, chunk_ends[o]):
                pairs[j] = pairs[end - 1]


@_jit
def _neighbours_merge(keys, delta, run_first, run_len):  # pragma: no cover - compiled
    """``_neighbours_columns``' output for any grid, by a merge of sorted unique keys int64[M]
    against themselves shifted by each offset's key delta (int64[K], ascending).

    The offsets come in runs of consecutive deltas (a z column of up to three cells), and for each
    run the first key >= key + its first delta only moves forward with the voxel, so each run
    costs one forward search and a branch-free test of its cells. run_first, run_len: int64[R],
    the first offset and length of each run.
    """
    m, kk, n_runs = keys.shape[0], delta.shape[0], run_first.shape[0]
    # A sentinel past the last key ends every search without a bounds test.
    sk = np.empty(m + 4, np.int64)
    sk[:m] = keys
    sk[m:] = np.iinfo(np.int64).max
    rows = np.empty(m * kk, np.int32)
    offsets = np.empty(m * kk, np.uint8)
    counts = np.empty(m, np.int64)
    per_offset = np.zeros(kk, np.int64)
    ptr = np.zeros(n_runs, np.int64)
    w = 0
    for i in range(m):
        key = sk[i]
        w0 = w
        for r in range(n_runs):
            o = run_first[r]
            t = key + delta[o]
            p = ptr[r]
            # Two branch-free steps cover most moves; the loop takes the long ones.
            p += sk[p] < t
            p += sk[p] < t
            while sk[p] < t:
                p += 1
            ptr[r] = p
            for j in range(run_len[r]):
                h = np.int64(sk[p] == t + j)
                rows[w] = p
                offsets[w] = o + j
                per_offset[o + j] += h
                w += h
                p += h
        counts[i] = w - w0
    return rows[:w], offsets[:w], counts, per_offset


@_jit
def _count_order(counts, kk):  # pragma: no cover - compiled
    """The contract's order from neighbour counts int64[M] in [0, K]: a stable counting sort.
    Returns (order int64[M], rank int64[M], hist int64[K + 1] voxels per count)."""
    m = counts.shape[0]
    hist = np.zeros(kk + 1, np.int64)
    for i in range(m):
        hist[counts[i]] += 1
    start = np.zeros(kk + 2, np.int64)
    for j in range(kk + 1):
        start[j + 1] = start[j] + hist[j]
    order = np.empty(m, np.int64)
    rank = np.empty(m, np.int64)
    for i in range(m):
        r = start[counts[i]]
        start[counts[i]] = r + 1
        order[r] = i
        rank[i] = r
    return order, rank, hist


@_jit
def _pair_tables(rows, offsets, counts, order, rank, base, chunk_ends):  # pragma: no cover - compiled
    """Pairs int64[sum(chunks) * Q] (offset-major, by output row, each offset's last chunk padded
    with its last pair) and product rows int64[P] (voxel-major in the new order, each voxel's pairs
    by offset), from ``_neighbours``' rows and offsets; base / chunk_ends: int64[K] first and end
    flat row of each offset's chunks."""
    m, kk = order.shape[0], base.shape[0]
    start = np.empty(m + 1, np.int64)
    start[0] = 0
    for i in range(m):
        start[i + 1] = start[i] + counts[i]
    pairs = np.empty(chunk_ends[kk - 1], np.int64)
    product = np.empty(rows.shape[0], np.int64)
    cur = base.copy()
    w = 0
    for r in range(m):
        v = order[r]
        for s in range(start[v], start[v + 1]):
            o = offsets[s]
            pos = cur[o]
            pairs[pos] = rank[rows[s]]
            product[w] = pos
            cur[o] = pos + 1
            w += 1
    for o in range(kk):
        if cur[o] > base[o]:
            last = pairs[cur[o] - 1]
            for j in range(cur[o], chunk_ends[o]):
                pairs[j] = last
    return pairs, product


@_jit
def _pool_buckets(runs, order, buckets):  # pragma: no cover - compiled
    """The bucket int64[D] of each destination (ceil(log2 sources), capped at ``buckets`` - 1) and
    the destinations per bucket, int64[buckets]; destination d is group order[d] of ``runs``."""
    d_n = order.shape[0]
    b_of = np.empty(d_n, np.int64)
    sizes = np.zeros(buckets, np.int64)
    for d in range(d_n):
        c = runs[order[d]]
        b = 0
        while (np.int64(1) << b) < c:
            b += 1
        b = min(b, buckets - 1)
        b_of[d] = b
        sizes[b] += 1
    return b_of, sizes


@_jit
def _pool(sources, runs, order, b_of, sizes, flat, rows):  # pragma: no cover - compiled
    """``preprocess.pool_tables`` in one loop: fills ``flat`` int64[sum_b sizes[b] * 2**b], the
    buckets' tables one after another, and ``rows`` int64[D], each destination's row in the
    concatenation of the buckets (b_of, sizes: ``_pool_buckets``')."""
    d_n, buckets = order.shape[0], sizes.shape[0]
    last_of = np.empty(runs.shape[0], np.int64)
    acc = 0
    for g in range(runs.shape[0]):
        acc += runs[g]
        last_of[g] = acc - 1
    first_row = np.zeros(buckets, np.int64)
    first_flat = np.zeros(buckets, np.int64)
    for b in range(1, buckets):
        first_row[b] = first_row[b - 1] + sizes[b - 1]
        first_flat[b] = first_flat[b - 1] + sizes[b - 1] * (np.int64(1) << (b - 1))
    for d in range(d_n):
        b = b_of[d]
        rows[d] = first_row[b]
        first_row[b] += 1
        g = order[d]
        last = last_of[g]
        w = first_flat[b]
        if b == 0:
            flat[w] = sources[last]
        else:
            before = last - runs[g]
            for t in range(1, (np.int64(1) << b) + 1):
                flat[w + t - 1] = sources[min(before + t, last)]
        first_flat[b] = w + (np.int64(1) << b)


@_jit
def _rows_and_coords(keys, sources, runs, order, rank, dims, source_rows, coords):  # pragma: no cover - compiled
    """Fill source_rows int64[S], each source's voxel row in the new order, and coords int64[M, 4],
    (batch, x, y, z) of the voxels in the new order, from their keys."""
    m = order.shape[0]
    j = 0
    for g in range(m):
        for _ in range(runs[g]):
            source_rows[sources[j]] = rank[g]
            j += 1
    gx, gy, gz = dims[0], dims[1], dims[2]
    for r in range(m):
        key = keys[order[r]]
        column = key // gz
        coords[r, 3] = key - column * gz - 1
        line = column // gy
        coords[r, 2] = column - line * gy - 1
        scan = line // gx
        coords[r, 1] = line - scan * gx - 1
        coords[r, 0] = scan


@_jit
def _coarse_keys(coords, factor, dims, flatten):  # pragma: no cover - compiled
    """Keys int64[M] on the padded grid ``dims`` of the coarse cells of (batch, x, y, z) int64[M, 4]
    coordinates floored by ``factor`` (z set to 0 with ``flatten``: the BEV grid)."""
    m = coords.shape[0]
    keys = np.empty(m, np.int64)
    gx, gy, gz = dims[0], dims[1], dims[2]
    for i in range(m):
        z = 0 if flatten else coords[i, 3] // factor
        keys[i] = ((coords[i, 0] * gx + coords[i, 1] // factor + 1) * gy + coords[i, 2] // factor + 1) * gz + z + 1
    return keys


class _Arena:
    """This thread's memory for one scan's feeds, reused by a later scan once nothing refers to it.

    Each scan's feeds are views into one block (``take``); ``begin`` starts a scan in the same
    block when no view of it is alive any more (the caller dropped the last scan's feeds), else in
    a new one. Fresh memory costs a page fault per 4 KiB page on first touch (on the VMs measured,
    about as much as the pre-processing itself), and the allocator hands large blocks back to the
    system after every scan; a block a scan fits in and that stays is faulted in once.
    """

    def __init__(self) -> None:
        self.block = np.empty(0, np.uint8)
        self.used = 0
        self.wanted = 0

    def begin(self) -> None:
        """Start a scan: reuse the block if nothing else refers to it and the last scan fitted."""
        # References: this attribute and getrefcount's own argument. Any view of the block is a third.
        if sys.getrefcount(self.block) > 2 or self.block.shape[0] < self.wanted:
            self.block = np.empty(max(self.wanted, self.block.shape[0]), np.uint8)
        self.used = 0
        self.wanted = 0

    def take(self, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """An uninitialised array of ``shape`` and ``dtype`` for this scan (a view into the block;
        a plain array when the block is full, and the next scan gets a block that fits)."""
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize
        start = -(-self.used // 64) * 64
        # ``used`` counts what the scan asked for, also past the block's end, so ``wanted`` is its need.
        self.used = self.wanted = start + nbytes
        if start + nbytes > self.block.shape[0]:
            return np.empty(shape, dtype)
        return self.block[start: start + nbytes].view(dtype).reshape(shape)


_local = threading.local()


def _arena() -> _Arena:
    arena = getattr(_local, "arena", None)
    if arena is None:
        arena = _local.arena = _Arena()
    return arena


def begin_scan() -> None:
    """Start the feeds of a scan in this thread's arena (``_Arena.begin``)."""
    _arena().begin()


def gather(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``np.take(table, rows)`` of int64 arrays into the scan's arena."""
    return np.take(table, rows, out=_arena().take(rows.shape, table.dtype), mode="clip")


def point_pass(points: np.ndarray, batch: np.ndarray | None,
               config: ScanConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, Grid]:
    """Crop, features and s-voxel keys of checked float32[N, C] points (``batch``: int64[N] or None).

    Returns (keep int64[N'], xyz float32[N', 3], point_features float32[N', 7], keys int64[N'],
    point_batch int64[N'], the padded s-grid), as ``crop``, ``point_features`` and ``point_keys``.
    """
    lo32, hi32 = np.asarray(config.range_min, np.float32), np.asarray(config.range_max, np.float32)
    vs32 = np.asarray(config.voxel_size, np.float32)
    grid = config.grid_shape(1)
    dims = padded_grid(grid, 1).dims
    keep = _crop(points, lo32, hi32)
    xyz, feats, keys, pbatch = _points_pass(
        points, keep, lo32, np.asarray(config.range_min, np.float64), vs32,
        np.asarray(config.voxel_size, np.float64), (lo32 + hi32) / 2, (hi32 - lo32) / 2,
        np.float32(config.intensity_unit), bool(config.use_intensity), np.asarray(grid, np.int64),
        np.asarray(dims, np.int64), np.zeros(0, np.int64) if batch is None else batch, batch is not None,
        _arena().take((keep.shape[0], 7), np.float32))
    # The padded grid counts the scans up to the last one that kept a point, as the numpy path's.
    scans = int(pbatch.max()) + 1 if batch is not None and keep.shape[0] else 1
    return keep, xyz, feats, keys, pbatch, padded_grid(grid, scans)


def coarse_keys(coords: np.ndarray, factor: int, grid: tuple[int, int, int], *,
                flatten: bool = False) -> tuple[np.ndarray, Grid]:
    """Keys int64[M] of the cells of ``grid`` (GX, GY, GZ) holding (batch, x, y, z) int64[M, 4]
    voxels floored by ``factor`` (z dropped with ``flatten``), and the padded grid, as
    ``preprocess.sparse_align`` and ``voxel_hash.coord_keys`` give them."""
    padded = padded_grid(grid, int(coords[:, 0].max()) + 1 if coords.shape[0] else 1)
    return _coarse_keys(coords, factor, np.asarray(padded.dims, np.int64), flatten), padded


#: Most z-column lines (padded grid cells / GZ') looked up through the dense column table (an
#: int32 per line, kept per thread: 0.9 MB for the s-grid of one scan); larger grids use the merge.
MAX_COLUMN_LINES = 4 * 1024 * 1024


def _grouped(keys: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sorted unique keys, sources, runs) of int64[S] keys in [0, cells), as ``group_keys``."""
    n = keys.shape[0]
    if max(cells - 1, 1).bit_length() + max(n - 1, 0).bit_length() > 62:  # (key, index) overflows int64
        groups = group_keys(keys, cells)
        return groups.keys, groups.sources, groups.runs
    return _group(keys, max(cells, 1))


@functools.lru_cache(maxsize=32)
def _runs(offsets: tuple[tuple[int, ...], ...], dims: tuple[int, int, int]) -> dict[str, np.ndarray]:
    """The kernel offsets (kernel order, components in {-1, 0, 1}) grouped for the two lookups.

    For the merge: runs of consecutive key deltas (``delta``, ``run_first``, ``run_len``). For the
    column masks: one run per neighbour column (``col_delta``, ``col_valid``: bit d + 1 for each z
    step d, ``col_first``).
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
           "col_delta": col_delta[col_first], "col_first": col_first,
           "col_valid": np.add.reduceat(np.left_shift(1, steps[:, 2] + 1), col_first).astype(np.int64)}
    for v in out.values():
        v.flags.writeable = False
    return out


def _kernel_tables(uniq: np.ndarray, padded: Grid, offsets: tuple[tuple[int, ...], ...],
                   pair_chunk_size) -> tuple[np.ndarray, ...]:
    """(pairs int64[B * Q], Q, per_offset chunks int64[K], product int64[P], hist int64[K + 1],
    order int64[M], rank int64[M]) of sorted unique keys ``uniq`` on ``padded``: by column masks
    where the grid allows, else by a merge."""
    k = len(offsets)
    runs = _runs(offsets, padded.dims)
    gz = padded.dims[2]
    lines = padded.cells // gz
    columns = gz <= 64 and lines <= MAX_COLUMN_LINES
    if not columns:
        rows, offs, counts, per_offset = _neighbours_merge(uniq, runs["delta"], runs["run_first"], runs["run_len"])
        order, rank, hist = _count_order(counts, k)
        q = pair_chunk_size(rows.shape[0], k)
        chunks = -(-per_offset // q)
        chunk_ends = np.cumsum(chunks) * q
        pairs, product = _pair_tables(rows, offs, counts, order, rank, chunk_ends - chunks * q, chunk_ends)
        return pairs, q, chunks, product, hist, order, rank
    lut = _scratch_grid("columns", lines, np.int32, -1)
    col = _columns(uniq, gz, runs["col_delta"], lut)
    bits_of, counts, by_count = _column_counts(col[1], col[2], col[3], col[4], runs["col_valid"], runs["col_first"], k)
    order, rank, hist = _count_order(counts, k)
    per_offset = by_count.sum(axis=1)
    n_pairs = int(per_offset.sum())
    q = pair_chunk_size(n_pairs, k)
    chunks = -(-per_offset // q)
    chunk_ends = np.cumsum(chunks) * q
    base = chunk_ends - chunks * q
    # Offset o's pairs of voxels with c neighbours follow those of voxels with fewer.
    cursor = np.cumsum(by_count, axis=1) - by_count + base[:, None]
    row_start = np.cumsum(hist) - hist
    product_start = np.cumsum(hist * np.arange(k + 1)) - hist * np.arange(k + 1)
    pairs, product = _arena().take((int(chunk_ends[-1]),), np.int64), _arena().take((n_pairs,), np.int64)
    _column_pairs(*col, bits_of, counts, rank, runs["run_of"], runs["step_of"], cursor, product_start, row_start,
                  pairs, product)
    _pad_chunks(pairs, base, per_offset, chunk_ends)
    return pairs, q, chunks, product, hist, order, rank


def build_grid(keys: np.ndarray, padded: Grid, kmap: KernelMap, pool: PoolTables,
               pair_chunk_size) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """One grid from the keys int64[S] of its sources' voxels on ``padded``, as
    ``preprocess.build_grid``: (coords int64[M, 4] in count order, source_rows int64[S], feeds).

    pair_chunk_size: ``preprocess.pair_chunk_size`` (passed in: that module imports this one).
    """
    uniq, sources, runs = _grouped(keys, padded.cells)
    k = len(kmap.neighbours)
    pairs, q, chunks, product, hist, order, rank = _kernel_tables(uniq, padded, tuple(kmap.neighbours),
                                                                  pair_chunk_size)
    kernel_index = np.arange(k, dtype=np.int64)
    kernel_index[kernel_index >= kmap.centre] += 1
    feeds: dict[str, np.ndarray] = {kmap.pairs: pairs.reshape(-1, q),
                                    kmap.chunk_offset: np.repeat(kernel_index, chunks)}
    start = 0
    for j in range(1, k + 1):
        n = int(hist[j]) * j
        feeds[kmap.buckets[j - 1]] = product[start: start + n].reshape(-1, j)
        start += n
    b_of, sizes = _pool_buckets(runs, order, len(pool.buckets))
    flat = _arena().take((int(np.sum(sizes << np.arange(len(pool.buckets)))),), np.int64)
    pool_rows = _arena().take((order.shape[0],), np.int64)
    _pool(sources, runs, order, b_of, sizes, flat, pool_rows)
    start = 0
    for b, name in enumerate(pool.buckets):
        n = int(sizes[b]) << b
        feeds[name] = flat[start: start + n].reshape(-1, 1 << b)
        start += n
    feeds[pool.order] = pool_rows
    source_rows = _arena().take((sources.shape[0],), np.int64)
    coords = _arena().take((order.shape[0], 4), np.int64)
    _rows_and_coords(uniq, sources, runs, order, rank, np.asarray(padded.dims, np.int64), source_rows, coords)
    return coords, source_rows, feeds


def warm_up(config: ScanConfig) -> None:
    """Load every kernel (from numba's cache, or compile it) by pre-processing a few points."""
    from .preprocess import preprocess

    lo, hi = np.asarray(config.range_min, np.float32), np.asarray(config.range_max, np.float32)
    rng = np.random.default_rng(0)
    xyz = lo + (hi - lo) * rng.uniform(0.45, 0.55, (64, 3)).astype(np.float32)
    preprocess(np.concatenate([xyz, np.full((64, 1), 0.5, np.float32)], axis=1), config, backend="compiled")
