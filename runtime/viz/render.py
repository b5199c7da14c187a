"""Bird's-eye-view pictures of a scan and its panoptic labels (Pillow: the ``viz`` extra).

:func:`render` lays out one panel per labelling (ground truth, prediction), an error panel when it
has both, a legend of the classes shown and a scale bar; :func:`save_png` writes it atomically.
Rasterising is numpy (:mod:`.raster`); Pillow draws the text, outlines and markers and writes the PNG.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..labels import map_learning_to_raw, map_raw_to_learning
from ..objects import instance_groups
from . import require
from .palette import ERROR_RGB, KITTI_RGB_LUT, NUSCENES_RGB_LUT, class_entries, instance_colours
from .raster import BevGrid, class_priority, halo, mean_point, rasterise

if TYPE_CHECKING:
    from PIL import Image

BACKGROUND = (255, 255, 255)
INK = (0, 0, 0)


@dataclass(frozen=True)
class _Style:
    """Sizes in pixels, grown with the panel so that text stays readable when the picture is shrunk."""

    text: int
    margin: int
    title_h: int
    footer_h: int
    legend_w: int
    swatch: int

    @staticmethod
    def for_panel(size: int) -> "_Style":
        k = max(1.0, size / 600)
        return _Style(text=round(14 * k), margin=round(12 * k), title_h=round(30 * k), footer_h=round(26 * k),
                      legend_w=round(180 * k), swatch=round(14 * k))


@dataclass(frozen=True)
class View:
    """One labelling of a scan to draw.

    title: the panel's heading; semantic: int64 [N] class ids as label files hold them (raw
    SemanticKITTI ids, or nuScenes challenge ids); instance: int64 [N], 0 = none; centroids:
    float [K, 2] metres, the model's instance centres (None: each instance's mean point is marked).
    """

    title: str
    semantic: np.ndarray
    instance: np.ndarray
    centroids: np.ndarray | None = None


@dataclass(frozen=True)
class Figure:
    """A rendered picture and where its panels lie.

    image: the PIL image (RGB); grid: the bird's-eye grid of every panel; panels: (left, top)
    pixel of each panel's map area, in the order drawn (views, then the error view); titles: theirs.
    """

    image: Any
    grid: BevGrid
    panels: tuple[tuple[int, int], ...]
    titles: tuple[str, ...]

    def pixel(self, panel: int, x: float, y: float) -> tuple[int, int]:
        """Image pixel (u, v) showing the point (x, y) metres in panel ``panel``."""
        row, col, inside = self.grid.pixels(np.array([[x, y]]))
        if not inside[0]:
            raise ValueError(f"({x}, {y}) m lies outside the picture (±{self.grid.extent} m)")
        left, top = self.panels[panel]
        return left + int(col[0]), top + int(row[0])


def display_ids(semantic: np.ndarray, dataset: str) -> np.ndarray:
    """The class ids a picture colours by: the evaluated class of each point (int64, same shape).

    SemanticKITTI raw ids go through the learning map and back (moving-car shows as car,
    lane-marking as road, outlier as unlabeled), so ground truth and prediction use one legend.
    """
    if dataset == "nuscenes":
        return np.asarray(semantic, dtype=np.int64)
    return map_learning_to_raw(map_raw_to_learning(semantic))


def _lut(dataset: str) -> np.ndarray:
    return NUSCENES_RGB_LUT if dataset == "nuscenes" else KITTI_RGB_LUT


def _font(size: int) -> Any:
    ImageFont = require("PIL.ImageFont", "viz", "PNG pictures")
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow built without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _paint(xyz: np.ndarray, colours: np.ndarray, priority: np.ndarray, grid: BevGrid, point_size: int,
           instance: np.ndarray | None = None, ring_width: int = 1) -> np.ndarray:
    """uint8 [size, size, 3]: each pixel's winning point colour, background elsewhere.

    instance: int64 [N] ids of thing points (0 for the rest): each instance gets a one-pixel ring
    ``ring_width`` pixels wide in its own colour (:func:`.palette.instance_colours`) where it borders
    empty or stuff pixels.
    """
    winner = rasterise(xyz, priority, grid, point_size)
    img = np.empty(winner.shape + (3,), dtype=np.uint8)
    img[:] = BACKGROUND
    hit = winner >= 0
    img[hit] = colours[winner[hit]]
    if instance is not None and np.any(instance > 0):
        owner = np.where(hit, instance[np.maximum(winner, 0)], 0)
        ring = halo(owner, ring_width)
        on = ring > 0
        ids, inverse = np.unique(ring[on], return_inverse=True)
        img[on] = instance_colours(ids)[inverse]
    return img


def thing_instances(view: View, dataset: str) -> np.ndarray:
    """Instance ids of the view's thing points, 0 elsewhere (int64 [N])."""
    ids = np.asarray(view.semantic, dtype=np.int64)
    thing = (ids >= 1) & (ids <= 10) if dataset == "nuscenes" else \
        (map_raw_to_learning(ids) >= 1) & (map_raw_to_learning(ids) <= 8)
    return np.where(thing, view.instance, 0)


