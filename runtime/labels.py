"""Class tables of SemanticKITTI and nuScenes panoptic, written once.

Conventions (docs/design.md, "Labels"):

* A SemanticKITTI ``.label`` word is ``uint32``: raw semantic id in the low 16 bits, instance id in
  the high 16 bits.
* "Learning ids" are the 19 training classes 1..19 with 0 = ignored. The network predicts 19 logits,
  logit ``k`` standing for learning id ``k + 1``.
"""

from __future__ import annotations

import numpy as np

#: The 19 SemanticKITTI training classes, learning ids 1..19 in order; index 0 is "unlabeled".
KITTI_CLASS_NAMES: tuple[str, ...] = (
    "unlabeled",
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist",
    "road", "parking", "sidewalk", "other-ground", "building", "fence", "vegetation", "trunk",
    "terrain", "pole", "traffic-sign",
)
NUM_KITTI_CLASSES = 19
#: Learning ids 1..8 are things, 9..19 stuff.
KITTI_THING_IDS: tuple[int, ...] = tuple(range(1, 9))
KITTI_STUFF_IDS: tuple[int, ...] = tuple(range(9, 20))

#: Raw SemanticKITTI id → learning id (semantic-kitti.yaml ``learning_map``).
KITTI_LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9,
    44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19,
    99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}
#: Learning id → raw id (``learning_map_inv``): the id written into predicted ``.label`` files.
KITTI_LEARNING_MAP_INV: dict[int, int] = {
    0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 31, 8: 32, 9: 40, 10: 44, 11: 48, 12: 49,
    13: 50, 14: 51, 15: 70, 16: 71, 17: 72, 18: 80, 19: 81,
}
#: SemanticKITTI splits by sequence.
KITTI_SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "valid": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}

#: nuScenes panoptic challenge classes 0..16 (0 = ignored).
NUSCENES_CLASS_NAMES: tuple[str, ...] = (
    "ignore", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle",
    "pedestrian", "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat",
    "sidewalk", "terrain", "manmade", "vegetation",
)
NUSCENES_THING_IDS: tuple[int, ...] = tuple(range(1, 11))
NUSCENES_STUFF_IDS: tuple[int, ...] = tuple(range(11, 17))
#: nuScenes general (32-class) index → challenge id 1..16; every other index maps to 0.
NUSCENES_GENERAL_TO_CHALLENGE: dict[int, int] = {
    9: 1, 14: 2, 15: 3, 16: 3, 17: 4, 18: 5, 21: 6, 2: 7, 3: 7, 4: 7, 6: 7, 12: 8, 22: 9, 23: 10,
    24: 11, 25: 12, 26: 13, 27: 14, 28: 15, 30: 16,
}


#: Raw id → name, for every raw id a label file may hold (object lists, picture legends).
KITTI_RAW_NAMES: dict[int, str] = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
    16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
    32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
    50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
    71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
    252: "moving-car", 253: "moving-bicyclist", 254: "moving-person", 255: "moving-motorcyclist",
    256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck", 259: "moving-other-vehicle",
}

def _lut(mapping: dict[int, int], size: int) -> np.ndarray:
    lut = np.zeros(size, dtype=np.int64)
    for k, v in mapping.items():
        lut[k] = v
    return lut


#: Look-up tables (index with a raw id; ids outside the table map to 0 through ``map_raw_to_learning``).
KITTI_LEARNING_LUT: np.ndarray = _lut(KITTI_LEARNING_MAP, 260)
KITTI_LEARNING_INV_LUT: np.ndarray = _lut(KITTI_LEARNING_MAP_INV, 20)
NUSCENES_LUT: np.ndarray = _lut(NUSCENES_GENERAL_TO_CHALLENGE, 32)


