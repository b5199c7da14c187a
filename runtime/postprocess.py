"""SCAN panoptic post-processing (paper, "Panoptic Inference") in numpy; the heatmap's cell checks and
NMS, the nearest-centroid search, the classes from the graph's argmax and the per-point outputs run
in the optional compiled kernels (``_postprocess_c``) when they are built, with the same results bit
for bit.

The graph gives per-point semantic logits and (x, y) offsets to the instance centroid, and one
centroid score per occupied BEV cell. This module turns them into panoptic labels:

1. ``find_centroids``: sparse kernel x kernel (3 x 3) max-pool NMS on the BEV heatmap (compiled:
   each cell tested against its window's occupied cells, the same cells kept); a cell
   survives when its score is unchanged by the pooling (it equals the maximum over the occupied
   cells of its window) and exceeds the threshold; the top K survivors by score are the
   centroids.
2. ``postprocess``: semantic class = argmax of the logits; thing points are shifted by their
   offsets and assigned to the nearest centroid; centroids that get no point are dropped and the
   others renumbered 1..K' in decreasing-score order; each instance takes the majority semantic
   class of its points; stuff points (and thing points when there is no centroid) get instance 0;
   each point's confidence is the softmax probability of its final class; instances under
   ``config.min_instance_points`` points or ``config.instance_min_score`` are then dropped
   (``cleanup.filter_instances``).
3. ``assemble_labels``: the packed SemanticKITTI ``.label`` words of the whole scan (points
   outside the range get 0).

Everything is vectorised and deterministic: equal scores are ordered by cell index, equal distances
go to the lower centroid index, equal votes to the lower learning id.
"""

from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass

import numpy as np

from .cleanup import compiled_kernels, filter_instances
from .config import MAX_INSTANCE_ID, ScanConfig, check_top_k
from .validate import all_finite, check_array

__all__ = [
    "MAX_INSTANCE_ID",
    "PanopticOutput",
    "find_centroids",
    "class_confidence",
    "postprocess",
    "assemble_labels",
]

logger = logging.getLogger(__name__)

# Point/centroid pairs per block of the brute-force distance computation: 2^16 float32 (256 KiB)
# stays in L2 cache, which is what makes the blocked loop fast; it also bounds the memory.
_BLOCK_PAIRS = 1 << 16
# Below this many pairs the brute force is cheaper than building the candidate grid.
_GRID_MIN_PAIRS = 1 << 17
# Up to this many pairs the compiled brute force (a few ms) beats the candidate grid's set-up.
_COMPILED_MAX_PAIRS = 1 << 24
# Grid cells per centroid of the candidate grid (more cells: fewer candidates per cell, more setup).
_GRID_CELLS_PER_CENTROID = 8
_GRID_MAX_SIDE = 128
# Cell x centroid pairs of the grid set-up (float64 tables of 8 MiB each at most).
_GRID_MAX_PAIRS = 1 << 20
# More candidates in some cell than this (or than K / 2) and the slot loop loses to the brute force.
_GRID_MAX_WIDTH = 32
# Beyond this many metres a float32 squared distance might overflow; the brute force takes over.
_GRID_MAX_COORD = 1e15
# The compiled NMS tests every cell of the window (the numpy path is separable): up to 9 x 9 cells,
# on BEV grids of up to 2^26 cells (its dense score grid: 256 MiB at most).
_COMPILED_MAX_KERNEL = 9
_COMPILED_MAX_CELLS = 1 << 26


@dataclass(frozen=True)
class PanopticOutput:
    """Panoptic prediction for the N in-range points of one scan.

    semantic: int64[N], learning ids 1..C (after the majority vote inside each instance).
    instance: int32[N], 1..K' for points of a thing instance, 0 for stuff and unassigned points.
    centroids: float32[K', 2], metres (x, y) of the kept centroids; instance id k + 1 is row k.
    scores: float32[K'], their heatmap scores, decreasing.
    confidence: float32[N], softmax probability of each point's (final) semantic class.
    """

    semantic: np.ndarray
    instance: np.ndarray
    centroids: np.ndarray
    scores: np.ndarray
    confidence: np.ndarray


# ----- argument checks --------------------------------------------------------------------------


def _resolve_top_k(top_k: int | None, config: ScanConfig) -> int:
    """top_k, or config.top_k when None; an integer in 0..32767 (0: no centroid)."""
    return check_top_k(config.top_k if top_k is None else top_k)


def _resolve_threshold(threshold: float | None, config: ScanConfig) -> float:
    """threshold, or config.score_threshold when None; a finite number."""
    t = config.score_threshold if threshold is None else threshold
    if isinstance(t, bool) or not isinstance(t, numbers.Real) or not math.isfinite(float(t)):
        raise ValueError(f"threshold must be a finite number, got {t!r}")
    return float(t)


