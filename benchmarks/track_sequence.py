"""LSTQ, id switches and the tracker's cost on a hand-built drive: one labelled scan seen from a sensor
that moves through it, with some of its cars moving too.

Frame k moves the sensor ``--speed`` m/s along +x (10 Hz) and every car whose instance id is odd
``--car-speed`` m/s along +y (world frame); the points are the scan's own, moved rigidly, so the
ground-truth instance ids last over the drive. It is not a re-simulated drive (no new returns,
no occlusion change), but the voxels, the range crop and the network's output change from frame
to frame. The graph runs once per frame; the same predictions are then scored per frame (scan
ids, "no tracker") and through ``scan.runtime.tracking.Tracker`` with poses and without, and the
tracker's time is set beside the end-to-end time of each frame. Usage::

    python benchmarks/track_sequence.py SCAN.bin SCAN.label [--frames 30] [--speed 10] [--car-speed 5]
    python benchmarks/track_sequence.py SCAN.bin SCAN.label --write drive/   # then scan-infer --track
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from scan.evaluate import PanopticEvaluator
from scan.evaluate4d import LSTQEvaluator
from scan.runtime.io import read_label, read_scan
from scan.runtime.labels import map_raw_to_learning
from scan.runtime.predictor import Predictor
from scan.runtime.tracking import Tracker


def drive_frames(points: np.ndarray, labels: np.ndarray, frames: int, speed: float, car_speed: float):
    """Yield (points float32[N, 4] in the sensor frame, labels, 4 x 4 sensor → world pose) per frame."""
    learning = map_raw_to_learning(labels & 0xFFFF)
    inst = labels >> 16
    moving = (learning == 1) & (inst % 2 == 1)
    for k in range(frames):
        t = 0.1 * k
        world = points.copy()
        world[moving, 1] += car_speed * t
        pose = np.eye(4)
        pose[0, 3] = speed * t
        sensor = world.copy()
        sensor[:, 0] -= pose[0, 3]
        yield sensor, labels, pose


def write_drive(root: Path, frames) -> None:
    """Sequence 08 of a SemanticKITTI root from ``drive_frames``; calib.txt's Tr is the identity,
    so poses.txt holds the sensor poses themselves."""
    seq = root / "sequences" / "08"
    (seq / "velodyne").mkdir(parents=True, exist_ok=True)
    (seq / "labels").mkdir(exist_ok=True)
    poses, times = [], []
    for k, (sensor, lab, pose) in enumerate(frames):
        sensor.astype(np.float32).tofile(seq / "velodyne" / f"{k:06d}.bin")
        lab.astype(np.uint32).tofile(seq / "labels" / f"{k:06d}.label")
        poses.append(" ".join(f"{v:.9e}" for v in pose[:3].ravel()))
        times.append(f"{0.1 * k:.6e}")
    (seq / "poses.txt").write_text("\n".join(poses) + "\n")
    (seq / "times.txt").write_text("\n".join(times) + "\n")
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scan", type=Path)
    ap.add_argument("label", type=Path)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--speed", type=float, default=10.0)
    ap.add_argument("--car-speed", type=float, default=5.0)
    ap.add_argument("--model", default=None)
    ap.add_argument("--min-instance-points", type=int, default=None)
    ap.add_argument("--instance-min-score", type=float, default=None)
    ap.add_argument("--write", type=Path, default=None,
                    help="only write the drive as SemanticKITTI sequence 08 under this root (velodyne, labels, "
                         "poses.txt, times.txt, calib.txt) for scan-infer --track and scan-eval --4d")
    args = ap.parse_args(argv)
    points, labels = read_scan(args.scan), read_label(args.label)
    if args.write is not None:
        write_drive(args.write, drive_frames(points, labels, args.frames, args.speed, args.car_speed))
        return 0
    pred = Predictor(args.model, min_instance_points=args.min_instance_points,
                     instance_min_score=args.instance_min_score)
    runs = {"no tracker": None, "tracker, poses": Tracker(), "tracker, no poses": Tracker()}
    lstq = {k: LSTQEvaluator() for k in runs}
    pq = {k: PanopticEvaluator() for k in runs}
    e2e, track_ms = [], []
    for sensor, lab, pose in drive_frames(points, labels, args.frames, args.speed, args.car_speed):
        t0 = time.perf_counter()
        r = pred(sensor)
        e2e.append((time.perf_counter() - t0) * 1e3)
        gs, gi = map_raw_to_learning(lab & 0xFFFF), (lab >> 16).astype(np.int64)
        for name, tracker in runs.items():
            out = r
            if tracker is not None:
                t1 = time.perf_counter()
                out = tracker.update(r, pose=pose if "no poses" not in name else None)
                if name == "tracker, poses":
                    track_ms.append((time.perf_counter() - t1) * 1e3)
            ps = map_raw_to_learning(out.labels & 0xFFFF)
            lstq[name].add("00", ps, out.instance, gs, gi)
            pq[name].add(ps, out.instance, gs, gi)
    print(f"{args.frames} frames of {args.scan.name}, sensor {args.speed} m/s, odd-id cars {args.car_speed} m/s")
    print(f"{'':<20}{'LSTQ':>7}{'S_assoc':>9}{'S_cls':>7}{'tubes':>7}{'id sw':>7}{'PQ':>7}")
    for name in runs:
        a, b = lstq[name].result(), pq[name].result()
        print(f"{name:<20}{100 * a['lstq']:>7.2f}{100 * a['s_assoc']:>9.2f}{100 * a['s_cls']:>7.2f}"
              f"{a['num_tubes']:>7}{a['id_switches']:>7}{100 * b['pq']:>7.2f}")
    med_e2e, med_track = statistics.median(e2e), statistics.median(track_ms)
    print(f"median ms per frame: end to end {med_e2e:.1f}, tracker {med_track:.2f} "
          f"({100 * med_track / med_e2e:.2f} % of end to end)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
