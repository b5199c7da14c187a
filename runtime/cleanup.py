"""What the post-processing does after grouping: drop instances a stack should not see, and give
every point of a scan a class. The searches run in the optional compiled kernels
(``_postprocess_c``, a C extension built at install when a compiler is found) or, without them, in
numpy; both give the brute force's answer bit for bit.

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

try:
    from . import _postprocess_c as _compiled
except ImportError:  # the optional extension was not built: numpy does the searches
    _compiled = None

__all__ = ["compiled_available", "describe_searches", "filter_instances", "nearest_index", "outside_nearest",
           "radius_nearest"]

logger = logging.getLogger(__name__)

# Query/candidate pairs per block of the brute-force searches (float64: 2 MiB a block).
_BLOCK_PAIRS = 1 << 18
# Search depths, metres, of the boundary shells ``nearest_index`` tries before the whole set.
_SHELLS = (0.5, 2.0, 8.0)


def compiled_available() -> bool:
    """Whether the compiled search kernels (the optional ``_postprocess_c`` extension) are built."""
    return _compiled is not None


def describe_searches() -> str:
    """One line for ``--info`` and ``scan-bench``: which path the post-processing searches take."""
    if _compiled is not None:
        return "post-processing searches: compiled (scan.runtime._postprocess_c)"
    return ("post-processing searches: numpy (the optional C extension scan.runtime._postprocess_c was not built: "
            "reinstall where a C compiler is found)")


def compiled_kernels():
    """The ``_postprocess_c`` module, or None when it is not built (the numpy code runs)."""
    return _compiled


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


def outside_nearest(fed_xyz: np.ndarray, in_range: np.ndarray, points: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(int64[K] rows of the fed points, int64[K] rows of ``points``): the fed points (float[F, >=3],
    x, y, z first) that are not among the in-range rows ``in_range`` (int64[M], indices into the fed
    points), are finite and have one of ``points`` (float32[M, 3], the in-range points, inside the
    box [lo, hi]) within ``radius`` metres, ascending, each with the nearest such point
    (``nearest_index``)."""
    lo, hi, radius = np.asarray(lo, np.float64), np.asarray(hi, np.float64), float(radius)
    kernels = compiled_kernels()
    fed, rows = np.asarray(fed_xyz), np.asarray(in_range)
    if (kernels is not None and fed.dtype == np.float32 and fed.ndim == 2 and fed.shape[1] >= 3
            and fed.flags.c_contiguous and rows.dtype == np.int64 and points.dtype == np.float32
            and math.isfinite(radius)):
        skip = np.concatenate([lo + radius + 1e-3, hi - radius - 1e-3]).astype(np.float32).astype(np.float64)
        idx, near = np.empty(fed.shape[0], np.int64), np.empty(fed.shape[0], np.int64)  # pages past K stay untouched
        k = kernels.outside_nearest(fed, fed.shape[1], np.ascontiguousarray(rows), np.ascontiguousarray(points),
                                    np.concatenate([lo, hi]), skip, radius, idx, near)
        return idx[:k].copy(), near[:k].copy()
    outside = np.ones(fed.shape[0], dtype=bool)
    outside[rows] = False
    idx = np.flatnonzero(outside)
    q = np.asarray(fed[idx, :3], dtype=np.float64)
    finite = np.isfinite(q).all(axis=1)
    idx, q = idx[finite], q[finite]
    if idx.size == 0 or rows.size == 0:
        return idx[:0], idx[:0]
    near = nearest_index(q, points, lo, hi, max_distance=radius)
    found = near >= 0
    return idx[found], near[found]


