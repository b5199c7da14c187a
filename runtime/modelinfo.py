"""A readable account of what a SCAN model file says about itself (``scan-infer --info MODEL``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .config import ScanConfig

__all__ = ["read_model_metadata", "describe_model"]

#: The summary figures of an ``evaluation`` set, as printed (fractions in the file, percent here).
_EVALUATION_COLUMNS = (("pq", "PQ"), ("pq_dagger", "PQ†"), ("sq", "SQ"), ("rq", "RQ"), ("miou", "mIoU"),
                       ("pq_present", "PQ present"), ("miou_present", "mIoU present"))


def read_model_metadata(path: Path) -> tuple[dict[str, Any], list[str], list[str]]:
    """The ``scan_lps`` metadata document of an ONNX model file and its graph's input and output
    names, opened and checked as the Predictor does (ModelContractError naming the file when it is
    not a SCAN model this runtime speaks)."""
    from .session import open_model

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file")
    opened = open_model(path, threads=1, spin=False)
    return (opened.metadata.raw, [i.name for i in opened.session.get_inputs()],
            [o.name for o in opened.session.get_outputs()])


def _block(title: str, value: Any) -> list[str]:
    if isinstance(value, dict):
        return [f"{title}:"] + [f"  {k}: {json.dumps(v)}" for k, v in value.items()]
    return [f"{title}: {json.dumps(value)}"]


def _class_lines(tables: dict[str, Any]) -> list[str]:
    """The classes as ``learning_id/label_id name`` (``1/10 car``): the model's number and the one its
    label files and objects write (SemanticKITTI raw ids; nuScenes challenge ids, the same numbers)."""
    names, dataset = tables.get("names", []), tables.get("dataset", "?")
    # The file's own inverse learning map; a table without one (nuScenes) writes its learning ids.
    to_label = {int(k): v for k, v in tables.get("learning_map_inv", {}).items()}

    def named(ids: list[int]) -> str:
        return ", ".join(f"{i}/{to_label.get(i, i)} {names[i]}" if 0 <= i < len(names) else str(i) for i in ids)

    return [f"classes ({dataset}; learning_id/label_id name): things {named(tables.get('things', []))}",
            f"  stuff {named(tables.get('stuff', []))}"]


def evaluation_lines(evaluation: dict[str, Any]) -> list[str]:
    """The ``evaluation`` section: one line per set (``scan-eval``'s figures in percent, with its note)."""
    lines = ["evaluation (scan-eval, %):"]
    notes = evaluation.get("notes", {}) if isinstance(evaluation.get("notes"), dict) else {}
    for name, figures in evaluation.get("sets", {}).items():
        shown = ", ".join(f"{label} {100 * figures[key]:.1f}" for key, label in _EVALUATION_COLUMNS
                          if isinstance(figures.get(key), (int, float)))
        note = f"  ({notes[name]})" if name in notes else ""
        n = figures.get("num_scans", "?")
        lines.append(f"  {name}: {n} scan{'' if n == 1 else 's'}, min points {figures.get('min_points', '?')}: "
                     f"{shown}{note}")
    if "postprocess" in evaluation:
        lines.append(f"  post-processing of these figures: {json.dumps(evaluation['postprocess'])}")
    return lines


def parity_line(parity: dict[str, Any]) -> str:
    """The ``parity`` section in one line: the worst differences of ``scan-export --verify``."""
    def f(key: str, fmt: str) -> str:
        v = parity.get(key)
        return format(v, fmt) if isinstance(v, (int, float)) else "?"

    return (f"parity (torch vs onnxruntime, {parity.get('scans', '?')} scans): max |Δ| logits "
            f"{f('max_abs_logits', '.2e')}, offsets {f('max_abs_offsets', '.2e')}, heatmap "
            f"{f('max_abs_heatmap', '.2e')}, class probability {f('max_abs_probability', '.2e')}; argmax agreement "
            f"{f('argmax_agreement', '.6f')}, panoptic agreement {f('panoptic_agreement', '.6f')}")


def _provenance_lines(raw: dict[str, Any]) -> list[str]:
    """Training data, parity and evaluation figures, when the file has them (``scan-export
    --training/--verify/--evaluation``), else a line saying they are not in the file."""
    lines: list[str] = []
    if isinstance(raw.get("training"), dict):
        lines += _block("training", raw["training"])
    if isinstance(raw.get("parity"), dict):
        lines.append(parity_line(raw["parity"]))
    if isinstance(raw.get("evaluation"), dict):
        lines += evaluation_lines(raw["evaluation"])
    missing = [k for k in ("training", "parity", "evaluation") if not isinstance(raw.get(k), dict)]
    if missing:
        lines.append(f"not in this file: {', '.join(missing)} (scan-export --training, --verify, --evaluation)")
    return lines


def _intensity_unit(config: dict[str, Any]) -> Any:
    """The config's intensity unit, under its name or its other spelling (``ScanConfig.from_dict``)."""
    return config.get("intensity_unit", config.get("intensity_scale", 1.0))


def describe_model(path: Path | None) -> str:
    """Several lines: file, size, contract, package and torch versions, config, classes (things and
    stuff, by learning and label id), post-processing, input expectations (SemanticKITTI reflectance in
    [0, 1] when the file has no ``input`` section), and training data, parity and evaluation figures
    when present."""
    from .predictor import default_model_path

    path = default_model_path() if path is None else path
    raw, inputs, outputs = read_model_metadata(path)
    lines = [f"model: {path} ({path.stat().st_size / 1e6:.1f} MB)",
             f"graph contract: v{raw.get('contract_version')}, opset {raw.get('onnx_opset', '?')}, "
             f"{len(inputs)} inputs, outputs {', '.join(outputs)}"]
    pkg = raw.get("package", {})
    lines.append(f"exported by: {pkg.get('name', '?')} {pkg.get('version', '?')}, torch {raw.get('torch_version', '?')}"
                 + (f"; checkpoint sha256 {raw['checkpoint_sha256']}" if raw.get("checkpoint_sha256") else
                    "; no checkpoint (random initialisation)"))
    lines += _block("config", raw.get("config", {}))
    lines += _class_lines(raw.get("class_tables", {}))
    config = raw.get("config", {})
    lines.append(f"post-processing: top_k {config.get('top_k')}, score_threshold {config.get('score_threshold')}, "
                 f"nms_kernel {config.get('nms_kernel')}")
    try:
        filled = ScanConfig.from_dict(config)  # fields the file lacks get the defaults, as the Predictor's do
    except (TypeError, ValueError):
        filled = None
    if filled is not None:
        lines.append(f"  instances: min_instance_points {filled.min_instance_points}, instance_min_score "
                     f"{filled.instance_min_score}, under {filled.small_instance_points} points score "
                     f"{filled.small_instance_min_score}, instance_join_radius {filled.instance_join_radius} m; "
                     f"out_of_range_radius {filled.out_of_range_radius} m")
    if "input" not in raw:
        lines.append("input: (no input section) x, y, z in metres, intensity as SemanticKITTI reflectance in [0, 1]"
                     f", in the unit of config intensity_unit {_intensity_unit(raw.get('config', {}))}")
    if "input" in raw:
        lines += _block("input", raw["input"])
    lines += _provenance_lines(raw)
    from .cleanup import describe_searches
    from .preprocess import describe_backend

    lines += [describe_backend(), describe_searches()]
    return "\n".join(lines)