def _look_up(lut: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """int64 ``lut[ids]`` (same shape as ``ids``), 0 for ids outside the table."""
    ids = np.asarray(ids).astype(np.int64)
    out = np.zeros(ids.shape, dtype=np.int64)
    ok = (ids >= 0) & (ids < lut.shape[0])
    out[ok] = lut[ids[ok]]
    return out


def map_raw_to_learning(raw: np.ndarray) -> np.ndarray:
    """Map raw SemanticKITTI semantic ids to learning ids.

    raw: integer array of any shape (raw ids, e.g. ``label & 0xFFFF``).
    Returns int64 of the same shape in 0..19; ids unknown to the learning map become 0 (ignored).
    """
    return _look_up(KITTI_LEARNING_LUT, raw)


def map_learning_to_raw(learning: np.ndarray) -> np.ndarray:
    """Map learning ids 0..19 back to raw SemanticKITTI ids (int64, same shape)."""
    learning = np.asarray(learning).astype(np.int64, copy=False)
    if learning.size and (learning.min() < 0 or learning.max() > NUM_KITTI_CLASSES):
        raise ValueError(f"learning ids must lie in 0..{NUM_KITTI_CLASSES}")
    return np.take(KITTI_LEARNING_INV_LUT, learning)


def map_nuscenes_general(general: np.ndarray) -> np.ndarray:
    """Map nuScenes general class indices (0..31) to challenge ids 0..16 (int64)."""
    return _look_up(NUSCENES_LUT, general)


#: The datasets a model can be trained on, by the number of classes its network predicts.
DATASET_CLASSES: dict[str, int] = {"semantickitti": NUM_KITTI_CLASSES, "nuscenes": len(NUSCENES_CLASS_NAMES) - 1}


def dataset_of(num_classes: int) -> str:
    """The dataset whose class tables have ``num_classes`` training classes (the one place that maps them).

    For a model file, read ``class_tables["dataset"]`` from its metadata instead.
    """
    for name, n in DATASET_CLASSES.items():
        if n == num_classes:
            return name
    raise ValueError(f"no class tables for {num_classes} classes (SemanticKITTI 19, nuScenes 16)")


def label_ids_of(num_classes: int) -> tuple[int, ...]:
    """The label id (what label files and outputs write) of each learning id 0..num_classes:
    SemanticKITTI's inverse learning map (1 car → 10), nuScenes challenge ids unchanged."""
    if dataset_of(num_classes) == "semantickitti":
        return tuple(KITTI_LEARNING_MAP_INV[i] for i in range(num_classes + 1))
    return tuple(range(num_classes + 1))


def class_fields(dataset: str) -> dict[str, object]:
    """The ``ScanConfig`` fields of a model trained on ``dataset`` ("semantickitti" or "nuscenes"):
    ``num_classes`` and ``thing_classes``, from the tables above."""
    things = {"semantickitti": KITTI_THING_IDS, "nuscenes": NUSCENES_THING_IDS}
    if dataset not in things:
        raise ValueError(f"no class tables for dataset {dataset!r} (semantickitti, nuscenes)")
    return {"num_classes": DATASET_CLASSES[dataset], "thing_classes": things[dataset]}


def class_tables(num_classes: int = NUM_KITTI_CLASSES) -> dict[str, object]:
    """The class tables as plain JSON-able data (written into an exported model's metadata).

    19 classes: SemanticKITTI (outputs are written as raw ids through the inverse learning map);
    16 classes: the nuScenes panoptic challenge (outputs are the challenge ids themselves).
    """
    if dataset_of(num_classes) == "nuscenes":
        return {
            "dataset": "nuscenes",
            "names": list(NUSCENES_CLASS_NAMES),
            "things": list(NUSCENES_THING_IDS),
            "stuff": list(NUSCENES_STUFF_IDS),
            "general_to_challenge": {str(k): v for k, v in NUSCENES_GENERAL_TO_CHALLENGE.items()},
        }
    return {
        "dataset": "semantickitti",
        "names": list(KITTI_CLASS_NAMES),
        "things": list(KITTI_THING_IDS),
        "stuff": list(KITTI_STUFF_IDS),
        "learning_map": {str(k): v for k, v in KITTI_LEARNING_MAP.items()},
        "learning_map_inv": {str(k): v for k, v in KITTI_LEARNING_MAP_INV.items()},
    }
