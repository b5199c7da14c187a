"""A rerun recording (``.rrd``) of a scan and its labellings, for rerun's 3D viewer (the ``rerun`` extra).

What it holds (entity paths), each labelling under its own root (``ground_truth``, ``prediction``):

* ``/``: an annotation context (class id → name and colour, the SemanticKITTI palette in RGB) and
  the LiDAR frame's axes (x forward, y left, z up);
* ``<root>/points``: the points, with ``class_ids`` (the evaluated class, as label files write it)
  and an ``instance_id`` component per point (0 = none);
* ``<root>/instances``: the thing points again, each instance in its own colour;
* ``<root>/centroids``: one point per instance, at the model's centroid (or the instance's mean
  point), labelled ``class #id``.

A default layout puts the class views side by side and the prediction's instances in a third view.
The file is written to a temporary name in its folder and renamed when complete.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..objects import instance_groups
from . import require
from .palette import class_entries, instance_colours
from .raster import mean_point
from .render import View, thing_instances, display_ids

#: Entity root of each labelling, by its position in Scene.views order.
ROOTS = {"truth": "ground_truth", "pred": "prediction"}


def _centroid_rows(xyz: np.ndarray, view: View, instance: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """Centroid positions float32 [K, 3] and their instance ids: the model's (x, y) when given, else
    the mean point; z is the instance's mean height."""
    groups = instance_groups(instance)
    ids = [i for i, _ in groups]
    pos = np.array([mean_point(xyz[g]) for _, g in groups], dtype=np.float32).reshape(-1, 3)
    if view.centroids is not None:
        c = np.asarray(view.centroids, dtype=np.float32).reshape(-1, 2)
        # Instance k + 1 belongs to centroid row k (the post-processing's numbering).
        rows = np.array(ids, dtype=np.int64) - 1
        ok = (rows >= 0) & (rows < c.shape[0])
        pos[ok, :2] = c[rows[ok]]
    return pos, ids


def _log_view(rec: Any, rr: Any, root: str, xyz: np.ndarray, view: View, dataset: str) -> None:
    """Log one labelling's points, instances and centroids under ``root``."""
    shown = display_ids(view.semantic, dataset)
    rec.log(f"{root}/points", rr.Points3D(xyz, class_ids=shown.astype(np.uint16), radii=0.03),
            rr.AnyValues(instance_id=np.asarray(view.instance, dtype=np.int64)))
    inst = thing_instances(view, dataset)
    thing = inst > 0
    ids, inverse = np.unique(inst[thing], return_inverse=True)
    rec.log(f"{root}/instances", rr.Points3D(xyz[thing], colors=instance_colours(ids)[inverse], radii=0.05),
            rr.AnyValues(instance_id=inst[thing]))
    pos, cids = _centroid_rows(xyz, view, inst)
    first = {i: int(shown[g[0]]) for i, g in instance_groups(inst)}
    names = {cid: name for cid, name, _ in class_entries(dataset)}
    classes = np.array([first[i] for i in cids], dtype=np.uint16)
    rec.log(f"{root}/centroids", rr.Points3D(pos, class_ids=classes, radii=0.3,
                                             labels=[f"{names.get(int(c), c)} #{i}" for c, i in zip(classes, cids)]),
            rr.AnyValues(instance_id=np.array(cids, dtype=np.int64)))


def _blueprint(rrb: Any, roots: list[str]) -> Any:
    """Class views side by side (instances hidden) and the last labelling's instances."""
    views = [rrb.Spatial3DView(origin=f"/{r}", name=r.replace("_", " "),
                               contents=["+ $origin/**", "- $origin/instances"])
             for r in roots]
    last = roots[-1]
    views.append(rrb.Spatial3DView(origin=f"/{last}", name=f"{last.replace('_', ' ')} instances",
                                   contents=["+ $origin/instances", "+ $origin/centroids"]))
    return rrb.Blueprint(rrb.Horizontal(*views), collapse_panels=True)


def write_recording(scene: Any, path: str | Path, *, application_id: str = "scan-lps") -> Path:
    """Write a Scene (see :mod:`.scene`) as a rerun ``.rrd`` file at ``path``; returns the path.

    Raises MissingExtraError when rerun-sdk is not installed.
    """
    rr = require("rerun", "rerun", "3D recordings")
    rrb = require("rerun.blueprint", "rerun", "3D recordings")
    path = Path(path)
    xyz = np.asarray(scene.xyz, dtype=np.float32)[:, :3]
    labelled = [(ROOTS[k], v) for k, v in (("truth", scene.truth), ("pred", scene.pred)) if v is not None]
    if not labelled:
        raise ValueError("a recording needs a ground truth or a prediction")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory, cannot write a recording there")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        rec = rr.RecordingStream(application_id)
        rec.save(tmp, default_blueprint=_blueprint(rrb, [r for r, _ in labelled]))
        if scene.name:
            rec.send_recording_name(str(scene.name))
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("/", rr.AnnotationContext([rr.AnnotationInfo(id=cid, label=name, color=rgb)
                                           for cid, name, rgb in class_entries(scene.dataset)]), static=True)
        for root, view in labelled:
            _log_view(rec, rr, root, xyz, view, scene.dataset)
        rec.flush()
        rec.disconnect()
        os.chmod(tmp, 0o644)  # mkstemp made it 0600; the finished file reads like any other
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