def _resolve_kernel(kernel: int | None, config: ScanConfig) -> int:
    """kernel, or config.nms_kernel when None; an odd integer >= 1."""
    k = config.nms_kernel if kernel is None else kernel
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1 or k % 2 == 0:
        raise ValueError(f"kernel must be an odd integer >= 1, got {k!r}")
    return int(k)


def _float32(a: object, name: str, shape: tuple[int | str, ...], doc: str = "",
             finite: bool = False) -> np.ndarray:
    """``a`` checked by ``validate.check_array`` (numeric, ``shape``) and returned as float32
    (no copy when it already is); ``finite`` is checked after the cast, on the values used."""
    arr = check_array(a, name, shape=shape, kind="numeric", doc=doc).astype(np.float32, copy=False)
    return check_array(arr, name, finite=True) if finite else arr


def _check_heatmap(heatmap: np.ndarray, bev_coords: np.ndarray,
                   config: ScanConfig) -> tuple[np.ndarray, np.ndarray]:
    """Validated float32[M] scores and int64[M] linear cell indices ix * H + iy."""
    heat = _float32(heatmap, "heatmap", ("M",))
    m = heat.shape[0]
    coords = check_array(bev_coords, "bev_coords", shape=(m, 2), kind="integer",
                         doc=f"ix, iy; M = len(heatmap) = {m}")
    w, h = config.bev_shape
    kernels = compiled_kernels()
    if kernels is not None and m and w * h <= _COMPILED_MAX_CELLS and coords.dtype == np.int64:
        lin = np.empty(m, dtype=np.int64)
        if kernels.bev_cells(coords, w, h, lin) == 0:  # any strides; else the passes below word the error
            return check_array(heat, "heatmap", finite=True), lin
    coords = np.ascontiguousarray(coords, dtype=np.int64)
    if coords.size:
        lo, hi = coords.min(axis=0), coords.max(axis=0)
        if lo.min() < 0 or hi[0] >= w or hi[1] >= h:
            raise ValueError(
                f"bev_coords must lie on the {w} x {h} BEV grid (0 <= ix < {w}, 0 <= iy < {h}); "
                f"got ix in [{lo[0]}, {hi[0]}], iy in [{lo[1]}, {hi[1]}]")
    check_array(heat, "heatmap", finite=True)  # after the grid check: a cell off the grid is named first
    lin = coords[:, 0] * h + coords[:, 1]
    if lin.size:
        dup = np.bincount(lin, minlength=w * h)
        if dup.max() > 1:
            cell = int(np.argmax(dup))
            raise ValueError(
                f"bev_coords lists cell (ix={cell // h}, iy={cell % h}) {int(dup.max())} times; "
                f"each occupied BEV cell must appear once")
    return heat, lin


# ----- centroids ----------------------------------------------------------------------------------


def _window_max(grid: np.ndarray, kernel: int) -> np.ndarray:
    """Max over the kernel x kernel window of every cell of a dense float32[W, H] grid.

    Absent cells hold -inf, so they never win; a window max is separable (rows, then columns).
    """
    r = kernel // 2
    if r == 0:
        return grid
    w, h = grid.shape
    out = grid
    for axis, n in ((0, w), (1, h)):
        pad = [(0, 0), (0, 0)]
        pad[axis] = (r, r)
        p = np.pad(out, pad, constant_values=-np.inf)
        sl = [slice(None), slice(None)]
        sl[axis] = slice(0, n)
        acc = p[tuple(sl)].copy()
        for d in range(1, 2 * r + 1):
            sl[axis] = slice(d, d + n)
            np.maximum(acc, p[tuple(sl)], out=acc)
        out = acc
    return out


def _cell_centres(lin: np.ndarray, config: ScanConfig) -> np.ndarray:
    """float32[K, 2] metres: centres of the BEV cells with linear index ix * H + iy."""
    h = config.bev_shape[1]
    ix = lin // h
    iy = lin - ix * h
    cx = config.range_min[0] + (ix + 0.5) * config.bev_cell[0]
    cy = config.range_min[1] + (iy + 0.5) * config.bev_cell[1]
    return np.stack([cx, cy], axis=1).astype(np.float32)


