"""What holds association (S_assoc of LSTQ) down on labelled drives: the tracker, the segmentation, or
the post-processing's instance filter, measured apart.

For every drive (a SemanticKITTI sequence with ``poses.txt``, ``calib.txt`` and ``times.txt``, e.g.
from ``scan-synth --drive``) it scores, with ``scan.evaluate4d.LSTQEvaluator``:

* ``GT segmentation, tracker``: the ground-truth thing instances of each scan, under new ids drawn
  per scan, through ``scan.runtime.tracking.Tracker`` (the tracker's own error); ``GT >= N points
  a scan, tracker``: the same without the instances under ``--gt-floor`` points (40; what a size
  floor costs when the segmentation is perfect). ``--no-gt`` leaves these rows out.
* for each post-processing setting: the model's instances with the scan's own ids, through the
  tracker, and with oracle association (each predicted instance takes the id of the ground-truth
  tube it overlaps most: the best any tracker can do on that segmentation, fragments merged),
  with the per-scan PQ of each (``scan.evaluate``: tracking must not change it).

A breakdown of the tubes follows: how many no prediction touches, and the mean association of the
tubes by their mean points per scan. The graph runs once per scan; ``--cache DIR``
keeps the predicted labels (``DIR/<setting>/sequences/XX/predictions/NNNNNN.label``, what
``scan-eval`` reads) so that tracker changes are measured on the same predictions; ``--write
ROOT`` writes each setting's labels through the first tracker there. Usage::

    python benchmarks/drive_assoc.py ROOT --sequences 00,01,02 [--frames 30] [--cache DIR] \\
        [--setting min_instance_points=1,instance_min_score=0] [--tracker max_distance=3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
from pathlib import Path

import numpy as np

from scan.evaluate import PanopticEvaluator
from scan.evaluate4d import LSTQEvaluator
from scan.runtime.dataset import kitti_frames, kitti_sequences_dir
from scan.runtime.inputs import prepare_points
from scan.runtime.io import read_label, read_scan
from scan.runtime.labels import KITTI_THING_IDS, map_raw_to_learning
from scan.runtime.predictor import Predictor, labels_from_outputs
from scan.runtime.preprocess import preprocess
from scan.runtime.objects import output_class_names
from scan.runtime.tracking import Tracker, class_groups, instance_centroids, read_kitti_poses, read_kitti_times

#: Bounds of the tube breakdown: mean ground-truth points per scan in which the tube is seen.
SIZE_BINS = (0, 10, 40, 100, 400, 10 ** 9)


def _parse(texts: list[str]) -> list[dict[str, float]]:
    """``key=value,key=value`` strings → keyword dicts (ints where the value is integral)."""
    out = []
    for t in texts:
        d: dict[str, float] = {}
        for part in filter(None, t.split(",")):
            k, v = part.split("=")
            v = v.strip()
            d[k.strip()] = int(v) if v.lstrip("-").isdigit() else v if v.isalpha() else float(v)
        out.append(d)
    return out


def _name(setting: dict[str, float]) -> str:
    return ",".join(f"{k}={v}" for k, v in setting.items()) or "defaults"


class Drive:
    """One labelled drive: its frames (scan, label paths), poses float64[F, 4, 4], stamps float64[F]."""

    def __init__(self, root: Path, sequence: str, frames: int | None) -> None:
        seq = kitti_sequences_dir(root) / sequence
        self.sequence = sequence
        self.frames = sorted(kitti_frames(root, None, sequences=[sequence], require_labels=True),
                             key=lambda f: str(f.frame))[:frames]
        self.poses = read_kitti_poses(seq / "poses.txt", seq / "calib.txt")
        self.times = read_kitti_times(seq / "times.txt")


def graph_outputs(drive: Drive, frame, predictor: Predictor, cache: Path | None) -> tuple:
    """(points in the scan, Prepared without its feeds, graph outputs, rows, fed points) of one frame:
    what ``labels_from_outputs`` needs. Kept in ``cache/outputs`` (pickles, ~12 MB a scan), so
    that a later setting re-runs only the post-processing."""
    path = None if cache is None else cache / "outputs" / drive.sequence / f"{frame.frame}.pkl"
    if path is not None and path.is_file():
        with open(path, "rb") as f:
            return pickle.load(f)
    points = read_scan(frame.scan_path)
    fed, rows, _ = prepare_points(points, predictor.policy, name=str(frame.scan_path))
    prep = preprocess(fed, predictor.config)
    outputs = predictor.run_graph(prep.feeds)
    item = (points.shape[0], dataclasses.replace(prep, feeds={}, voxel_coords=[]), outputs, rows, fed)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            pickle.dump(item, f, protocol=5)
        tmp.replace(path)
    print(f"  {drive.sequence}/{frame.frame}: graph run", file=sys.stderr, flush=True)
    return item


def predicted_labels(drive: Drive, predictor: Predictor, settings: list[dict[str, float]],
                     cache: Path | None) -> list[list[np.ndarray]]:
    """uint32[N] predicted labels (scan ids) of every frame of the drive, per setting; read from
    ``cache`` where it holds them, else post-processed from the graph outputs and stored there."""

    def path(k: int, frame) -> Path | None:
        if cache is None:
            return None
        return cache / _name(settings[k]) / "sequences" / drive.sequence / "predictions" / f"{frame.frame}.label"

    configs = [predictor.config.replace(**s) for s in settings]
    out: list[list[np.ndarray]] = [[] for _ in settings]
    for frame in drive.frames:
        item = None
        for k, cfg in enumerate(configs):
            p = path(k, frame)
            if p is not None and p.is_file():
                out[k].append(np.fromfile(p, dtype=np.uint32))
                continue
            item = item or graph_outputs(drive, frame, predictor, cache)
            labels = labels_from_outputs(*item[:2], item[2], cfg, item[3], item[4]).labels
            out[k].append(labels)
            if p is not None:
                p.parent.mkdir(parents=True, exist_ok=True)
                labels.tofile(p)
    return out


def track(drive: Drive, points: list[np.ndarray], semantic: list[np.ndarray], instance: list[np.ndarray],
          options: dict[str, float]) -> list[np.ndarray]:
    """int64[N] track ids of every frame: each frame's instances (int[N], 0: none) through one
    ``Tracker(**options)`` with the drive's poses and stamps."""
    tracker = Tracker(**options)
    table = class_groups(output_class_names("semantickitti"))
    out = []
    for k, (xyz, sem, inst) in enumerate(zip(points, semantic, instance)):
        present, cent, cls = instance_centroids(xyz[:, :3], sem, inst)
        groups = np.array([table.get(int(c), 1000 + int(c)) for c in cls]) if tracker.gate == "group" else None
        ids = tracker.step(cent, cls, pose=drive.poses[k], stamp=float(drive.times[k]), groups=groups)
        lut = np.zeros(int(inst.max(initial=0)) + 1, dtype=np.int64)
        lut[present] = ids
        out.append(lut[inst])
    return out


