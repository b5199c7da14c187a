"""LSTQ (scan.evaluate4d) on hand-worked sequences, and its reduction to the single-scan mIoU."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from click.testing import CliRunner

from scan.eval_cli import main as eval_main
from scan.evaluate import PanopticEvaluator
from scan.evaluate4d import LSTQEvaluator


def _arr(*runs: tuple[int, int]) -> np.ndarray:
    """An int64 array from (value, count) runs."""
    return np.concatenate([np.full(n, v, dtype=np.int64) for v, n in runs])


def test_one_scan_worked_example() -> None:
    # 3 classes' worth of ids: 0 ignored, 1 car, 2 truck, both things. 20 points:
    # 0-4 ignored; car tube (1, 1) = 5-9; truck tubes (2, 1) = 10-14 and (2, 2) = 15-19.
    gt_sem = _arr((0, 5), (1, 5), (2, 10))
    gt_inst = _arr((0, 5), (1, 5), (1, 5), (2, 5))
    # prediction: 5-9 car id 1; 10-14 truck, 15-19 car, all of 10-19 one id 2.
    pred_sem = _arr((0, 5), (1, 5), (2, 5), (1, 5))
    pred_inst = _arr((0, 5), (1, 5), (2, 10))
    ev = LSTQEvaluator(num_classes=2, thing_ids=(1, 2), min_points=1, class_names=("x", "car", "truck"))
    ev.add("00", pred_sem, pred_inst, gt_sem, gt_inst)
    r = ev.result()
    # car tube: pred 1 covers it exactly: A = 5 * 1 / 5 = 1.
    # each truck tube: pred 2 (10 points, class-agnostic) shares 5: IoU 5 / (5 + 10 - 5) = 0.5,
    # A = 5 * 0.5 / 5 = 0.5. S_assoc = (1 + 0.5 + 0.5) / 3 tubes.
    assert r["s_assoc"] == pytest.approx(2 / 3)
    assert r["per_class"]["car"]["assoc"] == pytest.approx(1.0)
    assert r["per_class"]["truck"]["assoc"] == pytest.approx(0.5)
    # IoU car: 5 / (10 predicted car points); truck: 5 / (10 true truck points).
    assert r["per_class"]["car"]["iou"] == pytest.approx(0.5)
    assert r["s_cls"] == pytest.approx(0.5)
    assert r["lstq"] == pytest.approx(math.sqrt(1 / 3))
    assert r["num_tubes"] == 3


def test_two_frames_tube_over_time_and_id_switch() -> None:
    # One car (gt id 7) seen in two frames of 60 points each: a 120-point tube.
    gt_sem = np.ones(60, dtype=np.int64)
    gt_inst = np.full(60, 7, dtype=np.int64)
    ev = LSTQEvaluator(min_points=50)
    ev.add("08", gt_sem, np.full(60, 3), gt_sem, gt_inst)
    ev.add("08", gt_sem, np.full(60, 4), gt_sem, gt_inst)  # the tracker gave it another id
    r = ev.result()
    # two predicted tubes of 60 points, each sharing 60 with the 120-point tube: IoU 0.5 each;
    # A = (60 * 0.5 + 60 * 0.5) / 120 = 0.5. S_cls: car IoU 1 over 19 classes.
    assert r["s_assoc"] == pytest.approx(0.5)
    assert r["s_cls"] == pytest.approx(1 / 19)
    assert r["id_switches"] == 1
    ev.reset()
    ev.add("08", gt_sem, np.full(60, 3), gt_sem, gt_inst)
    ev.add("08", gt_sem, np.full(60, 3), gt_sem, gt_inst)
    r = ev.result()
    assert r["s_assoc"] == pytest.approx(1.0) and r["id_switches"] == 0


def test_min_points_is_strict_and_ids_are_per_sequence() -> None:
    sem = np.ones(50, dtype=np.int64)
    ev = LSTQEvaluator(min_points=50)
    ev.add("00", sem, np.full(50, 1), sem, np.full(50, 1))
    assert ev.result()["num_tubes"] == 0  # 50 points is not more than 50: no tube
    ev.add("01", sem, np.full(50, 1), sem, np.full(50, 1))  # same ids, another sequence
    assert ev.result()["num_tubes"] == 0
    ev.add("00", sem[:1], np.full(1, 1), sem[:1], np.full(1, 1))
    r = ev.result()
    assert r["num_tubes"] == 1 and r["s_assoc"] == pytest.approx(1.0)


def test_stuff_and_instance_zero_are_not_associated() -> None:
    # road (9) with instance ids, car points with gt instance 0: neither makes a tube.
    sem = _arr((9, 100), (1, 100))
    inst = _arr((5, 100), (0, 100))
    ev = LSTQEvaluator(min_points=0)
    ev.add("00", sem, inst, sem, inst)
    assert ev.result()["num_tubes"] == 0


def test_s_cls_equals_the_single_scan_miou() -> None:
    rng = np.random.default_rng(3)
    ev4, ev = LSTQEvaluator(), PanopticEvaluator()
    for _ in range(3):
        gs, ps = rng.integers(0, 20, 500), rng.integers(0, 20, 500)
        gi, pi = rng.integers(0, 4, 500), rng.integers(0, 4, 500)
        ev4.add("00", ps, pi, gs, gi)
        ev.add(ps, pi, gs, gi)
    assert ev4.result()["s_cls"] == pytest.approx(ev.result()["miou"], abs=1e-12)


def test_assoc_matches_a_brute_force_loop() -> None:
    rng = np.random.default_rng(5)
    frames = [(rng.integers(0, 4, 300), rng.integers(0, 5, 300), rng.integers(0, 4, 300),
               rng.integers(0, 5, 300)) for _ in range(4)]
    ev = LSTQEvaluator(num_classes=3, thing_ids=(1, 2), min_points=10, class_names=("u", "a", "b", "c"))
    for ps, pi, gs, gi in frames:
        ev.add("00", ps, pi, gs, gi)
    ps, pi, gs, gi = (np.concatenate(x) for x in zip(*frames))
    keep = gs != 0
    ps, pi, gs, gi = ps[keep], pi[keep], gs[keep], gi[keep]
    total, tubes = 0.0, 0
    for c in (1, 2):
        for g in range(1, 5):
            gm = (gs == c) & (gi == g)
            if gm.sum() <= 10:
                continue
            tubes += 1
            a = 0.0
            for p in range(1, 5):
                pm = pi == p
                tpa = int((gm & pm).sum())
                if tpa:
                    a += tpa * tpa / (gm.sum() + pm.sum() - tpa)
            total += a / gm.sum()
    assert ev.result()["num_tubes"] == tubes
    assert ev.result()["s_assoc"] == pytest.approx(total / tubes)


def _write_seq(root, seq: str, labels: list[np.ndarray], sub: str) -> None:
    d = root / "sequences" / seq / sub
    d.mkdir(parents=True, exist_ok=True)
    for k, lab in enumerate(labels):
        lab.astype(np.uint32).tofile(d / f"{k:06d}.label")


def test_cli_4d(tmp_path) -> None:
    n = 80
    gt = [(np.uint32(7) << 16 | np.full(n, 10, np.uint32)) for _ in range(2)]  # raw car 10, id 7
    pred = [(np.uint32(3) << 16 | np.full(n, 10, np.uint32)) for _ in range(2)]
    _write_seq(tmp_path / "data", "08", gt, "labels")
    vel = tmp_path / "data" / "sequences" / "08" / "velodyne"
    vel.mkdir()
    for k in range(2):
        np.zeros((n, 4), np.float32).tofile(vel / f"{k:06d}.bin")
    _write_seq(tmp_path / "pred", "08", pred, "predictions")
    res = CliRunner().invoke(eval_main, ["--data", str(tmp_path / "data"), "--predictions", str(tmp_path / "pred"),
                                         "--4d", "-o", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    assert "LSTQ" in res.output and "S_assoc" in res.output
    import json

    r = json.loads((tmp_path / "r.json").read_text())
    assert r["s_assoc"] == pytest.approx(1.0) and r["id_switches"] == 0
    assert r["s_cls"] == pytest.approx(1 / 19)
    assert (r["per_class"]["car"]["learning_id"], r["per_class"]["car"]["label_id"]) == (1, 10)
    assert "learn/label" in res.output and re.search(r"car +1/10 ", res.output)
