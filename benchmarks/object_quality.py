"""Object precision and recall of the post-processing's instance settings, with PQ, on labelled scans.

An object is a predicted instance (id > 0) of a thing class. It is a true positive when it matches
a ground-truth instance of the same class with at least ``--gt-min-points`` (50) points at IoU >=
0.5 (IoU over the scan's points). Precision = matched objects / objects, recall = matched
ground-truth instances / ground-truth instances of at least 50 points. Reported for cars and for
all thing classes, next to the official PQ and mIoU (``scan.evaluate``).

The graph runs once per scan; every setting re-runs only the post-processing on its outputs, so
the settings are compared on identical network outputs. Usage::

    python benchmarks/object_quality.py DATA_ROOT --split valid [--sequences 08] \\
        --setting min_instance_points=1 --setting min_instance_points=50 [-o out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from scan.evaluate import PanopticEvaluator
from scan.runtime.dataset import kitti_frames
from scan.runtime.inputs import prepare_points
from scan.runtime.io import read_label, read_scan
from scan.runtime.labels import KITTI_THING_IDS, map_raw_to_learning
from scan.runtime.predictor import Predictor, labels_from_outputs
from scan.runtime.preprocess import preprocess

CAR = 1  # learning id of car


def match_objects(pred_sem: np.ndarray, pred_inst: np.ndarray, gt_sem: np.ndarray, gt_inst: np.ndarray,
                  classes: tuple[int, ...], gt_min_points: int = 50) -> dict[str, int]:
    """Counts of one scan: objects, matched objects, GT instances (>= gt_min_points), matched GT,
    and objects under ``gt_min_points`` points. All arrays int64[N], learning ids / instance ids."""
    out = {"objects": 0, "tp": 0, "gt": 0, "gt_matched": 0, "small_objects": 0, "min_points": None}
    for c in classes:
        pm = (pred_sem == c) & (pred_inst > 0)
        gm = (gt_sem == c) & (gt_inst > 0)
        p_ids, p_area = np.unique(pred_inst[pm], return_counts=True)
        g_ids, g_area = np.unique(gt_inst[gm], return_counts=True)
        big = g_area >= gt_min_points
        out["objects"] += p_ids.size
        out["gt"] += int(big.sum())
        out["small_objects"] += int((p_area < gt_min_points).sum())
        if p_ids.size:
            lo = int(p_area.min())
            out["min_points"] = lo if out["min_points"] is None else min(out["min_points"], lo)
        both = pm & gm
        if not p_ids.size or not g_ids.size or not both.any():
            continue
        pi = np.searchsorted(p_ids, pred_inst[both])
        gi = np.searchsorted(g_ids, gt_inst[both])
        pairs, inter = np.unique(pi * g_ids.size + gi, return_counts=True)
        pp, gg = pairs // g_ids.size, pairs % g_ids.size
        iou = inter / (p_area[pp] + g_area[gg] - inter)
        ok = (iou >= 0.5) & big[gg]
        out["tp"] += int(ok.sum())  # IoU >= 0.5 (> 0.5 when equal) pairs are one-to-one
        out["gt_matched"] += int(np.unique(gg[ok]).size)
    return out


def _settings(texts: list[str]) -> list[dict[str, float]]:
    """``key=value,key=value`` strings → config overrides."""
    out = []
    for t in texts:
        d = {}
        for part in t.split(","):
            k, v = part.split("=")
            ints = ("min_instance_points", "small_instance_points", "top_k")
            d[k.strip()] = int(v) if k.strip() in ints else float(v)
        out.append(d)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--split", default=None)
    ap.add_argument("--sequences", default=None, help="comma-separated")
    ap.add_argument("--model", default=None)
    ap.add_argument("--setting", action="append", default=[], help="config overrides, key=value[,key=value]")
    ap.add_argument("--no-fill", action="store_true", help="leave out-of-range points at label 0")
    ap.add_argument("-o", "--output", type=Path, default=None)
    args = ap.parse_args(argv)
    seqs = args.sequences.split(",") if args.sequences else None
    frames = kitti_frames(args.root, None if seqs else args.split, sequences=seqs, require_labels=True)
    pred = Predictor(args.model)
    settings = _settings(args.setting) or [{}]
    configs = [pred.config.replace(**s) for s in settings]
    groups = {"car": (CAR,), "things": tuple(KITTI_THING_IDS)}
    stats = [{g: {} for g in groups} for _ in configs]
    evals = [PanopticEvaluator() for _ in configs]
    for frame in frames:
        points = read_scan(frame.scan_path)
        gt = read_label(frame.label_path)
        fed, rows, _ = prepare_points(points, pred.policy, name=str(frame.scan_path))
        prep = preprocess(fed, pred.config)
        outputs = pred.run_graph(prep.feeds)
        gs, gi = map_raw_to_learning(gt & 0xFFFF), (gt >> 16).astype(np.int64)
        for k, cfg in enumerate(configs):
            r = labels_from_outputs(points.shape[0], prep, outputs, cfg, rows, None if args.no_fill else fed)
            ps, pi = map_raw_to_learning(r.labels & 0xFFFF), (r.labels >> 16).astype(np.int64)
            evals[k].add(ps, pi, gs, gi)
            for g, cls in groups.items():
                m = match_objects(ps, pi, gs, gi, cls)
                acc = stats[k][g]
                for key, v in m.items():
                    if key == "min_points":
                        if v is not None:
                            acc[key] = v if acc.get(key) is None else min(acc[key], v)
                    else:
                        acc[key] = acc.get(key, 0) + v
    rows_out = []
    print(f"{len(frames)} scans of {args.root}")
    print(f"{'setting':<58}{'group':<8}{'obj':>5}{'TP':>5}{'GT':>5}{'P':>7}{'R':>7}{'min':>6}{'PQ':>7}{'mIoU':>7}")
    for s, st, ev in zip(settings, stats, evals):
        res = ev.result()
        for g in groups:
            a = st[g]
            p = a["tp"] / a["objects"] if a["objects"] else 0.0
            rc = a["gt_matched"] / a["gt"] if a["gt"] else 0.0
            name = ",".join(f"{k}={v}" for k, v in s.items()) or "model defaults"
            print(f"{name:<58}{g:<8}{a['objects']:>5}{a['tp']:>5}{a['gt']:>5}{p:>7.3f}{rc:>7.3f}"
                  f"{a.get('min_points') or 0:>6}{100 * res['pq']:>7.2f}{100 * res['miou']:>7.2f}")
            rows_out.append({"setting": s, "group": g, **a, "precision": p, "recall": rc, "pq": res["pq"],
                             "miou": res["miou"], "pq_things": res["pq_things"]})
    if args.output:
        args.output.write_text(json.dumps(rows_out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