def shuffled_ids(instance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """int64[N]: the instances of one scan under new ids 1..D in a random order (0 stays 0)."""
    ids, inv = np.unique(instance, return_inverse=True)
    new = np.zeros(ids.size, dtype=np.int64)
    nz = ids > 0
    new[nz] = rng.permutation(int(nz.sum())) + 1
    return new[inv.reshape(-1)]


def oracle_ids(pred_inst: np.ndarray, gt_sem: np.ndarray, gt_inst: np.ndarray, fresh: int) -> tuple[np.ndarray, int]:
    """int64[N]: each predicted instance (> 0) under the id of the ground-truth thing tube
    (learning class, id) it shares most points with (as ``class << 16 | id``), or a fresh id above
    2^24 when it touches none; returns the ids and the next fresh id."""
    out = np.zeros_like(pred_inst)
    thing = np.isin(gt_sem, KITTI_THING_IDS) & (gt_inst > 0)
    tube = np.where(thing, (gt_sem << 16) | gt_inst, 0)
    for p in np.unique(pred_inst[pred_inst > 0]).tolist():
        m = pred_inst == p
        t, c = np.unique(tube[m], return_counts=True)
        c[t == 0] = 0
        if c.max(initial=0) > 0:
            out[m] = t[np.argmax(c)]
        else:
            out[m] = fresh
            fresh += 1
    return out, fresh


def tube_breakdown(ev: LSTQEvaluator, sizes: dict[tuple[str, int, int], float]) -> list[dict[str, float]]:
    """Per bin of ``SIZE_BINS`` (mean GT points per scan seen): tubes, tubes no prediction touches,
    the mean association, and its share of the S_assoc lost."""
    assoc: dict[tuple[str, int, int], float] = {}
    for name, st in ev.sequences.items():
        for (c, g), gsz in st.gt.items():
            if gsz > ev.min_points:
                assoc[(name, c, g)] = 0.0
        for (c, g, p), n in st.inter.items():
            gsz = st.gt[(c, g)]
            if gsz > ev.min_points:
                assoc[(name, c, g)] += n * (n / (gsz + st.pred[p] - n)) / gsz
    touched = {(name, c, g) for name, st in ev.sequences.items() for (c, g, _p) in st.inter}
    lost_total = sum(1 - a for a in assoc.values()) or 1.0
    rows = []
    for lo, hi in zip(SIZE_BINS[:-1], SIZE_BINS[1:]):
        keys = [k for k in assoc if lo <= sizes.get(k, 0) < hi]
        rows.append({"points per scan": f"{lo}-{hi if hi < 10 ** 9 else 'inf'}", "tubes": len(keys),
                     "untouched": sum(k not in touched for k in keys),
                     "assoc": float(np.mean([assoc[k] for k in keys])) if keys else float("nan"),
                     "share of loss": sum(1 - assoc[k] for k in keys) / lost_total})
    return rows


def _row(name: str, ev: LSTQEvaluator, pq: PanopticEvaluator | None) -> dict[str, float]:
    r = ev.result()
    scan_pq = pq.result()["pq"] if pq is not None and pq.num_scans else None
    shown = f"{100 * scan_pq:>7.2f}" if scan_pq is not None else f"{'-':>7}"
    print(f"{name:<62}{100 * r['lstq']:>7.2f}{100 * r['s_assoc']:>9.2f}{100 * r['s_cls']:>7.2f}"
          f"{r['num_tubes']:>7}{r['id_switches']:>7}{shown}", flush=True)
    return {"name": name, "pq": scan_pq,
            **{k: r[k] for k in ("lstq", "s_assoc", "s_cls", "num_tubes", "id_switches")}}


def _fill(args: argparse.Namespace) -> int:
    """--fill-only: the graph outputs and labels of every drive into --cache, nothing scored."""
    if args.cache is None:
        raise SystemExit("--fill-only needs --cache")
    predictor = Predictor(args.model)
    for seq in args.sequences.split(","):
        predicted_labels(Drive(args.root, seq, args.frames), predictor, _parse(args.setting) or [{}], args.cache)
    return 0


Run = tuple[str, list[np.ndarray], list[np.ndarray]]


def gt_runs(drive: Drive, pts: list[np.ndarray], gt: list[np.ndarray], gi: list[np.ndarray],
            trackers: list[dict[str, float]], floor: int, rng: np.random.Generator) -> list[Run]:
    """The ground-truth rows: (name, semantic, instance ids per frame) with the GT ids, through each
    tracker under ids drawn per scan, and the same without the instances under ``floor`` points."""
    gs = [map_raw_to_learning(g & 0xFFFF).astype(np.int64) for g in gt]
    runs: list[Run] = [("GT segmentation, oracle ids", gs, gi)]
    kept = []
    for i in gi:
        ids, n = np.unique(i, return_counts=True)
        kept.append(np.where(np.isin(i, ids[n >= floor]), i, 0))
    for name, inst in (("GT segmentation", gi), (f"GT >= {floor} points a scan", kept)):
        for t in trackers:
            runs.append((f"{name}, tracker {_name(t)}", gs,
                         track(drive, pts, [g & 0xFFFF for g in gt], [shuffled_ids(i, rng) for i in inst], t)))
    return runs


def model_runs(drive: Drive, pts: list[np.ndarray], labels: list[np.ndarray], setting: str,
               trackers: list[dict[str, float]], gs: list[np.ndarray], gi: list[np.ndarray],
               write: Path | None) -> list[Run]:
    """The model's rows for one setting: scan ids, each tracker, oracle association. ``write``: the
    first tracker's labels go to ``write/<setting>/sequences/XX/predictions`` (for scan-eval --4d)."""
    ps = [map_raw_to_learning(la & 0xFFFF).astype(np.int64) for la in labels]
    pi = [(la >> 16).astype(np.int64) for la in labels]
    runs: list[Run] = [(f"model [{setting}], scan ids", ps, pi)]
    for n, t in enumerate(trackers):
        ids = track(drive, pts, [la & 0xFFFF for la in labels], pi, t)
        runs.append((f"model [{setting}], tracker {_name(t)}", ps, ids))
        if write is not None and n == 0:
            folder = write / setting / "sequences" / drive.sequence / "predictions"
            folder.mkdir(parents=True, exist_ok=True)
            for frame, la, i in zip(drive.frames, labels, ids):
                ((la & 0xFFFF) | (i.astype(np.uint32) << np.uint32(16))).astype(np.uint32).tofile(
                    folder / f"{frame.frame}.label")
    fresh, oracle = 1 << 24, []
    for p, s, i in zip(pi, gs, gi):
        o, fresh = oracle_ids(p, s, i, fresh)
        oracle.append(o)
    runs.append((f"model [{setting}], oracle association", ps, oracle))
    return runs


def _tube_sizes(seq: str, gs: list[np.ndarray], gi: list[np.ndarray]) -> dict[tuple[str, int, int], float]:
    """(sequence, class, id) → mean points of the tube in the scans where it is seen."""
    seen: dict[tuple[int, int], list[int]] = {}
    for s, i in zip(gs, gi):
        keys, n = np.unique(np.stack([s[i > 0], i[i > 0]], 1), axis=0, return_counts=True)
        for key, c in zip(map(tuple, keys.tolist()), n.tolist()):
            seen.setdefault(key, []).append(c)
    return {(seq, c, g): float(np.mean(v)) for (c, g), v in seen.items()}


def _report(evs: dict[str, LSTQEvaluator], pqs: dict[str, PanopticEvaluator], sizes: dict, title: str) -> dict:
    """Print the table (per-scan PQ of the model's rows beside) and the tube breakdowns; returns
    them for the JSON."""
    print(f"{title}: {sum(e.num_scans for e in evs.values()) // max(len(evs), 1)} scans")
    print(f"{'':<62}{'LSTQ':>7}{'S_assoc':>9}{'S_cls':>7}{'tubes':>7}{'id sw':>7}{'PQ':>7}")
    table = [_row(name, ev, pqs.get(name)) for name, ev in evs.items()]
    breakdown = {}
    for name, ev in evs.items():
        if "oracle ids" in name:
            continue
        rows = tube_breakdown(ev, sizes)
        breakdown[name] = rows
        print(f"\n{name}: tubes by mean GT points per scan seen")
        print(f"{'points':<12}{'tubes':>7}{'untouched':>11}{'assoc':>8}{'share of loss':>15}")
        for r in rows:
            print(f"{r['points per scan']:<12}{r['tubes']:>7}{r['untouched']:>11}{100 * r['assoc']:>8.2f}"
                  f"{100 * r['share of loss']:>15.1f}")
    return {"table": table, "breakdown": breakdown}


def _arguments(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--sequences", required=True, help="comma-separated")
    ap.add_argument("--frames", type=int, default=None, help="the first N frames of each drive")
    ap.add_argument("--model", default=None)
    ap.add_argument("--setting", action="append", default=[], help="post-processing overrides, key=value[,…]")
    ap.add_argument("--tracker", action="append", default=[], help="Tracker keyword arguments, key=value[,…]")
    ap.add_argument("--gt-floor", type=int, default=40, help="points a scan of the 'GT >= N points' rows")
    ap.add_argument("--no-gt", action="store_true", help="leave out the ground-truth segmentation rows")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--write", type=Path, default=None, help="write each setting's tracked labels under this root")
    ap.add_argument("--fill-only", action="store_true", help="only fill --cache (graph outputs, labels); no scores")
    ap.add_argument("-o", "--output", type=Path, default=None)
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = _arguments(argv)
    if args.fill_only:
        return _fill(args)
    settings = _parse(args.setting) or [{}]
    trackers = _parse(args.tracker) or [{}]
    predictor = Predictor(args.model)
    evs: dict[str, LSTQEvaluator] = {}
    pqs: dict[str, PanopticEvaluator] = {}
    sizes: dict[tuple[str, int, int], float] = {}
    rng = np.random.default_rng(0)
    for seq in args.sequences.split(","):
        drive = Drive(args.root, seq, args.frames)
        pts = [read_scan(f.scan_path) for f in drive.frames]
        gt = [read_label(f.label_path) for f in drive.frames]
        gs = [map_raw_to_learning(g & 0xFFFF).astype(np.int64) for g in gt]
        gi = [np.where(np.isin(s, KITTI_THING_IDS), (g >> 16).astype(np.int64), 0) for s, g in zip(gs, gt)]
        sizes.update(_tube_sizes(seq, gs, gi))
        runs = [] if args.no_gt else gt_runs(drive, pts, gt, gi, trackers, args.gt_floor, rng)
        for setting, labels in zip(settings, predicted_labels(drive, predictor, settings, args.cache)):
            runs += model_runs(drive, pts, labels, _name(setting), trackers, gs, gi, args.write)
        for name, ps, pi in runs:
            ev = evs.setdefault(name, LSTQEvaluator())
            pq = pqs.setdefault(name, PanopticEvaluator()) if name.startswith("model") else None
            for p, q, s, i in zip(ps, pi, gs, gi):
                ev.add(seq, p, q, s, i)
                if pq is not None and "oracle" not in name:
                    pq.add(p, q, s, i)
        print(f"  drive {seq} scored", file=sys.stderr, flush=True)
    doc = _report(evs, pqs, sizes, args.sequences)
    if args.output:
        args.output.write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
