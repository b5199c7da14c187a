"""4D panoptic evaluation (LSTQ, Aygün et al., CVPR 2021) under the SemanticKITTI rules, in numpy.

What the semantic-kitti-api's 4D evaluation (``eval_lstq``) computes, with the same rules:

* Classes are learning ids; points whose ground-truth class is ignored (0) are dropped first.
* S_cls is the mean semantic IoU over the evaluated classes (1..19 for SemanticKITTI), from the
  confusion matrix accumulated over every scan: the ``miou`` of ``scan.evaluate`` on the same
  predictions.
* Association is scored on ground-truth *tubes*: the points of one (thing class, instance id > 0)
  over a whole sequence. A tube counts when it has more than ``min_points`` points over the
  sequence (the official code keeps ``count > min_points``, 50 for SemanticKITTI). Predicted
  tubes are class-agnostic: a predicted instance id (> 0) over the sequence, all of its
  non-ignored points whatever their predicted class. Ids are per sequence.
* For ground-truth tube g and predicted tube p with TPA(p, g) common points,
  IoU(p, g) = TPA / (|p| + |g| - TPA), and the tube's association is
  A(g) = sum_p TPA(p, g) * IoU(p, g) / |g|. S_assoc = sum_g A(g) / (number of tubes), over the
  thing classes; the per-class table is the same mean over the tubes of each class.
* LSTQ = sqrt(S_assoc * S_cls).

It also counts id switches (CLEAR-MOT style): per ground-truth tube, the frames where one
predicted instance covers it at IoU > 0.5 within the frame, and how often that instance's id
differs from the one that covered it last.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scan.evaluate import KITTI_MIN_POINTS, _read_scan_labels, class_ids
from scan.runtime.dataset import kitti_frames
from scan.runtime.labels import KITTI_THING_IDS, class_tables, label_ids_of, map_raw_to_learning
from scan.runtime.validate import check_array

logger = logging.getLogger(__name__)

__all__ = ["LSTQEvaluator", "evaluate_kitti_4d"]

_EPS = 1e-15


class _SequenceStats:
    """Point counts of one sequence: predicted tube sizes, ground-truth tube sizes and their
    intersections, keyed by id (dicts of int → int, accumulated over frames)."""

    def __init__(self) -> None:
        self.pred: dict[int, int] = {}
        self.gt: dict[tuple[int, int], int] = {}
        self.inter: dict[tuple[int, int, int], int] = {}
        self.last_match: dict[tuple[int, int], int] = {}
        self.switches = 0


def _accumulate(table: dict, keys: Any, counts: np.ndarray) -> None:
    for k, c in zip(keys, counts.tolist()):
        table[k] = table.get(k, 0) + c


class LSTQEvaluator:
    """Accumulates 4D panoptic statistics over sequences of scans and summarises them as LSTQ.

    num_classes: evaluated learning ids 1..num_classes (0 is ignored); thing_ids: the classes whose
    instances are associated; min_points: a ground-truth tube counts when it has more points.
    """

    def __init__(self, num_classes: int = 19, thing_ids: Sequence[int] = KITTI_THING_IDS,
                 min_points: int = KITTI_MIN_POINTS, class_names: Sequence[str] | None = None) -> None:
        if num_classes < 1 or min_points < 0:
            raise ValueError(f"num_classes must be >= 1 and min_points >= 0, got {num_classes}, {min_points}")
        self.num_classes = int(num_classes)
        self.min_points = int(min_points)
        self.thing_ids = tuple(sorted({int(t) for t in thing_ids if 1 <= int(t) <= num_classes}))
        names = class_names if class_names is not None else (
            class_tables(num_classes)["names"] if num_classes in (16, 19) else [f"class_{i}" for i in
                                                                                 range(num_classes + 1)])
        self.class_names = tuple(str(n) for n in names)
        self.label_ids = label_ids_of(num_classes) if num_classes in (16, 19) else None
        self._thing_lut = np.zeros(num_classes + 1, dtype=bool)
        self._thing_lut[list(self.thing_ids)] = True
        self.reset()

    def reset(self) -> None:
        """Forget every scan."""
        size = self.num_classes + 1
        self.confusion = np.zeros((size, size), dtype=np.int64)  # rows predicted, columns true class
        self.sequences: dict[str, _SequenceStats] = {}
        self.num_scans = 0

    def add(self, sequence: str, pred_semantic: np.ndarray, pred_instance: np.ndarray,
            gt_semantic: np.ndarray, gt_instance: np.ndarray) -> None:
        """Add the next scan of ``sequence`` (scans of a sequence in time order).

        pred_semantic, gt_semantic: int[N] learning ids 0..num_classes; pred_instance, gt_instance:
        int[N] ids >= 0 (0: none), meaningful over the whole sequence.
        """
        arrs = [check_array(a, n, ndim=1, kind="integer").astype(np.int64)
                for n, a in (("pred_semantic", pred_semantic), ("pred_instance", pred_instance),
                             ("gt_semantic", gt_semantic), ("gt_instance", gt_instance))]
        if len({a.shape[0] for a in arrs}) != 1:
            raise ValueError(f"length mismatch: {[a.shape[0] for a in arrs]} points")
        ps, pi, gs, gi = arrs
        for name, a in (("pred_semantic", ps), ("gt_semantic", gs)):
            if a.size and (a.min() < 0 or a.max() > self.num_classes):
                raise ValueError(f"{name} ids must lie in 0..{self.num_classes}, got {a.min()}..{a.max()}")
        for name, a in (("pred_instance", pi), ("gt_instance", gi)):
            if a.size and a.min() < 0:
                raise ValueError(f"{name} ids must be >= 0, got {a.min()}")
        keep = gs != 0
        ps, pi, gs, gi = ps[keep], pi[keep], gs[keep], gi[keep]
        size = self.num_classes + 1
        self.confusion += np.bincount(ps * size + gs, minlength=size * size).reshape(size, size)
        st = self.sequences.setdefault(str(sequence), _SequenceStats())
        ids, counts = np.unique(pi[pi > 0], return_counts=True)
        _accumulate(st.pred, ids.tolist(), counts)
        tube = self._thing_lut[gs] & (gi > 0)
        keys, counts = np.unique(np.stack([gs[tube], gi[tube]], axis=1), axis=0, return_counts=True)
        _accumulate(st.gt, [tuple(k) for k in keys.tolist()], counts)
        both = tube & (pi > 0)
        keys, inter = np.unique(np.stack([gs[both], gi[both], pi[both]], axis=1), axis=0, return_counts=True)
        _accumulate(st.inter, [tuple(k) for k in keys.tolist()], inter)
        self._count_switches(st, keys, inter, gs, gi, pi, tube)
        self.num_scans += 1

    @staticmethod
    def _count_switches(st: _SequenceStats, keys: np.ndarray, inter: np.ndarray, gs: np.ndarray,
                        gi: np.ndarray, pi: np.ndarray, tube: np.ndarray) -> None:
        """Id switches of this frame: a tube covered (IoU > 0.5 in the frame) by another id than last."""
        if keys.shape[0] == 0:
            return
        g_keys, g_area = np.unique(np.stack([gs[tube], gi[tube]], axis=1), axis=0, return_counts=True)
        p_ids, p_area = np.unique(pi[pi > 0], return_counts=True)
        g_size = {tuple(k): int(a) for k, a in zip(g_keys.tolist(), g_area.tolist())}
        p_size = dict(zip(p_ids.tolist(), p_area.tolist()))
        for (c, g, p), n in zip(keys.tolist(), inter.tolist()):
            if n / (g_size[(c, g)] + p_size[p] - n) <= 0.5:
                continue
            last = st.last_match.get((c, g))
            if last is not None and last != p:
                st.switches += 1
            st.last_match[(c, g)] = p

    def class_iou(self) -> np.ndarray:
        """float64[C+1]: semantic IoU per learning id (0 for id 0)."""
        conf = self.confusion.astype(np.float64)
        tp = np.diag(conf)
        iou = tp / np.maximum(conf.sum(axis=0) + conf.sum(axis=1) - tp, _EPS)
        iou[0] = 0.0
        return iou

    def association(self) -> tuple[np.ndarray, np.ndarray]:
        """(float64[C+1] sum of tube associations per class, int64[C+1] tubes per class)."""
        size = self.num_classes + 1
        aq, tubes = np.zeros(size), np.zeros(size, dtype=np.int64)
        for st in self.sequences.values():
            inner: dict[tuple[int, int], float] = {}
            for (c, g, p), n in st.inter.items():
                gsz = st.gt[(c, g)]
                if gsz > self.min_points:
                    inner[(c, g)] = inner.get((c, g), 0.0) + n * (n / (gsz + st.pred[p] - n))
            for (c, g), gsz in st.gt.items():
                if gsz > self.min_points:
                    tubes[c] += 1
                    aq[c] += inner.get((c, g), 0.0) / gsz
        return aq, tubes

    def result(self) -> dict[str, Any]:
        """``lstq``, ``s_assoc``, ``s_cls`` (fractions), ``num_tubes``, ``id_switches``,
        ``num_scans``, ``min_points`` and ``per_class``: name → {assoc (None for stuff or a class
        without tubes), iou, tubes}."""
        iou = self.class_iou()
        include = list(range(1, self.num_classes + 1))
        s_cls = float(np.mean(iou[include]))
        aq, tubes = self.association()
        n_tubes = int(tubes[list(self.thing_ids)].sum())
        s_assoc = float(aq[list(self.thing_ids)].sum() / n_tubes) if n_tubes else 0.0
        per_class = {
            self.class_names[c]: {**class_ids(c, self.label_ids),
                                  "assoc": float(aq[c] / tubes[c]) if tubes[c] else None,
                                  "iou": float(iou[c]), "tubes": int(tubes[c])}
            for c in include
        }
        return {"lstq": math.sqrt(s_assoc * s_cls), "s_assoc": s_assoc, "s_cls": s_cls, "num_tubes": n_tubes,
                "id_switches": int(sum(st.switches for st in self.sequences.values())),
                "num_scans": self.num_scans, "min_points": self.min_points, "per_class": per_class}


def evaluate_kitti_4d(dataset_root: str | os.PathLike[str], predictions_root: str | os.PathLike[str],
                      split: str | None = "valid", *, min_points: int = KITTI_MIN_POINTS,
                      sequences: Sequence[str] | None = None,
                      progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """LSTQ of SemanticKITTI predictions (``sequences/XX/predictions/NNNNNN.label``, instance ids
    meant to last over each sequence, e.g. ``scan-infer --track``) against the labels of
    ``dataset_root``; the frames, split and errors as ``scan.evaluate.evaluate_kitti``.
    Returns ``LSTQEvaluator.result()`` plus ``split`` and ``sequences``."""
    seqs = None if sequences is None else sorted({f"{int(s):02d}" if str(s).isdigit() else str(s)
                                                  for s in sequences})
    frames = kitti_frames(dataset_root, None if seqs else split, sequences=seqs, require_labels=True)
    frames = sorted(frames, key=lambda f: (str(f.sequence), str(f.frame)))
    evaluator = LSTQEvaluator(min_points=min_points)
    root = Path(predictions_root)
    for done, frame in enumerate(frames, start=1):
        gt, pred = _read_scan_labels(frame, root)
        evaluator.add(str(frame.sequence), map_raw_to_learning(pred & 0xFFFF), (pred >> 16).astype(np.int64),
                      map_raw_to_learning(gt & 0xFFFF), (gt >> 16).astype(np.int64))
        if progress is not None:
            progress(done, len(frames))
    result = evaluator.result()
    result["split"] = split
    result["sequences"] = sorted({str(f.sequence) for f in frames})
    logger.info("4D: %d scans, LSTQ %.4f (S_assoc %.4f, S_cls %.4f)", len(frames), result["lstq"],
                result["s_assoc"], result["s_cls"])
    return result
