"""The model file's account of its training data, parity and evaluation (``scan-infer --info``).

``scan-export`` embeds three optional sections beside the contract's metadata:

* ``training``: the training data and procedure, a JSON object given with ``--training FILE``
  (``data`` at least: what the model was trained on, in words);
* ``parity``: the torch vs onnxruntime differences ``--verify`` measured, with their tolerances;
* ``evaluation``: the summary figures of the ``scan-eval`` results in ``--evaluation FILE`` (an
  object of set name → ``scan-eval -o`` result, as ``models/scan_default_eval.json``), checked to
  belong to the exported weights.

``embed_metadata`` rewrites only the metadata entry of an existing file: the graph and its weights
are those of the file, byte for byte (checked on the written file before it replaces the old one).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import onnx

from scan.runtime.config import ScanConfig
from scan.runtime.io import atomic_write
from scan.runtime.metadata import METADATA_KEY

from .onnx_export import (MIN_ARGMAX_AGREEMENT, MIN_PANOPTIC_AGREEMENT, TOL_HEATMAP, TOL_LOGITS, TOL_OFFSETS,
                          TOL_PROBABILITY, ParityReport)

__all__ = ["EVALUATION_FIELDS", "evaluation_section", "parity_section", "training_section", "embed_metadata",
           "read_json_object"]

#: The figures an embedded evaluation keeps of each ``scan-eval`` result (PQ and IoU as fractions).
EVALUATION_FIELDS = ("num_scans", "min_points", "pq", "pq_dagger", "sq", "rq", "miou", "pq_present", "miou_present")
#: Entries of an evaluation file carried over beside its results, when present.
_EVALUATION_EXTRAS = ("machine", "commands", "postprocess", "notes")


def read_json_object(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A JSON file holding one object; ValueError naming the file otherwise."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    except ValueError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(doc).__name__}")
    return doc


def evaluation_section(doc: dict[str, Any], source: str, checkpoint_sha256: str | None) -> dict[str, Any]:
    """The ``evaluation`` section of an evaluation file ``doc`` (named ``source`` in errors).

    Every entry that is a ``scan-eval`` result (it has ``num_scans`` and ``per_class``) becomes a set
    of ``EVALUATION_FIELDS``, or of the fields ``figures[set]`` lists (those that mean something for
    that data); an entry grouping such results (``{"synthetic_heldout": {"VLP-16": result, ...}}``,
    one per sensor) gives one set per result, named ``group/name``. A file naming other weights
    (``weights_sha256``) is refused.
    """
    named = doc.get("weights_sha256")
    if named is not None and named != checkpoint_sha256:
        raise ValueError(f"{source}: its figures are of the weights with SHA-256 {named}, but the model's "
                         f"checkpoint has {checkpoint_sha256}")
    chosen = doc.get("figures", {})
    if not isinstance(chosen, dict) or not all(isinstance(v, list) and set(v) <= set(EVALUATION_FIELDS)
                                               for v in chosen.values()):
        raise ValueError(f"{source}: 'figures' must map a set name to a list of {', '.join(EVALUATION_FIELDS)}")
    sets = {name: {f: result[f] for f in chosen.get(name, EVALUATION_FIELDS) if f in result}
            for name, result in _results(doc)}
    if not sets:
        raise ValueError(f"{source}: holds no scan-eval result (an object of set name → scan-eval -o result)")
    return {"sets": sets, **{k: doc[k] for k in _EVALUATION_EXTRAS if k in doc}}


def _is_result(entry: Any) -> bool:
    return isinstance(entry, dict) and "num_scans" in entry and "per_class" in entry


def _results(doc: dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
    """(set name, scan-eval result) of the entries of ``doc`` that are results, or groups of them."""
    out = []
    for name, entry in doc.items():
        if _is_result(entry):
            out.append((name, entry))
        elif isinstance(entry, dict) and entry and all(_is_result(v) for v in entry.values()):
            out += [(f"{name}/{sub}", result) for sub, result in entry.items()]
    return out


def training_section(doc: dict[str, Any], source: str) -> dict[str, Any]:
    """The ``training`` section: the object of ``--training FILE``, which must say its ``data``."""
    if not isinstance(doc.get("data"), str) or not doc["data"].strip():
        raise ValueError(f"{source}: needs a 'data' entry saying, in words, what the model was trained on")
    return dict(doc)


def parity_section(report: ParityReport) -> dict[str, Any]:
    """The ``parity`` section: the worst differences of ``scan-export --verify`` and their bounds."""
    return {**dataclasses.asdict(report),
            "tolerances": {"max_abs_logits": TOL_LOGITS, "max_abs_offsets": TOL_OFFSETS,
                           "max_abs_heatmap": TOL_HEATMAP, "max_abs_probability": TOL_PROBABILITY,
                           "argmax_agreement": MIN_ARGMAX_AGREEMENT, "panoptic_agreement": MIN_PANOPTIC_AGREEMENT}}


def _metadata_entry(proto: onnx.ModelProto, source: Path) -> onnx.StringStringEntryProto:
    entries = [e for e in proto.metadata_props if e.key == METADATA_KEY]
    if len(entries) != 1:
        raise ValueError(f"{source}: not a SCAN model file ({len(entries)} '{METADATA_KEY}' metadata entries)")
    return entries[0]


def embed_metadata(path: str | os.PathLike[str], sections: dict[str, Any]) -> dict[str, Any]:
    """Add or replace top-level ``sections`` of the metadata of the model file at ``path``, in place
    (atomically), and write its config under its current field names. Returns the new metadata.

    The graph (nodes and weights) is left as it is: the written file's graph is compared with the
    old one's, byte for byte, before it replaces the old file. ValueError naming the file when it
    is not a SCAN model.
    """
    path = Path(path)
    try:
        proto = onnx.load(str(path))
    except Exception as e:  # noqa: BLE001 - onnx raises protobuf's DecodeError, OSError and others
        raise ValueError(f"{path}: cannot load as ONNX ({e})") from None
    entry = _metadata_entry(proto, path)
    meta = json.loads(entry.value)
    meta["config"] = ScanConfig.from_dict(meta["config"]).to_dict()
    meta.update(sections)
    graph = proto.graph.SerializeToString()
    entry.value = json.dumps(meta, sort_keys=True)

    def write(tmp: Path) -> None:
        onnx.save_model(proto, str(tmp), save_as_external_data=False)
        if onnx.load(str(tmp)).graph.SerializeToString() != graph:
            raise RuntimeError(f"{path}: rewriting the metadata changed the graph; the file is left as it was")

    atomic_write(path, write)
    return meta
