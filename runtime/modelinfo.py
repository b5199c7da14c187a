"""A readable account of what a SCAN model file says about itself (``scan-infer --info MODEL``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .config import ScanConfig

__all__ = ["read_model_metadata", "describe_model"]

# Metadata sections printed as they are when present (written by newer exporters or model builds).
_OPTIONAL_SECTIONS = (("input", "input"), ("training", "training data"), ("train", "training data"),
                      ("training_data", "training data"), ("parity", "parity (torch vs onnxruntime)"),
                      ("evaluation", "evaluation"))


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


def describe_model(path: Path | None) -> str:
    """Several lines: file, size, contract, package and torch versions, config, classes (things and
    stuff), post-processing, input expectations (SemanticKITTI reflectance in [0, 1] when the file
    has no ``input`` section), and training data, parity and evaluation figures when present."""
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
    tables = raw.get("class_tables", {})
    names = tables.get("names", [])

    def named(ids: list[int]) -> str:
        return ", ".join(f"{i} {names[i]}" if 0 <= i < len(names) else str(i) for i in ids)

    lines.append(f"classes ({tables.get('dataset', '?')}, learning ids): things {named(tables.get('things', []))}")
    lines.append(f"  stuff {named(tables.get('stuff', []))}")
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
                     f", scaled by config intensity_scale {raw.get('config', {}).get('intensity_scale', 1.0)}")
    for key, title in _OPTIONAL_SECTIONS:
        if key in raw:
            lines += _block(title, raw[key])
    from .preprocess import describe_backend

    lines.append(describe_backend())
    return "\n".join(lines)
