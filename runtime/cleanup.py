"""What the post-processing does after grouping: drop instances a stack should not see, and give
every point of a scan a class. numpy only.

``filter_instances`` removes instances with fewer than ``min_points`` points, a centroid score
below ``min_score``, or fewer than ``small_points`` points and a score below ``small_min_score``.
Their points keep their class; within ``join_radius`` metres of a point of a kept instance of the
same class they join the nearest such instance, otherwise they get instance 0. Kept instances are
renumbered 1..K'' in their original (score) order.

``nearest_index`` finds, for the points outside the voxel range, the nearest in-range point within
a radius (3-D distance, lowest index on ties), exactly as a brute-force search would; the
predictor gives them its class.
"""

from __future__ import annotations

import logging
import math

import numpy as np

__all__ = ["filter_instances", "nearest_index"]

logger = logging.getLogger(__name__)

# Query/candidate pairs per block of the brute-force searches (float64: 2 MiB a block).
_BLOCK_PAIRS = 1 << 18
# Search depths, metres, of the boundary shells ``nearest_index`` tries before the whole set.
_SHELLS = (0.5, 2.0, 8.0)


def _nearest_brute(q: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(int64[P] index, float64[P] squared distance) of the nearest of the candidates c
    (float[K, D], K >= 1) to each query q (float[P, D]); the lowest index on ties."""
    idx = np.empty(q.shape[0], dtype=np.int64)
    best = np.empty(q.shape[0], dtype=np.float64)
    step = max(1, _BLOCK_PAIRS // c.shape[0])
    for s in range(0, q.shape[0], step):
        qb = q[s:s + step]
        # |q - c|^2 in float64 from the coordinates directly (no cancellation-prone expansion).
        d = np.zeros((qb.shape[0], c.shape[0]), dtype=np.float64)
        for k in range(q.shape[1]):
            e = qb[:, k:k + 1] - c[None, :, k]
            d += e * e
        idx[s:s + step] = d.argmin(axis=1)
        best[s:s + step] = d[np.arange(qb.shape[0]), idx[s:s + step]]
    return idx, best


def nearest_index(queries: np.ndarray, points: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  max_distance: float = math.inf) -> np.ndarray:
    """int64[Q]: index into ``points`` (float[N, 3], inside the box [lo, hi]) of the nearest point
    to each query (float[Q, 3], outside the box) by 3-D distance, the lowest index on ties, or -1
    when no point lies within ``max_distance`` metres: the brute force's answer, found on thin
    shells of the box.

    Why a shell is enough: a query beyond face f of the box (say z > hi_z) is at least
    ``hi_z - p_z`` from any point p inside, so once its best distance among the points at depth
    <= t under face f is <= t, no deeper point can be nearer or as near. A finite
    ``max_distance`` is one shell of that depth; otherwise shells of growing depth are tried and
    the queries left over are searched against every point.
    """
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if math.isfinite(max_distance):
        return _grid_nearest(q, np.asarray(points).reshape(-1, 3), lo, hi, float(max_distance))
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full(q.shape[0], -1, dtype=np.int64)
    if q.shape[0] == 0 or p.shape[0] == 0:
        return out
    # One violated face per query: the one it lies farthest beyond.
    face = np.concatenate([lo[None] - q, q - hi[None]], axis=1).argmax(axis=1)  # faces lo_x..lo_z, hi_x..hi_z
    depth = np.concatenate([p - lo[None], hi[None] - p], axis=1)  # [N, 6]: depth under each face
    todo = np.ones(q.shape[0], dtype=bool)
    for t in _SHELLS:
        for f in np.unique(face[todo]):
            qi = np.flatnonzero(todo & (face == f))
            cand = np.flatnonzero(depth[:, f] <= t)
            if cand.size == 0:
                continue
            j, d2 = _nearest_brute(q[qi], p[cand])
            settled = d2 <= t * t  # a point deeper than t is farther than t: it cannot beat or tie
            out[qi[settled]] = cand[j[settled]]
            todo[qi[settled]] = False
    if todo.any():
        rest = np.flatnonzero(todo)
        out[rest] = _nearest_brute(q[rest], p)[0]
    return out


def _grid_nearest(q: np.ndarray, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """``nearest_index`` for a finite radius: only points within ``radius`` of the box's boundary
    can be that near an outside query; they are bucketed into cubes of side ``radius``, and each
    query is compared with the points of the 27 cubes around its own (all its candidates)."""
    out = np.full(q.shape[0], -1, dtype=np.int64)
    if q.shape[0] == 0 or p.shape[0] == 0:
        return out
    gap = np.maximum(np.maximum(lo[None] - q, q - hi[None]), 0.0)
    qi = np.flatnonzero((gap * gap).sum(axis=1) <= radius * radius)
    # The shell, in the points' own dtype with a margin for its rounding; distances are float64.
    lo_in, hi_in = (lo + radius + 1e-3).astype(p.dtype), (hi - radius - 1e-3).astype(p.dtype)
    inner = np.ones(p.shape[0], dtype=bool)
    for k in range(3):  # column by column: far cheaper than a [N, 3] mask and .all(axis=1)
        col = p[:, k]
        inner &= col > lo_in[k]
        inner &= col < hi_in[k]
    ci = np.flatnonzero(~inner)
    if qi.size == 0 or ci.size == 0:
        return out
    size = max(radius, 1e-6)
    origin = lo - 2 * size
    dims = np.ceil((hi - lo) / size).astype(np.int64) + 5

    def key(cells: np.ndarray) -> np.ndarray:
        return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]

    pc = p[ci].astype(np.float64)
    cc = np.clip(np.floor((pc - origin) / size).astype(np.int64), 0, dims - 1)
    order = np.argsort(key(cc), kind="stable")
    ci, pc = ci[order], pc[order]
    keys, starts, counts = np.unique(key(cc[order]), return_index=True, return_counts=True)
    qc = np.clip(np.floor((q[qi] - origin) / size).astype(np.int64), 0, dims - 1)
    pair_q, pair_s, pair_n = [], [], []
    for off in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, -1).T:
        nk = key(np.clip(qc + off, 0, dims - 1))
        pos = np.minimum(np.searchsorted(keys, nk), keys.size - 1)
        hit = (keys[pos] == nk) & ((qc + off >= 0) & (qc + off < dims)).all(axis=1)
        pair_q.append(np.flatnonzero(hit))
        pair_s.append(starts[pos[hit]])
        pair_n.append(counts[pos[hit]])
    pq, ps, pn = np.concatenate(pair_q), np.concatenate(pair_s), np.concatenate(pair_n)
    if pq.size == 0:
        return out
    rep_q = np.repeat(pq, pn)
    logger.debug("nearest_index: %d queries, %d shell points, %d pairs", qi.size, ci.size, rep_q.size)
    first = np.cumsum(pn) - pn
    rep_k = np.repeat(ps - first, pn) + np.arange(rep_q.size)  # rows of the sorted shell
    d2 = ((q[qi[rep_q]] - pc[rep_k]) ** 2).sum(axis=1)
    rep_c = ci[rep_k]
    ok = d2 <= radius * radius
    rep_q, rep_c, d2 = rep_q[ok], rep_c[ok], d2[ok]
    if rep_q.size == 0:
        return out
    # Per query: the least distance, then the lowest index (the brute force's argmin).
    pick = np.lexsort((rep_c, d2, rep_q))
    first_of_q = pick[np.r_[True, rep_q[pick][1:] != rep_q[pick][:-1]]]
    out[qi[rep_q[first_of_q]]] = rep_c[first_of_q]
    return out


def _join_targets(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray, drop_pts: np.ndarray,
                  kept_pts: np.ndarray, radius: float) -> np.ndarray:
    """int32[len(drop_pts)]: for each dropped point, the instance of the nearest kept point of the
    same class within ``radius`` metres (3-D), or 0."""
    target = np.zeros(drop_pts.shape[0], dtype=np.int32)
    for cls in np.unique(semantic[drop_pts]):
        qi = np.flatnonzero(semantic[drop_pts] == cls)
        cand = kept_pts[semantic[kept_pts] == cls]
        if cand.size == 0:
            continue
        j, d2 = _nearest_brute(xyz[drop_pts[qi]].astype(np.float64), xyz[cand].astype(np.float64))
        near = d2 <= radius * radius
        target[qi[near]] = instance[cand[j[near]]]
    return target


def filter_instances(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray, scores: np.ndarray, *,
                     min_points: int, min_score: float, join_radius: float, small_points: int = 0,
                     small_min_score: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Drop small and low-score instances.

    xyz: float32[N, 3] metres; semantic: int64[N] classes (one per instance); instance: int32[N],
    1..K (0: none); scores: float32[K], score of instance k + 1 in row k, decreasing.
    An instance is dropped when it has fewer than ``min_points`` points, its score is below
    ``min_score``, or it has fewer than ``small_points`` points and a score below
    ``small_min_score`` (a small instance must be a confident one). A point of a dropped instance
    joins the kept instance of the nearest point of its own class within ``join_radius`` metres
    (0: never), else it gets instance 0.

    Returns (instance int32[N], renumbered 1..K'' in the kept instances' order; kept bool[K]).
    """
    k = scores.shape[0]
    counts = np.bincount(instance, minlength=k + 1)[1:]
    kept = (counts >= min_points) & (scores >= np.float32(min_score)) & (counts > 0)
    kept &= (counts >= small_points) | (scores >= np.float32(small_min_score))
    if kept.all():
        return instance, kept
    new_id = np.zeros(k + 1, dtype=np.int32)
    new_id[1:][kept] = np.arange(1, int(kept.sum()) + 1, dtype=np.int32)
    out = new_id[instance]
    drop_pts = np.flatnonzero((instance > 0) & (out == 0))
    kept_pts = np.flatnonzero(out > 0)
    if join_radius > 0 and drop_pts.size and kept_pts.size:
        out[drop_pts] = _join_targets(xyz, semantic, out, drop_pts, kept_pts, join_radius)
    return out, kept
