"""Training targets of SCAN in numpy (paper: "Network Details", "Multi-scale Sparse Supervision").

Everything is computed from the per-point labels of the scans of a batch and the ``Prepared`` that
``scan.runtime.preprocess.preprocess(points, config, batch=...)`` made of the same points, so the
targets line up row by row with the graph's outputs:

* ``semantic``: learning id of each in-range point (0 = ignored).
* ``voxel_soft[i]`` / ``voxel_mask[i]`` for blocks b2, b3, b4 (i = 0, 1, 2): the class ratios of the
  labelled points in each voxel of the block's scale, in the contract's voxel order; voxels without
  a labelled point are masked out.
* ``offsets`` / ``offset_mask``: ``centroid - point`` in (x, y), metres, for the points of thing
  instances.
* ``heatmap``: the BEV centroid distribution on the occupied BEV cells, in the heatmap's order:
  ``max over instances of exp(-d² / (2σ²))`` with ``d`` the distance, in cells, from the cell centre
  to the instance centroid; one peak cell per instance is set to exactly 1.

Instances. An instance is the set of in-range points of one scan of the batch that share one
instance key and have a thing class. The key is the full 32-bit SemanticKITTI label word (the same
instance id is reused across classes in real SemanticKITTI, and car / moving-car with one id are
two different objects); ``instance_keys_kitti`` builds it. A thing point whose instance id is 0
carries no instance annotation: it gets no offset target and belongs to no centroid. The centroid
is the mean (x, y) of the instance's in-range points (after augmentation: the targets are built on
the points the network sees).

Peak cells. The occupied cell that contains the centroid gets 1. When that cell is empty (a
centroid can fall between the two sides of a ring-shaped or L-shaped object), the occupied cell of
the instance's own points whose centre is nearest the centroid gets 1 instead (ties: the lower
(ix, iy)), so every instance has exactly one positive for the focal loss and its peak lies on the
object. Gaussian values elsewhere stay below 1: an occupied cell other than the centroid's is at
least half a cell from it, which caps it at exp(-1/8) for σ = 1 cell.

σ. The default ``HEATMAP_SIGMA_CELLS = 1`` cell (0.8 m in the paper's grid). A pedestrian fills one
cell and a car about 6 x 2: σ = 1 cell puts > 0.6 on the cells adjacent to the peak and < 0.02 three
cells away, so two pedestrians 1.6 m apart still give two separate maxima for the 3 x 3 NMS of the
post-processing, while a car's peak is not a lone positive among hard negatives (the focal loss
weights a negative by ``(1 - y)^4``: 0.02 next to a peak). Panoptic-PolarNet, which SCAN follows
for the BEV centroid representation, uses a fixed σ in cells as well.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from scan.runtime import contract
from scan.runtime.config import ScanConfig
from scan.runtime.labels import map_raw_to_learning
from scan.runtime.preprocess import Prepared
from scan.runtime.validate import check_array
from scan.runtime.voxel_hash import coord_keys

logger = logging.getLogger(__name__)

__all__ = [
    "HEATMAP_SIGMA_CELLS",
    "Targets",
    "instance_keys_kitti",
    "build_targets",
    "kitti_targets",
    "soft_voxel_labels",
    "block_scale_indices",
]

#: Default standard deviation of the Gaussian centroid heatmap, in BEV cells (see the module docstring).
HEATMAP_SIGMA_CELLS = 1.0
#: Instance-by-cell blocks of the heatmap rendering are bounded to this many float64 values.
_HEATMAP_BLOCK = 1 << 20


@dataclass(frozen=True)
class Targets:
    """Training targets of one batch, aligned with the graph outputs of the same ``Prepared``.

    semantic: int64[N], learning ids 0..C of the in-range points (0 = ignored).
    offsets: float32[N, 2], metres, centroid - point (x, y); 0 where ``offset_mask`` is False.
    offset_mask: bool[N], True for points of a thing instance.
    heatmap: float32[MB], in [0, 1], one value per occupied BEV cell (``prepared.bev_coords`` order).
    voxel_soft: three float32[Mk, C], class ratios per voxel at the scales of b2, b3, b4 (rows in
        ``prepared.voxel_coords[k]`` order, k = ``block_scale_indices(config)[i]``); column c is
        learning id c + 1; zero rows where the mask is False.
    voxel_mask: three bool[Mk], True for voxels with at least one labelled point.
    centroids: float32[K, 2], metres, the (x, y) centroid of each instance.
    centroid_batch: int64[K], the scan of each instance in the batch.
    peak_cells: int64[K], the BEV row set to 1 for each instance.
    point_instance: int64[N], row in ``centroids`` of each point's instance, -1 for none.
    """

    semantic: np.ndarray
    offsets: np.ndarray
    offset_mask: np.ndarray
    heatmap: np.ndarray
    voxel_soft: tuple[np.ndarray, ...]
    voxel_mask: tuple[np.ndarray, ...]
    centroids: np.ndarray
    centroid_batch: np.ndarray
    peak_cells: np.ndarray
    point_instance: np.ndarray


def instance_keys_kitti(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Learning ids and instance keys of SemanticKITTI label words.

    labels: uint32[N] (raw semantic id in the low 16 bits, instance id in the high 16).
    Returns (learning int64[N] in 0..19, key int64[N]): the key is the full label word, or -1 where
    the instance id is 0 (no instance annotation).
    """
    words = check_array(labels, "labels", ndim=1, kind="integer").astype(np.int64)
    if words.size and (words.min() < 0 or words.max() >= 1 << 32):
        raise ValueError(f"labels must lie in 0..2**32-1, got {words.min()}..{words.max()}")
    learning = map_raw_to_learning(words & 0xFFFF)
    key = np.where((words >> 16) > 0, words, -1)
    return learning, key


