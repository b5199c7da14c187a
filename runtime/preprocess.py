"""Numpy pre-processing: everything data-dependent happens here, so the graph only gathers and reduces.

One scan (or a batch of scans for training) becomes the named arrays of ``contract.input_specs``:
voxel hashing at every scale and on the BEV grid, point → voxel rows, max-pooling tables (points →
s-voxels → 2s → 4s → BEV), and submanifold kernel maps ordered for a scatter-free convolution.

Voxel order. At every scale the voxels are sorted by their number of occupied neighbours (stable,
so ties keep the order of their hash keys, which keeps spatial neighbours close in memory). The
convolution then sums the neighbour products of each neighbour-count bucket with one Gather +
ReduceSum over a contiguous block of rows, with no scatter at all (DESIGN.md: ScatterND with a
reduction is racy in onnxruntime and ScatterElements is single-threaded).

Keys. A voxel's hash key is ``((b * GX + x) * GY + y) * GZ + z`` with ``b`` the batch index, so the
scans of a training batch never see each other's voxels.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from .config import ScanConfig
from .contract import (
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
    xyz = points[:, :3]
    lo = np.asarray(config.range_min, np.float32)
    hi = np.asarray(config.range_max, np.float32)
    ok = np.isfinite(points[:, :4]).all(axis=1) & (xyz >= lo).all(axis=1) & (xyz < hi).all(axis=1)
    return np.flatnonzero(ok).astype(np.int64)


def point_features(xyz: np.ndarray, intensity: np.ndarray, config: ScanConfig) -> np.ndarray:
    """The network's per-point input, float32[N, 7].

    Columns: x, y, z scaled to [-1, 1] over the range; intensity times ``config.intensity_scale``,
    clipped to [0, 1]; the point's
    offset from its s-voxel centre in voxel units ([-0.5, 0.5)). The paper feeds (x, y, z, intensity);
    the offset within the voxel restores the sub-voxel position that max pooling otherwise loses, as
    the dual point/voxel networks SCAN builds on (DRINet, same group) do.
    """
    lo = np.asarray(config.range_min, np.float32)
    hi = np.asarray(config.range_max, np.float32)
    vs = np.asarray(config.voxel_size, np.float32)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    rel = (xyz - lo) / vs
    out = np.empty((xyz.shape[0], 7), np.float32)
    out[:, 0:3] = (xyz - centre) / half
    out[:, 3] = np.clip(intensity * np.float32(config.intensity_scale), 0.0, 1.0)
    out[:, 4:7] = rel - np.floor(rel) - 0.5
    return out


def voxel_keys(coords: np.ndarray, grid: tuple[int, int, int]) -> np.ndarray:
    """Hash keys int64[M] of (batch, x, y, z) coordinates int64[M, 4] on a grid (GX, GY, GZ)."""
    gx, gy, gz = grid
    return ((coords[:, 0] * gx + coords[:, 1]) * gy + coords[:, 2]) * gz + coords[:, 3]


def unique_voxels(coords: np.ndarray, grid: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Unique voxels of int64[S, 4] coordinates: (coords int64[M, 4] sorted by key, inverse int64[S])."""
    keys = voxel_keys(coords, grid)
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return coords[first], inverse.reshape(-1).astype(np.int64)


#: Largest padded grid (cells) looked up densely; larger batches fall back to sorted search.
DENSE_LOOKUP_MAX_CELLS = 64 * 1024 * 1024
_scratch = threading.local()


def _lookup_buffer(cells: int) -> np.ndarray:
    """A per-thread int32 scratch grid of ``cells`` entries, all -1 (callers restore that after use).

    Reused across scans: allocating and faulting in ~40 MB per scan costs more than the lookups.
    """
    buf = getattr(_scratch, "grid", None)
    if buf is None or buf.shape[0] < cells:
        buf = np.full(cells, -1, np.int32)
        _scratch.grid = buf
    return buf


