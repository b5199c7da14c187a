"""The bundled default model: present, speaks the contract, segments a scan, agrees with its card."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scan.runtime.labels import KITTI_LEARNING_MAP_INV
from scan.runtime.predictor import DEFAULT_MODEL_NAME, Predictor, default_model_path

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_default_model_is_installed_and_loads() -> None:
    path = default_model_path()
    assert path.name == DEFAULT_MODEL_NAME and path.is_file()
    predictor = Predictor()
    assert predictor.path == path
    meta = predictor.metadata.raw
    assert meta["checkpoint_sha256"] and len(meta["checkpoint_sha256"]) == 64  # a trained checkpoint
    assert predictor.config.num_classes == 19


def test_default_model_segments_a_synthetic_scan() -> None:
    """A trained model finds things: instances form and cars get the car class."""
    from scan.synth import generate_scan

    scan = generate_scan(seed=4242)
    result = Predictor(threads=2)(scan.points)
    assert result.labels.shape == (scan.points.shape[0],)
    assert set(np.unique(result.semantic)) <= set(KITTI_LEARNING_MAP_INV.values())
    assert len(result.centroids) > 0 and result.instance.max() > 0
    gt_sem = scan.labels & 0xFFFF
    road = gt_sem == 40
    # A trained model gets the largest class mostly right (a random one predicts one class everywhere).
    assert np.mean(result.semantic[road] == 40) > 0.5


#: Row label in the model card's results table -> key of the evaluation JSON beside the model.
CARD_ROWS = {
    "held-out synthetic": "synthetic_heldout",
    "real SemanticKITTI sample": "real_sample",
    "KITTI-360 sample": "kitti360_sample",
}
#: Column of the results table -> field of a ``scan-eval --json`` result (fractions; the card shows %).
CARD_COLUMNS = ("pq", "pq_dagger", "miou", "pq_present", "miou_present")


def _card_results(card: str) -> dict[str, list[str]]:
    rows = {}
    for line in card.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] in CARD_ROWS:
            rows[cells[0]] = cells[2:2 + len(CARD_COLUMNS)]
    return rows


def test_model_card_figures_are_those_of_the_evaluation_json() -> None:
    """Every figure of the card's results table is the rounded value of models/scan_default_eval.json
    (the scan-eval output the card was written from), and the JSON belongs to the shipped weights."""
    import hashlib
    import json

    card = (MODELS / "MODEL_CARD.md").read_text()
    for needed in ("PQ", "PQ†", "mIoU", "Parity", "scan-train", "synthetic", "not for"):
        assert needed in card, needed
    ev = json.loads((MODELS / "scan_default_eval.json").read_text())
    assert ev["weights_sha256"] == hashlib.sha256((MODELS / "scan_default.pt").read_bytes()).hexdigest()
    rows = _card_results(card)
    assert set(rows) == set(CARD_ROWS), rows
    for label, key in CARD_ROWS.items():
        result = ev[key]
        for col, cell in zip(CARD_COLUMNS, rows[label]):
            if cell in ("–", "-"):
                assert key == "kitti360_sample" and col.startswith("pq"), (label, col)
                continue
            assert cell == f"{100 * result[col]:.1f}", (label, col, cell, result[col])
    assert ev["synthetic_heldout"]["num_scans"] == 40


def test_default_model_parity_with_its_torch_weights() -> None:
    """The shipped ONNX graph equals the shipped torch weights it was exported from."""
    import hashlib

    import pytest

    pytest.importorskip("torch")
    from scan.export.onnx_export import load_checkpoint, verify_parity
    from scan.synth import generate_scan

    weights = MODELS / "scan_default.pt"
    model, sha = load_checkpoint(weights)
    predictor = Predictor()
    assert predictor.metadata.raw["checkpoint_sha256"] == sha == hashlib.sha256(weights.read_bytes()).hexdigest()
    scans = [generate_scan(seed=s).points[::2] for s in (7001, 7002, 7003)]
    from helpers import REAL_SCAN as real

    if real.is_file():
        from scan.runtime.io import read_bin

        scans.append(read_bin(real))
    report = verify_parity(model, predictor.path, scans)
    assert report.ok, report.describe()
