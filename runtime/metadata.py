"""The metadata an exported SCAN model carries, and its validation (numpy + onnxruntime side).

The exporter writes one JSON document under the ``metadata_props`` key ``METADATA_KEY``; the
``Predictor`` reads it back with onnxruntime, rebuilds the ``ScanConfig`` from it and refuses a
model whose contract it does not speak.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from .config import ScanConfig
from .contract import CONTRACT_VERSION, SUPPORTED_CONTRACT_VERSIONS, input_names, output_names
from .labels import DATASET_CLASSES, dataset_of

METADATA_KEY = "scan_lps"
#: Class counts the runtime has tables for (SemanticKITTI 19, nuScenes challenge 16).
SUPPORTED_NUM_CLASSES = frozenset(DATASET_CLASSES.values())


class ModelFileError(ValueError):
    """A model file this runtime cannot use; the message names the file. Catch this for both kinds below."""


class ModelContractError(ModelFileError):
    """An ONNX file that is not a SCAN model this runtime can run; the message says what differs."""


class ModelLoadError(ModelFileError):
    """A file onnxruntime cannot load at all (not ONNX, truncated, an operator it lacks); the message
    names the file and gives onnxruntime's own."""


#: Mounting height of the sensor above the ground in the training data, metres (SemanticKITTI's
#: HDL-64E; nuScenes' roof lidar sits at about 1.84 m).
KITTI_MOUNTING_HEIGHT_M = 1.73
NUSCENES_MOUNTING_HEIGHT_M = 1.84


@dataclass(frozen=True)
class InputSpec:
    """What a model expects of its input points (the metadata's ``input`` section).

    intensity: "reflectance" (SemanticKITTI, [0, 1]), "nuscenes" (0..255), "scaled" (another
    range) or "none" (an intensity-free model: any intensity is ignored).
    intensity_range: (lo, hi) of the raw values the model was trained on, before the config's
    ``intensity_unit``; None for "none".
    meaning: one line for people. frame: the sensor frame (origin, axes, mounting height).
    point_layout: the columns of a point, in order.
    """

    intensity: str
    intensity_range: tuple[float, float] | None
    meaning: str
    frame: dict[str, Any] = field(default_factory=dict)
    point_layout: tuple[str, ...] = ("x", "y", "z", "intensity")


def input_section(config: ScanConfig) -> dict[str, Any]:
    """The ``input`` section the exporter writes for a model of ``config`` (JSON-able dict)."""
    scale = config.intensity_unit
    if not config.use_intensity:
        kind, rng, meaning = "none", None, "ignored: the model was trained with a constant intensity"
    elif math.isclose(scale, 1.0):
        kind, rng, meaning = "reflectance", [0.0, 1.0], "SemanticKITTI reflectance (remission)"
    elif math.isclose(scale, 1 / 255):
        kind, rng, meaning = "nuscenes", [0.0, 255.0], "nuScenes intensity (whole numbers)"
    else:
        kind, rng, meaning = "scaled", [0.0, 1.0 / scale], "raw intensity"
    height = NUSCENES_MOUNTING_HEIGHT_M if kind == "nuscenes" else KITTI_MOUNTING_HEIGHT_M
    return {
        "intensity": kind,
        "intensity_range": rng,
        "intensity_meaning": meaning,
        "frame": {"origin": "sensor", "x": "forward", "y": "left", "z": "up", "units": "m",
                  "mounting_height_m": height},
        "point_layout": ["x", "y", "z", "intensity"],
    }


#: What a file without an ``input`` section (exported before it existed) means: SemanticKITTI.
LEGACY_INPUT = InputSpec(intensity="reflectance", intensity_range=(0.0, 1.0),
                         meaning="SemanticKITTI reflectance (assumed: the model file has no 'input' section)",
                         frame={"origin": "sensor", "z": "up", "mounting_height_m": KITTI_MOUNTING_HEIGHT_M})


@dataclass(frozen=True)
class ModelMetadata:
    """What a model file says about itself."""

    contract_version: int
    config: ScanConfig
    raw: dict[str, Any]
    input: InputSpec = LEGACY_INPUT

    @property
    def dataset(self) -> str:
        """The dataset whose class ids the model writes ("semantickitti" or "nuscenes"): its class
        tables' ``dataset``, checked against the class count when the file was opened. A file
        without class tables says nothing more than its class count, so that decides."""
        tables = self.raw.get("class_tables", {})
        return tables["dataset"] if "dataset" in tables else dataset_of(self.config.num_classes)

    @property
    def class_names(self) -> list[str]:
        """Class names by learning id (index 0 = unlabeled)."""
        return list(self.raw.get("class_tables", {}).get("names", []))


#: Largest metadata text accepted, characters (a real one is about 5 kB).
MAX_METADATA_CHARS = 1 << 20