def block_scale_indices(config: ScanConfig) -> tuple[int, int, int]:
    """Scale index (into ``config.scales``) of blocks b2, b3 and b4, whose voxels the MSS head supervises."""
    return tuple(config.scales.index(config.block_scales[n]) for n in (1, 2, 3))  # type: ignore[return-value]


def soft_voxel_labels(learning: np.ndarray, p2v: np.ndarray, num_voxels: int,
                      num_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """Class ratios of the labelled points in each voxel.

    learning: int64[N] learning ids 0..num_classes (0 = ignored); p2v: int64[N] voxel row of each
    point. Returns (soft float32[num_voxels, num_classes], rows summing to 1 where labelled and 0
    elsewhere; mask bool[num_voxels], True where a voxel has at least one labelled point).
    """
    lab = learning > 0
    counts = np.bincount(p2v[lab] * num_classes + (learning[lab] - 1),
                         minlength=num_voxels * num_classes).reshape(num_voxels, num_classes)
    total = counts.sum(axis=1)
    mask = total > 0
    soft = np.zeros((num_voxels, num_classes), np.float32)
    soft[mask] = (counts[mask] / total[mask, None]).astype(np.float32)
    return soft, mask


def _bev_keys(cells: np.ndarray, config: ScanConfig) -> np.ndarray:
    """Keys int64[M] of (batch, ix, iy) int64[M, >=3] BEV cells: the pre-processing's voxel keys
    (``voxel_hash.coord_keys``) on the BEV grid as a grid of one z layer."""
    coords = np.zeros((cells.shape[0], 4), np.int64)
    coords[:, :3] = cells[:, :3]
    return coord_keys(coords, (*config.bev_shape, 1))[0]


def _bev_lookup(bev_coords: np.ndarray, config: ScanConfig) -> tuple[np.ndarray, np.ndarray]:
    """Sorted BEV keys (``_bev_keys``) and the BEV row of each."""
    keys = _bev_keys(bev_coords, config)
    order = np.argsort(keys, kind="stable")
    return keys[order], order


def _find_rows(sorted_keys: np.ndarray, rows: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Row of each query key in the BEV table, -1 where absent."""
    if sorted_keys.size == 0:
        return np.full(query.shape, -1, np.int64)
    pos = np.minimum(np.searchsorted(sorted_keys, query), sorted_keys.size - 1)
    return np.where(sorted_keys[pos] == query, rows[pos], -1).astype(np.int64)


def _render_heatmap(cells: np.ndarray, cell_batch: np.ndarray, centres: np.ndarray,
                    cent_batch: np.ndarray, sigma: float) -> np.ndarray:
    """max over instances of the same scan of exp(-d²/(2σ²)); cells, centres float64[., 2] in cell units."""
    heat = np.zeros(cells.shape[0], np.float64)
    for b in np.unique(cent_batch):
        ci = np.flatnonzero(cell_batch == b)
        ki = np.flatnonzero(cent_batch == b)
        if ci.size == 0:
            continue
        step = max(1, _HEATMAP_BLOCK // ci.size)
        cc = cells[ci]
        best = np.zeros(ci.size, np.float64)
        for s in range(0, ki.size, step):
            k = centres[ki[s:s + step]]
            d2 = ((cc[:, None, :] - k[None, :, :]) ** 2).sum(axis=2)
            best = np.maximum(best, np.exp(-d2 / (2.0 * sigma * sigma)).max(axis=1))
        heat[ci] = best
    return heat


def _check_target_inputs(learning: np.ndarray, instance_key: np.ndarray, prepared: Prepared,
                         config: ScanConfig, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """The labels as int64 arrays; ValueError naming what does not fit the prepared batch."""
    learning = check_array(learning, "learning", ndim=1, kind="integer").astype(np.int64)
    instance_key = check_array(instance_key, "instance_key", shape=learning.shape, kind="integer",
                               doc="N from learning").astype(np.int64)
    if prepared.in_range.size and prepared.in_range.max() >= learning.shape[0]:
        raise ValueError(f"labels cover {learning.shape[0]} points but the prepared scan indexes point "
                         f"{int(prepared.in_range.max())}")
    c = config.num_classes
    if learning.size and (learning.min() < 0 or learning.max() > c):
        raise ValueError(f"learning ids must lie in 0..{c}, got {learning.min()}..{learning.max()}")
    if not sigma > 0:
        raise ValueError(f"heatmap sigma must be positive, got {sigma}")
    return learning, instance_key


@dataclass(frozen=True)
class _Instances:
    """The thing instances of a batch: points idx (rows of in-range points) with instance inv[i]."""

    idx: np.ndarray  # int64[P] in-range rows of the points that belong to an instance
    inv: np.ndarray  # int64[P] their instance, 0..K-1
    centroids: np.ndarray  # float64[K, 2] metres
    batch: np.ndarray  # int64[K] scan of each instance


def _instances(sem: np.ndarray, key: np.ndarray, xy: np.ndarray, batch: np.ndarray,
               config: ScanConfig) -> _Instances:
    """Thing points with an annotated instance, keyed per scan of the batch, and their centroids."""
    things = np.isin(sem, np.asarray(config.thing_classes, np.int64)) & (key >= 0)
    idx = np.flatnonzero(things)
    ukeys, inv = np.unique(batch[idx] * (1 << 33) + key[idx], return_inverse=True)
    inv = inv.reshape(-1)
    k = ukeys.shape[0]
    counts = np.maximum(np.bincount(inv, minlength=k), 1).astype(np.float64)
    cent = np.stack([np.bincount(inv, weights=xy[idx, 0], minlength=k),
                     np.bincount(inv, weights=xy[idx, 1], minlength=k)], axis=1) / counts[:, None]
    return _Instances(idx=idx, inv=inv, centroids=cent, batch=(ukeys >> 33).astype(np.int64))


def _peak_cells(inst: _Instances, cent_cells: np.ndarray, prepared: Prepared, config: ScanConfig) -> np.ndarray:
    """The BEV row of each centroid's cell; a centroid in an empty cell moves to its object's nearest cell."""
    bev = prepared.bev_coords
    sorted_keys, rows = _bev_lookup(bev, config)
    cij = np.floor(cent_cells).astype(np.int64)
    peak = _find_rows(sorted_keys, rows, _bev_keys(np.column_stack([inst.batch, cij]), config))
    missing = np.flatnonzero(peak < 0)
    if missing.size:
        last = len(config.scales) - 1
        p2v = prepared.feeds[contract.point_to_voxel(last)]
        vc = prepared.voxel_coords[last][p2v[inst.idx]]  # (b, x, y, z) at the BEV scale
        prow = _find_rows(sorted_keys, rows, _bev_keys(vc, config))
        for m in missing:
            cand = np.unique(prow[inst.inv == m])
            d2 = (((bev[cand, 1:3] + 0.5) - cent_cells[m]) ** 2).sum(axis=1)
            # Lowest distance, then lowest (ix, iy): lexsort's last key is the primary one.
            peak[m] = cand[np.lexsort((bev[cand, 2], bev[cand, 1], d2))[0]]
        logger.debug("%d of %d centroids fall in empty BEV cells; peaks moved onto their objects",
                     missing.size, peak.size)
    return peak


def build_targets(learning: np.ndarray, instance_key: np.ndarray, prepared: Prepared,
                  config: ScanConfig, *, sigma: float = HEATMAP_SIGMA_CELLS) -> Targets:
    """All training targets of a batch.

    learning: int64[N_all] learning ids 0..config.num_classes of every input point (the points given
    to ``preprocess``, concatenated over the batch); instance_key: int64[N_all], equal for the points
    of one instance within a scan, -1 for none (see ``instance_keys_kitti``).
    prepared: the ``preprocess`` result of those points. sigma: heatmap Gaussian σ in BEV cells.
    """
    learning, instance_key = _check_target_inputs(learning, instance_key, prepared, config, sigma)
    sem = learning[prepared.in_range]
    key = instance_key[prepared.in_range]
    xy = prepared.points_xyz[:, :2].astype(np.float64)
    n = sem.shape[0]

    # Multi-scale soft voxel labels (b3 and b4 share a scale in the paper's config: computed once).
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for k in block_scale_indices(config):
        if k not in cache:
            cache[k] = soft_voxel_labels(sem, prepared.feeds[contract.point_to_voxel(k)],
                                         prepared.voxel_coords[k].shape[0], config.num_classes)
    voxel = [cache[k] for k in block_scale_indices(config)]

    inst = _instances(sem, key, xy, prepared.batch, config)
    point_instance = np.full(n, -1, np.int64)
    point_instance[inst.idx] = inst.inv
    offsets = np.zeros((n, 2), np.float32)
    offsets[inst.idx] = (inst.centroids[inst.inv] - xy[inst.idx]).astype(np.float32)
    offset_mask = np.zeros(n, bool)
    offset_mask[inst.idx] = True

    # Heatmap on the occupied BEV cells, distances in cell units; cell (i, j) spans [i, i + 1).
    bev = prepared.bev_coords
    cent_cells = (inst.centroids - np.asarray(config.range_min[:2], np.float64)) / np.asarray(config.bev_cell)
    heat = _render_heatmap(bev[:, 1:3].astype(np.float64) + 0.5, bev[:, 0], cent_cells, inst.batch,
                           sigma).astype(np.float32)
    # Only the peak cells may be 1 (the focal loss counts exact ones as positives). Every other cell
    # is at least half a cell from each centroid, but with a wide sigma its value still rounds to 1
    # in float32, so the cap is applied after the cast.
    heat = np.minimum(heat, np.nextafter(np.float32(1.0), np.float32(0.0)))
    peak = _peak_cells(inst, cent_cells, prepared, config)
    heat[peak] = 1.0

    return Targets(
        semantic=sem,
        offsets=offsets,
        offset_mask=offset_mask,
        heatmap=heat,
        voxel_soft=tuple(v[0] for v in voxel),
        voxel_mask=tuple(v[1] for v in voxel),
        centroids=inst.centroids.astype(np.float32),
        centroid_batch=inst.batch,
        peak_cells=peak,
        point_instance=point_instance,
    )


def kitti_targets(labels: np.ndarray, prepared: Prepared, config: ScanConfig, *,
                  sigma: float = HEATMAP_SIGMA_CELLS) -> Targets:
    """``build_targets`` from SemanticKITTI label words uint32[N_all] (concatenated over the batch)."""
    learning, key = instance_keys_kitti(labels)
    return build_targets(learning, key, prepared, config, sigma=sigma)
