"""What a picture or recording shows of one scan: its points and up to two labellings (numpy only).

Shared by ``scan-render`` and ``scan-infer --render`` so that both draw the same thing; the batch
runner draws its pictures through ``render_for_infer`` here, not through the command's module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import read_label, split_label
from .render import View


@dataclass(frozen=True)
class Scene:
    """One scan to draw: xyz float [N, 3] metres, ground truth and/or prediction (each a View or None).

    dataset: "semantickitti" (raw ids) or "nuscenes" (challenge ids); name: shown in the footer.
    """

    xyz: np.ndarray
    truth: View | None
    pred: View | None
    dataset: str = "semantickitti"
    name: str = ""

    @property
    def views(self) -> list[View]:
        """The labellings to draw, ground truth first."""
        return [v for v in (self.truth, self.pred) if v is not None]


def labels_view(path: str | Path, num_points: int, title: str) -> View:
    """A View of a SemanticKITTI ``.label`` file for a scan of ``num_points`` points."""
    semantic, instance = split_label(read_label(path, num_points=num_points))
    return View(title=title, semantic=semantic, instance=instance)


def result_view(result: object, title: str = "prediction") -> View:
    """A View of a ``PanopticResult``, with the model's centroids."""
    return View(title=title, semantic=np.asarray(result.semantic), instance=np.asarray(result.instance),
                centroids=np.asarray(result.centroids))


def sibling_labels(scan: str | Path) -> Path | None:
    """The ground truth of a scan in the SemanticKITTI layout: ``.../velodyne/X.bin`` → ``.../labels/X.label``.

    None when the scan is not in that layout or the label file does not exist.
    """
    scan = Path(scan)
    if scan.parent.name != "velodyne":
        return None
    label = scan.parent.parent / "labels" / (scan.stem + ".label")
    return label if label.is_file() else None


def write_picture(scene: Scene, out: Path, *, extent: float = 48.0, pixel: float = 0.1, point_size: int = 2) -> Path:
    """Render a Scene to ``out`` (PNG, atomic). Raises MissingExtraError without Pillow."""
    from .raster import BevGrid
    from .render import render, save_png

    fig = render(scene.xyz, scene.views, grid=BevGrid(extent, pixel), dataset=scene.dataset,
                 point_size=point_size, footer=scene.name)
    return save_png(fig.image, out)


def render_for_infer(scan: Path, points: object, result: object, png: Path, dataset: str) -> Path:
    """``scan-infer --render``: draw one scan's prediction (beside its ground truth, when the scan
    sits in the SemanticKITTI layout with a labels/ folder) to ``png``.

    dataset: whose class ids the result carries (``Predictor.dataset``).
    """
    label = sibling_labels(scan) if dataset == "semantickitti" else None
    truth = labels_view(label, points.shape[0], "ground truth") if label is not None else None
    scene = Scene(points[:, :3], truth, result_view(result), dataset=dataset, name=str(scan))
    return write_picture(scene, png)