def _fail(source: str, where: str, what: str) -> ModelContractError:
    return ModelContractError(f"{source}: metadata field '{where}': {what}")


def _load_json(text: str | None, source: str) -> dict[str, Any]:
    if text is None:
        raise ModelContractError(f"{source}: not a SCAN model: no '{METADATA_KEY}' entry in its metadata")
    if len(text) > MAX_METADATA_CHARS:
        raise ModelContractError(f"{source}: metadata '{METADATA_KEY}' is {len(text):,} characters, more than the "
                                 f"{MAX_METADATA_CHARS:,} a SCAN model's metadata can need; not reading it")
    try:
        raw = json.loads(text)
    except (ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError; deep nesting recurses
        what = "nested too deeply" if isinstance(e, RecursionError) else str(e)
        raise ModelContractError(f"{source}: metadata '{METADATA_KEY}' is not valid JSON ({what})") from None
    if not isinstance(raw, dict):
        raise ModelContractError(f"{source}: metadata '{METADATA_KEY}' is not a JSON object")
    return raw


def _parse_config(raw: dict[str, Any], source: str) -> ScanConfig:
    cfg = raw.get("config")
    if not isinstance(cfg, dict):
        raise _fail(source, "config", f"expected an object of model settings, got {type(cfg).__name__}")
    try:
        return ScanConfig.from_dict(cfg)
    except (TypeError, ValueError) as e:
        raise _fail(source, "config", str(e)) from None


def _check_postprocess(raw: dict[str, Any], config: ScanConfig, source: str) -> None:
    post = raw.get("postprocess", {})
    if not isinstance(post, dict):
        raise _fail(source, "postprocess", f"expected an object, got {type(post).__name__}")
    for key in ("top_k", "score_threshold", "nms_kernel"):
        if key in post and post[key] != getattr(config, key):
            raise _fail(source, f"postprocess.{key}",
                        f"{post[key]!r} differs from config.{key} {getattr(config, key)!r}")


def _check_class_tables(raw: dict[str, Any], config: ScanConfig, source: str) -> None:
    """Class tables, when present, name classes 0..num_classes and agree with config.thing_classes."""
    if "class_tables" not in raw:
        return
    tables = raw["class_tables"]
    if not isinstance(tables, dict):
        raise _fail(source, "class_tables", f"expected an object, got {type(tables).__name__}")
    names = tables.get("names")
    if (not isinstance(names, list) or not all(isinstance(n, str) for n in names)
            or len(names) != config.num_classes + 1):
        got = len(names) if isinstance(names, list) else type(names).__name__
        raise _fail(source, "class_tables.names", f"expected {config.num_classes + 1} names (learning ids "
                                                  f"0..{config.num_classes}), got {got}")
    things, stuff = tables.get("things"), tables.get("stuff")
    for key, ids in (("things", things), ("stuff", stuff)):
        if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise _fail(source, f"class_tables.{key}", f"expected a list of learning ids, got {ids!r:.80}")
    if sorted(things) != sorted(config.thing_classes):
        raise _fail(source, "class_tables.things", f"{things} differs from config.thing_classes "
                                                   f"{list(config.thing_classes)}")
    if sorted(things + stuff) != list(range(1, config.num_classes + 1)):
        raise _fail(source, "class_tables.stuff", f"things and stuff must split 1..{config.num_classes} exactly")
    dataset = tables.get("dataset")
    if "dataset" in tables and (not isinstance(dataset, str) or DATASET_CLASSES.get(dataset) != config.num_classes):
        known = ", ".join(f"{k} ({n} classes)" for k, n in DATASET_CLASSES.items())
        raise _fail(source, "class_tables.dataset", f"{dataset!r:.40} with config.num_classes={config.num_classes}; "
                                                    f"this runtime knows {known}")


def _parse_input(raw: dict[str, Any], config: ScanConfig, source: str) -> InputSpec:
    """The ``input`` section; absent (files exported before it existed) means SemanticKITTI."""
    if "input" not in raw:
        return LEGACY_INPUT
    sec = raw["input"]
    if not isinstance(sec, dict):
        raise _fail(source, "input", f"expected an object, got {type(sec).__name__}")
    kind = sec.get("intensity")
    if kind not in ("reflectance", "nuscenes", "scaled", "none"):
        raise _fail(source, "input.intensity", f"{kind!r:.40}, expected reflectance, nuscenes, scaled or none")
    rng = sec.get("intensity_range")
    if kind == "none":
        rng_t = None
    else:
        if (not isinstance(rng, list) or len(rng) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in rng)
                or rng[1] <= rng[0]):
            raise _fail(source, "input.intensity_range", f"expected [lo, hi] finite with hi > lo, got {rng!r:.60}")
        rng_t = (float(rng[0]), float(rng[1]))
    if kind == "none" and config.use_intensity:
        raise _fail(source, "input.intensity", "'none' but config.use_intensity is true")
    frame = sec.get("frame", {})
    layout = sec.get("point_layout", ["x", "y", "z", "intensity"])
    if not isinstance(frame, dict):
        raise _fail(source, "input.frame", f"expected an object, got {type(frame).__name__}")
    if not isinstance(layout, list) or not all(isinstance(c, str) for c in layout):
        raise _fail(source, "input.point_layout", f"expected a list of column names, got {layout!r:.60}")
    meaning = sec.get("intensity_meaning", kind)
    return InputSpec(intensity=kind, intensity_range=rng_t, meaning=str(meaning)[:200], frame=frame,
                     point_layout=tuple(layout))