def neighbour_rows(coords: np.ndarray, grid: tuple[int, int, int],
                   offsets: list[tuple[int, ...]]) -> np.ndarray:
    """Row of each voxel's neighbour at every offset, or -1: int32[len(offsets), M] (offset-major).

    coords: int64[M, 4] (batch, x, y, z), unique. Offsets are (dx, dy, dz) (or (dx, dy) for a BEV
    grid whose z is 0 and GZ = 1). Keys on a grid padded by one cell on every side make each
    offset a constant key difference with no bounds test (padding cells are never occupied, and the
    x padding also separates the scans of a batch). Offset-major int32 keeps the per-offset scans
    that follow on contiguous memory, at half the traffic of int64.
    """
    m = coords.shape[0]
    if m == 0:
        return np.full((len(offsets), 0), -1, np.int32)
    gx, gy, gz = (g + 2 for g in grid)
    pk = ((coords[:, 0] * gx + coords[:, 1] + 1) * gy + coords[:, 2] + 1) * gz + coords[:, 3] + 1
    d = np.zeros((len(offsets), 3), np.int64)
    d[:, : len(offsets[0])] = offsets
    delta = (d[:, 0] * gy + d[:, 1]) * gz + d[:, 2]
    cells = int(coords[:, 0].max() + 1) * gx * gy * gz
    if cells <= DENSE_LOOKUP_MAX_CELLS:
        pk32 = pk.astype(np.int32)
        lut = _lookup_buffer(cells)
        lut[pk32] = np.arange(m, dtype=np.int32)
        try:
            return lut[delta.astype(np.int32)[:, None] + pk32[None, :]]
        finally:
            lut[pk32] = -1
    nk = delta[:, None] + pk[None, :]
    order = np.argsort(pk, kind="stable")
    sk = pk[order]
    pos = np.minimum(np.searchsorted(sk, nk), m - 1)
    return np.where(sk[pos] == nk, order[pos], -1).astype(np.int32)


def neighbour_table(coords: np.ndarray, grid: tuple[int, int, int],
                    offsets: list[tuple[int, ...]]) -> np.ndarray:
    """``neighbour_rows`` as int64[M, len(offsets)] (voxel-major), for callers that want rows."""
    return neighbour_rows(coords, grid, offsets).T.astype(np.int64)


def count_order(rows_t: np.ndarray) -> np.ndarray:
    """Voxel order by neighbour count: int64[M] old row of each new row (stable).

    rows_t: the offset-major neighbour rows of ``neighbour_rows`` (int[K, M], -1 = none).
    """
    return np.argsort((rows_t >= 0).sum(axis=0), kind="stable").astype(np.int64)


def conv_tables(rows_t: np.ndarray, prefix: str) -> dict[str, np.ndarray]:
    """Kernel-map arrays of one grid whose voxels are already in neighbour-count order.

    rows_t: int[K, M] offset-major neighbour rows (new order) or -1, K non-centre offsets.
    Returns ``{prefix}_pairs_{o}`` (input rows of offset o's pairs, by increasing output row) and
    ``{prefix}_bucket_{j}`` (for the block of rows with j neighbours, their rows in the
    concatenation over o of the pair products).
    """
    k, m = rows_t.shape
    valid_t = rows_t >= 0
    out: dict[str, np.ndarray] = {}
    prod_row_t = np.full((k, m), -1, np.int32 if valid_t.sum() < 2**31 else np.int64)
    start = 0
    for o in range(k):
        rows = np.flatnonzero(valid_t[o])
        out[f"{prefix}_pairs_{o}"] = rows_t[o, rows].astype(np.int64)
        prod_row_t[o, rows] = np.arange(start, start + rows.shape[0], dtype=prod_row_t.dtype)
        start += rows.shape[0]
    counts = valid_t.sum(axis=0)
    bounds = np.searchsorted(counts, np.arange(k + 2))  # rows are sorted by count
    for j in range(1, k + 1):
        lo, hi = bounds[j], bounds[j + 1]
        block = prod_row_t[:, lo:hi].T
        out[f"{prefix}_bucket_{j}"] = block[block >= 0].reshape(hi - lo, j).astype(np.int64)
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
    src_sorted = np.argsort(dest, kind="stable").astype(np.int64)
    counts = np.bincount(dest, minlength=num_dest).astype(np.int64)
    if num_dest and counts.min() < 1:
        raise ValueError("every pooling destination needs at least one source")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    # ceil(log2 c): log2 of a power of two is exact in float64.
    b_of = np.ceil(np.log2(np.maximum(counts, 1))).astype(np.int64)
    b_of = np.minimum(b_of, buckets - 1)
    out: dict[str, np.ndarray] = {}
    order = np.empty(num_dest, np.int64)
    pos = 0
    for b in range(buckets):
        ds = np.flatnonzero(b_of == b)
        cap = 1 << b
        j = np.minimum(np.arange(cap, dtype=np.int64)[None, :], counts[ds, None] - 1)
        out[f"{prefix}_{b}"] = src_sorted[starts[ds, None] + j]
        order[ds] = pos + np.arange(ds.shape[0], dtype=np.int64)
        pos += ds.shape[0]
    out[f"{prefix}_order"] = order
    return out