def _grid_nearest(q: np.ndarray, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """``nearest_index`` for a finite radius: only the queries within ``radius`` of the box and the
    points within ``radius`` of its boundary (the shell) can be that near each other; the search
    (``radius_nearest``) compares the one with the other."""
    out = np.full(q.shape[0], -1, dtype=np.int64)
    if q.shape[0] == 0 or p.shape[0] == 0:
        return out
    gap = np.maximum(np.maximum(lo[None] - q, q - hi[None]), 0.0)
    qi = np.flatnonzero((gap * gap).sum(axis=1) <= radius * radius)
    if qi.size == 0:
        return out
    # The shell's inside, in the points' own dtype with a margin for its rounding; distances are float64.
    lo_in, hi_in = (lo + radius + 1e-3).astype(p.dtype), (hi - radius - 1e-3).astype(p.dtype)
    out[qi] = radius_nearest(q[qi], p, radius, skip=(lo_in, hi_in))
    return out


def radius_nearest(queries: np.ndarray, candidates: np.ndarray, radius: float, *,
                   skip: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """int64[Q]: row of the nearest of the candidates (float[C, 3], metres) to each query
    (float[Q, 3], metres) when its squared distance, float64 ``(dx² + dy²) + dz²``, is at most
    ``radius**2``; the lowest row on ties; -1 when none is that near. All coordinates finite.
    skip: (lo, hi) float[3] each: the candidates strictly inside that box (compared in their own
    dtype) take no part.

    The compiled kernel when the extension is built, else the numpy grid search; both give the
    brute force's answer.
    """
    q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(candidates)
    # float32 candidates go to the kernel as they are (it reads them as float64, exactly).
    c = np.ascontiguousarray(c, dtype=c.dtype if c.dtype in (np.float32, np.float64) else np.float64).reshape(-1, 3)
    radius = float(radius)
    if not (math.isfinite(radius) and radius >= 0):
        raise ValueError(f"radius must be a finite number >= 0, got {radius}")
    out = np.full(q.shape[0], -1, dtype=np.int64)
    if q.shape[0] == 0 or c.shape[0] == 0:
        return out
    box = (np.full(3, np.inf), np.full(3, -np.inf)) if skip is None else skip
    box = np.concatenate([np.asarray(b, c.dtype).reshape(3) for b in box]).astype(np.float64)
    kernels = compiled_kernels()
    if kernels is not None:
        kernels.radius_nearest(q, c, c.dtype.itemsize, box, radius, out)
        return out
    rows = np.arange(c.shape[0])
    if skip is not None:
        inner = np.ones(c.shape[0], dtype=bool)
        for k in range(3):  # column by column: far cheaper than a [N, 3] mask and .all(axis=1)
            col = c[:, k]
            inner &= col > box[k].astype(c.dtype)
            inner &= col < box[3 + k].astype(c.dtype)
        rows = np.flatnonzero(~inner)
        if rows.size == 0:
            return out
    near = _radius_nearest_numpy(q, c[rows].astype(np.float64), radius, out)
    found = near >= 0
    near[found] = rows[near[found]]
    return near


def _radius_nearest_numpy(q: np.ndarray, c: np.ndarray, radius: float, out: np.ndarray) -> np.ndarray:
    """``radius_nearest`` in numpy (q float64[Q, 3], c float64[C, 3], both non-empty; out int64[Q]
    of -1, filled and returned): the candidates are bucketed into cubes a little larger than the
    radius (a wide cloud gets larger ones, at most 2^16 per axis), and each query is compared with
    the candidates of the 27 cubes around its own, found as nine runs of the sorted cube keys.
    Column by column throughout: numpy's [N, 3] reductions cost far more than three 1-D passes."""
    qt, ct = np.ascontiguousarray(q.T), np.ascontiguousarray(c.T)
    lo_c, hi_c = ct.min(axis=1), ct.max(axis=1)
    # The margin keeps a candidate within the radius inside the 27 cubes despite rounding.
    size = max(radius * (1 + 1e-6), float((hi_c - lo_c).max()) / 2 ** 16, 1e-9)
    origin = lo_c - size
    dims = (np.floor((hi_c - origin) / size).astype(np.int64) + 2).tolist()
    inside = np.ones(q.shape[0], dtype=bool)
    for k in range(3):  # a query farther than the radius from the candidates' box has none
        inside &= (qt[k] >= lo_c[k] - radius) & (qt[k] <= hi_c[k] + radius)
    qi = np.flatnonzero(inside)

    def cells(coords: np.ndarray) -> list[np.ndarray]:
        return [np.clip(np.floor((coords[k] - origin[k]) / size).astype(np.int64), 0, dims[k] - 1) for k in range(3)]

    cx, cy, cz = cells(ct)
    keys = (cx * dims[1] + cy) * dims[2] + cz
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    qx, qy, qz = cells(qt[:, qi])
    # The three cubes of one (x, y) column are consecutive in key order: one run per column.
    z0, z1 = np.maximum(qz - 1, 0), np.minimum(qz + 1, dims[2] - 1)
    pair_q, pair_s, pair_n = [], [], []
    for dx in (-1, 0, 1):
        x = qx + dx
        for dy in (-1, 0, 1):
            y = qy + dy
            base = (x * dims[1] + y) * dims[2]
            start = np.searchsorted(sorted_keys, base + z0)
            count = np.searchsorted(sorted_keys, base + z1, side="right") - start
            count[(x < 0) | (x >= dims[0]) | (y < 0) | (y >= dims[1])] = 0
            hit = np.flatnonzero(count)
            pair_q.append(hit)
            pair_s.append(start[hit])
            pair_n.append(count[hit])
    pq, ps, pn = np.concatenate(pair_q), np.concatenate(pair_s), np.concatenate(pair_n)
    if pq.size == 0:
        return out
    rep_q = np.repeat(pq, pn)
    logger.debug("radius_nearest: %d queries, %d candidates, %d pairs", qi.size, c.shape[0], rep_q.size)
    first = np.cumsum(pn) - pn
    rep_c = order[np.repeat(ps - first, pn) + np.arange(rep_q.size)]  # candidate rows
    rows = qi[rep_q]
    d2 = np.zeros(rep_q.size)
    for k in range(3):  # (dx² + dy²) + dz², numpy's order for a row sum of three
        e = qt[k][rows] - ct[k][rep_c]
        d2 += e * e
    ok = np.flatnonzero(d2 <= radius * radius)
    rep_q, rep_c, d2 = rep_q[ok], rep_c[ok], d2[ok]
    if rep_q.size == 0:
        return out
    # Per query: the least distance, then the lowest row among those at it (the brute force's argmin).
    best = np.full(qi.size, np.inf)
    np.minimum.at(best, rep_q, d2)
    at_best = d2 == best[rep_q]
    low = np.full(qi.size, c.shape[0], dtype=np.int64)
    np.minimum.at(low, rep_q[at_best], rep_c[at_best])
    found = low < c.shape[0]
    out[qi[found]] = low[found]
    return out


def _join_targets(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray, drop_pts: np.ndarray,
                  kept_pts: np.ndarray, radius: float) -> np.ndarray:
    """int32[len(drop_pts)]: for each dropped point, the instance of the nearest kept point of the
    same class within ``radius`` metres (3-D; the lowest index on ties), or 0. One compiled search
    over all classes when the extension is built (a class loop of small numpy calls costs about a
    millisecond after the graph has run: cold caches), else one radius search per class."""
    target = np.zeros(drop_pts.shape[0], dtype=np.int32)
    kernels = compiled_kernels()
    if (kernels is not None and xyz.dtype == np.float32 and xyz.flags.c_contiguous and semantic.dtype == np.int64
            and semantic.flags.c_contiguous):
        near = np.empty(drop_pts.shape[0], dtype=np.int64)
        kernels.join_nearest(xyz, np.ascontiguousarray(drop_pts, np.int64), np.ascontiguousarray(kept_pts, np.int64),
                             semantic, float(radius), near)
        found = near >= 0
        target[found] = instance[near[found]]
        return target
    drop_cls, kept_cls = semantic[drop_pts], semantic[kept_pts]
    for cls in np.unique(drop_cls):
        qi = np.flatnonzero(drop_cls == cls)
        cand = kept_pts[kept_cls == cls]
        if cand.size == 0:
            continue
        j = radius_nearest(xyz[drop_pts[qi]], xyz[cand], radius)
        near = j >= 0
        target[qi[near]] = instance[cand[j[near]]]
    return target


def _filter_compiled(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray, scores: np.ndarray,
                     members: np.ndarray, min_points: int, min_score: float, join_radius: float, small_points: int,
                     small_min_score: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``filter_instances`` in one compiled call (``_postprocess_c.filter``: the same tests, in float32
    for the scores, and the same join) where the extension is built and the arrays suit it; None
    otherwise, and for members or ids out of bounds (the numpy code then says what is wrong)."""
    kernels = compiled_kernels()
    if (kernels is None or not math.isfinite(join_radius) or xyz.dtype != np.float32 or xyz.shape[1:] != (3,)
            or not xyz.flags.c_contiguous or semantic.dtype != np.int64 or not semantic.flags.c_contiguous
            or instance.dtype != np.int32 or not instance.flags.c_contiguous or scores.dtype != np.float32):
        return None
    out, kept = np.empty_like(instance), np.empty(scores.shape[0], np.uint8)
    rc = kernels.filter(xyz, semantic, instance, np.ascontiguousarray(scores), np.ascontiguousarray(members, np.int64),
                        int(min_points), float(np.float32(min_score)), int(small_points),
                        float(np.float32(small_min_score)), float(join_radius), out, kept)
    return None if rc < 0 else (instance if rc == 1 else out, kept.view(bool))


def filter_instances(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray, scores: np.ndarray, *,
                     min_points: int, min_score: float, join_radius: float, small_points: int = 0,
                     small_min_score: float = 0.0, members: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Drop small and low-score instances.

    xyz: float32[N, 3] metres; semantic: int64[N] classes (one per instance); instance: int32[N],
    1..K (0: none); scores: float32[K], score of instance k + 1 in row k, decreasing.
    An instance is dropped when it has fewer than ``min_points`` points, its score is below
    ``min_score``, or it has fewer than ``small_points`` points and a score below
    ``small_min_score`` (a small instance must be a confident one). A point of a dropped instance
    joins the kept instance of the nearest point of its own class within ``join_radius`` metres
    (0: never), else it gets instance 0. members: int64, the rows where ``instance`` is not 0,
    ascending, when the caller knows them (saves a pass over all N points).

    Returns (instance int32[N], renumbered 1..K'' in the kept instances' order; kept bool[K]).
    """
    k = scores.shape[0]
    if members is None:
        members = np.flatnonzero(instance)  # the few points of some instance: the rest stay 0
    done = _filter_compiled(xyz, semantic, instance, scores, members, min_points, min_score, join_radius,
                            small_points, small_min_score)
    if done is not None:
        return done
    ids = instance[members]
    counts = np.bincount(ids, minlength=k + 1)[1:]
    kept = (counts >= min_points) & (scores >= np.float32(min_score)) & (counts > 0)
    kept &= (counts >= small_points) | (scores >= np.float32(small_min_score))
    if kept.all():
        return instance, kept
    new_id = np.zeros(k + 1, dtype=np.int32)
    new_id[1:][kept] = np.arange(1, int(kept.sum()) + 1, dtype=np.int32)
    renamed = new_id[ids]
    out = np.zeros(instance.shape[0], dtype=np.int32)
    out[members] = renamed
    drop_pts, kept_pts = members[renamed == 0], members[renamed > 0]
    if join_radius > 0 and drop_pts.size and kept_pts.size:
        out[drop_pts] = _join_targets(xyz, semantic, out, drop_pts, kept_pts, join_radius)
    return out, kept
