"""Tests of the official-exact panoptic evaluation (scan.evaluate) and the scan-eval CLI.

Hand-worked cases give their PQ arithmetic in comments; a brute-force oracle written with Python sets
(one class at a time, as the official ``eval_np.PanopticEval`` reads) checks random scans.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from scan.eval_cli import main as eval_main
from scan.evaluate import PanopticEvaluator, evaluate_kitti, evaluate_label_files, label_file_pairs
from scan.runtime.io import ScanFileError, read_label, write_bin, write_label
from scan.runtime.labels import KITTI_CLASS_NAMES, map_raw_to_learning

from helpers import NO_SAMPLE, SAMPLE_ROOT as SAMPLE

CAR, TRUCK, ROAD, SIDEWALK, VEGETATION = 1, 4, 9, 11, 15
TOL = dict(rel=1e-12, abs=1e-12)


def scan(*segments: tuple[int, int, int, int, int]) -> tuple[np.ndarray, ...]:
    """Concatenate blocks (n, gt_class, gt_inst, pred_class, pred_inst) into (ps, pi, gs, gi) int64[N]."""
    ps, pi, gs, gi = [], [], [], []
    for n, g_cls, g_inst, p_cls, p_inst in segments:
        gs += [g_cls] * n
        gi += [g_inst] * n
        ps += [p_cls] * n
        pi += [p_inst] * n
    return tuple(np.array(a, dtype=np.int64) for a in (ps, pi, gs, gi))


def evaluate(*scans: tuple[np.ndarray, ...], **kwargs: object) -> dict:
    ev = PanopticEvaluator(**kwargs)
    for s in scans:
        ev.add(*s)
    return ev.result()


def cls(result: dict, learning_id: int) -> dict:
    return result["per_class"][KITTI_CLASS_NAMES[learning_id]]


# --------------------------------------------------------------------------------------------------
# Brute-force oracle
# --------------------------------------------------------------------------------------------------


def oracle(scans: list[tuple[np.ndarray, ...]], num_classes: int, min_points: int) -> dict[str, np.ndarray]:
    """Per-class TP, FP, FN, IoU sum and semantic IoU, by sets of point indices, one class at a time."""
    tp, fp, fn = (np.zeros(num_classes + 1, dtype=np.int64) for _ in range(3))
    iou_sum = np.zeros(num_classes + 1)
    sem_tp, sem_fp, sem_fn = (np.zeros(num_classes + 1, dtype=np.int64) for _ in range(3))
    for ps, pi, gs, gi in scans:
        keep = gs != 0
        ps, pi, gs, gi = ps[keep], pi[keep], gs[keep], gi[keep]
        for c in range(1, num_classes + 1):
            sem_tp[c] += int(np.sum((ps == c) & (gs == c)))
            sem_fp[c] += int(np.sum((ps == c) & (gs != c)))
            sem_fn[c] += int(np.sum((ps != c) & (gs == c)))
            gt_segs: dict[int, set[int]] = defaultdict(set)
            pred_segs: dict[int, set[int]] = defaultdict(set)
            for i in np.flatnonzero(gs == c):
                gt_segs[int(gi[i])].add(int(i))
            for i in np.flatnonzero(ps == c):
                pred_segs[int(pi[i])].add(int(i))
            matched_g, matched_p = set(), set()
            for g, g_pts in gt_segs.items():
                for p, p_pts in pred_segs.items():
                    inter = len(g_pts & p_pts)
                    if inter and inter / len(g_pts | p_pts) > 0.5:
                        tp[c] += 1
                        iou_sum[c] += inter / len(g_pts | p_pts)
                        matched_g.add(g)
                        matched_p.add(p)
            fn[c] += sum(1 for g, pts in gt_segs.items() if g not in matched_g and len(pts) >= min_points)
            fp[c] += sum(1 for p, pts in pred_segs.items() if p not in matched_p and len(pts) >= min_points)
    union = sem_tp + sem_fp + sem_fn
    sem_iou = np.where(union > 0, sem_tp / np.maximum(union, 1), 0.0)
    return {"tp": tp, "fp": fp, "fn": fn, "iou_sum": iou_sum, "sem_iou": sem_iou}


def random_scan(rng: np.random.Generator, n_blocks: int = 40) -> tuple[np.ndarray, ...]:
    """Blocks of random size and class; the prediction re-labels random sub-blocks so that segments
    split, merge, shrink and spill over. Small instance pools make collisions across blocks."""
    sizes = rng.integers(5, 160, size=n_blocks)
    classes = rng.choice(np.arange(20), size=n_blocks, p=np.r_[0.1, np.full(8, 0.5 / 8), np.full(11, 0.4 / 11)])
    gs = np.repeat(classes, sizes)
    gi = np.repeat(np.where(classes <= 8, rng.integers(0, 6, size=n_blocks), 0), sizes)
    ps, pi = gs.copy(), gi.copy()
    for _ in range(30):
        start = int(rng.integers(0, gs.size))
        stop = min(gs.size, start + int(rng.integers(1, 120)))
        ps[start:stop] = rng.integers(0, 20)
        pi[start:stop] = rng.choice([0, 1, 2, 3, 65535])
    return ps, pi, gs, gi


# --------------------------------------------------------------------------------------------------
# Hand-worked cases
# --------------------------------------------------------------------------------------------------


def test_official_he_example() -> None:
    """The example shipped with the official eval_np.py (He et al.'s panoptic paper), min_points = 1.

    Classes 1 grass, 2 sky (stuff), 3 person, 4 dog (things); 50 ignored points.
    grass: gt 50, pred 40 grass + 10 sky, and 10 sky points predicted grass → IoU 40/60 = 2/3 (TP).
    sky: the same → 2/3.  person: pred 8 (200 pts) ⊃ gt 33 (150): IoU 150/200 = 3/4 (TP); pred 95
    (100) = gt 11 (100): IoU 1 (TP); gt 42 (50) ⊂ pred 8: IoU 50/200 → FN; a dog predicted person
    (pred 35, 50 pts) → FP.  SQ = 1.75/2, RQ = 2/(2 + ½ + ½) = 2/3, PQ = 7/12.  dog: FN → 0.
    PQ = (2/3 + 2/3 + 7/12 + 0)/4 = 23/48; SQ = (2/3 + 2/3 + 7/8)/4 = 53/96; RQ = (1 + 1 + 2/3)/4 = 2/3.
    mIoU: person tp 300, fp 50 → 6/7; (2/3 + 2/3 + 6/7 + 0)/4 = 23/42.
    """
    s = scan(
        (50, 0, 0, 0, 0),
        (40, 1, 0, 1, 0), (10, 1, 0, 2, 0),
        (40, 2, 0, 2, 0), (10, 2, 0, 1, 0),
        (50, 4, 22, 3, 35),
        (150, 3, 33, 3, 8), (50, 3, 42, 3, 8), (100, 3, 11, 3, 95),
    )
    r = evaluate(s, num_classes=4, thing_ids=(3, 4), min_points=1)
    assert r["pq"] == pytest.approx(23 / 48, **TOL)
    # what the official eval_np.py prints for this example (its __main__), bit for bit
    assert (r["pq"], r["sq"], r["rq"], r["miou"]) == (
        0.47916666666666663, 0.5520833333333333, 0.6666666666666666, 0.5476190476190476
    )
    assert r["sq"] == pytest.approx(53 / 96, **TOL)
    assert r["rq"] == pytest.approx(2 / 3, **TOL)
    assert r["miou"] == pytest.approx(23 / 42, **TOL)
    person = r["per_class"]["class_3"]
    assert (person["tp"], person["fp"], person["fn"]) == (2, 1, 1)
    assert person["pq"] == pytest.approx(7 / 12, **TOL)
    assert r["per_class"]["class_4"]["fn"] == 1


def test_perfect_prediction_with_renamed_instances() -> None:
    """Prediction = ground truth with other instance ids: PQ = SQ = RQ = IoU = 1 for the 3 classes
    present (car with 2 instances, road, vegetation), 0 for the 16 absent; PQ over 19 = 3/19."""
    s = scan(
        (80, CAR, 1, CAR, 7), (60, CAR, 2, CAR, 3),
        (200, ROAD, 0, ROAD, 0), (120, VEGETATION, 0, VEGETATION, 0),
        (30, 0, 0, CAR, 9),
    )
    r = evaluate(s)
    for c in (CAR, ROAD, VEGETATION):
        assert (cls(r, c)["pq"], cls(r, c)["sq"], cls(r, c)["rq"], cls(r, c)["iou"]) == (1.0, 1.0, 1.0, 1.0)
    assert (cls(r, CAR)["tp"], cls(r, CAR)["fp"], cls(r, CAR)["fn"]) == (2, 0, 0)
    assert r["present_classes"] == ["car", "road", "vegetation"]
    assert r["pq_present"] == r["miou_present"] == r["sq_present"] == r["rq_present"] == 1.0
    assert r["pq"] == pytest.approx(3 / 19, **TOL)
    assert r["miou"] == pytest.approx(3 / 19, **TOL)
    assert r["pq_things"] == pytest.approx(1 / 8, **TOL)
    assert r["pq_stuff"] == pytest.approx(2 / 11, **TOL)
    assert r["pq_dagger"] == pytest.approx(3 / 19, **TOL)


def test_merged_pair_of_cars() -> None:
    """Two gt cars, 70 and 50 points, predicted as one instance of 120 points.

    IoU(A, P) = 70/120 = 7/12 > 0.5 → TP; IoU(B, P) = 50/120 → B unmatched, 50 ≥ 50 → FN.
    SQ = 7/12, RQ = 1/(1 + ½) = 2/3, PQ = 7/18.
    """
    r = evaluate(scan((70, CAR, 1, CAR, 5), (50, CAR, 2, CAR, 5)))
    car = cls(r, CAR)
    assert (car["tp"], car["fp"], car["fn"]) == (1, 0, 1)
    assert car["sq"] == pytest.approx(7 / 12, **TOL)
    assert car["rq"] == pytest.approx(2 / 3, **TOL)
    assert car["pq"] == pytest.approx(7 / 18, **TOL)
    assert car["iou"] == 1.0  # semantics are all right


def test_merged_equal_cars_match_nothing() -> None:
    """Two gt cars of 60 points merged into one: both IoUs are exactly 0.5, not > 0.5 → no TP;
    FN 2, FP 1 (the 120-point prediction), PQ 0."""
    car = cls(evaluate(scan((60, CAR, 1, CAR, 5), (60, CAR, 2, CAR, 5))), CAR)
    assert (car["tp"], car["fp"], car["fn"], car["pq"]) == (0, 1, 2, 0.0)


def test_split_truck() -> None:
    """One gt truck predicted as two instances.

    100 points split 70/30: IoU 70/100 = 0.7 → TP; the 30-point piece is < 50 → no FP.
    SQ = 0.7, RQ = 1, PQ = 0.7.
    120 points split 65/55: IoU 65/120 = 13/24 → TP; the 55-point piece ≥ 50 → FP.
    SQ = 13/24, RQ = 1/(1 + ½) = 2/3, PQ = 13/36.
    """
    small = cls(evaluate(scan((70, TRUCK, 3, TRUCK, 1), (30, TRUCK, 3, TRUCK, 2))), TRUCK)
    assert (small["tp"], small["fp"], small["fn"]) == (1, 0, 0)
    assert small["pq"] == pytest.approx(0.7, **TOL)
    large = cls(evaluate(scan((65, TRUCK, 3, TRUCK, 1), (55, TRUCK, 3, TRUCK, 2))), TRUCK)
    assert (large["tp"], large["fp"], large["fn"]) == (1, 1, 0)
    assert large["sq"] == pytest.approx(13 / 24, **TOL)
    assert large["pq"] == pytest.approx(13 / 36, **TOL)


@pytest.mark.parametrize(("size", "min_points", "counted"), [(49, 50, 0), (50, 50, 1), (14, 15, 0), (15, 15, 1)])
def test_unmatched_prediction_counts_from_min_points(size: int, min_points: int, counted: int) -> None:
    """A car predicted on road points matches nothing: an FP only with at least min_points points.
    Road: gt 300, predicted road on 300 − size: IoU (300 − size)/300 > 0.5 → TP, never an FP."""
    s = scan((300 - size, ROAD, 0, ROAD, 0), (size, ROAD, 0, CAR, 4))
    r = evaluate(s, min_points=min_points)
    assert (cls(r, CAR)["tp"], cls(r, CAR)["fp"], cls(r, CAR)["fn"]) == (0, counted, 0)
    assert cls(r, ROAD)["sq"] == pytest.approx((300 - size) / 300, **TOL)
    assert r["present_classes"] == (["car", "road"] if counted else ["road"])


@pytest.mark.parametrize(("size", "counted"), [(49, 0), (50, 1)])
def test_unmatched_ground_truth_counts_from_min_points(size: int, counted: int) -> None:
    """A gt person predicted as road: an FN only with at least 50 points."""
    r = evaluate(scan((200, ROAD, 0, ROAD, 0), (size, 6, 2, ROAD, 0)))
    person = cls(r, 6)
    assert (person["tp"], person["fp"], person["fn"]) == (0, 0, counted)
    assert person["present"] and person["gt_points"] == size


def test_ignored_points_change_nothing() -> None:
    """Points with gt class 0 are dropped first, even where the prediction calls them a car and
    gives them the instance id of a real car: the result equals that of the scan without them."""
    base = scan((100, CAR, 1, CAR, 7), (60, CAR, 2, CAR, 8), (200, ROAD, 0, ROAD, 0))
    noisy = scan(
        (100, CAR, 1, CAR, 7), (60, CAR, 2, CAR, 8), (200, ROAD, 0, ROAD, 0),
        (300, 0, 0, CAR, 7),  # would make car 7 a 400-point segment: IoU 1/4
        (80, 0, 5, CAR, 12),  # would be an 80-point FP car
        (90, 0, 0, SIDEWALK, 0),  # would be a sidewalk FP and a sidewalk IoU of 0
        (40, 0, 3, 0, 0),
    )
    r_base, r_noisy = evaluate(base), evaluate(noisy)
    assert r_noisy == r_base
    assert cls(r_noisy, CAR)["pq"] == 1.0
    assert cls(r_noisy, SIDEWALK)["fp"] == 0 and not cls(r_noisy, SIDEWALK)["present"]


def test_miou_small_confusion() -> None:
    """gt road 15 points: 8 predicted road, 2 sidewalk, 5 unlabeled (0); gt sidewalk 10: 7 sidewalk,
    3 road; 4 gt-ignored points predicted road (dropped).
    road: TP 8, FP 3, FN 2 + 5 → IoU 8/18 = 4/9.  sidewalk: TP 7, FP 2, FN 3 → 7/12.
    mIoU over 19 = (4/9 + 7/12)/19; over the 2 present = (4/9 + 7/12)/2 = 37/72."""
    ev = PanopticEvaluator()
    ev.add(*scan(
        (8, ROAD, 0, ROAD, 0), (2, ROAD, 0, SIDEWALK, 0), (5, ROAD, 0, 0, 0),
        (7, SIDEWALK, 0, SIDEWALK, 0), (3, SIDEWALK, 0, ROAD, 0), (4, 0, 0, ROAD, 0),
    ))
    r = ev.result()
    assert cls(r, ROAD)["iou"] == pytest.approx(4 / 9, **TOL)
    assert cls(r, SIDEWALK)["iou"] == pytest.approx(7 / 12, **TOL)
    assert r["miou"] == pytest.approx((4 / 9 + 7 / 12) / 19, **TOL)
    assert r["miou_present"] == pytest.approx(37 / 72, **TOL)
    # rows = prediction, columns = ground truth, as the official confusion matrix
    assert ev.confusion[ROAD, SIDEWALK] == 3 and ev.confusion[0, ROAD] == 5 and ev.confusion[ROAD, 0] == 0
    assert ev.confusion.sum() == 25


def test_accumulation_over_the_split_is_not_a_mean_over_scans() -> None:
    """Scan 1: a 100-point car predicted perfectly (TP, IoU 1). Scan 2: a 50-point car predicted
    unlabeled (FN). Over the split: SQ 1, RQ 1/(1 + ½) = 2/3, PQ 2/3 (a mean over scans: ½);
    IoU 100/150 = 2/3 (a mean over scans: ½)."""
    s1 = scan((100, CAR, 1, CAR, 1), (100, ROAD, 0, ROAD, 0))
    s2 = scan((50, CAR, 4, 0, 0), (100, ROAD, 0, ROAD, 0))
    car = cls(evaluate(s1, s2), CAR)
    assert (car["tp"], car["fp"], car["fn"]) == (1, 0, 1)
    assert car["pq"] == pytest.approx(2 / 3, **TOL)
    assert car["iou"] == pytest.approx(2 / 3, **TOL)
    per_scan = [cls(evaluate(s), CAR) for s in (s1, s2)]
    assert np.mean([c["pq"] for c in per_scan]) == pytest.approx(0.5, **TOL)
    assert np.mean([c["iou"] for c in per_scan]) == pytest.approx(0.5, **TOL)
    assert evaluate(s1, s2)["num_scans"] == 2


def test_stuff_is_one_segment_per_scan_and_per_class() -> None:
    """Road in two scans, each a single segment: TP twice (SQ = mean of 0.9 and 0.6). A prediction
    that gives road points two instance ids makes two road segments, as the official code does."""
    s1 = scan((90, ROAD, 0, ROAD, 0), (10, ROAD, 0, SIDEWALK, 0))
    s2 = scan((60, ROAD, 0, ROAD, 0), (40, ROAD, 0, 0, 0))
    road = cls(evaluate(s1, s2), ROAD)
    assert (road["tp"], road["fp"], road["fn"]) == (2, 0, 0)
    assert road["sq"] == pytest.approx(0.75, **TOL)
    split = cls(evaluate(scan((60, ROAD, 0, ROAD, 0), (60, ROAD, 0, ROAD, 1))), ROAD)
    # IoU 60/120 = 0.5 for each piece: no TP, FN 1, FP 2
    assert (split["tp"], split["fp"], split["fn"]) == (0, 2, 1)


def test_different_classes_never_match() -> None:
    """A car predicted as a truck with the same instance id: car FN, truck FP, no TP."""
    r = evaluate(scan((100, CAR, 1, TRUCK, 1)))
    assert (cls(r, CAR)["fn"], cls(r, TRUCK)["fp"], cls(r, CAR)["tp"], cls(r, TRUCK)["tp"]) == (1, 1, 0, 0)


# --------------------------------------------------------------------------------------------------
# Oracle, validation, JSON
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("seed", "min_points"), [(0, 50), (1, 15), (2, 1), (3, 50)])
def test_matches_brute_force_oracle(seed: int, min_points: int) -> None:
    rng = np.random.default_rng(seed)
    scans = [random_scan(rng) for _ in range(4)]
    ev = PanopticEvaluator(min_points=min_points)
    for s in scans:
        ev.add(*s)
    r = ev.result()
    want = oracle(scans, 19, min_points)
    np.testing.assert_array_equal(ev.tp, want["tp"])
    np.testing.assert_array_equal(ev.fp, want["fp"])
    np.testing.assert_array_equal(ev.fn, want["fn"])
    np.testing.assert_allclose(ev.iou_sum, want["iou_sum"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ev.class_iou(), want["sem_iou"], rtol=1e-12, atol=1e-12)
    assert want["tp"].sum() > 5 and want["fp"].sum() > 5  # the random scans exercise every path
    tp, fp, fn = want["tp"][1:], want["fp"][1:], want["fn"][1:]
    sq = np.where(tp > 0, want["iou_sum"][1:] / np.maximum(tp, 1), 0.0)
    rq = np.where(tp + fp + fn > 0, tp / np.maximum(tp + 0.5 * fp + 0.5 * fn, 1e-9), 0.0)
    assert r["pq"] == pytest.approx(float(np.mean(sq * rq)), **TOL)
    assert r["pq_things"] == pytest.approx(float(np.mean((sq * rq)[:8])), **TOL)
    assert r["pq_dagger"] == pytest.approx(float(np.mean(np.r_[(sq * rq)[:8], want["sem_iou"][9:]])), **TOL)
    assert r["miou"] == pytest.approx(float(np.mean(want["sem_iou"][1:])), **TOL)


def test_result_is_json_and_fractions() -> None:
    rng = np.random.default_rng(7)
    r = evaluate(random_scan(rng), random_scan(rng))
    assert json.loads(json.dumps(r)) == r
    for key in ("pq", "pq_dagger", "sq", "rq", "pq_things", "sq_things", "rq_things", "pq_stuff",
                "sq_stuff", "rq_stuff", "miou", "pq_present", "miou_present"):
        assert isinstance(r[key], float) and 0.0 <= r[key] <= 1.0, key
    assert set(r["per_class"]) == set(KITTI_CLASS_NAMES[1:])
    for c in r["per_class"].values():
        assert all(0.0 <= c[k] <= 1.0 for k in ("pq", "sq", "rq", "iou"))
        assert all(type(c[k]) is int for k in ("tp", "fp", "fn"))


def test_bad_input_is_refused() -> None:
    ev = PanopticEvaluator()
    ps, pi, gs, gi = scan((10, CAR, 1, CAR, 1))
    with pytest.raises(ValueError, match="length mismatch"):
        ev.add(ps[:9], pi, gs, gi)
    with pytest.raises(ValueError, match=r"0\.\.19"):
        ev.add(ps + 19, pi, gs, gi)
    with pytest.raises(ValueError, match="pred_semantic: expected an integer array, got dtype float64"):
        ev.add(ps.astype(float), pi, gs, gi)
    with pytest.raises(ValueError, match=r"gt_instance: expected shape 1-D, got \[10, 1\]"):
        ev.add(ps, pi, gs, gi[:, None])
    assert ev.num_scans == 0 and ev.confusion.sum() == 0
    with pytest.raises(ValueError, match="class_names"):
        PanopticEvaluator(num_classes=4, thing_ids=(1,), class_names=("a", "b"))


def test_real_sample_against_oracle() -> None:
    """The real SemanticKITTI scan: a perfect prediction gives 1 on every present class; a perturbed
    one (a block relabelled, instances renamed) matches the brute-force oracle."""
    label = SAMPLE / "sequences" / "00" / "labels" / "000000.label"
    if not label.is_file():
        pytest.skip(NO_SAMPLE)
    words = read_label(label)
    gs, gi = map_raw_to_learning(words & 0xFFFF), (words >> 16).astype(np.int64)
    r = evaluate((gs, gi + 3, gs, gi))
    assert r["pq_present"] == 1.0 and r["miou_present"] == 1.0
    assert len(r["present_classes"]) >= 5
    rng = np.random.default_rng(0)
    ps, pi = gs.copy(), gi * 7 + 1
    for _ in range(20):
        start = int(rng.integers(0, gs.size))
        ps[start:start + 3000] = rng.integers(0, 20)
        pi[start:start + 2000] = rng.integers(0, 4)
    ev = PanopticEvaluator()
    ev.add(ps, pi, gs, gi)
    want = oracle([(ps, pi, gs, gi)], 19, 50)
    np.testing.assert_array_equal(np.c_[ev.tp, ev.fp, ev.fn], np.c_[want["tp"], want["fp"], want["fn"]])
    np.testing.assert_allclose(ev.iou_sum, want["iou_sum"], rtol=1e-12)
    np.testing.assert_allclose(ev.class_iou(), want["sem_iou"], rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# evaluate_kitti and the CLI on a tiny tree
# --------------------------------------------------------------------------------------------------


def write_tree(root: Path) -> tuple[Path, Path]:
    """Sequence 08 with two frames (raw ids). Frame 0: car 10/inst 1 (60 pts), moving-car 252/inst 2
    (60 pts), road 40 (100 pts), 30 unlabeled points predicted car. Frame 1: road (100 pts) and a
    car (80 pts) predicted road.
    car: TP 2 (IoU 1), FN 1 → SQ 1, RQ 2/2.5 = 4/5, PQ 4/5; IoU 120/200 = 3/5.
    road: frame 0 IoU 1; frame 1 segment 180 points, IoU 100/180 = 5/9 → TP 2, SQ 7/9, RQ 1;
    IoU 200/280 = 5/7."""
    data, pred = root / "kitti", root / "pred"

    def words(sem: list[int], inst: list[int], counts: list[int]) -> np.ndarray:
        return np.concatenate([np.full(n, (i << 16) | s, dtype=np.uint32) for s, i, n in zip(sem, inst, counts)])

    gt0 = words([10, 252, 40, 0], [1, 2, 0, 0], [60, 60, 100, 30])
    pr0 = words([10, 10, 40, 10], [5, 6, 0, 5], [60, 60, 100, 30])
    gt1 = words([40, 10], [0, 9], [100, 80])
    pr1 = words([40, 40], [0, 0], [100, 80])
    for frame, gt, pr in (("000000", gt0, pr0), ("000001", gt1, pr1)):
        seq = data / "sequences" / "08"
        write_bin(seq / "velodyne" / f"{frame}.bin", np.zeros((gt.size, 4), dtype=np.float32))
        write_label(seq / "labels" / f"{frame}.label", gt)
        write_label(pred / "sequences" / "08" / "predictions" / f"{frame}.label", pr)
    return data, pred


def check_tree_result(r: dict) -> None:
    assert r["num_scans"] == 2
    assert (cls(r, CAR)["tp"], cls(r, CAR)["fp"], cls(r, CAR)["fn"]) == (2, 0, 1)
    assert cls(r, CAR)["pq"] == pytest.approx(4 / 5, **TOL)
    assert cls(r, ROAD)["pq"] == pytest.approx(7 / 9, **TOL)
    assert r["pq_present"] == pytest.approx((4 / 5 + 7 / 9) / 2, **TOL)
    assert r["miou_present"] == pytest.approx((3 / 5 + 5 / 7) / 2, **TOL)
    assert r["pq"] == pytest.approx((4 / 5 + 7 / 9) / 19, **TOL)
    assert r["pq_dagger"] == pytest.approx((4 / 5 + 5 / 7) / 19, **TOL)
    assert r["miou"] == pytest.approx((3 / 5 + 5 / 7) / 19, **TOL)
    assert r["present_classes"] == ["car", "road"]


def test_evaluate_kitti_tree(tmp_path: Path) -> None:
    data, pred = write_tree(tmp_path)
    calls: list[tuple[int, int]] = []
    r = evaluate_kitti(data, pred, "valid", progress=lambda done, total: calls.append((done, total)))
    check_tree_result(r)
    assert calls == [(1, 2), (2, 2)]
    assert r["split"] == "valid" and r["sequences"] == ["08"]
    assert evaluate_kitti(data, pred, "valid", sequences=["8"])["pq"] == r["pq"]
    with pytest.raises(ValueError, match="not in split"):
        evaluate_kitti(data, pred, "valid", sequences=["00"])


def test_evaluate_kitti_bad_predictions(tmp_path: Path) -> None:
    data, pred = write_tree(tmp_path)
    p1 = pred / "sequences" / "08" / "predictions" / "000001.label"
    write_label(p1, np.zeros(179, dtype=np.uint32))
    with pytest.raises(ScanFileError, match=r"000001\.label: 179 predicted labels .* 180 points"):
        evaluate_kitti(data, pred)
    p1.unlink()
    with pytest.raises(ScanFileError, match=r"000001\.label: prediction missing"):
        evaluate_kitti(data, pred)


def test_cli_end_to_end(tmp_path: Path) -> None:
    data, pred = write_tree(tmp_path)
    out = tmp_path / "res" / "eval.json"
    res = CliRunner().invoke(
        eval_main, ["--data", str(data), "--predictions", str(pred), "--split", "valid",
                    "--sequences", "08", "--json", str(out)],
    )
    assert res.exit_code == 0, res.output
    for text in ("PQ†", "mIoU", "things", "stuff", "present (2 classes)", "traffic-sign", " 80.00", " 77.78"):
        assert text in res.output, text
    r = json.loads(out.read_text())
    check_tree_result(r)
    # every class by both ids: learning id (the model's) and label id (the raw id of the .label)
    assert "learn/label" in res.output and re.search(r"traffic-sign +19/81 ", res.output)
    assert {k: r["per_class"]["car"][k] for k in ("learning_id", "label_id")} == {"learning_id": 1, "label_id": 10}
    for key in ("pq", "pq_dagger", "sq", "rq", "pq_things", "sq_things", "rq_things", "pq_stuff",
                "sq_stuff", "rq_stuff", "miou", "pq_present", "miou_present", "num_scans", "per_class"):
        assert key in r, key
    assert [p.name for p in out.parent.iterdir()] == ["eval.json"]  # no temporary file left

    # --min-points 100: the 80-point missed car is no longer an FN → car RQ 1, PQ 1
    res = CliRunner().invoke(eval_main, ["--data", str(data), "--predictions", str(pred),
                                         "--min-points", "100", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["per_class"]["car"]["pq"] == 1.0


def test_cli_bad_input(tmp_path: Path) -> None:
    data, pred = write_tree(tmp_path)
    (pred / "sequences" / "08" / "predictions" / "000000.label").unlink()
    runner = CliRunner()
    res = runner.invoke(eval_main, ["--data", str(data), "--predictions", str(pred), "--json",
                                    str(tmp_path / "o.json")])
    assert res.exit_code != 0
    assert "000000.label" in res.output and "prediction missing" in res.output
    assert not (tmp_path / "o.json").exists()
    res = runner.invoke(eval_main, ["--data", str(tmp_path / "nowhere"), "--predictions", str(pred)])
    assert res.exit_code != 0 and "nowhere" in res.output
    res = runner.invoke(eval_main, ["--data", str(data), "--predictions", str(pred), "--split", "train"])
    assert res.exit_code != 0 and "no scans found" in res.output
    res = runner.invoke(eval_main, ["--data", str(data), "--predictions", str(pred), "--sequences", "00"])
    assert res.exit_code != 0 and "no scans found for sequences ['00']" in res.output
    res = runner.invoke(eval_main, ["--data", str(data), "--predictions", str(pred), "--split", "valid",
                                    "--sequences", "00"])
    assert res.exit_code != 0 and "not in split" in res.output


def test_cli_dataset_is_not_a_folder(tmp_path: Path) -> None:
    """--dataset is scan-train's dataset kind; scan-eval refuses it by name instead of taking it as --data."""
    data, pred = write_tree(tmp_path)
    for value in ("nuscenes", str(data)):
        res = CliRunner().invoke(eval_main, ["--dataset", value, "--data", str(data), "--predictions", str(pred)])
        assert res.exit_code == 2, res.output
        assert "dataset kind" in res.output and "--data DIR" in res.output and "no such folder" not in res.output


def move_to_sequence_00(data: Path, pred: Path) -> None:
    """The tiny tree's sequence 08 renamed 00 (a training sequence), in the data and the predictions."""
    (data / "sequences" / "08").rename(data / "sequences" / "00")
    (pred / "sequences" / "08").rename(pred / "sequences" / "00")


def test_cli_sequence_00_without_split(tmp_path: Path) -> None:
    """A tree holding only sequence 00: the default split (valid) names what it holds and the way out;
    --sequences 00 alone scores it as split train, with the tree's hand-worked figures."""
    data, pred = write_tree(tmp_path)
    move_to_sequence_00(data, pred)
    runner = CliRunner()
    res = runner.invoke(eval_main, ["--data", str(data), "--predictions", str(pred)])
    assert res.exit_code == 1
    assert "no scans found for split 'valid'" in res.output
    assert "it holds sequence 00 (split train): pass --sequences 00 or --split train" in res.output
    out = tmp_path / "r.json"
    res = runner.invoke(eval_main, ["--data", str(data), "--predictions", str(pred), "--sequences", "00",
                                    "-o", str(out)])
    assert res.exit_code == 0, res.output
    assert "split: train   sequences: 00" in res.output
    check_tree_result(json.loads(out.read_text()))
    res = runner.invoke(eval_main, ["--data", str(data), "--predictions", str(pred), "--split", "train",
                                    "-o", str(out)])
    assert res.exit_code == 0, res.output
    check_tree_result(json.loads(out.read_text()))


def test_one_label_pair(tmp_path: Path) -> None:
    """One hand-worked pair outside the layout. Ground truth: a car (raw 10, instance 3) of 100 points,
    road (40) of 50. Prediction: 80 of the car's points car (instance 7), 20 road, and the road road.
    car: one segment, IoU 80/100 → TP, PQ = SQ = 4/5, IoU 4/5; road: IoU 50/70 → TP, PQ = IoU = 5/7."""
    gt = np.array([(3 << 16) | 10] * 100 + [40] * 50, dtype=np.uint32)
    pr = np.array([(7 << 16) | 10] * 80 + [40] * 20 + [40] * 50, dtype=np.uint32)
    write_label(tmp_path / "scan.label", gt)
    write_label(tmp_path / "out" / "scan.label", pr)
    out = tmp_path / "r.json"
    for predictions in (tmp_path / "out" / "scan.label", tmp_path / "out"):  # a file, or the folder scan-infer fills
        res = CliRunner().invoke(eval_main, ["--labels", str(tmp_path / "scan.label"), "--predictions",
                                             str(predictions), "-o", str(out)])
        assert res.exit_code == 0, res.output
        assert "present (2 classes)" in res.output and f"scans: 1   labels: {tmp_path / 'scan.label'}   " in res.output
        r = json.loads(out.read_text())
        assert r["num_scans"] == 1 and r["labels"] == [str(tmp_path / "scan.label")]
        assert (cls(r, CAR)["tp"], cls(r, CAR)["fp"], cls(r, CAR)["fn"]) == (1, 0, 0)
        assert cls(r, CAR)["pq"] == pytest.approx(4 / 5, **TOL) and cls(r, CAR)["iou"] == pytest.approx(4 / 5, **TOL)
        assert cls(r, ROAD)["pq"] == pytest.approx(5 / 7, **TOL) and cls(r, ROAD)["iou"] == pytest.approx(5 / 7, **TOL)
        assert r["pq_present"] == pytest.approx((4 / 5 + 5 / 7) / 2, **TOL)
        assert r["miou"] == pytest.approx((4 / 5 + 5 / 7) / 19, **TOL)


def test_folders_of_label_pairs(tmp_path: Path) -> None:
    """A folder of ground-truth labels against a folder of same-named predictions scores as the tree
    they came from (its hand-worked figures); a missing or short prediction is named."""
    data, pred = write_tree(tmp_path)
    labels, preds = data / "sequences" / "08" / "labels", pred / "sequences" / "08" / "predictions"
    pairs = label_file_pairs(labels, preds)
    assert [(g.name, p.name) for g, p in pairs] == [("000000.label",) * 2, ("000001.label",) * 2]
    check_tree_result(evaluate_label_files(pairs))
    runner = CliRunner()
    res = runner.invoke(eval_main, ["--labels", str(labels), "--predictions", str(preds)])
    assert res.exit_code == 0, res.output
    assert " 80.00" in res.output and " 77.78" in res.output and f"scans: 2   labels: 2 files in {labels}" in res.output
    write_label(preds / "000001.label", np.zeros(179, dtype=np.uint32))
    res = runner.invoke(eval_main, ["--labels", str(labels), "--predictions", str(preds)])
    assert res.exit_code == 1 and "000001.label: 179 predicted labels" in res.output and "180 points" in res.output
    (preds / "000001.label").unlink()
    res = runner.invoke(eval_main, ["--labels", str(labels), "--predictions", str(preds)])
    assert res.exit_code == 1 and "000001.label: prediction missing for the labels 000001.label" in res.output


def test_label_pairs_refuse_what_does_not_apply(tmp_path: Path) -> None:
    data, pred = write_tree(tmp_path)
    labels, preds = data / "sequences" / "08" / "labels", pred / "sequences" / "08" / "predictions"
    runner = CliRunner()
    res = runner.invoke(eval_main, ["--labels", str(labels), "--predictions", str(preds), "--split", "valid", "--4d"])
    assert res.exit_code == 2 and "--split, --4d need that layout" in res.output
    res = runner.invoke(eval_main, ["--labels", str(labels), "--predictions", str(preds / "000000.label")])
    assert res.exit_code == 1 and "a file, but the labels" in res.output
    res = runner.invoke(eval_main, ["--labels", str(tmp_path / "none.label"), "--predictions", str(preds)])
    assert res.exit_code == 1 and "none.label: no such file or folder" in res.output
    res = runner.invoke(eval_main, ["--labels", str(tmp_path), "--predictions", str(preds)])
    assert res.exit_code == 1 and "no .label files in this folder" in res.output
    res = runner.invoke(eval_main, ["--predictions", str(preds)])
    assert res.exit_code == 2 and "give --data ROOT" in res.output


def test_runs_without_torch(tmp_path: Path) -> None:
    """scan.evaluate and scan-eval import and run where torch cannot be imported."""
    data, pred = write_tree(tmp_path)
    code = (
        "import sys, json\n"
        "sys.modules['torch'] = None\n"
        "import scan.evaluate, scan.eval_cli\n"
        "try:\n"
        "    scan.eval_cli.main(['--data', sys.argv[1], '--predictions', sys.argv[2], '--json', sys.argv[3]])\n"
        "except SystemExit as e:\n"
        "    assert e.code in (0, None), e.code\n"
        "assert sys.modules['torch'] is None\n"
        "print('PQ_PRESENT', json.load(open(sys.argv[3]))['pq_present'])\n"
    )
    out = tmp_path / "o.json"
    proc = subprocess.run([sys.executable, "-c", code, str(data), str(pred), str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    value = [line.split()[1] for line in proc.stdout.splitlines() if line.startswith("PQ_PRESENT")]
    assert value and float(value[0]) == pytest.approx((4 / 5 + 7 / 9) / 2, **TOL)


def test_empty_and_all_ignored_scans_count_but_add_nothing() -> None:
    ev = PanopticEvaluator()
    empty = np.zeros(0, dtype=np.int64)
    ev.add(empty, empty, empty, empty)
    ev.add(*scan((70, 0, 0, CAR, 1)))
    r = ev.result()
    assert r["num_scans"] == 2 and r["present_classes"] == [] and r["pq_present"] == 0.0
    assert ev.confusion.sum() == 0 and ev.fp.sum() == 0