def error_classes(truth: np.ndarray, pred: np.ndarray, dataset: str) -> np.ndarray:
    """Per point: 0 unlabelled (no evaluated ground-truth class), 1 correct, 2 wrong (int64 [N])."""
    t = map_raw_to_learning(truth) if dataset != "nuscenes" else np.asarray(truth, dtype=np.int64)
    p = map_raw_to_learning(pred) if dataset != "nuscenes" else np.asarray(pred, dtype=np.int64)
    return np.where(t == 0, 0, np.where(t == p, 1, 2))


def _centres(xyz: np.ndarray, view: View) -> list[tuple[float, float]]:
    if view.centroids is not None:
        return [(float(c[0]), float(c[1])) for c in np.asarray(view.centroids).reshape(-1, 2)]
    return [tuple(mean_point(xyz[g, :2])) for _, g in instance_groups(view.instance)]


def _draw_centroids(draw: Any, xyz: np.ndarray, view: View, grid: BevGrid, origin: tuple[int, int],
                    r: int) -> None:
    """Mark each centroid, the model's or else each instance's mean point: a black dot ringed in white."""
    left, top = origin
    for x, y in _centres(xyz, view):
        u, v = grid.to_image(x, y)
        if not (0 <= u < grid.size and 0 <= v < grid.size):  # also False for NaN
            continue
        u, v = left + u, top + v
        draw.ellipse((u - r, v - r, u + r, v + r), fill=INK, outline=BACKGROUND, width=1)


def _nice_length(span_m: float) -> float:
    """A round scale-bar length near a fifth of the span (1, 2 or 5 times a power of ten)."""
    target = span_m / 5
    base = 10 ** math.floor(math.log10(target))
    return max(m * base for m in (1, 2, 5) if m * base <= target)