def _find_centroid_cells(heat: np.ndarray, lin: np.ndarray, config: ScanConfig, top_k: int,
                         threshold: float, kernel: int) -> np.ndarray:
    """int64[K] indices into ``heat`` of the kept centroid cells, best first."""
    w, h = config.bev_shape
    if heat.size == 0 or top_k == 0:
        return np.zeros(0, dtype=np.int64)
    kernels = compiled_kernels()
    if kernels is not None and kernel <= _COMPILED_MAX_KERNEL and w * h <= _COMPILED_MAX_CELLS:
        keep = np.empty(heat.shape[0], dtype=np.int64)
        keep = keep[:kernels.nms_cells(np.ascontiguousarray(heat), lin, w, h, kernel, float(np.float32(threshold)),
                                       keep)]
    else:
        grid = np.full(w * h, -np.inf, dtype=np.float32)
        grid[lin] = heat
        pooled = _window_max(grid.reshape(w, h), kernel).reshape(-1)[lin]
        # pooled >= heat always; equality is "unchanged by the pooling" (plateaus keep every cell).
        keep = np.flatnonzero((heat >= pooled) & (heat > np.float32(threshold)))
    # lexsort: last key is primary; -score is exact in float32, cell index breaks ties.
    order = keep[np.lexsort((lin[keep], -heat[keep]))]
    return order[:top_k]