def sparse_align(coords: np.ndarray, factor: int, grid: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The paper's sparse alignment SA: floor coordinates by ``factor`` and take the unique voxels.

    coords: int64[M, 4] (batch, x, y, z) at the fine scale. grid: the coarse grid.
    Returns (coarse coords int64[M', 4] sorted by key, parent int64[M] row of each fine voxel).
    The features of the coarse voxel are the max over its fine voxels (``pool_tables`` on ``parent``).
    """
    coarse = coords.copy()
    coarse[:, 1:] //= factor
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
    """Put voxels in neighbour-count order: (coords, inverse map of the sources, neighbour rows int[K, M]).

    The neighbours are looked up again on the reordered voxels: that is cheaper than remapping a
    [K, M] table through the permutation.
    """
    order = count_order(neighbour_rows(coords, grid, offsets))
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0], dtype=np.int64)
    coords = coords[order]
    return coords, rank[inverse], neighbour_rows(coords, grid, offsets)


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
    pts = points[keep]
    xyz = np.ascontiguousarray(pts[:, :3])
    b = np.zeros(keep.shape[0], np.int64) if batch is None else batch[keep]
    feeds: dict[str, np.ndarray] = {"point_features": point_features(xyz, pts[:, 3], config)}

    lo = np.asarray(config.range_min, np.float64)
    vs = np.asarray(config.voxel_size, np.float64)
    g0 = config.grid_shape(1)
    c = np.floor((xyz.astype(np.float64) - lo) / vs).astype(np.int64)
    c = np.clip(c, 0, np.asarray(g0) - 1)  # float rounding at the upper edge
    fine = np.concatenate([b[:, None], c], axis=1)

    scales = config.scales
    coords_list: list[np.ndarray] = []
    p2v_list: list[np.ndarray] = []
    prev_coords = fine
    for k, sc in enumerate(scales):
        grid = config.grid_shape(sc)
        if k == 0:
            coords, inverse = unique_voxels(fine, grid)
        else:
            coords, inverse = sparse_align(prev_coords, sc // scales[k - 1], grid)
        coords, inverse, table = _reorder(coords, inverse, grid, NEIGHBOURS_3D)
        feeds.update(conv_tables(table, f"conv_{k}"))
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
    feeds.update(conv_tables(btable, "conv_bev"))
    feeds.update(pool_tables(bev_inverse, bev.shape[0], pool_bucket_count(bev_pool_children(config)), "pool_bev"))
    feeds["attn_coords"] = last[:, 1:].astype(np.float32)

    # Feed dicts in contract order make ONNX feeding and debugging predictable.
    from .contract import input_names

    ordered = {n: np.ascontiguousarray(feeds[n]) for n in input_names(config)}
    return Prepared(feeds=ordered, in_range=keep, points_xyz=xyz, batch=b,
                    voxel_coords=coords_list, bev_coords=bev[:, :3])


def bev_cell_centres(bev_coords: np.ndarray, config: ScanConfig) -> np.ndarray:
    """Centres float32[MB, 2], metres, of BEV cells given as int64[MB, >=2] (…, ix, iy) in the last two columns."""
    ij = bev_coords[:, -2:].astype(np.float64)
    lo = np.asarray(config.range_min[:2], np.float64)
    cell = np.asarray(config.bev_cell, np.float64)
    return (lo + (ij + 0.5) * cell).astype(np.float32)