def _draw_furniture(draw: Any, grid: BevGrid, origin: tuple[int, int], title: str, st: _Style) -> None:
    """Panel title, frame, sensor marker (a triangle pointing forward, +x) and scale bar."""
    left, top = origin
    s = grid.size
    draw.rectangle((left - 1, top - 1, left + s, top + s), outline=(120, 120, 120))
    draw.text((left, top - st.title_h + st.margin // 3), title, fill=INK, font=_font(round(st.text * 1.15)))
    cu, cv = grid.to_image(0.0, 0.0)
    cu, cv, a = left + cu, top + cv, st.swatch // 2
    draw.polygon([(cu, cv - 1.4 * a), (cu - a, cv + a), (cu + a, cv + a)], fill=INK)
    length = _nice_length(2 * grid.extent)
    x0, y0 = left + st.margin, top + s - st.margin
    draw.rectangle((x0, y0 - st.swatch // 4, x0 + length / grid.pixel, y0 + st.swatch // 4), fill=INK)
    draw.text((x0, y0 - st.swatch // 4 - 4), f"{length:g} m", fill=INK, font=_font(st.text), anchor="ld")


def legend_groups(dataset: str, present: set[int], error_view: bool) -> list[tuple[str, list[tuple[str, Any]]]]:
    """The legend's (heading, [(text, swatch)]) groups: the classes shown (``present``: label ids),
    each as ``label_id name`` (``10 car``: the id of the .label files), the instance marks and, with
    ``error_view``, the error colours."""
    groups: list[tuple[str, list[tuple[str, Any]]]] = [
        ("classes (label_id)", [(f"{cid} {name}", rgb) for cid, name, rgb in class_entries(dataset)
                                if cid in present]),
        ("instances", [("ring: own colour", "ring"), ("centroid", None)])]
    if error_view:
        groups.append(("error view", [(k, ERROR_RGB[k]) for k in ("correct", "wrong", "unlabelled")]))
    return groups


def _draw_legend(draw: Any, left: int, top: int, entries: list[tuple[str, Any]], heading: str, st: _Style) -> int:
    """A heading and a column of swatches with names; returns the y below.

    An entry's swatch is an RGB colour, None (a centroid mark) or "ring" (an instance's ring).
    """
    font = _font(st.text)
    draw.text((left, top), heading, fill=INK, font=_font(round(st.text * 1.1)))
    y = top + round(st.text * 1.8)
    w = st.swatch
    for name, rgb in entries:
        if rgb is None:
            r = max(3, w // 4)
            cx, cy = left + w // 2, y + w // 2
            draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=INK, outline=BACKGROUND, width=1)
        elif rgb == "ring":
            draw.rectangle((left, y, left + w, y + w), fill=(100, 150, 245),
                           outline=tuple(instance_colours(np.array([3]))[0].tolist()), width=max(2, w // 6))
        else:
            draw.rectangle((left, y, left + w, y + w), fill=rgb, outline=(90, 90, 90))
        draw.text((left + w + w // 2, y + w // 2), name, fill=INK, font=font, anchor="lm")
        y += round(w * 1.45)
    return y + w


def _panels(xyz: np.ndarray, views: list[View], grid: BevGrid, dataset: str,
            point_size: int) -> tuple[list[np.ndarray], list[str], np.ndarray | None, list[np.ndarray]]:
    """The panel images (views, then the error view), their titles, the error classes and the shown ids."""
    lut = _lut(dataset)
    shown = [display_ids(v.semantic, dataset) for v in views]
    ring = 1 if grid.size < 800 else 2
    panels = [_paint(xyz, lut[ids], class_priority(ids, dataset), grid, point_size, thing_instances(v, dataset), ring)
              for ids, v in zip(shown, views)]
    titles = [v.title for v in views]
    err = None
    if len(views) == 2:
        err = error_classes(views[0].semantic, views[1].semantic, dataset)
        err_lut = np.array([ERROR_RGB["unlabelled"], ERROR_RGB["correct"], ERROR_RGB["wrong"]], dtype=np.uint8)
        # Wrong points above right ones above unlabelled ones, so that every error shows.
        panels.append(_paint(xyz, err_lut[err], err, grid, point_size))
        labelled = int((err > 0).sum())
        right = 100.0 * (err == 1).sum() / labelled if labelled else float("nan")
        titles.append(f"error view: {right:.1f} % of {labelled:,} labelled points right")
    return panels, titles, err, shown


def render(xyz: np.ndarray, views: list[View], *, grid: BevGrid | None = None, dataset: str = "semantickitti",
           point_size: int = 2, footer: str = "") -> Figure:
    """Draw the bird's-eye views of one scan.

    xyz: float [N, >=3] metres; views: one or two labellings of these N points (with two, the first
    is taken as ground truth and the second as prediction, and an error panel follows); grid: the
    picture's extent and pixel size (default ±48 m at 0.1 m); point_size: pixels a point covers a side.
    """
    Image = require("PIL.Image", "viz", "PNG pictures")
    ImageDraw = require("PIL.ImageDraw", "viz", "PNG pictures")
    grid = grid or BevGrid()
    xyz = np.asarray(xyz, dtype=np.float64)[:, :3]
    if not 1 <= len(views) <= 2:
        raise ValueError(f"render draws one or two labellings, got {len(views)}")
    for v in views:
        if v.semantic.shape != (xyz.shape[0],) or v.instance.shape != (xyz.shape[0],):
            raise ValueError(f"{v.title}: {v.semantic.shape[0]} semantic and {v.instance.shape[0]} instance "
                             f"labels for {xyz.shape[0]} points")
    panels, titles, err, shown = _panels(xyz, views, grid, dataset, point_size)
    s, st = grid.size, _Style.for_panel(grid.size)
    groups = legend_groups(dataset, set(np.unique(np.concatenate(shown)).tolist()), err is not None)
    legend_h = sum(round(st.text * 1.8) + round(st.swatch * 1.45) * len(e) + st.swatch for _, e in groups)
    width = st.margin + len(panels) * (s + st.margin) + st.legend_w
    height = st.title_h + max(s + st.footer_h, legend_h) + st.margin
    canvas = np.empty((height, width, 3), dtype=np.uint8)
    canvas[:] = BACKGROUND
    origins = tuple((st.margin + k * (s + st.margin), st.title_h) for k in range(len(panels)))
    for (left, top), img in zip(origins, panels):
        canvas[top:top + s, left:left + s] = img
    image = Image.fromarray(canvas, "RGB")
    draw = ImageDraw.Draw(image)
    for k, (origin, title) in enumerate(zip(origins, titles)):
        if k < len(views):
            _draw_centroids(draw, xyz, views[k], grid, origin, max(3, st.swatch // 4))
        _draw_furniture(draw, grid, origin, title, st)
    y = st.title_h
    for heading, entries in groups:
        y = _draw_legend(draw, origins[-1][0] + s + st.margin, y, entries, heading, st)
    note = f"bird's-eye view, x forward = up, {grid.pixel:g} m per pixel"
    draw.text((st.margin, st.title_h + s + st.footer_h // 2), f"{note}    {footer}".rstrip(), fill=(70, 70, 70),
              font=_font(st.text), anchor="lm")
    return Figure(image=image, grid=grid, panels=origins, titles=tuple(titles))


def png_bytes(image: "Image.Image") -> bytes:
    """The image as PNG bytes."""
    require("PIL.Image", "viz", "PNG pictures")
    buf = io.BytesIO()
    image.save(buf, format="PNG")  # optimize=True: 4 % smaller, 5x slower
    return buf.getvalue()


def save_png(image: "Image.Image", path: str | Path) -> Path:
    """Write the image as PNG atomically (a failed write leaves no partial file)."""
    from ..io import atomic_write_bytes

    return atomic_write_bytes(path, png_bytes(image))