def find_centroids(heatmap: np.ndarray, bev_coords: np.ndarray, config: ScanConfig, *,
                   top_k: int | None = None, threshold: float | None = None,
                   kernel: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centroids from the sparse BEV heatmap by max-pool NMS, threshold and top K.

    heatmap: float32[M], score of each occupied BEV cell (sigmoid applied; any finite value works).
    bev_coords: int64[M, 2], the (ix, iy) cell of each score on the ``config.bev_shape`` grid; each
        cell at most once.
    top_k, threshold, kernel: override ``config.top_k`` (0..32767), ``config.score_threshold`` and
        ``config.nms_kernel`` (odd).

    A cell is kept when its score equals the maximum over the occupied cells of the kernel x kernel
    window centred on it (unoccupied cells are absent, not zeros) and is strictly greater than the
    threshold (both compared in float32, so a score of 0.1 does not exceed a threshold of 0.1).
    Equal scores inside one window (a plateau) are all kept: each is unchanged by the pooling.

    Returns (centroids float32[K, 2] metres, the cell centres
    ``range_min[:2] + (idx + 0.5) * bev_cell``; scores float32[K]), K <= top_k, sorted by decreasing
    score, equal scores by increasing cell index ix * H + iy (that is, by (ix, iy)).
    """
    top_k = _resolve_top_k(top_k, config)
    threshold = _resolve_threshold(threshold, config)
    kernel = _resolve_kernel(kernel, config)
    heat, lin = _check_heatmap(heatmap, bev_coords, config)
    sel = _find_centroid_cells(heat, lin, config, top_k, threshold, kernel)
    return _cell_centres(lin[sel], config), heat[sel].copy()


# ----- nearest centroid ---------------------------------------------------------------------------


def _nearest_brute(qx: np.ndarray, qy: np.ndarray, c: np.ndarray) -> np.ndarray:
    """int64[P]: index of the nearest of the K centroids c (float32[K, 2], metres) for each point
    (qx, qy) (float32[P] each, metres).

    Squared distances are computed in float32 as (qx - cx)^2 + (qy - cy)^2; argmin takes the first
    (lowest) index on ties. Blocked so that each block's P x K matrix stays in cache.
    """
    out = np.empty(qx.shape[0], dtype=np.int64)
    cx, cy = c[:, 0], c[:, 1]
    step = max(1, _BLOCK_PAIRS // max(1, c.shape[0]))
    for s in range(0, qx.shape[0], step):
        d = qx[s:s + step, None] - cx
        d *= d
        e = qy[s:s + step, None] - cy
        e *= e
        d += e
        out[s:s + step] = d.argmin(axis=1)
    return out


def _candidate_grid(qx: np.ndarray, qy: np.ndarray,
                    c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Cut the points' bounding box into square cells and list each cell's candidate centroids.

    A centroid is a candidate of a cell when its smallest possible squared distance to the
    (slightly enlarged) cell is at most the smallest largest squared distance of any centroid to
    it, with a relative margin far above float32 rounding (< 1e-6): every centroid that can be the
    float32 nearest of a point of the cell, ties included, is then a candidate.

    Returns (cell int64[P] of each point, counts int64[G] candidates per cell, table int64[L, G]
    with the candidates of cell g in ascending order in table[:counts[g], g], padded with K), or
    None when some cell has too many candidates (the grid would not save work) or the coordinates
    are so large that float32 squares might overflow.
    """
    k = c.shape[0]
    lo_x, lo_y = float(qx.min()), float(qy.min())
    ext_x, ext_y = float(qx.max()) - lo_x, float(qy.max()) - lo_y
    reach = max(abs(lo_x), abs(lo_y), abs(lo_x + ext_x), abs(lo_y + ext_y))
    if reach + float(np.abs(c).max()) > _GRID_MAX_COORD:
        return None  # float32 squares could overflow, which the error margins do not cover
    side = min(_GRID_MAX_SIDE, math.sqrt(_GRID_CELLS_PER_CENTROID * k),
               math.sqrt(_GRID_MAX_PAIRS / k))
    side = max(1, int(side))
    size = max(ext_x, ext_y) / side
    if not size > 0.0:
        size = 1.0  # all points at one spot: one cell
    gx = max(1, min(_GRID_MAX_SIDE, int(math.ceil(ext_x / size))))
    gy = max(1, min(_GRID_MAX_SIDE, int(math.ceil(ext_y / size))))
    inv = np.float32(1.0 / size)
    # float32 and truncation (q - lo >= 0) are cheaper than float64 floor; a point pushed into a
    # neighbouring cell by rounding lies within eps of it, and the boxes are enlarged by eps.
    ix = ((qx - np.float32(lo_x)) * inv).astype(np.int64)
    np.minimum(ix, gx - 1, out=ix)
    iy = ((qy - np.float32(lo_y)) * inv).astype(np.int64)
    np.minimum(iy, gy - 1, out=iy)
    cell = ix * gy + iy

    eps = 1e-4 * (1.0 + reach + size)
    c64 = c.astype(np.float64)

    def axis_bounds(lo: float, g: int, cc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = lo + np.arange(g)[:, None] * size - eps - cc  # float64[g, K]: box start - centroid
        b = a + (size + 2 * eps)                          # box end - centroid
        return np.maximum(np.maximum(a, -b), 0.0) ** 2, np.maximum(-a, b) ** 2

    nx, fx = axis_bounds(lo_x, gx, c64[:, 0])
    ny, fy = axis_bounds(lo_y, gy, c64[:, 1])
    near = (nx[:, None, :] + ny[None, :, :]).reshape(gx * gy, k)
    far = (fx[:, None, :] + fy[None, :, :]).reshape(gx * gy, k)
    bound = far.min(axis=1, keepdims=True) * (1.0 + 1e-5) + 1e-12
    is_cand = near <= bound
    counts = is_cand.sum(axis=1)
    width = int(counts.max())
    if width * 2 > k or width > _GRID_MAX_WIDTH:
        return None
    rows, cols = np.nonzero(is_cand)  # row-major: indices ascend within each cell
    start = np.cumsum(counts) - counts
    table = np.full((width, gx * gy), k, dtype=np.int64)
    table[np.arange(rows.shape[0]) - start[rows], rows] = cols
    return cell, counts, table


def _nearest_centroid(qx: np.ndarray, qy: np.ndarray, c: np.ndarray) -> np.ndarray:
    """int64[P]: the nearest centroid (lowest index on ties) of each shifted point, exactly the one
    ``_nearest_brute`` picks, found faster by skipping centroids that cannot win.

    qx, qy: float32[P], metres; c: float32[K, 2], metres, K >= 1; all finite.

    The compiled brute force (``_postprocess_c``, the same float32 arithmetic) when it is built and
    P x K is moderate. Otherwise points of a single-candidate cell (see ``_candidate_grid``) need no
    distance at all; the others scan their cell's candidates slot by slot with a running minimum, in
    the brute force's float32 arithmetic, keeping the first (lowest-index) candidate on ties.
    """
    p, k = qx.shape[0], c.shape[0]
    if k == 1:
        return np.zeros(p, dtype=np.int64)
    kernels = compiled_kernels()
    if kernels is not None and p * k <= _COMPILED_MAX_PAIRS:
        out = np.empty(p, dtype=np.int64)
        cols = [np.ascontiguousarray(a, np.float32) for a in (qx, qy, c[:, 0], c[:, 1])]
        kernels.nearest_centroid(*cols, out)
        return out
    if p * k < _GRID_MIN_PAIRS:
        return _nearest_brute(qx, qy, c)
    grid = _candidate_grid(qx, qy, c)
    if grid is None:
        return _nearest_brute(qx, qy, c)  # centroids placed so that little can be pruned
    cell, counts, table = grid
    out = table[0][cell]
    multi = np.flatnonzero(counts[cell] > 1)
    if multi.size == 0:
        return out
    cxp = np.append(c[:, 0], np.float32(np.inf))
    cyp = np.append(c[:, 1], np.float32(np.inf))
    tx, ty = cxp[table], cyp[table]
    cm, px, py = cell[multi], qx[multi], qy[multi]
    best = np.full(multi.shape[0], np.inf, dtype=np.float32)
    slot = np.zeros(multi.shape[0], dtype=np.int64)
    d = np.empty_like(best)
    e = np.empty_like(best)
    for j in range(table.shape[0]):
        np.subtract(px, tx[j][cm], out=d)
        d *= d
        np.subtract(py, ty[j][cm], out=e)
        e *= e
        d += e
        np.putmask(slot, d < best, j)
        np.minimum(best, d, out=best)
    out[multi] = table.reshape(-1)[slot * table.shape[1] + cm]
    return out


# ----- panoptic labels ----------------------------------------------------------------------------


def _check_point_outputs(points_xyz: np.ndarray, semantic_logits: np.ndarray, offsets: np.ndarray,
                         config: ScanConfig, vouched: bool = False
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validated float32 xyz [N, 3], logits [N, C] (finite unless ``vouched``: the graph's own
    finite probability vouches for them, ``_vouches``), offsets [N, 2], and the int64 thing
    learning ids of ``config``; ValueError naming the shapes otherwise."""
    xyz = _float32(points_xyz, "points_xyz", ("N", 3))
    n, c = xyz.shape[0], config.num_classes
    logits = _float32(semantic_logits, "semantic_logits", (n, c),
                      doc="N from points_xyz, C = config.num_classes", finite=not vouched)
    offs = _float32(offsets, "offsets", (n, 2), doc="N from points_xyz")
    things = np.asarray(config.thing_classes, dtype=np.int64)
    if things.size and (things.min() < 1 or things.max() > c):
        raise ValueError(f"config.thing_classes {tuple(config.thing_classes)} must lie in 1..{c}")
    return xyz, logits, offs, things


def _rows(a: object) -> int:
    """The first dimension of an array (-1 for anything else): how many points ``points_xyz`` gives."""
    return a.shape[0] if isinstance(a, np.ndarray) and a.ndim else -1


def _vouches(probability: object, n: int) -> bool:
    """Whether the graph's probability (float32[N], contract v3: the largest softmax value of each
    point's logits) is finite, which vouches for the logits it came from: a NaN or +inf logit makes
    every softmax value of its point NaN, so their maximum is not finite
    (``tests/test_postprocess_finite.py`` runs onnxruntime's Softmax and ReduceMax on such rows).
    A -inf logit leaves the probability finite and the argmax and probability right (the class
    can never win); the rows whose logits are read are tested where they are read."""
    if not (isinstance(probability, np.ndarray) and probability.dtype == np.float32 and probability.shape == (n,)):
        return False
    return not probability.size or bool(all_finite(probability))


def _check_class_outputs(argmax: np.ndarray | None, probability: np.ndarray | None, n: int, c: int,
                         things: np.ndarray, finite: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The graph's argmax (0..C-1) and float32[N] probability, validated, as (semantic int64[N] =
    argmax + 1, int64[P] thing rows (``_classes``), probability); None when neither is given.
    ValueError when only one is, or on a bad shape, index or probability. ``finite``: the
    probability is known to be finite (``_vouches`` said so)."""
    if argmax is None and probability is None:
        return None
    if argmax is None or probability is None:
        raise ValueError("semantic_argmax and semantic_probability go together: give both or neither")
    am = check_array(argmax, "semantic_argmax", shape=(n,), kind="integer",
                     doc="N from points_xyz").astype(np.int64, copy=False)
    semantic, thing_idx = _classes(am, things, c)
    prob = _float32(probability, "semantic_probability", (n,), doc="N from points_xyz", finite=not finite)
    return semantic, thing_idx, prob


def _classes(argmax: np.ndarray, things: np.ndarray, num_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """(semantic int64[N] = argmax + 1, int64[P] the rows whose class is in ``things``, ascending)
    from argmax integer[N]; ValueError when it leaves 0..C-1. One compiled pass (the range check
    included) when the extension is built."""
    is_thing = np.zeros(num_classes + 1, dtype=np.uint8)
    is_thing[things] = 1
    argmax = np.ascontiguousarray(argmax, np.int64)
    kernels = compiled_kernels()
    p = -1
    if kernels is not None:
        semantic, rows = np.empty_like(argmax), np.empty_like(argmax)  # rows: pages past P stay untouched
        p = kernels.classes(argmax, is_thing, semantic, rows)
    if p < 0 and argmax.size and (int(argmax.min()) < 0 or int(argmax.max()) >= num_classes):
        raise ValueError(f"semantic_argmax must lie in 0..{num_classes - 1} (C = config.num_classes), "
                         f"got [{int(argmax.min())}, {int(argmax.max())}]")
    if kernels is not None:
        return semantic, rows[:p].copy()
    semantic = argmax + 1
    return semantic, np.flatnonzero(is_thing.view(bool)[semantic])


def class_confidence(semantic_logits: np.ndarray, semantic: np.ndarray) -> np.ndarray:
    """float32[N]: the softmax probability of class ``semantic`` (learning ids 1..C) of each point.

    semantic_logits: float32[N, C], finite. Computed as 1 / sum_j exp(l_j - l_chosen), which
    cannot overflow where it matters: a term overflows to inf only when the chosen class is far
    from the best one, and the probability is then 0 to float32 precision.
    """
    n = semantic_logits.shape[0]
    chosen = semantic_logits[np.arange(n), semantic - 1]
    e = semantic_logits - chosen[:, None]
    with np.errstate(over="ignore"):
        np.exp(e, out=e)  # the one pass that costs: about 8 ms for 120k points x 19 classes
    return (np.float32(1.0) / e.sum(axis=1, dtype=np.float32)).astype(np.float32, copy=False)


def _assign_instances(xyz: np.ndarray, offs: np.ndarray, semantic: np.ndarray, thing_idx: np.ndarray,
                      centroids: np.ndarray, num_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Group the thing points around the centroids; ``semantic`` takes each instance's majority.

    xyz float32[N, 3], offs float32[N, 2] metres; semantic int64[N] learning ids, updated in place
    at ``thing_idx`` (int64[P]); centroids float32[K, 2] metres, K >= 1, best first.
    Returns (instance int32[N]: 1..K' in centroid order, 0 elsewhere; kept bool[K], centroids
    that got at least one point). One compiled call (``_postprocess_c.group``, the same arithmetic)
    when the extension is built and P x K is moderate.
    """
    kernels = compiled_kernels()
    k = centroids.shape[0]
    if (kernels is not None and thing_idx.size * k <= _COMPILED_MAX_PAIRS and xyz.flags.c_contiguous
            and offs.flags.c_contiguous and semantic.dtype == np.int64 and semantic.flags.c_contiguous):
        instance, kept = np.empty(xyz.shape[0], np.int32), np.empty(k, np.uint8)
        cx, cy = (np.ascontiguousarray(centroids[:, j]) for j in (0, 1))
        if kernels.group(xyz, offs, np.ascontiguousarray(thing_idx, np.int64), cx, cy, num_classes + 1, semantic,
                         instance, kept) == 0:
            return instance, kept.view(bool)
        raise ValueError("points_xyz or offsets contain NaN or infinite values at thing points")
    pts = np.take(xyz, thing_idx, axis=0)  # take: faster than fancy indexing of rows
    off = np.take(offs, thing_idx, axis=0)
    qx = pts[:, 0] + off[:, 0]
    qy = pts[:, 1] + off[:, 1]
    if not (np.isfinite(qx).all() and np.isfinite(qy).all()):
        raise ValueError("points_xyz or offsets contain NaN or infinite values at thing points")
    assign = _nearest_centroid(qx, qy, centroids)
    kept = np.bincount(assign, minlength=k) > 0
    new_id = np.cumsum(kept).astype(np.int32)  # consecutive ids, in score order, for kept rows
    instance = np.zeros(xyz.shape[0], dtype=np.int32)
    instance[thing_idx] = new_id[assign]
    c1 = num_classes + 1
    votes = np.bincount(assign * c1 + semantic[thing_idx], minlength=k * c1)
    majority = votes.reshape(k, c1).argmax(axis=1)  # first maximum: the lower learning id
    semantic[thing_idx] = majority[assign]
    return instance, kept


def postprocess(points_xyz: np.ndarray, semantic_logits: np.ndarray, offsets: np.ndarray,
                heatmap: np.ndarray, bev_coords: np.ndarray, config: ScanConfig, *,
                top_k: int | None = None, threshold: float | None = None,
                kernel: int | None = None, semantic_argmax: np.ndarray | None = None,
                semantic_probability: np.ndarray | None = None) -> PanopticOutput:
    """Panoptic labels of the N in-range points from the graph outputs.

    points_xyz: float32[N, 3], metres. semantic_logits: float32[N, C], C = config.num_classes,
    logit k for learning id k + 1. offsets: float32[N, 2], metres, predicted (x, y) vector from each
    point to its instance centroid. heatmap: float32[M] scores of the occupied BEV cells;
    bev_coords: int64[M, 2] their (ix, iy) cells (see ``find_centroids``, which also takes
    ``top_k``, ``threshold`` and ``kernel``).

    semantic = argmax + 1 (lowest id on equal logits). Thing points (semantic in
    ``config.thing_classes``) are shifted by their offsets and assigned to the nearest centroid in
    (x, y), computed in float32 (lower centroid index on ties). Centroids with no point are dropped
    and the rest renumbered 1..K' in decreasing-score order. Every point of an instance takes the
    most frequent semantic class of its points (lower learning id on ties). Stuff points, and all
    points when no centroid is found, get instance 0; a thing point without instance keeps its
    class. Instances with fewer than ``config.min_instance_points`` points or a score below
    ``config.instance_min_score`` are then dropped (``cleanup.filter_instances``: their points join
    the nearest kept instance of their class within ``config.instance_join_radius``, else get
    instance 0) and the rest renumbered. Instance ids stay below 32768 since top_k <= 32767.
    ``confidence`` is the softmax probability of each point's final class (after the vote, so it
    may be below 1 / C).

    semantic_argmax, semantic_probability: the graph's own argmax (int[N], 0..C-1) and softmax
    probability of it (float32[N]), contract v3's outputs; given together, they replace the numpy
    argmax and softmax (only the points whose class the vote changed get theirs from the logits).

    Raises ValueError, giving the shapes, when the shapes disagree or C != config.num_classes, and
    on NaN or infinite logits, probabilities, heatmap scores, or positions and offsets of thing
    points. With the graph's argmax and probability, the probability vouches for the logits: a NaN
    or +inf logit makes it NaN (the same error), while a -inf one beside finite ones is a class that
    cannot win and is an error only where the logits are read.
    """
    top_k = _resolve_top_k(top_k, config)
    threshold = _resolve_threshold(threshold, config)
    kernel = _resolve_kernel(kernel, config)
    vouched = semantic_argmax is not None and _vouches(semantic_probability, _rows(points_xyz))
    xyz, logits, offs, things = _check_point_outputs(points_xyz, semantic_logits, offsets, config, vouched)
    heat, lin = _check_heatmap(heatmap, bev_coords, config)

    c = config.num_classes
    given = _check_class_outputs(semantic_argmax, semantic_probability, xyz.shape[0], c, things, vouched)
    if given is None:
        semantic, thing_idx = _classes(np.argmax(logits, axis=1), things, c)
    else:
        semantic, thing_idx, _ = given

    sel = _find_centroid_cells(heat, lin, config, top_k, threshold, kernel)
    if sel.size == 0 or thing_idx.size == 0:
        confidence = class_confidence(logits, semantic) if given is None else given[2]
        return PanopticOutput(semantic=semantic, instance=np.zeros(xyz.shape[0], dtype=np.int32),
                              centroids=np.zeros((0, 2), dtype=np.float32),
                              scores=np.zeros(0, dtype=np.float32), confidence=confidence)
    centroids = _cell_centres(lin[sel], config)
    before_vote = np.take(semantic, thing_idx)
    instance, kept = _assign_instances(xyz, offs, semantic, thing_idx, centroids, c)
    centroids, scores = centroids[kept], heat[sel][kept]
    instance, big = filter_instances(xyz, semantic, instance, scores, min_points=config.min_instance_points,
                                     min_score=config.instance_min_score, join_radius=config.instance_join_radius,
                                     small_points=config.small_instance_points,
                                     small_min_score=config.small_instance_min_score, members=thing_idx)
    logger.debug("postprocess: %d points, %d thing points, %d of %d centroids kept, %d of them big enough",
                 xyz.shape[0], thing_idx.size, int(kept.sum()), sel.size, int(big.sum()))
    if given is None:
        confidence = class_confidence(logits, semantic)
    else:
        # Only a thing point whose class the vote changed needs another class's probability.
        changed = thing_idx[np.take(semantic, thing_idx) != before_vote]
        confidence = given[2].copy()
        changed_logits = np.take(logits, changed, axis=0)
        if changed_logits.size and not all_finite(changed_logits):
            check_array(logits, "semantic_logits", finite=True)  # words the error for all of them
        confidence[changed] = class_confidence(changed_logits, np.take(semantic, changed))
    return PanopticOutput(semantic=semantic, instance=instance, centroids=centroids[big],
                          scores=scores[big], confidence=confidence)


def assemble_labels(num_points: int, in_range: np.ndarray, semantic_raw: np.ndarray,
                    instance: np.ndarray) -> np.ndarray:
    """The SemanticKITTI ``.label`` words of a whole scan.

    num_points: points in the scan. in_range: int64[N], indices (distinct, in 0..num_points-1)
    of the in-range points in the scan, in the order of ``semantic_raw`` and ``instance``.
    semantic_raw: integer[N], RAW SemanticKITTI ids in 0..65535: map the learning ids of
    ``PanopticOutput.semantic`` first with ``scan.runtime.labels.map_learning_to_raw``.
    instance: integer[N] in 0..32767 (``PanopticOutput.instance``).

    Returns uint32[num_points]: ``instance << 16 | semantic_raw`` at the in-range points, 0
    elsewhere (points outside the range).
    """
    if (isinstance(num_points, bool) or not isinstance(num_points, numbers.Integral)
            or num_points < 0):
        raise ValueError(f"num_points must be a non-negative integer, got {num_points!r}")
    num_points = int(num_points)
    arrays = {}
    for name, a in (("in_range", in_range), ("semantic_raw", semantic_raw), ("instance", instance)):
        if np.asarray(a).dtype == bool:
            raise ValueError(f"{name}: expected an integer array, got dtype bool "
                             "(a boolean mask? pass np.flatnonzero(mask))")
        arrays[name] = check_array(a, name, ndim=1, kind="integer").astype(np.int64, copy=False)
    idx, sem, inst = arrays["in_range"], arrays["semantic_raw"], arrays["instance"]
    if not idx.shape == sem.shape == inst.shape:
        raise ValueError(f"in_range, semantic_raw and instance must have equal lengths, got "
                         f"{idx.shape[0]}, {sem.shape[0]} and {inst.shape[0]}")
    if idx.size:
        if idx.min() < 0 or idx.max() >= num_points:
            raise ValueError(f"in_range indices must lie in 0..{num_points - 1}, got "
                             f"[{idx.min()}, {idx.max()}]")
        if np.bincount(idx, minlength=num_points).max() > 1:
            raise ValueError("in_range lists a point more than once")
        if sem.min() < 0 or sem.max() > 0xFFFF:
            raise ValueError(f"semantic_raw must lie in 0..65535, got [{sem.min()}, {sem.max()}]")
        if inst.min() < 0 or inst.max() > MAX_INSTANCE_ID:
            raise ValueError(f"instance ids must lie in 0..{MAX_INSTANCE_ID} (the SemanticKITTI "
                             f"evaluator needs them below 32768), got [{inst.min()}, {inst.max()}]")
    return pack_labels(num_points, idx, sem, inst)


def scan_outputs(num_points: int, in_range: np.ndarray, semantic: np.ndarray, instance: np.ndarray,
                 confidence: np.ndarray, fill: np.ndarray, fill_class: np.ndarray,
                 lut: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """The per-point outputs of a whole scan: (labels uint32, semantic int64, instance int64,
    confidence float32), each [num_points]. in_range int64[N] (distinct), semantic int64[N],
    instance int32[N] and confidence float32[N] of the in-range points; fill int64[K] (distinct
    from in_range) and fill_class int64[K]: points outside the range that take a class (instance 0,
    confidence 0); every other point gets 0. lut: int64 table of the ids written for each class
    (``labels.KITTI_LEARNING_INV_LUT``: learning ids to raw ids), None to write the classes as they
    are. Valid by construction (``assemble_labels`` checks). One compiled pass per output when the
    extension is built."""
    kernels = compiled_kernels()
    args = [np.ascontiguousarray(a, dt) for a, dt in ((in_range, np.int64), (semantic, np.int64),
                                                     (instance, np.int32), (confidence, np.float32),
                                                     (fill, np.int64), (fill_class, np.int64))]
    table = np.zeros(0, np.int64) if lut is None else np.ascontiguousarray(lut, np.int64)
    if kernels is not None:
        outs = (np.empty(num_points, np.uint32), np.empty(num_points, np.int64), np.empty(num_points, np.int64),
                np.empty(num_points, np.float32))
        kernels.assemble(*args, table, *outs)
        return outs
    if lut is not None:
        args[1], args[5] = np.take(table, args[1]), np.take(table, args[5])
    labels = pack_labels(num_points, args[0], args[1], args[2])
    labels[args[4]] = args[5].astype(np.uint32)
    conf = np.zeros(num_points, dtype=np.float32)
    conf[args[0]] = args[3]
    # One pass each, straight into int64 (no uint32 temporary).
    return labels, np.bitwise_and(labels, 0xFFFF, dtype=np.int64), np.right_shift(labels, 16, dtype=np.int64), conf


def pack_labels(num_points: int, in_range: np.ndarray, semantic_raw: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """``assemble_labels`` without its checks, for callers whose arrays hold by construction
    (distinct in-range indices, ids in range): uint32[num_points] words."""
    labels = np.zeros(num_points, dtype=np.uint32)
    word = np.left_shift(instance, 16, dtype=np.uint32, casting="unsafe")  # one pass, no int64 temporaries
    np.bitwise_or(word, semantic_raw, out=word, casting="unsafe")
    labels[in_range] = word
    return labels
