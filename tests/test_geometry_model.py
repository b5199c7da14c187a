"""Bundled models by name (``Predictor("geometry")``, ``scan-infer -m geometry``) and the geometry
model: x, y, z only, so its labels do not depend on the intensity column."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from click.testing import CliRunner

from scan.runtime import predictor as predictor_module
from scan.runtime.cli import main as infer_main
from scan.runtime.metadata import ModelLoadError
from scan.runtime.predictor import BUNDLED_MODELS, NoDefaultModelError, Predictor

MODELS = Path(__file__).resolve().parents[1] / "models"
GEOMETRY = MODELS / BUNDLED_MODELS["geometry"]


@pytest.fixture(scope="module")
def no_intensity_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-initialised ``ScanConfig.small()`` model with use_intensity=False, exported once."""
    import torch

    from scan.export.onnx_export import export_onnx
    from scan.model import ScanModel
    from scan.runtime.config import ScanConfig

    torch.manual_seed(3)
    model = ScanModel(ScanConfig.small().replace(use_intensity=False)).eval()
    return export_onnx(model, tmp_path_factory.mktemp("geometry") / "geometry.onnx")


def _bundle(monkeypatch: pytest.MonkeyPatch, folder: Path) -> None:
    """Make ``folder`` the installed ``scan.models`` package."""
    monkeypatch.setattr(predictor_module, "resources", SimpleNamespace(files=lambda package: folder))


def test_bundled_models_are_found_by_name(monkeypatch, tmp_path, no_intensity_onnx):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    _bundle(monkeypatch, bundle)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(NoDefaultModelError, match="no geometry model is installed"):
        Predictor("geometry")
    (bundle / BUNDLED_MODELS["geometry"]).write_bytes(no_intensity_onnx.read_bytes())
    assert Predictor("geometry").path == bundle / BUNDLED_MODELS["geometry"]
    with pytest.raises(NoDefaultModelError, match="no default model is installed"):
        Predictor("default")
    # A file of that name in the working folder is a path, not the bundled model's name.
    (tmp_path / "geometry").write_bytes(b"not a model")
    with pytest.raises(ModelLoadError, match="cannot load"):
        Predictor("geometry")


def test_scan_infer_takes_a_bundled_model_name(monkeypatch, tmp_path, no_intensity_onnx, small_scans):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / BUNDLED_MODELS["geometry"]).write_bytes(no_intensity_onnx.read_bytes())
    _bundle(monkeypatch, bundle)
    scan = tmp_path / "000000.bin"
    small_scans[0].astype(np.float32).tofile(scan)
    res = CliRunner().invoke(infer_main, [str(scan), "-m", "geometry", "-o", str(tmp_path / "out"), "-q"])
    assert res.exit_code == 0, res.output
    labels = np.fromfile(tmp_path / "out" / "000000.label", dtype=np.uint32)
    expected = Predictor(bundle / BUNDLED_MODELS["geometry"])(small_scans[0]).labels
    np.testing.assert_array_equal(labels, expected)


def _intensity_is_ignored(predictor: Predictor, points: np.ndarray) -> None:
    """Labels and logits-derived confidences agree for zero, random and 0..255 intensities, and
    no intensity warning is raised for any of them."""
    rng = np.random.default_rng(5)
    variants = [np.zeros(len(points)), rng.random(len(points)), rng.integers(0, 256, len(points))]
    results = []
    for intensity in variants:
        p = points.copy()
        p[:, 3] = intensity.astype(np.float32)
        results.append(predictor(p))
    for r in results:
        assert not any("intensit" in w for w in r.input_warnings), r.input_warnings
        np.testing.assert_array_equal(r.labels, results[0].labels)
        np.testing.assert_array_equal(r.confidence, results[0].confidence)


def test_a_no_intensity_model_ignores_the_intensity(no_intensity_onnx, small_scans):
    predictor = Predictor(no_intensity_onnx, threads=2)
    assert predictor.metadata.input.intensity == "none"
    _intensity_is_ignored(predictor, small_scans[0])


needs_geometry = pytest.mark.skipif(not GEOMETRY.is_file(), reason=f"{GEOMETRY.name} is not shipped in models/")


@needs_geometry
def test_geometry_model_is_installed_and_ignores_intensity():
    """The shipped geometry model: trained weights, no intensity input, segments a scan of another
    sensor (VLP-16 at its own mounting height) with the same labels whatever the intensity."""
    from scan.synth import generate_scan

    predictor = Predictor("geometry", threads=2)
    assert predictor.path.name == GEOMETRY.name
    meta = predictor.metadata.raw
    assert meta["checkpoint_sha256"] and len(meta["checkpoint_sha256"]) == 64
    assert predictor.metadata.input.intensity == "none" and not predictor.config.use_intensity
    scan = generate_scan(seed=4242, sensor="VLP-16")
    _intensity_is_ignored(predictor, scan.points)
    result = predictor(scan.points)
    road = (scan.labels & 0xFFFF) == 40
    # A trained model gets the largest class mostly right (a random one predicts one class everywhere).
    assert np.mean(result.semantic[road] == 40) > 0.5


@needs_geometry
def test_geometry_model_card_names_its_evaluation():
    card = (MODELS / "MODEL_CARD_geometry.md").read_text()
    for needed in ("scan-train", "--no-intensity", "scan-export", "PQ", "mIoU", "Not for"):
        assert needed in card, needed
    ev = json.loads((MODELS / "scan_geometry_eval.json").read_text())
    assert set(ev) >= {"real_sample", "kitti360_sample", "synthetic_heldout"}