def parse_metadata(text: str | None, *, source: str) -> ModelMetadata:
    """Parse and validate the JSON metadata of a model file named ``source`` (for messages).

    Every field the runtime uses is checked here, so a bad file fails when it is opened, with a
    ModelContractError naming the field, and never later as the fault of a scan.
    """
    raw = _load_json(text, source)
    version = raw.get("contract_version")
    if isinstance(version, bool) or version not in SUPPORTED_CONTRACT_VERSIONS:
        speaks = " and ".join(str(v) for v in SUPPORTED_CONTRACT_VERSIONS)
        raise ModelContractError(
            f"{source}: graph contract version {version!r:.40}, but this runtime speaks version "
            f"{speaks}; re-export the model with this package's scan-export (version {CONTRACT_VERSION})")
    config = _parse_config(raw, source)
    _check_postprocess(raw, config, source)
    _check_class_tables(raw, config, source)
    if config.num_classes not in SUPPORTED_NUM_CLASSES:
        raise _fail(source, "config.num_classes", f"{config.num_classes}; this runtime has class tables for "
                                                  f"{sorted(SUPPORTED_NUM_CLASSES)} (SemanticKITTI, nuScenes)")
    return ModelMetadata(contract_version=version, config=config, raw=raw, input=_parse_input(raw, config, source))


def check_channels(shapes: dict[str, tuple[int, ...]], config: ScanConfig, *, source: str) -> None:
    """ModelContractError when the graph's input layer disagrees with ``config.channels``.

    shapes: initializer name → dims (``onnx_weights.initializer_shapes``). The first layer lifts the
    ``point_in_features`` inputs to ``channels``, so a 2-D weight with one of those sizes must have
    the other; a graph with no such weight is not judged.
    """
    lifts = [(n, d) for n, d in shapes.items() if len(d) == 2 and config.point_in_features in d]
    if lifts and not any(config.channels in d for _, d in lifts):
        name, dims = lifts[0]
        raise _fail(source, "config.channels", f"{config.channels}, but the graph's input layer {name} has shape "
                                               f"{list(dims)} (its channels differ from the metadata's)")


def check_graph_shapes(outputs: list[tuple[str, list[Any]]], config: ScanConfig, *, source: str) -> None:
    """ModelContractError when a graph output's fixed sizes disagree with the metadata.

    outputs: (name, shape) as onnxruntime reports them (a str or None is a dynamic size).
    """
    want = {"semantic_logits": [None, config.num_classes], "offsets": [None, 2], "heatmap": [None],
            "semantic_argmax": [None], "semantic_probability": [None]}
    for name, shape in outputs:
        if name not in want:
            continue
        if shape is None or len(shape) != len(want[name]) or any(
                isinstance(g, int) and w is not None and g != w for g, w in zip(shape, want[name])):
            raise ModelContractError(f"{source}: graph output {name} has shape {shape}, the metadata "
                                     f"(config.num_classes={config.num_classes}) says {want[name]}")


def check_graph_io(got_inputs: list[str], got_outputs: list[str], config: ScanConfig, *, source: str,
                   version: int = CONTRACT_VERSION) -> None:
    """Raise ModelContractError when a graph's input/output names differ from those of contract
    ``version`` (the inputs are the same in every supported version)."""
    want_in, want_out = input_names(config), output_names(config, version)
    if got_inputs != want_in:
        missing = [n for n in want_in if n not in got_inputs]
        extra = [n for n in got_inputs if n not in want_in]
        raise ModelContractError(
            f"{source}: graph inputs differ from contract v{version}: missing {missing[:5]}"
            f"{'…' if len(missing) > 5 else ''}, unexpected {extra[:5]}{'…' if len(extra) > 5 else ''}"
            + ("" if missing or extra else ", same names in another order"))
    if got_outputs[: len(want_out)] != want_out:
        raise ModelContractError(f"{source}: graph outputs {got_outputs}, contract v{version} wants {want_out}")
