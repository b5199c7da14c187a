"""The README's pictures of real scans of other sensors: the default model (left) beside the
geometry model (right), each as ``scan-render`` draws a prediction. Needs the ``viz`` extra
(Pillow). Usage::

    python benchmarks/other_sensor_pictures.py ../shared/data/other-sensors -o docs/images

Writes ``other-sensors-nuscenes.png`` (the nuScenes HDL-32E sweep: default model with
``intensity_scale=1/255``, both at the sweep's 1.84 m) and ``other-sensors-ouster.png`` (the
Ouster OS1-64 scan, whose photon counts mean nothing to the default model: it runs with
``intensity="none"``; no height given, so both take the model's 1.73 m).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from scan.runtime.io import read_scan
from scan.runtime.predictor import Predictor
from scan.runtime.viz import require
from scan.runtime.viz.raster import BevGrid
from scan.runtime.viz.render import _font, render, save_png
from scan.runtime.viz.scene import result_view

#: (file name in the folder, picture name, caption, default-model options, geometry-model options)
SCANS = (
    ("n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin", "other-sensors-nuscenes.png",
     "nuScenes HDL-32E sweep", {"intensity_scale": 1 / 255, "sensor_height": 1.84}, {"sensor_height": 1.84}),
    ("ouster-os1-64_kth_day_06_0000000001.bin", "other-sensors-ouster.png",
     "Ouster OS1-64 scan", {"intensity": "none"}, {}),
)


def panel(points: np.ndarray, predictor: Predictor, title: str, name: str):
    """The ``scan-render`` picture (a PIL image) of ``predictor``'s result on points float32[N, 4]."""
    fig = render(points[:, :3], [result_view(predictor(points, name=name))], grid=BevGrid(48.0, 0.1),
                 dataset=predictor.dataset, footer=name if len(name) <= 40 else "…" + name[-39:])
    Image = require("PIL.Image", "viz", "PNG pictures")
    ImageDraw = require("PIL.ImageDraw", "viz", "PNG pictures")
    size = max(14, fig.image.height // 48)
    image = Image.new("RGB", (fig.image.width, fig.image.height + 2 * size), (255, 255, 255))
    image.paste(fig.image, (0, 2 * size))
    ImageDraw.Draw(image).text((12, size // 2), title, fill=(0, 0, 0), font=_font(size))
    return image


def side_by_side(left, right):
    """One image: ``left`` and ``right`` (PIL images) next to each other on white."""
    Image = require("PIL.Image", "viz", "PNG pictures")
    out = Image.new("RGB", (left.width + right.width, max(left.height, right.height)), (255, 255, 255))
    out.paste(left, (0, 0))
    out.paste(right, (left.width, 0))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="the folder holding the two scans")
    ap.add_argument("-o", "--output", type=Path, default=Path("docs/images"), help="folder for the PNGs")
    args = ap.parse_args(argv)
    for file, png, caption, default_opts, geometry_opts in SCANS:
        path = args.folder / file
        points = read_scan(path)
        left = panel(points, Predictor("default", threads=2, **default_opts), f"{caption}: default model", path.name)
        right = panel(points, Predictor("geometry", threads=2, **geometry_opts),
                      f"{caption}: geometry model (x, y, z only)", path.name)
        out = save_png(side_by_side(left, right), args.output / png)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
