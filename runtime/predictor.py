"""The deployment entry point: one ONNX SCAN model served by onnxruntime, no torch.

``Predictor(path)(points)`` runs pre-processing (numpy) → the graph (onnxruntime) → post-processing
(numpy) and returns a ``PanopticResult`` with per-stage timings.

Input checks on every scan (``runtime/inputs.py``): points at exactly (0, 0, 0), the no-return
marker of several drivers, and non-finite points get label 0 without being fed to the model;
intensities outside the range the model declares give a warning naming the scan (an error with
``strict_input``); a scan whose voxel count exceeds the memory budget ``max_voxels`` is refused
before the graph runs; an onnxruntime failure becomes a ``GraphRunError`` naming the scan.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .config import ScanConfig
from .contract import output_names
from .labels import KITTI_LEARNING_INV_LUT, dataset_of
from .inputs import (
    DEFAULT_MAX_POINTS,
    DEFAULT_MAX_VOXELS,
    GraphRunError,
    InputRangeError,
    InputWarning,
    IntensityPolicy,
    OutOfViewError,
    ScanTooLargeError,
    check_budget,
    check_points_budget,
    precheck_budget,
    graph_error,
    prepare_points,
    visibility_problem,
)
from .metadata import ModelMetadata
from .objects import SceneObject, objects_from_labels, output_class_names, output_learning_ids
from .cleanup import outside_nearest
from .postprocess import postprocess, scan_outputs
from .preprocess import Prepared, preprocess, resolve_backend
from .sensor_frame import SensorFrame, result_to_sensor
from .session import ORT_ERRORS, open_model
from .validate import check_points

__all__ = ["Predictor", "PredictorOptions", "PanopticResult", "NoDefaultModelError", "GraphRunError", "InputRangeError",
           "OutOfViewError",
           "ScanTooLargeError", "BUNDLED_MODELS", "bundled_model_path", "default_model_path",
           "labels_from_outputs", "resolve_model_path"]

logger = logging.getLogger(__name__)

#: File name of the bundled default model inside the ``scan.models`` package.
DEFAULT_MODEL_NAME = "scan_default.onnx"
#: The bundled models by the name ``Predictor(NAME)`` and ``scan-infer -m NAME`` take: the default
#: (HDL-64E, KITTI reflectance) and the geometry model (x, y, z only, several spinning LiDARs).
BUNDLED_MODELS: dict[str, str] = {"default": DEFAULT_MODEL_NAME, "geometry": "scan_geometry.onnx"}


class NoDefaultModelError(FileNotFoundError):
    """``Predictor()`` was asked for the bundled default model and none is installed."""


@dataclass(frozen=True)
class PanopticResult:
    """Panoptic labels of one scan.

    semantic: int64[N] label ids: raw SemanticKITTI ids (nuScenes models: challenge ids 1..16); a point outside
    the voxel range has the class of its nearest in-range point when that is within
    ``config.out_of_range_radius`` metres, else 0; 0 for points never fed to the model
    (non-finite, or at the no-return marker (0, 0, 0)).
    instance: int64[N] instance ids, unique in the scan, 0 for stuff and outside the range, < 32768.
    labels: uint32[N] packed words as written to ``.label`` (semantic | instance << 16).
    centroids: float32[K, 2] the centroids kept, metres (x, y); instance k + 1 belongs to row k.
    centroid_scores: float32[K] their heatmap scores.
    confidence: float32[N] softmax probability of each point's class; 0 outside the range.
    in_range: int64[M] indices of the in-range points; in_range_xyz: float32[M, 3] their x, y, z
    (metres), what ``objects`` measures.
    class_names: label id (as ``semantic`` holds it) → name; learning_ids: label id → learning id.
    timings: milliseconds of ``preprocess``, ``graph`` and ``postprocess`` (a stage added later, such as
    tracking, makes a new result with ``dataclasses.replace``: a result is never changed once built).
    input_warnings: what the input checks found (e.g. intensities outside the model's range).
    tracks: set by ``tracking.Tracker.update``: track id → (the scan's own instance id, age in
    scans, velocity (vx, vy, vz) m/s).
    """

    semantic: np.ndarray
    instance: np.ndarray
    labels: np.ndarray
    centroids: np.ndarray
    centroid_scores: np.ndarray
    confidence: np.ndarray
    in_range: np.ndarray = field(repr=False)
    in_range_xyz: np.ndarray = field(repr=False)
    class_names: Mapping[int, str] = field(repr=False)
    learning_ids: Mapping[int, int] = field(repr=False)
    timings: Mapping[str, float] = field(default_factory=dict)
    input_warnings: tuple[str, ...] = ()
    tracks: Mapping[int, tuple[int, int, tuple[float, float, float]]] | None = field(default=None, repr=False)

    def objects(self) -> list[SceneObject]:
        """The thing instances, by increasing id: class, point count, centroid, oriented footprint
        box with z extent and centroid score (see ``scan.runtime.objects``); after
        ``tracking.Tracker.update``, ids are track ids and the objects carry the track fields."""
        inst = self.instance[self.in_range]
        if self.tracks is None:
            return objects_from_labels(self.in_range_xyz, self.semantic[self.in_range], inst,
                                       self.centroid_scores, self.class_names, self.learning_ids)
        scores = np.full(max(self.tracks, default=0), np.nan, dtype=np.float32)
        for tid, (scan_id, _, _) in self.tracks.items():
            scores[tid - 1] = self.centroid_scores[scan_id - 1]
        return [dataclasses.replace(o, track_id=o.id, age=self.tracks[o.id][1], velocity=self.tracks[o.id][2])
                for o in objects_from_labels(self.in_range_xyz, self.semantic[self.in_range], inst, scores,
                                             self.class_names, self.learning_ids)]


def bundled_model_path(name: str = "default") -> Path:
    """Path of the bundled model ``name`` (a key of ``BUNDLED_MODELS``); raises NoDefaultModelError
    when it is not installed and ValueError for an unknown name."""
    if name not in BUNDLED_MODELS:
        raise ValueError(f"no bundled model is called {name!r}; known: {', '.join(BUNDLED_MODELS)}")
    path = Path(str(resources.files("scan.models") / BUNDLED_MODELS[name]))
    if not path.is_file():
        raise NoDefaultModelError(
            f"no {name} model is installed ({path} does not exist); pass a model file exported "
            "with scan-export, e.g. Predictor('model.onnx') or scan-infer -m model.onnx")
    return path


def default_model_path() -> Path:
    """Path of the bundled default model; raises NoDefaultModelError when none is installed."""
    return bundled_model_path("default")


def resolve_model_path(model: str | os.PathLike | None) -> Path:
    """The model file ``model`` names: None is the bundled default, a name of ``BUNDLED_MODELS``
    that is not a file in the working folder is that bundled model, anything else a path."""
    if model is None:
        return default_model_path()
    path = Path(model)
    if str(model) in BUNDLED_MODELS and not path.exists():
        return bundled_model_path(str(model))
    return path


def _fill_out_of_range(semantic: np.ndarray, fed_xyz: np.ndarray, prep: Prepared, config: ScanConfig) -> tuple[
        np.ndarray, np.ndarray]:
    """(int64[F'] indices into the fed points, int64[F'] their classes): the finite fed points
    outside the voxel range with an in-range point within ``config.out_of_range_radius`` metres,
    each with the class ``semantic`` (int64[N], of the in-range points) gives the nearest one
    (3-D, ``cleanup.outside_nearest``)."""
    idx, near = outside_nearest(fed_xyz, prep.in_range, prep.points_xyz, np.asarray(config.range_min),
                                np.asarray(config.range_max), config.out_of_range_radius)
    return idx, semantic[near]


def labels_from_outputs(num_points: int, prep: Prepared, outputs: dict[str, np.ndarray],
                        config: ScanConfig, rows: np.ndarray | None = None,
                        fed_xyz: np.ndarray | None = None, *, dataset: str | None = None) -> PanopticResult:
    """Post-process graph outputs of one scan into a ``PanopticResult`` (timings left empty).

    num_points: points in the original scan; prep: its pre-processing; outputs: the graph outputs.
    rows: int64 indices into the original scan of the points that were pre-processed (None: all).
    fed_xyz: float[F, >=3], the points that were pre-processed (F = len(rows), or num_points);
    when given, those outside the voxel range take the class of their nearest in-range point
    when it is within ``config.out_of_range_radius`` metres, with instance 0 and confidence 0
    (the others, and all of them when it is None, keep label 0).
    dataset: whose class ids to write (``ModelMetadata.dataset``); None, for a graph that comes with
    no model file (a torch model), takes the class tables of ``config.num_classes``.
    """
    # Contract v3 graphs give the argmax and its probability; v2 graphs leave them to numpy.
    post = postprocess(prep.points_xyz, outputs["semantic_logits"], outputs["offsets"], outputs["heatmap"],
                       prep.bev_coords[:, 1:], config, semantic_argmax=outputs.get("semantic_argmax"),
                       semantic_probability=outputs.get("semantic_probability"))
    # SemanticKITTI models write raw ids (inverse learning map); nuScenes models their challenge ids.
    dataset = dataset_of(config.num_classes) if dataset is None else dataset
    lut = KITTI_LEARNING_INV_LUT if dataset == "semantickitti" else None
    kept = prep.in_range if rows is None else rows[prep.in_range]
    idx = cls = np.zeros(0, dtype=np.int64)
    if fed_xyz is not None:
        idx, cls = _fill_out_of_range(post.semantic, fed_xyz, prep, config)
        idx = idx if rows is None else rows[idx]
    labels, sem, inst, confidence = scan_outputs(num_points, kept, post.semantic, post.instance, post.confidence, idx,
                                                 cls, lut)
    return PanopticResult(semantic=sem, instance=inst, labels=labels, centroids=post.centroids,
                          centroid_scores=post.scores, confidence=confidence, in_range=kept,
                          in_range_xyz=prep.points_xyz, class_names=output_class_names(dataset),
                          learning_ids=output_learning_ids(dataset))


@dataclass(frozen=True)
class PredictorOptions:
    """The ``Predictor`` keywords a command sets, typed, as one value that also travels to worker
    processes. Each field is the ``Predictor`` argument of the same name (meaning and defaults there)."""

    intensity_scale: float
    intensity: str
    strict_input: bool
    max_voxels: int
    max_points: int
    sensor_height: float | None
    min_instance_points: int | None
    small_instance_points: int | None
    instance_min_score: float | None
    pre_processing: str

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``Predictor``."""
        return dataclasses.asdict(self)


class Predictor:
    """SCAN panoptic segmentation of LiDAR scans with onnxruntime.

    model_path: an ONNX file made by ``scan-export``, or the name of a bundled model
    (``BUNDLED_MODELS``: "default", "geometry"); None means the bundled default model.
    providers: onnxruntime execution providers (default CPU).
    threads: intra-op threads (default: onnxruntime's choice, all cores).
    spin: let idle worker threads spin (onnxruntime's default: fastest on cores of its own); False
    makes them sleep at once, for a stack that shares the cores.
    intensity_scale: factor on every scan's intensity before the checks and the model (e.g.
    1/255 for 0..255 sensors fed to a SemanticKITTI model). intensity: "as-is", or "none" to feed
    the model a constant (``inputs.NONE_INTENSITY``) whatever the scan says.
    strict_input: intensities outside the model's declared range raise ``InputRangeError``, and a
    scan the model cannot see (fewer than ``inputs.MIN_VISIBLE_SHARE`` of its points in range: units,
    NaN intensities, another frame) ``OutOfViewError``, instead of a warning.
    max_voxels / max_points: memory budget per scan (s-voxels / in-range points); a larger scan
    raises ``ScanTooLargeError`` before the graph runs.
    sensor_height (m above the road) or sensor_pose (4x4 vehicle-from-sensor, the vehicle frame
    on the road): where the sensor is, when not where the model expects it (``sensor_frame``);
    points are moved into the model's frame and the result's coordinates back.
    min_instance_points / instance_min_score / small_instance_points: override the model's
    post-processing settings (``ScanConfig``): instances with fewer points, or a lower centroid
    score, are dropped, and so are those under small_instance_points points whose score is below
    the config's ``small_instance_min_score``.
    pre_processing: "auto" (the compiled path where its C extension was built), "numpy" or
    "compiled"; both give the same feeds bit for bit. ``self.pre_processing`` says which one runs.

    The session is created once; ``predictor(points)`` may be called from several threads at once.
    """

    def __init__(self, model_path: str | os.PathLike | None = None, *, providers: list[str] | None = None,
                 threads: int | None = None, spin: bool = True, intensity_scale: float = 1.0,
                 intensity: str = "as-is", strict_input: bool = False, max_voxels: int = DEFAULT_MAX_VOXELS,
                 max_points: int = DEFAULT_MAX_POINTS, sensor_height: float | None = None,
                 sensor_pose: np.ndarray | None = None, min_instance_points: int | None = None,
                 instance_min_score: float | None = None, small_instance_points: int | None = None,
                 pre_processing: str = "auto") -> None:
        path = resolve_model_path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such model file")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if max_voxels < 1 or max_points < 1:
            raise ValueError(f"max_voxels and max_points must be >= 1, got {max_voxels}, {max_points}")
        self.pre_processing = resolve_backend(pre_processing)
        opened = open_model(path, threads=threads, spin=spin, providers=providers)
        self.session = opened.session
        self.metadata: ModelMetadata = opened.metadata
        overrides = {k: v for k, v in (("min_instance_points", min_instance_points),
                                       ("instance_min_score", instance_min_score),
                                       ("small_instance_points", small_instance_points)) if v is not None}
        self.config: ScanConfig = self.metadata.config.replace(**overrides)
        #: Whose class ids the outputs carry ("semantickitti": raw ids; "nuscenes": challenge ids).
        self.dataset: str = self.metadata.dataset
        self.path = path
        self.policy = IntensityPolicy(self.metadata.input, self.config, scale=intensity_scale, mode=intensity,
                                      strict=strict_input)
        self.max_voxels, self.max_points = int(max_voxels), int(max_points)
        self.sensor_frame = SensorFrame.build(self.metadata.input.frame, sensor_height, sensor_pose)
        self._outputs = output_names(self.config, self.metadata.contract_version)
        logger.info("loaded %s (contract v%d, C=%d), %s pre-processing", path, self.metadata.contract_version,
                    self.config.channels, self.pre_processing)

    def run_graph(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run the graph on contract feeds; returns the named outputs."""
        return dict(zip(self._outputs, self.session.run(self._outputs, feeds)))

    def __call__(self, points: np.ndarray, *, name: str = "points") -> PanopticResult:
        """Segment one scan: points float32[N, >=4] (x, y, z metres, intensity in the model's units).

        name: what messages call the scan (a file name). Raises InputRangeError (``strict_input``),
        ScanTooLargeError (over the budget) or GraphRunError (onnxruntime failed), each naming it.
        """
        points = check_points(points, name=name)
        check_points_budget(points.shape[0], name=name, max_points=self.max_points)
        t0 = time.perf_counter()
        points = self.sensor_frame.to_model(points)
        fed, rows, warnings = prepare_points(points, self.policy, name=name)
        ground = self.sensor_frame.check_ground(points[:, :3], name)
        if ground is not None:
            logger.warning("%s", ground)
            warnings = [*warnings, InputWarning(ground, "ground")]
        precheck_budget(fed, self.config, name=name, max_voxels=self.max_voxels)
        prep = preprocess(fed, self.config, backend=self.pre_processing)
        check_budget(prep, name=name, max_voxels=self.max_voxels, max_points=self.max_points)
        unseen = visibility_problem(fed, int(prep.in_range.shape[0]), self.config, name=name)
        if unseen is not None:
            if self.policy.strict:
                raise OutOfViewError(unseen)
            logger.warning("%s", unseen)
            warnings = [*warnings, InputWarning(unseen, "unseen")]
        t1 = time.perf_counter()
        if prep.in_range.shape[0] == 0:
            # Nothing in range: every point is label 0; the graph has nothing to run on.
            outputs = {"semantic_logits": np.zeros((0, self.config.num_classes), np.float32),
                       "offsets": np.zeros((0, 2), np.float32), "heatmap": np.zeros(0, np.float32)}
        else:
            try:
                outputs = self.run_graph(prep.feeds)
            except (*ORT_ERRORS, MemoryError) as e:
                raise graph_error(e, prep, name=name) from e
        t2 = time.perf_counter()
        result = result_to_sensor(labels_from_outputs(points.shape[0], prep, outputs, self.config, rows, fed,
                                                      dataset=self.dataset), self.sensor_frame)
        t3 = time.perf_counter()
        timings = {"preprocess": (t1 - t0) * 1e3, "graph": (t2 - t1) * 1e3, "postprocess": (t3 - t2) * 1e3}
        return dataclasses.replace(result, timings=timings, input_warnings=tuple(warnings))


