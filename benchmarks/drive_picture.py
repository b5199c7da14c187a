"""A strip of bird's-eye views of one tracked drive: the objects of each chosen scan coloured by track
id, with each track's path so far, in the world frame of the drive's poses (the street stays put,
the sensor moves up the strip's panels). Needs the ``viz`` extra (Pillow). Usage::

    scan-synth data --drive --sequences 00 --frames 50 --seed 2
    scan-infer data --sequences 00 --track -o pred
    python benchmarks/drive_picture.py data pred --sequence 00 --frames 0,12,24,36,48 -o drive-tracks.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from scan.runtime.dataset import kitti_sequences_dir
from scan.runtime.io import read_label, read_scan
from scan.runtime.labels import KITTI_THING_IDS, map_raw_to_learning
from scan.runtime.tracking import instance_centroids, read_kitti_poses
from scan.runtime.viz import require
from scan.runtime.viz.palette import instance_colours
from scan.runtime.viz.raster import BevGrid, rasterise

STUFF_GREY = (205, 205, 205)
BACKGROUND = (255, 255, 255)
INK = (0, 0, 0)


def _world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """float64[N, 3]: points (float[N, >=3], sensor frame) in the world frame of ``pose`` (4 x 4)."""
    return points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def panel(xyz: np.ndarray, instance: np.ndarray, centre: np.ndarray, grid: BevGrid) -> np.ndarray:
    """uint8[size, size, 3]: points (float[N, 3] world metres) around ``centre`` (x, y), stuff grey,
    thing instances (int[N] track ids, 0: none) in their id's colour."""
    local = xyz - np.r_[centre[:2], 0.0]
    priority = (instance > 0).astype(np.int64)
    winner = rasterise(local, priority, grid, point_size=2)
    img = np.empty(winner.shape + (3,), dtype=np.uint8)
    img[:] = BACKGROUND
    hit = winner >= 0
    img[hit] = STUFF_GREY
    ids = np.where(hit, instance[np.maximum(winner, 0)], 0)
    on = ids > 0
    uniq, inv = np.unique(ids[on], return_inverse=True)
    img[on] = instance_colours(uniq)[inv]
    return img


def render_strip(data: Path, pred: Path, sequence: str, frames: list[int], *, extent: float = 30.0,
                 pixel: float = 0.12) -> "object":
    """The PIL image of the strip (see the module docstring)."""
    Image = require("PIL.Image", "viz", "PNG pictures")
    ImageDraw = require("PIL.ImageDraw", "viz", "PNG pictures")
    ImageFont = require("PIL.ImageFont", "viz", "PNG pictures")
    seq = kitti_sequences_dir(data) / sequence
    poses = read_kitti_poses(seq / "poses.txt", seq / "calib.txt")
    last = max(frames)
    paths: dict[int, list[tuple[int, float, float]]] = {}
    scans = {}
    for k in range(last + 1):
        pts = read_scan(seq / "velodyne" / f"{k:06d}.bin")
        lab = read_label(pred / "sequences" / sequence / "predictions" / f"{k:06d}.label")
        sem = map_raw_to_learning(lab & 0xFFFF).astype(np.int64)
        inst = np.where(np.isin(sem, KITTI_THING_IDS), (lab >> 16).astype(np.int64), 0)
        xyz = _world(pts, poses[k])
        ids, cent, _ = instance_centroids(xyz, sem, inst)
        for i, c in zip(ids.tolist(), cent):
            paths.setdefault(i, []).append((k, float(c[0]), float(c[1])))
        if k in frames:
            scans[k] = (xyz, inst, ids, cent)
    grid = BevGrid(extent=extent, pixel=pixel)
    size, gap, head = grid.size, 8, 28
    out = Image.new("RGB", (len(frames) * size + (len(frames) - 1) * gap, size + head), BACKGROUND)
    draw = ImageDraw.Draw(out)
    try:
        font, small = ImageFont.load_default(size=16), ImageFont.load_default(size=12)
    except TypeError:  # Pillow built without FreeType: the fixed bitmap font
        font = small = ImageFont.load_default()
    for n, k in enumerate(frames):
        xyz, inst, ids, cent = scans[k]
        centre = poses[k][:2, 3]
        left = n * (size + gap)
        out.paste(Image.fromarray(panel(xyz, inst, centre, grid)), (left, head))

        def uv(x: float, y: float, centre=centre, left=left) -> tuple[float, float]:
            u, v = grid.to_image(x - centre[0], y - centre[1])
            return left + u, head + v

        for i in ids.tolist():
            trail = [uv(x, y) for f, x, y in paths[i] if f <= k]
            colour = tuple(int(c) for c in instance_colours(np.array([i]))[0])
            if len(trail) > 1:
                draw.line(trail, fill=colour, width=2)
            u, v = trail[-1]
            draw.text((u + 6, v - 6), str(i), fill=INK, font=small)
        u, v = uv(centre[0], centre[1])
        draw.polygon([(u, v - 7), (u - 5, v + 5), (u + 5, v + 5)], fill=INK)  # the sensor, heading up
        draw.text((left + 4, 4), f"scan {k} (t = {k / 10:.1f} s)", fill=INK, font=font)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="SemanticKITTI root of the drive (scans, poses.txt, calib.txt)")
    ap.add_argument("pred", type=Path, help="scan-infer --track output root (sequences/XX/predictions)")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", default="0,12,24,36,48", help="comma-separated scan numbers")
    ap.add_argument("--extent", type=float, default=30.0, help="metres each side of the sensor")
    ap.add_argument("-o", "--output", type=Path, required=True)
    args = ap.parse_args(argv)
    from scan.runtime.viz.render import save_png

    frames = sorted(int(f) for f in args.frames.split(","))
    save_png(render_strip(args.data, args.pred, args.sequence, frames, extent=args.extent), args.output)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
