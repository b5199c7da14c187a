# FROZEN ORACLE: a slower pre-processing, written independently of scan.runtime.preprocess and
# kept as a test oracle. tests/test_preprocess_oracle.py checks that scan.runtime.preprocess gives the same feeds
# as this module, bit for bit (names, dtypes, shapes, values). Do not edit or "improve" this file:
# its value is that it was written independently of the one it checks. Only its relative imports
# were made absolute so that it runs from the tests folder.
"""Numpy pre-processing: everything data-dependent happens here, so the graph only gathers and reduces.

One scan (or a batch of scans for training) becomes the named arrays of ``contract.input_specs``:
voxel hashing at every scale and on the BEV grid, point → voxel rows, max-pooling tables (points →
s-voxels → 2s → 4s → BEV), and submanifold kernel maps ordered for a scatter-free convolution.

Voxel order. At every scale the voxels are sorted by their number of occupied neighbours (stable,
so ties keep the order of their hash keys, which keeps spatial neighbours close in memory). The
convolution then sums the neighbour products of each neighbour-count bucket with one Gather +
ReduceSum over a contiguous block of rows, with no scatter at all (docs/design.md, "Facts about the
tools": ScatterND with a reduction is racy in onnxruntime and ScatterElements is single-threaded).

Keys. A voxel's hash key is ``((b * GX + x) * GY + y) * GZ + z`` with ``b`` the batch index, so the
scans of a training batch never see each other's voxels.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass

import numpy as np

from scan.runtime.config import ScanConfig
from scan.runtime.contract import (
    CENTRE_2D,
    CENTRE_3D,
    NEIGHBOURS_2D,
    NEIGHBOURS_3D,
    bev_pool_children,
    chain_pool_children,
    pool_bucket_count,
)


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


def validate_points(points: np.ndarray, *, name: str = "points") -> np.ndarray:
    """Check a point array and return it as float32[N, C] (C >= 4), raising ValueError naming ``name``."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] < 4:
        raise ValueError(f"{name}: expected an array of shape [N, >=4] (x, y, z, intensity), got {list(a.shape)}")
    if not np.issubdtype(a.dtype, np.floating) and not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name}: expected a numeric array, got dtype {a.dtype}")
    return a.astype(np.float32, copy=False)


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
    # Column by column with ``out=``: 1-D loops are ~3x faster than [N, 3] broadcasts here, and the
    # float32 operations (and so the rounding) are the same as the broadcast expressions'.
    rel = np.empty(n, np.float32)
    fl = np.empty(n, np.float32)
    for a in range(3):
        col = xyz[:, a]
        o = out[:, a]
        np.subtract(col, centre[a], out=o)
        np.divide(o, half[a], out=o)
        np.subtract(col, lo[a], out=rel)
        np.divide(rel, vs[a], out=rel)
        np.floor(rel, out=fl)
        np.subtract(rel, fl, out=rel)
        np.subtract(rel, np.float32(0.5), out=out[:, 4 + a])
    i = out[:, 3]
    if not config.use_intensity:
        i[:] = 0.0
        return out
    np.multiply(intensity, np.float32(config.intensity_unit), out=i)
    np.clip(i, 0.0, 1.0, out=i)
    return out


def voxel_keys(coords: np.ndarray, grid: tuple[int, int, int]) -> np.ndarray:
    """Hash keys int64[M] of (batch, x, y, z) coordinates int64[M, 4] on a grid (GX, GY, GZ)."""
    gx, gy, gz = grid
    return ((coords[:, 0] * gx + coords[:, 1]) * gy + coords[:, 2]) * gz + coords[:, 3]


