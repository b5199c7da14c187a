"""SemanticKITTI / nuScenes panoptic evaluation in numpy, computing what the official evaluator computes.

This reproduces ``PanopticEval`` of the semantic-kitti-api (``auxiliary/eval_np.py``) together with the
summary of ``evaluate_panoptic.py``, and adds means over the classes present in the split. It never
imports torch, so it runs in the lean runtime install.

The rules, as the official code applies them (classes are learning ids, 0 = ignored):

* Points whose ground-truth class is ignored are dropped from ground truth and prediction first.
* Segments are formed per class: a segment is the set of points of one class that share one instance
  id (the upper 16 bits of the label word). Stuff is not special-cased: ground-truth stuff carries
  instance 0, so each stuff class is one segment per scan; a prediction that gives stuff points
  several instance ids makes several segments, exactly as the official code does. Because the key is
  (learning class, instance id), raw classes that share a learning class (car 10 and moving-car 252)
  with the same instance id form one segment.
* A ground-truth and a predicted segment of the same class match (TP) when their IoU > 0.5, where
  IoU = |g ∩ p| / (|g| + |p| − |g ∩ p|), all counted after dropping ignored points. A match is
  counted whatever the segment sizes. An unmatched ground-truth segment is an FN, an unmatched
  predicted segment an FP, only when it has at least ``min_points`` points (50 for SemanticKITTI,
  15 for nuScenes).
* TP, FP, FN, the sum of matched IoUs and the semantic confusion matrix accumulate over the whole
  split; the per-class figures come from the totals (not a mean over scans):
  SQ = ΣIoU / TP, RQ = TP / (TP + ½FP + ½FN), PQ = SQ · RQ (0 where the denominator is 0).
* PQ, SQ, RQ and mIoU are means over all evaluated classes (the 19 for SemanticKITTI), absent
  classes contributing 0, as in the official numbers. PQ† replaces PQ by the semantic IoU for stuff.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scan.runtime.dataset import KittiFrame, kitti_frames, prediction_path
from scan.runtime.io import ScanFileError, ScanFileNotFoundError, read_label
from scan.runtime.labels import (DATASET_CLASSES, KITTI_LEARNING_MAP, KITTI_SPLITS, KITTI_THING_IDS, class_tables,
                                 label_ids_of, map_raw_to_learning)
from scan.runtime.validate import check_array

logger = logging.getLogger(__name__)

__all__ = ["PanopticEvaluator", "evaluate_kitti", "NUSCENES_MIN_POINTS", "KITTI_MIN_POINTS"]

#: Smallest unmatched segment counted as FP/FN by the official SemanticKITTI evaluation.
KITTI_MIN_POINTS = 50
#: The same threshold for the nuScenes panoptic challenge.
NUSCENES_MIN_POINTS = 15

# Guards the divisions as the official code does (0 / eps = 0 for an absent class).
_EPS = 1e-15
# Segment keys are class * 2**32 + instance; instances must fit in 32 bits.
_INSTANCE_LIMIT = 1 << 32


class PanopticEvaluator:
    """Accumulates panoptic and semantic statistics over scans and summarises them.

    Args:
        num_classes: number of evaluated classes; learning ids run 0..num_classes (0 and the other
            ``ignore_ids`` are not evaluated).
        thing_ids: learning ids of the thing classes; every other evaluated id is stuff.
        ignore_ids: learning ids whose ground-truth points are dropped before everything.
        min_points: smallest unmatched segment (in points) counted as FP or FN.
        class_names: names indexed by learning id (length ``num_classes + 1``); defaults to the
            names of the dataset with ``num_classes`` classes (``labels.dataset_of``: SemanticKITTI
            19, nuScenes 16), else ``class_<id>``. The result's ``per_class`` entries name both ids:
            ``learning_id`` and, for those datasets, ``label_id`` (``labels.label_ids_of``).

    "Present" classes (for ``pq_present`` and ``miou_present``): an evaluated class is present when the
    split has ground-truth points of it or the prediction produced an FP segment of it (a predicted
    segment of at least ``min_points`` points matching nothing). So a class the data lacks is left
    out of these means unless the model hallucinates it, which still costs.
    """

    def __init__(
        self,
        num_classes: int = 19,
        thing_ids: Sequence[int] = KITTI_THING_IDS,
        ignore_ids: Sequence[int] = (0,),
        min_points: int = KITTI_MIN_POINTS,
        class_names: Sequence[str] | None = None,
    ) -> None:
        if num_classes < 1:
            raise ValueError(f"num_classes must be at least 1, got {num_classes}")
        if min_points < 0:
            raise ValueError(f"min_points must be non-negative, got {min_points}")
        size = num_classes + 1
        for name, ids in (("thing_ids", thing_ids), ("ignore_ids", ignore_ids)):
            bad = [int(i) for i in ids if not 0 <= int(i) < size]
            if bad:
                raise ValueError(f"{name} {bad} outside the learning ids 0..{num_classes}")
        if class_names is None:
            if num_classes in DATASET_CLASSES.values():
                class_names = class_tables(num_classes)["names"]
            else:
                class_names = tuple(f"class_{i}" for i in range(size))
        if len(class_names) != size:
            raise ValueError(
                f"class_names must name the {size} learning ids 0..{num_classes}, got {len(class_names)} names"
            )
        self.num_classes = int(num_classes)
        self.min_points = int(min_points)
        self.class_names: tuple[str, ...] = tuple(str(n) for n in class_names)
        self.label_ids = label_ids_of(num_classes) if num_classes in DATASET_CLASSES.values() else None
        self.ignore_ids: tuple[int, ...] = tuple(sorted({int(i) for i in ignore_ids}))
        self.include: tuple[int, ...] = tuple(i for i in range(size) if i not in self.ignore_ids)
        if not self.include:
            raise ValueError("every class is ignored: nothing to evaluate")
        self.thing_ids: tuple[int, ...] = tuple(i for i in self.include if i in {int(t) for t in thing_ids})
        self.stuff_ids: tuple[int, ...] = tuple(i for i in self.include if i not in self.thing_ids)
        self._ignore_lut = np.zeros(size, dtype=bool)
        self._ignore_lut[list(self.ignore_ids)] = True
        self.reset()

    def reset(self) -> None:
        """Forget every scan added so far."""
        size = self.num_classes + 1
        #: int64[C+1, C+1] point counts: rows = predicted class, columns = ground-truth class (as the
        #: official code); points of ignored ground truth are not counted.
        self.confusion = np.zeros((size, size), dtype=np.int64)
        self.tp = np.zeros(size, dtype=np.int64)
        self.fp = np.zeros(size, dtype=np.int64)
        self.fn = np.zeros(size, dtype=np.int64)
        #: float64[C+1]: sum of the IoUs of the matched (TP) pairs per class.
        self.iou_sum = np.zeros(size, dtype=np.float64)
        self.num_scans = 0

    def add(
        self,
        pred_semantic: np.ndarray,
        pred_instance: np.ndarray,
        gt_semantic: np.ndarray,
        gt_instance: np.ndarray,
    ) -> None:
        """Add one scan.

        pred_semantic, gt_semantic: int[N], learning ids 0..num_classes.
        pred_instance, gt_instance: int[N], instance ids 0..2**32-1 (``label >> 16`` for SemanticKITTI).
        Raises ValueError on arrays of different lengths or ids out of range.
        """
        ps, pi, gs, gi = (
            check_array(a, name, ndim=1, kind="integer")
            for name, a in (("pred_semantic", pred_semantic), ("pred_instance", pred_instance),
                            ("gt_semantic", gt_semantic), ("gt_instance", gt_instance))
        )
        n = gs.shape[0]
        if not ps.shape[0] == pi.shape[0] == gi.shape[0] == n:
            raise ValueError(
                f"length mismatch: pred_semantic {ps.shape[0]}, pred_instance {pi.shape[0]}, "
                f"gt_semantic {n}, gt_instance {gi.shape[0]} points"
            )
        ps, pi, gs, gi = (a.astype(np.int64) for a in (ps, pi, gs, gi))
        for name, a in (("pred_semantic", ps), ("gt_semantic", gs)):
            if a.size and (a.min() < 0 or a.max() > self.num_classes):
                raise ValueError(
                    f"{name} ids must lie in 0..{self.num_classes}, got range {a.min()}..{a.max()}"
                )
        for name, a in (("pred_instance", pi), ("gt_instance", gi)):
            if a.size and (a.min() < 0 or a.max() >= _INSTANCE_LIMIT):
                raise ValueError(f"{name} ids must lie in 0..2**32-1, got range {a.min()}..{a.max()}")

        keep = ~self._ignore_lut[gs]
        ps, pi, gs, gi = ps[keep], pi[keep], gs[keep], gi[keep]
        size = self.num_classes + 1
        self.confusion += np.bincount(ps * size + gs, minlength=size * size).reshape(size, size)
        self._add_panoptic(ps, pi, gs, gi)
        self.num_scans += 1

    def _add_panoptic(self, ps: np.ndarray, pi: np.ndarray, gs: np.ndarray, gi: np.ndarray) -> None:
        """Match the segments of one scan (ignored points already dropped); int64[N'] each."""
        # Points of every class are matched at once: a segment key carries its class in the high
        # part, so segments of different classes never share a key.
        pred_keys, pred_of_point, pred_area = np.unique(
            (ps << 32) | pi, return_inverse=True, return_counts=True
        )
        gt_keys, gt_of_point, gt_area = np.unique((gs << 32) | gi, return_inverse=True, return_counts=True)
        pred_class = pred_keys >> 32
        gt_class = gt_keys >> 32
        pred_valid = ~self._ignore_lut[pred_class]

        # Intersections only within one class: points whose predicted and true classes agree (the
        # true class is never ignored here, so neither is the predicted one).
        both = ps == gs
        pair_keys, inter = np.unique(
            gt_of_point[both].astype(np.int64) * pred_keys.shape[0] + pred_of_point[both], return_counts=True
        )
        pair_gt = pair_keys // pred_keys.shape[0]
        pair_pred = pair_keys % pred_keys.shape[0]
        union = gt_area[pair_gt] + pred_area[pair_pred] - inter
        iou = inter.astype(np.float64) / union.astype(np.float64)
        # IoU > 0.5 makes a match unique on both sides, so no assignment step is needed.
        match = iou > 0.5
        size = self.num_classes + 1
        matched_class = gt_class[pair_gt[match]]
        self.tp += np.bincount(matched_class, minlength=size)
        # Pairs come sorted by class, then gt instance; summing each class's IoUs of this scan with
        # np.sum before adding them to the total is the official order of float additions, so the
        # totals agree bit for bit.
        classes, starts = np.unique(matched_class, return_index=True)
        for c, chunk in zip(classes, np.split(iou[match], starts[1:])):
            self.iou_sum[c] += np.sum(chunk)

        gt_matched = np.zeros(gt_keys.shape[0], dtype=bool)
        gt_matched[pair_gt[match]] = True
        pred_matched = np.zeros(pred_keys.shape[0], dtype=bool)
        pred_matched[pair_pred[match]] = True
        fn_seg = ~gt_matched & (gt_area >= self.min_points)
        fp_seg = ~pred_matched & (pred_area >= self.min_points) & pred_valid
        self.fn += np.bincount(gt_class[fn_seg], minlength=size)
        self.fp += np.bincount(pred_class[fp_seg], minlength=size)

    def class_iou(self) -> np.ndarray:
        """float64[C+1]: semantic IoU per learning id from the confusion matrix (0 for ignored ids)."""
        # Columns of ignored ids are empty: those points were dropped in add(), which is what the
        # official code's zeroing of those columns amounts to.
        conf = self.confusion.astype(np.float64)
        tp = np.diag(conf)
        union = conf.sum(axis=1) + conf.sum(axis=0) - tp
        iou = tp / np.maximum(union, _EPS)
        iou[list(self.ignore_ids)] = 0.0
        return iou

    def result(self) -> dict[str, Any]:
        """Summary as JSON-able data: fractions in [0, 1], counts as ints.

        Keys: ``pq``, ``pq_dagger``, ``sq``, ``rq``, ``pq_things``, ``sq_things``, ``rq_things``,
        ``pq_stuff``, ``sq_stuff``, ``rq_stuff``, ``miou`` (means over all evaluated classes),
        ``pq_present``, ``sq_present``, ``rq_present``, ``miou_present``, ``present_classes``
        (means over, and names of, the present classes; 0 when none is present), ``num_scans``,
        ``min_points``, and ``per_class``: name → {pq, sq, rq, iou, tp, fp, fn, gt_points, present}.
        """
        tp = self.tp.astype(np.float64)
        sq = self.iou_sum / np.maximum(tp, _EPS)
        rq = tp / np.maximum(tp + 0.5 * self.fp + 0.5 * self.fn, _EPS)
        pq = sq * rq
        iou = self.class_iou()
        gt_points = self.confusion.sum(axis=0)
        present = [c for c in self.include if gt_points[c] > 0 or self.fp[c] > 0]
        dagger = np.where(np.isin(np.arange(pq.shape[0]), self.stuff_ids), iou, pq)

        def mean(values: np.ndarray, ids: Sequence[int]) -> float:
            return float(np.mean(values[list(ids)])) if len(ids) else 0.0

        per_class = {
            self.class_names[c]: {
                **class_ids(c, self.label_ids),
                "pq": float(pq[c]),
                "sq": float(sq[c]),
                "rq": float(rq[c]),
                "iou": float(iou[c]),
                "tp": int(self.tp[c]),
                "fp": int(self.fp[c]),
                "fn": int(self.fn[c]),
                "gt_points": int(gt_points[c]),
                "present": c in present,
            }
            for c in self.include
        }
        return {
            "pq": mean(pq, self.include),
            "pq_dagger": mean(dagger, self.include),
            "sq": mean(sq, self.include),
            "rq": mean(rq, self.include),
            "pq_things": mean(pq, self.thing_ids),
            "sq_things": mean(sq, self.thing_ids),
            "rq_things": mean(rq, self.thing_ids),
            "pq_stuff": mean(pq, self.stuff_ids),
            "sq_stuff": mean(sq, self.stuff_ids),
            "rq_stuff": mean(rq, self.stuff_ids),
            "miou": mean(iou, self.include),
            "pq_present": mean(pq, present),
            "sq_present": mean(sq, present),
            "rq_present": mean(rq, present),
            "miou_present": mean(iou, present),
            "present_classes": [self.class_names[c] for c in present],
            "num_scans": int(self.num_scans),
            "min_points": int(self.min_points),
            "per_class": per_class,
        }


def class_ids(learning_id: int, label_ids: Sequence[int] | None) -> dict[str, int]:
    """``{"learning_id": …, "label_id": …}`` of one class for a result's ``per_class`` entry
    (``label_id`` left out when the evaluator has no label ids)."""
    ids = {"learning_id": int(learning_id)}
    if label_ids is not None:
        ids["label_id"] = int(label_ids[learning_id])
    return ids


def _sequence_name(name: str | int) -> str:
    """``8``, ``"8"`` and ``"08"`` all name sequence ``"08"`` (as ``kitti_frames`` reads them)."""
    text = str(name)
    return f"{int(text):02d}" if text.isdigit() else text


def _read_scan_labels(frame: KittiFrame, predictions_root: Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth and predicted label words of one frame: uint32[N] each, N checked equal."""
    pred_path = Path(prediction_path(predictions_root, frame))
    return _read_label_pair(Path(frame.label_path), pred_path, f"sequence {frame.sequence} frame {frame.frame}")


def _read_label_pair(gt_path: Path, pred_path: Path, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth and predicted label words (uint32[N] each, N checked equal, the prediction's class
    ids checked) of one scan; ``what`` names the scan in the error of a missing prediction."""
    gt = read_label(gt_path)
    if not pred_path.is_file():
        raise ScanFileNotFoundError(
            f"{pred_path}: prediction missing for {what} (ground truth {gt_path} has {gt.shape[0]} points)"
        )
    pred = read_label(pred_path)
    if pred.shape[0] != gt.shape[0]:
        raise ScanFileError(
            f"{pred_path}: {pred.shape[0]} predicted labels but the ground truth {gt_path} has {gt.shape[0]} points"
        )
    _check_class_ids(pred, pred_path)
    return gt, pred


def _check_class_ids(pred: np.ndarray, path: Path) -> None:
    """ScanFileError when a prediction holds class ids that are no SemanticKITTI raw id (the learning
    map's keys; 0 is unlabeled): such a file was not written for this dataset, or is damaged."""
    semantic = (pred & 0xFFFF).astype(np.int64)
    known = np.zeros(1 << 16, bool)
    known[list(KITTI_LEARNING_MAP)] = True
    bad = ~known[semantic]
    if bad.any():
        ids = np.unique(semantic[bad])
        raise ScanFileError(
            f"{path}: {int(bad.sum()):,} of {pred.shape[0]:,} predicted labels have class ids that are not "
            f"SemanticKITTI raw ids ({', '.join(str(i) for i in ids[:5])}{', …' if ids.size > 5 else ''}); "
            "a prediction holds raw ids (the learning map's keys) in the low 16 bits of each word"
        )


def evaluate_kitti(
    dataset_root: str | os.PathLike[str],
    predictions_root: str | os.PathLike[str],
    split: str | None = "valid",
    *,
    min_points: int = KITTI_MIN_POINTS,
    sequences: Sequence[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Evaluate SemanticKITTI predictions of a split as the official ``evaluate_panoptic.py`` does.

    dataset_root: folder holding ``sequences/XX/labels/NNNNNN.label`` (raw ids, uint32 words).
    predictions_root: folder holding ``sequences/XX/predictions/NNNNNN.label`` for every labelled frame.
    split: ``train``, ``valid`` or ``test`` (test has no labels), or None for every sequence present;
        ``sequences`` narrows it (ValueError for a sequence outside the split).
    Frames are those ``kitti_frames`` lists (scans under ``velodyne/``), each of which must have labels.
    progress: called as ``progress(done, total)`` after each scan.
    Returns ``PanopticEvaluator.result()`` plus ``split`` and ``sequences``.
    Raises ScanFileError naming the file when a prediction or label is missing (ScanFileNotFoundError)
    or bad, or a prediction's length differs from the ground truth; DatasetNotFoundError (a
    ScanFileError) when the split holds no scan; ValueError for a sequence outside the split.
    """
    if sequences is None:
        frames = kitti_frames(dataset_root, split, require_labels=True)
    else:
        if isinstance(sequences, str):
            raise TypeError(f"sequences must be a list of names, got the string {sequences!r}")
        seqs = sorted({_sequence_name(s) for s in sequences})
        if split is not None:
            if split not in KITTI_SPLITS:
                raise ValueError(f"unknown split {split!r}; known: {sorted(KITTI_SPLITS)}")
            outside = [s for s in seqs if s not in KITTI_SPLITS[split]]
            if outside:
                raise ValueError(
                    f"sequences {outside} are not in split {split!r} (its sequences: {list(KITTI_SPLITS[split])})"
                )
        frames = kitti_frames(dataset_root, None, sequences=seqs, require_labels=True)
    evaluator = PanopticEvaluator(min_points=min_points)
    pred_root = Path(predictions_root)
    for done, frame in enumerate(frames, start=1):
        _add_label_words(evaluator, *_read_scan_labels(frame, pred_root))
        if progress is not None:
            progress(done, len(frames))
    result = evaluator.result()
    result["split"] = split
    result["sequences"] = sorted({str(f.sequence) for f in frames})
    logger.info("evaluated %d scans of split %s: PQ %.4f mIoU %.4f", len(frames), split, result["pq"], result["miou"])
    return result


def _add_label_words(evaluator: PanopticEvaluator, gt: np.ndarray, pred: np.ndarray) -> None:
    """Add one scan's ground-truth and predicted label words (uint32[N]: raw class id | instance << 16)."""
    evaluator.add(
        map_raw_to_learning(pred & 0xFFFF),
        (pred >> 16).astype(np.int64),
        map_raw_to_learning(gt & 0xFFFF),
        (gt >> 16).astype(np.int64),
    )


def label_file_pairs(
    labels: str | os.PathLike[str], predictions: str | os.PathLike[str]
) -> list[tuple[Path, Path]]:
    """Pair ground-truth and predicted ``.label`` files outside the SemanticKITTI layout.

    labels: one ``.label`` file, or a folder whose ``*.label`` files are the ground truth.
    predictions: a ``.label`` file (with a file of labels), or a folder holding ``STEM.label`` for
        each ground-truth ``STEM.label`` (what ``scan-infer SCAN.bin -o FOLDER`` writes).
    Returns (ground truth, prediction) paths in the ground truth's name order; a missing prediction
    is reported when it is read. Raises ScanFileNotFoundError naming the path that does not exist or
    the folder without ``.label`` files, ValueError for a folder of labels against one prediction file.
    """
    labels, predictions = Path(labels), Path(predictions)
    for path in (labels, predictions):
        if not path.exists():
            raise ScanFileNotFoundError(f"{path}: no such file or folder")
    if labels.is_dir():
        if not predictions.is_dir():
            raise ValueError(
                f"{predictions}: a file, but the labels {labels} are a folder; give a folder of predictions "
                "holding a STEM.label for each of its STEM.label files"
            )
        gt_files = sorted(p for p in labels.glob("*.label") if p.is_file())
        if not gt_files:
            raise ScanFileNotFoundError(f"{labels}: no .label files in this folder")
    else:
        gt_files = [labels]
    return [(gt, predictions / gt.name if predictions.is_dir() else predictions) for gt in gt_files]


def evaluate_label_files(
    pairs: Sequence[tuple[str | os.PathLike[str], str | os.PathLike[str]]],
    *,
    min_points: int = KITTI_MIN_POINTS,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Score (ground truth, prediction) ``.label`` pairs as ``evaluate_kitti`` scores a split.

    pairs: paths of SemanticKITTI label files (uint32 per point: raw class id | instance id << 16),
        from ``label_file_pairs`` or any list; metrics accumulate over all of them.
    progress: called as ``progress(done, total)`` after each pair.
    Returns ``PanopticEvaluator.result()`` plus ``labels`` (the ground-truth paths, as strings).
    Raises ScanFileError naming the file when a prediction is missing (ScanFileNotFoundError),
    unreadable, holds ids that are not raw SemanticKITTI ids, or differs in length from its ground
    truth; ValueError when ``pairs`` is empty.
    """
    if not pairs:
        raise ValueError("no label pairs to evaluate")
    evaluator = PanopticEvaluator(min_points=min_points)
    for done, (gt_path, pred_path) in enumerate(pairs, start=1):
        gt_path, pred_path = Path(gt_path), Path(pred_path)
        _add_label_words(evaluator, *_read_label_pair(gt_path, pred_path, f"the labels {gt_path.name}"))
        if progress is not None:
            progress(done, len(pairs))
    result = evaluator.result()
    result["labels"] = [str(Path(gt)) for gt, _ in pairs]
    logger.info("evaluated %d label pairs: PQ %.4f mIoU %.4f", len(pairs), result["pq"], result["miou"])
    return result