def unique_voxels(coords: np.ndarray, grid: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Unique voxels of int64[S, 4] coordinates: (coords int64[M, 4] sorted by key, inverse int64[S])."""
    keys, dims, cells = _padded_keys(coords, grid)
    uniq, inverse = _unique_keys(keys, cells)
    return _key_coords(uniq, dims), inverse.astype(np.int64, copy=False)


def _padded_keys(coords: np.ndarray, grid: tuple[int, int, int]) -> tuple[np.ndarray, tuple[int, int, int], int]:
    """Keys of int64[M, 4] (batch, x, y, z) on ``grid`` padded by one cell on every side.

    Returns (keys int64[M], the padded grid (GX + 2, GY + 2, GZ + 2), its cells over all scans of the
    batch). The keys sort like ``voxel_keys`` (both order (batch, x, y, z) lexicographically), and
    ``neighbour_rows`` can look them up with no bounds test.
    """
    gx, gy, gz = (g + 2 for g in grid)
    keys = ((coords[:, 0] * gx + coords[:, 1] + 1) * gy + coords[:, 2] + 1) * gz + coords[:, 3] + 1
    batches = int(coords[:, 0].max()) + 1 if coords.shape[0] else 1
    return keys, (gx, gy, gz), batches * gx * gy * gz


def _point_keys(xyz: np.ndarray, batch: np.ndarray | None,
                config: ScanConfig) -> tuple[np.ndarray, tuple[int, int, int], int]:
    """``_padded_keys`` of the s-voxel of each point, straight from float32[N, 3] in-range ``xyz``.

    batch: int64[N] scan index of each point, or None for one scan. Returns (keys int64[N], the
    padded grid, its cells over all scans).
    """
    grid = config.grid_shape(1)
    dims = (grid[0] + 2, grid[1] + 2, grid[2] + 2)
    n = xyz.shape[0]
    key = np.zeros(n, np.float64)
    t = np.empty(n, np.float64)
    for a in range(3):
        # In float64: float32 would move some points near a voxel face into the next voxel. The
        # clip catches float rounding at the range edges; the keys stay exact in float64 (< 2**53).
        t[:] = xyz[:, a]
        t -= np.float64(config.range_min[a])
        t /= np.float64(config.voxel_size[a])
        np.floor(t, out=t)
        np.clip(t, 0, grid[a] - 1, out=t)
        t += 1
        if a:
            key *= dims[a]
        key += t
    keys = key.astype(np.int64)
    per_scan = dims[0] * dims[1] * dims[2]
    batches = 1
    if batch is not None and n:
        keys += batch * per_scan
        batches = int(batch.max()) + 1
    return keys, dims, batches * per_scan


def _unique_keys(keys: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique values int64[M] of keys int64[S] in [0, cells), and the row int[S] of each key in them.

    The rows are int32, except on the fallback for grids too large for dense lookup (intp).
    """
    if keys.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n = keys.shape[0]
    shift = max(n - 1, 0).bit_length()
    if cells > DENSE_LOOKUP_MAX_CELLS or (cells > SLAB_CELLS and (cells - 1).bit_length() + shift > 62):
        uniq, inverse = np.unique(keys, return_inverse=True)
        return uniq, inverse.reshape(-1)
    if cells > SLAB_CELLS:
        # A grid larger than one lookup window: one plain (SIMD) sort of (key, index) packed into
        # an int64 gives the unique keys and, as the run number of each sorted entry, the inverse
        # (on the real sample no slower than the whole-grid lookup it replaces, which needed a
        # grid-sized scratch array; a slab-by-slab lookup would first have to group the keys).
        packed = keys << shift
        packed |= np.arange(n, dtype=np.int64)
        packed.sort()
        sk = packed >> shift
        new = np.empty(n, bool)
        new[0] = True
        np.not_equal(sk[1:], sk[:-1], out=new[1:])
        first = np.flatnonzero(new)
        runs = np.empty(first.shape[0], np.int64)
        np.subtract(first[1:], first[:-1], out=runs[:-1])
        runs[-1] = n - first[-1]
        packed &= (1 << shift) - 1
        inverse = np.empty(n, np.int32)
        inverse[packed] = np.repeat(np.arange(first.shape[0], dtype=np.int32), runs)
        return np.take(sk, first), inverse
    # A plain (SIMD) sort plus the dense lookup grid (here one window) for the inverse: ~5x
    # cheaper than np.unique's inverse, which needs a stable argsort. The keys of the dense grid
    # fit int32, which sorts ~2x faster than int64.
    s = np.sort(keys.astype(np.int32))
    new = np.empty(s.shape[0], bool)
    new[0] = True
    np.not_equal(s[1:], s[:-1], out=new[1:])
    uniq = s[new].astype(np.int64)
    lut = _lookup_buffer(cells)
    try:
        lut[uniq] = np.arange(uniq.shape[0], dtype=np.int32)
        return uniq, np.take(lut, keys)
    finally:
        lut[uniq] = -1


def _key_coords(keys: np.ndarray, dims: tuple[int, int, int]) -> np.ndarray:
    """(batch, x, y, z) int64[M, 4] of keys int64[M] on the padded grid ``dims`` (``_padded_keys``' inverse)."""
    gx, gy, gz = dims
    # int32 division is several times faster than int64's; every key of the dense lookup fits.
    k = keys.astype(np.int32) if keys.shape[0] and keys.max() < 2**31 else keys
    out = np.empty((keys.shape[0], 4), np.int64)
    rest = k // gz
    out[:, 3] = k - rest * gz
    k = rest // gy
    out[:, 2] = rest - k * gy
    rest = k // gx
    out[:, 1] = k - rest * gx
    out[:, 0] = rest
    out[:, 1:] -= 1
    return out


#: Largest padded grid (cells) looked up densely; larger batches fall back to sorting (np.unique)
#: and sorted search.
DENSE_LOOKUP_MAX_CELLS = 64 * 1024 * 1024
_scratch = threading.local()
#: Voxels per block of the dense lookups (see ``_key_neighbour_rows``).
_LOOKUP_BLOCK = 2048
#: Cells of one window of the dense lookups. A padded grid with more cells is looked up slab by
#: slab: runs of whole x-lines (the first key axis, batch * GX + x) with one line of halo on each
#: side, so the per-thread scratch holds one window (the paper's s-grid: 21 of its 482 x-lines
#: plus 2 of halo, 2.1 MB of int32 and 0.5 MB of uint8) instead of the whole grid (44 + 11 MB),
#: and a window stays in cache while it is used. On the real sample 2**18 to 2**20 cells run at
#: the same speed (2**17, with 161 slabs, is slower).
SLAB_CELLS = 1 << 19


def _lookup_buffer(cells: int) -> np.ndarray:
    """A per-thread int32 scratch window of ``cells`` entries, all -1 (callers restore that after use).

    Reused across scans: allocating and faulting in a window per scan costs more than its lookups.
    """
    return _scratch_grid("grid", cells, np.int32, -1)


def _slabs(sk: np.ndarray, dims: tuple[int, int, int], cells: int,
           halo: int = 1) -> tuple[int, list[tuple[int, int, int, int, int]]]:
    """The windows of the dense lookups over the unique padded keys ``sk`` (int64[M], sorted).

    Returns (window cells, one (a, b, fa, fb, base) per slab with voxels): ``sk[a:b]`` are the keys
    of the slab's voxels, ``sk[fa:fb]`` those in its window (the slab and ``halo`` x-lines on each
    side, all that offsets with |dx| <= halo reach), and ``base`` is the key of the window's first
    cell. A grid of at most ``SLAB_CELLS`` cells is one window of all its cells (``sk`` need not be
    sorted then).
    """
    m = sk.shape[0]
    if cells <= SLAB_CELLS:
        return cells, [(0, m, 0, m, 0)]
    line = dims[1] * dims[2]
    lines = max(SLAB_CELLS // line - 2 * halo, 1)
    slab, h = lines * line, halo * line
    n = -(-cells // slab)
    starts = np.arange(n + 1, dtype=np.int64) * slab
    cut = np.searchsorted(sk, np.concatenate([starts, starts - h, starts + h])).tolist()
    out = [(cut[j], cut[j + 1], cut[n + 1 + j], cut[2 * n + 3 + j], j * slab - h)
           for j in range(n) if cut[j] < cut[j + 1]]
    return (lines + 2 * halo) * line, out


def _is_sorted(keys: np.ndarray) -> bool:
    """Whether int64[M] ``keys`` strictly increase."""
    return keys.shape[0] < 2 or bool((keys[1:] > keys[:-1]).all())


def _occupancy_buffer(cells: int) -> np.ndarray:
    """A per-thread uint8 scratch window of ``cells`` entries, all 0 (callers restore that after use)."""
    return _scratch_grid("occupied", cells, np.uint8, 0)


def _scratch_grid(name: str, cells: int, dtype: type, fill: int) -> np.ndarray:
    """This thread's scratch array ``name`` of at least ``cells`` entries, all ``fill``; grown when too small."""
    buf = getattr(_scratch, name, None)
    if buf is None or buf.shape[0] < cells:
        buf = np.full(cells, fill, dtype)
        setattr(_scratch, name, buf)
    return buf


def _key_deltas(offsets: list[tuple[int, ...]], dims: tuple[int, int, int]) -> np.ndarray:
    """Padded-key difference int64[K] of each (dx, dy, dz) (or (dx, dy)) offset on the padded grid ``dims``."""
    _, gy, gz = dims
    d = np.zeros((len(offsets), 3), np.int64)
    d[:, : len(offsets[0])] = offsets
    return (d[:, 0] * gy + d[:, 1]) * gz + d[:, 2]


def neighbour_rows(coords: np.ndarray, grid: tuple[int, int, int],
                   offsets: list[tuple[int, ...]]) -> np.ndarray:
    """Row of each voxel's neighbour at every offset, or -1: int32[len(offsets), M] (offset-major).

    coords: int64[M, 4] (batch, x, y, z), unique. Offsets are (dx, dy, dz) (or (dx, dy) for a BEV
    grid whose z is 0 and GZ = 1). Keys on a grid padded by one cell on every side make each
    offset a constant key difference with no bounds test (padding cells are never occupied, and the
    x padding also separates the scans of a batch). Offset-major int32 keeps the per-offset scans
    that follow on contiguous memory, at half the traffic of int64.
    """
    return _key_neighbour_rows(*_padded_keys(coords, grid), offsets)


def _key_neighbour_rows(pk: np.ndarray, dims: tuple[int, int, int], cells: int,
                        offsets: list[tuple[int, ...]], order: np.ndarray | None = None) -> np.ndarray:
    """``neighbour_rows`` of the voxels with unique padded keys int64[M] (``_padded_keys``' output).

    With a permutation ``order`` (int[M]): those of the voxels ``pk[order]``, in that order, the same
    as ``_key_neighbour_rows(pk[order], ...)``. A grid of several lookup windows is swept slab by
    slab in key order, so there a sorted ``pk`` (as ``_reorder`` has it) saves a sort.
    """
    m = pk.shape[0]
    if m == 0:
        return np.full((len(offsets), 0), -1, np.int32)
    delta = _key_deltas(offsets, dims)
    if cells <= DENSE_LOOKUP_MAX_CELLS:
        if cells <= SLAB_CELLS:  # one window: look the voxels up in their own order
            q = pk if order is None else np.take(pk, order)
            return _window_rows(q, np.arange(m, dtype=np.int32), delta, *_slabs(q, dims, cells))
        if not _is_sorted(pk):
            # The slabs need sorted keys: look up pk[srt] (sorted), reordered by the inverse
            # permutation of srt (composed with ``order``).
            srt = np.argsort(pk)
            back = np.empty(m, np.intp)
            back[srt] = np.arange(m)
            return _key_neighbour_rows(np.take(pk, srt), dims, cells, offsets,
                                       back if order is None else np.take(back, order))
        # Slab by slab in key order, each voxel's lookup value its row in the output order; the
        # columns then follow ``order`` (one gather, on the real sample about what looking up the
        # permuted keys over a whole-grid table cost).
        if order is None:
            vals = np.arange(m, dtype=np.int32)
        else:
            vals = np.empty(m, np.int32)
            vals[order] = np.arange(m, dtype=np.int32)
        halo = max(abs(int(o[0])) for o in offsets)
        rows = _window_rows(pk, vals, delta, *_slabs(pk, dims, cells, halo))
        if order is not None:
            # Line by line through one reused buffer: a second [K, M] array would be fresh memory
            # to fault in (on the real sample that costs more than the gathers).
            line = np.empty(m, np.int32)
            for r in rows:
                np.take(r, order, out=line, mode="clip")  # clip: unbuffered; order is in range
                r[:] = line
        return rows
    if order is not None:
        pk = np.take(pk, order)
    nk = delta[:, None] + pk[None, :]
    order = np.argsort(pk, kind="stable")
    sk = pk[order]
    pos = np.minimum(np.searchsorted(sk, nk), m - 1)
    return np.where(sk[pos] == nk, order[pos], -1).astype(np.int32)


def _window_rows(sk: np.ndarray, vals: np.ndarray, delta: np.ndarray, window: int,
                 slabs: list[tuple[int, int, int, int, int]]) -> np.ndarray:
    """Rows int32[K, M] of the neighbours, at key differences ``delta`` (int64[K]), of the voxels with
    padded keys ``sk`` (int64[M]): the ``vals`` (int32[M]) entry of the neighbour, or -1.

    window, slabs: ``_slabs(sk, ...)``. One window at a time holds the ``vals`` of its voxels in the
    per-thread lookup scratch, which is restored (-1) after each, also on an exception.
    """
    lut = _lookup_buffer(window)
    rows = np.empty((delta.shape[0], sk.shape[0]), np.int32)
    for a, b, fa, fb, base in slabs:
        local = sk[fa:fb] - base if base else sk[fa:fb]
        q = local[a - fa: b - fa]
        try:
            lut[local] = vals[fa:fb]
            # Blocks of voxels with all their offsets: the grid lines a block touches stay in cache
            # across its offsets (on a cold cache ~1.5x faster than sweeping each offset over all
            # voxels). intp indices: np.take would first convert int32 ones.
            for s in range(0, b - a, _LOOKUP_BLOCK):
                e = min(s + _LOOKUP_BLOCK, b - a)
                rows[:, a + s: a + e] = np.take(lut, delta[:, None] + q[None, s: e])
        finally:
            lut[local] = -1
    return rows


def neighbour_counts(coords: np.ndarray, grid: tuple[int, int, int],
                     offsets: list[tuple[int, ...]]) -> np.ndarray:
    """Occupied neighbours of each voxel over ``offsets``: uint8[M] (int64 for 256 offsets or more).

    The same as ``(neighbour_rows(coords, grid, offsets) >= 0).sum(axis=0)``, for callers that need
    only the counts: gathering a uint8 occupancy grid (a quarter of the row grid's bytes) and
    summing in uint8 costs less than half of the row lookup.
    """
    return _key_neighbour_counts(*_padded_keys(coords, grid), offsets)


def _key_neighbour_counts(pk: np.ndarray, dims: tuple[int, int, int], cells: int,
                          offsets: list[tuple[int, ...]]) -> np.ndarray:
    """``neighbour_counts`` of the voxels with unique padded keys int64[M] (``_padded_keys``' output)."""
    m, k = pk.shape[0], len(offsets)
    if m == 0 or k >= 256 or cells > DENSE_LOOKUP_MAX_CELLS:
        valid = _key_neighbour_rows(pk, dims, cells, offsets) >= 0
        return valid.sum(axis=0, dtype=np.uint8 if k < 256 else np.int64)
    if cells > SLAB_CELLS and not _is_sorted(pk):
        # The slabs need sorted keys.
        srt = np.argsort(pk)
        counts = np.empty(m, np.uint8)
        counts[srt] = _key_neighbour_counts(np.take(pk, srt), dims, cells, offsets)
        return counts
    d = len(offsets[0])
    whole = k == 3**d - 1 and set(map(tuple, offsets)) == set(itertools.product((-1, 0, 1), repeat=d)) - {(0,) * d}
    if whole:
        # The whole 3^d neighbourhood (NEIGHBOURS_3D / _2D): each cell first counts the occupied
        # cells among itself and its two neighbours along the last axis, so 3^(d-1) gathers cover
        # all 3^d cells (less one for the voxel itself): a third of the gathers.
        step = int(_key_deltas([(0,) * (d - 1) + (1,)], dims)[0])
        delta = _key_deltas([o + (0,) for o in itertools.product((-1, 0, 1), repeat=d - 1)], dims)
    else:
        delta = _key_deltas(offsets, dims)
    window, slabs = _slabs(pk, dims, cells, max(abs(int(o[0])) for o in offsets))
    occupied = _occupancy_buffer(window)
    counts = np.empty(m, np.uint8)
    # One window at a time (``_slabs``): mark the voxels in it, count for those of its slab, clear.
    for a, b, fa, fb, base in slabs:
        local = pk[fa:fb] - base if base else pk[fa:fb]
        q = local[a - fa: b - fa]
        # The ±1 steps along the last axis stay on the voxel's grid line, so inside the window;
        # no repeats within one marked set, as += on fancy indices needs.
        marked = (local - step, local, local + step) if whole else (local,)
        try:
            for where in marked:
                occupied[where] += 1
            np.sum(np.take(occupied, delta[:, None] + q[None, :]), axis=0, dtype=np.uint8, out=counts[a:b])
        finally:
            for where in marked:
                occupied[where] = 0
    if whole:
        counts -= 1
    return counts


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


def conv_tables(rows_t: np.ndarray, prefix: str, centre: int) -> dict[str, np.ndarray]:
    """Kernel-map arrays of one grid whose voxels are already in neighbour-count order.

    rows_t: int[K, M] offset-major neighbour rows (new order) or -1, K non-centre offsets, in the
    kernel's offset order with the centre (kernel index ``centre``) left out.
    Returns ``{prefix}_pairs`` int64[B, Q] (input rows of the pairs, in chunks of Q pairs of one
    offset, by offset then output row; each offset's last chunk padded with its last pair),
    ``{prefix}_chunk_offset`` int64[B] (kernel index of each chunk's offset) and
    ``{prefix}_bucket_{j}`` (for the block of rows with j neighbours, their rows in the flattened
    pair products [B * Q]).
    """
    k, m = rows_t.shape
    valid_t = rows_t >= 0
    # Pairs offset-major (the order of the products): flat index o * M + v of each existing pair.
    flat = np.flatnonzero(valid_t)
    per_offset = valid_t.sum(axis=1).astype(np.int64)
    q = pair_chunk_size(int(flat.shape[0]), k)
    chunks = -(-per_offset // q)
    first_chunk = np.concatenate([[0], np.cumsum(chunks)[:-1]]).astype(np.int64)
    before = np.concatenate([[0], np.cumsum(per_offset)[:-1]]).astype(np.int64)
    n_chunks = int(chunks.sum())
    kernel_index = np.arange(k, dtype=np.int64)
    kernel_index[kernel_index >= centre] += 1
    # Product row of pair i of offset o: its offset's first chunk row plus its rank in the offset.
    shift = first_chunk * q - before
    product = np.arange(flat.shape[0], dtype=np.int64) + np.repeat(shift, per_offset)
    src = rows_t.reshape(-1)[flat]
    pairs = np.empty(n_chunks * q, np.int64)
    pairs[product] = src
    for o in np.flatnonzero(chunks * q > per_offset):
        # Padding repeats the offset's last pair (any valid row would do: its products are never read).
        end = (first_chunk[o] + chunks[o]) * q
        pairs[end - (chunks[o] * q - per_offset[o]): end] = src[before[o] + per_offset[o] - 1]
    out: dict[str, np.ndarray] = {
        f"{prefix}_pairs": pairs.reshape(n_chunks, q),
        f"{prefix}_chunk_offset": np.repeat(kernel_index, chunks),
    }
    # Voxel-major, the product rows of consecutive voxels are the bucket tables one after another
    # (voxels are sorted by neighbour count, and each lists its pairs by offset).
    product_t = np.empty(k * m, np.int64)
    product_t[flat] = product
    vm = np.flatnonzero(valid_t.T)
    if k * m < 2**31:
        vm = vm.astype(np.int32)  # int32 division is several times faster than int64
    by_voxel = product_t[(vm % k) * m + vm // k]
    counts = valid_t.sum(axis=0)
    bounds = np.searchsorted(counts, np.arange(k + 2))  # rows are sorted by count
    start = 0
    for j in range(1, k + 1):
        n = int(bounds[j + 1] - bounds[j]) * j
        out[f"{prefix}_bucket_{j}"] = by_voxel[start: start + n].reshape(-1, j)
        start += n
    return out


def pool_tables(dest: np.ndarray, num_dest: int, buckets: int, prefix: str) -> dict[str, np.ndarray]:
    """Max-pooling tables from S source rows into ``num_dest`` destination rows.

    dest: int64[S] destination row of each source row; every destination has >= 1 source.
    A destination with c sources goes to bucket b = ceil(log2 c), capped at ``buckets - 1``; its row
    lists its sources padded to 2**b by repeating its last source (max is idempotent, so padding does
    not change the result). Sources beyond the last capacity are left out of the max: the cap is
    ``config.max_points_per_voxel``, far above what a real sensor puts in one voxel.
    ``{prefix}_order[d]`` is the row of destination d in the concatenation of the bucket outputs.
    """
    dest = np.asarray(dest, np.int64)
    n = dest.shape[0]
    shift = max(n - 1, 0).bit_length()
    bits = (int(dest.max()).bit_length() if n else 0) + shift
    if bits <= 62:
        # The sources grouped by destination, in source order within one (what a stable argsort
        # gives): a plain (SIMD) sort of (destination, source) packed into one integer is ~3x
        # faster, in int32 when that holds both (twice as fast again).
        packed = np.int32 if bits <= 31 else np.int64
        src_sorted = dest.astype(packed) << shift
        src_sorted |= np.arange(n, dtype=packed)
        src_sorted.sort()
        src_sorted &= (1 << shift) - 1
        src_sorted = src_sorted.astype(np.int64, copy=False)
    else:
        src_sorted = np.argsort(dest, kind="stable").astype(np.int64)
    counts = np.bincount(dest, minlength=num_dest).astype(np.int64, copy=False)
    if num_dest and counts.min() < 1:
        raise ValueError("every pooling destination needs at least one source")
    starts = np.cumsum(counts)
    starts -= counts
    # ceil(log2 c) for c >= 1 is the bit length of c - 1, which frexp gives exactly as its exponent.
    b_of = np.frexp((counts - 1).astype(np.float64))[1]
    np.minimum(b_of, buckets - 1, out=b_of)
    # The destinations of each bucket in increasing order, from one stable sort (a radix sort on
    # uint8) rather than a scan of all destinations per bucket.
    by_bucket = np.argsort(b_of.astype(np.uint8) if buckets <= 256 else b_of, kind="stable")
    sizes = np.bincount(b_of, minlength=buckets)
    order = np.empty(num_dest, np.int64)
    order[by_bucket] = np.arange(num_dest, dtype=np.int64)
    out: dict[str, np.ndarray] = {}
    pos = 0
    for b in range(buckets):
        ds = by_bucket[pos: pos + sizes[b]]
        j = np.minimum(np.arange(1 << b, dtype=np.int64)[None, :], counts[ds, None] - 1)
        j += starts[ds, None]
        out[f"{prefix}_{b}"] = np.take(src_sorted, j)
        pos += sizes[b]
    out[f"{prefix}_order"] = order
    return out


def sparse_align(coords: np.ndarray, factor: int, grid: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The paper's sparse alignment SA: floor coordinates by ``factor`` and take the unique voxels.

    coords: int64[M, 4] (batch, x, y, z) at the fine scale. grid: the coarse grid.
    Returns (coarse coords int64[M', 4] sorted by key, parent int64[M] row of each fine voxel).
    The features of the coarse voxel are the max over its fine voxels (``pool_tables`` on ``parent``).
    """
    coarse = np.empty_like(coords)
    coarse[:, 0] = coords[:, 0]
    for a in (1, 2, 3):  # column by column: ~2x faster than one floor_divide on the [M, 3] slice
        np.floor_divide(coords[:, a], factor, out=coarse[:, a])
    return unique_voxels(coarse, grid)


def hash_query(target_keys: np.ndarray, source_keys: np.ndarray) -> np.ndarray:
    """The paper's voxel-wise rearrangement index E: ``E[j] = i`` with ``source_keys[i] == target_keys[j]``.

    Both are int64 hash keys of the same voxel set in different orders; raises ValueError when a
    target key has no source.
    """
    order = np.argsort(source_keys, kind="stable")
    pos = np.searchsorted(source_keys, target_keys, sorter=order)
    pos = np.minimum(pos, max(source_keys.shape[0] - 1, 0))
    if source_keys.shape[0] == 0:
        if target_keys.shape[0]:
            raise ValueError("hash query: source is empty")
        return np.zeros(0, np.int64)
    e = order[pos]
    if not np.array_equal(source_keys[e], target_keys):
        raise ValueError("hash query: some target voxels are missing from the source")
    return e.astype(np.int64)


def _reorder(coords: np.ndarray, inverse: np.ndarray, grid: tuple[int, int, int],
             offsets: list[tuple[int, ...]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Put voxels in neighbour-count order: (coords int64[M, 4], inverse int64[S] map of the sources,
    neighbour rows int32[K, M] as ``neighbour_rows`` gives them on the reordered coords).

    The order needs only the counts (``neighbour_counts``, from a uint8 occupancy grid); the rows
    are then looked up once, for the reordered voxels. Measured on the real sample, that lookup
    costs less than renumbering a [K, M] table looked up in key order through the permutation
    (two numpy gathers per entry instead of one). On a grid of several lookup windows
    ``_key_neighbour_rows`` looks them up in key order (``pk`` is sorted) with their new rows as
    values and only permutes the columns: one gather per entry.
    """
    pk, dims, cells = _padded_keys(coords, grid)
    # Stable, so ties keep key order; numpy sorts the uint8 counts with a radix sort.
    order = np.argsort(_key_neighbour_counts(pk, dims, cells, offsets), kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0], dtype=rank.dtype)
    rows_t = _key_neighbour_rows(pk, dims, cells, offsets, order)
    # np.take: ~6x faster than fancy indexing for the rows of an [M, 4] array.
    return np.take(coords, order, axis=0), np.take(rank, inverse).astype(np.int64, copy=False), rows_t


def preprocess(points: np.ndarray, config: ScanConfig, *, batch: np.ndarray | None = None) -> Prepared:
    """Turn one scan (or a batch) into the graph inputs of the contract.

    points: float32[N, >=4] (x, y, z in metres, intensity in [0, 1], extra columns ignored).
    batch: optional int64[N] scan index of each point (training batches); default all 0.
    Points with a non-finite value or outside [range_min, range_max) are dropped (see ``in_range``).
    """
    points = validate_points(points)
    if batch is not None:
        batch = np.asarray(batch, np.int64)
        if batch.shape != (points.shape[0],) or (batch.size and batch.min() < 0):
            raise ValueError(f"batch: expected int64[{points.shape[0]}] of non-negative ids, got {list(batch.shape)}")
    keep = crop(points, config)
    pts = np.take(points, keep, axis=0)  # ~2x faster than points[keep] for rows this short
    xyz = np.ascontiguousarray(pts[:, :3])
    b = np.zeros(keep.shape[0], np.int64) if batch is None else batch[keep]
    feeds: dict[str, np.ndarray] = {"point_features": point_features(xyz, pts[:, 3], config)}

    scales = config.scales
    coords_list: list[np.ndarray] = []
    p2v_list: list[np.ndarray] = []
    prev_coords = np.zeros((0, 4), np.int64)
    for k, sc in enumerate(scales):
        grid = config.grid_shape(sc)
        if k == 0:
            keys, dims, cells = _point_keys(xyz, None if batch is None else b, config)
            uniq, inverse = _unique_keys(keys, cells)
            coords, inverse = _key_coords(uniq, dims), inverse.astype(np.int64, copy=False)
        else:
            coords, inverse = sparse_align(prev_coords, sc // scales[k - 1], grid)
        coords, inverse, table = _reorder(coords, inverse, grid, NEIGHBOURS_3D)
        feeds.update(conv_tables(table, f"conv_{k}", CENTRE_3D))
        if k == 0:
            feeds.update(pool_tables(inverse, coords.shape[0], pool_bucket_count(config.max_points_per_voxel),
                                     "pool_pts"))
            p2v = inverse
        else:
            feeds.update(pool_tables(inverse, coords.shape[0],
                                     pool_bucket_count(chain_pool_children(config, k)), f"pool_{k}"))
            p2v = inverse[p2v_list[-1]]
        coords_list.append(coords)
        p2v_list.append(p2v)
        prev_coords = coords
    for k, p2v in enumerate(p2v_list):
        feeds[f"p2v_{k}"] = p2v

    last = coords_list[-1]
    gl = config.grid_shape(scales[-1])
    flat = last.copy()
    flat[:, 3] = 0
    bev_grid = (gl[0], gl[1], 1)
    bev, bev_inverse = unique_voxels(flat, bev_grid)
    bev, bev_inverse, btable = _reorder(bev, bev_inverse, bev_grid, NEIGHBOURS_2D)
    feeds.update(conv_tables(btable, "conv_bev", CENTRE_2D))
    feeds.update(pool_tables(bev_inverse, bev.shape[0], pool_bucket_count(bev_pool_children(config)), "pool_bev"))
    feeds["attn_coords"] = last[:, 1:].astype(np.float32)

    # Feed dicts in contract order make ONNX feeding and debugging predictable.
    from scan.runtime.contract import input_names

    ordered = {n: np.ascontiguousarray(feeds[n]) for n in input_names(config)}
    return Prepared(feeds=ordered, in_range=keep, points_xyz=xyz, batch=b,
                    voxel_coords=coords_list, bev_coords=bev[:, :3])
